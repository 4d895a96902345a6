//! `x2c demo`: the embedded default pipeline - synthetic source -> warp passthrough -> the
//! model the repository ships (embedded in this binary) -> the actuator's JSONL sink, in
//! lossless mode, with no camera, robot or download. It ends with a summary; `--json` makes
//! the last printed line one JSON object.

use std::collections::BTreeMap;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use x2c_shared::config::{
    runtime_dir, CaptureSection, DeliveryMode, PerformerLook, PipelineConfig, SourceKind, WarpMode,
};
use x2c_shared::hosts::HostEntry;
use x2c_shared::msg::{Stage, StageState};
use x2c_shared::stats::percentile_sorted;

use crate::cleanup::{shm_usage, ShmUsage};
use crate::supervisor::{install_signal_handlers, Outcome, Supervisor};

/// The shipped default mapping model (see models/README.md).
pub const DEFAULT_MODEL: &[u8] = x2c_shared::default_model::BYTES;
pub const DEFAULT_MODEL_NAME: &str = x2c_shared::default_model::NAME;

/// `x2c demo`'s flags.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Frames the synthetic performer plays.
    #[arg(long, default_value_t = 150)]
    pub frames: u64,
    /// Capture rate; 0 = as fast as the pipeline takes frames.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Pipeline name (its services are `x2c/<name>/...`).
    #[arg(long, default_value = "demo")]
    pub pipeline: String,
    /// Delivery mode: lossless (back-pressure) or realtime (newest frame wins).
    #[arg(long, value_enum, default_value = "lossless")]
    pub mode: DeliveryMode,
    /// A mapping model to use instead of the shipped default.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    pub json: bool,
    /// Also record a side-by-side video (captured | warped | the robot's twin, with a
    /// caption) into this MP4; it ends with the input going stale after the last frame.
    #[arg(long, value_name = "FILE.mp4")]
    pub video: Option<PathBuf>,
    /// Also record the session into this MCAP file (every frame, vector, tick, telemetry and
    /// event: `x2c record --mcap`); it ends as the video does.
    #[arg(long, value_name = "FILE.mcap")]
    pub mcap: Option<PathBuf>,
    /// Run the set as two hosts on this machine (vision: capture, warp, regress; robot:
    /// actuate), each with its own shared memory and bridge, Zenoh over 127.0.0.1. With
    /// `--mcap` the session is recorded on the robot host (what crosses to it: no frames).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=2), conflicts_with = "video")]
    pub hosts: Option<u32>,
}

/// `x2c demo`: runs the embedded default and prints its report.
pub fn cli(a: DemoArgs) -> Result<()> {
    x2c_shared::config::validate_pipeline_name(&a.pipeline)?;
    let opts = DemoOptions {
        two_hosts: a.hosts == Some(2),
        pipeline: a.pipeline,
        frames: a.frames,
        fps: a.fps,
        mode: a.mode,
        model: a.model,
        video: a.video,
        mcap: a.mcap,
        ..DemoOptions::default()
    };
    crate::report::print(&run(&opts)?, crate::report::Json::also(a.json))
}

impl crate::report::Report for DemoReport {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        print_human(self, out)
    }
}

#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub pipeline: String,
    pub frames: u64,
    pub fps: f64,
    pub width: u32,
    pub height: u32,
    pub mode: DeliveryMode,
    /// Use this model instead of the embedded default.
    pub model: Option<PathBuf>,
    /// Also record the side-by-side video (`x2c record`) into this file.
    pub video: Option<PathBuf>,
    /// Also record the session (`x2c record --mcap`) into this file.
    pub mcap: Option<PathBuf>,
    /// `--hosts 2`: vision (capture, warp, regress) and robot (actuate) as two hosts.
    pub two_hosts: bool,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            pipeline: "demo".into(),
            frames: 150,
            fps: 30.0,
            width: 512,
            height: 512,
            mode: DeliveryMode::Lossless,
            model: None,
            video: None,
            mcap: None,
            two_hosts: false,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    /// Its host (`--hosts 2`; absent on one host).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host: Option<String>,
    pub pid: u32,
    pub frames_in: u64,
    pub frames_out: u64,
    pub dropped: u64,
    pub undelivered: u64,
    pub compute_ms_p50: f64,
    pub rss_bytes: u64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Percentiles {
    fn of_us(mut v: Vec<u64>) -> Percentiles {
        if v.is_empty() {
            return Percentiles {
                p50: 0.0,
                p99: 0.0,
                max: 0.0,
            };
        }
        v.sort_unstable();
        let ms = |x: u64| x as f64 / 1000.0;
        Percentiles {
            p50: ms(percentile_sorted(&v, 50.0)),
            p99: ms(percentile_sorted(&v, 99.0)),
            max: ms(*v.last().expect("non-empty")),
        }
    }
}

