//! report.json: per-frame records and the summary over frames `>= skip`.

use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct FrameRecord {
    pub frame: usize,
    pub source: String,
    /// The estimate published after this frame, row-major 4×4.
    #[serde(rename = "T_cam_lidar")]
    pub t_cam_lidar: Vec<f64>,
    /// The true extrinsic at this frame (`D · T_calib`), row-major 4×4.
    #[serde(rename = "T_true")]
    pub t_true: Vec<f64>,
    pub confidence: f64,
    pub state: String,
    pub stage: String,
    pub updated: bool,
    /// The test that published the change (`window`, `newest-frame`,
    /// `odometry-jump`, `refinement`), or null when the estimate was held.
    pub update: Option<String>,
    /// The verdict on the extrinsic in effect when the frame arrived (before this frame's update):
    /// the frame's evidence says it is wrong (`FrameReport::miscalibrated`).
    pub miscalibrated: bool,
    /// On a change: the mean per-axis rotation error (degrees) the replaced estimate has against this
    /// frame's truth, i.e. what holding it would have given.
    pub replaced_rot_err_mean_deg: Option<f64>,
    /// On a frame where the LiDAR odometry saw the mount jump: the rotation error (as
    /// `rot_err_deg`) of its proposal, the previous estimate moved by the jump.
    pub odometry_proposal_rot_err_deg: Option<Vec<f64>>,
    pub update_ms: f64,
    /// The next frame's refinement climb, run after this frame's estimate as the daemon runs it
    /// between frames (`Estimator::refine_ahead`); not part of `update_ms`.
    pub ahead_ms: f64,
    /// Rotation error about the camera x, y, z axes (degrees): rotation vector of `T_est · T_true⁻¹`.
    pub rot_err_deg: Vec<f64>,
    /// Geodesic angle of `T_est · T_true⁻¹` (degrees).
    pub rot_err_angle_deg: f64,
    /// Translation part of `T_est · T_true⁻¹` (metres).
    pub trans_err_m: Vec<f64>,
    /// The same errors for the starting calibration (what doing nothing would give).
    pub uncorrected_rot_err_deg: Vec<f64>,
    pub uncorrected_trans_err_m: Vec<f64>,
    /// Diagonal of the 6×6 covariance `[rx, ry, rz, tx, ty, tz]` (rad², m²).
    pub covariance_diag: Vec<f64>,
    pub points_h: usize,
    pub points_v: usize,
    pub segments: usize,
    /// NDT's iterations registering this scan onto the last (0: the local map started afresh).
    pub ndt_iterations: usize,
    /// The LiDAR-to-image time offset in effect after this frame (seconds): the rig's, or the
    /// estimate where the rig does not state it (`Estimator::time_offset_s`).
    pub time_offset_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub frames: usize,
    pub skip: usize,
    pub frames_counted: usize,
    /// Paper metric: mean over frames and axes of |per-axis rotation error| (degrees).
    pub rot_mean_deg: f64,
    /// Max over frames and axes of |per-axis rotation error| (degrees).
    pub rot_max_deg: f64,
    /// Geodesic rotation error: mean and max over frames (degrees).
    pub rot_angle_mean_deg: f64,
    pub rot_angle_max_deg: f64,
    /// Translation error norm: mean and max over frames (cm).
    pub trans_mean_cm: f64,
    pub trans_max_cm: f64,
    /// The same for the uncorrected calibration (doing nothing).
    pub uncorrected_rot_mean_deg: f64,
    pub uncorrected_rot_angle_mean_deg: f64,
    pub uncorrected_trans_mean_cm: f64,
    /// Per-frame update time over all frames (ms).
    pub update_ms_p50: f64,
    pub update_ms_p90: f64,
    pub update_ms_p99: f64,
    pub update_ms_max: f64,
    pub ahead_ms_p50: f64,
    pub ahead_ms_p99: f64,
    pub updates_published: usize,
    /// The LiDAR-to-image time offset after the last frame (seconds).
    pub time_offset_s: f64,
    /// Per publishing test, over the counted frames: how often it published and what its changes did.
    pub updates_by_source: std::collections::BTreeMap<String, SourceSummary>,
    pub states: std::collections::BTreeMap<String, usize>,
    /// Every drift event of the run: how soon a change followed it and the error until the next.
    pub events: Vec<EventSummary>,
    /// The counted events (frame `>= skip`) grouped by how soon a change followed: `"0"` (on the
    /// event's own frame), `"1"`, `"2"`, `"3+"`, `"none"` (not before the next event).
    pub events_by_reaction: std::collections::BTreeMap<String, ReactionSummary>,
}

