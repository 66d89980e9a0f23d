//! Score profile around a calibration: sweeps each of the six DoF of `T_cam_lidar` and prints the
//! window score (coarse and fine map) and the per-cloud means, so one can see whether the score peaks
//! at the calibration and how sharply.
//!
//! `cargo run --release -p calib-examples --example score_profile -- [DRIVE_DIR|synthetic] [FRAMES]`

use anyhow::{Context, Result};
use calib_core::geometry::{Delta, perturb};
use calib_core::score::Stage;
use calib_core::{Estimator, EstimatorConfig, ScanView};
use calib_datasets::FrameSource;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let which = args.get(1).map(String::as_str).unwrap_or("synthetic");
    let frames: usize = args.get(2).map(|s| s.parse()).transpose().context("FRAMES must be a number")?.unwrap_or(3);
    let source = if which == "synthetic" {
        FrameSource::synthetic(1, frames)
    } else {
        FrameSource::kitti_raw(std::path::Path::new(which))?
    };
    let t = source.t_calib();
    let mut est = Estimator::new(EstimatorConfig::default(), source.intrinsics(), t);
    for j in 0..frames.min(source.len()) {
        let f = source.load(j)?;
        let r = est.update(&f.image.view(), &ScanView { points: &f.scan }, f.stamp_s, j as u64)?;
        println!(
            "frame {j}: {} h / {} v line points, {} segments, lidar {:?}",
            r.points_h, r.points_v, r.image.segments_kept, r.lidar
        );
    }
    // The estimator may have moved; profile around the calibration itself. One row per DoF: the
    // window score at offsets -8..8 steps (0.25° or 2.5 cm), as a share of the best score of the row.
    let names = ["rx", "ry", "rz", "tx", "ty", "tz"];
    for stage in [Stage::Coarse, Stage::Fine] {
        println!("{} map: score / row max at offsets -2°..+2° (0.25° steps) or -20..+20 cm (2.5 cm steps)", stage.name());
        for (axis, name) in names.iter().enumerate() {
            let row: Vec<f64> = (-8i32..=8)
                .map(|k| {
                    let mut d = Delta::zeros();
                    d[axis] = if axis < 3 { (k as f64 * 0.25).to_radians() } else { k as f64 * 0.025 };
                    est.window_score(&perturb(&t, &d), stage)
                })
                .collect();
            let max = row.iter().cloned().fold(f64::MIN, f64::max);
            let argmax = row.iter().position(|&v| v == max).unwrap_or(8) as i32 - 8;
            let cells: Vec<String> = row.iter().map(|v| format!("{:3.0}", 100.0 * v / max)).collect();
            println!("  {name}: {}   peak at {argmax:+} steps", cells.join(" "));
        }
    }
    Ok(())
}
