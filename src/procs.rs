//! The supervisor's process layer: starting a child, learning that it exited, signalling it.
//!
//! Every child gets one waiter thread that owns its `Child`: it blocks in `wait()`, then reads
//! what is left of the child's stderr (to end of file, bounded: a child's own child - ffmpeg,
//! say - may hold the pipe open after the stage has gone) and sends one [`Exit`] on a crossbeam
//! channel. The supervisor's event loop selects on that channel; nothing polls `try_wait`.
//!
//! Signals go through a pidfd taken right after the fork, before the waiter can reap: a pid
//! the kernel has reused for another process can never be signalled by mistake.
//!
//! Each child gets its own process group (a Ctrl-C in the terminal reaches only the
//! supervisor, which then stops the stages in order) and a parent-death signal (if the
//! supervisor itself dies, the kernel sends SIGTERM to every stage, so nothing is orphaned).
//!
//! Kinds of process are not fixed here: [`Procs::spawn`] takes any binary and its arguments
//! (the four stages today; a bridge process for multi-host tomorrow).

use std::io::{BufRead, BufReader};
use std::os::fd::{FromRawFd, OwnedFd, RawFd};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use crossbeam_channel::{Receiver, Sender};
use x2c_shared::exit;
use x2c_shared::msg::Stage;

/// Grace period after SIGTERM before SIGKILL; the actuator gets more for its stop sequence.
pub const STOP_GRACE: Duration = Duration::from_secs(3);
/// The actuator's grace: its stop sequence eases the robot to neutral before it exits.
pub const ACTUATE_STOP_GRACE: Duration = Duration::from_secs(6);

/// Directory holding the stage binaries: `X2C_BIN_DIR`, else beside this executable.
pub fn bin_dir() -> Result<PathBuf> {
    if let Some(d) = std::env::var_os("X2C_BIN_DIR") {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().context("locating the x2c executable")?;
    Ok(exe
        .parent()
        .context("x2c executable has no directory")?
        .to_path_buf())
}

/// Longest wait for an exited child's stderr to reach end of file.
const STDERR_EOF_WAIT: Duration = Duration::from_millis(500);

/// What a child is: a pipeline stage, or (multi-host) a bridge, each supervised through its
/// own [`Procs`].
pub trait ChildKind: Copy + Send + std::fmt::Debug + 'static {
    /// Its program's name, for "x2c-warp was killed by signal 9".
    fn binary(&self) -> &'static str;
}

impl ChildKind for Stage {
    fn binary(&self) -> &'static str {
        Stage::binary(*self)
    }
}

/// The one bridge process of a host (`x2c-bridge`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bridge;

impl ChildKind for Bridge {
    fn binary(&self) -> &'static str {
        "x2c-bridge"
    }
}

/// A child that has exited, with everything known about why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Exit<K = Stage> {
    pub pid: u32,
    pub stage: K,
    /// "exited with status 1", "was killed by signal 9 (SIGKILL)".
    pub how: String,
    /// Its exit code; `None` when a signal ended it.
    pub code: Option<i32>,
    /// The last line it wrote to stderr (its own error message), read to end of file.
    pub last_err: String,
}

impl<K: ChildKind> Exit<K> {
    /// It exited 78: a permanent configuration error that no restart can fix.
    pub fn permanent(&self) -> bool {
        self.code == Some(exit::CONFIG)
    }

    /// One line saying why it ended: its own last stderr line, else how it ended.
    pub fn message(&self) -> String {
        if self.last_err.is_empty() {
            format!("{} {}", self.stage.binary(), self.how)
        } else {
            self.last_err.clone()
        }
    }
}

pub fn describe(status: ExitStatus) -> String {
    if let Some(sig) = status.signal() {
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGTERM => " (SIGTERM)",
            _ => "",
        };
        format!("was killed by signal {sig}{name}")
    } else {
        format!("exited with status {}", status.code().unwrap_or(-1))
    }
}

