//! What travels besides the messages themselves. A message's Zenoh payload is its bytes exactly
//! as `x2c_shared::msg` lays them out (a frame: its `FrameHeader`, then the pixels), so any
//! Zenoh client reads it with the documented layout alone. The bridge's own bookkeeping rides
//! in the Zenoh attachment, and credits on their own key (docs/protocol.md, "Across hosts").

/// The attachment of every data message: 24 bytes, little endian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Meta {
    /// Identifies one run of the sending bridge's stream: a restarted bridge starts a new
    /// epoch, and the receiver starts counting again.
    pub epoch: u64,
    /// 1, 2, 3 ... within the epoch: a gap is messages lost between the hosts.
    pub seq: u64,
    /// When it was sent, on the sending host's clock (its bridge's view).
    pub sent_ns: u64,
}

impl Meta {
    pub const LEN: usize = 24;

    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(Self::LEN);
        b.extend_from_slice(&self.epoch.to_le_bytes());
        b.extend_from_slice(&self.seq.to_le_bytes());
        b.extend_from_slice(&self.sent_ns.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8]) -> Option<Meta> {
        if b.len() != Self::LEN {
            return None;
        }
        let u = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap_or_default());
        Some(Meta {
            epoch: u(0),
            seq: u(8),
            sent_ns: u(16),
        })
    }
}

/// A receiving bridge's grant for one stream, sent after each delivered message and as a
/// heartbeat: 24 bytes, little endian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Credit {
    /// The epoch `acked` refers to (0: none seen yet).
    pub epoch: u64,
    /// The newest seq delivered to (or counted lost before) the local consumer.
    pub acked: u64,
    /// 1 once the local consumer exists: only then may the sender's own producer connect.
    pub ready: u64,
}

impl Credit {
    pub const LEN: usize = 24;

    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(Self::LEN);
        b.extend_from_slice(&self.epoch.to_le_bytes());
        b.extend_from_slice(&self.acked.to_le_bytes());
        b.extend_from_slice(&self.ready.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8]) -> Option<Credit> {
        let m = Meta::decode(b)?;
        Some(Credit {
            epoch: m.epoch,
            acked: m.seq,
            ready: m.sent_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// docs/protocol.md ("Across hosts") states these sizes to third-party Zenoh readers.
    #[test]
    fn the_documented_payload_sizes_hold() {
        use std::mem::size_of;
        use x2c_shared::msg::{
            ControlMsg, EventMsg, FrameHeader, GroundTruthMsg, PreviewMsg, TickMsg,
        };
        let doc = include_str!("../../docs/protocol.md");
        for (name, size, stated) in [
            ("ControlMsg", size_of::<ControlMsg>(), 264),
            ("FrameHeader", size_of::<FrameHeader>(), 112),
            ("GroundTruthMsg", size_of::<GroundTruthMsg>(), 136),
            ("PreviewMsg", size_of::<PreviewMsg>(), 12320),
            ("TickMsg", size_of::<TickMsg>(), 168),
            ("EventMsg", size_of::<EventMsg>(), 248),
        ] {
            assert_eq!(size, stated, "{name}");
            assert!(
                doc.contains(&format!("`{name}` ({stated} bytes")),
                "docs/protocol.md does not state {name}'s {stated} bytes"
            );
        }
    }

    #[test]
    fn round_trips_and_refuses_other_lengths() {
        let m = Meta {
            epoch: 7,
            seq: u64::MAX,
            sent_ns: 12,
        };
        assert_eq!(Meta::decode(&m.encode()), Some(m));
        assert_eq!(Meta::decode(&[0; 23]), None);
        let c = Credit {
            epoch: 1,
            acked: 2,
            ready: 1,
        };
        assert_eq!(Credit::decode(&c.encode()), Some(c));
    }
}
