//! `x2c demo`: the embedded default pipeline - synthetic source -> warp passthrough -> the
//! model the repository ships (embedded in this binary) -> the actuator's JSONL sink, in
//! lossless mode, with no camera, robot or download. It ends with a summary; `--json` makes
//! the last printed line one JSON object.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use x2c_shared::config::runtime_dir;
use x2c_shared::msg::{Stage, StageState};
use x2c_shared::stats::percentile_sorted;

use crate::cleanup::{shm_usage, ShmUsage};
use crate::supervisor::{install_signal_handlers, Outcome, Supervisor};

/// The shipped default mapping model (see models/README.md).
pub const DEFAULT_MODEL: &[u8] = x2c_shared::default_model::BYTES;
pub const DEFAULT_MODEL_NAME: &str = x2c_shared::default_model::NAME;

#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub pipeline: String,
    pub frames: u64,
    pub fps: f64,
    pub width: u32,
    pub height: u32,
    pub mode: String,
    /// Use this model instead of the embedded default.
    pub model: Option<PathBuf>,
    /// Also record the side-by-side video (`x2c record`) into this file.
    pub video: Option<PathBuf>,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            pipeline: "demo".into(),
            frames: 150,
            fps: 30.0,
            width: 512,
            height: 512,
            mode: "lossless".into(),
            model: None,
            video: None,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    pub pid: u32,
    pub frames_in: u64,
    pub frames_out: u64,
    pub dropped: u64,
    pub undelivered: u64,
    pub compute_ms_p50: f64,
    pub rss_bytes: u64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Percentiles {
    fn of_us(mut v: Vec<u64>) -> Percentiles {
        if v.is_empty() {
            return Percentiles {
                p50: 0.0,
                p99: 0.0,
                max: 0.0,
            };
        }
        v.sort_unstable();
        let ms = |x: u64| x as f64 / 1000.0;
        Percentiles {
            p50: ms(percentile_sorted(&v, 50.0)),
            p99: ms(percentile_sorted(&v, 99.0)),
            max: ms(*v.last().expect("non-empty")),
        }
    }
}

/// One percentile set per hop of the pipeline.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Hops {
    pub capture_warp: Percentiles,
    pub warp_regress: Percentiles,
    pub regress_actuate: Percentiles,
}

#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    pub pipeline: String,
    pub mode: String,
    pub model_id: String,
    pub model_trained: bool,
    pub note: String,
    pub stages: BTreeMap<String, StageReport>,
    pub frames_captured: u64,
    /// Control vectors the actuator received.
    pub controls_actuated: u64,
    pub lost: u64,
    pub duplicates: u64,
    pub in_order: bool,
    /// Capture to the actuator's receipt.
    pub latency_ms: Percentiles,
    /// `latency_ms` minus the stages' own compute: transport and waiting.
    pub overhead_ms: Percentiles,
    /// The overhead hop by hop (the next stage's receipt minus the previous stage's done).
    pub overhead_hops_ms: Hops,
    /// How late the actuator's ticks woke after their deadlines (one sample per vector).
    pub tick_late_ms: Percentiles,
    pub shm: ShmUsage,
    pub actuate_log: PathBuf,
    pub wall_s: f64,
    /// Actuated (and predicted) controls vs the performer's ground truth, from the actuator's
    /// log (`x2c_eval::closed_loop`); null without ground truth.
    pub closed_loop: Option<x2c_eval::closed_loop::ClosedLoop>,
    /// With `--video`: the recorder's report (`x2c record --json`), and the `jsonl:` link's
    /// output (every tick the robot would have got), which the video's twin panel shows.
    pub video: Option<serde_json::Value>,
    pub ticks_log: Option<PathBuf>,
}

/// `x2c record` as a child of the demo.
struct Recorder {
    child: std::process::Child,
    lines: std::io::Lines<std::io::BufReader<std::process::ChildStdout>>,
}

