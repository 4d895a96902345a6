//! `x2c collect`: an X2C dataset from your own robot - drive it through its safety envelope with
//! animations, film it, keep each (image, command) pair once the pose has settled.
//!
//! The loop, per sample instant of each animation (the paper's 0.05 s):
//! 1. The animation's target goes to the actuator as a control vector (re-sent every 100 ms so
//!    the input never goes stale). The envelope is the only path to the robot: limits, slew and
//!    the e-stop hold, so the robot may reach a *clamped* pose - which is why what is stored is
//!    the command the actuator actually sent (its per-tick stream, `msg::TickMsg`), never the
//!    animation's target.
//! 2. Settle: every control's command unchanged for `settle_ms` (the robot's own lag is unknown,
//!    so then `extra_delay_ms` more).
//! 3. The next camera frame whose capture stamp is after that point is taken, once the ticks
//!    up to its capture stamp are in. If the command moved before the frame was exposed, the
//!    pair is dropped and counted ("moving").
//! 4. SSIM de-duplication against the last kept image (0.99), then the pair is written in the
//!    X2C release layout (`metadata.jsonl` with `images<k>/`, `landmarks.jsonl` where the
//!    landmarks are known: the twin camera's renders).
//!
//! Before the first animation the robot's neutral pose is recorded (`neutral.png`, the image
//! the warp stage uses as its source).
//!
//! Resume: every attempted sample is a line in `progress.jsonl`, every kept pair also names its
//! (animation, sample) in `metadata.jsonl`. Writes go image -> landmarks -> metadata ->
//! progress; a rerun of the same command repairs a torn tail (a landmark or image without its
//! metadata line is dropped, a half-written line cut), seeds the de-duplication with the last
//! kept image and goes on with the first sample not yet attempted: nothing is lost or
//! duplicated. An e-stop pauses the collection until it is reset.
//!
//! Capture and actuate run as supervised stage processes (`Supervisor::start_stages`): any
//! capture source and any link. With `source = "twin"` and `link = "sim"` (or `jsonl:`) the
//! whole loop runs here without hardware.

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use x2c_dataset::layout::{file_name_for, LANDMARKS, METADATA, PER_FOLDER};
use x2c_dataset::ssim::{luma_centred, Dedup};
use x2c_shared::bus::{Bus, FrameReceiver, Receiver, Sender};
use x2c_shared::config::{PipelineConfig, SourceKind};
use x2c_shared::msg::{
    fixed_str, ActuatorTelemetry, ControlMsg, PixelFormat, Stage, StageTimes, TickMsg, ALL_VALID,
};
use x2c_shared::schema::{controls, neutral, NUM_CONTROLS};
use x2c_shared::time::monotonic_ns;
use x2c_sim::Animation;

use crate::supervisor::{Outcome, Supervisor};

pub const PROGRESS: &str = "progress.jsonl";
pub const NEUTRAL_IMAGE: &str = "neutral.png";
pub const REPORT: &str = "collect.json";
pub const COVERAGE_PNG: &str = "coverage.png";
/// Bins of the coverage histogram over each control's safety range.
pub const COVERAGE_BINS: usize = 20;
/// How often the current target is re-sent while the pose settles.
const RESEND: Duration = Duration::from_millis(100);

/// What to collect and how (`x2c collect`'s flags, checked by [`CollectOptions::check`]).
#[derive(Debug, Clone, clap::Args)]
pub struct CollectOptions {
    /// Pipeline config: its capture source films the robot (`twin` = the virtual robot),
    /// its actuate section drives it (link, profile). Warp and regress are not started.
    #[arg(long)]
    pub config: PathBuf,
    /// A folder of animation files (`*.json`, x2c-sim's key-frame format), played in name
    /// order.
    #[arg(long)]
    pub animations: PathBuf,
    /// The dataset directory (X2C release layout); an existing collection is resumed.
    #[arg(long)]
    pub out: PathBuf,
    /// A pose is settled once no control's command changed for this long.
    #[arg(long, default_value_t = 100)]
    pub settle_ms: u64,
    /// Then this much more before the frame is taken (the robot's own lag).
    #[arg(long, default_value_t = 50)]
    pub extra_delay_ms: u64,
    /// Sample spacing along each animation in seconds (the paper: 0.05 s).
    #[arg(long = "dt", default_value_t = 0.05)]
    pub dt_s: f64,
    /// Drop a pair whose image has SSIM above this with the last kept one.
    #[arg(long, default_value_t = x2c_dataset::ssim::DEFAULT_THRESHOLD)]
    pub threshold: f64,
    /// Give a sample up (counted unsettled) after this long.
    #[arg(long, default_value_t = 5000)]
    pub sample_timeout_ms: u64,
}

