//! The gate, on drifting runs of the synthetic street and of the KITTI drive: published changes bring
//! the extrinsic towards the truth, most of them one by one, and a bad one costs little.
//!
//! A gate strict enough that no change is ever worse (the earlier 10 standard errors in every frame)
//! never corrected the KITTI drive at all: its score is too noisy for that. The pooled gate tracks the
//! drift: over twelve protocol seeds (`calib-eval --paper-drift 1..12 --loops 3`) the mean error is
//! 0.45° against 1.28° uncorrected, and 103 of its 131 changes were better or within 0.1° of the one
//! they replaced; the worst was 1.16° worse (seed 4, the one seed that ends worse than 0.52°). The
//! bounds asserted here hold on the runs below with a margin.

use calib_core::{EstimatorConfig, PoseError, UpdateSource};
use calib_datasets::{Drift, FrameSource};
use calib_system_tests::{Run, kitti_drive, mean_axis_deg, run, run_with};

/// Every change of the published extrinsic, as (frame, error of the new one, error of the old one),
/// both against the truth of that frame (geodesic degrees, metres).
fn changes(r: &Run) -> Vec<(usize, f64, f64, f64, f64)> {
    (1..r.published.len())
        .filter(|&k| r.published[k] != r.published[k - 1])
        .map(|k| {
            let new = PoseError::between(&r.published[k], &r.truths[k]);
            let old = PoseError::between(&r.published[k - 1], &r.truths[k]);
            (
                k,
                new.angle_deg,
                old.angle_deg,
                new.trans_norm_m(),
                old.trans_norm_m(),
            )
        })
        .collect()
}

/// Per publishing test: its changes' mean geodesic error before and after, in degrees. The four that
/// correct a detected miscalibration must each bring the extrinsic nearer the truth on average; the
/// refinement, which follows the score between corrections, may lose up to `refine_slack_deg` (on
/// KITTI it carries the scene's own offset: seed 1 measured 0.499° → 0.499° over 12 changes; over
/// protocol seeds 1–12 per-axis 0.236° → 0.214°, 38 of 113 changes worse).
///
/// A source with fewer than 3 changes is not judged by its mean (that is one or two changes, which
/// [`assert_changes_help`] bounds one by one): with the odometry proposal on, the image-only
/// newest-frame path sees only the frames the odometry did not explain, and on synthetic seed 1 it
/// publishes twice, at frames 12 and 14 (+0.23°, then −0.17° geodesic). Its own test is the run with
/// the odometry off, where it catches the steps.
fn assert_each_source_helps(name: &str, r: &Run, refine_slack_deg: f64) {
    let all = changes(r);
    for src in UpdateSource::ALL {
        let ch: Vec<_> = all
            .iter()
            .copied()
            .filter(|&(k, ..)| r.sources[k] == Some(src))
            .collect();
        if ch.len() < 3 {
            continue;
        }
        let n = ch.len() as f64;
        let new = ch.iter().map(|c| c.1).sum::<f64>() / n;
        let old = ch.iter().map(|c| c.2).sum::<f64>() / n;
        eprintln!(
            "{name}: {} changes by {}: {old:.3}° -> {new:.3}°",
            ch.len(),
            src.name()
        );
        let slack = if src == UpdateSource::Refinement {
            refine_slack_deg
        } else {
            0.0
        };
        assert!(
            new < old + slack,
            "{name}: changes by {} do not help: {ch:?}",
            src.name()
        );
    }
}

/// At least `share` of the changes are no more than 0.1° / 2 cm worse than what they replace, none is
/// more than `max_increase_deg` worse, and the run as a whole ends far better than doing nothing.
fn assert_changes_help(name: &str, r: &Run, share: f64, max_increase_deg: f64) {
    let ch = changes(r);
    assert!(
        !ch.is_empty(),
        "{name}: the drift must be corrected at least once for the check to mean anything"
    );
    let good = ch
        .iter()
        .filter(|&&(_, new, old, tn, to)| new <= old + 0.1 && tn <= to + 0.02)
        .count();
    let worst = ch
        .iter()
        .map(|&(_, new, old, ..)| new - old)
        .fold(f64::NEG_INFINITY, f64::max);
    eprintln!(
        "{name}: {good} of {} published changes better or within 0.1°; largest increase of the \
         geodesic error {worst:+.3}°",
        ch.len()
    );
    assert!(
        good as f64 >= share * ch.len() as f64,
        "{name}: only {good} of {} changes help: {ch:?}",
        ch.len()
    );
    assert!(
        worst <= max_increase_deg,
        "{name}: a change made the error {worst:.3}° worse: {ch:?}"
    );
    let est = mean_axis_deg(&r.errors, 10);
    let none = mean_axis_deg(&r.uncorrected, 10);
    assert!(
        est < 0.5 * none,
        "{name}: {est:.3}° mean error against {none:.3}° uncorrected"
    );
}

#[test]
fn synthetic_drift_runs_publish_changes_that_help() {
    for seed in [1, 3] {
        let src = FrameSource::synthetic(seed, 40);
        let drift = Drift::paper(seed, 40);
        let r = run(&src, &drift, 40);
        assert_changes_help(&format!("synthetic seed {seed}"), &r, 0.7, 0.5);
        assert_each_source_helps(&format!("synthetic seed {seed}"), &r, 0.0);
        // The image-only paths on their own, as for a camera that turns on its mount (the LiDAR's
        // odometry then sees nothing).
        let name = format!("synthetic seed {seed}, odometry off");
        let r = run_with(odometry_off(&src), &src, &drift, 40);
        assert_changes_help(&name, &r, 0.7, 0.5);
        assert_each_source_helps(&name, &r, 0.0);
    }
}

fn odometry_off(src: &FrameSource) -> EstimatorConfig {
    let mut cfg = src.estimator_config();
    cfg.set("odometry_jump_deg", 0.0).expect("a known key");
    cfg
}

#[test]
fn kitti_drift_run_publishes_changes_that_help() {
    let src = FrameSource::kitti_raw(&kitti_drive()).expect("KITTI drive");
    let n = src.len() * 3;
    let drift = Drift::paper(1, n as u64);
    let r = run(&src, &drift, n);
    // Measured: 21 of 22 changes; the worst +0.33° geodesic (last round the same; three rounds
    // ago, whose refinement restarted at every step, one of +0.73°, into the scene's second mode
    // at drive frames 6–8, where the image-only build goes too).
    assert_changes_help("KITTI paper protocol seed 1", &r, 0.8, 0.4);
    assert_each_source_helps("KITTI paper protocol seed 1", &r, 0.05);
    // The protocol turns the mount every 10 frames; the odometry sees each turn on its own frame
    // and publishes it there unless the image objects. Measured: all 10 steps of seed 1, and nowhere
    // else; 719 of the 720 steps of protocol seeds 1–72 (4 of them one frame later, deferred).
    let caught: Vec<usize> = (0..n)
        .filter(|&k| r.sources[k] == Some(UpdateSource::OdometryJump))
        .collect();
    // A jump its own frame did not confirm may be published on one of the next
    // `odometry_defer_frames`.
    let defer = EstimatorConfig::default().odometry_defer_frames;
    assert!(
        caught.iter().all(|k| k % 10 <= defer),
        "odometry-jump changes off the protocol's steps: {caught:?}"
    );
    assert!(
        caught.len() >= 8,
        "only {} of the 10 steps caught on their own frame: {caught:?}",
        caught.len()
    );
}
