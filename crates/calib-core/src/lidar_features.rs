//! LiDAR side: range image → horizontal and vertical line points from depth discontinuities →
//! filter 1 (isolated points) → filter 2 (clusters, short lines).
//!
//! "Horizontal" line points lie on horizontal image lines: the depth jumps *across rings* (the top of
//! a car, the lower edge of a balcony). "Vertical" line points jump *along a ring* (poles, trunks,
//! building corners). They are kept in separate clouds so the score can weight them (α).

use crate::beams::Beams;
use crate::geometry::{Intrinsics, Pose, Projection};

/// A borrowed LiDAR scan in scan order, points `[x, y, z, intensity]` in the LiDAR frame (metres).
#[derive(Clone, Copy, Debug)]
pub struct ScanView<'a> {
    pub points: &'a [[f32; 4]],
    /// When each point was measured (seconds, any origin: only differences count), one per point,
    /// as drivers record it (Ouster `t`, Velodyne `time`, Hesai `timestamp`). With them the de-skew
    /// needs no sweep model ([`LidarFeatures::extract`]).
    pub times: Option<&'a [f32]>,
}

impl<'a> ScanView<'a> {
    /// A scan without per-point times: the de-skew models the sweep.
    pub fn new(points: &'a [[f32; 4]]) -> Self {
        ScanView {
            points,
            times: None,
        }
    }
}

/// How each point's ring (range-image row) is found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RingMode {
    /// From the scan order: a new ring starts where the azimuth wraps (KITTI, most spinning LiDAR
    /// drivers); the ring count follows from the data. When the order is not ring-major, the beams
    /// of the elevation histogram ([`crate::beams`]), else [`RingMode::Grid`].
    ScanOrder,
    /// Rows and columns at the angular spacing the points themselves have, measured once with a
    /// k-d tree ([`crate::spacing`]): for a cloud with neither scan order nor beams. Also where
    /// `ScanOrder` ends when the cloud has neither.
    Grid,
    /// Bin the elevation angle into `rings` equal rows between `min_deg` and `max_deg`.
    Elevation {
        rings: u32,
        min_deg: f32,
        max_deg: f32,
    },
}

/// Which way a spinning sensor's head turns over time, seen from above (z up).
///
/// A property of the sensor, not of the order its driver stores points in: KITTI's files list each
/// ring in ascending azimuth (counter-clockwise), while its HDL-64E sweeps clockwise (KISS-ICP's
/// KITTI loader times points the same way). Measured on the shared KITTI drive: de-skewing with the
/// sweep taken from the file order moved the vertical line points' best yaw from −0.15° (no de-skew)
/// to −0.25° off the calibration; with the clockwise sweep it is −0.10° (`yaw` of the vertical
/// points, all 36 frames).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sweep {
    Clockwise,
    CounterClockwise,
}

/// Tunables of the LiDAR side.
#[derive(Clone, Debug)]
pub struct LidarConfig {
    pub ring_mode: RingMode,
    pub min_range_m: f32,
    pub max_range_m: f32,
    /// Along a ring, a neighbour farther by more than this share of the range makes a vertical line
    /// point (the public code's 1/12).
    pub vertical_jump_rel: f32,
    /// Across rings, the same for horizontal line points (1.5× stricter, as in the public code).
    pub horizontal_jump_rel: f32,
    /// …and in any case by at least this much (metres): vegetation and wire mesh jump by less.
    pub min_jump_m: f32,
    /// Filter 1: a candidate survives when one of its neighbours on the adjacent rings is closer than
    /// `max(neighbour_min_m, neighbour_rel · range)` in 3D.
    pub neighbour_rel: f32,
    pub neighbour_min_m: f32,
    /// Filter 2: clusters with fewer points are dropped.
    pub min_cluster_points: usize,
    /// Filter 2: clusters whose projection spans fewer pixels are dropped (the paper's 8 px).
    pub min_line_px: f32,
    /// Sweep rate (Hz), direction, and the azimuth (radians, LiDAR frame) the sensor faces when the
    /// camera fires; used to undo the motion distortion of the sweep. KITTI: 10 Hz, clockwise,
    /// triggered facing forward.
    pub rate_hz: f64,
    pub sweep: Sweep,
    pub trigger_azimuth: f32,
    pub deskew: bool,
    /// The moment the image shows, after the sensor faced `trigger_azimuth` (seconds): the sweep is
    /// de-skewed to it. 0 for a camera that exposes at the trigger (the synthetic street).
    pub image_delay_s: f64,
    /// `image_delay_s` is the rig's, not a default: set by a KITTI folder, the synthetic street, or
    /// a configured `image_delay_s`. When it is not, a translation along the direction of travel
    /// cannot be told from a time offset, and the translation estimate holds it.
    pub image_delay_known: bool,
    /// Score weight of a line point is `sqrt(jump / full_weight_jump_m)`, capped at 1; 0 weighs all
    /// points alike (the default: measured on the shared KITTI drive and the synthetic street, 4 m
    /// gave no gain and 10 m made both worse).
    pub full_weight_jump_m: f32,
    /// Filter 2: a vertical line must cover at least this much elevation (degrees; 4 rings of an
    /// HDL-64, 2 rings of a 16-ring sensor at the least); a horizontal one at most
    /// `max_horizontal_rings` rings (a line, not a blob).
    pub min_vertical_span_deg: f32,
    pub max_horizontal_rings: usize,
    /// Filter 2: the spread of a cluster's projection across its own main direction (pixels, the
    /// standard deviation): a line is thin, the jumps scattered over a wire-mesh fence or through a
    /// car's windows form blobs. 0 turns the test off.
    pub max_line_width_px: f32,
    /// Candidates must project at least this far inside the image (pixels, may be negative to keep
    /// points just outside).
    pub image_margin_px: f32,
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            ring_mode: RingMode::ScanOrder,
            min_range_m: 2.0,
            max_range_m: 80.0,
            vertical_jump_rel: 1.0 / 12.0,
            horizontal_jump_rel: 1.5 / 12.0,
            min_jump_m: 0.0,
            neighbour_rel: 0.03,
            neighbour_min_m: 0.1,
            min_cluster_points: 3,
            min_line_px: 8.0,
            rate_hz: 10.0,
            sweep: Sweep::Clockwise,
            trigger_azimuth: 0.0,
            deskew: true,
            image_delay_s: 0.0,
            image_delay_known: false,
            full_weight_jump_m: 0.0,
            min_vertical_span_deg: 1.3,
            max_horizontal_rings: 2,
            max_line_width_px: 3.0,
            image_margin_px: -40.0,
        }
    }
}

