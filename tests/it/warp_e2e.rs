//! capture (a video file made by ffmpeg) -> warp (LivePortrait, stand-in bundle) -> regress ->
//! actuate, as four processes under `x2c up`, in lossless mode: every frame id reaches the
//! actuator exactly once, frames without a face included (flagged, holding the last image).
//! Also: a mapping model that names another source image stops the start at the warp stage.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;

const FRAMES: u64 = 12;
/// Frames blacked out in the clip (no face to find).
const BLANK: [u64; 2] = [5, 6];

fn ffmpeg_present() -> bool {
    Command::new("ffmpeg")
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// The astronaut photo as a 10 fps clip: the head turns (rotate filter) and two frames are
/// black.
fn make_clip(dir: &Path) -> PathBuf {
    let vf = format!(
        "rotate='0.15*sin(2*PI*t)':c=black,drawbox=enable='between(n,{},{})':x=0:y=0:w=iw:h=ih:color=black:t=fill",
        BLANK[0], BLANK[1]
    );
    astronaut_clip(&dir.join("performer.mp4"), &vf, FRAMES)
}

fn make_bundle(dir: &Path) -> PathBuf {
    let out = dir.join("bundle");
    let st = Command::new(python())
        .arg(repo().join("scripts/make_liveportrait_standin.py"))
        .args(["--variant", "small", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    out
}

/// A copy of the shipped mapping model whose contract names `source_id`.
fn model_for_source(dir: &Path, source_id: &str, name: &str) -> PathBuf {
    let src = repo().join("models/x2c-untrained-tiny.onnx");
    let dst = dir.join(name);
    let script = r#"
import json, sys, onnx
m = onnx.load(sys.argv[1])
props = {p.key: p.value for p in m.metadata_props}
c = json.loads(props["x2c.contract"])
c["source_image"] = sys.argv[3]
props["x2c.contract"] = json.dumps(c)
onnx.helper.set_model_props(m, props)
m.ir_version = 10
onnx.save(m, sys.argv[2])
"#;
    let st = Command::new(python())
        .args(["-c", script])
        .arg(&src)
        .arg(&dst)
        .arg(source_id)
        .status()
        .unwrap();
    assert!(st.success());
    dst
}

fn robot_identity() -> String {
    let out = x2c().args(["models", "source-id"]).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8_lossy(&out.stdout);
    let id = s.split_whitespace().next().unwrap().to_string();
    assert!(id.starts_with("sha256:"), "{s}");
    id
}

/// Capture plays the clip in real time (`fps = 10`), not as fast as possible: with `fps = 0`
/// a video source sends its first three frames within microseconds, and on a loaded machine
/// the third one can reach the frames service before the warp stage's subscriber has opened
/// its side of the connection; iceoryx2 0.10 then drops it without counting it (seen on the
/// passthrough path too: a bus start-up race, reported, not a warp issue).
fn config(dir: &Path, pipeline: &str, clip: &Path, bundle: &Path, model: &Path) -> PathBuf {
    config_in_mode(dir, pipeline, clip, bundle, model, "lossless")
}

fn config_in_mode(
    dir: &Path,
    pipeline: &str,
    clip: &Path,
    bundle: &Path,
    model: &Path,
    mode: &str,
) -> PathBuf {
    let text = format!(
        "[pipeline]\nname = \"{pipeline}\"\nmode = \"{mode}\"\n# The stand-in warp takes ~1 s a frame here: let capture wait for it.\nblock_timeout_ms = 60000\n\n\
         [capture]\nsource = \"video\"\nvideo = {:?}\n# The clip's own rate: real-time playback.\nfps = 10\nwidth = 320\nheight = 320\n\n\
         [warp]\nmode = \"liveportrait\"\nbundle = {:?}\nthreads = 1\nstitching = true\ncrop_smoothing = 0.5\n\n\
         [regress]\nmodel = {:?}\n\n[actuate]\nsink = \"jsonl\"\nlog = {:?}\n\n[supervisor]\nmax_restarts = 0\n",
        clip.display().to_string(),
        bundle.display().to_string(),
        model.display().to_string(),
        dir.join("actuate.jsonl").display().to_string(),
    );
    let p = dir.join("pipeline.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn video_liveportrait_pipeline_accounts_for_every_frame() {
    let _machine = machine(Share::Half);
    if !ffmpeg_present() {
        eprintln!("SKIP: the `ffmpeg` command is not installed (scripts/setup.sh installs it)");
        return;
    }
    let pipeline = &unique_pipeline("warp-e2e");
    let dir = scratch("warp-e2e");
    let clip = make_clip(&dir);
    let bundle = make_bundle(&dir);
    let model = model_for_source(&dir, &robot_identity(), "robot-model.onnx");
    let cfg = config(&dir, pipeline, &clip, &bundle, &model);

    let up = x2c()
        .arg("up")
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = dir.join("actuate.jsonl");
    // The last frame (flagged last by capture) reaching the actuator ends the run.
    let done = wait_until(Duration::from_secs(240), || {
        log.is_file() && read_log(&log).iter().any(|e| e.1 == FRAMES - 1)
    });
    // Counters of every stage, for the failure messages.
    let status = x2c()
        .args(["status", "--pipeline", pipeline, "--json"])
        .output()
        .unwrap();
    let status = String::from_utf8_lossy(&status.stdout).into_owned();
    let down = x2c()
        .args(["down", "--pipeline", pipeline])
        .output()
        .unwrap();
    let out = up.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        done,
        "the last frame did not reach the actuator in time; x2c up said:\n{stderr}\nstatus: {status}"
    );
    assert!(
        down.status.success(),
        "{}",
        String::from_utf8_lossy(&down.stderr)
    );
    assert!(out.status.success(), "x2c up failed:\n{stderr}");

    let entries = read_log(&log);
    let seqs: Vec<u64> = entries.iter().map(|e| e.1).collect();
    assert_eq!(
        seqs,
        (0..FRAMES).collect::<Vec<_>>(),
        "every frame id once, in order; x2c up said:\n{stderr}\nstatus: {status}"
    );
    // The warp stage warped the frames with a face and flagged the black ones.
    let summary = stderr
        .lines()
        .find(|l| l.contains("frames warped"))
        .unwrap_or_else(|| panic!("no warp summary in:\n{stderr}"));
    let faces = FRAMES - BLANK.len() as u64;
    assert!(
        summary.contains(&format!("{faces} frames warped"))
            && summary.contains(&format!("{} frames without a face", BLANK.len())),
        "{summary}"
    );
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
}

#[test]
fn mapping_model_of_another_source_image_stops_the_start() {
    let _machine = machine(Share::Half);
    if !ffmpeg_present() {
        eprintln!("SKIP: the `ffmpeg` command is not installed (scripts/setup.sh installs it)");
        return;
    }
    let pipeline = &unique_pipeline("warp-identity");
    let dir = scratch("warp-identity");
    let clip = make_clip(&dir);
    let bundle = make_bundle(&dir);
    let other = "sha256:0000000000000000000000000000000000000000000000000000000000000000";
    let model = model_for_source(&dir, other, "other-robot-model.onnx");
    let cfg = config(&dir, pipeline, &clip, &bundle, &model);
    let mut cmd = x2c();
    cmd.arg("up").arg("--config").arg(&cfg);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("other-robot-model.onnx") && stderr.contains(other),
        "{stderr}"
    );
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));

    // The right robot, but framed otherwise than the model was trained on (its contract names
    // no framing: whole images): refused at start, naming both.
    let model = model_for_source(&dir, &robot_identity(), "robot-model.onnx");
    let cfg = config(&dir, pipeline, &clip, &bundle, &model);
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "stitching = true\n",
        "stitching = true\nsource_framing = \"paste-back\"\n",
    );
    std::fs::write(&cfg, text).unwrap();
    let mut cmd = x2c();
    cmd.arg("up").arg("--config").arg(&cfg);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("source_framing = \"paste-back\"")
            && stderr.contains("robot-model.onnx")
            && stderr.contains("\"whole\""),
        "{stderr}"
    );
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
}

