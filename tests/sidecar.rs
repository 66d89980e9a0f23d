//! The sidecar as separate processes over iceoryx2: replay → daemon → listener, on KITTI and on the
//! synthetic street; late joiners; persisted state.

use std::time::Duration;

use calib_core::geometry::{Delta, delta_pose};
use calib_datasets::{Drift, SyntheticWorld};
use calib_sidecar::state::{PersistedState, write as write_state};
use calib_system_tests::kitti_drive;
use calib_system_tests::procs::{Scene, difference, json_lines, matrix, write_extrinsic};

/// One sidecar test at a time: each runs three processes, and the offline comparison needs a daemon
/// that keeps up with its replay.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

fn drift_file(scene: &Scene) -> std::path::PathBuf {
    // 1° about each camera axis and 2 cm: the mount moved before the first frame.
    let d = delta_pose(&Delta::new(
        1f64.to_radians(),
        (-1f64).to_radians(),
        1f64.to_radians(),
        0.02,
        0.0,
        0.0,
    ));
    let p = scene.path("drift.json");
    std::fs::write(
        &p,
        Drift {
            events: vec![(0, d)],
        }
        .to_json(),
    )
    .expect("drift file");
    p
}

#[test]
fn kitti_replay_through_the_sidecar_gives_the_offline_estimates() {
    let _serial = serial();
    let drive = kitti_drive();
    let scene = Scene::new("kitti");
    let drift = drift_file(&scene);
    let drive_s = drive.display().to_string();
    let drift_s = drift.display().to_string();
    let loops = "2";

    let frames = [
        "--kitti-raw",
        &drive_s,
        "--drift",
        &drift_s,
        "--loops",
        loops,
    ];
    // The offline evaluator on the same frames and drift.
    let report = eval_frames(&frames, &scene.path("eval"));
    let offline = report.as_array().expect("frames");
    let total = offline.len();

    let latency = scene.path("latency.json");
    // Every frame judged, as offline (the CPU budget has its own test below).
    let full_rate = scene.path("full.toml");
    std::fs::write(&full_rate, "[daemon]\ncpu_budget = 0\n").expect("config");
    let mut daemon = scene.daemon(
        "daemon.log",
        &drive,
        &["--reset", "--config", full_rate.to_str().expect("utf-8")],
    );
    let jsonl = replay_at_4_hz(&scene, total, &frames);
    daemon.interrupt();
    assert!(
        daemon.log_text().contains("capture time went backwards"),
        "the loop seam is noticed"
    );

    let lines = json_lines(&jsonl);
    let lat: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&latency).expect("latency report"))
            .expect("JSON");
    let c = &lat["counters"];
    assert_eq!(c["rejected"], 0, "{lat}");
    // A loaded machine (another test's processes) can also leave a scan unpaired: its camera frame
    // gave way to the next in the inbox.
    let dropped = c["dropped_under_pressure"].as_u64().expect("count")
        + c["shed_late"].as_u64().expect("count")
        + c["lost_in_transport"].as_u64().expect("count")
        + c["unpaired_scans"].as_u64().expect("count");
    let processed = c["frames_processed"].as_u64().expect("count") as usize;
    assert_eq!(
        processed as u64 + dropped,
        total as u64,
        "every frame processed or counted as dropped or unpaired: {lat}"
    );
    assert!(lat["update"]["p99_ms"].as_f64().expect("p99") > 0.0);
    // The replay publishes each scan at its sweep's end, ~40 ms after its image: the daemon finds
    // the image's line segments meanwhile (after the first frame, which shows it the lead), and
    // the estimates compared below are those of that path.
    let ahead = c["images_prepared_ahead"].as_u64().expect("count") as usize;
    assert!(
        ahead * 2 >= processed,
        "{ahead} of {processed} frames: {lat}"
    );
    // …and the next frame's refinement climb beside them, which its search then takes.
    assert!(
        c["refinements_climbed_ahead"].as_u64().expect("count") > 0,
        "no search took a climb run ahead: {lat}"
    );

    // Contract keys, and frames in order.
    let mut last = None;
    let mut compared = 0;
    let mut lines_seen = 0;
    // A dropped frame changes the window, and the estimates part ways at the next update: compare up
    // to the first drop (the counters above account for every frame).
    let mut diverged = false;
    for l in &lines {
        for k in [
            "seq",
            "frame",
            "T_cam_lidar",
            "confidence",
            "state",
            "update_latency_us",
        ] {
            assert!(l.get(k).is_some(), "key {k} missing in {l}");
        }
        let Some(frame) = l["frame"].as_u64() else {
            assert_eq!(l["state"], "initial");
            continue;
        };
        // The held extrinsic, republished while no frame arrives (before the first one too, when the
        // replay starts more than the 1 s timeout after the daemon): not an estimate of a frame.
        if l["state"] == "no_input" {
            continue;
        }
        if let Some(prev) = last {
            assert!(frame > prev, "frames out of order: {prev} then {frame}");
        }
        last = Some(frame);
        lines_seen += 1;
        diverged |= l["dropped_frames"].as_u64().is_some_and(|d| d > 0);
        if diverged {
            continue;
        }
        let o = &offline[frame as usize];
        let (rot, trans) = difference(&matrix(l), &matrix(o));
        assert!(
            rot < 0.01 && trans < 0.001,
            "frame {frame}: sidecar and calib-eval differ by {rot:.4}° / {:.2} mm",
            trans * 1e3
        );
        assert_eq!(l["state"], o["state"], "frame {frame} state");
        // Measured against the truth: never worse than the uncorrected calibration.
        let err: Vec<f64> = l["rot_err_deg"]
            .as_array()
            .expect("the replay publishes the truth")
            .iter()
            .map(|x| x.as_f64().expect("number").abs())
            .collect();
        assert!(
            err.iter().all(|e| *e <= 1.0 + 0.05),
            "frame {frame}: error {err:?} beyond the 1° drift"
        );
        compared += 1;
    }
    assert_eq!(lines_seen, processed, "one JSON line per processed frame");
    assert!(
        compared >= total / 3,
        "only {compared} of {total} frames before the first drop: {lat}"
    );
    assert!(
        lines.iter().any(|l| l["state"] == "correcting"),
        "the 1° drift is detected"
    );
}

