//! The identities of a set on loopback (`tcp/127.0.0.1:P` endpoints): one user name and
//! password per host and monitor, made by the bridges on the first start, so that no process
//! without the set's credentials reaches its keys, not even on this machine.
//!
//! How they are used (`session`): every bridge authenticates to the peers it dials with its
//! name and password (Zenoh's user/password authentication), and checks those who dial it
//! against the set's dictionary (`users`). That check is one-way - the side that dials learns
//! nothing of who answered - so each pair of hosts connects in one direction only (the host
//! whose name sorts first dials), and the dialling side recognises the peer by its Zenoh id,
//! which the peer derives from its own password ([`zid_of`]): a process that lacks that
//! password cannot present it. Monitors always dial, so they are always checked by password.
//!
//! Why not TLS here, as across a network: Zenoh 1.10's TLS link reads and writes one rustls
//! connection from two tasks at once (eclipse-zenoh/zenoh#2557); measured here, a bridge died
//! of it (SIGILL in `rustls::Error::clone`) about once in ten peer restarts. The TCP link has
//! no such state, and on one machine nothing travels where another machine could listen.
//!
//! The folder (`[pipeline] credentials`, default `<config stem>.credentials`) holds `users`
//! (Zenoh's dictionary: `<name>:<password>` a line). It is made whole in a temporary folder
//! and renamed into place (two hosts starting at once: one wins, the other reads its folder),
//! mode 0700, `users` 0600. A folder others may read, or that lacks an identity the config
//! names, is refused; to add an identity, delete the folder (every host restarts).
//!
//! Threat model: a process of the same user can read `users` (as it could read a TLS key of
//! that user) and so be any identity of the set; a process of another user cannot, and without
//! a password nothing gets past the handshake. The Zenoh ids are not secret-grade (they cross
//! loopback in clear, which only root can watch), so the bridges keep them out of their log.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use x2c_shared::config::PipelineConfig;

#[derive(Debug, thiserror::Error)]
pub enum CredentialsError {
    #[error("credentials folder {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("credentials folder {path} is open to other users (mode {mode:o}): chmod 700 it (and 600 its `users`), or delete it to make new identities")]
    Open { path: PathBuf, mode: u32 },
    #[error("credentials folder {path} has no identity for {name:?} (the config changed since it was made): delete the folder to make new ones, then restart every host of the set")]
    Missing { path: PathBuf, name: String },
    #[error("credentials folder {path}: `users` is not `<name>:<password>` lines")]
    Malformed { path: PathBuf },
}

/// One identity of a loopback set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Login {
    pub user: String,
    pub password: String,
    /// The set's dictionary (every identity's password), for checking who dials.
    pub users_file: PathBuf,
}

impl Login {
    /// The Zenoh id this identity's session takes.
    pub fn zid(&self) -> String {
        zid_of(&self.password)
    }
}

/// Every identity the set needs: its hosts and its monitors.
pub fn names(cfg: &PipelineConfig) -> Vec<String> {
    let mut n: Vec<String> = cfg.host_names().iter().map(|h| h.to_string()).collect();
    n.extend(crate::topology::monitors(cfg));
    n
}

/// The Zenoh id of the identity with `password`: 16 bytes of SHA-256 over it, in hex, the
/// first digit never 0 (Zenoh refuses leading zeros).
pub fn zid_of(password: &str) -> String {
    let mut d = Sha256::digest(format!("x2c zenoh id:{password}").as_bytes());
    d[0] |= 0x10;
    d[..16].iter().map(|b| format!("{b:02x}")).collect()
}

/// `name`'s login in the set's folder, making the folder first if there is none.
pub fn login(cfg: &PipelineConfig, name: &str) -> Result<Login, CredentialsError> {
    let dir = cfg.credentials_dir();
    ensure(&dir, &names(cfg))?;
    let users = load(&dir)?;
    let password = users
        .get(name)
        .cloned()
        .ok_or_else(|| CredentialsError::Missing {
            path: dir.clone(),
            name: name.to_string(),
        })?;
    Ok(Login {
        user: name.to_string(),
        password,
        users_file: dir.join("users"),
    })
}

