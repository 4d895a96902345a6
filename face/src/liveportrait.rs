//! LivePortrait motion transfer, one driving frame at a time.
//!
//! At start the source (robot) image is encoded once: appearance feature volume `f_s` and its
//! motion (pose, expression, scale, canonical keypoints), hence its keypoints `x_s`. Per driving
//! frame: detect the face, crop it to 256 x 256 (`warp.driving_crop`, [`crate::crop`]), run the motion extractor, take the
//! motion relative to the neutral reference frame `d0` (the first face after start or after a
//! `calibrate`), optionally stitch, and run warping_spade; its 512 x 512 output is written
//! straight into the caller's buffer (the loaned shared-memory sample).

use std::path::Path;
use std::time::Instant;

use ort::value::Tensor;

use crate::blazeface::{BlazeFace, Face};
use crate::bundle::{Bundle, MOTION_OUTPUTS};
use crate::crop::{
    CropBox, DrivingCropper, CROP_PX, DRIVING_SCALE, DRIVING_VX, DRIVING_VY, SOURCE_SCALE,
    SOURCE_VX, SOURCE_VY,
};
use crate::image::{letterbox, nchw_to_rgb8, warp_affine, ImageError, Layout, Normalize, Rgb};
use crate::landmarks::{LandmarkFace, LandmarkModels};
use crate::motion::{
    apply_stitching, rebase, relative, stitching_input, to_row_major, Keypoints, Motion, RawMotion,
    NUM_KP,
};
use crate::pasteback::{self, PasteBack};
use crate::precision;
use crate::session::RunOptions;
use crate::source::{SourceError, SourceImage};

pub use crate::error::WarpError;
use x2c_shared::config::SourceFraming;

/// Side of the warping network's output image (px).
pub const OUTPUT_PX: usize = 512;
/// Bytes of one output frame (RGB8, packed rows).
pub const OUTPUT_BYTES: usize = OUTPUT_PX * OUTPUT_PX * 3;
const FEATURE_DIMS: [usize; 5] = [1, 32, 16, 64, 64];

fn run_err(model: &Path) -> impl Fn(String) -> WarpError + '_ {
    move |msg| WarpError::Run {
        model: model.display().to_string(),
        msg,
    }
}

/// Per-step wall time of the last frame (microseconds).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StepTimesUs {
    pub detect: u64,
    pub crop: u64,
    pub motion: u64,
    pub stitching: u64,
    pub warping: u64,
    pub output: u64,
}

/// What happened to a driving frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prepared {
    /// Face found; [`Engine::render`] produces the image.
    Face,
    /// No face in the frame: nothing to render.
    NoFace,
}

/// Options of the engine (from `[warp]`).
#[derive(Debug, Clone, Copy)]
pub struct EngineOptions {
    pub run: RunOptions,
    pub stitching: bool,
    pub driving_crop: x2c_shared::config::DrivingCrop,
    /// `track` only (see [`crate::crop::CropSmoother`]).
    pub crop_smoothing: f32,
    /// LivePortrait's lip normalisation (needs the face models and `stitching_lip.onnx`).
    pub normalize_lip: bool,
    /// How the source image is framed ([`crate::pasteback`]).
    pub source_framing: SourceFraming,
}

/// Below this lip-open ratio the source's mouth counts as closed and is left alone
/// (FasterLivePortrait's `lip_normalize_threshold` for ONNX Runtime).
pub const LIP_NORMALIZE_THRESHOLD: f32 = 0.03;
/// The lip-open ratio the source's mouth is retargeted to (FasterLivePortrait's; LivePortrait
/// uses 0).
pub const LIP_NORMALIZE_TARGET: f32 = 0.05;

/// How the driving face is found and framed.
enum Framer {
    /// BlazeFace's box, mapped to the landmark extent by measured factors ([`crate::crop`]).
    BlazeFace(BlazeFace),
    /// FasterLivePortrait's face models and LivePortrait's landmark rule.
    Landmarks(Box<LandmarkModels>),
}

