//! The LiDAR half of a frame: the scan's line points merged with the previous scans' by NDT
//! registration (the local map), and the odometry that registration integrates, which also sees a
//! LiDAR mount that turns between two scans (a jump of its motion).

use crate::estimator::EstimatorConfig;
use crate::geometry::{Intrinsics, Pose};
use crate::lidar_features::{LidarFeatures, LidarStats, LineCloud, ScanView};
use crate::ndt::{Ndt, NdtError};

/// Local-map status of a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LocalMapStatus {
    /// Registered onto the previous scan; `scans` merged.
    Registered {
        scans: usize,
        match_ratio: f64,
        iterations: usize,
        step_m: f64,
        step_deg: f64,
        /// NDT's motion departed from the vehicle's by a rotation of at least `odometry_jump_deg`.
        jump: Option<MountJump>,
    },
    /// Started afresh (first frame, time jump, failed registration).
    Reset(ResetReason),
}

/// A LiDAR mount shift as the odometry saw it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MountJump {
    /// `J = M_prev⁻¹ · M`: how NDT's motion departed from the vehicle's (motions map a scan into
    /// the previous one's coordinates); the extrinsic after it is [`shifted_by_jump`](crate::estimator::shifted_by_jump).
    pub pose: Pose,
    /// The scans that saw the mount after it, this one included: 1, or 2–3 when it came in the
    /// first two registrations after a reset and a later motion told which of them held it.
    pub scans: usize,
    /// The motions vouch for it: the image may only object to it (`odometry_trust_z`). Not for the
    /// second registration's departure after a reset when nothing tells yet whether the first held
    /// the jump instead (then this is its inverse): the image must confirm it on its own.
    pub trusted: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ResetReason {
    FirstScan,
    TimeBackwards,
    TimeGap,
    Registration,
    Implausible,
}

/// What a registration's motion is for.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Precision {
    /// Merging the scan's line points into the local map and de-skewing them: NDT's full precision.
    LocalMap,
    /// The jump check alone, on a scan that joins no local map (the daemon's CPU budget): NDT on
    /// every [`THINNING`]-th of the scan's voxels.
    JumpCheck,
}

/// Measured on every consecutive pair of scans of drive 0013 (frames 0–71): NDT on every 2nd voxel
/// of the source scan takes 1.9 ms against 4.3 ms (2 threads), and its motion's rotation is within
/// 0.019° of the full registration's (0.008° on average): a twentieth of `odometry_jump_deg`
/// (every 4th: 1.2–1.4 ms, within 0.045°).
const THINNING: usize = 2;

/// Lines of one past scan, kept for the local map, with its pose in the odometry frame.
struct StoredScan {
    lines: LineCloud,
    odom: Pose,
    stamp_s: f64,
    valid: bool,
}

/// The LiDAR half of a frame: features of the current scan plus the previous ones, registered by NDT
/// (owned apart from the image half so the two run side by side).
pub(crate) struct LocalMap {
    lidar: LidarFeatures,
    odometry: Odometry,
    scans: Vec<StoredScan>,
    newest: usize,
    /// The line points of the scans merged into the newest one's coordinates.
    pub(crate) merged: LineCloud,
}

/// The scan-to-scan registration and the pose it integrates.
struct Odometry {
    ndt: Ndt,
    odom: Pose,
    motion: Pose,
    /// The time `motion` spans: one sweep period, or more when frames were dropped or shed.
    motion_dt_s: f64,
    last_stamp: Option<f64>,
    max_gap_s: f64,
    /// The last motion taken for the vehicle's (a jump's is not): what the next one is compared to.
    predicted: Option<(Pose, f64)>,
    /// The last registration was a jump: the next one is taken as the vehicle's, whatever it is, so
    /// a turn that begins never leaves a stale prediction behind.
    jumped_last: bool,
    /// `predicted` is the first motion after a reset, which no earlier one vouches for: a mount jump
    /// in it would be taken for the vehicle's, and the next motion's departure from it for a jump.
    unvouched: bool,
    /// The first two motions after a reset, `(motion, dt)` each, when the second departed from the
    /// first: one of them holds a jump, and the third tells which (the one it departs from).
    ambiguous: Option<[(Pose, f64); 2]>,
    /// The vehicle's motion before the last reset, the witness of the first two after it.
    before_reset: Option<(Pose, f64)>,
    jump_rad: f64,
}

