//! Two hosts on this machine: each `x2c up --host` has its own shared memory and bridge, and
//! Zenoh runs over 127.0.0.1 only. These tests start the real binaries.

use crate::common;
mod trust;

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::*;

fn free_ports<const N: usize>() -> [u16; N] {
    let ls: Vec<TcpListener> = (0..N)
        .map(|_| TcpListener::bind("127.0.0.1:0").unwrap())
        .collect();
    std::array::from_fn(|i| ls[i].local_addr().unwrap().port())
}

/// A loopback TCP relay in front of a host's Zenoh endpoint that the test can blackhole: while
/// cut, bytes are read and discarded (the connections stay open, as when a cable is pulled);
/// healing closes what was open then, so the next connection starts clean.
struct Relay {
    port: u16,
    cut: Arc<AtomicBool>,
    conns: Arc<Mutex<Vec<TcpStream>>>,
    passed: Arc<AtomicU64>,
}

impl Relay {
    /// Listens on `port`, one of the test's `free_ports` taken together with `target`: a
    /// port of its own from `bind(0)` could be the one the kernel had just given back for a
    /// host's endpoint, and that host's bridge then failed to listen (address in use).
    fn start(port: u16, target: u16) -> Relay {
        let l = TcpListener::bind(("127.0.0.1", port)).unwrap();
        let cut = Arc::new(AtomicBool::new(false));
        let conns = Arc::new(Mutex::new(Vec::new()));
        let passed = Arc::new(AtomicU64::new(0));
        let (c, cs, p) = (cut.clone(), conns.clone(), passed.clone());
        std::thread::spawn(move || {
            for down in l.incoming().map_while(Result::ok) {
                let Ok(up) = TcpStream::connect(("127.0.0.1", target)) else {
                    continue;
                };
                cs.lock().unwrap().push(down.try_clone().unwrap());
                cs.lock().unwrap().push(up.try_clone().unwrap());
                for (a, b) in [
                    (down.try_clone().unwrap(), up.try_clone().unwrap()),
                    (up, down),
                ] {
                    let (c, p) = (c.clone(), p.clone());
                    std::thread::spawn(move || pump(a, b, &c, &p));
                }
            }
        });
        Relay {
            port,
            cut,
            conns,
            passed,
        }
    }

    fn cut(&self) {
        self.cut.store(true, Ordering::SeqCst);
    }

    fn heal(&self) {
        self.cut.store(false, Ordering::SeqCst);
        for c in self.conns.lock().unwrap().drain(..) {
            let _ = c.shutdown(Shutdown::Both);
        }
    }
}

fn pump(mut from: TcpStream, mut to: TcpStream, cut: &AtomicBool, passed: &AtomicU64) {
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        if cut.load(Ordering::SeqCst) {
            continue; // blackholed
        }
        if to.write_all(&buf[..n]).is_err() {
            break;
        }
        passed.fetch_add(n as u64, Ordering::Relaxed);
    }
    let _ = from.shutdown(Shutdown::Both);
    let _ = to.shutdown(Shutdown::Both);
}

struct TwoHosts {
    dir: Scratch,
    pipeline: String,
    config: PathBuf,
}

/// A two-host config: vision (capture, warp, regress) and robot (actuate). `reach` routes each
/// host's incoming connections through the given ports (relays), if any.
fn two_hosts(
    name: &str,
    mode: &str,
    frames: u64,
    fps: f64,
    reach: Option<[u16; 2]>,
    listen: [u16; 2],
    extra: &str,
) -> TwoHosts {
    let dir = scratch(name);
    let pipeline = unique_pipeline(name);
    let reach_line = |i: usize| {
        reach
            .map(|r| format!("reach = \"tcp/127.0.0.1:{}\"\n", r[i]))
            .unwrap_or_default()
    };
    let text = format!(
        r#"[pipeline]
name = "{pipeline}"
mode = "{mode}"
block_timeout_ms = 1000

[hosts.vision]
zenoh = "tcp/127.0.0.1:{}"
{}
[hosts.robot]
zenoh = "tcp/127.0.0.1:{}"
{}
[capture]
host = "vision"
source = "synthetic"
fps = {fps}
width = 96
height = 96
frames = {frames}

[warp]
host = "vision"
mode = "passthrough"

[regress]
host = "vision"
model = {:?}

[actuate]
host = "robot"
sink = "jsonl"
log = {:?}
link = {:?}
{extra}
"#,
        listen[0],
        reach_line(0),
        listen[1],
        reach_line(1),
        repo()
            .join("models/x2c-untrained-tiny.onnx")
            .display()
            .to_string(),
        dir.join("actuate.jsonl").display().to_string(),
        format!("jsonl:{}", dir.join("ticks.jsonl").display()),
    );
    let config = dir.join("two.toml");
    std::fs::write(&config, text).unwrap();
    TwoHosts {
        dir,
        pipeline,
        config,
    }
}

