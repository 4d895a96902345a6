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

use std::collections::{HashMap, VecDeque};

use x2c_shared::bus::Receiver;
use x2c_shared::msg::GroundTruthMsg;
use x2c_shared::runtime::StageRuntime;
use x2c_shared::NUM_CONTROLS;

/// Frame ids remembered: truth arrives before its control vector (capture publishes it right
/// after the frame), so a few pipeline depths are plenty.
pub const CAPACITY: usize = 1024;

/// Recent truths by (stream_id, seq), oldest evicted first.
#[derive(Debug, Default)]
pub struct Book {
    by_id: HashMap<(u64, u64), [f32; NUM_CONTROLS]>,
    order: VecDeque<(u64, u64)>,
}

impl Book {
    pub fn insert(&mut self, stream_id: u64, seq: u64, values: [f32; NUM_CONTROLS]) {
        let key = (stream_id, seq);
        if self.by_id.insert(key, values).is_none() {
            self.order.push_back(key);
        }
        while self.order.len() > CAPACITY {
            if let Some(old) = self.order.pop_front() {
                self.by_id.remove(&old);
            }
        }
    }

    /// The truth of a frame, removed (each frame's control vector is logged once).
    pub fn take(&mut self, stream_id: u64, seq: u64) -> Option<[f32; NUM_CONTROLS]> {
        self.by_id.remove(&(stream_id, seq))
    }

    pub fn len(&self) -> usize {
        self.by_id.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_id.is_empty()
    }
}

/// The truth subscriber and its book.
pub struct Truth {
    rx: Receiver<GroundTruthMsg>,
    book: Book,
    /// Frames logged before their truth arrived, oldest first.
    awaiting: VecDeque<(u64, u64)>,
}

impl Truth {
    /// Subscribes to the pipeline's truth service; `None` (with a warning) if that fails - the
    /// actuator runs the same without it.
    pub fn open(rt: &StageRuntime) -> Option<Truth> {
        let name = rt.bus.names().truth();
        match rt.bus.advisory_receiver::<GroundTruthMsg>(&name) {
            Ok(rx) => Some(Truth {
                rx,
                book: Book::default(),
                awaiting: VecDeque::new(),
            }),
            Err(e) => {
                tracing::warn!("no ground truth ({name}: {e}); the log will not carry it");
                None
            }
        }
    }

    /// Takes everything queued on the truth service.
    pub fn drain(&mut self) {
        while let Ok(Some(m)) = self.rx.try_recv() {
            self.book.insert(m.stream_id, m.seq, m.values);
        }
    }

    /// The truth of a frame, after draining what has arrived; a frame without one yet is
    /// remembered for [`late`](Self::late).
    pub fn take(&mut self, stream_id: u64, seq: u64) -> Option<[f32; NUM_CONTROLS]> {
        self.drain();
        let t = self.book.take(stream_id, seq);
        if t.is_none() {
            self.awaiting.push_back((stream_id, seq));
            while self.awaiting.len() > CAPACITY {
                self.awaiting.pop_front();
            }
        }
        t
    }

    /// Truths that arrived for frames already logged without one.
    pub fn late(&mut self) -> Vec<(u64, u64, [f32; NUM_CONTROLS])> {
        if self.awaiting.is_empty() {
            return Vec::new();
        }
        self.drain();
        let mut out = Vec::new();
        let book = &mut self.book;
        self.awaiting.retain(|&(st, sq)| match book.take(st, sq) {
            Some(v) => {
                out.push((st, sq, v));
                false
            }
            None => true,
        });
        out
    }
}

/// The log line of a late truth.
pub fn late_line(stream_id: u64, seq: u64, values: &[f32; NUM_CONTROLS]) -> serde_json::Value {
    serde_json::json!({
        "event": "truth",
        "truth_of": {"stream_id": stream_id, "seq": seq},
        "truth": values.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keyed_by_frame_id_taken_once_and_bounded() {
        let mut b = Book::default();
        let v = [0.5f32; NUM_CONTROLS];
        b.insert(7, 1, v);
        assert_eq!(b.take(8, 1), None, "other stream");
        assert_eq!(b.take(7, 1), Some(v));
        assert_eq!(b.take(7, 1), None, "taken once");
        for s in 0..(CAPACITY as u64 + 10) {
            b.insert(1, s, v);
        }
        assert_eq!(b.len(), CAPACITY);
        assert_eq!(b.take(1, 0), None, "oldest evicted");
        assert_eq!(b.take(1, CAPACITY as u64 + 9), Some(v));
    }

    #[test]
    fn late_line_has_no_top_level_seq() {
        // Readers of control lines (x2c demo's summary, the tests) key on a top-level "seq".
        let l = late_line(3, 9, &[0.0; NUM_CONTROLS]);
        assert!(l.get("seq").is_none());
        assert_eq!(l["truth_of"]["seq"], 9);
        assert_eq!(l["truth"].as_array().unwrap().len(), NUM_CONTROLS);
    }
}
