//! The warp stage in `mode = "liveportrait"`.
//!
//! Start: the source image (configured, or the virtual robot's neutral render) must be the one
//! the mapping model's contract names; the bundle and the detector are checked and loaded; the
//! source is encoded; the robot at rest is rendered once (what the stage shows until the first
//! face). Only then does the stage report ready.
//!
//! Per frame, by delivery mode:
//! * realtime: the runtime hands over only the newest queued frame (stale ones are counted as
//!   dropped), so latency never queues up. A frame without a face is counted (`dropped`) and
//!   skipped: the stage publishes nothing and downstream holds the last image.
//! * lossless: every frame yields an output. A frame without a face repeats the last output,
//!   flagged `FLAG_NO_FACE`, so no frame id goes missing downstream.
//!
//! `calibrate` on the stage's control channel makes the next frame with a face the new neutral
//! reference.

use std::time::Duration;

use anyhow::Result;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{FrameHeader, PixelFormat, Stage, StageState, StageTimes, FLAG_NO_FACE};
use x2c_shared::runtime::{
    accept_calibrate, drain_frames, take_calibrate_request, wait_for_consumer, SeqTracker,
    StageRuntime, IDLE_WAIT,
};
use x2c_shared::time::monotonic_ns;

use x2c_face::blazeface;
use x2c_face::image::Rgb;
use x2c_face::liveportrait::{
    Engine, EngineOptions, Prepared, StepTimesUs, OUTPUT_BYTES, OUTPUT_PX,
};
use x2c_face::session::RunOptions;
use x2c_face::source::SourceImage;

/// Sums of the per-step times, for the summary line at exit.
#[derive(Default)]
struct StepTotals {
    frames: u64,
    sum: StepTimesUs,
}

impl StepTotals {
    fn add(&mut self, t: &StepTimesUs) {
        self.frames += 1;
        self.sum.detect += t.detect;
        self.sum.crop += t.crop;
        self.sum.motion += t.motion;
        self.sum.stitching += t.stitching;
        self.sum.warping += t.warping;
        self.sum.output += t.output;
    }

    fn line(&self) -> String {
        let n = self.frames.max(1) as f64 * 1000.0;
        let s = &self.sum;
        format!(
            "{} frames warped; mean ms: detect {:.2}, crop {:.2}, motion {:.2}, stitching {:.2}, warping {:.2}, output {:.2}",
            self.frames,
            s.detect as f64 / n,
            s.crop as f64 / n,
            s.motion as f64 / n,
            s.stitching as f64 / n,
            s.warping as f64 / n,
            s.output as f64 / n
        )
    }
}

/// Loads what the stage needs, in the order that fails fastest on a wrong set-up.
pub fn build_engine(rt: &StageRuntime) -> Result<Engine> {
    let cfg = &rt.config.warp;
    let bundle = cfg.bundle.as_ref().ok_or_else(|| {
        x2c_shared::exit::ConfigFault::new("warp.bundle is required for mode = \"liveportrait\"")
    })?;
    let source = SourceImage::configured(cfg.source_image.as_deref())?;
    let model_path = &rt.config.regress.model;
    // The contract only: no inference session is built for this check (`x2c_model::onnx_meta`).
    let contract = x2c_model::read_contract(model_path)?;
    source.check_against(contract.source_image.as_deref(), model_path)?;
    x2c_face::source::check_framing(cfg.source_framing, contract.source_framing, model_path)?;
    if contract.source_image.is_none() {
        tracing::info!(
            model = %model_path.display(),
            source = %source.origin,
            source_identity = %source.identity(),
            "the mapping model names no source image; cannot check that it was trained behind this source"
        );
    }
    let detector = cfg
        .detector
        .clone()
        .unwrap_or_else(blazeface::default_model_path);
    let opts = EngineOptions {
        run: RunOptions {
            threads: cfg.threads,
            provider: cfg.execution_provider,
            float16_on_cpu: false,
        },
        stitching: cfg.stitching,
        driving_crop: cfg.driving_crop,
        crop_smoothing: cfg.crop_smoothing,
        normalize_lip: cfg.normalize_lip,
        source_framing: cfg.source_framing,
    };
    Ok(Engine::new(bundle, &detector, &source, opts)?)
}

