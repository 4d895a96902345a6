//! The paper's accuracy measures (Table 2) over a set of (prediction, truth) pairs.
//!
//! * per-sample error `e_i` = mean absolute error over the 30 controls of sample `i`;
//! * MAE = mean of `e_i`; SD = sample standard deviation of `e_i` (n - 1); SEM = SD / sqrt(n);
//!   95 % CI = MAE +- 1.96 SEM (the paper's SEM values follow from these with n = 20,000);
//! * SD two ways: `sd_samples` (= `sd`, over the per-sample means `e_i`) and `sd_controls` (over
//!   all 30 n individual control errors `|p_ij - t_ij|`, n*30 - 1). The paper's SD/MAE ratios
//!   (ResNet18 0.0650 / 0.0114 = 5.7, RC 0.81) are those of individual control errors: a mean
//!   over 30 controls cannot spread 5.7x its own mean on a set where the per-control errors do
//!   not. Its SEM column, SD / sqrt(20,000), divides that SD by the number of samples;
//! * per-control MAE, and per-group MAE (mean over the group's controls and the samples);
//! * range-normalised MAE: each control's absolute error divided by the width of its legal
//!   range (`controls.csv`), averaged over controls and samples, so unit-valued controls and
//!   radians weigh by how much of their range they miss.
//!
//! Values are in canonical units: unitless fractions, radians for gaze, head and neck.

use std::collections::BTreeMap;

use serde::Serialize;
use x2c_shared::schema::{controls, NUM_CONTROLS};

/// Running sums for one method.
#[derive(Debug, Clone)]
pub struct Accumulator {
    sample_errors: Vec<f64>,
    abs_sum: [f64; NUM_CONTROLS],
    /// Sum of the squares of every individual control error (for `sd_controls`).
    abs_sq_sum: f64,
}

impl Default for Accumulator {
    fn default() -> Self {
        Accumulator {
            sample_errors: Vec::new(),
            abs_sum: [0.0; NUM_CONTROLS],
            abs_sq_sum: 0.0,
        }
    }
}

/// One control's error.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ControlError {
    pub name: &'static str,
    pub abbrev: &'static str,
    pub group: &'static str,
    pub unit: &'static str,
    pub mae: f64,
    /// `mae` divided by the width of the control's legal range.
    pub mae_normalized: f64,
}

/// The measures of one method on one split.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    pub n: usize,
    pub mae: f64,
    /// SD over the per-sample errors (the same as `sd_samples`; SEM and the CI use it).
    pub sd: f64,
    pub sd_samples: f64,
    /// SD over every individual control error (what the paper's SD/MAE ratios imply).
    pub sd_controls: f64,
    pub sem: f64,
    pub ci95: [f64; 2],
    pub mae_normalized: f64,
    pub per_group: BTreeMap<&'static str, f64>,
    pub per_control: Vec<ControlError>,
}

impl Accumulator {
    /// Adds one sample (canonical order and units).
    pub fn add(&mut self, pred: &[f32; NUM_CONTROLS], truth: &[f32; NUM_CONTROLS]) {
        let mut sum = 0.0;
        for i in 0..NUM_CONTROLS {
            let e = (pred[i] as f64 - truth[i] as f64).abs();
            self.abs_sum[i] += e;
            self.abs_sq_sum += e * e;
            sum += e;
        }
        self.sample_errors.push(sum / NUM_CONTROLS as f64);
    }

    pub fn len(&self) -> usize {
        self.sample_errors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sample_errors.is_empty()
    }

