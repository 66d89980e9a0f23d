//! Reliability of the sidecar as real processes: bad input over IPC, SIGKILL of the daemon and of the
//! producer, a schema mismatch, a stuck subscriber, a CPU hog.

use std::time::Duration;

use calib_datasets::{Drift, SyntheticWorld};
use calib_ipc::extrinsics::ExtrinsicsSubscriber;
use calib_ipc::producer::{ProducerConfig, SensorProducer};
use calib_ipc::services::Opener;
use calib_ipc::{Prefix, now_ns};
use calib_msgs::{
    CameraFrameHeader, LidarScanHeader, PIXEL_GRAY8, PIXEL_RGB8, POINTS_XYZI_F32, SCHEMA_VERSION,
    TIMES_NONE,
};
use calib_sidecar::state::read as read_state;
use calib_system_tests::kitti_drive;
use calib_system_tests::procs::{
    Scene, difference, eventually, json_lines, matrix, write_extrinsic,
};

/// These tests run one at a time: the CPU-hog test would otherwise starve the others' daemons, and
/// frames dropped under that pressure would change what they can assert.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

fn counters(path: &std::path::Path) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("latency report"))
            .expect("JSON");
    v["counters"].clone()
}

fn synthetic_daemon(scene: &Scene, seed: u64, extra: &[&str]) -> calib_system_tests::procs::Proc {
    let initial = scene.path("initial.json");
    write_extrinsic(&initial, &SyntheticWorld::new(seed).t_cam_lidar);
    scene.daemon("daemon.log", &initial, extra)
}

/// A daemon on the KITTI drive (`--reset`) that sheds frames past `deadline_ms`.
fn shedding_daemon(
    scene: &Scene,
    drive: &std::path::Path,
    deadline_ms: u32,
) -> calib_system_tests::procs::Proc {
    let toml = scene.path("daemon.toml");
    std::fs::write(
        &toml,
        // At full rate: shedding is what these tests watch, not the CPU budget's skipped frames.
        format!("[daemon]\nupdate_deadline_ms = {deadline_ms}\ncpu_budget = 0\n"),
    )
    .expect("write");
    scene.daemon(
        "daemon.log",
        drive,
        &["--reset", "--config", toml.to_str().expect("utf-8")],
    )
}

