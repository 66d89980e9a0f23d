//! `calib-eval` as a real process: the report contract; and bad input refused with the file named, by
//! `calib-eval` and by `kitti-replay` alike.

use std::path::{Path, PathBuf};
use std::process::Command;

use calib_system_tests::{built, write_synthetic_drive};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("calib-eval-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// `OUT_DIR/report.json` as JSON.
fn read_report(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report.json"))
        .expect("valid JSON")
}

fn eval(args: &[&str]) -> std::process::Output {
    Command::new(built("calib-eval", "bin", "calib-eval"))
        .args(args)
        .output()
        .expect("calib-eval runs")
}

#[test]
fn synthetic_run_writes_the_report_contract_and_plots() {
    let out_dir = scratch("synthetic");
    let out = out_dir.to_str().expect("utf-8 path");
    let o = eval(&[
        "--synthetic",
        "1",
        "--paper-drift",
        "3",
        "--frames",
        "12",
        "--skip",
        "0",
        "--out",
        out,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = read_report(&out_dir);
    let frames = report["frames"].as_array().expect("frames array");
    assert_eq!(frames.len(), 12);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f["frame"].as_u64(), Some(k as u64));
        assert!(
            f["source"]
                .as_str()
                .is_some_and(|s| s.starts_with("synthetic-"))
        );
        assert_eq!(f["T_cam_lidar"].as_array().map(Vec::len), Some(16));
        assert!(
            f["confidence"]
                .as_f64()
                .is_some_and(|c| (0.0..=1.0).contains(&c))
        );
        assert!(
            ["monitoring", "correcting", "converged", "featureless"]
                .contains(&f["state"].as_str().unwrap_or(""))
        );
        assert!(f["update_ms"].as_f64().is_some_and(|t| t > 0.0));
        // A published correction is a verdict that the extrinsic it replaced was wrong.
        let miscalibrated = f["miscalibrated"]
            .as_bool()
            .expect("a verdict on every frame");
        assert!(miscalibrated || f["update"].is_null(), "frame {k}: {f}");
        assert_eq!(
            f["state"].as_str() == Some("correcting"),
            miscalibrated,
            "frame {k}: the state follows the verdict"
        );
    }
    assert!(report["summary"]["rot_mean_deg"].is_number());
    assert_update_sources_add_up(frames, &report["summary"]);
    let drift: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("drift.json")).expect("drift.json"))
            .expect("valid drift JSON");
    assert_events_add_up(frames, &report["summary"], &drift);
    for png in ["error.png", "overlay_0000.png", "overlay_0011.png"] {
        let bytes = std::fs::read(out_dir.join(png)).unwrap_or_else(|_| panic!("{png} missing"));
        assert_eq!(&bytes[..4], b"\x89PNG", "{png} is not a PNG");
    }
    assert!(out_dir.join("drift.json").is_file());
    assert!(String::from_utf8_lossy(&o.stdout).contains("rotation mean, per axis"));
}

/// Every change names the test that published it and what it replaced, a held frame names neither,
/// and the summary's per-source counts and means are those of the frames (all counted: `--skip 0`).
fn assert_update_sources_add_up(frames: &[serde_json::Value], summary: &serde_json::Value) {
    let names = ["window", "newest-frame", "odometry-jump", "refinement"];
    let mut expect = std::collections::BTreeMap::<&str, (u64, u64, f64, f64)>::new();
    for f in frames {
        let updated = f["updated"].as_bool().expect("updated flag");
        if !updated {
            assert!(
                f["update"].is_null() && f["replaced_rot_err_mean_deg"].is_null(),
                "{f}"
            );
            continue;
        }
        let src = f["update"].as_str().expect("a change names its source");
        assert!(names.contains(&src), "unknown source {src}");
        let replaced = f["replaced_rot_err_mean_deg"]
            .as_f64()
            .expect("replaced error");
        let e: Vec<f64> = f["rot_err_deg"]
            .as_array()
            .expect("rot_err_deg")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect();
        let new = e.iter().map(|v| v.abs()).sum::<f64>() / 3.0;
        let s = expect.entry(src).or_default();
        s.0 += 1;
        s.1 += u64::from(new > replaced);
        s.2 += replaced;
        s.3 += new;
    }
    assert!(
        !expect.is_empty(),
        "the drifted start must be corrected in twelve frames"
    );
    let by = summary["updates_by_source"]
        .as_object()
        .expect("updates_by_source");
    assert_eq!(by.len(), expect.len(), "{by:?}");
    for (src, (n, worse, replaced, new)) in expect {
        let s = &by[src];
        assert_eq!(s["count"].as_u64(), Some(n), "{src}");
        assert_eq!(s["worse"].as_u64(), Some(worse), "{src}");
        let close = |key: &str, v: f64| (s[key].as_f64().expect(key) - v / n as f64).abs() < 1e-9;
        assert!(
            close("replaced_rot_mean_deg", replaced) && close("new_rot_mean_deg", new),
            "{src}: {s}"
        );
    }
}

