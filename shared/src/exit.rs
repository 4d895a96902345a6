//! Exit codes of every x2c binary and of `x2c up` itself (README, "Exit codes"), so that what
//! runs them - the supervisor, systemd, a lab's scripts - can tell an error that restarting
//! cannot fix from one that may pass:
//!
//! | code | meaning |
//! |---|---|
//! | 0 | ok; also a closed stdout (`x2c monitor --json \| head -n 1`): quietly |
//! | 1 | runtime failure, possibly transient: ONNX Runtime library, a busy serial device, camera, ffmpeg, a crash |
//! | 2 | usage (clap's own code for a bad command line) |
//! | 78 | permanent configuration error (`EX_CONFIG` of sysexits.h): the config file, a model file missing or failing its contract, the warp bundle, the robot profile |
//!
//! The supervisor does not restart a stage that exited 78; the set stops in order and `x2c up`
//! exits 78 itself.

use std::error::Error;

/// Success, or a closed stdout.
pub const OK: i32 = 0;
/// A runtime failure that a restart may get past.
pub const FAILURE: i32 = 1;
/// A bad command line (clap's own code).
pub const USAGE: i32 = 2;
/// A permanent configuration error (`EX_CONFIG`): the supervisor does not restart on it.
pub const CONFIG: i32 = 78;

/// A permanent configuration error that has no typed error of its own (a missing config key
/// that only one stage needs, say): anything in an error chain that is this exits 78.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigFault(
    /// What is wrong, naming the key or file.
    pub String,
);

impl ConfigFault {
    /// A fault with this message (it is the whole error text).
    pub fn new(msg: impl Into<String>) -> ConfigFault {
        ConfigFault(msg.into())
    }
}

/// The permanent error kinds `x2c-shared` knows: config files, host and pipeline names, model
/// contracts, [`ConfigFault`].
pub fn is_permanent(e: &(dyn Error + 'static)) -> bool {
    e.is::<crate::config::ConfigError>()
        || e.is::<crate::hosts::HostError>()
        || e.is::<crate::hosts::FramesPriorityError>()
        || e.is::<crate::config::PipelineNameError>()
        || matches!(
            e.downcast_ref::<crate::runtime::RuntimeError>(),
            Some(crate::runtime::RuntimeError::Config(_))
        )
        || e.is::<crate::contract::ContractError>()
        || e.is::<ConfigFault>()
}

/// True for a write to a closed pipe (the reader, `head` say, has gone).
pub fn is_broken_pipe(e: &(dyn Error + 'static)) -> bool {
    e.downcast_ref::<std::io::Error>()
        .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
}

/// The exit code of an error chain (outermost first, as `anyhow::Error::chain` gives it):
/// [`OK`] for a closed stdout, [`CONFIG`] if any error in it is permanent by [`is_permanent`]
/// or by `permanent` (the kinds of the crates above this one: model files, bundles, profiles),
/// else [`FAILURE`].
pub fn code_of<'a>(
    chain: impl IntoIterator<Item = &'a (dyn Error + 'static)>,
    permanent: impl Fn(&(dyn Error + 'static)) -> bool,
) -> i32 {
    let mut code = FAILURE;
    for e in chain {
        if is_broken_pipe(e) {
            return OK;
        }
        if is_permanent(e) || permanent(e) {
            code = CONFIG;
        }
    }
    code
}

/// The error chain of `e`, outermost first (what [`code_of`] reads).
pub fn chain<'a>(e: &'a (dyn Error + 'static)) -> impl Iterator<Item = &'a (dyn Error + 'static)> {
    std::iter::successors(Some(e), |&e| e.source())
}

/// The end of every x2c binary's `main`, so that all of them keep one exit protocol: runs
/// `run` inside the process's log `span`; on an error, logs it (all its causes, one line)
/// unless it is a closed stdout, and exits with [`code_of`] its chain. `permanent` names the
/// permanent error kinds of the crates above this one. Returns only on success.
///
/// A closed stdout (`x2c monitor --json | head -n 1`) is an error like any other here: every
/// printer writes with `writeln!` to a locked stdout and passes the `io::Error` up, so it
/// reaches this chain as `BrokenPipe` and exits 0 quietly (Rust ignores SIGPIPE, so the write
/// fails with `EPIPE` instead of killing the process).
pub fn main<E>(
    span: tracing::Span,
    permanent: impl Fn(&(dyn Error + 'static)) -> bool,
    run: impl FnOnce() -> Result<(), E>,
) where
    E: AsRef<dyn Error + Send + Sync + 'static> + std::fmt::Display,
{
    let code = {
        let _in_span = span.enter();
        let result = run();
        // Every bus and port of `run` is dropped now: what the process leaves in /dev/shm goes
        // if it was the last of its domains' processes (`bus::sweep`).
        crate::bus::sweep::sweep_opened();
        match result {
            Ok(()) => return,
            Err(e) => {
                let code = code_of(chain(e.as_ref()), permanent);
                if code != OK {
                    tracing::error!("{e:#}");
                }
                code
            }
        }
    };
    std::process::exit(code);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("outer")]
    struct Outer(#[source] Box<dyn Error + Send + Sync>);

    #[test]
    fn codes_by_kind() {
        let cfg = Outer(Box::new(ConfigFault::new("warp.bundle is required")));
        assert_eq!(code_of(chain(&cfg), |_| false), CONFIG);
        let io = Outer(Box::new(std::io::Error::other("device busy")));
        assert_eq!(code_of(chain(&io), |_| false), FAILURE);
        assert_eq!(code_of(chain(&io), |e| e.is::<std::io::Error>()), CONFIG);
        let pipe = Outer(Box::new(std::io::Error::from(
            std::io::ErrorKind::BrokenPipe,
        )));
        assert_eq!(code_of(chain(&pipe), |_| false), OK);
        let host = Outer(Box::new(crate::hosts::HostError::BadName("Robot".into())));
        assert_eq!(code_of(chain(&host), |_| false), CONFIG);
        let name = Outer(Box::new(crate::config::PipelineNameError("a/b".into())));
        assert_eq!(code_of(chain(&name), |_| false), CONFIG);
    }
}
