//! The per-frame update: features → local map → window → detection → adaptive search → gate.

use nalgebra::Matrix6;

use crate::camera::Camera;
use crate::geometry::{Delta, Intrinsics, Pose, Projection, perturb, pose_delta};
use crate::image_features::{
    ImageError, ImageFeatures, ImageStats, ImageView, ScoreMap, ScoreMaps,
};
use crate::lidar_features::{LidarFeatures, LidarStats, PointsSoA, ScanError, ScanView};
use crate::local_map::LocalMap;
pub use crate::local_map::{LocalMapStatus, MountJump, ResetReason};
use crate::persistence::Persistence;
use crate::score::{Stage, WindowFrame};
use crate::search::{Bounds, Neighbourhood, SearchOutcome, Searcher, Steps};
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
    /// The window optima of the last frames, for the window gate's persistence test.
    persistence: Persistence,
    /// The last [`WindowFrame::id`] given.
    next_frame_id: u64,
    /// First image row the next image is processed from: the highest projected line point of the
    /// newest frame, less `ROW_MARGIN_PX` (0 until a frame has been seen).
    row_start: usize,
    /// The next frame's refinement climb, run ahead of it by [`Estimator::refine_ahead`].
    ahead: Option<RefineAhead>,
}

/// A refinement climb run before its frame came, with what it was run on: it stands in for the
/// climb the frame's search would run only when that search would run it on the same frames from
/// the same extrinsic.
#[derive(Clone, Copy)]
struct RefineAhead {
    start: Pose,
    ids: [u64; MAX_KEPT],
    frames: usize,
    outcome: SearchOutcome,
}

impl RefineAhead {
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

    /// Restart from a given extrinsic (persisted state), keeping the search bounds of the initial one.
    pub fn set_extrinsic(&mut self, t: Pose) {
        self.accepted = t;
    }

    /// Forget the window and the local map (a seam in the input).
    pub fn reset(&mut self) {
        self.ahead = None;
        self.order.clear();
        self.epoch = 0;
        self.mount_frames = 0;
        self.pending_jump = None;
        self.persistence.clear();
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
        let before_update = self.accepted;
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
        };
        if nh + nv < self.cfg.min_points || image.segments_kept < self.cfg.min_segments {
            return report;
        }
        self.kept_recent |= 1;
        // A jump told late counts the kept frames among its scans; it is dropped when a shift was
        // published on one of them (one that may have taken the mount's move in already).
        let odometry_jump = odometry_jump.and_then(|j| {
            let among = u32::MAX >> (32 - j.scans.clamp(1, 32) as u32);
            (self.shifted_recent & among == 0).then_some(MountJump {
                scans: (self.kept_recent & among).count_ones() as usize,
                ..j
            })
        });
        // Past the frames that never enter the window: a climb run ahead stays for the next frame.
        let ahead = self.ahead.take();
        // Push: the spare becomes the newest frame; the evicted oldest becomes the spare.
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
        let alpha = self.cfg.alpha;

        let before = self.searcher.neighbourhood(
            window,
            &k,
            &self.accepted,
            self.stage,
            alpha,
            self.cfg.detection_steps,
        );
        report.confidence_before = before.fraction_lower;

        let bounds = self.bounds();
        // Coarse climb on the wide map (its steps' translation part is zero: rotation only, where the
        // wide map has no translation resolution anyway), then, once enough points sit near lines,
        // the fine 6-DoF climb on the thin map from there. Running the coarse climb every frame keeps
        // a sudden mount shift of a degree within reach of the fine stage.
        let coarse = coarse_search(&mut self.searcher, &self.cfg, window, &k, &bounds);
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
        let stage = self.stage;
        report.stage = stage;
        let outcome = if stage == Stage::Fine {
            fine_search(&mut self.searcher, &self.cfg, window, &k, &coarse, &bounds)
        } else {
            coarse
        };
        report.moves = outcome.moves;
        report.evaluations = outcome.evaluations + 2 * crate::search::NEIGHBOURS;

