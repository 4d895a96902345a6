//! `x2c monitor --foxglove ADDR`: the session's channels live, over the Foxglove WebSocket
//! protocol (`foxglove.websocket.v1`, github.com/foxglove/ws-protocol), so Foxglove and
//! Lichtblick show a running set with the same channels and schemas a session file has.
//!
//! Why our own server on `tungstenite` (sync, one thread per client) and not Foxglove's SDK:
//! the SDK needs Rust 1.88 and brings tokio, its own schemas (protobuf) and an MCAP writer of
//! its own; the protocol's read-only subset is four JSON ops and one binary frame, and the
//! channels are exactly the recorder's (`super::imp::Reading`, `super::imp::encode_item`).
//!
//! Read-only, like the TUI: `serverInfo` advertises no capability (no client publishing, no
//! services, no parameters); a client's `advertise`, binary message, service call or parameter
//! op is answered with an error `status` and ignored. Loopback only unless `--allow-remote`;
//! frames (a person's face) only with `--frames`, and `--frames` only on loopback; frames come
//! from the recording side channels, never as a lossless consumer. A client that cannot keep
//! up loses messages (a bounded queue per client, counted), never slows the set.

use std::collections::HashMap;
use std::io::Write as _;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use crossbeam_channel::{Receiver, Sender, TrySendError};
use serde_json::{json, Value};
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::Message;
use x2c_session::{SessionClock, Topic};

use super::imp::{encode_item, Item, Progress, Reading};

/// The longest the accept loop waits for a connection before it looks at the stop flag again.
const ACCEPT_WAIT: Duration = Duration::from_millis(100);

/// Waits until `listener` has a connection to accept, or `limit` passed (poll(2): an event with
/// a deadline, not a sleep).
fn wait_readable(listener: &TcpListener, limit: Duration) {
    use std::os::fd::AsRawFd;
    let mut fd = libc::pollfd {
        fd: listener.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one pollfd we own, for the duration of the call; the fd is the listener's, open.
    unsafe { libc::poll(&mut fd, 1, limit.as_millis() as libc::c_int) };
}

/// The protocol's subprotocol name.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Messages queued per client before the oldest are dropped for it.
const CLIENT_QUEUE: usize = 1024;

/// Why `--foxglove` refuses to serve.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// Not a loopback address, without `--allow-remote`.
    #[error("--foxglove {0}: not a loopback address; the live view serves the robot's data to whoever connects: give --allow-remote to serve it on {0}")]
    NotLoopback(SocketAddr),
    /// Frames show a person's face: loopback only.
    #[error("--frames with --foxglove {0}: frames (a person's face) are served on loopback only")]
    FramesOffLoopback(SocketAddr),
}

/// What `x2c monitor --foxglove` serves.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    pub addr: SocketAddr,
    pub allow_remote: bool,
    pub frames: bool,
}

impl LiveOptions {
    /// The refusals, before anything is opened.
    pub fn check(&self) -> Result<(), LiveError> {
        let ip = self.addr.ip();
        if self.frames && !ip.is_loopback() {
            return Err(LiveError::FramesOffLoopback(self.addr));
        }
        if !ip.is_loopback() && !self.allow_remote {
            return Err(LiveError::NotLoopback(self.addr));
        }
        Ok(())
    }
}

/// The channels served, by id (1..): every session topic, images only with `--frames`.
fn channels(frames: bool) -> Vec<(u32, Topic)> {
    Topic::all()
        .into_iter()
        .filter(|t| frames || !matches!(t, Topic::CaptureFrames | Topic::WarpedFrames))
        .enumerate()
        .map(|(i, t)| (i as u32 + 1, t))
        .collect()
}

fn advertise(frames: bool) -> String {
    let list: Vec<Value> = channels(frames)
        .into_iter()
        .map(|(id, t)| {
            json!({
                "id": id,
                "topic": t.name(),
                "encoding": "json",
                "schemaName": t.schema_name(),
                "schema": t.schema().to_string(),
                "schemaEncoding": "jsonschema",
            })
        })
        .collect();
    json!({"op": "advertise", "channels": list}).to_string()
}

/// One message for the clients: its channel, its time (ns, the session clock), its JSON.
#[derive(Clone)]
struct Out {
    channel: u32,
    t_ns: u64,
    data: Arc<Vec<u8>>,
}

type Clients = Arc<Mutex<Vec<Sender<Out>>>>;

