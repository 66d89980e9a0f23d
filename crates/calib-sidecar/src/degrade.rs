//! Degrade instead of queueing. While the budget runs at full rate (the verdict unsettled, the rig
//! perhaps miscalibrated) every frame is judged, and a stale extrinsic is worth less than a
//! slightly coarser fresh one: when judged frames take longer than the scans' interval, so that
//! the next scan would wait (and the worker's queue of one would drop the one before it), the image
//! stage drops to [`Detail::Coarse`]. While the verdict says calibrated the budget judges a frame
//! now and then, and a late full-detail verdict is worth more than a coarse one: nothing is
//! degraded then. Times are passed in; nothing here reads a clock.

use calib_core::Detail;

// A quarter weight on the newest frame, as the shedder's: a load that comes or goes shows within a
// few frames, and one slow frame does not.
use crate::shedding::running_estimate;

/// A coarse frame's update over a full one's: `calib-update-bench --loops 2`, total update p50
/// 34.2 ms with `--set lsd_scale=0.5` against 56.2 ms. A coarse frame that takes less than this
/// share of the interval leaves room for a full one.
pub const COARSE_SHARE: f64 = 0.6;

/// Scans further apart than this are a gap in the input, not its rate.
const MAX_INTERVAL_US: f64 = 1e6;

#[derive(Clone, Debug, Default)]
pub struct Degrader {
    /// The scans' interval (µs), a running estimate.
    interval_us: Option<f64>,
    /// The last scan seen: capture time (ns) and sequence number.
    last: Option<(u64, u64)>,
    /// Scan published → extrinsic published (µs) of the judged frames at the current detail, a
    /// running estimate; restarted when the detail changes.
    took_us: Option<f64>,
    detail: Detail,
}

impl Degrader {
    pub fn new() -> Self {
        Self::default()
    }

    /// A scan came to the worker, captured at `capture_ns`, its sequence number `sequence`: the
    /// time per sequence step, so that scans dropped on the way (under the very load this is for)
    /// do not stretch the interval.
    pub fn scan(&mut self, capture_ns: u64, sequence: u64) {
        if let Some((t, seq)) = self.last
            && capture_ns > t
            && sequence > seq
        {
            let dt = (capture_ns - t) as f64 / 1e3 / (sequence - seq) as f64;
            if dt <= MAX_INTERVAL_US {
                self.interval_us = Some(running_estimate(self.interval_us, dt));
            }
        }
        self.last = Some((capture_ns, sequence));
    }

    /// A judged frame took `took_us` from its scan's publication to its extrinsic's.
    pub fn record(&mut self, took_us: u64) {
        self.took_us = Some(running_estimate(self.took_us, took_us as f64));
    }

    /// The detail of the next judged frame; `steady`: the budget applies (the verdict calibrated).
    pub fn detail(&mut self, steady: bool) -> Detail {
        // Both ways on the running estimate, so that one slow frame is not a load. Switching to
        // coarse on the first slow frame was tried and not shown better (docs/experiments.md).
        let next = match (steady, self.interval_us, self.took_us) {
            (true, ..) => Detail::Full,
            (false, Some(interval), Some(took)) => match self.detail {
                Detail::Full if took > interval => Detail::Coarse,
                Detail::Coarse if took < COARSE_SHARE * interval => Detail::Full,
                d => d,
            },
            _ => self.detail,
        };
        if next != self.detail {
            self.detail = next;
            self.took_us = None;
        }
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` judged frames at 10 Hz from `start`, each taking `took(detail)` µs; the details used.
    fn run(
        d: &mut Degrader,
        start: u64,
        n: u64,
        steady: bool,
        took: impl Fn(Detail) -> u64,
    ) -> Vec<Detail> {
        (start..start + n)
            .map(|f| {
                d.scan(f * 100_000_000, f);
                let detail = d.detail(steady);
                d.record(took(detail));
                detail
            })
            .collect()
    }

    #[test]
    fn frames_slower_than_the_scans_go_coarse_and_come_back_when_the_load_goes() {
        let mut d = Degrader::new();
        // Unloaded: 60 ms a full frame, within the 100 ms interval.
        assert!(
            run(&mut d, 0, 20, false, |_| 60_000)
                .iter()
                .all(|&x| x == Detail::Full)
        );
        // Loaded: 150 ms full, 90 ms coarse. Coarse within a few frames, for as long as the load
        // lasts.
        let loaded = run(&mut d, 20, 20, false, |x| match x {
            Detail::Full => 150_000,
            Detail::Coarse => 90_000,
        });
        let switched = loaded.iter().position(|&x| x == Detail::Coarse);
        assert!(switched.is_some_and(|i| i <= 3), "{loaded:?}");
        let switched = switched.unwrap_or(0);
        assert!(
            loaded[switched..].iter().all(|&x| x == Detail::Coarse),
            "{loaded:?}"
        );
        // The load gone: coarse frames take 35 ms, and full detail returns for good.
        let after = run(&mut d, 40, 20, false, |x| match x {
            Detail::Full => 60_000,
            Detail::Coarse => 35_000,
        });
        let back = after.iter().position(|&x| x == Detail::Full);
        assert!(back.is_some_and(|i| i <= 5), "{after:?}");
        assert!(
            after[back.unwrap()..].iter().all(|&x| x == Detail::Full),
            "{after:?}"
        );
    }

    #[test]
    fn one_slow_frame_is_not_a_load() {
        let mut d = Degrader::new();
        run(&mut d, 0, 10, false, |_| 60_000);
        d.scan(1_000_000_000, 10);
        assert_eq!(d.detail(false), Detail::Full);
        d.record(180_000);
        let next = run(&mut d, 11, 5, false, |_| 60_000);
        assert!(next.iter().all(|&x| x == Detail::Full), "{next:?}");
    }

    #[test]
    fn a_calibrated_rig_is_judged_at_full_detail_however_late() {
        let mut d = Degrader::new();
        let steady = run(&mut d, 0, 20, true, |_| 250_000);
        assert!(steady.iter().all(|&x| x == Detail::Full));
        // The verdict unsettled under the same load: coarse at once.
        assert_eq!(run(&mut d, 20, 1, false, |_| 250_000), [Detail::Coarse]);
    }

    #[test]
    fn scans_dropped_on_the_way_do_not_stretch_the_interval() {
        let mut d = Degrader::new();
        // Every other scan reaches the worker.
        for f in (0..20).step_by(2) {
            d.scan(f * 100_000_000, f);
        }
        assert!((d.interval_us.unwrap() - 100_000.0).abs() < 1.0);
    }

    #[test]
    fn a_gap_in_the_input_is_not_its_rate() {
        let mut d = Degrader::new();
        run(&mut d, 0, 5, false, |_| 60_000);
        // 5 s without scans (the sensor paused: its sequence goes on by one), then the same 10 Hz.
        d.scan(5_400_000_000, 5);
        assert_eq!(d.detail(false), Detail::Full);
        d.scan(5_500_000_000, 6);
        d.record(60_000);
        assert_eq!(d.detail(false), Detail::Full, "{:?}", d.interval_us);
        assert!((d.interval_us.unwrap() - 100_000.0).abs() < 1.0);
    }
}
