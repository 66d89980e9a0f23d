//! Rings of a cloud in no scan order (merged, shuffled, or a driver's own order): a spinning
//! multi-beam sensor's beams are cones about its spin axis, so about the right axis and origin they
//! are peaks of the elevation histogram.
//!
//! The cloud's frame need not be the sensor's: a cloud given in a vehicle frame, or moved by a
//! simulated mount drift, tilts and shifts the cones, and about the frame's own z they smear together
//! (at 10 m a 5 cm shift moves a point's elevation by 0.29°, more than the 0.167° between a Pandar64's
//! central beams). So the sensor's axis and origin are found first, as the ones about which the
//! histogram is sharpest, then the beams are read off it.

/// Elevation bins: an eighth of the finest beam spacing of common spinning sensors (Pandar64 and
/// OS-128 rings 0.167–0.35° apart). The OpenCalib sample's beams (a Pandar64) spread over 0.02–0.06°
/// beyond 3 m.
const BIN_DEG: f32 = 0.02;
const BINS: usize = (180.0 / BIN_DEG) as usize;
/// Points sampled per sharpness evaluation of the frame search: at 64 beams, 60 a beam.
const SAMPLE: usize = 4096;
/// How far the search looks: the tilt (degrees) and the origin's offset (metres) from the cloud's
/// frame. A simulated drift or a mount's own tolerance moves them by a few degrees and centimetres.
const MAX_TILT_DEG: f32 = 4.0;
const MAX_SHIFT_M: f32 = 0.3;

/// Most runs of occupied bins a histogram is read into (beams and bumps beside them).
const MAX_RUNS: usize = 1024;

/// Consecutive occupied bins of the elevation histogram.
#[derive(Clone, Copy, Debug)]
struct Run {
    first: usize,
    last: usize,
    points: usize,
}

impl Run {
    /// Twice the centre bin (an integer).
    fn centre2(&self) -> usize {
        self.first + self.last
    }
}

/// The sensor's frame within the cloud's: the spin axis `(ax, ay, 1)` (normalised) and the origin.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct SensorFrame {
    axis: [f32; 2],
    origin: [f32; 3],
}

impl SensorFrame {
    #[inline]
    fn bin(&self, p: &[f32; 4]) -> Option<usize> {
        let (x, y, z) = (
            p[0] - self.origin[0],
            p[1] - self.origin[1],
            p[2] - self.origin[2],
        );
        let [ax, ay] = self.axis;
        let along = (x * ax + y * ay + z) / (ax * ax + ay * ay + 1.0).sqrt();
        let r = (x * x + y * y + z * z).sqrt();
        let e = (along / r).clamp(-1.0, 1.0).asin().to_degrees();
        let b = ((e + 90.0) / BIN_DEG).floor();
        b.is_finite().then(|| (b.max(0.0) as usize).min(BINS - 1))
    }
}

/// The beam finder; its buffers are sized in [`Beams::new`], and it keeps the last cloud's sensor
/// frame to start the next search from.
pub struct Beams {
    hist: Vec<u32>,
    smooth: Vec<u32>,
    ring_of_bin: Vec<u16>,
    sorted: Vec<u32>,
    runs: Vec<Run>,
    frame: Option<SensorFrame>,
}

impl Default for Beams {
    fn default() -> Self {
        Self::new()
    }
}

impl Beams {
    pub fn new() -> Self {
        Beams {
            hist: vec![0; BINS],
            smooth: vec![0; BINS],
            ring_of_bin: vec![0; BINS],
            sorted: Vec::with_capacity(BINS),
            runs: Vec::with_capacity(MAX_RUNS),
            frame: None,
        }
    }

