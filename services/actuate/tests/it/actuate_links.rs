//! End to end over pseudo-terminal pairs: the actuator binary writes to the slave side, the
//! test reads the master side the way a robot would.
//!
//! * replay -> binary serial frames and SLCAN frames decode back to the commanded ticks;
//! * the live stage: a second writer on the same device is refused; a restarted (SIGKILLed)
//!   actuator continues from the persisted command; a latched e-stop survives a restart and
//!   only a reset clears it.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};
use x2c_actuate::profile::Profile;
use x2c_actuate::wire::{self, BinaryDecoder, CanData, WireFrame};
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{
    fixed_str, ControlKind, ControlMsg, ControlRequest, Stage, StageTimes, ACT_COLD_START,
    ACT_ESTOP, ACT_LINK_UP, ALL_VALID,
};
use x2c_shared::schema::index_of;
use x2c_shared::time::monotonic_ns;

fn actuate() -> Command {
    Command::new(env!("CARGO_BIN_EXE_x2c-actuate"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("x2c-act-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A pty pair; the test keeps the slave open too, so the master never sees a hang-up while
/// the actuator restarts.
struct Pty {
    slave_path: String,
    _slave: TTYPort,
    bytes: Arc<Mutex<Vec<u8>>>,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Pty {
    fn open() -> Pty {
        let (mut master, slave) = TTYPort::pair().expect("pty pair");
        let slave_path = slave.name().expect("slave name");
        master.set_timeout(Duration::from_millis(20)).unwrap();
        let bytes = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (b, s) = (bytes.clone(), stop.clone());
        let reader = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while !s.load(Ordering::Relaxed) {
                match master.read(&mut buf) {
                    Ok(n) if n > 0 => b.lock().unwrap().extend_from_slice(&buf[..n]),
                    _ => {}
                }
            }
        });
        Pty {
            slave_path,
            _slave: slave,
            bytes,
            stop,
            reader: Some(reader),
        }
    }

    fn snapshot(&self) -> Vec<u8> {
        self.bytes.lock().unwrap().clone()
    }

    fn frames(&self) -> Vec<WireFrame> {
        BinaryDecoder::default().push(&self.snapshot())
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

/// Ticks of a replay's JSONL output, canonical order.
fn read_ticks(path: &Path) -> Vec<(f64, Vec<f64>)> {
    let names: Vec<&str> = x2c_shared::schema::names().collect();
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let c = &v["controls"];
            (
                v["t_ms"].as_f64().unwrap(),
                names.iter().map(|n| c[n].as_f64().unwrap()).collect(),
            )
        })
        .collect()
}

/// A replay input: the jaw and head move, with junk mixed in.
fn write_replay_input(path: &Path) {
    let mut s = String::new();
    for k in 0..60 {
        let t = k * 33;
        let jaw = if k % 10 == 3 {
            "\"NaN\"".to_string()
        } else {
            format!("{}", 0.2 + 0.01 * k as f64)
        };
        let yaw = if k % 7 == 0 {
            "1e30".to_string()
        } else {
            format!("{}", 0.3 * ((k as f64) / 9.0).sin())
        };
        s += &format!("{{\"t_ms\": {t}, \"controls\": {{\"Jaw Pitch\": {jaw}, \"Head Yaw\": {yaw}, \"Gaze Target Phi\": \"-Infinity\"}}}}\n");
    }
    std::fs::write(path, s).unwrap();
}

fn assert_matches_ticks(p: &Profile, frame: &WireFrame, tick: &[f64]) {
    let values = frame.values(p).expect("30 channels");
    for (i, (v, want)) in values.iter().zip(tick).enumerate() {
        assert!(
            (v - want).abs() <= 0.5 / p.limits[i].scale + 1e-12,
            "seq {} {}: wire {v} vs commanded {want}",
            frame.seq,
            p.limits[i].name
        );
    }
}

#[test]
fn replayed_binary_frames_and_ascii_lines_decode_back_to_the_commanded_values() {
    let dir = scratch("bin");
    let pty = Pty::open();
    let pty_ascii = Pty::open();
    let input = dir.join("in.jsonl");
    write_replay_input(&input);
    let out = dir.join("out.jsonl");
    let st = actuate()
        .arg("--replay")
        .arg(&input)
        .arg("--sink")
        .arg(format!("jsonl:{}", out.display()))
        .arg("--sink")
        .arg(format!("serial:{}", pty.slave_path))
        .arg("--sink")
        .arg(format!("serial:{}?mode=ascii", pty_ascii.slave_path))
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let ticks = read_ticks(&out);
    // Inputs span 0..1947 ms: ticks every 20 ms up to the first one at or after 1947 ms.
    assert_eq!(ticks.len(), 99, "ticks at 0, 20, ..., 1960 ms");
    assert_eq!(ticks[98].0, 1960.0);
    std::thread::sleep(Duration::from_millis(200));
    let frames = pty.frames();
    assert_eq!(frames.len(), ticks.len(), "one frame per tick");
    let p = Profile::default_profile();
    for (k, (f, (_, tick))) in frames.iter().zip(&ticks).enumerate() {
        assert_eq!(f.seq as usize, k);
        assert_matches_ticks(&p, f, tick);
    }
    let text = String::from_utf8(pty_ascii.snapshot()).unwrap();
    let lines: Vec<&str> = text.split_inclusive("\r\n").collect();
    assert_eq!(lines.len(), ticks.len(), "one line per tick");
    for (k, (line, (_, tick))) in lines.iter().zip(&ticks).enumerate() {
        let f = wire::decode_ascii(line).unwrap();
        assert_eq!(f.seq as usize, k);
        assert_matches_ticks(&p, &f, tick);
    }
    // The trajectory really moved (not a test of a constant).
    let jp = index_of("Jaw Pitch").unwrap();
    assert!(ticks[98].1[jp] < 0.9 && ticks[0].1[jp] > 0.9);
}

#[test]
fn replayed_slcan_frames_decode_back_to_the_commanded_values() {
    let dir = scratch("slcan");
    let pty = Pty::open();
    let input = dir.join("in.jsonl");
    write_replay_input(&input);
    let out = dir.join("out.jsonl");
    let st = actuate()
        .arg("--replay")
        .arg(&input)
        .args(["--rate", "100"])
        .arg("--sink")
        .arg(format!("jsonl:{}", out.display()))
        .arg("--sink")
        .arg(format!(
            "slcan:{}?bitrate=1000000&baud=3000000",
            pty.slave_path
        ))
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let ticks = read_ticks(&out);
    std::thread::sleep(Duration::from_millis(200));
    let text = String::from_utf8(pty.snapshot()).unwrap();
    let cmds: Vec<&str> = text.split('\r').filter(|c| !c.is_empty()).collect();
    assert_eq!(
        &cmds[..3],
        &["C", "S8", "O"],
        "adapter set-up: close, 1 Mbit/s, open"
    );
    assert_eq!(cmds.last(), Some(&"C"), "closed after the last frame");
    let frames: Vec<CanData> = cmds[3..cmds.len() - 1]
        .iter()
        .map(|c| wire::slcan_decode(c).unwrap())
        .collect();
    assert_eq!(frames.len(), ticks.len() * 10, "10 CAN frames per tick");
    let p = Profile::default_profile();
    for (k, (group, (_, tick))) in frames.chunks(10).zip(&ticks).enumerate() {
        let f = wire::decode_can(group, wire::CAN_BASE_ID, 30).unwrap();
        assert_eq!(f.seq, (k as u16) & 0xFF);
        assert_matches_ticks(&p, &f, tick);
    }
}

#[test]
fn a_link_too_slow_for_the_rate_is_refused_at_start() {
    let dir = scratch("slow");
    let input = dir.join("in.jsonl");
    write_replay_input(&input);
    let st = actuate()
        .arg("--replay")
        .arg(&input)
        .args(["--rate", "500", "--sink", "serial:/dev/null?baud=115200"])
        .output()
        .unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        err.contains("cannot carry 500 Hz") && err.contains("115200"),
        "{err}"
    );
}

// ---- the live stage ----

struct Live {
    dir: PathBuf,
    pipeline: String,
    config: PathBuf,
    /// The test process opens the actuator's domain too (`Live::bus`) and may end last in it.
    _sweep: x2c_shared::bus::sweep::SweepOnDrop,
}

impl Live {
    fn new(name: &str, link: &str) -> Live {
        let dir = scratch(name);
        let pipeline = format!("it-act-{name}-{}", std::process::id() % 100_000);
        let config = dir.join("pipeline.toml");
        std::fs::write(
            &config,
            format!(
                "[pipeline]\nname = \"{pipeline}\"\nmode = \"realtime\"\n\n[capture]\nsource = \"synthetic\"\nfps = 30\n\n[warp]\nmode = \"passthrough\"\n\n[regress]\nmodel = \"unused.onnx\"\n\n[actuate]\nsink = \"jsonl\"\nlog = \"actuate.jsonl\"\nlink = \"{link}\"\nstate_file = \"actuate.state\"\nrate_hz = 50\n"
            ),
        )
        .unwrap();
        Live {
            dir,
            _sweep: x2c_shared::bus::sweep::SweepOnDrop(pipeline.clone()),
            pipeline,
            config,
        }
    }

    fn start(&self, tag: &str) -> (Child, PathBuf) {
        let err = self.dir.join(format!("stderr-{tag}.txt"));
        let child = actuate()
            .arg("--config")
            .arg(&self.config)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&err).unwrap())
            .spawn()
            .unwrap();
        (child, err)
    }

    fn bus(&self) -> Bus {
        Bus::open(
            &self.pipeline,
            "it-control",
            DeliveryMode::Realtime,
            Duration::from_secs(1),
        )
        .unwrap()
    }
}

