//! `calibrator-daemon`: consumes camera frames and LiDAR scans from shared memory, runs the line-based
//! calibration on a worker, and publishes the extrinsic on the extrinsics channel.
//!
//! Threads: the main thread waits on a WaitSet (sensor events, a timer) and validates headers; one
//! worker thread pairs frames by stamp and owns the estimator (whose stages use the rayon pool) and
//! the extrinsics publisher. Between them is an inbox of the newest camera frame and scan: a newer
//! scan displaces a queued one (drop-oldest, counted). A camera frame that arrives before its
//! scan (a camera fires as the sweep passes it; the scan is published when the sweep ends) has its
//! image stage (line segments, then the maps) run at once, so what waits for the scan is the LiDAR
//! stage and the search. Once a frame's extrinsic is published, the
//! worker runs the next frame's refinement climb (`Estimator::refine_ahead`), so that it is not on
//! the next scan's path to its estimate, unless the next image or scan is already waiting.
//! A pair that has waited too long to meet `[daemon] update_deadline_ms` is shed before any work
//! ([`Shedder`]).
//! Samples move to the worker as they are; their payloads are never copied.
//!
//! The daemon joins the frame streams only once the worker has built its estimator for the camera
//! info (a few hundred ms, seconds on a VM touching fresh memory): a producer that waits for
//! subscribers then holds its first frame until the daemon can process it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use calib_core::geometry::{pose_from_row_major, pose_to_row_major};
use calib_core::{
    CalibrationState, Detail, Estimator, EstimatorConfig, ImageView, PixelFormat, Pose,
};
use calib_core::{ImageStats, LocalMapStatus, Prepared, ScanView, UpdateError};
use calib_ipc::extrinsics::{ExtrinsicsPublisher, frame_name};
use calib_ipc::sensors::{CameraSample, FrameSubscribers, ScanSample, SensorListeners, drain};
use calib_ipc::services::Opener;
use calib_ipc::{Prefix, now_ns, validate};
use calib_msgs::{ALGORITHM_VERSION, CameraInfo, Extrinsics, PIXEL_GRAY8, SCHEMA_VERSION, state};
use calib_sidecar::budget::{CpuBudget, Work as Budgeted};
use calib_sidecar::camera_info::camera_of;
use calib_sidecar::config::{
    DaemonConfig, read_config, read_initial_extrinsic, rig_defaults, rig_file_defaults,
};
use calib_sidecar::degrade::Degrader;
use calib_sidecar::latency::{Counters, Latency, StageTimes, process_cpu_s};
use calib_sidecar::pairing::{Inbox, Paired, Pairer, Stamped, Work};
use calib_sidecar::shedding::Shedder;
use calib_sidecar::state::{
    PersistedState, default_path, read as read_state, write as write_state,
};
use clap::Parser;
use iceoryx2::prelude::*;

// glibc's malloc maps and unmaps LSD's large per-frame buffers every frame; mimalloc keeps them
// (measured: image stage p50 61 -> 35 ms on KITTI).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Online LiDAR-camera extrinsic calibration over iceoryx2"
)]
struct Args {
    /// Deployment prefix: isolates service names and iceoryx2's files.
    #[arg(long, default_value = "calib")]
    prefix: String,
    /// Initial extrinsic: a JSON file {"T_cam_lidar": [16 numbers, row-major]} or a KITTI drive folder.
    /// Used when there is no usable persisted state (or with --reset).
    #[arg(long, conflicts_with = "rig")]
    initial_extrinsic: Option<PathBuf>,
    /// A rig file (rig.json, an OpenCalib calib.txt or intrinsic/extrinsic folder): its T_cam_lidar is
    /// the initial extrinsic, its time_offset_s the image's timing (without one it is estimated
    /// online and logged with each frame). The camera model itself comes with the producer's camera
    /// info.
    #[arg(long)]
    rig: Option<PathBuf>,
    /// Persisted state (the last accepted extrinsic, written atomically on every accept, restored at
    /// start). Default: `$XDG_STATE_HOME/calib-sidecar/PREFIX.state`, else
    /// `~/.local/state/calib-sidecar/PREFIX.state`.
    #[arg(long)]
    state: Option<PathBuf>,
    /// Ignore the persisted state and start from --initial-extrinsic.
    #[arg(long)]
    reset: bool,
    /// TOML tunables (crates/calib-sidecar/daemon.example.toml): a `[daemon]` table
    /// (pair_tolerance_ms, input_timeout_ms, update_deadline_ms, parent_frame, child_frame,
    /// cpu_budget) and an `[estimator]` table (the keys of calib-eval --set). `cpu_budget` (cores,
    /// default 0.15): while the verdict says calibrated, every scan gets the LiDAR odometry (a
    /// mount that jumps is corrected on its own frame and brings back full rate), and the image
    /// stage and search run on as many frames as the budget pays for, at least every 2 s; a slow
    /// drift is therefore corrected later than at full rate. 0: every frame in full. At full
    /// rate, when judged frames take longer than the scans' interval (the cores taken), the image
    /// stage runs coarser (LSD at 0.5) until it fits again; while calibrated it never does.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write per-stage latency percentiles and counters as JSON here on exit.
    #[arg(long)]
    latency_report: Option<PathBuf>,
}

