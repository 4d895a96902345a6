//! The identities of a set on loopback (`tcp/127.0.0.1:P` endpoints): x2c runs TLS there too,
//! with certificates it makes for the set on the first start, so that no process without the
//! set's credentials reaches its keys, not even on this machine.
//!
//! Why TLS and not Zenoh's user/password authentication: the latter authenticates only the
//! side that connects. The side that accepts proves nothing, and Zenoh's access control sees
//! no user name for it, so a host could not restrict what it sends to or takes from the peer
//! it dialled. With mutual TLS both ends present a certificate and both apply the same rules.
//!
//! The folder (`[pipeline] credentials`, default `<config stem>.credentials`): `ca.pem`, and
//! for every host and monitor `<name>.pem` and `<name>.key`. It is made whole in a temporary
//! folder and renamed into place (two hosts starting at once: one wins, the other reads its
//! folder), mode 0700, keys 0600. The CA's key is never written: nobody, not even this user,
//! can later mint another identity for the set; to add one, delete the folder (every host
//! restarts with new identities). A folder others may read, or that lacks an identity the
//! config names, is refused.
//!
//! Threat model: a process of the same user can read these keys (as it can read any TLS key
//! of that user); a process of another user cannot, and without a key nothing gets past the
//! TLS handshake.

use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use x2c_shared::config::PipelineConfig;

#[derive(Debug, thiserror::Error)]
pub enum CredentialsError {
    #[error("credentials folder {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("credentials folder {path} is open to other users (mode {mode:o}): chmod 700 it, or delete it to make new identities")]
    Open { path: PathBuf, mode: u32 },
    #[error("credentials folder {path} has no identity for {name:?} (the config changed since it was made): delete the folder to make new ones, then restart every host of the set")]
    Missing { path: PathBuf, name: String },
    #[error("making the set's certificates: {0}")]
    Generate(#[from] rcgen::Error),
}

/// The files of one identity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// Every identity the set needs: its hosts and its monitors.
pub fn names(cfg: &PipelineConfig) -> Vec<String> {
    let mut n: Vec<String> = cfg.host_names().iter().map(|h| h.to_string()).collect();
    n.extend(crate::acl::monitors(cfg));
    n
}

/// `name`'s identity in the set's folder, making the folder first if there is none.
pub fn identity(cfg: &PipelineConfig, name: &str) -> Result<Identity, CredentialsError> {
    let dir = cfg.credentials_dir();
    ensure(&dir, &names(cfg))?;
    let id = Identity {
        ca: dir.join("ca.pem"),
        cert: dir.join(format!("{name}.pem")),
        key: dir.join(format!("{name}.key")),
    };
    Ok(id)
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CredentialsError + '_ {
    move |source| CredentialsError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Makes `dir` with identities for `names` unless it exists; checks it either way.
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
                tracing::info!(folder = %dir.display(), identities = names.len(), "made the set's TLS identities");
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
    let mode = std::fs::metadata(dir).map_err(io(dir))?.mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(CredentialsError::Open {
            path: dir.to_path_buf(),
            mode,
        });
    }
    for n in names {
        for f in [format!("{n}.pem"), format!("{n}.key")] {
            let p = dir.join(&f);
            let meta = std::fs::metadata(&p).map_err(|_| CredentialsError::Missing {
                path: dir.to_path_buf(),
                name: n.clone(),
            })?;
            if f.ends_with(".key") && meta.mode() & 0o077 != 0 {
                return Err(CredentialsError::Open {
                    path: p,
                    mode: meta.mode() & 0o777,
                });
            }
        }
    }
    Ok(())
}

fn write_new(path: &Path, text: &str, mode: u32) -> Result<(), CredentialsError> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(path)
        .map_err(io(path))?;
    f.write_all(text.as_bytes()).map_err(io(path))?;
    f.sync_all().map_err(io(path))?;
    // The umask may have taken bits away; never added any.
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).map_err(io(path))
}

/// A CA and one certificate per name (common name = the name; valid for 127.0.0.1, ::1 and
/// localhost), written into `dir`. The CA's key stays in memory and is dropped here.
fn generate(dir: &Path, names: &[String]) -> Result<(), CredentialsError> {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
        KeyUsagePurpose, SanType,
    };
    let ca_key = KeyPair::generate()?;
    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    ca.distinguished_name
        .push(DnType::CommonName, "x2c set CA (made on this machine)");
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca_cert = ca.self_signed(&ca_key)?;
    write_new(&dir.join("ca.pem"), &ca_cert.pem(), 0o644)?;
    for n in names {
        let key = KeyPair::generate()?;
        let mut p = CertificateParams::new(vec!["localhost".to_string()])?;
        for ip in ["127.0.0.1", "::1"] {
            if let Ok(addr) = ip.parse() {
                p.subject_alt_names.push(SanType::IpAddress(addr));
            }
        }
        p.distinguished_name.push(DnType::CommonName, n.as_str());
        p.is_ca = IsCa::ExplicitNoCa;
        p.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        let cert = p.signed_by(&key, &ca_cert, &ca_key)?;
        write_new(&dir.join(format!("{n}.pem")), &cert.pem(), 0o644)?;
        write_new(&dir.join(format!("{n}.key")), &key.serialize_pem(), 0o600)?;
    }
    Ok(())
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
        assert_eq!(mode(&d.join("robot.key")), 0o600);
        assert!(!d.join("ca.key").exists(), "the CA key is never written");
        let before = std::fs::read(d.join("robot.pem")).expect("pem");
        ensure(&d, &names).expect("reused");
        assert_eq!(std::fs::read(d.join("robot.pem")).expect("pem"), before);

        let more = vec!["robot".to_string(), "lab-monitor".to_string()];
        let e = ensure(&d, &more).expect_err("a new name");
        assert!(e.to_string().contains("lab-monitor"), "{e}");

        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        let e = ensure(&d, &names).expect_err("open folder");
        assert!(e.to_string().contains("755"), "{e}");
    }
}