pub struct Engine {
    bundle: Bundle,
    framer: Framer,
    cropper: DrivingCropper,
    stitching: bool,
    img: Tensor<f32>,
    feature: Tensor<f32>,
    kp_source: Tensor<f32>,
    kp_driving: Tensor<f32>,
    stitch_in: Tensor<f32>,
    source: Motion,
    x_s: Keypoints,
    reference: Option<Motion>,
    /// The face of the last prepared frame, for diagnostics.
    pub last_face: Option<Face>,
    /// The crop of the last prepared frame with a face.
    pub last_crop: Option<CropBox>,
    /// The last prepared frame's motion (through its crop), for diagnostics.
    last_motion: Option<Motion>,
    /// Times the neutral reference was re-based for a new `fixed` box.
    pub rebases: u64,
    /// The landmarks of the last prepared face (with the face models).
    pub last_landmarks: Option<LandmarkFace>,
    /// Lip normalisation: the keypoint offset added after stitching on every frame (None: off,
    /// or the source's mouth is closed already).
    lip_delta: Option<Keypoints>,
    /// The source's lip-open ratio, when the face models found its face.
    pub source_lip_ratio: Option<f32>,
    source_framing: SourceFraming,
    /// `crop` and `paste-back`: the source crop box (source image pixels).
    pub source_crop: Option<CropBox>,
    paste: Option<PasteBack>,
    pub times: StepTimesUs,
}

fn tensor(dims: &[usize]) -> Result<Tensor<f32>, String> {
    let n = dims.iter().product();
    Tensor::from_array((dims.to_vec(), vec![0f32; n])).map_err(|e| e.to_string())
}

fn us(t: Instant) -> u64 {
    t.elapsed().as_micros() as u64
}

impl Engine {
    /// Loads and checks the bundle and the detector, then encodes the source image.
    pub fn new(
        bundle_dir: &Path,
        detector: &Path,
        source: &SourceImage,
        opts: EngineOptions,
    ) -> Result<Engine, WarpError> {
        let bundle = Bundle::load(bundle_dir, opts.run)?;
        let framer = match LandmarkModels::load(bundle_dir, opts.run)? {
            Some(l) => Framer::Landmarks(Box::new(l)),
            None => Framer::BlazeFace(BlazeFace::load(detector, opts.run)?),
        };
        let e = run_err(bundle_dir);
        let mut eng = Engine {
            stitching: opts.stitching && bundle.stitching.is_some(),
            bundle,
            framer,
            cropper: DrivingCropper::new(opts.driving_crop, opts.crop_smoothing),
            img: tensor(&[1, 3, CROP_PX, CROP_PX]).map_err(&e)?,
            feature: tensor(&FEATURE_DIMS).map_err(&e)?,
            kp_source: tensor(&[1, NUM_KP, 3]).map_err(&e)?,
            kp_driving: tensor(&[1, NUM_KP, 3]).map_err(&e)?,
            stitch_in: tensor(&[1, 6 * NUM_KP]).map_err(&e)?,
            source: Motion {
                pitch_deg: 0.0,
                yaw_deg: 0.0,
                roll_deg: 0.0,
                rot: nalgebra::Matrix3::identity(),
                t: [0.0; 3],
                exp: Keypoints::zeros(),
                scale: 1.0,
                kp: Keypoints::zeros(),
            },
            x_s: Keypoints::zeros(),
            reference: None,
            last_face: None,
            last_crop: None,
            last_motion: None,
            rebases: 0,
            last_landmarks: None,
            lip_delta: None,
            source_lip_ratio: None,
            source_framing: opts.source_framing,
            source_crop: None,
            paste: None,
            times: StepTimesUs::default(),
        };
        eng.encode_source(source)?;
        if opts.normalize_lip {
            eng.prepare_lip_normalisation(source)?;
        }
        Ok(eng)
    }