/// One percentile set per hop of the pipeline.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Hops {
    pub capture_warp: Percentiles,
    pub warp_regress: Percentiles,
    pub regress_actuate: Percentiles,
}

#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    pub pipeline: String,
    pub mode: DeliveryMode,
    pub model_id: String,
    pub model_trained: bool,
    pub note: String,
    pub stages: BTreeMap<String, StageReport>,
    pub frames_captured: u64,
    /// Control vectors the actuator received.
    pub controls_actuated: u64,
    pub lost: u64,
    pub duplicates: u64,
    pub in_order: bool,
    /// Capture to the actuator's receipt.
    pub latency_ms: Percentiles,
    /// `latency_ms` minus the stages' own compute: transport and waiting.
    pub overhead_ms: Percentiles,
    /// The overhead hop by hop (the next stage's receipt minus the previous stage's done).
    pub overhead_hops_ms: Hops,
    /// How late the actuator's ticks woke after their deadlines (one sample per vector).
    pub tick_late_ms: Percentiles,
    pub shm: ShmUsage,
    pub actuate_log: PathBuf,
    pub wall_s: f64,
    /// Actuated (and predicted) controls vs the performer's ground truth, from the actuator's
    /// log (`x2c_eval::closed_loop`); null without ground truth.
    pub closed_loop: Option<x2c_eval::closed_loop::ClosedLoop>,
    /// With `--video`: the recorder's report (`x2c record --json`), and the `jsonl:` link's
    /// output (every tick the robot would have got), which the video's twin panel shows.
    pub video: Option<serde_json::Value>,
    pub ticks_log: Option<PathBuf>,
    /// `--hosts 2`: each host's supervisor, bridge and clock estimate.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hosts: Option<BTreeMap<String, HostReport>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BridgeReport {
    pub pid: u32,
    pub sent: u64,
    pub received: u64,
    pub lost: u64,
    pub dropped: u64,
    pub rtt_us: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct HostReport {
    pub supervisor_pid: u32,
    pub bridge: BridgeReport,
    /// The other host's clock minus this one's, as this host's bridge estimated it.
    pub clock_offset_ns: i64,
    pub clock_uncertainty_ns: u64,
}

/// `x2c record` as a child of the demo. Every wait on it is bounded: the demo never waits on
/// an observer indefinitely (and the set itself never waits on it at all).
struct Recorder {
    child: std::process::Child,
    /// Its stdout, line by line, from a reader thread (so that a wait can time out).
    lines: crossbeam_channel::Receiver<String>,
}

/// The longest the demo waits for the recorder to subscribe before it starts the set.
const RECORDER_START_LIMIT: Duration = Duration::from_secs(60);

