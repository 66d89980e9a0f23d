//! The window score along a straight line of extrinsics: from a base (the calibration, or the
//! calibration with its translation moved by `base=`) towards an offset `to=`, at −0.5, −0.25, 0,
//! 0.25, … 1.25 of the way, per 3-frame window, relative to the base, on the wide and the thin
//! map. It shows whether a second mode the estimator falls into outscores the truth, and how a
//! translation error moves it.
//!
//! `cargo run --release -p calib-examples --example score_along -- [DRIVE_DIR|synthetic]
//! to=RX,RY,RZ[,TX,TY,TZ] [base=TX,TY,TZ] [KEY=VALUE…]`: rotations in degrees about the camera
//! axes, translations in metres (camera frame); the other keys are those of
//! `EstimatorConfig::set`. Offsets apply as `Δ · T`, so an offset is the error an estimate there
//! has.

use anyhow::{Context, Result, bail};
use calib_core::Estimator;
use calib_core::geometry::{Delta, perturb};
use calib_core::score::Stage;
use calib_datasets::FrameSource;

/// `n` comma-separated numbers (or `n_alt` of them), naming the key on error.
fn numbers(key: &str, text: &str, n: usize, n_alt: usize) -> Result<Vec<f64>> {
    let v = text
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{key}={text}: not a list of numbers"))?;
    if v.len() != n && v.len() != n_alt {
        bail!("{key}={text}: {} numbers, expected {n} or {n_alt}", v.len());
    }
    Ok(v)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let which = args.first().map(String::as_str).unwrap_or("synthetic");
    let source = if which == "synthetic" {
        FrameSource::synthetic(1, 12)
    } else {
        FrameSource::kitti_raw(std::path::Path::new(which))?
    };
    let mut cfg = source.estimator_config();
    let (mut to, mut base) = (None, vec![0.0; 3]);
    for kv in args.iter().skip(1) {
        if let Some(v) = kv.strip_prefix("to=") {
            let mut d = numbers("to", v, 3, 6)?;
            d.resize(6, 0.0);
            to = Some(d);
        } else if let Some(v) = kv.strip_prefix("base=") {
            base = numbers("base", v, 3, 3)?;
        } else {
            cfg.set_pair(kv)?;
        }
    }
    let to = to.context("to=RX,RY,RZ[,TX,TY,TZ] is required")?;
    // Nothing may move: every window is scored where the caller asked.
    cfg.gate_z = f64::INFINITY;
    let t_calib = source.t_calib();
    let from = perturb(
        &t_calib,
        &Delta::new(0.0, 0.0, 0.0, base[0], base[1], base[2]),
    );
    let fractions: Vec<f64> = (-2..=5).map(|k| k as f64 * 0.25).collect();
    let along = |s: f64| {
        let r = |i: usize| (to[i] * s).to_radians();
        perturb(
            &from,
            &Delta::new(r(0), r(1), r(2), to[3] * s, to[4] * s, to[5] * s),
        )
    };
    println!(
        "window score minus the base's at {:?} of the way to the offset",
        fractions
    );
    let mut est = Estimator::new(cfg.clone(), source.intrinsics(), t_calib);
    let mut above = [0usize; 2];
    let mut windows = 0usize;
    for j in 0..source.len() {
        calib_examples::feed(&mut est, &source, j)?;
        if j + 1 < cfg.window {
            continue;
        }
        windows += 1;
        let mut line = format!("window ending {j:3}:");
        for (s, stage) in [Stage::Coarse, Stage::Fine].into_iter().enumerate() {
            let at = est.window_score(&from, stage);
            line += &format!("  {}", stage.name());
            for &x in &fractions {
                line += &format!(" {:+.4}", est.window_score(&along(x), stage) - at);
            }
            above[s] += usize::from(est.window_score(&along(1.0), stage) > at);
        }
        println!("{line}");
    }
    println!(
        "windows where the offset outscores the base: coarse {} of {windows}, fine {} of {windows}",
        above[0], above[1]
    );
    Ok(())
}
