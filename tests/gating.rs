//! The gate: a newly published extrinsic is never worse than the one it replaces, measured against the
//! same truth, on drifting runs of the synthetic street and of the KITTI drive.

use calib_core::PoseError;
use calib_datasets::{Drift, FrameSource};
use calib_system_tests::{Run, kitti_drive, run};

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

fn assert_never_worse(name: &str, r: &Run) {
    let ch = changes(r);
    for &(k, new, old, tn, to) in &ch {
        assert!(
            new <= old + 0.1,
            "{name}: frame {k} published {new:.3}° replacing {old:.3}°"
        );
        assert!(
            tn <= to + 0.02,
            "{name}: frame {k} published {:.1} cm replacing {:.1} cm",
            tn * 100.0,
            to * 100.0
        );
    }
    let worst = ch
        .iter()
        .map(|&(_, new, old, ..)| new - old)
        .fold(f64::NEG_INFINITY, f64::max);
    eprintln!(
        "{name}: {} published changes; largest increase of the geodesic error {worst:+.3}°",
        ch.len()
    );
}

#[test]
fn synthetic_drift_runs_never_publish_a_worse_extrinsic() {
    for seed in [1, 3] {
        let src = FrameSource::synthetic(seed, 40);
        let drift = Drift::paper(seed, 40);
        let r = run(&src, &drift, 40);
        assert!(
            !changes(&r).is_empty(),
            "seed {seed}: the drift must be corrected at least once for the check to mean anything"
        );
        assert_never_worse(&format!("synthetic seed {seed}"), &r);
    }
}

#[test]
fn kitti_drift_run_never_publishes_a_worse_extrinsic() {
    let src = FrameSource::kitti_raw(&kitti_drive()).expect("KITTI drive");
    let n = src.len() * 3;
    let drift = Drift::paper(1, n as u64);
    let r = run(&src, &drift, n);
    assert!(
        !changes(&r).is_empty(),
        "at least one correction is published on this run"
    );
    assert_never_worse("KITTI paper protocol seed 1", &r);
}
