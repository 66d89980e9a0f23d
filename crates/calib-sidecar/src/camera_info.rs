//! The camera on the wire ([`CameraInfo`]) and in the estimator ([`Camera`]).

use calib_core::{Camera, CameraModel, Intrinsics};
use calib_msgs::{CameraInfo, DISTORTION_FISHEYE, DISTORTION_NONE, DISTORTION_OPENCV};

/// The message a producer publishes for `camera` (the schema version is the producer's to set).
pub fn camera_info(camera: &Camera) -> CameraInfo {
    let k = camera.k;
    let (distortion_model, distortion) = match camera.model {
        CameraModel::Pinhole => (DISTORTION_NONE, [0.0; 8]),
        CameraModel::OpenCv(d) => (DISTORTION_OPENCV, d),
        CameraModel::Fisheye(d) => {
            let mut c = [0.0; 8];
            c[..4].copy_from_slice(&d);
            (DISTORTION_FISHEYE, c)
        }
    };
    CameraInfo {
        width: k.width,
        height: k.height,
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        distortion_model,
        distortion,
        ..Default::default()
    }
}

/// The camera a [`CameraInfo`] describes, or what is wrong with it (the field named).
pub fn camera_of(i: &CameraInfo) -> Result<Camera, String> {
    if i.width == 0 || i.height == 0 {
        return Err(format!("width × height is {}x{}", i.width, i.height));
    }
    let finite = [i.fx, i.fy, i.cx, i.cy]
        .iter()
        .chain(&i.distortion)
        .all(|v| v.is_finite());
    if !finite || i.fx <= 0.0 || i.fy <= 0.0 {
        return Err(format!(
            "fx {} fy {} cx {} cy {} distortion {:?}: not finite, or a focal length ≤ 0",
            i.fx, i.fy, i.cx, i.cy, i.distortion
        ));
    }
    let model = match i.distortion_model {
        DISTORTION_NONE => CameraModel::Pinhole,
        DISTORTION_OPENCV => CameraModel::opencv(&i.distortion).unwrap_or(CameraModel::Pinhole),
        DISTORTION_FISHEYE => {
            let d = &i.distortion;
            CameraModel::Fisheye([d[0], d[1], d[2], d[3]])
        }
        other => {
            return Err(format!(
                "distortion_model {other} is none of 0 (none), 1 (opencv), 2 (fisheye)"
            ));
        }
    };
    Ok(Camera {
        k: Intrinsics {
            fx: i.fx,
            fy: i.fy,
            cx: i.cx,
            cy: i.cy,
            width: i.width,
            height: i.height,
        },
        model,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_model_round_trips() {
        let k = Intrinsics {
            fx: 1000.0,
            fy: 990.0,
            cx: 960.0,
            cy: 600.0,
            width: 1920,
            height: 1200,
        };
        for model in [
            CameraModel::Pinhole,
            CameraModel::opencv(&[-0.1, 0.05, 0.001, 0.002, 0.01]).unwrap(),
            CameraModel::Fisheye([0.1, -0.01, 0.002, 0.0]),
        ] {
            let c = Camera { k, model };
            assert_eq!(camera_of(&camera_info(&c)), Ok(c));
        }
        let mut bad = camera_info(&Camera::pinhole(k));
        bad.distortion_model = 7;
        assert!(camera_of(&bad).unwrap_err().contains("distortion_model 7"));
        bad.distortion_model = DISTORTION_NONE;
        bad.fx = f64::NAN;
        assert!(camera_of(&bad).is_err());
    }
}
