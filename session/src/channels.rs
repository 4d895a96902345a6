//! The channels of a session file: one topic per kind of message, its schema name and its JSON
//! Schema. One home for these facts: the writer, `x2c session info`, the replay and the tests
//! (Rust and Python) all take the topics and schemas from here (the Python test reads them
//! back from the file itself).
//!
//! Every channel is JSON (`message_encoding` "json", `schema encoding` "jsonschema"): Foxglove,
//! Lichtblick and the `mcap` Python package read it without generated code, and a lab can read
//! a message with `jq`. Images are Foxglove's `foxglove.RawImage` with the pixels base64 in
//! `data` (Foxglove's JSON convention for bytes): lossless, so a replay gives back the exact
//! pixels, at the price of 4/3 the bytes before compression (zstd takes most of it back).
//! A lossy `CompressedImage` (JPEG) could not replay the original input.

use serde_json::{json, Value};
use x2c_shared::msg::Stage;

/// Which channel a message goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    /// Capture's frames (`frames/rec`), `foxglove.RawImage`.
    CaptureFrames,
    /// Warp's frames (`warped/rec`), `foxglove.RawImage`.
    WarpedFrames,
    /// Regress's control vectors (`controls/rec`), `x2c.ControlVector`.
    Controls,
    /// The actuator's per-tick commands, `x2c.Tick`.
    Ticks,
    /// What each actuator tick took (vectors with their arrival, e-stops, resets, skipped
    /// deadlines), `x2c.Arrival`: with the vectors, what a replay through the envelope needs.
    Arrivals,
    /// The performer's ground truth, `x2c.GroundTruth`.
    Truth,
    /// A stage's telemetry, `x2c.StageTelemetry`.
    Telemetry(Stage),
    /// The actuator's own telemetry (link, limits), `x2c.ActuatorTelemetry`.
    ActuatorTelemetry,
    /// The supervisor's event log, `foxglove.Log`.
    Events,
}

impl Topic {
    /// Every topic, in the order the info lists them.
    pub fn all() -> Vec<Topic> {
        let mut v = vec![
            Topic::CaptureFrames,
            Topic::WarpedFrames,
            Topic::Controls,
            Topic::Ticks,
            Topic::Arrivals,
        ];
        v.push(Topic::Truth);
        v.extend(Stage::ALL.iter().map(|&s| Topic::Telemetry(s)));
        v.push(Topic::ActuatorTelemetry);
        v.push(Topic::Events);
        v
    }

    /// The topic's name in the file.
    pub fn name(self) -> String {
        match self {
            Topic::CaptureFrames => "/capture/image".into(),
            Topic::WarpedFrames => "/warp/image".into(),
            Topic::Controls => "/regress/controls".into(),
            Topic::Ticks => "/actuate/ticks".into(),
            Topic::Arrivals => "/actuate/arrivals".into(),
            Topic::Truth => "/capture/truth".into(),
            Topic::Telemetry(s) => format!("/{}/telemetry", s.as_str()),
            Topic::ActuatorTelemetry => "/actuate/link".into(),
            Topic::Events => "/events".into(),
        }
    }

    /// The topic a name in a file stands for.
    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::all().into_iter().find(|t| t.name() == name)
    }

    /// The schema's name (Foxglove picks its panels by it).
    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::CaptureFrames | Topic::WarpedFrames => "foxglove.RawImage",
            Topic::Controls => "x2c.ControlVector",
            Topic::Ticks => "x2c.Tick",
            Topic::Arrivals => "x2c.Arrival",
            Topic::Truth => "x2c.GroundTruth",
            Topic::Telemetry(_) => "x2c.StageTelemetry",
            Topic::ActuatorTelemetry => "x2c.ActuatorTelemetry",
            Topic::Events => "foxglove.Log",
        }
    }

    /// The JSON Schema of the topic's messages.
    pub fn schema(self) -> Value {
        match self {
            Topic::CaptureFrames | Topic::WarpedFrames => raw_image(),
            Topic::Controls => control_vector(),
            Topic::Ticks => tick(),
            Topic::Arrivals => arrival(),
            Topic::Truth => ground_truth(),
            Topic::Telemetry(_) => stage_telemetry(),
            Topic::ActuatorTelemetry => actuator_telemetry(),
            Topic::Events => log(),
        }
    }
}

fn object(title: &str, properties: Value, required: &[&str]) -> Value {
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": required,
    })
}

fn time() -> Value {
    json!({
        "type": "object",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
        },
        "required": ["sec", "nsec"]
    })
}

fn uint() -> Value {
    json!({"type": "integer", "minimum": 0})
}

/// The 30 controls by name (canonical order and units, `controls.csv`).
fn named_values() -> Value {
    let props: serde_json::Map<String, Value> = x2c_shared::schema::controls()
        .iter()
        .map(|c| (c.name.to_string(), json!({"type": "number"})))
        .collect();
    let names: Vec<&str> = x2c_shared::schema::controls()
        .iter()
        .map(|c| c.name)
        .collect();
    json!({"type": "object", "properties": props, "required": names, "additionalProperties": false})
}

