//! The robot's twin: the virtual face rendered from a command.

use x2c_shared::NUM_CONTROLS;
use x2c_sim::{Appearance, RenderError, Renderer};

/// Renders commands as the robot face of `x2c-sim` (the look of the warp stage's default
/// source image).
pub struct Twin {
    renderer: Renderer,
    rgb: Vec<u8>,
}

impl Twin {
    pub fn new(size_px: u32) -> Result<Twin, RenderError> {
        let renderer = Renderer::new(size_px, size_px, Appearance::robot())?;
        let rgb = vec![0; 3 * size_px as usize * size_px as usize];
        Ok(Twin { renderer, rgb })
    }

    pub fn size_px(&self) -> u32 {
        self.renderer.width()
    }

    /// Renders `command` (canonical order and units, as sent) and returns the packed RGB8
    /// image (`size_px` x `size_px`).
    pub fn render(&mut self, command: &[f32; NUM_CONTROLS]) -> &[u8] {
        self.renderer.render(command);
        let stride = 3 * self.renderer.width() as usize;
        self.renderer.write_rgb(&mut self.rgb, stride);
        &self.rgb
    }
}
