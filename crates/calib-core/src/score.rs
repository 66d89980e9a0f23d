//! The alignment score of a candidate extrinsic over the causal window.
//!
//! Per frame: `S_f = α · mean_h M(π(T·p)) + (1 − α) · mean_v M(π(T·p))`, with `M` the frame's score map
//! (bilinear), `π` the pinhole projection. The means run over a point set fixed when the frame entered
//! the window (points inside the image under the extrinsic of that moment), so a candidate that pushes
//! points out of the image or behind the camera scores zero for them: it cannot win by hiding points.
//! The window score is the sum over the frames.

use crate::geometry::Projection;
use crate::image_features::{HORIZONTAL, ScoreMap, ScoreMaps, VERTICAL};
use crate::lidar_features::PointsSoA;

/// Which map a score reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Coarse,
    Fine,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Stage::Coarse => "coarse",
            Stage::Fine => "fine",
        }
    }
}

/// How α weighs the two clouds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClassWeighting {
    /// `α · Σ_h + (1 − α) · Σ_v` over the points, divided by `α · n_h + (1 − α) · n_v`: α weighs each
    /// point, so the cloud with more points carries more of the score (the paper's sums).
    PerPoint,
    /// `α · mean_h + (1 − α) · mean_v`: α weighs the two clouds whatever their sizes.
    PerCloud,
}

/// One frame of the window: its score maps and its line points (LiDAR frame of that scan).
#[derive(Clone, Debug)]
pub struct WindowFrame {
    pub maps: ScoreMaps,
    pub horizontal: PointsSoA,
    pub vertical: PointsSoA,
    pub weighting: ClassWeighting,
    /// Caller's sequence number of the LiDAR scan.
    pub seq: u64,
    /// Identity of the frame's contents for the searcher's score cache, given by the estimator when
    /// the frame enters the window (its points and maps never change after that); 0: never cached.
    pub id: u64,
}

impl WindowFrame {
    pub fn new(width: usize, height: usize, max_points: usize) -> Self {
        WindowFrame {
            maps: ScoreMaps::new(width, height),
            horizontal: PointsSoA::with_capacity(max_points),
            vertical: PointsSoA::with_capacity(max_points),
            weighting: ClassWeighting::PerPoint,
            seq: 0,
            id: 0,
        }
    }

    /// The maps of a stage, `[horizontal, vertical]`.
    pub fn maps(&self, stage: Stage) -> &[ScoreMap; 2] {
        match stage {
            Stage::Coarse => &self.maps.coarse,
            Stage::Fine => &self.maps.fine,
        }
    }

    /// The factors of the two clouds' sums in `S_f`, from their sizes `nh`, `nv` (counts or weight
    /// sums): `(horizontal, vertical)`.
    #[inline]
    fn cloud_factors(&self, nh: f64, nv: f64, alpha: f64) -> (f64, f64) {
        match (nh > 0.0, nv > 0.0) {
            (true, true) => match self.weighting {
                ClassWeighting::PerCloud => (alpha / nh, (1.0 - alpha) / nv),
                ClassWeighting::PerPoint => {
                    let z = alpha * nh + (1.0 - alpha) * nv;
                    (alpha / z, (1.0 - alpha) / z)
                }
            },
            (true, false) => (1.0 / nh, 0.0),
            (false, true) => (0.0, 1.0 / nv),
            (false, false) => (0.0, 0.0),
        }
    }

    /// `S_f` for one projection.
    #[inline]
    pub fn score(&self, proj: &Projection, stage: Stage, alpha: f32) -> f32 {
        let maps = self.maps(stage);
        let (nh, nv) = (self.horizontal.len(), self.vertical.len());
        let (fh, fv) = self.cloud_factors(nh as f64, nv as f64, alpha as f64);
        let mut s = 0.0;
        if nh > 0 {
            s += fh as f32 * sum_cloud(&maps[HORIZONTAL], &self.horizontal, proj);
        }
        if nv > 0 {
            s += fv as f32 * sum_cloud(&maps[VERTICAL], &self.vertical, proj);
        }
        s
    }

