//! Sessions as MCAP files (`x2c record --mcap`, `x2c demo --mcap`, `x2c session info`), read
//! back by the field's own reader (the `mcap` Python package, `scripts/check_session.py`) as
//! well as by x2c.

use crate::common;

use std::path::Path;
use std::time::Duration;

use common::*;

/// `scripts/check_session.py FILE`, parsed.
fn check(file: &Path) -> serde_json::Value {
    let out = run_with_timeout(
        {
            let mut c = std::process::Command::new(python());
            c.arg(repo().join("scripts/check_session.py")).arg(file);
            c
        },
        Duration::from_secs(300),
    );
    assert!(
        out.status.success(),
        "check_session.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    last_json_line(&out)
}

fn ids(v: &serde_json::Value) -> Vec<(u64, u64)> {
    v.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some((p[0].as_u64()?, p[1].as_u64()?)))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_lossless_demo_session_holds_every_frame_vector_and_tick_and_the_mcap_package_reads_it() {
    let _machine = machine(Share::Whole);
    let pipeline = unique_pipeline("mcap");
    let dir = scratch("mcap");
    let file = dir.join("s.mcap");
    let frames = 300u64;
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.args(["demo", "--frames", &frames.to_string(), "--json", "--pipeline", &pipeline])
                .arg("--mcap")
                .arg(&file);
            c
        },
        Duration::from_secs(400),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report = last_json_line(&out);
    assert_eq!(report["controls_actuated"], frames);
    let rec = &report["video"]["session"];
    assert_eq!(rec["messages"]["/capture/image"], frames, "{rec}");

    let c = check(&file);
    assert_eq!(c["summary"], true, "{c}");
    for topic in ["/capture/image", "/warp/image", "/regress/controls", "/capture/truth"] {
        let ch = &c["channels"][topic];
        assert_eq!(ch["messages"], frames, "{topic}: {ch}");
        assert_eq!(c["summary_counts"][topic], frames, "{topic}");
    }
    // Every message validates against its channel's schema (images too: a few of them is
    // enough for their schema, and `bad_size` checks every image's pixels), and every channel's
    // log times run forward.
    for (topic, ch) in c["channels"].as_object().expect("channels") {
        assert_eq!(ch["invalid"], 0, "{topic}: {ch}");
        assert_eq!(ch["monotonic"], true, "{topic}");
        assert_eq!(ch["message_encoding"], "json", "{topic}");
        assert_eq!(ch["schema_encoding"], "jsonschema", "{topic}");
    }
    assert_eq!(c["channels"]["/capture/image"]["schema"], "foxglove.RawImage");
    assert_eq!(c["channels"]["/events"]["schema"], "foxglove.Log");
    // The same frames on both image channels and behind the vectors: seq 0..frames of one
    // stream each, nothing left out.
    let camera = ids(&c["images"]["/capture/image"]["ids"]);
    let warped = ids(&c["images"]["/warp/image"]["ids"]);
    let vectors = ids(&c["control_ids"]);
    assert_eq!(camera.len() as u64, frames);
    assert_eq!(
        camera.iter().map(|p| p.1).collect::<Vec<_>>(),
        (0..frames).collect::<Vec<_>>()
    );
    assert_eq!(camera, warped);
    assert_eq!(camera, vectors);
    for topic in ["/capture/image", "/warp/image"] {
        assert_eq!(c["images"][topic]["bad_size"], 0, "{topic}");
    }
    // Every tick the actuator counted up to its last telemetry in the file is in the file.
    let t = &c["ticks"];
    assert_eq!(t["gaps"], 0, "{t}");
    assert!(t["last_telemetry_ticks"].as_u64().unwrap_or(0) > 0, "{t}");
    assert_eq!(t["in_file_below_it"], t["last_telemetry_ticks"], "{t}");
    // What the recorder kept: nothing dropped, nothing lost, every channel seen.
    let end = &c["metadata"]["x2c.recording"];
    assert_eq!(end["dropped_total"], "0", "{end}");
    assert_eq!(end["lost_total"], "0", "{end}");
    assert_eq!(end["not_seen"], "", "{end}");
    assert_eq!(c["metadata"]["x2c.session"]["pipeline"], pipeline.as_str());

    // x2c's own reader agrees.
    let info = run_with_timeout(
        {
            let mut c = x2c();
            c.args(["session", "info", "--json"]).arg(&file);
            c
        },
        Duration::from_secs(120),
    );
    assert!(info.status.success(), "{}", String::from_utf8_lossy(&info.stderr));
    let i = last_json_line(&info);
    assert_eq!(i["summary"], true);
    assert!(i["cut"].is_null());
    let by_topic = |t: &str| {
        i["channels"]
            .as_array()
            .and_then(|a| a.iter().find(|c| c["topic"] == t).cloned())
            .unwrap_or_default()
    };
    assert_eq!(by_topic("/warp/image")["messages"], frames);
    assert_eq!(by_topic("/warp/image")["missing_ids"], 0);
    assert_eq!(by_topic("/actuate/ticks")["missing_ids"], 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_recorder_killed_mid_session_leaves_a_file_that_reads_up_to_the_cut_and_a_non_mcap_file_exits_78() {
    let _machine = machine(Share::Half);
    let pipeline = unique_pipeline("mcap-kill");
    let dir = scratch("mcap-kill");
    // An endless synthetic source: the recorder is killed while the set runs.
    let cfg = write_config(&dir, &pipeline, &fixture_model("constant-neutral.onnx"), 0, 30.0, "lossless");
    let mut up = spawn_up(&cfg);
    let file = dir.join("killed.mcap");
    let mut rec = KillOnDrop(
        x2c()
            .args(["record", "--pipeline", &pipeline])
            .arg("--mcap")
            .arg(&file)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("x2c record"),
    );
    // Several chunks written (each about one 128x128 frame message at least: 1 MiB
    // uncompressed), then SIGKILL: no summary, no end record.
    assert!(
        wait_until(Duration::from_secs(120), || std::fs::metadata(&file)
            .map(|m| m.len() > 300_000)
            .unwrap_or(false)),
        "the recorder wrote no chunk within 120 s"
    );
    // SAFETY: kill(2) on a pid this test started.
    unsafe { libc::kill(rec.id() as i32, libc::SIGKILL) };
    let _ = rec.wait();
    down(&pipeline, &mut up);

    let info = run_with_timeout(
        {
            let mut c = x2c();
            c.args(["session", "info", "--json"]).arg(&file);
            c
        },
        Duration::from_secs(120),
    );
    assert!(info.status.success(), "{}", String::from_utf8_lossy(&info.stderr));
    let i = last_json_line(&info);
    assert_eq!(i["summary"], false, "{i}");
    assert!(i["cut"].is_string(), "{i}");
    assert!(i["messages"].as_u64().unwrap_or(0) > 10, "{i}");
    assert!(i["metadata"]["x2c.recording"].is_null(), "{i}");
    assert_eq!(i["metadata"]["x2c.session"]["pipeline"], pipeline.as_str());
    let stderr = String::from_utf8_lossy(&info.stderr);
    assert!(stderr.contains("no summary"), "{stderr}");
    // The people's view says so in its first line.
    let human = run_with_timeout(
        {
            let mut c = x2c();
            c.args(["session", "info"]).arg(&file);
            c
        },
        Duration::from_secs(120),
    );
    let text = String::from_utf8_lossy(&human.stdout);
    assert!(text.lines().next().unwrap_or("").contains("NO SUMMARY"), "{text}");

    // A file that is not MCAP: one line, exit 78.
    let not = dir.join("notes.mcap");
    std::fs::write(&not, "this is not a session\n").expect("write");
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.args(["session", "info"]).arg(&not);
            c
        },
        Duration::from_secs(60),
    );
    assert_eq!(out.status.code(), Some(78), "{}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not an MCAP file"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
