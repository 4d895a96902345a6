//! Dataset I/O in the public X2C layout.
//!
//! ```text
//! DIR/metadata.jsonl   one line per image: {"file_name": "images0/000123.png", "ctrl_value": [30 floats]}
//! DIR/images0/         images 0..9999; images1/ holds 10000..19999, and so on (idx // 10000)
//! DIR/landmarks.jsonl  (x2c renders) {"file_name": ..., "landmarks": [[x, y], ...]} in pixels
//! DIR/dataset.json     (x2c renders) how it was made: seed, size, look, dt, threshold, counts,
//!                      control and landmark names, angle unit
//! DIR/split.json       (x2c renders) seeded 80/20 split: {"seed": S, "train": [...], "test": [...]}
//! DIR/images.raw       (x2c renders with `--raw N`, instead of the PNG folders) every image
//!                      shrunk to N x N as whole-pixel box sums, u16 little-endian, HWC, in
//!                      metadata order; `file_name` is then `images.raw/<idx, 6 digits>`
//! ```
//!
//! * `file_name` **includes** the folder and is relative to `DIR` (what a Hugging Face
//!   `imagefolder` metadata file needs). The reader also takes a bare name and then looks in
//!   `images<line // 10000>/`.
//! * `ctrl_value` holds the 30 controls in canonical (alphabetical) order. x2c writes
//!   canonical units (radians for gaze/head/neck); the reader converts a release that stores
//!   angles in degrees when told so ([`AngleUnit::Degrees`]).

use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use x2c_shared::schema::{deg_to_rad_where_angle, NUM_CONTROLS};
use x2c_sim::rng::Rng;
use x2c_sim::Pt;

pub const METADATA: &str = "metadata.jsonl";
pub const LANDMARKS: &str = "landmarks.jsonl";
pub const MANIFEST: &str = "dataset.json";
pub const SPLIT: &str = "split.json";
/// Images per `images<k>/` folder.
pub const PER_FOLDER: usize = 10_000;
/// The one file a raw render writes its images to (see the module docs).
pub const RAW_IMAGES: &str = "images.raw";

/// Unit of the angle-valued controls in a metadata file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AngleUnit {
    Radians,
    Degrees,
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} line {line}: {message}")]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("image index {idx} is out of range: the dataset has {len} images")]
    Index { idx: usize, len: usize },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One metadata line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetaLine {
    pub file_name: String,
    pub ctrl_value: Vec<f32>,
}

/// One landmarks line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LandmarkLine {
    pub file_name: String,
    pub landmarks: Vec<[f32; 2]>,
}

/// `images<idx // 10000>/<idx, 6 digits>.png`, relative to the dataset directory.
pub fn file_name_for(idx: usize) -> String {
    format!("images{}/{idx:06}.png", idx / PER_FOLDER)
}

/// `images.raw/<idx, 6 digits>`: a record of a raw render (its image is record `idx` of
/// `images.raw`; no such file exists).
pub fn raw_name_for(idx: usize) -> String {
    format!("{RAW_IMAGES}/{idx:06}")
}

/// A dataset on disk: its records in metadata order.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    /// Image path relative to `dir`, per record.
    pub files: Vec<String>,
    /// Controls per record, canonical order and units (radians).
    pub controls: Vec<[f32; NUM_CONTROLS]>,
}

