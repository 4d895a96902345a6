//! LivePortrait's own face framing, with the face models FasterLivePortrait ships in its
//! `liveportrait_onnx/` folder: a face detector (insightface's SCRFD, `retinaface_det_static.onnx`),
//! 106 landmarks from the detected box (insightface's 2d106det, `face_2dpose_106_static.onnx`)
//! and LivePortrait's 203 landmarks from those (`landmark.onnx`). The driving crop is then
//! LivePortrait's landmark rule ([`CropBox::from_landmarks`]) instead of BlazeFace's box mapped
//! through measured factors, and the 203 points give the lip ratio for lip normalisation.
//!
//! Facts of those exports (as FasterLivePortrait and LivePortrait run them; docs/warp.md):
//! * detector: input `input.1` 1x3x512x512, RGB, `(x - 127.5) / 128`; the frame is resized with
//!   its aspect ratio kept and placed at the top-left of a black square; nine outputs by
//!   position: scores, box distances, keypoint distances, each for strides 8, 16, 32; two
//!   anchors per cell, centres `(x * stride, y * stride)` row-major; a box is the centre minus /
//!   plus the distances times the stride; score >= 0.5, greedy NMS at IoU 0.4; the largest face
//!   wins.
//! * 106 points: an unrotated 192 crop centred on the box, side 1.5 x its larger side, RGB
//!   0..255; the output's last 106 (x, y) pairs are in -1..1 of the crop.
//! * 203 points: a 224 crop from the 106 points by the landmark rule (scale 1.5, vy -0.1,
//!   rotated with the face), RGB 0..1; output 2 holds 203 (x, y) pairs in 0..1 of the crop.
//!
//! x2c runs the detector on every frame (FasterLivePortrait tracks from the previous frame's
//! 203 points and never re-detects); a face that leaves and comes back is found again.
//!
//! Coordinates are continuous image pixels, as everywhere in this crate.

use std::path::Path;

use ort::value::Tensor;

use crate::blazeface::Face;
use crate::bundle::{load_one, BundleError, Loaded, FACE_SPECS};
use crate::crop::CropBox;
use crate::error::WarpError;
use crate::image::{warp_affine, Layout, Normalize, Rgb};
use crate::precision;
use crate::session::RunOptions;

const DET_PX: usize = 512;
const DET_STRIDES: [usize; 3] = [8, 16, 32];
const DET_ANCHORS: usize = 2;
/// FasterLivePortrait's detector thresholds.
pub const DET_THRESHOLD: f32 = 0.5;
pub const DET_NMS_IOU: f32 = 0.4;
const P106_PX: usize = 192;
const P106_SCALE: f32 = 1.5;
const L203_PX: usize = 224;
const L203_SCALE: f32 = 1.5;
const L203_VY: f32 = -0.1;

/// One face as the three models see it (image pixels).
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkFace {
    /// The detector's box `[x0, y0, x1, y1]` and score.
    pub bbox: [f32; 4],
    pub score: f32,
    /// The detector's five points: the image-left eye, the image-right eye, the nose, the
    /// image-left and image-right mouth corners.
    pub kps: [[f32; 2]; 5],
    pub pts106: Vec<[f32; 2]>,
    pub pts203: Vec<[f32; 2]>,
}

impl LandmarkFace {
    /// The same face in BlazeFace's terms (box, score, six keypoints; the ears are the box's
    /// sides at eye height), for what reports faces.
    pub fn as_face(&self) -> Face {
        let [le, re, nose, ml, mr] = self.kps;
        let eye_y = (le[1] + re[1]) / 2.0;
        Face {
            bbox: self.bbox,
            score: self.score,
            keypoints: [
                le,
                re,
                nose,
                [(ml[0] + mr[0]) / 2.0, (ml[1] + mr[1]) / 2.0],
                [self.bbox[0], eye_y],
                [self.bbox[2], eye_y],
            ],
        }
    }

    /// LivePortrait's lip-open ratio: the lips' inner gap over the mouth's width (points 90,
    /// 102 and 48, 66 of the 203).
    pub fn lip_ratio(&self) -> f32 {
        let d = |a: usize, b: usize| {
            let (p, q) = (self.pts203[a], self.pts203[b]);
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()
        };
        d(90, 102) / (d(48, 66) + 1e-6)
    }
}

/// A detection before NMS (input pixels of the detector).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub bbox: [f32; 4],
    pub score: f32,
    pub kps: [[f32; 2]; 5],
}

