//! KITTI readers: raw drives (`image_02/data/*.png`, `velodyne_points/data/*.bin`, timestamps,
//! `calib_cam_to_cam.txt` + `calib_velo_to_cam.txt` in the drive folder or its parent) and object
//! folders (`image_2`, `velodyne`, `calib/<id>.txt`).
//!
//! Extrinsic for image_02 (raw): `T_cam_lidar = [I | K⁻¹·P_rect_02[:, 3]] · R_rect_00 · [R|T]_velo_to_cam`
//! with `K = P_rect_02[:, 0:3]`; for object folders the same with `P2`, `R0_rect`, `Tr_velo_to_cam`.
//! The `[I | K⁻¹ p₄]` factor moves the origin into camera 2's rectified frame, so that `K · T_cam_lidar`
//! equals `P_rect_02 · R_rect_00 · [R|T]` exactly.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use calib_core::geometry::{Intrinsics, Pose, pose_from_matrix};
use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::error::ReadError;

/// One decoded image.
#[derive(Clone, Debug)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub format: calib_core::PixelFormat,
    pub data: Vec<u8>,
}

impl Image {
    pub fn view(&self) -> calib_core::ImageView<'_> {
        calib_core::ImageView {
            width: self.width,
            height: self.height,
            stride: self.width as usize * self.format.bytes_per_pixel(),
            format: self.format,
            data: &self.data,
        }
    }
}

/// Read a Velodyne `.bin`: little-endian f32 `x, y, z, reflectance` per point.
pub fn read_velodyne_bin(path: &Path) -> Result<Vec<[f32; 4]>, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::io(path, e))?;
    parse_velodyne_bin(&bytes).map_err(|problem| ReadError::format(path, problem))
}

/// Parse the bytes of a Velodyne `.bin`; the error says what is wrong.
pub fn parse_velodyne_bin(bytes: &[u8]) -> Result<Vec<[f32; 4]>, String> {
    let n = check_velodyne_bin(bytes)?;
    Ok((0..n).map(|i| velodyne_point(bytes, i)).collect())
}

/// Check the bytes of a Velodyne `.bin` without decoding them into a buffer (a producer then decodes
/// each point straight into shared memory with [`velodyne_point`]): the number of points, or what is
/// wrong.
pub fn check_velodyne_bin(bytes: &[u8]) -> Result<usize, String> {
    if bytes.is_empty() {
        return Err("empty scan (0 bytes)".into());
    }
    if !bytes.len().is_multiple_of(16) {
        return Err(format!(
            "size {} bytes is not a multiple of 16 (4 little-endian f32 per point)",
            bytes.len()
        ));
    }
    let n = bytes.len() / 16;
    for i in 0..n {
        let p = velodyne_point(bytes, i);
        if !p.iter().all(|v| v.is_finite()) {
            return Err(format!("point {i} has a non-finite value {p:?}"));
        }
    }
    Ok(n)
}

/// Point `i` of checked `.bin` bytes.
#[inline]
pub fn velodyne_point(bytes: &[u8], i: usize) -> [f32; 4] {
    let c = &bytes[16 * i..16 * i + 16];
    let f = |k: usize| f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]]);
    [f(0), f(1), f(2), f(3)]
}

/// Decode a PNG (8-bit gray or RGB/RGBA, converted to RGB).
pub fn read_png(path: &Path) -> Result<Image, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::io(path, e))?;
    decode_png(&bytes).map_err(|problem| ReadError::format(path, problem))
}

pub fn decode_png(bytes: &[u8]) -> Result<Image, String> {
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| format!("not a valid PNG: {e}"))?;
    to_image(img)
}

/// A PNG or a JPEG, told apart by content.
pub fn decode_image(bytes: &[u8]) -> Result<Image, String> {
    let img =
        image::load_from_memory(bytes).map_err(|e| format!("not a valid PNG or JPEG: {e}"))?;
    to_image(img)
}

