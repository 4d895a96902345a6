//! Robot links, each behind [`Link`]: serial (binary frames or ASCII lines), SLCAN, SocketCAN
//! (feature `socketcan`), any `embedded_can` bus, a simulated robot and a JSONL file.
//!
//! A link spec is one string (config `actuate.link`, `--sink`): `sim`, `jsonl:PATH`,
//! `serial:PATH[?baud=N&mode=binary|ascii]`, `slcan:PATH[?baud=N&bitrate=N&id=N]`,
//! `socketcan:IFACE[?bitrate=N&id=N]`. [`LinkSpec::check_rate`] refuses a tick rate the link
//! cannot carry at its baud or bit rate, before anything starts.

pub mod can;
pub mod serial;
pub mod writer;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::envelope::TickOut;
use crate::profile::Profile;
use crate::wire;

/// The share of a link's raw capacity the frames may use: the rest absorbs the adapter's and
/// the robot's own latencies.
pub const MAX_UTILISATION: f64 = 0.9;

/// A connection to a robot (or a stand-in for one).
pub trait Link: Send {
    /// Sends one tick.
    fn write(&mut self, out: &TickOut) -> Result<(), LinkError>;
    /// Ends the connection (after the last frame).
    fn close(&mut self) -> Result<(), LinkError> {
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("link spec {spec:?}: {msg}")]
    Spec { spec: String, msg: String },
    #[error(
        "{device} is already driven by another writer (its exclusive lock is held); two writers must never drive one robot"
    )]
    Locked { device: String },
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("serial port {device}: {msg}")]
    Serial { device: String, msg: String },
    #[error(
        "link {link} cannot carry {rate_hz} Hz: {bits_per_tick} bits per tick at {bit_rate} bit/s allow at most {max_hz:.1} Hz ({:.0}% of the line)",
        MAX_UTILISATION * 100.0
    )]
    TooSlow {
        link: String,
        rate_hz: f64,
        bits_per_tick: u64,
        bit_rate: u64,
        max_hz: f64,
    },
    #[error("CAN: {0}")]
    Can(String),
    #[error("{0}")]
    Unsupported(String),
}

/// How a serial link encodes ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SerialMode {
    Binary,
    Ascii,
}

/// A parsed link spec.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkSpec {
    Sim,
    Jsonl {
        path: PathBuf,
    },
    Serial {
        path: String,
        baud: u32,
        mode: SerialMode,
    },
    Slcan {
        path: String,
        baud: u32,
        bitrate: u32,
        base_id: u16,
    },
    SocketCan {
        iface: String,
        bitrate: u32,
        base_id: u16,
    },
}

