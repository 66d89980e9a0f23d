//! A seeded synthetic street with exact ground truth: building faces with window grids, street-light
//! poles, signs, parked cars and lane markings; a 64-ring spinning LiDAR with range noise and
//! drop-outs driving along the road at 10 m/s, 10 Hz; a camera with KITTI-like intrinsics rendering
//! shaded, textured images by ray casting the same scene.
//!
//! World frame: x along the road, y to the left, z up; the ground is z = 0. The LiDAR frame is the world
//! frame translated to the sensor (no rotation), so scans read like KITTI's (x forward, z up).

use calib_core::PixelFormat;
use calib_core::geometry::{Delta, Intrinsics, Pose, delta_pose};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::drift::SplitMix;
use crate::kitti::Image;

#[derive(Clone, Copy, Debug)]
enum Texture {
    Plain,
    /// Window grid: dark rectangles every `pitch` metres on a facade facing ±y.
    Windows {
        pitch_x: f32,
        pitch_z: f32,
    },
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    Box {
        min: Vector3<f32>,
        max: Vector3<f32>,
    },
    /// Vertical cylinder.
    Cylinder {
        x: f32,
        y: f32,
        r: f32,
        z0: f32,
        z1: f32,
    },
}

#[derive(Clone, Copy, Debug)]
struct Prim {
    shape: Shape,
    albedo: [f32; 3],
    texture: Texture,
    x_lo: f32,
    x_hi: f32,
}

/// Where a ray hit.
#[derive(Clone, Copy)]
struct Hit {
    t: f32,
    normal: Vector3<f32>,
    prim: usize,
}

/// The synthetic world. Frames are pure functions of the seed and the index.
#[derive(Clone, Debug)]
pub struct SyntheticWorld {
    seed: u64,
    prims: Vec<Prim>,
    pub intrinsics: Intrinsics,
    /// The exact `T_cam_lidar`.
    pub t_cam_lidar: Pose,
    pub rings: usize,
    pub columns: usize,
    pub range_noise_m: f32,
    pub speed_mps: f64,
    pub rate_hz: f64,
    pub lidar_height_m: f32,
}

/// One synthetic frame.
#[derive(Clone, Debug)]
pub struct SyntheticFrame {
    pub image: Image,
    pub scan: Vec<[f32; 4]>,
    pub stamp_s: f64,
}

const ROAD_HALF: f32 = 6.0;
const LANE_Y: f32 = -2.0;