impl Dataset {
    /// Reads `dir/metadata.jsonl`; angles in `unit` are converted to radians.
    pub fn open(dir: &Path, unit: AngleUnit) -> Result<Dataset, DatasetError> {
        let path = dir.join(METADATA);
        let f = std::fs::File::open(&path).map_err(io(&path))?;
        let mut files = Vec::new();
        let mut controls = Vec::new();
        for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
            let line = line.map_err(io(&path))?;
            if line.trim().is_empty() {
                continue;
            }
            let bad = |message: String| DatasetError::Line {
                path: path.clone(),
                line: i + 1,
                message,
            };
            let m: MetaLine = serde_json::from_str(&line).map_err(|e| bad(e.to_string()))?;
            let v: [f32; NUM_CONTROLS] = m.ctrl_value.as_slice().try_into().map_err(|_| {
                bad(format!(
                    "ctrl_value has {} values, expected {NUM_CONTROLS}",
                    m.ctrl_value.len()
                ))
            })?;
            if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("ctrl_value[{k}] is not a finite number")));
            }
            let mut v = v;
            if unit == AngleUnit::Degrees {
                deg_to_rad_where_angle(&mut v);
            }
            let idx = files.len();
            let name = if m.file_name.contains('/') {
                m.file_name
            } else {
                format!("images{}/{}", idx / PER_FOLDER, m.file_name)
            };
            if name.starts_with('/') || name.split('/').any(|c| c == "..") {
                return Err(bad(format!(
                    "file_name {name:?} must stay inside the dataset directory"
                )));
            }
            files.push(name);
            controls.push(v);
        }
        Ok(Dataset {
            dir: dir.to_path_buf(),
            files,
            controls,
        })
    }

    pub fn len(&self) -> usize {
        self.files.len()
    }

    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    pub fn image_path(&self, idx: usize) -> Result<PathBuf, DatasetError> {
        let f = self.files.get(idx).ok_or(DatasetError::Index {
            idx,
            len: self.len(),
        })?;
        if f.starts_with(&format!("{RAW_IMAGES}/")) {
            return Err(DatasetError::Invalid {
                path: self.dir.join(RAW_IMAGES),
                message: "a raw render (`--raw`) holds shrunk images for training only, no \
                          image files: render without --raw for this command"
                    .into(),
            });
        }
        Ok(self.dir.join(f))
    }

    /// Landmarks per record from `landmarks.jsonl`, if the dataset has them.
    pub fn landmarks(&self) -> Result<Option<Vec<Vec<Pt>>>, DatasetError> {
        let path = self.dir.join(LANDMARKS);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io(&path)(e)),
        };
        let mut out = Vec::new();
        for (i, line) in text.lines().enumerate().filter(|l| !l.1.trim().is_empty()) {
            let l: LandmarkLine = serde_json::from_str(line).map_err(|e| DatasetError::Line {
                path: path.clone(),
                line: i + 1,
                message: e.to_string(),
            })?;
            out.push(
                l.landmarks
                    .iter()
                    .map(|p| Pt { x: p[0], y: p[1] })
                    .collect(),
            );
        }
        if out.len() != self.len() {
            return Err(DatasetError::Invalid {
                path,
                message: format!("{} lines for {} images", out.len(), self.len()),
            });
        }
        Ok(Some(out))
    }
}

/// Where a writer puts the images.
enum Images {
    /// One PNG file per record, in `images<k>/`.
    Png,
    /// Appended to `images.raw` (already encoded by the caller: box sums).
    Raw(BufWriter<std::fs::File>),
}

/// Appends records to a dataset directory (metadata and landmarks, images by the caller).
pub struct Writer {
    dir: PathBuf,
    meta: BufWriter<std::fs::File>,
    marks: BufWriter<std::fs::File>,
    images: Images,
    next: usize,
}

impl Writer {
    /// Starts a new dataset in `dir`; refuses one that already holds a dataset.
    pub fn create(dir: &Path) -> Result<Writer, DatasetError> {
        Writer::open(dir, false)
    }

    /// Like [`Writer::create`], the images appended to `images.raw` instead of PNG files.
    pub fn create_raw(dir: &Path) -> Result<Writer, DatasetError> {
        Writer::open(dir, true)
    }

