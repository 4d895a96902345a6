//! `x2c monitor`: a terminal UI over a running pipeline, and `--json` for scripts.
//!
//! The monitor reads telemetry only (stage telemetry, the actuator's command telemetry and the
//! supervisor's events), all on history-1 / safe-overflow services that no pipeline stage ever
//! waits on, so attaching, pausing or detaching cannot slow or drop anything in the pipeline.
//! Its keys send requests on the stages' control channels (calibrate, e-stop, reset) and to the
//! supervisor (swap). The image view shows the regress stage's input as a 64 x 64 thumbnail the
//! stage publishes five times a second on its own safe-overflow service (`msg::PreviewMsg`):
//! the monitor never subscribes to a frame service. Beside it the monitor draws the robot's
//! twin (the virtual face rendered from the newest command on the actuator's per-tick stream,
//! `msg::TickMsg`) and, with a synthetic performer, the ground truth rendered the same way.

use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Result;
use ratatui::layout::{Constraint, Direction, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Sparkline, Table};
use ratatui::Frame;
use serde::Serialize;
use x2c_shared::bus::{Bus, Receiver};
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{
    read_fixed_str, ActuatorTelemetry, ControlKind, ControlRequest, EventMsg, GroundTruthMsg,
    PreviewMsg, Stage, SwapKind, Telemetry, TickMsg, ACT_ESTOP, ACT_LINK_UP, ACT_STALE,
};
use x2c_shared::schema::{controls, NUM_CONTROLS};
use x2c_shared::time::monotonic_ns;

use crate::status::StageStatus;

/// Everything the monitor shows, refreshed from telemetry.
#[derive(Debug, Clone, Default)]
pub struct MonitorState {
    pub pipeline: String,
    /// This machine's host on a multi-host set ("" otherwise).
    pub host: String,
    /// Each host's bridge (multi-host sets).
    pub bridges: BTreeMap<String, x2c_shared::msg::BridgeTelemetry>,
    pub stages: BTreeMap<Stage, Telemetry>,
    pub actuator: Option<ActuatorTelemetry>,
    pub events: VecDeque<String>,
    pub paused: bool,
    pub view: View,
    /// Text typed after `s` (the swap prompt), if the prompt is open.
    pub prompt: Option<String>,
    /// The newest thumbnail of the regress stage's input.
    pub preview: Option<Box<PreviewMsg>>,
    /// The newest tick of the actuator (what the robot got).
    pub tick: Option<TickMsg>,
    /// The twin of that tick's command, and the ground truth (synthetic performer), rendered.
    pub twin: Option<Image>,
    pub truth: Option<Image>,
    /// The newest ground truth of a synthetic performer (rendered as `truth`).
    pub truth_msg: Option<GroundTruthMsg>,
    /// One sample per second of the last minute, oldest first (the overview's sparklines).
    pub history: VecDeque<HistorySample>,
}

/// A small RGB8 image (packed).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    /// What it shows (the tick, the frame id).
    pub label: String,
}

impl Image {
    fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let (x, y) = (x.min(self.width - 1), y.min(self.height - 1));
        let i = 3 * (y * self.width + x);
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
}

/// The actuator's view of the last second: capture -> actuate latency and frame rate.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HistorySample {
    pub t_ns: u64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    pub fps: f64,
}

/// Samples kept for the sparklines (one per second).
pub const HISTORY_LEN: usize = 60;

