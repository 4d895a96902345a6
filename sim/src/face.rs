//! Face geometry: 30 controls -> the 2D shapes the renderer fills and the landmarks it reports.
//!
//! Pure arithmetic, no drawing and no allocation. The face lives in its own 3D frame: units of
//! one face half-width, origin at the head centre, x toward the image's right, y down, z toward
//! the camera. Features sit at different depths so a head turn moves them with parallax. The
//! head rotates about a pivot inside the skull and the neck about a pivot at its base; the result
//! is projected orthographically into the image.
//!
//! Conventions (documented because the X2C release does not fix them):
//! * "Left" controls move the face's own left side, which a camera in front sees on the image's
//!   **right** (x > centre). Left and right are independent.
//! * Face controls act relative to their neutral value (`shared/data/controls.csv`), so the
//!   neutral pose is left-right symmetric even where the neutral values of a pair differ.
//! * Eyelids: -1 closes the lid to the eye's mid line, 2 opens it fully; the neutral 1 leaves
//!   two thirds of the aperture open.
//! * Jaw Pitch 1 (its neutral) is closed, 0 fully open. Jaw Yaw 0.5 is centred.
//! * Gaze phi > 0 moves both irises toward the image's right, theta > 0 up.
//! * Head/neck pitch > 0 tips the face down (chin toward the chest); yaw > 0 turns the face
//!   toward the image's right; roll > 0 tilts the top of the head toward the image's right.

use std::sync::OnceLock;

use x2c_shared::schema::{controls, index_of, NUM_CONTROLS};

/// A point in image pixels (continuous coordinates: pixel (0, 0) covers [0, 1) x [0, 1)).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Pt {
    pub x: f32,
    pub y: f32,
}

/// Number of points on the face outline (closed curve).
pub const OUTLINE_POINTS: usize = 32;

/// Names of the landmarks, in the order of [`Face::landmarks`].
pub const LANDMARK_NAMES: [&str; NUM_LANDMARKS] = [
    "brow_inner_left",
    "brow_mid_left",
    "brow_outer_left",
    "brow_inner_right",
    "brow_mid_right",
    "brow_outer_right",
    "eye_inner_left",
    "eye_outer_left",
    "lid_upper_left",
    "lid_lower_left",
    "iris_left",
    "eye_inner_right",
    "eye_outer_right",
    "lid_upper_right",
    "lid_lower_right",
    "iris_right",
    "nose_bridge",
    "nose_tip",
    "nostril_left",
    "nostril_right",
    "mouth_corner_left",
    "mouth_corner_right",
    "lip_top_left",
    "lip_top_middle",
    "lip_top_right",
    "lip_bottom_left",
    "lip_bottom_middle",
    "lip_bottom_right",
    "lip_top_outer_middle",
    "lip_bottom_outer_middle",
    "chin",
    "outline_00",
    "outline_01",
    "outline_02",
    "outline_03",
    "outline_04",
    "outline_05",
    "outline_06",
    "outline_07",
    "outline_08",
    "outline_09",
    "outline_10",
    "outline_11",
    "outline_12",
    "outline_13",
    "outline_14",
    "outline_15",
];

/// Number of landmarks.
pub const NUM_LANDMARKS: usize = 47;

/// Canonical indices of the controls the geometry reads, resolved by name from the schema once.
struct Ix {
    brow_inner: [usize; 2],
    brow_outer: [usize; 2],
    lid_upper: [usize; 2],
    lid_lower: [usize; 2],
    gaze_phi: usize,
    gaze_theta: usize,
    nose_wrinkle: usize,
    jaw_pitch: usize,
    jaw_yaw: usize,
    lip_bottom_curl: usize,
    lip_top_curl: usize,
    /// Left, middle, right.
    lip_bottom_depress: [usize; 3],
    lip_top_raise: [usize; 3],
    corner_raise: [usize; 2],
    corner_stretch: [usize; 2],
    head_pitch: usize,
    head_roll: usize,
    head_yaw: usize,
    neck_pitch: usize,
    neck_roll: usize,
}

