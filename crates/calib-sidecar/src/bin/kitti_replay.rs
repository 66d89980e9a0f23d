//! `kitti-replay`: the replay producer. Publishes a KITTI raw drive, a folder of frames with its rig,
//! a rosbag2 bag, or the synthetic street through
//! the producer shim as a camera and a LiDAR would, optionally with a simulated mount drift applied to
//! the LiDAR points, and the true extrinsic of every scan on the ground-truth service (evaluation only).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use calib_core::geometry::pose_to_row_major;
use calib_datasets::kept_ring_indices;
use calib_datasets::kitti::{check_velodyne_bin, velodyne_point};
use calib_datasets::{Drift, DriftTransform, FrameSource};
use calib_ipc::producer::{GroundTruthPublisher, ProducerConfig, SensorProducer};
use calib_ipc::services::Opener;
use calib_ipc::{Prefix, now_ns};
use calib_msgs::{PIXEL_GRAY8, PIXEL_RGB8};
use calib_sidecar::camera_info::camera_info;
use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Replay KITTI raw (or the synthetic street) into iceoryx2 shared memory"
)]
struct Args {
    /// The frames: a KITTI drive, a folder with its rig (the camera info carries the rig's lens
    /// model), a bag replayed with its own camera info, or the synthetic street (the default).
    #[command(flatten)]
    source: calib_datasets::cli::SourceArgs,
    /// DRIFT.json (the calib-eval format): from each event's frame on, LiDAR points move as if the
    /// mount had moved by D.
    #[arg(long, conflicts_with = "paper_drift")]
    drift: Option<PathBuf>,
    /// The paper's drift protocol with this seed instead of a file.
    #[arg(long)]
    paper_drift: Option<u64>,
    /// Frames per second, `recorded` (the drive's timestamps) or `max` (as fast as possible).
    #[arg(long, default_value = "10")]
    rate: String,
    /// When each scan is published after its image: `recorded` (the drive's sweep end after the
    /// image's capture, about 40 ms on KITTI, as a driver publishes a scan when its sweep ends;
    /// 0 where the drive has no such timestamps, and for the synthetic street) or milliseconds.
    /// With `--rate max`, back to back.
    #[arg(long, default_value = "recorded")]
    scan_lag: String,
    /// Replay the range this many times back to back; scans are numbered from 0 across loops.
    #[arg(long, default_value_t = 1)]
    loops: usize,
    /// KITTI: frame range `A..B`; synthetic: a frame count `N`.
    #[arg(long)]
    frames: Option<String>,
    /// Deployment prefix (must match the daemon's).
    #[arg(long, default_value = "calib")]
    prefix: String,
    /// Wait this long for a subscriber on both sensor services before the first frame (0: don't).
    /// The calibrator daemon subscribes once it can process frames, so none is lost at start.
    #[arg(long, default_value_t = 10.0)]
    wait_subscribers: f64,
    /// Seconds between the camera info and the first frame (0: none); below the calibrator's 1 s
    /// no-input timeout.
    #[arg(long, default_value_t = 0.5)]
    lead_in: f64,
    /// Keep every K-th ring of each KITTI scan (2: the HDL-64E as a 32-beam LiDAR, 4: as a 16-beam
    /// one), found from the scan order.
    #[arg(long, default_value_t = 1)]
    keep_rings: usize,
    /// Scan capacity of the LiDAR publisher (shared memory is sized for it at start).
    #[arg(long, default_value_t = 150_000)]
    max_scan_points: usize,
}

fn main() {
    if let Err(e) = calib_core::check_cpu() {
        eprintln!("kitti-replay: error: {e}");
        std::process::exit(1);
    }
    calib_sidecar::init_tracing();
    if let Err(e) = run(Args::parse()) {
        eprintln!("kitti-replay: error: {e:#}");
        std::process::exit(1);
    }
}

enum Rate {
    Hz(f64),
    Recorded,
    Max,
}

fn parse_rate(s: &str) -> Result<Rate> {
    Ok(match s {
        "recorded" => Rate::Recorded,
        "max" => Rate::Max,
        _ => {
            let hz: f64 = s
                .parse()
                .with_context(|| format!("--rate {s:?}: expected HZ, recorded or max"))?;
            if !(hz.is_finite() && hz > 0.0) {
                bail!("--rate {s:?}: must be positive");
            }
            Rate::Hz(hz)
        }
    })
}

