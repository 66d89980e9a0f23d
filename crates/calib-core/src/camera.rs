//! Camera models with lens distortion (OpenCV's conventions), and the undistorted pinhole view the
//! pipeline works in.
//!
//! LSD finds straight lines, and lines are straight only where the lens keeps them so. So a distorted
//! image is first resampled into a pinhole view (one map computed in [`Undistortion::new`], a
//! bilinear lookup per pixel after that); everything downstream (line detection, distance
//! transforms, the projection of LiDAR points in the search) is the pinhole model of that view.
//!
//! The view has at most [`REFERENCE_FOCAL_PX`]: the image stage's settings are in pixels (the score
//! maps' fall-off, the contrast radii, the shortest segment), measured on KITTI's camera, so a view
//! at that angular resolution keeps their meaning in degrees. A 1920×1200 camera with a 2110 px focal
//! length is seen at a third of its size: a ninth of the pixels to process and to keep. Distorting every projected LiDAR point instead would cost a rational polynomial per
//! point per candidate pose (728 candidates over tens of thousands of points per frame), and LSD
//! would still see curved lines.

use crate::geometry::Intrinsics;

/// How a point in the camera frame reaches the sensor, after `K`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CameraModel {
    /// No distortion (a rectified image).
    Pinhole,
    /// OpenCV's `calibrateCamera` model, `[k1, k2, p1, p2, k3, k4, k5, k6]` (missing ones are 0).
    OpenCv([f64; 8]),
    /// OpenCV's `fisheye` (Kannala–Brandt equidistant) model, `[k1, k2, k3, k4]`.
    Fisheye([f64; 4]),
}

impl CameraModel {
    /// The OpenCV model from 4, 5 or 8 coefficients (`plumb_bob` has 5, `rational_polynomial` 8);
    /// `None` for any other count.
    pub fn opencv(d: &[f64]) -> Option<Self> {
        if !matches!(d.len(), 4 | 5 | 8) {
            return None;
        }
        let mut c = [0.0; 8];
        c[..d.len()].copy_from_slice(d);
        Some(if c.iter().all(|&v| v == 0.0) {
            CameraModel::Pinhole
        } else {
            CameraModel::OpenCv(c)
        })
    }

    /// Whether the image needs resampling before lines are straight.
    pub fn is_distorted(&self) -> bool {
        !matches!(self, CameraModel::Pinhole)
    }

    /// Distort normalised coordinates of a point in front of the camera (`x = X/Z`, `y = Y/Z`).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        match *self {
            CameraModel::Pinhole => (x, y),
            CameraModel::OpenCv([k1, k2, p1, p2, k3, k4, k5, k6]) => {
                let r2 = x * x + y * y;
                let (r4, r6) = (r2 * r2, r2 * r2 * r2);
                let radial =
                    (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6);
                (
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
            CameraModel::Fisheye([k1, k2, k3, k4]) => {
                let r = (x * x + y * y).sqrt();
                if r < 1e-12 {
                    return (x, y);
                }
                let th = r.atan();
                let t2 = th * th;
                let thd = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
                (x * thd / r, y * thd / r)
            }
        }
    }

    /// The largest normalised radius up to which the radial distortion still moves points outwards
    /// monotonically: beyond it a polynomial fitted to the lens folds back over the image, and its
    /// pixels would be a second, wrong copy of the image centre.
    fn monotonic_radius(&self) -> f64 {
        let radial_image = |r: f64| {
            let (xd, yd) = match *self {
                // Radial part only: the tangential terms are orders smaller.
                CameraModel::OpenCv([k1, k2, _, _, k3, k4, k5, k6]) => {
                    CameraModel::OpenCv([k1, k2, 0.0, 0.0, k3, k4, k5, k6]).distort(r, 0.0)
                }
                m => m.distort(r, 0.0),
            };
            (xd * xd + yd * yd).sqrt()
        };
        // Normalised radius 10 is 84° off the axis, as wide as a pinhole view can usefully be.
        let (step, max) = (1e-3, 10.0);
        let mut prev = 0.0;
        let mut r = step;
        while r < max {
            let d = radial_image(r);
            if !d.is_finite() || d <= prev {
                return r - step;
            }
            prev = d;
            r += step;
        }
        max
    }
}

/// The largest focal length (pixels) of the view the pipeline works in: KITTI's `P_rect_02`
/// (721.5 px, 0.079° per pixel), where every pixel setting of the image stage was measured.
pub const REFERENCE_FOCAL_PX: f64 = 721.5;

