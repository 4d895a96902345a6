//! Live closed-loop error of a pipeline run on a source with ground truth (the synthetic
//! performer): what the actuator commanded, and what the model predicted, against the controls
//! the frame was rendered from.
//!
//! The actuator joins each control vector with the frame's ground truth (truth service, keyed by
//! (stream_id, seq)) and writes both into its JSONL log (`received`, `truth`, `command`); this
//! module reads that log. "Actuated" uses the lines whose vector was commanded (a vector
//! superseded within one tick never reached the robot) and compares the tick's command - after
//! the safety envelope's clamps and velocity/acceleration limits - with the truth; "predicted"
//! compares every received vector with its truth. A truth that reached the actuator only after
//! its vector was logged comes on its own line (`"truth_of": {"stream_id", "seq"}`) and is
//! joined here by frame id.

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};
use x2c_shared::schema::NUM_CONTROLS;

use crate::metrics::{Accumulator, Summary};

#[derive(Debug, thiserror::Error)]
pub enum ClosedLoopError {
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{path} line {line}: {msg}")]
    Line {
        path: std::path::PathBuf,
        line: usize,
        msg: String,
    },
}

#[derive(Debug, Deserialize)]
struct FrameId {
    stream_id: u64,
    seq: u64,
}

/// The fields of an actuator log line this module reads.
#[derive(Debug, Deserialize)]
struct Line {
    #[serde(default)]
    stream_id: u64,
    seq: Option<u64>,
    #[serde(default)]
    truth_of: Option<FrameId>,
    #[serde(default)]
    commanded: bool,
    #[serde(default)]
    command: Vec<f32>,
    #[serde(default)]
    received: Option<Vec<f32>>,
    #[serde(default)]
    truth: Option<Vec<f32>>,
}

/// Closed-loop error of one run.
#[derive(Debug, Clone, Serialize)]
pub struct ClosedLoop {
    /// Control vectors whose frame had ground truth.
    pub frames_with_truth: usize,
    /// Commanded (after the safety envelope) vs ground truth.
    pub actuated: Summary,
    /// The model's output as received vs ground truth.
    pub predicted: Summary,
}

fn arr(v: &[f32]) -> Option<[f32; NUM_CONTROLS]> {
    v.try_into().ok()
}

/// Reads an actuator JSONL log; `None` when no line carries ground truth (a source without it,
/// or an actuator that does not record it).
pub fn from_actuate_log(path: &Path) -> Result<Option<ClosedLoop>, ClosedLoopError> {
    let text = std::fs::read_to_string(path).map_err(|source| ClosedLoopError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut lines = Vec::new();
    let mut late = std::collections::HashMap::new();
    for (i, l) in text.lines().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        let line: Line = serde_json::from_str(l).map_err(|e| ClosedLoopError::Line {
            path: path.to_path_buf(),
            line: i + 1,
            msg: e.to_string(),
        })?;
        match (&line.truth_of, line.truth.as_deref().and_then(arr)) {
            (Some(id), Some(t)) => {
                late.insert((id.stream_id, id.seq), t);
            }
            _ => lines.push(line),
        }
    }
    let (mut act, mut pred, mut n) = (Accumulator::default(), Accumulator::default(), 0);
    for line in lines {
        let Some(seq) = line.seq else { continue };
        let truth = line
            .truth
            .as_deref()
            .and_then(arr)
            .or_else(|| late.get(&(line.stream_id, seq)).copied());
        let Some(truth) = truth else { continue };
        n += 1;
        if let Some(r) = line.received.as_deref().and_then(arr) {
            pred.add(&r, &truth);
        }
        if line.commanded {
            if let Some(c) = arr(&line.command) {
                act.add(&c, &truth);
            }
        }
    }
    if n == 0 {
        return Ok(None);
    }
    Ok(Some(ClosedLoop {
        frames_with_truth: n,
        actuated: act.summary(),
        predicted: pred.summary(),
    }))
}

/// The demo summary's lines: overall, per group, and per control (abbreviation = MAE).
pub fn print_summary(cl: &ClosedLoop, out: &mut dyn Write) -> std::io::Result<()> {
    for (what, s) in [
        ("actuated vs truth", &cl.actuated),
        ("predicted vs truth", &cl.predicted),
    ] {
        let groups: Vec<String> = s
            .per_group
            .iter()
            .map(|(g, v)| format!("{g} {v:.4}"))
            .collect();
        writeln!(out,
            "closed loop, {what} ({} vectors): MAE {:.4} (SD {:.4}, MAE/range {:.4}); per group: {}",
            s.n,
            s.mae,
            s.sd,
            s.mae_normalized,
            groups.join(", ")
        )?;
    }
    let per: Vec<String> = cl
        .actuated
        .per_control
        .iter()
        .map(|c| format!("{}={:.3}", c.abbrev, c.mae))
        .collect();
    writeln!(
        out,
        "closed loop, actuated MAE per control: {}",
        per.join(" ")
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use x2c_shared::schema::{index_of, neutral};

    #[test]
    fn reads_truth_lines_and_skips_the_rest() {
        let dir = std::env::temp_dir().join(format!("x2c-eval-cl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.jsonl");
        let n = neutral().to_vec();
        let jp = index_of("Jaw Pitch").unwrap();
        let mut off = n.clone();
        off[jp] -= 0.3;
        let lines = [
            serde_json::json!({"event": "start", "controls": []}),
            serde_json::json!({"seq": 0, "commanded": true, "command": off, "received": n, "truth": n}),
            serde_json::json!({"seq": 1, "commanded": false, "command": off, "received": off, "truth": n}),
            serde_json::json!({"seq": 2, "commanded": true, "command": n}),
            serde_json::json!({"stream_id": 5, "seq": 3, "commanded": true, "command": off, "received": off}),
            serde_json::json!({"event": "truth", "truth_of": {"stream_id": 5, "seq": 3}, "truth": n}),
            serde_json::json!({"event": "stop"}),
        ];
        let text: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
        std::fs::write(&p, text.join("\n")).unwrap();
        let cl = from_actuate_log(&p).unwrap().unwrap();
        assert_eq!(
            cl.frames_with_truth, 3,
            "seq 3's truth came late, on its own line"
        );
        assert_eq!(cl.actuated.n, 2, "only commanded lines with truth");
        assert!((cl.actuated.per_control[jp].mae - 0.3).abs() < 1e-6);
        assert_eq!(cl.predicted.n, 3);
        assert!((cl.predicted.per_control[jp].mae - 0.2).abs() < 1e-6);

        std::fs::write(&p, lines[3].to_string()).unwrap();
        assert!(from_actuate_log(&p).unwrap().is_none());
        std::fs::write(&p, "{oops").unwrap();
        assert!(from_actuate_log(&p).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
