//! The renderer: [`Face`] geometry -> anti-aliased pixels with tiny-skia.
//!
//! Every shape is a filled path (no strokes: tiny-skia's stroker allocates per call), the
//! pixmap, the clip mask and the path buffers are reused, so a frame costs no heap allocation
//! beyond the face's lighting gradient. The same controls, size and appearance always give the
//! same bytes.

use tiny_skia::{
    Color, FillRule, GradientStop, Mask, Paint, Path, PathBuilder, Pixmap, Point, RadialGradient,
    Shader, SpreadMode, Transform,
};
use x2c_shared::schema::NUM_CONTROLS;

use crate::face::{mid, Face, Pt, NUM_LANDMARKS};

/// Which character the renderer plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Look {
    /// The virtual robot: grey shell, blue mechanical irises, no hair.
    Robot,
    /// A human-like performer: skin tone, hair, darker brows, red lips.
    Human,
}

/// Appearance: who is drawn and under what light.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Appearance {
    pub look: Look,
    pub skin_rgb: [u8; 3],
    pub background_rgb: [u8; 3],
    /// Overall brightness factor (1 = as designed; 0.5..1.5 is sensible).
    pub light: f32,
    /// Horizontal position of the key light, -1 (image left) .. 1 (image right).
    pub light_x: f32,
}

impl Appearance {
    pub fn robot() -> Appearance {
        Appearance {
            look: Look::Robot,
            skin_rgb: [200, 202, 208],
            background_rgb: [34, 38, 48],
            light: 1.0,
            light_x: -0.3,
        }
    }

    pub fn human() -> Appearance {
        Appearance {
            look: Look::Human,
            skin_rgb: [222, 172, 138],
            background_rgb: [176, 188, 200],
            light: 1.0,
            light_x: 0.3,
        }
    }

    pub fn of(look: Look) -> Appearance {
        match look {
            Look::Robot => Appearance::robot(),
            Look::Human => Appearance::human(),
        }
    }
}

/// Why a renderer could not be made.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("image size {width}x{height} is not drawable (each side must be 16..=8192 pixels)")]
    Size { width: u32, height: u32 },
}

/// Colours derived from an [`Appearance`] once per renderer.
#[derive(Debug, Clone, Copy)]
struct Palette {
    background: Color,
    skin_lit: Color,
    skin_shade: Color,
    neck: Color,
    socket: Color,
    lid: Color,
    lash: Color,
    white: Color,
    iris_outer: Color,
    iris_inner: Color,
    pupil: Color,
    glint: Color,
    brow: Color,
    nose: Color,
    nostril: Color,
    mouth: Color,
    teeth: Color,
    lip_top: Color,
    lip_bottom: Color,
    hair: Option<Color>,
}

fn rgb(c: [u8; 3], k: f32) -> Color {
    let f = |v: u8| (v as f32 / 255.0 * k).clamp(0.0, 1.0);
    Color::from_rgba(f(c[0]), f(c[1]), f(c[2]), 1.0).unwrap_or(Color::BLACK)
}

impl Palette {
    fn of(a: &Appearance) -> Palette {
        let l = a.light.clamp(0.1, 3.0);
        let s = a.skin_rgb;
        let robot = a.look == Look::Robot;
        Palette {
            background: rgb(a.background_rgb, 1.0),
            skin_lit: rgb(s, 1.08 * l),
            skin_shade: rgb(s, 0.78 * l),
            neck: rgb(s, 0.72 * l),
            socket: rgb(s, 0.88 * l),
            lid: rgb(s, 0.80 * l),
            lash: rgb(if robot { [40, 42, 48] } else { [30, 20, 18] }, l),
            white: rgb([244, 242, 236], l),
            iris_outer: rgb(if robot { [30, 70, 120] } else { [70, 45, 25] }, l),
            iris_inner: rgb(if robot { [80, 160, 220] } else { [120, 80, 45] }, l),
            pupil: rgb([8, 8, 12], 1.0),
            glint: rgb([255, 255, 255], 1.0),
            brow: rgb(if robot { [80, 82, 92] } else { [62, 42, 30] }, l),
            nose: rgb(s, 0.92 * l),
            nostril: rgb(s, 0.35 * l),
            mouth: rgb([45, 18, 22], l),
            teeth: rgb([236, 234, 222], l),
            lip_top: rgb(
                if robot {
                    [150, 122, 128]
                } else {
                    [176, 82, 86]
                },
                l,
            ),
            lip_bottom: rgb(
                if robot {
                    [160, 132, 138]
                } else {
                    [192, 96, 98]
                },
                l,
            ),
            hair: (!robot).then(|| rgb([52, 36, 26], l)),
        }
    }
}