fn main() {
    // mimalloc advises transparent huge pages on its arena, and khugepaged then backs every 2 MB
    // region the daemon has touched at all with a whole huge page: 211-213 MB resident against
    // 147-156 MB without, at no measured CPU cost (bench/sidecar-cpu.sh, docs/history.md). Before
    // the first large allocation, so that no region is backed yet.
    let thp = nix::sys::prctl::set_thp_disable(true);
    if let Err(e) = calib_core::check_cpu() {
        eprintln!("calibrator-daemon: error: {e}");
        std::process::exit(1);
    }
    calib_sidecar::init_tracing();
    if let Err(e) = thp {
        tracing::warn!(error = %e, "could not opt out of transparent huge pages; resident memory will be higher");
    }
    match run(Args::parse()) {
        Ok(()) => {}
        Err(e) => {
            eprintln!("calibrator-daemon: error: {e:#}");
            std::process::exit(1);
        }
    }
}

struct Cam(CameraSample);
struct Scan(ScanSample);

impl Stamped for Cam {
    fn stamp_ns(&self) -> u64 {
        self.0.user_header().capture_stamp_ns
    }
}

impl Stamped for Scan {
    fn stamp_ns(&self) -> u64 {
        self.0.user_header().capture_stamp_ns
    }
}

/// Where the daemon starts from, and why: the extrinsic, the accepted updates before, and the
/// time offset estimated before (when the persisted state holds one).
fn initial_extrinsic(
    args: &Args,
    state_path: &std::path::Path,
) -> Result<(Pose, u64, Option<f64>)> {
    let fallback = || -> Result<Pose> {
        match (&args.initial_extrinsic, &args.rig) {
            (Some(p), _) => Ok(read_initial_extrinsic(p)?),
            (None, Some(r)) => Ok(calib_datasets::Rig::read(r)?.t_cam_lidar),
            (None, None) => bail!(
                "no initial extrinsic: give --initial-extrinsic FILE (or a KITTI drive folder), --rig RIG, or a valid --state file"
            ),
        }
    };
    if args.reset {
        tracing::info!("--reset: ignoring persisted state");
        return Ok((fallback()?, 0, None));
    }
    match read_state(state_path) {
        Ok(s) => {
            let t = pose_from_row_major(&s.t_cam_lidar)
                .context("persisted state holds no rigid transform")?;
            tracing::info!(
                path = %state_path.display(),
                lidar_sequence = s.lidar_sequence,
                accepted_updates = s.accepted_updates,
                time_offset_s = s.time_offset_s,
                "resuming from persisted state"
            );
            Ok((t, s.accepted_updates, s.time_offset_s))
        }
        Err(e) => {
            if state_path.exists() {
                tracing::warn!(
                    "persisted state unusable ({e}); falling back to --initial-extrinsic"
                );
            } else {
                tracing::info!(path = %state_path.display(), "no persisted state yet");
            }
            Ok((fallback()?, 0, None))
        }
    }
}