impl LocalMap {
    pub(crate) fn new(cfg: &EstimatorConfig) -> Self {
        let per_scan = cfg.max_points_per_frame * 2;
        let scans = (0..cfg.local_map_scans.max(1))
            .map(|_| StoredScan {
                lines: LineCloud::with_capacity(per_scan),
                odom: Pose::identity(),
                stamp_s: 0.0,
                valid: false,
            })
            .collect();
        LocalMap {
            lidar: LidarFeatures::new(cfg.lidar.clone(), cfg.max_scan_points),
            odometry: Odometry::new(
                Ndt::new(cfg.ndt.clone()),
                cfg.max_gap_s,
                cfg.odometry_jump_deg.to_radians(),
            ),
            scans,
            newest: 0,
            merged: LineCloud::with_capacity(per_scan * cfg.local_map_scans.max(1)),
        }
    }

    /// Forget the stored scans; the next scan restarts the odometry (no last stamp), and its reset
    /// keeps the motion before it as a witness.
    pub(crate) fn reset(&mut self) {
        for s in &mut self.scans {
            s.valid = false;
        }
        self.odometry.last_stamp = None;
        self.odometry.ndt.clear_target();
    }

    /// The last registration's motion: it maps the newest scan into the previous one's coordinates.
    pub(crate) fn motion(&self) -> &Pose {
        &self.odometry.motion
    }

    /// The last registration's motion as a velocity (per second: translation, rotation vector).
    pub(crate) fn velocity(&self) -> (nalgebra::Vector3<f64>, nalgebra::Vector3<f64>) {
        let m = &self.odometry.motion;
        let period = motion_span_s(self.odometry.motion_dt_s, self.lidar.config().rate_hz);
        (
            m.translation.vector / period,
            m.rotation.scaled_axis() / period,
        )
    }

    /// See [`crate::lidar_features::LidarFeatures::set_image_delay`].
    pub(crate) fn set_image_delay(&mut self, s: f64) {
        self.lidar.set_image_delay(s);
    }

    /// The scan's line points, its registration onto the previous scan (de-skewed by the motion),
    /// and `merged`: the stored scans of the last sweeps' span in the newest one's coordinates.
    pub(crate) fn ingest(
        &mut self,
        scan: &ScanView<'_>,
        stamp_s: f64,
        k: &Intrinsics,
        t: &Pose,
    ) -> (LidarStats, LocalMapStatus) {
        let slot = (self.newest + 1) % self.scans.len();
        self.newest = slot;
        let LocalMap {
            lidar,
            odometry,
            scans,
            ..
        } = self;
        let lines = &mut scans[slot].lines;
        // The registration and the scan's line points need nothing of each other (the de-skew
        // below needs the motion): side by side they fill the core the image stage leaves.
        let (status, stats) = rayon::join(
            || odometry.advance(scan.points, stamp_s, Precision::LocalMap),
            || lidar.extract(scan, k, t, lines),
        );
        self.finish(status, stats, stamp_s)
    }

    /// The odometry alone on a scan (NDT onto the one before): the jump check, at a fraction of
    /// [`LocalMap::ingest`]'s cost. The scan keeps no line points, so it joins no merged map;
    /// [`LocalMap::add_lines`] gives it them after all.
    pub(crate) fn register(&mut self, scan: &ScanView<'_>, stamp_s: f64) -> LocalMapStatus {
        let slot = (self.newest + 1) % self.scans.len();
        self.newest = slot;
        let status = self
            .odometry
            .advance(scan.points, stamp_s, Precision::JumpCheck);
        if let LocalMapStatus::Reset(_) = status {
            for s in self.scans.iter_mut() {
                s.valid = false;
            }
        }
        let s = &mut self.scans[slot];
        s.lines.clear();
        s.odom = self.odometry.odom;
        s.stamp_s = stamp_s;
        s.valid = false;
        status
    }

