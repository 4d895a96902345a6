//! `x2c-bridge --floor`: Zenoh alone, the floor `x2c bench hosts` puts beside the bridges. Two
//! sessions in two processes, as the bridges are (this one for host `a`, a child
//! `x2c-bridge --floor-peer` for host `b`), each with the configuration its host's bridge would
//! open (its two sessions, vectors on the control one and frames on the frames one; endpoints, the set's logins, the generated access control, the bridge's Zenoh worker
//! pools), no bridge threads and no iceoryx2: a control vector and a 512x512 frame put from
//! `a`'s session with the bridge's own priority, congestion control, express flag and a 24-byte
//! attachment, timed from just before the put (its stamp rides in the attachment) to the
//! subscriber callback in `b`'s process, on the one monotonic clock of this machine, paced at
//! the pipeline's rate. Two processes, not two sessions of one: with one Zenoh worker a
//! process's two sessions share the thread that writes and the thread that reads, which hides
//! the wake-up the receiving host always pays. This lives in the bridge because only the
//! bridge links Zenoh; it prints one JSON line of the samples, in nanoseconds.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use x2c_shared::config::PipelineConfig;
use x2c_shared::time::{monotonic_ns, sleep_until_ns};
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::streams::zerr;

/// Longest wait for one message, and for the two sessions to connect.
const LIMIT: Duration = Duration::from_secs(30);
/// The attachment's length (the bridge's `Meta`); its first 8 bytes carry the put's stamp, 0
/// on the probes sent until the peer's subscriber is known.
const ATTACHMENT: usize = 24;

/// Host `h`'s two sessions, as its bridge opens them: (control, frames).
fn open(cfg: &PipelineConfig, h: &str) -> Result<(zenoh::Session, zenoh::Session)> {
    let opened = |zc: zenoh::Config| {
        zenoh::open(zc)
            .wait()
            .map_err(|e| anyhow::anyhow!("opening the Zenoh session of {h}: {e}"))
    };
    let control = opened(crate::session::zenoh_config(cfg, h)?)?;
    let frames = crate::session::frames_config(cfg, h)?
        .with_context(|| format!("Zenoh alone: no frames cross to or from host {h}"))?;
    Ok((control, opened(frames)?))
}

fn keys(cfg: &PipelineConfig) -> (String, String) {
    let names = x2c_shared::bus::ServiceNames::new(&cfg.pipeline.name);
    (names.controls(), names.frames())
}

/// `n` puts of `bytes` on `key`, one every `period_ns`, each stamped in its attachment.
fn put_paced(
    a: &zenoh::Session,
    key: &str,
    (bytes, priority, express): (usize, Priority, bool),
    n: usize,
    period_ns: u64,
) -> Result<()> {
    let publisher = a
        .declare_publisher(key.to_string())
        .priority(priority)
        .congestion_control(CongestionControl::Block)
        .express(express)
        .wait()
        .map_err(zerr)?;
    let payload = vec![0u8; bytes];
    let stamped = |t0: u64| {
        let mut att = [0u8; ATTACHMENT];
        att[..8].copy_from_slice(&t0.to_le_bytes());
        att.to_vec()
    };
    // Until the peer's subscriber is known here (Zenoh says so on a matching listener), then
    // a few probes it ignores, on the same schedule as the timed puts.
    let (matched_tx, matched) = crossbeam_channel::bounded::<()>(1);
    let _listener = publisher
        .matching_listener()
        .callback(move |m| {
            if m.matching() {
                let _ = matched_tx.try_send(());
            }
        })
        .wait()
        .map_err(zerr)?;
    if !publisher.matching_status().wait().map_err(zerr)?.matching()
        && matched.recv_timeout(LIMIT).is_err()
    {
        bail!("Zenoh alone: the two sessions did not connect within {LIMIT:?}");
    }
    const PROBES: usize = 5;
    let mut next = monotonic_ns();
    for i in 0..PROBES + n {
        next += period_ns;
        sleep_until_ns(next);
        let z = ZBytes::from(payload.clone());
        let t0 = if i < PROBES { 0 } else { monotonic_ns() };
        publisher
            .put(z)
            .attachment(stamped(t0))
            .wait()
            .map_err(zerr)?;
    }
    Ok(())
}