impl CollectOptions {
    /// The rules clap cannot say: a positive spacing, a threshold in [0, 1].
    pub fn check(&self) -> Result<()> {
        if !(self.dt_s.is_finite() && self.dt_s > 0.0 && (0.0..=1.0).contains(&self.threshold)) {
            bail!("need --dt > 0 and --threshold in [0, 1]");
        }
        Ok(())
    }
}

/// `x2c collect`'s flags.
#[derive(Debug, clap::Args)]
pub struct CollectArgs {
    #[command(flatten)]
    pub options: CollectOptions,
    /// Print the report as one JSON object as the last line.
    #[arg(long)]
    pub json: bool,
}

/// `x2c collect`: collects (or resumes) until done or Ctrl-C, then prints the report.
pub fn cli(a: CollectArgs) -> Result<()> {
    a.options.check()?;
    crate::supervisor::install_signal_handlers();
    let r = run(&a.options, crate::supervisor::signalled)?;
    crate::report::print(&r, crate::report::Json::also(a.json))
}

impl crate::report::Report for CollectReport {
    fn human(&self, out: &mut dyn Write) -> std::io::Result<()> {
        let r = self;
        writeln!(
            out,
            "{}: {} pairs; this run kept {}, dropped {} moving, {} duplicate, {} unsettled; {} samples done before; coverage chart {}",
            r.out.display(),
            r.pairs,
            r.kept,
            r.dropped_moving,
            r.dropped_duplicate,
            r.unsettled,
            r.resumed_past,
            r.coverage_png.display()
        )
    }
}

/// One `metadata.jsonl` line: the X2C release fields plus where the pair came from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CollectedLine {
    pub file_name: String,
    pub ctrl_value: Vec<f32>,
    pub animation: String,
    pub sample: usize,
    /// The actuator tick whose command this is (a `jsonl:` link's line has the same `tick`),
    /// counted by the actuator process `actuator_pid` (a resumed collection's ticks are another
    /// actuator's and count from 0 again).
    pub tick: u64,
    #[serde(default)]
    pub actuator_pid: u32,
    pub capture_ns: u64,
}

/// One `progress.jsonl` line: a sample attempted and what became of it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ProgressLine {
    animation: String,
    sample: usize,
    /// "kept", "duplicate", "moving" or "unsettled".
    outcome: String,
    #[serde(default)]
    index: Option<usize>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct CollectReport {
    pub out: PathBuf,
    /// Pairs in the dataset (all runs).
    pub pairs: usize,
    /// Of this run.
    pub kept: u64,
    pub dropped_moving: u64,
    pub dropped_duplicate: u64,
    pub unsettled: u64,
    /// Samples a previous run had attempted already.
    pub resumed_past: usize,
    pub estop_pauses: u64,
    /// Per control: the share of its safety range's bins that hold a kept command.
    pub coverage: BTreeMap<String, f64>,
    pub coverage_png: PathBuf,
    pub wall_s: f64,
}

/// What happened to one sample.
enum Outcome1 {
    Kept {
        rgb: Vec<u8>,
        size: (u32, u32),
        command: [f32; NUM_CONTROLS],
        tick: u64,
        actuator_pid: u32,
        capture_ns: u64,
    },
    Moving,
    Unsettled,
}

