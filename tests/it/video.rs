//! `x2c demo --video`: the side-by-side video and its twin panel, held against what the
//! `jsonl:` link wrote at each tick.

use crate::common;

use std::path::Path;

use common::*;

fn crop(rgb: &[u8], w: usize, x: usize, y: usize, cw: usize, ch: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(3 * cw * ch);
    for row in y..y + ch {
        out.extend_from_slice(&rgb[3 * (row * w + x)..3 * (row * w + x + cw)]);
    }
    out
}

#[test]
fn demo_video_has_three_panels_and_its_twin_matches_the_links_command_at_each_tick() {
    let _machine = machine(Share::Whole);
    assert!(
        x2c_video::ffmpeg_available(),
        "the ffmpeg command is missing: scripts/setup.sh installs it (make test runs it)"
    );
    let pipeline = unique_pipeline("video");
    let dir = scratch("video");
    let video = dir.join("demo.mp4");
    let out = run_with_timeout(
        {
            let mut c = x2c();
            // 10 fps: the recorder renders and encodes every vector's frame with room to spare
            // on a loaded 2-core machine. It may drop frames rather than hold up the robot
            // (`left_out`); at the default 30 fps, with the other test of this file running
            // beside it, CI once saw 52 of 90 left out.
            c.args([
                "demo",
                "--frames",
                "90",
                "--fps",
                "10",
                "--json",
                "--pipeline",
                &pipeline,
            ])
            .arg("--video")
            .arg(&video);
            c
        },
        std::time::Duration::from_secs(300),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = last_json_line(&out);
    let rec = &report["video"];
    // One frame per control vector the actuator followed; the others it took but superseded
    // within a tick (a loaded machine can deliver two in one 20 ms tick) or refused: its log
    // marks them `commanded: false`, and the recorder must count exactly those.
    let not_commanded = std::fs::read_to_string(report["actuate_log"].as_str().unwrap())
        .unwrap()
        .lines()
        .filter(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["commanded"] == false)
        .count() as u64;
    assert_eq!(rec["not_followed"], not_commanded, "{rec}");
    // One frame per control vector followed, but those the recorder counts `left_out`: it never
    // holds the robot up, so on a loaded machine a camera frame can be overwritten on its side
    // channel before its reader takes it (CI once saw 1 of 90 at 10 fps). What it cannot show
    // it must count.
    let count = |k: &str| rec[k].as_u64().unwrap_or(u64::MAX);
    let (shown, left_out) = (count("vector_frames"), count("left_out"));
    assert_eq!(
        shown + not_commanded + left_out,
        90,
        "{shown} shown + {not_commanded} not followed + {left_out} left out, of 90 vectors: {rec}"
    );
    assert!(
        left_out * 10 <= 90,
        "{left_out} of 90 vectors left out: {rec}"
    );
    let (width, frames) = x2c_video::probe(&video).unwrap();
    assert_eq!(width, 3 * 256, "three 256 px panels");
    assert!(frames * 100 >= 95 * 90, "{frames} frames of 90");
    let (w, h) = (width as usize, 280usize);
    let decoded = x2c_video::decode_rgb(&video, w as u32, h as u32).unwrap();
    assert_eq!(decoded.len() as u64, frames);

    let ticks = link_ticks(Path::new(report["ticks_log"].as_str().unwrap()));
    let sidecar = std::fs::read_to_string(x2c::record::sidecar_of(&video)).unwrap();
    let lines: Vec<serde_json::Value> = sidecar
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len() as u64, frames, "the sidecar names every frame");
    let mut twin = x2c_video::Twin::new(256).unwrap();
    let mut ssim = x2c_dataset::ssim::Ssim::new();
    let (mut worst, mut stale_checked, mut overwritten) = (1.0f64, 0, 0u64);
    let (first, last) = (*ticks.keys().min().unwrap(), *ticks.keys().max().unwrap());
    for (frame, line) in decoded.iter().zip(&lines) {
        let tick = line["tick"].as_u64().unwrap();
        let Some((cmd, flags)) = ticks.get(&tick) else {
            // The link takes the newest command (its writer thread fell behind: a loaded
            // machine); one it never wrote lies between two it did.
            assert!(
                (first..=last).contains(&tick),
                "tick {tick} is not in the link's output ({first}..={last})"
            );
            overwritten += 1;
            continue;
        };
        let cmd: [f32; 30] = std::array::from_fn(|i| cmd[i] as f32);
        // The link's flags and the video's agree on stale (FLAG_STALE = 2).
        assert_eq!(line["stale"].as_bool().unwrap(), flags & 2 != 0, "{line}");
        let panel = crop(frame, w, 512, 0, 256, 256);
        let s = ssim.rgb(&panel, twin.render(&cmd), 256, 256).unwrap();
        worst = worst.min(s);
        stale_checked += usize::from(flags & 2 != 0);
    }
    assert!(
        worst >= 0.98,
        "twin panel vs a fresh render of the link's command: SSIM {worst}"
    );
    assert!(
        overwritten * 10 <= frames,
        "{overwritten} of {frames} frames show a tick the link never wrote"
    );
    assert!(
        stale_checked >= 5,
        "the clip ends with stale input: {stale_checked} frames"
    );
}

