//! `x2c down`: stops a running pipeline through its supervisor, which stops the stages in
//! order (the actuator eases the robot to neutral first).

use std::time::Duration;

use anyhow::{bail, Context, Result};

use crate::status::TargetArgs;
use crate::supervisor;

/// How long `x2c down` waits for the supervisor to finish stopping the set.
const STOP_LIMIT: Duration = Duration::from_secs(30);

/// `x2c down`'s flags.
#[derive(Debug, clap::Args)]
pub struct DownArgs {
    #[command(flatten)]
    pub target: TargetArgs,
}

/// Sends the supervisor SIGTERM and waits until it is gone.
pub fn cli(a: DownArgs) -> Result<()> {
    let t = a.target.resolve()?;
    let p = t.domain();
    let Some(pid) = supervisor::read_pid(&supervisor::pid_file_of(&p))
        .filter(|&pid| supervisor::process_alive(pid))
    else {
        bail!("pipeline `{p}` is not up");
    };
    // SAFETY: plain kill(2).
    unsafe { libc::kill(pid as i32, libc::SIGTERM) };
    let gone = crate::procs::wait_gone(pid, STOP_LIMIT)
        .with_context(|| format!("waiting for supervisor {pid} of `{p}`"))?;
    if !gone {
        bail!("supervisor {pid} of `{p}` did not stop within {STOP_LIMIT:?}");
    }
    match &t.host {
        Some(h) => crate::report::line(format_args!(
            "pipeline `{}` stopped on host {h}",
            t.pipeline
        )),
        None => crate::report::line(format_args!("pipeline `{p}` stopped")),
    }
}