    /// Each point's beam into `ring_of`; the number of beams, or 0 when the histogram shows fewer
    /// than 4 or more than `max_beams`, no gaps between them, or leaves more than a tenth of the
    /// points between them (not a multi-beam spinning sensor). Points nearer than `near_m` to the
    /// origin are left out of the histogram: a beam's own offset from the sensor's centre moves
    /// their elevation.
    pub fn assign(
        &mut self,
        pts: &[[f32; 4]],
        near_m: f32,
        max_beams: usize,
        ring_of: &mut [u16],
    ) -> usize {
        let frame = self.find_frame(pts, near_m);
        let near2 = near_m * near_m;
        let hist = &mut self.hist;
        hist.fill(0);
        let mut counted = 0usize;
        for p in pts {
            if far_enough(p, &frame, near2)
                && let Some(b) = frame.bin(p)
            {
                hist[b] += 1;
                counted += 1;
            }
        }
        if counted < 1000 {
            return 0;
        }
        // Beams as runs of bins whose three-bin sum is above a tenth of a typical one (the 90th
        // percentile of the occupied: beams fill more than a tenth of them, scattered points the
        // rest). The sum keeps a sparse beam spread over a few bins by a frame found a little
        // off (a Pandar64's top beam, 259 points, was lost so) from falling under it.
        let smooth = &mut self.smooth;
        smooth[0] = 0;
        smooth[BINS - 1] = 0;
        for b in 1..BINS - 1 {
            smooth[b] = hist[b - 1] + hist[b] + hist[b + 1];
        }
        self.sorted.clear();
        self.sorted
            .extend(smooth.iter().copied().filter(|&c| c > 0));
        self.sorted.sort_unstable();
        let typical = self.sorted[self.sorted.len() * 9 / 10];
        let floor = (typical / 10).max(2);
        self.runs.clear();
        let mut open: Option<Run> = None;
        for (b, (&c, &sm)) in hist.iter().zip(smooth.iter()).enumerate() {
            match (&mut open, sm >= floor) {
                (None, true) => {
                    open = Some(Run {
                        first: b,
                        last: b,
                        points: c as usize,
                    })
                }
                (Some(r), true) => (r.last, r.points) = (b, r.points + c as usize),
                (Some(r), false) => {
                    if self.runs.len() < MAX_RUNS {
                        self.runs.push(*r);
                    }
                    open = None;
                }
                (None, false) => {}
            }
        }
        if let Some(r) = open
            && self.runs.len() < MAX_RUNS
        {
            self.runs.push(r);
        }
        let runs = &mut self.runs;
        if runs.len() < 4 {
            return 0;
        }
        let occupied: usize = runs.iter().map(|r| r.last + 1 - r.first).sum();
        let span = runs[runs.len() - 1].last + 1 - runs[0].first;
        let in_beams: usize = runs.iter().map(|r| r.points).sum();
        // Beams are peaks: narrower than the gaps between them (a Pandar64's fill a fifth of its
        // field of view's bins, three-bin sums and all), where a cloud without beams fills it all.
        if 2 * occupied >= span || in_beams * 10 < counted * 9 {
            return 0;
        }
        // A beam smeared by its laser's own offsets (an HDL-64E's, by KITTI's per-laser
        // corrections) leaves bumps of a bin or two beside its run: a run with under a quarter of
        // a neighbour's points, nearer to it than the median step between runs, is part of it.
        // Beams that see little (a Pandar64's upper ones, on the sky) are alike in size and stay.
        self.sorted.clear();
        self.sorted.extend(
            runs.windows(2)
                .map(|w| (w[1].centre2() - w[0].centre2()) as u32),
        );
        self.sorted.sort_unstable();
        let step2 = self.sorted[self.sorted.len() / 2] as usize;
        let n = runs.len();
        let mut keep = [true; MAX_RUNS];
        for i in 0..n {
            let bump_of = |j: usize| {
                4 * runs[i].points < runs[j].points
                    && runs[i].centre2().abs_diff(runs[j].centre2()) < step2
            };
            keep[i] = !((i > 0 && bump_of(i - 1)) || (i + 1 < n && bump_of(i + 1)));
        }
        self.ring_of_bin.fill(u16::MAX);
        let mut beams = 0usize;
        for (r, _) in runs.iter().zip(&keep).filter(|(_, k)| **k) {
            self.ring_of_bin[r.first..=r.last].fill(beams as u16);
            beams += 1;
        }
        if beams > max_beams {
            return 0;
        }
        fill_gaps(&mut self.ring_of_bin);
        for (r, p) in ring_of.iter_mut().zip(pts) {
            *r = frame.bin(p).map_or(0, |b| self.ring_of_bin[b]);
        }
        beams
    }

