//! Train -> export -> deploy, end to end on CPU: `x2c dataset render` makes a few hundred small
//! images, `train/` (Debian's torch, the project venv) trains a tiny mapping network for a few
//! epochs and exports it with its contract and an LMKC baseline, and then
//!
//! * the regress stage's loader accepts it and `x2c eval` (the regress stage's own
//!   preprocessing and inference) measures it below the MEAN baseline on a held-out render,
//! * Python's preprocessing of a PNG equals the Rust `Resampler`'s (bilinear and area), and
//!   the exported model in onnxruntime-python equals `MappingModel::infer` on that PNG, within
//!   1e-4,
//! * `x2c demo` runs the pipeline on it and reports the closed-loop error against the
//!   performer's ground truth,
//! * Python's split and source identity equal Rust's,
//! * `x2c eval` refuses models the regress stage refuses.
//!
//! Needs `scripts/setup.sh` (it installs torch and the venv); `make test` runs it.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use common::*;

fn python() -> PathBuf {
    std::env::var_os("X2C_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".x2c/venv/bin/python"))
}

/// `python -m x2c_train ARGS`, asserting success; returns stdout.
fn x2c_train(args: &[&str]) -> String {
    let py = python();
    assert!(
        py.is_file(),
        "{} is missing: run scripts/setup.sh (it installs torch and the venv)",
        py.display()
    );
    let mut cmd = Command::new(&py);
    cmd.env("PYTHONPATH", repo().join("train"))
        .env("X2C_BIN", env!("CARGO_BIN_EXE_x2c"))
        .arg("-m")
        .arg("x2c_train")
        .args(args);
    let out = run_with_timeout(cmd, Duration::from_secs(900));
    assert!(
        out.status.success(),
        "x2c_train {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn x2c_ok(args: &[&str]) -> String {
    let mut cmd = x2c();
    cmd.args(args);
    let out = run_with_timeout(cmd, Duration::from_secs(600));
    assert!(
        out.status.success(),
        "x2c {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

struct Trained {
    dir: PathBuf,
    train: PathBuf,
    held_out: PathBuf,
    model: PathBuf,
}

/// Renders the two datasets and trains once for all tests of this file.
fn trained() -> &'static Trained {
    static T: OnceLock<Trained> = OnceLock::new();
    T.get_or_init(|| {
        let dir = scratch("train-e2e").until_exit();
        let (train, held_out) = (dir.join("train"), dir.join("held-out"));
        for (d, n, seed) in [(&train, "1500", "11"), (&held_out, "900", "12")] {
            x2c_ok(&[
                "dataset",
                "render",
                "--random",
                n,
                "--seed",
                seed,
                "--size",
                "128",
                "--out",
                d.to_str().unwrap(),
            ]);
        }
        let model = dir.join("tiny.onnx");
        train_tiny(&train, &model, &["--lmkc-epochs", "60"]);
        Trained {
            dir,
            train,
            held_out,
            model,
        }
    })
}

/// `x2c_train train` of the tests' tiny model: ShuffleNet v2 x0.5 at 64 px, 4 epochs of batch
/// 16 on one thread, plus `extra`.
pub(crate) fn train_tiny(data: &Path, out: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--backbone",
        "shufflenet_v2_x0_5",
        "--size",
        "64",
        "--epochs",
        "4",
        "--batch",
        "16",
        "--threads",
        "1",
    ];
    args.extend_from_slice(extra);
    x2c_train(&args)
}

fn eval_json(args: &[&str]) -> serde_json::Value {
    let out = x2c_ok(args);
    serde_json::from_str(out.lines().last().unwrap()).unwrap()
}

/// `x2c eval --json` of `model` on `data`'s `split`, its chart to `png`, plus `extra`.
pub(crate) fn eval_model(
    model: &Path,
    data: &Path,
    split: &str,
    png: &Path,
    extra: &[&str],
) -> serde_json::Value {
    let mut args = vec![
        "eval",
        "--model",
        model.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--split",
        split,
        "--png",
        png.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    eval_json(&args)
}

/// Whether one of an eval report's notes contains `text`.
fn has_note(r: &serde_json::Value, text: &str) -> bool {
    r["notes"]
        .as_array()
        .unwrap()
        .iter()
        .any(|s| s.as_str().unwrap().contains(text))
}

#[test]
fn trained_model_loads_in_regress_and_beats_mean_on_a_held_out_render() {
    let _machine = machine(Share::Whole);
    let t = trained();
    let m = x2c_model::MappingModel::load(&t.model, 1).expect("the regress loader accepts it");
    assert!(m.contract.trained);
    assert_eq!(m.contract.backbone, "shufflenet_v2_x0_5");
    assert_eq!((m.contract.input.width, m.contract.input.height), (64, 64));
    let meta = std::fs::read_to_string(t.train.join("metadata.jsonl")).unwrap();
    let hash = {
        use sha2::Digest;
        let d = sha2::Sha256::digest(meta.as_bytes());
        format!(
            "sha256:{}",
            d.iter().map(|b| format!("{b:02x}")).collect::<String>()
        )
    };
    assert_eq!(
        m.contract.training_data_hash.as_deref(),
        Some(hash.as_str())
    );
    // The virtual robot's neutral render: what the warp stage uses by default.
    let neutral = x2c_ok(&["models", "source-id"]);
    assert_eq!(
        m.contract.source_image.as_deref(),
        neutral.split_whitespace().next()
    );

    let png = t.dir.join("eval.png");
    let r = eval_model(
        &t.model,
        &t.held_out,
        "all",
        &png,
        &["--train-data", t.train.to_str().unwrap()],
    );
    for k in ["rc", "rt", "mean", "lmkc"] {
        for f in ["mae", "sd", "sem", "mae_normalized"] {
            assert!(
                r["baselines"][k][f].as_f64().is_some_and(f64::is_finite),
                "baselines.{k}.{f}: {}",
                r["baselines"][k]
            );
        }
        assert_eq!(r["baselines"][k]["ci95"].as_array().unwrap().len(), 2);
        // SD both ways: over per-sample means (`sd`, as before) and over single control errors.
        let b = &r["baselines"][k];
        assert_eq!(b["sd_samples"], b["sd"], "{k}");
        assert!(
            b["sd_controls"]
                .as_f64()
                .is_some_and(|v| v.is_finite() && v > 0.0),
            "{k}: {b}"
        );
    }
    // The LMKC beside the model reads exact landmarks: it is the oracle; no detector LMKC here.
    assert_eq!(
        r["baselines"]["lmkc_oracle"]["mae"],
        r["baselines"]["lmkc"]["mae"]
    );
    assert!(
        r["baselines"]["lmkc_detector"].is_null(),
        "{}",
        r["baselines"]["lmkc_detector"]
    );
    let mae = r["model"]["mae"].as_f64().unwrap();
    let mean = r["baselines"]["mean"]["mae"].as_f64().unwrap();
    let rc = r["baselines"]["rc"]["mae"].as_f64().unwrap();
    assert_eq!(r["model"]["per_control"].as_array().unwrap().len(), 30);
    assert_eq!(r["model"]["per_group"].as_object().unwrap().len(), 7);
    eprintln!("tiny model on the held-out render: MAE {mae:.4} vs MEAN {mean:.4}, RC {rc:.4}");
    assert!(
        mae < mean,
        "a trained model must beat the training mean: model {mae} vs MEAN {mean}"
    );
    assert!(mean < rc, "MEAN {mean} vs RC {rc}");
    let sem = r["model"]["sem"].as_f64().unwrap();
    let n = r["n"].as_f64().unwrap();
    assert!((sem - r["model"]["sd"].as_f64().unwrap() / n.sqrt()).abs() < 1e-12);
    assert!(png.is_file());

    // `--split train` scores the images it was trained on (the overfitting gap's other side).
    let split: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.train.join("split.json")).unwrap())
            .unwrap();
    let tr = eval_model(
        &t.model,
        &t.train,
        "train",
        &t.dir.join("eval-train.png"),
        &[],
    );
    assert_eq!(
        tr["n"].as_u64(),
        Some(split["train"].as_array().unwrap().len() as u64)
    );
    assert!(has_note(&tr, "trained on these images"), "{}", tr["notes"]);
}

/// A copy of `model` whose contract names another `input.resize` (the weights stay: only the
/// preprocessing is compared with it).
fn with_resize(model: &Path, resize: &str, out: &Path) {
    let script = r#"
import json, sys, onnx
m = onnx.load(sys.argv[1])
for p in m.metadata_props:
    if p.key == "x2c.contract":
        c = json.loads(p.value)
        c["input"]["resize"] = sys.argv[2]
        p.value = json.dumps(c)
onnx.save(m, sys.argv[3])
"#;
    let st = Command::new(python())
        .arg("-c")
        .arg(script)
        .arg(model)
        .arg(resize)
        .arg(out)
        .status()
        .unwrap();
    assert!(
        st.success(),
        "rewriting the contract of {}",
        model.display()
    );
}

#[test]
fn python_and_rust_preprocess_and_infer_alike_on_one_png() {
    let _machine = machine(Share::Whole);
    let t = trained();
    let img = t.held_out.join("images0/000003.png");
    let rgb = image::open(&img).unwrap().into_rgb8();
    // 128 -> 64 would be a factor of 2, where bilinear with half-pixel centres is the 2 x 2 box
    // mean, i.e. area: compare the two modes on a 120 x 104 crop (factors 1.875 and 1.625).
    let crop = image::imageops::crop_imm(&rgb, 4, 12, 120, 104).to_image();
    let crop_png = t.dir.join("crop.png");
    crop.save(&crop_png).unwrap();
    let area = t.dir.join("tiny-area.onnx");
    with_resize(&t.model, "area", &area);
    let mut inputs = Vec::new();
    for (resize, model) in [("bilinear", t.model.clone()), ("area", area)] {
        let raw = t.dir.join(format!("input-{resize}.f32"));
        x2c_train(&[
            "preprocess",
            "--model",
            model.to_str().unwrap(),
            "--image",
            crop_png.to_str().unwrap(),
            "--out",
            raw.to_str().unwrap(),
        ]);
        let py: Vec<f32> = std::fs::read(&raw)
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let mut m = x2c_model::MappingModel::load(&model, 1).unwrap();
        m.prepare(crop.as_raw(), 120, 104, 3 * 120);
        let rust = m.prepared_input();
        assert_eq!(py.len(), rust.len());
        let d = py
            .iter()
            .zip(rust)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d <= 1e-4, "{resize} preprocessing differs by {d}");
        inputs.push(py);
    }
    // The two modes are different preprocessing (the comparison above could tell them apart).
    let d = inputs[0]
        .iter()
        .zip(&inputs[1])
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(d > 1e-2, "bilinear and area inputs differ by only {d}");
    python_and_rust_infer_alike(&t.model, t);
}

