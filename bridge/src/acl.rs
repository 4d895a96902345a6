//! Zenoh access control, generated from the plan: each identity may do exactly what its
//! host's stages and bridge need, and nothing else (default deny).
//!
//! A host publishes what it sends (its data out, its reports, its grants for what it
//! receives), subscribes to what it receives, declares queryables only under its own
//! `@<host>/` keys (its clock, its stages' control channels, its supervisor) and queries only
//! its peers' ones; its liveliness tokens live under `@<host>/alive/`. A monitor may subscribe
//! to telemetry, the ticks and the event logs, and publish nothing. Every key comes from
//! `ServiceNames` through [`crate::plan::Plan`], so renaming a key renames the right too.
//!
//! Every node applies the same rules to every remote identity: `ingress` is what an identity
//! may send this node, `egress` what this node may send it. Zenoh's stable API shows neither a
//! reply's replier nor a sample's publisher, so these rules are also the origin check: every
//! key has exactly one identity that may put it or reply on it (a unit test holds that), so
//! what arrives on a key came from that identity.
//!
//! Who an identity is: on a `tls/` set its certificate's common name; on a loopback set the
//! user name it logged in with when it dialled this node, or - for a peer this node dials,
//! which logs in nowhere - the Zenoh id derived from that peer's password (`credentials`).

use std::collections::BTreeSet;

use anyhow::Result;

use x2c_shared::bus::ServiceNames;
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::Stage;

use crate::plan::{Plan, Report};
use crate::topology;

/// What one identity may do, by key.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Rights {
    pub publish: BTreeSet<String>,
    pub subscribe: BTreeSet<String>,
    /// Queryables it declares (and replies on).
    pub answer: BTreeSet<String>,
    /// Keys it queries.
    pub ask: BTreeSet<String>,
    /// Its liveliness tokens.
    pub tokens: BTreeSet<String>,
    /// Liveliness tokens it watches.
    pub watch: BTreeSet<String>,
}

/// The rights of `host`'s bridge (and of the `x2c-probe` that plays it in tests).
pub fn host_rights(cfg: &PipelineConfig, host: &str) -> Rights {
    let plan = Plan::new(cfg, host);
    let names = ServiceNames::new(&cfg.pipeline.name);
    let mut r = Rights::default();
    for s in &plan.data_out {
        r.publish.insert(s.service.clone());
        r.subscribe.insert(plan.credit_key(s));
    }
    for s in &plan.data_in {
        r.subscribe.insert(s.service.clone());
        r.publish.insert(plan.credit_key(s));
    }
    r.publish
        .extend(plan.reports_out.iter().map(|s| s.service.clone()));
    r.subscribe
        .extend(plan.reports_in.iter().map(|s| s.service.clone()));
    r.answer.extend(queryables_of(cfg, &names, host));
    for peer in &plan.peers {
        r.ask.extend(queryables_of(cfg, &names, peer));
        r.watch.insert(names.alive_any(peer));
    }
    r.tokens.insert(names.alive_any(host));
    r
}

/// The queryables a host's bridge declares: its clock, its stages' control channels and its
/// supervisor.
pub fn queryables_of(cfg: &PipelineConfig, names: &ServiceNames, host: &str) -> Vec<String> {
    let mut keys = vec![names.clock(host), names.remote_supervisor(host)];
    keys.extend(
        cfg.stages_on(host)
            .into_iter()
            .map(|st: Stage| names.remote_control(host, st)),
    );
    keys
}

/// A read-only monitor's rights: telemetry, the ticks and the event logs; never frames or the
/// preview (in passthrough mode both show the person's face).
pub fn monitor_rights(cfg: &PipelineConfig) -> Rights {
    let mut r = Rights::default();
    for h in cfg.host_names() {
        let plan = Plan::new(cfg, h);
        r.subscribe.extend(
            plan.reports_out
                .iter()
                .filter(|s| s.report != Report::Preview)
                .map(|s| s.service.clone()),
        );
    }
    r
}

/// How this node recognises an identity (see the module docs).
fn subjects_of(cfg: &PipelineConfig, me: &str, name: &str) -> Result<Vec<serde_json::Value>> {
    if topology::is_tls(cfg) {
        return Ok(vec![
            serde_json::json!({"id": name, "cert_common_names": [name]}),
        ]);
    }
    if topology::dials(me, name) {
        let login = crate::credentials::login(cfg, name)?;
        return Ok(vec![serde_json::json!({"id": name, "zids": [login.zid()]})]);
    }
    Ok(vec![serde_json::json!({"id": name, "usernames": [name]})])
}

/// The `access_control` section of host `me`'s Zenoh config.
pub fn access_control(cfg: &PipelineConfig, me: &str) -> Result<serde_json::Value> {
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    let mut add = |name: &str, r: &Rights| -> Result<()> {
        let mut ids = Vec::new();
        for (flow, msg, keys) in grants(r) {
            if keys.is_empty() {
                continue;
            }
            let id = format!("{name}-{flow}-{msg}");
            rules.push(serde_json::json!({
                "id": id,
                "messages": [msg],
                "flows": [flow],
                "permission": "allow",
                "key_exprs": keys.iter().collect::<Vec<_>>(),
            }));
            ids.push(id);
        }
        subjects.extend(subjects_of(cfg, me, name)?);
        policies.push(serde_json::json!({"rules": ids, "subjects": [name]}));
        Ok(())
    };
    for h in cfg.host_names().into_iter().filter(|h| *h != me) {
        add(h, &host_rights(cfg, h))?;
    }
    let m = monitor_rights(cfg);
    for name in topology::monitors(cfg) {
        add(&name, &m)?;
    }
    Ok(serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }))
}

