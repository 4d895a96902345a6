//! The LivePortrait ONNX bundle: a folder the user supplies (the weights cannot be shipped or
//! downloaded here). Every model's inputs and outputs are checked against the names and shapes
//! below when the stage starts, so a wrong file is refused before any frame flows, with an error
//! that names the file and the mismatch.
//!
//! Names and shapes are those of the widely used FasterLivePortrait export. Outputs of the
//! single-output models are bound by position (exports name them differently); the motion
//! extractor's seven outputs are bound by name (their order differs between exports). Only the
//! batch dimension may be dynamic.

use std::path::{Path, PathBuf};

use ort::session::Session;

use crate::session::{fmt_dims, open, signature, RunOptions, TensorDesc};

pub const APPEARANCE: &str = "appearance_feature_extractor.onnx";
pub const MOTION: &str = "motion_extractor.onnx";
pub const WARPING: &str = "warping_spade.onnx";
pub const STITCHING: &str = "stitching.onnx";

/// The bundle's face models (InsightFace's, as LivePortrait ships them): the detector, the
/// 106-point model and the 203-point landmark model ([`crate::landmarks`] runs them).
pub const DETECTOR: &str = "retinaface_det_static.onnx";
/// The 106-point face model of the bundle.
pub const POSE106: &str = "face_2dpose_106_static.onnx";
/// The 203-point landmark model of the bundle.
pub const LANDMARK: &str = "landmark.onnx";

/// FasterLivePortrait's TensorRT variant of warping_spade: its GridSample3D is a TensorRT plugin
/// op, which ONNX Runtime has no kernel for.
pub const WARPING_TRT: &str = "warping_spade-fix.onnx";

/// Motion-extractor outputs by name and their shapes.
pub const MOTION_OUTPUTS: [(&str, [i64; 2]); 7] = [
    ("pitch", [1, 66]),
    ("yaw", [1, 66]),
    ("roll", [1, 66]),
    ("t", [1, 3]),
    ("exp", [1, 63]),
    ("scale", [1, 1]),
    ("kp", [1, 63]),
];

/// What one model of the bundle must look like.
pub struct ModelSpec {
    pub file: &'static str,
    pub required: bool,
    pub inputs: &'static [(&'static str, &'static [i64])],
    /// Named outputs, or one unnamed output (`""`) bound by position, or outputs bound by
    /// position (`"#0"`, `"#1"`, ...; names vary between exports) checked by element count
    /// (with or without a batch axis; no dims = any).
    pub outputs: &'static [(&'static str, &'static [i64])],
    pub role: &'static str,
}

pub const SPECS: [ModelSpec; 6] = [
    ModelSpec {
        file: APPEARANCE,
        required: true,
        inputs: &[("img", &[1, 3, 256, 256])],
        outputs: &[("", &[1, 32, 16, 64, 64])],
        role: "source image -> 3-D appearance feature volume (run once)",
    },
    ModelSpec {
        file: MOTION,
        required: true,
        inputs: &[("img", &[1, 3, 256, 256])],
        outputs: &[
            ("pitch", &[1, 66]),
            ("yaw", &[1, 66]),
            ("roll", &[1, 66]),
            ("t", &[1, 3]),
            ("exp", &[1, 63]),
            ("scale", &[1, 1]),
            ("kp", &[1, 63]),
        ],
        role: "face crop -> head pose bins, translation, expression, scale, canonical keypoints",
    },
    ModelSpec {
        file: WARPING,
        required: true,
        inputs: &[
            ("feature_3d", &[1, 32, 16, 64, 64]),
            ("kp_driving", &[1, 21, 3]),
            ("kp_source", &[1, 21, 3]),
        ],
        outputs: &[("", &[1, 3, 512, 512])],
        role: "feature volume + keypoints -> 512x512 image in 0..1",
    },
    ModelSpec {
        file: STITCHING,
        required: false,
        inputs: &[("input", &[1, 126])],
        outputs: &[("", &[1, 65])],
        role: "source + driving keypoints -> keypoint deltas and (tx, ty)",
    },
    ModelSpec {
        file: "stitching_eye.onnx",
        required: false,
        inputs: &[("input", &[1, 66])],
        outputs: &[("", &[1, 63])],
        role: "eye retargeting (checked, not used)",
    },
    ModelSpec {
        file: "stitching_lip.onnx",
        required: false,
        inputs: &[("input", &[1, 65])],
        outputs: &[("", &[1, 63])],
        role: "lip retargeting (lip normalisation, with the face models)",
    },
];

