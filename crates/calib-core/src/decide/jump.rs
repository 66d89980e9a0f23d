//! The jump path: a mount that turns between two scans shows in the LiDAR odometry at once (NDT's
//! motion departs from the vehicle's, [`MountJump`]). Its proposal, the published extrinsic shifted
//! by the jump, is published on the jump's own frames unless their image objects. Without a jump
//! (or when the image refuses it), the newest frame alone proposes a shift within
//! `step_max_deg`, tested against the window's older frames.

use super::{Evidence, Verdict, coarse_search, shift_confirmed, thin_rotation_climb};
use crate::estimator::UpdateSource;
use crate::geometry::{Pose, pose_delta};
use crate::local_map::MountJump;
use crate::score::{Stage, WindowFrame};
use crate::search::{Bounds, Searcher};

/// A jump the image did not confirm yet, and the kept frames since it (its own included).
pub type PendingJump = (Pose, usize);

/// The jump path's answer on one frame.
pub struct JumpOutcome {
    pub verdict: Option<Verdict>,
    /// A trusted jump nothing confirmed or refused: tested again with the next frame while it is
    /// at most `odometry_defer_frames` old.
    pub pending: Option<PendingJump>,
}

/// The jump as the kept frames count it: a jump told late spans `scans` scans, of which only the
/// kept ones are frames (`kept_recent`, one bit per recent search, newest in bit 0); `None` when a
/// shift was published on one of them (`shifted_recent`), which may have taken the mount's move in.
pub fn among_kept(jump: MountJump, kept_recent: u32, shifted_recent: u32) -> Option<MountJump> {
    let among = u32::MAX >> (32 - jump.scans.clamp(1, 32) as u32);
    (shifted_recent & among == 0).then_some(MountJump {
        scans: (kept_recent & among).count_ones() as usize,
        ..jump
    })
}

/// The extrinsic after a mount jump `J` (see [`crate::local_map::LocalMapStatus::Registered`]).
/// `T · J` maps the scan after the jump as `T` mapped the one before (the vehicle's own motion
/// cancels against the prediction). Only its rotation is kept, as a rotation about the camera's
/// centre: `J`'s translation is mostly the vehicle's change of speed (centimetres), where a turning
/// mount moves the LiDAR's centre by millimetres.
pub fn shifted_by_jump(t: &Pose, j: &Pose) -> Pose {
    // From the renormalised rotation: a unit quaternion's inverse is its conjugate, so a norm off by
    // ε comes out of `q · q_J · q⁻¹ · q` off by 3ε, and an extrinsic carried across many jumps stops
    // being a rotation (measured: norm 0.66 after ~50 jumps of a 1,080-frame replay, the translation
    // 27 cm off).
    let q = nalgebra::UnitQuaternion::new_normalize(t.rotation.into_inner());
    let r = q * j.rotation * q.inverse();
    Pose::from_parts(nalgebra::Translation3::identity(), r) * Pose::from_parts(t.translation, q)
}

/// An extrinsic the odometry proposes (the published one shifted by its jump), and where the jump's
/// motions do not vouch for it ([`MountJump::trusted`]), the rival they leave open: the published
/// one shifted by the jump's inverse (the registration before held it).
#[derive(Clone, Copy)]
pub struct Proposal {
    pub pose: Pose,
    pub rival: Option<Pose>,
}

/// This frame's jump, else the pending one, tested on the frames since it; else the newest frame.
pub fn decide(
    searcher: &mut Searcher,
    ev: &Evidence<'_>,
    jump: Option<MountJump>,
    pending: Option<PendingJump>,
) -> JumpOutcome {
    let mut out = JumpOutcome {
        verdict: None,
        pending: None,
    };
    let (cfg, m, n) = (ev.cfg, ev.m(), ev.n);
    if cfg.step_z <= 0.0 || n <= 1 {
        return out;
    }
    // The jump and the kept frames since it, this one included.
    let (jump, since) = match (jump, pending) {
        (Some(j), _) => (Some((j.pose, j.trusted)), j.scans.min(m)),
        (None, Some((j, c))) if c < m => (Some((j, true)), c + 1),
        _ => (None, 1),
    };
    let published = ev.published();
    let proposed = jump.map(|(j, trusted)| Proposal {
        pose: shifted_by_jump(published, &j),
        rival: (!trusted).then(|| shifted_by_jump(published, &j.inverse())),
    });
    // As many frames from before the jump as the window has older frames on the jump's own.
    let older = &ev.kept[(m - since).saturating_sub(n - 1)..m - since];
    let hinted = proposed.and_then(|p| hinted_shift(searcher, ev, ev.newest(since), older, &p));
    if let (Some(p), Some(proposal)) = (hinted, proposed) {
        let newest = ev.newest(since);
        return JumpOutcome {
            verdict: Some(Verdict {
                pose: p,
                source: UpdateSource::OdometryJump,
                neighbourhood: ev.neighbourhood(searcher, newest, &p),
                restarts: Some(since),
                carry: cfg
                    .refine_across_jumps
                    .then(|| proposal.pose * published.inverse()),
            }),
            pending: None,
        };
    }
    // An untrusted jump is not retried: the next motion tells whether it was one.
    if let Some((j, true)) = jump
        && since <= cfg.odometry_defer_frames
    {
        out.pending = Some((j, since));
    }
    // The newest frame alone against the window's older ones.
    if let Some(p) = newest_frame_shift(searcher, ev) {
        out.verdict = Some(Verdict {
            pose: p,
            source: UpdateSource::NewestFrame,
            neighbourhood: ev.neighbourhood(searcher, ev.newest(1), &p),
            restarts: Some(1),
            carry: None,
        });
        out.pending = None;
    }
    out
}

