//! `x2c eval`: a mapping model's accuracy on an X2C-layout dataset, measured as the paper
//! measures it (Table 2: MAE, SD, SEM, 95 % CI; plus per control, per group and normalised by
//! each control's range) against its baselines RC, RT, MEAN and LMKC on the same split and seed.
//!
//! Images go through `x2c_model::MappingModel::infer` - the regress stage's own loader
//! (contract checks: a model without a contract or with other controls is refused exactly as
//! the stage refuses it) and its own preprocessing - so what is measured is what is deployed.
//!
//! [`EvalArgs`] + [`run`] are the command; the modules hold the logic.

pub mod baselines;
pub mod bench;
pub mod chart;
pub mod closed_loop;
pub mod lmkc;
pub mod metrics;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;
use sha2::{Digest, Sha256};
use x2c_dataset::layout::{self, AngleUnit, Dataset};
use x2c_model::MappingModel;
use x2c_shared::contract::ModelContract;
use x2c_shared::schema::NUM_CONTROLS;
use x2c_sim::Pt;

use crate::baselines::Baselines;
use crate::lmkc::LmkcModel;
use crate::metrics::{Accumulator, Summary};

/// The LMKC baseline trained with the shipped default model (same training data).
pub const DEFAULT_LMKC: &[u8] = include_bytes!("../../models/x2c-default.lmkc.onnx");
pub const DEFAULT_LMKC_NAME: &str = "x2c-default.lmkc.onnx";
/// The shipped model's detector-resolution LMKC: landmarks snapped to 8 px cells of the 512 px
/// renders, the 64 px grid the mapping network sees (`input.quantize_px` = 8).
pub const DEFAULT_LMKC_DETECTOR: &[u8] = include_bytes!("../../models/x2c-default.lmkc-q8.onnx");
pub const DEFAULT_LMKC_DETECTOR_NAME: &str = "x2c-default.lmkc-q8.onnx";

/// Which records are evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SplitArg {
    /// The held-out 20 % (split.json, or the seeded split when the dataset has none).
    Test,
    /// Every record (e.g. a set rendered with a seed the model never saw).
    All,
    /// The training 80 %: on the model's own training data, its gap to `test` is how much it
    /// memorised instead of learned.
    Train,
}

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Mapping model (ONNX with an x2c.contract); default: the shipped default model.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// X2C-layout dataset to evaluate on.
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_enum, default_value = "test")]
    pub split: SplitArg,
    /// Print one JSON object (model, baselines.{rc,rt,mean,lmkc}, ...) as the last line.
    #[arg(long)]
    pub json: bool,
    /// Dataset whose train split is the pool RT draws from and MEAN averages (the model's
    /// training data); default: DATA's own train split.
    #[arg(long)]
    pub train_data: Option<PathBuf>,
    /// LMKC baseline model; default: MODEL's stem + `.lmkc.onnx` beside it, or the shipped one
    /// with the shipped model.
    #[arg(long)]
    pub lmkc: Option<PathBuf>,
    /// LMKC on detector-resolution landmarks (a model with `input.quantize_px` > 0); default:
    /// MODEL's stem + `.lmkc-q8.onnx` beside it, or the shipped one with the shipped model.
    #[arg(long)]
    pub lmkc_detector: Option<PathBuf>,
    /// Seed of RC and RT (and of the 80/20 split when a dataset has no split.json).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Unit of the angle controls in metadata.jsonl (the real release may use degrees).
    #[arg(long, value_enum, default_value = "radians")]
    pub angles: AngleUnit,
    /// Per-control error chart (default `DATA/eval_<split>.png`).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Evaluate at most the first N records of the split.
    #[arg(long)]
    pub limit: Option<usize>,
    /// ONNX Runtime intra-op threads (the regress stage's default is 1).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Also time the regress path (preprocess + inference per frame) on the first N frames of
    /// the split against Python onnxruntime doing the same (needs the project venv).
    #[arg(long, value_name = "N")]
    pub bench: Option<usize>,
    /// Alternating Rust/Python rounds of --bench.
    #[arg(long, default_value_t = 3)]
    pub bench_rounds: usize,
    /// Python interpreter for --bench (default $X2C_PYTHON or .x2c/venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
}

