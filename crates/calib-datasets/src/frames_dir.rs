//! A folder of frames, the simplest layout a user can make from any recording: `NAME.{png,jpg,jpeg}`
//! and `NAME.{pcd,bin}` paired by name, in name order, with an optional `timestamps.txt` (one time in
//! seconds per line, one line per frame, in order; without it, 10 Hz).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::ReadError;
use crate::kitti::{Image, read_velodyne_bin};
use crate::pcd::read_pcd;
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

    /// Frame `j`'s image and scan (in the order the LiDAR stage reads rings from).
    pub fn load(&self, j: usize) -> Result<(Image, Vec<[f32; 4]>), ReadError> {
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
        let scan = if is_pcd {
            read_pcd(&f.scan)?.into_scan_order()
        } else {
            read_velodyne_bin(&f.scan)?
        };
        Ok((image, scan))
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
