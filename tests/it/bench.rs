//! Every benchmark command runs to completion (short, no timing thresholds): shape and sanity
//! of their JSON, so none of them can silently break again (`x2c bench bus` once deadlocked in
//! its own connect handshake and nothing noticed).

use crate::common;

use common::{last_json_line, machine, run_with_timeout, x2c, Share};
use std::time::Duration;

fn last_json(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().expect("a last line");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("last line is not JSON ({e}): {line}"))
}

#[test]
fn bench_bus_completes_with_four_rows_in_order() {
    let _machine = machine(Share::Half);
    let out = x2c()
        .args([
            "bench",
            "bus",
            "--frames",
            "50",
            "--rate-frames",
            "10",
            "--json",
        ])
        .output()
        .unwrap();
    let v = last_json(&out);
    let rows = v.as_array().expect("a JSON array");
    assert_eq!(rows.len(), 4, "{v}");
    let want = [
        ("bus", false, 50),
        ("uds", false, 50),
        ("bus", true, 10),
        ("uds", true, 10),
    ];
    for (row, (transport, rated, frames)) in rows.iter().zip(want) {
        assert_eq!(row["transport"], transport, "{row}");
        let rate = row["rate_hz"].as_f64().unwrap();
        assert_eq!(rate > 0.0, rated, "{row}");
        assert_eq!(row["frames"], frames, "{row}");
        let (p50, p99, max) = (
            row["p50_us"].as_f64().unwrap(),
            row["p99_us"].as_f64().unwrap(),
            row["max_us"].as_f64().unwrap(),
        );
        assert!(p50 > 0.0 && p50 <= p99 && p99 <= max, "{row}");
    }
}

#[test]
fn bench_wake_measures_both_doorbells() {
    let _machine = machine(Share::Half);
    let out = x2c()
        .args(["bench", "wake", "--wakes", "20", "--hz", "200", "--json"])
        .output()
        .unwrap();
    let v = last_json(&out);
    let rows = v.as_array().expect("a JSON array");
    assert_eq!(rows.len(), 2, "{v}");
    for (row, kind) in rows.iter().zip(["event", "eventfd"]) {
        assert_eq!(row["kind"], kind);
        assert_eq!(row["wakes"], 20);
        let (p50, p99) = (
            row["p50_us"].as_f64().unwrap(),
            row["p99_us"].as_f64().unwrap(),
        );
        assert!(p50 > 0.0 && p50 <= p99, "{row}");
    }
}

#[test]
fn bench_overhead_reports_hops_and_the_floor() {
    let _machine = machine(Share::Whole);
    let out = x2c()
        .args([
            "bench", "overhead", "--runs", "1", "--frames", "30", "--fps", "60", "--wakes", "10",
            "--json",
        ])
        .output()
        .unwrap();
    let v = last_json(&out);
    let runs = v.as_array().expect("a JSON array");
    assert_eq!(runs.len(), 1);
    let r = &runs[0];
    assert_eq!(r["controls_actuated"], 30, "{r}");
    assert_eq!(r["lost"], 0, "{r}");
    assert_eq!(r["floor"].as_array().unwrap().len(), 2);
    let oh_p99 = r["overhead_ms"]["p99"].as_f64().unwrap();
    let mut hop_sum_p50 = 0.0;
    for hop in ["capture_warp", "warp_regress", "regress_actuate"] {
        let h = &r["overhead_hops_ms"][hop];
        let p50 = h["p50"].as_f64().unwrap();
        assert!(p50 > 0.0, "hop {hop} measured: {r}");
        hop_sum_p50 += p50;
    }
    assert!(oh_p99 > 0.0 && hop_sum_p50 > 0.0, "{r}");
}

