//! SSIM agrees with scikit-image (values computed once by scripts/make_ssim_fixture.py and
//! committed in tests/fixtures/ssim/expected.json) and de-duplication keeps what it should.

use std::path::PathBuf;

use x2c_dataset::make::read_rgb;
use x2c_dataset::ssim::{luma_centred, Dedup, Ssim};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/ssim")
}

#[test]
fn matches_scikit_image_within_1e_3() {
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("expected.json")).unwrap())
            .unwrap();
    let pairs = doc["pairs"].as_array().unwrap();
    assert!(pairs.len() >= 10);
    let mut s = Ssim::new();
    let mut worst = 0f64;
    for p in pairs {
        let (a, b) = (p["a"].as_str().unwrap(), p["b"].as_str().unwrap());
        let want = p["ssim"].as_f64().unwrap();
        let (ia, w, h) = read_rgb(&fixtures().join(a)).unwrap();
        let (ib, w2, h2) = read_rgb(&fixtures().join(b)).unwrap();
        assert_eq!((w, h), (w2, h2));
        let got = s.rgb(&ia, &ib, w, h).unwrap();
        let err = (got - want).abs();
        worst = worst.max(err);
        assert!(err < 1e-3, "{a} vs {b}: x2c {got}, scikit-image {want}");
        if a == b {
            assert!((got - 1.0).abs() < 1e-6, "identical images: {got}");
        }
    }
    eprintln!("worst |x2c - scikit-image| = {worst:e}");
}

#[test]
fn identical_images_are_one_and_order_does_not_matter() {
    let (a, w, h) = read_rgb(&fixtures().join("face_a.png")).unwrap();
    let (b, _, _) = read_rgb(&fixtures().join("face_b.png")).unwrap();
    let mut s = Ssim::new();
    assert!((s.rgb(&a, &a, w, h).unwrap() - 1.0).abs() < 1e-6);
    let ab = s.rgb(&a, &b, w, h).unwrap();
    let ba = s.rgb(&b, &a, w, h).unwrap();
    assert!((ab - ba).abs() < 1e-9 && ab < 0.999);
    assert!(s.rgb(&a, &b[..b.len() - 3], w, h).is_err());
}

#[test]
fn dedup_drops_near_duplicates_of_the_last_kept_frame() {
    let (a, w, h) = read_rgb(&fixtures().join("face_a.png")).unwrap();
    let (b, _, _) = read_rgb(&fixtures().join("face_b.png")).unwrap();
    let (mut la, mut lb) = (Vec::new(), Vec::new());
    luma_centred(&a, &mut la);
    luma_centred(&b, &mut lb);
    let mut d = Dedup::new(0.99, w, h);
    assert_eq!(d.offer(&la).unwrap(), (None, true), "first frame is kept");
    let (s, keep) = d.offer(&la).unwrap();
    assert!(!keep && s.unwrap() > 0.999, "an identical frame is dropped");
    let (s, keep) = d.offer(&lb).unwrap();
    assert!(keep && s.unwrap() < 0.99, "a different frame is kept");
    // The reference is now b: b again is dropped, a is kept.
    assert!(!d.offer(&lb).unwrap().1);
    assert!(d.offer(&la).unwrap().1);
}
