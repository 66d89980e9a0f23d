//! The angular grid of a cloud with neither a scan order nor beams to read rings from (a
//! non-repetitive solid-state pattern, a merge of several sensors): the range image's rows and
//! columns at the spacing the points themselves have, measured with a k-d tree of their directions.
//!
//! For each sampled point, among its nearest neighbours in direction, the nearest one that lies
//! mostly above or below it gives the row step, the nearest one mostly beside it the column step;
//! the medians are the grid. On a spinning sensor these are its beam spacing and azimuth step.

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Points queried: enough for a stable median, cheap next to the tree's construction.
const QUERIES: usize = 2048;
/// Neighbours looked at per query: enough to find one across and one along on a grid of about
/// square cells.
const NEIGHBOURS: usize = 8;

/// A cloud's angular grid: elevation step and azimuth step (radians), and the elevation span.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AngularGrid {
    pub row_step: f32,
    pub col_step: f32,
    pub min_elev: f32,
    pub max_elev: f32,
}

/// The grid of `pts` (points nearer than `near_m` are left out: their directions carry the
/// sensor's own offsets), or `None` for fewer than 100 such points.
pub fn measure(pts: &[[f32; 4]], near_m: f32) -> Option<AngularGrid> {
    let mut dirs: Vec<[f32; 3]> = Vec::with_capacity(pts.len());
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for p in pts {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if r.is_finite() && r >= near_m {
            let d = [p[0] / r, p[1] / r, p[2] / r];
            let e = d[2].asin();
            (lo, hi) = (lo.min(e), hi.max(e));
            dirs.push(d);
        }
    }
    if dirs.len() < 100 {
        return None;
    }
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&dirs).ok()?;
    let stride = (dirs.len() / QUERIES).max(1);
    let (mut across, mut along) = (Vec::with_capacity(QUERIES), Vec::with_capacity(QUERIES));
    let k = NonZero::new(NEIGHBOURS).expect("NEIGHBOURS > 0");
    for q in dirs.iter().step_by(stride) {
        let (eq, aq) = (q[2].asin(), q[1].atan2(q[0]));
        let mut got = (false, false);
        for n in tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
        {
            let d = &dirs[n.item as usize];
            let de = (d[2].asin() - eq).abs();
            let mut da = (d[1].atan2(d[0]) - aq).abs();
            if da > std::f32::consts::PI {
                da = std::f32::consts::TAU - da;
            }
            let da = da * eq.cos();
            if de == 0.0 && da == 0.0 {
                continue;
            }
            if de > da && !got.0 {
                across.push(de);
                got.0 = true;
            } else if da >= de && !got.1 {
                along.push(da / eq.cos().max(1e-3));
                got.1 = true;
            }
        }
    }
    let median = |v: &mut Vec<f32>| {
        if v.is_empty() {
            return None;
        }
        v.sort_unstable_by(f32::total_cmp);
        Some(v[v.len() / 2])
    };
    Some(AngularGrid {
        row_step: median(&mut across)?,
        col_step: median(&mut along)?,
        min_elev: lo,
        max_elev: hi,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid of directions 0.4° apart in elevation and 0.2° in azimuth, shuffled in order: the
    /// measured steps are those.
    #[test]
    fn measures_the_steps_of_a_grid() {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..600 {
                let (e, a) = (
                    (-10.0 + 0.4 * i as f32).to_radians(),
                    (0.2 * j as f32).to_radians(),
                );
                let r = 10.0 + (i * 7 + j * 3) as f32 % 5.0;
                pts.push([
                    r * e.cos() * a.cos(),
                    r * e.cos() * a.sin(),
                    r * e.sin(),
                    0.0,
                ]);
            }
        }
        pts.reverse();
        let g = measure(&pts, 2.0).unwrap();
        assert!((g.row_step.to_degrees() - 0.4).abs() < 0.02, "{g:?}");
        assert!((g.col_step.to_degrees() - 0.2).abs() < 0.01, "{g:?}");
        assert!((g.min_elev.to_degrees() + 10.0).abs() < 0.01);
    }
}