impl Recorder {
    /// Starts it and waits (bounded) for its first line: it is subscribed to every channel then.
    fn start(
        pipeline: &str,
        host: Option<&str>,
        out: Option<&Path>,
        mcap: Option<&Path>,
        fps: f64,
    ) -> Result<Recorder> {
        use std::io::BufRead;
        let exe = std::env::current_exe().context("locating the x2c executable")?;
        let mut child = std::process::Command::new(exe)
            .args([
                "record",
                "--pipeline",
                pipeline,
                "--json",
                "--until-stale-ms",
                "600",
            ])
            .arg("--fps")
            .arg(format!("{}", if fps > 0.0 { fps } else { 30.0 }))
            .args(host.iter().flat_map(|h| ["--host", h]))
            .args(
                out.iter()
                    .flat_map(|p| [std::ffi::OsStr::new("--out"), p.as_os_str()]),
            )
            .args(
                mcap.iter()
                    .flat_map(|p| [std::ffi::OsStr::new("--mcap"), p.as_os_str()]),
            )
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .context("starting x2c record")?;
        let stdout = child.stdout.take().context("x2c record has no stdout")?;
        let (tx, lines) = crossbeam_channel::unbounded();
        std::thread::Builder::new()
            .name("record-stdout".into())
            .spawn(move || {
                for l in std::io::BufReader::new(stdout)
                    .lines()
                    .map_while(Result::ok)
                {
                    if tx.send(l).is_err() {
                        break;
                    }
                }
            })
            .context("starting the recorder's reader")?;
        let mut r = Recorder { child, lines };
        match r.lines.recv_timeout(RECORDER_START_LIMIT) {
            Ok(l) if l.contains("\"recording\"") => Ok(r),
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => {
                r.kill();
                bail!("x2c record did not subscribe within {RECORDER_START_LIMIT:?}")
            }
            _ => {
                let status = r.child.wait().ok();
                bail!("x2c record did not start ({status:?}; its error is above)")
            }
        }
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits up to `limit` for it to end by itself (the input stale), else stops it (SIGTERM,
    /// then SIGKILL after another `limit`); returns its JSON report.
    fn finish(mut self, limit: Duration) -> Result<serde_json::Value> {
        let pid = self.child.id();
        if !crate::procs::wait_gone(pid, limit).unwrap_or(false) {
            // SAFETY: plain kill(2) of our own child, not yet reaped.
            unsafe { libc::kill(pid as i32, libc::SIGTERM) };
            if !crate::procs::wait_gone(pid, limit).unwrap_or(false) {
                self.kill();
                bail!("x2c record did not stop within {limit:?} of SIGTERM: killed");
            }
        }
        let status = self.child.wait().context("waiting for x2c record")?;
        // It has exited: the reader thread ends at the pipe's end.
        let last = self.lines.iter().last();
        if !status.success() {
            bail!("x2c record {status}");
        }
        let last = last.context("x2c record printed no report")?;
        serde_json::from_str(&last).with_context(|| format!("x2c record's report: {last}"))
    }
}

/// Writes the demo's config (and the embedded model) into the pipeline's runtime directory.
pub fn write_demo_config(o: &DemoOptions) -> Result<PathBuf> {
    let dir = runtime_dir(&o.pipeline);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let model = match &o.model {
        Some(m) => std::fs::canonicalize(m).unwrap_or_else(|_| m.clone()),
        None => {
            let p = dir.join(DEFAULT_MODEL_NAME);
            std::fs::write(&p, DEFAULT_MODEL)
                .with_context(|| format!("writing {}", p.display()))?;
            p
        }
    };
    let mut capture = CaptureSection::new(SourceKind::Performer, o.fps);
    capture.look = PerformerLook::Robot;
    (capture.width, capture.height, capture.frames) = (o.width, o.height, o.frames);
    let mut cfg = PipelineConfig::new(&o.pipeline, o.mode, capture)?;
    cfg.warp.mode = WarpMode::Passthrough;
    cfg.regress.model = model;
    cfg.actuate.log = Some(dir.join("actuate.jsonl"));
    if o.two_hosts {
        // Each demo run makes its set's logins afresh (the folder is the demo's, like its log).
        let _ = std::fs::remove_dir_all(dir.join("demo.credentials"));
        // Two hosts on this machine: Zenoh over loopback.
        let [vision, robot] = free_loopback_ports::<2>()?;
        for (host, port) in [("vision", vision), ("robot", robot)] {
            cfg.hosts.insert(
                host.to_string(),
                HostEntry::at(&format!("tcp/127.0.0.1:{port}")),
            );
        }
        let vision = Some("vision".to_string());
        cfg.capture.host = vision.clone();
        cfg.warp.host = vision.clone();
        cfg.regress.host = vision;
        cfg.actuate.host = Some("robot".to_string());
    } else if o.video.is_some() {
        // Every tick the robot would get, to hold the video's twin against.
        cfg.actuate.link = Some(format!("jsonl:{}", dir.join("ticks.jsonl").display()));
    }
    let path = dir.join("demo.toml");
    cfg.write(&path, "written by `x2c demo`")?;
    Ok(path)
}

/// `N` loopback TCP ports that were free a moment ago (bound to port 0, then released).
pub fn free_loopback_ports<const N: usize>() -> Result<[u16; N]> {
    let listeners: Vec<std::net::TcpListener> = (0..N)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0"))
        .collect::<std::io::Result<_>>()
        .context("finding free loopback ports")?;
    let mut out = [0u16; N];
    for (o, l) in out.iter_mut().zip(&listeners) {
        *o = l.local_addr()?.port();
    }
    Ok(out)
}

/// What the actuator's log says about delivery.
#[derive(Debug, Default)]
pub struct LogSummary {
    pub received: u64,
    pub duplicates: u64,
    pub in_order: bool,
    pub seqs: Vec<u64>,
    pub streams: Vec<u64>,
    pub latency_us: Vec<u64>,
    pub overhead_us: Vec<u64>,
    /// Per hop (capture->warp, warp->regress, regress->actuate), one entry per vector.
    pub hops_us: [Vec<u64>; 3],
    pub tick_late_us: Vec<u64>,
    pub model_ids: Vec<String>,
}

pub fn read_actuate_log(path: &Path) -> Result<LogSummary> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut s = LogSummary {
        in_order: true,
        ..Default::default()
    };
    let mut seen = std::collections::HashSet::new();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("bad line in {}", path.display()))?;
        let Some(seq) = v.get("seq").and_then(|x| x.as_u64()) else {
            continue;
        };
        let stream = v["stream_id"].as_u64().unwrap_or(0);
        if !seen.insert((stream, seq)) {
            s.duplicates += 1;
        }
        if s.seqs.last().is_some_and(|&last| seq <= last) && s.streams.last() == Some(&stream) {
            s.in_order = false;
        }
        s.received += 1;
        s.seqs.push(seq);
        s.streams.push(stream);
        s.latency_us.push(v["latency_us"].as_u64().unwrap_or(0));
        s.overhead_us.push(v["overhead_us"].as_u64().unwrap_or(0));
        s.tick_late_us.push(v["tick_late_us"].as_u64().unwrap_or(0));
        if let Some(h) = v["hops_us"].as_array() {
            for (k, x) in h.iter().take(3).enumerate() {
                s.hops_us[k].push(x.as_u64().unwrap_or(0));
            }
        }
        if let Some(m) = v["model_id"].as_str() {
            if s.model_ids.last().map(String::as_str) != Some(m) {
                s.model_ids.push(m.to_string());
            }
        }
    }
    Ok(s)
}