/// onnxruntime-python on `model` equals `MappingModel::infer` within 1e-4 on one held-out PNG,
/// and another PNG gives other controls (so the comparison can fail).
fn python_and_rust_infer_alike(model: &Path, t: &Trained) {
    let img = t.held_out.join("images0/000003.png");
    let rgb = image::open(&img).unwrap().into_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let mut m = x2c_model::MappingModel::load(model, 1).unwrap();
    let out = x2c_train(&[
        "predict",
        "--model",
        model.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let py_out: Vec<f64> = v["controls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let rs_out = m.infer(rgb.as_raw(), w, h, 3 * w).unwrap();
    let d = py_out
        .iter()
        .zip(rs_out)
        .map(|(a, b)| (a - b as f64).abs())
        .fold(0f64, f64::max);
    assert!(d <= 1e-4, "outputs differ by {d}: {py_out:?} vs {rs_out:?}");
    let other = image::open(t.held_out.join("images0/000040.png"))
        .unwrap()
        .into_rgb8();
    let o = m.infer(other.as_raw(), w, h, 3 * w).unwrap();
    assert!(o.iter().zip(rs_out).any(|(a, b)| (a - b).abs() > 1e-3));
}

/// The shipped default's departures from the paper's recipe put constants into the graph (the
/// mean image before the backbone, the SDs after the head) and train in bf16 on NHWC batches
/// with a flattened, truncated backbone: a model trained with them all (a narrow
/// `resnet10_w16_flat3`) deploys to the regress stage as exactly as one without - the export is
/// float32 and plain NCHW. (4 epochs of 400 images, a few seconds: after one epoch of 200 a
/// model still answers every image alike to 1e-5, too alike for the check to tell one image's
/// controls from another's.)
#[test]
fn short_budget_options_export_and_deploy_alike() {
    let _machine = machine(Share::Whole);
    let t = trained();
    let model = t.dir.join("tiny-short-budget.onnx");
    train_tiny(
        &t.train,
        &model,
        &[
            "--max-images",
            "400",
            "--no-lmkc",
            "--mean-image",
            "--standardize",
            "--loss",
            "mse",
            "--backbone",
            "resnet10_w16_flat3",
            // `on`, not `auto`: the bf16 path must run whether or not this CPU has AMX.
            "--bf16",
            "on",
            "--channels-last",
        ],
    );
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(t.dir.join("tiny-short-budget.train.json")).unwrap(),
    )
    .unwrap();
    let training = &report["training"];
    assert_eq!(training["mean_image"], true);
    assert_eq!(training["standardize"], true);
    assert_eq!(training["loss"], "mse");
    assert_eq!(training["bf16"], true);
    assert_eq!(training["bf16_mode"], "on");
    assert_eq!(training["channels_last"], true);
    assert_eq!(report["contract"]["backbone"], "resnet10_w16_flat3");
    python_and_rust_infer_alike(&model, t);
}

#[test]
fn demo_on_the_trained_model_reports_the_closed_loop_error() {
    let _machine = machine(Share::Whole);
    let t = trained();
    let pipeline = unique_pipeline("train-e2e-demo");
    let r = eval_json(&[
        "demo",
        "--model",
        t.model.to_str().unwrap(),
        "--frames",
        "60",
        "--fps",
        "30",
        "--pipeline",
        &pipeline,
        "--json",
    ]);
    assert_eq!(r["model_trained"], true);
    assert_eq!(r["lost"], 0);
    let cl = &r["closed_loop"];
    assert_eq!(cl["frames_with_truth"], 60, "{cl}");
    for k in ["actuated", "predicted"] {
        assert_eq!(cl[k]["per_control"].as_array().unwrap().len(), 30);
        let mae = cl[k]["mae"].as_f64().unwrap();
        assert!(mae.is_finite() && mae > 0.0, "{k} {mae}");
    }
    // The log carries what the error was computed from: truth beside the vector received, or,
    // when a frame's truth reached the actuator after the frame (a busy machine), on its own
    // `event: truth` line keyed by that frame's id (`services/actuate/src/truth.rs`).
    let log = std::fs::read_to_string(r["actuate_log"].as_str().unwrap()).unwrap();
    let (mut inline, mut late) = (0, 0);
    for line in log.lines().filter(|l| l.contains("\"truth\"")) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["truth"].as_array().map(Vec::len), Some(30), "{line}");
        if v["event"] == "truth" {
            assert!(v["truth_of"]["seq"].is_u64(), "{line}");
            late += 1;
        } else {
            assert_eq!(v["received"].as_array().map(Vec::len), Some(30), "{line}");
            inline += 1;
        }
    }
    assert_eq!(inline + late, 60, "inline {inline}, late {late}");
}

