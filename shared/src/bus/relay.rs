//! Cross-host requests handed to this host's bridge (`x2c/<p>/relay/<kind>`, see
//! [`ServiceNames::relay`]): a command of this host sends the request over its own bus, and the
//! bridge forwards it on its authenticated session to the stage's host. The command therefore
//! needs no network session of its own (and links no Zenoh).
//!
//! Each request gets two answers: [`RELAY_TAKEN`] the moment the bridge's relay thread has it,
//! and [`RELAY_DONE`] with the far end's own response (or why there is none). A command that
//! hears nothing within its take deadline (500 ms for an e-stop) knows at once that the request
//! went nowhere: no bridge, or a bridge that is stuck.
//!
//! Doorbells: a client rings `<service>/requested` after sending (the bridge's relay thread
//! sleeps on it); the server rings `<service>/answered` after each answer, like the other
//! request-response services (`rpc`).
//!
//! Resends: iceoryx2 drops a request that reaches a server before the server has connected
//! to the client (it has nowhere to answer), so a client sends its request again every
//! [`RESEND`] until the bridge says it has it; every copy carries the request's id, and the
//! bridge acts on each id once (a copy is answered "taken" and dropped).

use crate::msg::{RelayAnswer, RelayRequest, RELAY_DONE, RELAY_TAKEN};

use super::*;

/// How often a client sends its request again until the bridge has it.
pub const RESEND: Duration = Duration::from_millis(10);
/// Ids a bridge's relay thread remembers, to act on each once.
const SEEN_IDS: usize = 256;

/// A new request id: this process and a counter (unique on the host while pids are).
pub fn relay_id() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    (u64::from(std::process::id()) << 32) | (NEXT.fetch_add(1, Ordering::Relaxed) & 0xffff_ffff)
}

/// Requests one client may have in flight on a relay service.
pub const RELAY_IN_FLIGHT: usize = 128;
/// Commands that may wait on one relay service at once.
pub const RELAY_CLIENTS: usize = 32;

type RelayFactory<Req, Ans> =
    iceoryx2::service::port_factory::request_response::PortFactory<Ipc, Req, (), Ans, ()>;

/// How a relayed request ended, seen from the command.
#[derive(Debug, Clone, Copy)]
pub enum RelayOutcome<A> {
    /// No bridge took it within the take deadline: nothing was sent anywhere.
    NotTaken,
    /// The bridge took it, but no final answer came within the answer deadline.
    NoAnswer,
    /// The bridge's final answer.
    Done(A),
}

