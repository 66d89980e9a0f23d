//! Per-point times de-skew a scan without a sweep model: on the synthetic street (a clockwise
//! 10 Hz sweep, triggered facing forward, at the street's speed) the line points de-skewed by
//! their times land where the right sweep model puts them, whatever sweep the configuration
//! claims; without times a wrong sweep model de-skews them the wrong way.

use calib_core::Pose;
use calib_core::lidar_features::{LidarConfig, LidarFeatures, LineCloud, ScanView, Sweep};
use calib_datasets::SyntheticWorld;

/// The line points of `scan`, de-skewed under `sweep` for the street's motion over one period.
fn deskewed(world: &SyntheticWorld, scan: &ScanView<'_>, sweep: Sweep) -> LineCloud {
    let cfg = LidarConfig {
        sweep,
        ..LidarConfig::default()
    };
    let mut lidar = LidarFeatures::new(cfg, scan.points.len());
    let mut cloud = LineCloud::with_capacity(scan.points.len());
    lidar.extract(scan, &world.intrinsics, &world.t_cam_lidar, &mut cloud);
    // The sensor moved forward by one period's travel since the scan before.
    let step = world.speed_mps / world.rate_hz;
    let motion = Pose::translation(step, 0.0, 0.0);
    lidar.deskew(&mut cloud, &motion, 1.0 / world.rate_hz, world.rate_hz, 0.0);
    cloud
}

/// The largest distance between the points of two de-skews of the same extraction (metres).
fn largest_gap(a: &LineCloud, b: &LineCloud) -> f32 {
    let mut gap = 0.0f32;
    for (pa, pb) in [(&a.horizontal, &b.horizontal), (&a.vertical, &b.vertical)] {
        assert_eq!(pa.len(), pb.len());
        for i in 0..pa.len() {
            let d = [pa.x[i] - pb.x[i], pa.y[i] - pb.y[i], pa.z[i] - pb.z[i]];
            gap = gap.max((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt());
        }
    }
    gap
}

#[test]
fn per_point_times_deskew_as_the_right_sweep_model_whatever_the_configured_one() {
    let world = SyntheticWorld::new(1);
    let frame = world.frame(4);
    // The street's sensor reaches azimuth `az` at `-az / ω` after facing forward; a driver would
    // stamp from the sweep's start, so the times here carry an offset of their own.
    let omega = std::f32::consts::TAU * world.rate_hz as f32;
    let times: Vec<f32> = frame
        .scan
        .iter()
        .map(|p| 0.05 - p[1].atan2(p[0]) / omega)
        .collect();
    let untimed = ScanView::new(&frame.scan);
    let timed = ScanView {
        points: &frame.scan,
        times: Some(&times),
    };

    let right = deskewed(&world, &untimed, Sweep::Clockwise);
    let wrong = deskewed(&world, &untimed, Sweep::CounterClockwise);
    let by_time = deskewed(&world, &timed, Sweep::CounterClockwise);
    assert!(right.len() > 200, "{} line points", right.len());
    assert_eq!(by_time.horizontal_dt.len(), by_time.horizontal.len());
    assert_eq!(by_time.vertical_dt.len(), by_time.vertical.len());
    assert!(right.horizontal_dt.is_empty() && right.vertical_dt.is_empty());

    // The reference is the median time in the image's centre columns: within a millisecond of
    // facing forward, a centimetre at the street's speed.
    let step = (world.speed_mps / world.rate_hz) as f32;
    let agree = largest_gap(&right, &by_time);
    assert!(agree < 0.1 * step, "times vs the right model: {agree} m");
    // The wrong model moves the view's edges (about 40° off the axis, 11 ms from facing forward)
    // by twice their skew: a fifth of a period's travel.
    let apart = largest_gap(&right, &wrong);
    assert!(apart > 0.15 * step, "the wrong model: {apart} m");
    assert!(apart > 20.0 * agree, "{apart} m against {agree} m");
}

#[test]
fn times_that_are_not_one_a_point_are_refused() {
    let pts = [[1.0f32, 0.0, 0.0, 0.0]; 3];
    let short = [0.0f32; 2];
    let bad = [0.0, f32::NAN, 0.0];
    for times in [&short[..], &bad[..]] {
        let e = LidarFeatures::validate(&ScanView {
            points: &pts,
            times: Some(times),
        })
        .unwrap_err();
        assert!(e.to_string().contains("per-point times"), "{e}");
    }
}
