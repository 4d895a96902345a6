//! The offset between two hosts' monotonic clocks, estimated as NTP does: a request stamped
//! `t0` on the way out, the peer's clock `r` in the reply, `t1` on arrival. If the two legs
//! take equally long, `r` was read at `(t0 + t1) / 2`, so `offset = r - (t0 + t1) / 2`, and
//! however unequal they are the error is at most half the round trip. Of the recent samples
//! the one with the shortest round trip wins (queueing only ever adds delay), and its
//! uncertainty grows with its age at a drift rate no crystal exceeds.

use std::collections::{HashMap, VecDeque};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use x2c_shared::msg::shift_ns;

/// Samples kept per peer (about 6 s at the query period).
const SAMPLES: usize = 32;
/// Worst drift of one monotonic clock against another: 100 ppm.
const DRIFT_PPM: u64 = 100;
/// Stamped data is forwarded only while the estimate is this good: well inside the
/// actuator's 20 ms future window, so no translated stamp is ever taken for a future one.
pub const SYNC_UNCERTAINTY_NS: u64 = 2_000_000;

/// This bridge's view of its host's clock: CLOCK_MONOTONIC plus an offset that tests inject
/// (`--clock-offset-ns`) to play a machine whose clock reads differently. Only the bridge's
/// view moves: the stages and the actuator's tick loop keep the real clock, so the bridge
/// must translate correctly for anything to work.
#[derive(Debug, Clone, Copy)]
pub struct ClockView {
    pub inject_ns: i64,
}

impl ClockView {
    pub fn now_ns(&self) -> u64 {
        shift_ns(x2c_shared::time::monotonic_ns(), self.inject_ns)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Estimate {
    /// Peer clock minus this host's (view), ns.
    pub offset_ns: i64,
    pub uncertainty_ns: u64,
    pub rtt_ns: u64,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    at_ns: u64,
    rtt_ns: u64,
    offset_ns: i64,
}

/// Offset estimates of every peer, shared by the bridge's threads.
#[derive(Default)]
pub struct Clocks {
    samples: Mutex<HashMap<String, VecDeque<Sample>>>,
    changed: Condvar,
}

impl Clocks {
    /// One round trip to `peer`: sent at `t0_ns`, its clock read `remote_ns`, back at `t1_ns`
    /// (both in this host's view).
    pub fn add(&self, peer: &str, t0_ns: u64, remote_ns: u64, t1_ns: u64) {
        if t1_ns < t0_ns {
            return;
        }
        let mid = (t0_ns as i128 + t1_ns as i128) / 2;
        let s = Sample {
            at_ns: t1_ns,
            rtt_ns: t1_ns - t0_ns,
            offset_ns: (remote_ns as i128 - mid) as i64,
        };
        if let Ok(mut m) = self.samples.lock() {
            let q = m.entry(peer.to_string()).or_default();
            q.push_back(s);
            while q.len() > SAMPLES {
                q.pop_front();
            }
        }
        self.changed.notify_all();
    }

    /// The best current estimate for `peer` at this host's time `now_ns`.
    pub fn estimate(&self, peer: &str, now_ns: u64) -> Option<Estimate> {
        let m = self.samples.lock().ok()?;
        best(m.get(peer)?, now_ns)
    }

    /// The shift that moves a stamp of `peer`'s clock into this host's real clock
    /// (`stamp - offset - inject`), once the estimate is good enough ([`SYNC_UNCERTAINTY_NS`]).
    pub fn delta_for(&self, peer: &str, view: &ClockView) -> Option<i64> {
        let e = self.estimate(peer, view.now_ns())?;
        (e.uncertainty_ns <= SYNC_UNCERTAINTY_NS).then(|| -e.offset_ns - view.inject_ns)
    }

    /// [`Clocks::delta_for`], waiting up to `timeout` for an estimate to become good enough.
    pub fn wait_delta_for(&self, peer: &str, view: &ClockView, timeout: Duration) -> Option<i64> {
        if let Some(d) = self.delta_for(peer, view) {
            return Some(d);
        }
        let guard = self.samples.lock().ok()?;
        let _ = self.changed.wait_timeout(guard, timeout);
        self.delta_for(peer, view)
    }
}

fn best(q: &VecDeque<Sample>, now_ns: u64) -> Option<Estimate> {
    q.iter()
        .map(|s| {
            let age = now_ns.saturating_sub(s.at_ns);
            Estimate {
                offset_ns: s.offset_ns,
                uncertainty_ns: s.rtt_ns / 2 + age / 1_000_000 * DRIFT_PPM,
                rtt_ns: s.rtt_ns,
            }
        })
        .min_by_key(|e| e.uncertainty_ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shortest_round_trip_wins_and_the_offset_is_exact_for_symmetric_legs() {
        let c = Clocks::default();
        let offset = 5_000_000_000i64; // the peer reads 5 s more
                                       // A slower round trip with asymmetric legs (3 us out, 1 us back) ...
        c.add("robot", 1_000_000, (1_003_000 + offset) as u64, 1_004_000);
        let e = c.estimate("robot", 1_004_000).expect("estimate");
        assert_eq!(e.offset_ns, offset + 1_000, "off by half the asymmetry");
        assert_eq!(
            e.uncertainty_ns, 2_000,
            "half the round trip bounds the error"
        );
        // ... then a fast symmetric one: it wins.
        c.add("robot", 2_000_000, (2_000_100 + offset) as u64, 2_000_200);
        let e = c.estimate("robot", 2_000_200).expect("estimate");
        assert_eq!(e.offset_ns, offset);
        assert_eq!(e.uncertainty_ns, 100);
        assert!(c.estimate("vision", 0).is_none());
    }

    #[test]
    fn a_stamp_of_the_peer_lands_on_this_hosts_real_clock() {
        let c = Clocks::default();
        // This host's bridge view reads 3 s ahead of its real clock; the peer reads 5 s ahead
        // of this host's view.
        let view = ClockView {
            inject_ns: 3_000_000_000,
        };
        let now = view.now_ns();
        c.add("robot", now, now + 5_000_000_000, now + 1000);
        let d = c.delta_for("robot", &view).expect("synced");
        let real = x2c_shared::time::monotonic_ns();
        let peer_stamp = real + 3_000_000_000 + 5_000_000_000;
        let back = shift_ns(peer_stamp, d);
        assert!(back.abs_diff(real) < 1_000_000, "{back} vs {real}");
    }

    #[test]
    fn an_uncertain_estimate_is_not_used_and_it_ages() {
        let c = Clocks::default();
        let view = ClockView { inject_ns: 0 };
        let now = view.now_ns();
        c.add("robot", now, now, now + 10_000_000); // 10 ms round trip
        assert!(c.delta_for("robot", &view).is_none());
        c.add("robot", 1_000, 1_000, 1_100);
        // 100 ppm of its age: ~10 s later it is 1 ms uncertain.
        let e = c.estimate("robot", 10_000_001_100).expect("estimate");
        assert_eq!(e.uncertainty_ns, 50 + 1_000_000);
    }
}
