//! `x2c-actuate --bench-jitter`: tick jitter of the real tick loop against a naive
//! `sleep(period)` loop, idle and under CPU load, in one run.
//!
//! Two numbers per tick: *lateness*, how long after its absolute deadline `start + k*period` a
//! tick started (the naive loop has no deadline, so its lateness is its accumulated drift), and
//! *interval error*, |start of tick k - start of tick k-1 - period|. The tick loop runs the
//! whole envelope on a synthetic input, with a simulated link, exactly as live.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use x2c_shared::schema::controls;
use x2c_shared::time::monotonic_ns;

use crate::envelope::{Envelope, EnvelopeConfig, Event, StartState, TickOut};
use crate::gate::{Sample, Verdict};
use crate::link::writer::Sink;
use crate::link::SimLink;
use crate::profile::Profile;
use crate::ticker::{self, Clock, Flow, Io, LoopConfig, MonotonicClock};

/// Percentiles of one series, microseconds.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Summary {
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

/// The series' percentiles by x2c's one definition (`x2c_shared::stats::percentile_sorted`,
/// nearest rank), as every other benchmark reports them.
pub fn summarize(mut ns: Vec<u64>) -> Summary {
    ns.sort_unstable();
    let at = |p: f64| {
        if ns.is_empty() {
            0.0
        } else {
            x2c_shared::stats::percentile_sorted(&ns, p) as f64 / 1e3
        }
    };
    Summary {
        p50_us: at(50.0),
        p99_us: at(99.0),
        max_us: at(100.0),
    }
}

/// One row of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub loop_kind: String,
    pub rate_hz: f64,
    pub load: String,
    pub ticks: usize,
    pub lateness: Summary,
    pub interval_error: Summary,
    /// Lateness of the last tick (drift of the naive loop).
    pub final_lateness_us: f64,
    /// 1-minute load average when the row finished (what else ran on the machine).
    pub loadavg_1m: f64,
}

fn loadavg_1m() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

fn row(loop_kind: &str, rate_hz: f64, load: &str, deadlines: &[u64], woke: &[u64]) -> Row {
    let period = (1e9 / rate_hz).round() as i64;
    let late: Vec<u64> = deadlines
        .iter()
        .zip(woke)
        .map(|(d, w)| w.saturating_sub(*d))
        .collect();
    let interval: Vec<u64> = woke
        .windows(2)
        .map(|w| ((w[1] as i64 - w[0] as i64) - period).unsigned_abs())
        .collect();
    Row {
        loop_kind: loop_kind.into(),
        rate_hz,
        load: load.into(),
        ticks: woke.len(),
        final_lateness_us: late.last().copied().unwrap_or(0) as f64 / 1e3,
        loadavg_1m: loadavg_1m(),
        lateness: summarize(late),
        interval_error: summarize(interval),
    }
}

/// The naive loop: `sleep(period)` after each tick's work.
fn naive(rate_hz: f64, seconds: f64, env: &mut Envelope) -> (Vec<u64>, Vec<u64>) {
    let period = (1e9 / rate_hz).round() as u64;
    let n = (seconds * rate_hz) as u64;
    let start = monotonic_ns();
    let (mut d, mut w) = (Vec::new(), Vec::new());
    for k in 0..n {
        if k > 0 {
            std::thread::sleep(Duration::from_nanos(period));
        }
        let now = monotonic_ns();
        d.push(start + k * period);
        w.push(now);
        let _ = env.tick(k, now);
    }
    (d, w)
}

/// A synthetic face moving on a slow sine, one sample per tick, no waiting on anything.
struct BenchIo {
    /// Publishes every tick as live does (the "+ tick stream" rows).
    stream: Option<crate::ticks::TickPublisher>,
    n: u64,
    ticks: u64,
    deadlines: Vec<u64>,
    woke: Vec<u64>,
}

impl Io for BenchIo {
    fn take(&mut self, now_ns: u64, out: &mut Vec<Event>) {
        let phase = now_ns as f64 / 1e9;
        let values = std::array::from_fn(|i| {
            let c = &controls()[i];
            c.mean as f64 + c.std as f64 * (phase + i as f64).sin()
        });
        out.push(Event::Sample(Sample {
            arrival_ns: now_ns,
            capture_ns: now_ns,
            values,
            valid_mask: x2c_shared::msg::ALL_VALID,
        }));
    }

