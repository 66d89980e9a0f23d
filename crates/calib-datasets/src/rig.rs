//! A rig: the camera (size, `K`, lens model) and the initial extrinsic, from `rig.json` or from
//! OpenCalib's sample layouts.
//!
//! `rig.json`:
//! ```json
//! {"camera": {"model": "opencv", "width": 1920, "height": 1200,
//!             "K": [fx, 0, cx, 0, fy, cy, 0, 0, 1], "D": [k1, k2, p1, p2]},
//!  "T_cam_lidar": [16 numbers, row-major],
//!  "time_offset_s": 0.0}
//! ```
//! `model` is `pinhole` (no `D`), `opencv` (4, 5 or 8 coefficients) or `fisheye` (4); `time_offset_s`
//! (optional) is when the image shows after the LiDAR faced the camera.

use std::path::Path;

use calib_core::geometry::{Intrinsics, Pose, pose_from_row_major};
use calib_core::{Camera, CameraModel};
use serde_json::Value;

use crate::error::ReadError;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rig {
    pub camera: Camera,
    pub t_cam_lidar: Pose,
    pub time_offset_s: Option<f64>,
    /// The layout gives no image size, or one known to be unreliable (OpenCalib's `img_dist_w/h`
    /// disagree with its own sample image): the frames' images set it.
    pub size_from_images: bool,
}

impl Rig {
    /// A rig from `rig.json`, an OpenCalib `calib.txt`, or a folder holding OpenCalib's
    /// `*-intrinsic.json` and `*-extrinsic.json`.
    pub fn read(path: &Path) -> Result<Rig, ReadError> {
        if path.is_dir() {
            return read_opencalib_dir(path);
        }
        let text = std::fs::read_to_string(path).map_err(|e| ReadError::io(path, e))?;
        if path.extension().is_some_and(|e| e == "txt") {
            return parse_calib_txt(&text, path);
        }
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| ReadError::at_line(path, e.line(), format!("not valid JSON: {e}")))?;
        parse_rig_json(&v, path)
    }

    /// The same rig with the image size the frames have.
    pub fn with_size(mut self, width: u32, height: u32) -> Rig {
        self.camera.k.width = width;
        self.camera.k.height = height;
        self.size_from_images = false;
        self
    }
}

fn numbers(v: &Value, field: &str, path: &Path) -> Result<Vec<f64>, ReadError> {
    let bad = || ReadError::format(path, format!("{field}: expected an array of numbers"));
    let arr = v.as_array().ok_or_else(bad)?;
    let out: Vec<f64> = arr
        .iter()
        .map(Value::as_f64)
        .collect::<Option<_>>()
        .ok_or_else(bad)?;
    if out.iter().any(|x| !x.is_finite()) {
        return Err(ReadError::format(path, format!("{field}: not finite")));
    }
    Ok(out)
}

/// `[[a, b], [c, d]]` or `[a, b, c, d]` as one list.
fn flat_numbers(v: &Value, field: &str, path: &Path) -> Result<Vec<f64>, ReadError> {
    match v.as_array() {
        Some(rows) if rows.iter().all(Value::is_array) => {
            let mut out = Vec::new();
            for (i, r) in rows.iter().enumerate() {
                out.extend(numbers(r, &format!("{field}[{i}]"), path)?);
            }
            Ok(out)
        }
        _ => numbers(v, field, path),
    }
}

fn intrinsics(
    k: &[f64],
    width: u32,
    height: u32,
    field: &str,
    path: &Path,
) -> Result<Intrinsics, ReadError> {
    if k.len() != 9 {
        return Err(ReadError::format(
            path,
            format!(
                "{field}: expected 9 numbers (3×3 row-major), got {}",
                k.len()
            ),
        ));
    }
    if k[0] <= 0.0 || k[4] <= 0.0 || k[1] != 0.0 || k[3] != 0.0 || k[6..] != [0.0, 0.0, 1.0] {
        return Err(ReadError::format(
            path,
            format!("{field}: not [fx 0 cx; 0 fy cy; 0 0 1] with fx, fy > 0: {k:?}"),
        ));
    }
    Ok(Intrinsics {
        fx: k[0],
        fy: k[4],
        cx: k[2],
        cy: k[5],
        width,
        height,
    })
}