/// Decodes the detector's nine outputs (`scores`, `boxes`, `kps`, one per stride) at `threshold`.
pub fn decode_scrfd(
    scores: &[&[f32]; 3],
    boxes: &[&[f32]; 3],
    kps: &[&[f32]; 3],
    threshold: f32,
) -> Vec<Detection> {
    let mut out = Vec::new();
    for (si, &stride) in DET_STRIDES.iter().enumerate() {
        let n = DET_PX / stride;
        let s = stride as f32;
        for idx in 0..n * n * DET_ANCHORS {
            let score = scores[si][idx];
            if score.is_nan() || score < threshold {
                continue;
            }
            let cell = idx / DET_ANCHORS;
            let (cx, cy) = ((cell % n) as f32 * s, (cell / n) as f32 * s);
            let b = &boxes[si][idx * 4..idx * 4 + 4];
            let k = &kps[si][idx * 10..idx * 10 + 10];
            let mut p = [[0f32; 2]; 5];
            for (j, q) in p.iter_mut().enumerate() {
                *q = [cx + k[2 * j] * s, cy + k[2 * j + 1] * s];
            }
            out.push(Detection {
                bbox: [cx - b[0] * s, cy - b[1] * s, cx + b[2] * s, cy + b[3] * s],
                score,
                kps: p,
            });
        }
    }
    out
}

fn area(b: &[f32; 4]) -> f32 {
    (b[2] - b[0] + 1.0).max(0.0) * (b[3] - b[1] + 1.0).max(0.0)
}

/// Greedy NMS (insightface's: areas with the +1 pixel convention), best score first.
pub fn nms(mut dets: Vec<Detection>, iou: f32) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut keep: Vec<Detection> = Vec::new();
    for d in dets {
        let overlaps = keep.iter().any(|k| {
            let w = (k.bbox[2].min(d.bbox[2]) - k.bbox[0].max(d.bbox[0]) + 1.0).max(0.0);
            let h = (k.bbox[3].min(d.bbox[3]) - k.bbox[1].max(d.bbox[1]) + 1.0).max(0.0);
            let inter = w * h;
            inter / (area(&k.bbox) + area(&d.bbox) - inter) > iou
        });
        if !overlaps {
            keep.push(d);
        }
    }
    keep
}

/// The three face models, loaded.
pub struct LandmarkModels {
    det: Loaded,
    p106: Loaded,
    l203: Loaded,
    det_in: Tensor<f32>,
    p106_in: Tensor<f32>,
    l203_in: Tensor<f32>,
    pub threshold: f32,
}

fn tensor(dims: &[usize]) -> Tensor<f32> {
    let n = dims.iter().product();
    // Infallible for these fixed, positive shapes.
    Tensor::from_array((dims.to_vec(), vec![0f32; n])).expect("a fixed-size tensor")
}

fn run_err(l: &Loaded) -> impl Fn(String) -> WarpError {
    let model = l.path.display().to_string();
    move |msg| WarpError::Run {
        model: model.clone(),
        msg,
    }
}

impl LandmarkModels {
    /// The face models of `dir`: None when the bundle has none of them; a partial set or a
    /// wrong file is an error.
    pub fn load(dir: &Path, opts: RunOptions) -> Result<Option<LandmarkModels>, BundleError> {
        let present: Vec<&str> = FACE_SPECS
            .iter()
            .map(|s| s.file)
            .filter(|f| dir.join(f).is_file())
            .collect();
        if present.is_empty() {
            return Ok(None);
        }
        if present.len() < FACE_SPECS.len() {
            let missing: Vec<&str> = FACE_SPECS
                .iter()
                .map(|s| s.file)
                .filter(|f| !present.contains(f))
                .collect();
            return Err(BundleError::PartialFaceModels {
                dir: dir.to_path_buf(),
                present: present.join(", "),
                missing: missing.join(", "),
            });
        }
        let one = |i: usize| -> Result<Loaded, BundleError> {
            load_one(dir, &FACE_SPECS[i], opts)?.ok_or_else(|| BundleError::Missing {
                path: dir.join(FACE_SPECS[i].file),
                file: FACE_SPECS[i].file,
            })
        };
        Ok(Some(LandmarkModels {
            det: one(0)?,
            p106: one(1)?,
            l203: one(2)?,
            det_in: tensor(&[1, 3, DET_PX, DET_PX]),
            p106_in: tensor(&[1, 3, P106_PX, P106_PX]),
            l203_in: tensor(&[1, 3, L203_PX, L203_PX]),
            threshold: DET_THRESHOLD,
        }))
    }

