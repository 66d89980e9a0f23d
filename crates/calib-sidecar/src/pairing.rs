//! Pairing camera frames with LiDAR scans by capture stamp, and the inbox of the worker.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// Anything with a capture stamp.
pub trait Stamped {
    fn stamp_ns(&self) -> u64;
}

/// What a pushed sample led to.
#[derive(Debug)]
pub enum Paired<C, S> {
    /// A camera frame and a scan within the tolerance.
    Pair(C, S),
    /// Waiting for a partner.
    Pending,
}

/// Keeps the newest camera frames and the newest unpaired scan; pairs the closest within `tol_ns`.
pub struct Pairer<C, S> {
    cameras: VecDeque<C>,
    scan: Option<S>,
    tol_ns: u64,
    max_cameras: usize,
    /// Scans given up on: replaced by a newer scan before a camera frame matched, or left waiting.
    pub unpaired_scans: u64,
}

impl<C: Stamped, S: Stamped> Pairer<C, S> {
    pub fn new(tol_ns: u64, max_cameras: usize) -> Self {
        Pairer {
            cameras: VecDeque::with_capacity(max_cameras + 1),
            scan: None,
            tol_ns,
            max_cameras: max_cameras.max(1),
            unpaired_scans: 0,
        }
    }

    fn close(&self, a: u64, b: u64) -> bool {
        a.abs_diff(b) <= self.tol_ns
    }

    /// Whether `c` and `s` were taken within the pairing tolerance (for a camera frame taken out
    /// of the pairer to be worked on).
    pub fn matches(&self, c: &C, s: &S) -> bool {
        self.close(c.stamp_ns(), s.stamp_ns())
    }

    pub fn push_camera(&mut self, c: C) -> Paired<C, S> {
        if let Some(s) = self.scan.take() {
            if self.close(c.stamp_ns(), s.stamp_ns()) {
                return Paired::Pair(c, s);
            }
            self.scan = Some(s);
        }
        if self.cameras.len() == self.max_cameras {
            self.cameras.pop_front();
        }
        self.cameras.push_back(c);
        Paired::Pending
    }

    pub fn push_scan(&mut self, s: S) -> Paired<C, S> {
        let t = s.stamp_ns();
        let best = self
            .cameras
            .iter()
            .enumerate()
            .filter(|(_, c)| self.close(c.stamp_ns(), t))
            .min_by_key(|(_, c)| c.stamp_ns().abs_diff(t))
            .map(|(i, _)| i);
        match best {
            Some(i) => {
                // Frames older than the match can only pair with older scans, which are gone.
                self.cameras.drain(..i);
                match self.cameras.pop_front() {
                    Some(c) => Paired::Pair(c, s),
                    None => Paired::Pending,
                }
            }
            None => {
                if self.scan.replace(s).is_some() {
                    self.unpaired_scans += 1;
                }
                Paired::Pending
            }
        }
    }

    /// The newest camera frame waiting for its scan.
    pub fn newest_camera(&self) -> Option<&C> {
        self.cameras.back()
    }

    /// The scan waiting for its camera frame.
    pub fn pending_scan(&self) -> Option<&S> {
        self.scan.as_ref()
    }

    /// Give up on the pending scan (counted as unpaired): at shutdown, or once a newer scan was
    /// paired (its camera frame is gone; left waiting it would pair with a replay's next loop).
    pub fn clear_scan(&mut self) {
        if self.scan.take().is_some() {
            self.unpaired_scans += 1;
        }
    }

    /// Take the newest camera frame out (to work on it; [`Pairer::push_camera`] puts it back).
    pub fn take_newest_camera(&mut self) -> Option<C> {
        self.cameras.pop_back()
    }
}

/// The worker's inbox: the newest camera frame and the newest scan (each drop-oldest: a scan
/// displaced before the worker took it is dropped under pressure), plus control flags. Camera
/// frames come apart from scans so the worker can start on a frame's image while its scan is still
/// being swept. One camera frame: the worker takes them as they come into its pairer, which keeps
/// one; with the one being processed and the one the main thread is receiving, the daemon borrows
/// at most 4 camera samples, what the camera service allows a subscriber (`calib_ipc::services`).
pub struct Inbox<C, S, I> {
    state: Mutex<InboxState<C, S, I>>,
    cv: Condvar,
}

struct InboxState<C, S, I> {
    camera: Option<C>,
    scan: Option<S>,
    info: Option<I>,
    no_input: bool,
    stop: bool,
}

/// What the worker takes out.
pub enum Work<C, S, I> {
    Info(I),
    Camera(C),
    Scan(S),
    NoInput,
    Stop,
    Idle,
}

impl<C, S, I> Default for Inbox<C, S, I> {
    fn default() -> Self {
        Inbox {
            state: Mutex::new(InboxState {
                camera: None,
                scan: None,
                info: None,
                no_input: false,
                stop: false,
            }),
            cv: Condvar::new(),
        }
    }
}

impl<C, S, I> Inbox<C, S, I> {
    fn with<R>(&self, f: impl FnOnce(&mut InboxState<C, S, I>) -> R) -> R {
        let mut g = match self.state.lock() {
            Ok(g) => g,
            // A panicked worker leaves the data consistent (plain fields); keep going.
            Err(p) => p.into_inner(),
        };
        let r = f(&mut g);
        drop(g);
        self.cv.notify_one();
        r
    }

