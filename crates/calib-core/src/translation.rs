//! The translation's long-horizon estimate: one frame's lines locate the LiDAR to no better than
//! ±10 cm, but the mount's translation barely changes, so the evidence of many frames adds up.
//!
//! Every frame scores its own points at a ball of translations around the initial extrinsic's (the
//! rotation turned along, see `compensation`); the scores of the last `rows` frames are kept, and
//! the best cell over them is proposed once the frames prefer it to the published translation by a
//! paired margin.

use nalgebra::{Matrix2x3, Matrix3, UnitQuaternion, Vector3};

use crate::cells::CellHistory;
use crate::geometry::{Intrinsics, Pose, Projection};
use crate::score::{Stage, WindowFrame};

/// The cells, their history of per-frame scores, and which cell is published.
pub struct TranslationProfile {
    /// Offsets of the cells from the initial translation (metres, camera frame), `step_m` apart.
    offsets: Vec<[f64; 3]>,
    step_m: f64,
    /// Each cell's six lattice neighbours are cells too: a best cell that is not interior has not
    /// been bracketed.
    interior: Vec<bool>,
    /// Each cell's scores over the last frames.
    history: CellHistory,
    /// The cell the published translation sits at.
    current: usize,
    centre: usize,
    /// The newest frame's rotation compensation (see [`compensation`]).
    last_compensation: Matrix3<f64>,
    /// Sum of the unit directions the vehicle moved in (camera frame) over the frames observed
    /// since the last restart, and how many frames moved.
    motion_sum: Vector3<f64>,
    moved_frames: usize,
}

/// A proposed cell and its paired margin over the published one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TranslationProposal {
    cell: usize,
    /// Offset of the proposed translation from the published one (metres, camera frame).
    pub shift: [f64; 3],
    /// Mean per-frame gain over the kept frames, in its standard errors.
    pub z: f64,
}

impl TranslationProfile {
    /// The cells of a `step_m` lattice within `radius_m` of the initial translation, keeping `rows`
    /// frames (0: off).
    pub fn new(radius_m: f64, step_m: f64, rows: usize) -> Self {
        let h = (radius_m / step_m).floor().max(0.0) as i64;
        let mut offsets = Vec::with_capacity((2 * h as usize + 1).pow(3));
        for a in -h..=h {
            for b in -h..=h {
                for c in -h..=h {
                    let o = [a as f64 * step_m, b as f64 * step_m, c as f64 * step_m];
                    if vec3(o).norm() <= radius_m + 1e-9 {
                        offsets.push(o);
                    }
                }
            }
        }
        // The lattice is symmetric about its origin, which sits in the middle.
        let centre = offsets.len() / 2;
        let inside = |o: Vector3<f64>| o.norm() <= radius_m + 1e-9;
        let interior = offsets
            .iter()
            .map(|&o| {
                let o = vec3(o);
                (0..3).all(|axis| {
                    let mut e = Vector3::zeros();
                    e[axis] = step_m;
                    inside(o + e) && inside(o - e)
                })
            })
            .collect();
        TranslationProfile {
            interior,
            step_m,
            history: CellHistory::new(offsets.len(), rows),
            offsets,
            current: centre,
            centre,
            last_compensation: Matrix3::zeros(),
            motion_sum: Vector3::zeros(),
            moved_frames: 0,
        }
    }

    /// Forget the evidence and take the published translation as the cells' centre: another path
    /// moved the translation, so the cells no longer sit where the frames were scored.
    pub fn restart(&mut self) {
        self.history.restart();
        self.current = self.centre;
        self.motion_sum = Vector3::zeros();
        self.moved_frames = 0;
    }

