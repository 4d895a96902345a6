//! Helpers for the integration tests: they start the real binaries as processes. Each test uses
//! its own pipeline name so tests can run in parallel.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// A started `x2c up` that is stopped (SIGTERM, then SIGKILL) if the test panics, so a failed
/// test never leaves a pipeline running (its stages follow through their parent-death signal).
pub struct KillOnDrop(pub std::process::Child);

impl std::ops::Deref for KillOnDrop {
    type Target = std::process::Child;
    fn deref(&self) -> &std::process::Child {
        &self.0
    }
}

impl std::ops::DerefMut for KillOnDrop {
    fn deref_mut(&mut self) -> &mut std::process::Child {
        &mut self.0
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            // SAFETY: kill(2) on a pid this test started; no memory is involved.
            unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(15) {
                if matches!(self.0.try_wait(), Ok(Some(_))) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

pub fn x2c() -> Command {
    Command::new(env!("CARGO_BIN_EXE_x2c"))
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn fixture_model(name: &str) -> PathBuf {
    repo().join("tests/fixtures/models").join(name)
}

/// A pipeline name of this test run alone: runs on one host (two checkouts, say) must not
/// open each other's services.
///
/// Every test file is a module of one binary (one process), so a name may be taken once.
pub fn unique_pipeline(name: &str) -> String {
    claim("pipeline", name);
    format!("it-{name}-{}", std::process::id())
}

/// Panics if `name` was already taken for `what` in this process: two tests sharing a
/// pipeline or a scratch folder would open each other's services or delete each other's files.
fn claim(what: &str, name: &str) {
    static TAKEN: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let key = format!("{what}:{name}");
    let mut taken = TAKEN.lock().unwrap_or_else(|e| e.into_inner());
    assert!(
        !taken.contains(&key),
        "two tests use the {what} name {name:?}"
    );
    taken.push(key);
}

/// A test's own folder under the temp dir, made empty; removed when the guard drops unless the
/// thread is panicking, so a passing run leaves nothing in /tmp and a failing test leaves its
/// files (configs, logs, recordings) for whoever reads the failure.
pub fn scratch(name: &str) -> Scratch {
    claim("scratch", name);
    let d = std::env::temp_dir().join(format!("x2c-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Scratch(d)
}

/// See [`scratch`]. Declare it before the processes that write into it: locals drop in
/// reverse order, so they are stopped before their folder goes.
pub struct Scratch(PathBuf);

impl Scratch {
    /// For a folder that outlives any one test (shared through a `static`, which never drops):
    /// removed when the test binary exits, whatever the outcome (what it holds is remade by
    /// the next run).
    pub fn until_exit(self) -> PathBuf {
        extern "C" fn remove_all() {
            let dirs = AT_EXIT.lock().map(|d| d.clone()).unwrap_or_default();
            for d in dirs {
                let _ = std::fs::remove_dir_all(d);
            }
        }
        let d = self.0.clone();
        std::mem::forget(self);
        let mut dirs = AT_EXIT.lock().unwrap_or_else(|e| e.into_inner());
        if dirs.is_empty() {
            // SAFETY: registers a plain function, run once by exit(3) after every test.
            unsafe { libc::atexit(remove_all) };
        }
        dirs.push(d.clone());
        d
    }
}

static AT_EXIT: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// Writes a pipeline config and returns its path.
pub fn write_config(
    dir: &Path,
    pipeline: &str,
    model: &Path,
    frames: u64,
    fps: f64,
    mode: &str,
) -> PathBuf {
    write_config_with(dir, pipeline, model, frames, fps, mode, "")
}

/// Like [`write_config`], with extra TOML appended (e.g. a `[supervisor]` section).
pub fn write_config_with(
    dir: &Path,
    pipeline: &str,
    model: &Path,
    frames: u64,
    fps: f64,
    mode: &str,
    extra: &str,
) -> PathBuf {
    let text = format!(
        "[pipeline]\nname = \"{pipeline}\"\nmode = \"{mode}\"\n\n[capture]\nsource = \"synthetic\"\nfps = {fps}\nwidth = 128\nheight = 128\nframes = {frames}\n\n[warp]\nmode = \"passthrough\"\n\n[regress]\nmodel = {:?}\n\n[actuate]\nsink = \"jsonl\"\nlog = {:?}\n",
        model.display().to_string(),
        dir.join("actuate.jsonl").display().to_string()
    ) + extra;
    let p = dir.join("pipeline.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Runs a command to completion with a time limit (panics past it).
pub fn run_with_timeout(mut cmd: Command, limit: Duration) -> Output {
    use std::process::Stdio;
    let child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(limit) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            // SAFETY: kill(2) on a pid this test started; no memory is involved.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
            panic!("command did not finish within {limit:?}");
        }
    }
}

pub fn alive(pid: u32) -> bool {
    // A zombie still answers kill(0); look at /proc state as well.
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    let state = stat
        .rsplit(')')
        .next()
        .and_then(|s| s.split_whitespace().next())
        .unwrap_or("");
    state != "Z" && state != "X"
}

/// Pids of processes whose command line mentions `needle`.
pub fn processes_mentioning(needle: &str) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        if pid == std::process::id() {
            continue;
        }
        if let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) {
            if String::from_utf8_lossy(&cmd).contains(needle) && alive(pid) {
                out.push(pid);
            }
        }
    }
    out
}

/// Shared-memory objects the pipeline left in /dev/shm: none once its set has stopped, not
/// even iceoryx2's global management segment (`x2c::cleanup::remove_leftovers`).
pub fn stale_shm(pipeline: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| x2c_shared::bus::is_shm_of(n, pipeline))
        .collect()
}

/// The pipeline's runtime directory (`x2c_shared::config::runtime_dir`).
pub fn runtime_dir(pipeline: &str) -> PathBuf {
    x2c_shared::config::runtime_dir(pipeline)
}

pub fn wait_until(limit: Duration, mut f: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < limit {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}

/// Parses the actuator's JSONL log: (stream_id, seq, command) per received vector.
pub fn read_log(path: &Path) -> Vec<(u64, u64, Vec<f64>)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let seq = v.get("seq")?.as_u64()?;
            let cmd = v["command"]
                .as_array()?
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            Some((v["stream_id"].as_u64().unwrap(), seq, cmd))
        })
        .collect()
}