fn to_image(img: image::DynamicImage) -> Result<Image, String> {
    let (width, height) = (img.width(), img.height());
    if width == 0 || height == 0 {
        return Err("image has zero size".into());
    }
    Ok(match img {
        image::DynamicImage::ImageLuma8(g) => Image {
            width,
            height,
            format: calib_core::PixelFormat::Gray8,
            data: g.into_raw(),
        },
        other => Image {
            width,
            height,
            format: calib_core::PixelFormat::Rgb8,
            data: other.to_rgb8().into_raw(),
        },
    })
}

/// A KITTI calibration text file: `key: numbers…` per line (lines without numbers, such as
/// `calib_time`, are kept as empty lists).
#[derive(Clone, Debug)]
pub struct CalibFile {
    pub path: PathBuf,
    values: HashMap<String, (usize, Vec<f64>)>,
}

impl CalibFile {
    pub fn read(path: &Path) -> Result<Self, ReadError> {
        let text = std::fs::read_to_string(path).map_err(|e| ReadError::io(path, e))?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Self, ReadError> {
        let mut values = HashMap::new();
        for (i, line) in text.lines().enumerate() {
            let line_no = i + 1;
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let Some((key, rest)) = line.split_once(':') else {
                return Err(ReadError::at_line(
                    path,
                    line_no,
                    format!("expected `key: values`, got {line:?}"),
                ));
            };
            let key = key.trim().to_string();
            // Keys whose values are not numbers (calib_time) are not needed; keep them empty.
            let nums: Result<Vec<f64>, _> =
                rest.split_whitespace().map(str::parse::<f64>).collect();
            let nums = match nums {
                Ok(n) => n,
                Err(_) if key.contains("time") => Vec::new(),
                Err(e) => return Err(ReadError::at_line(path, line_no, format!("key {key}: {e}"))),
            };
            if nums.iter().any(|v| !v.is_finite()) {
                return Err(ReadError::at_line(
                    path,
                    line_no,
                    format!("key {key} has a non-finite value"),
                ));
            }
            values.insert(key, (line_no, nums));
        }
        Ok(CalibFile {
            path: path.to_path_buf(),
            values,
        })
    }

    /// The numbers of `key`, which must have exactly `n` of them.
    pub fn get(&self, key: &str, n: usize) -> Result<&[f64], ReadError> {
        match self.values.get(key) {
            None => Err(ReadError::format(&self.path, format!("missing key {key}"))),
            Some((line, v)) if v.len() != n => Err(ReadError::at_line(
                &self.path,
                *line,
                format!("key {key} has {} numbers, expected {n}", v.len()),
            )),
            Some((_, v)) => Ok(v),
        }
    }

    pub fn has(&self, key: &str) -> bool {
        self.values.contains_key(key)
    }
}

/// Camera intrinsics and extrinsic of one KITTI camera.
#[derive(Clone, Copy, Debug)]
pub struct Calibration {
    pub intrinsics: Intrinsics,
    pub t_cam_lidar: Pose,
}

/// Compose `T_cam_lidar` from a 3×4 rectified projection, the 3×3 rectifying rotation and the 3×4
/// LiDAR→camera transform; `source` names the file for errors.
fn compose(
    p: &[f64],
    r_rect: &[f64],
    velo: &Matrix4<f64>,
    size: (u32, u32),
    source: &Path,
) -> Result<Calibration, ReadError> {
    let k = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
    let p4 = Vector3::new(p[3], p[7], p[11]);
    let Some(kinv) = k.try_inverse() else {
        return Err(ReadError::format(
            source,
            "projection matrix has a singular K".into(),
        ));
    };
    let mut shift = Matrix4::identity();
    shift.fixed_view_mut::<3, 1>(0, 3).copy_from(&(kinv * p4));
    let mut rr = Matrix4::identity();
    rr.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::from_row_slice(r_rect));
    let t = shift * rr * velo;
    let Some(pose) = pose_from_matrix(&t) else {
        return Err(ReadError::format(
            source,
            "the LiDAR→camera transform is not rigid".into(),
        ));
    };
    if p[0] <= 0.0 || p[5] <= 0.0 {
        return Err(ReadError::format(
            source,
            "focal lengths must be positive".into(),
        ));
    }
    Ok(Calibration {
        intrinsics: Intrinsics {
            fx: p[0],
            fy: p[5],
            cx: p[2],
            cy: p[6],
            width: size.0,
            height: size.1,
        },
        t_cam_lidar: pose,
    })
}