/// The frame's pixels as the engine takes them; any format but RGB8 is refused.
fn rgb_of<'a>(input: &FrameHeader, payload: &'a [u8]) -> Result<Rgb<'a>> {
    if PixelFormat::from_u32(input.pixel_format) != Some(PixelFormat::Rgb8) {
        anyhow::bail!(
            "frame {} has pixel format {}, the warp stage takes RGB8",
            input.seq,
            input.pixel_format
        );
    }
    Ok(Rgb::new(
        payload,
        input.width as usize,
        input.height as usize,
        input.stride as usize,
    )?)
}

pub fn run(rt: &mut StageRuntime) -> Result<()> {
    let mut engine = build_engine(rt)?;
    let stride = 3 * OUTPUT_PX;
    let mut held = vec![0u8; OUTPUT_BYTES];
    engine.prepare_rest();
    engine.render(&mut held, stride)?;
    accept_calibrate();
    let lossless = rt.bus.mode() == DeliveryMode::Lossless;
    let names = rt.bus.names().clone();
    let rx = rt.bus.frame_receiver(&names.frames())?;
    let tx = rt.recorded_frame_sender(&names.warped(), OUTPUT_BYTES)?;
    rt.set_model_id("liveportrait");
    rt.set_state(StageState::Ready);
    if !wait_for_consumer(rt, || tx.consumers() > 0) {
        return Ok(());
    }
    tx.wait_for_consumers(1, Duration::from_secs(1))?;
    rt.set_state(StageState::Running);
    let mut seq = SeqTracker::default();
    let mut no_face: u64 = 0;
    let mut totals = StepTotals::default();
    while !rt.housekeeping() {
        if take_calibrate_request() {
            engine.calibrate();
            tracing::info!("calibrate: the next frame with a face is the neutral reference");
        }
        rx.wait(IDLE_WAIT);
        let finished = drain_frames::<anyhow::Error>(rt, &rx, &mut seq, |rt, sample, recv_ns| {
            let input = *sample.user_header();
            let frame = rgb_of(&input, sample.payload())?;
            let face = engine.prepare(&frame)? == Prepared::Face;
            if !face {
                no_face += 1;
                if !lossless && !input.is_last() {
                    // Realtime: skip it; downstream holds the last image.
                    rt.telemetry.dropped += 1;
                    return Ok(());
                }
            }
            let mut failed = None;
            tx.send_with(OUTPUT_BYTES, |hdr, out| {
                *hdr = input;
                hdr.width = OUTPUT_PX as u32;
                hdr.height = OUTPUT_PX as u32;
                hdr.stride = stride as u32;
                hdr.pixel_format = PixelFormat::Rgb8 as u32;
                let rendered = face && {
                    // The warping network's output lands straight in the loaned sample.
                    match engine.render(out, stride) {
                        Ok(()) => true,
                        Err(e) => {
                            failed = Some(e);
                            false
                        }
                    }
                };
                if rendered {
                    if lossless {
                        held.copy_from_slice(out);
                    }
                } else {
                    out.copy_from_slice(&held);
                    hdr.flags |= FLAG_NO_FACE;
                }
                hdr.stages[Stage::Warp.index()] = StageTimes {
                    recv_ns,
                    done_ns: monotonic_ns(),
                };
                rt.record_times(input.capture_ns, &hdr.stages);
            })?;
            if let Some(e) = failed {
                return Err(e.into());
            }
            if face {
                totals.add(&engine.times);
            }
            rt.telemetry.frames_out += 1;
            rt.telemetry.undelivered = tx.undelivered();
            Ok(())
        })?;
        if finished {
            rt.set_state(StageState::Finished);
        }
    }
    tracing::info!(
        frames_warped = totals.frames,
        frames_without_face = no_face,
        "{}; {no_face} frames without a face",
        totals.line()
    );
    Ok(())
}
