//! What travels besides the messages themselves. A message's Zenoh payload is its bytes exactly
//! as `x2c_shared::msg` lays them out (a frame: its `FrameHeader`, then the pixels), so any
//! Zenoh client reads it with the documented layout alone. The bridge's own bookkeeping rides
//! in the Zenoh attachment, and credits on their own key (docs/protocol.md, "Across hosts").

/// The attachment of every data message: 32 bytes, little endian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Meta {
    /// Identifies one run of the sending bridge: a restarted bridge starts a new epoch, and the
    /// receiver follows one epoch at a time (`credit`).
    pub epoch: u64,
    /// 1, 2, 3 ... within the epoch.
    pub seq: u64,
    /// Credited streams: the oldest seq the sender still holds (all before it were
    /// acknowledged), so a receiver that starts fresh knows where the stream stands.
    pub oldest: u64,
    /// When it was sent, on the sending host's clock (its bridge's view).
    pub sent_ns: u64,
}

fn words<const N: usize>(b: &[u8]) -> Option<[u64; N]> {
    if b.len() != 8 * N {
        return None;
    }
    Some(std::array::from_fn(|i| {
        u64::from_le_bytes(b[8 * i..8 * i + 8].try_into().unwrap_or_default())
    }))
}

fn bytes(w: &[u64]) -> Vec<u8> {
    w.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl Meta {
    pub const LEN: usize = 32;

    pub fn encode(&self) -> Vec<u8> {
        bytes(&[self.epoch, self.seq, self.oldest, self.sent_ns])
    }

    pub fn decode(b: &[u8]) -> Option<Meta> {
        let [epoch, seq, oldest, sent_ns] = words::<4>(b)?;
        Some(Meta {
            epoch,
            seq,
            oldest,
            sent_ns,
        })
    }
}

/// A receiving bridge's grant for one credited stream (`credit::Grant` on the wire), sent
/// after each delivered message and as a heartbeat: 40 bytes, little endian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Credit(pub crate::credit::Grant);

impl Credit {
    pub const LEN: usize = 40;

    pub fn encode(&self) -> Vec<u8> {
        let g = &self.0;
        bytes(&[g.receiver, g.sender, g.acked, g.rewinds, u64::from(g.ready)])
    }

    pub fn decode(b: &[u8]) -> Option<Credit> {
        let [receiver, sender, acked, rewinds, ready] = words::<5>(b)?;
        Some(Credit(crate::credit::Grant {
            receiver,
            sender,
            acked,
            rewinds,
            ready: ready == 1,
        }))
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
            ("TickMsg", size_of::<TickMsg>(), 184),
            ("EventMsg", size_of::<EventMsg>(), 280),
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
            oldest: 3,
            sent_ns: 12,
        };
        assert_eq!(m.encode().len(), Meta::LEN);
        assert_eq!(Meta::decode(&m.encode()), Some(m));
        assert_eq!(
            Meta::decode(&[0; 24]),
            None,
            "the attachment before v2 is refused"
        );
        let c = Credit(crate::credit::Grant {
            receiver: 1,
            sender: 2,
            acked: 3,
            rewinds: 4,
            ready: true,
        });
        assert_eq!(c.encode().len(), Credit::LEN);
        assert_eq!(Credit::decode(&c.encode()), Some(c));
    }
}
