//! The error-over-frames plot and the projection overlays.

use std::path::Path;

use anyhow::{Context, Result};
use calib_core::geometry::{Intrinsics, Pose, Projection};
use calib_core::{Estimator, PixelFormat};
use calib_datasets::Image;
use plotters::prelude::*;

use crate::report::FrameRecord;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The font is compiled in, so registration only fails if the bytes are not a font.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Rotation (per camera axis) and translation error against the frame index, drift events as
/// vertical lines.
pub fn error_plot(path: &Path, frames: &[FrameRecord], events: &[u64]) -> Result<()> {
    register_font();
    let (w, h) = (1400u32, 900u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(h / 2);
        let n = frames.len().max(2) as f64;
        let rot_max = frames
            .iter()
            .flat_map(|r| r.rot_err_deg.iter().chain(r.uncorrected_rot_err_deg.iter()))
            .fold(0.2f64, |a, v| a.max(v.abs()))
            * 1.1;
        let tr_max = frames
            .iter()
            .flat_map(|r| r.trans_err_m.iter().chain(r.uncorrected_trans_err_m.iter()))
            .fold(0.01f64, |a, v| a.max(v.abs()))
            * 110.0;
        let colors = [RED, RGBColor(0, 150, 0), BLUE];
        let panel = |area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
                     title: &str,
                     ymax: f64,
                     unit: &str,
                     get: &dyn Fn(&FrameRecord) -> [f64; 3],
                     names: [&str; 3]|
         -> Result<()> {
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(60)
                .build_cartesian_2d(0f64..n, -ymax..ymax)?;
            chart
                .configure_mesh()
                .x_desc("frame")
                .y_desc(unit)
                .label_style(("sans-serif", 15))
                .draw()?;
            for &e in events {
                chart.draw_series(LineSeries::new(
                    vec![(e as f64, -ymax), (e as f64, ymax)],
                    BLACK.mix(0.25),
                ))?;
            }
            for (a, name) in names.iter().enumerate() {
                let c = colors[a];
                chart
                    .draw_series(LineSeries::new(
                        frames.iter().map(|r| (r.frame as f64, get(r)[a])),
                        c.stroke_width(2),
                    ))?
                    .label(*name)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 15))
                .draw()?;
            Ok(())
        };
        panel(
            &top,
            "rotation error of the estimate (grey lines: drift events)",
            rot_max,
            "deg",
            &|r| [r.rot_err_deg[0], r.rot_err_deg[1], r.rot_err_deg[2]],
            [
                "about camera x (pitch)",
                "about camera y (yaw)",
                "about camera z (roll)",
            ],
        )?;
        panel(
            &bottom,
            "translation error of the estimate",
            tr_max,
            "cm",
            &|r| {
                [
                    r.trans_err_m[0] * 100.0,
                    r.trans_err_m[1] * 100.0,
                    r.trans_err_m[2] * 100.0,
                ]
            },
            ["x (right)", "y (down)", "z (forward)"],
        )?;
        root.present()?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    img.save(path)?;
    Ok(())
}

/// The image twice, stacked: LiDAR line points projected with the starting calibration (top) and with
/// the estimate after this frame (bottom). Red: horizontal line points, green: vertical ones, blue:
/// the LSD segments the score map is built from.
pub fn overlay(
    path: &Path,
    image: &Image,
    est: &Estimator,
    k: &Intrinsics,
    before: &Pose,
    after: &Pose,
) -> Result<()> {
    let (w, h) = (image.width, image.height);
    let base: image::RgbImage = match image.format {
        PixelFormat::Rgb8 => {
            image::RgbImage::from_raw(w, h, image.data.clone()).context("image size")?
        }
        PixelFormat::Gray8 => {
            let g = image::GrayImage::from_raw(w, h, image.data.clone()).context("image size")?;
            image::DynamicImage::ImageLuma8(g).to_rgb8()
        }
    };
    let mut out = image::RgbImage::new(w, h * 2);
    for (i, pose) in [before, after].into_iter().enumerate() {
        let y0 = i as u32 * h;
        for (x, y, p) in base.enumerate_pixels() {
            let g = ((p[0] as u32 + p[1] as u32 + p[2] as u32) / 6) as u8;
            out.put_pixel(x, y + y0, image::Rgb([g, g, g]));
        }
        for s in est.segments() {
            let n = ((s[2] - s[0]).hypot(s[3] - s[1]) * 2.0) as usize + 1;
            for t in 0..=n {
                let f = t as f32 / n as f32;
                let (x, y) = (
                    (s[0] + f * (s[2] - s[0])).round(),
                    (s[1] + f * (s[3] - s[1])).round(),
                );
                if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                    out.put_pixel(x as u32, y as u32 + y0, image::Rgb([60, 120, 255]));
                }
            }
        }
        let Some((hz, vt)) = est.newest_lines() else {
            continue;
        };
        let proj = Projection::new(k, pose);
        for (cloud, color) in [(hz, [255u8, 40, 40]), (vt, [40, 255, 40])] {
            let m = &proj.m;
            for j in 0..cloud.len() {
                let (x, y, z) = (cloud.x[j], cloud.y[j], cloud.z[j]);
                let wz = m[8] * x + m[9] * y + m[10] * z + m[11];
                if wz < 0.5 {
                    continue;
                }
                let u = ((m[0] * x + m[1] * y + m[2] * z + m[3]) / wz).round() as i64;
                let v = ((m[4] * x + m[5] * y + m[6] * z + m[7]) / wz).round() as i64;
                for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let (uu, vv) = (u + du, v + dv);
                    if uu >= 0 && vv >= 0 && uu < w as i64 && vv < h as i64 {
                        out.put_pixel(uu as u32, vv as u32 + y0, image::Rgb(color));
                    }
                }
            }
        }
    }
    out.save(path)?;
    Ok(())
}