/// One drift event and the frames it governs (up to the next event or the end of the run).
#[derive(Clone, Debug, Serialize)]
pub struct EventSummary {
    pub frame: usize,
    /// Frames from the event to the first published change (0: the event's own frame), or null when
    /// none came before the next event.
    pub frames_to_change: Option<usize>,
    pub frames: usize,
    /// Mean and max over the event's frames and axes of |per-axis rotation error| (degrees).
    pub rot_mean_deg: f64,
    pub rot_max_deg: f64,
}

/// Counted events that a change followed equally soon.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ReactionSummary {
    pub events: usize,
    pub frames: usize,
    /// Mean per-axis rotation error over all their frames (degrees).
    pub rot_mean_deg: f64,
}

/// What one publishing test's changes did, over the counted frames.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SourceSummary {
    pub count: usize,
    /// Changes whose new estimate has a larger mean per-axis rotation error than the one replaced.
    pub worse: usize,
    /// Mean per-axis rotation error (degrees) of the replaced estimates and of the new ones.
    pub replaced_rot_mean_deg: f64,
    pub new_rot_mean_deg: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    // Nearest rank: the smallest value with at least q of the samples at or below it.
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Mean over the three axes of |per-axis error|.
fn axis_mean(v: &[f64]) -> f64 {
    v.iter().map(|x| x.abs()).sum::<f64>() / 3.0
}

/// Largest |per-axis error|.
fn axis_max(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |a, x| a.max(x.abs()))
}

/// Per event, from the records (ordered by frame): the first change at or after it and its errors.
fn event_summaries(records: &[FrameRecord], events: &[usize]) -> Vec<EventSummary> {
    events
        .iter()
        .enumerate()
        .filter_map(|(i, &start)| {
            let end = events.get(i + 1).copied().unwrap_or(usize::MAX);
            let span: Vec<&FrameRecord> = records
                .iter()
                .filter(|r| r.frame >= start && r.frame < end)
                .collect();
            // An event at or past the last frame governs nothing.
            (!span.is_empty()).then(|| EventSummary {
                frame: start,
                frames_to_change: span.iter().find(|r| r.updated).map(|r| r.frame - start),
                frames: span.len(),
                rot_mean_deg: span.iter().map(|r| axis_mean(&r.rot_err_deg)).sum::<f64>()
                    / span.len() as f64,
                rot_max_deg: span
                    .iter()
                    .map(|r| axis_max(&r.rot_err_deg))
                    .fold(0.0, f64::max),
            })
        })
        .collect()
}

fn reaction_key(frames_to_change: Option<usize>) -> String {
    match frames_to_change {
        None => "none".into(),
        Some(d) if d >= 3 => "3+".into(),
        Some(d) => d.to_string(),
    }
}

