//! The ways a frame's feature stages can be run — side by side ([`Estimator::update`]), one after
//! the other (the daemon, when an image comes before its scan), or the line segments first and the
//! maps beside the LiDAR stage once the scan is there — give the same estimates, bit for bit; and
//! so does the daemon's refinement climb run between frames ([`Estimator::refine_ahead`]).

use calib_core::geometry::{Delta, perturb, pose_to_row_major};
use calib_core::{Estimator, EstimatorConfig, Prepared, ScanView, UpdateSource};
use calib_datasets::SyntheticWorld;

#[test]
fn every_way_of_running_the_feature_stages_gives_the_same_estimates() {
    let world = SyntheticWorld::new(2);
    // Off by a degree and a few centimetres, so the searches move and the gate decides.
    let start = perturb(
        &world.t_cam_lidar,
        &Delta::new(0.012, -0.015, 0.01, 0.03, -0.02, 0.02),
    );
    let new = || Estimator::new(EstimatorConfig::default(), world.intrinsics, start);
    let (mut together, mut in_turn, mut lines_first) = (new(), new(), new());
    let (mut updates, mut refinements, mut climbed_ahead) = (0, 0, 0);
    for i in 0..12 {
        let f = world.frame(i);
        let image = f.image.view();
        let scan = ScanView::new(&f.scan);
        let a = together
            .update(&image, &scan, f.stamp_s, i as u64)
            .expect("frame");

        let image_stats = in_turn.prepare_image(&image).expect("image");
        let (lidar, local_map) = in_turn.prepare_lidar(&scan, f.stamp_s).expect("scan");
        let b = in_turn.search(
            i as u64,
            Prepared {
                image: image_stats,
                lidar,
                local_map,
            },
        );

        lines_first.stages().0.detect(&image).expect("lines");
        let prepared = lines_first
            .prepare_detected(&scan, f.stamp_s)
            .expect("scan");
        let c = lines_first.search(i as u64, prepared);
        lines_first.refine_ahead();
        climbed_ahead += c.climbed_ahead as usize;
        refinements += (a.update == Some(UpdateSource::Refinement)) as usize;

        let bits =
            |r: &calib_core::FrameReport| pose_to_row_major(&r.extrinsic).map(|v| v.to_bits());
        assert_eq!(bits(&a), bits(&b), "frame {i}: one stage after the other");
        assert_eq!(bits(&a), bits(&c), "frame {i}: lines first");
        assert_eq!((a.state, a.update), (c.state, c.update), "frame {i}");
        assert_eq!(a.confidence.to_bits(), c.confidence.to_bits(), "frame {i}");
        updates += a.update.is_some() as usize;
    }
    assert!(updates > 0, "the searches never moved: nothing compared");
    assert!(
        refinements > 0 && climbed_ahead >= refinements,
        "{refinements} refinements, {climbed_ahead} of the frames' refinements climbed ahead"
    );
}

#[test]
fn maps_without_detected_lines_are_refused() {
    let world = SyntheticWorld::new(2);
    let mut est = Estimator::new(
        EstimatorConfig::default(),
        world.intrinsics,
        world.t_cam_lidar,
    );
    let f = world.frame(0);
    let err = est
        .prepare_detected(&ScanView::new(&f.scan), f.stamp_s)
        .expect_err("no lines were detected");
    assert!(err.to_string().contains("no image detected"), "{err}");
}

/// The daemon's budget runs the odometry alone on a frame it does not judge (NDT on a thinned
/// scan: only the jump check needs it), and completes the LiDAR stage when that odometry saw a
/// jump: completed, it is the LiDAR stage run in one go, bit for bit (a motion near a jump is
/// registered at full precision); away from a jump, the thinned motion is within a twentieth of the
/// jump threshold of the full one, and the next frame's local map lacks that frame's lines only.
#[test]
fn the_odometry_then_the_lines_is_the_lidar_stage() {
    use calib_core::LocalMapStatus;
    let world = SyntheticWorld::new(3);
    let cfg = EstimatorConfig::default();
    let new = || Estimator::new(cfg.clone(), world.intrinsics, world.t_cam_lidar);
    let (mut whole, mut split) = (new(), new());
    let motion = |s: &LocalMapStatus| match *s {
        LocalMapStatus::Registered {
            step_m,
            step_deg,
            jump,
            ..
        } => (step_m, step_deg, jump.is_some()),
        LocalMapStatus::Reset(_) => (f64::NAN, f64::NAN, false),
    };
    let threshold_deg = cfg.odometry_jump_deg;
    for i in 0..7 {
        let mut f = world.frame(i);
        if i == 6 {
            // The LiDAR's mount turns by twice the threshold about its vertical axis.
            let (s, c) = (2.0 * threshold_deg as f32).to_radians().sin_cos();
            for p in &mut f.scan {
                let (x, y) = (p[0], p[1]);
                (p[0], p[1]) = (c * x + s * y, -s * x + c * y);
            }
        }
        let scan = ScanView::new(&f.scan);
        let a = whole.prepare_lidar(&scan, f.stamp_s).expect("scan");
        let status = split.prepare_odometry(&scan, f.stamp_s).expect("scan");
        let (am, bm) = (motion(&a.1), motion(&status));
        assert_eq!(am.2, i == 6, "frame {i}: jump seen {:?}", a.1);
        if i <= 1 {
            // The first registrations: nothing settled to compare them with, so at full precision.
            let b = split.prepare_lines(&scan, status);
            assert_eq!(a, b, "frame {i}");
        } else if am.2 {
            // The jump, registered at full precision; it is told against a prediction (the motion
            // before) that the thinning moved.
            let jump = |s: &LocalMapStatus| match *s {
                LocalMapStatus::Registered { jump: Some(j), .. } => j.pose,
                _ => panic!("frame {i}: no jump in {s:?}"),
            };
            let off_deg = (jump(&a.1).inverse() * jump(&status))
                .rotation
                .angle()
                .to_degrees();
            assert!(
                off_deg < threshold_deg / 20.0,
                "frame {i}: the jumps {off_deg}° apart"
            );
            assert!((am.1 - bm.1).abs() < 1e-6, "frame {i}: {am:?} {bm:?}");
            let b = split.prepare_lines(&scan, status);
            assert_eq!(a.0, b.0, "frame {i}: the line points are the scan's");
        } else {
            assert_eq!(bm.2, am.2, "frame {i}");
            assert!(
                (am.1 - bm.1).abs() < threshold_deg / 20.0,
                "frame {i}: {am:?} {bm:?}"
            );
            assert!((am.0 - bm.0).abs() < 0.02, "frame {i}: {am:?} {bm:?}");
            let b = split.prepare_lines(&scan, status);
            assert_eq!(a.0, b.0, "frame {i}: the line points are the scan's");
        }
    }
    // A frame with the odometry alone: the next frame merges one scan fewer.
    let f = world.frame(7);
    let scan = ScanView::new(&f.scan);
    whole.prepare_lidar(&scan, f.stamp_s).expect("scan");
    split.prepare_odometry(&scan, f.stamp_s).expect("scan");
    let f = world.frame(8);
    let scan = ScanView::new(&f.scan);
    let merged = |s: LocalMapStatus| match s {
        LocalMapStatus::Registered { scans, .. } => scans,
        LocalMapStatus::Reset(_) => 0,
    };
    let (_, a) = whole.prepare_lidar(&scan, f.stamp_s).expect("scan");
    let (_, b) = split.prepare_lidar(&scan, f.stamp_s).expect("scan");
    assert_eq!(merged(b), merged(a) - 1);
}
