//! Per-frame update latency of the daemon, by stage, and the counters that go with it; written as JSON
//! by `calibrator-daemon --latency-report FILE` on exit.

use hdrhistogram::Histogram;
use serde::Serialize;

/// Stages of one update, in microseconds.
#[derive(Clone, Copy, Debug, Default)]
pub struct StageTimes {
    /// LiDAR scan published → the worker starts on it (transport, pairing, queueing).
    pub wait_us: u64,
    /// Image and LiDAR features, NDT, local map (the LiDAR stage alone when the image stage ran
    /// ahead, before the scan arrived: that time is in [`Latency::record_lines_ahead`]).
    pub features_us: u64,
    /// Window, detection, adaptive search, gate.
    pub search_us: u64,
    /// Building, sending and announcing the extrinsics message.
    pub publish_us: u64,
    /// LiDAR scan published → extrinsics published.
    pub total_us: u64,
}

/// What happened to frames, counted.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Counters {
    pub camera_frames_received: u64,
    pub scans_received: u64,
    /// Of those, scans with per-point times (they de-skew the sweep, not the sweep model).
    pub scans_timed: u64,
    /// Pairs processed by the estimator.
    pub frames_processed: u64,
    /// Pairs dropped because the worker was busy and a newer pair arrived (drop-oldest).
    pub dropped_under_pressure: u64,
    /// Pairs skipped before any work because they had waited too long to meet the update deadline
    /// (`[daemon] update_deadline_ms`).
    pub shed_late: u64,
    /// Sequence gaps: samples the transport overwrote before the daemon read them (safe overflow) or
    /// the producer never sent.
    pub lost_in_transport: u64,
    /// Frames refused by header validation or the estimator (bad layout, NaN points, wrong size…).
    pub rejected: u64,
    /// Scans with no camera frame within the pairing tolerance.
    pub unpaired_scans: u64,
    /// Processed pairs whose image was worked on before their scan arrived (its line segments, or
    /// the whole image stage when the scan came late).
    pub images_prepared_ahead: u64,
    /// Processed frames whose refinement took the climb run between frames, after the frame before
    /// was published.
    pub refinements_climbed_ahead: u64,
    /// Sequence numbers going backwards or repeating (a restarted producer, a replay seam).
    pub sequence_resets: u64,
    pub extrinsics_published: u64,
    pub accepted_updates: u64,
    pub state_write_failures: u64,
    pub producer_deaths_seen: u64,
    /// Frames that went through the LiDAR stage and its odometry only, the CPU budget not
    /// paying for the image stage and search (a held extrinsic was published for them).
    pub frames_lidar_only: u64,
    /// Of those, the frames that got the odometry alone (no line points).
    pub frames_odometry_only: u64,
    /// Judged frames whose image stage ran at [`calib_core::Detail::Coarse`]: frames at full rate
    /// were taking longer than the scans' interval (see [`crate::degrade`]).
    pub frames_coarse: u64,
}

pub struct Latency {
    wait: Histogram<u64>,
    features: Histogram<u64>,
    search: Histogram<u64>,
    publish: Histogram<u64>,
    total: Histogram<u64>,
    lines_ahead: Histogram<u64>,
    refine_ahead: Histogram<u64>,
    rss_start_kib: Option<u64>,
    rss_last_kib: Option<u64>,
    rss_max_kib: u64,
    /// (wall ns, process CPU s) at the first frame handled and at the last, and the frames between.
    cpu_first: Option<(u64, f64)>,
    cpu_last: Option<(u64, f64)>,
    cpu_frames: u64,
    /// The same from the first frame the CPU budget applied to.
    steady_first: Option<(u64, f64)>,
    steady_frames: u64,
}

/// The CPU the daemon spent (all threads, user + system), from the first frame to the last.
#[derive(Serialize)]
pub struct CpuReport {
    pub ms_per_frame: f64,
    /// CPU seconds per wall second: cores.
    pub cores: f64,
    pub frames: u64,
    /// From the first frame the budget applied to (the verdict settled) to the last, stretches at
    /// full rate after a correction included: with nothing drifting, what the budget promises.
    pub steady_ms_per_frame: Option<f64>,
    pub steady_cores: Option<f64>,
    pub steady_frames: u64,
}

#[derive(Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Percentiles {
    /// Of a histogram of microseconds.
    pub fn of(h: &Histogram<u64>) -> Self {
        Percentiles {
            count: h.len(),
            p50_ms: h.value_at_quantile(0.5) as f64 / 1e3,
            p90_ms: h.value_at_quantile(0.9) as f64 / 1e3,
            p99_ms: h.value_at_quantile(0.99) as f64 / 1e3,
            max_ms: h.max() as f64 / 1e3,
        }
    }
}

