//! Data sources for the calibrator: KITTI raw and object readers, rig files, folders of frames and
//! PCD clouds, the DRIFT.json drift schedule, and
//! a seeded synthetic street world with exact ground truth.
pub mod bag;
#[cfg(feature = "cli")]
pub mod cli;
pub mod drift;
pub mod error;
pub mod frames_dir;
pub mod kitti;
pub mod pcd;
pub mod rig;
pub mod rings;
pub mod ros_msgs;
pub mod source;
pub mod synthetic;
pub mod warp;

pub use drift::{Drift, DriftTransform, apply_drift};
pub use error::ReadError;
pub use frames_dir::FramesDir;
pub use kitti::{Calibration, Image, RawDrive};
pub use pcd::{Cloud, TimedScan, read_pcd};
pub use rig::Rig;
pub use rings::{keep_rings, kept_ring_indices};
pub use source::{Frame, FrameSource, KITTI_IMAGE_DELAY_S, SourceError, parse_frame_range};
pub use synthetic::SyntheticWorld;
