//! Feature stages and the search on the synthetic street, where the truth is exact.

use calib_core::geometry::{Delta, Projection, perturb};
use calib_core::image_features::{ImageConfig, ImageFeatures, ScoreMaps};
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
        let stats = lidar.extract(&ScanView::new(&f.scan), &k, &world.t_cam_lidar, &mut lines);
        assert_eq!(stats.rings, rings, "ring count from the scan order");
        assert!(
            lines.horizontal.len() > 30 && lines.vertical.len() > 20,
            "{rings} rings: {stats:?}"
        );
        let mut img = ImageFeatures::new(k.width, k.height, ImageConfig::default());
        let mut maps = ScoreMaps::new(1242, 375);
        img.process(&f.image.view(), 0, &mut maps).expect("image");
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
                &ScanView::new(&f.scan),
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
    // Covariance: symmetric, positive, and well inside the 10° cap in rotation.
    let c = r.covariance;
    assert!((c - c.transpose()).abs().max() < 1e-12);
    for i in 0..6 {
        assert!(c[(i, i)] > 0.0);
    }
    for i in 0..3 {
        assert!(
            c[(i, i)].sqrt() < 3f64.to_radians(),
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
    // The verdict needs the windows before the correction to agree with it (persistence): 12 frames.
    for i in 0..12 {
        let f = world.frame(i);
        let r = est2
            .update(
                &f.image.view(),
                &ScanView::new(&f.scan),
                f.stamp_s,
                i as u64,
            )
            .expect("frame");
        states.push(r.state);
        fcs.push(r.confidence_before);
    }
    eprintln!("F_c 1° off: {fcs:?}");
    // One frame is weak evidence (measured 0.85–0.96); with the window full it must say miscalibrated
    // (measured 0.58–0.69, against 0.88–1.0 at the truth).
    assert!(
        fcs[2] < 0.8 && fcs[2] < r.confidence_before,
        "F_c with a 1° error: {fcs:?}"
    );
    assert!(
        states.contains(&calib_core::CalibrationState::Correcting),
        "{states:?}"
    );
}

#[test]
fn featureless_frames_publish_nothing_and_say_why() {
    let world = SyntheticWorld::new(1);
    let k = world.intrinsics;
    let mut est = Estimator::new(EstimatorConfig::default(), k, world.t_cam_lidar);
    let f = world.frame(0);
    // A blank (fog) image with a real scan.
    let blank = vec![128u8; (k.width * k.height) as usize];
    let view = calib_core::ImageView {
        width: k.width,
        height: k.height,
        stride: k.width as usize,
        format: calib_core::PixelFormat::Gray8,
        data: &blank,
    };
    let r = est
        .update(&view, &ScanView::new(&f.scan), 0.0, 0)
        .expect("valid input");
    assert_eq!(r.state, calib_core::CalibrationState::Featureless);
    assert!(r.update.is_none());
    // A real image with a scan of a smooth sphere: no depth discontinuity anywhere.
    let sphere: Vec<[f32; 4]> = (0..64)
        .flat_map(|ring| (0..1800).map(move |c| (ring, c)))
        .map(|(ring, c)| {
            let el = (2.0 - 0.42 * ring as f32).to_radians();
            let az = std::f32::consts::PI - std::f32::consts::TAU * c as f32 / 1800.0;
            [
                20.0 * el.cos() * az.cos(),
                20.0 * el.cos() * az.sin(),
                20.0 * el.sin(),
                0.0,
            ]
        })
        .collect();
    let r = est
        .update(&f.image.view(), &ScanView::new(&sphere), 0.1, 1)
        .expect("valid input");
    assert_eq!(r.state, calib_core::CalibrationState::Featureless);
    assert_eq!(r.points_h + r.points_v, 0);
    assert_eq!(r.extrinsic, world.t_cam_lidar);
}

#[test]
fn time_going_backwards_resets_the_local_map() {
    let world = SyntheticWorld::new(1);
    let mut est = Estimator::new(
        EstimatorConfig::default(),
        world.intrinsics,
        world.t_cam_lidar,
    );
    let mut status = Vec::new();
    for (i, stamp) in [(0usize, 0.0), (1, 0.1), (2, 0.2), (0, 0.0), (1, 0.1)] {
        let f = world.frame(i);
        status.push(
            est.update(
                &f.image.view(),
                &ScanView::new(&f.scan),
                stamp,
                status.len() as u64,
            )
            .expect("frame")
            .local_map,
        );
    }
    use calib_core::estimator::ResetReason;
    assert_eq!(
        status[0],
        calib_core::LocalMapStatus::Reset(ResetReason::FirstScan)
    );
    assert!(
        matches!(
            status[2],
            calib_core::LocalMapStatus::Registered { scans: 3, .. }
        ),
        "{:?}",
        status[2]
    );
    assert_eq!(
        status[3],
        calib_core::LocalMapStatus::Reset(ResetReason::TimeBackwards)
    );
    assert!(
        matches!(
            status[4],
            calib_core::LocalMapStatus::Registered { scans: 2, .. }
        ),
        "{:?}",
        status[4]
    );
}

#[test]
fn invalid_scans_are_refused_without_changing_state() {
    let world = SyntheticWorld::new(1);
    let mut est = Estimator::new(
        EstimatorConfig::default(),
        world.intrinsics,
        world.t_cam_lidar,
    );
    let f = world.frame(0);
    let mut bad = f.scan.clone();
    bad[7][1] = f32::NAN;
    let e = est
        .update(&f.image.view(), &ScanView::new(&bad), 0.0, 0)
        .unwrap_err();
    assert!(e.to_string().contains("point 7"), "{e}");
    assert!(
        est.update(&f.image.view(), &ScanView::new(&[]), 0.0, 0)
            .is_err()
    );
    // Nothing was ingested: the next good frame is still the first scan.
    let r = est
        .update(&f.image.view(), &ScanView::new(&f.scan), 0.0, 0)
        .expect("good frame");
    assert_eq!(
        r.local_map,
        calib_core::LocalMapStatus::Reset(calib_core::estimator::ResetReason::FirstScan)
    );
}

/// The local-map status of each frame of `replay` (frames of the street, each stamped as its own
/// frame at 10 Hz), the LiDAR mount turned by `step` from the `moved_at`-th of them on.
fn statuses_with_a_mount_step(
    est: &mut Estimator,
    world: &SyntheticWorld,
    replay: &[usize],
    moved_at: usize,
    step: &calib_core::Pose,
) -> Vec<calib_core::LocalMapStatus> {
    replay
        .iter()
        .enumerate()
        .map(|(n, &i)| {
            let f = world.frame(i);
            let mut scan = f.scan.clone();
            if n >= moved_at {
                calib_datasets::drift::apply_drift(&mut scan, &world.t_cam_lidar, step);
            }
            est.update(
                &f.image.view(),
                &ScanView::new(&scan),
                i as f64 * 0.1,
                n as u64,
            )
            .expect("frame")
            .local_map
        })
        .collect()
}

/// How far the calibration carried by the jump lands from the extrinsic after the mount's step
/// (`[rx, ry, rz, tx, ty, tz]`).
fn carried_off_truth(
    world: &SyntheticWorld,
    jump: &calib_core::estimator::MountJump,
    t_after: &calib_core::Pose,
) -> nalgebra::Vector6<f64> {
    let carried = calib_core::estimator::shifted_by_jump(&world.t_cam_lidar, &jump.pose);
    calib_core::geometry::pose_delta(&(carried * t_after.inverse()))
}

#[test]
fn a_lidar_mount_jump_is_seen_by_the_odometry_and_carried_into_the_extrinsic() {
    let world = SyntheticWorld::new(1);
    let cfg = EstimatorConfig {
        odometry_jump_deg: 0.4,
        ..EstimatorConfig::default()
    };
    let mut est = Estimator::new(cfg, world.intrinsics, world.t_cam_lidar);
    // The mount turns by 0.5° about every camera axis between scans 3 and 4 (0.87° in all).
    let d = 0.5f64.to_radians();
    let step = calib_core::geometry::delta_pose(&Delta::new(d, -d, d, 0.0, 0.0, 0.0));
    let t_after = step * world.t_cam_lidar;
    let replay: Vec<usize> = (0..7).collect();
    let statuses = statuses_with_a_mount_step(&mut est, &world, &replay, 4, &step);
    for (i, status) in statuses.into_iter().enumerate() {
        let calib_core::LocalMapStatus::Registered { jump, .. } = status else {
            assert_eq!(i, 0, "frame {i} not registered: {status:?}");
            continue;
        };
        if i == 4 {
            let j = jump.expect("the mount jump is seen on its own frame");
            assert_eq!((j.scans, j.trusted), (1, true));
            let e = carried_off_truth(&world, &j, &t_after);
            // NDT on the synthetic street (ground removed, few structures) is looser than on KITTI,
            // where the carried extrinsic of 30 protocol steps was within 0.14° per axis (mean 0.03°).
            let (left, held) = (e.fixed_rows::<3>(0).norm(), 3f64.sqrt() * d);
            assert!(
                left < 0.5 * held,
                "carried extrinsic {:.3}° from the truth, the held one {:.3}°",
                left.to_degrees(),
                held.to_degrees()
            );
            assert!(e.fixed_rows::<3>(3).norm() < 1e-9, "translation kept");
        } else {
            assert!(
                jump.is_none(),
                "frame {i}: a jump where the mount held: {jump:?}"
            );
        }
    }
}

#[test]
fn a_mount_jump_right_after_a_reset_is_told_apart_by_a_witness() {
    let world = SyntheticWorld::new(1);
    let d = 0.5f64.to_radians();
    let step = calib_core::geometry::delta_pose(&Delta::new(d, -d, d, 0.0, 0.0, 0.0));
    let t_after = step * world.t_cam_lidar;
    // The first registration after a reset has no motion to compare with: a jump in it, or in
    // the second, shows only as the second departing from the first (before the witness, a jump
    // in the first was proposed on the second, inverted). The witness is the motion before the
    // reset where there was one (a seam: time going backwards at frame 4), else the third
    // registration (the run's start), and the second's departure goes to the image untrusted.
    for (replay, reset_at) in [
        (&[0usize, 1, 2, 3, 4][..], 0usize),
        (&[0, 1, 2, 3, 0, 1, 2, 3][..], 4),
    ] {
        for first_moved in [1usize, 2] {
            let mut est = Estimator::new(
                EstimatorConfig::default(),
                world.intrinsics,
                world.t_cam_lidar,
            );
            let moved_at = reset_at + first_moved;
            let jumps: Vec<_> =
                statuses_with_a_mount_step(&mut est, &world, replay, moved_at, &step)
                    .into_iter()
                    .enumerate()
                    .filter_map(|(n, status)| match status {
                        calib_core::LocalMapStatus::Registered { jump: Some(j), .. } => {
                            Some((n, j))
                        }
                        _ => None,
                    })
                    .collect();
            let case = format!("reset at frame {reset_at}, mount moved at {moved_at}");
            let told_at = if reset_at == 0 { 3 } else { reset_at + 2 };
            // Told on `told_at`, trusted, with the scans from the mount's move to it.
            let mut expected = vec![(told_at, told_at + 1 - moved_at, true)];
            if reset_at == 0 {
                expected.insert(0, (2, 1, false));
            }
            assert_eq!(
                jumps
                    .iter()
                    .map(|(n, j)| (*n, j.scans, j.trusted))
                    .collect::<Vec<_>>(),
                expected,
                "{case}"
            );
            let told = jumps.last().expect("a jump").1;
            let e = carried_off_truth(&world, &told, &t_after);
            let (left, held) = (e.fixed_rows::<3>(0).norm(), 3f64.sqrt() * d);
            assert!(
                left < 0.5 * held,
                "{case}: carried extrinsic {:.3}° from the truth, the held one {:.3}°",
                left.to_degrees(),
                held.to_degrees()
            );
        }
    }
}
