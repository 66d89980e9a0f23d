//! A folder of frames, the simplest layout a user can make from any recording: `NAME.{png,jpg,jpeg}`
//! and `NAME.{pcd,bin}` paired by name, in name order, with an optional `timestamps.txt` (one time in
//! seconds per line, one line per frame, in order; without it, 10 Hz).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::ReadError;
use crate::kitti::{Image, read_velodyne_bin};
use crate::pcd::{TimedScan, read_pcd};
use crate::rig::Rig;

#[derive(Clone, Debug)]
pub struct FolderFrame {
    pub stem: String,
    pub image: PathBuf,
    pub scan: PathBuf,
    pub stamp_s: f64,
}

#[derive(Clone, Debug)]
pub struct FramesDir {
    pub dir: PathBuf,
    pub rig: Rig,
    pub frames: Vec<FolderFrame>,
}

/// The rate assumed without `timestamps.txt`: the usual rate of a spinning LiDAR.
const DEFAULT_RATE_HZ: f64 = 10.0;

impl FramesDir {
    /// The frames of `dir` for `rig`. Every image needs its scan and every scan its image; the
    /// first image sets the camera's size when the rig's layout has none.
    pub fn open(dir: &Path, rig: Rig) -> Result<Self, ReadError> {
        let entries = std::fs::read_dir(dir).map_err(|e| ReadError::io(dir, e))?;
        let mut images: BTreeMap<String, PathBuf> = BTreeMap::new();
        let mut scans: BTreeMap<String, PathBuf> = BTreeMap::new();
        for e in entries {
            let path = e.map_err(|e| ReadError::io(dir, e))?.path();
            let (Some(stem), Some(ext)) = (path.file_stem(), path.extension()) else {
                continue;
            };
            let stem = stem.to_string_lossy().into_owned();
            let ext = ext.to_string_lossy().to_ascii_lowercase();
            let slot = match ext.as_str() {
                "png" | "jpg" | "jpeg" => &mut images,
                "pcd" | "bin" => &mut scans,
                _ => continue,
            };
            if let Some(other) = slot.insert(stem.clone(), path.clone()) {
                return Err(ReadError::format(
                    &path,
                    format!("two files for frame {stem:?}: this and {}", other.display()),
                ));
            }
        }
        for (stem, p) in &images {
            if !scans.contains_key(stem) {
                return Err(ReadError::format(
                    p,
                    format!("no {stem}.pcd or {stem}.bin beside it"),
                ));
            }
        }
        for (stem, p) in &scans {
            if !images.contains_key(stem) {
                return Err(ReadError::format(
                    p,
                    format!("no {stem}.png or {stem}.jpg beside it"),
                ));
            }
        }
        if images.is_empty() {
            return Err(ReadError::format(
                dir,
                "no frames (NAME.png or NAME.jpg with NAME.pcd or NAME.bin)".into(),
            ));
        }
        let stamps = read_timestamps(&dir.join("timestamps.txt"), images.len())?;
        let frames: Vec<FolderFrame> = images
            .into_iter()
            .zip(scans.into_values())
            .enumerate()
            .map(|(i, ((stem, image), scan))| FolderFrame {
                stem,
                image,
                scan,
                stamp_s: stamps.as_ref().map_or(i as f64 / DEFAULT_RATE_HZ, |s| s[i]),
            })
            .collect();
        let first = read_image(&frames[0].image)?;
        let k = rig.camera.k;
        let rig = if rig.size_from_images {
            rig.with_size(first.width, first.height)
        } else if (first.width, first.height) != (k.width, k.height) {
            return Err(ReadError::format(
                &frames[0].image,
                format!(
                    "image is {}x{}, the rig's camera is {}x{}",
                    first.width, first.height, k.width, k.height
                ),
            ));
        } else {
            rig
        };
        Ok(FramesDir {
            dir: dir.to_path_buf(),
            rig,
            frames,
        })
    }

    /// Frame `j`'s image, its scan and the scan's per-point times (a PCD with a time field).
    pub fn load(&self, j: usize) -> Result<(Image, TimedScan), ReadError> {
        let f = &self.frames[j];
        let image = read_image(&f.image)?;
        let k = self.rig.camera.k;
        if (image.width, image.height) != (k.width, k.height) {
            return Err(ReadError::format(
                &f.image,
                format!(
                    "image is {}x{}, the first frame's is {}x{}",
                    image.width, image.height, k.width, k.height
                ),
            ));
        }
        let is_pcd = f
            .scan
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("pcd"));
        let (scan, times) = if is_pcd {
            read_pcd(&f.scan)?.into_scan_order()
        } else {
            (read_velodyne_bin(&f.scan)?, None)
        };
        Ok((image, (scan, times)))
    }
}

