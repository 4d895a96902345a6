//! Across hosts, trustworthy: nobody without the set's credentials gets in, each identity
//! may do only its own host's part, nothing is lost through short cuts and bridge restarts,
//! clock steps are caught, e-stops never wait behind other requests, and events arrive once.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::*;

fn probe_bin() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-probe")
}

/// A probe that runs beside the test (its report is read with [`finish`]).
fn probe_in_background(args: &[&str]) -> Child {
    Command::new(probe_bin())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn finish(c: Child) -> serde_json::Value {
    let out = c.wait_with_output().unwrap();
    last_json_line(&out)
}

fn hostile_in(log: &Path) -> usize {
    log_lines(log)
        .iter()
        .filter(|l| l["stream_id"] == 0xBAD)
        .count()
}

fn pid_of(st: &serde_json::Value, what: &str, name: &str) -> u32 {
    st[what][name]["pid"].as_u64().unwrap_or(0) as u32
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid of this test's own set; no memory is involved.
    unsafe { libc::kill(pid as i32, sig) };
}

/// Must show 1: the README's loopback set-up. A process with no credential on the robot's
/// PC, putting control vectors with the documented attachment on the robot host's endpoint,
/// is refused at connect (no login, and a wrong password); none reaches the actuator; the
/// legitimate stream goes on; the robot's bridge counts the refusals. The set's read-only
/// monitor identity does connect (so the refusals are the credentials'), and its vectors go
/// nowhere either.
#[test]
fn a_process_without_the_sets_credentials_is_refused_at_connect_on_loopback() {
    let _machine = machine(Share::Whole);
    let [a, b] = free_ports::<2>();
    let t = two_hosts(
        "trust-loopback",
        "realtime",
        1_000_000,
        20.0,
        None,
        [a, b],
        "",
    );
    let text = std::fs::read_to_string(&t.config).unwrap().replace(
        &format!("zenoh = \"tcp/127.0.0.1:{b}\"\n"),
        &format!("zenoh = \"tcp/127.0.0.1:{b}\"\nmonitors = [\"lab-monitor\"]\n"),
    );
    std::fs::write(&t.config, text).unwrap();
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let log = t.dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 20),
        "the set did not run\n{}",
        hosts_said(&t.config)
    );
    let controls = format!("x2c/{}/controls", t.pipeline);
    let robot_ep = format!("tcp/127.0.0.1:{b}");
    let cfg = t.config.display().to_string();
    let before = log_lines(&log).len();
    let put = ["--put", &controls, "--count", "40", "--for-ms", "1000"];
    let with = |first: &[&str]| {
        let mut v = vec!["--connect", &robot_ep];
        v.extend_from_slice(first);
        v.extend_from_slice(&put);
        probe(&v)
    };
    let nothing = with(&[]);
    assert_eq!(
        nothing["connected"], false,
        "no credential got in: {nothing}"
    );
    let wrong = with(&["--user", "vision", "--password", "not-the-password"]);
    assert_eq!(
        wrong["connected"], false,
        "a wrong password got in: {wrong}"
    );
    let monitor = with(&["--config", &cfg, "--identity", "lab-monitor"]);
    assert_eq!(monitor["connected"], true, "the monitor's login: {monitor}");
    assert_eq!(monitor["put"], 40, "{monitor}");

    assert!(
        wait_until(Duration::from_secs(30), || log_lines(&log).len()
            > before + 40),
        "the legitimate stream stopped"
    );
    assert_eq!(hostile_in(&log), 0, "hostile vectors reached the actuator");
    let lines = log_lines(&log);
    let seqs: Vec<u64> = lines.iter().map(|l| l["seq"].as_u64().unwrap()).collect();
    assert!(
        seqs.windows(2).all(|w| w[1] > w[0]),
        "the legitimate stream is in order"
    );
    let mut st = serde_json::Value::Null;
    assert!(
        wait_until(Duration::from_secs(10), || {
            st = status(&t.config, "robot");
            st["bridges"]["robot"]["refused_peers"]
                .as_u64()
                .unwrap_or(0)
                >= 2
        }),
        "the robot's bridge did not count the refusals: {}",
        st["bridges"]["robot"]
    );
    println!(
        "loopback: no credential connected={} ; wrong password connected={} ; the monitor's login connected={} put {} ; actuator log: {} lines, {} hostile ; robot bridge refused_peers {}",
        nothing["connected"],
        wrong["connected"],
        monitor["connected"],
        monitor["put"],
        lines.len(),
        hostile_in(&log),
        st["bridges"]["robot"]["refused_peers"]
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
}

