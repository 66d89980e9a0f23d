//! Deployment prefix, node creation and the shared clock.

use std::fmt;

use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2_bb_posix::clock::{ClockType, Time};

/// The service variant of every port: ports and samples may move between threads (the daemon hands
/// received frames to its worker without copying them).
pub type Ipc = ipc_threadsafe::Service;

/// A deployment prefix: isolates one set of processes from every other (tests run side by side).
/// It prefixes every service name and iceoryx2's own file prefix in /dev/shm.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Prefix(String);

/// Why a prefix was refused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PrefixError {
    pub prefix: String,
}

impl fmt::Display for PrefixError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "prefix {:?}: use 1 to 32 characters of A-Z, a-z, 0-9, '-' or '_'",
            self.prefix
        )
    }
}

impl std::error::Error for PrefixError {}

impl Prefix {
    pub fn new(prefix: &str) -> Result<Self, PrefixError> {
        let ok = !prefix.is_empty()
            && prefix.len() <= 32
            && prefix
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if ok {
            Ok(Prefix(prefix.to_string()))
        } else {
            Err(PrefixError {
                prefix: prefix.to_string(),
            })
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `<prefix>/<name>`.
    pub fn service_name(&self, name: &str) -> String {
        format!("{}/{}", self.0, name)
    }

    /// iceoryx2's configuration for this prefix: its files are named `iox2_<prefix>_…`.
    pub fn config(&self) -> Result<Config, PrefixError> {
        let mut cfg = Config::global_config().clone();
        cfg.global.prefix =
            FileName::new(format!("iox2_{}_", self.0).as_bytes()).map_err(|_| PrefixError {
                prefix: self.0.clone(),
            })?;
        Ok(cfg)
    }
}

impl fmt::Display for Prefix {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// Why a node could not be set up.
#[derive(Debug)]
pub enum NodeError {
    Prefix(PrefixError),
    /// `name` is not a valid node name.
    Name {
        name: String,
    },
    Create {
        name: String,
        reason: String,
    },
}

impl fmt::Display for NodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NodeError::Prefix(e) => e.fmt(f),
            NodeError::Name { name } => write!(f, "node name {name:?} is not valid"),
            NodeError::Create { name, reason } => {
                write!(f, "creating iceoryx2 node {name:?}: {reason}")
            }
        }
    }
}

impl std::error::Error for NodeError {}

/// A node of this deployment, plus what the start-up cleanup found.
pub struct NodeSetup {
    pub node: Node<Ipc>,
    pub config: Config,
    /// Dead nodes (crashed processes of this prefix) whose resources were removed at start.
    pub dead_nodes_cleaned: usize,
}

/// Create a node under `prefix` and remove what crashed processes of the same prefix left behind
/// (their ports would otherwise count against the services' limits until someone cleans up).
///
/// SIGINT/SIGTERM: iceoryx2 records them and every `WaitSet::wait_and_process` returns, which is how
/// the binaries shut down cleanly.
pub fn node(prefix: &Prefix, name: &str) -> Result<NodeSetup, NodeError> {
    let config = prefix.config().map_err(NodeError::Prefix)?;
    let node_name: NodeName = name.try_into().map_err(|_| NodeError::Name {
        name: name.to_string(),
    })?;
    let mut dead_nodes_cleaned = 0;
    // A failed listing only means nothing is cleaned now; iceoryx2 retries on service creation.
    let _ = Node::<Ipc>::list(&config, |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            dead_nodes_cleaned += 1;
        }
        CallbackProgression::Continue
    });
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| NodeError::Create {
            name: name.to_string(),
            reason: format!("{e:?}"),
        })?;
    if dead_nodes_cleaned > 0 {
        tracing::warn!(
            prefix = %prefix,
            dead_nodes_cleaned,
            "removed resources of crashed processes"
        );
    }
    Ok(NodeSetup {
        node,
        config,
        dead_nodes_cleaned,
    })
}

/// Route iceoryx2's log into `tracing` at warnings and above; `IOX2_LOG_LEVEL` overrides. The one
/// warning every process would print, that no optional config file exists, is silenced by loading the
/// default configuration quietly first.
pub fn route_iceoryx2_logs() {
    set_log_level(LogLevel::Error);
    let _ = Config::global_config();
    set_log_level_from_env_or(LogLevel::Warn);
}

/// Nanoseconds of `CLOCK_MONOTONIC`: the clock every process of the sidecar stamps messages with.
pub fn now_ns() -> u64 {
    match Time::now_with_clock(ClockType::Monotonic) {
        Ok(t) => t.as_duration().as_nanos() as u64,
        // clock_gettime(CLOCK_MONOTONIC) cannot fail on Linux; 0 makes a bad stamp visible.
        Err(_) => 0,
    }
}
