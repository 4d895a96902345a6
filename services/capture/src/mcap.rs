//! `source = "mcap"`: the captured frames of a recorded session (`x2c record --mcap`), played
//! into a set so that a new model, warp or envelope runs on exactly a recorded session's input.
//!
//! Each frame keeps its recorded id (stream and seq: the replayed set's vectors name the frames
//! the recording does) and its ground truth, if the session has it. The frames play at their
//! recorded times (the capture stamps, from the first one) unless `fps = 0` (as fast as the
//! set takes them, which lossless makes the replay of every frame). The file is streamed twice
//! and never held: once at open (each frame's id, size and stamp, and the ground truth), then
//! frame by frame as the set takes them, so memory is a chunk and a frame whatever the
//! session's length. Each frame's base64 pixels are decoded straight into the loaned sample
//! when its rows are packed as the sample's are (the recorder writes them so), else into a
//! buffer and copied row by row. A file cut short (the recorder killed) plays up to its cut,
//! said once.

use std::collections::HashMap;
use std::path::Path;

use x2c_session::encode::{pixels_into, pixels_of, values_of};
use x2c_session::{SessionFile, Topic};
use x2c_shared::frame_id::FrameId;
use x2c_shared::NUM_CONTROLS;

use crate::FrameSource;

/// Why a session cannot be played.
#[derive(Debug, thiserror::Error)]
pub enum McapSourceError {
    /// The file holds no captured frame.
    #[error(
        "{path}: the session has no frames on /capture/image (recorded on a host without capture?)"
    )]
    NoFrames { path: String },
    /// The config's frame size is not the recording's (every stage sizes its shared memory
    /// from the config).
    #[error("{path}: the session's frames are {width}x{height}: set capture.width = {width} and capture.height = {height} (the config says {config_width}x{config_height})")]
    Size {
        path: String,
        width: u32,
        height: u32,
        config_width: u32,
        config_height: u32,
    },
}

struct Frame {
    id: FrameId,
    capture_ns: u64,
}

/// The fields of a captured frame's message the replay needs (the pixels are read on `fill`).
#[derive(serde::Deserialize)]
struct Head {
    stream_id: u64,
    seq: u64,
    width: u32,
    height: u32,
    #[serde(default)]
    capture_ns: u64,
}

/// A frame message's [`Head`] (the pixels skipped, not copied).
fn head(m: &x2c_session::Message) -> Option<Head> {
    serde_json::from_slice(&m.data).ok()
}

/// The frames of one session file.
pub struct McapSource {
    frames: Vec<Frame>,
    size: (u32, u32),
    truth: HashMap<FrameId, [f32; NUM_CONTROLS]>,
    first_capture_ns: u64,
    /// The second pass: the captured frames, in file order.
    stream: x2c_session::Stream,
    /// The index of the frame `stream` yields next.
    next: u64,
}