/// Must show 2: over TLS (the lab's CA), a vision identity may not publish the robot's ticks
/// or the robot's credit grants, nor answer for the robot's actuator. Each forgery is tried
/// by one probe with the vision identity while another, also vision, listens where the
/// forgery would land: nothing marked arrives.
#[test]
fn over_tls_a_vision_identity_cannot_speak_for_the_robot() {
    let _machine = machine(Share::Whole);
    let [a, b] = free_ports::<2>();
    let t = two_hosts("trust-acl", "lossless", 1_000_000, 20.0, None, [a, b], "");
    make_certs(&t.dir, &["vision", "robot"]);
    let tls =
        |h: &str| format!("tls_ca = \"ca.pem\"\ntls_cert = \"{h}.pem\"\ntls_key = \"{h}.key\"\n");
    let text = std::fs::read_to_string(&t.config).unwrap();
    let text = text
        .replace(
            &format!("zenoh = \"tcp/127.0.0.1:{a}\"\n"),
            &format!("zenoh = \"tls/127.0.0.1:{a}\"\n{}", tls("vision")),
        )
        .replace(
            &format!("zenoh = \"tcp/127.0.0.1:{b}\"\n"),
            &format!("zenoh = \"tls/127.0.0.1:{b}\"\n{}", tls("robot")),
        );
    std::fs::write(&t.config, text).unwrap();
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let log = t.dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 20),
        "the set did not run over TLS\n{}",
        hosts_said(&t.config)
    );
    let robot_ep = format!("tls/127.0.0.1:{b}");
    let d = |f: &str| t.dir.join(f).display().to_string();
    let as_vision = |what: &[&str]| {
        let mut v: Vec<String> = ["--connect", &robot_ep, "--ca", &d("ca.pem"), "--cert"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        v.extend([d("vision.pem"), "--key".into(), d("vision.key")]);
        v.extend(what.iter().map(|s| s.to_string()));
        v
    };
    let p = &t.pipeline;
    let mut report = Vec::new();
    let mut forged = Vec::new();
    // Every listener (4 s windows) first, then every forger (2 s) at once: the probes are
    // independent, so they share one window instead of taking three in a row.
    let keys = [
        format!("x2c/{p}/ticks"),
        format!("x2c/{p}/@robot/credit/controls"),
    ];
    let listeners: Vec<Child> = keys
        .iter()
        .map(|key| {
            let listen = as_vision(&["--sub", key, "--for-ms", "4000"]);
            probe_in_background(&listen.iter().map(String::as_str).collect::<Vec<_>>())
        })
        .collect();
    // A queryable on the robot's actuator control channel, declared by a vision identity.
    let key = format!("x2c/{p}/@robot/control/actuate");
    let squat = as_vision(&["--queryable", &key, "--for-ms", "4000"]);
    let squatter = probe_in_background(&squat.iter().map(String::as_str).collect::<Vec<_>>());
    let forge = |key: &str| {
        let args = as_vision(&["--put", key, "--count", "40", "--for-ms", "2000"]);
        probe(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let ask = as_vision(&["--get", &key, "--count", "5", "--for-ms", "2000"]);
    let (forgers, asked) = std::thread::scope(|s| {
        let forgers: Vec<_> = keys.iter().map(|k| s.spawn(|| forge(k))).collect();
        let asked = s.spawn(|| probe(&ask.iter().map(String::as_str).collect::<Vec<_>>()));
        (
            forgers
                .into_iter()
                .map(|f| f.join().expect("forger"))
                .collect::<Vec<_>>(),
            asked.join().expect("ask"),
        )
    });
    for ((key, listener), forger) in keys.iter().zip(listeners).zip(forgers) {
        let heard = finish(listener);
        assert_eq!(forger["connected"], true, "{forger}");
        assert_eq!(forger["put"], 40, "{forger}");
        assert_eq!(heard["connected"], true, "{heard}");
        if heard["marked"] != 0 {
            forged.push(format!("a vision identity published {key}: {heard}"));
        }
        report.push(format!(
            "{key}: 40 put, {} received, {} forged",
            heard["received"], heard["marked"]
        ));
    }
    let squatted = finish(squatter);
    if asked["marked_replies"] != 0 || squatted["queries"] != 0 {
        forged.push(format!(
            "a vision identity answered for the actuator: {asked} (its queryable: {squatted})"
        ));
    }
    assert!(
        asked["replies"].as_u64().unwrap_or(0) >= 1,
        "the real bridge answers: {asked}"
    );
    report.push(format!(
        "{key}: queryable got {} queries, {} replies, {} forged",
        squatted["queries"], asked["replies"], asked["marked_replies"]
    ));
    println!("tls acl: {}", report.join("; "));
    assert!(forged.is_empty(), "{}", forged.join("\n"));
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
}

/// Must show 3: lossless, every connection through a relay. The relays are blackholed for
/// 1.5 s mid-stream (block_timeout_ms 5000, 600 frames at 30 fps, the actuator's default
/// input rules), then the robot's bridge is SIGKILLed mid-stream and restarted by its
/// supervisor, then the vision host's (the sending side): every seq reaches the actuator
/// once, in order, and the bridges report 0 lost.
#[test]
fn lossless_loses_nothing_through_a_short_cut_or_a_restart_of_either_bridge() {
    let _machine = machine(Share::Whole);
    const N: usize = 600;
    let [a, b, relay_a, relay_b] = free_ports::<4>();
    let (ra, rb) = (Relay::start(relay_a, a), Relay::start(relay_b, b));
    let t = two_hosts(
        "trust-lossless",
        "lossless",
        N as u64,
        30.0,
        Some([ra.port, rb.port]),
        [a, b],
        "",
    );
    let text = std::fs::read_to_string(&t.config)
        .unwrap()
        .replace("block_timeout_ms = 1000", "block_timeout_ms = 5000");
    std::fs::write(&t.config, text).unwrap();
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let log = t.dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 150),
        "vectors did not arrive"
    );
    assert!(ra.passed.load(Ordering::Relaxed) + rb.passed.load(Ordering::Relaxed) > 0);
    ra.cut();
    rb.cut();
    // The cable is out for 1.5 s: this paces the scenario, it waits for nothing.
    std::thread::sleep(Duration::from_millis(1500));
    ra.heal();
    rb.heal();
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(&log).len() >= 300),
        "the stream did not resume after the cut: {} lines",
        log_lines(&log).len()
    );
    let st = status(&t.config, "robot");
    let old = pid_of(&st, "bridges", "robot");
    assert_ne!(old, 0, "{st}");
    let killed_ns = x2c_shared::time::monotonic_ns();
    signal(old, libc::SIGKILL);
    let mut new = 0;
    assert!(
        wait_until(Duration::from_secs(60), || {
            new = pid_of(&status(&t.config, "robot"), "bridges", "robot");
            new != 0 && new != old
        }),
        "the supervisor did not restart the robot's bridge"
    );
    // Then the sending side: the vision host's bridge, which holds what is in flight.
    assert!(
        wait_until(Duration::from_secs(60), || log_lines(&log).len() >= 450),
        "the stream did not resume after the robot bridge's restart: {} lines",
        log_lines(&log).len()
    );
    let sender = pid_of(&status(&t.config, "vision"), "bridges", "vision");
    assert_ne!(sender, 0);
    let sender_killed_ns = x2c_shared::time::monotonic_ns();
    signal(sender, libc::SIGKILL);
    let mut sender_new = 0;
    assert!(
        wait_until(Duration::from_secs(60), || {
            sender_new = pid_of(&status(&t.config, "vision"), "bridges", "vision");
            sender_new != 0 && sender_new != sender
        }),
        "the supervisor did not restart the vision host's bridge"
    );
    let arrived = wait_until(Duration::from_secs(120), || log_lines(&log).len() >= N);
    let lines = log_lines(&log);
    let seqs: Vec<u64> = lines.iter().map(|l| l["seq"].as_u64().unwrap()).collect();
    let missing: Vec<u64> = (0..N as u64).filter(|s| !seqs.contains(s)).collect();
    assert!(
        arrived,
        "only {} of {N} vectors arrived, missing {missing:?}; vision: {}; robot: {}",
        lines.len(),
        status(&t.config, "vision"),
        status(&t.config, "robot")
    );
    assert_eq!(
        seqs,
        (0..N as u64).collect::<Vec<_>>(),
        "every seq once, in order"
    );
    let resumed_after = |killed: u64| {
        lines
            .iter()
            .map(|l| l["recv_ns"].as_u64().unwrap())
            .filter(|&r| r > killed)
            .min()
            .unwrap_or(killed)
            - killed
    };
    let (resumed, sender_resumed) = (resumed_after(killed_ns), resumed_after(sender_killed_ns));
    let refused_old = lines
        .iter()
        .filter(|l| l["held"].as_u64() == Some(0x3fff_ffff))
        .count();
    let (rs, vs) = (status(&t.config, "robot"), status(&t.config, "vision"));
    for (h, s) in [("robot", &rs), ("vision", &vs)] {
        assert_eq!(s["bridges"][h]["lost"], 0, "{h}: {}", s["bridges"][h]);
    }
    println!(
        "lossless: {N} of {N} seqs once, in order; robot bridge {old} -> {new}, first vector {:.0} ms after its SIGKILL; vision bridge {sender} -> {sender_new}, first vector {:.0} ms after its SIGKILL (block_timeout_ms 5000); {refused_old} vectors refused by the gate as too old (logged, not actuated); vision bridge resent {} ; robot bridge duplicates {} lost 0, vision lost 0",
        resumed as f64 / 1e6,
        sender_resumed as f64 / 1e6,
        vs["bridges"]["vision"]["resent"],
        rs["bridges"]["robot"]["duplicates"],
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
}

