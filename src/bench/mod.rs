//! `x2c bench ...`: every benchmark, one module each, so each can be rerun alone and every one
//! is run by a CI test (`tests/it/bench.rs`, short and without thresholds). Numbers and how
//! to read them: BENCHMARKS.md.

use std::io::{self, Write};

use anyhow::Result;
use serde::Serialize;

use crate::report::{self, Json, Report};

pub mod bus;
pub mod hosts;
pub mod record;
pub mod session;
pub mod swap;
pub mod wake;

/// `x2c bench <what>`.
#[derive(Debug, clap::Subcommand)]
pub enum BenchCmd {
    /// What the recording side channel costs a stage per frame (no tap / idle tap / recorder).
    Record {
        /// Frames per row.
        #[arg(long, default_value_t = 600)]
        frames: usize,
        /// Print the rows as one JSON array as the last line.
        #[arg(long)]
        json: bool,
    },
    /// The wake-up floor: one process waking another at a fixed rate (iceoryx2 event, eventfd).
    Wake {
        /// Wake-ups per row.
        #[arg(long, default_value_t = 600)]
        wakes: usize,
        /// Rate of the wake-ups.
        #[arg(long, default_value_t = 30.0)]
        hz: f64,
        /// Print the rows as one JSON array as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Pipeline overhead (x2c demo) next to the wake-up floor, in the same run.
    Overhead {
        /// Floor + demo runs.
        #[arg(long, default_value_t = 3)]
        runs: usize,
        /// Frames per demo run.
        #[arg(long, default_value_t = 3000)]
        frames: u64,
        /// Capture rate (and the floor's wake-up rate).
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Wake-ups per floor row.
        #[arg(long, default_value_t = 600)]
        wakes: usize,
        /// Print the runs as one JSON array as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Control-stream gaps over live swaps of regress, and restart time after SIGKILL.
    Swap {
        /// Live swaps of regress to measure.
        #[arg(long, default_value_t = 20)]
        swaps: usize,
        /// SIGKILLs of regress to measure the restart time of.
        #[arg(long, default_value_t = 5)]
        kills: usize,
        /// Capture rate of the pipeline under test.
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
    },
    /// Crossing hosts: control vectors and 512x512 frames across two bridges (Zenoh on
    /// loopback) vs within one host, paced and with frames in transit, 512x512 at a fixed
    /// rate, lossless; beside Zenoh alone and the wake-up floor; the bridges' CPU and wake-ups
    /// idle and at the rate.
    Hosts {
        #[command(flatten)]
        opts: hosts::HostsOptions,
        /// Print the result as one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
    /// What recording a session (`--mcap`) costs the set: demo runs without and with the
    /// recorder, alternately, in one run (needs the `session` feature).
    Session {
        /// Rounds (each: one run without, one with the recorder).
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Frames per demo run (30 fps).
        #[arg(long, default_value_t = 300)]
        frames: u64,
        /// Print the result as one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
    /// One-way frame latency between two processes: x2c's bus vs a Unix domain socket.
    Bus {
        /// Frames of the flat-out runs.
        #[arg(long, default_value_t = 2000)]
        frames: usize,
        /// Frames at the fixed rate (30 Hz) run.
        #[arg(long, default_value_t = 300)]
        rate_frames: usize,
        /// Rate of the fixed-rate runs.
        #[arg(long, default_value_t = 30.0)]
        hz: f64,
        /// Frame width (RGB8).
        #[arg(long, default_value_t = 512)]
        width: u32,
        /// Frame height.
        #[arg(long, default_value_t = 512)]
        height: u32,
        /// Print the four rows (flat bus, flat uds, rate bus, rate uds) as one JSON array last.
        #[arg(long)]
        json: bool,
    },
}

/// Runs one benchmark and prints its report.
pub fn cli(what: BenchCmd) -> Result<()> {
    match what {
        BenchCmd::Record { frames, json } => {
            report::print(&Rows(record::run(frames)?), Json::also(json))
        }
        BenchCmd::Wake { wakes, hz, json } => {
            let rows = vec![
                wake::run(wake::WakeKind::Event, wakes, hz)?,
                wake::run(wake::WakeKind::Eventfd, wakes, hz)?,
            ];
            report::print(&Rows(rows), Json::also(json))
        }
        BenchCmd::Overhead {
            runs,
            frames,
            fps,
            wakes,
            json,
        } => report::print(
            &Rows(wake::overhead(runs, frames, fps, wakes)?),
            Json::also(json),
        ),
        BenchCmd::Swap { swaps, kills, fps } => {
            report::print(&swap::run(swaps, kills, fps)?, Json::Also)
        }
        BenchCmd::Session {
            rounds,
            frames,
            json,
        } => report::print(&session::run(rounds, frames)?, Json::also(json)),
        BenchCmd::Hosts { opts, json } => report::print(&hosts::run(opts)?, Json::also(json)),
        BenchCmd::Bus {
            frames,
            rate_frames,
            hz,
            width,
            height,
            json,
        } => {
            let mut rows = Vec::new();
            for (n, rate) in [(frames, 0.0), (rate_frames, hz)] {
                for t in [bus::Transport::Bus, bus::Transport::Uds] {
                    rows.push(bus::run_pair(t, n, rate, width, height)?);
                }
            }
            report::print(&Rows(rows), Json::also(json))
        }
    }
}

/// A benchmark's rows: a table for people, a JSON array for scripts.
#[derive(Serialize)]
#[serde(transparent)]
pub struct Rows<T>(pub Vec<T>);

impl Report for Rows<record::RecordRow> {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        record::print_table(&self.0, out)
    }
}

impl Report for Rows<wake::WakeResult> {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        wake::print_table(&self.0, out)
    }
}

impl Report for Rows<wake::OverheadRun> {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        wake::print_overhead(&self.0, out)
    }
}

impl Report for Rows<bus::LatencyResult> {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        bus::print_table(&self.0, out)?;
        if let [bus_flat, uds_flat, ..] = &self.0[..] {
            let ratio = uds_flat.p50_us / bus_flat.p50_us.max(1e-9);
            writeln!(out, "flat out: socket p50 / bus p50 = {ratio:.1}x")?;
        }
        Ok(())
    }
}

impl Report for hosts::HostsBench {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        hosts::print_table(self, out)
    }
}

impl Report for session::SessionBench {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        session::print_table(self, out)
    }
}

impl Report for swap::SwapBench {
    fn human(&self, out: &mut dyn Write) -> io::Result<()> {
        let r = self;
        writeln!(
            out,
            "{} swaps at {} fps: largest control gap per swap median {:.1} ms ({:.2} frame periods), max {:.1} ms ({:.2} periods)",
            r.swaps, r.fps, r.gap_ms_median, r.gap_periods_median, r.gap_ms_max, r.gap_periods_max
        )?;
        writeln!(
            out,
            "{} SIGKILLs of regress: restart time (kill -> next control vector) median {:.0} ms, all {:?}",
            r.kills, r.restart_ms_median, r.restart_ms
        )?;
        writeln!(
            out,
            "{} control vectors received, {} duplicates",
            r.frames_received, r.duplicates
        )
    }
}
