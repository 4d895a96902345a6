//! Request/response: each stage's control channel (drain, resume, handover) and the
//! supervisor's swap channel.
//!
//! iceoryx2's request-response has no wake-up of its own, so each service has a doorbell
//! (`<service>/answered`, an event service): a server rings it after every answer and once
//! when it starts; a client opens its listener before it looks for a server or sends, and
//! sleeps on it (a file descriptor) up to its deadline. Events coalesce and other clients'
//! answers ring it too, so a client always checks for its own response after a wake-up.

use super::*;

impl Bus {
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
            .max_clients(8)
            .open_or_create()
            .map_err(err("control service", &name))
    }

    /// The stage side of its control channel.
    pub fn control_server(&self, stage: Stage) -> Result<ControlServer, BusError> {
        let name = self.names.control(stage);
        let svc = self.control_service(stage)?;
        let server = svc
            .server_builder()
            .create()
            .map_err(err("server", &name))?;
        let answered = self.notifier(&ServiceNames::answered(&name))?;
        let _ = answered.notify();
        Ok(ControlServer {
            server,
            answered,
            service: name,
            host: crate::msg::fixed_str(self.host().unwrap_or_default()),
            _svc: svc,
        })
    }

    /// Sends one request to a stage and waits up to `timeout` for its answer.
    pub fn control_request(
        &self,
        stage: Stage,
        req: ControlRequest,
        timeout: Duration,
    ) -> Result<Option<ControlResponse>, BusError> {
        self.control_client(stage)?.request(req, timeout)
    }

    /// A client of a stage's control channel, for a caller that asks often (a bridge's
    /// e-stop thread): making the ports once saves their cost on every request.
    pub fn control_client(&self, stage: Stage) -> Result<ControlClient, BusError> {
        let name = self.names.control(stage);
        let svc = self.control_service(stage)?;
        let client = svc
            .client_builder()
            .create()
            .map_err(err("client", &name))?;
        // A stage answers its control channel between messages; it sleeps on its input's event,
        // so poke that event to have it look now rather than at its next frame or timeout.
        let poke = match self.names.input_of(stage) {
            Some(input) => Some(self.notifier(&input)?),
            None => None,
        };
        Ok(ControlClient {
            answered: self.listener(&ServiceNames::answered(&name))?,
            client,
            poke,
            name,
            _svc: svc,
        })
    }
}

/// A client of one stage's control channel (see [`Bus::control_client`]).
pub struct ControlClient {
    client: iceoryx2::port::client::Client<Ipc, ControlRequest, (), ControlResponse, ()>,
    answered: Listener<Ipc>,
    poke: Option<Notifier<Ipc>>,
    name: String,
    _svc: iceoryx2::service::port_factory::request_response::PortFactory<
        Ipc,
        ControlRequest,
        (),
        ControlResponse,
        (),
    >,
}

