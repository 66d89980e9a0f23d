//! Every tunable of the estimator ([`EstimatorConfig`]), its defaults with their reasons, and the
//! `KEY=VALUE` settings a tool or the daemon's TOML `[estimator]` table overrides them by.

use crate::image_features::ImageConfig;
use crate::lidar_features::LidarConfig;
use crate::ndt::NdtConfig;
use crate::score::ClassWeighting;
use crate::search::Steps;

/// Every tunable of the estimator, with the values the README's numbers were measured with.
#[derive(Clone, Debug)]
pub struct EstimatorConfig {
    pub image: ImageConfig,
    pub lidar: LidarConfig,
    pub ndt: NdtConfig,
    /// Frames in the causal score window (the paper: 3).
    pub window: usize,
    /// Scans merged into the local map by NDT (the current one plus the previous ones; the paper: 3),
    /// of those within the time as many consecutive sweeps span (fewer when frames were skipped).
    pub local_map_scans: usize,
    /// Weight of horizontal line points against vertical ones (the paper: 0.65).
    pub alpha: f32,
    /// Whether α weighs each point or each cloud.
    pub class_weighting: ClassWeighting,
    pub coarse_steps: Steps,
    pub coarse_min_steps: Steps,
    /// The coarse climb starts from the best of a `(2·half + 1)³` rotation grid of this step.
    pub coarse_grid_step_deg: f64,
    pub coarse_grid_half: i32,
    pub fine_steps: Steps,
    pub fine_min_steps: Steps,
    /// Iteration caps per frame: neighbour jumps, and candidate poses scored (coarse and fine climbs
    /// together; this one bounds the frame time).
    pub max_moves: usize,
    pub max_evaluations: usize,
    /// A point is in the "grey area" when it lands within this many pixels of an image line.
    pub grey_radius_px: f32,
    /// Coarse → fine when the share of points in the grey area reaches this…
    pub grey_enter_fine: f32,
    /// …and fine → coarse when it falls below this.
    pub grey_stay_fine: f32,
    /// Step of the F_c neighbourhood (detection and confidence).
    pub detection_steps: Steps,
    /// A new extrinsic needs at least this F_c to be accepted.
    pub accept_fc: f64,
    /// …and a score gain of at least this many standard errors over the frames of the persisting
    /// windows together (see `persist_windows`; the standard errors count LiDAR lines, see
    /// [`crate::score::WindowFrame::paired_gain`])… Set from the false moves of no-drift runs on both stretches
    /// of drive 0013 at 64, 32 and 16 rings (`bench/generalisation.py`, `docs/experiments.md`): 6
    /// and 5 moved a calibrated rig by at most 0.80° (with `refine_z` 3), 7 by 1.38°, 8 not at all
    /// but left the protocol's initial 1° offset uncorrected for 20 frames.
    pub gate_z: f64,
    /// …and of at least this many in every frame of the window on its own.
    pub gate_z_frame: f64,
    /// A translation change must beat the same rotation with the old translation by this many
    /// standard errors in every frame (besides `gate_z` pooled): image lines barely see translation,
    /// and with the rotation's per-frame margin it walks centimetres when nothing moved.
    pub gate_z_translation: f64,
    /// Points kept per window frame (evenly thinned beyond).
    pub max_points_per_frame: usize,
    /// Fewer line points than this in view, or fewer image segments: the frame is featureless.
    pub min_points: usize,
    pub min_segments: usize,
    /// Largest scan accepted (points beyond are ignored and counted).
    pub max_scan_points: usize,
    /// A larger gap between scans (seconds), or time going backwards, resets the local map.
    pub max_gap_s: f64,
    /// The search never leaves this neighbourhood of the initial extrinsic (per rotation axis, and
    /// the translation's norm). It must hold the drift the system is asked to follow: the paper's
    /// protocol piles up to 6° on one axis over its 108 frames; at 5° the bound held 5 of 24 seeds
    /// back (seed 22 at 0.54° mean error, 0.31° at 8°).
    pub max_offset_deg: f64,
    pub max_offset_m: f64,
    /// One update moves each rotation axis by at most this much (degrees): far from the current
    /// extrinsic, aliased line patterns (fence rails, window rows) outscore the truth.
    pub max_update_deg: f64,
    /// Refinement over a longer causal window: the frames since the last change the image detected
    /// (window gate or newest-frame path), carried across the jumps the odometry proposed (see
    /// `refine_across_jumps`); at most `refine_frames`, at least `refine_min_frames`, and none
    /// before the first correction. A 3-frame window's optimum wanders by 0.1–0.4° with the scene
    /// (on KITTI 0013, a 20-frame stretch leans by up to +0.3° in roll); the frames since the change
    /// all saw the same mount, so their summed score pins it down better. 18 frames (1.8 s at 10 Hz)
    /// within `refine_frame_evaluations` 2,400: 0.147° over 72 protocol seeds, against 0.161° with 8
    /// restarted at every step (36 frames and 7,200: 0.142°, at three times the search's p99); both
    /// measured before the proposal was trusted (`odometry_trust_z`).
    /// 0 frames: off.
    pub refine_frames: usize,
    pub refine_min_frames: usize,
    /// A refinement must beat the published extrinsic by this many standard errors over those frames
    /// together, and in every frame of the window. 5 rather than 3: the refinements of no-drift
    /// runs walked a calibrated rig to 0.80° (16 rings, validation stretch) at 3, to 0.55° at 5.
    pub refine_z: f64,
    /// A refinement moves each rotation axis by at most this much (degrees).
    pub refine_max_deg: f64,
    /// Candidate poses the refinement climb may score per frame, and candidate poses times window
    /// frames (what a score costs): the longer the refinement window, the fewer candidates, so the
    /// frame time stays bounded.
    pub refine_evaluations: usize,
    pub refine_frame_evaluations: usize,
    /// A mount shift seen by the newest frame alone: when the window gate accepts nothing, the newest
    /// frame is searched on its own, and its optimum is published when it beats the published
    /// extrinsic by `step_z` standard errors of that frame and moves some rotation axis by at least
    /// `step_min_deg`. The refinement window then restarts from that frame. 0: off.
    pub step_z: f64,
    pub step_min_deg: f64,
    /// …and the window's older frames must prefer the published extrinsic to it by this many of their
    /// standard errors together.
    pub step_z_older: f64,
    /// Candidate poses the newest-frame search may score per frame.
    pub step_evaluations: usize,
    /// The newest-frame search moves each rotation axis by at most this much (degrees): one frame's
    /// optimum a degree away is as often an aliased line pattern as a shift; those wait for the
    /// window gate.
    pub step_max_deg: f64,
    /// A LiDAR mount shift seen by the odometry: NDT's rotation between two scans departs from the
    /// previous scan's motion (at the same velocity) by at least this much (degrees), where a
    /// vehicle's motion changes smoothly (0.01–0.25° on KITTI 0013; the protocol's 0.87° steps give
    /// 0.83–0.93°). The extrinsic that explains it is proposed to the newest-frame tests, which
    /// decide it on the image (see `odometry_trust_z` for when they fail). 0: off.
    pub odometry_jump_deg: f64,
    /// `step_z` for a shift the odometry proposed (`step_z_older` scaled alike): the jump is
    /// evidence of its own, and a jump of the vehicle's (a bump) proposes an extrinsic the newest
    /// frame does not prefer.
    pub odometry_z: f64,
    /// The newest frame's rotation climb from the proposal moves each axis by at most this much
    /// (degrees): it corrects what the published extrinsic had wrong before the jump. Near: the jump
    /// itself is within 0.04° mean per axis of the true step on KITTI (protocol seeds 1–24), where
    /// one frame's optimum wanders by 0.1–0.3°. Seeds 1–24 with the trust path: 0.75° 0.140°, 0.3°
    /// 0.124°, 0.2° 0.117°, 0.1° 0.120°; but from an aliased first correction (seeds 46 and 61) only
    /// a wide climb gets out, see `odometry_escape_deg`.
    pub odometry_climb_deg: f64,
    /// The refinement carries its frames across a mount jump the odometry proposed and the image
    /// confirmed: their points are moved by the odometry's rotation (0.02–0.05° per axis from the
    /// true step on KITTI), so the frames since the last image-detected change keep counting as
    /// evidence about the mount. Off: the refinement restarts at every correction.
    pub refine_across_jumps: bool,
    /// A mount jump the odometry saw but its frame's image tests did not confirm is tested again on
    /// up to this many later frames, with the frames since the jump together as the newest (the
    /// mount did not move since, so their evidence adds up). 0: decided on the jump's frame alone
    /// (seeds 1–24: 0.121° against 0.117° with 2; 3 seeds better with it, none worse).
    pub odometry_defer_frames: usize,
    /// The newest frame's climb from the odometry's proposal is published instead of the proposal
    /// when that frame prefers it by this many standard errors (0: always). A single frame's optimum
    /// is noisy: on KITTI the climb took the proposal's 0.09–0.20° mean error to 0.11–0.24° on most
    /// step frames; but an extrinsic an alias holds gets out of it only by a climb the frame
    /// clearly wants.
    pub odometry_climb_z: f64,
    /// When the climb fails the newest-frame tests, the proposal is published as it is if the newest
    /// frame(s) prefer the published extrinsic to it by less than this many standard errors on the
    /// thin map: the odometry is the better witness where the scene's lines mislead (0: off). On
    /// KITTI drive frames 4–6 the newest frame scores an extrinsic 0.5° per axis off above the truth:
    /// seed 11's proposal at frame 40, (−0.02°, −0.05°, −0.19°) off, failed the tests and the held
    /// extrinsic, (−0.41°, −0.56°, −0.67°) off, stayed for five frames. A false jump (the vehicle's)
    /// proposes an extrinsic the newest frame objects to by far: refused (unit test below).
    pub odometry_trust_z: f64,
    /// A wider climb from the proposal, up to this much per axis (degrees), replaces the near one
    /// when the newest frame prefers it by `odometry_escape_z` standard errors: the way out of an
    /// aliased extrinsic that the proposals would otherwise carry along (0: no wider climb). At 2
    /// standard errors it got seeds 46 and 61 out of an aliased first correction; with the
    /// translation estimate they get out without it, and at 2 it took seeds 70, 27, 7 and 16 into
    /// the scene's second mode at frame 50 (drive frame 14), so 5.
    pub odometry_escape_deg: f64,
    pub odometry_escape_z: f64,
    /// A window correction is refused when the kept frames the odometry carried across its last
    /// jump prefer the published extrinsic to it by this many standard errors together: the mount
    /// did not move since, so they are evidence about the same extrinsic (0: off). On KITTI it
    /// refuses the window's jumps into the scene's second mode at drive frames 8–10 (seeds 20,
    /// 26, 30: maxima 0.83°, 0.63°, 0.90° → 0.28°, 0.41°, 0.50°); 72 protocol seeds 0.111° →
    /// 0.109°, 9 seeds changed, 6 of them better. Frames it did not carry do not count: they may
    /// have seen a camera-side shift the odometry cannot see (counting them, the odometry-off runs
    /// of seeds 1–12 went 0.216° → 0.267°).
    pub window_z_older: f64,
    /// A window correction the odometry did not propose is published only when the optima of the
    /// `persist_windows − 1` windows before it that share no frame with it (3 and 6 frames back)
    /// lie within `persist_tol_deg` of it on every rotation axis (on the wide map, within
    /// `coarse_grid_step_deg`; see [`crate::persistence`]).
    /// 1: off.
    pub persist_windows: usize,
    pub persist_tol_deg: f64,
    /// The translation's long-horizon estimate (see [`crate::translation`]): the cells of a
    /// `translation_step_m` lattice within `translation_radius_m` of the initial translation (257
    /// cells at 2 cm and 8 cm), each frame scored at every cell; the best cell over the last `translation_frames` frames
    /// (at least `translation_min_frames`) is published when it lies `translation_min_move_m` or
    /// more from the published translation and those frames prefer it by `translation_z` standard
    /// errors of their paired differences. 0 frames: off.
    pub translation_frames: usize,
    pub translation_min_frames: usize,
    pub translation_radius_m: f64,
    pub translation_step_m: f64,
    pub translation_min_move_m: f64,
    pub translation_z: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            image: ImageConfig::default(),
            lidar: LidarConfig::default(),
            ndt: NdtConfig::default(),
            window: 3,
            local_map_scans: 3,
            alpha: 0.65,
            class_weighting: ClassWeighting::PerPoint,
            coarse_steps: Steps::deg_m(0.4, 0.0),
            coarse_min_steps: Steps::deg_m(0.1, 0.0),
            coarse_grid_step_deg: 0.5,
            coarse_grid_half: 2,
            fine_steps: Steps::deg_m(0.1, 0.02),
            fine_min_steps: Steps::deg_m(0.025, 0.005),
            max_moves: 60,
            max_evaluations: 500,
            grey_radius_px: 3.0,
            grey_enter_fine: 0.4,
            grey_stay_fine: 0.3,
            detection_steps: Steps::deg_m(0.2, 0.0),
            accept_fc: 0.8,
            gate_z: 6.0,
            gate_z_frame: 1.0,
            gate_z_translation: 10.0,
            max_points_per_frame: 2000,
            min_points: 40,
            min_segments: 10,
            max_scan_points: 300_000,
            max_gap_s: 0.5,
            max_offset_deg: 8.0,
            max_offset_m: 0.25,
            max_update_deg: 1.25,
            refine_frames: 18,
            refine_min_frames: 2,
            refine_z: 5.0,
            refine_max_deg: 0.5,
            refine_evaluations: 300,
            refine_frame_evaluations: 2400,
            step_z: 5.0,
            step_min_deg: 0.3,
            step_z_older: 5.0,
            step_evaluations: 500,
            step_max_deg: 0.75,
            odometry_jump_deg: 0.4,
            odometry_z: 2.0,
            odometry_climb_deg: 0.2,
            refine_across_jumps: true,
            odometry_defer_frames: 2,
            odometry_climb_z: 3.0,
            odometry_trust_z: 2.0,
            odometry_escape_deg: 0.75,
            odometry_escape_z: 5.0,
            window_z_older: 2.0,
            persist_windows: 3,
            persist_tol_deg: 0.3,
            translation_frames: 100,
            translation_min_frames: 30,
            translation_radius_m: 0.08,
            translation_step_m: 0.02,
            translation_min_move_m: 0.04,
            translation_z: 4.0,
        }
    }
}