/// A frame taken out of shared memory (the one copy the collector makes: a frame must outlive
/// its sample while the ticks of its exposure arrive).
struct Frame {
    capture_ns: u64,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

/// The bus side of the collector.
struct Io {
    tx: Sender<ControlMsg>,
    ticks: Receiver<TickMsg>,
    frames: FrameReceiver,
    actuator: Receiver<ActuatorTelemetry>,
    stream_id: u64,
    seq: u64,
    /// Recent ticks, oldest first.
    recent: VecDeque<TickMsg>,
    /// When the command last changed (t_ns of the first tick with the new command).
    changed_ns: u64,
    last_cmd: Option<[f32; NUM_CONTROLS]>,
    recent_frames: VecDeque<Frame>,
    safety: Option<([f32; NUM_CONTROLS], [f32; NUM_CONTROLS])>,
}

impl Io {
    fn send(&mut self, target: &[f32; NUM_CONTROLS]) -> Result<()> {
        let now = monotonic_ns();
        let mut stages = [StageTimes::default(); 4];
        stages[Stage::Regress.index()] = StageTimes {
            recv_ns: now,
            done_ns: now,
        };
        self.tx.send(ControlMsg {
            stream_id: self.stream_id,
            seq: self.seq,
            capture_ns: now,
            stages,
            values: *target,
            valid_mask: ALL_VALID,
            flags: 0,
            model_id: fixed_str("x2c-collect"),
        })?;
        self.seq += 1;
        Ok(())
    }

    /// Takes every tick and frame that arrived.
    fn drain(&mut self) -> Result<()> {
        while let Some(t) = self.ticks.try_recv()? {
            if self.last_cmd != Some(t.command) {
                self.last_cmd = Some(t.command);
                self.changed_ns = t.t_ns;
            }
            self.recent.push_back(t);
            if self.recent.len() > 512 {
                self.recent.pop_front();
            }
        }
        while let Some(s) = self.frames.try_recv()? {
            let h = *s.user_header();
            if PixelFormat::from_u32(h.pixel_format) != Some(PixelFormat::Rgb8) {
                continue;
            }
            let (w, ht, stride) = (h.width as usize, h.height as usize, h.stride as usize);
            let mut rgb = Vec::with_capacity(3 * w * ht);
            for row in s.payload().chunks(stride).take(ht) {
                rgb.extend_from_slice(&row[..3 * w]);
            }
            self.recent_frames.push_back(Frame {
                capture_ns: h.capture_ns,
                width: h.width,
                height: h.height,
                rgb,
            });
            if self.recent_frames.len() > 8 {
                self.recent_frames.pop_front();
            }
        }
        if let Ok(Some(a)) = self.actuator.latest() {
            self.safety = Some((a.safety_min, a.safety_max));
        }
        Ok(())
    }

    fn latest_tick(&self) -> Option<&TickMsg> {
        self.recent.back()
    }

