//! `x2c face detect` and `x2c models check` as a user runs them, and a bundle with one wrong
//! file stopping `x2c up` at the warp stage's start.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;

fn standin(dir: &Path, wrong: Option<&str>) -> PathBuf {
    let py = repo().join(".x2c/venv/bin/python");
    assert!(
        py.is_file(),
        "{} missing: run scripts/setup.sh",
        py.display()
    );
    let out = dir.join(wrong.unwrap_or("good"));
    let mut cmd = Command::new(py);
    cmd.arg(repo().join("scripts/make_liveportrait_standin.py"))
        .args(["--variant", "small", "--out"])
        .arg(&out)
        .stdout(Stdio::null());
    if let Some(w) = wrong {
        cmd.args(["--wrong", w]);
    }
    assert!(cmd.status().unwrap().success());
    out
}

#[test]
fn face_detect_finds_the_astronaut_and_nothing_in_a_blank_image() {
    let _machine = machine(Share::Half);
    let out = x2c()
        .args(["face", "detect"])
        .arg(repo().join("tests/fixtures/images/astronaut.jpg"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let faces = v["faces"].as_array().unwrap();
    assert_eq!(faces.len(), 1, "{v}");
    assert!(faces[0]["score"].as_f64().unwrap() > 0.8, "{v}");
    let b: Vec<f64> = faces[0]["box"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for (got, want) in b.iter().zip([177.0, 81.0, 272.0, 175.0]) {
        assert!((got - want).abs() < 12.0, "{v}");
    }
    assert_eq!(faces[0]["keypoints"].as_object().unwrap().len(), 6);

    let dir = scratch("face-blank");
    let blank = dir.join("blank.png");
    let made = Command::new("ffmpeg")
        .args([
            "-nostdin",
            "-v",
            "error",
            "-y",
            "-f",
            "lavfi",
            "-i",
            "color=c=gray:s=400x300",
        ])
        .args(["-frames:v", "1"])
        .arg(&blank)
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        made,
        "ffmpeg (installed by scripts/setup.sh) could not write {}",
        blank.display()
    );
    let out = x2c().args(["face", "detect"]).arg(&blank).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["faces"].as_array().unwrap().len(), 0, "{v}");

    let out = x2c()
        .args(["face", "detect", "/nope/x.png"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nope/x.png"));
}

#[test]
fn models_check_prints_every_model_and_refuses_a_wrong_file() {
    let _machine = machine(Share::Half);
    let dir = scratch("models-check");
    let good = standin(&dir, None);
    let out = x2c().args(["models", "check"]).arg(&good).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in [
        "appearance_feature_extractor.onnx: ok",
        "out feature_3d[1, 32, 16, 64, 64]",
        "out exp[1, 63]",
        "in  kp_driving[1, 21, 3]",
        "out out[1, 3, 512, 512]",
        "stitching.onnx: ok",
    ] {
        assert!(text.contains(line), "{line} missing in:\n{text}");
    }
    let bad = standin(&dir, Some("motion_extractor"));
    let out = x2c().args(["models", "check"]).arg(&bad).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success());
    assert!(
        text.contains("motion_extractor.onnx: WRONG")
            && text.contains("output `exp` shape: expected [1, 63], actual [1, 62]")
            && text.contains("warping_spade.onnx: ok"),
        "{text}"
    );
}

#[test]
fn a_wrong_bundle_file_stops_x2c_up_naming_the_file() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("warp-badbundle");
    let dir = scratch("warp-badbundle");
    let bad = standin(&dir, Some("warping_spade"));
    let extra = "\n[supervisor]\nmax_restarts = 0\n";
    let cfg = write_config_with(
        &dir,
        pipeline,
        &repo().join("models/x2c-untrained-tiny.onnx"),
        10,
        0.0,
        "lossless",
        extra,
    );
    // Switch the config's warp section to LivePortrait with the broken bundle.
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "[warp]\nmode = \"passthrough\"\n",
        &format!(
            "[warp]\nmode = \"liveportrait\"\nbundle = {:?}\n",
            bad.display().to_string()
        ),
    );
    assert!(text.contains("liveportrait"));
    std::fs::write(&cfg, text).unwrap();
    let mut cmd = x2c();
    cmd.arg("up").arg("--config").arg(&cfg);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains(&bad.join("warping_spade.onnx").display().to_string())
            && stderr.contains("expected `kp_driving`[1, 21, 3]"),
        "{stderr}"
    );
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
}

/// `x2c models bench` (the BENCHMARKS.md warp tables) runs end to end, on both framings.
#[test]
fn models_bench_times_every_step_with_either_framing() {
    let _machine = machine(Share::Half);
    let dir = scratch("models-bench");
    let plain = standin(&dir, None);
    let faces = dir.join("faces");
    let mut cmd = Command::new(python());
    cmd.arg(repo().join("scripts/make_liveportrait_standin.py"))
        .args(["--variant", "small", "--face-models", "--out"])
        .arg(&faces)
        .stdout(Stdio::null());
    assert!(cmd.status().unwrap().success());
    for (bundle, detection) in [
        (&plain, "face detection (BlazeFace)"),
        (&faces, "face detection (SCRFD, 106 + 203 points)"),
    ] {
        let out = x2c()
            .args(["models", "bench"])
            .arg(bundle)
            .arg("--image")
            .arg(repo().join("tests/fixtures/images/astronaut.jpg"))
            .args(["--frames", "1", "--json"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r = last_json_line(&out);
        let steps: Vec<&str> = r["steps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s[0].as_str().unwrap())
            .collect();
        assert_eq!(steps.len(), 6, "{r}");
        assert_eq!(steps[0], detection, "{r}");
        assert!(r["total_median_ms"].as_f64().unwrap() > 0.0, "{r}");
    }
}
