//! A model's metadata (`ModelProto.metadata_props`) read straight from the ONNX file, without
//! ONNX Runtime: the warp stage checks the mapping model's `source_image` at start and must not
//! build a whole inference session (or even need the runtime library) for that.
//!
//! ONNX files are protocol buffers. Only the top level is walked: every field but
//! `metadata_props` (field 14, `StringStringEntryProto { key = 1; value = 2; }`) is skipped by
//! its wire length, so the graph and its weights are never decoded. The whole file is read once
//! (a mapping model is a few MB).

use std::path::{Path, PathBuf};

use x2c_shared::contract::{ContractError, ModelContract, CONTRACT_KEY};

use crate::ModelError;

const METADATA_PROPS: u64 = 14;

/// Why a file's bytes are not an ONNX model.
#[derive(Debug, thiserror::Error)]
#[error("not an ONNX model: {0}")]
pub struct NotOnnx(&'static str);

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn done(&self) -> bool {
        self.pos >= self.buf.len()
    }

    fn varint(&mut self) -> Result<u64, NotOnnx> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self.buf.get(self.pos).ok_or(NotOnnx("truncated varint"))?;
            self.pos += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(NotOnnx("varint longer than 10 bytes"))
    }

    fn bytes(&mut self, n: u64) -> Result<&'a [u8], NotOnnx> {
        let n = usize::try_from(n).map_err(|_| NotOnnx("field length"))?;
        let end = self.pos.checked_add(n).ok_or(NotOnnx("field length"))?;
        let s = self
            .buf
            .get(self.pos..end)
            .ok_or(NotOnnx("field runs past the end"))?;
        self.pos = end;
        Ok(s)
    }

    /// The next field: (number, wire type, payload for length-delimited fields).
    fn field(&mut self) -> Result<(u64, Option<&'a [u8]>), NotOnnx> {
        let key = self.varint()?;
        let (num, wire) = (key >> 3, key & 7);
        if num == 0 {
            return Err(NotOnnx("field number 0"));
        }
        match wire {
            0 => {
                self.varint()?;
                Ok((num, None))
            }
            1 => {
                self.bytes(8)?;
                Ok((num, None))
            }
            2 => {
                let n = self.varint()?;
                Ok((num, Some(self.bytes(n)?)))
            }
            5 => {
                self.bytes(4)?;
                Ok((num, None))
            }
            _ => Err(NotOnnx("unknown wire type")),
        }
    }
}

/// Every `metadata_props` entry of an ONNX model's bytes, in file order.
pub fn metadata_of(bytes: &[u8]) -> Result<Vec<(String, String)>, NotOnnx> {
    let mut r = Reader { buf: bytes, pos: 0 };
    let mut out = Vec::new();
    while !r.done() {
        let (num, payload) = r.field()?;
        let (METADATA_PROPS, Some(entry)) = (num, payload) else {
            continue;
        };
        let mut e = Reader { buf: entry, pos: 0 };
        let (mut key, mut value) = (String::new(), String::new());
        while !e.done() {
            match e.field()? {
                (1, Some(k)) => key = String::from_utf8_lossy(k).into_owned(),
                (2, Some(v)) => value = String::from_utf8_lossy(v).into_owned(),
                _ => {}
            }
        }
        out.push((key, value));
    }
    Ok(out)
}

/// The metadata of the ONNX file at `path`.
pub fn read_metadata(path: &Path) -> Result<Vec<(String, String)>, ModelError> {
    let p = || PathBuf::from(path);
    if !path.is_file() {
        return Err(ModelError::Missing { path: p() });
    }
    let bytes = std::fs::read(path).map_err(|e| ModelError::Runtime {
        path: p(),
        msg: e.to_string(),
    })?;
    metadata_of(&bytes).map_err(|e| ModelError::Runtime {
        path: p(),
        msg: e.to_string(),
    })
}

/// The model contract of the ONNX file at `path`, checked as [`crate::MappingModel::load`]
/// checks it, without a session (so the graph itself is not checked: the regress stage does that).
pub fn read_contract(path: &Path) -> Result<ModelContract, ModelError> {
    let meta = read_metadata(path)?;
    let Some((_, json)) = meta.iter().find(|(k, _)| k == CONTRACT_KEY) else {
        return Err(ModelError::Contract {
            path: path.to_path_buf(),
            contract: ContractError::Missing,
        });
    };
    ModelContract::from_json(json).map_err(|contract| ModelError::Contract {
        path: path.to_path_buf(),
        contract,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/x2c-default.onnx")
    }

    #[test]
    fn reads_the_same_contract_as_a_session() {
        let c = read_contract(&shipped()).expect("the shipped model has a contract");
        let m = crate::MappingModel::load(&shipped(), 1).expect("loads");
        assert_eq!(c.model_id, m.contract.model_id);
        assert_eq!(c.source_image, m.contract.source_image);
        assert_eq!(c.input.width, m.contract.input.width);
    }

    #[test]
    fn hand_made_metadata_is_found_among_other_fields() {
        // ir_version = 8 (varint), graph (field 7, 3 opaque bytes), metadata_props {a: b}.
        let bytes = [
            0x08, 0x08, 0x3a, 0x03, 1, 2, 3, 0x72, 0x06, 0x0a, 0x01, b'a', 0x12, 0x01, b'b',
        ];
        assert_eq!(
            metadata_of(&bytes).unwrap(),
            vec![("a".to_string(), "b".to_string())]
        );
    }

    #[test]
    fn garbage_and_truncation_are_refused() {
        assert!(
            metadata_of(&[0x72, 0x10, 1]).is_err(),
            "length past the end"
        );
        assert!(metadata_of(&[0x0f]).is_err(), "wire type 7");
        let missing = Path::new("/nonexistent/model.onnx");
        assert!(matches!(
            read_contract(missing),
            Err(ModelError::Missing { .. })
        ));
    }

    #[test]
    fn a_model_without_contract_is_refused_by_name() {
        let p =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models/no-contract.onnx");
        assert!(matches!(
            read_contract(&p),
            Err(ModelError::Contract {
                contract: ContractError::Missing,
                ..
            })
        ));
    }
}
