//! The command-line options every tool that reads or writes bags shares (feature `cli`).

use std::path::{Path, PathBuf};

use crate::bag::{BagTopics, DEFAULT_CAMERA_INFO_TOPIC, DEFAULT_CLOUD_TOPIC, DEFAULT_IMAGE_TOPIC};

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
