//! `x2c bench hosts`: what crossing hosts costs. Two "hosts" on this machine (two shared-memory
//! domains, a bridge each, Zenoh over 127.0.0.1), in one run:
//!
//! - one-way latency of a control vector and of a 512x512 RGB frame sent one at a time, across
//!   the bridges and, as the baseline, within one host's shared memory;
//! - 512x512 frames at a fixed rate (30 fps) across the bridges, lossless: frames lost, and the
//!   CPU both bridge processes used meanwhile; a control vector sent just after each frame, so
//!   that it crosses while that frame does (what a vector pays for sharing the way, the hosts'
//!   cores and the bridges with frames), hop by hop as the paced vectors are;
//! - the floors, in the same run: Zenoh alone (two processes with the bridges'
//!   own configurations - endpoints, logins, access control - and no bridge, the same keys,
//!   priorities and congestion control), and the wake-up floor (`x2c bench wake`'s two rows);
//! - control vectors paced at the pipeline's 30 Hz across the bridges (the one-at-a-time rows
//!   send the next as soon as the last arrives, which a pipeline never does), and the same
//!   vectors hop by hop from the stamps both bridges keep when `X2C_BRIDGE_HOPS` names a folder
//!   (`x2c_shared::hops`; a bridge that keeps none leaves the hop rows out);
//! - both bridges idle, then at 30 fps: CPU and wake-ups (voluntary and involuntary context
//!   switches of all their threads, `/proc/<pid>/task/*/status`), each bridge with its frames
//!   lane's process (`x2c_bridge::lane`, found in `/proc/<pid>/task/*/children`). CPU is the
//!   threads' run time in nanoseconds (`/proc/<pid>/task/*/schedstat`), not `/proc/<pid>/stat`'s
//!   10 ms ticks, which over a 10 s idle window made 0.1 % of a core one tick.
//!
//! The bench process is the producer on host `a` and the consumer on host `b` (one monotonic
//! clock, so one-way latency is a plain difference). The two bridges are real `x2c-bridge`
//! processes started from a config this bench writes (capture and regress on `a`, warp and
//! actuate on `b`: frames and control vectors cross from `a` to `b`).

