//! `x2c dataset bench`: renderer frames/s on one core, SSIM time per pair, and dataset render
//! throughput on all cores. Release builds only give meaningful numbers.

use std::time::Instant;

use anyhow::Result;
use serde::Serialize;
use x2c_sim::generate::generate;
use x2c_sim::{Appearance, Look, Renderer};

use crate::make::{render, RenderOptions, Source};
use crate::ssim::{luma_centred, Ssim};

#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub width: u32,
    pub height: u32,
    /// Frames/s of render + RGB copy, one thread, per look.
    pub render_fps_robot: f64,
    pub render_fps_human: f64,
    pub render_ms_p50_robot: f64,
    /// Milliseconds per SSIM of two luma images (what de-duplication runs).
    pub ssim_ms: f64,
    /// Including the two RGB -> luma conversions.
    pub ssim_rgb_ms: f64,
    pub dataset_sampled: usize,
    pub dataset_kept: usize,
    pub dataset_images_per_s: f64,
    pub dataset_sampled_per_s: f64,
    pub dataset_workers: usize,
}

fn render_fps(look: Look, w: u32, h: u32, frames: usize) -> Result<(f64, f64)> {
    let mut r = Renderer::new(w, h, Appearance::of(look))?;
    let mut buf = vec![0u8; 3 * w as usize * h as usize];
    let anim = generate(1, 3);
    let dur = anim.duration_s;
    let mut times = Vec::with_capacity(frames);
    let t0 = Instant::now();
    for i in 0..frames {
        let s = Instant::now();
        let c = anim.sample(dur * i as f64 / frames as f64);
        r.render(&c);
        r.write_rgb(&mut buf, 3 * w as usize);
        times.push(s.elapsed().as_secs_f64() * 1e3);
    }
    let fps = frames as f64 / t0.elapsed().as_secs_f64();
    times.sort_by(f64::total_cmp);
    Ok((fps, times[times.len() / 2]))
}

/// Runs the three benchmarks; `frames` sets the renderer run, `dataset_frames` the render run.
pub fn run(frames: usize, dataset_frames: usize, progress: bool) -> Result<BenchReport> {
    let (w, h) = (512u32, 512u32);
    let frames = frames.max(10);
    let (fps_robot, p50_robot) = render_fps(Look::Robot, w, h, frames)?;
    let (fps_human, _) = render_fps(Look::Human, w, h, frames)?;

    // SSIM on a realistic pair: two faces 0.05 s apart in a generated animation.
    let anim = generate(1, 3);
    let mut r = Renderer::new(w, h, Appearance::robot())?;
    r.render(&anim.sample(1.0));
    let a = r.rgb();
    r.render(&anim.sample(1.05));
    let b = r.rgb();
    let (mut la, mut lb) = (Vec::new(), Vec::new());
    luma_centred(&a, &mut la);
    luma_centred(&b, &mut lb);
    let mut s = Ssim::new();
    s.luma(&la, &lb, w as usize, h as usize)?;
    let reps = 200;
    let t0 = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(s.luma(&la, &lb, w as usize, h as usize)?);
    }
    let ssim_ms = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;
    let t0 = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(s.rgb(&a, &b, w as usize, h as usize)?);
    }
    let ssim_rgb_ms = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;

    let out = std::env::temp_dir().join(format!("x2c-dataset-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let rep = render(&RenderOptions {
        source: Source::Random(dataset_frames),
        seed: 1,
        out: out.clone(),
        width: w,
        height: h,
        look: Look::Robot,
        dt_s: 0.05,
        threshold: crate::ssim::DEFAULT_THRESHOLD,
        jobs: 0,
        progress,
        raw: None,
    });
    let _ = std::fs::remove_dir_all(&out);
    let rep = rep?;
    Ok(BenchReport {
        width: w,
        height: h,
        render_fps_robot: fps_robot,
        render_fps_human: fps_human,
        render_ms_p50_robot: p50_robot,
        ssim_ms,
        ssim_rgb_ms,
        dataset_sampled: rep.sampled,
        dataset_kept: rep.kept,
        dataset_images_per_s: rep.images_per_s,
        dataset_sampled_per_s: rep.sampled_per_s,
        dataset_workers: rep.workers,
    })
}