impl LinkSpec {
    /// Parses a spec; relative JSONL paths are taken relative to `base_dir`.
    pub fn parse(spec: &str, base_dir: &Path) -> Result<LinkSpec, LinkError> {
        let bad = |msg: String| LinkError::Spec {
            spec: spec.to_string(),
            msg,
        };
        let (kind, rest) = spec.split_once(':').unwrap_or((spec, ""));
        let (target, query) = rest.split_once('?').unwrap_or((rest, ""));
        let mut params = std::collections::BTreeMap::new();
        for kv in query.split('&').filter(|s| !s.is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| bad(format!("parameter {kv:?} is not key=value")))?;
            params.insert(k.to_string(), v.to_string());
        }
        let mut num = |key: &str, default: u32| -> Result<u32, LinkError> {
            match params.remove(key) {
                None => Ok(default),
                Some(v) => {
                    let parsed = match v.strip_prefix("0x") {
                        Some(h) => u32::from_str_radix(h, 16).ok(),
                        None => v.parse().ok(),
                    };
                    parsed
                        .filter(|&n| n > 0)
                        .ok_or_else(|| bad(format!("{key} = {v:?} is not a positive integer")))
                }
            }
        };
        let need_target = || {
            if target.is_empty() {
                Err(bad(format!(
                    "`{kind}` needs a device, e.g. `{kind}:/dev/ttyUSB0`"
                )))
            } else {
                Ok(target.to_string())
            }
        };
        let parsed = match kind {
            "sim" => LinkSpec::Sim,
            "jsonl" => {
                let p = PathBuf::from(need_target()?);
                LinkSpec::Jsonl {
                    path: if p.is_relative() { base_dir.join(p) } else { p },
                }
            }
            "serial" => {
                let baud = num("baud", 1_000_000)?;
                let mode = match params.remove("mode").as_deref() {
                    None | Some("binary") => SerialMode::Binary,
                    Some("ascii") => SerialMode::Ascii,
                    Some(m) => return Err(bad(format!("mode {m:?} is not binary or ascii"))),
                };
                LinkSpec::Serial {
                    path: need_target()?,
                    baud,
                    mode,
                }
            }
            "slcan" => LinkSpec::Slcan {
                baud: num("baud", 1_000_000)?,
                bitrate: num("bitrate", 1_000_000)?,
                base_id: can_id(num("id", wire::CAN_BASE_ID as u32)?).map_err(bad)?,
                path: need_target()?,
            },
            "socketcan" => LinkSpec::SocketCan {
                bitrate: num("bitrate", 1_000_000)?,
                base_id: can_id(num("id", wire::CAN_BASE_ID as u32)?).map_err(bad)?,
                iface: need_target()?,
            },
            k => {
                return Err(bad(format!(
                    "unknown link {k:?} (sim, jsonl, serial, slcan, socketcan)"
                )))
            }
        };
        if let Some(k) = params.keys().next() {
            return Err(bad(format!("unknown parameter {k:?}")));
        }
        if let LinkSpec::Slcan { bitrate, .. } = parsed {
            slcan_bitrate_code(bitrate).map_err(bad)?;
        }
        Ok(parsed)
    }

    /// Bits one tick occupies and the bit rate of the narrowest part of the link.
    fn budget(&self) -> Vec<(u64, u64)> {
        let n = x2c_shared::NUM_CONTROLS;
        let groups = n.div_ceil(wire::CAN_CHANNELS_PER_FRAME) as u64;
        // 8N1 serial: 10 bits per byte.
        match self {
            LinkSpec::Sim | LinkSpec::Jsonl { .. } => vec![],
            LinkSpec::Serial { baud, mode, .. } => {
                let bytes = match mode {
                    SerialMode::Binary => wire::binary_len(n),
                    SerialMode::Ascii => wire::ascii_max_len(n),
                };
                vec![(bytes as u64 * 10, *baud as u64)]
            }
            LinkSpec::Slcan { baud, bitrate, .. } => vec![
                (groups * (1 + 3 + 1 + 16 + 1) * 10, *baud as u64),
                (groups * wire::can_frame_bits(8), *bitrate as u64),
            ],
            LinkSpec::SocketCan { bitrate, .. } => {
                vec![(groups * wire::can_frame_bits(8), *bitrate as u64)]
            }
        }
    }

    /// Refuses a tick rate the link cannot carry.
    pub fn check_rate(&self, rate_hz: f64) -> Result<(), LinkError> {
        for (bits, bit_rate) in self.budget() {
            let max_hz = bit_rate as f64 * MAX_UTILISATION / bits as f64;
            if rate_hz > max_hz {
                return Err(LinkError::TooSlow {
                    link: self.describe(),
                    rate_hz,
                    bits_per_tick: bits,
                    bit_rate,
                    max_hz,
                });
            }
        }
        Ok(())
    }

    pub fn describe(&self) -> String {
        match self {
            LinkSpec::Sim => "sim".into(),
            LinkSpec::Jsonl { path } => format!("jsonl:{}", path.display()),
            LinkSpec::Serial { path, baud, mode } => {
                format!("serial:{path} ({baud} baud, {mode:?})")
            }
            LinkSpec::Slcan {
                path,
                baud,
                bitrate,
                ..
            } => format!("slcan:{path} ({baud} baud, CAN {bitrate} bit/s)"),
            LinkSpec::SocketCan { iface, bitrate, .. } => {
                format!("socketcan:{iface} (CAN {bitrate} bit/s)")
            }
        }
    }

    /// Opens the link (and takes its device lock).
    pub fn open(&self, profile: &Arc<Profile>) -> Result<Box<dyn Link>, LinkError> {
        Ok(match self {
            LinkSpec::Sim => Box::new(SimLink::default()),
            LinkSpec::Jsonl { path } => Box::new(JsonlLink::create(path)?),
            LinkSpec::Serial { path, baud, mode } => Box::new(serial::SerialLink::open(
                path,
                *baud,
                *mode,
                profile.clone(),
            )?),
            LinkSpec::Slcan {
                path,
                baud,
                bitrate,
                base_id,
            } => Box::new(serial::SlcanLink::open(
                path,
                *baud,
                *bitrate,
                *base_id,
                profile.clone(),
            )?),
            LinkSpec::SocketCan { iface, base_id, .. } => {
                can::open_socketcan(iface, *base_id, profile.clone())?
            }
        })
    }
}

fn can_id(v: u32) -> Result<u16, String> {
    let groups = x2c_shared::NUM_CONTROLS.div_ceil(wire::CAN_CHANNELS_PER_FRAME) as u32;
    if v + groups - 1 > 0x7FF {
        return Err(format!(
            "CAN id {v:#x} + {groups} groups exceeds the 11-bit range"
        ));
    }
    Ok(v as u16)
}