fn run(args: Args) -> Result<()> {
    let prefix = Prefix::new(&args.prefix)?;
    let rig = match &args.rig {
        Some(r) => rig_file_defaults(&calib_datasets::Rig::read(r)?),
        None => rig_defaults(args.initial_extrinsic.as_deref()),
    };
    let (dcfg, mut ecfg) = match &args.config {
        Some(p) => read_config(p, rig)?,
        None => (DaemonConfig::default(), rig),
    };
    let state_path = args
        .state
        .clone()
        .unwrap_or_else(|| default_path(prefix.as_str()));
    let (initial, accepted_before, time_offset) = initial_extrinsic(&args, &state_path)?;
    // An estimate resumes where it was; a stated offset stays as stated.
    if let Some(t) = time_offset
        && !ecfg.lidar.image_delay_known
    {
        ecfg.lidar.image_delay_s = t;
    }

    let setup = calib_ipc::setup::node(&prefix, "calibrator-daemon")?;
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let sensors = SensorListeners::new(&opener)?;
    let publisher = ExtrinsicsPublisher::new(&opener)?;
    tracing::info!(
        prefix = %prefix,
        state = %state_path.display(),
        schema = SCHEMA_VERSION,
        time_offset_ms = format!("{:.1}", ecfg.lidar.image_delay_s * 1e3),
        time_offset = if ecfg.lidar.image_delay_known { "stated" } else { "estimated" },
        "calibrator-daemon up; waiting for camera info and frames"
    );

    let inbox: Arc<Inbox<Cam, Scan, CameraInfo>> = Arc::new(Inbox::default());
    let estimator_ready = Arc::new(AtomicBool::new(false));
    let counters = Arc::new(Mutex::new(Counters {
        accepted_updates: 0,
        ..Default::default()
    }));
    let worker = {
        let inbox = inbox.clone();
        let counters = counters.clone();
        let ctx = WorkerCtx {
            publisher,
            ecfg,
            dcfg: dcfg.clone(),
            initial,
            accepted_before,
            state_path: state_path.clone(),
            prefix: prefix.to_string(),
            estimator_ready: estimator_ready.clone(),
        };
        std::thread::Builder::new()
            .name("calib-worker".into())
            .spawn(move || worker_loop(ctx, &inbox, &counters))
            .context("starting the worker thread")?
    };

    let result = main_loop(
        &setup.node,
        &sensors,
        &estimator_ready,
        &inbox,
        &counters,
        &dcfg,
    );
    inbox.stop();
    let latency = worker
        .join()
        .map_err(|_| anyhow::anyhow!("the worker thread panicked"))?;
    let c = *counters
        .lock()
        .map_err(|_| anyhow::anyhow!("counters poisoned"))?;
    tracing::info!(?c, "calibrator-daemon shutting down");
    if let Some(p) = &args.latency_report {
        let report = latency.report(c);
        std::fs::write(p, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", p.display()))?;
        tracing::info!(path = %p.display(), "latency report written");
    }
    result
}

fn bump(counters: &Mutex<Counters>, f: impl FnOnce(&mut Counters)) {
    match counters.lock() {
        Ok(mut c) => f(&mut c),
        Err(p) => f(&mut p.into_inner()),
    }
}

/// Sequence bookkeeping of one sensor stream.
#[derive(Default)]
struct SeqTrack {
    last: Option<u64>,
    last_stamp: Option<u64>,
}

enum SeqVerdict {
    Next { lost: u64 },
    Duplicate,
    Backwards,
}

impl SeqTrack {
    fn check(&mut self, seq: u64, stamp: u64) -> SeqVerdict {
        let v = match self.last {
            None => SeqVerdict::Next { lost: 0 },
            Some(l) if seq == l => SeqVerdict::Duplicate,
            Some(l) if seq < l => SeqVerdict::Backwards,
            Some(l) => SeqVerdict::Next { lost: seq - l - 1 },
        };
        if !matches!(v, SeqVerdict::Duplicate) {
            self.last = Some(seq);
            self.last_stamp = Some(stamp);
        }
        v
    }
}

fn main_loop(
    node: &Node<calib_ipc::Ipc>,
    sensors: &SensorListeners,
    estimator_ready: &AtomicBool,
    inbox: &Inbox<Cam, Scan, CameraInfo>,
    counters: &Mutex<Counters>,
    dcfg: &DaemonConfig,
) -> Result<()> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<calib_ipc::Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the WaitSet: {e:?}"))?;
    let cam_guard = waitset
        .attach_notification(&sensors.camera_events)
        .map_err(|e| anyhow::anyhow!("attaching camera events: {e:?}"))?;
    let scan_guard = waitset
        .attach_notification(&sensors.lidar_events)
        .map_err(|e| anyhow::anyhow!("attaching LiDAR events: {e:?}"))?;
    let info_guard = waitset
        .attach_notification(&sensors.info_events)
        .map_err(|e| anyhow::anyhow!("attaching camera-info events: {e:?}"))?;
    // Liveness of the input and late camera info are checked on this tick.
    let tick = waitset
        .attach_interval(Duration::from_millis(200))
        .map_err(|e| anyhow::anyhow!("attaching the timer: {e:?}"))?;

    let mut info: Option<CameraInfo> = None;
    let mut cam_seq = SeqTrack::default();
    let mut scan_seq = SeqTrack::default();
    let mut last_input_ns = now_ns();
    let mut no_input_signalled = false;
    let timeout_ns = dcfg.input_timeout_ms * 1_000_000;
    let mut frames: Option<FrameSubscribers> = None;
    let mut subscribe_failed: Option<anyhow::Error> = None;

    let take_info = |info: &mut Option<CameraInfo>| {
        while let Ok(Some(s)) = sensors.info.receive() {
            let i = *s.payload();
            let bad = if i.schema_version != SCHEMA_VERSION {
                Some(format!(
                    "schema version {}, ours {SCHEMA_VERSION}",
                    i.schema_version
                ))
            } else {
                camera_of(&i).err()
            };
            if let Some(why) = bad {
                tracing::warn!(why, "camera info refused");
                bump(counters, |c| c.rejected += 1);
                continue;
            }
            let changed = info.is_none_or(|o| {
                (
                    o.width,
                    o.height,
                    o.fx,
                    o.fy,
                    o.cx,
                    o.cy,
                    o.distortion_model,
                    o.distortion,
                ) != (
                    i.width,
                    i.height,
                    i.fx,
                    i.fy,
                    i.cx,
                    i.cy,
                    i.distortion_model,
                    i.distortion,
                )
            });
            if changed {
                tracing::info!(width = i.width, height = i.height, fx = i.fx, "camera info");
                inbox.put_info(i);
            }
            *info = Some(i);
        }
    };

    let cb = |id: WaitSetAttachmentId<calib_ipc::Ipc>| {
        if id.has_event_from(&info_guard) {
            drain(&sensors.info_events);
        }
        // Camera info first: it may arrive with the first frames.
        take_info(&mut info);
        let died = |d: calib_ipc::sensors::Drained| {
            if d.notifier_died {
                tracing::warn!(
                    "a producer died; cleaning up its resources and holding the extrinsic"
                );
                bump(counters, |c| c.producer_deaths_seen += 1);
                let _ = node.try_cleanup_dead_nodes();
            }
        };
        if id.has_event_from(&cam_guard) {
            died(drain(&sensors.camera_events));
        }
        if id.has_event_from(&scan_guard) {
            died(drain(&sensors.lidar_events));
        }
        let Some(ci) = info else {
            // Without camera info nothing can be validated: leave the samples queued (the buffer
            // keeps the newest) until it arrives.
            if id.has_event_from(&tick) {
                tracing::debug!("still waiting for camera info");
            }
            return CallbackProgression::Continue;
        };
        let f = match &frames {
            Some(f) => f,
            None if !estimator_ready.load(Ordering::Acquire) => {
                return CallbackProgression::Continue;
            }
            None => match FrameSubscribers::new(sensors) {
                Ok(f) => {
                    tracing::info!("estimator ready; subscribed to the camera and LiDAR streams");
                    // The input timeout runs from here: no frame could arrive before.
                    last_input_ns = now_ns();
                    frames.insert(f)
                }
                Err(e) => {
                    subscribe_failed =
                        Some(anyhow::Error::new(e).context("subscribing to the frames"));
                    return CallbackProgression::Stop;
                }
            },
        };
        loop {
            match f.camera.receive() {
                Ok(Some(s)) => {
                    bump(counters, |c| c.camera_frames_received += 1);
                    last_input_ns = now_ns();
                    let h = *s.user_header();
                    match cam_seq.check(h.sequence, h.capture_stamp_ns) {
                        SeqVerdict::Duplicate => {
                            tracing::warn!(seq = h.sequence, "duplicate camera frame dropped");
                            bump(counters, |c| c.rejected += 1);
                            continue;
                        }
                        SeqVerdict::Backwards => {
                            tracing::warn!(
                                seq = h.sequence,
                                "camera sequence went backwards (producer restarted?)"
                            );
                            bump(counters, |c| c.sequence_resets += 1);
                        }
                        SeqVerdict::Next { lost } => {
                            bump(counters, |c| c.lost_in_transport += lost)
                        }
                    }
                    if let Err(e) =
                        validate::camera_frame(&h, s.payload().len(), (ci.width, ci.height))
                    {
                        tracing::warn!(seq = h.sequence, "camera frame dropped: {e}");
                        bump(counters, |c| c.rejected += 1);
                        continue;
                    }
                    inbox.put_camera(Cam(s));
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("camera receive failed: {e:?}");
                    break;
                }
            }
        }
        loop {
            match f.lidar.receive() {
                Ok(Some(s)) => {
                    bump(counters, |c| c.scans_received += 1);
                    last_input_ns = now_ns();
                    no_input_signalled = false;
                    let h = *s.user_header();
                    if let Some(prev) = scan_seq.last_stamp
                        && h.capture_stamp_ns < prev
                    {
                        tracing::warn!(
                            seq = h.sequence,
                            back_s = (prev - h.capture_stamp_ns) as f64 * 1e-9,
                            "LiDAR capture time went backwards (a replay seam or a clock reset); the local map restarts"
                        );
                    }
                    match scan_seq.check(h.sequence, h.capture_stamp_ns) {
                        SeqVerdict::Duplicate => {
                            tracing::warn!(seq = h.sequence, "duplicate LiDAR scan dropped");
                            bump(counters, |c| c.rejected += 1);
                            continue;
                        }
                        SeqVerdict::Backwards => {
                            tracing::warn!(
                                seq = h.sequence,
                                "LiDAR sequence went backwards (producer restarted?)"
                            );
                            bump(counters, |c| c.sequence_resets += 1);
                        }
                        SeqVerdict::Next { lost } => {
                            bump(counters, |c| c.lost_in_transport += lost)
                        }
                    }
                    if let Err(e) = validate::lidar_scan(&h, s.payload()) {
                        tracing::warn!(seq = h.sequence, "LiDAR scan dropped: {e}");
                        bump(counters, |c| c.rejected += 1);
                        continue;
                    }
                    if h.time_layout != calib_msgs::TIMES_NONE {
                        bump(counters, |c| c.scans_timed += 1);
                    }
                    if let Some(Scan(old)) = inbox.put_scan(Scan(s)) {
                        tracing::warn!(
                            dropped_seq = old.user_header().sequence,
                            "worker busy: dropped the older queued scan"
                        );
                        bump(counters, |c| c.dropped_under_pressure += 1);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("LiDAR receive failed: {e:?}");
                    break;
                }
            }
        }
        if id.has_event_from(&tick)
            && !no_input_signalled
            && now_ns().saturating_sub(last_input_ns) > timeout_ns
        {
            tracing::warn!(
                timeout_ms = timeout_ns / 1_000_000,
                "no sensor input; holding the extrinsic"
            );
            inbox.signal_no_input();
            no_input_signalled = true;
        }
        CallbackProgression::Continue
    };
    waitset
        .wait_and_process(cb)
        .map_err(|e| anyhow::anyhow!("WaitSet failed: {e:?}"))?;
    subscribe_failed.map_or(Ok(()), Err)
}

struct WorkerCtx {
    publisher: ExtrinsicsPublisher,
    ecfg: EstimatorConfig,
    dcfg: DaemonConfig,
    initial: Pose,
    accepted_before: u64,
    state_path: PathBuf,
    prefix: String,
    /// Set once the first estimator is built: the main thread then joins the frame streams.
    estimator_ready: Arc<AtomicBool>,
}

fn state_code(s: CalibrationState) -> u32 {
    match s {
        CalibrationState::Monitoring => state::MONITORING,
        CalibrationState::Correcting => state::CORRECTING,
        CalibrationState::Converged => state::CONVERGED,
        CalibrationState::Featureless => state::FEATURELESS,
    }
}

/// The message for the current extrinsic.
struct Outgoing {
    msg: Extrinsics,
}

impl Outgoing {
    fn new(ctx: &WorkerCtx, t: &Pose) -> Self {
        let mut msg = Extrinsics {
            schema_version: SCHEMA_VERSION,
            algorithm_version: ALGORITHM_VERSION,
            sequence: 0,
            parent_frame: frame_name(&ctx.dcfg.parent_frame),
            child_frame: frame_name(&ctx.dcfg.child_frame),
            rotation: [0.0; 9],
            translation: [0.0; 3],
            covariance: [0.0; 36],
            confidence: 0.0,
            state: state::INITIAL,
            dropped_frames: 0,
            camera_sequence: 0,
            lidar_sequence: 0,
            window_first_lidar_sequence: 0,
            source_publish_stamp_ns: 0,
            publish_stamp_ns: 0,
            // A resumed daemon counts on from its persisted updates, from its first message on.
            accepted_updates: ctx.accepted_before,
            miscalibrated: 0,
            reserved: 0,
        };
        set_pose(&mut msg, t);
        Outgoing { msg }
    }

    fn publish(&mut self, p: &ExtrinsicsPublisher, counters: &Mutex<Counters>) {
        let c = match counters.lock() {
            Ok(c) => *c,
            Err(p) => *p.into_inner(),
        };
        self.msg.dropped_frames = (c.dropped_under_pressure + c.shed_late + c.rejected) as u32;
        self.msg.publish_stamp_ns = now_ns();
        match p.publish(&self.msg) {
            Ok(_) => bump(counters, |c| c.extrinsics_published += 1),
            Err(e) => tracing::warn!("publishing extrinsics failed: {e}"),
        }
        self.msg.sequence += 1;
    }
}

fn set_pose(msg: &mut Extrinsics, t: &Pose) {
    let m = pose_to_row_major(t);
    msg.rotation = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
    msg.translation = [m[3], m[7], m[11]];
}

/// Camera frames waiting for their scans: one, so that with the inbox's, the one being processed
/// and the one being received the daemon stays within the 4 samples a camera subscriber may borrow
/// (past that, frames are lost in transport). The newest is the one a scan pairs with anyway: a
/// scan comes within a frame period of its image.
const PAIRER_CAMERAS: usize = 1;

/// Line segments are found ahead of the scan only when scans have been coming at least this long
/// after their camera frames. With the scan right behind its image the two feature stages side by
/// side ([`Estimator::prepare`]) were as fast or faster: KITTI replay, scans published with their
/// images, update p50 67.5 ms finding lines ahead against 62.0 and 65.8 ms without.
const AHEAD_MIN_LEAD_NS: u64 = 10_000_000;

/// How long the image stage waits for its scan before it is set aside (the scan then finds it
/// done): a frame period at 10 Hz.
const SCAN_WAIT: Duration = Duration::from_millis(100);

/// A camera frame whose image stage already ran into the estimator's next slot (cleared whenever
/// another image stage runs: it overwrites the slot).
struct Ahead {
    camera: (u64, u64),
    stats: ImageStats,
}

fn camera_key(c: &CameraSample) -> (u64, u64) {
    let h = c.user_header();
    (h.sequence, h.capture_stamp_ns)
}

fn image_view(camera: &CameraSample) -> ImageView<'_> {
    let ch = camera.user_header();
    ImageView {
        width: ch.width,
        height: ch.height,
        stride: ch.stride as usize,
        format: if ch.pixel_format == PIXEL_GRAY8 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Rgb8
        },
        data: camera.payload(),
    }
}