fn rt_to_matrix(r: &[f64], t: &[f64]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::from_row_slice(r));
    m.fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&Vector3::new(t[0], t[1], t[2]));
    m
}

/// Raw-drive calibration of camera 2 from the two calibration files.
pub fn raw_calibration(
    cam_to_cam: &Path,
    velo_to_cam: &Path,
    size: (u32, u32),
) -> Result<Calibration, ReadError> {
    let c = CalibFile::read(cam_to_cam)?;
    let v = CalibFile::read(velo_to_cam)?;
    let p = c.get("P_rect_02", 12)?;
    let r_rect = c.get("R_rect_00", 9)?;
    let velo = rt_to_matrix(v.get("R", 9)?, v.get("T", 3)?);
    if pose_from_matrix(&velo).is_none() {
        return Err(ReadError::format(velo_to_cam, "R is not a rotation".into()));
    }
    compose(p, r_rect, &velo, size, cam_to_cam)
}

/// Object-benchmark calibration (`P2`, `R0_rect`, `Tr_velo_to_cam`) from one file.
pub fn object_calibration(path: &Path, size: (u32, u32)) -> Result<Calibration, ReadError> {
    let c = CalibFile::read(path)?;
    let p = c.get("P2", 12)?;
    let r_rect = c.get("R0_rect", 9)?;
    let tr = c.get("Tr_velo_to_cam", 12)?;
    let mut velo = Matrix4::identity();
    for r in 0..3 {
        for col in 0..4 {
            velo[(r, col)] = tr[r * 4 + col];
        }
    }
    compose(p, r_rect, &velo, size, path)
}

/// One frame's files.
#[derive(Clone, Debug)]
pub struct FrameFiles {
    pub stem: String,
    pub image: PathBuf,
    pub scan: PathBuf,
    /// Seconds since the first frame of the drive (10 Hz index when no timestamps are present).
    pub stamp_s: f64,
    /// How long after the image's capture the scan's sweep ended (seconds), when the drive has
    /// both `image_02/timestamps.txt` and `velodyne_points/timestamps_end.txt`: a driver
    /// publishes a scan at its sweep's end, so the image is there first (about 40 ms on KITTI).
    pub scan_lag_s: Option<f64>,
}

/// A KITTI raw drive (camera 2 + Velodyne).
#[derive(Clone, Debug)]
pub struct RawDrive {
    pub root: PathBuf,
    pub frames: Vec<FrameFiles>,
    pub calibration: Calibration,
}

impl RawDrive {
    /// Open `dir`: the `*_sync` folder itself, or a folder above it (such as the shared data's
    /// `2011_09_26_drive_0013`, which holds `2011_09_26/2011_09_26_drive_0013_sync`).
    pub fn open(dir: &Path) -> Result<Self, ReadError> {
        let root = find_drive_root(dir)?;
        let img_dir = root.join("image_02").join("data");
        let velo_dir = root.join("velodyne_points").join("data");
        let images = list_stems(&img_dir, "png")?;
        let scans = list_stems(&velo_dir, "bin")?;
        let stamps = read_timestamps(&root.join("velodyne_points").join("timestamps.txt"))?;
        let image_stamps = read_stamps(&root.join("image_02").join("timestamps.txt"))?;
        let end_stamps = read_stamps(&root.join("velodyne_points").join("timestamps_end.txt"))?;
        let mut frames = Vec::new();
        for (i, (stem, image)) in images.iter().enumerate() {
            let Some(scan) = scans.get(stem) else {
                continue;
            };
            let index: usize = stem.parse().unwrap_or(i);
            let stamp_s = match &stamps {
                Some(s) => match s.get(index) {
                    Some(t) => *t,
                    None => {
                        return Err(ReadError::format(
                            &root.join("velodyne_points").join("timestamps.txt"),
                            format!("no timestamp for frame {stem}"),
                        ));
                    }
                },
                None => index as f64 * 0.1,
            };
            let scan_lag_s = match (&image_stamps, &end_stamps) {
                (Some(im), Some(end)) => match (im.get(index), end.get(index)) {
                    (Some(a), Some(b)) => Some(seconds_between(*a, *b)),
                    _ => None,
                },
                _ => None,
            };
            frames.push(FrameFiles {
                stem: stem.clone(),
                image: image.clone(),
                scan: scan.clone(),
                stamp_s,
                scan_lag_s,
            });
        }
        if frames.is_empty() {
            return Err(ReadError::format(
                &root,
                "no frame has both image_02/data/<n>.png and velodyne_points/data/<n>.bin".into(),
            ));
        }
        let cam = find_upwards(&root, "calib_cam_to_cam.txt")?;
        let velo = find_upwards(&root, "calib_velo_to_cam.txt")?;
        // The image size comes from the first image header (cheap: decode of one frame).
        let first = read_png(&frames[0].image)?;
        let calibration = raw_calibration(&cam, &velo, (first.width, first.height))?;
        Ok(RawDrive {
            root,
            frames,
            calibration,
        })
    }
}

