//! The pipeline config file (TOML). Every process of a pipeline reads the same file, so the
//! supervisor and the stages can never disagree on names, sizes or the delivery mode.
//!
//! Errors name the file, the key and the line (the TOML parser reports the span of the value
//! that failed; range checks run inside deserialisation so they get the same treatment).
//! Relative paths are resolved against the directory of the config file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer};

mod hosts;

/// How frames move between stages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DeliveryMode {
    /// Newest frame wins: a slow consumer makes the producer overwrite what it has not read
    /// (iceoryx2 safe overflow). Every drop is counted from sequence gaps. For live cameras.
    Realtime,
    /// Back-pressure: a producer waits (bounded) for its consumer. Nothing is dropped upstream
    /// of the actuator. For recorded input, datasets and tests.
    Lossless,
}

impl DeliveryMode {
    /// The config's and the CLI's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            DeliveryMode::Realtime => "realtime",
            DeliveryMode::Lossless => "lossless",
        }
    }
}

/// `[pipeline]`: the pipeline's name, delivery mode and lossless wait bound.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineSection {
    /// Pipeline name: services are `x2c/<name>/<topic>`, so pipelines can share a host.
    #[serde(deserialize_with = "pipeline_name")]
    pub name: String,
    /// How frames and control vectors move between stages.
    pub mode: DeliveryMode,
    /// How long a producer in lossless mode waits for a full consumer before it gives up on
    /// that consumer for this message (counted as undelivered). Bounds the stall a hung
    /// consumer can cause.
    #[serde(default = "default_block_timeout_ms")]
    pub block_timeout_ms: u64,
    /// Multi-host sets on loopback (`tcp/` endpoints): the folder where the bridges keep the
    /// set's logins, made on the first start (mode 0700, `users` 0600; see
    /// `x2c_bridge::credentials`). Default: `<config file stem>.credentials` beside the config.
    #[serde(default)]
    pub credentials: Option<PathBuf>,
}

fn default_block_timeout_ms() -> u64 {
    2000
}

/// Where capture gets its frames (`capture.source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// A moving test pattern (no camera needed).
    Synthetic,
    /// PNG/JPEG files of a folder, in name order.
    Folder,
    /// A camera through nokhwa (needs the `camera` cargo feature of x2c-capture).
    Camera,
    /// A video file decoded by the `ffmpeg` command through a pipe.
    Video,
    /// The virtual face (x2c-sim) playing animations - a folder of animation files or the
    /// seeded generator - with the true controls of each frame on the truth service.
    Performer,
    /// A camera pointed at the robot's twin: the virtual face (robot look) rendered from the
    /// actuator's per-tick commands (`x2c/<p>/ticks`), `twin_lag_ms` late - so `x2c collect`
    /// runs its whole loop without hardware. Each frame's rendered command goes on the truth
    /// service.
    Twin,
    /// The captured frames of a recorded session (`x2c record --mcap`, `capture.mcap`), with
    /// their recorded frame ids and ground truth, at their recorded times (`fps = 0`: as fast
    /// as the set takes them): a new model runs on exactly a recorded session's input. Needs
    /// the `session` cargo feature of x2c-capture (`make build` has it).
    Mcap,
}

/// How the synthetic performer looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PerformerLook {
    /// The virtual robot face (what a mapping model is trained on).
    #[default]
    Robot,
    /// A human-like face, to stand in for a person in front of the camera.
    Human,
}

/// `[capture]`: the frame source, the frame size and the rate.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureSection {
    /// The `[hosts]` entry this stage runs on (required when `[hosts]` is present).
    #[serde(default)]
    pub host: Option<String>,
    /// Which kind of source produces the frames.
    pub source: SourceKind,
    /// Target frame rate; 0 = as fast as the pipeline takes them.
    #[serde(deserialize_with = "fps")]
    pub fps: f64,
    /// Frame width in pixels, 16..=4096 (default 512).
    #[serde(default = "default_size", deserialize_with = "frame_dim")]
    pub width: u32,
    /// Frame height in pixels, 16..=4096 (default 512).
    #[serde(default = "default_size", deserialize_with = "frame_dim")]
    pub height: u32,
    /// Stop after this many frames (0 = endless; a folder without `loop` ends at its last file).
    #[serde(default)]
    pub frames: u64,
    /// Folder: the folder of PNG/JPEG files (required with `source = "folder"`).
    #[serde(default)]
    pub folder: Option<PathBuf>,
    /// `loop`: a folder, a video or a performer's animation folder starts over at its end.
    #[serde(default, rename = "loop")]
    pub looping: bool,
    /// Camera: device index (`/dev/video<N>` on Linux); default 0.
    #[serde(default)]
    pub device: Option<u32>,
    /// Camera: pixel format to ask the device for; default: whatever it offers closest to
    /// `width` x `height` at `fps`.
    #[serde(default)]
    pub pixel_format: Option<CameraPixelFormat>,
    /// Video: the file to play (anything the `ffmpeg` command decodes). `fps` > 0 plays it in
    /// real time at that rate (ffmpeg resamples the clip to it); `fps = 0` hands every decoded
    /// frame on as fast as the pipeline takes them.
    #[serde(default)]
    pub video: Option<PathBuf>,
    /// Mcap: the session file whose captured frames to play (required with `source = "mcap"`).
    #[serde(default)]
    pub mcap: Option<PathBuf>,
    /// Performer: a folder of animation files (`*.json`, name order, see x2c-sim's `anim`);
    /// absent = endless generated animations. With a folder, `loop` repeats it.
    #[serde(default)]
    pub animations: Option<PathBuf>,
    /// Performer: robot or human look.
    #[serde(default)]
    pub look: PerformerLook,
    /// Performer: seed of the generated animations.
    #[serde(default)]
    pub seed: u64,
    /// Twin: how far behind the commands the rendered face is (a robot's own lag).
    #[serde(default)]
    pub twin_lag_ms: u64,
}

