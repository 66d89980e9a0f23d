//! ROS 2 interop against software that is not ours: bags written by the Python `rosbags` library
//! read by `calib-eval --mcap`, our own bags (`kitti-to-bag`) read by `rosbags`, and the bridge
//! talking to Eclipse Cyclone DDS (Python) on its own ROS_DOMAIN_ID.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use calib_system_tests::procs::{Scene, eventually, json_lines, matrix};
use calib_system_tests::{built, interop_python, interop_script, kitti_drive};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("calib-ros2-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn eval(args: &[&std::ffi::OsStr], out: &Path) -> serde_json::Value {
    let o = Command::new(built("calib-eval", "bin", "calib-eval"))
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .expect("calib-eval runs");
    assert!(
        o.status.success(),
        "calib-eval {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report.json"))
        .expect("valid JSON")
}

/// Frame by frame, the estimates of two reports agree to `tol` (every element of T_cam_lidar) and
/// they have the same states.
fn assert_same_estimates(a: &serde_json::Value, b: &serde_json::Value, tol: f64) {
    let (fa, fb) = (
        a["frames"].as_array().expect("frames"),
        b["frames"].as_array().expect("frames"),
    );
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(fb) {
        assert_eq!(x["state"], y["state"], "frame {}", x["frame"]);
        let t = |v: &serde_json::Value| -> Vec<f64> {
            v["T_cam_lidar"]
                .as_array()
                .expect("T_cam_lidar")
                .iter()
                .map(|e| e.as_f64().expect("number"))
                .collect()
        };
        for (p, q) in t(x).iter().zip(t(y)) {
            assert!((p - q).abs() <= tol, "frame {}: {p} vs {q}", x["frame"]);
        }
    }
}

fn os(s: &str) -> &std::ffi::OsStr {
    s.as_ref()
}

#[test]
fn a_bag_written_by_rosbags_gives_the_kitti_folder_estimates_frame_by_frame() {
    let _serial = serial();
    let dir = scratch("rosbags");
    let bag = dir.join("bag");
    let drive = kitti_drive();
    let st = Command::new(interop_python())
        .arg(interop_script("rosbags_write_kitti.py"))
        .arg(&drive)
        .arg(&bag)
        .status()
        .expect("python runs");
    assert!(st.success(), "rosbags_write_kitti.py failed");
    let drift = ["--paper-drift", "1"].map(os);
    let mut from_bag = vec![
        os("--mcap"),
        bag.as_os_str(),
        os("--image-topic"),
        os("/camera/image_raw/compressed"),
        os("--initial-extrinsic"),
        drive.as_os_str(),
    ];
    from_bag.extend(drift);
    let mut from_folder = vec![os("--kitti-raw"), drive.as_os_str()];
    from_folder.extend(drift);
    let a = eval(&from_bag, &dir.join("bag-eval"));
    let b = eval(&from_folder, &dir.join("folder-eval"));
    assert_eq!(a["frames"].as_array().map(Vec::len), Some(36));
    // The stamps go through nanoseconds in the bag: the estimates differ in the last bits only.
    assert_same_estimates(&a, &b, 1e-9);
    // Under the paper's drift the bag run corrects as the folder run does (0.123° today).
    let mean = a["summary"]["rot_mean_deg"].as_f64().expect("rot_mean_deg");
    assert!(mean < 0.15, "mean per-axis error {mean}°");
}

