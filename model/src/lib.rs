//! x2c's ONNX models, shared by the regress and warp stages, `x2c eval` and the `x2c` command, so
//! that no service imports another:
//!
//! * [`ortlib`]: finding the ONNX Runtime library (`ort`'s load-dynamic) and the process-wide
//!   environment;
//! * [`mapping`]: the mapping network behind its contract ([`MappingModel`]), checked against
//!   the graph at load;
//! * [`preprocess`]: the contract's preprocessing, exactly (bilinear or area, normalisation);
//! * [`onnx_meta`]: a model's contract read straight from the ONNX file's metadata, without an
//!   ONNX Runtime session (the warp stage only needs the contract's `source_image`).

pub mod mapping;
pub mod onnx_meta;
pub mod ortlib;
pub mod preprocess;

pub use mapping::{MappingModel, ModelError};
pub use onnx_meta::{read_contract, read_metadata};

/// Permanent model errors for [`x2c_shared::exit::code_of`]: a model file that is missing,
/// fails its contract or whose graph does not match it. A runtime failure (the ONNX Runtime
/// library, a session that cannot be built) may pass and is not permanent.
pub fn is_permanent(e: &(dyn std::error::Error + 'static)) -> bool {
    matches!(
        e.downcast_ref::<ModelError>(),
        Some(
            ModelError::Missing { .. } | ModelError::Contract { .. } | ModelError::Mismatch { .. }
        )
    )
}