impl Recorder {
    /// Starts it and waits for its first line: it is subscribed to every channel then.
    fn start(pipeline: &str, out: &Path, fps: f64) -> Result<Recorder> {
        use std::io::BufRead;
        let exe = std::env::current_exe().context("locating the x2c executable")?;
        let mut child = std::process::Command::new(exe)
            .args([
                "record",
                "--pipeline",
                pipeline,
                "--json",
                "--until-stale-ms",
                "600",
            ])
            .arg("--fps")
            .arg(format!("{}", if fps > 0.0 { fps } else { 30.0 }))
            .arg("--out")
            .arg(out)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .context("starting x2c record")?;
        let stdout = child.stdout.take().context("x2c record has no stdout")?;
        let mut lines = std::io::BufReader::new(stdout).lines();
        match lines.next() {
            Some(Ok(l)) if l.contains("\"recording\"") => Ok(Recorder { child, lines }),
            _ => {
                let status = child.wait().ok();
                bail!("x2c record did not start ({status:?}; its error is above)")
            }
        }
    }

    /// Waits up to `limit` for it to end by itself (the input stale), else stops it; returns
    /// its JSON report.
    fn finish(mut self, limit: Duration) -> Result<serde_json::Value> {
        let pid = self.child.id();
        if !crate::procs::wait_gone(pid, limit).unwrap_or(false) {
            // SAFETY: plain kill(2) of our own child, not yet reaped.
            unsafe { libc::kill(pid as i32, libc::SIGTERM) };
        }
        let last = self.lines.by_ref().map_while(Result::ok).last();
        let status = self.child.wait().context("waiting for x2c record")?;
        if !status.success() {
            bail!("x2c record {status}");
        }
        let last = last.context("x2c record printed no report")?;
        serde_json::from_str(&last).with_context(|| format!("x2c record's report: {last}"))
    }
}

/// Writes the demo's config (and the embedded model) into the pipeline's runtime directory.
pub fn write_demo_config(o: &DemoOptions) -> Result<PathBuf> {
    let dir = runtime_dir(&o.pipeline);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let model = match &o.model {
        Some(m) => std::fs::canonicalize(m).unwrap_or_else(|_| m.clone()),
        None => {
            let p = dir.join(DEFAULT_MODEL_NAME);
            std::fs::write(&p, DEFAULT_MODEL)
                .with_context(|| format!("writing {}", p.display()))?;
            p
        }
    };
    let text = format!(
        "# written by `x2c demo`\n[pipeline]\nname = \"{}\"\nmode = \"{}\"\n\n[capture]\nsource = \"performer\"\nlook = \"robot\"\nfps = {}\nwidth = {}\nheight = {}\nframes = {}\n\n[warp]\nmode = \"passthrough\"\n\n[regress]\nmodel = {:?}\n\n[actuate]\nsink = \"jsonl\"\nlog = {:?}\n",
        o.pipeline, o.mode, o.fps, o.width, o.height, o.frames, model.display().to_string(), dir.join("actuate.jsonl").display().to_string()
    );
    let text = if o.video.is_some() {
        // Every tick the robot would get, to hold the video's twin against.
        format!(
            "{text}link = {:?}\n",
            format!("jsonl:{}", dir.join("ticks.jsonl").display())
        )
    } else {
        text
    };
    let path = dir.join("demo.toml");
    std::fs::write(&path, text)?;
    Ok(path)
}

/// What the actuator's log says about delivery.
#[derive(Debug, Default)]
pub struct LogSummary {
    pub received: u64,
    pub duplicates: u64,
    pub in_order: bool,
    pub seqs: Vec<u64>,
    pub streams: Vec<u64>,
    pub latency_us: Vec<u64>,
    pub overhead_us: Vec<u64>,
    /// Per hop (capture->warp, warp->regress, regress->actuate), one entry per vector.
    pub hops_us: [Vec<u64>; 3],
    pub tick_late_us: Vec<u64>,
    pub model_ids: Vec<String>,
}