pub fn last_json_line(out: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().unwrap_or_else(|| {
        panic!(
            "no output; stderr: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    serde_json::from_str(line).unwrap_or_else(|e| panic!("last line is not JSON ({e}): {line}"))
}

/// Starts `x2c up --config cfg` (output discarded), killed when dropped.
pub fn spawn_up(cfg: &Path) -> KillOnDrop {
    use std::process::Stdio;
    x2c()
        .arg("up")
        .arg("--config")
        .arg(cfg)
        .stderr(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .map(KillOnDrop)
        .unwrap()
}

/// `x2c status --pipeline P --json`, parsed (panics if the command fails).
pub fn status_json(pipeline: &str) -> serde_json::Value {
    let out = x2c()
        .args(["status", "--pipeline", pipeline, "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// A `jsonl:` link's output, by tick: (command in canonical order, `FLAG_*` byte).
#[allow(dead_code)]
pub fn link_ticks(path: &Path) -> std::collections::HashMap<u64, (Vec<f64>, u64)> {
    let names: Vec<&str> = x2c_shared::schema::names().collect();
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let cmd = names
                .iter()
                .map(|n| v["controls"][*n].as_f64().unwrap())
                .collect();
            (
                v["tick"].as_u64().unwrap(),
                (cmd, v["flags"].as_u64().unwrap()),
            )
        })
        .collect()
}

/// Frames of [`roll_slide_clip`] (10 fps).
pub const ROLL_SLIDE_FRAMES: u64 = 40;

/// Head roll of frame `n` of [`roll_slide_clip`] (degrees): +-15, two cycles.
pub fn clip_roll_deg(n: u64) -> f64 {
    15.0 * (2.0 * std::f64::consts::PI * n as f64 / 20.0).sin()
}

/// Horizontal slide of frame `n` of [`roll_slide_clip`] (px, rightwards): 0 -> 40 -> 0.
pub fn clip_slide_px(n: u64) -> f64 {
    20.0 - 20.0 * (2.0 * std::f64::consts::PI * n as f64 / ROLL_SLIDE_FRAMES as f64).cos()
}

/// The astronaut photo as a 400 x 400, 10 fps clip in which the head rolls +-15 degrees about
/// the face's own centre ([`clip_roll_deg`]) and slides 40 px sideways ([`clip_slide_px`]):
/// ffmpeg pads and crops so the face sits at the frame's centre, rotates about it, then shifts
/// the picture by a per-frame crop offset.
pub fn roll_slide_clip(dir: &Path) -> PathBuf {
    roll_slide_clip_of(dir, ROLL_SLIDE_FRAMES)
}

/// The first `frames` frames of [`roll_slide_clip`].
pub fn roll_slide_clip_of(dir: &Path, frames: u64) -> PathBuf {
    let vf = format!(
        "pad=512:640:0:128,crop=400:400:25:54,rotate='0.2618*sin(2*PI*n/20)':c=black,\
         pad=480:400:40:0,crop=400:400:'40-(20-20*cos(2*PI*n/{f}))':0",
        f = ROLL_SLIDE_FRAMES
    );
    astronaut_clip(&dir.join("roll-slide.mp4"), &vf, frames)
}

/// The astronaut photo as a 10 fps H.264 clip of `frames` frames through the ffmpeg filter
/// chain `vf`.
pub fn astronaut_clip(clip: &Path, vf: &str, frames: u64) -> PathBuf {
    let st = Command::new("ffmpeg")
        .args([
            "-nostdin",
            "-v",
            "error",
            "-y",
            "-framerate",
            "10",
            "-loop",
            "1",
            "-i",
        ])
        .arg(repo().join("tests/fixtures/images/astronaut.jpg"))
        .args(["-vf", vf, "-frames:v", &frames.to_string()])
        .args(["-pix_fmt", "yuv420p", "-crf", "12"])
        .arg(clip)
        .status()
        .expect("ffmpeg runs (scripts/setup.sh installs it)");
    assert!(st.success(), "ffmpeg could not write {}", clip.display());
    clip.to_path_buf()
}

/// The set-up venv's Python (scripts/setup.sh).
pub fn python() -> PathBuf {
    let py = repo().join(".x2c/venv/bin/python");
    assert!(
        py.is_file(),
        "{} missing: run scripts/setup.sh",
        py.display()
    );
    py
}

/// The lines of a command's stdout, each parsed as JSON.
pub fn json_lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

/// The actuator log's lines that carry a control vector (`seq`).
pub fn log_lines(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("seq").is_some())
        .collect()
}

/// `x2c down`, then the set has ended cleanly and left no shared memory behind.
pub fn down(pipeline: &str, up: &mut std::process::Child) {
    let out = x2c()
        .args(["down", "--pipeline", pipeline])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(up.wait().unwrap().success());
    assert!(stale_shm(pipeline).is_empty(), "{:?}", stale_shm(pipeline));
    let dir = runtime_dir(pipeline);
    assert!(
        !dir.exists(),
        "{} still holds {:?}",
        dir.display(),
        std::fs::read_dir(&dir).map(|d| d.flatten().map(|e| e.file_name()).collect::<Vec<_>>())
    );
}

/// The machine's share a test that starts processes holds while it runs: the suite is one
/// binary whose tests run two at a time (one per core), and two whole sets at once on 2
/// cores made timing-sensitive tests flaky (a two-host set alone is 8 processes).
/// `Share::Half`: a one-host set, a command that starts stages (two may run together);
/// `Share::Whole`: a two-host set, the video, training (alone; it is let in before any
/// half-share test that asks after it, so it is never starved).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Share {
    Half,
    Whole,
}

pub struct MachineGuard {
    slots: u32,
    asked: Instant,
    given: Instant,
}

#[derive(Default)]
struct Slots {
    used: u32,
    whole_waiting: u32,
}

static SLOTS: std::sync::Mutex<Slots> = std::sync::Mutex::new(Slots {
    used: 0,
    whole_waiting: 0,
});
static FREED: std::sync::Condvar = std::sync::Condvar::new();
const SLOTS_TOTAL: u32 = 2;

/// Waits (without a deadline: the holders are tests with their own) for `share` of the
/// machine; it is given back when the guard drops, also when the test panics.
pub fn machine(share: Share) -> MachineGuard {
    let want = match share {
        Share::Half => 1,
        Share::Whole => SLOTS_TOTAL,
    };
    let asked = Instant::now();
    let mut s = SLOTS.lock().unwrap_or_else(|e| e.into_inner());
    if share == Share::Whole {
        s.whole_waiting += 1;
    }
    while s.used + want > SLOTS_TOTAL || (share == Share::Half && s.whole_waiting > 0) {
        s = FREED.wait(s).unwrap_or_else(|e| e.into_inner());
    }
    if share == Share::Whole {
        s.whole_waiting -= 1;
    }
    s.used += want;
    MachineGuard {
        slots: want,
        asked,
        given: Instant::now(),
    }
}

impl Drop for MachineGuard {
    fn drop(&mut self) {
        let mut s = SLOTS.lock().unwrap_or_else(|e| e.into_inner());
        s.used -= self.slots;
        FREED.notify_all();
        drop(s);
        // Where the suite's wall time goes (libtest's own times include the wait for the
        // machine): `X2C_IT_SHARES=FILE` appends one JSON line per share held.
        if let Some(path) = std::env::var_os("X2C_IT_SHARES") {
            let line = serde_json::json!({
                "test": std::thread::current().name().unwrap_or("?"),
                "slots": self.slots,
                "waited_s": (self.given - self.asked).as_secs_f64(),
                "held_s": self.given.elapsed().as_secs_f64(),
                "released_unix_s": std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0.0, |d| d.as_secs_f64()),
            });
            use std::io::Write;
            if let Ok(mut f) = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
            {
                let _ = writeln!(f, "{line}");
            }
        }
    }
}
