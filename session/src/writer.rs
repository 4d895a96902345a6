//! [`SessionWriter`]: one MCAP file per session - chunked, zstd, indexed, with a summary when it
//! is finished (also after Ctrl-C: the recorder finishes it on a signal) and readable up to its
//! last whole chunk when it is not (SIGKILL, power loss).
//!
//! Times: every message's `log_time` is when the recorder took it, and `publish_time` the stage's
//! own stamp, both on one clock - the wall clock read once when the file was opened plus the
//! monotonic time since ([`SessionClock`]): wall-clock steps during a session (NTP) do not
//! reorder it, and Foxglove shows real dates.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::channels::Topic;
use crate::SessionError;

/// The MCAP `profile` of an x2c session (no ROS profile: the channels are JSON).
pub const PROFILE: &str = "x2c";
/// Uncompressed bytes per chunk: about one 512x512 frame message. A killed recorder loses at
/// most the chunk it was filling.
pub const CHUNK_BYTES: u64 = 1 << 20;
/// The metadata record that says what the session is (pipeline, host, mode, start).
pub const META_SESSION: &str = "x2c.session";
/// The metadata record written at the end: what the recorder could not keep or see.
pub const META_RECORDING: &str = "x2c.recording";

/// Monotonic ns -> the session's one clock (wall clock at open + monotonic offset).
#[derive(Debug, Clone, Copy)]
pub struct SessionClock {
    wall0_ns: u64,
    mono0_ns: u64,
}

impl SessionClock {
    /// The clock of a session that starts now.
    pub fn start() -> SessionClock {
        let wall0_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        SessionClock {
            wall0_ns,
            mono0_ns: x2c_shared::time::monotonic_ns(),
        }
    }

    /// `mono_ns` (CLOCK_MONOTONIC of this host) on the session's clock. A stamp from before the
    /// session started maps before its start (saturating at 0); 0 (not stamped) stays 0.
    pub fn wall_of(&self, mono_ns: u64) -> u64 {
        if mono_ns == 0 {
            return 0;
        }
        if mono_ns >= self.mono0_ns {
            self.wall0_ns + (mono_ns - self.mono0_ns)
        } else {
            self.wall0_ns.saturating_sub(self.mono0_ns - mono_ns)
        }
    }

    /// Now on the session's clock.
    pub fn now(&self) -> u64 {
        self.wall_of(x2c_shared::time::monotonic_ns())
    }

    /// The wall clock at the session's start (ns since the Unix epoch).
    pub fn wall0_ns(&self) -> u64 {
        self.wall0_ns
    }
}

/// Writes one session file. Channels are added when their first message comes, so the
/// summary lists exactly the channels the file holds.
pub struct SessionWriter {
    w: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    clock: SessionClock,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<Topic, (u16, u32)>,
    counts: BTreeMap<Topic, u64>,
}

impl SessionWriter {
    /// Creates `path` (its folder too) and writes the session's metadata (`META_SESSION`).
    pub fn create(
        path: &Path,
        clock: SessionClock,
        session: &BTreeMap<String, String>,
    ) -> Result<SessionWriter, SessionError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| SessionError::io(path, e))?;
        }
        let file = File::create(path).map_err(|e| SessionError::io(path, e))?;
        let mut w = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("x2c ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(1)
            // On the writer's own thread, at its priority: zstd's worker threads would run
            // beside the robot's stages (the default is one per physical core).
            .compression_threads(0)
            .chunk_size(Some(CHUNK_BYTES))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| SessionError::mcap(path, e))?;
        let mut meta = session.clone();
        meta.insert("start_wall_ns".into(), clock.wall0_ns().to_string());
        w.write_metadata(&mcap::records::Metadata {
            name: META_SESSION.into(),
            metadata: meta,
        })
        .map_err(|e| SessionError::mcap(path, e))?;
        Ok(SessionWriter {
            w,
            path: path.to_path_buf(),
            clock,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            counts: BTreeMap::new(),
        })
    }

    /// The session's clock.
    pub fn clock(&self) -> SessionClock {
        self.clock
    }

    fn channel(&mut self, topic: Topic) -> Result<(u16, u32), SessionError> {
        if let Some(&c) = self.channels.get(&topic) {
            return Ok(c);
        }
        let name = topic.schema_name();
        let schema = match self.schemas.get(name) {
            Some(&id) => id,
            None => {
                let data = serde_json::to_vec(&topic.schema()).unwrap_or_default();
                let id = self
                    .w
                    .add_schema(name, "jsonschema", &data)
                    .map_err(|e| SessionError::mcap(&self.path, e))?;
                self.schemas.insert(name, id);
                id
            }
        };
        let id = self
            .w
            .add_channel(schema, &topic.name(), "json", &BTreeMap::new())
            .map_err(|e| SessionError::mcap(&self.path, e))?;
        self.channels.insert(topic, (id, 0));
        Ok((id, 0))
    }

    /// One message: `log_mono_ns` when the recorder took it, `publish_mono_ns` the stage's own
    /// stamp (both CLOCK_MONOTONIC; 0 = none: the log time is used).
    pub fn write(
        &mut self,
        topic: Topic,
        log_mono_ns: u64,
        publish_mono_ns: u64,
        data: &[u8],
    ) -> Result<(), SessionError> {
        let (id, seq) = self.channel(topic)?;
        let log_time = self.clock.wall_of(log_mono_ns);
        let publish_time = match self.clock.wall_of(publish_mono_ns) {
            0 => log_time,
            t => t,
        };
        self.w
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: seq,
                    log_time,
                    publish_time,
                },
                data,
            )
            .map_err(|e| SessionError::mcap(&self.path, e))?;
        self.channels.insert(topic, (id, seq.wrapping_add(1)));
        *self.counts.entry(topic).or_default() += 1;
        Ok(())
    }

    /// Messages written so far, per topic.
    pub fn counts(&self) -> &BTreeMap<Topic, u64> {
        &self.counts
    }

    /// Writes `recording` as the `META_RECORDING` metadata, then the summary and the indexes.
    pub fn finish(mut self, recording: &BTreeMap<String, String>) -> Result<(), SessionError> {
        self.w
            .write_metadata(&mcap::records::Metadata {
                name: META_RECORDING.into(),
                metadata: recording.clone(),
            })
            .map_err(|e| SessionError::mcap(&self.path, e))?;
        self.w
            .finish()
            .map_err(|e| SessionError::mcap(&self.path, e))?;
        let mut inner = self.w.into_inner();
        std::io::Write::flush(&mut inner).map_err(|e| SessionError::io(&self.path, e))?;
        Ok(())
    }
}
