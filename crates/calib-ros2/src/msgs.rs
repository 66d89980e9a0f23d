//! The ROS 2 messages the bridge publishes (`tf2_msgs/msg/TFMessage`,
//! `diagnostic_msgs/msg/DiagnosticArray`), and how an [`Extrinsics`] becomes them.

use calib_datasets::ros_msgs::{Header, Time};
use calib_ipc::extrinsics::{frame_name_str, state_name};
use calib_msgs::{Extrinsics, state};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

/// `geometry_msgs/msg/Vector3`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/msg/Transform`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

/// `DiagnosticStatus::level` values.
pub mod level {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}

/// `diagnostic_msgs/msg/DiagnosticArray`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// The extrinsic as tf: the LiDAR frame (child) in the camera frame (parent), so that tf maps
/// LiDAR points into the camera frame as `T_cam_lidar` does.
pub fn tf_of(e: &Extrinsics, stamp: Time) -> TFMessage {
    let r = Matrix3::from_row_slice(&e.rotation);
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let [x, y, z] = e.translation;
    TFMessage {
        transforms: vec![TransformStamped {
            header: Header {
                stamp,
                frame_id: frame_name_str(&e.parent_frame),
            },
            child_frame_id: frame_name_str(&e.child_frame),
            transform: Transform {
                translation: Vector3 { x, y, z },
                rotation: Quaternion {
                    x: q.i,
                    y: q.j,
                    z: q.k,
                    w: q.w,
                },
            },
        }],
    }
}

/// Counters of the bridge that go into its diagnostics.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct BridgeCounters {
    pub images_published: u64,
    pub clouds_published: u64,
    pub camera_infos_published: u64,
    /// Messages that could not be decoded or converted (malformed CDR, an unknown encoding, a
    /// cloud whose fields do not fit its point_step), warned about and dropped.
    pub malformed_dropped: u64,
    /// Messages the shim refused (too large for the shared memory, or no camera info yet).
    pub publish_failed: u64,
    pub tf_published: u64,
}

/// The calibrator's state as one diagnostic status: level WARN while the verdict is
/// miscalibrated or the scene has no lines to judge by, STALE with no input, else OK.
pub fn diagnostics_of(e: &Extrinsics, stamp: Time, bridge: &BridgeCounters) -> DiagnosticArray {
    let lvl = match e.state {
        state::NO_INPUT => level::STALE,
        _ if e.miscalibrated == 1 => level::WARN,
        state::FEATURELESS => level::WARN,
        _ => level::OK,
    };
    let cov: Vec<String> = (0..6)
        .map(|i| format!("{:.3e}", e.covariance[i * 7]))
        .collect();
    let kv = |key: &str, value: String| KeyValue {
        key: key.into(),
        value,
    };
    DiagnosticArray {
        header: Header {
            stamp,
            frame_id: String::new(),
        },
        status: vec![DiagnosticStatus {
            level: lvl,
            name: "calib: LiDAR-camera extrinsic".into(),
            message: state_name(e.state).into(),
            hardware_id: format!(
                "{}->{}",
                frame_name_str(&e.child_frame),
                frame_name_str(&e.parent_frame)
            ),
            values: vec![
                kv("state", state_name(e.state).into()),
                kv("confidence", format!("{:.4}", e.confidence)),
                kv("miscalibrated", (e.miscalibrated == 1).to_string()),
                kv(
                    "covariance_diagonal (rx ry rz rad^2, tx ty tz m^2)",
                    cov.join(" "),
                ),
                // The daemon publishes one message per frame it processed.
                kv("frames_processed", (e.sequence + 1).to_string()),
                kv("frames_dropped", e.dropped_frames.to_string()),
                kv("accepted_updates", e.accepted_updates.to_string()),
                kv("lidar_sequence", e.lidar_sequence.to_string()),
                kv(
                    "bridge_clouds_published",
                    bridge.clouds_published.to_string(),
                ),
                kv(
                    "bridge_images_published",
                    bridge.images_published.to_string(),
                ),
                kv(
                    "bridge_malformed_dropped",
                    bridge.malformed_dropped.to_string(),
                ),
            ],
        }],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calib_datasets::ros_msgs::{decode, encode};
    use calib_ipc::extrinsics::frame_name;

    fn extrinsics() -> Extrinsics {
        let r = Rotation3::from_euler_angles(0.1, -1.2, 2.3);
        let mut rotation = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                rotation[i * 3 + j] = r[(i, j)];
            }
        }
        let mut covariance = [0.0; 36];
        covariance[0] = 1e-6;
        Extrinsics {
            schema_version: calib_msgs::SCHEMA_VERSION,
            algorithm_version: 1,
            sequence: 41,
            parent_frame: frame_name("camera"),
            child_frame: frame_name("lidar"),
            rotation,
            translation: [0.1, -0.2, 0.3],
            covariance,
            confidence: 0.99,
            state: state::CONVERGED,
            dropped_frames: 2,
            camera_sequence: 5,
            lidar_sequence: 5,
            window_first_lidar_sequence: 3,
            source_publish_stamp_ns: 0,
            publish_stamp_ns: 0,
            accepted_updates: 3,
            miscalibrated: 1,
            reserved: 0,
        }
    }

    #[test]
    fn tf_carries_the_extrinsic_to_1e_12() {
        let e = extrinsics();
        let tf: TFMessage = decode(&encode(&tf_of(&e, Time::from_ns(7)))).expect("round trip");
        let t = &tf.transforms[0];
        assert_eq!(
            (t.header.frame_id.as_str(), t.child_frame_id.as_str()),
            ("camera", "lidar")
        );
        let q = t.transform.rotation;
        let q = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        let r = q.to_rotation_matrix();
        for i in 0..9 {
            assert!((r[(i / 3, i % 3)] - e.rotation[i]).abs() < 1e-12);
        }
        assert_eq!(
            t.transform.translation,
            Vector3 {
                x: 0.1,
                y: -0.2,
                z: 0.3
            }
        );
    }

    #[test]
    fn diagnostics_warn_while_miscalibrated() {
        let mut e = extrinsics();
        let d = diagnostics_of(&e, Time::default(), &BridgeCounters::default());
        assert_eq!(d.status[0].level, level::WARN);
        assert!(
            d.status[0]
                .values
                .iter()
                .any(|kv| kv.key == "frames_dropped" && kv.value == "2")
        );
        e.miscalibrated = 0;
        assert_eq!(
            diagnostics_of(&e, Time::default(), &BridgeCounters::default()).status[0].level,
            level::OK
        );
        e.state = state::NO_INPUT;
        assert_eq!(
            diagnostics_of(&e, Time::default(), &BridgeCounters::default()).status[0].level,
            level::STALE
        );
        let back: DiagnosticArray = decode(&encode(&d)).expect("round trip");
        assert_eq!(back, d);
    }
}
