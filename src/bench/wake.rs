//! The wake-up floor: how long it takes on this machine for one process to wake another that
//! sleeps in the kernel, at the pipeline's rate. Every hop of the pipeline is at least one such
//! wake-up (the consumer sleeps on its listener between frames), so three hops of this floor are
//! what the pipeline overhead cannot go below (`x2c bench overhead` runs both in one go).
//!
//! Two doorbells, the same ping-pong:
//! * `event`: an iceoryx2 event service, the wake-up the bus sends after every sample
//!   (`Notifier::notify` -> `Listener::timed_wait`);
//! * `eventfd`: a bare `eventfd(2)` pair, `write` -> `poll` + `read`: the kernel's own floor.
//!
//! The sender stamps `t0` (CLOCK_MONOTONIC, shared by both processes) and rings; the peer wakes,
//! stamps `t1` and rings back; the sender waits for that before it sleeps until the next period,
//! so each sample is one wake-up of an idle process, never a queue. The peer prints its `t1`s;
//! one-way latency is `t1 - t0`.

use std::io::{self, Write};
use std::os::fd::RawFd;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use serde::Serialize;
use x2c_shared::bus::{Bus, Ipc};
use x2c_shared::config::DeliveryMode;
use x2c_shared::stats::percentile_sorted;
use x2c_shared::time::{monotonic_ns, sleep_until_ns};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum WakeKind {
    /// iceoryx2 event service (what the bus uses).
    Event,
    /// A bare eventfd pair.
    Eventfd,
}

impl WakeKind {
    pub fn as_str(self) -> &'static str {
        match self {
            WakeKind::Event => "event",
            WakeKind::Eventfd => "eventfd",
        }
    }
}

/// One row of the floor.
#[derive(Debug, Clone, Serialize)]
pub struct WakeResult {
    pub kind: WakeKind,
    pub rate_hz: f64,
    pub wakes: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

/// How long either side waits for the other before it gives up.
const PEER_TIMEOUT: Duration = Duration::from_secs(20);
const WARMUP: usize = 10;

trait Doorbell {
    fn ring(&self) -> Result<()>;
    /// Sleeps until rung (true) or `timeout` passes (false); consumes the ring.
    fn wait(&self, timeout: Duration) -> Result<bool>;
}

struct EventBell {
    ring: Notifier<Ipc>,
    wake: Listener<Ipc>,
}

impl Doorbell for EventBell {
    fn ring(&self) -> Result<()> {
        self.ring
            .notify()
            .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        Ok(())
    }
    fn wait(&self, timeout: Duration) -> Result<bool> {
        let mut got = false;
        self.wake
            .timed_wait(|_| got = true, timeout)
            .map_err(|e| anyhow::anyhow!("wait: {e:?}"))?;
        Ok(got)
    }
}

struct FdBell {
    ring: RawFd,
    wake: RawFd,
}

impl Doorbell for FdBell {
    fn ring(&self) -> Result<()> {
        let one = 1u64;
        // SAFETY: writes 8 bytes from a live u64 to an eventfd this process owns.
        let n = unsafe { libc::write(self.ring, (&one as *const u64).cast(), 8) };
        if n != 8 {
            bail!("eventfd write: {}", std::io::Error::last_os_error());
        }
        Ok(())
    }
    fn wait(&self, timeout: Duration) -> Result<bool> {
        let mut pfd = libc::pollfd {
            fd: self.wake,
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd, count 1.
        let r = unsafe { libc::poll(&mut pfd, 1, ms) };
        if r < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                return Ok(false);
            }
            bail!("poll: {e}");
        }
        if r == 0 {
            return Ok(false);
        }
        let mut v = 0u64;
        // SAFETY: reads 8 bytes into a live u64 from an eventfd this process owns.
        let n = unsafe { libc::read(self.wake, (&mut v as *mut u64).cast(), 8) };
        Ok(n == 8)
    }
}

impl Drop for FdBell {
    fn drop(&mut self) {
        // SAFETY: both descriptors were opened by `eventfd()` for this bell and are closed
        // once, here (processes started later must not inherit them).
        unsafe {
            libc::close(self.ring);
            libc::close(self.wake);
        }
    }
}

fn eventfd() -> Result<RawFd> {
    // No EFD_CLOEXEC: the peer process inherits it.
    // SAFETY: plain eventfd(2).
    let fd = unsafe { libc::eventfd(0, 0) };
    if fd < 0 {
        bail!("eventfd: {}", std::io::Error::last_os_error());
    }
    Ok(fd)
}

