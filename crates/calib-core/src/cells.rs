//! The long-horizon evidence of a quantity the lines of one frame barely locate (the translation,
//! the LiDAR-to-image time offset): every new view is scored at each cell of a fixed set of
//! candidates, the scores of the last `rows` frames are kept, and a cell is proposed over the
//! published one by the paired margin of those frames.

use rayon::prelude::*;

/// Per-cell scores of the last `rows` frames, a ring, with their sums per cell.
pub struct CellHistory {
    cells: usize,
    /// `rows × cells` scores.
    history: Vec<f32>,
    sum: Vec<f64>,
    rows: usize,
    len: usize,
    head: usize,
}

impl CellHistory {
    pub fn new(cells: usize, rows: usize) -> Self {
        CellHistory {
            cells,
            history: vec![0.0; rows * cells],
            sum: vec![0.0; cells],
            rows,
            len: 0,
            head: 0,
        }
    }

    /// Forget every frame.
    pub fn restart(&mut self) {
        self.len = 0;
        self.head = 0;
        self.sum.iter_mut().for_each(|s| *s = 0.0);
    }

    /// Frames kept.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The summed score of each cell over the kept frames.
    pub fn sums(&self) -> &[f64] {
        &self.sum
    }

    /// A new frame, cell `i` scoring `score(i)` (in parallel over the cells); the oldest goes when
    /// `rows` are kept. Nothing is kept with `rows` 0.
    pub fn push(&mut self, score: impl Fn(usize) -> f32 + Sync) {
        if self.rows == 0 {
            return;
        }
        let g = self.cells;
        if self.len == self.rows {
            let old = &self.history[self.head * g..(self.head + 1) * g];
            for (s, &o) in self.sum.iter_mut().zip(old) {
                *s -= o as f64;
            }
        }
        let row = &mut self.history[self.head * g..(self.head + 1) * g];
        row.par_iter_mut()
            .enumerate()
            .for_each(|(i, s)| *s = score(i));
        for (s, &v) in self.sum.iter_mut().zip(row.iter()) {
            *s += v as f64;
        }
        self.head = (self.head + 1) % self.rows;
        self.len = (self.len + 1).min(self.rows);
    }

    /// The mean per-frame gain of cell `best` over cell `current` in its standard errors (the
    /// frames are the units); infinite when every frame gains alike.
    pub fn margin(&self, best: usize, current: usize) -> f64 {
        let g = self.cells;
        let n = self.len as f64;
        if self.len < 2 {
            return 0.0;
        }
        let (mut s1, mut s2) = (0.0, 0.0);
        for r in 0..self.len {
            let row = &self.history[r * g..(r + 1) * g];
            let d = (row[best] - row[current]) as f64;
            s1 += d;
            s2 += d * d;
        }
        let mean = s1 / n;
        let var = (s2 / n - mean * mean).max(0.0) * n / (n - 1.0);
        let se = (var / n).sqrt();
        match (se > 0.0, mean > 0.0) {
            (true, _) => mean / se,
            (false, true) => f64::INFINITY,
            (false, false) => 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ring_keeps_the_last_rows_and_their_paired_margin() {
        let mut h = CellHistory::new(2, 3);
        // Cell 1 beats cell 0 by 1, 2, 3, then by 10: the first frame leaves the ring.
        for (j, gain) in [1.0f32, 2.0, 3.0, 10.0].into_iter().enumerate() {
            h.push(|i| if i == 1 { j as f32 + gain } else { j as f32 });
        }
        assert_eq!(h.len(), 3);
        assert_eq!(
            h.sums(),
            &[1.0 + 2.0 + 3.0, 1.0 + 2.0 + 3.0 + 2.0 + 3.0 + 10.0]
        );
        // Gains 2, 3, 10: mean 5, sample deviation √19, standard error √(19/3).
        let want = 5.0 / (19.0f64 / 3.0).sqrt();
        assert!((h.margin(1, 0) - want).abs() < 1e-9, "{}", h.margin(1, 0));
        assert!(h.margin(0, 1) < 0.0);
        h.restart();
        assert!(h.is_empty() && h.sums().iter().all(|&s| s == 0.0));
    }
}
