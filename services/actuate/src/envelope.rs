//! The safety envelope: one tick of the actuator, the only code that decides a command.
//!
//! Per tick: e-stop first (a latched e-stop holds the current command, velocity zero, and wins
//! over everything), then the input's targets (neutral when stale or stopping), optional
//! smoothing, the cross-control constraints, and the per-control motion limits
//! ([`crate::limiter`]). The live service, replay, the bench and the tests all drive this
//! through the same loop ([`crate::ticker`]).

use x2c_shared::NUM_CONTROLS;

use crate::gate::{Gate, InputRules, Sample, Verdict};
use crate::limiter::{self, Axis};
use crate::profile::Profile;

/// Frame flag: a latched e-stop holds the command.
pub const FLAG_ESTOP: u8 = 0x01;
/// Frame flag: input is stale; easing to neutral.
pub const FLAG_STALE: u8 = 0x02;
/// Frame flag: the stop sequence is easing to neutral; the link closes next.
pub const FLAG_STOPPING: u8 = 0x04;

/// Tunables of the envelope besides the profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeConfig {
    pub rate_hz: f64,
    pub input: InputRules,
    /// First-order smoothing time constant of the targets (0 = off).
    pub smoothing_ms: f64,
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        EnvelopeConfig {
            rate_hz: 50.0,
            input: InputRules::default(),
            smoothing_ms: 0.0,
        }
    }
}

/// Where the envelope starts: the persisted state of a previous run, or neutral.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartState {
    pub axes: [Axis; NUM_CONTROLS],
    pub estop: bool,
}

impl StartState {
    pub fn neutral(profile: &Profile) -> StartState {
        let n = profile.neutral();
        StartState {
            axes: std::array::from_fn(|i| Axis {
                pos: n[i],
                vel: 0.0,
            }),
            estop: false,
        }
    }
}

/// Something the loop feeds the envelope between ticks.
// A sample is the common case and a few hundred bytes; boxing it would allocate per vector.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    Sample(Sample),
    /// Latch the e-stop.
    EStop,
    /// Clear a latched e-stop.
    Reset,
}

/// What one tick commands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOut {
    /// Tick number since the loop started (the frame sequence number).
    pub tick: u64,
    /// The tick's deadline (loop clock).
    pub t_ns: u64,
    /// When the loop actually woke for it (live clock; equal to `t_ns` on a virtual clock).
    pub woke_ns: u64,
    /// Canonical order, inside the safety ranges.
    pub command: [f64; NUM_CONTROLS],
    /// units/s, canonical order.
    pub velocity: [f64; NUM_CONTROLS],
    /// `FLAG_*` bits.
    pub flags: u8,
}

impl TickOut {
    pub fn estop(&self) -> bool {
        self.flags & FLAG_ESTOP != 0
    }
}

/// The envelope's state.
#[derive(Debug, Clone)]
pub struct Envelope {
    profile: Profile,
    dt_s: f64,
    smoothing_alpha: f64,
    gate: Gate,
    axes: [Axis; NUM_CONTROLS],
    smoothed: Option<[f64; NUM_CONTROLS]>,
    feasible_target: [f64; NUM_CONTROLS],
    estop: bool,
    stopping: bool,
    /// Taking over from another actuator (`x2c swap actuate`): per control, the range it may
    /// still occupy while easing into this profile's safety range, `(lo, hi)` in units. It
    /// starts at the handed-over command where that lies outside and only ever shrinks
    /// towards the safety range; `None` once every control is inside.
    ease: Option<[(f64, f64); NUM_CONTROLS]>,
}

impl Envelope {
    pub fn new(profile: Profile, cfg: EnvelopeConfig, start: StartState) -> Envelope {
        let dt_s = 1.0 / cfg.rate_hz;
        let smoothing_alpha = if cfg.smoothing_ms > 0.0 {
            1.0 - (-dt_s * 1000.0 / cfg.smoothing_ms).exp()
        } else {
            1.0
        };
        let mut axes = start.axes;
        for (a, l) in axes.iter_mut().zip(&profile.limits) {
            // A state from another profile or a corrupt file never leaves the safety range.
            a.pos = if a.pos.is_finite() {
                a.pos.clamp(l.safe_min, l.safe_max)
            } else {
                l.neutral
            };
            a.vel = if a.vel.is_finite() {
                a.vel.clamp(-l.max_velocity, l.max_velocity)
            } else {
                0.0
            };
        }
        Envelope {
            gate: Gate::new(&profile, cfg.input),
            feasible_target: profile.neutral(),
            profile,
            dt_s,
            smoothing_alpha,
            axes,
            smoothed: None,
            estop: start.estop,
            stopping: false,
            ease: None,
        }
    }