fn wait_until(limit: Duration, mut f: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < limit {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

fn stop(mut c: Child) -> std::process::ExitStatus {
    // SAFETY: kill on our own child's pid.
    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    let start = Instant::now();
    loop {
        if let Ok(Some(s)) = c.try_wait() {
            return s;
        }
        if start.elapsed() > Duration::from_secs(10) {
            let _ = c.kill();
            panic!("actuator did not stop on SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn kill9(mut c: Child) {
    let _ = c.kill();
    let _ = c.wait();
}

/// Publishes a fixed pose at ~100 Hz until dropped.
struct Publisher {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Publisher {
    fn start(live: &Live, pose: [f32; 30]) -> Publisher {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let pipeline = live.pipeline.clone();
        let thread = std::thread::spawn(move || {
            let bus = Bus::open(
                &pipeline,
                "it-publisher",
                DeliveryMode::Realtime,
                Duration::from_secs(1),
            )
            .unwrap();
            let tx = bus.sender::<ControlMsg>(&bus.names().controls()).unwrap();
            let mut seq = 0;
            while !s.load(Ordering::Relaxed) {
                let now = monotonic_ns();
                let _ = tx.send(ControlMsg {
                    stream_id: 42,
                    seq,
                    capture_ns: now,
                    stages: [StageTimes {
                        recv_ns: now,
                        done_ns: now,
                    }; 4],
                    values: pose,
                    valid_mask: ALL_VALID,
                    flags: 0,
                    model_id: fixed_str("it-pose"),
                });
                seq += 1;
                std::thread::sleep(Duration::from_millis(10));
            }
        });
        Publisher {
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for Publisher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn pose() -> [f32; 30] {
    let mut v = x2c_shared::schema::neutral();
    v[index_of("Head Yaw").unwrap()] = 0.3;
    v[index_of("Jaw Pitch").unwrap()] = 0.2;
    v
}

#[test]
fn live_second_writer_refused_and_restart_resumes_from_the_persisted_command() {
    let pty = Pty::open();
    let live = Live::new("resume", &format!("serial:{}", pty.slave_path));
    let p = Profile::default_profile();
    let hy = index_of("Head Yaw").unwrap();
    let (a, a_err) = live.start("a");
    assert!(
        wait_until(Duration::from_secs(10), || pty.frames().len() > 5),
        "no frames from the first actuator: {}",
        std::fs::read_to_string(&a_err).unwrap_or_default()
    );
    assert!(std::fs::read_to_string(&a_err)
        .unwrap()
        .contains("cold start from neutral"));
    // Every tick is a frame even without input (heartbeat), at neutral.
    let f = pty.frames();
    assert!(f.iter().all(|f| (f.values(&p).unwrap()[hy]).abs() < 1e-4));

    // A second writer on the same robot is refused with a clear error.
    let other = Live::new("resume-2", &format!("serial:{}", pty.slave_path));
    let out = Command::new(env!("CARGO_BIN_EXE_x2c-actuate"))
        .arg("--config")
        .arg(&other.config)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("already driven by another writer"), "{err}");

    // Move the head; kill the actuator mid-motion (no stop sequence).
    let publisher = Publisher::start(&live, pose());
    assert!(wait_until(Duration::from_secs(10), || {
        pty.frames()
            .last()
            .is_some_and(|f| f.values(&p).unwrap()[hy] > 0.12)
    }));
    kill9(a);
    std::thread::sleep(Duration::from_millis(100));
    let before = pty.frames();
    let last_a = before.last().unwrap().values(&p).unwrap();
    assert!(
        last_a[hy] > 0.12 && last_a[hy] < 0.3 - 0.01,
        "mid-motion: {}",
        last_a[hy]
    );

    let (b, b_err) = live.start("b");
    assert!(wait_until(Duration::from_secs(10), || pty.frames().len()
        > before.len() + 5));
    let log = std::fs::read_to_string(&b_err).unwrap();
    assert!(log.contains("resuming from"), "{log}");
    let first_b = pty.frames()[before.len()].values(&p).unwrap();
    // A cold start would be at 0; the persisted command is at most a few ticks past the last
    // frame the robot saw (the writer thread may not have sent the newest before the kill).
    let tick = p.limits[hy].max_velocity * 0.02;
    eprintln!(
        "head yaw: last frame before SIGKILL {:.4} rad, first frame after restart {:.4} rad (one tick moves <= {tick:.4})",
        last_a[hy], first_b[hy]
    );
    assert!(
        (first_b[hy] - last_a[hy]).abs() <= 3.0 * tick + 1e-3,
        "restart jumped: last {} first {}",
        last_a[hy],
        first_b[hy]
    );
    drop(publisher);
    assert!(stop(b).success());
    let log = std::fs::read_to_string(live.dir.join("actuate.jsonl")).unwrap();
    let stop_line: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert_eq!(stop_line["event"], "stop");
    assert_eq!(
        stop_line["reached_neutral"], true,
        "SIGTERM eases to neutral: {stop_line}"
    );
    let last = pty.frames().last().unwrap().values(&p).unwrap();
    assert!(
        last[hy].abs() < 1e-4,
        "the last frame is neutral: {}",
        last[hy]
    );
}

#[test]
fn live_estop_latches_survives_a_restart_and_clears_only_on_reset() {
    let pty = Pty::open();
    let live = Live::new("estop", &format!("serial:{}", pty.slave_path));
    let p = Profile::default_profile();
    let hy = index_of("Head Yaw").unwrap();
    let (a, _) = live.start("a");
    let _publisher = Publisher::start(&live, pose());
    assert!(wait_until(Duration::from_secs(10), || {
        pty.frames()
            .last()
            .is_some_and(|f| f.values(&p).unwrap()[hy] > 0.05)
    }));
    let bus = live.bus();
    let resp = bus
        .control_request(
            Stage::Actuate,
            ControlRequest::new(ControlKind::EStop, 0, 0),
            Duration::from_secs(3),
        )
        .unwrap()
        .expect("the actuator answers");
    assert_eq!(resp.ok, 1);
    assert!(wait_until(Duration::from_secs(2), || pty
        .frames()
        .last()
        .is_some_and(|f| f.flags & 1 != 0)));
    std::thread::sleep(Duration::from_millis(200));
    let frames = pty.frames();
    let first = frames.iter().position(|f| f.flags & 1 != 0).unwrap();
    let held = frames[first].counts.clone();
    eprintln!(
        "e-stop latched at frame {}: head yaw held at {:.4} rad while the input asks 0.3",
        frames[first].seq,
        frames[first].values(&p).unwrap()[hy]
    );
    assert!(
        frames[first..].iter().all(|f| f.counts == held),
        "held at once, input ignored"
    );
    // The monitor's view (telemetry/commands) says the same.
    let status = bus.actuator_telemetry_receiver().unwrap();
    let mut seen = None;
    assert!(wait_until(Duration::from_secs(3), || {
        seen = status.latest().unwrap();
        seen.is_some_and(|t| t.flags & ACT_ESTOP != 0)
    }));
    let t = seen.unwrap();
    assert!(
        t.flags & ACT_LINK_UP != 0 && t.flags & ACT_COLD_START != 0,
        "flags {:#x}",
        t.flags
    );
    let held_values = frames[first].values(&p).unwrap();
    assert!((t.command[hy] as f64 - held_values[hy]).abs() < 1e-3);
    assert_eq!(t.safety_max[hy], p.limits[hy].safe_max as f32);
    kill9(a);

    let (b, b_err) = live.start("b");
    let n = pty.frames().len();
    assert!(wait_until(Duration::from_secs(10), || pty.frames().len() > n + 20));
    let log = std::fs::read_to_string(&b_err).unwrap();
    assert!(log.contains("E-STOP LATCHED"), "{log}");
    let after = pty.frames();
    assert!(
        after[n..]
            .iter()
            .all(|f| f.flags & 1 != 0 && f.counts == held),
        "the latch survived the restart, input still flowing"
    );
    let resp = bus
        .control_request(
            Stage::Actuate,
            ControlRequest::new(ControlKind::Reset, 0, 0),
            Duration::from_secs(3),
        )
        .unwrap()
        .expect("the actuator answers");
    assert_eq!(resp.ok, 1);
    assert!(
        wait_until(Duration::from_secs(5), || {
            pty.frames()
                .last()
                .is_some_and(|f| f.flags & 1 == 0 && f.values(&p).unwrap()[hy] > 0.29)
        }),
        "after the reset the robot follows the input again"
    );
    assert!(stop(b).success());
}

/// An actuator that is SIGKILLed when dropped, so a failing assertion leaves nothing running.
struct KillOnDrop(Option<Child>);

impl KillOnDrop {
    fn take(&mut self) -> Child {
        self.0.take().expect("still owned")
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if let Some(c) = self.0.take() {
            kill9(c);
        }
    }
}

/// Newest actuator telemetry, waiting until `ok` holds for it (or `limit` passes): `Err` says
/// which was seen last, for the failure message.
fn actuator_telemetry_until(
    bus: &Bus,
    limit: Duration,
    mut ok: impl FnMut(&x2c_shared::msg::ActuatorTelemetry) -> bool,
) -> Result<x2c_shared::msg::ActuatorTelemetry, String> {
    let rx = bus.actuator_telemetry_receiver().unwrap();
    let mut last = None;
    let hit = wait_until(limit, || {
        if let Some(t) = rx.latest().unwrap() {
            last = Some(t);
        }
        last.as_ref().is_some_and(&mut ok)
    });
    match last {
        Some(t) if hit => Ok(t),
        _ => Err(format!("{last:?}")),
    }
}

/// A serial port that nobody reads: the pty's buffer fills, every write times out, the link
/// reopens at once and times out again. Telemetry must say the robot gets nothing - link
/// `stalled`, no frames written per second - not "link up".
#[test]
fn a_serial_port_nobody_reads_shows_as_stalled_with_no_frames_written() {
    // Both ends stay open and nobody ever reads the master.
    let (_master, slave) = TTYPort::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave name");
    let live = Live::new("stall", &format!("serial:{slave_path}"));
    let (a, err) = live.start("a");
    let mut a = KillOnDrop(Some(a));
    let bus = live.bus();
    let _input = Publisher::start(&live, pose());
    let t = actuator_telemetry_until(&bus, Duration::from_secs(30), |t| {
        t.link_state == x2c_shared::msg::LINK_STALLED && t.link_errors >= 2 && t.ticks > 100
    });
    let log = std::fs::read_to_string(&err).unwrap();
    let t = t.unwrap_or_else(|last| panic!("never reported stalled (last {last}); stderr:\n{log}"));
    assert_eq!(t.flags & ACT_LINK_UP, 0, "not `link up`: {:#x}", t.flags);
    // Rate over the last telemetry period: nothing reaches the robot.
    let t2 = actuator_telemetry_until(&bus, Duration::from_secs(5), |u| {
        u.published_ns > t.published_ns && u.link_state == x2c_shared::msg::LINK_STALLED
    })
    .unwrap_or_else(|last| panic!("not still stalled: {last}"));
    assert!(
        t2.link_frames_hz < 1.0,
        "frames written per second: {}",
        t2.link_frames_hz
    );
    assert!(t2.ticks > t.ticks, "the tick loop goes on");
    kill9(a.take());
    // The repeated failure is reported, not once per reconnect.
    let log = std::fs::read_to_string(&err).unwrap();
    let lines = log.lines().filter(|l| l.contains("reconnecting")).count();
    assert!(lines >= 1, "{log}");
    assert!(
        (lines as u64) < t2.link_errors.max(2),
        "rate-limited: {lines} lines for {} errors",
        t2.link_errors
    );
}

/// A tmpfs of 64 KiB mounted for the test, unmounted on drop.
struct TinyFs(PathBuf);

impl TinyFs {
    fn mount(dir: &Path) -> TinyFs {
        std::fs::create_dir_all(dir).unwrap();
        let st = Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
            .arg(dir)
            .status()
            .expect("mount runs");
        assert!(
            st.success(),
            "mounting a tmpfs needs root (CI runs as root)"
        );
        TinyFs(dir.to_path_buf())
    }
}

impl Drop for TinyFs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// The JSONL log's disk fills: the robot is still driven correctly and the telemetry says so
/// (frames out and their rate go on, the link is up), with the log's failure as its own state.
#[test]
fn a_full_disk_under_the_log_is_its_own_state_and_the_control_counters_go_on() {
    let live = Live::new("logfull", "sim");
    let fs = TinyFs::mount(&live.dir.join("logfs"));
    let log = fs.0.join("actuate.jsonl");
    let text = std::fs::read_to_string(&live.config).unwrap().replace(
        "log = \"actuate.jsonl\"",
        &format!("log = {:?}", log.display().to_string()),
    );
    std::fs::write(&live.config, text).unwrap();
    let (a, err) = live.start("a");
    let mut a = KillOnDrop(Some(a));
    let bus = live.bus();
    let _input = Publisher::start(&live, pose());
    let t = actuator_telemetry_until(&bus, Duration::from_secs(60), |t| {
        t.flags & x2c_shared::msg::ACT_LOG_FAILED != 0 && t.log_errors > 10
    });
    let stderr = std::fs::read_to_string(&err).unwrap();
    let t = t.unwrap_or_else(|last| {
        panic!("log failure never reported (last {last}); stderr:\n{stderr}")
    });
    assert_eq!(
        t.link_state,
        x2c_shared::msg::LINK_UP,
        "the robot still gets its frames"
    );
    assert!(t.flags & ACT_LINK_UP != 0);
    // The stage's counters: vectors keep being commanded while the log fails.
    let tel = bus.telemetry_receiver(Stage::Actuate).unwrap();
    let mut first = None;
    assert!(wait_until(Duration::from_secs(5), || {
        first = tel.latest().unwrap().or(first);
        first.is_some()
    }));
    let first = first.unwrap();
    let mut later = None;
    assert!(
        wait_until(Duration::from_secs(10), || {
            if let Some(t) = tel.latest().unwrap() {
                later = Some(t);
            }
            later.is_some_and(|l| l.frames_out > first.frames_out + 50 && l.rate_out_hz > 10.0)
        }),
        "frames out stalled with the log: first {first:?}, later {later:?}"
    );
    let fs_used = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
    assert!(fs_used <= 64 * 1024, "the log could not grow past the disk");
    stop(a.take());
}

/// A process that made a node and ended leaves nothing in /dev/shm once it was the last of its
/// pipeline (`x2c_shared::bus::sweep`, run by `exit::main`): before, each such run left
/// iceoryx2's global management segment behind, one file per pipeline name ever used.
#[test]
fn a_process_that_ends_last_in_its_pipeline_leaves_no_shared_memory() {
    let pipeline = format!("it-act-sweep-{}", std::process::id());
    let dir = scratch("sweep");
    let cfg = dir.join("p.toml");
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nname = \"{pipeline}\"\nmode = \"lossless\"\n\n[capture]\nsource = \"synthetic\"\nfps = 30\n"
        ),
    )
    .unwrap();
    // No actuator runs: the request opens a node, waits for its answer in vain and exits 1.
    let out = actuate()
        .arg("--estop")
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| x2c_shared::bus::is_shm_of(n, &pipeline))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm: {left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