/// Must show 4: the vision bridge's view of its clock steps 10 s forward mid-run (a suspend,
/// a VM pause). The robot's bridge notices, holds stamped data until a new estimate is good,
/// and translates nothing with the old one: no vector is refused as from the future, none
/// arrives as late as a mistranslation would make it (the step: 10 s; held, ~1 s here on a
/// loaded 2-core machine, so the bound is half the step, not a latency promise), all arrive.
#[test]
fn a_clock_step_mid_run_holds_stamped_data_until_the_estimate_is_new() {
    let _machine = machine(Share::Whole);
    const N: usize = 200;
    const STEP_NS: i64 = 10_000_000_000;
    let [a, b] = free_ports::<2>();
    let t = two_hosts("trust-step", "lossless", N as u64, 20.0, None, [a, b], "");
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(
        &t.config,
        "vision",
        &[("X2C_TEST_BRIDGE_CLOCK_STEP", format!("{STEP_NS}@6000"))],
    );
    let log = t.dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(120), || log_lines(&log).len() >= N),
        "only {} of {N} vectors arrived",
        log_lines(&log).len()
    );
    let lines = log_lines(&log);
    let rejected: Vec<_> = lines.iter().filter(|l| l["held"] == 0x3fff_ffff).collect();
    assert!(
        rejected.is_empty(),
        "{} refused, e.g. {}",
        rejected.len(),
        rejected[0]
    );
    let worst = lines
        .iter()
        .map(|l| l["latency_us"].as_u64().unwrap())
        .max()
        .unwrap();
    assert!(
        worst < STEP_NS as u64 / 2_000,
        "a vector {worst} us late: mistranslated by the step"
    );
    let st = status(&t.config, "robot");
    let br = &st["bridges"]["robot"];
    assert!(
        br["clock_steps"].as_u64().unwrap_or(0) >= 1,
        "no step seen: {br}"
    );
    let off = br["clock_offset_ns"].as_i64().unwrap();
    assert!((off - STEP_NS).abs() < 2_000_000, "offset {off}: {br}");
    println!(
        "clock step: {} vectors, 0 refused, worst latency {worst} us; robot bridge clock_steps {}, offset {off} ns, unsynced {}",
        lines.len(),
        br["clock_steps"],
        br["unsynced"]
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
}