fn scan_view(scan: &ScanSample) -> ScanView<'_> {
    let (points, times) = calib_ipc::validate::scan_parts(scan.user_header(), scan.payload());
    ScanView { points, times }
}

fn scan_stamp_s(scan: &ScanSample) -> f64 {
    scan.user_header().capture_stamp_ns as f64 * 1e-9
}

fn paired(p: Paired<Cam, Scan>) -> Option<(CameraSample, ScanSample)> {
    match p {
        Paired::Pair(Cam(c), Scan(s)) => Some((c, s)),
        Paired::Pending => None,
    }
}

type WorkItem = Work<Cam, Scan, CameraInfo>;

/// What [`image_ahead`] got done before its scan came (or did not).
enum AheadOutcome {
    /// The scan came after the image stage was done: the LiDAR stage is left.
    Imaged(Result<ImageStats, UpdateError>, ScanSample, u64),
    /// The scan came while the image stage was still running: the LiDAR stage ran beside it.
    Prepared(Result<Prepared, UpdateError>, ScanSample, u64),
    /// No scan for it came in time: the image stage is done and waits with the frame.
    NoScan(Result<ImageStats, UpdateError>),
}

/// A camera frame that came before its scan: its image stage (line segments, then the maps) runs on
/// a thread of its own while this one waits for the scan. Anything else that arrives meanwhile
/// ends the wait and is handed back in `deferred`; so does no scan within [`SCAN_WAIT`] (nothing
/// then).
fn image_ahead(
    e: &mut Estimator,
    camera: &Cam,
    inbox: &Inbox<Cam, Scan, CameraInfo>,
    pairer: &Pairer<Cam, Scan>,
    deferred: &mut Option<WorkItem>,
) -> AheadOutcome {
    let (mut image, mut lidar) = e.stages();
    // The view, not the sample, crosses to the thread: a sample is not `Sync`, its pixels are.
    let view = image_view(&camera.0);
    std::thread::scope(|sc| {
        let h = sc.spawn(move || {
            let _span = tracing::debug_span!("image ahead").entered();
            // The maps too, not only the segments: made after the scan came, beside its LiDAR
            // stage, they were on its path (through the sidecar in a slow hour, features p50 29–31
            // ms that way against 17–20 ms with the maps made here).
            image.run(&view)
        });
        let join = |h: std::thread::ScopedJoinHandle<'_, _>| {
            h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
        };
        let scan = match inbox.take(SCAN_WAIT) {
            Work::Scan(s) if pairer.matches(camera, &s) => s.0,
            Work::Idle => return AheadOutcome::NoScan(join(h)),
            other => {
                *deferred = Some(other);
                return AheadOutcome::NoScan(join(h));
            }
        };
        let t_start = now_ns();
        if h.is_finished() {
            return AheadOutcome::Imaged(join(h), scan, t_start);
        }
        // A scan right behind its image: its LiDAR stage beside the rest of the image stage.
        // (Should the image then be refused, the local map keeps the scan, as the next frame's
        // would.)
        let lidar = {
            let _span = tracing::debug_span!("lidar", seq = scan.user_header().sequence).entered();
            lidar.run(&scan_view(&scan), scan_stamp_s(&scan))
        };
        let prepared = join(h).and_then(|image| {
            let (lidar, local_map) = lidar?;
            Ok(Prepared {
                image,
                lidar,
                local_map,
            })
        });
        AheadOutcome::Prepared(prepared, scan, t_start)
    })
}

