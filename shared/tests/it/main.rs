//! The crate's one integration-test binary (`autotests = false`): every former
//! `tests/*.rs` is a module here, so the helpers and the dependencies are compiled and
//! linked once, not once per file.

mod bus_handshake;
mod control_host;
mod doorbell;
