//! `sidecar-demo`: the README's run command. Starts the three processes of the sidecar, each on its
//! own, on a private prefix: the calibrator daemon, a listener that prints the published extrinsic and
//! its error, and the replay producer (the synthetic street by default) with a mount drift at frame 5.
//! Then stops the daemon with SIGINT and reports where the logs are.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use calib_core::geometry::{Delta, delta_pose};
use calib_datasets::{Drift, SyntheticWorld};
use calib_sidecar::config::initial_extrinsic_json;
use clap::Parser;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Run producer, calibrator daemon and listener as separate processes"
)]
struct Args {
    /// Synthetic street seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames to replay.
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Replay a KITTI raw drive instead (all its frames, --loops times).
    #[arg(long)]
    kitti_raw: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    loops: usize,
    /// Replay rate (frames per second, `recorded` or `max`).
    #[arg(long, default_value = "10")]
    rate: String,
    /// Frame of the drift event: 1° about each camera axis and 2 cm along x.
    #[arg(long, default_value_t = 5)]
    drift_frame: u64,
}

const BINARIES: [&str; 3] = ["calibrator-daemon", "extrinsics-listen", "kitti-replay"];

fn main() {
    if let Err(e) = calib_core::check_cpu() {
        eprintln!("sidecar-demo: error: {e}");
        std::process::exit(1);
    }
    calib_sidecar::init_tracing();
    if let Err(e) = run(Args::parse()) {
        eprintln!("sidecar-demo: error: {e:#}");
        std::process::exit(1);
    }
}

/// The sibling binaries; built first when the demo runs under `cargo run` and they are missing.
fn binaries() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating this executable")?;
    let dir = exe
        .parent()
        .context("this executable has no folder")?
        .to_path_buf();
    let missing = || BINARIES.iter().any(|b| !dir.join(b).exists());
    if missing() {
        let Some(cargo) = std::env::var_os("CARGO") else {
            bail!(
                "{} lacks the sidecar binaries; run `cargo build --release -p calib-sidecar` first",
                dir.display()
            );
        };
        eprintln!("sidecar-demo: building the sidecar binaries first");
        let release = dir.file_name().is_some_and(|n| n == "release");
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "-p", "calib-sidecar", "--bins"]);
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().context("running cargo build")?;
        if !status.success() || missing() {
            bail!("building the sidecar binaries failed");
        }
    }
    Ok(dir)
}

fn log_file(dir: &Path, name: &str) -> Result<Stdio> {
    let p = dir.join(name);
    Ok(std::fs::File::create(&p)
        .with_context(|| format!("creating {}", p.display()))?
        .into())
}

fn interrupt(child: &mut Child, name: &str, grace: Duration) {
    let _ = kill(Pid::from_raw(child.id() as i32), Signal::SIGINT);
    let t = Instant::now();
    while t.elapsed() < grace {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    eprintln!("sidecar-demo: {name} did not stop on SIGINT; killing it");
    let _ = child.kill();
    let _ = child.wait();
}

fn run(args: Args) -> Result<()> {
    let bin = binaries()?;
    let pid = std::process::id();
    let prefix = format!("demo{pid}");
    let dir = std::env::temp_dir().join(format!("calib-sidecar-demo-{pid}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;

    let d = delta_pose(&Delta::new(
        1f64.to_radians(),
        (-1f64).to_radians(),
        1f64.to_radians(),
        0.02,
        0.0,
        0.0,
    ));
    let drift = Drift {
        events: vec![(args.drift_frame, d)],
    };
    let drift_path = dir.join("drift.json");
    std::fs::write(&drift_path, drift.to_json())?;

    let (source_args, initial, total): (Vec<String>, PathBuf, usize) = match &args.kitti_raw {
        Some(drive) => {
            let n = calib_datasets::RawDrive::open(drive)?.frames.len();
            (
                vec![
                    "--kitti-raw".into(),
                    drive.display().to_string(),
                    "--loops".into(),
                    args.loops.to_string(),
                ],
                drive.clone(),
                n * args.loops,
            )
        }
        None => {
            let p = dir.join("initial_extrinsic.json");
            std::fs::write(
                &p,
                initial_extrinsic_json(&SyntheticWorld::new(args.seed).t_cam_lidar),
            )?;
            (
                vec![
                    "--synthetic".into(),
                    args.seed.to_string(),
                    "--frames".into(),
                    args.frames.to_string(),
                ],
                p,
                args.frames,
            )
        }
    };
    println!(
        "sidecar-demo: prefix {prefix}; {total} frames; drift of 1° about each axis + 2 cm at frame {}; logs in {}",
        args.drift_frame,
        dir.display()
    );

    let mut daemon = Command::new(bin.join("calibrator-daemon"))
        .args(["--prefix", &prefix, "--reset", "--initial-extrinsic"])
        .arg(&initial)
        .arg("--state")
        .arg(dir.join("daemon.state"))
        .arg("--latency-report")
        .arg(dir.join("latency.json"))
        .stdout(Stdio::null())
        .stderr(log_file(&dir, "daemon.log")?)
        .spawn()
        .context("starting calibrator-daemon")?;
    let mut listener = Command::new(bin.join("extrinsics-listen"))
        .args(["--prefix", &prefix, "--until-frame"])
        .arg((total - 1).to_string())
        .args(["--idle-exit", "5", "--jsonl"])
        .arg(dir.join("extrinsics.jsonl"))
        .stderr(log_file(&dir, "listener.log")?)
        .spawn()
        .context("starting extrinsics-listen")?;
    let replay = Command::new(bin.join("kitti-replay"))
        .args(["--prefix", &prefix, "--rate", &args.rate, "--drift"])
        .arg(&drift_path)
        .args(&source_args)
        .stderr(log_file(&dir, "replay.log")?)
        .status()
        .context("running kitti-replay")?;
    let listened = {
        let t = Instant::now();
        loop {
            if let Ok(Some(s)) = listener.try_wait() {
                break Some(s);
            }
            if t.elapsed() > Duration::from_secs(30) {
                break None;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    if listened.is_none() {
        interrupt(&mut listener, "extrinsics-listen", Duration::from_secs(2));
    }
    interrupt(&mut daemon, "calibrator-daemon", Duration::from_secs(10));
    if !replay.success() {
        bail!(
            "kitti-replay failed; see {}",
            dir.join("replay.log").display()
        );
    }
    println!(
        "sidecar-demo: done; latency report {}, every update as JSON in {}",
        dir.join("latency.json").display(),
        dir.join("extrinsics.jsonl").display()
    );
    Ok(())
}
