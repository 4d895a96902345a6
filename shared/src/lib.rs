//! `x2c-shared`: the crate every x2c process uses. It is the one home of the control schema,
//! the message layouts, the service names, the bus helpers, the pipeline config, the model
//! contract and the stage runtime (telemetry, control channel, signals).

#![warn(missing_docs)]

pub mod admit;
pub mod bus;
pub mod config;
pub mod contract;
pub mod default_model;
pub mod exit;
pub mod frame_id;
pub mod hops;
pub mod hosts;
pub mod log;
pub mod msg;
pub mod ratelimit;
pub mod runtime;
pub mod schema;
pub mod stats;
pub mod time;

pub use schema::NUM_CONTROLS;
