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
    SwapRequest, SwapResponse, Telemetry,
};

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
    pub const SMALL_PUBLISHERS: usize = 2;
    pub const SMALL_SUBSCRIBERS: usize = 4;
    pub const SMALL_BUFFER: usize = 16;
    pub const TELEMETRY_SUBSCRIBERS: usize = 8;
    /// Every subscriber notifies `<service>/connected` (telemetry has up to 8 readers).
    pub const EVENT_NOTIFIERS: usize = 16;
    pub const EVENT_LISTENERS: usize = 8;
}

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("iceoryx2 {what} `{service}`: {detail}")]
    Service {
        what: &'static str,
        service: String,
        detail: String,
    },
    #[error("no consumer connected to `{service}` within {waited_ms} ms")]
    NoConsumer { service: String, waited_ms: u64 },
    #[error("frame of {requested} bytes exceeds the {max} bytes this publisher was sized for")]
    FrameTooLarge { requested: usize, max: usize },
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

/// Service names of one pipeline: `x2c/<pipeline>/<topic>`. The only place they are spelled.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    pipeline: String,
}

impl ServiceNames {
    pub fn new(pipeline: &str) -> ServiceNames {
        ServiceNames {
            pipeline: pipeline.to_string(),
        }
    }
    pub fn pipeline(&self) -> &str {
        &self.pipeline
    }
    fn topic(&self, t: &str) -> String {
        format!("x2c/{}/{}", self.pipeline, t)
    }
    /// Camera-side frames (capture -> warp).
    pub fn frames(&self) -> String {
        self.topic("frames")
    }
    /// Robot-face frames (warp -> regress).
    pub fn warped(&self) -> String {
        self.topic("warped")
    }
    /// Control vectors (regress -> actuate).
    pub fn controls(&self) -> String {
        self.topic("controls")
    }
    /// Ground-truth controls of synthetic frames, keyed by frame id.
    pub fn truth(&self) -> String {
        self.topic("truth")
    }
    pub fn telemetry(&self, stage: Stage) -> String {
        self.topic(&format!("telemetry/{}", stage.as_str()))
    }
    pub fn control(&self, stage: Stage) -> String {
        self.topic(&format!("control/{}", stage.as_str()))
    }
    /// What the actuator actually sends (for the monitor).
    pub fn actuator_telemetry(&self) -> String {
        self.topic("telemetry/commands")
    }
    /// Thumbnails for the monitor's image view (`msg::PreviewMsg`).
    pub fn preview(&self) -> String {
        self.topic("preview")
    }
    /// The supervisor's event log.
    pub fn events(&self) -> String {
        self.topic("events")
    }
    /// The data service a stage sleeps on (None for capture, which has no input).
    pub fn input_of(&self, stage: Stage) -> Option<String> {
        match stage {
            Stage::Capture => None,
            Stage::Warp => Some(self.frames()),
            Stage::Regress => Some(self.warped()),
            Stage::Actuate => Some(self.controls()),
        }
    }
    /// The supervisor's request-response service (`x2c swap`).
    pub fn supervisor(&self) -> String {
        self.topic("control/supervisor")
    }
    pub fn event(data_service: &str) -> String {
        format!("{data_service}/event")
    }
    /// Event service on which consumers acknowledge that they connected to a new producer.
    pub fn connected(data_service: &str) -> String {
        format!("{data_service}/connected")
    }
}

/// iceoryx2 configuration of a pipeline: its own file prefix under /dev/shm, so that its shared
/// memory can be accounted (`x2c status`) and cleaned without touching other pipelines.
pub fn iceoryx_config(pipeline: &str) -> Config {
    let mut cfg = Config::default();
    let prefix = shm_prefix(pipeline);
    cfg.global.prefix =
        FileName::new(prefix.as_bytes()).expect("validated pipeline names form valid file names");
    cfg
}

