//! `x2c bench session`: what recording a session (`--mcap`) costs the set, the set without a
//! recorder beside it in the same run.
//!
//! Each round runs `x2c demo` (lossless, 512 x 512, the shipped model) twice, one right after
//! the other: without a recorder, then with `x2c record --mcap` into a temporary file. The rows
//! are the demo's own hop percentiles (the regress -> actuate hop is the one that moves the
//! robot; capture -> actuate is the whole chain, where the stages' copies into the recording
//! side channels show), the actuator's tick lateness and, with the recorder, its CPU and what
//! it kept. Medians over the rounds per variant: these machines are noisy, so read the ratio of
//! the two medians, not one run.

use std::io::{self, Write};

use anyhow::Result;
use serde::Serialize;

use crate::demo::{DemoOptions, Percentiles};

/// One demo run of the benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct SessionRun {
    pub round: usize,
    /// Whether `x2c record --mcap` ran beside the set.
    pub recorder: bool,
    pub controls_actuated: u64,
    pub lost: u64,
    pub regress_actuate_ms: Percentiles,
    pub capture_actuate_ms: Percentiles,
    pub tick_late_ms: Percentiles,
    /// The recorder's CPU over its run (% of one core); 0 without one.
    pub recorder_cpu_percent: f64,
    /// Frames the file holds on `/capture/image`, and what the recorder dropped or lost.
    pub frames_recorded: u64,
    pub dropped: u64,
    pub lost_by_recorder: u64,
    pub file_bytes: u64,
}

/// The benchmark's result: every run, and each variant's medians.
#[derive(Debug, Clone, Serialize)]
pub struct SessionBench {
    pub frames: u64,
    pub runs: Vec<SessionRun>,
    /// Medians over the rounds: without, with the recorder.
    pub regress_actuate_p99_ms: [f64; 2],
    pub capture_actuate_p99_ms: [f64; 2],
}

fn sum(v: &serde_json::Value) -> u64 {
    v.as_object().map_or(0, |m| {
        m.values().filter_map(serde_json::Value::as_u64).sum()
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// `rounds` rounds of (no recorder, recorder), `frames` frames at 30 fps each.
pub fn run(rounds: usize, frames: u64) -> Result<SessionBench> {
    let dir = std::env::temp_dir().join(format!("x2c-bench-session-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut runs = Vec::with_capacity(2 * rounds);
    for round in 0..rounds {
        for recorder in [false, true] {
            let file = dir.join(format!("r{round}.mcap"));
            let opts = DemoOptions {
                pipeline: format!(
                    "benchses{}r{round}{}",
                    std::process::id(),
                    u8::from(recorder)
                ),
                frames,
                mcap: recorder.then(|| file.clone()),
                ..DemoOptions::default()
            };
            let r = crate::demo::run(&opts)?;
            let _ = std::fs::remove_dir_all(x2c_shared::config::runtime_dir(&opts.pipeline));
            let rec = r.video.clone().unwrap_or_default();
            let s = &rec["session"];
            runs.push(SessionRun {
                round,
                recorder,
                controls_actuated: r.controls_actuated,
                lost: r.lost,
                regress_actuate_ms: r.overhead_hops_ms.regress_actuate,
                capture_actuate_ms: r.latency_ms,
                tick_late_ms: r.tick_late_ms,
                recorder_cpu_percent: rec["cpu_percent_of_core"].as_f64().unwrap_or(0.0),
                frames_recorded: s["messages"]["/capture/image"].as_u64().unwrap_or(0),
                dropped: sum(&s["dropped"]),
                lost_by_recorder: sum(&s["lost"]),
                file_bytes: s["bytes"].as_u64().unwrap_or(0),
            });
            let _ = std::fs::remove_file(&file);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    let med = |with: bool, f: &dyn Fn(&SessionRun) -> f64| {
        median(runs.iter().filter(|r| r.recorder == with).map(f).collect())
    };
    Ok(SessionBench {
        frames,
        regress_actuate_p99_ms: [false, true].map(|w| med(w, &|r| r.regress_actuate_ms.p99)),
        capture_actuate_p99_ms: [false, true].map(|w| med(w, &|r| r.capture_actuate_ms.p99)),
        runs,
    })
}

pub fn print_table(b: &SessionBench, out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "| round | recorder | actuated | regress -> actuate p50 / p99 / max (ms) | capture -> actuate p50 / p99 (ms) | tick late p99 (ms) | recorder CPU (% core) | frames recorded / dropped / lost |"
    )?;
    writeln!(out, "|---|---|---|---|---|---|---|---|")?;
    for r in &b.runs {
        let h = &r.regress_actuate_ms;
        writeln!(
            out,
            "| {} | {} | {} | {:.3} / {:.3} / {:.3} | {:.2} / {:.2} | {:.3} | {} | {} |",
            r.round + 1,
            if r.recorder { "mcap" } else { "none" },
            r.controls_actuated,
            h.p50,
            h.p99,
            h.max,
            r.capture_actuate_ms.p50,
            r.capture_actuate_ms.p99,
            r.tick_late_ms.p99,
            if r.recorder {
                format!("{:.1}", r.recorder_cpu_percent)
            } else {
                "-".into()
            },
            if r.recorder {
                format!(
                    "{} / {} / {}",
                    r.frames_recorded, r.dropped, r.lost_by_recorder
                )
            } else {
                "-".into()
            },
        )?;
    }
    let [a, b2] = b.regress_actuate_p99_ms;
    let [c, d] = b.capture_actuate_p99_ms;
    writeln!(
        out,
        "medians over the rounds: regress -> actuate p99 {a:.3} ms without, {b2:.3} ms with the recorder ({:.2}x); capture -> actuate p99 {c:.2} / {d:.2} ms ({:.2}x)",
        b2 / a.max(1e-9),
        d / c.max(1e-9)
    )
}