/// Pixel formats a camera can be asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraPixelFormat {
    /// Motion JPEG (compressed).
    Mjpeg,
    /// YUYV 4:2:2, packed.
    Yuyv,
    /// NV12: a Y plane, then interleaved U/V at quarter resolution.
    Nv12,
    /// 8-bit greyscale.
    Gray,
    /// 8-bit RGB.
    Rgb,
}

fn default_size() -> u32 {
    512
}

/// What the warp stage does to each frame (`warp.mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum WarpMode {
    /// Forward the capture frame unchanged (one copy into the warp stage's own sample).
    #[default]
    Passthrough,
    /// LivePortrait motion transfer: the performer's motion drives a fixed robot-face image.
    Liveportrait,
}

/// How the warp stage frames the driving (performer's) face for the motion extractor. None of
/// them rotates the crop: the performer's head roll must reach the motion extractor (it is the
/// robot's Head Roll), and so must head translation and distance in `fixed` and `full-frame`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DrivingCrop {
    /// LivePortrait's video rule: one box for the whole take, the average of the first frames'
    /// boxes after start or `calibrate`; re-detected only when the face leaves it (the neutral
    /// reference is then re-based, so the robot does not jerk).
    #[default]
    Fixed,
    /// FasterLivePortrait's real-time rule: the whole frame (a centred square, so the face keeps
    /// its aspect ratio), resized to the models' input.
    FullFrame,
    /// A box that follows the face every frame (smoothed by `crop_smoothing`): cancels head
    /// translation and distance; for performers who move about.
    Track,
}

/// How the warp stage frames the source (robot) image, and so what its output shows. A mapping
/// model is trained on one of these (its contract's `source_framing`, default `whole`); the warp
/// stage refuses to start in front of a model trained on another.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SourceFraming {
    /// The source image as it is, resized whole: it is framed on the face already (x2c's virtual
    /// robot render is). The output is the warped 512 x 512 image.
    #[default]
    Whole,
    /// LivePortrait's source crop (side 2.3 x the face, centre moved up 0.125 of it, rotated to
    /// level the eyes) for a source photographed wider; the output is the warped crop.
    Crop,
    /// `crop`, then the warped face pasted back into the whole source image (LivePortrait's
    /// paste-back with a feathered mask); the output is that image, letterboxed to 512 x 512.
    PasteBack,
}

/// Where ONNX Runtime runs the warp models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProvider {
    /// ONNX Runtime's CPU provider (the default).
    #[default]
    Cpu,
    /// NVIDIA CUDA; needs an ONNX Runtime library built with it and x2c-warp's `cuda` feature.
    Cuda,
}

/// `[warp]` (optional): how the performer's frame becomes the robot face that regress sees.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct WarpSection {
    /// The `[hosts]` entry this stage runs on (required when `[hosts]` is present).
    #[serde(default)]
    pub host: Option<String>,
    /// Default `passthrough`.
    #[serde(default)]
    pub mode: WarpMode,
    /// LivePortrait: folder of the ONNX bundle (appearance_feature_extractor.onnx, ...).
    #[serde(default)]
    pub bundle: Option<PathBuf>,
    /// LivePortrait: the robot face the performer's motion is transferred onto; default: the
    /// neutral render of x2c's virtual robot.
    #[serde(default)]
    pub source_image: Option<PathBuf>,
    /// BlazeFace ONNX model for the driving face; default: the one `scripts/setup.sh`
    /// installs under `.x2c/blazeface/`.
    #[serde(default)]
    pub detector: Option<PathBuf>,
    /// ONNX Runtime intra-op threads per model.
    #[serde(default = "one")]
    pub threads: usize,
    /// Where ONNX Runtime runs the warp models (default `cpu`).
    #[serde(default)]
    pub execution_provider: ExecutionProvider,
    /// Run the stitching model (keeps the transferred face inside the source's outline).
    #[serde(default = "yes")]
    pub stitching: bool,
    /// How the driving face is framed (default `fixed`, LivePortrait's rule).
    #[serde(default)]
    pub driving_crop: DrivingCrop,
    /// `track` only: crop-box smoothing across frames, 0 = none (follow every detection) ..
    /// 0.95 (heavy).
    #[serde(default = "default_crop_smoothing")]
    pub crop_smoothing: f32,
    /// LivePortrait's lip normalisation: a source image with an open mouth is retargeted
    /// towards a closed one (needs the bundle's face models and `stitching_lip.onnx`; default
    /// on, as in LivePortrait and FasterLivePortrait).
    #[serde(default = "yes")]
    pub normalize_lip: bool,
    /// How the source image is framed (default `whole`).
    #[serde(default)]
    pub source_framing: SourceFraming,
}

