//! The shipped default mapping model (`models/x2c-default.onnx`; how it was trained and how
//! well it does: models/README.md). It is embedded so that an installed binary needs no
//! checkout: a config without `regress.model` gets it, written once into a cache directory
//! ([`cache_dir`]; not the runtime directory, which `x2c down` leaves empty).

use std::io::Write;
use std::path::{Path, PathBuf};

/// The model file's bytes.
pub const BYTES: &[u8] = include_bytes!("../../models/x2c-default.onnx");
/// Its file name.
pub const NAME: &str = "x2c-default.onnx";

/// Where [`install`] puts this build's copy: `$XDG_CACHE_HOME/x2c/models/<hash>`, else
/// `$HOME/.cache/x2c/models/<hash>`, else `/var/tmp/x2c-<uid>/models/<hash>`. `<hash>` is
/// the bytes' FNV-1a 64, so a build with another default never takes an older build's file.
pub fn cache_dir() -> PathBuf {
    let base = match (std::env::var_os("XDG_CACHE_HOME"), std::env::var_os("HOME")) {
        (Some(d), _) if !d.is_empty() => PathBuf::from(d).join("x2c"),
        (_, Some(h)) if !h.is_empty() => PathBuf::from(h).join(".cache/x2c"),
        // SAFETY: getuid has no preconditions.
        _ => PathBuf::from(format!("/var/tmp/x2c-{}", unsafe { libc::getuid() })),
    };
    base.join("models").join(format!("{:016x}", fingerprint()))
}

/// FNV-1a 64 of [`BYTES`], computed once per process (6 MB: a few ms).
fn fingerprint() -> u64 {
    static HASH: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *HASH.get_or_init(|| {
        BYTES.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        })
    })
}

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
