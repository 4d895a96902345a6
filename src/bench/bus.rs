//! `x2c bench bus`: one-way latency of a frame between two processes through x2c's bus layer
//! (iceoryx2, event-driven waiting on both sides) versus a Unix domain socket carrying the same
//! frames, flat out and at a fixed rate.
//!
//! Ping-pong: the sender stamps a frame (CLOCK_MONOTONIC, shared by both processes) and sends
//! it; the receiver records `receipt - stamp` and answers with a tiny ack; the sender waits
//! for the ack before the next frame (flat out) or for the next period (fixed rate). So every
//! sample is one frame in flight, never a queue. The stamp is taken when the frame's content
//! is ready to send: for the bus after the pixels are in the loaned sample (a producer renders
//! there anyway), for the socket right before `write` (the copy into the kernel is transport).

use std::io::{self, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::Serialize;
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::FrameHeader;
use x2c_shared::stats::percentile_sorted;
use x2c_shared::time::{monotonic_ns, sleep_until_ns};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    Bus,
    Uds,
}

#[derive(Debug, Clone, Serialize)]
pub struct LatencyResult {
    pub transport: Transport,
    pub rate_hz: f64,
    pub frames: usize,
    pub frame_bytes: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
}

fn summarize(
    transport: Transport,
    rate_hz: f64,
    frame_bytes: usize,
    mut ns: Vec<u64>,
) -> LatencyResult {
    ns.sort_unstable();
    let us = |v: u64| v as f64 / 1000.0;
    LatencyResult {
        transport,
        rate_hz,
        frames: ns.len(),
        frame_bytes,
        p50_us: us(percentile_sorted(&ns, 50.0)),
        p99_us: us(percentile_sorted(&ns, 99.0)),
        max_us: us(*ns.last().unwrap_or(&0)),
        mean_us: ns.iter().sum::<u64>() as f64 / ns.len().max(1) as f64 / 1000.0,
    }
}

const WARMUP: usize = 50;

/// The sender side; spawns `x2c bench-peer` as the receiving process.
pub fn run_pair(
    transport: Transport,
    frames: usize,
    rate_hz: f64,
    width: u32,
    height: u32,
) -> Result<LatencyResult> {
    let bytes = width as usize * height as usize * 3;
    let tag = format!(
        "bench{}{}",
        std::process::id(),
        if rate_hz > 0.0 { "r" } else { "f" }
    );
    let exe = std::env::current_exe()?;
    let sock = std::env::temp_dir().join(format!("x2c-{tag}.sock"));
    let _ = std::fs::remove_file(&sock);
    let listener = if transport == Transport::Uds {
        Some(UnixListener::bind(&sock)?)
    } else {
        None
    };
    let bus = if transport == Transport::Bus {
        Some(Bus::open(
            &tag,
            "x2c-bench-tx",
            DeliveryMode::Lossless,
            Duration::from_secs(5),
        )?)
    } else {
        None
    };
    let mut child = Command::new(exe)
        .args([
            "bench-peer",
            "--transport",
            match transport {
                Transport::Bus => "bus",
                Transport::Uds => "uds",
            },
        ])
        .args([
            "--tag",
            &tag,
            "--bytes",
            &bytes.to_string(),
            "--frames",
            &(frames + WARMUP).to_string(),
        ])
        .arg("--socket")
        .arg(&sock)
        .stdout(Stdio::piped())
        .spawn()?;
    let period_ns = if rate_hz > 0.0 {
        (1e9 / rate_hz) as u64
    } else {
        0
    };
    let total = frames + WARMUP;
    match (bus, listener) {
        (Some(bus), _) => {
            send_bus(&bus, &tag, bytes, total, period_ns)?;
            drop(bus);
        }
        (None, Some(listener)) => send_uds(listener, bytes, total, period_ns)?,
        (None, None) => unreachable!("one transport is always set up above"),
    }
    let lat = peer_output::<Vec<u64>>(&mut child, "bench peer");
    let _ = std::fs::remove_file(&sock);
    crate::cleanup::remove_leftovers(&tag);
    let lat = lat?;
    Ok(summarize(
        transport,
        rate_hz,
        bytes,
        lat.into_iter().skip(WARMUP).collect(),
    ))
}

/// The bus row's sending side: each frame waits for the peer's ack of it (one in flight).
fn send_bus(bus: &Bus, tag: &str, bytes: usize, total: usize, period_ns: u64) -> Result<()> {
    let tx = bus.frame_sender(&format!("x2c/{tag}/frames"), bytes)?;
    let ack = bus.receiver::<u64>(&format!("x2c/{tag}/ack"))?;
    // Answers the peer's handshake on `ack` while it waits (see `bus::ProducerLink::handshake`).
    tx.wait_for_consumers(1, Duration::from_secs(20))?;
    let start = monotonic_ns();
    for i in 0..total {
        if period_ns > 0 {
            sleep_until_ns(start + i as u64 * period_ns);
        }
        tx.send_with(bytes, |h, px| {
            px.fill(i as u8);
            *h = FrameHeader {
                seq: i as u64,
                capture_ns: monotonic_ns(),
                ..FrameHeader::default()
            };
        })?;
        loop {
            if let Some(seq) = ack.try_recv()? {
                if seq == i as u64 {
                    break;
                }
                continue;
            }
            ack.wait(Duration::from_millis(500));
        }
    }
    Ok(())
}

