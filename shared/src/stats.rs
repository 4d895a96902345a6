//! Small statistics for telemetry and reports: latency percentiles over a bounded window and
//! message rates. Allocation happens once, at construction; recording is O(1).

use crate::msg::LatencyUs;

/// The last `capacity` samples of a latency, in microseconds.
#[derive(Debug, Clone)]
pub struct LatencyWindow {
    samples: Vec<u32>,
    next: usize,
    filled: bool,
    max_us: u32,
    count: u64,
    scratch: Vec<u32>,
}

impl LatencyWindow {
    /// A window of the last `capacity` samples (at least 1), allocated now.
    pub fn new(capacity: usize) -> LatencyWindow {
        LatencyWindow {
            samples: vec![0; capacity.max(1)],
            next: 0,
            filled: false,
            max_us: 0,
            count: 0,
            scratch: Vec::with_capacity(capacity.max(1)),
        }
    }

    /// Records one latency given in ns (kept as whole µs, saturating at `u32::MAX`).
    pub fn record_ns(&mut self, ns: u64) {
        let us = (ns / 1000).min(u32::MAX as u64) as u32;
        self.samples[self.next] = us;
        self.next = (self.next + 1) % self.samples.len();
        if self.next == 0 {
            self.filled = true;
        }
        self.max_us = self.max_us.max(us);
        self.count += 1;
    }

    fn window(&self) -> &[u32] {
        if self.filled {
            &self.samples
        } else {
            &self.samples[..self.next]
        }
    }

    /// p50 and p99 over the window; max over everything recorded.
    pub fn summary(&mut self) -> LatencyUs {
        let n = self.window().len();
        if n == 0 {
            return LatencyUs::default();
        }
        self.scratch.clear();
        let w: Vec<u32> = self.window().to_vec();
        self.scratch.extend_from_slice(&w);
        self.scratch.sort_unstable();
        LatencyUs {
            p50: percentile_sorted(&self.scratch, 50.0),
            p99: percentile_sorted(&self.scratch, 99.0),
            max: self.max_us,
            count: self.count.min(u32::MAX as u64) as u32,
        }
    }
}

/// Nearest-rank percentile of sorted data.
pub fn percentile_sorted<T: Copy>(sorted: &[T], p: f64) -> T {
    assert!(!sorted.is_empty());
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Messages per second over the interval between two calls of [`RateMeter::rate_hz`].
#[derive(Debug, Clone, Default)]
pub struct RateMeter {
    last_count: u64,
    last_ns: u64,
    last_rate: f32,
}

impl RateMeter {
    /// Rate of `count` (a running total) since the previous call; the previous rate when no
    /// time has passed, 0 on the first call.
    pub fn rate_hz(&mut self, count: u64, now_ns: u64) -> f32 {
        if self.last_ns != 0 && now_ns > self.last_ns {
            let dt = (now_ns - self.last_ns) as f64 / 1e9;
            self.last_rate = ((count - self.last_count.min(count)) as f64 / dt) as f32;
        }
        self.last_count = count;
        self.last_ns = now_ns;
        self.last_rate
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles() {
        let v: Vec<u32> = (1..=100).collect();
        assert_eq!(percentile_sorted(&v, 50.0), 50);
        assert_eq!(percentile_sorted(&v, 99.0), 99);
        assert_eq!(percentile_sorted(&v, 100.0), 100);
        assert_eq!(percentile_sorted(&[7], 99.0), 7);
    }

    #[test]
    fn window_keeps_the_last_samples_and_the_max() {
        let mut w = LatencyWindow::new(4);
        for us in [1000u64, 2, 3, 4, 5, 6] {
            w.record_ns(us * 1000);
        }
        let s = w.summary();
        assert_eq!(s.max, 1000);
        assert_eq!(s.count, 6);
        assert_eq!(s.p50, 4); // window = [3,4,5,6]
    }

    #[test]
    fn rate() {
        let mut r = RateMeter::default();
        r.rate_hz(0, 1_000_000_000);
        let hz = r.rate_hz(30, 2_000_000_000);
        assert!((hz - 30.0).abs() < 1e-3);
    }
}
