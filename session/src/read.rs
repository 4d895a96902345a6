//! Reading a session file back: its messages in file order, up to the last readable one when the
//! file was cut short (the recorder killed: no summary, maybe half a chunk), and
//! [`SessionInfo`] (`x2c session info`): channels, counts, times, gaps, metadata.
//!
//! The file is read into memory whole (one copy, from the kernel's page cache): a session of a
//! few minutes is hundreds of MB, which this machine holds; a memory map would avoid the copy
//! and is the change to make for hour-long sessions.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::channels::Topic;
use crate::writer::{META_RECORDING, META_SESSION};
use crate::SessionError;

/// The first bytes of every MCAP file.
pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// A session file in memory.
pub struct SessionFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

/// One message of a session, as the file has it.
pub struct Message {
    /// The channel's topic (a name this version does not know is kept as it is).
    pub topic: String,
    /// The recorder's time (ns, the session's clock).
    pub log_time: u64,
    /// The stage's time (ns, the session's clock).
    pub publish_time: u64,
    /// The JSON message.
    pub data: Vec<u8>,
}

/// What reading a file to its end found.
pub struct Messages {
    /// Every readable message, in file order.
    pub messages: Vec<Message>,
    /// Why reading stopped before the file's end, if it did (a truncated file).
    pub cut: Option<String>,
}

