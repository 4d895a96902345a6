//! The crate's one integration-test binary (`autotests = false`): every former
//! `tests/*.rs` is a module here, so the helpers and the dependencies are compiled and
//! linked once, not once per file.

mod common;

mod bench;
mod collect;
mod dataset_cli;
mod demo;
mod exit_codes;
mod face_track;
mod foreign;
mod hosts;
mod log_format;
mod monitor;
mod refuse;
// Sessions need the `session` feature (`make test` builds with it).
#[cfg(feature = "session")]
mod session;
mod sigkill;
mod structure;
mod supervise;
mod train_e2e;
mod video;
mod warp_cli;
mod warp_e2e;
mod warp_reference;
