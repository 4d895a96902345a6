//! A tiny RGB canvas for the stats and show charts: rectangles, text in x2c's 5x7 bitmap font
//! (`x2c_video::font`: digits, capitals and a few signs) and image blits.
//! No font file, no text-shaping dependency.

use std::path::Path;

// The 5x7 glyphs have one home: `x2c_video::font` (captions of the videos use them too).
use x2c_video::font::glyph;

pub type Rgb = [u8; 3];

/// A packed RGB8 image being drawn on.
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub px: Vec<u8>,
}

impl Canvas {
    pub fn new(w: usize, h: usize, bg: Rgb) -> Canvas {
        let mut px = Vec::with_capacity(w * h * 3);
        for _ in 0..w * h {
            px.extend_from_slice(&bg);
        }
        Canvas { w, h, px }
    }

    /// Fills the rectangle clipped to the canvas (coordinates may be negative or too large).
    pub fn rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        let (x0, y0) = (x.max(0) as usize, y.max(0) as usize);
        let x1 = (x + w).clamp(0, self.w as i64) as usize;
        let y1 = (y + h).clamp(0, self.h as i64) as usize;
        for yy in y0..y1 {
            for xx in x0..x1 {
                let i = (yy * self.w + xx) * 3;
                self.px[i..i + 3].copy_from_slice(&c);
            }
        }
    }

    /// Draws `s` with its top-left corner at (x, y), each font pixel `scale` canvas pixels.
    /// Returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, scale: i64, c: Rgb, s: &str) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.rect(cx + col * scale, y + row as i64 * scale, scale, scale, c);
                    }
                }
            }
            cx += 6 * scale;
        }
        cx - x
    }

    /// Width of `s` in canvas pixels at `scale`.
    pub fn text_width(s: &str, scale: i64) -> i64 {
        6 * scale * s.chars().count() as i64
    }

    /// Copies a packed RGB8 image of `w` x `h` with its top-left at (x, y).
    pub fn blit(&mut self, x: usize, y: usize, w: usize, h: usize, rgb: &[u8]) {
        for row in 0..h.min(self.h.saturating_sub(y)) {
            let n = w.min(self.w.saturating_sub(x));
            let src = &rgb[row * w * 3..row * w * 3 + n * 3];
            let d = ((y + row) * self.w + x) * 3;
            self.px[d..d + n * 3].copy_from_slice(src);
        }
    }

    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let img = image::RgbImage::from_raw(self.w as u32, self.h as u32, self.px.clone())
            .ok_or_else(|| anyhow::anyhow!("canvas buffer size"))?;
        img.save(path)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
    }
}
