//! The frames lane in a process of its own: where frames cross to or from a host, its bridge
//! starts `x2c-bridge --frames-lane` (the same binary), which opens the frames session, carries
//! the frame streams (their credits, their liveliness token, its own clock estimates of the
//! frame peers) and tells its bridge its counts; the bridge keeps the control lane (vectors,
//! ground truth, reports, requests, e-stops) and publishes one telemetry for both.
//!
//! Why a process: Zenoh's worker pools belong to a process, not to a session (one worker per
//! process, `session::ZENOH_RUNTIME`). With both lanes in one process, the worker that writes
//! and reads a 786 KB frame's 12 batches is the one a control vector's put and arrival wait
//! for: on this project's 2-core machine, vectors sent just after a frame crossed with a p99 of
//! ~910 us against ~730 us paced (issue 31). Apart, the kernel schedules the two lanes' workers
//! as the threads they are, and the frames process runs at the host's `frames_priority`
//! (`x2c_shared::hosts::FRAMES_PRIORITY_DEFAULT`: `SCHED_IDLE`, below every nice value, and
//! why), so a vector's threads take a core from a frame's at once.
//!
//! The two talk over the child's standard streams, nothing else: its stdout carries a
//! [`LaneReport`] line whenever a count moves (looked at every telemetry period, every second
//! while nothing moved), its stdin stays open for as long as the bridge lives. Its end (EOF:
//! the bridge stopped, or was killed) stops the frames process; the frames process's end fails
//! the bridge, whose supervisor restarts both.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::RecvTimeoutError;

use anyhow::{Context, Result};

use x2c_shared::hosts::FramesPriority;

use crate::clock::ClockView;
use crate::streams::STATS;

/// How long the bridge waits for its frames process to end after SIGTERM before SIGKILL.
const STOP_LIMIT: Duration = Duration::from_secs(5);

/// What a frames process tells its bridge: its peers, its credited streams still awaiting a
/// consumer, the connections its Zenoh refused, and its stream counts
/// ([`crate::streams::Stats::snapshot`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LaneReport {
    pub peers: u32,
    pub awaiting: u32,
    pub refused: u32,
    pub stats: [u64; STATS],
}

impl LaneReport {
    /// One line: `lane` and the numbers, space-separated.
    pub fn line(&self) -> String {
        let mut s = format!("lane {} {} {}", self.peers, self.awaiting, self.refused);
        for v in self.stats {
            s.push(' ');
            s.push_str(&v.to_string());
        }
        s
    }

    /// The report of a [`LaneReport::line`]; `None` for anything else.
    pub fn parse(line: &str) -> Option<LaneReport> {
        let mut it = line.split_whitespace();
        (it.next()? == "lane").then_some(())?;
        let mut n = || it.next()?.parse::<u64>().ok();
        let narrow = |v: u64| u32::try_from(v).ok();
        let (peers, awaiting, refused) = (narrow(n()?)?, narrow(n()?)?, narrow(n()?)?);
        let mut stats = [0u64; STATS];
        for s in &mut stats {
            *s = n()?;
        }
        n().is_none().then_some(LaneReport {
            peers,
            awaiting,
            refused,
            stats,
        })
    }
}

/// The bridge's side: its frames process and the newest report it sent.
pub struct FramesLane {
    child: Child,
    report: Arc<Mutex<Option<LaneReport>>>,
    /// Disconnected once the frames process's stdout closed (it ended).
    gone: crossbeam_channel::Receiver<()>,
    reader: Option<std::thread::JoinHandle<()>>,
}

/// What the frames process is started with, from its bridge's own flags.
pub struct Start<'a> {
    pub args: &'a crate::Args,
    pub view: ClockView,
}