impl Summary {
    /// The summary over frames `>= skip`; `events` are the drift event frames, ascending.
    pub fn compute(records: &[FrameRecord], skip: usize, events: &[usize]) -> Self {
        let counted: Vec<&FrameRecord> = records.iter().filter(|r| r.frame >= skip).collect();
        let n = counted.len().max(1) as f64;
        // Float sums start at −0.0; an empty selection reads better as 0.
        let n = if counted.is_empty() { f64::INFINITY } else { n };
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let angle = |v: &[f64]| norm(v);
        // A shed frame took no time: it is no update.
        let updates = || records.iter().filter(|r| r.state != "shed");
        let mut times: Vec<f64> = updates().map(|r| r.update_ms).collect();
        times.sort_by(f64::total_cmp);
        let mut ahead: Vec<f64> = updates().map(|r| r.ahead_ms).collect();
        ahead.sort_by(f64::total_cmp);
        let mut by_source = std::collections::BTreeMap::<String, SourceSummary>::new();
        for r in &counted {
            if let (Some(src), Some(replaced)) = (&r.update, r.replaced_rot_err_mean_deg) {
                let new = axis_mean(&r.rot_err_deg);
                let s = by_source.entry(src.clone()).or_default();
                s.count += 1;
                s.worse += usize::from(new > replaced);
                s.replaced_rot_mean_deg += replaced;
                s.new_rot_mean_deg += new;
            }
        }
        for s in by_source.values_mut() {
            s.replaced_rot_mean_deg /= s.count as f64;
            s.new_rot_mean_deg /= s.count as f64;
        }
        let events = event_summaries(records, events);
        let mut by_reaction = std::collections::BTreeMap::<String, ReactionSummary>::new();
        for e in events.iter().filter(|e| e.frame >= skip) {
            let g = by_reaction
                .entry(reaction_key(e.frames_to_change))
                .or_default();
            g.events += 1;
            g.frames += e.frames;
            g.rot_mean_deg += e.rot_mean_deg * e.frames as f64;
        }
        for g in by_reaction.values_mut() {
            g.rot_mean_deg /= g.frames as f64;
        }
        let mut states = std::collections::BTreeMap::new();
        for r in records {
            *states.entry(r.state.clone()).or_insert(0) += 1;
        }
        Summary {
            frames: records.len(),
            skip,
            frames_counted: counted.len(),
            rot_mean_deg: counted
                .iter()
                .map(|r| axis_mean(&r.rot_err_deg))
                .sum::<f64>()
                / n,
            rot_max_deg: counted
                .iter()
                .map(|r| axis_max(&r.rot_err_deg))
                .fold(0.0, f64::max),
            rot_angle_mean_deg: counted.iter().map(|r| r.rot_err_angle_deg).sum::<f64>() / n,
            rot_angle_max_deg: counted
                .iter()
                .map(|r| r.rot_err_angle_deg)
                .fold(0.0, f64::max),
            trans_mean_cm: counted.iter().map(|r| norm(&r.trans_err_m)).sum::<f64>() / n * 100.0,
            trans_max_cm: counted
                .iter()
                .map(|r| norm(&r.trans_err_m))
                .fold(0.0, f64::max)
                * 100.0,
            uncorrected_rot_mean_deg: counted
                .iter()
                .map(|r| axis_mean(&r.uncorrected_rot_err_deg))
                .sum::<f64>()
                / n,
            uncorrected_rot_angle_mean_deg: counted
                .iter()
                .map(|r| angle(&r.uncorrected_rot_err_deg))
                .sum::<f64>()
                / n,
            uncorrected_trans_mean_cm: counted
                .iter()
                .map(|r| norm(&r.uncorrected_trans_err_m))
                .sum::<f64>()
                / n
                * 100.0,
            update_ms_p50: percentile(&times, 0.5),
            update_ms_p90: percentile(&times, 0.9),
            update_ms_p99: percentile(&times, 0.99),
            update_ms_max: times.last().copied().unwrap_or(f64::NAN),
            ahead_ms_p50: percentile(&ahead, 0.5),
            ahead_ms_p99: percentile(&ahead, 0.99),
            updates_published: records.iter().filter(|r| r.updated).count(),
            time_offset_s: records.last().map_or(0.0, |r| r.time_offset_s),
            updates_by_source: by_source,
            states,
            events,
            events_by_reaction: by_reaction,
        }
    }

