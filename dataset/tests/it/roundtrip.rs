//! A rendered dataset round-trips: what `render` writes, `Dataset::open` reads back (controls,
//! images, landmarks), in the documented layout; the split is seeded; degrees convert.

use std::path::PathBuf;

use x2c_dataset::layout::{file_name_for, split, AngleUnit, Dataset, Split, Writer};
use x2c_dataset::make::{read_rgb, render, RenderOptions, Source};
use x2c_shared::schema::{controls, index_of, NUM_CONTROLS};
use x2c_sim::{Appearance, Look, Renderer, NUM_LANDMARKS};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("x2c-ds-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn opts(out: PathBuf, jobs: usize) -> RenderOptions {
    RenderOptions {
        source: Source::Random(120),
        seed: 5,
        out,
        width: 96,
        height: 80,
        look: Look::Robot,
        dt_s: 0.05,
        threshold: 0.99,
        jobs,
        progress: false,
        raw: None,
    }
}

#[test]
fn render_then_read_back_everything() {
    let out = tmp("rt");
    let rep = render(&opts(out.clone(), 2)).unwrap();
    assert_eq!(rep.sampled, 120);
    assert!(rep.kept > 10 && rep.kept <= 120, "kept {}", rep.kept);
    assert_eq!(rep.kept + rep.dropped, 120);
    let d = Dataset::open(&out, AngleUnit::Radians).unwrap();
    assert_eq!(d.len(), rep.kept);
    assert_eq!(d.files[0], "images0/000000.png");
    let marks = d.landmarks().unwrap().unwrap();
    // Every image re-renders from its stored controls to the same pixels and landmarks.
    let mut r = Renderer::new(96, 80, Appearance::robot()).unwrap();
    for i in [0, d.len() / 2, d.len() - 1] {
        let (rgb, w, h) = read_rgb(&d.image_path(i).unwrap()).unwrap();
        assert_eq!((w, h), (96, 80));
        let lm = r.render(&d.controls[i]).to_vec();
        assert_eq!(rgb, r.rgb(), "image {i} is the render of its ctrl_value");
        assert_eq!(marks[i].len(), NUM_LANDMARKS);
        for (a, b) in marks[i].iter().zip(&lm) {
            assert!((a.x - b.x).abs() < 1e-3 && (a.y - b.y).abs() < 1e-3);
        }
        for c in controls() {
            assert!(c.contains(d.controls[i][c.index]));
        }
    }
    let sp: Split =
        serde_json::from_str(&std::fs::read_to_string(out.join("split.json")).unwrap()).unwrap();
    assert_eq!(sp.train.len() + sp.test.len(), d.len());
    assert_eq!(sp, split(d.len(), 5, 0.2));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(manifest["kept"], rep.kept);
    assert_eq!(manifest["controls"][0], "Brow Inner Left");
    // Refuses to mix into an existing dataset.
    assert!(render(&opts(out.clone(), 1)).is_err());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn output_does_not_depend_on_the_number_of_workers() {
    let (a, b) = (tmp("w1"), tmp("w2"));
    render(&opts(a.clone(), 1)).unwrap();
    render(&opts(b.clone(), 2)).unwrap();
    for f in ["metadata.jsonl", "landmarks.jsonl", "split.json"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    std::fs::remove_dir_all(&a).unwrap();
    std::fs::remove_dir_all(&b).unwrap();
}

#[test]
fn writer_layout_folders_split_and_degrees() {
    assert_eq!(file_name_for(9_999), "images0/009999.png");
    assert_eq!(file_name_for(10_000), "images1/010000.png");
    let out = tmp("deg");
    let mut w = Writer::create(&out).unwrap();
    let mut v = [0.5f32; NUM_CONTROLS];
    let hy = index_of("Head Yaw").unwrap();
    v[hy] = 20.0; // degrees, as a release might store it
    w.push(b"not a png", &v, &[]).unwrap();
    w.finish().unwrap();
    let rad = Dataset::open(&out, AngleUnit::Radians).unwrap();
    assert_eq!(rad.controls[0][hy], 20.0);
    let deg = Dataset::open(&out, AngleUnit::Degrees).unwrap();
    assert!((deg.controls[0][hy] - 20f32.to_radians()).abs() < 1e-6);
    assert_eq!(
        deg.controls[0][index_of("Jaw Pitch").unwrap()],
        0.5,
        "unit controls unchanged"
    );

    // A bare file_name (no folder) resolves into images<idx // 10000>/; a short vector is refused
    // naming the file and line.
    std::fs::write(
        out.join("metadata.jsonl"),
        format!(
            "{{\"file_name\": \"a.png\", \"ctrl_value\": {:?}}}\n{{\"file_name\": \"b.png\", \"ctrl_value\": [1, 2]}}\n",
            vec![0.5f32; 30]
        ),
    )
    .unwrap();
    let e = Dataset::open(&out, AngleUnit::Radians)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("metadata.jsonl line 2") && e.contains("2 values"),
        "{e}"
    );
    std::fs::write(
        out.join("metadata.jsonl"),
        format!(
            "{{\"file_name\": \"a.png\", \"ctrl_value\": {:?}}}\n",
            vec![0.5f32; 30]
        ),
    )
    .unwrap();
    assert_eq!(
        Dataset::open(&out, AngleUnit::Radians).unwrap().files[0],
        "images0/a.png"
    );

    let s = split(1000, 9, 0.2);
    assert_eq!((s.train.len(), s.test.len()), (800, 200));
    assert_eq!(s, split(1000, 9, 0.2));
    assert_ne!(s.test, split(1000, 10, 0.2).test);
    let mut all: Vec<usize> = s.train.iter().chain(&s.test).copied().collect();
    all.sort();
    assert_eq!(all, (0..1000).collect::<Vec<_>>());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn a_raw_render_holds_the_box_sums_of_the_png_render() {
    let (png, raw) = (tmp("png"), tmp("raw"));
    let rep_png = render(&opts(png.clone(), 2)).unwrap();
    let rep_raw = render(&RenderOptions {
        raw: Some(16),
        ..opts(raw.clone(), 2)
    })
    .unwrap();
    assert_eq!(rep_png.kept, rep_raw.kept);
    let (dp, dr) = (
        Dataset::open(&png, AngleUnit::Radians).unwrap(),
        Dataset::open(&raw, AngleUnit::Radians).unwrap(),
    );
    assert_eq!(dp.controls, dr.controls);
    assert_eq!(dr.files[1], "images.raw/000001");
    let err = dr.image_path(1).unwrap_err().to_string();
    assert!(err.contains("render without --raw"), "{err}");
    let bytes = std::fs::read(raw.join("images.raw")).unwrap();
    // 96 x 80 in boxes of 6 x 5 -> 16 x 16, three u16 per pixel.
    let record = 16 * 16 * 3 * 2;
    assert_eq!(bytes.len(), record * dr.len());
    for i in [0, dr.len() / 2, dr.len() - 1] {
        let (rgb, w, _) = read_rgb(&dp.image_path(i).unwrap()).unwrap();
        let got = &bytes[i * record..(i + 1) * record];
        for (oy, ox, c) in [(0, 0, 0), (7, 9, 1), (15, 15, 2), (10, 3, 0)] {
            let mut sum = 0u32;
            for y in oy * 5..oy * 5 + 5 {
                for x in ox * 6..ox * 6 + 6 {
                    sum += rgb[3 * (w * y + x) + c] as u32;
                }
            }
            let k = 2 * (3 * (16 * oy + ox) + c);
            assert_eq!(
                u16::from_le_bytes([got[k], got[k + 1]]) as u32,
                sum,
                "image {i} pixel ({ox}, {oy}) channel {c}"
            );
        }
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(raw.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(manifest["raw"]["box_px"], serde_json::json!([6, 5]));
    assert!(render(&RenderOptions {
        raw: Some(7),
        ..opts(tmp("raw7"), 1)
    })
    .unwrap_err()
    .to_string()
    .contains("whole multiple"));
    std::fs::remove_dir_all(&png).unwrap();
    std::fs::remove_dir_all(&raw).unwrap();
}