impl FramesLane {
    /// Starts the frames process of the bridge started with `s.args`: the same config, host,
    /// generation and supervisor, and the bridge's own view of the clock (a test's offset and
    /// step, at the same instant).
    pub fn start(s: Start<'_>) -> Result<FramesLane> {
        let exe = std::env::current_exe().context("the bridge's own path")?;
        let a = s.args;
        let mut cmd = Command::new(exe);
        cmd.arg("--config")
            .arg(&a.config)
            .args(["--host", &a.host, "--frames-lane"])
            .args(["--generation", &a.generation.to_string()])
            .arg(format!("--clock-offset-ns={}", s.view.inject_ns));
        if let Some(pid) = a.supervisor_pid {
            cmd.args(["--supervisor-pid", &pid.to_string()]);
        }
        if let Some((at_ns, step_ns)) = s.view.step {
            cmd.arg(format!("--clock-step-ns={step_ns}"))
                .arg(format!("--clock-step-at-ns={at_ns}"));
        }
        // The frames process never outlives its bridge: killed with it (SIGKILL leaves no time
        // for anything else), so a restarted bridge's frames process finds its endpoint free.
        // Its stdin's end is the same signal for a bridge that stops cleanly.
        let bridge_pid = std::process::id() as libc::pid_t;
        // SAFETY: only async-signal-safe calls (prctl, getppid, _exit) between fork and exec.
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(&mut cmd, move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The bridge died before the line above: nobody would send the signal.
                if libc::getppid() != bridge_pid {
                    libc::_exit(1);
                }
                Ok(())
            });
        }
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting the frames lane's process")?;
        let out = child.stdout.take().context("the frames process's output")?;
        let report = Arc::new(Mutex::new(None));
        let r = report.clone();
        // Dropped when the reader ends, at the frames process's end (its stdout closes):
        // what `stop` waits on.
        let (gone_tx, gone) = crossbeam_channel::bounded::<()>(0);
        let reader = std::thread::Builder::new()
            .name("frames lane".into())
            .spawn(move || {
                let _gone = gone_tx;
                for line in BufReader::new(out).lines() {
                    let Ok(line) = line else { break };
                    match LaneReport::parse(&line) {
                        Some(rep) => *lock(&r) = Some(rep),
                        None => tracing::warn!(%line, "the frames process said something unknown"),
                    }
                }
            })?;
        tracing::info!(pid = child.id(), "frames lane started");
        Ok(FramesLane {
            child,
            report,
            gone,
            reader: Some(reader),
        })
    }

    /// The newest report; `None` until the first.
    pub fn report(&self) -> Option<LaneReport> {
        *lock(&self.report)
    }

    /// How the frames process ended, if it did.
    pub fn ended(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(status)) => Some(status.to_string()),
            Ok(None) => None,
            Err(e) => Some(e.to_string()),
        }
    }

    /// Stops the frames process: its stdin closed and SIGTERM, then SIGKILL if it is still
    /// there after `STOP_LIMIT` (5 s).
    pub fn stop(&mut self) {
        drop(self.child.stdin.take());
        if self.child.try_wait().ok().flatten().is_none() {
            // SAFETY: a signal to our own child, whose pid is not reaped before `wait`.
            unsafe {
                libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
            }
            if self.gone.recv_timeout(STOP_LIMIT) == Err(RecvTimeoutError::Timeout) {
                tracing::warn!("the frames process did not stop: killed");
                let _ = self.child.kill();
            }
        }
        let _ = self.child.wait();
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

impl Drop for FramesLane {
    fn drop(&mut self) {
        self.stop();
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The frames process's side: reports to its bridge and stops when the bridge goes.
pub struct ToBridge {
    last: Option<LaneReport>,
    /// The last report was the same as the one before (nothing moved).
    quiet: bool,
}

impl ToBridge {
    /// Lowers this process's priority to `priority` (Linux: the calling thread's, which the
    /// threads it starts later inherit: call before Zenoh starts its workers) and watches
    /// stdin: its end asks this process to stop and wakes its loop (`clocks`' sleep).
    pub fn start(priority: FramesPriority, clocks: Arc<crate::clock::Clocks>) -> Result<ToBridge> {
        lower_to(priority);
        std::thread::Builder::new()
            .name("bridge alive".into())
            .spawn(move || {
                let mut sink = [0u8; 64];
                let mut stdin = std::io::stdin().lock();
                while std::io::Read::read(&mut stdin, &mut sink).is_ok_and(|n| n > 0) {}
                tracing::info!("the bridge went: the frames lane stops");
                x2c_shared::runtime::request_stop();
                clocks.want();
            })?;
        Ok(ToBridge {
            last: None,
            quiet: false,
        })
    }

    /// Sends `r` if it differs from the last one sent (the bridge keeps the last: an idle
    /// lane writes nothing).
    pub fn report(&mut self, r: LaneReport) -> Result<()> {
        self.quiet = self.last == Some(r);
        if self.quiet {
            return Ok(());
        }
        let mut out = std::io::stdout().lock();
        writeln!(out, "{}", r.line()).and_then(|()| out.flush())?;
        self.last = Some(r);
        Ok(())
    }

    /// Nothing moved at the last report: the loop may look again later.
    pub fn quiet(&self) -> bool {
        self.quiet
    }
}

/// Puts the calling thread (and what it starts later) at `priority`. Lowering one's own
/// priority is always allowed, so a refusal is not expected; where the kernel refuses
/// `SCHED_IDLE` (a kernel without it), nice 19, the lowest nice value, stands in.
fn lower_to(priority: FramesPriority) {
    let nice = match priority {
        FramesPriority::Idle => {
            let param = libc::sched_param { sched_priority: 0 };
            // SAFETY: a plain system call on this thread's own scheduling; no memory is
            // shared with it beyond `param`, which outlives the call.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } == 0 {
                return;
            }
            tracing::warn!(
                error = %std::io::Error::last_os_error(),
                "the frames lane cannot run under SCHED_IDLE: at nice 19 instead"
            );
            19
        }
        FramesPriority::Nice(n) => n,
    };
    // SAFETY: setpriority on the calling thread; no memory is involved.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } != 0 {
        tracing::warn!(
            nice,
            error = %std::io::Error::last_os_error(),
            "could not lower the frames lane's priority"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_reads_back_from_its_line_and_nothing_else_reads_as_one() {
        let mut r = LaneReport {
            peers: 2,
            awaiting: 1,
            refused: 3,
            stats: [0; STATS],
        };
        r.stats[0] = 7;
        r.stats[STATS - 1] = u64::MAX;
        assert_eq!(LaneReport::parse(&r.line()), Some(r));
        let line = r.line();
        for bad in [
            "",
            "lane",
            "lane 1 2 3",
            &format!("{line} 9"),
            &line.replacen("lane", "lame", 1),
            &line.replacen(" 2 ", " -2 ", 1),
            &line.replacen("lane 2", "lane 4294967296", 1),
        ] {
            assert_eq!(LaneReport::parse(bad), None, "{bad:?}");
        }
    }
}
