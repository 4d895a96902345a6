//! `x2c-actuate`: the actuate stage (`--config`, started by `x2c up`), plus the offline tools
//! that run the same tick loop: `--replay`, `--print-profile`, `--bench-jitter`, and the
//! e-stop / reset commands for a running actuator.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Parser;
use x2c_actuate::envelope::{Envelope, EnvelopeConfig, StartState};
use x2c_actuate::gate::InputRules;
use x2c_actuate::link::writer::Sink;
use x2c_actuate::link::LinkSpec;
use x2c_actuate::profile::Profile;
use x2c_actuate::replay::{self, ScriptIo};
use x2c_actuate::ticker::{self, LoopConfig, SkipClock};
use x2c_actuate::{bench, service};
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{ControlKind, ControlRequest, Stage};
use x2c_shared::runtime::{StageCli, StageRuntime};

#[derive(Debug, Parser)]
#[command(about = "The x2c actuator: safety envelope, fixed-rate writer, robot links")]
struct Cli {
    /// Pipeline config (TOML). Without a tool flag: run the actuate stage (as `x2c up` does).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the effective limits as JSON (one object per control) and exit.
    #[arg(long)]
    print_profile: bool,
    /// Robot profile (TOML); default: the config's `actuate.profile`, else the built-in one.
    #[arg(long)]
    profile: Option<PathBuf>,
    /// Replay a JSONL file of control vectors on a virtual clock (as fast as possible), or a
    /// session file (`x2c record --mcap`): its recorded vectors on the recorded tick schedule.
    #[arg(long, value_name = "IN.jsonl|SESSION.mcap")]
    replay: Option<PathBuf>,
    /// Replay of a session: run this long after its last recorded arrival (the ease to
    /// neutral once the input stopped).
    #[arg(long, default_value_t = 2000)]
    replay_tail_ms: u64,
    /// Replay: where ticks go (repeatable), e.g. `jsonl:OUT.jsonl`, `serial:/dev/pts/3`.
    #[arg(long)]
    sink: Vec<String>,
    /// Replay: also render every tick as the robot's twin into this MP4 (H.264, one frame
    /// per tick at the tick rate).
    #[arg(long, value_name = "OUT.mp4")]
    video: Option<PathBuf>,
    /// Replay: tick rate (10-500 Hz, default 50).
    #[arg(long)]
    rate: Option<f64>,
    /// Replay: persist and resume through this state file (default: none, a cold start).
    #[arg(long)]
    state: Option<PathBuf>,
    /// Replay: stale-input timeout.
    #[arg(long, default_value_t = 500)]
    stale_timeout_ms: u64,
    /// Replay: input older than this (capture stamp) is stale.
    #[arg(long, default_value_t = 1500)]
    max_input_age_ms: u64,
    /// Replay: target smoothing time constant (0 = off).
    #[arg(long, default_value_t = 0.0)]
    smoothing_ms: f64,
    /// Latch the e-stop of the actuator of `--config`'s pipeline.
    #[arg(long)]
    estop: bool,
    /// Clear a latched e-stop of the actuator of `--config`'s pipeline.
    #[arg(long)]
    reset: bool,
    /// Measure tick jitter (tick loop vs naive sleep loop, idle and loaded) and print a table.
    #[arg(long)]
    bench_jitter: bool,
    /// Bench: seconds per measurement.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Bench: tick rates, comma separated.
    #[arg(long, default_value = "100,500")]
    rates: String,
    /// Bench: `idle`, `loaded` or `both`.
    #[arg(long, default_value = "both")]
    load: String,
    /// Bench: CPU hog threads for the loaded runs (default: one per core).
    #[arg(long)]
    load_threads: Option<usize>,
    /// Bench: spin window before each deadline.
    #[arg(long, default_value_t = 100)]
    spin_us: u64,
    /// Bench: also run the tick loop under SCHED_FIFO at this priority (0 = skip).
    #[arg(long, default_value_t = 50)]
    rt_priority: i32,
}