fn ix() -> &'static Ix {
    static IX: OnceLock<Ix> = OnceLock::new();
    IX.get_or_init(|| {
        // The names are the schema's; a test renders every control, so a typo cannot ship.
        let i = |n: &str| index_of(n).unwrap_or_else(|| panic!("schema has no control {n:?}"));
        let lr = |a: &str| [i(&format!("{a} Left")), i(&format!("{a} Right"))];
        Ix {
            brow_inner: lr("Brow Inner"),
            brow_outer: lr("Brow Outer"),
            lid_upper: lr("Eyelid Upper"),
            lid_lower: lr("Eyelid Lower"),
            gaze_phi: i("Gaze Target Phi"),
            gaze_theta: i("Gaze Target Theta"),
            nose_wrinkle: i("Nose Wrinkle"),
            jaw_pitch: i("Jaw Pitch"),
            jaw_yaw: i("Jaw Yaw"),
            lip_bottom_curl: i("Lip Bottom Curl"),
            lip_top_curl: i("Lip Top Curl"),
            lip_bottom_depress: [
                i("Lip Bottom Depress Left"),
                i("Lip Bottom Depress Middle"),
                i("Lip Bottom Depress Right"),
            ],
            lip_top_raise: [
                i("Lip Top Raise Left"),
                i("Lip Top Raise Middle"),
                i("Lip Top Raise Right"),
            ],
            corner_raise: lr("Lip Corner Raise"),
            corner_stretch: lr("Lip Corner Stretch"),
            head_pitch: i("Head Pitch"),
            head_roll: i("Head Roll"),
            head_yaw: i("Head Yaw"),
            neck_pitch: i("Neck Pitch"),
            neck_roll: i("Neck Roll"),
        }
    })
}

/// One eye (face's left = index 0, on the image's right).
#[derive(Debug, Clone, Copy, Default)]
pub struct Eye {
    pub inner: Pt,
    pub outer: Pt,
    /// Quadratic control points of the upper and lower lid edges (inner -> outer corner).
    pub upper_ctrl: Pt,
    pub lower_ctrl: Pt,
    /// Control point of the lid crease above the upper lid (a band between it and the lid).
    pub crease_ctrl: Pt,
    pub iris: Pt,
    pub iris_r_px: f32,
    pub pupil_r_px: f32,
    /// Closed outline of the eye socket shading.
    pub socket: [Pt; 6],
}

/// Everything the renderer draws, in image pixels.
#[derive(Debug, Clone)]
pub struct Face {
    pub outline: [Pt; OUTLINE_POINTS],
    /// Neck: top left, top right, bottom right, bottom left.
    pub neck: [Pt; 4],
    /// Brow bands: top edge inner -> outer, bottom edge inner -> outer.
    pub brow_top: [[Pt; 3]; 2],
    pub brow_bottom: [[Pt; 3]; 2],
    pub eyes: [Eye; 2],
    /// Nose: bridge top, left wing, tip, right wing.
    pub nose: [Pt; 4],
    pub nostrils: [Pt; 2],
    pub nostril_r_px: f32,
    /// Wrinkle bands across the bridge (each: left end, right end) and their thickness.
    pub wrinkles: [[Pt; 2]; 3],
    pub wrinkle_px: f32,
    /// Nose Wrinkle value (0..1): how strongly the wrinkles show.
    pub wrinkle_amount: f32,
    /// Lip lines, each from the image-left corner (face's right) to the image-right corner:
    /// corner, right, middle, left, corner.
    pub upper_inner: [Pt; 5],
    pub upper_outer: [Pt; 5],
    pub lower_inner: [Pt; 5],
    pub lower_outer: [Pt; 5],
    /// Lower edge of the upper teeth under the three inner upper-lip points.
    pub teeth: [Pt; 3],
    /// Pixels per face unit (for stroke-like sizes).
    pub scale_px: f32,
    pub landmarks: [Pt; NUM_LANDMARKS],
}

