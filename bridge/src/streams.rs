//! What the threads that move data streams (frames, control vectors, ground truth) between a
//! host's iceoryx2 bus and Zenoh share; the sending side is `send`, the receiving side
//! `receive`. One thread per stream and direction, each with its own
//! iceoryx2 node (ports are not thread-safe), so a stream that waits (back-pressure, a full
//! credit window) holds up no other stream, and control vectors never queue behind frames.
//! Zenoh callbacks only hand over (`try_send`, or the one-slot mailbox): none ever blocks.
//!
//! Lossless streams follow the credit protocol (`credit`); realtime streams keep the newest
//! message (a one-slot mailbox that overwrites, each overwrite counted); ground truth is
//! advisory (in order, what does not fit is counted).
//!
//! Copies: the frame path inside a host is zero-copy; across hosts a frame is copied once by
//! the sending bridge, out of shared memory into the buffer Zenoh sends (kept, without another
//! copy, until acknowledged), and once by the receiving bridge, from Zenoh's received buffers
//! straight into a loaned shared-memory sample, slice by slice (`receive::copy_from`: a frame
//! Zenoh received in fragments is not joined first). Between the two, Zenoh and the kernel copy
//! as TCP does (into its batches and the socket, out of the socket into its buffers).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;

use crate::clock::{ClockView, Clocks};
use crate::plan::Plan;

/// How often a receiving bridge repeats its grant while nothing arrives.
pub const HEARTBEAT: Duration = Duration::from_millis(100);
/// How often a thread that the stop wakes ([`Stop::stopping`], [`Stop::on_stop`]) looks at the
/// stop flag all the same, should its waker not reach it (a relay's doorbell socket full).
/// Every sleeping thread of the bridge is woken by the stop: those asleep on a channel select
/// on `stopping`; those asleep on a relay's doorbell or on their iceoryx2 listener (the
/// sending streams, the report feeds, beside an `x2c_shared::bus::Doorbell`) register a waker.
/// Before, they looked at the flag twice a second each while idle (`STOP_CHECK`, 500 ms: ~15
/// of an idle bridge's wake-ups a second, ~0.1 ms of CPU a second each on this project's
/// 2-core machine).
pub const STOP_FALLBACK: Duration = Duration::from_secs(5);

/// Counters of one bridge, shared by its threads (they go into `BridgeTelemetry`).
#[derive(Default)]
pub struct Stats {
    pub sent: AtomicU64,
    pub received: AtomicU64,
    pub bytes_sent: AtomicU64,
    pub bytes_received: AtomicU64,
    pub lost: AtomicU64,
    pub dropped: AtomicU64,
    pub foreign: AtomicU64,
    pub unsynced: AtomicU64,
    pub undelivered: AtomicU64,
    pub duplicates: AtomicU64,
    pub resent: AtomicU64,
    pub refused_epochs: AtomicU64,
    pub overwritten: AtomicU64,
}

/// How many counters [`Stats`] has: what [`Stats::snapshot`] reads and a frames process
/// reports to its bridge ([`crate::lane`]).
pub const STATS: usize = 13;

impl Stats {
    fn all(&self) -> [&AtomicU64; STATS] {
        [
            &self.sent,
            &self.received,
            &self.bytes_sent,
            &self.bytes_received,
            &self.lost,
            &self.dropped,
            &self.foreign,
            &self.unsynced,
            &self.undelivered,
            &self.duplicates,
            &self.resent,
            &self.refused_epochs,
            &self.overwritten,
        ]
    }
    /// Every counter, in declaration order.
    pub fn snapshot(&self) -> [u64; STATS] {
        self.all().map(|c| c.load(Ordering::Relaxed))
    }
    /// This bridge's counters and its frames process's `lane` (the same order), summed.
    pub fn summed_with(&self, lane: &[u64; STATS]) -> Stats {
        let sum = Stats::default();
        for ((s, mine), theirs) in sum.all().iter().zip(self.snapshot()).zip(lane) {
            s.store(mine + theirs, Ordering::Relaxed);
        }
        sum
    }
}

pub fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