/// Flags that select one of the offline tools; without any, the arguments are the stage's own
/// (`x2c_shared::runtime::StageCli`, whatever the supervisor passes).
const TOOL_FLAGS: [&str; 7] = [
    "--print-profile",
    "--replay",
    "--bench-jitter",
    "--estop",
    "--reset",
    "--help",
    "-h",
];

fn main() {
    x2c_shared::log::init(None);
    let tool = std::env::args().any(|a| {
        TOOL_FLAGS
            .iter()
            .any(|f| a == *f || a.starts_with(&format!("{f}=")))
    });
    if tool {
        let cli = Cli::parse();
        x2c_shared::exit::main(tracing::Span::none(), x2c_actuate::is_permanent, || {
            dispatch(cli)
        });
    } else {
        let cli = StageCli::parse();
        let span = x2c_shared::log::process_span(Stage::Actuate.as_str(), cli.args.generation);
        x2c_shared::exit::main(span, x2c_actuate::is_permanent, || {
            let mut rt = StageRuntime::start(Stage::Actuate, &cli.args)?;
            service::run(&mut rt)
        });
    }
}

fn dispatch(cli: Cli) -> Result<()> {
    if cli.print_profile {
        return print_profile(&cli);
    }
    if cli.bench_jitter {
        return bench_jitter(&cli);
    }
    if let Some(input) = &cli.replay {
        return run_replay(&cli, input);
    }
    let Some(config) = cli.config.clone() else {
        bail!("--estop and --reset need --config (the pipeline whose actuator to address)");
    };
    send_estop(&config, cli.estop)
}

fn profile_of(cli: &Cli) -> Result<Profile> {
    if let Some(p) = &cli.profile {
        return Ok(Profile::load(p)?);
    }
    if let Some(c) = &cli.config {
        let cfg = PipelineConfig::load(c)?;
        return Ok(Profile::load_or_default(cfg.actuate.profile.as_deref())?);
    }
    Ok(Profile::default_profile())
}

fn print_profile(cli: &Cli) -> Result<()> {
    let p = profile_of(cli)?;
    writeln!(
        std::io::stdout().lock(),
        "{}",
        serde_json::to_string_pretty(&p.to_json())?
    )?;
    Ok(())
}