    /// Paired comparison of two extrinsics on this frame: the score difference `S_f(new) − S_f(old)`
    /// and its standard error (the same α weighting), so a gate can ask for an improvement the
    /// frame's own noise cannot explain.
    ///
    /// The standard error is cluster-robust over the LiDAR lines ([`PointsSoA::line`]): the points
    /// of one line sit on one image edge and move together under a wrong extrinsic, so their
    /// differences are one piece of evidence, not one per point. With `d_i` the weighted
    /// differences, `d̄` their mean and `S_c` a line's sum of `d_i − d̄`, the variance of the sum is
    /// `Σ_c S_c²` (a line of one point gives the per-point estimate `Σ_i (d_i − d̄)²`).
    pub fn paired_gain(
        &self,
        new: &Projection,
        old: &Projection,
        stage: Stage,
        alpha: f32,
    ) -> (f64, f64) {
        let maps = self.maps(stage);
        let (nh, nv) = (self.horizontal.len(), self.vertical.len());
        if nh + nv == 0 {
            return (0.0, 0.0);
        }
        let (sh, sv) = (
            if nh > 0 {
                self.horizontal.wsum.max(1e-6) as f64
            } else {
                0.0
            },
            if nv > 0 {
                self.vertical.wsum.max(1e-6) as f64
            } else {
                0.0
            },
        );
        let (wh, wv) = self.cloud_factors(sh, sv, alpha as f64);
        let (mut gain, mut var) = (0.0f64, 0.0f64);
        let (mut un, mut vn, mut uo, mut vo) =
            ([0.0f32; CHUNK], [0.0; CHUNK], [0.0; CHUNK], [0.0; CHUNK]);
        let (mut at_new, mut at_old) = ([0.0f32; CHUNK], [0.0f32; CHUNK]);
        for (cloud, map, w) in [
            (&self.horizontal, &maps[HORIZONTAL], wh),
            (&self.vertical, &maps[VERTICAL], wv),
        ] {
            let n = cloud.len();
            // Per line: its sum and count; over the lines: Σ S², Σ n·S, Σ n², so that
            // Σ_c (S_c − n_c·d̄)² comes out of one pass.
            let mut lines = LineMoments::default();
            // Both projections' lookups a chunk at a time, as `sum_cloud` does (the same values as
            // one point at a time: `sample_n` is `sample`, and a point behind the camera gets 0
            // either way), summed in point order.
            for (c, (((xs, ys), zs), ws)) in chunks(cloud).enumerate() {
                project_chunk(new, xs, ys, zs, &mut un, &mut vn);
                project_chunk(old, xs, ys, zs, &mut uo, &mut vo);
                map.sample_n(&un, &vn, &mut at_new);
                map.sample_n(&uo, &vo, &mut at_old);
                let ids = &cloud.line[c * CHUNK..c * CHUNK + ws.len()];
                for (((&a, &b), &w), &id) in at_new.iter().zip(&at_old).zip(ws).zip(ids) {
                    lines.add(id, w as f64 * (a - b) as f64);
                }
            }
            gain += w * lines.total;
            if n > 1 {
                var += w * w * lines.variance_of_sum();
            }
        }
        (gain, var.sqrt())
    }

    /// The paper's "grey area" share: the share of the frame's points that project within `radius`
    /// pixels of an image line, by the line image's squared distance transform `dist2` (`width` wide);
    /// points behind the camera or outside the image count as far.
    pub fn grey_share(&self, proj: &Projection, dist2: &[f32], width: usize, radius: f32) -> f32 {
        let height = dist2.len() / width.max(1);
        let r2 = radius * radius;
        let n = self.horizontal.len() + self.vertical.len();
        let mut near = 0usize;
        for cloud in [&self.horizontal, &self.vertical] {
            for_each_projection(cloud, proj, |_, u, v| {
                let (u, v) = (u.round(), v.round());
                if u >= 0.0
                    && v >= 0.0
                    && (u as usize) < width
                    && (v as usize) < height
                    && dist2[v as usize * width + u as usize] <= r2
                {
                    near += 1;
                }
            });
        }
        if n == 0 { 0.0 } else { near as f32 / n as f32 }
    }
}

#[inline(always)]
fn for_each_projection(cloud: &PointsSoA, proj: &Projection, mut f: impl FnMut(usize, f32, f32)) {
    let m = &proj.m;
    for i in 0..cloud.len() {
        let (x, y, z) = (cloud.x[i], cloud.y[i], cloud.z[i]);
        let w = m[8] * x + m[9] * y + m[10] * z + m[11];
        // Behind or at the camera: no score (and no division blow-up).
        if w > 0.1 {
            let inv = 1.0 / w;
            f(
                i,
                (m[0] * x + m[1] * y + m[2] * z + m[3]) * inv,
                (m[4] * x + m[5] * y + m[6] * z + m[7]) * inv,
            );
        }
    }
}