/// (flow, message, keys) of one identity's rights, both directions.
fn grants(r: &Rights) -> Vec<(&'static str, &'static str, &BTreeSet<String>)> {
    vec![
        // What it may send this node.
        ("ingress", "put", &r.publish),
        ("ingress", "declare_subscriber", &r.subscribe),
        ("ingress", "declare_queryable", &r.answer),
        ("ingress", "reply", &r.answer),
        ("ingress", "query", &r.ask),
        ("ingress", "liveliness_token", &r.tokens),
        ("ingress", "declare_liveliness_subscriber", &r.watch),
        ("ingress", "liveliness_query", &r.watch),
        // What this node may send it: what it subscribed to, queries on its queryables,
        // replies to its queries, and this node's own declarations that concern it.
        ("egress", "put", &r.subscribe),
        ("egress", "declare_subscriber", &r.publish),
        ("egress", "query", &r.answer),
        ("egress", "declare_queryable", &r.ask),
        ("egress", "reply", &r.ask),
        ("egress", "liveliness_token", &r.watch),
        ("egress", "declare_liveliness_subscriber", &r.tokens),
        ("egress", "liveliness_query", &r.tokens),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(warp_on: &str) -> PipelineConfig {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir =
            std::env::temp_dir().join(format!("x2c-acl-{warp_on}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let base = if warp_on == "vision" {
            crate::plan::tests::TWO.to_string()
        } else {
            crate::plan::tests::split()
        };
        let text = base.replace(
            "zenoh = \"tcp/127.0.0.1:17448\"",
            "zenoh = \"tcp/127.0.0.1:17448\"\nmonitors = [\"lab-monitor\"]",
        );
        let mut c = PipelineConfig::parse(&text, &dir.join("h2.toml")).expect("config");
        c.source_path = Some(dir.join("h2.toml"));
        c
    }

    #[test]
    fn a_vision_host_may_not_speak_for_the_robot() {
        let c = cfg("robot");
        let v = host_rights(&c, "vision");
        for k in [
            "x2c/h2/ticks",
            "x2c/h2/telemetry/actuate",
            "x2c/h2/@robot/credit/frames",
            "x2c/h2/@robot/telemetry/bridge",
        ] {
            assert!(!v.publish.contains(k), "vision may publish {k}");
        }
        assert!(v.publish.contains("x2c/h2/frames"));
        assert!(v.publish.contains("x2c/h2/@vision/credit/warped"));
        assert!(!v.answer.contains("x2c/h2/@robot/control/actuate"));
        assert!(v.ask.contains("x2c/h2/@robot/control/actuate"));
        assert!(v.answer.iter().all(|k| k.starts_with("x2c/h2/@vision/")));
        assert_eq!(
            v.tokens.iter().collect::<Vec<_>>(),
            vec!["x2c/h2/@vision/alive/*"]
        );
    }

    /// Zenoh shows no origin on the stable API: one producer per key is the origin check.
    #[test]
    fn every_key_has_one_producing_identity() {
        for warp_on in ["vision", "robot"] {
            let c = cfg(warp_on);
            let mut owner = std::collections::HashMap::new();
            for h in c.host_names() {
                let r = host_rights(&c, h);
                for k in r.publish.iter().chain(&r.answer).chain(&r.tokens) {
                    if let Some(other) = owner.insert(k.clone(), h) {
                        panic!("{k}: both {other} and {h} may produce it");
                    }
                }
            }
            // What one host consumes, another produces.
            for h in c.host_names() {
                let r = host_rights(&c, h);
                for k in r.subscribe.iter().chain(&r.ask) {
                    assert!(
                        owner.get(k).is_some_and(|o| o != &h),
                        "{h} reads {k} from nobody"
                    );
                }
            }
        }
    }

    #[test]
    fn a_monitor_reads_telemetry_ticks_and_events_only() {
        let c = cfg("robot");
        let m = monitor_rights(&c);
        assert!(m.publish.is_empty() && m.answer.is_empty() && m.ask.is_empty());
        assert!(m.subscribe.contains("x2c/h2/ticks"));
        assert!(m.subscribe.contains("x2c/h2/telemetry/actuate"));
        assert!(m.subscribe.contains("x2c/h2/@robot/events"));
        for k in &m.subscribe {
            assert!(
                !k.ends_with("/frames") && !k.ends_with("/warped") && !k.ends_with("/preview"),
                "{k}"
            );
        }
        let acl = access_control(&c, "robot").expect("acl");
        let subjects: Vec<&serde_json::Value> = acl["subjects"]
            .as_array()
            .expect("subjects")
            .iter()
            .collect();
        let ids: Vec<&str> = subjects
            .iter()
            .map(|s| s["id"].as_str().unwrap_or_default())
            .collect();
        assert_eq!(
            ids,
            vec!["vision", "lab-monitor"],
            "the peers and the monitor, not itself"
        );
        // The robot dials the vision host (it sorts first): it knows it by its Zenoh id; the
        // monitor dials the robot and logs in.
        assert!(
            subjects[0]["zids"][0]
                .as_str()
                .is_some_and(|z| z.len() == 32),
            "{acl}"
        );
        assert_eq!(subjects[1]["usernames"][0], "lab-monitor");
        let vision = access_control(&c, "vision").expect("acl");
        assert_eq!(vision["subjects"][0]["usernames"][0], "robot", "{vision}");
        assert_eq!(acl["default_permission"], "deny");
    }
}
