//! `x2c-bridge --floor`: Zenoh alone, the floor `x2c bench hosts` puts beside the bridges. Two
//! sessions in this one process, each with the configuration its host's bridge would open
//! (endpoints, the set's logins, the generated access control), no bridge threads and no
//! iceoryx2: a control vector and a 512x512 frame put from host `a`'s session with the bridge's
//! own priority, congestion control, express flag and a 24-byte attachment, timed from just
//! before the put to the subscriber callback on host `b`'s session, paced at the pipeline's rate.
//! This lives in the bridge because only the bridge links Zenoh; it prints one JSON line of the
//! samples, in nanoseconds.

use std::time::Duration;

use anyhow::{bail, Result};
use x2c_shared::config::PipelineConfig;
use x2c_shared::time::{monotonic_ns, sleep_until_ns};
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::streams::zerr;

/// Longest wait for one message, and for the two sessions to connect.
const LIMIT: Duration = Duration::from_secs(30);

/// One payload's samples: `n` puts of `bytes` on `key`, one every `period_ns`.
fn samples(
    (a, b): (&zenoh::Session, &zenoh::Session),
    key: &str,
    (bytes, priority, express): (usize, Priority, bool),
    n: usize,
    period_ns: u64,
) -> Result<Vec<u64>> {
    let (tx, rx) = crossbeam_channel::bounded::<u64>(64);
    let _sub = b
        .declare_subscriber(key.to_string())
        .callback(move |_| {
            let _ = tx.try_send(monotonic_ns());
        })
        .wait()
        .map_err(zerr)?;
    let publisher = a
        .declare_publisher(key.to_string())
        .priority(priority)
        .congestion_control(CongestionControl::Block)
        .express(express)
        .wait()
        .map_err(zerr)?;
    let payload = vec![0u8; bytes];
    let attachment = [0u8; 24];
    // Until the sessions have met and the subscriber is known on `a`'s side.
    let deadline = monotonic_ns() + LIMIT.as_nanos() as u64;
    loop {
        let _ = publisher
            .put(ZBytes::from(payload.clone()))
            .attachment(attachment.to_vec())
            .wait();
        if rx.recv_timeout(Duration::from_millis(100)).is_ok() {
            break;
        }
        if monotonic_ns() > deadline {
            bail!("Zenoh alone: the two sessions did not connect within {LIMIT:?}");
        }
    }
    while rx.recv_timeout(Duration::from_millis(50)).is_ok() {}
    let mut out = Vec::with_capacity(n);
    let mut next = monotonic_ns();
    for _ in 0..n {
        next += period_ns;
        sleep_until_ns(next);
        let z = ZBytes::from(payload.clone());
        let t0 = monotonic_ns();
        publisher
            .put(z)
            .attachment(attachment.to_vec())
            .wait()
            .map_err(zerr)?;
        match rx.recv_timeout(LIMIT) {
            Ok(t1) => out.push(t1.saturating_sub(t0)),
            Err(_) => bail!("Zenoh alone: a message did not arrive within {LIMIT:?}"),
        }
    }
    Ok(out)
}

/// Runs the floor of `cfg`'s hosts `a` and `b` and prints
/// `{"control_ns": [...], "frame_ns": [...]}`.
pub fn run(cfg: &PipelineConfig, messages: usize, frames: usize, fps: f64) -> Result<()> {
    let open = |h: &str| -> Result<zenoh::Session> {
        let zc = crate::session::zenoh_config(cfg, h)?;
        zenoh::open(zc)
            .wait()
            .map_err(|e| anyhow::anyhow!("opening the Zenoh session of {h}: {e}"))
    };
    let (b, a) = (open("b")?, open("a")?);
    let names = x2c_shared::bus::ServiceNames::new(&cfg.pipeline.name);
    let period_ns = (1e9 / fps.max(1.0)) as u64;
    let control = samples(
        (&a, &b),
        &names.controls(),
        (
            std::mem::size_of::<x2c_shared::msg::ControlMsg>(),
            Priority::RealTime,
            true,
        ),
        messages,
        period_ns,
    )?;
    let frame_bytes = 512 * 512 * 3 + std::mem::size_of::<x2c_shared::msg::FrameHeader>();
    let frame = samples(
        (&a, &b),
        &names.frames(),
        (frame_bytes, Priority::DataLow, false),
        frames,
        period_ns,
    )?;
    println!(
        "{}",
        serde_json::json!({"control_ns": control, "frame_ns": frame})
    );
    let _ = a.close().wait();
    let _ = b.close().wait();
    Ok(())
}
