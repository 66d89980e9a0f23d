//! The per-frame update: features → local map → window → detection → adaptive search → gate.

use nalgebra::Matrix6;

use crate::camera::Camera;
pub use crate::decide::jump::shifted_by_jump;
use crate::decide::{self, Evidence, jump, refinement, window};
use crate::geometry::{Intrinsics, Pose, Projection};
use crate::image_features::{
    Detail, ImageError, ImageFeatures, ImageStats, ImageView, ScoreMap, ScoreMaps,
};
use crate::lidar_features::{LidarFeatures, LidarStats, PointsSoA, ScanError, ScanView};
use crate::local_map::LocalMap;
pub use crate::local_map::{LocalMapStatus, MountJump, ResetReason};
use crate::persistence::Persistence;
use crate::score::{Stage, WindowFrame};
use crate::search::{Bounds, Neighbourhood, Searcher};
use crate::time_offset::TimeOffsetProfile;
use crate::translation::TranslationProfile;

pub use crate::config::{EstimatorConfig, SetError, UnknownKey};

/// What the estimator says about the calibration after a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CalibrationState {
    /// The verdict is calibrated, as on the frame before: nothing to correct.
    Monitoring,
    /// The verdict is miscalibrated ([`FrameReport::miscalibrated`]): this frame published a
    /// correction, or holds an odometry jump the image has yet to confirm.
    Correcting,
    /// The first calibrated verdict after `correcting` frames: the corrections have ended.
    Converged,
    /// The frame had too few line features (sky, fog, blank image, no discontinuities): no update.
    Featureless,
}

impl CalibrationState {
    pub fn name(self) -> &'static str {
        match self {
            CalibrationState::Monitoring => "monitoring",
            CalibrationState::Correcting => "correcting",
            CalibrationState::Converged => "converged",
            CalibrationState::Featureless => "featureless",
        }
    }
}

/// Which test published a frame's new extrinsic. Operators (and the evaluator) use it to see which
/// path moves the calibration, and how far each one's changes can be trusted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpdateSource {
    /// The window search's result beat the published extrinsic in every frame of the window, the
    /// windows before it found the same, and their frames together prefer it by `gate_z` standard
    /// errors (see `persist_windows`).
    Window,
    /// The newest frame alone preferred a shifted extrinsic that the window's older frames object
    /// to: a mount shift caught on the frame it happened.
    NewestFrame,
    /// A mount shift the LiDAR odometry saw (NDT's rotation departing from the vehicle's motion),
    /// carried into the extrinsic and confirmed by the newest frame against the older ones.
    OdometryJump,
    /// The rotation-only refinement over the frames since the last correction.
    Refinement,
    /// The translation's long-horizon estimate (see [`crate::translation`]).
    Translation,
}

impl UpdateSource {
    pub const ALL: [UpdateSource; 5] = [
        UpdateSource::Window,
        UpdateSource::NewestFrame,
        UpdateSource::OdometryJump,
        UpdateSource::Refinement,
        UpdateSource::Translation,
    ];

    pub fn name(self) -> &'static str {
        match self {
            UpdateSource::Window => "window",
            UpdateSource::NewestFrame => "newest-frame",
            UpdateSource::OdometryJump => "odometry-jump",
            UpdateSource::Refinement => "refinement",
            UpdateSource::Translation => "translation",
        }
    }
}

/// Everything the estimator reports for one frame.
#[derive(Clone, Copy, Debug)]
pub struct FrameReport {
    pub seq: u64,
    pub state: CalibrationState,
    /// The extrinsic to publish after this frame (`T_cam_lidar`).
    pub extrinsic: Pose,
    /// The test that published a new extrinsic on this frame; `None` when the extrinsic was held.
    pub update: Option<UpdateSource>,
    /// The verdict on the extrinsic in effect when the frame arrived: this frame's evidence says it
    /// is wrong. That is, a test published a correction of it ([`Self::update`]), or the LiDAR
    /// odometry saw the mount move and the image has not confirmed the move yet (it is retried on
    /// the next frames). F_c alone is no verdict: at the KITTI calibration it spans 0.5–1.0.
    pub miscalibrated: bool,
    /// F_c of the published extrinsic over the window.
    pub confidence: f64,
    /// F_c of the previously published extrinsic, before this frame's search.
    pub confidence_before: f64,
    /// 6×6 covariance of `[rx, ry, rz, tx, ty, tz]` (rad², m²), camera frame, left perturbation.
    pub covariance: Matrix6<f64>,
    pub stage: Stage,
    pub window_len: usize,
    pub points_h: usize,
    pub points_v: usize,
    pub image: ImageStats,
    pub lidar: LidarStats,
    pub local_map: LocalMapStatus,
    pub moves: usize,
    pub evaluations: usize,
    pub grey_share: f32,
    /// The refinement took the climb [`Estimator::refine_ahead`] ran before this frame.
    pub climbed_ahead: bool,
    /// The window's optimum beats the published extrinsic in every frame of a full window: a
    /// suspicion, not a verdict (the gate's other tests decide that). The daemon's CPU budget
    /// looks at every frame while there is one.
    pub window_disagrees: bool,
    /// The LiDAR-to-image time offset in effect after this frame ([`Estimator::time_offset_s`]).
    pub time_offset_s: f64,
}

/// The output of the feature stages, input of [`Estimator::search`].
#[derive(Clone, Copy, Debug)]
pub struct Prepared {
    pub image: ImageStats,
    pub lidar: LidarStats,
    pub local_map: LocalMapStatus,
}

/// The next frame's image stage (see [`Estimator::stages`]): line segments, distance transforms and
/// score maps, written into the slot the next frame takes.
pub struct ImageStage<'a> {
    features: &'a mut ImageFeatures,
    maps: &'a mut ScoreMaps,
    row_start: usize,
}