pub fn read_actuate_log(path: &Path) -> Result<LogSummary> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut s = LogSummary {
        in_order: true,
        ..Default::default()
    };
    let mut seen = std::collections::HashSet::new();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("bad line in {}", path.display()))?;
        let Some(seq) = v.get("seq").and_then(|x| x.as_u64()) else {
            continue;
        };
        let stream = v["stream_id"].as_u64().unwrap_or(0);
        if !seen.insert((stream, seq)) {
            s.duplicates += 1;
        }
        if s.seqs.last().is_some_and(|&last| seq <= last) && s.streams.last() == Some(&stream) {
            s.in_order = false;
        }
        s.received += 1;
        s.seqs.push(seq);
        s.streams.push(stream);
        s.latency_us.push(v["latency_us"].as_u64().unwrap_or(0));
        s.overhead_us.push(v["overhead_us"].as_u64().unwrap_or(0));
        s.tick_late_us.push(v["tick_late_us"].as_u64().unwrap_or(0));
        if let Some(h) = v["hops_us"].as_array() {
            for (k, x) in h.iter().take(3).enumerate() {
                s.hops_us[k].push(x.as_u64().unwrap_or(0));
            }
        }
        if let Some(m) = v["model_id"].as_str() {
            if s.model_ids.last().map(String::as_str) != Some(m) {
                s.model_ids.push(m.to_string());
            }
        }
    }
    Ok(s)
}

