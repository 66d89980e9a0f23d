//! `ros2-bridge`: the sidecar on a ROS 2 stack, with no ROS installation (RustDDS through
//! `ros2-client`). It subscribes to a camera's image and camera info and a LiDAR's cloud, feeds them
//! into the calibrator daemon through the producer shim, and publishes the daemon's extrinsic on
//! `/tf_static` and its state on `/diagnostics`. `ROS_DOMAIN_ID` is honoured.
//!
//! Two threads: one takes DDS samples (woken by mio, never polling) and writes them into shared
//! memory; the main one waits on the extrinsics channel and publishes to ROS.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result, anyhow, bail};
use calib_datasets::cli::TopicArgs;
use calib_datasets::ros_msgs::{ByteBuf, CameraInfo, CompressedImage, Image, PointCloud2, Time};
use calib_ipc::Prefix;
use calib_ipc::extrinsics::ExtrinsicsSubscriber;
use calib_ipc::producer::{ProducerConfig, SensorProducer};
use calib_ipc::services::Opener;
use calib_msgs::Extrinsics;
use calib_ros2::ingest::{Ingest, IngestError};
use calib_ros2::msgs::{BridgeCounters, DiagnosticArray, TFMessage, diagnostics_of, tf_of};
use calib_sidecar::latency::{Percentiles, histogram};
use clap::Parser;
use hdrhistogram::Histogram;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageInfo, MessageTypeName, Name, Node, NodeName, NodeOptions,
    QosProfile, Subscription,
};

// No mimalloc here, unlike the other binaries: RustDDS assembles every 2 MB cloud in a fresh
// buffer, and mimalloc handed each one new pages from the OS (take() 7 ms, two thirds of it in the
// kernel zeroing pages); glibc's malloc reuses the freed block (take() 0.7 ms; measured with 30
// KITTI clouds from Cyclone DDS).

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Bridge ROS 2 sensor topics into the calibrator sidecar, and its extrinsic out to /tf_static and /diagnostics"
)]
struct Args {
    /// Deployment prefix of the sidecar (must match the daemon's).
    #[arg(long, default_value = "calib")]
    prefix: String,
    /// An image topic ending in `/compressed` carries sensor_msgs/msg/CompressedImage.
    #[command(flatten)]
    topics: TopicArgs,
    /// Subscribe to the sensor topics reliably. Default: best effort, ROS 2's sensor-data QoS,
    /// which takes the samples of reliable and best-effort publishers alike and never makes a
    /// driver wait for the bridge.
    #[arg(long)]
    reliable_sensors: bool,
    /// Keep-last depth of the sensor subscriptions (ROS 2's sensor-data profile has 5).
    #[arg(long, default_value_t = 5)]
    sensor_depth: usize,
    #[arg(long, default_value = "/tf_static")]
    tf_topic: String,
    #[arg(long, default_value = "/diagnostics")]
    diagnostics_topic: String,
    /// Seconds between diagnostics while nothing changes (a change is sent at once).
    #[arg(long, default_value_t = 1.0)]
    diagnostics_period: f64,
    /// Image capacity of the shared memory, in bytes (sized at start): 1920x1200 RGB by default.
    #[arg(long, default_value_t = 1920 * 1200 * 3)]
    max_image_bytes: usize,
    /// Cloud capacity of the shared memory, in points (sized at start): a 128-beam LiDAR's sweep.
    #[arg(long, default_value_t = 300_000)]
    max_scan_points: usize,
    /// Write the bridge's latency (DDS arrival to shim publish, per topic) and counters here as
    /// JSON on exit.
    #[arg(long)]
    latency_report: Option<PathBuf>,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            // RustDDS reports every discovery step at info.
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,rustdds=warn,ros2_client=warn".into()),
        )
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: a log file or pipe gets plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    calib_ipc::setup::route_iceoryx2_logs();
    if let Err(e) = run(Args::parse()) {
        eprintln!("ros2-bridge: error: {e:#}");
        std::process::exit(1);
    }
}

/// `ROS_DOMAIN_ID` as ROS 2 reads it: unset means 0.
fn domain_id() -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(s) if s.trim().is_empty() => Ok(0),
        Ok(s) => s
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|&d| d <= 232)
            .ok_or_else(|| anyhow!("ROS_DOMAIN_ID={s:?}: expected an integer 0..=232")),
    }
}

fn topic_name(full: &str) -> Result<Name> {
    Name::parse(full).map_err(|e| anyhow!("topic {full:?}: {e:?}"))
}

