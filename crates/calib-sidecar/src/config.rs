//! The daemon's inputs from files: its TOML tunables and the initial extrinsic.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use calib_core::geometry::pose_from_row_major;
use calib_core::{EstimatorConfig, Pose};
use serde::Deserialize;

/// Why a configuration input was refused; names the file (and the line where there is one).
#[derive(Debug)]
pub struct ConfigError {
    pub path: PathBuf,
    pub line: Option<usize>,
    pub problem: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(l) => write!(f, "{}:{l}: {}", self.path.display(), self.problem),
            None => write!(f, "{}: {}", self.path.display(), self.problem),
        }
    }
}

impl std::error::Error for ConfigError {}

fn err(path: &Path, line: Option<usize>, problem: impl Into<String>) -> ConfigError {
    ConfigError {
        path: path.to_path_buf(),
        line,
        problem: problem.into(),
    }
}

/// `[daemon]` of the TOML file.
#[derive(Clone, Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// A camera frame and a LiDAR scan pair when their capture stamps are this close.
    pub pair_tolerance_ms: f64,
    /// No frame for this long: publish the held extrinsic with state `no_input`.
    pub input_timeout_ms: u64,
    /// A frame whose update would end later than this after its scan's publication, from how long
    /// it has waited and how long frames have been taking, is shed before any work on it (never
    /// two in a row); 0 never sheds.
    pub update_deadline_ms: f64,
    /// Frame names carried by the extrinsics messages.
    pub parent_frame: String,
    pub child_frame: String,
    /// Cores the daemon may spend while the verdict says calibrated (all threads, averaged over a
    /// few full frames): every scan still goes through the LiDAR stage and its odometry, the image
    /// stage and search run on as many frames as the rest pays for. A jump the odometry sees, or a
    /// miscalibrated verdict, runs every frame until the verdict settles. 0: every frame.
    pub cpu_budget: f64,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        DaemonConfig {
            pair_tolerance_ms: 50.0,
            input_timeout_ms: 1000,
            // Off: with both cores taken, shedding at 100 ms took a fifth off the update p99 and
            // cost accuracy in every run measured (README, "Latency"); a deployment that needs
            // the latency more than the estimate sets it.
            update_deadline_ms: 0.0,
            parent_frame: "camera".into(),
            child_frame: "lidar".into(),
            // 0.15 of a core: what issue #34 allows beside an autonomy stack.
            cpu_budget: 0.15,
        }
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct FileLayout {
    daemon: DaemonConfig,
    /// Estimator tunables by the names of `calib-eval --set`.
    estimator: BTreeMap<String, f64>,
}

/// Read the TOML file: `[daemon]` keys and `[estimator]` tunables, the latter over `base`.
pub fn read_config(
    path: &Path,
    base: EstimatorConfig,
) -> Result<(DaemonConfig, EstimatorConfig), ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| err(path, None, e.to_string()))?;
    parse_config(path, &text, base)
}

/// The estimator's defaults for the rig `--initial-extrinsic` names: a KITTI drive folder's rig has
/// its camera's timing ([`calib_datasets::KITTI_IMAGE_DELAY_S`]); a JSON file says nothing about
/// timing (set `image_delay_s` in `[estimator]` to state it): until it is set, the estimator
/// estimates it online and holds the translation along the direction of travel.
pub fn rig_defaults(initial_extrinsic: Option<&Path>) -> EstimatorConfig {
    let mut cfg = EstimatorConfig::default();
    if initial_extrinsic.is_some_and(Path::is_dir) {
        cfg.lidar.image_delay_s = calib_datasets::KITTI_IMAGE_DELAY_S;
        cfg.lidar.image_delay_known = true;
    }
    cfg
}

/// The estimator's defaults for a rig file (`--rig`): its `time_offset_s` when it has one, and the
/// azimuth the LiDAR faces the camera at.
pub fn rig_file_defaults(rig: &calib_datasets::Rig) -> EstimatorConfig {
    let mut cfg = EstimatorConfig::default();
    cfg.lidar.trigger_azimuth = calib_datasets::source::camera_azimuth(&rig.t_cam_lidar);
    if let Some(t) = rig.time_offset_s {
        cfg.lidar.image_delay_s = t;
        cfg.lidar.image_delay_known = true;
    }
    cfg
}

pub fn parse_config(
    path: &Path,
    text: &str,
    base: EstimatorConfig,
) -> Result<(DaemonConfig, EstimatorConfig), ConfigError> {
    let layout: FileLayout = toml::from_str(text).map_err(|e| {
        let line = e
            .span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
        err(path, line, e.message().to_string())
    })?;
    let mut est = base;
    for (k, v) in &layout.estimator {
        est.set(k, *v)
            .map_err(|e| err(path, None, format!("[estimator] {e}")))?;
    }
    let d = &layout.daemon;
    if !(d.pair_tolerance_ms.is_finite() && d.pair_tolerance_ms >= 0.0) {
        return Err(err(path, None, "[daemon] pair_tolerance_ms must be ≥ 0"));
    }
    if !(d.cpu_budget.is_finite() && d.cpu_budget >= 0.0) {
        return Err(err(path, None, "[daemon] cpu_budget must be ≥ 0 cores"));
    }
    if !(d.update_deadline_ms.is_finite() && d.update_deadline_ms >= 0.0) {
        return Err(err(path, None, "[daemon] update_deadline_ms must be ≥ 0"));
    }
    Ok((layout.daemon, est))
}

#[derive(Deserialize)]
struct ExtrinsicFile {
    #[serde(rename = "T_cam_lidar")]
    t_cam_lidar: Vec<f64>,
}

