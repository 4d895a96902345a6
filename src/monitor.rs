//! `x2c monitor`: a terminal UI over a running pipeline, and `--json` for scripts.
//!
//! The monitor reads telemetry only (stage telemetry, the actuator's command telemetry and the
//! supervisor's events), all on history-1 / safe-overflow services that no pipeline stage ever
//! waits on, so attaching, pausing or detaching cannot slow or drop anything in the pipeline.
//! Its keys send requests on the stages' control channels (calibrate, e-stop, reset) and to the
//! supervisor (swap). The image view shows the regress stage's input as a 64 x 64 thumbnail the
//! stage publishes five times a second on its own safe-overflow service (`msg::PreviewMsg`):
//! the monitor never subscribes to a frame service.

use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Result;
use ratatui::layout::{Constraint, Direction, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Table};
use ratatui::Frame;
use serde::Serialize;
use x2c_shared::bus::{Bus, Receiver};
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{
    read_fixed_str, ActuatorTelemetry, ControlKind, ControlRequest, EventMsg, PreviewMsg, Stage,
    SwapKind, Telemetry, ACT_ESTOP, ACT_LINK_UP, ACT_STALE,
};
use x2c_shared::schema::{controls, NUM_CONTROLS};
use x2c_shared::time::monotonic_ns;

use crate::status::StageStatus;

/// Everything the monitor shows, refreshed from telemetry.
#[derive(Debug, Clone, Default)]
pub struct MonitorState {
    pub pipeline: String,
    pub stages: BTreeMap<Stage, Telemetry>,
    pub actuator: Option<ActuatorTelemetry>,
    pub events: VecDeque<String>,
    pub paused: bool,
    pub view: View,
    /// Text typed after `s` (the swap prompt), if the prompt is open.
    pub prompt: Option<String>,
    /// The newest thumbnail of the regress stage's input.
    pub preview: Option<Box<PreviewMsg>>,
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
    stages: Vec<(Stage, Receiver<Telemetry>)>,
    actuator: Receiver<ActuatorTelemetry>,
    events: Receiver<EventMsg>,
    preview: Receiver<PreviewMsg>,
}

impl Feeds {
    pub fn open(pipeline: &str) -> Result<Feeds> {
        let bus = Bus::open(
            pipeline,
            "x2c-monitor",
            DeliveryMode::Lossless,
            Duration::from_secs(1),
        )?;
        let stages = Stage::ALL
            .iter()
            .map(|&s| bus.telemetry_receiver(s).map(|r| (s, r)))
            .collect::<Result<_, _>>()?;
        let actuator = bus.actuator_telemetry_receiver()?;
        let events = bus.event_receiver()?;
        let preview = bus.preview_receiver()?;
        Ok(Feeds {
            bus,
            stages,
            actuator,
            events,
            preview,
        })
    }

    pub fn bus(&self) -> &Bus {
        &self.bus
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
        if let Ok(Some(p)) = self.preview.latest() {
            st.preview = Some(Box::new(p));
        }
        while let Ok(Some(e)) = self.events.try_recv() {
            st.events.push_back(read_fixed_str(&e.text));
            if st.events.len() > MAX_EVENTS {
                st.events.pop_front();
            }
        }
    }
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
        .map(|(s, t)| (s.as_str().to_string(), StageStatus::from_telemetry(t)))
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
    }
}

