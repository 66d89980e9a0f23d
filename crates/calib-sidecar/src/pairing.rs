//! Pairing camera frames with LiDAR scans by capture stamp, and the one-job inbox of the worker.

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
    /// Scans given up on: replaced by a newer scan before a camera frame matched.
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

    /// Forget the pending scan (its producer restarted); camera frames stay, the newest of them may
    /// belong to the restarted producer's first scan.
    pub fn clear_scan(&mut self) {
        if self.scan.take().is_some() {
            self.unpaired_scans += 1;
        }
    }
}

/// The worker's inbox: at most one pending job (drop-oldest), plus control flags.
pub struct Inbox<J, I> {
    state: Mutex<InboxState<J, I>>,
    cv: Condvar,
}

struct InboxState<J, I> {
    job: Option<J>,
    info: Option<I>,
    no_input: bool,
    stop: bool,
}

/// What the worker takes out.
pub enum Work<J, I> {
    Info(I),
    Job(J),
    NoInput,
    Stop,
    Idle,
}

impl<J, I> Default for Inbox<J, I> {
    fn default() -> Self {
        Inbox {
            state: Mutex::new(InboxState {
                job: None,
                info: None,
                no_input: false,
                stop: false,
            }),
            cv: Condvar::new(),
        }
    }
}

impl<J, I> Inbox<J, I> {
    fn with<R>(&self, f: impl FnOnce(&mut InboxState<J, I>) -> R) -> R {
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

    /// Queue a job; returns the job it displaced (dropped under pressure).
    pub fn put(&self, job: J) -> Option<J> {
        self.with(|s| s.job.replace(job))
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

    /// Wait up to `timeout` for work; camera info first, then stop, then the job.
    pub fn take(&self, timeout: Duration) -> Work<J, I> {
        let g = match self.state.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        let ready =
            |s: &mut InboxState<J, I>| s.stop || s.info.is_some() || s.job.is_some() || s.no_input;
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
        if let Some(j) = g.job.take() {
            return Work::Job(j);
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
    fn inbox_drops_oldest() {
        let inbox: Inbox<u32, ()> = Inbox::default();
        assert_eq!(inbox.put(1), None);
        assert_eq!(inbox.put(2), Some(1));
        assert!(matches!(inbox.take(Duration::ZERO), Work::Job(2)));
        assert!(matches!(inbox.take(Duration::from_millis(1)), Work::Idle));
        inbox.signal_no_input();
        assert!(matches!(inbox.take(Duration::ZERO), Work::NoInput));
        inbox.stop();
        assert!(matches!(inbox.take(Duration::ZERO), Work::Stop));
    }
}
