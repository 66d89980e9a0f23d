//! Any rig, through `calib-eval` as a real process: a distorted camera with an unorganised PCD
//! (OpenCalib's sample, one frame looped: a vehicle at rest), and KITTI frames as a folder of frames
//! with a rig.json, in scan order and shuffled, against the KITTI reader on the same frames.

use std::path::{Path, PathBuf};
use std::process::Command;

use calib_system_tests::{
    ScanFiles, built, kitti_drive, opencalib_sample, write_frames_dir, write_warped_frames_dir,
};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("calib-rig-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn eval(args: &[&str]) -> serde_json::Value {
    let out = args
        .iter()
        .position(|a| *a == "--out")
        .map(|i| PathBuf::from(args[i + 1]))
        .expect("--out");
    let o = Command::new(built("calib-eval", "bin", "calib-eval"))
        .args(args)
        .output()
        .expect("calib-eval runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report.json"))
        .expect("valid JSON")
}

fn frames(report: &serde_json::Value) -> &Vec<serde_json::Value> {
    report["frames"].as_array().expect("frames")
}

/// The largest per-axis rotation error (degrees) of a report frame.
fn rot_err(f: &serde_json::Value) -> f64 {
    f["rot_err_deg"]
        .as_array()
        .expect("rot_err_deg")
        .iter()
        .map(|v| v.as_f64().expect("number").abs())
        .fold(0.0, f64::max)
}

/// A rotation about a camera axis as a DRIFT.json `D` (row-major 4×4).
fn rotation(axis: usize, deg: f64) -> nalgebra::Matrix4<f64> {
    let mut v = nalgebra::Vector3::zeros();
    v[axis] = deg.to_radians();
    nalgebra::Rotation3::new(v).to_homogeneous()
}

fn write_drift(path: &Path, events: &[(u64, nalgebra::Matrix4<f64>)]) {
    let events: Vec<_> = events
        .iter()
        .map(|(f, d)| {
            let m: Vec<f64> = (0..4)
                .flat_map(|r| (0..4).map(move |c| d[(r, c)]))
                .collect();
            serde_json::json!({"frame": f, "D": m})
        })
        .collect();
    std::fs::write(path, serde_json::json!({ "events": events }).to_string()).expect("drift");
}

/// OpenCalib's frame looped 40 times, a vehicle at rest: with nothing drifting nothing moves; each
/// 0.5° mount step is corrected on its own frame by the odometry (measured: within 0.065°).
#[test]
fn a_distorted_camera_and_an_unorganised_cloud_at_rest() {
    let sample = opencalib_sample();
    let s = sample.to_str().expect("utf-8");
    let dir = scratch("opencalib");
    let still = dir.join("still");
    let report = eval(&[
        "--rig",
        s,
        "--frames-dir",
        s,
        "--loops",
        "30",
        "--out",
        still.to_str().expect("utf-8"),
    ]);
    for f in frames(&report) {
        // Exactly the calibration, but for the round trip of a row-major matrix.
        assert!(
            rot_err(f) < 1e-9,
            "frame {}: moved with nothing drifting",
            f["frame"]
        );
        assert_eq!(f["miscalibrated"], false, "frame {}", f["frame"]);
        // The cloud's beams were found: line points of both kinds.
        assert!(
            f["points_h"].as_u64() > Some(20) && f["points_v"].as_u64() > Some(100),
            "{f}"
        );
    }
    let drift = dir.join("steps.json");
    write_drift(
        &drift,
        &[
            (10, rotation(0, 0.5)),
            (20, rotation(1, -0.5) * rotation(0, 0.5)),
            (30, rotation(2, 0.5) * rotation(1, -0.5) * rotation(0, 0.5)),
        ],
    );
    let steps = dir.join("steps");
    let report = eval(&[
        "--rig",
        s,
        "--frames-dir",
        s,
        "--loops",
        "40",
        "--drift",
        drift.to_str().expect("utf-8"),
        "--out",
        steps.to_str().expect("utf-8"),
    ]);
    let fr = frames(&report);
    for step in [10, 20, 30] {
        let f = &fr[step];
        assert_eq!(f["update"], "odometry-jump", "frame {step}: {f}");
        assert_eq!(f["miscalibrated"], true, "frame {step}");
        assert!(
            rot_err(f) < 0.15,
            "frame {step}: {} deg after the step",
            rot_err(f)
        );
    }
    let worst = fr.iter().map(rot_err).fold(0.0, f64::max);
    assert!(worst < 0.15, "worst {worst} deg");
}