    /// The newest tick at or before `t_ns`.
    fn tick_at(&self, t_ns: u64) -> Option<&TickMsg> {
        self.recent.iter().rev().find(|t| t.t_ns <= t_ns)
    }
}

/// The dataset being written, append-only.
struct Out {
    dir: PathBuf,
    pairs: usize,
    landmarks: bool,
    done: HashSet<(String, usize)>,
    dedup: Dedup,
    size: Option<(u32, u32)>,
    kept_commands: Vec<[f32; NUM_CONTROLS]>,
}

fn append_line(path: &Path, value: &impl Serialize) -> Result<()> {
    let mut line = serde_json::to_string(value)?;
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    // One write per line: a kill leaves a whole line or none (a torn tail is repaired).
    f.write_all(line.as_bytes())
        .and_then(|_| f.sync_data())
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads the JSON lines of `path` that parse, rewriting the file without a torn tail.
fn read_lines<T: for<'de> Deserialize<'de> + Serialize>(path: &Path) -> Result<Vec<T>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    let mut torn = false;
    for line in text.lines() {
        match serde_json::from_str::<T>(line) {
            Ok(v) => out.push(v),
            Err(_) => torn = true,
        }
    }
    if torn || (!text.is_empty() && !text.ends_with('\n')) {
        let mut clean = String::new();
        for v in &out {
            clean.push_str(&serde_json::to_string(v)?);
            clean.push('\n');
        }
        std::fs::write(path, clean).with_context(|| format!("repairing {}", path.display()))?;
    }
    Ok(out)
}

fn encode_png(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut out = Vec::with_capacity(rgb.len() / 4);
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(rgb, w, h, image::ExtendedColorType::Rgb8)
        .context("encoding PNG")?;
    Ok(out)
}

fn decode_png(path: &Path) -> Result<(Vec<u8>, u32, u32)> {
    let img = image::open(path)
        .with_context(|| format!("reading {}", path.display()))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    Ok((img.into_raw(), w, h))
}

/// Writes `bytes` to `path` through a temporary file and a rename (never a half image).
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = path.with_extension("png.tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

impl Out {
    /// Opens (or resumes) the dataset in `dir`.
    fn open(dir: &Path, landmarks: bool, threshold: f64) -> Result<Out> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let meta: Vec<CollectedLine> = read_lines(&dir.join(METADATA))?;
        for (k, m) in meta.iter().enumerate() {
            if m.file_name != file_name_for(k) {
                bail!(
                    "{}: line {} names {}, not {}: not a collection this command wrote",
                    dir.join(METADATA).display(),
                    k + 1,
                    m.file_name,
                    file_name_for(k)
                );
            }
        }
        let kept: HashSet<String> = meta.iter().map(|m| m.file_name.clone()).collect();
        // Landmarks and images written for a pair whose metadata line never made it: dropped.
        if landmarks {
            let marks: Vec<serde_json::Value> = read_lines(&dir.join(LANDMARKS))?;
            let keep: Vec<&serde_json::Value> = marks
                .iter()
                .filter(|l| l["file_name"].as_str().is_some_and(|f| kept.contains(f)))
                .collect();
            if keep.len() != marks.len() {
                let mut text = String::new();
                for l in keep {
                    text.push_str(&serde_json::to_string(l)?);
                    text.push('\n');
                }
                std::fs::write(dir.join(LANDMARKS), text)?;
            }
        }
        let mut k = meta.len();
        while dir.join(file_name_for(k)).exists() {
            std::fs::remove_file(dir.join(file_name_for(k)))?;
            k += 1;
        }
        let progress: Vec<ProgressLine> = read_lines(&dir.join(PROGRESS))?;
        let mut done: HashSet<(String, usize)> = progress
            .iter()
            .map(|p| (p.animation.clone(), p.sample))
            .collect();
        done.extend(meta.iter().map(|m| (m.animation.clone(), m.sample)));
        let mut out = Out {
            dir: dir.to_path_buf(),
            pairs: meta.len(),
            landmarks,
            done,
            dedup: Dedup::new(threshold, 1, 1),
            size: None,
            kept_commands: meta
                .iter()
                .filter_map(|m| m.ctrl_value.clone().try_into().ok())
                .collect(),
        };
        // The de-duplication goes on from the last kept image.
        if let Some(last) = meta.last() {
            let (rgb, w, h) = decode_png(&dir.join(&last.file_name))?;
            out.seed(&rgb, w, h)?;
        }
        Ok(out)
    }

    fn seed(&mut self, rgb: &[u8], w: u32, h: u32) -> Result<()> {
        self.size = Some((w, h));
        self.dedup = Dedup::new(self.dedup.threshold, w as usize, h as usize);
        let mut luma = Vec::new();
        luma_centred(rgb, &mut luma);
        self.dedup.offer(&luma)?;
        Ok(())
    }

    fn progress(
        &mut self,
        anim: &str,
        sample: usize,
        outcome: &str,
        index: Option<usize>,
    ) -> Result<()> {
        append_line(
            &self.dir.join(PROGRESS),
            &ProgressLine {
                animation: anim.to_string(),
                sample,
                outcome: outcome.to_string(),
                index,
            },
        )?;
        self.done.insert((anim.to_string(), sample));
        Ok(())
    }

    /// De-duplicates and writes one pair; `None` if it duplicates the last kept one.
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        anim: &str,
        sample: usize,
        rgb: &[u8],
        (w, h): (u32, u32),
        command: &[f32; NUM_CONTROLS],
        (tick, actuator_pid): (u64, u32),
        capture_ns: u64,
    ) -> Result<Option<usize>> {
        if self.size.is_some_and(|s| s != (w, h)) {
            bail!("the camera's frame size changed to {w}x{h} during the collection");
        }
        if self.size.is_none() {
            self.size = Some((w, h));
            self.dedup = Dedup::new(self.dedup.threshold, w as usize, h as usize);
        }
        let mut luma = Vec::new();
        luma_centred(rgb, &mut luma);
        if !self.dedup.offer(&luma)?.1 {
            return Ok(None);
        }
        let idx = self.pairs;
        let name = file_name_for(idx);
        if idx.is_multiple_of(PER_FOLDER) {
            std::fs::create_dir_all(self.dir.join(format!("images{}", idx / PER_FOLDER)))?;
        }
        write_atomic(&self.dir.join(&name), &encode_png(rgb, w, h)?)?;
        if self.landmarks {
            let mut r = x2c_sim::Renderer::new(w, h, x2c_sim::Appearance::robot())?;
            let marks: Vec<[f32; 2]> = r.render(command).iter().map(|p| [p.x, p.y]).collect();
            append_line(
                &self.dir.join(LANDMARKS),
                &serde_json::json!({"file_name": name, "landmarks": marks}),
            )?;
        }
        append_line(
            &self.dir.join(METADATA),
            &CollectedLine {
                file_name: name,
                ctrl_value: command.to_vec(),
                animation: anim.to_string(),
                sample,
                tick,
                actuator_pid,
                capture_ns,
            },
        )?;
        self.pairs += 1;
        self.kept_commands.push(*command);
        Ok(Some(idx))
    }
}

