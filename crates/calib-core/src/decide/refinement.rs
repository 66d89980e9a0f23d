//! The refinement path: once the image has corrected the extrinsic, the finest rotation steps over
//! every kept frame since the last correction (a long window: the scene's wander averages out),
//! published when those frames together prefer it by `refine_z` standard errors and every frame of
//! the score window prefers it too. Within `refine_max_deg` of the published extrinsic: it polishes,
//! the other paths correct.

use super::{Evidence, Verdict, thin_rotation_climb};
use crate::config::EstimatorConfig;
use crate::estimator::{MAX_KEPT, UpdateSource};
use crate::geometry::{Intrinsics, Pose};
use crate::score::{Stage, WindowFrame};
use crate::search::{Bounds, SearchOutcome, Searcher, Steps};

/// How many of the `m` newest kept frames, the newest included, the refinement runs on, from the
/// counters `epoch` and `mount_frames` as a search has them after pushing its frame; `None` when it
/// does not run (the image corrected nothing yet, or no frame besides the newest to climb on).
pub fn span(
    cfg: &EstimatorConfig,
    image_corrected: bool,
    epoch: usize,
    mount_frames: usize,
    m: usize,
) -> Option<usize> {
    let epoch = epoch.min(m);
    // Without `refine_across_jumps`, every correction resets `mount_frames` with `epoch`.
    let span = mount_frames.clamp(epoch, m);
    (cfg.refine_frames > 0 && image_corrected && epoch > 0 && span >= cfg.refine_min_frames.max(2))
        .then_some(span)
}

/// A refinement climb run before its frame came (see
/// [`crate::estimator::Estimator::refine_ahead`]), with what it was run on: it stands in for the
/// climb the frame's search would run only when that search would run it on the same frames from
/// the same extrinsic.
#[derive(Clone, Copy)]
pub struct Ahead {
    pub start: Pose,
    pub ids: [u64; MAX_KEPT],
    pub frames: usize,
    pub outcome: SearchOutcome,
}

impl Ahead {
    fn matches(&self, start: &Pose, frames: &[&WindowFrame]) -> bool {
        self.start == *start
            && self.frames == frames.len()
            && self
                .ids
                .iter()
                .zip(frames)
                .all(|(&id, f)| id == f.id && id != 0)
    }
}

/// The refinement's rotation climb over `frames` from `from`, with steps from `steps` down to the
/// finest, never further than `refine_max_deg` per axis from `bounds.start`.
pub fn climb(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    k: &Intrinsics,
    frames: &[&WindowFrame],
    bounds: &Bounds,
    from: &Pose,
    steps: Steps,
) -> SearchOutcome {
    let bounds = Bounds {
        max_update_rot: cfg.refine_max_deg.to_radians(),
        ..*bounds
    };
    let budget = cfg
        .refine_evaluations
        .min(cfg.refine_frame_evaluations / frames.len().max(1));
    thin_rotation_climb(searcher, cfg, k, frames, from, steps, budget, &bounds)
}

/// The refinement's answer: its verdict, and whether it took the climb run ahead.
pub struct RefinementOutcome {
    pub verdict: Option<Verdict>,
    pub climbed_ahead: bool,
}

/// A rotation-only climb on the thin map over the `span` newest kept frames but the newest (the one
/// run ahead when it matches), from the published extrinsic, then the finest steps over all of them.
pub fn decide(
    searcher: &mut Searcher,
    ev: &Evidence<'_>,
    image_corrected: bool,
    ahead: Option<Ahead>,
) -> RefinementOutcome {
    let mut out = RefinementOutcome {
        verdict: None,
        climbed_ahead: false,
    };
    let cfg = ev.cfg;
    let Some(span) = span(cfg, image_corrected, ev.epoch, ev.mount_frames, ev.m()) else {
        return out;
    };
    let long = ev.newest(span);
    let published = ev.published();
    let climbed = ahead
        .filter(|a| a.matches(published, &long[..span - 1]))
        .map(|a| a.outcome);
    out.climbed_ahead = climbed.is_some();
    let climbed = climbed.unwrap_or_else(|| {
        let others = &long[..long.len() - 1];
        climb(
            searcher,
            cfg,
            &ev.k,
            others,
            &ev.bounds,
            published,
            cfg.fine_steps,
        )
    });
    // The newest frame joins for the finest steps, from where the others' climb ended: its last
    // pass scored those neighbours on them, so unless this moves it scores the newest frame alone.
    let polished = climb(
        searcher,
        cfg,
        &ev.k,
        long,
        &ev.bounds,
        &climbed.pose,
        cfg.fine_min_steps,
    );
    if climbed.moves + polished.moves == 0 {
        return out;
    }
    let pose = polished.pose;
    let long_prefers = ev
        .gain(long, &pose, published, Stage::Fine, 0.0)
        .exceeds(cfg.refine_z);
    let each = ev
        .gain(ev.window(), &pose, published, Stage::Fine, 0.0)
        .each;
    if long_prefers && each {
        out.verdict = Some(Verdict {
            pose,
            source: UpdateSource::Refinement,
            neighbourhood: ev.neighbourhood(searcher, ev.window(), &pose),
            restarts: None,
            carry: None,
        });
    }
    out
}