/// Serves `pipeline` (on `host`) until `stop()`; `serving` is called with the bound address.
pub fn serve(
    pipeline: &str,
    host: Option<&str>,
    o: &LiveOptions,
    stop: impl Fn() -> bool,
    serving: impl FnOnce(SocketAddr) -> Result<()>,
) -> Result<()> {
    o.check()?;
    let listener = TcpListener::bind(o.addr).with_context(|| format!("binding {}", o.addr))?;
    let bound = listener.local_addr()?;
    listener.set_nonblocking(true)?;
    let clients: Clients = Arc::default();
    let quit = Arc::new(AtomicBool::new(false));
    let clock = SessionClock::start();
    let reader = {
        let (pipeline, host, frames) = (pipeline.to_string(), host.map(str::to_string), o.frames);
        let (clients, quit) = (clients.clone(), quit.clone());
        std::thread::Builder::new()
            .name("foxglove-reader".into())
            .spawn(move || read(&pipeline, host.as_deref(), frames, clock, &clients, &quit))?
    };
    serving(bound)?;
    tracing::info!(address = %bound, frames = o.frames, "serving the live view (foxglove.websocket.v1)");
    let mut handlers = Vec::new();
    while !stop() && !quit.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                let (tx, rx) = crossbeam_channel::bounded(CLIENT_QUEUE);
                clients.lock().unwrap_or_else(|e| e.into_inner()).push(tx);
                let (quit, frames) = (quit.clone(), o.frames);
                handlers.push(std::thread::spawn(move || {
                    if let Err(e) = client(stream, &rx, frames, &quit) {
                        tracing::info!(peer = %peer, error = %e, "foxglove client gone");
                    }
                }));
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                wait_readable(&listener, ACCEPT_WAIT);
            }
            Err(e) => return Err(e).context("accepting a connection"),
        }
    }
    quit.store(true, Ordering::Relaxed);
    let r = reader.join();
    for h in handlers {
        let _ = h.join();
    }
    match r {
        Ok(r) => r,
        Err(_) => anyhow::bail!("the live view's reader panicked"),
    }
}

/// The bus side: the recorder's reader, each message encoded once and offered to every client.
fn read(
    pipeline: &str,
    host: Option<&str>,
    frames: bool,
    clock: SessionClock,
    clients: &Clients,
    quit: &AtomicBool,
) -> Result<()> {
    let progress = Arc::new(Progress::default());
    let mut reading = Reading::open(pipeline, host, None, frames, progress.clone())?;
    let (tx, rx) = crossbeam_channel::unbounded::<Item>();
    let (done_tx, _done) = crossbeam_channel::bounded(1);
    let ids: HashMap<Topic, u32> = channels(frames)
        .into_iter()
        .map(|(id, t)| (t, id))
        .collect();
    std::thread::scope(|s| {
        s.spawn(|| {
            let mut buf = Vec::new();
            for item in rx.iter() {
                let (topic, log_ns, _) = encode_item(&clock, &mut buf, item, &progress);
                let Some(&channel) = ids.get(&topic) else {
                    continue;
                };
                let out = Out {
                    channel,
                    t_ns: clock.wall_of(log_ns),
                    data: Arc::new(std::mem::take(&mut buf)),
                };
                // A full client loses this message (it fell behind); a gone one is forgotten.
                clients
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .retain(|c| match c.try_send(out.clone()) {
                        Err(TrySendError::Disconnected(_)) => false,
                        Err(TrySendError::Full(_)) => {
                            tracing::debug!(
                                "a foxglove client fell behind: message dropped for it"
                            );
                            true
                        }
                        Ok(()) => true,
                    });
            }
        });
        // Until the server quits (the reader looks at the flag on each of its wake-ups).
        reading.run(&tx, quit, &done_tx);
        drop(tx);
    });
    Ok(())
}