impl ControlClient {
    /// Sends one request and waits up to `timeout` for the stage's answer.
    pub fn request(
        &self,
        req: ControlRequest,
        timeout: Duration,
    ) -> Result<Option<ControlResponse>, BusError> {
        let name = &self.name;
        let deadline = Instant::now() + timeout;
        // The server connects lazily too: resend until it has seen us or time runs out
        // (every request kind is idempotent).
        while Instant::now() < deadline {
            let pending = self.client.send_copy(req).map_err(err("request", name))?;
            if let Some(p) = &self.poke {
                let _ = p.notify();
            }
            let round = (Instant::now() + Duration::from_millis(25)).min(deadline);
            loop {
                while let Some(resp) = pending.receive().map_err(err("response", name))? {
                    let r = *resp.payload();
                    // With two servers (a swap in progress) only the addressed one counts.
                    if req.target_pid == 0 || r.pid == req.target_pid {
                        return Ok(Some(r));
                    }
                }
                let left = round.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    break;
                }
                let _ = self.answered.timed_wait(|_| {}, left);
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
        let name = self.names.supervisor();
        let svc = self.supervisor_service()?;
        let server = svc
            .server_builder()
            .create()
            .map_err(err("server", &name))?;
        let answered = self.notifier(&ServiceNames::answered(&name))?;
        let _ = answered.notify();
        Ok(SupervisorServer {
            server,
            answered: Rc::new(answered),
            service: name,
            _svc: svc,
        })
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
        // Before the server check: a server that starts after it still rings this listener.
        let answered = self.listener(&ServiceNames::answered(&name))?;
        let wait_until = |until: Instant| {
            let left = until.saturating_duration_since(Instant::now());
            if !left.is_zero() {
                let _ = answered.timed_wait(|_| {}, left);
            }
        };
        let connect_deadline = Instant::now() + Duration::from_secs(2);
        while svc.dynamic_config().number_of_servers() == 0 {
            if Instant::now() >= connect_deadline {
                return Ok(None);
            }
            wait_until(connect_deadline);
        }
        let pending = client.send_copy(req).map_err(err("request", &name))?;
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(resp) = pending.receive().map_err(err("response", &name))? {
                return Ok(Some(*resp.payload()));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            wait_until(deadline);
        }
    }
}

/// The supervisor side of the swap channel.
pub struct SupervisorServer {
    server: iceoryx2::port::server::Server<Ipc, SwapRequest, (), SwapResponse, ()>,
    /// Shared with the tickets: an answer given later rings it too.
    answered: Rc<Notifier<Ipc>>,
    /// The service's name, for errors.
    service: String,
    _svc: iceoryx2::service::port_factory::request_response::PortFactory<
        Ipc,
        SwapRequest,
        (),
        SwapResponse,
        (),
    >,
}

impl SupervisorServer {
    /// Takes one pending request, if any. The supervisor may answer it later (a swap runs
    /// across many turns of its event loop); a ticket dropped unanswered leaves the client to
    /// its own timeout.
    pub fn receive(&self) -> Result<Option<SwapTicket>, BusError> {
        match self.server.receive() {
            Ok(active) => Ok(active.map(|active| SwapTicket {
                active,
                answered: self.answered.clone(),
            })),
            Err(e) => Err(err("supervisor receive", &self.service)(e)),
        }
    }
}

/// A swap request the supervisor has taken and not yet answered.
pub struct SwapTicket {
    active: iceoryx2::active_request::ActiveRequest<Ipc, SwapRequest, (), SwapResponse, ()>,
    answered: Rc<Notifier<Ipc>>,
}

impl SwapTicket {
    /// The swap request as `x2c swap` sent it.
    pub fn request(&self) -> &SwapRequest {
        self.active.payload()
    }

    /// Sends the answer (a client that has already given up is not an error).
    pub fn answer(self, resp: SwapResponse) {
        let _ = self.active.send_copy(resp);
        let _ = self.answered.notify();
    }
}

/// The stage side of the control channel.
pub struct ControlServer {
    server: iceoryx2::port::server::Server<Ipc, ControlRequest, (), ControlResponse, ()>,
    answered: Notifier<Ipc>,
    /// The service's name, for errors.
    service: String,
    /// This stage's host (all zero on a single-host set): requests for another host's
    /// stages are refused.
    host: [u8; crate::msg::HOST_LEN],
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
        while let Some(active) = self
            .server
            .receive()
            .map_err(err("control receive", &self.service))?
        {
            let req = active.payload();
            let resp = if req.target_host[0] != 0 && req.target_host != self.host {
                // Meant for a stage of another host (a relay gone wrong): refuse without
                // acting, whatever the pid says.
                tracing::warn!(
                    target_host = %crate::msg::read_fixed_str(&req.target_host),
                    host = %crate::msg::read_fixed_str(&self.host),
                    "refused a control request meant for another host"
                );
                ControlResponse {
                    ok: 0,
                    state: 0,
                    pid: std::process::id(),
                    _reserved: 0,
                    last_seq: 0,
                }
            } else {
                handle(req)
            };
            let _ = active.send_copy(resp);
            let _ = self.answered.notify();
        }
        Ok(())
    }
}
