//! The daemon's CPU budget (`[daemon] cpu_budget`, in cores): while the verdict says calibrated, the
//! full image stage and search run only on as many frames as the budget pays for; every scan still
//! goes through the LiDAR odometry, which sees a mount that jumps on its own frame. The scans just
//! before a full frame also get their line points, so that its local map merges as many scans as at
//! full rate.
//!
//! A token bucket of CPU seconds: it fills at `cores` CPU seconds per second of wall time, every
//! CPU second the process spent (all threads) is taken out of it, and a full frame is run when the
//! bucket holds what full frames have been costing. So the promise is kept on average over any
//! stretch longer than a few full frames, whatever the frames cost. Times are passed in; nothing
//! here reads a clock.

/// Calibrated full frames in a row before frames are skipped: the three windows a window
/// correction needs (`window` × `persist_windows` = 9 frames) all agree with the extrinsic.
pub const SETTLE_FRAMES: usize = 9;

/// The longest the image goes unlooked at, whatever the budget (then the lead-in scans with line
/// points, and the full frame): a drift the odometry cannot see (a
/// slow one) still meets the image's window path, whose three disjoint windows then span 9 such
/// gaps. When the LiDAR stage alone costs more than the budget, this is the cadence, and the
/// budget is exceeded by one full frame per gap.
pub const MAX_GAP_NS: u64 = 2_000_000_000;

/// What a frame gets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Work {
    /// Image stage, LiDAR stage, search: the frame is judged.
    Full,
    /// The LiDAR stage (odometry and line points): a scan the next full frame's local map merges.
    Lines,
    /// The odometry alone: the jump check.
    Odometry,
}

#[derive(Clone, Debug)]
pub struct CpuBudget {
    cores: f64,
    tokens_s: f64,
    /// The last `charge`: wall time (ns) and the process's CPU time then (s).
    last: Option<(u64, f64)>,
    /// What a full frame costs, CPU seconds, smoothed over the last few.
    full_cost_s: f64,
    calibrated_run: usize,
    /// Wall time (ns) of the last full frame.
    last_full_ns: Option<u64>,
    now_ns: u64,
    /// Scans with line points a full frame's local map merges besides its own.
    lead_in: usize,
    /// [`Work::Lines`] frames given since the budget last called for a full frame.
    led_in: usize,
}

impl CpuBudget {
    /// `cores` ≤ 0: no budget, every frame is a full frame. `local_map_scans`: the scans a local
    /// map merges.
    pub fn new(cores: f64, local_map_scans: usize) -> Self {
        CpuBudget {
            cores,
            tokens_s: 0.0,
            last: None,
            // Replaced by the first measurement; a KITTI frame's full update is about this.
            full_cost_s: 0.08,
            calibrated_run: 0,
            last_full_ns: None,
            now_ns: 0,
            lead_in: local_map_scans.saturating_sub(1),
            led_in: 0,
        }
    }

    pub fn enabled(&self) -> bool {
        self.cores > 0.0
    }

    /// Whether the budget applies now: the verdict has said calibrated on the last
    /// [`SETTLE_FRAMES`] full frames.
    pub fn steady(&self) -> bool {
        self.enabled() && self.calibrated_run >= SETTLE_FRAMES
    }

    /// Whether the budget calls for a full frame: it holds what one costs, or the image has gone
    /// unlooked at for [`MAX_GAP_NS`].
    fn due(&self) -> bool {
        let overdue = self
            .last_full_ns
            .is_none_or(|t| self.now_ns.saturating_sub(t) >= MAX_GAP_NS);
        self.tokens_s >= self.full_cost_s || overdue
    }

    /// Whether the next frame will be a full one (an image worth working on ahead of its scan).
    pub fn next_is_full(&self) -> bool {
        !self.steady() || (self.due() && self.led_in >= self.lead_in)
    }

    /// The next frame's work; call once a frame.
    pub fn plan(&mut self) -> Work {
        if !self.steady() {
            return Work::Full;
        }
        if !self.due() {
            self.led_in = 0;
            return Work::Odometry;
        }
        if self.led_in < self.lead_in {
            self.led_in += 1;
            return Work::Lines;
        }
        self.led_in = 0;
        Work::Full
    }

