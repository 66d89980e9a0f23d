//! The consumer side of the sensor services (the calibrator daemon, tools, tests).

use calib_msgs::{CameraFrameHeader, CameraInfo, LidarPoint, LidarScanHeader, services};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::sample::Sample;

use crate::producer::ConnectError;
use crate::services::{CameraFrames, EVENT_NOTIFIER_DEAD, LidarScans, Opener, SENSOR_BUFFER};
use crate::setup::Ipc;

pub type CameraSample = Sample<Ipc, [u8], CameraFrameHeader>;
pub type ScanSample = Sample<Ipc, [LidarPoint], LidarScanHeader>;

/// The services of one camera–LiDAR pair, opened (so a schema mismatch shows at start), with the
/// camera info subscriber and the listeners: what a consumer needs before it can process frames.
pub struct SensorListeners {
    camera_frames: CameraFrames,
    lidar_scans: LidarScans,
    pub camera_events: Listener<Ipc>,
    pub lidar_events: Listener<Ipc>,
    pub info: Subscriber<Ipc, CameraInfo, ()>,
    pub info_events: Listener<Ipc>,
}

/// The frame subscribers of the pair, created after [`SensorListeners`]: a consumer that joins
/// the frame streams only once it can process them (its buffers sized for the camera info) lets a
/// producer that waits for subscribers hold its first frame until then.
pub struct FrameSubscribers {
    pub camera: Subscriber<Ipc, [u8], CameraFrameHeader>,
    pub lidar: Subscriber<Ipc, [LidarPoint], LidarScanHeader>,
}

/// What draining a listener found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Drained {
    pub notifications: u64,
    /// A notifier (the producer) died without cleaning up.
    pub notifier_died: bool,
}

/// Take every pending event of `listener` without blocking.
pub fn drain(listener: &Listener<Ipc>) -> Drained {
    let mut d = Drained::default();
    // A failed wait on a non-blocking call only means "nothing now".
    let _ = listener.try_wait(|ev| {
        d.notifications += ev.count;
        if ev.id.as_value() == EVENT_NOTIFIER_DEAD {
            d.notifier_died = true;
        }
    });
    d
}

impl SensorListeners {
    pub fn new(opener: &Opener<'_>) -> Result<Self, ConnectError> {
        let camera_frames = opener.camera_frames()?;
        let lidar_scans = opener.lidar_scans()?;
        let info = opener.camera_info()?;
        let listener = |name| {
            opener
                .events(name)?
                .listener_builder()
                .create()
                .map_err(|e| ConnectError::port(name, &e))
        };
        Ok(SensorListeners {
            camera_frames,
            lidar_scans,
            camera_events: listener(services::CAMERA_FRAMES)?,
            lidar_events: listener(services::LIDAR_SCANS)?,
            info: info
                .subscriber_builder()
                // Only the newest camera info matters.
                .buffer_size(1)
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_INFO, &e))?,
            info_events: listener(services::CAMERA_INFO)?,
        })
    }
}

impl FrameSubscribers {
    pub fn new(services: &SensorListeners) -> Result<Self, ConnectError> {
        Ok(FrameSubscribers {
            camera: services
                .camera_frames
                .subscriber_builder()
                // Newest plus one: see SENSOR_BUFFER.
                .buffer_size(SENSOR_BUFFER)
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_FRAMES, &e))?,
            lidar: services
                .lidar_scans
                .subscriber_builder()
                .buffer_size(SENSOR_BUFFER)
                .create()
                .map_err(|e| ConnectError::port(services::LIDAR_SCANS, &e))?,
        })
    }
}