fn stamps() -> Value {
    let props: serde_json::Map<String, Value> = Stage::ALL
        .iter()
        .map(|s| {
            let t = json!({"type": "object", "properties": {"recv_ns": uint(), "done_ns": uint()},
                           "required": ["recv_ns", "done_ns"]});
            (s.as_str().to_string(), t)
        })
        .collect();
    json!({"type": "object", "properties": props})
}

fn raw_image() -> Value {
    object(
        "foxglove.RawImage",
        json!({
            "timestamp": time(),
            "frame_id": {"type": "string", "description": "the camera's coordinate frame"},
            "width": uint(),
            "height": uint(),
            "encoding": {"type": "string", "enum": ["rgb8"]},
            "step": uint(),
            "data": {"type": "string", "contentEncoding": "base64"},
            "stream_id": {"type": "integer", "description": "x2c: the frame's stream"},
            "seq": {"type": "integer", "description": "x2c: the frame's seq in its stream"},
            "capture_ns": uint(),
            "stamps": stamps()
        }),
        &[
            "timestamp",
            "frame_id",
            "width",
            "height",
            "encoding",
            "step",
            "data",
            "stream_id",
            "seq",
        ],
    )
}

fn control_vector() -> Value {
    object(
        "x2c.ControlVector",
        json!({
            "stream_id": uint(), "seq": uint(), "capture_ns": uint(),
            "model_id": {"type": "string"},
            "values": named_values(),
            "valid_mask": uint(),
            "last": {"type": "boolean"},
            "stamps": stamps()
        }),
        &[
            "stream_id",
            "seq",
            "model_id",
            "values",
            "valid_mask",
            "stamps",
        ],
    )
}

fn tick() -> Value {
    object(
        "x2c.Tick",
        json!({
            "tick": uint(), "t_ns": uint(), "pid": uint(),
            "command": named_values(),
            "stale": {"type": "boolean"}, "estop": {"type": "boolean"},
            "stopping": {"type": "boolean", "description": "the actuator is easing to neutral before it exits"},
            "follows": {"oneOf": [
                {"type": "null"},
                {"type": "object", "properties": {"stream_id": uint(), "seq": uint(), "capture_ns": uint()},
                 "required": ["stream_id", "seq"]}
            ]},
            "vectors": uint(),
            "flags": uint()
        }),
        &[
            "tick", "t_ns", "command", "stale", "estop", "follows", "vectors",
        ],
    )
}

fn arrival() -> Value {
    object(
        "x2c.Arrival",
        json!({
            "pid": uint(),
            "kind": {"type": "string", "enum": ["start", "vector", "estop", "reset", "skip"]},
            "tick": uint(), "t_ns": uint(), "first_t_ns": uint(), "period_ns": uint(),
            "stream_id": uint(), "seq": uint(), "capture_ns": uint(), "recv_ns": uint(),
            "skipped": uint()
        }),
        &["pid", "kind", "tick", "t_ns", "first_t_ns", "period_ns"],
    )
}

fn ground_truth() -> Value {
    object(
        "x2c.GroundTruth",
        json!({"stream_id": uint(), "seq": uint(), "values": named_values()}),
        &["stream_id", "seq", "values"],
    )
}

fn latency() -> Value {
    json!({"type": "object", "properties": {"p50": uint(), "p99": uint(), "max": uint(), "count": uint()}})
}

fn stage_telemetry() -> Value {
    object(
        "x2c.StageTelemetry",
        json!({
            "stage": {"type": "string"}, "state": {"type": "string"},
            "pid": uint(), "generation": uint(), "published_ns": uint(),
            "frames_in": uint(), "frames_out": uint(), "dropped": uint(),
            "undelivered": uint(), "errors": uint(),
            "rate_in_hz": {"type": "number"}, "rate_out_hz": {"type": "number"},
            "compute_us": latency(), "since_capture_us": latency(), "overhead_us": latency(),
            "last_seq": uint()
        }),
        &[
            "stage",
            "state",
            "pid",
            "published_ns",
            "frames_in",
            "frames_out",
        ],
    )
}

fn actuator_telemetry() -> Value {
    object(
        "x2c.ActuatorTelemetry",
        json!({
            "pid": uint(), "published_ns": uint(), "ticks": uint(),
            "link": {"type": "string"}, "link_sent": uint(), "link_errors": uint(),
            "link_frames_hz": {"type": "number"},
            "command": named_values(),
            "clamped_mask": uint(), "held_mask": uint(), "flags": uint()
        }),
        &["pid", "published_ns", "ticks", "link", "command"],
    )
}

fn log() -> Value {
    object(
        "foxglove.Log",
        json!({
            "timestamp": time(),
            "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal", "minimum": 0, "maximum": 5},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": uint()
        }),
        &["timestamp", "level", "message", "name", "file", "line"],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_has_a_name_of_its_own_and_an_object_schema() {
        let all = Topic::all();
        let mut names: Vec<String> = all.iter().map(|t| t.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), all.len());
        for t in all {
            assert_eq!(Topic::from_name(&t.name()), Some(t));
            let s = t.schema();
            assert_eq!(s["type"], "object");
            assert_eq!(s["title"], t.schema_name());
        }
    }
}