#[test]
fn python_split_and_source_identity_equal_rusts() {
    let _machine = machine(Share::Whole);
    let t = trained();
    let sp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.held_out.join("split.json")).unwrap())
            .unwrap();
    let n = std::fs::read_to_string(t.held_out.join("metadata.jsonl"))
        .unwrap()
        .lines()
        .count();
    let py: serde_json::Value =
        serde_json::from_str(x2c_train(&["split", "--n", &n.to_string(), "--seed", "12"]).trim())
            .unwrap();
    assert_eq!(py["train"], sp["train"]);
    assert_eq!(py["test"], sp["test"]);

    let img = t.train.join("images0/000001.png");
    let rust = x2c_ok(&["models", "source-id", img.to_str().unwrap()]);
    let mut cmd = Command::new(python());
    cmd.env("PYTHONPATH", repo().join("train")).args([
        "-c",
        "import sys; from x2c_train import data; print(data.source_identity(data.read_rgb(sys.argv[1])))",
        img.to_str().unwrap(),
    ]);
    let out = run_with_timeout(cmd, Duration::from_secs(60));
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        rust.split_whitespace().next().unwrap()
    );
}

fn eval_refuses(model: &Path, expect: &[&str]) {
    let t = trained();
    let mut cmd = x2c();
    cmd.args(["eval", "--model"])
        .arg(model)
        .arg("--data")
        .arg(&t.held_out);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    assert!(
        !out.status.success(),
        "eval must refuse {}",
        model.display()
    );
    let err = String::from_utf8_lossy(&out.stderr);
    let name = model.file_name().unwrap().to_str().unwrap();
    assert!(err.contains(name), "names the file: {err}");
    for e in expect {
        assert!(err.contains(e), "mentions {e:?}: {err}");
    }
}

