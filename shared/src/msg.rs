//! Message layouts that cross process boundaries through iceoryx2 shared memory.
//!
//! Every type here is `#[repr(C)]`, self-contained (no pointers) and carries an explicit,
//! versioned iceoryx2 type name: the default name contains the crate path, so two crates would
//! otherwise disagree on the "same" type. Bump the `/vN` suffix when a layout changes; an old
//! process then fails to open the service instead of misreading bytes.

use iceoryx2::prelude::ZeroCopySend;

use crate::frame_id::FrameId;
use crate::schema::NUM_CONTROLS;

/// The pipeline stages, in data-flow order.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// Reads the source (camera, video, folder, virtual face) and publishes frames.
    Capture = 0,
    /// Turns the performer's frame into the robot face (motion transfer, or passthrough).
    Warp = 1,
    /// Runs the mapping network: warped frame in, control vector out.
    Regress = 2,
    /// Drives the robot from control vectors, at a fixed tick rate, inside the safety envelope.
    Actuate = 3,
}

impl Stage {
    /// Every stage, in data-flow order (the order of [`Stage::index`]).
    pub const ALL: [Stage; 4] = [Stage::Capture, Stage::Warp, Stage::Regress, Stage::Actuate];
    /// The order a supervisor starts a set in: consumers first, so each producer finds its
    /// consumer (lossless mode waits for one).
    pub const START_ORDER: [Stage; 4] =
        [Stage::Actuate, Stage::Regress, Stage::Warp, Stage::Capture];
    /// The order a supervisor stops a set in: the source first, the actuator last so it can
    /// finish its stop sequence (ease to neutral) on the vectors already sent.
    pub const STOP_ORDER: [Stage; 4] = Stage::ALL;

    /// Lower-case name, as in service names, config sections and the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Capture => "capture",
            Stage::Warp => "warp",
            Stage::Regress => "regress",
            Stage::Actuate => "actuate",
        }
    }

    /// Position in data-flow order (0..4): the index into a message's `stages`.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The stage at position `i` (a [`Telemetry::stage`] value); `None` out of range.
    pub fn from_index(i: u32) -> Option<Stage> {
        Stage::ALL.get(i as usize).copied()
    }

    /// The stage whose [`Stage::as_str`] is `s`, if any.
    pub fn parse(s: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|st| st.as_str() == s)
    }

    /// Name of the stage's executable.
    pub fn binary(self) -> &'static str {
        match self {
            Stage::Capture => "x2c-capture",
            Stage::Warp => "x2c-warp",
            Stage::Regress => "x2c-regress",
            Stage::Actuate => "x2c-actuate",
        }
    }
}

/// When a stage received a message and when it finished its own work on it (monotonic ns).
/// `recv_ns` to `done_ns` is the stage's own compute; the rest of the end-to-end latency is
/// transport and waiting (the "pipeline overhead").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::StageTimes/v1")]
pub struct StageTimes {
    /// When the stage took the message from its input (capture: when it began the frame); 0 =
    /// not stamped (yet).
    pub recv_ns: u64,
    /// When the stage finished its work on the message and handed it on; 0 = not stamped (yet).
    pub done_ns: u64,
}

impl StageTimes {
    /// The stage's own compute, ns: `done_ns - recv_ns` (0 until `done_ns` is stamped).
    pub fn compute_ns(&self) -> u64 {
        self.done_ns.saturating_sub(self.recv_ns)
    }
}

/// The three hops of a message's way through the pipeline (capture -> warp, warp -> regress,
/// regress -> actuate), each the next stage's `recv_ns` minus the previous stage's `done_ns`:
/// transport plus waking, with no stage's compute in it. Indexed like the stages they leave.
pub fn hops_ns(stages: &[StageTimes; 4]) -> [u64; 3] {
    std::array::from_fn(|i| stages[i + 1].recv_ns.saturating_sub(stages[i].done_ns))
}

/// Pixel layouts a frame can carry.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 8-bit R, G, B interleaved, rows `stride` bytes apart.
    Rgb8 = 1,
}

impl PixelFormat {
    /// The format a [`FrameHeader::pixel_format`] value names; `None` for an unknown value.
    pub fn from_u32(v: u32) -> Option<PixelFormat> {
        match v {
            1 => Some(PixelFormat::Rgb8),
            _ => None,
        }
    }

    /// Bytes of one pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 => 3,
        }
    }
}

/// The frame is the last one its source will produce (a finite clip, folder or `--frames N`).
pub const FLAG_LAST: u32 = 1;
/// The warp stage found no face in this frame (lossless mode still forwards it).
pub const FLAG_NO_FACE: u32 = 2;

/// User header of a frame sample; the pixels are the sample's `[u8]` payload.
///
/// `(stream_id, seq)` identifies a frame: `stream_id` is new each time a capture process starts,
/// `seq` counts from 0 within a stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::FrameHeader/v1")]
pub struct FrameHeader {
    /// The capture run the frame belongs to: new each time a capture process starts.
    pub stream_id: u64,
    /// Frame number within the stream, from 0.
    pub seq: u64,
    /// When the source produced the frame (monotonic ns).
    pub capture_ns: u64,
    /// Per-stage times, indexed by [`Stage::index`].
    pub stages: [StageTimes; 4],
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels (rows).
    pub height: u32,
    /// Bytes from one row to the next (>= width * bytes per pixel).
    pub stride: u32,
    /// A [`PixelFormat`] as u32.
    pub pixel_format: u32,
    /// `FLAG_*` bits.
    pub flags: u32,
    /// Explicit padding (the layout has no implicit padding); always 0.
    pub _reserved: u32,
}

impl FrameHeader {
    /// The frame's identity.
    pub fn id(&self) -> FrameId {
        FrameId::new(self.stream_id, self.seq)
    }
    /// Bytes of pixel data the header describes (`stride * height`).
    pub fn payload_len(&self) -> usize {
        self.stride as usize * self.height as usize
    }

    /// The frame carries [`FLAG_LAST`]: its source produces no more.
    pub fn is_last(&self) -> bool {
        self.flags & FLAG_LAST != 0
    }
}

/// Length of a host name carried in messages (`[hosts]` names are at most this long).
pub const HOST_LEN: usize = 32;

/// Length of the model id carried in messages and telemetry (UTF-8, NUL padded).
pub const MODEL_ID_LEN: usize = 48;