/// Every identity's password, by name.
pub fn load(dir: &Path) -> Result<BTreeMap<String, String>, CredentialsError> {
    let path = dir.join("users");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            l.split_once(':')
                .map(|(u, p)| (u.trim().to_string(), p.trim().to_string()))
                .filter(|(u, p)| !u.is_empty() && !p.is_empty())
                .ok_or_else(|| CredentialsError::Malformed { path: path.clone() })
        })
        .collect()
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CredentialsError + '_ {
    move |source| CredentialsError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Makes `dir` with a login for each of `names` unless it exists; checks it either way.
pub fn ensure(dir: &Path, names: &[String]) -> Result<(), CredentialsError> {
    if !dir.exists() {
        let tmp = dir.with_file_name(format!(
            ".{}.tmp-{}",
            dir.file_name().unwrap_or_default().to_string_lossy(),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(&tmp)
            .map_err(io(&tmp))?;
        let made = generate(&tmp, names);
        let placed = made.and_then(|()| match std::fs::rename(&tmp, dir) {
            Ok(()) => {
                tracing::info!(folder = %dir.display(), identities = names.len(), "made the set's identities");
                Ok(())
            }
            // Another host of the set made it first: use theirs.
            Err(_) if dir.is_dir() => Ok(()),
            Err(e) => Err(io(dir)(e)),
        });
        let _ = std::fs::remove_dir_all(&tmp);
        placed?;
    }
    check(dir, names)
}

fn check(dir: &Path, names: &[String]) -> Result<(), CredentialsError> {
    if !dir.join("users").exists() {
        return Err(CredentialsError::Missing {
            path: dir.to_path_buf(),
            name: names.first().cloned().unwrap_or_default(),
        });
    }
    for p in [dir.to_path_buf(), dir.join("users")] {
        let mode = std::fs::metadata(&p).map_err(io(&p))?.mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(CredentialsError::Open { path: p, mode });
        }
    }
    let users = load(dir)?;
    match names.iter().find(|n| !users.contains_key(*n)) {
        Some(n) => Err(CredentialsError::Missing {
            path: dir.to_path_buf(),
            name: n.clone(),
        }),
        None => Ok(()),
    }
}

/// 32 random bytes in hex, from the kernel's generator.
fn password() -> Result<String, CredentialsError> {
    let path = Path::new("/dev/urandom");
    let mut b = [0u8; 32];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut b))
        .map_err(io(path))?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// The dictionary of `names`, written into `dir`.
fn generate(dir: &Path, names: &[String]) -> Result<(), CredentialsError> {
    let mut text = String::new();
    for n in names {
        text.push_str(&format!("{n}:{}\n", password()?));
    }
    let path = dir.join("users");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)
        .map_err(io(&path))?;
    f.write_all(text.as_bytes()).map_err(io(&path))?;
    f.sync_all().map_err(io(&path))?;
    // The umask may have taken bits away; never added any.
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).map_err(io(&path))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("x2c-creds-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("scratch");
        d
    }

    #[test]
    fn made_once_private_and_checked() {
        let d = scratch("made").join("set.credentials");
        let names = vec!["robot".to_string(), "vision".to_string()];
        ensure(&d, &names).expect("made");
        let mode = |p: &Path| std::fs::metadata(p).expect("meta").mode() & 0o777;
        assert_eq!(mode(&d), 0o700);
        assert_eq!(mode(&d.join("users")), 0o600);
        let users = load(&d).expect("users");
        assert_eq!(users.len(), 2);
        assert_ne!(users["robot"], users["vision"]);
        assert_eq!(users["robot"].len(), 64);
        ensure(&d, &names).expect("reused");
        assert_eq!(load(&d).expect("users"), users, "made once");
        assert_ne!(zid_of(&users["robot"]), zid_of(&users["vision"]));
        assert_eq!(zid_of(&users["robot"]).len(), 32);
        assert!((0..200).all(|i| !zid_of(&i.to_string()).starts_with('0')));

        let more = vec!["robot".to_string(), "lab-monitor".to_string()];
        let e = ensure(&d, &more).expect_err("a new name");
        assert!(e.to_string().contains("lab-monitor"), "{e}");

        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        let e = ensure(&d, &names).expect_err("open folder");
        assert!(e.to_string().contains("755"), "{e}");
    }
}