#[derive(Serialize)]
pub struct LatencyReport {
    /// LiDAR publish → extrinsics publish.
    pub update: Percentiles,
    pub wait: Percentiles,
    pub features: Percentiles,
    pub search: Percentiles,
    pub publish: Percentiles,
    /// Camera frame taken → its scan taken, for frames whose line segments were found while their
    /// scan was still to come (not part of `update`, which starts at the scan's publish).
    pub lines_ahead: Percentiles,
    /// The next frame's refinement climb, run once a frame's extrinsic is published (not part of
    /// `update`; a next frame that arrives meanwhile waits, which its `wait` shows).
    pub refine_ahead: Percentiles,
    pub counters: Counters,
    /// Resident memory of the daemon after the first and the last processed frame, and the largest
    /// seen (sampled every frame), KiB.
    pub rss_first_frame_kib: Option<u64>,
    pub rss_last_frame_kib: Option<u64>,
    pub rss_max_kib: u64,
    pub cpu: Option<CpuReport>,
}

/// A latency histogram in microseconds: 1 µs .. 100 s at 3 significant digits, sized once here.
pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 100_000_000, 3).expect("constant histogram bounds are valid")
}

impl Default for Latency {
    fn default() -> Self {
        Self::new()
    }
}

impl Latency {
    pub fn new() -> Self {
        Latency {
            wait: histogram(),
            features: histogram(),
            search: histogram(),
            publish: histogram(),
            total: histogram(),
            lines_ahead: histogram(),
            refine_ahead: histogram(),
            rss_start_kib: None,
            rss_last_kib: None,
            rss_max_kib: 0,
            cpu_first: None,
            cpu_last: None,
            cpu_frames: 0,
            steady_first: None,
            steady_frames: 0,
        }
    }

    /// A frame (full or LiDAR-only) handled by `now_ns`, the process's CPU time `cpu_s` then,
    /// `steady`: whether the CPU budget applies.
    pub fn record_cpu(&mut self, now_ns: u64, cpu_s: f64, steady: bool) {
        match self.steady_first {
            None if steady => self.steady_first = Some((now_ns, cpu_s)),
            None => {}
            Some(_) => self.steady_frames += 1,
        }
        if self.cpu_first.is_none() {
            self.cpu_first = Some((now_ns, cpu_s));
        } else {
            self.cpu_frames += 1;
        }
        self.cpu_last = Some((now_ns, cpu_s));
    }

    pub fn record(&mut self, t: &StageTimes) {
        let rec = |h: &mut Histogram<u64>, v: u64| h.saturating_record(v.max(1));
        rec(&mut self.wait, t.wait_us);
        rec(&mut self.features, t.features_us);
        rec(&mut self.search, t.search_us);
        rec(&mut self.publish, t.publish_us);
        rec(&mut self.total, t.total_us);
        if let Some(rss) = rss_kib() {
            self.rss_start_kib.get_or_insert(rss);
            self.rss_last_kib = Some(rss);
            self.rss_max_kib = self.rss_max_kib.max(rss);
        }
    }

    /// How long a frame's line segments were worked on before its scan came.
    pub fn record_lines_ahead(&mut self, us: u64) {
        self.lines_ahead.saturating_record(us.max(1));
    }

    /// How long the next frame's refinement climb took, between frames.
    pub fn record_refine_ahead(&mut self, us: u64) {
        self.refine_ahead.saturating_record(us.max(1));
    }

    pub fn report(&self, counters: Counters) -> LatencyReport {
        let p = Percentiles::of;
        LatencyReport {
            update: p(&self.total),
            wait: p(&self.wait),
            features: p(&self.features),
            search: p(&self.search),
            publish: p(&self.publish),
            lines_ahead: p(&self.lines_ahead),
            refine_ahead: p(&self.refine_ahead),
            counters,
            rss_first_frame_kib: self.rss_start_kib,
            rss_last_frame_kib: self.rss_last_kib,
            rss_max_kib: self.rss_max_kib,
            cpu: match (self.cpu_first, self.cpu_last) {
                (Some((t0, c0)), Some((t1, c1))) if self.cpu_frames > 0 && t1 > t0 => {
                    let steady = self.steady_first.filter(|_| self.steady_frames > 0);
                    Some(CpuReport {
                        ms_per_frame: (c1 - c0) * 1e3 / self.cpu_frames as f64,
                        cores: (c1 - c0) / ((t1 - t0) as f64 * 1e-9),
                        frames: self.cpu_frames,
                        steady_ms_per_frame: steady
                            .map(|(_, c)| (c1 - c) * 1e3 / self.steady_frames as f64),
                        steady_cores: steady
                            .map(|(t, c)| (c1 - c) / (t1.saturating_sub(t).max(1) as f64 * 1e-9)),
                        steady_frames: self.steady_frames,
                    })
                }
                _ => None,
            },
        }
    }
}

/// CPU time of this process so far, user + system, all threads (seconds; 0 if unavailable).
pub fn process_cpu_s() -> f64 {
    use nix::sys::resource::{UsageWho, getrusage};
    let Ok(u) = getrusage(UsageWho::RUSAGE_SELF) else {
        return 0.0;
    };
    let s = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 * 1e-6;
    s(u.user_time()) + s(u.system_time())
}

/// Resident set size of this process (Linux `/proc/self/status`).
pub fn rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}
