//! Test data for distorted cameras: a rectified image as a lens with distortion would have recorded
//! it, for a rig file that then says so. Each pixel of the distorted image looks up the ray its
//! lens model bends onto it (the model's distortion inverted by Newton's method) in the rectified
//! image; rays outside it are black, as the border of a real undistortion is.

use calib_core::{CameraModel, Intrinsics};

use crate::kitti::Image;

/// `image`, a pinhole camera's with intrinsics `k`, as the camera with the same `k` and the lens
/// `model` records it (`pixel = K · distort(X/Z, Y/Z)`, OpenCV's conventions).
pub fn distort_image(image: &Image, k: &Intrinsics, model: &CameraModel) -> Image {
    let (w, h) = (image.width as usize, image.height as usize);
    let bpp = image.format.bytes_per_pixel();
    let mut data = vec![0u8; image.data.len()];
    for v in 0..h {
        for u in 0..w {
            let xd = (u as f64 - k.cx) / k.fx;
            let yd = (v as f64 - k.cy) / k.fy;
            let Some((x, y)) = undistort(model, xd, yd) else {
                continue;
            };
            let (us, vs) = (k.fx * x + k.cx, k.fy * y + k.cy);
            let out = &mut data[(v * w + u) * bpp..][..bpp];
            bilinear(image, us, vs, out);
        }
    }
    Image {
        width: image.width,
        height: image.height,
        format: image.format,
        data,
    }
}

/// The normalised coordinates `model` distorts onto `(xd, yd)`; `None` where Newton's method finds
/// none (past the fold of a fitted polynomial).
pub fn undistort(model: &CameraModel, xd: f64, yd: f64) -> Option<(f64, f64)> {
    let (mut x, mut y) = (xd, yd);
    let eps = 1e-7;
    for _ in 0..50 {
        let (fx, fy) = model.distort(x, y);
        let (ex, ey) = (fx - xd, fy - yd);
        if ex.abs() < 1e-12 && ey.abs() < 1e-12 {
            return Some((x, y));
        }
        let (ax, ay) = model.distort(x + eps, y);
        let (bx, by) = model.distort(x, y + eps);
        let (j00, j10, j01, j11) = (
            (ax - fx) / eps,
            (ay - fy) / eps,
            (bx - fx) / eps,
            (by - fy) / eps,
        );
        let det = j00 * j11 - j01 * j10;
        if !det.is_finite() || det.abs() < 1e-12 {
            return None;
        }
        x -= (j11 * ex - j01 * ey) / det;
        y -= (j00 * ey - j10 * ex) / det;
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
    }
    let (fx, fy) = model.distort(x, y);
    ((fx - xd).abs() < 1e-9 && (fy - yd).abs() < 1e-9).then_some((x, y))
}

/// Bilinear sample of `image` at `(x, y)` into `out` (left black outside the image).
fn bilinear(image: &Image, x: f64, y: f64, out: &mut [u8]) {
    let (w, h) = (image.width as usize, image.height as usize);
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return;
    }
    let bpp = out.len();
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let at = |xx: usize, yy: usize, c: usize| image.data[(yy * w + xx) * bpp + c] as f64;
    for (c, o) in out.iter_mut().enumerate() {
        let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
        let bottom = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
        *o = (top * (1.0 - fy) + bottom * fy).round() as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calib_core::{Camera, PixelFormat, Undistortion};

    fn gray(width: u32, height: u32, f: impl Fn(u32, u32) -> u8) -> Image {
        let data = (0..height)
            .flat_map(|v| (0..width).map(move |u| (u, v)))
            .map(|(u, v)| f(u, v))
            .collect();
        Image {
            width,
            height,
            format: PixelFormat::Gray8,
            data,
        }
    }

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 721.5,
            fy: 721.5,
            cx: 609.6,
            cy: 172.9,
            width: 1242,
            height: 375,
        }
    }

    #[test]
    fn undistort_inverts_both_models() {
        // KITTI's raw camera 02 and a Kannala–Brandt lens.
        let models = [
            CameraModel::opencv(&[-0.3691, 0.1969, 0.00135, 0.00057, -0.0677]).unwrap(),
            CameraModel::Fisheye([-0.013, 0.012, -0.010, 0.003]),
        ];
        for m in models {
            for (x, y) in [(0.0, 0.0), (0.4, -0.1), (-0.8, 0.25), (0.85, 0.26)] {
                let (xd, yd) = m.distort(x, y);
                let (xu, yu) = undistort(&m, xd, yd).expect("converges");
                assert!((xu - x).abs() < 1e-9 && (yu - y).abs() < 1e-9, "{m:?}");
            }
        }
    }

    /// Distorted by the model, then resampled by the pipeline's own undistortion map, a rectified
    /// image comes back (blurred by two bilinear passes): the two share their conventions.
    #[test]
    fn the_pipelines_undistortion_takes_a_warped_image_back() {
        let k = k();
        // Bars 24 px wide, slanted, so every row and column crosses edges.
        let rect = gray(k.width, k.height, |u, v| {
            if ((u + v / 2) / 24) % 2 == 0 { 40 } else { 210 }
        });
        for model in [
            CameraModel::opencv(&[-0.3691, 0.1969, 0.00135, 0.00057, -0.0677]).unwrap(),
            CameraModel::Fisheye([-0.013, 0.012, -0.010, 0.003]),
        ] {
            let raw = distort_image(&rect, &k, &model);
            let camera = Camera { k, model };
            assert_eq!(camera.view(), k);
            let undistortion = Undistortion::new(&camera);
            let mut back = vec![0u8; rect.data.len()];
            undistortion.remap(&raw.data, &mut back);
            // Away from the bars' edges the gray level is the original one.
            let mut flat = 0;
            let mut off = 0;
            for v in 2..k.height - 2 {
                for u in 2..k.width - 2 {
                    let i = (v * k.width + u) as usize;
                    let edge = (u + v / 2) % 24;
                    if (3..21).contains(&edge) {
                        flat += 1;
                        off += usize::from(back[i].abs_diff(rect.data[i]) > 8);
                    }
                }
            }
            assert!(off * 1000 < flat, "{model:?}: {off} of {flat} pixels off");
        }
    }
}
