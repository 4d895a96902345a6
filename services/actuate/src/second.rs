//! The actuator's one log line a second: what the tick loop did in the last second, every
//! number a field of its own (`--log-format json` puts them under `fields`, where a collector
//! wants them), so a lab sees the robot's rate, stale input, clamping and the link in its log
//! without the monitor. Read from what the loop already computed; it never changes a command.

use std::sync::atomic::Ordering;

use crate::envelope::{Event, TickOut, FLAG_STALE};
use crate::gate::Verdict;
use crate::link::writer::LinkStats;

/// How often the line is written.
pub const PERIOD_NS: u64 = 1_000_000_000;

/// The counts of one period, and where the link's counters stood at its start.
#[derive(Debug, Default)]
pub struct SecondLog {
    started_ns: u64,
    ticks: u64,
    vectors: u64,
    rejected: u64,
    clamped_ticks: u64,
    stale_ticks: u64,
    estop_ticks: u64,
    late_max_ns: u64,
    link_sent_at_start: u64,
    link_errors_at_start: u64,
}

impl SecondLog {
    /// After every tick: counts it, and once a period has passed (by the tick's own wake-up
    /// stamp) writes the line and starts the next period.
    pub fn tick(&mut self, out: &TickOut, consumed: &[(Event, Option<Verdict>)], link: &LinkStats) {
        if self.started_ns == 0 {
            self.restart(out.woke_ns, link);
        }
        self.ticks += 1;
        for (e, v) in consumed {
            if let (Event::Sample(_), Some(v)) = (e, v) {
                self.vectors += 1;
                self.rejected += u64::from(v.rejected.is_some());
            }
        }
        let clamped = consumed
            .iter()
            .any(|(_, v)| v.is_some_and(|v| v.clamped != 0));
        self.clamped_ticks += u64::from(clamped);
        self.stale_ticks += u64::from(out.flags & FLAG_STALE != 0);
        self.estop_ticks += u64::from(out.estop());
        self.late_max_ns = self.late_max_ns.max(out.woke_ns.saturating_sub(out.t_ns));
        if out.woke_ns.saturating_sub(self.started_ns) >= PERIOD_NS {
            self.write(out, link);
            self.restart(out.woke_ns, link);
        }
    }

    /// When the loop has ended: the line of the part-period since the last one, so that even a
    /// run shorter than a second leaves its numbers in the log.
    pub fn finish(&self, last: &TickOut, link: &LinkStats) {
        if self.ticks > 0 {
            self.write(last, link);
        }
    }

    fn write(&self, out: &TickOut, link: &LinkStats) {
        let sent = link.sent.load(Ordering::Relaxed);
        let errors = link.errors.load(Ordering::Relaxed);
        tracing::info!(
            tick = out.tick,
            period_ms = out.woke_ns.saturating_sub(self.started_ns) / 1_000_000,
            ticks = self.ticks,
            vectors = self.vectors,
            rejected = self.rejected,
            clamped_ticks = self.clamped_ticks,
            stale_ticks = self.stale_ticks,
            estop_ticks = self.estop_ticks,
            tick_late_max_us = self.late_max_ns / 1000,
            link_sent = sent.saturating_sub(self.link_sent_at_start),
            link_errors = errors.saturating_sub(self.link_errors_at_start),
            link_down = link.down.load(Ordering::Relaxed),
            "actuator: the last second"
        );
    }

    fn restart(&mut self, now_ns: u64, link: &LinkStats) {
        *self = SecondLog {
            started_ns: now_ns.max(1),
            link_sent_at_start: link.sent.load(Ordering::Relaxed),
            link_errors_at_start: link.errors.load(Ordering::Relaxed),
            ..SecondLog::default()
        };
    }
}
