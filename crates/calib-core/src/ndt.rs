//! Point-to-distribution NDT (Biber & Straßer; Magnusson) for registering consecutive scans, on a
//! preallocated open-addressing voxel table so a registration allocates nothing.
//!
//! The objective is the Gauss–Newton form of NDT: minimise `Σ w_i · r_iᵀ Σ_c⁻¹ r_i` with
//! `r_i = T·p_i − μ_c`, `c` the best of the 7 cells around `T·p_i` (DIRECT7), and a Cauchy weight
//! `w_i` that removes the influence of points without a matching surface (moving cars, new geometry).

use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};

use crate::geometry::{Delta, Pose, delta_pose};

const EMPTY: u64 = u64::MAX;

/// Accumulated moments of the points in one voxel.
#[derive(Clone, Copy, Default)]
struct Slot {
    count: u32,
    sum: [f64; 3],
    /// xx, xy, xz, yy, yz, zz
    sq: [f64; 6],
}

/// A hash table of voxels keyed by integer cell coordinates.
struct VoxelTable {
    keys: Vec<u64>,
    slots: Vec<Slot>,
    used: Vec<u32>,
    mask: usize,
    inv_res: f32,
}

impl VoxelTable {
    fn new(capacity_pow2: u32, res: f32) -> Self {
        let n = 1usize << capacity_pow2;
        VoxelTable {
            keys: vec![EMPTY; n],
            slots: vec![Slot::default(); n],
            used: Vec::with_capacity(n / 2),
            mask: n - 1,
            inv_res: 1.0 / res,
        }
    }

    fn clear(&mut self) {
        for &u in &self.used {
            self.keys[u as usize] = EMPTY;
            self.slots[u as usize] = Slot::default();
        }
        self.used.clear();
    }

    #[inline]
    fn key_of(&self, p: [f32; 3]) -> Option<u64> {
        let f = |v: f32| -> Option<u64> {
            let s = v * self.inv_res;
            if !s.is_finite() {
                return None;
            }
            // floor by truncation: without SSE4.1 (the baseline x86-64 target) `f32::floor` is a
            // libm call, 2–3 % of a frame here. The cast saturates; far cells fail the test below.
            let t = s as i64;
            let c = t - ((t as f32) > s) as i64;
            if c.unsigned_abs() > 1_000_000 {
                return None;
            }
            Some(((c + (1 << 20)) as u64) & 0x1f_ffff)
        };
        Some((f(p[0])? << 42) | (f(p[1])? << 21) | f(p[2])?)
    }

    #[inline]
    fn hash(key: u64) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 20) as usize
    }

    #[inline]
    fn find(&self, key: u64) -> Option<usize> {
        let mut i = Self::hash(key) & self.mask;
        loop {
            let k = self.keys[i];
            if k == key {
                return Some(i);
            }
            if k == EMPTY {
                return None;
            }
            i = (i + 1) & self.mask;
        }
    }

    /// Insert a point; `false` when the table is full (the point is then ignored).
    fn add(&mut self, p: [f32; 3]) -> bool {
        let Some(key) = self.key_of(p) else {
            return false;
        };
        let mut i = Self::hash(key) & self.mask;
        loop {
            let k = self.keys[i];
            if k == key {
                break;
            }
            if k == EMPTY {
                // Keep the load factor at most one half so probes stay short.
                if self.used.len() * 2 >= self.keys.len() {
                    return false;
                }
                self.keys[i] = key;
                self.used.push(i as u32);
                break;
            }
            i = (i + 1) & self.mask;
        }
        let s = &mut self.slots[i];
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        s.count += 1;
        s.sum[0] += x;
        s.sum[1] += y;
        s.sum[2] += z;
        s.sq[0] += x * x;
        s.sq[1] += x * y;
        s.sq[2] += x * z;
        s.sq[3] += y * y;
        s.sq[4] += y * z;
        s.sq[5] += z * z;
        true
    }
}

