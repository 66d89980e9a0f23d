//! Helpers shared by the system tests: running the estimator over a drifting source, locating the
//! built binaries, and writing a KITTI-layout drive from the synthetic world.

pub mod procs;

use std::path::{Path, PathBuf};

use calib_core::geometry::{Pose, PoseError};
use calib_core::{CalibrationState, Estimator, EstimatorConfig, ScanView, UpdateSource};
use calib_datasets::{Drift, FrameSource, apply_drift};

/// What one run produced, frame by frame.
pub struct Run {
    pub errors: Vec<PoseError>,
    pub uncorrected: Vec<PoseError>,
    pub states: Vec<CalibrationState>,
    pub published: Vec<Pose>,
    pub truths: Vec<Pose>,
    /// The test that published each frame's change, if any.
    pub sources: Vec<Option<UpdateSource>>,
}

/// Run the estimator over `frames` frames of `source` (looping), the mount drifting by `drift`.
pub fn run(source: &FrameSource, drift: &Drift, frames: usize) -> Run {
    run_with(source.estimator_config(), source, drift, frames)
}

/// [`run`] with a given estimator configuration.
pub fn run_with(cfg: EstimatorConfig, source: &FrameSource, drift: &Drift, frames: usize) -> Run {
    run_rings(cfg, source, drift, frames, 1)
}

/// [`run_with`] on every `keep`-th ring of each scan (`calib-eval --keep-rings`).
pub fn run_rings(
    cfg: EstimatorConfig,
    source: &FrameSource,
    drift: &Drift,
    frames: usize,
    keep: usize,
) -> Run {
    let t_calib = source.t_calib();
    let mut est = Estimator::new(cfg, source.intrinsics(), t_calib);
    let mut out = Run {
        errors: vec![],
        uncorrected: vec![],
        states: vec![],
        published: vec![],
        truths: vec![],
        sources: vec![],
    };
    for f in 0..frames {
        let mut fr = source.load(f % source.len()).expect("frame loads");
        if keep > 1 {
            fr.scan = calib_datasets::keep_rings(&fr.scan, keep);
        }
        let d = drift.at(f as u64);
        apply_drift(&mut fr.scan, &t_calib, &d);
        let truth = d * t_calib;
        let r = est
            .update(
                &fr.image.view(),
                &ScanView::new(&fr.scan),
                fr.stamp_s,
                f as u64,
            )
            .expect("valid frame");
        out.errors.push(PoseError::between(&r.extrinsic, &truth));
        out.uncorrected.push(PoseError::between(&t_calib, &truth));
        out.states.push(r.state);
        out.published.push(r.extrinsic);
        out.truths.push(truth);
        out.sources.push(r.update);
    }
    out
}

/// Largest per-axis rotation error (degrees) and largest translation error (metres) over a run.
pub fn worst(errors: &[PoseError]) -> (f64, f64) {
    errors.iter().fold((0.0, 0.0), |(r, t), e| {
        (r.max(e.max_axis_deg()), t.max(e.trans_norm_m()))
    })
}