fn find_drive_root(dir: &Path) -> Result<PathBuf, ReadError> {
    if !dir.is_dir() {
        return Err(ReadError::format(dir, "not a directory".into()));
    }
    if dir.join("image_02").is_dir() {
        return Ok(dir.to_path_buf());
    }
    let mut found = Vec::new();
    let mut stack = vec![(dir.to_path_buf(), 0)];
    while let Some((d, depth)) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                if p.join("image_02").is_dir() && p.join("velodyne_points").is_dir() {
                    found.push(p);
                } else if depth < 2 {
                    stack.push((p, depth + 1));
                }
            }
        }
    }
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(ReadError::format(
            dir,
            "no KITTI raw drive here (no folder with image_02/ and velodyne_points/)".into(),
        )),
        n => Err(ReadError::format(
            dir,
            format!("{n} drives found; point at one of them"),
        )),
    }
}

/// The calibration file in `dir` or its parent (the official layout keeps it beside the drives).
fn find_upwards(dir: &Path, name: &str) -> Result<PathBuf, ReadError> {
    for d in [Some(dir), dir.parent()].into_iter().flatten() {
        let p = d.join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(ReadError::format(
        dir,
        format!("{name} not found in this folder or its parent"),
    ))
}

fn list_stems(
    dir: &Path,
    ext: &str,
) -> Result<std::collections::BTreeMap<String, PathBuf>, ReadError> {
    let rd = std::fs::read_dir(dir).map_err(|e| ReadError::io(dir, e))?;
    let mut out = std::collections::BTreeMap::new();
    for e in rd.flatten() {
        let p = e.path();
        if p.extension().and_then(|x| x.to_str()) == Some(ext)
            && let Some(stem) = p.file_stem().and_then(|s| s.to_str())
        {
            out.insert(stem.to_string(), p.clone());
        }
    }
    Ok(out)
}

/// `YYYY-MM-DD HH:MM:SS.fffffffff` lines to seconds since the first line; `None` if the file is absent.
fn read_timestamps(path: &Path) -> Result<Option<Vec<f64>>, ReadError> {
    Ok(read_stamps(path)?.map(|stamps| {
        let first = stamps.first().copied().unwrap_or((0, 0.0));
        stamps
            .into_iter()
            .map(|t| seconds_between(first, t))
            .collect()
    }))
}

/// The lines of a timestamp file as `(day number, seconds of day)`; `None` if the file is absent.
fn read_stamps(path: &Path) -> Result<Option<Vec<(i64, f64)>>, ReadError> {
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|e| ReadError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let t = parse_stamp(line)
            .ok_or_else(|| ReadError::at_line(path, i + 1, format!("bad timestamp {line:?}")))?;
        out.push(t);
    }
    Ok(Some(out))
}

fn seconds_between((d0, s0): (i64, f64), (d1, s1): (i64, f64)) -> f64 {
    (d1 - d0) as f64 * 86400.0 + (s1 - s0)
}

