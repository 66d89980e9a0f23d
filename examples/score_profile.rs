//! Score profile around a calibration: sweeps each of the six DoF of `T_cam_lidar` and prints the
//! window score (coarse and fine map) and the per-cloud means, so one can see whether the score peaks
//! at the calibration and how sharply.
//!
//! `cargo run --release -p calib-examples --example score_profile -- [DRIVE_DIR|synthetic] [FRAMES]
//! [START] [KEY=VALUE…]`: the keys of `EstimatorConfig::set`, plus `png=PATH` (an image of the newest
//! frame's line points at the calibration, coloured by their distance to the nearest image line) and
//! `steps=S` (profile steps of S·0.25° / S·2.5 cm instead of 0.25° / 2.5 cm).

use anyhow::{Context, Result};
use calib_core::Estimator;
use calib_core::geometry::{Delta, perturb};
use calib_core::score::Stage;
use calib_datasets::FrameSource;

fn main() -> Result<()> {
    let all: Vec<String> = std::env::args().collect();
    let (settings, args): (Vec<&String>, Vec<&String>) = all.iter().partition(|a| a.contains('='));
    let which = args.get(1).map(|s| s.as_str()).unwrap_or("synthetic");
    let frames: usize = args
        .get(2)
        .map(|s| s.parse())
        .transpose()
        .context("FRAMES must be a number")?
        .unwrap_or(3);
    let source = if which == "synthetic" {
        FrameSource::synthetic(1, frames)
    } else {
        FrameSource::kitti_raw(std::path::Path::new(which))?
    };
    let start: usize = args
        .get(3)
        .map(|s| s.parse())
        .transpose()
        .context("START must be a number")?
        .unwrap_or(0);
    let t = source.t_calib();
    let mut cfg = source.estimator_config();
    let (mut png, mut scale) = (None, 1.0f64);
    for kv in settings {
        if let Some(path) = kv.strip_prefix("png=") {
            png = Some(std::path::PathBuf::from(path));
        } else if let Some(v) = kv.strip_prefix("steps=") {
            scale = v
                .parse()
                .with_context(|| format!("{kv:?}: the value is not a number"))?;
        } else {
            cfg.set_pair(kv)?;
        }
    }
    let mut est = Estimator::new(cfg, source.intrinsics(), t);
    for j in start..(start + frames).min(source.len()) {
        let r = calib_examples::feed(&mut est, &source, j)?;
        println!(
            "frame {j}: {} h / {} v line points, {} segments, lidar {:?}",
            r.points_h, r.points_v, r.image.segments_kept, r.lidar
        );
    }
    // Where do the newest frame's line points land, at the calibration and off it?
    if let Some((hz, vt)) = est.newest_lines() {
        let k = source.intrinsics();
        let d2 = est.last_line_distance2();
        if let Some(path) = &png {
            // Gray image, kept segments blue, line points coloured by distance to the nearest line:
            // green <= 2 px, yellow <= 8 px, red beyond; horizontal points drawn as squares.
            let last = source.load((start + frames).min(source.len()) - 1)?;
            let (w, h) = (k.width, k.height);
            let mut img = image::RgbImage::new(w, h);
            let g = &last.image.data;
            for y in 0..h {
                for x in 0..w {
                    let i = (y * w + x) as usize * 3;
                    let v = ((g[i] as u32 + g[i + 1] as u32 + g[i + 2] as u32) / 6) as u8;
                    img.put_pixel(x, y, image::Rgb([v, v, v]));
                }
            }
            for s in est.segments() {
                let n = ((s[2] - s[0]).hypot(s[3] - s[1]) * 2.0) as usize + 1;
                for i in 0..=n {
                    let f = i as f32 / n as f32;
                    let (x, y) = (
                        (s[0] + f * (s[2] - s[0])).round() as u32,
                        (s[1] + f * (s[3] - s[1])).round() as u32,
                    );
                    if x < w && y < h {
                        img.put_pixel(x, y, image::Rgb([70, 110, 255]));
                    }
                }
            }
            let proj = calib_core::geometry::Projection::new(&k, &t);
            for (c, size) in [(hz, 1i64), (vt, 0)] {
                let m = &proj.m;
                for i in 0..c.len() {
                    let (x, y, z) = (c.x[i], c.y[i], c.z[i]);
                    let wz = m[8] * x + m[9] * y + m[10] * z + m[11];
                    let u = ((m[0] * x + m[1] * y + m[2] * z + m[3]) / wz).round() as i64;
                    let v = ((m[4] * x + m[5] * y + m[6] * z + m[7]) / wz).round() as i64;
                    if wz < 0.5 || u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
                        continue;
                    }
                    let d = d2[v as usize * w as usize + u as usize].sqrt();
                    let col = if d <= 2.0 {
                        [0, 255, 0]
                    } else if d <= 8.0 {
                        [255, 220, 0]
                    } else {
                        [255, 0, 0]
                    };
                    for du in -size..=size {
                        for dv in -size..=size {
                            let (uu, vv) = (u + du, v + dv);
                            if uu >= 0 && vv >= 0 && uu < w as i64 && vv < h as i64 {
                                img.put_pixel(uu as u32, vv as u32, image::Rgb(col));
                            }
                        }
                    }
                }
            }
            img.save(path)?;
        }
        for (name, off) in [
            ("calibration", [0.0, 0.0, 0.0]),
            ("rx +1°", [1.0, 0.0, 0.0]),
            ("ry +1°", [0.0, 1.0, 0.0]),
        ] {
            let p = perturb(
                &t,
                &Delta::new(
                    f64::to_radians(off[0]),
                    f64::to_radians(off[1]),
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                ),
            );
            let proj = calib_core::geometry::Projection::new(&k, &p);
            let mut line = String::new();
            for (cname, c) in [("h", hz), ("v", vt)] {
                let mut hist = [0usize; 5];
                let mut n = 0;
                for i in 0..c.len() {
                    let m = &proj.m;
                    let (x, y, z) = (c.x[i], c.y[i], c.z[i]);
                    let w = m[8] * x + m[9] * y + m[10] * z + m[11];
                    let u = ((m[0] * x + m[1] * y + m[2] * z + m[3]) / w).round();
                    let v = ((m[4] * x + m[5] * y + m[6] * z + m[7]) / w).round();
                    if w < 0.5 || u < 0.0 || v < 0.0 || u >= k.width as f32 || v >= k.height as f32
                    {
                        continue;
                    }
                    n += 1;
                    let d = d2[v as usize * k.width as usize + u as usize].sqrt();
                    let b = [1.0, 2.0, 4.0, 8.0]
                        .iter()
                        .position(|&t| d <= t)
                        .unwrap_or(4);
                    hist[b] += 1;
                }
                let pct: Vec<String> = hist
                    .iter()
                    .map(|&h| format!("{:2.0}", 100.0 * h as f64 / n.max(1) as f64))
                    .collect();
                line += &format!("  {cname} ({n:4}): d<=1,2,4,8,>8 px: {}%", pct.join(" "));
            }
            println!("{name:>12}:{line}");
        }
    }
    // The estimator may have moved; profile around the calibration itself. One row per DoF: the
    // window score at offsets -8..8 steps (0.25° or 2.5 cm, times `steps=`), as a share of the best
    // score of the row.
    let names = ["rx", "ry", "rz", "tx", "ty", "tz"];
    let (deg, cm) = (0.25 * scale, 2.5 * scale);
    for stage in [Stage::Coarse, Stage::Fine] {
        println!(
            "{} map: score / row max at offsets -{}°..+{}° ({deg}° steps) or -{}..+{} cm ({cm} cm steps)",
            stage.name(),
            8.0 * deg,
            8.0 * deg,
            8.0 * cm,
            8.0 * cm
        );
        for (axis, name) in names.iter().enumerate() {
            let row: Vec<f64> = (-8i32..=8)
                .map(|k| {
                    let mut d = Delta::zeros();
                    d[axis] = scale
                        * if axis < 3 {
                            (k as f64 * 0.25).to_radians()
                        } else {
                            k as f64 * 0.025
                        };
                    est.window_score(&perturb(&t, &d), stage)
                })
                .collect();
            let max = row.iter().cloned().fold(f64::MIN, f64::max);
            let argmax = row.iter().position(|&v| v == max).unwrap_or(8) as i32 - 8;
            let cells: Vec<String> = row
                .iter()
                .map(|v| format!("{:3.0}", 100.0 * v / max))
                .collect();
            println!("  {name}: {}   peak at {argmax:+} steps", cells.join(" "));
        }
    }
    Ok(())
}