    /// The line points of the scan [`LocalMap::register`] took last, and the merged map: together
    /// what [`LocalMap::ingest`] gives for it.
    pub(crate) fn add_lines(
        &mut self,
        scan: &ScanView<'_>,
        status: LocalMapStatus,
        k: &Intrinsics,
        t: &Pose,
    ) -> (LidarStats, LocalMapStatus) {
        let slot = self.newest;
        let stamp_s = self.scans[slot].stamp_s;
        let stats = self.lidar.extract(scan, k, t, &mut self.scans[slot].lines);
        self.finish(status, stats, stamp_s)
    }

    /// The newest scan's de-skew and pose, and the merged map of the stored scans.
    fn finish(
        &mut self,
        status: LocalMapStatus,
        stats: LidarStats,
        stamp_s: f64,
    ) -> (LidarStats, LocalMapStatus) {
        let slot = self.newest;
        if let LocalMapStatus::Reset(_) = status {
            for s in self.scans.iter_mut() {
                s.valid = false;
            }
        }
        let cfg = self.lidar.config();
        let s = &mut self.scans[slot];
        if cfg.deskew && matches!(status, LocalMapStatus::Registered { .. }) {
            // The motion since the scan registered onto spans more than one sweep when frames
            // between were dropped or shed: taken over one, it de-skewed by twice the motion (on
            // protocol seeds 1-24 with every other frame skipped, 0.258° against 0.189°).
            let period = motion_span_s(self.odometry.motion_dt_s, cfg.rate_hz);
            self.lidar.deskew(
                &mut s.lines,
                &self.odometry.motion,
                period,
                cfg.rate_hz,
                cfg.trigger_azimuth,
            );
        }
        s.odom = self.odometry.odom;
        s.stamp_s = stamp_s;
        s.valid = true;
        self.merged.clear();
        let inv = self.odometry.odom.inverse();
        let mut merged_scans = 0;
        // The scans of the time that many consecutive sweeps span (with half a period for the
        // stamps' jitter): with frames skipped, as many scans would reach further back, and merged
        // over 0.4 s of travel instead of 0.2 s they cost accuracy (protocol seeds 1-24, every
        // other frame skipped: 0.189° with three scans, 0.167° with the two of the span).
        let span_s = (self.scans.len() as f64 - 0.5) / cfg.rate_hz;
        for s in self
            .scans
            .iter()
            .filter(|s| s.valid && stamp_s - s.stamp_s < span_s)
        {
            let rel = inv * s.odom;
            self.merged
                .horizontal
                .extend_transformed(&s.lines.horizontal, &rel);
            self.merged
                .vertical
                .extend_transformed(&s.lines.vertical, &rel);
            merged_scans += 1;
        }
        let status = match status {
            LocalMapStatus::Registered {
                match_ratio,
                iterations,
                step_m,
                step_deg,
                jump,
                ..
            } => LocalMapStatus::Registered {
                scans: merged_scans,
                match_ratio,
                iterations,
                step_m,
                step_deg,
                jump,
            },
            r => r,
        };
        (stats, status)
    }
}

impl Odometry {
    fn new(ndt: Ndt, max_gap_s: f64, jump_rad: f64) -> Self {
        Odometry {
            ndt,
            odom: Pose::identity(),
            motion: Pose::identity(),
            motion_dt_s: 0.0,
            last_stamp: None,
            max_gap_s,
            predicted: None,
            jumped_last: false,
            unvouched: false,
            ambiguous: None,
            before_reset: None,
            jump_rad,
        }
    }