    pub fn print(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        writeln!(
            w,
            "summary over frames >= {} ({} of {} frames)",
            self.skip, self.frames_counted, self.frames
        )?;
        writeln!(w, "  {:<34} {:>10} {:>12}", "", "estimate", "uncorrected")?;
        writeln!(
            w,
            "  {:<34} {:>10.3} {:>12.3}",
            "rotation mean, per axis (deg)", self.rot_mean_deg, self.uncorrected_rot_mean_deg
        )?;
        writeln!(
            w,
            "  {:<34} {:>10.3} {:>12}",
            "rotation max, per axis (deg)", self.rot_max_deg, ""
        )?;
        writeln!(
            w,
            "  {:<34} {:>10.3} {:>12.3}",
            "rotation mean, geodesic (deg)",
            self.rot_angle_mean_deg,
            self.uncorrected_rot_angle_mean_deg
        )?;
        writeln!(
            w,
            "  {:<34} {:>10.3} {:>12}",
            "rotation max, geodesic (deg)", self.rot_angle_max_deg, ""
        )?;
        writeln!(
            w,
            "  {:<34} {:>10.2} {:>12.2}",
            "translation mean (cm)", self.trans_mean_cm, self.uncorrected_trans_mean_cm
        )?;
        writeln!(
            w,
            "  {:<34} {:>10.2} {:>12}",
            "translation max (cm)", self.trans_max_cm, ""
        )?;
        writeln!(
            w,
            "  update time (ms): p50 {:.1}  p90 {:.1}  p99 {:.1}  max {:.1}",
            self.update_ms_p50, self.update_ms_p90, self.update_ms_p99, self.update_ms_max
        )?;
        writeln!(
            w,
            "  between frames, the next refinement climb (ms): p50 {:.1}  p99 {:.1}",
            self.ahead_ms_p50, self.ahead_ms_p99
        )?;
        writeln!(
            w,
            "  LiDAR-to-image time offset at the end (ms): {:.1}",
            self.time_offset_s * 1e3
        )?;
        writeln!(
            w,
            "  updates published: {}   states: {:?}",
            self.updates_published, self.states
        )?;
        for (name, s) in &self.updates_by_source {
            writeln!(
                w,
                "    {name:<13} {:>4} changes, {:>3} worse; mean error {:.3} -> {:.3} deg",
                s.count, s.worse, s.replaced_rot_mean_deg, s.new_rot_mean_deg
            )?;
        }
        if !self.events_by_reaction.is_empty() {
            writeln!(
                w,
                "  drift events by frames to the first change after them:"
            )?;
        }
        for (key, g) in &self.events_by_reaction {
            writeln!(
                w,
                "    {key:<5} {:>3} events; mean error over their {} frames {:.3} deg",
                g.events, g.frames, g.rot_mean_deg
            )?;
        }
        Ok(())
    }
}

/// The whole report.json.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub frames: Vec<FrameRecord>,
    pub summary: Summary,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(frame: usize, err_deg: f64, updated: bool) -> FrameRecord {
        FrameRecord {
            frame,
            source: format!("{frame:010}"),
            t_cam_lidar: vec![0.0; 16],
            t_true: vec![0.0; 16],
            confidence: 1.0,
            state: "monitoring".into(),
            stage: "fine".into(),
            updated,
            update: updated.then(|| "window".into()),
            miscalibrated: updated,
            replaced_rot_err_mean_deg: updated.then_some(1.0),
            odometry_proposal_rot_err_deg: None,
            update_ms: 1.0,
            ahead_ms: 0.5,
            rot_err_deg: vec![err_deg, -err_deg, 0.0],
            rot_err_angle_deg: err_deg,
            trans_err_m: vec![0.0; 3],
            uncorrected_rot_err_deg: vec![0.0; 3],
            uncorrected_trans_err_m: vec![0.0; 3],
            covariance_diag: vec![0.0; 6],
            points_h: 0,
            points_v: 0,
            segments: 0,
            ndt_iterations: 0,
            time_offset_s: 0.0,
        }
    }

    #[test]
    fn events_are_grouped_by_how_soon_a_change_followed() {
        // Events at 0 (changed on frame 1), 4 (on its own frame), 6 (never), 10 (past the end).
        let errs = [0.9, 0.3, 0.3, 0.3, 0.6, 0.0, 0.6, 0.6, 0.6];
        let changed = [1, 4];
        let records: Vec<FrameRecord> = errs
            .iter()
            .enumerate()
            .map(|(k, &e)| record(k, e, changed.contains(&k)))
            .collect();
        let s = Summary::compute(&records, 2, &[0, 4, 6, 10]);
        let reactions: Vec<_> = s
            .events
            .iter()
            .map(|e| (e.frame, e.frames_to_change, e.frames))
            .collect();
        assert_eq!(reactions, [(0, Some(1), 4), (4, Some(0), 2), (6, None, 3)]);
        // Per-axis mean of [e, -e, 0] is 2e/3; the max is e.
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(s.events[0].rot_mean_deg, 2.0 / 3.0 * 1.8 / 4.0));
        assert!(close(s.events[1].rot_max_deg, 0.6));
        // The event at frame 0 is before `skip`: only 4 and 6 are grouped.
        assert_eq!(
            s.events_by_reaction.keys().collect::<Vec<_>>(),
            ["0", "none"]
        );
        assert!(close(
            s.events_by_reaction["0"].rot_mean_deg,
            2.0 / 3.0 * 0.3
        ));
        assert_eq!(s.events_by_reaction["none"].frames, 3);
        assert!(close(s.events_by_reaction["none"].rot_mean_deg, 0.4));
        assert_eq!(reaction_key(Some(7)), "3+");
    }
}