/// Copies `s` into a fixed, NUL-padded byte field (truncating at a char boundary).
pub fn fixed_str<const N: usize>(s: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = s.len().min(N);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&s.as_bytes()[..end]);
    out
}

/// Reads a NUL-padded byte field back as a string.
pub fn read_fixed_str(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

/// A control vector from the mapping network: 30 values in canonical (alphabetical) order and
/// canonical units, with a validity bit per control (bit i = control i is usable).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::ControlMsg/v1")]
pub struct ControlMsg {
    /// The source frame's stream: a control vector keeps its frame's id.
    pub stream_id: u64,
    /// The source frame's seq.
    pub seq: u64,
    /// The source frame's capture time (monotonic ns), for end-to-end latency.
    pub capture_ns: u64,
    /// The frame's per-stage times, with regress's own filled in (indexed by [`Stage::index`]).
    pub stages: [StageTimes; 4],
    /// The 30 control values, canonical order and units ([`crate::schema`]).
    pub values: [f32; NUM_CONTROLS],
    /// Bit i set: `values[i]` is usable ([`ALL_VALID`]: all are).
    pub valid_mask: u32,
    /// `FLAG_*` bits of the source frame that still apply (regress keeps [`FLAG_LAST`]).
    pub flags: u32,
    /// The model that produced the values (its contract's `model_id`, NUL padded).
    pub model_id: [u8; MODEL_ID_LEN],
}

/// All 30 validity bits set.
pub const ALL_VALID: u32 = (1 << NUM_CONTROLS) - 1;

impl ControlMsg {
    /// The identity of the frame it came from.
    pub fn id(&self) -> FrameId {
        FrameId::new(self.stream_id, self.seq)
    }
    /// Whether control `i` (canonical index) is usable.
    pub fn is_valid(&self, i: usize) -> bool {
        self.valid_mask & (1 << i) != 0
    }
    /// The vector comes from its source's last frame ([`FLAG_LAST`]).
    pub fn is_last(&self) -> bool {
        self.flags & FLAG_LAST != 0
    }
}

/// Ground truth of a frame (synthetic sources know the controls they rendered). Published on
/// its own service, keyed by frame id, so it can never leak into what regress reads.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::GroundTruthMsg/v1")]
pub struct GroundTruthMsg {
    /// The frame's stream, as in its [`FrameHeader`].
    pub stream_id: u64,
    /// The frame's seq.
    pub seq: u64,
    /// The controls the source rendered, canonical order and units.
    pub values: [f32; NUM_CONTROLS],
}

impl GroundTruthMsg {
    /// The identity of the frame it is the truth of.
    pub fn id(&self) -> FrameId {
        FrameId::new(self.stream_id, self.seq)
    }
}

/// Life-cycle state of a stage, as its telemetry reports it.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StageState {
    /// Started, not yet ready (loading, connecting); also what an unknown value reads as.
    Starting = 0,
    /// Loaded, connected and waiting for input.
    Ready = 1,
    /// Working on its input.
    Running = 2,
    /// Forwarded the last frame of a finite source.
    Finished = 3,
    /// Leaving (the actuator's stop sequence, a bridge shutting down).
    Stopping = 4,
    /// Hit an error it cannot run on.
    Failed = 5,
}

impl StageState {
    /// The state a [`Telemetry::state`] value names (unknown values read as `Starting`).
    pub fn from_u32(v: u32) -> StageState {
        match v {
            1 => StageState::Ready,
            2 => StageState::Running,
            3 => StageState::Finished,
            4 => StageState::Stopping,
            5 => StageState::Failed,
            _ => StageState::Starting,
        }
    }
    /// Lower-case name (the serde spelling).
    pub fn as_str(self) -> &'static str {
        match self {
            StageState::Starting => "starting",
            StageState::Ready => "ready",
            StageState::Running => "running",
            StageState::Finished => "finished",
            StageState::Stopping => "stopping",
            StageState::Failed => "failed",
        }
    }
}

/// Latency summary in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, serde::Serialize)]
#[repr(C)]
#[type_name("x2c::LatencyUs/v1")]
pub struct LatencyUs {
    /// Median over the window, µs.
    pub p50: u32,
    /// 99th percentile over the window, µs.
    pub p99: u32,
    /// Largest ever recorded (not only in the window), µs.
    pub max: u32,
    /// Samples recorded in all (saturates at `u32::MAX`).
    pub count: u32,
}

/// What a stage publishes a few times per second on `x2c/<pipeline>/telemetry/<stage>`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::Telemetry/v4")]
pub struct Telemetry {
    /// [`Stage`] as u32.
    pub stage: u32,
    /// [`StageState`] as u32.
    pub state: u32,
    /// The stage's process id (on `host`).
    pub pid: u32,
    /// Incremented by the supervisor each time it (re)starts this stage.
    pub generation: u32,
    /// When this was published (monotonic ns of the stage's host; a bridge shifts it).
    pub published_ns: u64,
    /// Messages received / published by the stage.
    pub frames_in: u64,
    /// Messages published by the stage.
    pub frames_out: u64,
    /// Messages lost before or inside this stage (sequence gaps seen on input, plus any
    /// the stage discarded itself, e.g. newest-wins skipping in realtime mode).
    pub dropped: u64,
    /// Messages a downstream consumer could not take within the bounded wait (lossless mode).
    pub undelivered: u64,
    /// Errors the stage logged and ran on (a failed receive, log write or publish).
    pub errors: u64,
    /// Actuator: control vectors ignored because they came from another process than the
    /// regress stage its supervisor started (a second publisher on the controls service).
    pub foreign: u64,
    /// Messages received per second since the previous telemetry.
    pub rate_in_hz: f32,
    /// Messages published per second since the previous telemetry.
    pub rate_out_hz: f32,
    /// The stage's own compute per message.
    pub compute: LatencyUs,
    /// Capture to this stage's receipt (end to end, for actuate).
    pub since_capture: LatencyUs,
    /// `since_capture` minus the upstream stages' own compute: transport and waiting.
    pub overhead: LatencyUs,
    /// Resident memory of the stage process, bytes.
    pub rss_bytes: u64,
    /// Stream of the message handled last.
    pub stream_id: u64,
    /// Seq of the message handled last (0 before the first).
    pub last_seq: u64,
    /// Sequence number of the first frame this process handled (u64::MAX = none yet).
    pub first_seq: u64,
    /// The model the stage runs (regress: its contract's id; warp: `liveportrait` or
    /// `passthrough`), NUL padded.
    pub model_id: [u8; MODEL_ID_LEN],
    /// The host the stage runs on (`[hosts]`; empty on a single-host set): pids collide
    /// across machines, `(host, pid)` does not.
    pub host: [u8; HOST_LEN],
}

