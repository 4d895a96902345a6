//! `x2c status`: the pipeline's supervisor, its iceoryx2 nodes (pid, alive), each stage's
//! latest telemetry, every process's RSS and the shared memory the pipeline maps.

use std::collections::BTreeMap;
use std::io::{self, Write};
use std::time::{Duration, Instant};

use anyhow::Result;
use serde::Serialize;
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{
    read_fixed_str, ControlKind, ControlRequest, LatencyUs, Stage, StageState, Telemetry,
};
use x2c_shared::runtime::rss_of_pid;

use crate::cleanup::{nodes, shm_usage, NodeInfo, ShmUsage};
use crate::supervisor::{process_alive, read_pid};

#[derive(Debug, Clone, Serialize)]
pub struct StageStatus {
    /// The host it runs on (empty on a single-host set).
    pub host: String,
    pub pid: u32,
    pub alive: bool,
    pub state: StageState,
    pub generation: u32,
    pub frames_in: u64,
    pub frames_out: u64,
    pub dropped: u64,
    pub undelivered: u64,
    /// Actuate: control vectors ignored as not from the supervisor's regress stage.
    pub foreign: u64,
    pub rate_in_hz: f32,
    pub rate_out_hz: f32,
    pub compute_us: LatencyUs,
    pub since_capture_us: LatencyUs,
    pub rss_bytes: u64,
    pub model_id: String,
    /// Seconds since this telemetry was published.
    pub age_s: f64,
    /// Answered a `Ping` on its control channel.
    pub responds: bool,
}

/// A stage on another host is "alive" while its telemetry keeps coming (its pid means
/// nothing here).
const REMOTE_ALIVE_S: f64 = 2.0;

impl StageStatus {
    /// `local_host`: the host this command runs on ("" on a single-host set).
    pub fn from_telemetry(t: &Telemetry, local_host: &str) -> StageStatus {
        let host = read_fixed_str(&t.host);
        let age_s = x2c_shared::time::monotonic_ns().saturating_sub(t.published_ns) as f64 / 1e9;
        let local = host == local_host;
        let alive = if local {
            process_alive(t.pid)
        } else {
            age_s < REMOTE_ALIVE_S
        };
        StageStatus {
            host,
            pid: t.pid,
            alive,
            state: t.state(),
            generation: t.generation,
            frames_in: t.frames_in,
            frames_out: t.frames_out,
            dropped: t.dropped,
            undelivered: t.undelivered,
            foreign: t.foreign,
            rate_in_hz: t.rate_in_hz,
            rate_out_hz: t.rate_out_hz,
            compute_us: t.compute,
            since_capture_us: t.since_capture,
            rss_bytes: match (alive, local) {
                (true, true) => rss_of_pid(t.pid),
                (true, false) => t.rss_bytes,
                _ => 0,
            },
            model_id: read_fixed_str(&t.model_id),
            age_s,
            responds: false,
        }
    }
}

/// A host's bridge, from its telemetry (its own host's, or carried in by this host's bridge).
#[derive(Debug, Clone, Serialize)]
pub struct BridgeStatus {
    pub pid: u32,
    pub state: StageState,
    pub peers: u32,
    pub streams: u32,
    pub sent: u64,
    pub received: u64,
    pub lost: u64,
    pub dropped: u64,
    pub foreign: u64,
    pub unsynced: u64,
    /// Received messages this host's bus did not take (never acknowledged: resent).
    pub undelivered: u64,
    pub duplicates: u64,
    pub resent: u64,
    /// Messages of a second sending bridge refused while the first was alive.
    pub refused_epochs: u64,
    /// Realtime: older messages replaced by newer before delivery.
    pub overwritten: u64,
    /// Connections refused at connect (no or a wrong credential).
    pub refused_peers: u32,
    pub clock_steps: u32,
    pub rtt_us: u32,
    pub clock_offset_ns: i64,
    /// `None` until the first clock estimate.
    pub clock_uncertainty_ns: Option<u64>,
    pub bytes_per_s: f64,
    pub age_s: f64,
}

impl BridgeStatus {
    pub fn from_telemetry(t: &x2c_shared::msg::BridgeTelemetry) -> BridgeStatus {
        BridgeStatus {
            pid: t.pid,
            state: StageState::from_u32(t.state),
            peers: t.peers,
            streams: t.streams,
            sent: t.sent,
            received: t.received,
            lost: t.lost,
            dropped: t.dropped,
            foreign: t.foreign,
            unsynced: t.unsynced,
            undelivered: t.undelivered,
            duplicates: t.duplicates,
            resent: t.resent,
            refused_epochs: t.refused_epochs,
            overwritten: t.overwritten,
            refused_peers: t.refused_peers,
            clock_steps: t.clock_steps,
            rtt_us: t.rtt_us,
            clock_offset_ns: t.clock_offset_ns,
            clock_uncertainty_ns: (t.clock_uncertainty_ns != u64::MAX)
                .then_some(t.clock_uncertainty_ns),
            bytes_per_s: t.bytes_per_s,
            age_s: x2c_shared::time::monotonic_ns().saturating_sub(t.published_ns) as f64 / 1e9,
        }
    }
}