/// Σ M(π(T·p)) over a cloud; the hot loop of the search. The projections of a chunk of points are
/// computed first, in a loop the compiler vectorises (the division included), then the chunk's map
/// lookups ([`ScoreMap::sample_n`], reads before arithmetic), then the sum, in point order as a plain
/// loop would (so the result is bit for bit the same): written point by point, with the projection's
/// scalar arithmetic, the same sums took 25–30 % longer; with each lookup's reads next to its
/// arithmetic, the search stage of `calib-update-bench` took p50 25–30 ms against 22–24 ms.
#[inline]
pub fn sum_cloud(map: &ScoreMap, cloud: &PointsSoA, proj: &Projection) -> f32 {
    let mut s = 0.0f32;
    let (mut us, mut vs, mut vals) = ([0.0f32; CHUNK], [0.0f32; CHUNK], [0.0f32; CHUNK]);
    for (((xs, ys), zs), ws) in chunks(cloud) {
        project_chunk(proj, xs, ys, zs, &mut us, &mut vs);
        map.sample_n(&us, &vs, &mut vals);
        for (&m, &w) in vals.iter().zip(ws) {
            s += w * m;
        }
    }
    s
}

/// Running sums of one cloud's differences by line, for [`WindowFrame::paired_gain`].
#[derive(Default)]
struct LineMoments {
    /// Σ d over all points, and their count.
    total: f64,
    count: f64,
    /// The open line: its id, sum and count.
    line: Option<u32>,
    sum: f64,
    n: f64,
    /// Σ S_c², Σ n_c·S_c, Σ n_c² over the closed lines.
    s2: f64,
    ns: f64,
    n2: f64,
}

impl LineMoments {
    #[inline]
    fn add(&mut self, id: u32, d: f64) {
        if self.line != Some(id) {
            self.close();
            self.line = Some(id);
        }
        self.sum += d;
        self.n += 1.0;
        self.total += d;
        self.count += 1.0;
    }

    fn close(&mut self) {
        self.s2 += self.sum * self.sum;
        self.ns += self.n * self.sum;
        self.n2 += self.n * self.n;
        (self.sum, self.n) = (0.0, 0.0);
    }

    /// `Σ_c (S_c − n_c·d̄)²`: the cluster-robust variance of `total`.
    fn variance_of_sum(mut self) -> f64 {
        self.close();
        if self.count == 0.0 {
            return 0.0;
        }
        let mean = self.total / self.count;
        (self.s2 - 2.0 * mean * self.ns + mean * mean * self.n2).max(0.0)
    }
}

/// Points projected and looked up together by [`sum_cloud`] and [`WindowFrame::paired_gain`].
const CHUNK: usize = 16;

type Chunk<'a> = (((&'a [f32], &'a [f32]), &'a [f32]), &'a [f32]);

/// The cloud's coordinates and weights, [`CHUNK`] points at a time.
fn chunks(cloud: &PointsSoA) -> impl Iterator<Item = Chunk<'_>> {
    cloud
        .x
        .chunks(CHUNK)
        .zip(cloud.y.chunks(CHUNK))
        .zip(cloud.z.chunks(CHUNK))
        .zip(cloud.w.chunks(CHUNK))
}

/// The pixel coordinates of up to [`CHUNK`] points (the rest of `us`, `vs` is left as it was); a
/// point behind or at the camera gets `u = −1`, outside every map.
#[inline(always)]
fn project_chunk(
    proj: &Projection,
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    us: &mut [f32; CHUNK],
    vs: &mut [f32; CHUNK],
) {
    let m = &proj.m;
    for ((((u, v), &x), &y), &z) in us.iter_mut().zip(vs.iter_mut()).zip(xs).zip(ys).zip(zs) {
        let w = m[8] * x + m[9] * y + m[10] * z + m[11];
        let inv = 1.0 / w;
        *u = if w > 0.1 {
            (m[0] * x + m[1] * y + m[2] * z + m[3]) * inv
        } else {
            -1.0
        };
        *v = (m[4] * x + m[5] * y + m[6] * z + m[7]) * inv;
    }
}

/// Frames drawn for tests: maps that peak where known lines project.
#[cfg(test)]
pub(crate) mod fixtures {
    use super::WindowFrame;
    use crate::geometry::Intrinsics;
    use crate::image_features::{HORIZONTAL, VERTICAL};

    /// A camera of 1000 × 400 px, 700 px focal length.
    pub const K: Intrinsics = Intrinsics {
        fx: 700.0,
        fy: 700.0,
        cx: 500.0,
        cy: 200.0,
        width: 1000,
        height: 400,
    };

