//! The one tick loop, generic over its clock and its input: the live service, replay, the
//! bench and the tests all run [`run`].
//!
//! Ticks fall on absolute deadlines `start + k * period` of a monotonic clock, so lateness
//! never accumulates into drift. [`MonotonicClock`] sleeps with `clock_nanosleep(TIMER_ABSTIME)`
//! (1 ns timer slack, so the default 50 us slack does not round the sleep up) until `spin`
//! before the deadline and then spins on the clock. What was chosen, from the measurements
//! (BENCHMARKS.md, "Actuator tick jitter"): under SCHED_FIFO ([`set_realtime`]) a 100 us spin
//! takes the wake-up latency off the tick (p99 lateness below 1 us on a quiet machine); at
//! normal priority the spin is 0, because spinning there makes the scheduler delay the thread
//! more, not less (p99 of milliseconds instead of hundreds of microseconds).
//! A tick more than a whole period late is not caught up with a burst: the missed deadlines are
//! skipped (and counted), and every tick moves by the nominal `dt` (a late tick moves less far
//! in real time, never further).

use std::time::Duration;

use crate::envelope::{Envelope, Event, TickOut};
use crate::gate::Verdict;
use crate::link::writer::Sink;
use crate::state::StateFile;

/// A source of time the loop can wait on.
pub trait Clock {
    fn now_ns(&mut self) -> u64;
    /// Returns once the clock has reached `deadline_ns`; returns the time it woke at.
    fn wait_until(&mut self, deadline_ns: u64) -> u64;
}

/// CLOCK_MONOTONIC: sleep to just before the deadline, then spin.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    pub spin_ns: u64,
}

impl MonotonicClock {
    pub fn new(spin: Duration) -> MonotonicClock {
        // SAFETY: prctl(PR_SET_TIMERSLACK) only changes this thread's timer slack.
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
        MonotonicClock {
            spin_ns: spin.as_nanos() as u64,
        }
    }
}

/// Puts the calling thread under SCHED_FIFO at `priority` (1..=99): ordinary processes (a
/// compile, a browser) then cannot delay a tick, only the kernel and higher real-time threads
/// can. Threads it spawns afterwards inherit the policy. Needs root, CAP_SYS_NICE or an rtprio
/// limit; the caller decides whether failing is fatal.
pub fn set_realtime(priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 = the calling thread; `param` is a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Sleeps until the absolute CLOCK_MONOTONIC time `t_ns`.
pub fn sleep_until_abs(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: a valid timespec; a signal interrupts with EINTR and the caller re-checks.
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        )
    };
}

impl Clock for MonotonicClock {
    fn now_ns(&mut self) -> u64 {
        x2c_shared::time::monotonic_ns()
    }