    /// Score `frame` (its thin map) at every cell, the rotation and the published translation's cell
    /// taken from `published`; `moved`: the direction the vehicle moved in over the frame's sweep
    /// (unit, camera frame), when it moved.
    pub fn observe(
        &mut self,
        frame: &WindowFrame,
        k: &Intrinsics,
        published: &Pose,
        alpha: f32,
        moved: Option<Vector3<f64>>,
    ) {
        if let Some(u) = moved {
            self.motion_sum += u;
            self.moved_frames += 1;
        }
        let cur = vec3(self.offsets[self.current]);
        let a = compensation(frame, published);
        let offsets = &self.offsets;
        self.history.push(|i| {
            let p = at_cell(published, &a, vec3(offsets[i]) - cur);
            frame.score(&Projection::new(k, &p), Stage::Fine, alpha)
        });
        self.last_compensation = a;
    }

    /// The best cell over the kept frames, when there are at least `min_frames`, it lies at least
    /// `min_move_m` from the published one, and the frames prefer it by `z` standard errors of their
    /// paired differences.
    pub fn proposal(
        &self,
        min_frames: usize,
        min_move_m: f64,
        z: f64,
    ) -> Option<TranslationProposal> {
        if self.history.len() < min_frames.max(2) {
            return None;
        }
        // Along the direction the vehicle drives, a translation looks like a time offset between
        // the LiDAR and the image (the scene moves by speed × offset): at constant speed the
        // frames cannot tell the two apart, so the translation is held there and only the cells
        // beside the published one across the motion compete. With a JSON initial extrinsic (no
        // KITTI image delay) it moved 6 cm forward on the development stretch, nothing drifting.
        let cur = vec3(self.offsets[self.current]);
        let along = self.motion_direction();
        let across = |o: &[f64; 3]| {
            along.is_none_or(|u| (vec3(*o) - cur).dot(&u).abs() <= 0.5 * self.step_m)
        };
        // Ties keep the published cell.
        let sum = self.history.sums();
        let mut best = self.current;
        for (i, &s) in sum.iter().enumerate() {
            if s > sum[best] && across(&self.offsets[i]) {
                best = i;
            }
        }
        // A best cell on the rim is not a located optimum: the frames prefer a translation further
        // out, along a direction the lines barely see (on KITTI's validation stretch, with nothing
        // drifting, 6–8 cm of vertical translation against pitch) or past the radius. Hold.
        if !self.interior[best] {
            return None;
        }
        let (a, c) = (self.offsets[best], self.offsets[self.current]);
        let shift = [a[0] - c[0], a[1] - c[1], a[2] - c[2]];
        if vec3(shift).norm() < min_move_m {
            return None;
        }
        let margin = self.history.margin(best, self.current);
        (margin >= z).then_some(TranslationProposal {
            cell: best,
            shift,
            z: margin,
        })
    }

    /// The direction the vehicle drove in over the observed frames, when it drove in one: their
    /// unit directions agree to a mean resultant length of at least one half.
    fn motion_direction(&self) -> Option<Vector3<f64>> {
        let n = self.moved_frames as f64;
        let r = self.motion_sum.norm();
        (n > 0.0 && r >= 0.5 * n).then(|| self.motion_sum / r)
    }

    /// `published` moved by a proposal, with the rotation that keeps the newest frame's lines where
    /// they were.
    pub fn moved(&self, published: &Pose, p: &TranslationProposal) -> Pose {
        at_cell(published, &self.last_compensation, vec3(p.shift))
    }

    /// The proposal was published: its cell is now the current one.
    pub fn accept(&mut self, p: &TranslationProposal) {
        self.current = p.cell;
    }
}

/// The pose of a cell `d` away from the published translation: translation moved by `d` and the
/// published rotation turned by `a · d` about the LiDAR's centre.
fn at_cell(published: &Pose, a: &Matrix3<f64>, d: Vector3<f64>) -> Pose {
    let r = UnitQuaternion::from_scaled_axis(a * d) * published.rotation;
    Pose::from_parts((published.translation.vector + d).into(), r)
}