/// The summary's drift events are drift.json's, each with the first change at or after it (from
/// the frames' `updated` flags) and its frames' mean error.
fn assert_events_add_up(
    frames: &[serde_json::Value],
    summary: &serde_json::Value,
    drift: &serde_json::Value,
) {
    let starts: Vec<u64> = drift["events"]
        .as_array()
        .expect("drift events")
        .iter()
        .map(|e| e["frame"].as_u64().expect("event frame"))
        .filter(|&f| (f as usize) < frames.len())
        .collect();
    let events = summary["events"].as_array().expect("summary events");
    assert_eq!(events.len(), starts.len(), "{events:?}");
    let mut grouped = 0;
    for (i, (e, &start)) in events.iter().zip(&starts).enumerate() {
        assert_eq!(e["frame"].as_u64(), Some(start));
        let end = starts.get(i + 1).map_or(frames.len(), |&f| f as usize);
        let span = &frames[start as usize..end];
        let first = span
            .iter()
            .position(|f| f["updated"].as_bool() == Some(true));
        assert_eq!(
            e["frames_to_change"].as_u64(),
            first.map(|d| d as u64),
            "{e}"
        );
        let mean = span
            .iter()
            .map(|f| {
                let r = f["rot_err_deg"].as_array().expect("rot_err_deg");
                r.iter()
                    .map(|v| v.as_f64().expect("number").abs())
                    .sum::<f64>()
                    / 3.0
            })
            .sum::<f64>()
            / span.len() as f64;
        assert!(
            (e["rot_mean_deg"].as_f64().expect("mean") - mean).abs() < 1e-9,
            "{e}"
        );
        grouped += 1;
    }
    let by = summary["events_by_reaction"]
        .as_object()
        .expect("events_by_reaction");
    let counted: u64 = by
        .values()
        .map(|g| g["events"].as_u64().expect("events"))
        .sum();
    assert_eq!(
        counted, grouped,
        "all events are counted with --skip 0: {by:?}"
    );
}