    /// Which framing the driving face gets: `landmarks` (the bundle's face models) or
    /// `blazeface`.
    pub fn framing(&self) -> &'static str {
        match self.framer {
            Framer::BlazeFace(_) => "blazeface",
            Framer::Landmarks(_) => "landmarks",
        }
    }

    /// Whether lip normalisation runs (face models, stitching_lip.onnx, and a source whose
    /// mouth is open beyond [`LIP_NORMALIZE_THRESHOLD`]).
    pub fn lip_normalisation(&self) -> bool {
        self.lip_delta.is_some()
    }

    /// LivePortrait's lip normalisation, once per source: a source photographed with an open
    /// mouth would keep it open under a closed-mouthed performer, so the source's keypoints are
    /// retargeted towards a closed mouth by `stitching_lip.onnx` (input: x_s and the ratios
    /// `[source, target]`), and that offset is added after stitching on every frame.
    fn prepare_lip_normalisation(&mut self, src: &SourceImage) -> Result<(), WarpError> {
        let Framer::Landmarks(lm) = &mut self.framer else {
            return Ok(());
        };
        let Some(st) = self.bundle.stitching_lip.as_mut() else {
            tracing::info!("lip normalisation off: the bundle has no stitching_lip.onnx");
            return Ok(());
        };
        let Some(face) = lm.find(&src.rgb())? else {
            tracing::warn!(
                source = %src.origin,
                "lip normalisation off: the face models found no face in the source image"
            );
            return Ok(());
        };
        let ratio = face.lip_ratio();
        self.source_lip_ratio = Some(ratio);
        if ratio < LIP_NORMALIZE_THRESHOLD {
            tracing::info!(
                lip_ratio = ratio,
                "lip normalisation: the source's mouth is closed"
            );
            return Ok(());
        }
        let mut input = vec![0f32; 3 * NUM_KP + 2];
        to_row_major(&self.x_s, &mut input[..3 * NUM_KP]);
        input[3 * NUM_KP] = ratio;
        input[3 * NUM_KP + 1] = LIP_NORMALIZE_TARGET;
        let e = run_err(&st.path);
        let t = Tensor::from_array((vec![1usize, 3 * NUM_KP + 2], input))
            .map_err(|x| e(x.to_string()))?;
        let t = precision::input(&t, st.input_f16("input")).map_err(&e)?;
        let out = st
            .session
            .run(ort::inputs!["input" => t])
            .map_err(|x| e(format!("inference: {x}")))?;
        let delta = precision::output_f32(&out[0]).map_err(|x| e(format!("output: {x}")))?;
        self.lip_delta = Some(crate::motion::keypoints("stitching_lip output", &delta)?);
        tracing::info!(
            lip_ratio = ratio,
            target_lip_ratio = LIP_NORMALIZE_TARGET,
            "lip normalisation on"
        );
        Ok(())
    }

    /// The source's appearance and motion (run once). The source image is resized to 256 x 256
    /// (letterboxed if not square): it is expected to be framed on the face already, as the
    /// virtual robot's render is.
    fn encode_source(&mut self, src: &SourceImage) -> Result<(), WarpError> {
        let rgb = src.rgb();
        if self.source_framing == SourceFraming::Whole {
            let (m, _, _) = letterbox(rgb.width, rgb.height, CROP_PX);
            self.resample_into_img(&rgb, &m);
        } else {
            let crop = self.source_crop_box(&rgb, src)?;
            // LivePortrait: the 512 crop, area-resized to 256 (a 2 x 2 mean at exactly half).
            let mut c512 = vec![0f32; 3 * pasteback::CROP_PX * pasteback::CROP_PX];
            warp_affine(
                &rgb,
                &crop.to_image(pasteback::CROP_PX),
                (pasteback::CROP_PX, pasteback::CROP_PX),
                Layout::Nchw,
                Normalize {
                    scale: 1.0 / 255.0,
                    offset: 0.0,
                },
                &mut c512,
            );
            let (_, buf) = self.img.extract_tensor_mut();
            pasteback::halve_nchw(&c512, CROP_PX, buf);
            if self.source_framing == SourceFraming::PasteBack {
                self.paste = Some(PasteBack::new(&rgb, &crop, OUTPUT_PX));
            }
            self.source_crop = Some(crop);
        }
        let path = self.bundle.appearance.path.clone();
        {
            let img = precision::input(&self.img, self.bundle.appearance.input_f16("img"))
                .map_err(run_err(&path))?;
            let out = self
                .bundle
                .appearance
                .session
                .run(ort::inputs!["img" => img])
                .map_err(|e| run_err(&path)(format!("inference: {e}")))?;
            let f = precision::output_f32(&out[0])
                .map_err(|e| run_err(&path)(format!("output: {e}")))?;
            let (_, dst) = self.feature.extract_tensor_mut();
            if f.len() != dst.len() {
                return Err(run_err(&path)(format!(
                    "feature volume has {} values, expected {}",
                    f.len(),
                    dst.len()
                )));
            }
            dst.copy_from_slice(&f);
        }
        self.source = self.run_motion()?;
        self.x_s = self.source.keypoints();
        let (_, ks) = self.kp_source.extract_tensor_mut();
        to_row_major(&self.x_s, ks);
        Ok(())
    }

    /// LivePortrait's source crop of the source image's face: from its 106 landmarks with the
    /// face models, else from BlazeFace's box (through the landmark-extent factors).
    fn source_crop_box(&mut self, rgb: &Rgb<'_>, src: &SourceImage) -> Result<CropBox, WarpError> {
        let found = match &mut self.framer {
            Framer::Landmarks(l) => l.find(rgb)?.map(|f| {
                CropBox::from_landmarks(&f.pts106, SOURCE_SCALE, SOURCE_VX, SOURCE_VY, true)
            }),
            Framer::BlazeFace(d) => d
                .detect(rgb)?
                .into_iter()
                .next()
                .map(|f| CropBox::from_face(&f, SOURCE_SCALE, SOURCE_VX, SOURCE_VY, true)),
        };
        found.ok_or_else(|| {
            WarpError::Source(SourceError::NoFace {
                framing: if self.source_framing == SourceFraming::PasteBack {
                    "paste-back"
                } else {
                    "crop"
                },
                origin: src.origin.clone(),
            })
        })
    }

    /// Runs the motion extractor on whatever `self.img` holds.
    fn run_motion(&mut self) -> Result<Motion, WarpError> {
        let path = self.bundle.motion.path.clone();
        let img = precision::input(&self.img, self.bundle.motion.input_f16("img"))
            .map_err(run_err(&path))?;
        let out = self
            .bundle
            .motion
            .session
            .run(ort::inputs!["img" => img])
            .map_err(|e| run_err(&path)(format!("inference: {e}")))?;
        let mut vals = Vec::with_capacity(7);
        for (name, _) in MOTION_OUTPUTS {
            let d = precision::output_f32(&out[name])
                .map_err(|e| run_err(&path)(format!("output `{name}`: {e}")))?;
            vals.push(d);
        }
        Ok(Motion::from_raw(&RawMotion {
            pitch: &vals[0],
            yaw: &vals[1],
            roll: &vals[2],
            t: &vals[3],
            exp: &vals[4],
            scale: &vals[5],
            kp: &vals[6],
        })?)
    }

    /// The source's own motion (for tests and diagnostics).
    pub fn source_motion(&self) -> &Motion {
        &self.source
    }

    /// The next frame with a face becomes the neutral reference (and, in `fixed`, is framed
    /// afresh).
    pub fn calibrate(&mut self) {
        self.reference = None;
        self.cropper.reset();
    }

    /// Head pose of the last prepared face relative to the neutral reference (degrees: pitch,
    /// yaw, roll), as the motion extractor reads it.
    pub fn pose_deg(&self) -> Option<[f32; 3]> {
        let (d, r) = (self.last_motion.as_ref()?, self.reference.as_ref()?);
        Some([
            d.pitch_deg - r.pitch_deg,
            d.yaw_deg - r.yaw_deg,
            d.roll_deg - r.roll_deg,
        ])
    }

    /// The motion extractor's reading of `frame` through `crop` (diagnostics and tests; the
    /// engine's state is not changed, apart from its input buffer).
    pub fn read_motion(&mut self, frame: &Rgb<'_>, crop: &CropBox) -> Result<Motion, WarpError> {
        self.crop_into_img(frame, crop);
        self.run_motion()
    }

    /// The neutral reference (None until the first face after start or `calibrate`).
    pub fn reference(&self) -> Option<&Motion> {
        self.reference.as_ref()
    }

    /// Resamples `crop` of `frame` into the motion extractor's input.
    fn crop_into_img(&mut self, frame: &Rgb<'_>, crop: &CropBox) {
        self.resample_into_img(frame, &crop.to_image(CROP_PX));
    }

    /// Fills the models' 256 x 256 input through `m` (output pixel -> image pixel), RGB 0..1.
    fn resample_into_img(&mut self, frame: &Rgb<'_>, m: &nalgebra::Matrix3<f32>) {
        let (_, buf) = self.img.extract_tensor_mut();
        warp_affine(
            frame,
            m,
            (CROP_PX, CROP_PX),
            Layout::Nchw,
            Normalize {
                scale: 1.0 / 255.0,
                offset: 0.0,
            },
            buf,
        );
    }

    pub fn has_reference(&self) -> bool {
        self.reference.is_some()
    }

    /// Detection, crop, motion extraction, relative motion and stitching of one driving frame;
    /// leaves the driving keypoints ready for [`Engine::render`].
    pub fn prepare(&mut self, frame: &Rgb<'_>) -> Result<Prepared, WarpError> {
        let t = Instant::now();
        let found = match &mut self.framer {
            Framer::BlazeFace(d) => d.detect(frame)?.into_iter().next().map(|f| {
                let fresh = CropBox::driving(&f);
                (f, fresh, None)
            }),
            Framer::Landmarks(l) => l.find(frame)?.map(|lf| {
                let fresh = CropBox::from_landmarks(
                    &lf.pts203,
                    DRIVING_SCALE,
                    DRIVING_VX,
                    DRIVING_VY,
                    false,
                );
                (lf.as_face(), fresh, Some(lf))
            }),
        };
        self.times.detect = us(t);
        let Some((face, fresh, landmarks)) = found else {
            self.last_face = None;
            self.last_landmarks = None;
            self.last_crop = self.cropper.held(frame.width, frame.height);
            self.last_motion = None;
            return Ok(Prepared::NoFace);
        };
        self.last_landmarks = landmarks;
        let t = Instant::now();
        let step = self
            .cropper
            .update_with(fresh, face.bbox, frame.width, frame.height);
        self.crop_into_img(frame, &step.crop);
        self.times.crop = us(t);
        self.last_face = Some(face);
        self.last_crop = Some(step.crop);
        let t = Instant::now();
        let di = self.run_motion()?;
        if let (Some(old), Some(d0)) = (step.replaced, self.reference.clone()) {
            // A new fixed box: read this frame through the old one too and move the reference
            // by the difference, so the change of framing does not move the robot.
            self.crop_into_img(frame, &old);
            let di_old = self.run_motion()?;
            self.reference = Some(rebase(&d0, &di_old, &di)?);
            self.rebases += 1;
        }
        self.times.motion = us(t);
        let d0 = self.reference.get_or_insert_with(|| di.clone());
        let mut x_d = relative(&self.source, d0, &di)?;
        self.last_motion = Some(di);
        let t = Instant::now();
        if self.stitching {
            if let Some(st) = self.bundle.stitching.as_mut() {
                {
                    let (_, buf) = self.stitch_in.extract_tensor_mut();
                    stitching_input(&self.x_s, &x_d, buf);
                }
                let input = precision::input(&self.stitch_in, st.input_f16("input"))
                    .map_err(run_err(&st.path))?;
                let out = st
                    .session
                    .run(ort::inputs!["input" => input])
                    .map_err(|e| run_err(&st.path)(format!("inference: {e}")))?;
                let delta = precision::output_f32(&out[0])
                    .map_err(|e| run_err(&st.path)(format!("output: {e}")))?;
                x_d = apply_stitching(&x_d, &delta)?;
            }
        }
        if let Some(lip) = &self.lip_delta {
            x_d += lip;
        }
        self.times.stitching = us(t);
        let (_, kd) = self.kp_driving.extract_tensor_mut();
        to_row_major(&x_d, kd);
        Ok(Prepared::Face)
    }

    /// Sets the driving keypoints to the source's own: renders the robot at rest.
    pub fn prepare_rest(&mut self) {
        let (_, kd) = self.kp_driving.extract_tensor_mut();
        to_row_major(&self.x_s, kd);
    }

    /// Runs warping_spade on the prepared keypoints and writes the 512 x 512 RGB8 result into
    /// `dst` (rows `stride` bytes apart).
    pub fn render(&mut self, dst: &mut [u8], stride: usize) -> Result<(), WarpError> {
        let need = stride * (OUTPUT_PX - 1) + 3 * OUTPUT_PX;
        if dst.len() < need || stride < 3 * OUTPUT_PX {
            return Err(ImageError {
                width: OUTPUT_PX,
                height: OUTPUT_PX,
                stride,
                need,
                have: dst.len(),
            }
            .into());
        }
        let path = self.bundle.warping.path.clone();
        let t = Instant::now();
        let w = &self.bundle.warping;
        let e = run_err(&path);
        let feature = precision::input(&self.feature, w.input_f16("feature_3d")).map_err(&e)?;
        let kp_driving =
            precision::input(&self.kp_driving, w.input_f16("kp_driving")).map_err(&e)?;
        let kp_source = precision::input(&self.kp_source, w.input_f16("kp_source")).map_err(&e)?;
        let out = self
            .bundle
            .warping
            .session
            .run(ort::inputs![
                "feature_3d" => feature,
                "kp_driving" => kp_driving,
                "kp_source" => kp_source,
            ])
            .map_err(|e| run_err(&path)(format!("inference: {e}")))?;
        let img =
            precision::output_f32(&out[0]).map_err(|e| run_err(&path)(format!("output: {e}")))?;
        self.times.warping = us(t);
        let t = Instant::now();
        if img.len() != 3 * OUTPUT_PX * OUTPUT_PX {
            return Err(run_err(&path)(format!(
                "output has {} values, expected {}",
                img.len(),
                3 * OUTPUT_PX * OUTPUT_PX
            )));
        }
        match &self.paste {
            Some(p) => p.compose(&img, dst, stride),
            None => nchw_to_rgb8(&img, OUTPUT_PX, OUTPUT_PX, dst, stride),
        }
        self.times.output = us(t);
        Ok(())
    }

    /// Keypoints last handed to the warping network (row-major 21 x 3).
    pub fn driving_keypoints(&self) -> Vec<f32> {
        self.kp_driving.extract_tensor().1.to_vec()
    }

    pub fn source_keypoints(&self) -> &Keypoints {
        &self.x_s
    }

    pub fn stitching_enabled(&self) -> bool {
        self.stitching
    }
}
