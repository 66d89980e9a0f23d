//! Adaptive 6-DoF search over the 3⁶ − 1 = 728 neighbours, Levinson & Thrun's F_c, and a quadratic
//! fit of the score surface for the covariance.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use nalgebra::{Matrix6, SMatrix, SVector, SymmetricEigen, Vector6};
use rayon::prelude::*;

use crate::geometry::{Delta, Intrinsics, Pose, Projection, perturb, pose_delta};
use crate::score::{Stage, WindowFrame};

/// Number of neighbours of a pose on the 6-D grid.
pub const NEIGHBOURS: usize = 728;

/// Steps of one search level: rotation (radians) and translation (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Steps {
    pub rot: f64,
    pub trans: f64,
}

impl Steps {
    pub fn deg_m(rot_deg: f64, trans_m: f64) -> Self {
        Steps {
            rot: rot_deg.to_radians(),
            trans: trans_m,
        }
    }
    fn delta(&self, o: &[i8; 6]) -> Delta {
        Delta::new(
            o[0] as f64 * self.rot,
            o[1] as f64 * self.rot,
            o[2] as f64 * self.rot,
            o[3] as f64 * self.trans,
            o[4] as f64 * self.trans,
            o[5] as f64 * self.trans,
        )
    }
}

/// Bounds the search never leaves, around a reference (the initial extrinsic): mounts drift by
/// fractions of a degree and centimetres, so an optimum metres away is the score being gamed.
#[derive(Clone, Copy, Debug)]
pub struct Bounds {
    pub reference: Pose,
    pub max_rot: f64,
    pub max_trans: f64,
    /// Where this update started and how far (per rotation axis) one update may move from it.
    pub start: Pose,
    pub max_update_rot: f64,
}

impl Bounds {
    pub fn contains(&self, t: &Pose) -> bool {
        let d = pose_delta(&(t * self.reference.inverse()));
        let u = pose_delta(&(t * self.start.inverse()));
        d.fixed_rows::<3>(0).norm() <= self.max_rot
            && d.fixed_rows::<3>(3).norm() <= self.max_trans
            && u.fixed_rows::<3>(0)
                .iter()
                .all(|r| r.abs() <= self.max_update_rot)
    }
}

/// What a search did.
#[derive(Clone, Copy, Debug)]
pub struct SearchOutcome {
    pub pose: Pose,
    pub score: f64,
    pub start_score: f64,
    pub moves: usize,
    pub evaluations: usize,
    pub hit_iteration_cap: bool,
}

/// Evaluates candidates over the window; owns the neighbour table and result buffers.
pub struct Searcher {
    offsets: Vec<[i8; 6]>,
    /// The 26 rotation-only neighbours, in the order they have in `offsets`.
    rotation_offsets: Vec<[i8; 6]>,
    scores: Vec<f64>,
    poses: Vec<Pose>,
    fit_inv: SMatrix<f64, 28, 28>,
    fit_rhs: SVector<f64, 28>,
    features: Vec<[f64; 28]>,
    grid: Vec<(Pose, f64)>,
    /// Per-frame scores already computed, one table per frame (by [`WindowFrame::id`]).
    cache: Vec<FrameCache>,
    /// Per candidate being evaluated, the scores that were not in the cache: entered into it once
    /// the parallel evaluation is done.
    fresh: Vec<Fresh>,
    /// Per candidate being evaluated, its projection (`None`: not scored).
    projs: Vec<Option<Projection>>,
    /// The grid's scores while they are computed.
    grid_scores: Vec<f64>,
}

/// A candidate's key and the per-frame scores computed for it, bit `j` of `mask` for frame `j`.
#[derive(Clone, Copy)]
struct Fresh {
    key: ScoreKey,
    values: [f32; CACHED_FRAMES],
    mask: u64,
}

impl Fresh {
    const NONE: Fresh = Fresh {
        key: ([0; 12], false),
        values: [0.0; CACHED_FRAMES],
        mask: 0,
    };
}

/// A frame's scores by candidate projection and stage. A frame stays in the window (and the
/// refinement window) for up to 9 searches, and each search scores it at poses the previous ones
/// already scored: the detection neighbourhood and the coarse grid around an unchanged extrinsic,
/// the refinement's climb along the same path. A score depends only on the frame and the
/// projection, so the cached value is the one a new computation would give, bit for bit.
struct FrameCache {
    id: u64,
    scores: HashMap<ScoreKey, f32, BuildHasherDefault<KeyHasher>>,
}

