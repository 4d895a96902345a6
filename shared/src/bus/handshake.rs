//! The connection handshake between a producer and its consumers (see [`ProducerLink`]).

use super::*;

impl Bus {
    /// A producer's wake-up and handshake ports. Made before the publisher, so that no
    /// consumer's acknowledgement of that publisher can be missed.
    pub(super) fn producer_link(&self, service: &str) -> Result<ProducerLink, BusError> {
        Ok(ProducerLink {
            acks: self.listener(&ServiceNames::connected(service))?,
            notifier: self.notifier(service)?,
            own: self.own_receivers.clone(),
            service: service.to_string(),
        })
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
    pub(super) fn handshake<P: UpdateConnections>(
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
    pub(super) fn notify(&self) -> Result<(), BusError> {
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(err("notify", &self.service))
    }
}

/// A producer's side of the handshake (see [`ProducerLink::handshake`]): the wake-up it sends
/// on the data event (also its "hello"), the listener its consumers acknowledge on, and its
/// process's own receivers.
pub(super) struct ProducerLink {
    pub(super) notifier: Notifier<Ipc>,
    pub(super) acks: Listener<Ipc>,
    pub(super) own: Rc<OwnReceivers>,
    pub(super) service: String,
}

/// The connection handshake, consumer side: whenever the number of producers grew, connect to
/// them at once and acknowledge (see [`ProducerLink::handshake`]).
pub(super) struct ConnectAck {
    pub(super) ack: Notifier<Ipc>,
    pub(super) known_publishers: Cell<usize>,
}

impl ConnectAck {
    pub(super) fn new(ack: Notifier<Ipc>) -> ConnectAck {
        ConnectAck {
            ack,
            known_publishers: Cell::new(0),
        }
    }

    pub(super) fn check<S: UpdateConnections>(&self, publishers: usize, subscriber: &S) {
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
pub(super) struct RecvPort<S> {
    pub(super) subscriber: S,
    pub(super) ack: ConnectAck,
    pub(super) publishers: Box<dyn Fn() -> usize>,
}

impl<S: UpdateConnections> RecvPort<S> {
    pub(super) fn answer(&self) {
        self.ack.check((self.publishers)(), &self.subscriber);
    }
}

/// Anything that can answer a producer's handshake.
pub(super) trait AnswerHandshake {
    fn answer(&self);
}

impl<S: UpdateConnections> AnswerHandshake for RecvPort<S> {
    fn answer(&self) {
        RecvPort::answer(self)
    }
}

/// The receivers a [`Bus`] made (weakly held: a dropped receiver drops out).
#[derive(Default)]
pub(super) struct OwnReceivers {
    pub(super) ports: RefCell<Vec<Weak<dyn AnswerHandshake>>>,
}

impl OwnReceivers {
    pub(super) fn register<P: AnswerHandshake + 'static>(&self, port: &Rc<P>) {
        let rc: Rc<dyn AnswerHandshake> = port.clone();
        let mut ports = self.ports.borrow_mut();
        ports.retain(|w| w.strong_count() > 0);
        ports.push(Rc::downgrade(&rc));
    }

    pub(super) fn answer_all(&self) {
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