#[test]
fn eval_refuses_models_without_contract_or_with_other_controls() {
    let _machine = machine(Share::Whole);
    eval_refuses(&fixture_model("no-contract.onnx"), &["x2c.contract"]);
    eval_refuses(
        &fixture_model("wrong-controls.onnx"),
        &[
            "output.controls",
            "expected 30 control names",
            "actual 29 names",
        ],
    );
    eval_refuses(
        &fixture_model("wrong-shape.onnx"),
        &["expected [N, 30], actual [N, 29]"],
    );
}

/// An LMKC trained on landmarks snapped to a grid (`--quantize-px`) is fed the same snapped
/// landmarks by `x2c eval`: on the same records, Rust's LMKC MAE is Python's validation MAE.
#[test]
fn quantized_lmkc_is_evaluated_on_the_same_grid() {
    let _machine = machine(Share::Whole);
    let t = trained();
    let out = t.dir.join("lmkc-q16.onnx");
    let py: serde_json::Value = serde_json::from_str(
        x2c_train(&[
            "lmkc",
            "--data",
            t.train.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quantize-px",
            "16",
            "--epochs",
            "60",
        ])
        .lines()
        .last()
        .unwrap(),
    )
    .unwrap();
    assert_eq!(py["input"]["quantize_px"].as_u64(), Some(16));
    let r = eval_model(
        &t.model,
        &t.train,
        "test",
        &t.dir.join("eval-q16.png"),
        &["--lmkc", out.to_str().unwrap()],
    );
    let rust = r["baselines"]["lmkc"]["mae"].as_f64().unwrap();
    let python = py["val_mae"].as_f64().unwrap();
    eprintln!("LMKC on a 16 px grid (128 px renders): Rust {rust:.6}, Python {python:.6}");
    assert!(
        (rust - python).abs() < 1e-5,
        "Rust {rust} vs Python {python}: the two sides snap differently"
    );
    assert!(has_note(&r, "16 x 16 px cell"), "{}", r["notes"]);
    // Given as --lmkc, a snapped LMKC is the detector row, and there is no oracle row.
    assert_eq!(
        r["baselines"]["lmkc_detector"]["mae"],
        r["baselines"]["lmkc"]["mae"]
    );
    assert!(r["baselines"]["lmkc_oracle"].is_null());

    // Given as --lmkc-detector beside the exact one (the model's own, next to it): both rows.
    let both = eval_model(
        &t.model,
        &t.train,
        "test",
        &t.dir.join("eval-both.png"),
        &["--lmkc-detector", out.to_str().unwrap()],
    );
    let det = both["baselines"]["lmkc_detector"]["mae"].as_f64().unwrap();
    let oracle = both["baselines"]["lmkc_oracle"]["mae"].as_f64().unwrap();
    assert!(
        (det - python).abs() < 1e-5,
        "detector row {det} vs Python {python}"
    );
    assert_eq!(both["baselines"]["lmkc"]["mae"].as_f64().unwrap(), oracle);
    assert!(
        oracle < det,
        "exact landmarks beat snapped ones: {oracle} vs {det}"
    );
    // An exact LMKC is refused as the detector one.
    let exact = t.model.with_extension("lmkc.onnx");
    let out = x2c()
        .args(["eval", "--model"])
        .arg(&t.model)
        .arg("--data")
        .arg(&t.train)
        .arg("--lmkc-detector")
        .arg(&exact)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("quantize_px is 0"));
}

