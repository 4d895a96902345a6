//! The capture stage: a frame source, paced to a target rate, written straight into loaned
//! shared-memory samples on `x2c/<pipeline>/frames`.
//!
//! Sources implement [`FrameSource`]. The synthetic source renders into the sample itself (no
//! copy). The folder source decodes each file once at start into a cache and copies one cached
//! frame into the sample per frame (decoding per frame would cost far more than the copy).

pub mod camera;
pub mod folder;
#[cfg(feature = "session")]
pub mod mcap;
pub mod performer;
pub mod synthetic;
pub mod twin;
pub mod video;

use std::time::Duration;

use anyhow::{Context, Result};
use x2c_shared::config::{CaptureSection, SourceKind};
use x2c_shared::msg::{
    FrameHeader, GroundTruthMsg, PixelFormat, Stage, StageState, StageTimes, FLAG_LAST,
};
use x2c_shared::runtime::{wait_for_consumer, StageRuntime};
use x2c_shared::time::{monotonic_ns, sleep_until_ns};
use x2c_shared::NUM_CONTROLS;

/// A producer of RGB8 frames.
// `len` is a frame count that may be unknown (`None` = endless), not a container size: an
// `is_empty` would have nothing to say about an endless camera.
#[allow(clippy::len_without_is_empty)]
pub trait FrameSource {
    /// Frame size in pixels.
    fn size(&self) -> (u32, u32);
    /// Writes frame `index` into `dst` (`height` rows of `stride` bytes). Returns false when the
    /// source has no frame `index` (a finite source ended).
    fn fill(&mut self, index: u64, dst: &mut [u8], stride: usize) -> bool;
    /// The controls frame `index` shows, if the source knows them.
    fn truth(&self, _index: u64) -> Option<[f32; NUM_CONTROLS]> {
        None
    }
    /// Number of frames a finite source has (None = endless).
    fn len(&self) -> Option<u64>;
    /// A recorded frame's id and its time from the recording's first frame (ns): the frame is
    /// sent with that id, at that time (`fps = 0`: as fast as the set takes them). None: the
    /// stage numbers and paces the frames itself.
    fn recorded(&self, _index: u64) -> Option<(x2c_shared::frame_id::FrameId, u64)> {
        None
    }
}

/// Builds the configured source.
pub fn make_source(cfg: &CaptureSection) -> Result<Box<dyn FrameSource>> {
    Ok(match cfg.source {
        SourceKind::Synthetic => Box::new(synthetic::TestPattern::new(cfg.width, cfg.height)),
        SourceKind::Folder => {
            let dir = cfg
                .folder
                .as_ref()
                .context("capture.folder is required for source = \"folder\"")?;
            Box::new(folder::FolderSource::open(
                dir,
                cfg.width,
                cfg.height,
                cfg.looping,
            )?)
        }
        SourceKind::Performer => Box::new(performer::Performer::from_config(cfg)?),
        SourceKind::Twin => {
            anyhow::bail!(
                "source = \"twin\" reads the actuator's tick stream: it runs in the capture stage"
            )
        }
        SourceKind::Camera => camera::open(cfg)?,
        SourceKind::Mcap => {
            let path = cfg
                .mcap
                .as_ref()
                .context("capture.mcap is required for source = \"mcap\"")?;
            mcap_source(path, cfg.width, cfg.height)?
        }
        SourceKind::Video => {
            let path = cfg
                .video
                .as_ref()
                .context("capture.video is required for source = \"video\"")?;
            Box::new(video::VideoSource::open(
                path,
                cfg.width,
                cfg.height,
                cfg.fps,
                cfg.looping,
            )?)
        }
    })
}

#[cfg(feature = "session")]
fn mcap_source(path: &std::path::Path, width: u32, height: u32) -> Result<Box<dyn FrameSource>> {
    Ok(Box::new(mcap::McapSource::open(path, width, height)?))
}

/// Why `source = "mcap"` cannot run in this build.
#[derive(Debug, thiserror::Error)]
#[error("source = \"mcap\" needs the `session` feature of x2c-capture (`make build` has it; `cargo build --release --features x2c-capture/session`)")]
pub struct NoSessions;

#[cfg(not(feature = "session"))]
fn mcap_source(_path: &std::path::Path, _width: u32, _height: u32) -> Result<Box<dyn FrameSource>> {
    Err(NoSessions.into())
}

/// A stream id that differs each time a capture process starts.
pub fn new_stream_id() -> u64 {
    let t = monotonic_ns();
    let pid = std::process::id() as u64;
    // splitmix64 of time and pid: distinct across restarts, never 0.
    let mut z = t ^ (pid << 40) ^ 0x9E37_79B9_7F4A_7C15;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) | 1
}

