//! `x2c record`: a side-by-side video of a running set - captured frame | warped frame | the
//! robot's twin (the virtual face rendered from the command the actuator sent) - with a
//! caption (frame id, capture -> actuate latency, stale / e-stop).
//!
//! What it reads, and why it can never slow the robot down:
//! * `frames/rec` and `warped/rec`: the stages' recording side channels (`bus::RecordingTap`),
//!   safe overflow whatever the delivery mode; a copy is made only while this recorder is
//!   subscribed. A recorder that falls behind loses the oldest frames there, never upstream.
//! * `ticks`: the actuator's per-tick command stream (`msg::TickMsg`), safe overflow too.
//!
//! One video frame per control vector the actuator commanded (the first tick that followed
//! it), so the twin shows exactly what the link got for that frame. While no new vector comes
//! (the input stalls, goes stale, the e-stop holds) the recorder keeps the video's clock going
//! with "hold" frames from the ticks, at the video's frame rate: the twin shows the robot
//! easing to neutral or frozen, the camera panels their last frame. A vector whose frames the
//! recorder no longer holds (it fell behind) is left out and counted.
//!
//! Beside the video, `<out>.frames.jsonl` says for each video frame which tick and which
//! frame id it shows, so a tool (or a test) can check the twin against the link's output.
//!
//! The recorder lowers its own priority (nice 10; its ffmpeg inherits it) and reports the CPU
//! time it and ffmpeg used.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use x2c_shared::bus::{Bus, FrameReceiver};
use x2c_shared::config::DeliveryMode;
use x2c_shared::frame_id::{FrameId, Recent};
use x2c_shared::msg::{PixelFormat, TickMsg};
use x2c_video::{Canvas, Encoder, Twin};

/// Size of each panel (the camera panels are box-filtered down to it).
pub const PANEL_PX: u32 = 256;
/// Height of the caption strip under the panels.
pub const CAPTION_PX: u32 = 24;
/// Camera frames kept per panel while their control vector is on its way.
/// (The reader keeps them while the renderer catches up: at most 2 x 128 x 192 KiB.)
const KEEP_FRAMES: usize = 128;

#[derive(Debug, Clone)]
pub struct RecordOptions {
    pub pipeline: String,
    /// This machine's host on a multi-host set: the recorder reads that host's shared memory
    /// (its own stages' side channels and ticks, none of another host's).
    pub host: Option<String>,
    /// The side-by-side video (`--out`), if asked for.
    pub out: Option<PathBuf>,
    /// The session file (`--mcap`, `crate::session`), if asked for.
    pub mcap: Option<PathBuf>,
    /// Stop after this long; `None`: at SIGINT/SIGTERM (or `until_stale_ms`).
    pub seconds: Option<f64>,
    /// The video's frame rate (also the rate of hold frames while no new vector comes).
    pub fps: f64,
    /// Stop once the input has been stale this long after at least one frame (a finished
    /// source: the clip ends with the robot easing to neutral).
    pub until_stale_ms: Option<u64>,
    /// Give up if no tick arrives within this long (the set is not up).
    pub connect_timeout: Duration,
}

impl RecordOptions {
    pub fn new(pipeline: &str) -> RecordOptions {
        RecordOptions {
            pipeline: pipeline.to_string(),
            host: None,
            out: None,
            mcap: None,
            seconds: None,
            fps: 30.0,
            until_stale_ms: None,
            connect_timeout: Duration::from_secs(60),
        }
    }
}

/// What a recording did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RecordReport {
    /// The video and its sidecar (`--out`); the counts below are the video's.
    pub out: Option<PathBuf>,
    pub sidecar: Option<PathBuf>,
    pub width: u32,
    pub height: u32,
    /// Video frames written: `vector_frames + hold_frames`.
    pub frames: u64,
    /// One per control vector the actuator commanded.
    pub vector_frames: u64,
    /// Frames from the ticks while no new vector came (stale, stalled, e-stop).
    pub hold_frames: u64,
    /// Vectors the recorder could not show: their camera frames were no longer held, or their
    /// ticks never reached it (it fell behind).
    pub left_out: u64,
    /// Vectors the actuator took but no tick followed (a newer one came within the same tick,
    /// or its gate refused it): the robot never showed them, so no frame can. Counted from
    /// ticks that reached the recorder back to back; in a run of lost ticks they are
    /// `left_out`.
    pub not_followed: u64,
    /// Ticks that never reached the recorder (the tick stream overflowed).
    pub ticks_missed: u64,
    pub ticks_seen: u64,
    pub wall_s: f64,
    /// CPU time of the recorder and its ffmpeg, and that as a share of one core.
    pub cpu_s: f64,
    pub cpu_percent_of_core: f64,
    /// The session file (`--mcap`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub session: Option<crate::session::SessionReport>,
}