/// File-name prefix of every shared-memory object of a pipeline.
pub fn shm_prefix(pipeline: &str) -> String {
    format!("x2c_{pipeline}_")
}

/// One process's connection to a pipeline's bus.
pub struct Bus {
    node: Node<Ipc>,
    names: ServiceNames,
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
        let cfg = iceoryx_config(pipeline);
        let name = NodeName::new(node_name).map_err(err("node name", node_name))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(err("node", node_name))?;
        Ok(Bus {
            node,
            names: ServiceNames::new(pipeline),
            mode,
            block_timeout,
            own_receivers: Rc::new(OwnReceivers::default()),
        })
    }

    pub fn names(&self) -> &ServiceNames {
        &self.names
    }
    pub fn mode(&self) -> DeliveryMode {
        self.mode
    }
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

    /// A producer's wake-up and handshake ports. Made before the publisher, so that no
    /// consumer's acknowledgement of that publisher can be missed.
    fn producer_link(&self, service: &str) -> Result<ProducerLink, BusError> {
        Ok(ProducerLink {
            acks: self.listener(&ServiceNames::connected(service))?,
            notifier: self.notifier(service)?,
            own: self.own_receivers.clone(),
            service: service.to_string(),
        })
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

    /// Frame service (`[u8]` pixels + [`FrameHeader`]). Lossless mode turns safe overflow off
    /// so producers feel back-pressure; realtime mode lets the newest frame overwrite.
    fn frame_service(
        &self,
        service: &str,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
        BusError,
    > {
        let sname = ServiceName::new(service).map_err(err("service name", service))?;
        self.node
            .service_builder(&sname)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .max_publishers(limits::FRAME_PUBLISHERS)
            .max_subscribers(limits::FRAME_SUBSCRIBERS)
            .subscriber_max_buffer_size(limits::FRAME_BUFFER)
            .subscriber_max_borrowed_samples(limits::FRAME_BORROWED)
            .history_size(0)
            .enable_safe_overflow(self.mode == DeliveryMode::Realtime)
            .open_or_create()
            .map_err(err("frame service", service))
    }

    /// Publisher of frames up to `max_bytes` each.
    pub fn frame_sender(&self, service: &str, max_bytes: usize) -> Result<FrameSender, BusError> {
        let svc = self.frame_service(service)?;
        let undelivered = Arc::new(AtomicU64::new(0));
        let mut builder = svc
            .publisher_builder()
            .initial_max_slice_len(max_bytes)
            .max_loaned_samples(1);
        if self.mode == DeliveryMode::Lossless {
            builder = builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(bounded_backpressure(
                    self.block_timeout,
                    undelivered.clone(),
                ));
        }
        let link = self.producer_link(service)?;
        let publisher = builder.create().map_err(err("publisher", service))?;
        Ok(FrameSender {
            publisher,
            link,
            max_bytes,
            undelivered,
            svc,
        })
    }

    pub fn frame_receiver(&self, service: &str) -> Result<FrameReceiver, BusError> {
        let svc = self.frame_service(service)?;
        let subscriber = svc
            .subscriber_builder()
            .create()
            .map_err(err("subscriber", service))?;
        let port = Rc::new(RecvPort {
            subscriber,
            ack: ConnectAck::new(self.notifier(&ServiceNames::connected(service))?),
            publishers: Box::new(move || svc.dynamic_config().number_of_publishers()),
        });
        self.own_receivers.register(&port);
        Ok(FrameReceiver {
            port,
            listener: self.listener(service)?,
            service: service.to_string(),
        })
    }

    fn small_service<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
        safe_overflow: bool,
        history: usize,
        buffer: usize,
        subscribers: usize,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>, BusError>
    {
        let sname = ServiceName::new(service).map_err(err("service name", service))?;
        self.node
            .service_builder(&sname)
            .publish_subscribe::<T>()
            .max_publishers(limits::SMALL_PUBLISHERS)
            .max_subscribers(subscribers)
            .subscriber_max_buffer_size(buffer)
            .subscriber_max_borrowed_samples(1)
            .history_size(history)
            .enable_safe_overflow(safe_overflow)
            .open_or_create()
            .map_err(err("service", service))
    }

    /// Sender of fixed-size messages that follow the delivery mode (control vectors).
    pub fn sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Sender<T>, BusError> {
        let lossless = self.mode == DeliveryMode::Lossless;
        let svc = self.small_service::<T>(
            service,
            !lossless,
            0,
            limits::SMALL_BUFFER,
            limits::SMALL_SUBSCRIBERS,
        )?;
        self.make_sender(svc, service, lossless)
    }

    pub fn receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Receiver<T>, BusError> {
        let lossless = self.mode == DeliveryMode::Lossless;
        let svc = self.small_service::<T>(
            service,
            !lossless,
            0,
            limits::SMALL_BUFFER,
            limits::SMALL_SUBSCRIBERS,
        )?;
        self.make_receiver(svc, service, 0)
    }

    /// Sender of advisory messages (ground truth): never blocks, overflows oldest first.
    pub fn advisory_sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Sender<T>, BusError> {
        let svc = self.small_service::<T>(service, true, 0, 64, limits::SMALL_SUBSCRIBERS)?;
        self.make_sender(svc, service, false)
    }

    pub fn advisory_receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Receiver<T>, BusError> {
        let svc = self.small_service::<T>(service, true, 0, 64, limits::SMALL_SUBSCRIBERS)?;
        self.make_receiver(svc, service, 0)
    }

    /// An advisory service of the last `history` messages: safe overflow, so no reader (a
    /// stopped monitor, a late `x2c status`) can ever hold its publisher up, and a late reader
    /// gets the newest at once.
    fn latest_sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        name: &str,
        history: usize,
    ) -> Result<Sender<T>, BusError> {
        let svc =
            self.small_service::<T>(name, true, history, history, limits::TELEMETRY_SUBSCRIBERS)?;
        self.make_sender(svc, name, false)
    }

    fn latest_receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        name: &str,
        history: usize,
    ) -> Result<Receiver<T>, BusError> {
        let svc =
            self.small_service::<T>(name, true, history, history, limits::TELEMETRY_SUBSCRIBERS)?;
        self.make_receiver(svc, name, history)
    }

    /// Telemetry of a stage: history 1, so a late reader (`x2c status`) gets the latest at once.
    pub fn telemetry_sender(&self, stage: Stage) -> Result<Sender<Telemetry>, BusError> {
        self.latest_sender(&self.names.telemetry(stage), 1)
    }

    pub fn telemetry_receiver(&self, stage: Stage) -> Result<Receiver<Telemetry>, BusError> {
        self.latest_receiver(&self.names.telemetry(stage), 1)
    }

    /// Actuator telemetry: history 1, never blocks the actuator.
    pub fn actuator_telemetry_sender(&self) -> Result<Sender<ActuatorTelemetry>, BusError> {
        self.latest_sender(&self.names.actuator_telemetry(), 1)
    }

    pub fn actuator_telemetry_receiver(&self) -> Result<Receiver<ActuatorTelemetry>, BusError> {
        self.latest_receiver(&self.names.actuator_telemetry(), 1)
    }

    /// Preview thumbnails: history 1; a reader that stops reading (a paused or stopped
    /// monitor) never holds the publishing stage up.
    pub fn preview_sender(&self) -> Result<Sender<PreviewMsg>, BusError> {
        self.latest_sender(&self.names.preview(), 1)
    }

    pub fn preview_receiver(&self) -> Result<Receiver<PreviewMsg>, BusError> {
        self.latest_receiver(&self.names.preview(), 1)
    }

    /// The supervisor's event log: the last 16 events reach a late reader.
    pub fn event_sender(&self) -> Result<Sender<EventMsg>, BusError> {
        self.latest_sender(&self.names.events(), 16)
    }

    pub fn event_receiver(&self) -> Result<Receiver<EventMsg>, BusError> {
        self.latest_receiver(&self.names.events(), 16)
    }

    fn make_sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
        service: &str,
        lossless: bool,
    ) -> Result<Sender<T>, BusError> {
        let undelivered = Arc::new(AtomicU64::new(0));
        let mut b = svc.publisher_builder().max_loaned_samples(1);
        if lossless {
            b = b
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(bounded_backpressure(
                    self.block_timeout,
                    undelivered.clone(),
                ));
        }
        let link = self.producer_link(service)?;
        let publisher = b.create().map_err(err("publisher", service))?;
        Ok(Sender {
            publisher,
            link,
            undelivered,
            svc,
        })
    }

    fn make_receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
        service: &str,
        history: usize,
    ) -> Result<Receiver<T>, BusError> {
        let mut b = svc.subscriber_builder();
        if history > 0 {
            b = b.history_request(history);
        }
        let subscriber = b.create().map_err(err("subscriber", service))?;
        let port = Rc::new(RecvPort {
            subscriber,
            ack: ConnectAck::new(self.notifier(&ServiceNames::connected(service))?),
            publishers: Box::new(move || svc.dynamic_config().number_of_publishers()),
        });
        self.own_receivers.register(&port);
        Ok(Receiver {
            port,
            listener: self.listener(service)?,
            service: service.to_string(),
        })
    }

    fn control_service(
        &self,
        stage: Stage,
    ) -> Result<
        iceoryx2::service::port_factory::request_response::PortFactory<
            Ipc,
            ControlRequest,
            (),
            ControlResponse,
            (),
        >,
        BusError,
    > {
        let name = self.names.control(stage);
        let sname = ServiceName::new(&name).map_err(err("service name", &name))?;
        self.node
            .service_builder(&sname)
            .request_response::<ControlRequest, ControlResponse>()
            .max_servers(2)
            .max_clients(4)
            .open_or_create()
            .map_err(err("control service", &name))
    }

    /// The stage side of its control channel.
    pub fn control_server(&self, stage: Stage) -> Result<ControlServer, BusError> {
        let svc = self.control_service(stage)?;
        let server = svc
            .server_builder()
            .create()
            .map_err(err("server", &self.names.control(stage)))?;
        Ok(ControlServer { server, _svc: svc })
    }

    /// Sends one request to a stage and waits up to `timeout` for its answer.
    pub fn control_request(
        &self,
        stage: Stage,
        req: ControlRequest,
        timeout: Duration,
    ) -> Result<Option<ControlResponse>, BusError> {
        let name = self.names.control(stage);
        let svc = self.control_service(stage)?;
        let client = svc
            .client_builder()
            .create()
            .map_err(err("client", &name))?;
        let deadline = Instant::now() + timeout;
        // A stage answers its control channel between messages; it sleeps on its input's event,
        // so poke that event to have it look now rather than at its next frame or timeout.
        let poke = match self.names.input_of(stage) {
            Some(input) => Some(self.notifier(&input)?),
            None => None,
        };
        // The server connects lazily too: resend until it has seen us or time runs out
        // (every request kind is idempotent).
        while Instant::now() < deadline {
            let pending = client.send_copy(req).map_err(err("request", &name))?;
            if let Some(p) = &poke {
                let _ = p.notify();
            }
            let round = Instant::now() + Duration::from_millis(25);
            while Instant::now() < round.min(deadline) {
                while let Some(resp) = pending.receive().map_err(err("response", &name))? {
                    let r = *resp.payload();
                    // With two servers (a swap in progress) only the addressed one counts.
                    if req.target_pid == 0 || r.pid == req.target_pid {
                        return Ok(Some(r));
                    }
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        Ok(None)
    }
}

impl Bus {
    fn supervisor_service(
        &self,
    ) -> Result<
        iceoryx2::service::port_factory::request_response::PortFactory<
            Ipc,
            SwapRequest,
            (),
            SwapResponse,
            (),
        >,
        BusError,
    > {
        let name = self.names.supervisor();
        let sname = ServiceName::new(&name).map_err(err("service name", &name))?;
        self.node
            .service_builder(&sname)
            .request_response::<SwapRequest, SwapResponse>()
            .max_servers(1)
            .max_clients(4)
            .open_or_create()
            .map_err(err("supervisor service", &name))
    }

    /// The supervisor's side of `x2c swap`.
    pub fn supervisor_server(&self) -> Result<SupervisorServer, BusError> {
        let svc = self.supervisor_service()?;
        let server = svc
            .server_builder()
            .create()
            .map_err(err("server", &self.names.supervisor()))?;
        Ok(SupervisorServer { server, _svc: svc })
    }

    /// Sends a swap request to the running supervisor and waits up to `timeout` for the answer.
    pub fn swap_request(
        &self,
        req: SwapRequest,
        timeout: Duration,
    ) -> Result<Option<SwapResponse>, BusError> {
        let name = self.names.supervisor();
        let svc = self.supervisor_service()?;
        let client = svc
            .client_builder()
            .create()
            .map_err(err("client", &name))?;
        let connect_deadline = Instant::now() + Duration::from_secs(2);
        while svc.dynamic_config().number_of_servers() == 0 {
            if Instant::now() > connect_deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let pending = client.send_copy(req).map_err(err("request", &name))?;
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(resp) = pending.receive().map_err(err("response", &name))? {
                return Ok(Some(*resp.payload()));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(None)
    }
}

/// The supervisor side of the swap channel.
pub struct SupervisorServer {
    server: iceoryx2::port::server::Server<Ipc, SwapRequest, (), SwapResponse, ()>,
    _svc: iceoryx2::service::port_factory::request_response::PortFactory<
        Ipc,
        SwapRequest,
        (),
        SwapResponse,
        (),
    >,
}

impl SupervisorServer {
    /// Takes one pending request; `answer` is called with it and its result is sent back.
    pub fn serve_one(
        &self,
        answer: impl FnOnce(&SwapRequest) -> SwapResponse,
    ) -> Result<bool, BusError> {
        match self.server.receive() {
            Ok(Some(active)) => {
                let resp = answer(active.payload());
                let _ = active.send_copy(resp);
                Ok(true)
            }
            Ok(None) => Ok(false),
            Err(e) => Err(BusError::Service {
                what: "supervisor receive",
                service: String::new(),
                detail: format!("{e:?}"),
            }),
        }
    }
}

/// Lossless back-pressure with a bound: retry (iceoryx2 waits adaptively between retries) while
/// the consumer is full, give up on that consumer for this message after `timeout` and count it.
/// A hung consumer can stall a producer for at most `timeout` per message; a dead one is
/// disconnected by iceoryx2 as soon as its node is reaped.
fn bounded_backpressure(
    timeout: Duration,
    undelivered: Arc<AtomicU64>,
) -> impl Fn(&iceoryx2::port::BackpressureInfo) -> BackpressureAction + Send + 'static {
    move |info| {
        if info.elapsed_time < timeout {
            BackpressureAction::Retry
        } else {
            undelivered.fetch_add(1, Ordering::Relaxed);
            BackpressureAction::DiscardData
        }
    }
}

/// The connection handshake, producer side.
///
/// iceoryx2 connects a subscriber to a new publisher only when the subscriber next calls
/// `receive`/`update_connections`; until then the publisher already queues into the
/// connection but, once its buffer is full, drops silently instead of applying back-pressure
/// ("no connected receiver"). In lossless mode that loses frames at start. So a producer does
/// not send until each consumer has acknowledged: it wakes the consumers on the data event
/// ("hello"), they connect and notify `<service>/connected`, and the producer waits for `n`
/// acknowledgements. (Events of one id coalesce, so `n` > 1 may count several consumers'
/// acknowledgements as one; x2c's producers wait for one consumer.)
///
/// A consumer answers inside its `wait`/`try_recv`. A process that is itself blocked here (two
/// processes that each wait for the other's consumer first, as a request/ack pair does) would
/// never get there, so every round of this loop also answers the handshakes of the calling
/// process's own receivers ([`OwnReceivers`]). iceoryx2 ports are not thread-safe, so this is
/// done on the calling thread, not by a background one.
///
/// The waiting is on the acknowledgement listener (a file descriptor); the 5 ms bound is only
/// how often "hello" is repeated for a consumer that subscribed after the last one.
impl ProducerLink {
    fn handshake<P: UpdateConnections>(
        &self,
        publisher: &P,
        n: usize,
        consumers: impl Fn() -> usize,
        timeout: Duration,
    ) -> Result<(), BusError> {
        let service = &self.service;
        let start = Instant::now();
        let mut acked = 0usize;
        loop {
            self.own.answer_all();
            if consumers() >= n {
                publisher
                    .update_connections()
                    .map_err(err("update connections", service))?;
                self.notifier.notify().map_err(err("notify", service))?;
            }
            let _ = self
                .acks
                .timed_wait(|_| acked += 1, Duration::from_millis(5));
            if acked >= n && consumers() >= n {
                return Ok(());
            }
            if start.elapsed() >= timeout {
                return Err(BusError::NoConsumer {
                    service: service.to_string(),
                    waited_ms: timeout.as_millis() as u64,
                });
            }
        }
    }

    /// Wakes the consumers after a sample was sent.
    fn notify(&self) -> Result<(), BusError> {
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(err("notify", &self.service))
    }
}

/// A producer's side of the handshake (see [`ProducerLink::handshake`]): the wake-up it sends
/// on the data event (also its "hello"), the listener its consumers acknowledge on, and its
/// process's own receivers.
struct ProducerLink {
    notifier: Notifier<Ipc>,
    acks: Listener<Ipc>,
    own: Rc<OwnReceivers>,
    service: String,
}

/// The connection handshake, consumer side: whenever the number of producers grew, connect to
/// them at once and acknowledge (see [`ProducerLink::handshake`]).
struct ConnectAck {
    ack: Notifier<Ipc>,
    known_publishers: Cell<usize>,
}

impl ConnectAck {
    fn new(ack: Notifier<Ipc>) -> ConnectAck {
        ConnectAck {
            ack,
            known_publishers: Cell::new(0),
        }
    }

    fn check<S: UpdateConnections>(&self, publishers: usize, subscriber: &S) {
        if publishers > self.known_publishers.get() {
            if subscriber.update_connections().is_ok() {
                let _ = self.ack.notify();
            } else {
                return; // try again next time
            }
        }
        self.known_publishers.set(publishers);
    }
}

/// A subscriber together with its half of the handshake; shared (`Rc`) between its receiver
/// and the process's [`OwnReceivers`]. `publishers` reads the service's publisher count (it
/// owns the service's port factory).
struct RecvPort<S> {
    subscriber: S,
    ack: ConnectAck,
    publishers: Box<dyn Fn() -> usize>,
}

impl<S: UpdateConnections> RecvPort<S> {
    fn answer(&self) {
        self.ack.check((self.publishers)(), &self.subscriber);
    }
}

/// Anything that can answer a producer's handshake.
trait AnswerHandshake {
    fn answer(&self);
}

impl<S: UpdateConnections> AnswerHandshake for RecvPort<S> {
    fn answer(&self) {
        RecvPort::answer(self)
    }
}

/// The receivers a [`Bus`] made (weakly held: a dropped receiver drops out).
#[derive(Default)]
struct OwnReceivers {
    ports: RefCell<Vec<Weak<dyn AnswerHandshake>>>,
}

impl OwnReceivers {
    fn register<P: AnswerHandshake + 'static>(&self, port: &Rc<P>) {
        let rc: Rc<dyn AnswerHandshake> = port.clone();
        let mut ports = self.ports.borrow_mut();
        ports.retain(|w| w.strong_count() > 0);
        ports.push(Rc::downgrade(&rc));
    }

    fn answer_all(&self) {
        let live: Vec<Rc<dyn AnswerHandshake>> = self
            .ports
            .borrow()
            .iter()
            .filter_map(Weak::upgrade)
            .collect();
        for p in live {
            p.answer();
        }
    }
}

/// Publishes frames; see the module docs for the write-in-place protocol.
pub struct FrameSender {
    publisher: Publisher<Ipc, [u8], FrameHeader>,
    link: ProducerLink,
    max_bytes: usize,
    undelivered: Arc<AtomicU64>,
    svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
}

impl FrameSender {
    /// Blocks until `n` consumers are connected (frames sent before a consumer exists are lost,
    /// which lossless mode must not allow). Meanwhile it answers the handshakes of this
    /// process's own receivers.
    pub fn wait_for_consumers(&self, n: usize, timeout: Duration) -> Result<(), BusError> {
        self.link.handshake(
            &self.publisher,
            n,
            || self.svc.dynamic_config().number_of_subscribers(),
            timeout,
        )
    }

    pub fn consumers(&self) -> usize {
        self.svc.dynamic_config().number_of_subscribers()
    }

    /// Loans a frame-sized sample, lets `fill` write the header and the pixels straight into
    /// shared memory, sends it and wakes the consumers. This is the only write of the pixels.
    pub fn send_with(
        &self,
        len: usize,
        fill: impl FnOnce(&mut FrameHeader, &mut [u8]),
    ) -> Result<(), BusError> {
        if len > self.max_bytes {
            return Err(BusError::FrameTooLarge {
                requested: len,
                max: self.max_bytes,
            });
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(err("loan", &self.link.service))?;
        *sample.user_header_mut() = FrameHeader::default();
        {
            let hdr: *mut FrameHeader = sample.user_header_mut();
            let payload = sample.payload_mut();
            // SAFETY: the chunk lies in a shared-memory segment whose pages the kernel handed
            // out zero-filled and iceoryx2 only ever reuses, so every byte holds a valid u8;
            // `MaybeUninit` only records that the previous frame's bytes are still there.
            // `fill` overwrites all `len` bytes. Header and payload are disjoint parts of the
            // chunk, so the two &mut borrows do not alias.
            let bytes = unsafe {
                std::slice::from_raw_parts_mut(payload.as_mut_ptr().cast::<u8>(), payload.len())
            };
            // SAFETY: `hdr` points at this sample's user header, valid and not aliased by
            // `bytes` (see above) for the duration of `fill`.
            fill(unsafe { &mut *hdr }, bytes);
        }
        // SAFETY: every byte was written by `fill` (see above).
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(err("send", &self.link.service))?;
        self.link.notify()
    }

    /// Messages a consumer did not take within the bounded wait.
    pub fn undelivered(&self) -> u64 {
        self.undelivered.load(Ordering::Relaxed)
    }
}

/// A received frame, read in place from shared memory.
pub type FrameSample = Sample<Ipc, [u8], FrameHeader>;

type FramePort = RecvPort<Subscriber<Ipc, [u8], FrameHeader>>;

pub struct FrameReceiver {
    port: Rc<FramePort>,
    listener: Listener<Ipc>,
    service: String,
}

impl FrameReceiver {
    /// Sleeps until a producer signals or `timeout` passes (no busy waiting).
    pub fn wait(&self, timeout: Duration) {
        self.port.answer();
        let _ = self.listener.timed_wait(|_| {}, timeout);
    }

    pub fn try_recv(&self) -> Result<Option<FrameSample>, BusError> {
        self.port.answer();
        self.port
            .subscriber
            .receive()
            .map_err(err("receive", &self.service))
    }
}

/// Publishes fixed-size messages and wakes consumers.
pub struct Sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> {
    publisher: Publisher<Ipc, T, ()>,
    link: ProducerLink,
    undelivered: Arc<AtomicU64>,
    svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
}

impl<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> Sender<T> {
    pub fn send(&self, value: T) -> Result<(), BusError> {
        self.publisher
            .send_copy(value)
            .map_err(err("send", &self.link.service))?;
        self.link.notify()
    }
    /// As [`FrameSender::wait_for_consumers`].
    pub fn wait_for_consumers(&self, n: usize, timeout: Duration) -> Result<(), BusError> {
        self.link.handshake(
            &self.publisher,
            n,
            || self.svc.dynamic_config().number_of_subscribers(),
            timeout,
        )
    }
    pub fn undelivered(&self) -> u64 {
        self.undelivered.load(Ordering::Relaxed)
    }
}

pub struct Receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> {
    port: Rc<RecvPort<Subscriber<Ipc, T, ()>>>,
    listener: Listener<Ipc>,
    service: String,
}

impl<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> Receiver<T> {
    pub fn wait(&self, timeout: Duration) {
        self.port.answer();
        let _ = self.listener.timed_wait(|_| {}, timeout);
    }
    /// Sleeps until a producer signals or the CLOCK_MONOTONIC time `until_ns`, to the
    /// timer's precision. `wait`'s timeout is a socket receive timeout, which the kernel rounds
    /// up to its jiffies (1-4 ms late), so a loop that must also keep a deadline (the
    /// actuator's tick) had to stop listening early and missed what arrived meanwhile. This
    /// waits with `ppoll(2)` on the listener's descriptor instead: an hrtimer, which honours
    /// the thread's timer slack, and still woken by the event at once.
    pub fn wait_until_ns(&self, until_ns: u64) {
        self.port.answer();
        let now = crate::time::monotonic_ns();
        if now >= until_ns {
            return;
        }
        let left = until_ns - now;
        let ts = libc::timespec {
            tv_sec: (left / 1_000_000_000) as libc::time_t,
            tv_nsec: (left % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: the descriptor belongs to `self.listener`, which outlives this call; it is
        // only polled here, never closed or read.
        let fd = unsafe { self.listener.file_descriptor().native_handle() };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask.
        let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if r > 0 {
            // Consume the wake-ups (they coalesce; the caller drains the data anyway).
            let _ = self.listener.try_wait(|_| {});
        }
    }

    pub fn try_recv(&self) -> Result<Option<T>, BusError> {
        self.port.answer();
        match self.port.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(*s.payload())),
            Ok(None) => Ok(None),
            Err(e) => Err(BusError::Service {
                what: "receive",
                service: self.service.clone(),
                detail: format!("{e:?}"),
            }),
        }
    }
    /// Drains everything queued and returns the newest message, if any.
    pub fn latest(&self) -> Result<Option<T>, BusError> {
        let mut last = None;
        while let Some(v) = self.try_recv()? {
            last = Some(v);
        }
        Ok(last)
    }
}

/// The stage side of the control channel.
pub struct ControlServer {
    server: iceoryx2::port::server::Server<Ipc, ControlRequest, (), ControlResponse, ()>,
    _svc: iceoryx2::service::port_factory::request_response::PortFactory<
        Ipc,
        ControlRequest,
        (),
        ControlResponse,
        (),
    >,
}

impl ControlServer {
    /// Answers every pending request with `handle` (non-blocking).
    pub fn serve(
        &self,
        mut handle: impl FnMut(&ControlRequest) -> ControlResponse,
    ) -> Result<(), BusError> {
        while let Some(active) = self.server.receive().map_err(|e| BusError::Service {
            what: "control receive",
            service: String::new(),
            detail: format!("{e:?}"),
        })? {
            let resp = handle(active.payload());
            let _ = active.send_copy(resp);
        }
        Ok(())
    }
}
