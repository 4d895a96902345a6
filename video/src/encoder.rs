//! Raw RGB8 frames into an MP4 through an `ffmpeg` child (stdin: rawvideo).
//!
//! The codec is pinned so that every x2c video decodes alike: H.264 (libx264), yuv420p,
//! `-preset veryfast -crf 18` (near-transparent for the flat-shaded twin: a decoded twin panel
//! keeps SSIM >= 0.98 against a fresh render), constant frame rate. Width and height must be
//! even (yuv420p halves the chroma planes).

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::{Arc, Mutex};

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("the `ffmpeg` command was not found on PATH ({0}); install it (Debian: apt-get install ffmpeg; scripts/setup.sh does)")]
    NoFfmpeg(String),
    #[error("video {width}x{height}: width and height must be even and at least 16")]
    Size { width: u32, height: u32 },
    #[error("video frame of {got} bytes; {width}x{height} RGB needs {want}")]
    FrameSize {
        got: usize,
        want: usize,
        width: u32,
        height: u32,
    },
    #[error("writing {path}: ffmpeg failed: {message}")]
    Ffmpeg { path: PathBuf, message: String },
}

/// One MP4 being written.
pub struct Encoder {
    child: Child,
    stdin: Option<ChildStdin>,
    path: PathBuf,
    width: u32,
    height: u32,
    frames: u64,
    stderr: Arc<Mutex<Vec<String>>>,
}

impl Encoder {
    /// Starts `ffmpeg` writing `path` (overwritten) at `fps` frames per second.
    pub fn create(path: &Path, width: u32, height: u32, fps: f64) -> Result<Encoder, VideoError> {
        if (width | height) & 1 != 0 || width < 16 || height < 16 {
            return Err(VideoError::Size { width, height });
        }
        let mut child = Command::new("ffmpeg")
            .args(["-hide_banner", "-loglevel", "error", "-nostdin", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}")])
            .args(["-r", &format!("{fps}")])
            .args(["-i", "pipe:0"])
            .args(["-c:v", "libx264", "-preset", "veryfast", "-crf", "18"])
            .args(["-pix_fmt", "yuv420p", "-movflags", "+faststart"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| VideoError::NoFfmpeg(e.to_string()))?;
        let stderr = Arc::new(Mutex::new(Vec::new()));
        if let Some(err) = child.stderr.take() {
            let sink = stderr.clone();
            // Drained all along so a chatty ffmpeg never blocks on a full pipe.
            let _ = std::thread::Builder::new()
                .name("ffmpeg-stderr".into())
                .spawn(move || {
                    for line in BufReader::new(err).lines().map_while(Result::ok) {
                        if let Ok(mut s) = sink.lock() {
                            s.push(line);
                            let n = s.len();
                            if n > 20 {
                                s.drain(..n - 20);
                            }
                        }
                    }
                });
        }
        let stdin = child.stdin.take();
        Ok(Encoder {
            child,
            stdin,
            path: path.to_path_buf(),
            width,
            height,
            frames: 0,
            stderr,
        })
    }

    fn failure(&self, fallback: String) -> VideoError {
        let lines = self.stderr.lock().map(|s| s.join("; ")).unwrap_or_default();
        VideoError::Ffmpeg {
            path: self.path.clone(),
            message: if lines.is_empty() { fallback } else { lines },
        }
    }

    /// Appends one frame (packed RGB8, `width` x `height`).
    pub fn write(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let want = 3 * self.width as usize * self.height as usize;
        if rgb.len() != want {
            return Err(VideoError::FrameSize {
                got: rgb.len(),
                want,
                width: self.width,
                height: self.height,
            });
        }
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(self.failure("already finished".into()));
        };
        if let Err(e) = stdin.write_all(rgb) {
            return Err(self.failure(e.to_string()));
        }
        self.frames += 1;
        Ok(())
    }

    /// Ends the file and waits for ffmpeg. Returns the number of frames written.
    pub fn finish(mut self) -> Result<u64, VideoError> {
        drop(self.stdin.take());
        match self.child.wait() {
            Ok(s) if s.success() => Ok(self.frames),
            Ok(s) => Err(self.failure(format!("ffmpeg {s}"))),
            Err(e) => Err(self.failure(e.to_string())),
        }
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        // Not finished (an error path): close the input so ffmpeg ends, and reap it.
        if self.stdin.take().is_some() {
            let _ = self.child.wait();
        }
    }
}

/// Whether the `ffmpeg` command runs here.
pub fn ffmpeg_available() -> bool {
    Command::new("ffmpeg").arg("-version").output().is_ok()
}

/// (width, frames) of the first video stream of `path`, as ffprobe counts them (decoding).
pub fn probe(path: &Path) -> Result<(u32, u64), VideoError> {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args([
            "-show_entries",
            "stream=width,nb_read_frames",
            "-of",
            "csv=p=0",
        ])
        .arg(path)
        .output()
        .map_err(|e| VideoError::NoFfmpeg(e.to_string()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let mut it = text.trim().split(',');
    match (
        it.next().and_then(|w| w.parse().ok()),
        it.next().and_then(|n| n.parse().ok()),
    ) {
        (Some(w), Some(n)) if out.status.success() => Ok((w, n)),
        _ => Err(VideoError::Ffmpeg {
            path: path.to_path_buf(),
            message: format!(
                "ffprobe: {} {}",
                text.trim(),
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        }),
    }
}

/// Every frame of `path` decoded to packed RGB8 of `width` x `height` (what a viewer of the
/// file sees, after the codec).
pub fn decode_rgb(path: &Path, width: u32, height: u32) -> Result<Vec<Vec<u8>>, VideoError> {
    let out = Command::new("ffmpeg")
        .args(["-v", "error", "-nostdin", "-i"])
        .arg(path)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
        .output()
        .map_err(|e| VideoError::NoFfmpeg(e.to_string()))?;
    if !out.status.success() {
        return Err(VideoError::Ffmpeg {
            path: path.to_path_buf(),
            message: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    let n = 3 * width as usize * height as usize;
    Ok(out.stdout.chunks_exact(n).map(<[u8]>::to_vec).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_playable_file_with_every_frame() {
        assert!(
            ffmpeg_available(),
            "the ffmpeg command is missing: scripts/setup.sh installs it (make test runs it)"
        );
        let dir = std::env::temp_dir().join(format!("x2c-video-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.mp4");
        let mut enc = Encoder::create(&path, 64, 32, 25.0).unwrap();
        for k in 0..10u8 {
            enc.write(&vec![k * 20; 64 * 32 * 3]).unwrap();
        }
        assert!(matches!(
            enc.write(&[0; 5]),
            Err(VideoError::FrameSize { .. })
        ));
        assert_eq!(enc.finish().unwrap(), 10);
        assert_eq!(probe(&path).unwrap(), (64, 10));
        let frames = decode_rgb(&path, 64, 32).unwrap();
        assert_eq!(frames.len(), 10);
        // Flat grey frames survive the codec within a few levels.
        assert!(
            frames[5].iter().all(|&v| (v as i32 - 100).abs() <= 3),
            "{:?}",
            &frames[5][..6]
        );
        assert!(matches!(
            Encoder::create(&path, 63, 32, 25.0),
            Err(VideoError::Size { .. })
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
