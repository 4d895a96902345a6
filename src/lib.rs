//! The `x2c` command: starts and supervises the four stage processes (`up`), stops them
//! (`down`), reports on them (`status`), runs the embedded default (`demo`) and measures the
//! bus (`bench`). The stages themselves live in `services/`; everything they share lives in
//! `shared/`.

pub mod bench;
pub mod bridge;
pub mod cleanup;
pub mod collect;
pub mod demo;
pub mod down;
pub mod estop;
pub mod monitor;
pub mod procs;
pub mod record;
pub mod relay;
pub mod report;
pub mod session;
pub mod status;
pub mod supervisor;
pub mod swap;
