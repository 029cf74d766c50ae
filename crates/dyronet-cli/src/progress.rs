//! Progress of the long commands, on stderr (stdout carries results).
//!
//! One constructor, [`bar`], for every command: on a terminal an `indicatif` bar with the label,
//! position, throughput (frames/s, it/s) and ETA; when stderr is not a terminal (logs, CI) plain
//! lines, one per [`PLAIN_EVERY`] and one per [`PLAIN_STEP`] of the work once it has run for
//! [`PLAIN_AFTER`], and a last line when it is done (work that ends sooner prints nothing);
//! nothing at all with the global `--quiet`. Messages that are not progress
//! (results, warnings) go through [`Bar::println`] so that they do not tear a bar.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

static QUIET: AtomicBool = AtomicBool::new(false);

/// Plain (non-terminal) mode: a line at least this often ...
pub const PLAIN_EVERY: Duration = Duration::from_secs(10);
/// ... and whenever another quarter of the work is done ...
pub const PLAIN_STEP: f64 = 0.25;
/// ... but only for work that has run this long (a quick stage stays silent).
pub const PLAIN_AFTER: Duration = Duration::from_secs(2);

/// `--quiet`: no progress from here on.
pub fn set_quiet(q: bool) {
    QUIET.store(q, Ordering::Relaxed);
}

/// Whether `--quiet` was given.
pub fn quiet() -> bool {
    QUIET.load(Ordering::Relaxed)
}

/// Every terminal bar joins one `MultiProgress`, so a bar opened inside another command's bar
/// (the demo's stages over `bench`'s profile) stacks below it instead of overwriting it.
fn multi() -> &'static MultiProgress {
    static M: OnceLock<MultiProgress> = OnceLock::new();
    M.get_or_init(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr()))
}

/// A progress bar (cheap to clone, usable from several threads).
#[derive(Clone)]
pub struct Bar(Arc<Inner>);

enum Inner {
    Tty(ProgressBar),
    Plain(Mutex<Plain>),
    Hidden,
}

struct Plain {
    label: String,
    unit: String,
    len: u64,
    pos: u64,
    /// Where this run started (a resumed run): the rate counts from here.
    start_pos: u64,
    msg: String,
    start: Instant,
    last_line: Instant,
    /// Index of the last `PLAIN_STEP` share a line was printed for.
    last_step: u64,
    /// A line was printed (then the last line is printed too).
    printed: bool,
    finished: bool,
}

/// A bar over `len` units of work (`unit`: "frames", "it", "images", ...) labelled `label`.
pub fn bar(len: u64, label: &str, unit: &str) -> Bar {
    if quiet() {
        return Bar(Arc::new(Inner::Hidden));
    }
    if std::io::stderr().is_terminal() {
        let u = unit.to_string();
        let style = ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {wide_bar:.cyan/blue} {pos}/{len} {unit}, {rate}, ETA {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .with_key(
            "rate",
            move |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{} {}/s", fmt_rate(s.per_sec()), u);
            },
        )
        .with_key(
            "unit",
            {
                let u = unit.to_string();
                move |_: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{u}");
                }
            },
        )
        .progress_chars("=> ");
        let pb = multi().add(ProgressBar::new(len));
        pb.set_style(style);
        pb.set_prefix(label.to_string());
        pb.enable_steady_tick(Duration::from_millis(200));
        return Bar(Arc::new(Inner::Tty(pb)));
    }
    let now = Instant::now();
    Bar(Arc::new(Inner::Plain(Mutex::new(Plain {
        label: label.to_string(),
        unit: unit.to_string(),
        len,
        pos: 0,
        start_pos: 0,
        msg: String::new(),
        start: now,
        last_line: now,
        last_step: 0,
        printed: false,
        finished: false,
    }))))
}

fn fmt_rate(r: f64) -> String {
    if !r.is_finite() {
        "-".into()
    } else if r >= 100.0 {
        format!("{r:.0}")
    } else if r >= 10.0 {
        format!("{r:.1}")
    } else {
        format!("{r:.2}")
    }
}

