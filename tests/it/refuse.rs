//! A missing or mismatched model: the set refuses to start with a one-line error naming the
//! file and the expected vs actual value, and nothing is left running.

use crate::common;

use std::time::Duration;

use common::*;

fn refuses(name: &str, pipeline: &str, model: std::path::PathBuf, expect: &[&str]) {
    let dir = scratch(name);
    let cfg = write_config(&dir, pipeline, &model, 0, 30.0, "lossless");
    let mut cmd = x2c();
    cmd.arg("up").arg("--config").arg(&cfg);
    let out = run_with_timeout(cmd, Duration::from_secs(90));
    // A model that is missing or fails its contract is a permanent configuration error.
    assert_eq!(out.status.code(), Some(78), "{name}: up must fail with 78");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains(" ERROR ") && last.contains("stage=\"supervisor\""),
        "{name}: the supervisor's own error line: {stderr}"
    );
    let file = model.file_name().unwrap().to_str().unwrap();
    assert!(last.contains(file), "{name}: error names the file: {last}");
    for e in expect {
        assert!(last.contains(e), "{name}: error mentions {e:?}: {last}");
    }
    // Nothing left: no stage process of this config, no live node, no stale shared memory.
    let cfg_s = cfg.display().to_string();
    assert!(
        wait_until(Duration::from_secs(5), || processes_mentioning(&cfg_s)
            .is_empty()),
        "{name}: leftover processes {:?}",
        processes_mentioning(&cfg_s)
    );
    assert!(
        stale_shm(pipeline).is_empty(),
        "{name}: {:?}",
        stale_shm(pipeline)
    );
}

#[test]
fn missing_model_file() {
    let _machine = machine(Share::Half);
    refuses(
        "missing",
        &unique_pipeline("refuse-missing"),
        std::path::PathBuf::from("/nonexistent/dir/model-missing.onnx"),
        &["file not found"],
    );
}

#[test]
fn model_without_contract() {
    let _machine = machine(Share::Half);
    refuses(
        "nocontract",
        &unique_pipeline("refuse-nocontract"),
        fixture_model("no-contract.onnx"),
        &["x2c.contract"],
    );
}

#[test]
fn model_with_other_controls() {
    let _machine = machine(Share::Half);
    refuses(
        "controls",
        &unique_pipeline("refuse-controls"),
        fixture_model("wrong-controls.onnx"),
        &[
            "output.controls",
            "expected 30 control names",
            "actual 29 names",
        ],
    );
}

#[test]
fn model_with_wrong_output_shape() {
    let _machine = machine(Share::Half);
    refuses(
        "shape",
        &unique_pipeline("refuse-shape"),
        fixture_model("wrong-shape.onnx"),
        &[
            "output `controls` shape",
            "expected [N, 30]",
            "actual [N, 29]",
        ],
    );
}

#[test]
fn model_with_wrong_input_name() {
    let _machine = machine(Share::Half);
    refuses(
        "input",
        &unique_pipeline("refuse-input"),
        fixture_model("wrong-input-name.onnx"),
        &["input tensor", "expected `image`", "pixels"],
    );
}

#[test]
fn malformed_config_names_key_and_line() {
    let _machine = machine(Share::Half);
    let dir = scratch("badcfg");
    let cfg = write_config(
        &dir,
        &unique_pipeline("refuse-cfg"),
        &fixture_model("constant-neutral.onnx"),
        0,
        30.0,
        "lossless",
    );
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("fps = 30", "fps = \"fast\"");
    std::fs::write(&cfg, text).unwrap();
    let mut cmd = x2c();
    cmd.arg("up").arg("--config").arg(&cfg);
    let out = run_with_timeout(cmd, Duration::from_secs(30));
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("line 7")
            && stderr.contains("key `capture.fps`")
            && stderr.contains("pipeline.toml"),
        "{stderr}"
    );
}