use std::collections::HashMap;
use std::io::{self, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use x2c_shared::bus::{Bus, FrameReceiver, FrameSender, Receiver, Sender};
use x2c_shared::config::{CaptureSection, DeliveryMode, PipelineConfig, SourceKind};
use x2c_shared::hosts::HostEntry;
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

/// One bridge process over a stretch of the run.
#[derive(Debug, Clone, Serialize)]
pub struct BridgeLoad {
    pub host: String,
    pub phase: String,
    pub seconds: f64,
    /// CPU time as a share of one core.
    pub cpu_percent: f64,
    /// Context switches of all its threads per second (each one a thread put to sleep or
    /// preempted, so an upper bound of its wake-ups).
    pub wakeups_per_s: f64,
    pub threads: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct HostsBench {
    pub latency: Vec<LatencyRow>,
    pub rate: RateRow,
    /// Vectors sent while a frame of the fixed-rate run was in transit.
    pub vectors_with_frames: LatencyRow,
    /// Vectors paced at `fps` across the bridges.
    pub paced: LatencyRow,
    /// The paced vectors hop by hop, from the bridges' stamps (`x2c_shared::hops`): empty for
    /// a bridge that keeps none.
    pub paced_hops: Vec<LatencyRow>,
    /// The vectors sent just after each frame, hop by hop (empty as `paced_hops` is): where a
    /// vector that crosses beside a frame waits.
    pub with_frames_hops: Vec<LatencyRow>,
    /// Zenoh alone: a vector and a frame paced at `fps`, session to session.
    pub zenoh_alone: Vec<LatencyRow>,
    pub wake_floor: Vec<crate::bench::wake::WakeResult>,
    pub bridges: Vec<BridgeLoad>,
}

const W: usize = 512;
const H: usize = 512;
const BYTES: usize = W * H * 3;
/// How long the bridges settle after connecting before the idle window opens: their clocks
/// are asked at the fast, then the working period until one passes with no data crossing
/// (then every 2 s, `x2c-bridge`'s `CLOCK_PERIOD_IDLE`); that start is not idling.
const IDLE_SETTLE: Duration = Duration::from_secs(2);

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

/// The two-host config this bench runs, in its own scratch directory (`name`: the file).
fn write_config(pipeline: &str, name: &str) -> Result<PathBuf> {
    let dir = x2c_shared::config::runtime_dir(pipeline);
    std::fs::create_dir_all(&dir)?;
    // Each host's control endpoint, and its frames endpoint (frames cross both ways here).
    let ports = crate::demo::free_loopback_ports::<4>()?;
    let mut capture = CaptureSection::new(SourceKind::Synthetic, 30.0);
    (capture.width, capture.height) = (W as u32, H as u32);
    capture.host = Some("a".into());
    let mut cfg = PipelineConfig::new(pipeline, DeliveryMode::Lossless, capture)?;
    for (host, port, frames) in [("a", ports[0], ports[2]), ("b", ports[1], ports[3])] {
        let mut entry = HostEntry::at(&format!("tcp/127.0.0.1:{port}"));
        entry.frames = Some(format!("tcp/127.0.0.1:{frames}"));
        cfg.hosts.insert(host.into(), entry);
    }
    cfg.warp.host = Some("b".into());
    cfg.regress.host = Some("a".into());
    cfg.regress.model = "unused.onnx".into();
    cfg.actuate.host = Some("b".into());
    let path = dir.join(name);
    cfg.write(&path, "written by `x2c bench hosts`")?;
    Ok(path)
}

/// A bridge child process, stopped when dropped.
struct Bridge(std::process::Child);

impl Bridge {
    /// `hops`: where it writes its hop stamps at its stop.
    fn start(
        bin: &std::path::Path,
        config: &std::path::Path,
        host: &str,
        hops: &std::path::Path,
    ) -> Result<Bridge> {
        let child = std::process::Command::new(bin)
            .args(["--host", host, "--config"])
            .arg(config)
            .env(x2c_shared::hops::ENV, hops)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok(Bridge(child))
    }

    /// The bridge's process and the ones it started (its frames lane's, `x2c_bridge::lane`):
    /// a bridge's cost is both's.
    fn pids(&self) -> Vec<u32> {
        let root = self.0.id();
        let mut pids = vec![root];
        pids.extend(x2c_shared::runtime::children_of_pid(root));
        pids
    }

    /// Its threads' counters so far, summed over the threads alive now of its processes (a
    /// thread that ended takes its counts with it: the idle window's threads stay, see
    /// `threads`).
    fn counters(&self) -> Counters {
        let mut c = Counters::default();
        let tasks = self.pids().into_iter().flat_map(|pid| {
            std::fs::read_dir(format!("/proc/{pid}/task"))
                .into_iter()
                .flatten()
                .flatten()
        });
        for t in tasks {
            let Ok(status) = std::fs::read_to_string(t.path().join("status")) else {
                continue;
            };
            c.threads += 1;
            c.switches += status
                .lines()
                .filter(|l| {
                    l.starts_with("voluntary_ctxt_switches")
                        || l.starts_with("nonvoluntary_ctxt_switches")
                })
                .filter_map(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
                .sum::<u64>();
            // schedstat: time on a CPU (ns), time waiting for one, time slices.
            c.cpu_ns += std::fs::read_to_string(t.path().join("schedstat"))
                .ok()
                .and_then(|s| s.split_whitespace().next()?.parse::<u64>().ok())
                .unwrap_or(0);
        }
        c
    }
}

/// A bridge's threads' counters at one moment ([`Bridge::counters`]).
#[derive(Default)]
struct Counters {
    /// Context switches, voluntary and not: each is a wake-up or a preemption.
    switches: u64,
    /// Time on a CPU, user and system.
    cpu_ns: u64,
    threads: usize,
}

impl Drop for Bridge {
    fn drop(&mut self) {
        // SAFETY: plain kill(2) of our own child, not yet reaped.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

/// Until the bridges connect and the remote consumers exist, the producers' handshakes wait;
/// the frame consumer port is this thread's, so it is answered here between tries (the control
/// consumer's thread answers its own).
fn connect(
    ctl_tx: &Sender<ControlMsg>,
    frame_tx: &FrameSender,
    ctl_rx: Option<&Receiver<ControlMsg>>,
    frame_rx: &FrameReceiver,
) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut ctl_ok = false;
    let mut frame_ok = false;
    while !(ctl_ok && frame_ok) {
        if let Some(rx) = ctl_rx {
            let _ = rx.try_recv()?;
        }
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

/// Waits for the next control vector; when it arrived (monotonic ns).
type RecvControl<'a> = &'a dyn Fn() -> Result<u64>;

/// The two latency rows of one path: `messages` control vectors, then `frames` frames, each
/// sent only once the previous one arrived.
fn one_at_a_time(
    path: &str,
    (ctl_tx, recv_ctl, frame_tx, frame_rx): (
        &Sender<ControlMsg>,
        RecvControl,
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
        ns.push(recv_ctl()?.saturating_sub(sent_ns));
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

/// Host `b`'s control consumer in its own thread (its own node: ports are not thread-safe),
/// so a vector's arrival is stamped when its listener wakes, whatever the bench's main loop is
/// doing: (seq, arrival ns) per vector. It also holds the set's other consumers of what
/// crosses (host `a`'s of the warped frames, regress's input; host `b`'s of the ground truth),
/// so that each bridge sees its consumers as in a real set instead of waiting for them (which
/// polls).
struct ControlConsumer {
    arrivals: crossbeam_channel::Receiver<(u64, u64)>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
}

impl ControlConsumer {
    fn start(pipeline: &str, timeout: Duration) -> Result<ControlConsumer> {
        use std::sync::atomic::{AtomicBool, Ordering};
        let (tx, arrivals) = crossbeam_channel::bounded(4096);
        let (ready_tx, ready) = crossbeam_channel::bounded::<Result<()>>(1);
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let (p, st) = (pipeline.to_string(), stop.clone());
        let thread = std::thread::spawn(move || -> Result<()> {
            let names = x2c_shared::bus::ServiceNames::new(&p);
            let opened = Bus::open_on(
                &p,
                Some("b"),
                "x2c-bench-b-ctl",
                DeliveryMode::Lossless,
                timeout,
            )
            .and_then(|bus| {
                let rx = bus.receiver::<ControlMsg>(&names.controls())?;
                let truth =
                    bus.advisory_receiver::<x2c_shared::msg::GroundTruthMsg>(&names.truth())?;
                Ok((bus, rx, truth))
            })
            .and_then(|(bus, rx, truth)| {
                let a = Bus::open_on(
                    &p,
                    Some("a"),
                    "x2c-bench-a-warped",
                    DeliveryMode::Lossless,
                    timeout,
                )?;
                let warped = a.frame_receiver(&names.warped())?;
                Ok((bus, rx, truth, a, warped))
            });
            let (_bus, rx, truth, _a, warped) = match opened {
                Ok(v) => {
                    let _ = ready_tx.send(Ok(()));
                    v
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(anyhow::anyhow!("{e:#}")));
                    return Ok(());
                }
            };
            while !st.load(Ordering::Relaxed) {
                while let Some(m) = rx.try_recv()? {
                    let _ = tx.try_send((m.seq, monotonic_ns()));
                }
                while warped.try_recv()?.is_some() {}
                while truth.try_recv()?.is_some() {}
                rx.wait(Duration::from_millis(20));
            }
            Ok(())
        });
        ready
            .recv_timeout(Duration::from_secs(30))
            .context("the control consumer did not start")??;
        Ok(ControlConsumer {
            arrivals,
            stop,
            thread: Some(thread),
        })
    }

    fn next(&self) -> Result<u64> {
        self.next_seq().map(|(_, t)| t)
    }

    /// The next vector's `seq` and when it was taken.
    fn next_seq(&self) -> Result<(u64, u64)> {
        match self.arrivals.recv_timeout(RECV_LIMIT) {
            Ok(a) => Ok(a),
            Err(_) => bail!("a control vector did not arrive within {RECV_LIMIT:?}"),
        }
    }
}

impl Drop for ControlConsumer {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A bridge's counters at one moment.
struct Snapshot {
    at: Instant,
    counters: Counters,
}

fn snapshot(b: &Bridge) -> Snapshot {
    Snapshot {
        at: Instant::now(),
        counters: b.counters(),
    }
}

fn load(host: &str, phase: &str, a: &Snapshot, b: &Snapshot) -> BridgeLoad {
    let s = (b.at - a.at).as_secs_f64().max(1e-3);
    BridgeLoad {
        host: host.into(),
        phase: phase.into(),
        seconds: s,
        cpu_percent: 100.0 * b.counters.cpu_ns.saturating_sub(a.counters.cpu_ns) as f64 / 1e9 / s,
        wakeups_per_s: b.counters.switches.saturating_sub(a.counters.switches) as f64 / s,
        threads: b.counters.threads,
    }
}

/// Zenoh alone (see the module docs), from `x2c-bridge --floor` on a config of its own ports.
fn zenoh_alone(
    pipeline: &str,
    messages: usize,
    frames: usize,
    fps: f64,
) -> Result<Vec<LatencyRow>> {
    let config = write_config(pipeline, "bench-hosts-zenoh.toml")?;
    let bin = crate::procs::bin_dir()?.join(crate::bridge::BINARY);
    let mut cmd = std::process::Command::new(&bin);
    cmd.args(["--host", "a", "--config"])
        .arg(&config)
        .args([
            "--floor",
            &messages.to_string(),
            "--floor-frames",
            &frames.to_string(),
        ])
        .args(["--floor-fps", &fps.to_string()])
        .stdin(std::process::Stdio::null());
    let out = cmd
        .output()
        .with_context(|| format!("starting {}", bin.display()))?;
    if !out.status.success() {
        bail!(
            "{} --floor failed: {}",
            bin.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap_or(""))
        .with_context(|| format!("{} --floor printed {text:?}", bin.display()))?;
    let samples = |k: &str| -> Vec<u64> {
        v[k].as_array()
            .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
            .unwrap_or_default()
    };
    let path = format!("Zenoh alone (two sessions, loopback), paced at {fps} Hz");
    Ok(vec![
        row(
            "control vector",
            &path,
            std::mem::size_of::<ControlMsg>(),
            samples("control_ns"),
        ),
        row("512x512 frame", &path, BYTES, samples("frame_ns")),
    ])
}

/// What one run measures, and for how long (`x2c bench hosts`'s flags).
#[derive(Debug, Clone, clap::Args)]
pub struct HostsOptions {
    /// Control vectors per latency row (one at a time, paced, Zenoh alone, the wake floor).
    #[arg(long, default_value_t = 200)]
    pub messages: usize,
    /// Frames per one-at-a-time and Zenoh-alone row.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Frames of the fixed-rate run.
    #[arg(long, default_value_t = 300)]
    pub rate_frames: u64,
    /// Rate of the fixed-rate run, the paced vectors and the floors.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Seconds both bridges are watched idle (CPU, wake-ups).
    #[arg(long, default_value_t = 10.0)]
    pub idle_s: f64,
    /// The x2c-bridge binary under test (default: the one beside x2c), e.g. another build's,
    /// measured against the same floors; Zenoh alone always runs the one beside x2c. It must
    /// read this bench's config: a bridge older than the frames lane (03af842) does not know
    /// `frames` (run that build's own `x2c bench hosts` instead).
    #[arg(long)]
    pub bridge: Option<PathBuf>,
}

/// Runs the whole benchmark: the floors, the one-host baseline, then across two bridges idle,
/// one at a time, paced and at a fixed rate with vectors in between.
pub fn run(o: HostsOptions) -> Result<HostsBench> {
    let bridge_bin = match &o.bridge {
        Some(b) => b.clone(),
        None => crate::procs::bin_dir()?.join(crate::bridge::BINARY),
    };
    let pipeline = format!("bench-hosts-{}", std::process::id());
    // The floors first, while nothing else runs.
    let wake_floor = vec![
        crate::bench::wake::run(crate::bench::wake::WakeKind::Event, o.messages, o.fps)?,
        crate::bench::wake::run(crate::bench::wake::WakeKind::Eventfd, o.messages, o.fps)?,
    ];
    let zenoh_alone = zenoh_alone(&pipeline, o.messages, o.frames, o.fps)?;
    let mut latency = one_host(&pipeline, o.messages, o.frames)?;
    let result = Crossing::start(&pipeline, &bridge_bin).and_then(|c| {
        let mut bridge_loads = c.idle(o.idle_s);
        let recv = || c.consumer.next();
        let io = (&c.ctl_tx, &recv as RecvControl, &c.frame_tx, &c.frame_rx);
        latency.extend(one_at_a_time(
            "across the bridges (Zenoh, loopback)",
            io,
            o.messages,
            o.frames,
        )?);
        let (paced, paced_ends) = c.paced(o.messages, o.fps)?;
        let (rate, at_rate, vectors_with_frames, rate_ends) = c.fixed_rate(&o)?;
        bridge_loads.extend(at_rate);
        Ok((
            HostsBench {
                latency,
                rate,
                vectors_with_frames,
                paced,
                paced_hops: Vec::new(),
                with_frames_hops: Vec::new(),
                zenoh_alone,
                wake_floor,
                bridges: bridge_loads,
            },
            (paced_ends, rate_ends),
        ))
    });
    // The bridges have stopped (`Crossing` dropped): their hop stamps are written.
    let result = result.map(|(mut b, (paced, rate))| {
        let stamps = Stamps::read(&hops_dir(&pipeline));
        b.paced_hops = stamps.hops(&paced, "paced");
        b.with_frames_hops = stamps.hops(&rate, "just after a frame,");
        b
    });
    for h in ["a", "b", "solo"] {
        crate::cleanup::remove_leftovers(&x2c_shared::bus::domain(&pipeline, Some(h)));
    }
    let _ = std::fs::remove_dir_all(x2c_shared::config::runtime_dir(&pipeline));
    result
}

/// The first paced vector's `seq` (the one-at-a-time rows use lower ones).
const PACED_SEQ: u64 = 10_000;

/// One vector at the bench's ends: its `seq`, when it was sent on host a and taken on b.
#[derive(Debug, Clone, Copy)]
struct Ends {
    seq: u64,
    sent_ns: u64,
    taken_ns: u64,
}

/// Where the bridges write their hop stamps.
/// The vectors' crossing end to end, sent on host a to taken on b.
fn vectors_row(path: &str, ends: &[Ends]) -> LatencyRow {
    let ns = ends
        .iter()
        .map(|e| e.taken_ns.saturating_sub(e.sent_ns))
        .collect();
    row("control vector", path, size_of::<ControlMsg>(), ns)
}

fn hops_dir(pipeline: &str) -> PathBuf {
    x2c_shared::config::runtime_dir(pipeline).join("hops")
}

/// Both bridges' hop stamps, read once: host a sends the vectors, host b delivers them.
struct Stamps {
    /// (woke, put, put done) by the bridges' sequence number; only vectors whose sending
    /// thread slept first (one that did not has no wake-up to split off).
    sent: HashMap<u64, (u64, u64, u64)>,
    /// (the bridges' sequence number, arrived, publish) by the vector's own `seq`.
    delivered: HashMap<u64, (u64, u64, u64)>,
}

impl Stamps {
    /// Empty for a bridge that keeps no stamps.
    fn read(dir: &std::path::Path) -> Stamps {
        use x2c_shared::hops::Row;
        let rows = |h: &str| -> Vec<Row> {
            std::fs::read_to_string(dir.join(format!("{h}.hops")))
                .map(|t| t.lines().filter_map(Row::parse).collect())
                .unwrap_or_default()
        };
        let mut stamps = Stamps {
            sent: HashMap::new(),
            delivered: HashMap::new(),
        };
        for r in rows("a").into_iter().chain(rows("b")) {
            match r {
                Row::Sent {
                    seq,
                    woke_ns,
                    put_ns,
                    put_done_ns,
                } if woke_ns != 0 => {
                    stamps.sent.insert(seq, (woke_ns, put_ns, put_done_ns));
                }
                Row::Delivered {
                    seq,
                    msg_seq,
                    arrived_ns,
                    publish_ns,
                } => {
                    stamps
                        .delivered
                        .insert(msg_seq, (seq, arrived_ns, publish_ns));
                }
                Row::Sent { .. } => {}
            }
        }
        stamps
    }

    /// Vectors' crossing, hop by hop (`ends`: the paced ones or those just after each frame,
    /// named by `what`): the bench's ends joined with the stamps by the vector's `seq` and the
    /// bridges' own sequence number. Only vectors with every stamp count; no rows at all
    /// without stamps.
    fn hops(&self, ends: &[Ends], what: &str) -> Vec<LatencyRow> {
        const HOPS: [&str; 6] = [
            "hop 1: sent -> the sending bridge's thread awake (iceoryx2 wake-up)",
            "hop 2: awake -> its put begins (take, admission, credit)",
            "hop 3: put begins -> returns (Zenoh, on the sending thread)",
            "hop 4: put begins -> the receiving bridge's callback (Zenoh across)",
            "hop 5: callback -> its publish begins (judge, clock)",
            "hop 6: publish begins -> taken by the consumer (iceoryx2 publish, wake-up)",
        ];
        let mut ns: [Vec<u64>; 6] = Default::default();
        for e in ends {
            let Some(&(seq, arrived, publish)) = self.delivered.get(&e.seq) else {
                continue;
            };
            let Some(&(woke, put, put_done)) = self.sent.get(&seq) else {
                continue;
            };
            let hops = [
                woke.saturating_sub(e.sent_ns),
                put.saturating_sub(woke),
                put_done.saturating_sub(put),
                arrived.saturating_sub(put),
                publish.saturating_sub(arrived),
                e.taken_ns.saturating_sub(publish),
            ];
            for (v, h) in ns.iter_mut().zip(hops) {
                v.push(h);
            }
        }
        if ns[0].is_empty() {
            return Vec::new();
        }
        HOPS.iter()
            .zip(ns)
            .map(|(name, v)| {
                let path = format!("{what} {name}");
                row("control vector", &path, size_of::<ControlMsg>(), v)
            })
            .collect()
    }
}

/// The baseline: the same messages within one host's shared memory (domain `solo`).
fn one_host(pipeline: &str, messages: usize, frames: usize) -> Result<Vec<LatencyRow>> {
    let names = x2c_shared::bus::ServiceNames::new(pipeline);
    let one = Bus::open_on(
        pipeline,
        Some("solo"),
        "x2c-bench",
        DeliveryMode::Lossless,
        BUS_TIMEOUT,
    )?;
    let ctl_rx = one.receiver::<ControlMsg>(&names.controls())?;
    let frame_rx = one.frame_receiver(&names.frames())?;
    let ctl_tx = one.sender::<ControlMsg>(&names.controls())?;
    let frame_tx = one.frame_sender(&names.frames(), BYTES)?;
    connect(&ctl_tx, &frame_tx, Some(&ctl_rx), &frame_rx)?;
    let recv = || -> Result<u64> {
        recv_control(&ctl_rx)?;
        Ok(monotonic_ns())
    };
    let io = (&ctl_tx, &recv as RecvControl, &frame_tx, &frame_rx);
    Ok(one_at_a_time("one host (iceoryx2)", io, messages, frames)?.into())
}

/// How long a bench port waits for a full consumer.
const BUS_TIMEOUT: Duration = Duration::from_secs(2);

/// Two hosts `a` (producers) and `b` (consumers) on this machine, a bridge each. Field order
/// is drop order: the ports before the bridges, the bridges before the consumer.
struct Crossing {
    ctl_tx: x2c_shared::bus::Sender<ControlMsg>,
    frame_tx: x2c_shared::bus::FrameSender,
    _bus_a: Bus,
    bridges: [Bridge; 2],
    frame_rx: x2c_shared::bus::FrameReceiver,
    _bus_b: Bus,
    consumer: ControlConsumer,
}

/// The bridges' hosts, in the order of `Crossing::bridges`.
const HOSTS: [&str; 2] = ["b", "a"];

impl Crossing {
    /// The consumers on host b first (their bridge waits for them), then both bridges, then
    /// the producers on host a, connected end to end.
    fn start(pipeline: &str, bridge_bin: &std::path::Path) -> Result<Crossing> {
        let names = x2c_shared::bus::ServiceNames::new(pipeline);
        let config = write_config(pipeline, "bench-hosts.toml")?;
        let consumer = ControlConsumer::start(pipeline, BUS_TIMEOUT)?;
        let bus_b = Bus::open_on(
            pipeline,
            Some("b"),
            "x2c-bench-b",
            DeliveryMode::Lossless,
            BUS_TIMEOUT,
        )?;
        let frame_rx = bus_b.frame_receiver(&names.frames())?;
        let hops = hops_dir(pipeline);
        std::fs::create_dir_all(&hops)?;
        let bridges = [
            Bridge::start(bridge_bin, &config, HOSTS[0], &hops)?,
            Bridge::start(bridge_bin, &config, HOSTS[1], &hops)?,
        ];
        let bus_a = Bus::open_on(
            pipeline,
            Some("a"),
            "x2c-bench-a",
            DeliveryMode::Lossless,
            BUS_TIMEOUT,
        )?;
        let ctl_tx = bus_a.sender::<ControlMsg>(&names.controls())?;
        let frame_tx = bus_a.frame_sender(&names.frames(), BYTES)?;
        connect(&ctl_tx, &frame_tx, None, &frame_rx)?;
        Ok(Crossing {
            ctl_tx,
            frame_tx,
            _bus_a: bus_a,
            bridges,
            frame_rx,
            _bus_b: bus_b,
            consumer,
        })
    }

    fn snapshots(&self) -> Vec<Snapshot> {
        self.bridges.iter().map(snapshot).collect()
    }

    fn loads(&self, phase: &str, before: &[Snapshot]) -> Vec<BridgeLoad> {
        self.bridges
            .iter()
            .enumerate()
            .map(|(k, b)| load(HOSTS[k], phase, &before[k], &snapshot(b)))
            .collect()
    }

    /// Connected, nothing to carry, once the start-up traffic is over.
    fn idle(&self, idle_s: f64) -> Vec<BridgeLoad> {
        std::thread::sleep(IDLE_SETTLE);
        let before = self.snapshots();
        std::thread::sleep(Duration::from_secs_f64(idle_s));
        self.loads("idle", &before)
    }

    /// Vectors at the pipeline's rate, each timed to its arrival on host b.
    /// Also each vector's (`seq`, sent, taken), for [`Stamps::hops`].
    fn paced(&self, messages: usize, fps: f64) -> Result<(LatencyRow, Vec<Ends>)> {
        let period = Duration::from_secs_f64(1.0 / fps.max(1.0));
        let mut ends = Vec::new();
        let mut next = Instant::now();
        for i in 0..messages {
            next += period;
            std::thread::sleep(next.saturating_duration_since(Instant::now()));
            let seq = PACED_SEQ + i as u64;
            let t0 = monotonic_ns();
            self.ctl_tx.send(control(seq))?;
            let (got, t1) = self.consumer.next_seq()?;
            ends.push(Ends {
                seq: got,
                sent_ns: t0,
                taken_ns: t1,
            });
        }
        let r = vectors_row(&format!("across the bridges, paced at {fps} Hz"), &ends);
        Ok((r, ends))
    }

    /// A fixed rate, lossless: the producer sends on its schedule, the consumer drains; a
    /// vector just after each frame, while that frame crosses (also each vector's ends, for
    /// [`Stamps::hops`]).
    fn fixed_rate(
        &self,
        o: &HostsOptions,
    ) -> Result<(RateRow, Vec<BridgeLoad>, LatencyRow, Vec<Ends>)> {
        let before = self.snapshots();
        let mut run = RateRun::new(o.frames as u64, o.rate_frames);
        let period = Duration::from_secs_f64(1.0 / o.fps.max(1.0));
        let mut next = Instant::now();
        let tick = crossbeam_channel::tick(Duration::from_millis(1));
        let end_limit =
            Instant::now() + Duration::from_secs_f64(o.rate_frames as f64 / o.fps.max(1.0) + 30.0);
        while !run.done() {
            if run.sent < o.rate_frames && Instant::now() >= next {
                run.send_frame(self)?;
                next += period;
            }
            run.drain(self)?;
            if Instant::now() > end_limit {
                break;
            }
            let _ = tick.recv();
        }
        let at_rate = self.loads(&format!("{} fps", o.fps), &before);
        let mut sorted = run.frame_ns.clone();
        sorted.sort_unstable();
        let rate = RateRow {
            frames: run.sent,
            fps: o.fps,
            bytes: BYTES,
            received: run.received,
            lost: o.rate_frames - run.received,
            p50_us: percentile_sorted(&sorted, 50.0) as f64 / 1e3,
            p99_us: percentile_sorted(&sorted, 99.0) as f64 / 1e3,
            bridges_cpu_percent: at_rate.iter().map(|l| l.cpu_percent).sum(),
        };
        let vectors = vectors_row(
            &format!("across the bridges, just after each frame at {} fps", o.fps),
            &run.vector_ends,
        );
        Ok((rate, at_rate, vectors, run.vector_ends))
    }
}

/// The fixed-rate run's state: what was sent when, what arrived, what is still due.
struct RateRun {
    first: u64,
    frames: u64,
    sent: u64,
    received: u64,
    gaps: u64,
    expect: u64,
    frame_ns: Vec<u64>,
    sent_ns: std::collections::HashMap<u64, u64>,
    vectors_sent: std::collections::HashMap<u64, u64>,
    vector_ends: Vec<Ends>,
}

impl RateRun {
    fn new(first: u64, frames: u64) -> RateRun {
        RateRun {
            first,
            frames,
            sent: 0,
            received: 0,
            gaps: 0,
            expect: first,
            frame_ns: Vec::new(),
            sent_ns: Default::default(),
            vectors_sent: Default::default(),
            vector_ends: Vec::new(),
        }
    }

    fn done(&self) -> bool {
        self.sent == self.frames
            && self.received + self.gaps >= self.frames
            && self.vectors_sent.is_empty()
    }

    /// The vector of the frame sent last (seq 20,000 + frames sent so far).
    fn send_vector(&mut self, c: &Crossing) -> Result<()> {
        let seq = 20_000 + self.sent;
        self.vectors_sent.insert(seq, monotonic_ns());
        c.ctl_tx.send(control(seq))?;
        Ok(())
    }

    /// A frame, then its vector at once: tens of microseconds after the frame, while the
    /// frame is still on its way (one crossing takes ~0.6-1 ms here, the one-at-a-time row;
    /// until 2026-12-24 the vector went 2 ms after, when a release build's frame had mostly
    /// arrived).
    fn send_frame(&mut self, c: &Crossing) -> Result<()> {
        self.sent_ns.insert(self.first + self.sent, monotonic_ns());
        frame(&c.frame_tx, self.first + self.sent)?;
        self.sent += 1;
        self.send_vector(c)
    }

    /// Takes every frame and vector that arrived on host b.
    fn drain(&mut self, c: &Crossing) -> Result<()> {
        while let Some(s) = c.frame_rx.try_recv()? {
            let h = s.user_header();
            if let Some(t) = self.sent_ns.remove(&h.seq) {
                self.frame_ns.push(monotonic_ns().saturating_sub(t));
            }
            self.gaps += h.seq.saturating_sub(self.expect);
            self.expect = h.seq + 1;
            self.received += 1;
        }
        while let Ok((seq, t)) = c.consumer.arrivals.try_recv() {
            if let Some(sent_ns) = self.vectors_sent.remove(&seq) {
                self.vector_ends.push(Ends {
                    seq,
                    sent_ns,
                    taken_ns: t,
                });
            }
        }
        Ok(())
    }
}

pub fn print_table(b: &HostsBench, out: &mut dyn Write) -> io::Result<()> {
    writeln!(out, "| message | path | count | p50 (us) | p99 (us) |")?;
    writeln!(out, "|---|---|---|---|---|")?;
    let rows = b
        .latency
        .iter()
        .chain([&b.paced])
        .chain(&b.paced_hops)
        .chain([&b.vectors_with_frames])
        .chain(&b.with_frames_hops)
        .chain(&b.zenoh_alone);
    for r in rows {
        writeln!(
            out,
            "| {} | {} | {} | {:.1} | {:.1} |",
            r.message, r.path, r.count, r.p50_us, r.p99_us
        )?;
    }
    for w in &b.wake_floor {
        writeln!(
            out,
            "| wake-up ({}) | floor, at {} Hz | {} | {:.1} | {:.1} |",
            w.kind.as_str(),
            w.rate_hz,
            w.wakes,
            w.p50_us,
            w.p99_us
        )?;
    }
    let r = &b.rate;
    writeln!(out,
        "512x512 frames at {} fps across the bridges, lossless: {} sent, {} received, {} lost; latency p50 {:.1} us, p99 {:.1} us; both bridges {:.1} % of one core",
        r.fps, r.frames, r.received, r.lost, r.p50_us, r.p99_us, r.bridges_cpu_percent
    )?;
    for l in &b.bridges {
        writeln!(
            out,
            "bridge {} {} ({:.1} s): {:.2} % of one core, {:.0} wake-ups/s over {} threads",
            l.host, l.phase, l.seconds, l.cpu_percent, l.wakeups_per_s, l.threads
        )?;
    }
    Ok(())
}
