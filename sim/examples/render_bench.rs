//! Temporary (not committed): the renderer loop of `x2c dataset bench` (dataset/src/bench.rs,
//! `render_fps`: 512x512, `generate(1, 3)`, render + RGB copy per frame) and a hash of many
//! frames' pixels, landmarks and geometry to prove a refactor bit-identical.
//!
//! `render_bench bench FRAMES` -> `robot_p50_ms human_p50_ms robot_fps human_fps`
//! `render_bench hash` -> one hex digest per look/size plus a total.

use std::time::Instant;

use x2c_shared::schema::NUM_CONTROLS;
use x2c_sim::generate::generate;
use x2c_sim::rng::Rng;
use x2c_sim::{Appearance, Face, Look, Renderer};

fn render_fps(look: Look, w: u32, h: u32, frames: usize) -> (f64, f64) {
    let mut r = Renderer::new(w, h, Appearance::of(look)).unwrap();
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
    (times[times.len() / 2], fps)
}

/// FNV-1a, 64 bit.
struct Fnv(u64);
impl Fnv {
    fn eat(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x100000001b3);
        }
    }
}

fn controls_set() -> Vec<[f32; NUM_CONTROLS]> {
    let mut v = Vec::new();
    v.push(x2c_shared::schema::neutral());
    for seed in 1..=4u64 {
        for k in 0..3u64 {
            let a = generate(seed, k);
            for i in 0..40 {
                v.push(a.sample(a.duration_s * i as f64 / 40.0));
            }
        }
    }
    // Wild values: out of range, NaN, infinities.
    let mut rng = Rng::new(7);
    for _ in 0..120 {
        let mut c = [0f32; NUM_CONTROLS];
        for x in c.iter_mut() {
            *x = match rng.below(12) {
                0 => f32::NAN,
                1 => f32::INFINITY,
                2 => f32::NEG_INFINITY,
                _ => rng.range(-3.0, 3.0) as f32,
            };
        }
        v.push(c);
    }
    v
}

fn hash() {
    let set = controls_set();
    let mut total = Fnv(0xcbf29ce484222325);
    for look in [Look::Robot, Look::Human] {
        for (w, h) in [(512u32, 512u32), (320, 240), (97, 131), (16, 16)] {
            let mut hh = Fnv(0xcbf29ce484222325);
            let mut r = Renderer::new(w, h, Appearance::of(look)).unwrap();
            for c in &set {
                let f = Face::compute(c, w, h);
                hh.eat(format!("{f:?}").as_bytes());
                let lm = *r.render(c);
                for p in lm {
                    hh.eat(&p.x.to_bits().to_le_bytes());
                    hh.eat(&p.y.to_bits().to_le_bytes());
                }
                hh.eat(r.pixmap().data());
                hh.eat(&r.rgb());
            }
            println!("{look:?} {w}x{h} {:016x}", hh.0);
            total.eat(&hh.0.to_le_bytes());
        }
    }
    println!("total {:016x} ({} control vectors)", total.0, set.len());
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("bench") => {
            let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(2000);
            let (pr, fr) = render_fps(Look::Robot, 512, 512, n);
            let (ph, fh) = render_fps(Look::Human, 512, 512, n);
            println!("{pr:.4} {ph:.4} {fr:.1} {fh:.1}");
        }
        _ => hash(),
    }
}
