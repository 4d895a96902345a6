//! The `[hosts]` rules over a whole config: which stage runs where, which host this process
//! is, and the checks [`PipelineConfig::parse`] runs. The host-level types (an entry, an
//! endpoint, a host name's rule) are in [`crate::hosts`], which knows nothing of the config.

use std::path::Path;

use super::{ConfigError, PipelineConfig};
use crate::hosts::{parse_endpoint, validate_host_name, Endpoint, HostError};
use crate::msg::Stage;

/// Line (1-based) of `key = ...` in `[section]`, else of the `[section]` header itself.
fn line_of(text: &str, section: &str, key: &str) -> Option<usize> {
    let mut current = String::new();
    let mut header = None;
    for (i, l) in text.lines().enumerate() {
        let t = l.trim();
        if t.starts_with('[') && t.ends_with(']') {
            current = t.trim_matches(|c| c == '[' || c == ']').trim().to_string();
            if current == section {
                header = Some(i + 1);
            }
            continue;
        }
        if current == section
            && t.split_once('=')
                .is_some_and(|(k, _)| k.trim().trim_matches('"') == key)
        {
            return Some(i + 1);
        }
    }
    header
}

fn at(text: &str, section: &str, key: &str) -> String {
    match line_of(text, section, key) {
        Some(n) => format!("line {n}, key `{section}.{key}`"),
        None => format!("key `{section}.{key}`"),
    }
}

impl PipelineConfig {
    /// The host a stage runs on (`None` on a single-host set).
    pub fn host_of(&self, stage: Stage) -> Option<&str> {
        match stage {
            Stage::Capture => self.capture.host.as_deref(),
            Stage::Warp => self.warp.host.as_deref(),
            Stage::Regress => self.regress.host.as_deref(),
            Stage::Actuate => self.actuate.host.as_deref(),
        }
    }

    /// True when the config has a `[hosts]` table.
    pub fn is_multi_host(&self) -> bool {
        !self.hosts.is_empty()
    }

    /// The stages on `host`, in data-flow order.
    pub fn stages_on(&self, host: &str) -> Vec<Stage> {
        Stage::ALL
            .into_iter()
            .filter(|&s| self.host_of(s) == Some(host))
            .collect()
    }

    /// The host names, sorted.
    pub fn host_names(&self) -> Vec<&str> {
        self.hosts.keys().map(String::as_str).collect()
    }

    /// Checks that `host` (e.g. `x2c up --host`) fits this config: none on a single-host set,
    /// one of `[hosts]` on a multi-host one. Most callers want [`PipelineConfig::load_on`],
    /// which names the file too.
    pub fn check_host(&self, host: Option<&str>) -> Result<(), HostError> {
        let names = || self.host_names().into_iter().map(str::to_string).collect();
        match (self.is_multi_host(), host) {
            (false, None) => Ok(()),
            (false, Some(h)) => Err(HostError::NotMultiHost(h.to_string())),
            (true, None) => Err(HostError::Unnamed(names())),
            (true, Some(h)) if self.hosts.contains_key(h) => Ok(()),
            (true, Some(h)) => Err(HostError::Unknown {
                host: h.to_string(),
                hosts: names(),
            }),
        }
    }

