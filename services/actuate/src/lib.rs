//! The actuate stage: the only process that talks to the robot.
//!
//! Control vectors in (`x2c/<pipeline>/controls`), one frame per tick out through a robot link.
//! Every value passes the safety envelope ([`envelope`]: safety ranges, velocity and
//! acceleration limits planned so the range is never overshot, stale-input watchdog, latched
//! e-stop), driven by one fixed-rate tick loop ([`ticker`]) that the live service, replay, the
//! jitter bench and the tests share. There is no second path to a link.

pub mod bench;
pub mod envelope;
pub mod gate;
pub mod limiter;
pub mod link;
pub mod profile;
pub mod replay;
pub mod second;
pub mod service;
#[cfg(feature = "session")]
pub mod session_replay;
pub mod state;
pub mod status;
pub mod ticker;
pub mod ticks;
pub mod truth;
pub mod video;
pub mod wire;

pub use service::{run, LogLine};

/// Permanent actuator set-up errors for [`x2c_shared::exit::code_of`]: the robot profile and a
/// malformed link spec. A device that is busy, locked by another writer or gone may pass.
pub fn is_permanent(e: &(dyn std::error::Error + 'static)) -> bool {
    e.is::<profile::ProfileError>()
        || matches!(
            e.downcast_ref::<link::LinkError>(),
            Some(link::LinkError::Spec { .. })
        )
}
