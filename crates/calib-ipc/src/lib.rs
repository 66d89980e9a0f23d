//! Thin iceoryx2 glue between the calibration core and the processes of the sidecar.
//!
//! - [`setup`]: the deployment prefix, node creation with dead-node cleanup, the shared clock.
//! - [`services`]: every service with its QoS, in one place, so that all processes open them alike.
//! - [`producer`]: the shim sensor drivers link: loan → write once in place → send → notify.
//! - [`sensors`]: the consumer side of the sensor services, with header validation.
//! - [`extrinsics`]: the extrinsics channel (latest value + change events) and the subscriber library
//!   for fusion processes.

pub mod extrinsics;
pub mod producer;
pub mod sensors;
pub mod services;
pub mod setup;
pub mod validate;

pub use setup::{Ipc, Prefix, now_ns};