/// The score cache's hasher: a multiply-and-rotate over the key's words. The keys are the search's
/// own projections, nothing an adversary chooses, and the default SipHash cost a 52-byte key's
/// worth of rounds at every frame of every candidate.
#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn write(&mut self, bytes: &[u8]) {
        for c in bytes.chunks(8) {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            self.write_u64(u64::from_le_bytes(w));
        }
    }

    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(5) ^ x).wrapping_mul(0x517c_c1b7_2722_0a95);
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

/// The projection matrix's bits and the stage.
type ScoreKey = ([u32; 12], bool);

fn score_key(p: &Projection, stage: Stage) -> ScoreKey {
    (p.m.map(f32::to_bits), stage == Stage::Fine)
}

/// Frames a search may cache (the estimator keeps at most 40); frames beyond are scored afresh. At
/// most 64 (`Fresh::mask`).
const CACHED_FRAMES: usize = 40;
/// Tables kept: the kept frames, the one entering, and slack.
const CACHE_TABLES: usize = CACHED_FRAMES + 2;
/// Entries per table; a full table is emptied and refilled (recent poses are the ones reused).
const CACHE_ENTRIES: usize = 4096;
/// Candidates scored in one parallel pass at most: the 3⁶ neighbourhood or a 15³ rotation grid.
const MAX_CANDIDATES: usize = 15 * 15 * 15;

/// Candidates evaluated together: the first better one within a block wins, in the fixed order.
const BLOCK: usize = 52;
/// The same for the 26 rotation-only neighbours: about half of them, so that a better one among the
/// first spares scoring the rest.
const ROT_BLOCK: usize = 14;

/// What one pass of candidate scoring reads: the frames, their cache tables (from
/// [`Searcher::cache_tables`]) and the stage.
struct Scoring<'a> {
    frames: &'a [&'a WindowFrame],
    tables: &'a [Option<usize>; CACHED_FRAMES],
    cache: &'a [FrameCache],
    stage: Stage,
    alpha: f32,
}

impl Scoring<'_> {
    /// Window scores of the candidates `projs` into `scores` (a `None` keeps its score), each
    /// frame's from its cache table when there; the scores computed go to `fresh`. Frame by frame:
    /// the chunk's candidates all read one frame's maps before the next frame's, so that the map
    /// lines its points land on stay in the core's cache (one candidate at a time over the
    /// refinement's 18 frames, each read the lines of all 18 frames' maps, megabytes, before the
    /// next candidate read them again). Each candidate's frame scores are summed in frame order as
    /// [`Searcher::window_score`] does, so the result is the same bit for bit.
    fn chunk(&self, projs: &[Option<Projection>], fresh: &mut [Fresh], scores: &mut [f64]) {
        // What `Iterator::sum` starts from, so that the running sums below are its sums.
        let zero: f64 = std::iter::empty::<f64>().sum();
        for ((p, fresh), s) in projs.iter().zip(fresh.iter_mut()).zip(scores.iter_mut()) {
            fresh.mask = 0;
            if let Some(p) = p {
                fresh.key = score_key(p, self.stage);
                *s = zero;
            }
        }
        for (j, f) in self.frames.iter().enumerate() {
            let table = self.tables.get(j).copied().flatten();
            let live = projs.iter().zip(fresh.iter_mut()).zip(scores.iter_mut());
            for ((p, fresh), s) in live {
                let Some(p) = p else { continue };
                let v = match table.and_then(|t| self.cache[t].scores.get(&fresh.key)) {
                    Some(&v) => v,
                    None => {
                        let v = f.score(p, self.stage, self.alpha);
                        if table.is_some() {
                            fresh.values[j] = v;
                            fresh.mask |= 1u64 << j;
                        }
                        v
                    }
                };
                *s += v as f64;
            }
        }
    }

    /// [`Scoring::chunk`] over the pool: one chunk of candidates per thread.
    fn candidates(&self, projs: &[Option<Projection>], fresh: &mut [Fresh], scores: &mut [f64]) {
        let chunk = projs.len().div_ceil(rayon::current_num_threads()).max(1);
        projs
            .par_chunks(chunk)
            .zip(fresh.par_chunks_mut(chunk))
            .zip(scores.par_chunks_mut(chunk))
            .for_each(|((projs, fresh), scores)| self.chunk(projs, fresh, scores));
    }
}

impl Default for Searcher {
    fn default() -> Self {
        Self::new()
    }
}

