//! An RGB8 frame composed of panels and a caption.

use crate::font;

/// A packed RGB8 image.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl Canvas {
    pub fn new(width: u32, height: u32) -> Canvas {
        Canvas {
            width,
            height,
            rgb: vec![0; 3 * width as usize * height as usize],
        }
    }

    pub fn fill(&mut self, color: [u8; 3]) {
        for px in self.rgb.chunks_exact_mut(3) {
            px.copy_from_slice(&color);
        }
    }

    pub fn fill_rect(&mut self, x: u32, y: u32, w: u32, h: u32, color: [u8; 3]) {
        let (x1, y1) = ((x + w).min(self.width), (y + h).min(self.height));
        for yy in y.min(y1)..y1 {
            let row = 3 * (yy as usize * self.width as usize);
            for xx in x.min(x1)..x1 {
                let i = row + 3 * xx as usize;
                self.rgb[i..i + 3].copy_from_slice(&color);
            }
        }
    }

    /// Draws packed RGB8 `src` (`sw` x `sh`) into the `dw` x `dh` box at (`x`, `y`); see
    /// [`Canvas::draw_rows`].
    #[allow(clippy::too_many_arguments)]
    pub fn draw_scaled(&mut self, src: &[u8], sw: u32, sh: u32, x: u32, y: u32, dw: u32, dh: u32) {
        self.draw_rows(src, sw, sh, 3 * sw as usize, x, y, dw, dh)
    }

    /// Draws RGB8 `src` (`sw` x `sh`, rows `stride` bytes apart) into the `dw` x `dh` box at
    /// (`x`, `y`): an exact copy at equal size, else each output pixel is the mean of the
    /// source pixels it covers (box filter; for an up-scale, the nearest source pixel). Parts
    /// outside the canvas are cut off; a source too short for its size draws nothing.
    #[allow(clippy::too_many_arguments)]
    pub fn draw_rows(
        &mut self,
        src: &[u8],
        sw: u32,
        sh: u32,
        stride: usize,
        x: u32,
        y: u32,
        dw: u32,
        dh: u32,
    ) {
        let (sw_, sh_) = (sw as usize, sh as usize);
        if sw == 0 || sh == 0 || dw == 0 || dh == 0 || stride < 3 * sw_ {
            return;
        }
        if src.len() < stride * (sh_ - 1) + 3 * sw_ {
            return;
        }
        for oy in 0..dh.min(self.height.saturating_sub(y)) {
            let y0 = (oy as usize * sh_) / dh as usize;
            let y1 = (((oy as usize + 1) * sh_) / dh as usize)
                .max(y0 + 1)
                .min(sh_);
            let row = 3 * ((y + oy) as usize * self.width as usize);
            for ox in 0..dw.min(self.width.saturating_sub(x)) {
                let x0 = (ox as usize * sw_) / dw as usize;
                let x1 = (((ox as usize + 1) * sw_) / dw as usize)
                    .max(x0 + 1)
                    .min(sw_);
                let mut acc = [0u32; 3];
                for sy in y0..y1 {
                    let s = sy * stride + 3 * x0;
                    for px in src[s..s + 3 * (x1 - x0)].chunks_exact(3) {
                        acc[0] += px[0] as u32;
                        acc[1] += px[1] as u32;
                        acc[2] += px[2] as u32;
                    }
                }
                let n = ((y1 - y0) * (x1 - x0)) as u32;
                let o = row + 3 * (x + ox) as usize;
                for (dst, a) in self.rgb[o..o + 3].iter_mut().zip(acc) {
                    *dst = ((a + n / 2) / n) as u8;
                }
            }
        }
    }

    /// Writes `text` with its top left at (`x`, `y`), each font pixel `scale` x `scale`.
    /// Returns the x after the last glyph.
    pub fn text(&mut self, x: u32, y: u32, text: &str, scale: u32, color: [u8; 3]) -> u32 {
        let mut cx = x;
        for ch in text.chars() {
            let glyph = font::glyph(ch);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..font::WIDTH {
                    if bits & (1 << (font::WIDTH - 1 - col)) != 0 {
                        self.fill_rect(
                            cx + col * scale,
                            y + row as u32 * scale,
                            scale,
                            scale,
                            color,
                        );
                    }
                }
            }
            cx += (font::WIDTH + 1) * scale;
        }
        cx
    }

    /// A `w` x `h` crop at (`x`, `y`) as packed RGB8.
    pub fn crop(&self, x: u32, y: u32, w: u32, h: u32) -> Vec<u8> {
        let mut out = Vec::with_capacity(3 * w as usize * h as usize);
        for yy in y..(y + h).min(self.height) {
            let row = 3 * (yy as usize * self.width as usize);
            let a = row + 3 * x.min(self.width) as usize;
            let b = row + 3 * (x + w).min(self.width) as usize;
            out.extend_from_slice(&self.rgb[a..b]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_equal_size_draw_is_an_exact_copy_and_a_half_size_one_averages() {
        let src: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 5) as u8).collect();
        let mut c = Canvas::new(8, 4);
        c.draw_scaled(&src, 4, 4, 4, 0, 4, 4);
        assert_eq!(c.crop(4, 0, 4, 4), src);
        let mut h = Canvas::new(2, 2);
        h.draw_scaled(&src, 4, 4, 0, 0, 2, 2);
        // Top-left output pixel, red: mean of source pixels (0,0),(1,0),(0,1),(1,1).
        let red = |x: usize, y: usize| src[3 * (y * 4 + x)] as u32;
        let want = (red(0, 0) + red(1, 0) + red(0, 1) + red(1, 1) + 2) / 4;
        assert_eq!(h.rgb[0] as u32, want);
    }

    #[test]
    fn text_sets_pixels_and_advances() {
        let mut c = Canvas::new(64, 16);
        let end = c.text(1, 1, "E-STOP 12", 1, [255, 255, 255]);
        assert_eq!(end, 1 + 9 * (font::WIDTH + 1));
        assert!(c.rgb.contains(&255));
        let mut blank = Canvas::new(64, 16);
        blank.text(1, 1, "   ", 1, [255, 255, 255]);
        assert!(blank.rgb.iter().all(|&v| v == 0));
    }
}