/// Runs the floor of `cfg`'s hosts `a` and `b` (host `b` in a child process) and prints
/// `{"control_ns": [...], "frame_ns": [...]}`.
pub fn run(
    config: &Path,
    cfg: &PipelineConfig,
    messages: usize,
    frames: usize,
    fps: f64,
) -> Result<()> {
    let exe = std::env::current_exe().context("the bridge's own path")?;
    let mut peer = Command::new(exe)
        .arg("--config")
        .arg(config)
        .args(["--host", "b", "--floor-peer"])
        .arg(messages.to_string())
        .args(["--floor-frames", &frames.to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .context("starting the floor's peer")?;
    let mut out = BufReader::new(peer.stdout.take().context("the peer's output")?);
    let mut line = String::new();
    out.read_line(&mut line).context("the peer's first line")?;
    if line.trim() != "ready" {
        let _ = peer.kill();
        bail!("the floor's peer did not start: {:?}", line.trim());
    }
    let (a, a_frames) = open(cfg, "a")?;
    let (controls, frames_key) = keys(cfg);
    let period_ns = (1e9 / fps.max(1.0)) as u64;
    let control_bytes = std::mem::size_of::<x2c_shared::msg::ControlMsg>();
    let frame_bytes = 512 * 512 * 3 + std::mem::size_of::<x2c_shared::msg::FrameHeader>();
    let sent = put_paced(
        &a,
        &controls,
        (control_bytes, Priority::RealTime, true),
        messages,
        period_ns,
    )
    .and_then(|()| {
        put_paced(
            &a_frames,
            &frames_key,
            (frame_bytes, Priority::DataLow, false),
            frames,
            period_ns,
        )
    });
    line.clear();
    let read = out.read_line(&mut line);
    let status = peer.wait();
    let _ = a.close().wait();
    let _ = a_frames.close().wait();
    sent?;
    read.context("the peer's samples")?;
    if !status.map(|s| s.success()).unwrap_or(false) {
        bail!("the floor's peer failed (its error is on stderr)");
    }
    write!(std::io::stdout().lock(), "{line}")?;
    Ok(())
}

/// `x2c-bridge --floor-peer N`: host `b`'s side of [`run`]: says `ready` once its session is
/// open, times `n` control vectors and `frames` frames from their stamps, prints the samples.
pub fn peer(cfg: &PipelineConfig, n: usize, frames: usize) -> Result<()> {
    let (b, b_frames) = open(cfg, "b")?;
    let (controls, frames_key) = keys(cfg);
    let listen = |b: &zenoh::Session,
                  key: String|
     -> Result<(
        zenoh::pubsub::Subscriber<()>,
        crossbeam_channel::Receiver<u64>,
    )> {
        let (tx, rx) = crossbeam_channel::bounded::<u64>(1024);
        let sub = b
            .declare_subscriber(key)
            .callback(move |sample| {
                let t1 = monotonic_ns();
                let Some(att) = sample.attachment().map(|a| a.to_bytes()) else {
                    return;
                };
                let Some(t0) = att.get(..8).and_then(|s| <[u8; 8]>::try_from(s).ok()) else {
                    return;
                };
                let t0 = u64::from_le_bytes(t0);
                if t0 != 0 {
                    let _ = tx.try_send(t1.saturating_sub(t0));
                }
            })
            .wait()
            .map_err(zerr)?;
        Ok((sub, rx))
    };
    let (_c, control_rx) = listen(&b, controls)?;
    let (_f, frame_rx) = listen(&b_frames, frames_key)?;
    writeln!(std::io::stdout().lock(), "ready")?;
    let collect =
        |rx: &crossbeam_channel::Receiver<u64>, n: usize, what: &str| -> Result<Vec<u64>> {
            (0..n)
                .map(|_| {
                    rx.recv_timeout(LIMIT).map_err(|_| {
                        anyhow::anyhow!("Zenoh alone: a {what} did not arrive within {LIMIT:?}")
                    })
                })
                .collect()
        };
    let control = collect(&control_rx, n, "control vector")?;
    let frame = collect(&frame_rx, frames, "frame")?;
    writeln!(
        std::io::stdout().lock(),
        "{}",
        serde_json::json!({"control_ns": control, "frame_ns": frame})
    )?;
    let _ = b.close().wait();
    let _ = b_frames.close().wait();
    Ok(())
}