impl Searcher {
    pub fn new() -> Self {
        let mut offsets = Vec::with_capacity(NEIGHBOURS);
        for code in 0..729usize {
            let mut o = [0i8; 6];
            let mut c = code;
            for v in o.iter_mut() {
                *v = (c % 3) as i8 - 1;
                c /= 3;
            }
            if o.iter().any(|&v| v != 0) {
                offsets.push(o);
            }
        }
        // Single-axis moves first, then pairs, …: "first better" then behaves like coordinate descent
        // before it tries diagonal moves.
        offsets.sort_by_key(|o| o.iter().filter(|&&v| v != 0).count());
        let rotation_offsets = offsets
            .iter()
            .filter(|o| o[3..].iter().all(|&v| v == 0))
            .copied()
            .collect();
        let mut features = Vec::with_capacity(729);
        features.push(quad_features(&[0; 6]));
        features.extend(offsets.iter().map(quad_features));
        let mut a = SMatrix::<f64, 28, 28>::zeros();
        for f in &features {
            let v = SVector::<f64, 28>::from_row_slice(f);
            a += v * v.transpose();
        }
        // The full 3⁶ grid determines a 6-D quadratic (three levels per axis), so this is invertible.
        let fit_inv = a.try_inverse().unwrap_or_else(SMatrix::identity);
        Searcher {
            offsets,
            rotation_offsets,
            scores: vec![0.0; NEIGHBOURS],
            poses: vec![Pose::identity(); NEIGHBOURS],
            fit_inv,
            fit_rhs: SVector::zeros(),
            features,
            grid: Vec::with_capacity(MAX_CANDIDATES),
            cache: (0..CACHE_TABLES)
                .map(|_| FrameCache {
                    id: 0,
                    scores: HashMap::with_capacity_and_hasher(CACHE_ENTRIES, Default::default()),
                })
                .collect(),
            fresh: vec![Fresh::NONE; MAX_CANDIDATES],
            projs: vec![None; MAX_CANDIDATES],
            grid_scores: vec![0.0; MAX_CANDIDATES],
        }
    }

    /// Window score of one pose.
    pub fn window_score(
        frames: &[&WindowFrame],
        k: &Intrinsics,
        t: &Pose,
        stage: Stage,
        alpha: f32,
    ) -> f64 {
        let p = Projection::new(k, t);
        frames
            .iter()
            .map(|f| f.score(&p, stage, alpha) as f64)
            .sum()
    }

    /// The cache table of each frame (`None`: not cached), claiming a table for frames that have
    /// none: the one of the oldest frame (the smallest id; frames leave the window oldest first).
    fn cache_tables(&mut self, frames: &[&WindowFrame]) -> [Option<usize>; CACHED_FRAMES] {
        let mut tables = [None; CACHED_FRAMES];
        for (slot, f) in tables.iter_mut().zip(frames) {
            if f.id == 0 {
                continue;
            }
            if let Some(i) = self.cache.iter().position(|c| c.id == f.id) {
                *slot = Some(i);
                continue;
            }
            let in_use = |c: &FrameCache| frames.iter().any(|g| g.id == c.id && c.id != 0);
            let free = (0..self.cache.len())
                .filter(|&i| !in_use(&self.cache[i]))
                .min_by_key(|&i| self.cache[i].id);
            if let Some(i) = free {
                self.cache[i].id = f.id;
                self.cache[i].scores.clear();
                *slot = Some(i);
            }
        }
        tables
    }

    /// Enter the fresh scores of candidates `range` into the cache.
    fn remember(&mut self, tables: &[Option<usize>; CACHED_FRAMES], range: std::ops::Range<usize>) {
        for i in range {
            let Fresh { key, values, mask } = self.fresh[i];
            for (j, table) in tables.iter().enumerate() {
                if let Some(t) = table.filter(|_| mask & (1u64 << j) != 0) {
                    let scores = &mut self.cache[t].scores;
                    if scores.len() >= CACHE_ENTRIES {
                        scores.clear();
                    }
                    scores.insert(key, values[j]);
                }
            }
        }
    }

    /// Window score of one pose through the cache.
    fn score_one(
        &mut self,
        frames: &[&WindowFrame],
        k: &Intrinsics,
        t: &Pose,
        stage: Stage,
        alpha: f32,
    ) -> f64 {
        let tables = self.cache_tables(frames);
        let mut s = [0.0];
        let scoring = Scoring {
            frames,
            tables: &tables,
            cache: &self.cache,
            stage,
            alpha,
        };
        scoring.chunk(&[Some(Projection::new(k, t))], &mut self.fresh[..1], &mut s);
        self.remember(&tables, 0..1);
        s[0]
    }

