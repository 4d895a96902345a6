//! Supervision and live swaps (real processes; assertions on frame ids and counts only).

use crate::common;

use std::collections::HashMap;
use std::time::Duration;

use common::*;

fn assert_commands_legal(lines: &[serde_json::Value]) {
    let controls = x2c_shared::schema::controls();
    for l in lines {
        let cmd = l["command"].as_array().unwrap();
        for c in controls {
            let v = cmd[c.index].as_f64().unwrap() as f32;
            assert!(
                v.is_finite() && v >= c.min && v <= c.max,
                "seq {}: {} = {v}",
                l["seq"],
                c.name
            );
        }
    }
}

#[test]
fn sigkilled_regress_is_restarted_and_the_pipeline_resumes() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("restart");
    let dir = scratch("restart");
    let cfg = write_config(
        &dir,
        pipeline,
        &repo().join("models/x2c-untrained-tiny.onnx"),
        0,
        60.0,
        "lossless",
    );
    let mut up = spawn_up(&cfg);
    let mut st = serde_json::Value::Null;
    assert!(
        wait_until(Duration::from_secs(60), || {
            st = status_json(pipeline);
            st["stages"]["actuate"]["frames_in"].as_u64().unwrap_or(0) > 10
        }),
        "never ran: {st}"
    );
    let old = st["stages"]["regress"]["pid"].as_u64().unwrap() as u32;
    let before = log_lines(&dir.join("actuate.jsonl")).len();
    // SAFETY: kill(2) on a pid this test started; no memory is involved.
    unsafe { libc::kill(old as i32, libc::SIGKILL) };
    assert!(
        wait_until(Duration::from_secs(60), || {
            st = status_json(pipeline);
            st["stages"]["regress"]["generation"] == 1 && st["stages"]["regress"]["alive"] == true
        }),
        "regress not restarted: {st}"
    );
    assert_ne!(st["stages"]["regress"]["pid"].as_u64().unwrap() as u32, old);
    // Frames flow again after the restart.
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(
            &dir.join("actuate.jsonl")
        )
        .len()
            > before + 30),
        "pipeline did not resume"
    );
    down(pipeline, &mut up);
    let lines = log_lines(&dir.join("actuate.jsonl"));
    assert_commands_legal(&lines);
    let seqs: Vec<u64> = lines.iter().map(|l| l["seq"].as_u64().unwrap()).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "no frame id repeats");
}

fn swap(pipeline: &str, model: &std::path::Path) -> std::process::Output {
    x2c()
        .args(["swap", "regress", "--pipeline", pipeline, "--model"])
        .arg(model)
        .output()
        .unwrap()
}

#[test]
fn swapping_regress_mid_stream_loses_and_duplicates_nothing() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("swap");
    let dir = scratch("swap");
    let n = 360u64;
    let cfg = write_config(
        &dir,
        pipeline,
        &repo().join("models/x2c-untrained-tiny.onnx"),
        n,
        60.0,
        "lossless",
    );
    let log = dir.join("actuate.jsonl");
    let mut up = spawn_up(&cfg);
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(&log).len() > 40),
        "never ran"
    );
    let out = swap(pipeline, &fixture_model("constant-neutral.onnx"));
    assert!(
        out.status.success(),
        "swap failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let msg = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(msg.contains("swapped regress"), "{msg}");
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(&log)
            .iter()
            .any(|l| l["seq"] == n - 1)),
        "did not finish"
    );
    down(pipeline, &mut up);

    let lines = log_lines(&log);
    let mut seen: HashMap<u64, String> = HashMap::new();
    for l in &lines {
        let seq = l["seq"].as_u64().unwrap();
        assert!(
            seen.insert(seq, l["model_id"].as_str().unwrap().to_string())
                .is_none(),
            "frame {seq} twice"
        );
    }
    assert_eq!(
        seen.len() as u64,
        n,
        "every captured frame reached the actuator"
    );
    assert!((0..n).all(|s| seen.contains_key(&s)));
    // The outputs switch to the new model at one frame and stay there.
    let first_new = (0..n)
        .find(|s| seen[s] == "x2c-constant-neutral")
        .expect("new model never served");
    assert!(first_new > 0, "old model served first");
    assert!((0..first_new).all(|s| seen[&s] == "x2c-untrained-tiny-v0"));
    assert!(
        (first_new..n).all(|s| seen[&s] == "x2c-constant-neutral"),
        "switched back?"
    );
    // The replacement owns frames from the handover point F on; the old process may already
    // have finished a few frames past F before its Drain arrived (the actuator keeps the first
    // copy of a frame id), so the switch is at F or a few frames later.
    let handover: u64 = msg
        .split("at frame ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.parse().ok())
        .expect("handover point in the message");
    assert!(
        first_new >= handover && first_new <= handover + 10,
        "switch at {first_new}, handover {handover}: {msg}"
    );
}