pub fn run(o: &DemoOptions) -> Result<DemoReport> {
    install_signal_handlers();
    let started = Instant::now();
    let config = write_demo_config(o)?;
    // Two hosts: this process supervises the robot host (actuate, first: the vision host's
    // regress waits for its consumer across the bridge), a child `x2c up --host vision` the
    // other.
    let host = o.two_hosts.then_some("robot");
    // The recorder subscribes before any stage starts, so it sees the first frame (on two
    // hosts: the robot host's, where the first vector arrives).
    let mut recorder = match (&o.video, &o.mcap) {
        (None, None) => None,
        (out, mcap) => Some(Recorder::start(
            &o.pipeline,
            host,
            out.as_deref(),
            mcap.as_deref(),
            o.fps,
        )?),
    };
    let mut sup = Supervisor::start_on(&config, true, host)?;
    let mut vision = match host {
        Some(_) => Some(VisionHost::start(&config)?),
        None => None,
    };
    let log_path = sup.config.actuate_log();
    let limit = Duration::from_secs_f64(
        60.0 + if o.fps > 0.0 {
            3.0 * o.frames as f64 / o.fps
        } else {
            o.frames as f64
        },
    );
    let outcome = sup.supervise(|s| {
        started.elapsed() > limit
            || s.telemetry(Stage::Actuate)
                .is_some_and(|t| t.state() == StageState::Finished)
    });
    // One more telemetry round so the counters are final: every running stage publishes again
    // (4 Hz) after this point.
    let mark_ns = x2c_shared::time::monotonic_ns();
    sup.wait_for(Duration::from_secs(2), |s| {
        Stage::ALL.iter().all(|&st| {
            s.pid(st).is_none() || s.telemetry(st).is_some_and(|t| t.published_ns > mark_ns)
        })
    });
    // The other host's stages and both bridges, as the robot host's bus has them (its bridge
    // carries them in), fresh after `mark_ns`.
    let remote = match &vision {
        Some(_) => Some(RemoteView::read(&sup.config, mark_ns)?),
        None => None,
    };
    let stages = stage_reports(&sup, remote.as_ref());
    let hosts = match (&remote, &vision) {
        (Some(r), Some(v)) => Some(r.hosts(std::process::id(), v.pid())),
        _ => None,
    };
    if let Some(v) = vision.take() {
        v.stop()?;
    }
    // The video ends once the input has been stale a while (the robot easing to neutral).
    let video = match recorder.take() {
        Some(r) => Some(r.finish(Duration::from_secs(30))?),
        None => None,
    };
    let shm = shm_usage(&sup.config.domain());
    let model_path = sup.config.regress.model.clone();
    sup.stop();
    let domain = sup.config.domain();
    drop(sup);
    crate::cleanup::remove_leftovers(&domain);
    finished(outcome)?;
    if started.elapsed() > limit {
        bail!("the demo did not finish within {limit:?}");
    }
    let run = Finished {
        stages,
        log_path,
        model_path,
        shm,
        video,
        hosts,
    };
    report_of(o, run, started)
}