/// The socket row's sending side: the same frames (a 16-byte header: seq, stamp), each
/// written whole and acked.
fn send_uds(listener: UnixListener, bytes: usize, total: usize, period_ns: u64) -> Result<()> {
    let (mut conn, _) = listener.accept()?;
    set_buffers(&conn, bytes + 64);
    let mut frame = vec![0u8; 16 + bytes];
    let mut ackb = [0u8; 8];
    let start = monotonic_ns();
    for i in 0..total {
        if period_ns > 0 {
            sleep_until_ns(start + i as u64 * period_ns);
        }
        frame[16..].fill(i as u8);
        frame[0..8].copy_from_slice(&(i as u64).to_le_bytes());
        frame[8..16].copy_from_slice(&monotonic_ns().to_le_bytes());
        conn.write_all(&frame)?;
        conn.read_exact(&mut ackb)?;
    }
    Ok(())
}

/// Waits for a benchmark's peer process and parses the JSON array it printed on stdout.
pub(crate) fn peer_output<T: serde::de::DeserializeOwned>(
    child: &mut std::process::Child,
    what: &str,
) -> Result<T> {
    let mut out = String::new();
    child
        .stdout
        .take()
        .with_context(|| format!("{what} stdout"))?
        .read_to_string(&mut out)?;
    let status = child.wait()?;
    if !status.success() {
        bail!("{what} failed: {status}");
    }
    serde_json::from_str(out.trim()).with_context(|| format!("{what} output"))
}

fn set_buffers(s: &UnixStream, bytes: usize) {
    use std::os::fd::AsRawFd;
    let v = bytes as libc::c_int;
    for opt in [libc::SO_SNDBUF, libc::SO_RCVBUF] {
        // SAFETY: valid fd and a pointer to a c_int of the given size.
        unsafe {
            libc::setsockopt(
                s.as_raw_fd(),
                libc::SOL_SOCKET,
                opt,
                &v as *const _ as *const libc::c_void,
                std::mem::size_of::<libc::c_int>() as u32,
            );
        }
    }
}

/// The receiving process: records one-way latencies, prints them as a JSON array.
/// The hidden `x2c bench-peer`: the receiving side of one `x2c bench bus` row, a process of
/// its own (started by [`run_pair`]).
#[derive(Debug, clap::Args)]
pub struct PeerArgs {
    #[arg(long, value_enum)]
    transport: Transport,
    #[arg(long)]
    tag: String,
    #[arg(long)]
    bytes: usize,
    #[arg(long)]
    frames: usize,
    #[arg(long)]
    socket: std::path::PathBuf,
}

/// `x2c bench-peer`.
pub fn peer_cli(a: PeerArgs) -> Result<()> {
    peer(a.transport, &a.tag, a.bytes, a.frames, &a.socket)
}

pub fn peer(
    transport: Transport,
    tag: &str,
    bytes: usize,
    frames: usize,
    socket: &std::path::Path,
) -> Result<()> {
    let mut lat = Vec::with_capacity(frames);
    let mut checksum = 0u64;
    match transport {
        Transport::Bus => {
            let bus = Bus::open(
                tag,
                "x2c-bench-rx",
                DeliveryMode::Lossless,
                Duration::from_secs(5),
            )?;
            let rx = bus.frame_receiver(&format!("x2c/{tag}/frames"))?;
            let ack = bus.sender::<u64>(&format!("x2c/{tag}/ack"))?;
            ack.wait_for_consumers(1, Duration::from_secs(20))?;
            while lat.len() < frames {
                match rx.try_recv()? {
                    Some(s) => {
                        let now = monotonic_ns();
                        let h = *s.user_header();
                        lat.push(now.saturating_sub(h.capture_ns));
                        // Read the frame in place (first and last byte) so the pages are touched.
                        let p = s.payload();
                        checksum += p[0] as u64 + p[p.len() - 1] as u64;
                        drop(s);
                        ack.send(h.seq)?;
                    }
                    None => rx.wait(Duration::from_millis(500)),
                }
            }
        }
        Transport::Uds => {
            let mut conn = UnixStream::connect(socket)?;
            set_buffers(&conn, bytes + 64);
            let mut buf = vec![0u8; 16 + bytes];
            while lat.len() < frames {
                conn.read_exact(&mut buf)?;
                let now = monotonic_ns();
                let seq = u64::from_le_bytes(buf[0..8].try_into().expect("8 bytes"));
                let t = u64::from_le_bytes(buf[8..16].try_into().expect("8 bytes"));
                lat.push(now.saturating_sub(t));
                checksum += buf[16] as u64 + buf[buf.len() - 1] as u64;
                conn.write_all(&seq.to_le_bytes())?;
            }
        }
    }
    tracing::info!(frames = lat.len(), checksum, "frames received");
    writeln!(std::io::stdout().lock(), "{}", serde_json::to_string(&lat)?)?;
    Ok(())
}

pub fn print_table(rows: &[LatencyResult], out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "{:<5} {:>8} {:>7} {:>10} {:>10} {:>10} {:>10}",
        "bus", "rate_hz", "frames", "p50_us", "p99_us", "max_us", "mean_us"
    )?;
    for r in rows {
        let rate = if r.rate_hz > 0.0 {
            format!("{:.0}", r.rate_hz)
        } else {
            "flat".into()
        };
        let t = match r.transport {
            Transport::Bus => "bus",
            Transport::Uds => "uds",
        };
        writeln!(
            out,
            "{:<5} {:>8} {:>7} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
            t, rate, r.frames, r.p50_us, r.p99_us, r.max_us, r.mean_us
        )?;
    }
    Ok(())
}
