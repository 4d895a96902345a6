//! Fixed-size messages (control vectors, telemetry, previews, events): one service per topic,
//! its delivery (lossless, advisory, latest-only) fixed where the service is made.

use iceoryx2::identifiers::UniquePublisherId;

use super::handshake::{ConnectAck, ProducerLink, RecvPort};
use super::*;

impl Bus {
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

    /// The service of fixed-size messages that follow the delivery mode (control vectors):
    /// lossless keeps a history of [`limits::CONTROL_QUEUE`] in a queue one longer
    /// ([`limits::CONTROL_BUFFER`], see there for why).
    fn mode_service<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>, BusError>
    {
        let (overflow, history, buffer) = match self.mode {
            DeliveryMode::Lossless => (false, limits::CONTROL_QUEUE, limits::CONTROL_BUFFER),
            DeliveryMode::Realtime => (true, 0, limits::SMALL_BUFFER),
        };
        self.small_service::<T>(
            service,
            overflow,
            history,
            buffer,
            limits::SMALL_SUBSCRIBERS,
        )
    }

    /// Sender of fixed-size messages that follow the delivery mode (control vectors).
    pub fn sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Sender<T>, BusError> {
        let svc = self.mode_service::<T>(service)?;
        self.make_sender(svc, service, self.mode == DeliveryMode::Lossless)
    }

    /// A consumer of what [`Bus::sender`] sends, from now on.
    pub fn receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Receiver<T>, BusError> {
        let svc = self.mode_service::<T>(service)?;
        self.make_receiver(svc, service, 0)
    }

    /// [`Bus::receiver`] that first gets the publishers' history (lossless: the last
    /// [`limits::CONTROL_QUEUE`] messages): a bridge that restarted re-sends what its
    /// predecessor held, and the consumer on the other host drops what it already has.
    pub fn replaying_receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Receiver<T>, BusError> {
        let svc = self.mode_service::<T>(service)?;
        let history = match self.mode {
            DeliveryMode::Lossless => limits::CONTROL_QUEUE,
            DeliveryMode::Realtime => 0,
        };
        self.make_receiver(svc, service, history)
    }

