//! The offset between two hosts' monotonic clocks, estimated as NTP does: a request stamped
//! `t0` on the way out, the peer's clock `r` in the reply, `t1` on arrival. If the two legs
//! take equally long, `r` was read at `(t0 + t1) / 2`, so `offset = r - (t0 + t1) / 2`, and
//! however unequal they are the error is at most half the round trip. Of the recent samples
//! the one with the smallest uncertainty wins (queueing only ever adds delay), and a sample's
//! uncertainty grows with its age at the drift two clocks may have between them.
//!
//! Steps: a monotonic clock can jump against another (a suspended host's stops; a paused VM's
//! jumps on resume). A sample whose interval `offset +- rtt/2` does not meet the current
//! estimate's is impossible for clocks that only drift: the history is flushed, and the
//! estimate is unusable ([`Clocks::delta_for`] says none, so stamped data waits) until
//! [`SETTLE_SAMPLES`] new samples agree. A receiver that sees a message whose send stamp
//! does not fit the estimate ([`Clocks::judge`]) asks for a fresh sample: one "from the
//! future" waits for it before anything is translated.

use std::collections::{HashMap, VecDeque};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use x2c_shared::msg::shift_ns;

/// Samples kept per peer (about 6 s at the query period).
const SAMPLES: usize = 32;
/// The drift allowed between two hosts' monotonic clocks: each may be slewed by NTP up to
/// 500 ppm, in opposite directions.
pub const DRIFT_PPM: u64 = 1000;
/// Stamped data is forwarded only while the estimate is this good: a quarter of the actuator's
/// 20 ms future window, so no translated stamp is ever taken for a future one. (2 ms was too
/// tight with the 1000 ppm drift bound: on a loaded 2-core machine clock round trips of 5-10 ms
/// are common, and the estimate then went bad for seconds, stalling lossless streams.)
pub const SYNC_UNCERTAINTY_NS: u64 = 5_000_000;
/// Samples that must agree after a step before the estimate is used again.
pub const SETTLE_SAMPLES: usize = 3;
/// Slack for rounding when two intervals are compared.
const STEP_SLACK_NS: u64 = 50_000;
/// A message sent longer ago than this (in translated time) makes the receiver check the
/// clock: it was delayed, or the peer's clock stepped back.
pub const MAX_TRANSIT_NS: u64 = 250_000_000;

/// How a message's send stamp fits the clock estimate ([`Clocks::judge`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fit {
    Fits,
    /// Sent "after now": impossible unless the peer's clock stepped forward. Held (lossless)
    /// or dropped until a fresh sample decides; never translated with this estimate.
    Future,
    /// Sent longer ago than [`MAX_TRANSIT_NS`]: queueing (a loaded host, a short cut) or a
    /// step back - the two cannot be told apart by the stamp. Delivered (a step back makes
    /// it look older, which the actuator's age check refuses, never actuates), and a fresh
    /// sample is asked for at once so a step is found within one round trip.
    Late,
}

/// This bridge's view of its host's clock: CLOCK_MONOTONIC plus an offset that tests inject
/// (`--clock-offset-ns`) to play a machine whose clock reads differently, and a step that
/// tests schedule (`--clock-step-ns` after `--clock-step-after-ms`) to play a suspend. Only
/// the bridge's view moves: the stages and the actuator's tick loop keep the real clock, so
/// the bridge must translate correctly for anything to work.
#[derive(Debug, Clone, Copy, Default)]
pub struct ClockView {
    pub inject_ns: i64,
    /// (CLOCK_MONOTONIC ns from which, step ns).
    pub step: Option<(u64, i64)>,
}

impl ClockView {
    /// What this view adds to the real clock now.
    pub fn offset_ns(&self) -> i64 {
        match self.step {
            Some((at, step)) if x2c_shared::time::monotonic_ns() >= at => self.inject_ns + step,
            _ => self.inject_ns,
        }
    }

