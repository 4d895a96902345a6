//! Property tests of the safety envelope, through the same tick loop the live service runs
//! (virtual clock): whatever the input - NaN, inf, 1e30, jumps, gaps, time stamps going
//! backwards or into the future, missing controls - every command is finite, inside the
//! safety range, moves at most max_velocity * dt per tick, changes speed by at most
//! max_acceleration * dt per tick, and rests at neutral within a bounded time after the input
//! stops.

use proptest::prelude::*;
use x2c_actuate::envelope::{Envelope, EnvelopeConfig, Event, StartState, TickOut};
use x2c_actuate::gate::{InputRules, Sample};
use x2c_actuate::limiter::{braking_speed, Axis};
use x2c_actuate::profile::Profile;
use x2c_actuate::replay::ScriptIo;
use x2c_actuate::ticker::{self, LoopConfig, VirtualClock};
use x2c_shared::NUM_CONTROLS;

const MS: u64 = 1_000_000;
/// Loop clock origin: leaves room for stamps "from before the start".
const T0: u64 = 10_000 * MS;

#[derive(Debug, Clone)]
enum Stamp {
    /// Captured `age` ms before arrival.
    Fresh(u64),
    /// Captured long ago (a slow pipeline).
    Old(u64),
    /// Captured in the future.
    Future(u64),
    /// Captured before the previous sample.
    Backwards(u64),
}

#[derive(Debug, Clone)]
struct Step {
    gap_ms: u64,
    stamp: Stamp,
    values: Vec<Option<f64>>,
}

fn value() -> impl Strategy<Value = Option<f64>> {
    prop_oneof![
        6 => (-3.0f64..3.0).prop_map(Some),
        2 => Just(None),
        2 => prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(1e30),
            Just(-1e30),
            Just(f64::MAX),
            Just(-f64::MIN_POSITIVE),
        ]
        .prop_map(Some),
    ]
}

fn step() -> impl Strategy<Value = Step> {
    let gap = prop_oneof![10 => 0u64..50, 2 => 50u64..700, 1 => 700u64..3000];
    let stamp = prop_oneof![
        8 => (0u64..40).prop_map(Stamp::Fresh),
        1 => (0u64..3000).prop_map(Stamp::Old),
        1 => (1u64..5000).prop_map(Stamp::Future),
        1 => (1u64..1000).prop_map(Stamp::Backwards),
    ];
    (gap, stamp, prop::collection::vec(value(), NUM_CONTROLS)).prop_map(
        |(gap_ms, stamp, values)| Step {
            gap_ms,
            stamp,
            values,
        },
    )
}

/// Events at their arrival times, plus the arrival of the last one.
fn script(steps: &[Step]) -> (Vec<(u64, Event)>, u64) {
    let mut t = T0;
    let mut last_capture = T0;
    let mut events = Vec::new();
    for s in steps {
        t += s.gap_ms * MS;
        let capture = match s.stamp {
            Stamp::Fresh(a) | Stamp::Old(a) => t - a * MS,
            Stamp::Future(f) => t + f * MS,
            Stamp::Backwards(b) => last_capture.saturating_sub(b * MS),
        };
        last_capture = capture;
        let mut values = [0.0; NUM_CONTROLS];
        let mut mask = 0;
        for (i, v) in s.values.iter().enumerate() {
            if let Some(v) = v {
                values[i] = *v;
                mask |= 1 << i;
            }
        }
        events.push((
            t,
            Event::Sample(Sample {
                arrival_ns: t,
                capture_ns: capture,
                values,
                valid_mask: mask,
            }),
        ));
    }
    (events, t)
}

/// Longest time (s) from any reachable state to rest at neutral: stop, accelerate, cross the
/// whole range at full speed, brake, plus a few ticks of rounding.
fn settle_bound_s(p: &Profile, dt: f64) -> f64 {
    p.limits
        .iter()
        .map(|l| {
            3.0 * l.max_velocity / l.max_acceleration
                + (l.safe_max - l.safe_min) / l.max_velocity
                + 5.0 * dt
        })
        .fold(0.0, f64::max)
}

fn run(
    p: &Profile,
    rate_hz: f64,
    start: StartState,
    events: Vec<(u64, Event)>,
    end_ns: u64,
) -> Vec<TickOut> {
    run_smoothed(p, rate_hz, 0.0, start, events, end_ns)
}

