//! The driving face's similarity crop: LivePortrait crops the driving frame around the face
//! (scale 2.2, vx 0, vy -0.1 of the face size), rotated so that the eyes are level, and resizes
//! it to the models' 256 x 256. LivePortrait measures the face from its 203 landmarks; x2c uses
//! BlazeFace's box (tight: brows to mouth) for the size and its eye keypoints for the angle,
//! so the crop frames the face comparably. The box is smoothed across frames so that detector
//! jitter does not show up as head motion.

use nalgebra::{Matrix3, Rotation2, Vector2};

use crate::blazeface::Face;

/// LivePortrait's driving-crop parameters.
pub const DRIVING_SCALE: f32 = 2.2;
pub const DRIVING_VX: f32 = 0.0;
pub const DRIVING_VY: f32 = -0.1;
/// Side of the models' input (px).
pub const CROP_PX: usize = 256;

/// A square crop in image pixels (continuous coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropBox {
    pub center: Vector2<f32>,
    /// Side of the square (px).
    pub size_px: f32,
    /// Rotation of the crop's x axis against the image's (rad; positive turns x towards y).
    pub angle_rad: f32,
}

impl CropBox {
    /// LivePortrait's rule on a detected face: side = `scale * max(box w, h)`, rotated to level
    /// the eyes, centre shifted by `(vx, vy) * side` along the crop's own axes.
    pub fn from_face(face: &Face, scale: f32, vx: f32, vy: f32) -> CropBox {
        let [re, le] = [face.keypoints[0], face.keypoints[1]];
        // The subject's right eye is on the image's left: right -> left eye points along +x.
        let eye = Vector2::new(le[0] - re[0], le[1] - re[1]);
        let angle_rad = if eye.norm() > 1e-3 {
            eye.y.atan2(eye.x)
        } else {
            0.0
        };
        let size_px = scale * face.width().max(face.height());
        let rot = Rotation2::new(angle_rad);
        let c = face.center();
        let center = Vector2::new(c[0], c[1]) + rot * Vector2::new(vx, vy) * size_px;
        CropBox {
            center,
            size_px,
            angle_rad,
        }
    }

    /// The driving crop of a face.
    pub fn driving(face: &Face) -> CropBox {
        CropBox::from_face(face, DRIVING_SCALE, DRIVING_VX, DRIVING_VY)
    }

    /// Map from crop pixel indices (`out_px` x `out_px`) to image pixel indices.
    pub fn to_image(&self, out_px: usize) -> Matrix3<f32> {
        let k = self.size_px / out_px as f32;
        let half = out_px as f32 / 2.0;
        // index -> crop continuous centred: (u + 0.5 - half); scale; rotate; move; -> index.
        let to_centred = Matrix3::new(1.0, 0.0, 0.5 - half, 0.0, 1.0, 0.5 - half, 0.0, 0.0, 1.0);
        let scale = Matrix3::new(k, 0.0, 0.0, 0.0, k, 0.0, 0.0, 0.0, 1.0);
        let (s, c) = self.angle_rad.sin_cos();
        let rot = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        let place = Matrix3::new(
            1.0,
            0.0,
            self.center.x - 0.5,
            0.0,
            1.0,
            self.center.y - 0.5,
            0.0,
            0.0,
            1.0,
        );
        place * rot * scale * to_centred
    }
}

/// Exponential smoothing of the crop box across frames. A jump of more than half the box (a
/// different face, or the performer moved fast) restarts it, so the crop never lags far.
#[derive(Debug, Clone)]
pub struct CropSmoother {
    /// Weight of the previous box (0 = follow every detection).
    pub keep: f32,
    state: Option<CropBox>,
}

impl CropSmoother {
    pub fn new(keep: f32) -> CropSmoother {
        CropSmoother {
            keep: keep.clamp(0.0, 0.95),
            state: None,
        }
    }

    pub fn reset(&mut self) {
        self.state = None;
    }

