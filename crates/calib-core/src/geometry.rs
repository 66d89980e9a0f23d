//! Frames, intrinsics and the 6-DoF perturbation the search moves in.
//!
//! Convention: the extrinsic is `T_cam_lidar`, mapping a LiDAR point into the rectified camera frame,
//! so that `pixel ~ K · T_cam_lidar · X`. Camera axes: x right, y down, z forward. Pixel centres sit at
//! integer coordinates (KITTI's `P_rect` and OpenCV convention): pixel (col, row) covers
//! `[col - 0.5, col + 0.5]`.

use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};

/// A rigid transform in double precision.
pub type Pose = Isometry3<f64>;

/// Pinhole intrinsics of a rectified image (no distortion).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

/// A 6-vector `[rx, ry, rz, tx, ty, tz]`: rotation angles (radians) about the camera's x, y, z axes and
/// a translation (metres) in the camera frame. Applied on the left: `T' = exp(δ) · T`, so each component
/// moves the projection in one recognisable way (rx: vertical image shift, ry: horizontal shift, rz:
/// image rotation).
pub type Delta = Vector6<f64>;

/// `exp(δ)` as used by the search: rotation from the rotation vector, translation added as is.
pub fn delta_pose(d: &Delta) -> Pose {
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2]));
    Isometry3::from_parts(Translation3::new(d[3], d[4], d[5]), rot)
}

/// Left-perturb a pose: `exp(δ) · T`.
pub fn perturb(t: &Pose, d: &Delta) -> Pose {
    delta_pose(d) * t
}

/// The inverse of [`delta_pose`]: the 6-vector of a (small) transform.
pub fn pose_delta(p: &Pose) -> Delta {
    let r = p.rotation.scaled_axis();
    let t = p.translation.vector;
    Delta::new(r[0], r[1], r[2], t[0], t[1], t[2])
}

/// A 4×4 row-major array (as in report and drift files) to a pose; `None` if not rigid.
pub fn pose_from_row_major(m: &[f64; 16]) -> Option<Pose> {
    let mat = Matrix4::from_row_slice(m);
    pose_from_matrix(&mat)
}