impl SyntheticWorld {
    pub fn new(seed: u64) -> Self {
        let mut rng = SplitMix(seed ^ 0x5EED_5EED_57EE);
        let mut prims = Vec::new();
        let mut push = |shape: Shape, albedo: [f32; 3], texture: Texture| {
            let (x_lo, x_hi) = match shape {
                Shape::Box { min, max } => (min.x, max.x),
                Shape::Cylinder { x, r, .. } => (x - r, x + r),
            };
            prims.push(Prim {
                shape,
                albedo,
                texture,
                x_lo,
                x_hi,
            });
        };
        let length = 600.0f32;
        for side in [-1.0f32, 1.0] {
            // Building faces with gaps and setbacks.
            let mut x = -30.0f32;
            while x < length {
                let w = rng.range(8.0, 26.0) as f32;
                let front = side * (ROAD_HALF + 4.0 + rng.range(0.0, 5.0) as f32);
                let back = front + side * rng.range(8.0, 14.0) as f32;
                let h = rng.range(5.0, 18.0) as f32;
                let g = rng.range(0.35, 0.85) as f32;
                let tint = [
                    g * rng.range(0.8, 1.1) as f32,
                    g * rng.range(0.8, 1.0) as f32,
                    g * rng.range(0.7, 1.0) as f32,
                ];
                let (ylo, yhi) = if side > 0.0 {
                    (front, back)
                } else {
                    (back, front)
                };
                push(
                    Shape::Box {
                        min: Vector3::new(x, ylo, 0.0),
                        max: Vector3::new(x + w, yhi, h),
                    },
                    tint,
                    Texture::Windows {
                        pitch_x: rng.range(2.5, 4.0) as f32,
                        pitch_z: rng.range(2.8, 3.5) as f32,
                    },
                );
                x += w + rng.range(0.0, 7.0) as f32;
            }
            // Street-light poles.
            let mut x = rng.range(0.0, 10.0) as f32;
            while x < length {
                let py = side * (ROAD_HALF + 1.2);
                let h = rng.range(5.0, 8.0) as f32;
                push(
                    Shape::Cylinder {
                        x,
                        y: py,
                        r: 0.13,
                        z0: 0.0,
                        z1: h,
                    },
                    [0.3, 0.3, 0.32],
                    Texture::Plain,
                );
                // The arm over the road, a thin box.
                let arm_end = py - side * 1.8;
                let (ylo, yhi) = if side > 0.0 {
                    (arm_end, py)
                } else {
                    (py, arm_end)
                };
                push(
                    Shape::Box {
                        min: Vector3::new(x - 0.08, ylo, h - 0.25),
                        max: Vector3::new(x + 0.08, yhi, h),
                    },
                    [0.3, 0.3, 0.32],
                    Texture::Plain,
                );
                x += rng.range(14.0, 26.0) as f32;
            }
            // Street trees: a trunk and a boxy crown, every 8–15 m; they give the scans structure
            // along the road, which walls and road surface do not.
            let mut x = rng.range(0.0, 8.0) as f32;
            while x < length {
                let ty = side * (ROAD_HALF + 2.6);
                let h = rng.range(2.5, 3.5) as f32;
                push(
                    Shape::Cylinder {
                        x,
                        y: ty,
                        r: 0.2,
                        z0: 0.0,
                        z1: h,
                    },
                    [0.35, 0.27, 0.2],
                    Texture::Plain,
                );
                let c = rng.range(1.2, 2.0) as f32;
                let g = rng.range(0.25, 0.45) as f32;
                push(
                    Shape::Box {
                        min: Vector3::new(x - c, ty - c, h),
                        max: Vector3::new(x + c, ty + c, h + rng.range(2.0, 3.5) as f32),
                    },
                    [g * 0.6, g, g * 0.5],
                    Texture::Plain,
                );
                x += rng.range(8.0, 15.0) as f32;
            }
            // Signs: a thin post and a panel facing the road.
            let mut x = rng.range(5.0, 30.0) as f32;
            while x < length {
                let py = side * (ROAD_HALF + 0.6);
                push(
                    Shape::Cylinder {
                        x,
                        y: py,
                        r: 0.05,
                        z0: 0.0,
                        z1: 2.2,
                    },
                    [0.5, 0.5, 0.5],
                    Texture::Plain,
                );
                let color = if rng.unit() < 0.5 {
                    [0.9, 0.15, 0.1]
                } else {
                    [0.1, 0.3, 0.85]
                };
                push(
                    Shape::Box {
                        min: Vector3::new(x - 0.04, py - 0.4, 2.2),
                        max: Vector3::new(x + 0.04, py + 0.4, 2.9),
                    },
                    color,
                    Texture::Plain,
                );
                x += rng.range(25.0, 50.0) as f32;
            }
            // Parked cars along the kerb.
            let mut x = rng.range(0.0, 15.0) as f32;
            while x < length {
                if rng.unit() < 0.7 {
                    let cy = side * (ROAD_HALF - 1.1);
                    let l = rng.range(3.8, 4.8) as f32;
                    let c = [
                        rng.range(0.1, 0.9) as f32,
                        rng.range(0.1, 0.9) as f32,
                        rng.range(0.1, 0.9) as f32,
                    ];
                    push(
                        Shape::Box {
                            min: Vector3::new(x, cy - 0.9, 0.3),
                            max: Vector3::new(x + l, cy + 0.9, 1.2),
                        },
                        c,
                        Texture::Plain,
                    );
                    push(
                        Shape::Box {
                            min: Vector3::new(x + 0.9, cy - 0.75, 1.2),
                            max: Vector3::new(x + l - 1.2, cy + 0.75, 1.65),
                        },
                        [c[0] * 0.5, c[1] * 0.5, c[2] * 0.55],
                        Texture::Plain,
                    );
                }
                x += rng.range(5.5, 12.0) as f32;
            }
        }
        // KITTI-like mounting: LiDAR x forward / z up, camera x right / y down / z forward, slightly
        // rotated so no axis is exactly aligned.
        let axes = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0,
        ));
        let base = Isometry3::from_parts(
            Translation3::new(0.0, -0.08, -0.27),
            UnitQuaternion::from_rotation_matrix(&axes),
        );
        let t_cam_lidar = delta_pose(&Delta::new(
            0.3f64.to_radians(),
            -0.4f64.to_radians(),
            0.2f64.to_radians(),
            0.0,
            0.0,
            0.0,
        )) * base;
        SyntheticWorld {
            seed,
            prims,
            intrinsics: Intrinsics {
                fx: 721.5377,
                fy: 721.5377,
                cx: 609.5593,
                cy: 172.854,
                width: 1242,
                height: 375,
            },
            t_cam_lidar,
            rings: 64,
            columns: 2000,
            range_noise_m: 0.02,
            speed_mps: 10.0,
            rate_hz: 10.0,
            lidar_height_m: 1.73,
        }
    }

    /// LiDAR position in the world at frame `i`.
    pub fn sensor_position(&self, i: usize) -> Vector3<f32> {
        let x = 5.0 + self.speed_mps / self.rate_hz * i as f64;
        Vector3::new(x as f32, LANE_Y, self.lidar_height_m)
    }

    pub fn frame(&self, i: usize) -> SyntheticFrame {
        let origin = self.sensor_position(i);
        let active: Vec<usize> = (0..self.prims.len())
            .filter(|&k| {
                self.prims[k].x_hi > origin.x - 110.0 && self.prims[k].x_lo < origin.x + 110.0
            })
            .collect();
        SyntheticFrame {
            scan: self.scan(i, origin, &active),
            image: self.render(i, origin, &active),
            stamp_s: self.stamp_s(i),
        }
    }

    /// Capture time of frame `i` (seconds).
    pub fn stamp_s(&self, i: usize) -> f64 {
        i as f64 / self.rate_hz
    }

    fn scan(&self, i: usize, origin: Vector3<f32>, active: &[usize]) -> Vec<[f32; 4]> {
        let (top, bottom) = (2.0f32.to_radians(), (-24.9f32).to_radians());
        let rings: Vec<Vec<[f32; 4]>> = (0..self.rings)
            .into_par_iter()
            .map(|ring| {
                let mut rng =
                    SplitMix(self.seed.wrapping_mul(1_000_003) ^ ((i as u64) << 20) ^ ring as u64);
                let elev = top + (bottom - top) * ring as f32 / (self.rings as f32 - 1.0);
                let mut out = Vec::with_capacity(self.columns);
                for c in 0..self.columns {
                    // Clockwise like a Velodyne: azimuth decreasing in scan order.
                    let az = std::f32::consts::PI
                        - std::f32::consts::TAU * (c as f32 + 0.5) / self.columns as f32;
                    let dir =
                        Vector3::new(elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin());
                    if rng.unit() < 0.02 {
                        continue;
                    }
                    // The sweep takes a whole period: the camera fires as the sensor faces forward
                    // (azimuth 0), and a clockwise sensor reaches azimuth `az` at `-az / ω` from then,
                    // having moved on with the vehicle. Points are reported in the sensor's frame of
                    // that moment, as a real spinning LiDAR does.
                    let dt = -az / (std::f32::consts::TAU * self.rate_hz as f32);
                    let here = origin + Vector3::new(self.speed_mps as f32 * dt, 0.0, 0.0);
                    let Some(hit) = self.cast(here, dir, active) else {
                        continue;
                    };
                    if hit.t > 120.0 {
                        continue;
                    }
                    let r = hit.t + self.range_noise_m * rng.normal() as f32;
                    let p = dir * r;
                    let refl = if hit.prim == usize::MAX {
                        0.2
                    } else {
                        self.prims[hit.prim].albedo[0]
                    };
                    out.push([p.x, p.y, p.z, refl]);
                }
                out
            })
            .collect();
        rings.concat()
    }

    fn render(&self, i: usize, origin: Vector3<f32>, active: &[usize]) -> Image {
        let k = self.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let lidar_cam = self.t_cam_lidar.inverse();
        let rot = lidar_cam
            .rotation
            .to_rotation_matrix()
            .matrix()
            .cast::<f32>();
        let cam_origin = origin + lidar_cam.translation.vector.cast::<f32>();
        let sun = Vector3::new(-0.35f32, 0.55, 0.75).normalize();
        let mut data = vec![0u8; w * h * 3];
        data.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
            let mut rng = SplitMix(self.seed ^ ((i as u64) << 32) ^ (v as u64) << 8);
            for u in 0..w {
                let dc = Vector3::new(
                    ((u as f64 - k.cx) / k.fx) as f32,
                    ((v as f64 - k.cy) / k.fy) as f32,
                    1.0,
                );
                let dir = (rot * dc).normalize();
                let color = match self.cast(cam_origin, dir, active) {
                    None => {
                        let t = (dir.z.max(0.0)).sqrt();
                        [0.62 + 0.1 * t, 0.72 + 0.1 * t, 0.88 + 0.05 * t]
                    }
                    Some(hit) => {
                        let p = cam_origin + dir * hit.t;
                        let albedo = self.albedo(hit.prim, p, hit.normal);
                        let light = 0.35 + 0.65 * hit.normal.dot(&sun).max(0.0);
                        // Distance haze keeps the far field from being a wall of detail.
                        let haze = (hit.t / 250.0).min(0.5);
                        [
                            albedo[0] * light * (1.0 - haze) + 0.7 * haze,
                            albedo[1] * light * (1.0 - haze) + 0.75 * haze,
                            albedo[2] * light * (1.0 - haze) + 0.85 * haze,
                        ]
                    }
                };
                let noise = 3.0 * rng.normal() as f32;
                for ch in 0..3 {
                    row[3 * u + ch] = (color[ch] * 255.0 + noise).clamp(0.0, 255.0) as u8;
                }
            }
        });
        Image {
            width: k.width,
            height: k.height,
            format: PixelFormat::Rgb8,
            data,
        }
    }

    fn albedo(&self, prim: usize, p: Vector3<f32>, n: Vector3<f32>) -> [f32; 3] {
        if prim == usize::MAX {
            // Ground: asphalt, kerb-side pavement, lane markings (texture only, no geometry).
            let y = p.y;
            let speckle = 0.03 * (((p.x * 7.3).sin() * (p.y * 11.1).cos()) * 0.5 + 0.5);
            if y.abs() > ROAD_HALF {
                return [0.55 + speckle, 0.55 + speckle, 0.52 + speckle];
            }
            let edge = (y.abs() - (ROAD_HALF - 0.3)).abs() < 0.08;
            let center = y.abs() < 0.08 && p.x.rem_euclid(9.0) < 3.0;
            if edge || center {
                return [0.92, 0.92, 0.9];
            }
            return [0.25 + speckle, 0.25 + speckle, 0.26 + speckle];
        }
        let pr = &self.prims[prim];
        match pr.texture {
            Texture::Plain => pr.albedo,
            Texture::Windows { pitch_x, pitch_z } => {
                // Windows only on faces looking along ±y (towards the street), above the ground floor.
                if n.y.abs() > 0.5 && p.z > 1.0 {
                    let fx = (p.x / pitch_x).rem_euclid(1.0);
                    let fz = (p.z / pitch_z).rem_euclid(1.0);
                    if (0.25..0.75).contains(&fx) && (0.3..0.8).contains(&fz) {
                        return [pr.albedo[0] * 0.35, pr.albedo[1] * 0.4, pr.albedo[2] * 0.5];
                    }
                }
                pr.albedo
            }
        }
    }

    fn cast(&self, o: Vector3<f32>, d: Vector3<f32>, active: &[usize]) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        if d.z < -1e-6 {
            let t = -o.z / d.z;
            best = Some(Hit {
                t,
                normal: Vector3::z(),
                prim: usize::MAX,
            });
        }
        for &k in active {
            let limit = best.map_or(f32::INFINITY, |b| b.t);
            if let Some((t, n)) = intersect(&self.prims[k].shape, o, d, limit) {
                best = Some(Hit {
                    t,
                    normal: n,
                    prim: k,
                });
            }
        }
        best
    }
}

