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
//! Waking the bridge: a command is a new process, and measured here the notification of a
//! fresh iceoryx2 notifier often did not wake the bridge's listener (the request then waited
//! for the listener's timeout), and making the client's ports and doorbells took 15-45 ms of
//! an e-stop's budget on a loaded machine. So the bridge's relay thread sleeps on a Unix
//! datagram socket of its own in the host's runtime directory (`relay-<kind>.sock`, mode
//! 0600: only this user's processes can ring it), which a command rings after sending; and a
//! command looks for its answers every millisecond instead of sleeping on a listener.
//!
//! Resends: iceoryx2 drops a request that reaches a server before the server has connected
//! to the client (it has nowhere to answer), so a client sends its request again every
//! [`RESEND`] until the bridge says it has it; every copy carries the request's id, and the
//! bridge acts on each id once (a copy is answered "taken" and dropped).

use crate::msg::{RelayAnswer, RelayRequest, RELAY_DONE, RELAY_TAKEN};

use super::*;

/// How often a client looks for its answers.
const POLL: Duration = Duration::from_millis(1);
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
pub const RELAY_IN_FLIGHT: usize = 64;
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
    /// Where this host's relay thread of `kind` is rung.
    fn relay_bell(&self, kind: RelayKind) -> std::path::PathBuf {
        crate::config::runtime_dir(&domain(self.names.pipeline(), self.host()))
            .join(format!("relay-{}.sock", kind.as_str()))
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
        let bell = Bell::bind(&self.relay_bell(kind)).map_err(|e| BusError::Service {
            what: "relay doorbell",
            service: name.clone(),
            detail: e.to_string(),
        })?;
        Ok(RelayServer {
            server,
            bell,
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
        let bell = self.relay_bell(kind);
        // Nonblocking: a stopped bridge's full socket must never hold a command (an e-stop
        // says "NOT delivered" instead).
        let ring = std::os::unix::net::UnixDatagram::unbound()
            .ok()
            .filter(|r| r.set_nonblocking(true).is_ok());
        let take_deadline = Instant::now() + take;
        while svc.dynamic_config().number_of_servers() == 0 {
            if Instant::now() >= take_deadline {
                return Ok(RelayOutcome::NotTaken);
            }
            std::thread::sleep(POLL);
        }
        let mut pending = Vec::new();
        let mut poll = POLL;
        let mut deadline = take_deadline;
        let mut resend_at = Instant::now();
        let mut taken = false;
        loop {
            if !taken && Instant::now() >= resend_at && pending.len() < RELAY_IN_FLIGHT {
                pending.push(client.send_copy(req).map_err(err("request", &name))?);
                if let Some(r) = &ring {
                    let _ = r.send_to(b"!", &bell);
                }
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
            // Polling for at most an answer's time: cheaper than making a listener. Every 1 ms
            // until the bridge has the request, then backing off to 8 ms (a calibrate may wait
            // seconds; an e-stop's answer comes within tens of milliseconds).
            std::thread::sleep(if taken { poll } else { POLL });
            if taken {
                poll = (poll * 2).min(POLL * 8);
            }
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
    bell: Bell,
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
    /// The request as the command sent it.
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
    }

    /// Sleeps until a client rings or `timeout` passes.
    pub fn wait(&self, timeout: Duration) {
        self.bell.wait(timeout);
    }

    /// Rings this server's doorbell from any thread (the bridge's stop wakes the relay with
    /// it). A ring that cannot go because the socket is full finds rings already pending there,
    /// which wake the relay as well.
    pub fn waker(&self) -> impl Fn() + Send + 'static {
        self.bell.ringer()
    }
}

/// A relay thread's doorbell: a nonblocking Unix datagram socket, bound at a path only this
/// user may write to (see the module docs).
struct Bell {
    sock: std::os::unix::net::UnixDatagram,
    /// The socket file and its inode: removed on drop if it is still this bell's (a bridge
    /// started after this one has bound its own).
    path: std::path::PathBuf,
    ino: u64,
}

impl Bell {
    fn bind(path: &std::path::Path) -> std::io::Result<Bell> {
        use std::os::unix::fs::{MetadataExt, PermissionsExt};
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
            // The directory first: the socket is bound with the umask's mode and set to 0600
            // only after, so only a directory nobody else may enter keeps that moment closed.
            std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))?;
        }
        // A bridge that died left its socket file: this host has one bridge per set.
        let _ = std::fs::remove_file(path);
        let sock = std::os::unix::net::UnixDatagram::bind(path)?;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))?;
        sock.set_nonblocking(true)?;
        let ino = std::fs::symlink_metadata(path)?.ino();
        Ok(Bell {
            sock,
            path: path.to_path_buf(),
            ino,
        })
    }

    /// Rings this bell (from any thread), as a command does.
    fn ringer(&self) -> impl Fn() + Send + 'static {
        let path = self.path.clone();
        move || {
            if let Ok(ring) = std::os::unix::net::UnixDatagram::unbound() {
                let _ = ring.set_nonblocking(true);
                let _ = ring.send_to(&[0], &path);
            }
        }
    }

    /// Whether a ring is waiting (never sleeps).
    #[cfg(test)]
    fn rung(&self) -> bool {
        use std::os::fd::AsRawFd;
        let mut pfd = libc::pollfd {
            fd: self.sock.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: as in `wait`, with no timeout.
        unsafe { libc::poll(&mut pfd, 1, 0) > 0 }
    }

    /// Sleeps until rung or `timeout` passes, then takes every ring.
    fn wait(&self, timeout: Duration) {
        use std::os::fd::AsRawFd;
        let mut pfd = libc::pollfd {
            fd: self.sock.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd of a socket this struct owns, for the duration of the call.
        let r = unsafe { libc::poll(&mut pfd, 1, ms) };
        if r > 0 {
            let mut b = [0u8; 16];
            while self.sock.recv(&mut b).is_ok() {}
        }
    }
}

impl Drop for Bell {
    fn drop(&mut self) {
        use std::os::unix::fs::MetadataExt;
        if std::fs::symlink_metadata(&self.path).is_ok_and(|m| m.ino() == self.ino) {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_waker_from_another_thread_rings_the_relays_doorbell() {
        let dir = std::env::temp_dir().join(format!("x2c-bell-test-{}", std::process::id()));
        let bell = Bell::bind(&dir.join("relay-estop.sock")).expect("bell");
        assert!(!bell.rung());
        let ring = bell.ringer();
        std::thread::spawn(ring).join().expect("ringer");
        assert!(
            bell.rung(),
            "the ring is waiting: the relay's poll returns at once"
        );
        bell.wait(Duration::ZERO);
        assert!(!bell.rung(), "wait takes every ring");
        drop(bell);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