fn run_smoothed(
    p: &Profile,
    rate_hz: f64,
    smoothing_ms: f64,
    start: StartState,
    events: Vec<(u64, Event)>,
    end_ns: u64,
) -> Vec<TickOut> {
    let cfg = EnvelopeConfig {
        rate_hz,
        input: InputRules::default(),
        smoothing_ms,
    };
    let mut env = Envelope::new(p.clone(), cfg, start);
    let mut io = ScriptIo::new(events, end_ns, true);
    let mut clock = VirtualClock { now_ns: T0 };
    ticker::run(
        &mut env,
        &mut clock,
        &mut io,
        &mut [],
        None,
        LoopConfig {
            rate_hz,
            start_ns: Some(T0),
            stop_ease_ns: 0,
            idle_margin_ns: 0,
        },
    );
    io.ticks.unwrap_or_default()
}

/// Checks range, speed and acceleration of every tick; returns the first violation.
fn check_motion(p: &Profile, dt: f64, start: &StartState, ticks: &[TickOut]) -> Result<(), String> {
    let mut prev_pos: [f64; NUM_CONTROLS] = std::array::from_fn(|i| start.axes[i].pos);
    let mut prev_step: [f64; NUM_CONTROLS] = std::array::from_fn(|i| start.axes[i].vel * dt);
    for t in ticks {
        for (i, l) in p.limits.iter().enumerate() {
            let x = t.command[i];
            if !x.is_finite() || x < l.safe_min || x > l.safe_max {
                return Err(format!(
                    "tick {} {}: {x} outside {}..{}",
                    t.tick, l.name, l.safe_min, l.safe_max
                ));
            }
            let step = x - prev_pos[i];
            let vmax = l.max_velocity * dt * (1.0 + 1e-9) + 1e-12;
            if step.abs() > vmax {
                return Err(format!("tick {} {}: moved {step} > {vmax}", t.tick, l.name));
            }
            let amax = l.max_acceleration * dt * dt * (1.0 + 1e-6) + 1e-12;
            if (step - prev_step[i]).abs() > amax {
                return Err(format!(
                    "tick {} {}: step changed {} -> {step} (> {amax})",
                    t.tick, l.name, prev_step[i]
                ));
            }
            prev_pos[i] = x;
            prev_step[i] = step;
        }
    }
    Ok(())
}

/// A resumed state the envelope could have left: inside the range, and no faster towards an
/// edge than it can brake.
fn resumed_state(p: &Profile, dt: f64) -> impl Strategy<Value = StartState> {
    let p = p.clone();
    prop::collection::vec((0.0f64..=1.0, -1.0f64..=1.0), NUM_CONTROLS).prop_map(move |r| {
        let axes = std::array::from_fn(|i| {
            let l = &p.limits[i];
            let pos = l.safe_min + r[i].0 * (l.safe_max - l.safe_min);
            let room = if r[i].1 >= 0.0 {
                l.safe_max - pos
            } else {
                pos - l.safe_min
            };
            let vmax = braking_speed(room, l.max_acceleration, dt).min(l.max_velocity);
            Axis {
                pos,
                vel: r[i].1 * vmax,
            }
        });
        StartState { axes, estop: false }
    })
}