fn sensor_qos(args: &Args) -> QosProfile {
    let q = QosProfile::subscription_default().history(History::KeepLast {
        depth: args.sensor_depth,
    });
    if args.reliable_sensors {
        q.reliability(Reliability::Reliable {
            when_full: WhenFull::DEFAULT,
        })
    } else {
        q.reliability(Reliability::BestEffort)
    }
}

fn subscribe<M: 'static>(
    node: &mut Node,
    topic: &str,
    pkg: &str,
    ty: &str,
    qos: QosProfile,
) -> Result<Subscription<M>> {
    let t = node
        .create_topic(&topic_name(topic)?, MessageTypeName::new(pkg, ty), &qos)
        .map_err(|e| anyhow!("topic {topic}: {e:?}"))?;
    node.create_subscription::<M>(&t, Some(qos))
        .map_err(|e| anyhow!("subscribing to {topic}: {e:?}"))
}

/// Per-topic latency, microseconds: DDS arrival → shim publish, and of that the bridge's own work
/// (taken from the reader → published).
struct Latencies {
    image: Histogram<u64>,
    cloud: Histogram<u64>,
    image_work: Histogram<u64>,
    cloud_work: Histogram<u64>,
}

fn now_ros_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// Microseconds since the sample reached the DDS reader (its receive time, else when it was taken).
fn since_arrival_us(info: &MessageInfo, taken: Instant) -> u64 {
    match info.received_timestamp() {
        Some(t) => ((now_ros_ns() - t.to_nanos()).max(0) / 1000) as u64,
        None => taken.elapsed().as_micros() as u64,
    }
}

enum ImageSub {
    Raw(Subscription<Image<ByteBuf>>),
    Compressed(Subscription<CompressedImage<ByteBuf>>),
}

struct Inputs {
    image: ImageSub,
    info: Subscription<CameraInfo>,
    cloud: Subscription<PointCloud2<ByteBuf>>,
}

const INFO: Token = Token(0);
const IMAGE: Token = Token(1);
const CLOUD: Token = Token(2);