/// A stream id of this collector run (distinct across runs and resumes, never 0).
fn stream_id() -> u64 {
    let t = monotonic_ns()
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
    let mut z = t ^ ((std::process::id() as u64) << 40) ^ 0x9E37_79B9_7F4A_7C15;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) | 1
}

/// The animations of `dir` (`*.json`, name order) with their names.
fn load_animations(dir: &Path) -> Result<Vec<(String, Animation)>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{} holds no animation (*.json)", dir.display());
    }
    files
        .iter()
        .map(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            Ok((name, Animation::load(p)?))
        })
        .collect()
}

/// Per control, the share of `bins` bins of its safety range that hold a command.
pub fn coverage(
    commands: &[[f32; NUM_CONTROLS]],
    safe_min: &[f32; NUM_CONTROLS],
    safe_max: &[f32; NUM_CONTROLS],
    bins: usize,
) -> [Vec<u32>; NUM_CONTROLS] {
    std::array::from_fn(|i| {
        let mut h = vec![0u32; bins];
        let (lo, hi) = (safe_min[i], safe_max[i]);
        for c in commands {
            if hi > lo {
                let b = (((c[i] - lo) / (hi - lo)) * bins as f32).floor();
                h[(b.max(0.0) as usize).min(bins - 1)] += 1;
            }
        }
        h
    })
}

