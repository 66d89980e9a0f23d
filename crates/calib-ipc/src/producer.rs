//! The producer shim sensor drivers link against: publishers for camera frames, LiDAR scans and camera
//! info. Each payload is written once, by the driver, straight into the loaned shared-memory sample
//! (a PNG decodes into it; a scan is produced point by point into it), then sent and announced; nobody
//! copies it after that.

use std::fmt;
use std::io::Cursor;

use calib_msgs::{
    CameraFrameHeader, CameraInfo, LidarPoint, LidarScanHeader, PIXEL_GRAY8, PIXEL_RGB8,
    POINTS_XYZI_F32, SCHEMA_VERSION, TIMES_F32_AFTER_POINTS, TIMES_NONE, TrueExtrinsic,
    scan_payload_len, services,
};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe;
use image::ImageDecoder;
use image::codecs::png::PngDecoder;

use crate::services::{EVENT_NEW_SAMPLE, OpenError, Opener};
use crate::setup::{Ipc, now_ns};
use crate::validate::bytes_per_pixel;

/// Sizes the shared memory of the sensor publishers (preallocated at creation).
#[derive(Clone, Copy, Debug)]
pub struct ProducerConfig {
    pub sensor_id: u32,
    /// Largest image: `width · height · bytes per pixel`.
    pub max_image_bytes: usize,
    /// Largest scan in points.
    pub max_scan_points: usize,
    /// Scans may carry per-point times: a quarter more memory a scan.
    pub scan_times: bool,
}

/// Why ports (of the shim, a subscriber or the extrinsics channel) could not be created.
#[derive(Debug)]
pub enum ConnectError {
    Open(OpenError),
    Port { service: String, reason: String },
}

impl fmt::Display for ConnectError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConnectError::Open(e) => e.fmt(f),
            ConnectError::Port { service, reason } => {
                write!(f, "creating a port on {service:?}: {reason}")
            }
        }
    }
}

impl std::error::Error for ConnectError {}

impl From<OpenError> for ConnectError {
    fn from(e: OpenError) -> Self {
        ConnectError::Open(e)
    }
}

/// Why a sample was not published.
#[derive(Debug)]
pub enum PublishError {
    /// The PNG could not be decoded (or has a pixel format other than 8-bit gray or RGB).
    Png(String),
    /// The payload exceeds what the publisher preallocated.
    TooLarge {
        service: &'static str,
        needed: usize,
        capacity: usize,
    },
    /// iceoryx2 failed to loan or send.
    Transport {
        service: &'static str,
        reason: String,
    },
}

impl fmt::Display for PublishError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PublishError::Png(e) => write!(f, "PNG: {e}"),
            PublishError::TooLarge {
                service,
                needed,
                capacity,
            } => write!(
                f,
                "{service}: payload of {needed} elements exceeds the preallocated {capacity}"
            ),
            PublishError::Transport { service, reason } => write!(f, "{service}: {reason}"),
        }
    }
}

impl std::error::Error for PublishError {}

impl PublishError {
    /// iceoryx2 refused a loan, send or notify on `service`.
    pub fn transport(service: &'static str, e: &dyn fmt::Debug) -> Self {
        PublishError::Transport {
            service,
            reason: format!("{e:?}"),
        }
    }
}

/// A publisher with its notifier.
struct Channel<
    P: ?Sized + fmt::Debug + ZeroCopySend + IceoryxSend + 'static,
    H: fmt::Debug + ZeroCopySend,
> {
    service: publish_subscribe::PortFactory<Ipc, P, H>,
    publisher: Publisher<Ipc, P, H>,
    notifier: Notifier<Ipc>,
}

impl ConnectError {
    /// iceoryx2 refused to create a port on `service`.
    pub fn port(service: &str, e: &dyn fmt::Debug) -> Self {
        ConnectError::Port {
            service: service.to_string(),
            reason: format!("{e:?}"),
        }
    }
}