/// One sidecar line: what a video frame shows.
#[derive(Debug, Serialize)]
struct FrameLine {
    frame: u64,
    tick: u64,
    stream_id: u64,
    seq: Option<u64>,
    hold: bool,
    stale: bool,
    estop: bool,
    latency_ms: Option<f64>,
}

/// The panels of recent frames (the last [`KEEP_FRAMES`]), by frame.
struct Panels(Recent<Vec<u8>>);

impl Default for Panels {
    fn default() -> Panels {
        Panels(Recent::new(KEEP_FRAMES))
    }
}

impl Panels {
    /// Takes every frame waiting on `rx`, box-filtered down to a panel.
    fn drain(&mut self, rx: &FrameReceiver) {
        while let Ok(Some(sample)) = rx.try_recv() {
            let h = *sample.user_header();
            if PixelFormat::from_u32(h.pixel_format) != Some(PixelFormat::Rgb8) {
                continue;
            }
            // The one copy the recorder itself makes: down to panel size, out of shared
            // memory, so the sample goes back at once.
            let mut c = Canvas::new(PANEL_PX, PANEL_PX);
            c.draw_rows(
                sample.payload(),
                h.width,
                h.height,
                h.stride as usize,
                0,
                0,
                PANEL_PX,
                PANEL_PX,
            );
            self.0.insert(h.id(), c.rgb);
        }
    }

    fn get(&self, id: FrameId) -> Option<&Vec<u8>> {
        self.0.get(id)
    }
}

/// The caption of one video frame: the frame id, the tick, capture -> actuate latency (for a
/// hold frame: how old the last input is), stale / e-stop.
pub fn caption(t: &TickMsg, seq: Option<u64>, hold: bool) -> String {
    let mut s = match seq {
        Some(q) => format!("FRAME {q}"),
        None => "NO INPUT".to_string(),
    };
    s.push_str(&format!("  TICK {}", t.tick));
    if t.source().is_some() && t.capture_ns > 0 {
        let ms = t.t_ns.saturating_sub(t.capture_ns) as f64 / 1e6;
        let what = if hold { "AGE" } else { "LAT" };
        s.push_str(&format!("  {what} {ms:.1} MS"));
    }
    if t.stale() {
        s.push_str("  STALE");
    }
    if t.estop() {
        s.push_str("  E-STOP");
    }
    s
}

fn cpu_seconds() -> f64 {
    let mut total = 0.0;
    for who in [libc::RUSAGE_SELF, libc::RUSAGE_CHILDREN] {
        // SAFETY: getrusage writes one rusage struct, which we own.
        let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: see above; `who` is a valid selector.
        if unsafe { libc::getrusage(who, &mut ru) } == 0 {
            let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
            total += tv(ru.ru_utime) + tv(ru.ru_stime);
        }
    }
    total
}

/// Tests: the recorder's reader sleeps this many milliseconds after the first tick that follows
/// a vector, as a recorder starved or stopped at start would; meanwhile the tick stream
/// overflows (`limits::TICK_BUFFER`), so the accounting of unseen vectors is exercised.
pub const STALL_ENV: &str = "X2C_TEST_RECORD_STALL_MS";

fn stall_hook() -> Option<u64> {
    std::env::var(STALL_ENV).ok().and_then(|v| v.parse().ok())
}

/// Exactly which control vectors no frame of the video shows: each tick carries its
/// actuator's running count of vectors taken (`TickMsg::vectors`), so those in ticks lost to an
/// overflow (the recorder fell behind, at start-up its first write waits on ffmpeg) are
/// accounted for, and so are those the actuator took but never followed (a newer one came in
/// the same tick, or the gate refused it: on a loaded machine regress can deliver two within
/// one 20 ms tick). Before, a vector commanded in a lost tick, and one superseded within a
/// tick, were neither in the video nor counted `left_out`.
#[derive(Debug, Default)]
struct Accounting {
    /// The newest count seen, per actuator process (a restarted one counts from 0).
    seen: HashMap<u32, u64>,
}