    pub fn now_ns(&self) -> u64 {
        shift_ns(x2c_shared::time::monotonic_ns(), self.offset_ns())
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

#[derive(Debug, Default)]
struct Peer {
    samples: VecDeque<Sample>,
    /// Samples since the last step (all of them if there was none).
    since_step: usize,
    stepped: bool,
    /// Samples ever added: a waiter for a fresh one compares it.
    added: u64,
}

/// Offset estimates of every peer, shared by the bridge's threads.
#[derive(Default)]
pub struct Clocks {
    peers: Mutex<HashMap<String, Peer>>,
    changed: Condvar,
    /// Set by a receiver that needs a fresh sample now; the clock loop looks at it.
    wanted: Mutex<bool>,
    wanted_cv: Condvar,
    /// Steps detected, all peers.
    pub steps: std::sync::atomic::AtomicU32,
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

impl Clocks {
    /// One round trip to `peer`: sent at `t0_ns`, its clock read `remote_ns`, back at `t1_ns`
    /// (both in this host's view). True if it revealed a step.
    pub fn add(&self, peer: &str, t0_ns: u64, remote_ns: u64, t1_ns: u64) -> bool {
        if t1_ns < t0_ns {
            return false;
        }
        let mid = (t0_ns as i128 + t1_ns as i128) / 2;
        let s = Sample {
            at_ns: t1_ns,
            rtt_ns: t1_ns - t0_ns,
            offset_ns: (remote_ns as i128 - mid) as i64,
        };
        let mut stepped = false;
        if let Ok(mut m) = self.peers.lock() {
            let p = m.entry(peer.to_string()).or_default();
            if let Some(e) = best(&p.samples, t1_ns) {
                let apart = s.offset_ns.abs_diff(e.offset_ns);
                if apart > e.uncertainty_ns + s.rtt_ns / 2 + STEP_SLACK_NS {
                    tracing::warn!(
                        peer,
                        step_ns = s.offset_ns.saturating_sub(e.offset_ns),
                        "the clock of a peer host stepped; stamped data waits for a new estimate"
                    );
                    p.samples.clear();
                    p.since_step = 0;
                    p.stepped = true;
                    stepped = true;
                    self.steps
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            }
            p.samples.push_back(s);
            while p.samples.len() > SAMPLES {
                p.samples.pop_front();
            }
            p.since_step += 1;
            p.added += 1;
        }
        self.changed.notify_all();
        stepped
    }

    /// The best current estimate for `peer` at this host's time `now_ns` (none while a step
    /// is settling).
    pub fn estimate(&self, peer: &str, now_ns: u64) -> Option<Estimate> {
        let m = self.peers.lock().ok()?;
        let p = m.get(peer)?;
        if p.stepped && p.since_step < SETTLE_SAMPLES {
            return None;
        }
        best(&p.samples, now_ns)
    }

    /// Samples of `peer` ever added.
    pub fn added(&self, peer: &str) -> u64 {
        self.peers
            .lock()
            .ok()
            .and_then(|m| m.get(peer).map(|p| p.added))
            .unwrap_or(0)
    }

    /// The shift that moves a stamp of `peer`'s clock into this host's real clock
    /// (`stamp - offset - view offset`), once the estimate is good enough.
    pub fn delta_for(&self, peer: &str, view: &ClockView) -> Option<i64> {
        let e = self.estimate(peer, view.now_ns())?;
        (e.uncertainty_ns <= SYNC_UNCERTAINTY_NS).then(|| -e.offset_ns - view.offset_ns())
    }

    /// How a message `peer` sent at its `sent_ns` fits `delta_ns` (the current estimate).
    pub fn judge(sent_ns: u64, delta_ns: i64, now_real_ns: u64) -> Fit {
        let t = shift_ns(sent_ns, delta_ns);
        if t > now_real_ns + SYNC_UNCERTAINTY_NS {
            Fit::Future
        } else if t + MAX_TRANSIT_NS < now_real_ns {
            Fit::Late
        } else {
            Fit::Fits
        }
    }

    /// [`Clocks::delta_for`], waiting up to `timeout` for an estimate to become good enough.
    pub fn wait_delta_for(&self, peer: &str, view: &ClockView, timeout: Duration) -> Option<i64> {
        if let Some(d) = self.delta_for(peer, view) {
            return Some(d);
        }
        let guard = self.peers.lock().ok()?;
        let _ = self.changed.wait_timeout(guard, timeout);
        self.delta_for(peer, view)
    }

    /// Asks the clock loop for a fresh sample of every peer and waits up to `timeout` for one
    /// of `peer` newer than `after` (a value of [`Clocks::added`]).
    pub fn wait_fresh(&self, peer: &str, after: u64, timeout: Duration) -> bool {
        self.want();
        let deadline = Instant::now() + timeout;
        let Ok(mut guard) = self.peers.lock() else {
            return false;
        };
        loop {
            if guard.get(peer).is_some_and(|p| p.added > after) {
                return true;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            match self.changed.wait_timeout(guard, left) {
                Ok((g, _)) => guard = g,
                Err(_) => return false,
            }
        }
    }

    /// Asks the clock loop to query every peer now.
    pub fn want(&self) {
        if let Ok(mut w) = self.wanted.lock() {
            *w = true;
        }
        self.wanted_cv.notify_all();
    }

    /// The clock loop's sleep: until `timeout` passes or a receiver wants a sample (true).
    pub fn sleep_unless_wanted(&self, timeout: Duration) -> bool {
        let Ok(guard) = self.wanted.lock() else {
            return false;
        };
        let mut w = match self.wanted_cv.wait_timeout_while(guard, timeout, |w| !*w) {
            Ok((w, _)) => w,
            Err(_) => return false,
        };
        std::mem::take(&mut *w)
    }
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
            step: None,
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
    fn an_uncertain_estimate_is_not_used_and_it_ages_at_a_thousand_ppm() {
        let c = Clocks::default();
        let view = ClockView::default();
        let now = view.now_ns();
        c.add("robot", now, now, now + 12_000_000); // 12 ms round trip: 6 ms uncertain
        assert!(c.delta_for("robot", &view).is_none());
        let c = Clocks::default();
        c.add("robot", 1_000, 1_000, 1_100);
        // 1000 ppm of its age: a second later it is 1 ms uncertain.
        let e = c.estimate("robot", 1_000_001_100).expect("estimate");
        assert_eq!(e.uncertainty_ns, 50 + 1_000_000);
    }

    #[test]
    fn a_step_flushes_the_history_and_holds_until_new_samples_agree() {
        let c = Clocks::default();
        let ms = 1_000_000u64;
        let mut t = 10_000 * ms;
        let sample = |c: &Clocks, t: u64, offset: i64| {
            c.add("robot", t, (t as i64 + 50_000 + offset) as u64, t + 100_000)
        };
        for _ in 0..5 {
            assert!(!sample(&c, t, 0));
            t += 200 * ms;
        }
        assert_eq!(c.estimate("robot", t).expect("good").offset_ns, 0);
        // Ordinary drift of 1000 ppm over 200 ms (0.2 ms) is no step ...
        assert!(!sample(&c, t, 150_000));
        t += 200 * ms;
        // ... a 2 s jump is.
        assert!(sample(&c, t, 2_000_000_000));
        assert_eq!(c.steps.load(std::sync::atomic::Ordering::Relaxed), 1);
        assert!(c.estimate("robot", t).is_none(), "held after the step");
        for i in 1..SETTLE_SAMPLES {
            t += 20 * ms;
            assert!(!sample(&c, t, 2_000_000_000));
            assert_eq!(c.estimate("robot", t).is_some(), i + 1 >= SETTLE_SAMPLES);
        }
        let e = c.estimate("robot", t).expect("settled");
        assert_eq!(e.offset_ns, 2_000_000_000, "the old samples are gone");
    }

    #[test]
    fn a_message_from_the_future_or_long_ago_does_not_fit() {
        let now = 100_000_000_000u64;
        let d = -5_000_000_000i64; // the peer reads 5 s ahead
        assert_eq!(
            Clocks::judge(now + 5_000_000_000 - 1_000_000, d, now),
            Fit::Fits
        );
        assert_eq!(
            Clocks::judge(now + 7_000_000_000, d, now),
            Fit::Future,
            "2 s ahead"
        );
        assert_eq!(
            Clocks::judge(now + 3_000_000_000, d, now),
            Fit::Late,
            "2 s behind"
        );
    }

    #[test]
    fn the_view_steps_when_told() {
        let now = x2c_shared::time::monotonic_ns();
        let v = ClockView {
            inject_ns: 0,
            step: Some((now + 3_600_000_000_000, 2_000_000_000)),
        };
        assert_eq!(v.offset_ns(), 0);
        let v = ClockView {
            inject_ns: 1,
            step: Some((now, 2_000_000_000)),
        };
        assert_eq!(v.offset_ns(), 2_000_000_001);
    }
}
