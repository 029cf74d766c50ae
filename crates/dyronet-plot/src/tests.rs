//! Every chart, once as PNG and once as SVG: the PNG decodes to the chart's size and holds the
//! series colours, the SVG parses as XML and carries the title. `DYRONET_PLOT_KEEP=DIR` keeps the
//! files in DIR for looking at them.

use std::path::{Path, PathBuf};

use super::*;

fn out_dir(name: &str) -> (PathBuf, bool) {
    match std::env::var_os("DYRONET_PLOT_KEEP") {
        Some(d) => {
            let d = PathBuf::from(d);
            std::fs::create_dir_all(&d).expect("test step");
            (d, true)
        }
        None => {
            let d =
                std::env::temp_dir().join(format!("dyronet-plot-{name}-{}", std::process::id()));
            std::fs::create_dir_all(&d).expect("test step");
            (d, false)
        }
    }
}

/// Draw with `draw` into NAME.png and NAME.svg; check both.
fn both(dir: &Path, name: &str, title: &str, colours: &[usize], draw: impl Fn(&Path)) {
    let png = dir.join(format!("{name}.png"));
    draw(&png);
    let img = image::open(&png).expect("test step").to_rgb8();
    assert!(img.width() > 100 && img.height() > 100, "{name}");
    for &c in colours {
        let want = series_colour(c);
        assert!(
            img.pixels().any(|p| p.0 == want),
            "{name}: no pixel of colour {c}"
        );
    }
    // Text is drawn: some dark pixels that are not series colours.
    assert!(
        img.pixels().any(|p| p.0.iter().all(|&v| v < 60)),
        "{name}: no text"
    );
    let svg = dir.join(format!("{name}.svg"));
    draw(&svg);
    let text = std::fs::read_to_string(&svg).expect("test step");
    let doc = roxmltree::Document::parse(&text).expect("the SVG is XML");
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    let texts: Vec<&str> = doc
        .descendants()
        .filter(|n| n.has_tag_name("text"))
        .filter_map(|n| n.text())
        .collect();
    assert!(
        texts.iter().any(|t| t.contains(title)),
        "{name}: title not in {texts:?}"
    );
}

#[test]
fn every_chart_writes_png_and_svg() {
    let (dir, keep) = out_dir("all");
    let labels: Vec<String> = ["router", "mean-diff", "fixed:0"]
        .map(String::from)
        .to_vec();
    both(&dir, "bar", "sAP per strategy", &[0, 1, 2], |p| {
        bar_chart("sAP per strategy", &labels, &[0.31, 0.25, 0.4], p).expect("test step")
    });
    let series = vec![
        (
            "nano".to_string(),
            (0..200).map(|i| 5.0 + (i % 17) as f64 * 0.3).collect(),
        ),
        (
            "tiny".to_string(),
            (0..200)
                .map(|i| 9.0 + (i % 11) as f64 * 0.4)
                .collect::<Vec<f64>>(),
        ),
    ];
    both(&dir, "hist", "Forward latency per branch", &[0, 1], |p| {
        histograms("Forward latency per branch", &series, p).expect("test step")
    });
    let lines = vec![
        (
            "a".to_string(),
            vec![
                (0.0, 0.0),
                (1.0, 2.0),
                (2.0, f64::NAN),
                (3.0, 1.0),
                (4.0, 1.5),
            ],
        ),
        ("b".to_string(), vec![(0.0, 1.0)]),
    ];
    both(&dir, "line", "Router P(large) per frame", &[0, 1], |p| {
        line_chart("Router P(large) per frame", "frame", "P / speed", &lines, p).expect("test step")
    });
    let panels: Vec<LinePanel> = ["full size", "resized to 50x50"]
        .iter()
        .map(|t| LinePanel {
            title: t.to_string(),
            x_label: "frame index t".into(),
            y_label: "mean of I(t) - I(t-1)".into(),
            series: lines.clone(),
        })
        .collect();
    both(&dir, "panels", "Mean frame difference", &[0, 1], |p| {
        line_panels("Mean frame difference", &panels, (900, 300), p).expect("test step")
    });
    let pts = vec![
        ("p".to_string(), 1.0, 2.0),
        ("q".to_string(), 3.0, 2.5),
        ("r".to_string(), 2.0, f64::INFINITY),
    ];
    both(&dir, "scatter", "sAP vs latency", &[0, 1], |p| {
        scatter("sAP vs latency", "mean latency (ms)", "sAP", &pts, p).expect("test step")
    });
    let opts = ChartOptions {
        groups: Some(vec![0, 1, 1]),
        legend: vec!["syolo".into(), "lsn".into()],
        no_point_labels: true,
        ..ChartOptions::default()
    };
    both(
        &dir,
        "scatter_groups",
        "Objects per frame vs sAP",
        &[0, 1],
        |p| {
            scatter_with("Objects per frame vs sAP", "objects", "sAP", &pts, &opts, p)
                .expect("test step")
        },
    );
    let rows: Vec<TimelineRow> = (0..2)
        .map(|s| TimelineRow {
            label: format!("seq {s}"),
            motion: (0..60)
                .map(|f| ["stop", "straight", "turning"][(f / 20 + s) % 3].to_string())
                .collect(),
            speed: (0..60)
                .map(|f| if f == 30 { f64::NAN } else { f as f64 * 0.2 })
                .collect(),
            chosen: (0..60).step_by(2).map(|f| (f, (f / 10) % 2)).collect(),
        })
        .collect();
    let branches = vec!["nano".to_string(), "tiny".to_string()];
    both(
        &dir,
        "timeline",
        "Branch choice over time: router",
        &[0, 1],
        |p| timeline("Branch choice over time: router", &branches, &rows, p).expect("test step"),
    );
    if !keep {
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn the_format_follows_the_extension() {
    assert_eq!(
        Format::of(Path::new("a/b.PNG")).expect("test step"),
        Format::Png
    );
    assert_eq!(
        Format::of(Path::new("b.svg")).expect("test step"),
        Format::Svg
    );
    let e = bar_chart("t", &[], &[], Path::new("chart.jpg")).expect_err("must fail");
    assert!(
        e.to_string().contains("chart.jpg") && e.to_string().contains(".svg"),
        "{e}"
    );
    // Empty inputs still draw.
    let (dir, keep) = out_dir("empty");
    bar_chart("empty", &[], &[], &dir.join("empty_bar.png")).expect("test step");
    histograms("empty", &[], &dir.join("empty_hist.svg")).expect("test step");
    line_chart("empty", "x", "y", &[], &dir.join("empty_line.png")).expect("test step");
    let e = save_rgb_png(2, 2, vec![0u8; 5], &dir.join("bad.png")).expect_err("must fail");
    assert!(e.to_string().contains("12 bytes"), "{e}");
    save_rgb_png(2, 1, vec![9u8; 6], &dir.join("ok.png")).expect("test step");
    if !keep {
        std::fs::remove_dir_all(&dir).ok();
    }
}