fn run_replay(cli: &Cli, input: &std::path::Path) -> Result<()> {
    let rate_hz = cli.rate.unwrap_or(50.0);
    if !(10.0..=500.0).contains(&rate_hz) {
        bail!("--rate {rate_hz} is outside 10..=500 Hz");
    }
    if cli.max_input_age_ms < cli.stale_timeout_ms || cli.stale_timeout_ms == 0 {
        bail!("need 0 < --stale-timeout-ms <= --max-input-age-ms");
    }
    if cli.sink.is_empty() && cli.video.is_none() {
        bail!("--replay needs at least one --sink (e.g. --sink jsonl:out.jsonl) or --video");
    }
    let profile = std::sync::Arc::new(profile_of(cli)?);
    let cwd = std::env::current_dir().unwrap_or_default();
    let mut sinks = Vec::new();
    for s in &cli.sink {
        let spec = LinkSpec::parse(s, &cwd)?;
        spec.check_rate(rate_hz)?;
        let link = spec
            .open(&profile)
            .with_context(|| format!("sink {}", spec.describe()))?;
        sinks.push(Sink::inline(spec.describe(), link));
    }
    if let Some(path) = &cli.video {
        let video = x2c_actuate::video::VideoSink::create(path, rate_hz)?;
        sinks.push(Sink::inline(
            format!("video:{}", path.display()),
            Box::new(video),
        ));
    }
    let source = replay_source(cli, input)?;
    let (mut state, start) = match &cli.state {
        Some(p) => {
            let (sf, start, _) = service::open_state(p, &profile, false)?;
            (Some(sf), start)
        }
        None => (None, StartState::neutral(&profile)),
    };
    let cfg = EnvelopeConfig {
        rate_hz,
        input: InputRules {
            stale_timeout_ns: cli.stale_timeout_ms * 1_000_000,
            max_age_ns: cli.max_input_age_ms * 1_000_000,
            ..InputRules::default()
        },
        smoothing_ms: cli.smoothing_ms,
    };
    let mut env = Envelope::new((*profile).clone(), cfg, start);
    let first_ns = source.start_ns;
    let lines = source.lines;
    let mut io = ScriptIo::new(source.events, source.end_ns, false);
    let mut clock = SkipClock::new(first_ns, source.skips);
    let report = ticker::run(
        &mut env,
        &mut clock,
        &mut io,
        &mut sinks,
        state.as_mut(),
        LoopConfig {
            rate_hz,
            start_ns: Some(first_ns),
            stop_ease_ns: 0,
            idle_margin_ns: 0,
        },
    );
    let failed: Vec<String> = sinks
        .into_iter()
        .filter_map(|s| s.close(Duration::from_secs(5)).err())
        .collect();
    if !failed.is_empty() {
        bail!("replay: {}", failed.join("; "));
    }
    tracing::info!(
        input = %source.what,
        lines,
        ticks = report.ticks,
        rate_hz,
        rejected_for_time_stamp = io.rejected,
        estop_latched_at_end = env.estopped(),
        "replay: done"
    );
    Ok(())
}

/// The replay's input, whichever file it came from: events at their arrival times, the loop's
/// first deadline, the deadline it runs to, the deadlines it skips.
struct ReplaySource {
    events: Vec<(u64, x2c_actuate::envelope::Event)>,
    start_ns: u64,
    end_ns: u64,
    skips: std::collections::HashMap<u64, u64>,
    /// Input records used (JSONL lines; session: vectors, e-stops and resets).
    lines: u64,
    what: String,
}

/// A session file (MCAP's magic bytes) or JSONL lines.
fn replay_source(cli: &Cli, input: &std::path::Path) -> Result<ReplaySource> {
    let mut head = [0u8; 8];
    let is_mcap = std::fs::File::open(input)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok()
        && head == *b"\x89MCAP0\r\n";
    if is_mcap {
        return session_source(cli, input);
    }
    let parsed = replay::load(input)?;
    for s in parsed.skipped_lines.iter().take(5) {
        tracing::info!(detail = %s, "replay: skipped an input line");
    }
    if !parsed.unknown_names.is_empty() {
        tracing::info!(
            controls = ?parsed.unknown_names,
            "replay: ignored unknown controls"
        );
    }
    if parsed.lines as usize == parsed.skipped_lines.len() {
        bail!("replay input {} has no usable line", input.display());
    }
    Ok(ReplaySource {
        start_ns: parsed.first_ns,
        end_ns: parsed.last_ns,
        lines: parsed.lines - parsed.skipped_lines.len() as u64,
        events: parsed.events,
        skips: Default::default(),
        what: "jsonl".into(),
    })
}

#[cfg(feature = "session")]
fn session_source(cli: &Cli, input: &std::path::Path) -> Result<ReplaySource> {
    let s = x2c_actuate::session_replay::load(input, cli.replay_tail_ms * 1_000_000)?;
    if let Some(cut) = &s.cut {
        tracing::warn!(file = %input.display(), cut = %cut,
            "the session file has no summary (cut short): replaying what is readable up to the cut");
    }
    if !s.saw_start {
        tracing::warn!(
            "the recording attached to a running actuator (no first tick in the file): the replay starts from neutral at its first recorded deadline, and may differ from the live commands until the two have converged"
        );
    }
    if s.missing_vectors > 0 || s.other_actuators > 0 {
        tracing::warn!(missing_vectors = s.missing_vectors, other_actuators = s.other_actuators,
            "replay: arrivals left out (their vector is not in the file, or another actuator process took them)");
    }
    tracing::info!(
        vectors = s.vectors,
        pid = s.pid,
        skips = s.skips.len(),
        "replay: session"
    );
    Ok(ReplaySource {
        lines: s.events.len() as u64,
        events: s.events,
        start_ns: s.start_ns,
        end_ns: s.end_ns,
        skips: s.skips,
        what: format!("session {}", input.display()),
    })
}

