//! Every example is also an end-to-end test: run it as a process and check what it prints.

use std::ffi::OsStr;

use calib_system_tests::{kitti_drive, run_example};

#[test]
fn synthetic_recover_prints_a_converging_error() {
    let text = run_example("synthetic_recover", &[OsStr::new("1"), OsStr::new("10")]);
    let last = text.lines().last().unwrap_or_default();
    let err: f64 = last
        .strip_prefix("final rotation error: ")
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("unexpected last line {last:?}"));
    assert!(err < 0.5, "final error {err}° (started at 1°)\n{text}");
}

#[test]
fn score_profile_peaks_at_the_synthetic_truth() {
    let text = run_example("score_profile", &[OsStr::new("synthetic"), OsStr::new("3")]);
    // Fine-map rows of the rotation axes: the peak within one step (0.25°) of the truth.
    let fine = text.split("fine map").nth(1).expect("fine section");
    for axis in ["rx", "ry", "rz"] {
        let line = fine
            .lines()
            .find(|l| l.trim_start().starts_with(&format!("{axis}:")))
            .expect("axis row");
        let peak: i32 = line
            .rsplit("peak at ")
            .next()
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.parse().ok())
            .expect("peak");
        assert!(
            peak.abs() <= 1,
            "{axis} peaks {peak} steps from the truth: {line}"
        );
    }
}

#[test]
fn score_profile_runs_on_kitti() {
    let drive = kitti_drive();
    let text = run_example("score_profile", &[drive.as_os_str(), OsStr::new("2")]);
    assert!(text.contains("fine map"), "{text}");
}

/// On the synthetic street the calibration outscores (nearly) every rotation 0.3°–1.5° off it; on
/// KITTI, every window is scored and the summary line is printed.
#[test]
fn score_margin_finds_the_synthetic_truth_on_top() {
    let text = run_example("score_margin", &[OsStr::new("synthetic")]);
    let last = text.lines().last().unwrap_or_default();
    let shares: Vec<f64> = last
        .split(" %")
        .filter_map(|s| s.rsplit(' ').next().and_then(|v| v.parse().ok()))
        .collect();
    assert_eq!(shares.len(), 2, "unexpected summary {last:?}");
    assert!(
        shares.iter().all(|&s| s < 5.0),
        "wrong rotations outscore the truth: {last}"
    );
    let windows = text
        .lines()
        .filter(|l| l.starts_with("window ending"))
        .count();
    assert_eq!(windows, 28, "{text}");
}

#[test]
fn score_profile_takes_tunables_and_a_step_size() {
    let drive = kitti_drive();
    let text = run_example(
        "score_profile",
        &[
            drive.as_os_str(),
            OsStr::new("2"),
            OsStr::new("0"),
            OsStr::new("orientation_overlap_deg=45"),
            OsStr::new("steps=0.2"),
        ],
    );
    assert!(text.contains("(0.05° steps)"), "{text}");
}

#[test]
fn fusion_subscriber_gets_the_current_extrinsic_from_a_running_daemon() {
    let scene = calib_system_tests::procs::Scene::new("fusion");
    let drive = kitti_drive();
    let mut daemon = scene.daemon("daemon.log", &drive, &["--reset"]);
    let text = run_example("fusion_subscriber", &[OsStr::new(&scene.prefix)]);
    daemon.interrupt();
    assert!(text.contains("state initial"), "{text}");
    // KITTI's calibration maps the LiDAR's forward axis onto the camera's optical axis: a point 10 m
    // ahead lands about 10 m in front of the camera, a few cm off centre.
    let line = text
        .lines()
        .find(|l| l.contains("in the camera frame"))
        .unwrap_or_else(|| panic!("{text}"));
    let z: f64 = line
        .split("is at (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .and_then(|s| s.split(", ").nth(2))
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("unparsable {line}"));
    assert!((z - 10.0).abs() < 0.5, "{line}");
}

/// The synthetic street's exact truth: every window's optimum within a grid step or so of it, and
/// the whole recording's best translation within 2 cm on x and z. y is looser: at the street's
/// depths (about 9 m) 4 cm of y looks like 0.25° of pitch, and only the spread of depths tells them
/// apart.
#[test]
fn scene_optimum_sits_at_the_synthetic_truth() {
    let text = run_example("scene_optimum", &[OsStr::new("synthetic"), OsStr::new("8")]);
    let windows = text
        .lines()
        .filter(|l| l.starts_with("window ending"))
        .count();
    assert_eq!(windows, 6, "{text}");
    for stage in ["coarse", "fine"] {
        let line = text
            .lines()
            .find(|l| l.starts_with(&format!("{stage} map, per-window optimum")))
            .unwrap_or_else(|| panic!("no {stage} summary\n{text}"));
        let mean = number_between(line, "mean |offset| ", "°");
        assert!(mean <= 0.1, "{line}");
    }
    let fine = text
        .split("fine map, whole recording")
        .nth(1)
        .expect("fine profile");
    for (axis, tol_cm) in [("tx", 2.0), ("ty", 4.0), ("tz", 2.0)] {
        let line = fine
            .lines()
            .find(|l| l.trim_start().starts_with(&format!("{axis}:")))
            .unwrap_or_else(|| panic!("no {axis} row\n{text}"));
        let peak = number_between(line, "peak at ", " cm");
        assert!(peak.abs() <= tol_cm, "{axis} peaks at {peak} cm: {line}");
    }
}

/// The number in `line` between the first `start` and the `end` after it.
fn number_between(line: &str, start: &str, end: &str) -> f64 {
    line.split(start)
        .nth(1)
        .and_then(|s| s.split(end).next())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| panic!("no number between {start:?} and {end:?} in {line:?}"))
}

#[test]
fn scene_optimum_runs_on_kitti() {
    let drive = kitti_drive();
    let text = run_example("scene_optimum", &[drive.as_os_str(), OsStr::new("4")]);
    assert_eq!(
        text.lines()
            .filter(|l| l.starts_with("window ending"))
            .count(),
        2,
        "{text}"
    );
    assert!(text.contains("fine map, whole recording"), "{text}");
}

#[test]
fn score_along_puts_the_synthetic_truth_above_an_offset() {
    let text = run_example(
        "score_along",
        &[
            OsStr::new("synthetic"),
            OsStr::new("to=0.5,-0.5,0.5,0,0.03,0"),
        ],
    );
    let last = text.lines().last().unwrap_or_default();
    // "… coarse A of N, fine B of N": on the synthetic street the truth tops every window.
    let counts: Vec<usize> = last
        .split(|c: char| !c.is_ascii_digit())
        .filter_map(|s| s.parse().ok())
        .collect();
    assert!(
        counts.len() == 4 && counts[1] > 0 && counts[0] == 0 && counts[2] == 0,
        "unexpected summary {last:?}\n{text}"
    );
}