/// The GPU run's data path with the real binary: `x2c dataset render --raw` read by the
/// trainer's loader gives the tensor the PNG render of the same seed gives, bit for bit.
#[test]
fn a_raw_render_trains_on_the_tensor_of_the_png_render() {
    let _machine = machine(Share::Half);
    let dir = scratch("raw-render");
    let (png, raw) = (dir.join("png"), dir.join("raw"));
    for (d, extra) in [(&png, None), (&raw, Some("32"))] {
        let mut args = vec![
            "dataset", "render", "--random", "200", "--seed", "21", "--size", "128", "--jobs", "1",
            "--out",
        ];
        args.push(d.to_str().unwrap());
        if let Some(side) = extra {
            args.extend(["--raw", side]);
        }
        x2c_ok(&args);
    }
    let script = r#"
import sys, torch
from x2c_train import data, schema
from x2c_train.train import load_all
spec = schema.contract("t", False, "x", 32, 32, resize="area")["input"]
a, b = (data.open_dataset(d) for d in sys.argv[1:3])
assert data.is_raw(b) and not data.is_raw(a)
assert (a.controls == b.controls).all()
idx = list(range(len(a)))
x, y = load_all(a, idx, spec, "png"), load_all(b, idx, spec, "raw")
print(len(idx), bool(torch.equal(x, y)), float((x - y).abs().max()))
"#;
    let out = Command::new(python())
        .env("PYTHONPATH", repo().join("train"))
        .arg("-c")
        .arg(script)
        .arg(&png)
        .arg(&raw)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let fields: Vec<&str> = text.split_whitespace().collect();
    assert!(
        fields[0].parse::<usize>().unwrap() > 50,
        "a render of 200 frames keeps more than 50: {text}"
    );
    assert_eq!(fields[1], "True", "raw and PNG tensors differ: {text}");
}