/// A 4×4 matrix to a rigid pose; `None` when it is not finite, its last row is not `[0 0 0 1]`, or its
/// rotation part is not orthonormal with determinant +1 (tolerance 1e-4, the precision of text files).
pub fn pose_from_matrix(mat: &Matrix4<f64>) -> Option<Pose> {
    if mat.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let last = mat.row(3);
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-9 {
        return None;
    }
    let r = mat.fixed_view::<3, 3>(0, 0).into_owned();
    let should_be_identity = r.transpose() * r;
    let off = (should_be_identity - nalgebra::Matrix3::identity())
        .abs()
        .max();
    if off > 1e-4 || (r.determinant() - 1.0).abs() > 1e-4 {
        return None;
    }
    // Re-orthonormalise: text files carry 7 digits.
    let rot = Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity());
    let t = Vector3::new(mat[(0, 3)], mat[(1, 3)], mat[(2, 3)]);
    Some(Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Row-major 16 numbers of a pose.
pub fn pose_to_row_major(p: &Pose) -> [f64; 16] {
    let m = p.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

/// Error of an estimate against the truth, both `T_cam_lidar`: `E = T_est · T_true⁻¹`, expressed in the
/// camera frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseError {
    /// Rotation error about the camera x, y, z axes (degrees), from the rotation vector of `E`.
    pub rot_deg: [f64; 3],
    /// Geodesic rotation angle of `E` (degrees).
    pub angle_deg: f64,
    /// Translation error (metres): the translation part of `E`, i.e. of the left perturbation that
    /// carries the truth onto the estimate (the drift files' `D` has the same form).
    pub trans_m: [f64; 3],
}

impl PoseError {
    pub fn between(est: &Pose, truth: &Pose) -> Self {
        let e = est * truth.inverse();
        let rv = e.rotation.scaled_axis();
        let dt = e.translation.vector;
        PoseError {
            rot_deg: [rv[0].to_degrees(), rv[1].to_degrees(), rv[2].to_degrees()],
            angle_deg: e.rotation.angle().to_degrees(),
            trans_m: [dt[0], dt[1], dt[2]],
        }
    }

    /// Largest per-axis rotation error (degrees).
    pub fn max_axis_deg(&self) -> f64 {
        self.rot_deg.iter().fold(0.0f64, |a, v| a.max(v.abs()))
    }

    /// Mean of the absolute per-axis rotation errors (degrees).
    pub fn mean_axis_deg(&self) -> f64 {
        self.rot_deg.iter().map(|v| v.abs()).sum::<f64>() / 3.0
    }

    pub fn trans_norm_m(&self) -> f64 {
        Vector3::from(self.trans_m).norm()
    }
}

/// The 3×4 projection `K · [R | t]` in f32, laid out for the scoring loop.
#[derive(Clone, Copy, Debug)]
pub struct Projection {
    pub m: [f32; 12],
}

impl Projection {
    pub fn new(k: &Intrinsics, t_cam_lidar: &Pose) -> Self {
        let h = t_cam_lidar.to_homogeneous();
        let kr = |row: usize, c: usize| -> f64 {
            match row {
                0 => k.fx * h[(0, c)] + k.cx * h[(2, c)],
                1 => k.fy * h[(1, c)] + k.cy * h[(2, c)],
                _ => h[(2, c)],
            }
        };
        let mut m = [0.0f32; 12];
        for row in 0..3 {
            for c in 0..4 {
                m[row * 4 + c] = kr(row, c) as f32;
            }
        }
        Projection { m }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delta_roundtrip() {
        let d = Delta::new(0.01, -0.02, 0.005, 0.03, -0.01, 0.02);
        let back = pose_delta(&delta_pose(&d));
        assert!((back - d).norm() < 1e-12);
    }

    #[test]
    fn rigid_check_rejects_scaled_and_sheared() {
        let mut m = [0.0; 16];
        m[0] = 1.0;
        m[5] = 1.0;
        m[10] = 1.0;
        m[15] = 1.0;
        assert!(pose_from_row_major(&m).is_some());
        let mut scaled = m;
        scaled[0] = 1.1;
        assert!(pose_from_row_major(&scaled).is_none());
        let mut nan = m;
        nan[3] = f64::NAN;
        assert!(pose_from_row_major(&nan).is_none());
        let mut proj = m;
        proj[12] = 0.5;
        assert!(pose_from_row_major(&proj).is_none());
    }

    #[test]
    fn pose_error_axes() {
        let truth = delta_pose(&Delta::new(0.1, 0.2, 0.3, 1.0, 2.0, 3.0));
        let est = perturb(
            &truth,
            &Delta::new(0.0, 1f64.to_radians(), 0.0, 0.05, 0.0, 0.0),
        );
        let e = PoseError::between(&est, &truth);
        assert!((e.rot_deg[1] - 1.0).abs() < 1e-9);
        assert!(e.rot_deg[0].abs() < 1e-9 && e.rot_deg[2].abs() < 1e-9);
        assert!((e.angle_deg - 1.0).abs() < 1e-9);
        assert!((e.trans_norm_m() - 0.05).abs() < 1e-9);
    }

    #[test]
    fn projection_matches_pinhole() {
        let k = Intrinsics {
            fx: 700.0,
            fy: 710.0,
            cx: 600.0,
            cy: 180.0,
            width: 1242,
            height: 375,
        };
        let t = delta_pose(&Delta::new(0.02, -0.01, 0.03, 0.1, -0.2, 0.3));
        let p = Projection::new(&k, &t);
        let x = nalgebra::Point3::new(1.0, -0.5, 12.0);
        let c = t * x;
        let u = k.fx * c.x / c.z + k.cx;
        let v = k.fy * c.y / c.z + k.cy;
        let m = &p.m;
        let a = m[0] * 1.0 + m[1] * -0.5 + m[2] * 12.0 + m[3];
        let b = m[4] * 1.0 + m[5] * -0.5 + m[6] * 12.0 + m[7];
        let w = m[8] * 1.0 + m[9] * -0.5 + m[10] * 12.0 + m[11];
        assert!(((a / w) as f64 - u).abs() < 1e-3);
        assert!(((b / w) as f64 - v).abs() < 1e-3);
    }
}
