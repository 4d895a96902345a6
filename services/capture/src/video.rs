//! Video-file source: the `ffmpeg` command decodes the file and writes raw RGB24 frames of the
//! configured size to a pipe; a reader thread keeps up to two decoded frames ready so decoding
//! overlaps the pipeline's work on the previous frame.
//!
//! Pacing: with `fps > 0` ffmpeg resamples the clip to that rate (`-vf fps=F`) and the capture
//! loop sends one frame every `1/F` s, so the clip plays in real time; with `fps = 0` every
//! decoded frame goes out as fast as the pipeline takes it. The frame is scaled to cover
//! `width` x `height` and centre-cropped (the aspect ratio of faces is kept).
//!
//! A finite clip (no `loop`) is decoded once at open to count its frames, so that the capture
//! loop can flag the real last frame with `FLAG_LAST` (its trait has no other way to learn the
//! end in advance). A looping clip restarts inside ffmpeg (`-stream_loop -1`).

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, Stdio};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError};
use std::time::Duration;

use crate::FrameSource;

/// How long `open` waits for ffmpeg's first frame before it calls the file undecodable.
const FIRST_FRAME_TIMEOUT: Duration = Duration::from_secs(20);

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("capture.video {path}: file not found")]
    Missing { path: PathBuf },
    #[error("capture.video: the `ffmpeg` command was not found on PATH ({detail}); install it (Debian: apt-get install ffmpeg; scripts/setup.sh does)")]
    NoFfmpeg { detail: String },
    #[error("capture.video {path}: ffmpeg failed: {message}")]
    Ffmpeg { path: PathBuf, message: String },
    #[error("capture.video {path}: the file holds no video frames")]
    Empty { path: PathBuf },
}

/// Plays one video file through an `ffmpeg` child process.
pub struct VideoSource {
    path: PathBuf,
    width: u32,
    height: u32,
    child: Child,
    frames: Receiver<Vec<u8>>,
    /// The frame read at open (to report decode errors before the stage is ready).
    first: Option<Vec<u8>>,
    /// The most recent frame handed out; repeated if the clip ends earlier than counted, so no
    /// frame ever goes out with stale sample memory.
    last: Vec<u8>,
    count: Option<u64>,
}

