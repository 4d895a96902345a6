//! Animation files: the documented shape parses, the paper's three interpolation methods give
//! hand-computed values, boundaries hold, and bad files are refused with file, control and
//! keyframe named.

use std::path::Path;

use x2c_shared::schema::{index_of, neutral};
use x2c_sim::anim::{bezier, eval_track, linear, step};
use x2c_sim::{Animation, Interp, Keyframe};

const EXAMPLE: &str = r#"{"name": "smile", "duration_s": 4.0, "tracks": {"Jaw Pitch": [{"t": 0.0, "value": 1.0, "interp": "bezier", "p1": 0.8, "p2": 0.3}, {"t": 2.0, "value": 0.2, "interp": "linear"}, {"t": 4.0, "value": 0.5}]}}"#;

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-12, "{a} != {b}");
}

#[test]
fn the_documented_example_parses_and_interpolates_by_hand() {
    let a = Animation::parse(EXAMPLE, Path::new("smile.json")).unwrap();
    assert_eq!(a.name, "smile");
    assert_eq!(a.duration_s, 4.0);
    let jp = index_of("Jaw Pitch").unwrap();
    let tr = &a.tracks[jp];
    assert_eq!(tr.len(), 3);
    assert_eq!(tr[0].interp, Interp::Bezier);
    assert_eq!(tr[2].interp, Interp::Linear, "default interp");
    // Bezier segment, u = t / 2. At u = 0.5:
    // 0.125*1.0 + 0.375*0.8 + 0.375*0.3 + 0.125*0.2 = 0.5625
    close(eval_track(tr, 1.0), 0.5625);
    // u = 0.25: 0.421875*1 + 3*0.5625*0.25*0.8 + 3*0.75*0.0625*0.3 + 0.015625*0.2
    //         = 0.421875 + 0.3375 + 0.0421875 + 0.003125 = 0.8046875
    close(eval_track(tr, 0.5), 0.8046875);
    // Linear segment 2..4 from 0.2 to 0.5: at t = 3, 0.35; at t = 2.5, 0.275.
    close(eval_track(tr, 3.0), 0.35);
    close(eval_track(tr, 2.5), 0.275);
    // Keyframes themselves.
    close(eval_track(tr, 0.0), 1.0);
    close(eval_track(tr, 2.0), 0.2);
    close(eval_track(tr, 4.0), 0.5);
    // Sampled vector: the track's control moves, the others hold neutral.
    let v = a.sample(1.0);
    assert!((v[jp] - 0.5625).abs() < 1e-6);
    let n = neutral();
    for (i, (&x, &y)) in v.iter().zip(n.iter()).enumerate() {
        if i != jp {
            assert_eq!(x, y, "control {i} stays neutral");
        }
    }
}

#[test]
fn formulas_match_the_paper() {
    // I(u) = (1-u)^3 P0 + 3(1-u)^2 u P1 + 3(1-u) u^2 P2 + u^3 P3
    close(bezier(0.0, 1.0, 1.0, 0.0, 0.5), 0.75);
    close(bezier(2.0, 0.0, 0.0, 0.0, 0.0), 2.0);
    close(bezier(0.0, 0.0, 0.0, 3.0, 1.0), 3.0);
    close(bezier(0.0, 0.0, 1.0, 0.0, 0.5), 0.375);
    // I(t) = P0 + (P1 - P0)(t - t0)/(t1 - t0)
    close(linear(1.0, 3.0, 2.0, 6.0, 3.0), 1.5);
    // Step: P0 on [t0, t1), P1 at t1
    close(step(1.0, 3.0, 2.0, 6.0, 2.0), 1.0);
    close(step(1.0, 3.0, 2.0, 6.0, 5.999), 1.0);
    close(step(1.0, 3.0, 2.0, 6.0, 6.0), 3.0);
}

#[test]
fn boundaries_hold_first_and_last_values_and_step_switches_at_t1() {
    let tr = vec![
        Keyframe::step(1.0, 0.2),
        Keyframe::step(2.0, 0.9),
        Keyframe::linear(3.0, 0.4),
    ];
    close(eval_track(&tr, -5.0), 0.2);
    close(eval_track(&tr, 0.5), 0.2);
    close(eval_track(&tr, 1.0), 0.2);
    close(eval_track(&tr, 1.999999), 0.2);
    close(eval_track(&tr, 2.0), 0.9);
    close(eval_track(&tr, 2.5), 0.9);
    close(eval_track(&tr, 3.0), 0.4);
    close(eval_track(&tr, 99.0), 0.4);
    // A single keyframe holds everywhere.
    close(eval_track(&[Keyframe::linear(1.0, 0.7)], 0.0), 0.7);
    close(eval_track(&[Keyframe::linear(1.0, 0.7)], 3.0), 0.7);
}