#[test]
fn realtime_warp_works_on_the_newest_frame_and_counts_every_skip() {
    let _machine = machine(Share::Half);
    if !ffmpeg_present() {
        eprintln!("SKIP: the `ffmpeg` command is not installed (scripts/setup.sh installs it)");
        return;
    }
    let pipeline = &unique_pipeline("warp-realtime");
    let dir = scratch("warp-realtime");
    let clip = make_clip(&dir);
    let bundle = make_bundle(&dir);
    let model = model_for_source(&dir, &robot_identity(), "robot-model.onnx");
    let cfg = config_in_mode(&dir, pipeline, &clip, &bundle, &model, "realtime");
    let up = x2c()
        .arg("up")
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = dir.join("actuate.jsonl");
    // Capture plays 12 frames in 1.2 s; the stand-in warp needs ~1 s each, so it must skip.
    let done = wait_until(Duration::from_secs(120), || {
        log.is_file() && read_log(&log).iter().any(|e| e.1 == FRAMES - 1)
    });
    // `calibrate` through the warp stage's control channel is accepted.
    let cal = x2c()
        .args(["face", "calibrate", "--pipeline", pipeline])
        .output()
        .unwrap();
    std::thread::sleep(Duration::from_millis(600)); // one more telemetry round
    let status = x2c()
        .args(["status", "--pipeline", pipeline, "--json"])
        .output()
        .unwrap();
    let st: serde_json::Value = serde_json::from_slice(&status.stdout).unwrap();
    let _ = x2c()
        .args(["down", "--pipeline", pipeline])
        .output()
        .unwrap();
    let out = up.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(done, "the last frame never arrived:\n{stderr}\n{st}");
    assert!(
        cal.status.success(),
        "calibrate: {}",
        String::from_utf8_lossy(&cal.stderr)
    );
    assert!(
        stderr.contains("calibrate: the next frame with a face is the neutral reference"),
        "{stderr}"
    );
    let seqs: Vec<u64> = read_log(&log).iter().map(|e| e.1).collect();
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "newest first, never back: {seqs:?}"
    );
    assert!(
        (seqs.len() as u64) < FRAMES,
        "realtime must skip stale frames: {seqs:?}"
    );
    let warp = &st["stages"]["warp"];
    let (out_n, dropped) = (
        warp["frames_out"].as_u64().unwrap(),
        warp["dropped"].as_u64().unwrap(),
    );
    assert_eq!(
        out_n + dropped,
        FRAMES,
        "every frame is either warped or counted as dropped: {warp}"
    );
    assert!(dropped > 0, "{warp}");
}