    /// Sender of advisory messages (ground truth): never blocks, overflows oldest first.
    pub fn advisory_sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        service: &str,
    ) -> Result<Sender<T>, BusError> {
        let svc = self.small_service::<T>(service, true, 0, 64, limits::SMALL_SUBSCRIBERS)?;
        self.make_sender(svc, service, false)
    }

    /// Consumer of an advisory service ([`Bus::advisory_sender`]): when it falls behind it loses
    /// the oldest messages; it never slows the sender.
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

    /// Reader of `stage`'s telemetry; gets the latest at once (history 1).
    pub fn telemetry_receiver(&self, stage: Stage) -> Result<Receiver<Telemetry>, BusError> {
        self.latest_receiver(&self.names.telemetry(stage), 1)
    }

    /// A host's bridge telemetry (its own, or another host's that its bridge carried in).
    pub fn bridge_telemetry_sender(
        &self,
        host: &str,
    ) -> Result<Sender<crate::msg::BridgeTelemetry>, BusError> {
        self.latest_sender(&self.names.bridge_telemetry(host), 1)
    }

    /// Reader of `host`'s bridge telemetry (history 1).
    pub fn bridge_telemetry_receiver(
        &self,
        host: &str,
    ) -> Result<Receiver<crate::msg::BridgeTelemetry>, BusError> {
        self.latest_receiver(&self.names.bridge_telemetry(host), 1)
    }

    /// Actuator telemetry: history 1, never blocks the actuator.
    pub fn actuator_telemetry_sender(&self) -> Result<Sender<ActuatorTelemetry>, BusError> {
        self.latest_sender(&self.names.actuator_telemetry(), 1)
    }

    /// Reader of the actuator telemetry (history 1), for the monitor.
    pub fn actuator_telemetry_receiver(&self) -> Result<Receiver<ActuatorTelemetry>, BusError> {
        self.latest_receiver(&self.names.actuator_telemetry(), 1)
    }

    /// Preview thumbnails: history 1; a reader that stops reading (a paused or stopped
    /// monitor) never holds the publishing stage up.
    pub fn preview_sender(&self) -> Result<Sender<PreviewMsg>, BusError> {
        self.latest_sender(&self.names.preview(), 1)
    }

    /// Reader of the preview thumbnails (history 1), for the monitor's image view.
    pub fn preview_receiver(&self) -> Result<Receiver<PreviewMsg>, BusError> {
        self.latest_receiver(&self.names.preview(), 1)
    }

    /// The per-tick command stream: safe overflow (a stopped reader never holds the actuator
    /// up), a reader's buffer of [`limits::TICK_BUFFER`] ticks (it may read in bursts, e.g. once
    /// per video frame), and history 1 (a late reader gets the current command at once).
    pub fn tick_sender(&self) -> Result<Sender<TickMsg>, BusError> {
        let name = self.names.ticks();
        self.make_sender(self.tick_service()?, &name, false)
    }

    /// Reader of the per-tick command stream; gets the current tick at once (history 1).
    pub fn tick_receiver(&self) -> Result<Receiver<TickMsg>, BusError> {
        let name = self.names.ticks();
        self.make_receiver(self.tick_service()?, &name, 1)
    }

    fn tick_service(
        &self,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, TickMsg, ()>,
        BusError,
    > {
        self.small_service::<TickMsg>(
            &self.names.ticks(),
            true,
            1,
            limits::TICK_BUFFER,
            limits::TELEMETRY_SUBSCRIBERS,
        )
    }

    /// `data`'s recording copy service (`<data>/rec`), both sides' one definition.
    #[allow(clippy::type_complexity)]
    fn tap_service<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        data: &str,
    ) -> Result<
        (
            String,
            iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
        ),
        BusError,
    > {
        let service = ServiceNames::recording(data);
        let svc = self.small_service::<T>(
            &service,
            true,
            0,
            limits::RECORDING_MESSAGES,
            limits::RECORDING_SUBSCRIBERS,
        )?;
        Ok((service, svc))
    }

    /// The recording copy of a message service (`<data>/rec`: the control vectors), for
    /// [`MessageTap::copy`]: advisory, so a recorder that falls behind, stops or dies loses
    /// the oldest copies and never holds the producer up - which a second consumer of the
    /// lossless service itself would.
    pub fn message_tap<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        data: &str,
    ) -> Result<MessageTap<T>, BusError> {
        let (service, svc) = self.tap_service::<T>(data)?;
        Ok(MessageTap {
            tx: self.make_sender(svc, &service, false)?,
            known_subscribers: std::cell::Cell::new(0),
        })
    }

    /// A recorder's reader of `data`'s recording copy ([`Bus::message_tap`]).
    pub fn message_tap_receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        data: &str,
    ) -> Result<Receiver<T>, BusError> {
        let (service, svc) = self.tap_service::<T>(data)?;
        self.make_receiver(svc, &service, 0)
    }

    /// The supervisor's event log: the last 16 events reach a late reader.
    pub fn event_sender(&self) -> Result<Sender<EventMsg>, BusError> {
        self.latest_sender(&self.names.events(), 16)
    }

    /// Reader of this host's supervisor event log; gets the last 16 events on connecting.
    pub fn event_receiver(&self) -> Result<Receiver<EventMsg>, BusError> {
        self.latest_receiver(&self.names.events(), 16)
    }

    /// Another host's event log on this host (its bridge writes it; `x2c monitor` reads it).
    pub fn host_event_sender(&self, host: &str) -> Result<Sender<EventMsg>, BusError> {
        self.latest_sender(&self.names.events_of(host), 16)
    }

    /// Reader of `host`'s event log as this host's bridge delivers it (the last 16 on connecting).
    pub fn host_event_receiver(&self, host: &str) -> Result<Receiver<EventMsg>, BusError> {
        self.latest_receiver(&self.names.events_of(host), 16)
    }

    fn make_sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
        service: &str,
        lossless: bool,
    ) -> Result<Sender<T>, BusError> {
        let undelivered = Arc::new(AtomicU64::new(0));
        let no_wait = Arc::new(NoWait::default());
        let mut b = svc.publisher_builder().max_loaned_samples(1);
        if lossless {
            b = b
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(bounded_backpressure(
                    self.block_timeout,
                    undelivered.clone(),
                    no_wait.clone(),
                ));
        }
        let link = self.producer_link(service)?;
        let publisher = b.create().map_err(err("publisher", service))?;
        Ok(Sender {
            publisher,
            link,
            undelivered,
            lossless: lossless.then_some(self.block_timeout),
            no_wait,
            svc,
        })
    }

    fn make_receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
        &self,
        svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
        service: &str,
        history: usize,
    ) -> Result<Receiver<T>, BusError> {
        // The listener first: a producer's wake-up for the subscriber (its hello, or the send
        // that hands it the history) can then not come before there is a listener to wake.
        let listener = self.listener(service)?;
        // Explicitly: without a request iceoryx2 hands a new subscriber the whole history.
        let b = svc.subscriber_builder().history_request(history);
        let subscriber = b.create().map_err(err("subscriber", service))?;
        let svc = Rc::new(svc);
        let registry = svc.clone();
        let port = Rc::new(RecvPort {
            subscriber,
            ack: ConnectAck::new(self.notifier(&ServiceNames::connected(service))?),
            publishers: Box::new(move || svc.dynamic_config().number_of_publishers()),
        });
        self.own_receivers.register(&port);
        let pid_of = Box::new(move |id: UniquePublisherId| {
            let mut pid = None;
            registry.dynamic_config().list_publishers(|d| {
                if d.publisher_id == id {
                    pid = d.node_id.pid::<Ipc>().ok().map(|p| p.value() as u32);
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            });
            pid
        });
        Ok(Receiver {
            port,
            listener,
            service: service.to_string(),
            pid_of,
            pids: Default::default(),
        })
    }
}

