//! The consumer side of the sensor services (the calibrator daemon, tools, tests).

use calib_msgs::{CameraFrameHeader, CameraInfo, LidarPoint, LidarScanHeader, services};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::sample::Sample;

use crate::producer::ConnectError;
use crate::services::{EVENT_NOTIFIER_DEAD, Opener, SENSOR_BUFFER};
use crate::setup::Ipc;

pub type CameraSample = Sample<Ipc, [u8], CameraFrameHeader>;
pub type ScanSample = Sample<Ipc, [LidarPoint], LidarScanHeader>;

/// Subscribers and listeners of one camera–LiDAR pair plus its camera info.
pub struct SensorSubscriber {
    pub camera: Subscriber<Ipc, [u8], CameraFrameHeader>,
    pub camera_events: Listener<Ipc>,
    pub lidar: Subscriber<Ipc, [LidarPoint], LidarScanHeader>,
    pub lidar_events: Listener<Ipc>,
    pub info: Subscriber<Ipc, CameraInfo, ()>,
    pub info_events: Listener<Ipc>,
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

impl SensorSubscriber {
    pub fn new(opener: &Opener<'_>) -> Result<Self, ConnectError> {
        let cam = opener.camera_frames()?;
        let lid = opener.lidar_scans()?;
        let info = opener.camera_info()?;
        let ev = |name| opener.events(name);
        Ok(SensorSubscriber {
            camera: cam
                .subscriber_builder()
                .buffer_size(SENSOR_BUFFER)
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_FRAMES, &e))?,
            camera_events: ev(services::CAMERA_FRAMES)?
                .listener_builder()
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_FRAMES, &e))?,
            lidar: lid
                .subscriber_builder()
                .buffer_size(SENSOR_BUFFER)
                .create()
                .map_err(|e| ConnectError::port(services::LIDAR_SCANS, &e))?,
            lidar_events: ev(services::LIDAR_SCANS)?
                .listener_builder()
                .create()
                .map_err(|e| ConnectError::port(services::LIDAR_SCANS, &e))?,
            info: info
                .subscriber_builder()
                .buffer_size(1)
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_INFO, &e))?,
            info_events: ev(services::CAMERA_INFO)?
                .listener_builder()
                .create()
                .map_err(|e| ConnectError::port(services::CAMERA_INFO, &e))?,
        })
    }
}