impl MonitorState {
    /// Adds a sample of the actuator's telemetry, at most one per second.
    pub fn sample_history(&mut self, now_ns: u64) {
        let Some(t) = self.stages.get(&Stage::Actuate) else {
            return;
        };
        if self
            .history
            .back()
            .is_some_and(|h| now_ns < h.t_ns + 1_000_000_000)
        {
            return;
        }
        self.history.push_back(HistorySample {
            t_ns: now_ns,
            latency_p50_ms: t.since_capture.p50 as f64 / 1000.0,
            latency_p99_ms: t.since_capture.p99 as f64 / 1000.0,
            fps: t.rate_in_hz as f64,
        });
        while self.history.len() > HISTORY_LEN {
            self.history.pop_front();
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum View {
    #[default]
    Overview,
    Events,
    /// The regress stage's input (the warped robot face) as a thumbnail.
    Image,
}

impl View {
    /// The next view (Tab).
    pub fn next(self) -> View {
        match self {
            View::Overview => View::Events,
            View::Events => View::Image,
            View::Image => View::Overview,
        }
    }
}

const MAX_EVENTS: usize = 200;

/// The monitor's subscriptions.
pub struct Feeds {
    bus: Bus,
    bridges: Vec<(String, Receiver<x2c_shared::msg::BridgeTelemetry>)>,
    stages: Vec<(Stage, Receiver<Telemetry>)>,
    actuator: Receiver<ActuatorTelemetry>,
    /// This host's supervisor's events and, on a multi-host set, each other host's as its
    /// bridge delivers them (stamps in this host's clock), with the host they come from.
    events: Vec<(Option<String>, Receiver<EventMsg>)>,
    /// Each event once: a restarted bridge replays its peer's recent events.
    seen_events: std::cell::RefCell<x2c_shared::msg::EventDedup>,
    preview: Receiver<PreviewMsg>,
    ticks: Receiver<TickMsg>,
    truth: Receiver<GroundTruthMsg>,
    /// Renders the twin and the ground truth (the monitor renders; it reads no frames).
    renderer: std::cell::RefCell<Option<x2c_video::Twin>>,
}

/// Side of the twin and ground-truth images (the preview's size).
const TWIN_PX: u32 = 64;

impl Feeds {
    pub fn open(target: &crate::status::Target) -> Result<Feeds> {
        let bus = Bus::open_on(
            &target.pipeline,
            target.host.as_deref(),
            "x2c-monitor",
            DeliveryMode::Lossless,
            Duration::from_secs(1),
        )?;
        let stages = Stage::ALL
            .iter()
            .map(|&s| bus.telemetry_receiver(s).map(|r| (s, r)))
            .collect::<Result<_, _>>()?;
        let actuator = bus.actuator_telemetry_receiver()?;
        let mut events = vec![(target.host.clone(), bus.event_receiver()?)];
        for h in target
            .hosts
            .iter()
            .filter(|h| Some(*h) != target.host.as_ref())
        {
            events.push((Some(h.clone()), bus.host_event_receiver(h)?));
        }
        let preview = bus.preview_receiver()?;
        let ticks = bus.tick_receiver()?;
        let truth = bus.advisory_receiver::<GroundTruthMsg>(&bus.names().truth())?;
        let bridges = target
            .hosts
            .iter()
            .map(|h| bus.bridge_telemetry_receiver(h).map(|r| (h.clone(), r)))
            .collect::<Result<_, _>>()?;
        Ok(Feeds {
            bus,
            bridges,
            stages,
            actuator,
            events,
            seen_events: Default::default(),
            preview,
            ticks,
            truth,
            renderer: std::cell::RefCell::new(x2c_video::Twin::new(TWIN_PX).ok()),
        })
    }

    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// Renders the twin (the newest tick's command) and the ground truth into `st`: only for
    /// the image view, which alone shows them (not on every update, nor for `--json`).
    pub fn render_images(&self, st: &mut MonitorState) {
        let mut renderer = self.renderer.borrow_mut();
        let Some(r) = renderer.as_mut() else { return };
        st.twin = st.tick.map(|t| render(r, &t.command, &twin_label(&t)));
        st.truth = st
            .truth_msg
            .map(|g| render(r, &g.values, &format!("frame {}", g.seq)));
    }

    /// Takes whatever arrived since the last call.
    pub fn update(&self, st: &mut MonitorState) {
        for (s, rx) in &self.stages {
            // Two processes of a stage publish during a swap: show the newest generation.
            while let Ok(Some(t)) = rx.try_recv() {
                let keep = st.stages.get(s).is_none_or(|old| {
                    t.generation >= old.generation || !crate::supervisor::process_alive(old.pid)
                });
                if keep {
                    st.stages.insert(*s, t);
                }
            }
        }
        if let Ok(Some(a)) = self.actuator.latest() {
            st.actuator = Some(a);
        }
        for (h, rx) in &self.bridges {
            if let Ok(Some(b)) = rx.latest() {
                st.bridges.insert(h.clone(), b);
            }
        }
        if let Ok(Some(p)) = self.preview.latest() {
            st.preview = Some(Box::new(p));
        }
        if let Ok(Some(t)) = self.ticks.latest() {
            st.tick = Some(t);
        }
        if let Ok(Some(g)) = self.truth.latest() {
            st.truth_msg = Some(g);
        }
        st.sample_history(monotonic_ns());
        // Every host's new events, merged in time order (each host's are in order already).
        let mut new = Vec::new();
        for (host, rx) in &self.events {
            while let Ok(Some(e)) = rx.try_recv() {
                if !self.seen_events.borrow_mut().fresh(&e) {
                    continue;
                }
                let text = read_fixed_str(&e.text);
                new.push(match host {
                    Some(h) => (e.t_ns, format!("[{h}] {text}")),
                    None => (e.t_ns, text),
                });
            }
        }
        new.sort_by_key(|(t_ns, _)| *t_ns);
        for (_, text) in new {
            st.events.push_back(text);
            if st.events.len() > MAX_EVENTS {
                st.events.pop_front();
            }
        }
    }
}

fn render(r: &mut x2c_video::Twin, command: &[f32; NUM_CONTROLS], label: &str) -> Image {
    let rgb = r.render(command).to_vec();
    Image {
        width: r.size_px() as usize,
        height: r.size_px() as usize,
        rgb,
        label: label.to_string(),
    }
}

fn twin_label(t: &TickMsg) -> String {
    let mut s = format!("tick {}", t.tick);
    if t.estop() {
        s.push_str(", E-STOP");
    } else if t.stale() {
        s.push_str(", stale");
    }
    s
}

/// One `--json` line.
#[derive(Debug, Serialize)]
pub struct Snapshot {
    pub pipeline: String,
    pub t_ns: u64,
    pub stages: BTreeMap<String, StageStatus>,
    /// Capture -> actuator receipt, from the actuator's telemetry.
    pub latency_us: Option<x2c_shared::msg::LatencyUs>,
    pub actuator: Option<ActuatorSnapshot>,
    pub events: Vec<String>,
    /// The newest preview thumbnail's frame id and size (the pixels are the TUI's).
    pub preview: Option<PreviewSnapshot>,
    /// Each host's bridge (multi-host sets; empty otherwise).
    pub bridges: BTreeMap<String, crate::status::BridgeStatus>,
    /// The actuator's newest tick (what the twin shows), from whichever host it runs on.
    pub tick: Option<TickSnapshot>,
}

#[derive(Debug, Serialize)]
pub struct TickSnapshot {
    pub tick: u64,
    pub pid: u32,
    /// The control vector the command follows (`None`: none yet).
    pub last_seq: Option<u64>,
    pub stale: bool,
    pub estop: bool,
}

#[derive(Debug, Serialize)]
pub struct PreviewSnapshot {
    pub stream_id: u64,
    pub seq: u64,
    pub width: u32,
    pub height: u32,
}

#[derive(Debug, Serialize)]
pub struct ActuatorSnapshot {
    pub estop: bool,
    pub stale: bool,
    pub link_up: bool,
    /// What the robot gets: `up`, `stalled` (the device opens, writes fail) or `down`.
    pub link_state: &'static str,
    /// Frames actually written to the link per second.
    pub link_frames_hz: f32,
    pub link_sent: u64,
    pub link: String,
    pub ticks: u64,
    pub link_errors: u64,
    /// The JSONL log of received vectors: `ok` or `failed` (the robot is driven either way).
    pub log: &'static str,
    pub log_errors: u64,
    pub command: BTreeMap<String, f32>,
}

pub fn snapshot(st: &MonitorState) -> Snapshot {
    let stages = st
        .stages
        .iter()
        .map(|(s, t)| {
            (
                s.as_str().to_string(),
                StageStatus::from_telemetry(t, &st.host),
            )
        })
        .collect();
    let actuator = st.actuator.map(|a| ActuatorSnapshot {
        estop: a.flags & ACT_ESTOP != 0,
        stale: a.flags & ACT_STALE != 0,
        link_up: a.flags & ACT_LINK_UP != 0,
        link_state: x2c_shared::msg::link_state_name(a.link_state),
        link_frames_hz: a.link_frames_hz,
        link_sent: a.link_sent,
        link: read_fixed_str(&a.link),
        ticks: a.ticks,
        link_errors: a.link_errors,
        log: if a.flags & x2c_shared::msg::ACT_LOG_FAILED != 0 {
            "failed"
        } else {
            "ok"
        },
        log_errors: a.log_errors,
        command: controls()
            .iter()
            .map(|c| (c.name.to_string(), a.command[c.index]))
            .collect(),
    });
    Snapshot {
        pipeline: st.pipeline.clone(),
        t_ns: monotonic_ns(),
        stages,
        latency_us: st.stages.get(&Stage::Actuate).map(|t| t.since_capture),
        actuator,
        events: st.events.iter().cloned().collect(),
        preview: st.preview.as_ref().map(|p| PreviewSnapshot {
            stream_id: p.stream_id,
            seq: p.seq,
            width: p.width,
            height: p.height,
        }),
        bridges: st
            .bridges
            .iter()
            .map(|(h, b)| (h.clone(), crate::status::BridgeStatus::from_telemetry(b)))
            .collect(),
        tick: st.tick.map(|t| TickSnapshot {
            tick: t.tick,
            pid: t.pid,
            last_seq: t.source().map(|id| id.seq),
            stale: t.stale(),
            estop: t.estop(),
        }),
    }
}

/// `x2c monitor`'s flags.
#[derive(Debug, clap::Args)]
pub struct MonitorArgs {
    /// The pipeline to watch (on a multi-host set all stages and bridges are shown).
    #[command(flatten)]
    pub target: crate::status::TargetArgs,
    /// Print one JSON object per second instead of the UI.
    #[arg(long)]
    pub json: bool,
    /// With --json: print one object, then exit.
    #[arg(long, requires = "json")]
    pub once: bool,
    #[command(flatten)]
    pub live: crate::session::FoxgloveArgs,
}

/// `x2c monitor`: the terminal UI, or JSON lines for scripts.
pub fn cli(a: MonitorArgs) -> Result<()> {
    let t = a.target.resolve()?;
    if let Some(addr) = a.live.foxglove {
        return crate::session::serve_live(&t, &a.live, addr);
    }
    if a.json {
        run_json(&t, a.once)
    } else {
        run_tui(&t)
    }
}

/// `x2c monitor --json [--once]`: one JSON object per second (or one, then exit).
pub fn run_json(target: &crate::status::Target, once: bool) -> Result<()> {
    let feeds = Feeds::open(target)?;
    let mut st = MonitorState {
        pipeline: target.pipeline.clone(),
        host: target.local_host().to_string(),
        ..Default::default()
    };
    loop {
        let until = Instant::now() + Duration::from_secs(1);
        while Instant::now() < until {
            feeds.update(&mut st);
            if once && st.complete(target.hosts.len()) {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let mut out = std::io::stdout().lock();
        writeln!(out, "{}", serde_json::to_string(&snapshot(&st))?)?;
        out.flush()?;
        if once || crate::supervisor::signalled() {
            return Ok(());
        }
    }
}

impl MonitorState {
    /// Whether a one-shot snapshot (`--once`) has everything it can show yet: every stage,
    /// every host's bridge, and the regress input's thumbnail while regress works on frames.
    /// Why the thumbnail: regress sends one every few frames and a late reader gets it only
    /// with the next, so a snapshot taken the moment the stages are in showed one about half
    /// the time (the rest of the one-second bound waits for it, not a fixed sleep).
    pub fn complete(&self, hosts: usize) -> bool {
        let regress_working = self
            .stages
            .get(&Stage::Regress)
            .is_some_and(|t| t.state() == x2c_shared::msg::StageState::Running);
        self.stages.len() == Stage::ALL.len()
            && self.bridges.len() == hosts
            && (self.preview.is_some() || !regress_working)
    }
}

/// A control bar: the legal range as the bar, `[` `]` at the safety limits, `|` at neutral,
/// `#` at the current value. Pure text, so it renders anywhere (and tests can read it).
pub fn bar(
    value: f32,
    min: f32,
    max: f32,
    neutral: f32,
    safe_min: f32,
    safe_max: f32,
    width: usize,
) -> String {
    let width = width.max(8);
    let pos = |v: f32| -> usize {
        if max <= min || !max.is_finite() || !min.is_finite() || !v.is_finite() {
            return 0;
        }
        (((v - min) / (max - min)).clamp(0.0, 1.0) * (width - 1) as f32).round() as usize
    };
    let mut cells = vec!['-'; width];
    let (a, b) = (pos(safe_min), pos(safe_max));
    cells[a] = '[';
    cells[b] = ']';
    cells[pos(neutral)] = '|';
    cells[pos(value)] = '#';
    cells.into_iter().collect()
}

fn stage_rows(st: &MonitorState) -> Vec<Row<'static>> {
    Stage::ALL
        .iter()
        .map(|s| match st.stages.get(s) {
            Some(t) => {
                let host = read_fixed_str(&t.host);
                // A stage of another host: its pid is that machine's; its telemetry says it lives.
                let alive = if host == st.host {
                    crate::supervisor::process_alive(t.pid)
                } else {
                    monotonic_ns().saturating_sub(t.published_ns) < 2_000_000_000
                };
                let state = if alive { t.state().as_str() } else { "dead" };
                let style = if !alive {
                    Style::default().fg(Color::Red)
                } else {
                    Style::default()
                };
                Row::new(vec![
                    Cell::from(s.as_str()),
                    Cell::from(if host.is_empty() {
                        "-".to_string()
                    } else {
                        host
                    }),
                    Cell::from(t.pid.to_string()),
                    Cell::from(state),
                    Cell::from(format!("{:.1}", t.rate_out_hz)),
                    Cell::from(format!("{:.2}", t.compute.p50 as f64 / 1000.0)),
                    Cell::from(format!("{:.2}", t.compute.p99 as f64 / 1000.0)),
                    Cell::from(t.frames_out.to_string()),
                    Cell::from(t.dropped.to_string()),
                    Cell::from(t.generation.to_string()),
                    Cell::from(read_fixed_str(&t.model_id)),
                ])
                .style(style)
            }
            None => Row::new(vec![
                Cell::from(s.as_str()),
                Cell::from("-"),
                Cell::from("-"),
                Cell::from("no telemetry"),
            ]),
        })
        .collect()
}

/// Each bridge in a few words (multi-host sets): peers, round trip, clock offset, lost.
fn bridges_line(st: &MonitorState) -> String {
    st.bridges
        .iter()
        .map(|(h, b)| {
            format!(
                " | bridge {h}: {} peer(s), rtt {} us, clock {:+.3} ms, lost {}",
                b.peers,
                b.rtt_us,
                b.clock_offset_ns as f64 / 1e6,
                b.lost
            )
        })
        .collect()
}

/// Draws the whole screen.
pub fn draw(f: &mut Frame, st: &MonitorState) {
    let area = f.area();
    let rows = Layout::default()
        .direction(Direction::Vertical)
        .constraints([
            Constraint::Length(7),
            Constraint::Length(3),
            Constraint::Min(8),
            Constraint::Length(1),
        ])
        .split(area);
    let header = [
        "stage", "host", "pid", "state", "fps", "p50 ms", "p99 ms", "out", "drops", "restarts",
        "model",
    ];
    let widths = [
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(6),
        Constraint::Length(7),
        Constraint::Length(7),
        Constraint::Length(8),
        Constraint::Length(6),
        Constraint::Length(8),
        Constraint::Min(10),
    ];
    let table = Table::new(stage_rows(st), widths)
        .header(Row::new(header.to_vec()).style(Style::default().add_modifier(Modifier::BOLD)))
        .block(Block::default().borders(Borders::ALL).title(format!(
            " x2c monitor - pipeline {}{} ",
            st.pipeline,
            bridges_line(st)
        )));
    f.render_widget(table, rows[0]);
    f.render_widget(
        Paragraph::new(status_line(st))
            .block(Block::default().borders(Borders::ALL).title(" actuator ")),
        rows[1],
    );
    match st.view {
        View::Overview => draw_overview(f, st, rows[2]),
        View::Events => draw_events(f, st, rows[2]),
        View::Image => draw_image(f, st, rows[2]),
    }
    let help = match &st.prompt {
        Some(p) => format!("swap regress to model: {p}_   (Enter: swap, Esc: cancel)"),
        None => format!(
            "q quit  p {}  Tab view  c calibrate  e e-stop  r reset  s swap model{}",
            if st.paused { "resume" } else { "pause" },
            if st.paused { "   [PAUSED]" } else { "" }
        ),
    };
    f.render_widget(Paragraph::new(help), rows[3]);
}

fn status_line(st: &MonitorState) -> Line<'static> {
    let lat = st
        .stages
        .get(&Stage::Actuate)
        .map(|t| {
            format!(
                "capture->actuate p50 {:.2} ms p99 {:.2} ms",
                t.since_capture.p50 as f64 / 1000.0,
                t.since_capture.p99 as f64 / 1000.0
            )
        })
        .unwrap_or_else(|| "no actuator telemetry".into());
    let mut spans = vec![Span::raw(lat)];
    if let Some(a) = st.actuator {
        let flag = |on: bool, text: &'static str, color: Color| {
            if on {
                Span::styled(
                    format!("  {text}"),
                    Style::default().fg(color).add_modifier(Modifier::BOLD),
                )
            } else {
                Span::raw("")
            }
        };
        spans.push(flag(a.flags & ACT_ESTOP != 0, "E-STOP", Color::Red));
        spans.push(flag(
            a.flags & ACT_STALE != 0,
            "STALE -> neutral",
            Color::Yellow,
        ));
        spans.push(Span::raw(format!(
            "  link {} ({}, {:.0} frames/s)  ticks {}  link errors {}",
            read_fixed_str(&a.link),
            x2c_shared::msg::link_state_name(a.link_state),
            a.link_frames_hz,
            a.ticks,
            a.link_errors
        )));
        spans.push(flag(
            a.flags & x2c_shared::msg::ACT_LOG_FAILED != 0,
            "  LOG FAILED",
            Color::Yellow,
        ));
    }
    Line::from(spans)
}

/// Columns of control bars for a screen `width` wide: two up to 179 columns, three from 180.
pub fn bar_columns(width: u16) -> usize {
    if width >= 180 {
        3
    } else {
        2
    }
}

/// One control's line, exactly `width` characters: name (cut to fit), bar, value, and a
/// two-space gap on the right so neighbouring columns never run into each other.
pub fn control_line(
    c: &x2c_shared::schema::ControlSpec,
    v: f32,
    smin: f32,
    smax: f32,
    width: usize,
) -> String {
    const VALUE: usize = 7;
    const GAP: usize = 2;
    let name_w = 25.min(width.saturating_sub(VALUE + GAP + 2 + 8));
    let bar_w = width.saturating_sub(name_w + VALUE + GAP + 2).max(8);
    let name: String = c.name.chars().take(name_w).collect();
    let value = if v.is_finite() {
        format!("{v:>7.3}")
    } else {
        "      -".into()
    };
    format!(
        "{name:<name_w$} {} {value}{:GAP$}",
        bar(v, c.min, c.max, c.neutral, smin, smax, bar_w),
        ""
    )
}

/// The overview: the control bars, then the last minute (latency and fps sparklines, the
/// link and the envelope's state) in the room that is left.
fn draw_overview(f: &mut Frame, st: &MonitorState, area: Rect) {
    let ncols = bar_columns(area.width);
    let bar_rows = NUM_CONTROLS.div_ceil(ncols) as u16 + 2;
    let parts = Layout::default()
        .direction(Direction::Vertical)
        .constraints([Constraint::Length(bar_rows), Constraint::Min(0)])
        .split(area);
    draw_bars(f, st, parts[0], ncols);
    if parts[1].height >= 4 {
        draw_history(f, st, parts[1]);
    }
}

fn draw_bars(f: &mut Frame, st: &MonitorState, area: Rect, ncols: usize) {
    let block = Block::default()
        .borders(Borders::ALL)
        .title(" controls: [ ] safety range, | neutral, # command ");
    let inner = block.inner(area);
    f.render_widget(block, area);
    let cols = Layout::default()
        .direction(Direction::Horizontal)
        .constraints(vec![Constraint::Ratio(1, ncols as u32); ncols])
        .split(inner);
    let per_col = NUM_CONTROLS.div_ceil(ncols);
    for (col, chunk) in controls().chunks(per_col).enumerate() {
        let width = cols[col].width as usize;
        let lines: Vec<Line> = chunk
            .iter()
            .map(|c| {
                let (v, smin, smax) = match st.actuator {
                    Some(a) => (
                        a.command[c.index],
                        a.safety_min[c.index],
                        a.safety_max[c.index],
                    ),
                    None => (f32::NAN, c.min, c.max),
                };
                Line::from(control_line(c, v, smin, smax, width))
            })
            .collect();
        f.render_widget(Paragraph::new(lines), cols[col]);
    }
}

/// What an operator watches over the last minute.
fn draw_history(f: &mut Frame, st: &MonitorState, area: Rect) {
    let block = Block::default()
        .borders(Borders::ALL)
        .title(" last minute ");
    let inner = block.inner(area);
    f.render_widget(block, area);
    let rows = Layout::default()
        .direction(Direction::Vertical)
        .constraints([
            Constraint::Length(1),
            Constraint::Ratio(1, 2),
            Constraint::Ratio(1, 2),
        ])
        .split(inner);
    let mut state = vec![Span::raw(match st.actuator {
        Some(a) => format!(
            "link {}: {}  ",
            read_fixed_str(&a.link),
            x2c_shared::msg::link_state_name(a.link_state)
        ),
        None => "no actuator telemetry  ".into(),
    })];
    if let Some(a) = st.actuator {
        let on = |bit: u32| a.flags & bit != 0;
        state.push(if on(ACT_ESTOP) {
            Span::styled(
                "E-STOP  ",
                Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
            )
        } else {
            Span::raw("e-stop off  ")
        });
        state.push(if on(ACT_STALE) {
            Span::styled(
                "STALE  ",
                Style::default()
                    .fg(Color::Yellow)
                    .add_modifier(Modifier::BOLD),
            )
        } else {
            Span::raw("input fresh  ")
        });
    }
    f.render_widget(Paragraph::new(Line::from(state)), rows[0]);
    let series = |k: fn(&HistorySample) -> f64, scale: f64| -> Vec<u64> {
        st.history
            .iter()
            .map(|h| (k(h) * scale).round().max(0.0) as u64)
            .collect()
    };
    let range = |k: fn(&HistorySample) -> f64| -> (f64, f64, f64) {
        let v: Vec<f64> = st.history.iter().map(k).collect();
        let last = v.last().copied().unwrap_or(f64::NAN);
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (last, lo, hi)
    };
    let (l, lo, hi) = range(|h| h.latency_p99_ms);
    let lat = Sparkline::default()
        .block(Block::default().title(format!(
            "capture->actuate p99 ms: now {l:.1}, min {lo:.1}, max {hi:.1}"
        )))
        .data(series(|h| h.latency_p99_ms, 10.0))
        .style(Style::default().fg(Color::Cyan));
    f.render_widget(lat, rows[1]);
    let (l, lo, hi) = range(|h| h.fps);
    let fps = Sparkline::default()
        .block(Block::default().title(format!(
            "frames/s at the actuator: now {l:.1}, min {lo:.1}, max {hi:.1}"
        )))
        .data(series(|h| h.fps, 10.0))
        .style(Style::default().fg(Color::Green));
    f.render_widget(fps, rows[2]);
}

/// Draws `px` (an image of `pw` x `ph`) in half blocks into `area`: each cell shows two
/// pixels (upper = foreground of `▀`, lower = background), scaled (nearest) to fit.
fn draw_pixels(
    f: &mut Frame,
    area: Rect,
    pw: usize,
    ph: usize,
    px: impl Fn(usize, usize) -> [u8; 3],
) {
    let (cols, rows) = (area.width as usize, area.height as usize);
    if cols == 0 || rows == 0 || pw == 0 || ph == 0 {
        return;
    }
    // Pixels per cell column / per half-row, the same both ways so the face keeps its shape.
    let step = (pw as f64 / cols as f64)
        .max(ph as f64 / (2 * rows) as f64)
        .max(1.0);
    let (w, h) = (
        ((pw as f64 / step) as usize).min(cols),
        ((ph as f64 / step / 2.0 - 1e-9).ceil() as usize).min(rows),
    );
    let color = |x: usize, y: usize| {
        let (x, y) = ((x as f64 * step) as usize, (y as f64 * step) as usize);
        let [r, g, b] = px(x.min(pw - 1), y.min(ph - 1));
        Color::Rgb(r, g, b)
    };
    let buf = f.buffer_mut();
    for cy in 0..h {
        for cx in 0..w {
            let cell = &mut buf[(area.x + cx as u16, area.y + cy as u16)];
            cell.set_symbol("▀");
            cell.set_fg(color(cx, 2 * cy));
            cell.set_bg(color(cx, 2 * cy + 1));
        }
    }
}

/// The image view, side by side: the regress stage's input (its preview thumbnail), the twin
/// (what the robot got at the newest tick) and, with a synthetic performer, the ground truth.
fn draw_image(f: &mut Frame, st: &MonitorState, area: Rect) {
    let panes = Layout::default()
        .direction(Direction::Horizontal)
        .constraints([
            Constraint::Ratio(1, 3),
            Constraint::Ratio(1, 3),
            Constraint::Ratio(1, 3),
        ])
        .split(area);
    let title = match &st.preview {
        Some(p) => format!(
            " regress input, frame {} ({}x{} preview) ",
            p.seq, p.width, p.height
        ),
        None => " regress input: no preview yet ".to_string(),
    };
    let block = Block::default().borders(Borders::ALL).title(title);
    let inner = block.inner(panes[0]);
    f.render_widget(block, panes[0]);
    if let Some(p) = st.preview.as_ref().filter(|p| p.width > 0 && p.height > 0) {
        draw_pixels(f, inner, p.width as usize, p.height as usize, |x, y| {
            p.pixel(x, y)
        });
    }
    for (pane, img, what) in [
        (panes[1], &st.twin, "twin"),
        (panes[2], &st.truth, "ground truth"),
    ] {
        let title = match img {
            Some(i) => format!(" {what}, {} ", i.label),
            None if what == "twin" => " twin: no ticks yet ".to_string(),
            None => " ground truth: none (not a synthetic performer) ".to_string(),
        };
        let block = Block::default().borders(Borders::ALL).title(title);
        let inner = block.inner(pane);
        f.render_widget(block, pane);
        if let Some(i) = img.as_ref().filter(|i| i.width > 0 && i.height > 0) {
            draw_pixels(f, inner, i.width, i.height, |x, y| i.pixel(x, y));
        }
    }
}

fn draw_events(f: &mut Frame, st: &MonitorState, area: Rect) {
    let n = area.height.saturating_sub(2) as usize;
    let lines: Vec<Line> = st
        .events
        .iter()
        .rev()
        .take(n)
        .rev()
        .map(|e| Line::from(e.clone()))
        .collect();
    f.render_widget(
        Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(" events ")),
        area,
    );
}

fn send(
    target: &crate::status::Target,
    feeds: &Feeds,
    st: &mut MonitorState,
    stage: Stage,
    kind: ControlKind,
    what: &str,
) {
    let pid = st.stages.get(&stage).map(|t| t.pid).unwrap_or(0);
    let there = target.config.as_ref().and_then(|c| c.host_of(stage));
    let req = ControlRequest::new(kind, pid, 0).on_host(target.host.as_deref());
    let r = match (&target.config, there) {
        // A stage on another host: its control channel is that host's; its bridge relays
        // (and addresses the request to that host).
        (Some(cfg), Some(h)) if Some(h) != target.host.as_deref() => {
            crate::relay::control(cfg, target.local_host(), stage, req)
                .map(Some)
                .map_err(|e| format!("{e:#}"))
        }
        _ => feeds
            .bus()
            .control_request(stage, req, Duration::from_millis(500))
            .map_err(|e| e.to_string()),
    };
    let msg = match r {
        Ok(Some(r)) if r.ok == 1 => {
            format!("{what}: accepted by {} (pid {})", stage.as_str(), r.pid)
        }
        Ok(Some(_)) => format!("{what}: refused by {}", stage.as_str()),
        Ok(None) => format!("{what}: no answer from {}", stage.as_str()),
        Err(e) => format!("{what} NOT delivered: {e}"),
    };
    st.events.push_back(msg);
}

/// The interactive TUI.
pub fn run_tui(target: &crate::status::Target) -> Result<()> {
    use crossterm::event::{self, Event, KeyCode, KeyEventKind};
    let feeds = Feeds::open(target)?;
    let mut st = MonitorState {
        pipeline: target.pipeline.clone(),
        host: target.local_host().to_string(),
        ..Default::default()
    };
    let mut terminal = ratatui::init();
    let (swap_tx, swap_rx) = std::sync::mpsc::channel::<String>();
    let result = (|| -> Result<()> {
        loop {
            if !st.paused {
                feeds.update(&mut st);
            }
            while let Ok(m) = swap_rx.try_recv() {
                st.events.push_back(m);
            }
            if st.view == View::Image {
                feeds.render_images(&mut st);
            }
            terminal.draw(|f| draw(f, &st))?;
            if !event::poll(Duration::from_millis(200))? {
                continue;
            }
            let Event::Key(k) = event::read()? else {
                continue;
            };
            if k.kind != KeyEventKind::Press {
                continue;
            }
            if let Some(p) = st.prompt.as_mut() {
                match k.code {
                    KeyCode::Esc => st.prompt = None,
                    KeyCode::Backspace => {
                        p.pop();
                    }
                    KeyCode::Char(c) => p.push(c),
                    KeyCode::Enter => {
                        let path = std::path::PathBuf::from(st.prompt.take().unwrap_or_default());
                        let tx = swap_tx.clone();
                        let pipeline = target.pipeline.clone();
                        st.events
                            .push_back(format!("swap regress -> {} requested", path.display()));
                        std::thread::spawn(move || {
                            let m = match crate::swap::request(
                                &pipeline,
                                Stage::Regress,
                                SwapKind::Model,
                                &path,
                            ) {
                                Ok(r) => read_fixed_str(&r.message),
                                Err(e) => format!("{e:#}"),
                            };
                            let _ = tx.send(m);
                        });
                    }
                    _ => {}
                }
                continue;
            }
            match k.code {
                KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                KeyCode::Char('p') => st.paused = !st.paused,
                KeyCode::Tab => st.view = st.view.next(),
                KeyCode::Char('1') => st.view = View::Overview,
                KeyCode::Char('2') => st.view = View::Events,
                KeyCode::Char('3') | KeyCode::Char('i') => st.view = View::Image,
                KeyCode::Char('c') => send(
                    target,
                    &feeds,
                    &mut st,
                    Stage::Warp,
                    ControlKind::Calibrate,
                    "calibrate",
                ),
                KeyCode::Char('e') => send(
                    target,
                    &feeds,
                    &mut st,
                    Stage::Actuate,
                    ControlKind::EStop,
                    "e-stop",
                ),
                KeyCode::Char('r') => send(
                    target,
                    &feeds,
                    &mut st,
                    Stage::Actuate,
                    ControlKind::Reset,
                    "reset",
                ),
                KeyCode::Char('s') => st.prompt = Some(String::new()),
                _ => {}
            }
        }
    })();
    ratatui::restore();
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;
    use x2c_shared::msg::StageState;

    #[test]
    fn a_snapshot_waits_for_the_thumbnail_only_while_regress_works() {
        let mut st = MonitorState::default();
        for s in Stage::ALL {
            let mut t = Telemetry::new(s, 0);
            t.state = StageState::Running as u32;
            st.stages.insert(s, t);
        }
        assert!(!st.complete(0), "regress works: its thumbnail is coming");
        st.preview = Some(Box::new(PreviewMsg::from_rgb(
            &x2c_shared::msg::FrameHeader::default(),
            &[0u8; 3 * 4 * 4],
        )));
        assert!(st.complete(0));
        assert!(!st.complete(2), "a host's bridge is missing");
        st.preview = None;
        if let Some(t) = st.stages.get_mut(&Stage::Regress) {
            t.state = StageState::Finished as u32;
        }
        assert!(st.complete(0), "no frames: no thumbnail to wait for");
    }

    #[test]
    fn bar_marks_limits_neutral_and_value() {
        let b = bar(0.75, 0.0, 1.0, 0.5, 0.25, 1.0, 9);
        assert_eq!(b.len(), 9);
        assert_eq!(b, "--[-|-#-]");
        assert_eq!(
            bar(f32::NAN, 0.0, 1.0, 0.0, 0.0, 1.0, 8)
                .chars()
                .filter(|&c| c == '#')
                .count(),
            1
        );
    }

    fn screen(st: &MonitorState) -> String {
        screen_sized(st, 140, 32)
    }

    fn screen_sized(st: &MonitorState, w: u16, h: u16) -> String {
        let mut term = Terminal::new(TestBackend::new(w, h)).unwrap();
        term.draw(|f| draw(f, st)).unwrap();
        let buf = term.backend().buffer().clone();
        let mut out = String::new();
        for y in 0..buf.area.height {
            for x in 0..buf.area.width {
                out.push_str(buf[(x, y)].symbol());
            }
            out.push('\n');
        }
        out
    }

    /// Every stage running (generation `generation`), and actuator telemetry with `flags`,
    /// the link `sim` and the default safety ranges.
    fn state_with(flags: u32, generation: u32) -> MonitorState {
        let mut st = MonitorState {
            pipeline: "t".into(),
            ..Default::default()
        };
        for s in Stage::ALL {
            let mut t = Telemetry::new(s, generation);
            t.pid = std::process::id();
            t.state = StageState::Running as u32;
            st.stages.insert(s, t);
        }
        let mut a = ActuatorTelemetry {
            pid: 1,
            flags,
            published_ns: 0,
            ticks: 99,
            link_errors: 0,
            link_state: x2c_shared::msg::LINK_UP,
            link_frames_hz: 50.0,
            link_sent: 99,
            log_errors: 0,
            clamped_mask: 0,
            held_mask: 0,
            command: x2c_shared::schema::neutral(),
            safety_min: [0.0; NUM_CONTROLS],
            safety_max: [0.0; NUM_CONTROLS],
            link: x2c_shared::msg::fixed_str("sim"),
        };
        for c in controls() {
            a.safety_min[c.index] = c.seen_min.max(c.min);
            a.safety_max[c.index] = c.seen_max.min(c.max);
        }
        st.actuator = Some(a);
        st
    }

    #[test]
    fn draws_all_stages_and_control_bars() {
        let mut st = state_with(ACT_ESTOP | ACT_LINK_UP, 2);
        for t in st.stages.values_mut() {
            t.frames_out = 1234;
        }
        let s = screen(&st);
        for stage in ["capture", "warp", "regress", "actuate"] {
            assert!(s.contains(stage), "{stage} missing:\n{s}");
        }
        assert!(s.contains("1234") && s.contains("E-STOP"), "{s}");
        for c in controls() {
            assert!(s.contains(c.name), "{} missing:\n{s}", c.name);
        }
        assert!(s.contains('#') && s.contains('[') && s.contains('|'));
    }

    fn running_state() -> MonitorState {
        let mut st = state_with(ACT_STALE | ACT_LINK_UP, 0);
        for t in st.stages.values_mut() {
            t.rate_in_hz = 30.0;
            t.since_capture.p99 = 41_000;
        }
        if let Some(a) = st.actuator.as_mut() {
            // Values with three decimals everywhere: the widest a value gets.
            a.command = std::array::from_fn(|i| {
                controls()[i].min + 0.262 * (controls()[i].max - controls()[i].min)
            });
            a.command[0] = 0.262;
        }
        for k in 0..HISTORY_LEN as u64 + 5 {
            st.sample_history(k * 1_000_000_000);
        }
        st
    }

    #[test]
    fn the_overview_keeps_columns_apart_from_80_to_200_columns_and_fills_the_room() {
        let st = running_state();
        assert_eq!(
            st.history.len(),
            HISTORY_LEN,
            "one sample per second, the last minute"
        );
        for w in [80u16, 100, 120, 160, 200] {
            let s = screen_sized(&st, w, 50);
            let lines: Vec<&str> = s.lines().collect();
            // A value is never glued to the next column's name ("0.262Lip Bottom Curl").
            for l in lines.iter().filter(|l| !l.contains("x2c")) {
                let chars: Vec<char> = l.chars().collect();
                for k in 1..chars.len() {
                    assert!(
                        !(chars[k - 1].is_ascii_digit() && chars[k].is_ascii_alphabetic()),
                        "{w} columns: {l}"
                    );
                }
            }
            // Every control is there (names cut only when the screen is narrow).
            for c in controls() {
                let shown: String = c.name.chars().take(if w >= 100 { 25 } else { 8 }).collect();
                assert!(s.contains(&shown), "{w} columns: {} missing:\n{s}", c.name);
            }
            assert!(
                s.contains("last minute") && s.contains("capture->actuate p99 ms: now 41.0"),
                "{w}:\n{s}"
            );
            assert!(
                s.contains("frames/s at the actuator") && s.contains("STALE"),
                "{w}:\n{s}"
            );
        }
        // 180 columns and more: three columns of bars, so the bars take fewer rows.
        assert_eq!(bar_columns(200), 3);
        assert_eq!(bar_columns(160), 2);
        for w in [40usize, 60, 80, 100] {
            let line = control_line(&controls()[2], 0.262, 0.0, 1.0, w);
            assert_eq!(line.chars().count(), w.max(8 + 7 + 2 + 2), "{line:?}");
            assert!(line.ends_with("  "), "{line:?}");
        }
    }

    #[test]
    fn the_image_view_shows_input_twin_and_ground_truth_side_by_side() {
        let mut st = running_state();
        st.view = View::Image;
        let mut twin = x2c_video::Twin::new(TWIN_PX).unwrap();
        let cmd = x2c_shared::schema::neutral();
        st.twin = Some(render(&mut twin, &cmd, "tick 7"));
        st.truth = Some(render(&mut twin, &cmd, "frame 3"));
        let mut term = Terminal::new(TestBackend::new(150, 44)).unwrap();
        term.draw(|f| draw(f, &st)).unwrap();
        let buf = term.backend().buffer().clone();
        let text = screen_sized(&st, 150, 44);
        assert!(
            text.contains("no preview yet") && text.contains("twin, tick 7"),
            "{text}"
        );
        assert!(text.contains("ground truth, frame 3"), "{text}");
        // The twin pane (the middle third) is drawn in half blocks with the face's colours.
        let drawn = (51..99u16)
            .flat_map(|x| (11..40u16).map(move |y| (x, y)))
            .filter(|&(x, y)| buf[(x, y)].symbol() == "▀")
            .count();
        assert!(drawn > 500, "{drawn} half-block cells in the twin pane");
        st.twin = None;
        st.truth = None;
        let text = screen_sized(&st, 150, 44);
        assert!(
            text.contains("twin: no ticks yet") && text.contains("ground truth: none"),
            "{text}"
        );
    }

    #[test]
    fn events_view_lists_events() {
        let mut st = MonitorState {
            view: View::Events,
            ..Default::default()
        };
        st.events
            .push_back("swapped regress: pid 1 -> pid 2 at frame 40".into());
        assert!(screen(&st).contains("swapped regress"));
    }

    #[test]
    fn image_view_draws_the_preview_in_half_blocks() {
        // 64 x 64: top half red, bottom half blue, left column green.
        let (w, h) = (64usize, 64usize);
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let px: [u8; 3] = if x == 0 {
                    [0, 255, 0]
                } else if y < h / 2 {
                    [255, 0, 0]
                } else {
                    [0, 0, 255]
                };
                rgb[(y * w + x) * 3..][..3].copy_from_slice(&px);
            }
        }
        let hdr = x2c_shared::msg::FrameHeader {
            seq: 77,
            width: w as u32,
            height: h as u32,
            stride: (w * 3) as u32,
            ..Default::default()
        };
        let mut st = MonitorState {
            view: View::Image,
            preview: Some(Box::new(PreviewMsg::from_rgb(&hdr, &rgb))),
            ..Default::default()
        };
        let mut term = Terminal::new(TestBackend::new(140, 44)).unwrap();
        term.draw(|f| draw(f, &st)).unwrap();
        let buf = term.backend().buffer().clone();
        let text = screen(&st);
        assert!(
            text.contains("regress input, frame 77 (64x64 preview)"),
            "{text}"
        );
        // The image area starts inside the border below the stage table and the status box.
        let (x0, y0) = (1u16, 11u16);
        let cell = |x: u16, y: u16| buf[(x0 + x, y0 + y)].clone();
        assert_eq!(cell(5, 0).symbol(), "▀");
        assert_eq!(cell(5, 0).fg, Color::Rgb(255, 0, 0));
        assert_eq!(cell(0, 0).fg, Color::Rgb(0, 255, 0), "left column");
        let bottom = (1..31).rev().find(|&y| cell(5, y).symbol() == "▀").unwrap();
        assert_eq!(cell(5, bottom).bg, Color::Rgb(0, 0, 255));
        // Without a preview the view says so.
        st.preview = None;
        assert!(screen(&st).contains("no preview yet"));
    }
}