/// `1h02m`, `3m05s`, `12s`.
pub fn fmt_duration(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s / 60 % 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

impl Plain {
    fn line(&self) -> String {
        let secs = self.start.elapsed().as_secs_f64();
        let rate = self.pos.saturating_sub(self.start_pos) as f64 / secs.max(1e-9);
        let pct = 100.0 * self.pos as f64 / self.len.max(1) as f64;
        let tail = if self.msg.is_empty() {
            String::new()
        } else {
            format!("; {}", self.msg)
        };
        if self.pos >= self.len {
            return format!(
                "{}: {}/{} {} (100 %) in {}, {} {}/s{tail}",
                self.label,
                self.pos,
                self.len,
                self.unit,
                fmt_duration(self.start.elapsed()),
                fmt_rate(rate),
                self.unit
            );
        }
        let eta = if rate > 0.0 {
            fmt_duration(Duration::from_secs_f64((self.len - self.pos) as f64 / rate))
        } else {
            "-".into()
        };
        format!(
            "{}: {}/{} {} ({pct:.0} %), {} {}/s, ETA {eta}{tail}",
            self.label,
            self.pos,
            self.len,
            self.unit,
            fmt_rate(rate),
            self.unit
        )
    }

    /// The line to print now, if it is time for one (see the module doc).
    fn due_line(&mut self) -> Option<String> {
        if self.finished || self.len == 0 {
            return None;
        }
        let long = self.printed || self.start.elapsed() >= PLAIN_AFTER;
        if self.pos >= self.len {
            self.finished = true;
            return long.then(|| self.line());
        }
        let step = (self.pos as f64 / self.len as f64 / PLAIN_STEP) as u64;
        let due = step > self.last_step || self.last_line.elapsed() >= PLAIN_EVERY;
        self.last_step = step.max(self.last_step);
        if !(due && long) {
            return None;
        }
        self.last_line = Instant::now();
        self.printed = true;
        Some(self.line())
    }

    fn maybe_print(&mut self) {
        if let Some(l) = self.due_line() {
            eprintln!("{l}");
        }
    }
}

impl Bar {
    fn plain(&self, f: impl FnOnce(&mut Plain)) {
        if let Inner::Plain(m) = &*self.0 {
            if let Ok(mut p) = m.lock() {
                f(&mut p);
            }
        }
    }

    /// `n` more units done.
    pub fn inc(&self, n: u64) {
        match &*self.0 {
            Inner::Tty(pb) => pb.inc(n),
            Inner::Plain(_) => self.plain(|p| {
                p.pos += n;
                p.maybe_print();
            }),
            Inner::Hidden => {}
        }
    }

    /// `pos` units done in all.
    pub fn set_position(&self, pos: u64) {
        match &*self.0 {
            Inner::Tty(pb) => pb.set_position(pos),
            Inner::Plain(_) => self.plain(|p| {
                p.pos = pos;
                p.maybe_print();
            }),
            Inner::Hidden => {}
        }
    }

    /// Continue from `pos` units done before (a resumed run): the rate and ETA count from here.
    pub fn start_at(&self, pos: u64) {
        match &*self.0 {
            Inner::Tty(pb) => {
                pb.set_position(pos);
                pb.reset_eta();
            }
            Inner::Plain(_) => self.plain(|p| {
                p.pos = pos;
                p.start_pos = pos;
                p.start = Instant::now();
            }),
            Inner::Hidden => {}
        }
    }

    /// The total, when it is known only later.
    pub fn set_length(&self, len: u64) {
        match &*self.0 {
            Inner::Tty(pb) => pb.set_length(len),
            Inner::Plain(_) => self.plain(|p| p.len = len),
            Inner::Hidden => {}
        }
    }

    /// A short note shown after the bar (and at the end of plain lines): the current stage, loss.
    pub fn set_message(&self, msg: impl Into<String>) {
        let msg = msg.into();
        match &*self.0 {
            Inner::Tty(pb) => pb.set_message(msg),
            Inner::Plain(_) => self.plain(|p| p.msg = msg),
            Inner::Hidden => {}
        }
    }

    /// Print a line that is not progress (it is printed with `--quiet` too) without tearing the bar.
    pub fn println(&self, line: impl AsRef<str>) {
        match &*self.0 {
            Inner::Tty(_) => multi().suspend(|| eprintln!("{}", line.as_ref())),
            _ => eprintln!("{}", line.as_ref()),
        }
    }

    /// The work is over: remove a terminal bar; in plain mode print the last line if the work
    /// did not reach its length (an early stop, a stream that skipped its last frames) and was
    /// long enough to print lines.
    pub fn finish(&self) {
        match &*self.0 {
            Inner::Tty(pb) => {
                pb.finish_and_clear();
                multi().remove(pb);
            }
            Inner::Plain(_) => self.plain(|p| {
                if !p.finished && p.len > 0 && (p.printed || p.start.elapsed() >= PLAIN_AFTER) {
                    p.finished = true;
                    eprintln!("{}", p.line());
                }
            }),
            Inner::Hidden => {}
        }
    }
}

/// Print a line that is not progress without tearing any bar that is drawn.
pub fn println(line: impl AsRef<str>) {
    if std::io::stderr().is_terminal() && !quiet() {
        multi().suspend(|| eprintln!("{}", line.as_ref()));
    } else {
        eprintln!("{}", line.as_ref());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_lines_name_rate_and_eta() {
        let now = Instant::now();
        let mut p = Plain {
            label: "synth".into(),
            unit: "frames".into(),
            len: 40,
            pos: 10,
            start_pos: 0,
            msg: String::new(),
            start: now - Duration::from_secs(5),
            last_line: now,
            last_step: 0,
            printed: false,
            finished: false,
        };
        let l = p.line();
        assert!(
            l.starts_with("synth: 10/40 frames (25 %), 2.00 frames/s, ETA 15s"),
            "{l}"
        );
        p.pos = 40;
        assert!(p.line().contains("(100 %) in 5s"), "{}", p.line());
        assert_eq!(fmt_duration(Duration::from_secs(3725)), "1h02m");
        p.msg = "strategy moe".into();
        assert!(
            p.line().ends_with(" frames/s; strategy moe"),
            "{}",
            p.line()
        );
        assert_eq!(fmt_duration(Duration::from_secs(185)), "3m05s");
    }

    fn plain(len: u64, started: Duration) -> Plain {
        let now = Instant::now();
        Plain {
            label: "x".into(),
            unit: "it".into(),
            len,
            pos: 0,
            start_pos: 0,
            msg: String::new(),
            start: now - started,
            last_line: now,
            last_step: 0,
            printed: false,
            finished: false,
        }
    }

    /// Positions 1..=len in turn: the lines printed.
    fn walk(p: &mut Plain) -> Vec<String> {
        (1..=p.len)
            .filter_map(|i| {
                p.pos = i;
                p.due_line()
            })
            .collect()
    }

    #[test]
    fn plain_lines_every_quarter_and_at_the_end_only_for_long_work() {
        // Work that has run for a while: a line per quarter, the last one says 100 %.
        let lines = walk(&mut plain(8, PLAIN_AFTER));
        assert_eq!(lines.len(), 4, "{lines:?}");
        assert!(lines[0].starts_with("x: 2/8 it (25 %)"), "{lines:?}");
        assert!(lines[3].starts_with("x: 8/8 it (100 %) in "), "{lines:?}");
        // Quick work prints nothing, not even at its end.
        assert!(walk(&mut plain(8, Duration::ZERO)).is_empty());
        // An early stop of long work: finish's line.
        let mut p = plain(8, PLAIN_AFTER);
        p.pos = 3;
        assert!(p.due_line().is_some());
        assert!(p.printed && !p.finished);
    }
}
