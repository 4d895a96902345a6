//! The per-tick command stream (`x2c/<pipeline>/ticks`): one [`TickMsg`] per tick, exactly
//! what the link got and which control vector it followed. Safe overflow (no reader can hold
//! the tick loop up); the send is one small loan, copy into shared memory and notify per tick,
//! measured by `--bench-jitter` ("+ tick stream" rows).

use x2c_shared::bus::{Bus, BusError, Sender};
use x2c_shared::frame_id::FrameId;
use x2c_shared::msg::{TickMsg, TICK_ESTOP, TICK_STALE, TICK_STOPPING};

use crate::envelope::{TickOut, FLAG_ESTOP, FLAG_STALE, FLAG_STOPPING};

/// The newest control vector a tick's command follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Followed {
    /// Its frame.
    pub id: FrameId,
    /// Its capture stamp (capture -> actuate latency).
    pub capture_ns: u64,
}

/// The message of one tick; `followed` is the newest vector the command follows (`None`: no
/// vector yet, `seq` `u64::MAX` on the wire). `vectors` and `started_ns` are zero: the
/// publisher fills them in.
pub fn tick_msg(out: &TickOut, followed: Option<Followed>) -> TickMsg {
    let mut flags = 0;
    if out.flags & FLAG_ESTOP != 0 {
        flags |= TICK_ESTOP;
    }
    if out.flags & FLAG_STALE != 0 {
        flags |= TICK_STALE;
    }
    if out.flags & FLAG_STOPPING != 0 {
        flags |= TICK_STOPPING;
    }
    let (stream_id, last_seq, capture_ns) = match followed {
        Some(f) => (f.id.stream, f.id.seq, f.capture_ns),
        None => (0, u64::MAX, 0),
    };
    TickMsg {
        tick: out.tick,
        t_ns: out.t_ns,
        stream_id,
        last_seq,
        capture_ns,
        vectors: 0,
        started_ns: 0,
        pid: std::process::id(),
        flags,
        command: std::array::from_fn(|i| out.command[i] as f32),
    }
}

pub struct TickPublisher {
    tx: Sender<TickMsg>,
    /// Sends that failed (never blocks the loop; counted).
    pub errors: u64,
    /// Control vectors taken so far (`TickMsg::vectors`).
    vectors: u64,
    started_ns: u64,
}

impl TickPublisher {
    pub fn open(bus: &Bus) -> Result<TickPublisher, BusError> {
        Ok(TickPublisher {
            tx: bus.tick_sender()?,
            errors: 0,
            vectors: 0,
            started_ns: x2c_shared::time::monotonic_ns(),
        })
    }

    /// Publishes one tick that took `taken` control vectors from the input (the newest of
    /// them, if the gate passed it, is `followed`; the others were superseded within the tick
    /// or refused); false if the send failed.
    pub fn publish(&mut self, out: &TickOut, followed: Option<Followed>, taken: u64) -> bool {
        let mut m = tick_msg(out, followed);
        self.vectors += taken;
        m.vectors = self.vectors;
        m.started_ns = self.started_ns;
        let ok = self.tx.send(m).is_ok();
        if !ok {
            self.errors += 1;
        }
        ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_and_command_carry_over() {
        let mut out = TickOut {
            tick: 7,
            t_ns: 1_000,
            woke_ns: 1_000,
            command: [0.25; x2c_shared::NUM_CONTROLS],
            velocity: [0.0; x2c_shared::NUM_CONTROLS],
            flags: FLAG_ESTOP | FLAG_STALE,
        };
        out.command[3] = 0.75;
        let followed = Followed {
            id: FrameId::new(9, 41),
            capture_ns: 500,
        };
        let m = tick_msg(&out, Some(followed));
        assert_eq!(
            (m.tick, m.t_ns, m.stream_id, m.last_seq, m.capture_ns),
            (7, 1_000, 9, 41, 500)
        );
        assert!(m.estop() && m.stale() && m.flags & TICK_STOPPING == 0);
        assert_eq!(m.command[3], 0.75);
        assert_eq!(m.source(), Some(FrameId::new(9, 41)));
        assert_eq!(tick_msg(&out, None).source(), None);
    }
}
