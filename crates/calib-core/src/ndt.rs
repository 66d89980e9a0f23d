//! Point-to-distribution NDT (Biber & Straßer; Magnusson) for registering consecutive scans, on a
//! preallocated open-addressing voxel table so a registration allocates nothing.
//!
//! The objective is the Gauss–Newton form of NDT: minimise `Σ w_i · r_iᵀ Σ_c⁻¹ r_i` with
//! `r_i = T·p_i − μ_c`, `c` the best of the 7 cells around `T·p_i` (DIRECT7), and a Cauchy weight
//! `w_i` that removes the influence of points without a matching surface (moving cars, new geometry).

use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};
use rayon::prelude::*;

use crate::geometry::{Delta, Pose, delta_pose};

const EMPTY: u64 = u64::MAX;

/// The source points' share of the normal equations is summed in this many fixed chunks, then the
/// chunks in order: the result is the same however rayon schedules them (the sidecar's estimates
/// must equal the offline evaluator's, bit for bit).
const CHUNKS: usize = 8;

/// One chunk's share of the normal equations.
#[derive(Clone, Copy)]
struct Normal {
    h: Matrix6<f64>,
    g: Vector6<f64>,
    matched: usize,
}

impl Normal {
    fn zero() -> Self {
        Normal {
            h: Matrix6::zeros(),
            g: Vector6::zeros(),
            matched: 0,
        }
    }
}

/// Accumulated moments of the points in one voxel.
#[derive(Clone, Copy, Default)]
struct Slot {
    count: u32,
    sum: [f64; 3],
    /// xx, xy, xz, yy, yz, zz
    sq: [f64; 6],
}

/// A hash table of voxels keyed by integer cell coordinates: an open-addressed index of keys into
/// the voxels stored densely in the order they were first met. Only the voxels a scan has occupy
/// memory, and points in scan order fill it nearly in sequence: as 2¹⁷ slots of moments hashed at
/// random, the three tables held 31 MB resident and a scan's voxelisation missed the cache on
/// almost every point (docs/history.md).
struct VoxelTable {
    /// (key, index into `voxels`), at most half full; [`EMPTY`] where free.
    index: Vec<(u64, u32)>,
    /// The index positions in use, to clear them.
    taken: Vec<u32>,
    voxels: Vec<(u64, Slot)>,
    mask: usize,
    bits: u32,
    inv_res: f32,
}

/// Where `key`'s probe sequence starts in a table of 2^`bits` slots: the top bits of a Fibonacci
/// product, which every key bit reaches. Not its bits from 20 up: in a table of 2¹⁷ those are
/// reached by no bit of the x coordinate (key bits 42 on), so keys differing in x alone would start
/// at one slot and probe each other's. Lookups compare whole keys: the hash decides speed, not
/// results.
#[inline]
fn start_slot(key: u64, bits: u32) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - bits)) as usize
}

impl VoxelTable {
    fn new(capacity_pow2: u32, res: f32) -> Self {
        let n = 1usize << capacity_pow2;
        VoxelTable {
            index: vec![(EMPTY, 0); n],
            taken: Vec::with_capacity(n / 2),
            voxels: Vec::with_capacity(n / 2),
            mask: n - 1,
            bits: capacity_pow2,
            inv_res: 1.0 / res,
        }
    }

    fn clear(&mut self) {
        for &i in &self.taken {
            self.index[i as usize].0 = EMPTY;
        }
        self.taken.clear();
        self.voxels.clear();
    }

    /// The voxels, in the order they were first met: key and moments.
    fn iter(&self) -> impl Iterator<Item = &(u64, Slot)> {
        self.voxels.iter()
    }

    #[inline]
    fn key_of(&self, p: [f32; 3]) -> Option<u64> {
        let f = |v: f32| -> Option<i64> {
            let s = v * self.inv_res;
            if !s.is_finite() {
                return None;
            }
            // floor by truncation: without SSE4.1 (the baseline x86-64 target) `f32::floor` is a
            // libm call, 2–3 % of a frame here. The cast saturates; far cells fail the test below.
            let t = s as i64;
            let c = t - ((t as f32) > s) as i64;
            (c.unsigned_abs() <= 1_000_000).then_some(c)
        };
        Some(Self::key_of_coords([f(p[0])?, f(p[1])?, f(p[2])?]))
    }