    /// Account for the time since the last call: `now_ns` wall, `cpu_s` the process's CPU time so
    /// far (user + system, all threads).
    pub fn charge(&mut self, now_ns: u64, cpu_s: f64) {
        if let Some((t, c)) = self.last {
            let wall_s = now_ns.saturating_sub(t) as f64 * 1e-9;
            self.tokens_s += self.cores * wall_s - (cpu_s - c).max(0.0);
            // Saved up while nothing arrived, or while frames ran at full rate: at most two full
            // frames' worth, so that a budget never turns into a burst at the cores' expense.
            self.tokens_s = self.tokens_s.min(2.0 * self.full_cost_s);
            if !self.steady() {
                // Full rate does not go into debt: the bucket starts level when the budget
                // applies again.
                self.tokens_s = self.tokens_s.max(0.0);
            }
        }
        self.last = Some((now_ns, cpu_s));
        self.now_ns = now_ns;
    }

    /// After a full frame: what it cost (CPU seconds) and whether its verdict was calibrated.
    pub fn full_frame(&mut self, cost_s: f64, calibrated: bool) {
        self.last_full_ns = Some(self.now_ns);
        if cost_s > 0.0 {
            self.full_cost_s = 0.75 * self.full_cost_s + 0.25 * cost_s;
        }
        self.calibrated_run = if calibrated {
            self.calibrated_run + 1
        } else {
            0
        };
    }

    /// The odometry saw the mount move: full rate until the verdict settles again.
    pub fn alarm(&mut self) {
        self.calibrated_run = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames at 10 Hz: a full one costs 80 ms CPU, one with line points 15 ms, the odometry
    /// alone 10 ms; frames continue the clock of the ones before. The share of full frames and the
    /// CPU per frame over `n` frames.
    fn simulate(b: &mut CpuBudget, n: usize) -> (f64, f64) {
        let (mut cpu, mut full) = (b.last.map_or(0.0, |l| l.1), 0usize);
        let start = b.last.map_or(0, |l| l.0 / 100_000_000 + 1);
        let cpu0 = cpu;
        let mut lines_before = 0;
        for f in start..start + n as u64 {
            b.charge(f * 100_000_000, cpu);
            match b.plan() {
                Work::Full => {
                    if b.steady() {
                        assert_eq!(lines_before, 2, "a full frame's local map lacks scans");
                    }
                    cpu += 0.08;
                    full += 1;
                    b.full_frame(0.08, true);
                    lines_before = 0;
                }
                Work::Lines => {
                    cpu += 0.015;
                    lines_before += 1;
                }
                Work::Odometry => {
                    cpu += 0.01;
                    lines_before = 0;
                }
            }
        }
        (full as f64 / n as f64, (cpu - cpu0) / n as f64)
    }

    #[test]
    fn the_budget_is_kept_once_the_verdict_settles() {
        let mut b = CpuBudget::new(0.15, 3);
        let (_, _) = simulate(&mut b, SETTLE_FRAMES);
        assert!(b.steady());
        let (share, cpu_per_frame) = simulate(&mut b, 1000);
        // 0.15 core at 10 Hz is 15 ms a frame: 10 ms of odometry, the rest buys a full frame (and
        // the two scans with line points before it) about every 18 frames.
        assert!((cpu_per_frame - 0.015).abs() < 0.001, "{cpu_per_frame}");
        assert!(share > 0.045 && share < 0.07, "{share}");
    }

    #[test]
    fn the_image_is_looked_at_every_two_seconds_even_when_the_lidar_alone_costs_more() {
        let mut b = CpuBudget::new(0.05, 3);
        simulate(&mut b, SETTLE_FRAMES);
        let (share, _) = simulate(&mut b, 1000);
        // 10 ms a frame of odometry is twice the budget: a full frame 2 s after the last and the
        // two scans with line points before it, 1 in 22.
        assert!((share - 1.0 / 22.0).abs() < 0.003, "{share}");
    }

    #[test]
    fn a_miscalibrated_verdict_or_a_jump_runs_every_frame() {
        let mut b = CpuBudget::new(0.15, 3);
        simulate(&mut b, 100);
        b.full_frame(0.08, false);
        assert!(!b.steady() && b.next_is_full() && b.plan() == Work::Full);
        simulate(&mut b, 100);
        b.alarm();
        assert_eq!(b.plan(), Work::Full);
        // No budget: always full.
        let mut off = CpuBudget::new(0.0, 3);
        let (share, _) = simulate(&mut off, 100);
        assert_eq!(share, 1.0);
    }
}
