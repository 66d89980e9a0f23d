//! The translation path: image lines constrain the translation weakly, so it is decided over many
//! frames, not a window. Every new view is scored at every cell of a lattice about the published
//! translation ([`TranslationProfile`]); the best cell over the last `translation_frames` is
//! published when it persists (see [`TranslationProfile::proposal`]).

use super::{Evidence, Verdict};
use crate::estimator::UpdateSource;
use crate::geometry::Pose;
use crate::translation::TranslationProfile;

/// Observes this frame and decides. `current` is the extrinsic after this frame's other paths
/// (`ev.published()` when none published), `open` whether none did; `motion` is the vehicle's over
/// the newest sweep (LiDAR frame); `fresh` whether this frame is a view of its own.
pub fn decide(
    ev: &Evidence<'_>,
    searcher: &mut crate::search::Searcher,
    profile: &mut TranslationProfile,
    current: &Pose,
    motion: &Pose,
    fresh: bool,
    open: bool,
) -> Option<Verdict> {
    let cfg = ev.cfg;
    if cfg.translation_frames == 0 {
        return None;
    }
    // A rotation moves the translation with it (the changes are about the camera's centre);
    // anything beyond that is a translation another path published, off the cells.
    let before = ev.published();
    let r = current.rotation * before.rotation.inverse();
    if (current.translation.vector - r * before.translation.vector).norm() > 1e-6 {
        profile.restart();
    }
    // The vehicle's displacement over the sweep, in the camera frame, where the time offset is not
    // known (see `image_delay_known`); a sweep that moved less than one lattice step has no
    // direction worth the name.
    let d = current.rotation * motion.translation.vector;
    let moved =
        (!cfg.lidar.image_delay_known && d.norm() > cfg.translation_step_m).then(|| d / d.norm());
    if fresh {
        profile.observe(ev.newest(1)[0], &ev.k, current, cfg.alpha, moved);
    }
    if !open {
        return None;
    }
    let p = profile.proposal(
        cfg.translation_min_frames,
        cfg.translation_min_move_m,
        cfg.translation_z,
    )?;
    let pose = profile.moved(current, &p);
    profile.accept(&p);
    Some(Verdict {
        pose,
        source: UpdateSource::Translation,
        neighbourhood: ev.neighbourhood(searcher, ev.window(), &pose),
        restarts: None,
        carry: None,
    })
}