    /// The largest face of `img` with its 106 and 203 landmarks, or None.
    pub fn find(&mut self, img: &Rgb<'_>) -> Result<Option<LandmarkFace>, WarpError> {
        let Some(d) = self.detect(img)? else {
            return Ok(None);
        };
        let pts106 = self.landmarks106(img, &d.bbox)?;
        let pts203 = self.landmarks203(img, &pts106)?;
        Ok(Some(LandmarkFace {
            bbox: d.bbox,
            score: d.score,
            kps: d.kps,
            pts106,
            pts203,
        }))
    }

    fn detect(&mut self, img: &Rgb<'_>) -> Result<Option<Detection>, WarpError> {
        // Aspect kept, top-left, black elsewhere; one scale back for both axes (det_scale).
        let (w, h) = (img.width as f32, img.height as f32);
        let (nw, nh) = if h / w > 1.0 {
            ((DET_PX as f32 * w / h).floor(), DET_PX as f32)
        } else {
            (DET_PX as f32, (DET_PX as f32 * h / w).floor())
        };
        let (sx, sy) = (nw / w, nh / h);
        // Input pixel index u -> image continuous (u + 0.5) / sx -> index - 0.5.
        let m = nalgebra::Matrix3::new(
            1.0 / sx,
            0.0,
            0.5 / sx - 0.5,
            0.0,
            1.0 / sy,
            0.5 / sy - 0.5,
            0.0,
            0.0,
            1.0,
        );
        {
            let (_, buf) = self.det_in.extract_tensor_mut();
            warp_affine(
                img,
                &m,
                (DET_PX, DET_PX),
                Layout::Nchw,
                Normalize {
                    scale: 1.0 / 128.0,
                    offset: -127.5 / 128.0,
                },
                buf,
            );
            // Outside the resized image the detector sees black (-127.5 / 128), not a blend:
            // only the padding (right columns, bottom rows) is touched.
            let (cols, rows) = (nw as usize, nh as usize);
            let black = -127.5 / 128.0;
            for plane in buf.chunks_exact_mut(DET_PX * DET_PX) {
                for (v, row) in plane.chunks_exact_mut(DET_PX).enumerate() {
                    let from = if v >= rows { 0 } else { cols.min(DET_PX) };
                    row[from..].fill(black);
                }
            }
        }
        let e = run_err(&self.det);
        let input = precision::input(&self.det_in, self.det.input_f16("input.1")).map_err(&e)?;
        let out = self
            .det
            .session
            .run(ort::inputs!["input.1" => input])
            .map_err(|x| e(format!("inference: {x}")))?;
        let mut vals = Vec::with_capacity(9);
        for i in 0..9 {
            vals.push(precision::output_f32(&out[i]).map_err(|x| e(format!("output {i}: {x}")))?);
        }
        for (i, v) in vals.iter().enumerate() {
            let n = DET_PX / DET_STRIDES[i % 3];
            let want = n * n * DET_ANCHORS * [1, 4, 10][i / 3];
            if v.len() != want {
                return Err(e(format!(
                    "output {i} has {} values, expected {want}",
                    v.len()
                )));
            }
        }
        let dets = decode_scrfd(
            &[&vals[0], &vals[1], &vals[2]],
            &[&vals[3], &vals[4], &vals[5]],
            &[&vals[6], &vals[7], &vals[8]],
            self.threshold,
        );
        let best = nms(dets, DET_NMS_IOU)
            .into_iter()
            .max_by(|a, b| area(&a.bbox).total_cmp(&area(&b.bbox)));
        // Back to image pixels (FasterLivePortrait divides by the vertical scale).
        Ok(best.map(|d| {
            let back = |p: f32| p / sy;
            Detection {
                bbox: d.bbox.map(back),
                score: d.score,
                kps: d.kps.map(|q| q.map(back)),
            }
        }))
    }

