//! Where the score itself peaks on a recording, against its calibration: the estimator can do no
//! better than the optimum of the frames it sees.
//!
//! Runs the estimator at the calibration over the recording (nothing drifts) and prints
//! - per 3-frame window, the best rotation of a grid ±1° around the calibration (0.125° steps, the
//!   translation held), on the wide and on the thin map, and their mean distance from it;
//! - over the whole recording (every window's score summed), for each translation offset along each
//!   camera axis (−12…+12 cm, 2 cm steps), the best score over rotations within ±0.5° (0.125°
//!   steps), as a share of the row's best, and where the row peaks.
//!
//! `cargo run --release -p calib-examples --example scene_optimum -- [DRIVE_DIR|synthetic] [FRAMES]
//! [KEY=VALUE…]` (the keys of `EstimatorConfig::set`).

use anyhow::{Context, Result};
use calib_core::Estimator;
use calib_core::geometry::{Delta, Pose, perturb};
use calib_core::score::Stage;
use calib_datasets::FrameSource;
use rayon::prelude::*;

const STAGES: [Stage; 2] = [Stage::Coarse, Stage::Fine];
const ROT_STEP_DEG: f64 = 0.125;
/// Rotation grid half-widths, in steps: per window, and under each translation offset.
const WINDOW_HALF: i32 = 8;
const PROFILE_HALF: i32 = 4;
const TRANS_STEP_M: f64 = 0.02;
const TRANS_HALF: i32 = 6;

fn rotation_grid(t: &Pose, half: i32, translation: [f64; 3]) -> Vec<([i32; 3], Pose)> {
    let mut out = Vec::new();
    for a in -half..=half {
        for b in -half..=half {
            for c in -half..=half {
                let r = |k: i32| (k as f64 * ROT_STEP_DEG).to_radians();
                let [x, y, z] = translation;
                out.push((
                    [a, b, c],
                    perturb(t, &Delta::new(r(a), r(b), r(c), x, y, z)),
                ));
            }
        }
    }
    out
}

/// Index of the largest value.
fn argmax(v: impl Iterator<Item = f64>) -> (usize, f64) {
    v.enumerate()
        .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a })
}

fn main() -> Result<()> {
    let all: Vec<String> = std::env::args().collect();
    let (settings, args): (Vec<&String>, Vec<&String>) = all.iter().partition(|a| a.contains('='));
    let which = args.get(1).map(|s| s.as_str()).unwrap_or("synthetic");
    let frames: Option<usize> = args
        .get(2)
        .map(|s| s.parse())
        .transpose()
        .context("FRAMES must be a number")?;
    let source = if which == "synthetic" {
        FrameSource::synthetic(1, frames.unwrap_or(12))
    } else {
        FrameSource::kitti_raw(std::path::Path::new(which))?
    };
    let frames = frames.unwrap_or(source.len()).min(source.len());
    let mut cfg = source.estimator_config();
    for kv in settings {
        cfg.set_pair(kv)?;
    }
    let window = cfg.window;
    let t = source.t_calib();
    let mut est = Estimator::new(cfg, source.intrinsics(), t);

    let per_window = rotation_grid(&t, WINDOW_HALF, [0.0; 3]);
    let centre = per_window
        .iter()
        .position(|(o, _)| *o == [0, 0, 0])
        .expect("the grid holds its centre");
    // One row of rotations per translation offset, rows in order of axis then offset.
    let mut profile = Vec::new();
    for axis in 0..3 {
        for k in -TRANS_HALF..=TRANS_HALF {
            let mut tr = [0.0; 3];
            tr[axis] = k as f64 * TRANS_STEP_M;
            profile.extend(rotation_grid(&t, PROFILE_HALF, tr));
        }
    }
    let row_len = profile.len() / (3 * (2 * TRANS_HALF as usize + 1));
    let mut profile_sum = vec![[0.0f64; 2]; profile.len()];
    let mut distance_sum = [[0.0f64; 3]; 2];
    let mut windows = 0usize;

    for j in 0..frames {
        calib_examples::feed(&mut est, &source, j)?;
        if j + 1 < window {
            continue;
        }
        windows += 1;
        let scores: Vec<[f64; 2]> = per_window
            .par_iter()
            .map(|(_, p)| STAGES.map(|s| est.window_score(p, s)))
            .collect();
        let mut line = format!("window ending {j:3}:");
        for (si, stage) in STAGES.iter().enumerate() {
            let (best, score) = argmax(scores.iter().map(|s| s[si]));
            let o = per_window[best].0;
            for (d, &k) in distance_sum[si].iter_mut().zip(&o) {
                *d += (k as f64 * ROT_STEP_DEG).abs();
            }
            line += &format!(
                "  {} best (rx, ry, rz) = ({:+.3}, {:+.3}, {:+.3})°, {:+.1} % over the calibration",
                stage.name(),
                o[0] as f64 * ROT_STEP_DEG,
                o[1] as f64 * ROT_STEP_DEG,
                o[2] as f64 * ROT_STEP_DEG,
                100.0 * (score / scores[centre][si] - 1.0)
            );
        }
        println!("{line}");
        let scores: Vec<[f64; 2]> = profile
            .par_iter()
            .map(|(_, p)| STAGES.map(|s| est.window_score(p, s)))
            .collect();
        for (acc, s) in profile_sum.iter_mut().zip(&scores) {
            acc[0] += s[0];
            acc[1] += s[1];
        }
    }
    anyhow::ensure!(windows > 0, "{frames} frames hold no {window}-frame window");

    for (si, stage) in STAGES.iter().enumerate() {
        let m = distance_sum[si].map(|d| d / windows as f64);
        println!(
            "{} map, per-window optimum: mean |offset| {:.3}° (rx {:.3}, ry {:.3}, rz {:.3}) over {windows} windows",
            stage.name(),
            (m[0] + m[1] + m[2]) / 3.0,
            m[0],
            m[1],
            m[2]
        );
    }
    for (si, stage) in STAGES.iter().enumerate() {
        println!(
            "{} map, whole recording: best score over rotations ±{}° per translation offset, / row max",
            stage.name(),
            PROFILE_HALF as f64 * ROT_STEP_DEG
        );
        let rows: Vec<(f64, [i32; 3])> = profile
            .chunks(row_len)
            .zip(profile_sum.chunks(row_len))
            .map(|(poses, sums)| {
                let (i, s) = argmax(sums.iter().map(|s| s[si]));
                (s, poses[i].0)
            })
            .collect();
        for (name, row) in ["tx", "ty", "tz"].iter().zip(rows.chunks(rows.len() / 3)) {
            let (peak, top) = argmax(row.iter().map(|r| r.0));
            let cells: Vec<String> = row.iter().map(|r| format!("{:.4}", r.0 / top)).collect();
            let o = row[peak].1;
            println!(
                "  {name}: {}  peak at {:+.0} cm, rotation there ({:+.3}, {:+.3}, {:+.3})°",
                cells.join(" "),
                100.0 * (peak as i32 - TRANS_HALF) as f64 * TRANS_STEP_M,
                o[0] as f64 * ROT_STEP_DEG,
                o[1] as f64 * ROT_STEP_DEG,
                o[2] as f64 * ROT_STEP_DEG
            );
        }
    }
    Ok(())
}
