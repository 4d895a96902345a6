//! The model contract: what a mapping-network ONNX file promises about its input and output.
//!
//! Stored as JSON under the ONNX metadata key [`CONTRACT_KEY`]; specified in
//! `docs/model-contract.md`. Python training writes it, the regress stage and `x2c eval` read it,
//! and both preprocess from it, so training and deployment cannot drift apart (e.g. the public
//! X2CNet code trains on BGR and infers on RGB).

use serde::{Deserialize, Serialize};

use crate::schema::{self, NUM_CONTROLS};

/// ONNX metadata key that holds the contract JSON.
pub const CONTRACT_KEY: &str = "x2c.contract";
/// The contract version this build reads and writes.
pub const CONTRACT_VERSION: u32 = 1;

/// Order of the colour channels the model's input expects (frames are RGB).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ChannelOrder {
    /// Red, green, blue: the frame's own order.
    #[serde(rename = "RGB")]
    Rgb,
    /// Blue, green, red (OpenCV's order): the frame's channels are swapped.
    #[serde(rename = "BGR")]
    Bgr,
}

/// The model's input tensor, and the preprocessing that makes it from an RGB frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    /// ONNX input tensor name.
    pub name: String,
    /// Only "NCHW" (float32, dynamic or fixed batch) is defined in version 1.
    pub layout: String,
    /// Input height in pixels, 8..=1024.
    pub height: u32,
    /// Input width in pixels, 8..=1024.
    pub width: u32,
    /// Channel order of the input tensor.
    pub channel_order: ChannelOrder,
    /// Pixel bytes are multiplied by this first (1/255 maps 0..255 to 0..1).
    pub scale: f32,
    /// Then `(x - mean[c]) / std[c]` per channel, in `channel_order`.
    pub mean: [f32; 3],
    /// Per-channel divisor, after the mean is subtracted (each > 0), in `channel_order`.
    pub std: [f32; 3],
    /// How the frame is resized to `height x width`: "bilinear" (the default) or "area"
    /// ([`Resize`]).
    #[serde(default = "bilinear")]
    pub resize: String,
}

fn bilinear() -> String {
    "bilinear".into()
}

/// The contract's resize modes (docs/model-contract.md, "Preprocessing").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resize {
    /// Bilinear with half-pixel centres, edge-clamped, no antialiasing (torch `interpolate`,
    /// `align_corners=False`): what the paper's code does.
    Bilinear,
    /// Each output pixel is the mean of the source pixels its box covers, weighted by overlap
    /// (cv2 `INTER_AREA` when shrinking). Shrinking 512 -> 64 bilinearly samples 2 of every 8
    /// pixels, so a feature that moves a few source pixels mostly moves between the samples;
    /// the box mean keeps such a shift visible as a proportional change.
    Area,
}

impl Resize {
    /// The mode a contract spells `s` (`bilinear`, `area`), if any.
    pub fn parse(s: &str) -> Option<Resize> {
        match s {
            "bilinear" => Some(Resize::Bilinear),
            "area" => Some(Resize::Area),
            _ => None,
        }
    }
}

impl InputSpec {
    /// The resize mode; `validate` has refused any other spelling, so an unknown one here is a
    /// contract that skipped validation, and is treated as the default.
    pub fn resize_mode(&self) -> Resize {
        Resize::parse(&self.resize).unwrap_or(Resize::Bilinear)
    }
}

/// The model's output tensor: one value per control, in its own order and units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    /// ONNX output tensor name; shape `[N, controls.len()]`, float32.
    pub name: String,
    /// Control names, in the order of the output's last axis.
    pub controls: Vec<String>,
    /// Unit of each output ("unit" or "rad"), same order as `controls`.
    pub units: Vec<String>,
}

/// A mapping model's contract (docs/model-contract.md), stored under [`CONTRACT_KEY`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelContract {
    /// The contract's format version; must be [`CONTRACT_VERSION`].
    pub contract_version: u32,
    /// Short id carried in every control message (at most 48 bytes are kept).
    pub model_id: String,
    /// False for a model with untrained (random) weights: its outputs mean nothing.
    pub trained: bool,
    /// e.g. "resnet18", "tiny-cnn".
    pub backbone: String,
    /// Hash of the training data's metadata, if trained.
    #[serde(default)]
    pub training_data_hash: Option<String>,
    /// Identity (hash) of the source robot image a warp stage must use in front of this model.
    #[serde(default)]
    pub source_image: Option<String>,
    /// How the warp outputs it was trained on framed the source image (`whole`, `crop`,
    /// `paste-back`; absent = `whole`, what x2c's own renders are).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_framing: Option<crate::config::SourceFraming>,
    /// What the model takes, and how a frame is preprocessed into it.
    pub input: InputSpec,
    /// What the model returns: the 30 controls, by name and unit.
    pub output: OutputSpec,
}

