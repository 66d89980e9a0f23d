//! The decision paths. Each has one shape: the kept frames' [`Evidence`] in, a proposal (a climb,
//! or the odometry's jump), tests of it against the published extrinsic, and a [`Verdict`] or none.
//! [`crate::estimator::Estimator::search`] runs them in order and publishes the first verdict:
//!
//! - [`window`]: the paper's path, the 3-frame optimum, gated by every frame, by disjoint windows
//!   that found the same one, and by the older frames of the same mount;
//! - [`jump`]: a mount move the LiDAR odometry saw, published on its own frame unless the image
//!   objects, and otherwise the newest frame alone against the window's older ones;
//! - [`refinement`]: the finest rotation steps over every frame since the last correction;
//! - [`translation`]: the translation profile's best cell over the last frames.

pub mod jump;
pub mod refinement;
pub mod translation;
pub mod window;

use crate::config::EstimatorConfig;
use crate::estimator::UpdateSource;
use crate::geometry::{Intrinsics, Pose, Projection};
use crate::score::{Stage, WindowFrame};
use crate::search::{Bounds, Neighbourhood, SearchOutcome, Searcher, Steps};

/// What a path decides on: the frames the estimator keeps after pushing this one, and where the
/// search starts (`bounds.start`, the published extrinsic).
pub struct Evidence<'a> {
    pub cfg: &'a EstimatorConfig,
    pub k: Intrinsics,
    /// The kept frames, oldest first; the last is this frame.
    pub kept: &'a [&'a WindowFrame],
    /// The score window: the newest `n` kept frames (fewer than `cfg.window` just after a change).
    pub n: usize,
    pub stage: Stage,
    pub bounds: Bounds,
    /// How many of the newest kept frames came after the last correction (0: none yet), and how
    /// many saw the current mount as far as the estimator knows (see the estimator's fields).
    pub epoch: usize,
    pub mount_frames: usize,
}

impl<'a> Evidence<'a> {
    pub fn m(&self) -> usize {
        self.kept.len()
    }

    pub fn window(&self) -> &'a [&'a WindowFrame] {
        &self.kept[self.kept.len() - self.n..]
    }

    /// The newest `c` kept frames.
    pub fn newest(&self, c: usize) -> &'a [&'a WindowFrame] {
        &self.kept[self.kept.len() - c..]
    }

    pub fn published(&self) -> &Pose {
        &self.bounds.start
    }

    /// The gain of `a` over `b` on `frames` (see [`Gain`]).
    pub fn gain(
        &self,
        frames: &[&WindowFrame],
        a: &Pose,
        b: &Pose,
        stage: Stage,
        z_frame: f64,
    ) -> Gain {
        Gain::of(frames, &self.k, a, b, stage, self.cfg.alpha, z_frame)
    }

    /// F_c and the covariance of `pose` on `frames`, at this frame's stage: what a verdict publishes.
    pub fn neighbourhood(
        &self,
        searcher: &mut Searcher,
        frames: &[&WindowFrame],
        pose: &Pose,
    ) -> Neighbourhood {
        searcher.neighbourhood(
            frames,
            &self.k,
            pose,
            self.stage,
            self.cfg.alpha,
            self.cfg.detection_steps,
        )
    }
}

/// A path's verdict: the extrinsic to publish, which path it was, and its neighbourhood on the
/// frames that judged it.
pub struct Verdict {
    pub pose: Pose,
    pub source: UpdateSource,
    pub neighbourhood: Neighbourhood,
    /// A correction of the mount: the newest frames that support it, which start a new epoch.
    /// `None` for a polish (refinement, translation), which keeps the epoch.
    pub restarts: Option<usize>,
    /// The mount's move the odometry saw (a rotation about the camera's centre, camera frame), when
    /// the kept frames from before it are to be carried across it instead of starting anew.
    pub carry: Option<Pose>,
}

/// The score gain of one extrinsic over another, frame by frame, paired per LiDAR line (see
/// [`WindowFrame::paired_gain`]).
#[derive(Clone, Copy, Debug)]
pub struct Gain {
    /// Every frame prefers the first by more than the asked standard errors of its own, and by
    /// something.
    pub each: bool,
    /// The gain summed over the frames, and its standard error (the frames are independent).
    pub total: f64,
    pub se: f64,
}