/// One NDT cell: mean and information matrix (inverse regularised covariance).
#[derive(Clone, Copy)]
struct Cell {
    mean: Vector3<f64>,
    info: Matrix3<f64>,
}

/// NDT tunables.
#[derive(Clone, Debug)]
pub struct NdtConfig {
    /// Target cell size (metres).
    pub resolution_m: f32,
    /// Source down-sampling voxel (metres).
    pub source_voxel_m: f32,
    /// Points farther than this are not registered (sparse, and the far field carries little).
    pub max_range_m: f32,
    pub max_iterations: usize,
    /// Stop when the update is smaller than this (radians / metres).
    pub epsilon: f64,
    /// Cells with fewer points have no reliable covariance.
    pub min_points_per_cell: u32,
    /// Registration fails when fewer source points than this share find a matching cell.
    pub min_match_ratio: f64,
    /// Points within this height (metres) above the ground are left out. The rings on the road are
    /// circles around the sensor: they move with it, so NDT cells on the ground pull every
    /// registration towards zero motion (measured on the synthetic street: 1 m of travel came out as 1 cm).
    pub ground_band_m: f32,
}

impl Default for NdtConfig {
    fn default() -> Self {
        NdtConfig {
            resolution_m: 2.0,
            source_voxel_m: 1.0,
            max_range_m: 60.0,
            max_iterations: 30,
            epsilon: 1e-6,
            min_points_per_cell: 5,
            min_match_ratio: 0.3,
            ground_band_m: 0.3,
        }
    }
}

/// Result of one registration.
#[derive(Clone, Copy, Debug)]
pub struct NdtResult {
    /// Transform taking source points into the target frame.
    pub transform: Pose,
    pub iterations: usize,
    pub match_ratio: f64,
    pub converged: bool,
}

/// Why a registration failed.
#[derive(Clone, Debug, PartialEq)]
pub enum NdtError {
    /// No target has been set.
    NoTarget,
    /// Too few points or cells to register.
    TooFewPoints { source: usize, cells: usize },
    /// Fewer source points found a cell than required.
    PoorOverlap { match_ratio: f64 },
    /// The normal equations were singular.
    Degenerate,
}

impl std::fmt::Display for NdtError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NdtError::NoTarget => write!(f, "no target scan"),
            NdtError::TooFewPoints { source, cells } => {
                write!(
                    f,
                    "too few points to register ({source} source points, {cells} target cells)"
                )
            }
            NdtError::PoorOverlap { match_ratio } => {
                write!(
                    f,
                    "scans do not overlap ({:.0}% of points matched)",
                    match_ratio * 100.0
                )
            }
            NdtError::Degenerate => write!(f, "registration is degenerate"),
        }
    }
}

impl std::error::Error for NdtError {}

/// Ground height below the sensor: the 10th percentile of z among points within 20 m horizontally
/// (a histogram in 5 cm bins from −6 m to +2 m; no allocation).
fn ground_height(points: &[[f32; 4]]) -> f32 {
    const LO: f32 = -6.0;
    const BIN: f32 = 0.05;
    let mut hist = [0u32; 160];
    let mut n = 0u32;
    for p in points {
        if p[0] * p[0] + p[1] * p[1] < 400.0 {
            let b = ((p[2] - LO) / BIN).floor();
            if (0.0..160.0).contains(&b) {
                hist[b as usize] += 1;
                n += 1;
            }
        }
    }
    let target = n / 10;
    let mut cum = 0;
    for (i, &h) in hist.iter().enumerate() {
        cum += h;
        if cum > target {
            return LO + i as f32 * BIN;
        }
    }
    f32::NEG_INFINITY
}

/// One resolution of the target: voxel moments and the cells derived from them.
struct TargetGrid {
    table: VoxelTable,
    cells: Vec<Option<Cell>>,
    count: usize,
    res: f32,
}

