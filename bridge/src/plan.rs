//! What crosses hosts: from the config, the streams whose producer and consumer sit on
//! different hosts, seen from one host (what it sends, what it receives).

use x2c_shared::bus::ServiceNames;
use x2c_shared::config::{DeliveryMode, PipelineConfig};
use x2c_shared::msg::Stage;

/// Largest warped frame: the LivePortrait engine's 512x512 RGB output (passthrough sends the
/// capture size, which may be larger).
const WARPED_MIN_BYTES: usize = 512 * 512 * 3;

/// How a data stream's messages look and are delivered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Payload {
    /// `FrameHeader` bytes, then the pixels; at most `max_bytes` of pixels.
    Frames { max_bytes: usize },
    /// `ControlMsg` bytes.
    Controls,
    /// `GroundTruthMsg` bytes (advisory: never back-pressures).
    Truth,
}

/// How a stream crosses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Lossless mode: sequence numbers and a credit window between the two bridges; the
    /// producer feels the remote consumer's back-pressure.
    Credited,
    /// Realtime mode: the newest message wins, every older one not sent is counted.
    Newest,
    /// Advisory (ground truth): in order, never waited for; what does not fit is counted.
    Fifo,
}

/// Which of its bridge's two Zenoh sessions a data stream crosses on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    /// The host's `zenoh` endpoint: control vectors, ground truth, and everything that is not
    /// a data stream (credits of these, reports, clocks, requests, e-stops).
    Control,
    /// The host's `frames` endpoint: frames and their credits, on connections of their own,
    /// so that a vector never waits in a socket behind a frame's bytes.
    Frames,
}

/// One data service that crosses hosts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DataStream {
    /// The iceoryx2 service name, also its Zenoh key (`x2c/<pipeline>/controls`).
    pub service: String,
    pub from: String,
    pub to: String,
    pub payload: Payload,
    pub delivery: Delivery,
}

impl DataStream {
    /// The session it crosses on: frames on the frames lane, the rest on the control one.
    pub fn lane(&self) -> Lane {
        match self.payload {
            Payload::Frames { .. } => Lane::Frames,
            Payload::Controls | Payload::Truth => Lane::Control,
        }
    }
}

/// What the monitoring side of a set reads, from the host that writes it to every other host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Report {
    /// A stage's telemetry (latest only).
    Stage(Stage),
    /// The actuator's command telemetry (latest only).
    Actuator,
    /// A bridge's telemetry (latest only).
    Bridge,
    /// The regress stage's thumbnail for the monitor's image view (latest only).
    Preview,
    /// The actuator's per-tick command stream: every tick, in order (the twin, recorders).
    Ticks,
    /// A supervisor's event log: every event, in order, delivered on this host under
    /// [`ServiceNames::events_of`] its host, never into this host's own log.
    Events,
}