/// FasterLivePortrait's face models (its `liveportrait_onnx/` folder has them): a face detector
/// (insightface's SCRFD), 106 landmarks (insightface 2d106det) and LivePortrait's own 203
/// landmarks. All three or none: with them the driving crop follows LivePortrait's landmark rule
/// and lip normalisation can run ([`crate::landmarks`]).
pub const FACE_SPECS: [ModelSpec; 3] = [
    ModelSpec {
        file: DETECTOR,
        required: false,
        inputs: &[("input.1", &[1, 3, 512, 512])],
        outputs: &[
            ("#0", &[8192, 1]),
            ("#1", &[2048, 1]),
            ("#2", &[512, 1]),
            ("#3", &[8192, 4]),
            ("#4", &[2048, 4]),
            ("#5", &[512, 4]),
            ("#6", &[8192, 10]),
            ("#7", &[2048, 10]),
            ("#8", &[512, 10]),
        ],
        role: "face detector (SCRFD): scores, boxes, 5 keypoints at strides 8/16/32",
    },
    ModelSpec {
        file: POSE106,
        required: false,
        inputs: &[("data", &[1, 3, 192, 192])],
        outputs: &[("#0", &[1, 212])],
        role: "106 face landmarks from the detected box",
    },
    ModelSpec {
        file: LANDMARK,
        required: false,
        inputs: &[("input", &[1, 3, 224, 224])],
        outputs: &[("#0", &[]), ("#1", &[]), ("#2", &[1, 406])],
        role: "LivePortrait's 203 face landmarks (driving crop, lip normalisation)",
    },
];

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("warp bundle {dir}: not a folder")]
    NoDir { dir: PathBuf },
    #[error("warp bundle: {path}: file not found (a LivePortrait bundle needs {file})")]
    Missing { path: PathBuf, file: &'static str },
    #[error("warp bundle: {path}: {msg}")]
    Runtime { path: PathBuf, msg: String },
    #[error("warp bundle: {path}: {what}: expected {expected}, actual {actual}")]
    Mismatch {
        path: PathBuf,
        what: String,
        expected: String,
        actual: String,
    },
    /// A tensor that is not float32 (an fp16 export, say): ONNX Runtime's CPU provider has no
    /// float16 kernel for GridSample, so such a bundle would start and then fail inside the
    /// runtime with an unclear type error. Refused up front instead.
    #[error("warp bundle: {path}: {kind} `{tensor}` is {dtype}; on the CPU provider x2c runs the LivePortrait models in float32 only (ONNX Runtime's CPU provider has no float16 GridSample): use the bundle's fp32 export (FasterLivePortrait's fp32 `liveportrait_onnx/` files, docs/warp.md) instead of its {dtype} one (float16 runs with execution_provider = \"cuda\")")]
    Dtype {
        path: PathBuf,
        kind: &'static str,
        tensor: String,
        dtype: String,
    },
    #[error("warp bundle: {path}: this is FasterLivePortrait's TensorRT file: its GridSample3D is a TensorRT plugin op that ONNX Runtime cannot run; put the bundle's `warping_spade.onnx` (the ONNX Runtime export, opset 20) beside it (docs/warp.md)")]
    TensorRtPlugin { path: PathBuf },
    #[error("warp bundle {dir}: has {present} but not {missing}: FasterLivePortrait's face models go together (all three, or none for BlazeFace framing; docs/warp.md)")]
    PartialFaceModels {
        dir: PathBuf,
        present: String,
        missing: String,
    },
}

