//! `transport-bench`: one-way latency of a camera frame (1.4 MB) and a LiDAR-scan-sized payload (2 MB)
//! between two processes, through the producer shim (iceoryx2, event wake-up) and through a Unix-domain
//! stream socket (a copy through the kernel).
//!
//! Both sides do the same work: the sender writes the whole payload, stamps it (CLOCK_MONOTONIC) and
//! sends; the receiver wakes up, takes its stamp on receipt, then reads every byte and checks the
//! pattern. The latency is receipt stamp − send stamp. The receiver is this binary, re-spawned.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use calib_ipc::producer::{ProducerConfig, SensorProducer};
use calib_ipc::sensors::{FrameSubscribers, SensorListeners, drain};
use calib_ipc::services::Opener;
use calib_ipc::{Prefix, now_ns};
use calib_msgs::PIXEL_GRAY8;
use clap::Parser;
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "iceoryx2 (producer shim) vs Unix socket, one-way, two processes"
)]
struct Args {
    /// Payload sizes in bytes.
    #[arg(long, value_delimiter = ',', default_values_t = [1_397_250usize, 2_097_152])]
    bytes: Vec<usize>,
    /// Measured messages per size and transport.
    #[arg(long, default_value_t = 2000)]
    count: usize,
    /// Unmeasured messages first (page faults of fresh segments, CPU clock ramp-up).
    #[arg(long, default_value_t = 500)]
    warmup: usize,
    /// Gap between messages, microseconds.
    #[arg(long, default_value_t = 2000)]
    period_us: u64,
    /// Internal: run as the receiving process.
    #[arg(long, hide = true)]
    role: Option<String>,
    #[arg(long, hide = true)]
    endpoint: Option<String>,
}

fn main() {
    let args = Args::parse();
    let r = match args.role.as_deref() {
        None => parent(&args),
        Some("ice") => ice_receiver(&args),
        Some("uds") => uds_receiver(&args),
        Some(r) => Err(anyhow::anyhow!("unknown role {r}")),
    };
    if let Err(e) = r {
        eprintln!("transport-bench: error: {e:#}");
        std::process::exit(1);
    }
}

