//! Service names and the iceoryx2 configuration of a pipeline.

use super::*;

/// Service names of one pipeline: `x2c/<pipeline>/<topic>`. The only place they are spelled.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    pipeline: String,
}

impl ServiceNames {
    /// The names of pipeline `pipeline` (a name [`crate::config::validate_pipeline_name`] accepts).
    pub fn new(pipeline: &str) -> ServiceNames {
        ServiceNames {
            pipeline: pipeline.to_string(),
        }
    }
    /// The pipeline these names belong to (the `<pipeline>` of `x2c/<pipeline>/...`).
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
    /// A stage's telemetry (`msg::Telemetry`): `x2c/<p>/telemetry/<stage>`.
    pub fn telemetry(&self, stage: Stage) -> String {
        self.topic(&format!("telemetry/{}", stage.as_str()))
    }
    /// A stage's control channel (request-response, `msg::ControlRequest`):
    /// `x2c/<p>/control/<stage>`.
    pub fn control(&self, stage: Stage) -> String {
        self.topic(&format!("control/{}", stage.as_str()))
    }
    /// What the actuator actually sends (for the monitor).
    pub fn actuator_telemetry(&self) -> String {
        self.topic("telemetry/commands")
    }
    /// The actuator's per-tick command stream (`msg::TickMsg`).
    pub fn ticks(&self) -> String {
        self.topic("ticks")
    }
    /// What each actuator tick took (`msg::ArrivalMsg`); only its recording copy exists
    /// (`recording(arrivals)`, `bus::MessageTap`).
    pub fn arrivals(&self) -> String {
        self.topic("arrivals")
    }
    /// The recording side channel of frame service `data` (`frames`, `warped`): a copy of each
    /// frame, written only while it has a subscriber.
    pub fn recording(data: &str) -> String {
        format!("{data}/rec")
    }
    /// Thumbnails for the monitor's image view (`msg::PreviewMsg`).
    pub fn preview(&self) -> String {
        self.topic("preview")
    }
    /// A bridge's telemetry (`msg::BridgeTelemetry`), one service per host.
    pub fn bridge_telemetry(&self, host: &str) -> String {
        self.topic(&format!("@{host}/telemetry/bridge"))
    }
    /// The supervisor's event log.
    pub fn events(&self) -> String {
        self.topic("events")
    }
    /// Another host's supervisor's event log, as its bridge delivers it on this host (and its
    /// Zenoh key): a separate service from this host's own, so a bridge never sends back what
    /// it received.
    pub fn events_of(&self, host: &str) -> String {
        self.topic(&format!("@{host}/events"))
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

    // Across hosts. A `@<host>` chunk is verbatim in Zenoh (no wildcard matches it), so these
    // keys can only be reached by naming the host: the access control lists them one by one.

    /// Where the bridge of `to` (the receiving host) grants credit for a data service that
    /// crosses to it: `x2c/<p>/@<to>/credit/<topic>`.
    pub fn credit(&self, to: &str, data_service: &str) -> String {
        let topic = data_service.rsplit('/').next().unwrap_or_default();
        self.topic(&format!("@{to}/credit/{topic}"))
    }
    /// A host's clock, answered by its bridge: `x2c/<p>/@<host>/clock`.
    pub fn clock(&self, host: &str) -> String {
        self.topic(&format!("@{host}/clock"))
    }
    /// A stage's control channel as another host reaches it through the stage host's bridge:
    /// `x2c/<p>/@<host>/control/<stage>`.
    pub fn remote_control(&self, host: &str, stage: Stage) -> String {
        self.topic(&format!("@{host}/control/{}", stage.as_str()))
    }
    /// A host's supervisor (swap requests) as another host reaches it:
    /// `x2c/<p>/@<host>/control/supervisor`.
    pub fn remote_supervisor(&self, host: &str) -> String {
        self.topic(&format!("@{host}/control/supervisor"))
    }
    /// The liveliness token of one run of a host's bridge (`epoch` in hex): present while that
    /// bridge's session to this one is up.
    pub fn alive(&self, host: &str, epoch: u64) -> String {
        self.topic(&format!("@{host}/alive/{epoch:016x}"))
    }
    /// Every liveliness token of a host's bridges (a wildcard inside the host's own keys).
    pub fn alive_any(&self, host: &str) -> String {
        self.topic(&format!("@{host}/alive/*"))
    }
    /// The epoch of an [`ServiceNames::alive`] key, if it is one of `host`'s.
    pub fn alive_epoch(&self, host: &str, key: &str) -> Option<u64> {
        let prefix = self.topic(&format!("@{host}/alive/"));
        u64::from_str_radix(key.strip_prefix(&prefix)?, 16).ok()
    }

    /// The request-response services by which a command of this host (`x2c estop`, `x2c swap
    /// --set`, the monitor's keys) hands a request for another host's stage to this host's
    /// bridge, which forwards it on its own session. E-stops have a service (and a thread in
    /// the bridge) of their own, so they never wait behind a calibrate or a swap.
    pub fn relay(&self, kind: RelayKind) -> String {
        self.topic(&format!("relay/{}", kind.as_str()))
    }

    /// The event service (wake-ups) that goes with data service `data_service`.
    pub fn event(data_service: &str) -> String {
        format!("{data_service}/event")
    }
    /// Event service a request-response server rings after each answer (and once when it
    /// starts), so a client sleeps on it instead of polling for the response.
    pub fn answered(rr_service: &str) -> String {
        format!("{rr_service}/answered")
    }
    /// Event service on which consumers acknowledge that they connected to a new producer.
    pub fn connected(data_service: &str) -> String {
        format!("{data_service}/connected")
    }
}

/// The queues of cross-host requests (see [`ServiceNames::relay`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RelayKind {
    /// E-stops only: never behind anything else.
    EStop,
    /// Reset and calibrate.
    Control,
    /// Swap requests for another host's supervisor.
    Swap,
}

