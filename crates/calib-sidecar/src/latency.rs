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
}

#[derive(Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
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
}

fn histogram() -> Histogram<u64> {
    // 1 µs .. 100 s at 3 significant digits; sized once here.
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
        }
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
        let p = |h: &Histogram<u64>| Percentiles {
            count: h.len(),
            p50_ms: h.value_at_quantile(0.5) as f64 / 1e3,
            p90_ms: h.value_at_quantile(0.9) as f64 / 1e3,
            p99_ms: h.value_at_quantile(0.99) as f64 / 1e3,
            max_ms: h.max() as f64 / 1e3,
        };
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
        }
    }
}

/// Resident set size of this process (Linux `/proc/self/status`).
pub fn rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}
