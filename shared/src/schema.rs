//! The control schema: the 30 facial/head controls of an Ameca-class robot face.
//!
//! The table is `shared/data/controls.csv`, committed into the crate and embedded at compile
//! time, so nothing reads a file at run time and there is exactly one copy of these facts.
//!
//! Canonical order is alphabetical by name (the order of the public X2C release and its labels).
//! Canonical units are the paper's: unitless actuator fractions for face controls, radians for
//! gaze, head and neck. [`from_paper_order`] and [`deg_to_rad_where_angle`] convert the other
//! conventions in circulation.

use std::sync::OnceLock;

/// Number of controls; every control vector in x2c has exactly this many values.
pub const NUM_CONTROLS: usize = 30;

const CONTROLS_CSV: &str = include_str!("../data/controls.csv");

/// Body part a control belongs to (the paper's grouping, used for per-group errors and UI).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Group {
    /// Eyebrows (inner and outer, left and right).
    Brow,
    /// Upper and lower eyelids.
    Eyelid,
    /// Gaze direction (Gaze Target Phi, Gaze Target Theta).
    Gaze,
    /// Nose Wrinkle.
    Nose,
    /// Jaw and lips.
    Mouth,
    /// Head pitch, roll and yaw.
    Head,
    /// Neck pitch and roll.
    Neck,
}

impl Group {
    /// Lower-case name, as in controls.csv and serde.
    pub fn as_str(self) -> &'static str {
        match self {
            Group::Brow => "brow",
            Group::Eyelid => "eyelid",
            Group::Gaze => "gaze",
            Group::Nose => "nose",
            Group::Mouth => "mouth",
            Group::Head => "head",
            Group::Neck => "neck",
        }
    }
}

/// Unit of a control's value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Unit {
    /// Unitless actuator fraction (brows, lids, mouth, nose).
    Unit,
    /// Radians (gaze, head, neck).
    Rad,
}

impl Unit {
    /// The spelling in controls.csv and model contracts (`unit`, `rad`).
    pub fn as_str(self) -> &'static str {
        match self {
            Unit::Unit => "unit",
            Unit::Rad => "rad",
        }
    }
}

/// One control: identity, legal range, neutral value and the X2C dataset statistics.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ControlSpec {
    /// Canonical (alphabetical) index, 0..30.
    pub index: usize,
    /// Index in the paper's tables (Jaw Pitch = 0 ... Neck Roll = 29).
    pub paper_index: usize,
    /// Full name, e.g. "Jaw Pitch": the key in model contracts.
    pub name: &'static str,
    /// Short name, e.g. "JP".
    pub abbrev: &'static str,
    /// Body part it belongs to.
    pub group: Group,
    /// Unit of its values.
    pub unit: Unit,
    /// Legal range (the paper's), in `unit`.
    pub min: f32,
    /// Upper end of the legal range, in `unit` (`min` is the lower end).
    pub max: f32,
    /// Resting value (the robot's neutral pose), in `unit`.
    pub neutral: f32,
    /// Statistics of the 100,000 X2C labels (paper Table 3).
    pub mean: f32,
    /// Standard deviation of the labels.
    pub std: f32,
    /// Smallest value in the labels.
    pub seen_min: f32,
    /// Largest value in the labels.
    pub seen_max: f32,
}

impl ControlSpec {
    /// Width of the legal range; used to normalise errors.
    pub fn range_width(&self) -> f32 {
        self.max - self.min
    }

    /// Clamps `v` into the legal range. NaN is not a value and must be handled by the caller.
    pub fn clamp(&self, v: f32) -> f32 {
        v.clamp(self.min, self.max)
    }

    /// Whether `v` is finite and inside the legal range.
    pub fn contains(&self, v: f32) -> bool {
        v.is_finite() && v >= self.min && v <= self.max
    }
}

/// The 30 controls in canonical (alphabetical) order.
pub fn controls() -> &'static [ControlSpec] {
    static TABLE: OnceLock<Vec<ControlSpec>> = OnceLock::new();
    TABLE
        .get_or_init(|| parse_table(CONTROLS_CSV).expect("embedded controls.csv is valid (tested)"))
}

/// Canonical control names, in order.
pub fn names() -> impl Iterator<Item = &'static str> {
    controls().iter().map(|c| c.name)
}

/// Canonical index of a control name (exact match), if any.
pub fn index_of(name: &str) -> Option<usize> {
    controls().iter().position(|c| c.name == name)
}

/// The neutral pose, canonical order.
pub fn neutral() -> [f32; NUM_CONTROLS] {
    let mut out = [0.0; NUM_CONTROLS];
    for c in controls() {
        out[c.index] = c.neutral;
    }
    out
}

/// Reorders a vector given in the paper's table order into canonical order.
pub fn from_paper_order(paper: &[f32; NUM_CONTROLS]) -> [f32; NUM_CONTROLS] {
    let mut out = [0.0; NUM_CONTROLS];
    for c in controls() {
        out[c.index] = paper[c.paper_index];
    }
    out
}

/// Reorders a canonical vector into the paper's table order.
pub fn to_paper_order(canonical: &[f32; NUM_CONTROLS]) -> [f32; NUM_CONTROLS] {
    let mut out = [0.0; NUM_CONTROLS];
    for c in controls() {
        out[c.paper_index] = canonical[c.index];
    }
    out
}

/// Converts the angle-valued controls (unit = rad) of a canonical vector from degrees to
/// radians; other controls are unchanged. The public X2C release may store angles in degrees.
pub fn deg_to_rad_where_angle(v: &mut [f32; NUM_CONTROLS]) {
    for c in controls() {
        if c.unit == Unit::Rad {
            v[c.index] = v[c.index].to_radians();
        }
    }
}