#[test]
fn kitti_to_bag_writes_a_bag_rosbags_reads_and_the_evaluator_replays() {
    let _serial = serial();
    let dir = scratch("ours");
    let bag = dir.join("drive13");
    let drive = kitti_drive();
    let o = Command::new(built("calib-ros2", "bin", "kitti-to-bag"))
        .arg(&drive)
        .arg(&bag)
        .args(["--frames", "0..12", "--keep-rings", "2"])
        .output()
        .expect("kitti-to-bag runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // rosbags reads every message of it, and its clouds are the 32-ring scans.
    let check = "import sys\n\
        from rosbags.rosbag2 import Reader\n\
        from rosbags.typesys import Stores, get_typestore\n\
        ts = get_typestore(Stores.ROS2_HUMBLE)\n\
        n = {}\n\
        with Reader(sys.argv[1]) as r:\n\
        \x20   for c, t, raw in r.messages():\n\
        \x20       m = ts.deserialize_cdr(raw, c.msgtype)\n\
        \x20       n[c.topic] = n.get(c.topic, 0) + 1\n\
        \x20       if c.topic == '/lidar/points': assert 40000 < m.width < 70000, m.width\n\
        \x20       if c.topic == '/camera/image_raw': assert (m.width, m.height, m.encoding) == (1242, 375, 'rgb8')\n\
        \x20       if c.topic == '/camera/camera_info': assert m.distortion_model == 'plumb_bob' and m.p[0] > 700\n\
        print(sorted(n.items()))\n";
    let o = Command::new(interop_python())
        .args(["-c", check])
        .arg(&bag)
        .output()
        .expect("python runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        String::from_utf8_lossy(&o.stdout).trim(),
        "[('/camera/camera_info', 12), ('/camera/image_raw', 12), ('/lidar/points', 12)]"
    );
    // The evaluator on the bag, from the extrinsic file beside it, is the folder run.
    let ext = bag.join("extrinsic.json");
    let a = eval(
        &[
            os("--mcap"),
            bag.as_os_str(),
            os("--initial-extrinsic"),
            ext.as_os_str(),
            os("--axis-drift"),
            os("2"),
        ],
        &dir.join("bag-eval"),
    );
    let b = eval(
        &[
            os("--kitti-raw"),
            drive.as_os_str(),
            os("--frames"),
            os("0..12"),
            os("--keep-rings"),
            os("2"),
            os("--axis-drift"),
            os("2"),
        ],
        &dir.join("folder-eval"),
    );
    assert_same_estimates(&a, &b, 1e-9);
}

/// A ROS_DOMAIN_ID of this test alone: DDS tests of parallel runs must not hear each other.
fn domain(k: u32) -> String {
    ((std::process::id() % 110) * 2 + k + 1).to_string()
}

/// One test at a time: the DDS ones start a daemon, the bridge and a Cyclone DDS process, and an
/// evaluator beside them would take the cores their UDP samples need.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

fn cyclone(script: &str, args: &[&str], domain: &str) -> std::process::Output {
    Command::new(interop_python())
        .current_dir(interop_script(""))
        .arg(interop_script(script))
        .args(args)
        .env("ROS_DOMAIN_ID", domain)
        .output()
        .expect("python runs")
}

#[test]
fn a_late_cyclone_dds_subscriber_gets_the_extrinsic_on_tf_static() {
    let _serial = serial();
    let scene = Scene::new("tf-static");
    let dom = domain(0);
    let env = [("ROS_DOMAIN_ID", dom.as_str())];
    let mut daemon = scene.daemon("daemon.log", &kitti_drive(), &["--reset"]);
    let mut bridge = scene.spawn_from("calib-ros2", "ros2-bridge", "bridge.log", &[], &env);
    let (mut l, jsonl) = scene.listener("channel", &["--count", "1"]);
    assert_eq!(l.wait(Duration::from_secs(20)), Some(0));
    let channel = json_lines(&jsonl).into_iter().next().expect("one message");
    // Cyclone DDS joins 3 s after the bridge published.
    std::thread::sleep(Duration::from_secs(3));
    let o = cyclone("cyclone_tf_listen.py", &["5"], &dom);
    assert!(
        o.status.success(),
        "{}\nbridge log:\n{}",
        String::from_utf8_lossy(&o.stderr),
        bridge.log_text()
    );
    let tf: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON");
    assert_eq!(tf["frame_id"], "camera");
    assert_eq!(tf["child_frame_id"], "lidar");
    let q: Vec<f64> = tf["rotation_xyzw"]
        .as_array()
        .expect("quaternion")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    let t: Vec<f64> = tf["translation"]
        .as_array()
        .expect("translation")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    let r =
        nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]))
            .to_rotation_matrix();
    let m = matrix(&channel);
    for i in 0..3 {
        for j in 0..3 {
            assert!((r[(i, j)] - m[i * 4 + j]).abs() < 1e-9, "R[{i}][{j}]");
        }
        assert!((t[i] - m[i * 4 + 3]).abs() < 1e-9, "t[{i}]");
    }
    assert_eq!(tf["diagnostics"]["message"], "initial", "{tf}");
    assert_eq!(tf["diagnostics"]["values"]["miscalibrated"], "false");
    bridge.interrupt();
    daemon.interrupt();
}