fn yes() -> bool {
    true
}

fn default_crop_smoothing() -> f32 {
    0.6
}

/// `[regress]` (optional): the mapping network that turns a warped frame into controls.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct RegressSection {
    /// The `[hosts]` entry this stage runs on (required when `[hosts]` is present).
    #[serde(default)]
    pub host: Option<String>,
    /// Mapping-network ONNX file carrying an `x2c.contract` (docs/model-contract.md). Absent:
    /// the shipped default (`default_model`), installed into the runtime directory on load.
    #[serde(default)]
    pub model: PathBuf,
    /// ONNX Runtime intra-op threads.
    #[serde(default = "one")]
    pub threads: usize,
}

fn one() -> usize {
    1
}

/// A section left out of the file is the section with every key at its serde default, so the
/// defaults have one home (the attributes above).
fn all_defaults<T: serde::de::DeserializeOwned>() -> T {
    toml::from_str("").expect("every key of an optional section has a default")
}

impl Default for WarpSection {
    fn default() -> Self {
        all_defaults()
    }
}

impl Default for RegressSection {
    fn default() -> Self {
        all_defaults()
    }
}

impl Default for ActuateSection {
    fn default() -> Self {
        all_defaults()
    }
}

/// Where the actuator logs the control vectors it receives (`actuate.sink`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SinkKind {
    /// One JSON line per command the actuator would send.
    #[default]
    Jsonl,
}

/// `[actuate]` (optional): the robot link, the tick rate and the actuator's safety timings.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ActuateSection {
    /// The `[hosts]` entry this stage runs on (required when `[hosts]` is present).
    #[serde(default)]
    pub host: Option<String>,
    /// The log of received vectors (the only kind: `jsonl`, the default).
    #[serde(default)]
    pub sink: SinkKind,
    /// Where the JSONL sink writes; default `<runtime dir>/actuate.jsonl`.
    #[serde(default)]
    pub log: Option<PathBuf>,
    /// Robot profile (TOML: limits, speeds, wire mapping); default: the built-in Ameca-class
    /// profile of x2c-actuate.
    #[serde(default)]
    pub profile: Option<PathBuf>,
    /// Fixed rate of the writer's tick loop, 10..=500 Hz. Every tick sends a frame.
    #[serde(default = "default_rate_hz", deserialize_with = "rate_hz")]
    pub rate_hz: f64,
    /// Where the ticks go: `sim` (default; keeps the last frame in memory),
    /// `serial:/dev/ttyUSB0?baud=1000000&mode=binary|ascii`, `slcan:/dev/ttyACM0?bitrate=1000000`,
    /// `socketcan:can0` (needs the `socketcan` feature), `jsonl:ticks.jsonl`.
    #[serde(default)]
    pub link: Option<String>,
    /// Input is stale when nothing valid has arrived for this long; the robot then eases to
    /// neutral.
    #[serde(default = "default_stale_timeout_ms")]
    pub stale_timeout_ms: u64,
    /// Input is also stale when its capture time stamp is older than this (a slow pipeline
    /// still delivering, but late). At least `stale_timeout_ms`.
    #[serde(default = "default_max_input_age_ms")]
    pub max_input_age_ms: u64,
    /// A capture time stamp further than this in the future is rejected.
    #[serde(default = "default_future_margin_ms")]
    pub future_margin_ms: u64,
    /// Where the last command, velocity and e-stop latch persist; default
    /// `<state dir>/actuate.state` ([`state_dir`]: it outlives `x2c down` and a reboot).
    #[serde(default)]
    pub state_file: Option<PathBuf>,
    /// Optional first-order smoothing of the targets (time constant; 0 = off).
    #[serde(default)]
    pub smoothing_ms: f64,
    /// Longest the stop sequence eases towards neutral before the link is closed anyway.
    #[serde(default = "default_stop_ease_ms")]
    pub stop_ease_ms: u64,
    /// How long before each deadline the tick loop stops sleeping and spins. Default: 100 us
    /// under `rt_priority`, 0 otherwise (at normal priority spinning makes the scheduler
    /// delay the thread more, not less: BENCHMARKS.md, "Actuator tick jitter").
    #[serde(default)]
    pub spin_us: Option<u64>,
    /// Run the tick loop under SCHED_FIFO at this priority (1..=99; needs root or
    /// CAP_SYS_NICE). Unset: normal scheduling.
    #[serde(default)]
    pub rt_priority: Option<i32>,
}

fn default_rate_hz() -> f64 {
    50.0
}
fn default_stale_timeout_ms() -> u64 {
    500
}
fn default_max_input_age_ms() -> u64 {
    1500
}
fn default_future_margin_ms() -> u64 {
    20
}
fn default_stop_ease_ms() -> u64 {
    4000
}

fn rate_hz<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if !(10.0..=500.0).contains(&v) {
        return Err(serde::de::Error::custom(format!(
            "rate {v} Hz is outside 10..=500"
        )));
    }
    Ok(v)
}

/// Supervision policy of `x2c up`.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorSection {
    /// Restarts allowed within `restart_window_s` before the set is stopped (robot eased to
    /// neutral first). 0 = never restart: the first crash stops the set.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// The window, in seconds, that `max_restarts` counts restarts in (default 60).
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
    /// First back-off before a restart; doubles with each restart in the window.
    #[serde(default = "default_backoff_ms")]
    pub restart_backoff_ms: u64,
    /// How long a replacement (`x2c swap`) or a restarted stage may take to report ready.
    #[serde(default = "default_ready_timeout_s")]
    pub ready_timeout_s: f64,
}

