//! What `x2c face ...` and `x2c models ...` do (the `x2c` binary only parses arguments and
//! prints).

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{ControlKind, ControlRequest, Stage};

use x2c_shared::config::{DrivingCrop, ExecutionProvider};

use crate::blazeface::{self, BlazeFace, Face, KEYPOINT_NAMES};
use crate::bundle::{check_dir, ModelReport};
use crate::crop::{CropBox, DrivingCropper};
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
        "score": (f.score as f64 * 1e4).round() / 1e4,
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
/// `provider`: the execution provider the bundle is checked for (float16 is accepted on CUDA
/// only; the sessions are opened with it).
pub fn models_check(
    dir: &Path,
    provider: ExecutionProvider,
) -> Result<(Vec<ModelReport>, String, bool)> {
    let reports = check_dir(
        dir,
        RunOptions {
            provider,
            ..RunOptions::default()
        },
    )?;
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
        driving_crop: x2c_shared::config::DrivingCrop::Fixed,
        crop_smoothing: 0.0,
        normalize_lip: true,
        source_framing: x2c_shared::config::SourceFraming::Whole,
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
    let detection = if eng.framing() == "landmarks" {
        "face detection (SCRFD, 106 + 203 points)"
    } else {
        "face detection (BlazeFace)"
    };
    for (name, mut v) in [
        (detection, col(|s| s.detect)),
        ("crop (256x256)", col(|s| s.crop)),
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

pub fn print_bench(r: &BenchReport, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(
        out,
        "bundle {} - {} frames, {} intra-op thread(s) per model",
        r.bundle, r.frames, r.threads
    )?;
    writeln!(
        out,
        "start (load + check + encode source): {:.0} ms (again, warm files: {:.0} ms)",
        r.load_ms, r.encode_source_ms
    )?;
    writeln!(
        out,
        "{:<42} {:>10} {:>10} {:>10}",
        "step", "p50 ms", "mean ms", "max ms"
    )?;
    for (name, m, a, x) in &r.steps {
        writeln!(out, "{name:<42} {m:>10.2} {a:>10.2} {x:>10.2}")?;
    }
    writeln!(out, "{:<42} {:>10.2}", "per frame (p50)", r.total_median_ms)?;
    Ok(())
}

/// What `x2c face track` reports for one decoded frame.
fn track_line(
    frame: u64,
    face: Option<&Face>,
    crop: Option<&CropBox>,
    pose_deg: Option<[f32; 3]>,
    kp_driving: Option<Vec<f32>>,
) -> serde_json::Value {
    let mut o = serde_json::json!({"frame": frame, "face": face.is_some()});
    if let Some(f) = face {
        o["score"] = serde_json::json!((f.score as f64 * 1e4).round() / 1e4);
        o["box"] = serde_json::json!(f.bbox.iter().map(|v| round1(*v)).collect::<Vec<_>>());
    }
    if let Some(c) = crop {
        o["crop"] = serde_json::json!({
            "center": [round1(c.center.x), round1(c.center.y)],
            "size": round1(c.size_px),
            "angle_deg": (c.angle_rad.to_degrees() as f64 * 100.0).round() / 100.0,
        });
    }
    if let Some([p, y, r]) = pose_deg {
        let d = |v: f32| (v as f64 * 1e3).round() / 1e3;
        o["pose_deg"] = serde_json::json!({"pitch": d(p), "yaw": d(y), "roll": d(r)});
    }
    if let Some(k) = kp_driving {
        o["kp_driving"] = serde_json::json!(k);
    }
    o
}

/// A frame's line for people.
fn track_text(v: &serde_json::Value) -> String {
    let mut s = format!("frame {}", v["frame"]);
    if v["face"] == true {
        s.push_str(&format!(": face {}", v["score"]));
    } else {
        s.push_str(": no face");
    }
    if let Some(c) = v.get("crop") {
        s.push_str(&format!(
            ", crop centre ({}, {}) side {} angle {} deg",
            c["center"][0], c["center"][1], c["size"], c["angle_deg"]
        ));
    }
    if let Some(p) = v.get("pose_deg") {
        s.push_str(&format!(
            ", pose pitch {} yaw {} roll {} deg",
            p["pitch"], p["yaw"], p["roll"]
        ));
    }
    s
}

/// Options of `x2c face track`.
#[derive(Debug, Clone)]
pub struct TrackOptions {
    pub crop: DrivingCrop,
    pub crop_smoothing: f32,
    pub bundle: Option<std::path::PathBuf>,
    pub source_image: Option<std::path::PathBuf>,
    pub detector: Option<std::path::PathBuf>,
    pub threads: usize,
    pub keypoints: bool,
    pub render: Option<std::path::PathBuf>,
}

/// `x2c face track VIDEO`: what the warp stage sees, frame by frame (detection, the driving
/// crop under `opts.crop`, and with a bundle the head pose against the neutral reference, which
/// is the first frame with a face). `emit` gets one JSON object per decoded frame.
pub fn face_track(
    video: &Path,
    opts: &TrackOptions,
    mut emit: impl FnMut(&serde_json::Value) -> Result<()>,
) -> Result<u64> {
    let mut dec = x2c_video::Decoder::open(video)
        .with_context(|| format!("x2c face track {}", video.display()))?;
    let (w, h) = (dec.width as usize, dec.height as usize);
    let run = RunOptions {
        threads: opts.threads,
        ..RunOptions::default()
    };
    let det_path = opts
        .detector
        .clone()
        .unwrap_or_else(blazeface::default_model_path);
    let mut engine = match &opts.bundle {
        Some(b) => {
            let source = SourceImage::configured(opts.source_image.as_deref())?;
            let eo = EngineOptions {
                run,
                stitching: true,
                driving_crop: opts.crop,
                crop_smoothing: opts.crop_smoothing,
                normalize_lip: true,
                source_framing: x2c_shared::config::SourceFraming::Whole,
            };
            Some(Engine::new(b, &det_path, &source, eo)?)
        }
        None => None,
    };
    let mut detector = match engine {
        Some(_) => None,
        None => Some(BlazeFace::load(&det_path, run)?),
    };
    let mut cropper = DrivingCropper::new(opts.crop, opts.crop_smoothing);
    if let Some(dir) = &opts.render {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut buf = vec![0u8; dec.frame_len()];
    let mut rendered = vec![0u8; OUTPUT_BYTES];
    let mut n = 0u64;
    while dec.next_frame(&mut buf)? {
        let frame = crate::image::Rgb::new(&buf, w, h, 3 * w)?;
        let line = if let Some(eng) = engine.as_mut() {
            let got = eng.prepare(&frame)?;
            let kp = (got == Prepared::Face && opts.keypoints).then(|| eng.driving_keypoints());
            if got == Prepared::Face {
                if let Some(dir) = &opts.render {
                    eng.render(&mut rendered, 3 * OUTPUT_PX)?;
                    let p = dir.join(format!("{n:06}.png"));
                    image::save_buffer(
                        &p,
                        &rendered,
                        OUTPUT_PX as u32,
                        OUTPUT_PX as u32,
                        image::ExtendedColorType::Rgb8,
                    )
                    .with_context(|| format!("writing {}", p.display()))?;
                }
            }
            track_line(
                n,
                eng.last_face.as_ref(),
                eng.last_crop.as_ref(),
                eng.pose_deg(),
                kp,
            )
        } else if let Some(det) = detector.as_mut() {
            let face = det.detect(&frame)?.into_iter().next();
            let crop = match &face {
                Some(f) => Some(cropper.update(f, w, h).crop),
                None => cropper.held(w, h),
            };
            track_line(n, face.as_ref(), crop.as_ref(), None, None)
        } else {
            unreachable!("an engine or a detector is built above")
        };
        emit(&line)?;
        n += 1;
    }
    Ok(n)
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
    /// What the warp stage sees in a video, frame by frame: the face, the driving crop (in the
    /// video's own pixels) and, with a bundle, the head pose against the first face.
    Track {
        video: std::path::PathBuf,
        /// The driving-crop rule (`warp.driving_crop`).
        #[arg(long, value_enum, default_value = "fixed")]
        crop: CropArg,
        /// `track` only: smoothing of the box (`warp.crop_smoothing`).
        #[arg(long, default_value_t = 0.6)]
        crop_smoothing: f32,
        /// A LivePortrait bundle: also run the motion extractor (adds `pose_deg`).
        #[arg(long)]
        bundle: Option<std::path::PathBuf>,
        /// With --bundle: the source image (default: x2c's neutral robot render).
        #[arg(long)]
        source_image: Option<std::path::PathBuf>,
        #[arg(long)]
        detector: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// One JSON object per frame (otherwise a line of text per frame).
        #[arg(long)]
        json: bool,
        /// With --bundle and --json: add the driving keypoints handed to warping_spade
        /// (`kp_driving`, 21 x 3 row-major).
        #[arg(long)]
        keypoints: bool,
        /// With --bundle: write each warped frame as DIR/NNNNNN.png (frame number).
        #[arg(long)]
        render: Option<std::path::PathBuf>,
    },
    /// Make a running pipeline's warp stage take the next face as its neutral reference.
    Calibrate {
        #[arg(long, default_value = "demo")]
        pipeline: String,
    },
}

/// `--crop` of `x2c face track` (the values of `warp.driving_crop`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CropArg {
    Fixed,
    FullFrame,
    Track,
}

impl From<CropArg> for DrivingCrop {
    fn from(c: CropArg) -> DrivingCrop {
        match c {
            CropArg::Fixed => DrivingCrop::Fixed,
            CropArg::FullFrame => DrivingCrop::FullFrame,
            CropArg::Track => DrivingCrop::Track,
        }
    }
}

/// `--provider` of `x2c models check` (the values of `warp.execution_provider`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProviderArg {
    Cpu,
    Cuda,
}

impl From<ProviderArg> for ExecutionProvider {
    fn from(p: ProviderArg) -> ExecutionProvider {
        match p {
            ProviderArg::Cpu => ExecutionProvider::Cpu,
            ProviderArg::Cuda => ExecutionProvider::Cuda,
        }
    }
}

/// `x2c models ...`
#[derive(Debug, clap::Subcommand)]
pub enum ModelsCmd {
    /// Check a LivePortrait bundle folder and print each model's inputs and outputs.
    Check {
        dir: std::path::PathBuf,
        #[arg(long)]
        json: bool,
        /// The execution provider to check for (`warp.execution_provider`): float16 models
        /// pass on `cuda` only.
        #[arg(long, value_enum, default_value = "cpu")]
        provider: ProviderArg,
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
            writeln!(std::io::stdout().lock(), "{v}")?;
            Ok(())
        }
        FaceCmd::Track {
            video,
            crop,
            crop_smoothing,
            bundle,
            source_image,
            detector,
            threads,
            json,
            keypoints,
            render,
        } => {
            if !(0.0..=0.95).contains(&crop_smoothing) {
                bail!("--crop-smoothing {crop_smoothing} is outside 0..=0.95");
            }
            if bundle.is_none() && (keypoints || render.is_some() || source_image.is_some()) {
                bail!("--keypoints, --render and --source-image need --bundle");
            }
            let opts = TrackOptions {
                crop: crop.into(),
                crop_smoothing,
                bundle,
                source_image,
                detector,
                threads,
                keypoints,
                render,
            };
            let mut out = std::io::stdout().lock();
            let n = face_track(&video, &opts, |v| {
                use std::io::Write;
                if json {
                    writeln!(out, "{v}")?;
                } else {
                    writeln!(out, "{}", track_text(v))?;
                }
                Ok(())
            })?;
            tracing::info!(frames = n, "frames tracked");
            Ok(())
        }
        FaceCmd::Calibrate { pipeline } => {
            x2c_shared::config::validate_pipeline_name(&pipeline).map_err(anyhow::Error::msg)?;
            calibrate(&pipeline)?;
            writeln!(
                std::io::stdout().lock(),
                "pipeline `{pipeline}`: warp stage will take the next face as neutral"
            )?;
            Ok(())
        }
    }
}

pub fn run_models(cmd: ModelsCmd) -> Result<()> {
    match cmd {
        ModelsCmd::Check {
            dir,
            json,
            provider,
        } => {
            let (reports, text, ok) = models_check(&dir, provider.into())?;
            if json {
                writeln!(
                    std::io::stdout().lock(),
                    "{}",
                    serde_json::to_string(&reports)?
                )?;
            } else {
                write!(std::io::stdout().lock(), "{text}")?;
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
            print_bench(&r, &mut std::io::stdout().lock())?;
            if json {
                writeln!(std::io::stdout().lock(), "{}", serde_json::to_string(&r)?)?;
            }
            Ok(())
        }
        ModelsCmd::SourceId { image } => {
            let img = SourceImage::configured(image.as_deref())?;
            writeln!(
                std::io::stdout().lock(),
                "{}  {}",
                img.identity(),
                img.origin
            )?;
            Ok(())
        }
    }
}