/// Must show 5: with warp on the robot host and SIGSTOPped, calibrates wait out their
/// timeout; with 100 of them sent from the vision host, e-stops from the vision host are
/// still acknowledged (they have their own queue and thread on both bridges). A reset from
/// the vision host is refused, naming the robot host. With the vision bridge SIGSTOPped,
/// `x2c estop` says NOT delivered at once.
#[test]
fn an_e_stop_never_waits_behind_calibrates_and_a_reset_is_only_taken_at_the_robot() {
    let _machine = machine(Share::Whole);
    let [a, b, fa, fb] = free_ports::<4>();
    let t = two_hosts("trust-estop", "realtime", 1_000_000, 20.0, None, [a, b], "");
    // Warp on the robot: frames cross, on each host's frames endpoint.
    frames_cross(&t, [a, b, fa, fb]);
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let log = t.dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 20),
        "the set did not run\n{}",
        hosts_said(&t.config)
    );
    let warp = pid_of(&status(&t.config, "robot"), "stages", "warp");
    assert_ne!(warp, 0);
    signal(warp, libc::SIGSTOP);
    // 100 calibrates from the vision host, through its bridge, 25 senders at once.
    let pipeline = t.pipeline.clone();
    let calibrates: Vec<_> = (0..25)
        .map(|i| {
            let p = pipeline.clone();
            std::thread::spawn(move || {
                let bus = x2c_shared::bus::Bus::open_on(
                    &p,
                    Some("vision"),
                    &format!("calibrate-{i}"),
                    x2c_shared::config::DeliveryMode::Realtime,
                    Duration::from_secs(1),
                )
                .unwrap();
                let req = x2c_shared::msg::RelayControl {
                    id: 0,
                    stage: x2c_shared::msg::Stage::Warp as u32,
                    _reserved: 0,
                    req: x2c_shared::msg::ControlRequest::new(
                        x2c_shared::msg::ControlKind::Calibrate,
                        0,
                        0,
                    ),
                };
                let mut outcomes = Vec::new();
                for _ in 0..4 {
                    let req = x2c_shared::msg::RelayControl {
                        id: x2c_shared::bus::relay_id(),
                        ..req
                    };
                    let r = bus.relay_request::<_, x2c_shared::msg::RelayControlAnswer>(
                        x2c_shared::bus::RelayKind::Control,
                        req,
                        Duration::from_secs(2),
                        Duration::from_secs(10),
                    );
                    outcomes.push(match r {
                        Ok(x2c_shared::bus::RelayOutcome::Done(a)) if a.delivered == 1 => {
                            "answered by warp".to_string()
                        }
                        Ok(x2c_shared::bus::RelayOutcome::Done(a)) => {
                            let m = x2c_shared::msg::read_fixed_str(&a.message);
                            if m.contains("busy") {
                                "refused at once: busy".to_string()
                            } else if m.contains("did not answer") {
                                "warp did not answer within 3 s".to_string()
                            } else {
                                format!("not delivered: {m}")
                            }
                        }
                        Ok(other) => format!("{other:?}"),
                        Err(e) => format!("error {e}"),
                    });
                }
                outcomes
            })
        })
        .collect();
    let estop = |host: &str, extra: &[&str]| {
        let mut c = x2c();
        c.args(["estop", "--host", host, "--config"])
            .arg(&t.config)
            .args(extra);
        let started = Instant::now();
        let out = run_with_timeout(c, Duration::from_secs(30));
        (out, started.elapsed())
    };
    let mut acked_ms = Vec::new();
    for _ in 0..20 {
        // A person's e-stops, not a burst: iceoryx2 connects a new client to the relay's
        // server late while the previous command's ports are being torn down (~90 ms when
        // commands follow each other within a few ms; BENCHMARKS "Across hosts").
        std::thread::sleep(Duration::from_millis(200));
        let (out, _) = estop("vision", &[]);
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success() && stdout.contains("accepted by the actuator"),
            "{stdout} {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let ms: f64 = stdout
            .rsplit(" in ")
            .next()
            .and_then(|s| s.trim().trim_end_matches("ms").trim().parse().ok())
            .unwrap();
        acked_ms.push(ms);
    }
    let mut tally = std::collections::BTreeMap::<String, usize>::new();
    for h in calibrates {
        for o in h.join().unwrap() {
            *tally.entry(o).or_default() += 1;
        }
    }
    assert_eq!(tally.values().sum::<usize>(), 100);
    assert!(
        !tally.contains_key("answered by warp"),
        "warp is stopped: {tally:?}"
    );
    acked_ms.sort_by(f64::total_cmp);
    let (reset, _) = estop("vision", &["--reset"]);
    assert!(!reset.status.success());
    let err = String::from_utf8_lossy(&reset.stderr).into_owned();
    assert!(err.contains("reset only on host robot"), "{err}");
    let (reset_there, _) = estop("robot", &["--reset"]);
    assert!(
        reset_there.status.success(),
        "{}",
        String::from_utf8_lossy(&reset_there.stderr)
    );
    signal(warp, libc::SIGCONT);

    let bridge = pid_of(&status(&t.config, "vision"), "bridges", "vision");
    signal(bridge, libc::SIGSTOP);
    let (stuck, took) = estop("vision", &[]);
    signal(bridge, libc::SIGCONT);
    assert!(!stuck.status.success());
    let err = String::from_utf8_lossy(&stuck.stderr).into_owned();
    assert!(
        err.contains("e-stop NOT delivered") && err.contains("500 ms"),
        "{err}"
    );
    println!(
        "e-stop: 20 acknowledged from the vision host while 100 calibrates were sent by 25 senders at once ({tally:?}); round trip p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; reset from vision refused (naming host robot); with the vision bridge stopped: NOT delivered after {:.0} ms",
        acked_ms[acked_ms.len() / 2],
        acked_ms[acked_ms.len() * 99 / 100],
        acked_ms[acked_ms.len() - 1],
        took.as_secs_f64() * 1e3
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
}