/// Run a built example with `args`; its standard output, after asserting it succeeded.
pub fn run_example(name: &str, args: &[&std::ffi::OsStr]) -> String {
    let out = std::process::Command::new(built("calib-examples", "example", name))
        .args(args)
        .output()
        .expect("example runs");
    assert!(
        out.status.success(),
        "{name} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Mean over frames `skip..` of the mean absolute per-axis rotation error (degrees).
pub fn mean_axis_deg(errors: &[PoseError], skip: usize) -> f64 {
    let e = &errors[skip.min(errors.len())..];
    e.iter().map(|x| x.mean_axis_deg()).sum::<f64>() / e.len().max(1) as f64
}

/// The shared KITTI drive beside the repository. Panics (fails the test) when it is missing: the
/// KITTI tests must never pass by skipping.
pub fn kitti_drive() -> PathBuf {
    shared_kitti("2011_09_26_drive_0013")
}

/// The validation stretch: frames 36–71 of the same drive, never tuned on.
pub fn kitti_validation_drive() -> PathBuf {
    shared_kitti("2011_09_26_drive_0013_frames_036_071")
}

fn shared_kitti(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/kitti")
        .join(name);
    assert!(
        p.is_dir(),
        "KITTI drive missing at {} — the shared data must sit beside the repository (see README)",
        p.display()
    );
    p
}

/// A binary (`kind` = "bin") or example of package `package`, built in release mode (cargo makes
/// this a no-op when it is up to date), as a path to run as a real process.
pub fn built(package: &str, kind: &str, name: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let status = std::process::Command::new(env!("CARGO"))
        .current_dir(&root)
        .args([
            "build",
            "--release",
            "--quiet",
            "-p",
            package,
            &format!("--{kind}"),
            name,
        ])
        .status()
        .expect("cargo runs");
    assert!(
        status.success(),
        "building {kind} {name} of {package} failed"
    );
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("target"));
    let p = match kind {
        "example" => target.join("release").join("examples").join(name),
        _ => target.join("release").join(name),
    };
    assert!(p.is_file(), "{name} not found at {}", p.display());
    p
}

/// Write `frames` synthetic frames as a KITTI raw drive (`<dir>/2000_01_01/2000_01_01_drive_0001_sync`),
/// with calibration files beside it as in the official layout. Returns the drive folder.
pub fn write_synthetic_drive(dir: &Path, seed: u64, frames: usize) -> PathBuf {
    let world = calib_datasets::SyntheticWorld::new(seed);
    let date = dir.join("2000_01_01");
    let drive = date.join("2000_01_01_drive_0001_sync");
    let img_dir = drive.join("image_02").join("data");
    let velo_dir = drive.join("velodyne_points").join("data");
    std::fs::create_dir_all(&img_dir).expect("mkdir");
    std::fs::create_dir_all(&velo_dir).expect("mkdir");
    let mut stamps = String::new();
    for i in 0..frames {
        let f = world.frame(i);
        let img =
            image::RgbImage::from_raw(f.image.width, f.image.height, f.image.data).expect("rgb");
        img.save(img_dir.join(format!("{i:010}.png"))).expect("png");
        let mut bytes = Vec::with_capacity(f.scan.len() * 16);
        for p in &f.scan {
            for v in p {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(velo_dir.join(format!("{i:010}.bin")), bytes).expect("bin");
        stamps += &format!("2000-01-01 12:00:{:012.9}\n", 10.0 + f.stamp_s);
    }
    std::fs::write(drive.join("velodyne_points").join("timestamps.txt"), stamps).expect("stamps");
    // T_cam_lidar = R_rect · [R|T] with R_rect = I and P_rect_02 = [K | 0].
    let k = world.intrinsics;
    let m = world.t_cam_lidar.to_homogeneous();
    let r: Vec<String> = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| format!("{:.12e}", m[(i, j)]))
        .collect();
    let t: Vec<String> = (0..3).map(|i| format!("{:.12e}", m[(i, 3)])).collect();
    std::fs::write(
        date.join("calib_velo_to_cam.txt"),
        format!("calib_time: now\nR: {}\nT: {}\n", r.join(" "), t.join(" ")),
    )
    .expect("velo");
    std::fs::write(
        date.join("calib_cam_to_cam.txt"),
        format!(
            "calib_time: now\nR_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02: {} 0 {} 0 0 {} {} 0 0 0 1 0\n",
            k.fx, k.cx, k.fy, k.cy
        ),
    )
    .expect("cam");
    drive
}

/// How [`write_frames_dir`] writes the scans.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ScanFiles {
    /// KITTI's `.bin` files as they are (scan order).
    Bin,
    /// Binary PCD (`x y z intensity`, float32) in KITTI's scan order.
    Pcd,
    /// Binary PCD with the points in a fixed random order: an unorganised cloud.
    ShuffledPcd,
    /// The same, with a float32 `time` field as a Velodyne driver writes it (seconds from the
    /// sweep's start; KITTI's HDL-64E turns clockwise at 10 Hz and faces forward half-way).
    TimedShuffledPcd,
}

/// Frames `range` of a KITTI drive as a frames folder (`NNNNNNNNNN.png` + `.bin`/`.pcd`,
/// `timestamps.txt`) with its `rig.json` (pinhole, KITTI's time offset). Returns the rig path.
pub fn write_frames_dir(
    drive: &Path,
    out: &Path,
    range: std::ops::Range<usize>,
    scans: ScanFiles,
) -> PathBuf {
    let d = calib_datasets::RawDrive::open(drive).expect("KITTI drive");
    std::fs::create_dir_all(out).expect("mkdir");
    let mut stamps = String::new();
    for j in range {
        let f = &d.frames[j];
        std::fs::copy(&f.image, out.join(format!("{}.png", f.stem))).expect("copy png");
        let pts = calib_datasets::kitti::read_velodyne_bin(&f.scan).expect("bin");
        match scans {
            ScanFiles::Bin => {
                std::fs::copy(&f.scan, out.join(format!("{}.bin", f.stem))).expect("copy bin");
            }
            ScanFiles::Pcd | ScanFiles::ShuffledPcd | ScanFiles::TimedShuffledPcd => {
                let timed = scans == ScanFiles::TimedShuffledPcd;
                let mut order: Vec<usize> = (0..pts.len()).collect();
                if scans != ScanFiles::Pcd {
                    let mut s = 0x9E37_79B9_7F4A_7C15u64 ^ j as u64;
                    for i in (1..order.len()).rev() {
                        s = s
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        order.swap(i, (s >> 33) as usize % (i + 1));
                    }
                }
                let (time_field, time_size, time_type, time_count) = if timed {
                    (" time", " 4", " F", " 1")
                } else {
                    ("", "", "", "")
                };
                let mut bytes = format!(
                    "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n\
                     FIELDS x y z intensity{time_field}\nSIZE 4 4 4 4{time_size}\n\
                     TYPE F F F F{time_type}\nCOUNT 1 1 1 1{time_count}\nWIDTH {n}\nHEIGHT 1\n\
                     VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n",
                    n = pts.len()
                )
                .into_bytes();
                let omega = std::f32::consts::TAU * 10.0;
                for &i in &order {
                    for v in pts[i] {
                        bytes.extend_from_slice(&v.to_le_bytes());
                    }
                    if timed {
                        let t = 0.05 - pts[i][1].atan2(pts[i][0]) / omega;
                        bytes.extend_from_slice(&t.to_le_bytes());
                    }
                }
                std::fs::write(out.join(format!("{}.pcd", f.stem)), bytes).expect("pcd");
            }
        }
        stamps += &format!("{:.9}\n", f.stamp_s);
    }
    std::fs::write(out.join("timestamps.txt"), stamps).expect("timestamps");
    let k = d.calibration.intrinsics;
    let t = calib_core::geometry::pose_to_row_major(&d.calibration.t_cam_lidar);
    let rig = serde_json::json!({
        "camera": {"model": "pinhole", "width": k.width, "height": k.height,
                   "K": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]},
        "T_cam_lidar": t.to_vec(),
        "time_offset_s": calib_datasets::KITTI_IMAGE_DELAY_S,
    });
    let path = out.join("rig.json");
    std::fs::write(&path, rig.to_string()).expect("rig.json");
    path
}