impl Telemetry {
    /// This process's telemetry as `stage`: state `Starting`, counters 0, no frame handled yet.
    pub fn new(stage: Stage, generation: u32) -> Telemetry {
        Telemetry {
            stage: stage as u32,
            state: StageState::Starting as u32,
            pid: std::process::id(),
            generation,
            published_ns: 0,
            frames_in: 0,
            frames_out: 0,
            dropped: 0,
            undelivered: 0,
            errors: 0,
            foreign: 0,
            rate_in_hz: 0.0,
            rate_out_hz: 0.0,
            compute: LatencyUs::default(),
            since_capture: LatencyUs::default(),
            overhead: LatencyUs::default(),
            rss_bytes: 0,
            stream_id: 0,
            last_seq: 0,
            first_seq: u64::MAX,
            model_id: [0; MODEL_ID_LEN],
            host: [0; HOST_LEN],
        }
    }
    /// The `state` field as a [`StageState`].
    pub fn state(&self) -> StageState {
        StageState::from_u32(self.state)
    }
}

/// Requests on a stage's control channel (`x2c/<pipeline>/control/<stage>`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlKind {
    /// Answer with state and last sequence number.
    Ping = 0,
    /// Finish the current message, then exit cleanly (as on SIGTERM).
    Stop = 1,
    /// Warp: take the next driving frame with a face as the new neutral reference (the
    /// performer's resting face) against which motion is measured. Other stages refuse it.
    Calibrate = 4,
    /// Actuator only: latch the emergency stop. The robot holds its current command at once;
    /// the latch wins over every other input, survives a restart, and only `Reset` clears it.
    EStop = 20,
    /// Actuator only: clear a latched emergency stop.
    Reset = 21,
    /// Handover (`x2c swap`): handle every queued frame with `seq < arg` of the current
    /// stream, skip the rest (the replacement has them), then exit cleanly.
    Drain = 10,
    /// Handover (`x2c swap`): a replacement started with `--standby` begins work (its held
    /// first frame first). For the actuator, `arg` is the first control-vector seq it owns
    /// (the old actuator's last + 1); what it held before that is dropped.
    Resume = 11,
    /// Actuator handover (`x2c swap actuate`): at the next tick boundary write the final
    /// state, close the link and the state file (releasing both locks) and exit without the
    /// stop sequence: the replacement continues from that command.
    Handover = 12,
}

/// A request on a stage's control channel, answered with a [`ControlResponse`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::ControlRequest/v3")]
pub struct ControlRequest {
    /// A [`ControlKind`] as u32.
    pub kind: u32,
    /// Only the stage process with this pid acts (0 = any). During a swap two processes of
    /// one stage serve the same control service.
    pub target_pid: u32,
    /// `Drain` and `Resume`: the handover seq (the replacement's first); 0 for the other kinds.
    pub arg: u64,
    /// The host of `target_pid` (empty = this host): pids collide across machines.
    pub target_host: [u8; HOST_LEN],
}

impl ControlRequest {
    /// A request of `kind` for process `target_pid` (0 = any); no host named (see
    /// [`ControlRequest::on_host`]).
    pub fn new(kind: ControlKind, target_pid: u32, arg: u64) -> ControlRequest {
        ControlRequest {
            kind: kind as u32,
            target_pid,
            arg,
            target_host: [0; HOST_LEN],
        }
    }

    /// Addressed to the stages of `host` only (`None`: whichever host's bus carries it). A
    /// stage of another host refuses it: a request relayed to the wrong machine must never
    /// act on a process that merely shares the pid.
    pub fn on_host(mut self, host: Option<&str>) -> ControlRequest {
        self.target_host = fixed_str(host.unwrap_or_default());
        self
    }
}

/// A stage's answer to a [`ControlRequest`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::ControlResponse/v1")]
pub struct ControlResponse {
    /// 1 = accepted, 0 = refused / unknown request.
    pub ok: u32,
    /// [`StageState`] as u32.
    pub state: u32,
    /// The answering process: during a swap two processes serve one stage.
    pub pid: u32,
    /// Explicit padding before `last_seq`; always 0.
    pub _reserved: u32,
    /// Seq of the message the stage handled last ([`Telemetry::last_seq`]).
    pub last_seq: u64,
}

/// Path capacity of a [`SwapRequest`].
pub const SWAP_PATH_LEN: usize = 1024;
/// Message capacity of a [`SwapResponse`].
pub const SWAP_MESSAGE_LEN: usize = 512;

/// What a [`SwapRequest`]'s path names.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SwapKind {
    /// A new mapping model for regress (the rest of the config stays).
    Model = 0,
    /// A whole new pipeline config for the stage (pipeline name and mode must not change).
    Config = 1,
}

/// `x2c swap` -> the running `x2c up` (`x2c/<pipeline>/control/supervisor`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::SwapRequest/v1")]
pub struct SwapRequest {
    /// [`Stage`] as u32.
    pub stage: u32,
    /// [`SwapKind`] as u32.
    pub kind: u32,
    /// UTF-8 path, NUL padded (absolute: the supervisor may run elsewhere).
    pub path: [u8; SWAP_PATH_LEN],
}

/// The supervisor's answer to a [`SwapRequest`].
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::SwapResponse/v1")]
pub struct SwapResponse {
    /// 1 = the replacement runs, 0 = refused (the old stage keeps running).
    pub ok: u32,
    /// The process that was replaced.
    pub old_pid: u32,
    /// The replacement process.
    pub new_pid: u32,
    /// The replacement's generation (its start count, as in its telemetry).
    pub generation: u32,
    /// The handover point: the replacement handles frames from this seq on.
    pub handover_seq: u64,
    /// Why, on refusal; a summary otherwise.
    pub message: [u8; SWAP_MESSAGE_LEN],
}