fn event_bell(tag: &str, node: &str, ring: &str, wake: &str) -> Result<(Bus, EventBell)> {
    let bus = Bus::open(tag, node, DeliveryMode::Lossless, Duration::from_secs(1))?;
    let bell = EventBell {
        wake: bus.listener(&format!("x2c/{tag}/{wake}"))?,
        ring: bus.notifier(&format!("x2c/{tag}/{ring}"))?,
    };
    Ok((bus, bell))
}

/// Measures `wakes` wake-ups at `rate_hz`; spawns `x2c wake-peer` as the woken process.
pub fn run(kind: WakeKind, wakes: usize, rate_hz: f64) -> Result<WakeResult> {
    let tag = format!("wake{}{}", std::process::id(), kind.as_str());
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.args(["wake-peer", "--kind", kind.as_str(), "--tag", &tag])
        .args(["--wakes", &(wakes + WARMUP).to_string()])
        .stdout(Stdio::piped());
    // The listener exists before the peer can ring its hello.
    let (_bus, bell): (Option<Bus>, Box<dyn Doorbell>) = match kind {
        WakeKind::Event => {
            let (bus, bell) = event_bell(&tag, "x2c-wake-tx", "ping", "pong")?;
            (Some(bus), Box::new(bell))
        }
        WakeKind::Eventfd => {
            let (ping, pong) = (eventfd()?, eventfd()?);
            cmd.args([
                "--ping-fd",
                &ping.to_string(),
                "--pong-fd",
                &pong.to_string(),
            ]);
            (
                None,
                Box::new(FdBell {
                    ring: ping,
                    wake: pong,
                }),
            )
        }
    };
    let mut child = cmd.spawn().context("starting the wake peer")?;
    let result = (|| -> Result<Vec<u64>> {
        if !bell.wait(PEER_TIMEOUT)? {
            bail!("wake peer did not say hello within {PEER_TIMEOUT:?}");
        }
        let period_ns = if rate_hz > 0.0 {
            (1e9 / rate_hz) as u64
        } else {
            0
        };
        let total = wakes + WARMUP;
        let mut t0 = Vec::with_capacity(total);
        let start = monotonic_ns() + period_ns;
        for i in 0..total {
            if period_ns > 0 {
                sleep_until_ns(start + i as u64 * period_ns);
            }
            t0.push(monotonic_ns());
            bell.ring()?;
            if !bell.wait(PEER_TIMEOUT)? {
                bail!("wake peer did not answer wake {i}");
            }
        }
        Ok(t0)
    })();
    let t0 = match result {
        Ok(t) => t,
        Err(e) => {
            let _ = child.kill();
            let _ = child.wait();
            return Err(e);
        }
    };
    let t1: Vec<u64> = crate::bench::bus::peer_output(&mut child, "wake peer")?;
    if t1.len() != t0.len() {
        bail!("wake peer saw {} wakes, {} were sent", t1.len(), t0.len());
    }
    let mut ns: Vec<u64> = t0
        .iter()
        .zip(&t1)
        .skip(WARMUP)
        .map(|(a, b)| b.saturating_sub(*a))
        .collect();
    ns.sort_unstable();
    let us = |v: u64| v as f64 / 1000.0;
    Ok(WakeResult {
        kind,
        rate_hz,
        wakes: ns.len(),
        p50_us: us(percentile_sorted(&ns, 50.0)),
        p99_us: us(percentile_sorted(&ns, 99.0)),
        max_us: us(*ns.last().context("no wakes")?),
    })
}

/// The woken process: stamps every wake, rings back, prints the stamps as a JSON array.
/// The hidden `x2c wake-peer`: the woken side of one `x2c bench wake` row, a process of its
/// own (started by [`run`]).
#[derive(Debug, clap::Args)]
pub struct PeerArgs {
    #[arg(long, value_enum)]
    kind: WakeKind,
    #[arg(long)]
    tag: String,
    #[arg(long)]
    wakes: usize,
    #[arg(long)]
    ping_fd: Option<i32>,
    #[arg(long)]
    pong_fd: Option<i32>,
}

/// `x2c wake-peer`.
pub fn peer_cli(a: PeerArgs) -> Result<()> {
    peer(a.kind, &a.tag, a.wakes, a.ping_fd, a.pong_fd)
}