impl ImageStage<'_> {
    pub fn run(&mut self, image: &ImageView<'_>) -> Result<ImageStats, UpdateError> {
        self.features
            .process(image, self.row_start, self.maps)
            .map_err(UpdateError::Image)
    }

    /// [`ImageStage::run`] in two halves: the line segments of `image` (most of the time) …
    pub fn detect(&mut self, image: &ImageView<'_>) -> Result<(), UpdateError> {
        self.features
            .detect(image, self.row_start)
            .map_err(UpdateError::Image)
    }

    /// … and the maps from them, best run just before the search (see [`ImageFeatures::render`]).
    pub fn render(&mut self) -> Result<ImageStats, UpdateError> {
        self.features.render(self.maps).map_err(UpdateError::Image)
    }
}

/// The next frame's LiDAR stage (see [`Estimator::stages`]): line points, NDT registration against
/// the local map.
pub struct LidarStage<'a> {
    local: &'a mut LocalMap,
    k: Intrinsics,
    extrinsic: Pose,
}

impl LidarStage<'_> {
    pub fn run(
        &mut self,
        scan: &ScanView<'_>,
        stamp_s: f64,
    ) -> Result<(LidarStats, LocalMapStatus), UpdateError> {
        LidarFeatures::validate(scan).map_err(UpdateError::Scan)?;
        Ok(self.ingest(scan, stamp_s))
    }

    /// [`LidarStage::run`] on a scan already validated.
    fn ingest(&mut self, scan: &ScanView<'_>, stamp_s: f64) -> (LidarStats, LocalMapStatus) {
        self.local.ingest(scan, stamp_s, &self.k, &self.extrinsic)
    }
}

/// Why a frame was refused (the estimator's state is unchanged).
#[derive(Clone, Debug, PartialEq)]
pub enum UpdateError {
    Image(ImageError),
    Scan(ScanError),
}

impl std::fmt::Display for UpdateError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            UpdateError::Image(e) => write!(f, "image: {e}"),
            UpdateError::Scan(e) => write!(f, "scan: {e}"),
        }
    }
}

impl std::error::Error for UpdateError {}

/// The online estimator. All buffers are sized in [`Estimator::new`].
pub struct Estimator {
    cfg: EstimatorConfig,
    k: Intrinsics,
    initial: Pose,
    accepted: Pose,
    covariance: Matrix6<f64>,
    confidence: f64,
    stage: Stage,
    correcting: bool,
    /// The image has corrected the extrinsic itself (window or newest-frame path) since the start:
    /// until then an odometry jump carries the initial extrinsic's error along, and a refinement
    /// from there climbs within its bound into whatever the scene prefers (protocol seed 2: 1.05°
    /// to 1.43° at frame 14, before the window's correction at 27).
    image_corrected: bool,
    /// A jump the odometry saw that no frame confirmed yet, and the kept frames since it (its own
    /// included): tested again with the next frame (see `odometry_defer_frames`).
    pending_jump: Option<(Pose, usize)>,
    /// One bit per recent search, the newest in bit 0: its frame was kept; it published a shift (a
    /// change that may have taken a mount's move in: not a refinement's or the translation's).
    kept_recent: u32,
    shifted_recent: u32,
    image: ImageFeatures,
    local: LocalMap,
    /// `kept_frames + 1` slots: the spare receives the incoming frame, so a featureless frame never
    /// evicts a good one.
    frames: Vec<WindowFrame>,
    /// Slot indices of the kept frames, oldest first: the score window is the newest `window` of them,
    /// the refinement window the newest `epoch`.
    order: Vec<usize>,
    /// How many of the newest kept frames came after the last correction (the frames that supported
    /// it included); 0 until the first correction: the initial extrinsic is trusted over the scene's
    /// optimum, which wanders with the scene by 0.1–0.3° even when nothing moved.
    epoch: usize,
    /// How many of the newest kept frames saw the current mount as far as the estimator knows: since
    /// the last change the image detected, carried across confirmed odometry jumps (see
    /// `refine_across_jumps`). At least `epoch` once a correction was made.
    mount_frames: usize,
    spare: usize,
    searcher: Searcher,
    translation: TranslationProfile,
    /// The time offset's estimate, where the rig does not state it (see `image_delay_known`).
    time_offset: TimeOffsetProfile,
    /// The window optima of the last frames, for the window gate's persistence test.
    persistence: Persistence,
    /// The last [`WindowFrame::id`] given.
    next_frame_id: u64,
    /// First image row the next image is processed from: the highest projected line point of the
    /// newest frame, less `ROW_MARGIN_PX` (0 until a frame has been seen).
    row_start: usize,
    /// The next frame's refinement climb, run ahead of it by [`Estimator::refine_ahead`].
    ahead: Option<refinement::Ahead>,
}

/// Rows kept above the highest line point seen: covers a few degrees of pitch change between frames.
const ROW_MARGIN_PX: f32 = 60.0;

impl Estimator {
    /// The estimator of a rectified (pinhole) camera.
    pub fn new(cfg: EstimatorConfig, k: Intrinsics, initial: Pose) -> Self {
        Self::with_camera(cfg, &Camera::pinhole(k), initial)
    }

    /// The estimator of any camera: images are taken at the camera's size, resampled into its
    /// pinhole view where it is distorted or finer than that ([`Camera::view`]), and the search
    /// projects through the view's `K` (see [`crate::camera`]).
    pub fn with_camera(cfg: EstimatorConfig, camera: &Camera, initial: Pose) -> Self {
        let k = camera.view();
        let (w, h) = (k.width as usize, k.height as usize);
        // Wide maps for the frames the score window may hold and the spare only: the refinement's
        // older frames are scored on the thin maps alone (see `pass_coarse_maps`).
        let frames = (0..cfg.kept_frames() + 1)
            .map(|i| WindowFrame {
                maps: if i <= cfg.coarse_frames() {
                    ScoreMaps::new(w, h)
                } else {
                    ScoreMaps::fine_only(w, h)
                },
                weighting: cfg.class_weighting,
                ..WindowFrame::new(0, 0, cfg.max_points_per_frame)
            })
            .collect();
        Estimator {
            image: ImageFeatures::with_camera(camera, cfg.image.clone()),
            local: LocalMap::new(&cfg),
            frames,
            order: Vec::with_capacity(cfg.kept_frames()),
            epoch: 0,
            mount_frames: 0,
            spare: 0,
            searcher: Searcher::new(),
            translation: TranslationProfile::new(
                cfg.translation_radius_m,
                cfg.translation_step_m,
                cfg.translation_frames,
            ),
            time_offset: TimeOffsetProfile::new(if cfg.lidar.image_delay_known {
                0
            } else {
                cfg.translation_frames
            }),
            persistence: Persistence::default(),
            next_frame_id: 0,
            row_start: 0,
            ahead: None,
            k,
            initial,
            accepted: initial,
            covariance: Matrix6::identity() * 1e-4,
            confidence: 0.0,
            stage: Stage::Coarse,
            correcting: false,
            image_corrected: false,
            pending_jump: None,
            kept_recent: 0,
            shifted_recent: 0,
            cfg,
        }
    }