#[cfg(not(feature = "session"))]
fn session_source(_cli: &Cli, input: &std::path::Path) -> Result<ReplaySource> {
    bail!(
        "{} is a session file (MCAP): this x2c-actuate was built without sessions (`--features session`; `make build` has them)",
        input.display()
    )
}

fn send_estop(config: &std::path::Path, estop: bool) -> Result<()> {
    let cfg = PipelineConfig::load(config)?;
    let bus = x2c_shared::bus::Bus::open_on(
        &cfg.pipeline.name,
        cfg.host_of(Stage::Actuate),
        "x2c-actuate-cli",
        cfg.pipeline.mode,
        Duration::from_millis(cfg.pipeline.block_timeout_ms),
    )?;
    let kind = if estop {
        ControlKind::EStop
    } else {
        ControlKind::Reset
    };
    let resp = bus.control_request(
        Stage::Actuate,
        ControlRequest::new(kind, 0, 0),
        x2c_shared::time::CONTROL_REQUEST_TIMEOUT,
    )?;
    match resp {
        Some(r) if r.ok == 1 => {
            writeln!(
                std::io::stdout().lock(),
                "x2c-actuate: {} accepted by pid {}",
                if estop { "e-stop" } else { "reset" },
                r.pid
            )?;
            Ok(())
        }
        Some(r) => bail!("the actuator (pid {}) refused the request", r.pid),
        None => bail!(
            "no actuator of pipeline {} answered within 3 s{}",
            cfg.pipeline.name,
            if estop {
                " - THE E-STOP IS NOT LATCHED; cut the robot's power"
            } else {
                ""
            }
        ),
    }
}

fn bench_jitter(cli: &Cli) -> Result<()> {
    let rates: Vec<f64> = cli
        .rates
        .split(',')
        .map(|r| {
            r.trim()
                .parse::<f64>()
                .with_context(|| format!("--rates: {r:?}"))
        })
        .collect::<Result<_>>()?;
    if rates.iter().any(|r| !(10.0..=500.0).contains(r)) {
        bail!("--rates must lie in 10..=500 Hz");
    }
    let loads = match cli.load.as_str() {
        "both" => vec!["idle".to_string(), "loaded".to_string()],
        "idle" | "loaded" => vec![cli.load.clone()],
        l => bail!("--load {l:?}: idle, loaded or both"),
    };
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let o = bench::BenchOptions {
        seconds: cli.seconds,
        rates_hz: rates,
        loads,
        load_threads: cli.load_threads.unwrap_or(cores),
        spin: Duration::from_micros(cli.spin_us),
        rt_priority: (cli.rt_priority > 0).then_some(cli.rt_priority),
    };
    tracing::info!(
        row_s = o.seconds,
        cores,
        hog_threads_when_loaded = o.load_threads,
        "jitter bench: starting"
    );
    let rows = bench::run(&o, |r| {
        tracing::info!(
            loop_kind = %r.loop_kind,
            rate_hz = r.rate_hz,
            load = %r.load,
            lateness_p99_us = (r.lateness.p99_us * 10.0).round() / 10.0,
            "jitter bench: row done"
        )
    });
    let mut out = std::io::stdout().lock();
    write!(out, "{}", bench::table(&rows))?;
    writeln!(out, "{}", serde_json::to_string(&rows)?)?;
    Ok(())
}
