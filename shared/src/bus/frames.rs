//! Frame services: `[u8]` pixels with a [`FrameHeader`] user header, loaned at the exact size
//! and written in place by the producer, read in place by the consumer (no copy on the bus).

use super::handshake::{ConnectAck, ProducerLink, RecvPort};
use super::*;

impl Bus {
    /// The recording side channel of frame service `data`: always safe overflow, whatever the
    /// delivery mode, because its reader (a recorder) must never hold the pipeline up. In
    /// lossless mode the frame services themselves cannot overflow (safe overflow is a
    /// property of a service, so every subscriber of `frames` is waited for); this is why a
    /// recorder reads copies on a service of its own instead.
    fn recording_service(
        &self,
        data: &str,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
        BusError,
    > {
        let service = ServiceNames::recording(data);
        let sname = ServiceName::new(&service).map_err(err("service name", &service))?;
        self.node
            .service_builder(&sname)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .max_publishers(limits::FRAME_PUBLISHERS)
            .max_subscribers(limits::RECORDING_SUBSCRIBERS)
            .subscriber_max_buffer_size(limits::RECORDING_BUFFER)
            .subscriber_max_borrowed_samples(limits::FRAME_BORROWED)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(err("recording service", &service))
    }

    /// The producer side of `data`'s recording channel, for [`FrameSender::attach_recording`].
    pub fn recording_tap(&self, data: &str, max_bytes: usize) -> Result<RecordingTap, BusError> {
        let svc = self.recording_service(data)?;
        let service = ServiceNames::recording(data);
        // Before the publisher, so that no recorder's acknowledgement can be missed.
        let link = self.producer_link(&service)?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(max_bytes)
            .max_loaned_samples(1)
            .create()
            .map_err(err("publisher", &service))?;
        Ok(RecordingTap {
            publisher,
            link,
            svc,
            service,
            known_subscribers: Cell::new(0),
        })
    }

    /// A reader of `data`'s recording channel (a recorder). It may fall behind: the oldest
    /// frames are overwritten, which the reader sees as gaps in the frame ids.
    pub fn recording_receiver(&self, data: &str) -> Result<FrameReceiver, BusError> {
        let svc = self.recording_service(data)?;
        let service = ServiceNames::recording(data);
        // The listener before the subscriber, as `Bus::receiver` does (why: there).
        let listener = self.listener(&service)?;
        let subscriber = svc
            .subscriber_builder()
            .create()
            .map_err(err("subscriber", &service))?;
        let port = Rc::new(RecvPort {
            subscriber,
            ack: ConnectAck::new(self.notifier(&ServiceNames::connected(&service))?),
            publishers: Box::new(move || svc.dynamic_config().number_of_publishers()),
        });
        self.own_receivers.register(&port);
        Ok(FrameReceiver {
            port,
            listener,
            service,
        })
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
                    Default::default(),
                ));
        }
        let link = self.producer_link(service)?;
        let publisher = builder.create().map_err(err("publisher", service))?;
        Ok(FrameSender {
            tap: None,
            publisher,
            link,
            max_bytes,
            undelivered,
            lossless: (self.mode == DeliveryMode::Lossless).then_some(self.block_timeout),
            svc,
        })
    }

    /// Consumer of frame service `service`, read in place from shared memory.
    pub fn frame_receiver(&self, service: &str) -> Result<FrameReceiver, BusError> {
        let svc = self.frame_service(service)?;
        // The listener before the subscriber, as `Bus::receiver` does (why: there).
        let listener = self.listener(service)?;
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
            listener,
            service: service.to_string(),
        })
    }
}

/// Publishes frames; see the module docs for the write-in-place protocol.
pub struct FrameSender {
    /// Copies each frame to a recorder while one is subscribed.
    tap: Option<RecordingTap>,
    publisher: Publisher<Ipc, [u8], FrameHeader>,
    link: ProducerLink,
    max_bytes: usize,
    undelivered: Arc<AtomicU64>,
    /// Lossless: how long a send waits for a consumer when there is none.
    lossless: Option<Duration>,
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

