//! RGB8 images as frames carry them (rows `stride` bytes apart) and the one resampling
//! primitive the warp stage needs: an affine map from output pixels to source pixels with
//! bilinear interpolation, black outside the source (cv2.warpAffine with INTER_LINEAR and a
//! zero border, which LivePortrait's cropping uses). Letterboxing for the detector and the
//! similarity crop of the face are both such maps.

use nalgebra::Matrix3;

/// A borrowed RGB8 image.
#[derive(Debug, Clone, Copy)]
pub struct Rgb<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("image {width}x{height} with stride {stride} needs {need} bytes, has {have}")]
pub struct ImageError {
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub need: usize,
    pub have: usize,
}

impl<'a> Rgb<'a> {
    /// Checks that `data` holds `height` rows of `stride >= 3 * width` bytes.
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<Rgb<'a>, ImageError> {
        let need = if height == 0 {
            0
        } else {
            stride * (height - 1) + 3 * width
        };
        if stride < 3 * width || data.len() < need || width == 0 || height == 0 {
            return Err(ImageError {
                width,
                height,
                stride,
                need,
                have: data.len(),
            });
        }
        Ok(Rgb {
            data,
            width,
            height,
            stride,
        })
    }

    /// Bilinear sample at pixel-index coordinates (pixel (i, j) has its centre at (j, i)),
    /// each tap outside the image counting as black.
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> [f32; 3] {
        let x0 = x.floor();
        let y0 = y.floor();
        let (fx, fy) = (x - x0, y - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let mut acc = [0f32; 3];
        for (dy, wy) in [(0i64, 1.0 - fy), (1, fy)] {
            let yy = y0 + dy;
            if wy == 0.0 || yy < 0 || yy >= self.height as i64 {
                continue;
            }
            let row = &self.data[yy as usize * self.stride..];
            for (dx, wx) in [(0i64, 1.0 - fx), (1, fx)] {
                let xx = x0 + dx;
                let w = wx * wy;
                if w == 0.0 || xx < 0 || xx >= self.width as i64 {
                    continue;
                }
                let p = &row[xx as usize * 3..xx as usize * 3 + 3];
                acc[0] += w * p[0] as f32;
                acc[1] += w * p[1] as f32;
                acc[2] += w * p[2] as f32;
            }
        }
        acc
    }
}

/// Tensor layouts the resampler writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `[3, h, w]` planes (LivePortrait's models).
    Nchw,
    /// `[h, w, 3]` interleaved (BlazeFace).
    Nhwc,
}

/// What each sampled byte value becomes: `value * scale + offset`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalize {
    pub scale: f32,
    pub offset: f32,
}

/// Fills an `out_w` x `out_h` float tensor: output pixel (u, v) samples the source at
/// `m * (u, v, 1)` (pixel indices) and stores the normalised value.
pub fn warp_affine(
    src: &Rgb<'_>,
    m: &Matrix3<f32>,
    (out_w, out_h): (usize, usize),
    layout: Layout,
    norm: Normalize,
    out: &mut [f32],
) {
    let Normalize { scale, offset } = norm;
    let plane = out_w * out_h;
    debug_assert_eq!(out.len(), 3 * plane);
    for v in 0..out_h {
        // Row start and per-column step of the source position.
        let (vf, mut x, mut y) = (v as f32, 0.0, 0.0);
        x += m[(0, 1)] * vf + m[(0, 2)];
        y += m[(1, 1)] * vf + m[(1, 2)];
        for u in 0..out_w {
            let uf = u as f32;
            let p = src.sample(x + m[(0, 0)] * uf, y + m[(1, 0)] * uf);
            let o = v * out_w + u;
            match layout {
                Layout::Nchw => {
                    for c in 0..3 {
                        out[c * plane + o] = p[c] * scale + offset;
                    }
                }
                Layout::Nhwc => {
                    for c in 0..3 {
                        out[o * 3 + c] = p[c] * scale + offset;
                    }
                }
            }
        }
    }
}

/// The affine map of a letterbox: the image scaled to fit `size` x `size` (aspect kept),
/// centred, black bars. Returns the map (output -> image pixel indices), the scale (output px
/// per image px) and the offset of the image inside the square (output px).
pub fn letterbox(width: usize, height: usize, size: usize) -> (Matrix3<f32>, f32, [f32; 2]) {
    let s = size as f32 / width.max(height) as f32;
    let ox = (size as f32 - width as f32 * s) / 2.0;
    let oy = (size as f32 - height as f32 * s) / 2.0;
    // Output pixel centre u + 0.5 -> image continuous (u + 0.5 - ox) / s -> index - 0.5.
    let m = Matrix3::new(
        1.0 / s,
        0.0,
        (0.5 - ox) / s - 0.5,
        0.0,
        1.0 / s,
        (0.5 - oy) / s - 0.5,
        0.0,
        0.0,
        1.0,
    );
    (m, s, [ox, oy])
}

/// Writes a `[3, h, w]` float tensor in 0..1 as RGB8 rows (`stride` bytes apart), rounding and
/// clamping. This is where the warping network's output lands in the frame sample.
pub fn nchw_to_rgb8(src: &[f32], width: usize, height: usize, dst: &mut [u8], stride: usize) {
    let plane = width * height;
    for y in 0..height {
        let row = &mut dst[y * stride..y * stride + 3 * width];
        for x in 0..width {
            let o = y * width + x;
            for c in 0..3 {
                let v = src[c * plane + o] * 255.0;
                row[x * 3 + c] = if v.is_nan() {
                    0
                } else {
                    v.round().clamp(0.0, 255.0) as u8
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_map_reproduces_pixels_and_outside_is_black() {
        let data: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        let img = Rgb::new(&data, 4, 3, 12).unwrap();
        let mut out = vec![0f32; 36];
        warp_affine(
            &img,
            &Matrix3::identity(),
            (4, 3),
            Layout::Nhwc,
            Normalize {
                scale: 1.0,
                offset: 0.0,
            },
            &mut out,
        );
        for (a, b) in out.iter().zip(&data) {
            assert_eq!(*a, *b as f32);
        }
        assert_eq!(img.sample(-1.0, 0.0), [0.0; 3]);
        assert_eq!(img.sample(0.5, 0.0)[0], (0.0 + 3.0 * 7.0) / 2.0);
        assert!(Rgb::new(&data, 5, 3, 12).is_err());
    }

    #[test]
    fn letterbox_centres_a_wide_image() {
        let (m, s, off) = letterbox(200, 100, 128);
        assert!((s - 0.64).abs() < 1e-6);
        assert_eq!(off, [0.0, 32.0]);
        // Output row 32 + 0.5 px maps to the image's top edge (continuous 0 = index -0.5).
        let p = m * nalgebra::Vector3::new(0.0, 32.0, 1.0);
        assert!((p.y - (0.5 / s - 0.5)).abs() < 1e-5, "{p}");
        let p = m * nalgebra::Vector3::new(127.0, 0.0, 1.0);
        assert!((p.x - (127.5 / s - 0.5)).abs() < 1e-4);
    }

    #[test]
    fn nchw_round_trip_clamps() {
        let src = [0.0, 1.0, 2.0, -1.0, 0.5, f32::NAN];
        let mut dst = [9u8; 6];
        nchw_to_rgb8(&src, 2, 1, &mut dst, 6);
        assert_eq!(dst, [0, 255, 128, 255, 0, 0]);
    }
}