/// Rotation (3x3, row-major) about a pivot, then the image mapping.
#[derive(Clone, Copy)]
struct Pose {
    head: [[f32; 3]; 3],
    head_pivot: [f32; 3],
    neck: [[f32; 3]; 3],
    neck_pivot: [f32; 3],
    centre: Pt,
    scale_px: f32,
}

fn mat_mul(a: &[[f32; 3]; 3], b: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    m
}

fn apply(m: &[[f32; 3]; 3], p: [f32; 3]) -> [f32; 3] {
    [
        m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2],
        m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2],
        m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2],
    ]
}

/// Rotation: roll (image plane) * pitch (about x) * yaw (about y), angles in radians.
fn rotation(pitch_rad: f32, roll_rad: f32, yaw_rad: f32) -> [[f32; 3]; 3] {
    let (sp, cp) = pitch_rad.sin_cos();
    let (sr, cr) = roll_rad.sin_cos();
    let (sy, cy) = yaw_rad.sin_cos();
    // pitch > 0: front (z > 0) moves down (+y); yaw > 0: front moves right (+x);
    // roll > 0: top (y < 0) moves right.
    let rx = [[1.0, 0.0, 0.0], [0.0, cp, sp], [0.0, -sp, cp]];
    let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let rz = [[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]];
    mat_mul(&rz, &mat_mul(&rx, &ry))
}

/// The head: an ellipsoid with these semi-axes (face units) around this centre; the features
/// sit near its front surface (z ~ 0.5), the outline is its silhouette.
const HEAD_AXES: [f32; 3] = [1.0, 1.3, 0.95];
const HEAD_CENTRE: [f32; 3] = [0.0, 0.0, -0.4];

impl Pose {
    /// Head then neck rotation (the linear part of the head's pose).
    fn linear(&self) -> [[f32; 3]; 3] {
        mat_mul(&self.neck, &self.head)
    }

    /// The outline: the silhouette of the head ellipsoid (an ellipse under orthographic
    /// projection, so a turned or tipped head does not shrink like a flat plate), with the
    /// jaw's drop and sideways shift added below the cheeks. Point k is in the direction at
    /// angle `k / N * 2 pi` from the projected head's up axis, clockwise; point N/2 is the chin.
    fn silhouette(&self, jaw_shift: f32, jaw_drop: f32) -> [Pt; OUTLINE_POINTS] {
        let r = self.linear();
        // Q = R diag(1/a^2) R^T; the silhouette is the Schur complement on (x, y).
        let d = HEAD_AXES.map(|a| 1.0 / (a * a));
        let q = |i: usize, j: usize| (0..3).map(|k| r[i][k] * d[k] * r[j][k]).sum::<f32>();
        let (q22, q02, q12) = (q(2, 2), q(0, 2), q(1, 2));
        let m00 = q(0, 0) - q02 * q02 / q22;
        let m01 = q(0, 1) - q02 * q12 / q22;
        let m11 = q(1, 1) - q12 * q12 / q22;
        // Projected head axes: up (-y of the face) and right (+x), in the image plane.
        let (ux, uy) = (-r[0][1], -r[1][1]);
        let n = (ux * ux + uy * uy).sqrt().max(1e-6);
        let up = [ux / n, uy / n];
        let right = [-up[1], up[0]];
        let centre = self.project_head(HEAD_CENTRE);
        std::array::from_fn(|k| {
            let a = k as f32 / OUTLINE_POINTS as f32 * std::f32::consts::TAU;
            let (sa, ca) = a.sin_cos();
            let dir = [sa * right[0] + ca * up[0], sa * right[1] + ca * up[1]];
            let quad = m00 * dir[0] * dir[0] + 2.0 * m01 * dir[0] * dir[1] + m11 * dir[1] * dir[1];
            let rad = 1.0 / quad.max(1e-6).sqrt();
            // How far below the centre, in head heights, decides how much the jaw moves it.
            let below = -ca * rad / HEAD_AXES[1] * 1.3;
            let wj = smoothstep((below - 0.35) / 0.95);
            let jaw = apply(&r, [jaw_shift * wj, jaw_drop * wj, 0.0]);
            Pt {
                x: centre.x + self.scale_px * (rad * dir[0] + jaw[0]),
                y: centre.y + self.scale_px * (rad * dir[1] + jaw[1]),
            }
        })
    }