impl Gain {
    pub fn of(
        frames: &[&WindowFrame],
        k: &Intrinsics,
        a: &Pose,
        b: &Pose,
        stage: Stage,
        alpha: f32,
        z_frame: f64,
    ) -> Gain {
        let (pa, pb) = (Projection::new(k, a), Projection::new(k, b));
        let (mut total, mut var, mut each) = (0.0, 0.0, true);
        for f in frames {
            let (gain, se) = f.paired_gain(&pa, &pb, stage, alpha);
            total += gain;
            var += se * se;
            each &= gain > z_frame * se && gain > 0.0;
        }
        Gain {
            each,
            total,
            se: var.sqrt(),
        }
    }

    /// The summed gain exceeds `z` of its standard errors.
    pub fn exceeds(&self, z: f64) -> bool {
        self.total > z * self.se
    }

    /// The summed gain is below `-z` of its standard errors: the frames object.
    pub fn exceeds_against(&self, z: f64) -> bool {
        self.total < -z * self.se
    }
}

/// `frames` prefer `published` to `candidate` by more than `z` standard errors of their paired
/// differences together (`z` 0 or no frames: never).
pub fn objected_by(ev: &Evidence<'_>, frames: &[&WindowFrame], candidate: &Pose, z: f64) -> bool {
    if z <= 0.0 || frames.is_empty() {
        return false;
    }
    ev.gain(frames, candidate, ev.published(), ev.stage, 0.0)
        .exceeds_against(z)
}

/// The newest-frame tests of a shifted extrinsic against the published one: the newest frame(s)
/// prefer it by `z_newest` of their standard errors on both maps, and the older frames object by
/// `z_older` of theirs.
pub fn shift_confirmed(
    ev: &Evidence<'_>,
    newest: &[&WindowFrame],
    older: &[&WindowFrame],
    shifted: &Pose,
    (z_newest, z_older): (f64, f64),
) -> bool {
    let newest_prefers = |stage| {
        ev.gain(newest, shifted, ev.published(), stage, 0.0)
            .exceeds(z_newest)
    };
    let older_object = || {
        ev.gain(older, shifted, ev.published(), Stage::Fine, 0.0)
            .exceeds_against(z_older)
    };
    // On the wide map too: a thin-map optimum the wide map disagrees with sits on a lucky few lines.
    // And a change, not a scene: the window's older frames must prefer the published extrinsic just
    // as clearly. A stretch of scene whose lines constrain one direction poorly (pitch against roll,
    // all points on one side) moves the optimum of several frames in a row the same way; a mount
    // shift splits the window.
    newest_prefers(Stage::Fine) && newest_prefers(Stage::Coarse) && older_object()
}

/// The fine stage's rotation-only climb on the thin map from `start`, with the rotation steps of
/// `steps` down to the finest, within `budget` candidates.
#[allow(clippy::too_many_arguments)]
pub fn thin_rotation_climb(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    k: &Intrinsics,
    frames: &[&WindowFrame],
    start: &Pose,
    steps: Steps,
    budget: usize,
    bounds: &Bounds,
) -> SearchOutcome {
    let rotation = |s: Steps| Steps { trans: 0.0, ..s };
    searcher.climb(
        frames,
        k,
        start,
        Stage::Fine,
        cfg.alpha,
        rotation(steps),
        rotation(cfg.fine_min_steps),
        cfg.max_moves,
        budget,
        bounds,
    )
}

/// The coarse stage: the best rotation of a grid around the start, then the first-better climb on the
/// wide map (rotation only: its steps' translation part is zero, and the wide map has no translation
/// resolution anyway). Run every frame, it keeps a sudden mount shift of a degree within reach of the
/// fine stage.
pub fn coarse_search(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    frames: &[&WindowFrame],
    k: &Intrinsics,
    bounds: &Bounds,
) -> SearchOutcome {
    let (grid_start, _) = searcher.best_rotation_on_grid(
        frames,
        k,
        &bounds.start,
        Stage::Coarse,
        cfg.alpha,
        cfg.coarse_grid_step_deg.to_radians(),
        cfg.coarse_grid_half,
        bounds,
    );
    searcher.climb(
        frames,
        k,
        &grid_start,
        Stage::Coarse,
        cfg.alpha,
        cfg.coarse_steps,
        cfg.coarse_min_steps,
        cfg.max_moves,
        cfg.max_evaluations,
        bounds,
    )
}