/// The Figure-1 style chart: one histogram per control over its safety range.
fn coverage_chart(hist: &[Vec<u32>; NUM_CONTROLS], path: &Path) -> Result<()> {
    use x2c_dataset::canvas::Canvas;
    let (cols, rows) = (6usize, 5usize);
    let (cw, ch) = (180usize, 110usize);
    let mut c = Canvas::new(cols * cw, rows * ch + 24, [255, 255, 255]);
    c.text(
        8,
        6,
        2,
        [0, 0, 0],
        "COLLECTED COMMANDS OVER EACH SAFETY RANGE",
    );
    for (i, h) in hist.iter().enumerate() {
        let (x0, y0) = ((i % cols) * cw, 24 + (i / cols) * ch);
        let spec = &controls()[i];
        c.text(x0 as i64 + 6, y0 as i64 + 4, 1, [0, 0, 0], spec.abbrev);
        let covered = h.iter().filter(|&&n| n > 0).count();
        let label = format!("{}/{}", covered, h.len());
        c.text(
            x0 as i64 + cw as i64 - 40,
            y0 as i64 + 4,
            1,
            [80, 80, 80],
            &label,
        );
        let max = h.iter().copied().max().unwrap_or(0).max(1) as f64;
        let (bx, by, bw, bh) = (x0 + 6, y0 + 16, cw - 12, ch - 24);
        c.rect(bx as i64, (by + bh) as i64, bw as i64, 1, [0, 0, 0]);
        let step = bw / h.len();
        for (k, &n) in h.iter().enumerate() {
            let hpx = (n as f64 / max * bh as f64).round() as i64;
            c.rect(
                (bx + k * step) as i64,
                (by + bh) as i64 - hpx,
                step.saturating_sub(1) as i64,
                hpx,
                [60, 110, 200],
            );
        }
    }
    c.save(path)
}

/// Runs a collection (or resumes one) until every sample of every animation was attempted.
pub fn run(o: &CollectOptions, stop: impl Fn() -> bool) -> Result<CollectReport> {
    let start = Instant::now();
    let cfg = PipelineConfig::load(&o.config)?;
    let anims = load_animations(&o.animations)?;
    let twin = cfg.capture.source == SourceKind::Twin;
    let mut out = Out::open(&o.out, twin, o.threshold)?;
    let resumed_past = out.done.len();
    // The collector's own ports first: the actuator and the camera find their peers at once.
    let bus = Bus::open(
        &cfg.pipeline.name,
        &format!("x2c-collect-{}", std::process::id()),
        cfg.pipeline.mode,
        std::time::Duration::from_millis(cfg.pipeline.block_timeout_ms),
    )?;
    let names = bus.names().clone();
    let mut io = Io {
        tx: bus.sender::<ControlMsg>(&names.controls())?,
        ticks: bus.tick_receiver()?,
        frames: bus.frame_receiver(&names.frames())?,
        actuator: bus.actuator_telemetry_receiver()?,
        stream_id: stream_id(),
        seq: 0,
        recent: VecDeque::new(),
        changed_ns: 0,
        last_cmd: None,
        recent_frames: VecDeque::new(),
        safety: None,
    };
    let mut sup = Supervisor::start_stages(&o.config, true, &[Stage::Actuate, Stage::Capture])?;
    io.tx.wait_for_consumers(1, Duration::from_secs(20))?;
    let mut report = CollectReport {
        out: o.out.clone(),
        resumed_past,
        ..Default::default()
    };
    let result = play(o, &anims, &mut out, &mut io, &mut sup, &stop, &mut report);
    sup.stop();
    let domain = sup.config.domain();
    drop(sup);
    crate::cleanup::remove_leftovers(&domain);
    result?;
    report.pairs = out.pairs;
    report.wall_s = start.elapsed().as_secs_f64();
    write_report(o, &cfg, &out, io.safety, &mut report)?;
    Ok(report)
}

/// The neutral pose (once), then every sample of every animation not done before; returns
/// early (Ok) when `stop` says so.
fn play(
    o: &CollectOptions,
    anims: &[(String, Animation)],
    out: &mut Out,
    io: &mut Io,
    sup: &mut Supervisor,
    stop: &impl Fn() -> bool,
    report: &mut CollectReport,
) -> Result<()> {
    if !o.out.join(NEUTRAL_IMAGE).exists() {
        match take(o, io, sup, &neutral(), stop, report)? {
            Some(Outcome1::Kept { rgb, size, .. }) => {
                let (w, h) = size;
                write_atomic(&o.out.join(NEUTRAL_IMAGE), &encode_png(&rgb, w, h)?)?;
                tracing::info!(
                    path = %o.out.join(NEUTRAL_IMAGE).display(),
                    "neutral pose recorded"
                );
            }
            Some(_) => bail!("the robot did not settle at its neutral pose"),
            None => return Ok(()),
        }
    }
    for (name, anim) in anims {
        for (k, t) in anim.sample_times(o.dt_s).enumerate() {
            if out.done.contains(&(name.clone(), k)) {
                continue;
            }
            let target = anim.sample(t);
            let Some(outcome) = take(o, io, sup, &target, stop, report)? else {
                return Ok(()); // stopped
            };
            keep(out, report, name, k, outcome)?;
        }
        tracing::info!(animation = %name, pairs = out.pairs, "animation done");
    }
    Ok(())
}

