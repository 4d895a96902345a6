//! Frame -> model input, exactly as `docs/model-contract.md` specifies: a bilinear resize with
//! half-pixel centres (torch `align_corners=False`, no antialiasing) or an area resize (box
//! mean), channel reorder, scale, per-channel mean/std, NCHW float32. The frame is read in
//! place (from shared memory); the only writes are into the model's input tensor and, for the
//! area resize, one reused row buffer of `src_w x 3` floats. Training (`train/`) implements
//! the same steps.

use x2c_shared::contract::{ChannelOrder, InputSpec, Resize};

/// Precomputed sampling tables for one (source size -> model size, resize mode) triple.
#[derive(Debug, Clone)]
pub struct Resampler {
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    kind: Tables,
}

#[derive(Debug, Clone)]
enum Tables {
    /// Per output column/row: left source index, right source index, weight of the right one.
    Bilinear {
        xs: Vec<(usize, usize, f32)>,
        ys: Vec<(usize, usize, f32)>,
    },
    Area(AreaTables),
}

#[derive(Debug, Clone)]
struct AreaTables {
    /// Per output column/row: first source index and the weights of the source pixels from
    /// there on (overlap with the output box / box width; they sum to 1).
    xs: Vec<(usize, Vec<f32>)>,
    ys: Vec<(usize, Vec<f32>)>,
    /// One output row's weighted sum of source rows, `src_w x 3`; kept so that a frame costs
    /// no allocation.
    row: Vec<f32>,
}

/// The channel order and `(x * scale - mean) / std`, folded into `x * a + b` per output
/// channel `c`, which reads source channel `src_ch[c]`.
struct Norm {
    src_ch: [usize; 3],
    a: [f32; 3],
    b: [f32; 3],
}

impl AreaTables {
    /// Separable box means: the weighted source rows of each output row into `row`, then the
    /// weighted columns of `row`.
    fn run(&mut self, frame: &[u8], stride: usize, n: &Norm, out: &mut [f32]) {
        let (dst_w, width) = (self.xs.len(), self.row.len());
        let plane = dst_w * self.ys.len();
        for (oy, (y0, wy)) in self.ys.iter().enumerate() {
            self.row.iter_mut().for_each(|v| *v = 0.0);
            for (k, &w) in wy.iter().enumerate() {
                let src = &frame[(y0 + k) * stride..(y0 + k) * stride + width];
                for (r, &p) in self.row.iter_mut().zip(src) {
                    *r += w * p as f32;
                }
            }
            for (ox, (x0, wx)) in self.xs.iter().enumerate() {
                let o = oy * dst_w + ox;
                for c in 0..3 {
                    let s = n.src_ch[c];
                    let v: f32 = wx
                        .iter()
                        .enumerate()
                        .map(|(k, &w)| w * self.row[(x0 + k) * 3 + s])
                        .sum();
                    out[c * plane + o] = v * n.a[c] + n.b[c];
                }
            }
        }
    }
}

fn axis(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f32 / dst as f32;
    (0..dst)
        .map(|i| {
            let s = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(src - 1);
            let i1 = (i0 + 1).min(src - 1);
            (i0, i1, s - i0 as f32)
        })
        .collect()
}

/// Output box `i` covers source `[i * src / dst, (i + 1) * src / dst)`; source pixel `k`
/// covers `[k, k + 1)`. Computed in f64 (as train/x2c_train/preprocess.py `area_matrix`), kept
/// as f32.
fn area_axis(src: usize, dst: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|i| {
            let (a, b) = (i as f64 * scale, (i + 1) as f64 * scale);
            let k0 = a.floor() as usize;
            let k1 = (b.ceil() as usize).min(src);
            let w = (k0..k1)
                .map(|k| ((b.min(k as f64 + 1.0) - a.max(k as f64)) / scale) as f32)
                .collect();
            (k0, w)
        })
        .collect()
}