/// The Lawicel `S<n>` code of a CAN bit rate.
pub fn slcan_bitrate_code(bitrate: u32) -> Result<u8, String> {
    Ok(match bitrate {
        10_000 => 0,
        20_000 => 1,
        50_000 => 2,
        100_000 => 3,
        125_000 => 4,
        250_000 => 5,
        500_000 => 6,
        800_000 => 7,
        1_000_000 => 8,
        b => return Err(format!("bitrate {b} is not one SLCAN can set (10k..1M)")),
    })
}

/// A simulated robot: keeps the last frame in memory (for a dry run, the demo and tests).
#[derive(Debug, Default, Clone)]
pub struct SimLink {
    pub last: Arc<Mutex<Option<TickOut>>>,
    pub frames: Arc<std::sync::atomic::AtomicU64>,
}

impl Link for SimLink {
    fn write(&mut self, out: &TickOut) -> Result<(), LinkError> {
        if let Ok(mut l) = self.last.lock() {
            *l = Some(*out);
        }
        self.frames
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }
}

/// One JSON line per tick: `{"t_ms": ..., "tick": n, "flags": f, "controls": {"<name>": value, ...}}`.
pub struct JsonlLink {
    out: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl JsonlLink {
    pub fn create(path: &Path) -> Result<JsonlLink, LinkError> {
        let io = |source| LinkError::Io {
            what: format!("creating {}", path.display()),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let f = std::fs::File::create(path).map_err(io)?;
        Ok(JsonlLink {
            out: std::io::BufWriter::new(f),
            path: path.to_path_buf(),
        })
    }

    fn io(&self, source: std::io::Error) -> LinkError {
        LinkError::Io {
            what: format!("writing {}", self.path.display()),
            source,
        }
    }
}

/// The JSON object of one tick.
pub fn tick_json(out: &TickOut) -> serde_json::Value {
    let mut controls = serde_json::Map::new();
    for (name, v) in x2c_shared::schema::names().zip(out.command) {
        controls.insert(name.to_string(), serde_json::json!(v));
    }
    // `tick` matches the line to the actuator's per-tick stream (`x2c/<p>/ticks`) and to a
    // recorded video's frames; `flags` is the `FLAG_*` byte. A replay reads `t_ms` and
    // `controls` and ignores both, so a link's output replays as it is.
    serde_json::json!({
        "t_ms": out.t_ns as f64 / 1e6,
        "tick": out.tick,
        "flags": out.flags,
        "controls": controls
    })
}

impl Link for JsonlLink {
    fn write(&mut self, out: &TickOut) -> Result<(), LinkError> {
        let line = tick_json(out);
        serde_json::to_writer(&mut self.out, &line).map_err(|e| self.io(e.into()))?;
        self.out.write_all(b"\n").map_err(|e| self.io(e))
    }

    fn close(&mut self) -> Result<(), LinkError> {
        self.out.flush().map_err(|e| self.io(e))
    }
}

impl Drop for JsonlLink {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_refuse_what_they_cannot_carry() {
        let base = Path::new("/cfg");
        assert_eq!(LinkSpec::parse("sim", base).unwrap(), LinkSpec::Sim);
        assert_eq!(
            LinkSpec::parse("jsonl:out/t.jsonl", base).unwrap(),
            LinkSpec::Jsonl {
                path: "/cfg/out/t.jsonl".into()
            }
        );
        let s = LinkSpec::parse("serial:/dev/ttyUSB0?baud=115200&mode=ascii", base).unwrap();
        assert_eq!(
            s,
            LinkSpec::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: 115_200,
                mode: SerialMode::Ascii
            }
        );
        for bad in [
            "serial",
            "serial:/dev/x?baud=fast",
            "serial:/dev/x?speed=3",
            "can:x",
            "slcan:/dev/x?bitrate=300000",
            "slcan:/dev/x?id=0x7FF",
        ] {
            assert!(LinkSpec::parse(bad, base).is_err(), "{bad}");
        }
        // Binary frames: 69 bytes = 690 bits; 115200 baud carries 150 Hz at 90 %.
        let s = LinkSpec::parse("serial:/dev/x?baud=115200", base).unwrap();
        assert!(s.check_rate(100.0).is_ok());
        let e = s.check_rate(500.0).unwrap_err().to_string();
        assert!(
            e.contains("690 bits") && e.contains("115200") && e.contains("150.3"),
            "{e}"
        );
        let s = LinkSpec::parse("serial:/dev/x", base).unwrap();
        assert!(s.check_rate(500.0).is_ok(), "1 Mbaud carries 500 Hz");
        // SLCAN: the serial side (2200 bits) and the CAN side (1350 bits) both count.
        let s = LinkSpec::parse("slcan:/dev/x?baud=3000000&bitrate=500000", base).unwrap();
        assert!(s.check_rate(300.0).is_ok());
        assert!(s
            .check_rate(400.0)
            .unwrap_err()
            .to_string()
            .contains("500000"));
        assert!(LinkSpec::Sim.check_rate(500.0).is_ok());
    }
}