impl McapSource {
    /// Reads `path`'s captured frames' ids (and ground truth); refuses frames of another size
    /// than `width` x `height` (the config's, which the other stages size their memory by).
    pub fn open(path: &Path, width: u32, height: u32) -> anyhow::Result<McapSource> {
        let file = SessionFile::open(path)?;
        let only = [Topic::CaptureFrames.name(), Topic::Truth.name()];
        let mut frames = Vec::new();
        let mut truth = HashMap::new();
        let mut size = None;
        let mut other_size = 0u64;
        for m in file.stream(Some(&only))? {
            let m = match m {
                Ok(m) => m,
                Err(cut) => {
                    tracing::warn!(file = %path.display(), cut = %cut,
                        "the session file has no summary (cut short): playing its frames up to the cut");
                    break;
                }
            };
            if m.topic == only[1] {
                if let Some((id, values)) = truth_of(&m.data) {
                    truth.insert(id, values);
                }
                continue;
            }
            let Some(h) = head(&m) else {
                continue;
            };
            let this = (h.width, h.height);
            if *size.get_or_insert(this) != this {
                other_size += 1;
                continue;
            }
            frames.push(Frame {
                id: FrameId::new(h.stream_id, h.seq),
                capture_ns: h.capture_ns,
            });
        }
        if other_size > 0 {
            tracing::warn!(
                frames = other_size,
                "session frames of another size than the first: left out"
            );
        }
        let Some(size) = size else {
            return Err(McapSourceError::NoFrames {
                path: path.display().to_string(),
            }
            .into());
        };
        if size != (width, height) {
            return Err(McapSourceError::Size {
                path: path.display().to_string(),
                width: size.0,
                height: size.1,
                config_width: width,
                config_height: height,
            }
            .into());
        }
        let first_capture_ns = frames.first().map_or(0, |f| f.capture_ns);
        tracing::info!(file = %path.display(), frames = frames.len(), width = size.0, height = size.1,
            truth = truth.len(), "playing a recorded session");
        Ok(McapSource {
            frames,
            size,
            truth,
            first_capture_ns,
            stream: file.stream(Some(&only[..1]))?,
            next: 0,
        })
    }

    /// The stream's next frame of the session's size (the one `open` counted as index
    /// `self.next`), as JSON.
    fn next_frame(&mut self) -> Option<serde_json::Value> {
        use serde::Deserialize as _;
        for m in self.stream.by_ref() {
            let m = m.ok()?;
            // One parse per frame: the header is read from the parsed message, not parsed again.
            let Ok(v) = serde_json::from_slice::<serde_json::Value>(&m.data) else {
                continue;
            };
            if Head::deserialize(&v).map_or(true, |h| (h.width, h.height) != self.size) {
                continue;
            }
            self.next += 1;
            return Some(v);
        }
        None
    }
}

/// A ground truth message's frame id and values.
fn truth_of(data: &[u8]) -> Option<(FrameId, [f32; NUM_CONTROLS])> {
    let v: serde_json::Value = serde_json::from_slice(data).ok()?;
    let u = |k: &str| v.get(k).and_then(serde_json::Value::as_u64);
    let id = FrameId::new(u("stream_id")?, u("seq")?);
    Some((id, v.get("values").and_then(values_of)?))
}

impl FrameSource for McapSource {
    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn fill(&mut self, index: u64, dst: &mut [u8], stride: usize) -> bool {
        // The capture loop asks for the frames in order; an index behind the stream cannot be
        // played again (the file is not held), one ahead skips the frames between.
        if index < self.next || index >= self.frames.len() as u64 {
            return false;
        }
        while self.next < index {
            if self.next_frame().is_none() {
                return false;
            }
        }
        let Some(v) = self.next_frame() else {
            return false;
        };
        let (w, h) = self.size;
        let row = 3 * w as usize;
        let packed =
            v.get("step").and_then(serde_json::Value::as_u64) == Some(row as u64) && stride == row;
        if let (true, Some(out)) = (packed, dst.get_mut(..row * h as usize)) {
            // Straight into the sample: the one decode.
            return pixels_into(&v, out).is_some();
        }
        let Some((_, h, step, px)) = pixels_of(&v) else {
            return false;
        };
        for y in 0..h as usize {
            let (from, to) = (y * step as usize, y * stride);
            if let (Some(s), Some(d)) = (px.get(from..from + row), dst.get_mut(to..to + row)) {
                d.copy_from_slice(s);
            }
        }
        true
    }

    fn truth(&self, index: u64) -> Option<[f32; NUM_CONTROLS]> {
        let f = self.frames.get(index as usize)?;
        self.truth.get(&f.id).copied()
    }

    fn len(&self) -> Option<u64> {
        Some(self.frames.len() as u64)
    }