    /// Register a scan onto the one before it and make it the target of the next; a reset (first
    /// scan, time jump, failed registration) restarts the pose at the identity.
    fn advance(
        &mut self,
        points: &[[f32; 4]],
        stamp_s: f64,
        precision: Precision,
    ) -> LocalMapStatus {
        self.ndt.load(points);
        let status = self.register(stamp_s, precision);
        if let LocalMapStatus::Reset(_) = status {
            self.odom = Pose::identity();
            self.motion = Pose::identity();
            self.before_reset = self.predicted.take();
            self.jumped_last = false;
            self.ambiguous = None;
        }
        self.last_stamp = Some(stamp_s);
        self.ndt.target_loaded();
        status
    }

    /// Register the scan the NDT has loaded onto the one before it.
    fn register(&mut self, stamp_s: f64, precision: Precision) -> LocalMapStatus {
        let Some(last) = self.last_stamp else {
            return LocalMapStatus::Reset(ResetReason::FirstScan);
        };
        if !self.ndt.has_target() {
            return LocalMapStatus::Reset(ResetReason::FirstScan);
        }
        let dt = stamp_s - last;
        if dt <= 0.0 {
            return LocalMapStatus::Reset(ResetReason::TimeBackwards);
        }
        if dt > self.max_gap_s {
            return LocalMapStatus::Reset(ResetReason::TimeGap);
        }
        let registered = match precision {
            Precision::LocalMap => self.ndt.align_loaded(&self.motion),
            Precision::JumpCheck => match self.ndt.align_loaded_thinned(&self.motion, THINNING) {
                Ok(r) if !self.near_a_jump(&r.transform, dt) => Ok(r),
                // Where the thinned motion comes near a jump (or fails), the full registration
                // decides, as the local map's would: the jump test, and the jump's frame when the
                // image then judges it, see what they see at full rate.
                _ => self.ndt.align_loaded(&self.motion),
            },
        };
        match registered {
            Ok(r) => {
                let step = r.transform.translation.vector.norm();
                // 50 m/s or 15° between two scans is not a vehicle: a false optimum.
                if step > 50.0 * dt || r.transform.rotation.angle() > 15f64.to_radians() {
                    return LocalMapStatus::Reset(ResetReason::Implausible);
                }
                self.motion = r.transform;
                self.motion_dt_s = dt;
                self.odom *= r.transform;
                let jump = self.departure(&r.transform, dt);
                LocalMapStatus::Registered {
                    scans: 0,
                    match_ratio: r.match_ratio,
                    iterations: r.iterations,
                    step_m: step,
                    step_deg: r.transform.rotation.angle().to_degrees(),
                    jump,
                }
            }
            Err(NdtError::NoTarget) => LocalMapStatus::Reset(ResetReason::FirstScan),
            Err(_) => LocalMapStatus::Reset(ResetReason::Registration),
        }
    }

    /// Whether a motion registered on a thinned scan may be the departure of a jump: it departs
    /// from the prediction by half the jump threshold (the thinning moves it by a twentieth, see
    /// [`THINNING`]), or there is no settled prediction to compare it with (after a reset).
    fn near_a_jump(&self, motion: &Pose, dt: f64) -> bool {
        self.ambiguous.is_some()
            || self.unvouched
            || self
                .predicted
                .is_none_or(|p| departs(&p, &(*motion, dt)).rotation.angle() >= 0.5 * self.jump_rad)
    }