    /// [`PipelineConfig::load`], then [`PipelineConfig::check_host`]: the one way a command
    /// reads a config together with `--host`, so a bad host is a [`ConfigError`] (exit 78)
    /// from every command alike.
    pub fn load_on(path: &Path, host: Option<&str>) -> Result<PipelineConfig, ConfigError> {
        let cfg = PipelineConfig::load(path)?;
        cfg.check_host(host).map_err(|source| ConfigError::Host {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(cfg)
    }

    /// The checked endpoint `host` listens on.
    pub fn endpoint_of(&self, host: &str) -> Option<Endpoint> {
        self.hosts
            .get(host)
            .and_then(|h| parse_endpoint(&h.zenoh).ok())
    }

    /// The checked endpoint other hosts connect to for `host` (`reach`, else `zenoh`).
    pub fn reach_of(&self, host: &str) -> Option<Endpoint> {
        let h = self.hosts.get(host)?;
        parse_endpoint(h.reach.as_deref().unwrap_or(&h.zenoh)).ok()
    }

    /// The checked endpoint `host` listens on for frames (`frames`), if it has one.
    pub fn frames_endpoint_of(&self, host: &str) -> Option<Endpoint> {
        parse_endpoint(self.hosts.get(host)?.frames.as_deref()?).ok()
    }

    /// The priority of `host`'s frames lane (`frames_priority`, checked when the config is
    /// read, else [`crate::hosts::FRAMES_PRIORITY_DEFAULT`]).
    pub fn frames_priority_of(&self, host: &str) -> crate::hosts::FramesPriority {
        self.hosts
            .get(host)
            .and_then(|h| h.frames_priority.as_ref())
            .and_then(|p| p.check().ok())
            .unwrap_or(crate::hosts::FRAMES_PRIORITY_DEFAULT)
    }

    /// The checked endpoint other hosts connect to for `host`'s frames (`frames_reach`, else
    /// `frames`).
    pub fn frames_reach_of(&self, host: &str) -> Option<Endpoint> {
        let h = self.hosts.get(host)?;
        parse_endpoint(h.frames_reach.as_deref().or(h.frames.as_deref())?).ok()
    }

    /// The hosts that frames cross between (capture -> warp, warp -> regress on different
    /// hosts), each pair once, sorted.
    pub fn frame_pairs(&self) -> Vec<(String, String)> {
        let mut pairs: Vec<(String, String)> =
            [(Stage::Capture, Stage::Warp), (Stage::Warp, Stage::Regress)]
                .into_iter()
                .filter_map(|(from, to)| {
                    let (a, b) = (self.host_of(from)?, self.host_of(to)?);
                    (a != b).then(|| (a.min(b).to_string(), a.max(b).to_string()))
                })
                .collect();
        pairs.sort();
        pairs.dedup();
        pairs
    }

    /// The hosts `host` exchanges frames with, sorted.
    pub fn frame_peers_of(&self, host: &str) -> Vec<String> {
        self.frame_pairs()
            .into_iter()
            .filter_map(|(a, b)| {
                if a == host {
                    Some(b)
                } else if b == host {
                    Some(a)
                } else {
                    None
                }
            })
            .collect()
    }
}

/// The `[hosts]` rules, run by [`PipelineConfig::parse`]; errors name the line and the key.
pub(crate) fn validate(cfg: &PipelineConfig, text: &str) -> Result<(), String> {
    let section = |s: Stage| s.as_str();
    if cfg.hosts.is_empty() {
        for st in Stage::ALL {
            if let Some(h) = cfg.host_of(st) {
                return Err(format!(
                    "{}: host {h:?} is named but the config has no [hosts] table",
                    at(text, section(st), "host")
                ));
            }
        }
        return Ok(());
    }
    let mut seen = std::collections::HashMap::new();
    let mut transport = None;
    for (name, entry) in &cfg.hosts {
        let sec = format!("hosts.{name}");
        validate_host_name(name).map_err(|e| format!("{}: {e}", at(text, &sec, "zenoh")))?;
        let ep = parse_endpoint(&entry.zenoh)
            .map_err(|e| format!("{}: {e}", at(text, &sec, "zenoh")))?;
        if *transport.get_or_insert(ep.tls) != ep.tls {
            return Err(format!(
                "{}: every host of a set uses the same transport (all `tcp/` on loopback, or all `tls/`)",
                at(text, &sec, "zenoh")
            ));
        }
        if entry.router.is_some() {
            return Err(format!(
                "{}: routers are not supported: a router relays every host's traffic under one identity, so the access control could no longer tell which host may do what; connect the hosts directly (`reach` for a port forward)",
                at(text, &sec, "router")
            ));
        }
        for m in &entry.monitors {
            validate_host_name(m)
                .map_err(|e| format!("{}: monitor: {e}", at(text, &sec, "monitors")))?;
            if cfg.hosts.contains_key(m) {
                return Err(format!(
                    "{}: monitor {m:?} has the name of a host: a monitor only reads, and an identity has one set of rights",
                    at(text, &sec, "monitors")
                ));
            }
        }
        let frame_peers = cfg.frame_peers_of(name);
        let frames = match &entry.frames {
            Some(f) => Some(
                parse_endpoint(f).map_err(|e| format!("{}: {e}", at(text, &sec, "frames")))?,
            ),
            None if frame_peers.is_empty() => None,
            None => {
                return Err(format!(
                    "{}: frames cross between this host and {}, so it needs `frames` = \"{}/<address>:<port>\", a second port for frames alone (a control vector must never wait in a socket behind a frame)",
                    at(text, &sec, "frames"),
                    frame_peers.join(", "),
                    if ep.tls { "tls" } else { "tcp" }
                ))
            }
        };
        for (key, v) in [
            ("reach", &entry.reach),
            ("frames", &entry.frames),
            ("frames_reach", &entry.frames_reach),
        ] {
            if let Some(r) = v {
                let other =
                    parse_endpoint(r).map_err(|e| format!("{}: {e}", at(text, &sec, key)))?;
                if other.tls != ep.tls {
                    return Err(format!(
                        "{}: {r:?} and `zenoh` = {:?} must use the same transport",
                        at(text, &sec, key),
                        entry.zenoh
                    ));
                }
            }
        }
        if ep.tls {
            for (key, v) in [
                ("tls_ca", &entry.tls_ca),
                ("tls_cert", &entry.tls_cert),
                ("tls_key", &entry.tls_key),
            ] {
                if v.is_none() {
                    return Err(format!(
                        "{}: a tls endpoint needs `{key}` (mutual TLS: the lab's CA, this host's certificate and key)",
                        at(text, &sec, key)
                    ));
                }
            }
        }
        if let Some(p) = &entry.frames_priority {
            if let Err(why) = p.check() {
                return Err(format!("{}: {why}", at(text, &sec, "frames_priority")));
            }
        }
        if entry.frames_reach.is_some() && entry.frames.is_none() {
            return Err(format!(
                "{}: `frames_reach` without `frames`",
                at(text, &sec, "frames_reach")
            ));
        }
        for (key, ep) in std::iter::once(("zenoh", ep)).chain(frames.map(|f| ("frames", f))) {
            if let Some((other, other_key)) = seen.insert((ep.host.clone(), ep.port), (name, key)) {
                return Err(format!(
                    "{}: endpoint {ep} is also host `{other}`'s `{other_key}`",
                    at(text, &sec, key),
                ));
            }
        }
    }
    for st in Stage::ALL {
        match cfg.host_of(st) {
            None => {
                return Err(format!(
                    "{}: every stage names its host when [hosts] is present ({})",
                    at(text, section(st), "host"),
                    cfg.host_names().join(", ")
                ))
            }
            Some(h) if !cfg.hosts.contains_key(h) => {
                return Err(format!(
                    "{}: no host {h:?} in [hosts] ({})",
                    at(text, section(st), "host"),
                    cfg.host_names().join(", ")
                ))
            }
            Some(_) => {}
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    const TWO: &str = include_str!("../../data/configs/two-hosts-h2.toml");

    fn parse(text: &str) -> Result<PipelineConfig, String> {
        PipelineConfig::parse(text, Path::new("/cfg/h2.toml")).map_err(|e| e.to_string())
    }

    #[test]
    fn two_hosts_parse_and_place_the_stages() {
        let cfg = parse(TWO).expect("valid");
        assert_eq!(cfg.host_names(), vec!["robot", "vision"]);
        assert_eq!(
            cfg.stages_on("vision"),
            vec![Stage::Capture, Stage::Warp, Stage::Regress]
        );
        assert_eq!(cfg.stages_on("robot"), vec![Stage::Actuate]);
        assert_eq!(cfg.endpoint_of("robot").expect("ep").port, 17448);
        assert!(cfg
            .check_host(None)
            .unwrap_err()
            .to_string()
            .contains("robot, vision"));
        assert!(cfg.check_host(Some("robot")).is_ok());
        assert!(cfg
            .check_host(Some("gpu"))
            .unwrap_err()
            .to_string()
            .contains("no such host"));
    }

    #[test]
    fn a_stage_without_host_an_unknown_host_and_bad_endpoints_are_refused_with_line_and_key() {
        let no_host = TWO.replace("host = \"robot\"\n", "");
        let e = parse(&no_host).unwrap_err();
        assert!(
            e.contains("/cfg/h2.toml") && e.contains("key `actuate.host`"),
            "{e}"
        );
        assert!(e.contains("line 24"), "the [actuate] header: {e}");

        let unknown = TWO.replace("host = \"robot\"", "host = \"gpu\"");
        let e = parse(&unknown).unwrap_err();
        assert!(
            e.contains("line 25, key `actuate.host`") && e.contains("\"gpu\""),
            "{e}"
        );

        let bad = TWO.replace("tcp/127.0.0.1:17448", "tcp/127.0.0.1");
        let e = parse(&bad).unwrap_err();
        assert!(
            e.contains("line 10, key `hosts.robot.zenoh`") && e.contains("port"),
            "{e}"
        );

        let lan = TWO.replace("tcp/127.0.0.1:17448", "tcp/192.168.1.20:17448");
        let e = parse(&lan).unwrap_err();
        assert!(e.contains("loopback only"), "{e}");

        let tls = TWO.replace("tcp/127.0.0.1:17448", "tls/robot.lab:17448");
        let e = parse(&tls).unwrap_err();
        assert!(e.contains("tls_ca"), "{e}");

        let same = TWO.replace("17448", "17447");
        assert!(parse(&same).unwrap_err().contains("also host"));

        let routed = TWO.replace(
            "zenoh = \"tcp/127.0.0.1:17448\"",
            "zenoh = \"tcp/127.0.0.1:17448\"\nrouter = \"tcp/127.0.0.1:7447\"",
        );
        let e = parse(&routed).unwrap_err();
        assert!(
            e.contains("line 11, key `hosts.robot.router`") && e.contains("one identity"),
            "{e}"
        );

        let impostor = TWO.replace(
            "zenoh = \"tcp/127.0.0.1:17448\"",
            "zenoh = \"tcp/127.0.0.1:17448\"\nmonitors = [\"vision\"]",
        );
        let e = parse(&impostor).unwrap_err();
        assert!(
            e.contains("key `hosts.robot.monitors`") && e.contains("name of a host"),
            "{e}"
        );

        let mixed = TWO.replace(
            "\"tcp/127.0.0.1:17448\"",
            "\"tls/127.0.0.1:17448\"\ntls_ca = \"ca.pem\"\ntls_cert = \"r.pem\"\ntls_key = \"r.key\"",
        );
        let e = parse(&mixed).unwrap_err();
        assert!(e.contains("same transport"), "{e}");

        let stray = r#"
[pipeline]
name = "h1"
mode = "lossless"
[capture]
source = "synthetic"
fps = 30
host = "vision"
"#;
        let e = parse(stray).unwrap_err();
        assert!(
            e.contains("line 8, key `capture.host`") && e.contains("no [hosts]"),
            "{e}"
        );
    }

    #[test]
    fn hosts_that_frames_cross_between_need_a_frames_endpoint_of_their_own() {
        // Warp moves to the robot: capture -> warp and warp -> regress cross.
        let split = TWO.replace("[warp]\nhost = \"vision\"", "[warp]\nhost = \"robot\"");
        let e = parse(&split).expect_err("frames cross without a frames endpoint");
        assert!(
            e.contains("line 9, key `hosts.robot.frames`")
                && e.contains("frames cross between this host and vision"),
            "{e}"
        );
        let with = |vision: &str, robot: &str| {
            split
                .replace(
                    "zenoh = \"tcp/127.0.0.1:17447\"",
                    &format!("zenoh = \"tcp/127.0.0.1:17447\"\nframes = \"{vision}\""),
                )
                .replace(
                    "zenoh = \"tcp/127.0.0.1:17448\"",
                    &format!("zenoh = \"tcp/127.0.0.1:17448\"\nframes = \"{robot}\""),
                )
        };
        let cfg = parse(&with("tcp/127.0.0.1:17457", "tcp/127.0.0.1:17458")).expect("valid");
        assert_eq!(
            cfg.frame_pairs(),
            vec![("robot".to_string(), "vision".to_string())]
        );
        assert_eq!(cfg.frame_peers_of("vision"), vec!["robot".to_string()]);
        assert_eq!(cfg.frames_endpoint_of("robot").expect("frames").port, 17458);
        assert_eq!(cfg.frames_reach_of("vision").expect("frames").port, 17457);
        assert_eq!(cfg.endpoint_of("robot").expect("zenoh").port, 17448);

        // A frames port that is another endpoint of the set, its own host's or another's.
        let e = parse(&with("tcp/127.0.0.1:17448", "tcp/127.0.0.1:17458")).unwrap_err();
        assert!(e.contains("key `hosts.") && e.contains("also host"), "{e}");
        let e = parse(&with("tcp/127.0.0.1:17447", "tcp/127.0.0.1:17458")).unwrap_err();
        assert!(e.contains("also host `vision`'s `zenoh`"), "{e}");
        // Its transport is the set's, and the loopback rule holds for it too.
        let e = parse(&with("tls/127.0.0.1:17457", "tcp/127.0.0.1:17458")).unwrap_err();
        assert!(e.contains("same transport"), "{e}");
        let e = parse(&with("tcp/10.0.0.2:17457", "tcp/127.0.0.1:17458")).unwrap_err();
        assert!(
            e.contains("key `hosts.vision.frames`") && e.contains("loopback only"),
            "{e}"
        );

        let e = parse(&TWO.replace(
            "zenoh = \"tcp/127.0.0.1:17448\"",
            "zenoh = \"tcp/127.0.0.1:17448\"\nframes_reach = \"tcp/127.0.0.1:17459\"",
        ))
        .unwrap_err();
        assert!(
            e.contains("key `hosts.robot.frames_reach`") && e.contains("without `frames`"),
            "{e}"
        );

        // The frames lane's priority: SCHED_IDLE unless set; "idle" or a nice value 0 to 19
        // (never a raise).
        use crate::hosts::FramesPriority;
        assert_eq!(
            parse(TWO).expect("valid").frames_priority_of("robot"),
            FramesPriority::Idle
        );
        let set = |v: &str| {
            parse(&TWO.replace(
                "zenoh = \"tcp/127.0.0.1:17448\"",
                &format!("zenoh = \"tcp/127.0.0.1:17448\"\nframes_priority = {v}"),
            ))
        };
        for (v, p) in [
            ("\"idle\"", FramesPriority::Idle),
            ("0", FramesPriority::Nice(0)),
            ("19", FramesPriority::Nice(19)),
        ] {
            assert_eq!(set(v).expect("valid").frames_priority_of("robot"), p, "{v}");
        }
        for bad in ["-1", "20", "\"realtime\"", "\"Idle\""] {
            let e = set(bad).unwrap_err();
            assert!(
                e.contains("key `hosts.robot.frames_priority`")
                    && e.contains("is not one")
                    && e.contains("only lower"),
                "{bad}: {e}"
            );
        }
        // A value of another type is refused by the parser, naming the key and what it takes.
        for bad in ["1.5", "[19]"] {
            let e = set(bad).unwrap_err();
            assert!(
                e.contains("frames_priority") && e.contains("\"idle\" or a nice value"),
                "{bad}: {e}"
            );
        }

        // Where no frames cross, none is needed (the shipped two-host set), and one is allowed.
        assert!(parse(TWO).expect("valid").frame_pairs().is_empty());
        let spare = TWO.replace(
            "zenoh = \"tcp/127.0.0.1:17448\"",
            "zenoh = \"tcp/127.0.0.1:17448\"\nframes = \"tcp/127.0.0.1:17458\"",
        );
        assert!(parse(&spare).expect("valid").frame_pairs().is_empty());
    }

    #[test]
    fn endpoints() {
        assert!(parse_endpoint("tcp/[::1]:7447").is_ok());
        assert!(parse_endpoint("tcp/localhost:7447").is_ok());
        assert!(parse_endpoint("udp/127.0.0.1:7447").is_err());
        assert!(parse_endpoint("tcp/127.0.0.1:0").is_err());
        let ep = parse_endpoint("tls/10.0.0.2:7447").expect("tls anywhere");
        assert_eq!(ep.to_string(), "tls/10.0.0.2:7447");
    }
}
