//! `x2c bench hosts`: what crossing hosts costs. Two "hosts" on this machine (two shared-memory
//! domains, a bridge each, Zenoh over 127.0.0.1), in one run:
//!
//! - one-way latency of a control vector and of a 512x512 RGB frame sent one at a time, across
//!   the bridges and, as the baseline, within one host's shared memory;
//! - 512x512 frames at a fixed rate (30 fps) across the bridges, lossless: frames lost, and the
//!   CPU both bridge processes used meanwhile.
//!
//! The bench process is the producer on host `a` and the consumer on host `b` (one monotonic
//! clock, so one-way latency is a plain difference). The two bridges are real `x2c-bridge`
//! processes started from a config this bench writes (capture and regress on `a`, warp and
//! actuate on `b`: frames and control vectors cross from `a` to `b`).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use x2c_shared::bus::{Bus, FrameReceiver, FrameSender, Receiver, Sender};
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{ControlMsg, FrameHeader, StageTimes, ALL_VALID, MODEL_ID_LEN};
use x2c_shared::schema::NUM_CONTROLS;
use x2c_shared::stats::percentile_sorted;
use x2c_shared::time::monotonic_ns;

#[derive(Debug, Clone, Serialize)]
pub struct LatencyRow {
    pub message: String,
    pub path: String,
    pub count: usize,
    pub bytes: usize,
    pub p50_us: f64,
    pub p99_us: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RateRow {
    pub frames: u64,
    pub fps: f64,
    pub bytes: usize,
    pub received: u64,
    /// Frames that never arrived (sequence gaps at the consumer, plus the receiving bridge's
    /// own count).
    pub lost: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    /// CPU time of both bridge processes over the run, as a share of one core.
    pub bridges_cpu_percent: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct HostsBench {
    pub latency: Vec<LatencyRow>,
    pub rate: RateRow,
}

const W: usize = 512;
const H: usize = 512;
const BYTES: usize = W * H * 3;
/// Longest wait for one message (a lost one fails the bench rather than hanging it).
const RECV_LIMIT: Duration = Duration::from_secs(10);

fn control(seq: u64) -> ControlMsg {
    ControlMsg {
        stream_id: 1,
        seq,
        capture_ns: monotonic_ns(),
        stages: [StageTimes::default(); 4],
        values: [0.5; NUM_CONTROLS],
        valid_mask: ALL_VALID,
        flags: 0,
        model_id: [0; MODEL_ID_LEN],
    }
}

fn frame(tx: &FrameSender, seq: u64) -> Result<()> {
    tx.send_with(BYTES, |h, px| {
        px.fill(seq as u8);
        *h = FrameHeader {
            stream_id: 1,
            seq,
            capture_ns: monotonic_ns(),
            width: W as u32,
            height: H as u32,
            stride: 3 * W as u32,
            pixel_format: 1,
            ..FrameHeader::default()
        };
    })?;
    Ok(())
}

// One-way latency is timed on this process's clock, send to receive, never from the message's
// stamp: the receiving bridge translates stamps into its host's clock by its offset estimate,
// and on one machine that estimate's error (tens to hundreds of microseconds under load) is as
// large as the latency itself - a fresh-clone CI run once measured p50 0 us (stamps "from the
// future", clamped), and the test failed.

/// Waits for the next control vector.
fn recv_control(rx: &Receiver<ControlMsg>) -> Result<()> {
    let deadline = Instant::now() + RECV_LIMIT;
    loop {
        if rx.try_recv()?.is_some() {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!("a control vector did not arrive within {RECV_LIMIT:?}");
        }
        rx.wait(Duration::from_millis(5));
    }
}

/// Waits for the next frame; its seq.
fn recv_frame(rx: &FrameReceiver) -> Result<u64> {
    let deadline = Instant::now() + RECV_LIMIT;
    loop {
        if let Some(s) = rx.try_recv()? {
            return Ok(s.user_header().seq);
        }
        if Instant::now() > deadline {
            bail!("a frame did not arrive within {RECV_LIMIT:?}");
        }
        rx.wait(Duration::from_millis(5));
    }
}

fn row(message: &str, path: &str, bytes: usize, mut ns: Vec<u64>) -> LatencyRow {
    ns.sort_unstable();
    LatencyRow {
        message: message.into(),
        path: path.into(),
        count: ns.len(),
        bytes,
        p50_us: percentile_sorted(&ns, 50.0) as f64 / 1e3,
        p99_us: percentile_sorted(&ns, 99.0) as f64 / 1e3,
    }
}

/// The two-host config this bench runs, in its own scratch directory.
fn write_config(pipeline: &str) -> Result<PathBuf> {
    let dir = x2c_shared::config::runtime_dir(pipeline);
    std::fs::create_dir_all(&dir)?;
    let ports = crate::demo::free_loopback_ports::<2>()?;
    let text = format!(
        "# written by `x2c bench hosts`\n[pipeline]\nname = \"{pipeline}\"\nmode = \"lossless\"\n\n[hosts.a]\nzenoh = \"tcp/127.0.0.1:{}\"\n\n[hosts.b]\nzenoh = \"tcp/127.0.0.1:{}\"\n\n[capture]\nhost = \"a\"\nsource = \"synthetic\"\nfps = 30\nwidth = {W}\nheight = {H}\n\n[warp]\nhost = \"b\"\n\n[regress]\nhost = \"a\"\nmodel = \"unused.onnx\"\n\n[actuate]\nhost = \"b\"\n",
        ports[0], ports[1]
    );
    let path = dir.join("bench-hosts.toml");
    std::fs::write(&path, text)?;
    Ok(path)
}

/// A bridge child process, stopped when dropped.
struct Bridge(std::process::Child);

impl Bridge {
    fn start(config: &std::path::Path, host: &str) -> Result<Bridge> {
        let bin = crate::supervisor::bin_dir()?.join(crate::bridge::BINARY);
        let child = std::process::Command::new(&bin)
            .args(["--host", host, "--config"])
            .arg(config)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok(Bridge(child))
    }

    /// User + system CPU time so far, in clock ticks (`/proc/<pid>/stat` fields 14, 15).
    fn cpu_ticks(&self) -> u64 {
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{}/stat", self.0.id())) else {
            return 0;
        };
        let rest = stat.rsplit(')').next().unwrap_or("");
        let f: Vec<u64> = rest
            .split_whitespace()
            .skip(11)
            .take(2)
            .filter_map(|x| x.parse().ok())
            .collect();
        f.iter().sum()
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        // SAFETY: plain kill(2) of our own child, not yet reaped.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

/// Until the bridges connect and the remote consumers exist, the producers' handshakes wait;
/// the consumer ports are this process's, so they are answered here between tries.
fn connect(
    ctl_tx: &Sender<ControlMsg>,
    frame_tx: &FrameSender,
    ctl_rx: &Receiver<ControlMsg>,
    frame_rx: &FrameReceiver,
) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut ctl_ok = false;
    let mut frame_ok = false;
    while !(ctl_ok && frame_ok) {
        let _ = ctl_rx.try_recv()?;
        let _ = frame_rx.try_recv()?;
        ctl_ok = ctl_ok
            || ctl_tx
                .wait_for_consumers(1, Duration::from_millis(10))
                .is_ok();
        frame_ok = frame_ok
            || frame_tx
                .wait_for_consumers(1, Duration::from_millis(10))
                .is_ok();
        if Instant::now() > deadline {
            bail!("the bridges did not connect within 60 s");
        }
    }
    Ok(())
}

/// The two latency rows of one path: `messages` control vectors, then `frames` frames, each
/// sent only once the previous one arrived.
fn one_at_a_time(
    path: &str,
    (ctl_tx, ctl_rx, frame_tx, frame_rx): (
        &Sender<ControlMsg>,
        &Receiver<ControlMsg>,
        &FrameSender,
        &FrameReceiver,
    ),
    messages: usize,
    frames: usize,
) -> Result<[LatencyRow; 2]> {
    let mut ns = Vec::new();
    for i in 0..messages {
        let sent_ns = monotonic_ns();
        ctl_tx.send(control(i as u64))?;
        recv_control(ctl_rx)?;
        ns.push(monotonic_ns() - sent_ns);
    }
    let controls = row(
        "control vector",
        path,
        std::mem::size_of::<ControlMsg>(),
        ns,
    );
    let mut ns = Vec::new();
    for i in 0..frames {
        let sent_ns = monotonic_ns();
        frame(frame_tx, i as u64)?;
        recv_frame(frame_rx)?;
        ns.push(monotonic_ns() - sent_ns);
    }
    Ok([controls, row("512x512 frame", path, BYTES, ns)])
}

pub fn run(messages: usize, frames: usize, rate_frames: u64, fps: f64) -> Result<HostsBench> {
    let pipeline = format!("bench-hosts-{}", std::process::id());
    let config = write_config(&pipeline)?;
    let timeout = Duration::from_secs(2);
    let names = x2c_shared::bus::ServiceNames::new(&pipeline);
    let mut latency = Vec::new();

    // Baseline: the same messages within one host's shared memory.
    {
        let one = Bus::open_on(
            &pipeline,
            Some("solo"),
            "x2c-bench",
            DeliveryMode::Lossless,
            timeout,
        )?;
        let ctl_rx = one.receiver::<ControlMsg>(&names.controls())?;
        let frame_rx = one.frame_receiver(&names.frames())?;
        let ctl_tx = one.sender::<ControlMsg>(&names.controls())?;
        let frame_tx = one.frame_sender(&names.frames(), BYTES)?;
        connect(&ctl_tx, &frame_tx, &ctl_rx, &frame_rx)?;
        let io = (&ctl_tx, &ctl_rx, &frame_tx, &frame_rx);
        latency.extend(one_at_a_time("one host (iceoryx2)", io, messages, frames)?);
    }

    // Across the bridges: the consumers on host b first (their bridge waits for them).
    let bus_b = Bus::open_on(
        &pipeline,
        Some("b"),
        "x2c-bench-b",
        DeliveryMode::Lossless,
        timeout,
    )?;
    let ctl_rx = bus_b.receiver::<ControlMsg>(&names.controls())?;
    let frame_rx = bus_b.frame_receiver(&names.frames())?;
    let bridges = [Bridge::start(&config, "b")?, Bridge::start(&config, "a")?];
    let bus_a = Bus::open_on(
        &pipeline,
        Some("a"),
        "x2c-bench-a",
        DeliveryMode::Lossless,
        timeout,
    )?;
    let ctl_tx = bus_a.sender::<ControlMsg>(&names.controls())?;
    let frame_tx = bus_a.frame_sender(&names.frames(), BYTES)?;
    connect(&ctl_tx, &frame_tx, &ctl_rx, &frame_rx)?;
    let io = (&ctl_tx, &ctl_rx, &frame_tx, &frame_rx);
    latency.extend(one_at_a_time(
        "across the bridges (Zenoh, loopback)",
        io,
        messages,
        frames,
    )?);

    // A fixed rate, lossless: the producer sends on its schedule, the consumer drains.
    let period = Duration::from_secs_f64(1.0 / fps.max(1.0));
    let cpu0: u64 = bridges.iter().map(Bridge::cpu_ticks).sum();
    let t0 = Instant::now();
    let first = frames as u64;
    let mut next = Instant::now();
    let mut sent = 0u64;
    let mut received = 0u64;
    let mut gaps = 0u64;
    let mut expect = first;
    let mut ns = Vec::new();
    let mut sent_ns = std::collections::HashMap::new();
    let tick = crossbeam_channel::tick(Duration::from_millis(1));
    let end_limit =
        Instant::now() + Duration::from_secs_f64(rate_frames as f64 / fps.max(1.0) + 30.0);
    while !(sent == rate_frames && received + gaps >= rate_frames) {
        if sent < rate_frames && Instant::now() >= next {
            sent_ns.insert(first + sent, monotonic_ns());
            frame(&frame_tx, first + sent)?;
            sent += 1;
            next += period;
        }
        while let Some(s) = frame_rx.try_recv()? {
            let h = s.user_header();
            if let Some(t) = sent_ns.remove(&h.seq) {
                ns.push(monotonic_ns().saturating_sub(t));
            }
            gaps += h.seq.saturating_sub(expect);
            expect = h.seq + 1;
            received += 1;
        }
        if Instant::now() > end_limit {
            break;
        }
        let _ = tick.recv();
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let cpu1: u64 = bridges.iter().map(Bridge::cpu_ticks).sum();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let mut sorted = ns.clone();
    sorted.sort_unstable();
    let rate = RateRow {
        frames: sent,
        fps,
        bytes: BYTES,
        received,
        lost: rate_frames - received,
        p50_us: percentile_sorted(&sorted, 50.0) as f64 / 1e3,
        p99_us: percentile_sorted(&sorted, 99.0) as f64 / 1e3,
        bridges_cpu_percent: 100.0 * (cpu1 - cpu0) as f64 / hz / wall_s,
    };
    drop(bridges);
    crate::cleanup::reap_dead_nodes(&x2c_shared::bus::domain(&pipeline, Some("a")));
    crate::cleanup::reap_dead_nodes(&x2c_shared::bus::domain(&pipeline, Some("b")));
    let _ = std::fs::remove_dir_all(x2c_shared::config::runtime_dir(&pipeline));
    Ok(HostsBench { latency, rate })
}

pub fn print_table(b: &HostsBench) {
    println!("| message | path | count | p50 (us) | p99 (us) |");
    println!("|---|---|---|---|---|");
    for r in &b.latency {
        println!(
            "| {} | {} | {} | {:.1} | {:.1} |",
            r.message, r.path, r.count, r.p50_us, r.p99_us
        );
    }
    let r = &b.rate;
    println!(
        "512x512 frames at {} fps across the bridges, lossless: {} sent, {} received, {} lost; latency p50 {:.1} us, p99 {:.1} us; both bridges {:.1} % of one core",
        r.fps, r.frames, r.received, r.lost, r.p50_us, r.p99_us, r.bridges_cpu_percent
    );
}
