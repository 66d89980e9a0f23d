//! The wire types of the sidecar: what travels through iceoryx2 shared memory between the sensor
//! producers, the calibrator daemon and the fusion processes.
//!
//! Every type is `#[repr(C)]`, `ZeroCopySend` and carries an explicit, stable type name, so two
//! processes agree on the layout no matter how each was compiled. Every service is created with the
//! [`SCHEMA_ATTRIBUTE`] attribute set to [`SCHEMA_VERSION`]: a process built against another schema
//! version refuses to connect instead of misreading memory. Nothing here has logic but
//! [`scan_payload_len`], the size of a scan's layout.
//!
//! Conventions: stamps are nanoseconds of the host's `CLOCK_MONOTONIC` (one clock for every process
//! on the vehicle computer); matrices are row-major; `T_cam_lidar` maps a LiDAR point into the
//! rectified camera frame (`pixel ~ K · T_cam_lidar · X`).

use iceoryx2::prelude::ZeroCopySend;

/// Bumped on every change of a type below or of a service's meaning.
pub const SCHEMA_VERSION: u32 = 4;

/// The service attribute key that carries [`SCHEMA_VERSION`].
pub const SCHEMA_ATTRIBUTE: &str = "calib.schema_version";

/// Version of the estimator whose output an [`Extrinsics`] message carries.
pub const ALGORITHM_VERSION: u32 = 1;

/// Service names, relative to the deployment prefix (`<prefix>/<name>`).
pub mod services {
    /// Camera frames: [`super::CameraFrameHeader`] + pixel bytes.
    pub const CAMERA_FRAMES: &str = "camera/frames";
    /// LiDAR scans: [`super::LidarScanHeader`] + points.
    pub const LIDAR_SCANS: &str = "lidar/scans";
    /// Camera intrinsics and image size: [`super::CameraInfo`] (latest value).
    pub const CAMERA_INFO: &str = "camera/info";
    /// The calibrator's output: [`super::Extrinsics`] (latest value plus change events).
    pub const EXTRINSICS: &str = "calib/extrinsics";
    /// Evaluation only: the true extrinsic of each replayed scan, [`super::TrueExtrinsic`].
    pub const GROUND_TRUTH: &str = "eval/true_extrinsic";
}

/// `CameraFrameHeader::pixel_format`: one byte of luma per pixel.
pub const PIXEL_GRAY8: u32 = 1;
/// `CameraFrameHeader::pixel_format`: three bytes R, G, B per pixel.
pub const PIXEL_RGB8: u32 = 2;

/// `LidarScanHeader::point_layout`: `x, y, z, intensity` as `f32`, 16 bytes per point, metres in the
/// LiDAR frame.
pub const POINTS_XYZI_F32: u32 = 1;

/// `CameraInfo::distortion_model`: the image is rectified, no distortion left.
pub const DISTORTION_NONE: u32 = 0;
/// `CameraInfo::distortion_model`: OpenCV's model, `distortion` = `[k1, k2, p1, p2, k3, k4, k5, k6]`
/// (zeros where a camera has fewer).
pub const DISTORTION_OPENCV: u32 = 1;
/// `CameraInfo::distortion_model`: OpenCV's fisheye (Kannala–Brandt) model, `distortion` =
/// `[k1, k2, k3, k4, 0, 0, 0, 0]`.
pub const DISTORTION_FISHEYE: u32 = 2;

/// `Extrinsics::state` values.
pub mod state {
    /// Nothing estimated yet: the initial or restored extrinsic.
    pub const INITIAL: u32 = 0;
    /// The extrinsic fits the scene; nothing to correct.
    pub const MONITORING: u32 = 1;
    /// A miscalibration is detected; no better extrinsic has passed the gate yet.
    pub const CORRECTING: u32 = 2;
    /// A corrected extrinsic passed the gate.
    pub const CONVERGED: u32 = 3;
    /// The last frames had too few line features to judge; the extrinsic is held.
    pub const FEATURELESS: u32 = 4;
    /// No sensor frames arrive (producer gone or stalled); the extrinsic is held.
    pub const NO_INPUT: u32 = 5;
}

/// User header of a camera frame; the payload is `height · stride` pixel bytes.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[type_name("calib::CameraFrameHeader")]
#[repr(C)]
pub struct CameraFrameHeader {
    pub schema_version: u32,
    pub sensor_id: u32,
    /// Counts frames from 0 for the producer's lifetime.
    pub sequence: u64,
    /// When the exposure was taken.
    pub capture_stamp_ns: u64,
    /// When the payload was complete and the sample sent.
    pub publish_stamp_ns: u64,
    pub width: u32,
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    pub pixel_format: u32,
}

