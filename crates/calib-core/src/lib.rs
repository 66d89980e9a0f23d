//! Line-based targetless LiDAR–camera extrinsic calibration (after Zhang et al., ICRA 2021), full
//! 6-DoF, causal and gated.
//!
//! Pure library: borrowed views in, plain values out; no IPC, no threads of its own (data parallelism
//! through rayon), no clock reads (timestamps arrive as data).
//!
//! Frame convention: the extrinsic is `T_cam_lidar`, mapping LiDAR points into the rectified camera
//! frame: `pixel ~ K · T_cam_lidar · X`.
pub mod estimator;
pub mod geometry;
pub mod image_features;
pub mod lidar_features;
pub mod lsd;
pub mod ndt;
pub mod score;
pub mod search;
pub mod translation;

pub use estimator::{
    CalibrationState, Estimator, EstimatorConfig, FrameReport, ImageStage, LidarStage,
    LocalMapStatus, Prepared, SetError, UnknownKey, UpdateError, UpdateSource,
};
pub use geometry::{Intrinsics, Pose, PoseError};
pub use image_features::{ImageStats, ImageView, PixelFormat};
pub use lidar_features::{LidarStats, ScanView};