/// A request that a command of one host (`x2c estop`, the monitor's keys) hands to its own
/// host's bridge for a stage of another host (`x2c/<p>/relay/estop`, `.../relay/control`); the
/// request's `target_host` names the stage's host. The command needs no session of its own:
/// the running bridge's authenticated session carries it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::RelayControl/v1")]
pub struct RelayControl {
    /// Names this request: a command sends it again until its bridge has it (iceoryx2 may
    /// drop a request to a server that has not connected to the client yet), and the bridge
    /// acts on each id once.
    pub id: u64,
    /// [`Stage`] as u32.
    pub stage: u32,
    /// Explicit padding before `req`; always 0.
    pub _reserved: u32,
    /// The request; its `target_host` names the stage's host.
    pub req: ControlRequest,
}

/// A swap request a command hands to its host's bridge for a stage of another host
/// (`x2c/<p>/relay/swap`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::RelaySwap/v1")]
pub struct RelaySwap {
    /// As [`RelayControl::id`].
    pub id: u64,
    /// The swap request for the other host's supervisor.
    pub req: SwapRequest,
}

/// The requests a relay service carries: each has an id, acted on once.
pub trait RelayRequest: Copy {
    /// The request's id: every copy of one request carries it, and it is acted on once.
    fn id(&self) -> u64;
}

impl RelayRequest for RelayControl {
    fn id(&self) -> u64 {
        self.id
    }
}

impl RelayRequest for RelaySwap {
    fn id(&self) -> u64 {
        self.id
    }
}

/// [`RelayControlAnswer::phase`] / [`RelaySwapAnswer::phase`]: the bridge's relay thread has
/// the request (sent at once, so a command that hears nothing within 500 ms knows that the
/// request went nowhere).
pub const RELAY_TAKEN: u32 = 1;
/// The final answer: the remote stage's (or supervisor's) own response, or why not.
pub const RELAY_DONE: u32 = 2;
/// Capacity of a relay answer's message.
pub const RELAY_MESSAGE_LEN: usize = 240;

/// A bridge's answers to a [`RelayControl`]: [`RELAY_TAKEN`], then [`RELAY_DONE`].
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::RelayControlAnswer/v1")]
pub struct RelayControlAnswer {
    /// [`RELAY_TAKEN`] or [`RELAY_DONE`].
    pub phase: u32,
    /// 1 = `resp` is the stage's own answer; 0 = not delivered (see `message`).
    pub delivered: u32,
    /// The stage's response (when `delivered` = 1).
    pub resp: ControlResponse,
    /// Why it was not delivered (UTF-8, NUL padded).
    pub message: [u8; RELAY_MESSAGE_LEN],
}

/// A bridge's answers to a relayed [`SwapRequest`] (`x2c/<p>/relay/swap`): [`RELAY_TAKEN`],
/// then [`RELAY_DONE`] with the other host's supervisor's response (`delivered = 1`), or
/// `delivered = 0` and the reason in `resp.message`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::RelaySwapAnswer/v1")]
pub struct RelaySwapAnswer {
    /// [`RELAY_TAKEN`] or [`RELAY_DONE`].
    pub phase: u32,
    /// 1 = `resp` is the other host's supervisor's own answer; 0 = not delivered.
    pub delivered: u32,
    /// The supervisor's response, or (not delivered) a refusal whose `message` says why.
    pub resp: SwapResponse,
}

/// The answers a relay service carries: a phase and whether the far end answered.
pub trait RelayAnswer: Copy {
    /// [`RELAY_TAKEN`] or [`RELAY_DONE`].
    fn phase(&self) -> u32;
    /// The answer of a relay thread that could not deliver: `why`.
    fn not_delivered(why: &str) -> Self;
    /// The relay thread has the request.
    fn taken() -> Self;
}

impl RelayAnswer for RelayControlAnswer {
    fn phase(&self) -> u32 {
        self.phase
    }
    fn not_delivered(why: &str) -> Self {
        RelayControlAnswer {
            phase: RELAY_DONE,
            delivered: 0,
            resp: ControlResponse {
                ok: 0,
                state: 0,
                pid: 0,
                _reserved: 0,
                last_seq: 0,
            },
            message: fixed_str(why),
        }
    }
    fn taken() -> Self {
        RelayControlAnswer {
            phase: RELAY_TAKEN,
            ..Self::not_delivered("")
        }
    }
}

impl RelayAnswer for RelaySwapAnswer {
    fn phase(&self) -> u32 {
        self.phase
    }
    fn not_delivered(why: &str) -> Self {
        RelaySwapAnswer {
            phase: RELAY_DONE,
            delivered: 0,
            resp: SwapResponse {
                ok: 0,
                old_pid: 0,
                new_pid: 0,
                generation: 0,
                handover_seq: 0,
                message: fixed_str(why),
            },
        }
    }
    fn taken() -> Self {
        RelaySwapAnswer {
            phase: RELAY_TAKEN,
            ..Self::not_delivered("")
        }
    }
}

/// Actuator status bits of [`ActuatorTelemetry::flags`].
pub const ACT_ESTOP: u32 = 1;
/// Input is stale: the robot is being eased to (or holds) neutral.
pub const ACT_STALE: u32 = 2;
/// The link to the robot is up: its newest write succeeded (`link_state == LINK_UP`).
pub const ACT_LINK_UP: u32 = 4;
/// No persisted command was found at start: began from neutral.
pub const ACT_COLD_START: u32 = 8;
/// The JSONL log of received vectors failed (a full disk, say); the robot is still driven.
pub const ACT_LOG_FAILED: u32 = 16;

/// [`ActuatorTelemetry::link_state`]: no connection, and reopening it fails (device gone).
pub const LINK_DOWN: u32 = 0;
/// The newest write reached the link.
pub const LINK_UP: u32 = 1;
/// The device opens but writes fail (a port nobody reads: writes time out, it reconnects,
/// and times out again). Frames are not reaching the robot.
pub const LINK_STALLED: u32 = 2;

/// The name of a `LINK_*` state.
pub fn link_state_name(state: u32) -> &'static str {
    match state {
        LINK_UP => "up",
        LINK_STALLED => "stalled",
        _ => "down",
    }
}

/// `TickMsg::flags`: the e-stop is latched (the command is held).
pub const TICK_ESTOP: u32 = 1;
/// `TickMsg::flags`: the input is stale (the command eases to neutral).
pub const TICK_STALE: u32 = 2;
/// `TickMsg::flags`: the stop sequence is running.
pub const TICK_STOPPING: u32 = 4;

