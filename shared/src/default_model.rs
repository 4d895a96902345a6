//! The shipped default mapping model (`models/x2c-default.onnx`; how it was trained and how
//! well it does: models/README.md). It is embedded so that an installed binary needs no
//! checkout: a config without `regress.model` gets it, written once into the runtime directory.

use std::io::Write;
use std::path::{Path, PathBuf};

/// The model file's bytes.
pub const BYTES: &[u8] = include_bytes!("../../models/x2c-default.onnx");
/// Its file name.
pub const NAME: &str = "x2c-default.onnx";

/// Writes the default model to `dir/x2c-default.onnx` unless an identical-sized copy is there
/// (write to a temporary name, then rename: a concurrent reader never sees half a file) and
/// returns the path.
pub fn install(dir: &Path) -> std::io::Result<PathBuf> {
    let path = dir.join(NAME);
    if std::fs::metadata(&path).is_ok_and(|m| m.len() == BYTES.len() as u64) {
        return Ok(path);
    }
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join(format!(".{NAME}.{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(BYTES)?;
    f.sync_all()?;
    std::fs::rename(&tmp, &path)?;
    Ok(path)
}
