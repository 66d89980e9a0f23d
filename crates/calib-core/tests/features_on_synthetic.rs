//! Feature stages and the search on the synthetic street, where the truth is exact.

use calib_core::geometry::{Delta, Projection, perturb};
use calib_core::image_features::{ImageConfig, ImageFeatures, ScoreMap};
use calib_core::lidar_features::{LidarConfig, LidarFeatures, LineCloud};
use calib_core::{Estimator, EstimatorConfig, ScanView};
use calib_datasets::SyntheticWorld;

/// Share of a cloud's points within `r` pixels of a kept image line.
fn near_lines(
    cloud: &calib_core::lidar_features::PointsSoA,
    p: &Projection,
    dist2: &[f32],
    w: usize,
    h: usize,
    r: f32,
) -> f64 {
    let m = &p.m;
    let mut near = 0;
    for i in 0..cloud.len() {
        let (x, y, z) = (cloud.x[i], cloud.y[i], cloud.z[i]);
        let wz = m[8] * x + m[9] * y + m[10] * z + m[11];
        let u = ((m[0] * x + m[1] * y + m[2] * z + m[3]) / wz).round();
        let v = ((m[4] * x + m[5] * y + m[6] * z + m[7]) / wz).round();
        if wz > 0.5
            && u >= 0.0
            && v >= 0.0
            && (u as usize) < w
            && (v as usize) < h
            && dist2[v as usize * w + u as usize] <= r * r
        {
            near += 1;
        }
    }
    near as f64 / cloud.len().max(1) as f64
}

#[test]
fn line_points_land_on_image_lines_for_any_ring_count() {
    for rings in [64usize, 32, 16] {
        let mut world = SyntheticWorld::new(5);
        world.rings = rings;
        let f = world.frame(3);
        let k = world.intrinsics;
        let mut lidar = LidarFeatures::new(LidarConfig::default(), 300_000);
        let mut lines = LineCloud::with_capacity(50_000);
        let stats = lidar.extract(
            &ScanView { points: &f.scan },
            &k,
            &world.t_cam_lidar,
            &mut lines,
        );
        assert_eq!(stats.rings, rings, "ring count from the scan order");
        assert!(
            lines.horizontal.len() > 30 && lines.vertical.len() > 20,
            "{rings} rings: {stats:?}"
        );
        let mut img = ImageFeatures::new(k.width, k.height, ImageConfig::default());
        let (mut c, mut fi) = (ScoreMap::new(1242, 375), ScoreMap::new(1242, 375));
        img.process(&f.image.view(), 0, &mut c, &mut fi)
            .expect("image");
        let p = Projection::new(&k, &world.t_cam_lidar);
        // Each kind is tested against the error it sees: horizontal lines against pitch (a vertical
        // image shift), vertical lines against yaw (a horizontal one).
        let pitch = Projection::new(
            &k,
            &perturb(
                &world.t_cam_lidar,
                &Delta::new(1f64.to_radians(), 0.0, 0.0, 0.0, 0.0, 0.0),
            ),
        );
        let yaw = Projection::new(
            &k,
            &perturb(
                &world.t_cam_lidar,
                &Delta::new(0.0, 1f64.to_radians(), 0.0, 0.0, 0.0, 0.0),
            ),
        );
        for (name, cloud, off) in [
            ("horizontal", &lines.horizontal, pitch),
            ("vertical", &lines.vertical, yaw),
        ] {
            let at = near_lines(cloud, &p, img.dist2(), 1242, 375, 2.0);
            let away = near_lines(cloud, &off, img.dist2(), 1242, 375, 2.0);
            // A 16-ring sensor sees each edge with a third of the points, and its rings are 1.8° apart:
            // the contrast is real but smaller.
            let margin = if rings >= 32 { 0.1 } else { 0.02 };
            assert!(
                at > 0.3 && at > away + margin,
                "{rings} rings, {name}: {at:.2} near lines at the truth, {away:.2} 1° off"
            );
        }
    }
}

#[test]
fn confidence_separates_calibrated_from_miscalibrated() {
    let world = SyntheticWorld::new(1);
    let mut est = Estimator::new(
        EstimatorConfig::default(),
        world.intrinsics,
        world.t_cam_lidar,
    );
    let mut last = None;
    for i in 0..4 {
        let f = world.frame(i);
        last = Some(
            est.update(
                &f.image.view(),
                &ScanView { points: &f.scan },
                f.stamp_s,
                i as u64,
            )
            .expect("frame"),
        );
    }
    let r = last.expect("ran");
    eprintln!("F_c at the truth: {}", r.confidence_before);
    assert!(
        r.confidence_before >= 0.8,
        "calibrated F_c {}",
        r.confidence_before
    );
    // Covariance: symmetric, positive, and tighter in rotation than the 10° cap.
    let c = r.covariance;
    assert!((c - c.transpose()).abs().max() < 1e-12);
    for i in 0..6 {
        assert!(c[(i, i)] > 0.0);
    }
    for i in 0..3 {
        assert!(
            c[(i, i)].sqrt() < 1f64.to_radians(),
            "rotation std {}°",
            c[(i, i)].sqrt().to_degrees()
        );
    }
    // Shift the mount by 1°: the next frame must say miscalibrated.
    let mut est2 = Estimator::new(
        EstimatorConfig::default(),
        world.intrinsics,
        perturb(
            &world.t_cam_lidar,
            &Delta::new(0.0, 1f64.to_radians(), 0.0, 0.0, 0.0, 0.0),
        ),
    );
    let mut states = Vec::new();
    let mut fcs = Vec::new();
    for i in 0..3 {
        let f = world.frame(i);
        let r = est2
            .update(
                &f.image.view(),
                &ScanView { points: &f.scan },
                f.stamp_s,
                i as u64,
            )
            .expect("frame");
        states.push(r.state);
        fcs.push(r.confidence_before);
    }
    eprintln!("F_c 1° off: {fcs:?}");
    // Measured: 0.85 with one frame in the window, 0.65 and 0.58 once it fills (0.88 at the truth).
    assert!(
        fcs.iter().all(|&c| c < r.confidence_before) && fcs[1..].iter().all(|&c| c < 0.8),
        "F_c with a 1° error: {fcs:?}"
    );
    assert!(
        states.contains(&calib_core::CalibrationState::Correcting),
        "{states:?}"
    );
}