    pub fn config(&self) -> &EstimatorConfig {
        &self.cfg
    }

    /// The intrinsics the search projects through: the camera's pinhole view ([`Camera::view`]).
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.k
    }

    /// The extrinsic currently published.
    pub fn extrinsic(&self) -> Pose {
        self.accepted
    }

    /// The LiDAR-to-image time offset the sweeps are de-skewed to (seconds, see `image_delay_s`):
    /// the configured one, or where the rig does not state it, the online estimate.
    pub fn time_offset_s(&self) -> f64 {
        self.cfg.lidar.image_delay_s
    }

    /// Restart from a given extrinsic (persisted state), keeping the search bounds of the initial one.
    pub fn set_extrinsic(&mut self, t: Pose) {
        self.accepted = t;
    }

    /// The detail of the image stage from the next image on: [`Detail::Coarse`] scales a frame's
    /// work down when the cores are taken.
    pub fn set_image_detail(&mut self, detail: Detail) {
        self.image.set_detail(detail);
    }

    /// Forget the window and the local map (a seam in the input).
    pub fn reset(&mut self) {
        self.ahead = None;
        self.order.clear();
        self.epoch = 0;
        self.mount_frames = 0;
        self.pending_jump = None;
        self.persistence.clear();
        self.time_offset.restart();
        self.local.reset();
    }

    /// The line points of the newest window frame (for overlays).
    pub fn newest_lines(&self) -> Option<(&PointsSoA, &PointsSoA)> {
        self.order
            .last()
            .map(|&i| (&self.frames[i].horizontal, &self.frames[i].vertical))
    }

    /// Window score of an arbitrary extrinsic (diagnostics: score profiles, overlays).
    pub fn window_score(&self, t: &Pose, stage: Stage) -> f64 {
        let p = Projection::new(&self.k, t);
        let skip = self.order.len().saturating_sub(self.cfg.window.max(1));
        self.order[skip..]
            .iter()
            .map(|&i| self.frames[i].score(&p, stage, self.cfg.alpha) as f64)
            .sum()
    }

    /// Per-cloud mean scores `(horizontal, vertical)` of the newest frame for an extrinsic.
    pub fn newest_cloud_scores(&self, t: &Pose, stage: Stage) -> Option<(f32, f32)> {
        let &i = self.order.last()?;
        let f = &self.frames[i];
        let p = Projection::new(&self.k, t);
        let maps = f.maps(stage);
        let mean = |c: &PointsSoA, map| {
            if c.is_empty() {
                0.0
            } else {
                crate::score::sum_cloud(map, c, &p) / c.len() as f32
            }
        };
        Some((
            mean(&f.horizontal, &maps[crate::image_features::HORIZONTAL]),
            mean(&f.vertical, &maps[crate::image_features::VERTICAL]),
        ))
    }

    /// Squared distance (px²) of every pixel of the last image to its nearest kept line.
    pub fn last_line_distance2(&self) -> &[f32] {
        self.image.dist2()
    }

    /// The kept image segments of the last image.
    /// The grayscale the last image's lines were found in (the camera's pinhole view),
    /// `width × height` of [`Estimator::intrinsics`].
    pub fn view_gray(&self) -> &[u8] {
        self.image.gray()
    }

    pub fn segments(&self) -> &[[f32; 4]] {
        self.image.segments()
    }

    /// One frame: an image and the LiDAR scan taken with it, `stamp_s` the scan time in seconds.
    /// Both feature stages run side by side ([`Estimator::prepare`]), then the search
    /// ([`Estimator::search`]). On error the estimator's state is unchanged.
    pub fn update(
        &mut self,
        image: &ImageView<'_>,
        scan: &ScanView<'_>,
        stamp_s: f64,
        seq: u64,
    ) -> Result<FrameReport, UpdateError> {
        let prepared = self.prepare(image, scan, stamp_s)?;
        Ok(self.search(seq, prepared))
    }

    /// Both feature stages, image and LiDAR (with the local map), in parallel.
    pub fn prepare(
        &mut self,
        image: &ImageView<'_>,
        scan: &ScanView<'_>,
        stamp_s: f64,
    ) -> Result<Prepared, UpdateError> {
        LidarFeatures::validate(scan).map_err(UpdateError::Scan)?;
        self.image.check(image).map_err(UpdateError::Image)?;
        self.prepare_beside(scan, stamp_s, |img| img.run(image))
    }

    /// The rest of a frame whose image's line segments [`ImageStage::detect`] already found: its
    /// maps beside the LiDAR stage. On error the estimator's state is unchanged.
    pub fn prepare_detected(
        &mut self,
        scan: &ScanView<'_>,
        stamp_s: f64,
    ) -> Result<Prepared, UpdateError> {
        LidarFeatures::validate(scan).map_err(UpdateError::Scan)?;
        if !self.image.has_detection() {
            return Err(UpdateError::Image(ImageError::NotDetected));
        }
        self.prepare_beside(scan, stamp_s, |img| img.render())
    }

    /// `image` (some image stage) beside the LiDAR stage on a validated scan.
    fn prepare_beside(
        &mut self,
        scan: &ScanView<'_>,
        stamp_s: f64,
        image: impl FnOnce(&mut ImageStage<'_>) -> Result<ImageStats, UpdateError> + Send,
    ) -> Result<Prepared, UpdateError> {
        let (mut img, mut lidar) = self.stages();
        let (image, (lidar, local_map)) =
            rayon::join(|| image(&mut img), || lidar.ingest(scan, stamp_s));
        Ok(Prepared {
            image: image?,
            lidar,
            local_map,
        })
    }

    /// The two feature stages of the next frame as separate borrows, to run at different times or
    /// on different threads (a camera frame that arrives before its scan has its image stage run
    /// while the scan is still being swept); [`Estimator::search`] then takes their results.
    pub fn stages(&mut self) -> (ImageStage<'_>, LidarStage<'_>) {
        let Estimator {
            image,
            frames,
            local,
            spare,
            row_start,
            k,
            accepted,
            ..
        } = self;
        (
            ImageStage {
                features: image,
                maps: &mut frames[*spare].maps,
                row_start: *row_start,
            },
            LidarStage {
                local,
                k: *k,
                extrinsic: *accepted,
            },
        )
    }

    /// The image stage alone (for per-stage timing); pair it with [`Estimator::prepare_lidar`].
    pub fn prepare_image(&mut self, image: &ImageView<'_>) -> Result<ImageStats, UpdateError> {
        self.stages().0.run(image)
    }

    /// The LiDAR stage alone: features, NDT registration, local map.
    pub fn prepare_lidar(
        &mut self,
        scan: &ScanView<'_>,
        stamp_s: f64,
    ) -> Result<(LidarStats, LocalMapStatus), UpdateError> {
        self.stages().1.run(scan, stamp_s)
    }

    /// The odometry alone on a scan, NDT onto the one before (the check for a mount that jumped),
    /// for a frame that is not searched: its scan gets no line points and joins no merged map.
    pub fn prepare_odometry(
        &mut self,
        scan: &ScanView<'_>,
        stamp_s: f64,
    ) -> Result<LocalMapStatus, UpdateError> {
        LidarFeatures::validate(scan).map_err(UpdateError::Scan)?;
        Ok(self.local.register(scan, stamp_s))
    }

    /// The rest of the LiDAR stage for the scan [`Estimator::prepare_odometry`] took last, whose
    /// frame is searched after all (its odometry saw a jump): what [`Estimator::prepare_lidar`]
    /// would have given.
    pub fn prepare_lines(
        &mut self,
        scan: &ScanView<'_>,
        status: LocalMapStatus,
    ) -> (LidarStats, LocalMapStatus) {
        let (k, t) = (self.k, self.accepted);
        self.local.add_lines(scan, status, &k, &t)
    }

    /// The search stage on a prepared frame: select its points, push it into the window, detect,
    /// climb, gate, and report.
    pub fn search(&mut self, seq: u64, prepared: Prepared) -> FrameReport {
        let Prepared {
            image,
            lidar,
            local_map,
        } = prepared;
        self.kept_recent <<= 1;
        self.shifted_recent <<= 1;
        let step_m = match local_map {
            LocalMapStatus::Registered { step_m, .. } => step_m,
            LocalMapStatus::Reset(_) => 0.0,
        };
        // A frame at rest adds no evidence the last did not (OpenCalib's frame looped: the window
        // path took the scene's bias, the translation profile moved 3 cm after 29 copies).
        let fresh = crate::persistence::new_view(
            step_m,
            image.line_overlap,
            self.cfg.window * self.cfg.persist_windows,
        );
        let odometry_jump = match local_map {
            LocalMapStatus::Registered { jump, .. } => jump,
            LocalMapStatus::Reset(_) => {
                // The jump's frames and the ones after no longer join up.
                self.pending_jump = None;
                None
            }
        };
        let spare = self.spare;
        self.select_points(spare);
        self.row_start = self.highest_row(spare);
        let frame = &mut self.frames[spare];
        frame.seq = seq;
        // New contents: the searcher's cached scores of whatever the slot held before do not apply.
        self.next_frame_id += 1;
        frame.id = self.next_frame_id;
        let (nh, nv) = (frame.horizontal.len(), frame.vertical.len());
        let mut report = FrameReport {
            seq,
            state: CalibrationState::Featureless,
            extrinsic: self.accepted,
            update: None,
            miscalibrated: false,
            confidence: self.confidence,
            confidence_before: self.confidence,
            covariance: self.covariance,
            stage: self.stage,
            window_len: self.order.len().min(self.cfg.window.max(1)),
            points_h: nh,
            points_v: nv,
            image,
            lidar,
            local_map,
            moves: 0,
            evaluations: 0,
            grey_share: 0.0,
            climbed_ahead: false,
            window_disagrees: false,
            time_offset_s: self.cfg.lidar.image_delay_s,
        };
        if nh + nv < self.cfg.min_points || image.segments_kept < self.cfg.min_segments {
            return report;
        }
        self.kept_recent |= 1;
        // A jump told late counts the kept frames among its scans; it is dropped when a shift was
        // published on one of them (one that may have taken the mount's move in already).
        let odometry_jump =
            odometry_jump.and_then(|j| jump::among_kept(j, self.kept_recent, self.shifted_recent));
        // Past the frames that never enter the window: a climb run ahead stays for the next frame.
        let ahead = self.ahead.take();
        let n = self.push(spare);
        report.window_len = n;

        let mut kept: [&WindowFrame; MAX_KEPT] = [&self.frames[spare]; MAX_KEPT];
        let m = self.order.len().min(MAX_KEPT);
        for (slot, &i) in kept
            .iter_mut()
            .zip(self.order[self.order.len() - m..].iter())
        {
            *slot = &self.frames[i];
        }
        let kept = &kept[..m];
        let window = &kept[m - n..];
        let k = self.k;

        let before = self.searcher.neighbourhood(
            window,
            &k,
            &self.accepted,
            self.stage,
            self.cfg.alpha,
            self.cfg.detection_steps,
        );
        report.confidence_before = before.fraction_lower;

        // The window's proposal: the coarse climb on the wide map every frame (it keeps a sudden
        // mount shift of a degree within reach of the fine stage), then, once enough points sit
        // near lines, the fine 6-DoF climb on the thin map from there.
        let bounds = self.bounds();
        let coarse = decide::coarse_search(&mut self.searcher, &self.cfg, window, &k, &bounds);
        // Coarse ↔ fine on the grey-area share of the newest frame at the coarse result: the share of
        // its points within `grey_radius_px` of an image line (from the newest image's distance
        // transform), with hysteresis.
        let grey = window[n - 1].grey_share(
            &Projection::new(&k, &coarse.pose),
            self.image.dist2(),
            k.width as usize,
            self.cfg.grey_radius_px,
        );
        report.grey_share = grey;
        self.stage = match self.stage {
            Stage::Coarse if grey >= self.cfg.grey_enter_fine => Stage::Fine,
            Stage::Fine if grey < self.cfg.grey_stay_fine => Stage::Coarse,
            s => s,
        };
        report.stage = self.stage;
        let ev = Evidence {
            cfg: &self.cfg,
            k,
            kept,
            n,
            stage: self.stage,
            bounds,
            epoch: self.epoch,
            mount_frames: self.mount_frames,
        };
        let climbed = match ev.stage {
            Stage::Fine => window::propose_fine(&mut self.searcher, &ev, &coarse),
            Stage::Coarse => coarse,
        };
        report.moves = climbed.moves;
        report.evaluations = climbed.evaluations + 2 * crate::search::NEIGHBOURS;

        // The paths in order; the first verdict is published.
        let gate = window::decide(&mut self.searcher, &ev, &climbed, &self.persistence);
        report.window_disagrees = gate.disagrees;
        // An unconfirmed jump is retried only while nothing else changed the extrinsic.
        let pending = self.pending_jump.take();
        let verdict = gate.verdict.or_else(|| {
            let j = jump::decide(&mut self.searcher, &ev, odometry_jump, pending);
            self.pending_jump = j.pending;
            j.verdict
        });
        let verdict = verdict.or_else(|| {
            let r = refinement::decide(&mut self.searcher, &ev, self.image_corrected, ahead);
            report.climbed_ahead = r.climbed_ahead;
            r.verdict
        });
        let mut published = before;
        // The mount's move the odometry saw, in the camera frame, and the newest frames that saw
        // the new mount: the older frames are carried by it once the borrows of this search end.
        let mut carry: Option<(Pose, usize)> = None;
        if let Some(v) = &verdict {
            self.accepted = v.pose;
            report.update = Some(v.source);
            published = v.neighbourhood;
            // Until the image itself corrects, an odometry jump carries the initial extrinsic's
            // error along (see `image_corrected`).
            self.image_corrected |=
                matches!(v.source, UpdateSource::Window | UpdateSource::NewestFrame);
            if let Some(frames) = v.restarts {
                self.epoch = frames;
                match v.carry {
                    Some(l) => carry = Some((l, frames)),
                    None => self.mount_frames = frames,
                }
            }
        }
        if let Some(v) = decide::translation::decide(
            &ev,
            &mut self.searcher,
            &mut self.translation,
            &self.accepted,
            self.local.motion(),
            fresh,
            verdict.is_none(),
        ) {
            self.accepted = v.pose;
            report.update = Some(v.source);
            published = v.neighbourhood;
        }
        report.time_offset_s = self.estimate_time_offset(report.update, fresh);
        self.conclude(&mut report, &published, carry, gate.optimum, fresh);
        report
    }

    /// Observes the newest frame for the time offset's estimate and takes a change of it when no
    /// path changed the extrinsic on this frame; returns the offset in effect. A correction the
    /// image or the odometry made restarts the evidence: frames scored about a rotation that was
    /// wrong prefer whatever offset hides some of its error (16 rings under drift, kept across
    /// corrections, walked to −12 ms on 3 of 12 runs).
    fn estimate_time_offset(&mut self, update: Option<UpdateSource>, fresh: bool) -> f64 {
        if self.cfg.lidar.image_delay_known {
            return self.cfg.lidar.image_delay_s;
        }
        if update
            .is_some_and(|u| !matches!(u, UpdateSource::Refinement | UpdateSource::Translation))
        {
            self.time_offset.restart();
        }
        let velocity = self.local.velocity();
        // As the translation path: a sweep that moved less than one lattice step tells little.
        let moved = velocity.0.norm() / self.cfg.lidar.rate_hz > self.cfg.translation_step_m;
        if fresh
            && moved
            && let Some(&newest) = self.order.last()
        {
            self.time_offset.observe(
                &self.frames[newest],
                &self.k,
                &self.accepted,
                self.cfg.alpha,
                velocity,
            );
        }
        if update.is_none()
            && let Some(p) = self
                .time_offset
                .proposal(self.cfg.translation_min_frames, self.cfg.translation_z)
        {
            // Beyond half a sweep the image would pair with another scan.
            let bound = 0.5 / self.cfg.lidar.rate_hz;
            let s = (self.cfg.lidar.image_delay_s + p.shift_s).clamp(-bound, bound);
            self.cfg.lidar.image_delay_s = s;
            self.local.set_image_delay(s);
            self.time_offset.restart();
            self.translation.restart();
        }
        self.cfg.lidar.image_delay_s
    }

    /// The verdict and state of a searched frame, and what the next frames keep of it: the
    /// published neighbourhood, the window's optimum for the persistence test, the older frames
    /// carried across a jump.
    fn conclude(
        &mut self,
        report: &mut FrameReport,
        published: &Neighbourhood,
        carry: Option<(Pose, usize)>,
        optimum: Option<Pose>,
        fresh: bool,
    ) {
        self.confidence = published.fraction_lower;
        self.covariance = published.covariance;
        report.miscalibrated = report.update.is_some() || self.pending_jump.is_some();
        // The state follows the verdict alone; F_c does not enter it (at the KITTI calibration it
        // spans 0.5–1.0, and a state taken from it said `correcting` on 44 % of a calibrated drive).
        report.state = if report.miscalibrated {
            self.correcting = true;
            CalibrationState::Correcting
        } else if std::mem::take(&mut self.correcting) {
            CalibrationState::Converged
        } else {
            CalibrationState::Monitoring
        };
        // The optima are of the mount: a change the image made leaves them as they are; a jump
        // the odometry saw moves them with the mount. This frame's window straddles the jump.
        match carry {
            Some((l, _)) => {
                self.persistence.carry(&l);
                self.persistence.record(None, fresh);
            }
            None => self.persistence.record(optimum, fresh),
        }
        report.extrinsic = self.accepted;
        report.confidence = self.confidence;
        report.covariance = self.covariance;
        if let Some((l, newest)) = carry {
            self.carry_older_frames(&l, newest);
        }
        if report
            .update
            .is_some_and(|u| !matches!(u, UpdateSource::Refinement | UpdateSource::Translation))
        {
            self.shifted_recent |= 1;
        }
    }

    /// Pushes the frame in slot `spare` as the newest kept frame (the evicted oldest becomes the
    /// spare) and returns the score window's length.
    fn push(&mut self, spare: usize) -> usize {
        if self.order.len() == self.cfg.kept_frames() {
            self.spare = self.order.remove(0);
        } else {
            self.spare = (0..self.frames.len())
                .find(|i| *i != spare && !self.order.contains(i))
                .unwrap_or(spare);
        }
        self.order.push(spare);
        self.pass_coarse_maps();
        if self.epoch > 0 {
            self.epoch = (self.epoch + 1).min(self.order.len());
        }
        self.mount_frames = (self.mount_frames + 1).min(self.order.len());
        // The window restarts at a mount shift the newest frame detected: frames from before it saw
        // the old mount and are no evidence about the new one.
        let mut n = self.order.len().min(self.cfg.window.max(1));
        if self.epoch > 0 {
            n = n.min(self.epoch);
        }
        n
    }

    /// Where a search starts and what it may not leave.
    fn bounds(&self) -> Bounds {
        Bounds {
            reference: self.initial,
            max_rot: self.cfg.max_offset_deg.to_radians(),
            max_trans: self.cfg.max_offset_m,
            start: self.accepted,
            max_update_rot: self.cfg.max_update_deg.to_radians(),
        }
    }

    /// Runs the next frame's refinement climb now, over the kept frames it would climb over: the
    /// refinement climbs over its frames but the newest, which joins only its test, so the climb
    /// (about half of a search's time on KITTI) can run between frames, off the path from a scan to
    /// its estimate. The next [`Estimator::search`] uses it when it reaches the refinement on those
    /// frames from the same extrinsic (nothing else changed it), and climbs itself otherwise: the
    /// estimates are the same whether this runs or not.
    pub fn refine_ahead(&mut self) {
        self.ahead = None;
        if self.order.is_empty() {
            return;
        }
        // The counters as the next frame's search will have them once the frame is pushed.
        let m = (self.order.len() + 1)
            .min(self.cfg.kept_frames())
            .min(MAX_KEPT);
        let epoch = if self.epoch > 0 { self.epoch + 1 } else { 0 };
        let mount_frames = self.mount_frames + 1;
        let Some(span) = refinement::span(&self.cfg, self.image_corrected, epoch, mount_frames, m)
        else {
            return;
        };
        let climb = span - 1;
        let mut frames: [&WindowFrame; MAX_KEPT] = [&self.frames[self.spare]; MAX_KEPT];
        let mut ids = [0u64; MAX_KEPT];
        for ((slot, id), &i) in frames
            .iter_mut()
            .zip(ids.iter_mut())
            .zip(&self.order[self.order.len() - climb..])
        {
            *slot = &self.frames[i];
            *id = self.frames[i].id;
        }
        let bounds = self.bounds();
        let outcome = refinement::climb(
            &mut self.searcher,
            &self.cfg,
            &self.k,
            &frames[..climb],
            &bounds,
            &bounds.start,
            self.cfg.fine_steps,
        );
        self.ahead = Some(refinement::Ahead {
            start: self.accepted,
            ids,
            frames: climb,
            outcome,
        });
    }

    /// Move the points of every kept frame but the `newest` by the mount's move `l` (a rotation
    /// about the camera's centre, in the camera frame), so that the published extrinsic projects them
    /// as the one before the move did. Exact at the published extrinsic; at a candidate `δ` away the
    /// error is of the order of `|δ|·|l|` (0.01° for a 0.5° refinement across a 0.9° step).
    fn carry_older_frames(&mut self, l: &Pose, newest: usize) {
        let c = carried(&self.accepted, l).to_homogeneous().cast::<f32>();
        let older = &self.order[..self.order.len().saturating_sub(newest)];
        for &i in older {
            let frame = &mut self.frames[i];
            for cloud in [&mut frame.horizontal, &mut frame.vertical] {
                for j in 0..cloud.len() {
                    let (x, y, z) = (cloud.x[j], cloud.y[j], cloud.z[j]);
                    cloud.x[j] = c[(0, 0)] * x + c[(0, 1)] * y + c[(0, 2)] * z + c[(0, 3)];
                    cloud.y[j] = c[(1, 0)] * x + c[(1, 1)] * y + c[(1, 2)] * z + c[(1, 3)];
                    cloud.z[j] = c[(2, 0)] * x + c[(2, 1)] * y + c[(2, 2)] * z + c[(2, 3)];
                }
            }
            // New contents for the score cache.
            self.next_frame_id += 1;
            frame.id = self.next_frame_id;
        }
    }

    /// Only the newest `coarse_frames` kept frames are scored on the wide maps; the spare, which
    /// receives the next image, takes its wide maps from an older frame when it has none (a buffer
    /// moves, nothing is allocated or copied).
    fn pass_coarse_maps(&mut self) {
        let has = |f: &WindowFrame| !f.maps.coarse[0].is_empty();
        if has(&self.frames[self.spare]) {
            return;
        }
        let newest = &self.order[self.order.len().saturating_sub(self.cfg.coarse_frames())..];
        let spare = self.spare;
        if let Some(donor) = (0..self.frames.len())
            .find(|&i| i != spare && !newest.contains(&i) && has(&self.frames[i]))
        {
            let empty = [ScoreMap::empty(), ScoreMap::empty()];
            let coarse = std::mem::replace(&mut self.frames[donor].maps.coarse, empty);
            self.frames[spare].maps.coarse = coarse;
        }
    }

    /// The smallest image row (less the margin) any line point of frame `slot` projects to.
    fn highest_row(&self, slot: usize) -> usize {
        let p = Projection::new(&self.k, &self.accepted);
        let m = &p.m;
        let f = &self.frames[slot];
        let mut vmin = f32::MAX;
        for c in [&f.horizontal, &f.vertical] {
            for i in 0..c.len() {
                let (x, y, z) = (c.x[i], c.y[i], c.z[i]);
                let w = m[8] * x + m[9] * y + m[10] * z + m[11];
                if w > 0.5 {
                    vmin = vmin.min((m[4] * x + m[5] * y + m[6] * z + m[7]) / w);
                }
            }
        }
        if vmin == f32::MAX {
            0
        } else {
            (vmin - ROW_MARGIN_PX).max(0.0) as usize
        }
    }

    /// Copy the merged local map's points that project into the image under the published extrinsic
    /// into frame `slot`, thinning evenly to the per-frame cap.
    fn select_points(&mut self, slot: usize) {
        let p = Projection::new(&self.k, &self.accepted);
        let (w, h) = (self.k.width as f32, self.k.height as f32);
        let cap = self.cfg.max_points_per_frame;
        let frame = &mut self.frames[slot];
        frame.horizontal.clear();
        frame.vertical.clear();
        let merged = &self.local.merged;
        let total = merged.len().max(1);
        for (src, dst) in [
            (&merged.horizontal, &mut frame.horizontal),
            (&merged.vertical, &mut frame.vertical),
        ] {
            // Share the cap in proportion to the clouds' sizes.
            let budget = (cap * src.len()).div_ceil(total).max(1);
            let stride = src.len().div_ceil(budget).max(1);
            let m = &p.m;
            for i in (0..src.len()).step_by(stride) {
                let (x, y, z) = (src.x[i], src.y[i], src.z[i]);
                let wz = m[8] * x + m[9] * y + m[10] * z + m[11];
                if wz < 0.5 {
                    continue;
                }
                let u = (m[0] * x + m[1] * y + m[2] * z + m[3]) / wz;
                let v = (m[4] * x + m[5] * y + m[6] * z + m[7]) / wz;
                if u >= 0.0 && v >= 0.0 && u <= w - 1.0 && v <= h - 1.0 {
                    dst.push_on_line([x, y, z], src.w[i], src.line[i]);
                }
            }
        }
    }
}

