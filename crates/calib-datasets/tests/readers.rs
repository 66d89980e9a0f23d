//! Readers on the shared KITTI data (fail loudly when it is missing) and parser robustness.

use std::path::{Path, PathBuf};

use calib_core::geometry::Projection;
use calib_datasets::kitti::{self, CalibFile, ObjectFolder, parse_velodyne_bin};
use calib_datasets::{Drift, RawDrive};
use proptest::prelude::*;

fn shared(rel: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/kitti")
        .join(rel);
    assert!(p.exists(), "shared KITTI data missing at {}", p.display());
    p
}

/// Share of a scan's points in front of the camera that land inside the image.
fn in_image(points: &[[f32; 4]], cal: &kitti::Calibration) -> (usize, usize) {
    let p = Projection::new(&cal.intrinsics, &cal.t_cam_lidar);
    let m = &p.m;
    let (w, h) = (cal.intrinsics.width as f32, cal.intrinsics.height as f32);
    let mut front = 0;
    let mut inside = 0;
    for q in points {
        let z = m[8] * q[0] + m[9] * q[1] + m[10] * q[2] + m[11];
        if z > 1.0 {
            front += 1;
            let u = (m[0] * q[0] + m[1] * q[1] + m[2] * q[2] + m[3]) / z;
            let v = (m[4] * q[0] + m[5] * q[1] + m[6] * q[2] + m[7]) / z;
            if (0.0..w).contains(&u) && (0.0..h).contains(&v) {
                inside += 1;
            }
        }
    }
    (front, inside)
}

#[test]
fn raw_drive_opens_with_timestamps_and_calibration() {
    let d = RawDrive::open(&shared("2011_09_26_drive_0013")).expect("drive opens");
    assert_eq!(d.frames.len(), 36);
    assert_eq!(d.frames[0].stem, "0000000000");
    let dt = d.frames[1].stamp_s - d.frames[0].stamp_s;
    assert!((dt - 0.1).abs() < 0.01, "10 Hz timestamps, got {dt}");
    // Camera 2 fires as the sweep passes forward; the sweep ends about half a turn later.
    for f in &d.frames {
        let lag = f.scan_lag_s.expect("image and sweep-end timestamps");
        assert!(
            (0.03..0.06).contains(&lag),
            "{}: scan ends {lag} s after the image",
            f.stem
        );
    }
    let k = d.calibration.intrinsics;
    assert_eq!((k.width, k.height), (1242, 375));
    assert!((k.fx - 721.5377).abs() < 1e-3);
    // The LiDAR origin sits ~27 cm behind and ~8 cm above camera 2 (KITTI's rig), seen from the camera.
    let t = d.calibration.t_cam_lidar.translation.vector;
    assert!(t.z < -0.2 && t.z > -0.35 && t.y < 0.0, "{t:?}");
}

#[test]
fn object_folders_read_their_own_calibration() {
    let f = ObjectFolder::open(&shared("object_training/training")).expect("object folder opens");
    assert_eq!(f.frames.len(), 4);
    for (files, calib) in &f.frames {
        let img = kitti::read_png(&files.image).expect("png");
        let cal = kitti::object_calibration(calib, (img.width, img.height)).expect("calibration");
        let scan = kitti::read_velodyne_bin(&files.scan).expect("bin");
        let (front, inside) = in_image(&scan, &cal);
        // A full sweep: a good part of the points in front of the camera are in its view.
        assert!(
            inside * 5 > front,
            "{}: {inside} of {front} in the image",
            files.stem
        );
    }
}

proptest! {
    #[test]
    fn bin_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        let r = parse_velodyne_bin(&bytes);
        if bytes.is_empty() || bytes.len() % 16 != 0 {
            prop_assert!(r.is_err());
        }
        if let Ok(p) = r {
            prop_assert_eq!(p.len(), bytes.len() / 16);
            prop_assert!(p.iter().all(|q| q.iter().all(|v| v.is_finite())));
        }
    }

    #[test]
    fn calib_parser_never_panics(text in "[A-Za-z_0-9:. \\-\\n]{0,200}") {
        if let Ok(c) = CalibFile::parse(Path::new("x.txt"), &text) {
            let _ = c.get("P2", 12);
        }
    }

    #[test]
    fn drift_parser_never_panics(text in "[\\[\\]{}\":,0-9.a-zA-Z \\-]{0,200}") {
        let _ = Drift::parse(Path::new("d.json"), &text);
    }

    #[test]
    fn drift_parser_rejects_non_rigid(scale in 1.01f64..3.0) {
        let json = format!("{{\"events\": [{{\"frame\": 0, \"D\": [{scale},0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}}]}}");
        prop_assert!(Drift::parse(Path::new("d.json"), &json).is_err());
    }
}