impl TargetGrid {
    fn new(res: f32) -> Self {
        let table = VoxelTable::new(17, res);
        let n = table.keys.len();
        TargetGrid {
            table,
            cells: vec![None; n],
            count: 0,
            res,
        }
    }

    fn build(&mut self, points: &[[f32; 4]], max_range: f32, min_points: u32, min_z: f32) {
        for &u in &self.table.used {
            self.cells[u as usize] = None;
        }
        self.table.clear();
        let r2 = max_range * max_range;
        for p in points {
            let q = [p[0], p[1], p[2]];
            if q[2] >= min_z && q[0] * q[0] + q[1] * q[1] + q[2] * q[2] <= r2 {
                self.table.add(q);
            }
        }
        let mut n = 0;
        for &u in &self.table.used {
            let s = self.table.slots[u as usize];
            if s.count < min_points {
                continue;
            }
            let c = s.count as f64;
            let mean = Vector3::new(s.sum[0] / c, s.sum[1] / c, s.sum[2] / c);
            let e = |a: f64, m1: f64, m2: f64| a / c - m1 * m2;
            let cov = Matrix3::new(
                e(s.sq[0], mean.x, mean.x),
                e(s.sq[1], mean.x, mean.y),
                e(s.sq[2], mean.x, mean.z),
                e(s.sq[1], mean.x, mean.y),
                e(s.sq[3], mean.y, mean.y),
                e(s.sq[4], mean.y, mean.z),
                e(s.sq[2], mean.x, mean.z),
                e(s.sq[4], mean.y, mean.z),
                e(s.sq[5], mean.z, mean.z),
            ) * (c / (c - 1.0));
            // Flat cells (walls, road) have one near-zero eigenvalue; clamp it (Magnusson's 1/100 rule
            // plus a 2 cm floor for noise) so the information matrix stays finite.
            let eig = SymmetricEigen::new(cov);
            let lmax = eig.eigenvalues.max().max(1e-6);
            let floor = (0.01 * lmax).max(0.02 * 0.02);
            let lam = eig.eigenvalues.map(|l| 1.0 / l.max(floor));
            let info =
                eig.eigenvectors * Matrix3::from_diagonal(&lam) * eig.eigenvectors.transpose();
            self.cells[u as usize] = Some(Cell { mean, info });
            n += 1;
        }
        self.count = n;
    }
}

/// NDT registration on preallocated tables: the target at two resolutions (coarse first, so a metre
/// of motion along a corridor, where walls and road say nothing, is still within reach) and the
/// source's voxels.
pub struct Ndt {
    cfg: NdtConfig,
    levels: [TargetGrid; 2],
    source_table: VoxelTable,
    source: Vec<[f32; 3]>,
    has_target: bool,
}

impl Ndt {
    pub fn new(cfg: NdtConfig) -> Self {
        let source_table = VoxelTable::new(17, cfg.source_voxel_m);
        Ndt {
            levels: [
                TargetGrid::new(cfg.resolution_m * 2.0),
                TargetGrid::new(cfg.resolution_m),
            ],
            source: Vec::with_capacity(source_table.keys.len() / 2),
            source_table,
            has_target: false,
            cfg,
        }
    }

    pub fn config(&self) -> &NdtConfig {
        &self.cfg
    }

    pub fn has_target(&self) -> bool {
        self.has_target
    }

    pub fn clear_target(&mut self) {
        self.has_target = false;
    }

    /// Build the target distributions from a scan.
    pub fn set_target(&mut self, points: &[[f32; 4]]) {
        let min_z = ground_height(points) + self.cfg.ground_band_m;
        for level in &mut self.levels {
            level.build(
                points,
                self.cfg.max_range_m,
                self.cfg.min_points_per_cell,
                min_z,
            );
        }
        self.has_target = self.levels[1].count > 0;
    }

