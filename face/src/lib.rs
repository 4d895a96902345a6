//! LivePortrait motion transfer as a library, apart from the stage process that runs it (so the
//! `x2c` command's offline tools need no service crate):
//!
//! BlazeFace face detection ([`blazeface`]), a smoothed similarity crop ([`crop`]), the
//! user-supplied bundle and its checks ([`bundle`]), LivePortrait's motion extractor, motion
//! relative to a neutral reference, stitching and warping_spade ([`motion`], [`liveportrait`]),
//! the source image ([`source`]) and ONNX Runtime sessions ([`session`]).
//! `scripts/make_liveportrait_standin.py` writes stand-ins with the real tensor names and shapes.
//!
//! It also backs `x2c face detect` and `x2c models check|bench` ([`cli`]).

pub mod blazeface;
pub mod bundle;
pub mod cli;
pub mod crop;
pub mod error;
pub mod image;
pub mod landmarks;
pub mod liveportrait;
pub mod motion;
pub mod pasteback;
pub mod precision;
pub mod session;
pub mod source;

/// Permanent warp set-up errors for [`x2c_shared::exit::code_of`]: the bundle, the source
/// image, the face detector file, and the mapping model's contract ([`x2c_model::is_permanent`]).
pub fn is_permanent(e: &(dyn std::error::Error + 'static)) -> bool {
    use bundle::BundleError;
    // `WarpError`'s variants are transparent: the error they wrap is not in the `source()`
    // chain, so look inside.
    match e.downcast_ref::<liveportrait::WarpError>() {
        Some(liveportrait::WarpError::Bundle(b)) => return is_permanent(b),
        Some(liveportrait::WarpError::Detect(d)) => return is_permanent(d),
        Some(liveportrait::WarpError::Image(i)) => return is_permanent(i),
        Some(liveportrait::WarpError::Source(s)) => return is_permanent(s),
        _ => {}
    }
    x2c_model::is_permanent(e)
        || matches!(
            e.downcast_ref::<BundleError>(),
            Some(
                BundleError::NoDir { .. }
                    | BundleError::Missing { .. }
                    | BundleError::Mismatch { .. }
                    | BundleError::Dtype { .. }
                    | BundleError::TensorRtPlugin { .. }
                    | BundleError::PartialFaceModels { .. }
            )
        )
        || matches!(
            e.downcast_ref::<source::SourceError>(),
            Some(
                source::SourceError::Missing { .. }
                    | source::SourceError::Decode { .. }
                    | source::SourceError::IdentityMismatch { .. }
                    | source::SourceError::FramingMismatch { .. }
                    | source::SourceError::NoFace { .. }
            )
        )
        || matches!(
            e.downcast_ref::<blazeface::DetectError>(),
            Some(blazeface::DetectError::Missing { .. } | blazeface::DetectError::Mismatch { .. })
        )
}