/// The rotation (a linear map of the translation offset, rotation vector per metre) that best keeps
/// a frame's line points where they project: a translation across the view looks like a rotation
/// for points at one depth, and only the rest — parallax between near and far lines — locates the
/// LiDAR. Least squares over the points' image motion across their lines (a horizontal line point
/// tells only vertical motion, a vertical one only horizontal), to first order.
fn compensation(frame: &WindowFrame, published: &Pose) -> Matrix3<f64> {
    let m = published.to_homogeneous();
    let t = published.translation.vector;
    let mut rr = Matrix3::<f64>::zeros();
    let mut rt = Matrix3::<f64>::zeros();
    for (cloud, row) in [(&frame.horizontal, 1usize), (&frame.vertical, 0usize)] {
        for i in 0..cloud.len() {
            let x = Vector3::new(cloud.x[i] as f64, cloud.y[i] as f64, cloud.z[i] as f64);
            let p = m.fixed_view::<3, 3>(0, 0) * x + t;
            if p.z < 0.5 {
                continue;
            }
            let (u, v) = (p.x / p.z, p.y / p.z);
            let proj = Matrix2x3::new(1.0, 0.0, -u, 0.0, 1.0, -v) / p.z;
            // A rotation about the LiDAR's centre (at `t` in the camera frame) moves the point by
            // `δθ × (p − t)`.
            let q = p - t;
            let cross = Matrix3::new(0.0, q.z, -q.y, -q.z, 0.0, q.x, q.y, -q.x, 0.0);
            let jr = (proj * cross).row(row).into_owned();
            let jt = proj.row(row).into_owned();
            let w = cloud.w[i] as f64;
            rr += jr.transpose() * jr * w;
            rt += jr.transpose() * jt * w;
        }
    }
    match rr.try_inverse() {
        Some(inv) => -inv * rt,
        None => Matrix3::zeros(),
    }
}

