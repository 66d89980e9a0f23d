//! `calib-eval`: run the estimator offline on KITTI raw or the synthetic world under a simulated mount
//! drift, and report accuracy against the known truth plus the per-frame update time.

mod plot;
mod report;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use calib_core::estimator::shifted_by_jump;
use calib_core::geometry::{PoseError, pose_to_row_major};
use calib_core::{Estimator, EstimatorConfig, LocalMapStatus, ScanView};
use calib_datasets::{Drift, FrameSource, apply_drift};
use clap::Parser;

use report::{FrameRecord, Report, Summary};

// glibc's malloc maps and unmaps LSD's large per-frame buffers every frame; mimalloc keeps them
// (measured: image stage p50 61 -> 35 ms on KITTI).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Offline evaluation of the line-based LiDAR-camera calibrator under simulated drift"
)]
struct Args {
    #[command(flatten)]
    source: calib_datasets::cli::SourceArgs,
    /// Drift schedule (DRIFT.json). Without it (and without --paper-drift) nothing drifts.
    #[arg(long, conflicts_with = "paper_drift")]
    drift: Option<PathBuf>,
    /// Generate the paper's protocol with this seed instead of reading a file: 1° about each axis with
    /// random signs + 5 cm at frame 0, then 0.5° more about each axis every 10 frames. Written to
    /// OUT_DIR/drift.json.
    #[arg(long)]
    paper_drift: Option<u64>,
    /// Generate another schedule with this seed: the paper's start, then 0.5° about one random
    /// axis every 10 frames (`Drift::one_axis_steps`). Written to OUT_DIR/drift.json.
    #[arg(long, conflicts_with_all = ["drift", "paper_drift"])]
    axis_drift: Option<u64>,
    /// Output folder for report.json, plots and overlays.
    #[arg(long)]
    out: PathBuf,
    /// KITTI or a frames folder: frame range `A..B` (indices, B exclusive); synthetic: a frame count `N`.
    #[arg(long)]
    frames: Option<String>,
    /// Replay the range this many times back to back (a folder of one frame looped: a vehicle at rest).
    #[arg(long, default_value_t = 1)]
    loops: usize,
    /// Frames from which the summary counts errors (the paper skips the first 10).
    #[arg(long, default_value_t = 10)]
    skip: usize,
    /// Override a tunable, `KEY=VALUE` (repeatable); see `calib_eval::overrides` for the keys.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Process one frame in N, as the daemon does when it sheds every other frame under a load no
    /// frame can meet its deadline in; the others are skipped whole and keep the held estimate
    /// (their records say `shed`, and count in the errors but not in the update times).
    #[arg(long, default_value_t = 1)]
    process_every: usize,
    /// Skip about this percentage of the frames as well, picked by a fixed hash of the frame
    /// number (the same frames in every run), never two in a row: frames lost here and there, as
    /// a daemon under load loses them.
    #[arg(long, default_value_t = 0)]
    skip_percent: u64,
    /// Keep every K-th ring of each KITTI scan (2: the HDL-64E as a 32-beam LiDAR, 4: as a 16-beam
    /// one), found from the scan order.
    #[arg(long, default_value_t = 1)]
    keep_rings: usize,
    /// Frames with projection overlays (default: first, a middle one, last).
    #[arg(long, value_delimiter = ',')]
    overlays: Option<Vec<usize>>,
}