    fn after_tick(&mut self, _: &Envelope, out: &TickOut, _: &[(Event, Option<Verdict>)]) -> Flow {
        if let Some(t) = self.stream.as_mut() {
            let followed = crate::ticks::Followed {
                id: x2c_shared::frame_id::FrameId::new(1, out.tick),
                capture_ns: out.t_ns,
            };
            t.publish(out, Some(followed), 1);
        }
        self.deadlines.push(out.t_ns);
        self.woke.push(out.woke_ns);
        self.ticks += 1;
        if self.ticks >= self.n {
            Flow::Finish
        } else {
            Flow::Continue
        }
    }
}

fn tick_loop(
    rate_hz: f64,
    seconds: f64,
    spin: Duration,
    profile: &Profile,
    stream: Option<crate::ticks::TickPublisher>,
) -> (Vec<u64>, Vec<u64>) {
    let cfg = EnvelopeConfig {
        rate_hz,
        ..EnvelopeConfig::default()
    };
    let mut env = Envelope::new(profile.clone(), cfg, StartState::neutral(profile));
    let mut clock = MonotonicClock::new(spin);
    let n = (seconds * rate_hz) as u64;
    let mut io = BenchIo {
        stream,
        n,
        ticks: 0,
        deadlines: Vec::with_capacity(n as usize),
        woke: Vec::with_capacity(n as usize),
    };
    let mut sinks = vec![Sink::inline("sim", Box::new(SimLink::default()))];
    let start = clock.now_ns() + 1_000_000;
    ticker::run(
        &mut env,
        &mut clock,
        &mut io,
        &mut sinks,
        None,
        LoopConfig {
            rate_hz,
            start_ns: Some(start),
            stop_ease_ns: 0,
            idle_margin_ns: 0,
        },
    );
    (io.deadlines, io.woke)
}

/// A bench-only bus with a tick publisher and one reader that never reads.
struct TickStream {
    publisher: crate::ticks::TickPublisher,
    _reader: x2c_shared::bus::Receiver<x2c_shared::msg::TickMsg>,
    _bus: x2c_shared::bus::Bus,
    // Last: it sweeps the bench's own domain once the bus above has dropped (the bench also
    // runs inside a test binary, which never reaches `exit::main`'s sweep).
    _sweep: x2c_shared::bus::sweep::SweepOnDrop,
}

impl TickStream {
    fn open(rate_hz: f64) -> Result<TickStream, x2c_shared::bus::BusError> {
        let domain = format!("bench-jitter-{}", std::process::id());
        let bus = x2c_shared::bus::Bus::open(
            &domain,
            "x2c-bench-jitter",
            x2c_shared::config::DeliveryMode::Realtime,
            Duration::from_millis(10),
        )?;
        Ok(TickStream {
            publisher: crate::ticks::TickPublisher::open(&bus, rate_hz)?,
            _reader: bus.tick_receiver()?,
            _bus: bus,
            _sweep: x2c_shared::bus::sweep::SweepOnDrop(domain),
        })
    }
}

/// CPU hogs at normal priority, one per core, until dropped.
struct Load {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Load {
    fn start(n: usize) -> Load {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..n)
            .map(|k| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    // Integer work plus a 16 MiB buffer walk: keeps the core and the caches busy.
                    let mut buf = vec![k as u64; 2 << 20];
                    let mut x = k as u64 + 1;
                    while !stop.load(Ordering::Relaxed) {
                        for v in buf.iter_mut().step_by(8) {
                            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                            *v ^= x;
                        }
                    }
                    std::hint::black_box(&buf);
                })
            })
            .collect();
        Load { stop, threads }
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub seconds: f64,
    pub rates_hz: Vec<f64>,
    /// "idle", "loaded" or both.
    pub loads: Vec<String>,
    pub load_threads: usize,
    pub spin: Duration,
    /// Also measure the tick loop under SCHED_FIFO at this priority.
    pub rt_priority: Option<i32>,
}

