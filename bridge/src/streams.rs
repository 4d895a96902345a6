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
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;

use crate::clock::{ClockView, Clocks};
use crate::plan::Plan;

/// How often a receiving bridge repeats its grant while nothing arrives.
pub const HEARTBEAT: Duration = Duration::from_millis(100);
/// How often a loop that waits on work it cannot be woken for (a credit window's resend
/// timer) looks again.
pub const IDLE: Duration = Duration::from_millis(20);
/// How long a thread with nothing to do sleeps: it wakes at once for work (its iceoryx2
/// listener, channel or doorbell), so this only bounds how late it sees the stop flag (a
/// bridge stops within it). Each such wake-up is one of the bridge's idle wake-ups (`x2c
/// bench hosts`, "idle"): they were 20-100 ms before, ~650 a second per bridge in all.
pub const STOP_CHECK: Duration = Duration::from_millis(500);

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

pub fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

/// What every thread of one bridge shares.
pub struct Ctx {
    pub plan: Plan,
    pub session: zenoh::Session,
    pub mode: DeliveryMode,
    pub block_timeout: Duration,
    pub supervisor_pid: Option<u32>,
    pub view: ClockView,
    pub clocks: Arc<Clocks>,
    pub stats: Arc<Stats>,
    pub stop: Arc<AtomicBool>,
    /// This run's epoch (see [`Meta::epoch`]); also its liveliness token's.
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
        self.stop.load(Ordering::Relaxed)
    }
}

pub fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

pub fn topic(service: &str) -> &str {
    service.rsplit('/').next().unwrap_or(service)
}
