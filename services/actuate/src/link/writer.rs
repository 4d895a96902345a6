//! Getting ticks to a link without ever blocking the tick loop.
//!
//! [`LinkWriter`] owns the link on its own thread behind a one-frame mailbox: the tick loop
//! only replaces the frame in the mailbox (the newest command wins; an unsent older one is
//! counted as overwritten), so a slow or hung device delays nothing but itself. A write error
//! drops the connection; the thread reconnects with exponential back-off (50 ms doubling to
//! 2 s) and meanwhile discards frames (they are stale by the time a link is back).
//! [`Sink::Inline`] writes on the caller's thread instead: for replay on a virtual clock, where
//! every tick must be written and nothing waits on a deadline.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use super::{Link, LinkError, LinkSpec};
use crate::envelope::TickOut;
use crate::profile::Profile;

const BACKOFF_MIN: Duration = Duration::from_millis(50);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// Counters of one link, readable while it runs.
#[derive(Debug, Default)]
pub struct LinkStats {
    pub sent: AtomicU64,
    /// Frames replaced in the mailbox before the link took them.
    pub overwritten: AtomicU64,
    /// Frames discarded while the link was down.
    pub discarded: AtomicU64,
    pub errors: AtomicU64,
    pub reconnects: AtomicU64,
    /// A connection is open (false between an error and the reconnect).
    pub down: std::sync::atomic::AtomicBool,
    /// The last attempt to reopen the link failed (the device is gone, not just slow).
    pub reconnect_failing: std::sync::atomic::AtomicBool,
    /// When the newest successful write / failed write happened (CLOCK_MONOTONIC ns, 0 = never).
    pub last_ok_ns: AtomicU64,
    pub last_err_ns: AtomicU64,
}

impl LinkStats {
    /// What the robot gets (`msg::LINK_*`): down while no connection can be opened; stalled
    /// while the newest write failed although the device opens (a port nobody reads times out,
    /// reconnects at once and times out again - never "down" for long, never delivering);
    /// else up.
    pub fn state(&self) -> u32 {
        if self.down.load(Ordering::Relaxed) && self.reconnect_failing.load(Ordering::Relaxed) {
            x2c_shared::msg::LINK_DOWN
        } else if self.last_err_ns.load(Ordering::Relaxed) > self.last_ok_ns.load(Ordering::Relaxed)
        {
            x2c_shared::msg::LINK_STALLED
        } else {
            x2c_shared::msg::LINK_UP
        }
    }
}

#[derive(Default)]
struct Mailbox {
    frame: Option<TickOut>,
    closing: bool,
}

/// A link on its own thread.
pub struct LinkWriter {
    shared: Arc<(Mutex<Mailbox>, Condvar)>,
    pub stats: Arc<LinkStats>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Opens links again after an error.
pub type Reconnect = Box<dyn FnMut() -> Result<Box<dyn Link>, LinkError> + Send>;

impl LinkWriter {
    /// Starts the writer thread with an already open link (opened by the caller, so a locked
    /// device or a bad path fails the start instead of retrying quietly).
    pub fn spawn(name: String, first: Box<dyn Link>, reconnect: Reconnect) -> LinkWriter {
        let shared: Arc<(Mutex<Mailbox>, Condvar)> = Arc::default();
        let stats: Arc<LinkStats> = Arc::default();
        let (s, st) = (shared.clone(), stats.clone());
        // Its log lines belong to the actuator's process span.
        let span = tracing::Span::current();
        let thread = std::thread::Builder::new()
            .name("x2c-link".into())
            .spawn(move || span.in_scope(|| writer_thread(name, first, reconnect, s, st)))
            .ok();
        LinkWriter {
            shared,
            stats,
            thread,
        }
    }

    /// A writer for a link spec: opens now, reconnects from the spec.
    pub fn for_spec(spec: &LinkSpec, profile: &Arc<Profile>) -> Result<LinkWriter, LinkError> {
        let first = spec.open(profile)?;
        let (spec2, profile2) = (spec.clone(), profile.clone());
        Ok(LinkWriter::spawn(
            spec.describe(),
            first,
            Box::new(move || spec2.open(&profile2)),
        ))
    }

    /// Hands over the newest frame; never blocks on the link.
    pub fn send(&self, out: &TickOut) {
        let (m, cv) = &*self.shared;
        if let Ok(mut mb) = m.lock() {
            if mb.frame.replace(*out).is_some() {
                self.stats.overwritten.fetch_add(1, Ordering::Relaxed);
            }
            cv.notify_one();
        }
    }

