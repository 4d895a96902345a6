//! x2c-dataset: the X2C dataset tool chain on the virtual face - sample animations, render and
//! SSIM-de-duplicate (image, 30 controls) pairs in the public X2C layout, read datasets
//! (including the real release), split, describe and show them.
//!
//! `x2c dataset ...` is [`DatasetCmd`] + [`run`]; the library modules hold the logic.

pub mod bench;
pub mod canvas;
pub mod layout;
pub mod make;
pub mod ssim;
pub mod stats;

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use x2c_shared::schema::controls;
use x2c_sim::{Animation, Look};

use crate::layout::{AngleUnit, Dataset};
use crate::make::{RenderOptions, Source};

fn parse_look(s: &str) -> Result<Look, String> {
    match s {
        "robot" => Ok(Look::Robot),
        "human" => Ok(Look::Human),
        _ => Err(format!("look {s:?} is not \"robot\" or \"human\"")),
    }
}

#[derive(Debug, clap::Subcommand)]
pub enum DatasetCmd {
    /// Print an animation's 30 controls every DT seconds, one JSON object per line.
    Sample {
        anim: PathBuf,
        #[arg(long, default_value_t = 0.05)]
        dt: f64,
    },
    /// Print the mean SSIM (scikit-image's Gaussian variant, on luma) of two images.
    Ssim { a: PathBuf, b: PathBuf },
    /// Render a dataset: animations -> frames every DT s -> SSIM de-duplication -> X2C layout.
    Render {
        /// A folder of animation JSON files (name order).
        #[arg(long, conflicts_with = "random", required_unless_present = "random")]
        animations: Option<PathBuf>,
        /// Generated animations: this many frames sampled (before de-duplication).
        #[arg(long)]
        random: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Image side, pixels (square unless --height is given).
        #[arg(long, default_value_t = 512)]
        size: u32,
        #[arg(long)]
        height: Option<u32>,
        #[arg(long, default_value = "robot", value_parser = parse_look)]
        look: Look,
        #[arg(long, default_value_t = 0.05)]
        dt: f64,
        /// Drop a frame whose SSIM with the last kept frame exceeds this.
        #[arg(long, default_value_t = ssim::DEFAULT_THRESHOLD)]
        threshold: f64,
        /// Worker threads (0 = all cores).
        #[arg(long, default_value_t = 0)]
        jobs: usize,
        /// For training only: instead of PNG files, every image shrunk to N x N as exact box
        /// sums in one file, `images.raw` (what `x2c_train` reads without decoding; 24 KB an
        /// image at 64 px). N must divide the image's size.
        #[arg(long, value_name = "N")]
        raw: Option<u32>,
    },
    /// Per-control mean, std, max, min, neutral (paper Table 3) and a distribution chart.
    Stats {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
        /// Where the chart goes (default DIR/stats.png).
        #[arg(long)]
        png: Option<PathBuf>,
        /// Unit of the angle controls in metadata.jsonl (the real release may use degrees).
        #[arg(long, value_enum, default_value = "radians")]
        angles: AngleUnit,
    },
    /// A PNG of image IDX beside its 30 controls as bars with neutral markers.
    Show {
        dir: PathBuf,
        idx: usize,
        /// Default `DIR/show_<IDX>.png`.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "radians")]
        angles: AngleUnit,
    },
    /// Renderer frames/s (one core), SSIM ms per 512x512 pair, dataset images/s (all cores).
    Bench {
        #[arg(long, default_value_t = 600)]
        frames: usize,
        #[arg(long, default_value_t = 1200)]
        dataset_frames: usize,
        #[arg(long)]
        json: bool,
    },
}

/// Runs one `x2c dataset` command.
pub fn run(cmd: DatasetCmd) -> Result<()> {
    match cmd {
        DatasetCmd::Sample { anim, dt } => sample(&anim, dt),
        DatasetCmd::Ssim { a, b } => ssim(&a, &b),
        DatasetCmd::Render {
            animations,
            random,
            seed,
            out,
            size,
            height,
            look,
            dt,
            threshold,
            jobs,
            raw,
        } => render(&RenderOptions {
            source: source(animations, random)?,
            seed,
            out,
            width: size,
            height: height.unwrap_or(size),
            look,
            dt_s: dt,
            threshold,
            jobs,
            progress: true,
            raw,
        }),
        DatasetCmd::Stats {
            dir,
            json,
            png,
            angles,
        } => stats(&dir, json, png, angles),
        DatasetCmd::Show {
            dir,
            idx,
            out,
            angles,
        } => show(&dir, idx, out, angles),
        DatasetCmd::Bench {
            frames,
            dataset_frames,
            json,
        } => bench(frames, dataset_frames, json),
    }
}

