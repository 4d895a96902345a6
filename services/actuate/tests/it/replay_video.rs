//! `--replay ... --video`: a session rendered tick by tick as the robot's twin.

use std::process::Command;

/// Mean absolute difference of the twin panels (the top `w` x `w` square) of two frames.
fn panel_diff(a: &[u8], b: &[u8], w: usize) -> f64 {
    let n = 3 * w * w;
    a[..n]
        .iter()
        .zip(&b[..n])
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum::<f64>()
        / n as f64
}

#[test]
fn a_replay_through_an_e_stop_is_one_frame_per_tick_frozen_from_the_e_stop_on() {
    assert!(
        x2c_video::ffmpeg_available(),
        "the ffmpeg command is missing: scripts/setup.sh installs it (make test runs it)"
    );
    let dir = std::env::temp_dir().join(format!("x2c-act-video-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // 2 s at 50 Hz: the jaw and the head keep moving; the e-stop latches at 1 s.
    let mut input = String::new();
    for k in 0..100 {
        let t = k as f64 * 20.0;
        let phase = k as f64 / 10.0;
        input.push_str(&format!(
            "{{\"t_ms\": {t}, \"controls\": {{\"Jaw Pitch\": {:.3}, \"Head Yaw\": {:.3}, \"Brow Inner Left\": {:.3}}}}}\n",
            0.5 + 0.4 * phase.sin(),
            0.3 * phase.cos(),
            0.5 + 0.5 * (2.0 * phase).sin(),
        ));
        if k == 50 {
            input.push_str(&format!("{{\"t_ms\": {t}, \"estop\": true}}\n"));
        }
    }
    let input_path = dir.join("in.jsonl");
    std::fs::write(&input_path, input).unwrap();
    let (ticks_path, video) = (dir.join("ticks.jsonl"), dir.join("out.mp4"));
    let out = Command::new(env!("CARGO_BIN_EXE_x2c-actuate"))
        .arg("--replay")
        .arg(&input_path)
        .arg("--sink")
        .arg(format!("jsonl:{}", ticks_path.display()))
        .arg("--video")
        .arg(&video)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let flags: Vec<u64> = std::fs::read_to_string(&ticks_path)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["flags"]
                .as_u64()
                .unwrap()
        })
        .collect();
    let (w, h) = (256usize, 280usize);
    let frames = x2c_video::decode_rgb(&video, w as u32, h as u32).unwrap();
    assert_eq!(frames.len(), flags.len(), "one video frame per tick");
    let estop_tick = flags
        .iter()
        .position(|f| f & 1 != 0)
        .expect("the e-stop latched");
    assert!(
        flags[estop_tick..].iter().all(|f| f & 1 != 0),
        "it stays latched"
    );
    // Before the e-stop the face moves; from its tick on it is frozen.
    let moving = (1..estop_tick)
        .map(|k| panel_diff(&frames[0], &frames[k], w))
        .fold(0.0, f64::max);
    let frozen = (estop_tick + 1..frames.len())
        .map(|k| panel_diff(&frames[estop_tick], &frames[k], w))
        .fold(0.0, f64::max);
    assert!(moving > 1.0, "the face moved before the e-stop: {moving}");
    assert!(
        frozen < 0.5,
        "frozen from tick {estop_tick} on: mean diff up to {frozen}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