/// `(day number, seconds of day)`: kept apart so nanosecond digits survive in an f64.
fn parse_stamp(s: &str) -> Option<(i64, f64)> {
    let (date, time) = s.split_once(' ')?;
    let d: Vec<i64> = date
        .split('-')
        .map(|x| x.parse().ok())
        .collect::<Option<_>>()?;
    let mut tp = time.split(':');
    let h: f64 = tp.next()?.parse().ok()?;
    let m: f64 = tp.next()?.parse().ok()?;
    let sec: f64 = tp.next()?.parse().ok()?;
    if d.len() != 3 {
        return None;
    }
    // Days from a fixed epoch are enough: only differences matter.
    let days = d[0] * 372 + d[1] * 31 + d[2];
    Some((days, h * 3600.0 + m * 60.0 + sec))
}

/// A KITTI object-benchmark folder (`image_2/`, `velodyne/`, `calib/`), each frame with its own
/// calibration.
#[derive(Clone, Debug)]
pub struct ObjectFolder {
    pub frames: Vec<(FrameFiles, PathBuf)>,
}

impl ObjectFolder {
    pub fn open(dir: &Path) -> Result<Self, ReadError> {
        let images = list_stems(&dir.join("image_2"), "png")?;
        let velo_dir = if dir.join("velodyne").is_dir() {
            dir.join("velodyne")
        } else {
            dir.join("velodyne_reduced")
        };
        let scans = list_stems(&velo_dir, "bin")?;
        let mut frames = Vec::new();
        for (i, (stem, image)) in images.iter().enumerate() {
            let Some(scan) = scans.get(stem) else {
                continue;
            };
            let calib = dir.join("calib").join(format!("{stem}.txt"));
            frames.push((
                FrameFiles {
                    stem: stem.clone(),
                    image: image.clone(),
                    scan: scan.clone(),
                    stamp_s: i as f64 * 0.1,
                    scan_lag_s: None,
                },
                calib,
            ));
        }
        if frames.is_empty() {
            return Err(ReadError::format(
                dir,
                "no frame has both image_2/<id>.png and velodyne/<id>.bin".into(),
            ));
        }
        Ok(ObjectFolder { frames })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bin_errors_name_the_problem() {
        assert!(parse_velodyne_bin(&[]).unwrap_err().contains("empty"));
        assert!(
            parse_velodyne_bin(&[0u8; 17])
                .unwrap_err()
                .contains("multiple of 16")
        );
        let mut b = vec![0u8; 32];
        b[16..20].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(parse_velodyne_bin(&b).unwrap_err().contains("point 1"));
        assert_eq!(parse_velodyne_bin(&[0u8; 32]).map(|v| v.len()), Ok(2));
    }

    #[test]
    fn calib_errors_name_the_line() {
        let p = Path::new("x.txt");
        let e = CalibFile::parse(p, "P2: 1 2 3\nR0_rect 1 2\n").unwrap_err();
        assert!(
            e.to_string().contains("x.txt") && e.to_string().contains("line 2"),
            "{e}"
        );
        let c = CalibFile::parse(p, "P2: 1 2 3\n").expect("parses");
        let e = c.get("P2", 12).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("3 numbers"), "{e}");
        assert!(
            c.get("R0_rect", 9)
                .unwrap_err()
                .to_string()
                .contains("missing key R0_rect")
        );
        assert!(
            CalibFile::parse(p, "P2: 1 x 3\n")
                .unwrap_err()
                .to_string()
                .contains("line 1")
        );
    }

    #[test]
    fn truncated_png_is_an_error() {
        let e = decode_png(&[0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a, 0, 0]).unwrap_err();
        assert!(e.contains("PNG"), "{e}");
    }

    #[test]
    fn timestamps_parse() {
        let a = parse_stamp("2011-09-26 13:10:51.158069617").expect("stamp");
        let b = parse_stamp("2011-09-26 13:10:51.261567322").expect("stamp");
        assert_eq!(a.0, b.0);
        assert!((b.1 - a.1 - 0.103497705).abs() < 1e-9);
    }
}