#[test]
fn the_synthetic_demo_converges_through_three_processes() {
    let _serial = serial();
    let out = std::process::Command::new(calib_system_tests::built(
        "calib-sidecar",
        "bin",
        "sidecar-demo",
    ))
    .args(["--frames", "24", "--rate", "4"])
    .output()
    .expect("sidecar-demo runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "demo failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The drift (1° about each axis and 2 cm) reaches the replay's truth at frame 5: the error there is
    // the whole drift, or, when the odometry proposal corrected the rotation on that frame (it sees
    // the LiDAR's mount turn), the 2 cm it leaves alone. At the end it is small.
    let at_drift = text
        .lines()
        .find(|l| l.contains("frame     5 "))
        .unwrap_or_else(|| panic!("no line for frame 5:\n{text}"));
    assert!(at_drift.contains("trans 2.0 cm"), "{at_drift}");
    assert!(
        at_drift.contains("-1.000 +1.000 -1.000") || at_drift.contains("correcting"),
        "{at_drift}"
    );
    let last = text
        .lines()
        .find(|l| l.contains("mean rotation error per axis over the last"))
        .unwrap_or_else(|| panic!("no summary:\n{text}"));
    let v: f64 = last
        .rsplit(':')
        .next()
        .and_then(|s| s.trim().trim_end_matches('°').parse().ok())
        .unwrap_or_else(|| panic!("unparsable summary {last}"));
    assert!(v < 0.3, "mean error at the end {v}° (from 1°):\n{text}");
}

/// The first extrinsics message a fresh listener receives.
fn first_message(scene: &Scene, name: &str) -> serde_json::Value {
    let (mut l, jsonl) = scene.listener(name, &["--count", "1"]);
    assert_eq!(l.wait(Duration::from_secs(20)), Some(0));
    json_lines(&jsonl).into_iter().next().expect("one message")
}

#[test]
fn a_late_joining_listener_gets_the_current_extrinsic_at_once() {
    let _serial = serial();
    let scene = Scene::new("late");
    let t = SyntheticWorld::new(2).t_cam_lidar;
    let initial = scene.path("initial.json");
    write_extrinsic(&initial, &t);
    let mut daemon = scene.daemon("daemon.log", &initial, &["--reset"]);
    // No producer at all: the daemon has published its starting extrinsic once, long before.
    std::thread::sleep(Duration::from_millis(1500));
    let t0 = std::time::Instant::now();
    let m = first_message(&scene, "late");
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "took {:?}",
        t0.elapsed()
    );
    let (rot, trans) = difference(&matrix(&m), &calib_core::geometry::pose_to_row_major(&t));
    assert!(rot < 1e-9 && trans < 1e-9, "{m}");
    assert_eq!(m["state"], "initial");
    daemon.interrupt();
}