    fn project_head(&self, p: [f32; 3]) -> Pt {
        let hp = self.head_pivot;
        let r = apply(&self.head, [p[0] - hp[0], p[1] - hp[1], p[2] - hp[2]]);
        self.project_neck([r[0] + hp[0], r[1] + hp[1], r[2] + hp[2]])
    }

    fn project_neck(&self, p: [f32; 3]) -> Pt {
        let np = self.neck_pivot;
        let r = apply(&self.neck, [p[0] - np[0], p[1] - np[1], p[2] - np[2]]);
        self.image_point([r[0] + np[0], r[1] + np[1]])
    }

    fn image_point(&self, p: [f32; 2]) -> Pt {
        Pt {
            x: self.centre.x + self.scale_px * p[0],
            y: self.centre.y + self.scale_px * p[1],
        }
    }
}

/// Value of control `i`, clamped to its legal range; NaN or infinity reads as neutral.
fn val(c: &[f32; NUM_CONTROLS], i: usize) -> f32 {
    let s = &controls()[i];
    let v = c[i];
    if v.is_finite() {
        s.clamp(v)
    } else {
        s.neutral
    }
}

/// Deviation of control `i` from its neutral value.
fn dev(c: &[f32; NUM_CONTROLS], i: usize) -> f32 {
    val(c, i) - controls()[i].neutral
}

fn smoothstep(x: f32) -> f32 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// Midpoint of two points.
pub fn mid(a: Pt, b: Pt) -> Pt {
    Pt {
        x: 0.5 * (a.x + b.x),
        y: 0.5 * (a.y + b.y),
    }
}

/// Point of the quadratic Bezier `a, c, b` at its middle.
pub fn quad_mid(a: Pt, c: Pt, b: Pt) -> Pt {
    Pt {
        x: 0.25 * a.x + 0.5 * c.x + 0.25 * b.x,
        y: 0.25 * a.y + 0.5 * c.y + 0.25 * b.y,
    }
}

impl Face {
    /// Computes the face for `controls` (canonical order and units) in a `width` x `height`
    /// image. Out-of-range values are clamped, non-finite ones read as neutral.
    pub fn compute(c: &[f32; NUM_CONTROLS], width: u32, height: u32) -> Face {
        let rig = Rig::new(c, width, height);
        let scale_px = rig.pose.scale_px;
        let outline = rig.pose.silhouette(rig.jaw_shift, rig.jaw_drop);
        let neck = rig.neck();
        let brows: [Brow; 2] = std::array::from_fn(|s| rig.brow(s));
        let eyes = [rig.eye(0), rig.eye(1)];
        let nose = rig.nose();
        let mouth = rig.mouth();
        let mut face = Face {
            outline,
            neck,
            brow_top: brows.map(|b| b.top),
            brow_bottom: brows.map(|b| b.bottom),
            eyes,
            nose: nose.outline,
            nostrils: nose.nostrils,
            nostril_r_px: 0.035 * scale_px,
            wrinkles: nose.wrinkles,
            wrinkle_px: 0.018 * scale_px,
            wrinkle_amount: nose.wrinkle,
            upper_inner: mouth.upper_inner,
            upper_outer: mouth.upper_outer,
            lower_inner: mouth.lower_inner,
            lower_outer: mouth.lower_outer,
            teeth: mouth.teeth,
            scale_px,
            landmarks: [Pt::default(); NUM_LANDMARKS],
        };
        face.landmarks = face.collect_landmarks();
        face
    }

