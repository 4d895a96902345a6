//! A mapping-network ONNX model behind its contract. Loading checks everything before the
//! stage reports ready: the contract, and that the graph's tensors match it. Errors name the
//! file and the expected vs actual value.

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::{Tensor, ValueType};
use x2c_shared::contract::{ContractError, ModelContract, CONTRACT_KEY};
use x2c_shared::NUM_CONTROLS;

use crate::preprocess::Resampler;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model {path}: file not found")]
    Missing { path: PathBuf },
    #[error("model {path}: {msg}")]
    Runtime { path: PathBuf, msg: String },
    #[error("model {path}: {contract}")]
    Contract {
        path: PathBuf,
        contract: ContractError,
    },
    #[error("model {path}: {what}: expected {expected}, actual {actual}")]
    Mismatch {
        path: PathBuf,
        what: String,
        expected: String,
        actual: String,
    },
}

/// A loaded, checked model with its reusable input buffer.
pub struct MappingModel {
    pub path: PathBuf,
    pub contract: ModelContract,
    session: Session,
    input: Tensor<f32>,
    out_to_canon: [usize; NUM_CONTROLS],
    resampler: Option<Resampler>,
}

fn dims(v: &ValueType) -> Option<Vec<i64>> {
    v.tensor_shape().map(|s| s.iter().copied().collect())
}

