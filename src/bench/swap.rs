//! `x2c bench swap`: what a live swap and a crash cost the control stream.
//!
//! Runs a real pipeline (`x2c up` as a child, synthetic 512x512 source at `fps`, lossless),
//! swaps regress `swaps` times (make before break, model A -> A: the handover mechanics, not
//! a model load race), then SIGKILLs regress `kills` times and lets the supervisor restart it.
//! From the actuator's log (every control vector with its receipt time, CLOCK_MONOTONIC):
//! - per swap, the largest gap between consecutive control vectors from the swap request to
//!   one second after its answer, in ms and in frame periods (target: at most 2 periods);
//! - per kill, the time from the SIGKILL to the first control vector after it (restart time).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use x2c_shared::config::{CaptureSection, DeliveryMode, PipelineConfig, SourceKind, WarpMode};
use x2c_shared::msg::{Stage, SwapKind};

/// models/x2c-untrained-tiny.onnx (2 conv layers, random weights).
const TINY_MODEL: &[u8] = include_bytes!("../../models/x2c-untrained-tiny.onnx");
use x2c_shared::stats::percentile_sorted;
use x2c_shared::time::monotonic_ns;

#[derive(Debug, Serialize)]
pub struct SwapBench {
    pub fps: f64,
    pub swaps: usize,
    pub gap_ms_median: f64,
    pub gap_ms_max: f64,
    pub gap_periods_median: f64,
    pub gap_periods_max: f64,
    pub kills: usize,
    pub restart_ms: Vec<f64>,
    pub restart_ms_median: f64,
    pub frames_received: usize,
    pub duplicates: usize,
}

fn recv_times(log: &Path) -> Result<Vec<(u64, u64)>> {
    let text =
        std::fs::read_to_string(log).with_context(|| format!("reading {}", log.display()))?;
    let mut out = Vec::new();
    for l in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(l) else {
            continue;
        };
        if let (Some(seq), Some(t)) = (
            v.get("seq").and_then(|x| x.as_u64()),
            v.get("recv_ns").and_then(|x| x.as_u64()),
        ) {
            out.push((seq, t));
        }
    }
    Ok(out)
}

fn largest_gap_ns(times: &[(u64, u64)], from_ns: u64, to_ns: u64) -> u64 {
    let inside: Vec<u64> = times
        .iter()
        .map(|&(_, t)| t)
        .filter(|&t| t >= from_ns && t <= to_ns)
        .collect();
    let before = times.iter().map(|&(_, t)| t).filter(|&t| t < from_ns).max();
    let mut all: Vec<u64> = before.into_iter().chain(inside).collect();
    all.sort_unstable();
    all.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0)
}

fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    percentile_sorted(&s, 50.0)
}

