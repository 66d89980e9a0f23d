//! `kitti-to-bag`: write a KITTI raw drive, or a folder of frames with its rig, as a rosbag2 bag in
//! MCAP storage (raw images, camera info, PointCloud2 clouds), with the replay's drift options.
//! Beside the bag, `extrinsic.json` holds the calibration (and the camera timing when the source
//! has one), for `calib-eval --mcap BAG --initial-extrinsic BAG/extrinsic.json`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use calib_core::geometry::pose_to_row_major;
use calib_datasets::bag::BagWriter;
use calib_datasets::ros_msgs::{CameraInfo, Header, Time, image_of_frame, xyzi_cloud};
use calib_datasets::{Drift, FrameSource, apply_drift};
use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Write a KITTI raw drive (or a folder of frames with its rig) as a rosbag2 MCAP bag"
)]
struct Args {
    /// The KITTI raw drive folder (the `*_sync` folder or one above it), or a folder of frames
    /// with --rig.
    input: PathBuf,
    /// The bag folder to write (`OUT/metadata.yaml`, `OUT/<name>_0.mcap`, `OUT/extrinsic.json`).
    out: PathBuf,
    /// INPUT is a folder of frames (NAME.{png,jpg} + NAME.{pcd,bin}) with this rig.
    #[arg(long)]
    rig: Option<PathBuf>,
    /// Frame range `A..B` (B exclusive).
    #[arg(long)]
    frames: Option<String>,
    /// DRIFT.json: from each event's frame on, LiDAR points move as if the mount had moved by D.
    #[arg(long, conflicts_with = "paper_drift")]
    drift: Option<PathBuf>,
    /// The paper's drift protocol with this seed instead of a file.
    #[arg(long)]
    paper_drift: Option<u64>,
    /// Keep every K-th ring of each scan (2: the HDL-64E as a 32-beam LiDAR, 4: as a 16-beam one).
    #[arg(long, default_value_t = 1)]
    keep_rings: usize,
    #[command(flatten)]
    topics: calib_datasets::cli::TopicArgs,
    /// Header frame of the images and camera info.
    #[arg(long, default_value = "camera")]
    camera_frame: String,
    /// Header frame of the clouds.
    #[arg(long, default_value = "lidar")]
    lidar_frame: String,
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("kitti-to-bag: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(args: Args) -> Result<()> {
    if args.keep_rings == 0 {
        bail!("--keep-rings must be at least 1");
    }
    let (kitti, folder) = match &args.rig {
        Some(rig) => (None, Some((rig.as_path(), args.input.as_path()))),
        None => (Some(args.input.as_path()), None),
    };
    let (source, range) = FrameSource::select(kitti, folder, None, 1, args.frames.as_deref())?;
    let drift = Drift::select(args.drift.as_deref(), args.paper_drift, range.len() as u64)?;
    if args.out.join("metadata.yaml").exists() {
        bail!("{}: a bag is there already", args.out.display());
    }
    let mut bag = BagWriter::create(&args.out, args.topics.topics())?;
    let t_calib = source.t_calib();
    let camera = source.camera();
    let header = |stamp_ns: u64, frame: &str| Header {
        stamp: Time::from_ns(stamp_ns),
        frame_id: frame.to_string(),
    };
    for (f, j) in range.clone().enumerate() {
        let mut frame = source.load(j)?;
        if args.keep_rings > 1 {
            frame.keep_rings(args.keep_rings);
        }
        apply_drift(&mut frame.scan, &t_calib, &drift.at(f as u64));
        // KITTI's camera is triggered as the LiDAR faces forward, at the scan's stamp: one stamp
        // for both, as a synchronised driver gives them.
        let ns = (frame.stamp_s * 1e9).round() as u64;
        let info = CameraInfo::of_camera(header(ns, &args.camera_frame), &camera);
        bag.write_camera_info(ns, &info)?;
        bag.write_image(
            ns,
            &image_of_frame(header(ns, &args.camera_frame), &frame.image),
        )?;
        bag.write_cloud(ns, &xyzi_cloud(header(ns, &args.lidar_frame), &frame.scan))?;
    }
    let dir = bag.finish()?;
    let mut extrinsic = serde_json::json!({ "T_cam_lidar": pose_to_row_major(&t_calib).to_vec() });
    let cfg = source.estimator_config();
    if cfg.lidar.image_delay_known {
        extrinsic["time_offset_s"] = cfg.lidar.image_delay_s.into();
    }
    let p = dir.join("extrinsic.json");
    std::fs::write(&p, extrinsic.to_string())
        .with_context(|| format!("writing {}", p.display()))?;
    eprintln!(
        "kitti-to-bag: {} frames, {} drift events, written to {}",
        range.len(),
        drift.events.len(),
        dir.display()
    );
    Ok(())
}
