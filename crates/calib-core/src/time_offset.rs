//! The LiDAR-to-image time offset's online estimate, for rigs that do not state it: the moment the
//! image shows after the LiDAR faced the camera (`image_delay_s`), to which each sweep is de-skewed.
//!
//! An offset off by `δ` leaves every line point where the moving sensor was `δ` later: moved by
//! the vehicle's own motion over `δ` (speed × `δ` along the travel, and the turn rate × `δ`). So each
//! new view that moved is scored at a line of offsets about the current one, the frame's points
//! moved by its motion over each, and the best offset over the last frames is taken when they
//! prefer it by a paired margin ([`CellHistory`]). At a constant speed and straight ahead this is
//! one with a translation along the travel; the translation path holds that direction while the
//! offset is estimated (see `decide::translation`), so the offset takes it.

use nalgebra::{UnitQuaternion, Vector3};

use crate::cells::CellHistory;
use crate::geometry::{Intrinsics, Pose, Projection};
use crate::score::{Stage, WindowFrame};

/// Cells 1 ms apart: at KITTI's 11 m/s a point moves 1.1 cm a millisecond, half the translation
/// lattice's step, where a frame's lines still tell neighbouring cells apart.
pub const STEP_S: f64 = 0.001;
/// Cells on each side of the current offset: ±12 ms, ±13 cm of travel at 11 m/s, past the
/// translation's own cells; an optimum beyond is reached in steps (see [`TimeOffsetProfile::proposal`]).
pub const HALF_CELLS: usize = 12;

/// The offsets about the current one and their scores over the last frames.
pub struct TimeOffsetProfile {
    history: CellHistory,
}

/// A proposed change of the offset and its paired margin over the current one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimeOffsetProposal {
    /// Seconds to add to the current offset.
    pub shift_s: f64,
    /// Mean per-frame gain over the kept frames, in its standard errors.
    pub z: f64,
}

impl TimeOffsetProfile {
    /// Keeping `rows` frames (0: off).
    pub fn new(rows: usize) -> Self {
        TimeOffsetProfile {
            history: CellHistory::new(2 * HALF_CELLS + 1, rows),
        }
    }

    /// Forget the evidence: the offset or the extrinsic changed, so the cells no longer sit where
    /// the frames were scored.
    pub fn restart(&mut self) {
        self.history.restart();
    }

    /// Score `frame` (its thin map, under `published`) at every offset, the vehicle moving at
    /// `velocity` (LiDAR frame: metres and a rotation vector per second, the motion that maps this
    /// scan's points into the previous scan's frame, over its duration).
    pub fn observe(
        &mut self,
        frame: &WindowFrame,
        k: &Intrinsics,
        published: &Pose,
        alpha: f32,
        velocity: (Vector3<f64>, Vector3<f64>),
    ) {
        self.history.push(|i| {
            let p = published * moved_by(velocity, cell_offset(i));
            frame.score(&Projection::new(k, &p), Stage::Fine, alpha)
        });
    }

    /// The best offset over the kept frames, when there are at least `min_frames` and they prefer
    /// it to the current one by `z` standard errors of their paired differences. A best cell on the
    /// rim is proposed too: the offset walks there and the cells are centred anew.
    pub fn proposal(&self, min_frames: usize, z: f64) -> Option<TimeOffsetProposal> {
        if self.history.len() < min_frames.max(2) {
            return None;
        }
        let sum = self.history.sums();
        // Ties keep the current offset.
        let mut best = HALF_CELLS;
        for (i, &s) in sum.iter().enumerate() {
            if s > sum[best] {
                best = i;
            }
        }
        if best == HALF_CELLS {
            return None;
        }
        let margin = self.history.margin(best, HALF_CELLS);
        (margin >= z).then_some(TimeOffsetProposal {
            shift_s: cell_offset(best),
            z: margin,
        })
    }
}

/// Seconds from the current offset to cell `i`.
fn cell_offset(i: usize) -> f64 {
    (i as f64 - HALF_CELLS as f64) * STEP_S
}

