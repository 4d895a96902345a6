//! The actuator's status for the monitor (`x2c/<pipeline>/telemetry/commands`).

use std::sync::atomic::Ordering;
use std::sync::Arc;

use x2c_shared::bus::Sender;
use x2c_shared::msg::{
    fixed_str, ActuatorTelemetry, ACT_COLD_START, ACT_ESTOP, ACT_LINK_UP, ACT_LOG_FAILED,
    ACT_STALE, LINK_UP,
};
use x2c_shared::runtime::StageRuntime;
use x2c_shared::stats::RateMeter;
use x2c_shared::time::monotonic_ns;
use x2c_shared::time::TELEMETRY_PERIOD_NS;
use x2c_shared::NUM_CONTROLS;

use crate::envelope::{Event, TickOut, FLAG_STALE};
use crate::gate::Verdict;
use crate::link::writer::LinkStats;
use crate::profile::Profile;

/// The actuator's own telemetry (`telemetry/commands`) for the monitor: what is actually sent,
/// the safety ranges, e-stop / stale / link state. A few times per second and on every change
/// of the flags; best effort (history 1, never blocks).
pub struct StatusPublisher {
    tx: Option<Sender<ActuatorTelemetry>>,
    msg: ActuatorTelemetry,
    link: Arc<LinkStats>,
    last_ns: u64,
    link_rate: RateMeter,
}

impl StatusPublisher {
    pub fn new(
        rt: &StageRuntime,
        profile: &Profile,
        link: Arc<LinkStats>,
        link_name: &str,
        cold: bool,
    ) -> StatusPublisher {
        let tx = match rt.bus.actuator_telemetry_sender() {
            Ok(tx) => Some(tx),
            Err(e) => {
                tracing::warn!(error = %e, "actuator telemetry unavailable");
                None
            }
        };
        StatusPublisher {
            tx,
            msg: ActuatorTelemetry {
                pid: std::process::id(),
                flags: if cold { ACT_COLD_START } else { 0 },
                published_ns: 0,
                ticks: 0,
                link_errors: 0,
                link_state: LINK_UP,
                link_frames_hz: 0.0,
                link_sent: 0,
                log_errors: 0,
                clamped_mask: 0,
                held_mask: 0,
                command: [0.0; NUM_CONTROLS],
                safety_min: std::array::from_fn(|i| profile.limits[i].safe_min as f32),
                safety_max: std::array::from_fn(|i| profile.limits[i].safe_max as f32),
                link: fixed_str(link_name),
            },
            link,
            last_ns: 0,
            link_rate: RateMeter::default(),
        }
    }

    /// After every tick. `log_errors`: failed writes of the JSONL log so far (its failure is
    /// its own state: the control path's counters do not depend on it).
    pub fn update(
        &mut self,
        out: &TickOut,
        consumed: &[(Event, Option<Verdict>)],
        log_errors: u64,
    ) {
        let Some(tx) = &self.tx else { return };
        let m = &mut self.msg;
        let mut flags = m.flags & ACT_COLD_START;
        if out.estop() {
            flags |= ACT_ESTOP;
        }
        if out.flags & FLAG_STALE != 0 {
            flags |= ACT_STALE;
        }
        let link_state = self.link.state();
        if link_state == LINK_UP {
            flags |= ACT_LINK_UP;
        }
        if log_errors > 0 {
            flags |= ACT_LOG_FAILED;
        }
        if let Some(v) = consumed.iter().rev().find_map(|(_, v)| *v) {
            m.clamped_mask = v.clamped;
            m.held_mask = v.held;
        }
        m.ticks = out.tick + 1;
        m.command = std::array::from_fn(|i| out.command[i] as f32);
        m.link_errors = self.link.errors.load(Ordering::Relaxed);
        m.link_sent = self.link.sent.load(Ordering::Relaxed);
        m.link_state = link_state;
        m.log_errors = log_errors;
        let now = monotonic_ns();
        if flags != m.flags || now.saturating_sub(self.last_ns) >= TELEMETRY_PERIOD_NS {
            m.link_frames_hz = self.link_rate.rate_hz(m.link_sent, now);
            m.flags = flags;
            m.published_ns = now;
            self.last_ns = now;
            let _ = tx.send(*m);
        }
    }
}
