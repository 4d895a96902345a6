//! Sessions as MCAP files: `x2c record --mcap` (and `x2c demo --mcap`) writes one, `x2c session
//! info` reads one. The file format, its channels and schemas live in the `x2c-session` crate;
//! this module is the recorder's side on the bus and the command.
//!
//! What the recorder reads, and why it can never slow the robot down (as for the video):
//! * `frames/rec`, `warped/rec`: the stages' recording side channels (safe overflow);
//! * `controls/rec`: regress's recording copy of each control vector (`bus::MessageTap`,
//!   advisory) - not the lossless `controls` service, whose extra consumer could hold regress up;
//! * the tick stream, the ground truth (advisory), every stage's telemetry, the actuator's
//!   telemetry and the event log (latest-only services).
//!
//! A reader thread (its own bus, nice 10) drains them as they fill and stamps each message's
//! `log_time`; frames are copied out of shared memory once there (the one copy the recorder
//! makes, so the sample goes back at once). A writer thread at `SCHED_IDLE` (it runs only on a
//! core no stage wants) encodes (JSON, base64 pixels) and compresses (zstd, one thread). The
//! queue between them is bounded in bytes ([`QUEUE_BYTES`]): a writer that cannot keep up loses
//! frames there, counted; what the side channels overwrote before the reader got to them is
//! counted from the gaps in the ids.
//! Both counts and the channels it never saw go into the file's `x2c.recording` metadata.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;
use serde::Serialize;

/// The most bytes of frames waiting for the writer (about 160 frames of 512x512).
pub const QUEUE_BYTES: usize = 128 << 20;

/// What a session recording did (`x2c record --json`'s `session`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct SessionReport {
    pub path: PathBuf,
    pub bytes: u64,
    /// Messages written, per topic.
    pub messages: BTreeMap<String, u64>,
    /// Frames the writer could not keep up with (the queue was full), per topic.
    pub dropped: BTreeMap<String, u64>,
    /// Messages the side channels overwrote before the reader took them (gaps in the ids), per
    /// topic; ticks by tick number.
    pub lost: BTreeMap<String, u64>,
    /// Topics of which no message came (on a multi-host set: what does not cross to this host).
    pub not_seen: Vec<String>,
}

/// Whether `e` is a session error that no retry can mend (a file that is not MCAP): exit 78.
pub fn is_permanent(e: &(dyn std::error::Error + 'static)) -> bool {
    #[cfg(feature = "session")]
    {
        e.downcast_ref::<x2c_session::SessionError>()
            .is_some_and(x2c_session::SessionError::is_permanent)
            || e.is::<live::LiveError>()
    }
    #[cfg(not(feature = "session"))]
    {
        let _ = e;
        false
    }
}

/// Why this `x2c` cannot read or write sessions.
#[derive(Debug, thiserror::Error)]
#[error("this x2c was built without sessions (MCAP): build it with `cargo build --release --features session` (`make build` does)")]
pub struct NoSessions;

/// `x2c session`'s subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum SessionCmd {
    /// Channels, message counts, times and gaps of a session file (like `mcap info`); a file cut
    /// short (the recorder killed) is read up to its cut.
    Info(InfoArgs),
}

/// `x2c session info`'s flags.
#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// The session file (`x2c record --mcap`).
    pub file: PathBuf,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// `x2c session ...`.
pub fn cli(cmd: SessionCmd) -> Result<()> {
    match cmd {
        SessionCmd::Info(a) => info(&a.file, a.json),
    }
}

#[cfg(not(feature = "session"))]
fn info(_file: &Path, _json: bool) -> Result<()> {
    Err(NoSessions.into())
}

#[cfg(feature = "session")]
fn info(file: &Path, json: bool) -> Result<()> {
    let f = x2c_session::SessionFile::open(file)?;
    let info = Info(x2c_session::SessionInfo::of(&f)?);
    if info.0.cut.is_some() {
        tracing::warn!(file = %file.display(), cut = info.0.cut.as_deref().unwrap_or(""),
            "the file has no summary (the recorder did not finish it): read up to where it is cut");
    }
    crate::report::print(&info, crate::report::Json::instead(json))
}

#[cfg(feature = "session")]
struct Info(x2c_session::SessionInfo);

#[cfg(feature = "session")]
impl Serialize for Info {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        self.0.serialize(s)
    }
}

