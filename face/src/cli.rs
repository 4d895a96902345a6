//! What `x2c face ...` and `x2c models ...` do (the `x2c` binary only parses arguments and
//! prints).

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{ControlKind, ControlRequest, Stage};

use crate::blazeface::{self, BlazeFace, Face, KEYPOINT_NAMES};
use crate::bundle::{check_dir, ModelReport};
use crate::liveportrait::{Engine, EngineOptions, Prepared, StepTimesUs, OUTPUT_BYTES, OUTPUT_PX};
use crate::session::RunOptions;
use crate::source::SourceImage;

fn face_json(f: &Face) -> serde_json::Value {
    let mut kp = serde_json::Map::new();
    for (name, p) in KEYPOINT_NAMES.iter().zip(f.keypoints.iter()) {
        kp.insert(
            (*name).into(),
            serde_json::json!([round1(p[0]), round1(p[1])]),
        );
    }
    serde_json::json!({
        "box": f.bbox.iter().map(|v| round1(*v)).collect::<Vec<_>>(),
        "score": (f.score * 1e4).round() / 1e4,
        "keypoints": kp,
    })
}

fn round1(v: f32) -> f64 {
    (v as f64 * 10.0).round() / 10.0
}

/// `x2c face detect IMAGE`: the faces BlazeFace finds, as one JSON object.
pub fn face_detect(
    image: &Path,
    detector: Option<&Path>,
    threshold: f32,
    threads: usize,
) -> Result<serde_json::Value> {
    let img = SourceImage::load(image)?;
    let model = detector
        .map(Path::to_path_buf)
        .unwrap_or_else(blazeface::default_model_path);
    let mut det = BlazeFace::load(
        &model,
        RunOptions {
            threads,
            ..RunOptions::default()
        },
    )?;
    det.threshold = threshold;
    let t = Instant::now();
    let faces = det.detect(&img.rgb())?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    Ok(serde_json::json!({
        "image": image.display().to_string(),
        "width": img.width,
        "height": img.height,
        "detector": model.display().to_string(),
        "threshold": threshold,
        "detect_ms": (ms * 100.0).round() / 100.0,
        "faces": faces.iter().map(face_json).collect::<Vec<_>>(),
    }))
}

/// `x2c models check DIR`: every model's inputs and outputs and whether they match; the text
/// and whether all required models are present and correct.
pub fn models_check(dir: &Path) -> Result<(Vec<ModelReport>, String, bool)> {
    let reports = check_dir(dir, RunOptions::default())?;
    let mut text = String::new();
    let mut ok = true;
    for r in &reports {
        let status = match (&r.error, r.present) {
            (Some(_), _) => {
                ok = false;
                "WRONG"
            }
            (None, true) => "ok",
            (None, false) => "absent (optional)",
        };
        text.push_str(&format!("{}: {status} - {}\n", r.file, r.role));
        for (dir, list) in [("in ", &r.inputs), ("out", &r.outputs)] {
            for t in list {
                text.push_str(&format!("    {dir} {t} {}\n", t.dtype));
            }
        }
        if let Some(e) = &r.error {
            text.push_str(&format!("    error: {e}\n"));
        }
    }
    Ok((reports, text, ok))
}

/// Per-step statistics of `x2c models bench`.
#[derive(Debug, serde::Serialize)]
pub struct BenchReport {
    pub bundle: String,
    pub threads: usize,
    pub frames: usize,
    pub load_ms: f64,
    pub encode_source_ms: f64,
    /// Step name -> (median ms, mean ms, max ms), over frames.
    pub steps: Vec<(String, f64, f64, f64)>,
    pub total_median_ms: f64,
}

fn stats(v: &mut [f64]) -> (f64, f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len().max(1) as f64;
    let median = v.get(v.len() / 2).copied().unwrap_or(0.0);
    let mean = v.iter().sum::<f64>() / n;
    let max = v.last().copied().unwrap_or(0.0);
    (median, mean, max)
}

