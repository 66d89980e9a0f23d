//! How often the score prefers a wrong extrinsic: over every 3-frame window of a drive, the share of
//! rotations 0.3°–1.5° off the calibration (per axis, random signs, a fixed seeded set) that score at
//! least as high as the calibration itself, on the coarse and on the fine map. 0 % means the
//! calibration is the peak of every window; the search cannot be better than its score.
//!
//! `cargo run --release -p calib-examples --example score_margin -- [DRIVE_DIR|synthetic] [KEY=VALUE…]`
//! (the keys of `EstimatorConfig::set`).

use anyhow::Result;
use calib_core::Estimator;
use calib_core::geometry::{Delta, Pose, perturb};
use calib_core::score::Stage;
use calib_datasets::FrameSource;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let which = args.first().map(String::as_str).unwrap_or("synthetic");
    let source = if which == "synthetic" {
        FrameSource::synthetic(1, 30)
    } else {
        FrameSource::kitti_raw(std::path::Path::new(which))?
    };
    let mut cfg = source.estimator_config();
    for kv in args.iter().skip(1) {
        cfg.set_pair(kv)?;
    }
    // The estimator must not move: every window is scored around the calibration.
    cfg.gate_z = f64::INFINITY;
    let t = source.t_calib();
    let mut rng = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    let offsets: Vec<Pose> = (0..200)
        .map(|_| {
            let mut axis = || {
                let mag = (0.3 + 1.2 * next()).to_radians();
                if next() < 0.5 { -mag } else { mag }
            };
            perturb(&t, &Delta::new(axis(), axis(), axis(), 0.0, 0.0, 0.0))
        })
        .collect();
    let mut est = Estimator::new(cfg.clone(), source.intrinsics(), t);
    let mut shares = [Vec::new(), Vec::new()];
    for j in 0..source.len() {
        calib_examples::feed(&mut est, &source, j)?;
        if j + 1 < cfg.window {
            continue;
        }
        let mut line = format!("window ending {j:3}:");
        for (s, stage) in [Stage::Coarse, Stage::Fine].into_iter().enumerate() {
            let at = est.window_score(&t, stage);
            let above = offsets
                .iter()
                .filter(|o| est.window_score(o, stage) >= at)
                .count();
            let share = 100.0 * above as f64 / offsets.len() as f64;
            shares[s].push(share);
            line += &format!("  {} {share:5.1} %", stage.name());
        }
        println!("{line}");
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "mean share of wrong rotations scoring at least the calibration: coarse {:.1} %, fine {:.1} %",
        mean(&shares[0]),
        mean(&shares[1])
    );
    Ok(())
}
