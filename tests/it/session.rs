//! Sessions as MCAP files (`x2c record --mcap`, `x2c demo --mcap`, `x2c session info`), read
//! back by the field's own reader (the `mcap` Python package, `scripts/check_session.py`) as
//! well as by x2c.

use crate::common;

use std::path::Path;
use std::time::Duration;

use common::*;

/// `scripts/check_session.py FILE [ARGS]`, parsed.
fn check_with(file: &Path, args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = run_with_timeout(
        {
            let mut c = std::process::Command::new(python());
            c.arg(repo().join("scripts/check_session.py"))
                .arg(file)
                .args(args);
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

/// `x2c session info --json FILE`: its report, and the whole output (it must succeed).
fn session_info(file: &Path) -> (serde_json::Value, std::process::Output) {
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.args(["session", "info", "--json"]).arg(file);
            c
        },
        Duration::from_secs(120),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    (last_json_line(&out), out)
}

/// `x2c-actuate --replay FILE --sink jsonl:OUT`.
fn actuate_replay(file: &Path, out: &Path) -> std::process::Output {
    run_with_timeout(
        {
            let mut c = std::process::Command::new(
                Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-actuate"),
            );
            c.arg("--replay")
                .arg(file)
                .arg("--sink")
                .arg(format!("jsonl:{}", out.display()));
            c
        },
        Duration::from_secs(300),
    )
}

fn check(file: &Path) -> serde_json::Value {
    check_with(file, &[])
}

/// Ids skipped within each stream of `played` (in order): what a recorder of them counts lost
/// although none was published.
fn gaps(played: &[(u64, u64)]) -> u64 {
    let mut last = std::collections::HashMap::new();
    played
        .iter()
        .map(|&(stream, seq)| match last.insert(stream, seq) {
            Some(prev) if seq > prev + 1 => seq - prev - 1,
            _ => 0,
        })
        .sum()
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
            c.args([
                "demo",
                "--frames",
                &frames.to_string(),
                "--json",
                "--pipeline",
                &pipeline,
            ])
            .arg("--mcap")
            .arg(&file);
            c
        },
        Duration::from_secs(400),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = last_json_line(&out);
    assert_eq!(report["controls_actuated"], frames);
    let rec = &report["video"]["session"];
    assert_eq!(rec["messages"]["/capture/image"], frames, "{rec}");

    let c = check(&file);
    assert_eq!(c["summary"], true, "{c}");
    for topic in [
        "/capture/image",
        "/warp/image",
        "/regress/controls",
        "/capture/truth",
    ] {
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
    assert_eq!(
        c["channels"]["/capture/image"]["schema"],
        "foxglove.RawImage"
    );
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
    let (i, _) = session_info(&file);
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
}

#[test]
fn a_recorder_killed_mid_session_leaves_a_file_that_reads_up_to_the_cut_and_a_non_mcap_file_exits_78(
) {
    let _machine = machine(Share::Half);
    let pipeline = unique_pipeline("mcap-kill");
    let dir = scratch("mcap-kill");
    // An endless synthetic source: the recorder is killed while the set runs.
    let cfg = write_config(
        &dir,
        &pipeline,
        &fixture_model("constant-neutral.onnx"),
        0,
        30.0,
        "lossless",
    );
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

    let (i, info) = session_info(&file);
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
    assert!(
        text.lines().next().unwrap_or("").contains("NO SUMMARY"),
        "{text}"
    );

    // The replay uses what is readable, and says the summary is missing.
    let replay_out = dir.join("replay.jsonl");
    let out = actuate_replay(&file, &replay_out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("no summary"), "{stderr}");
    assert!(link_ticks(&replay_out).len() > 10, "{stderr}");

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
    assert_eq!(
        out.status.code(),
        Some(78),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not an MCAP file"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

/// `x2c demo --frames N --mcap FILE`, lossless: its recorder's session report (`x2c record
/// --json`'s `session`); panics unless it succeeded.
fn demo_session(pipeline: &str, file: &Path, frames: u64) -> serde_json::Value {
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.args([
                "demo",
                "--frames",
                &frames.to_string(),
                "--json",
                "--pipeline",
                pipeline,
            ])
            .arg("--mcap")
            .arg(file);
            c
        },
        Duration::from_secs(400),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    last_json_line(&out)["video"]["session"].clone()
}

/// Frames of `topic` a recorder did not write though they were published: overwritten on the
/// side channel before its reader took them (`lost`), or more than its writer's queue held
/// (`dropped`). The recorder never holds the set up, so a loaded machine can lose a few; what
/// it loses it must count.
fn not_recorded(session: &serde_json::Value, topic: &str) -> u64 {
    let n = |k: &str| session[k][topic].as_u64().unwrap_or(0);
    n("lost") + n("dropped")
}

#[test]
fn a_recorded_session_replays_into_a_set_with_another_model_and_through_the_envelope_alone() {
    let _machine = machine(Share::Whole);
    let recorded = unique_pipeline("mcap-rec");
    let dir = scratch("mcap-replay");
    let original = dir.join("s.mcap");
    let published = 300u64;
    let session0 = demo_session(&recorded, &original, published);
    let ticks_path = dir.join("recorded-ticks.jsonl");
    let before = check_with(&original, &["--ticks-out".as_ref(), ticks_path.as_os_str()]);

    // 1. The recorded frames into a set with another model (a constant one): its recorder
    // subscribes first, then the set starts and plays every frame (lossless).
    let pipeline = unique_pipeline("mcap-play");
    let cfg = write_config_with(
        &dir,
        &pipeline,
        &fixture_model("constant-neutral.onnx"),
        0,
        30.0,
        "lossless",
        "",
    );
    let text = std::fs::read_to_string(&cfg)
        .expect("config")
        .replace(
            "source = \"synthetic\"",
            &format!(
                "source = \"mcap\"\nmcap = {:?}",
                original.display().to_string()
            ),
        )
        // The demo's frame size: every stage sizes its memory from the config.
        .replace("width = 128\nheight = 128", "width = 512\nheight = 512");
    std::fs::write(&cfg, text).expect("config");
    let replayed = dir.join("r.mcap");
    let mut rec = x2c()
        .args([
            "record",
            "--json",
            "--until-stale-ms",
            "600",
            "--pipeline",
            &pipeline,
        ])
        .arg("--mcap")
        .arg(&replayed)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("x2c record");
    let mut lines =
        std::io::BufRead::lines(std::io::BufReader::new(rec.stdout.take().expect("stdout")));
    let first = lines.next().and_then(Result::ok).unwrap_or_default();
    assert!(first.contains("\"recording\""), "{first}");
    let mut up = spawn_up(&cfg);
    let mut status = None;
    let ended = wait_until(Duration::from_secs(300), || {
        status = rec.try_wait().ok().flatten();
        status.is_some()
    });
    if !ended {
        let _ = rec.kill();
        panic!("x2c record did not end within 300 s (the replayed set never went stale?)");
    }
    assert!(
        status.is_some_and(|s| s.success()),
        "x2c record: {status:?}"
    );
    let session1 = lines
        .map_while(Result::ok)
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(&l).ok())
        .last()
        .map(|r| r["session"].clone())
        .unwrap_or_default();
    down(&pipeline, &mut up);
    let after = check(&replayed);
    // The original holds every frame the demo published but those its recorder counted as
    // not recorded; the replay plays exactly those it holds.
    let h0 = before["images"]["/capture/image"]["sha256"]
        .as_object()
        .cloned()
        .unwrap_or_default();
    let h1 = after["images"]["/capture/image"]["sha256"]
        .as_object()
        .cloned()
        .unwrap_or_default();
    let missed0 = not_recorded(&session0, "/capture/image");
    assert_eq!(
        h0.len() as u64 + missed0,
        published,
        "the original: {} frames + {missed0} counted not recorded; {session0}",
        h0.len()
    );
    assert!(
        h0.len() as u64 * 10 >= published * 9,
        "the original holds {} of {published} frames",
        h0.len()
    );
    let frames = h0.len() as u64;
    let played: Vec<(u64, u64)> = ids(&before["control_ids"])
        .into_iter()
        .filter(|(s, q)| h0.contains_key(&format!("{s}:{q}")))
        .collect();
    let log = log_lines(&dir.join("actuate.jsonl"));
    assert_eq!(log.len() as u64, frames, "vectors out of the replayed set");
    let logged: Vec<(u64, u64)> = log
        .iter()
        .map(|v| {
            (
                v["stream_id"].as_u64().unwrap_or(0),
                v["seq"].as_u64().unwrap_or(0),
            )
        })
        .collect();
    assert_eq!(
        logged, played,
        "the replayed set's vectors name the frames played, in order"
    );
    // The same frames, by id and by pixel, in the replay's recording: each one it holds is the
    // original's, and it counted each one it does not. (Its count of those lost is of gaps in
    // the ids, so it counts as well the gaps of the original: the replay skips those ids.)
    let skipped = gaps(&played);
    let missed1 = not_recorded(&session1, "/capture/image");
    let differ: Vec<&String> = h1
        .iter()
        .filter(|(k, v)| h0.get(*k) != Some(*v))
        .map(|(k, _)| k)
        .collect();
    assert!(
        differ.is_empty(),
        "replayed frames differ from (or are not among) the recorded ones: {differ:?}"
    );
    assert_eq!(
        h1.len() as u64 + missed1,
        frames + skipped,
        "the replay's recording: {} frames + {missed1} counted not recorded, of {frames} played \
         ({skipped} ids skipped); {session1}",
        h1.len()
    );
    let recorded1 = ids(&after["control_ids"]);
    let missed_vectors = not_recorded(&session1, "/regress/controls");
    assert_eq!(
        recorded1.len() as u64 + missed_vectors,
        frames + skipped,
        "the replay's recording: {} vectors + {missed_vectors} lost, of {frames} played \
         ({skipped} ids skipped); {session1}",
        recorded1.len()
    );
    let mut rest = logged.iter();
    assert!(
        recorded1.iter().all(|id| rest.any(|l| l == id)),
        "the replay's recorded vectors are the replayed set's, in order"
    );
    assert_ne!(
        after["channels"]["/regress/controls"],
        serde_json::Value::Null,
        "the replayed set's vectors were recorded"
    );

    // 2. The envelope alone, from the vectors and arrivals of a copy without the tick channel:
    // the recorded ticks' commands again (same built-in profile, same 50 Hz).
    let stripped = dir.join("no-ticks.mcap");
    let out = run_with_timeout(
        {
            let mut c = std::process::Command::new(python());
            c.arg(repo().join("scripts/strip_session.py"))
                .arg(&original)
                .arg(&stripped)
                .args(["--drop", "/actuate/ticks"]);
            c
        },
        Duration::from_secs(300),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(check(&stripped)["channels"]["/actuate/ticks"].is_null());
    let replay_out = dir.join("replay.jsonl");
    let out = actuate_replay(&stripped, &replay_out);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let replay = link_ticks(&replay_out);
    let names: Vec<&str> = x2c_shared::schema::names().collect();
    let mut compared = 0;
    let mut worst = 0.0f64;
    for line in std::fs::read_to_string(&ticks_path).expect("ticks").lines() {
        let v: serde_json::Value = serde_json::from_str(line).expect("tick line");
        let tick = v["tick"].as_u64().expect("tick");
        let (cmd, _) = replay
            .get(&tick)
            .unwrap_or_else(|| panic!("the replay has no tick {tick}"));
        for (i, n) in names.iter().enumerate() {
            let live = v["command"][*n].as_f64().expect("value");
            worst = worst.max((live - cmd[i]).abs());
        }
        compared += 1;
    }
    assert!(compared as u64 >= frames, "only {compared} ticks recorded");
    assert!(
        worst <= 1e-6,
        "replayed commands differ by up to {worst} over {compared} ticks"
    );
}

#[test]
fn the_live_view_speaks_foxglove_websocket_read_only_and_frames_stay_on_loopback() {
    let _machine = machine(Share::Half);
    let pipeline = unique_pipeline("foxglove");
    let dir = scratch("foxglove");
    let cfg = write_config(
        &dir,
        &pipeline,
        &fixture_model("constant-neutral.onnx"),
        0,
        30.0,
        "lossless",
    );
    let mut up = spawn_up(&cfg);
    let mut server = KillOnDrop(
        x2c()
            .args([
                "monitor",
                "--pipeline",
                &pipeline,
                "--foxglove",
                "127.0.0.1:0",
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("x2c monitor --foxglove"),
    );
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(
        server.0.stdout.take().expect("stdout"),
    ));
    let first = lines.next().and_then(Result::ok).unwrap_or_default();
    let serving: serde_json::Value =
        serde_json::from_str(&first).unwrap_or_else(|e| panic!("{e}: {first}"));
    let addr = serving["address"].as_str().expect("address").to_string();
    let out = run_with_timeout(
        {
            let mut c = std::process::Command::new(python());
            c.arg(repo().join("scripts/foxglove_client.py"))
                .arg(format!("ws://{addr}"))
                .args([
                    "--topic",
                    "/regress/controls",
                    "--topic",
                    "/actuate/ticks",
                    "--count",
                    "100",
                ]);
            c
        },
        Duration::from_secs(300),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c = last_json_line(&out);
    assert_eq!(c["subprotocol"], "foxglove.websocket.v1");
    assert_eq!(
        c["server_info"]["capabilities"],
        serde_json::json!([]),
        "{c}"
    );
    assert_eq!(c["channels"]["/regress/controls"], "x2c.ControlVector");
    assert_eq!(c["channels"]["/actuate/ticks"], "x2c.Tick");
    assert!(
        c["channels"]["/capture/image"].is_null(),
        "frames served without --frames"
    );
    for t in ["/regress/controls", "/actuate/ticks"] {
        assert!(c["received"][t].as_u64().unwrap_or(0) >= 100, "{t}: {c}");
        assert_eq!(c["invalid"][t], 0, "{t}");
    }
    assert_eq!(c["bad_frames"], 0);
    assert_eq!(c["timestamps_monotonic"], true);
    let refusals = c["publish_refusals"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    assert_eq!(refusals.len(), 3, "{c}");
    for r in &refusals {
        assert_eq!(r["level"], 2, "{r}");
        assert!(
            r["message"].as_str().unwrap_or("").contains("read-only"),
            "{r}"
        );
    }
    // SAFETY: kill(2) on a pid this test started.
    unsafe { libc::kill(server.id() as i32, libc::SIGTERM) };
    assert!(wait_until(Duration::from_secs(60), || matches!(
        server.try_wait(),
        Ok(Some(_))
    )));
    down(&pipeline, &mut up);

    // Refused before anything is opened: frames off loopback (even with --allow-remote), and
    // any address off loopback without --allow-remote.
    for args in [
        vec!["--foxglove", "0.0.0.0:0", "--allow-remote", "--frames"],
        vec!["--foxglove", "0.0.0.0:0", "--frames"],
        vec!["--foxglove", "0.0.0.0:0"],
    ] {
        let out = run_with_timeout(
            {
                let mut c = x2c();
                c.args(["monitor", "--pipeline", &pipeline]).args(&args);
                c
            },
            Duration::from_secs(60),
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(78), "{args:?}: {err}");
        assert!(err.contains("loopback"), "{args:?}: {err}");
    }
}

/// What `x2c demo --hosts 2 --mcap` recorded on the robot host (called by the two-host demo's
/// test, which makes the set): every vector that crossed (the bridge's recording copy), the
/// ground truth and the ticks; the frames, which do not cross, named as not seen, on both the
/// file's metadata and the recorder's report.
pub(crate) fn a_robot_host_session_holds_what_crossed_and_names_what_did_not(
    file: &Path,
    frames: u64,
) {
    let c = check(file);
    assert_eq!(c["summary"], true, "{c}");
    for topic in ["/regress/controls", "/capture/truth"] {
        assert_eq!(c["channels"][topic]["messages"], frames, "{topic}: {c}");
    }
    let vectors = ids(&c["control_ids"]);
    assert_eq!(
        vectors.iter().map(|p| p.1).collect::<Vec<_>>(),
        (0..frames).collect::<Vec<_>>()
    );
    for topic in ["/capture/image", "/warp/image"] {
        assert!(c["channels"][topic]["messages"].is_null(), "{topic}: {c}");
    }
    let t = &c["ticks"];
    assert_eq!(t["gaps"], 0, "{t}");
    assert_eq!(t["in_file_below_it"], t["last_telemetry_ticks"], "{t}");
    for (topic, ch) in c["channels"].as_object().expect("channels") {
        assert_eq!(ch["invalid"], 0, "{topic}: {ch}");
    }
    let meta = &c["metadata"];
    assert_eq!(meta["x2c.session"]["host"], "robot", "{meta}");
    let end = &meta["x2c.recording"];
    assert_eq!(end["lost_total"], "0", "{end}");
    let not_seen: Vec<&str> = end["not_seen"].as_str().unwrap_or("").split(',').collect();
    assert!(
        not_seen.contains(&"/capture/image") && not_seen.contains(&"/warp/image"),
        "{end}"
    );
    assert!(!not_seen.contains(&"/regress/controls"), "{end}");
}