/// Frames the estimator keeps at most (the score window and the refinement window). Only the score
/// window's keep wide maps (3.7 MB per frame at 1242×375), every kept frame its thin ones (3.7 MB).
pub(crate) const MAX_KEPT: usize = 40;

impl EstimatorConfig {
    /// Frames that may be scored on the wide maps: the score window's.
    fn coarse_frames(&self) -> usize {
        self.window.clamp(1, MAX_KEPT)
    }

    /// Frames kept for the score and refinement windows.
    fn kept_frames(&self) -> usize {
        self.window.max(self.refine_frames).clamp(1, MAX_KEPT)
    }
}

/// The move of a frame's LiDAR points that lets `published` project them as `l⁻¹ · published`
/// did: the extrinsic before the mount's move `l` (see [`Estimator::carry_older_frames`]).
fn carried(published: &Pose, l: &Pose) -> Pose {
    published.inverse() * l.inverse() * published
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Delta;

    #[test]
    fn carried_frames_project_under_the_proposal_as_under_the_extrinsic_before_the_jump() {
        let before = Pose::from_parts(
            nalgebra::Translation3::new(0.06, -0.08, -0.27),
            nalgebra::UnitQuaternion::from_euler_angles(-1.58, 0.01, -1.56),
        );
        let jump = Pose::from_parts(
            nalgebra::Translation3::new(0.3, 0.01, 0.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.009, -0.008, 0.011),
        );
        let after = shifted_by_jump(&before, &jump);
        let l = after * before.inverse();
        let c = carried(&after, &l);
        for p in [[5.0, 1.0, -1.2], [12.0, -4.0, 0.3], [30.0, 8.0, 2.0]] {
            let x = nalgebra::Point3::new(p[0], p[1], p[2]);
            let old = before * x;
            let new = after * (c * x);
            assert!((old - new).norm() < 1e-9, "{old} against {new}");
            // The jump did move the projection: without the carry the points land elsewhere.
            assert!((old - after * x).norm() > 1e-3);
        }
    }

    #[test]
    fn an_extrinsic_carried_across_many_jumps_stays_rigid() {
        use crate::geometry::delta_pose;
        use nalgebra::Vector3;
        let d = 0.5f64.to_radians();
        let mut t = delta_pose(&Delta::new(0.3, -0.2, 0.1, 0.06, -0.08, -0.27));
        let before = t.rotation.angle();
        let turn = delta_pose(&Delta::new(d, -d, d, 0.0, 0.0, 0.0));
        let back = turn.inverse();
        for i in 0..400 {
            t = shifted_by_jump(&t, if i % 2 == 0 { &turn } else { &back });
        }
        let norm = t.rotation.quaternion().norm();
        assert!((norm - 1.0).abs() < 1e-12, "quaternion norm {norm}");
        assert!((t.rotation.angle() - before).abs() < 1e-9, "{t:?}");
        let moved = (t.translation.vector - Vector3::new(0.06, -0.08, -0.27)).norm();
        assert!(moved < 1e-9, "translation moved by {moved} m");
    }

    /// An estimator that has seen `n` frames of the synthetic street without drift, from the truth.
    fn synthetic_estimator(n: usize) -> (Estimator, Pose) {
        // The datasets crate links the library's non-test build: its types are converted by field.
        let source = calib_datasets::FrameSource::synthetic(1, n);
        let truth = source.t_calib();
        let i = source.intrinsics();
        let k = Intrinsics {
            fx: i.fx,
            fy: i.fy,
            cx: i.cx,
            cy: i.cy,
            width: i.width,
            height: i.height,
        };
        let mut est = Estimator::new(EstimatorConfig::default(), k, truth);
        for f in 0..n {
            let fr = source.load(f).expect("frame");
            let v = fr.image.view();
            let image = ImageView {
                width: v.width,
                height: v.height,
                stride: v.stride,
                // Its pixel format type too: told apart by the row's bytes per pixel.
                format: if v.stride == v.width as usize {
                    crate::PixelFormat::Gray8
                } else {
                    crate::PixelFormat::Rgb8
                },
                data: v.data,
            };
            est.update(&image, &ScanView::new(&fr.scan), fr.stamp_s, f as u64)
                .expect("valid frame");
        }
        (est, truth)
    }

    /// The evidence of `kept` (the newest 3 the window) on the fine stage, its search bounded about
    /// `truth` and started from `published`.
    fn evidence<'a>(
        cfg: &'a EstimatorConfig,
        k: Intrinsics,
        kept: &'a [&'a WindowFrame],
        truth: Pose,
        published: Pose,
    ) -> Evidence<'a> {
        Evidence {
            cfg,
            k,
            kept,
            n: 3,
            stage: Stage::Fine,
            bounds: Bounds {
                reference: truth,
                max_rot: cfg.max_offset_deg.to_radians(),
                max_trans: cfg.max_offset_m,
                start: published,
                max_update_rot: cfg.max_update_deg.to_radians(),
            },
            epoch: 0,
            mount_frames: 0,
        }
    }

    #[test]
    fn an_odometry_proposal_is_taken_unless_the_newest_frame_objects() {
        use crate::geometry::{PoseError, delta_pose};
        let (mut est, truth) = synthetic_estimator(3);
        let kept: Vec<WindowFrame> = est.order.iter().map(|&i| est.frames[i].clone()).collect();
        let kept: Vec<&WindowFrame> = kept.iter().collect();
        let (newest, older) = (&kept[2..], &kept[..2]);
        let k = est.k;
        let d = 0.5f64.to_radians();
        let off = delta_pose(&Delta::new(d, -d, d, 0.0, 0.0, 0.0)) * truth;
        for trust_z in [0.0, 2.0] {
            let cfg = EstimatorConfig {
                odometry_trust_z: trust_z,
                ..est.cfg.clone()
            };
            // A true jump: the published extrinsic is 0.5° per axis off the new mount and the
            // odometry proposes the truth. (Older frames saw the same mount here, so only the
            // newest frame's preference can pass the proposal: the trust path.)
            let mut hinted = |pose: Pose, rival: Option<Pose>, published: Pose| {
                let ev = evidence(&cfg, k, &kept, truth, published);
                jump::hinted_shift(
                    &mut est.searcher,
                    &ev,
                    newest,
                    older,
                    &jump::Proposal { pose, rival },
                )
            };
            let taken = hinted(truth, None, off);
            assert_eq!(taken.is_some(), trust_z > 0.0, "trust_z {trust_z}");
            if let Some(t) = taken {
                assert!(PoseError::between(&t, &truth).max_axis_deg() < 1e-9);
            }
            // Untrusted (the motions leave open that the jump was the inverse): trusted only where
            // the newest frame tells the proposal from its rival, twice the jump away.
            let rival = delta_pose(&Delta::new(d, -d, d, 0.0, 0.0, 0.0)) * off;
            let told = hinted(truth, Some(rival), off);
            assert_eq!(told, taken, "trust_z {trust_z}");
            assert_eq!(hinted(truth, Some(truth), off), None, "trust_z {trust_z}");
            // A false jump (the vehicle's): the proposal is 0.5° per axis off a correct extrinsic,
            // and the newest frame prefers the published one by far.
            let refused = hinted(off, None, truth);
            assert!(refused.is_none(), "trust_z {trust_z}: took {refused:?}");
        }
    }

    #[test]
    fn older_frames_of_the_same_mount_object_to_a_wrong_correction_only() {
        use crate::geometry::delta_pose;
        let (est, truth) = synthetic_estimator(3);
        let kept: Vec<WindowFrame> = est.order.iter().map(|&i| est.frames[i].clone()).collect();
        let older: Vec<&WindowFrame> = kept.iter().collect();
        let d = 0.5f64.to_radians();
        let off = delta_pose(&Delta::new(d, -d, d, 0.0, 0.0, 0.0)) * truth;
        let ev = |published: Pose| evidence(&est.cfg, est.k, &older, truth, published);
        let objects = |candidate: &Pose, published: &Pose, z: f64| {
            decide::objected_by(&ev(*published), &older, candidate, z)
        };
        // Frames that saw the truth refuse a move away from it, and let a move to it pass.
        assert!(objects(&off, &truth, 2.0));
        assert!(!objects(&truth, &off, 2.0));
        // Off, or no older frames: nothing refused.
        assert!(!objects(&off, &truth, 0.0));
        let none: [&WindowFrame; 0] = [];
        assert!(!decide::objected_by(&ev(truth), &none, &off, 2.0));
    }

    #[test]
    fn settings_by_pair_name_the_bad_input() {
        let mut cfg = EstimatorConfig::default();
        cfg.set_pair("gate_z=6.5").expect("known key");
        assert_eq!(cfg.gate_z, 6.5);
        cfg.set_pair("min_line_px=12").expect("known key");
        assert_eq!(cfg.lidar.min_line_px, 12.0);
        assert_eq!(
            cfg.set_pair("gate_z"),
            Err(SetError::NotAPair("gate_z".into()))
        );
        assert_eq!(
            cfg.set_pair("gate_z=six"),
            Err(SetError::NotANumber("gate_z=six".into()))
        );
        assert_eq!(
            cfg.set_pair("no_such=1"),
            Err(SetError::UnknownKey(UnknownKey("no_such".into())))
        );
    }
}