/// The payload: a fixed pseudo-random pattern whose first 8 bytes carry the message number.
fn pattern(bytes: usize) -> Vec<u8> {
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    (0..bytes)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

fn fill(buf: &mut [u8], pattern: &[u8], m: usize) {
    buf.copy_from_slice(pattern);
    buf[..8].copy_from_slice(&(m as u64).to_le_bytes());
}

/// Read every byte and compare with what was sent: the receiver really consumes the payload.
fn check(data: &[u8], pattern: &[u8]) -> Result<usize> {
    if data.len() != pattern.len() || data.len() < 8 {
        bail!(
            "payload of {} bytes, expected {}",
            data.len(),
            pattern.len()
        );
    }
    let m = u64::from_le_bytes(data[..8].try_into()?) as usize;
    if data[8..] != pattern[8..] {
        bail!("message {m}: payload differs from what was sent");
    }
    Ok(m)
}

#[derive(Clone, Copy)]
struct Stats {
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

fn stats_json(h: &Histogram<u64>) -> serde_json::Value {
    serde_json::json!({
        "p50_us": h.value_at_quantile(0.5) as f64 / 1e3,
        "p99_us": h.value_at_quantile(0.99) as f64 / 1e3,
        "max_us": h.max() as f64 / 1e3,
    })
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("constant histogram bounds are valid")
}

fn spawn_receiver(
    role: &str,
    endpoint: &str,
    bytes: usize,
    count: usize,
    warmup: usize,
) -> Result<std::process::Child> {
    Command::new(std::env::current_exe()?)
        .args(["--role", role, "--endpoint", endpoint])
        .args(["--bytes", &bytes.to_string(), "--count", &count.to_string()])
        .args(["--warmup", &warmup.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .context("spawning the receiver")
}

/// Wait for the receiver's "ready" line, then return a reader for its result line.
fn await_ready(child: &mut std::process::Child) -> Result<BufReader<std::process::ChildStdout>> {
    let out = child.stdout.take().context("receiver stdout")?;
    let mut r = BufReader::new(out);
    let mut line = String::new();
    r.read_line(&mut line)?;
    if line.trim() != "ready" {
        bail!("receiver did not start: {line:?}");
    }
    Ok(r)
}

fn result(
    mut r: BufReader<std::process::ChildStdout>,
    child: &mut std::process::Child,
) -> Result<(serde_json::Value, Stats)> {
    let mut line = String::new();
    r.read_line(&mut line)?;
    let status = child.wait()?;
    if !status.success() {
        bail!("receiver failed ({status})");
    }
    let v: serde_json::Value = serde_json::from_str(line.trim()).context("receiver result")?;
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let s = Stats {
        p50_us: f("p50_us"),
        p99_us: f("p99_us"),
        max_us: f("max_us"),
    };
    Ok((v, s))
}

fn pace(start: Instant, k: usize, period: Duration) {
    let due = start + period * k as u32;
    let now = Instant::now();
    if due > now {
        std::thread::sleep(due - now);
    }
}

fn ice_send(args: &Args, bytes: usize) -> Result<(serde_json::Value, Stats)> {
    let prefix = Prefix::new(&format!("tb{}", std::process::id()))?;
    let setup = calib_ipc::setup::node(&prefix, "transport-bench-send")?;
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let mut producer = SensorProducer::new(
        &opener,
        ProducerConfig {
            sensor_id: 0,
            max_image_bytes: bytes,
            max_scan_points: 1,
            scan_times: false,
        },
    )?;
    let mut child = spawn_receiver("ice", prefix.as_str(), bytes, args.count, args.warmup)?;
    let r = await_ready(&mut child)?;
    let t = Instant::now();
    while producer.subscribers().0 == 0 {
        if t.elapsed() > Duration::from_secs(10) {
            bail!("the receiver never subscribed");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let pat = pattern(bytes);
    let period = Duration::from_micros(args.period_us);
    let start = Instant::now();
    for m in 0..args.warmup + args.count {
        pace(start, m, period);
        producer.publish_image_with(bytes as u32, 1, PIXEL_GRAY8, 0, |buf| {
            fill(buf, &pat, m);
            Ok(())
        })?;
    }
    result(r, &mut child)
}

fn ice_receiver(args: &Args) -> Result<()> {
    let bytes = args.bytes[0];
    let prefix = Prefix::new(args.endpoint.as_deref().context("--endpoint")?)?;
    let setup = calib_ipc::setup::node(&prefix, "transport-bench-recv")?;
    let opener = Opener::new(&setup.node, &setup.config, &prefix);
    let subs = SensorListeners::new(&opener)?;
    let frames = FrameSubscribers::new(&subs)?;
    let ws = WaitSetBuilder::new()
        .create::<calib_ipc::Ipc>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let guard = ws
        .attach_notification(&subs.camera_events)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    println!("ready");
    std::io::stdout().flush()?;
    let pat = pattern(bytes);
    let mut h = histogram();
    let mut seen = 0usize;
    let mut failure: Option<anyhow::Error> = None;
    ws.wait_and_process(|id| {
        if id.has_event_from(&guard) {
            drain(&subs.camera_events);
            while let Ok(Some(s)) = frames.camera.receive() {
                let t = now_ns();
                let sent = s.user_header().publish_stamp_ns;
                let m = match check(s.payload(), &pat) {
                    Ok(m) => m,
                    Err(e) => {
                        failure = Some(e);
                        return CallbackProgression::Stop;
                    }
                };
                if m >= args.warmup {
                    h.saturating_record(t.saturating_sub(sent).max(1));
                }
                seen = m + 1;
            }
        }
        if seen >= args.warmup + args.count {
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    })
    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    if let Some(e) = failure {
        return Err(e);
    }
    let mut v = stats_json(&h);
    v["received"] = serde_json::json!(h.len());
    println!("{v}");
    Ok(())
}

fn uds_send(args: &Args, bytes: usize) -> Result<(serde_json::Value, Stats)> {
    let path = std::env::temp_dir().join(format!("transport-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener =
        UnixListener::bind(&path).with_context(|| format!("binding {}", path.display()))?;
    let mut child = spawn_receiver(
        "uds",
        &path.display().to_string(),
        bytes,
        args.count,
        args.warmup,
    )?;
    let r = await_ready(&mut child)?;
    let (mut sock, _) = listener.accept()?;
    let pat = pattern(bytes);
    let mut buf = vec![0u8; 8 + bytes];
    let period = Duration::from_micros(args.period_us);
    let start = Instant::now();
    for m in 0..args.warmup + args.count {
        pace(start, m, period);
        fill(&mut buf[8..], &pat, m);
        buf[..8].copy_from_slice(&now_ns().to_le_bytes());
        sock.write_all(&buf)?;
    }
    let out = result(r, &mut child);
    let _ = std::fs::remove_file(&path);
    out
}

fn uds_receiver(args: &Args) -> Result<()> {
    let bytes = args.bytes[0];
    let path = args.endpoint.as_deref().context("--endpoint")?;
    println!("ready");
    std::io::stdout().flush()?;
    let mut sock = UnixStream::connect(path).with_context(|| format!("connecting {path}"))?;
    let pat = pattern(bytes);
    let mut buf = vec![0u8; 8 + bytes];
    let mut h = histogram();
    for _ in 0..args.warmup + args.count {
        sock.read_exact(&mut buf)?;
        let t = now_ns();
        let sent = u64::from_le_bytes(buf[..8].try_into()?);
        let m = check(&buf[8..], &pat)?;
        if m >= args.warmup {
            h.saturating_record(t.saturating_sub(sent).max(1));
        }
    }
    let mut v = stats_json(&h);
    v["received"] = serde_json::json!(h.len());
    println!("{v}");
    Ok(())
}

fn parent(args: &Args) -> Result<()> {
    // iceoryx2 logs at warn and above; the bench's own output is the table.
    calib_ipc::setup::route_iceoryx2_logs();
    let _ = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .try_init();
    println!(
        "transport-bench: {} messages per size after {} warm-up, one every {} µs; two processes",
        args.count, args.warmup, args.period_us
    );
    println!(
        "{:>12} | {:>28} | {:>28} | p99 ratio",
        "payload B", "iceoryx2 p50 / p99 / max µs", "unix socket p50 / p99 / max µs"
    );
    let mut lines = Vec::new();
    for &bytes in &args.bytes {
        let (ice_v, ice) = ice_send(args, bytes)?;
        let (uds_v, uds) = uds_send(args, bytes)?;
        println!(
            "{bytes:>12} | {:>8.1} / {:>7.1} / {:>7.1} | {:>8.1} / {:>7.1} / {:>7.1} | {:.1}x",
            ice.p50_us,
            ice.p99_us,
            ice.max_us,
            uds.p50_us,
            uds.p99_us,
            uds.max_us,
            uds.p99_us / ice.p99_us
        );
        lines.push(serde_json::json!({
            "payload_bytes": bytes,
            "iceoryx2": ice_v,
            "unix_socket": uds_v,
        }));
    }
    for l in lines {
        println!("{l}");
    }
    Ok(())
}