/// `None`: the drive's own lag.
fn parse_scan_lag(s: &str) -> Result<Option<Duration>> {
    if s == "recorded" {
        return Ok(None);
    }
    let ms: f64 = s
        .parse()
        .with_context(|| format!("--scan-lag {s:?}: expected recorded or milliseconds"))?;
    if !(ms.is_finite() && (0.0..1000.0).contains(&ms)) {
        bail!("--scan-lag {s:?}: must be 0 to 1000 ms");
    }
    Ok(Some(Duration::from_secs_f64(ms * 1e-3)))
}

fn run(args: Args) -> Result<()> {
    let prefix = Prefix::new(&args.prefix)?;
    let rate = parse_rate(&args.rate)?;
    let scan_lag = parse_scan_lag(&args.scan_lag)?;
    if args.loops == 0 {
        bail!("--loops must be at least 1");
    }
    if args.keep_rings == 0 {
        bail!("--keep-rings must be at least 1");
    }
    let (source, range) = args.source.select(args.frames.as_deref())?;
    let total = range.len() * args.loops;
    let drift = Drift::select(args.drift.as_deref(), args.paper_drift, total as u64)?;
    let k = source.intrinsics();
    let t_calib = source.t_calib();

    let setup = calib_ipc::setup::node(&prefix, "kitti-replay")?;
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let mut producer = SensorProducer::new(
        &opener,
        ProducerConfig {
            sensor_id: 2,
            max_image_bytes: k.width as usize * k.height as usize * 3,
            max_scan_points: args.max_scan_points,
            // A folder's PCDs and a bag's clouds may carry per-point times; KITTI's scans do not.
            scan_times: matches!(source, FrameSource::Folder(_) | FrameSource::Bag { .. }),
        },
    )?;
    let truth = GroundTruthPublisher::new(&opener)?;
    let info = camera_info(&source.camera());
    producer.publish_camera_info(info)?;

    if args.wait_subscribers > 0.0 {
        let deadline = Instant::now() + Duration::from_secs_f64(args.wait_subscribers);
        loop {
            // A calibrator subscribes to the frames only once it has built its estimator for the
            // camera info, which it must be handed first.
            producer.serve_late_joiners();
            let (c, l) = producer.subscribers();
            if c > 0 && l > 0 {
                break;
            }
            if Instant::now() > deadline {
                tracing::warn!(
                    "no subscriber after {:.1} s; replaying anyway",
                    args.wait_subscribers
                );
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    if args.lead_in > 0.0 {
        // The camera info again, then a pause: for consumers that subscribe before they are ready
        // (or when nothing was waited for), set-up for the camera happens before the first frame
        // instead of while frames queue.
        producer.publish_camera_info(info)?;
        std::thread::sleep(Duration::from_secs_f64(args.lead_in));
    }
    tracing::info!(
        frames = total,
        drift_events = drift.events.len(),
        prefix = %prefix,
        "replay starting"
    );

    let start = Instant::now();
    let mut prev_due: Option<f64> = None;
    let mut schedule = start;
    let mut published = 0usize;
    for f in 0..total {
        if setup.node.wait(Duration::ZERO).is_err() {
            tracing::info!("termination requested; stopping the replay");
            break;
        }
        let j = range.start + f % range.len();
        let d = drift.at(f as u64);
        let m = DriftTransform::new(&t_calib, &d);
        // Rendering a synthetic frame (or decoding a folder's PCD) takes a while: do it before the
        // schedule point.
        let loaded = match &source {
            FrameSource::Synthetic { .. } | FrameSource::Folder(_) | FrameSource::Bag { .. } => {
                Some(source.load(j)?)
            }
            FrameSource::Kitti(_) => None,
        };
        let stamp_s = source.looped_stamp_s(j, f, range.len());
        // The schedule is absolute, so it does not drift; recorded stamps restart each loop.
        let due = stamp_s;
        let wait_until = match rate {
            Rate::Max => None,
            Rate::Hz(hz) => Some(start + Duration::from_secs_f64(f as f64 / hz)),
            Rate::Recorded => {
                // Step by the recorded gap, clamped: stamps jump back at each loop seam.
                if let Some(prev) = prev_due {
                    schedule += Duration::from_secs_f64((due - prev).clamp(0.0, 1.0));
                }
                prev_due = Some(due);
                Some(schedule)
            }
        };
        if let Some(t) = wait_until {
            sleep_until(t);
        }
        let stamp_ns = (stamp_s * 1e9).round() as u64;
        // Clamped below the frame period: a scan must not come after the next frame's image.
        let lag = match (&rate, scan_lag, &source) {
            (Rate::Max, _, _) => Duration::ZERO,
            (_, Some(l), _) => l,
            (_, None, FrameSource::Kitti(drive)) => {
                drive.frames[j].scan_lag_s.map_or(Duration::ZERO, |l| {
                    Duration::from_secs_f64(l.clamp(0.0, 0.09))
                })
            }
            (
                _,
                None,
                FrameSource::Synthetic { .. } | FrameSource::Folder(_) | FrameSource::Bag { .. },
            ) => Duration::ZERO,
        };
        let image_due = wait_until.unwrap_or_else(Instant::now);
        let scan_seq = producer.next_scan_sequence();
        truth.publish(scan_seq, pose_to_row_major(&(d * t_calib)))?;
        match (&source, loaded) {
            (FrameSource::Kitti(drive), _) => {
                let files = &drive.frames[j];
                let png = std::fs::read(&files.image)
                    .with_context(|| format!("reading {}", files.image.display()))?;
                let h = producer
                    .publish_png(&png, stamp_ns)
                    .with_context(|| format!("{}", files.image.display()))?;
                if (h.width, h.height) != (k.width, k.height) {
                    bail!(
                        "{}: image is {}x{}, the drive's camera is {}x{}",
                        files.image.display(),
                        h.width,
                        h.height,
                        k.width,
                        k.height
                    );
                }
                let bytes = std::fs::read(&files.scan)
                    .with_context(|| format!("reading {}", files.scan.display()))?;
                let n = check_velodyne_bin(&bytes)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", files.scan.display()))?;
                // Every point unless rings are dropped: no index list for the whole scan then.
                let kept = (args.keep_rings > 1)
                    .then(|| kept_ring_indices(n, |i| velodyne_point(&bytes, i), args.keep_rings));
                let count = kept.as_ref().map_or(n, Vec::len);
                sleep_until(image_due + lag);
                // Parsed, drifted and written into shared memory in one pass.
                producer
                    .publish_scan_with(count, stamp_ns, |i| {
                        let i = kept.as_ref().map_or(i, |k| k[i] as usize);
                        m.apply(velodyne_point(&bytes, i))
                    })
                    .with_context(|| format!("{}", files.scan.display()))?;
            }
            (
                FrameSource::Synthetic { .. } | FrameSource::Folder(_) | FrameSource::Bag { .. },
                frame,
            ) => {
                let mut frame = frame.map_or_else(|| source.load(j), Ok)?;
                if args.keep_rings > 1 {
                    frame.keep_rings(args.keep_rings);
                }
                let fmt = match frame.image.format {
                    calib_core::PixelFormat::Gray8 => PIXEL_GRAY8,
                    calib_core::PixelFormat::Rgb8 => PIXEL_RGB8,
                };
                let data = &frame.image.data;
                producer.publish_image_with(
                    frame.image.width,
                    frame.image.height,
                    fmt,
                    stamp_ns,
                    |buf| {
                        buf.copy_from_slice(data);
                        Ok(())
                    },
                )?;
                let pts = &frame.scan;
                sleep_until(image_due + lag);
                let point = |i: usize| m.apply(pts[i]);
                match &frame.times {
                    Some(t) => {
                        producer.publish_timed_scan_with(pts.len(), stamp_ns, point, |i| t[i])
                    }
                    None => producer.publish_scan_with(pts.len(), stamp_ns, point),
                }?;
            }
        }
        published += 1;
        if f % 10 == 0 {
            tracing::info!(frame = f, "replayed");
        }
    }
    // Give subscribers a moment to take the last samples before this process's segments go away.
    std::thread::sleep(Duration::from_millis(300));
    tracing::info!(
        published,
        seconds = format!("{:.1}", start.elapsed().as_secs_f64()),
        stamp_now = now_ns(),
        "replay done"
    );
    Ok(())
}

fn sleep_until(t: Instant) {
    let now = Instant::now();
    if t > now {
        std::thread::sleep(t - now);
    }
}