#[test]
fn the_daemon_resumes_from_its_persisted_state_and_survives_a_corrupt_one() {
    let _serial = serial();
    let scene = Scene::new("state");
    let t_initial = SyntheticWorld::new(1).t_cam_lidar;
    let initial = scene.path("initial.json");
    write_extrinsic(&initial, &t_initial);
    let t_saved =
        delta_pose(&Delta::new(0.0, 0.5f64.to_radians(), 0.0, 0.01, 0.0, 0.0)) * t_initial;
    let saved = calib_core::geometry::pose_to_row_major(&t_saved);
    let state = scene.path("daemon.state");
    let persisted = PersistedState {
        t_cam_lidar: saved,
        confidence: 0.9,
        lidar_sequence: 7,
        accepted_updates: 2,
        prefix: scene.prefix.clone(),
        time_offset_s: Some(0.007),
    };
    write_state(&state, &persisted).expect("state");

    let mut daemon = scene.daemon("daemon.log", &initial, &[]);
    let m = first_message(&scene, "resume");
    assert!(
        difference(&matrix(&m), &saved).0 < 1e-9,
        "resumed from the state file: {m}"
    );
    // The JSON extrinsic states no time offset: the persisted estimate is where it resumes.
    daemon.interrupt();
    let log = daemon.log_text();
    let up = log
        .lines()
        .find(|l| l.contains("calibrator-daemon up"))
        .unwrap_or_else(|| panic!("no start line:\n{log}"));
    assert!(
        up.contains("time_offset_ms=\"7.0\"") && up.contains("estimated"),
        "resumed at another offset: {up}"
    );

    // A torn state file: fall back to --initial-extrinsic, warn, keep running.
    let bytes = std::fs::read(&state).expect("state bytes");
    std::fs::write(&state, &bytes[..bytes.len() / 2]).expect("truncate");
    let mut daemon = scene.daemon("daemon.log", &initial, &[]);
    let m = first_message(&scene, "corrupt");
    let init = calib_core::geometry::pose_to_row_major(&t_initial);
    assert!(
        difference(&matrix(&m), &init).0 < 1e-9,
        "fell back to the initial extrinsic: {m}"
    );
    daemon.interrupt();
    assert!(
        daemon.log_text().contains("persisted state unusable"),
        "{}",
        daemon.log_text()
    );

    // --reset ignores a good state file.
    write_state(&state, &persisted).expect("state");
    let mut daemon = scene.daemon("daemon.log", &initial, &["--reset"]);
    let m = first_message(&scene, "reset");
    assert!(difference(&matrix(&m), &init).0 < 1e-9, "{m}");
    daemon.interrupt();
}

