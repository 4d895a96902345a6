//! One stream drives the robot. A second process on the same host publishes hostile control
//! vectors on the pipeline's controls service (NaN and 1e30 values, stamps 10 s ahead, seq
//! 10^12, its own stream id and model id) while `x2c up` runs. The actuator follows only the
//! regress process its supervisor started: every vector it logs (and so every command it
//! sends) is regress's, its drop counter stays 0, and telemetry's `foreign` counts the
//! intruder's vectors.

use crate::common;

use std::time::Duration;

use common::*;
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{ControlMsg, StageTimes, ALL_VALID, MODEL_ID_LEN};
use x2c_shared::NUM_CONTROLS;

const INTRUDER_STREAM: u64 = 0xdead_beef;
const SENT: u64 = 40;

fn hostile(i: u64) -> ControlMsg {
    let mut model_id = [0u8; MODEL_ID_LEN];
    model_id[..8].copy_from_slice(b"intruder");
    let values = std::array::from_fn(|k| match k % 3 {
        0 => f32::NAN,
        1 => 1e30,
        _ => -1e30,
    });
    ControlMsg {
        stream_id: INTRUDER_STREAM,
        seq: 1_000_000_000_000 + i,
        capture_ns: x2c_shared::time::monotonic_ns() + 10_000_000_000,
        stages: [StageTimes::default(); 4],
        values,
        valid_mask: ALL_VALID,
        flags: 0,
        model_id,
    }
}

#[test]
fn a_second_publisher_on_the_controls_service_moves_nothing_and_is_counted() {
    let _machine = machine(Share::Half);
    let pipeline = &unique_pipeline("foreign");
    let dir = scratch("foreign");
    // Endless at 30 fps: stopped with `x2c down` once the intruder is counted.
    let cfg = write_config(
        &dir,
        pipeline,
        &repo().join("models/x2c-untrained-tiny.onnx"),
        0,
        30.0,
        "lossless",
    );
    let log = dir.join("actuate.jsonl");
    let mut up = spawn_up(&cfg);
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(&log).len() > 10),
        "the pipeline never ran"
    );
    let bus = Bus::open(
        pipeline,
        "intruder",
        DeliveryMode::Lossless,
        Duration::from_secs(1),
    )
    .unwrap();
    let tx = bus
        .sender::<ControlMsg>(&bus.names().controls())
        .expect("a second publisher may open the service");
    // In bursts the actuator's queue can take; each burst counted before the next.
    let foreign = || {
        status_json(pipeline)["stages"]["actuate"]["foreign"]
            .as_u64()
            .unwrap_or(0)
    };
    for burst in 0..SENT / 8 {
        for i in 0..8 {
            tx.send(hostile(burst * 8 + i)).unwrap();
        }
        let want = (burst + 1) * 8;
        assert!(
            wait_until(Duration::from_secs(60), || foreign() >= want),
            "foreign = {} after {want} sent ({} undelivered)",
            foreign(),
            tx.undelivered()
        );
    }
    assert_eq!(foreign(), SENT);
    let status = status_json(pipeline);
    let actuate = &status["stages"]["actuate"];
    // The intruder's own ports go first: `down` then finds no x2c object of this pipeline left.
    drop(tx);
    drop(bus);
    down(pipeline, &mut up);

    assert_eq!(
        actuate["dropped"], 0,
        "no sequence jump became a counter: {actuate}"
    );
    let lines = log_lines(&log);
    assert!(lines.len() > 10);
    let mut last = None;
    for l in &lines {
        assert_eq!(l["model_id"], "x2c-untrained-tiny-v0", "{l}");
        assert_ne!(l["stream_id"], INTRUDER_STREAM, "{l}");
        let seq = l["seq"].as_u64().unwrap();
        assert!(seq < 1_000_000_000, "{l}");
        // Regress's own stream, in order, none missing.
        if let Some(p) = last {
            assert_eq!(seq, p + 1, "{l}");
        }
        last = Some(seq);
        let received = l["received"].as_array().unwrap();
        assert_eq!(received.len(), NUM_CONTROLS);
        assert!(
            received
                .iter()
                .all(|v| v.as_f64().is_some_and(|x| x.abs() < 10.0)),
            "{l}"
        );
    }
}