/// Draws faces into one reused RGBA pixmap.
pub struct Renderer {
    pixmap: Pixmap,
    mask: Mask,
    appearance: Appearance,
    palette: Palette,
    spare: Option<PathBuilder>,
    landmarks: [Pt; NUM_LANDMARKS],
}

impl Renderer {
    pub fn new(width: u32, height: u32, appearance: Appearance) -> Result<Renderer, RenderError> {
        let bad = || RenderError::Size { width, height };
        if !(16..=8192).contains(&width) || !(16..=8192).contains(&height) {
            return Err(bad());
        }
        Ok(Renderer {
            pixmap: Pixmap::new(width, height).ok_or_else(bad)?,
            mask: Mask::new(width, height).ok_or_else(bad)?,
            appearance,
            palette: Palette::of(&appearance),
            spare: Some(PathBuilder::with_capacity(64, 64)),
            landmarks: [Pt::default(); NUM_LANDMARKS],
        })
    }

    pub fn width(&self) -> u32 {
        self.pixmap.width()
    }

    pub fn height(&self) -> u32 {
        self.pixmap.height()
    }

    pub fn appearance(&self) -> &Appearance {
        &self.appearance
    }

    /// The last rendered frame (premultiplied RGBA; every pixel is opaque).
    pub fn pixmap(&self) -> &Pixmap {
        &self.pixmap
    }

    /// Landmarks of the last rendered frame, in the order of [`crate::face::LANDMARK_NAMES`].
    pub fn landmarks(&self) -> &[Pt; NUM_LANDMARKS] {
        &self.landmarks
    }

    /// Copies the last frame as RGB8 into `dst` (`height` rows of `stride` bytes; bytes past
    /// `3 * width` in a row are left as they are).
    pub fn write_rgb(&self, dst: &mut [u8], stride: usize) {
        let w = self.width() as usize;
        let src = self.pixmap.data();
        for (y, row) in src.chunks_exact(4 * w).enumerate() {
            let out = &mut dst[y * stride..y * stride + 3 * w];
            for (o, i) in out.chunks_exact_mut(3).zip(row.chunks_exact(4)) {
                o.copy_from_slice(&i[..3]);
            }
        }
    }

    /// The last frame as a packed RGB8 buffer.
    pub fn rgb(&self) -> Vec<u8> {
        let mut v = vec![0u8; 3 * self.width() as usize * self.height() as usize];
        self.write_rgb(&mut v, 3 * self.width() as usize);
        v
    }

    /// Renders `controls` (canonical order and units) and returns the landmarks of the frame.
    pub fn render(&mut self, controls: &[f32; NUM_CONTROLS]) -> &[Pt; NUM_LANDMARKS] {
        let f = Face::compute(controls, self.width(), self.height());
        let frame = Frame {
            centroid: centroid(&f.outline),
            face: &f,
        };
        self.pixmap.fill(self.palette.background);
        // Back to front: every layer covers the edges of the ones before it.
        self.draw_back_hair(&frame);
        self.draw_neck(&frame);
        self.draw_skin(&frame);
        self.draw_sockets_and_brows(&frame);
        self.draw_eyes(&frame);
        self.draw_nose(&frame);
        self.draw_mouth(&frame);
        self.draw_fringe(&frame);
        self.landmarks = f.landmarks;
        &self.landmarks
    }

    /// Hair behind the head (human look only): the outline pushed out on top, pulled in
    /// below, so that it shows around the skull but not beside the jaw.
    fn draw_back_hair(&mut self, frame: &Frame) {
        let Some(hair) = self.palette.hair else {
            return;
        };
        let s = frame.face.scale_px;
        let mut back = frame.face.outline;
        for (k, q) in back.iter_mut().enumerate() {
            let top = !(9..=23).contains(&k);
            *q = push_from(*q, frame.centroid, if top { 0.13 * s } else { -0.15 * s });
        }
        self.fill(hair, false, |pb| closed_curve(pb, &back));
    }