fn model(name: &str, d: &[f64], field: &str, path: &Path) -> Result<CameraModel, ReadError> {
    let bad = |want: &str| {
        ReadError::format(
            path,
            format!(
                "{field}: the {name} model takes {want} coefficients, got {}",
                d.len()
            ),
        )
    };
    match name {
        "pinhole" if d.iter().all(|&x| x == 0.0) => Ok(CameraModel::Pinhole),
        "pinhole" => Err(bad("no (or all-zero)")),
        "opencv" => CameraModel::opencv(d).ok_or_else(|| bad("4, 5 or 8")),
        "fisheye" => {
            let c: [f64; 4] = d.try_into().map_err(|_| bad("4"))?;
            Ok(CameraModel::Fisheye(c))
        }
        other => Err(ReadError::format(
            path,
            format!("camera.model: {other:?} is not pinhole, opencv or fisheye"),
        )),
    }
}

fn pose(m: &[f64], field: &str, path: &Path) -> Result<Pose, ReadError> {
    let m: [f64; 16] = match m.len() {
        16 => m.try_into().expect("16"),
        12 => {
            let mut full = [0.0; 16];
            full[..12].copy_from_slice(m);
            full[15] = 1.0;
            full
        }
        n => {
            return Err(ReadError::format(
                path,
                format!("{field}: expected 16 numbers (4×4 row-major) or 12 (3×4), got {n}"),
            ));
        }
    };
    pose_from_row_major(&m).ok_or_else(|| {
        ReadError::format(
            path,
            format!("{field}: not a rigid transform (rotation not orthonormal)"),
        )
    })
}

fn parse_rig_json(v: &Value, path: &Path) -> Result<Rig, ReadError> {
    let missing = |f: &str| ReadError::format(path, format!("missing field {f}"));
    let cam = v.get("camera").ok_or_else(|| missing("camera"))?;
    let size = |f: &str| -> Result<u32, ReadError> {
        let x = cam.get(f).ok_or_else(|| missing(&format!("camera.{f}")))?;
        x.as_u64()
            .filter(|&n| n > 0 && n <= 16384)
            .map(|n| n as u32)
            .ok_or_else(|| {
                ReadError::format(
                    path,
                    format!("camera.{f}: expected a size in pixels, got {x}"),
                )
            })
    };
    let (width, height) = (size("width")?, size("height")?);
    let k = numbers(
        cam.get("K").ok_or_else(|| missing("camera.K"))?,
        "camera.K",
        path,
    )?;
    let k = intrinsics(&k, width, height, "camera.K", path)?;
    let name = match cam.get("model") {
        None => "pinhole",
        Some(m) => m
            .as_str()
            .ok_or_else(|| ReadError::format(path, "camera.model: expected a string".into()))?,
    };
    let d = match cam.get("D") {
        None => Vec::new(),
        Some(d) => numbers(d, "camera.D", path)?,
    };
    let model = model(name, &d, "camera.D", path)?;
    let (t_cam_lidar, time_offset_s) = extrinsic_fields(v, path)?;
    Ok(Rig {
        camera: Camera { k, model },
        t_cam_lidar,
        time_offset_s,
        size_from_images: false,
    })
}

/// `T_cam_lidar` and the optional `time_offset_s` of a rig.json (or of a file with only those).
fn extrinsic_fields(v: &Value, path: &Path) -> Result<(Pose, Option<f64>), ReadError> {
    let t = numbers(
        v.get("T_cam_lidar")
            .ok_or_else(|| ReadError::format(path, "missing field T_cam_lidar".into()))?,
        "T_cam_lidar",
        path,
    )?;
    let time_offset_s = match v.get("time_offset_s") {
        None | Some(Value::Null) => None,
        Some(x) => Some(
            x.as_f64()
                .filter(|t| t.is_finite() && t.abs() < 1.0)
                .ok_or_else(|| {
                    ReadError::format(
                        path,
                        format!("time_offset_s: expected seconds (|t| < 1), got {x}"),
                    )
                })?,
        ),
    };
    Ok((pose(&t, "T_cam_lidar", path)?, time_offset_s))
}

/// The initial extrinsic of a source that brings its own camera (a bag), and the camera timing
/// when the file has one: a JSON file with `T_cam_lidar` (and optionally `time_offset_s`; a
/// rig.json is one, its camera is not used), or a KITTI drive folder (its calibration, and
/// [`crate::KITTI_IMAGE_DELAY_S`]).
pub fn read_extrinsic(path: &Path) -> Result<(Pose, Option<f64>), ReadError> {
    if path.is_dir() {
        let drive = crate::RawDrive::open(path)?;
        return Ok((
            drive.calibration.t_cam_lidar,
            Some(crate::KITTI_IMAGE_DELAY_S),
        ));
    }
    extrinsic_fields(&read_json(path)?, path)
}

