//! LMKC, the landmark baseline: an ONNX MLP from an image's 2D landmarks to the 30 controls,
//! trained by `train/` (`x2c_train/lmkc.py`) on the mapping network's training split.
//!
//! Its metadata key [`LMKC_KEY`] holds JSON that says how to feed it; it is checked before the
//! model runs, as the regress stage checks a mapping model's contract:
//! `input.landmarks` must be the renderer's landmark names in order (`x2c_sim::LANDMARK_NAMES`),
//! `input.normalization` `"xy_over_image_size"` (x / image width, y / image height, flattened
//! `[x0, y0, x1, y1, ...]`), `output.controls` all 30 controls once each, `output.units` their
//! units. `input.quantize_px` (absent or 0: exact) snaps each landmark to the centre of its
//! Q x Q pixel cell first ([`snap`]): the renderer's landmarks are exact, a detector's are not,
//! and Q = 8 on a 512 px image is the 64 px grid the shipped model sees.

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::Tensor;
use serde::Deserialize;
use x2c_shared::schema::{self, NUM_CONTROLS};
use x2c_sim::{Pt, LANDMARK_NAMES};

pub const LMKC_KEY: &str = "x2c.lmkc";
pub const LMKC_VERSION: u32 = 1;
pub const NORMALIZATION: &str = "xy_over_image_size";

#[derive(Debug, thiserror::Error)]
pub enum LmkcError {
    #[error("LMKC model {path}: file not found")]
    Missing { path: PathBuf },
    #[error("LMKC model {path}: {msg}")]
    Runtime { path: PathBuf, msg: String },
    #[error(
        "LMKC model {path}: no `{LMKC_KEY}` metadata (train it with `python -m x2c_train lmkc`)"
    )]
    NoMetadata { path: PathBuf },
    #[error("LMKC model {path}: {field}: expected {expected}, actual {actual}")]
    Field {
        path: PathBuf,
        field: &'static str,
        expected: String,
        actual: String,
    },
}

#[derive(Debug, Clone, Deserialize)]
struct InputMeta {
    name: String,
    landmarks: Vec<String>,
    normalization: String,
    #[serde(default)]
    quantize_px: u32,
}

#[derive(Debug, Clone, Deserialize)]
struct OutputMeta {
    name: String,
    controls: Vec<String>,
    units: Vec<String>,
}

/// The part of the metadata the runtime depends on (other keys describe the training).
#[derive(Debug, Clone, Deserialize)]
pub struct LmkcMeta {
    pub lmkc_version: u32,
    pub model_id: String,
    #[serde(default)]
    pub training_data_hash: Option<String>,
    input: InputMeta,
    output: OutputMeta,
}

/// A landmark coordinate (pixels) moved to the centre of its `q`-pixel cell; `q` = 0: as is.
/// f32 in the order `x2c_train.lmkc.snap` computes it, so training and evaluation agree exactly.
pub fn snap(v: f32, q: u32) -> f32 {
    if q == 0 {
        return v;
    }
    let q = q as f32;
    ((v / q).floor() + 0.5) * q
}

pub struct LmkcModel {
    pub path: PathBuf,
    pub meta: LmkcMeta,
    session: Session,
    input: Tensor<f32>,
    out_to_canon: [usize; NUM_CONTROLS],
}

/// An ONNX Runtime session on the model: one thread, no spinning (LMKC is a tiny MLP run
/// beside the mapping model).
fn open_session(path: &Path) -> Result<Session, LmkcError> {
    let env = x2c_model::ortlib::environment().map_err(|msg| LmkcError::runtime(path, msg))?;
    (|| -> ort::Result<Session> {
        let b = Session::builder(env)?.with_intra_threads(1)?;
        let mut b = b.with_intra_op_spinning(false)?;
        b.commit_from_file(path)
    })()
    .map_err(|e| LmkcError::runtime(path, e.to_string()))
}

impl LmkcError {
    fn runtime(path: &Path, msg: String) -> LmkcError {
        LmkcError::Runtime {
            path: path.to_path_buf(),
            msg,
        }
    }

    fn field(path: &Path, field: &'static str, expected: String, actual: String) -> LmkcError {
        LmkcError::Field {
            path: path.to_path_buf(),
            field,
            expected,
            actual,
        }
    }
}

impl LmkcMeta {
    /// Reads and parses the [`LMKC_KEY`] metadata of a loaded model.
    fn of(session: &Session, path: &Path) -> Result<LmkcMeta, LmkcError> {
        let json = {
            let m = session
                .metadata()
                .map_err(|e| LmkcError::runtime(path, format!("metadata: {e}")))?;
            m.custom(LMKC_KEY)
        };
        let Some(json) = json else {
            return Err(LmkcError::NoMetadata {
                path: path.to_path_buf(),
            });
        };
        serde_json::from_str(&json).map_err(|e| {
            LmkcError::field(path, LMKC_KEY, "LMKC metadata JSON".into(), e.to_string())
        })
    }

    /// The input side of the contract: this version, the normalisation and the renderer's
    /// landmarks in order, which is what [`LmkcModel::infer`] feeds.
    fn check_input(&self, path: &Path) -> Result<(), LmkcError> {
        if self.lmkc_version != LMKC_VERSION {
            return Err(LmkcError::field(
                path,
                "lmkc_version",
                LMKC_VERSION.to_string(),
                self.lmkc_version.to_string(),
            ));
        }
        if self.input.normalization != NORMALIZATION {
            return Err(LmkcError::field(
                path,
                "input.normalization",
                format!("{NORMALIZATION:?}"),
                format!("{:?}", self.input.normalization),
            ));
        }
        if self.input.landmarks != LANDMARK_NAMES {
            return Err(LmkcError::field(
                path,
                "input.landmarks",
                format!("the renderer's {} landmarks in order", LANDMARK_NAMES.len()),
                format!("{} names", self.input.landmarks.len()),
            ));
        }
        Ok(())
    }

