//! Finding and loading the ONNX Runtime shared library at run time (`ort`'s load-dynamic).
//! `scripts/setup.sh` puts the library from the pinned PyPI wheel at `.x2c/lib/`.

use std::path::PathBuf;
use std::sync::OnceLock;

/// Places searched, in order.
pub fn candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    for var in ["X2C_ORT_DYLIB", "ORT_DYLIB_PATH"] {
        if let Some(p) = std::env::var_os(var) {
            out.push(PathBuf::from(p));
        }
    }
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            out.push(dir.join("libonnxruntime.so"));
            // target/{debug,release}/ inside a checkout
            out.push(dir.join("../../.x2c/lib/libonnxruntime.so"));
        }
    }
    out.push(PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../.x2c/lib/libonnxruntime.so"
    )));
    out
}

/// The process-wide ONNX Runtime environment (created once).
pub fn environment() -> Result<&'static ort::environment::Environment, String> {
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    ENV.get_or_init(|| {
        let cands = candidates();
        let Some(path) = cands.iter().find(|p| p.is_file()) else {
            return Err(format!(
                "ONNX Runtime library not found (run scripts/setup.sh, or set X2C_ORT_DYLIB); looked at: {}",
                cands.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
            ));
        };
        let builder = ort::init_from(path).map_err(|e| format!("loading {}: {e}", path.display()))?;
        builder.with_name("x2c").build().map_err(|e| format!("ONNX Runtime environment: {e}"))
    })
    .as_ref()
    .map_err(Clone::clone)
}
