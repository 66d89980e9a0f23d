//! Per-frame update latency on real frames, per stage and total, p50/p90/p99/max.
//!
//! `cargo run --release -p calib-update-bench -- [--kitti-raw DIR] [--loops N] [--drift-seed S]
//! [--set KEY=VALUE]…` (the keys of `EstimatorConfig::set`)
//!
//! Frames are decoded into memory first (decoding is the sensor driver's job, not the update's).
//! Stages are timed one after another on one estimator (image features; LiDAR features with NDT and
//! the local map; search with gating); `total` is a second estimator running [`Estimator::update`]
//! with both feature stages in parallel, as the daemon does when a scan comes with its image; a
//! third times what is left once the scan is there when the image came first and its image stage
//! ran before (the LiDAR stage, then the search), as the daemon does when scans come after their
//! images (a sweep ends after the camera fires). The last two run the next frame's refinement
//! climb between frames, as the daemon does once it has published ([`Estimator::refine_ahead`];
//! its own row, not in theirs): the first estimator climbs inside its search.

use std::path::PathBuf;
use std::time::Instant;

// As deployed (the daemon and calib-eval use it too): glibc's malloc maps and unmaps LSD's large
// per-frame buffers every frame; mimalloc keeps them.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use anyhow::{Context, Result};
use calib_core::{Estimator, ScanView};
use calib_datasets::{Drift, FrameSource, apply_drift};
use clap::Parser;
use hdrhistogram::Histogram;

#[derive(Parser)]
struct Args {
    /// KITTI raw drive (default: the shared drive beside the repository).
    #[arg(long, default_value = "../shared/data/kitti/2011_09_26_drive_0013")]
    kitti_raw: PathBuf,
    /// Passes over the drive.
    #[arg(long, default_value_t = 3)]
    loops: usize,
    /// Seed of the paper-protocol drift applied to the scans (the search works harder under drift).
    #[arg(long, default_value_t = 1)]
    drift_seed: u64,
    /// Override a tunable (`EstimatorConfig::set` keys); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

fn main() -> Result<()> {
    calib_core::check_cpu()?;
    let args = Args::parse();
    let source = FrameSource::kitti_raw(&args.kitti_raw).with_context(|| {
        format!(
            "the benchmark needs the KITTI drive at {}",
            args.kitti_raw.display()
        )
    })?;
    let frames: Vec<_> = (0..source.len())
        .map(|j| source.load(j))
        .collect::<Result<_, _>>()?;
    let t_calib = source.t_calib();
    let total_frames = frames.len() * args.loops;
    let drift = Drift::paper(args.drift_seed, total_frames as u64);
    let scans: Vec<Vec<[f32; 4]>> = (0..total_frames)
        .map(|f| {
            let mut s = frames[f % frames.len()].scan.clone();
            apply_drift(&mut s, &t_calib, &drift.at(f as u64));
            s
        })
        .collect();

    let new_hist = || Histogram::<u64>::new_with_bounds(1, 60_000_000, 3);
    let (mut h_img, mut h_lidar, mut h_search, mut h_total, mut h_after, mut h_between) = (
        new_hist()?,
        new_hist()?,
        new_hist()?,
        new_hist()?,
        new_hist()?,
        new_hist()?,
    );
    let mut cfg = source.estimator_config();
    for kv in &args.set {
        cfg.set_pair(kv).context("--set")?;
    }
    let mut staged = Estimator::new(cfg.clone(), source.intrinsics(), t_calib);
    let mut deployed = Estimator::new(cfg.clone(), source.intrinsics(), t_calib);
    let mut ahead = Estimator::new(cfg, source.intrinsics(), t_calib);
    let us = |t: Instant| t.elapsed().as_micros() as u64;
    for f in 0..total_frames {
        let frame = &frames[f % frames.len()];
        let scan = ScanView::new(&scans[f]);
        let t = Instant::now();
        let image = staged.prepare_image(&frame.image.view())?;
        h_img.record(us(t))?;
        let t = Instant::now();
        let (lidar, local_map) = staged.prepare_lidar(&scan, frame.stamp_s)?;
        h_lidar.record(us(t))?;
        let t = Instant::now();
        let _ = staged.search(
            f as u64,
            calib_core::Prepared {
                image,
                lidar,
                local_map,
            },
        );
        h_search.record(us(t))?;
        let t = Instant::now();
        deployed.update(&frame.image.view(), &scan, frame.stamp_s, f as u64)?;
        h_total.record(us(t))?;
        deployed.refine_ahead();
        let image = ahead.prepare_image(&frame.image.view())?;
        let t = Instant::now();
        let (lidar, local_map) = ahead.prepare_lidar(&scan, frame.stamp_s)?;
        let _ = ahead.search(
            f as u64,
            calib_core::Prepared {
                image,
                lidar,
                local_map,
            },
        );
        h_after.record(us(t))?;
        let t = Instant::now();
        ahead.refine_ahead();
        h_between.record(us(t))?;
    }
    println!(
        "per-frame update on {} ({} frames, {} loops), {} threads",
        args.kitti_raw.display(),
        total_frames,
        args.loops,
        rayon_threads()
    );
    println!(
        "{:<34} {:>8} {:>8} {:>8} {:>8}",
        "stage (ms)", "p50", "p90", "p99", "max"
    );
    for (name, h) in [
        ("image features (LSD, DT, maps)", &h_img),
        ("LiDAR features + NDT local map", &h_lidar),
        ("search + gate + confidence", &h_search),
        ("total update (stages in parallel)", &h_total),
        ("after the scan, image stage ahead", &h_after),
        ("between frames: next refine climb", &h_between),
    ] {
        let q = |p: f64| h.value_at_quantile(p) as f64 / 1000.0;
        println!(
            "{:<34} {:>8.1} {:>8.1} {:>8.1} {:>8.1}",
            name,
            q(0.5),
            q(0.9),
            q(0.99),
            h.max() as f64 / 1000.0
        );
    }
    let q = |h: &Histogram<u64>, p: f64| h.value_at_quantile(p) as f64 / 1000.0;
    println!(
        "{{\"frames\": {total_frames}, \"image_ms\": {{\"p50\": {:.2}, \"p99\": {:.2}}}, \"lidar_ms\": {{\"p50\": {:.2}, \"p99\": {:.2}}}, \"search_ms\": {{\"p50\": {:.2}, \"p99\": {:.2}}}, \"total_ms\": {{\"p50\": {:.2}, \"p99\": {:.2}, \"max\": {:.2}}}, \"after_scan_image_ahead_ms\": {{\"p50\": {:.2}, \"p99\": {:.2}}}, \"between_frames_refine_ms\": {{\"p50\": {:.2}, \"p99\": {:.2}}}}}",
        q(&h_img, 0.5),
        q(&h_img, 0.99),
        q(&h_lidar, 0.5),
        q(&h_lidar, 0.99),
        q(&h_search, 0.5),
        q(&h_search, 0.99),
        q(&h_total, 0.5),
        q(&h_total, 0.99),
        h_total.max() as f64 / 1000.0,
        q(&h_after, 0.5),
        q(&h_after, 0.99),
        q(&h_between, 0.5),
        q(&h_between, 0.99)
    );
    Ok(())
}

fn rayon_threads() -> usize {
    rayon::current_num_threads()
}
