//! The virtual face: deterministic, any size, and every one of the 30 controls visibly moves
//! the part it names (and, for one-sided controls, only that side).

use x2c_shared::schema::{controls, neutral, Group, NUM_CONTROLS};
use x2c_sim::{Appearance, Look, Pt, Renderer, LANDMARK_NAMES};

const W: u32 = 512;

fn render(r: &mut Renderer, c: &[f32; NUM_CONTROLS]) -> (Vec<u8>, Vec<Pt>) {
    let lm = r.render(c).to_vec();
    (r.rgb(), lm)
}

fn lm<'a>(pts: &'a [Pt], name: &str) -> &'a Pt {
    let i = LANDMARK_NAMES.iter().position(|n| *n == name).unwrap();
    &pts[i]
}

/// Changed pixels (sum of channel differences > 24) as (x, y).
fn changed(a: &[u8], b: &[u8], w: u32) -> Vec<(u32, u32)> {
    a.chunks_exact(3)
        .zip(b.chunks_exact(3))
        .enumerate()
        .filter(|(_, (p, q))| {
            p.iter()
                .zip(q.iter())
                .map(|(x, y)| x.abs_diff(*y) as u32)
                .sum::<u32>()
                > 24
        })
        .map(|(i, _)| (i as u32 % w, i as u32 / w))
        .collect()
}

/// The landmark names that bound what control `name` may change.
fn region_landmarks(name: &str) -> Vec<&'static str> {
    let side = if name.ends_with("Left") {
        "left"
    } else if name.ends_with("Right") {
        "right"
    } else {
        ""
    };
    let pick = |pred: &dyn Fn(&str) -> bool| {
        LANDMARK_NAMES
            .iter()
            .copied()
            .filter(|n| pred(n))
            .collect::<Vec<_>>()
    };
    if name.starts_with("Brow") {
        pick(&|n| n.starts_with("brow") && n.ends_with(side))
    } else if name.starts_with("Eyelid") {
        pick(&|n| {
            (n.starts_with("eye") || n.starts_with("lid") || n.starts_with("iris"))
                && n.ends_with(side)
        })
    } else if name.starts_with("Gaze") {
        pick(&|n| n.starts_with("eye") || n.starts_with("lid") || n.starts_with("iris"))
    } else if name.starts_with("Nose") {
        pick(&|n| n.starts_with("nose") || n.starts_with("nostril"))
    } else if name.starts_with("Jaw") {
        pick(&|n| {
            n.starts_with("mouth")
                || n.starts_with("lip")
                || n == "chin"
                || n.starts_with("outline")
        })
    } else {
        pick(&|n| n.starts_with("mouth") || n.starts_with("lip"))
    }
}

