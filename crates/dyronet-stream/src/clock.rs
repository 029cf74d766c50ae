//! Clocks: the simulated clock of the sAP toolkit's simulator and the wall clock of its real-time
//! runner, behind one trait (SPEC §6.3). Times are f64 seconds since the stream started (frame 0
//! becomes available at 0, frame k at k / fps).

use std::time::{Duration, Instant};

/// A stream clock.
pub trait Clock {
    /// Seconds since the stream (sequence) started.
    fn now(&mut self) -> f64;
    /// Idle until `t` seconds. The simulated clock *becomes* `t`, exactly as upstream assigns
    /// `t_elapsed = k / fps`; the wall clock waits until it has reached `t`.
    fn wait_until(&mut self, t: f64);
    /// Account for `seconds` of work. The simulated clock adds them (`t += r`, in f64, in this
    /// order); the wall clock waits them out (replaying a runtime in real time). A real detector
    /// that has already spent the time does not call this.
    fn spend(&mut self, seconds: f64);
    /// Start again at 0 (a new sequence).
    fn restart(&mut self);
}

/// The simulator's clock: a plain f64 in seconds. Never converted to integer time: the toolkit's
/// frame-boundary decisions depend on f64 accumulation (0.1 + 0.1 + 0.1 > 9 / 30).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SimClock {
    t: f64,
}

impl SimClock {
    pub fn new() -> Self {
        Self::default()
    }
}

impl Clock for SimClock {
    fn now(&mut self) -> f64 {
        self.t
    }
    fn wait_until(&mut self, t: f64) {
        self.t = t;
    }
    fn spend(&mut self, seconds: f64) {
        self.t += seconds;
    }
    fn restart(&mut self) {
        self.t = 0.0;
    }
}

/// A monotonic wall clock (`std::time::Instant`), read as f64 seconds once per call.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    start: Instant,
    /// Waits longer than this sleep for most of the interval, then spin; shorter ones only spin
    /// (re-check the clock), as the toolkit's busy-wait does.
    pub spin_below: Duration,
}

impl Default for WallClock {
    fn default() -> Self {
        Self::new()
    }
}

impl WallClock {
    /// A clock started now.
    pub fn new() -> Self {
        Self {
            start: Instant::now(),
            spin_below: Duration::from_millis(2),
        }
    }
}

impl Clock for WallClock {
    fn now(&mut self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
    fn wait_until(&mut self, t: f64) {
        loop {
            let left = t - self.now();
            if left <= 0.0 {
                return;
            }
            let spin = self.spin_below.as_secs_f64();
            if left > spin {
                std::thread::sleep(Duration::from_secs_f64(left - spin / 2.0));
            } else {
                std::hint::spin_loop();
            }
        }
    }
    fn spend(&mut self, seconds: f64) {
        let t = self.now() + seconds;
        self.wait_until(t);
    }
    fn restart(&mut self) {
        self.start = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_clock_accumulates_in_f64_order() {
        let mut c = SimClock::new();
        for _ in 0..3 {
            c.spend(0.1);
        }
        assert_eq!(c.now(), 0.300_000_000_000_000_04);
        assert!(c.now() > 9.0 / 30.0);
        c.wait_until(10.0 / 30.0);
        assert_eq!(c.now(), 10.0 / 30.0);
        c.restart();
        assert_eq!(c.now(), 0.0);
    }

    #[test]
    fn wall_clock_waits() {
        let mut c = WallClock::new();
        c.wait_until(0.003);
        assert!(c.now() >= 0.003);
        let t = c.now();
        c.spend(0.002);
        assert!(c.now() >= t + 0.002);
    }
}