/// What became of one sample: a pair in the dataset (or a duplicate of the last one), or a
/// pose that never held still; counted and written to the progress file.
fn keep(
    out: &mut Out,
    report: &mut CollectReport,
    name: &str,
    k: usize,
    outcome: Outcome1,
) -> Result<()> {
    match outcome {
        Outcome1::Kept {
            rgb,
            size,
            command,
            tick,
            actuator_pid,
            capture_ns,
        } => match out.push(
            name,
            k,
            &rgb,
            size,
            &command,
            (tick, actuator_pid),
            capture_ns,
        )? {
            Some(idx) => {
                report.kept += 1;
                out.progress(name, k, "kept", Some(idx))
            }
            None => {
                report.dropped_duplicate += 1;
                out.progress(name, k, "duplicate", None)
            }
        },
        Outcome1::Moving => {
            report.dropped_moving += 1;
            out.progress(name, k, "moving", None)
        }
        Outcome1::Unsettled => {
            report.unsettled += 1;
            out.progress(name, k, "unsettled", None)
        }
    }
}

/// The coverage per control (and its chart), the report and the manifest the X2C tools read
/// (image size, units, control and landmark names).
fn write_report(
    o: &CollectOptions,
    cfg: &PipelineConfig,
    out: &Out,
    safety: Option<([f32; NUM_CONTROLS], [f32; NUM_CONTROLS])>,
    report: &mut CollectReport,
) -> Result<()> {
    let twin = cfg.capture.source == SourceKind::Twin;
    let (lo, hi) = safety.unwrap_or_else(|| {
        (
            std::array::from_fn(|i| controls()[i].min),
            std::array::from_fn(|i| controls()[i].max),
        )
    });
    let hist = coverage(&out.kept_commands, &lo, &hi, COVERAGE_BINS);
    report.coverage = controls()
        .iter()
        .map(|c| {
            let h = &hist[c.index];
            (
                c.name.to_string(),
                h.iter().filter(|&&n| n > 0).count() as f64 / h.len() as f64,
            )
        })
        .collect();
    report.coverage_png = o.out.join(COVERAGE_PNG);
    coverage_chart(&hist, &report.coverage_png)?;
    x2c_dataset::layout::write_json(&o.out.join(REPORT), &*report)?;
    let (w, h) = out.size.unwrap_or((cfg.capture.width, cfg.capture.height));
    let manifest = serde_json::json!({
        "generator": "x2c collect",
        "source": format!("{:?} camera, link {}", cfg.capture.source,
            cfg.actuate.link.as_deref().unwrap_or("sim")),
        "animations": o.animations,
        "width": w,
        "height": h,
        "dt_s": o.dt_s,
        "settle_ms": o.settle_ms,
        "extra_delay_ms": o.extra_delay_ms,
        "ssim_threshold": o.threshold,
        "kept": out.pairs,
        "neutral_image": NEUTRAL_IMAGE,
        "angle_unit": "rad",
        "file_name_includes_folder": true,
        "controls": x2c_shared::schema::names().collect::<Vec<_>>(),
        "landmarks": if twin { x2c_sim::LANDMARK_NAMES.to_vec() } else { Vec::new() },
    });
    x2c_dataset::layout::write_json(&o.out.join(x2c_dataset::layout::MANIFEST), &manifest)?;
    Ok(())
}

/// One turn of the collector's loop: the supervisor's (a stage that failed for good ends the
/// collection), then whatever arrived, then a sleep on the tick stream (a tick every actuator
/// period) up to 20 ms.
fn pump(sup: &mut Supervisor, io: &mut Io) -> Result<()> {
    if let Outcome::StageExited {
        stage,
        how,
        last_err,
        ..
    } = sup.supervise(|_| true)
    {
        bail!("stage {} {how}: {last_err}", stage.as_str());
    }
    io.drain()?;
    io.ticks.wait(Duration::from_millis(20));
    Ok(())
}