    /// An envelope that continues from another actuator's last command (a live swap): unlike
    /// [`Envelope::new`], a command outside this profile's safety range (the old profile was
    /// wider) is not clamped - that would be a jump - but moved into it within this profile's
    /// velocity and acceleration limits. Velocities above this profile's limit are cut to it.
    pub fn taking_over(profile: Profile, cfg: EnvelopeConfig, start: StartState) -> Envelope {
        let mut band = [(0.0, 0.0); NUM_CONTROLS];
        let mut outside = false;
        for ((b, a), l) in band.iter_mut().zip(&start.axes).zip(&profile.limits) {
            let pos = if a.pos.is_finite() {
                // Never beyond the legal range, whatever the old profile allowed.
                a.pos.clamp(l.legal_min, l.legal_max)
            } else {
                l.neutral
            };
            *b = (pos.min(l.safe_min), pos.max(l.safe_max));
            outside |= pos < l.safe_min || pos > l.safe_max;
        }
        let mut env = Envelope::new(profile, cfg, start);
        if outside {
            for ((a, b), s) in env.axes.iter_mut().zip(&band).zip(&start.axes) {
                if s.pos.is_finite() {
                    a.pos = s.pos.clamp(b.0, b.1);
                }
            }
            env.ease = Some(band);
        }
        env
    }