/// The one top-level object of an OpenCalib JSON file (named after the sensor pair), its `param`.
fn opencalib_param<'a>(v: &'a Value, path: &Path) -> Result<&'a Value, ReadError> {
    v.as_object()
        .and_then(|o| o.values().next())
        .and_then(|s| s.get("param"))
        .ok_or_else(|| ReadError::format(path, "expected {\"<name>\": {\"param\": …}}".into()))
}

fn read_json(path: &Path) -> Result<Value, ReadError> {
    let text = std::fs::read_to_string(path).map_err(|e| ReadError::io(path, e))?;
    serde_json::from_str(&text)
        .map_err(|e| ReadError::at_line(path, e.line(), format!("not valid JSON: {e}")))
}

/// OpenCalib's `*-intrinsic.json` (`cam_K`, `cam_dist`: the OpenCV model) and `*-extrinsic.json`
/// (`sensor_calib`: T_cam_lidar, `time_lag`).
fn read_opencalib_dir(dir: &Path) -> Result<Rig, ReadError> {
    let find = |suffix: &str| -> Result<std::path::PathBuf, ReadError> {
        let entries = std::fs::read_dir(dir).map_err(|e| ReadError::io(dir, e))?;
        let mut hits: Vec<_> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.to_string_lossy().ends_with(suffix))
            .collect();
        hits.sort();
        match hits.len() {
            1 => Ok(hits.remove(0)),
            0 => Err(ReadError::format(
                dir,
                format!("no *{suffix} (an OpenCalib rig folder needs one)"),
            )),
            _ => Err(ReadError::format(
                dir,
                format!("more than one *{suffix}: {hits:?}"),
            )),
        }
    };
    let ipath = find("-intrinsic.json")?;
    let iv = read_json(&ipath)?;
    let ip = opencalib_param(&iv, &ipath)?;
    let k = flat_numbers(
        ip.get("cam_K")
            .and_then(|k| k.get("data"))
            .ok_or_else(|| ReadError::format(&ipath, "missing field param.cam_K.data".into()))?,
        "param.cam_K.data",
        &ipath,
    )?;
    let d = match ip.get("cam_dist").and_then(|d| d.get("data")) {
        None => Vec::new(),
        Some(d) => flat_numbers(d, "param.cam_dist.data", &ipath)?,
    };
    let size = |f: &str| ip.get(f).and_then(Value::as_u64).unwrap_or(0) as u32;
    let k = intrinsics(
        &k,
        size("img_dist_w"),
        size("img_dist_h"),
        "param.cam_K.data",
        &ipath,
    )?;
    let model = if d.is_empty() {
        CameraModel::Pinhole
    } else {
        model("opencv", &d, "param.cam_dist.data", &ipath)?
    };
    let epath = find("-extrinsic.json")?;
    let ev = read_json(&epath)?;
    let ep = opencalib_param(&ev, &epath)?;
    let t = flat_numbers(
        ep.get("sensor_calib")
            .and_then(|t| t.get("data"))
            .ok_or_else(|| {
                ReadError::format(&epath, "missing field param.sensor_calib.data".into())
            })?,
        "param.sensor_calib.data",
        &epath,
    )?;
    Ok(Rig {
        camera: Camera { k, model },
        t_cam_lidar: pose(&t, "param.sensor_calib.data", &epath)?,
        time_offset_s: ep.get("time_lag").and_then(Value::as_f64),
        size_from_images: true,
    })
}