/// The last lines each host's `x2c up` wrote (`<host>.log` beside the config): what a failed
/// start assertion prints, so a failure on CI says which host stopped and why.
fn hosts_said(cfg: &Path) -> String {
    ["vision", "robot"]
        .iter()
        .map(|h| {
            let text =
                std::fs::read_to_string(cfg.with_file_name(format!("{h}.log"))).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(30)..].join("\n");
            format!("--- {h}.log (last 30 of {} lines):\n{tail}", lines.len())
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// `x2c up --host` of one host; its log goes to `<host>.log` beside the config (what a
/// failed test leaves to read).
fn up(cfg: &Path, host: &str, env: &[(&str, String)]) -> KillOnDrop {
    let log = std::fs::File::create(cfg.with_file_name(format!("{host}.log"))).unwrap();
    let mut c = x2c();
    c.args(["up", "--host", host, "--config"])
        .arg(cfg)
        .stdout(Stdio::null())
        .stderr(log);
    for (k, v) in env {
        c.env(k, v);
    }
    KillOnDrop(c.spawn().unwrap())
}

fn down_host(cfg: &Path, host: &str, up: &mut std::process::Child) {
    let out = x2c()
        .args(["down", "--host", host, "--config"])
        .arg(cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(up.wait().unwrap().success());
}

fn status(cfg: &Path, host: &str) -> serde_json::Value {
    let out = x2c()
        .args(["status", "--json", "--host", host, "--config"])
        .arg(cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Every command that reads `[hosts]` (or takes `--host`) refuses a bad entry with exit 78
/// (permanent: a restart cannot fix it), whichever command it is: a plain-tcp endpoint off
/// loopback in the file, a `--host` the file does not name, and a host name that breaks the
/// naming rule.
#[test]
fn a_bad_hosts_entry_exits_78_from_every_command_that_reads_it() {
    let _machine = machine(Share::Half);
    let [a, b] = free_ports::<2>();
    let t = two_hosts("hosts-78", "lossless", 10, 30.0, None, [a, b], "");
    let text = std::fs::read_to_string(&t.config).unwrap();
    let lan = t.dir.join("lan.toml");
    std::fs::write(
        &lan,
        text.replace(&format!("tcp/127.0.0.1:{b}"), "tcp/10.1.2.3:7447"),
    )
    .unwrap();
    let model = repo().join("models/x2c-untrained-tiny.onnx");
    let video = t.dir.join("never.mp4");
    let bridge = std::path::Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-bridge");
    // (what is bad, the config, the --host): each command gets all three.
    let cases = [
        ("plain tcp off loopback", &lan, "robot", "loopback only"),
        (
            "a host the file does not name",
            &t.config,
            "gpu",
            "no such host",
        ),
    ];
    let mut ran = 0;
    for (what, cfg, host, says) in cases {
        let cfg = cfg.to_str().unwrap();
        let commands: Vec<(&str, Command)> = vec![
            (
                "up",
                cmd_of(x2c(), &["up", "--config", cfg, "--host", host]),
            ),
            (
                "down",
                cmd_of(x2c(), &["down", "--config", cfg, "--host", host]),
            ),
            (
                "status",
                cmd_of(x2c(), &["status", "--config", cfg, "--host", host]),
            ),
            (
                "monitor",
                cmd_of(
                    x2c(),
                    &[
                        "monitor", "--json", "--once", "--config", cfg, "--host", host,
                    ],
                ),
            ),
            (
                "estop",
                cmd_of(x2c(), &["estop", "--config", cfg, "--host", host]),
            ),
            (
                "swap --set",
                cmd_of(
                    x2c(),
                    &[
                        "swap",
                        "regress",
                        "--model",
                        model.to_str().unwrap(),
                        "--set",
                        cfg,
                        "--host",
                        host,
                    ],
                ),
            ),
            (
                "record",
                cmd_of(
                    x2c(),
                    &[
                        "record",
                        "--config",
                        cfg,
                        "--host",
                        host,
                        "--out",
                        video.to_str().unwrap(),
                        "--seconds",
                        "1",
                    ],
                ),
            ),
            (
                "x2c-bridge",
                cmd_of(Command::new(&bridge), &["--config", cfg, "--host", host]),
            ),
        ];
        for (name, c) in commands {
            let out = run_with_timeout(c, Duration::from_secs(60));
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(78), "{name} with {what}: {err}");
            assert!(err.contains(says), "{name} with {what} says why: {err}");
            ran += 1;
        }
    }
    // A host name that could not be one (upper case): the commands that take a pipeline name
    // and a host without a config check it the same way.
    for sub in ["down", "status"] {
        let out = run_with_timeout(
            cmd_of(x2c(), &[sub, "--pipeline", &t.pipeline, "--host", "Robot"]),
            Duration::from_secs(60),
        );
        assert_eq!(out.status.code(), Some(78), "{sub}: {out:?}");
        ran += 1;
    }
    assert_eq!(ran, 2 * 8 + 2);
    assert!(!video.exists(), "nothing was recorded");
}

fn cmd_of(mut c: Command, args: &[&str]) -> Command {
    c.args(args);
    c
}

#[test]
fn a_multi_host_config_needs_a_host_and_the_stages_name_theirs() {
    let _machine = machine(Share::Half);
    let [a, b] = free_ports::<2>();
    let t = two_hosts("hosts-refuse", "lossless", 10, 30.0, None, [a, b], "");
    let out = x2c()
        .args(["up", "--config"])
        .arg(&t.config)
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(78),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--host") && err.contains("robot, vision"),
        "{err}"
    );

    let out = x2c()
        .args(["up", "--host", "gpu", "--config"])
        .arg(&t.config)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(78));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no such host"));

    // `make demo` builds no bridge: `x2c up` on a host of a split set says how to build it.
    let no_bridge = t.dir.join("bin-without-bridge");
    std::fs::create_dir_all(&no_bridge).unwrap();
    let out = x2c()
        .args(["up", "--host", "robot", "--config"])
        .arg(&t.config)
        .env("X2C_BIN_DIR", &no_bridge)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("needs the bridge") && err.contains("cargo build --release -p x2c-bridge"),
        "{err}"
    );

    let text = std::fs::read_to_string(&t.config).unwrap();
    let lan = t.dir.join("lan.toml");
    std::fs::write(
        &lan,
        text.replace(&format!("tcp/127.0.0.1:{b}"), "tcp/10.1.2.3:7447"),
    )
    .unwrap();
    let out = x2c()
        .args(["up", "--host", "robot", "--config"])
        .arg(&lan)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(78));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("key `hosts.robot.zenoh`") && err.contains("loopback only"),
        "{err}"
    );
}

