//! Passthrough: forward each frame unchanged. This costs exactly one copy per frame (the input
//! sample into the stage's own output sample): the two services have different publishers, and
//! iceoryx2 cannot re-publish a received sample.

use std::time::Duration;

use anyhow::Result;
use x2c_shared::msg::{Stage, StageState, StageTimes};
use x2c_shared::runtime::{drain_frames, wait_for_consumer, SeqTracker, StageRuntime, IDLE_WAIT};
use x2c_shared::time::monotonic_ns;

/// Largest frame the stage forwards: 4096 x 4096 RGB would be 48 MB a slot, so the output is
/// sized from the capture config instead.
pub fn output_bytes(rt: &StageRuntime) -> usize {
    let c = &rt.config.capture;
    c.width as usize * c.height as usize * 3
}

pub fn run(rt: &mut StageRuntime) -> Result<()> {
    let names = rt.bus.names().clone();
    let rx = rt.bus.frame_receiver(&names.frames())?;
    let tx = rt.recorded_frame_sender(&names.warped(), output_bytes(rt))?;
    rt.set_model_id("passthrough");
    rt.set_state(StageState::Ready);
    if !wait_for_consumer(rt, || tx.consumers() > 0) {
        return Ok(());
    }
    tx.wait_for_consumers(1, Duration::from_secs(1))?;
    rt.set_state(StageState::Running);
    let mut seq = SeqTracker::default();
    while !rt.housekeeping() {
        rx.wait(IDLE_WAIT);
        let finished = drain_frames::<anyhow::Error>(rt, &rx, &mut seq, |rt, sample, recv_ns| {
            let input = *sample.user_header();
            let pixels = sample.payload();
            tx.send_with(pixels.len(), |hdr, out| {
                *hdr = input;
                // The passthrough copy (see module docs).
                out.copy_from_slice(pixels);
                hdr.stages[Stage::Warp.index()] = StageTimes {
                    recv_ns,
                    done_ns: monotonic_ns(),
                };
                rt.record_times(input.capture_ns, &hdr.stages);
            })?;
            rt.telemetry.frames_out += 1;
            rt.telemetry.undelivered = tx.undelivered();
            Ok(())
        })?;
        if finished {
            rt.set_state(StageState::Finished);
        }
    }
    Ok(())
}