/// OpenCalib's `calib.txt`: `K:` (9 numbers), `D:` (4, 5 or 8), `T:` (12, a 3×4 T_cam_lidar) lines;
/// other lines are skipped. It has no image size: the frames give it.
fn parse_calib_txt(text: &str, path: &Path) -> Result<Rig, ReadError> {
    let mut k = None;
    let mut d = Vec::new();
    let mut t = None;
    for (i, line) in text.lines().enumerate() {
        let Some((key, rest)) = line.split_once(':') else {
            continue;
        };
        let key = key.trim();
        if !matches!(key, "K" | "D" | "T") {
            continue;
        }
        let vals: Vec<f64> = rest
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|e| ReadError::at_line(path, i + 1, format!("{key}: {e}")))?;
        match key {
            "K" => k = Some((vals, i + 1)),
            "D" => d = vals,
            _ => t = Some((vals, i + 1)),
        }
    }
    let (k, kline) = k.ok_or_else(|| ReadError::format(path, "no K: line".into()))?;
    let (t, tline) = t.ok_or_else(|| ReadError::format(path, "no T: line".into()))?;
    let k = intrinsics(&k, 0, 0, &format!("K (line {kline})"), path)?;
    let model = if d.is_empty() {
        CameraModel::Pinhole
    } else {
        model("opencv", &d, "D", path)?
    };
    Ok(Rig {
        camera: Camera { k, model },
        t_cam_lidar: pose(&t, &format!("T (line {tline})"), path)?,
        time_offset_s: None,
        size_from_images: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str, text: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("calib-rig-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const T: &str = "[0,-1,0,0.1, 0,0,-1,0.2, 1,0,0,0.3, 0,0,0,1]";

    #[test]
    fn reads_each_model() {
        let p = tmp(
            "rig.json",
            &format!(
                r#"{{"camera": {{"model": "fisheye", "width": 640, "height": 480,
                "K": [300, 0, 320, 0, 301, 240, 0, 0, 1], "D": [0.1, 0.01, 0, 0]}},
                "T_cam_lidar": {T}, "time_offset_s": 0.004}}"#
            ),
        );
        let rig = Rig::read(&p).unwrap();
        assert_eq!(
            rig.camera.model,
            CameraModel::Fisheye([0.1, 0.01, 0.0, 0.0])
        );
        assert_eq!((rig.camera.k.fy, rig.camera.k.width), (301.0, 640));
        assert_eq!(rig.time_offset_s, Some(0.004));
        assert!((rig.t_cam_lidar.translation.vector.z - 0.3).abs() < 1e-12);
        let p = tmp(
            "pin.json",
            &format!(
                r#"{{"camera": {{"width": 64, "height": 48, "K": [50,0,32,0,50,24,0,0,1]}},
                "T_cam_lidar": {T}}}"#
            ),
        );
        assert_eq!(Rig::read(&p).unwrap().camera.model, CameraModel::Pinhole);
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (
                r#"{"camera": {"width": 64, "height": 48, "K": [50,0,32,0,50,24,0,0]}, "T_cam_lidar": T}"#,
                "camera.K",
            ),
            (
                r#"{"camera": {"model": "opencv", "width": 64, "height": 48, "K": [50,0,32,0,50,24,0,0,1], "D": [1,2,3]}, "T_cam_lidar": T}"#,
                "camera.D",
            ),
            (
                r#"{"camera": {"model": "kb", "width": 64, "height": 48, "K": [50,0,32,0,50,24,0,0,1]}, "T_cam_lidar": T}"#,
                "camera.model",
            ),
            (
                r#"{"camera": {"width": 64, "height": 48, "K": [50,0,32,0,50,24,0,0,1]}, "T_cam_lidar": [1,2,3]}"#,
                "T_cam_lidar",
            ),
            (
                r#"{"camera": {"width": 0, "height": 48, "K": [50,0,32,0,50,24,0,0,1]}, "T_cam_lidar": T}"#,
                "camera.width",
            ),
            (r#"{"T_cam_lidar": T}"#, "camera"),
        ];
        for (text, field) in cases {
            let p = tmp("bad.json", &text.replace(": T}", &format!(": {T}}}")));
            let e = Rig::read(&p).unwrap_err().to_string();
            assert!(e.contains("bad.json") && e.contains(field), "{field}: {e}");
        }
        let p = tmp("broken.json", "{\n\"camera\": ,\n}");
        let e = Rig::read(&p).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
    }

    #[test]
    fn reads_calib_txt() {
        let p = tmp(
            "calib.txt",
            "# a rig\nK: 1000 0 960 0 1001 600 0 0 1\nD: -0.1 0.05 0.001 0.002 0\n\
             T: 0 -1 0 0.1 0 0 -1 0.2 1 0 0 0.3\n",
        );
        let rig = Rig::read(&p).unwrap();
        assert!(rig.size_from_images);
        assert!(
            matches!(rig.camera.model, CameraModel::OpenCv(d) if d[0] == -0.1 && d[3] == 0.002)
        );
        let p = tmp(
            "calib_bad.txt",
            "K: 1000 0 960 0 1001 600 0 0 1\nT: 0 -1 x\n",
        );
        let e = Rig::read(&p).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("T"), "{e}");
    }
}