/// `--initial-extrinsic`: a JSON file `{"T_cam_lidar": [16 numbers, row-major]}`, or a KITTI drive
/// folder whose calibration files give it.
pub fn read_initial_extrinsic(path: &Path) -> Result<Pose, ConfigError> {
    if path.is_dir() {
        let drive = calib_datasets::RawDrive::open(path)
            .map_err(|e| err(path, None, format!("as a KITTI drive folder: {e}")))?;
        return Ok(drive.calibration.t_cam_lidar);
    }
    let text = std::fs::read_to_string(path).map_err(|e| err(path, None, e.to_string()))?;
    parse_initial_extrinsic(path, &text)
}

pub fn parse_initial_extrinsic(path: &Path, text: &str) -> Result<Pose, ConfigError> {
    let f: ExtrinsicFile =
        serde_json::from_str(text).map_err(|e| err(path, Some(e.line()), e.to_string()))?;
    let m: [f64; 16] = f.t_cam_lidar.as_slice().try_into().map_err(|_| {
        err(
            path,
            None,
            format!(
                "T_cam_lidar has {} numbers, expected 16",
                f.t_cam_lidar.len()
            ),
        )
    })?;
    pose_from_row_major(&m).ok_or_else(|| {
        err(
            path,
            None,
            "T_cam_lidar is not a finite rigid transform (orthonormal rotation, last row 0 0 0 1)",
        )
    })
}

/// The JSON text of an initial-extrinsic file.
pub fn initial_extrinsic_json(t: &Pose) -> String {
    let m = calib_core::geometry::pose_to_row_major(t);
    serde_json::json!({ "T_cam_lidar": m.to_vec() }).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_example_file_is_the_defaults() {
        let p = Path::new("daemon.example.toml");
        let text = include_str!("../daemon.example.toml");
        let (d, e) = parse_config(p, text, EstimatorConfig::default()).expect("example parses");
        let def = DaemonConfig::default();
        assert_eq!(d.cpu_budget, def.cpu_budget);
        assert_eq!(d.pair_tolerance_ms, def.pair_tolerance_ms);
        assert_eq!(d.input_timeout_ms, def.input_timeout_ms);
        assert_eq!(d.update_deadline_ms, def.update_deadline_ms);
        assert_eq!(
            (d.parent_frame, d.child_frame),
            (def.parent_frame, def.child_frame)
        );
        assert_eq!(e.gate_z, EstimatorConfig::default().gate_z);
        let bad = parse_config(p, "[daemon]\ncpu_budget = -1\n", EstimatorConfig::default());
        assert!(bad.is_err_and(|e| e.problem.contains("cpu_budget")));
    }

    #[test]
    fn a_kitti_drive_folder_brings_the_kitti_camera_timing() {
        assert_eq!(rig_defaults(None).lidar.image_delay_s, 0.0);
        let json = Path::new("extrinsic.json");
        assert_eq!(rig_defaults(Some(json)).lidar.image_delay_s, 0.0);
        assert!(!rig_defaults(Some(json)).lidar.image_delay_known);
        let folder = std::env::temp_dir();
        assert_eq!(
            rig_defaults(Some(&folder)).lidar.image_delay_s,
            calib_datasets::KITTI_IMAGE_DELAY_S
        );
        assert!(rig_defaults(Some(&folder)).lidar.image_delay_known);
    }

    #[test]
    fn toml_keys_and_errors() {
        let p = Path::new("d.toml");
        let mut base = EstimatorConfig::default();
        base.lidar.image_delay_s = 0.005;
        let (d, e) = parse_config(
            p,
            "[daemon]\npair_tolerance_ms = 20\n[estimator]\ngate_z = 6\n",
            base.clone(),
        )
        .expect("valid");
        assert_eq!(d.pair_tolerance_ms, 20.0);
        assert_eq!(e.gate_z, 6.0);
        // The rig's defaults hold where the file is silent, and give way where it speaks.
        assert_eq!(e.lidar.image_delay_s, 0.005);
        assert!(!e.lidar.image_delay_known);
        let (_, e) = parse_config(p, "[estimator]\nimage_delay_s = 0.002\n", base).expect("valid");
        assert_eq!(e.lidar.image_delay_s, 0.002);
        // A configured offset is the rig's: the translation along the travel is free again.
        assert!(e.lidar.image_delay_known);
        let bad = parse_config(
            p,
            "[daemon]\n\npair_tolerance = 20\n",
            EstimatorConfig::default(),
        )
        .expect_err("unknown key");
        assert_eq!(bad.line, Some(3), "{bad}");
        let bad = parse_config(p, "[estimator]\nno_such = 1\n", EstimatorConfig::default())
            .expect_err("unknown tunable");
        assert!(bad.to_string().contains("no_such"), "{bad}");
    }

    #[test]
    fn initial_extrinsic_checks() {
        let p = Path::new("x.json");
        let t = parse_initial_extrinsic(
            p,
            r#"{"T_cam_lidar": [1,0,0,0.1, 0,1,0,0, 0,0,1,0, 0,0,0,1]}"#,
        )
        .expect("valid");
        assert!((t.translation.vector.x - 0.1).abs() < 1e-12);
        let back = parse_initial_extrinsic(p, &initial_extrinsic_json(&t)).expect("roundtrip");
        assert!((back.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-12);
        let e = parse_initial_extrinsic(
            p,
            r#"{"T_cam_lidar": [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}"#,
        )
        .expect_err("scaled");
        assert!(e.to_string().contains("rigid"));
        let e = parse_initial_extrinsic(p, "{\n\"T_cam_lidar\": [1,2,\n").expect_err("truncated");
        assert!(e.line.is_some());
        assert!(parse_initial_extrinsic(p, r#"{"T_cam_lidar": [1,0,0]}"#).is_err());
    }
}
