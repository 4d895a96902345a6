//! `x2c dataset render`: animations -> sampled every `dt` -> rendered -> SSIM de-duplicated ->
//! (image, 30 controls, landmarks) records in the X2C layout, in parallel over all cores.
//!
//! Work is split by animation: each worker renders, de-duplicates and encodes (PNG, or with
//! `raw` the box sums a training run reads without decoding anything) whole
//! animations, and the main thread writes them in animation order, so the output is the same
//! for any number of workers. De-duplication compares each frame with the last kept frame of
//! its animation; the first frame of an animation is compared with the last kept frame of the
//! previous animation, so the chain runs across the whole sequence except that a dropped first
//! frame does not become the next frame's reference (the worker had to choose one without
//! waiting for the previous animation).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use anyhow::{bail, Context, Result};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use x2c_shared::schema::{names, NUM_CONTROLS};
use x2c_sim::generate::generate;
use x2c_sim::{Animation, Appearance, Look, Pt, Renderer, LANDMARK_NAMES};

use crate::layout::{split, write_json, Writer, MANIFEST, RAW_IMAGES, SPLIT};
use crate::ssim::{luma_centred, Dedup, Ssim};

/// Where the animations come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// Every `*.json` file of a folder, in name order.
    Folder(PathBuf),
    /// Generated animations (seeded) until this many frames are sampled.
    Random(usize),
}

#[derive(Debug, Clone)]
pub struct RenderOptions {
    pub source: Source,
    pub seed: u64,
    pub out: PathBuf,
    pub width: u32,
    pub height: u32,
    pub look: Look,
    /// Sampling interval, seconds (the paper: 0.05).
    pub dt_s: f64,
    pub threshold: f64,
    /// Worker threads (0 = all cores).
    pub jobs: usize,
    pub progress: bool,
    /// Instead of PNG files, every image shrunk to `raw` x `raw` box sums in one file
    /// (`images.raw`; see [`box_sums`]).
    pub raw: Option<u32>,
}

/// How a raw render stores its images (the manifest's `raw`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct RawImages {
    pub file: &'static str,
    pub width: u32,
    pub height: u32,
    /// Source pixels summed per output pixel: [columns, rows].
    pub box_px: [u32; 2],
    pub dtype: &'static str,
    pub layout: &'static str,
}

impl RawImages {
    /// The layout for `width` x `height` renders shrunk to `side` x `side`: whole-pixel boxes
    /// only, and sums that fit u16 (boxes of at most 257 pixels).
    pub fn new(width: u32, height: u32, side: u32) -> Result<RawImages> {
        if side == 0 || !width.is_multiple_of(side) || !height.is_multiple_of(side) {
            bail!("--raw {side}: the image ({width}x{height}) must be a whole multiple of it on both sides");
        }
        let (kx, ky) = (width / side, height / side);
        if (kx * ky) as u64 * 255 > u16::MAX as u64 {
            bail!(
                "--raw {side}: boxes of {kx}x{ky} pixels overflow u16 sums; choose a larger side"
            );
        }
        Ok(RawImages {
            file: RAW_IMAGES,
            width: side,
            height: side,
            box_px: [kx, ky],
            dtype: "u16le box sums",
            layout: "HWC",
        })
    }

    pub fn record_bytes(&self) -> usize {
        (self.width * self.height * 3 * 2) as usize
    }
}

