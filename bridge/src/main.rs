//! `x2c-bridge`: see the library docs. A thin main: arguments, logging, the exit code.

use clap::Parser;

fn main() {
    // Zenoh reports refused connections only in its log: this layer counts them.
    let refusals = x2c_bridge::session::Refusals::default();
    // Zenoh's own info lines name the session's id, which on a loopback set is derived from
    // its password: keep them out of the log unless asked for (RUST_LOG). Set before any
    // thread of this process exists (the first thing `main` does), which makes it sound.
    if std::env::var_os("RUST_LOG").is_none() {
        std::env::set_var("RUST_LOG", "info,zenoh=warn,zenoh_transport=warn");
    }
    // Zenoh's worker pools, sized for a bridge (`session::ZENOH_RUNTIME`), unless the lab sets
    // its own. Same rule as above: before any thread exists.
    if std::env::var_os(x2c_bridge::session::ZENOH_RUNTIME_ENV).is_none() {
        std::env::set_var(
            x2c_bridge::session::ZENOH_RUNTIME_ENV,
            x2c_bridge::session::ZENOH_RUNTIME,
        );
    }
    x2c_shared::log::init_with(None, refusals.layer());
    let args = x2c_bridge::Args::parse();
    let span = x2c_shared::log::process_span("bridge", args.generation);
    x2c_shared::exit::main(span, |_| false, || x2c_bridge::run(args, refusals));
}
