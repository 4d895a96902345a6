//! Camera source through nokhwa (cargo feature `camera`, off by default: it needs libclang and
//! V4L2 headers to build). Device index, resolution (`width` x `height`), `fps` and pixel
//! format come from the config; the camera's frames are decoded to RGB and resized to the
//! configured size if the device delivered another one.
//!
//! A camera that stops delivering (unplugged) is closed and reopened every
//! [`RECONNECT_PERIOD`] until it is back or the stage is asked to stop; the frames in between
//! are simply not produced (capture blocks), so downstream sees a pause, not junk.
//!
//! nokhwa's `Camera` is not `Send`: the source lives on the capture thread, as the stage loop
//! does.

use x2c_shared::config::CaptureSection;

/// Why a camera could not be used.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("capture.source = \"camera\" needs x2c built with the `camera` feature (cargo build --features x2c-capture/camera; needs Debian's libclang-dev)")]
    NotBuilt,
    #[error(
        "no camera found: the system lists no video capture devices (capture.device = {index})"
    )]
    NoCamera { index: u32 },
    #[error("camera {index} not found; available: {available}")]
    NotListed { index: u32, available: String },
    #[error("camera {index}: {message}")]
    Device { index: u32, message: String },
}

/// How long to wait between attempts to reopen a camera that went away.
pub const RECONNECT_PERIOD: std::time::Duration = std::time::Duration::from_millis(500);

#[cfg(not(feature = "camera"))]
pub fn open(_cfg: &CaptureSection) -> Result<Box<dyn crate::FrameSource>, CameraError> {
    Err(CameraError::NotBuilt)
}

#[cfg(feature = "camera")]
pub fn open(cfg: &CaptureSection) -> Result<Box<dyn crate::FrameSource>, CameraError> {
    Ok(Box::new(imp::CameraSource::open(cfg)?))
}

#[cfg(feature = "camera")]
mod imp {
    use image::imageops::FilterType;
    use nokhwa::pixel_format::RgbFormat;
    use nokhwa::utils::{
        ApiBackend, CameraFormat, CameraIndex, FrameFormat, RequestedFormat, RequestedFormatType,
        Resolution,
    };
    use nokhwa::Camera;
    use x2c_shared::config::{CameraPixelFormat, CaptureSection};
    use x2c_shared::runtime::stop_requested;

    use super::{CameraError, RECONNECT_PERIOD};
    use crate::FrameSource;

    pub struct CameraSource {
        index: u32,
        width: u32,
        height: u32,
        fps: u32,
        format: Option<CameraPixelFormat>,
        camera: Option<Camera>,
        pub reconnects: u64,
    }

    fn frame_format(f: CameraPixelFormat) -> FrameFormat {
        match f {
            CameraPixelFormat::Mjpeg => FrameFormat::MJPEG,
            CameraPixelFormat::Yuyv => FrameFormat::YUYV,
            CameraPixelFormat::Nv12 => FrameFormat::NV12,
            CameraPixelFormat::Gray => FrameFormat::GRAY,
            CameraPixelFormat::Rgb => FrameFormat::RAWRGB,
        }
    }

    impl CameraSource {
        pub fn open(cfg: &CaptureSection) -> Result<CameraSource, CameraError> {
            let index = cfg.device.unwrap_or(0);
            let list = nokhwa::query(ApiBackend::Auto).map_err(|e| CameraError::Device {
                index,
                message: format!("listing cameras: {e}"),
            })?;
            if list.is_empty() {
                return Err(CameraError::NoCamera { index });
            }
            let listed = list
                .iter()
                .any(|c| matches!(c.index(), CameraIndex::Index(i) if *i == index));
            if !listed {
                let available = list
                    .iter()
                    .map(|c| format!("{} ({})", c.index(), c.human_name()))
                    .collect::<Vec<_>>()
                    .join(", ");
                return Err(CameraError::NotListed { index, available });
            }
            let mut s = CameraSource {
                index,
                width: cfg.width,
                height: cfg.height,
                fps: if cfg.fps > 0.0 {
                    cfg.fps.round() as u32
                } else {
                    30
                },
                format: cfg.pixel_format,
                camera: None,
                reconnects: 0,
            };
            s.connect()?;
            Ok(s)
        }

        fn connect(&mut self) -> Result<(), CameraError> {
            let dev = |message: String| CameraError::Device {
                index: self.index,
                message,
            };
            let want = CameraFormat::new(
                Resolution::new(self.width, self.height),
                self.format.map(frame_format).unwrap_or(FrameFormat::MJPEG),
                self.fps,
            );
            let req = match self.format {
                Some(_) => RequestedFormatType::Exact(want),
                None => RequestedFormatType::Closest(want),
            };
            let mut cam = Camera::new(
                CameraIndex::Index(self.index),
                RequestedFormat::new::<RgbFormat>(req),
            )
            .map_err(|e| dev(e.to_string()))?;
            cam.open_stream().map_err(|e| dev(e.to_string()))?;
            self.camera = Some(cam);
            Ok(())
        }

        fn grab(&mut self) -> Result<image::RgbImage, String> {
            let cam = self.camera.as_mut().ok_or("not connected")?;
            let buf = cam.frame().map_err(|e| e.to_string())?;
            buf.decode_image::<RgbFormat>().map_err(|e| e.to_string())
        }
    }

    impl FrameSource for CameraSource {
        fn size(&self) -> (u32, u32) {
            (self.width, self.height)
        }

        fn fill(&mut self, _index: u64, dst: &mut [u8], stride: usize) -> bool {
            let img = loop {
                match self.grab() {
                    Ok(img) => break img,
                    Err(e) => {
                        tracing::warn!(
                            device = self.index,
                            error = %e,
                            "camera lost; reconnecting"
                        );
                        self.camera = None;
                        loop {
                            if stop_requested() {
                                return false;
                            }
                            std::thread::sleep(RECONNECT_PERIOD);
                            if self.connect().is_ok() {
                                self.reconnects += 1;
                                tracing::info!(device = self.index, "camera reconnected");
                                break;
                            }
                        }
                    }
                }
            };
            let img = if img.width() == self.width && img.height() == self.height {
                img
            } else {
                image::imageops::resize(&img, self.width, self.height, FilterType::Triangle)
            };
            let row = self.width as usize * 3;
            for (y, src) in img.as_raw().chunks_exact(row).enumerate() {
                dst[y * stride..y * stride + row].copy_from_slice(src);
            }
            true
        }

        fn len(&self) -> Option<u64> {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_camera_is_a_clear_error() {
        let cfg: CaptureSection = toml::from_str(
            "source = \"camera\"\nfps = 30\nwidth = 640\nheight = 480\ndevice = 0\n",
        )
        .unwrap();
        // These machines have no camera (and the default build has no camera support): either
        // way the error says what is missing instead of failing later.
        let e = open(&cfg).err().expect("no camera here").to_string();
        if cfg!(feature = "camera") {
            assert!(e.contains("no camera found"), "{e}");
        } else {
            assert!(e.contains("`camera` feature"), "{e}");
        }
    }
}