/// One method's row.
#[derive(Debug, Clone, Serialize)]
pub struct MethodReport {
    pub name: String,
    #[serde(flatten)]
    pub summary: Summary,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    pub path: PathBuf,
    pub model_id: String,
    pub trained: bool,
    pub backbone: String,
    pub input: String,
    pub training_data_hash: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Baseline4 {
    pub rc: MethodReport,
    pub rt: MethodReport,
    pub mean: MethodReport,
    /// Absent (null) when the dataset has no landmarks or no LMKC model was found.
    pub lmkc: Option<MethodReport>,
    /// LMKC on the renderer's exact landmarks (close to an oracle: no detector sees them).
    pub lmkc_oracle: Option<MethodReport>,
    /// LMKC on landmarks snapped to a detector's resolution (`input.quantize_px`).
    pub lmkc_detector: Option<MethodReport>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub model: PathBuf,
    pub frame: String,
    pub rust: Vec<bench::SideBench>,
    pub python: Vec<bench::SideBench>,
    /// Median over rounds of each side's p50 total, ms.
    pub rust_total_p50_ms: f64,
    pub python_total_p50_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub data: PathBuf,
    pub data_hash: String,
    pub split: SplitArg,
    pub seed: u64,
    pub n: usize,
    pub model_info: ModelInfo,
    pub model: Summary,
    pub baselines: Baseline4,
    /// Where RT and MEAN drew their training samples from.
    pub baseline_pool: String,
    pub lmkc_model: Option<PathBuf>,
    pub lmkc_detector_model: Option<PathBuf>,
    pub notes: Vec<String>,
    pub png: PathBuf,
    pub seconds: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bench: Option<BenchReport>,
}

fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let d = Sha256::digest(&bytes);
    Ok(format!(
        "sha256:{}",
        d.iter().map(|b| format!("{b:02x}")).collect::<String>()
    ))
}

/// split.json of `d`, or the seeded 80/20 split (the same one `train/` makes).
fn split_of(d: &Dataset, seed: u64) -> Result<layout::Split> {
    let p = d.dir.join(layout::SPLIT);
    if p.is_file() {
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let s: layout::Split =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
        if let Some(bad) = s.train.iter().chain(&s.test).find(|&&i| i >= d.len()) {
            bail!(
                "{}: index {bad} outside the {} records",
                p.display(),
                d.len()
            );
        }
        return Ok(s);
    }
    Ok(layout::split(d.len(), seed, 0.2))
}