#[test]
fn the_two_host_demo_is_lossless_in_order_with_two_bridges() {
    let _machine = machine(Share::Whole);
    let pipeline = &unique_pipeline("demo-hosts");
    let mut cmd = x2c();
    cmd.args([
        "demo",
        "--hosts",
        "2",
        "--frames",
        "150",
        "--pipeline",
        pipeline,
        "--json",
    ]);
    // With sessions built in, the demo also records on the robot host (what crosses to it).
    let rec_dir = cfg!(feature = "session").then(|| scratch("demo-hosts"));
    let mcap = rec_dir.as_ref().map(|d| d.join("robot.mcap"));
    if let Some(f) = &mcap {
        cmd.arg("--mcap").arg(f);
    }
    let out = run_with_timeout(cmd, Duration::from_secs(240));
    assert!(
        out.status.success(),
        "demo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = last_json_line(&out);
    assert_eq!(r["frames_captured"], 150, "{r}");
    assert_eq!(r["controls_actuated"], 150, "{r}");
    assert_eq!(r["lost"], 0);
    assert_eq!(r["duplicates"], 0);
    assert_eq!(r["in_order"], true);
    for (s, h) in [
        ("capture", "vision"),
        ("warp", "vision"),
        ("regress", "vision"),
        ("actuate", "robot"),
    ] {
        assert_eq!(r["stages"][s]["host"], h, "{s}");
        assert_ne!(r["stages"][s]["pid"], 0, "{s}");
    }
    let hosts = r["hosts"].as_object().expect("hosts");
    assert_eq!(hosts.len(), 2, "{r}");
    let v = &r["hosts"]["vision"];
    let b = &r["hosts"]["robot"];
    assert_ne!(v["bridge"]["pid"], b["bridge"]["pid"]);
    assert_ne!(v["supervisor_pid"], b["supervisor_pid"]);
    // 150 control vectors (and ground truth) left the vision host and arrived on the robot.
    assert!(v["bridge"]["sent"].as_u64().unwrap() >= 150, "{v}");
    assert!(b["bridge"]["received"].as_u64().unwrap() >= 150, "{b}");
    assert_eq!(b["bridge"]["lost"], 0);
    assert!(
        b["clock_uncertainty_ns"].as_u64().unwrap() <= 5_000_000,
        "{b}"
    );
    assert!(r["latency_ms"]["p50"].as_f64().unwrap() > 0.0);
    for h in ["vision", "robot"] {
        let left = stale_shm(&format!("{pipeline}@{h}"));
        assert!(left.is_empty(), "{h}: {left:?}");
    }
    #[cfg(feature = "session")]
    if let Some(f) = &mcap {
        crate::session::a_robot_host_session_holds_what_crossed_and_names_what_did_not(f, 150);
    }
}

/// The vision host's bridge sees its clock 5 s ahead (only the bridge's view: the stages and
/// the actuator's tick loop keep the real clock). Its stamps must be translated on the way, or
/// every vector would arrive 5 s "from the future" and be refused.
#[test]
fn a_clock_offset_of_seconds_between_the_hosts_is_translated_away() {
    let _machine = machine(Share::Whole);
    let [a, b] = free_ports::<2>();
    let t = two_hosts("hosts-clock", "lossless", 60, 20.0, None, [a, b], "");
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(
        &t.config,
        "vision",
        &[("X2C_TEST_BRIDGE_CLOCK_OFFSET_NS", "5000000000".into())],
    );
    let log = t.dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 60),
        "60 vectors did not arrive: {}",
        log_lines(&log).len()
    );
    // Both monitors see all four stages with their hosts, and both bridges.
    let out = x2c()
        .args(["monitor", "--json", "--once", "--host", "robot", "--config"])
        .arg(&t.config)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (s, h) in [
        ("capture", "vision"),
        ("warp", "vision"),
        ("regress", "vision"),
        ("actuate", "robot"),
    ] {
        assert_eq!(m["stages"][s]["host"], h, "{s}: {m}");
    }
    let robot_bridge = &m["bridges"]["robot"];
    assert!(m["bridges"]["vision"]["pid"].as_u64().unwrap() > 0, "{m}");
    // The robot's bridge estimates the vision clock 5 s ahead, to well inside a ms.
    let off = robot_bridge["clock_offset_ns"].as_i64().unwrap();
    assert!((off - 5_000_000_000).abs() < 2_000_000, "offset {off}: {m}");

    let lines = log_lines(&log);
    // Not commanded and not superseded: refused. (A vector is superseded - `commanded` false,
    // the newest of its tick commanded - when a newer one arrived before the same tick; on a
    // loaded machine two vectors can cross within one 20 ms tick. The vectors of one tick are
    // logged together, each with that tick's command.)
    let refused: Vec<_> = lines
        .iter()
        .enumerate()
        .filter(|&(i, l)| {
            l["commanded"] != true
                && !lines[i + 1..]
                    .iter()
                    .take_while(|n| n["command"] == l["command"])
                    .any(|n| n["commanded"] == true)
        })
        .map(|(_, l)| l)
        .collect();
    assert!(
        refused.is_empty(),
        "{} vectors refused, e.g. {}",
        refused.len(),
        refused[0]
    );
    let mut lat: Vec<u64> = lines
        .iter()
        .map(|l| l["latency_us"].as_u64().unwrap())
        .collect();
    lat.sort_unstable();
    let p50 = lat[lat.len() / 2];
    // Single-host latency is a few ms here; a 5 s mistranslation would show as seconds.
    assert!(p50 < 100_000, "latency p50 {p50} us");
    println!(
        "clock: robot bridge's offset estimate {off} ns; {} vectors, 0 refused; latency p50 {p50} us, p99 {} us",
        lat.len(),
        lat[lat.len() * 99 / 100]
    );
    let st = status(&t.config, "vision");
    assert_eq!(st["stages"]["actuate"]["host"], "robot", "{st}");

    // What the monitor shows besides telemetry crosses too, in either direction: on the
    // vision host the robot's per-tick stream (the twin) and its supervisor's events; on the
    // robot host the regress stage's preview and the vision supervisor's events.
    let monitor = |host: &str| {
        let o = x2c()
            .args(["monitor", "--json", "--once", "--host", host, "--config"])
            .arg(&t.config)
            .output()
            .unwrap();
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap_or_default()
    };
    let actuate_pid = st["stages"]["actuate"]["pid"].clone();
    let has_event_of = |m: &serde_json::Value, host: &str| {
        m["events"].as_array().is_some_and(|e| {
            e.iter().any(|e| {
                e.as_str()
                    .is_some_and(|e| e.starts_with(&format!("[{host}] ")))
            })
        })
    };
    let mut seen = serde_json::Value::Null;
    assert!(
        wait_until(Duration::from_secs(30), || {
            seen = monitor("vision");
            seen["tick"]["pid"] == actuate_pid
                && seen["tick"]["last_seq"].as_u64().is_some()
                && has_event_of(&seen, "robot")
        }),
        "the vision host's monitor lacks the robot's ticks or events: {seen}"
    );
    assert!(
        wait_until(Duration::from_secs(30), || {
            seen = monitor("robot");
            seen["preview"]["seq"].as_u64().is_some() && has_event_of(&seen, "vision")
        }),
        "the robot host's monitor lacks the preview or the vision host's events: {seen}"
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
    for h in ["vision", "robot"] {
        let left = stale_shm(&format!("{}@{h}", t.pipeline));
        assert!(left.is_empty(), "{h}: {left:?}");
    }
}