/// A frame the budget does not judge: the LiDAR stage with line points ([`Budgeted::Lines`]) or
/// the odometry alone. `Some` when the odometry saw the mount jump: the frame's LiDAR stage,
/// complete, for the image and search to follow.
fn lidar_only(
    e: &mut Estimator,
    scan: &ScanSample,
    work: Budgeted,
) -> Result<Option<(calib_core::LidarStats, LocalMapStatus)>, UpdateError> {
    let jumped = |s: &LocalMapStatus| matches!(s, LocalMapStatus::Registered { jump: Some(_), .. });
    let view = scan_view(scan);
    if work == Budgeted::Lines {
        let (lidar, status) = e.prepare_lidar(&view, scan_stamp_s(scan))?;
        return Ok(jumped(&status).then_some((lidar, status)));
    }
    let status = e.prepare_odometry(&view, scan_stamp_s(scan))?;
    Ok(jumped(&status).then(|| e.prepare_lines(&view, status)))
}

/// A frame the budget ran through the LiDAR stage only: the held extrinsic, its state and
/// confidence as they were, for this frame's sequence numbers; the odometry saw no jump, so the
/// verdict is calibrated.
fn hold(out: &mut Outgoing, ch: &calib_msgs::CameraFrameHeader, sh: &calib_msgs::LidarScanHeader) {
    let m = &mut out.msg;
    m.camera_sequence = ch.sequence;
    m.lidar_sequence = sh.sequence;
    m.source_publish_stamp_ns = sh.publish_stamp_ns;
    m.miscalibrated = 0;
}

