//! The monitor reads telemetry only: attaching and detaching it never drops a frame, and the
//! TUI shows the four stages and the control bars (drawn for real under tmux).

use crate::common;

use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;

fn seqs(path: &std::path::Path) -> Vec<u64> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v.get("seq").and_then(|s| s.as_u64()))
        .collect()
}

#[test]
fn twenty_monitor_attach_detach_cycles_drop_nothing() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("monitor");
    let dir = scratch("monitor");
    // Long enough (15 s at 60 fps) that the 20 monitor cycles below all see the set running,
    // also on a slow machine: a cycle after the last frame sees no preview.
    let n = 900u64;
    let cfg = write_config(
        &dir,
        pipeline,
        &fixture_model("constant-neutral.onnx"),
        n,
        60.0,
        "lossless",
    );
    let log = dir.join("actuate.jsonl");
    let mut up = x2c()
        .arg("up")
        .arg("--config")
        .arg(&cfg)
        .stderr(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .map(KillOnDrop)
        .unwrap();
    assert!(
        wait_until(Duration::from_secs(60), || !seqs(&log).is_empty()),
        "never ran"
    );
    let mut previews = Vec::new();
    for i in 0..20 {
        let out = run_with_timeout(
            {
                let mut c = x2c();
                c.args(["monitor", "--pipeline", pipeline, "--json", "--once"]);
                c
            },
            Duration::from_secs(30),
        );
        assert!(
            out.status.success(),
            "cycle {i}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v = last_json_line(&out);
        for s in ["capture", "warp", "regress", "actuate"] {
            assert!(
                v["stages"][s]["pid"].as_u64().unwrap_or(0) > 0,
                "cycle {i}: {s} missing: {v}"
            );
        }
        // The image view's thumbnail of the regress input (128 x 128 frames -> 64 x 64).
        if let Some(seq) = v["preview"]["seq"].as_u64() {
            assert_eq!(
                (
                    v["preview"]["width"].as_u64(),
                    v["preview"]["height"].as_u64()
                ),
                (Some(64), Some(64)),
                "{v}"
            );
            previews.push(seq);
        }
    }
    assert!(
        previews.len() >= 10 && previews.windows(2).all(|w| w[0] <= w[1]),
        "previews seen: {previews:?}"
    );
    assert!(
        wait_until(Duration::from_secs(60), || seqs(&log).last()
            == Some(&(n - 1))),
        "did not finish"
    );
    let out = x2c()
        .args(["monitor", "--pipeline", pipeline, "--json", "--once"])
        .output()
        .unwrap();
    let v = last_json_line(&out);
    for s in ["warp", "regress", "actuate"] {
        assert_eq!(v["stages"][s]["dropped"], 0, "{s}: {v}");
    }
    let out = x2c()
        .args(["down", "--pipeline", pipeline])
        .output()
        .unwrap();
    assert!(out.status.success());
    up.wait().unwrap();
    assert_eq!(
        seqs(&log),
        (0..n).collect::<Vec<_>>(),
        "every frame, once, in order"
    );
}

#[test]
fn tui_under_tmux_shows_stages_and_control_bars() {
    let _machine = machine(Share::Half);
    if Command::new("tmux").arg("-V").output().is_err() {
        panic!("tmux is required (scripts/setup.sh installs it)");
    }
    let pipeline = &unique_pipeline("tui");
    let dir = scratch("tui");
    let cfg = write_config(
        &dir,
        pipeline,
        &fixture_model("constant-neutral.onnx"),
        0,
        30.0,
        "lossless",
    );
    let mut up = x2c()
        .arg("up")
        .arg("--config")
        .arg(&cfg)
        .stderr(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .map(KillOnDrop)
        .unwrap();
    let log = dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(60), || seqs(&log).len() > 5),
        "never ran"
    );
    let session = format!("x2c-tui-{}", std::process::id());
    let cmd = format!(
        "{} monitor --pipeline {pipeline}",
        env!("CARGO_BIN_EXE_x2c")
    );
    let ok = Command::new("tmux")
        .args([
            "new-session",
            "-d",
            "-s",
            &session,
            "-x",
            "160",
            "-y",
            "40",
            &cmd,
        ])
        .status()
        .unwrap();
    assert!(ok.success());
    let mut screen = String::new();
    let drawn = wait_until(Duration::from_secs(20), || {
        let out = Command::new("tmux")
            .args(["capture-pane", "-p", "-t", &session])
            .output()
            .unwrap();
        screen = String::from_utf8_lossy(&out.stdout).to_string();
        [
            "capture",
            "warp",
            "regress",
            "actuate",
            "running",
            "Jaw Pitch",
            "Neck Roll",
        ]
        .iter()
        .all(|w| screen.contains(w))
    });
    let _ = Command::new("tmux")
        .args(["send-keys", "-t", &session, "q"])
        .status();
    std::thread::sleep(Duration::from_millis(300));
    let _ = Command::new("tmux")
        .args(["kill-session", "-t", &session])
        .status();
    let _ = x2c().args(["down", "--pipeline", pipeline]).output();
    up.wait().unwrap();
    assert!(drawn, "screen:\n{screen}");
}