/// A user's rig as the daemon first sees it: the initial extrinsic as a JSON file, which says nothing
/// about the camera's timing, and nothing drifting. The calibration must stay put (the generalisation
/// issue: within 0.25° and 2 cm). Measured: no change published over 3 loops (before the
/// translation was held along the travel where the offset is unknown: a 6.0 cm forward move; the
/// build before that, 7.2 cm and 0.21°).
#[test]
fn a_json_initial_extrinsic_with_nothing_drifting_stays_calibrated() {
    let _serial = serial();
    let drive = kitti_drive();
    let scene = Scene::new("json");
    let source = calib_datasets::FrameSource::kitti_raw(&drive).expect("KITTI drive opens");
    let calib = scene.path("calib.json");
    write_extrinsic(&calib, &source.t_calib());
    let mut daemon = scene.daemon("daemon.log", &calib, &["--reset"]);
    let total = 3 * source.len();
    let (mut listener, jsonl) =
        scene.listener("extrinsics", &["--until-frame", &(total - 1).to_string()]);
    let drive_s = drive.display().to_string();
    let mut replay = scene.spawn(
        "kitti-replay",
        "replay.log",
        // 4 Hz, as the offline comparison above: the listener waits for the last frame.
        &["--kitti-raw", &drive_s, "--loops", "3", "--rate", "4"],
    );
    replay.succeeds(Duration::from_secs(120));
    listener.succeeds(Duration::from_secs(60));
    daemon.interrupt();
    let lines = json_lines(&jsonl);
    assert!(lines.len() > total / 2, "{} messages", lines.len());
    let t_calib = calib_core::geometry::pose_to_row_major(&source.t_calib());
    for l in &lines {
        let (deg, m) = difference(&matrix(l), &t_calib);
        assert!(
            deg <= 0.25 && m <= 0.02,
            "frame {}: {deg:.3}° / {:.1} cm from the calibration ({})",
            l["frame"],
            m * 100.0,
            l["state"]
        );
    }
}

/// A rig folder through the sidecar: OpenCalib's distorted 1920×1200 camera (the camera info
/// carries its model) and unorganised PCD, looped as a vehicle at rest, the daemon started from the
/// rig file. Nothing moves until a 0.5° mount step, which the daemon takes on its frame.
#[test]
fn a_distorted_rig_folder_through_the_sidecar() {
    let _serial = serial();
    let sample = calib_system_tests::opencalib_sample();
    let s = sample.to_str().expect("utf-8 path");
    let scene = Scene::new("rig");
    let rig = calib_datasets::Rig::read(&sample).expect("OpenCalib rig");
    let step = nalgebra::Rotation3::new(nalgebra::Vector3::new(0.5f64.to_radians(), 0.0, 0.0))
        .to_homogeneous();
    let d: Vec<f64> = (0..4)
        .flat_map(|r| (0..4).map(move |c| step[(r, c)]))
        .collect();
    let drift = scene.path("drift.json");
    std::fs::write(
        &drift,
        serde_json::json!({"events": [{"frame": 10, "D": d}]}).to_string(),
    )
    .expect("drift file");
    let state = scene.path("daemon.state");
    let mut daemon = scene.spawn(
        "calibrator-daemon",
        "daemon.log",
        &[
            "--rig",
            s,
            "--reset",
            "--state",
            state.to_str().expect("utf-8 path"),
        ],
    );
    let total = 20;
    let (mut listener, jsonl) =
        scene.listener("extrinsics", &["--until-frame", &(total - 1).to_string()]);
    let mut replay = scene.spawn(
        "kitti-replay",
        "replay.log",
        &[
            "--rig",
            s,
            "--frames-dir",
            s,
            "--loops",
            "20",
            "--rate",
            "4",
            "--drift",
            drift.to_str().expect("utf-8 path"),
        ],
    );
    replay.succeeds(Duration::from_secs(120));
    listener.succeeds(Duration::from_secs(60));
    daemon.interrupt();
    assert!(
        daemon.log_text().contains("distortion_model=1"),
        "the daemon built no estimator for the OpenCV model:\n{}",
        daemon.log_text()
    );
    let lines = json_lines(&jsonl);
    let calib = calib_core::geometry::pose_to_row_major(&rig.t_cam_lidar);
    let moved = calib_core::geometry::pose_to_row_major(
        &(calib_core::geometry::pose_from_matrix(&step).expect("rigid") * rig.t_cam_lidar),
    );
    let mut after = 0;
    for l in &lines {
        // The first message (no frame yet) is the rig's extrinsic.
        let frame = l["frame"].as_u64().unwrap_or(0);
        let truth = if frame >= 10 { &moved } else { &calib };
        let (deg, m) = difference(&matrix(l), truth);
        assert!(
            deg < 0.3 && m < 0.02,
            "frame {frame}: {deg:.3}° / {:.1} cm off",
            m * 100.0
        );
        after += usize::from(frame >= 10);
    }
    assert!(after > 0, "no message after the step: {lines:?}");
}

