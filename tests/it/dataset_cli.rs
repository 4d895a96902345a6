//! `x2c dataset ...` end to end through the real binary: sample prints all 30 controls per
//! line, ssim prints the value, render/stats/show write what they say, bad files are refused.

use std::path::{Path, PathBuf};
use std::process::Command;

fn x2c(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_x2c"))
        .args(args)
        .output()
        .expect("x2c runs")
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

#[test]
fn sample_prints_t_and_all_30_controls() {
    let anim = root().join("sim/animations/smile.json");
    let text = ok(&x2c(&[
        "dataset",
        "sample",
        anim.to_str().unwrap(),
        "--dt",
        "0.5",
    ]));
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 9, "0, 0.5, ..., 4.0");
    assert!(
        text.lines().next().unwrap().starts_with("{\"t\": 0"),
        "t first: {text}"
    );
    for (i, l) in lines.iter().enumerate() {
        assert!((l["t"].as_f64().unwrap() - 0.5 * i as f64).abs() < 1e-9);
        assert_eq!(l["controls"].as_object().unwrap().len(), 30);
    }
    // Bezier at t = 1.0 (u = 0.5): 0.5625; linear at t = 3.0: 0.35; held last value 0.5.
    assert_eq!(lines[2]["controls"]["Jaw Pitch"], 0.5625);
    assert_eq!(lines[6]["controls"]["Jaw Pitch"], 0.35);
    assert_eq!(lines[8]["controls"]["Jaw Pitch"], 0.5);
    assert_eq!(
        lines[8]["controls"]["Lip Bottom Curl"], 0.46,
        "neutral, shortest text"
    );
}

#[test]
fn sample_refuses_a_bad_file_naming_it() {
    let dir = std::env::temp_dir().join(format!("x2c-cli-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("bad.json");
    std::fs::write(
        &f,
        r#"{"name":"b","duration_s":2,"tracks":{"Brow Inner Left":[{"t":0,"value":0.5},{"t":1,"value":1.5}]}}"#,
    )
    .unwrap();
    let out = x2c(&["dataset", "sample", f.to_str().unwrap()]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("bad.json") && e.contains("Brow Inner Left") && e.contains("keyframe 1"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn ssim_of_fixture_pair_matches_scikit_image() {
    let fx = root().join("tests/fixtures/ssim");
    let a = fx.join("face_a.png");
    let b = fx.join("face_b.png");
    let v: f64 = ok(&x2c(&[
        "dataset",
        "ssim",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
    ]))
    .trim()
    .parse()
    .unwrap();
    // expected.json: scikit-image 0.26.0 gives 0.972442 for this pair.
    assert!((v - 0.972442).abs() < 1e-3, "{v}");
    let same: f64 = ok(&x2c(&[
        "dataset",
        "ssim",
        a.to_str().unwrap(),
        a.to_str().unwrap(),
    ]))
    .trim()
    .parse()
    .unwrap();
    assert_eq!(same, 1.0);
}

fn png_size(p: &Path) -> (u32, u32) {
    let bytes = std::fs::read(p).unwrap();
    assert_eq!(&bytes[1..4], b"PNG", "{} is a PNG", p.display());
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn render_stats_show_round_trip() {
    let out = std::env::temp_dir().join(format!("x2c-cli-ds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = out.to_str().unwrap();
    let text = ok(&x2c(&[
        "dataset", "render", "--random", "60", "--seed", "2", "--out", o, "--size", "64",
    ]));
    let rep: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    assert_eq!(rep["sampled"], 60);
    let kept = rep["kept"].as_u64().unwrap();
    assert!(kept > 0);
    assert_eq!(
        std::fs::read_to_string(out.join("metadata.jsonl"))
            .unwrap()
            .lines()
            .count() as u64,
        kept
    );
    let stats: serde_json::Value =
        serde_json::from_str(&ok(&x2c(&["dataset", "stats", o, "--json"]))).unwrap();
    assert_eq!(stats["count"], kept);
    assert_eq!(stats["controls"].as_array().unwrap().len(), 30);
    assert_eq!(stats["controls"][13]["name"], "Jaw Pitch");
    assert_eq!(stats["controls"][13]["neutral"], 1.0);
    assert!(png_size(&out.join("stats.png")).0 > 500);
    let shown = ok(&x2c(&["dataset", "show", o, "0"]));
    let (w, h) = png_size(Path::new(shown.trim()));
    assert!(w > 64 + 300 && h >= 64, "{w}x{h}");
    let bad = x2c(&["dataset", "show", o, "100000"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("out of range"));
    std::fs::remove_dir_all(&out).unwrap();
}