/// Error in the embedded table (only reachable if the committed CSV is edited badly).
#[derive(Debug, thiserror::Error)]
#[error("controls.csv line {line}: {msg}")]
pub struct TableError {
    /// 1-based line of controls.csv (0: the table as a whole, e.g. a control is missing).
    pub line: usize,
    /// What is wrong.
    pub msg: String,
}

fn parse_table(csv: &'static str) -> Result<Vec<ControlSpec>, TableError> {
    let mut lines = csv.lines().enumerate();
    let (_, header) = lines.next().ok_or(TableError {
        line: 1,
        msg: "empty".into(),
    })?;
    let cols: Vec<&str> = header.split(',').collect();
    let col = |name: &str| {
        cols.iter().position(|c| *c == name).ok_or(TableError {
            line: 1,
            msg: format!("missing column {name}"),
        })
    };
    let (c_paper, c_name, c_abbrev, c_group, c_alpha) = (
        col("paper_index")?,
        col("name")?,
        col("abbrev")?,
        col("group")?,
        col("alpha_index")?,
    );
    let (c_min, c_max, c_unit) = (col("range_min")?, col("range_max")?, col("range_unit")?);
    let (c_mean, c_std, c_smax, c_smin, c_neutral) = (
        col("mean")?,
        col("std")?,
        col("seen_max")?,
        col("seen_min")?,
        col("neutral")?,
    );
    let mut out: Vec<Option<ControlSpec>> = vec![None; NUM_CONTROLS];
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let err = |msg: String| TableError { line: i + 1, msg };
        let f: Vec<&'static str> = line.split(',').collect();
        if f.len() != cols.len() {
            return Err(err(format!("{} fields, expected {}", f.len(), cols.len())));
        }
        let num = |c: usize| {
            f[c].parse::<f32>()
                .map_err(|e| err(format!("column {}: {e}", cols[c])))
        };
        let idx = |c: usize| {
            f[c].parse::<usize>()
                .map_err(|e| err(format!("column {}: {e}", cols[c])))
        };
        let group = match f[c_group] {
            "brow" => Group::Brow,
            "eyelid" => Group::Eyelid,
            "gaze" => Group::Gaze,
            "nose" => Group::Nose,
            "mouth" => Group::Mouth,
            "head" => Group::Head,
            "neck" => Group::Neck,
            g => return Err(err(format!("unknown group {g}"))),
        };
        let unit = match f[c_unit] {
            "unit" => Unit::Unit,
            "rad" => Unit::Rad,
            u => return Err(err(format!("unknown unit {u}"))),
        };
        let index = idx(c_alpha)?;
        if index >= NUM_CONTROLS || out[index].is_some() {
            return Err(err(format!("bad or repeated alpha_index {index}")));
        }
        out[index] = Some(ControlSpec {
            index,
            paper_index: idx(c_paper)?,
            name: f[c_name],
            abbrev: f[c_abbrev],
            group,
            unit,
            min: num(c_min)?,
            max: num(c_max)?,
            neutral: num(c_neutral)?,
            mean: num(c_mean)?,
            std: num(c_std)?,
            seen_min: num(c_smin)?,
            seen_max: num(c_smax)?,
        });
    }
    out.into_iter()
        .enumerate()
        .map(|(i, c)| {
            c.ok_or(TableError {
                line: 0,
                msg: format!("no control with alpha_index {i}"),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_complete_and_alphabetical() {
        let c = controls();
        assert_eq!(c.len(), NUM_CONTROLS);
        let names: Vec<&str> = names().collect();
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted, "canonical order must be alphabetical");
        assert_eq!(c[0].name, "Brow Inner Left");
        assert_eq!(c[29].name, "Nose Wrinkle");
        let mut paper: Vec<usize> = c.iter().map(|c| c.paper_index).collect();
        paper.sort();
        assert_eq!(paper, (0..30).collect::<Vec<_>>());
    }

    #[test]
    fn neutral_and_stats_lie_in_legal_range() {
        for c in controls() {
            assert!(c.contains(c.neutral), "{} neutral {}", c.name, c.neutral);
            assert!(c.min < c.max);
            assert!(
                c.seen_min >= c.min - 1e-3 && c.seen_max <= c.max + 0.03,
                "{}",
                c.name
            );
        }
    }

    #[test]
    fn units_and_groups() {
        let hp = &controls()[index_of("Head Pitch").unwrap()];
        assert_eq!(hp.unit, Unit::Rad);
        assert_eq!(hp.group, Group::Head);
        assert_eq!((hp.min, hp.max), (-0.5, 0.3));
        assert_eq!(controls()[index_of("Jaw Pitch").unwrap()].paper_index, 0);
        assert_eq!(
            controls()
                .iter()
                .filter(|c| c.group == Group::Mouth)
                .count(),
            14
        );
    }

    #[test]
    fn paper_order_round_trip() {
        let mut canon = [0.0f32; NUM_CONTROLS];
        for (i, v) in canon.iter_mut().enumerate() {
            *v = i as f32;
        }
        let paper = to_paper_order(&canon);
        assert_eq!(paper[0], index_of("Jaw Pitch").unwrap() as f32);
        assert_eq!(from_paper_order(&paper), canon);
    }

    #[test]
    fn degrees_convert_only_angles() {
        let mut v = [90.0f32; NUM_CONTROLS];
        deg_to_rad_where_angle(&mut v);
        let hy = index_of("Head Yaw").unwrap();
        let jp = index_of("Jaw Pitch").unwrap();
        assert!((v[hy] - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert_eq!(v[jp], 90.0);
    }
}
