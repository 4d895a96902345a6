//! `x2c collect` on the virtual robot: the twin camera films what the actuator sends.

use crate::common;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;

/// A collection config: the twin camera at 128 px, the actuator's ticks into a `jsonl:` link.
fn collect_config(dir: &Path, pipeline: &str) -> PathBuf {
    let text = format!(
        "[pipeline]\nname = \"{pipeline}\"\nmode = \"lossless\"\n\n[capture]\nsource = \"twin\"\nfps = 30\nwidth = 128\nheight = 128\n\n[actuate]\nlink = \"jsonl:{}\"\nlog = {:?}\n",
        dir.join("ticks.jsonl").display(),
        dir.join("actuate.jsonl").display().to_string()
    );
    let p = dir.join("collect.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The samples of `animations()` at the default `--dt` (0.05 s), both ends included: smile
/// 4 s, surprise 3 s, reach 2 s.
const SAMPLES: u64 = 81 + 61 + 41;

/// The twin has no lag here (`twin_lag_ms` 0: it draws the tick stream as it comes) and the
/// actuator ticks at 50 Hz, so the tests settle for 40 ms (two unchanged ticks) and add 10 ms,
/// not the defaults' 100 and 50 made for a real robot's mechanics and camera: a sample costs
/// less. A frame taken too early is still caught: `collect` keeps it only if the tick at its
/// exposure is the settled command (otherwise it counts it as moving).
fn collect_cmd(cfg: &Path, anims: &Path, out: &Path) -> std::process::Command {
    let mut c = x2c();
    c.arg("collect")
        .arg("--config")
        .arg(cfg)
        .arg("--animations")
        .arg(anims)
        .arg("--out")
        .arg(out)
        .args(["--settle-ms", "40", "--extra-delay-ms", "10"])
        .arg("--json");
    c
}

/// Three animations: two of the shipped ones, and one that turns the head past its safety range
/// (Head Yaw: legal -0.5..0.5 rad, the default profile's safety range what the X2C data
/// visited, -0.413..0.355), so the envelope's clamp shows in what is stored.
fn animations(dir: &Path) -> PathBuf {
    let d = dir.join("anims");
    std::fs::create_dir_all(&d).unwrap();
    for a in ["smile.json", "surprise.json"] {
        std::fs::copy(repo().join("sim/animations").join(a), d.join(a)).unwrap();
    }
    std::fs::write(
        d.join("z-reach.json"),
        r#"{"name": "reach", "duration_s": 2.0, "tracks": {
            "Head Yaw": [{"t": 0.0, "value": 0.0, "interp": "linear"},
                {"t": 0.6, "value": 0.5, "interp": "step"}, {"t": 1.4, "value": 0.5, "interp": "linear"},
                {"t": 2.0, "value": -0.2}],
            "Jaw Pitch": [{"t": 0.0, "value": 0.9, "interp": "linear"},
                {"t": 1.0, "value": 0.1, "interp": "linear"}, {"t": 2.0, "value": 0.9}]}}"#,
    )
    .unwrap();
    d
}