    /// Whether `motion` (over `dt`) departs from the vehicle's by a mount jump; updates the
    /// prediction the next motion is compared with.
    fn departure(&mut self, motion: &Pose, dt: f64) -> Option<MountJump> {
        let this = (*motion, dt);
        let jump = |pose, scans, trusted| MountJump {
            pose,
            scans,
            trusted,
        };
        if let Some([first, second]) = self.ambiguous.take() {
            // Told a scan or two late. Taking the second's departure for the jump sent a long run
            // off by the step's inverse where the first held it (a mount step right after a replay
            // seam with every other frame processed: seed 4 over 15 loops, 1.29° mean error).
            let told = self.told_apart(&first, &second, &this);
            // Neither: the vehicle's motion changed, and this one starts the comparisons afresh.
            self.unvouched = told.is_none();
            self.predicted = Some(this);
            self.jumped_last = false;
            return told.map(|(j, in_second)| jump(j, if in_second { 2 } else { 3 }, true));
        }
        let departed = self.predicted.map(|p| departs(&p, &this)).filter(|j| {
            self.jump_rad > 0.0 && !self.jumped_last && j.rotation.angle() >= self.jump_rad
        });
        let witness = self.before_reset.take();
        if let (Some(j), true, Some(first)) = (departed, self.unvouched, self.predicted) {
            self.unvouched = false;
            // The motion before the reset is the first witness: a vehicle's turn rate changes little
            // over a short gap. (Not across a replay seam: on KITTI 0013 the drive's last motion
            // and its first differ by 0.57° over 0.2 s.)
            match witness.and_then(|w| self.told_apart(&first, &this, &w)) {
                // This one held it: told on its own frame, as where the prediction was vouched for.
                Some((_, true)) => {}
                Some((j, false)) => {
                    self.predicted = Some(this);
                    return Some(jump(j, 2, true));
                }
                // Proposed to the image, which must confirm it alone; the next motion tells.
                None => {
                    self.ambiguous = Some([first, this]);
                    return Some(jump(j, 1, false));
                }
            }
        }
        // A jump is the mount's, not the vehicle's: the next scan is compared to the motion before
        // it. (De-skewing the jump's scan with that motion too, instead of NDT's, measured no
        // better: 0.162° against 0.157° on protocol seeds 1–24.)
        if departed.is_none() {
            // The first motion after a reset is vouched for by none; the ones after by their
            // predecessors.
            self.unvouched = self.predicted.is_none();
            if self.unvouched {
                self.before_reset = witness;
            }
            self.predicted = Some(this);
        }
        self.jumped_last = departed.is_some();
        departed.map(|j| jump(j, 1, true))
    }

    /// Which of two motions after a reset, the second departing from the first, held a mount
    /// jump, by a third the vehicle's motion agrees with: the jump, and whether the second held it.
    fn told_apart(
        &self,
        first: &(Pose, f64),
        second: &(Pose, f64),
        witness: &(Pose, f64),
    ) -> Option<(Pose, bool)> {
        let off = |m: &(Pose, f64)| departs(m, witness).rotation.angle();
        let (off_first, off_second) = (off(first), off(second));
        if off_second < self.jump_rad && off_second <= off_first {
            Some((departs(second, first), false))
        } else if off_first < self.jump_rad {
            Some((departs(first, second), true))
        } else {
            None
        }
    }
}

/// How a motion `(pose, dt)` departs from another's at the same velocity, `J = M_from⁻¹ · M` over
/// the later one's time: a dropped frame doubles the motion, which is no jump.
fn departs(from: &(Pose, f64), to: &(Pose, f64)) -> Pose {
    scaled(&from.0, to.1 / from.1).inverse() * to.0
}

/// The time a registration's motion spans, as a whole number of sweep periods (at least one): whole,
/// so that the stamps' jitter leaves consecutive scans at exactly one period.
fn motion_span_s(dt_s: f64, rate_hz: f64) -> f64 {
    (dt_s * rate_hz).round().max(1.0) / rate_hz
}

