//! `--replay ... --video OUT.mp4`: the ticks of a replay rendered as the robot's twin, one video
//! frame per tick - the dry run of a session before it goes to the real robot.
//!
//! A sink like any link (it gets exactly what a link gets, after the envelope), so the video
//! shows what the robot would do: limits, slew, stale easing and the e-stop's hold included.
//! Only the replay uses it (inline, on a virtual clock): rendering has no place on a live tick
//! loop.

use std::path::Path;

use x2c_video::{Canvas, Encoder, Twin};

use crate::envelope::{TickOut, FLAG_ESTOP, FLAG_STALE, FLAG_STOPPING};
use crate::link::{Link, LinkError};

/// Twin panel size; the frame adds a caption strip below it.
pub const PANEL_PX: u32 = 256;
pub const CAPTION_PX: u32 = 24;

pub struct VideoSink {
    twin: Twin,
    canvas: Canvas,
    encoder: Option<Encoder>,
    path: String,
}

fn err(path: &str, e: impl std::fmt::Display) -> LinkError {
    LinkError::Io {
        what: format!("video {path}"),
        source: std::io::Error::other(e.to_string()),
    }
}

impl VideoSink {
    pub fn create(path: &Path, fps: f64) -> Result<VideoSink, LinkError> {
        let name = path.display().to_string();
        let twin = Twin::new(PANEL_PX).map_err(|e| err(&name, e))?;
        let canvas = Canvas::new(PANEL_PX, PANEL_PX + CAPTION_PX);
        let encoder =
            Encoder::create(path, canvas.width, canvas.height, fps).map_err(|e| err(&name, e))?;
        Ok(VideoSink {
            twin,
            canvas,
            encoder: Some(encoder),
            path: name,
        })
    }
}

/// The caption of one tick: its number and the envelope's state.
pub fn caption(tick: u64, flags: u8) -> String {
    let mut s = format!("TICK {tick}");
    if flags & FLAG_ESTOP != 0 {
        s.push_str("  E-STOP");
    }
    if flags & FLAG_STALE != 0 {
        s.push_str("  STALE");
    }
    if flags & FLAG_STOPPING != 0 {
        s.push_str("  STOPPING");
    }
    s
}

impl Link for VideoSink {
    fn write(&mut self, out: &TickOut) -> Result<(), LinkError> {
        let command: [f32; x2c_shared::NUM_CONTROLS] =
            std::array::from_fn(|i| out.command[i] as f32);
        let rgb = self.twin.render(&command);
        self.canvas
            .draw_scaled(rgb, PANEL_PX, PANEL_PX, 0, 0, PANEL_PX, PANEL_PX);
        self.canvas
            .fill_rect(0, PANEL_PX, PANEL_PX, CAPTION_PX, [16, 16, 16]);
        let color = if out.flags & FLAG_ESTOP != 0 {
            [255, 80, 80]
        } else {
            [230, 230, 230]
        };
        self.canvas
            .text(6, PANEL_PX + 5, &caption(out.tick, out.flags), 2, color);
        let Some(enc) = self.encoder.as_mut() else {
            return Err(err(&self.path, "already closed"));
        };
        enc.write(&self.canvas.rgb).map_err(|e| err(&self.path, e))
    }

    fn close(&mut self) -> Result<(), LinkError> {
        match self.encoder.take() {
            Some(enc) => {
                let frames = enc.finish().map_err(|e| err(&self.path, e))?;
                tracing::info!(path = %self.path, frames, "video written");
                Ok(())
            }
            None => Ok(()),
        }
    }
}
