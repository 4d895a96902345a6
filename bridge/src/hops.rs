//! `X2C_BRIDGE_HOPS=<dir>` (benchmarks only): the stamps of each control vector this bridge
//! sends, and of each lossless one its Zenoh callback delivers (the common case, `receive::Core`),
//! so that `x2c bench hosts` can split a vector's crossing hop by hop (the producer's wake-up of
//! the sending thread, the sending bridge's work, Zenoh, the receiving bridge's work, the
//! consumer's wake-up). Kept in memory (a push under a lock, ~100 ns, next to a crossing of
//! ~400 us) and written once, at the bridge's stop, to `<dir>/<host>.hops`: writing on the way
//! would add a system call to what it measures. Unset, nothing is recorded. Stamps are this
//! machine's monotonic clock (both "hosts" of a bench are this machine).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Mutex;

use x2c_shared::hops::MAX_ROWS;
pub use x2c_shared::hops::{Row, ENV};

/// This bridge's rows, and where they go at its stop.
pub struct HopLog {
    path: PathBuf,
    rows: Mutex<Vec<Row>>,
}

impl HopLog {
    /// From the environment: `None` unless [`ENV`] names a directory.
    pub fn from_env(host: &str) -> Option<HopLog> {
        let dir = PathBuf::from(std::env::var_os(ENV)?);
        Some(HopLog {
            path: dir.join(format!("{host}.hops")),
            rows: Mutex::new(Vec::new()),
        })
    }

    pub fn record(&self, row: Row) {
        let mut rows = self.rows.lock().unwrap_or_else(|p| p.into_inner());
        if rows.len() < MAX_ROWS {
            rows.push(row);
        }
    }

    /// Writes the rows (at the bridge's stop); a failure is logged, never the bridge's end.
    pub fn write(&self) {
        let rows = self.rows.lock().unwrap_or_else(|p| p.into_inner());
        let text: String = rows.iter().map(|r| r.line() + "\n").collect();
        let written =
            std::fs::File::create(&self.path).and_then(|mut f| f.write_all(text.as_bytes()));
        match written {
            Ok(()) => {
                tracing::info!(path = %self.path.display(), rows = rows.len(), "hop stamps written")
            }
            Err(e) => {
                tracing::warn!(path = %self.path.display(), error = %e, "could not write the hop stamps")
            }
        }
    }
}
