//! Ground truth beside the control stream, for the closed-loop error of a run on a source that
//! knows the controls it rendered (the synthetic performer).
//!
//! The capture stage publishes each frame's true controls on the advisory `truth` service,
//! keyed by frame id; the actuator keeps the recent ones and writes the matching truth into its
//! JSONL log next to what it received and what it commanded (`x2c_eval::closed_loop` reads it).
//! Nothing here touches the safety path: truth only ever goes into the log, a missing or broken
//! truth service only leaves the log without it.
//!
//! Capture publishes a frame's truth just after the frame, so on a busy machine the frame can
//! cross warp, regress and the actuator before the capture process runs again: a vector whose
//! truth has not arrived when it is logged is remembered, and its truth is logged on its own line
//! when it comes (`{"event": "truth", "truth_of": {"stream_id", "seq"}, "truth": [...]}`, no
//! top-level `seq`, so readers of control lines skip it).

use std::collections::VecDeque;

use x2c_shared::bus::Receiver;
use x2c_shared::frame_id::{FrameId, Recent};
use x2c_shared::msg::GroundTruthMsg;
use x2c_shared::runtime::StageRuntime;
use x2c_shared::NUM_CONTROLS;

/// Frame ids remembered: truth arrives before its control vector (capture publishes it right
/// after the frame), so a few pipeline depths are plenty.
pub const CAPACITY: usize = 1024;

/// Recent truths by frame, oldest evicted first.
pub type Book = Recent<[f32; NUM_CONTROLS]>;

/// The truth subscriber and its book.
pub struct Truth {
    rx: Receiver<GroundTruthMsg>,
    book: Book,
    /// Frames logged before their truth arrived, oldest first.
    awaiting: VecDeque<FrameId>,
}

impl Truth {
    /// Subscribes to the pipeline's truth service; `None` (with a warning) if that fails - the
    /// actuator runs the same without it.
    pub fn open(rt: &StageRuntime) -> Option<Truth> {
        let name = rt.bus.names().truth();
        match rt.bus.advisory_receiver::<GroundTruthMsg>(&name) {
            Ok(rx) => Some(Truth {
                rx,
                book: Book::new(CAPACITY),
                awaiting: VecDeque::new(),
            }),
            Err(e) => {
                tracing::warn!(
                    service = %name,
                    error = %e,
                    "no ground truth; the log will not carry it"
                );
                None
            }
        }
    }

    /// Takes everything queued on the truth service.
    pub fn drain(&mut self) {
        while let Ok(Some(m)) = self.rx.try_recv() {
            self.book.insert(m.id(), m.values);
        }
    }

    /// The truth of a frame, after draining what has arrived; a frame without one yet is
    /// remembered for [`late`](Self::late).
    pub fn take(&mut self, id: FrameId) -> Option<[f32; NUM_CONTROLS]> {
        self.drain();
        let t = self.book.take(id);
        if t.is_none() {
            self.awaiting.push_back(id);
            while self.awaiting.len() > CAPACITY {
                self.awaiting.pop_front();
            }
        }
        t
    }

    /// Truths that arrived for frames already logged without one.
    pub fn late(&mut self) -> Vec<(FrameId, [f32; NUM_CONTROLS])> {
        if self.awaiting.is_empty() {
            return Vec::new();
        }
        self.drain();
        let mut out = Vec::new();
        let book = &mut self.book;
        self.awaiting.retain(|&id| match book.take(id) {
            Some(v) => {
                out.push((id, v));
                false
            }
            None => true,
        });
        out
    }
}

/// The log line of a late truth.
pub fn late_line(id: FrameId, values: &[f32; NUM_CONTROLS]) -> serde_json::Value {
    serde_json::json!({
        "event": "truth",
        "truth_of": {"stream_id": id.stream, "seq": id.seq},
        "truth": values.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keyed_by_frame_id_taken_once_and_bounded() {
        let mut b = Book::new(CAPACITY);
        let v = [0.5f32; NUM_CONTROLS];
        b.insert(FrameId::new(7, 1), v);
        assert_eq!(b.take(FrameId::new(8, 1)), None, "other stream");
        assert_eq!(b.take(FrameId::new(7, 1)), Some(v));
        assert_eq!(b.take(FrameId::new(7, 1)), None, "taken once");
        for s in 0..(CAPACITY as u64 + 10) {
            b.insert(FrameId::new(1, s), v);
        }
        assert_eq!(b.len(), CAPACITY);
        assert_eq!(b.take(FrameId::new(1, 0)), None, "oldest evicted");
        assert_eq!(b.take(FrameId::new(1, CAPACITY as u64 + 9)), Some(v));
    }

    #[test]
    fn late_line_has_no_top_level_seq() {
        // Readers of control lines (x2c demo's summary, the tests) key on a top-level "seq".
        let l = late_line(FrameId::new(3, 9), &[0.0; NUM_CONTROLS]);
        assert!(l.get("seq").is_none());
        assert_eq!(l["truth_of"]["seq"], 9);
        assert_eq!(l["truth"].as_array().unwrap().len(), NUM_CONTROLS);
    }
}