/// Publishers of one camera–LiDAR pair.
pub struct SensorProducer {
    cfg: ProducerConfig,
    camera: Channel<[u8], CameraFrameHeader>,
    lidar: Channel<[LidarPoint], LidarScanHeader>,
    info: Channel<CameraInfo, ()>,
    camera_seq: u64,
    lidar_seq: u64,
}

impl SensorProducer {
    pub fn new(opener: &Opener<'_>, cfg: ProducerConfig) -> Result<Self, ConnectError> {
        let cam = opener.camera_frames()?;
        let cam_ev = opener.events(services::CAMERA_FRAMES)?;
        let lid = opener.lidar_scans()?;
        let lid_ev = opener.events(services::LIDAR_SCANS)?;
        let info = opener.camera_info()?;
        let info_ev = opener.events(services::CAMERA_INFO)?;
        let camera = Channel {
            publisher: cam
                .publisher_builder()
                .initial_max_slice_len(cfg.max_image_bytes)
                // Memory is sized here, once: a larger frame is an error, not a reallocation.
                .allocation_strategy(AllocationStrategy::Static)
                // One frame is written at a time.
                .max_loaned_samples(1)
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_FRAMES, &e))?,
            notifier: cam_ev
                .notifier_builder()
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_FRAMES, &e))?,
            service: cam,
        };
        let lidar = Channel {
            publisher: lid
                .publisher_builder()
                .initial_max_slice_len(scan_payload_len(cfg.max_scan_points, cfg.scan_times))
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1)
                .create()
                .map_err(|e| ConnectError::port(services::LIDAR_SCANS, &e))?,
            notifier: lid_ev
                .notifier_builder()
                .create()
                .map_err(|e| ConnectError::port(services::LIDAR_SCANS, &e))?,
            service: lid,
        };
        let info = Channel {
            publisher: info
                .publisher_builder()
                .max_loaned_samples(1)
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_INFO, &e))?,
            notifier: info_ev
                .notifier_builder()
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_INFO, &e))?,
            service: info,
        };
        Ok(SensorProducer {
            cfg,
            camera,
            lidar,
            info,
            camera_seq: 0,
            lidar_seq: 0,
        })
    }

    /// Subscribers connected to the camera and to the LiDAR service.
    pub fn subscribers(&self) -> (usize, usize) {
        (
            self.camera.publisher_subscribers(),
            self.lidar.publisher_subscribers(),
        )
    }

    /// Hand the camera info to consumers that joined since it was sent, before any frame does it
    /// (a producer waiting for its consumers).
    pub fn serve_late_joiners(&self) {
        // Nothing to do on failure: the next frame retries the connection.
        let _ = self.info.publisher.update_connections();
    }

    /// Publish the camera intrinsics (kept as the latest value for late joiners).
    pub fn publish_camera_info(&mut self, info: CameraInfo) -> Result<(), PublishError> {
        const S: &str = services::CAMERA_INFO;
        let mut info = info;
        info.schema_version = SCHEMA_VERSION;
        info.sensor_id = self.cfg.sensor_id;
        let s = self
            .info
            .publisher
            .loan_uninit()
            .map_err(|e| PublishError::transport(S, &e))?;
        s.write_payload(info)
            .send()
            .map_err(|e| PublishError::transport(S, &e))?;
        self.info.notify(S)
    }

    /// Decode a PNG (8-bit gray or RGB) straight into a loaned sample and publish it.
    pub fn publish_png(
        &mut self,
        png: &[u8],
        capture_stamp_ns: u64,
    ) -> Result<CameraFrameHeader, PublishError> {
        let dec =
            PngDecoder::new(Cursor::new(png)).map_err(|e| PublishError::Png(e.to_string()))?;
        let (width, height) = dec.dimensions();
        let pixel_format = match dec.color_type() {
            image::ColorType::L8 => PIXEL_GRAY8,
            image::ColorType::Rgb8 => PIXEL_RGB8,
            other => {
                return Err(PublishError::Png(format!(
                    "pixel format {other:?} is not supported (8-bit gray or RGB)"
                )));
            }
        };
        self.publish_image_with(width, height, pixel_format, capture_stamp_ns, |buf| {
            dec.read_image(buf)
                .map_err(|e| PublishError::Png(e.to_string()))
        })
    }

    /// Publish an image that `fill` writes into the loaned buffer (`height` rows of
    /// `width · bytes per pixel` bytes, no padding).
    pub fn publish_image_with(
        &mut self,
        width: u32,
        height: u32,
        pixel_format: u32,
        capture_stamp_ns: u64,
        fill: impl FnOnce(&mut [u8]) -> Result<(), PublishError>,
    ) -> Result<CameraFrameHeader, PublishError> {
        const S: &str = services::CAMERA_FRAMES;
        let bpp = bytes_per_pixel(pixel_format)
            .ok_or_else(|| PublishError::Png(format!("unknown pixel format {pixel_format}")))?;
        let stride = width as usize * bpp;
        let len = stride * height as usize;
        if len > self.cfg.max_image_bytes {
            return Err(PublishError::TooLarge {
                service: S,
                needed: len,
                capacity: self.cfg.max_image_bytes,
            });
        }
        // `loan_slice` zero-fills (a memset, not a copy of pixel data); the decoder then writes the
        // pixels in place.
        let mut s = self
            .camera
            .publisher
            .loan_slice(len)
            .map_err(|e| PublishError::transport(S, &e))?;
        fill(s.payload_mut())?;
        let header = CameraFrameHeader {
            schema_version: SCHEMA_VERSION,
            sensor_id: self.cfg.sensor_id,
            sequence: self.camera_seq,
            capture_stamp_ns,
            publish_stamp_ns: now_ns(),
            width,
            height,
            stride: stride as u32,
            pixel_format,
        };
        *s.user_header_mut() = header;
        s.send().map_err(|e| PublishError::transport(S, &e))?;
        self.camera_seq += 1;
        self.camera.notify(S)?;
        // A consumer that joined since the camera info was sent (a restarted daemon) receives it
        // from the history now.
        self.serve_late_joiners();
        Ok(header)
    }

    /// Publish a scan of `count` points, each produced by `point(i)` directly into shared memory.
    pub fn publish_scan_with(
        &mut self,
        count: usize,
        capture_stamp_ns: u64,
        point: impl FnMut(usize) -> LidarPoint,
    ) -> Result<LidarScanHeader, PublishError> {
        self.publish_scan(count, capture_stamp_ns, point, None::<fn(usize) -> f32>)
    }

    /// Publish a scan of `count` points and their times (seconds, any origin), `point(i)` and
    /// `time(i)` produced directly into shared memory ([`calib_msgs::TIMES_F32_AFTER_POINTS`]).
    /// Needs [`ProducerConfig::scan_times`].
    pub fn publish_timed_scan_with(
        &mut self,
        count: usize,
        capture_stamp_ns: u64,
        point: impl FnMut(usize) -> LidarPoint,
        time: impl FnMut(usize) -> f32,
    ) -> Result<LidarScanHeader, PublishError> {
        self.publish_scan(count, capture_stamp_ns, point, Some(time))
    }

    fn publish_scan(
        &mut self,
        count: usize,
        capture_stamp_ns: u64,
        mut point: impl FnMut(usize) -> LidarPoint,
        mut time: Option<impl FnMut(usize) -> f32>,
    ) -> Result<LidarScanHeader, PublishError> {
        const S: &str = services::LIDAR_SCANS;
        let len = scan_payload_len(count, time.is_some());
        let capacity = scan_payload_len(self.cfg.max_scan_points, self.cfg.scan_times);
        if len > capacity {
            return Err(PublishError::TooLarge {
                service: S,
                needed: len,
                capacity,
            });
        }
        let s = self
            .lidar
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| PublishError::transport(S, &e))?;
        let mut s = s.write_from_fn(|j| {
            if j < count {
                return point(j);
            }
            // Four times an element after the points, the last padded.
            let mut packed = [0.0; 4];
            if let Some(time) = time.as_mut() {
                for (k, t) in packed.iter_mut().enumerate() {
                    let i = 4 * (j - count) + k;
                    if i < count {
                        *t = time(i);
                    }
                }
            }
            packed
        });
        let header = LidarScanHeader {
            schema_version: SCHEMA_VERSION,
            sensor_id: self.cfg.sensor_id,
            sequence: self.lidar_seq,
            capture_stamp_ns,
            publish_stamp_ns: now_ns(),
            point_count: count as u32,
            point_stride: size_of::<LidarPoint>() as u32,
            point_layout: POINTS_XYZI_F32,
            time_layout: if len > count {
                TIMES_F32_AFTER_POINTS
            } else {
                TIMES_NONE
            },
        };
        *s.user_header_mut() = header;
        s.send().map_err(|e| PublishError::transport(S, &e))?;
        self.lidar_seq += 1;
        self.lidar.notify(S)?;
        Ok(header)
    }

    /// Sequence number the next scan will carry.
    pub fn next_scan_sequence(&self) -> u64 {
        self.lidar_seq
    }

    /// Publish raw header + payload as given, unchecked: for tests of the consumers' validation.
    pub fn publish_raw_scan(
        &mut self,
        header: LidarScanHeader,
        points: &[LidarPoint],
    ) -> Result<(), PublishError> {
        const S: &str = services::LIDAR_SCANS;
        let s = self
            .lidar
            .publisher
            .loan_slice_uninit(points.len())
            .map_err(|e| PublishError::transport(S, &e))?;
        let mut s = s.write_from_fn(|i| points[i]);
        *s.user_header_mut() = header;
        s.send().map_err(|e| PublishError::transport(S, &e))?;
        self.lidar.notify(S)
    }

    /// Publish raw header + pixel bytes as given, unchecked: for tests of the consumers' validation.
    pub fn publish_raw_image(
        &mut self,
        header: CameraFrameHeader,
        bytes: &[u8],
    ) -> Result<(), PublishError> {
        const S: &str = services::CAMERA_FRAMES;
        let s = self
            .camera
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| PublishError::transport(S, &e))?;
        let mut s = s.write_from_slice(bytes);
        *s.user_header_mut() = header;
        s.send().map_err(|e| PublishError::transport(S, &e))?;
        self.camera.notify(S)
    }
}