/// Runs the capture stage until its source ends (then idles until stopped) or it is stopped.
pub fn run(rt: &mut StageRuntime) -> Result<()> {
    let cfg = rt.config.capture.clone();
    let mut source: Box<dyn FrameSource> = match cfg.source {
        SourceKind::Twin => Box::new(twin::TwinCamera::open(&rt.bus, &cfg)?),
        _ => make_source(&cfg)?,
    };
    let (w, h) = source.size();
    let stride = w as usize * PixelFormat::Rgb8.bytes_per_pixel();
    let len = stride * h as usize;
    let names = rt.bus.names().clone();
    let tx = rt.recorded_frame_sender(&names.frames(), len)?;
    let truth_tx = rt.bus.advisory_sender::<GroundTruthMsg>(&names.truth())?;
    let own_stream = new_stream_id();
    rt.telemetry.stream_id = source.recorded(0).map_or(own_stream, |r| r.0.stream);
    rt.set_state(StageState::Ready);
    if !wait_for_consumer(rt, || tx.consumers() > 0) {
        return Ok(());
    }
    tx.wait_for_consumers(1, Duration::from_secs(1))?;
    rt.set_state(StageState::Running);

    let limit = match (cfg.frames, source.len()) {
        (0, n) => n,
        (f, Some(n)) => Some(f.min(n)),
        (f, None) => Some(f),
    };
    let period_ns = if cfg.fps > 0.0 {
        (1e9 / cfg.fps) as u64
    } else {
        0
    };
    let start_ns = monotonic_ns();
    let mut seq: u64 = 0;
    loop {
        if rt.housekeeping() {
            return Ok(());
        }
        if limit.is_some_and(|n| seq >= n) {
            break;
        }
        let recorded = source.recorded(seq);
        match recorded {
            Some((_, offset_ns)) if period_ns > 0 => sleep_until_ns(start_ns + offset_ns),
            Some(_) => {}
            None if period_ns > 0 => sleep_until_ns(start_ns + seq * period_ns),
            None => {}
        }
        let (stream_id, frame_seq) = recorded.map_or((own_stream, seq), |r| (r.0.stream, r.0.seq));
        let is_last = limit.is_some_and(|n| seq + 1 == n);
        let mut produced = true;
        let t0 = monotonic_ns();
        tx.send_with(len, |hdr, px| {
            produced = source.fill(seq, px, stride);
            let done = monotonic_ns();
            let mut stages = [StageTimes::default(); 4];
            stages[Stage::Capture.index()] = StageTimes {
                recv_ns: t0,
                done_ns: done,
            };
            *hdr = FrameHeader {
                stream_id,
                seq: frame_seq,
                capture_ns: t0,
                stages,
                width: w,
                height: h,
                stride: stride as u32,
                pixel_format: PixelFormat::Rgb8 as u32,
                flags: if is_last || !produced { FLAG_LAST } else { 0 },
                _reserved: 0,
            };
        })?;
        if let Some(values) = source.truth(seq) {
            truth_tx.send(GroundTruthMsg {
                stream_id,
                seq: frame_seq,
                values,
            })?;
        }
        let t = &mut rt.telemetry;
        t.frames_out += 1;
        t.last_seq = frame_seq;
        t.undelivered = tx.undelivered();
        rt.compute.record_ns(monotonic_ns() - t0);
        seq += 1;
        if is_last || !produced {
            break;
        }
    }
    rt.set_state(StageState::Finished);
    rt.publish()?;
    while !rt.housekeeping() {
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// Permanent capture set-up errors for [`x2c_shared::exit::code_of`]: a video file that is
/// missing or holds no frames, a camera source in a build without the `camera` feature. A
/// camera that is absent or busy, or ffmpeg failing, may pass.
pub fn is_permanent(e: &(dyn std::error::Error + 'static)) -> bool {
    e.is::<NoSessions>()
        || is_permanent_session(e)
        || matches!(
            e.downcast_ref::<video::VideoError>(),
            Some(video::VideoError::Missing { .. } | video::VideoError::Empty { .. })
        )
        || matches!(
            e.downcast_ref::<camera::CameraError>(),
            Some(camera::CameraError::NotBuilt)
        )
}

#[cfg(feature = "session")]
fn is_permanent_session(e: &(dyn std::error::Error + 'static)) -> bool {
    e.is::<mcap::McapSourceError>()
        || e.downcast_ref::<x2c_session::SessionError>()
            .is_some_and(x2c_session::SessionError::is_permanent)
}

#[cfg(not(feature = "session"))]
fn is_permanent_session(_e: &(dyn std::error::Error + 'static)) -> bool {
    false
}