/// Which host of which pipeline a command looks at.
/// Which running pipeline a command is about (`down`, `status`, `monitor`, `record`): its
/// config file or its name, and on a multi-host set this machine's host.
#[derive(Debug, Clone, clap::Args)]
pub struct TargetArgs {
    /// The pipeline of this config file.
    #[arg(long, conflicts_with = "pipeline")]
    pub config: Option<std::path::PathBuf>,
    /// The pipeline of this name (default `demo`).
    #[arg(long)]
    pub pipeline: Option<String>,
    /// On a multi-host set: this machine's host.
    #[arg(long)]
    pub host: Option<String>,
}

impl TargetArgs {
    /// The checked target ([`Target::resolve`]).
    pub fn resolve(self) -> Result<Target> {
        Target::resolve(self.config.as_deref(), self.pipeline, self.host)
    }
}

/// `x2c status`'s flags.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    #[command(flatten)]
    pub target: TargetArgs,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// `x2c status`: every process, counter and shared-memory file of the pipeline (on a
/// multi-host set, all stages and bridges are shown).
pub fn cli(a: StatusArgs) -> Result<()> {
    let s = collect(&a.target.resolve()?)?;
    crate::report::print(&s, crate::report::Json::instead(a.json))
}

impl crate::report::Report for Status {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        print_human(self, out)
    }
}

#[derive(Debug, Clone, Default)]
pub struct Target {
    pub pipeline: String,
    /// This machine's host on a multi-host set.
    pub host: Option<String>,
    /// All hosts of the set (empty on a single-host one).
    pub hosts: Vec<String>,
    /// The set's config, when given: where each stage runs, so a request for a stage on
    /// another host goes through that host's bridge.
    pub config: Option<Box<x2c_shared::config::PipelineConfig>>,
}

