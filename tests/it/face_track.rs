//! `x2c face track`: what the warp stage sees, on a clip in which the performer's head rolls
//! +-15 degrees and slides 40 px. LivePortrait never rotates the driving crop (the roll must
//! reach the motion extractor as the robot's Head Roll) and, in `fixed`, keeps one box (head
//! translation must reach it too); `track` follows the face, unrotated.

use crate::common;

use common::*;

fn track(clip: &std::path::Path, mode: &str, extra: &[&str]) -> Vec<serde_json::Value> {
    let out = x2c()
        .args(["face", "track"])
        .arg(clip)
        .args(["--crop", mode, "--json"])
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "x2c face track --crop {mode}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines = json_lines(&out);
    assert_eq!(
        lines.len() as u64,
        ROLL_SLIDE_FRAMES,
        "one line per decoded frame"
    );
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["frame"], i as u64);
        assert_eq!(l["face"], true, "frame {i}: {l}");
        assert_eq!(l["crop"]["angle_deg"], 0.0, "frame {i}: never rotated: {l}");
    }
    lines
}

fn center(l: &serde_json::Value) -> (f64, f64) {
    let c = &l["crop"]["center"];
    (c[0].as_f64().unwrap(), c[1].as_f64().unwrap())
}

#[test]
fn fixed_holds_one_unrotated_box_and_track_follows_the_slide_unrotated() {
    let _machine = machine(Share::Half);
    let dir = scratch("face-track");
    let clip = roll_slide_clip(&dir);

    // fixed: after the first frames' average the box does not move at all, through the whole
    // roll and slide; during the average it moves little.
    let fixed = track(&clip, "fixed", &[]);
    let settled = &fixed[8]["crop"];
    for l in &fixed[8..] {
        assert_eq!(&l["crop"], settled, "frame {}: the box moved", l["frame"]);
    }
    let (x0, y0) = center(&fixed[0]);
    for l in &fixed[..8] {
        let (x, y) = center(l);
        assert!((x - x0).abs() < 8.0 && (y - y0).abs() < 8.0, "{l}");
    }

    // track, unsmoothed: the centre follows the slide within a few px (BlazeFace's box moves
    // a little with the roll); smoothed by default, it lags a little more.
    let tr = track(&clip, "track", &["--crop-smoothing", "0"]);
    let (tx0, ty0) = center(&tr[0]);
    let mut worst = 0f64;
    for (n, l) in tr.iter().enumerate() {
        let (x, y) = center(l);
        let dx = x - tx0 - clip_slide_px(n as u64);
        worst = worst.max(dx.abs());
        assert!(
            dx.abs() < 5.0,
            "frame {n}: centre {x} vs slide {}",
            clip_slide_px(n as u64)
        );
        assert!((y - ty0).abs() < 5.0, "frame {n}: {l}");
    }
    // The slide's far end is 40 px away: following it is not standing still.
    let far = center(&tr[20]).0 - tx0;
    assert!(far > 35.0, "{far}");

    // full-frame: the whole 400 x 400 frame on every frame.
    let ff = track(&clip, "full-frame", &[]);
    for l in &ff {
        assert_eq!(l["crop"]["size"], 400.0);
        assert_eq!(center(l), (200.0, 200.0));
    }
}

#[test]
fn face_track_refuses_a_missing_video_and_bundle_options_without_a_bundle() {
    let _machine = machine(Share::Half);
    let out = x2c()
        .args(["face", "track", "/nonexistent/clip.mp4", "--json"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/clip.mp4"), "{err}");
    assert!(out.stdout.is_empty());
    let out = x2c()
        .args(["face", "track", "/nonexistent/clip.mp4", "--keypoints"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("need --bundle"));
}