    /// The landmarks, read off the finished shapes so that every landmark lies on what the
    /// renderer draws; the order is [`LANDMARK_NAMES`]'.
    fn collect_landmarks(&self) -> [Pt; NUM_LANDMARKS] {
        let mut landmarks = [Pt::default(); NUM_LANDMARKS];
        let mut n = 0;
        let mut push = |p: Pt| {
            landmarks[n] = p;
            n += 1;
        };
        for s in 0..2 {
            for k in 0..3 {
                push(mid(self.brow_top[s][k], self.brow_bottom[s][k]));
            }
        }
        for e in &self.eyes {
            push(e.inner);
            push(e.outer);
            push(quad_mid(e.inner, e.upper_ctrl, e.outer));
            push(quad_mid(e.inner, e.lower_ctrl, e.outer));
            push(e.iris);
        }
        push(self.nose[0]);
        push(self.nose[2]);
        push(self.nostrils[0]);
        push(self.nostrils[1]);
        // The mouth corners: the face's left at the end of every lip line, its right at the start.
        push(self.upper_inner[4]);
        push(self.upper_inner[0]);
        for pos in [3, 2, 1] {
            push(self.upper_inner[pos]);
        }
        for pos in [3, 2, 1] {
            push(self.lower_inner[pos]);
        }
        push(self.upper_outer[2]);
        push(self.lower_outer[2]);
        // The chin.
        push(self.outline[OUTLINE_POINTS / 2]);
        for k in 0..16 {
            push(self.outline[2 * k]);
        }
        debug_assert_eq!(n, NUM_LANDMARKS);
        landmarks
    }
}

/// What every feature's geometry reads: the controls, the head's pose and the jaw's opening
/// (the lips and the outline both follow the jaw). One per [`Face::compute`].
struct Rig<'a> {
    c: &'a [f32; NUM_CONTROLS],
    ix: &'static Ix,
    pose: Pose,
    /// How far the chin and the lower lip drop, and their sideways shift (face units).
    jaw_drop: f32,
    jaw_shift: f32,
}

/// One brow band: top edge inner -> outer, bottom edge inner -> outer.
#[derive(Clone, Copy)]
struct Brow {
    top: [Pt; 3],
    bottom: [Pt; 3],
}

/// The nose's shapes, which the wrinkle control moves together.
struct Nose {
    outline: [Pt; 4],
    nostrils: [Pt; 2],
    wrinkles: [[Pt; 2]; 3],
    /// The Nose Wrinkle value.
    wrinkle: f32,
}

/// The four lip lines (corner, right, middle, left, corner) and the teeth's lower edge.
struct Mouth {
    upper_inner: [Pt; 5],
    upper_outer: [Pt; 5],
    lower_inner: [Pt; 5],
    lower_outer: [Pt; 5],
    teeth: [Pt; 3],
}