/// Why `spec`'s file is absent: the TensorRT variant of warping_spade in its place is named.
fn missing(dir: &Path, spec: &ModelSpec) -> BundleError {
    let trt = dir.join(WARPING_TRT);
    if spec.file == WARPING && trt.is_file() {
        BundleError::TensorRtPlugin { path: trt }
    } else {
        BundleError::Missing {
            path: dir.join(spec.file),
            file: spec.file,
        }
    }
}

/// A session that would not build: ONNX Runtime's own words, with what to do when the cause is
/// an operator it has no kernel for (a TensorRT plugin file renamed, say).
fn runtime_error(path: &Path, msg: String) -> BundleError {
    let msg = if msg.contains("not a registered function/op")
        || msg.contains("No opset import for domain")
    {
        format!("{msg} (an operator ONNX Runtime cannot run: a TensorRT-only export such as {WARPING_TRT} under another name? docs/warp.md)")
    } else {
        msg
    };
    BundleError::Runtime {
        path: path.to_path_buf(),
        msg,
    }
}

fn dims_match(want: &[i64], have: &[i64]) -> bool {
    want.len() == have.len()
        && want
            .iter()
            .zip(have)
            .enumerate()
            .all(|(i, (w, h))| w == h || (i == 0 && *h == -1))
}

fn list(v: &[TensorDesc]) -> String {
    if v.is_empty() {
        return "none".into();
    }
    v.iter()
        .map(|t| t.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Checks a loaded model's signature against its spec.
/// `float16`: float16 tensors are accepted as well (the CUDA provider, [`RunOptions::accepts_float16`]).
pub fn check_signature(
    spec: &ModelSpec,
    path: &Path,
    ins: &[TensorDesc],
    outs: &[TensorDesc],
    float16: bool,
) -> Result<(), BundleError> {
    let check = SignatureCheck { path };
    // Element types first: an fp16 export has the right names and shapes.
    check.dtypes(ins, outs, float16)?;
    check.named("input", spec.inputs, ins)?;
    if ins.len() != spec.inputs.len() {
        return Err(check.mismatch(
            "number of inputs".into(),
            spec.inputs.len().to_string(),
            list(ins),
        ));
    }
    match spec.outputs {
        positional if positional.iter().all(|(n, _)| n.starts_with('#')) => {
            check.positional_outputs(positional, outs)
        }
        [("", want)] => check.single_output(want, outs),
        named => check.named("output", named, outs),
    }
}

/// The steps of [`check_signature`], one per way a spec binds tensors; each names the model's
/// file in its error.
struct SignatureCheck<'a> {
    path: &'a Path,
}

impl SignatureCheck<'_> {
    fn mismatch(&self, what: String, expected: String, actual: String) -> BundleError {
        BundleError::Mismatch {
            path: self.path.to_path_buf(),
            what,
            expected,
            actual,
        }
    }

    /// Refuses the first tensor, inputs before outputs, that is neither float32 nor (when
    /// `float16`) float16.
    fn dtypes(
        &self,
        ins: &[TensorDesc],
        outs: &[TensorDesc],
        float16: bool,
    ) -> Result<(), BundleError> {
        for (kind, list) in [("input", ins), ("output", outs)] {
            if let Some(t) = list
                .iter()
                .find(|t| t.dtype != "float32" && !(float16 && t.dtype == "float16"))
            {
                return Err(BundleError::Dtype {
                    path: self.path.to_path_buf(),
                    kind,
                    tensor: t.name.clone(),
                    dtype: t.dtype.clone(),
                });
            }
        }
        Ok(())
    }

    /// Tensors bound by name (`kind`: "input" or "output"): each wanted name is present with
    /// its shape. Extra tensors are not this step's concern.
    fn named(
        &self,
        kind: &str,
        wanted: &[(&str, &[i64])],
        have: &[TensorDesc],
    ) -> Result<(), BundleError> {
        for (name, want) in wanted {
            let Some(t) = have.iter().find(|t| t.name == *name) else {
                return Err(self.mismatch(
                    kind.into(),
                    format!("`{name}`{}", fmt_dims(want)),
                    list(have),
                ));
            };
            if !dims_match(want, &t.dims) {
                return Err(self.mismatch(
                    format!("{kind} `{name}` shape"),
                    fmt_dims(want),
                    fmt_dims(&t.dims),
                ));
            }
        }
        Ok(())
    }

    /// Outputs bound by position (`"#0"`, `"#1"`, ...): at least that many, each with the
    /// wanted number of elements (a negative batch axis counts as 1; no dims = any).
    fn positional_outputs(
        &self,
        positional: &[(&str, &[i64])],
        outs: &[TensorDesc],
    ) -> Result<(), BundleError> {
        if outs.len() < positional.len() {
            return Err(self.mismatch(
                "number of outputs".into(),
                format!("at least {}", positional.len()),
                list(outs),
            ));
        }
        for (i, (_, want)) in positional.iter().enumerate() {
            if want.is_empty() {
                continue;
            }
            let n = |d: &[i64]| -> i64 {
                d.iter()
                    .enumerate()
                    .map(|(k, &v)| if k == 0 && v < 0 { 1 } else { v })
                    .product()
            };
            if n(want) != n(&outs[i].dims) {
                return Err(self.mismatch(
                    format!("output {i} (`{}`) size", outs[i].name),
                    format!("{} values {}", n(want), fmt_dims(want)),
                    fmt_dims(&outs[i].dims),
                ));
            }
        }
        Ok(())
    }

    /// One unnamed output: exactly one, with the wanted shape.
    fn single_output(&self, want: &[i64], outs: &[TensorDesc]) -> Result<(), BundleError> {
        if outs.len() != 1 {
            return Err(self.mismatch("number of outputs".into(), "1".into(), list(outs)));
        }
        if !dims_match(want, &outs[0].dims) {
            return Err(self.mismatch(
                format!("output `{}` shape", outs[0].name),
                fmt_dims(want),
                fmt_dims(&outs[0].dims),
            ));
        }
        Ok(())
    }
}