#[test]
fn bad_frames_over_ipc_are_dropped_counted_and_named_and_the_daemon_keeps_going() {
    let _serial = serial();
    let scene = Scene::new("badinput");
    let mut daemon = synthetic_daemon(&scene, 1, &["--reset"]);
    let (mut listener, jsonl) = scene.listener("ext", &["--idle-exit", "4"]);

    // This test process is the producer: it publishes what a broken driver might.
    let prefix = Prefix::new(&scene.prefix).expect("prefix");
    let setup = calib_ipc::setup::node(&prefix, "bad-producer").expect("node");
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let world = SyntheticWorld::new(1);
    let k = world.intrinsics;
    let mut p = SensorProducer::new(
        &opener,
        ProducerConfig {
            sensor_id: 9,
            max_image_bytes: (k.width * k.height * 3) as usize,
            max_scan_points: 200_000,
            scan_times: false,
        },
    )
    .expect("producer");
    // A fusion process that subscribed and then hung: it never reads.
    let _stuck = ExtrinsicsSubscriber::new(&opener).expect("stuck subscriber");
    p.publish_camera_info(calib_sidecar::camera_info::camera_info(
        &calib_core::Camera::pinhole(k),
    ))
    .expect("camera info");
    eventually(Duration::from_secs(10), "the daemon subscribes", || {
        (p.subscribers() == (1, 1)).then_some(())
    });

    // Sequence numbers of their own, as a second, broken driver would use.
    let scan = |seq: u64, count: u32| LidarScanHeader {
        schema_version: SCHEMA_VERSION,
        sensor_id: 9,
        sequence: 100 + seq,
        capture_stamp_ns: 1_000_000_000 + seq * 100_000_000,
        publish_stamp_ns: now_ns(),
        point_count: count,
        point_stride: 16,
        point_layout: POINTS_XYZI_F32,
        time_layout: TIMES_NONE,
    };
    let cam = |seq: u64, w: u32, h: u32, stride: u32| CameraFrameHeader {
        schema_version: SCHEMA_VERSION,
        sensor_id: 9,
        sequence: seq,
        capture_stamp_ns: 1_000_000_000 + seq * 100_000_000,
        publish_stamp_ns: now_ns(),
        width: w,
        height: h,
        stride,
        pixel_format: PIXEL_RGB8,
    };
    let pts = vec![[5.0f32, 1.0, 0.5, 0.3]; 100];
    let pause = || std::thread::sleep(Duration::from_millis(150));
    // 1. Header point count larger than the payload.
    p.publish_raw_scan(scan(0, 150), &pts).expect("send");
    pause();
    // 2. A NaN coordinate.
    let mut nan = pts.clone();
    nan[42][1] = f32::NAN;
    p.publish_raw_scan(scan(1, 100), &nan).expect("send");
    pause();
    // 3. An empty scan.
    p.publish_raw_scan(scan(2, 0), &[]).expect("send");
    pause();
    // 4. A stride the payload cannot hold.
    p.publish_raw_image(
        cam(0, k.width, k.height, k.width * 3 + 64),
        &vec![0; (k.width * k.height * 3) as usize],
    )
    .expect("send");
    pause();
    // 5. An image whose size differs from the camera info.
    p.publish_raw_image(cam(1, 64, 48, 64 * 3), &vec![0; 64 * 48 * 3])
        .expect("send");
    pause();
    // 6. Another schema version in the header.
    let mut h = scan(3, 100);
    h.schema_version = SCHEMA_VERSION + 7;
    p.publish_raw_scan(h, &pts).expect("send");
    pause();
    // 7. A duplicate sequence number.
    p.publish_raw_scan(scan(3, 100), &pts).expect("send");
    pause();
    p.publish_raw_scan(scan(3, 100), &pts).expect("send");
    pause();
    let bad = 8u64;

    // Then good frames: three of the synthetic street, and one featureless (a blank image).
    for j in 0..3u64 {
        let f = world.frame(j as usize);
        let stamp = 2_000_000_000 + j * 100_000_000;
        p.publish_image_with(k.width, k.height, PIXEL_RGB8, stamp, |b| {
            b.copy_from_slice(&f.image.data);
            Ok(())
        })
        .expect("image");
        p.publish_scan_with(f.scan.len(), stamp, |i| f.scan[i])
            .expect("scan");
        std::thread::sleep(Duration::from_millis(600));
    }
    let f = world.frame(3);
    let stamp = 2_300_000_000;
    p.publish_image_with(k.width, k.height, PIXEL_GRAY8, stamp, |b| {
        b.fill(128);
        Ok(())
    })
    .expect("blank image");
    p.publish_scan_with(f.scan.len(), stamp, |i| f.scan[i])
        .expect("scan");
    std::thread::sleep(Duration::from_millis(800));
    // A gap in the scan sequence (5 scans lost before the daemon saw them): counted, the frame used.
    let f = world.frame(4);
    let stamp = 2_400_000_000;
    p.publish_image_with(k.width, k.height, PIXEL_RGB8, stamp, |b| {
        b.copy_from_slice(&f.image.data);
        Ok(())
    })
    .expect("image");
    let mut h = scan(0, f.scan.len() as u32);
    h.sequence = 9;
    h.capture_stamp_ns = stamp;
    p.publish_raw_scan(h, &f.scan).expect("scan");
    std::thread::sleep(Duration::from_millis(800));

    assert_eq!(listener.wait(Duration::from_secs(30)), Some(0));
    daemon.interrupt();
    let log = daemon.log_text();
    let schema = format!(
        "schema version {}, expected {SCHEMA_VERSION}",
        SCHEMA_VERSION + 7
    );
    for needle in [
        "header says 150 points, the payload holds 100",
        "point 42 has a non-finite coordinate",
        "scan has no points",
        "does not fit a payload",
        "camera info says",
        schema.as_str(),
        "duplicate LiDAR scan dropped",
    ] {
        assert!(log.contains(needle), "daemon log lacks {needle:?}:\n{log}");
    }
    let c = counters(&scene.path("latency.json"));
    assert_eq!(c["rejected"].as_u64(), Some(bad), "{c}");
    assert_eq!(c["frames_processed"].as_u64(), Some(5), "{c}");
    assert_eq!(c["lost_in_transport"].as_u64(), Some(5), "{c}");
    let lines = json_lines(&jsonl);
    let states: Vec<&str> = lines.iter().filter_map(|l| l["state"].as_str()).collect();
    let blank = lines
        .iter()
        .find(|l| l["frame"].as_u64() == Some(3) && l["state"] != "no_input")
        .expect("the blank frame was processed");
    assert_eq!(
        blank["state"], "featureless",
        "a blank image says why: {states:?}"
    );
    assert!(
        lines.iter().any(|l| l["frame"].as_u64() == Some(9)),
        "the frame after the gap is used"
    );
    // Once the producer goes quiet, the state says that too.
    assert_eq!(states.last(), Some(&"no_input"), "{states:?}");
    // The featureless frame changes nothing (bad frames never reach the estimator: `rejected`).
    let at = lines
        .iter()
        .position(|l| std::ptr::eq(l, blank))
        .expect("blank line");
    assert!(
        at == 0 || lines[at]["accepted_updates"] == lines[at - 1]["accepted_updates"],
        "no update from featureless input: {states:?}"
    );
}