/// A motion over `ratio` times its duration at the same velocity (screw interpolation's first order:
/// scaled rotation vector and translation; the motions compared are a fraction of a second).
fn scaled(p: &Pose, ratio: f64) -> Pose {
    Pose::from_parts(
        (p.translation.vector * ratio).into(),
        nalgebra::UnitQuaternion::from_scaled_axis(p.rotation.scaled_axis() * ratio),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Delta;
    use crate::ndt::NdtConfig;

    #[test]
    fn a_motion_spans_the_whole_sweeps_between_its_scans() {
        // KITTI's stamps jitter by milliseconds about 0.1 s: one sweep, exactly as configured.
        assert_eq!(motion_span_s(0.1036, 10.0), 1.0 / 10.0);
        assert_eq!(motion_span_s(0.0968, 10.0), 1.0 / 10.0);
        // A frame dropped or shed between them: two sweeps; two: three.
        assert_eq!(motion_span_s(0.2011, 10.0), 2.0 / 10.0);
        assert_eq!(motion_span_s(0.297, 10.0), 3.0 / 10.0);
        // Never less than one.
        assert_eq!(motion_span_s(0.01, 10.0), 1.0 / 10.0);
        assert_eq!(motion_span_s(0.4, 5.0), 2.0 / 5.0);
    }

    #[test]
    fn after_a_reset_a_witness_tells_which_of_two_motions_held_the_jump() {
        use crate::geometry::delta_pose;
        let odometry = || Odometry::new(Ndt::new(NdtConfig::default()), 0.5, 0.4f64.to_radians());
        let d = 0.5f64.to_radians();
        let jump = delta_pose(&Delta::new(d, -d, d, 0.0, 0.0, 0.0));
        let drive = delta_pose(&Delta::new(0.0, 0.1f64.to_radians(), 0.0, 0.02, 0.0, 1.0));
        let turn = delta_pose(&Delta::new(0.0, 2f64.to_radians(), 0.0, 0.02, 0.0, 1.0));
        // The jump `inverse` or not, told `scans` scans after it, trusted or not.
        let told = |seen: Option<MountJump>, inverse: bool, scans: usize, trusted: bool| {
            let want = if inverse { jump.inverse() } else { jump };
            seen.is_some_and(|j| {
                j.scans == scans
                    && j.trusted == trusted
                    && (j.pose * want.inverse()).rotation.angle() < 1e-9
            })
        };
        // Without a witness from before the reset (the first scans of a run): the jump in the
        // first motion after it, in the second, and a third that agrees with neither (the vehicle
        // turned). The second's departure goes to the image untrusted, and the third tells.
        for (motions, in_first, scans) in [
            ([drive * jump, drive, drive], true, Some(3)),
            ([drive, drive * jump, drive], false, Some(2)),
            ([drive * jump, drive, turn], true, None),
        ] {
            let mut o = odometry();
            let seen: Vec<_> = motions.iter().map(|m| o.departure(m, 0.1)).collect();
            assert_eq!(seen[0], None);
            assert!(told(seen[1], in_first, 1, false), "{seen:?}");
            match scans {
                Some(scans) => assert!(told(seen[2], false, scans, true), "{seen:?}"),
                None => assert_eq!(seen[2], None),
            }
        }
        // With the vehicle's motion before the reset as the witness, told on the second.
        for (motions, scans) in [([drive * jump, drive], 2), ([drive, drive * jump], 1)] {
            let mut o = odometry();
            o.before_reset = Some((drive, 0.1));
            let seen: Vec<_> = motions.iter().map(|m| o.departure(m, 0.1)).collect();
            assert_eq!(seen[0], None);
            assert!(told(seen[1], false, scans, true), "{seen:?}");
            // And the next motion, the vehicle's, is no jump.
            assert_eq!(o.departure(&drive, 0.1), None);
        }
        // Once a motion vouches for the prediction, a jump is told on its own frame, and the one
        // after it is the vehicle's.
        let mut o = odometry();
        let seen: Vec<_> = [drive, drive, drive * jump, drive, drive]
            .iter()
            .map(|m| o.departure(m, 0.1))
            .collect();
        assert!(told(seen[2], false, 1, true), "{seen:?}");
        for s in [0, 1, 3, 4] {
            assert_eq!(seen[s], None, "motion {s}: {seen:?}");
        }
    }
}