impl Target {
    pub fn single(pipeline: &str) -> Target {
        Target {
            pipeline: pipeline.to_string(),
            ..Default::default()
        }
    }
    pub fn domain(&self) -> String {
        x2c_shared::bus::domain(&self.pipeline, self.host.as_deref())
    }
    pub fn local_host(&self) -> &str {
        self.host.as_deref().unwrap_or("")
    }
    /// From `--config`/`--pipeline` and `--host`: a multi-host config needs `--host`. Every
    /// error is permanent (exit 78): a bad file, host or pipeline name.
    pub fn resolve(
        config: Option<&std::path::Path>,
        pipeline: Option<String>,
        host: Option<String>,
    ) -> Result<Target> {
        match config {
            Some(c) => {
                let cfg = x2c_shared::config::PipelineConfig::load_on(c, host.as_deref())?;
                Ok(Target {
                    pipeline: cfg.pipeline.name.clone(),
                    host,
                    hosts: cfg.host_names().into_iter().map(str::to_string).collect(),
                    config: Some(Box::new(cfg)),
                })
            }
            None => {
                let pipeline = pipeline.unwrap_or_else(|| "demo".to_string());
                x2c_shared::config::validate_pipeline_name(&pipeline)?;
                if let Some(h) = &host {
                    x2c_shared::hosts::validate_host_name(h)?;
                }
                Ok(Target {
                    pipeline,
                    hosts: host.iter().cloned().collect(),
                    host,
                    config: None,
                })
            }
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Status {
    pub pipeline: String,
    /// This machine's host on a multi-host set.
    pub host: Option<String>,
    pub up: bool,
    pub supervisor_pid: Option<u32>,
    pub supervisor_rss_bytes: u64,
    pub nodes: Vec<NodeInfo>,
    pub stages: BTreeMap<String, StageStatus>,
    pub total_rss_bytes: u64,
    pub shm: ShmUsage,
    /// Each host's bridge (multi-host sets).
    pub bridges: BTreeMap<String, BridgeStatus>,
}

/// Reads the newest telemetry of each stage (waiting up to `wait` for history to arrive).
pub fn read_telemetry(bus: &Bus, wait: Duration) -> Result<BTreeMap<Stage, Telemetry>> {
    let rxs: Vec<_> = Stage::ALL
        .iter()
        .map(|&s| bus.telemetry_receiver(s).map(|r| (s, r)))
        .collect::<Result<_, _>>()?;
    let mut out = BTreeMap::new();
    let start = Instant::now();
    while start.elapsed() < wait && out.len() < Stage::ALL.len() {
        for (s, rx) in &rxs {
            if let Ok(Some(t)) = rx.latest() {
                out.insert(*s, t);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(out)
}

pub fn collect(target: &Target) -> Result<Status> {
    let domain = target.domain();
    let pipeline = target.pipeline.as_str();
    let supervisor_pid =
        read_pid(&crate::supervisor::pid_file_of(&domain)).filter(|&p| process_alive(p));
    let node_list: Vec<NodeInfo> = nodes(&domain);
    let up = supervisor_pid.is_some();
    let mut stages = BTreeMap::new();
    let mut bridges = BTreeMap::new();
    if up || node_list.iter().any(|n| n.alive) {
        let bus = Bus::open_on(
            pipeline,
            target.host.as_deref(),
            "x2c-status",
            DeliveryMode::Lossless,
            Duration::from_secs(1),
        )?;
        for h in &target.hosts {
            let rx = bus.bridge_telemetry_receiver(h)?;
            let deadline = Instant::now() + Duration::from_millis(600);
            loop {
                if let Ok(Some(t)) = rx.latest() {
                    bridges.insert(h.clone(), BridgeStatus::from_telemetry(&t));
                    break;
                }
                if Instant::now() > deadline {
                    break;
                }
                rx.wait(Duration::from_millis(50));
            }
        }
        for (s, t) in read_telemetry(&bus, Duration::from_millis(600))? {
            let mut st = StageStatus::from_telemetry(&t, target.local_host());
            // The control channel is this host's only: a remote stage is seen by telemetry.
            if st.alive && st.host == target.local_host() {
                let ping = ControlRequest::new(ControlKind::Ping, t.pid, 0)
                    .on_host(target.host.as_deref());
                st.responds = matches!(bus.control_request(s, ping, Duration::from_millis(1000)), Ok(Some(r)) if r.ok == 1 && r.pid == t.pid);
            }
            stages.insert(s.as_str().to_string(), st);
        }
    }
    let supervisor_rss_bytes = supervisor_pid.map(rss_of_pid).unwrap_or(0);
    let total_rss_bytes = supervisor_rss_bytes
        + stages
            .values()
            .filter(|s| s.host == target.local_host())
            .map(|s| s.rss_bytes)
            .sum::<u64>();
    let nodes = node_list
        .into_iter()
        .filter(|n| n.name != "x2c-status")
        .collect();
    Ok(Status {
        pipeline: pipeline.to_string(),
        host: target.host.clone(),
        up,
        supervisor_pid,
        supervisor_rss_bytes,
        nodes,
        stages,
        total_rss_bytes,
        shm: shm_usage(&domain),
        bridges,
    })
}

fn mb(b: u64) -> String {
    format!("{:.1} MB", b as f64 / 1e6)
}

pub fn print_human(s: &Status, out: &mut dyn Write) -> io::Result<()> {
    match s.supervisor_pid {
        Some(pid) => writeln!(
            out,
            "pipeline `{}`: up (supervisor pid {pid}, RSS {})",
            s.pipeline,
            mb(s.supervisor_rss_bytes)
        ),
        None => writeln!(out, "pipeline `{}`: not up", s.pipeline),
    }?;
    if !s.stages.is_empty() {
        writeln!(
            out,
            "{:<8} {:<10} {:>7} {:>5} {:<9} {:>8} {:>8} {:>7} {:>8} {:>9} {:>9}",
            "stage",
            "host",
            "pid",
            "alive",
            "state",
            "in",
            "out",
            "dropped",
            "rate_hz",
            "p50_us",
            "rss"
        )?;
        for st in Stage::ALL {
            if let Some(x) = s.stages.get(st.as_str()) {
                writeln!(
                    out,
                    "{:<8} {:<10} {:>7} {:>5} {:<9} {:>8} {:>8} {:>7} {:>8.1} {:>9} {:>9}",
                    st.as_str(),
                    if x.host.is_empty() { "-" } else { &x.host },
                    x.pid,
                    if x.alive { "yes" } else { "no" },
                    x.state.as_str(),
                    x.frames_in,
                    x.frames_out,
                    x.dropped,
                    x.rate_out_hz,
                    x.compute_us.p50,
                    mb(x.rss_bytes)
                )?;
            }
        }
    }
    for (h, b) in &s.bridges {
        writeln!(out,
            "bridge {h}: pid {} {} peers {} sent {} received {} lost {} dropped {} undelivered {} resent {} duplicates {} refused peers {} rtt {} us clock offset {:.3} ms +- {}",
            b.pid,
            b.state.as_str(),
            b.peers,
            b.sent,
            b.received,
            b.lost,
            b.dropped,
            b.undelivered,
            b.resent,
            b.duplicates,
            b.refused_peers,
            b.rtt_us,
            b.clock_offset_ns as f64 / 1e6,
            b.clock_uncertainty_ns
                .map_or("unknown".to_string(), |u| format!("{:.3} ms", u as f64 / 1e6)),
        )?;
    }
    let alive = s.nodes.iter().filter(|n| n.alive).count();
    writeln!(
        out,
        "iceoryx2 nodes: {} alive, {} dead",
        alive,
        s.nodes.len() - alive
    )?;
    for n in &s.nodes {
        writeln!(
            out,
            "  {:<16} pid {:>7} {}",
            n.name,
            n.pid,
            if n.alive { "alive" } else { "DEAD (stale)" }
        )?;
    }
    writeln!(
        out,
        "shared memory: {} objects, {} mapped, {} resident; total RSS of the set {}",
        s.shm.files,
        mb(s.shm.mapped_bytes),
        mb(s.shm.resident_bytes),
        mb(s.total_rss_bytes)
    )?;
    Ok(())
}
