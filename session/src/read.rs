//! Reading a session file back: its messages in file order, up to the last readable one when the
//! file was cut short (the recorder killed: no summary, maybe half a chunk), and
//! [`SessionInfo`] (`x2c session info`): channels, counts, times, gaps, metadata.
//!
//! Files are streamed, never read whole: a session is ~70 MB a minute of frames (more for
//! noisy images), and an hour of one must replay on a machine with less memory than that.
//! Memory is one chunk (about 1 MiB, `writer::CHUNK_BYTES`) and the messages the caller keeps.
//! Each message's data is copied once out of the decompressed chunk (`mcap::io::MessageReader`
//! owns what it yields, so a message outlives the buffer).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::channels::Topic;
use crate::writer::{META_RECORDING, META_SESSION};
use crate::SessionError;

/// The first bytes of every MCAP file.
pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The longest record the readers take: far above any this writer makes (a chunk is ~1 MiB; one
/// frame of 1920x1080 is ~8.3 MB of base64), and it keeps a cut file's garbage length from
/// reaching the `mcap` reader's arithmetic (it overflows there on a length near `usize::MAX`).
const RECORD_BYTES_MAX: usize = 256 << 20;

fn reader_options() -> mcap::sans_io::LinearReaderOptions {
    mcap::sans_io::LinearReaderOptions::default().with_record_length_limit(RECORD_BYTES_MAX)
}

/// A session file, checked to be MCAP; read by streaming it ([`SessionFile::stream`]).
pub struct SessionFile {
    path: PathBuf,
    bytes: u64,
}

/// One message of a session, as the file has it.
pub struct Message {
    /// The channel's topic (a name this version does not know is kept as it is).
    pub topic: String,
    /// The channel's schema name (empty if it has none).
    pub schema: String,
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

/// The messages of a file in file order, read as they are asked for; after the first unreadable
/// byte it yields that reason once (`Err`) and ends.
pub struct Stream {
    reader: Option<mcap::io::MessageReader<BufReader<File>>>,
    only: Option<Vec<String>>,
}

impl Iterator for Stream {
    type Item = Result<Message, String>;

    fn next(&mut self) -> Option<Self::Item> {
        let reader = self.reader.as_mut()?;
        for m in reader.by_ref() {
            match m {
                Ok(m) => {
                    let topic = &m.channel.topic;
                    if self
                        .only
                        .as_ref()
                        .is_some_and(|o| !o.iter().any(|t| t == topic))
                    {
                        continue;
                    }
                    return Some(Ok(Message {
                        topic: topic.clone(),
                        schema: m
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| s.name.clone())
                            .unwrap_or_default(),
                        log_time: m.log_time,
                        publish_time: m.publish_time,
                        data: m.data.into_owned(),
                    }));
                }
                Err(e) => {
                    self.reader = None;
                    return Some(Err(e.to_string()));
                }
            }
        }
        self.reader = None;
        None
    }
}

impl SessionFile {
    /// Opens `path`; refuses a file that does not start as MCAP does.
    pub fn open(path: &Path) -> Result<SessionFile, SessionError> {
        let mut f = File::open(path).map_err(|e| SessionError::io(path, e))?;
        let mut head = [0u8; 8];
        let starts = match f.read_exact(&mut head) {
            Ok(()) => head == MAGIC,
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => false,
            Err(e) => return Err(SessionError::io(path, e)),
        };
        if !starts {
            return Err(SessionError::NotMcap {
                path: path.to_path_buf(),
            });
        }
        let bytes = f.metadata().map_err(|e| SessionError::io(path, e))?.len();
        Ok(SessionFile {
            path: path.to_path_buf(),
            bytes,
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the file ends as a finished MCAP does: a footer that points at a summary, and
    /// the closing magic (what the writer's `finish` writes last).
    pub fn has_summary(&self) -> bool {
        // The footer record (opcode 0x02, length 20: summary start, summary offset start, crc)
        // and the magic: the file's last 37 bytes.
        const TAIL: usize = 1 + 8 + 20 + 8;
        let read = || -> std::io::Result<[u8; TAIL]> {
            let mut f = File::open(&self.path)?;
            f.seek(SeekFrom::End(-(TAIL as i64)))?;
            let mut t = [0u8; TAIL];
            f.read_exact(&mut t)?;
            Ok(t)
        };
        let Ok(t) = read() else {
            return false;
        };
        let u64_at = |i: usize| u64::from_le_bytes(t[i..i + 8].try_into().unwrap_or([0; 8]));
        t[0] == 0x02 && u64_at(1) == 20 && u64_at(9) != 0 && &t[TAIL - 8..] == MAGIC
    }

    /// Streams the messages of the topics in `only` (every topic if `None`).
    pub fn stream(&self, only: Option<&[String]>) -> Result<Stream, SessionError> {
        let f = File::open(&self.path).map_err(|e| SessionError::io(&self.path, e))?;
        Ok(Stream {
            reader: Some(mcap::io::MessageReader::new_with_options(
                BufReader::with_capacity(1 << 16, f),
                reader_options(),
            )),
            only: only.map(<[String]>::to_vec),
        })
    }

    /// Every message of the topics in `only` (if given) up to the first unreadable byte, kept in
    /// memory: for the small channels (a replay of the vectors does not keep the frames).
    pub fn messages(&self, only: Option<&[String]>) -> Result<Messages, SessionError> {
        let mut messages = Vec::new();
        let mut cut = None;
        for m in self.stream(only)? {
            match m {
                Ok(m) => messages.push(m),
                Err(e) => cut = Some(e),
            }
        }
        Ok(Messages { messages, cut })
    }

    /// The metadata records by name, up to the first unreadable byte: one pass that skips
    /// every chunk undecompressed (the metadata records are outside them).
    pub fn metadata(&self) -> Result<Metadata, SessionError> {
        let f = File::open(&self.path).map_err(|e| SessionError::io(&self.path, e))?;
        let mut source = BufReader::with_capacity(1 << 16, f);
        let mut reader =
            mcap::sans_io::LinearReader::new_with_options(reader_options().with_emit_chunks(true));
        let mut out = Metadata::new();
        while let Some(event) = reader.next_event() {
            match event {
                Ok(mcap::sans_io::LinearReadEvent::ReadRequest(n)) => {
                    let read = loop {
                        match source.read(reader.insert(n)) {
                            Ok(r) => break r,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            Err(e) => return Err(SessionError::io(&self.path, e)),
                        }
                    };
                    reader.notify_read(read);
                }
                Ok(mcap::sans_io::LinearReadEvent::Record { data, opcode }) => {
                    if let Ok(mcap::records::Record::Metadata(m)) = mcap::parse_record(opcode, data)
                    {
                        out.insert(m.name, m.metadata);
                    }
                }
                // A cut file: what came before the cut is what there is.
                Err(_) => break,
            }
        }
        Ok(out)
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
    /// Streams every readable message of `file` (none is kept).
    pub fn of(file: &SessionFile) -> Result<SessionInfo, SessionError> {
        let mut acc: BTreeMap<String, Acc> = BTreeMap::new();
        let (mut messages, mut cut) = (0u64, None);
        for m in file.stream(None)? {
            match m {
                Ok(m) => {
                    messages += 1;
                    let a = acc.entry(m.topic.clone()).or_default();
                    if a.n == 0 {
                        a.schema = m.schema.clone();
                    }
                    a.add(Topic::from_name(&m.topic), &m);
                }
                Err(e) => cut = Some(e),
            }
        }
        let metadata = file.metadata()?;
        let channels: Vec<ChannelInfo> = acc
            .into_iter()
            .map(|(topic, a)| ChannelInfo {
                schema: a.schema.clone(),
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
        Ok(SessionInfo {
            path: file.path().to_path_buf(),
            bytes: file.bytes,
            summary: file.has_summary(),
            cut,
            messages,
            start_ns,
            end_ns,
            duration_s: end_ns.saturating_sub(start_ns) as f64 / 1e9,
            channels,
            metadata,
        })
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
pub type Metadata = BTreeMap<String, BTreeMap<String, String>>;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::writer::{SessionClock, SessionWriter};
    use x2c_shared::msg::FrameHeader;

    fn write_session(path: &Path, frames: u64) {
        write_session_until(path, frames, true)
    }

    /// `finished = false`: the writer is dropped unfinished and never flushed again, as a
    /// recorder killed mid-chunk leaves its file (the open chunk's header still has the
    /// writer's placeholder length).
    fn write_session_until(path: &Path, frames: u64, finished: bool) {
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
        if !finished {
            std::mem::forget(w);
            return;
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
        let info = SessionInfo::of(&f).expect("info");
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
        let info = SessionInfo::of(&f).expect("info");
        assert!(!info.summary && info.cut.is_some());
        assert!(
            info.messages > 50 && info.messages < 199,
            "{}",
            info.messages
        );
        assert_eq!(info.session().map(|m| m["pipeline"].as_str()), Some("t"));

        // Cut anywhere (inside a record's header, a chunk, the summary): it reads up to the cut
        // and never panics, and a longer file never reads fewer messages.
        let mut last = 0;
        for i in 1..48 {
            let at = 8 + (bytes.len() - 8) * i / 48 + i % 7;
            std::fs::write(&cut, &bytes[..at]).expect("write");
            let info = SessionInfo::of(&SessionFile::open(&cut).expect("open")).expect("info");
            assert!(!info.summary && info.cut.is_some(), "cut at {at}");
            assert!(
                info.messages >= last,
                "cut at {at}: {} < {last}",
                info.messages
            );
            last = info.messages;
        }

        // Killed mid-chunk: the open chunk's length is the writer's placeholder.
        let killed = dir.join("killed.mcap");
        write_session_until(&killed, 90, false);
        let info = SessionInfo::of(&SessionFile::open(&killed).expect("open")).expect("info");
        assert!(!info.summary && info.cut.is_some());
        assert!(
            info.messages > 10 && info.messages < 89,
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