    /// The integer cell coordinates a key was made from.
    fn coords(key: u64) -> [i64; 3] {
        let f = |shift: u32| ((key >> shift) & 0x1f_ffff) as i64 - (1 << 20);
        [f(42), f(21), f(0)]
    }

    #[inline]
    fn key_of_coords(c: [i64; 3]) -> u64 {
        let f = |v: i64| ((v + (1 << 20)) as u64) & 0x1f_ffff;
        (f(c[0]) << 42) | (f(c[1]) << 21) | f(c[2])
    }

    #[cfg(test)]
    fn find(&self, key: u64) -> Option<&Slot> {
        let mut i = start_slot(key, self.bits);
        loop {
            let (k, v) = self.index[i];
            if k == key {
                return Some(&self.voxels[v as usize].1);
            }
            if k == EMPTY {
                return None;
            }
            i = (i + 1) & self.mask;
        }
    }

    /// The moments of `key`, inserted empty when new; `None` when the table is full.
    fn slot(&mut self, key: u64) -> Option<&mut Slot> {
        let mut i = start_slot(key, self.bits);
        let v = loop {
            let (k, v) = self.index[i];
            if k == key {
                break v as usize;
            }
            if k == EMPTY {
                // Keep the load factor at most one half so probes stay short.
                if self.voxels.len() * 2 >= self.index.len() {
                    return None;
                }
                let v = self.voxels.len();
                self.index[i] = (key, v as u32);
                self.taken.push(i as u32);
                self.voxels.push((key, Slot::default()));
                break v;
            }
            i = (i + 1) & self.mask;
        };
        Some(&mut self.voxels[v].1)
    }

    /// Insert a point; `false` when the table is full (the point is then ignored).
    fn add(&mut self, p: [f32; 3]) -> bool {
        let Some(key) = self.key_of(p) else {
            return false;
        };
        let Some(s) = self.slot(key) else {
            return false;
        };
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

    /// Merge the moments of a finer voxel into this table's cell `key`.
    fn merge(&mut self, key: u64, m: &Slot) {
        if let Some(s) = self.slot(key) {
            s.count += m.count;
            for i in 0..3 {
                s.sum[i] += m.sum[i];
            }
            for i in 0..6 {
                s.sq[i] += m.sq[i];
            }
        }
    }
}

/// One NDT cell: mean and information matrix (inverse regularised covariance).
#[derive(Clone, Copy)]
struct Cell {
    key: u64,
    mean: Vector3<f64>,
    info: Matrix3<f64>,
}

/// NDT tunables.
#[derive(Clone, Debug)]
pub struct NdtConfig {
    /// Target cell size (metres).
    pub resolution_m: f32,
    /// Source down-sampling voxel (metres), rounded down to the target resolution over a power of
    /// two (the voxels' moments make the target cells, so they must nest in them).
    pub source_voxel_m: f32,
    /// Points farther than this are not registered (sparse, and the far field carries little).
    pub max_range_m: f32,
    pub max_iterations: usize,
    /// Stop when the update is smaller than this (radians / metres): 10⁻⁵ is 0.0006° and
    /// 0.01 mm, far below what the de-skew and the local map resolve.
    pub epsilon: f64,
    /// The coarse level stops when its update is smaller than this: the fine level's first step
    /// is 3–20 mm on KITTI, so converging the coarse cells further is work the fine level
    /// undoes.
    pub coarse_epsilon: f64,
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
            epsilon: 1e-5,
            coarse_epsilon: 1e-3,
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

/// No cell at this slot.
const NO_CELL: u32 = u32::MAX;

/// One resolution of the target: voxel moments and the cells derived from them.
struct TargetGrid {
    table: VoxelTable,
    /// The cells' keys and their indices in `cells`, open-addressed in the first `index_len`
    /// entries (a power of two, at least twice the cells): the registration looks up 7 cells per
    /// point and iteration, and this index of the few thousand cells stays in cache where the
    /// voxel table's 2¹⁷ keys (1 MB) did not.
    index: Vec<(u64, u32)>,
    index_len: usize,
    cells: Vec<Cell>,
    res: f32,
}

impl TargetGrid {
    fn new(res: f32) -> Self {
        let table = VoxelTable::new(17, res);
        let n = table.index.len();
        TargetGrid {
            table,
            // The table holds at most n / 2 voxels, so at most that many cells.
            index: vec![(EMPTY, NO_CELL); n],
            index_len: 16,
            cells: Vec::with_capacity(n / 2),
            res,
        }
    }

