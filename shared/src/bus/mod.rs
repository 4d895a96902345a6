//! The iceoryx2 layer every x2c process uses: one place that fixes service names, explicit
//! service limits (memory is sized on purpose), the delivery mode, event-driven waiting and
//! bounded back-pressure.
//!
//! Data and wake-ups travel separately: each data service `T` has an event service `T/event`.
//! A producer sends a sample and then notifies; a consumer sleeps on its listener (a file
//! descriptor, no spinning) and drains its subscriber when woken. A wake-up may find nothing
//! (events coalesce), and a sample may arrive before its wake-up: consumers always drain.
//!
//! Frames are `[u8]` slices with a [`FrameHeader`] user header. A producer loans a slice of the
//! exact size and writes pixels straight into shared memory; a consumer reads them in place.
//!
//! Files: `names` (service names, the only place they are spelled), `handshake` (the
//! connection handshake that makes lossless delivery lossless from the first message),
//! `frames` (frame services, written and read in place), `messages` (fixed-size messages),
//! `rpc` (request/response: stage control and the supervisor's swap channel), `relay` (requests
//! a command hands to its host's bridge for another host), `doorbell` (what another thread
//! rings to wake a receiver's sleep).

use std::cell::{Cell, RefCell};
use std::rc::{Rc, Weak};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::config::DeliveryMode;
use crate::msg::{
    ActuatorTelemetry, ControlRequest, ControlResponse, EventMsg, FrameHeader, PreviewMsg, Stage,
    SwapRequest, SwapResponse, Telemetry, TickMsg,
};

/// The iceoryx2 service flavour of every x2c port: inter-process, over shared memory.
pub type Ipc = ipc::Service;

/// Explicit limits of the frame services. The data segment of one publisher holds
/// `max_subscribers * (buffer + borrowed) + loaned` frames, so these numbers decide how much
/// shared memory a 512x512 RGB stream maps (~786 KB a frame): 3 * (2 + 2) + 1 = 13 frames,
/// 10.2 MB per publisher.
pub mod limits {
    /// A live producer plus its replacement during a swap.
    pub const FRAME_PUBLISHERS: usize = 2;
    /// The next stage, its replacement during a swap, and one preview.
    pub const FRAME_SUBSCRIBERS: usize = 3;
    /// Frames queued per consumer: 2 lets a producer work on frame n+1 while n is consumed.
    pub const FRAME_BUFFER: usize = 2;
    /// Realtime consumers hold the newest frame while they look for a newer one.
    pub const FRAME_BORROWED: usize = 2;
    /// Lossless control vectors: the history a publisher keeps, so that a bridge that restarts
    /// (it held what was in flight to another host) is handed the recent vectors again on
    /// connecting; the consumer drops what it already has.
    pub const CONTROL_QUEUE: usize = 32;
    /// Lossless control vectors: each consumer's queue, one more than the history. iceoryx2
    /// hands a new subscriber the history silently (no event), on the publisher's next send.
    /// With a queue no longer than the history, that send then found the queue full and
    /// waited for room, before its wake-up: a consumer asleep on its listener slept through
    /// it until the producer's bounded wait ran out (seen as a restarted bridge resuming
    /// after 5 s, the `block_timeout_ms` of the test). One more slot lets that send through,
    /// and its wake-up brings the consumer to the whole history.
    pub const CONTROL_BUFFER: usize = CONTROL_QUEUE + 1;
    /// Publishers per fixed-size-message service: a live producer plus its replacement in a swap.
    pub const SMALL_PUBLISHERS: usize = 2;
    /// Consumers per control-vector or advisory (ground-truth) service.
    pub const SMALL_SUBSCRIBERS: usize = 4;
    /// Queue per consumer of a realtime control-vector service (the oldest is overwritten).
    pub const SMALL_BUFFER: usize = 16;
    /// Readers per latest-only service (telemetry, previews, events) and of the tick stream.
    pub const TELEMETRY_SUBSCRIBERS: usize = 8;
    /// Ticks a reader of the per-tick stream may fall behind before the oldest are overwritten
    /// (1.3 s at 50 Hz).
    pub const TICK_BUFFER: usize = 64;
    /// Readers of a recording side channel (a recorder and one spare).
    pub const RECORDING_SUBSCRIBERS: usize = 2;
    /// Frames a recorder may fall behind before the oldest are overwritten.
    pub const RECORDING_BUFFER: usize = 4;
    /// Copies of small messages (control vectors) a recorder's reader may fall behind by: over
    /// 8 s of vectors at 30 fps.
    pub const RECORDING_MESSAGES: usize = 256;
    /// Every subscriber notifies `<service>/connected` (telemetry has up to 8 readers).
    pub const EVENT_NOTIFIERS: usize = 16;
    /// Listeners per event service: the consumers that sleep on one service's wake-ups.
    pub const EVENT_LISTENERS: usize = 8;
}