fn fmt_dims(d: &[i64]) -> String {
    let parts: Vec<String> = d
        .iter()
        .map(|&v| {
            if v < 0 {
                "N".to_string()
            } else {
                v.to_string()
            }
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

fn outlets(list: &[ort::value::Outlet]) -> String {
    list.iter()
        .map(|o| {
            format!(
                "{}{}",
                o.name(),
                dims(o.dtype()).map(|d| fmt_dims(&d)).unwrap_or_default()
            )
        })
        .collect::<Vec<_>>()
        .join(", ")
}

impl MappingModel {
    /// Loads `path` with `threads` intra-op threads (spinning off: these machines are shared).
    pub fn load(path: &Path, threads: usize) -> Result<MappingModel, ModelError> {
        let p = path.to_path_buf();
        if !path.is_file() {
            return Err(ModelError::Missing { path: p });
        }
        let rt = |msg: String| ModelError::Runtime {
            path: p.clone(),
            msg,
        };
        let env = crate::ortlib::environment().map_err(rt)?;
        let session = build_session(env, path, threads).map_err(rt)?;
        let contract_json = {
            let meta = session
                .metadata()
                .map_err(|e| rt(format!("metadata: {e}")))?;
            meta.custom(CONTRACT_KEY)
        };
        let contract = match contract_json {
            None => {
                return Err(ModelError::Contract {
                    path: p,
                    contract: ContractError::Missing,
                })
            }
            Some(j) => ModelContract::from_json(&j).map_err(|contract| ModelError::Contract {
                path: p.clone(),
                contract,
            })?,
        };
        let mismatch = |what: String, expected: String, actual: String| ModelError::Mismatch {
            path: p.clone(),
            what,
            expected,
            actual,
        };

        let spec = &contract.input;
        let Some(inp) = session.inputs().iter().find(|o| o.name() == spec.name) else {
            return Err(mismatch(
                "input tensor".into(),
                format!("`{}`", spec.name),
                outlets(session.inputs()),
            ));
        };
        let want_in = [-1, 3, spec.height as i64, spec.width as i64];
        let in_dims = dims(inp.dtype()).unwrap_or_default();
        let in_ok = in_dims.len() == 4
            && in_dims[1..] == want_in[1..]
            && (in_dims[0] == -1 || in_dims[0] == 1);
        if !in_ok {
            return Err(mismatch(
                format!("input `{}` shape", spec.name),
                fmt_dims(&want_in),
                fmt_dims(&in_dims),
            ));
        }
        if session.inputs().len() != 1 {
            return Err(mismatch(
                "number of inputs".into(),
                "1".into(),
                outlets(session.inputs()),
            ));
        }
        let out_name = &contract.output.name;
        let Some(out) = session
            .outputs()
            .iter()
            .find(|o| o.name() == out_name.as_str())
        else {
            return Err(mismatch(
                "output tensor".into(),
                format!("`{out_name}`"),
                outlets(session.outputs()),
            ));
        };
        let out_dims = dims(out.dtype()).unwrap_or_default();
        let k = contract.output.controls.len() as i64;
        let out_ok =
            out_dims.len() == 2 && out_dims[1] == k && (out_dims[0] == -1 || out_dims[0] == 1);
        if !out_ok {
            return Err(mismatch(
                format!("output `{out_name}` shape"),
                fmt_dims(&[-1, k]),
                fmt_dims(&out_dims),
            ));
        }
        let (h, w) = (spec.height as usize, spec.width as usize);
        let input = Tensor::from_array(([1usize, 3, h, w], vec![0f32; 3 * h * w]))
            .map_err(|e| rt(format!("input tensor: {e}")))?;
        let out_to_canon = contract.output_to_canonical();
        Ok(MappingModel {
            path: p,
            contract,
            session,
            input,
            out_to_canon,
            resampler: None,
        })
    }

    pub fn model_id(&self) -> &str {
        &self.contract.model_id
    }

    /// Preprocesses one RGB8 frame (read in place) and runs the network. Returns the 30 values
    /// in canonical order.
    pub fn infer(
        &mut self,
        frame: &[u8],
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<[f32; NUM_CONTROLS], ModelError> {
        self.prepare(frame, width, height, stride);
        self.run_prepared()
    }

    /// The preprocessing half of [`infer`](Self::infer): the frame, resized and normalised as
    /// the contract says, into the input tensor. Separate so benchmarks can time each half.
    pub fn prepare(&mut self, frame: &[u8], width: usize, height: usize, stride: usize) {
        let spec = &self.contract.input;
        let (mw, mh) = (spec.width as usize, spec.height as usize);
        if !self
            .resampler
            .as_ref()
            .is_some_and(|r| r.matches(width, height, spec.resize_mode()))
        {
            self.resampler = Some(Resampler::new(width, height, mw, mh, spec.resize_mode()));
        }
        let resampler = self.resampler.as_mut().expect("set above");
        let (_, buf) = self.input.extract_tensor_mut();
        resampler.run(frame, stride, spec, buf);
    }

    /// The model input [`prepare`](Self::prepare) wrote: NCHW float32, `3 * height * width`.
    pub fn prepared_input(&self) -> &[f32] {
        self.input.extract_tensor().1
    }

    /// Runs the network on whatever the input tensor holds (for benchmarks and eval).
    pub fn run_prepared(&mut self) -> Result<[f32; NUM_CONTROLS], ModelError> {
        let p = self.path.clone();
        let outputs =
            self.session
                .run(ort::inputs![&self.input])
                .map_err(|e| ModelError::Runtime {
                    path: p.clone(),
                    msg: format!("inference: {e}"),
                })?;
        let name = self.contract.output.name.as_str();
        let (_, data) =
            outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(|e| ModelError::Runtime {
                    path: p.clone(),
                    msg: format!("output: {e}"),
                })?;
        if data.len() < NUM_CONTROLS {
            return Err(ModelError::Mismatch {
                path: p,
                what: "output length".into(),
                expected: NUM_CONTROLS.to_string(),
                actual: data.len().to_string(),
            });
        }
        let mut canon = [0f32; NUM_CONTROLS];
        for (j, &v) in data[..NUM_CONTROLS].iter().enumerate() {
            canon[self.out_to_canon[j]] = v;
        }
        Ok(canon)
    }
}

fn build_session(
    env: &ort::environment::Environment,
    path: &Path,
    threads: usize,
) -> Result<Session, String> {
    let b = Session::builder(env).map_err(|e| e.to_string())?;
    let b = b.with_intra_threads(threads).map_err(|e| e.to_string())?;
    let b = b.with_inter_threads(1).map_err(|e| e.to_string())?;
    let mut b = b.with_intra_op_spinning(false).map_err(|e| e.to_string())?;
    b.commit_from_file(path).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/fixtures/models")
            .join(name)
    }

    fn frame(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect()
    }

    #[test]
    fn declared_output_order_is_mapped_to_canonical() {
        // permuted.onnx is the default network with its outputs reversed and a contract that
        // says so: after mapping, both must agree exactly.
        let default =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/x2c-untrained-tiny.onnx");
        let mut a = MappingModel::load(&default, 1).unwrap();
        let mut b = MappingModel::load(&fixture("permuted.onnx"), 1).unwrap();
        let f = frame(96, 80);
        let va = a.infer(&f, 96, 80, 96 * 3).unwrap();
        let vb = b.infer(&f, 96, 80, 96 * 3).unwrap();
        for (x, y) in va.iter().zip(vb.iter()) {
            assert!((x - y).abs() < 1e-6, "{va:?} vs {vb:?}");
        }
        for c in x2c_shared::schema::controls() {
            assert!(c.contains(va[c.index]), "{} {}", c.name, va[c.index]);
        }
    }

    #[test]
    fn different_frames_give_different_outputs() {
        let default =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/x2c-untrained-tiny.onnx");
        let mut m = MappingModel::load(&default, 1).unwrap();
        let a = m.infer(&frame(64, 64), 64, 64, 192).unwrap();
        let b = m.infer(&vec![0u8; 64 * 64 * 3], 64, 64, 192).unwrap();
        assert_ne!(a, b);
    }

    #[test]
    fn errors_name_file_and_mismatch() {
        let e = MappingModel::load(&fixture("wrong-shape.onnx"), 1)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("wrong-shape.onnx") && e.contains("expected [N, 30], actual [N, 29]"),
            "{e}"
        );
        let e = MappingModel::load(&fixture("no-contract.onnx"), 1)
            .err()
            .unwrap();
        assert!(
            matches!(
                e,
                ModelError::Contract {
                    contract: ContractError::Missing,
                    ..
                }
            ),
            "{e}"
        );
        let e = MappingModel::load(Path::new("/nope/x.onnx"), 1)
            .err()
            .unwrap();
        assert!(matches!(e, ModelError::Missing { .. }));
    }
}
