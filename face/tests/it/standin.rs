//! The warp path on stand-in LivePortrait bundles (real tensor names and shapes, random
//! weights) generated at test time by `scripts/make_liveportrait_standin.py` with the set-up
//! venv, and BlazeFace on a real photograph.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use x2c_face::blazeface::{default_model_path, BlazeFace};
use x2c_face::bundle::{Bundle, BundleError};
use x2c_face::crop::CropBox;
use x2c_face::image::Rgb;
use x2c_face::liveportrait::{Engine, EngineOptions, Prepared, OUTPUT_BYTES, OUTPUT_PX};
use x2c_face::motion::relative;
use x2c_face::session::RunOptions;
use x2c_face::source::SourceImage;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Writes a small stand-in bundle (optionally with one wrong file) into a fresh temp folder.
fn make_bundle(tag: &str, wrong: Option<&str>) -> PathBuf {
    make_bundle_with(tag, wrong.map(|w| ["--wrong", w]))
}

/// The same with extra generator arguments (`--wrong M`, `--fp16 M`).
fn make_bundle_with(tag: &str, extra: Option<[&str; 2]>) -> PathBuf {
    make_bundle_with_args(tag, extra.as_ref().map_or(&[][..], |a| &a[..]))
}

fn make_bundle_with_args(tag: &str, extra: &[&str]) -> PathBuf {
    let py = repo().join(".x2c/venv/bin/python");
    assert!(
        py.is_file(),
        "{} missing: run scripts/setup.sh (make test does)",
        py.display()
    );
    let dir = std::env::temp_dir().join(format!("x2c-standin-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cmd = Command::new(py);
    cmd.arg(repo().join("scripts/make_liveportrait_standin.py"))
        .args(["--variant", "small", "--out"])
        .arg(&dir);
    cmd.args(extra);
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "stand-in generator failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

fn small_bundle() -> &'static Path {
    static B: OnceLock<PathBuf> = OnceLock::new();
    B.get_or_init(|| make_bundle("ok", None))
}

fn astronaut() -> SourceImage {
    SourceImage::load(&repo().join("tests/fixtures/images/astronaut.jpg")).unwrap()
}

fn opts() -> EngineOptions {
    EngineOptions {
        run: RunOptions::default(),
        stitching: true,
        driving_crop: x2c_shared::config::DrivingCrop::Fixed,
        crop_smoothing: 0.0,
        normalize_lip: true,
        source_framing: x2c_shared::config::SourceFraming::Whole,
    }
}

#[test]
fn an_fp16_model_is_refused_at_load_and_by_the_check_naming_file_tensor_and_dtype() {
    // The motion extractor of an fp16 export: the right names and shapes, float16 tensors.
    let dir = make_bundle_with("fp16", Some(["--fp16", "motion_extractor"]));
    let e = Bundle::load(&dir, RunOptions::default())
        .err()
        .expect("refused");
    assert!(matches!(e, BundleError::Dtype { .. }), "{e}");
    let msg = e.to_string();
    let file = dir.join("motion_extractor.onnx").display().to_string();
    assert!(
        msg.contains(&file)
            && msg.contains("input `img` is float16")
            && msg.contains("fp32 export"),
        "{msg}"
    );
    // A permanent configuration error: the stage exits 78 and is not restarted, also when it
    // comes wrapped in the engine's error (as the warp stage gets it).
    assert!(x2c_face::is_permanent(&e));
    let wrapped = x2c_face::liveportrait::WarpError::from(e);
    assert!(x2c_face::is_permanent(&wrapped));
    let reports = x2c_face::bundle::check_dir(&dir, RunOptions::default()).unwrap();
    let me = reports
        .iter()
        .find(|r| r.file == "motion_extractor.onnx")
        .unwrap();
    assert!(
        me.error.as_deref().is_some_and(|m| m.contains("float16")),
        "{:?}",
        me.error
    );
    assert_eq!(me.inputs[0].dtype, "float16");
    assert!(reports
        .iter()
        .filter(|r| r.file != "motion_extractor.onnx")
        .all(|r| r.error.is_none()));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bundle_with_only_the_tensorrt_warping_file_is_refused_by_name() {
    let dir = std::env::temp_dir().join(format!("x2c-standin-trt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for f in std::fs::read_dir(small_bundle()).unwrap() {
        let f = f.unwrap().path();
        let name = f.file_name().unwrap().to_str().unwrap().to_string();
        // FasterLivePortrait's TensorRT download names its warping file so.
        let to = if name == "warping_spade.onnx" {
            "warping_spade-fix.onnx".into()
        } else {
            name
        };
        std::fs::copy(&f, dir.join(to)).unwrap();
    }
    let e = Bundle::load(&dir, RunOptions::default())
        .err()
        .expect("refused");
    assert!(matches!(e, BundleError::TensorRtPlugin { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("warping_spade-fix.onnx")
            && msg.contains("TensorRT")
            && msg.contains("warping_spade.onnx"),
        "{msg}"
    );
    assert!(x2c_face::is_permanent(&e));
    let reports = x2c_face::bundle::check_dir(&dir, RunOptions::default()).unwrap();
    let w = reports
        .iter()
        .find(|r| r.file == "warping_spade.onnx")
        .unwrap();
    assert!(
        w.error.as_deref().is_some_and(|m| m.contains("TensorRT")),
        "{:?}",
        w.error
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The CUDA provider's float16 path, run on the CPU: fp16-boundary stand-ins (float32 inside)
/// accepted through `float16_on_cpu`, fed and read through the conversions, give what the
/// float32 bundle (the same weights) gives, within float16's precision.
#[test]
fn float16_models_are_fed_and_read_through_conversions_when_accepted() {
    let f16 = make_bundle_with_args(
        "fp16-all",
        &[
            "--fp16",
            "appearance_feature_extractor",
            "motion_extractor",
            "warping_spade",
            "stitching",
        ],
    );
    let source = SourceImage::neutral_robot().unwrap();
    let photo = astronaut();
    let run = |dir: &Path, float16_on_cpu: bool| {
        let o = EngineOptions {
            run: RunOptions {
                float16_on_cpu,
                ..RunOptions::default()
            },
            ..opts()
        };
        let mut eng = Engine::new(dir, &default_model_path(), &source, o).unwrap();
        assert_eq!(eng.prepare(&photo.rgb()).unwrap(), Prepared::Face);
        let turned = moved(&photo, 0.2, 10.0);
        let rgb = Rgb::new(&turned, photo.width, photo.height, photo.width * 3).unwrap();
        assert_eq!(eng.prepare(&rgb).unwrap(), Prepared::Face);
        let mut img = vec![0u8; OUTPUT_BYTES];
        eng.render(&mut img, 3 * OUTPUT_PX).unwrap();
        (eng.driving_keypoints(), img)
    };
    let (k32, i32_) = run(small_bundle(), false);
    let (k16, i16_) = run(&f16, true);
    let dk = k32
        .iter()
        .zip(&k16)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let (mut worst, mut sum) = (0u8, 0u64);
    for (a, b) in i32_.iter().zip(&i16_) {
        worst = worst.max(a.abs_diff(*b));
        sum += a.abs_diff(*b) as u64;
    }
    let mean = sum as f64 / i32_.len() as f64;
    assert!(dk < 1e-2, "keypoints differ by {dk}");
    assert!(
        worst <= 8 && mean < 0.5,
        "images differ by up to {worst}, {mean} on average"
    );
    assert_ne!(i16_, vec![0u8; OUTPUT_BYTES]);
    std::fs::remove_dir_all(&f16).unwrap();
}

#[test]
fn bundle_with_one_wrong_file_is_refused_naming_file_and_mismatch() {
    Bundle::load(small_bundle(), RunOptions::default()).expect("the good bundle loads");
    for (wrong, file, mismatch) in [
        (
            "motion_extractor",
            "motion_extractor.onnx",
            "output `exp` shape: expected [1, 63], actual [1, 62]",
        ),
        (
            "warping_spade",
            "warping_spade.onnx",
            "input: expected `kp_driving`[1, 21, 3], actual feature_3d[1, 32, 16, 64, 64], kp_drv[1, 21, 3], kp_source[1, 21, 3]",
        ),
        (
            "appearance_feature_extractor",
            "appearance_feature_extractor.onnx",
            "expected [1, 32, 16, 64, 64], actual [1, 32, 8, 64, 64]",
        ),
    ] {
        let dir = make_bundle(wrong, Some(wrong));
        let e = Bundle::load(&dir, RunOptions::default()).err().expect("refused");
        assert!(matches!(e, BundleError::Mismatch { .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains(&dir.join(file).display().to_string()) && msg.contains(mismatch),
            "{msg}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
    let empty = std::env::temp_dir().join(format!("x2c-standin-empty-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let e = Bundle::load(&empty, RunOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("appearance_feature_extractor.onnx") && e.contains("not found"),
        "{e}"
    );
}

#[test]
fn blazeface_finds_the_astronaut_and_nothing_in_blank_images() {
    let mut det = BlazeFace::load(&default_model_path(), RunOptions::default())
        .expect("BlazeFace installed by scripts/setup.sh");
    let img = astronaut();
    let faces = det.detect(&img.rgb()).unwrap();
    assert_eq!(faces.len(), 1, "{faces:?}");
    let f = &faces[0];
    assert!(f.score > 0.8, "{f:?}");
    // Reference box on this photo: about [177, 81, 272, 175] px.
    for (got, want) in f.bbox.iter().zip([177.0, 81.0, 272.0, 175.0]) {
        assert!((got - want).abs() < 12.0, "{f:?}");
    }
    // Keypoints: the subject's right eye is on the image's left, the mouth below the nose.
    assert!(f.keypoints[0][0] < f.keypoints[1][0]);
    assert!(f.keypoints[3][1] > f.keypoints[2][1]);
    for v in [0u8, 128, 255] {
        let blank = vec![v; 320 * 240 * 3];
        let rgb = Rgb::new(&blank, 320, 240, 320 * 3).unwrap();
        assert!(det.detect(&rgb).unwrap().is_empty(), "blank {v}");
    }
}

/// The astronaut photo turned by `angle` around its face and shifted: a head that moved.
fn moved(img: &SourceImage, angle: f32, dx: f32) -> Vec<u8> {
    let mut out = vec![0f32; img.pixels.len()];
    let c = nalgebra::Vector2::new(225.0, 128.0);
    let b = CropBox {
        center: c + nalgebra::Vector2::new(dx, 0.0),
        size_px: img.width as f32,
        angle_rad: angle,
    };
    // Sample the photo through a rotated square of the same size (crop centred on the face).
    let m = b.to_image(img.width);
    let shift = nalgebra::Matrix3::new(1.0, 0.0, c.x - 256.0, 0.0, 1.0, c.y - 256.0, 0.0, 0.0, 1.0);
    let m = m * shift.try_inverse().unwrap();
    x2c_face::image::warp_affine(
        &img.rgb(),
        &m,
        (img.width, img.height),
        x2c_face::image::Layout::Nhwc,
        x2c_face::image::Normalize {
            scale: 1.0,
            offset: 0.0,
        },
        &mut out,
    );
    out.iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect()
}

#[test]
fn engine_transfers_motion_relative_to_the_reference() {
    let source = SourceImage::neutral_robot().unwrap();
    let mut eng = Engine::new(small_bundle(), &default_model_path(), &source, opts()).unwrap();
    assert!(eng.stitching_enabled());
    let stride = 3 * OUTPUT_PX;
    let mut rest = vec![0u8; OUTPUT_BYTES];
    eng.prepare_rest();
    eng.render(&mut rest, stride).unwrap();

    let photo = astronaut();
    assert_eq!(eng.prepare(&photo.rgb()).unwrap(), Prepared::Face);
    assert!(eng.has_reference());
    // The reference frame itself is "no motion": the source's own keypoints (up to stitching,
    // whose stand-in deltas are tiny).
    let x_s = *eng.source_keypoints();
    let kd = eng.driving_keypoints();
    let mut max_d = 0f32;
    for r in 0..21 {
        for c in 0..3 {
            max_d = max_d.max((kd[r * 3 + c] - x_s[(r, c)]).abs());
        }
    }
    assert!(
        max_d < 0.1,
        "reference frame moved the keypoints by {max_d}"
    );
    let mut a = vec![0u8; OUTPUT_BYTES];
    eng.render(&mut a, stride).unwrap();

    // A moved head changes the driving keypoints and the image.
    let turned = moved(&photo, 0.25, 20.0);
    let rgb = Rgb::new(&turned, photo.width, photo.height, photo.width * 3).unwrap();
    assert_eq!(eng.prepare(&rgb).unwrap(), Prepared::Face);
    let kd2 = eng.driving_keypoints();
    let moved_by: f32 = kd.iter().zip(&kd2).map(|(x, y)| (x - y).abs()).sum();
    assert!(
        moved_by > 1e-3,
        "driving keypoints did not move ({moved_by})"
    );
    let mut b = vec![0u8; OUTPUT_BYTES];
    eng.render(&mut b, stride).unwrap();
    assert_ne!(a, b);
    assert!(b.iter().any(|&p| p != b[0]), "not a flat image");

    // Calibrating on the moved frame makes it the new "no motion".
    eng.calibrate();
    assert_eq!(eng.prepare(&rgb).unwrap(), Prepared::Face);
    let kd3 = eng.driving_keypoints();
    let d: f32 = kd3
        .iter()
        .zip(kd.iter())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(
        d < 1e-4,
        "after calibrate the reference is the current frame ({d})"
    );

    // No face: nothing to render.
    let blank = vec![0u8; 256 * 256 * 3];
    let rgb = Rgb::new(&blank, 256, 256, 768).unwrap();
    assert_eq!(eng.prepare(&rgb).unwrap(), Prepared::NoFace);
}

/// The astronaut photo slid `dx` px sideways (black where it left).
fn slid(img: &SourceImage, dx: usize) -> Vec<u8> {
    let (w, h) = (img.width, img.height);
    let mut out = vec![0u8; img.pixels.len()];
    for y in 0..h {
        let row = &img.pixels[y * 3 * w..(y + 1) * 3 * w];
        out[y * 3 * w + 3 * dx..(y + 1) * 3 * w].copy_from_slice(&row[..3 * (w - dx)]);
    }
    out
}

#[test]
fn fixed_box_re_detection_re_bases_the_reference_so_the_robot_does_not_jerk() {
    let source = SourceImage::neutral_robot().unwrap();
    let o = EngineOptions {
        stitching: false,
        ..opts()
    };
    let mut eng = Engine::new(small_bundle(), &default_model_path(), &source, o).unwrap();
    let photo = astronaut();
    // The reference, then its box settles (the same frame: the average does not move).
    for _ in 0..x2c_face::crop::FIXED_AVERAGE_FRAMES {
        assert_eq!(eng.prepare(&photo.rgb()).unwrap(), Prepared::Face);
    }
    let box0 = eng.last_crop.unwrap();
    // Slid 20 px: inside the box, which stays; the slide reaches the motion extractor.
    let near = slid(&photo, 20);
    let rgb = Rgb::new(&near, photo.width, photo.height, photo.width * 3).unwrap();
    eng.prepare(&rgb).unwrap();
    assert_eq!(eng.last_crop, Some(box0));
    assert_eq!(eng.rebases, 0);
    // Slid 120 px: the face left the box. It is framed afresh and the reference re-based:
    // the keypoints are what the old box gave for this frame, not a snap back to neutral.
    let far = slid(&photo, 120);
    let rgb = Rgb::new(&far, photo.width, photo.height, photo.width * 3).unwrap();
    let d0 = eng.reference().unwrap().clone();
    let through_old = eng.read_motion(&rgb, &box0).unwrap();
    assert_eq!(eng.prepare(&rgb).unwrap(), Prepared::Face);
    let box1 = eng.last_crop.unwrap();
    assert!(
        (box1.center.x - box0.center.x - 120.0).abs() < 10.0,
        "{box1:?}"
    );
    assert_eq!(eng.rebases, 1);
    let want = relative(eng.source_motion(), &d0, &through_old).unwrap();
    let got = eng.driving_keypoints();
    let mut max_d = 0f32;
    for r in 0..21 {
        for c in 0..3 {
            max_d = max_d.max((got[r * 3 + c] - want[(r, c)]).abs());
        }
    }
    assert!(max_d < 1e-4, "re-framing moved the keypoints by {max_d}");
    // Without the re-base this frame would have jumped.
    let through_new = eng.read_motion(&rgb, &box1).unwrap();
    let jump = relative(eng.source_motion(), &d0, &through_new).unwrap();
    assert!((jump - want).norm() > 1e-3, "{}", (jump - want).norm());
}

fn face_model_bundle() -> &'static Path {
    static B: OnceLock<PathBuf> = OnceLock::new();
    B.get_or_init(|| make_bundle_with_args("faces", &["--face-models"]))
}

#[test]
fn with_the_face_models_the_engine_frames_by_landmarks_and_normalises_the_lips() {
    let source = astronaut();
    let photo = astronaut();
    let run = |normalize_lip: bool| {
        let o = EngineOptions {
            normalize_lip,
            ..opts()
        };
        // No BlazeFace needed: a detector path that does not exist is never opened.
        let mut eng = Engine::new(
            face_model_bundle(),
            Path::new("/nonexistent/blazeface.onnx"),
            &source,
            o,
        )
        .unwrap();
        assert_eq!(eng.framing(), "landmarks");
        assert_eq!(eng.prepare(&photo.rgb()).unwrap(), Prepared::Face);
        let lm = eng.last_landmarks.clone().expect("landmarks of the face");
        assert_eq!((lm.pts106.len(), lm.pts203.len()), (106, 203));
        // The crop is LivePortrait's rule on the 203 points, unrotated.
        let want = CropBox::from_landmarks(&lm.pts203, 2.2, 0.0, -0.1, false);
        assert_eq!(eng.last_crop, Some(want));
        let blank = vec![0u8; 256 * 256 * 3];
        let rgb = Rgb::new(&blank, 256, 256, 768).unwrap();
        let kd = eng.driving_keypoints();
        assert_eq!(eng.prepare(&rgb).unwrap(), Prepared::NoFace);
        (eng.lip_normalisation(), eng.source_lip_ratio, kd)
    };
    let (on, ratio, with_lip) = run(true);
    assert!(on, "the stand-in source's mouth is open (ratio {ratio:?})");
    assert!((ratio.unwrap() - 0.25).abs() < 0.01, "{ratio:?}");
    let (off, _, without) = run(false);
    assert!(!off);
    let d: f32 = with_lip
        .iter()
        .zip(&without)
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(d > 1e-4, "lip normalisation changed nothing ({d})");
}

#[test]
fn a_partial_set_of_face_models_is_refused_naming_what_is_missing() {
    let dir = std::env::temp_dir().join(format!("x2c-standin-partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for f in std::fs::read_dir(face_model_bundle()).unwrap() {
        let f = f.unwrap().path();
        if f.file_name().unwrap() != "landmark.onnx" {
            std::fs::copy(&f, dir.join(f.file_name().unwrap())).unwrap();
        }
    }
    let source = astronaut();
    let e = Engine::new(&dir, &default_model_path(), &source, opts())
        .err()
        .expect("refused");
    let msg = e.to_string();
    assert!(
        msg.contains("landmark.onnx") && msg.contains("retinaface_det_static.onnx"),
        "{msg}"
    );
    assert!(x2c_face::is_permanent(&e));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The astronaut photo in the middle of a wider black picture (a wide shot of the source).
fn wide_source() -> SourceImage {
    let photo = astronaut();
    let (w, h) = (1024usize, 640usize);
    let (ox, oy) = (300usize, 64usize);
    let mut pixels = vec![0u8; w * h * 3];
    for y in 0..photo.height {
        let d = ((y + oy) * w + ox) * 3;
        pixels[d..d + photo.width * 3]
            .copy_from_slice(&photo.pixels[y * photo.width * 3..(y + 1) * photo.width * 3]);
    }
    SourceImage {
        width: w,
        height: h,
        pixels,
        origin: "wide astronaut".into(),
    }
}

#[test]
fn a_wide_source_is_cropped_like_liveportrait_and_pasted_back() {
    use x2c_shared::config::SourceFraming;
    let source = wide_source();
    let photo = astronaut();
    let engine = |framing| {
        let o = EngineOptions {
            source_framing: framing,
            ..opts()
        };
        Engine::new(small_bundle(), &default_model_path(), &source, o).unwrap()
    };
    let mut crop = engine(SourceFraming::Crop);
    let b = crop.source_crop.expect("a source crop");
    // Around the face (BlazeFace centre about (525, 190) in the wide picture), 2.3 x its size.
    assert!(
        (b.center.x - 525.0).abs() < 15.0 && (b.center.y - 170.0).abs() < 30.0,
        "{b:?}"
    );
    assert!((b.size_px - 2.3 * 0.925 * 105.0).abs() < 25.0, "{b:?}");
    assert_eq!(engine(SourceFraming::Whole).source_crop, None);
    let stride = 3 * OUTPUT_PX;
    let mut warped = vec![0u8; OUTPUT_BYTES];
    crop.prepare(&photo.rgb()).unwrap();
    crop.render(&mut warped, stride).unwrap();

    let mut pb = engine(SourceFraming::PasteBack);
    pb.prepare(&photo.rgb()).unwrap();
    let mut pasted = vec![0u8; OUTPUT_BYTES];
    pb.render(&mut pasted, stride).unwrap();
    // The output is the wide source letterboxed to 512 (scale 0.5, 96 px bars top and bottom)
    // with the warped crop in place of the face.
    let (s, oy) = (0.5f32, 96.0f32);
    let px = |img: &[u8], x: usize, y: usize| img[y * stride + 3 * x];
    // Far from the face: the source (black background here; the photo's own pixels).
    assert_eq!(px(&pasted, 20, 300), 0);
    // Output pixel (200, 296) shows the source at pixel index (400.5, 400.5): the photo, below
    // and left of the crop.
    let want = source.rgb().sample(400.5, 400.5)[0].round() as u8;
    assert_eq!(px(&pasted, 200, 296), want);
    // At the crop's centre: the warped crop's centre.
    let (u, v) = ((b.center.x * s) as usize, (b.center.y * s + oy) as usize);
    // That output pixel's centre in the crop's own coordinates (512 px crop).
    let (dx, dy) = (
        (u as f32 + 0.5) / s - b.center.x,
        (v as f32 + 0.5 - oy) / s - b.center.y,
    );
    let (sn, cs) = b.angle_rad.sin_cos();
    let k = b.size_px / 512.0;
    let q = (
        (cs * dx + sn * dy) / k + 256.0,
        (-sn * dx + cs * dy) / k + 256.0,
    );
    let crop_img = Rgb::new(&warped, OUTPUT_PX, OUTPUT_PX, stride).unwrap();
    let want = crop_img.sample(q.0 - 0.5, q.1 - 0.5)[0];
    let got = px(&pasted, u, v) as f32;
    assert!(
        (got - want).abs() <= 2.0,
        "{got} vs the warped crop's {want}"
    );
    assert_ne!(pasted, warped);
}

#[test]
fn a_source_without_a_face_cannot_be_cropped() {
    use x2c_shared::config::SourceFraming;
    let blank = SourceImage {
        width: 256,
        height: 256,
        pixels: vec![90u8; 256 * 256 * 3],
        origin: "grey".into(),
    };
    let o = EngineOptions {
        source_framing: SourceFraming::Crop,
        ..opts()
    };
    let e = Engine::new(small_bundle(), &default_model_path(), &blank, o)
        .err()
        .expect("refused");
    assert!(
        e.to_string()
            .contains("no face found in the source image grey"),
        "{e}"
    );
    assert!(x2c_face::is_permanent(&e));
}

#[test]
fn source_identity_mismatch_is_refused() {
    let robot = SourceImage::neutral_robot().unwrap();
    let photo = astronaut();
    let e = photo
        .check_against(Some(&robot.identity()), Path::new("/m/robot-model.onnx"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("astronaut.jpg")
            && e.contains("/m/robot-model.onnx")
            && e.contains(&robot.identity()),
        "{e}"
    );
    robot
        .check_against(Some(&robot.identity()), Path::new("m.onnx"))
        .unwrap();
}
