//! One interface over the frame sources the tools replay: a KITTI raw drive, a folder of frames, a
//! rosbag2 bag, or the synthetic world.

use std::path::Path;

use calib_core::EstimatorConfig;
use calib_core::geometry::{Intrinsics, Pose};

use calib_core::Camera;

use crate::bag::{Bag, BagTopics};
use crate::error::ReadError;
use crate::frames_dir::FramesDir;
use crate::kitti::{Image, RawDrive, read_png, read_velodyne_bin};
use crate::rig::Rig;
use crate::synthetic::SyntheticWorld;

/// A loaded frame.
#[derive(Clone, Debug)]
pub struct Frame {
    /// File stem (KITTI) or `synthetic-<index>`.
    pub source: String,
    pub image: Image,
    pub scan: Vec<[f32; 4]>,
    /// When each point of `scan` was measured (seconds after the earliest), when the source has it.
    pub times: Option<Vec<f32>>,
    pub stamp_s: f64,
}

impl Frame {
    /// Keep every `keep`-th ring of the scan (see [`crate::kept_ring_indices`]), and their times.
    pub fn keep_rings(&mut self, keep: usize) {
        let kept = crate::kept_ring_indices(self.scan.len(), |i| self.scan[i], keep);
        self.scan = kept.iter().map(|&i| self.scan[i as usize]).collect();
        if let Some(t) = &self.times {
            self.times = Some(kept.iter().map(|&i| t[i as usize]).collect());
        }
    }
}

/// Where frames come from.
#[derive(Clone, Debug)]
pub enum FrameSource {
    Kitti(RawDrive),
    /// A folder of frames with its rig.
    Folder(Box<FramesDir>),
    /// A rosbag2 bag with the initial extrinsic and the camera timing given beside it.
    Bag {
        bag: Box<Bag>,
        t_cam_lidar: Pose,
        time_offset_s: Option<f64>,
    },
    Synthetic {
        world: Box<SyntheticWorld>,
        frames: usize,
    },
}

/// Why a tool's frame source could not be opened.
#[derive(Debug)]
pub enum SourceError {
    Read(ReadError),
    /// A bad `--frames` value (the text says what is wrong).
    Frames(String),
}

impl std::fmt::Display for SourceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SourceError::Read(e) => e.fmt(f),
            SourceError::Frames(e) => f.write_str(e),
        }
    }
}

impl std::error::Error for SourceError {}

/// KITTI's camera is triggered as the Velodyne faces forward and its images are stamped 8.6–10.6 ms
/// after the scan's forward stamp (drive 0013); the exposure lies in between. Measured on drive 0013
/// with nothing drifting (`scene_optimum`): de-skewing the sweep to 0 / 5 / 10.5 ms after the
/// trigger puts the drive's translation optimum at z −6 / 0 / +6 cm from the calibration (the car
/// drives about 11 m/s), so 5 ms. The online estimate (`calib_core::time_offset`), left to find it
/// from 0, ends at 5.0 ms on frames 0–35 and 3.0 ms on 36–71 with nothing drifting.
pub const KITTI_IMAGE_DELAY_S: f64 = 0.005;

impl FrameSource {
    /// The frames a tool replays: the KITTI raw drive at `kitti`, the `folder` of frames
    /// `(rig, dir)`, or the `bag` `(path, topics, initial extrinsic)` (all of it, or `--frames
    /// A..B`), else `--frames N` (default 60) frames of the synthetic street of `synthetic_seed`.
    pub fn select(
        kitti: Option<&Path>,
        folder: Option<(&Path, &Path)>,
        bag: Option<(&Path, BagTopics, &Path)>,
        synthetic_seed: u64,
        frames: Option<&str>,
    ) -> Result<(Self, std::ops::Range<usize>), SourceError> {
        if let Some((path, topics, initial)) = bag {
            return Self::bag(path, topics, initial, frames);
        }
        if let Some((rig, dir)) = folder {
            return Self::folder(rig, dir, frames);
        }
        match kitti {
            Some(dir) => {
                let src = Self::kitti_raw(dir).map_err(SourceError::Read)?;
                let range = parse_frame_range(frames, src.len()).map_err(SourceError::Frames)?;
                Ok((src, range))
            }
            None => {
                let n = match frames {
                    None => 60,
                    Some(s) => s.parse::<usize>().map_err(|_| {
                        SourceError::Frames(format!("--frames {s:?}: expected a frame count"))
                    })?,
                };
                Ok((Self::synthetic(synthetic_seed, n), 0..n))
            }
        }
    }