/// `sample`: the animation's controls every `dt_s` seconds as JSON lines, in the shortest
/// text that reads back as the same f32 (what the Python side prints).
fn sample(anim: &Path, dt_s: f64) -> Result<()> {
    if !(dt_s > 0.0 && dt_s.is_finite()) {
        bail!("--dt must be a positive number of seconds, got {dt_s}");
    }
    let a = Animation::load(anim)?;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for t in a.sample_times(dt_s) {
        let v = a.sample(t);
        let mut ctl = serde_json::Map::new();
        for c in controls() {
            // Shortest f32 text (0.46, not 0.46000000834465027).
            let x: f64 = v[c.index].to_string().parse()?;
            ctl.insert(c.name.to_string(), serde_json::json!(x));
        }
        let t = (t * 1e9).round() / 1e9;
        writeln!(
            out,
            "{{\"t\": {}, \"controls\": {}}}",
            serde_json::json!(t),
            serde_json::Value::Object(ctl)
        )?;
    }
    Ok(())
}

/// `ssim`: the mean SSIM of two images of the same size.
fn ssim(a: &Path, b: &Path) -> Result<()> {
    let (pa, wa, ha) = make::read_rgb(a)?;
    let (pb, wb, hb) = make::read_rgb(b)?;
    if (wa, ha) != (wb, hb) {
        bail!(
            "{} is {wa}x{ha} but {} is {wb}x{hb}",
            a.display(),
            b.display()
        );
    }
    let s = ssim::Ssim::new().rgb(&pa, &pb, wa, ha)?;
    writeln!(std::io::stdout().lock(), "{s:.6}")?;
    Ok(())
}

/// Where `render` takes its animations from: --animations DIR or --random N.
fn source(animations: Option<PathBuf>, random: Option<usize>) -> Result<Source> {
    Ok(match (animations, random) {
        (Some(d), _) => Source::Folder(d),
        (None, Some(n)) => Source::Random(n),
        (None, None) => bail!("give --animations DIR or --random N"),
    })
}

/// `render`: renders the dataset, then prints what the run did as a line and as JSON.
fn render(o: &RenderOptions) -> Result<()> {
    let rep = make::render(o)?;
    writeln!(std::io::stdout().lock(),
        "{}: {} animations, {} frames sampled, {} kept, {} dropped as duplicates (SSIM > {}); train {} / test {}; {:.1} images/s on {} workers",
        o.out.display(),
        rep.animations,
        rep.sampled,
        rep.kept,
        rep.dropped,
        o.threshold,
        rep.train,
        rep.test,
        rep.images_per_s,
        rep.workers
    )?;
    writeln!(std::io::stdout().lock(), "{}", serde_json::to_string(&rep)?)?;
    Ok(())
}

/// `stats`: the per-control table (or JSON) and the distribution chart (default DIR/stats.png).
fn stats(dir: &Path, json: bool, png: Option<PathBuf>, angles: AngleUnit) -> Result<()> {
    let d = Dataset::open(dir, angles)?;
    if d.is_empty() {
        bail!("{} holds no records", dir.display());
    }
    let s = stats::compute(&d.controls);
    let png = png.unwrap_or_else(|| dir.join("stats.png"));
    stats::distribution_chart(&d.controls, &s, &png)?;
    if json {
        writeln!(std::io::stdout().lock(), "{}", serde_json::to_string(&s)?)?;
    } else {
        write!(std::io::stdout().lock(), "{}", stats::table(&s))?;
        writeln!(std::io::stdout().lock(), "chart: {}", png.display())?;
    }
    Ok(())
}

/// `show`: record `idx` as a chart (default DIR/show_<IDX>.png); prints where it went.
fn show(dir: &Path, idx: usize, out: Option<PathBuf>, angles: AngleUnit) -> Result<()> {
    let d = Dataset::open(dir, angles)?;
    let path = d.image_path(idx)?;
    let (rgb, w, h) = make::read_rgb(&path)?;
    let out = out.unwrap_or_else(|| dir.join(format!("show_{idx}.png")));
    let title = format!("#{idx} {}", d.files[idx].replace('_', "-"));
    stats::show_chart(&rgb, w, h, &d.controls[idx], &title, &out)
        .with_context(|| format!("showing {}", path.display()))?;
    writeln!(std::io::stdout().lock(), "{}", out.display())?;
    Ok(())
}

/// `bench`: renderer, SSIM and dataset throughput as lines (and as JSON with `json`).
fn bench(frames: usize, dataset_frames: usize, json: bool) -> Result<()> {
    let r = bench::run(frames, dataset_frames, !json)?;
    writeln!(
        std::io::stdout().lock(),
        "renderer 512x512, one core: robot {:.0} frames/s (p50 {:.2} ms), human {:.0} frames/s",
        r.render_fps_robot,
        r.render_ms_p50_robot,
        r.render_fps_human
    )?;
    writeln!(
        std::io::stdout().lock(),
        "SSIM 512x512 pair: {:.2} ms (luma given), {:.2} ms (from RGB)",
        r.ssim_ms,
        r.ssim_rgb_ms
    )?;
    writeln!(std::io::stdout().lock(),
        "dataset render: {} sampled -> {} kept, {:.1} images/s ({:.1} sampled frames/s) on {} workers",
        r.dataset_sampled,
        r.dataset_kept,
        r.dataset_images_per_s,
        r.dataset_sampled_per_s,
        r.dataset_workers
    )?;
    if json {
        writeln!(std::io::stdout().lock(), "{}", serde_json::to_string(&r)?)?;
    }
    Ok(())
}