/// One model of a bundle, loaded and checked.
pub struct Loaded {
    pub path: PathBuf,
    pub session: Session,
    pub inputs: Vec<TensorDesc>,
    pub outputs: Vec<TensorDesc>,
}

impl Loaded {
    /// Whether input `name` is float16 (fed through [`crate::precision::input`]).
    pub fn input_f16(&self, name: &str) -> bool {
        self.inputs
            .iter()
            .any(|t| t.name == name && t.dtype == "float16")
    }
}

pub(crate) fn load_one(
    dir: &Path,
    spec: &ModelSpec,
    opts: RunOptions,
) -> Result<Option<Loaded>, BundleError> {
    let path = dir.join(spec.file);
    if !path.is_file() {
        if spec.required {
            return Err(missing(dir, spec));
        }
        return Ok(None);
    }
    let session = open(&path, opts).map_err(|msg| runtime_error(&path, msg))?;
    let (inputs, outputs) = signature(&session);
    check_signature(spec, &path, &inputs, &outputs, opts.accepts_float16())?;
    Ok(Some(Loaded {
        path,
        session,
        inputs,
        outputs,
    }))
}

/// The sessions the warp path runs.
pub struct Bundle {
    pub dir: PathBuf,
    pub appearance: Loaded,
    pub motion: Loaded,
    pub warping: Loaded,
    pub stitching: Option<Loaded>,
    /// Lip retargeting (LivePortrait's lip normalisation, with the face models).
    pub stitching_lip: Option<Loaded>,
}

impl Bundle {
    /// Loads every model of `dir` and checks it; the first wrong file stops the load.
    pub fn load(dir: &Path, opts: RunOptions) -> Result<Bundle, BundleError> {
        if !dir.is_dir() {
            return Err(BundleError::NoDir {
                dir: dir.to_path_buf(),
            });
        }
        let req = |i: usize| -> Result<Loaded, BundleError> {
            load_one(dir, &SPECS[i], opts)?.ok_or_else(|| missing(dir, &SPECS[i]))
        };
        let appearance = req(0)?;
        let motion = req(1)?;
        let warping = req(2)?;
        let stitching = load_one(dir, &SPECS[3], opts)?;
        // Checked so that a broken optional file is reported, then released.
        load_one(dir, &SPECS[4], opts)?;
        let stitching_lip = load_one(dir, &SPECS[5], opts)?;
        Ok(Bundle {
            dir: dir.to_path_buf(),
            appearance,
            motion,
            warping,
            stitching,
            stitching_lip,
        })
    }
}

