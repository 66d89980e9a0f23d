//! The sidecar's processes and what they share: configuration files, the persisted state, pairing,
//! latency accounting. The binaries in `src/bin` compose these with `calib-core` and `calib-ipc`.

pub mod budget;
pub mod camera_info;
pub mod config;
pub mod degrade;
pub mod latency;
pub mod pairing;
pub mod shedding;
pub mod state;

/// The tracing setup of every binary: `RUST_LOG` (default `info`) to stderr; iceoryx2's log routed in.
pub fn init_tracing() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: a log file or pipe gets plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    calib_ipc::setup::route_iceoryx2_logs();
}