/// [`ArrivalMsg::kind`]: a control vector the tick took.
pub const ARRIVAL_VECTOR: u32 = 0;
/// [`ArrivalMsg::kind`]: an e-stop the tick latched.
pub const ARRIVAL_ESTOP: u32 = 1;
/// [`ArrivalMsg::kind`]: an e-stop reset the tick took.
pub const ARRIVAL_RESET: u32 = 2;
/// [`ArrivalMsg::kind`]: the actuator's first tick (a recording that has it saw the actuator
/// start, so a replay can begin where the actuator did).
pub const ARRIVAL_START: u32 = 4;
/// [`ArrivalMsg::kind`]: deadlines the loop skipped before this tick (it woke over a period
/// late; `skipped` says how many).
pub const ARRIVAL_SKIP: u32 = 3;

/// What an actuator tick took from its input, one message each (`x2c/<pipeline>/arrivals/rec`,
/// published only while a recorder is subscribed, `bus::MessageTap`): every control vector
/// with the time it arrived, every e-stop and reset, every run of skipped deadlines. With the
/// vectors' values (the controls' recording copy) this is all the envelope saw, so a session
/// file can be run through the envelope again offline (`x2c-actuate --replay FILE.mcap`) and
/// give the same commands, tick for tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, serde::Serialize)]
#[repr(C)]
#[type_name("x2c::ArrivalMsg/v1")]
pub struct ArrivalMsg {
    /// The actuator's process id.
    pub pid: u32,
    /// `ARRIVAL_*`.
    pub kind: u32,
    /// The tick that took it (`TickMsg::tick`).
    pub tick: u64,
    /// That tick's deadline (monotonic ns).
    pub t_ns: u64,
    /// The deadline of this actuator's first tick (the tick loop's start).
    pub first_t_ns: u64,
    /// The tick period (ns).
    pub period_ns: u64,
    /// A vector: its frame's stream and seq, capture stamp and when the actuator received it.
    pub stream_id: u64,
    /// See `stream_id`.
    pub seq: u64,
    /// See `stream_id`.
    pub capture_ns: u64,
    /// See `stream_id`.
    pub recv_ns: u64,
    /// A skip: how many deadlines.
    pub skipped: u64,
}

/// One message per actuator tick on `x2c/<pipeline>/ticks`: exactly what the link got at that
/// tick (after the safety envelope), and which control vector it came from - so a frame can
/// be matched to the command it caused (the twin, `x2c record`, `x2c collect`). Safe overflow:
/// no reader can hold the actuator up.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize)]
#[repr(C)]
#[type_name("x2c::TickMsg/v2")]
pub struct TickMsg {
    /// Tick number since this actuator process started.
    pub tick: u64,
    /// The tick's deadline, CLOCK_MONOTONIC ns.
    pub t_ns: u64,
    /// The newest control vector the command follows (`u64::MAX`: none yet).
    pub stream_id: u64,
    /// That vector's seq; `u64::MAX` while no vector is followed ([`TickMsg::source`]).
    pub last_seq: u64,
    /// That vector's capture time stamp (capture -> actuate latency: `t_ns - capture_ns`).
    pub capture_ns: u64,
    /// Control vectors this actuator has taken from its input so far, this tick's included,
    /// each once (the newest of a tick is followed; older ones of the same tick were superseded,
    /// and the gate may refuse one): a reader knows exactly how many vectors no tick it saw
    /// follows, also when it lost ticks (its buffer overflowed).
    pub vectors: u64,
    /// When this actuator started publishing ticks (CLOCK_MONOTONIC ns): a reader that
    /// subscribed before it knows that every one of its vectors is for it to see.
    pub started_ns: u64,
    /// The actuator's process id.
    pub pid: u32,
    /// `TICK_*` bits.
    pub flags: u32,
    /// Canonical order and units: the command sent.
    pub command: [f32; NUM_CONTROLS],
}

impl TickMsg {
    /// The input is stale at this tick ([`TICK_STALE`]): the command eases to neutral.
    pub fn stale(&self) -> bool {
        self.flags & TICK_STALE != 0
    }
    /// The e-stop is latched at this tick ([`TICK_ESTOP`]): the command is held.
    pub fn estop(&self) -> bool {
        self.flags & TICK_ESTOP != 0
    }
    /// The vector it follows, if any (the wire's `u64::MAX` sentinel ends here).
    pub fn source(&self) -> Option<FrameId> {
        (self.last_seq != u64::MAX).then_some(FrameId::new(self.stream_id, self.last_seq))
    }
}

/// What the actuator actually sends, published a few times per second on
/// `x2c/<pipeline>/telemetry/commands` (history 1) for the monitor.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::ActuatorTelemetry/v2")]
pub struct ActuatorTelemetry {
    /// The actuator's process id.
    pub pid: u32,
    /// `ACT_*` bits.
    pub flags: u32,
    /// When this was published (monotonic ns; a bridge shifts it).
    pub published_ns: u64,
    /// Ticks run since the actuator started.
    pub ticks: u64,
    /// Failed writes to the link since start.
    pub link_errors: u64,
    /// `LINK_*`: what the robot actually gets.
    pub link_state: u32,
    /// Frames actually written to the link per second (not ticks: a stalled link writes none).
    pub link_frames_hz: f32,
    /// Frames written to the link since start.
    pub link_sent: u64,
    /// Failed writes of the JSONL log (see `ACT_LOG_FAILED`).
    pub log_errors: u64,
    /// Bit i: control i was clamped on the last tick / held (invalid input).
    pub clamped_mask: u32,
    /// Bit i: control i is held at its last value (its newest input was invalid).
    pub held_mask: u32,
    /// The last command sent, canonical order and units.
    pub command: [f32; NUM_CONTROLS],
    /// The effective safety range per control (for limit markers).
    pub safety_min: [f32; NUM_CONTROLS],
    /// The effective safety maximum per control (`safety_min` is the minimum).
    pub safety_max: [f32; NUM_CONTROLS],
    /// Link description, e.g. "serial /dev/ttyUSB0 1000000 baud".
    pub link: [u8; MODEL_ID_LEN],
}

/// Capacity of an [`EventMsg`] text.
pub const EVENT_TEXT_LEN: usize = 240;