/// The summary's mean per-axis rotation error (degrees) of a report.
/// `calib-eval` on a folder of frames with its rig, under the paper's drift (seed 1).
fn eval_folder_paper_drift(
    rig: &Path,
    folder: &Path,
    out: &Path,
    extra: &[&str],
) -> serde_json::Value {
    let mut args = vec![
        "--rig",
        rig.to_str().expect("utf-8"),
        "--frames-dir",
        folder.to_str().expect("utf-8"),
        "--paper-drift",
        "1",
        "--out",
        out.to_str().expect("utf-8"),
    ];
    args.extend_from_slice(extra);
    eval(&args)
}

fn mean_err(r: &serde_json::Value) -> f64 {
    r["summary"]["rot_mean_deg"].as_f64().expect("summary")
}

/// KITTI frames 0–35 as a folder of frames with a rig.json, under the paper's drift: with the scans
/// as `.bin` or as PCD in scan order the estimates are the KITTI reader's; shuffled (an unorganised
/// cloud whose beams are found from elevation, or read on its measured angular grid) they lose little.
#[test]
fn kitti_frames_as_a_folder_in_scan_order_and_shuffled() {
    let drive = kitti_drive();
    let d = drive.to_str().expect("utf-8");
    let dir = scratch("kitti-folder");
    let kitti_out = dir.join("kitti");
    let base = eval(&[
        "--kitti-raw",
        d,
        "--paper-drift",
        "1",
        "--out",
        kitti_out.to_str().expect("utf-8"),
    ]);
    for (name, scans) in [
        ("bin", ScanFiles::Bin),
        ("pcd", ScanFiles::Pcd),
        ("shuffled", ScanFiles::ShuffledPcd),
    ] {
        let folder = dir.join(format!("frames-{name}"));
        let rig = write_frames_dir(&drive, &folder, 0..36, scans);
        let out = dir.join(name);
        let r = eval_folder_paper_drift(&rig, &folder, &out, &[]);
        let diff = frames(&base)
            .iter()
            .zip(frames(&r))
            .map(|(a, b)| (rot_err(a) - rot_err(b)).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "{name}: mean {:.3} deg (KITTI reader {:.3}), largest per-frame difference {diff:.3} deg",
            mean_err(&r),
            mean_err(&base)
        );
        // Measured: 0.000 in scan order (the rig's de-skew faces the camera's axis, 0.5° from
        // KITTI's forward trigger). Shuffled, the frames differ (the first correction comes on
        // another frame): the means were 0.093 against 0.123 (0.077 before elevations were
        // measured about the spin axis). An unorganised cloud may lose a little, not more.
        if scans == ScanFiles::ShuffledPcd {
            assert!(mean_err(&r) < mean_err(&base) + 0.05, "{name}");
            // The same shuffled clouds on the grid their points have (the k-d tree's spacing, no
            // beams): measured 0.064.
            let grid_out = dir.join("grid");
            let g = eval_folder_paper_drift(&rig, &folder, &grid_out, &["--set", "ring_grid=1"]);
            eprintln!("shuffled, grid: mean {:.3} deg", mean_err(&g));
            assert!(mean_err(&g) < mean_err(&base) + 0.05, "grid");
        } else {
            assert!(
                diff < 0.005,
                "{name}: {diff} deg from the KITTI reader's run"
            );
        }
    }
}