/// Runs every combination; returns the rows in order.
pub fn run(o: &BenchOptions, mut progress: impl FnMut(&Row)) -> Vec<Row> {
    let profile = Profile::default_profile();
    let mut rows = Vec::new();
    for load in &o.loads {
        let _hogs = (load == "loaded").then(|| Load::start(o.load_threads));
        for &rate in &o.rates_hz {
            let mut env = Envelope::new(
                profile.clone(),
                EnvelopeConfig {
                    rate_hz: rate,
                    ..EnvelopeConfig::default()
                },
                StartState::neutral(&profile),
            );
            let (d, w) = naive(rate, o.seconds, &mut env);
            let r = row("naive sleep(period)", rate, load, &d, &w);
            progress(&r);
            rows.push(r);
            let (d, w) = tick_loop(rate, o.seconds, Duration::ZERO, &profile, None);
            let r = row("tick loop, abs sleep", rate, load, &d, &w);
            progress(&r);
            rows.push(r);
            // The same, publishing every tick on the per-tick stream with a reader attached
            // that never reads (the stream overflows safely): what live runs do.
            match TickStream::open(rate) {
                Ok(stream) => {
                    let (d, w) = tick_loop(
                        rate,
                        o.seconds,
                        Duration::ZERO,
                        &profile,
                        Some(stream.publisher),
                    );
                    let r = row("tick loop, abs sleep + tick stream", rate, load, &d, &w);
                    progress(&r);
                    rows.push(r);
                }
                Err(e) => tracing::warn!(error = %e, "bench: tick stream unavailable; row skipped"),
            }
            let (d, w) = tick_loop(rate, o.seconds, o.spin, &profile, None);
            let label = format!("tick loop, abs sleep + {} us spin", o.spin.as_micros());
            let r = row(&label, rate, load, &d, &w);
            progress(&r);
            rows.push(r);
            if let Some(prio) = o.rt_priority {
                // On a thread of its own: the policy must not leak into the hog threads.
                let (spin, seconds, p) = (o.spin, o.seconds, profile.clone());
                let result = std::thread::spawn(move || {
                    ticker::set_realtime(prio).map(|()| tick_loop(rate, seconds, spin, &p, None))
                })
                .join();
                let label = format!("{label}, SCHED_FIFO {prio}");
                match result {
                    Ok(Ok((d, w))) => {
                        let r = row(&label, rate, load, &d, &w);
                        progress(&r);
                        rows.push(r);
                    }
                    Ok(Err(e)) => {
                        tracing::warn!(row = %label, error = %e, "bench: row failed; row skipped")
                    }
                    Err(_) => tracing::warn!(row = %label, "bench: the row's thread panicked"),
                }
            }
        }
    }
    rows
}

/// The Markdown table of the rows.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| loop | rate | load | ticks | lateness p50 / p99 / max (us) | interval error p50 / p99 / max (us) | last tick late by (us) | loadavg 1m |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} Hz | {} | {} | {:.1} / {:.1} / {:.1} | {:.1} / {:.1} / {:.1} | {:.1} | {:.2} |\n",
            r.loop_kind,
            r.rate_hz,
            r.load,
            r.ticks,
            r.lateness.p50_us,
            r.lateness.p99_us,
            r.lateness.max_us,
            r.interval_error.p50_us,
            r.interval_error.p99_us,
            r.interval_error.max_us,
            r.final_lateness_us,
            r.loadavg_1m
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_short_bench_measures_both_loops() {
        let rows = run(
            &BenchOptions {
                seconds: 0.2,
                rates_hz: vec![100.0],
                loads: vec!["idle".into()],
                load_threads: 1,
                spin: Duration::from_micros(100),
                rt_priority: None,
            },
            |_| {},
        );
        assert_eq!(rows.len(), 4);
        assert_eq!(rows[2].loop_kind, "tick loop, abs sleep + tick stream");
        for r in &rows {
            assert_eq!(r.ticks, 20, "{r:?}");
            assert!(r.lateness.max_us >= r.lateness.p50_us);
        }
        // The naive loop drifts: each sleep adds its own overshoot plus the tick's work.
        assert!(rows[0].final_lateness_us > 0.0);
        assert!(table(&rows).lines().count() == 6);
    }

    #[test]
    fn percentiles() {
        let s = summarize((1..=100).map(|v| v * 1000).collect());
        assert_eq!((s.p50_us, s.p99_us, s.max_us), (50.0, 99.0, 100.0));
    }
}
