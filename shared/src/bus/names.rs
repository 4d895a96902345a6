//! Service names and the iceoryx2 configuration of a pipeline.

use super::*;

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
    /// The actuator's per-tick command stream (`msg::TickMsg`).
    pub fn ticks(&self) -> String {
        self.topic("ticks")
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

/// The shared-memory domain of a pipeline on one host: the pipeline's name, plus `@<host>` on
/// a multi-host set. `@` cannot occur in pipeline or host names, so two hosts of one set run
/// on one machine (tests, demos) without seeing each other's objects, and no pipeline's
/// prefix is another host's.
pub fn domain(pipeline: &str, host: Option<&str>) -> String {
    match host {
        Some(h) => format!("{pipeline}@{h}"),
        None => pipeline.to_string(),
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

/// File-name prefix of every shared-memory object of a domain (see [`domain`]).
pub fn shm_prefix(domain: &str) -> String {
    format!("x2c_{domain}_")
}