/// One tick of a `jsonl:` link: time (ms, the robot host's monotonic clock), flags, command.
fn ticks(path: &Path) -> Vec<(f64, u64, Vec<f64>)> {
    let names: Vec<&str> = x2c_shared::schema::names().collect();
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| {
            let cmd = names
                .iter()
                .map(|n| v["controls"][*n].as_f64().unwrap())
                .collect();
            (
                v["t_ms"].as_f64().unwrap(),
                v["flags"].as_u64().unwrap(),
                cmd,
            )
        })
        .collect()
}

struct Limit {
    name: String,
    min: f64,
    max: f64,
    neutral: f64,
    max_velocity: f64,
}

/// The actuator's effective limits (`x2c-actuate --print-profile`), canonical order: the
/// envelope every command must stay inside.
fn effective_profile() -> Vec<Limit> {
    let bin = Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-actuate");
    let out = std::process::Command::new(bin)
        .arg("--print-profile")
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    x2c_shared::schema::names()
        .map(|n| {
            let l = &v[n];
            let f = |k: &str| l[k].as_f64().unwrap();
            Limit {
                name: n.to_string(),
                min: f("min"),
                max: f("max"),
                neutral: f("neutral"),
                max_velocity: f("max_velocity"),
            }
        })
        .collect()
}

fn pids_and_generations(t: &TwoHosts) -> Vec<(String, u64, u64)> {
    let mut out = Vec::new();
    for (host, stages) in [
        ("vision", &["capture", "warp", "regress"][..]),
        ("robot", &["actuate"][..]),
    ] {
        let st = status(&t.config, host);
        for s in stages {
            let x = &st["stages"][s];
            out.push((
                s.to_string(),
                x["pid"].as_u64().unwrap(),
                x["generation"].as_u64().unwrap(),
            ));
        }
    }
    out
}