impl Accounting {
    /// How many vectors this actuator commanded that the recorder saw no tick of, given that
    /// `t` starts a new vector (`new_vector`) or not.
    fn unseen(&mut self, t: &TickMsg, new_vector: bool, subscribed_ns: u64) -> u64 {
        let this = u64::from(new_vector);
        match self.seen.insert(t.pid, t.vectors) {
            Some(before) => t.vectors.saturating_sub(before).saturating_sub(this),
            // It started after the recorder subscribed: all its vectors are the recording's.
            None if t.started_ns >= subscribed_ns => t.vectors.saturating_sub(this),
            // Attached to a running actuator: what it commanded before is not the recording's.
            None => 0,
        }
    }
}

/// The recorder's reading side, on its own thread: subscribes to the tick stream and the two
/// recording channels, and drains them as they fill - ticks into a channel for the renderer,
/// frames down to panels (the last [`KEEP_FRAMES`]) - so that rendering and encoding, which
/// run at nice 10 and wait on ffmpeg, never make the channels overflow. Before, one thread did
/// both: on a loaded machine its first write waited on ffmpeg's start and the 64-tick buffer
/// overflowed. The reader stays at the recorder's own priority; its work per frame is the box
/// filter down to a panel.
struct Reader {
    ticks: crossbeam_channel::Receiver<TickMsg>,
    /// (camera, warped) panels; the reader adds a frame's panels before the ticks that follow
    /// it, so a tick's vector has its panels by the time the renderer sees the tick.
    shared: std::sync::Arc<std::sync::Mutex<(Panels, Panels)>>,
    /// When the reader subscribed (CLOCK_MONOTONIC ns).
    subscribed_ns: u64,
    failed: std::sync::Arc<std::sync::Mutex<Option<String>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// The longest `Reader::start` waits for the reader to subscribe.
const READER_START_LIMIT: Duration = Duration::from_secs(30);

impl Reader {
    fn start(pipeline: &str, host: Option<&str>) -> Result<Reader> {
        use std::sync::{atomic::AtomicBool, Arc, Mutex};
        let (tx, ticks) = crossbeam_channel::unbounded();
        let (ready_tx, ready) = crossbeam_channel::bounded::<Result<u64>>(1);
        let shared = Arc::new(Mutex::new((Panels::default(), Panels::default())));
        let failed = Arc::new(Mutex::new(None));
        let stop = Arc::new(AtomicBool::new(false));
        let (pipeline, host, panels, err, halt) = (
            pipeline.to_string(),
            host.map(str::to_string),
            shared.clone(),
            failed.clone(),
            stop.clone(),
        );
        let thread = std::thread::Builder::new()
            .name("record-reader".into())
            .spawn(move || {
                if let Err(e) = read(&pipeline, host.as_deref(), &tx, &panels, &ready_tx, &halt) {
                    *err.lock().unwrap_or_else(|e| e.into_inner()) = Some(format!("{e:#}"));
                    let _ = ready_tx.try_send(Err(e));
                }
            })
            .context("starting the recorder's reader")?;
        let subscribed_ns = match ready.recv_timeout(READER_START_LIMIT) {
            Ok(Ok(ns)) => ns,
            Ok(Err(e)) => return Err(e.context("the recorder's reader")),
            Err(_) => {
                bail!("the recorder's reader did not subscribe within {READER_START_LIMIT:?}")
            }
        };
        Ok(Reader {
            ticks,
            shared,
            subscribed_ns,
            failed,
            stop,
            thread: Some(thread),
        })
    }

    /// Copies of the panels of frame `id` (camera, warped): the lock is held for the copy only.
    fn panels(&self, id: FrameId) -> (Option<Vec<u8>>, Option<Vec<u8>>) {
        let p = self.shared.lock().unwrap_or_else(|e| e.into_inner());
        (p.0.get(id).cloned(), p.1.get(id).cloned())
    }