    /// A look at what is queued, without waking the worker.
    fn peek<R>(&self, f: impl FnOnce(&InboxState<C, S, I>) -> R) -> R {
        match self.state.lock() {
            Ok(g) => f(&g),
            Err(p) => f(&p.into_inner()),
        }
    }

    /// Queue a camera frame; a queued one gives way.
    pub fn put_camera(&self, c: C) {
        self.with(|s| s.camera = Some(c));
    }

    /// Queue a scan; returns the scan it displaced (dropped under pressure).
    pub fn put_scan(&self, scan: S) -> Option<S> {
        self.with(|s| s.scan.replace(scan))
    }

    /// Whether a scan is waiting (the worker then pairs it before preparing an image ahead).
    pub fn has_scan(&self) -> bool {
        self.peek(|s| s.scan.is_some())
    }

    /// Whether a camera frame or a scan is waiting (the worker then takes it before anything that
    /// can wait).
    pub fn has_frame(&self) -> bool {
        self.peek(|s| s.camera.is_some() || s.scan.is_some())
    }

    pub fn put_info(&self, info: I) {
        self.with(|s| s.info = Some(info));
    }

    pub fn signal_no_input(&self) {
        self.with(|s| s.no_input = true);
    }

    pub fn stop(&self) {
        self.with(|s| s.stop = true);
    }

    /// Wait up to `timeout` for work; camera info first, then stop, a scan, a camera frame.
    pub fn take(&self, timeout: Duration) -> Work<C, S, I> {
        let g = match self.state.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        let ready = |s: &mut InboxState<C, S, I>| {
            s.stop || s.info.is_some() || s.scan.is_some() || s.camera.is_some() || s.no_input
        };
        let (mut g, _) = match self.cv.wait_timeout_while(g, timeout, |s| !ready(s)) {
            Ok(r) => r,
            Err(p) => p.into_inner(),
        };
        if let Some(i) = g.info.take() {
            return Work::Info(i);
        }
        if g.stop {
            return Work::Stop;
        }
        if let Some(s) = g.scan.take() {
            return Work::Scan(s);
        }
        if let Some(c) = g.camera.take() {
            return Work::Camera(c);
        }
        if std::mem::take(&mut g.no_input) {
            return Work::NoInput;
        }
        Work::Idle
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq)]
    struct T(u64);
    impl Stamped for T {
        fn stamp_ns(&self) -> u64 {
            self.0
        }
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn pairs_closest_within_tolerance() {
        let mut p: Pairer<T, T> = Pairer::new(50 * MS, 2);
        assert!(matches!(p.push_camera(T(100 * MS)), Paired::Pending));
        assert!(matches!(p.push_camera(T(200 * MS)), Paired::Pending));
        match p.push_scan(T(190 * MS)) {
            Paired::Pair(c, s) => assert_eq!((c.0, s.0), (200 * MS, 190 * MS)),
            other => panic!("expected a pair, got {other:?}"),
        }
        // The older camera was discarded with the match.
        assert!(matches!(p.push_scan(T(100 * MS)), Paired::Pending));
        // A scan first, then its camera.
        match p.push_camera(T(120 * MS)) {
            Paired::Pair(c, s) => assert_eq!((c.0, s.0), (120 * MS, 100 * MS)),
            other => panic!("expected a pair, got {other:?}"),
        }
        // Too far apart: nothing pairs, the replaced scan is counted.
        assert!(matches!(p.push_scan(T(1000 * MS)), Paired::Pending));
        assert!(matches!(p.push_scan(T(2000 * MS)), Paired::Pending));
        assert_eq!(p.unpaired_scans, 1);
    }

    #[test]
    fn a_scan_given_up_is_counted_and_pairs_with_nothing_later() {
        let mut p: Pairer<T, T> = Pairer::new(50 * MS, 1);
        // A scan whose camera frame never came, then a frame that pairs.
        assert!(matches!(p.push_scan(T(100 * MS)), Paired::Pending));
        assert!(matches!(p.push_camera(T(300 * MS)), Paired::Pending));
        assert!(matches!(p.push_scan(T(300 * MS)), Paired::Pair(..)));
        assert_eq!(p.pending_scan(), Some(&T(100 * MS)));
        p.clear_scan();
        assert_eq!((p.pending_scan(), p.unpaired_scans), (None, 1));
        // A replay's next loop brings a camera frame of the first scan's stamp: nothing to pair.
        assert!(matches!(p.push_camera(T(100 * MS)), Paired::Pending));
        assert_eq!(p.take_newest_camera(), Some(T(100 * MS)));
        assert_eq!(p.newest_camera(), None);
    }

    #[test]
    fn inbox_drops_oldest() {
        let inbox: Inbox<u32, u32, ()> = Inbox::default();
        assert_eq!(inbox.put_scan(1), None);
        assert_eq!(inbox.put_scan(2), Some(1));
        assert!(inbox.has_scan() && inbox.has_frame());
        for c in [10, 11] {
            inbox.put_camera(c);
        }
        // The scan first; then the newer camera, the older given way.
        assert!(matches!(inbox.take(Duration::ZERO), Work::Scan(2)));
        assert!(!inbox.has_scan() && inbox.has_frame());
        assert!(matches!(inbox.take(Duration::ZERO), Work::Camera(11)));
        assert!(!inbox.has_frame());
        assert!(matches!(inbox.take(Duration::from_millis(1)), Work::Idle));
        inbox.signal_no_input();
        assert!(matches!(inbox.take(Duration::ZERO), Work::NoInput));
        inbox.stop();
        assert!(matches!(inbox.take(Duration::ZERO), Work::Stop));
    }
}