fn log_seqs(path: &Path) -> Vec<u64> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["seq"].as_u64())
        .collect()
}

#[test]
fn a_stopped_recorder_never_holds_up_a_lossless_set() {
    let _machine = machine(Share::Whole);
    assert!(
        x2c_video::ffmpeg_available(),
        "the ffmpeg command is missing: scripts/setup.sh installs it (make test runs it)"
    );
    use std::io::BufRead;
    use std::time::Duration;
    let pipeline = unique_pipeline("recstop");
    let dir = scratch("recstop");
    let cfg = write_config(
        &dir,
        &pipeline,
        &repo().join("models/x2c-untrained-tiny.onnx"),
        0,
        30.0,
        "lossless",
    );
    let log = dir.join("actuate.jsonl");
    let mut up = spawn_up(&cfg);
    assert!(
        wait_until(Duration::from_secs(60), || log_seqs(&log).len() > 10),
        "the set never ran"
    );
    let mut rec = KillOnDrop(
        x2c()
            .args(["record", "--pipeline", &pipeline, "--json", "--out"])
            .arg(dir.join("rec.mp4"))
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut lines = std::io::BufReader::new(rec.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    assert!(first.contains("\"recording\""), "{first}");
    // Recording: frames reach the recorder's channels.
    let n0 = log_seqs(&log).len();
    assert!(wait_until(Duration::from_secs(60), || log_seqs(&log).len() > n0 + 30));
    // The recorder stops reading (SIGSTOP) while 150 more frames (5 s at 30 fps) go through.
    // SAFETY: kill(2) on a pid this test started.
    unsafe { libc::kill(rec.id() as i32, libc::SIGSTOP) };
    let n1 = log_seqs(&log).len();
    assert!(
        wait_until(Duration::from_secs(120), || log_seqs(&log).len()
            >= n1 + 150),
        "the set stalled behind a stopped recorder: {} -> {}",
        n1,
        log_seqs(&log).len()
    );
    let st = status_json(&pipeline);
    // SAFETY: as above.
    unsafe {
        libc::kill(rec.id() as i32, libc::SIGCONT);
        libc::kill(rec.id() as i32, libc::SIGTERM);
    }
    let report: serde_json::Value =
        serde_json::from_str(&lines.map_while(Result::ok).last().unwrap()).unwrap();
    assert!(rec.wait().unwrap().success());
    assert!(report["vector_frames"].as_u64().unwrap() > 0, "{report}");
    for stage in ["capture", "warp", "regress", "actuate"] {
        assert_eq!(st["stages"][stage]["undelivered"], 0, "{stage}: {st}");
    }
    let out = x2c()
        .args(["down", "--pipeline", &pipeline])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = up.wait();
    let seqs = log_seqs(&log);
    let n = seqs.len() as u64;
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "every seq once, in order");
}

/// The start-up race, made deterministic: the recorder's first write waits (here 3 s, by
/// `X2C_TEST_RECORD_STALL_MS`; on a loaded machine ffmpeg's start did it) while the actuator's
/// ticks overflow the recorder's 64-tick buffer (1.28 s at 50 Hz). Every control vector must
/// still be in the video or counted (`left_out`, or `not_followed` if the actuator superseded
/// it): before `TickMsg::vectors`, those commanded in the lost ticks were neither (CI saw 87 of
/// 90 framed, 0 left out).
#[test]
fn a_recorder_held_up_at_start_accounts_for_every_vector() {
    let _machine = machine(Share::Whole);
    assert!(
        x2c_video::ffmpeg_available(),
        "the ffmpeg command is missing: scripts/setup.sh installs it (make test runs it)"
    );
    let pipeline = unique_pipeline("recstall");
    let dir = scratch("recstall");
    let video = dir.join("stall.mp4");
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.args([
                "demo",
                "--frames",
                "60",
                "--fps",
                "10",
                "--json",
                "--pipeline",
                &pipeline,
            ])
            .arg("--video")
            .arg(&video)
            .env(x2c::record::STALL_ENV, "3000");
            c
        },
        std::time::Duration::from_secs(300),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = last_json_line(&out);
    let rec = &report["video"];
    let actuated = report["controls_actuated"].as_u64().unwrap();
    assert_eq!(actuated, 60, "{report}");
    let (framed, left_out) = (
        rec["vector_frames"].as_u64().unwrap(),
        rec["left_out"].as_u64().unwrap(),
    );
    assert!(
        rec["ticks_missed"].as_u64().unwrap() > 0 && left_out > 0,
        "the stall did not overflow the tick stream: {rec}"
    );
    assert_eq!(
        framed + left_out + rec["not_followed"].as_u64().unwrap(),
        actuated,
        "every vector framed or counted left out: {rec}"
    );
}
