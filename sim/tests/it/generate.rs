//! The animation generator: reproducible, always legal, sweeps every control's range, mixes
//! symmetric and asymmetric expressions and varies intensity.

use std::path::Path;

use x2c_shared::schema::{controls, index_of, NUM_CONTROLS};
use x2c_sim::generate::generate;
use x2c_sim::Interp;

#[test]
fn same_seed_same_animation_and_files_reparse() {
    for k in 0..20 {
        let a = generate(42, k);
        assert_eq!(a, generate(42, k));
        a.validate(Path::new("gen")).unwrap();
        let b = x2c_sim::Animation::parse(&a.to_json(), Path::new("gen.json")).unwrap();
        assert_eq!(a, b);
    }
    assert_ne!(generate(42, 0), generate(43, 0));
    assert_ne!(generate(42, 0), generate(42, 1));
}

#[test]
fn sweeps_ranges_mixes_sides_and_intensities() {
    let mut lo = [f32::MAX; NUM_CONTROLS];
    let mut hi = [f32::MIN; NUM_CONTROLS];
    let mut interps = [0usize; 3];
    let pairs: Vec<(usize, usize)> = controls()
        .iter()
        .filter_map(|c| {
            let base = c.name.strip_suffix(" Left")?;
            Some((c.index, index_of(&format!("{base} Right"))?))
        })
        .collect();
    assert_eq!(pairs.len(), 8);
    let (mut sym, mut asym) = (0, 0);
    let jp = index_of("Jaw Pitch").unwrap();
    let mut jaw_open = Vec::new();
    for k in 0..30 {
        let a = generate(7, k);
        for tr in &a.tracks {
            for key in tr.iter().take(tr.len().saturating_sub(1)) {
                interps[match key.interp {
                    Interp::Bezier => 0,
                    Interp::Linear => 1,
                    Interp::Step => 2,
                }] += 1;
            }
        }
        for t in a.sample_times(0.05) {
            let v = a.sample(t);
            for c in controls() {
                assert!(
                    c.contains(v[c.index]),
                    "{} = {} in gen-7-{k} at {t}",
                    c.name,
                    v[c.index]
                );
                lo[c.index] = lo[c.index].min(v[c.index]);
                hi[c.index] = hi[c.index].max(v[c.index]);
            }
            // Frames where some expression is under way on the lip corners or the brows.
            let d: Vec<f32> = pairs
                .iter()
                .map(|&(l, r)| {
                    let (cl, cr) = (&controls()[l], &controls()[r]);
                    ((v[l] - cl.neutral) - (v[r] - cr.neutral)).abs() / cl.range_width()
                })
                .collect();
            let active = pairs.iter().any(|&(l, _)| {
                (v[l] - controls()[l].neutral).abs() > 0.1 * controls()[l].range_width()
            });
            if active {
                if d.iter().all(|&x| x < 0.01) {
                    sym += 1;
                } else if d.iter().any(|&x| x > 0.15) {
                    asym += 1;
                }
            }
            jaw_open.push(1.0 - v[jp]);
        }
    }
    for c in controls() {
        let w = c.range_width();
        assert!(
            lo[c.index] <= c.min + 0.01 * w && hi[c.index] >= c.max - 0.01 * w,
            "{} swept only {}..{}",
            c.name,
            lo[c.index],
            hi[c.index]
        );
    }
    assert!(
        sym > 50 && asym > 50,
        "symmetric {sym}, asymmetric {asym} frames"
    );
    assert!(
        interps.iter().all(|&n| n > 20),
        "interpolation mix {interps:?}"
    );
    // Intensity varies: the jaw's opening takes many distinct levels, not a few presets.
    jaw_open.sort_by(f32::total_cmp);
    let q = |p: f64| jaw_open[((jaw_open.len() - 1) as f64 * p) as usize];
    assert!(
        q(0.5) - q(0.1) > 0.03 && q(0.9) - q(0.5) > 0.05,
        "jaw quantiles {} {} {}",
        q(0.1),
        q(0.5),
        q(0.9)
    );
}