/// Must show 6: a restarted sending bridge replays its host's recent events and the other
/// host shows each once; a host whose boot identity changed (and whose clock reads lower, as
/// after a reboot) has its new events delivered.
#[test]
fn events_arrive_once_through_a_bridge_restart_and_after_a_reboot() {
    let _machine = machine(Share::Whole);
    let [a, b] = free_ports::<2>();
    let t = two_hosts(
        "trust-events",
        "realtime",
        1_000_000,
        20.0,
        None,
        [a, b],
        "",
    );
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let monitor_events = || {
        let o = x2c()
            .args(["monitor", "--json", "--once", "--host", "robot", "--config"])
            .arg(&t.config)
            .output()
            .unwrap();
        serde_json::from_slice::<serde_json::Value>(&o.stdout)
            .ok()
            .and_then(|m| m["events"].as_array().cloned())
            .unwrap_or_default()
            .iter()
            .filter_map(|e| e.as_str().map(str::to_string))
            .filter(|e| e.starts_with("[vision] "))
            .collect::<Vec<_>>()
    };
    let started = |ev: &[String]| ev.iter().filter(|e| e.contains("started regress=")).count();
    assert!(
        wait_until(Duration::from_secs(90), || started(&monitor_events()) == 1),
        "the vision host's start event did not arrive: {:?}",
        monitor_events()
    );
    let bridge = pid_of(&status(&t.config, "vision"), "bridges", "vision");
    signal(bridge, libc::SIGKILL);
    assert!(
        wait_until(Duration::from_secs(60), || {
            let b = pid_of(&status(&t.config, "robot"), "bridges", "vision");
            b != 0 && b != bridge
        }),
        "the vision bridge did not come back"
    );
    // Its replay (the log's last 16 events) has arrived once the restart event shows. The
    // snapshot checked is the one that shows it: a monitor started on a loaded machine may
    // print before the event history reached it (`--once` waits for every stage's and
    // bridge's telemetry, up to 1 s), and an empty list would prove nothing either way.
    let mut after = Vec::new();
    assert!(
        wait_until(Duration::from_secs(30), || {
            after = monitor_events();
            after.iter().any(|e| e.contains("restart"))
        }),
        "the bridge restart event did not arrive: {after:?}"
    );
    assert_eq!(
        started(&after),
        1,
        "the start event missing or delivered twice: {after:?}"
    );
    let mut unique = after.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), after.len(), "duplicates: {after:?}");

    // The vision host "reboots": a new boot identity, and its clock reads 1000 s lower.
    down_host(&t.config, "vision", &mut vision);
    let mut vision = up(
        &t.config,
        "vision",
        &[
            (
                "X2C_TEST_BOOT_ID",
                "0123456789abcdef0123456789abcdef".into(),
            ),
            ("X2C_TEST_BRIDGE_CLOCK_OFFSET_NS", "-1000000000000".into()),
        ],
    );
    assert!(
        wait_until(Duration::from_secs(90), || started(&monitor_events()) == 2),
        "the rebooted host's new events were not delivered: {:?}",
        monitor_events()
    );
    println!(
        "events: after the vision bridge's SIGKILL {} vision events, none twice; after a reboot the new start event arrived ({} start events)",
        after.len(),
        started(&monitor_events())
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
}