/// One client: the handshake (the subprotocol is required), `serverInfo`, `advertise`, then
/// its subscriptions' messages; every op that would write is refused.
fn client(stream: TcpStream, rx: &Receiver<Out>, frames: bool, quit: &AtomicBool) -> Result<()> {
    stream.set_nonblocking(false)?;
    let check = |req: &Request, mut resp: Response| -> Result<Response, ErrorResponse> {
        let asked = req
            .headers()
            .get_all("Sec-WebSocket-Protocol")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .any(|p| p.trim() == SUBPROTOCOL);
        if !asked {
            let mut e = ErrorResponse::new(Some(format!("subprotocol {SUBPROTOCOL} required")));
            *e.status_mut() = tungstenite::http::StatusCode::BAD_REQUEST;
            return Err(e);
        }
        resp.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            tungstenite::http::HeaderValue::from_static(SUBPROTOCOL),
        );
        Ok(resp)
    };
    let mut ws = tungstenite::accept_hdr(stream, check).context("websocket handshake")?;
    ws.get_ref()
        .set_read_timeout(Some(Duration::from_millis(20)))?;
    let info = json!({
        "op": "serverInfo",
        "name": "x2c",
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {"read_only": "true"},
        "sessionId": format!("{}", std::process::id()),
    });
    ws.send(Message::text(info.to_string()))?;
    ws.send(Message::text(advertise(frames)))?;
    // Channel id -> the client's subscription ids.
    let mut subs: HashMap<u32, Vec<u32>> = HashMap::new();
    let known: Vec<u32> = channels(frames).into_iter().map(|c| c.0).collect();
    while !quit.load(Ordering::Relaxed) {
        match ws.read() {
            Ok(Message::Text(t)) => {
                if let Some(reply) = op(&t, &mut subs, &known) {
                    ws.send(Message::text(reply))?;
                }
            }
            Ok(Message::Binary(_)) => {
                ws.send(Message::text(refusal(
                    "client messages (client publishing)",
                )))?;
            }
            Ok(Message::Close(_)) => return Ok(()),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e.into()),
        }
        for out in rx.try_iter() {
            let Some(ids) = subs.get(&out.channel) else {
                continue;
            };
            for &sub in ids {
                let mut frame = Vec::with_capacity(13 + out.data.len());
                frame.push(1u8);
                frame.extend_from_slice(&sub.to_le_bytes());
                frame.extend_from_slice(&out.t_ns.to_le_bytes());
                frame.write_all(&out.data)?;
                ws.write(Message::binary(frame))?;
            }
        }
        ws.flush()?;
    }
    let _ = ws.close(None);
    Ok(())
}

fn refusal(what: &str) -> String {
    json!({
        "op": "status",
        "level": 2,
        "message": format!("x2c's live view is read-only: {what} refused"),
        "id": "read-only",
    })
    .to_string()
}

/// A client's JSON op: subscriptions are kept; anything that would write is refused.
fn op(text: &str, subs: &mut HashMap<u32, Vec<u32>>, known: &[u32]) -> Option<String> {
    let v: Value = serde_json::from_str(text).ok()?;
    match v.get("op").and_then(Value::as_str)? {
        "subscribe" => {
            for s in v
                .get("subscriptions")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
            {
                let (Some(id), Some(ch)) = (
                    s.get("id").and_then(Value::as_u64),
                    s.get("channelId").and_then(Value::as_u64),
                ) else {
                    continue;
                };
                if known.contains(&(ch as u32)) {
                    subs.entry(ch as u32).or_default().push(id as u32);
                }
            }
            None
        }
        "unsubscribe" => {
            for id in v
                .get("subscriptionIds")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
            {
                let id = id.as_u64().unwrap_or(u64::MAX) as u32;
                for list in subs.values_mut() {
                    list.retain(|&s| s != id);
                }
            }
            None
        }
        "advertise" => Some(refusal("client publishing (advertise)")),
        "unadvertise" => Some(refusal("client publishing (unadvertise)")),
        "getParameters"
        | "setParameters"
        | "subscribeParameterUpdates"
        | "unsubscribeParameterUpdates" => Some(refusal("parameters")),
        "callService" => Some(refusal("services")),
        other => Some(refusal(&format!("op {other:?}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_only_on_loopback_and_remote_only_when_asked() {
        let o = |a: &str, remote, frames| LiveOptions {
            addr: a.parse().expect("addr"),
            allow_remote: remote,
            frames,
        };
        assert!(o("127.0.0.1:0", false, true).check().is_ok());
        assert!(matches!(
            o("0.0.0.0:8765", false, false).check(),
            Err(LiveError::NotLoopback(_))
        ));
        assert!(o("0.0.0.0:8765", true, false).check().is_ok());
        assert!(matches!(
            o("0.0.0.0:8765", true, true).check(),
            Err(LiveError::FramesOffLoopback(_))
        ));
        // Images are advertised only with frames.
        assert!(!advertise(false).contains("/capture/image"));
        assert!(advertise(true).contains("/capture/image"));
    }

    #[test]
    fn writes_are_refused_and_subscriptions_kept() {
        let mut subs = HashMap::new();
        let r = op(
            r#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":3},{"id":8,"channelId":99}]}"#,
            &mut subs,
            &[1, 2, 3],
        );
        assert!(r.is_none());
        assert_eq!(subs.get(&3), Some(&vec![7]));
        assert!(!subs.contains_key(&99));
        for w in [
            r#"{"op":"advertise","channels":[]}"#,
            r#"{"op":"setParameters","parameters":[]}"#,
            r#"{"op":"callService"}"#,
        ] {
            let r = op(w, &mut subs, &[1]).expect("refused");
            assert!(r.contains("\"level\":2") && r.contains("read-only"), "{r}");
        }
    }
}