    /// The sensor frame about which the elevation histogram of a sample of the cloud is sharpest
    /// (the sum of squared bin counts: highest when the points crowd into the fewest bins). A
    /// coordinate search: the tilt on a grid, then each origin axis, coarse to fine; from the last
    /// cloud's frame with a narrower reach when there is one.
    fn find_frame(&mut self, pts: &[[f32; 4]], near_m: f32) -> SensorFrame {
        let near2 = near_m * near_m;
        let stride = (pts.len() / SAMPLE).max(1);
        let hist = &mut self.hist;
        let mut sharpness = |f: &SensorFrame| -> u64 {
            hist.fill(0);
            for p in pts.iter().step_by(stride) {
                if far_enough(p, f, near2)
                    && let Some(b) = f.bin(p)
                {
                    hist[b] += 1;
                }
            }
            hist.iter().map(|&c| c as u64 * c as u64).sum()
        };
        let warm = self.frame.is_some();
        let mut best = self.frame.unwrap_or_default();
        let mut top = sharpness(&best);
        // (tilt step in degrees, origin step in metres), coarse to fine; each stage searches
        // ±4 of its own steps around the best so far (the first cold one the whole reach). From
        // the last frame it reaches 0.48°, and the next frame goes on from there. Reaching 1° (a
        // paper-protocol step tilts the cones by 0.7°) measured no better on KITTI's scans
        // shuffled, at twice the evaluations: 0.119 / 0.180 / 0.158° (paper seeds 1–3) against
        // 0.088 / 0.157 / 0.174° after it was narrowed (the three-bin sums came in between).
        let stages: &[(f32, f32)] = if warm {
            &[(0.1, 0.02), (0.02, 0.005)]
        } else {
            &[(0.5, 0.05), (0.1, 0.01), (0.02, 0.0025)]
        };
        let max_tan = MAX_TILT_DEG.to_radians().tan();
        for (k, &(tilt_step, shift_step)) in stages.iter().enumerate() {
            let first_cold = !warm && k == 0;
            let n_tilt = if first_cold {
                (MAX_TILT_DEG / tilt_step) as i32
            } else {
                4
            };
            let n_shift = if first_cold {
                (MAX_SHIFT_M / shift_step) as i32
            } else {
                4
            };
            let t = tilt_step.to_radians().tan();
            let centre = best;
            for i in -n_tilt..=n_tilt {
                for j in -n_tilt..=n_tilt {
                    let f = SensorFrame {
                        axis: [centre.axis[0] + i as f32 * t, centre.axis[1] + j as f32 * t],
                        ..best
                    };
                    if f.axis[0].hypot(f.axis[1]) > max_tan {
                        continue;
                    }
                    let v = sharpness(&f);
                    if v > top {
                        (top, best) = (v, f);
                    }
                }
            }
            // The vertical offset moves elevations most; then the horizontal ones.
            for c in [2, 0, 1] {
                let centre = best;
                for i in -n_shift..=n_shift {
                    let mut f = centre;
                    f.origin[c] += i as f32 * shift_step;
                    if f.origin[c].abs() > MAX_SHIFT_M {
                        continue;
                    }
                    let v = sharpness(&f);
                    if v > top {
                        (top, best) = (v, f);
                    }
                }
            }
        }
        self.frame = Some(best);
        best
    }
}

#[inline]
fn far_enough(p: &[f32; 4], f: &SensorFrame, near2: f32) -> bool {
    let (x, y) = (p[0] - f.origin[0], p[1] - f.origin[1]);
    x * x + y * y >= near2
}