impl<P: ?Sized + fmt::Debug + ZeroCopySend + IceoryxSend + 'static, H: fmt::Debug + ZeroCopySend>
    Channel<P, H>
{
    fn notify(&self, service: &'static str) -> Result<(), PublishError> {
        self.notifier
            .notify_with_custom_event_id(EventId::new(EVENT_NEW_SAMPLE))
            .map(|_| ())
            .map_err(|e| PublishError::transport(service, &e))
    }

    fn publisher_subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }
}

/// Evaluation only: publishes the true extrinsic of each replayed scan.
pub struct GroundTruthPublisher {
    channel: Channel<TrueExtrinsic, ()>,
}

impl GroundTruthPublisher {
    pub fn new(opener: &Opener<'_>) -> Result<Self, ConnectError> {
        let svc = opener.ground_truth()?;
        let ev = opener.events(services::GROUND_TRUTH)?;
        Ok(GroundTruthPublisher {
            channel: Channel {
                publisher: svc
                    .publisher_builder()
                    .max_loaned_samples(1)
                    .create()
                    .map_err(|e| ConnectError::port(services::GROUND_TRUTH, &e))?,
                notifier: ev
                    .notifier_builder()
                    .create()
                    .map_err(|e| ConnectError::port(services::GROUND_TRUTH, &e))?,
                service: svc,
            },
        })
    }

    pub fn publish(&self, lidar_sequence: u64, t_cam_lidar: [f64; 16]) -> Result<(), PublishError> {
        const S: &str = services::GROUND_TRUTH;
        let s = self
            .channel
            .publisher
            .loan_uninit()
            .map_err(|e| PublishError::transport(S, &e))?;
        s.write_payload(TrueExtrinsic {
            schema_version: SCHEMA_VERSION,
            reserved: 0,
            lidar_sequence,
            t_cam_lidar,
        })
        .send()
        .map_err(|e| PublishError::transport(S, &e))?;
        self.channel.notify(S)
    }
}