    /// Neck and shoulders, one shape, drawn before the face so that the chin covers its top.
    fn draw_neck(&mut self, frame: &Frame) {
        let s = frame.face.scale_px;
        let (w, h) = (self.width() as f32, self.height() as f32);
        let shoulder_y = 0.44 * h + 2.7 * s;
        let neck = frame.face.neck;
        self.fill(self.palette.neck, false, |pb| {
            if let Some(r) = tiny_skia::Rect::from_xywh(
                0.5 * w - 2.0 * s,
                shoulder_y - 0.8 * s,
                4.0 * s,
                1.6 * s,
            ) {
                pb.push_oval(r);
            }
            polygon(pb, &neck);
        });
    }

    /// The face with a key light: lit centre toward the light, shaded rim. (The one shape
    /// with a gradient, and the frame's one allocation: its stops.)
    fn draw_skin(&mut self, frame: &Frame) {
        let p = self.palette;
        let s = frame.face.scale_px;
        let centroid = frame.centroid;
        let light = Point::from_xy(
            centroid.x + self.appearance.light_x.clamp(-1.0, 1.0) * 0.45 * s,
            centroid.y - 0.35 * s,
        );
        let shader = RadialGradient::new(
            light,
            light,
            1.9 * s,
            vec![
                GradientStop::new(0.0, p.skin_lit),
                GradientStop::new(1.0, p.skin_shade),
            ],
            SpreadMode::Pad,
            Transform::identity(),
        )
        .unwrap_or(Shader::SolidColor(p.skin_lit));
        let outline = frame.face.outline;
        self.fill_shader(shader, |pb| closed_curve(pb, &outline));
    }

    /// Eye-socket shading, then the brows over it.
    fn draw_sockets_and_brows(&mut self, frame: &Frame) {
        let f = frame.face;
        for e in &f.eyes {
            let socket = e.socket;
            self.fill(self.palette.socket, false, |pb| closed_curve(pb, &socket));
        }
        for side in 0..2 {
            let (t, b) = (f.brow_top[side], f.brow_bottom[side]);
            self.fill(self.palette.brow, false, |pb| band(pb, &t, &b));
        }
    }

    /// Eyes: whites, then irises clipped to the lid aperture, then lids over the edges.
    fn draw_eyes(&mut self, frame: &Frame) {
        self.draw_whites(frame);
        self.draw_irises(frame);
        self.draw_lids(frame);
    }

    /// The whites of both eyes; their apertures also become the clip mask for the irises.
    fn draw_whites(&mut self, frame: &Frame) {
        self.mask.clear();
        for e in &frame.face.eyes {
            let e = *e;
            let pb = self.take_builder();
            let path = aperture(pb, &e);
            if let Some(path) = path {
                self.mask
                    .fill_path(&path, FillRule::Winding, true, Transform::identity());
                self.fill_path(&path, self.palette.white, false);
                self.spare = Some(path.clear());
            }
        }
    }

    /// Iris rings, pupil and glint, each clipped to the eye's aperture.
    fn draw_irises(&mut self, frame: &Frame) {
        let p = self.palette;
        let robot = self.appearance.look == Look::Robot;
        for e in &frame.face.eyes {
            let e = *e;
            self.fill(p.iris_outer, true, |pb| {
                pb.push_circle(e.iris.x, e.iris.y, e.iris_r_px)
            });
            let inner_r = if robot { 0.72 } else { 0.8 } * e.iris_r_px;
            self.fill(p.iris_inner, true, |pb| {
                pb.push_circle(e.iris.x, e.iris.y, inner_r)
            });
            self.fill(p.pupil, true, |pb| {
                pb.push_circle(e.iris.x, e.iris.y, e.pupil_r_px)
            });
            let g = 0.35 * e.iris_r_px;
            self.fill(p.glint, true, |pb| {
                pb.push_circle(e.iris.x - g, e.iris.y - g, 0.25 * e.pupil_r_px)
            });
        }
    }

    /// Lid between crease and lid edge, a lash line on the edge, a thin lower lid.
    fn draw_lids(&mut self, frame: &Frame) {
        let p = self.palette;
        let s = frame.face.scale_px;
        for e in &frame.face.eyes {
            let e = *e;
            self.fill(p.lid, false, |pb| {
                quad_band(pb, e.inner, e.crease_ctrl, e.upper_ctrl, e.outer)
            });
            let lash = offset(e.upper_ctrl, 0.0, -0.05 * s);
            self.fill(p.lash, false, |pb| {
                quad_band(pb, e.inner, lash, e.upper_ctrl, e.outer)
            });
            let lower = offset(e.lower_ctrl, 0.0, 0.035 * s);
            self.fill(p.lid, false, |pb| {
                quad_band(pb, e.inner, e.lower_ctrl, lower, e.outer)
            });
        }
    }

