use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use x2c::bench::{self, Transport};
use x2c::bench_wake;
use x2c::demo::{self, DemoOptions};
use x2c::{status, supervisor};
use x2c_shared::config::{runtime_dir, validate_pipeline_name, DeliveryMode, PipelineConfig};
use x2c_shared::msg::Stage;

#[derive(Parser)]
#[command(
    name = "x2c",
    version,
    about = "Real-time humanoid facial expression imitation (X2CNet) as four processes over iceoryx2"
)]
struct Cli {
    /// stderr as text lines or one JSON object per line (also `X2C_LOG_FORMAT`; a pipeline's
    /// stages follow `x2c up`'s choice). Levels: `RUST_LOG` (default info).
    #[arg(long, global = true, value_enum)]
    log_format: Option<x2c_shared::log::LogFormat>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// The X2C dataset tool chain on the virtual face: sample, render, ssim, stats, show, bench.
    Dataset {
        #[command(subcommand)]
        cmd: x2c_dataset::DatasetCmd,
    },
    /// A mapping model's accuracy (MAE, SD, SEM, 95 % CI, per control/group) vs RC/RT/MEAN/LMKC.
    Eval(x2c_eval::EvalArgs),
    /// Start the service set of a pipeline config and supervise it until Ctrl-C / `x2c down`.
    Up {
        /// Pipeline config file (TOML).
        #[arg(long)]
        config: PathBuf,
        /// On a multi-host config ([hosts]): the host this machine is; starts that host's
        /// stages and its bridge.
        #[arg(long)]
        host: Option<String>,
    },
    /// Stop a running pipeline (its `x2c up` stops the stages in order).
    Down {
        /// The pipeline of this config file.
        #[arg(long, conflicts_with = "pipeline")]
        config: Option<PathBuf>,
        /// The pipeline of this name (default `demo`).
        #[arg(long)]
        pipeline: Option<String>,
        /// On a multi-host set: this machine's host.
        #[arg(long)]
        host: Option<String>,
    },
    /// Show a pipeline's processes, counters, memory and shared memory.
    Status {
        /// The pipeline of this config file.
        #[arg(long, conflicts_with = "pipeline")]
        config: Option<PathBuf>,
        /// The pipeline of this name (default `demo`).
        #[arg(long)]
        pipeline: Option<String>,
        /// On a multi-host set: this machine's host (all stages and bridges are shown).
        #[arg(long)]
        host: Option<String>,
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Run the embedded default: synthetic source -> passthrough warp -> shipped model -> log sink.
    Demo {
        /// Frames the synthetic performer plays.
        #[arg(long, default_value_t = 150)]
        frames: u64,
        /// Capture rate; 0 = as fast as the pipeline takes frames.
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Pipeline name (its services are x2c/<name>/...).
        #[arg(long, default_value = "demo")]
        pipeline: String,
        /// Delivery mode: lossless (back-pressure) or realtime (newest frame wins).
        #[arg(long, value_enum, default_value = "lossless")]
        mode: DeliveryMode,
        /// A mapping model to use instead of the shipped default.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Print one JSON object as the last line.
        #[arg(long)]
        json: bool,
        /// Also record a side-by-side video (captured | warped | the robot's twin, with a
        /// caption) into this MP4; it ends with the input going stale after the last frame.
        #[arg(long, value_name = "FILE.mp4")]
        video: Option<PathBuf>,
        /// Run the set as two hosts on this machine (vision: capture, warp, regress; robot:
        /// actuate), each with its own shared memory and bridge, Zenoh over 127.0.0.1.
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..=2), conflicts_with = "video")]
        hosts: Option<u32>,
    },
    /// Collect an X2C dataset from a robot: play animations through the actuator (its safety
    /// envelope), film the robot, keep (image, command sent) pairs once the pose settled.
    /// Rerun the same command to resume an interrupted collection.
    Collect {
        /// Pipeline config: its capture source films the robot (`twin` = the virtual robot),
        /// its actuate section drives it (link, profile). Warp and regress are not started.
        #[arg(long)]
        config: PathBuf,
        /// A folder of animation files (`*.json`, x2c-sim's key-frame format), played in name
        /// order.
        #[arg(long)]
        animations: PathBuf,
        /// The dataset directory (X2C release layout); an existing collection is resumed.
        #[arg(long)]
        out: PathBuf,
        /// A pose is settled once no control's command changed for this long.
        #[arg(long, default_value_t = 100)]
        settle_ms: u64,
        /// Then this much more before the frame is taken (the robot's own lag).
        #[arg(long, default_value_t = 50)]
        extra_delay_ms: u64,
        /// Sample spacing along each animation (the paper: 0.05 s).
        #[arg(long, default_value_t = 0.05)]
        dt: f64,
        /// Drop a pair whose image has SSIM above this with the last kept one.
        #[arg(long, default_value_t = 0.99)]
        threshold: f64,
        /// Give a sample up (counted unsettled) after this long.
        #[arg(long, default_value_t = 5000)]
        sample_timeout_ms: u64,
        /// Print the report as one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Record a running pipeline as a side-by-side video: captured | warped | the robot's twin
    /// (the virtual face rendered from the commands the actuator sent), with a caption.
    Record {
        /// The running pipeline.
        #[arg(long, default_value = "demo")]
        pipeline: String,
        /// The MP4 to write (H.264, yuv420p); `<FILE>.frames.jsonl` says what each frame shows.
        #[arg(long, value_name = "FILE.mp4")]
        out: PathBuf,
        /// Stop after this many seconds (default: at Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
        /// Frame rate of the video (and of hold frames while no new input comes).
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Stop once the input has been stale this long (after at least one frame).
        #[arg(long, value_name = "MS")]
        until_stale_ms: Option<u64>,
        /// Print JSON lines: one when recording starts, the report at the end.
        #[arg(long)]
        json: bool,
    },
    /// Watch a running pipeline (terminal UI; `--json` for scripts).
    Monitor {
        /// The pipeline to watch (default `demo`).
        #[arg(long, conflicts_with = "config")]
        pipeline: Option<String>,
        /// The pipeline of this config file.
        #[arg(long)]
        config: Option<PathBuf>,
        /// On a multi-host set: this machine's host (all stages and bridges are shown).
        #[arg(long)]
        host: Option<String>,
        /// Print one JSON object per second instead of the UI.
        #[arg(long)]
        json: bool,
        /// With --json: print one object, then exit.
        #[arg(long, requires = "json")]
        once: bool,
    },
    /// Replace a running stage without stopping the robot (make before break).
    Swap {
        /// The stage to replace.
        #[arg(value_enum)]
        stage: Stage,
        /// A new mapping model for regress.
        #[arg(long, conflicts_with = "new_config")]
        model: Option<PathBuf>,
        /// A new pipeline config for the stage (same pipeline name and mode).
        #[arg(long = "config", id = "new_config")]
        new_config: Option<PathBuf>,
        /// The running pipeline (default: the new config's, else `demo`).
        #[arg(long)]
        pipeline: Option<String>,
        /// A multi-host set: its config (with [hosts]). A stage on another host than
        /// `--host` is swapped by that host's supervisor, through its bridge.
        #[arg(long, requires = "host")]
        set: Option<PathBuf>,
        /// With --set: the host this machine is.
        #[arg(long)]
        host: Option<String>,
    },
    /// Latch (or with --reset clear) the actuator's e-stop, on this host or, on a multi-host
    /// set, through the robot host's bridge; acknowledged end to end. The robot host's own
    /// `x2c-actuate --estop` is the one to rely on.
    Estop {
        /// The pipeline config (with [hosts] on a multi-host set).
        #[arg(long)]
        config: PathBuf,
        /// On a multi-host set: the host this machine is.
        #[arg(long)]
        host: Option<String>,
        /// Clear a latched e-stop instead.
        #[arg(long)]
        reset: bool,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Face detection (BlazeFace) and the warp stage's neutral reference.
    Face {
        #[command(subcommand)]
        cmd: x2c_face::cli::FaceCmd,
    },
    /// LivePortrait bundles: check, benchmark, source-image identity.
    Models {
        #[command(subcommand)]
        cmd: x2c_face::cli::ModelsCmd,
    },
    #[command(hide = true)]
    WakePeer {
        #[arg(long, value_enum)]
        kind: bench_wake::WakeKind,
        #[arg(long)]
        tag: String,
        #[arg(long)]
        wakes: usize,
        #[arg(long)]
        ping_fd: Option<i32>,
        #[arg(long)]
        pong_fd: Option<i32>,
    },
    #[command(hide = true)]
    BenchPeer {
        #[arg(long, value_enum)]
        transport: Transport,
        #[arg(long)]
        tag: String,
        #[arg(long)]
        bytes: usize,
        #[arg(long)]
        frames: usize,
        #[arg(long)]
        socket: PathBuf,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// What the recording side channel costs a stage per frame (no tap / idle tap / recorder).
    Record {
        /// Frames per row.
        #[arg(long, default_value_t = 600)]
        frames: usize,
        /// Print the rows as one JSON array as the last line.
        #[arg(long)]
        json: bool,
    },
    /// The wake-up floor: one process waking another at a fixed rate (iceoryx2 event, eventfd).
    Wake {
        /// Wake-ups per row.
        #[arg(long, default_value_t = 600)]
        wakes: usize,
        /// Rate of the wake-ups.
        #[arg(long, default_value_t = 30.0)]
        hz: f64,
        /// Print the rows as one JSON array as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Pipeline overhead (x2c demo) next to the wake-up floor, in the same run.
    Overhead {
        /// Floor + demo runs.
        #[arg(long, default_value_t = 3)]
        runs: usize,
        /// Frames per demo run.
        #[arg(long, default_value_t = 3000)]
        frames: u64,
        /// Capture rate (and the floor's wake-up rate).
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Wake-ups per floor row.
        #[arg(long, default_value_t = 600)]
        wakes: usize,
        /// Print the runs as one JSON array as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Control-stream gaps over live swaps of regress, and restart time after SIGKILL.
    Swap {
        /// Live swaps of regress to measure.
        #[arg(long, default_value_t = 20)]
        swaps: usize,
        /// SIGKILLs of regress to measure the restart time of.
        #[arg(long, default_value_t = 5)]
        kills: usize,
        /// Capture rate of the pipeline under test.
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
    },
    /// Crossing hosts: control vectors and 512x512 frames across two bridges (Zenoh on
    /// loopback) vs within one host, paced and with frames in transit, 512x512 at a fixed
    /// rate, lossless; beside Zenoh alone and the wake-up floor; the bridges' CPU and wake-ups
    /// idle and at the rate.
    Hosts {
        #[command(flatten)]
        opts: x2c::bench_hosts::HostsOptions,
        /// Print the result as one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
    /// One-way frame latency between two processes: x2c's bus vs a Unix domain socket.
    Bus {
        /// Frames of the flat-out runs.
        #[arg(long, default_value_t = 2000)]
        frames: usize,
        /// Frames at the fixed rate (30 Hz) run.
        #[arg(long, default_value_t = 300)]
        rate_frames: usize,
        /// Rate of the fixed-rate runs.
        #[arg(long, default_value_t = 30.0)]
        hz: f64,
        /// Frame width (RGB8).
        #[arg(long, default_value_t = 512)]
        width: u32,
        /// Frame height.
        #[arg(long, default_value_t = 512)]
        height: u32,
        /// Print the four rows (flat bus, flat uds, rate bus, rate uds) as one JSON array last.
        #[arg(long)]
        json: bool,
    },
}

fn main() {
    x2c_shared::exit::quiet_broken_pipe();
    let cli = Cli::parse();
    x2c_shared::log::init(cli.log_format);
    let role = match cli.cmd {
        Cmd::Up { .. } | Cmd::Demo { .. } | Cmd::Collect { .. } => "supervisor",
        _ => "x2c",
    };
    let span = x2c_shared::log::process_span(role, 0);
    let _in_span = span.enter();
    if let Err(e) = run(cli) {
        let code = x2c_shared::exit::code_of(e.chain(), x2c_face::is_permanent);
        if code != x2c_shared::exit::OK {
            tracing::error!("{e:#}");
        }
        std::process::exit(code);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Up { config, host } => supervisor::up(&config, host.as_deref()),
        Cmd::Down {
            config,
            pipeline,
            host,
        } => {
            let t = status::Target::resolve(config.as_deref(), pipeline, host)?;
            let p = t.domain();
            let pidf = runtime_dir(&p).join("supervisor.pid");
            let Some(pid) = supervisor::read_pid(&pidf).filter(|&p| supervisor::process_alive(p))
            else {
                bail!("pipeline `{p}` is not up");
            };
            // SAFETY: plain kill(2).
            unsafe { libc::kill(pid as i32, libc::SIGTERM) };
            // The supervisor stops its stages in order first (the actuator eases to neutral).
            let gone = x2c::procs::wait_gone(pid, Duration::from_secs(30))
                .with_context(|| format!("waiting for supervisor {pid} of `{p}`"))?;
            if !gone {
                bail!("supervisor {pid} of `{p}` did not stop within 30 s");
            }
            match &t.host {
                Some(h) => println!("pipeline `{}` stopped on host {h}", t.pipeline),
                None => println!("pipeline `{p}` stopped"),
            }
            Ok(())
        }
        Cmd::Status {
            config,
            pipeline,
            host,
            json,
        } => {
            let t = status::Target::resolve(config.as_deref(), pipeline, host)?;
            let s = status::collect(&t)?;
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                status::print_human(&s);
            }
            Ok(())
        }
        Cmd::Demo {
            frames,
            fps,
            pipeline,
            mode,
            model,
            json,
            video,
            hosts,
        } => {
            validate_pipeline_name(&pipeline).map_err(anyhow::Error::msg)?;
            let opts = DemoOptions {
                two_hosts: hosts == Some(2),
                pipeline,
                frames,
                fps,
                mode: match mode {
                    DeliveryMode::Lossless => "lossless",
                    DeliveryMode::Realtime => "realtime",
                }
                .into(),
                model,
                video,
                ..DemoOptions::default()
            };
            let report = demo::run(&opts)?;
            demo::print_human(&report);
            if json {
                println!("{}", serde_json::to_string(&report)?);
            }
            Ok(())
        }
        Cmd::Collect {
            config,
            animations,
            out,
            settle_ms,
            extra_delay_ms,
            dt,
            threshold,
            sample_timeout_ms,
            json,
        } => {
            if !(dt.is_finite() && dt > 0.0 && (0.0..=1.0).contains(&threshold)) {
                bail!("need --dt > 0 and --threshold in [0, 1]");
            }
            supervisor::install_signal_handlers();
            let mut o = x2c::collect::CollectOptions::new(&config, &animations, &out);
            o.settle_ms = settle_ms;
            o.extra_delay_ms = extra_delay_ms;
            o.dt_s = dt;
            o.threshold = threshold;
            o.sample_timeout_ms = sample_timeout_ms;
            let r = x2c::collect::run(&o, supervisor::signalled)?;
            println!(
                "{}: {} pairs; this run kept {}, dropped {} moving, {} duplicate, {} unsettled; {} samples done before; coverage chart {}",
                r.out.display(),
                r.pairs,
                r.kept,
                r.dropped_moving,
                r.dropped_duplicate,
                r.unsettled,
                r.resumed_past,
                r.coverage_png.display()
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(())
        }
        Cmd::Record {
            pipeline,
            out,
            seconds,
            fps,
            until_stale_ms,
            json,
        } => {
            validate_pipeline_name(&pipeline).map_err(anyhow::Error::msg)?;
            supervisor::install_signal_handlers();
            let mut o = x2c::record::RecordOptions::new(&pipeline, &out);
            o.seconds = seconds;
            o.fps = fps;
            o.until_stale_ms = until_stale_ms;
            let r = x2c::record::run(&o, supervisor::signalled, || {
                tracing::info!("recording pipeline `{pipeline}` into {}", out.display());
                if json {
                    println!("{}", serde_json::json!({"event": "recording", "out": out}));
                }
            })?;
            println!(
                "{}: {} frames ({} from control vectors, {} held), {} left out, {} never followed by the actuator, {} ticks missed; CPU {:.1} s ({:.0} % of a core)",
                r.out.display(),
                r.frames,
                r.vector_frames,
                r.hold_frames,
                r.left_out,
                r.not_followed,
                r.ticks_missed,
                r.cpu_s,
                r.cpu_percent_of_core
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(())
        }
        Cmd::Bench {
            what: BenchCmd::Swap { swaps, kills, fps },
        } => {
            let r = x2c::bench_swap::run(swaps, kills, fps)?;
            println!(
                "{} swaps at {fps} fps: largest control gap per swap median {:.1} ms ({:.2} frame periods), max {:.1} ms ({:.2} periods)",
                r.swaps, r.gap_ms_median, r.gap_periods_median, r.gap_ms_max, r.gap_periods_max
            );
            println!("{} SIGKILLs of regress: restart time (kill -> next control vector) median {:.0} ms, all {:?}", r.kills, r.restart_ms_median, r.restart_ms);
            println!(
                "{} control vectors received, {} duplicates",
                r.frames_received, r.duplicates
            );
            println!("{}", serde_json::to_string(&r)?);
            Ok(())
        }
        Cmd::Bench {
            what:
                BenchCmd::Bus {
                    frames,
                    rate_frames,
                    hz,
                    width,
                    height,
                    json,
                },
        } => {
            let mut rows = Vec::new();
            for (n, rate) in [(frames, 0.0), (rate_frames, hz)] {
                for t in [Transport::Bus, Transport::Uds] {
                    rows.push(bench::run_pair(t, n, rate, width, height)?);
                }
            }
            bench::print_table(&rows);
            let ratio = rows[1].p50_us / rows[0].p50_us.max(1e-9);
            println!("flat out: socket p50 / bus p50 = {ratio:.1}x");
            if json {
                println!("{}", serde_json::to_string(&rows)?);
            }
            Ok(())
        }
        Cmd::Swap {
            stage,
            model,
            new_config,
            pipeline,
            set,
            host,
        } => {
            let st = stage;
            let set = match &set {
                Some(c) => {
                    let cfg = PipelineConfig::load(c)?;
                    cfg.check_host(host.as_deref())
                        .map_err(|e| anyhow::anyhow!("{}: {e}", c.display()))?;
                    Some(cfg)
                }
                None => None,
            };
            let p = match (&pipeline, &new_config, &set) {
                (Some(p), _, _) => p.clone(),
                (None, _, Some(cfg)) => cfg.pipeline.name.clone(),
                (None, Some(c), None) => PipelineConfig::load(c)?.pipeline.name,
                (None, None, None) => "demo".into(),
            };
            let (kind, path) = match (model, new_config) {
                (Some(m), _) => (x2c_shared::msg::SwapKind::Model, m),
                (None, Some(c)) => (x2c_shared::msg::SwapKind::Config, c),
                (None, None) => bail!("give --model FILE or --config FILE"),
            };
            let r = match (&set, host.as_deref()) {
                (Some(cfg), Some(here)) => x2c::swap::request_on(cfg, here, st, kind, &path)?,
                _ => x2c::swap::request(&p, st, kind, &path)?,
            };
            println!("{}", x2c_shared::msg::read_fixed_str(&r.message));
            Ok(())
        }
        Cmd::Estop {
            config,
            host,
            reset,
        } => x2c::estop::run(&config, host.as_deref(), reset),
        Cmd::Face { cmd } => x2c_face::cli::run_face(cmd),
        Cmd::Models { cmd } => x2c_face::cli::run_models(cmd),
        Cmd::Monitor {
            pipeline,
            config,
            host,
            json,
            once,
        } => {
            let t = status::Target::resolve(config.as_deref(), pipeline, host)?;
            if json {
                x2c::monitor::run_json(&t, once)
            } else {
                x2c::monitor::run_tui(&t)
            }
        }
        Cmd::Bench {
            what: BenchCmd::Hosts { opts, json },
        } => {
            let b = x2c::bench_hosts::run(opts)?;
            x2c::bench_hosts::print_table(&b);
            if json {
                println!("{}", serde_json::to_string(&b)?);
            }
            Ok(())
        }
        Cmd::Bench {
            what: BenchCmd::Record { frames, json },
        } => {
            let rows = x2c::bench_record::run(frames)?;
            x2c::bench_record::print_table(&rows);
            if json {
                println!("{}", serde_json::to_string(&rows)?);
            }
            Ok(())
        }
        Cmd::Bench {
            what: BenchCmd::Wake { wakes, hz, json },
        } => {
            let rows = vec![
                bench_wake::run(bench_wake::WakeKind::Event, wakes, hz)?,
                bench_wake::run(bench_wake::WakeKind::Eventfd, wakes, hz)?,
            ];
            bench_wake::print_table(&rows);
            if json {
                println!("{}", serde_json::to_string(&rows)?);
            }
            Ok(())
        }
        Cmd::Bench {
            what:
                BenchCmd::Overhead {
                    runs,
                    frames,
                    fps,
                    wakes,
                    json,
                },
        } => {
            let r = bench_wake::overhead(runs, frames, fps, wakes)?;
            bench_wake::print_overhead(&r);
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(())
        }
        Cmd::WakePeer {
            kind,
            tag,
            wakes,
            ping_fd,
            pong_fd,
        } => bench_wake::peer(kind, &tag, wakes, ping_fd, pong_fd),
        Cmd::BenchPeer {
            transport,
            tag,
            bytes,
            frames,
            socket,
        } => bench::peer(transport, &tag, bytes, frames, &socket),
        Cmd::Dataset { cmd } => x2c_dataset::run(cmd),
        Cmd::Eval(a) => x2c_eval::run(a, (x2c::demo::DEFAULT_MODEL_NAME, x2c::demo::DEFAULT_MODEL)),
    }
}