/// Why a model's contract is missing or unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ContractError {
    /// The model has no [`CONTRACT_KEY`] metadata.
    #[error("no `{CONTRACT_KEY}` metadata (a mapping model must carry its contract; see docs/model-contract.md)")]
    Missing,
    /// The metadata is not contract JSON (serde's message).
    #[error("`{CONTRACT_KEY}` is not valid contract JSON: {0}")]
    Json(String),
    /// A `contract_version` this build does not read.
    #[error("contract_version {actual}, expected {CONTRACT_VERSION}")]
    Version {
        /// The version the contract states.
        actual: u32,
    },
    /// A field's value is outside the contract.
    #[error("contract field `{field}`: expected {expected}, actual {actual}")]
    Field {
        /// The field's path, e.g. `input.layout`.
        field: &'static str,
        /// What the contract allows there.
        expected: String,
        /// What the model's contract has.
        actual: String,
    },
}

impl ModelContract {
    /// Parses contract JSON and [`validate`](ModelContract::validate)s it.
    pub fn from_json(s: &str) -> Result<ModelContract, ContractError> {
        let c: ModelContract =
            serde_json::from_str(s).map_err(|e| ContractError::Json(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// The contract as JSON, the form stored under [`CONTRACT_KEY`].
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("contract serialises")
    }

    /// Checks everything that can be checked without the model: version, layout, and that the
    /// outputs are exactly the 30 canonical controls in canonical units.
    pub fn validate(&self) -> Result<(), ContractError> {
        let field = |field, expected: &str, actual: String| ContractError::Field {
            field,
            expected: expected.to_string(),
            actual,
        };
        if self.contract_version != CONTRACT_VERSION {
            return Err(ContractError::Version {
                actual: self.contract_version,
            });
        }
        if self.input.layout != "NCHW" {
            return Err(field(
                "input.layout",
                "\"NCHW\"",
                format!("{:?}", self.input.layout),
            ));
        }
        if Resize::parse(&self.input.resize).is_none() {
            return Err(field(
                "input.resize",
                "\"bilinear\" or \"area\"",
                format!("{:?}", self.input.resize),
            ));
        }
        for (f, v) in [
            ("input.height", self.input.height),
            ("input.width", self.input.width),
        ] {
            if !(8..=1024).contains(&v) {
                return Err(field(f, "8..=1024", v.to_string()));
            }
        }
        if !(self.input.scale.is_finite() && self.input.scale > 0.0) {
            return Err(field(
                "input.scale",
                "a positive number",
                self.input.scale.to_string(),
            ));
        }
        if self.input.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(field(
                "input.std",
                "3 positive numbers",
                format!("{:?}", self.input.std),
            ));
        }
        let names = &self.output.controls;
        if names.len() != NUM_CONTROLS {
            return Err(field(
                "output.controls",
                &format!("{NUM_CONTROLS} control names"),
                format!("{} names", names.len()),
            ));
        }
        for n in names {
            if schema::index_of(n).is_none() {
                return Err(field(
                    "output.controls",
                    "only x2c control names",
                    format!("unknown {n:?}"),
                ));
            }
        }
        for c in schema::controls() {
            if !names.iter().any(|n| n == c.name) {
                return Err(field(
                    "output.controls",
                    "all 30 controls",
                    format!("{:?} missing", c.name),
                ));
            }
        }
        if self.output.units.len() != names.len() {
            return Err(field(
                "output.units",
                &format!("{} units", names.len()),
                format!("{} units", self.output.units.len()),
            ));
        }
        for (n, u) in names.iter().zip(&self.output.units) {
            let c = &schema::controls()[schema::index_of(n).expect("checked above")];
            if u != c.unit.as_str() {
                return Err(field(
                    "output.units",
                    c.unit.as_str(),
                    format!("{u:?} for {n:?}"),
                ));
            }
        }
        Ok(())
    }

    /// For each output position, the canonical index of its control.
    pub fn output_to_canonical(&self) -> [usize; NUM_CONTROLS] {
        let mut map = [0usize; NUM_CONTROLS];
        for (j, n) in self.output.controls.iter().enumerate().take(NUM_CONTROLS) {
            map[j] = schema::index_of(n).unwrap_or(0);
        }
        map
    }

    /// A contract for a model that outputs the canonical order (what x2c's tools write).
    pub fn canonical(
        model_id: &str,
        trained: bool,
        backbone: &str,
        height: u32,
        width: u32,
    ) -> ModelContract {
        ModelContract {
            contract_version: CONTRACT_VERSION,
            model_id: model_id.to_string(),
            trained,
            backbone: backbone.to_string(),
            training_data_hash: None,
            source_image: None,
            source_framing: None,
            input: InputSpec {
                name: "image".into(),
                layout: "NCHW".into(),
                height,
                width,
                channel_order: ChannelOrder::Rgb,
                scale: 1.0 / 255.0,
                mean: [0.4885, 0.4294, 0.3233],
                std: [0.1382, 0.1195, 0.1087],
                resize: bilinear(),
            },
            output: OutputSpec {
                name: "controls".into(),
                controls: schema::names().map(String::from).collect(),
                units: schema::controls()
                    .iter()
                    .map(|c| c.unit.as_str().to_string())
                    .collect(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_framing_is_optional_and_closed() {
        let c = ModelContract::canonical("m", false, "tiny", 64, 64);
        let j = c.to_json();
        assert!(!j.contains("source_framing"), "absent means whole: {j}");
        let with = j.replacen('{', "{\"source_framing\":\"paste-back\",", 1);
        assert_eq!(
            ModelContract::from_json(&with).unwrap().source_framing,
            Some(crate::config::SourceFraming::PasteBack)
        );
        let bad = j.replacen('{', "{\"source_framing\":\"zoomed\",", 1);
        assert!(ModelContract::from_json(&bad).is_err());
    }

    #[test]
    fn canonical_round_trips() {
        let c = ModelContract::canonical("m", false, "tiny-cnn", 64, 64);
        let back = ModelContract::from_json(&c.to_json()).unwrap();
        assert_eq!(back, c);
        assert_eq!(back.output_to_canonical()[5], 5);
    }

    #[test]
    fn wrong_controls_are_named() {
        let mut c = ModelContract::canonical("m", false, "x", 64, 64);
        c.output.controls.pop();
        c.output.units.pop();
        let e = ModelContract::from_json(&c.to_json())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("output.controls") && e.contains("30") && e.contains("29"),
            "{e}"
        );

        let mut c = ModelContract::canonical("m", false, "x", 64, 64);
        c.output.controls[3] = "Ear Wiggle".into();
        let e = ModelContract::from_json(&c.to_json())
            .unwrap_err()
            .to_string();
        assert!(e.contains("Ear Wiggle"), "{e}");

        let mut c = ModelContract::canonical("m", false, "x", 64, 64);
        let hy = schema::index_of("Head Yaw").unwrap();
        c.output.units[hy] = "deg".into();
        let e = ModelContract::from_json(&c.to_json())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("output.units") && e.contains("rad") && e.contains("deg"),
            "{e}"
        );
    }

    #[test]
    fn resize_is_bilinear_by_default_area_on_request_and_nothing_else() {
        let mut c = ModelContract::canonical("m", false, "x", 64, 64);
        assert_eq!(c.input.resize_mode(), Resize::Bilinear);
        c.input.resize = "area".into();
        let back = ModelContract::from_json(&c.to_json()).unwrap();
        assert_eq!(back.input.resize_mode(), Resize::Area);
        c.input.resize = "cubic".into();
        let e = ModelContract::from_json(&c.to_json())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("input.resize") && e.contains("area") && e.contains("cubic"),
            "{e}"
        );
    }

    #[test]
    fn permuted_outputs_map_back() {
        let mut c = ModelContract::canonical("m", false, "x", 64, 64);
        c.output.controls.reverse();
        c.output.units.reverse();
        c.validate().unwrap();
        assert_eq!(c.output_to_canonical()[0], 29);
    }

    #[test]
    fn version_and_json_errors() {
        let mut c = ModelContract::canonical("m", false, "x", 64, 64);
        c.contract_version = 7;
        assert!(matches!(
            ModelContract::from_json(&c.to_json()),
            Err(ContractError::Version { actual: 7 })
        ));
        assert!(matches!(
            ModelContract::from_json("{"),
            Err(ContractError::Json(_))
        ));
    }

    /// The fixtures the Python validator's tests run too (`train/tests/test_contract_fixtures.py`):
    /// every valid one accepted; every invalid one refused, and where the refusal is a rule of
    /// `validate` (not a type or shape that serde refuses) it names the field the file name
    /// gives (`<field>--<why>.json`).
    #[test]
    fn the_shared_fixtures() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/contracts");
        let read = |kind: &str| -> Vec<(String, String)> {
            let mut v: Vec<_> = std::fs::read_dir(dir.join(kind))
                .unwrap()
                .map(|e| e.unwrap().path())
                .filter(|p| p.extension().is_some_and(|x| x == "json"))
                .map(|p| {
                    let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
                    (stem, std::fs::read_to_string(&p).unwrap())
                })
                .collect();
            v.sort();
            v
        };
        let valid = read("valid");
        assert!(valid.len() >= 4);
        for (name, text) in &valid {
            if let Err(e) = ModelContract::from_json(text) {
                panic!("{name}: {e}");
            }
        }
        let invalid = read("invalid");
        assert!(invalid.len() >= 20);
        let mut by_rule = 0;
        for (name, text) in &invalid {
            let field = name.split_once("--").map_or(name.as_str(), |(f, _)| f);
            match ModelContract::from_json(text) {
                Ok(_) => panic!("{name}: accepted"),
                Err(ContractError::Field { field: f, .. }) => {
                    assert_eq!(f, field, "{name}");
                    by_rule += 1;
                }
                Err(ContractError::Version { .. }) => {
                    assert_eq!(field, "contract_version", "{name}");
                    by_rule += 1;
                }
                Err(ContractError::Json(_)) | Err(ContractError::Missing) => {}
            }
        }
        assert!(by_rule >= 12, "{by_rule} refusals by rule");
    }
}
