//! The demo's four stages run as four processes, and in lossless mode every captured frame
//! reaches the actuator exactly once, in order.

use crate::common;

use std::collections::HashSet;
use std::time::Duration;

use common::*;

#[test]
fn lossless_demo_delivers_every_frame_once_in_order() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("demo-lossless");
    let mut cmd = x2c();
    cmd.args([
        "demo",
        "--frames",
        "120",
        "--fps",
        "0",
        "--pipeline",
        pipeline,
        "--json",
    ]);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    assert!(
        out.status.success(),
        "demo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = last_json_line(&out);

    let pids: HashSet<u64> = ["capture", "warp", "regress", "actuate"]
        .iter()
        .map(|s| r["stages"][s]["pid"].as_u64().unwrap())
        .collect();
    assert_eq!(pids.len(), 4, "four distinct processes: {pids:?}");
    assert!(!pids.contains(&0) && !pids.contains(&(std::process::id() as u64)));

    assert_eq!(r["frames_captured"], 120);
    assert_eq!(r["controls_actuated"], 120);
    assert_eq!(r["lost"], 0);
    assert_eq!(r["duplicates"], 0);
    for s in ["warp", "regress", "actuate"] {
        assert_eq!(r["stages"][s]["frames_in"], 120, "{s}");
        assert_eq!(r["stages"][s]["dropped"], 0, "{s}");
    }
    for k in ["p50", "p99", "max"] {
        assert!(r["latency_ms"][k].as_f64().unwrap() > 0.0);
        assert!(r["overhead_ms"][k].as_f64().is_some());
    }
    // The overhead hop by hop: each hop is a wake-up of the next stage, never free, and none
    // exceeds the whole capture->actuate latency.
    let latency_max = r["latency_ms"]["max"].as_f64().unwrap();
    for hop in ["capture_warp", "warp_regress", "regress_actuate"] {
        let h = &r["overhead_hops_ms"][hop];
        let (p50, max) = (h["p50"].as_f64().unwrap(), h["max"].as_f64().unwrap());
        assert!(
            p50 > 0.0 && max <= latency_max,
            "{hop}: {h} (latency max {latency_max})"
        );
    }
    // The shipped default is trained (models/README.md); the performer's ground truth gives the
    // closed-loop error of every frame.
    assert_eq!(r["model_trained"], true);
    assert_eq!(r["closed_loop"]["frames_with_truth"], 120);
    assert!(r["closed_loop"]["predicted"]["mae"].as_f64().unwrap() > 0.0);

    let log = read_log(std::path::Path::new(r["actuate_log"].as_str().unwrap()));
    let seqs: Vec<u64> = log.iter().map(|l| l.1).collect();
    assert_eq!(
        seqs,
        (0..120).collect::<Vec<u64>>(),
        "every frame once, in order"
    );
    assert_eq!(
        log.iter().map(|l| l.0).collect::<HashSet<_>>().len(),
        1,
        "one stream"
    );
    // Nothing of the pipeline is left running or mapped.
    assert!(pids.iter().all(|&p| !alive(p as u32)));
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
}

#[test]
fn realtime_demo_counts_every_drop() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("demo-realtime");
    let mut cmd = x2c();
    cmd.args([
        "demo",
        "--frames",
        "150",
        "--fps",
        "0",
        "--mode",
        "realtime",
        "--pipeline",
        pipeline,
        "--json",
    ]);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    assert!(
        out.status.success(),
        "demo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = last_json_line(&out);
    assert_eq!(r["frames_captured"], 150);
    let log = read_log(std::path::Path::new(r["actuate_log"].as_str().unwrap()));
    assert_eq!(
        log.last().unwrap().1,
        149,
        "the newest (last) frame always arrives"
    );
    // Each stage accounts for every frame id: handled + dropped (sequence gaps) = captured.
    for s in ["warp", "regress"] {
        let st = &r["stages"][s];
        assert_eq!(
            st["frames_out"].as_u64().unwrap() + st["dropped"].as_u64().unwrap(),
            150,
            "{s}: {st}"
        );
    }
    let act = &r["stages"]["actuate"];
    assert_eq!(
        log.len() as u64 + act["dropped"].as_u64().unwrap(),
        150,
        "actuate: {act}"
    );
}

#[test]
fn constant_model_reaches_the_actuator_unchanged() {
    let _machine = machine(Share::Half);
    // A model whose output is the neutral pose: the actuator's commands must be exactly it,
    // which checks output mapping, message layout and the envelope end to end.
    let pipeline = &unique_pipeline("demo-neutral");
    let model = fixture_model("constant-neutral.onnx");
    let mut cmd = x2c();
    cmd.args([
        "demo",
        "--frames",
        "20",
        "--fps",
        "0",
        "--pipeline",
        pipeline,
        "--json",
        "--model",
    ])
    .arg(&model);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    assert!(
        out.status.success(),
        "demo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = last_json_line(&out);
    assert_eq!(r["model_id"], "x2c-constant-neutral");
    let neutral = x2c_shared::schema::neutral();
    let log = read_log(std::path::Path::new(r["actuate_log"].as_str().unwrap()));
    assert_eq!(log.len(), 20);
    for (_, seq, cmd) in &log {
        for (i, (&got, &want)) in cmd.iter().zip(neutral.iter()).enumerate() {
            assert!(
                (got - want as f64).abs() < 1e-5,
                "frame {seq} control {i}: {got} vs {want}"
            );
        }
    }
}