    /// The nose, its nostrils and, when Nose Wrinkle is on, the wrinkles across its bridge
    /// (as opaque as the control is strong).
    fn draw_nose(&mut self, frame: &Frame) {
        let p = self.palette;
        let f = frame.face;
        let nose = f.nose;
        self.fill(p.nose, false, |pb| closed_curve(pb, &nose));
        for n in f.nostrils {
            let r = f.nostril_r_px;
            self.fill(p.nostril, false, |pb| {
                if let Some(rect) =
                    tiny_skia::Rect::from_xywh(n.x - r, n.y - 0.6 * r, 2.0 * r, 1.2 * r)
                {
                    pb.push_oval(rect);
                }
            });
        }
        if f.wrinkle_amount > 0.01 {
            let c = p.lash;
            let wc = Color::from_rgba(c.red(), c.green(), c.blue(), 0.85 * f.wrinkle_amount)
                .unwrap_or(c);
            for wr in f.wrinkles {
                let t = f.wrinkle_px;
                self.fill(wc, false, |pb| {
                    let m = mid(wr[0], wr[1]);
                    quad_band(
                        pb,
                        wr[0],
                        offset(m, 0.0, -t),
                        offset(m, 0.0, 0.5 * t),
                        wr[1],
                    )
                });
            }
        }
    }

    /// The mouth's inside, the upper teeth, then both lips over their edges.
    fn draw_mouth(&mut self, frame: &Frame) {
        let p = self.palette;
        let f = frame.face;
        let (ui, uo, li, lo, teeth) = (
            f.upper_inner,
            f.upper_outer,
            f.lower_inner,
            f.lower_outer,
            f.teeth,
        );
        self.fill(p.mouth, false, |pb| band(pb, &ui, &li));
        let teeth_top = [ui[1], ui[2], ui[3]];
        self.fill(p.teeth, false, |pb| band(pb, &teeth_top, &teeth));
        self.fill(p.lip_top, false, |pb| band(pb, &uo, &ui));
        self.fill(p.lip_bottom, false, |pb| band(pb, &li, &lo));
    }

    /// The fringe (human look only), last, over the forehead: the top arc of the outline and
    /// the same arc pulled a quarter inward.
    fn draw_fringe(&mut self, frame: &Frame) {
        let Some(hair) = self.palette.hair else {
            return;
        };
        let (s, centroid) = (frame.face.scale_px, frame.centroid);
        let mut fringe = [Pt::default(); 22];
        let arc: [usize; 11] = [27, 28, 29, 30, 31, 0, 1, 2, 3, 4, 5];
        for (k, &i) in arc.iter().enumerate() {
            let q = push_from(frame.face.outline[i], centroid, 0.02 * s);
            fringe[k] = q;
            let inward = Pt {
                x: q.x + (centroid.x - q.x) * 0.22,
                y: q.y + (centroid.y - q.y) * 0.22,
            };
            fringe[21 - k] = inward;
        }
        self.fill(hair, false, |pb| closed_curve(pb, &fringe));
    }

    fn take_builder(&mut self) -> PathBuilder {
        self.spare.take().unwrap_or_default()
    }

    /// Builds a path with `build` and fills it with a solid colour (clipped to the eye mask
    /// when `masked`). The path's buffers are kept for the next shape.
    fn fill(&mut self, color: Color, masked: bool, build: impl FnOnce(&mut PathBuilder)) {
        let mut pb = self.take_builder();
        build(&mut pb);
        match pb.finish() {
            Some(path) => {
                self.fill_path(&path, color, masked);
                self.spare = Some(path.clear());
            }
            None => self.spare = Some(PathBuilder::new()),
        }
    }

    fn fill_shader(&mut self, shader: Shader, build: impl FnOnce(&mut PathBuilder)) {
        let mut pb = self.take_builder();
        build(&mut pb);
        if let Some(path) = pb.finish() {
            let paint = Paint {
                shader,
                anti_alias: true,
                ..Paint::default()
            };
            self.pixmap.fill_path(
                &path,
                &paint,
                FillRule::Winding,
                Transform::identity(),
                None,
            );
            self.spare = Some(path.clear());
        }
    }