/// Errors of the bus layer.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// An iceoryx2 call failed: making or using `what` on `service`.
    #[error("iceoryx2 {what} `{service}`: {detail}")]
    Service {
        /// The port, service or operation, e.g. `publisher`, `send`, `event service`.
        what: &'static str,
        /// The service name (empty where the failing port does not know it).
        service: String,
        /// iceoryx2's error, as its `Debug` text.
        detail: String,
    },
    /// A producer's connection handshake: too few consumers of `service` connected in time.
    #[error("no consumer connected to `{service}` within {waited_ms} ms")]
    NoConsumer {
        /// The data service whose consumers were waited for.
        service: String,
        /// How long the producer waited, ms.
        waited_ms: u64,
    },
    /// A frame longer than the `max_bytes` its [`FrameSender`] was made for.
    #[error("frame of {requested} bytes exceeds the {max} bytes this publisher was sized for")]
    FrameTooLarge {
        /// Bytes asked for.
        requested: usize,
        /// The sender's `max_bytes`.
        max: usize,
    },
}

fn err<'a, E: std::fmt::Debug>(
    what: &'static str,
    service: &'a str,
) -> impl FnOnce(E) -> BusError + 'a {
    move |e| BusError::Service {
        what,
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

mod doorbell;
mod frames;
mod handshake;
mod messages;
mod names;
mod relay;
mod rpc;
pub mod sweep;

pub use crate::config::domain;
pub use doorbell::{Doorbell, Woken};
pub use frames::{FrameReceiver, FrameSample, FrameSender, RecordingTap};
use handshake::OwnReceivers;
pub use messages::{MessageTap, Origin, Receiver, Sender};
pub use names::{iceoryx_config, is_shm_of, shm_prefix, RelayKind, ServiceNames};
pub use relay::{relay_id, RelayOutcome, RelayServer, RelayTicket, RELAY_IN_FLIGHT};
pub use rpc::{ControlClient, ControlServer, SupervisorServer, SwapTicket};

/// One process's connection to a pipeline's bus.
pub struct Bus {
    node: Node<Ipc>,
    names: ServiceNames,
    /// The host of a multi-host set this bus belongs to (`None` on a single-host set).
    host: Option<String>,
    mode: DeliveryMode,
    block_timeout: Duration,
    /// This process's receivers, so that a producer of the same process that waits for its
    /// consumers also answers the handshakes addressed to its own receivers (see
    /// [`handshake`]): two processes that each wait for the other's consumer cannot deadlock.
    own_receivers: Rc<OwnReceivers>,
}

impl Bus {
    /// Creates this process's iceoryx2 node. Creating a node also reaps what dead nodes of the
    /// pipeline left behind (a SIGKILLed stage), so a restart starts clean.
    pub fn open(
        pipeline: &str,
        node_name: &str,
        mode: DeliveryMode,
        block_timeout: Duration,
    ) -> Result<Bus, BusError> {
        Bus::open_on(pipeline, None, node_name, mode, block_timeout)
    }

    /// [`Bus::open`] on one host of a multi-host set: the host's own shared-memory domain
    /// ([`domain`]); service names stay the pipeline's.
    pub fn open_on(
        pipeline: &str,
        host: Option<&str>,
        node_name: &str,
        mode: DeliveryMode,
        block_timeout: Duration,
    ) -> Result<Bus, BusError> {
        let dom = domain(pipeline, host);
        let cfg = iceoryx_config(&dom);
        let name = NodeName::new(node_name).map_err(err("node name", node_name))?;
        sweep::opened(&dom);
        let node = NodeBuilder::new()
            .name(&name)
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(err("node", node_name))?;
        Ok(Bus {
            node,
            names: ServiceNames::new(pipeline),
            host: host.map(str::to_string),
            mode,
            block_timeout,
            own_receivers: Rc::new(OwnReceivers::default()),
        })
    }

    /// The service names of this bus's pipeline.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }
    /// This bus's host on a multi-host set.
    pub fn host(&self) -> Option<&str> {
        self.host.as_deref()
    }
    /// The delivery mode every data service of this bus is made with.
    pub fn mode(&self) -> DeliveryMode {
        self.mode
    }
    /// The iceoryx2 node, for callers that need its config or build ports of their own (tests).
    pub fn node(&self) -> &Node<Ipc> {
        &self.node
    }

    fn event_service(
        &self,
        data: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, BusError> {
        let name = ServiceNames::event(data);
        let sname = ServiceName::new(&name).map_err(err("service name", &name))?;
        self.node
            .service_builder(&sname)
            .event()
            .max_notifiers(limits::EVENT_NOTIFIERS)
            .max_listeners(limits::EVENT_LISTENERS)
            .open_or_create()
            .map_err(err("event service", &name))
    }

    /// The notifier of `data`'s event service: the wake-up every producer sends after a
    /// sample (public for the wake-up floor of `x2c bench overhead`).
    pub fn notifier(&self, data: &str) -> Result<Notifier<Ipc>, BusError> {
        self.event_service(data)?
            .notifier_builder()
            .create()
            .map_err(err("notifier", data))
    }

    /// The listener of `data`'s event service: what every consumer sleeps on.
    pub fn listener(&self, data: &str) -> Result<Listener<Ipc>, BusError> {
        self.event_service(data)?
            .listener_builder()
            .create()
            .map_err(err("listener", data))
    }
}

/// Lossless back-pressure with a bound: retry (iceoryx2 waits adaptively between retries) while
/// the consumer is full, give up on that consumer for this message after `timeout` and count it.
/// A hung consumer can stall a producer for at most `timeout` per message; a dead one is
/// disconnected by iceoryx2 as soon as its node is reaped. A send made under
/// [`NoWait::on`] gives up on a full consumer at once and counts it in [`NoWait::passed`]
/// instead ([`Sender::try_send_counted`]).
fn bounded_backpressure(
    timeout: Duration,
    undelivered: Arc<AtomicU64>,
    no_wait: Arc<NoWait>,
) -> impl Fn(&iceoryx2::port::BackpressureInfo) -> BackpressureAction + Send + 'static {
    move |info| {
        if no_wait.on.load(Ordering::Relaxed) {
            no_wait.passed.fetch_add(1, Ordering::Relaxed);
            BackpressureAction::DiscardData
        } else if info.elapsed_time < timeout {
            BackpressureAction::Retry
        } else {
            undelivered.fetch_add(1, Ordering::Relaxed);
            BackpressureAction::DiscardData
        }
    }
}

/// What a lossless sender's back-pressure handler reads besides its bound: whether the send
/// under way may wait at all, and how many full consumers a send that may not wait passed
/// over. The port is single-threaded, so the flag is only ever set around one send.
#[derive(Default)]
pub(crate) struct NoWait {
    on: std::sync::atomic::AtomicBool,
    passed: AtomicU64,
}