/// Something the supervisor did or saw (a restart, a swap, a stage exit), on
/// `x2c/<pipeline>/events` (history 16) for the monitor's event log.
///
/// `(boot, log_id, index)` names an event wherever it travels: a bridge repeats recent events
/// for hosts that join late and replays them when it restarts, and a reader delivers each
/// once ([`EventDedup`]). Time stamps cannot serve: a rebooted host's monotonic clock starts
/// again near 0, so its new events would look older than the ones before.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::EventMsg/v2")]
pub struct EventMsg {
    /// When it happened (monotonic ns of the writing host; a bridge shifts it).
    pub t_ns: u64,
    /// The writing host's boot (`/proc/sys/kernel/random/boot_id`, 16 bytes).
    pub boot: [u8; 16],
    /// The writing supervisor's run: its start on the host's monotonic clock.
    pub log_id: u64,
    /// 1, 2, 3 ... within the run.
    pub index: u64,
    /// What happened, UTF-8, NUL padded.
    pub text: [u8; EVENT_TEXT_LEN],
}

impl EventMsg {
    /// Where the event stands: its log and its place in that log.
    pub fn key(&self) -> ([u8; 16], u64, u64) {
        (self.boot, self.log_id, self.index)
    }
}

/// Delivers each event once, whatever repeats it (a bridge's once-a-second repeat, a restarted
/// bridge's replay of the log's history): per log (`boot`, `log_id`) the highest index seen.
/// A few logs are remembered (a host that restarted its supervisor, or rebooted, starts a new
/// one; a late repeat of the old one is still recognised).
#[derive(Debug, Default)]
pub struct EventDedup {
    logs: std::collections::VecDeque<(([u8; 16], u64), u64)>,
}

impl EventDedup {
    const LOGS: usize = 8;

    /// True the first time this event is offered.
    pub fn fresh(&mut self, e: &EventMsg) -> bool {
        let (boot, log, index) = e.key();
        if let Some(i) = self.logs.iter().position(|(k, _)| *k == (boot, log)) {
            let (k, newest) = self.logs.remove(i).unwrap_or(((boot, log), 0));
            let fresh = index > newest;
            self.logs.push_back((k, newest.max(index)));
            return fresh;
        }
        if self.logs.len() == Self::LOGS {
            self.logs.pop_front();
        }
        self.logs.push_back(((boot, log), index));
        true
    }
}

/// Longest side of the monitor's preview thumbnail, pixels.
pub const PREVIEW_MAX_SIDE: usize = 64;

/// A thumbnail of the frame the regress stage works on (the warped robot face), on
/// `x2c/<pipeline>/preview` (history 1, safe overflow: no reader can hold a stage up) for the
/// monitor's image view. This is a copy, on purpose and off the frame path: at most
/// 64 x 64 RGB (12 KB), a few times a second (`PREVIEW_PERIOD_NS`), never the frame itself.
#[derive(Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::PreviewMsg/v1")]
pub struct PreviewMsg {
    /// The frame's stream.
    pub stream_id: u64,
    /// The frame's seq.
    pub seq: u64,
    /// The frame's capture time (monotonic ns).
    pub capture_ns: u64,
    /// Thumbnail width in pixels, at most [`PREVIEW_MAX_SIDE`] (0: empty).
    pub width: u32,
    /// Thumbnail height in pixels, at most [`PREVIEW_MAX_SIDE`] (0: empty).
    pub height: u32,
    /// Row-major RGB, `width * height * 3` bytes used.
    pub rgb: [u8; PREVIEW_MAX_SIDE * PREVIEW_MAX_SIDE * 3],
}

/// How often a stage publishes a preview.
pub const PREVIEW_PERIOD_NS: u64 = 200_000_000;

impl std::fmt::Debug for PreviewMsg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PreviewMsg")
            .field("stream_id", &self.stream_id)
            .field("seq", &self.seq)
            .field("width", &self.width)
            .field("height", &self.height)
            .finish_non_exhaustive()
    }
}

impl PreviewMsg {
    /// Box-filters an RGB frame (`stride` bytes a row) down so that its longer side is at most
    /// [`PREVIEW_MAX_SIDE`], keeping the aspect ratio. A frame too short for its size gives an
    /// empty (0 x 0) preview rather than a panic.
    pub fn from_rgb(h: &FrameHeader, rgb: &[u8]) -> PreviewMsg {
        let (w, ht, stride) = (h.width as usize, h.height as usize, h.stride as usize);
        let mut p = PreviewMsg {
            stream_id: h.stream_id,
            seq: h.seq,
            capture_ns: h.capture_ns,
            width: 0,
            height: 0,
            rgb: [0; PREVIEW_MAX_SIDE * PREVIEW_MAX_SIDE * 3],
        };
        if w == 0 || ht == 0 || stride < w * 3 || rgb.len() < stride * (ht - 1) + w * 3 {
            return p;
        }
        let scale = w.max(ht).div_ceil(PREVIEW_MAX_SIDE).max(1);
        let (pw, ph) = (w.div_ceil(scale), ht.div_ceil(scale));
        // Row by row, cell by cell, over contiguous slices (no per-pixel index arithmetic or
        // bounds checks): the regress stage makes this every 200 ms on a 2-core machine,
        // where its time is the actuator's wake-up latency (ARCHITECTURE.md, "Waiting").
        let mut sums = [0u32; PREVIEW_MAX_SIDE * 3];
        for py in 0..ph {
            let (y0, y1) = (py * scale, ((py + 1) * scale).min(ht));
            sums[..pw * 3].fill(0);
            for y in y0..y1 {
                let row = &rgb[y * stride..y * stride + w * 3];
                for (cell, acc) in row.chunks(scale * 3).zip(sums.chunks_exact_mut(3)) {
                    for px in cell.chunks_exact(3) {
                        acc[0] += px[0] as u32;
                        acc[1] += px[1] as u32;
                        acc[2] += px[2] as u32;
                    }
                }
            }
            for px in 0..pw {
                let n = ((y1 - y0) * (((px + 1) * scale).min(w) - px * scale)) as u32;
                let o = (py * pw + px) * 3;
                for c in 0..3 {
                    p.rgb[o + c] = (sums[px * 3 + c] / n.max(1)) as u8;
                }
            }
        }
        p.width = pw as u32;
        p.height = ph as u32;
        p
    }