fn main() {
    if let Err(e) = calib_core::check_cpu() {
        eprintln!("calib-eval: error: {e}");
        std::process::exit(1);
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: a log file or pipe gets plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    if let Err(e) = run(Args::parse()) {
        eprintln!("calib-eval: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(args: Args) -> Result<()> {
    if args.source.count() != 1 {
        bail!(
            "give exactly one of --kitti-raw DRIVE_DIR, --synthetic SEED, --rig RIG --frames-dir DIR \
             or --mcap BAG --initial-extrinsic FILE"
        );
    }
    let (source, range) = args.source.select(args.frames.as_deref())?;
    if let FrameSource::Bag { bag, .. } = &source
        && bag.unpaired_clouds > 0
    {
        eprintln!(
            "calib-eval: {} clouds on {} have no image within {} ms; left out",
            bag.unpaired_clouds,
            bag.topics.cloud,
            calib_datasets::bag::PAIR_TOLERANCE_S * 1e3
        );
    }
    if args.loops == 0 {
        bail!("--loops must be at least 1");
    }
    if args.process_every == 0 {
        bail!("--process-every must be at least 1");
    }
    if args.keep_rings == 0 {
        bail!("--keep-rings must be at least 1");
    }
    if args.skip_percent > 100 {
        bail!("--skip-percent must be at most 100");
    }
    let total = range.len() * args.loops;
    let drift = match args.axis_drift {
        Some(seed) => Drift::one_axis_steps(seed, total as u64),
        None => Drift::select(args.drift.as_deref(), args.paper_drift, total as u64)?,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if args.paper_drift.is_some() || args.axis_drift.is_some() {
        let p = args.out.join("drift.json");
        std::fs::write(&p, drift.to_json()).with_context(|| format!("writing {}", p.display()))?;
    }

    let camera = source.camera();
    let k = camera.k;
    let t_calib = source.t_calib();
    let mut cfg = source.estimator_config();
    for kv in &args.set {
        apply_override(&mut cfg, kv)?;
    }
    let mut est = Estimator::with_camera(cfg, &camera, t_calib);
    let overlay_frames = args
        .overlays
        .clone()
        .unwrap_or_else(|| vec![0, total / 2, total.saturating_sub(1)]);
    let mut records = Vec::with_capacity(total);
    eprintln!(
        "calib-eval: {} frames ({} x {} loops), {}x{} px, {} drift events",
        total,
        range.len(),
        args.loops,
        k.width,
        k.height,
        drift.events.len()
    );
    let mut held = t_calib;
    for f in 0..total {
        let j = range.start + f % range.len();
        let d = drift.at(f as u64);
        let after_shed = records
            .last()
            .is_some_and(|r: &FrameRecord| r.state == "shed");
        if f % args.process_every != 0 || (!after_shed && skipped_by_hash(f, args.skip_percent)) {
            let Some(last) = records.last() else {
                bail!("frame {f}: shed before any frame was processed");
            };
            records.push(shed_record(
                last,
                f,
                source.frame_name(j),
                &held,
                &(d * t_calib),
                &t_calib,
            ));
            continue;
        }
        let mut frame = source.load(j)?;
        if args.keep_rings > 1 {
            frame.keep_rings(args.keep_rings);
        }
        apply_drift(&mut frame.scan, &t_calib, &d);
        frame.stamp_s = source.looped_stamp_s(j, f, range.len());
        let truth = d * t_calib;
        let t0 = Instant::now();
        let rep = est
            .update(
                &frame.image.view(),
                &ScanView {
                    points: &frame.scan,
                    times: frame.times.as_deref(),
                },
                frame.stamp_s,
                f as u64,
            )
            .map_err(|e| anyhow::anyhow!("frame {f} ({}): {e}", frame.source))?;
        let update_ms = t0.elapsed().as_secs_f64() * 1e3;
        // As the daemon does once it has published: the next frame's refinement climb.
        let t1 = Instant::now();
        est.refine_ahead();
        let ahead_ms = t1.elapsed().as_secs_f64() * 1e3;
        // On a change, what holding the previous estimate would have given on this frame: its yardstick.
        let replaced = rep
            .update
            .map(|_| PoseError::between(&held, &truth).mean_axis_deg());
        // What the odometry proposed when it saw the mount jump: the held estimate moved by the jump.
        let proposal_err = match rep.local_map {
            LocalMapStatus::Registered { jump: Some(j), .. } => Some(
                PoseError::between(&shifted_by_jump(&held, &j.pose), &truth)
                    .rot_deg
                    .to_vec(),
            ),
            _ => None,
        };
        held = rep.extrinsic;
        let err = PoseError::between(&rep.extrinsic, &truth);
        let before = PoseError::between(&t_calib, &truth);
        eprintln!(
            "frame {f:4} {:>12} {:>11} {:>6} grey {:.2} conf {:.2}->{:.2} err rot [{:+.3} {:+.3} {:+.3}]° trans {:.1} cm | {:4} h {:4} v pts, {:3} segs, {} moves, {} evals, {:.0} ms",
            frame.source,
            rep.state.name(),
            rep.stage.name(),
            rep.grey_share,
            rep.confidence_before,
            rep.confidence,
            err.rot_deg[0],
            err.rot_deg[1],
            err.rot_deg[2],
            err.trans_norm_m() * 100.0,
            rep.points_h,
            rep.points_v,
            rep.image.segments_kept,
            rep.moves,
            rep.evaluations,
            update_ms
        );
        tracing::debug!(frame = f, local_map = ?rep.local_map, lidar = ?rep.lidar, image = ?rep.image, "frame detail");
        if overlay_frames.contains(&f) {
            let path = args.out.join(format!("overlay_{f:04}.png"));
            // Lines and points are drawn on the view the estimator saw, when it is not the image.
            let view;
            let (base, view_k) = if camera.needs_view() {
                let vk = *est.intrinsics();
                view = calib_datasets::Image {
                    width: vk.width,
                    height: vk.height,
                    format: calib_core::PixelFormat::Gray8,
                    data: est.view_gray().to_vec(),
                };
                (&view, vk)
            } else {
                (&frame.image, k)
            };
            plot::overlay(&path, base, &est, &view_k, &t_calib, &rep.extrinsic)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        records.push(FrameRecord {
            frame: f,
            source: frame.source,
            t_cam_lidar: pose_to_row_major(&rep.extrinsic).to_vec(),
            t_true: pose_to_row_major(&truth).to_vec(),
            confidence: rep.confidence,
            state: rep.state.name().to_string(),
            stage: rep.stage.name().to_string(),
            updated: rep.update.is_some(),
            update: rep.update.map(|u| u.name().to_string()),
            miscalibrated: rep.miscalibrated,
            replaced_rot_err_mean_deg: replaced,
            odometry_proposal_rot_err_deg: proposal_err,
            update_ms,
            ahead_ms,
            rot_err_deg: err.rot_deg.to_vec(),
            rot_err_angle_deg: err.angle_deg,
            trans_err_m: err.trans_m.to_vec(),
            uncorrected_rot_err_deg: before.rot_deg.to_vec(),
            uncorrected_trans_err_m: before.trans_m.to_vec(),
            covariance_diag: (0..6).map(|i| rep.covariance[(i, i)]).collect(),
            points_h: rep.points_h,
            points_v: rep.points_v,
            segments: rep.image.segments_kept,
            ndt_iterations: match rep.local_map {
                LocalMapStatus::Registered { iterations, .. } => iterations,
                LocalMapStatus::Reset(_) => 0,
            },
            time_offset_s: rep.time_offset_s,
        });
    }
    let events: Vec<u64> = drift.events.iter().map(|e| e.0).collect();
    let event_frames: Vec<usize> = events.iter().map(|&f| f as usize).collect();
    let summary = Summary::compute(&records, args.skip, &event_frames);
    let report = Report {
        frames: records,
        summary,
    };
    let path = args.out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    let plot_path = args.out.join("error.png");
    plot::error_plot(&plot_path, &report.frames, &events)
        .with_context(|| format!("writing {}", plot_path.display()))?;
    report.summary.print(&mut std::io::stdout())?;
    eprintln!(
        "calib-eval: wrote {}, {} and overlays",
        path.display(),
        plot_path.display()
    );
    Ok(())
}

/// Frame `f` among the `percent` % picked by a fixed hash (never frame 0).
fn skipped_by_hash(f: usize, percent: u64) -> bool {
    let h = (f as u64 + 1)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .rotate_left(17)
        .wrapping_mul(0xBF58_476D_1CE4_E5B9);
    f > 0 && (h >> 40) % 100 < percent
}

/// A frame skipped whole: the estimator never sees it, and what it published last stands.
fn shed_record(
    last: &FrameRecord,
    frame: usize,
    source: String,
    held: &calib_core::Pose,
    truth: &calib_core::Pose,
    t_calib: &calib_core::Pose,
) -> FrameRecord {
    let err = PoseError::between(held, truth);
    let before = PoseError::between(t_calib, truth);
    FrameRecord {
        frame,
        source,
        t_true: pose_to_row_major(truth).to_vec(),
        state: "shed".into(),
        updated: false,
        update: None,
        miscalibrated: false,
        replaced_rot_err_mean_deg: None,
        odometry_proposal_rot_err_deg: None,
        update_ms: 0.0,
        ahead_ms: 0.0,
        rot_err_deg: err.rot_deg.to_vec(),
        rot_err_angle_deg: err.angle_deg,
        trans_err_m: err.trans_m.to_vec(),
        uncorrected_rot_err_deg: before.rot_deg.to_vec(),
        uncorrected_trans_err_m: before.trans_m.to_vec(),
        points_h: 0,
        points_v: 0,
        segments: 0,
        ndt_iterations: 0,
        ..last.clone()
    }
}

/// `--set KEY=VALUE`: a tunable of the estimator by name ([`EstimatorConfig::set`]).
fn apply_override(cfg: &mut EstimatorConfig, kv: &str) -> Result<()> {
    cfg.set_pair(kv).context("--set")
}
