//! The robot camera twin (`source = "twin"`): what a camera pointed at the robot would see if
//! the robot were x2c's virtual face - the robot look of `x2c-sim`, rendered from the
//! commands the actuator sends (its per-tick stream, `x2c/<pipeline>/ticks`).
//!
//! This is the hardware-free stand-in for "a camera filming the robot" that `x2c collect`
//! needs: the same collector runs against a real camera and robot unchanged. `twin_lag_ms`
//! makes the face follow the commands late, as a real robot's mechanics and camera do. Each
//! frame's rendered command is reported through [`FrameSource::truth`] (the truth service).
//! Before the first tick the face is at neutral.

use std::collections::VecDeque;

use anyhow::{Context, Result};
use x2c_shared::bus::{Bus, Receiver};
use x2c_shared::config::CaptureSection;
use x2c_shared::msg::TickMsg;
use x2c_shared::schema::neutral;
use x2c_shared::time::monotonic_ns;
use x2c_shared::NUM_CONTROLS;
use x2c_sim::{Appearance, Renderer};

use crate::FrameSource;

pub struct TwinCamera {
    ticks: Receiver<TickMsg>,
    renderer: Renderer,
    /// Ticks not yet due (`t_ns + lag` still ahead), oldest first.
    pending: VecDeque<TickMsg>,
    lag_ns: u64,
    /// What the face shows now, and what frame `index` showed.
    current: [f32; NUM_CONTROLS],
    shown: Option<(u64, [f32; NUM_CONTROLS])>,
}

impl TwinCamera {
    pub fn open(bus: &Bus, cfg: &CaptureSection) -> Result<TwinCamera> {
        Ok(TwinCamera {
            ticks: bus
                .tick_receiver()
                .context("the twin camera reads the actuator's tick stream")?,
            renderer: Renderer::new(cfg.width, cfg.height, Appearance::robot())?,
            pending: VecDeque::new(),
            lag_ns: cfg.twin_lag_ms * 1_000_000,
            current: neutral(),
            shown: None,
        })
    }

    /// Takes the ticks that arrived and moves the face to the newest one that is due.
    fn advance(&mut self, now_ns: u64) {
        while let Ok(Some(t)) = self.ticks.try_recv() {
            self.pending.push_back(t);
        }
        while let Some(t) = self.pending.front() {
            if t.t_ns + self.lag_ns > now_ns {
                break;
            }
            self.current = t.command;
            self.pending.pop_front();
        }
    }
}

impl FrameSource for TwinCamera {
    fn size(&self) -> (u32, u32) {
        (self.renderer.width(), self.renderer.height())
    }

    fn fill(&mut self, index: u64, dst: &mut [u8], stride: usize) -> bool {
        self.advance(monotonic_ns());
        self.renderer.render(&self.current);
        self.renderer.write_rgb(dst, stride);
        self.shown = Some((index, self.current));
        true
    }

    fn truth(&self, index: u64) -> Option<[f32; NUM_CONTROLS]> {
        self.shown.filter(|(i, _)| *i == index).map(|(_, c)| c)
    }

    fn len(&self) -> Option<u64> {
        None
    }
}