    /// A frame of `k`'s size (room for `capacity` points a cloud) whose fine maps peak (a Gaussian
    /// of 2 px) on the columns of `poles` and the rows of `rails`, each `(offset, depth)` in metres
    /// as seen from a camera at the LiDAR's place; no points yet.
    pub fn poles_and_rails(
        k: &Intrinsics,
        poles: &[(f64, f64)],
        rails: &[(f64, f64)],
        capacity: usize,
    ) -> WindowFrame {
        let (w, h) = (k.width as usize, k.height as usize);
        let mut f = WindowFrame::new(w, h, capacity);
        let cols: Vec<f64> = poles.iter().map(|&(x, z)| k.cx + k.fx * x / z).collect();
        let rows: Vec<f64> = rails.iter().map(|&(y, z)| k.cy + k.fy * y / z).collect();
        let near =
            |v: f64, lines: &[f64]| lines.iter().map(|l| (v - l).abs()).fold(f64::MAX, f64::min);
        for r in 0..h {
            for c in 0..w {
                let dv = near(c as f64, &cols);
                let dh = near(r as f64, &rows);
                f.maps.fine[VERTICAL].set(r * w + c, (-dv * dv / 8.0).exp() as f32);
                f.maps.fine[HORIZONTAL].set(r * w + c, (-dh * dh / 8.0).exp() as f32);
            }
        }
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Intrinsics, Pose};