    fn open(dir: &Path, raw: bool) -> Result<Writer, DatasetError> {
        let meta_path = dir.join(METADATA);
        if meta_path.exists() {
            return Err(DatasetError::Invalid {
                path: meta_path,
                message: "already exists; choose an empty output directory".into(),
            });
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let open = |p: PathBuf| {
            std::fs::File::create(&p)
                .map(BufWriter::new)
                .map_err(io(&p))
        };
        Ok(Writer {
            dir: dir.to_path_buf(),
            meta: open(meta_path)?,
            marks: open(dir.join(LANDMARKS))?,
            images: if raw {
                Images::Raw(open(dir.join(RAW_IMAGES))?)
            } else {
                Images::Png
            },
            next: 0,
        })
    }

    pub fn len(&self) -> usize {
        self.next
    }

    pub fn is_empty(&self) -> bool {
        self.next == 0
    }

    /// Writes one record: the encoded image bytes (a PNG file's, or a raw writer's record),
    /// its controls and landmarks. Returns its index.
    pub fn push(
        &mut self,
        image: &[u8],
        controls: &[f32; NUM_CONTROLS],
        landmarks: &[Pt],
    ) -> Result<usize, DatasetError> {
        let idx = self.next;
        let name = match &mut self.images {
            Images::Png => {
                let name = file_name_for(idx);
                let path = self.dir.join(&name);
                if idx.is_multiple_of(PER_FOLDER) {
                    if let Some(p) = path.parent() {
                        std::fs::create_dir_all(p).map_err(io(p))?;
                    }
                }
                std::fs::write(&path, image).map_err(io(&path))?;
                name
            }
            Images::Raw(f) => {
                f.write_all(image).map_err(io(&self.dir.join(RAW_IMAGES)))?;
                raw_name_for(idx)
            }
        };
        let meta = MetaLine {
            file_name: name.clone(),
            ctrl_value: controls.to_vec(),
        };
        let marks = LandmarkLine {
            file_name: name,
            landmarks: landmarks.iter().map(|p| [p.x, p.y]).collect(),
        };
        let (mp, lp) = (self.dir.join(METADATA), self.dir.join(LANDMARKS));
        let json = |p: &Path, v: &dyn erased_json::Line| {
            v.line().map_err(|e| DatasetError::Invalid {
                path: p.to_path_buf(),
                message: e.to_string(),
            })
        };
        writeln!(self.meta, "{}", json(&mp, &meta)?).map_err(io(&mp))?;
        writeln!(self.marks, "{}", json(&lp, &marks)?).map_err(io(&lp))?;
        self.next += 1;
        Ok(idx)
    }

    pub fn finish(mut self) -> Result<usize, DatasetError> {
        self.meta.flush().map_err(io(&self.dir.join(METADATA)))?;
        self.marks.flush().map_err(io(&self.dir.join(LANDMARKS)))?;
        if let Images::Raw(f) = &mut self.images {
            f.flush().map_err(io(&self.dir.join(RAW_IMAGES)))?;
        }
        Ok(self.next)
    }
}

mod erased_json {
    /// One JSON line of either record type.
    pub trait Line {
        fn line(&self) -> serde_json::Result<String>;
    }
    impl<T: serde::Serialize> Line for T {
        fn line(&self) -> serde_json::Result<String> {
            serde_json::to_string(self)
        }
    }
}

/// A seeded train/test split of record indices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Split {
    pub seed: u64,
    pub train: Vec<usize>,
    pub test: Vec<usize>,
}

/// Shuffles `0..n` with `seed` and holds out `round(n * test_fraction)` for test; both lists
/// are sorted. The same `(n, seed)` always gives the same split.
pub fn split(n: usize, seed: u64, test_fraction: f64) -> Split {
    let mut idx: Vec<usize> = (0..n).collect();
    Rng::stream(seed, 0x5917).shuffle(&mut idx);
    let n_test = ((n as f64) * test_fraction.clamp(0.0, 1.0)).round() as usize;
    let mut test = idx[..n_test].to_vec();
    let mut train = idx[n_test..].to_vec();
    test.sort_unstable();
    train.sort_unstable();
    Split { seed, train, test }
}

/// Writes `value` as pretty JSON to `path`.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), DatasetError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| DatasetError::Invalid {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    std::fs::write(path, text + "\n").map_err(io(path))
}
