//! Exit codes (README, "Exit codes"; `x2c_shared::exit`): a permanent configuration error exits
//! 78 and is not retried by the supervisor; a closed stdout exits 0 quietly.

use crate::common;

use std::io::{BufRead, BufReader};
use std::process::Stdio;
use std::time::Duration;

use common::*;

/// `x2c up` with its stderr in a file; killed when dropped.
fn spawn_up_logged(cfg: &std::path::Path, err: &std::path::Path) -> KillOnDrop {
    x2c()
        .arg("up")
        .arg("--config")
        .arg(cfg)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(err).unwrap())
        .spawn()
        .map(KillOnDrop)
        .unwrap()
}

fn wait_exit(up: &mut KillOnDrop) -> std::process::ExitStatus {
    let mut status = None;
    assert!(
        wait_until(Duration::from_secs(90), || {
            status = up.0.try_wait().unwrap();
            status.is_some()
        }),
        "x2c up did not exit"
    );
    status.unwrap()
}

#[test]
fn a_missing_model_at_start_exits_78_naming_the_file() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("x78start");
    let dir = scratch("x78start");
    let model = dir.join("no-such-model.onnx");
    let cfg = write_config(&dir, pipeline, &model, 0, 30.0, "lossless");
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.arg("up").arg("--config").arg(&cfg);
            c
        },
        Duration::from_secs(90),
    );
    assert_eq!(out.status.code(), Some(78), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains("ERROR") && last.contains(&model.display().to_string()),
        "last line names the file: {stderr}"
    );
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
}

#[test]
fn a_model_deleted_under_a_running_set_stops_it_with_78_after_one_restart_attempt() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("x78run");
    let dir = scratch("x78run");
    // A copy of the shipped fixture model that the test may delete.
    let model = dir.join("model.onnx");
    std::fs::copy(repo().join("models/x2c-untrained-tiny.onnx"), &model).unwrap();
    let cfg = write_config(&dir, pipeline, &model, 0, 30.0, "lossless");
    let err = dir.join("up.stderr");
    let mut up = spawn_up_logged(&cfg, &err);
    let mut st = serde_json::Value::Null;
    assert!(
        wait_until(Duration::from_secs(90), || {
            st = status_json(pipeline);
            st["stages"]["regress"]["state"] == "running"
        }),
        "regress never ran: {st}"
    );
    let pid = st["stages"]["regress"]["pid"].as_u64().unwrap();
    std::fs::remove_file(&model).unwrap();
    // SAFETY: kill(2) on a pid this test started; no memory is involved.
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    let status = wait_exit(&mut up);
    assert_eq!(status.code(), Some(78), "x2c up's own exit code");
    let text = std::fs::read_to_string(&err).unwrap();
    // One restart was tried (its process found the file gone and exited 78), none after it.
    let attempts = text
        .lines()
        .filter(|l| {
            l.contains("stage=\"regress\"") && l.contains("ERROR") && l.contains("file not found")
        })
        .count();
    assert_eq!(attempts, 1, "one replacement tried, not retried:\n{text}");
    assert!(!text.contains("restarted as pid"), "{text}");
    let last = text.lines().last().unwrap_or_default();
    assert!(
        last.contains("ERROR") && last.contains(&model.display().to_string()),
        "one line naming the file: {text}"
    );
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
}

/// Reads one line of `cmd`'s stdout, closes the pipe (as `head -n 1` does) and returns the
/// exit status and stderr.
fn first_line_then_close(
    mut cmd: std::process::Command,
) -> (String, std::process::ExitStatus, String) {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    {
        let stdout = child.stdout.take().unwrap();
        BufReader::new(stdout).read_line(&mut line).unwrap();
    } // the read end is closed here
    let out = {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(child.wait_with_output());
        });
        rx.recv_timeout(Duration::from_secs(30))
            .expect("exits once its stdout is closed")
            .unwrap()
    };
    (
        line,
        out.status,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn print_profile_into_a_closed_pipe_exits_0_quietly() {
    let mut cmd = std::process::Command::new(
        std::path::Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-actuate"),
    );
    cmd.arg("--print-profile");
    let (line, status, stderr) = first_line_then_close(cmd);
    assert_eq!(line.trim(), "{");
    assert_eq!(status.code(), Some(0), "stderr: {stderr}");
    assert_eq!(stderr, "");
}

#[test]
fn monitor_json_into_a_closed_pipe_exits_0_quietly() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("xpipe");
    let dir = scratch("xpipe");
    let cfg = write_config(
        &dir,
        pipeline,
        &repo().join("models/x2c-untrained-tiny.onnx"),
        0,
        30.0,
        "lossless",
    );
    let _up = spawn_up(&cfg);
    assert!(
        wait_until(Duration::from_secs(90), || {
            status_json(pipeline)["stages"]["actuate"]["state"] == "running"
        }),
        "the set never ran"
    );
    let mut cmd = x2c();
    cmd.args(["monitor", "--json", "--pipeline", pipeline]);
    let (line, status, stderr) = first_line_then_close(cmd);
    assert!(line.starts_with('{'), "{line}");
    assert_eq!(status.code(), Some(0), "stderr: {stderr}");
    assert_eq!(stderr, "");
}
