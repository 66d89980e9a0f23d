//! `extrinsics-listen`: a minimal fusion-side consumer. Prints every extrinsics update (with the error
//! against the replay's ground truth when one is published) and optionally writes one JSON line per
//! update.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use calib_core::PoseError;
use calib_core::geometry::pose_from_row_major;
use calib_ipc::Prefix;
use calib_ipc::extrinsics::{ExtrinsicsSubscriber, GroundTruthSubscriber, state_name, t_cam_lidar};
use calib_ipc::services::Opener;
use calib_msgs::{Extrinsics, state};
use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Print (and log as JSON lines) the extrinsics the calibrator publishes"
)]
struct Args {
    #[arg(long, default_value = "calib")]
    prefix: String,
    /// Write one JSON line per update here.
    #[arg(long)]
    jsonl: Option<PathBuf>,
    /// Exit after this many updates.
    #[arg(long)]
    count: Option<u64>,
    /// Exit once an update for this LiDAR scan (or a later one) arrives.
    #[arg(long)]
    until_frame: Option<u64>,
    /// Exit when no update arrived for this many seconds (after the first).
    #[arg(long)]
    idle_exit: Option<f64>,
    /// Only print a line every N updates (and on every accepted change); the JSON file gets all.
    #[arg(long, default_value_t = 1)]
    print_every: u64,
}

fn main() {
    if let Err(e) = calib_core::check_cpu() {
        eprintln!("extrinsics-listen: error: {e}");
        std::process::exit(1);
    }
    calib_sidecar::init_tracing();
    if let Err(e) = run(Args::parse()) {
        eprintln!("extrinsics-listen: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(args: Args) -> Result<()> {
    let prefix = Prefix::new(&args.prefix)?;
    let setup = calib_ipc::setup::node(&prefix, "extrinsics-listen")?;
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let mut sub = ExtrinsicsSubscriber::new(&opener)?;
    let truth_sub = GroundTruthSubscriber::new(&opener)?;
    let mut jsonl = match &args.jsonl {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let mut truths: BTreeMap<u64, [f64; 16]> = BTreeMap::new();
    let mut n = 0u64;
    let mut last_update = Instant::now();
    let mut last_accepted = 0u64;
    let mut errors: Vec<f64> = Vec::new();
    'outer: loop {
        if setup.node.wait(Duration::ZERO).is_err() {
            break;
        }
        let msgs = match sub.wait(Duration::from_millis(200)) {
            Ok(m) => m,
            // A termination signal interrupts the wait: a clean stop, not an error.
            Err(_) if setup.node.wait(Duration::ZERO).is_err() => break,
            Err(e) => return Err(e.into()),
        };
        truth_sub.poll(|t| {
            truths.insert(t.lidar_sequence, t.t_cam_lidar);
        })?;
        while truths.len() > 256 {
            truths.pop_first();
        }
        if msgs.is_empty() {
            if let Some(idle) = args.idle_exit
                && n > 0
                && last_update.elapsed().as_secs_f64() > idle
            {
                break;
            }
            continue;
        }
        last_update = Instant::now();
        for m in msgs {
            let line = describe(&m, &truths);
            if let Some(e) = line.mean_err_deg {
                errors.push(e);
            }
            let changed = m.accepted_updates != last_accepted;
            last_accepted = m.accepted_updates;
            if n.is_multiple_of(args.print_every.max(1)) || changed {
                println!("{}", line.text);
            }
            if let Some(w) = jsonl.as_mut() {
                writeln!(w, "{}", line.json)?;
                w.flush()?;
            }
            n += 1;
            let done = args.count.is_some_and(|c| n >= c)
                || (m.state != state::INITIAL
                    && args.until_frame.is_some_and(|f| m.lidar_sequence >= f));
            if done {
                break 'outer;
            }
        }
    }
    if !errors.is_empty() {
        let tail = &errors[errors.len().saturating_sub(10)..];
        println!(
            "extrinsics-listen: {n} updates; mean rotation error per axis over the last {}: {:.3}°",
            tail.len(),
            tail.iter().sum::<f64>() / tail.len() as f64
        );
    }
    Ok(())
}

struct Line {
    text: String,
    json: String,
    mean_err_deg: Option<f64>,
}

fn describe(m: &Extrinsics, truths: &BTreeMap<u64, [f64; 16]>) -> Line {
    let t = t_cam_lidar(m);
    let has_frame = m.state != state::INITIAL;
    let latency_us = if m.source_publish_stamp_ns > 0 {
        m.publish_stamp_ns.saturating_sub(m.source_publish_stamp_ns) / 1000
    } else {
        0
    };
    let err = has_frame
        .then(|| truths.get(&m.lidar_sequence))
        .flatten()
        .and_then(|truth| {
            Some(PoseError::between(
                &pose_from_row_major(&t)?,
                &pose_from_row_major(truth)?,
            ))
        });
    let mut json = serde_json::json!({
        "seq": m.sequence,
        "frame": if has_frame { serde_json::json!(m.lidar_sequence) } else { serde_json::Value::Null },
        "T_cam_lidar": t.to_vec(),
        "confidence": m.confidence,
        "state": state_name(m.state),
        "miscalibrated": m.miscalibrated != 0,
        "update_latency_us": latency_us,
        "accepted_updates": m.accepted_updates,
        "dropped_frames": m.dropped_frames,
    });
    let mut text = format!(
        "seq {:5} frame {:>5} {:>11} conf {:.2} latency {:6.1} ms updates {:3}",
        m.sequence,
        if has_frame {
            m.lidar_sequence.to_string()
        } else {
            "-".into()
        },
        state_name(m.state),
        m.confidence,
        latency_us as f64 / 1e3,
        m.accepted_updates
    );
    if let Some(e) = &err {
        json["rot_err_deg"] = serde_json::json!(e.rot_deg.to_vec());
        json["trans_err_m"] = serde_json::json!(e.trans_m.to_vec());
        text.push_str(&format!(
            " | error rot [{:+.3} {:+.3} {:+.3}]° trans {:.1} cm",
            e.rot_deg[0],
            e.rot_deg[1],
            e.rot_deg[2],
            e.trans_norm_m() * 100.0
        ));
    }
    Line {
        text,
        json: json.to_string(),
        mean_err_deg: err.map(|e| e.mean_axis_deg()),
    }
}