#[test]
fn cyclone_dds_sensor_messages_reach_the_daemon_through_the_bridge_and_bad_ones_are_dropped() {
    let _serial = serial();
    let scene = Scene::new("dds-sensors");
    let dom = domain(1);
    let env = [("ROS_DOMAIN_ID", dom.as_str())];
    let mut daemon = scene.daemon("daemon.log", &kitti_drive(), &["--reset"]);
    let report = scene.path("bridge-latency.json");
    let mut bridge = scene.spawn_from(
        "calib-ros2",
        "ros2-bridge",
        "bridge.log",
        // Reliable, so that a sample the loaded machine loses on loopback is sent again and every
        // frame can be counted (the default, best effort, is what a driver's stream gets).
        &[
            "--reliable-sensors",
            "--latency-report",
            report.to_str().expect("utf-8"),
        ],
        &env,
    );
    let (mut listener, jsonl) = scene.listener("channel", &[]);
    let drive = kitti_drive();
    let o = cyclone(
        "cyclone_publish_kitti.py",
        &[
            drive.to_str().expect("utf-8"),
            "30",
            "10",
            "--malformed",
            "--timed",
        ],
        &dom,
    );
    assert!(
        o.status.success(),
        "{}\nbridge log:\n{}",
        String::from_utf8_lossy(&o.stderr),
        bridge.log_text()
    );
    // The daemon judged frames from Cyclone's messages, after the bad ones as well.
    let msgs = eventually(Duration::from_secs(10), "the daemon's estimates", || {
        let m = json_lines(&jsonl);
        (m.iter().filter(|m| !m["frame"].is_null()).count() >= 20).then_some(m)
    });
    assert!(
        msgs.iter()
            .any(|m| m["frame"].as_u64().is_some_and(|f| f > 25))
    );
    bridge.interrupt();
    listener.interrupt();
    daemon.interrupt();
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report).expect("bridge report")).expect("JSON");
    let c = &r["counters"];
    assert_eq!(c["clouds_published"], 30, "{r}");
    assert_eq!(c["images_published"], 30, "{r}");
    // 3 rounds of an unknown encoding, a cloud that does not fit its point_step, and no CDR.
    assert_eq!(c["malformed_dropped"], 9, "{r}");
    let log = bridge.log_text();
    for what in ["yuv422", "does not fit point_step", "undecodable CDR"] {
        assert!(log.contains(what), "bridge log lacks {what:?}:\n{log}");
    }
    assert!(
        r["dds_arrival_to_shim_publish"]["cloud"]["p99_ms"]
            .as_f64()
            .is_some()
    );
    // Nothing bad reached the daemon.
    let d: serde_json::Value =
        serde_json::from_slice(&std::fs::read(scene.path("latency.json")).expect("daemon report"))
            .expect("JSON");
    assert_eq!(d["counters"]["rejected"], 0, "{d}");
    // The clouds' per-point times came through: every scan the daemon took carried them.
    assert_eq!(
        d["counters"]["scans_timed"], d["counters"]["scans_received"],
        "{d}"
    );
}