/// A camera: its pinhole intrinsics (of the raw image: `K` applies after the distortion) and its lens
/// model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub k: Intrinsics,
    pub model: CameraModel,
}

impl Camera {
    pub fn pinhole(k: Intrinsics) -> Self {
        Camera {
            k,
            model: CameraModel::Pinhole,
        }
    }

    /// The pinhole view the pipeline works in: this camera's `K` scaled so that its larger focal
    /// length is at most [`REFERENCE_FOCAL_PX`], the image scaled alike (pixel centres at integer
    /// coordinates: `c' = (c + ½)·s − ½`). Not below a scale of 0.8: the resampling's blur then
    /// costs more than the pixels saved (and KITTI's own 721.54 px stay as they are).
    pub fn view(&self) -> Intrinsics {
        let k = self.k;
        let s = REFERENCE_FOCAL_PX / k.fx.max(k.fy);
        if s >= 0.8 {
            return k;
        }
        Intrinsics {
            fx: k.fx * s,
            fy: k.fy * s,
            cx: (k.cx + 0.5) * s - 0.5,
            cy: (k.cy + 0.5) * s - 0.5,
            width: ((k.width as f64 * s).round() as u32).max(1),
            height: ((k.height as f64 * s).round() as u32).max(1),
        }
    }

    /// Whether the image needs resampling into [`Camera::view`]: distorted, or finer than it.
    pub fn needs_view(&self) -> bool {
        self.model.is_distorted() || self.view() != self.k
    }

    /// The pixel of a point in the camera frame, `None` behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        if p[2] <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.model.distort(p[0] / p[2], p[1] / p[2]);
        Some((self.k.fx * xd + self.k.cx, self.k.fy * yd + self.k.cy))
    }
}

/// Where each pixel of the pinhole view ([`Camera::view`]) reads the raw image: bilinear taps,
/// computed once for the camera. Pixels whose source lies outside the raw image (or past the lens model's fold) are
/// invalid: they are black in the view, and a segment along their edge is not a line of the scene.
pub struct Undistortion {
    width: usize,
    height: usize,
    src_width: usize,
    /// Per view pixel: the raw image index of the upper-left tap (`u32::MAX` when invalid), and the
    /// bilinear weights of the right and the lower taps in 1/256.
    tap: Vec<u32>,
    frac: Vec<[u8; 2]>,
    /// Per view pixel: within `EDGE_PX` of an invalid one.
    near_invalid: Vec<bool>,
}

/// How far from the invalid region a pixel's gradient still sees it: LSD's Gaussian pre-blur at scale
/// 0.8 (σ 0.75 px of the shrunk image) and its 2×2 gradient reach under 3 px of the view.
const EDGE_PX: usize = 3;

impl Undistortion {
    /// The map of `camera` into its pinhole view ([`Camera::view`]).
    pub fn new(camera: &Camera) -> Self {
        let k = camera.k;
        let view = camera.view();
        let (sw, sh) = (k.width as usize, k.height as usize);
        let (w, h) = (view.width as usize, view.height as usize);
        let r_max = camera.model.monotonic_radius();
        let mut tap = vec![u32::MAX; w * h];
        let mut frac = vec![[0u8; 2]; w * h];
        for v in 0..h {
            for u in 0..w {
                let x = (u as f64 - view.cx) / view.fx;
                let y = (v as f64 - view.cy) / view.fy;
                if x * x + y * y > r_max * r_max {
                    continue;
                }
                let (xd, yd) = camera.model.distort(x, y);
                let (su, sv) = (k.fx * xd + k.cx, k.fy * yd + k.cy);
                // Both bilinear taps inside the raw image.
                if !(su >= 0.0 && sv >= 0.0 && su < (sw - 1) as f64 && sv < (sh - 1) as f64) {
                    continue;
                }
                let (iu, iv) = (su.floor(), sv.floor());
                let i = v * w + u;
                tap[i] = (iv as usize * sw + iu as usize) as u32;
                frac[i] = [
                    ((su - iu) * 256.0).min(255.0) as u8,
                    ((sv - iv) * 256.0).min(255.0) as u8,
                ];
            }
        }
        let near_invalid = dilate_invalid(&tap, w, h, EDGE_PX);
        Undistortion {
            width: w,
            height: h,
            src_width: sw,
            tap,
            frac,
            near_invalid,
        }
    }