/// The network between the hosts is cut mid-stream by blackholing the relays that carry it
/// (no process is killed): the robot eases to neutral through its envelope; when the relays
/// pass traffic again new vectors reach the actuator and no stage was restarted.
#[test]
fn a_partition_eases_the_robot_to_neutral_and_the_set_resumes_when_the_network_returns() {
    let _machine = machine(Share::Whole);
    const STALE_MS: f64 = 300.0;
    let [a, b, relay_a, relay_b] = free_ports::<4>();
    let (ra, rb) = (Relay::start(relay_a, a), Relay::start(relay_b, b));
    let t = two_hosts(
        "hosts-cut",
        "realtime",
        1_000_000,
        20.0,
        Some([ra.port, rb.port]),
        [a, b],
        &format!("stale_timeout_ms = {STALE_MS}\n"),
    );
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let log = t.dir.join("actuate.jsonl");
    let link = t.dir.join("ticks.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 40),
        "vectors did not arrive"
    );
    let before = pids_and_generations(&t);
    assert!(
        ra.passed.load(Ordering::Relaxed) + rb.passed.load(Ordering::Relaxed) > 0,
        "traffic bypassed the relays"
    );

    ra.cut();
    rb.cut();
    let cut_ms = x2c_shared::time::monotonic_ns() as f64 / 1e6;
    let profile = effective_profile();
    let neutral: Vec<f64> = profile.iter().map(|l| l.neutral).collect();
    let at_neutral = |c: &[f64]| c.iter().zip(&neutral).all(|(x, n)| (x - n).abs() < 1e-6);
    assert!(
        wait_until(Duration::from_secs(30), || ticks(&link)
            .iter()
            .any(|(t, f, c)| *t > cut_ms && f & 2 != 0 && at_neutral(c))),
        "the robot did not reach neutral while cut off"
    );
    // Long enough for the link lease to expire: the Zenoh session is gone, not just quiet.
    assert!(
        wait_until(Duration::from_secs(30), || status(&t.config, "robot")
            ["bridges"]["robot"]["peers"]
            == 0),
        "the robot's bridge never noticed the partition"
    );
    let healed_ns = x2c_shared::time::monotonic_ns();
    ra.heal();
    rb.heal();
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log)
            .iter()
            .any(|l| l["recv_ns"].as_u64().unwrap() > healed_ns)),
        "no control vector reached the actuator after the network returned"
    );
    assert_eq!(pids_and_generations(&t), before, "a stage was restarted");

    // Easing: the first stale tick comes within the stale timeout plus one tick (20 ms at
    // 50 Hz) of the last vector received before the cut.
    let last_rx_ms = log_lines(&log)
        .iter()
        .map(|l| l["recv_ns"].as_u64().unwrap())
        .filter(|&r| r < healed_ns)
        .max()
        .unwrap() as f64
        / 1e6;
    let all = ticks(&link);
    let first_stale = all
        .iter()
        .find(|(t, f, _)| *t > last_rx_ms && f & 2 != 0)
        .expect("a stale tick")
        .0;
    assert!(
        first_stale - last_rx_ms <= STALE_MS + 20.0 + 1.0,
        "easing started {:.1} ms after the last vector",
        first_stale - last_rx_ms
    );
    // Every command, all run long, inside the envelope: the safety range and the velocity limit.
    for w in all.windows(2) {
        let ((t0, _, c0), (t1, _, c1)) = (&w[0], &w[1]);
        let dt_s = (t1 - t0) / 1e3;
        for (i, l) in profile.iter().enumerate() {
            assert!(
                c1[i] >= l.min - 1e-6 && c1[i] <= l.max + 1e-6,
                "{} = {} outside [{}, {}]",
                l.name,
                c1[i],
                l.min,
                l.max
            );
            let v = (c1[i] - c0[i]).abs() / dt_s.max(1e-6);
            assert!(
                v <= l.max_velocity * 1.001 + 1e-6,
                "{} moved at {v}/s, limit {}",
                l.name,
                l.max_velocity
            );
        }
    }
    // The measured figures, for a closing note (`cargo test -p x2c --test it hosts:: -- --nocapture`).
    println!(
        "partition: last vector -> first stale tick {:.1} ms (bound {:.0}); {} ticks inside the envelope; pids and generations unchanged: {before:?}",
        first_stale - last_rx_ms,
        STALE_MS + 21.0,
        all.len()
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
}

/// A lab CA and certificates signed by it (common name = identity, SAN 127.0.0.1), made with
/// the `openssl` commands of the README ("Two machines").
fn make_certs(dir: &Path, names: &[&str]) {
    let sh = |args: &[&str]| {
        let out = std::process::Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .expect("openssl");
        assert!(
            out.status.success(),
            "openssl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    sh(&[
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=x2c-lab-ca",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
    ]);
    std::fs::write(
        dir.join("leaf.ext"),
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n",
    )
    .unwrap();
    for n in names {
        let (key, csr, pem) = (format!("{n}.key"), format!("{n}.csr"), format!("{n}.pem"));
        sh(&[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            &key,
            "-out",
            &csr,
            "-subj",
            &format!("/CN={n}"),
        ]);
        sh(&[
            "x509",
            "-req",
            "-in",
            &csr,
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            &pem,
            "-days",
            "2",
            "-extfile",
            "leaf.ext",
        ]);
    }
}

fn probe(args: &[&str]) -> serde_json::Value {
    let bin = Path::new(env!("CARGO_BIN_EXE_x2c")).with_file_name("x2c-probe");
    let mut c = std::process::Command::new(bin);
    c.args(args);
    let out = run_with_timeout(c, Duration::from_secs(60));
    last_json_line(&out)
}