/// Runs `x2c up` on a synthetic source, swaps regress `swaps` times, SIGKILLs it `kills`
/// times, and measures both from the actuator's log.
pub fn run(swaps: usize, kills: usize, fps: f64) -> Result<SwapBench> {
    let pipeline = format!("bench-swap-{}", std::process::id());
    let dir = x2c_shared::config::runtime_dir(&pipeline);
    let (model, log, cfg) = write_bench_config(&dir, &pipeline, fps, kills)?;
    let exe = std::env::current_exe()?;
    let mut up = Command::new(&exe)
        .arg("up")
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()?;
    let result =
        measure(&pipeline, &model, &log, swaps, kills).map(|(times, windows, kill_times)| {
            summarize(&times, &windows, &kill_times, fps, swaps, kills)
        });
    // SAFETY: plain kill(2) of our child.
    unsafe { libc::kill(up.id() as i32, libc::SIGTERM) };
    let _ = up.wait();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// The model, the log's path and the config of the set under test, in `dir`.
fn write_bench_config(
    dir: &Path,
    pipeline: &str,
    fps: f64,
    kills: usize,
) -> Result<(PathBuf, PathBuf, PathBuf)> {
    std::fs::create_dir_all(dir)?;
    // The tiny untrained model: the swap mechanics are measured, not a model's load time.
    let model = dir.join("x2c-untrained-tiny.onnx");
    std::fs::write(&model, TINY_MODEL)?;
    let log = dir.join("actuate.jsonl");
    let cfg = dir.join("bench.toml");
    let mut c = PipelineConfig::new(
        pipeline,
        DeliveryMode::Lossless,
        CaptureSection::new(SourceKind::Synthetic, fps),
    )?;
    c.warp.mode = WarpMode::Passthrough;
    c.regress.model = model.clone();
    c.actuate.log = Some(log.clone());
    c.supervisor.max_restarts = kills as u32 + 1;
    c.supervisor.restart_window_s = 600.0;
    c.supervisor.restart_backoff_ms = 0;
    c.write(&cfg, "written by `x2c bench swap`")?;
    Ok((model, log, cfg))
}

/// (seq, receipt) of every control vector, each swap's window, each kill's time.
type Measured = (Vec<(u64, u64)>, Vec<(u64, u64)>, Vec<u64>);

/// The swaps, then the kills, on the running set; what the actuator received meanwhile.
fn measure(
    pipeline: &str,
    model: &Path,
    log: &Path,
    swaps: usize,
    kills: usize,
) -> Result<Measured> {
    let start = Instant::now();
    while recv_times(log).map(|t| t.len()).unwrap_or(0) < 30 {
        if start.elapsed() > Duration::from_secs(60) {
            bail!("the pipeline did not start");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut windows = Vec::new();
    for i in 0..swaps {
        let t0 = monotonic_ns();
        crate::swap::request(pipeline, Stage::Regress, SwapKind::Model, model)
            .with_context(|| format!("swap {i}"))?;
        let t1 = monotonic_ns();
        std::thread::sleep(Duration::from_millis(1000));
        windows.push((t0, t1 + 1_000_000_000));
    }
    let mut kill_times = Vec::new();
    for _ in 0..kills {
        let st = crate::status::collect(&crate::status::Target::single(pipeline))?;
        let pid = st
            .stages
            .get("regress")
            .map(|s| s.pid)
            .context("no regress")?;
        let t = monotonic_ns();
        // SAFETY: plain kill(2) of a process of our pipeline.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        kill_times.push(t);
        let waited = Instant::now();
        while !recv_times(log)?.iter().any(|&(_, r)| r > t + 1_000_000) {
            if waited.elapsed() > Duration::from_secs(60) {
                bail!("regress was not restarted");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(1500));
    }
    Ok((recv_times(log)?, windows, kill_times))
}

/// The gaps per swap window and the restart time per kill, in ms and frame periods.
fn summarize(
    times: &[(u64, u64)],
    windows: &[(u64, u64)],
    kill_times: &[u64],
    fps: f64,
    swaps: usize,
    kills: usize,
) -> SwapBench {
    let period_ms = 1000.0 / fps;
    let gaps: Vec<f64> = windows
        .iter()
        .map(|&(a, b)| largest_gap_ns(times, a, b) as f64 / 1e6)
        .collect();
    let restarts: Vec<f64> = kill_times
        .iter()
        .map(|&k| {
            times
                .iter()
                .map(|&(_, r)| r)
                .filter(|&r| r > k)
                .min()
                .map(|r| (r - k) as f64 / 1e6)
                .unwrap_or(f64::NAN)
        })
        .collect();
    let mut seqs: Vec<u64> = times.iter().map(|&(s, _)| s).collect();
    let n = seqs.len();
    seqs.sort_unstable();
    seqs.dedup();
    SwapBench {
        fps,
        swaps,
        gap_ms_median: median(&gaps),
        gap_ms_max: gaps.iter().copied().fold(0.0, f64::max),
        gap_periods_median: median(&gaps) / period_ms,
        gap_periods_max: gaps.iter().copied().fold(0.0, f64::max) / period_ms,
        kills,
        restart_ms_median: median(&restarts),
        restart_ms: restarts,
        frames_received: n,
        duplicates: n - seqs.len(),
    }
}
