//! Load shedding at the door: a frame that has already waited so long that its update cannot end
//! within the deadline is skipped whole, before any work on it. Started anyway, it would end late
//! and hold up the frame after it, which then ends late too; skipped, the worker is free when the
//! next frame comes, and that one starts fresh. The estimator copes with the gap as with a dropped
//! frame (its odometry scales the motion by the time between the scans it saw).
//!
//! What it costs: the frames shed are evidence the estimator does not see. Through the sidecar,
//! with both cores taken, shedding at a 100 ms deadline lost about a twelfth of the frames where
//! running without it lost about a sixteenth (unpaired and dropped), and the published estimates
//! were worse in every pair of runs; the daemon therefore sheds only when configured to.

/// Whether to start on a frame, from how long it has waited and how long such frames have been
/// taking to process.
#[derive(Clone, Debug)]
pub struct Shedder {
    /// Scan published → extrinsic published; 0 never sheds.
    deadline_us: f64,
    /// Recent start → publish time of processed frames, by path: `[0]` with the image stage still
    /// to run, `[1]` with it done before the scan came (only the LiDAR stage and the search left).
    expected_us: [Option<f64>; 2],
    shed_last: bool,
}

/// Weight of the newest frame in the running estimate of a frame's processing time: a quarter, so
/// that a load that comes or goes shows within a few frames and one slow frame does not.
const NEWEST_WEIGHT: f64 = 0.25;

/// `old` moved toward `new` by a quarter of the difference; `new` when there is no estimate yet. The
/// daemon's per-frame time estimates (the shedder's, the degrader's) all run this way.
pub fn running_estimate(old: Option<f64>, new: f64) -> f64 {
    old.map_or(new, |o| o + NEWEST_WEIGHT * (new - o))
}

impl Shedder {
    pub fn new(deadline_ms: f64) -> Self {
        Shedder {
            deadline_us: deadline_ms.max(0.0) * 1e3,
            expected_us: [None; 2],
            shed_last: false,
        }
    }

    /// Start on a frame that has waited `waited_us` since its scan was published? Never sheds two
    /// frames in a row, so that a load under which no frame can meet the deadline still has every
    /// other frame processed (the deadline missed, but the estimate kept up); never sheds before a
    /// frame of its path has been measured.
    pub fn admit(&mut self, waited_us: u64, image_done: bool) -> bool {
        if self.deadline_us <= 0.0 || self.shed_last {
            self.shed_last = false;
            return true;
        }
        let late = self.expected_us[usize::from(image_done)]
            .is_some_and(|e| waited_us as f64 + e > self.deadline_us);
        self.shed_last = late;
        !late
    }

    /// A processed frame took `work_us` from its start to its extrinsic's publication.
    pub fn record(&mut self, work_us: u64, image_done: bool) {
        let e = &mut self.expected_us[usize::from(image_done)];
        let w = work_us as f64;
        *e = Some(running_estimate(*e, w));
    }

    /// The running estimate of a frame's processing time on the path, in µs.
    pub fn expected_us(&self, image_done: bool) -> Option<f64> {
        self.expected_us[usize::from(image_done)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_that_cannot_end_in_time_is_shed_and_the_next_is_not() {
        let mut s = Shedder::new(100.0);
        s.record(60_000, false);
        assert!(s.admit(30_000, false), "30 + 60 ms is within 100");
        assert!(!s.admit(50_000, false), "50 + 60 ms is not");
        // Right after a shed frame the next one starts whatever it waited.
        assert!(s.admit(90_000, false));
        assert!(!s.admit(45_000, false));
    }

    #[test]
    fn the_paths_are_estimated_apart() {
        let mut s = Shedder::new(100.0);
        s.record(80_000, false);
        s.record(20_000, true);
        assert!(
            !s.admit(30_000, false),
            "the image stage still to run: 30 + 80 ms"
        );
        assert!(
            s.admit(30_000, true),
            "the image stage done ahead: 30 + 20 ms"
        );
        assert_eq!(s.expected_us(true), Some(20_000.0));
    }

    #[test]
    fn nothing_is_shed_before_a_frame_was_measured_or_with_no_deadline() {
        let mut s = Shedder::new(100.0);
        assert!(s.admit(500_000, false));
        let mut off = Shedder::new(0.0);
        off.record(1_000_000, false);
        for _ in 0..4 {
            assert!(off.admit(1_000_000, false));
        }
    }

    #[test]
    fn the_estimate_follows_a_load_within_a_few_frames() {
        let mut s = Shedder::new(100.0);
        s.record(20_000, false);
        for _ in 0..6 {
            s.record(120_000, false);
        }
        let e = s.expected_us(false).expect("measured");
        assert!(e > 100_000.0 && e < 120_000.0, "{e}");
        // Under it, no frame can meet the deadline: every other one is processed.
        let admitted = (0..10).filter(|_| s.admit(1_000, false)).count();
        assert_eq!(admitted, 5);
    }
}