fn meta_lines(ds: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(ds.join("metadata.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The (animation, sample) of each line.
fn samples_of(lines: &[serde_json::Value]) -> HashSet<(String, u64)> {
    lines
        .iter()
        .map(|m| {
            (
                m["animation"].as_str().unwrap().to_string(),
                m["sample"].as_u64().unwrap(),
            )
        })
        .collect()
}

fn decode(path: &Path) -> (Vec<u8>, u32, u32) {
    let img = image::open(path).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w, h)
}

#[test]
fn collect_on_the_twin_stores_the_links_command_and_an_image_of_it() {
    let _machine = machine(Share::Half);
    let pipeline = unique_pipeline("collect");
    let dir = scratch("collect");
    let cfg = collect_config(&dir, &pipeline);
    let ds = dir.join("ds");
    let anims = animations(&dir);
    let out = run_with_timeout(collect_cmd(&cfg, &anims, &ds), Duration::from_secs(600));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = last_json_line(&out);
    let meta = meta_lines(&ds);
    assert_eq!(
        report["pairs"].as_u64(),
        Some(meta.len() as u64),
        "{report}"
    );
    assert!(meta.len() >= 10, "{report}");
    // Every sample of the three animations was attempted once: kept or dropped, and why.
    let samples = SAMPLES;
    let attempted = report["kept"].as_u64().unwrap()
        + report["dropped_moving"].as_u64().unwrap()
        + report["dropped_duplicate"].as_u64().unwrap()
        + report["unsettled"].as_u64().unwrap();
    assert_eq!(attempted, samples, "{report}");
    assert!(ds.join("neutral.png").is_file() && ds.join("coverage.png").is_file());
    // The X2C tool chain reads it.
    let stats = x2c()
        .args(["dataset", "stats", "--json"])
        .arg(&ds)
        .output()
        .unwrap();
    assert!(
        stats.status.success(),
        "{}",
        String::from_utf8_lossy(&stats.stderr)
    );
    // Each stored command is what the link got at that tick; each image is a render of it.
    let ticks = link_ticks(&dir.join("ticks.jsonl"));
    let mut renderer = x2c_sim::Renderer::new(128, 128, x2c_sim::Appearance::robot()).unwrap();
    let mut ssim = x2c_dataset::ssim::Ssim::new();
    let mut worst = 1.0f64;
    let mut clamped = 0;
    for (k, m) in meta.iter().enumerate() {
        assert_eq!(m["file_name"], format!("images0/{k:06}.png"));
        let stored: Vec<f32> = m["ctrl_value"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        let tick = m["tick"].as_u64().unwrap();
        let (sent, _) = ticks
            .get(&tick)
            .unwrap_or_else(|| panic!("tick {tick} is not in the link's output"));
        for (i, (a, b)) in stored.iter().zip(sent).enumerate() {
            assert!(
                (*a as f64 - b).abs() <= 1e-6 * b.abs().max(1.0),
                "pair {k}, control {i}: stored {a}, the link got {b}"
            );
        }
        // Not the animation's target: where the target left the safety range, the command
        // that was sent (and stored) is the clamped one.
        let anim = x2c_sim::Animation::load(&anims.join(m["animation"].as_str().unwrap())).unwrap();
        let target = anim.sample(m["sample"].as_u64().unwrap() as f64 * 0.05);
        let yaw = x2c_shared::schema::index_of("Head Yaw").unwrap();
        if target[yaw] > 0.4 {
            assert!(
                stored[yaw] <= 0.355 + 1e-6,
                "pair {k}: yaw {} past the safety range",
                stored[yaw]
            );
            clamped += 1;
        }
        let (rgb, w, h) = decode(&ds.join(m["file_name"].as_str().unwrap()));
        assert_eq!((w, h), (128, 128));
        let cmd: [f32; 30] = stored.try_into().unwrap();
        renderer.render(&cmd);
        let s = ssim.rgb(&rgb, &renderer.rgb(), 128, 128).unwrap();
        worst = worst.min(s);
    }
    assert!(
        worst >= 0.999,
        "image vs a fresh render of its command: SSIM {worst}"
    );
    assert!(clamped >= 3, "{clamped} pairs show the envelope's clamp");
    let landmarks = std::fs::read_to_string(ds.join("landmarks.jsonl")).unwrap();
    assert_eq!(landmarks.lines().count(), meta.len());
}

#[test]
fn a_sigkilled_collection_resumes_without_a_missing_or_duplicate_pair() {
    let _machine = machine(Share::Half);
    let pipeline = unique_pipeline("collect-kill");
    let dir = scratch("collect-kill");
    let cfg = collect_config(&dir, &pipeline);
    let ds = dir.join("ds");
    let anims = animations(&dir);
    let mut first = KillOnDrop(
        collect_cmd(&cfg, &anims, &ds)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    assert!(
        wait_until(Duration::from_secs(300), || meta_lines(&ds).len() >= 6),
        "the collection never got going"
    );
    // SAFETY: kill(2) on a pid this test started.
    unsafe { libc::kill(first.id() as i32, libc::SIGKILL) };
    let _ = first.wait();
    let before = meta_lines(&ds).len();
    // Its stages follow it (parent-death signal) before the same command runs again.
    assert!(wait_until(Duration::from_secs(60), || {
        processes_mentioning(&pipeline).is_empty()
    }));
    let out = run_with_timeout(collect_cmd(&cfg, &anims, &ds), Duration::from_secs(600));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = last_json_line(&out);
    assert!(
        report["resumed_past"].as_u64().unwrap() >= before as u64,
        "{report}"
    );
    let meta = meta_lines(&ds);
    assert!(meta.len() > before);
    assert_eq!(report["pairs"].as_u64(), Some(meta.len() as u64));
    // Indices 0..n without a gap, each image there, no image beyond them.
    for (k, m) in meta.iter().enumerate() {
        let name = format!("images0/{k:06}.png");
        assert_eq!(m["file_name"], name);
        assert!(ds.join(&name).is_file(), "{name} missing");
    }
    let images = std::fs::read_dir(ds.join("images0")).unwrap().count();
    assert_eq!(images, meta.len(), "an image without its metadata line");
    // No sample twice, and every sample attempted once over both runs.
    let pairs = samples_of(&meta);
    assert_eq!(pairs.len(), meta.len(), "a sample was stored twice");
    let progress: Vec<serde_json::Value> = std::fs::read_to_string(ds.join("progress.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let attempted = samples_of(&progress);
    assert!(
        progress.len() <= SAMPLES as usize + 1,
        "{} progress lines",
        progress.len()
    );
    assert!(
        attempted.len() >= SAMPLES as usize - 1,
        "{} samples attempted",
        attempted.len()
    );
    let landmarks = std::fs::read_to_string(ds.join("landmarks.jsonl")).unwrap();
    let names: Vec<String> = landmarks
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["file_name"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    let want: Vec<String> = meta
        .iter()
        .map(|m| m["file_name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, want, "landmarks match the metadata line by line");
}

/// `x2c collect` on the twin camera, then `train/` on what it collected: the whole "train a
/// model for your own robot" path on the virtual robot. Half the machine while it collects
/// (real time, light: the set idles between poses) and all of it while torch trains, so the
/// other collection tests run beside the collection.
#[test]
fn a_model_trained_on_a_collection_from_the_twin_loads_in_regress_and_beats_mean() {
    let half = machine(Share::Half);
    let dir = scratch("collect-train");
    let pipeline = unique_pipeline("collect-train");
    let anims = dir.join("anims");
    std::fs::create_dir_all(&anims).unwrap();
    for k in 0..8 {
        let a = x2c_sim::generate::generate(31, k);
        std::fs::write(anims.join(format!("gen-{k}.json")), a.to_json()).unwrap();
    }
    let cfg = dir.join("collect.toml");
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nname = \"{pipeline}\"\nmode = \"lossless\"\n\n[capture]\nsource = \"twin\"\nfps = 30\nwidth = 128\nheight = 128\n\n[actuate]\nlog = {:?}\n",
            dir.join("actuate.jsonl").display().to_string()
        ),
    )
    .unwrap();
    let ds = dir.join("ds");
    let mut collect = collect_cmd(&cfg, &anims, &ds);
    collect.args(["--dt", "0.1"]);
    let out = run_with_timeout(collect, Duration::from_secs(600));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = last_json_line(&out);
    let pairs = report["pairs"].as_u64().unwrap();
    assert!(pairs >= 100, "{report}");
    drop(half);
    let _machine = machine(Share::Whole);
    let model = dir.join("collected.onnx");
    crate::train_e2e::train_tiny(&ds, &model, &["--epochs", "12"]);
    let m = x2c_model::MappingModel::load(&model, 1).expect("the regress loader accepts it");
    assert!(m.contract.trained);
    // The held-out 20 % of the collection (the seeded split train/ used too).
    let r = crate::train_e2e::eval_model(&model, &ds, "test", &dir.join("eval.png"), &[]);
    let mae = r["model"]["mae"].as_f64().unwrap();
    let mean = r["baselines"]["mean"]["mae"].as_f64().unwrap();
    assert!(
        mae < mean,
        "collected {pairs} pairs; held-out n {}: model MAE {mae} vs MEAN {mean}",
        r["n"]
    );
}