    fn error(&self) -> String {
        self.failed
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .unwrap_or_else(|| "no error recorded".into())
    }
}

impl Drop for Reader {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The reader thread's loop (its own bus: iceoryx2 ports stay on the thread that made them).
fn read(
    pipeline: &str,
    host: Option<&str>,
    tx: &crossbeam_channel::Sender<TickMsg>,
    panels: &std::sync::Mutex<(Panels, Panels)>,
    ready: &crossbeam_channel::Sender<Result<u64>>,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<()> {
    let bus = Bus::open_on(
        pipeline,
        host,
        &format!("x2c-record-{}", std::process::id()),
        DeliveryMode::Realtime,
        Duration::from_millis(10),
    )?;
    let names = bus.names().clone();
    let subscribed_ns = x2c_shared::time::monotonic_ns();
    let ticks = bus.tick_receiver()?;
    let rx_camera = bus.recording_receiver(&names.frames())?;
    let rx_warped = bus.recording_receiver(&names.warped())?;
    let _ = ready.send(Ok(subscribed_ns));
    let mut stall = stall_hook();
    let mut batch = Vec::new();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        ticks.wait(Duration::from_millis(20));
        batch.clear();
        while let Ok(Some(t)) = ticks.try_recv() {
            batch.push(t);
        }
        // After the ticks: every frame published before them is in by now.
        {
            let mut p = panels.lock().unwrap_or_else(|e| e.into_inner());
            p.0.drain(&rx_camera);
            p.1.drain(&rx_warped);
        }
        let followed_a_vector = batch.iter().any(|t| t.source().is_some());
        for t in batch.drain(..) {
            if tx.send(t).is_err() {
                return Ok(()); // the renderer is done
            }
        }
        if followed_a_vector {
            if let Some(ms) = stall.take() {
                // Test hook: the whole recorder held up (starved, stopped) at start.
                std::thread::sleep(Duration::from_millis(ms));
            }
        }
    }
    Ok(())
}

/// The sidecar path of a video: `<out>.frames.jsonl`.
pub fn sidecar_of(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".frames.jsonl");
    PathBuf::from(s)
}

struct Writer {
    enc: Encoder,
    canvas: Canvas,
    twin: Twin,
    sidecar: std::io::BufWriter<std::fs::File>,
    report: RecordReport,
}

impl Writer {
    fn frame(
        &mut self,
        t: &TickMsg,
        seq: Option<u64>,
        camera: Option<&Vec<u8>>,
        warped: Option<&Vec<u8>>,
        hold: bool,
    ) -> Result<()> {
        let c = &mut self.canvas;
        c.fill([0, 0, 0]);
        if let Some(p) = camera {
            c.draw_scaled(p, PANEL_PX, PANEL_PX, 0, 0, PANEL_PX, PANEL_PX);
        }
        if let Some(p) = warped {
            c.draw_scaled(p, PANEL_PX, PANEL_PX, PANEL_PX, 0, PANEL_PX, PANEL_PX);
        }
        let twin = self.twin.render(&t.command);
        c.draw_scaled(
            twin,
            PANEL_PX,
            PANEL_PX,
            2 * PANEL_PX,
            0,
            PANEL_PX,
            PANEL_PX,
        );
        c.fill_rect(0, PANEL_PX, c.width, CAPTION_PX, [16, 16, 16]);
        let color = if t.estop() {
            [255, 80, 80]
        } else if t.stale() {
            [255, 200, 80]
        } else {
            [230, 230, 230]
        };
        c.text(6, PANEL_PX + 5, &caption(t, seq, hold), 2, color);
        self.enc.write(&c.rgb)?;
        let line = FrameLine {
            frame: self.report.frames,
            tick: t.tick,
            stream_id: t.stream_id,
            seq,
            hold,
            stale: t.stale(),
            estop: t.estop(),
            latency_ms: (t.source().is_some() && t.capture_ns > 0)
                .then(|| t.t_ns.saturating_sub(t.capture_ns) as f64 / 1e6),
        };
        serde_json::to_writer(&mut self.sidecar, &line)?;
        self.sidecar.write_all(b"\n")?;
        self.report.frames += 1;
        if hold {
            self.report.hold_frames += 1;
        } else {
            self.report.vector_frames += 1;
        }
        Ok(())
    }
}

/// `x2c record`'s flags.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// The running pipeline (on a multi-host set: this host's part of it).
    #[command(flatten)]
    pub target: crate::status::TargetArgs,
    /// The MP4 to write (H.264, yuv420p); `<FILE>.frames.jsonl` says what each frame shows.
    #[arg(long, value_name = "FILE.mp4", required_unless_present = "mcap")]
    pub out: Option<PathBuf>,
    /// The session file to write (MCAP: every frame, vector, tick, telemetry and event; opens
    /// in Foxglove); with or without `--out`.
    #[arg(long, value_name = "FILE.mcap")]
    pub mcap: Option<PathBuf>,
    /// Stop after this many seconds (default: at Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Frame rate of the video (and of hold frames while no new input comes).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Stop once the input has been stale this long (after at least one frame).
    #[arg(long, value_name = "MS")]
    pub until_stale_ms: Option<u64>,
    /// Print JSON lines: one when recording starts, the report at the end.
    #[arg(long)]
    pub json: bool,
}