    /// The output side: every control once with its unit. Returns where each output lands in
    /// the canonical order.
    fn control_order(&self, path: &Path) -> Result<[usize; NUM_CONTROLS], LmkcError> {
        let c = &self.output.controls;
        let mut out_to_canon = [0usize; NUM_CONTROLS];
        let mut seen = [false; NUM_CONTROLS];
        if c.len() != NUM_CONTROLS || self.output.units.len() != NUM_CONTROLS {
            return Err(LmkcError::field(
                path,
                "output.controls",
                format!("{NUM_CONTROLS} control names and units"),
                format!("{} names, {} units", c.len(), self.output.units.len()),
            ));
        }
        for (j, (n, u)) in c.iter().zip(&self.output.units).enumerate() {
            let Some(k) = schema::index_of(n).filter(|&k| !seen[k]) else {
                return Err(LmkcError::field(
                    path,
                    "output.controls",
                    "each x2c control once".into(),
                    format!("{n:?}"),
                ));
            };
            let want = schema::controls()[k].unit.as_str();
            if u != want {
                return Err(LmkcError::field(
                    path,
                    "output.units",
                    want.into(),
                    format!("{u:?} for {n:?}"),
                ));
            }
            seen[k] = true;
            out_to_canon[j] = k;
        }
        Ok(out_to_canon)
    }

    /// The tensors the metadata names exist in the graph.
    fn check_tensors(&self, session: &Session, path: &Path) -> Result<(), LmkcError> {
        if !session.inputs().iter().any(|o| o.name() == self.input.name) {
            return Err(LmkcError::field(
                path,
                "input tensor",
                format!("`{}`", self.input.name),
                "absent".into(),
            ));
        }
        if !session
            .outputs()
            .iter()
            .any(|o| o.name() == self.output.name)
        {
            return Err(LmkcError::field(
                path,
                "output tensor",
                format!("`{}`", self.output.name),
                "absent".into(),
            ));
        }
        Ok(())
    }
}

impl LmkcModel {
    pub fn load(path: &Path) -> Result<LmkcModel, LmkcError> {
        if !path.is_file() {
            return Err(LmkcError::Missing {
                path: path.to_path_buf(),
            });
        }
        let session = open_session(path)?;
        let meta = LmkcMeta::of(&session, path)?;
        meta.check_input(path)?;
        let out_to_canon = meta.control_order(path)?;
        meta.check_tensors(&session, path)?;
        let k2 = 2 * LANDMARK_NAMES.len();
        let input = Tensor::from_array(([1usize, k2], vec![0f32; k2]))
            .map_err(|e| LmkcError::runtime(path, format!("input tensor: {e}")))?;
        Ok(LmkcModel {
            path: path.to_path_buf(),
            meta,
            session,
            input,
            out_to_canon,
        })
    }

    /// The cell size the landmarks are snapped to before they are fed (0: exact).
    pub fn quantize_px(&self) -> u32 {
        self.meta.input.quantize_px
    }

    /// Controls (canonical order) from one image's landmarks (pixels) and its size.
    pub fn infer(
        &mut self,
        marks: &[Pt],
        width: usize,
        height: usize,
    ) -> Result<[f32; NUM_CONTROLS], LmkcError> {
        let p = self.path.clone();
        if marks.len() != LANDMARK_NAMES.len() {
            return Err(LmkcError::Field {
                path: p,
                field: "landmarks per image",
                expected: LANDMARK_NAMES.len().to_string(),
                actual: marks.len().to_string(),
            });
        }
        {
            let (_, buf) = self.input.extract_tensor_mut();
            let q = self.meta.input.quantize_px;
            for (k, m) in marks.iter().enumerate() {
                buf[2 * k] = snap(m.x, q) / width as f32;
                buf[2 * k + 1] = snap(m.y, q) / height as f32;
            }
        }
        let rt = |msg: String| LmkcError::Runtime {
            path: p.clone(),
            msg,
        };
        let outputs = self
            .session
            .run(ort::inputs![&self.input])
            .map_err(|e| rt(format!("inference: {e}")))?;
        let (_, data) = outputs[self.meta.output.name.as_str()]
            .try_extract_tensor::<f32>()
            .map_err(|e| rt(format!("output: {e}")))?;
        if data.len() < NUM_CONTROLS {
            return Err(rt(format!("output holds {} values", data.len())));
        }
        let mut out = [0f32; NUM_CONTROLS];
        for (j, &v) in data[..NUM_CONTROLS].iter().enumerate() {
            out[self.out_to_canon[j]] = v;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::snap;

    #[test]
    fn snap_moves_to_the_cell_centre() {
        assert_eq!(snap(13.7, 0), 13.7);
        assert_eq!(snap(13.7, 8), 12.0);
        assert_eq!(snap(16.0, 8), 20.0);
        assert_eq!(snap(15.999, 8), 12.0);
        assert_eq!(snap(0.0, 8), 4.0);
        assert_eq!(snap(511.9, 8), 508.0);
    }
}