/// What de-skewing to `δ` seconds later does to points already de-skewed to the current offset: the
/// sensor's pose `δ` later, inverted (to first order in `δ`, as the de-skew itself).
fn moved_by((v, w): (Vector3<f64>, Vector3<f64>), delta_s: f64) -> Pose {
    Pose::from_parts(
        (-v * delta_s).into(),
        UnitQuaternion::from_scaled_axis(-w * delta_s),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::score::fixtures::{K, poles_and_rails};

    /// Poles and rails at 5 m to 25 m in front of a camera at the LiDAR's place, the maps drawn
    /// where they project; the points are those of a sensor that de-skewed its sweep to `late_s`
    /// after the image showed, the vehicle driving at `speed` (m/s, camera z) and turning at `turn`
    /// (rad/s about the camera's y).
    fn frame(late_s: f64, velocity: (Vector3<f64>, Vector3<f64>), j: usize) -> WindowFrame {
        let poles = [
            (-3.0, 5.0),
            (2.8, 7.0),
            (-6.0, 25.0),
            (2.0, 15.0),
            (7.0, 25.0),
        ];
        let rails = [(-0.5, 6.0), (0.8, 5.0), (-3.0, 25.0), (2.0, 12.0)];
        let mut f = poles_and_rails(&K, &poles, &rails, 4000);
        // Where the points are when de-skewed `late_s` too late: moved as the cells move them.
        let m = moved_by(velocity, late_s);
        let every = j % 3 + 1;
        for s in (0..60).step_by(every) {
            let s = s as f64 / 60.0 - 0.5;
            for &(x, z) in &poles {
                let p = m * nalgebra::Point3::new(x, s * 0.4 * z, z);
                f.vertical.push([p.x as f32, p.y as f32, p.z as f32]);
            }
            for &(y, z) in &rails {
                let p = m * nalgebra::Point3::new(s * 1.2 * z, y, z);
                f.horizontal.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
        f
    }

    fn observed(late_s: f64, velocity: (Vector3<f64>, Vector3<f64>)) -> TimeOffsetProfile {
        let mut profile = TimeOffsetProfile::new(40);
        for j in 0..12 {
            profile.observe(
                &frame(late_s, velocity, j),
                &K,
                &Pose::identity(),
                0.65,
                velocity,
            );
        }
        profile
    }

    #[test]
    fn a_cell_moves_points_as_the_de_skew_to_that_offset_does() {
        use crate::lidar_features::{LidarConfig, LidarFeatures, LineCloud};
        // 11 m/s forward (LiDAR x) and 20°/s of yaw, over a 0.1 s sweep.
        let motion = Pose::from_parts(
            Vector3::new(1.1, 0.0, 0.0).into(),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.035)),
        );
        let velocity = (
            motion.translation.vector / 0.1,
            motion.rotation.scaled_axis() / 0.1,
        );
        let deskewed = |delay_s: f64| {
            let cfg = LidarConfig {
                image_delay_s: delay_s,
                ..LidarConfig::default()
            };
            let mut cloud = LineCloud::with_capacity(8);
            for p in [[10.0, 2.0, 0.5], [20.0, -5.0, 1.0], [6.0, 0.3, -1.0]] {
                cloud.horizontal.push(p);
            }
            LidarFeatures::new(cfg, 8).deskew(&mut cloud, &motion, 0.1, 10.0, 0.0);
            cloud.horizontal
        };
        let (now, later) = (deskewed(0.005), deskewed(0.008));
        let m = moved_by(velocity, 0.003);
        for i in 0..now.len() {
            let p = m * nalgebra::Point3::new(now.x[i] as f64, now.y[i] as f64, now.z[i] as f64);
            let d = (p - nalgebra::Point3::new(
                later.x[i] as f64,
                later.y[i] as f64,
                later.z[i] as f64,
            ))
            .norm();
            // 3.3 cm of travel in 3 ms; first order leaves well under a millimetre.
            assert!(d < 5e-4, "point {i}: {d} m from the de-skew's");
        }
    }

    #[test]
    fn an_offset_is_found_from_the_travel_and_from_the_turn() {
        let driving = (Vector3::new(0.0, 0.0, 11.0), Vector3::zeros());
        let turning = (Vector3::zeros(), Vector3::new(0.0, 0.4, 0.0));
        for (velocity, late_ms) in [(driving, 6.0), (driving, -4.0), (turning, 5.0)] {
            let p = observed(late_ms * 1e-3, velocity)
                .proposal(10, 3.0)
                .unwrap_or_else(|| panic!("{late_ms} ms late at {velocity:?}: no proposal"));
            // The points de-skewed too late are put back by an offset that much earlier.
            assert!(
                (p.shift_s * 1e3 + late_ms).abs() < 0.51,
                "{late_ms} ms late at {velocity:?}: proposed {:+.1} ms",
                p.shift_s * 1e3
            );
        }
    }

    #[test]
    fn at_the_right_offset_or_at_rest_nothing_is_proposed() {
        let driving = (Vector3::new(0.0, 0.0, 11.0), Vector3::zeros());
        assert!(observed(0.0, driving).proposal(10, 3.0).is_none());
        // At rest every offset scores alike.
        let still = (Vector3::zeros(), Vector3::zeros());
        assert!(observed(0.006, still).proposal(10, 3.0).is_none());
        // Fewer frames than asked: nothing yet.
        assert!(observed(0.006, driving).proposal(13, 3.0).is_none());
    }

    #[test]
    fn an_offset_past_the_cells_is_walked_towards() {
        let driving = (Vector3::new(0.0, 0.0, 11.0), Vector3::zeros());
        let p = observed(0.020, driving)
            .proposal(10, 3.0)
            .expect("the rim cell is proposed");
        assert!(
            (p.shift_s + HALF_CELLS as f64 * STEP_S).abs() < 1e-12,
            "{p:?}"
        );
    }
}