fn vec3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::score::fixtures::{K, poles_and_rails};

    /// Poles (vertical lines) and rails (horizontal lines) at 5 m and at 25 m, seen by a camera at
    /// the LiDAR's place (`T_cam_lidar` the identity): the maps are drawn where the lines project,
    /// and frame `j` keeps every `(j % 3) + 1`-th point, so the frames are alike but not equal.
    fn frame(j: usize) -> WindowFrame {
        let poles = [
            (-3.0, 5.0),
            (2.8, 5.0),
            (-0.5, 5.0),
            (-6.0, 25.0),
            (2.0, 25.0),
            (7.0, 25.0),
        ];
        let rails = [(-0.5, 5.0), (0.8, 5.0), (-3.0, 25.0), (2.0, 25.0)];
        let mut f = poles_and_rails(&K, &poles, &rails, 4000);
        let every = j % 3 + 1;
        for (i, s) in (0..60).step_by(every).enumerate() {
            let s = s as f64 / 60.0 - 0.5;
            for &(x, z) in &poles {
                f.vertical.push([x as f32, (s * 0.4 * z) as f32, z as f32]);
            }
            for &(y, z) in &rails {
                f.horizontal
                    .push([(s * 1.2 * z) as f32, y as f32, (z + 0.01 * i as f64) as f32]);
            }
        }
        f
    }

    #[test]
    fn the_cells_fill_a_ball_about_the_initial_translation() {
        let p = TranslationProfile::new(0.08, 0.02, 1);
        assert_eq!(p.offsets.len(), 257);
        assert_eq!(p.offsets[p.centre], [0.0; 3]);
        assert!(p.offsets.iter().all(|o| vec3(*o).norm() <= 0.08 + 1e-9));
    }

    #[test]
    fn the_compensation_keeps_lines_at_one_depth_in_place() {
        // Only far lines: a lateral translation looks like a yaw there.
        let mut f = WindowFrame::new(10, 10, 100);
        for s in 0..20 {
            let s = s as f32 / 20.0 - 0.5;
            f.vertical.push([s * 10.0, s * 3.0, 20.0]);
            f.horizontal.push([s * 12.0, -s * 2.0, 20.0]);
        }
        let published = Pose::identity();
        let a = compensation(&f, &published);
        let d = Vector3::new(0.04, -0.03, 0.0);
        let moved = at_cell(&published, &a, d);
        let (p0, p1) = (Projection::new(&K, &published), Projection::new(&K, &moved));
        let px = |m: &[f32; 12], p: [f32; 3]| {
            let w = m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11];
            [
                (m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3]) / w,
                (m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7]) / w,
            ]
        };
        let mut worst = 0.0f32;
        let mut plain = 0.0f32;
        let shifted = Pose::from_parts(d.into(), published.rotation);
        let p2 = Projection::new(&K, &shifted);
        for (cloud, axis) in [(&f.vertical, 0), (&f.horizontal, 1)] {
            for i in 0..cloud.len() {
                let p = [cloud.x[i], cloud.y[i], cloud.z[i]];
                worst = worst.max((px(&p1.m, p)[axis] - px(&p0.m, p)[axis]).abs());
                plain = plain.max((px(&p2.m, p)[axis] - px(&p0.m, p)[axis]).abs());
            }
        }
        // 4 cm at 20 m is 1.4 px uncompensated; what is left is second order.
        assert!(
            plain > 1.0,
            "the translation alone moves the lines {plain} px"
        );
        assert!(worst < 0.05, "compensated lines moved by {worst} px");
    }

    /// Published 4 cm off sideways and 2 cm up, with the rotation a window search would have found
    /// there (the far lines in place), so only the near lines are off; 12 frames observed by cells
    /// within `radius_m`, the vehicle moving along `moved`.
    fn observed_off_the_truth(
        radius_m: f64,
        moved: Option<Vector3<f64>>,
    ) -> (TranslationProfile, Vector3<f64>) {
        let truth = Pose::identity();
        let off = Vector3::new(0.04, -0.02, 0.0);
        let published = at_cell(&truth, &compensation(&frame(0), &truth), off);
        let mut profile = TranslationProfile::new(radius_m, 0.02, 40);
        for j in 0..12 {
            profile.observe(&frame(j), &K, &published, 0.65, moved);
        }
        (profile, off)
    }

    #[test]
    fn the_profile_finds_a_lateral_offset_from_parallax() {
        let truth = Pose::identity();
        // Driving forward (camera z) leaves a sideways and vertical offset to be found.
        let (profile, off) = observed_off_the_truth(0.08, Some(Vector3::z()));
        let p = profile
            .proposal(10, 0.03, 3.0)
            .expect("the near lines' offset is found");
        for (axis, (s, o)) in p.shift.iter().zip(off.iter()).enumerate() {
            assert!(
                (s + o).abs() < 0.011,
                "axis {axis}: proposed {s:+.3} m against {:+.3} m off ({p:?})",
                -o
            );
        }
        // Fewer frames than asked, or a smaller move than asked: no proposal.
        assert!(profile.proposal(13, 0.03, 3.0).is_none());
        assert!(profile.proposal(10, 0.06, 3.0).is_none());
        // At the truth, nothing to propose.
        let mut still = TranslationProfile::new(0.06, 0.02, 40);
        for j in 0..12 {
            still.observe(&frame(j), &K, &truth, 0.65, None);
        }
        assert!(still.proposal(10, 0.01, 3.0).is_none());
    }

    #[test]
    fn an_optimum_past_the_rim_is_held() {
        // The same 4.5 cm offset with cells only 4 cm out: the best cell is on the rim, where the
        // frames would go further if they could; it is not proposed.
        let (profile, _) = observed_off_the_truth(0.04, None);
        assert!(profile.proposal(10, 0.01, 3.0).is_none());
    }

    #[test]
    fn the_translation_along_the_motion_is_held() {
        // Driving sideways (camera x): the 4 cm sideways part looks like a time offset and stays;
        // the 2 cm vertical part is still found.
        let (profile, off) = observed_off_the_truth(0.08, Some(Vector3::x()));
        let p = profile
            .proposal(10, 0.01, 3.0)
            .expect("the vertical offset is found");
        assert_eq!(p.shift[0], 0.0, "{p:?}");
        assert!((p.shift[1] + off[1]).abs() < 0.011, "{p:?}");
    }
}