/// `x2c record`: records until Ctrl-C, `--seconds` or `--until-stale-ms`, then prints the
/// report.
pub fn cli(a: RecordArgs) -> Result<()> {
    let t = a.target.resolve()?;
    crate::supervisor::install_signal_handlers();
    let mut o = RecordOptions::new(&t.pipeline);
    o.out = a.out.clone();
    o.mcap = a.mcap.clone();
    o.host = t.host.clone();
    o.seconds = a.seconds;
    o.fps = a.fps;
    o.until_stale_ms = a.until_stale_ms;
    let mut started = Ok(());
    let r = run(&o, crate::supervisor::signalled, || {
        tracing::info!(pipeline = %t.domain(), out = ?a.out, mcap = ?a.mcap, "recording");
        if a.json {
            started = crate::report::line(
                serde_json::json!({"event": "recording", "out": a.out, "mcap": a.mcap}),
            );
        }
    })?;
    started?;
    crate::report::print(&r, crate::report::Json::also(a.json))
}

impl crate::report::Report for RecordReport {
    fn human(&self, out: &mut dyn Write) -> std::io::Result<()> {
        let r = self;
        if let Some(s) = &r.session {
            let total: u64 = s.messages.values().sum();
            let per: Vec<String> = s.messages.iter().map(|(t, n)| format!("{t} {n}")).collect();
            writeln!(
                out,
                "{}: {total} messages ({}), {} frames dropped, {} lost on the side channels, not seen: {}",
                s.path.display(),
                per.join(", "),
                s.dropped.values().sum::<u64>(),
                s.lost.values().sum::<u64>(),
                if s.not_seen.is_empty() { "none".to_string() } else { s.not_seen.join(" ") },
            )?;
        }
        let Some(video) = &r.out else {
            return Ok(());
        };
        writeln!(
            out,
            "{}: {} frames ({} from control vectors, {} held), {} left out, {} never followed by the actuator, {} ticks missed; CPU {:.1} s ({:.0} % of a core)",
            video.display(),
            r.frames,
            r.vector_frames,
            r.hold_frames,
            r.left_out,
            r.not_followed,
            r.ticks_missed,
            r.cpu_s,
            r.cpu_percent_of_core
        )
    }
}

/// Records until `o.seconds`, `o.until_stale_ms` or `stop()` says so. `subscribed` is called
/// once the recorder reads every channel (frames published from then on can be recorded).
pub fn run(
    o: &RecordOptions,
    stop: impl Fn() -> bool,
    subscribed: impl FnOnce(),
) -> Result<RecordReport> {
    if !(o.fps.is_finite() && o.fps > 0.0 && o.fps <= 120.0) {
        bail!("--fps {} is outside (0, 120]", o.fps);
    }
    // The session reader first: it subscribes before the video's, so neither misses the start.
    let session = match &o.mcap {
        Some(p) => Some(crate::session::SessionRecorder::start(o, p)?),
        None => None,
    };
    let mut report = match (&o.out, &session) {
        (Some(out), _) => record_video(o, out, &stop, subscribed)?,
        (None, Some(s)) => {
            subscribed();
            wait_session(o, s, &stop)?
        }
        (None, None) => bail!("nothing to record: give --out FILE.mp4, --mcap FILE.mcap or both"),
    };
    if let Some(s) = session {
        report.session = Some(s.finish()?);
    }
    Ok(report)
}

/// A session recording without a video: until `stop`, `o.seconds` or the input stale for
/// `o.until_stale_ms` (the session's reader judges that from the ticks).
fn wait_session(
    o: &RecordOptions,
    s: &crate::session::SessionRecorder,
    stop: &impl Fn() -> bool,
) -> Result<RecordReport> {
    let (start, cpu0) = (Instant::now(), cpu_seconds());
    loop {
        if stop()
            || o.seconds
                .is_some_and(|x| start.elapsed().as_secs_f64() >= x)
        {
            break;
        }
        if s.done(Duration::from_millis(100)) {
            break;
        }
        if s.ticks_seen() == 0 && start.elapsed() > o.connect_timeout {
            bail!(
                "no tick from pipeline `{}` within {:?} (is it up?)",
                o.pipeline,
                o.connect_timeout
            );
        }
    }
    let wall_s = start.elapsed().as_secs_f64();
    let cpu_s = cpu_seconds() - cpu0;
    Ok(RecordReport {
        wall_s,
        cpu_s,
        cpu_percent_of_core: 100.0 * cpu_s / wall_s.max(1e-9),
        ..Default::default()
    })
}

