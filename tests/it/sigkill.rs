//! A stage killed with SIGKILL: `x2c up` notices, reports which one, stops the set cleanly
//! (no orphan process), and the next start finds no stale shared memory.

use crate::common;

use std::process::Stdio;
use std::time::Duration;

use common::*;

#[test]
fn sigkilled_stage_stops_the_set_cleanly_and_restart_is_clean() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("sigkill");
    let dir = scratch("sigkill");
    // Restarts off: this test is about stopping cleanly (restarts: tests/it/supervise.rs).
    let no_restart = "\n[supervisor]\nmax_restarts = 0\n";
    let cfg = write_config_with(
        &dir,
        pipeline,
        &fixture_model("constant-neutral.onnx"),
        0,
        60.0,
        "lossless",
        no_restart,
    );
    let mut up = x2c()
        .arg("up")
        .arg("--config")
        .arg(&cfg)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .map(KillOnDrop)
        .unwrap();

    // Wait until frames flow all the way to the actuator.
    let mut st = serde_json::Value::Null;
    let flowing = wait_until(Duration::from_secs(60), || {
        st = status_json(pipeline);
        st["up"] == true && st["stages"]["actuate"]["frames_in"].as_u64().unwrap_or(0) > 10
    });
    assert!(flowing, "pipeline never ran: {st}");
    assert_eq!(
        st["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|n| n["alive"] == true)
            .count(),
        5,
        "4 stages + supervisor: {st}"
    );
    assert!(st["shm"]["mapped_bytes"].as_u64().unwrap() > 0);
    for s in ["capture", "warp", "regress", "actuate"] {
        assert!(
            st["stages"][s]["rss_bytes"].as_u64().unwrap() > 0,
            "{s}: {st}"
        );
        assert_eq!(
            st["stages"][s]["responds"], true,
            "{s} answers ping on its control channel: {st}"
        );
        assert_eq!(st["stages"][s]["alive"], true);
    }
    let pids: Vec<u32> = ["capture", "warp", "regress", "actuate"]
        .iter()
        .map(|s| st["stages"][s]["pid"].as_u64().unwrap() as u32)
        .collect();
    let regress = pids[2];

    // SAFETY: kill(2) on a pid this test started; no memory is involved.
    unsafe { libc::kill(regress as i32, libc::SIGKILL) };
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = up.stderr.take().unwrap();
    std::thread::spawn(move || {
        let mut s = String::new();
        use std::io::Read;
        let mut stderr = stderr;
        let _ = stderr.read_to_string(&mut s);
        let _ = tx.send(s);
    });
    let stderr = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("x2c up did not exit after the kill");
    let status = up.wait().unwrap();
    assert!(!status.success());
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains(&format!(
            "stage regress (pid {regress}) was killed by signal 9"
        )),
        "{stderr}"
    );
    for p in &pids {
        assert!(!alive(*p), "orphan stage process {p}");
    }
    assert!(
        stale_shm(pipeline).is_empty(),
        "stale shared memory after the kill: {:?}",
        stale_shm(pipeline)
    );
    let st = status_json(pipeline);
    assert_eq!(st["up"], false);
    assert!(
        st["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|n| n["alive"] == false)
            && st["nodes"].as_array().unwrap().is_empty(),
        "dead nodes reaped: {st}"
    );

    // The same pipeline starts again and delivers every frame.
    std::fs::remove_file(dir.join("actuate.jsonl")).unwrap();
    let cfg2 = write_config(
        &dir,
        pipeline,
        &fixture_model("constant-neutral.onnx"),
        40,
        0.0,
        "lossless",
    );
    let err2 = std::fs::File::create(dir.join("up2.stderr")).unwrap();
    let mut up2 = x2c()
        .arg("up")
        .arg("--config")
        .arg(&cfg2)
        .stderr(err2)
        .stdout(Stdio::null())
        .spawn()
        .map(KillOnDrop)
        .unwrap();
    let log = dir.join("actuate.jsonl");
    let done = wait_until(Duration::from_secs(60), || {
        std::fs::read_to_string(&log)
            .is_ok_and(|s| s.lines().filter(|l| l.contains("\"seq\"")).count() == 40)
    });
    let up2_err = std::fs::read_to_string(dir.join("up2.stderr")).unwrap_or_default();
    assert!(done, "restart did not deliver the frames: {up2_err}");
    let out = x2c()
        .args(["down", "--pipeline", pipeline])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(up2.wait().unwrap().success());
    let seqs: Vec<u64> = read_log(&log).iter().map(|l| l.1).collect();
    assert_eq!(seqs, (0..40).collect::<Vec<_>>());
    assert!(stale_shm(pipeline).is_empty());
}