fn default_max_restarts() -> u32 {
    3
}
fn default_restart_window_s() -> f64 {
    60.0
}
fn default_backoff_ms() -> u64 {
    250
}
fn default_ready_timeout_s() -> f64 {
    60.0
}

impl Default for SupervisorSection {
    fn default() -> Self {
        SupervisorSection {
            max_restarts: default_max_restarts(),
            restart_window_s: default_restart_window_s(),
            restart_backoff_ms: default_backoff_ms(),
            ready_timeout_s: default_ready_timeout_s(),
        }
    }
}

/// The shared-memory domain of a pipeline on one host: the pipeline's name, plus `@<host>` on
/// a multi-host set. `@` cannot occur in pipeline or host names, so two hosts of one set run
/// on one machine (tests, demos) without seeing each other's objects, and no pipeline's
/// prefix is another host's.
pub fn domain(pipeline: &str, host: Option<&str>) -> String {
    match host {
        Some(h) => format!("{pipeline}@{h}"),
        None => pipeline.to_string(),
    }
}

/// A whole pipeline config file.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// `[pipeline]`.
    pub pipeline: PipelineSection,
    /// `[capture]` (required: there is no default source).
    pub capture: CaptureSection,
    /// Optional: every key has a default (passthrough).
    #[serde(default)]
    pub warp: WarpSection,
    /// Optional: every key has a default (the shipped model, one thread).
    #[serde(default)]
    pub regress: RegressSection,
    /// Optional: every key has a default (JSONL log, the `sim` link, the built-in profile).
    #[serde(default)]
    pub actuate: ActuateSection,
    /// How `x2c up` treats a stage that dies (optional; defaults below).
    #[serde(default)]
    pub supervisor: SupervisorSection,
    /// Optional: the machines of a multi-host set, by name (see [`crate::hosts`]). Absent,
    /// everything runs on one host and no Zenoh session exists.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub hosts: std::collections::BTreeMap<String, crate::hosts::HostEntry>,
    /// The file this was read from (absolute), set by [`PipelineConfig::load`].
    #[serde(skip)]
    pub source_path: Option<PathBuf>,
    /// The `[hosts]` entry this process runs on, once it knows (a stage from its section, a
    /// supervisor from `--host`): it picks the runtime directory and the shared-memory
    /// domain, so two hosts of one set can run on one machine.
    #[serde(skip)]
    pub local_host: Option<String>,
}

/// Why a config file cannot be used; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The config file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file was read but is not a valid config.
    #[error("config {path}: {message}")]
    Invalid {
        /// The config file.
        path: PathBuf,
        /// What is wrong, on one line (with the line and key where the parser knows them).
        message: String,
    },
    /// A config made in code could not be written ([`PipelineConfig::write`]).
    #[error("cannot write config {path}: {source}")]
    Write {
        /// The config file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The config is fine but does not fit the `--host` given ([`PipelineConfig::load_on`]).
    #[error("{}: {source}", path.display())]
    Host {
        /// The config file.
        path: PathBuf,
        /// Why the host does not fit.
        source: crate::hosts::HostError,
    },
}

impl CaptureSection {
    /// A `[capture]` of `source` at `fps`, every other key at its default (512 x 512, endless,
    /// on no particular host).
    pub fn new(source: SourceKind, fps: f64) -> CaptureSection {
        CaptureSection {
            host: None,
            source,
            fps,
            width: default_size(),
            height: default_size(),
            frames: 0,
            folder: None,
            looping: false,
            device: None,
            pixel_format: None,
            video: None,
            mcap: None,
            animations: None,
            look: PerformerLook::default(),
            seed: 0,
            twin_lag_ms: 0,
        }
    }
}

impl PipelineConfig {
    /// A config made in code (`x2c demo`, the benches): `[pipeline]` and `[capture]` given,
    /// every other section at its defaults. Why typed and not a TOML string: a key renamed or
    /// a rule added then breaks the build (or [`PipelineConfig::write`]'s check), not a run.
    pub fn new(
        name: &str,
        mode: DeliveryMode,
        capture: CaptureSection,
    ) -> Result<PipelineConfig, PipelineNameError> {
        validate_pipeline_name(name)?;
        Ok(PipelineConfig {
            pipeline: PipelineSection {
                name: name.to_string(),
                mode,
                block_timeout_ms: default_block_timeout_ms(),
                credentials: None,
            },
            capture,
            warp: WarpSection::default(),
            regress: RegressSection::default(),
            actuate: ActuateSection::default(),
            supervisor: SupervisorSection::default(),
            hosts: Default::default(),
            source_path: None,
            local_host: None,
        })
    }

    /// The config as a TOML file's text, every key written (defaults included), `header`
    /// first as a comment (who wrote it).
    pub fn to_toml(&self, header: &str) -> Result<String, ConfigError> {
        let body = toml::to_string(self).map_err(|e| ConfigError::Invalid {
            path: self.source_path.clone().unwrap_or_default(),
            message: format!("cannot be written as TOML: {e}"),
        })?;
        Ok(format!("# {header}\n{body}"))
    }