/// The side-by-side video (`--out`).
fn record_video(
    o: &RecordOptions,
    out: &Path,
    stop: &impl Fn() -> bool,
    subscribed: impl FnOnce(),
) -> Result<RecordReport> {
    // The reader first, at the priority the recorder was started with; then this thread (the
    // renderer) and the ffmpeg it starts go to nice 10 (Linux: setpriority(PRIO_PROCESS, 0)
    // applies to the calling thread only).
    let reader = Reader::start(&o.pipeline, o.host.as_deref())?;
    // SAFETY: setpriority on our own thread; a failure only leaves the priority as it was.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 10) } != 0 {
        tracing::debug!("could not lower the recorder's priority");
    }
    let mut w = Writer::open(o, out)?;
    subscribed();
    let mut follow = Follow::new(reader.subscribed_ns, o.fps);
    let (start, cpu0) = (Instant::now(), cpu_seconds());
    let mut batch: Vec<TickMsg> = Vec::new();
    let mut done = false;
    while !done {
        if stop()
            || o.seconds
                .is_some_and(|s| start.elapsed().as_secs_f64() >= s)
        {
            break;
        }
        if follow.last_tick.is_none() && start.elapsed() > o.connect_timeout {
            bail!(
                "no tick from pipeline `{}` within {:?} (is it up?)",
                o.pipeline,
                o.connect_timeout
            );
        }
        // The actuator notifies every tick: this is the recorder's clock. The reader has put
        // every frame published before these ticks into the panels already.
        batch.clear();
        match reader.ticks.recv_timeout(Duration::from_millis(100)) {
            Ok(t) => batch.push(t),
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                bail!("the recorder's reader stopped: {}", reader.error())
            }
        }
        batch.extend(reader.ticks.try_iter());
        for t in &batch {
            if follow.tick(t, &reader, &mut w, o.until_stale_ms)? {
                done = true;
                break;
            }
        }
    }
    w.sidecar.flush()?;
    let Writer {
        enc, mut report, ..
    } = w;
    enc.finish()?;
    report.wall_s = start.elapsed().as_secs_f64();
    report.cpu_s = cpu_seconds() - cpu0;
    report.cpu_percent_of_core = 100.0 * report.cpu_s / report.wall_s.max(1e-9);
    Ok(report)
}

impl Writer {
    /// The encoder, the canvas, the twin and the sidecar of `out` (its folder made).
    fn open(o: &RecordOptions, out: &Path) -> Result<Writer> {
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let canvas = Canvas::new(3 * PANEL_PX, PANEL_PX + CAPTION_PX);
        let enc = Encoder::create(out, canvas.width, canvas.height, o.fps)?;
        let sidecar_path = sidecar_of(out);
        let sidecar = std::fs::File::create(&sidecar_path)
            .with_context(|| format!("creating {}", sidecar_path.display()))?;
        Ok(Writer {
            report: RecordReport {
                out: Some(out.to_path_buf()),
                sidecar: Some(sidecar_path),
                width: canvas.width,
                height: canvas.height,
                ..Default::default()
            },
            enc,
            canvas,
            twin: Twin::new(PANEL_PX)?,
            sidecar: std::io::BufWriter::new(sidecar),
        })
    }
}

/// Where the recording stands in the tick stream: the last tick and vector seen, the panels
/// shown last (hold frames show them again), and since when the input has been stale.
struct Follow {
    accounting: Accounting,
    subscribed_ns: u64,
    frame_ns: u64,
    last_tick: Option<u64>,
    last_source: Option<FrameId>,
    shown: Option<FrameId>,
    last_frame_ns: Option<u64>,
    stale_since_ns: Option<u64>,
}

impl Follow {
    fn new(subscribed_ns: u64, fps: f64) -> Follow {
        Follow {
            accounting: Accounting::default(),
            subscribed_ns,
            frame_ns: (1e9 / fps) as u64,
            last_tick: None,
            last_source: None,
            shown: None,
            last_frame_ns: None,
            stale_since_ns: None,
        }
    }