    /// Writes what is pending, closes the link and waits (at most `limit`) for the thread.
    pub fn close(mut self, limit: Duration) {
        {
            let (m, cv) = &*self.shared;
            if let Ok(mut mb) = m.lock() {
                mb.closing = true;
                cv.notify_one();
            }
        }
        if let Some(t) = self.thread.take() {
            let start = Instant::now();
            while !t.is_finished() && start.elapsed() < limit {
                std::thread::sleep(Duration::from_millis(2));
            }
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

fn writer_thread(
    name: String,
    first: Box<dyn Link>,
    mut reconnect: Reconnect,
    shared: Arc<(Mutex<Mailbox>, Condvar)>,
    stats: Arc<LinkStats>,
) {
    let mut link = Some(first);
    let mut backoff = BACKOFF_MIN;
    let mut next_try = Instant::now();
    let mut reconnect_failures = x2c_shared::ratelimit::Every::new(Duration::from_secs(5));
    // A port that opens but never takes a write fails and reconnects every few hundred ms.
    let mut write_failures = x2c_shared::ratelimit::Every::new(Duration::from_secs(5));
    let mut reconnected = x2c_shared::ratelimit::Every::new(Duration::from_secs(5));
    loop {
        let (frame, closing) = {
            let (m, cv) = &*shared;
            let Ok(mut mb) = m.lock() else { return };
            while mb.frame.is_none() && !mb.closing {
                mb = match cv.wait_timeout(mb, Duration::from_millis(100)) {
                    Ok((g, _)) => g,
                    Err(_) => return,
                };
            }
            (mb.frame.take(), mb.closing)
        };
        if link.is_none() && Instant::now() >= next_try {
            match reconnect() {
                Ok(l) => {
                    if let Some(held) = reconnected.allow() {
                        tracing::info!(
                            link = %name,
                            held_back = (held > 0).then_some(held),
                            "link reconnected"
                        );
                    }
                    stats.reconnects.fetch_add(1, Ordering::Relaxed);
                    stats.reconnect_failing.store(false, Ordering::Relaxed);
                    stats.down.store(false, Ordering::Relaxed);
                    link = Some(l);
                    backoff = BACKOFF_MIN;
                }
                Err(e) => {
                    stats.reconnect_failing.store(true, Ordering::Relaxed);
                    next_try = Instant::now() + backoff;
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                    if let Some(held) = reconnect_failures.allow() {
                        tracing::warn!(
                            link = %name,
                            error = %e,
                            held_back = (held > 0).then_some(held),
                            "link reconnect failed"
                        );
                    }
                }
            }
        }
        if let Some(f) = frame {
            match link.as_mut() {
                Some(l) => match l.write(&f) {
                    Ok(()) => {
                        stats.sent.fetch_add(1, Ordering::Relaxed);
                        stats
                            .last_ok_ns
                            .store(x2c_shared::time::monotonic_ns(), Ordering::Relaxed);
                    }
                    Err(e) => {
                        stats.errors.fetch_add(1, Ordering::Relaxed);
                        stats
                            .last_err_ns
                            .store(x2c_shared::time::monotonic_ns(), Ordering::Relaxed);
                        if let Some(held) = write_failures.allow() {
                            tracing::warn!(
                                link = %name,
                                error = %e,
                                held_back = (held > 0).then_some(held),
                                "link write failed; reconnecting"
                            );
                        }
                        link = None;
                        stats.down.store(true, Ordering::Relaxed);
                        next_try = Instant::now() + backoff;
                    }
                },
                None => {
                    stats.discarded.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        if closing {
            if let Some(mut l) = link.take() {
                if let Err(e) = l.close() {
                    tracing::warn!(link = %name, error = %e, "closing the link failed");
                }
            }
            return;
        }
    }
}

/// Where the loop sends each tick.
pub enum Sink {
    /// On its own thread, newest wins (live).
    Threaded(LinkWriter),
    /// On the loop's thread, every tick (replay, tests).
    Inline {
        name: String,
        link: Box<dyn Link>,
        errors: u64,
    },
}

impl Sink {
    pub fn inline(name: impl Into<String>, link: Box<dyn Link>) -> Sink {
        Sink::Inline {
            name: name.into(),
            link,
            errors: 0,
        }
    }

    pub fn send(&mut self, out: &TickOut) {
        match self {
            Sink::Threaded(w) => w.send(out),
            Sink::Inline { name, link, errors } => {
                if let Err(e) = link.write(out) {
                    *errors += 1;
                    if *errors <= 3 {
                        tracing::warn!(sink = %name, error = %e, "sink write failed");
                    }
                }
            }
        }
    }

    /// (link up, write errors so far).
    pub fn health(&self) -> (bool, u64) {
        match self {
            Sink::Threaded(w) => (
                !w.stats.down.load(Ordering::Relaxed),
                w.stats.errors.load(Ordering::Relaxed),
            ),
            Sink::Inline { errors, .. } => (true, *errors),
        }
    }

    /// Closes the sink. An inline sink's write or close failure is returned (an offline run -
    /// a replay - must not report success with a broken output); a threaded link reports
    /// through its stats, as it does while running.
    pub fn close(self, limit: Duration) -> Result<(), String> {
        match self {
            Sink::Threaded(w) => {
                w.close(limit);
                Ok(())
            }
            Sink::Inline {
                name,
                mut link,
                errors,
            } => {
                let closed = link.close();
                match (closed, errors) {
                    (Err(e), _) => Err(format!("sink {name}: {e}")),
                    (Ok(()), 0) => Ok(()),
                    (Ok(()), n) => Err(format!("sink {name}: {n} writes failed")),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::can::{CanLink, MemBus};
    use crate::profile::Profile;

    struct Slow(Arc<AtomicU64>);
    impl Link for Slow {
        fn write(&mut self, _: &TickOut) -> Result<(), LinkError> {
            std::thread::sleep(Duration::from_millis(30));
            self.0.fetch_add(1, Ordering::Relaxed);
            Ok(())
        }
    }

    fn tick(k: u64) -> TickOut {
        TickOut {
            tick: k,
            t_ns: k,
            woke_ns: k,
            command: [0.0; 30],
            velocity: [0.0; 30],
            flags: 0,
        }
    }

    #[test]
    fn a_slow_link_never_blocks_the_sender_and_the_newest_wins() {
        let n = Arc::new(AtomicU64::new(0));
        let w = LinkWriter::spawn(
            "slow".into(),
            Box::new(Slow(n.clone())),
            Box::new(|| Err(LinkError::Unsupported("no".into()))),
        );
        let start = Instant::now();
        for k in 0..100 {
            w.send(&tick(k));
        }
        assert!(
            start.elapsed() < Duration::from_millis(20),
            "{:?}",
            start.elapsed()
        );
        let stats = w.stats.clone();
        w.close(Duration::from_secs(2));
        let written = n.load(Ordering::Relaxed);
        assert!(written < 10, "most frames were superseded: {written}");
        assert!(stats.overwritten.load(Ordering::Relaxed) >= 90);
    }

    #[test]
    fn errors_reconnect_with_backoff() {
        let p = Arc::new(Profile::default_profile());
        let bus = MemBus::default();
        let opens = Arc::new(AtomicU64::new(0));
        let (b2, p2, o2) = (bus.clone(), p.clone(), opens.clone());
        let w = LinkWriter::spawn(
            "mem".into(),
            Box::new(CanLink::new(bus.clone(), 0x100, p.clone())),
            Box::new(move || {
                o2.fetch_add(1, Ordering::Relaxed);
                Ok(Box::new(CanLink::new(b2.clone(), 0x100, p2.clone())) as Box<dyn Link>)
            }),
        );
        w.send(&tick(0));
        std::thread::sleep(Duration::from_millis(20));
        bus.fail.store(true, Ordering::Relaxed);
        w.send(&tick(1));
        std::thread::sleep(Duration::from_millis(20));
        bus.fail.store(false, Ordering::Relaxed);
        for k in 2..20 {
            w.send(&tick(k));
            std::thread::sleep(Duration::from_millis(10));
        }
        let stats = w.stats.clone();
        w.close(Duration::from_secs(2));
        assert_eq!(stats.errors.load(Ordering::Relaxed), 1);
        assert!(opens.load(Ordering::Relaxed) >= 1);
        assert!(stats.reconnects.load(Ordering::Relaxed) >= 1);
        let sent = bus.sent.lock().unwrap();
        assert_eq!(
            sent.last().unwrap().data[0],
            19,
            "the link is back and carries the newest"
        );
    }
}