/// What a finished run leaves for its report.
struct Finished {
    stages: BTreeMap<String, StageReport>,
    log_path: PathBuf,
    model_path: PathBuf,
    shm: crate::cleanup::ShmUsage,
    /// The recording's report (`x2c demo --video`).
    video: Option<serde_json::Value>,
    hosts: Option<BTreeMap<String, HostReport>>,
}

/// Why supervision ended, as the demo's error (`Done` is the one success).
fn finished(outcome: Outcome) -> Result<()> {
    match outcome {
        Outcome::Done => Ok(()),
        Outcome::Signal => bail!("interrupted"),
        Outcome::StageExited {
            stage,
            pid,
            how,
            last_err,
            ..
        } => {
            bail!("stage {} (pid {pid}) {how}: {last_err}", stage.as_str())
        }
        Outcome::BridgeExited { message, .. } => bail!("{message}"),
    }
}

/// Each stage's final telemetry (this host's from the supervisor, the other host's as its
/// bridge carried it in).
fn stage_reports(sup: &Supervisor, remote: Option<&RemoteView>) -> BTreeMap<String, StageReport> {
    let mut stages = BTreeMap::new();
    for st in Stage::ALL {
        let t = sup
            .telemetry(st)
            .or_else(|| remote.and_then(|r| r.stages.get(&st).copied()));
        stages.insert(
            st.as_str().to_string(),
            StageReport {
                host: sup.config.host_of(st).map(str::to_string),
                pid: t.map(|t| t.pid).unwrap_or(0),
                frames_in: t.map(|t| t.frames_in).unwrap_or(0),
                frames_out: t.map(|t| t.frames_out).unwrap_or(0),
                dropped: t.map(|t| t.dropped).unwrap_or(0),
                undelivered: t.map(|t| t.undelivered).unwrap_or(0),
                compute_ms_p50: t.map(|t| t.compute.p50 as f64 / 1000.0).unwrap_or(0.0),
                rss_bytes: match sup.pid(st) {
                    Some(pid) => x2c_shared::runtime::rss_of_pid(pid),
                    None => t.map(|t| t.rss_bytes).unwrap_or(0),
                },
            },
        );
    }
    stages
}