    /// The measures so far (NaN everywhere for no samples).
    pub fn summary(&self) -> Summary {
        let n = self.sample_errors.len();
        let nf = n as f64;
        let mae = self.sample_errors.iter().sum::<f64>() / nf;
        let var = if n > 1 {
            self.sample_errors
                .iter()
                .map(|e| (e - mae) * (e - mae))
                .sum::<f64>()
                / (nf - 1.0)
        } else {
            f64::NAN
        };
        let sd = var.sqrt();
        let sem = sd / nf.sqrt();
        // Over n * 30 individual errors whose mean is the MAE.
        let m = nf * NUM_CONTROLS as f64;
        let sd_controls = if m > 1.0 {
            ((self.abs_sq_sum - m * mae * mae).max(0.0) / (m - 1.0)).sqrt()
        } else {
            f64::NAN
        };
        let per_control: Vec<ControlError> = controls()
            .iter()
            .map(|c| {
                let mae = self.abs_sum[c.index] / nf;
                ControlError {
                    name: c.name,
                    abbrev: c.abbrev,
                    group: c.group.as_str(),
                    unit: c.unit.as_str(),
                    mae,
                    mae_normalized: mae / c.range_width() as f64,
                }
            })
            .collect();
        let mut groups: BTreeMap<&'static str, (f64, usize)> = BTreeMap::new();
        for c in &per_control {
            let g = groups.entry(c.group).or_default();
            g.0 += c.mae;
            g.1 += 1;
        }
        Summary {
            n,
            mae,
            sd,
            sd_samples: sd,
            sd_controls,
            sem,
            ci95: [mae - 1.96 * sem, mae + 1.96 * sem],
            mae_normalized: per_control.iter().map(|c| c.mae_normalized).sum::<f64>()
                / NUM_CONTROLS as f64,
            per_group: groups
                .into_iter()
                .map(|(g, (s, k))| (g, s / k as f64))
                .collect(),
            per_control,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use x2c_shared::schema::{index_of, neutral};

    #[test]
    fn hand_computed_measures() {
        // Three samples whose only error is on Jaw Pitch (range 0..1): 0.3, 0.6, 0.9 over 30
        // controls gives per-sample errors 0.01, 0.02, 0.03.
        let jp = index_of("Jaw Pitch").unwrap();
        let truth = neutral();
        let mut acc = Accumulator::default();
        for e in [0.3f32, 0.6, 0.9] {
            let mut p = truth;
            p[jp] -= e;
            acc.add(&p, &truth);
        }
        let s = acc.summary();
        assert_eq!(s.n, 3);
        assert!((s.mae - 0.02).abs() < 1e-7, "{}", s.mae);
        // sample SD of 0.01, 0.02, 0.03 is 0.01
        assert!((s.sd - 0.01).abs() < 1e-7, "{}", s.sd);
        assert_eq!(s.sd_samples, s.sd);
        // Over the 90 individual errors: 0.3, 0.6, 0.9 and 87 zeros, mean 0.02:
        // sum of squares 1.26, so var = (1.26 - 90 * 0.0004) / 89.
        let want = ((1.26f64 - 90.0 * 0.0004) / 89.0).sqrt();
        assert!(
            (s.sd_controls - want).abs() < 1e-6,
            "{} vs {want}",
            s.sd_controls
        );
        assert!((s.sem - 0.01 / 3f64.sqrt()).abs() < 1e-7);
        assert!((s.ci95[0] - (s.mae - 1.96 * s.sem)).abs() < 1e-12);
        assert!((s.ci95[1] - (s.mae + 1.96 * s.sem)).abs() < 1e-12);
        let c = &s.per_control[jp];
        assert_eq!(c.name, "Jaw Pitch");
        assert!((c.mae - 0.6).abs() < 1e-6);
        assert!((c.mae_normalized - 0.6).abs() < 1e-6, "range width 1");
        // normalised MAE: 0.6 / 1 on one control of 30
        assert!((s.mae_normalized - 0.02).abs() < 1e-6);
        // mouth has 14 controls; only Jaw Pitch errs
        assert!((s.per_group["mouth"] - 0.6 / 14.0).abs() < 1e-6);
        assert_eq!(s.per_group["brow"], 0.0);
    }

    #[test]
    fn normalisation_uses_each_range() {
        // Eyelid Upper Left has range -1..2 (width 3): an error of 1.5 is half its range.
        let el = index_of("Eyelid Upper Left").unwrap();
        let truth = neutral();
        let mut p = truth;
        p[el] += 1.5;
        let mut acc = Accumulator::default();
        acc.add(&p, &truth);
        let s = acc.summary();
        let c = &s.per_control[el];
        assert!((c.mae - 1.5).abs() < 1e-6);
        assert!((c.mae_normalized - 0.5).abs() < 1e-6);
        assert!(s.sd.is_nan(), "one sample has no SD");
    }
}