/// `x2c models bench DIR --image IMG`: runs the whole per-frame warp path `frames` times on one
/// driving image and times each step (after one warm-up frame).
pub fn models_bench(
    dir: &Path,
    driving: &Path,
    detector: Option<&Path>,
    frames: usize,
    threads: usize,
) -> Result<BenchReport> {
    let img = SourceImage::load(driving)?;
    let source = SourceImage::neutral_robot()?;
    let det = detector
        .map(Path::to_path_buf)
        .unwrap_or_else(blazeface::default_model_path);
    let t = Instant::now();
    let opts = EngineOptions {
        run: RunOptions {
            threads,
            ..RunOptions::default()
        },
        stitching: true,
        crop_smoothing: 0.0,
    };
    let mut eng = Engine::new(dir, &det, &source, opts)?;
    let load_and_encode_ms = t.elapsed().as_secs_f64() * 1e3;
    // Encoding alone, measured again on the loaded sessions.
    let t = Instant::now();
    let _ = Engine::new(dir, &det, &source, opts)?;
    let second = t.elapsed().as_secs_f64() * 1e3;
    let mut out = vec![0u8; OUTPUT_BYTES];
    let mut samples: Vec<StepTimesUs> = Vec::new();
    let mut totals = Vec::new();
    for i in 0..frames + 1 {
        let t = Instant::now();
        if eng.prepare(&img.rgb())? != Prepared::Face {
            bail!(
                "no face in {}: bench needs a driving image with a face",
                driving.display()
            );
        }
        eng.render(&mut out, 3 * OUTPUT_PX)?;
        if i > 0 {
            samples.push(eng.times);
            totals.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let col = |f: fn(&StepTimesUs) -> u64| -> Vec<f64> {
        samples.iter().map(|s| f(s) as f64 / 1e3).collect()
    };
    let mut steps = Vec::new();
    for (name, mut v) in [
        ("face detection (BlazeFace)", col(|s| s.detect)),
        ("crop (similarity, 256x256)", col(|s| s.crop)),
        ("motion extractor", col(|s| s.motion)),
        ("stitching", col(|s| s.stitching)),
        ("warping_spade", col(|s| s.warping)),
        ("output to RGB8", col(|s| s.output)),
    ] {
        let (m, a, x) = stats(&mut v);
        steps.push((name.to_string(), m, a, x));
    }
    let (total_median_ms, _, _) = stats(&mut totals);
    Ok(BenchReport {
        bundle: dir.display().to_string(),
        threads,
        frames,
        load_ms: load_and_encode_ms,
        encode_source_ms: second,
        steps,
        total_median_ms,
    })
}

pub fn print_bench(r: &BenchReport) {
    println!(
        "bundle {} - {} frames, {} intra-op thread(s) per model",
        r.bundle, r.frames, r.threads
    );
    println!(
        "start (load + check + encode source): {:.0} ms (again, warm files: {:.0} ms)",
        r.load_ms, r.encode_source_ms
    );
    println!(
        "{:<30} {:>10} {:>10} {:>10}",
        "step", "p50 ms", "mean ms", "max ms"
    );
    for (name, m, a, x) in &r.steps {
        println!("{name:<30} {m:>10.2} {a:>10.2} {x:>10.2}");
    }
    println!("{:<30} {:>10.2}", "per frame (p50)", r.total_median_ms);
}

/// `x2c face calibrate`: asks a running pipeline's warp stage to take the next frame with a
/// face as its neutral reference.
pub fn calibrate(pipeline: &str) -> Result<()> {
    let bus = Bus::open(
        pipeline,
        "x2c-calibrate",
        DeliveryMode::Lossless,
        Duration::from_secs(1),
    )?;
    let req = ControlRequest::new(ControlKind::Calibrate, 0, 0);
    let r = bus
        .control_request(Stage::Warp, req, Duration::from_secs(2))?
        .with_context(|| format!("the warp stage of pipeline `{pipeline}` did not answer"))?;
    if r.ok != 1 {
        bail!("the warp stage of `{pipeline}` (pid {}) refused calibrate: it runs in passthrough mode", r.pid);
    }
    Ok(())
}

/// `x2c face ...`
#[derive(Debug, clap::Subcommand)]
pub enum FaceCmd {
    /// Print the faces BlazeFace finds in an image (box, score, keypoints in pixels) as JSON.
    Detect {
        image: std::path::PathBuf,
        /// BlazeFace ONNX file; default: the back (256) model that scripts/setup.sh installs.
        #[arg(long)]
        detector: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = blazeface::DEFAULT_THRESHOLD)]
        threshold: f32,
        #[arg(long, default_value_t = 1)]
        threads: usize,
    },
    /// Make a running pipeline's warp stage take the next face as its neutral reference.
    Calibrate {
        #[arg(long, default_value = "demo")]
        pipeline: String,
    },
}

/// `x2c models ...`
#[derive(Debug, clap::Subcommand)]
pub enum ModelsCmd {
    /// Check a LivePortrait bundle folder and print each model's inputs and outputs.
    Check {
        dir: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Time each per-frame warp step on this machine (one driving image, N frames).
    Bench {
        dir: std::path::PathBuf,
        /// Driving image with a face.
        #[arg(long)]
        image: std::path::PathBuf,
        #[arg(long, default_value_t = 5)]
        frames: usize,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long)]
        detector: Option<std::path::PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Print the identity of a source image, as a mapping model's contract names it in
    /// `source_image` (default: x2c's neutral robot render).
    SourceId { image: Option<std::path::PathBuf> },
}

pub fn run_face(cmd: FaceCmd) -> Result<()> {
    match cmd {
        FaceCmd::Detect {
            image,
            detector,
            threshold,
            threads,
        } => {
            let v = face_detect(&image, detector.as_deref(), threshold, threads)?;
            println!("{v}");
            Ok(())
        }
        FaceCmd::Calibrate { pipeline } => {
            x2c_shared::config::validate_pipeline_name(&pipeline).map_err(anyhow::Error::msg)?;
            calibrate(&pipeline)?;
            println!("pipeline `{pipeline}`: warp stage will take the next face as neutral");
            Ok(())
        }
    }
}

pub fn run_models(cmd: ModelsCmd) -> Result<()> {
    match cmd {
        ModelsCmd::Check { dir, json } => {
            let (reports, text, ok) = models_check(&dir)?;
            if json {
                println!("{}", serde_json::to_string(&reports)?);
            } else {
                print!("{text}");
            }
            if !ok {
                bail!(
                    "bundle {} does not match LivePortrait's tensor names, shapes and element types",
                    dir.display()
                );
            }
            Ok(())
        }
        ModelsCmd::Bench {
            dir,
            image,
            frames,
            threads,
            detector,
            json,
        } => {
            let r = models_bench(&dir, &image, detector.as_deref(), frames.max(1), threads)?;
            print_bench(&r);
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(())
        }
        ModelsCmd::SourceId { image } => {
            let img = SourceImage::configured(image.as_deref())?;
            println!("{}  {}", img.identity(), img.origin);
            Ok(())
        }
    }
}
