//! Repeated conditions are logged at most once per period (a device that fails 36 times in
//! 20 s, a consumer that never comes): the first occurrence at once, then one line per period
//! that says how many were held back.

use std::time::{Duration, Instant};

/// Lets one log line through per `period` and counts the occurrences held back in between.
#[derive(Debug, Clone)]
pub struct Every {
    period: Duration,
    last: Option<Instant>,
    held: u64,
}

impl Every {
    /// A limiter that lets the first occurrence through at once, then one per `period`.
    pub fn new(period: Duration) -> Every {
        Every {
            period,
            last: None,
            held: 0,
        }
    }

    /// `Some(held back since the last line)` when a line may be written now, else `None`
    /// (and the occurrence is counted).
    pub fn allow(&mut self) -> Option<u64> {
        let now = Instant::now();
        if self
            .last
            .is_none_or(|t| now.duration_since(t) >= self.period)
        {
            self.last = Some(now);
            Some(std::mem::take(&mut self.held))
        } else {
            self.held += 1;
            None
        }
    }
}

/// " (N more since the last report)" for N > 0, else "".
pub fn held_note(held: u64) -> String {
    if held > 0 {
        format!(" ({held} more since the last report)")
    } else {
        String::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_passes_then_one_per_period_with_the_count() {
        let mut e = Every::new(Duration::from_secs(3600));
        assert_eq!(e.allow(), Some(0));
        assert_eq!(e.allow(), None);
        assert_eq!(e.allow(), None);
        let mut z = Every::new(Duration::ZERO);
        assert_eq!(z.allow(), Some(0));
        assert_eq!(z.allow(), Some(0));
        e.last = Some(Instant::now() - Duration::from_secs(7200));
        assert_eq!(e.allow(), Some(2), "two were held back");
    }
}