impl<'a> Rig<'a> {
    /// Resolves the pose (head and neck rotations about their pivots, the image mapping) and
    /// the jaw once, so that each feature below is only its own arithmetic.
    fn new(c: &'a [f32; NUM_CONTROLS], width: u32, height: u32) -> Rig<'a> {
        let ix = ix();
        let (w, h) = (width as f32, height as f32);
        let pose = Pose {
            head: rotation(
                val(c, ix.head_pitch),
                val(c, ix.head_roll),
                val(c, ix.head_yaw),
            ),
            head_pivot: [0.0, 0.3, -0.6],
            neck: rotation(val(c, ix.neck_pitch), val(c, ix.neck_roll), 0.0),
            neck_pivot: [0.0, 2.0, -0.6],
            centre: Pt {
                x: 0.5 * w,
                y: 0.44 * h,
            },
            scale_px: 0.25 * w.min(h),
        };
        Rig {
            c,
            ix,
            pose,
            jaw_drop: (1.0 - val(c, ix.jaw_pitch)) * 0.34,
            jaw_shift: dev(c, ix.jaw_yaw) * 0.36,
        }
    }

    #[inline]
    fn val(&self, i: usize) -> f32 {
        val(self.c, i)
    }

    #[inline]
    fn dev(&self, i: usize) -> f32 {
        dev(self.c, i)
    }

    /// A feature point on the head: features sit on the head ellipsoid's front surface; `z` is
    /// given relative to a surface depth of 0.5 (so 0.95 for the nose tip means 0.45 in front
    /// of the surface).
    #[inline]
    fn ph(&self, x: f32, y: f32, z: f32) -> Pt {
        let [a, b, c] = HEAD_AXES;
        let inside = (1.0 - (x / a).powi(2) - (y / b).powi(2)).max(0.0);
        let surface = HEAD_CENTRE[2] + 0.97 * c * inside.sqrt();
        self.pose.project_head([x, y, surface + (z - 0.5)])
    }

    /// The neck: its top follows the neck's rotation, its base stays put in the image.
    fn neck(&self) -> [Pt; 4] {
        let pose = &self.pose;
        let neck_top = [[-0.5, 1.0, -0.4], [0.5, 1.0, -0.4]];
        [
            pose.project_neck(neck_top[0]),
            pose.project_neck(neck_top[1]),
            pose.image_point([0.62, 3.0]),
            pose.image_point([-0.62, 3.0]),
        ]
    }

    /// Side `s`'s brow: each end rises with its control (0.3 face units over the range).
    fn brow(&self, s: usize) -> Brow {
        let ix = self.ix;
        let sx = if s == 0 { 1.0 } else { -1.0 };
        let yi = -0.56 - self.dev(ix.brow_inner[s]) * 0.30;
        let yo = -0.60 - self.dev(ix.brow_outer[s]) * 0.30;
        let ym = 0.5 * (yi + yo) - 0.07;
        let pts = [(0.20, yi, 0.1), (0.45, ym, 0.075), (0.72, yo, 0.05)];
        let mut brow = Brow {
            top: [Pt::default(); 3],
            bottom: [Pt::default(); 3],
        };
        for (k, &(x, y, thick)) in pts.iter().enumerate() {
            brow.top[k] = self.ph(sx * x, y - thick * 0.5, 0.55);
            brow.bottom[k] = self.ph(sx * x, y + thick * 0.5, 0.55);
        }
        brow
    }

    /// Side `s`'s eye: lids opened by their controls, the iris moved by the gaze.
    fn eye(&self, s: usize) -> Eye {
        let ix = self.ix;
        let scale_px = self.pose.scale_px;
        let sx = if s == 0 { 1.0 } else { -1.0 };
        let (cx, cy) = (sx * 0.42, -0.28);
        let half_h = 0.13;
        let open_up = half_h * (self.val(ix.lid_upper[s]) + 1.0) / 3.0;
        let open_lo = 0.8 * half_h * (self.val(ix.lid_lower[s]) + 1.0) / 3.0;
        let inner = self.ph(cx - sx * 0.21, cy + 0.01, 0.5);
        let outer = self.ph(cx + sx * 0.21, cy - 0.01, 0.5);
        // A quadratic through both corners peaks halfway to its control point.
        let upper_ctrl = self.ph(cx, cy - 2.0 * open_up, 0.5);
        let lower_ctrl = self.ph(cx, cy + 2.0 * open_lo, 0.5);
        let crease_ctrl = self.ph(cx, cy - 2.0 * open_up - 0.09, 0.5);
        let gx = 0.12 * self.val(ix.gaze_phi) / 2.3;
        let gy = -0.075 * self.val(ix.gaze_theta) / 1.1;
        let iris = self.ph(cx + gx, cy + gy, 0.52);
        let mut socket = [Pt::default(); 6];
        for (k, p) in socket.iter_mut().enumerate() {
            let a = k as f32 / 6.0 * std::f32::consts::TAU;
            *p = self.ph(cx + 0.3 * a.cos(), cy - 0.02 + 0.2 * a.sin(), 0.48);
        }
        Eye {
            inner,
            outer,
            upper_ctrl,
            lower_ctrl,
            crease_ctrl,
            iris,
            iris_r_px: 0.085 * scale_px,
            pupil_r_px: 0.038 * scale_px,
            socket,
        }
    }

    /// The nose: the wrinkle lifts the wings and nostrils and creases the bridge.
    fn nose(&self) -> Nose {
        let nw = self.val(self.ix.nose_wrinkle);
        let lift = 0.05 * nw;
        let outline = [
            self.ph(0.0, -0.18, 0.7),
            self.ph(-0.16 - 0.03 * nw, 0.23 - lift, 0.62),
            self.ph(0.0, 0.27 - 0.5 * lift, 0.95),
            self.ph(0.16 + 0.03 * nw, 0.23 - lift, 0.62),
        ];
        let nostrils = [
            self.ph(0.075, 0.25 - lift, 0.75),
            self.ph(-0.075, 0.25 - lift, 0.75),
        ];
        let mut wrinkles = [[Pt::default(); 2]; 3];
        for (k, wr) in wrinkles.iter_mut().enumerate() {
            let y = -0.13 + 0.055 * k as f32 - 0.02 * nw;
            let half = (0.05 + 0.03 * k as f32) * nw;
            *wr = [self.ph(-half, y, 0.72), self.ph(half, y, 0.72)];
        }
        Nose {
            outline,
            nostrils,
            wrinkles,
            wrinkle: nw,
        }
    }

    /// The mouth: corners, lip lines and teeth, all following the jaw. Index order along every
    /// lip line: face's right corner (image left), right, middle, left, face's left corner.
    fn mouth(&self) -> Mouth {
        let ix = self.ix;
        let (jaw_drop, jaw_shift) = (self.jaw_drop, self.jaw_shift);
        let corner: [Pt; 2] = std::array::from_fn(|s| {
            let sx = if s == 0 { 1.0 } else { -1.0 };
            let x = sx * (0.34 + 0.24 * self.dev(ix.corner_stretch[s])) + 0.3 * jaw_shift;
            let y = 0.63 - 0.30 * self.dev(ix.corner_raise[s]) + 0.25 * jaw_drop;
            self.ph(x, y, 0.5)
        });
        // Lip-point side order L, M, R -> line positions 3, 2, 1.
        let xs = [0.15f32, 0.0, -0.15];
        let top_curl = 0.035 + 0.07 * self.val(ix.lip_top_curl);
        let bottom_curl = 0.04 + 0.08 * self.val(ix.lip_bottom_curl);
        let mut m = Mouth {
            upper_inner: [Pt::default(); 5],
            upper_outer: [Pt::default(); 5],
            lower_inner: [Pt::default(); 5],
            lower_outer: [Pt::default(); 5],
            teeth: [Pt::default(); 3],
        };
        for (k, &x) in xs.iter().enumerate() {
            let pos = 3 - k;
            let yu = 0.615 - 0.22 * self.dev(ix.lip_top_raise[k]);
            let yl = 0.625 + jaw_drop + 0.25 * self.dev(ix.lip_bottom_depress[k]);
            let xl = x + jaw_shift * 0.9;
            let z = if k == 1 { 0.66 } else { 0.62 };
            let taper = if k == 1 { 1.0 } else { 0.85 };
            m.upper_inner[pos] = self.ph(x, yu, z);
            m.upper_outer[pos] = self.ph(x, yu - top_curl * taper, z);
            m.lower_inner[pos] = self.ph(xl, yl.max(yu + 0.004), z);
            m.lower_outer[pos] = self.ph(xl, yl.max(yu + 0.004) + bottom_curl * taper, z);
            let gap = (yl - yu).max(0.0);
            m.teeth[2 - k] = self.ph(x, yu + (0.6 * gap).min(0.05), z - 0.02);
        }
        for line in [
            &mut m.upper_inner,
            &mut m.upper_outer,
            &mut m.lower_inner,
            &mut m.lower_outer,
        ] {
            line[0] = corner[1];
            line[4] = corner[0];
        }
        m
    }
}