impl SessionFile {
    /// Reads `path`; refuses a file that does not start as MCAP does.
    pub fn open(path: &Path) -> Result<SessionFile, SessionError> {
        let bytes = std::fs::read(path).map_err(|e| SessionError::io(path, e))?;
        if !bytes.starts_with(MAGIC) {
            return Err(SessionError::NotMcap {
                path: path.to_path_buf(),
            });
        }
        Ok(SessionFile {
            path: path.to_path_buf(),
            bytes,
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the file ends as a finished MCAP does: a summary and the closing magic.
    pub fn has_summary(&self) -> bool {
        matches!(mcap::read::Summary::read(&self.bytes), Ok(Some(_)))
    }

    /// Every message up to the first unreadable byte. Topics in `only` (if given) only: a replay
    /// that needs the vectors does not keep the frames.
    pub fn messages(&self, only: Option<&[String]>) -> Messages {
        let mut out = Vec::new();
        let mut cut = None;
        let opts = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
        match mcap::MessageStream::new_with_options(&self.bytes, opts) {
            Err(e) => cut = Some(e.to_string()),
            Ok(stream) => {
                for m in stream {
                    match m {
                        Ok(m) => {
                            if only.is_some_and(|o| !o.iter().any(|t| *t == m.channel.topic)) {
                                continue;
                            }
                            out.push(Message {
                                topic: m.channel.topic.clone(),
                                log_time: m.log_time,
                                publish_time: m.publish_time,
                                data: m.data.into_owned(),
                            });
                        }
                        Err(e) => {
                            cut = Some(e.to_string());
                            break;
                        }
                    }
                }
            }
        }
        Messages { messages: out, cut }
    }
}

/// One channel in [`SessionInfo`].
#[derive(Debug, Clone, Serialize)]
pub struct ChannelInfo {
    pub topic: String,
    pub schema: String,
    pub messages: u64,
    /// First and last log time (ns, the session's clock).
    pub first_ns: u64,
    pub last_ns: u64,
    /// The longest time between two of its messages, ms.
    pub longest_gap_ms: f64,
    /// Ids missing inside the run of ids it holds: frames and vectors by seq per stream, ticks
    /// by tick per actuator process (what the recorder lost, or the pipeline dropped).
    pub missing_ids: u64,
    /// Messages whose log time went back (0 in a file this recorder wrote).
    pub out_of_order: u64,
}

/// What `x2c session info` prints.
#[derive(Debug, Clone, Serialize)]
pub struct SessionInfo {
    pub path: PathBuf,
    pub bytes: u64,
    /// The file is finished (summary and closing magic).
    pub summary: bool,
    /// Why reading stopped early (a truncated file), if it did.
    pub cut: Option<String>,
    pub messages: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    pub duration_s: f64,
    pub channels: Vec<ChannelInfo>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

#[derive(serde::Deserialize)]
struct Ids {
    stream_id: Option<u64>,
    seq: Option<u64>,
    tick: Option<u64>,
    pid: Option<u64>,
}

#[derive(Default)]
struct Acc {
    schema: String,
    n: u64,
    first: u64,
    last: u64,
    gap_ns: u64,
    back: u64,
    /// Per (stream or process): the lowest id, the highest, how many distinct.
    ids: BTreeMap<u64, (u64, u64, u64)>,
}

impl Acc {
    fn add(&mut self, topic: Option<Topic>, m: &Message) {
        if self.n == 0 {
            self.first = m.log_time;
        } else if m.log_time < self.last {
            self.back += 1;
        } else {
            self.gap_ns = self.gap_ns.max(m.log_time - self.last);
        }
        self.last = self.last.max(m.log_time);
        self.n += 1;
        let id = match topic {
            Some(Topic::Ticks) => serde_json::from_slice::<Ids>(&m.data)
                .ok()
                .and_then(|i| Some((i.pid?, i.tick?))),
            Some(Topic::CaptureFrames | Topic::WarpedFrames | Topic::Controls | Topic::Truth) => {
                serde_json::from_slice::<Ids>(&m.data)
                    .ok()
                    .and_then(|i| Some((i.stream_id?, i.seq?)))
            }
            _ => None,
        };
        if let Some((key, id)) = id {
            let e = self.ids.entry(key).or_insert((id, id, 0));
            e.0 = e.0.min(id);
            e.1 = e.1.max(id);
            e.2 += 1;
        }
    }
}

impl SessionInfo {
    /// Reads every readable message of `file`.
    pub fn of(file: &SessionFile) -> SessionInfo {
        let read = file.messages(None);
        let (schemas, metadata) = records(file);
        let mut acc: BTreeMap<String, Acc> = BTreeMap::new();
        for m in &read.messages {
            let a = acc.entry(m.topic.clone()).or_default();
            a.add(Topic::from_name(&m.topic), m);
        }
        let channels: Vec<ChannelInfo> = acc
            .into_iter()
            .map(|(topic, a)| ChannelInfo {
                schema: schemas
                    .get(&topic)
                    .cloned()
                    .unwrap_or_else(|| a.schema.clone()),
                messages: a.n,
                first_ns: a.first,
                last_ns: a.last,
                longest_gap_ms: a.gap_ns as f64 / 1e6,
                missing_ids: a
                    .ids
                    .values()
                    .map(|&(lo, hi, n)| (hi - lo + 1).saturating_sub(n))
                    .sum(),
                out_of_order: a.back,
                topic,
            })
            .collect();
        let start_ns = channels.iter().map(|c| c.first_ns).min().unwrap_or(0);
        let end_ns = channels.iter().map(|c| c.last_ns).max().unwrap_or(0);
        SessionInfo {
            path: file.path().to_path_buf(),
            bytes: file.bytes.len() as u64,
            summary: file.has_summary(),
            cut: read.cut,
            messages: read.messages.len() as u64,
            start_ns,
            end_ns,
            duration_s: end_ns.saturating_sub(start_ns) as f64 / 1e9,
            channels,
            metadata,
        }
    }

    /// The session's own metadata (pipeline, host, mode), if the file has it.
    pub fn session(&self) -> Option<&BTreeMap<String, String>> {
        self.metadata.get(META_SESSION)
    }

    /// What the recorder could not keep or see, if it finished the file.
    pub fn recording(&self) -> Option<&BTreeMap<String, String>> {
        self.metadata.get(META_RECORDING)
    }
}

/// Metadata records by name.
type Metadata = BTreeMap<String, BTreeMap<String, String>>;

/// One pass over the file's records, up to the first unreadable byte: each channel's schema name
/// (from the channel and schema records, in or outside chunks) and the metadata records.
fn records(file: &SessionFile) -> (BTreeMap<String, String>, Metadata) {
    let mut schemas = BTreeMap::new();
    let mut channels = Vec::new();
    let mut metadata = Metadata::new();
    let opts = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    if let Ok(r) = mcap::read::LinearReader::new_with_options(&file.bytes, opts) {
        for rec in r {
            match rec {
                Ok(mcap::records::Record::Schema { header, .. }) => {
                    schemas.insert(header.id, header.name);
                }
                Ok(mcap::records::Record::Channel(c)) => channels.push(c),
                Ok(mcap::records::Record::Metadata(m)) => {
                    metadata.insert(m.name, m.metadata);
                }
                Ok(mcap::records::Record::Chunk { header, data }) => {
                    if let Ok(cr) = mcap::read::ChunkReader::new(header, &data) {
                        for rec in cr.flatten() {
                            match rec {
                                mcap::records::Record::Schema { header, .. } => {
                                    schemas.insert(header.id, header.name);
                                }
                                mcap::records::Record::Channel(c) => channels.push(c),
                                _ => {}
                            }
                        }
                    }
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    let by_topic = channels
        .into_iter()
        .map(|c| {
            let s = schemas.get(&c.schema_id).cloned().unwrap_or_default();
            (c.topic, s)
        })
        .collect();
    (by_topic, metadata)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::writer::{SessionClock, SessionWriter};
    use x2c_shared::msg::FrameHeader;

    fn write_session(path: &Path, frames: u64) {
        let clock = SessionClock::start();
        let meta = BTreeMap::from([("pipeline".to_string(), "t".to_string())]);
        let mut w = SessionWriter::create(path, clock, &meta).expect("create");
        let mut buf = Vec::new();
        let t0 = x2c_shared::time::monotonic_ns();
        for seq in 0..frames {
            // Skip seq 2: the info counts it missing.
            if seq == 2 {
                continue;
            }
            let h = FrameHeader {
                stream_id: 1,
                seq,
                width: 64,
                height: 64,
                stride: 192,
                pixel_format: 1,
                ..Default::default()
            };
            // Noise-like pixels, so compression cannot make the chunks tiny.
            let px: Vec<u8> = (0..192 * 64u64)
                .map(|i| ((i * 2_654_435_761 + seq * 97) >> 7) as u8)
                .collect();
            crate::encode::raw_image(&mut buf, &h, &px, clock.wall_of(t0), "camera");
            w.write(Topic::CaptureFrames, t0 + seq * 1_000_000, t0, &buf)
                .expect("write");
        }
        w.finish(&BTreeMap::from([("dropped".to_string(), "0".to_string())]))
            .expect("finish");
    }

    #[test]
    fn a_finished_file_reads_whole_and_a_cut_one_up_to_its_cut() {
        let dir = std::env::temp_dir().join(format!("x2c-session-{}", std::process::id()));
        let path = dir.join("s.mcap");
        write_session(&path, 200);
        let f = SessionFile::open(&path).expect("open");
        let info = SessionInfo::of(&f);
        assert!(info.summary && info.cut.is_none(), "{:?}", info.cut);
        assert_eq!(info.messages, 199);
        let ch = &info.channels[0];
        assert_eq!(
            (ch.topic.as_str(), ch.schema.as_str()),
            ("/capture/image", "foxglove.RawImage")
        );
        assert_eq!((ch.messages, ch.missing_ids, ch.out_of_order), (199, 1, 0));
        assert_eq!(info.session().map(|m| m["pipeline"].as_str()), Some("t"));
        assert!(info.recording().is_some());

        // Cut at 60 %: no summary, what was written before the cut still reads.
        let bytes = std::fs::read(&path).expect("read");
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).expect("write");
        let f = SessionFile::open(&cut).expect("open");
        let info = SessionInfo::of(&f);
        assert!(!info.summary && info.cut.is_some());
        assert!(
            info.messages > 50 && info.messages < 199,
            "{}",
            info.messages
        );
        assert_eq!(info.session().map(|m| m["pipeline"].as_str()), Some("t"));

        // Not MCAP at all.
        let not = dir.join("not.mcap");
        std::fs::write(&not, b"{\"hello\": 1}\n").expect("write");
        let e = SessionFile::open(&not).err().expect("refused");
        assert!(
            e.is_permanent() && e.to_string().contains("not an MCAP file"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
