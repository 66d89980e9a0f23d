//! Every service of the sidecar with its QoS. All processes open services through these functions,
//! so they always agree (iceoryx2 refuses to open a service whose QoS or types differ).
//!
//! Shared-memory footprint: each publisher preallocates its worst case,
//! `max_subscribers × (buffer + max_borrowed) + history + max_loaned` samples:
//! - camera frames: 2 × (2 + 4) + 0 + 1 = 13 samples of one frame (13 × 1.40 MB = 18.2 MB for KITTI);
//! - LiDAR scans: 13 samples of the scan capacity (13 × 150,000 × 16 B = 31.2 MB at the default);
//! - camera info, extrinsics, ground truth: a few KiB.

use std::fmt;

use calib_msgs::{
    CameraFrameHeader, CameraInfo, Extrinsics, LidarPoint, LidarScanHeader, SCHEMA_ATTRIBUTE,
    SCHEMA_VERSION, TrueExtrinsic, services,
};
use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::setup::{Ipc, Prefix};

/// Event id a notifier sends with each new sample.
pub const EVENT_NEW_SAMPLE: usize = 0;
/// Event id iceoryx2 emits when a notifier's process is found dead (a crashed producer).
pub const EVENT_NOTIFIER_DEAD: usize = 3;

/// Subscribers a sensor service admits: the daemon plus one spare (a recorder, a viewer, a test).
pub const SENSOR_MAX_SUBSCRIBERS: usize = 2;
/// Queued sensor samples per subscriber: the daemon only wants the newest; one extra absorbs a
/// camera/LiDAR pair arriving in quick succession.
pub const SENSOR_BUFFER: usize = 2;
/// Sensor samples a subscriber may hold: two camera frames waiting for their scan, one job queued
/// for the worker, one being processed.
pub const SENSOR_MAX_BORROWED: usize = 4;
/// Fusion processes that may listen to the extrinsics at once.
pub const EXTRINSICS_MAX_SUBSCRIBERS: usize = 8;
/// Ground-truth samples queued per subscriber: the listener drains them on each extrinsics update,
/// which may lag a few frames behind the replay.
pub const GROUND_TRUTH_BUFFER: usize = 32;

pub type CameraFrames = publish_subscribe::PortFactory<Ipc, [u8], CameraFrameHeader>;
pub type LidarScans = publish_subscribe::PortFactory<Ipc, [LidarPoint], LidarScanHeader>;
pub type CameraInfos = publish_subscribe::PortFactory<Ipc, CameraInfo, ()>;
pub type ExtrinsicsService = publish_subscribe::PortFactory<Ipc, Extrinsics, ()>;
pub type GroundTruth = publish_subscribe::PortFactory<Ipc, TrueExtrinsic, ()>;
pub type Events = event::PortFactory<Ipc>;

/// Why a service could not be opened.
#[derive(Debug)]
pub enum OpenError {
    /// `service` is not a valid service name.
    Name { service: String },
    /// The running service was created by a build with another schema version.
    SchemaMismatch {
        service: String,
        ours: u32,
        theirs: String,
    },
    /// iceoryx2 refused (types or QoS differ, limits reached, permissions…).
    Failed { service: String, reason: String },
}

impl fmt::Display for OpenError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OpenError::Name { service } => write!(f, "service name {service:?} is not valid"),
            OpenError::SchemaMismatch {
                service,
                ours,
                theirs,
            } => write!(
                f,
                "service {service:?} runs schema version {theirs}, this build speaks schema version {ours}: refusing to connect (rebuild every process from the same release)"
            ),
            OpenError::Failed { service, reason } => {
                write!(f, "opening service {service:?}: {reason}")
            }
        }
    }
}

impl std::error::Error for OpenError {}

fn service_name(prefix: &Prefix, name: &str) -> Result<(String, ServiceName), OpenError> {
    let full = prefix.service_name(name);
    let sn: ServiceName = full.as_str().try_into().map_err(|_| OpenError::Name {
        service: full.clone(),
    })?;
    Ok((full, sn))
}

fn schema_key() -> Result<AttributeKey, OpenError> {
    AttributeKey::try_from(SCHEMA_ATTRIBUTE).map_err(|_| OpenError::Name {
        service: SCHEMA_ATTRIBUTE.to_string(),
    })
}

/// The attribute every service carries: the schema version it speaks.
pub fn schema_verifier(version: u32) -> Result<AttributeVerifier, OpenError> {
    let value =
        AttributeValue::try_from(version.to_string().as_str()).map_err(|_| OpenError::Name {
            service: SCHEMA_ATTRIBUTE.to_string(),
        })?;
    AttributeVerifier::new()
        .require(&schema_key()?, &value)
        .map_err(|e| OpenError::Failed {
            service: SCHEMA_ATTRIBUTE.to_string(),
            reason: format!("{e:?}"),
        })
}

/// Turn an open failure into a schema mismatch when the running service carries another version.
fn explain(
    config: &Config,
    full: &str,
    sn: &ServiceName,
    pattern: MessagingPattern,
    reason: String,
) -> OpenError {
    let theirs = <Ipc as Service>::details(sn, config, pattern)
        .ok()
        .flatten()
        .and_then(|d| {
            let key = schema_key().ok()?;
            let attrs = d.static_details.attributes();
            Some(match attrs.key_value(&key, 0) {
                Some(v) => v.to_string(),
                None => "none (not a calibration sidecar service)".to_string(),
            })
        });
    match theirs {
        Some(theirs) if theirs != SCHEMA_VERSION.to_string() => OpenError::SchemaMismatch {
            service: full.to_string(),
            ours: SCHEMA_VERSION,
            theirs,
        },
        _ => OpenError::Failed {
            service: full.to_string(),
            reason,
        },
    }
}