#[test]
fn sample_times_cover_the_duration_without_drift() {
    let a = Animation::parse(EXAMPLE, Path::new("a.json")).unwrap();
    let t: Vec<f64> = a.sample_times(0.05).collect();
    assert_eq!(t.len(), 81);
    assert_eq!(t[0], 0.0);
    assert!((t[80] - 4.0).abs() < 1e-12);
    assert!((t[33] - 1.65).abs() < 1e-12);
}

#[test]
fn round_trips_through_json() {
    let a = Animation::parse(EXAMPLE, Path::new("a.json")).unwrap();
    let b = Animation::parse(&a.to_json(), Path::new("b.json")).unwrap();
    assert_eq!(a, b);
}

fn refusal(text: &str) -> String {
    let e = Animation::parse(text, Path::new("anims/bad.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("anims/bad.json"), "names the file: {e}");
    e
}

#[test]
fn bad_key_is_refused_naming_file_control_and_keyframe() {
    let e = refusal(&EXAMPLE.replace(r#""t": 2.0, "value": 0.2"#, r#""t": 2.0, "valeu": 0.2"#));
    assert!(
        e.contains("Jaw Pitch") && e.contains("keyframe 1") && e.contains("valeu"),
        "{e}"
    );
    let e = refusal(&EXAMPLE.replace(r#""interp": "linear""#, r#""interp": "cubic""#));
    assert!(
        e.contains("Jaw Pitch") && e.contains("keyframe 1") && e.contains("cubic"),
        "{e}"
    );
    let e = refusal(&EXAMPLE.replace("\"duration_s\"", "\"length\""));
    assert!(e.contains("length"), "{e}");
    let e = refusal(&EXAMPLE.replace("Jaw Pitch", "Jaw Pitchh"));
    assert!(e.contains("Jaw Pitchh"), "{e}");
}

#[test]
fn non_increasing_times_are_refused() {
    let e = refusal(&EXAMPLE.replace(r#""t": 2.0"#, r#""t": 0.0"#));
    assert!(
        e.contains("Jaw Pitch") && e.contains("keyframe 1") && e.contains("increase"),
        "{e}"
    );
    let e = refusal(&EXAMPLE.replace(r#""t": 4.0"#, r#""t": 1.5"#));
    assert!(e.contains("keyframe 2"), "{e}");
    let e = refusal(&EXAMPLE.replace(r#""t": 4.0"#, r#""t": 4.5"#));
    assert!(e.contains("keyframe 2") && e.contains("duration_s"), "{e}");
}

#[test]
fn values_and_handles_outside_the_legal_range_are_refused() {
    let e = refusal(&EXAMPLE.replace(r#""value": 0.2"#, r#""value": 1.2"#));
    assert!(
        e.contains("Jaw Pitch") && e.contains("keyframe 1") && e.contains("1.2"),
        "{e}"
    );
    assert!(e.contains("0..=1"), "names the range: {e}");
    let e = refusal(&EXAMPLE.replace(r#""p2": 0.3"#, r#""p2": -0.3"#));
    assert!(e.contains("keyframe 0") && e.contains("p2"), "{e}");
    let e = refusal(&EXAMPLE.replace(r#", "p1": 0.8, "p2": 0.3"#, ""));
    assert!(e.contains("keyframe 0") && e.contains("p1"), "{e}");
    // Angles are radians: 0.4 is legal for Head Yaw (-0.5..0.5), 30 (degrees) is not.
    let ok = r#"{"name":"y","duration_s":1,"tracks":{"Head Yaw":[{"t":0,"value":0.4}]}}"#;
    Animation::parse(ok, Path::new("y.json")).unwrap();
    let e = refusal(&ok.replace("0.4", "30"));
    assert!(e.contains("Head Yaw") && e.contains("keyframe 0"), "{e}");
}

#[test]
fn load_reads_files_and_names_missing_ones() {
    let dir = std::env::temp_dir().join(format!("x2c-anim-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("smile.json");
    std::fs::write(&p, EXAMPLE).unwrap();
    assert_eq!(Animation::load(&p).unwrap().name, "smile");
    let e = Animation::load(&dir.join("nope.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("nope.json"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