impl Report {
    /// Every message counts (in order, drops counted) rather than only the newest.
    pub fn every_message(self) -> bool {
        matches!(self, Report::Ticks | Report::Events)
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReportStream {
    pub report: Report,
    /// Its Zenoh key, and its service name on the receiving hosts (`x2c/<p>/telemetry/warp`,
    /// `x2c/<p>/@vision/events`).
    pub service: String,
    /// The host it describes (and comes from).
    pub from: String,
}

/// Everything one host's bridge carries.
#[derive(Debug, Clone)]
pub struct Plan {
    pub pipeline: String,
    pub host: String,
    pub peers: Vec<String>,
    /// The hosts it exchanges frames with (over its frames lane, [`Lane::Frames`]); empty
    /// where no frames cross to or from it, and then it has no frames session.
    pub frame_peers: Vec<String>,
    /// Where each stage runs.
    pub stage_hosts: Vec<(Stage, String)>,
    pub data_out: Vec<DataStream>,
    pub data_in: Vec<DataStream>,
    pub reports_out: Vec<ReportStream>,
    pub reports_in: Vec<ReportStream>,
}

/// The data streams that cross hosts, split into those `host` sends and those it receives.
fn data_streams(cfg: &PipelineConfig, host: &str) -> (Vec<DataStream>, Vec<DataStream>) {
    let names = ServiceNames::new(&cfg.pipeline.name);
    let place = |s: Stage| cfg.host_of(s).unwrap_or_default().to_string();
    let c = &cfg.capture;
    let frame_bytes = c.width as usize * c.height as usize * 3;
    let flowing = if cfg.pipeline.mode == DeliveryMode::Lossless {
        Delivery::Credited
    } else {
        Delivery::Newest
    };
    let all = [
        (
            names.frames(),
            Stage::Capture,
            Stage::Warp,
            Payload::Frames {
                max_bytes: frame_bytes,
            },
            flowing,
        ),
        (
            names.warped(),
            Stage::Warp,
            Stage::Regress,
            Payload::Frames {
                max_bytes: frame_bytes.max(WARPED_MIN_BYTES),
            },
            flowing,
        ),
        (
            names.controls(),
            Stage::Regress,
            Stage::Actuate,
            Payload::Controls,
            flowing,
        ),
        (
            names.truth(),
            Stage::Capture,
            Stage::Actuate,
            Payload::Truth,
            Delivery::Fifo,
        ),
    ];
    let mut data_out = Vec::new();
    let mut data_in = Vec::new();
    for (service, p, q, payload, delivery) in all {
        let (from, to) = (place(p), place(q));
        if from == to {
            continue;
        }
        let s = DataStream {
            service,
            from: from.clone(),
            to: to.clone(),
            payload,
            delivery,
        };
        if from == host {
            data_out.push(s);
        } else if to == host {
            data_in.push(s);
        }
    }
    (data_out, data_in)
}

/// Every report of the set, split into those `host` writes and those it reads from others.
fn report_streams(cfg: &PipelineConfig, host: &str) -> (Vec<ReportStream>, Vec<ReportStream>) {
    let names = ServiceNames::new(&cfg.pipeline.name);
    let place = |s: Stage| cfg.host_of(s).unwrap_or_default().to_string();
    let mut reports_out = Vec::new();
    let mut reports_in = Vec::new();
    let mut report = |r: Report, service: String, from: String| {
        let s = ReportStream {
            report: r,
            service,
            from: from.clone(),
        };
        if from == host {
            reports_out.push(s);
        } else {
            reports_in.push(s);
        }
    };
    for st in Stage::ALL {
        report(Report::Stage(st), names.telemetry(st), place(st));
    }
    report(
        Report::Actuator,
        names.actuator_telemetry(),
        place(Stage::Actuate),
    );
    report(Report::Ticks, names.ticks(), place(Stage::Actuate));
    report(Report::Preview, names.preview(), place(Stage::Regress));
    for h in cfg.host_names() {
        report(Report::Bridge, names.bridge_telemetry(h), h.to_string());
        report(Report::Events, names.events_of(h), h.to_string());
    }
    (reports_out, reports_in)
}

impl Plan {
    /// What `host`'s bridge carries for the set `cfg`: every data stream whose ends are on two
    /// hosts (out if it is produced here, in if consumed here) and every report (out from the
    /// host that writes it, in everywhere else).
    pub fn new(cfg: &PipelineConfig, host: &str) -> Plan {
        let place = |s: Stage| cfg.host_of(s).unwrap_or_default().to_string();
        let (data_out, data_in) = data_streams(cfg, host);
        let (reports_out, reports_in) = report_streams(cfg, host);
        let peers: Vec<String> = cfg
            .host_names()
            .into_iter()
            .filter(|h| *h != host)
            .map(str::to_string)
            .collect();
        Plan {
            pipeline: cfg.pipeline.name.clone(),
            host: host.to_string(),
            peers,
            frame_peers: cfg.frame_peers_of(host),
            stage_hosts: Stage::ALL.iter().map(|&s| (s, place(s))).collect(),
            data_out,
            data_in,
            reports_out,
            reports_in,
        }
    }

    /// The part one lane's process carries ([`crate::lane`]): the bridge keeps the control
    /// lane's data streams and every report; its frames process the frame streams, with the
    /// frame peers for its only peers.
    pub fn for_lane(mut self, lane: Lane) -> Plan {
        self.data_out.retain(|s| s.lane() == lane);
        self.data_in.retain(|s| s.lane() == lane);
        if lane == Lane::Frames {
            self.peers = self.frame_peers.clone();
            self.reports_out.clear();
            self.reports_in.clear();
        }
        self
    }

    /// The pipeline's names (every key of the plan comes from them).
    pub fn names(&self) -> ServiceNames {
        ServiceNames::new(&self.pipeline)
    }

    /// Where the receiving host's bridge grants credit for a stream.
    pub fn credit_key(&self, s: &DataStream) -> String {
        self.names().credit(&s.to, &s.service)
    }

    /// A host's clock, answered by its bridge.
    pub fn clock_key(&self, host: &str) -> String {
        self.names().clock(host)
    }

    /// The host a stage runs on.
    pub fn host_of(&self, stage: Stage) -> Option<&str> {
        self.stage_hosts
            .iter()
            .find(|(s, _)| *s == stage)
            .map(|(_, h)| h.as_str())
    }

    /// This host's stages, in data-flow order.
    pub fn stages_here(&self) -> Vec<Stage> {
        self.stage_hosts
            .iter()
            .filter(|(_, h)| *h == self.host)
            .map(|(s, _)| *s)
            .collect()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::path::Path;

    pub(crate) const TWO: &str = include_str!("../../shared/data/configs/two-hosts-h2.toml");

    /// [`TWO`] with warp on the robot: frames cross both ways, so each host has a `frames`
    /// endpoint (vision 17457, robot 17458).
    pub(crate) fn split() -> String {
        TWO.replace("[warp]\nhost = \"vision\"", "[warp]\nhost = \"robot\"")
            .replace(
                "zenoh = \"tcp/127.0.0.1:17447\"",
                "zenoh = \"tcp/127.0.0.1:17447\"\nframes = \"tcp/127.0.0.1:17457\"",
            )
            .replace(
                "zenoh = \"tcp/127.0.0.1:17448\"",
                "zenoh = \"tcp/127.0.0.1:17448\"\nframes = \"tcp/127.0.0.1:17458\"",
            )
    }

    #[test]
    fn the_vision_host_sends_controls_and_truth_and_receives_the_actuators_reports() {
        let cfg = PipelineConfig::parse(TWO, Path::new("/t/h2.toml")).expect("config");
        let v = Plan::new(&cfg, "vision");
        let out: Vec<&str> = v.data_out.iter().map(|s| s.service.as_str()).collect();
        assert_eq!(out, vec!["x2c/h2/controls", "x2c/h2/truth"]);
        assert!(v.data_in.is_empty());
        assert_eq!(v.peers, vec!["robot"]);
        assert_eq!(
            v.credit_key(&v.data_out[0]),
            "x2c/h2/@robot/credit/controls"
        );
        let r = Plan::new(&cfg, "robot");
        assert_eq!(r.data_in.len(), 2);
        assert_eq!(r.data_in[0].delivery, Delivery::Credited);
        assert_eq!(r.data_in[1].delivery, Delivery::Fifo);
        let from_robot: Vec<&str> = r.reports_out.iter().map(|s| s.service.as_str()).collect();
        assert_eq!(
            from_robot,
            vec![
                "x2c/h2/telemetry/actuate",
                "x2c/h2/telemetry/commands",
                "x2c/h2/ticks",
                "x2c/h2/@robot/telemetry/bridge",
                "x2c/h2/@robot/events"
            ]
        );
        let to_robot: Vec<&str> = r.reports_in.iter().map(|s| s.service.as_str()).collect();
        assert_eq!(
            to_robot,
            vec![
                "x2c/h2/telemetry/capture",
                "x2c/h2/telemetry/warp",
                "x2c/h2/telemetry/regress",
                "x2c/h2/preview",
                "x2c/h2/@vision/telemetry/bridge",
                "x2c/h2/@vision/events"
            ],
            "3 stages, the preview, the vision bridge and its supervisor's events"
        );
        // No echo: nothing a host receives is among what it sends.
        for h in [&v, &r] {
            for i in &h.reports_in {
                assert!(h.reports_out.iter().all(|o| o.service != i.service));
            }
        }
    }

    #[test]
    fn frames_cross_when_warp_sits_on_another_host() {
        let cfg = PipelineConfig::parse(&split(), Path::new("/t/h2.toml")).expect("config");
        let v = Plan::new(&cfg, "vision");
        let out: Vec<&str> = v.data_out.iter().map(|s| s.service.as_str()).collect();
        assert_eq!(
            out,
            vec!["x2c/h2/frames", "x2c/h2/controls", "x2c/h2/truth"]
        );
        assert_eq!(v.data_in[0].service, "x2c/h2/warped");
        assert!(
            matches!(v.data_out[0].payload, Payload::Frames { max_bytes } if max_bytes == 512 * 512 * 3)
        );
        // Frames on their own lane, the rest on the control one; each host knows its frame peer.
        let lanes: Vec<Lane> = v.data_out.iter().map(DataStream::lane).collect();
        assert_eq!(lanes, vec![Lane::Frames, Lane::Control, Lane::Control]);
        assert_eq!(v.data_in[0].lane(), Lane::Frames);
        assert_eq!(v.frame_peers, vec!["robot".to_string()]);
        assert_eq!(
            Plan::new(&cfg, "robot").frame_peers,
            vec!["vision".to_string()]
        );
        // The shipped set: no frames cross, no frame peers.
        let two = PipelineConfig::parse(TWO, Path::new("/t/h2.toml")).expect("config");
        assert!(Plan::new(&two, "vision").frame_peers.is_empty());
    }
}