#[test]
fn swapping_to_a_broken_model_is_refused_and_the_old_one_keeps_serving() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("swap-broken");
    let dir = scratch("swapbroken");
    let n = 240u64;
    let cfg = write_config(
        &dir,
        pipeline,
        &fixture_model("constant-neutral.onnx"),
        n,
        60.0,
        "lossless",
    );
    let log = dir.join("actuate.jsonl");
    let mut up = spawn_up(&cfg);
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(&log).len() > 20),
        "never ran"
    );
    let old = status_json(pipeline)["stages"]["regress"]["pid"]
        .as_u64()
        .unwrap();
    let out = swap(pipeline, &fixture_model("wrong-shape.onnx"));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("swap refused")
            && err.contains("wrong-shape.onnx")
            && err.contains("expected [N, 30], actual [N, 29]"),
        "{err}"
    );
    assert!(err.contains(&format!("pid {old} keeps serving")), "{err}");
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(&log)
            .iter()
            .any(|l| l["seq"] == n - 1)),
        "did not finish"
    );
    let st = status_json(pipeline);
    assert_eq!(
        st["stages"]["regress"]["pid"].as_u64().unwrap(),
        old,
        "old regress still serves"
    );
    down(pipeline, &mut up);
    let seqs: Vec<u64> = log_lines(&log)
        .iter()
        .map(|l| l["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "nothing lost");
}

/// The built-in robot profile as `x2c-actuate --print-profile` prints it.
fn profile_json() -> serde_json::Value {
    serde_json::from_slice(
        &std::process::Command::new(
            std::path::Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-actuate"),
        )
        .arg("--print-profile")
        .output()
        .unwrap()
        .stdout,
    )
    .unwrap()
}

/// Every tick the actuator sent, as written by a `jsonl:` link: (t_ms, command in canonical
/// order).
fn ticks(path: &std::path::Path) -> Vec<(f64, Vec<f64>)> {
    let controls = x2c_shared::schema::controls();
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| {
            let cmd = controls
                .iter()
                .map(|c| v["controls"][c.name].as_f64().unwrap())
                .collect();
            (v["t_ms"].as_f64().unwrap(), cmd)
        })
        .collect()
}