    pub fn update(&mut self, b: CropBox) -> CropBox {
        let next = match self.state {
            Some(p) if (b.center - p.center).norm() <= 0.5 * p.size_px => {
                let k = self.keep;
                let mix = |a: f32, b: f32| k * a + (1.0 - k) * b;
                // Shortest way round for the angle.
                let d = (b.angle_rad - p.angle_rad)
                    .sin()
                    .atan2((b.angle_rad - p.angle_rad).cos());
                CropBox {
                    center: p.center * k + b.center * (1.0 - k),
                    size_px: mix(p.size_px, b.size_px),
                    angle_rad: p.angle_rad + (1.0 - k) * d,
                }
            }
            _ => b,
        };
        self.state = Some(next);
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn face(cx: f32, cy: f32, w: f32, tilt: f32) -> Face {
        let (s, c) = tilt.sin_cos();
        let e = 0.2 * w;
        Face {
            bbox: [cx - w / 2.0, cy - w / 2.0, cx + w / 2.0, cy + w / 2.0],
            score: 0.9,
            keypoints: [
                [cx - e * c, cy - e * s - 0.1 * w],
                [cx + e * c, cy + e * s - 0.1 * w],
                [cx, cy],
                [cx, cy + 0.2 * w],
                [cx - 0.4 * w, cy],
                [cx + 0.4 * w, cy],
            ],
        }
    }

    #[test]
    fn level_face_crop_is_scaled_and_shifted_up() {
        let b = CropBox::driving(&face(100.0, 80.0, 50.0, 0.0));
        assert!(b.angle_rad.abs() < 1e-6);
        assert!((b.size_px - 110.0).abs() < 1e-4);
        assert!((b.center.x - 100.0).abs() < 1e-4);
        assert!(
            (b.center.y - (80.0 - 11.0)).abs() < 1e-4,
            "vy -0.1 moves up"
        );
        let m = b.to_image(CROP_PX);
        // The crop's centre (between pixels 127 and 128) lands on the box centre.
        let p = m * Vector3::new(127.5, 127.5, 1.0);
        assert!(
            (p.x - (100.0 - 0.5)).abs() < 1e-3 && (p.y - (69.0 - 0.5)).abs() < 1e-3,
            "{p}"
        );
        // Corner pixel centre: half a crop pixel inside the box.
        let p = m * Vector3::new(0.0, 0.0, 1.0);
        let k = 110.0 / 256.0;
        assert!((p.x - (100.0 - 55.0 + 0.5 * k - 0.5)).abs() < 1e-3, "{p}");
    }

    #[test]
    fn tilted_face_rotates_the_crop() {
        let t = 0.3f32;
        let b = CropBox::driving(&face(200.0, 200.0, 60.0, t));
        assert!((b.angle_rad - t).abs() < 1e-5);
        // vy shifts along the crop's own (rotated) up axis.
        let shift = b.center - Vector2::new(200.0, 200.0);
        let want = Rotation2::new(t) * Vector2::new(0.0, -0.1 * 132.0);
        assert!((shift - want).norm() < 1e-3, "{shift} vs {want}");
        // The crop's x axis follows the eyes.
        let m = b.to_image(CROP_PX);
        let a = m * Vector3::new(0.0, 100.0, 1.0);
        let c = m * Vector3::new(10.0, 100.0, 1.0);
        assert!(((c.y - a.y).atan2(c.x - a.x) - t).abs() < 1e-5);
    }

    #[test]
    fn smoother_follows_small_moves_and_restarts_on_jumps() {
        let mut s = CropSmoother::new(0.5);
        let a = CropBox::driving(&face(100.0, 100.0, 50.0, 0.0));
        assert_eq!(s.update(a), a);
        let b = CropBox::driving(&face(110.0, 100.0, 50.0, 0.0));
        let m = s.update(b);
        assert!((m.center.x - 105.0).abs() < 1e-4);
        let far = CropBox::driving(&face(400.0, 100.0, 50.0, 0.0));
        assert_eq!(s.update(far), far);
    }
}
