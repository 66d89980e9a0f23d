//! Running the sidecar's binaries as real processes in tests: each test gets its own iceoryx2 prefix
//! and scratch folder, and every child is killed if the test fails half-way.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use crate::built;

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A prefix and a scratch folder unique to one test.
pub struct Scene {
    pub prefix: String,
    pub dir: PathBuf,
}

impl Scene {
    pub fn new(name: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::SeqCst);
        let prefix = format!("t{}x{n}", std::process::id());
        let dir = std::env::temp_dir().join(format!("calib-test-{name}-{prefix}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch folder");
        Scene { prefix, dir }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Start one of the sidecar's binaries with `--prefix` set; stderr goes to `<dir>/<name>.log`.
    pub fn spawn(&self, bin: &str, log: &str, args: &[&str]) -> Proc {
        self.spawn_from("calib-sidecar", bin, log, args, &[])
    }

    /// Start binary `bin` of `package` with `--prefix` set and the environment `env` added.
    pub fn spawn_from(
        &self,
        package: &str,
        bin: &str,
        log: &str,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> Proc {
        let exe = built(package, "bin", bin);
        let log_path = self.path(log);
        let child = Command::new(exe)
            .args(["--prefix", &self.prefix])
            .args(args)
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log_path).expect("log file"))
            .spawn()
            .unwrap_or_else(|e| panic!("starting {bin}: {e}"));
        Proc {
            child: Some(child),
            name: bin.to_string(),
            log: log_path,
        }
    }

    /// `calibrator-daemon` starting from `initial` (a JSON file or a KITTI drive), its state in
    /// `<dir>/daemon.state`, its latency report in `<dir>/latency.json`, stderr in `<dir>/<log>`.
    pub fn daemon(&self, log: &str, initial: &Path, extra: &[&str]) -> Proc {
        let state = self.path("daemon.state");
        let latency = self.path("latency.json");
        let mut args = vec![
            "--initial-extrinsic",
            initial.to_str().expect("utf-8 path"),
            "--state",
            state.to_str().expect("utf-8 path"),
            "--latency-report",
            latency.to_str().expect("utf-8 path"),
        ];
        args.extend_from_slice(extra);
        self.spawn("calibrator-daemon", log, &args)
    }

    /// `extrinsics-listen --jsonl <dir>/<name>.jsonl`, stderr in `<dir>/<name>.log`; the process and
    /// the path of its JSON lines.
    pub fn listener(&self, name: &str, extra: &[&str]) -> (Proc, PathBuf) {
        let jsonl = self.path(&format!("{name}.jsonl"));
        let mut args = vec!["--jsonl", jsonl.to_str().expect("utf-8 path")];
        args.extend_from_slice(extra);
        let p = self.spawn("extrinsics-listen", &format!("{name}.log"), &args);
        (p, jsonl)
    }
}

/// A running child; killed on drop.
pub struct Proc {
    child: Option<Child>,
    pub name: String,
    pub log: PathBuf,
}

impl Proc {
    pub fn pid(&self) -> i32 {
        self.child.as_ref().map_or(0, |c| c.id() as i32)
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Wait for exit up to `timeout`; the exit code (`None`: killed by a signal). Panics on timeout.
    pub fn wait(&mut self, timeout: Duration) -> Option<i32> {
        let t = Instant::now();
        let child = self.child.as_mut().expect("process still owned");
        loop {
            if let Some(s) = child.try_wait().expect("try_wait") {
                self.child = None;
                return s.code();
            }
            if t.elapsed() > timeout {
                panic!(
                    "{} did not exit within {timeout:?}; log:\n{}",
                    self.name,
                    self.log_text()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn signal(&self, sig: nix::sys::signal::Signal) {
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.pid()), sig).expect("kill");
    }

    /// Wait for the process to end on its own with code 0; its log is the failure message.
    pub fn succeeds(&mut self, timeout: Duration) {
        let code = self.wait(timeout);
        assert_eq!(
            code,
            Some(0),
            "{} exit; log:\n{}",
            self.name,
            self.log_text()
        );
    }

    /// SIGINT, then wait for a clean exit (code 0).
    pub fn interrupt(&mut self) {
        self.signal(nix::sys::signal::Signal::SIGINT);
        let code = self.wait(Duration::from_secs(20));
        assert_eq!(
            code,
            Some(0),
            "{} exit on SIGINT; log:\n{}",
            self.name,
            self.log_text()
        );
    }

    /// SIGKILL: a crash, no cleanup.
    pub fn crash(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill().expect("SIGKILL");
            let _ = c.wait();
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Poll `f` until it returns `Some`, up to `timeout`.
pub fn eventually<T>(timeout: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let t = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(t.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The JSON lines of an `extrinsics-listen --jsonl` file.
pub fn json_lines(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad JSON line {l:?}: {e}")))
        .collect()
}

/// `T_cam_lidar` of a JSON line or report frame.
pub fn matrix(v: &serde_json::Value) -> [f64; 16] {
    let a = v["T_cam_lidar"].as_array().expect("T_cam_lidar array");
    assert_eq!(a.len(), 16, "T_cam_lidar has 16 numbers");
    let mut m = [0.0; 16];
    for (i, x) in a.iter().enumerate() {
        m[i] = x.as_f64().expect("number");
    }
    m
}

/// Rotation (degrees, geodesic) and translation (metres) between two row-major transforms.
pub fn difference(a: &[f64; 16], b: &[f64; 16]) -> (f64, f64) {
    let pa = calib_core::geometry::pose_from_row_major(a).expect("rigid");
    let pb = calib_core::geometry::pose_from_row_major(b).expect("rigid");
    let e = calib_core::PoseError::between(&pa, &pb);
    (e.angle_deg, e.trans_norm_m())
}

/// Write `{"T_cam_lidar": [...]}` for a pose.
pub fn write_extrinsic(path: &Path, t: &calib_core::Pose) {
    let m = calib_core::geometry::pose_to_row_major(t);
    std::fs::write(
        path,
        serde_json::json!({ "T_cam_lidar": m.to_vec() }).to_string(),
    )
    .expect("write extrinsic");
}

/// A helper process (not one of ours) killed on drop.
pub struct KillOnDrop(pub Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
