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

pub const OK: i32 = 0;
pub const FAILURE: i32 = 1;
pub const USAGE: i32 = 2;
pub const CONFIG: i32 = 78;

/// A permanent configuration error that has no typed error of its own (a missing config key
/// that only one stage needs, say): anything in an error chain that is this exits 78.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigFault(pub String);

impl ConfigFault {
    pub fn new(msg: impl Into<String>) -> ConfigFault {
        ConfigFault(msg.into())
    }
}

/// The permanent error kinds `x2c-shared` knows: config files, model contracts, [`ConfigFault`].
pub fn is_permanent(e: &(dyn Error + 'static)) -> bool {
    e.is::<crate::config::ConfigError>()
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

/// Makes a write to a closed stdout end the process quietly with exit 0 instead of a panic and
/// a backtrace. Rust ignores SIGPIPE, so such a write fails with `EPIPE`, and `println!` panics
/// on that; every binary's output goes through `println!`, so the one place to catch it is the
/// panic hook. Any other panic keeps the default report.
pub fn quiet_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.contains("failed printing to stdout") && msg.contains("Broken pipe") {
            std::process::exit(OK);
        }
        default(info);
    }));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("outer")]
    struct Outer(#[source] Box<dyn Error + Send + Sync>);

    fn chain<'a>(e: &'a (dyn Error + 'static)) -> Vec<&'a (dyn Error + 'static)> {
        let mut v = vec![e];
        let mut cur = e;
        while let Some(s) = cur.source() {
            v.push(s);
            cur = s;
        }
        v
    }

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
    }
}