    /// Writes the config to `path` ([`PipelineConfig::to_toml`]), then parses what it wrote
    /// the way a stage will, so a config made in code obeys every rule a file does (an
    /// invalid one fails here, in the command that made it, and names the rule).
    pub fn write(&self, path: &Path, header: &str) -> Result<(), ConfigError> {
        let text = self.to_toml(header)?;
        std::fs::write(path, &text).map_err(|source| ConfigError::Write {
            path: path.to_path_buf(),
            source,
        })?;
        let abs = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        PipelineConfig::parse(&text, &abs).map(|_| ())
    }

    /// Reads, validates and resolves a config file.
    pub fn load(path: &Path) -> Result<PipelineConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let abs = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        let mut cfg = PipelineConfig::parse(&text, &abs)?;
        if cfg.regress.model.as_os_str().is_empty() {
            let dir = crate::default_model::cache_dir();
            cfg.regress.model =
                crate::default_model::install(&dir).map_err(|e| ConfigError::Invalid {
                    path: path.to_path_buf(),
                    message: format!(
                        "key `regress.model` is not set and the shipped default model could not be written to {}: {e}",
                        dir.display()
                    ),
                })?;
        }
        cfg.source_path = Some(abs);
        Ok(cfg)
    }

    /// Parses config text; `path` names it in errors and anchors relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<PipelineConfig, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let mut cfg: PipelineConfig =
            toml::from_str(text).map_err(|e| invalid(describe_toml_error(text, &e)))?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let resolve = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if !cfg.regress.model.as_os_str().is_empty() {
            resolve(&mut cfg.regress.model);
        }
        if let Some(f) = cfg.capture.folder.as_mut() {
            resolve(f);
        }
        if let Some(l) = cfg.actuate.log.as_mut() {
            resolve(l);
        }
        for p in [
            cfg.capture.video.as_mut(),
            cfg.capture.mcap.as_mut(),
            cfg.capture.animations.as_mut(),
            cfg.warp.bundle.as_mut(),
            cfg.warp.source_image.as_mut(),
            cfg.warp.detector.as_mut(),
        ]
        .into_iter()
        .flatten()
        {
            resolve(p);
        }
        if cfg.capture.source == SourceKind::Video && cfg.capture.video.is_none() {
            return Err(invalid(
                "key `capture.video` is required when `capture.source = \"video\"`".into(),
            ));
        }
        if cfg.capture.source == SourceKind::Mcap && cfg.capture.mcap.is_none() {
            return Err(invalid(
                "key `capture.mcap` is required when `capture.source = \"mcap\"`".into(),
            ));
        }
        if cfg.warp.mode == WarpMode::Liveportrait && cfg.warp.bundle.is_none() {
            return Err(invalid(
                "key `warp.bundle` is required when `warp.mode = \"liveportrait\"`".into(),
            ));
        }
        if cfg.warp.threads == 0 || cfg.warp.threads > 64 {
            return Err(invalid(format!(
                "key `warp.threads` = {} is outside 1..=64",
                cfg.warp.threads
            )));
        }
        if !(0.0..=0.95).contains(&cfg.warp.crop_smoothing) {
            return Err(invalid(format!(
                "key `warp.crop_smoothing` = {} is outside 0..=0.95",
                cfg.warp.crop_smoothing
            )));
        }
        if let Some(p) = cfg.actuate.profile.as_mut() {
            resolve(p);
        }
        if let Some(p) = cfg.actuate.state_file.as_mut() {
            resolve(p);
        }
        let a = &cfg.actuate;
        if a.stale_timeout_ms == 0 || a.max_input_age_ms < a.stale_timeout_ms {
            return Err(invalid(format!(
                "keys `actuate.stale_timeout_ms` = {} and `actuate.max_input_age_ms` = {}: need 0 < stale timeout <= max input age",
                a.stale_timeout_ms, a.max_input_age_ms
            )));
        }
        if a.rt_priority.is_some_and(|p| !(1..=99).contains(&p)) {
            return Err(invalid(format!(
                "key `actuate.rt_priority` = {:?} is outside 1..=99",
                a.rt_priority
            )));
        }
        if !(0.0..=1000.0).contains(&a.smoothing_ms) {
            return Err(invalid(format!(
                "key `actuate.smoothing_ms` = {} is outside 0..=1000",
                a.smoothing_ms
            )));
        }
        if cfg.capture.source == SourceKind::Folder && cfg.capture.folder.is_none() {
            return Err(invalid(
                "key `capture.folder` is required when `capture.source = \"folder\"`".into(),
            ));
        }
        hosts::validate(&cfg, text).map_err(invalid)?;
        if cfg.regress.threads == 0 || cfg.regress.threads > 64 {
            return Err(invalid(format!(
                "key `regress.threads` = {} is outside 1..=64",
                cfg.regress.threads
            )));
        }
        Ok(cfg)
    }

    /// Per-pipeline (per host, on a multi-host set) directory for logs and pid files.
    pub fn runtime_dir(&self) -> PathBuf {
        runtime_dir(&self.domain())
    }

    /// The shared-memory domain of this process's host ([`domain`]).
    pub fn domain(&self) -> String {
        domain(&self.pipeline.name, self.local_host.as_deref())
    }

    /// Where the actuator persists its last command and e-stop latch.
    pub fn actuate_state_file(&self) -> PathBuf {
        self.actuate
            .state_file
            .clone()
            .unwrap_or_else(|| state_dir(&self.domain()).join(ACTUATE_STATE))
    }

    /// Where builds before the state directory kept the actuator's state (the runtime
    /// directory, which a reboot or `x2c down` empties): read once, then moved.
    pub fn legacy_actuate_state_file(&self) -> Option<PathBuf> {
        self.actuate
            .state_file
            .is_none()
            .then(|| self.runtime_dir().join(ACTUATE_STATE))
    }

    /// Where a loopback multi-host set keeps its generated identities (see
    /// [`PipelineSection::credentials`]).
    pub fn credentials_dir(&self) -> PathBuf {
        let stem = self
            .source_path
            .as_deref()
            .and_then(Path::file_stem)
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| self.pipeline.name.clone());
        let p = self
            .pipeline
            .credentials
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("{stem}.credentials")));
        self.base_dir().join(p)
    }

    /// The directory relative paths of this config are anchored at.
    pub fn base_dir(&self) -> PathBuf {
        self.source_path
            .as_deref()
            .and_then(Path::parent)
            .map(Path::to_path_buf)
            .unwrap_or_default()
    }

    /// Where the actuator's JSONL log goes.
    pub fn actuate_log(&self) -> PathBuf {
        self.actuate
            .log
            .clone()
            .unwrap_or_else(|| self.runtime_dir().join("actuate.jsonl"))
    }
}

