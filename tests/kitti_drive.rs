//! The estimator on the shared KITTI drive (real data; fails loudly when the data is missing).

use calib_datasets::{Drift, FrameSource};
use calib_system_tests::{kitti_drive, mean_axis_deg, run, run_with, worst};

#[test]
fn kitti_without_drift_the_published_extrinsic_stays_within_noise() {
    let source = FrameSource::kitti_raw(&kitti_drive()).expect("KITTI drive opens");
    let r = run(&source, &Drift::none(), source.len());
    let (worst, worst_t) = worst(&r.errors);
    // Target of the reliability issue: under 0.15° and 2 cm from the truth with no drift.
    assert!(
        worst < 0.15 && worst_t < 0.02,
        "drifted {worst:.3}° / {:.1} cm from the KITTI calibration",
        worst_t * 100.0
    );
}

/// One pass of the drive under the paper protocol, measured: seed 1 0.077° against 1.563°
/// uncorrected; seed 14 0.549° against 1.049° (0.135° before the standard errors counted lines and
/// the window's correction had to persist: its initial −1° on every axis now waits for three
/// agreeing windows, see README "Known limits").
/// Seed 14 starts −1° on every axis in a stretch where single windows support the right correction
/// by only 5.6–7.5 pooled standard errors, short of the gate's 8: the image-only build needed the
/// consecutive-window path for it (without it 1.103°); the odometry's proposals and the refinement
/// now correct it with that path off (the default).
#[test]
fn kitti_paper_protocol_is_tracked() {
    let source = FrameSource::kitti_raw(&kitti_drive()).expect("KITTI drive opens");
    let n = source.len();
    for (seed, bound) in [(1, 0.4), (14, 0.6)] {
        let drift = Drift::paper(seed, n as u64);
        let r = run(&source, &drift, n);
        let est = mean_axis_deg(&r.errors, 10);
        let none = mean_axis_deg(&r.uncorrected, 10);
        assert!(
            est < bound && est < bound * none,
            "seed {seed}: estimate {est:.3}° against {none:.3}° uncorrected"
        );
    }
}

/// Protocol seed 20, three loops: at frame 82 (drive frame 10) the window once moved a correct
/// extrinsic 0.83° in roll into the scene's second mode, which the frames the odometry carried
/// across its jump at frame 80 object to (`window_z_older`). Measured: max 0.74° per axis over
/// frames ≥ 10, mean 0.135° (0.28° max before the persistence test, whose slower first correction
/// leaves the initial offset longer; 0.83° with `window_z_older` 0 then).
#[test]
fn kitti_window_keeps_out_of_the_second_mode_the_older_frames_refuse() {
    let source = FrameSource::kitti_raw(&kitti_drive()).expect("KITTI drive opens");
    let n = source.len() * 3;
    let drift = Drift::paper(20, n as u64);
    let r = run(&source, &drift, n);
    let (max, _) = worst(&r.errors[10..]);
    assert!(
        max < 0.8,
        "seed 20: max {max:.3}° per axis over frames >= 10"
    );
}

/// The objection counts only frames the odometry carried across a jump: with the odometry off (a
/// camera-side shift, which the LiDAR odometry cannot see, looks like this) nothing is carried, and
/// frames from before an unseen shift must not hold back its correction. Measured with the
/// odometry off, protocol seeds 1–12, before the persistence test: the same 0.216° with and without
/// the objection; when it also counted the uncarried frames since the last change, 0.267°. With
/// it, seed 3: 0.963° against 1.000° uncorrected (0.5 of it before): a camera-side step every 10
/// frames leaves the window too few agreeing windows between steps (README "Known limits").
#[test]
fn kitti_the_objection_leaves_the_image_only_paths_alone() {
    let source = FrameSource::kitti_raw(&kitti_drive()).expect("KITTI drive opens");
    let n = source.len() * 3;
    let drift = Drift::paper(3, n as u64);
    let mut cfg = source.estimator_config();
    cfg.set("odometry_jump_deg", 0.0).expect("a known key");
    let with = run_with(cfg.clone(), &source, &drift, n);
    cfg.set("window_z_older", 0.0).expect("a known key");
    let without = run_with(cfg, &source, &drift, n);
    assert_eq!(with.published, without.published);
    let est = mean_axis_deg(&with.errors, 10);
    let none = mean_axis_deg(&with.uncorrected, 10);
    assert!(
        est < none,
        "seed 3, image only: {est:.3}° against {none:.3}° uncorrected"
    );
}