/// A frame whose image stage ran ahead: its scan's LiDAR stage, and the two together.
fn with_lidar(
    e: &mut Estimator,
    scan: &ScanSample,
    image: ImageStats,
) -> Result<Prepared, UpdateError> {
    let (lidar, local_map) = e.prepare_lidar(&scan_view(scan), scan_stamp_s(scan))?;
    Ok(Prepared {
        image,
        lidar,
        local_map,
    })
}

fn worker_loop(
    ctx: WorkerCtx,
    inbox: &Inbox<Cam, Scan, CameraInfo>,
    counters: &Mutex<Counters>,
) -> Latency {
    let mut latency = Latency::new();
    let mut est: Option<Estimator> = None;
    let tol_ns = (ctx.dcfg.pair_tolerance_ms * 1e6) as u64;
    let mut pairer: Pairer<Cam, Scan> = Pairer::new(tol_ns, PAIRER_CAMERAS);
    let mut shedder = Shedder::new(ctx.dcfg.update_deadline_ms);
    let mut ahead: Option<Ahead> = None;
    let mut deferred: Option<WorkItem> = None;
    // How long after its camera frame the last processed scan was published.
    let mut lead_ns = 0u64;
    let mut out = Outgoing::new(&ctx, &ctx.initial);
    let mut accepted = ctx.accepted_before;
    // The estimated time offset as last persisted (a stated one is never persisted).
    let estimating_offset = !ctx.ecfg.lidar.image_delay_known;
    let mut persisted_offset = ctx.ecfg.lidar.image_delay_s;
    let mut window: std::collections::VecDeque<u64> = std::collections::VecDeque::new();
    let mut budget = CpuBudget::new(ctx.dcfg.cpu_budget, ctx.ecfg.local_map_scans);
    let mut degrader = Degrader::new();
    // Late joiners get the starting extrinsic before any frame arrives.
    out.publish(&ctx.publisher, counters);
    loop {
        let work = match deferred.take() {
            Some(w) => w,
            None => inbox.take(Duration::from_millis(200)),
        };
        budget.charge(now_ns(), process_cpu_s());
        let pair = match work {
            Work::Stop => {
                pairer.clear_scan();
                bump(counters, |c| c.unpaired_scans = pairer.unpaired_scans);
                break;
            }
            Work::Idle => {
                ctx.publisher.serve_late_joiners();
                None
            }
            Work::NoInput => {
                out.msg.state = state::NO_INPUT;
                out.publish(&ctx.publisher, counters);
                None
            }
            Work::Camera(c) => paired(pairer.push_camera(c)),
            Work::Scan(s) => {
                let p = paired(pairer.push_scan(s));
                bump(counters, |c| c.unpaired_scans = pairer.unpaired_scans);
                p
            }
            Work::Info(i) => {
                let current = est.as_ref().map_or(ctx.initial, |e| e.extrinsic());
                let t0 = std::time::Instant::now();
                // Checked when it was taken in.
                let Ok(camera) = camera_of(&i) else { continue };
                let mut e = Estimator::with_camera(ctx.ecfg.clone(), &camera, ctx.initial);
                e.set_extrinsic(current);
                tracing::info!(
                    ms = t0.elapsed().as_millis() as u64,
                    width = i.width,
                    height = i.height,
                    distortion_model = i.distortion_model,
                    "estimator built"
                );
                ctx.estimator_ready.store(true, Ordering::Release);
                est = Some(e);
                window.clear();
                ahead = None;
                None
            }
        };
        let Some(e) = est.as_mut() else {
            continue;
        };
        let detail = degrader.detail(budget.steady());
        e.set_image_detail(detail);
        let cpu_start = process_cpu_s();
        let (camera, scan_sample, t_start, image_done, prepared) = match pair {
            Some((camera, scan)) => {
                let h = scan.user_header();
                degrader.scan(h.capture_stamp_ns, h.sequence);
                let t_start = now_ns();
                let early = ahead.take().filter(|a| a.camera == camera_key(&camera));
                let image_done = early.is_some();
                let waited_us = t_start.saturating_sub(scan.user_header().publish_stamp_ns) / 1000;
                if !shedder.admit(waited_us, image_done) {
                    tracing::debug!(
                        seq = scan.user_header().sequence,
                        waited_ms = waited_us / 1000,
                        "shed: too late to meet the update deadline"
                    );
                    bump(counters, |c| c.shed_late += 1);
                    continue;
                }
                let _span =
                    tracing::debug_span!("features", seq = scan.user_header().sequence).entered();
                let planned = budget.plan();
                let prepared = match (early, planned) {
                    (Some(a), _) => with_lidar(e, &scan, a.stats).inspect(|_| {
                        bump(counters, |c| c.images_prepared_ahead += 1);
                    }),
                    (None, Budgeted::Full) => {
                        e.prepare(&image_view(&camera), &scan_view(&scan), scan_stamp_s(&scan))
                    }
                    (None, work) => match lidar_only(e, &scan, work) {
                        Ok(Some((lidar, local_map))) => {
                            // The odometry saw the mount move: this frame is judged with its
                            // image after all, and every frame after until the verdict settles.
                            tracing::info!(
                                seq = scan.user_header().sequence,
                                "the odometry saw the mount move; every frame is judged until the verdict settles"
                            );
                            budget.alarm();
                            e.prepare_image(&image_view(&camera)).map(|image| Prepared {
                                image,
                                lidar,
                                local_map,
                            })
                        }
                        Ok(None) => {
                            let (ch, sh) = (*camera.user_header(), *scan.user_header());
                            lead_ns = sh.publish_stamp_ns.saturating_sub(ch.publish_stamp_ns);
                            hold(&mut out, &ch, &sh);
                            out.publish(&ctx.publisher, counters);
                            bump(counters, |c| {
                                c.frames_lidar_only += 1;
                                c.frames_odometry_only += u64::from(work == Budgeted::Odometry);
                            });
                            latency.record_cpu(now_ns(), process_cpu_s(), budget.steady());
                            continue;
                        }
                        Err(err) => Err(err),
                    },
                };
                (camera, scan, t_start, image_done, prepared)
            }
            None => {
                // A camera frame with no scan yet: its line segments now, once, when scans have been
                // coming late enough to make it pay (and not when a scan is already waiting: it
                // pairs first).
                let fresh = pairer
                    .newest_camera()
                    .is_some_and(|Cam(c)| ahead.as_ref().is_none_or(|a| a.camera != camera_key(c)));
                // Nor when the budget will not pay for this frame's image stage.
                if !fresh
                    || lead_ns < AHEAD_MIN_LEAD_NS
                    || inbox.has_scan()
                    || !budget.next_is_full()
                {
                    continue;
                }
                let Some(cam) = pairer.take_newest_camera() else {
                    continue;
                };
                let t0 = now_ns();
                ahead = None;
                let outcome = image_ahead(e, &cam, inbox, &pairer, &mut deferred);
                let Cam(camera) = cam;
                // A scan taken up the moment it came: it has not waited, so nothing here is shed.
                let (scan, t_start, image_done, prepared) = match outcome {
                    AheadOutcome::Imaged(image, scan, t_start) => {
                        let _span =
                            tracing::debug_span!("features", seq = scan.user_header().sequence)
                                .entered();
                        let prepared = image.and_then(|image| with_lidar(e, &scan, image));
                        (scan, t_start, true, prepared)
                    }
                    AheadOutcome::Prepared(prepared, scan, t_start) => {
                        (scan, t_start, false, prepared)
                    }
                    AheadOutcome::NoScan(image) => {
                        // Its scan is late: the image stage waits with the frame. A refused image
                        // is reported when its scan comes.
                        ahead = image.ok().map(|stats| Ahead {
                            camera: camera_key(&camera),
                            stats,
                        });
                        pairer.push_camera(Cam(camera));
                        continue;
                    }
                };
                let h = scan.user_header();
                degrader.scan(h.capture_stamp_ns, h.sequence);
                // Camera frame taken → its scan taken.
                latency.record_lines_ahead(t_start.saturating_sub(t0) / 1000);
                bump(counters, |c| c.images_prepared_ahead += 1);
                (camera, scan, t_start, image_done, prepared)
            }
        };
        let ch = *camera.user_header();
        let sh = *scan_sample.user_header();
        lead_ns = sh.publish_stamp_ns.saturating_sub(ch.publish_stamp_ns);
        if pairer
            .pending_scan()
            .is_some_and(|Scan(p)| p.user_header().sequence < sh.sequence)
        {
            pairer.clear_scan();
            bump(counters, |c| c.unpaired_scans = pairer.unpaired_scans);
        }
        let prepared = match prepared {
            Ok(p) => p,
            Err(err) => {
                let what = match &err {
                    UpdateError::Image(_) => "camera frame",
                    UpdateError::Scan(_) => "LiDAR scan",
                };
                tracing::warn!(seq = sh.sequence, "{what} refused by the estimator: {err}");
                bump(counters, |c| c.rejected += 1);
                continue;
            }
        };
        let t_feat = now_ns();
        let rep = {
            let _span = tracing::debug_span!("search", seq = sh.sequence).entered();
            e.search(sh.sequence, prepared)
        };
        let t_search = now_ns();
        if rep.state != CalibrationState::Featureless {
            window.push_back(sh.sequence);
            while window.len() > rep.window_len.max(1) {
                window.pop_front();
            }
        }
        if rep.update.is_some() {
            accepted += 1;
        }
        let m = &mut out.msg;
        set_pose(m, &rep.extrinsic);
        for r in 0..6 {
            for c in 0..6 {
                m.covariance[r * 6 + c] = rep.covariance[(r, c)];
            }
        }
        m.confidence = rep.confidence;
        m.state = state_code(rep.state);
        m.miscalibrated = u32::from(rep.miscalibrated);
        m.camera_sequence = ch.sequence;
        m.lidar_sequence = sh.sequence;
        m.window_first_lidar_sequence = window.front().copied().unwrap_or(sh.sequence);
        m.source_publish_stamp_ns = sh.publish_stamp_ns;
        m.accepted_updates = accepted;
        {
            let _span = tracing::debug_span!("publish", seq = sh.sequence).entered();
            out.publish(&ctx.publisher, counters);
        }
        let t_pub = now_ns();
        let cpu_now = process_cpu_s();
        // A window that prefers another extrinsic in every frame brings back every frame too:
        // on the budget's sparse frames alone, a slow drift went uncorrected (72 s at 0.1° per
        // 10 s: 0.7° off at the end).
        let was_steady = budget.steady();
        budget.full_frame(
            cpu_now - cpu_start,
            matches!(
                rep.state,
                CalibrationState::Monitoring | CalibrationState::Converged
            ) && !rep.miscalibrated
                && !rep.window_disagrees,
        );
        if was_steady && !budget.steady() {
            tracing::info!(
                seq = sh.sequence,
                miscalibrated = rep.miscalibrated,
                window_disagrees = rep.window_disagrees,
                "the verdict is unsettled; every frame is judged until it settles"
            );
        }
        latency.record_cpu(t_pub, cpu_now, budget.steady());
        // Release the shared-memory samples before the (slow) state write.
        drop((camera, scan_sample));
        let us = |a: u64, b: u64| b.saturating_sub(a) / 1000;
        shedder.record(us(t_start, t_pub), image_done);
        degrader.record(us(sh.publish_stamp_ns, t_pub));
        latency.record(&StageTimes {
            wait_us: us(sh.publish_stamp_ns, t_start),
            features_us: us(t_start, t_feat),
            search_us: us(t_feat, t_search),
            publish_us: us(t_search, t_pub),
            total_us: us(sh.publish_stamp_ns, t_pub),
        });
        bump(counters, |c| {
            c.frames_processed += 1;
            c.frames_coarse += u64::from(detail == Detail::Coarse);
            c.accepted_updates = accepted - ctx.accepted_before;
        });
        tracing::info!(
            seq = sh.sequence,
            state = rep.state.name(),
            confidence = format!("{:.2}", rep.confidence),
            update = rep.update.map_or("none", |u| u.name()),
            miscalibrated = rep.miscalibrated,
            time_offset_ms = format!("{:.1}", rep.time_offset_s * 1e3),
            update_ms = format!("{:.1}", us(sh.publish_stamp_ns, t_pub) as f64 / 1e3),
            coarse = detail == Detail::Coarse,
            "frame"
        );
        let offset_moved = estimating_offset && rep.time_offset_s != persisted_offset;
        if rep.update.is_some() || offset_moved {
            persisted_offset = rep.time_offset_s;
            let s = PersistedState {
                t_cam_lidar: pose_to_row_major(&rep.extrinsic),
                confidence: rep.confidence,
                lidar_sequence: sh.sequence,
                accepted_updates: accepted,
                prefix: ctx.prefix.clone(),
                time_offset_s: estimating_offset.then_some(rep.time_offset_s),
            };
            if let Err(err) = write_state(&ctx.state_path, &s) {
                tracing::warn!("persisting the accepted extrinsic failed: {err}");
                bump(counters, |c| c.state_write_failures += 1);
            }
        }
        if rep.climbed_ahead {
            bump(counters, |c| c.refinements_climbed_ahead += 1);
        }
        // The next frame's refinement climb now, between frames, off its scan's path to its estimate;
        // not when its scan or its image is already here: its search climbs only if nothing else
        // changed the extrinsic, to the same result, and an image waiting for the climb would have
        // its image stage run late (with every update ending after the next image came, the
        // daemon found them ahead for 377–721 of 1,032 frames, against 545–1,033 without the climb).
        if !inbox.has_frame() {
            let t_ahead = now_ns();
            let _span = tracing::debug_span!("refine_ahead", seq = sh.sequence).entered();
            e.refine_ahead();
            latency.record_refine_ahead(us(t_ahead, now_ns()));
        }
    }
    latency
}