    /// Scores of neighbours `range` of `center` into `self.scores[range]` (out-of-bounds ones get −∞).
    #[allow(clippy::too_many_arguments)]
    fn evaluate(
        &mut self,
        frames: &[&WindowFrame],
        k: &Intrinsics,
        center: &Pose,
        steps: Steps,
        range: std::ops::Range<usize>,
        stage: Stage,
        alpha: f32,
        bounds: Option<&Bounds>,
        rotation_only: bool,
    ) {
        let tables = self.cache_tables(frames);
        let table = if rotation_only {
            &self.rotation_offsets
        } else {
            &self.offsets
        };
        let offsets = &table[range.clone()];
        let poses = &mut self.poses[range.clone()];
        for (p, o) in poses.iter_mut().zip(offsets) {
            *p = perturb(center, &steps.delta(o));
        }
        // A zero translation step freezes translation: those neighbours duplicate rotation-only ones.
        let frozen = steps.trans == 0.0;
        let projs = &mut self.projs[range.clone()];
        let scores = &mut self.scores[range.clone()];
        for (((proj, s), p), o) in projs
            .iter_mut()
            .zip(scores.iter_mut())
            .zip(&*poses)
            .zip(offsets)
        {
            *proj = None;
            if frozen && o[3..].iter().any(|&v| v != 0) {
                *s = f64::NAN;
            } else if bounds.is_none_or(|b| b.contains(p)) {
                *proj = Some(Projection::new(k, p));
            } else {
                *s = f64::NEG_INFINITY;
            }
        }
        let scoring = Scoring {
            frames,
            tables: &tables,
            cache: &self.cache,
            stage,
            alpha,
        };
        scoring.candidates(projs, &mut self.fresh[range.clone()], scores);
        self.remember(&tables, range);
    }