/// TLS endpoints with mutual authentication and access control: a client without a
/// certificate cannot connect; one whose certificate the lab's CA signed but whose identity is
/// not a host of the set connects, yet can neither get a control vector to the actuator nor
/// read a frame. A host's own identity can (so the refusals are the access control's).
#[test]
fn over_tls_only_the_sets_hosts_can_drive_the_robot_or_read_frames() {
    let _machine = machine(Share::Whole);
    let [a, b, fa, fb] = free_ports::<4>();
    let dir = scratch("hosts-tls");
    make_certs(&dir, &["vision", "robot", "intruder", "lab-monitor"]);
    let pipeline = unique_pipeline("hosts-tls");
    let tls =
        |h: &str| format!("tls_ca = \"ca.pem\"\ntls_cert = \"{h}.pem\"\ntls_key = \"{h}.key\"\n");
    let text = format!(
        "[pipeline]\nname = \"{pipeline}\"\nmode = \"realtime\"\n\n[hosts.vision]\nzenoh = \"tls/127.0.0.1:{a}\"\nframes = \"tls/127.0.0.1:{fa}\"\n{}\n[hosts.robot]\nzenoh = \"tls/127.0.0.1:{b}\"\nframes = \"tls/127.0.0.1:{fb}\"\nmonitors = [\"lab-monitor\"]\n{}\n\
         [capture]\nhost = \"vision\"\nsource = \"synthetic\"\nfps = 20\nwidth = 64\nheight = 64\n\n[warp]\nhost = \"robot\"\nmode = \"passthrough\"\n\n\
         [regress]\nhost = \"vision\"\nmodel = {:?}\n\n[actuate]\nhost = \"robot\"\nsink = \"jsonl\"\nlog = {:?}\n",
        tls("vision"),
        tls("robot"),
        repo().join("models/x2c-untrained-tiny.onnx").display().to_string(),
        dir.join("actuate.jsonl").display().to_string(),
    );
    let cfg = dir.join("tls.toml");
    std::fs::write(&cfg, text).unwrap();
    let mut robot = up(&cfg, "robot", &[]);
    let mut vision = up(&cfg, "vision", &[]);
    let log = dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 20),
        "the set did not run over TLS\n{}",
        hosts_said(&cfg)
    );
    // Each bridge counts the other host once, with both of its sessions (control, frames) up.
    for h in ["robot", "vision"] {
        let s = status(&cfg, h);
        assert_eq!(s["bridges"][h]["peers"], 1, "{h}: {}", s["bridges"][h]);
    }
    let ca = dir.join("ca.pem").display().to_string();
    let cert = |n: &str| {
        (
            dir.join(format!("{n}.pem")).display().to_string(),
            dir.join(format!("{n}.key")).display().to_string(),
        )
    };
    let (vision_ep, robot_ep) = (format!("tls/127.0.0.1:{a}"), format!("tls/127.0.0.1:{b}"));
    // Frames cross on the hosts' frames endpoints (a session of their own): the refusals hold
    // there as well.
    let (vision_frames_ep, robot_frames_ep) =
        (format!("tls/127.0.0.1:{fa}"), format!("tls/127.0.0.1:{fb}"));
    let frames = format!("x2c/{pipeline}/frames");
    let controls = format!("x2c/{pipeline}/controls");

    // No certificate: no session, on either endpoint.
    for ep in [&robot_ep, &robot_frames_ep] {
        let r = probe(&[
            "--connect",
            ep,
            "--ca",
            &ca,
            "--put",
            &controls,
            "--for-ms",
            "500",
        ]);
        assert_eq!(r["connected"], false, "{ep}: {r}");
    }

    // A probe presenting `name`'s certificate of the lab's CA at `ep`, doing `what`.
    let as_identity = |name: &str, ep: &str, what: &[&str]| {
        let (c, k) = cert(name);
        let mut a = vec!["--connect", ep, "--ca", &ca, "--cert", &c, "--key", &k];
        a.extend_from_slice(what);
        probe(&a)
    };

    // The probes below are independent (each its own identity's session and window), so they
    // run at once: one 2 s window instead of eight in a row.
    let as_monitor = |ep: &str, what: &[&str]| as_identity("lab-monitor", ep, what);
    let actuator_telemetry = format!("x2c/{pipeline}/telemetry/actuate");
    let sub_frames: &[&str] = &["--sub", &frames, "--for-ms", "2000"];
    let put_controls: &[&str] = &["--put", &controls, "--count", "40", "--for-ms", "2000"];
    let telemetry_sub: &[&str] = &["--sub", &actuator_telemetry, "--for-ms", "2000"];
    let runs: [serde_json::Value; 8] = std::thread::scope(|s| {
        let runs = [
            s.spawn(|| as_identity("intruder", &robot_ep, put_controls)),
            s.spawn(|| as_identity("intruder", &vision_ep, sub_frames)),
            s.spawn(|| as_identity("intruder", &vision_frames_ep, sub_frames)),
            s.spawn(|| as_identity("robot", &vision_frames_ep, sub_frames)),
            s.spawn(|| as_monitor(&robot_ep, telemetry_sub)),
            s.spawn(|| as_monitor(&vision_ep, sub_frames)),
            s.spawn(|| as_monitor(&vision_frames_ep, sub_frames)),
            s.spawn(|| as_monitor(&robot_ep, put_controls)),
        ];
        runs.map(|r| r.join().expect("probe thread"))
    });
    let [i_put, i_vision, i_vision_frames, robot_frames, m_telemetry, m_vision, m_frames, m_put] =
        runs;

    // A certificate of the lab's CA, not a host of the set: connected, but nothing gets through.
    let r = i_put;
    assert_eq!(r["connected"], true, "{r}");
    assert_eq!(r["put"], 40, "{r}");
    for (ep, r) in [(&vision_ep, i_vision), (&vision_frames_ep, i_vision_frames)] {
        assert_eq!(r["connected"], true, "{ep}: {r}");
        assert_eq!(r["received"], 0, "the intruder read frames on {ep}: {r}");
    }

    // The same probe with the identity of the host that consumes frames (warp runs on the
    // robot) does read them: the refusal above is the access control's, not the probe's.
    let r = robot_frames;
    assert!(r["received"].as_u64().unwrap_or(0) > 0, "{r}");

    // The read-only monitoring identity reads telemetry, and nothing else: no frames, and its
    // control vectors move nothing.
    let r = m_telemetry;
    assert!(
        r["received"].as_u64().unwrap_or(0) > 0,
        "the monitor read no telemetry: {r}"
    );
    for (ep, r) in [(&vision_ep, m_vision), (&vision_frames_ep, m_frames)] {
        assert_eq!(r["connected"], true, "{ep}: {r}");
        assert_eq!(r["received"], 0, "the monitor read frames on {ep}: {r}");
    }
    let r = m_put;
    assert_eq!(r["put"], 40, "{r}");
    let lines_now = log_lines(&log).len();
    assert!(
        wait_until(Duration::from_secs(30), || log_lines(&log).len()
            > lines_now + 10),
        "the set stopped"
    );
    let hostile = log_lines(&log)
        .iter()
        .filter(|l| l["stream_id"] == 0xBAD)
        .count();
    assert_eq!(
        hostile, 0,
        "the intruder's or the monitor's vectors reached the actuator"
    );

    down_host(&cfg, "vision", &mut vision);
    down_host(&cfg, "robot", &mut robot);
}

