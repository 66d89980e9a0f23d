//! Persistence of a window's correction: a mount that moved stays moved, while the optimum of a
//! few frames wanders with the scene as the car drives (on the validation stretch's 16-ring
//! variant, with nothing drifting, the 3-frame optimum's roll went +0.2°, −0.7°, −1.25° on three
//! consecutive frames). A correction the odometry did not see is taken only when the windows before
//! it, which share no frame with it, found the same one, and saw other views: at rest every window
//! sees the same scene, and their agreement is that scene's bias agreeing with itself (OpenCalib's
//! one frame looped as a vehicle at rest, a 1° roll offset: the windows agreed on a roll 1.64° off).

use crate::geometry::{Pose, pose_delta};

/// Frames of history: enough for 4 disjoint windows of 3 frames.
const LEN: usize = 16;

/// Travel (metres) over the windows' 9 frames that makes their views different by itself: far above
/// NDT's step at rest (millimetres); 9 frames at 10 Hz cover it from 2.2 m/s (8 km/h) on.
pub const MIN_TRAVEL_M: f64 = 2.0;

/// A frame shows a view of its own when the vehicle moved at the pace of [`MIN_TRAVEL_M`] over
/// `frames` frames, or when most of its line pixels are new (`line_overlap` below ½): along a
/// corridor NDT can see no travel (the synthetic street of seed 3: 2–3 cm a frame at 10 m/s), but
/// the image moves. At rest both fail: the same image has the same lines (overlap 1).
pub fn new_view(step_m: f64, line_overlap: f32, frames: usize) -> bool {
    step_m * frames.max(1) as f64 >= MIN_TRAVEL_M || line_overlap < 0.5
}

/// The window search's optimum of the last frames, newest last, as absolute extrinsics (`None`: the
/// search found nothing better than the published one, or the window straddled a mount jump).
pub struct Persistence {
    ring: [Option<Pose>; LEN],
    /// Each frame was a view of its own ([`new_view`]).
    fresh: [bool; LEN],
    len: usize,
    head: usize,
}

impl Default for Persistence {
    fn default() -> Self {
        Persistence {
            ring: [None; LEN],
            fresh: [false; LEN],
            len: 0,
            head: 0,
        }
    }
}

impl Persistence {
    /// Forget every optimum (the estimator was reset).
    pub fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
    }

    /// This frame's window optimum, and whether the frame was a view of its own.
    pub fn record(&mut self, optimum: Option<Pose>, fresh: bool) {
        self.ring[self.head] = optimum;
        self.fresh[self.head] = fresh;
        self.head = (self.head + 1) % LEN;
        self.len = (self.len + 1).min(LEN);
    }

    /// The mount moved by `l` (left, camera frame), as the odometry saw it: so did its optima.
    pub fn carry(&mut self, l: &Pose) {
        for p in self.ring.iter_mut().flatten() {
            *p = l * *p;
        }
    }

    /// The optima `lag`, `2·lag`, …, `(windows − 1)·lag` frames before this one exist and are within
    /// `tol_rad` of `candidate` in every rotation axis, and at least half the frames since the oldest
    /// of them were views of their own. `windows` ≤ 1: always.
    pub fn agrees(&self, candidate: &Pose, lag: usize, windows: usize, tol_rad: f64) -> bool {
        if windows <= 1 {
            return true;
        }
        let frames = ((windows - 1) * lag.max(1)).min(self.len);
        let fresh = (1..=frames)
            .filter(|&back| self.fresh[(self.head + LEN - back) % LEN])
            .count();
        if 2 * fresh < frames {
            return false;
        }
        (1..windows).all(|w| {
            let back = w * lag.max(1);
            if back > self.len {
                return false;
            }
            let slot = (self.head + LEN - back) % LEN;
            self.ring[slot].is_some_and(|p| {
                let d = pose_delta(&(candidate * p.inverse()));
                d.fixed_rows::<3>(0).amax() <= tol_rad
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Delta, perturb};

    fn rot(deg: [f64; 3]) -> Pose {
        let r = deg.map(f64::to_radians);
        perturb(
            &Pose::identity(),
            &Delta::new(r[0], r[1], r[2], 0.0, 0.0, 0.0),
        )
    }

    #[test]
    fn the_same_correction_in_disjoint_windows_agrees_and_a_wandering_one_does_not() {
        let tol = 0.3f64.to_radians();
        let mut steady = Persistence::default();
        for f in 0..7 {
            steady.record(Some(rot([-1.0 + 0.02 * f as f64, -1.1, 1.1])), true);
        }
        let now = rot([-0.9, -1.0, 1.2]);
        assert!(steady.agrees(&now, 3, 3, tol));
        assert!(steady.agrees(&now, 3, 1, tol));
        // Not enough history for a fourth window.
        assert!(!steady.agrees(&now, 3, 4, tol));

        let mut wander = Persistence::default();
        for roll in [0.2, -0.1, 0.0, -0.7, -0.6, -0.9, 0.1] {
            wander.record(Some(rot([0.3, 0.0, roll])), true);
        }
        assert!(!wander.agrees(&rot([0.3, 0.0, -1.25]), 3, 3, tol));

        // A window that found nothing breaks the agreement; a change clears the history.
        let mut gap = Persistence::default();
        for f in 0..7 {
            gap.record((f != 4).then(|| rot([-1.0, -1.1, 1.1])), true);
        }
        assert!(!gap.agrees(&now, 3, 3, tol));

        // Carried across a 0.5° mount jump, the optima agree with the jumped correction only.
        let l = rot([0.5, -0.5, 0.5]);
        let mut jumped = Persistence::default();
        for _ in 0..7 {
            jumped.record(Some(now), true);
        }
        jumped.carry(&l);
        assert!(jumped.agrees(&(l * now), 3, 3, tol));
        assert!(!jumped.agrees(&now, 3, 3, tol));
        steady.clear();
        assert!(!steady.agrees(&now, 3, 2, tol));

        // At rest the windows see one scene: no agreement counts.
        let mut parked = Persistence::default();
        for _ in 0..7 {
            parked.record(Some(now), false);
        }
        assert!(!parked.agrees(&now, 3, 3, tol));
        assert!(parked.agrees(&now, 3, 1, tol));
    }
}