/// `rgb` (packed RGB8, `w` pixels wide) shrunk by whole-pixel boxes of `kx` x `ky`: each
/// output value the exact sum of its box's bytes, u16 little-endian, rows of RGB. Why sums and
/// not means: the model's `area` resize of these boxes is the sum times 1/(kx*ky) in float32,
/// so the trainer gets the same tensor bit for bit as from the PNG (train/x2c_train/
/// preprocess.py sums the same way), at 1/32 of the bytes of the image and no PNG to encode
/// here or decode there.
pub fn box_sums(rgb: &[u8], w: usize, kx: usize, ky: usize, out: &mut Vec<u8>) {
    let h = rgb.len() / (3 * w);
    let (ow, oh) = (w / kx, h / ky);
    let mut row = vec![0u16; 3 * ow];
    out.clear();
    out.reserve(2 * 3 * ow * oh);
    for oy in 0..oh {
        row.fill(0);
        for y in oy * ky..(oy + 1) * ky {
            let line = &rgb[3 * w * y..3 * w * (y + 1)];
            for (x, px) in line.chunks_exact(3).enumerate().take(ow * kx) {
                let o = 3 * (x / kx);
                row[o] += px[0] as u16;
                row[o + 1] += px[1] as u16;
                row[o + 2] += px[2] as u16;
            }
        }
        for v in &row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

/// What a render run did.
#[derive(Debug, Clone, Serialize)]
pub struct RenderReport {
    pub animations: usize,
    pub sampled: usize,
    pub kept: usize,
    pub dropped: usize,
    pub train: usize,
    pub test: usize,
    pub seconds: f64,
    pub images_per_s: f64,
    pub sampled_per_s: f64,
    pub workers: usize,
}

#[derive(Serialize)]
struct Manifest<'a> {
    generator: &'static str,
    source: String,
    seed: u64,
    width: u32,
    height: u32,
    look: Look,
    appearance: Appearance,
    dt_s: f64,
    ssim_threshold: f64,
    sampled: usize,
    kept: usize,
    angle_unit: &'static str,
    file_name_includes_folder: bool,
    controls: Vec<&'static str>,
    landmarks: &'a [&'static str],
    #[serde(skip_serializing_if = "Option::is_none")]
    raw: Option<RawImages>,
}

/// One animation's worth of work: the animation and how many of its samples to use.
struct Job {
    anim: Animation,
    frames: usize,
}

struct Kept {
    /// PNG bytes, or the raw record.
    image: Vec<u8>,
    controls: [f32; NUM_CONTROLS],
    landmarks: Vec<Pt>,
}

struct Done {
    job: usize,
    kept: Vec<Kept>,
    /// Centred luma of the first and last kept frames (for the cross-animation check).
    first_luma: Vec<f32>,
    last_luma: Vec<f32>,
    sampled: usize,
}

