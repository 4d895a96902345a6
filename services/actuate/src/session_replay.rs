//! `x2c-actuate --replay SESSION.mcap`: a recorded session's control vectors run through the
//! envelope again, offline, on the recorded tick schedule - so a profile or envelope change can
//! be judged on exactly what the robot got, and a recorded run reproduced tick for tick.
//!
//! It reads two channels only: the vectors (`/regress/controls`: values, validity, capture
//! stamps) and what each tick took (`/actuate/arrivals`: which tick took each vector and when
//! the actuator received it, e-stops, resets, skipped deadlines). Not the ticks themselves:
//! the commands are what the replay computes. Each vector enters the loop at the deadline of
//! the tick that took it, with its recorded arrival time, so the envelope sees what it saw
//! live; the loop starts at the recorded first deadline and skips the deadlines the live loop
//! skipped (`ticker::SkipClock`). The start state is neutral (a cold start) unless `--state` says
//! otherwise, as the live actuator's first run is.
//!
//! Limits, said where they apply: one actuator process (the first in the file; a swap's
//! replacement is left out, counted); a recording that attached after the actuator's first
//! tick starts from neutral at the first recorded tick; ticks run until the last arrival plus
//! `tail_ns` (the ease to neutral after the input stopped).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Result};
use x2c_session::encode::{arrival_of, control_of};
use x2c_session::{SessionFile, Topic};
use x2c_shared::frame_id::FrameId;
use x2c_shared::msg::{
    ArrivalMsg, ControlMsg, ARRIVAL_ESTOP, ARRIVAL_RESET, ARRIVAL_SKIP, ARRIVAL_START,
    ARRIVAL_VECTOR,
};

use crate::envelope::Event;
use crate::gate::Sample;

/// A session's input to the envelope, on the recorded schedule.
#[derive(Debug, Default)]
pub struct SessionInput {
    /// Events at the deadline of the tick that took them, in the order it took them.
    pub events: Vec<(u64, Event)>,
    /// The live loop's first deadline.
    pub start_ns: u64,
    pub period_ns: u64,
    /// The last deadline the replay runs to (the last arrival plus the tail).
    pub end_ns: u64,
    /// The deadline before each skip -> the deadline after it.
    pub skips: HashMap<u64, u64>,
    /// The recording saw the actuator's first tick (else the replay starts from neutral where
    /// the actuator had been running already).
    pub saw_start: bool,
    pub vectors: u64,
    /// Arrivals whose vector is not in the file (the recorder lost it): left out.
    pub missing_vectors: u64,
    /// Arrivals of other actuator processes (a swap's replacement): left out.
    pub other_actuators: u64,
    /// Why reading stopped early (a file cut short), if it did.
    pub cut: Option<String>,
    pub pid: u32,
}

/// Reads `path`'s vectors and arrivals into [`SessionInput`].
pub fn load(path: &Path, tail_ns: u64) -> Result<SessionInput> {
    let file = SessionFile::open(path)?;
    let only = [Topic::Controls.name(), Topic::Arrivals.name()];
    let read = file.messages(Some(&only))?;
    let mut vectors: HashMap<FrameId, ControlMsg> = HashMap::new();
    let mut arrivals: Vec<ArrivalMsg> = Vec::new();
    for m in &read.messages {
        let Ok(v) = serde_json::from_slice::<serde_json::Value>(&m.data) else {
            continue;
        };
        if m.topic == only[0] {
            if let Some(c) = control_of(&v) {
                vectors.insert(c.id(), c);
            }
        } else if let Some(a) = arrival_of(&v) {
            arrivals.push(a);
        }
    }
    let Some(first) = arrivals.first().copied() else {
        bail!(
            "{}: no /actuate/arrivals channel (recorded by an x2c without it, or on a host without the actuator): nothing to replay",
            path.display()
        );
    };
    let mut s = SessionInput {
        start_ns: first.first_t_ns,
        period_ns: first.period_ns.max(1),
        pid: first.pid,
        cut: read.cut,
        ..SessionInput::default()
    };
    let mut last_t = first.t_ns;
    for a in arrivals {
        if a.pid != s.pid {
            s.other_actuators += 1;
            continue;
        }
        last_t = last_t.max(a.t_ns);
        match a.kind {
            ARRIVAL_VECTOR => match vectors.get(&FrameId::new(a.stream_id, a.seq)) {
                Some(c) => {
                    s.vectors += 1;
                    s.events.push((
                        a.t_ns,
                        Event::Sample(Sample {
                            arrival_ns: a.recv_ns,
                            capture_ns: a.capture_ns,
                            values: std::array::from_fn(|i| f64::from(c.values[i])),
                            valid_mask: c.valid_mask,
                        }),
                    ));
                }
                None => s.missing_vectors += 1,
            },
            ARRIVAL_START => s.saw_start = true,
            ARRIVAL_ESTOP => s.events.push((a.t_ns, Event::EStop)),
            ARRIVAL_RESET => s.events.push((a.t_ns, Event::Reset)),
            ARRIVAL_SKIP => {
                let before = a.t_ns.saturating_sub((a.skipped + 1) * s.period_ns);
                s.skips.insert(before, a.t_ns);
            }
            _ => {}
        }
    }
    // Stable: within a tick the envelope's own order stays.
    s.events.sort_by_key(|e| e.0);
    s.end_ns = last_t + tail_ns;
    Ok(s)
}