    /// The raw grayscale `src` (the camera's size) resampled into `out` (the view's size),
    /// bilinear (at a third of the size it does not average the pixels it skips).
    pub fn remap(&self, src: &[u8], out: &mut [u8]) {
        use rayon::prelude::*;
        let sw = self.src_width;
        out.par_chunks_mut(self.width)
            .zip(self.tap.par_chunks(self.width))
            .zip(self.frac.par_chunks(self.width))
            .for_each(|((row, taps), fracs)| {
                for ((o, &t), &[fu, fv]) in row.iter_mut().zip(taps).zip(fracs) {
                    if t == u32::MAX {
                        *o = 0;
                        continue;
                    }
                    let t = t as usize;
                    let (a, b) = (src[t] as u32, src[t + 1] as u32);
                    let (c, d) = (src[t + sw] as u32, src[t + sw + 1] as u32);
                    let (fu, fv) = (fu as u32, fv as u32);
                    let top = a * (256 - fu) + b * fu;
                    let bottom = c * (256 - fu) + d * fu;
                    *o = ((top * (256 - fv) + bottom * fv + (1 << 15)) >> 16) as u8;
                }
            });
    }

    /// Whether the view pixel nearest `(x, y)` is within reach of the invalid region (outside the view
    /// counts as invalid).
    pub fn near_invalid(&self, x: f32, y: f32) -> bool {
        let (u, v) = (x.round(), y.round());
        if u < 0.0 || v < 0.0 || u >= self.width as f32 || v >= self.height as f32 {
            return true;
        }
        self.near_invalid[v as usize * self.width + u as usize]
    }

    /// The share of the view with image content.
    pub fn valid_fraction(&self) -> f64 {
        self.tap.iter().filter(|&&t| t != u32::MAX).count() as f64 / self.tap.len().max(1) as f64
    }
}