/// A running child.
#[derive(Debug)]
pub struct Proc<K = Stage> {
    pub stage: K,
    pub pid: u32,
    /// `None` only where the kernel has no pidfd_open (before Linux 5.3); then plain kill(2).
    pidfd: Option<OwnedFd>,
}

impl<K> Proc<K> {
    /// Sends `sig`. A child that has already exited is not an error (ESRCH is ignored).
    pub fn signal(&self, sig: libc::c_int) {
        match &self.pidfd {
            Some(fd) => {
                use std::os::fd::AsRawFd;
                // SAFETY: pidfd_send_signal takes a pidfd we own, a signal number, a null
                // siginfo (allowed: the kernel fills in a default) and flags 0.
                unsafe {
                    libc::syscall(
                        libc::SYS_pidfd_send_signal,
                        fd.as_raw_fd(),
                        sig,
                        std::ptr::null::<libc::siginfo_t>(),
                        0u32,
                    )
                };
            }
            // SAFETY: kill has no memory-safety preconditions; pid is our own child, reaped
            // only by its waiter thread.
            None => unsafe {
                libc::kill(self.pid as i32, sig);
            },
        }
    }
}

fn pidfd_open(pid: u32) -> Option<OwnedFd> {
    // SAFETY: pidfd_open takes a pid and flags 0 and returns a new descriptor or -1.
    let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, pid as libc::pid_t, 0u32) };
    if fd < 0 {
        return None;
    }
    // SAFETY: the syscall returned a fresh descriptor that nothing else owns.
    Some(unsafe { OwnedFd::from_raw_fd(fd as RawFd) })
}

/// Waits until process `pid` - any process, not only a child of ours - has exited, or
/// `timeout` passes: poll(2) on its pidfd, which becomes readable when it exits. True if it
/// has gone (or never existed).
pub fn wait_gone(pid: u32, timeout: Duration) -> std::io::Result<bool> {
    use std::os::fd::AsRawFd;
    let Some(fd) = pidfd_open(pid) else {
        let e = std::io::Error::last_os_error();
        return match e.raw_os_error() {
            Some(libc::ESRCH) => Ok(true),
            _ => Err(e),
        };
    };
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        let mut pfd = libc::pollfd {
            fd: fd.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = left.as_millis().min(i32::MAX as u128) as libc::c_int;
        // SAFETY: one pollfd, valid for the call; the descriptor is ours and open.
        let r = unsafe { libc::poll(&mut pfd, 1, ms) };
        match r {
            1.. => return Ok(true),
            0 => return Ok(false),
            _ => {
                let e = std::io::Error::last_os_error();
                if e.kind() != std::io::ErrorKind::Interrupted {
                    return Err(e);
                }
            }
        }
    }
}

/// Where a child's stderr lines go while it runs (the supervisor relays them into its log).
pub type LineSink = Box<dyn Fn(&str) + Send + 'static>;

/// Starts children and reports their exits on one channel.
pub struct Procs<K = Stage> {
    exits_tx: Sender<Exit<K>>,
    exits_rx: Receiver<Exit<K>>,
}

impl<K: ChildKind> Default for Procs<K> {
    fn default() -> Self {
        Self::new()
    }
}

impl<K: ChildKind> Procs<K> {
    pub fn new() -> Procs<K> {
        let (exits_tx, exits_rx) = crossbeam_channel::unbounded();
        Procs { exits_tx, exits_rx }
    }

    /// Every child's [`Exit`], once each, in the order they happened.
    pub fn exits(&self) -> &Receiver<Exit<K>> {
        &self.exits_rx
    }