#[test]
fn on_a_cpu_budget_frames_are_skipped_while_calibrated_and_a_mount_step_is_taken_on_its_frame() {
    let _serial = serial();
    let drive = kitti_drive();
    let scene = Scene::new("budget");
    // Calibrated, then the mount turns 0.5° at frame 100 (4 loops: 144 frames).
    let step = delta_pose(&Delta::new(
        0.2f64.to_radians(),
        0.45f64.to_radians(),
        -0.1f64.to_radians(),
        0.0,
        0.0,
        0.0,
    ));
    let drift = scene.path("step.json");
    std::fs::write(
        &drift,
        Drift {
            events: vec![(100, step)],
        }
        .to_json(),
    )
    .expect("drift file");
    let latency = scene.path("latency.json");
    // The default budget, 0.15 of a core.
    let mut daemon = scene.daemon("daemon.log", &drive, &["--reset"]);
    let (mut listener, jsonl) = scene.listener("extrinsics", &["--until-frame", "143"]);
    let mut replay = scene.spawn(
        "kitti-replay",
        "replay.log",
        &[
            "--kitti-raw",
            drive.to_str().expect("utf-8"),
            "--drift",
            drift.to_str().expect("utf-8"),
            "--loops",
            "4",
            "--rate",
            "10",
        ],
    );
    replay.succeeds(Duration::from_secs(120));
    listener.succeeds(Duration::from_secs(60));
    daemon.interrupt();
    let lat: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&latency).expect("latency report"))
            .expect("JSON");
    let c = &lat["counters"];
    let n = |k: &str| c[k].as_u64().expect("counter");
    // Most frames of a calibrated rig get the LiDAR stage only, most of those the odometry alone.
    assert!(n("frames_lidar_only") > 72, "{lat}");
    assert!(
        n("frames_odometry_only") > n("frames_lidar_only") / 2,
        "{lat}"
    );
    assert!(
        lat["cpu"]["steady_frames"].as_u64().is_some_and(|f| f > 0),
        "{lat}"
    );
    // The step is taken on its own frame, as at full rate: the odometry saw it.
    let lines = json_lines(&jsonl);
    let at = |f: u64| {
        lines
            .iter()
            .find(|l| l["frame"].as_u64() == Some(f))
            .unwrap_or_else(|| panic!("no estimate for frame {f}"))
    };
    assert_eq!(at(99)["miscalibrated"], false);
    assert_eq!(at(100)["miscalibrated"], true, "{}", at(100));
    let err = |l: &serde_json::Value| {
        l["rot_err_deg"]
            .as_array()
            .expect("per-axis error")
            .iter()
            .map(|v| v.as_f64().expect("number").abs())
            .fold(0.0, f64::max)
    };
    assert!(err(at(99)) < 0.05, "{}", at(99));
    assert!(
        err(at(100)) < 0.1,
        "the step corrected on its frame: {}",
        at(100)
    );
}

/// `extrinsics-listen` until frame `total − 1`, and `kitti-replay` with `args` at 4 Hz: slow enough
/// that the 2-core machine drops no frame (one sidecar test at a time), so every estimate can be
/// compared. Both run to their end; the listener's JSON lines.
fn replay_at_4_hz(scene: &Scene, total: usize, args: &[&str]) -> std::path::PathBuf {
    let (mut listener, jsonl) =
        scene.listener("extrinsics", &["--until-frame", &(total - 1).to_string()]);
    let mut args = args.to_vec();
    args.extend(["--rate", "4"]);
    let mut replay = scene.spawn("kitti-replay", "replay.log", &args);
    replay.succeeds(Duration::from_secs(120));
    listener.succeeds(Duration::from_secs(60));
    jsonl
}

/// `calib-eval` with `args`, writing into `out`; the report's frames.
fn eval_frames(args: &[&str], out: &std::path::Path) -> serde_json::Value {
    let status =
        std::process::Command::new(calib_system_tests::built("calib-eval", "bin", "calib-eval"))
            .args(args)
            .arg("--out")
            .arg(out)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .expect("calib-eval runs");
    assert!(status.success());
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report"))
            .expect("report JSON");
    report["frames"].clone()
}