        let mut published: Neighbourhood = before;
        let mut window_optimum = None;
        if outcome.moves > 0 {
            // Better in every frame of the window, each by more than `gate_z_frame` standard errors of
            // its own per-point differences (clutter that one frame happens to prefer does not pass),
            // and by more than `gate_z` standard errors over the window's frames together (the frames
            // are independent evidence; asking each one alone for the whole margin rejects a right
            // correction that every frame supports).
            let (z, z_frame, z_trans) = (
                self.cfg.gate_z,
                self.cfg.gate_z_frame,
                self.cfg.gate_z_translation,
            );
            let full = window.len() >= self.cfg.window.max(1);
            let beats_by = |a: &Pose, b: &Pose, z_frame: f64| {
                let (each, total, se) = window_gain(window, &k, a, b, stage, alpha, z_frame);
                full && each && total > z * se
            };
            // The translation part must earn its place on its own: against the same rotation with the
            // old translation, which itself must beat the old extrinsic. Translation is weakly
            // observable from image lines; without the first test a rotation correction carries a
            // translation walk along with it, and without the second a rotation the data does not
            // support is "repaired" by a translation along the degenerate direction (pitch against
            // vertical translation), walking centimetres when nothing moved.
            let d = pose_delta(&(outcome.pose * self.accepted.inverse()));
            let rotation_only =
                perturb(&self.accepted, &Delta::new(d[0], d[1], d[2], 0.0, 0.0, 0.0));
            let rotation_moves = d.fixed_rows::<3>(0).norm() > 0.0;
            let translation_earned = || {
                beats_by(&outcome.pose, &rotation_only, z_trans)
                    && (!rotation_moves || beats_by(&rotation_only, &self.accepted, z_frame))
            };
            let candidate = if d.fixed_rows::<3>(3).norm() > 0.0 && !translation_earned() {
                rotation_only
            } else {
                outcome.pose
            };
            let (each, _, _) = window_gain(
                window,
                &k,
                &candidate,
                &self.accepted,
                stage,
                alpha,
                z_frame,
            );
            window_optimum = Some(candidate);
            report.window_disagrees = full && each;
            // On the wide map the climb starts from a grid of `coarse_grid_step_deg`: optima closer
            // than one grid step are one basin (a correction found 0.4° apart on consecutive
            // windows, one coarse step, on the development drive's first frames).
            let tol_deg = match stage {
                Stage::Coarse => self.cfg.persist_tol_deg.max(self.cfg.coarse_grid_step_deg),
                Stage::Fine => self.cfg.persist_tol_deg,
            };
            let persists = || {
                self.persistence.agrees(
                    &candidate,
                    self.cfg.window,
                    self.cfg.persist_windows,
                    tol_deg.to_radians(),
                )
            };
            // The disjoint windows that found it are its evidence together: the candidate against
            // the published extrinsic over all their frames, each frame counted once.
            // Only the window's frames hold wide maps: on the coarse stage the window is all there is.
            let span = match stage {
                Stage::Coarse => n,
                Stage::Fine => (self.cfg.window * self.cfg.persist_windows.max(1)).min(m),
            };
            let persisted = || {
                if !persists() {
                    return false;
                }
                let (_, total, se) = window_gain(
                    &kept[m - span..],
                    &k,
                    &candidate,
                    &self.accepted,
                    stage,
                    alpha,
                    0.0,
                );
                total > z * se
            };
            let pooled = full && each && persisted();
            // The kept frames the odometry carried across its last jump saw the same mount (turned
            // by the jump): a correction of what was wrong all along is not one they object to.
            // Only those: frames from before the last change that were not carried may have seen
            // a mount that moved where the odometry could not see it (a camera-side shift), and
            // the frames since the change are the window's own evidence.
            let same_mount = self.mount_frames.min(m);
            let since_change = if self.epoch > 0 {
                self.epoch.min(m).max(n)
            } else {
                same_mount.max(n)
            };
            let older = &kept[m - same_mount.max(since_change)..m - since_change];
            // Scored only for a correction that passed the rest of the gate.
            let objected = || {
                objected_by(
                    older,
                    &k,
                    &candidate,
                    &self.accepted,
                    stage,
                    alpha,
                    self.cfg.window_z_older,
                )
            };
            if pooled && !objected() {
                let after = self.searcher.neighbourhood(
                    window,
                    &k,
                    &candidate,
                    stage,
                    alpha,
                    self.cfg.detection_steps,
                );
                if after.fraction_lower >= self.cfg.accept_fc {
                    self.accepted = candidate;
                    report.update = Some(UpdateSource::Window);
                    self.image_corrected = true;
                    published = after;
                    self.epoch = window.len();
                    self.mount_frames = window.len();
                }
            }
        }
        // An unconfirmed jump is retried only while nothing else changed the extrinsic.
        let pending_jump = self.pending_jump.take().filter(|_| report.update.is_none());
        // The mount's move the odometry saw, in the camera frame, when the image confirms it, and
        // the newest frames that saw the new mount: the older frames are carried by it once the
        // borrows of this search end.
        let mut carry: Option<(Pose, usize)> = None;
        if report.update.is_none() && self.cfg.step_z > 0.0 && n > 1 {
            // The jump and the kept frames since it, this one included.
            let (jump, since) = match (odometry_jump, pending_jump) {
                (Some(j), _) => (Some((j.pose, j.trusted)), j.scans.min(m)),
                (None, Some((j, c))) if c < m => (Some((j, true)), c + 1),
                _ => (None, 1),
            };
            let proposed = jump.map(|(j, trusted)| Proposal {
                pose: shifted_by_jump(&self.accepted, &j),
                rival: (!trusted).then(|| shifted_by_jump(&self.accepted, &j.inverse())),
            });
            // As many frames from before the jump as the window has older frames on the jump's own.
            let older = &kept[(m - since).saturating_sub(n - 1)..m - since];
            let hinted = proposed.and_then(|p| {
                hinted_shift(
                    &mut self.searcher,
                    &self.cfg,
                    &kept[m - since..],
                    older,
                    &k,
                    &p,
                    &bounds,
                )
            });
            // An untrusted jump is not retried: the next motion tells whether it was one.
            if let (Some((j, true)), None) = (jump, hinted)
                && since <= self.cfg.odometry_defer_frames
            {
                self.pending_jump = Some((j, since));
            }
            // The odometry's proposal on the frames since the jump, else the newest frame alone
            // against the window's older ones.
            let (frames, found) = match hinted {
                Some(p) => (since, Some((p, UpdateSource::OdometryJump))),
                None => (
                    1,
                    step_search(
                        &mut self.searcher,
                        &self.cfg,
                        &kept[m - 1..],
                        &window[..n - 1],
                        &k,
                        &Bounds {
                            max_update_rot: self.cfg.step_max_deg.to_radians(),
                            ..bounds
                        },
                    )
                    .map(|p| (p, UpdateSource::NewestFrame)),
                ),
            };
            let newest = &kept[m - frames..];
            if let Some((shifted, source)) = found {
                let after = self.searcher.neighbourhood(
                    newest,
                    &k,
                    &shifted,
                    stage,
                    alpha,
                    self.cfg.detection_steps,
                );
                match (source, proposed) {
                    (UpdateSource::OdometryJump, Some(p)) if self.cfg.refine_across_jumps => {
                        carry = Some((p.pose * self.accepted.inverse(), newest.len()));
                    }
                    _ => self.mount_frames = newest.len(),
                }
                self.accepted = shifted;
                report.update = Some(source);
                self.image_corrected |= source != UpdateSource::OdometryJump;
                published = after;
                self.pending_jump = None;
                self.epoch = newest.len();
            }
        }
        if report.update.is_none()
            && let Some(span) = self.refine_span(self.epoch, self.mount_frames, m)
        {
            let long = &kept[m - span..];
            let climbed = ahead
                .filter(|a| a.matches(&self.accepted, &long[..span - 1]))
                .map(|a| a.outcome);
            report.climbed_ahead = climbed.is_some();
            if let Some(refined) = refine(
                &mut self.searcher,
                &self.cfg,
                long,
                window,
                &k,
                &bounds,
                climbed,
            ) {
                let after = self.searcher.neighbourhood(
                    window,
                    &k,
                    &refined,
                    stage,
                    alpha,
                    self.cfg.detection_steps,
                );
                self.accepted = refined;
                report.update = Some(UpdateSource::Refinement);
                published = after;
            }
        }
        if self.cfg.translation_frames > 0 {
            // A rotation moves the translation with it (the changes are about the camera's centre);
            // anything beyond that is a translation another path published, off the cells.
            let r = self.accepted.rotation * before_update.rotation.inverse();
            let moved = self.accepted.translation.vector - r * before_update.translation.vector;
            if moved.norm() > 1e-6 {
                self.translation.restart();
            }
            // The vehicle's displacement over the sweep, in the camera frame, where the time offset
            // is not known (see `image_delay_known`); a sweep that moved less than one lattice step
            // has no direction worth the name.
            let d = self.accepted.rotation * self.local.motion().translation.vector;
            let moved = (!self.cfg.lidar.image_delay_known
                && d.norm() > self.cfg.translation_step_m)
                .then(|| d / d.norm());
            if fresh {
                self.translation
                    .observe(&self.frames[spare], &k, &self.accepted, alpha, moved);
            }
            if report.update.is_none()
                && let Some(p) = self.translation.proposal(
                    self.cfg.translation_min_frames,
                    self.cfg.translation_min_move_m,
                    self.cfg.translation_z,
                )
            {
                let moved = self.translation.moved(&self.accepted, &p);
                published = self.searcher.neighbourhood(
                    window,
                    &k,
                    &moved,
                    stage,
                    alpha,
                    self.cfg.detection_steps,
                );
                self.accepted = moved;
                self.translation.accept(&p);
                report.update = Some(UpdateSource::Translation);
            }
        }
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
            None => self.persistence.record(window_optimum, fresh),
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
        report
    }

    /// How many of the `m` newest kept frames, the newest included, the refinement runs on, from
    /// the counters `epoch` and `mount_frames` as a search has them after pushing its frame; `None`
    /// when it does not run (no correction yet, or no frame besides the newest to climb on).
    fn refine_span(&self, epoch: usize, mount_frames: usize, m: usize) -> Option<usize> {
        let epoch = epoch.min(m);
        // Without `refine_across_jumps`, every correction resets `mount_frames` with `epoch`.
        let span = mount_frames.clamp(epoch, m);
        (self.cfg.refine_frames > 0
            && self.image_corrected
            && epoch > 0
            && span >= self.cfg.refine_min_frames.max(2))
        .then_some(span)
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
        let Some(span) = self.refine_span(epoch, self.mount_frames + 1, m) else {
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
        let outcome = refine_climb(
            &mut self.searcher,
            &self.cfg,
            &frames[..climb],
            &self.k,
            &bounds,
            &bounds.start,
            self.cfg.fine_steps,
        );
        self.ahead = Some(RefineAhead {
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

/// The fine stage's rotation-only climb on the thin map from `start`, with the rotation steps of
/// `steps` down to the finest, within `budget` candidates.
#[allow(clippy::too_many_arguments)]
fn thin_rotation_climb(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    frames: &[&WindowFrame],
    k: &Intrinsics,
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

/// Frames the estimator keeps at most (the score window and the refinement window). Only the score
/// window's keep wide maps (3.7 MB per frame at 1242×375), every kept frame its thin ones (3.7 MB).
const MAX_KEPT: usize = 40;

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

/// The refinement: a rotation-only climb on the thin map over the frames since the last accepted
/// correction but the newest (`climbed`, when it was run ahead of the frame, see
/// [`Estimator::refine_ahead`]), from the published extrinsic, then the finest steps over all of
/// them; the result if it beats the published extrinsic by `refine_z` standard errors over those
/// frames and in every frame of the window.
fn refine(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    long: &[&WindowFrame],
    window: &[&WindowFrame],
    k: &Intrinsics,
    bounds: &Bounds,
    climbed: Option<SearchOutcome>,
) -> Option<Pose> {
    let climbed = climbed.unwrap_or_else(|| {
        refine_climb(
            searcher,
            cfg,
            &long[..long.len() - 1],
            k,
            bounds,
            &bounds.start,
            cfg.fine_steps,
        )
    });
    // The newest frame joins for the finest steps, from where the others' climb ended: its last
    // pass scored those neighbours on them, so unless this moves it scores the newest frame alone.
    let polished = refine_climb(
        searcher,
        cfg,
        long,
        k,
        bounds,
        &climbed.pose,
        cfg.fine_min_steps,
    );
    if climbed.moves + polished.moves == 0 {
        return None;
    }
    let (_, total, se) = window_gain(
        long,
        k,
        &polished.pose,
        &bounds.start,
        Stage::Fine,
        cfg.alpha,
        0.0,
    );
    let (each, _, _) = window_gain(
        window,
        k,
        &polished.pose,
        &bounds.start,
        Stage::Fine,
        cfg.alpha,
        0.0,
    );
    (total > cfg.refine_z * se && each).then_some(polished.pose)
}

/// The refinement's rotation climb over `frames` from `from`, with steps from `steps` down to the
/// finest, never further than `refine_max_deg` per axis from `bounds.start`.
fn refine_climb(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    frames: &[&WindowFrame],
    k: &Intrinsics,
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
    thin_rotation_climb(searcher, cfg, frames, k, from, steps, budget, &bounds)
}

/// The newest frame(s) alone, within `bounds.max_update_rot` per axis: the coarse stage, then a
/// rotation-only climb on the thin map; the result if those frames prefer it to the published
/// extrinsic by `step_z` of their standard errors on both maps, the older frames object by
/// `step_z_older` of theirs, and it moves some rotation axis by `step_min_deg`, short of the bound.
fn step_search(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    newest: &[&WindowFrame],
    older: &[&WindowFrame],
    k: &Intrinsics,
    bounds: &Bounds,
) -> Option<Pose> {
    let coarse = coarse_search(searcher, cfg, newest, k, bounds);
    let budget = cfg.step_evaluations.saturating_sub(coarse.evaluations);
    let fine = thin_rotation_climb(
        searcher,
        cfg,
        newest,
        k,
        &coarse.pose,
        cfg.fine_steps,
        budget,
        bounds,
    );
    let step = pose_delta(&(fine.pose * bounds.start.inverse()));
    let largest = step.fixed_rows::<3>(0).amax();
    if largest < cfg.step_min_deg.to_radians() {
        return None;
    }
    // At the bound the frame wants more than this path may give: a larger shift, or an alias (a
    // bounded climb trades one axis for another: on the synthetic street a 1° step came out 0.76°
    // the wrong way in roll). The window gate decides those.
    let at_bound = largest > (bounds.max_update_rot - cfg.fine_min_steps.rot).max(0.0);
    if at_bound {
        return None;
    }
    shift_confirmed(
        cfg,
        newest,
        older,
        k,
        &fine.pose,
        &bounds.start,
        (cfg.step_z, cfg.step_z_older),
    )
    .then_some(fine.pose)
}

/// The newest-frame tests of a shifted extrinsic against the published one: the newest frame(s)
/// prefer it by `z_newest` of their standard errors on both maps, and the older frames object by
/// `z_older` of theirs.
fn shift_confirmed(
    cfg: &EstimatorConfig,
    newest: &[&WindowFrame],
    older: &[&WindowFrame],
    k: &Intrinsics,
    shifted: &Pose,
    published: &Pose,
    (z_newest, z_older): (f64, f64),
) -> bool {
    // Gain of the shifted pose over the published one, and its standard error.
    let gain = |frames: &[&WindowFrame], stage| {
        let (_, g, se) = window_gain(frames, k, shifted, published, stage, cfg.alpha, 0.0);
        (g, se)
    };
    let newest_prefers = |stage| {
        let (g, se) = gain(newest, stage);
        g > z_newest * se
    };
    let older_object = || {
        let (g, se) = gain(older, Stage::Fine);
        -g > z_older * se
    };
    // On the wide map too: a thin-map optimum the wide map disagrees with sits on a lucky few lines.
    // And a change, not a scene: the window's older frames must prefer the published extrinsic just
    // as clearly. A stretch of scene whose lines constrain one direction poorly (pitch against roll,
    // all points on one side) moves the optimum of several frames in a row the same way; a mount
    // shift splits the window.
    newest_prefers(Stage::Fine) && newest_prefers(Stage::Coarse) && older_object()
}

/// The extrinsic after a mount jump `J` (see [`LocalMapStatus::Registered`]). `T · J` maps the scan
/// after the jump as `T` mapped the one before (the vehicle's own motion cancels against the
/// prediction). Only its rotation is kept, as a rotation about the camera's centre: `J`'s translation
/// is mostly the vehicle's change of speed (centimetres), where a turning mount moves the LiDAR's
/// centre by millimetres.
pub fn shifted_by_jump(t: &Pose, j: &Pose) -> Pose {
    // From the renormalised rotation: a unit quaternion's inverse is its conjugate, so a norm off by
    // ε comes out of `q · q_J · q⁻¹ · q` off by 3ε, and an extrinsic carried across many jumps stops
    // being a rotation (measured: norm 0.66 after ~50 jumps of a 1,080-frame replay, the translation
    // 27 cm off).
    let q = nalgebra::UnitQuaternion::new_normalize(t.rotation.into_inner());
    let r = q * j.rotation * q.inverse();
    Pose::from_parts(nalgebra::Translation3::identity(), r) * Pose::from_parts(t.translation, q)
}

/// The move of a frame's LiDAR points that lets `published` project them as `l⁻¹ · published`
/// did: the extrinsic before the mount's move `l` (see [`Estimator::carry_older_frames`]).
fn carried(published: &Pose, l: &Pose) -> Pose {
    published.inverse() * l.inverse() * published
}

/// An extrinsic the odometry proposes (the published one shifted by its jump), and where the jump's
/// motions do not vouch for it ([`MountJump::trusted`]), the rival they leave open: the published
/// one shifted by the jump's inverse (the registration before held it).
#[derive(Clone, Copy)]
struct Proposal {
    pose: Pose,
    rival: Option<Pose>,
}

/// A shift the odometry proposes (`hinted`): a rotation climb from it on the newest frame(s)' thin
/// map (within `odometry_climb_deg`, or the wider `odometry_escape_deg` climb when those frames
/// prefer it by `odometry_escape_z`), then the newest-frame tests at `odometry_z`. When they pass,
/// the climb's pose if the newest frames prefer it to the proposal by `odometry_climb_z`, else the
/// proposal; when they fail, the proposal unless the newest frames object to it by
/// `odometry_trust_z`.
fn hinted_shift(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    newest: &[&WindowFrame],
    older: &[&WindowFrame],
    k: &Intrinsics,
    proposal: &Proposal,
    bounds: &Bounds,
) -> Option<Pose> {
    let hinted = &proposal.pose;
    let mut climb = |deg: f64| {
        let around = Bounds {
            start: *hinted,
            max_update_rot: deg.to_radians(),
            ..*bounds
        };
        thin_rotation_climb(
            searcher,
            cfg,
            newest,
            k,
            hinted,
            cfg.fine_steps,
            cfg.step_evaluations,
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
        let (_, g, se) = window_gain(newest, k, &far, &near, Stage::Fine, cfg.alpha, 0.0);
        if g > cfg.odometry_escape_z * se {
            far
        } else {
            near
        }
    } else {
        near
    };
    let z_older = cfg.odometry_z * cfg.step_z_older / cfg.step_z;
    let confirmed = shift_confirmed(
        cfg,
        newest,
        older,
        k,
        &pose,
        &bounds.start,
        (cfg.odometry_z, z_older),
    );
    if confirmed {
        let (_, g, se) = window_gain(newest, k, &pose, hinted, Stage::Fine, cfg.alpha, 0.0);
        return Some(if g > cfg.odometry_climb_z * se {
            pose
        } else {
            *hinted
        });
    }
    // An untrusted proposal is trusted where the newest frame prefers it to its rival as it would
    // a proposal to the published extrinsic (the two are twice the jump apart: an image that cannot
    // tell them apart cannot tell a jump from its inverse).
    let trusted = proposal.rival.is_none_or(|rival| {
        let (_, g, se) = window_gain(newest, k, hinted, &rival, Stage::Fine, cfg.alpha, 0.0);
        g > cfg.odometry_z * se
    });
    if trusted && cfg.odometry_trust_z > 0.0 {
        let (_, g, se) = window_gain(
            newest,
            k,
            hinted,
            &bounds.start,
            Stage::Fine,
            cfg.alpha,
            0.0,
        );
        if g > -cfg.odometry_trust_z * se {
            return Some(*hinted);
        }
    }
    None
}

/// The coarse stage: the best rotation of a grid around the start, then the first-better climb on the
/// wide map (rotation only: its steps' translation part is zero, and the wide map has no translation
/// resolution anyway). Run every frame, it keeps a sudden mount shift of a degree within reach of the
/// fine stage.
fn coarse_search(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    window: &[&WindowFrame],
    k: &Intrinsics,
    bounds: &Bounds,
) -> SearchOutcome {
    let (grid_start, _) = searcher.best_rotation_on_grid(
        window,
        k,
        &bounds.start,
        Stage::Coarse,
        cfg.alpha,
        cfg.coarse_grid_step_deg.to_radians(),
        cfg.coarse_grid_half,
        bounds,
    );
    searcher.climb(
        window,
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

/// The fine stage from the coarse result, on the thin map: a rotation-only climb (26 neighbours a
/// pass, so the budget buys many passes), then the paper's full 6-DoF climb over all 728 neighbours,
/// within what is left of the iteration caps.
fn fine_search(
    searcher: &mut Searcher,
    cfg: &EstimatorConfig,
    window: &[&WindowFrame],
    k: &Intrinsics,
    coarse: &SearchOutcome,
    bounds: &Bounds,
) -> SearchOutcome {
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
            window,
            k,
            &outcome.pose,
            Stage::Fine,
            cfg.alpha,
            start,
            min,
            cfg.max_moves.saturating_sub(moves),
            cfg.max_evaluations.saturating_sub(evaluations),
            bounds,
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

/// Score gain of `a` over `b`, frame by frame: whether every frame prefers `a` by more than `z_frame`
/// standard errors of its own per-point differences, and the gain and its standard error summed over
/// the frames.
fn window_gain(
    window: &[&WindowFrame],
    k: &Intrinsics,
    a: &Pose,
    b: &Pose,
    stage: Stage,
    alpha: f32,
    z_frame: f64,
) -> (bool, f64, f64) {
    let (pa, pb) = (Projection::new(k, a), Projection::new(k, b));
    let (mut total, mut var, mut each) = (0.0, 0.0, true);
    for f in window {
        let (gain, se) = f.paired_gain(&pa, &pb, stage, alpha);
        total += gain;
        var += se * se;
        each &= gain > z_frame * se && gain > 0.0;
    }
    (each, total, var.sqrt())
}

/// `frames` prefer `published` to `candidate` by more than `z` standard errors of their paired
/// differences together (`z` 0 or no frames: never).
fn objected_by(
    frames: &[&WindowFrame],
    k: &Intrinsics,
    candidate: &Pose,
    published: &Pose,
    stage: Stage,
    alpha: f32,
    z: f64,
) -> bool {
    if z <= 0.0 || frames.is_empty() {
        return false;
    }
    let (_, total, se) = window_gain(frames, k, candidate, published, stage, alpha, 0.0);
    total < -z * se
}

#[cfg(test)]
mod tests {
    use super::*;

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
            est.update(&image, &ScanView { points: &fr.scan }, fr.stamp_s, f as u64)
                .expect("valid frame");
        }
        (est, truth)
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
        let bounds = |start: Pose| Bounds {
            reference: truth,
            max_rot: est.cfg.max_offset_deg.to_radians(),
            max_trans: est.cfg.max_offset_m,
            start,
            max_update_rot: est.cfg.max_update_deg.to_radians(),
        };
        for trust_z in [0.0, 2.0] {
            let cfg = EstimatorConfig {
                odometry_trust_z: trust_z,
                ..est.cfg.clone()
            };
            // A true jump: the published extrinsic is 0.5° per axis off the new mount and the
            // odometry proposes the truth. (Older frames saw the same mount here, so only the
            // newest frame's preference can pass the proposal: the trust path.)
            let mut hinted = |pose: Pose, rival: Option<Pose>, published: Pose| {
                hinted_shift(
                    &mut est.searcher,
                    &cfg,
                    newest,
                    older,
                    &k,
                    &Proposal { pose, rival },
                    &bounds(published),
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
        let objects = |candidate: &Pose, published: &Pose, z: f64| {
            objected_by(
                &older,
                &est.k,
                candidate,
                published,
                Stage::Fine,
                est.cfg.alpha,
                z,
            )
        };
        // Frames that saw the truth refuse a move away from it, and let a move to it pass.
        assert!(objects(&off, &truth, 2.0));
        assert!(!objects(&truth, &off, 2.0));
        // Off, or no older frames: nothing refused.
        assert!(!objects(&off, &truth, 0.0));
        let none: [&WindowFrame; 0] = [];
        assert!(!objected_by(
            &none,
            &est.k,
            &off,
            &truth,
            Stage::Fine,
            est.cfg.alpha,
            2.0
        ));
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
