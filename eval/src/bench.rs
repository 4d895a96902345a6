//! The regress stage's per-frame cost (preprocess + inference, one frame at a time, as the
//! stage runs it) through `x2c_model::MappingModel`, against Python onnxruntime running the
//! training package's preprocessing and the same model on the same decoded frames
//! (`python -m x2c_train bench`). Rounds alternate Rust and Python so machine load hits both.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use x2c_model::MappingModel;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Timing {
    pub mean: f64,
    pub p50: f64,
    pub p99: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SideBench {
    pub frames: usize,
    pub threads: usize,
    pub preprocess_ms: Timing,
    pub inference_ms: Timing,
    pub total_ms: Timing,
}

pub fn timing(mut v: Vec<f64>) -> Timing {
    v.sort_by(f64::total_cmp);
    let pct = |p: f64| {
        if v.is_empty() {
            return f64::NAN;
        }
        // numpy's default (linear) percentile, so both sides are summarised alike.
        let r = p / 100.0 * (v.len() - 1) as f64;
        let (lo, hi) = (r.floor() as usize, r.ceil() as usize);
        v[lo] + (v[hi] - v[lo]) * (r - lo as f64)
    };
    Timing {
        mean: v.iter().sum::<f64>() / v.len() as f64,
        p50: pct(50.0),
        p99: pct(99.0),
    }
}

/// One decoded RGB8 frame.
pub struct Frame {
    pub rgb: Vec<u8>,
    pub width: usize,
    pub height: usize,
}

/// Times `repeats` passes over `frames` after `warmup` untimed frames.
pub fn bench_rust(
    model: &mut MappingModel,
    frames: &[Frame],
    repeats: usize,
    threads: usize,
) -> Result<SideBench> {
    for f in frames.iter().take(5) {
        model.infer(&f.rgb, f.width, f.height, 3 * f.width)?;
    }
    let (mut pre, mut inf, mut tot) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..repeats {
        for f in frames {
            let t0 = Instant::now();
            model.prepare(&f.rgb, f.width, f.height, 3 * f.width);
            let t1 = Instant::now();
            std::hint::black_box(model.run_prepared()?);
            let t2 = Instant::now();
            let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
            pre.push(ms(t1 - t0));
            inf.push(ms(t2 - t1));
            tot.push(ms(t2 - t0));
        }
    }
    Ok(SideBench {
        frames: tot.len(),
        threads,
        preprocess_ms: timing(pre),
        inference_ms: timing(inf),
        total_ms: timing(tot),
    })
}

/// The repository this binary was built from (to find `train/` and `.x2c/venv`).
pub fn repo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `--python`, `X2C_PYTHON`, or the project venv's interpreter.
pub fn python(explicit: Option<&Path>) -> PathBuf {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os("X2C_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| repo_dir().join(".x2c/venv/bin/python"))
}

/// Runs `python -m x2c_train bench` on the same model and image files.
pub fn bench_python(
    python: &Path,
    model: &Path,
    images: &[PathBuf],
    repeats: usize,
    threads: usize,
    scratch: &Path,
) -> Result<SideBench> {
    let list = scratch.join("bench-frames.txt");
    let text: Vec<String> = images.iter().map(|p| p.display().to_string()).collect();
    std::fs::write(&list, text.join("\n"))
        .with_context(|| format!("writing {}", list.display()))?;
    let out = Command::new(python)
        .env("PYTHONPATH", repo_dir().join("train"))
        .args(["-m", "x2c_train", "bench", "--model"])
        .arg(model)
        .arg("--list")
        .arg(&list)
        .args([
            "--repeats",
            &repeats.to_string(),
            "--threads",
            &threads.to_string(),
        ])
        .output()
        .with_context(|| format!("starting {} (set --python or X2C_PYTHON)", python.display()))?;
    if !out.status.success() {
        bail!(
            "{} -m x2c_train bench failed: {}",
            python.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(last).with_context(|| format!("python bench printed {last:?}"))
}