/// Structure-of-arrays point set, f32, fixed capacity.
#[derive(Clone, Debug)]
pub struct PointsSoA {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    /// Per-point weight in the score (line points: the strength of their depth jump).
    pub w: Vec<f32>,
    /// The LiDAR line (cluster) each point belongs to; a line's points are stored together, so the
    /// ids never decrease. The points of one line move together under a wrong extrinsic, so a
    /// standard error counts lines, not points ([`crate::score::WindowFrame::paired_gain`]).
    pub line: Vec<u32>,
    /// Σ w, the score's normaliser.
    pub wsum: f32,
    /// One past the largest line id stored.
    pub lines: u32,
}

impl PointsSoA {
    pub fn with_capacity(n: usize) -> Self {
        PointsSoA {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            w: Vec::with_capacity(n),
            line: Vec::with_capacity(n),
            wsum: 0.0,
            lines: 0,
        }
    }
    pub fn len(&self) -> usize {
        self.x.len()
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    pub fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.z.clear();
        self.w.clear();
        self.line.clear();
        self.wsum = 0.0;
        self.lines = 0;
    }
    /// Push with weight 1 unless full, as a line of its own; returns whether it was stored.
    #[inline]
    pub fn push(&mut self, p: [f32; 3]) -> bool {
        self.push_weighted(p, 1.0)
    }
    /// Push unless full, as a line of its own; returns whether it was stored.
    #[inline]
    pub fn push_weighted(&mut self, p: [f32; 3], w: f32) -> bool {
        self.push_on_line(p, w, self.lines)
    }
    /// Push unless full, on line `line` (not below the last point's); returns whether it was stored.
    #[inline]
    pub fn push_on_line(&mut self, p: [f32; 3], w: f32, line: u32) -> bool {
        if self.x.len() == self.x.capacity() {
            return false;
        }
        debug_assert!(self.line.last().is_none_or(|&l| l <= line));
        self.x.push(p[0]);
        self.y.push(p[1]);
        self.z.push(p[2]);
        self.w.push(w);
        self.line.push(line);
        self.wsum += w;
        self.lines = self.lines.max(line + 1);
        true
    }
    pub fn get(&self, i: usize) -> [f32; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }
    /// Append `other` transformed by `t`, as far as capacity allows; its lines stay apart from
    /// those already stored.
    pub fn extend_transformed(&mut self, other: &PointsSoA, t: &Pose) {
        let m = t.to_homogeneous().cast::<f32>();
        let first = self.lines;
        for i in 0..other.len() {
            let (x, y, z) = (other.x[i], other.y[i], other.z[i]);
            let p = [
                m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)] * z + m[(0, 3)],
                m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)] * z + m[(1, 3)],
                m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)] * z + m[(2, 3)],
            ];
            if !self.push_on_line(p, other.w[i], first + other.line[i]) {
                return;
            }
        }
    }
}

/// Horizontal and vertical line points of one scan (or a merged local map), LiDAR frame.
#[derive(Clone, Debug)]
pub struct LineCloud {
    pub horizontal: PointsSoA,
    pub vertical: PointsSoA,
    /// One per point of `horizontal` / `vertical` when the scan had per-point times, else empty:
    /// when it was measured, seconds after the sensor faced the image's centre columns.
    pub horizontal_dt: Vec<f32>,
    pub vertical_dt: Vec<f32>,
}

impl LineCloud {
    pub fn with_capacity(n: usize) -> Self {
        LineCloud {
            horizontal: PointsSoA::with_capacity(n),
            vertical: PointsSoA::with_capacity(n),
            horizontal_dt: Vec::with_capacity(n),
            vertical_dt: Vec::with_capacity(n),
        }
    }
    pub fn clear(&mut self) {
        self.horizontal.clear();
        self.vertical.clear();
        self.horizontal_dt.clear();
        self.vertical_dt.clear();
    }
    pub fn len(&self) -> usize {
        self.horizontal.len() + self.vertical.len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Counts from one extraction, for logs and the "why no update" state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LidarStats {
    pub points_in: usize,
    pub points_invalid: usize,
    pub rings: usize,
    pub columns: usize,
    pub in_view: usize,
    pub candidates_h: usize,
    pub candidates_v: usize,
    pub after_filter1: usize,
    pub kept_h: usize,
    pub kept_v: usize,
}

/// Why a scan was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum ScanError {
    /// No finite point at all.
    Empty,
    /// Point `index` has a non-finite coordinate.
    NonFinite { index: usize },
    /// The per-point times are not one per point, or one is not finite.
    Times { times: usize, points: usize },
}

impl std::fmt::Display for ScanError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ScanError::Empty => write!(f, "scan has no points"),
            ScanError::NonFinite { index } => {
                write!(f, "point {index} has a non-finite coordinate")
            }
            ScanError::Times { times, points } => write!(
                f,
                "{times} per-point times for {points} points (one finite time a point expected)"
            ),
        }
    }
}

impl std::error::Error for ScanError {}

const NONE: u32 = u32::MAX;
const MAX_RINGS: usize = 256;
const MAX_COLS: usize = 4096;

/// Levinson & Thrun's edge strength, `sqrt(jump)`, relative to a jump of `full` metres and capped at 1:
/// a trunk in front of a house 20 m behind is a sharper, surer image edge than a bush 40 cm in front
/// of another.
fn jump_weight(jump: f32, full: f32) -> f32 {
    if full <= 0.0 {
        return 1.0;
    }
    (jump.max(0.0) / full).sqrt().clamp(0.2, 1.0)
}

/// The point at the foreground range half-way (in direction) between a foreground return and the
/// background return across its jump.
fn edge_point(fg: [f32; 4], bg: [f32; 4]) -> [f32; 3] {
    let rf = (fg[0] * fg[0] + fg[1] * fg[1] + fg[2] * fg[2]).sqrt();
    let rb = (bg[0] * bg[0] + bg[1] * bg[1] + bg[2] * bg[2]).sqrt();
    if rf <= 0.0 || rb <= 0.0 {
        return [fg[0], fg[1], fg[2]];
    }
    let mid = [
        fg[0] / rf + bg[0] / rb,
        fg[1] / rf + bg[1] / rb,
        fg[2] / rf + bg[2] / rb,
    ];
    let n = (mid[0] * mid[0] + mid[1] * mid[1] + mid[2] * mid[2]).sqrt();
    [mid[0] / n * rf, mid[1] / n * rf, mid[2] / n * rf]
}

