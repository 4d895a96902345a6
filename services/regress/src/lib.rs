//! The regress stage: robot-face frames in (`warped`), control vectors out (`controls`).
//!
//! The model is an ONNX mapping network checked against its contract at start
//! ([`x2c_model::MappingModel::load`]); a model that fails the check stops the stage before it
//! reports ready, with a one-line error naming the file and the mismatch.

use std::time::Duration;

use anyhow::Result;
use x2c_shared::bus::{FrameReceiver, FrameSample, MessageTap, Sender};
use x2c_shared::msg::{
    fixed_str, ControlMsg, PreviewMsg, Stage, StageState, StageTimes, ALL_VALID, FLAG_LAST,
    MODEL_ID_LEN, PREVIEW_PERIOD_NS,
};
use x2c_shared::runtime::{
    drain_frames_holding, wait_for_consumer, SeqTracker, StageRuntime, IDLE_WAIT,
};
use x2c_shared::time::monotonic_ns;

pub use x2c_model::{MappingModel, ModelError};

/// Validity bits of a control vector: a non-finite value is marked invalid (the actuator holds
/// its previous target for that control).
pub fn validity(values: &[f32; x2c_shared::NUM_CONTROLS]) -> u32 {
    let mut mask = ALL_VALID;
    for (i, v) in values.iter().enumerate() {
        if !v.is_finite() {
            mask &= !(1 << i);
        }
    }
    mask
}

pub fn run(rt: &mut StageRuntime) -> Result<()> {
    let model = load_model(rt)?;
    let mut stage = Regressor::connect(rt, model)?;
    rt.set_state(StageState::Ready);
    let tx = &stage.controls.tx;
    if !wait_for_consumer(rt, || tx.wait_for_consumers(1, Duration::ZERO).is_ok()) {
        return Ok(());
    }
    rt.set_state(StageState::Running);
    stage.serve(rt)
}

/// Loads the configured model (checked against its contract) and runs it once, so that the
/// stage reports ready only when it can take frames at full speed.
fn load_model(rt: &mut StageRuntime) -> Result<MappingModel> {
    let cfg = rt.config.regress.clone();
    let mut model = MappingModel::load(&cfg.model, cfg.threads)?;
    if !model.contract.trained {
        tracing::warn!(
            model = %model.model_id(),
            "the model has UNTRAINED weights: its controls carry no meaning"
        );
    }
    // Warm-up: the first run of a session allocates and plans; do it before reporting ready
    // so a swap replacement takes over at full speed.
    let (ww, wh) = (
        rt.config.capture.width as usize,
        rt.config.capture.height as usize,
    );
    model.infer(&vec![0u8; ww * wh * 3], ww, wh, ww * 3)?;
    Ok(model)
}

/// The running stage: where frames come from, what turns them into control vectors, and the
/// monitor's thumbnails. Separate parts so that the frame handler can borrow two of them while
/// the loop holds the receiver.
struct Regressor {
    rx: FrameReceiver,
    controls: Controls,
    preview: Preview,
}

/// The model and the control vectors' service: all that handling one frame needs.
struct Controls {
    model: MappingModel,
    model_id: [u8; MODEL_ID_LEN],
    tx: Sender<ControlMsg>,
    /// The recording copy (`controls/rec`) for `x2c record --mcap`: None when the service could
    /// not be opened (a failure here costs the recording, never the stage).
    rec: Option<MessageTap<ControlMsg>>,
    /// The vectors sent since the last [`Controls::copy_to_recorder`].
    to_copy: Vec<ControlMsg>,
}

/// The monitor's image view, at most one thumbnail per `PREVIEW_PERIOD_NS`.
struct Preview {
    /// None when the service could not be opened: a failure here costs the preview, never
    /// the stage.
    tx: Option<Sender<PreviewMsg>>,
    last_ns: u64,
}

impl Regressor {
    /// Opens the stage's services (warped frames in, controls out, the preview) and names the
    /// model to the runtime.
    fn connect(rt: &mut StageRuntime, model: MappingModel) -> Result<Regressor> {
        let model_id = fixed_str(model.model_id());
        rt.set_model_id(&model.contract.model_id.clone());
        let names = rt.bus.names().clone();
        let rx = rt.bus.frame_receiver(&names.warped())?;
        let tx = rt.bus.sender::<ControlMsg>(&names.controls())?;
        let rec = rt
            .bus
            .message_tap::<ControlMsg>(&names.controls())
            .map_err(|e| tracing::warn!(error = %e, "recording copy of the vectors unavailable"))
            .ok();
        let preview = rt
            .bus
            .preview_sender()
            .map_err(|e| tracing::warn!(error = %e, "preview unavailable"))
            .ok();
        Ok(Regressor {
            rx,
            controls: Controls {
                model,
                model_id,
                tx,
                rec,
                to_copy: Vec::new(),
            },
            preview: Preview {
                tx: preview,
                last_ns: 0,
            },
        })
    }