/// `$XDG_RUNTIME_DIR/x2c/<pipeline>` or `/tmp/x2c-<uid>/<pipeline>`.
pub fn runtime_dir(pipeline: &str) -> PathBuf {
    let base = match std::env::var_os("XDG_RUNTIME_DIR") {
        Some(d) => PathBuf::from(d).join("x2c"),
        // SAFETY: getuid has no preconditions.
        None => PathBuf::from(format!("/tmp/x2c-{}", unsafe { libc::getuid() })),
    };
    base.join(pipeline)
}

/// The actuator's state file's name in [`state_dir`].
const ACTUATE_STATE: &str = "actuate.state";

/// Where a domain keeps what must outlive the set, `x2c down` and a reboot - the actuator's
/// last command and its e-stop latch: `$XDG_STATE_HOME/x2c/<domain>`, else
/// `$HOME/.local/state/x2c/<domain>`, else `/var/tmp/x2c-<uid>/<domain>`. Unlike the
/// [`runtime_dir`] (pid file, doorbells: what a running set needs), which `x2c down` empties.
pub fn state_dir(domain: &str) -> PathBuf {
    let base = match (std::env::var_os("XDG_STATE_HOME"), std::env::var_os("HOME")) {
        (Some(d), _) if !d.is_empty() => PathBuf::from(d).join("x2c"),
        (_, Some(h)) if !h.is_empty() => PathBuf::from(h).join(".local/state/x2c"),
        // SAFETY: getuid has no preconditions.
        _ => PathBuf::from(format!("/var/tmp/x2c-{}", unsafe { libc::getuid() })),
    };
    base.join(domain)
}

/// One line naming the line, the key (`section.key`, from the source at the error's span)
/// and what is wrong. toml's own message spans several lines and names the key only for some
/// errors.
fn describe_toml_error(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message().trim().replace('\n', "; ");
    let Some(span) = e.span() else { return msg };
    let at = span.start.min(text.len());
    let line_no = text[..at].matches('\n').count() + 1;
    let line_start = text[..at].rfind('\n').map(|i| i + 1).unwrap_or(0);
    let line = text[line_start..].lines().next().unwrap_or("");
    let mut section = String::new();
    for l in text[..line_start].lines() {
        let t = l.trim();
        if t.starts_with('[') && t.ends_with(']') {
            section = t.trim_matches(|c| c == '[' || c == ']').trim().to_string();
        }
    }
    let key = line
        .split_once('=')
        .map(|(k, _)| k.trim().to_string())
        .filter(|k| !k.is_empty() && !k.starts_with('['));
    match key {
        Some(k) if section.is_empty() => format!("line {line_no}, key `{k}`: {msg}"),
        Some(k) => format!("line {line_no}, key `{section}.{k}`: {msg}"),
        None => format!("line {line_no}: {msg}"),
    }
}

/// Checks a pipeline name: it becomes part of service and file names.
pub fn validate_pipeline_name(s: &str) -> Result<(), PipelineNameError> {
    let ok = !s.is_empty()
        && s.len() <= 32
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(PipelineNameError(s.to_string()))
    }
}

/// A pipeline name that breaks the rule (it names shared-memory services and files).
/// Permanent: every command exits 78 on it ([`crate::exit::is_permanent`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("pipeline name {0:?} must be 1-32 characters of a-z, 0-9, '-', '_'")]
pub struct PipelineNameError(pub String);

fn pipeline_name<'de, D: Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    let s = String::deserialize(d)?;
    validate_pipeline_name(&s).map_err(serde::de::Error::custom)?;
    Ok(s)
}

fn fps<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if !(0.0..=1000.0).contains(&v) {
        return Err(serde::de::Error::custom(format!(
            "fps {v} is outside 0..=1000"
        )));
    }
    Ok(v)
}

