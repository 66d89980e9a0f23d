//! Data sources for the calibrator: KITTI raw and object readers, the DRIFT.json drift schedule, and
//! a seeded synthetic street world with exact ground truth.
pub mod drift;
pub mod error;
pub mod kitti;
pub mod rings;
pub mod source;
pub mod synthetic;

pub use drift::{Drift, DriftTransform, apply_drift};
pub use error::ReadError;
pub use kitti::{Calibration, Image, RawDrive};
pub use rings::{keep_rings, kept_ring_indices};
pub use source::{Frame, FrameSource, KITTI_IMAGE_DELAY_S, SourceError, parse_frame_range};
pub use synthetic::SyntheticWorld;