pub fn peer(
    kind: WakeKind,
    tag: &str,
    wakes: usize,
    ping_fd: Option<RawFd>,
    pong_fd: Option<RawFd>,
) -> Result<()> {
    let (_bus, bell): (Option<Bus>, Box<dyn Doorbell>) = match kind {
        WakeKind::Event => {
            let (bus, bell) = event_bell(tag, "x2c-wake-rx", "pong", "ping")?;
            (Some(bus), Box::new(bell))
        }
        WakeKind::Eventfd => (
            None,
            Box::new(FdBell {
                ring: pong_fd.context("--pong-fd")?,
                wake: ping_fd.context("--ping-fd")?,
            }),
        ),
    };
    bell.ring()?; // hello: this side's listener exists
    let mut t1 = Vec::with_capacity(wakes);
    while t1.len() < wakes {
        if !bell.wait(PEER_TIMEOUT)? {
            bail!("no wake within {PEER_TIMEOUT:?} after {} wakes", t1.len());
        }
        t1.push(monotonic_ns());
        bell.ring()?;
    }
    writeln!(std::io::stdout().lock(), "{}", serde_json::to_string(&t1)?)?;
    Ok(())
}

pub fn print_table(rows: &[WakeResult], out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "{:<8} {:>8} {:>7} {:>10} {:>10} {:>10}",
        "wake", "rate_hz", "wakes", "p50_us", "p99_us", "max_us"
    )?;
    for r in rows {
        writeln!(
            out,
            "{:<8} {:>8.0} {:>7} {:>10.1} {:>10.1} {:>10.1}",
            r.kind.as_str(),
            r.rate_hz,
            r.wakes,
            r.p50_us,
            r.p99_us,
            r.max_us
        )?;
    }
    Ok(())
}

/// One run of `x2c bench overhead`: the floor, then a demo, back to back.
#[derive(Debug, Clone, Serialize)]
pub struct OverheadRun {
    pub floor: Vec<WakeResult>,
    pub frames_captured: u64,
    pub controls_actuated: u64,
    pub lost: u64,
    pub latency_ms: crate::demo::Percentiles,
    pub overhead_ms: crate::demo::Percentiles,
    pub overhead_hops_ms: crate::demo::Hops,
    pub tick_late_ms: crate::demo::Percentiles,
    /// Three hops of the iceoryx2 event floor's p99, ms: what the overhead's p99 is compared to.
    pub three_event_hops_p99_ms: f64,
}

/// `x2c bench overhead`: `runs` x (the wake-up floor at `fps`, then `x2c demo --frames N --fps
/// F`), so the overhead is measured next to what this machine can do at all, in the same run.
pub fn overhead(runs: usize, frames: u64, fps: f64, wakes: usize) -> Result<Vec<OverheadRun>> {
    let mut out = Vec::with_capacity(runs);
    for run in 0..runs {
        let floor = vec![
            self::run(WakeKind::Event, wakes, fps)?,
            self::run(WakeKind::Eventfd, wakes, fps)?,
        ];
        let opts = crate::demo::DemoOptions {
            pipeline: format!("benchoh{}r{run}", std::process::id()),
            frames,
            fps,
            ..crate::demo::DemoOptions::default()
        };
        let r = crate::demo::run(&opts)?;
        let _ = std::fs::remove_dir_all(x2c_shared::config::runtime_dir(&opts.pipeline));
        out.push(OverheadRun {
            three_event_hops_p99_ms: 3.0 * floor[0].p99_us / 1000.0,
            floor,
            frames_captured: r.frames_captured,
            controls_actuated: r.controls_actuated,
            lost: r.lost,
            latency_ms: r.latency_ms,
            overhead_ms: r.overhead_ms,
            overhead_hops_ms: r.overhead_hops_ms,
            tick_late_ms: r.tick_late_ms,
        });
    }
    Ok(out)
}

pub fn print_overhead(runs: &[OverheadRun], out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "{:>3} {:>6} {:>5} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "run",
        "frames",
        "lost",
        "oh_p50",
        "oh_p99",
        "cw_p99",
        "wr_p99",
        "ra_p99",
        "ev_p99",
        "efd_p99",
        "3xev_p99"
    )?;
    for (i, r) in runs.iter().enumerate() {
        let h = &r.overhead_hops_ms;
        writeln!(
            out,
            "{:>3} {:>6} {:>5} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
            i,
            r.controls_actuated,
            r.lost,
            r.overhead_ms.p50,
            r.overhead_ms.p99,
            h.capture_warp.p99,
            h.warp_regress.p99,
            h.regress_actuate.p99,
            r.floor[0].p99_us / 1000.0,
            r.floor[1].p99_us / 1000.0,
            r.three_event_hops_p99_ms
        )?;
    }
    writeln!(out, "(ms; oh = capture->actuate overhead, cw/wr/ra = hops, ev/efd = one wake-up of an idle process: iceoryx2 event / eventfd)")?;
    Ok(())
}