#[test]
fn bench_swap_measures_a_swap_and_a_restart() {
    let _machine = machine(Share::Whole);
    let out = x2c()
        .args([
            "bench", "swap", "--swaps", "1", "--kills", "1", "--fps", "30",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let v = last_json(&out);
    assert_eq!(
        (v["swaps"].as_u64(), v["kills"].as_u64()),
        (Some(1), Some(1)),
        "{v}"
    );
    let restarts = v["restart_ms"].as_array().expect("restart_ms");
    assert_eq!(restarts.len(), 1, "{v}");
    assert!(restarts[0].as_f64().is_some_and(|ms| ms > 0.0), "{v}");
    assert_eq!(v["duplicates"], 0, "{v}");
    assert!(v["frames_received"].as_u64().unwrap_or(0) >= 30, "{v}");
}

#[test]
fn bench_record_measures_the_three_producers() {
    let _machine = machine(Share::Whole);
    let out = x2c()
        .args(["bench", "record", "--frames", "20", "--json"])
        .output()
        .unwrap();
    let v = last_json(&out);
    let rows = v.as_array().expect("a JSON array");
    let kinds: Vec<&str> = rows.iter().map(|r| r["kind"].as_str().unwrap()).collect();
    assert_eq!(
        kinds,
        ["no tap", "tap, no recorder", "tap, recorder subscribed"]
    );
    for r in rows {
        assert_eq!(r["frames"], 20, "{r}");
        assert!(r["send_p50_us"].as_f64().unwrap() <= r["send_p99_us"].as_f64().unwrap());
    }
    // Only a subscribed recorder gets copies, and it gets every one here (it keeps up).
    assert_eq!(rows[0]["recorded"], 0);
    assert_eq!(rows[1]["recorded"], 0);
    assert_eq!(rows[2]["recorded"], 20);
}

/// `x2c bench session` runs end to end: both variants of each round, the recorded file held
/// every frame, and the medians are there. No thresholds on the times.
#[cfg(feature = "session")]
#[test]
fn bench_session_runs_the_set_without_and_with_a_recorder() {
    let _machine = machine(Share::Whole);
    let out = x2c()
        .args([
            "bench", "session", "--rounds", "1", "--frames", "30", "--json",
        ])
        .output()
        .unwrap();
    let v = last_json(&out);
    let runs = v["runs"].as_array().expect("runs");
    let recorder: Vec<bool> = runs.iter().map(|r| r["recorder"] == true).collect();
    assert_eq!(recorder, [false, true], "{v}");
    for r in runs {
        assert_eq!(r["controls_actuated"], 30, "{r}");
        assert_eq!(r["lost"], 0, "{r}");
    }
    assert_eq!(runs[0]["frames_recorded"], 0);
    assert_eq!(runs[1]["frames_recorded"], 30, "{}", runs[1]);
    assert!(runs[1]["file_bytes"].as_u64().unwrap_or(0) > 0);
    assert!(
        v["regress_actuate_p99_ms"][1].as_f64().unwrap_or(0.0) > 0.0,
        "{v}"
    );
}

/// `x2c bench hosts` runs end to end (two real bridges on loopback): every row is there and
/// the fixed-rate run is lossless. No thresholds on the times.
#[test]
fn bench_hosts_runs_and_its_fixed_rate_run_is_lossless() {
    let _machine = machine(Share::Whole);
    let out = run_with_timeout(
        {
            let mut c = x2c();
            c.args([
                "bench",
                "hosts",
                "--messages",
                "10",
                "--frames",
                "5",
                "--rate-frames",
                "30",
                "--idle-s",
                "1",
                "--json",
            ]);
            c
        },
        Duration::from_secs(240),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = last_json_line(&out);
    let rows = r["latency"].as_array().expect("latency rows");
    assert_eq!(rows.len(), 4, "{r}");
    for row in rows {
        assert!(row["count"].as_u64().unwrap() > 0, "{row}");
        assert!(row["p50_us"].as_f64().unwrap() > 0.0, "{row}");
    }
    assert_eq!(r["rate"]["frames"], 30);
    assert_eq!(r["rate"]["received"], 30);
    assert_eq!(r["rate"]["lost"], 0);
    // The floors and the paced rows of the same run (issue 31): Zenoh alone, the wake-up
    // floor, vectors paced at the rate and vectors sent while frames cross.
    let zenoh = r["zenoh_alone"].as_array().expect("zenoh_alone");
    assert_eq!(zenoh.len(), 2, "{r}");
    assert_eq!(zenoh[0]["count"], 10);
    assert_eq!(zenoh[1]["count"], 5);
    assert_eq!(r["wake_floor"].as_array().map(Vec::len), Some(2), "{r}");
    assert_eq!(r["paced"]["count"], 10);
    assert_eq!(
        r["vectors_with_frames"]["count"], 30,
        "one vector per frame"
    );
    for row in zenoh.iter().chain([&r["paced"], &r["vectors_with_frames"]]) {
        assert!(row["p50_us"].as_f64().unwrap() > 0.0, "{row}");
    }
    // The paced vectors and those sent just after each frame, hop by hop, from the bridges'
    // stamps: six hops each, every vector that has every stamp counted in each.
    for (key, sent) in [("paced_hops", 10), ("with_frames_hops", 30)] {
        let hops = r[key].as_array().expect(key);
        assert_eq!(hops.len(), 6, "{key}: {r}");
        for h in hops {
            let n = h["count"].as_u64().unwrap();
            assert!((1..=sent).contains(&n), "{h}");
            assert_eq!(h["count"], hops[0]["count"], "{h}");
        }
        assert!(hops[0]["p50_us"].as_f64().unwrap() > 0.0, "{}", hops[0]);
    }
    // Each bridge idle and at the rate, with its threads counted.
    let loads = r["bridges"].as_array().expect("bridges");
    assert_eq!(loads.len(), 4, "{r}");
    for l in loads {
        assert!(l["threads"].as_u64().unwrap() > 1, "{l}");
        assert!(l["wakeups_per_s"].as_f64().unwrap() > 0.0, "{l}");
    }
}