/// KITTI frames 0–35 as shuffled PCDs with a Velodyne driver's per-point `time` field, under the
/// paper's drift: the times de-skew the sweep, so a configuration that claims the wrong sweep
/// direction changes nothing, while without the times it de-skews the sweep the wrong way.
#[test]
fn per_point_times_in_a_pcd_deskew_without_a_sweep_model() {
    let drive = kitti_drive();
    let dir = scratch("timed-folder");
    let run = |scans: ScanFiles, name: &str, extra: &[&str]| {
        let folder = dir.join(format!("frames-{name}"));
        let out = dir.join(format!("{name}-{}", extra.len()));
        let rig = if folder.join("rig.json").is_file() {
            folder.join("rig.json")
        } else {
            write_frames_dir(&drive, &folder, 0..36, scans)
        };
        eval_folder_paper_drift(&rig, &folder, &out, extra)
    };
    let wrong = ["--set", "sweep_clockwise=0"];
    let untimed = run(ScanFiles::ShuffledPcd, "untimed", &[]);
    let timed_wrong = run(ScanFiles::TimedShuffledPcd, "timed", &wrong);
    let untimed_wrong = run(ScanFiles::ShuffledPcd, "untimed", &wrong);
    let (a, b, c) = (
        mean_err(&untimed),
        mean_err(&timed_wrong),
        mean_err(&untimed_wrong),
    );
    eprintln!(
        "shuffled: sweep model {a:.3} deg; times, wrong model {b:.3} deg; no times, wrong model \
         {c:.3} deg"
    );
    assert!((b - a).abs() < 0.03, "times: {b} against {a}");
    assert!(
        c > a + 0.05,
        "the wrong model without times: {c} against {a}"
    );
}