#[cfg(feature = "session")]
impl crate::report::Report for Info {
    fn human(&self, out: &mut dyn std::io::Write) -> std::io::Result<()> {
        let i = &self.0;
        let state = match &i.cut {
            None if i.summary => "finished (summary and indexes)".to_string(),
            None => "no summary".to_string(),
            Some(why) => format!(
                "NO SUMMARY: cut short (the recorder was killed?); read up to the cut: {why}"
            ),
        };
        writeln!(out, "{}: {} bytes, {state}", i.path.display(), i.bytes)?;
        writeln!(
            out,
            "messages: {}  duration: {:.3} s",
            i.messages, i.duration_s
        )?;
        if let Some(s) = i.session() {
            let kv: Vec<String> = s.iter().map(|(k, v)| format!("{k}={v}")).collect();
            writeln!(out, "session: {}", kv.join(" "))?;
        }
        writeln!(out, "channels:")?;
        for c in &i.channels {
            let span_s = c.last_ns.saturating_sub(c.first_ns) as f64 / 1e9;
            let hz = if span_s > 0.0 {
                (c.messages.saturating_sub(1)) as f64 / span_s
            } else {
                0.0
            };
            writeln!(
                out,
                "  {:<22} {:<22} {:>7} msgs {:>7.2} Hz  longest gap {:>8.1} ms  {} ids missing",
                c.topic, c.schema, c.messages, hz, c.longest_gap_ms, c.missing_ids
            )?;
        }
        match i.recording() {
            Some(r) => {
                let kv: Vec<String> = r.iter().map(|(k, v)| format!("{k}={v}")).collect();
                writeln!(out, "recording: {}", kv.join(" "))
            }
            None => writeln!(
                out,
                "recording: no end record (the recorder did not finish the file)"
            ),
        }
    }
}

#[cfg(feature = "session")]
pub use imp::SessionRecorder;

/// Without the `session` feature: a recorder that refuses to start.
#[cfg(not(feature = "session"))]
pub struct SessionRecorder;

#[cfg(not(feature = "session"))]
impl SessionRecorder {
    /// Refuses: this build has no MCAP writer.
    pub fn start(_o: &crate::record::RecordOptions, _path: &Path) -> Result<SessionRecorder> {
        Err(NoSessions.into())
    }
    /// Never reached (no recorder starts).
    pub fn done(&self, _wait: std::time::Duration) -> bool {
        true
    }
    /// Never reached (no recorder starts).
    pub fn ticks_seen(&self) -> u64 {
        0
    }
    /// Never reached (no recorder starts).
    pub fn finish(self) -> Result<SessionReport> {
        Err(NoSessions.into())
    }
}

#[cfg(feature = "session")]
mod imp;
#[cfg(feature = "session")]
pub mod live;

/// `x2c monitor --foxglove`'s flags.
#[derive(Debug, Clone, clap::Args)]
pub struct FoxgloveArgs {
    /// Serve the pipeline live over the Foxglove WebSocket protocol on this address (Foxglove,
    /// Lichtblick): the channels and schemas of a session file, read-only. Port 0: any free
    /// port (printed).
    #[arg(long, value_name = "ADDR:PORT")]
    pub foxglove: Option<std::net::SocketAddr>,
    /// With --foxglove: serve on an address that is not loopback.
    #[arg(long, requires = "foxglove")]
    pub allow_remote: bool,
    /// With --foxglove: also serve the captured and warped frames (loopback only: they show a
    /// person's face).
    #[arg(long, requires = "foxglove")]
    pub frames: bool,
}

/// `x2c monitor --foxglove ADDR`: serves until Ctrl-C; prints `{"event":"serving","address":..}`
/// once it listens.
#[cfg(feature = "session")]
pub fn serve_live(
    t: &crate::status::Target,
    a: &FoxgloveArgs,
    addr: std::net::SocketAddr,
) -> Result<()> {
    let o = live::LiveOptions {
        addr,
        allow_remote: a.allow_remote,
        frames: a.frames,
    };
    crate::supervisor::install_signal_handlers();
    live::serve(
        &t.pipeline,
        t.host.as_deref(),
        &o,
        crate::supervisor::signalled,
        |bound| {
            crate::report::line(
                serde_json::json!({"event": "serving", "address": bound.to_string(), "protocol": live::SUBPROTOCOL}),
            )
        },
    )
}

/// Without the `session` feature: no live view.
#[cfg(not(feature = "session"))]
pub fn serve_live(
    _t: &crate::status::Target,
    _a: &FoxgloveArgs,
    _addr: std::net::SocketAddr,
) -> Result<()> {
    Err(NoSessions.into())
}