#[test]
fn a_daemon_killed_mid_run_restarts_from_its_last_accepted_extrinsic() {
    let _serial = serial();
    let scene = Scene::new("killdaemon");
    let seed = 3;
    let drift = scene.path("drift.json");
    std::fs::write(
        &drift,
        Drift::paper_protocol(5, 60, 1.0, 0.0, 0.0, 1000).to_json(),
    )
    .expect("drift");
    let mut daemon = synthetic_daemon(&scene, seed, &["--reset"]);
    let mut replay = scene.spawn(
        "kitti-replay",
        "replay.log",
        &[
            "--synthetic",
            &seed.to_string(),
            "--frames",
            "60",
            "--rate",
            "4",
            "--drift",
            drift.to_str().expect("utf-8"),
        ],
    );
    let state_path = scene.path("daemon.state");
    eventually(
        Duration::from_secs(60),
        "an accepted update persisted",
        || read_state(&state_path).ok(),
    );
    daemon.crash();
    // Nothing writes the state while no daemon runs: this is what the restart must resume from.
    let resumed = read_state(&state_path).expect("state valid after the crash");
    // Restart without --reset: it must come back with the persisted extrinsic, while the replay runs on.
    let mut daemon = synthetic_daemon(&scene, seed, &[]);
    let (mut listener, jsonl) = scene.listener("after", &["--until-frame", "40"]);
    assert_eq!(
        listener.wait(Duration::from_secs(60)),
        Some(0),
        "{}",
        daemon.log_text()
    );
    let lines = json_lines(&jsonl);
    // It counts on from the persisted updates, and until it accepts a new one it publishes the
    // persisted extrinsic (it may have accepted one before the listener's first line).
    let n = resumed.accepted_updates;
    assert!(
        lines
            .iter()
            .all(|l| l["accepted_updates"].as_u64().is_some_and(|a| a >= n)),
        "the restart counts from the {n} persisted updates: {:?}",
        lines.first()
    );
    for l in lines.iter().filter(|l| l["accepted_updates"] == n) {
        let d = difference(&matrix(l), &resumed.t_cam_lidar).0;
        assert!(
            d < 1e-9,
            "restart resumed from the persisted extrinsic: {l}"
        );
    }
    assert!(
        lines
            .iter()
            .any(|l| l["frame"].as_u64().is_some_and(|f| f >= 40)),
        "the restarted daemon reconnected to the running producer"
    );
    let log = daemon.log_text();
    // A log written to a file carries no terminal colour codes.
    assert!(
        !log.contains('\u{1b}'),
        "ANSI escapes in the log file:\n{log}"
    );
    let resumed_line = log
        .lines()
        .find(|l| l.contains("resuming from persisted state"))
        .unwrap_or_else(|| panic!("{log}"));
    assert!(
        resumed_line.contains(&format!("accepted_updates={n}")),
        "{resumed_line}"
    );
    assert!(
        log.contains("removed resources of crashed processes"),
        "stale resources cleaned: {log}"
    );
    // Measured against the truth, the resumed estimate is no worse than the 1° drift it corrects.
    let worst = lines
        .iter()
        .filter_map(|l| l["rot_err_deg"].as_array().cloned())
        .flat_map(|a| a.into_iter().map(|x| x.as_f64().unwrap_or(9.0).abs()))
        .fold(0.0f64, f64::max);
    assert!(worst <= 1.05, "worst per-axis error after restart {worst}°");
    replay.wait(Duration::from_secs(60));
    daemon.interrupt();
}