/// One LiDAR point in the [`POINTS_XYZI_F32`] layout.
pub type LidarPoint = [f32; 4];

/// `LidarScanHeader::time_layout`: the scan carries no per-point times.
pub const TIMES_NONE: u32 = 0;
/// `LidarScanHeader::time_layout`: after the points, `point_count` `f32` times (when each point was
/// measured, seconds after the scan's earliest point), four to a [`LidarPoint`] element, the last
/// one padded with zeros ([`scan_payload_len`]).
pub const TIMES_F32_AFTER_POINTS: u32 = 1;

/// Payload elements of a scan of `point_count` points, with or without its times.
pub const fn scan_payload_len(point_count: usize, timed: bool) -> usize {
    if timed {
        point_count + point_count.div_ceil(4)
    } else {
        point_count
    }
}

/// User header of a LiDAR scan; the payload is `point_count` points of `point_stride` bytes, then
/// their times when `time_layout` says so.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[type_name("calib::LidarScanHeader")]
#[repr(C)]
pub struct LidarScanHeader {
    pub schema_version: u32,
    pub sensor_id: u32,
    /// Counts scans from 0 for the producer's lifetime (a replay counts across loops).
    pub sequence: u64,
    /// Time of the sweep (KITTI: the scan's timestamp).
    pub capture_stamp_ns: u64,
    pub publish_stamp_ns: u64,
    pub point_count: u32,
    pub point_stride: u32,
    pub point_layout: u32,
    /// [`TIMES_NONE`] or [`TIMES_F32_AFTER_POINTS`].
    pub time_layout: u32,
}

/// Camera intrinsics of the images on [`services::CAMERA_FRAMES`].
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[type_name("calib::CameraInfo")]
#[repr(C)]
pub struct CameraInfo {
    pub schema_version: u32,
    pub sensor_id: u32,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion_model: u32,
    pub reserved: u32,
    pub distortion: [f64; 8],
}

/// Fixed-size, NUL-padded frame name.
pub type FrameName = [u8; 32];

/// One published extrinsic estimate.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("calib::Extrinsics")]
#[repr(C)]
pub struct Extrinsics {
    pub schema_version: u32,
    pub algorithm_version: u32,
    /// Counts published messages from 0 for the daemon's lifetime.
    pub sequence: u64,
    /// Target frame of the transform (the camera).
    pub parent_frame: FrameName,
    /// Source frame of the transform (the LiDAR).
    pub child_frame: FrameName,
    /// Rotation of `T_cam_lidar`, row-major 3×3.
    pub rotation: [f64; 9],
    /// Translation of `T_cam_lidar`, metres.
    pub translation: [f64; 3],
    /// Covariance of `[rx, ry, rz, tx, ty, tz]` (rad², m²), left perturbation in the camera frame,
    /// row-major 6×6.
    pub covariance: [f64; 36],
    /// F_c: the share of the 728 neighbours scoring below this extrinsic over the window.
    pub confidence: f64,
    /// One of [`state`].
    pub state: u32,
    /// Frames dropped by the daemon since it started (pressure, shed late, bad input).
    pub dropped_frames: u32,
    /// Sequence numbers of the newest camera frame and LiDAR scan the estimate used.
    pub camera_sequence: u64,
    pub lidar_sequence: u64,
    /// Oldest LiDAR scan in the score window.
    pub window_first_lidar_sequence: u64,
    /// Publish stamp of the newest LiDAR scan used, and of this message.
    pub source_publish_stamp_ns: u64,
    pub publish_stamp_ns: u64,
    /// Accepted extrinsic changes since the daemon started.
    pub accepted_updates: u64,
    /// 1: the verdict on the extrinsic in effect when the newest frame arrived, before its update,
    /// is that it was wrong (a correction was published on this frame, or a mount move the
    /// odometry saw awaits the image's confirmation); 0: it holds, or no frame was judged.
    pub miscalibrated: u32,
    pub reserved: u32,
}

/// Evaluation only: the true extrinsic of a replayed scan (the calibration with the simulated drift).
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[type_name("calib::TrueExtrinsic")]
#[repr(C)]
pub struct TrueExtrinsic {
    pub schema_version: u32,
    pub reserved: u32,
    pub lidar_sequence: u64,
    /// Row-major 4×4 `T_cam_lidar`.
    pub t_cam_lidar: [f64; 16],
}