impl Resampler {
    pub fn new(
        src_w: usize,
        src_h: usize,
        dst_w: usize,
        dst_h: usize,
        resize: Resize,
    ) -> Resampler {
        let kind = match resize {
            Resize::Bilinear => Tables::Bilinear {
                xs: axis(src_w, dst_w),
                ys: axis(src_h, dst_h),
            },
            Resize::Area => Tables::Area(AreaTables {
                xs: area_axis(src_w, dst_w),
                ys: area_axis(src_h, dst_h),
                row: vec![0.0; src_w * 3],
            }),
        };
        Resampler {
            src_w,
            src_h,
            dst_w,
            dst_h,
            kind,
        }
    }

    /// Whether these tables are for a frame of this size and this resize mode.
    pub fn matches(&self, src_w: usize, src_h: usize, resize: Resize) -> bool {
        let kind = match self.kind {
            Tables::Bilinear { .. } => Resize::Bilinear,
            Tables::Area(_) => Resize::Area,
        };
        self.src_w == src_w && self.src_h == src_h && kind == resize
    }

    /// Writes the normalised NCHW tensor of one RGB8 frame into `out` (3 * dst_h * dst_w).
    pub fn run(&mut self, frame: &[u8], stride: usize, spec: &InputSpec, out: &mut [f32]) {
        let plane = self.dst_w * self.dst_h;
        debug_assert_eq!(out.len(), 3 * plane);
        let src_ch = match spec.channel_order {
            ChannelOrder::Rgb => [0usize, 1, 2],
            ChannelOrder::Bgr => [2usize, 1, 0],
        };
        let mut n = Norm {
            src_ch,
            a: [0.0; 3],
            b: [0.0; 3],
        };
        for c in 0..3 {
            n.a[c] = spec.scale / spec.std[c];
            n.b[c] = -spec.mean[c] / spec.std[c];
        }
        let (xs, ys) = match &mut self.kind {
            Tables::Bilinear { xs, ys } => (xs, ys),
            Tables::Area(t) => return t.run(frame, stride, &n, out),
        };
        for (oy, &(y0, y1, wy)) in ys.iter().enumerate() {
            let r0 = &frame[y0 * stride..];
            let r1 = &frame[y1 * stride..];
            for (ox, &(x0, x1, wx)) in xs.iter().enumerate() {
                let o = oy * self.dst_w + ox;
                for c in 0..3 {
                    let s = n.src_ch[c];
                    let p00 = r0[x0 * 3 + s] as f32;
                    let p01 = r0[x1 * 3 + s] as f32;
                    let p10 = r1[x0 * 3 + s] as f32;
                    let p11 = r1[x1 * 3 + s] as f32;
                    let top = p00 + (p01 - p00) * wx;
                    let bot = p10 + (p11 - p10) * wx;
                    let v = top + (bot - top) * wy;
                    out[c * plane + o] = v * n.a[c] + n.b[c];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use x2c_shared::contract::ModelContract;

    fn spec() -> InputSpec {
        ModelContract::canonical("t", false, "x", 2, 2).input
    }

    /// No normalisation and no 1/255 scaling: outputs are the resampled byte values.
    fn raw_spec() -> InputSpec {
        InputSpec {
            mean: [0.0; 3],
            std: [1.0; 3],
            scale: 1.0,
            ..spec()
        }
    }

    #[test]
    fn identity_size_is_exact_normalisation() {
        let s = InputSpec {
            mean: [0.0; 3],
            std: [1.0; 3],
            ..spec()
        };
        let frame: Vec<u8> = vec![255, 0, 0, 0, 255, 0, 0, 0, 255, 51, 102, 153];
        let mut r = Resampler::new(2, 2, 2, 2, Resize::Bilinear);
        let mut out = vec![0f32; 12];
        r.run(&frame, 6, &s, &mut out);
        // R plane, G plane, B plane
        let expect = [1.0, 0.0, 0.0, 0.2, 0.0, 1.0, 0.0, 0.4, 0.0, 0.0, 1.0, 0.6];
        for (o, e) in out.iter().zip(expect) {
            assert!((o - e).abs() < 1e-6, "{out:?}");
        }
    }

    #[test]
    fn bgr_swaps_planes() {
        let s = InputSpec {
            mean: [0.0; 3],
            std: [1.0; 3],
            channel_order: ChannelOrder::Bgr,
            ..spec()
        };
        let frame: Vec<u8> = vec![255, 0, 0, 255, 0, 0, 255, 0, 0, 255, 0, 0];
        let mut out = vec![0f32; 12];
        Resampler::new(2, 2, 2, 2, Resize::Bilinear).run(&frame, 6, &s, &mut out);
        assert!(out[..8].iter().all(|&v| v == 0.0) && out[8..].iter().all(|&v| v == 1.0));
    }

    #[test]
    fn downscale_by_two_averages_pairs() {
        // 4x1 -> 2x1 with half-pixel centres samples at 0.5 and 2.5: the mean of each pair.
        let s = raw_spec();
        let mut frame = Vec::new();
        for v in [0u8, 100, 200, 250] {
            frame.extend_from_slice(&[v, v, v]);
        }
        let mut out = vec![0f32; 6];
        Resampler::new(4, 1, 2, 1, Resize::Bilinear).run(&frame, 12, &s, &mut out);
        assert_eq!(&out[..2], &[50.0, 225.0]);
    }

    #[test]
    fn area_averages_whole_boxes_and_splits_partial_pixels() {
        let s = raw_spec();
        let mut frame = Vec::new();
        for v in [0u8, 100, 200, 250, 10, 20] {
            frame.extend_from_slice(&[v, v, v]);
        }
        // 6 -> 2: boxes of three pixels.
        let mut out = vec![0f32; 6];
        Resampler::new(6, 1, 2, 1, Resize::Area).run(&frame, 18, &s, &mut out);
        assert!(
            (out[0] - 100.0).abs() < 1e-4 && (out[1] - 280.0 / 3.0).abs() < 1e-4,
            "{out:?}"
        );
        // 6 -> 4: boxes of 1.5 pixels; the second takes half of pixel 1 and all of pixel 2.
        let mut out = vec![0f32; 12];
        Resampler::new(6, 1, 4, 1, Resize::Area).run(&frame, 18, &s, &mut out);
        let expect = [
            (0.0 + 50.0) / 1.5,
            (50.0 + 200.0) / 1.5,
            (250.0 + 5.0) / 1.5,
            (5.0 + 20.0) / 1.5,
        ];
        for (o, e) in out[..4].iter().zip(expect) {
            assert!((o - e).abs() < 1e-3, "{out:?}");
        }
        // A one-pixel shift of an edge changes the box it falls in by 1/3 of the step; the
        // bilinear tables sample one pixel of each three here (1 and 4) and see nothing of it.
        let shifted: Vec<u8> = [0u8, 0, 0, 255, 255, 255]
            .iter()
            .chain(&[0u8, 0, 255, 255, 255, 255])
            .flat_map(|&v| [v, v, v])
            .collect();
        let (mut area, mut bil) = (vec![0f32; 12], vec![0f32; 12]);
        Resampler::new(6, 2, 2, 2, Resize::Area).run(&shifted, 18, &s, &mut area);
        Resampler::new(6, 2, 2, 2, Resize::Bilinear).run(&shifted, 18, &s, &mut bil);
        // Rows 0 and 1 of the area output differ; bilinear gives the same for both rows
        // (it samples pixels 1 and 4 of each row, which the shift does not touch).
        assert!(
            (area[0] - 0.0).abs() < 1e-4 && (area[2] - 85.0).abs() < 1e-3,
            "{area:?}"
        );
        assert_eq!(bil[0], bil[2]);
    }
}
