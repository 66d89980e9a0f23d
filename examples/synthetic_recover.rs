//! The shortest useful program: build the synthetic street, shift the LiDAR mount by 1° about each
//! camera axis, and watch the estimator bring the extrinsic back, frame by frame.
//!
//! `cargo run --release -p calib-examples --example synthetic_recover -- [SEED] [FRAMES]`

use anyhow::{Context, Result};
use calib_core::geometry::{Delta, PoseError, delta_pose};
use calib_core::{Estimator, EstimatorConfig, ScanView};
use calib_datasets::{SyntheticWorld, apply_drift};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args
        .get(1)
        .map(|s| s.parse())
        .transpose()
        .context("SEED must be a number")?
        .unwrap_or(3);
    let frames: usize = args
        .get(2)
        .map(|s| s.parse())
        .transpose()
        .context("FRAMES must be a number")?
        .unwrap_or(12);
    let world = SyntheticWorld::new(seed);
    let t_calib = world.t_cam_lidar;
    // The mount moved: the true extrinsic is now D · T_calib; the estimator starts from T_calib.
    let d = delta_pose(&Delta::new(
        1f64.to_radians(),
        (-1f64).to_radians(),
        1f64.to_radians(),
        0.0,
        0.0,
        0.0,
    ));
    let truth = d * t_calib;
    let mut est = Estimator::new(EstimatorConfig::default(), world.intrinsics, t_calib);
    println!("frame  state        confidence  error rx/ry/rz (deg)");
    let mut last = PoseError::between(&t_calib, &truth);
    for i in 0..frames {
        let mut f = world.frame(i);
        apply_drift(&mut f.scan, &t_calib, &d);
        let r = est.update(
            &f.image.view(),
            &ScanView::new(&f.scan),
            f.stamp_s,
            i as u64,
        )?;
        last = PoseError::between(&r.extrinsic, &truth);
        println!(
            "{i:5}  {:<11}  {:10.2}  {:+.3} {:+.3} {:+.3}",
            r.state.name(),
            r.confidence,
            last.rot_deg[0],
            last.rot_deg[1],
            last.rot_deg[2]
        );
    }
    println!(
        "final rotation error: {:.3} deg (largest axis); started at 1.000",
        last.max_axis_deg()
    );
    Ok(())
}