/// Publishes fixed-size messages and wakes consumers.
pub struct Sender<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> {
    publisher: Publisher<Ipc, T, ()>,
    link: ProducerLink,
    undelivered: Arc<AtomicU64>,
    /// Lossless: how long a send waits for a consumer when there is none (see
    /// [`await_consumer`]).
    lossless: Option<Duration>,
    no_wait: Arc<NoWait>,
    svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
}

impl<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> Sender<T> {
    /// Sends one message and wakes the consumers. Lossless: waits, bounded by `block_timeout_ms`,
    /// for a consumer to connect and for a full one to make room; otherwise never waits.
    pub fn send(&self, value: T) -> Result<(), BusError> {
        self.send_counted(value).map(|_| ())
    }
    /// [`Sender::send`], returning how many consumers took the message (0: none connected, or
    /// each stayed full past the bounded wait).
    pub fn send_counted(&self, value: T) -> Result<usize, BusError> {
        await_consumer(
            self.lossless,
            &self.undelivered,
            || self.svc.dynamic_config().number_of_subscribers(),
            |t| self.wait_for_consumers(1, t),
        );
        let n = self
            .publisher
            .send_copy(value)
            .map_err(err("send", &self.link.service))?;
        self.link.notify()?;
        Ok(n)
    }
    /// [`Sender::send_counted`] that never waits: `None` where it would have (lossless, and no
    /// consumer connected, or every consumer full), the message sent to nobody, so a caller
    /// that must not block (a network callback) hands it to one that may. `Some(n)`: `n`
    /// consumers took it; a lossless consumer that was full while another took it is passed
    /// over for this message and counted undelivered, as a bounded wait that ran out would be.
    pub fn try_send_counted(&self, value: T) -> Result<Option<usize>, BusError> {
        if self.lossless.is_some() && self.svc.dynamic_config().number_of_subscribers() == 0 {
            return Ok(None);
        }
        self.no_wait.passed.store(0, Ordering::Relaxed);
        self.no_wait.on.store(true, Ordering::Relaxed);
        let sent = self.publisher.send_copy(value);
        self.no_wait.on.store(false, Ordering::Relaxed);
        let passed = self.no_wait.passed.swap(0, Ordering::Relaxed);
        let n = sent.map_err(err("send", &self.link.service))?;
        if n == 0 && self.lossless.is_some() {
            return Ok(None);
        }
        self.undelivered.fetch_add(passed, Ordering::Relaxed);
        self.link.notify()?;
        Ok(Some(n))
    }
    /// Hands the history to receivers that connected since the last send. iceoryx2 delivers
    /// a service's history only when the publisher next looks at its connections (a send or
    /// this), so a producer that writes rarely (the event log) calls it now and then for a
    /// late reader to see the past at once.
    pub fn offer_history(&self) {
        if self.publisher.update_connections().is_ok() {
            let _ = self.link.notify();
        }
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
    /// Messages so far that a consumer did not take within the bounded wait, or that found no
    /// consumer within it (lossless senders only; 0 for the others).
    pub fn undelivered(&self) -> u64 {
        self.undelivered.load(Ordering::Relaxed)
    }
}

/// The producer side of a message service's recording copy ([`Bus::message_tap`]).
///
/// **A copy, on purpose**, as `RecordingTap` is for frames: one small message sent a second
/// time, and only while a recorder is subscribed (otherwise it costs one read of the service's
/// subscriber count).
pub struct MessageTap<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> {
    tx: Sender<T>,
    known_subscribers: std::cell::Cell<usize>,
}

/// The longest a producer waits, once per new recorder, for it to connect (as for frames).
const TAP_CONNECT_WAIT: Duration = Duration::from_millis(250);

impl<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> MessageTap<T> {
    /// Whether the next [`MessageTap::copy`] would wait for a new recorder's handshake: a
    /// caller that must never wait (the bridge's Zenoh callback) leaves that copy to a thread
    /// that may.
    pub fn would_wait(&self) -> bool {
        self.tx.svc.dynamic_config().number_of_subscribers() > self.known_subscribers.get()
    }

