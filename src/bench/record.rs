//! `x2c bench record`: what the recording side channel costs the stage that sends a frame.
//!
//! One process sends 512 x 512 RGB frames on a frame service three ways, in one run: without a
//! recording tap (the baseline), with a tap nobody is subscribed to (the cost when no recorder
//! runs: one read of the subscriber count), and with a subscribed recorder (one copy of the
//! frame into the recording service, `bus::RecordingTap`). The time is the producer's
//! `send_with` (loan, fill, send, notify; the fill is the same every row), per frame.

use std::io::{self, Write};
use std::time::Duration;

use anyhow::Result;
use serde::Serialize;
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::FrameHeader;
use x2c_shared::stats::percentile_sorted;
use x2c_shared::time::monotonic_ns;

#[derive(Debug, Clone, Serialize)]
pub struct RecordRow {
    pub kind: String,
    pub frames: usize,
    pub bytes: usize,
    pub send_p50_us: f64,
    pub send_p99_us: f64,
    /// Frames the recorder received (0 without one).
    pub recorded: u64,
}

fn row(kind: &str, bytes: usize, mut ns: Vec<u64>, recorded: u64) -> RecordRow {
    ns.sort_unstable();
    RecordRow {
        kind: kind.into(),
        frames: ns.len(),
        bytes,
        send_p50_us: percentile_sorted(&ns, 50.0) as f64 / 1e3,
        send_p99_us: percentile_sorted(&ns, 99.0) as f64 / 1e3,
        recorded,
    }
}

/// Runs the three rows, `frames` frames each.
pub fn run(frames: usize) -> Result<Vec<RecordRow>> {
    let (w, h) = (512usize, 512usize);
    let bytes = 3 * w * h;
    let pipeline = format!("bench-rec-{}", std::process::id());
    let bus = Bus::open(
        &pipeline,
        "x2c-bench-record",
        DeliveryMode::Realtime,
        Duration::from_millis(10),
    )?;
    let service = bus.names().frames();
    let consumer = bus.frame_receiver(&service)?;
    let mut rows = Vec::new();
    for kind in ["no tap", "tap, no recorder", "tap, recorder subscribed"] {
        let mut tx = bus.frame_sender(&service, bytes)?;
        if kind != "no tap" {
            tx.attach_recording(bus.recording_tap(&service, bytes)?);
        }
        let recorder = match kind {
            "tap, recorder subscribed" => Some(bus.recording_receiver(&service)?),
            _ => None,
        };
        let mut ns = Vec::with_capacity(frames);
        let mut recorded = 0u64;
        for i in 0..frames {
            let t0 = monotonic_ns();
            tx.send_with(bytes, |hdr, px| {
                px.fill(i as u8);
                *hdr = FrameHeader {
                    seq: i as u64,
                    width: w as u32,
                    height: h as u32,
                    stride: 3 * w as u32,
                    pixel_format: 1,
                    ..FrameHeader::default()
                };
            })?;
            ns.push(monotonic_ns() - t0);
            while consumer.try_recv()?.is_some() {}
            if let Some(r) = &recorder {
                while r.try_recv()?.is_some() {
                    recorded += 1;
                }
            }
        }
        rows.push(row(kind, bytes, ns, recorded));
    }
    Ok(rows)
}

pub fn print_table(rows: &[RecordRow], out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "| producer | frames | bytes | send p50 (us) | send p99 (us) | recorded |"
    )?;
    writeln!(out, "|---|---|---|---|---|---|")?;
    for r in rows {
        writeln!(
            out,
            "| {} | {} | {} | {:.1} | {:.1} | {} |",
            r.kind, r.frames, r.bytes, r.send_p50_us, r.send_p99_us, r.recorded
        )?;
    }
    Ok(())
}
