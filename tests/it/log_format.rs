//! One log: with `--log-format json` every stderr line of `x2c demo` - the supervisor's and
//! all four stages' - is one JSON object with a level, a time stamp and the stage it came from.

use crate::common;

use std::collections::BTreeSet;
use std::time::Duration;

use common::*;

#[test]
fn demo_log_format_json_makes_every_stderr_line_a_json_object_with_level_time_and_stage() {
    let _machine = machine(Share::Half);
    let pipeline = unique_pipeline("logjson");
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.args([
                "demo",
                "--frames",
                "20",
                "--fps",
                "0",
                "--json",
                "--log-format",
                "json",
                "--pipeline",
                &pipeline,
            ]);
            c
        },
        Duration::from_secs(180),
    );
    assert!(out.status.success(), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let mut stages = BTreeSet::new();
    let mut n = 0;
    for line in stderr.lines() {
        let v: serde_json::Value = serde_json::from_str(line)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {line}\nall:\n{stderr}"));
        assert!(v["level"].as_str().is_some_and(|l| !l.is_empty()), "{line}");
        assert!(
            v["timestamp"].as_str().is_some_and(|t| t.contains('T')),
            "{line}"
        );
        let stage = v["span"]["stage"]
            .as_str()
            .unwrap_or_else(|| panic!("no stage: {line}"));
        stages.insert(stage.to_string());
        n += 1;
    }
    assert!(n > 0, "the demo logged nothing");
    // The actuator's line a second (and one for the part-second before it stopped) carries
    // its numbers as fields of their own: every vector the 20 frames made is counted once.
    let seconds: Vec<serde_json::Value> = stderr
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["fields"]["message"] == "actuator: the last second")
        .collect();
    assert!(!seconds.is_empty(), "no per-second line:\n{stderr}");
    for v in &seconds {
        assert_eq!(v["span"]["stage"], "actuate", "{v}");
        for k in [
            "tick",
            "ticks",
            "vectors",
            "stale_ticks",
            "tick_late_max_us",
            "link_sent",
        ] {
            assert!(v["fields"][k].is_u64(), "field {k} is a number: {v}");
        }
    }
    let vectors: u64 = seconds
        .iter()
        .map(|v| v["fields"]["vectors"].as_u64().unwrap())
        .sum();
    assert_eq!(vectors, 20, "{seconds:?}");
    // The actuator logs its cold start; the supervisor logs the set's start.
    assert!(stages.contains("actuate"), "{stages:?}\n{stderr}");
    // The demo's own summary on stdout is untouched.
    assert_eq!(last_json_line(&out)["controls_actuated"], 20);
}

#[test]
fn text_lines_carry_time_level_and_the_process_span() {
    let _machine = machine(Share::Half);
    let out = std::process::Command::new(
        std::path::Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-regress"),
    )
    .args(["--config", "/nonexistent/x2c.toml"])
    .output()
    .unwrap();
    assert_eq!(out.status.code(), Some(78), "a missing config is permanent");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let line = stderr.lines().last().unwrap_or_default();
    assert!(line.contains("ERROR"), "{line}");
    assert!(
        line.contains("stage=\"regress\"") || line.contains("stage=regress"),
        "{line}"
    );
    assert!(line.contains("/nonexistent/x2c.toml"), "{line}");
}