/// `x2c monitor --json [--once]`: one JSON object per second (or one, then exit).
pub fn run_json(pipeline: &str, once: bool) -> Result<()> {
    let feeds = Feeds::open(pipeline)?;
    let mut st = MonitorState {
        pipeline: pipeline.to_string(),
        ..Default::default()
    };
    loop {
        let until = Instant::now() + Duration::from_secs(1);
        while Instant::now() < until {
            feeds.update(&mut st);
            if once && st.stages.len() == Stage::ALL.len() {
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
                let alive = crate::supervisor::process_alive(t.pid);
                let state = if alive { t.state().as_str() } else { "dead" };
                let style = if !alive {
                    Style::default().fg(Color::Red)
                } else {
                    Style::default()
                };
                Row::new(vec![
                    Cell::from(s.as_str()),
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
                Cell::from("no telemetry"),
            ]),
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
        "stage", "pid", "state", "fps", "p50 ms", "p99 ms", "out", "drops", "restarts", "model",
    ];
    let widths = [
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
        .block(
            Block::default()
                .borders(Borders::ALL)
                .title(format!(" x2c monitor - pipeline {} ", st.pipeline)),
        );
    f.render_widget(table, rows[0]);
    f.render_widget(
        Paragraph::new(status_line(st))
            .block(Block::default().borders(Borders::ALL).title(" actuator ")),
        rows[1],
    );
    match st.view {
        View::Overview => draw_bars(f, st, rows[2]),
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

fn draw_bars(f: &mut Frame, st: &MonitorState, area: Rect) {
    let block = Block::default()
        .borders(Borders::ALL)
        .title(" controls: [ ] safety range, | neutral, # command ");
    let inner = block.inner(area);
    f.render_widget(block, area);
    let cols = Layout::default()
        .direction(Direction::Horizontal)
        .constraints([Constraint::Percentage(50), Constraint::Percentage(50)])
        .split(inner);
    let bar_w = (cols[0].width as usize).saturating_sub(34).max(8);
    let half = NUM_CONTROLS.div_ceil(2);
    for (col, chunk) in controls().chunks(half).enumerate() {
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
                let value = if v.is_finite() {
                    format!("{v:>7.3}")
                } else {
                    "      -".into()
                };
                Line::from(format!(
                    "{:<25} {} {value}",
                    c.name,
                    bar(v, c.min, c.max, c.neutral, smin, smax, bar_w)
                ))
            })
            .collect();
        f.render_widget(Paragraph::new(lines), cols[col]);
    }
}

/// The preview in half blocks: each cell shows two pixels (upper = foreground of `▀`, lower =
/// background), scaled (nearest) to fit the area.
fn draw_image(f: &mut Frame, st: &MonitorState, area: Rect) {
    let title = match &st.preview {
        Some(p) => format!(
            " regress input, frame {} ({}x{} preview) ",
            p.seq, p.width, p.height
        ),
        None => " regress input: no preview yet ".to_string(),
    };
    let block = Block::default().borders(Borders::ALL).title(title);
    let inner = block.inner(area);
    f.render_widget(block, area);
    let Some(p) = st.preview.as_ref().filter(|p| p.width > 0 && p.height > 0) else {
        return;
    };
    let (cols, rows) = (inner.width as usize, inner.height as usize);
    if cols == 0 || rows == 0 {
        return;
    }
    let (pw, ph) = (p.width as usize, p.height as usize);
    // Pixels per cell column / per half-row, the same both ways so the face keeps its shape.
    let step = (pw as f64 / cols as f64)
        .max(ph as f64 / (2 * rows) as f64)
        .max(1.0);
    let (w, h) = (
        ((pw as f64 / step) as usize).min(cols),
        ((ph as f64 / step / 2.0).ceil() as usize).min(rows),
    );
    let color = |x: usize, y: usize| {
        let [r, g, b] = p.pixel((x as f64 * step) as usize, (y as f64 * step) as usize);
        Color::Rgb(r, g, b)
    };
    let buf = f.buffer_mut();
    for cy in 0..h {
        for cx in 0..w {
            let cell = &mut buf[(inner.x + cx as u16, inner.y + cy as u16)];
            cell.set_symbol("▀");
            cell.set_fg(color(cx, 2 * cy));
            cell.set_bg(color(cx, 2 * cy + 1));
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

fn send(feeds: &Feeds, st: &mut MonitorState, stage: Stage, kind: ControlKind, what: &str) {
    let pid = st.stages.get(&stage).map(|t| t.pid).unwrap_or(0);
    let r = feeds.bus().control_request(
        stage,
        ControlRequest::new(kind, pid, 0),
        Duration::from_millis(500),
    );
    let msg = match r {
        Ok(Some(r)) if r.ok == 1 => {
            format!("{what}: accepted by {} (pid {})", stage.as_str(), r.pid)
        }
        Ok(Some(_)) => format!("{what}: refused by {}", stage.as_str()),
        Ok(None) => format!("{what}: no answer from {}", stage.as_str()),
        Err(e) => format!("{what}: {e}"),
    };
    st.events.push_back(msg);
}

/// The interactive TUI.
pub fn run_tui(pipeline: &str) -> Result<()> {
    use crossterm::event::{self, Event, KeyCode, KeyEventKind};
    let feeds = Feeds::open(pipeline)?;
    let mut st = MonitorState {
        pipeline: pipeline.to_string(),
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
                        let pipeline = pipeline.to_string();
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
                    &feeds,
                    &mut st,
                    Stage::Warp,
                    ControlKind::Calibrate,
                    "calibrate",
                ),
                KeyCode::Char('e') => send(
                    &feeds,
                    &mut st,
                    Stage::Actuate,
                    ControlKind::EStop,
                    "e-stop",
                ),
                KeyCode::Char('r') => {
                    send(&feeds, &mut st, Stage::Actuate, ControlKind::Reset, "reset")
                }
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
        let mut term = Terminal::new(TestBackend::new(140, 32)).unwrap();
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

    #[test]
    fn draws_all_stages_and_control_bars() {
        let mut st = MonitorState {
            pipeline: "t".into(),
            ..Default::default()
        };
        for s in Stage::ALL {
            let mut t = Telemetry::new(s, 2);
            t.pid = std::process::id();
            t.state = StageState::Running as u32;
            t.frames_out = 1234;
            st.stages.insert(s, t);
        }
        let mut a = ActuatorTelemetry {
            pid: 1,
            flags: ACT_ESTOP | ACT_LINK_UP,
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