#[test]
fn a_kitti_layout_drive_runs_and_loops() {
    let dir = scratch("drive-ok");
    let drive = write_synthetic_drive(&dir, 2, 4);
    let out = dir.join("out");
    let o = eval(&[
        "--kitti-raw",
        drive.to_str().expect("utf-8"),
        "--loops",
        "2",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = read_report(&out);
    assert_eq!(report["frames"].as_array().map(Vec::len), Some(8));
    assert_eq!(report["frames"][4]["source"].as_str(), Some("0000000000"));
}

#[test]
fn frames_shed_hold_the_estimate_and_count_in_the_errors_not_the_times() {
    let dir = scratch("shed");
    let out = dir.join("out");
    let o = eval(&[
        "--synthetic",
        "1",
        "--paper-drift",
        "1",
        "--frames",
        "9",
        "--skip",
        "0",
        "--process-every",
        "3",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = read_report(&out);
    let frames = report["frames"].as_array().expect("frames");
    assert_eq!(frames.len(), 9);
    let mut processed_times = Vec::new();
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f["frame"].as_u64(), Some(k as u64));
        assert_eq!(
            f["source"].as_str(),
            Some(format!("synthetic-{k:04}").as_str())
        );
        if k % 3 == 0 {
            assert_ne!(f["state"], "shed", "frame {k}");
            processed_times.push(f["update_ms"].as_f64().expect("time"));
        } else {
            // What the frame before published stands, against this frame's truth.
            let before = &frames[k - 1];
            assert_eq!(f["state"], "shed", "frame {k}");
            assert_eq!(f["T_cam_lidar"], before["T_cam_lidar"], "frame {k}");
            assert_eq!(f["updated"], false);
            assert_eq!(f["update_ms"].as_f64(), Some(0.0));
            assert!(f["rot_err_deg"].as_array().is_some_and(|e| e.len() == 3));
        }
    }
    // Frame 0 starts 1° off on each axis; the mean counts the shed frames' errors too.
    let summary = &report["summary"];
    let mean = frames
        .iter()
        .map(|f| {
            f["rot_err_deg"]
                .as_array()
                .expect("errors")
                .iter()
                .map(|x| x.as_f64().expect("number").abs())
                .sum::<f64>()
                / 3.0
        })
        .sum::<f64>()
        / 9.0;
    assert!(
        (summary["rot_mean_deg"].as_f64().expect("mean") - mean).abs() < 1e-9,
        "{summary}"
    );
    let slowest = processed_times.iter().copied().fold(0.0, f64::max);
    assert_eq!(
        summary["update_ms_max"].as_f64(),
        Some(slowest),
        "{summary}"
    );
    let o = eval(&[
        "--synthetic",
        "1",
        "--process-every",
        "0",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--process-every"));
    // Every frame picked by the hash, but never two in a row: every other one.
    let o = eval(&[
        "--synthetic",
        "1",
        "--frames",
        "7",
        "--skip-percent",
        "100",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = read_report(&out);
    let shed: Vec<bool> = report["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .map(|f| f["state"] == "shed")
        .collect();
    assert_eq!(shed, [false, true, false, true, false, true, false]);
    let o = eval(&[
        "--synthetic",
        "1",
        "--skip-percent",
        "101",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--skip-percent"));
}

/// Break one file of a fresh drive, run both offline tools on it (`calib-eval` and `kitti-replay`), and
/// expect from each a non-zero exit whose message names `culprit`.
fn refused(name: &str, break_it: impl FnOnce(&Path), culprit: &str, extra: &[&str]) {
    let dir = scratch(name);
    let drive = write_synthetic_drive(&dir, 2, 2);
    break_it(&drive);
    let out = dir.join("out");
    let drive_s = drive.to_str().expect("utf-8");
    let mut eval_args = vec![
        "--kitti-raw",
        drive_s,
        "--out",
        out.to_str().expect("utf-8"),
    ];
    eval_args.extend_from_slice(extra);
    let prefix = format!("cli{}{name}", std::process::id()).replace('-', "");
    let mut replay_args = vec![
        "--kitti-raw",
        drive_s,
        "--rate",
        "max",
        "--wait-subscribers",
        "0",
        "--prefix",
        &prefix,
    ];
    replay_args.extend_from_slice(extra);
    let replay = Command::new(built("calib-sidecar", "bin", "kitti-replay"))
        .args(&replay_args)
        .output()
        .expect("kitti-replay runs");
    for (tool, o) in [("calib-eval", eval(&eval_args)), ("kitti-replay", replay)] {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{tool} {name}: accepted bad input");
        assert!(
            err.contains(culprit),
            "{tool} {name}: message does not name {culprit}: {err}"
        );
        assert!(!err.contains("panicked"), "{tool} {name}: panicked: {err}");
    }
}

fn bin(drive: &Path) -> PathBuf {
    drive.join("velodyne_points/data/0000000001.bin")
}

fn png(drive: &Path) -> PathBuf {
    drive.join("image_02/data/0000000001.png")
}

#[test]
fn bad_input_is_refused_with_the_file_named() {
    refused(
        "bin-size",
        |d| std::fs::write(bin(d), [0u8; 17]).expect("write"),
        "0000000001.bin",
        &[],
    );
    refused(
        "bin-empty",
        |d| std::fs::write(bin(d), []).expect("write"),
        "0000000001.bin",
        &[],
    );
    refused(
        "bin-nan",
        |d| {
            let mut b = std::fs::read(bin(d)).expect("read");
            b[16..20].copy_from_slice(&f32::NAN.to_le_bytes());
            std::fs::write(bin(d), b).expect("write");
        },
        "0000000001.bin",
        &[],
    );
    refused(
        "png-truncated",
        |d| {
            let b = std::fs::read(png(d)).expect("read");
            std::fs::write(png(d), &b[..b.len() / 2]).expect("write");
        },
        "0000000001.png",
        &[],
    );
    refused(
        "png-size",
        |d| image::RgbImage::new(640, 200).save(png(d)).expect("write"),
        "0000000001.png",
        &[],
    );
    refused(
        "calib-missing",
        |d| {
            std::fs::remove_file(d.parent().expect("date dir").join("calib_cam_to_cam.txt"))
                .expect("rm")
        },
        "calib_cam_to_cam.txt",
        &[],
    );
    refused(
        "calib-garbled",
        |d| {
            std::fs::write(
                d.parent().expect("date dir").join("calib_velo_to_cam.txt"),
                "R: 1 0 zero\nT: 0 0 0\n",
            )
            .expect("write")
        },
        "calib_velo_to_cam.txt",
        &[],
    );
    refused(
        "calib-not-rigid",
        |d| {
            std::fs::write(
                d.parent().expect("date dir").join("calib_velo_to_cam.txt"),
                "R: 2 0 0 0 1 0 0 0 1\nT: 0 0 0\n",
            )
            .expect("write")
        },
        "calib_velo_to_cam.txt",
        &[],
    );
    let drift = std::env::temp_dir().join(format!(
        "calib-eval-test-{}-bad-drift.json",
        std::process::id()
    ));
    std::fs::write(&drift, "{\"events\": [{\"frame\": 0, \"D\": [1, 0, 0]}").expect("write");
    refused(
        "drift",
        |_| {},
        "bad-drift.json",
        &["--drift", drift.to_str().expect("utf-8")],
    );
}

/// A folder of frames with its rig, broken one way at a time: both offline tools refuse it, naming
/// the file (and the field, line or frame) at fault.
#[test]
fn a_bad_rig_or_frames_folder_is_refused_with_the_file_named() {
    let cases: [(&str, &str, &str, &str); 6] = [
        (
            "rig-k",
            "rig.json",
            r#"{"camera": {"width": 64, "height": 48, "K": [50, 0, 32]}, "T_cam_lidar": T}"#,
            "camera.K",
        ),
        (
            "rig-model",
            "rig.json",
            r#"{"camera": {"model": "kb", "width": 64, "height": 48, "K": [50,0,32,0,50,24,0,0,1]}, "T_cam_lidar": T}"#,
            "camera.model",
        ),
        (
            "rig-size",
            "rig.json",
            r#"{"camera": {"width": 640, "height": 48, "K": [50,0,32,0,50,24,0,0,1]}, "T_cam_lidar": T}"#,
            "0000.png",
        ),
        (
            "pcd",
            "0000.pcd",
            "VERSION 0.7\nFIELDS a\nSIZE 4\nTYPE F\nCOUNT 1\nWIDTH 1\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1\n",
            "0000.pcd",
        ),
        ("unpaired", "0001.png", "", "0001.png"),
        ("stamps", "timestamps.txt", "0.0\nzero\n", "timestamps.txt"),
    ];
    let t = "[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]";
    for (name, file, text, culprit) in cases {
        let dir = scratch(name);
        let frames = dir.join("frames");
        std::fs::create_dir_all(&frames).expect("mkdir");
        image::GrayImage::new(64, 48)
            .save(frames.join("0000.png"))
            .expect("png");
        let cloud: Vec<u8> = (0..16 * 100).map(|i| (i % 7) as u8).collect();
        std::fs::write(frames.join("0000.bin"), &cloud).expect("bin");
        std::fs::write(frames.join("timestamps.txt"), "0.0\n").expect("stamps");
        let good = format!(
            r#"{{"camera": {{"width": 64, "height": 48, "K": [50,0,32,0,50,24,0,0,1]}}, "T_cam_lidar": {t}}}"#
        );
        std::fs::write(frames.join("rig.json"), good).expect("rig");
        let target = frames.join(file);
        if file == "0001.png" {
            image::GrayImage::new(64, 48).save(&target).expect("png");
        } else {
            std::fs::write(&target, text.replace(": T}", &format!(": {t}}}"))).expect("write");
        }
        if file == "timestamps.txt" {
            // One frame more, so that the two lines are the right count.
            image::GrayImage::new(64, 48)
                .save(frames.join("0001.png"))
                .expect("png");
            std::fs::write(frames.join("0001.bin"), &cloud).expect("bin");
        }
        let rig = frames.join("rig.json");
        let (rig_s, frames_s) = (
            rig.to_str().expect("utf-8"),
            frames.to_str().expect("utf-8"),
        );
        let out = dir.join("out");
        let prefix = format!("rig{}{name}", std::process::id()).replace('-', "");
        let replay = Command::new(built("calib-sidecar", "bin", "kitti-replay"))
            .args(["--rig", rig_s, "--frames-dir", frames_s, "--rate", "max"])
            .args(["--wait-subscribers", "0", "--prefix", &prefix])
            .output()
            .expect("kitti-replay runs");
        let eval_o = eval(&[
            "--rig",
            rig_s,
            "--frames-dir",
            frames_s,
            "--out",
            out.to_str().expect("utf-8"),
        ]);
        for (tool, o) in [("calib-eval", eval_o), ("kitti-replay", replay)] {
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(!o.status.success(), "{tool} {name}: accepted bad input");
            assert!(
                err.contains(culprit),
                "{tool} {name}: does not name {culprit}: {err}"
            );
            assert!(!err.contains("panicked"), "{tool} {name}: panicked: {err}");
        }
    }
}