/// Frames `range` of a KITTI drive as a folder of frames (`.bin` scans) whose images a lens
/// `model` (`"opencv"` or `"fisheye"`, coefficients `d`) has distorted, with the `rig.json` that
/// says so: the same camera `K`, the same calibration. Returns the rig path.
pub fn write_warped_frames_dir(
    drive: &Path,
    out: &Path,
    range: std::ops::Range<usize>,
    model: &str,
    d: &[f64],
) -> PathBuf {
    let rig = write_frames_dir(drive, out, range, ScanFiles::Bin);
    let lens = match model {
        "fisheye" => calib_core::CameraModel::Fisheye(d.try_into().expect("4 coefficients")),
        _ => calib_core::CameraModel::opencv(d).expect("4, 5 or 8 coefficients"),
    };
    let k = calib_datasets::RawDrive::open(drive)
        .expect("KITTI drive")
        .calibration
        .intrinsics;
    for entry in std::fs::read_dir(out).expect("folder") {
        let path = entry.expect("entry").path();
        if path.extension().is_some_and(|e| e == "png") {
            let rect = calib_datasets::kitti::read_png(&path).expect("png");
            let raw = calib_datasets::warp::distort_image(&rect, &k, &lens);
            let color = match raw.format {
                calib_core::PixelFormat::Gray8 => image::ExtendedColorType::L8,
                calib_core::PixelFormat::Rgb8 => image::ExtendedColorType::Rgb8,
            };
            image::save_buffer(&path, &raw.data, raw.width, raw.height, color).expect("png");
        }
    }
    let mut r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&rig).expect("rig.json")).expect("JSON");
    r["camera"]["model"] = model.into();
    r["camera"]["D"] = d.to_vec().into();
    std::fs::write(&rig, r.to_string()).expect("rig.json");
    rig
}

/// The shared OpenCalib sample (one frame of a distorted 1920×1200 camera and an unorganised ascii
/// PCD). Panics when it is missing.
pub fn opencalib_sample() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/other/opencalib_manual_calib_0");
    assert!(
        p.is_dir(),
        "OpenCalib sample missing at {} — the shared data must sit beside the repository",
        p.display()
    );
    p
}

/// The Python with the interop packages (`rosbags`, `cyclonedds`, `numpy`) that `.ci/run` installs
/// into a virtual environment and names in `CALIB_INTEROP_PYTHON`. Panics when it is not there:
/// the interop tests must never pass by skipping.
pub fn interop_python() -> PathBuf {
    let p = std::env::var_os("CALIB_INTEROP_PYTHON").map(PathBuf::from);
    match p {
        Some(p) if p.is_file() => p,
        _ => panic!(
            "CALIB_INTEROP_PYTHON must name a Python with rosbags, cyclonedds and numpy; .ci/run \
             makes one (python3 -m venv V && V/bin/pip install -r tests/interop/requirements.txt)"
        ),
    }
}

/// A script of `tests/interop`.
pub fn interop_script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("interop")
        .join(name)
}