/// The LiDAR feature stage; all buffers sized in [`LidarFeatures::new`].
pub struct LidarFeatures {
    cfg: LidarConfig,
    max_points: usize,
    ring_of: Vec<u16>,
    ring_elev_sum: Vec<f64>,
    /// Each point's elevation (radians), for the ring test.
    elev: Vec<f32>,
    ring_count: Vec<u32>,
    ring_rank: Vec<u16>,
    cell: Vec<u32>,
    range: Vec<f32>,
    kind: Vec<u8>,
    label: Vec<u32>,
    /// Per candidate cell: the background point across its jump (for the edge-position correction).
    background: Vec<u32>,
    stack: Vec<u32>,
    members: Vec<u32>,
    /// Mean elevation step between adjacent rows (radians).
    ring_spacing: f32,
    /// The direction elevations are measured from: the spin axis of a scan in ring order
    /// ([`Self::spin_axis`]), else the frame's z.
    axis: [f32; 3],
    /// Per ring: the sum of its points' unit directions, for the spin axis.
    ring_dir_sum: Vec<[f64; 3]>,
    /// The rings of clouds in no scan order.
    beams: Beams,
    /// The angular grid of clouds with neither scan order nor beams, once measured.
    grid: Option<crate::spacing::AngularGrid>,
    /// The times of a timed scan's points in the image's centre columns (see `extract`).
    centre_times: Vec<f32>,
}

/// Candidate kinds by the side their background lies on: the ring above / below (horizontal line
/// points), the column to the left / right in scan order (vertical line points).
const H_UP: u8 = 1;
const H_DOWN: u8 = 2;
const V_LEFT: u8 = 4;
const V_RIGHT: u8 = 8;
const KIND_H: u8 = H_UP | H_DOWN;
const KIND_V: u8 = V_LEFT | V_RIGHT;

impl LidarFeatures {
    /// `max_points`: the largest scan expected; larger scans are truncated (and counted).
    pub fn new(cfg: LidarConfig, max_points: usize) -> Self {
        let cells = MAX_RINGS * MAX_COLS;
        LidarFeatures {
            cfg,
            max_points,
            ring_of: vec![0; max_points],
            ring_elev_sum: vec![0.0; MAX_RINGS],
            elev: vec![0.0; max_points],
            ring_count: vec![0; MAX_RINGS],
            ring_rank: vec![0; MAX_RINGS],
            cell: vec![NONE; cells],
            range: vec![0.0; cells],
            kind: vec![0; cells],
            label: vec![NONE; cells],
            background: vec![NONE; cells],
            stack: Vec::with_capacity(cells),
            members: Vec::with_capacity(cells),
            ring_spacing: 0.007,
            axis: [0.0, 0.0, 1.0],
            ring_dir_sum: vec![[0.0; 3]; MAX_RINGS],
            beams: Beams::new(),
            grid: None,
            centre_times: Vec::with_capacity(max_points),
        }
    }

    pub fn config(&self) -> &LidarConfig {
        &self.cfg
    }

    /// The time offset the sweeps are de-skewed to from the next scan on (see `image_delay_s`).
    pub fn set_image_delay(&mut self, s: f64) {
        self.cfg.image_delay_s = s;
    }

    /// Undo the sweep's motion distortion on extracted line points: a point at azimuth `θ` was measured
    /// `δt = ∓wrap(θ − trigger) / (2π · rate)` (− for a clockwise sweep) after the moment the camera fired (the sensor faced
    /// `trigger_azimuth`), while the sensor moved by `motion` per `period_s`. At 10 m/s the uncorrected
    /// shift reaches 0.4° at the image border for points 10 m away, and it is the same sign on both
    /// sides: it looks like a yaw error. `motion` maps points of this scan into the previous scan's frame.
    /// A cloud with per-point times ([`LineCloud::horizontal_dt`]) takes `δt` from them instead: no
    /// sweep model, so any direction, rate or scan pattern.
    pub fn deskew(
        &self,
        out: &mut LineCloud,
        motion: &Pose,
        period_s: f64,
        rate_hz: f64,
        trigger_azimuth: f32,
    ) {
        let v = motion.translation.vector / period_s;
        let w = motion.rotation.scaled_axis() / period_s;
        if v.norm() < 1e-6 && w.norm() < 1e-9 {
            return;
        }
        let omega = std::f64::consts::TAU * rate_hz;
        for (cloud, timed) in [
            (&mut out.horizontal, &out.horizontal_dt),
            (&mut out.vertical, &out.vertical_dt),
        ] {
            let timed = (timed.len() == cloud.len()).then_some(timed);
            for i in 0..cloud.len() {
                let (x, y, z) = (cloud.x[i] as f64, cloud.y[i] as f64, cloud.z[i] as f64);
                let measured = match timed {
                    Some(dt) => dt[i] as f64,
                    None => {
                        let mut d = y.atan2(x) - trigger_azimuth as f64;
                        d = (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                            - std::f64::consts::PI;
                        match self.cfg.sweep {
                            Sweep::Clockwise => -d / omega,
                            Sweep::CounterClockwise => d / omega,
                        }
                    }
                };
                let dt = measured - self.cfg.image_delay_s;
                // The pose at time dt relative to the trigger: exp(dt·ξ) with ξ the velocity twist.
                let rot = nalgebra::UnitQuaternion::from_scaled_axis(w * dt);
                let p = rot * nalgebra::Vector3::new(x, y, z) + v * dt;
                cloud.x[i] = p.x as f32;
                cloud.y[i] = p.y as f32;
                cloud.z[i] = p.z as f32;
            }
        }
    }

    /// Check a scan: every coordinate finite, at least one point, a finite time a point if any.
    pub fn validate(scan: &ScanView<'_>) -> Result<(), ScanError> {
        if scan.points.is_empty() {
            return Err(ScanError::Empty);
        }
        if let Some(t) = scan.times
            && (t.len() != scan.points.len() || t.iter().any(|t| !t.is_finite()))
        {
            return Err(ScanError::Times {
                times: t.len(),
                points: scan.points.len(),
            });
        }
        for (i, p) in scan.points.iter().enumerate() {
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                return Err(ScanError::NonFinite { index: i });
            }
        }
        Ok(())
    }