impl RelayKind {
    /// The `<kind>` of the relay service `x2c/<p>/relay/<kind>` and of its doorbell
    /// `relay-<kind>.sock`.
    pub fn as_str(self) -> &'static str {
        match self {
            RelayKind::EStop => "estop",
            RelayKind::Control => "control",
            RelayKind::Swap => "swap",
        }
    }
}

/// iceoryx2 configuration of a pipeline's domain (see [`domain`]): its own file prefix under
/// /dev/shm, so that its shared memory can be accounted (`x2c status`) and cleaned without
/// touching other pipelines or other hosts.
pub fn iceoryx_config(domain: &str) -> Config {
    let mut cfg = Config::default();
    let prefix = shm_prefix(domain);
    cfg.global.prefix =
        FileName::new(prefix.as_bytes()).expect("validated pipeline names form valid file names");
    cfg
}

/// File-name prefix of every shared-memory object of a domain (see [`domain`]). Not enough
/// on its own to tell a domain's files: `x2c_a_` also begins pipeline `a_b`'s; use
/// [`is_shm_of`].
pub fn shm_prefix(domain: &str) -> String {
    format!("x2c_{domain}_")
}

/// Whether the `/dev/shm` file `name` belongs to `domain`: the prefix, then the 40 hex digits
/// iceoryx2 puts after it (a hash) and `_`. Why not the prefix alone: names may hold `_`, so
/// pipeline `a`'s prefix `x2c_a_` also begins `x2c_a_b_...` of pipeline `a_b`; a hash never
/// holds `_`, so the rest of `a_b`'s name (`b_...`) is not 40 hex digits and a `_`.
pub fn is_shm_of(name: &str, domain: &str) -> bool {
    let Some(rest) = name.strip_prefix(&shm_prefix(domain)) else {
        return false;
    };
    let b = rest.as_bytes();
    b.len() > 40 && b[..40].iter().all(u8::is_ascii_hexdigit) && b[40] == b'_'
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_domain_owns_its_files_and_not_a_longer_names() {
        let hash = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        let of_a = format!("x2c_a_{hash}_node.0_10_0.global_mgmt");
        let of_a_b = format!("x2c_a_b_{hash}_1029966371641171286646623047574.dynamic");
        assert!(is_shm_of(&of_a, "a"));
        assert!(!is_shm_of(&of_a_b, "a"), "pipeline a_b's file is not a's");
        assert!(is_shm_of(&of_a_b, "a_b"));
        assert!(!is_shm_of("x2c_a_short", "a"));
    }
}