    fn recorded(&self, index: u64) -> Option<(FrameId, u64)> {
        let f = self.frames.get(index as usize)?;
        Some((f.id, f.capture_ns.saturating_sub(self.first_capture_ns)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use x2c_session::{SessionClock, SessionWriter};
    use x2c_shared::msg::{FrameHeader, GroundTruthMsg};

    fn pixels(seq: u64, len: usize) -> Vec<u8> {
        (0..len as u64)
            .map(|i| ((i * 2_654_435_761 + seq * 97) >> 5) as u8)
            .collect()
    }

    /// Frames `seqs` of 16x8 (and one of another size, and ground truth for seq 1), finished or not.
    fn session(path: &Path, seqs: &[u64]) {
        let clock = SessionClock::start();
        let meta = BTreeMap::from([("pipeline".to_string(), "t".to_string())]);
        let mut w = SessionWriter::create(path, clock, &meta).expect("create");
        let mut buf = Vec::new();
        let t0 = x2c_shared::time::monotonic_ns();
        for (i, &seq) in seqs.iter().enumerate() {
            let (width, height) = if i == 2 { (8, 8) } else { (16, 8) };
            let h = FrameHeader {
                stream_id: 7,
                seq,
                width,
                height,
                stride: 3 * width,
                capture_ns: t0 + seq * 1_000_000,
                pixel_format: 1,
                ..Default::default()
            };
            let px = pixels(seq, (3 * width * height) as usize);
            x2c_session::encode::raw_image(&mut buf, &h, &px, clock.wall_of(t0), "camera");
            w.write(Topic::CaptureFrames, t0 + seq, t0, &buf)
                .expect("write");
        }
        let truth = GroundTruthMsg {
            stream_id: 7,
            seq: 1,
            values: [0.25; NUM_CONTROLS],
        };
        let t = x2c_session::encode::truth(&truth).to_string();
        w.write(Topic::Truth, t0, t0, t.as_bytes()).expect("truth");
        w.finish(&BTreeMap::new()).expect("finish");
    }

    #[test]
    fn frames_play_in_order_from_the_stream_with_their_ids_truth_and_pixels() {
        let dir = std::env::temp_dir().join(format!("x2c-capture-mcap-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("s.mcap");
        // seq 2 is the odd size (left out); seq 4 is missing from the recording.
        session(&path, &[0, 1, 2, 3, 5, 6]);
        let e = McapSource::open(&path, 8, 8)
            .err()
            .expect("a size other than the recording's");
        assert!(e.to_string().contains("capture.width = 16"), "{e}");
        let mut s = McapSource::open(&path, 16, 8).expect("open");
        assert_eq!(s.len(), Some(5));
        let seqs: Vec<u64> = (0..5)
            .map(|i| s.recorded(i).expect("recorded").0.seq)
            .collect();
        assert_eq!(seqs, [0, 1, 3, 5, 6]);
        assert_eq!(s.recorded(2).map(|r| r.1), Some(3_000_000));
        assert_eq!(s.truth(1), Some([0.25; NUM_CONTROLS]));
        assert_eq!(s.truth(0), None);
        let len = 3 * 16 * 8;
        let mut dst = vec![0u8; len];
        assert!(s.fill(0, &mut dst, 48));
        assert_eq!(dst, pixels(0, len));
        // One ahead skips a frame; then in order again; one behind cannot be played again.
        assert!(s.fill(2, &mut dst, 48));
        assert_eq!(dst, pixels(3, len));
        assert!(!s.fill(1, &mut dst, 48));
        // A wider sample's rows (stride 60): row by row.
        let mut wide = vec![0u8; 60 * 8];
        assert!(s.fill(3, &mut wide, 60));
        let want = pixels(5, len);
        for y in 0..8 {
            assert_eq!(&wide[y * 60..y * 60 + 48], &want[y * 48..y * 48 + 48]);
        }
        assert!(s.fill(4, &mut dst, 48));
        assert_eq!(dst, pixels(6, len));
        assert!(!s.fill(5, &mut dst, 48));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