/// PNG or JPEG, by content.
pub fn read_image(path: &Path) -> Result<Image, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::io(path, e))?;
    crate::kitti::decode_image(&bytes).map_err(|problem| ReadError::format(path, problem))
}

fn read_timestamps(path: &Path, frames: usize) -> Result<Option<Vec<f64>>, ReadError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(ReadError::io(path, e)),
    };
    let mut out = Vec::with_capacity(frames);
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let t: f64 = line
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite())
            .ok_or_else(|| {
                ReadError::at_line(path, i + 1, format!("{line:?} is not a time in seconds"))
            })?;
        if out.last().is_some_and(|&p| t <= p) {
            return Err(ReadError::at_line(
                path,
                i + 1,
                format!("time {t} does not increase"),
            ));
        }
        out.push(t);
    }
    if out.len() != frames {
        return Err(ReadError::format(
            path,
            format!("{} times for {frames} frames", out.len()),
        ));
    }
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("calib-frames-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn rig(size_from_images: bool) -> Rig {
        let k = calib_core::Intrinsics {
            fx: 50.0,
            fy: 50.0,
            cx: 32.0,
            cy: 24.0,
            width: 64,
            height: 48,
        };
        Rig {
            camera: calib_core::Camera::pinhole(k),
            t_cam_lidar: calib_core::Pose::identity(),
            time_offset_s: None,
            size_from_images,
        }
    }

    fn scan(path: &Path, n: usize) {
        let mut b = Vec::new();
        for i in 0..n {
            for v in [i as f32, 1.0, 2.0, 0.5] {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(path, b).unwrap();
    }

    /// JPEG and PNG frames paired with their scans by name, in name order, at 10 Hz without
    /// timestamps.txt; a rig without a size takes the first image's.
    #[test]
    fn pairs_jpeg_and_png_by_name_in_order() {
        let d = folder("pair");
        image::RgbImage::from_pixel(64, 48, image::Rgb([10, 200, 30]))
            .save(d.join("b.jpg"))
            .unwrap();
        image::GrayImage::new(64, 48).save(d.join("a.png")).unwrap();
        scan(&d.join("a.bin"), 3);
        scan(&d.join("b.bin"), 5);
        let f = FramesDir::open(&d, rig(false)).unwrap();
        let stems: Vec<_> = f.frames.iter().map(|f| f.stem.as_str()).collect();
        assert_eq!(stems, ["a", "b"]);
        assert_eq!((f.frames[0].stamp_s, f.frames[1].stamp_s), (0.0, 0.1));
        let (img, (pts, times)) = f.load(1).unwrap();
        assert!(times.is_none());
        assert_eq!((img.width, img.height, pts.len()), (64, 48, 5));
        assert_eq!(img.format, calib_core::PixelFormat::Rgb8);
        // A decoded JPEG is close to its colour, not equal.
        assert!(img.data[1] > 180 && img.data[0] < 40);
        let mut wrong = rig(true);
        wrong.camera.k.width = 10;
        assert_eq!(FramesDir::open(&d, wrong).unwrap().rig.camera.k.width, 64);
    }

    #[test]
    fn timestamps_must_match_the_frames_and_increase() {
        let d = folder("stamps");
        image::GrayImage::new(64, 48).save(d.join("a.png")).unwrap();
        scan(&d.join("a.bin"), 3);
        image::GrayImage::new(64, 48).save(d.join("b.png")).unwrap();
        scan(&d.join("b.bin"), 3);
        std::fs::write(d.join("timestamps.txt"), "5.0\n5.25\n").unwrap();
        let f = FramesDir::open(&d, rig(false)).unwrap();
        assert_eq!(f.frames[1].stamp_s, 5.25);
        std::fs::write(d.join("timestamps.txt"), "5.0\n4.0\n").unwrap();
        let e = FramesDir::open(&d, rig(false)).unwrap_err().to_string();
        assert!(e.contains("timestamps.txt, line 2"), "{e}");
        std::fs::write(d.join("timestamps.txt"), "5.0\n").unwrap();
        let e = FramesDir::open(&d, rig(false)).unwrap_err().to_string();
        assert!(e.contains("1 times for 2 frames"), "{e}");
    }
}
