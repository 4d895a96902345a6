//! `x2c`: a dispatch. Every command's flags and its run live in the command's own module
//! (`Cmd::Collect(a) => collect::cli(a)`); reports print through `x2c::report`; the exit
//! protocol is `x2c_shared::exit::main`, the same in every binary.

use clap::{Parser, Subcommand};
use x2c::{bench, collect, demo, down, estop, monitor, record, session, status, supervisor, swap};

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
    Up(supervisor::UpArgs),
    /// Stop a running pipeline (its `x2c up` stops the stages in order).
    Down(down::DownArgs),
    /// Show a pipeline's processes, counters, memory and shared memory.
    Status(status::StatusArgs),
    /// Run the embedded default: synthetic source -> passthrough warp -> shipped model -> log sink.
    Demo(demo::DemoArgs),
    /// Collect an X2C dataset from a robot: play animations through the actuator (its safety
    /// envelope), film the robot, keep (image, command sent) pairs once the pose settled.
    /// Rerun the same command to resume an interrupted collection.
    Collect(collect::CollectArgs),
    /// Record a running pipeline as a side-by-side video: captured | warped | the robot's twin
    /// (the virtual face rendered from the commands the actuator sent), with a caption.
    Record(record::RecordArgs),
    /// Session files (MCAP, `x2c record --mcap`): `info`.
    Session {
        #[command(subcommand)]
        cmd: session::SessionCmd,
    },
    /// Watch a running pipeline (terminal UI; `--json` for scripts).
    Monitor(monitor::MonitorArgs),
    /// Replace a running stage without stopping the robot (make before break).
    Swap(swap::SwapArgs),
    /// Latch (or with --reset clear) the actuator's e-stop, on this host or, on a multi-host
    /// set, through the robot host's bridge; acknowledged end to end. The robot host's own
    /// `x2c-actuate --estop` is the one to rely on.
    Estop(estop::EstopArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: bench::BenchCmd,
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
    WakePeer(bench::wake::PeerArgs),
    #[command(hide = true)]
    BenchPeer(bench::bus::PeerArgs),
}

fn main() {
    let cli = Cli::parse();
    x2c_shared::log::init(cli.log_format);
    let role = match cli.cmd {
        Cmd::Up(_) | Cmd::Demo(_) | Cmd::Collect(_) => "supervisor",
        _ => "x2c",
    };
    let span = x2c_shared::log::process_span(role, 0);
    x2c_shared::exit::main(span, is_permanent, || run(cli.cmd));
}

/// The permanent error kinds of the crates above `x2c-shared` (exit 78).
fn is_permanent(e: &(dyn std::error::Error + 'static)) -> bool {
    x2c_face::is_permanent(e) || session::is_permanent(e)
}

fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Up(a) => supervisor::cli(a),
        Cmd::Down(a) => down::cli(a),
        Cmd::Status(a) => status::cli(a),
        Cmd::Demo(a) => demo::cli(a),
        Cmd::Collect(a) => collect::cli(a),
        Cmd::Record(a) => record::cli(a),
        Cmd::Session { cmd } => session::cli(cmd),
        Cmd::Monitor(a) => monitor::cli(a),
        Cmd::Swap(a) => swap::cli(a),
        Cmd::Estop(a) => estop::cli(a),
        Cmd::Bench { what } => bench::cli(what),
        Cmd::Face { cmd } => x2c_face::cli::run_face(cmd),
        Cmd::Models { cmd } => x2c_face::cli::run_models(cmd),
        Cmd::Dataset { cmd } => x2c_dataset::run(cmd),
        Cmd::Eval(a) => x2c_eval::run(a, (demo::DEFAULT_MODEL_NAME, demo::DEFAULT_MODEL)),
        Cmd::WakePeer(a) => bench::wake::peer_cli(a),
        Cmd::BenchPeer(a) => bench::bus::peer_cli(a),
    }
}
