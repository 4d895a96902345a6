//! Each bus message as the JSON its channel's schema ([`crate::channels`]) describes. The
//! inverse for what a replay reads back (control vectors, ticks) is here too, so the two
//! directions cannot drift apart.

use base64::Engine;
use serde_json::{json, Map, Value};
use x2c_shared::msg::{
    ActuatorTelemetry, ArrivalMsg, ControlMsg, EventMsg, FrameHeader, GroundTruthMsg, Stage,
    StageState, StageTimes, Telemetry, TickMsg, ARRIVAL_ESTOP, ARRIVAL_RESET, ARRIVAL_SKIP,
    ARRIVAL_START, ARRIVAL_VECTOR, FLAG_LAST, TICK_ESTOP, TICK_STALE, TICK_STOPPING,
};
use x2c_shared::schema::NUM_CONTROLS;

/// A `{sec, nsec}` time from ns.
pub fn time(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

/// The 30 values by name, canonical order.
pub fn named(values: &[f32; NUM_CONTROLS]) -> Value {
    let m: Map<String, Value> = x2c_shared::schema::controls()
        .iter()
        .zip(values)
        .map(|(c, v)| (c.name.to_string(), json!(v)))
        .collect();
    Value::Object(m)
}

/// The 30 values back from [`named`]; `None` if one is missing or not a number.
pub fn values_of(v: &Value) -> Option<[f32; NUM_CONTROLS]> {
    let mut out = [0.0f32; NUM_CONTROLS];
    for (o, c) in out.iter_mut().zip(x2c_shared::schema::controls()) {
        *o = v.get(c.name)?.as_f64()? as f32;
    }
    Some(out)
}

fn stamps(stages: &[StageTimes; 4]) -> Value {
    let m: Map<String, Value> = Stage::ALL
        .iter()
        .map(|s| {
            let t = stages[s.index()];
            (
                s.as_str().to_string(),
                json!({"recv_ns": t.recv_ns, "done_ns": t.done_ns}),
            )
        })
        .collect();
    Value::Object(m)
}

/// A `foxglove.RawImage` of one frame, written straight into `out` (cleared first): the pixels
/// are base64 encoded into the buffer itself, no intermediate string. `stamp_ns` is the
/// message's `timestamp` (wall clock), `camera` its `frame_id`.
pub fn raw_image(out: &mut Vec<u8>, h: &FrameHeader, pixels: &[u8], stamp_ns: u64, camera: &str) {
    out.clear();
    let head = json!({
        "timestamp": time(stamp_ns),
        "frame_id": camera,
        "width": h.width,
        "height": h.height,
        "encoding": "rgb8",
        "step": h.stride,
        "stream_id": h.stream_id,
        "seq": h.seq,
        "capture_ns": h.capture_ns,
        "stamps": stamps(&h.stages),
    });
    // `{...}` without its closing brace, then `,"data":"<base64>"}`.
    let mut s = head.to_string();
    s.pop();
    out.extend_from_slice(s.as_bytes());
    out.extend_from_slice(b",\"data\":\"");
    let at = out.len();
    let n = base64::encoded_len(pixels.len(), true).unwrap_or(0);
    out.resize(at + n, 0);
    let written = base64::engine::general_purpose::STANDARD
        .encode_slice(pixels, &mut out[at..])
        .unwrap_or(0);
    out.truncate(at + written);
    out.extend_from_slice(b"\"}");
}

/// The pixels of a [`raw_image`] message back, with its width, height and step.
pub fn pixels_of(v: &Value) -> Option<(u32, u32, u32, Vec<u8>)> {
    let data = base64::engine::general_purpose::STANDARD
        .decode(v.get("data")?.as_str()?)
        .ok()?;
    let dim = |k: &str| v.get(k).and_then(Value::as_u64).map(|x| x as u32);
    Some((dim("width")?, dim("height")?, dim("step")?, data))
}

/// The pixels of a [`raw_image`] message decoded straight into `out` (exactly its length: the
/// rows as the message packs them, `step` bytes each); `None` if the message has no pixels or
/// they are not `out.len()` bytes.
pub fn pixels_into(v: &Value, out: &mut [u8]) -> Option<()> {
    let n = base64::engine::general_purpose::STANDARD
        .decode_slice(v.get("data")?.as_str()?, out)
        .ok()?;
    (n == out.len()).then_some(())
}

fn nul_str(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

/// An `x2c.ControlVector`.
pub fn control(m: &ControlMsg) -> Value {
    json!({
        "stream_id": m.stream_id,
        "seq": m.seq,
        "capture_ns": m.capture_ns,
        "model_id": nul_str(&m.model_id),
        "values": named(&m.values),
        "valid_mask": m.valid_mask,
        "last": m.flags & FLAG_LAST != 0,
        "stamps": stamps(&m.stages),
    })
}

/// An `x2c.ControlVector` back: the fields a replay needs (id, capture time, values, validity,
/// flags); the stage stamps stay zero.
pub fn control_of(v: &Value) -> Option<ControlMsg> {
    let u = |k: &str| v.get(k).and_then(Value::as_u64);
    let mut model_id = [0u8; x2c_shared::msg::MODEL_ID_LEN];
    let id = v.get("model_id")?.as_str()?.as_bytes();
    let n = id.len().min(model_id.len());
    model_id[..n].copy_from_slice(&id[..n]);
    Some(ControlMsg {
        stream_id: u("stream_id")?,
        seq: u("seq")?,
        capture_ns: u("capture_ns").unwrap_or(0),
        stages: [StageTimes::default(); 4],
        values: values_of(v.get("values")?)?,
        valid_mask: u("valid_mask")? as u32,
        flags: if v.get("last").and_then(Value::as_bool) == Some(true) {
            FLAG_LAST
        } else {
            0
        },
        model_id,
    })
}

/// An `x2c.Tick`.
pub fn tick(t: &TickMsg) -> Value {
    let follows = t
        .source()
        .map(|id| json!({"stream_id": id.stream, "seq": id.seq, "capture_ns": t.capture_ns}));
    json!({
        "tick": t.tick,
        "t_ns": t.t_ns,
        "pid": t.pid,
        "command": named(&t.command),
        "stale": t.flags & TICK_STALE != 0,
        "estop": t.flags & TICK_ESTOP != 0,
        "stopping": t.flags & TICK_STOPPING != 0,
        "follows": follows,
        "vectors": t.vectors,
        "flags": t.flags,
    })
}

const ARRIVAL_KINDS: [(u32, &str); 5] = [
    (ARRIVAL_START, "start"),
    (ARRIVAL_VECTOR, "vector"),
    (ARRIVAL_ESTOP, "estop"),
    (ARRIVAL_RESET, "reset"),
    (ARRIVAL_SKIP, "skip"),
];

/// An `x2c.Arrival`.
pub fn arrival(a: &ArrivalMsg) -> Value {
    let kind = ARRIVAL_KINDS
        .iter()
        .find(|k| k.0 == a.kind)
        .map_or("unknown", |k| k.1);
    json!({
        "pid": a.pid, "kind": kind, "tick": a.tick, "t_ns": a.t_ns,
        "first_t_ns": a.first_t_ns, "period_ns": a.period_ns,
        "stream_id": a.stream_id, "seq": a.seq, "capture_ns": a.capture_ns,
        "recv_ns": a.recv_ns, "skipped": a.skipped,
    })
}

/// An `x2c.Arrival` back (`None`: a field missing, or a kind this version does not know).
pub fn arrival_of(v: &Value) -> Option<ArrivalMsg> {
    let u = |k: &str| v.get(k).and_then(Value::as_u64);
    let kind = v.get("kind")?.as_str()?;
    let kind = ARRIVAL_KINDS.iter().find(|k| k.1 == kind)?.0;
    Some(ArrivalMsg {
        pid: u("pid")? as u32,
        kind,
        tick: u("tick")?,
        t_ns: u("t_ns")?,
        first_t_ns: u("first_t_ns")?,
        period_ns: u("period_ns")?,
        stream_id: u("stream_id").unwrap_or(0),
        seq: u("seq").unwrap_or(0),
        capture_ns: u("capture_ns").unwrap_or(0),
        recv_ns: u("recv_ns").unwrap_or(0),
        skipped: u("skipped").unwrap_or(0),
    })
}

/// An `x2c.GroundTruth`.
pub fn truth(m: &GroundTruthMsg) -> Value {
    json!({"stream_id": m.stream_id, "seq": m.seq, "values": named(&m.values)})
}

/// An `x2c.StageTelemetry`.
pub fn telemetry(t: &Telemetry) -> Value {
    let lat = |l: &x2c_shared::msg::LatencyUs| json!({"p50": l.p50, "p99": l.p99, "max": l.max, "count": l.count});
    let stage = Stage::ALL
        .iter()
        .find(|s| s.index() as u32 == t.stage)
        .map_or("unknown", |s| s.as_str());
    json!({
        "stage": stage,
        "state": StageState::from_u32(t.state).as_str(),
        "pid": t.pid,
        "generation": t.generation,
        "published_ns": t.published_ns,
        "frames_in": t.frames_in,
        "frames_out": t.frames_out,
        "dropped": t.dropped,
        "undelivered": t.undelivered,
        "errors": t.errors,
        "rate_in_hz": t.rate_in_hz,
        "rate_out_hz": t.rate_out_hz,
        "compute_us": lat(&t.compute),
        "since_capture_us": lat(&t.since_capture),
        "overhead_us": lat(&t.overhead),
        "last_seq": t.last_seq,
    })
}

/// An `x2c.ActuatorTelemetry`.
pub fn actuator(t: &ActuatorTelemetry) -> Value {
    json!({
        "pid": t.pid,
        "published_ns": t.published_ns,
        "ticks": t.ticks,
        "link": nul_str(&t.link),
        "link_sent": t.link_sent,
        "link_errors": t.link_errors,
        "link_frames_hz": t.link_frames_hz,
        "command": named(&t.command),
        "clamped_mask": t.clamped_mask,
        "held_mask": t.held_mask,
        "flags": t.flags,
    })
}

/// A `foxglove.Log` of one supervisor event (level: info; one that says failed/exited: warning).
pub fn event(e: &EventMsg, stamp_ns: u64) -> Value {
    let text = nul_str(&e.text);
    let lower = text.to_lowercase();
    let level = if ["fail", "exited", "error", "e-stop"]
        .iter()
        .any(|w| lower.contains(w))
    {
        3
    } else {
        2
    };
    json!({
        "timestamp": time(stamp_ns),
        "level": level,
        "message": text,
        "name": "x2c supervisor",
        "file": "",
        "line": e.index,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_image_message_is_json_and_gives_back_its_pixels() {
        let h = FrameHeader {
            stream_id: 7,
            seq: 3,
            width: 2,
            height: 2,
            stride: 6,
            pixel_format: 1,
            ..Default::default()
        };
        let px: Vec<u8> = (0..12).collect();
        let mut out = Vec::new();
        raw_image(&mut out, &h, &px, 1_500_000_000, "camera");
        let v: Value = serde_json::from_slice(&out).expect("valid JSON");
        assert_eq!(v["timestamp"], json!({"sec": 1, "nsec": 500_000_000}));
        assert_eq!(
            (v["stream_id"].as_u64(), v["seq"].as_u64()),
            (Some(7), Some(3))
        );
        assert_eq!(pixels_of(&v), Some((2, 2, 6, px)));
    }

    #[test]
    fn an_arrival_comes_back_as_it_went() {
        for kind in [
            ARRIVAL_START,
            ARRIVAL_VECTOR,
            ARRIVAL_ESTOP,
            ARRIVAL_RESET,
            ARRIVAL_SKIP,
        ] {
            let a = ArrivalMsg {
                pid: 3,
                kind,
                tick: 40,
                t_ns: 900,
                first_t_ns: 100,
                period_ns: 20,
                stream_id: 8,
                seq: 12,
                capture_ns: 700,
                recv_ns: 880,
                skipped: 2,
            };
            assert_eq!(arrival_of(&arrival(&a)), Some(a));
        }
    }

    #[test]
    fn a_control_vector_comes_back_as_it_went() {
        let mut m = ControlMsg {
            stream_id: 5,
            seq: 9,
            capture_ns: 11,
            stages: [StageTimes::default(); 4],
            values: std::array::from_fn(|i| i as f32 * 0.03),
            valid_mask: x2c_shared::msg::ALL_VALID,
            flags: FLAG_LAST,
            model_id: [0; x2c_shared::msg::MODEL_ID_LEN],
        };
        m.model_id[..3].copy_from_slice(b"abc");
        let back = control_of(&control(&m)).expect("decodes");
        assert_eq!(back, m);
    }
}