    /// The frames of a folder (`--frames-dir`) with the rig of `--rig`, all of them or `--frames
    /// A..B`.
    pub fn folder(
        rig: &Path,
        dir: &Path,
        frames: Option<&str>,
    ) -> Result<(Self, std::ops::Range<usize>), SourceError> {
        let rig = Rig::read(rig).map_err(SourceError::Read)?;
        let src = FrameSource::Folder(Box::new(
            FramesDir::open(dir, rig).map_err(SourceError::Read)?,
        ));
        let range = parse_frame_range(frames, src.len()).map_err(SourceError::Frames)?;
        Ok((src, range))
    }

    /// The frames of a rosbag2 bag (`--mcap`) on `topics`, all of them or `--frames A..B`, starting
    /// from the extrinsic in `initial` (see [`crate::rig::read_extrinsic`]).
    pub fn bag(
        path: &Path,
        topics: BagTopics,
        initial: &Path,
        frames: Option<&str>,
    ) -> Result<(Self, std::ops::Range<usize>), SourceError> {
        let (t_cam_lidar, time_offset_s) =
            crate::rig::read_extrinsic(initial).map_err(SourceError::Read)?;
        let bag = Bag::open(path, topics).map_err(SourceError::Read)?;
        let src = FrameSource::Bag {
            bag: Box::new(bag),
            t_cam_lidar,
            time_offset_s,
        };
        let range = parse_frame_range(frames, src.len()).map_err(SourceError::Frames)?;
        Ok((src, range))
    }

    /// The estimator's defaults with this source's sensor timing: the moment its images show after
    /// the LiDAR faced the camera (see [`KITTI_IMAGE_DELAY_S`]; the synthetic camera exposes at
    /// that moment; a rig's `time_offset_s`, when it has one), and, for a rig, the azimuth the
    /// LiDAR faces the camera at (its optical axis in the LiDAR frame).
    pub fn estimator_config(&self) -> EstimatorConfig {
        let mut cfg = EstimatorConfig::default();
        let delay = match self {
            FrameSource::Kitti(_) => Some(KITTI_IMAGE_DELAY_S),
            FrameSource::Synthetic { .. } => Some(0.0),
            FrameSource::Folder(f) => {
                cfg.lidar.trigger_azimuth = camera_azimuth(&f.rig.t_cam_lidar);
                f.rig.time_offset_s
            }
            FrameSource::Bag {
                t_cam_lidar,
                time_offset_s,
                ..
            } => {
                cfg.lidar.trigger_azimuth = camera_azimuth(t_cam_lidar);
                *time_offset_s
            }
        };
        cfg.lidar.image_delay_s = delay.unwrap_or(0.0);
        cfg.lidar.image_delay_known = delay.is_some();
        cfg
    }

    /// The camera: KITTI's and the synthetic street's are rectified pinholes.
    pub fn camera(&self) -> Camera {
        match self {
            FrameSource::Folder(f) => f.rig.camera,
            FrameSource::Bag { bag, .. } => bag.camera,
            _ => Camera::pinhole(self.intrinsics()),
        }
    }

    /// Capture time of frame `j` (seconds), without loading it.
    pub fn stamp_s(&self, j: usize) -> f64 {
        match self {
            FrameSource::Kitti(d) => d.frames[j].stamp_s,
            FrameSource::Folder(d) => d.frames[j].stamp_s,
            FrameSource::Bag { bag, .. } => bag.frames[j].stamp_s,
            FrameSource::Synthetic { world, .. } => world.stamp_s(j),
        }
    }

    /// Capture time of frame `j` as the `f`-th frame of a replay looping a range of `range_len`
    /// frames: one frame looped is a vehicle at rest, whose time goes on (10 Hz); a longer range
    /// keeps its stamps, so each seam is a time jump back and the local map starts afresh instead
    /// of registering the end of the drive onto its start.
    pub fn looped_stamp_s(&self, j: usize, f: usize, range_len: usize) -> f64 {
        if range_len == 1 {
            self.stamp_s(j) + f as f64 * 0.1
        } else {
            self.stamp_s(j)
        }
    }

    pub fn kitti_raw(dir: &Path) -> Result<Self, ReadError> {
        Ok(FrameSource::Kitti(RawDrive::open(dir)?))
    }