/// Bins between two beams go to the nearer one, bins beyond the outer beams to them.
fn fill_gaps(ring_of_bin: &mut [u16]) {
    let mut last: Option<usize> = None;
    for b in 0..ring_of_bin.len() {
        if ring_of_bin[b] == u16::MAX {
            continue;
        }
        match last {
            None => {
                let first = ring_of_bin[b];
                ring_of_bin[..b].fill(first);
            }
            Some(l) if l + 1 < b => {
                let mid = (l + b).div_ceil(2);
                let (lo, hi) = (ring_of_bin[l], ring_of_bin[b]);
                ring_of_bin[l + 1..mid].fill(lo);
                ring_of_bin[mid..b].fill(hi);
            }
            Some(_) => {}
        }
        last = Some(b);
    }
    if let Some(l) = last {
        let end = ring_of_bin[l];
        ring_of_bin[l + 1..].fill(end);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    /// A 32-beam sensor (elevations −20° to +10°, uneven) over a ground plane and walls, its points
    /// shuffled; the cloud tilted by 2° and 0.6° and shifted by up to 8 cm, as a drift would.
    fn cloud(tilted: bool) -> (Vec<[f32; 4]>, Vec<u16>) {
        let elev: Vec<f32> = (0..32)
            .map(|i| {
                if i < 16 {
                    -20.0 + i as f32 * 1.0
                } else {
                    -4.0 + (i - 16) as f32 * 0.9
                }
            })
            .collect();
        let rot = Rotation3::from_euler_angles(2f64.to_radians(), -0.6f64.to_radians(), 0.0);
        let shift = Vector3::new(0.03, -0.05, 0.08);
        let mut pts = Vec::new();
        let mut truth = Vec::new();
        for (ring, &e) in elev.iter().enumerate() {
            for k in 0..1200 {
                let az = k as f32 / 1200.0 * std::f32::consts::TAU;
                let dir = Vector3::new(
                    e.to_radians().cos() * az.cos(),
                    e.to_radians().cos() * az.sin(),
                    e.to_radians().sin(),
                );
                // Ground 1.8 m below, else a wall 4–30 m away depending on the azimuth.
                let wall = 4.0 + 26.0 * (0.5 + 0.5 * (3.0 * az).sin());
                let t_ground = if dir.z < 0.0 {
                    -1.8 / dir.z
                } else {
                    f32::INFINITY
                };
                let t = t_ground.min(wall);
                let p = (dir * t).cast::<f64>();
                let p = if tilted { rot * p + shift } else { p };
                pts.push([p.x as f32, p.y as f32, p.z as f32, 0.0]);
                truth.push(ring as u16);
            }
        }
        // A fixed shuffle.
        let n = pts.len();
        let mut idx: Vec<usize> = (0..n).collect();
        let mut s = 12345u64;
        for i in (1..n).rev() {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            idx.swap(i, (s >> 33) as usize % (i + 1));
        }
        (
            idx.iter().map(|&i| pts[i]).collect(),
            idx.iter().map(|&i| truth[i]).collect(),
        )
    }

    fn agreement(tilted: bool) -> (usize, f64) {
        let (pts, truth) = cloud(tilted);
        let mut ring_of = vec![0u16; pts.len()];
        let beams = Beams::new().assign(&pts, 3.0, 256, &mut ring_of);
        // Beams are numbered from the lowest elevation up, as the truth is.
        let same = ring_of.iter().zip(&truth).filter(|(a, b)| a == b).count();
        (beams, same as f64 / pts.len() as f64)
    }

    #[test]
    fn finds_every_beam_of_a_shuffled_cloud() {
        let (beams, share) = agreement(false);
        assert_eq!(beams, 32);
        assert!(share > 0.99, "{share}");
    }

    #[test]
    fn finds_the_sensor_frame_of_a_tilted_shifted_cloud() {
        let (beams, share) = agreement(true);
        assert_eq!(beams, 32);
        assert!(share > 0.98, "{share}");
    }

    #[test]
    fn a_cloud_without_beams_has_none() {
        // Points spread evenly in elevation: no peaks.
        let pts: Vec<[f32; 4]> = (0..20000)
            .map(|i| {
                let e = (i as f32 * 0.618).fract() * 0.6 - 0.3;
                let az = i as f32 * 0.01;
                [
                    10.0 * az.cos() * e.cos(),
                    10.0 * az.sin() * e.cos(),
                    10.0 * e.sin(),
                    0.0,
                ]
            })
            .collect();
        let mut ring_of = vec![0u16; pts.len()];
        assert_eq!(Beams::new().assign(&pts, 3.0, 256, &mut ring_of), 0);
    }
}