    /// One tick: counts what the recorder missed, writes a frame for a new vector (or a hold
    /// frame once a frame period passed without one). True once the input has been stale for
    /// `until_stale_ms` after at least one frame: the recording is done.
    fn tick(
        &mut self,
        t: &TickMsg,
        reader: &Reader,
        w: &mut Writer,
        until_stale_ms: Option<u64>,
    ) -> Result<bool> {
        // (A new actuator - a swap, a restart - counts from 0 again: no gap then.)
        if let Some(prev) = self.last_tick.filter(|&p| t.tick > p + 1) {
            w.report.ticks_missed += t.tick - prev - 1;
        }
        let back_to_back = self.last_tick.is_some_and(|p| t.tick == p + 1);
        self.last_tick = Some(t.tick);
        w.report.ticks_seen += 1;
        let source = t.source();
        let new_vector = source.is_some() && source != self.last_source;
        // Vectors no tick the recorder saw follows: in the ticks just before this one if
        // it lost them (left out), else taken by this tick and never followed.
        let unseen = self.accounting.unseen(t, new_vector, self.subscribed_ns);
        if back_to_back {
            w.report.not_followed += unseen;
        } else {
            w.report.left_out += unseen;
        }
        if let Some(id) = source.filter(|_| new_vector) {
            self.last_source = source;
            match reader.panels(id) {
                (Some(cam), war) => {
                    w.frame(t, Some(id.seq), Some(&cam), war.as_ref(), false)?;
                    self.shown = Some(id);
                    self.last_frame_ns = Some(t.t_ns);
                }
                (None, _) => w.report.left_out += 1,
            }
        } else if self
            .last_frame_ns
            .is_some_and(|f| t.t_ns >= f + self.frame_ns)
        {
            // No new vector for a frame period: keep the clock going with the command.
            let (cam, war) = self.shown.map(|id| reader.panels(id)).unwrap_or_default();
            w.frame(
                t,
                self.shown.map(|s| s.seq),
                cam.as_ref(),
                war.as_ref(),
                true,
            )?;
            self.last_frame_ns = Some(t.t_ns);
        }
        if !t.stale() {
            self.stale_since_ns = None;
            return Ok(false);
        }
        let since = *self.stale_since_ns.get_or_insert(t.t_ns);
        Ok(
            until_stale_ms
                .is_some_and(|ms| w.report.frames > 0 && t.t_ns >= since + ms * 1_000_000),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick(pid: u32, vectors: u64, started_ns: u64) -> TickMsg {
        TickMsg {
            tick: 0,
            t_ns: 0,
            stream_id: 1,
            last_seq: vectors,
            capture_ns: 0,
            vectors,
            started_ns,
            pid,
            flags: 0,
            command: [0.0; x2c_shared::NUM_CONTROLS],
        }
    }

    #[test]
    fn every_vector_in_a_lost_tick_is_counted_once() {
        let mut a = Accounting::default();
        // An actuator that started after the recorder subscribed (at 100): its first tick the
        // recorder reads already follows vector 3, so 1 and 2 were in lost ticks.
        assert_eq!(a.unseen(&tick(7, 3, 200), true, 100), 2);
        assert_eq!(a.unseen(&tick(7, 3, 200), false, 100), 0);
        assert_eq!(a.unseen(&tick(7, 4, 200), true, 100), 0);
        // Ticks lost: the next one read follows vector 9 (5..8 unseen).
        assert_eq!(a.unseen(&tick(7, 9, 200), true, 100), 4);
        // No tick lost, but the tick took two vectors and follows the newer: the older one
        // was superseded, and no frame shows it.
        assert_eq!(a.unseen(&tick(7, 11, 200), true, 100), 1);
        // A tick that took one vector the gate refused (the command follows the older one).
        assert_eq!(a.unseen(&tick(7, 12, 200), false, 100), 1);
        // A restarted actuator counts from 0 again.
        assert_eq!(a.unseen(&tick(8, 1, 300), true, 100), 0);
        // One that was running before the recorder: its earlier vectors are not the recording's.
        let mut late = Accounting::default();
        assert_eq!(late.unseen(&tick(9, 50, 10), true, 100), 0);
        assert_eq!(late.unseen(&tick(9, 52, 10), true, 100), 1);
    }
}
