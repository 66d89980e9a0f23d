//! What a fusion process does with the extrinsics channel: subscribe, take the current extrinsic at once
//! (latest-value semantics), wait for changes, and use it to project a LiDAR point into the image.
//!
//! `cargo run --release -p calib-examples --example fusion_subscriber -- PREFIX [UPDATES]` with a
//! `calibrator-daemon --prefix PREFIX …` running.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use calib_ipc::extrinsics::{ExtrinsicsSubscriber, state_name, t_cam_lidar};
use calib_ipc::services::Opener;
use calib_ipc::{Prefix, setup};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let prefix = Prefix::new(
        args.first()
            .context("usage: fusion_subscriber PREFIX [UPDATES]")?,
    )?;
    let wanted: usize = args
        .get(1)
        .map(|s| s.parse())
        .transpose()
        .context("UPDATES must be a number")?
        .unwrap_or(1);
    setup::route_iceoryx2_logs();
    let node = setup::node(&prefix, "fusion-example")?;
    let opener = Opener::new(&node.node, &node.config, &prefix);
    let mut sub = ExtrinsicsSubscriber::new(&opener)?;
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut seen = 0;
    while seen < wanted {
        if Instant::now() > deadline {
            bail!(
                "only {seen} of {wanted} updates within 20 s: is a calibrator-daemon running on prefix {prefix}?"
            );
        }
        seen += sub.wait(Duration::from_millis(200))?.len();
    }
    let m = sub.latest().context("an update was received")?;
    let t = t_cam_lidar(m);
    // A point 10 m ahead of the LiDAR (x forward in the Velodyne frame), in the camera frame.
    let x = [10.0, 0.0, 0.0];
    let cam: Vec<f64> = (0..3)
        .map(|r| t[4 * r] * x[0] + t[4 * r + 1] * x[1] + t[4 * r + 2] * x[2] + t[4 * r + 3])
        .collect();
    println!(
        "extrinsic #{} state {} confidence {:.2} after LiDAR scan {}",
        m.sequence,
        state_name(m.state),
        m.confidence,
        m.lidar_sequence
    );
    for r in 0..4 {
        println!(
            "  [{:+.6} {:+.6} {:+.6} {:+.6}]",
            t[4 * r],
            t[4 * r + 1],
            t[4 * r + 2],
            t[4 * r + 3]
        );
    }
    println!(
        "LiDAR point (10, 0, 0) m is at ({:+.3}, {:+.3}, {:+.3}) m in the camera frame",
        cam[0], cam[1], cam[2]
    );
    Ok(())
}
