//! `RUN/results.png`: the curves of a run's `results.csv` (losses, AP, learning rate over
//! iterations), Ultralytics' habit. Drawn by the CLI because the trainers may not depend on the
//! plotting code (crate map); the trainers write `results.csv`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use dyronet_plot::LinePanel;
use dyronet_train::trainer::{EvalPoint, Observer, Progress};

/// The columns of a results.csv and its rows (missing fields are NaN).
fn read_csv(path: &Path) -> anyhow::Result<(Vec<String>, Vec<Vec<f64>>)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .with_context(|| format!("{} is empty", path.display()))?
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            l.split(',')
                .map(|f| f.trim().parse::<f64>().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    Ok((header, rows))
}

/// Draw `results.png` beside `results.csv` in `run_dir`: against `iter`, one panel of the loss
/// columns (`loss*`), one of the AP columns (`AP`, `AP50`, `AP75`), one of the branch shares
/// (`share_*`, DyRoNet runs), one of `lr`; panels without such columns are left out.
pub fn draw(run_dir: &Path) -> anyhow::Result<PathBuf> {
    let (header, rows) = read_csv(&run_dir.join("results.csv"))?;
    let col = |name: &str| header.iter().position(|h| h == name);
    let x = col("iter").context("results.csv has no iter column")?;
    let series = |pick: &dyn Fn(&str) -> bool| -> Vec<(String, Vec<(f64, f64)>)> {
        header
            .iter()
            .enumerate()
            .filter(|(_, h)| pick(h))
            .map(|(i, h)| {
                let pts = rows
                    .iter()
                    .map(|r| {
                        (
                            r.get(x).copied().unwrap_or(f64::NAN),
                            r.get(i).copied().unwrap_or(f64::NAN),
                        )
                    })
                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                    .collect();
                (h.clone(), pts)
            })
            .collect()
    };
    let panels = [
        (
            "losses (mean since the previous row)",
            "loss",
            series(&|h| h.starts_with("loss")),
        ),
        (
            "offline-proxy AP",
            "AP",
            series(&|h| matches!(h, "AP" | "AP50" | "AP75")),
        ),
        (
            "share of samples per branch",
            "share",
            series(&|h| h.starts_with("share_")),
        ),
        ("learning rate", "lr", series(&|h| h == "lr")),
    ];
    let panels: Vec<_> = panels.into_iter().filter(|p| !p.2.is_empty()).collect();
    anyhow::ensure!(!panels.is_empty(), "results.csv has no column to draw");
    let panels: Vec<LinePanel> = panels
        .into_iter()
        .map(|(title, y_label, series)| LinePanel {
            title: title.to_string(),
            x_label: "iteration".to_string(),
            y_label: y_label.to_string(),
            series,
        })
        .collect();
    let out = run_dir.join("results.png");
    dyronet_plot::line_panels("", &panels, (1000, 360), &out)?;
    Ok(out)
}

/// An observer that passes everything on and redraws `results.png` after every evaluation (the
/// trainer has rewritten `results.csv` by then).
pub struct Redraw<'a> {
    pub inner: &'a mut dyn Observer,
    pub run_dir: PathBuf,
}

impl std::fmt::Debug for Redraw<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Redraw")
            .field("run_dir", &self.run_dir)
            .finish_non_exhaustive()
    }
}

impl Observer for Redraw<'_> {
    fn iteration(&mut self, p: &Progress) {
        self.inner.iteration(p);
    }
    fn evaluation(&mut self, e: &EvalPoint) {
        self.inner.evaluation(e);
        if let Err(err) = draw(&self.run_dir) {
            self.inner
                .message(&format!("results.png not drawn: {err:#}"));
        }
    }
    fn message(&mut self, m: &str) {
        self.inner.message(m);
    }
}