fn load_jobs(o: &RenderOptions) -> Result<Vec<Job>> {
    let mut jobs = Vec::new();
    match &o.source {
        Source::Folder(dir) => {
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .with_context(|| format!("animations folder {}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "json"))
                .collect();
            files.sort();
            if files.is_empty() {
                bail!("animations folder {} holds no .json files", dir.display());
            }
            for f in files {
                let anim = Animation::load(&f)?;
                let frames = anim.sample_times(o.dt_s).count();
                jobs.push(Job { anim, frames });
            }
        }
        Source::Random(n) => {
            let mut total = 0;
            let mut k = 0;
            while total < *n {
                let anim = generate(o.seed, k);
                let frames = anim.sample_times(o.dt_s).count().min(n - total);
                total += frames;
                jobs.push(Job { anim, frames });
                k += 1;
            }
        }
    }
    Ok(jobs)
}

fn encode_png(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(rgb.len() / 4);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(rgb, w, h, image::ExtendedColorType::Rgb8)
        .context("encoding PNG")?;
    Ok(out)
}

fn work(
    o: &RenderOptions,
    raw: Option<RawImages>,
    job_idx: usize,
    job: &Job,
    bar: &ProgressBar,
) -> Result<Done> {
    let (w, h) = (o.width as usize, o.height as usize);
    let mut r = Renderer::new(o.width, o.height, Appearance::of(o.look))?;
    let mut dedup = Dedup::new(o.threshold, w, h);
    let mut rgb = vec![0u8; 3 * w * h];
    let mut luma = Vec::with_capacity(w * h);
    let mut kept = Vec::new();
    let mut first_luma = Vec::new();
    for t in job.anim.sample_times(o.dt_s).take(job.frames) {
        let c = job.anim.sample(t);
        let lm = r.render(&c).to_vec();
        r.write_rgb(&mut rgb, 3 * w);
        luma_centred(&rgb, &mut luma);
        let (_, keep) = dedup.offer(&luma)?;
        if keep {
            if kept.is_empty() {
                first_luma = luma.clone();
            }
            let image = match raw {
                Some(r) => {
                    let mut b = Vec::new();
                    box_sums(&rgb, w, r.box_px[0] as usize, r.box_px[1] as usize, &mut b);
                    b
                }
                None => encode_png(&rgb, o.width, o.height)?,
            };
            kept.push(Kept {
                image,
                controls: c,
                landmarks: lm,
            });
        }
        bar.inc(1);
    }
    let last_luma = dedup.reference().map(<[f32]>::to_vec).unwrap_or_default();
    Ok(Done {
        job: job_idx,
        kept,
        first_luma,
        last_luma,
        sampled: job.frames,
    })
}

/// Renders a dataset; see the module docs.
pub fn render(o: &RenderOptions) -> Result<RenderReport> {
    let raw = check(o)?;
    let started = std::time::Instant::now();
    let jobs = load_jobs(o)?;
    let total: usize = jobs.iter().map(|j| j.frames).sum();
    let mut writer = if raw.is_some() {
        Writer::create_raw(&o.out)?
    } else {
        Writer::create(&o.out)?
    };
    let workers = match o.jobs {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
    .min(jobs.len().max(1));
    let bar = progress_bar(o.progress, total);
    let work = Work {
        o,
        raw,
        jobs: &jobs,
        bar: &bar,
    };
    let sampled = work.run(workers, &mut writer)?;
    bar.finish_and_clear();
    let kept = writer.finish()?;
    let sp = split(kept, o.seed, 0.2);
    write_json(&o.out.join(SPLIT), &sp)?;
    write_json(&o.out.join(MANIFEST), &Manifest::of(o, raw, sampled, kept))?;
    let seconds = started.elapsed().as_secs_f64();
    Ok(RenderReport {
        animations: jobs.len(),
        sampled,
        kept,
        dropped: sampled - kept,
        train: sp.train.len(),
        test: sp.test.len(),
        seconds,
        images_per_s: kept as f64 / seconds,
        sampled_per_s: sampled as f64 / seconds,
        workers,
    })
}

/// Refuses options no render can use before anything is written; returns the raw layout
/// when `raw` is set.
fn check(o: &RenderOptions) -> Result<Option<RawImages>> {
    if !(o.dt_s > 0.0 && o.dt_s.is_finite()) {
        bail!("--dt must be a positive number of seconds, got {}", o.dt_s);
    }
    if !(0.0..=1.0).contains(&o.threshold) {
        bail!("--threshold must lie in 0..=1, got {}", o.threshold);
    }
    o.raw
        .map(|side| RawImages::new(o.width, o.height, side))
        .transpose()
}

/// A progress bar over `total` frames, or a hidden one without `progress`.
fn progress_bar(progress: bool, total: usize) -> ProgressBar {
    let bar = if progress {
        ProgressBar::new(total as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// What the workers share: the options, the jobs and the progress bar.
struct Work<'a> {
    o: &'a RenderOptions,
    raw: Option<RawImages>,
    jobs: &'a [Job],
    bar: &'a ProgressBar,
}

impl Work<'_> {
    /// Renders every job on `workers` threads and writes the results to `writer` in
    /// animation order; returns the number of frames sampled.
    fn run(&self, workers: usize, writer: &mut Writer) -> Result<usize> {
        let next = AtomicUsize::new(0);
        let (tx, rx) = mpsc::sync_channel::<Result<Done>>(2 * workers);
        let mut order = InOrder::new(self.o);
        std::thread::scope(|s| -> Result<()> {
            for _ in 0..workers {
                let tx = tx.clone();
                let next = &next;
                s.spawn(move || self.worker(next, tx));
            }
            drop(tx);
            // Write in animation order as results arrive.
            for r in rx.iter() {
                order.accept(r?, writer)?;
            }
            if order.want != self.jobs.len() {
                bail!(
                    "render stopped after {} of {} animations",
                    order.want,
                    self.jobs.len()
                );
            }
            Ok(())
        })?;
        Ok(order.sampled)
    }

    /// One worker: takes the next job until none is left or the run is failing.
    fn worker(&self, next: &AtomicUsize, tx: mpsc::SyncSender<Result<Done>>) {
        loop {
            let j = next.fetch_add(1, Ordering::Relaxed);
            let Some(job) = self.jobs.get(j) else { break };
            let r = work(self.o, self.raw, j, job, self.bar);
            let failed = r.is_err();
            if tx.send(r).is_err() || failed {
                // Stop handing out work: the run is failing.
                next.store(self.jobs.len(), Ordering::Relaxed);
                break;
            }
        }
    }
}

/// The writer's side of the run: results arrive in any order and are written in animation
/// order, each animation's first kept frame dropped when it repeats the last frame written.
struct InOrder {
    threshold: f64,
    width: usize,
    height: usize,
    /// Results that arrived before the animations ahead of them.
    pending: BTreeMap<usize, Done>,
    /// The next animation to write.
    want: usize,
    /// Centred luma of the last frame written.
    prev_last: Option<Vec<f32>>,
    ssim: Ssim,
    sampled: usize,
}

impl InOrder {
    fn new(o: &RenderOptions) -> InOrder {
        InOrder {
            threshold: o.threshold,
            width: o.width as usize,
            height: o.height as usize,
            pending: BTreeMap::new(),
            want: 0,
            prev_last: None,
            ssim: Ssim::new(),
            sampled: 0,
        }
    }

    /// Takes one animation's result and writes every result that is now next in order.
    fn accept(&mut self, d: Done, writer: &mut Writer) -> Result<()> {
        self.pending.insert(d.job, d);
        while let Some(d) = self.pending.remove(&self.want) {
            self.sampled += d.sampled;
            let mut skip_first = false;
            if let (Some(prev), false) = (&self.prev_last, d.kept.is_empty()) {
                skip_first = self
                    .ssim
                    .luma(prev, &d.first_luma, self.width, self.height)?
                    > self.threshold;
            }
            for k in d.kept.iter().skip(skip_first as usize) {
                writer.push(&k.image, &k.controls, &k.landmarks)?;
            }
            if d.kept.len() > skip_first as usize {
                self.prev_last = Some(d.last_luma);
            }
            self.want += 1;
        }
        Ok(())
    }
}

impl Manifest<'static> {
    /// The manifest of a finished run.
    fn of(o: &RenderOptions, raw: Option<RawImages>, sampled: usize, kept: usize) -> Self {
        Manifest {
            generator: "x2c dataset render",
            source: match &o.source {
                Source::Folder(d) => format!("animations {}", d.display()),
                Source::Random(n) => format!("random {n}"),
            },
            seed: o.seed,
            width: o.width,
            height: o.height,
            look: o.look,
            appearance: Appearance::of(o.look),
            dt_s: o.dt_s,
            ssim_threshold: o.threshold,
            sampled,
            kept,
            angle_unit: "rad",
            file_name_includes_folder: true,
            controls: names().collect(),
            landmarks: &LANDMARK_NAMES,
            raw,
        }
    }
}

/// Renders one pose to PNG bytes (used by `bench` and tests).
pub fn render_png(c: &[f32; NUM_CONTROLS], w: u32, h: u32, look: Look) -> Result<Vec<u8>> {
    let mut r = Renderer::new(w, h, Appearance::of(look))?;
    r.render(c);
    encode_png(&r.rgb(), w, h)
}

/// Reads an image file as packed RGB8.
pub fn read_rgb(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    let img = image::open(path)
        .with_context(|| format!("cannot read image {}", path.display()))?
        .into_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok((img.into_raw(), w, h))
}
