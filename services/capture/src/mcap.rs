//! `source = "mcap"`: the captured frames of a recorded session (`x2c record --mcap`), played
//! into a set so that a new model, warp or envelope runs on exactly a recorded session's input.
//!
//! Each frame keeps its recorded id (stream and seq: the replayed set's vectors name the frames
//! the recording does) and its ground truth, if the session has it. The frames play at their
//! recorded times (the capture stamps, from the first one) unless `fps = 0` (as fast as the
//! set takes them, which lossless makes the replay of every frame). The file's messages stay
//! in memory as JSON and each frame's base64 pixels are decoded straight into the loaned
//! sample (one decode, no intermediate image). A file cut short (the recorder killed) plays
//! up to its cut, said once.

use std::collections::HashMap;
use std::path::Path;

use x2c_session::encode::{pixels_of, values_of};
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
    /// The message (JSON), decoded on `fill`.
    json: Vec<u8>,
}

/// The frames of one session file.
pub struct McapSource {
    frames: Vec<Frame>,
    size: (u32, u32),
    truth: HashMap<FrameId, [f32; NUM_CONTROLS]>,
    first_capture_ns: u64,
}

impl McapSource {
    /// Reads `path`'s captured frames (and ground truth); refuses frames of another size than
    /// `width` x `height` (the config's, which the other stages size their memory by).
    pub fn open(path: &Path, width: u32, height: u32) -> anyhow::Result<McapSource> {
        let file = SessionFile::open(path)?;
        let only = [Topic::CaptureFrames.name(), Topic::Truth.name()];
        let read = file.messages(Some(&only));
        if let Some(cut) = &read.cut {
            tracing::warn!(file = %path.display(), cut = %cut,
                "the session file has no summary (cut short): playing its frames up to the cut");
        }
        let mut frames = Vec::new();
        let mut truth = HashMap::new();
        let mut size = None;
        let mut other_size = 0u64;
        for m in read.messages {
            let Ok(v) = serde_json::from_slice::<serde_json::Value>(&m.data) else {
                continue;
            };
            let u = |k: &str| v.get(k).and_then(serde_json::Value::as_u64);
            let (Some(stream), Some(seq)) = (u("stream_id"), u("seq")) else {
                continue;
            };
            let id = FrameId::new(stream, seq);
            if m.topic == only[1] {
                if let Some(values) = v.get("values").and_then(values_of) {
                    truth.insert(id, values);
                }
                continue;
            }
            let (Some(w), Some(h)) = (u("width"), u("height")) else {
                continue;
            };
            let this = (w as u32, h as u32);
            if *size.get_or_insert(this) != this {
                other_size += 1;
                continue;
            }
            let capture_ns = u("capture_ns").unwrap_or(0);
            frames.push(Frame {
                id,
                capture_ns,
                json: m.data,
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
        })
    }
}

impl FrameSource for McapSource {
    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn fill(&mut self, index: u64, dst: &mut [u8], stride: usize) -> bool {
        let Some(f) = self.frames.get(index as usize) else {
            return false;
        };
        let Some((w, h, step, px)) = serde_json::from_slice::<serde_json::Value>(&f.json)
            .ok()
            .as_ref()
            .and_then(pixels_of)
        else {
            return false;
        };
        let row = 3 * w as usize;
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
