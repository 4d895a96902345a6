//! A doorbell another thread rings, and the one sleep that waits on it together with a
//! receiver's iceoryx2 listener and a deadline.
//!
//! Why: a thread asleep on its listener is woken by its producer only. Whatever else should
//! wake it (the stop, a credit grant arriving on a Zenoh callback) could only be seen by
//! waking on a timer and looking: the bridge's sending streams woke twice a second each while
//! idle, and every 20 ms while a message waited for its acknowledgement. iceoryx2's ports are
//! not thread-safe, so the other thread cannot notify the listener's own event; it rings this
//! bell (an `eventfd(2)`), and [`sleep_on`] polls both descriptors with `ppoll(2)`.

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::sync::Arc;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::FileDescriptorBased;

use super::Ipc;

/// A bell any thread may ring; the thread that owns it sleeps on it (alone, [`Doorbell::wait`],
/// or beside its listener, `Receiver::sleep_until`). Rings coalesce: one or many before the
/// sleep wake it once.
#[derive(Clone)]
pub struct Doorbell {
    fd: Arc<OwnedFd>,
}

impl Doorbell {
    /// A new bell (a non-blocking, close-on-exec eventfd).
    pub fn new() -> std::io::Result<Doorbell> {
        // SAFETY: plain eventfd(2); the descriptor is owned from here on.
        let fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: `fd` is a fresh descriptor that nothing else owns.
        let owned = unsafe { OwnedFd::from_raw_fd(fd) };
        Ok(Doorbell {
            fd: Arc::new(owned),
        })
    }

    /// Rings: the sleeper wakes now, or at once when it next sleeps. Never blocks (the
    /// counter saturating is a ring too).
    pub fn ring(&self) {
        let one = 1u64;
        // SAFETY: writes 8 bytes from a live u64 to the eventfd this bell owns.
        let _ = unsafe { libc::write(self.fd.as_raw_fd(), (&one as *const u64).cast(), 8) };
    }

    /// What rings this bell from another thread (the stop's wakers, a Zenoh callback).
    pub fn ringer(&self) -> impl Fn() + Send + Sync + 'static {
        let bell = self.clone();
        move || bell.ring()
    }

    /// Takes the rings so far; true if there were any.
    pub fn take(&self) -> bool {
        let mut n = 0u64;
        // SAFETY: reads 8 bytes into a live u64 from the eventfd this bell owns (non-blocking).
        let r = unsafe { libc::read(self.fd.as_raw_fd(), (&mut n as *mut u64).cast(), 8) };
        r == 8 && n > 0
    }

    /// Sleeps until the bell rings or `timeout` passes; true if it rang (the rings are taken).
    pub fn wait(&self, timeout: Duration) -> bool {
        let until = crate::time::monotonic_ns().saturating_add(timeout.as_nanos() as u64);
        poll_until(&[self.fd.as_raw_fd()], Some(until));
        self.take()
    }

    fn raw(&self) -> RawFd {
        self.fd.as_raw_fd()
    }
}

/// What woke a `sleep_on`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Woken {
    /// The listener (a producer sent, or said hello), or nothing but the deadline.
    ListenerOrDeadline,
    /// The bell woke it (its rings are taken); the listener may have fired too.
    Bell,
}

/// Sleeps until `listener` fires, `bell` rings, or the CLOCK_MONOTONIC time `until_ns` (none:
/// no deadline), to the timer's precision (`ppoll`'s hrtimer, not a socket timeout rounded up
/// to jiffies). The listener's wake-ups are consumed (they coalesce; the caller drains the data
/// anyway), and so are the bell's when it woke the sleep.
pub(super) fn sleep_on(
    listener: &Listener<Ipc>,
    bell: Option<&Doorbell>,
    until_ns: Option<u64>,
) -> Woken {
    // SAFETY: the descriptor belongs to `listener`, which outlives this call; it is only
    // polled here, never closed or read.
    let lfd = unsafe { listener.file_descriptor().native_handle() };
    let fds: Vec<RawFd> = std::iter::once(lfd)
        .chain(bell.map(Doorbell::raw))
        .collect();
    let ready = poll_until(&fds, until_ns);
    if ready.first() == Some(&true) {
        let _ = listener.try_wait(|_| {});
    }
    // The bell's rings are taken only when the poll saw it: one that came after the listener
    // woke this sleep stays for the next.
    match bell {
        Some(b) if ready.get(1) == Some(&true) => {
            b.take();
            Woken::Bell
        }
        _ => Woken::ListenerOrDeadline,
    }
}

/// `ppoll(2)` for readability on `fds` until `until_ns` (none: forever); which were readable.
/// An interrupted poll returns as a spurious wake: callers loop.
fn poll_until(fds: &[RawFd], until_ns: Option<u64>) -> Vec<bool> {
    let mut pfds: Vec<libc::pollfd> = fds
        .iter()
        .map(|&fd| libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    let ts = until_ns.map(|until| {
        let left = until.saturating_sub(crate::time::monotonic_ns());
        libc::timespec {
            tv_sec: (left / 1_000_000_000) as libc::time_t,
            tv_nsec: (left % 1_000_000_000) as libc::c_long,
        }
    });
    let tsp = ts
        .as_ref()
        .map_or(std::ptr::null(), |t| t as *const libc::timespec);
    // SAFETY: `pfds` is a live array of `pfds.len()` pollfds; `tsp` is null or a live
    // timespec; no signal mask.
    let r = unsafe {
        libc::ppoll(
            pfds.as_mut_ptr(),
            pfds.len() as libc::nfds_t,
            tsp,
            std::ptr::null(),
        )
    };
    if r <= 0 {
        return vec![false; fds.len()];
    }
    pfds.iter().map(|p| p.revents & libc::POLLIN != 0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ring_from_another_thread_wakes_the_sleeper_and_rings_coalesce() {
        let bell = Doorbell::new().expect("eventfd");
        assert!(!bell.wait(Duration::from_millis(1)), "nobody rang");
        let ring = bell.ringer();
        std::thread::spawn(move || {
            ring();
            ring();
        })
        .join()
        .expect("ringer");
        // Generous: the ring came before the wait, so it returns at once.
        assert!(bell.wait(Duration::from_secs(30)));
        assert!(!bell.take(), "two rings, one wake");
    }
}