/// KITTI frames 0–35 as a folder whose rig states no time offset, nothing drifting, 3 loops: the
/// online estimate starts at 0 and finds the 5 ms the KITTI reader states (measured on this drive
/// from where its translation optimum sits, `KITTI_IMAGE_DELAY_S`), and nothing moves meanwhile.
#[test]
fn an_unstated_time_offset_is_found_on_kitti_and_moves_nothing() {
    let drive = kitti_drive();
    let dir = scratch("unstated-offset");
    let folder = dir.join("frames");
    let rig = write_frames_dir(&drive, &folder, 0..36, ScanFiles::Bin);
    let mut r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&rig).expect("rig.json")).expect("rig JSON");
    r.as_object_mut()
        .expect("an object")
        .remove("time_offset_s")
        .expect("the fixture states an offset");
    std::fs::write(&rig, r.to_string()).expect("rig.json");
    let out = dir.join("out");
    let path = |p: &Path| p.to_str().expect("utf-8").to_string();
    let report = eval(&[
        "--rig",
        &path(&rig),
        "--frames-dir",
        &path(&folder),
        "--loops",
        "3",
        "--out",
        &path(&out),
    ]);
    let offsets: Vec<f64> = frames(&report)
        .iter()
        .map(|f| f["time_offset_s"].as_f64().expect("time_offset_s"))
        .collect();
    let end = report["summary"]["time_offset_s"]
        .as_f64()
        .expect("summary");
    eprintln!(
        "time offset: {:.1} ms at the start, {:.1} ms at the end",
        offsets[0] * 1e3,
        end * 1e3
    );
    assert_eq!(offsets[0], 0.0, "the estimate starts at 0");
    assert!(
        (end - calib_datasets::KITTI_IMAGE_DELAY_S).abs() <= 0.0015,
        "ended at {:.1} ms",
        end * 1e3
    );
    let worst = frames(&report).iter().map(rot_err).fold(0.0, f64::max);
    let worst_t = frames(&report)
        .iter()
        .map(|f| {
            let t = f["trans_err_m"].as_array().expect("trans_err_m");
            t.iter()
                .map(|v| v.as_f64().expect("number").powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0, f64::max);
    assert!(
        worst < 0.05 && worst_t < 0.005,
        "a calibrated rig moved {worst:.3}° / {:.1} cm",
        worst_t * 100.0
    );
}

/// KITTI frames 0–35 with their images distorted by a strong OpenCV lens (KITTI's own raw camera
/// 02's coefficients, k1 −0.37) and by a fisheye one, each rig file saying so: under the paper's
/// drift (seeds 1–3, 3 loops: one seed's single run differs by whichever frame an update comes on)
/// the mean error is the rectified folder's, and with nothing drifting nothing moves.
#[test]
fn warped_kitti_frames_with_a_rig_that_says_so() {
    let drive = kitti_drive();
    let dir = scratch("warped");
    let lenses: [(&str, &[f64], f64); 2] = [
        (
            "opencv",
            &[-0.3691, 0.1969, 0.00135, 0.00057, -0.0677],
            0.02,
        ),
        ("fisheye", &[-0.013, 0.012, -0.010, 0.003], 0.03),
    ];
    let mut folders = vec![(
        "rectified",
        write_frames_dir(&drive, &dir.join("rectified"), 0..36, ScanFiles::Bin),
    )];
    for (model, d, _) in lenses {
        let rig = write_warped_frames_dir(&drive, &dir.join(model), 0..36, model, d);
        folders.push((model, rig));
    }
    // Every run as (folder, drift seed or none), two at a time on the two cores.
    let mut jobs = Vec::new();
    for (name, rig) in &folders {
        for seed in ["1", "2", "3"] {
            jobs.push((*name, rig.clone(), Some(seed)));
        }
        if *name != "rectified" {
            jobs.push((*name, rig.clone(), None));
        }
    }
    let next = std::sync::Mutex::new(jobs.into_iter());
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                loop {
                    let job = next.lock().expect("jobs").next();
                    let Some((name, rig, seed)) = job else { break };
                    let folder = rig.parent().expect("folder").to_str().expect("utf-8");
                    let out = dir.join(format!("{name}-{}", seed.unwrap_or("still")));
                    let mut args = vec![
                        "--rig",
                        rig.to_str().expect("utf-8"),
                        "--frames-dir",
                        folder,
                        "--loops",
                        "3",
                        "--overlays",
                        "0",
                        "--out",
                        out.to_str().expect("utf-8"),
                    ];
                    match seed {
                        Some(seed) => args.extend(["--paper-drift", seed]),
                        None => args.extend(["--skip", "0"]),
                    }
                    let r = eval(&args);
                    let summary = &r["summary"];
                    let value = match seed {
                        Some(_) => summary["rot_mean_deg"].as_f64(),
                        None => summary["rot_max_deg"].as_f64(),
                    };
                    let value = value.expect("summary");
                    results.lock().expect("results").push((name, seed, value));
                }
            });
        }
    });
    let results = results.into_inner().expect("results");
    let drift_mean = |name: &str| {
        let m: Vec<f64> = results
            .iter()
            .filter(|(n, s, _)| *n == name && s.is_some())
            .map(|r| r.2)
            .collect();
        assert_eq!(m.len(), 3);
        m.iter().sum::<f64>() / 3.0
    };
    let rect = drift_mean("rectified");
    for (model, _, within) in lenses {
        let mean = drift_mean(model);
        let moved = results
            .iter()
            .find(|(n, s, _)| *n == model && s.is_none())
            .expect("the no-drift run")
            .2;
        eprintln!(
            "{model}: paper drift {mean:.3}° (rectified {rect:.3}°); nothing drifting moved {moved:.3}°"
        );
        // Measured: 0.145° (opencv) and 0.144° (fisheye) against 0.145°; 0.000° at rest.
        assert!(
            (mean - rect).abs() < within,
            "{model}: {mean} against {rect}"
        );
        assert!(moved <= 0.25, "{model}: a calibrated rig moved {moved}°");
    }
}