    fn wait_until(&mut self, deadline_ns: u64) -> u64 {
        let wake = deadline_ns.saturating_sub(self.spin_ns);
        loop {
            let now = self.now_ns();
            if now >= deadline_ns {
                return now;
            }
            if now < wake {
                sleep_until_abs(wake);
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

/// A clock that jumps to each deadline: replay and tests run as fast as the CPU allows.
#[derive(Debug, Clone, Copy, Default)]
pub struct VirtualClock {
    pub now_ns: u64,
}

impl Clock for VirtualClock {
    fn now_ns(&mut self) -> u64 {
        self.now_ns
    }
    fn wait_until(&mut self, deadline_ns: u64) -> u64 {
        self.now_ns = self.now_ns.max(deadline_ns);
        self.now_ns
    }
}

/// A virtual clock that jumps to each deadline, and past the ones the live loop skipped: after
/// the tick before a skip it reads just past the deadline after it, so the tick loop skips
/// exactly as many deadlines as it did live (`ticker::run`'s rule: more than a period late).
#[derive(Debug)]
pub struct SkipClock {
    now_ns: u64,
    /// The deadline before each skip -> the deadline after it.
    skips: std::collections::HashMap<u64, u64>,
}

impl SkipClock {
    pub fn new(start_ns: u64, skips: std::collections::HashMap<u64, u64>) -> SkipClock {
        SkipClock {
            now_ns: start_ns,
            skips,
        }
    }
}

impl Clock for SkipClock {
    fn now_ns(&mut self) -> u64 {
        if let Some(&after) = self.skips.get(&self.now_ns) {
            self.now_ns = after + 1;
        }
        self.now_ns
    }
    fn wait_until(&mut self, deadline_ns: u64) -> u64 {
        self.now_ns = self.now_ns.max(deadline_ns);
        self.now_ns
    }
}

/// What the loop should do after a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// Ease to neutral (stop sequence), then end.
    Stop,
    /// End now, no stop sequence (replay reached its last input).
    Finish,
}

/// Input and per-tick duties of one kind of run (live bus, replay file, bench, test).
pub trait Io {
    /// Called before each deadline with the time the loop can spend waiting for input (live:
    /// on the bus's event, stamping arrivals); `until_ns` is already past for a virtual clock.
    fn idle(&mut self, _until_ns: u64) {}
    /// Appends the events that have arrived by `now_ns`, in arrival order.
    fn take(&mut self, now_ns: u64, out: &mut Vec<Event>);
    /// After each tick: the tick and what happened to each event it consumed.
    fn after_tick(
        &mut self,
        env: &Envelope,
        out: &TickOut,
        consumed: &[(Event, Option<Verdict>)],
    ) -> Flow;
}

/// How the loop runs.
#[derive(Debug, Clone, Copy)]
pub struct LoopConfig {
    pub rate_hz: f64,
    /// First deadline (loop clock); `None` = now.
    pub start_ns: Option<u64>,
    /// Longest stop sequence before the loop ends anyway.
    pub stop_ease_ns: u64,
    /// Live input waits until this long before a deadline (then the clock's own wait).
    pub idle_margin_ns: u64,
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct LoopReport {
    pub ticks: u64,
    /// Deadlines skipped because a tick was more than a period late.
    pub missed: u64,
    /// The stop sequence reached neutral (false: it timed out, was e-stopped or not run).
    pub reached_neutral: bool,
    pub last: Option<TickOut>,
}

/// Runs ticks until `io` says stop or finish. Every tick goes to every sink (a frame per tick,
/// changed or not: it is the robot's heartbeat) and to the state file.
pub fn run<C: Clock, I: Io>(
    env: &mut Envelope,
    clock: &mut C,
    io: &mut I,
    sinks: &mut [Sink],
    mut state: Option<&mut StateFile>,
    cfg: LoopConfig,
) -> LoopReport {
    let period_ns = (1e9 / cfg.rate_hz).round() as u64;
    let start = cfg.start_ns.unwrap_or_else(|| clock.now_ns());
    let mut report = LoopReport::default();
    let mut k: u64 = 0;
    let mut events = Vec::with_capacity(64);
    let mut consumed = Vec::with_capacity(64);
    let mut stop_deadline: Option<u64> = None;
    loop {
        let deadline = start + k * period_ns;
        io.idle(deadline.saturating_sub(cfg.idle_margin_ns));
        let woke = clock.wait_until(deadline);
        events.clear();
        io.take(woke, &mut events);
        consumed.clear();
        for e in &events {
            consumed.push((*e, env.handle(e)));
        }
        let mut out = env.tick(report.ticks, deadline);
        out.woke_ns = woke;
        for s in sinks.iter_mut() {
            s.send(&out);
        }
        if let Some(st) = state.as_deref_mut() {
            st.record(&out);
        }
        report.ticks += 1;
        report.last = Some(out);
        let flow = io.after_tick(env, &out, &consumed);
        if let Some(until) = stop_deadline {
            if env.at_neutral() || env.estopped() || deadline >= until {
                report.reached_neutral = env.at_neutral();
                return report;
            }
        } else {
            match flow {
                Flow::Continue => {}
                Flow::Finish => return report,
                Flow::Stop => {
                    env.begin_stop();
                    stop_deadline = Some(deadline + cfg.stop_ease_ns);
                }
            }
        }
        // Next deadline; skip the ones already past (no catch-up burst).
        k += 1;
        let now = clock.now_ns();
        let next = start + k * period_ns;
        if now > next + period_ns {
            let skip = (now - next) / period_ns;
            report.missed += skip;
            k += skip;
        }
    }
}

#[cfg(test)]
mod skip_tests {
    use super::*;

    #[test]
    fn the_clock_skips_where_the_live_loop_did() {
        // Period 10: after the tick at 30 the live loop skipped 2 deadlines (40, 50): next 60.
        let mut c = SkipClock::new(0, std::collections::HashMap::from([(30, 60)]));
        let period = 10u64;
        let (mut k, mut deadlines) = (0u64, Vec::new());
        while deadlines.len() < 6 {
            let d = k * period;
            c.wait_until(d);
            deadlines.push(d);
            k += 1;
            // ticker::run's skip rule.
            let (now, next) = (c.now_ns(), k * period);
            if now > next + period {
                k += (now - next) / period;
            }
        }
        assert_eq!(deadlines, vec![0, 10, 20, 30, 60, 70]);
    }
}