    pub fn synthetic(seed: u64, frames: usize) -> Self {
        FrameSource::Synthetic {
            world: Box::new(SyntheticWorld::new(seed)),
            frames,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            FrameSource::Kitti(d) => d.frames.len(),
            FrameSource::Folder(d) => d.frames.len(),
            FrameSource::Bag { bag, .. } => bag.frames.len(),
            FrameSource::Synthetic { frames, .. } => *frames,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn intrinsics(&self) -> Intrinsics {
        match self {
            FrameSource::Kitti(d) => d.calibration.intrinsics,
            FrameSource::Folder(d) => d.rig.camera.k,
            FrameSource::Bag { bag, .. } => bag.camera.k,
            FrameSource::Synthetic { world, .. } => world.intrinsics,
        }
    }

    /// The calibration the estimator starts from (and the truth before any drift).
    pub fn t_calib(&self) -> Pose {
        match self {
            FrameSource::Kitti(d) => d.calibration.t_cam_lidar,
            FrameSource::Folder(d) => d.rig.t_cam_lidar,
            FrameSource::Bag { t_cam_lidar, .. } => *t_cam_lidar,
            FrameSource::Synthetic { world, .. } => world.t_cam_lidar,
        }
    }

    /// Frame `j`'s name in reports: the drive's file stem, `cloud-NNNNNN` (the cloud's place on its
    /// topic), or `synthetic-NNNN`.
    pub fn frame_name(&self, j: usize) -> String {
        match self {
            FrameSource::Kitti(d) => d.frames[j].stem.clone(),
            FrameSource::Folder(d) => d.frames[j].stem.clone(),
            FrameSource::Bag { bag, .. } => format!("cloud-{:06}", bag.frames[j].cloud_index),
            FrameSource::Synthetic { .. } => format!("synthetic-{j:04}"),
        }
    }

    /// Load frame `j`; images must have the size of the first one.
    pub fn load(&self, j: usize) -> Result<Frame, ReadError> {
        match self {
            FrameSource::Kitti(d) => {
                let f = &d.frames[j];
                let image = read_png(&f.image)?;
                let k = d.calibration.intrinsics;
                if image.width != k.width || image.height != k.height {
                    return Err(ReadError::format(
                        &f.image,
                        format!(
                            "image is {}x{}, the drive's camera is {}x{}",
                            image.width, image.height, k.width, k.height
                        ),
                    ));
                }
                let scan = read_velodyne_bin(&f.scan)?;
                Ok(Frame {
                    source: self.frame_name(j),
                    image,
                    scan,
                    times: None,
                    stamp_s: f.stamp_s,
                })
            }
            FrameSource::Folder(d) => {
                let (image, (scan, times)) = d.load(j)?;
                Ok(Frame {
                    source: self.frame_name(j),
                    image,
                    scan,
                    times,
                    stamp_s: d.frames[j].stamp_s,
                })
            }
            FrameSource::Bag { bag, .. } => {
                let (image, (scan, times)) = bag.load(j)?;
                Ok(Frame {
                    source: self.frame_name(j),
                    image,
                    scan,
                    times,
                    stamp_s: bag.frames[j].stamp_s,
                })
            }
            FrameSource::Synthetic { world, .. } => {
                let f = world.frame(j);
                Ok(Frame {
                    source: self.frame_name(j),
                    image: f.image,
                    scan: f.scan,
                    times: None,
                    stamp_s: f.stamp_s,
                })
            }
        }
    }
}

/// The azimuth (radians, LiDAR frame, from +x towards +y) of the camera's optical axis: where a
/// spinning LiDAR faces the camera.
pub fn camera_azimuth(t_cam_lidar: &Pose) -> f32 {
    let axis = t_cam_lidar.rotation.inverse() * nalgebra::Vector3::z();
    axis.y.atan2(axis.x) as f32
}

/// `--frames A..B` (B exclusive, empty B: to the end) as a range of frame indices of a source with `len`
/// frames; `None` is all of them. The error says what is wrong.
pub fn parse_frame_range(s: Option<&str>, len: usize) -> Result<std::ops::Range<usize>, String> {
    let Some(s) = s else { return Ok(0..len) };
    let Some((a, b)) = s.split_once("..") else {
        return Err(format!("--frames {s:?}: expected A..B"));
    };
    let a: usize = a
        .parse()
        .map_err(|_| format!("--frames {s:?}: bad start"))?;
    let b: usize = if b.is_empty() {
        len
    } else {
        b.parse().map_err(|_| format!("--frames {s:?}: bad end"))?
    };
    if a >= b || b > len {
        return Err(format!("--frames {s:?}: the drive has frames 0..{len}"));
    }
    Ok(a..b)
}