/// The report: the stages' counters, the actuator log's latencies and the closed-loop error.
fn report_of(o: &DemoOptions, run: Finished, started: Instant) -> Result<DemoReport> {
    let Finished {
        stages,
        log_path,
        model_path,
        shm,
        video,
        hosts,
    } = run;
    let log = read_actuate_log(&log_path)?;
    let frames_captured = stages["capture"].frames_out;
    let controls_actuated = stages["actuate"].frames_in;
    let contract = x2c_model::read_contract(&model_path)?;
    let (model_id, trained) = (contract.model_id, contract.trained);
    Ok(DemoReport {
        pipeline: o.pipeline.clone(),
        mode: o.mode,
        note: if trained {
            "trained model".into()
        } else {
            "UNTRAINED model weights: the control values carry no meaning and no accuracy is reported".into()
        },
        model_id,
        model_trained: trained,
        stages,
        frames_captured,
        controls_actuated,
        lost: frames_captured.saturating_sub(log.received - log.duplicates),
        duplicates: log.duplicates,
        in_order: log.in_order,
        latency_ms: Percentiles::of_us(log.latency_us),
        overhead_ms: Percentiles::of_us(log.overhead_us),
        tick_late_ms: Percentiles::of_us(log.tick_late_us),
        overhead_hops_ms: {
            let [a, b, c] = log.hops_us;
            Hops {
                capture_warp: Percentiles::of_us(a),
                warp_regress: Percentiles::of_us(b),
                regress_actuate: Percentiles::of_us(c),
            }
        },
        shm,
        closed_loop: x2c_eval::closed_loop::from_actuate_log(&log_path)?,
        ticks_log: o
            .video
            .is_some()
            .then(|| runtime_dir(&o.pipeline).join("ticks.jsonl")),
        video,
        actuate_log: log_path,
        wall_s: started.elapsed().as_secs_f64(),
        hosts,
    })
}

/// `x2c up --host vision` as a child of a two-host demo.
struct VisionHost {
    child: std::process::Child,
}