impl Bus {
    /// A relay's doorbells: every waiting client listens on `answered` (up to
    /// [`RELAY_CLIENTS`] at once), every client rings `requested`.
    fn relay_doorbell(
        &self,
        name: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, BusError> {
        let sname = ServiceName::new(name).map_err(err("service name", name))?;
        self.node
            .service_builder(&sname)
            .event()
            .max_notifiers(RELAY_CLIENTS + 1)
            .max_listeners(RELAY_CLIENTS + 1)
            .max_nodes(RELAY_CLIENTS + 8)
            .open_or_create()
            .map_err(err("event service", name))
    }

    fn relay_notifier(&self, name: &str) -> Result<Notifier<Ipc>, BusError> {
        self.relay_doorbell(name)?
            .notifier_builder()
            .create()
            .map_err(err("notifier", name))
    }

    fn relay_listener(&self, name: &str) -> Result<Listener<Ipc>, BusError> {
        self.relay_doorbell(name)?
            .listener_builder()
            .create()
            .map_err(err("listener", name))
    }

    fn relay_service<Req, Ans>(&self, kind: RelayKind) -> Result<RelayFactory<Req, Ans>, BusError>
    where
        Req: ZeroCopySend + std::fmt::Debug + Copy + 'static,
        Ans: ZeroCopySend + std::fmt::Debug + Copy + 'static,
    {
        let name = self.names.relay(kind);
        let sname = ServiceName::new(&name).map_err(err("service name", &name))?;
        self.node
            .service_builder(&sname)
            .request_response::<Req, Ans>()
            .max_servers(1)
            .max_clients(RELAY_CLIENTS)
            .max_nodes(RELAY_CLIENTS + 8)
            .max_active_requests_per_client(RELAY_IN_FLIGHT)
            .max_response_buffer_size(2)
            .open_or_create()
            .map_err(err("relay service", &name))
    }

    /// The bridge's side of one relay service.
    pub fn relay_server<Req, Ans>(&self, kind: RelayKind) -> Result<RelayServer<Req, Ans>, BusError>
    where
        Req: ZeroCopySend + std::fmt::Debug + Copy + 'static,
        Ans: ZeroCopySend + std::fmt::Debug + Copy + 'static,
    {
        let name = self.names.relay(kind);
        let svc = self.relay_service::<Req, Ans>(kind)?;
        let server = svc
            .server_builder()
            .create()
            .map_err(err("server", &name))?;
        let answered = self.relay_notifier(&ServiceNames::answered(&name))?;
        let _ = answered.notify();
        Ok(RelayServer {
            server,
            answered,
            requested: self.relay_listener(&ServiceNames::requested(&name))?,
            name,
            seen: RefCell::new(std::collections::VecDeque::with_capacity(SEEN_IDS)),
            _svc: svc,
        })
    }

    /// Hands `req` to this host's bridge: `take` bounds how long until the bridge has it,
    /// `answer` how long after that until its final answer.
    pub fn relay_request<Req, Ans>(
        &self,
        kind: RelayKind,
        req: Req,
        take: Duration,
        answer: Duration,
    ) -> Result<RelayOutcome<Ans>, BusError>
    where
        Req: ZeroCopySend + std::fmt::Debug + Copy + RelayRequest + 'static,
        Ans: ZeroCopySend + std::fmt::Debug + Copy + RelayAnswer + 'static,
    {
        let name = self.names.relay(kind);
        let svc = self.relay_service::<Req, Ans>(kind)?;
        let client = svc
            .client_builder()
            .create()
            .map_err(err("client", &name))?;
        // Before the server check: a server that starts after it still rings this listener.
        let answered = self.relay_listener(&ServiceNames::answered(&name))?;
        let requested = self.relay_notifier(&ServiceNames::requested(&name))?;
        let take_deadline = Instant::now() + take;
        let wait_until = |until: Instant| {
            let left = until.saturating_duration_since(Instant::now());
            if !left.is_zero() {
                let _ = answered.timed_wait(|_| {}, left);
            }
        };
        while svc.dynamic_config().number_of_servers() == 0 {
            if Instant::now() >= take_deadline {
                return Ok(RelayOutcome::NotTaken);
            }
            wait_until(take_deadline);
        }
        let mut pending = Vec::new();
        let mut deadline = take_deadline;
        let mut resend_at = Instant::now();
        let mut taken = false;
        loop {
            if !taken && Instant::now() >= resend_at && pending.len() < RELAY_IN_FLIGHT {
                pending.push(client.send_copy(req).map_err(err("request", &name))?);
                let _ = requested.notify();
                resend_at = Instant::now() + RESEND;
            }
            for p in &pending {
                while let Some(r) = p.receive().map_err(err("response", &name))? {
                    let a = *r.payload();
                    match a.phase() {
                        RELAY_DONE => return Ok(RelayOutcome::Done(a)),
                        RELAY_TAKEN if !taken => {
                            taken = true;
                            deadline = Instant::now() + answer;
                        }
                        _ => {}
                    }
                }
            }
            if Instant::now() >= deadline {
                return Ok(if taken {
                    RelayOutcome::NoAnswer
                } else {
                    RelayOutcome::NotTaken
                });
            }
            wait_until(if taken {
                deadline
            } else {
                resend_at.min(deadline)
            });
        }
    }
}

/// The bridge's side of a relay service.
pub struct RelayServer<Req, Ans>
where
    Req: ZeroCopySend + std::fmt::Debug + Copy + 'static,
    Ans: ZeroCopySend + std::fmt::Debug + Copy + 'static,
{
    server: iceoryx2::port::server::Server<Ipc, Req, (), Ans, ()>,
    answered: Notifier<Ipc>,
    requested: Listener<Ipc>,
    name: String,
    /// Ids already taken: a resent copy is answered "taken" and dropped.
    seen: RefCell<std::collections::VecDeque<u64>>,
    _svc: RelayFactory<Req, Ans>,
}

/// A relayed request the bridge has taken (and answered [`RELAY_TAKEN`]) and not yet finished.
pub struct RelayTicket<Req, Ans>
where
    Req: ZeroCopySend + std::fmt::Debug + Copy + 'static,
    Ans: ZeroCopySend + std::fmt::Debug + Copy + 'static,
{
    active: iceoryx2::active_request::ActiveRequest<Ipc, Req, (), Ans, ()>,
}

impl<Req, Ans> RelayTicket<Req, Ans>
where
    Req: ZeroCopySend + std::fmt::Debug + Copy + 'static,
    Ans: ZeroCopySend + std::fmt::Debug + Copy + 'static,
{
    pub fn request(&self) -> &Req {
        self.active.payload()
    }
}

impl<Req, Ans> RelayServer<Req, Ans>
where
    Req: ZeroCopySend + std::fmt::Debug + Copy + RelayRequest + 'static,
    Ans: ZeroCopySend + std::fmt::Debug + Copy + RelayAnswer + 'static,
{
    /// Takes one new request, answering [`RELAY_TAKEN`] at once (copies of a request already
    /// taken are answered so too, and dropped).
    pub fn take(&self) -> Result<Option<RelayTicket<Req, Ans>>, BusError> {
        loop {
            let Some(active) = self
                .server
                .receive()
                .map_err(err("relay receive", &self.name))?
            else {
                return Ok(None);
            };
            let _ = active.send_copy(Ans::taken());
            let _ = self.answered.notify();
            let id = active.payload().id();
            let mut seen = self.seen.borrow_mut();
            if seen.contains(&id) {
                continue;
            }
            if seen.len() == SEEN_IDS {
                seen.pop_front();
            }
            seen.push_back(id);
            return Ok(Some(RelayTicket { active }));
        }
    }

    /// Sends the final answer (a client that has given up is not an error).
    pub fn finish(&self, ticket: RelayTicket<Req, Ans>, answer: Ans) {
        let _ = ticket.active.send_copy(answer);
        let _ = self.answered.notify();
    }

    /// Sleeps until a client rings or `timeout` passes.
    pub fn wait(&self, timeout: Duration) {
        let _ = self.requested.timed_wait(|_| {}, timeout);
    }
}
