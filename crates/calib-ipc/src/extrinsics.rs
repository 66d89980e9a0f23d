//! The extrinsics channel: the daemon publishes every estimate (latest-value semantics: a late joiner
//! receives the current one at once) and announces it; fusion processes link [`ExtrinsicsSubscriber`].

use std::time::Duration;

use calib_msgs::{Extrinsics, FrameName, TrueExtrinsic, services, state};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use crate::producer::{ConnectError, PublishError};
use crate::services::{EVENT_NEW_SAMPLE, GROUND_TRUTH_BUFFER, Opener};
use crate::setup::Ipc;

/// A frame name as the wire carries it (truncated to 31 bytes, NUL-padded).
pub fn frame_name(name: &str) -> FrameName {
    let mut out = [0u8; 32];
    let n = name.len().min(31);
    out[..n].copy_from_slice(&name.as_bytes()[..n]);
    out
}

/// The text of a wire frame name.
pub fn frame_name_str(name: &FrameName) -> String {
    let end = name.iter().position(|&b| b == 0).unwrap_or(name.len());
    String::from_utf8_lossy(&name[..end]).into_owned()
}

/// The name of an `Extrinsics::state` code.
pub fn state_name(code: u32) -> &'static str {
    match code {
        state::INITIAL => "initial",
        state::MONITORING => "monitoring",
        state::CORRECTING => "correcting",
        state::CONVERGED => "converged",
        state::FEATURELESS => "featureless",
        state::NO_INPUT => "no_input",
        _ => "unknown",
    }
}

/// `T_cam_lidar` of a message, row-major 4×4.
pub fn t_cam_lidar(m: &Extrinsics) -> [f64; 16] {
    let (r, t) = (&m.rotation, &m.translation);
    [
        r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2], 0.0, 0.0, 0.0, 1.0,
    ]
}

/// The daemon's end of the channel.
pub struct ExtrinsicsPublisher {
    publisher: Publisher<Ipc, Extrinsics, ()>,
    notifier: Notifier<Ipc>,
}

impl ExtrinsicsPublisher {
    pub fn new(opener: &Opener<'_>) -> Result<Self, ConnectError> {
        const S: &str = services::EXTRINSICS;
        let svc = opener.extrinsics()?;
        let ev = opener.events(S)?;
        Ok(ExtrinsicsPublisher {
            publisher: svc
                .publisher_builder()
                // One message is written at a time.
                .max_loaned_samples(1)
                .create()
                .map_err(|e| ConnectError::port(S, &e))?,
            notifier: ev
                .notifier_builder()
                .create()
                .map_err(|e| ConnectError::port(S, &e))?,
        })
    }

    /// Publish and announce; returns the number of subscribers reached.
    pub fn publish(&self, m: &Extrinsics) -> Result<usize, PublishError> {
        let err = |e: &dyn std::fmt::Debug| PublishError::transport(services::EXTRINSICS, e);
        let s = self.publisher.loan_uninit().map_err(|e| err(&e))?;
        let n = s.write_payload(*m).send().map_err(|e| err(&e))?;
        self.notifier
            .notify_with_custom_event_id(EventId::new(EVENT_NEW_SAMPLE))
            .map_err(|e| err(&e))?;
        Ok(n)
    }

    /// Hand the current value to subscribers that joined since the last publish (without waiting
    /// for the next estimate).
    pub fn serve_late_joiners(&self) {
        // Nothing to do on failure: the next publish retries the connection.
        let _ = self.publisher.update_connections();
    }
}

/// Why a receive failed.
#[derive(Debug)]
pub struct ReceiveError {
    pub service: &'static str,
    pub reason: String,
}

impl std::fmt::Display for ReceiveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "receiving from {}: {}", self.service, self.reason)
    }
}

impl std::error::Error for ReceiveError {}

impl ReceiveError {
    fn new(service: &'static str, e: &dyn std::fmt::Debug) -> Self {
        ReceiveError {
            service,
            reason: format!("{e:?}"),
        }
    }
}

/// The library a fusion process links to follow the extrinsics: the newest value, and a way to wait
/// for the next one (or attach [`ExtrinsicsSubscriber::listener`] to its own WaitSet).
pub struct ExtrinsicsSubscriber {
    subscriber: Subscriber<Ipc, Extrinsics, ()>,
    listener: Listener<Ipc>,
    latest: Option<Extrinsics>,
}

impl ExtrinsicsSubscriber {
    pub fn new(opener: &Opener<'_>) -> Result<Self, ConnectError> {
        const S: &str = services::EXTRINSICS;
        let svc = opener.extrinsics()?;
        let ev = opener.events(S)?;
        Ok(ExtrinsicsSubscriber {
            // Only the newest estimate matters to fusion.
            subscriber: svc
                .subscriber_builder()
                .buffer_size(1)
                .create()
                .map_err(|e| ConnectError::port(S, &e))?,
            listener: ev
                .listener_builder()
                .create()
                .map_err(|e| ConnectError::port(S, &e))?,
            latest: None,
        })
    }

    /// Take everything received; returns the messages in order (usually one).
    pub fn poll(&mut self) -> Result<Vec<Extrinsics>, ReceiveError> {
        let mut out = Vec::new();
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => out.push(*s.payload()),
                Ok(None) => break,
                Err(e) => {
                    return Err(ReceiveError::new(services::EXTRINSICS, &e));
                }
            }
        }
        if let Some(m) = out.last() {
            self.latest = Some(*m);
        }
        Ok(out)
    }

    /// The newest estimate received so far.
    pub fn latest(&self) -> Option<&Extrinsics> {
        self.latest.as_ref()
    }

    /// Wait up to `timeout` for an announcement, then [`ExtrinsicsSubscriber::poll`].
    pub fn wait(&mut self, timeout: Duration) -> Result<Vec<Extrinsics>, ReceiveError> {
        let got = self.poll()?;
        if !got.is_empty() {
            return Ok(got);
        }
        self.listener
            .timed_wait(|_| {}, timeout)
            .map_err(|e| ReceiveError::new(services::EXTRINSICS, &e))?;
        self.poll()
    }

    /// The change-notification listener, to attach to the caller's own WaitSet.
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }
}

/// Evaluation only: the true extrinsic of each replayed scan.
pub struct GroundTruthSubscriber {
    subscriber: Subscriber<Ipc, TrueExtrinsic, ()>,
}

impl GroundTruthSubscriber {
    pub fn new(opener: &Opener<'_>) -> Result<Self, ConnectError> {
        const S: &str = services::GROUND_TRUTH;
        let svc = opener.ground_truth()?;
        Ok(GroundTruthSubscriber {
            subscriber: svc
                .subscriber_builder()
                .buffer_size(GROUND_TRUTH_BUFFER)
                .create()
                .map_err(|e| ConnectError::port(S, &e))?,
        })
    }

    /// Everything received since the last call.
    pub fn poll(&self, mut f: impl FnMut(&TrueExtrinsic)) -> Result<(), ReceiveError> {
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => f(s.payload()),
                Ok(None) => return Ok(()),
                Err(e) => {
                    return Err(ReceiveError::new(services::GROUND_TRUTH, &e));
                }
            }
        }
    }
}