    /// Starts `bin args...` as a child of kind `stage`; `on_line` sees each stderr line.
    pub fn spawn(
        &self,
        stage: K,
        bin: &Path,
        args: &[String],
        on_line: LineSink,
    ) -> Result<Proc<K>> {
        let mut cmd = Command::new(bin);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        cmd.process_group(0);
        // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        let pid = child.id();
        // Before the waiter exists, so the pid cannot have been reaped (and reused) yet.
        let pidfd = pidfd_open(pid);
        let last_err = Arc::new(Mutex::new(String::new()));
        let (eof_tx, eof_rx) = crossbeam_channel::bounded::<()>(0);
        if let Some(err) = child.stderr.take() {
            let last = last_err.clone();
            std::thread::Builder::new()
                .name(format!("stderr-{pid}"))
                .spawn(move || {
                    for line in BufReader::new(err).lines().map_while(Result::ok) {
                        on_line(&line);
                        if let Ok(mut l) = last.lock() {
                            *l = x2c_shared::log::message_of(&line);
                        }
                    }
                    drop(eof_tx); // end of file: the child's last line is in `last`
                })
                .context("starting a stderr reader")?;
        }
        let tx = self.exits_tx.clone();
        std::thread::Builder::new()
            .name(format!("wait-{pid}"))
            .spawn(move || {
                let (how, code) = match child.wait() {
                    Ok(status) => (describe(status), status.code()),
                    Err(e) => (format!("vanished ({e})"), None),
                };
                // Disconnected (end of file) or timed out: either way take what is there.
                let _ = eof_rx.recv_timeout(STDERR_EOF_WAIT);
                let last_err = last_err.lock().map(|s| s.clone()).unwrap_or_default();
                let _ = tx.send(Exit {
                    pid,
                    stage,
                    how,
                    code,
                    last_err,
                });
            })
            .context("starting a child waiter")?;
        Ok(Proc { stage, pid, pidfd })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(procs: &Procs, script: &str) -> Proc {
        procs
            .spawn(
                Stage::Regress,
                Path::new("/bin/sh"),
                &["-c".into(), script.into()],
                Box::new(|_| {}),
            )
            .unwrap()
    }

    #[test]
    fn an_exit_arrives_with_its_code_and_last_stderr_line() {
        let procs = Procs::new();
        let p = sh(
            &procs,
            "echo first >&2; echo 'the model is gone' >&2; exit 78",
        );
        let e = procs.exits().recv_timeout(Duration::from_secs(30)).unwrap();
        assert_eq!(e.pid, p.pid);
        assert_eq!(e.code, Some(78));
        assert!(e.permanent());
        assert_eq!(e.last_err, "the model is gone");
        assert_eq!(e.message(), "the model is gone");
    }

    #[test]
    fn a_signalled_child_reports_the_signal() {
        let procs = Procs::new();
        let p = sh(&procs, "exec sleep 600");
        p.signal(libc::SIGKILL);
        let e = procs.exits().recv_timeout(Duration::from_secs(30)).unwrap();
        assert_eq!(e.pid, p.pid);
        assert_eq!(e.code, None);
        assert!(e.how.contains("SIGKILL"), "{}", e.how);
        assert!(!e.permanent());
        assert_eq!(e.message(), "x2c-regress was killed by signal 9 (SIGKILL)");
        // Signalling it again after it was reaped is harmless.
        p.signal(libc::SIGTERM);
    }

    #[test]
    fn wait_gone_sees_another_process_exit() {
        let procs = Procs::new();
        let p = sh(&procs, "exec sleep 600");
        assert!(
            !wait_gone(p.pid, Duration::from_millis(1)).unwrap(),
            "still running"
        );
        p.signal(libc::SIGTERM);
        assert!(wait_gone(p.pid, Duration::from_secs(30)).unwrap());
    }

    #[test]
    fn a_grandchild_holding_stderr_does_not_hold_the_exit() {
        let procs = Procs::new();
        // The shell exits at once; its background child keeps stderr open for 3 s.
        let p = sh(&procs, "echo bye >&2; sleep 3 & exit 3");
        let e = procs.exits().recv_timeout(Duration::from_secs(30)).unwrap();
        assert_eq!((e.pid, e.code), (p.pid, Some(3)));
        assert_eq!(e.last_err, "bye");
    }
}