    /// Hill-climb from `start`: scan the neighbours in order, jump to the first better one and restart
    /// there; when none is better, halve the steps down to `min_steps`; stop there, after `max_moves`
    /// jumps, or after `max_evaluations` candidate poses (the iteration cap that bounds the frame time).
    #[allow(clippy::too_many_arguments)]
    pub fn climb(
        &mut self,
        frames: &[&WindowFrame],
        k: &Intrinsics,
        start: &Pose,
        stage: Stage,
        alpha: f32,
        start_steps: Steps,
        min_steps: Steps,
        max_moves: usize,
        max_evaluations: usize,
        bounds: &Bounds,
    ) -> SearchOutcome {
        let mut center = *start;
        let start_score = self.score_one(frames, k, &center, stage, alpha);
        let mut best = start_score;
        let mut steps = start_steps;
        let mut moves = 0;
        let mut evaluations = 1;
        let mut capped = false;
        // Improvements smaller than this are float noise, not signal.
        let eps = 1e-7 * frames.len().max(1) as f64;
        'levels: loop {
            let mut moved = true;
            // A zero translation step: only the 26 rotation neighbours, so that every candidate of a
            // block is scored (the other 702 would be skipped) and the pool's threads share the work.
            let rotation_only = steps.trans == 0.0;
            let count = if rotation_only {
                self.rotation_offsets.len()
            } else {
                NEIGHBOURS
            };
            while moved {
                moved = false;
                let mut b = 0;
                let block = if rotation_only { ROT_BLOCK } else { BLOCK };
                while b < count {
                    let end = (b + block).min(count);
                    self.evaluate(
                        frames,
                        k,
                        &center,
                        steps,
                        b..end,
                        stage,
                        alpha,
                        Some(bounds),
                        rotation_only,
                    );
                    // Frozen (NaN) neighbours cost nothing and never compare greater.
                    evaluations += (b..end).filter(|&i| !self.scores[i].is_nan()).count();
                    if evaluations >= max_evaluations {
                        capped = true;
                        break 'levels;
                    }
                    if let Some(i) = (b..end).find(|&i| self.scores[i] > best + eps) {
                        center = self.poses[i];
                        best = self.scores[i];
                        moves += 1;
                        moved = true;
                        if moves >= max_moves {
                            capped = true;
                            break 'levels;
                        }
                        break;
                    }
                    b = end;
                }
            }
            if steps.rot <= min_steps.rot * 1.0001 && steps.trans <= min_steps.trans * 1.0001 {
                break;
            }
            steps = Steps {
                rot: (steps.rot * 0.5).max(min_steps.rot),
                trans: (steps.trans * 0.5).max(min_steps.trans),
            };
        }
        SearchOutcome {
            pose: center,
            score: best,
            start_score,
            moves,
            evaluations,
            hit_iteration_cap: capped,
        }
    }

    /// The best rotation on a `(2n+1)³` grid of `step` around `center` (rotation about the camera axes,
    /// translation held; `n` at most 7), by window score: the start of the coarse climb, so that it begins in the
    /// best basin within reach instead of the nearest one.
    #[allow(clippy::too_many_arguments)]
    pub fn best_rotation_on_grid(
        &mut self,
        frames: &[&WindowFrame],
        k: &Intrinsics,
        center: &Pose,
        stage: Stage,
        alpha: f32,
        step: f64,
        n: i32,
        bounds: &Bounds,
    ) -> (Pose, f64) {
        // At most 15³ poses: the buffers are sized for that.
        let n = n.min(7);
        let side = (2 * n + 1) as usize;
        let count = side * side * side;
        let tables = self.cache_tables(frames);
        let grid = &mut self.grid;
        grid.clear();
        for i in 0..count {
            let (a, b, c) = (
                (i % side) as i32 - n,
                ((i / side) % side) as i32 - n,
                (i / (side * side)) as i32 - n,
            );
            let d = Delta::new(
                a as f64 * step,
                b as f64 * step,
                c as f64 * step,
                0.0,
                0.0,
                0.0,
            );
            grid.push((perturb(center, &d), f64::NEG_INFINITY));
        }
        let (projs, scores) = (&mut self.projs[..count], &mut self.grid_scores[..count]);
        for ((proj, s), (p, _)) in projs.iter_mut().zip(scores.iter_mut()).zip(grid.iter()) {
            *s = f64::NEG_INFINITY;
            *proj = bounds.contains(p).then(|| Projection::new(k, p));
        }
        let scoring = Scoring {
            frames,
            tables: &tables,
            cache: &self.cache,
            stage,
            alpha,
        };
        scoring.candidates(projs, &mut self.fresh[..count], scores);
        for ((_, g), &s) in self.grid.iter_mut().zip(scores.iter()) {
            *g = s;
        }
        self.remember(&tables, 0..count);
        self.grid
            .iter()
            .cloned()
            .fold((*center, f64::NEG_INFINITY), |best, g| {
                if g.1 > best.1 { g } else { best }
            })
    }

    /// Levinson & Thrun's F_c: the share of the 728 neighbours at `steps` that score lower than
    /// `center`, plus a quadratic fit of those 729 scores for the covariance (`Searcher::fit`).
    pub fn neighbourhood(
        &mut self,
        frames: &[&WindowFrame],
        k: &Intrinsics,
        center: &Pose,
        stage: Stage,
        alpha: f32,
        steps: Steps,
    ) -> Neighbourhood {
        let c = self.score_one(frames, k, center, stage, alpha);
        self.evaluate(
            frames,
            k,
            center,
            steps,
            0..NEIGHBOURS,
            stage,
            alpha,
            None,
            false,
        );
        let evaluated = self.scores.iter().filter(|s| !s.is_nan()).count().max(1);
        let lower = self.scores.iter().filter(|&&s| s < c).count();
        let mut mask = [true; NEIGHBOURS];
        for (e, s) in mask.iter_mut().zip(self.scores.iter_mut()) {
            if s.is_nan() {
                *e = false;
                *s = c;
            }
        }
        let fit_steps = Steps {
            trans: if steps.trans == 0.0 { 1.0 } else { steps.trans },
            ..steps
        };
        let covariance = self.fit(c, fit_steps, &mask);
        Neighbourhood {
            center_score: c,
            fraction_lower: lower as f64 / evaluated as f64,
            covariance,
            steps,
        }
    }

    /// Quadratic fit `s ≈ c + gᵀx + ½ xᵀHx` over the 3⁶ grid (x in step units), then the covariance
    /// `Σ = 2 σ_res (−H)⁻¹` in physical units: the region where the fitted score falls by the fit's
    /// residual noise. Flat or upward-curved directions get a large, clamped variance.
    fn fit(
        &mut self,
        center_score: f64,
        steps: Steps,
        evaluated: &[bool; NEIGHBOURS],
    ) -> Matrix6<f64> {
        self.fit_rhs.fill(0.0);
        let mut all = [0.0f64; 729];
        all[0] = center_score;
        all[1..].copy_from_slice(&self.scores);
        let mut used = [true; 729];
        used[1..].copy_from_slice(evaluated);
        let n_used = used.iter().filter(|&&u| u).count();
        // Only evaluated neighbours enter the fit; with translation frozen the translation terms have
        // no data, and the small ridge keeps their coefficients (so their curvature) at zero.
        let mut a = if n_used == 729 {
            SMatrix::<f64, 28, 28>::zeros()
        } else {
            SMatrix::<f64, 28, 28>::identity() * 1e-9
        };
        for ((f, &s), &u) in self.features.iter().zip(all.iter()).zip(used.iter()) {
            if !u {
                continue;
            }
            for (j, fj) in f.iter().enumerate() {
                self.fit_rhs[j] += fj * s;
            }
            if n_used != 729 {
                let v = SVector::<f64, 28>::from_row_slice(f);
                a += v * v.transpose();
            }
        }
        let inv = if n_used == 729 {
            self.fit_inv
        } else {
            a.try_inverse().unwrap_or_else(SMatrix::identity)
        };
        let coef = inv * self.fit_rhs;
        let mut h = Matrix6::zeros();
        let mut idx = 7;
        for i in 0..6 {
            for j in i..6 {
                if i == j {
                    h[(i, i)] = 2.0 * coef[idx];
                } else {
                    h[(i, j)] = coef[idx];
                    h[(j, i)] = coef[idx];
                }
                idx += 1;
            }
        }
        // The residual over the scored poses alone, against the terms they determine: a pose not
        // scored holds the centre's score as a placeholder, and its misfit would be the surface's
        // own fall-off counted as noise (26 of every 27 poses when the translation is frozen).
        let mut ss = 0.0;
        let mut determined = [false; 28];
        for ((f, &s), &u) in self.features.iter().zip(all.iter()).zip(used.iter()) {
            if !u {
                continue;
            }
            let pred: f64 = f.iter().zip(coef.iter()).map(|(a, b)| a * b).sum();
            ss += (pred - s).powi(2);
            for (d, &fj) in determined.iter_mut().zip(f.iter()) {
                *d |= fj != 0.0;
            }
        }
        let terms = determined.iter().filter(|&&d| d).count();
        let dof = n_used.saturating_sub(terms).max(1) as f64;
        let sigma = (ss / dof).sqrt().max(1e-6 * center_score.abs().max(1e-3));
        let scale = Vector6::new(
            steps.rot,
            steps.rot,
            steps.rot,
            steps.trans,
            steps.trans,
            steps.trans,
        );
        // Physical Hessian: H_phys = S⁻¹ H S⁻¹.
        let mut hp = h;
        for i in 0..6 {
            for j in 0..6 {
                hp[(i, j)] /= scale[i] * scale[j];
            }
        }
        let neg = -hp;
        let eig = SymmetricEigen::new(neg);
        // Largest standard deviation reported: 10° / 1 m (an unobservable direction).
        let max_std = Vector6::new(0.1745, 0.1745, 0.1745, 1.0, 1.0, 1.0);
        let mut cov = Matrix6::zeros();
        for (i, &lam) in eig.eigenvalues.iter().enumerate() {
            let v = eig.eigenvectors.column(i);
            let cap: f64 = v
                .iter()
                .zip(max_std.iter())
                .map(|(a, m)| (a * m).powi(2))
                .sum();
            let var = if lam > 0.0 {
                (2.0 * sigma / lam).min(cap)
            } else {
                cap
            };
            cov += v * v.transpose() * var;
        }
        cov
    }
}