/// What every thread of one bridge shares.
pub struct Ctx {
    pub plan: Plan,
    /// This process's one Zenoh session: the control lane's in the bridge (everything but
    /// frames), the frames lane's in its frames process ([`crate::lane`]).
    pub session: zenoh::Session,
    /// Benchmarks: each control vector's stamps in this bridge (`hops`); `None` unless asked.
    pub hops: Option<crate::hops::HopLog>,
    pub mode: DeliveryMode,
    pub block_timeout: Duration,
    pub supervisor_pid: Option<u32>,
    pub view: ClockView,
    pub clocks: Arc<Clocks>,
    pub stats: Arc<Stats>,
    pub stop: Stop,
    /// This run's epoch (see [`Meta::epoch`](crate::wire::Meta::epoch)); also its liveliness
    /// token's.
    pub epoch: u64,
    /// Credited streams this bridge sends whose remote consumer is not there yet: until it is
    /// 0 the bridge reports `starting`, so its supervisor starts no local stage before the
    /// other host can take what they produce (their first frames would otherwise wait, and
    /// reach the actuator too old to follow).
    pub awaiting_consumers: std::sync::atomic::AtomicUsize,
}

impl Ctx {
    pub fn bus(&self, what: &str) -> Result<Bus> {
        Bus::open_on(
            &self.plan.pipeline,
            Some(&self.plan.host),
            &format!("x2c-bridge-{what}"),
            self.mode,
            self.block_timeout,
        )
        .with_context(|| format!("opening the bus for {what}"))
    }
    pub fn stopped(&self) -> bool {
        self.stop.is_set()
    }
}

/// The bridge's stop: the flag every thread looks at, and what wakes the threads asleep.
pub struct Stop {
    flag: AtomicBool,
    /// Disconnected at the stop (its only sender dropped): a thread asleep on channels
    /// selects on it as well, so it wakes for the stop at once.
    pub stopping: crossbeam_channel::Receiver<()>,
    tx: Mutex<Option<crossbeam_channel::Sender<()>>>,
    /// What wakes the threads that sleep on something else (a relay's doorbell).
    wakers: Mutex<Vec<Box<dyn Fn() + Send>>>,
}

impl Default for Stop {
    fn default() -> Stop {
        let (tx, stopping) = crossbeam_channel::bounded(0);
        Stop {
            flag: AtomicBool::new(false),
            stopping,
            tx: Mutex::new(Some(tx)),
            wakers: Mutex::new(Vec::new()),
        }
    }
}

impl Stop {
    pub fn is_set(&self) -> bool {
        self.flag.load(Ordering::Relaxed)
    }

    /// Stops every thread: sets the flag, then wakes those asleep on `stopping` or with a
    /// waker (each run once). A thread that registers its waker after this has run finds the
    /// flag set (both under the wakers' lock), so none sleeps through the stop.
    pub fn set(&self) {
        let mut wakers = lock(&self.wakers);
        if self.flag.swap(true, Ordering::Relaxed) {
            return;
        }
        drop(lock(&self.tx).take());
        wakers.drain(..).for_each(|w| w());
    }

    /// Registers what wakes the calling thread's sleep at the stop; runs it at once if the
    /// stop came first.
    pub fn on_stop(&self, waker: Box<dyn Fn() + Send>) {
        let mut wakers = lock(&self.wakers);
        if self.is_set() {
            drop(wakers);
            waker();
        } else {
            wakers.push(waker);
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

pub fn topic(service: &str) -> &str {
    service.rsplit('/').next().unwrap_or(service)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn the_stop_wakes_every_sleeper_once_and_a_late_one_at_once() {
        let stop = Stop::default();
        let rung = Arc::new(AtomicUsize::new(0));
        for _ in 0..3 {
            let r = rung.clone();
            stop.on_stop(Box::new(move || {
                r.fetch_add(1, Ordering::Relaxed);
            }));
        }
        // Before the stop: nothing rung, the channel open and empty.
        assert_eq!(rung.load(Ordering::Relaxed), 0);
        assert!(!stop.is_set());
        assert_eq!(
            stop.stopping.try_recv(),
            Err(crossbeam_channel::TryRecvError::Empty)
        );
        stop.set();
        stop.set();
        assert!(stop.is_set());
        assert_eq!(rung.load(Ordering::Relaxed), 3, "each waker once");
        // A sleeper selecting on it wakes at once: the channel is disconnected for good.
        assert_eq!(
            stop.stopping.try_recv(),
            Err(crossbeam_channel::TryRecvError::Disconnected)
        );
        // One that registers after the stop is woken as it registers.
        let r = rung.clone();
        stop.on_stop(Box::new(move || {
            r.fetch_add(1, Ordering::Relaxed);
        }));
        assert_eq!(rung.load(Ordering::Relaxed), 4);
    }
}