/// QoS of one publish–subscribe service.
#[derive(Clone, Copy, Debug)]
struct Qos {
    max_publishers: usize,
    max_subscribers: usize,
    buffer: usize,
    max_borrowed: usize,
    history: usize,
}

macro_rules! open_pubsub {
    ($node:expr, $config:expr, $prefix:expr, $name:expr, $version:expr, $payload:ty, $header:ty, $qos:expr) => {{
        let (full, sn) = service_name($prefix, $name)?;
        let q: Qos = $qos;
        $node
            .service_builder(&sn)
            .publish_subscribe::<$payload>()
            .user_header::<$header>()
            .max_publishers(q.max_publishers)
            .max_subscribers(q.max_subscribers)
            .subscriber_max_buffer_size(q.buffer)
            .subscriber_max_borrowed_samples(q.max_borrowed)
            .history_size(q.history)
            // A slow reader must never block a sensor or the daemon: the oldest queued sample
            // gives way (latest wins, which is what both calibration and fusion want).
            .enable_safe_overflow(true)
            .open_or_create_with_attributes(&schema_verifier($version)?)
            .map_err(|e| {
                explain(
                    $config,
                    &full,
                    &sn,
                    MessagingPattern::PublishSubscribe,
                    format!("{e:?}"),
                )
            })
    }};
}

/// The services of one deployment, opened from one node.
pub struct Opener<'a> {
    pub node: &'a Node<Ipc>,
    pub config: &'a Config,
    pub prefix: &'a Prefix,
    /// The schema version to speak ([`SCHEMA_VERSION`]; tests use others to check the refusal).
    pub schema_version: u32,
}

const SENSOR_QOS: Qos = Qos {
    max_publishers: 1,
    max_subscribers: SENSOR_MAX_SUBSCRIBERS,
    buffer: SENSOR_BUFFER,
    max_borrowed: SENSOR_MAX_BORROWED,
    // A stale frame is worthless to a late joiner.
    history: 0,
};

const LATEST_VALUE_QOS: Qos = Qos {
    max_publishers: 1,
    max_subscribers: EXTRINSICS_MAX_SUBSCRIBERS,
    // Only the newest value matters.
    buffer: 1,
    max_borrowed: 2,
    // A late joiner receives the current value at once.
    history: 1,
};

impl<'a> Opener<'a> {
    pub fn new(node: &'a Node<Ipc>, config: &'a Config, prefix: &'a Prefix) -> Self {
        Opener {
            node,
            config,
            prefix,
            schema_version: SCHEMA_VERSION,
        }
    }

    pub fn camera_frames(&self) -> Result<CameraFrames, OpenError> {
        open_pubsub!(
            self.node,
            self.config,
            self.prefix,
            services::CAMERA_FRAMES,
            self.schema_version,
            [u8],
            CameraFrameHeader,
            SENSOR_QOS
        )
    }

    pub fn lidar_scans(&self) -> Result<LidarScans, OpenError> {
        open_pubsub!(
            self.node,
            self.config,
            self.prefix,
            services::LIDAR_SCANS,
            self.schema_version,
            [LidarPoint],
            LidarScanHeader,
            SENSOR_QOS
        )
    }

    pub fn camera_info(&self) -> Result<CameraInfos, OpenError> {
        open_pubsub!(
            self.node,
            self.config,
            self.prefix,
            services::CAMERA_INFO,
            self.schema_version,
            CameraInfo,
            (),
            LATEST_VALUE_QOS
        )
    }

    pub fn extrinsics(&self) -> Result<ExtrinsicsService, OpenError> {
        open_pubsub!(
            self.node,
            self.config,
            self.prefix,
            services::EXTRINSICS,
            self.schema_version,
            Extrinsics,
            (),
            LATEST_VALUE_QOS
        )
    }

    pub fn ground_truth(&self) -> Result<GroundTruth, OpenError> {
        open_pubsub!(
            self.node,
            self.config,
            self.prefix,
            services::GROUND_TRUTH,
            self.schema_version,
            TrueExtrinsic,
            (),
            Qos {
                buffer: GROUND_TRUTH_BUFFER,
                ..LATEST_VALUE_QOS
            }
        )
    }

    /// The event service paired with the publish–subscribe service `name` (same name): new-sample
    /// notifications and the dead-notifier event.
    pub fn events(&self, name: &str) -> Result<Events, OpenError> {
        let (full, sn) = service_name(self.prefix, name)?;
        self.node
            .service_builder(&sn)
            .event()
            // One producer per service, plus one spare for a restarted producer whose dead
            // predecessor is not cleaned yet.
            .max_notifiers(2)
            // The daemon, fusion processes, tests.
            .max_listeners(EXTRINSICS_MAX_SUBSCRIBERS)
            .event_id_max_value(EVENT_NOTIFIER_DEAD)
            // Lets a consumer tell "producer crashed" from "producer is quiet".
            .notifier_dead_event(EventId::new(EVENT_NOTIFIER_DEAD))
            .disable_notifier_created_event()
            .disable_notifier_dropped_event()
            // Liveness is judged by the daemon's own timer, not by a service-wide deadline.
            .disable_deadline()
            .open_or_create_with_attributes(&schema_verifier(self.schema_version)?)
            .map_err(|e| {
                explain(
                    self.config,
                    &full,
                    &sn,
                    MessagingPattern::Event,
                    format!("{e:?}"),
                )
            })
    }
}