    /// Build the cells from the moments of `base`'s voxels, `ratio` of which make one cell along
    /// each axis (the voxels nest in the cells, so this is the moments of the points themselves).
    fn build(&mut self, base: &VoxelTable, ratio: i64, min_points: u32) {
        self.cells.clear();
        self.table.clear();
        for (key, moments) in base.iter() {
            let c = VoxelTable::coords(*key);
            let parent = VoxelTable::key_of_coords(c.map(|v| v.div_euclid(ratio)));
            self.table.merge(parent, moments);
        }
        for &(key, s) in self.table.iter() {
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
            self.cells.push(Cell { key, mean, info });
        }
        self.index[..self.index_len].fill((EMPTY, NO_CELL));
        // At most half full, so that probes stay short.
        self.index_len = (2 * self.cells.len())
            .next_power_of_two()
            .clamp(16, self.index.len());
        let mask = self.index_len - 1;
        for (c, cell) in self.cells.iter().enumerate() {
            let mut i = start_slot(cell.key, self.index_len.trailing_zeros());
            while self.index[i].0 != EMPTY {
                i = (i + 1) & mask;
            }
            self.index[i] = (cell.key, c as u32);
        }
    }

    /// The cell whose key is `key`, if any.
    #[inline]
    fn cell(&self, key: u64) -> Option<&Cell> {
        let mask = self.index_len - 1;
        let mut i = start_slot(key, self.index_len.trailing_zeros());
        loop {
            let (k, c) = self.index[i];
            if k == key {
                return Some(&self.cells[c as usize]);
            }
            if k == EMPTY {
                return None;
            }
            i = (i + 1) & mask;
        }
    }
}

/// NDT registration on preallocated tables: the target at two resolutions (coarse first, so a metre
/// of motion along a corridor, where walls and road say nothing, is still within reach) and one
/// scan's voxels.
///
/// A scan is voxelised once ([`Ndt::load`]): its voxels' means are the source points of its
/// registration, and their moments, merged, the target cells for the scan after it. The voxels
/// nest in the cells (the voxel is the target resolution over a power of two), so the cells are
/// those of the points themselves, built from a few thousand voxels instead of every point.
pub struct Ndt {
    cfg: NdtConfig,
    levels: [TargetGrid; 2],
    /// Voxels per cell along each axis, per level.
    ratios: [i64; 2],
    voxels: VoxelTable,
    source: Vec<[f32; 3]>,
    /// Every `stride`-th source point, for a registration that needs less precision
    /// ([`Ndt::align_loaded_thinned`]).
    thinned: Vec<[f32; 3]>,
    has_target: bool,
}

impl Ndt {
    pub fn new(cfg: NdtConfig) -> Self {
        // The largest voxel no bigger than the configured one that nests in the cells.
        let k = (cfg.resolution_m / cfg.source_voxel_m)
            .log2()
            .ceil()
            .clamp(0.0, 10.0) as i32;
        let voxel = cfg.resolution_m / (1 << k) as f32;
        let voxels = VoxelTable::new(17, voxel);
        Ndt {
            levels: [
                TargetGrid::new(cfg.resolution_m * 2.0),
                TargetGrid::new(cfg.resolution_m),
            ],
            ratios: [2 << k, 1 << k],
            source: Vec::with_capacity(voxels.index.len() / 2),
            thinned: Vec::with_capacity(voxels.index.len() / 2),
            voxels,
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

    /// Voxelise a scan: the ground band, the points within 1 m (the vehicle itself) and those
    /// beyond `max_range_m` are left out. Replaces the scan loaded before.
    pub fn load(&mut self, points: &[[f32; 4]]) {
        self.voxels.clear();
        let r2 = self.cfg.max_range_m * self.cfg.max_range_m;
        let min_z = ground_height(points) + self.cfg.ground_band_m;
        for p in points {
            let q = [p[0], p[1], p[2]];
            let d2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
            if q[2] >= min_z && d2 <= r2 && d2 > 1.0 {
                self.voxels.add(q);
            }
        }
        self.source.clear();
        for (_, s) in self.voxels.iter() {
            let c = s.count as f64;
            self.source.push([
                (s.sum[0] / c) as f32,
                (s.sum[1] / c) as f32,
                (s.sum[2] / c) as f32,
            ]);
        }
    }

    /// Make the loaded scan the target of the next registration.
    pub fn target_loaded(&mut self) {
        let min_points = self.cfg.min_points_per_cell;
        for (level, &ratio) in self.levels.iter_mut().zip(&self.ratios) {
            level.build(&self.voxels, ratio, min_points);
        }
        self.has_target = !self.levels[1].cells.is_empty();
    }

    /// Build the target distributions from a scan ([`Ndt::load`], then [`Ndt::target_loaded`]).
    pub fn set_target(&mut self, points: &[[f32; 4]]) {
        self.load(points);
        self.target_loaded();
    }

    /// Register `points` (source) onto the target, starting from `initial` (source → target);
    /// the scan stays loaded.
    pub fn align(&mut self, points: &[[f32; 4]], initial: &Pose) -> Result<NdtResult, NdtError> {
        self.load(points);
        self.align_loaded(initial)
    }

    /// Register the loaded scan onto the target, starting from `initial` (source → target).
    pub fn align_loaded(&mut self, initial: &Pose) -> Result<NdtResult, NdtError> {
        self.align_points(&self.source, initial, Threads::Pool)
    }

    /// [`Ndt::align_loaded`] on every `stride`-th of the scan's voxels: about `stride` times less
    /// work, for a registration whose motion needs less precision than the local map's.
    pub fn align_loaded_thinned(
        &mut self,
        initial: &Pose,
        stride: usize,
    ) -> Result<NdtResult, NdtError> {
        let mut thinned = std::mem::take(&mut self.thinned);
        thinned.clear();
        thinned.extend(self.source.iter().step_by(stride.max(1)));
        // A frame nobody waits on: one thread, so that the pool's wake-ups between iterations cost
        // no CPU (measured in docs/history.md); the chunks are the same, so is the result.
        let result = self.align_points(&thinned, initial, Threads::One);
        self.thinned = thinned;
        result
    }

    fn align_points(
        &self,
        source: &[[f32; 3]],
        initial: &Pose,
        threads: Threads,
    ) -> Result<NdtResult, NdtError> {
        if !self.has_target {
            return Err(NdtError::NoTarget);
        }
        let cells = self.levels[1].cells.len();
        if source.len() < 50 || cells < 20 {
            return Err(NdtError::TooFewPoints {
                source: source.len(),
                cells,
            });
        }
        let mut t = *initial;
        let mut converged = false;
        let mut iterations = 0;
        let mut ratio = 0.0;
        for level in 0..2 {
            converged = false;
            let (budget, epsilon) = if level == 0 {
                (self.cfg.max_iterations / 3, self.cfg.coarse_epsilon)
            } else {
                (self.cfg.max_iterations, self.cfg.epsilon)
            };
            for _ in 0..budget {
                iterations += 1;
                let (h, g, matched) = normal_equations(&self.levels[level], &t, source, threads);
                ratio = matched as f64 / source.len() as f64;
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
                if step.norm() < epsilon {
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
}

/// Where a registration's chunks run.
#[derive(Clone, Copy)]
enum Threads {
    /// rayon's pool: the frame's latency.
    Pool,
    /// The calling thread: the CPU.
    One,
}

/// The normal equations of `source` moved by `t` against `grid`'s cells, summed over chunks in
/// order, so that the sum does not depend on `threads`.
fn normal_equations(
    grid: &TargetGrid,
    t: &Pose,
    source: &[[f32; 3]],
    threads: Threads,
) -> (Matrix6<f64>, Vector6<f64>, usize) {
    let mut parts = [Normal::zero(); CHUNKS];
    let len = source.len().div_ceil(CHUNKS).max(1);
    match threads {
        Threads::Pool => parts
            .par_iter_mut()
            .zip(source.par_chunks(len))
            .for_each(|(part, chunk)| *part = normal_chunk(grid, t, chunk)),
        Threads::One => parts
            .iter_mut()
            .zip(source.chunks(len))
            .for_each(|(part, chunk)| *part = normal_chunk(grid, t, chunk)),
    }
    let sum = parts.iter().fold(Normal::zero(), |a, p| Normal {
        h: a.h + p.h,
        g: a.g + p.g,
        matched: a.matched + p.matched,
    });
    (sum.h, sum.g, sum.matched)
}

/// The normal equations of `points` (source) moved by `t` against the cells of `grid`.
fn normal_chunk(grid: &TargetGrid, t: &Pose, points: &[[f32; 3]]) -> Normal {
    let mut n = Normal::zero();
    let res = grid.res;
    // Cauchy scale in Mahalanobis units.
    let c2 = 9.0;
    for p in points {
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
            let Some(cell) = grid.cell(key) else {
                continue;
            };
            let r = q.coords - cell.mean;
            let m2 = r.dot(&(cell.info * r));
            if best.as_ref().is_none_or(|b| m2 < b.0) {
                best = Some((m2, r, cell.info));
            }
        }
        let Some((m2, r, info)) = best else { continue };
        if m2 < 9.0 {
            n.matched += 1;
        }
        add_point(&mut n, &q.coords, &r, &info, 1.0 / (1.0 + m2 / c2));
    }
    n
}

/// One point's share of the normal equations: `Jᵀ·w·Σ⁻¹·J` into `h`, `Jᵀ·w·Σ⁻¹·r` into `g`, `q`
/// the moved point, `r` its residual to the cell's mean.
#[inline(always)]
fn add_point(n: &mut Normal, q: &Vector3<f64>, r: &Vector3<f64>, info: &Matrix3<f64>, w: f64) {
    // d(exp(ξ)·q)/dξ = J = [-[q]×, I]. Jᵀ·Σ⁻¹ and (Jᵀ·Σ⁻¹·w)·J written out over J's non-zero
    // entries: every element is one product or the sum of two (the dense products added exact
    // zeros and multiplied by exact ones; two terms sum the same in either order), so the
    // normal equations are the same bit for bit, at a fraction of the 162 multiplications.
    let (qx, qy, qz) = (q.x, q.y, q.z);
    let mut jt_info = nalgebra::Matrix6x3::<f64>::zeros();
    for c in 0..3 {
        let (a0, a1, a2) = (info[(0, c)], info[(1, c)], info[(2, c)]);
        jt_info[(0, c)] = -qz * a1 + qy * a2;
        jt_info[(1, c)] = qz * a0 + -qx * a2;
        jt_info[(2, c)] = -qy * a0 + qx * a1;
        jt_info[(3, c)] = a0;
        jt_info[(4, c)] = a1;
        jt_info[(5, c)] = a2;
    }
    let jt_info = jt_info * w;
    for a in 0..6 {
        let (b0, b1, b2) = (jt_info[(a, 0)], jt_info[(a, 1)], jt_info[(a, 2)]);
        n.h[(a, 0)] += b1 * -qz + b2 * qy;
        n.h[(a, 1)] += b0 * qz + b2 * -qx;
        n.h[(a, 2)] += b0 * -qy + b1 * qx;
        n.h[(a, 3)] += b0;
        n.h[(a, 4)] += b1;
        n.h[(a, 5)] += b2;
    }
    n.g += jt_info * r;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_points_normal_equations_equal_the_dense_products_bit_for_bit() {
        let mut s = 11u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        let (mut fast, mut dense) = (Normal::zero(), Normal::zero());
        for _ in 0..500 {
            let q = Vector3::new(rnd() * 60.0, rnd() * 60.0, rnd() * 3.0);
            let r = Vector3::new(rnd(), rnd(), rnd()) * 0.5;
            // An information matrix as the cells make them, not exactly symmetric.
            let m = Matrix3::from_fn(|_, _| rnd());
            let info = m * m.transpose() + Matrix3::from_fn(|_, _| rnd() * 1e-12);
            let w = 0.5 + rnd().abs();
            add_point(&mut fast, &q, &r, &info, w);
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
            dense.h += jt_info * j;
            dense.g += jt_info * r;
        }
        for (a, b) in fast.h.iter().zip(dense.h.iter()) {
            assert_eq!(a.to_bits(), b.to_bits());
        }
        for (a, b) in fast.g.iter().zip(dense.g.iter()) {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }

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
        // Thinned: every voxel is the full registration itself; every 2nd still finds the motion.
        let every = ndt
            .align_loaded_thinned(&Pose::identity(), 1)
            .expect("registration");
        assert_eq!(every.transform, r.transform);
        let thinned = ndt
            .align_loaded_thinned(&Pose::identity(), 2)
            .expect("registration");
        for t in [r.transform, thinned.transform] {
            let err = t * motion.inverse();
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
    }

    #[test]
    fn cells_from_voxels_are_the_cells_of_the_points() {
        let points = scene();
        for (resolution_m, source_voxel_m) in [(2.0, 1.0), (2.0, 0.7), (1.5, 2.0)] {
            let mut ndt = Ndt::new(NdtConfig {
                resolution_m,
                source_voxel_m,
                ..NdtConfig::default()
            });
            ndt.set_target(&points);
            let min_z = ground_height(&points) + ndt.cfg.ground_band_m;
            let r2 = ndt.cfg.max_range_m * ndt.cfg.max_range_m;
            for level in &ndt.levels {
                // The cell moments accumulated from the points one by one.
                let mut direct = VoxelTable::new(17, level.res);
                for p in &points {
                    let d2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
                    if p[2] >= min_z && d2 <= r2 && d2 > 1.0 {
                        direct.add([p[0], p[1], p[2]]);
                    }
                }
                assert_eq!(direct.voxels.len(), level.table.voxels.len());
                for (key, a) in direct.iter() {
                    let key = *key;
                    let b = level.table.find(key).expect("the same cells");
                    assert_eq!(a.count, b.count, "cell {:?}", VoxelTable::coords(key));
                    for k in 0..3 {
                        assert!((a.sum[k] - b.sum[k]).abs() < 1e-6 * a.sum[k].abs().max(1.0));
                    }
                    for k in 0..6 {
                        assert!((a.sq[k] - b.sq[k]).abs() < 1e-6 * a.sq[k].abs().max(1.0));
                    }
                }
            }
        }
    }

    #[test]
    fn the_cell_index_holds_the_cells_and_nothing_else_after_a_rebuild_too() {
        let points = scene();
        // A second scan, moved 3 m: most of its cells are new, and the first scan's must go.
        let moved: Vec<[f32; 4]> = points
            .iter()
            .map(|p| [p[0] + 3.0, p[1], p[2], p[3]])
            .collect();
        let mut ndt = Ndt::new(NdtConfig::default());
        let mut before: [Vec<u64>; 2] = Default::default();
        for scan in [&points, &moved, &points] {
            ndt.set_target(scan);
            let min_points = ndt.cfg.min_points_per_cell;
            for (level, before) in ndt.levels.iter().zip(before.iter_mut()) {
                // The last scan's cells that this one lacks are gone from the index.
                let gone = before
                    .iter()
                    .filter(|&&k| level.table.find(k).is_none_or(|s| s.count < min_points));
                assert!(gone.clone().count() > 0 || before.is_empty());
                for &k in gone {
                    assert!(
                        level.cell(k).is_none(),
                        "stale cell {:?}",
                        VoxelTable::coords(k)
                    );
                }
                before.clear();
                let mut cells = 0;
                for &(key, ref s) in level.table.iter() {
                    let found = level.cell(key);
                    assert_eq!(
                        found.is_some(),
                        s.count >= min_points,
                        "voxel {:?}",
                        VoxelTable::coords(key)
                    );
                    if let Some(cell) = found {
                        cells += 1;
                        before.push(key);
                        let c = s.count as f64;
                        assert_eq!(
                            cell.mean,
                            Vector3::new(s.sum[0] / c, s.sum[1] / c, s.sum[2] / c)
                        );
                    }
                }
                assert_eq!(cells, level.cells.len());
                assert!(cells > 20, "the scene makes cells");
                // Keys of cells about 2 km away, which the scan does not touch.
                for x in 900..910 {
                    let key = VoxelTable::key_of_coords([x, -x, 7]);
                    assert!(level.cell(key).is_none());
                }
            }
        }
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