    /// The pixel at (x, y); black outside the image.
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        if x >= self.width as usize || y >= self.height as usize {
            return [0; 3];
        }
        let o = (y * self.width as usize + x) * 3;
        [self.rgb[o], self.rgb[o + 1], self.rgb[o + 2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_starts_consumers_first_and_stops_the_source_first() {
        let mut reversed = Stage::START_ORDER;
        reversed.reverse();
        assert_eq!(reversed, Stage::ALL);
        assert_eq!(Stage::STOP_ORDER.first(), Some(&Stage::Capture));
        assert_eq!(Stage::STOP_ORDER.last(), Some(&Stage::Actuate));
    }

    #[test]
    fn a_tick_without_a_vector_follows_no_frame() {
        let t = TickMsg {
            tick: 0,
            t_ns: 0,
            stream_id: 0,
            last_seq: u64::MAX,
            capture_ns: 0,
            vectors: 0,
            started_ns: 0,
            pid: 0,
            flags: 0,
            command: [0.0; NUM_CONTROLS],
        };
        assert_eq!(t.source(), None);
        let t = TickMsg {
            stream_id: 4,
            last_seq: 2,
            ..t
        };
        assert_eq!(t.source(), Some(FrameId::new(4, 2)));
    }

    #[test]
    fn preview_box_filters_and_keeps_the_aspect() {
        let (w, h) = (200usize, 100usize);
        let stride = w * 3 + 4;
        let mut rgb = vec![0u8; stride * h];
        for y in 0..h {
            for x in 0..w {
                // Left half red, right half blue.
                let o = y * stride + x * 3;
                rgb[o..o + 3].copy_from_slice(if x < w / 2 {
                    &[255, 0, 0]
                } else {
                    &[0, 0, 255]
                });
            }
        }
        let hdr = frame_header(w, h, stride);
        let p = PreviewMsg::from_rgb(&hdr, &rgb);
        // scale = ceil(200 / 64) = 4: 50 x 25.
        assert_eq!((p.width, p.height), (50, 25));
        assert_eq!(p.pixel(0, 0), [255, 0, 0]);
        assert_eq!(p.pixel(49, 24), [0, 0, 255]);
        assert_eq!(p.pixel(50, 0), [0, 0, 0]);
        // A payload shorter than its header says: empty, no panic.
        let short = PreviewMsg::from_rgb(&hdr, &rgb[..100]);
        assert_eq!((short.width, short.height), (0, 0));
    }

    fn frame_header(w: usize, h: usize, stride: usize) -> FrameHeader {
        FrameHeader {
            width: w as u32,
            height: h as u32,
            stride: stride as u32,
            ..FrameHeader::default()
        }
    }

    /// The box filter, written the plain way: every cell's mean, pixel by pixel.
    fn reference_thumbnail(w: usize, h: usize, stride: usize, rgb: &[u8]) -> Vec<u8> {
        let scale = w.max(h).div_ceil(PREVIEW_MAX_SIDE).max(1);
        let (pw, ph) = (w.div_ceil(scale), h.div_ceil(scale));
        let mut out = Vec::new();
        for py in 0..ph {
            for px in 0..pw {
                let (mut s, mut n) = ([0u32; 3], 0u32);
                for y in py * scale..((py + 1) * scale).min(h) {
                    for x in px * scale..((px + 1) * scale).min(w) {
                        for c in 0..3 {
                            s[c] += rgb[y * stride + x * 3 + c] as u32;
                        }
                        n += 1;
                    }
                }
                out.extend(s.map(|v| (v / n) as u8));
            }
        }
        out
    }

    #[test]
    fn preview_equals_the_plain_box_filter_on_odd_sizes_and_padded_rows() {
        for (w, h, pad) in [
            (512usize, 512usize, 0usize),
            (333, 171, 5),
            (64, 64, 0),
            (65, 7, 3),
        ] {
            let stride = w * 3 + pad;
            let rgb: Vec<u8> = (0..stride * h)
                .map(|i| ((i * 7919 + i / 3) % 251) as u8)
                .collect();
            let hdr = frame_header(w, h, stride);
            let p = PreviewMsg::from_rgb(&hdr, &rgb);
            let want = reference_thumbnail(w, h, stride, &rgb);
            let n = (p.width * p.height * 3) as usize;
            assert_eq!(n, want.len(), "{w}x{h}");
            assert_eq!(&p.rgb[..n], &want[..], "{w}x{h}");
        }
    }

    #[test]
    fn fixed_strings_round_trip_and_truncate() {
        let b: [u8; 8] = fixed_str("model-α");
        assert_eq!(read_fixed_str(&b), "model-α");
        let b: [u8; 7] = fixed_str("model-α"); // α is 2 bytes: cut before it
        assert_eq!(read_fixed_str(&b), "model-");
    }

    #[test]
    fn layouts_are_stable() {
        // A change here changes the wire layout: bump the type_name version.
        assert_eq!(std::mem::size_of::<FrameHeader>(), 8 * 3 + 16 * 4 + 4 * 6);
        assert_eq!(
            std::mem::size_of::<ControlMsg>(),
            8 * 3 + 16 * 4 + 4 * 30 + 8 + MODEL_ID_LEN
        );
        assert_eq!(ALL_VALID.count_ones(), 30);
    }
}

/// What a bridge (`x2c-bridge`, one per host of a multi-host set) publishes a few times per
/// second on `x2c/<pipeline>/@<host>/telemetry/bridge`, and carries to the other hosts.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("x2c::BridgeTelemetry/v2")]
pub struct BridgeTelemetry {
    /// The bridge's host (its `[hosts]` name, NUL padded).
    pub host: [u8; HOST_LEN],
    /// The bridge's process id (on `host`).
    pub pid: u32,
    /// [`StageState`] as u32 (`Running` once every peer's clock is known well enough).
    pub state: u32,
    /// When this was published (monotonic ns of `host`; shifted where it is carried to).
    pub published_ns: u64,
    /// Other hosts connected now, each counted once all of its sessions with this host are up
    /// (the control lane's, and the frames lane's where frames cross between them).
    pub peers: u32,
    /// Streams this bridge carries (each direction counts once).
    pub streams: u32,
    /// Messages sent to / received from other hosts.
    pub sent: u64,
    /// Messages received from other hosts.
    pub received: u64,
    /// Bytes sent to other hosts.
    pub bytes_sent: u64,
    /// Bytes received from other hosts.
    pub bytes_received: u64,
    /// Sequence gaps seen on arrival: messages that left the other host and never came.
    pub lost: u64,
    /// Realtime streams: older messages replaced by newer before they could be sent.
    pub dropped: u64,
    /// Control vectors from processes other than this host's supervised regress, not sent.
    pub foreign: u64,
    /// Messages held back while no peer clock estimate was good enough to translate them.
    pub unsynced: u64,
    /// Best round trip to the peer (clock queries), microseconds; 0 = none yet.
    pub rtt_us: u32,
    /// Connections refused at connect (no credential, a wrong one, not TLS at all).
    pub refused_peers: u32,
    /// Peer clock minus this host's clock (monotonic ns), and the estimate's uncertainty
    /// (half the best round trip): stamps from the peer are shifted by `-clock_offset_ns`.
    pub clock_offset_ns: i64,
    /// Uncertainty of `clock_offset_ns`, ns; `u64::MAX` = no estimate yet.
    pub clock_uncertainty_ns: u64,
    /// Bytes per second sent plus received over the last telemetry period.
    pub bytes_per_s: f64,
    /// Received messages this host's own bus did not take (its consumer stayed full past
    /// `block_timeout_ms`, or none was connected): never acknowledged, so the sender keeps
    /// and resends them.
    pub undelivered: u64,
    /// Messages that arrived twice (resent after a reconnect) and were dropped.
    pub duplicates: u64,
    /// Messages resent after a reconnect, a restart of the receiving bridge or a gap.
    pub resent: u64,
    /// Messages of a second sending bridge refused while the first one was alive.
    pub refused_epochs: u64,
    /// Realtime: a newer message replaced one not yet delivered (the newest is kept).
    pub overwritten: u64,
    /// Clock steps detected (a peer's clock jumped: suspend, VM pause): the estimate was
    /// restarted and stamped data held meanwhile.
    pub clock_steps: u32,
    /// Explicit padding (the layout has no implicit padding); always 0.
    pub _reserved: u32,
}

impl BridgeTelemetry {
    /// This process's telemetry as the bridge of `host`: `Starting`, counters 0, no clock estimate.
    pub fn new(host: &str) -> BridgeTelemetry {
        BridgeTelemetry {
            host: fixed_str(host),
            pid: std::process::id(),
            state: StageState::Starting as u32,
            published_ns: 0,
            peers: 0,
            streams: 0,
            sent: 0,
            received: 0,
            bytes_sent: 0,
            bytes_received: 0,
            lost: 0,
            dropped: 0,
            foreign: 0,
            unsynced: 0,
            rtt_us: 0,
            refused_peers: 0,
            clock_offset_ns: 0,
            clock_uncertainty_ns: u64::MAX,
            bytes_per_s: 0.0,
            undelivered: 0,
            duplicates: 0,
            resent: 0,
            refused_epochs: 0,
            overwritten: 0,
            clock_steps: 0,
            _reserved: 0,
        }
    }
}

/// Adds `delta_ns` to a monotonic stamp, keeping 0 ("not stamped") as 0.
pub fn shift_ns(t_ns: u64, delta_ns: i64) -> u64 {
    if t_ns == 0 {
        0
    } else {
        t_ns.saturating_add_signed(delta_ns)
    }
}

/// Messages that carry monotonic stamps of the host that wrote them. A bridge moves them into
/// the receiving host's clock: two machines' monotonic clocks do not subtract.
pub trait Stamped {
    /// Adds `delta_ns` to every monotonic stamp of the message (0, "not stamped", stays 0).
    fn shift_stamps(&mut self, delta_ns: i64);
}

fn shift_stage_times(stages: &mut [StageTimes; 4], delta_ns: i64) {
    for st in stages {
        st.recv_ns = shift_ns(st.recv_ns, delta_ns);
        st.done_ns = shift_ns(st.done_ns, delta_ns);
    }
}

impl Stamped for FrameHeader {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.capture_ns = shift_ns(self.capture_ns, delta_ns);
        shift_stage_times(&mut self.stages, delta_ns);
    }
}

impl Stamped for ControlMsg {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.capture_ns = shift_ns(self.capture_ns, delta_ns);
        shift_stage_times(&mut self.stages, delta_ns);
    }
}

