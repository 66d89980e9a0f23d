//! Sparser LiDARs from a dense one: keep every K-th ring of a scan stored in scan order.
//!
//! A spinning multi-beam file in scan order (KITTI's `.bin`: each ring one sweep of azimuth, the
//! rings one after the other) starts a new ring where the azimuth steps back by more than half a
//! turn against the sweep. Keeping every 2nd or 4th ring of the HDL-64E gives the 32- and 16-beam
//! geometry (ring spacing ×2, ×4) on the same scenes, so the estimator can be checked on sparser
//! LiDARs with the drive's calibration as the truth.

/// The indices of the points of every `keep`-th ring (rings 0, K, 2K, …), in scan order; `point(i)`
/// is the scan's point `i` of `n`. `keep` ≤ 1 keeps every point.
pub fn kept_ring_indices(n: usize, point: impl Fn(usize) -> [f32; 4], keep: usize) -> Vec<u32> {
    if keep <= 1 {
        return (0..n as u32).collect();
    }
    // The sweep's sense: the sign most small azimuth steps share (KITTI's files ascend).
    let az = |i: usize| {
        let p = point(i);
        p[1].atan2(p[0])
    };
    let votes: i64 = (1..n.min(4000))
        .map(|i| az(i) - az(i - 1))
        .filter(|d| d.abs() < 0.1)
        .map(|d| if d > 0.0 { 1 } else { -1 })
        .sum();
    let sense = if votes >= 0 { 1.0f32 } else { -1.0 };
    let mut ring = 0usize;
    let mut prev = f32::NAN;
    let mut kept = Vec::with_capacity(n / keep + 1);
    for i in 0..n {
        let a = az(i);
        if (a - prev) * sense < -std::f32::consts::PI {
            ring += 1;
        }
        if !a.is_nan() {
            prev = a;
        }
        if ring.is_multiple_of(keep) {
            kept.push(i as u32);
        }
    }
    kept
}

/// `scan` with only every `keep`-th ring left (see [`kept_ring_indices`]).
pub fn keep_rings(scan: &[[f32; 4]], keep: usize) -> Vec<[f32; 4]> {
    kept_ring_indices(scan.len(), |i| scan[i], keep)
        .into_iter()
        .map(|i| scan[i as usize])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `rings` sweeps of `per_ring` points, ascending azimuth, ring `r` at height `r`.
    fn scan(rings: usize, per_ring: usize) -> Vec<[f32; 4]> {
        let mut pts = Vec::new();
        for r in 0..rings {
            for k in 0..per_ring {
                let a = -std::f32::consts::PI
                    + (k as f32 + 0.5) * std::f32::consts::TAU / per_ring as f32;
                pts.push([10.0 * a.cos(), 10.0 * a.sin(), r as f32, 0.0]);
            }
        }
        pts
    }

    #[test]
    fn every_kth_ring_is_kept_whole() {
        let s = scan(64, 500);
        for keep in [1, 2, 4] {
            let kept = keep_rings(&s, keep);
            assert_eq!(kept.len(), 64 / keep * 500, "keep {keep}");
            let heights: std::collections::BTreeSet<i32> =
                kept.iter().map(|p| p[2] as i32).collect();
            let want: std::collections::BTreeSet<i32> = (0..64).step_by(keep).collect();
            assert_eq!(heights, want, "keep {keep}");
        }
    }

    #[test]
    fn a_descending_sweep_is_split_the_same() {
        let mut s = scan(8, 300);
        for ring in s.chunks_mut(300) {
            ring.reverse();
        }
        let heights: Vec<i32> = keep_rings(&s, 4).iter().map(|p| p[2] as i32).collect();
        assert!(heights.iter().all(|&h| h == 0 || h == 4));
        assert_eq!(heights.len(), 600);
    }
}