    /// Consumers connected to this frame service now (iceoryx2's subscriber count).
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
        self.send_with_counted(len, fill).map(|_| ())
    }

    /// [`FrameSender::send_with`], returning how many consumers took the frame (0: none was
    /// connected, or each stayed full past the bounded wait): a bridge acknowledges a frame to
    /// the other host only when its local consumer has it.
    pub fn send_with_counted(
        &self,
        len: usize,
        fill: impl FnOnce(&mut FrameHeader, &mut [u8]),
    ) -> Result<usize, BusError> {
        if len > self.max_bytes {
            return Err(BusError::FrameTooLarge {
                requested: len,
                max: self.max_bytes,
            });
        }
        super::messages::await_consumer(
            self.lossless,
            &self.undelivered,
            || self.svc.dynamic_config().number_of_subscribers(),
            |t| self.wait_for_consumers(1, t),
        );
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
        if let Some(tap) = &self.tap {
            tap.copy(sample.user_header(), sample.payload());
        }
        let n = sample.send().map_err(err("send", &self.link.service))?;
        self.link.notify()?;
        Ok(n)
    }

    /// Messages a consumer did not take within the bounded wait.
    pub fn undelivered(&self) -> u64 {
        self.undelivered.load(Ordering::Relaxed)
    }

    /// From now on every frame is also copied to `tap` while a recorder is subscribed.
    pub fn attach_recording(&mut self, tap: RecordingTap) {
        self.tap = Some(tap);
    }
}

/// The producer side of a recording side channel (see [`Bus::recording_tap`]).
///
/// **This is a copy, on purpose**: one memcpy of the frame into the recording service's own
/// sample, and only while somebody is subscribed (otherwise it costs one read of the service's
/// subscriber count). The frame path itself stays zero-copy: a reader of the recording channel
/// can fall behind, be stopped or die without the pipeline waiting for it, which a subscriber
/// of the frame service itself could not in lossless mode. BENCHMARKS.md states the cost.
pub struct RecordingTap {
    publisher: Publisher<Ipc, [u8], FrameHeader>,
    link: ProducerLink,
    svc: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
    service: String,
    /// Recorders this tap has completed the connection handshake with.
    known_subscribers: Cell<usize>,
}

/// The longest a stage waits, once per new recorder, for it to connect: the recorder answers
/// within its own wake-up, so this bounds only a recorder that is itself stuck.
const RECORDER_CONNECT_WAIT: Duration = Duration::from_millis(250);

impl RecordingTap {
    /// True while at least one recorder is subscribed (only then does [`RecordingTap::copy`] copy).
    pub fn subscribed(&self) -> bool {
        self.svc.dynamic_config().number_of_subscribers() > 0
    }

    /// Copies one frame to the recorder, if one is subscribed. Best effort: a failure is
    /// logged at debug level and never reaches the frame path.
    ///
    /// The first frame after a recorder subscribed first completes the connection handshake
    /// with it (`ProducerLink::handshake`, bounded by `RECORDER_CONNECT_WAIT`): until the
    /// recorder has connected, what the tap sends can be dropped silently, and on a loaded
    /// machine the first frames of a recording went missing that way, uncounted.
    pub fn copy(&self, header: &FrameHeader, pixels: &[u8]) {
        let subscribers = self.svc.dynamic_config().number_of_subscribers();
        if subscribers == 0 {
            self.known_subscribers.set(0);
            return;
        }
        if subscribers > self.known_subscribers.get() {
            if let Err(e) = self.link.handshake(
                &self.publisher,
                subscribers,
                || self.svc.dynamic_config().number_of_subscribers(),
                RECORDER_CONNECT_WAIT,
            ) {
                tracing::debug!(
                    service = %self.service,
                    error = %e,
                    "recording tap handshake failed"
                );
            }
            self.known_subscribers.set(subscribers);
        }
        let sent = self
            .publisher
            .loan_slice_uninit(pixels.len())
            .map_err(|e| format!("{e:?}"))
            .and_then(|mut sample| {
                *sample.user_header_mut() = *header;
                let sample = sample.write_from_slice(pixels);
                sample.send().map(|_| ()).map_err(|e| format!("{e:?}"))
            });
        match sent {
            Ok(()) => {
                let _ = self.link.notify();
            }
            Err(e) => {
                tracing::debug!(service = %self.service, error = %e, "recording copy not sent")
            }
        }
    }
}

/// A received frame, read in place from shared memory.
pub type FrameSample = Sample<Ipc, [u8], FrameHeader>;

type FramePort = RecvPort<Subscriber<Ipc, [u8], FrameHeader>>;

/// Consumer of a frame service or a recording channel: sleeps on the service's event and reads
/// frames in place.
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

    /// [`Receiver::sleep_until`] for frames: until a producer signals, `bell` rings, or
    /// `until_ns` (none: no deadline).
    pub fn sleep_until(&self, bell: Option<&Doorbell>, until_ns: Option<u64>) -> Woken {
        self.port.answer();
        doorbell::sleep_on(&self.listener, bell, until_ns)
    }

    /// Answers pending connection handshakes, then takes the oldest queued frame, if any (never
    /// waits). The frame stays borrowed from shared memory while its [`FrameSample`] lives.
    pub fn try_recv(&self) -> Result<Option<FrameSample>, BusError> {
        self.port.answer();
        self.port
            .subscriber
            .receive()
            .map_err(err("receive", &self.service))
    }
}
