//! ROS 2 glue of the sidecar: the messages the bridge publishes ([`msgs`]) and the conversion of
//! ROS 2 sensor messages into the producer shim ([`ingest`]). The sensor messages themselves and
//! the bag reader are `calib_datasets::ros_msgs` and `calib_datasets::bag`.

pub mod ingest;
pub mod msgs;