    fn frame_with_line() -> (WindowFrame, Intrinsics) {
        let k = Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 50.0,
            cy: 50.0,
            width: 100,
            height: 100,
        };
        let mut f = WindowFrame::new(100, 100, 64);
        // A vertical image line at u = 50 on both maps.
        for y in 0..100 {
            for x in 0..100 {
                let d = (x as f32 - 50.0).abs();
                for c in [HORIZONTAL, VERTICAL] {
                    f.maps.fine[c].set(y * 100 + x, (-d * d / 8.0).exp());
                    f.maps.coarse[c].set(y * 100 + x, (-d / 10.0).exp());
                }
            }
        }
        for i in 0..10 {
            f.vertical.push([0.0, i as f32 * 0.1 - 0.5, 10.0]);
        }
        (f, k)
    }

    /// [`frame_with_line`] with 37 more horizontal points on lines of 5 (lines across chunk
    /// borders): past one chunk, with points behind the camera, beyond the image and on its border.
    fn frame_with_points_past_one_chunk() -> (WindowFrame, Intrinsics) {
        let (mut f, k) = frame_with_line();
        let first = f.horizontal.lines;
        for i in 0..37 {
            let t = i as f32;
            f.horizontal.push_on_line(
                [t * 0.05 - 0.9, t * 0.03 - 0.5, 10.0 - t * 0.4],
                1.0 + t * 0.1,
                first + i / 5,
            );
        }
        (f, k)
    }

    /// `f` with every point stored `copies` times, on the point's own line (`same_line`) or each copy
    /// a line of its own.
    fn repeated(f: &WindowFrame, copies: usize, same_line: bool) -> WindowFrame {
        let mut rep = WindowFrame::new(100, 100, 64 * copies);
        rep.maps = f.maps.clone();
        for (src, dst) in [
            (&f.horizontal, &mut rep.horizontal),
            (&f.vertical, &mut rep.vertical),
        ] {
            for i in 0..src.len() {
                for _ in 0..copies {
                    if same_line {
                        dst.push_on_line(src.get(i), src.w[i], src.line[i]);
                    } else {
                        dst.push_weighted(src.get(i), src.w[i]);
                    }
                }
            }
        }
        rep
    }

    /// Copies of a line's points are no new evidence: counted by line, the standard error stays;
    /// counted by point (each copy its own line), it would halve with four copies.
    #[test]
    fn repeating_a_line_s_points_adds_no_evidence() {
        let (f, k) = frame_with_points_past_one_chunk();
        let new = Projection::new(&k, &Pose::translation(0.01, -0.005, 0.0));
        let old = Projection::new(&k, &Pose::identity());
        let (g1, se1) = f.paired_gain(&new, &old, Stage::Fine, 0.65);
        let (g4, se4) = repeated(&f, 4, true).paired_gain(&new, &old, Stage::Fine, 0.65);
        assert!((g1 - g4).abs() < 1e-5 * g1.abs(), "{g1} vs {g4}");
        assert!((se1 - se4).abs() < 1e-5 * se1, "{se1} vs {se4}");
        let single = repeated(&f, 1, false);
        let (_, se_single) = single.paired_gain(&new, &old, Stage::Fine, 0.65);
        let (_, se_apart) = repeated(&f, 4, false).paired_gain(&new, &old, Stage::Fine, 0.65);
        assert!(
            (se_apart - 0.5 * se_single).abs() < 1e-5 * se_single,
            "{se_apart} vs {se_single}"
        );
    }

    #[test]
    fn aligned_beats_shifted_and_hidden_points_count_zero() {
        let (f, k) = frame_with_line();
        let at = f.score(&Projection::new(&k, &Pose::identity()), Stage::Fine, 0.65);
        assert!((at - 1.0).abs() < 1e-4, "aligned score {at}");
        let shifted = Pose::translation(0.02, 0.0, 0.0);
        let s = f.score(&Projection::new(&k, &shifted), Stage::Fine, 0.65);
        assert!(s < at && s > 0.0);
        // Moving every point behind the camera must not raise the score.
        let behind = Pose::translation(0.0, 0.0, -20.0);
        assert_eq!(
            f.score(&Projection::new(&k, &behind), Stage::Fine, 0.65),
            0.0
        );
        // Far outside the image: zero as well.
        let out = Pose::translation(50.0, 0.0, 0.0);
        assert_eq!(
            f.score(&Projection::new(&k, &out), Stage::Coarse, 0.65),
            0.0
        );
    }

    #[test]
    fn grey_share_counts_points_near_lines() {
        let (f, k) = frame_with_line();
        let p = Projection::new(&k, &Pose::identity());
        // Squared distances to the image line at u = 50.
        let dist2: Vec<f32> = (0..100 * 100)
            .map(|i| ((i % 100) as f32 - 50.0).powi(2))
            .collect();
        assert_eq!(f.grey_share(&p, &dist2, 100, 3.0), 1.0);
        let far = Projection::new(&k, &Pose::translation(0.5, 0.0, 0.0));
        assert_eq!(f.grey_share(&far, &dist2, 100, 3.0), 0.0);
    }

    #[test]
    fn sum_cloud_equals_the_point_by_point_sum() {
        let (f, k) = frame_with_points_past_one_chunk();
        let proj = Projection::new(&k, &Pose::identity());
        for (cloud, map) in [
            (&f.horizontal, &f.maps.fine[HORIZONTAL]),
            (&f.vertical, &f.maps.coarse[VERTICAL]),
        ] {
            let mut naive = 0.0f32;
            for_each_projection(cloud, &proj, |i, u, v| {
                naive += cloud.w[i] * map.sample(u, v)
            });
            assert_eq!(sum_cloud(map, cloud, &proj).to_bits(), naive.to_bits());
        }
    }

    #[test]
    fn paired_gain_equals_the_point_by_point_comparison() {
        let (f, k) = frame_with_points_past_one_chunk();
        let new = Projection::new(&k, &Pose::translation(0.01, -0.005, 0.0));
        let old = Projection::new(&k, &Pose::identity());
        // One point at a time: 0 behind the camera, the bilinear lookup elsewhere.
        let at = |map: &ScoreMap, proj: &Projection, c: &PointsSoA| {
            let mut v = vec![0.0f32; c.len()];
            for_each_projection(c, proj, |i, x, y| v[i] = map.sample(x, y));
            v
        };
        for stage in [Stage::Fine, Stage::Coarse] {
            let maps = f.maps(stage);
            let (wh, wv) = f.cloud_factors(
                f.horizontal.wsum.max(1e-6) as f64,
                f.vertical.wsum.max(1e-6) as f64,
                0.65f32 as f64,
            );
            let (mut gain, mut var) = (0.0f64, 0.0f64);
            for (c, map, w) in [
                (&f.horizontal, &maps[HORIZONTAL], wh),
                (&f.vertical, &maps[VERTICAL], wv),
            ] {
                let (a, b) = (at(map, &new, c), at(map, &old, c));
                let d: Vec<f64> = (0..c.len())
                    .map(|i| c.w[i] as f64 * (a[i] - b[i]) as f64)
                    .collect();
                let mean = d.iter().sum::<f64>() / d.len() as f64;
                // Σ over lines of (Σ over the line's points of d − d̄)².
                let mut by_line = std::collections::BTreeMap::<u32, f64>::new();
                for (i, &di) in d.iter().enumerate() {
                    *by_line.entry(c.line[i]).or_default() += di - mean;
                }
                var += w * w * by_line.values().map(|s| s * s).sum::<f64>();
                gain += w * d.iter().sum::<f64>();
            }
            let (g, se) = f.paired_gain(&new, &old, stage, 0.65);
            assert!(
                (g - gain).abs() <= 1e-12 * gain.abs(),
                "{stage:?}: {g} vs {gain}"
            );
            assert!(
                (se - var.sqrt()).abs() <= 1e-9 * var.sqrt(),
                "{stage:?}: {se} vs {}",
                var.sqrt()
            );
            assert!(g != 0.0, "the shift changes the score");
        }
    }
}
