//! The warp stage against an independent reference: `scripts/liveportrait_reference.py`
//! (NumPy + onnxruntime, written from LivePortrait's published inference steps) and
//! `x2c face track --bundle` (the engine the warp stage runs) on the same stand-in bundle,
//! source image and driving clip (the head rolls +-15 degrees and slides), compared frame by
//! frame: crop boxes, the driving keypoints handed to warping_spade, the warped image.
//!
//! Tolerances (both sides decode the same ffmpeg frames and run the same ONNX files; the rest
//! is float32 against float64 arithmetic): crop centre and side within 0.5 px, crop angle 0 on
//! both; head pose within 0.01 degrees; keypoints within 1e-4; the warped RGB8 images within
//! 2 levels per pixel, 0.05 on average. Measured: centre and side equal to the printed 0.1 px,
//! keypoints within 6e-6, images within 1 level (rounding), 0.0013 on average. A crop
//! rotated per frame to level the eyes (the old rule) misses by up to 15 degrees, and its
//! keypoints and images by far more than the tolerance.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

const FRAMES: u64 = 20;

fn run_ok(mut cmd: Command, what: &str) -> std::process::Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn rgb_of_png(p: &Path) -> Vec<u8> {
    image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_rgb8()
        .into_raw()
}

fn standin(dir: &Path, extra: &[&str]) -> PathBuf {
    let bundle = dir.join("bundle");
    let mut gen = Command::new(python());
    gen.arg(repo().join("scripts/make_liveportrait_standin.py"))
        .args(["--variant", "small", "--out"])
        .arg(&bundle)
        .args(extra);
    run_ok(gen, "stand-in generator");
    bundle
}

/// A PNG source, so that both sides decode the same pixels.
fn png_source(dir: &Path) -> PathBuf {
    let source = dir.join("source.png");
    let mut conv = Command::new("ffmpeg");
    conv.args(["-nostdin", "-v", "error", "-y", "-i"])
        .arg(repo().join("tests/fixtures/images/astronaut.jpg"))
        .arg(&source);
    run_ok(conv, "ffmpeg png");
    source
}

fn reference(
    bundle: &Path,
    source: &Path,
    clip: &Path,
    render: Option<&Path>,
) -> Vec<serde_json::Value> {
    let mut r = Command::new(python());
    r.arg(repo().join("scripts/liveportrait_reference.py"))
        .arg("--bundle")
        .arg(bundle)
        .arg("--source")
        .arg(source)
        .arg("--video")
        .arg(clip)
        .arg("--detector")
        .arg(repo().join(".x2c/blazeface/face_detection_back_256x256_barracuda.onnx"))
        .args(["--crop", "fixed"]);
    if let Some(d) = render {
        r.arg("--render").arg(d);
    }
    json_lines(&run_ok(r, "the reference"))
}

fn track(
    bundle: &Path,
    source: &Path,
    clip: &Path,
    render: Option<&Path>,
) -> Vec<serde_json::Value> {
    let mut t = x2c();
    t.args(["face", "track"])
        .arg(clip)
        .args(["--crop", "fixed", "--json", "--keypoints", "--bundle"])
        .arg(bundle)
        .arg("--source-image")
        .arg(source);
    if let Some(d) = render {
        t.arg("--render").arg(d);
    }
    json_lines(&run_ok(t, "x2c face track"))
}

/// Crop boxes, pose and keypoints of every frame within the tolerances.
fn compare_geometry(rust: &[serde_json::Value], py: &[serde_json::Value]) {
    assert_eq!(rust.len() as u64, FRAMES);
    assert_eq!(py.len() as u64, FRAMES);
    for (a, b) in rust.iter().zip(py) {
        let n = f(&a["frame"]) as u64;
        assert_eq!(a["frame"], b["frame"]);
        assert_eq!(a["face"], true, "frame {n}");
        assert_eq!(b["face"], true, "frame {n}");
        let (ca, cb) = (&a["crop"], &b["crop"]);
        assert_eq!(f(&cb["angle_deg"]), 0.0);
        let da = f(&ca["angle_deg"]);
        assert!(
            da.abs() < 1e-9,
            "frame {n}: the crop is rotated by {da} degrees"
        );
        for i in 0..2 {
            let d = (f(&ca["center"][i]) - f(&cb["center"][i])).abs();
            assert!(
                d <= 0.5,
                "frame {n}: crop centre {ca} vs the reference's {cb}"
            );
        }
        let d = (f(&ca["size"]) - f(&cb["size"])).abs();
        assert!(d <= 0.5, "frame {n}: crop side {ca} vs {cb}");
        for k in ["pitch", "yaw", "roll"] {
            let d = (f(&a["pose_deg"][k]) - f(&b["pose_deg"][k])).abs();
            assert!(
                d <= 0.01,
                "frame {n}: {k} {} vs {}",
                a["pose_deg"],
                b["pose_deg"]
            );
        }
        let (ka, kb) = (
            a["kp_driving"].as_array().unwrap(),
            b["kp_driving"].as_array().unwrap(),
        );
        assert_eq!(ka.len(), 63);
        assert_eq!(kb.len(), 63);
        for (x, y) in ka.iter().zip(kb) {
            let d = (f(x) - f(y)).abs();
            assert!(d <= 1e-4, "frame {n}: keypoint {x} vs the reference's {y}");
        }
    }
}

/// With FasterLivePortrait's face models (fixed-answer stand-ins): the SCRFD detector, the 106-
/// and 203-point crops, LivePortrait's landmark rule and lip normalisation, against the
/// reference's own implementation of the same steps.
#[test]
fn landmark_framing_and_lip_normalisation_match_the_python_reference() {
    let _machine = machine(Share::Whole);
    let dir = scratch("warp-reference-lmk");
    let clip = roll_slide_clip_of(&dir, FRAMES);
    let bundle = standin(&dir, &["--face-models"]);
    let source = png_source(&dir);
    let rust = track(&bundle, &source, &clip, None);
    let py = reference(&bundle, &source, &clip, None);
    compare_geometry(&rust, &py);
}

#[test]
fn the_warp_engine_matches_the_python_reference_frame_by_frame() {
    let _machine = machine(Share::Whole);
    let dir = scratch("warp-reference");
    let clip = roll_slide_clip_of(&dir, FRAMES);
    let bundle = standin(&dir, &[]);
    let source = png_source(&dir);
    let (rust_dir, py_dir) = (dir.join("rust"), dir.join("py"));
    let rust = track(&bundle, &source, &clip, Some(&rust_dir));
    let py = reference(&bundle, &source, &clip, Some(&py_dir));
    compare_geometry(&rust, &py);
    let (mut worst_px, mut worst_mean) = (0u8, 0f64);
    for n in 0..FRAMES {
        let img_a = rgb_of_png(&rust_dir.join(format!("{n:06}.png")));
        let img_b = std::fs::read(py_dir.join(format!("{n:06}.rgb"))).unwrap();
        assert_eq!(img_a.len(), 512 * 512 * 3);
        assert_eq!(img_b.len(), img_a.len());
        let mut sum = 0u64;
        for (p, q) in img_a.iter().zip(&img_b) {
            let d = p.abs_diff(*q);
            worst_px = worst_px.max(d);
            sum += d as u64;
        }
        let mean = sum as f64 / img_a.len() as f64;
        worst_mean = worst_mean.max(mean);
        assert!(
            worst_px <= 2 && mean <= 0.05,
            "frame {n}: image differs by up to {worst_px}, {mean} on average"
        );
    }
}