/// Per-point times through the sidecar: KITTI frames 0–35 as shuffled PCDs with a `time` field,
/// replayed into a daemon whose configuration has the sweep the wrong way round. The daemon's
/// estimates are the offline ones with the same times, frame by frame; without the times the
/// offline estimates part from those by far more than the comparison allows.
#[test]
fn per_point_times_reach_the_daemon_and_deskew_its_scans() {
    let _serial = serial();
    let scene = Scene::new("timed");
    let folder = scene.path("frames");
    let rig = calib_system_tests::write_frames_dir(
        &kitti_drive(),
        &folder,
        0..36,
        calib_system_tests::ScanFiles::TimedShuffledPcd,
    );
    let (rig_s, folder_s) = (
        rig.to_str().expect("utf-8 path"),
        folder.to_str().expect("utf-8 path"),
    );
    let drift = drift_file(&scene);
    let drift_s = drift.to_str().expect("utf-8 path");
    let wrong_sweep = |folder: &str, out: &str| {
        eval_frames(
            &[
                "--rig",
                rig_s,
                "--frames-dir",
                folder,
                "--set",
                "sweep_clockwise=0",
                "--drift",
                drift_s,
            ],
            &scene.path(out),
        )
    };
    let offline = wrong_sweep(folder_s, "timed-eval");
    let untimed_dir = scene.path("untimed");
    calib_system_tests::write_frames_dir(
        &kitti_drive(),
        &untimed_dir,
        0..36,
        calib_system_tests::ScanFiles::ShuffledPcd,
    );
    let untimed = wrong_sweep(untimed_dir.to_str().expect("utf-8 path"), "untimed-eval");
    let offline = offline.as_array().expect("frames");
    let apart = offline
        .iter()
        .zip(untimed.as_array().expect("frames"))
        .map(|(a, b)| difference(&matrix(a), &matrix(b)).0)
        .fold(0.0, f64::max);
    assert!(
        apart > 0.1,
        "times or not, offline estimates within {apart}°"
    );

    let config = scene.path("wrong-sweep.toml");
    std::fs::write(
        &config,
        "[daemon]\ncpu_budget = 0\n[estimator]\nsweep_clockwise = 0\n",
    )
    .expect("config");
    let mut daemon = scene.spawn(
        "calibrator-daemon",
        "daemon.log",
        &[
            "--rig",
            rig_s,
            "--reset",
            "--config",
            config.to_str().expect("utf-8 path"),
            "--state",
            scene.path("daemon.state").to_str().expect("utf-8 path"),
            "--latency-report",
            scene.path("latency.json").to_str().expect("utf-8 path"),
        ],
    );
    let total = offline.len();
    let jsonl = replay_at_4_hz(
        &scene,
        total,
        &["--rig", rig_s, "--frames-dir", folder_s, "--drift", drift_s],
    );
    daemon.interrupt();
    let report: serde_json::Value = serde_json::from_slice(
        &std::fs::read(scene.path("latency.json")).expect("the daemon's report"),
    )
    .expect("JSON");
    let c = &report["counters"];
    assert_eq!(c["scans_timed"], c["scans_received"], "{report}");
    assert!(c["scans_received"].as_u64().is_some_and(|n| n > 0));
    let mut compared = 0;
    for l in &json_lines(&jsonl) {
        let Some(frame) = l["frame"].as_u64() else {
            continue;
        };
        // Up to the first drop, as the KITTI comparison above.
        if l["state"] == "no_input" {
            continue;
        }
        if l["dropped_frames"].as_u64().is_some_and(|d| d > 0) {
            break;
        }
        let (rot, _) = difference(&matrix(l), &matrix(&offline[frame as usize]));
        assert!(
            rot < 0.01,
            "frame {frame}: the daemon and calib-eval differ by {rot:.4}°"
        );
        compared += 1;
    }
    eprintln!(
        "{compared} of {total} frames as calib-eval's; without times up to {apart:.3}° apart"
    );
    assert!(
        compared >= total / 3,
        "only {compared} of {total} frames compared"
    );
}