/// `x2c swap regress` typed on the robot host swaps regress on the vision host, make before
/// break, lossless: every control vector reaches the actuator exactly once, in order, and the
/// model changes mid-stream.
#[test]
fn a_swap_of_regress_typed_on_the_robot_host_is_lossless_across_hosts() {
    let _machine = machine(Share::Whole);
    const N: usize = 200;
    let [a, b] = free_ports::<2>();
    let t = two_hosts("hosts-swap", "lossless", N as u64, 20.0, None, [a, b], "");
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let log = t.dir.join("actuate.jsonl");
    assert!(
        wait_until(Duration::from_secs(90), || log_lines(&log).len() >= 30),
        "vectors did not arrive"
    );
    let out = x2c()
        .args(["swap", "regress", "--host", "robot", "--model"])
        .arg(repo().join("models/x2c-default.onnx"))
        .arg("--set")
        .arg(&t.config)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "swap: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        wait_until(Duration::from_secs(120), || log_lines(&log).len() >= N),
        "only {} of {N} vectors arrived",
        log_lines(&log).len()
    );
    let lines = log_lines(&log);
    let seqs: Vec<u64> = lines.iter().map(|l| l["seq"].as_u64().unwrap()).collect();
    assert_eq!(
        seqs,
        (0..N as u64).collect::<Vec<_>>(),
        "every seq once, in order"
    );
    let mut models: Vec<&str> = lines
        .iter()
        .map(|l| l["model_id"].as_str().unwrap())
        .collect();
    models.dedup();
    assert_eq!(
        models.len(),
        2,
        "the model changed once mid-stream: {models:?}"
    );
    let st = status(&t.config, "vision");
    assert_eq!(st["stages"]["regress"]["generation"], 1, "{st}");

    // An e-stop typed on the vision host latches the robot host's actuator, acknowledged end
    // to end; once the robot host is gone it reports "not delivered".
    let estop = |extra: &[&str]| {
        let mut c = x2c();
        c.args(["estop", "--host", "vision", "--config"])
            .arg(&t.config)
            .args(extra);
        run_with_timeout(c, Duration::from_secs(60))
    };
    let out = estop(&[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("accepted by the actuator"));
    assert!(
        wait_until(Duration::from_secs(10), || {
            let o = x2c()
                .args(["monitor", "--json", "--once", "--host", "robot", "--config"])
                .arg(&t.config)
                .output()
                .unwrap();
            serde_json::from_slice::<serde_json::Value>(&o.stdout)
                .is_ok_and(|m| m["actuator"]["estop"] == true)
        }),
        "the actuator did not latch"
    );
    // A reset is only taken at the robot, where a person can see it.
    let refused = estop(&["--reset"]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("reset only on host robot"));
    let mut c = x2c();
    c.args(["estop", "--reset", "--host", "robot", "--config"])
        .arg(&t.config);
    assert!(run_with_timeout(c, Duration::from_secs(60))
        .status
        .success());
    down_host(&t.config, "robot", &mut robot);
    let out = estop(&[]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("NOT delivered"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    down_host(&t.config, "vision", &mut vision);
}

/// [`two_hosts`] with warp on the robot: frames cross both ways (captured ones to the robot,
/// warped ones back to regress), on each host's `frames` endpoint.
fn frames_cross(t: &TwoHosts, [a, b, fa, fb]: [u16; 4]) {
    let text = std::fs::read_to_string(&t.config)
        .unwrap()
        .replace("[warp]\nhost = \"vision\"", "[warp]\nhost = \"robot\"")
        .replace(
            &format!("zenoh = \"tcp/127.0.0.1:{a}\"\n"),
            &format!("zenoh = \"tcp/127.0.0.1:{a}\"\nframes = \"tcp/127.0.0.1:{fa}\"\n"),
        )
        .replace(
            &format!("zenoh = \"tcp/127.0.0.1:{b}\"\n"),
            &format!("zenoh = \"tcp/127.0.0.1:{b}\"\nframes = \"tcp/127.0.0.1:{fb}\"\n"),
        );
    std::fs::write(&t.config, text).unwrap();
}

/// The live processes `pid` started whose command line has `--frames-lane`: its bridge's
/// frames process (`x2c_bridge::lane`). A zombie (killed, not yet reaped) is not live.
fn frames_processes_of(pid: u32) -> Vec<u32> {
    x2c_shared::runtime::children_of_pid(pid)
        .into_iter()
        .filter(|c| {
            let cmd = std::fs::read(format!("/proc/{c}/cmdline")).unwrap_or_default();
            cmd.split(|&b| b == 0).any(|a| a == b"--frames-lane")
        })
        .filter(|&c| alive(c))
        .collect()
}

/// Each thread's scheduling policy and nice value (`/proc/<pid>/task/<tid>/stat`, fields
/// 41 and 19).
fn scheduling_of(pid: u32) -> Vec<(u32, i32)> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|t| {
            let f = stat_fields(&t.path().join("stat"))?;
            Some((f.get(41 - 3)?.parse().ok()?, f.get(19 - 3)?.parse().ok()?))
        })
        .collect()
}

/// The fields of a `/proc/.../stat` file after the command's closing parenthesis (the
/// command may hold spaces): field 3, the state, first. `None` if it cannot be read.
fn stat_fields(path: &std::path::Path) -> Option<Vec<String>> {
    let stat = std::fs::read_to_string(path).ok()?;
    Some(
        stat.rsplit_once(") ")?
            .1
            .split_whitespace()
            .map(str::to_string)
            .collect(),
    )
}

