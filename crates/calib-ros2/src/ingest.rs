//! ROS 2 sensor messages into the sidecar's producer shim: each image and cloud converted straight
//! into its shared-memory loan, one write; the camera info whenever it changes.

use calib_core::Camera;
use calib_datasets::ros_msgs::{
    ByteBuf, CameraInfo, CloudLayout, CompressedImage, Image, MsgError, PointCloud2,
};
use calib_ipc::producer::{PublishError, SensorProducer};
use calib_msgs::{CameraFrameHeader, LidarScanHeader, PIXEL_GRAY8, PIXEL_RGB8};
use calib_sidecar::camera_info::camera_info;

use crate::msgs::BridgeCounters;

/// Why a message did not reach the shim.
#[derive(Debug)]
pub enum IngestError {
    /// The message cannot be used as it is (the text names the field).
    Malformed(MsgError),
    /// An image or cloud before any camera info: the daemon needs the camera first.
    NoCameraInfo,
    Publish(PublishError),
}

impl std::fmt::Display for IngestError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            IngestError::Malformed(e) => e.fmt(f),
            IngestError::NoCameraInfo => f.write_str("no camera info received yet"),
            IngestError::Publish(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for IngestError {}

impl From<MsgError> for IngestError {
    fn from(e: MsgError) -> Self {
        IngestError::Malformed(e)
    }
}

impl From<PublishError> for IngestError {
    fn from(e: PublishError) -> Self {
        IngestError::Publish(e)
    }
}

/// Header stamps (ROS time: the wall clock, or a bag's simulated time) onto the sidecar's
/// monotonic clock: the offset is taken at the first message and kept, so images and clouds keep
/// their relative timing; a stamp more than [`Self::REANCHOR_NS`] away from what the offset
/// predicts (a bag looping, a clock step) takes a new one.
#[derive(Clone, Copy, Debug, Default)]
pub struct StampMap {
    offset: Option<i64>,
}

impl StampMap {
    pub const REANCHOR_NS: i64 = 1_000_000_000;

    pub fn to_monotonic(&mut self, ros_ns: i64, now_mono_ns: u64) -> u64 {
        let now = now_mono_ns as i64;
        let off = match self.offset {
            Some(o) if (ros_ns + o - now).abs() <= Self::REANCHOR_NS => o,
            _ => {
                let o = now - ros_ns;
                self.offset = Some(o);
                o
            }
        };
        (ros_ns + off).max(0) as u64
    }
}

pub struct Ingest {
    producer: SensorProducer,
    stamps: StampMap,
    camera: Option<Camera>,
    /// Indices of the points kept (finite, in scan order): grown once, reused every cloud.
    kept: Vec<u32>,
    pub counters: BridgeCounters,
}

impl Ingest {
    pub fn new(producer: SensorProducer) -> Self {
        Ingest {
            producer,
            stamps: StampMap::default(),
            camera: None,
            kept: Vec::new(),
            counters: BridgeCounters::default(),
        }
    }

    /// The producer, for the subscriber counts and late joiners.
    pub fn producer(&self) -> &SensorProducer {
        &self.producer
    }

    /// Publish the camera of `m` when it differs from the one published last.
    pub fn camera_info(&mut self, m: &CameraInfo) -> Result<bool, IngestError> {
        let camera = m.camera()?;
        if self.camera == Some(camera) {
            return Ok(false);
        }
        self.producer.publish_camera_info(camera_info(&camera))?;
        self.camera = Some(camera);
        self.counters.camera_infos_published += 1;
        Ok(true)
    }

    fn stamp(&mut self, ros_ns: i64) -> Result<u64, IngestError> {
        if self.camera.is_none() {
            return Err(IngestError::NoCameraInfo);
        }
        Ok(self.stamps.to_monotonic(ros_ns, calib_ipc::now_ns()))
    }

    pub fn image(&mut self, m: &Image<ByteBuf>) -> Result<CameraFrameHeader, IngestError> {
        let stamp = self.stamp(m.header.stamp.to_ns())?;
        let fmt = match m.pixel_format()? {
            calib_core::PixelFormat::Gray8 => PIXEL_GRAY8,
            calib_core::PixelFormat::Rgb8 => PIXEL_RGB8,
        };
        // `pixel_format` checked the message holds the image; the loan has its size.
        let h = self
            .producer
            .publish_image_with(m.width, m.height, fmt, stamp, |buf| {
                m.write_pixels(buf).map_err(|e| PublishError::Png(e.0))
            })?;
        self.counters.images_published += 1;
        Ok(h)
    }

    /// A JPEG or PNG: decoded, then copied into the loan (the decoder needs its own buffer).
    pub fn compressed_image(
        &mut self,
        m: &CompressedImage<ByteBuf>,
    ) -> Result<CameraFrameHeader, IngestError> {
        let stamp = self.stamp(m.header.stamp.to_ns())?;
        let frame = m.to_frame()?;
        let fmt = match frame.format {
            calib_core::PixelFormat::Gray8 => PIXEL_GRAY8,
            calib_core::PixelFormat::Rgb8 => PIXEL_RGB8,
        };
        let h = self
            .producer
            .publish_image_with(frame.width, frame.height, fmt, stamp, |buf| {
                buf.copy_from_slice(&frame.data);
                Ok(())
            })?;
        self.counters.images_published += 1;
        Ok(h)
    }

    /// The cloud's finite points, in scan order when it has rings, read out of the message and
    /// written into the loan in one pass. A cloud that says it is dense (`is_dense`: no invalid
    /// points) is taken at its word; others are checked point by point first.
    pub fn cloud(&mut self, m: &PointCloud2<ByteBuf>) -> Result<LidarScanHeader, IngestError> {
        let stamp = self.stamp(m.header.stamp.to_ns())?;
        let layout = CloudLayout::new(m)?;
        let data: &[u8] = &m.data;
        let finite = |i: usize| {
            let p = layout.point(data, i);
            p[0].is_finite() && p[1].is_finite() && p[2].is_finite()
        };
        let order = layout.scan_order(data);
        let all_finite = m.is_dense || (0..layout.count).all(finite);
        // Times go out as seconds after the cloud's earliest point: an absolute stamp would lose
        // its microseconds in f32.
        let t0 = layout.has_time().then(|| {
            (0..layout.count)
                .filter_map(|i| layout.time_s(data, i))
                .fold(f64::INFINITY, f64::min)
        });
        // Generic in the index map: a call through a pointer per point cost the bridge 1–2 ms a
        // KITTI cloud.
        fn publish(
            producer: &mut SensorProducer,
            layout: &CloudLayout,
            data: &[u8],
            (stamp, t0): (u64, Option<f64>),
            count: usize,
            at: impl Fn(usize) -> usize,
        ) -> Result<LidarScanHeader, PublishError> {
            match t0 {
                Some(t0) => producer.publish_timed_scan_with(
                    count,
                    stamp,
                    |i| layout.point(data, at(i)),
                    |i| (layout.time_s(data, at(i)).unwrap_or(t0) - t0) as f32,
                ),
                None => producer.publish_scan_with(count, stamp, |i| layout.point(data, at(i))),
            }
        }
        let producer = &mut self.producer;
        let h = if order.is_none() && all_finite {
            publish(producer, &layout, data, (stamp, t0), layout.count, |i| i)?
        } else {
            self.kept.clear();
            let keep = |&i: &usize| finite(i);
            match &order {
                Some(o) => self
                    .kept
                    .extend(o.iter().copied().filter(keep).map(|i| i as u32)),
                None => self
                    .kept
                    .extend((0..layout.count).filter(keep).map(|i| i as u32)),
            }
            let kept = &self.kept;
            publish(producer, &layout, data, (stamp, t0), kept.len(), |i| {
                kept[i] as usize
            })?
        };
        self.counters.clouds_published += 1;
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_keep_their_spacing_and_reanchor_on_a_jump() {
        let mut m = StampMap::default();
        // First message at ROS 1000 s, arriving at monotonic 5 s.
        let a = m.to_monotonic(1_000_000_000_000, 5_000_000_000);
        assert_eq!(a, 5_000_000_000);
        // 100 ms later in ROS time, arriving 140 ms later: spacing kept.
        let b = m.to_monotonic(1_000_100_000_000, 5_140_000_000);
        assert_eq!(b - a, 100_000_000);
        // The bag loops back 30 s: a new anchor.
        let c = m.to_monotonic(970_000_000_000, 5_300_000_000);
        assert_eq!(c, 5_300_000_000);
    }
}