/// Drives the robot to `target` and takes the first frame after it settled. `None`: stopped.
fn take(
    o: &CollectOptions,
    io: &mut Io,
    sup: &mut Supervisor,
    target: &[f32; NUM_CONTROLS],
    stop: &impl Fn() -> bool,
    report: &mut CollectReport,
) -> Result<Option<Outcome1>> {
    let settle_ns = o.settle_ms * 1_000_000;
    let extra_ns = o.extra_delay_ms * 1_000_000;
    'attempt: loop {
        let begun = Instant::now();
        let first_seq = io.seq;
        io.send(target)?;
        let mut sent = Instant::now();
        loop {
            if stop() {
                return Ok(None);
            }
            if sent.elapsed() >= RESEND {
                io.send(target)?;
                sent = Instant::now();
            }
            pump(sup, io)?;
            let Some(last) = io.latest_tick().copied() else {
                continue;
            };
            if last.estop() {
                report.estop_pauses += 1;
                tracing::warn!("e-stop latched: collection paused until it is reset");
                while io.latest_tick().is_some_and(|t| t.estop()) {
                    if stop() {
                        return Ok(None);
                    }
                    pump(sup, io)?;
                }
                tracing::info!("e-stop reset: collection goes on");
                continue 'attempt;
            }
            if begun.elapsed() > Duration::from_millis(o.sample_timeout_ms) {
                return Ok(Some(Outcome1::Unsettled));
            }
            // Settled: the command follows a vector of this attempt and has not changed for
            // `settle_ms` (the envelope is still slewing towards the target otherwise).
            let follows = last.stream_id == io.stream_id
                && last.source().is_some_and(|id| id.seq >= first_seq);
            let since = io.changed_ns;
            if !follows || last.t_ns < since + settle_ns {
                continue;
            }
            // The first frame exposed after the settle point and the extra delay.
            let after = since + settle_ns + extra_ns;
            let Some(frame) = io.recent_frames.iter().find(|f| f.capture_ns >= after) else {
                continue;
            };
            // Judge it only once the ticks up to its exposure are in.
            if last.t_ns < frame.capture_ns {
                continue;
            }
            let tick = io.tick_at(frame.capture_ns).copied();
            let Some(tick) = tick.filter(|t| t.command == last.command && io.changed_ns == since)
            else {
                return Ok(Some(Outcome1::Moving));
            };
            return Ok(Some(Outcome1::Kept {
                rgb: frame.rgb.clone(),
                size: (frame.width, frame.height),
                command: tick.command,
                tick: tick.tick,
                actuator_pid: tick.pid,
                capture_ns: frame.capture_ns,
            }));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coverage_bins_each_command_over_the_safety_range() {
        let lo = [0.0f32; NUM_CONTROLS];
        let hi = [1.0f32; NUM_CONTROLS];
        let mut a = [0.0f32; NUM_CONTROLS];
        let mut b = [0.0f32; NUM_CONTROLS];
        a[0] = 0.01;
        b[0] = 1.0; // the top edge goes in the last bin
        let h = coverage(&[a, b], &lo, &hi, 10);
        assert_eq!(h[0][0], 1);
        assert_eq!(h[0][9], 1);
        assert_eq!(h[1][0], 2);
    }

    #[test]
    fn a_torn_tail_is_cut_and_the_rest_kept() {
        let dir = std::env::temp_dir().join(format!("x2c-collect-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("p.jsonl");
        std::fs::write(&p, "{\"animation\":\"a\",\"sample\":0,\"outcome\":\"kept\",\"index\":0}\n{\"animation\":\"a\",\"sam").unwrap();
        let lines: Vec<ProgressLine> = read_lines(&p).unwrap();
        assert_eq!(lines.len(), 1);
        assert!(std::fs::read_to_string(&p).unwrap().ends_with("}\n"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