#[test]
fn every_control_changes_the_pixels_of_its_region() {
    let mut r = Renderer::new(W, W, Appearance::robot()).unwrap();
    let n = neutral();
    let (base, base_lm) = render(&mut r, &n);
    let mid_x = lm(&base_lm, "nose_bridge").x;
    let nose_y = lm(&base_lm, "nose_tip").y;
    for c in controls() {
        let mut alt = n;
        alt[c.index] = if (c.max - c.neutral) > (c.neutral - c.min) {
            c.max
        } else {
            c.min
        };
        let (img, alt_lm) = render(&mut r, &alt);
        let diff = changed(&base, &img, W);
        assert!(
            diff.len() >= 40,
            "{}: only {} pixels changed",
            c.name,
            diff.len()
        );
        match c.group {
            Group::Head | Group::Neck => {
                assert!(
                    diff.len() > 3000,
                    "{} moves the whole face: {}",
                    c.name,
                    diff.len()
                );
                for name in [
                    "iris_left",
                    "iris_right",
                    "lip_top_middle",
                    "brow_outer_left",
                    "chin",
                ] {
                    let (p, q) = (lm(&base_lm, name), lm(&alt_lm, name));
                    let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
                    assert!(d > 2.0, "{} moves {name} only {d} px", c.name);
                }
            }
            _ => {
                let names = region_landmarks(c.name);
                assert!(!names.is_empty());
                let margin = 22.0;
                let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
                for nm in &names {
                    for p in [lm(&base_lm, nm), lm(&alt_lm, nm)] {
                        x0 = x0.min(p.x - margin);
                        y0 = y0.min(p.y - margin);
                        x1 = x1.max(p.x + margin);
                        y1 = y1.max(p.y + margin);
                    }
                }
                if c.group == Group::Mouth && c.name.starts_with("Jaw") {
                    y0 = y0.max(nose_y);
                }
                let inside = diff
                    .iter()
                    .filter(|&&(x, y)| {
                        (x as f32) >= x0 && (x as f32) <= x1 && (y as f32) >= y0 && (y as f32) <= y1
                    })
                    .count();
                assert!(
                    inside as f64 >= 0.99 * diff.len() as f64,
                    "{}: {} of {} changed pixels outside its region",
                    c.name,
                    diff.len() - inside,
                    diff.len()
                );
                // One-sided controls: the face's left is the image's right.
                let left = c.name.ends_with("Left");
                let right = c.name.ends_with("Right");
                let strict = matches!(c.group, Group::Brow | Group::Eyelid)
                    || c.name.starts_with("Lip Corner");
                if left || right {
                    let mean_x = diff.iter().map(|p| p.0 as f64).sum::<f64>() / diff.len() as f64;
                    assert!(
                        (left && mean_x > mid_x as f64) || (right && mean_x < mid_x as f64),
                        "{}: changes centred at x = {mean_x}, midline {mid_x}",
                        c.name
                    );
                    if strict {
                        let wrong = diff
                            .iter()
                            .filter(|p| {
                                if left {
                                    (p.0 as f32) < mid_x - 2.0
                                } else {
                                    (p.0 as f32) > mid_x + 2.0
                                }
                            })
                            .count();
                        assert_eq!(
                            wrong, 0,
                            "{} changed {wrong} pixels on the other side",
                            c.name
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn rendering_is_deterministic_and_stateless() {
    let mut pose = neutral();
    for (i, v) in pose.iter_mut().enumerate() {
        let c = &controls()[i];
        *v = c.min + (0.2 + 0.6 * ((i * 7 % 11) as f32 / 10.0)) * c.range_width();
    }
    for look in [Look::Robot, Look::Human] {
        let mut a = Renderer::new(W, W, Appearance::of(look)).unwrap();
        let mut b = Renderer::new(W, W, Appearance::of(look)).unwrap();
        let (x, lx) = render(&mut a, &pose);
        render(&mut a, &neutral());
        let (y, ly) = render(&mut a, &pose);
        let (z, _) = render(&mut b, &pose);
        assert_eq!(x, y, "same renderer, same pose, same bytes");
        assert_eq!(x, z, "fresh renderer, same bytes");
        assert_eq!(lx, ly);
    }
}

#[test]
fn looks_differ_and_any_size_works() {
    let n = neutral();
    let (robot, _) = render(&mut Renderer::new(W, W, Appearance::robot()).unwrap(), &n);
    let (human, _) = render(&mut Renderer::new(W, W, Appearance::human()).unwrap(), &n);
    assert!(changed(&robot, &human, W).len() > 50_000);
    for (w, h) in [(64u32, 48u32), (640, 360), (300, 700)] {
        let mut r = Renderer::new(w, h, Appearance::human()).unwrap();
        let (img, pts) = render(&mut r, &n);
        assert_eq!(img.len(), (w * h * 3) as usize);
        for (p, name) in pts.iter().zip(LANDMARK_NAMES) {
            assert!(
                p.x >= 0.0 && p.x < w as f32 && p.y >= 0.0 && p.y < h as f32,
                "{name} {p:?} in {w}x{h}"
            );
        }
        // Anti-aliased: edges hold in-between colours, not only the palette's.
        let mut colours: Vec<[u8; 3]> = img.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
        colours.sort();
        colours.dedup();
        assert!(colours.len() > 200, "{w}x{h}: {} colours", colours.len());
    }
    assert!(Renderer::new(8, 8, Appearance::robot()).is_err());
}

#[test]
fn landmarks_follow_what_is_drawn() {
    let mut r = Renderer::new(W, W, Appearance::robot()).unwrap();
    let mut c = neutral();
    let (_, a) = render(&mut r, &c);
    c[x2c_shared::schema::index_of("Jaw Pitch").unwrap()] = 0.0;
    c[x2c_shared::schema::index_of("Gaze Target Phi").unwrap()] = 2.0;
    let (img, b) = render(&mut r, &c);
    assert!(
        lm(&b, "lip_bottom_middle").y > lm(&a, "lip_bottom_middle").y + 20.0,
        "jaw open drops the lower lip"
    );
    assert!(
        lm(&b, "iris_left").x > lm(&a, "iris_left").x + 5.0
            && lm(&b, "iris_right").x > lm(&a, "iris_right").x + 5.0
    );
    // Between the lips of an open mouth the pixels are the mouth's dark interior.
    let (t, m) = (lm(&b, "lip_top_middle"), lm(&b, "lip_bottom_middle"));
    let (x, y) = (t.x as usize, ((t.y + m.y) / 2.0) as usize);
    let px = &img[(y * W as usize + x) * 3..][..3];
    assert!(
        px.iter().all(|&v| v < 90),
        "mouth interior at {x},{y}: {px:?}"
    );
    // The iris centre is iris-coloured (blue in the robot look).
    let i = lm(&b, "iris_left");
    let px = &img[((i.y as usize) * W as usize + i.x as usize) * 3..][..3];
    assert!(
        px[2] as i32 > px[0] as i32 + 30 || px.iter().all(|&v| v < 30),
        "iris {px:?}"
    );
}