/// `pid` exists and is not a zombie.
fn alive(pid: u32) -> bool {
    stat_fields(std::path::Path::new(&format!("/proc/{pid}/stat")))
        .and_then(|f| f.first().map(|state| state != "Z"))
        .unwrap_or(false)
}

/// Where frames cross, each bridge carries them in a process of its own (`x2c_bridge::lane`)
/// that lives and dies with it: the frames process SIGKILLed fails its bridge, which its
/// supervisor restarts with a new one; the bridge SIGKILLed takes its frames process with it
/// (nothing left holding the frames endpoint), and the restarted pair carries frames again.
/// Each time the set goes on: vectors made from frames that crossed both ways reach the
/// actuator.
#[test]
fn the_frames_lanes_process_lives_and_dies_with_its_bridge() {
    let _machine = machine(Share::Whole);
    let ports = free_ports::<4>();
    let t = two_hosts(
        "hosts-lane",
        "realtime",
        1_000_000,
        20.0,
        None,
        [ports[0], ports[1]],
        "",
    );
    frames_cross(&t, ports);
    // The robot's frames lane at the default priority (SCHED_IDLE), the vision's at a nice
    // value.
    let text = std::fs::read_to_string(&t.config).unwrap();
    std::fs::write(
        &t.config,
        text.replace("[hosts.vision]\n", "[hosts.vision]\nframes_priority = 19\n"),
    )
    .unwrap();
    let mut robot = up(&t.config, "robot", &[]);
    let mut vision = up(&t.config, "vision", &[]);
    let log = t.dir.join("actuate.jsonl");
    let more_vectors = |than: usize, what: &str| {
        assert!(
            wait_until(Duration::from_secs(90), || log_lines(&log).len()
                >= than + 20),
            "{what}: no more vectors reached the actuator\n{}",
            hosts_said(&t.config)
        );
    };
    more_vectors(0, "at the start");
    let bridge = |host: &str| {
        status(&t.config, host)["bridges"][host]["pid"]
            .as_u64()
            .unwrap_or(0) as u32
    };
    let kill = |pid: u32| {
        // SAFETY: kill(2) on a pid of this test's own set.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    };
    // A new bridge (not `old`) with its one frames process.
    let restarted = |host: &str, old: u32| {
        let mut pair = (0, 0);
        let ok = wait_until(Duration::from_secs(60), || {
            let b = bridge(host);
            let f = frames_processes_of(b);
            pair = (b, f.first().copied().unwrap_or(0));
            b != 0 && b != old && f.len() == 1
        });
        assert!(
            ok,
            "{host}: no new bridge with its frames process: {pair:?}\n{}",
            hosts_said(&t.config)
        );
        pair
    };

    // A host's bridge and its one frames process.
    let pair_of = |host: &str| {
        let b = bridge(host);
        let lanes = frames_processes_of(b);
        assert_eq!(
            lanes.len(),
            1,
            "{host}: the bridge {b} has no frames process"
        );
        (b, lanes[0])
    };

    // 0. Each frames process, every thread of it (Zenoh's workers start after it lowered
    // itself), at its host's priority; its bridge's at the normal one.
    let (robot_bridge, robot_lane) = pair_of("robot");
    let (vision_bridge, vision_lane) = pair_of("vision");
    let sched = [robot_lane, robot_bridge, vision_lane, vision_bridge].map(scheduling_of);
    assert!(
        sched.iter().all(|s| s.len() > 1),
        "threads of each process: {sched:?}"
    );
    let all = |s: &[(u32, i32)], want: (u32, i32)| s.iter().all(|&t| t == want);
    assert!(
        all(&sched[0], (libc::SCHED_IDLE as u32, 0))
            && all(&sched[1], (libc::SCHED_OTHER as u32, 0))
            && all(&sched[2], (libc::SCHED_OTHER as u32, 19))
            && all(&sched[3], (libc::SCHED_OTHER as u32, 0)),
        "(policy, nice) of each thread: robot frames {:?}, bridge {:?}; vision frames {:?}, bridge {:?}",
        sched[0],
        sched[1],
        sched[2],
        sched[3]
    );

    // 1. The robot's frames process dies: its bridge goes too, and comes back with a new one.
    let n = log_lines(&log).len();
    kill(robot_lane);
    let (robot_bridge2, robot_lane2) = restarted("robot", robot_bridge);
    more_vectors(n, "after the robot's frames process was killed");

    // 2. The vision bridge dies: its frames process goes with it, and both come back.
    let n = log_lines(&log).len();
    kill(vision_bridge);
    assert!(
        wait_until(Duration::from_secs(30), || !alive(vision_lane)),
        "the vision bridge's frames process {vision_lane} outlived it"
    );
    let (vision_bridge2, vision_lane2) = restarted("vision", vision_bridge);
    more_vectors(n, "after the vision bridge was killed");
    println!(
        "frames lane: robot bridge {robot_bridge} (frames {}) -> {robot_bridge2} ({robot_lane2}) after its frames process's SIGKILL; vision bridge {vision_bridge} (frames {}, gone with it) -> {vision_bridge2} ({vision_lane2}); {} vectors at the actuator",
        robot_lane,
        vision_lane,
        log_lines(&log).len()
    );
    down_host(&t.config, "vision", &mut vision);
    down_host(&t.config, "robot", &mut robot);
    assert!(
        !alive(vision_lane2) && !alive(robot_lane2),
        "a frames process outlived `x2c down`"
    );
}