    /// True while a taken-over command is still easing into this profile's safety range.
    pub fn easing_in(&self) -> bool {
        self.ease.is_some()
    }

    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// Seconds per tick.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    pub fn estopped(&self) -> bool {
        self.estop
    }

    /// Feeds one event; a sample's verdict says what was held, clamped or rejected.
    pub fn handle(&mut self, e: &Event) -> Option<Verdict> {
        match e {
            Event::Sample(s) => Some(self.gate.offer(s)),
            Event::EStop => {
                self.estop = true;
                None
            }
            Event::Reset => {
                self.estop = false;
                None
            }
        }
    }

    /// From now on the target is neutral (the stop sequence).
    pub fn begin_stop(&mut self) {
        self.stopping = true;
    }

    /// True when every control rests at neutral.
    pub fn at_neutral(&self) -> bool {
        self.axes
            .iter()
            .zip(&self.profile.limits)
            .all(|(a, l)| a.pos == l.neutral && a.vel == 0.0)
    }

    /// Computes the command of the tick due at `t_ns`.
    pub fn tick(&mut self, tick: u64, t_ns: u64) -> TickOut {
        let mut flags = 0;
        if self.estop {
            for a in &mut self.axes {
                *a = limiter::hold(*a);
            }
            // Whatever happens after a reset starts from here, not from an old smoothing state.
            self.smoothed = None;
            flags |= FLAG_ESTOP;
        } else {
            if self.stopping {
                flags |= FLAG_STOPPING;
            }
            let stale = self.gate.is_stale(t_ns);
            if stale {
                flags |= FLAG_STALE;
                self.gate.reset_to_neutral();
            }
            let raw = if self.stopping {
                self.profile.neutral()
            } else {
                *self.gate.targets()
            };
            let target = self.smooth(raw);
            let target = self.constrain_target(target);
            let prev = self.axes;
            match &mut self.ease {
                None => {
                    for (i, a) in self.axes.iter_mut().enumerate() {
                        *a = limiter::step(*a, target[i], &self.profile.limits[i], self.dt_s);
                    }
                }
                Some(band) => {
                    let mut inside = true;
                    for (i, a) in self.axes.iter_mut().enumerate() {
                        let l = &self.profile.limits[i];
                        // The limiter, with the safety range widened to where the axis still
                        // is; the target stays inside the real range, so the axis moves in.
                        let widened = crate::profile::Limits {
                            safe_min: band[i].0,
                            safe_max: band[i].1,
                            ..l.clone()
                        };
                        *a = limiter::step(
                            *a,
                            target[i].clamp(l.safe_min, l.safe_max),
                            &widened,
                            self.dt_s,
                        );
                        band[i] = (
                            band[i].0.max(a.pos.min(l.safe_min)),
                            band[i].1.min(a.pos.max(l.safe_max)),
                        );
                        inside &= band[i] == (l.safe_min, l.safe_max);
                    }
                    if inside {
                        self.ease = None;
                    }
                }
            }
            self.constrain_step(&prev);
        }
        TickOut {
            tick,
            t_ns,
            woke_ns: t_ns,
            command: std::array::from_fn(|i| self.axes[i].pos),
            velocity: std::array::from_fn(|i| self.axes[i].vel),
            flags,
        }
    }

    fn smooth(&mut self, raw: [f64; NUM_CONTROLS]) -> [f64; NUM_CONTROLS] {
        if self.smoothing_alpha >= 1.0 {
            return raw;
        }
        let s = self
            .smoothed
            .get_or_insert_with(|| std::array::from_fn(|i| self.axes[i].pos));
        for i in 0..NUM_CONTROLS {
            s[i] += self.smoothing_alpha * (raw[i] - s[i]);
        }
        *s
    }

    /// Moves a target into the set the constraints allow (alternating projections onto each
    /// violated half-space and the safety box). If that does not converge, the last feasible
    /// target stays.
    fn constrain_target(&mut self, mut x: [f64; NUM_CONTROLS]) -> [f64; NUM_CONTROLS] {
        let cs = &self.profile.constraints;
        if cs.is_empty() {
            return x;
        }
        for _ in 0..64 {
            let mut moved = false;
            for c in cs {
                let ex = c.excess(&x);
                if ex > 0.0 {
                    let norm2: f64 = c.terms.iter().map(|&(_, w)| w * w).sum();
                    // A little past the boundary, so the box clamp rarely undoes it.
                    let k = ex * (1.0 + 1e-9) / norm2;
                    for &(i, w) in &c.terms {
                        let l = &self.profile.limits[i];
                        x[i] = (x[i] - k * w).clamp(l.safe_min, l.safe_max);
                    }
                    moved = true;
                }
            }
            if !moved {
                self.feasible_target = x;
                return x;
            }
        }
        if cs.iter().all(|c| c.excess(&x) <= 0.0) {
            self.feasible_target = x;
        }
        self.feasible_target
    }

    /// The per-control limiter moves controls independently, so the path between two allowed
    /// poses can cross a constraint; if this tick's step would, it is shortened to stay
    /// inside (this can brake harder than the acceleration limit; the constraint wins).
    fn constrain_step(&mut self, prev: &[Axis; NUM_CONTROLS]) {
        let cs = &self.profile.constraints;
        if cs.is_empty() {
            return;
        }
        let p: [f64; NUM_CONTROLS] = std::array::from_fn(|i| prev[i].pos);
        let n: [f64; NUM_CONTROLS] = std::array::from_fn(|i| self.axes[i].pos);
        let mut s: f64 = 1.0;
        for c in cs {
            // Never past the bound, and never further past it than before (a start outside,
            // or rounding a hair over it, must not let the excess grow).
            let (gp, gn) = (c.excess(&p), c.excess(&n));
            let allowed = gp.max(0.0);
            if gn > allowed {
                s = s.min((allowed - gp) / (gn - gp));
            }
        }
        if s < 1.0 {
            let s = (s * (1.0 - 1e-9)).max(0.0);
            for i in 0..NUM_CONTROLS {
                let pos = p[i] + s * (n[i] - p[i]);
                self.axes[i] = Axis {
                    pos,
                    vel: (pos - p[i]) / self.dt_s,
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use x2c_shared::msg::ALL_VALID;
    use x2c_shared::schema::index_of;

    const MS: u64 = 1_000_000;

    fn fresh(values: [f64; NUM_CONTROLS], t_ms: u64) -> Event {
        Event::Sample(Sample {
            arrival_ns: t_ms * MS,
            capture_ns: t_ms * MS,
            values,
            valid_mask: ALL_VALID,
        })
    }

    #[test]
    fn cold_start_is_neutral_and_stays_there_without_input() {
        let p = Profile::default_profile();
        let mut e = Envelope::new(
            p.clone(),
            EnvelopeConfig::default(),
            StartState::neutral(&p),
        );
        for k in 0..10 {
            let out = e.tick(k, k * 20 * MS);
            assert_eq!(out.command, p.neutral());
            assert_eq!(out.flags, FLAG_STALE);
        }
    }

    #[test]
    fn estop_holds_at_once_and_wins_until_reset() {
        let p = Profile::default_profile();
        let jp = index_of("Jaw Pitch").unwrap();
        let mut e = Envelope::new(
            p.clone(),
            EnvelopeConfig::default(),
            StartState::neutral(&p),
        );
        let mut v = p.neutral();
        v[jp] = 0.0;
        let mut last = 0.0;
        for k in 0..5 {
            e.handle(&fresh(v, k * 20));
            last = e.tick(k, k * 20 * MS).command[jp];
        }
        assert!(last < 1.0, "moving");
        e.handle(&Event::EStop);
        for k in 5..50 {
            e.handle(&fresh(v, k * 20));
            let out = e.tick(k, k * 20 * MS);
            assert_eq!(out.command[jp], last, "held");
            assert!(out.estop());
        }
        e.handle(&Event::Reset);
        e.handle(&fresh(v, 50 * 20));
        let out = e.tick(50, 50 * 20 * MS);
        assert!(
            out.command[jp] < last && !out.estop(),
            "moves again after reset"
        );
    }

    #[test]
    fn constraints_hold_on_every_tick() {
        let text = format!(
            "{}\n[[constraints]]\nname = \"jaw-grin\"\nterms = {{ \"Jaw Pitch\" = -1.0, \"Lip Corner Raise Left\" = 1.0 }}\nmax = -0.4\n",
            include_str!("../profiles/ameca.toml")
        );
        // Allowed: LCRL <= JP - 0.4. Neutral: 0.47 <= 1.0 - 0.4.
        let p = Profile::parse(&text, "t").unwrap();
        let (jp, lc) = (
            index_of("Jaw Pitch").unwrap(),
            index_of("Lip Corner Raise Left").unwrap(),
        );
        let mut e = Envelope::new(
            p.clone(),
            EnvelopeConfig::default(),
            StartState::neutral(&p),
        );
        let mut v = p.neutral();
        v[jp] = 0.0;
        v[lc] = 0.8;
        for k in 0..200 {
            e.handle(&fresh(v, k * 20));
            let out = e.tick(k, k * 20 * MS);
            assert!(
                p.constraints[0].excess(&out.command) <= 1e-9,
                "tick {k}: {:?}",
                out.command
            );
        }
    }
    #[test]
    fn taking_over_outside_the_range_eases_in_without_a_jump() {
        let p = Profile::default_profile();
        let hy = index_of("Head Yaw").unwrap();
        let l = p.limits[hy].clone();
        let mut start = StartState::neutral(&p);
        // The old profile allowed more: the handed-over command is past this profile's edge.
        let outside = (l.safe_max + 0.2).min(l.legal_max);
        assert!(outside > l.safe_max);
        start.axes[hy].pos = outside;
        let mut e = Envelope::taking_over(p.clone(), EnvelopeConfig::default(), start);
        assert!(e.easing_in());
        let dt = e.dt_s();
        let mut prev = outside;
        let mut v = p.neutral();
        v[hy] = l.safe_max;
        for k in 0..400 {
            e.handle(&fresh(v, k * 20));
            let out = e.tick(k, k * 20 * MS);
            let x = out.command[hy];
            assert!(
                (x - prev).abs() <= l.max_velocity * dt + 1e-9,
                "tick {k}: step {}",
                x - prev
            );
            assert!(x <= prev + 1e-12, "tick {k}: moved outwards");
            prev = x;
        }
        assert!(!e.easing_in(), "inside after the ease");
        assert!(prev <= l.safe_max && prev >= l.safe_max - 1e-6, "{prev}");
        // `new` clamps instead (a restart, not a handover): that is the jump the above avoids.
        let e2 = Envelope::new(p.clone(), EnvelopeConfig::default(), start);
        assert!(!e2.easing_in());
    }
}