/// This process's scratch directory (the embedded models are written there). A guard: the
/// directory goes when it drops, so an evaluation that stops early with an error removes it
/// as a finished one does.
struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    fn create() -> Result<Scratch> {
        let dir = std::env::temp_dir().join(format!("x2c-eval-{}", std::process::id()));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Scratch { dir })
    }

    /// Writes an embedded model (`name`, `bytes`) into the directory, so that what loads
    /// models from files (ONNX Runtime, the Python side of --bench) can read it.
    fn write(&self, name: &str, bytes: &[u8]) -> Result<PathBuf> {
        let p = self.dir.join(name);
        std::fs::write(&p, bytes).with_context(|| format!("writing {}", p.display()))?;
        Ok(p)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Runs `x2c eval`. `default_model` is the model the binary ships (name, bytes).
pub fn run(a: EvalArgs, default_model: (&str, &[u8])) -> Result<()> {
    let r = evaluate(&a, default_model)?;
    write!(std::io::stdout().lock(), "{}", table(&r))?;
    if a.json {
        writeln!(std::io::stdout().lock(), "{}", serde_json::to_string(&r)?)?;
    }
    Ok(())
}

/// The evaluation behind `x2c eval` (also used by the tests).
pub fn evaluate(a: &EvalArgs, default_model: (&str, &[u8])) -> Result<EvalReport> {
    let started = Instant::now();
    let tmp = Scratch::create()?;
    let file = ModelFile::resolve(a, default_model, &tmp)?;
    let mut model = MappingModel::load(&file.path, a.threads)?;
    let ct = model.contract.clone();
    let mut notes = Vec::new();
    if !ct.trained {
        notes.push(format!(
            "model {} has UNTRAINED weights (contract trained = false)",
            ct.model_id
        ));
    }
    let sel = select(a, &ct, &mut notes)?;
    let (pool, pool_name) = baseline_pool(a, &sel, &mut notes)?;
    let mut base = Baselines::new(pool, a.seed)?;
    let mut lmkc = Lmkcs::load(a, &file, &ct, &sel.d, &tmp, &mut notes)?;

    let (methods, input_desc) = score(&sel, &mut model, &mut base, &mut lmkc)?;
    let model_summary = methods.model.summary();
    let baselines = methods.baselines(&lmkc);
    let png = png_path(a);
    write_chart(
        &model_summary,
        &baselines,
        lmkc.detector.is_some(),
        sel.idx.len(),
        &png,
    )?;

    let bench = a
        .bench
        .map(|n| run_bench(a, &sel.d, &sel.idx, n, &mut model, &file.path, &tmp.dir))
        .transpose()?;
    drop(tmp);
    Ok(EvalReport {
        data: a.data.clone(),
        data_hash: sel.data_hash,
        split: a.split,
        seed: a.seed,
        n: sel.idx.len(),
        model_info: file.info(default_model.0, &ct, input_desc),
        model: model_summary,
        baselines,
        baseline_pool: pool_name,
        lmkc_model: lmkc.main.map(|l| l.path),
        lmkc_detector_model: lmkc.detector.map(|l| l.path),
        notes,
        png,
        seconds: started.elapsed().as_secs_f64(),
        bench,
    })
}

/// The mapping model under test: its file, and whether it is the binary's shipped default
/// (which decides where the LMKC baselines come from and how the report names the model).
struct ModelFile {
    path: PathBuf,
    shipped: bool,
}

impl ModelFile {
    /// --model, or the shipped default written to the scratch directory.
    fn resolve(a: &EvalArgs, default_model: (&str, &[u8]), tmp: &Scratch) -> Result<ModelFile> {
        Ok(match &a.model {
            Some(m) => ModelFile {
                path: m.clone(),
                shipped: false,
            },
            None => ModelFile {
                path: tmp.write(default_model.0, default_model.1)?,
                shipped: true,
            },
        })
    }

    /// Where one LMKC baseline comes from: `given` explicitly, else the shipped one
    /// (`shipped` = name, bytes) with the shipped model, else the file beside the model with
    /// extension `beside_ext` when there is one.
    fn lmkc(
        &self,
        given: Option<&PathBuf>,
        shipped: (&str, &[u8]),
        beside_ext: &str,
        tmp: &Scratch,
    ) -> Result<Option<PathBuf>> {
        match (given, self.shipped) {
            (Some(p), _) => Ok(Some(p.clone())),
            (None, true) => tmp.write(shipped.0, shipped.1).map(Some),
            (None, false) => {
                let p = self.path.with_extension(beside_ext);
                Ok(p.is_file().then_some(p))
            }
        }
    }

    /// The report's description of the model (the shipped one named as such, not by the
    /// scratch path it was loaded from).
    fn info(&self, default_name: &str, ct: &ModelContract, input_desc: String) -> ModelInfo {
        ModelInfo {
            path: if self.shipped {
                PathBuf::from(format!("(shipped) {default_name}"))
            } else {
                self.path.clone()
            },
            model_id: ct.model_id.clone(),
            trained: ct.trained,
            backbone: ct.backbone.clone(),
            input: input_desc,
            training_data_hash: ct.training_data_hash.clone(),
        }
    }
}

/// The records under evaluation, with what the later steps need to know about their dataset.
struct Selection {
    d: Dataset,
    /// Hash of DATA's metadata.jsonl (compared with the model's training data).
    data_hash: String,
    split: layout::Split,
    /// The records of --split, at most --limit of them.
    idx: Vec<usize>,
}

/// Opens DATA and picks the records to evaluate; notes when the model was trained on them.
fn select(a: &EvalArgs, ct: &ModelContract, notes: &mut Vec<String>) -> Result<Selection> {
    let d = Dataset::open(&a.data, a.angles)?;
    if d.is_empty() {
        bail!("{} holds no records", a.data.display());
    }
    let data_hash = sha256_file(&a.data.join(layout::METADATA))?;
    let split = split_of(&d, a.seed)?;
    let mut idx: Vec<usize> = match a.split {
        SplitArg::Test => split.test.clone(),
        SplitArg::All => (0..d.len()).collect(),
        SplitArg::Train => split.train.clone(),
    };
    if let Some(n) = a.limit {
        idx.truncate(n);
    }
    if idx.is_empty() {
        bail!("{}: the {:?} split is empty", a.data.display(), a.split);
    }
    if ct.training_data_hash.as_deref() == Some(data_hash.as_str()) {
        match a.split {
            SplitArg::All => notes.push(
                "the model was trained on this dataset: --split all includes its training images"
                    .into(),
            ),
            SplitArg::Train => notes.push(
                "the model was trained on these images: compare with --split test for the gap"
                    .into(),
            ),
            SplitArg::Test => {}
        }
    }
    Ok(Selection {
        d,
        data_hash,
        split,
        idx,
    })
}

/// The samples RT draws from and MEAN averages (--train-data's train split, else DATA's own),
/// and how the report names them.
fn baseline_pool(
    a: &EvalArgs,
    sel: &Selection,
    notes: &mut Vec<String>,
) -> Result<(Vec<[f32; NUM_CONTROLS]>, String)> {
    Ok(match &a.train_data {
        Some(t) => {
            let td = Dataset::open(t, a.angles)?;
            let ts = split_of(&td, a.seed)?;
            let pool: Vec<_> = ts.train.iter().map(|&i| td.controls[i]).collect();
            (
                pool,
                format!("{} (train split, {} samples)", t.display(), ts.train.len()),
            )
        }
        None => {
            let pool: Vec<_> = sel.split.train.iter().map(|&i| sel.d.controls[i]).collect();
            if a.split != SplitArg::Test {
                notes.push("RT/MEAN draw from DATA's own train split, which this split also evaluates; give --train-data".into());
            }
            (
                pool,
                format!(
                    "{} (train split, {} samples)",
                    a.data.display(),
                    sel.split.train.len()
                ),
            )
        }
    })
}

/// The LMKC baselines that can run on this dataset, and the landmarks they read.
struct Lmkcs {
    /// LMKC as its metadata says to feed it (exact or snapped landmarks); None without a
    /// model or without landmarks.
    main: Option<LmkcModel>,
    /// The dedicated detector-resolution LMKC (--lmkc-detector or its default).
    detector: Option<LmkcModel>,
    marks: Option<Vec<Vec<Pt>>>,
}

impl Lmkcs {
    /// Finds and loads both LMKC models (explicit, beside the model, or shipped with the
    /// shipped model); notes why LMKC is not evaluated when it is not.
    fn load(
        a: &EvalArgs,
        file: &ModelFile,
        ct: &ModelContract,
        d: &Dataset,
        tmp: &Scratch,
        notes: &mut Vec<String>,
    ) -> Result<Lmkcs> {
        let shipped = (DEFAULT_LMKC_NAME, DEFAULT_LMKC);
        let lmkc_path = file.lmkc(a.lmkc.as_ref(), shipped, "lmkc.onnx", tmp)?;
        let marks = d.landmarks()?;
        let main = match (&lmkc_path, &marks) {
            (Some(p), Some(_)) => Some(load_lmkc(p, ct, notes)?),
            (None, _) => {
                notes.push("no LMKC model (give --lmkc): LMKC not evaluated".into());
                None
            }
            (Some(_), None) => {
                notes.push(format!(
                    "{} has no {}: LMKC not evaluated",
                    a.data.display(),
                    layout::LANDMARKS
                ));
                None
            }
        };
        let shipped = (DEFAULT_LMKC_DETECTOR_NAME, DEFAULT_LMKC_DETECTOR);
        let det_path = file.lmkc(a.lmkc_detector.as_ref(), shipped, "lmkc-q8.onnx", tmp)?;
        let detector = match (&det_path, &marks) {
            (Some(p), Some(_)) => {
                let m = load_lmkc(p, ct, notes)?;
                if m.quantize_px() == 0 {
                    bail!(
                        "--lmkc-detector {}: its input.quantize_px is 0 (exact landmarks); train it with `python -m x2c_train lmkc --quantize-px 8`",
                        p.display()
                    );
                }
                Some(m)
            }
            _ => None,
        };
        Ok(Lmkcs {
            main,
            detector,
            marks,
        })
    }
}

/// Every method's errors, accumulated in one pass over the records.
#[derive(Default)]
struct Methods {
    model: Accumulator,
    rc: Accumulator,
    rt: Accumulator,
    mean: Accumulator,
    lmkc: Accumulator,
    lmkc_detector: Accumulator,
}

impl Methods {
    /// The baselines' rows. LMKC on exact landmarks is also the oracle row; the detector row
    /// is the dedicated detector LMKC, or LMKC itself when that one snaps its landmarks.
    fn baselines(&self, lmkc: &Lmkcs) -> Baseline4 {
        let row = |name: &str, acc: &Accumulator| MethodReport {
            name: name.to_string(),
            summary: acc.summary(),
        };
        Baseline4 {
            rc: row("RC", &self.rc),
            rt: row("RT", &self.rt),
            mean: row("MEAN", &self.mean),
            lmkc: lmkc.main.is_some().then(|| row("LMKC", &self.lmkc)),
            lmkc_oracle: lmkc
                .main
                .as_ref()
                .filter(|l| l.quantize_px() == 0)
                .map(|_| row("LMKC oracle", &self.lmkc)),
            lmkc_detector: match (&lmkc.detector, &lmkc.main) {
                (Some(_), _) => Some(row("LMKC detector", &self.lmkc_detector)),
                (None, Some(l)) if l.quantize_px() > 0 => Some(row("LMKC detector", &self.lmkc)),
                _ => None,
            },
        }
    }
}

/// Runs the model and every baseline on each selected record. Returns their errors and the
/// model's input as the report describes it (first image's size -> the contract's input).
fn score(
    sel: &Selection,
    model: &mut MappingModel,
    base: &mut Baselines,
    lmkc: &mut Lmkcs,
) -> Result<(Methods, String)> {
    let mut acc = Methods::default();
    let mut input_desc = String::new();
    for &i in &sel.idx {
        let path = sel.d.image_path(i)?;
        let (rgb, w, h) = x2c_dataset::make::read_rgb(&path)?;
        if input_desc.is_empty() {
            let input = &model.contract.input;
            input_desc = format!(
                "{w}x{h} -> {}x{} {:?}, {} resize",
                input.width, input.height, input.channel_order, input.resize
            );
        }
        let truth = &sel.d.controls[i];
        let pred = model
            .infer(&rgb, w, h, 3 * w)
            .with_context(|| format!("{}", path.display()))?;
        acc.model.add(&pred, truth);
        acc.rc.add(&base.rc(), truth);
        acc.rt.add(&base.rt(), truth);
        acc.mean.add(&base.mean(), truth);
        if let (Some(l), Some(m)) = (lmkc.main.as_mut(), lmkc.marks.as_ref()) {
            acc.lmkc.add(&l.infer(&m[i], w, h)?, truth);
        }
        if let (Some(l), Some(m)) = (lmkc.detector.as_mut(), lmkc.marks.as_ref()) {
            acc.lmkc_detector.add(&l.infer(&m[i], w, h)?, truth);
        }
    }
    Ok((acc, input_desc))
}

/// --png, or DATA/eval_<split>.png.
fn png_path(a: &EvalArgs) -> PathBuf {
    a.png.clone().unwrap_or_else(|| {
        a.data.join(format!(
            "eval_{}.png",
            match a.split {
                SplitArg::Test => "test",
                SplitArg::All => "all",
                SplitArg::Train => "train",
            }
        ))
    })
}

/// The per-control error chart of the model and every baseline that ran (the detector LMKC
/// only when it is a model of its own: otherwise it is the LMKC bar).
fn write_chart(
    model: &Summary,
    baselines: &Baseline4,
    detector_ran: bool,
    n: usize,
    png: &Path,
) -> Result<()> {
    let mut methods: Vec<(&str, &Summary)> = vec![("MODEL", model)];
    if let Some(l) = &baselines.lmkc {
        methods.push(("LMKC", &l.summary));
    }
    if let (Some(l), true) = (&baselines.lmkc_detector, detector_ran) {
        methods.push(("LMKC-DET", &l.summary));
    }
    methods.push(("MEAN", &baselines.mean.summary));
    methods.push(("RT", &baselines.rt.summary));
    methods.push(("RC", &baselines.rc.summary));
    chart::per_control_chart(&methods, &format!("PER-CONTROL ERROR  N={n}"), png)
}

/// Loads an LMKC model and notes how it reads its landmarks and what it was trained on.
fn load_lmkc(p: &Path, ct: &ModelContract, notes: &mut Vec<String>) -> Result<LmkcModel> {
    let m = LmkcModel::load(p)?;
    if m.quantize_px() > 0 {
        notes.push(format!(
            "LMKC {} reads each landmark snapped to the centre of its {q} x {q} px cell (input.quantize_px)",
            m.meta.model_id,
            q = m.quantize_px()
        ));
    }
    if m.meta.training_data_hash != ct.training_data_hash {
        notes.push(format!(
            "LMKC {} was trained on other data ({:?}) than the model ({:?})",
            m.meta.model_id, m.meta.training_data_hash, ct.training_data_hash
        ));
    }
    Ok(m)
}

fn run_bench(
    a: &EvalArgs,
    d: &Dataset,
    idx: &[usize],
    n: usize,
    model: &mut MappingModel,
    model_path: &Path,
    tmp: &Path,
) -> Result<BenchReport> {
    let paths: Vec<PathBuf> = idx
        .iter()
        .take(n.max(1))
        .map(|&i| d.image_path(i))
        .collect::<Result<_, _>>()?;
    let frames: Vec<bench::Frame> = paths
        .iter()
        .map(|p| {
            let (rgb, width, height) = x2c_dataset::make::read_rgb(p)?;
            Ok(bench::Frame { rgb, width, height })
        })
        .collect::<Result<_>>()?;
    let py = bench::python(a.python.as_deref());
    // The Python side needs a file: the embedded default was written to the scratch dir.
    let (mut rust, mut python) = (Vec::new(), Vec::new());
    for _ in 0..a.bench_rounds.max(1) {
        rust.push(bench::bench_rust(model, &frames, 1, a.threads)?);
        python.push(bench::bench_python(
            &py, model_path, &paths, 1, a.threads, tmp,
        )?);
    }
    let med =
        |v: &[bench::SideBench]| bench::timing(v.iter().map(|s| s.total_ms.p50).collect()).p50;
    Ok(BenchReport {
        model: model_path.to_path_buf(),
        frame: format!("{}x{}", frames[0].width, frames[0].height),
        rust_total_p50_ms: med(&rust),
        python_total_p50_ms: med(&python),
        rust,
        python,
    })
}

fn ci(s: &Summary) -> String {
    format!("[{:.4}, {:.4}]", s.ci95[0], s.ci95[1])
}

/// The paper's Table 2 layout, then per group and per control.
pub fn table(r: &EvalReport) -> String {
    let mut o = String::new();
    let rows = table_rows(r);
    write_methods(&mut o, r, &rows);
    write_per_group(&mut o, r, &rows);
    write_per_control(&mut o, r);
    if let Some(b) = &r.bench {
        write_bench(&mut o, b);
    }
    write_footer(&mut o, r);
    o
}

/// The table's methods in their order (baselines, then the model), each with its label: the
/// method table and the per-group table show the same rows.
fn table_rows(r: &EvalReport) -> Vec<(String, &Summary)> {
    let mut rows: Vec<(String, &Summary)> = vec![
        ("RC".into(), &r.baselines.rc.summary),
        ("RT".into(), &r.baselines.rt.summary),
        ("MEAN".into(), &r.baselines.mean.summary),
    ];
    match (&r.baselines.lmkc_oracle, &r.baselines.lmkc) {
        (Some(l), _) => rows.push(("LMKC (oracle)".into(), &l.summary)),
        (None, Some(l)) => rows.push(("LMKC".into(), &l.summary)),
        _ => {}
    }
    if let Some(l) = &r.baselines.lmkc_detector {
        rows.push(("LMKC (detector)".into(), &l.summary));
    }
    rows.push((format!("model ({})", r.model_info.backbone), &r.model));
    rows
}

/// The title line and Table 2: MAE, SD, SEM, 95 % CI and the normalised measures per method.
fn write_methods(o: &mut String, r: &EvalReport, rows: &[(String, &Summary)]) {
    use std::fmt::Write;
    let mi = &r.model_info;
    let _ = writeln!(
        o,
        "x2c eval: model {} ({}, {}, {}), data {} split {:?}: {} samples, seed {}",
        mi.model_id,
        mi.backbone,
        mi.input,
        if mi.trained { "trained" } else { "UNTRAINED" },
        r.data.display(),
        r.split,
        r.n,
        r.seed
    );
    let _ = writeln!(
        o,
        "{:<22} {:>8} {:>8} {:>8} {:>20} {:>10} {:>8}",
        "method", "MAE", "SD", "SEM", "95% CI", "MAE/range", "SD_ctl"
    );
    for (n, s) in rows {
        let _ = writeln!(
            o,
            "{:<22} {:>8.4} {:>8.4} {:>8.4} {:>20} {:>10.4} {:>8.4}",
            n,
            s.mae,
            s.sd,
            s.sem,
            ci(s),
            s.mae_normalized,
            s.sd_controls
        );
    }
}

/// MAE per control group, one column per method.
fn write_per_group(o: &mut String, r: &EvalReport, rows: &[(String, &Summary)]) {
    use std::fmt::Write;
    let _ = writeln!(o, "MAE per group:");
    let _ = write!(o, "{:<8}", "");
    for (n, _) in rows {
        let _ = write!(o, " {:>9}", &n[..n.len().min(9)]);
    }
    let _ = writeln!(o);
    for g in r.model.per_group.keys() {
        let _ = write!(o, "{g:<8}");
        for (_, s) in rows {
            let _ = write!(o, " {:>9.4}", s.per_group[g]);
        }
        let _ = writeln!(o);
    }
}

/// Per control: the model's MAE (plain and over the control's range), then the baselines'.
fn write_per_control(o: &mut String, r: &EvalReport) {
    use std::fmt::Write;
    let _ = writeln!(
        o,
        "per control (model MAE, MAE/range; then the baselines' MAE):"
    );
    let _ = writeln!(
        o,
        "{:<26} {:>4} {:>8} {:>9} {:>8} {:>8} {:>8} {:>8}",
        "control", "unit", "model", "norm", "lmkc", "mean", "rt", "rc"
    );
    for (k, c) in r.model.per_control.iter().enumerate() {
        let b = |s: &Summary| s.per_control[k].mae;
        let lm = r
            .baselines
            .lmkc
            .as_ref()
            .map(|l| format!("{:.4}", b(&l.summary)))
            .unwrap_or_else(|| "-".into());
        let _ = writeln!(
            o,
            "{:<26} {:>4} {:>8.4} {:>9.4} {:>8} {:>8.4} {:>8.4} {:>8.4}",
            c.name,
            c.unit,
            c.mae,
            c.mae_normalized,
            lm,
            b(&r.baselines.mean.summary),
            b(&r.baselines.rt.summary),
            b(&r.baselines.rc.summary)
        );
    }
}

/// The --bench timings: the medians, then each round's split into preprocess and inference.
fn write_bench(o: &mut String, b: &BenchReport) {
    use std::fmt::Write;
    let _ = writeln!(
        o,
        "regress per frame ({} frames of {}, {} rounds, {} thread(s)): x2c (Rust) p50 {:.3} ms vs Python onnxruntime p50 {:.3} ms",
        b.rust.first().map(|s| s.frames).unwrap_or(0),
        b.frame,
        b.rust.len(),
        b.rust.first().map(|s| s.threads).unwrap_or(1),
        b.rust_total_p50_ms,
        b.python_total_p50_ms
    );
    for (k, (rs, py)) in b.rust.iter().zip(&b.python).enumerate() {
        let _ = writeln!(
            o,
            "  round {}: rust preprocess {:.3} + inference {:.3} = {:.3} ms | python preprocess {:.3} + inference {:.3} = {:.3} ms (p50)",
            k + 1,
            rs.preprocess_ms.p50,
            rs.inference_ms.p50,
            rs.total_ms.p50,
            py.preprocess_ms.p50,
            py.inference_ms.p50,
            py.total_ms.p50
        );
    }
}

/// What SD means here, the notes, and where the baseline pool and the chart are.
fn write_footer(o: &mut String, r: &EvalReport) {
    use std::fmt::Write;
    let _ = writeln!(
        o,
        "SD: over per-sample errors (SEM and CI use it); SD_ctl: over individual control errors (the paper's SD/MAE ratios)"
    );
    for n in &r.notes {
        let _ = writeln!(o, "note: {n}");
    }
    let _ = writeln!(
        o,
        "RT/MEAN pool: {}; chart: {}",
        r.baseline_pool,
        r.png.display()
    );
}