fn rate() -> impl Strategy<Value = f64> {
    prop_oneof![Just(10.0), Just(50.0), Just(100.0), Just(500.0)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn any_input_gives_safe_smooth_commands_and_rest_at_neutral(
        (rate_hz, seed_state) in rate().prop_flat_map(|r| (Just(r), resumed_state(&Profile::default_profile(), 1.0 / r))),
        steps in prop::collection::vec(step(), 1..80),
        resume in any::<bool>(),
        smoothing_ms in prop_oneof![3 => Just(0.0), 1 => Just(40.0)],
    ) {
        let p = Profile::default_profile();
        let dt = 1.0 / rate_hz;
        // A cold start, or a restart from a state a previous run could have persisted.
        let start = if resume { seed_state } else { StartState::neutral(&p) };
        let (events, last_ns) = script(&steps);
        let stale_s = InputRules::default().stale_timeout_ns as f64 / 1e9;
        // Smoothing approaches neutral exponentially: 25 time constants take it below 1e-10.
        let settle_s = settle_bound_s(&p, dt) + 25.0 * smoothing_ms / 1000.0;
        let end_ns = last_ns + ((stale_s + settle_s + 0.5) * 1e9) as u64;
        let ticks = run_smoothed(&p, rate_hz, smoothing_ms, start, events, end_ns);
        prop_assert!(!ticks.is_empty());
        prop_assert!(ticks.last().unwrap().t_ns >= end_ns);
        if let Err(e) = check_motion(&p, dt, &start, &ticks) {
            prop_assert!(false, "{}", e);
        }
        // Rest at neutral within the bound after the last input arrived.
        let rest_from = last_ns + ((stale_s + settle_s + 2.0 * dt) * 1e9) as u64;
        let neutral = p.neutral();
        for t in ticks.iter().filter(|t| t.t_ns >= rest_from) {
            for ((x, n), l) in t.command.iter().zip(&neutral).zip(&p.limits) {
                prop_assert!(
                    (x - n).abs() < 1e-9,
                    "tick {} ({:.3} s after the last input) {}: {} not neutral {}",
                    t.tick, (t.t_ns - last_ns) as f64 / 1e9, l.name, x, n
                );
            }
        }
    }

    #[test]
    fn a_latched_estop_holds_whatever_follows(
        steps in prop::collection::vec(step(), 2..60),
        at in 0usize..60,
    ) {
        let p = Profile::default_profile();
        let (mut events, last_ns) = script(&steps);
        let at = at % events.len();
        let t_estop = events[at].0;
        events.insert(at, (t_estop, Event::EStop));
        let ticks = run(&p, 50.0, StartState::neutral(&p), events, last_ns + 2_000 * MS);
        let first = ticks.iter().position(|t| t.t_ns >= t_estop).unwrap();
        let held = ticks[first].command;
        for t in &ticks[first..] {
            prop_assert!(t.estop());
            prop_assert_eq!(t.command, held);
            prop_assert!(t.velocity.iter().all(|&v| v == 0.0));
        }
    }

    #[test]
    fn constraints_hold_on_every_tick(
        rate_hz in rate(),
        steps in prop::collection::vec(step(), 1..60),
    ) {
        let text = format!(
            "{}\n[[constraints]]\nname = \"open-jaw-no-grin\"\nterms = {{ \"Jaw Pitch\" = -1.0, \"Lip Corner Raise Left\" = 1.0, \"Lip Corner Raise Right\" = 1.0 }}\nmax = 0.2\n",
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/profiles/ameca.toml")).unwrap()
        );
        let p = Profile::parse(&text, "test").unwrap();
        let (events, last_ns) = script(&steps);
        let ticks = run(&p, rate_hz, StartState::neutral(&p), events, last_ns + 1_000 * MS);
        for t in &ticks {
            prop_assert!(p.constraints[0].excess(&t.command) <= 1e-9, "tick {}: {:?}", t.tick, t.command);
            for (i, l) in p.limits.iter().enumerate() {
                prop_assert!(t.command[i] >= l.safe_min && t.command[i] <= l.safe_max);
            }
        }
    }
}

#[test]
fn the_motion_check_catches_a_jump() {
    // The checker itself must be able to fail: a tick that teleports is reported.
    let p = Profile::default_profile();
    let start = StartState::neutral(&p);
    let mut t = TickOut {
        tick: 0,
        t_ns: 0,
        woke_ns: 0,
        command: p.neutral(),
        velocity: [0.0; NUM_CONTROLS],
        flags: 0,
    };
    assert!(check_motion(&p, 0.02, &start, &[t]).is_ok());
    t.command[0] += 0.2;
    assert!(check_motion(&p, 0.02, &start, &[t])
        .unwrap_err()
        .contains("moved"));
    t.command[0] = p.neutral()[0] + p.limits[0].max_acceleration * 0.02 * 0.02 * 1.5;
    assert!(check_motion(&p, 0.02, &start, &[t])
        .unwrap_err()
        .contains("step changed"));
}

#[test]
fn a_clean_trajectory_follows_the_input() {
    // Not only safe but useful: steady valid input is reached exactly.
    let p = Profile::default_profile();
    let jp = x2c_shared::schema::index_of("Jaw Pitch").unwrap();
    let mut values = p.neutral();
    values[jp] = 0.3;
    let events: Vec<(u64, Event)> = (0..100)
        .map(|k| {
            let t = T0 + k * 20 * MS;
            (
                t,
                Event::Sample(Sample {
                    arrival_ns: t,
                    capture_ns: t,
                    values,
                    valid_mask: x2c_shared::msg::ALL_VALID,
                }),
            )
        })
        .collect();
    let ticks = run(&p, 50.0, StartState::neutral(&p), events, T0 + 1990 * MS);
    assert!(check_motion(&p, 0.02, &StartState::neutral(&p), &ticks).is_ok());
    assert_eq!(ticks.last().unwrap().command[jp], 0.3);
}