impl VisionHost {
    fn start(config: &Path) -> Result<VisionHost> {
        let exe = std::env::current_exe().context("locating the x2c executable")?;
        let child = std::process::Command::new(exe)
            .args(["up", "--host", "vision", "--config"])
            .arg(config)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .context("starting x2c up --host vision")?;
        Ok(VisionHost { child })
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Stops it as `x2c down` would (its stages in order, then its bridge).
    fn stop(mut self) -> Result<()> {
        if self.child.try_wait()?.is_none() {
            // SAFETY: plain kill(2) of our own child, not yet reaped.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        }
        let status = self.child.wait().context("waiting for the vision host")?;
        if !status.success() {
            bail!("x2c up --host vision {status}");
        }
        Ok(())
    }
}

/// What the robot host sees of the vision host: its stages' and both bridges' telemetry.
struct RemoteView {
    stages: BTreeMap<Stage, x2c_shared::msg::Telemetry>,
    bridges: BTreeMap<String, x2c_shared::msg::BridgeTelemetry>,
}

impl RemoteView {
    fn read(cfg: &x2c_shared::config::PipelineConfig, after_ns: u64) -> Result<RemoteView> {
        let bus = x2c_shared::bus::Bus::open_on(
            &cfg.pipeline.name,
            cfg.local_host.as_deref(),
            "x2c-demo-view",
            cfg.pipeline.mode,
            Duration::from_secs(1),
        )?;
        let hosts = cfg.host_names();
        let stage_rx: Vec<_> = Stage::ALL
            .iter()
            .filter(|&&s| cfg.host_of(s) != cfg.local_host.as_deref())
            .map(|&s| bus.telemetry_receiver(s).map(|r| (s, r)))
            .collect::<Result<_, _>>()?;
        let bridge_rx: Vec<_> = hosts
            .iter()
            .map(|h| bus.bridge_telemetry_receiver(h).map(|r| (h.to_string(), r)))
            .collect::<Result<_, _>>()?;
        let mut v = RemoteView {
            stages: BTreeMap::new(),
            bridges: BTreeMap::new(),
        };
        let deadline = Instant::now() + Duration::from_secs(5);
        let tick = crossbeam_channel::tick(Duration::from_millis(20));
        while Instant::now() < deadline {
            for (s, rx) in &stage_rx {
                while let Ok(Some(t)) = rx.try_recv() {
                    if t.published_ns > after_ns {
                        v.stages.insert(*s, t);
                    }
                }
            }
            for (h, rx) in &bridge_rx {
                while let Ok(Some(t)) = rx.try_recv() {
                    if t.published_ns > after_ns {
                        v.bridges.insert(h.clone(), t);
                    }
                }
            }
            if v.stages.len() == stage_rx.len() && v.bridges.len() == bridge_rx.len() {
                break;
            }
            let _ = tick.recv();
        }
        Ok(v)
    }

    fn hosts(&self, robot_pid: u32, vision_pid: u32) -> BTreeMap<String, HostReport> {
        self.bridges
            .iter()
            .map(|(h, b)| {
                (
                    h.clone(),
                    HostReport {
                        supervisor_pid: if h == "robot" { robot_pid } else { vision_pid },
                        bridge: BridgeReport {
                            pid: b.pid,
                            sent: b.sent,
                            received: b.received,
                            lost: b.lost,
                            dropped: b.dropped,
                            rtt_us: b.rtt_us,
                        },
                        clock_offset_ns: b.clock_offset_ns,
                        clock_uncertainty_ns: b.clock_uncertainty_ns,
                    },
                )
            })
            .collect()
    }
}

pub fn print_human(r: &DemoReport, out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "x2c demo: pipeline `{}`, {} mode, model {} ({})",
        r.pipeline,
        r.mode.as_str(),
        r.model_id,
        if r.model_trained {
            "trained"
        } else {
            "UNTRAINED weights"
        }
    )?;
    writeln!(
        out,
        "{:<8} {:>7} {:>8} {:>8} {:>7} {:>11} {:>9}",
        "stage", "pid", "in", "out", "dropped", "compute_ms", "rss_MB"
    )?;
    for st in Stage::ALL {
        let s = &r.stages[st.as_str()];
        writeln!(
            out,
            "{:<8} {:>7} {:>8} {:>8} {:>7} {:>11.3} {:>9.1}{}",
            st.as_str(),
            s.pid,
            s.frames_in,
            s.frames_out,
            s.dropped,
            s.compute_ms_p50,
            s.rss_bytes as f64 / 1e6,
            s.host
                .as_deref()
                .map(|h| format!("  on {h}"))
                .unwrap_or_default()
        )?;
    }
    for (h, x) in r.hosts.iter().flatten() {
        writeln!(out,
            "host {h}: supervisor {} bridge {} sent {} received {} lost {} rtt {} us, peer clock offset {:.3} ms +- {:.3} ms",
            x.supervisor_pid,
            x.bridge.pid,
            x.bridge.sent,
            x.bridge.received,
            x.bridge.lost,
            x.bridge.rtt_us,
            x.clock_offset_ns as f64 / 1e6,
            x.clock_uncertainty_ns as f64 / 1e6
        )?;
    }
    writeln!(out,
        "captured {} frames, actuator received {} control vectors, lost {}, duplicates {}, in order: {}",
        r.frames_captured, r.controls_actuated, r.lost, r.duplicates, r.in_order
    )?;
    writeln!(
        out,
        "latency capture->actuate ms: p50 {:.3} p99 {:.3} max {:.3}",
        r.latency_ms.p50, r.latency_ms.p99, r.latency_ms.max
    )?;
    writeln!(
        out,
        "pipeline overhead ms (latency minus stage compute): p50 {:.3} p99 {:.3} max {:.3}",
        r.overhead_ms.p50, r.overhead_ms.p99, r.overhead_ms.max
    )?;
    for (name, h) in [
        ("capture->warp", &r.overhead_hops_ms.capture_warp),
        ("warp->regress", &r.overhead_hops_ms.warp_regress),
        ("regress->actuate", &r.overhead_hops_ms.regress_actuate),
    ] {
        writeln!(
            out,
            "  hop {name:<17} ms: p50 {:.3} p99 {:.3} max {:.3}",
            h.p50, h.p99, h.max
        )?;
    }
    writeln!(
        out,
        "actuator tick lateness ms: p50 {:.3} p99 {:.3} max {:.3}",
        r.tick_late_ms.p50, r.tick_late_ms.p99, r.tick_late_ms.max
    )?;
    writeln!(
        out,
        "shared memory: {} objects, {:.1} MB mapped; actuator log {}",
        r.shm.files,
        r.shm.mapped_bytes as f64 / 1e6,
        r.actuate_log.display()
    )?;
    if let Some(cl) = &r.closed_loop {
        x2c_eval::closed_loop::print_summary(cl, out)?;
    }
    writeln!(out, "note: {}", r.note)?;
    Ok(())
}
