//! The warp's error, in its own module: the LivePortrait pipeline ([`crate::liveportrait`])
//! and the face models it runs ([`crate::landmarks`]) both return it, and neither should have
//! to import the other for it.

use crate::blazeface::DetectError;
use crate::bundle::BundleError;
use crate::image::ImageError;
use crate::motion::MotionError;
use crate::source::SourceError;

/// Why a warp (or loading what it runs) failed.
#[derive(Debug, thiserror::Error)]
pub enum WarpError {
    #[error(transparent)]
    Bundle(#[from] BundleError),
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error(transparent)]
    Motion(#[from] MotionError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error("{model}: {msg}")]
    Run { model: String, msg: String },
}