    /// The frame loop: every warped frame becomes a control vector; the preview and the
    /// telemetry wait until the actuator has had its chance to run.
    fn serve(&mut self, rt: &mut StageRuntime) -> Result<()> {
        let Regressor {
            rx,
            controls,
            preview,
        } = self;
        let mut seq = SeqTracker::default();
        let mut held: Option<FrameSample> = None;
        let mut drain_now = false;
        loop {
            if !drain_now {
                rx.wait(IDLE_WAIT);
            }
            let mut sent = false;
            let finished = drain_frames_holding::<anyhow::Error>(
                rt,
                rx,
                &mut seq,
                &mut held,
                |rt, sample, recv_ns| {
                    controls.regress(rt, sample, recv_ns)?;
                    sent = true;
                    // Keep the frame for a preview thumbnail when one is due (made below, later).
                    Ok(preview.due())
                },
            )?;
            drain_now = false;
            if sent {
                // The control vector is out and its consumer, the actuator, is being woken. On
                // a small machine the kernel often wakes it onto this CPU, where it waits until
                // this process sleeps: so sleep first (until the next frame or
                // `CONSUMER_FIRST`), then the preview and the telemetry. Without this the
                // preview's box filter, every 200 ms, made the regress->actuate hop's p99
                // 1.5-1.8 ms (BENCHMARKS, "Pipeline overhead"). The wait may consume a new
                // frame's wake-up: drain at once after it.
                rx.wait(CONSUMER_FIRST);
                drain_now = true;
            }
            // After the consumer had its CPU, as the preview (below): a recorder's copy never
            // stands between the vector and the actuator.
            controls.copy_to_recorder();
            preview.send(held.take());
            if finished {
                rt.set_state(StageState::Finished);
            }
            if rt.housekeeping() {
                break;
            }
        }
        Ok(())
    }
}

impl Controls {
    /// The recording copies of the vectors sent since the last call (`controls/rec`).
    fn copy_to_recorder(&mut self) {
        if let Some(rec) = &self.rec {
            for m in self.to_copy.drain(..) {
                rec.copy(m);
            }
        }
    }

    /// Runs the model on one warped frame and sends its control vector, with this stage's
    /// times added to the frame's.
    fn regress(&mut self, rt: &mut StageRuntime, sample: &FrameSample, recv_ns: u64) -> Result<()> {
        let h = *sample.user_header();
        let values = self.model.infer(
            sample.payload(),
            h.width as usize,
            h.height as usize,
            h.stride as usize,
        )?;
        let mut stages = h.stages;
        stages[Stage::Regress.index()] = StageTimes {
            recv_ns,
            done_ns: monotonic_ns(),
        };
        rt.record_times(h.capture_ns, &stages);
        let msg = ControlMsg {
            stream_id: h.stream_id,
            seq: h.seq,
            capture_ns: h.capture_ns,
            stages,
            values,
            valid_mask: validity(&values),
            flags: h.flags & FLAG_LAST,
            model_id: self.model_id,
        };
        self.tx.send(msg)?;
        if self.rec.is_some() {
            self.to_copy.push(msg);
        }
        rt.telemetry.frames_out += 1;
        rt.telemetry.undelivered = self.tx.undelivered();
        Ok(())
    }
}

impl Preview {
    /// Whether the next frame should be kept for a thumbnail.
    fn due(&self) -> bool {
        self.tx.is_some() && monotonic_ns().saturating_sub(self.last_ns) >= PREVIEW_PERIOD_NS
    }

    /// Sends the held frame's 64 x 64 thumbnail (docs: the copy), off the control vector's
    /// path; the frame is released either way.
    fn send(&mut self, held: Option<FrameSample>) {
        if let (Some(sample), Some(p)) = (held, self.tx.as_ref()) {
            self.last_ns = monotonic_ns();
            let _ = p.send(PreviewMsg::from_rgb(sample.user_header(), sample.payload()));
        }
    }
}

/// How long regress sleeps after sending a control vector before its own follow-up work
/// (preview, telemetry): well past the wake-up of an idle process on these machines
/// (`x2c bench wake`: p99 0.1-0.2 ms, max 0.6 ms).
const CONSUMER_FIRST: Duration = Duration::from_millis(1);