    /// Extract line points of `scan` that project into the camera under `t_cam_lidar`, into `out`.
    /// With per-point times, each line point keeps its time after the median time of the points in
    /// the image's centre tenth of columns: when a spinning LiDAR faced the camera (a band of ±4°,
    /// ±1.1 ms of a 10 Hz sweep, in an 80° view), the middle of a solid-state LiDAR's pattern.
    pub fn extract(
        &mut self,
        scan: &ScanView<'_>,
        k: &Intrinsics,
        t_cam_lidar: &Pose,
        out: &mut LineCloud,
    ) -> LidarStats {
        out.clear();
        let pts = &scan.points[..scan.points.len().min(self.max_points)];
        let mut stats = LidarStats {
            points_in: scan.points.len(),
            ..Default::default()
        };
        let (rings, cols) = self.assign_rings(pts);
        stats.rings = rings;
        stats.columns = cols;
        if rings < 2 || cols < 8 {
            return stats;
        }
        let proj = Projection::new(k, t_cam_lidar);
        let m = &proj.m;
        let margin = self.cfg.image_margin_px;
        let (wf, hf) = (k.width as f32, k.height as f32);
        let ncells = rings * cols;
        self.cell[..ncells].fill(NONE);
        self.kind[..ncells].fill(0);
        self.label[..ncells].fill(NONE);
        let two_pi = std::f32::consts::TAU;
        let times = scan.times.filter(|t| t.len() >= pts.len());
        self.centre_times.clear();
        let centre_half = 0.05 * wf;
        for (i, p) in pts.iter().enumerate() {
            let (x, y, z) = (p[0], p[1], p[2]);
            if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                stats.points_invalid += 1;
                continue;
            }
            let r = (x * x + y * y + z * z).sqrt();
            if r < self.cfg.min_range_m || r > self.cfg.max_range_m {
                continue;
            }
            // Only the camera's view: a point whose projection is far outside the image never scores.
            let w = m[8] * x + m[9] * y + m[10] * z + m[11];
            if w < 0.5 {
                continue;
            }
            let u = (m[0] * x + m[1] * y + m[2] * z + m[3]) / w;
            let v = (m[4] * x + m[5] * y + m[6] * z + m[7]) / w;
            if u < margin || v < margin || u > wf - 1.0 - margin || v > hf - 1.0 - margin {
                continue;
            }
            stats.in_view += 1;
            if let Some(t) = times
                && (u - k.cx as f32).abs() <= centre_half
            {
                self.centre_times.push(t[i]);
            }
            let row = self.ring_rank[self.ring_of[i] as usize] as usize;
            let az = y.atan2(x);
            let col =
                ((((az + std::f32::consts::PI) / two_pi) * cols as f32) as usize).min(cols - 1);
            let c = row * cols + col;
            if self.cell[c] == NONE || r < self.range[c] {
                self.cell[c] = i as u32;
                self.range[c] = r;
            }
        }
        self.detect_candidates(rings, cols, &mut stats);
        self.filter_isolated(pts, rings, cols, &mut stats);
        let timing = times.and_then(|t| Some((t, self.centre_time()?)));
        self.cluster_and_emit(pts, timing, rings, cols, &proj, out, &mut stats);
        stats
    }

    /// The median of `centre_times` (`None`: no point in the centre columns).
    fn centre_time(&mut self) -> Option<f32> {
        let n = self.centre_times.len();
        if n == 0 {
            return None;
        }
        let (_, &mut mid, _) = self
            .centre_times
            .select_nth_unstable_by(n / 2, f32::total_cmp);
        Some(mid)
    }

    /// Rings from the scan order (or elevation); fills `ring_of` and `ring_rank` (row of each ring,
    /// rows sorted from the highest elevation down). Returns `(rings, columns)`.
    fn assign_rings(&mut self, pts: &[[f32; 4]]) -> (usize, usize) {
        let n = pts.len();
        if n < 16 {
            return (0, 0);
        }
        let mut rings = 0;
        if self.cfg.ring_mode == RingMode::ScanOrder {
            rings = self.rings_from_order(pts);
            // Wraps of the azimuth make rings only in a ring-major scan: a shuffled or merged cloud
            // wraps too, into "rings" that span the whole field of view.
            if rings >= 2 {
                self.axis = self.spin_axis(pts, rings);
                self.ring_means(pts, rings);
                if !self.rings_are_ring_major(pts, rings) {
                    rings = 0;
                }
            }
        }
        let mut stats_current = rings >= 2;
        if rings < 2 {
            self.axis = [0.0, 0.0, 1.0];
        }
        if rings < 2 && self.cfg.ring_mode == RingMode::ScanOrder {
            let near = self.cfg.min_range_m * 1.5;
            rings = self
                .beams
                .assign(pts, near, MAX_RINGS, &mut self.ring_of[..pts.len()]);
        }
        if rings < 2 {
            let (count, lo, hi) = match self.cfg.ring_mode {
                RingMode::Elevation {
                    rings,
                    min_deg,
                    max_deg,
                } => (rings as usize, min_deg, max_deg),
                RingMode::ScanOrder | RingMode::Grid => {
                    // A sensor property: measured on the first cloud that needs it.
                    if self.grid.is_none() {
                        self.grid = crate::spacing::measure(pts, self.cfg.min_range_m * 1.5);
                    }
                    let Some(g) = self.grid else {
                        return (0, 0);
                    };
                    let rows = ((g.max_elev - g.min_elev) / g.row_step).round() as usize + 1;
                    (rows, g.min_elev.to_degrees(), g.max_elev.to_degrees())
                }
            };
            rings = self.rings_from_elevation(pts, count, lo, hi);
            stats_current = false;
        }
        if !stats_current {
            self.ring_means(pts, rings);
        }
        let mut order = [0u16; MAX_RINGS];
        for (i, o) in order.iter_mut().enumerate().take(rings) {
            *o = i as u16;
        }
        let mean = |r: usize, s: &Self| {
            if s.ring_count[r] == 0 {
                f64::NEG_INFINITY
            } else {
                s.ring_elev_sum[r] / s.ring_count[r] as f64
            }
        };
        order[..rings]
            .sort_unstable_by(|&a, &b| mean(b as usize, self).total_cmp(&mean(a as usize, self)));
        for (row, &ring) in order[..rings].iter().enumerate() {
            self.ring_rank[ring as usize] = row as u16;
        }
        let (top, bottom) = (
            mean(order[0] as usize, self),
            mean(order[rings - 1] as usize, self),
        );
        if top.is_finite() && bottom.is_finite() && rings > 1 {
            self.ring_spacing = ((top - bottom) / (rings - 1) as f64).max(1e-4) as f32;
        }
        // One column per point of the median ring: the sensor's own azimuth resolution.
        let mut per_ring = [0u32; MAX_RINGS];
        per_ring[..rings].copy_from_slice(&self.ring_count[..rings]);
        per_ring[..rings].sort_unstable();
        let median = per_ring[rings / 2] as usize;
        let cols = median.clamp(64, MAX_COLS);
        let cols = if cols * rings > MAX_RINGS * MAX_COLS {
            MAX_RINGS * MAX_COLS / rings
        } else {
            cols
        };
        (rings, cols)
    }

    /// The spin axis of a scan in ring order, turned to the frame's z side: each ring's directions
    /// lie on a cone about it, so about their ring's mean they span the plane across it, and the
    /// axis is the direction their scatter leaves out. A mount that tilts the sensor tilts its rings
    /// in the frame: measured about z, a ring seen over part of its turn (the scan's first and last
    /// ring, one beam split at the wrap) takes the tilt's sine into its mean elevation, and on KITTI
    /// with the cloud turned 1.5° about the camera's axis that moved it three rows, into other beams'
    /// rows. Without a clear axis (fewer than two rings with points, or a scatter that leaves out
    /// no one direction), z.
    fn spin_axis(&mut self, pts: &[[f32; 4]], rings: usize) -> [f32; 3] {
        let z = [0.0, 0.0, 1.0];
        let unit = |p: &[f32; 4]| {
            let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            (n > 0.0 && n.is_finite())
                .then(|| [(p[0] / n) as f64, (p[1] / n) as f64, (p[2] / n) as f64])
        };
        // Every 8th point: 15,000 directions of a KITTI scan fix the axis to far below a
        // ring step, at an eighth of the cost of all of them.
        const EVERY: usize = 8;
        self.ring_dir_sum[..rings].fill([0.0; 3]);
        self.ring_count[..rings].fill(0);
        for (i, p) in pts.iter().enumerate().step_by(EVERY) {
            if let Some(u) = unit(p) {
                let r = self.ring_of[i] as usize;
                let s = &mut self.ring_dir_sum[r];
                (s[0], s[1], s[2]) = (s[0] + u[0], s[1] + u[1], s[2] + u[2]);
                self.ring_count[r] += 1;
            }
        }
        let mut scatter = nalgebra::Matrix3::<f64>::zeros();
        for (i, p) in pts.iter().enumerate().step_by(EVERY) {
            let r = self.ring_of[i] as usize;
            if let Some(u) = unit(p) {
                let c = self.ring_count[r] as f64;
                let m = self.ring_dir_sum[r];
                let d = nalgebra::Vector3::new(u[0] - m[0] / c, u[1] - m[1] / c, u[2] - m[2] / c);
                scatter += d * d.transpose();
            }
        }
        let eig = nalgebra::SymmetricEigen::new(scatter);
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let (least, next) = (eig.eigenvalues[idx[0]], eig.eigenvalues[idx[1]]);
        if !(least.is_finite() && next > 10.0 * least.max(0.0)) {
            return z;
        }
        let a = eig.eigenvectors.column(idx[0]);
        let sign = if a[2] < 0.0 { -1.0 } else { 1.0 };
        [
            (sign * a[0]) as f32,
            (sign * a[1]) as f32,
            (sign * a[2]) as f32,
        ]
    }

    /// Each point's elevation about [`Self::axis`] (into `elev`) and each ring's mean (into
    /// `ring_elev_sum` / `ring_count`).
    fn ring_means(&mut self, pts: &[[f32; 4]], rings: usize) {
        self.ring_elev_sum[..rings].fill(0.0);
        self.ring_count[..rings].fill(0);
        let a = self.axis;
        for (i, p) in pts.iter().enumerate() {
            let along = a[0] * p[0] + a[1] * p[1] + a[2] * p[2];
            let n2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
            let e = along.atan2((n2 - along * along).max(0.0).sqrt());
            self.elev[i] = e;
            if e.is_finite() {
                let r = self.ring_of[i] as usize;
                self.ring_elev_sum[r] += e as f64;
                self.ring_count[r] += 1;
            }
        }
    }

    /// Whether rings cut from the order (after [`Self::ring_means`]) are rings: most points lie
    /// within half a ring step of the elevation of the point before them on the same ring. Along a
    /// ring of a spinning sensor the elevation changes slowly (by the beam's offset from the origin,
    /// or a tilted frame's sine over the azimuth), while a "ring" cut from a cloud in no scan order
    /// jumps across the field of view from point to point.
    fn rings_are_ring_major(&self, pts: &[[f32; 4]], rings: usize) -> bool {
        let (mut lo, mut hi, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0usize);
        for r in 0..rings {
            if self.ring_count[r] > 0 {
                let mean = self.ring_elev_sum[r] / self.ring_count[r] as f64;
                (lo, hi, n) = (lo.min(mean), hi.max(mean), n + 1);
            }
        }
        if n < 2 {
            return false;
        }
        let half_step = (0.5 * (hi - lo) / (n - 1) as f64) as f32;
        let (mut pairs, mut smooth) = (0usize, 0usize);
        for i in 1..pts.len() {
            let (a, b) = (self.elev[i - 1], self.elev[i]);
            if self.ring_of[i] == self.ring_of[i - 1] && a.is_finite() && b.is_finite() {
                pairs += 1;
                smooth += usize::from((a - b).abs() < half_step);
            }
        }
        2 * smooth > pairs
    }

    fn rings_from_order(&mut self, pts: &[[f32; 4]]) -> usize {
        // Direction of rotation: the sign most small azimuth steps share.
        let mut votes = 0i64;
        let mut prev = f32::NAN;
        for p in pts.iter().take(4000) {
            let az = p[1].atan2(p[0]);
            let d = az - prev;
            if d.abs() < 0.1 {
                votes += if d > 0.0 { 1 } else { -1 };
            }
            prev = az;
        }
        let dir = if votes >= 0 { 1.0f32 } else { -1.0 };
        let mut ring = 0usize;
        // The last point with a finite azimuth (x and y not NaN).
        let mut prev: Option<(f32, f32)> = None;
        for (i, p) in pts.iter().enumerate() {
            let (x, y) = (p[0], p[1]);
            if let Some((px, py)) = prev {
                // A new ring is the azimuth stepping back by more than π against the sweep: with
                // both azimuths in [−π, π], only from above zero to below it (turning the other
                // way, from below to above), so y changing sign (or touching zero) is necessary.
                // Only there are the two azimuths computed: the same test on the same values,
                // without an arctangent for every point of the scan (a quarter of the line-point
                // extraction's instructions under callgrind).
                let crosses = if dir > 0.0 {
                    py >= 0.0 && y <= 0.0
                } else {
                    py <= 0.0 && y >= 0.0
                };
                if crosses && (y.atan2(x) - py.atan2(px)) * dir < -std::f32::consts::PI {
                    ring += 1;
                    if ring >= MAX_RINGS {
                        return 0;
                    }
                }
            }
            if !(x.is_nan() || y.is_nan()) {
                prev = Some((x, y));
            }
            self.ring_of[i] = ring as u16;
        }
        let rings = ring + 1;
        // A ring-major scan has a few hundred points per ring at least; anything else is not one.
        if rings < 4 || pts.len() / rings < 100 {
            return 0;
        }
        rings
    }

    fn rings_from_elevation(
        &mut self,
        pts: &[[f32; 4]],
        rings: usize,
        lo_deg: f32,
        hi_deg: f32,
    ) -> usize {
        let rings = rings.clamp(2, MAX_RINGS);
        let (lo, hi) = (lo_deg.to_radians(), hi_deg.to_radians());
        let span = (hi - lo).max(1e-3);
        for (i, p) in pts.iter().enumerate() {
            let e = p[2].atan2((p[0] * p[0] + p[1] * p[1]).sqrt());
            let r = (((e - lo) / span) * (rings as f32 - 1.0)).round();
            self.ring_of[i] = if r.is_finite() {
                r.clamp(0.0, rings as f32 - 1.0) as u16
            } else {
                0
            };
        }
        rings
    }

    /// Nearest valid cell along the ring within two columns, on one side.
    #[inline]
    fn ring_neighbour(&self, row: usize, col: usize, cols: usize, step: isize) -> Option<usize> {
        for k in 1..=2isize {
            let c = col as isize + step * k;
            if c < 0 || c >= cols as isize {
                return None;
            }
            let idx = row * cols + c as usize;
            if self.cell[idx] != NONE {
                return Some(idx);
            }
        }
        None
    }

    /// The closest (in range) valid cell on an adjacent ring within one column: a jump is only real
    /// when every nearby cell is far.
    #[inline]
    fn cross_neighbour(
        &self,
        row: usize,
        col: usize,
        rings: usize,
        cols: usize,
        step: isize,
    ) -> Option<usize> {
        let r = row as isize + step;
        if r < 0 || r >= rings as isize {
            return None;
        }
        let base = r as usize * cols;
        let mut best: Option<usize> = None;
        for dc in [0isize, -1, 1] {
            let c = col as isize + dc;
            if c < 0 || c >= cols as isize {
                continue;
            }
            let idx = base + c as usize;
            if self.cell[idx] != NONE && best.is_none_or(|b| self.range[idx] < self.range[b]) {
                best = Some(idx);
            }
        }
        best
    }

    fn detect_candidates(&mut self, rings: usize, cols: usize, stats: &mut LidarStats) {
        let (tv, th) = (self.cfg.vertical_jump_rel, self.cfg.horizontal_jump_rel);
        for row in 0..rings {
            for col in 0..cols {
                let idx = row * cols + col;
                if self.cell[idx] == NONE {
                    continue;
                }
                let r = self.range[idx];
                let min_jump = self.cfg.min_jump_m;
                let far = |n: Option<usize>, rel: f32| {
                    n.filter(|&n| self.range[n] - r > (r * rel).max(min_jump))
                };
                let sides = [
                    (far(self.ring_neighbour(row, col, cols, -1), tv), V_LEFT),
                    (far(self.ring_neighbour(row, col, cols, 1), tv), V_RIGHT),
                    (
                        far(self.cross_neighbour(row, col, rings, cols, -1), th),
                        H_UP,
                    ),
                    (
                        far(self.cross_neighbour(row, col, rings, cols, 1), th),
                        H_DOWN,
                    ),
                ];
                let mut kind = 0u8;
                let mut bg = NONE;
                let mut sides_found = 0;
                for (n, bit) in sides {
                    if let Some(n) = n {
                        kind |= bit;
                        bg = self.cell[n];
                        sides_found += 1;
                    }
                }
                // Background on several sides (a one-cell object, a corner): no single side to shift
                // towards.
                if sides_found != 1 {
                    bg = NONE;
                }
                if kind & KIND_H != 0 {
                    stats.candidates_h += 1;
                }
                if kind & KIND_V != 0 {
                    stats.candidates_v += 1;
                }
                self.kind[idx] = kind;
                self.background[idx] = bg;
            }
        }
    }

    /// Filter 1: drop a candidate when every point on the rings above and below it (the 8-neighbourhood
    /// less the two cells of its own ring, which always include the far side of its own jump) is
    /// farther than the threshold. Ground points at a cross-ring jump and lone returns fall here.
    fn filter_isolated(
        &mut self,
        pts: &[[f32; 4]],
        rings: usize,
        cols: usize,
        stats: &mut LidarStats,
    ) {
        for row in 0..rings {
            for col in 0..cols {
                let idx = row * cols + col;
                if self.kind[idx] == 0 {
                    continue;
                }
                let p = pts[self.cell[idx] as usize];
                let r = self.range[idx];
                // Adjacent rings are `r · spacing` apart on a surface facing the sensor: a sparse
                // 16-ring sensor needs a looser threshold than a 64-ring one.
                let thr = self
                    .cfg
                    .neighbour_min_m
                    .max(self.cfg.neighbour_rel * r)
                    .max(2.5 * r * self.ring_spacing);
                let thr2 = thr * thr;
                let mut near = false;
                'outer: for dr in [-1isize, 1] {
                    let rr = row as isize + dr;
                    if rr < 0 || rr >= rings as isize {
                        continue;
                    }
                    for dc in -1isize..=1 {
                        let cc = col as isize + dc;
                        if cc < 0 || cc >= cols as isize {
                            continue;
                        }
                        let n = self.cell[rr as usize * cols + cc as usize];
                        if n == NONE {
                            continue;
                        }
                        let q = pts[n as usize];
                        let d2 =
                            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                        if d2 < thr2 {
                            near = true;
                            break 'outer;
                        }
                    }
                }
                if near {
                    stats.after_filter1 += 1;
                } else {
                    self.kind[idx] = 0;
                }
            }
        }
    }

    /// Filter 2: clusters of same-side candidates, grown along the line direction only (horizontal
    /// line points along the ring, vertical ones across rings, one empty cell of slack, 3D gap test).
    /// Clusters with fewer than `min_cluster_points` or spanning fewer than `min_line_px` pixels go:
    /// scattered jumps through vegetation or wire mesh never chain into a line.
    ///
    /// Each kept point is moved half-way (in angle) towards its background neighbour, at its own range:
    /// the silhouette lies between the last return on the object and the first one past it, so the raw
    /// foreground point sits on average half a ring (0.2° on an HDL-64) inside the object.
    #[allow(clippy::too_many_arguments)]
    fn cluster_and_emit(
        &mut self,
        pts: &[[f32; 4]],
        timing: Option<(&[f32], f32)>,
        rings: usize,
        cols: usize,
        proj: &Projection,
        out: &mut LineCloud,
        stats: &mut LidarStats,
    ) {
        let m = &proj.m;
        // Clusters per side: a point that is both H_UP and V_LEFT joins one cluster of each.
        for side in [H_UP, H_DOWN, V_LEFT, V_RIGHT] {
            self.label[..rings * cols].fill(NONE);
            let mut next_label = 0u32;
            let (dr_max, dc_max) = if side & KIND_H != 0 {
                (1isize, 2isize)
            } else {
                (2, 1)
            };
            for start in 0..rings * cols {
                if self.kind[start] & side == 0 || self.label[start] != NONE {
                    continue;
                }
                self.stack.clear();
                self.members.clear();
                self.stack.push(start as u32);
                self.label[start] = next_label;
                while let Some(cur) = self.stack.pop() {
                    self.members.push(cur);
                    let (row, col) = (cur as usize / cols, cur as usize % cols);
                    let p = pts[self.cell[cur as usize] as usize];
                    let r = self.range[cur as usize];
                    let gap = (0.3f32).max(0.05 * r);
                    for dr in -dr_max..=dr_max {
                        for dc in -dc_max..=dc_max {
                            if dr == 0 && dc == 0 {
                                continue;
                            }
                            let (rr, cc) = (row as isize + dr, col as isize + dc);
                            if rr < 0 || cc < 0 || rr >= rings as isize || cc >= cols as isize {
                                continue;
                            }
                            let n = rr as usize * cols + cc as usize;
                            if self.kind[n] & side == 0 || self.label[n] != NONE {
                                continue;
                            }
                            let q = pts[self.cell[n] as usize];
                            let d2 = (p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2);
                            if d2 < gap * gap {
                                self.label[n] = next_label;
                                self.stack.push(n as u32);
                            }
                        }
                    }
                }
                next_label += 1;
                if self.members.len() < self.cfg.min_cluster_points {
                    continue;
                }
                let (mut rmin, mut rmax) = (usize::MAX, 0usize);
                for &c in &self.members {
                    let row = c as usize / cols;
                    rmin = rmin.min(row);
                    rmax = rmax.max(row);
                }
                let rows_spanned = rmax + 1 - rmin;
                let line_shaped = if side & KIND_V != 0 {
                    // Most rings of the span present: scattered jumps in a mesh fence are not a line.
                    let needed = ((self.cfg.min_vertical_span_deg.to_radians() / self.ring_spacing)
                        .ceil() as usize)
                        .max(2);
                    rows_spanned >= needed && 3 * self.members.len() >= 2 * rows_spanned
                } else {
                    rows_spanned <= self.cfg.max_horizontal_rings
                };
                if !line_shaped {
                    continue;
                }
                // The projection's principal axes: length along the main one (the paper's 8 px)
                // and width across it.
                let (mut su, mut sv, mut suu, mut svv, mut suv) = (0f64, 0f64, 0f64, 0f64, 0f64);
                for &c in &self.members {
                    let p = pts[self.cell[c as usize] as usize];
                    let w = m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11];
                    let u = ((m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3]) / w) as f64;
                    let v = ((m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7]) / w) as f64;
                    (su, sv) = (su + u, sv + v);
                    (suu, svv, suv) = (suu + u * u, svv + v * v, suv + u * v);
                }
                let nm = self.members.len() as f64;
                let (mu, mv) = (su / nm, sv / nm);
                let (cuu, cvv, cuv) = (suu / nm - mu * mu, svv / nm - mv * mv, suv / nm - mu * mv);
                let half_trace = 0.5 * (cuu + cvv);
                let disc = (0.25 * (cuu - cvv).powi(2) + cuv * cuv).sqrt();
                let (major, minor) = (half_trace + disc, (half_trace - disc).max(0.0));
                // A uniform spread of standard deviation s covers about sqrt(12)·s.
                let length = (12.0 * major).sqrt() as f32;
                if length < self.cfg.min_line_px {
                    continue;
                }
                if self.cfg.max_line_width_px > 0.0
                    && (minor.sqrt() as f32) > self.cfg.max_line_width_px
                {
                    continue;
                }
                let (dst, dst_dt) = if side & KIND_H != 0 {
                    (&mut out.horizontal, &mut out.horizontal_dt)
                } else {
                    (&mut out.vertical, &mut out.vertical_dt)
                };
                let line = dst.lines;
                for &c in &self.members {
                    let i = self.cell[c as usize] as usize;
                    let p = pts[i];
                    let bg = self.background[c as usize];
                    let (q, w) = if bg == NONE {
                        ([p[0], p[1], p[2]], 1.0)
                    } else {
                        let b = pts[bg as usize];
                        let jump = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt()
                            - self.range[c as usize];
                        (
                            edge_point(p, b),
                            jump_weight(jump, self.cfg.full_weight_jump_m),
                        )
                    };
                    if dst.push_on_line(q, w, line)
                        && let Some((t, t0)) = timing
                    {
                        dst_dt.push(t[i] - t0);
                    }
                }
            }
        }
        stats.kept_h = out.horizontal.len();
        stats.kept_v = out.vertical.len();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Driving forward at 10 m/s under a clockwise 10 Hz sweep triggered facing forward: a point 45°
    /// to the left was measured 12.5 ms before the camera fired, from 12.5 cm further back; one 45°
    /// to the right 12.5 ms after, from 12.5 cm further on. A counter-clockwise sweep is the mirror.
    #[test]
    fn deskew_follows_the_sweep_direction() {
        let motion = Pose::translation(1.0, 0.0, 0.0);
        let (c, s) = (10.0f32 * 0.5f32.sqrt(), 10.0f32 * 0.5f32.sqrt());
        for (sweep, left_dx) in [(Sweep::Clockwise, -0.125), (Sweep::CounterClockwise, 0.125)] {
            let cfg = LidarConfig {
                sweep,
                ..LidarConfig::default()
            };
            let f = LidarFeatures::new(cfg, 16);
            let mut cloud = LineCloud::with_capacity(4);
            cloud.vertical.push_weighted([c, s, 0.0], 1.0);
            cloud.vertical.push_weighted([c, -s, 0.0], 1.0);
            f.deskew(&mut cloud, &motion, 0.1, 10.0, 0.0);
            let v = &cloud.vertical;
            assert!(
                (v.x[0] - (c + left_dx)).abs() < 1e-4,
                "{sweep:?}: {}",
                v.x[0]
            );
            assert!(
                (v.x[1] - (c - left_dx)).abs() < 1e-4,
                "{sweep:?}: {}",
                v.x[1]
            );
            assert!((v.y[0] - s).abs() < 1e-6 && (v.y[1] + s).abs() < 1e-6);
        }
    }

    /// A 64-beam scan in ring order whose first ring is the last quarter turn of the top beam (as
    /// KITTI's scans begin), its frame rolled by the mount: the rows keep the beams' order, because
    /// elevations are measured about the spin axis. About z, the partial ring's mean takes the roll's
    /// sine (1.3° at 2°) and lands below three other beams.
    #[test]
    fn rows_keep_the_beams_order_when_the_mount_rolls() {
        let beam_elev = |b: usize| (2.0 - 0.425 * b as f32).to_radians();
        let ring = |b: usize, from: f32, to: f32, out: &mut Vec<[f32; 4]>| {
            let n = ((from - to) / 0.2f32.to_radians()).round() as usize;
            for j in 0..n {
                let az = from - (j as f32 + 0.5) * (from - to) / n as f32;
                let (e, r) = (beam_elev(b), 12.0 + (j % 7) as f32);
                out.push([
                    r * e.cos() * az.cos(),
                    r * e.cos() * az.sin(),
                    r * e.sin(),
                    0.0,
                ]);
            }
        };
        // Each turn leaves a few degrees out behind, so that the roll moves no return across the
        // seam where the azimuth wraps.
        let (pi, gap) = (std::f32::consts::PI, 0.05);
        let mut level = Vec::new();
        ring(0, -0.5 * pi, gap - pi, &mut level);
        for b in 0..64 {
            ring(b, pi - gap, gap - pi, &mut level);
        }
        for roll_deg in [2.0f32, -2.0] {
            let (c, s) = (roll_deg.to_radians().cos(), roll_deg.to_radians().sin());
            let pts: Vec<[f32; 4]> = level
                .iter()
                .map(|p| [p[0], c * p[1] - s * p[2], s * p[1] + c * p[2], 0.0])
                .collect();
            let mut f = LidarFeatures::new(LidarConfig::default(), pts.len());
            let (rings, _) = f.assign_rings(&pts);
            assert_eq!(rings, 65, "roll {roll_deg}°");
            let tilt = f.axis[2].clamp(-1.0, 1.0).acos().to_degrees();
            assert!(
                (tilt - roll_deg.abs()).abs() < 0.01,
                "roll {roll_deg}°: axis {:?}",
                f.axis
            );
            // Ring 0 and ring 1 are the top beam, then one beam a ring.
            assert!(
                f.ring_rank[0] <= 1,
                "roll {roll_deg}°: ranks {:?}",
                &f.ring_rank[..8]
            );
            for r in 1..64 {
                assert!(
                    f.ring_rank[r] < f.ring_rank[r + 1],
                    "roll {roll_deg}°: ring {r} ranked {}, ring {} {}",
                    f.ring_rank[r],
                    r + 1,
                    f.ring_rank[r + 1]
                );
            }
        }
    }

    /// The rings as the arctangent of every point assigns them: a new ring where the azimuth steps
    /// back by more than π against the sweep.
    fn rings_by_every_azimuth(pts: &[[f32; 4]], dir: f32) -> Vec<u16> {
        let (mut ring, mut prev) = (0u16, f32::NAN);
        pts.iter()
            .map(|p| {
                let az = p[1].atan2(p[0]);
                if (az - prev) * dir < -std::f32::consts::PI {
                    ring += 1;
                }
                if az.is_finite() {
                    prev = az;
                }
                ring
            })
            .collect()
    }

    /// Rings from the scan order, computing azimuths only where y changes sign, are the rings of the
    /// rule above, both sweep directions, with NaN returns, signed zeros, points on the axes and
    /// infinite coordinates among them.
    #[test]
    fn ring_breaks_match_the_arctangent_of_every_point() {
        for dir in [1.0f32, -1.0] {
            let mut pts = Vec::new();
            let mut state = 12345u32;
            let mut noise = || {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            };
            for ring in 0..8 {
                for j in 0..700 {
                    let a = dir
                        * (j as f32 / 700.0 * std::f32::consts::TAU - std::f32::consts::PI
                            + 0.01 * noise());
                    let r = 10.0 + ring as f32;
                    let mut p = [r * a.cos(), r * a.sin(), -1.0 + 0.1 * ring as f32, 0.0];
                    match (ring * 700 + j) % 331 {
                        0 => p[1] = f32::NAN,
                        1 => p[0] = f32::NAN,
                        2 => p[1] = 0.0,
                        3 => p[1] = -0.0,
                        4 => (p[0], p[1]) = (-r, 0.0),
                        5 => (p[0], p[1]) = (-r, -0.0),
                        6 => p[0] = f32::INFINITY,
                        7 => p[1] = f32::NEG_INFINITY,
                        _ => {}
                    }
                    pts.push(p);
                }
            }
            let mut f = LidarFeatures::new(LidarConfig::default(), pts.len());
            let rings = f.rings_from_order(&pts);
            let expected = rings_by_every_azimuth(&pts, dir);
            // The eight rings and the breaks the odd points make: a return at y = ±0 behind the
            // sensor has the azimuth ±π.
            assert!(rings > 8, "sweep direction {dir}: {rings} rings");
            assert_eq!(rings, expected[expected.len() - 1] as usize + 1);
            assert_eq!(
                f.ring_of[..pts.len()],
                expected[..],
                "sweep direction {dir}"
            );
        }
    }
}