#[test]
fn a_producer_killed_mid_run_leaves_the_extrinsic_held_and_a_new_one_is_picked_up() {
    let _serial = serial();
    let scene = Scene::new("killproducer");
    let mut daemon = synthetic_daemon(&scene, 2, &["--reset"]);
    let (mut listener, jsonl) = scene.listener("ext", &["--idle-exit", "6"]);
    let args = ["--synthetic", "2", "--frames", "40", "--rate", "4"];
    let mut replay = scene.spawn("kitti-replay", "replay1.log", &args);
    eventually(Duration::from_secs(60), "frames flow", || {
        json_lines(&jsonl)
            .iter()
            .any(|l| l["frame"].as_u64().is_some_and(|f| f >= 4))
            .then_some(())
    });
    replay.crash();
    // The daemon also says `no_input` before the first frame; the one that counts follows frames.
    let after_frames = |lines: &[serde_json::Value]| -> Option<usize> {
        let first_frame = lines
            .iter()
            .position(|l| l["frame"].as_u64().is_some_and(|f| f >= 4))?;
        lines[first_frame..]
            .iter()
            .position(|l| l["state"] == "no_input")
            .map(|k| first_frame + k)
    };
    let held = eventually(Duration::from_secs(10), "state no_input", || {
        let lines = json_lines(&jsonl);
        after_frames(&lines).map(|i| lines[i].clone())
    });
    // A new producer (its sequence numbers start again at 0) is picked up.
    let mut replay = scene.spawn("kitti-replay", "replay2.log", &args[..4]);
    eventually(Duration::from_secs(60), "frames after the restart", || {
        let lines = json_lines(&jsonl);
        let i = after_frames(&lines)?;
        lines[i..]
            .iter()
            .any(|l| l["state"] != "no_input")
            .then_some(())
    });
    replay.wait(Duration::from_secs(60));
    listener.wait(Duration::from_secs(30));
    daemon.interrupt();
    let before = json_lines(&jsonl);
    let i = after_frames(&before).expect("no_input after frames");
    assert!(
        difference(&matrix(&before[i - 1]), &matrix(&held)).0 < 1e-12,
        "the extrinsic is held while the producer is gone"
    );
    let log = daemon.log_text();
    assert!(log.contains("no sensor input"), "{log}");
    assert!(log.contains("sequence went backwards"), "{log}");
}

#[test]
fn a_schema_mismatch_refuses_to_connect_and_names_both_versions() {
    let _serial = serial();
    let scene = Scene::new("schema");
    let prefix = Prefix::new(&scene.prefix).expect("prefix");
    let setup = calib_ipc::setup::node(&prefix, "old-build").expect("node");
    let mut opener = Opener::new(&setup.node, &setup.config, &prefix);
    opener.schema_version = 999;
    let _svc = opener.camera_frames().expect("an old build's service");
    let mut daemon = synthetic_daemon(&scene, 1, &["--reset"]);
    let code = daemon.wait(Duration::from_secs(20));
    assert_eq!(code, Some(1));
    let log = daemon.log_text();
    assert!(
        log.contains("schema version 999")
            && log.contains(&format!("schema version {SCHEMA_VERSION}")),
        "{log}"
    );
}

#[test]
fn under_a_cpu_hog_frames_are_dropped_and_counted_and_nothing_deadlocks() {
    let _serial = serial();
    let drive = kitti_drive();
    let scene = Scene::new("hog");
    let latency = scene.path("latency.json");
    // Shedding on, so that it runs under a real load too.
    let mut daemon = shedding_daemon(&scene, &drive, 100);
    // Both cores busy beside the daemon.
    let hogs: Vec<_> = (0..2)
        .map(|_| {
            calib_system_tests::procs::KillOnDrop(
                std::process::Command::new("sh")
                    .args(["-c", "while :; do :; done"])
                    .spawn()
                    .expect("hog"),
            )
        })
        .collect();
    let mut replay = scene.spawn(
        "kitti-replay",
        "replay.log",
        &[
            "--kitti-raw",
            drive.to_str().expect("utf-8"),
            "--rate",
            "20",
        ],
    );
    assert_eq!(replay.wait(Duration::from_secs(120)), Some(0));
    std::thread::sleep(Duration::from_secs(2));
    drop(hogs);
    daemon.interrupt();
    let c = counters(&latency);
    let frames = calib_datasets::RawDrive::open(&drive)
        .expect("drive")
        .frames
        .len() as u64;
    let n = |k: &str| c[k].as_u64().unwrap_or(0);
    assert_eq!(n("scans_received") + n("lost_in_transport"), frames, "{c}");
    assert_eq!(
        n("frames_processed")
            + n("frames_lidar_only")
            + n("dropped_under_pressure")
            + n("shed_late")
            + n("unpaired_scans")
            + n("rejected"),
        n("scans_received"),
        "every received scan is processed or counted: {c}"
    );
    assert!(n("frames_processed") > 0, "{c}");
    // Shedding never skips two frames in a row.
    assert!(
        n("shed_late") <= n("frames_processed") + n("rejected") + 1,
        "{c}"
    );
}

