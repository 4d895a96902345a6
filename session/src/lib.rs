//! x2c sessions as MCAP files (<https://mcap.dev>), the robotics standard that Foxglove,
//! Lichtblick, PlotJuggler, Rerun and ROS 2's rosbag2 read: the channels and their JSON
//! schemas ([`channels`]), each bus message as JSON ([`encode`]), the writer ([`writer`]) and
//! the reader behind `x2c session info` and the replays ([`read`]).
//!
//! Its own crate so that the writer, zstd and the reader are built only where sessions are:
//! the `x2c` command's `session` feature (on in `make build` and `make test`, off in the
//! demo's build).

pub mod channels;
pub mod encode;
pub mod read;
pub mod writer;

use std::path::{Path, PathBuf};

pub use channels::Topic;
pub use read::{Message, SessionFile, SessionInfo, Stream};
pub use writer::{SessionClock, SessionWriter};

/// Why a session file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The file does not start with MCAP's magic bytes.
    #[error("{path}: not an MCAP file (it does not start with MCAP's magic bytes)")]
    NotMcap { path: PathBuf },
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The MCAP writer or reader refused.
    #[error("{path}: MCAP: {source}")]
    Mcap {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
}

impl SessionError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> SessionError {
        SessionError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub(crate) fn mcap(path: &Path, source: mcap::McapError) -> SessionError {
        SessionError::Mcap {
            path: path.to_path_buf(),
            source,
        }
    }
    /// A file that is not a session file at all (`exit::EX_CONFIG`, 78): nothing to retry.
    pub fn is_permanent(&self) -> bool {
        matches!(self, SessionError::NotMcap { .. })
    }
}