    /// Register `points` (source) onto the target, starting from `initial` (source → target).
    pub fn align(&mut self, points: &[[f32; 4]], initial: &Pose) -> Result<NdtResult, NdtError> {
        if !self.has_target {
            return Err(NdtError::NoTarget);
        }
        self.downsample_source(points);
        let cells = self.levels[1].count;
        if self.source.len() < 50 || cells < 20 {
            return Err(NdtError::TooFewPoints {
                source: self.source.len(),
                cells,
            });
        }
        let mut t = *initial;
        let mut converged = false;
        let mut iterations = 0;
        let mut ratio = 0.0;
        for level in 0..2 {
            converged = false;
            let budget = if level == 0 {
                self.cfg.max_iterations / 3
            } else {
                self.cfg.max_iterations
            };
            for _ in 0..budget {
                iterations += 1;
                let (h, g, matched) = self.normal_equations(&self.levels[level], &t);
                ratio = matched as f64 / self.source.len() as f64;
                let damped = h + Matrix6::identity() * (1e-6 * h.trace().max(1e-9));
                let Some(chol) = damped.cholesky() else {
                    return Err(NdtError::Degenerate);
                };
                let step: Vector6<f64> = -chol.solve(&g);
                // Trust region: consecutive scans are at most a few metres and degrees apart.
                let scale = (step.fixed_rows::<3>(0).norm() / 0.1)
                    .max(step.fixed_rows::<3>(3).norm() / 1.0)
                    .max(1.0);
                let step = step / scale;
                t = delta_pose(&Delta::from(step)) * t;
                if step.norm() < self.cfg.epsilon {
                    converged = true;
                    break;
                }
            }
        }
        if ratio < self.cfg.min_match_ratio {
            return Err(NdtError::PoorOverlap { match_ratio: ratio });
        }
        Ok(NdtResult {
            transform: t,
            iterations,
            match_ratio: ratio,
            converged,
        })
    }

    fn downsample_source(&mut self, points: &[[f32; 4]]) {
        self.source_table.clear();
        let r2 = self.cfg.max_range_m * self.cfg.max_range_m;
        let min_z = ground_height(points) + self.cfg.ground_band_m;
        for p in points {
            let q = [p[0], p[1], p[2]];
            let d2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
            if q[2] >= min_z && d2 <= r2 && d2 > 1.0 {
                self.source_table.add(q);
            }
        }
        self.source.clear();
        for &u in &self.source_table.used {
            let s = self.source_table.slots[u as usize];
            let c = s.count as f64;
            self.source.push([
                (s.sum[0] / c) as f32,
                (s.sum[1] / c) as f32,
                (s.sum[2] / c) as f32,
            ]);
        }
    }