/// A tunable name [`EstimatorConfig::set`] does not know.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UnknownKey(pub String);

impl std::fmt::Display for UnknownKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "unknown tunable {:?}", self.0)
    }
}

impl std::error::Error for UnknownKey {}

/// Why a `KEY=VALUE` setting ([`EstimatorConfig::set_pair`]) was refused; each names the setting.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SetError {
    /// No `=` in it.
    NotAPair(String),
    /// The value is not a number.
    NotANumber(String),
    UnknownKey(UnknownKey),
}

impl std::fmt::Display for SetError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SetError::NotAPair(kv) => write!(f, "{kv:?}: expected KEY=VALUE"),
            SetError::NotANumber(kv) => write!(f, "{kv:?}: the value is not a number"),
            SetError::UnknownKey(k) => write!(f, "{k}"),
        }
    }
}

impl std::error::Error for SetError {}

impl EstimatorConfig {
    /// A `KEY=VALUE` setting (`--set` on the command lines, the examples' arguments) by [`Self::set`].
    pub fn set_pair(&mut self, kv: &str) -> Result<(), SetError> {
        let (key, value) = kv
            .split_once('=')
            .ok_or_else(|| SetError::NotAPair(kv.to_string()))?;
        let v: f64 = value
            .parse()
            .map_err(|_| SetError::NotANumber(kv.to_string()))?;
        self.set(key, v).map_err(SetError::UnknownKey)
    }