#[test]
fn with_a_deadline_no_frame_can_meet_every_other_frame_is_shed_and_estimates_still_come() {
    let _serial = serial();
    let drive = kitti_drive();
    let scene = Scene::new("shed");
    let latency = scene.path("latency.json");
    let mut daemon = shedding_daemon(&scene, &drive, 1);
    let (mut listener, jsonl) = scene.listener("ext", &["--idle-exit", "3"]);
    // Scans with their images: each frame waits for its scan whole, where shedding decides (a scan
    // that comes after its image has been worked on is taken up the moment it comes, not shed).
    // 4 Hz: slow enough that nothing is dropped under pressure.
    let mut replay = scene.spawn(
        "kitti-replay",
        "replay.log",
        &[
            "--kitti-raw",
            drive.to_str().expect("utf-8"),
            "--rate",
            "4",
            "--scan-lag",
            "0",
        ],
    );
    replay.succeeds(Duration::from_secs(60));
    listener.succeeds(Duration::from_secs(60));
    daemon.interrupt();
    let c = counters(&latency);
    let n = |k: &str| c[k].as_u64().expect("counter");
    assert_eq!(
        n("dropped_under_pressure") + n("lost_in_transport"),
        0,
        "{c}"
    );
    assert_eq!(n("rejected") + n("unpaired_scans"), 0, "{c}");
    // The first frame has nothing to predict from and is processed; from then on, shed and
    // processed alternate.
    let (processed, shed) = (n("frames_processed"), n("shed_late"));
    assert_eq!(processed + shed, n("scans_received"), "{c}");
    assert!(processed == shed || processed == shed + 1, "{c}");
    assert!(shed >= 10, "{c}");
    // Every processed frame published its estimate, never two frames in a row went without one,
    // and the messages count the shed frames.
    let lines = json_lines(&jsonl);
    let mut frames: Vec<u64> = lines.iter().filter_map(|l| l["frame"].as_u64()).collect();
    frames.dedup();
    assert_eq!(frames.len() as u64, processed, "{frames:?}");
    assert!(
        frames
            .windows(2)
            .all(|w| w[1] == w[0] + 1 || w[1] == w[0] + 2),
        "{frames:?}"
    );
    let last = lines.last().expect("a message");
    assert_eq!(last["dropped_frames"].as_u64(), Some(shed), "{last}");
}

#[test]
fn bad_start_inputs_make_the_daemon_refuse_to_start_naming_file_and_line() {
    let _serial = serial();
    let scene = Scene::new("badstart");
    let cases: [(&str, &str, &[&str]); 4] = [
        (
            "truncated.json",
            "{\n\"T_cam_lidar\": [1, 0,\n",
            &["truncated.json:3"],
        ),
        (
            "scaled.json",
            r#"{"T_cam_lidar": [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}"#,
            &["scaled.json", "rigid"],
        ),
        (
            "nan.json",
            r#"{"T_cam_lidar": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,"x"]}"#,
            &["nan.json:1"],
        ),
        ("absent.json", "", &["absent.json"]),
    ];
    for (name, text, needles) in cases {
        let p = scene.path(name);
        if !text.is_empty() {
            std::fs::write(&p, text).expect("write");
        }
        let mut d = scene.daemon(&format!("{name}.log"), &p, &["--reset"]);
        assert_eq!(d.wait(Duration::from_secs(20)), Some(1), "{name}");
        let log = d.log_text();
        for n in needles {
            assert!(log.contains(n), "{name}: {n:?} missing in {log}");
        }
        assert!(!log.contains("panicked"), "{log}");
    }
    let toml = scene.path("daemon.toml");
    std::fs::write(
        &toml,
        "[daemon]\npair_tolerance_ms = 20\n\n[estimator]\ngate_zz = 3\n",
    )
    .expect("write");
    let initial = scene.path("ok.json");
    write_extrinsic(&initial, &SyntheticWorld::new(1).t_cam_lidar);
    let mut d = scene.daemon(
        "toml.log",
        &initial,
        &["--config", toml.to_str().expect("utf-8")],
    );
    assert_eq!(d.wait(Duration::from_secs(20)), Some(1));
    let log = d.log_text();
    assert!(
        log.contains("daemon.toml") && log.contains("gate_zz"),
        "{log}"
    );
}
