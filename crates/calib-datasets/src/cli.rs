//! The command-line options the tools share (feature `cli`): the frame source and a bag's topics.

use std::path::{Path, PathBuf};

use crate::bag::{BagTopics, DEFAULT_CAMERA_INFO_TOPIC, DEFAULT_CLOUD_TOPIC, DEFAULT_IMAGE_TOPIC};
use crate::source::{FrameSource, SourceError};

/// The topics of a bag's frames.
#[derive(clap::Args, Debug, Clone)]
pub struct TopicArgs {
    /// The image topic (sensor_msgs/msg/Image or CompressedImage).
    #[arg(long, default_value = DEFAULT_IMAGE_TOPIC)]
    pub image_topic: String,
    /// The camera-info topic (sensor_msgs/msg/CameraInfo).
    #[arg(long, default_value = DEFAULT_CAMERA_INFO_TOPIC)]
    pub camera_info_topic: String,
    /// The cloud topic (sensor_msgs/msg/PointCloud2).
    #[arg(long, default_value = DEFAULT_CLOUD_TOPIC)]
    pub cloud_topic: String,
}

impl TopicArgs {
    pub fn topics(&self) -> BagTopics {
        BagTopics {
            image: self.image_topic.clone(),
            camera_info: self.camera_info_topic.clone(),
            cloud: self.cloud_topic.clone(),
        }
    }
}

/// A bag as a frame source: `--mcap BAG --initial-extrinsic FILE` and its topics.
#[derive(clap::Args, Debug, Clone)]
pub struct BagArgs {
    /// A rosbag2 bag in MCAP storage (its folder, or a .mcap file). Needs --initial-extrinsic;
    /// the camera comes from --camera-info-topic.
    #[arg(long, requires = "initial_extrinsic", conflicts_with_all = ["synthetic", "kitti_raw", "frames_dir"])]
    pub mcap: Option<PathBuf>,
    /// The bag's initial extrinsic, the truth before a drift: a JSON file with T_cam_lidar (16
    /// numbers, row-major) and optionally time_offset_s (a rig.json is one), or a KITTI drive
    /// folder (its calibration and camera timing).
    #[arg(long, requires = "mcap")]
    pub initial_extrinsic: Option<PathBuf>,
    #[command(flatten)]
    pub topics: TopicArgs,
}

impl BagArgs {
    /// The bag input of [`crate::FrameSource::select`], when `--mcap` is given.
    pub fn input(&self) -> Option<(&Path, BagTopics, &Path)> {
        self.mcap
            .as_deref()
            .zip(self.initial_extrinsic.as_deref())
            .map(|(bag, initial)| (bag, self.topics.topics(), initial))
    }
}

/// Where a tool's frames come from: one of a KITTI drive, a folder of frames with its rig, a bag, or
/// the synthetic street.
#[derive(clap::Args, Debug, Clone)]
pub struct SourceArgs {
    /// KITTI raw drive folder (the `*_sync` folder or one above it).
    #[arg(long, conflicts_with_all = ["synthetic", "frames_dir"])]
    pub kitti_raw: Option<PathBuf>,
    /// A folder of frames: NAME.{png,jpg} + NAME.{pcd,bin} paired by name, sorted by name, optional
    /// timestamps.txt (else 10 Hz). Needs --rig.
    #[arg(long, requires = "rig", conflicts_with = "synthetic")]
    pub frames_dir: Option<PathBuf>,
    /// The rig of --frames-dir: rig.json, an OpenCalib calib.txt, or a folder with OpenCalib's
    /// *-intrinsic.json and *-extrinsic.json. Its camera is the camera; its T_cam_lidar the truth
    /// before a drift.
    #[arg(long, requires = "frames_dir")]
    pub rig: Option<PathBuf>,
    #[command(flatten)]
    pub bag: BagArgs,
    /// Seed of the synthetic street world (seed 1 when no source is given and the tool has a
    /// default).
    #[arg(long)]
    pub synthetic: Option<u64>,
}

impl SourceArgs {
    /// How many sources the options name.
    pub fn count(&self) -> usize {
        [
            self.kitti_raw.is_some(),
            self.frames_dir.is_some(),
            self.bag.mcap.is_some(),
            self.synthetic.is_some(),
        ]
        .iter()
        .filter(|&&s| s)
        .count()
    }

    /// The source and its frame range (`--frames`), as [`FrameSource::select`].
    pub fn select(
        &self,
        frames: Option<&str>,
    ) -> Result<(FrameSource, std::ops::Range<usize>), SourceError> {
        FrameSource::select(
            self.kitti_raw.as_deref(),
            self.rig.as_deref().zip(self.frames_dir.as_deref()),
            self.bag.input(),
            self.synthetic.unwrap_or(1),
            frames,
        )
    }
}