impl Stamped for GroundTruthMsg {
    fn shift_stamps(&mut self, _delta_ns: i64) {}
}

impl Stamped for Telemetry {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.published_ns = shift_ns(self.published_ns, delta_ns);
    }
}

impl Stamped for ActuatorTelemetry {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.published_ns = shift_ns(self.published_ns, delta_ns);
    }
}

impl Stamped for PreviewMsg {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.capture_ns = shift_ns(self.capture_ns, delta_ns);
    }
}

impl Stamped for TickMsg {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.t_ns = shift_ns(self.t_ns, delta_ns);
        self.capture_ns = shift_ns(self.capture_ns, delta_ns);
        self.started_ns = shift_ns(self.started_ns, delta_ns);
    }
}

impl Stamped for EventMsg {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.t_ns = shift_ns(self.t_ns, delta_ns);
    }
}

impl Stamped for BridgeTelemetry {
    fn shift_stamps(&mut self, delta_ns: i64) {
        self.published_ns = shift_ns(self.published_ns, delta_ns);
    }
}

/// The bytes of a `#[repr(C)]` message exactly as laid out in shared memory: what a bridge
/// sends, so any Zenoh client reads it with the documented layout alone.
pub fn as_bytes<T: ZeroCopySend + Copy>(v: &T) -> &[u8] {
    // SAFETY: `T` is a `#[repr(C)]` plain-data message (ZeroCopySend: no pointers); its bytes
    // are read for `size_of::<T>()` while `v` is borrowed. Padding bytes, where a layout has
    // any, are sent as they are (x2c's layouts pad explicitly with `_reserved`).
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), std::mem::size_of::<T>()) }
}

/// The inverse of [`as_bytes`]: `None` unless `b` is exactly one `T`. Only for the message
/// types of this module, whose every bit pattern is a valid value (integers, floats and byte
/// arrays; enums travel as u32 and are checked where they are read).
pub fn from_bytes<T: ZeroCopySend + Copy>(b: &[u8]) -> Option<T> {
    if b.len() != std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is exactly one `T`; `read_unaligned` takes any alignment; every bit
    // pattern is a valid `T` for this module's plain-data messages (see above).
    Some(unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) })
}