pub fn run(o: &DemoOptions) -> Result<DemoReport> {
    install_signal_handlers();
    let started = Instant::now();
    let config = write_demo_config(o)?;
    // The recorder subscribes before any stage starts, so it sees the first frame.
    let mut recorder = match &o.video {
        Some(out) => Some(Recorder::start(&o.pipeline, out, o.fps)?),
        None => None,
    };
    let mut sup = Supervisor::start(&config, true)?;
    let log_path = sup.config.actuate_log();
    let limit = Duration::from_secs_f64(
        60.0 + if o.fps > 0.0 {
            3.0 * o.frames as f64 / o.fps
        } else {
            o.frames as f64
        },
    );
    let outcome = sup.supervise(|s| {
        started.elapsed() > limit
            || s.telemetry(Stage::Actuate)
                .is_some_and(|t| t.state() == StageState::Finished)
    });
    // One more telemetry round so the counters are final: every running stage publishes again
    // (4 Hz) after this point.
    let mark_ns = x2c_shared::time::monotonic_ns();
    sup.wait_for(Duration::from_secs(2), |s| {
        Stage::ALL.iter().all(|&st| {
            s.pid(st).is_none() || s.telemetry(st).is_some_and(|t| t.published_ns > mark_ns)
        })
    });
    let mut stages = BTreeMap::new();
    for st in Stage::ALL {
        let t = sup.telemetry(st);
        stages.insert(
            st.as_str().to_string(),
            StageReport {
                pid: sup.pid(st).unwrap_or(0),
                frames_in: t.map(|t| t.frames_in).unwrap_or(0),
                frames_out: t.map(|t| t.frames_out).unwrap_or(0),
                dropped: t.map(|t| t.dropped).unwrap_or(0),
                undelivered: t.map(|t| t.undelivered).unwrap_or(0),
                compute_ms_p50: t.map(|t| t.compute.p50 as f64 / 1000.0).unwrap_or(0.0),
                rss_bytes: sup
                    .pid(st)
                    .map(x2c_shared::runtime::rss_of_pid)
                    .unwrap_or(0),
            },
        );
    }
    // The video ends once the input has been stale a while (the robot easing to neutral).
    let video = match recorder.take() {
        Some(r) => Some(r.finish(Duration::from_secs(30))?),
        None => None,
    };
    let shm = shm_usage(&o.pipeline);
    let model_path = sup.config.regress.model.clone();
    sup.stop();
    match outcome {
        Outcome::Done => {}
        Outcome::Signal => bail!("interrupted"),
        Outcome::StageExited {
            stage,
            pid,
            how,
            last_err,
            ..
        } => {
            bail!("stage {} (pid {pid}) {how}: {last_err}", stage.as_str())
        }
    }
    if started.elapsed() > limit {
        bail!("the demo did not finish within {limit:?}");
    }
    let log = read_actuate_log(&log_path)?;
    let frames_captured = stages["capture"].frames_out;
    let controls_actuated = stages["actuate"].frames_in;
    let contract = x2c_model::read_contract(&model_path)?;
    let (model_id, trained) = (contract.model_id, contract.trained);
    Ok(DemoReport {
        pipeline: o.pipeline.clone(),
        mode: o.mode.clone(),
        note: if trained {
            "trained model".into()
        } else {
            "UNTRAINED model weights: the control values carry no meaning and no accuracy is reported".into()
        },
        model_id,
        model_trained: trained,
        stages,
        frames_captured,
        controls_actuated,
        lost: frames_captured.saturating_sub(log.received - log.duplicates),
        duplicates: log.duplicates,
        in_order: log.in_order,
        latency_ms: Percentiles::of_us(log.latency_us),
        overhead_ms: Percentiles::of_us(log.overhead_us),
        tick_late_ms: Percentiles::of_us(log.tick_late_us),
        overhead_hops_ms: {
            let [a, b, c] = log.hops_us;
            Hops {
                capture_warp: Percentiles::of_us(a),
                warp_regress: Percentiles::of_us(b),
                regress_actuate: Percentiles::of_us(c),
            }
        },
        shm,
        closed_loop: x2c_eval::closed_loop::from_actuate_log(&log_path)?,
        ticks_log: video
            .is_some()
            .then(|| runtime_dir(&o.pipeline).join("ticks.jsonl")),
        video,
        actuate_log: log_path,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

pub fn print_human(r: &DemoReport) {
    println!(
        "x2c demo: pipeline `{}`, {} mode, model {} ({})",
        r.pipeline,
        r.mode,
        r.model_id,
        if r.model_trained {
            "trained"
        } else {
            "UNTRAINED weights"
        }
    );
    println!(
        "{:<8} {:>7} {:>8} {:>8} {:>7} {:>11} {:>9}",
        "stage", "pid", "in", "out", "dropped", "compute_ms", "rss_MB"
    );
    for st in Stage::ALL {
        let s = &r.stages[st.as_str()];
        println!(
            "{:<8} {:>7} {:>8} {:>8} {:>7} {:>11.3} {:>9.1}",
            st.as_str(),
            s.pid,
            s.frames_in,
            s.frames_out,
            s.dropped,
            s.compute_ms_p50,
            s.rss_bytes as f64 / 1e6
        );
    }
    println!(
        "captured {} frames, actuator received {} control vectors, lost {}, duplicates {}, in order: {}",
        r.frames_captured, r.controls_actuated, r.lost, r.duplicates, r.in_order
    );
    println!(
        "latency capture->actuate ms: p50 {:.3} p99 {:.3} max {:.3}",
        r.latency_ms.p50, r.latency_ms.p99, r.latency_ms.max
    );
    println!(
        "pipeline overhead ms (latency minus stage compute): p50 {:.3} p99 {:.3} max {:.3}",
        r.overhead_ms.p50, r.overhead_ms.p99, r.overhead_ms.max
    );
    for (name, h) in [
        ("capture->warp", &r.overhead_hops_ms.capture_warp),
        ("warp->regress", &r.overhead_hops_ms.warp_regress),
        ("regress->actuate", &r.overhead_hops_ms.regress_actuate),
    ] {
        println!(
            "  hop {name:<17} ms: p50 {:.3} p99 {:.3} max {:.3}",
            h.p50, h.p99, h.max
        );
    }
    println!(
        "actuator tick lateness ms: p50 {:.3} p99 {:.3} max {:.3}",
        r.tick_late_ms.p50, r.tick_late_ms.p99, r.tick_late_ms.max
    );
    println!(
        "shared memory: {} objects, {:.1} MB mapped; actuator log {}",
        r.shm.files,
        r.shm.mapped_bytes as f64 / 1e6,
        r.actuate_log.display()
    );
    if let Some(cl) = &r.closed_loop {
        x2c_eval::closed_loop::print_summary(cl);
    }
    println!("note: {}", r.note);
}