/// The surface around a pose.
#[derive(Clone, Copy, Debug)]
pub struct Neighbourhood {
    pub center_score: f64,
    /// F_c: share of the 728 neighbours scoring lower than the centre.
    pub fraction_lower: f64,
    /// 6×6 covariance of `[rx, ry, rz, tx, ty, tz]` (rad², m²) from the quadratic fit.
    pub covariance: Matrix6<f64>,
    pub steps: Steps,
}

fn quad_features(o: &[i8; 6]) -> [f64; 28] {
    let x: [f64; 6] = o.map(|v| v as f64);
    let mut f = [0.0; 28];
    f[0] = 1.0;
    f[1..7].copy_from_slice(&x);
    let mut idx = 7;
    for i in 0..6 {
        for j in i..6 {
            f[idx] = x[i] * x[j];
            idx += 1;
        }
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Delta;
    use crate::image_features::ScoreMap;

    /// A 200 × 200 image with a horizontal line at v = 100 (the horizontal cloud's maps) and a vertical
    /// line at u = 100 (the vertical cloud's); LiDAR points on both, at 10 m, in the camera frame.
    fn cross() -> (WindowFrame, Intrinsics) {
        let k = Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 100.0,
            cy: 100.0,
            width: 200,
            height: 200,
        };
        let mut f = WindowFrame::new(200, 200, 256);
        let n = 200 * 200;
        let fill = |m: &mut ScoreMap, d: &dyn Fn(usize) -> f32, g: &dyn Fn(f32) -> f32| {
            (0..n).for_each(|i| m.set(i, g(d(i))))
        };
        let across_h = |i: usize| ((i / 200) as f32 - 100.0).abs();
        let across_v = |i: usize| ((i % 200) as f32 - 100.0).abs();
        let fine = |d: f32| (-d * d / 8.0).exp();
        let coarse = |d: f32| (-d / 12.0).exp();
        use crate::image_features::{HORIZONTAL, VERTICAL};
        fill(&mut f.maps.fine[HORIZONTAL], &across_h, &fine);
        fill(&mut f.maps.fine[VERTICAL], &across_v, &fine);
        fill(&mut f.maps.coarse[HORIZONTAL], &across_h, &coarse);
        fill(&mut f.maps.coarse[VERTICAL], &across_v, &coarse);
        for i in 0..40 {
            let s = (i as f32 - 20.0) * 0.08;
            f.horizontal.push([s, 0.0, 10.0]);
            f.vertical.push([0.0, s, 10.0]);
        }
        (f, k)
    }

    fn unbounded() -> Bounds {
        Bounds {
            reference: Pose::identity(),
            max_rot: 1.0,
            max_trans: 1.0,
            start: Pose::identity(),
            max_update_rot: 1.0,
        }
    }

    #[test]
    fn the_rotation_table_is_the_rotation_neighbours_in_the_full_order() {
        let s = Searcher::new();
        assert_eq!(s.rotation_offsets.len(), 26);
        assert!(s.rotation_offsets.iter().all(|o| o[3..] == [0, 0, 0]));
        // The same relative order as in the 728: first-better picks the same neighbour either way.
        let in_full: Vec<_> = s
            .offsets
            .iter()
            .filter(|o| o[3..] == [0, 0, 0])
            .copied()
            .collect();
        assert_eq!(in_full, s.rotation_offsets);
    }

    #[test]
    fn climbs_back_to_the_lines_from_a_rotated_start() {
        let (f, k) = cross();
        let frames = [&f];
        let start = perturb(
            &Pose::identity(),
            &Delta::new(0.01, -0.008, 0.012, 0.0, 0.0, 0.0),
        );
        let mut s = Searcher::new();
        for trans in [0.0, 0.01] {
            let out = s.climb(
                &frames,
                &k,
                &start,
                Stage::Fine,
                0.65,
                Steps::deg_m(0.2, trans),
                Steps::deg_m(0.025, trans / 4.0),
                200,
                20_000,
                &unbounded(),
            );
            assert!(out.moves > 0 && out.score > out.start_score);
            if trans == 0.0 {
                let d = pose_delta(&out.pose)
                    .fixed_rows::<3>(0)
                    .map(f64::to_degrees);
                assert!(d.amax() < 0.05, "rotation only: ended {d:?} (deg)");
            } else {
                // With every point at one depth, yaw and pitch trade against sideways and vertical
                // translation: what must come back is the alignment, not the pose.
                let best =
                    Searcher::window_score(&frames, &k, &Pose::identity(), Stage::Fine, 0.65);
                assert!(out.score > 0.99 * best, "6-DoF: {} of {best}", out.score);
            }
        }
    }

    /// Climbs, grids and neighbourhoods through the cache give what uncached frames (id 0) give, bit
    /// for bit, on the first pass and on repeats served from the cache; and a frame whose contents
    /// changed under a new id is scored afresh.
    #[test]
    fn cached_scores_are_the_scores() {
        let (plain, k) = cross();
        let mut a = plain.clone();
        a.id = 1;
        let mut b = plain.clone();
        b.vertical.clear();
        for i in 0..40 {
            b.vertical.push([0.05, (i as f32 - 20.0) * 0.07, 9.0]);
        }
        let plain_b = WindowFrame { id: 0, ..b.clone() };
        b.id = 2;
        let start = perturb(
            &Pose::identity(),
            &Delta::new(0.01, -0.008, 0.012, 0.0, 0.0, 0.0),
        );
        let run = |s: &mut Searcher, frames: &[&WindowFrame]| {
            let climb = s.climb(
                frames,
                &k,
                &start,
                Stage::Fine,
                0.65,
                Steps::deg_m(0.2, 0.01),
                Steps::deg_m(0.025, 0.0025),
                200,
                5_000,
                &unbounded(),
            );
            let grid = s.best_rotation_on_grid(
                frames,
                &k,
                &start,
                Stage::Coarse,
                0.65,
                0.004,
                2,
                &unbounded(),
            );
            let nbhd = s.neighbourhood(
                frames,
                &k,
                &start,
                Stage::Fine,
                0.65,
                Steps::deg_m(0.2, 0.01),
            );
            (
                climb.pose.to_homogeneous(),
                climb.score.to_bits(),
                climb.evaluations,
                grid.0.to_homogeneous(),
                grid.1.to_bits(),
                nbhd.center_score.to_bits(),
                nbhd.fraction_lower.to_bits(),
            )
        };
        let uncached = run(&mut Searcher::new(), &[&plain, &plain_b]);
        let mut s = Searcher::new();
        assert_eq!(run(&mut s, &[&a, &b]), uncached);
        assert!(s.cache.iter().any(|c| c.id == 1 && !c.scores.is_empty()));
        assert_eq!(run(&mut s, &[&a, &b]), uncached, "served from the cache");
        // Frame 2's slot refilled with frame 1's contents, under a new id: frame 1's scores, not the
        // cached ones of frame 2.
        let refilled = WindowFrame {
            id: 3,
            ..plain.clone()
        };
        assert_eq!(
            run(&mut s, &[&a, &refilled]),
            run(&mut Searcher::new(), &[&plain, &plain])
        );
    }

    #[test]
    fn f_c_is_high_on_the_lines_and_low_off_them() {
        let (f, k) = cross();
        let frames = [&f];
        let mut s = Searcher::new();
        let steps = Steps::deg_m(0.2, 0.0);
        let on = s.neighbourhood(&frames, &k, &Pose::identity(), Stage::Fine, 0.65, steps);
        let off_pose = perturb(
            &Pose::identity(),
            &Delta::new(0.0, 0.01, 0.0, 0.0, 0.0, 0.0),
        );
        let off = s.neighbourhood(&frames, &k, &off_pose, Stage::Fine, 0.65, steps);
        assert_eq!(on.fraction_lower, 1.0);
        assert!(
            off.fraction_lower < 0.9,
            "F_c 0.57° off: {}",
            off.fraction_lower
        );
    }

    #[test]
    fn a_sharper_score_surface_gives_a_tighter_covariance_whatever_the_unscored_poses_hold() {
        // The detection's neighbourhood scores the 26 rotation neighbours only. A paraboloid plus a
        // fixed ripple there: the fit's residual is the ripple's, whatever the curvature, so four
        // times the curvature must give about a quarter of the variance (not exactly: the ripple
        // bends the fitted curvature a little too). Counting the unscored poses' placeholders as
        // residual made the variance follow the surface's fall-off instead (a ratio near 1).
        let steps = Steps::deg_m(0.2, 1.0);
        let fit = |curvature: f64, placeholder: f64| {
            let mut s = Searcher::new();
            let mut mask = [false; NEIGHBOURS];
            for (i, (o, (score, scored))) in s
                .offsets
                .iter()
                .zip(s.scores.iter_mut().zip(mask.iter_mut()))
                .enumerate()
            {
                if o[3..] == [0, 0, 0] {
                    let r2: f64 = o[..3].iter().map(|&v| f64::from(v).powi(2)).sum();
                    let ripple = 1e-3 * ((i * 7919) % 13) as f64 / 13.0;
                    *score = 1.0 - 0.5 * curvature * r2 + ripple;
                    *scored = true;
                } else {
                    *score = placeholder;
                }
            }
            s.fit(1.0, steps, &mask)
        };
        let (wide, sharp, other_placeholder) = (fit(0.01, 1.0), fit(0.04, 1.0), fit(0.01, 0.3));
        for i in 0..3 {
            let ratio = wide[(i, i)] / sharp[(i, i)];
            assert!(
                (3.5..4.5).contains(&ratio),
                "axis {i}: variance ratio {ratio}"
            );
            assert!(
                (wide[(i, i)] - other_placeholder[(i, i)]).abs() <= 1e-9 * wide[(i, i)],
                "axis {i}: {} against {}",
                wide[(i, i)],
                other_placeholder[(i, i)]
            );
            assert!(wide[(i, i)].sqrt() < 1f64.to_radians());
        }
    }
}