/// Checks that the `ffmpeg` command runs.
pub fn ffmpeg_available() -> Result<(), VideoError> {
    match Command::new("ffmpeg")
        .args(["-hide_banner", "-version"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
    {
        Ok(s) if s.success() => Ok(()),
        Ok(s) => Err(VideoError::NoFfmpeg {
            detail: format!("`ffmpeg -version` exited with {s}"),
        }),
        Err(e) => Err(VideoError::NoFfmpeg {
            detail: e.to_string(),
        }),
    }
}

fn filter(width: u32, height: u32, fps: f64) -> String {
    let mut f = String::new();
    if fps > 0.0 {
        f.push_str(&format!("fps={fps},"));
    }
    f.push_str(&format!(
        "scale={width}:{height}:force_original_aspect_ratio=increase:flags=bilinear,crop={width}:{height}"
    ));
    f
}

/// Number of frames ffmpeg yields for `path` at `fps` (0 = the file's own frames).
pub fn count_frames(path: &Path, fps: f64) -> Result<u64, VideoError> {
    let mut cmd = Command::new("ffmpeg");
    cmd.args(["-nostdin", "-v", "error", "-i"])
        .arg(path)
        .args(["-map", "0:v:0"]);
    if fps > 0.0 {
        cmd.args(["-vf", &format!("fps={fps}")]);
    }
    cmd.args(["-f", "null", "-progress", "pipe:1", "-"]);
    let out = cmd.output().map_err(|e| VideoError::NoFfmpeg {
        detail: e.to_string(),
    })?;
    if !out.status.success() {
        return Err(VideoError::Ffmpeg {
            path: path.to_path_buf(),
            message: one_line(&out.stderr),
        });
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let n = text
        .lines()
        .filter_map(|l| l.strip_prefix("frame="))
        .filter_map(|v| v.trim().parse::<u64>().ok())
        .next_back()
        .unwrap_or(0);
    Ok(n)
}

fn one_line(b: &[u8]) -> String {
    let s = String::from_utf8_lossy(b);
    let lines: Vec<&str> = s.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    if lines.is_empty() {
        "no message".into()
    } else {
        lines.join("; ")
    }
}

impl VideoSource {
    pub fn open(
        path: &Path,
        width: u32,
        height: u32,
        fps: f64,
        looping: bool,
    ) -> Result<VideoSource, VideoError> {
        if !path.is_file() {
            return Err(VideoError::Missing {
                path: path.to_path_buf(),
            });
        }
        ffmpeg_available()?;
        let count = clip_length(path, fps, looping)?;
        let frame_len = width as usize * height as usize * 3;
        let mut decoder = Decoder::spawn(path, width, height, fps, looping)?;
        let first = decoder.first_frame(path)?;
        decoder.drain_stderr();
        Ok(VideoSource {
            path: path.to_path_buf(),
            width,
            height,
            child: decoder.child,
            frames: decoder.frames,
            first: Some(first),
            last: vec![0u8; frame_len],
            count,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The frame count of a finite clip (None for a looping one), so that the capture loop can
/// flag its real last frame; a clip with no frames is refused here.
fn clip_length(path: &Path, fps: f64, looping: bool) -> Result<Option<u64>, VideoError> {
    if looping {
        return Ok(None);
    }
    let n = count_frames(path, fps)?;
    if n == 0 {
        return Err(VideoError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(Some(n))
}

/// The ffmpeg command line that decodes `path` to raw RGB24 frames of `width` x `height` on
/// its stdout (restarting the clip forever when `looping`).
fn decoder_command(path: &Path, width: u32, height: u32, fps: f64, looping: bool) -> Command {
    let mut cmd = Command::new("ffmpeg");
    cmd.args(["-nostdin", "-v", "error"]);
    if looping {
        cmd.args(["-stream_loop", "-1"]);
    }
    cmd.arg("-i")
        .arg(path)
        .args(["-map", "0:v:0", "-vf", &filter(width, height, fps)])
        .args(["-pix_fmt", "rgb24", "-f", "rawvideo", "pipe:1"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

/// A running ffmpeg child while [`VideoSource::open`] checks that it decodes: the frames its
/// reader thread delivers, its stderr (for the error message), the child itself. (Fields in
/// the order they are dropped on an error: the reader stops, then the pipe closes.)
struct Decoder {
    frames: Receiver<Vec<u8>>,
    stderr: Option<ChildStderr>,
    child: Child,
}

impl Decoder {
    /// Starts ffmpeg and the reader thread that keeps up to two decoded frames ready.
    fn spawn(
        path: &Path,
        width: u32,
        height: u32,
        fps: f64,
        looping: bool,
    ) -> Result<Decoder, VideoError> {
        let mut child = decoder_command(path, width, height, fps, looping)
            .spawn()
            .map_err(|e| VideoError::NoFfmpeg {
                detail: e.to_string(),
            })?;
        let mut stdout = child.stdout.take().ok_or_else(|| VideoError::Ffmpeg {
            path: path.to_path_buf(),
            message: "no stdout pipe".into(),
        })?;
        let stderr = child.stderr.take();
        let frame_len = width as usize * height as usize * 3;
        let (tx, rx) = sync_channel::<Vec<u8>>(2);
        std::thread::Builder::new()
            .name("x2c-video-reader".into())
            .spawn(move || loop {
                let mut buf = vec![0u8; frame_len];
                if stdout.read_exact(&mut buf).is_err() || tx.send(buf).is_err() {
                    return;
                }
            })
            .map_err(|e| VideoError::Ffmpeg {
                path: path.to_path_buf(),
                message: format!("reader thread: {e}"),
            })?;
        Ok(Decoder {
            frames: rx,
            stderr,
            child,
        })
    }

    /// The first decoded frame: it proves the file decodes before the stage reports ready.
    /// No frame in time, or ffmpeg's exit, is an error that carries ffmpeg's own message.
    fn first_frame(&mut self, path: &Path) -> Result<Vec<u8>, VideoError> {
        match self.frames.recv_timeout(FIRST_FRAME_TIMEOUT) {
            Ok(f) => Ok(f),
            Err(RecvTimeoutError::Timeout) => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                Err(VideoError::Ffmpeg {
                    path: path.to_path_buf(),
                    message: format!("no frame within {FIRST_FRAME_TIMEOUT:?}"),
                })
            }
            Err(RecvTimeoutError::Disconnected) => {
                let _ = self.child.wait();
                let mut msg = Vec::new();
                if let Some(e) = self.stderr.as_mut() {
                    let _ = e.read_to_end(&mut msg);
                }
                Err(if msg.is_empty() {
                    VideoError::Empty {
                        path: path.to_path_buf(),
                    }
                } else {
                    VideoError::Ffmpeg {
                        path: path.to_path_buf(),
                        message: one_line(&msg),
                    }
                })
            }
        }
    }

    /// Keeps draining stderr so a chatty ffmpeg never blocks on a full pipe (what it says is
    /// logged as one warning, in the caller's span).
    fn drain_stderr(&mut self) {
        if let Some(mut e) = self.stderr.take() {
            let span = tracing::Span::current();
            std::thread::spawn(move || {
                let mut sink = Vec::new();
                let _ = e.read_to_end(&mut sink);
                if !sink.is_empty() {
                    span.in_scope(
                        || tracing::warn!(output = %one_line(&sink), "ffmpeg wrote to stderr"),
                    );
                }
            });
        }
    }
}

impl FrameSource for VideoSource {
    fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    fn fill(&mut self, _index: u64, dst: &mut [u8], stride: usize) -> bool {
        let next = match self.first.take() {
            Some(f) => Some(f),
            None => self.frames.recv().ok(),
        };
        let produced = next.is_some();
        if let Some(f) = next {
            self.last = f;
        }
        let row = self.width as usize * 3;
        // The one copy of this source: decoded frame -> shared-memory sample.
        for (y, src) in self.last.chunks_exact(row).enumerate() {
            dst[y * stride..y * stride + row].copy_from_slice(src);
        }
        produced
    }

    fn len(&self) -> Option<u64> {
        self.count
    }
}

impl Drop for VideoSource {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2 s, 10 fps test clip from ffmpeg's own generator (testsrc); None without ffmpeg.
    fn clip(name: &str) -> Option<PathBuf> {
        ffmpeg_available().ok()?;
        let dir = std::env::temp_dir().join(format!("x2c-video-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).ok()?;
        let p = dir.join("clip.mp4");
        let ok = Command::new("ffmpeg")
            .args(["-nostdin", "-v", "error", "-y", "-f", "lavfi", "-i"])
            .arg("testsrc=size=160x120:rate=10:duration=2")
            .args(["-pix_fmt", "yuv420p"])
            .arg(&p)
            .status()
            .ok()?
            .success();
        ok.then_some(p)
    }

    #[test]
    fn plays_every_frame_then_ends() {
        let Some(p) = clip("every") else {
            eprintln!("SKIP: ffmpeg not installed (scripts/setup.sh installs it)");
            return;
        };
        let mut v = VideoSource::open(&p, 64, 48, 0.0, false).unwrap();
        assert_eq!(v.len(), Some(20));
        let stride = 64 * 3 + 4;
        let mut a = vec![0u8; stride * 48];
        let mut b = a.clone();
        assert!(v.fill(0, &mut a, stride));
        assert!(v.fill(1, &mut b, stride));
        assert_ne!(a, b, "testsrc frames differ");
        assert!(a[64 * 3..stride].iter().all(|&x| x == 0), "stride padding");
        for i in 2..20 {
            assert!(v.fill(i, &mut a, stride), "frame {i}");
        }
        assert!(!v.fill(20, &mut b, stride));
        assert_eq!(a, b, "past the end the last frame is repeated, not junk");
    }

    #[test]
    fn resamples_to_fps_and_loops() {
        let Some(p) = clip("fps") else {
            eprintln!("SKIP: ffmpeg not installed");
            return;
        };
        let v = VideoSource::open(&p, 32, 32, 5.0, false).unwrap();
        assert_eq!(v.len(), Some(10), "2 s at 5 fps");
        let mut v = VideoSource::open(&p, 32, 32, 0.0, true).unwrap();
        assert_eq!(v.len(), None);
        let mut buf = vec![0u8; 32 * 32 * 3];
        for i in 0..45 {
            assert!(v.fill(i, &mut buf, 96), "looping frame {i}");
        }
    }

    #[test]
    fn errors_name_the_file() {
        let e = VideoSource::open(Path::new("/nope/clip.mp4"), 32, 32, 0.0, false)
            .err()
            .unwrap();
        assert!(e.to_string().contains("/nope/clip.mp4"), "{e}");
        if ffmpeg_available().is_err() {
            return;
        }
        let p = std::env::temp_dir().join(format!("x2c-video-bad-{}.mp4", std::process::id()));
        std::fs::write(&p, b"this is not a video").unwrap();
        let e = VideoSource::open(&p, 32, 32, 0.0, false)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("ffmpeg failed") && e.contains(".mp4"), "{e}");
        std::fs::remove_file(&p).unwrap();
    }
}