    fn fill_path(&mut self, path: &Path, color: Color, masked: bool) {
        let mut paint = Paint::default();
        paint.set_color(color);
        paint.anti_alias = true;
        let mask = masked.then_some(&self.mask);
        self.pixmap
            .fill_path(path, &paint, FillRule::Winding, Transform::identity(), mask);
    }
}

/// One frame's geometry and what several layers place themselves by.
struct Frame<'a> {
    face: &'a Face,
    /// Mean of the outline's points: the hair and the key light are placed around it.
    centroid: Pt,
}

/// Mean of `outline`'s points (summed as scaled terms, in order, so the value never changes).
fn centroid(outline: &[Pt]) -> Pt {
    outline.iter().fold(Pt::default(), |a, q| Pt {
        x: a.x + q.x / outline.len() as f32,
        y: a.y + q.y / outline.len() as f32,
    })
}

fn offset(p: Pt, dx: f32, dy: f32) -> Pt {
    Pt {
        x: p.x + dx,
        y: p.y + dy,
    }
}

/// `p` moved `d` pixels away from `c` (toward it when `d < 0`).
fn push_from(p: Pt, c: Pt, d: f32) -> Pt {
    let (dx, dy) = (p.x - c.x, p.y - c.y);
    let n = (dx * dx + dy * dy).sqrt().max(1e-6);
    offset(p, dx / n * d, dy / n * d)
}

fn polygon(pb: &mut PathBuilder, pts: &[Pt]) {
    pb.move_to(pts[0].x, pts[0].y);
    for q in &pts[1..] {
        pb.line_to(q.x, q.y);
    }
    pb.close();
}

/// Catmull-Rom segments through `pts` from index `from` on (cubic Beziers, so the curve
/// passes through every point - the landmarks lie on what is drawn).
fn catmull(pb: &mut PathBuilder, n: usize, at: impl Fn(isize) -> Pt) {
    for i in 0..n as isize - 1 {
        let (p0, p1, p2, p3) = (at(i - 1), at(i), at(i + 1), at(i + 2));
        let c1 = offset(p1, (p2.x - p0.x) / 6.0, (p2.y - p0.y) / 6.0);
        let c2 = offset(p2, -(p3.x - p1.x) / 6.0, -(p3.y - p1.y) / 6.0);
        pb.cubic_to(c1.x, c1.y, c2.x, c2.y, p2.x, p2.y);
    }
}

/// A smooth closed curve through all of `pts`.
fn closed_curve(pb: &mut PathBuilder, pts: &[Pt]) {
    let n = pts.len() as isize;
    let at = |i: isize| pts[i.rem_euclid(n) as usize];
    pb.move_to(pts[0].x, pts[0].y);
    catmull(pb, pts.len() + 1, at);
    pb.close();
}

/// The region between two open smooth curves `a` (first to last) and `b` (last to first);
/// their ends are joined by straight lines.
fn band(pb: &mut PathBuilder, a: &[Pt], b: &[Pt]) {
    let clamp = |pts: &[Pt], i: isize| pts[i.clamp(0, pts.len() as isize - 1) as usize];
    pb.move_to(a[0].x, a[0].y);
    catmull(pb, a.len(), |i| clamp(a, i));
    let last = b[b.len() - 1];
    pb.line_to(last.x, last.y);
    let n = b.len() as isize;
    catmull(pb, b.len(), |i| clamp(b, n - 1 - i));
    pb.close();
}

/// The region between two quadratics from `a` to `b` with control points `c1` and `c2`.
fn quad_band(pb: &mut PathBuilder, a: Pt, c1: Pt, c2: Pt, b: Pt) {
    pb.move_to(a.x, a.y);
    pb.quad_to(c1.x, c1.y, b.x, b.y);
    pb.quad_to(c2.x, c2.y, a.x, a.y);
    pb.close();
}

/// The eye's visible aperture: between the upper and lower lid edges.
fn aperture(mut pb: PathBuilder, e: &crate::face::Eye) -> Option<Path> {
    quad_band(&mut pb, e.inner, e.upper_ctrl, e.lower_ctrl, e.outer);
    pb.finish()
}
