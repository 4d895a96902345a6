//! The motion arithmetic against golden values from an independent numpy implementation
//! (`tests/fixtures/motion_golden.py`, float64; compared here in f32).

use x2c_face::motion::{apply_stitching, relative, to_row_major, Motion, RawMotion, NUM_KP};

fn golden() -> serde_json::Value {
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/motion_golden.json"
    );
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn motion(v: &serde_json::Value) -> Motion {
    let f = |k: &str| floats(&v[k]);
    let (p, y, r, t, e, s, k) = (
        f("pitch"),
        f("yaw"),
        f("roll"),
        f("t"),
        f("exp"),
        f("scale"),
        f("kp"),
    );
    Motion::from_raw(&RawMotion {
        pitch: &p,
        yaw: &y,
        roll: &r,
        t: &t,
        exp: &e,
        scale: &s,
        kp: &k,
    })
    .unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}

#[test]
fn pose_rotation_keypoints_relative_motion_and_stitching_match_numpy() {
    let g = golden();
    let cases = g["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    for c in cases {
        let s = motion(&c["source"]);
        let d0 = motion(&c["d0"]);
        let di = motion(&c["di"]);
        close(
            &[s.pitch_deg, s.yaw_deg, s.roll_deg],
            &floats(&c["source_degrees"]),
            1e-3,
            "degrees",
        );
        let rot: Vec<f32> = (0..9).map(|i| s.rot[(i / 3, i % 3)]).collect();
        close(&rot, &floats(&c["source_rotation"]), 1e-5, "rotation");
        let mut x_s = vec![0f32; 3 * NUM_KP];
        to_row_major(&s.keypoints(), &mut x_s);
        close(&x_s, &floats(&c["x_s"]), 1e-5, "x_s");
        let x_d = relative(&s, &d0, &di).unwrap();
        let mut flat = vec![0f32; 3 * NUM_KP];
        to_row_major(&x_d, &mut flat);
        close(&flat, &floats(&c["x_d"]), 1e-4, "x_d");
        let st = apply_stitching(&x_d, &floats(&c["stitch_delta"])).unwrap();
        to_row_major(&st, &mut flat);
        close(&flat, &floats(&c["x_d_stitched"]), 1e-4, "stitched");
    }
}