    /// Set a tunable by name (command-line `--set` and the daemon's TOML file share these keys).
    /// Steps set the start step, with the smallest step a quarter of it.
    pub fn set(&mut self, key: &str, v: f64) -> Result<(), UnknownKey> {
        match key {
            "alpha" => self.alpha = v as f32,
            "alpha_per_point" => {
                self.class_weighting = if v != 0.0 {
                    ClassWeighting::PerPoint
                } else {
                    ClassWeighting::PerCloud
                }
            }
            "window" => self.window = v as usize,
            "local_map_scans" => self.local_map_scans = v as usize,
            "gate_z" => self.gate_z = v,
            "gate_z_frame" => self.gate_z_frame = v,
            "gate_z_translation" => self.gate_z_translation = v,
            "accept_fc" => self.accept_fc = v,
            "coarse_tau_px" => self.image.coarse_tau_px = v as f32,
            "fine_sigma_px" => self.image.fine_sigma_px = v as f32,
            "fine_contrast_radius_px" => self.image.fine_contrast_radius_px = v as usize,
            "coarse_contrast_radius_px" => self.image.coarse_contrast_radius_px = v as usize,
            "min_segment_px" => self.image.min_segment_px = v,
            "lsd_scale" => self.image.lsd_scale = v,
            "equalize" => self.image.equalize = v != 0.0,
            "orientation_overlap_deg" => self.image.orientation_overlap_deg = v as f32,
            "grey_radius_px" => self.grey_radius_px = v as f32,
            "grey_enter_fine" => self.grey_enter_fine = v as f32,
            "grey_stay_fine" => self.grey_stay_fine = v as f32,
            "max_points_per_frame" => self.max_points_per_frame = v as usize,
            "max_moves" => self.max_moves = v as usize,
            "max_evaluations" => self.max_evaluations = v as usize,
            "max_update_deg" => self.max_update_deg = v,
            "max_offset_deg" => self.max_offset_deg = v,
            "max_offset_m" => self.max_offset_m = v,
            "refine_frames" => self.refine_frames = v as usize,
            "refine_min_frames" => self.refine_min_frames = v as usize,
            "refine_z" => self.refine_z = v,
            "refine_max_deg" => self.refine_max_deg = v,
            "refine_evaluations" => self.refine_evaluations = v as usize,
            "refine_frame_evaluations" => self.refine_frame_evaluations = v as usize,
            "step_z" => self.step_z = v,
            "step_min_deg" => self.step_min_deg = v,
            "step_evaluations" => self.step_evaluations = v as usize,
            "step_z_older" => self.step_z_older = v,
            "step_max_deg" => self.step_max_deg = v,
            "odometry_jump_deg" => self.odometry_jump_deg = v,
            "odometry_z" => self.odometry_z = v,
            "odometry_climb_deg" => self.odometry_climb_deg = v,
            "refine_across_jumps" => self.refine_across_jumps = v != 0.0,
            "odometry_defer_frames" => self.odometry_defer_frames = v as usize,
            "odometry_climb_z" => self.odometry_climb_z = v,
            "odometry_trust_z" => self.odometry_trust_z = v,
            "odometry_escape_deg" => self.odometry_escape_deg = v,
            "odometry_escape_z" => self.odometry_escape_z = v,
            "window_z_older" => self.window_z_older = v,
            "persist_windows" => self.persist_windows = v as usize,
            "persist_tol_deg" => self.persist_tol_deg = v,
            "translation_frames" => self.translation_frames = v as usize,
            "translation_min_frames" => self.translation_min_frames = v as usize,
            "translation_radius_m" => self.translation_radius_m = v,
            "translation_step_m" => self.translation_step_m = v,
            "translation_min_move_m" => self.translation_min_move_m = v,
            "translation_z" => self.translation_z = v,
            // The start step, with the smallest step a quarter of it.
            "fine_trans_step_m" => {
                (self.fine_steps.trans, self.fine_min_steps.trans) = (v, v / 4.0)
            }
            "fine_rot_step_deg" => {
                (self.fine_steps.rot, self.fine_min_steps.rot) =
                    (v.to_radians(), v.to_radians() / 4.0)
            }
            "coarse_rot_step_deg" => {
                (self.coarse_steps.rot, self.coarse_min_steps.rot) =
                    (v.to_radians(), v.to_radians() / 4.0)
            }
            "coarse_grid_half" => self.coarse_grid_half = v as i32,
            "coarse_grid_step_deg" => self.coarse_grid_step_deg = v,
            "min_jump_m" => self.lidar.min_jump_m = v as f32,
            "vertical_jump_rel" => self.lidar.vertical_jump_rel = v as f32,
            "horizontal_jump_rel" => self.lidar.horizontal_jump_rel = v as f32,
            "neighbour_rel" => self.lidar.neighbour_rel = v as f32,
            "min_cluster_points" => self.lidar.min_cluster_points = v as usize,
            "min_line_px" => self.lidar.min_line_px = v as f32,
            "full_weight_jump_m" => self.lidar.full_weight_jump_m = v as f32,
            "max_range_m" => self.lidar.max_range_m = v as f32,
            "min_vertical_span_deg" => self.lidar.min_vertical_span_deg = v as f32,
            "max_line_width_px" => self.lidar.max_line_width_px = v as f32,
            "deskew" => self.lidar.deskew = v != 0.0,
            // 1: rows and columns from the measured angular grid, whatever the scan order.
            "ring_grid" => {
                self.lidar.ring_mode = if v != 0.0 {
                    crate::lidar_features::RingMode::Grid
                } else {
                    crate::lidar_features::RingMode::ScanOrder
                }
            }
            "image_delay_s" => {
                self.lidar.image_delay_s = v;
                self.lidar.image_delay_known = true;
            }
            "ndt_resolution_m" => self.ndt.resolution_m = v as f32,
            "ndt_voxel_m" => self.ndt.source_voxel_m = v as f32,
            "ndt_max_iterations" => self.ndt.max_iterations = v as usize,
            "ndt_epsilon" => self.ndt.epsilon = v,
            "ndt_coarse_epsilon" => self.ndt.coarse_epsilon = v,
            "sweep_clockwise" => {
                self.lidar.sweep = if v != 0.0 {
                    crate::lidar_features::Sweep::Clockwise
                } else {
                    crate::lidar_features::Sweep::CounterClockwise
                }
            }
            _ => return Err(UnknownKey(key.to_string())),
        }
        Ok(())
    }
}
