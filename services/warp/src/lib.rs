//! The warp stage: camera frames in (`frames`), robot-face frames out (`warped`).
//!
//! * `mode = "passthrough"` forwards each frame unchanged ([`passthrough`]).
//! * `mode = "liveportrait"` makes a fixed image of the robot's face show the performer's
//!   expression ([`stage`]) with the motion-transfer library `x2c-face` (`face/`): detection,
//!   crop, motion extraction, stitching, warping. The bundle is user-supplied and checked at
//!   start.

pub mod passthrough;
pub mod stage;

use anyhow::Result;
use x2c_shared::config::WarpMode;
use x2c_shared::runtime::StageRuntime;

pub use passthrough::output_bytes;

pub fn run(rt: &mut StageRuntime) -> Result<()> {
    match rt.config.warp.mode {
        WarpMode::Passthrough => passthrough::run(rt),
        WarpMode::Liveportrait => stage::run(rt),
    }
}
