//! The estimator on the synthetic street, where the truth is exact.

use calib_core::CalibrationState;
use calib_core::geometry::{Delta, delta_pose};
use calib_datasets::{Drift, FrameSource};
use calib_system_tests::{mean_axis_deg, run, worst};

fn rot(rx: f64, ry: f64, rz: f64) -> calib_core::Pose {
    delta_pose(&Delta::new(
        rx.to_radians(),
        ry.to_radians(),
        rz.to_radians(),
        0.0,
        0.0,
        0.0,
    ))
}

#[test]
fn a_one_degree_mount_shift_about_every_axis_is_corrected() {
    let mut finals = Vec::new();
    for seed in 1..=3u64 {
        let source = FrameSource::synthetic(seed, 12);
        let drift = Drift {
            events: vec![(0, rot(1.0, -1.0, 1.0))],
        };
        let r = run(&source, &drift, 12);
        let last = r.errors.last().expect("frames ran").max_axis_deg();
        assert!(
            last < 0.3,
            "seed {seed}: still {last:.3}° off after 12 frames (started at 1°)"
        );
        assert!(
            r.states.contains(&CalibrationState::Converged),
            "seed {seed}: never converged"
        );
        finals.push(last);
    }
    let mean = finals.iter().sum::<f64>() / finals.len() as f64;
    eprintln!("final largest-axis errors, seeds 1-3: {finals:.3?}");
    assert!(
        mean < 0.2,
        "mean final error {mean:.3}° over seeds (finals {finals:?})"
    );
}

#[test]
fn a_half_degree_jump_mid_run_is_detected_and_corrected() {
    let source = FrameSource::synthetic(1, 20);
    let drift = Drift {
        events: vec![(10, rot(0.5, 0.5, -0.5))],
    };
    let r = run(&source, &drift, 20);
    // Before the jump: calibrated and left alone.
    assert!(
        r.errors[..10].iter().all(|e| e.max_axis_deg() < 0.05),
        "moved before the jump"
    );
    // The jump is detected within two frames (`converged` is only reported by a detection that the
    // same frame's update resolved)…
    assert!(
        r.states[10..13].iter().any(|s| matches!(
            s,
            CalibrationState::Correcting | CalibrationState::Converged
        )),
        "no miscalibration detected after the jump: {:?}",
        &r.states[10..13]
    );
    // …and mostly corrected within five. Measured: the odometry proposal takes the 0.5° jump to
    // 0.26° on the worst axis on the jump's own frame; later updates keep it within 0.26° (the
    // image-only newest-frame path, `odometry_jump_deg=0`: 0.27° and 0.28°).
    let after = r.errors[15..]
        .iter()
        .map(|e| e.max_axis_deg())
        .fold(0.0, f64::max);
    assert!(
        after < 0.35,
        "still {after:.3}° off five frames after the jump"
    );
}

#[test]
fn without_drift_the_published_extrinsic_stays_put() {
    let source = FrameSource::synthetic(2, 25);
    let r = run(&source, &Drift::none(), 25);
    let (worst, worst_t) = worst(&r.errors);
    assert!(
        worst < 0.15 && worst_t < 0.02,
        "moved {worst:.3}° / {:.1} cm without any drift",
        worst_t * 100.0
    );
    assert!(mean_axis_deg(&r.errors, 0) < 0.05);
}

/// Frames `frames` of `source` through `est`, each frame's report.
fn reports(
    est: &mut calib_core::Estimator,
    source: &FrameSource,
    frames: impl Iterator<Item = usize>,
) -> Vec<calib_core::FrameReport> {
    frames
        .map(|f| {
            let fr = source.load(f).expect("frame loads");
            est.update(
                &fr.image.view(),
                &calib_core::ScanView::new(&fr.scan),
                fr.stamp_s,
                f as u64,
            )
            .expect("valid frame")
        })
        .collect()
}

/// The scans merged into the local map on each frame, frames `skip` apart.
fn merged_scans(skip: usize) -> Vec<usize> {
    let source = FrameSource::synthetic(1, 16);
    let t = source.t_calib();
    let mut est = calib_core::Estimator::new(source.estimator_config(), source.intrinsics(), t);
    reports(&mut est, &source, (0..16).step_by(skip))
        .iter()
        .map(|r| match r.local_map {
            calib_core::LocalMapStatus::Registered { scans, .. } => scans,
            calib_core::LocalMapStatus::Reset(_) => 1,
        })
        .collect()
}

#[test]
fn the_local_map_spans_the_same_time_when_frames_are_skipped() {
    // Every frame: the scan and the two before it, 0.2 s of travel.
    assert_eq!(merged_scans(1)[..6], [1, 2, 3, 3, 3, 3]);
    // Every other frame (a daemon shedding under load): the scan and the one before it, 0.2 s,
    // not the 0.4 s three scans would span.
    assert_eq!(merged_scans(2)[..6], [1, 2, 2, 2, 2, 2]);
}

/// The time offset the estimator ends at on the synthetic street (whose camera exposes as the
/// LiDAR faces it: 0 exactly), started from `start_s` and told the rig does not state it.
fn estimated_time_offset(start_s: f64, frames: usize) -> (f64, f64) {
    let source = FrameSource::synthetic(1, frames);
    let mut cfg = source.estimator_config();
    (cfg.lidar.image_delay_s, cfg.lidar.image_delay_known) = (start_s, false);
    let t = source.t_calib();
    let mut est = calib_core::Estimator::new(cfg, source.intrinsics(), t);
    let worst = reports(&mut est, &source, 0..frames)
        .iter()
        .map(|r| calib_core::geometry::PoseError::between(&r.extrinsic, &t).max_axis_deg())
        .fold(0.0, f64::max);
    (est.time_offset_s(), worst)
}

#[test]
fn an_unknown_time_offset_is_estimated_from_the_scene() {
    // 12 ms off: 12 cm of travel at the street's 10 m/s, what a translation along it would look like.
    let (end, worst) = estimated_time_offset(0.012, 60);
    eprintln!(
        "from 12 ms: {:+.1} ms, rotation within {worst:.3}°",
        end * 1e3
    );
    assert!(
        end.abs() <= 0.0015,
        "started 12 ms off, ended at {:+.1} ms",
        end * 1e3
    );
    assert!(worst < 0.15, "the rotation moved {worst:.3}° meanwhile");
    // Started right, it stays.
    let (end, _) = estimated_time_offset(0.0, 60);
    eprintln!("from 0 ms: {:+.1} ms", end * 1e3);
    assert!(
        end.abs() <= 0.0015,
        "started right, ended at {:+.1} ms",
        end * 1e3
    );
}