    /// Sends `value` to the recorders, if any is subscribed. Best effort: a failure is logged at
    /// debug level and never reaches the caller's own path. The first message after a recorder
    /// subscribed completes the connection handshake with it (bounded by 250 ms), so that the
    /// first copies are not dropped unseen.
    pub fn copy(&self, value: T) {
        let subscribers = self.tx.svc.dynamic_config().number_of_subscribers();
        if subscribers == 0 {
            self.known_subscribers.set(0);
            return;
        }
        if subscribers > self.known_subscribers.get() {
            if let Err(e) = self.tx.wait_for_consumers(subscribers, TAP_CONNECT_WAIT) {
                tracing::debug!(service = %self.tx.link.service, error = %e, "recording tap handshake failed");
            }
            self.known_subscribers.set(subscribers);
        }
        if let Err(e) = self.tx.send(value) {
            tracing::debug!(service = %self.tx.link.service, error = %e, "recording copy not sent");
        }
    }
}

/// Consumer of fixed-size messages: sleeps on the service's event and drains its queue.
pub struct Receiver<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> {
    port: Rc<RecvPort<Subscriber<Ipc, T, ()>>>,
    listener: Listener<Ipc>,
    service: String,
    /// The process behind a publisher port (from the service's registry of publishers), for
    /// [`Receiver::try_recv_from`]; remembered per port.
    pid_of: Box<dyn Fn(UniquePublisherId) -> Option<u32>>,
    pids: std::cell::RefCell<std::collections::HashMap<UniquePublisherId, Option<u32>>>,
}

/// Who published a message: the port and, when iceoryx2's registry names it, its process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Origin {
    /// The publisher port (unique on this host).
    pub port: u128,
    /// The publishing process, if iceoryx2's registry still lists the port (`None`: unknown).
    pub pid: Option<u32>,
}

impl<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> Receiver<T> {
    /// Answers pending connection handshakes, then sleeps until a producer signals or `timeout`
    /// passes (the kernel rounds the timeout up to its jiffies; see [`Receiver::wait_until_ns`]).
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
        if crate::time::monotonic_ns() >= until_ns {
            return;
        }
        doorbell::sleep_on(&self.listener, None, Some(until_ns));
    }
    /// Answers pending connection handshakes, then sleeps until a producer signals, `bell`
    /// rings, or `until_ns` (none: no deadline), as [`Receiver::wait_until_ns`] does: for a
    /// thread that other threads must be able to wake ([`Doorbell`]).
    pub fn sleep_until(&self, bell: Option<&Doorbell>, until_ns: Option<u64>) -> Woken {
        self.port.answer();
        doorbell::sleep_on(&self.listener, bell, until_ns)
    }

    /// Answers pending connection handshakes, then takes the oldest queued message, if any
    /// (never waits).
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
    /// [`Receiver::try_recv`] with the message's origin. The pid comes from iceoryx2's
    /// registry of the service's publishers (each port's node records the process that
    /// created it), looked up once per publisher port.
    pub fn try_recv_from(&self) -> Result<Option<(T, Origin)>, BusError> {
        self.port.answer();
        match self.port.subscriber.receive() {
            Ok(Some(s)) => {
                let id = s.header().publisher_id();
                let pid = *self
                    .pids
                    .borrow_mut()
                    .entry(id)
                    .or_insert_with(|| (self.pid_of)(id));
                Ok(Some((
                    *s.payload(),
                    Origin {
                        port: id.value(),
                        pid,
                    },
                )))
            }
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

/// Lossless producers: a message sent while no consumer is connected would go to nobody,
/// uncounted (a consumer that crashed and is restarting, a bridge being restarted), so a send
/// first waits for one, as long as a full consumer would hold it (`block_timeout_ms`); past
/// that the message is sent anyway (it stays in the service's history for a consumer that
/// comes later) and counted undelivered.
pub(super) fn await_consumer(
    lossless: Option<Duration>,
    undelivered: &AtomicU64,
    consumers: impl Fn() -> usize,
    wait: impl FnOnce(Duration) -> Result<(), BusError>,
) {
    if let Some(timeout) = lossless {
        if consumers() == 0 && wait(timeout).is_err() {
            undelivered.fetch_add(1, Ordering::Relaxed);
        }
    }
}