/// One row of `x2c models check`.
#[derive(Debug, serde::Serialize)]
pub struct ModelReport {
    pub file: &'static str,
    pub role: &'static str,
    pub present: bool,
    pub inputs: Vec<TensorDesc>,
    pub outputs: Vec<TensorDesc>,
    /// None = matches the spec.
    pub error: Option<String>,
}

/// Checks every model of a bundle and reports each (does not stop at the first error).
pub fn check_dir(dir: &Path, opts: RunOptions) -> Result<Vec<ModelReport>, BundleError> {
    if !dir.is_dir() {
        return Err(BundleError::NoDir {
            dir: dir.to_path_buf(),
        });
    }
    let mut out = Vec::new();
    for spec in SPECS.iter().chain(&FACE_SPECS) {
        let path = dir.join(spec.file);
        let mut r = ModelReport {
            file: spec.file,
            role: spec.role,
            present: path.is_file(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            error: None,
        };
        if !r.present {
            if spec.required {
                r.error = Some(missing(dir, spec).to_string());
            }
            out.push(r);
            continue;
        }
        match open(&path, opts) {
            Err(msg) => r.error = Some(runtime_error(&path, msg).to_string()),
            Ok(s) => {
                let (i, o) = signature(&s);
                if let Err(e) = check_signature(spec, &path, &i, &o, opts.accepts_float16()) {
                    r.error = Some(e.to_string());
                }
                r.inputs = i;
                r.outputs = o;
            }
        }
        out.push(r);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(name: &str, dims: &[i64]) -> TensorDesc {
        TensorDesc {
            name: name.into(),
            dims: dims.to_vec(),
            dtype: "float32".into(),
        }
    }

    #[test]
    fn a_float16_tensor_is_refused_naming_file_tensor_and_dtype() {
        let spec = &SPECS[1];
        let p = Path::new("/b/motion_extractor.onnx");
        let mut ins = [t("img", &[1, 3, 256, 256])];
        ins[0].dtype = "float16".into();
        let outs: Vec<TensorDesc> = MOTION_OUTPUTS.iter().map(|(n, d)| t(n, d)).collect();
        let e = check_signature(spec, p, &ins, &outs, false).unwrap_err();
        assert!(matches!(e, BundleError::Dtype { .. }));
        let e = e.to_string();
        assert!(
            e.contains("motion_extractor.onnx")
                && e.contains("input `img` is float16")
                && e.contains("fp32 export"),
            "{e}"
        );
        let mut outs = outs;
        outs[2].dtype = "int64".into();
        let e = check_signature(spec, p, &[t("img", &[1, 3, 256, 256])], &outs, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("output `roll` is int64"), "{e}");
    }

    #[test]
    fn signature_checks_name_the_mismatch() {
        let spec = &SPECS[1];
        let p = Path::new("/b/motion_extractor.onnx");
        let ins = [t("img", &[-1, 3, 256, 256])];
        let mut outs: Vec<TensorDesc> = MOTION_OUTPUTS.iter().map(|(n, d)| t(n, d)).collect();
        check_signature(spec, p, &ins, &outs, false).unwrap();
        outs[4] = t("exp", &[1, 62]);
        let e = check_signature(spec, p, &ins, &outs, false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("motion_extractor.onnx")
                && e.contains("output `exp` shape: expected [1, 63], actual [1, 62]"),
            "{e}"
        );
        let e = check_signature(spec, p, &[t("image", &[1, 3, 256, 256])], &outs, false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("expected `img`[1, 3, 256, 256], actual image[1, 3, 256, 256]"),
            "{e}"
        );
        // Only the batch dim may be dynamic.
        let e = check_signature(spec, p, &[t("img", &[1, 3, -1, 256])], &outs, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("actual [1, 3, N, 256]"), "{e}");
    }
}