fn intersect(
    s: &Shape,
    o: Vector3<f32>,
    d: Vector3<f32>,
    limit: f32,
) -> Option<(f32, Vector3<f32>)> {
    match *s {
        Shape::Box { min, max } => {
            let mut t0 = 1e-3f32;
            let mut t1 = limit;
            let mut axis = 0usize;
            let mut sign = 1.0f32;
            for a in 0..3 {
                let inv = 1.0 / d[a];
                let (mut ta, mut tb) = ((min[a] - o[a]) * inv, (max[a] - o[a]) * inv);
                let mut sg = -1.0;
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                    sg = 1.0;
                }
                if ta > t0 {
                    t0 = ta;
                    axis = a;
                    sign = sg;
                }
                t1 = t1.min(tb);
                if t0 > t1 {
                    return None;
                }
            }
            let mut n = Vector3::zeros();
            n[axis] = sign;
            Some((t0, n))
        }
        Shape::Cylinder { x, y, r, z0, z1 } => {
            let (ox, oy) = (o.x - x, o.y - y);
            let a = d.x * d.x + d.y * d.y;
            if a < 1e-9 {
                return None;
            }
            let b = 2.0 * (ox * d.x + oy * d.y);
            let c = ox * ox + oy * oy - r * r;
            let disc = b * b - 4.0 * a * c;
            if disc < 0.0 {
                return None;
            }
            let t = (-b - disc.sqrt()) / (2.0 * a);
            if t <= 1e-3 || t >= limit {
                return None;
            }
            let z = o.z + t * d.z;
            if z < z0 || z > z1 {
                return None;
            }
            let n = Vector3::new(ox + t * d.x, oy + t * d.y, 0.0) / r;
            Some((t, n))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_ring_major() {
        let w = SyntheticWorld::new(7);
        let a = w.frame(3);
        let b = SyntheticWorld::new(7).frame(3);
        assert_eq!(a.scan, b.scan);
        assert_eq!(a.image.data, b.image.data);
        assert!(a.scan.len() > 60_000, "{} points", a.scan.len());
        // Every scan point lies on the scene: ground points at z ≈ -1.73 in the LiDAR frame.
        let ground = a.scan.iter().filter(|p| (p[2] + 1.73).abs() < 0.1).count();
        assert!(ground > 10_000);
    }

    #[test]
    fn truth_projects_scene_points_onto_their_pixels() {
        // A pole seen by the LiDAR must project onto the pole in the image: pixel darker than sky.
        let w = SyntheticWorld::new(11);
        let f = w.frame(0);
        let k = w.intrinsics;
        let mut checked = 0;
        let mut on_sky = 0;
        for p in &f.scan {
            let c = w.t_cam_lidar * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            if c.z < 2.0 {
                continue;
            }
            let u = (k.fx * c.x / c.z + k.cx).round() as i64;
            let v = (k.fy * c.y / c.z + k.cy).round() as i64;
            if u < 0 || v < 0 || u >= k.width as i64 || v >= k.height as i64 {
                continue;
            }
            // A point above the horizon is on an object: its pixel must not be sky-blue.
            if p[2] > 0.5 {
                let i = (v as usize * k.width as usize + u as usize) * 3;
                let px = &f.image.data[i..i + 3];
                let sky = px[2] as i32 > 200 && px[2] as i32 - px[0] as i32 > 30;
                on_sky += sky as usize;
                checked += 1;
            }
        }
        assert!(checked > 1000);
        // Only silhouette pixels may disagree (range noise moves points along the LiDAR ray).
        assert!(
            on_sky * 100 < checked,
            "{on_sky} of {checked} object points project onto sky"
        );
    }
}
