//! The per-tick command stream (`x2c/<pipeline>/ticks`): one [`TickMsg`] per tick, exactly
//! what the link got and which control vector it followed. Safe overflow (no reader can hold
//! the tick loop up); the send is one small loan, copy into shared memory and notify per tick,
//! measured by `--bench-jitter` ("+ tick stream" rows).

use x2c_shared::bus::{Bus, BusError, MessageTap, Sender};
use x2c_shared::frame_id::FrameId;
use x2c_shared::msg::{
    ArrivalMsg, TickMsg, ARRIVAL_ESTOP, ARRIVAL_RESET, ARRIVAL_SKIP, ARRIVAL_START, ARRIVAL_VECTOR,
    TICK_ESTOP, TICK_STALE, TICK_STOPPING,
};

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

/// What a tick took from its input, for [`TickPublisher::arrivals`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Taken {
    /// A control vector: its frame, capture stamp and when the actuator received it.
    Vector {
        id: FrameId,
        capture_ns: u64,
        recv_ns: u64,
    },
    EStop,
    Reset,
}

pub struct TickPublisher {
    tx: Sender<TickMsg>,
    /// The recording copy of what each tick took (`ArrivalMsg`); `None` if it could not be
    /// opened (the recording loses it, the robot does not).
    arrivals: Option<MessageTap<ArrivalMsg>>,
    period_ns: u64,
    first_t_ns: Option<u64>,
    last_t_ns: Option<u64>,
    /// Sends that failed (never blocks the loop; counted).
    pub errors: u64,
    /// Control vectors taken so far (`TickMsg::vectors`).
    vectors: u64,
    started_ns: u64,
}

impl TickPublisher {
    pub fn open(bus: &Bus, rate_hz: f64) -> Result<TickPublisher, BusError> {
        let arrivals = bus
            .message_tap::<ArrivalMsg>(&bus.names().arrivals())
            .map_err(|e| tracing::warn!(error = %e, "recording copy of the arrivals unavailable"))
            .ok();
        Ok(TickPublisher {
            tx: bus.tick_sender()?,
            arrivals,
            // As the tick loop computes it (`ticker::run`).
            period_ns: (1e9 / rate_hz).round() as u64,
            first_t_ns: None,
            last_t_ns: None,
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

    /// Copies what tick `out` took to a recorder, if one is subscribed: a skip first if the
    /// loop skipped deadlines before it, then each vector, e-stop and reset in the order the
    /// envelope handled them. Call once per tick (it keeps the deadlines).
    pub fn arrivals(&mut self, out: &TickOut, taken: &[Taken]) {
        let starting = self.first_t_ns.is_none();
        let first_t_ns = *self.first_t_ns.get_or_insert(out.t_ns);
        let skipped = self.last_t_ns.map_or(0, |last| {
            (out.t_ns.saturating_sub(last) / self.period_ns.max(1)).saturating_sub(1)
        });
        self.last_t_ns = Some(out.t_ns);
        let Some(tap) = &self.arrivals else {
            return;
        };
        let base = ArrivalMsg {
            pid: std::process::id(),
            kind: ARRIVAL_SKIP,
            tick: out.tick,
            t_ns: out.t_ns,
            first_t_ns,
            period_ns: self.period_ns,
            stream_id: 0,
            seq: 0,
            capture_ns: 0,
            recv_ns: 0,
            skipped,
        };
        if starting {
            tap.copy(ArrivalMsg {
                kind: ARRIVAL_START,
                ..base
            });
        }
        if skipped > 0 {
            tap.copy(base);
        }
        for t in taken {
            let m = match *t {
                Taken::Vector {
                    id,
                    capture_ns,
                    recv_ns,
                } => ArrivalMsg {
                    kind: ARRIVAL_VECTOR,
                    stream_id: id.stream,
                    seq: id.seq,
                    capture_ns,
                    recv_ns,
                    skipped: 0,
                    ..base
                },
                Taken::EStop => ArrivalMsg {
                    kind: ARRIVAL_ESTOP,
                    skipped: 0,
                    ..base
                },
                Taken::Reset => ArrivalMsg {
                    kind: ARRIVAL_RESET,
                    skipped: 0,
                    ..base
                },
            };
            tap.copy(m);
        }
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