    fn normal_equations(&self, grid: &TargetGrid, t: &Pose) -> (Matrix6<f64>, Vector6<f64>, usize) {
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        let mut matched = 0;
        let res = grid.res;
        // Cauchy scale in Mahalanobis units.
        let c2 = 9.0;
        for p in &self.source {
            let q = t * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let qf = [q.x as f32, q.y as f32, q.z as f32];
            let mut best: Option<(f64, Vector3<f64>, Matrix3<f64>)> = None;
            for off in [
                [0.0, 0.0, 0.0],
                [res, 0.0, 0.0],
                [-res, 0.0, 0.0],
                [0.0, res, 0.0],
                [0.0, -res, 0.0],
                [0.0, 0.0, res],
                [0.0, 0.0, -res],
            ] {
                let probe = [qf[0] + off[0], qf[1] + off[1], qf[2] + off[2]];
                let Some(key) = grid.table.key_of(probe) else {
                    continue;
                };
                let Some(i) = grid.table.find(key) else {
                    continue;
                };
                let Some(cell) = &grid.cells[i] else { continue };
                let r = q.coords - cell.mean;
                let m2 = r.dot(&(cell.info * r));
                if best.as_ref().is_none_or(|b| m2 < b.0) {
                    best = Some((m2, r, cell.info));
                }
            }
            let Some((m2, r, info)) = best else { continue };
            if m2 < 9.0 {
                matched += 1;
            }
            let w = 1.0 / (1.0 + m2 / c2);
            // d(exp(ξ)·q)/dξ = [-[q]×, I]
            let mut j = nalgebra::Matrix3x6::zeros();
            j[(0, 1)] = q.z;
            j[(0, 2)] = -q.y;
            j[(1, 0)] = -q.z;
            j[(1, 2)] = q.x;
            j[(2, 0)] = q.y;
            j[(2, 1)] = -q.x;
            j[(0, 3)] = 1.0;
            j[(1, 4)] = 1.0;
            j[(2, 5)] = 1.0;
            let jt_info = j.transpose() * info * w;
            h += jt_info * j;
            g += jt_info * r;
        }
        (h, g, matched)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A box room with a pole: three orthogonal planes constrain all six DoF.
    fn scene() -> Vec<[f32; 4]> {
        let mut pts = Vec::new();
        let mut s = 7u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
        };
        for i in 0..120 {
            for j in 0..60 {
                let (a, b) = (i as f32 * 0.25 - 15.0, j as f32 * 0.25);
                pts.push([a, 10.0 + 0.01 * rnd(), b - 2.0, 0.0]); // wall left
                pts.push([a, -8.0 + 0.01 * rnd(), b - 2.0, 0.0]); // wall right
                pts.push([a, b * 1.2 - 8.0, -1.8 + 0.01 * rnd(), 0.0]); // ground
            }
        }
        for j in 0..40 {
            for k in 0..12 {
                let ang = k as f32 * 0.5;
                pts.push([
                    6.0 + 0.2 * ang.cos(),
                    2.0 + 0.2 * ang.sin(),
                    j as f32 * 0.1 - 1.8,
                    0.0,
                ]);
                pts.push([
                    -4.0 + 0.3 * ang.cos(),
                    -3.0 + 0.3 * ang.sin(),
                    j as f32 * 0.1 - 1.8,
                    0.0,
                ]);
            }
        }
        for j in 0..60 {
            for k in 0..60 {
                pts.push([
                    20.0 + 0.01 * rnd(),
                    j as f32 * 0.3 - 8.0,
                    k as f32 * 0.1 - 1.8,
                    0.0,
                ]);
                // A ramp rising away from the sensor: with the ground band removed it is what pins
                // pitch and height.
                let x = 4.0 + j as f32 * 0.25;
                pts.push([
                    x,
                    k as f32 * 0.15 - 4.0,
                    -1.8 + 0.15 * x + 0.01 * rnd(),
                    0.0,
                ]);
            }
        }
        pts
    }

    #[test]
    fn recovers_a_known_motion() {
        let target = scene();
        let motion = delta_pose(&Delta::new(0.01, -0.015, 0.03, 0.9, 0.1, -0.05));
        // Source = target seen from the moved sensor: p_src = motion⁻¹ p_tgt.
        let inv = motion.inverse();
        let source: Vec<[f32; 4]> = target
            .iter()
            .map(|p| {
                let q = inv * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                [q.x as f32, q.y as f32, q.z as f32, 0.0]
            })
            .collect();
        let mut ndt = Ndt::new(NdtConfig::default());
        ndt.set_target(&target);
        let r = ndt.align(&source, &Pose::identity()).expect("registration");
        let err = r.transform * motion.inverse();
        assert!(
            err.translation.vector.norm() < 0.05,
            "translation error {:?}",
            err.translation
        );
        assert!(
            err.rotation.angle() < 0.2f64.to_radians(),
            "rotation error {:?}",
            err.rotation.scaled_axis()
        );
    }

    #[test]
    fn no_target_is_an_error() {
        let mut ndt = Ndt::new(NdtConfig::default());
        assert_eq!(
            ndt.align(&scene(), &Pose::identity()).err(),
            Some(NdtError::NoTarget)
        );
    }
}
