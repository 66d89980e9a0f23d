//! The window path, the paper's: the optimum of the score window (coarse climb on the wide map, then
//! the fine climb on the thin one), published when every frame of a full window prefers it, the
//! disjoint windows before found the same one, their frames together prefer it by `gate_z` standard
//! errors, and the older frames of the same mount do not object.

use super::{Evidence, Verdict, objected_by};
use crate::estimator::UpdateSource;
use crate::geometry::{Delta, Pose, perturb, pose_delta};
use crate::persistence::Persistence;
use crate::score::{Stage, WindowFrame};
use crate::search::{SearchOutcome, Searcher, Steps};

/// The window path's answer on one frame.
pub struct WindowOutcome {
    /// The window's optimum (its translation dropped where it did not earn it), for the
    /// persistence test of the frames to come; `None` when the climb did not move.
    pub optimum: Option<Pose>,
    /// The optimum beats the published extrinsic in every frame of a full window.
    pub disagrees: bool,
    pub verdict: Option<Verdict>,
}

/// The fine stage from the coarse result, on the thin map: a rotation-only climb (26 neighbours a
/// pass, so the budget buys many passes), then the paper's full 6-DoF climb over all 728 neighbours,
/// within what is left of the iteration caps.
pub fn propose_fine(
    searcher: &mut Searcher,
    ev: &Evidence<'_>,
    coarse: &SearchOutcome,
) -> SearchOutcome {
    let cfg = ev.cfg;
    let mut moves = coarse.moves;
    let mut evaluations = coarse.evaluations;
    let mut outcome = *coarse;
    let rotation_only = Steps {
        trans: 0.0,
        ..cfg.fine_steps
    };
    let rotation_min = Steps {
        trans: 0.0,
        ..cfg.fine_min_steps
    };
    for (start, min) in [
        (rotation_only, rotation_min),
        (cfg.fine_steps, cfg.fine_min_steps),
    ] {
        let fine = searcher.climb(
            ev.window(),
            &ev.k,
            &outcome.pose,
            Stage::Fine,
            cfg.alpha,
            start,
            min,
            cfg.max_moves.saturating_sub(moves),
            cfg.max_evaluations.saturating_sub(evaluations),
            &ev.bounds,
        );
        moves += fine.moves;
        evaluations += fine.evaluations;
        outcome = SearchOutcome {
            moves,
            evaluations,
            start_score: coarse.start_score,
            ..fine
        };
    }
    outcome
}

/// Tests the window's optimum `climbed` against the published extrinsic.
pub fn decide(
    searcher: &mut Searcher,
    ev: &Evidence<'_>,
    climbed: &SearchOutcome,
    persistence: &Persistence,
) -> WindowOutcome {
    let mut out = WindowOutcome {
        optimum: None,
        disagrees: false,
        verdict: None,
    };
    if climbed.moves == 0 {
        return out;
    }
    let cfg = ev.cfg;
    let (window, published) = (ev.window(), ev.published());
    let full = window.len() >= cfg.window.max(1);
    // Better in every frame of the window, each by more than `gate_z_frame` standard errors of its
    // own per-line differences (clutter that one frame happens to prefer does not pass), and by more
    // than `gate_z` standard errors over the window's frames together (the frames are independent
    // evidence; asking each one alone for the whole margin rejects a right correction that every
    // frame supports).
    let beats_by = |a: &Pose, b: &Pose, z_frame: f64| {
        let g = ev.gain(window, a, b, ev.stage, z_frame);
        full && g.each && g.exceeds(cfg.gate_z)
    };
    let candidate = translation_earned_or_dropped(ev, &climbed.pose, beats_by);
    let each = ev
        .gain(window, &candidate, published, ev.stage, cfg.gate_z_frame)
        .each;
    out.optimum = Some(candidate);
    out.disagrees = full && each;
    if !(out.disagrees && persisted(ev, &candidate, persistence)) {
        return out;
    }
    if objected_by(
        ev,
        older_of_the_same_mount(ev),
        &candidate,
        cfg.window_z_older,
    ) {
        return out;
    }
    let after = ev.neighbourhood(searcher, window, &candidate);
    if after.fraction_lower >= cfg.accept_fc {
        out.verdict = Some(Verdict {
            pose: candidate,
            source: UpdateSource::Window,
            neighbourhood: after,
            restarts: Some(window.len()),
            carry: None,
        });
    }
    out
}

/// The optimum, or its rotation with the published translation when its translation part does not
/// earn its place on its own: against the same rotation with the old translation, which itself must
/// beat the old extrinsic. Translation is weakly observable from image lines; without the first test
/// a rotation correction carries a translation walk along with it, and without the second a rotation
/// the data does not support is "repaired" by a translation along the degenerate direction (pitch
/// against vertical translation), walking centimetres when nothing moved.
fn translation_earned_or_dropped(
    ev: &Evidence<'_>,
    optimum: &Pose,
    beats_by: impl Fn(&Pose, &Pose, f64) -> bool,
) -> Pose {
    let published = ev.published();
    let d = pose_delta(&(optimum * published.inverse()));
    let rotation_only = perturb(published, &Delta::new(d[0], d[1], d[2], 0.0, 0.0, 0.0));
    if d.fixed_rows::<3>(3).norm() == 0.0 {
        return *optimum;
    }
    let rotation_moves = d.fixed_rows::<3>(0).norm() > 0.0;
    let earned = beats_by(optimum, &rotation_only, ev.cfg.gate_z_translation)
        && (!rotation_moves || beats_by(&rotation_only, published, ev.cfg.gate_z_frame));
    if earned { *optimum } else { rotation_only }
}

/// The disjoint windows before found `candidate` too, and their frames together prefer it to the
/// published extrinsic by `gate_z` standard errors, each frame counted once.
fn persisted(ev: &Evidence<'_>, candidate: &Pose, persistence: &Persistence) -> bool {
    let cfg = ev.cfg;
    // On the wide map the climb starts from a grid of `coarse_grid_step_deg`: optima closer than one
    // grid step are one basin (a correction found 0.4° apart on consecutive windows, one coarse
    // step, on the development drive's first frames).
    let tol_deg = match ev.stage {
        Stage::Coarse => cfg.persist_tol_deg.max(cfg.coarse_grid_step_deg),
        Stage::Fine => cfg.persist_tol_deg,
    };
    if !persistence.agrees(
        candidate,
        cfg.window,
        cfg.persist_windows,
        tol_deg.to_radians(),
    ) {
        return false;
    }
    // Only the window's frames hold wide maps: on the coarse stage the window is all there is.
    let span = match ev.stage {
        Stage::Coarse => ev.n,
        Stage::Fine => (cfg.window * cfg.persist_windows.max(1)).min(ev.m()),
    };
    ev.gain(ev.newest(span), candidate, ev.published(), ev.stage, 0.0)
        .exceeds(cfg.gate_z)
}

/// The kept frames the odometry carried across its last jump saw the same mount (turned by the
/// jump): a correction of what was wrong all along is not one they object to. Only those: frames
/// from before the last change that were not carried may have seen a mount that moved where the
/// odometry could not see it (a camera-side shift), and the frames since the change are the
/// window's own evidence.
fn older_of_the_same_mount<'a>(ev: &Evidence<'a>) -> &'a [&'a WindowFrame] {
    let (m, n) = (ev.m(), ev.n);
    let same_mount = ev.mount_frames.min(m);
    let since_change = if ev.epoch > 0 {
        ev.epoch.min(m).max(n)
    } else {
        same_mount.max(n)
    };
    &ev.kept[m - same_mount.max(since_change)..m - since_change]
}