/// The invalid pixels grown by `r` (a square neighbourhood, rows then columns).
fn dilate_invalid(tap: &[u32], w: usize, h: usize, r: usize) -> Vec<bool> {
    let invalid: Vec<bool> = tap.iter().map(|&t| t == u32::MAX).collect();
    let mut rows = vec![false; w * h];
    for y in 0..h {
        let line = &invalid[y * w..(y + 1) * w];
        for x in 0..w {
            let (lo, hi) = (x.saturating_sub(r), (x + r + 1).min(w));
            rows[y * w + x] = line[lo..hi].iter().any(|&b| b);
        }
    }
    let mut out = vec![false; w * h];
    for x in 0..w {
        for y in 0..h {
            let (lo, hi) = (y.saturating_sub(r), (y + r + 1).min(h));
            out[y * w + x] = (lo..hi).any(|yy| rows[yy * w + x]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k(w: u32, h: u32) -> Intrinsics {
        Intrinsics {
            fx: 600.0,
            fy: 600.0,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            width: w,
            height: h,
        }
    }

    /// Values computed by OpenCV 5.1 (`opencv-python-headless`) `cv2.projectPoints` (and `cv2.fisheye.projectPoints`) for
    /// the point (0.3, -0.2, 1) with K = [600 0 320; 0 600 240; 0 0 1].
    #[test]
    fn models_match_opencv() {
        let cam = |model| Camera {
            k: k(640, 480),
            model,
        };
        let p = [0.3, -0.2, 1.0];
        let cases = [
            (
                CameraModel::opencv(&[-0.28, 0.07, 0.001, -0.002, 0.0]).unwrap(),
                (493.2169400, 124.4960400),
            ),
            (
                CameraModel::opencv(&[0.5, -0.3, 0.001, -0.002, 0.1, 0.4, -0.1, 0.05]).unwrap(),
                (501.2233076, 119.1584616),
            ),
            (
                CameraModel::Fisheye([0.05, -0.01, 0.002, -0.0005]),
                (493.7672429, 124.1551714),
            ),
        ];
        for (model, (u, v)) in cases {
            let (pu, pv) = cam(model).project(p).unwrap();
            assert!(
                (pu - u).abs() < 1e-4 && (pv - v).abs() < 1e-4,
                "{model:?}: {pu} {pv}"
            );
        }
    }

    #[test]
    fn the_view_keeps_the_reference_angular_resolution() {
        let kitti = Camera::pinhole(Intrinsics {
            fx: 721.5377,
            fy: 721.5377,
            cx: 609.6,
            cy: 172.9,
            width: 1242,
            height: 375,
        });
        assert_eq!(kitti.view(), kitti.k);
        assert!(!kitti.needs_view());
        let big = Camera::pinhole(Intrinsics {
            fx: 2164.5,
            fy: 2100.0,
            cx: 959.5,
            cy: 599.5,
            width: 1920,
            height: 1200,
        });
        let v = big.view();
        assert!((v.fx - 721.5).abs() < 1e-9 && (v.width, v.height) == (640, 400));
        // The image centre stays the centre.
        assert!((v.cx - 319.5).abs() < 1e-9 && (v.cy - 199.5).abs() < 1e-9);
        assert!(big.needs_view());
        // A point projects to the same place in both, scaled.
        let p = [0.4, -0.1, 3.0];
        let (u, _) = big.project(p).unwrap();
        let (vu, _) = Camera::pinhole(v).project(p).unwrap();
        assert!(((vu + 0.5) - (u + 0.5) / 3.0).abs() < 1e-9);
    }

    #[test]
    fn zero_coefficients_are_the_pinhole() {
        assert_eq!(CameraModel::opencv(&[0.0; 5]), Some(CameraModel::Pinhole));
        assert_eq!(CameraModel::opencv(&[0.1; 6]), None);
    }

    /// A straight edge imaged through barrel distortion (OpenCV's model, and a fisheye) is curved in
    /// the raw image and straight again in the view: the view's edge pixels sit on one line within a
    /// pixel.
    #[test]
    fn remap_straightens_a_distorted_edge() {
        for model in [
            CameraModel::opencv(&[-0.3, 0.08, 0.0, 0.0]).unwrap(),
            CameraModel::Fisheye([-0.05, 0.01, 0.0, 0.0]),
        ] {
            straightens(Camera {
                k: k(640, 480),
                model,
            });
        }
    }

    fn straightens(cam: Camera) {
        // The scene: bright above the plane line y = 0.25 x - 0.1 (normalised), dark below. Render
        // the raw image by inverting the distortion of each raw pixel with a fixed-point iteration.
        let (w, h) = (640usize, 480usize);
        let mut raw = vec![0u8; w * h];
        for v in 0..h {
            for u in 0..w {
                let (xd, yd) = ((u as f64 - 320.0) / 600.0, (v as f64 - 240.0) / 600.0);
                let (mut x, mut y) = (xd, yd);
                for _ in 0..50 {
                    let (dx, dy) = cam.model.distort(x, y);
                    x += xd - dx;
                    y += yd - dy;
                }
                raw[v * w + u] = if y < 0.25 * x - 0.1 { 200 } else { 40 };
            }
        }
        let map = Undistortion::new(&cam);
        let mut view = vec![0u8; w * h];
        map.remap(&raw, &mut view);
        let mut worst: f64 = 0.0;
        for u in (40..600).step_by(20) {
            let x = (u as f64 - 320.0) / 600.0;
            let want = (0.25 * x - 0.1) * 600.0 + 240.0;
            let col: Vec<u8> = (0..h).map(|v| view[v * w + u]).collect();
            let edge = (1..h).find(|&v| col[v - 1] >= 120 && col[v] < 120);
            if let Some(e) = edge {
                worst = worst.max((e as f64 - 0.5 - want).abs());
            }
        }
        assert!(
            worst < 1.0,
            "{:?}: edge off the straight line by {worst} px",
            cam.model
        );
        assert!(map.valid_fraction() > 0.5 && map.valid_fraction() <= 1.0);
    }

    /// Pincushion distortion sends the view's corners outside the raw image, and a strong barrel one
    /// folds back before the corners: either way they are invalid, and so is their rim; the centre is
    /// not.
    #[test]
    fn corners_without_pixels_are_invalid() {
        for d in [[0.3, 0.0, 0.0, 0.0], [-0.9, 0.0, 0.0, 0.0]] {
            let cam = Camera {
                k: k(640, 480),
                model: CameraModel::opencv(&d).unwrap(),
            };
            let map = Undistortion::new(&cam);
            assert!(map.near_invalid(2.0, 2.0), "{d:?}");
            assert!(!map.near_invalid(320.0, 240.0), "{d:?}");
            assert!(map.valid_fraction() < 1.0, "{d:?}");
        }
        let pinhole = Undistortion::new(&Camera::pinhole(k(64, 48)));
        assert!(!pinhole.near_invalid(30.0, 20.0));
    }
}