/// A shift the odometry proposes: a rotation climb from it on the newest frame(s)' thin map (within
/// `odometry_climb_deg`, or the wider `odometry_escape_deg` climb when those frames prefer it by
/// `odometry_escape_z`), then the newest-frame tests at `odometry_z`. When they pass, the climb's
/// pose if the newest frames prefer it to the proposal by `odometry_climb_z`, else the proposal;
/// when they fail, the proposal unless the newest frames object to it by `odometry_trust_z`.
pub fn hinted_shift(
    searcher: &mut Searcher,
    ev: &Evidence<'_>,
    newest: &[&WindowFrame],
    older: &[&WindowFrame],
    proposal: &Proposal,
) -> Option<Pose> {
    let cfg = ev.cfg;
    let hinted = &proposal.pose;
    let mut climb = |deg: f64| {
        let around = Bounds {
            start: *hinted,
            max_update_rot: deg.to_radians(),
            ..ev.bounds
        };
        let budget = cfg.step_evaluations;
        thin_rotation_climb(
            searcher,
            cfg,
            &ev.k,
            newest,
            hinted,
            cfg.fine_steps,
            budget,
            &around,
        )
        .pose
    };
    // The climb also decides the test: the proposal carries the published extrinsic's error, and
    // the newest frame's preference for it over the published one is weaker (tested as it is, at 2
    // standard errors: 0.183° against 0.157° on protocol seeds 1–24).
    let near = climb(cfg.odometry_climb_deg);
    let pose = if cfg.odometry_escape_deg > cfg.odometry_climb_deg {
        let far = climb(cfg.odometry_escape_deg);
        let escapes = ev
            .gain(newest, &far, &near, Stage::Fine, 0.0)
            .exceeds(cfg.odometry_escape_z);
        if escapes { far } else { near }
    } else {
        near
    };
    let z_older = cfg.odometry_z * cfg.step_z_older / cfg.step_z;
    if shift_confirmed(ev, newest, older, &pose, (cfg.odometry_z, z_older)) {
        let climbed_further = ev
            .gain(newest, &pose, hinted, Stage::Fine, 0.0)
            .exceeds(cfg.odometry_climb_z);
        return Some(if climbed_further { pose } else { *hinted });
    }
    // An untrusted proposal is trusted where the newest frame prefers it to its rival as it would
    // a proposal to the published extrinsic (the two are twice the jump apart: an image that cannot
    // tell them apart cannot tell a jump from its inverse).
    let trusted = proposal.rival.is_none_or(|rival| {
        ev.gain(newest, hinted, &rival, Stage::Fine, 0.0)
            .exceeds(cfg.odometry_z)
    });
    if !(trusted && cfg.odometry_trust_z > 0.0) {
        return None;
    }
    let g = ev.gain(newest, hinted, ev.published(), Stage::Fine, 0.0);
    (g.total > -cfg.odometry_trust_z * g.se).then_some(*hinted)
}

/// The newest frame alone, within `step_max_deg` per axis: the coarse stage, then a rotation-only
/// climb on the thin map; the result if it prefers it to the published extrinsic by `step_z` of its
/// standard errors on both maps, the window's older frames object by `step_z_older` of theirs, and
/// it moves some rotation axis by `step_min_deg`, short of the bound.
fn newest_frame_shift(searcher: &mut Searcher, ev: &Evidence<'_>) -> Option<Pose> {
    let cfg = ev.cfg;
    let bounds = Bounds {
        max_update_rot: cfg.step_max_deg.to_radians(),
        ..ev.bounds
    };
    let (newest, older) = (ev.newest(1), &ev.window()[..ev.n - 1]);
    let coarse = coarse_search(searcher, cfg, newest, &ev.k, &bounds);
    let budget = cfg.step_evaluations.saturating_sub(coarse.evaluations);
    let fine = thin_rotation_climb(
        searcher,
        cfg,
        &ev.k,
        newest,
        &coarse.pose,
        cfg.fine_steps,
        budget,
        &bounds,
    );
    let step = pose_delta(&(fine.pose * bounds.start.inverse()));
    let largest = step.fixed_rows::<3>(0).amax();
    if largest < cfg.step_min_deg.to_radians() {
        return None;
    }
    // At the bound the frame wants more than this path may give: a larger shift, or an alias (a
    // bounded climb trades one axis for another: on the synthetic street a 1° step came out 0.76°
    // the wrong way in roll). The window gate decides those.
    if largest > (bounds.max_update_rot - cfg.fine_min_steps.rot).max(0.0) {
        return None;
    }
    shift_confirmed(
        ev,
        newest,
        older,
        &fine.pose,
        (cfg.step_z, cfg.step_z_older),
    )
    .then_some(fine.pose)
}