    fn landmarks106(&mut self, img: &Rgb<'_>, bbox: &[f32; 4]) -> Result<Vec<[f32; 2]>, WarpError> {
        let side = P106_SCALE * (bbox[2] - bbox[0]).max(bbox[3] - bbox[1]);
        let crop = CropBox {
            center: nalgebra::Vector2::new((bbox[0] + bbox[2]) / 2.0, (bbox[1] + bbox[3]) / 2.0),
            size_px: side,
            angle_rad: 0.0,
        };
        {
            let (_, buf) = self.p106_in.extract_tensor_mut();
            warp_affine(
                img,
                &crop.to_image(P106_PX),
                (P106_PX, P106_PX),
                Layout::Nchw,
                Normalize {
                    scale: 1.0,
                    offset: 0.0,
                },
                buf,
            );
        }
        let e = run_err(&self.p106);
        let input = precision::input(&self.p106_in, self.p106.input_f16("data")).map_err(&e)?;
        let out = self
            .p106
            .session
            .run(ort::inputs!["data" => input])
            .map_err(|x| e(format!("inference: {x}")))?;
        let v = precision::output_f32(&out[0]).map_err(|x| e(format!("output: {x}")))?;
        if v.len() < 212 || v.len() % 2 != 0 {
            return Err(e(format!("output has {} values, expected 212", v.len())));
        }
        let half = P106_PX as f32 / 2.0;
        Ok(v[v.len() - 212..]
            .chunks_exact(2)
            .map(|p| crop.crop_to_image([(p[0] + 1.0) * half, (p[1] + 1.0) * half], P106_PX))
            .collect())
    }

    fn landmarks203(
        &mut self,
        img: &Rgb<'_>,
        pts106: &[[f32; 2]],
    ) -> Result<Vec<[f32; 2]>, WarpError> {
        let crop = CropBox::from_landmarks(pts106, L203_SCALE, 0.0, L203_VY, true);
        {
            let (_, buf) = self.l203_in.extract_tensor_mut();
            warp_affine(
                img,
                &crop.to_image(L203_PX),
                (L203_PX, L203_PX),
                Layout::Nchw,
                Normalize {
                    scale: 1.0 / 255.0,
                    offset: 0.0,
                },
                buf,
            );
        }
        let e = run_err(&self.l203);
        let input = precision::input(&self.l203_in, self.l203.input_f16("input")).map_err(&e)?;
        let out = self
            .l203
            .session
            .run(ort::inputs!["input" => input])
            .map_err(|x| e(format!("inference: {x}")))?;
        if out.len() < 3 {
            return Err(e(format!("{} outputs, expected 3", out.len())));
        }
        let v = precision::output_f32(&out[2]).map_err(|x| e(format!("output 2: {x}")))?;
        if v.len() != 406 {
            return Err(e(format!("output 2 has {} values, expected 406", v.len())));
        }
        let n = L203_PX as f32;
        Ok(v.chunks_exact(2)
            .map(|p| crop.crop_to_image([p[0] * n, p[1] * n], L203_PX))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scrfd_decoding_places_anchors_by_stride_and_nms_keeps_the_best() {
        let n16 = DET_PX / 16;
        let mut sc = [vec![0f32; 8192], vec![0f32; 2048], vec![0f32; 512]];
        let mut bx = [
            vec![0f32; 8192 * 4],
            vec![0f32; 2048 * 4],
            vec![0f32; 512 * 4],
        ];
        let kp = [
            vec![0f32; 8192 * 10],
            vec![0f32; 2048 * 10],
            vec![0f32; 512 * 10],
        ];
        // Stride 16, cell (x 10, y 5), second anchor: centre (160, 80).
        let idx = (5 * n16 + 10) * 2 + 1;
        sc[1][idx] = 0.9;
        bx[1][idx * 4..idx * 4 + 4].copy_from_slice(&[2.0, 1.0, 3.0, 4.0]);
        // A weaker overlapping one at the next anchor of the same cell.
        sc[1][idx - 1] = 0.6;
        bx[1][(idx - 1) * 4..idx * 4].copy_from_slice(&[2.0, 1.0, 3.0, 4.0]);
        fn r(v: &[Vec<f32>; 3]) -> [&[f32]; 3] {
            [&v[0][..], &v[1][..], &v[2][..]]
        }
        let dets = decode_scrfd(&r(&sc), &r(&bx), &r(&kp), DET_THRESHOLD);
        assert_eq!(dets.len(), 2);
        let kept = nms(dets, DET_NMS_IOU);
        assert_eq!(kept.len(), 1);
        assert_eq!(kept[0].score, 0.9);
        assert_eq!(
            kept[0].bbox,
            [160.0 - 32.0, 80.0 - 16.0, 160.0 + 48.0, 80.0 + 64.0]
        );
        assert_eq!(kept[0].kps[0], [160.0, 80.0]);
    }
}