#[test]
fn swapping_actuate_mid_stream_continues_the_commands_within_the_velocity_limit() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("swap-act");
    let dir = scratch("swapact");
    let model = repo().join("models/x2c-untrained-tiny.onnx");
    let link = |name: &str| format!("link = \"jsonl:{}\"\n", dir.join(name).display());
    let cfg_a = write_config_with(
        &dir,
        pipeline,
        &model,
        0,
        60.0,
        "lossless",
        &link("ticks-a.jsonl"),
    );
    let dir_b = dir.join("b");
    std::fs::create_dir_all(&dir_b).unwrap();
    let cfg_b = write_config_with(
        &dir_b,
        pipeline,
        &model,
        0,
        60.0,
        "lossless",
        &link("ticks-b.jsonl"),
    );
    let (ticks_a, ticks_b) = (dir.join("ticks-a.jsonl"), dir.join("ticks-b.jsonl"));
    let mut up = spawn_up(&cfg_a);
    assert!(
        wait_until(Duration::from_secs(60), || ticks(&ticks_a).len() > 60
            && log_lines(&dir.join("actuate.jsonl")).len() > 30),
        "never ran"
    );
    let out = x2c()
        .args(["swap", "actuate", "--pipeline", pipeline, "--config"])
        .arg(&cfg_b)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "swap failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let msg = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(msg.contains("swapped actuate"), "{msg}");
    assert!(
        wait_until(Duration::from_secs(60), || ticks(&ticks_b).len() > 60),
        "the replacement never ticked"
    );
    let st = status_json(pipeline);
    assert_eq!(st["stages"]["actuate"]["generation"], 1, "{st}");
    down(pipeline, &mut up);

    // One command stream: the old actuator's ticks, then the replacement's.
    let (a, b) = (ticks(&ticks_a), ticks(&ticks_b));
    let profile = profile_json();
    let controls = x2c_shared::schema::controls();
    let dt_s = 1.0 / 50.0; // the default actuate.rate_hz; every tick moves by the nominal dt
    let vmax: Vec<f64> = controls
        .iter()
        .map(|c| profile[c.name]["max_velocity"].as_f64().unwrap())
        .collect();
    let neutral: Vec<f64> = controls
        .iter()
        .map(|c| profile[c.name]["neutral"].as_f64().unwrap())
        .collect();
    let all: Vec<&(f64, Vec<f64>)> = a.iter().chain(b.iter()).collect();
    for (k, w) in all.windows(2).enumerate() {
        for (i, c) in controls.iter().enumerate() {
            let step = (w[1].1[i] - w[0].1[i]).abs();
            assert!(
                step <= vmax[i] * dt_s * (1.0 + 1e-6) + 1e-9,
                "tick {k}{}: {} steps {step} > {} x {dt_s}",
                if k + 1 == a.len() {
                    " (the handover)"
                } else {
                    ""
                },
                c.name,
                vmax[i]
            );
        }
    }
    // The handover was not at neutral, so a replacement that cold-started from neutral (or
    // from anything but the old command) would have failed the check above.
    let last_a = &a.last().unwrap().1;
    let off_neutral = (0..controls.len())
        .map(|i| (last_a[i] - neutral[i]).abs() / (vmax[i] * dt_s))
        .fold(0.0, f64::max);
    assert!(
        off_neutral > 2.0,
        "handed over {off_neutral:.2} steps from neutral: the check would not see a jump"
    );
    let gap_ms = b[0].0 - a.last().unwrap().0;
    eprintln!(
        "handover: {} ticks old, {} new, {gap_ms:.1} ms without frames, {off_neutral:.1} max steps from neutral",
        a.len(),
        b.len()
    );
    // The replacement continued the set's log and the control stream has no hole.
    let log = std::fs::read_to_string(dir_b.join("actuate.jsonl")).unwrap();
    assert!(log.contains("\"start\":\"handover\""), "{log:.300}");
    let mut seqs: Vec<u64> = log_lines(&dir.join("actuate.jsonl"))
        .iter()
        .chain(log_lines(&dir_b.join("actuate.jsonl")).iter())
        .map(|l| l["seq"].as_u64().unwrap())
        .collect();
    seqs.sort_unstable();
    seqs.dedup();
    let max = *seqs.last().unwrap();
    assert_eq!(seqs.len() as u64, max + 1, "a control vector went missing");
}

#[test]
fn repeated_crashes_stop_the_set_after_the_limit_with_the_robot_at_neutral() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("crashes");
    let dir = scratch("crashes");
    let cfg = write_config_with(
        &dir,
        pipeline,
        &repo().join("models/x2c-untrained-tiny.onnx"),
        0,
        60.0,
        "lossless",
        &format!(
            "link = \"jsonl:{}\"\n\n[supervisor]\nmax_restarts = 1\n",
            dir.join("ticks.jsonl").display()
        ),
    );
    let mut up = spawn_up(&cfg);
    let log = dir.join("actuate.jsonl");
    let mut st = serde_json::Value::Null;
    for generation in 0..2u64 {
        assert!(
            wait_until(Duration::from_secs(60), || {
                st = status_json(pipeline);
                st["stages"]["regress"]["generation"] == generation
                    && st["stages"]["regress"]["alive"] == true
                    && st["stages"]["regress"]["state"] == "running"
            }),
            "regress generation {generation} never ran: {st}"
        );
        let before = log_lines(&log).len();
        assert!(
            wait_until(Duration::from_secs(60), || log_lines(&log).len()
                > before + 20),
            "no control vectors"
        );
        let pid = st["stages"]["regress"]["pid"].as_u64().unwrap();
        // SAFETY: kill(2) on a pid this test started; no memory is involved.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    }
    // The second crash is past the limit: the set stops, the actuator easing to neutral first.
    assert!(
        wait_until(Duration::from_secs(60), || up
            .0
            .try_wait()
            .unwrap()
            .is_some()),
        "x2c up did not stop after the second crash"
    );
    let stop = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v["event"] == "stop")
        .expect("the actuator ran its stop sequence");
    assert_eq!(stop["reached_neutral"], true, "{stop}");
    let profile = profile_json();
    let t = ticks(&dir.join("ticks.jsonl"));
    let controls = x2c_shared::schema::controls();
    let neutral: Vec<f64> = controls
        .iter()
        .map(|c| profile[c.name]["neutral"].as_f64().unwrap())
        .collect();
    let off = |cmd: &Vec<f64>| {
        cmd.iter()
            .zip(&neutral)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    assert!(
        t.iter().any(|(_, c)| off(c) > 0.01),
        "the robot was away from neutral before the stop"
    );
    assert!(off(&t.last().unwrap().1) < 1e-6, "last frame is neutral");
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
}