/// The ingest thread: DDS samples into shared memory until `stop`.
fn ingest_loop(
    prefix: Prefix,
    cfg: ProducerConfig,
    mut inputs: Inputs,
    stop: Arc<AtomicBool>,
    shared: Arc<Mutex<BridgeCounters>>,
) -> Result<Latencies> {
    let setup = calib_ipc::setup::node(&prefix, "ros2-bridge-in")?;
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let mut ingest = Ingest::new(SensorProducer::new(&opener, cfg)?);
    let mut poll = Poll::new().context("creating the mio poll")?;
    let reg = poll.registry();
    reg.register(&mut inputs.info, INFO, Interest::READABLE)?;
    match &mut inputs.image {
        ImageSub::Raw(s) => reg.register(s, IMAGE, Interest::READABLE)?,
        ImageSub::Compressed(s) => reg.register(s, IMAGE, Interest::READABLE)?,
    }
    reg.register(&mut inputs.cloud, CLOUD, Interest::READABLE)?;
    let mut events = Events::with_capacity(16);
    let mut lat = Latencies {
        image: histogram(),
        cloud: histogram(),
        image_work: histogram(),
        cloud_work: histogram(),
    };
    let mut warned = 0u64;
    let mut warn = |what: &str, e: &dyn std::fmt::Display| {
        // Every malformed message counts; the log says the first few and then one in a hundred.
        warned += 1;
        if warned <= 5 || warned.is_multiple_of(100) {
            tracing::warn!(dropped = warned, "{what}: {e}; dropped");
        }
    };
    while !stop.load(Ordering::Relaxed) {
        // The timeout only bounds how long a stop request waits.
        if let Err(e) = poll.poll(&mut events, Some(Duration::from_millis(200))) {
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return Err(e).context("waiting for DDS samples");
        }
        // Edge-triggered: drain every reader, camera info first (images and clouds need it).
        loop {
            let mut took = false;
            match inputs.info.take() {
                Ok(Some((m, _))) => {
                    took = true;
                    if let Err(e) = ingest.camera_info(&m) {
                        ingest.counters.malformed_dropped += 1;
                        warn("camera info", &e);
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    ingest.counters.malformed_dropped += 1;
                    warn("camera info (undecodable CDR)", &format!("{e:?}"));
                    took = true;
                }
            }
            let image = match &inputs.image {
                ImageSub::Compressed(s) => s.take().map(|o| {
                    o.map(|(m, i)| {
                        let t = Instant::now();
                        (ingest.compressed_image(&m), i, t)
                    })
                }),
                ImageSub::Raw(s) => s.take().map(|o| {
                    o.map(|(m, i)| {
                        let t = Instant::now();
                        (ingest.image(&m), i, t)
                    })
                }),
            };
            took |= record(
                image,
                &mut ingest.counters,
                [&mut lat.image, &mut lat.image_work],
                "image",
                &mut warn,
            );
            let cloud = inputs.cloud.take().map(|o| {
                o.map(|(m, i)| {
                    let t = Instant::now();
                    (ingest.cloud(&m), i, t)
                })
            });
            took |= record(
                cloud,
                &mut ingest.counters,
                [&mut lat.cloud, &mut lat.cloud_work],
                "cloud",
                &mut warn,
            );
            if let Ok(mut s) = shared.lock() {
                *s = ingest.counters;
            }
            if !took {
                break;
            }
        }
    }
    Ok(lat)
}

type Taken<H> =
    Result<Option<(Result<H, IngestError>, MessageInfo, Instant)>, ros2_client::ReadError>;

/// Count and time one taken sample; whether there was one.
fn record<H>(
    r: Taken<H>,
    counters: &mut BridgeCounters,
    [total, work]: [&mut Histogram<u64>; 2],
    what: &str,
    warn: &mut impl FnMut(&str, &dyn std::fmt::Display),
) -> bool {
    match r {
        Ok(None) => false,
        Ok(Some((Ok(_), info, taken))) => {
            work.saturating_record((taken.elapsed().as_micros() as u64).max(1));
            total.saturating_record(since_arrival_us(&info, taken).max(1));
            true
        }
        Ok(Some((Err(e @ IngestError::Publish(_)), _, _))) => {
            counters.publish_failed += 1;
            warn(what, &e);
            true
        }
        Ok(Some((Err(IngestError::NoCameraInfo), _, _))) => {
            counters.publish_failed += 1;
            true
        }
        Ok(Some((Err(e), _, _))) => {
            counters.malformed_dropped += 1;
            warn(what, &e);
            true
        }
        Err(e) => {
            counters.malformed_dropped += 1;
            warn(&format!("{what} (undecodable CDR)"), &format!("{e:?}"));
            true
        }
    }
}

fn run(args: Args) -> Result<()> {
    let prefix = Prefix::new(&args.prefix)?;
    if !(args.diagnostics_period.is_finite() && args.diagnostics_period > 0.0) {
        bail!("--diagnostics-period must be positive seconds");
    }
    let domain = domain_id()?;
    let context = Context::with_options(ContextOptions::new().domain_id(domain))
        .map_err(|e| anyhow!("creating the DDS participant on domain {domain}: {e:?}"))?;
    let mut node = context
        .new_node(
            NodeName::new("/", "calib_bridge").map_err(|e| anyhow!("{e:?}"))?,
            // No rosout: the bridge logs through tracing.
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|e| anyhow!("creating the ROS 2 node: {e:?}"))?;
    let qos = sensor_qos(&args);
    let t = &args.topics;
    let compressed = t.image_topic.ends_with("/compressed");
    let inputs = Inputs {
        image: if compressed {
            ImageSub::Compressed(subscribe(
                &mut node,
                &t.image_topic,
                "sensor_msgs",
                "CompressedImage",
                qos.clone(),
            )?)
        } else {
            ImageSub::Raw(subscribe(
                &mut node,
                &t.image_topic,
                "sensor_msgs",
                "Image",
                qos.clone(),
            )?)
        },
        // Camera info is small and every frame repeats it: the same QoS as the frames.
        info: subscribe(
            &mut node,
            &t.camera_info_topic,
            "sensor_msgs",
            "CameraInfo",
            qos.clone(),
        )?,
        cloud: subscribe(&mut node, &t.cloud_topic, "sensor_msgs", "PointCloud2", qos)?,
    };
    // tf2's static-transform QoS: reliable, transient local, depth 1, so a node that starts later
    // still receives the current extrinsic.
    let tf_qos = QosProfile::publisher_default()
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 });
    let tf_topic = node
        .create_topic(
            &topic_name(&args.tf_topic)?,
            MessageTypeName::new("tf2_msgs", "TFMessage"),
            &tf_qos,
        )
        .map_err(|e| anyhow!("topic {}: {e:?}", args.tf_topic))?;
    let tf_pub = node
        .create_publisher::<TFMessage>(&tf_topic, Some(tf_qos))
        .map_err(|e| anyhow!("publishing {}: {e:?}", args.tf_topic))?;
    // The diagnostic aggregator's QoS: reliable, volatile, the last 10.
    let diag_qos = QosProfile::publisher_default().history(History::KeepLast { depth: 10 });
    let diag_topic = node
        .create_topic(
            &topic_name(&args.diagnostics_topic)?,
            MessageTypeName::new("diagnostic_msgs", "DiagnosticArray"),
            &diag_qos,
        )
        .map_err(|e| anyhow!("topic {}: {e:?}", args.diagnostics_topic))?;
    let diag_pub = node
        .create_publisher::<DiagnosticArray>(&diag_topic, Some(diag_qos))
        .map_err(|e| anyhow!("publishing {}: {e:?}", args.diagnostics_topic))?;

    let stop = Arc::new(AtomicBool::new(false));
    let shared = Arc::new(Mutex::new(BridgeCounters::default()));
    let cfg = ProducerConfig {
        sensor_id: 3,
        max_image_bytes: args.max_image_bytes,
        max_scan_points: args.max_scan_points,
        // Drivers' clouds often carry per-point times (Ouster `t`, Velodyne `time`): they de-skew.
        scan_times: true,
    };
    let worker = {
        let (prefix, stop, shared) = (prefix.clone(), stop.clone(), shared.clone());
        std::thread::Builder::new()
            .name("ros2-ingest".into())
            .spawn(move || ingest_loop(prefix, cfg, inputs, stop, shared))
            .context("starting the ingest thread")?
    };

    let setup = calib_ipc::setup::node(&prefix, "ros2-bridge-out")?;
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let mut sub = ExtrinsicsSubscriber::new(&opener)?;
    tracing::info!(
        domain,
        image = %t.image_topic,
        camera_info = %t.camera_info_topic,
        cloud = %t.cloud_topic,
        tf = %args.tf_topic,
        prefix = %prefix,
        "bridge running"
    );
    let mut last_tf: Option<([f64; 9], [f64; 3])> = None;
    let mut last_diag: Option<(Instant, u32, u32)> = None;
    let mut tf_sent = 0u64;
    let period = Duration::from_secs_f64(args.diagnostics_period);
    let mut outcome = Ok(());
    while setup.node.wait(Duration::ZERO).is_ok() && !worker.is_finished() {
        let msgs: Vec<Extrinsics> = match sub.wait(Duration::from_millis(200)) {
            Ok(m) => m,
            // A termination signal interrupts the wait: a clean stop, not an error.
            Err(_) if setup.node.wait(Duration::ZERO).is_err() => break,
            Err(e) => {
                outcome = Err(anyhow!("{e}"));
                break;
            }
        };
        let stamp = Time::from_ns(now_ros_ns().max(0) as u64);
        if let Some(e) = msgs.last()
            && last_tf != Some((e.rotation, e.translation))
        {
            match tf_pub.publish(tf_of(e, stamp)) {
                Ok(()) => {
                    tf_sent += 1;
                    last_tf = Some((e.rotation, e.translation));
                    tracing::info!(
                        accepted_updates = e.accepted_updates,
                        "extrinsic sent on tf"
                    );
                }
                Err(err) => tracing::warn!("publishing {}: {err:?}", args.tf_topic),
            }
        }
        // Diagnostics go out at their period whether or not the daemon said anything new (a
        // monitor that joins later hears the state within a period), and at once on a change.
        let Some(e) = sub.latest() else { continue };
        let due = last_diag
            .is_none_or(|(t, s, m)| t.elapsed() >= period || s != e.state || m != e.miscalibrated);
        if due {
            let mut counters = shared.lock().map(|c| *c).unwrap_or_default();
            counters.tf_published = tf_sent;
            if let Err(err) = diag_pub.publish(diagnostics_of(e, stamp, &counters)) {
                tracing::warn!("publishing {}: {err:?}", args.diagnostics_topic);
            }
            last_diag = Some((Instant::now(), e.state, e.miscalibrated));
        }
    }
    stop.store(true, Ordering::Relaxed);
    let lat = worker
        .join()
        .map_err(|_| anyhow!("the ingest thread panicked"))??;
    let mut counters = shared.lock().map(|c| *c).unwrap_or_default();
    counters.tf_published = tf_sent;
    tracing::info!(
        image_p99_ms = lat.image.value_at_quantile(0.99) as f64 / 1e3,
        cloud_p99_ms = lat.cloud.value_at_quantile(0.99) as f64 / 1e3,
        clouds = counters.clouds_published,
        malformed = counters.malformed_dropped,
        "bridge stopping"
    );
    if let Some(p) = &args.latency_report {
        let report = serde_json::json!({
            "dds_arrival_to_shim_publish": {
                "image": Percentiles::of(&lat.image),
                "cloud": Percentiles::of(&lat.cloud),
            },
            "taken_to_shim_publish": {
                "image": Percentiles::of(&lat.image_work),
                "cloud": Percentiles::of(&lat.cloud_work),
            },
            "counters": counters,
        });
        std::fs::write(p, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    outcome
}
