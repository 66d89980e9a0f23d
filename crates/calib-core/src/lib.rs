//! Line-based targetless LiDAR–camera extrinsic calibration (after Zhang et al., ICRA 2021), full
//! 6-DoF, causal and gated.
//!
//! Pure library: borrowed views in, plain values out; no IPC, no threads of its own (data parallelism
//! through rayon), no clock reads (timestamps arrive as data).
//!
//! Frame convention: the extrinsic is `T_cam_lidar`, mapping LiDAR points into the rectified camera
//! frame: `pixel ~ K · T_cam_lidar · X`.
pub mod beams;
pub mod camera;
pub mod cells;
pub mod config;
pub mod decide;
pub mod estimator;
pub mod geometry;
pub mod image_features;
pub mod lidar_features;
pub mod local_map;
pub mod lsd;
pub mod ndt;
pub mod persistence;
pub mod score;
pub mod search;
pub mod spacing;
pub mod time_offset;
pub mod translation;

pub use camera::{Camera, CameraModel, Undistortion};
pub use estimator::{
    CalibrationState, Estimator, EstimatorConfig, FrameReport, ImageStage, LidarStage,
    LocalMapStatus, Prepared, SetError, UnknownKey, UpdateError, UpdateSource,
};
pub use geometry::{Intrinsics, Pose, PoseError};
pub use image_features::{Detail, ImageStats, ImageView, PixelFormat};
pub use lidar_features::{LidarStats, ScanView};

/// The CPU lacks instruction-set extensions this build was compiled to use (on x86_64 the workspace
/// targets x86-64-v3, see `.cargo/config.toml`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MissingCpuFeatures(pub Vec<&'static str>);

impl std::fmt::Display for MissingCpuFeatures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "this build uses {} (target-cpu x86-64-v3, .cargo/config.toml) and this CPU lacks them; \
             rebuild with RUSTFLAGS=\"-C target-cpu=x86-64\"",
            self.0.join(", ")
        )
    }
}

impl std::error::Error for MissingCpuFeatures {}

/// Whether this CPU has the extensions the build was compiled for. A binary calls it first, so that
/// a build for a newer CPU says why it cannot run instead of dying of an illegal instruction
/// somewhere in the first frame.
pub fn check_cpu() -> Result<(), MissingCpuFeatures> {
    #[allow(unused_mut)]
    let mut missing = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! need {
            ($($f:tt),*) => {$(
                if cfg!(target_feature = $f) && !std::arch::is_x86_feature_detected!($f) {
                    missing.push($f);
                }
            )*};
        }
        need!(
            "avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "lzcnt", "movbe"
        );
    }
    if missing.is_empty() {
        Ok(())
    } else {
        Err(MissingCpuFeatures(missing))
    }
}