fn frame_dim<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    let v = u32::deserialize(d)?;
    if !(16..=4096).contains(&v) {
        return Err(serde::de::Error::custom(format!(
            "frame size {v} is outside 16..=4096"
        )));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A config written by [`PipelineConfig::to_toml`] reads back as the same config: the
    /// typed configs of `x2c demo` and the benches are what their stages run.
    #[test]
    fn a_written_config_reads_back_the_same() {
        let dir = std::env::temp_dir().join(format!("x2c-cfg-rt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let two_hosts = include_str!("../../../docs/two-hosts.toml");
        for (name, text) in [("good", GOOD), ("two-hosts", two_hosts)] {
            let path = dir.join(format!("{name}.toml"));
            let first = PipelineConfig::parse(text, &path).unwrap();
            let written = first.to_toml("round trip").unwrap();
            assert!(written.starts_with("# round trip\n"), "{written}");
            let again = PipelineConfig::parse(&written, &path).unwrap();
            assert_eq!(again.to_toml("round trip").unwrap(), written, "{name}");
            assert_eq!(again.hosts.len(), first.hosts.len(), "{name}");
        }
        let mut cfg = PipelineConfig::new(
            "t-made",
            DeliveryMode::Realtime,
            CaptureSection::new(SourceKind::Synthetic, 25.0),
        )
        .unwrap();
        cfg.actuate.rate_hz = 100.0;
        let path = dir.join("made.toml");
        cfg.write(&path, "made in code").unwrap();
        let back = PipelineConfig::parse(&std::fs::read_to_string(&path).unwrap(), &path).unwrap();
        assert_eq!(
            (
                back.pipeline.name.as_str(),
                back.capture.fps,
                back.actuate.rate_hz
            ),
            ("t-made", 25.0, 100.0)
        );
        // A rule broken in code fails in `write`, naming the key, as a file would.
        cfg.actuate.rate_hz = 5.0;
        let e = cfg.write(&path, "made in code").unwrap_err().to_string();
        assert!(e.contains("rate 5 Hz is outside 10..=500"), "{e}");
        assert!(PipelineConfig::new("bad name!", DeliveryMode::Realtime, cfg.capture).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    const GOOD: &str = r#"
[pipeline]
name = "t1"
mode = "lossless"

[capture]
source = "synthetic"
fps = 30
width = 256
height = 256
frames = 10

[warp]
mode = "passthrough"

[regress]
model = "m.onnx"

[actuate]
sink = "jsonl"
"#;

    #[test]
    fn parses_and_resolves_relative_paths() {
        let cfg = PipelineConfig::parse(GOOD, Path::new("/etc/x2c/p.toml")).unwrap();
        assert_eq!(cfg.pipeline.mode, DeliveryMode::Lossless);
        assert_eq!(cfg.capture.frames, 10);
        assert_eq!(cfg.regress.model, PathBuf::from("/etc/x2c/m.onnx"));
        assert_eq!(cfg.pipeline.block_timeout_ms, 2000);
    }

    #[test]
    fn errors_name_key_and_line() {
        let bad = GOOD.replace("fps = 30", "fps = -3");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("p.toml") && e.contains("line 8") && e.contains("`capture.fps`"),
            "{e}"
        );

        let bad = GOOD.replace("fps = 30", "fps = \"fast\"");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 8") && e.contains("`capture.fps`") && e.contains("string"),
            "{e}"
        );
        assert!(!e.contains('\n'), "one line: {e}");

        let bad = GOOD.replace("mode = \"lossless\"", "mode = \"fast\"");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 4") && e.contains("fast"), "{e}");

        let bad = GOOD.replace("frames = 10", "frames = 10\nfpss = 3");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("fpss") && e.contains("line 12"), "{e}");

        let bad = GOOD.replace("name = \"t1\"", "name = \"Bad Name\"");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 3") && e.contains("pipeline name"), "{e}");
    }

    #[test]
    fn sections_whose_keys_all_have_defaults_may_be_left_out() {
        let text = GOOD
            .replace("[regress]\nmodel = \"m.onnx\"\n", "")
            .replace("[actuate]\nsink = \"jsonl\"\n", "");
        assert!(
            !text.contains("[regress]") && !text.contains("[actuate]"),
            "{text}"
        );
        let cfg = PipelineConfig::parse(&text, Path::new("/etc/x2c/p.toml")).unwrap();
        assert_eq!(cfg.regress.threads, 1, "the key's own default, not 0");
        assert!(
            cfg.regress.model.as_os_str().is_empty(),
            "the shipped model, on load"
        );
        assert_eq!(cfg.actuate.sink, SinkKind::Jsonl);
        assert_eq!(cfg.actuate.rate_hz, 50.0);
        assert_eq!(cfg.actuate.stale_timeout_ms, 500);
        // A section that must be given still must: capture has no default source.
        let e = PipelineConfig::parse(
            &GOOD.replace("[capture]", "[capture_x]"),
            Path::new("p.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("capture"), "{e}");
    }

    #[test]
    fn actuate_keys_default_and_check() {
        let cfg = PipelineConfig::parse(GOOD, Path::new("/etc/x2c/p.toml")).unwrap();
        assert_eq!(cfg.actuate.rate_hz, 50.0);
        assert_eq!(cfg.actuate.stale_timeout_ms, 500);
        assert!(cfg.actuate.link.is_none());
        let ok = GOOD.replace("sink = \"jsonl\"", "sink = \"jsonl\"\nrate_hz = 100\nprofile = \"robot.toml\"\nlink = \"serial:/dev/ttyUSB0\"");
        let cfg = PipelineConfig::parse(&ok, Path::new("/etc/x2c/p.toml")).unwrap();
        assert_eq!(cfg.actuate.rate_hz, 100.0);
        assert_eq!(
            cfg.actuate.profile,
            Some(PathBuf::from("/etc/x2c/robot.toml"))
        );
        let bad = GOOD.replace("sink = \"jsonl\"", "sink = \"jsonl\"\nrate_hz = 1000");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`actuate.rate_hz`") && e.contains("10..=500"),
            "{e}"
        );
        let bad = GOOD.replace(
            "sink = \"jsonl\"",
            "sink = \"jsonl\"\nmax_input_age_ms = 100",
        );
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("max_input_age_ms"), "{e}");
    }

    #[test]
    fn warp_and_video_keys() {
        let lp = GOOD
            .replace(
                "mode = \"passthrough\"",
                "mode = \"liveportrait\"\nbundle = \"lp\"\nthreads = 2\nexecution_provider = \"cuda\"",
            )
            .replace("source = \"synthetic\"", "source = \"video\"\nvideo = \"clip.mp4\"");
        let cfg = PipelineConfig::parse(&lp, Path::new("/etc/x2c/p.toml")).unwrap();
        assert_eq!(cfg.warp.mode, WarpMode::Liveportrait);
        assert_eq!(cfg.warp.bundle, Some(PathBuf::from("/etc/x2c/lp")));
        assert_eq!(cfg.warp.execution_provider, ExecutionProvider::Cuda);
        assert_eq!(cfg.capture.video, Some(PathBuf::from("/etc/x2c/clip.mp4")));
        assert!(cfg.warp.stitching);

        let bad = GOOD.replace("mode = \"passthrough\"", "mode = \"liveportrait\"");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("warp.bundle"), "{e}");
        let bad = GOOD.replace("source = \"synthetic\"", "source = \"video\"");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("capture.video"), "{e}");
        let bad = GOOD.replace(
            "mode = \"passthrough\"",
            "mode = \"passthrough\"\nthreads = 0",
        );
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("warp.threads"), "{e}");
        // The driving crop: LivePortrait's fixed box unless named; an unknown mode names the
        // key and its line.
        assert_eq!(cfg.warp.driving_crop, DrivingCrop::Fixed);
        for (v, want) in [
            ("full-frame", DrivingCrop::FullFrame),
            ("track", DrivingCrop::Track),
        ] {
            let t = lp.replace(
                "threads = 2",
                &format!("threads = 2\ndriving_crop = \"{v}\""),
            );
            let c = PipelineConfig::parse(&t, Path::new("p.toml")).unwrap();
            assert_eq!(c.warp.driving_crop, want);
        }
        let t = lp.replace("threads = 2", "threads = 2\ndriving_crop = \"rotated\"");
        let e = PipelineConfig::parse(&t, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("driving_crop") && e.contains("line"), "{e}");
    }

    #[test]
    fn folder_source_needs_folder() {
        let bad = GOOD.replace("source = \"synthetic\"", "source = \"folder\"");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("capture.folder"), "{e}");
    }

    #[test]
    fn performer_keys_parse_with_defaults_and_resolve() {
        let p = GOOD.replace("source = \"synthetic\"", "source = \"performer\"");
        let cfg = PipelineConfig::parse(&p, Path::new("/etc/x2c/p.toml")).unwrap();
        assert_eq!(cfg.capture.source, SourceKind::Performer);
        assert_eq!(cfg.capture.look, PerformerLook::Robot);
        assert_eq!(
            (cfg.capture.seed, cfg.capture.animations.clone()),
            (0, None)
        );
        let p = p.replace(
            "frames = 10",
            "frames = 10\nanimations = \"anims\"\nlook = \"human\"\nseed = 9",
        );
        let cfg = PipelineConfig::parse(&p, Path::new("/etc/x2c/p.toml")).unwrap();
        assert_eq!(cfg.capture.look, PerformerLook::Human);
        assert_eq!(cfg.capture.seed, 9);
        assert_eq!(
            cfg.capture.animations,
            Some(PathBuf::from("/etc/x2c/anims"))
        );
        let bad = p.replace("look = \"human\"", "look = \"alien\"");
        let e = PipelineConfig::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("capture.look") && e.contains("alien"), "{e}");
    }
    #[test]
    fn a_config_without_a_model_gets_the_shipped_default() {
        let name = format!("cfg-default-{}", std::process::id());
        let text = GOOD
            .replace("name = \"t1\"", &format!("name = \"{name}\""))
            .replace("model = \"m.onnx\"\n", "");
        let dir = std::env::temp_dir().join(&name);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.toml");
        std::fs::write(&path, text).unwrap();
        let cfg = PipelineConfig::load(&path).unwrap();
        assert!(cfg.regress.model.ends_with(crate::default_model::NAME));
        assert_eq!(
            std::fs::read(&cfg.regress.model).unwrap(),
            crate::default_model::BYTES,
            "the embedded default, byte for byte"
        );
        let _ = std::fs::remove_dir_all(cfg.runtime_dir());
        let _ = std::fs::remove_dir_all(dir);
    }
}
