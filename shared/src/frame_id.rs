//! A frame's identity and the bounded "recent frames" book the recorder and the actuator keep.
//!
//! On the wire (the `#[repr(C)]` messages of [`crate::msg`]) a frame's identity stays two
//! `u64` fields, `stream_id` and `seq`, because those layouts are shared memory read by other
//! processes; every message that carries them has an `id()` returning a [`FrameId`], and code
//! above the wire passes that type, not a tuple. The one sentinel, `seq == u64::MAX` in
//! [`crate::msg::TickMsg`] ("no vector followed yet"), is turned into `Option` at the wire
//! ([`crate::msg::TickMsg::source`]) and never travels further.

use std::collections::{HashMap, VecDeque};

/// Which frame: `stream` is new each time a capture process starts, `seq` counts from 0
/// within it. Control vectors, ground truth and ticks keep the id of the frame they came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct FrameId {
    /// The capture run (`stream_id` on the wire).
    pub stream: u64,
    /// The frame's number within its stream.
    pub seq: u64,
}

impl FrameId {
    /// The id of frame `seq` of stream `stream`.
    pub const fn new(stream: u64, seq: u64) -> FrameId {
        FrameId { stream, seq }
    }
}

impl std::fmt::Display for FrameId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.stream, self.seq)
    }
}

/// The last `capacity` frames' values by id, oldest evicted first. Why bounded: the values
/// arrive on side channels that may run ahead of (or never meet) what they are matched with;
/// a book that only grew would hold a long session's every frame.
#[derive(Debug)]
pub struct Recent<V> {
    by_id: HashMap<FrameId, V>,
    order: VecDeque<FrameId>,
    capacity: usize,
}

impl<V> Recent<V> {
    /// An empty book that keeps at most `capacity` frames.
    pub fn new(capacity: usize) -> Recent<V> {
        Recent {
            by_id: HashMap::new(),
            order: VecDeque::new(),
            capacity,
        }
    }

    /// Adds (or replaces) a frame's value; evicts the oldest beyond the capacity.
    pub fn insert(&mut self, id: FrameId, value: V) {
        if self.by_id.insert(id, value).is_none() {
            self.order.push_back(id);
        }
        while self.order.len() > self.capacity {
            if let Some(old) = self.order.pop_front() {
                self.by_id.remove(&old);
            }
        }
    }

    /// A frame's value, if still kept.
    pub fn get(&self, id: FrameId) -> Option<&V> {
        self.by_id.get(&id)
    }

    /// A frame's value, removed (its place in the eviction order goes when it is reached).
    pub fn take(&mut self, id: FrameId) -> Option<V> {
        self.by_id.remove(&id)
    }

    /// Frames kept.
    pub fn len(&self) -> usize {
        self.by_id.len()
    }

    /// Nothing kept.
    pub fn is_empty(&self) -> bool {
        self.by_id.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oldest_goes_first_and_a_replaced_frame_keeps_its_place() {
        let mut r = Recent::new(2);
        r.insert(FrameId::new(1, 0), "a");
        r.insert(FrameId::new(1, 1), "b");
        r.insert(FrameId::new(1, 0), "a2");
        assert_eq!(r.len(), 2);
        r.insert(FrameId::new(1, 2), "c");
        assert_eq!(r.get(FrameId::new(1, 0)), None);
        assert_eq!(r.get(FrameId::new(1, 1)), Some(&"b"));
        assert_eq!(r.take(FrameId::new(1, 2)), Some("c"));
        assert_eq!(r.len(), 1);
        assert_eq!(FrameId::new(3, 4).to_string(), "3/4");
    }
}
