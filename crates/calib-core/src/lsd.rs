//! Line segment detection after the LSD article (R. Grompone von Gioi, J. Jakubowicz, J.-M. Morel,
//! G. Randall, "LSD: a Line Segment Detector", IPOL 2012), for the per-frame hot path: every buffer is
//! sized in [`LineDetector::new`], so detection allocates nothing after the first frames.
//!
//! Same decisions as `lsdetect` 0.4.0 (which this replaced; `tests/lsd_matches_lsdetect.rs` compares
//! the two on KITTI and synthetic frames): Gaussian pre-blur and subsampling by truncation, 2×2
//! gradient, 1,024-bin pseudo-ordering, region growing on the running mean direction, rectangle
//! refinement and the NFA test with its five rectangle variants. What is faster: the vertical blur
//! is computed only at the sampled rows and columns, square roots replace `hypot`, and the NFA's
//! pixel count visits only the pixels of each row inside the rectangle instead of its whole
//! bounding box.

use std::f64::consts::PI;

/// Pre-blur sigma per unit of (inverse) scale, as in the article.
const SIGMA_PER_SCALE: f64 = 0.6;
/// Gradient angle tolerance τ.
const ANGLE_TOLERANCE_DEG: f64 = 22.5;
/// Grey levels are quantised to 1: gradients below `q / sin τ` (q = 2) carry no trustworthy angle.
const GRAY_QUANTIZATION: f64 = 2.0;
/// Region pixels per rectangle area below this: the region is refined.
const DENSITY_THRESHOLD: f64 = 0.7;
/// A rectangle is a line when −log10(NFA) exceeds this (ε = 1).
const LOG_EPSILON: f64 = 0.0;
/// Bins of the gradient pseudo-ordering.
const NORM_BINS: usize = 1024;
/// A pixel that is no seed, among the norm bins.
const NO_BIN: u16 = u16::MAX;

/// One detected segment, in input-image pixels (the 2×2 gradient's half-pixel offset included).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineSegment {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
    /// Width of the line-support rectangle.
    pub width: f32,
}

impl LineSegment {
    pub fn length(&self) -> f32 {
        ((self.x2 - self.x1).powi(2) + (self.y2 - self.y1).powi(2)).sqrt()
    }
}

/// Why [`LineDetector::detect`] refused an image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LsdError {
    /// The buffer does not hold `width × height` samples.
    SizeMismatch { expected: usize, got: usize },
    /// Larger than the detector was sized for in [`LineDetector::new`].
    TooLarge {
        width: usize,
        height: usize,
        max_width: usize,
        max_height: usize,
    },
}

impl std::fmt::Display for LsdError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LsdError::SizeMismatch { expected, got } => {
                write!(f, "image buffer holds {got} samples, expected {expected}")
            }
            LsdError::TooLarge {
                width,
                height,
                max_width,
                max_height,
            } => write!(
                f,
                "image {width}×{height} is larger than the detector's {max_width}×{max_height}"
            ),
        }
    }
}

impl std::error::Error for LsdError {}

/// Gradient norm and unit level-line direction of one pixel, packed: the region growing reads all
/// three together.
#[derive(Clone, Copy, Default)]
struct Grad {
    norm: f32,
    ux: f32,
    uy: f32,
}

/// A region pixel: its index in the padded field and its working-scale coordinates.
#[derive(Clone, Copy)]
struct Member {
    i: u32,
    x: u16,
    y: u16,
}

impl Member {
    fn xy(&self) -> (f64, f64) {
        (self.x as f64, self.y as f64)
    }
}

/// A line-support region summarised as a rectangle (working-scale pixels).
#[derive(Clone, Copy)]
struct Rect {
    x1: f64,
    y1: f64,
    x2: f64,
    y2: f64,
    width: f64,
    /// Unit direction.
    dx: f64,
    dy: f64,
    /// Angle tolerance (radians) and the matching probability `prec / π`.
    prec: f64,
    p: f64,
}

/// The detector with its working memory.
pub struct LineDetector {
    scale: f64,
    max_width: usize,
    max_height: usize,
    kernel: Vec<f32>,
    radius: usize,
    /// Source column of every working-scale column.
    cols: Vec<usize>,
    /// Horizontally blurred input at the sampled columns (all input rows).
    hblur: Vec<f32>,
    /// One input row blurred at every column whose taps lie inside it.
    row_blur: Vec<f32>,
    small: Vec<f32>,
    /// Gradient field and used flags with a one-pixel border of used pixels, so that region growing
    /// visits neighbours by fixed offsets without bounds checks.
    field: Vec<Grad>,
    used: Vec<bool>,
    bin_next: Vec<u32>,
    /// Each pixel's norm bin ([`NO_BIN`]: not a seed).
    bins: Vec<u16>,
    /// Seeds, as members.
    order: Vec<Member>,
    region: Vec<Member>,
    segments: Vec<LineSegment>,
}

impl LineDetector {
    /// A detector for images up to `max_width × max_height`, working at `scale` (≤ 1; the article's
    /// default is 0.8).
    pub fn new(max_width: usize, max_height: usize, scale: f64) -> Self {
        let scale = scale.clamp(0.05, 1.0);
        let (kernel, radius) = if scale < 1.0 {
            let sigma = SIGMA_PER_SCALE / scale;
            // Half-width where the Gaussian falls below 1/1000 of its peak.
            let radius = (sigma * (2.0 * 1000f64.ln()).sqrt()).ceil() as usize;
            let raw: Vec<f64> = (0..=2 * radius)
                .map(|i| (-0.5 * ((i as f64 - radius as f64) / sigma).powi(2)).exp())
                .collect();
            let total: f64 = raw.iter().sum();
            (raw.iter().map(|k| (k / total) as f32).collect(), radius)
        } else {
            (vec![1.0], 0)
        };
        let (sw, sh) = working_size(max_width, max_height, scale);
        let cells = sw * sh;
        let padded = (sw + 2) * (sh + 2);
        LineDetector {
            scale,
            max_width,
            max_height,
            kernel,
            radius,
            cols: vec![0; sw],
            hblur: vec![0.0; sw * max_height],
            row_blur: vec![0.0; max_width],
            small: vec![0.0; cells],
            field: vec![Grad::default(); padded],
            used: vec![true; padded],
            bin_next: vec![0; NORM_BINS],
            bins: vec![NO_BIN; padded],
            order: Vec::with_capacity(cells),
            region: Vec::with_capacity(cells),
            segments: Vec::with_capacity(4096),
        }
    }

    /// The segments of a grayscale image (`width × height`, row-major, no padding).
    pub fn detect(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
    ) -> Result<&[LineSegment], LsdError> {
        self.detect_band(image, width, height, height)
    }

    /// [`LineDetector::detect`] on a band of rows of a taller image (`image_height` rows): its
    /// regions stop at the band's edges, and its NFA counts the tests of the whole image, so that a
    /// band's segments pass the threshold the image's would.
    pub fn detect_band(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
        image_height: usize,
    ) -> Result<&[LineSegment], LsdError> {
        if image.len() != width * height {
            return Err(LsdError::SizeMismatch {
                expected: width * height,
                got: image.len(),
            });
        }
        if width > self.max_width || height > self.max_height {
            return Err(LsdError::TooLarge {
                width,
                height,
                max_width: self.max_width,
                max_height: self.max_height,
            });
        }
        self.segments.clear();
        if width < 3 || height < 3 {
            return Ok(&self.segments);
        }
        let (w, h) = self.downscale(image, width, height);
        if w < 3 || h < 3 {
            return Ok(&self.segments);
        }
        let rho = (GRAY_QUANTIZATION / ANGLE_TOLERANCE_DEG.to_radians().sin()) as f32;
        self.gradient(w, h, rho);
        self.pseudo_order(w, h, rho);

        let prec = ANGLE_TOLERANCE_DEG.to_radians();
        let p = ANGLE_TOLERANCE_DEG / 180.0;
        let tested_h = working_size(width, image_height.max(height), self.scale).1;
        let log_nt = 2.5 * ((w as f64).log10() + (tested_h as f64).log10()) + 11f64.log10();
        let min_region = (-log_nt / p.log10()).ceil() as usize;
        let back = 1.0 / self.scale;
        let LineDetector {
            field,
            used,
            order,
            region,
            segments,
            ..
        } = self;
        let g = Grid {
            field: &field[..(w + 2) * (h + 2)],
            pw: w + 2,
            w,
            h,
        };
        for &seed in order.iter() {
            if used[seed.i as usize] {
                continue;
            }
            let mut angle = grow_region(seed, prec, &g, used, region);
            if region.len() < min_region {
                continue;
            }
            let mut rect = region_to_rect(region, &g, angle, prec, p);
            if !refine(region, &mut angle, prec, &mut rect, used, &g, min_region) {
                continue;
            }
            if improve_rect(&mut rect, &g, rho, log_nt) <= LOG_EPSILON {
                continue;
            }
            // The 2×2 gradient sits half a pixel to the lower right of its anchor.
            segments.push(LineSegment {
                x1: ((rect.x1 + 0.5) * back) as f32,
                y1: ((rect.y1 + 0.5) * back) as f32,
                x2: ((rect.x2 + 0.5) * back) as f32,
                y2: ((rect.y2 + 0.5) * back) as f32,
                width: (rect.width * back) as f32,
            });
        }
        Ok(&self.segments)
    }

    /// Blur and subsample by truncation (working pixel `x` reads input pixel `floor(x / scale)`) into
    /// `small`; the vertical blur is evaluated only where it is sampled. Returns the working size.
    fn downscale(&mut self, image: &[u8], width: usize, height: usize) -> (usize, usize) {
        let (sw, sh) = working_size(width, height, self.scale);
        let r = self.radius;
        if r == 0 {
            for (o, &v) in self.small[..sw * sh].iter_mut().zip(image) {
                *o = v as f32;
            }
            return (sw, sh);
        }
        for (x, c) in self.cols[..sw].iter_mut().enumerate() {
            *c = ((x as f64 / self.scale) as usize).min(width - 1);
        }
        let kernel = &self.kernel;
        // Columns whose taps all lie inside the row: the sampled columns grow with x, so they are
        // a contiguous run `lo..hi`, and the border columns before and after it clamp their taps.
        let cols = &self.cols[..sw];
        let lo = cols.partition_point(|&sx| sx < r);
        let hi = cols.partition_point(|&sx| sx + r < width).max(lo);
        let clamped = |row: &[u8], sx: usize| -> f32 {
            kernel
                .iter()
                .enumerate()
                .map(|(i, &k)| {
                    let c = (sx + i).saturating_sub(r).min(width - 1);
                    row[c] as f32 * k
                })
                .sum()
        };
        // Every inner input column of a row, tap by tap: each column's sum is still added in tap
        // order (the same sums bit for bit; `sum` starts from −0.0, which adding the first
        // product leaves exactly that product), but over contiguous columns the compiler issues 8
        // at a time, where the sampled columns' sums, column by column, waited on every addition.
        // A fifth of the input columns is not sampled at scale 0.8 and is blurred anyway;
        // `detect_band`'s own samples in `perf` still fell by a fifth.
        let full = &mut self.row_blur[..width];
        for y in 0..height {
            let row = &image[y * width..(y + 1) * width];
            let out = &mut self.hblur[y * sw..(y + 1) * sw];
            for x in (0..lo).chain(hi..sw) {
                out[x] = clamped(row, cols[x]);
            }
            if lo == hi {
                continue;
            }
            let n = width - 2 * r;
            let inner = &mut full[r..width - r];
            for (o, &v) in inner.iter_mut().zip(&row[..n]) {
                *o = v as f32 * kernel[0];
            }
            for (i, &k) in kernel.iter().enumerate().skip(1) {
                for (o, &v) in inner.iter_mut().zip(&row[i..i + n]) {
                    *o += v as f32 * k;
                }
            }
            for (o, &sx) in out[lo..hi].iter_mut().zip(&cols[lo..hi]) {
                *o = full[sx];
            }
        }
        for yi in 0..sh {
            let sy = ((yi as f64 / self.scale) as usize).min(height - 1);
            let out = &mut self.small[yi * sw..(yi + 1) * sw];
            out.fill(0.0);
            for (i, &k) in kernel.iter().enumerate() {
                let src_y = (sy + i).saturating_sub(r).min(height - 1);
                let src = &self.hblur[src_y * sw..(src_y + 1) * sw];
                for (o, &v) in out.iter_mut().zip(src) {
                    *o += k * v;
                }
            }
        }
        (sw, sh)
    }

    /// 2×2 gradient norm and unit level-line direction; pixels at or below `rho` (and the last row and
    /// column, which have no gradient) start as used.
    fn gradient(&mut self, w: usize, h: usize, rho: f32) {
        let (small, field, used) = (&self.small, &mut self.field, &mut self.used);
        let pw = w + 2;
        field[..pw * (h + 2)].fill(Grad::default());
        used[..pw * (h + 2)].fill(true);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let o = (y + 1) * pw + x + 1;
                let g = if x + 1 < w && y + 1 < h {
                    let (a, b) = (small[i], small[i + 1]);
                    let (c, d) = (small[i + w], small[i + w + 1]);
                    let gx = (b + d - a - c) * 0.5;
                    let gy = (c + d - a - b) * 0.5;
                    let norm = (gx * gx + gy * gy).sqrt();
                    if norm > 0.0 {
                        Grad {
                            norm,
                            ux: -gy / norm,
                            uy: gx / norm,
                        }
                    } else {
                        Grad::default()
                    }
                } else {
                    Grad::default()
                };
                field[o] = g;
                used[o] = g.norm <= rho;
            }
        }
    }

    /// Seeds: the pixels above `rho`, strongest bin first, scan order within a bin (counting sort).
    fn pseudo_order(&mut self, w: usize, h: usize, rho: f32) {
        let pw = w + 2;
        let field = &self.field[..pw * (h + 2)];
        let max = field.iter().map(|g| g.norm).fold(0.0f32, f32::max);
        self.order.clear();
        if max <= rho {
            return;
        }
        // Through i32: one conversion instruction where `as usize` is a branchy sequence (the
        // value lies in [0, 1023], where the two agree).
        let bin_of =
            |n: f32| (((n / max) * (NORM_BINS as f32 - 1.0)) as i32 as usize).min(NORM_BINS - 1);
        // Every pixel's bin first, in a loop of its own that the compiler issues 8 pixels at a
        // time (the division included); then the counts, and the seeds from the same bins (it was
        // one division per pixel for the counts and another for the seeds, one at a time).
        let bins = &mut self.bins[..field.len()];
        for (b, g) in bins.iter_mut().zip(field) {
            *b = if g.norm > rho {
                bin_of(g.norm) as u16
            } else {
                NO_BIN
            };
        }
        let next = &mut self.bin_next;
        next.fill(0);
        let mut strong = 0;
        for &b in bins.iter().filter(|&&b| b != NO_BIN) {
            next[b as usize] += 1;
            strong += 1;
        }
        // Running start positions, highest bin first.
        let mut at = 0u32;
        for b in (0..NORM_BINS).rev() {
            let n = next[b];
            next[b] = at;
            at += n;
        }
        self.order.resize(strong, Member { i: 0, x: 0, y: 0 });
        for y in 0..h {
            for x in 0..w {
                let i = (y + 1) * pw + x + 1;
                let b = bins[i] as usize;
                if b != NO_BIN as usize {
                    self.order[next[b] as usize] = Member {
                        i: i as u32,
                        x: x as u16,
                        y: y as u16,
                    };
                    next[b] += 1;
                }
            }
        }
    }
}

fn working_size(width: usize, height: usize, scale: f64) -> (usize, usize) {
    if scale >= 1.0 {
        (width, height)
    } else {
        (
            ((width as f64 * scale).floor() as usize).max(2),
            ((height as f64 * scale).floor() as usize).max(2),
        )
    }
}

/// The gradient field of one image at working scale, padded by one pixel on every side.
struct Grid<'a> {
    field: &'a [Grad],
    /// Padded row length, `w + 2`.
    pw: usize,
    w: usize,
    h: usize,
}

impl Grid<'_> {
    fn at(&self, m: &Member) -> Grad {
        self.field[m.i as usize]
    }
    fn angle(&self, m: &Member) -> f64 {
        let g = self.at(m);
        (g.uy as f64).atan2(g.ux as f64)
    }
}

/// Signed angle difference wrapped to (−π, π].
fn signed_angle_diff(a: f64, b: f64) -> f64 {
    let mut d = a - b;
    while d <= -PI {
        d += 2.0 * PI;
    }
    while d > PI {
        d -= 2.0 * PI;
    }
    d
}

/// Grow a region from `seed` over 8-neighbours whose level-line direction is within `prec` of the
/// region's running mean direction. Returns the region's angle.
fn grow_region(
    seed: Member,
    prec: f64,
    g: &Grid<'_>,
    used: &mut [bool],
    region: &mut Vec<Member>,
) -> f64 {
    let pw = g.pw as isize;
    // (index offset, dx, dy) of the 8 neighbours, in scan order.
    let neighbours: [(isize, i32, i32); 8] = [
        (-pw - 1, -1, -1),
        (-pw, 0, -1),
        (-pw + 1, 1, -1),
        (-1, -1, 0),
        (1, 1, 0),
        (pw - 1, -1, 1),
        (pw, 0, 1),
        (pw + 1, 1, 1),
    ];
    region.clear();
    region.push(seed);
    used[seed.i as usize] = true;
    let cos_prec = prec.cos();
    let s = g.at(&seed);
    let (mut sx, mut sy) = (s.ux as f64, s.uy as f64);
    let mut bar = cos_prec * (sx * sx + sy * sy).sqrt();
    let mut k = 0;
    while k < region.len() {
        let m = region[k];
        for &(off, dx, dy) in &neighbours {
            // The border is used, so a neighbour index never leaves the padded field.
            let n = (m.i as isize + off) as usize;
            if used[n] {
                continue;
            }
            let q = g.field[n];
            if q.ux as f64 * sx + q.uy as f64 * sy < bar {
                continue;
            }
            used[n] = true;
            region.push(Member {
                i: n as u32,
                x: (m.x as i32 + dx) as u16,
                y: (m.y as i32 + dy) as u16,
            });
            sx += q.ux as f64;
            sy += q.uy as f64;
            bar = cos_prec * (sx * sx + sy * sy).sqrt();
        }
        k += 1;
    }
    sy.atan2(sx)
}

/// The rectangle of a region: gradient-weighted centre, principal axis of the weighted second
/// moments (oriented like the region's level lines), extents along and across it.
fn region_to_rect(region: &[Member], g: &Grid<'_>, angle: f64, prec: f64, p: f64) -> Rect {
    let (mut cx, mut cy, mut total) = (0.0, 0.0, 0.0);
    for &r in region {
        let wgt = g.at(&r).norm as f64;
        let (x, y) = r.xy();
        cx += x * wgt;
        cy += y * wgt;
        total += wgt;
    }
    cx /= total;
    cy /= total;
    let (mut ixx, mut iyy, mut ixy) = (0.0, 0.0, 0.0);
    for &r in region {
        let wgt = g.at(&r).norm as f64;
        let (x, y) = r.xy();
        let (rx, ry) = (x - cx, y - cy);
        ixx += wgt * ry * ry;
        iyy += wgt * rx * rx;
        ixy -= wgt * rx * ry;
    }
    let smallest = 0.5 * (ixx + iyy - ((ixx - iyy).powi(2) + 4.0 * ixy * ixy).sqrt());
    let mut theta = if (ixx - smallest).abs() > (iyy - smallest).abs() {
        (smallest - ixx).atan2(ixy)
    } else {
        ixy.atan2(smallest - iyy)
    };
    if signed_angle_diff(theta, angle).abs() > prec {
        theta += PI;
    }
    let (dx, dy) = (theta.cos(), theta.sin());
    let (mut l_min, mut l_max, mut w_min, mut w_max) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for &r in region {
        let (x, y) = r.xy();
        let (rx, ry) = (x - cx, y - cy);
        let l = rx * dx + ry * dy;
        let wd = -rx * dy + ry * dx;
        l_min = l_min.min(l);
        l_max = l_max.max(l);
        w_min = w_min.min(wd);
        w_max = w_max.max(wd);
    }
    Rect {
        x1: cx + l_min * dx,
        y1: cy + l_min * dy,
        x2: cx + l_max * dx,
        y2: cy + l_max * dy,
        width: (w_max - w_min).max(1.0),
        dx,
        dy,
        prec,
        p,
    }
}

fn rect_density(region: &[Member], rect: &Rect) -> f64 {
    let len = ((rect.x2 - rect.x1).powi(2) + (rect.y2 - rect.y1).powi(2)).sqrt();
    region.len() as f64 / (len * rect.width).max(1.0)
}

/// A too-sparse region (a curve, or two lines merged) is regrown from its seed with a tolerance
/// estimated from the directions near the seed, then shrunk around the seed until it is dense.
fn refine(
    region: &mut Vec<Member>,
    angle: &mut f64,
    prec: f64,
    rect: &mut Rect,
    used: &mut [bool],
    g: &Grid<'_>,
    min_size: usize,
) -> bool {
    if rect_density(region, rect) >= DENSITY_THRESHOLD {
        return true;
    }
    let seed = region[0];
    let (sx, sy) = seed.xy();
    let seed_angle = g.angle(&seed);
    let (mut sum, mut squares, mut n) = (0.0, 0.0, 0.0);
    for &r in region.iter() {
        let (x, y) = r.xy();
        if ((x - sx).powi(2) + (y - sy).powi(2)).sqrt() < rect.width {
            let d = signed_angle_diff(g.angle(&r), seed_angle);
            sum += d;
            squares += d * d;
            n += 1.0;
        }
    }
    let mean = sum / n;
    let tau = 2.0 * (squares / n - mean * mean).max(0.0).sqrt();
    for r in region.iter() {
        used[r.i as usize] = false;
    }
    *angle = grow_region(seed, tau, g, used, region);
    if region.len() < min_size {
        return false;
    }
    *rect = region_to_rect(region, g, *angle, prec, rect.p);
    if rect_density(region, rect) >= DENSITY_THRESHOLD {
        return true;
    }
    let dist = |x: f64, y: f64| ((x - sx).powi(2) + (y - sy).powi(2)).sqrt();
    let mut radius = dist(rect.x1, rect.y1).max(dist(rect.x2, rect.y2));
    loop {
        if rect_density(region, rect) >= DENSITY_THRESHOLD {
            return true;
        }
        radius *= 0.75;
        let mut i = 0;
        while i < region.len() {
            let (x, y) = region[i].xy();
            if dist(x, y) > radius {
                used[region[i].i as usize] = false;
                region.swap_remove(i);
            } else {
                i += 1;
            }
        }
        if region.len() < min_size {
            return false;
        }
        *rect = region_to_rect(region, g, *angle, prec, rect.p);
    }
}

/// Pixels inside a rectangle, and how many of them are aligned with it (gradient above `rho`,
/// level-line direction within the rectangle's tolerance). Row by row, only the span of each row
/// that lies inside.
fn rect_counts(rect: &Rect, g: &Grid<'_>, rho: f32) -> (usize, usize) {
    let (w, h) = (g.w, g.h);
    let cx = 0.5 * (rect.x1 + rect.x2);
    let cy = 0.5 * (rect.y1 + rect.y2);
    let half_l = 0.5 * ((rect.x2 - rect.x1).powi(2) + (rect.y2 - rect.y1).powi(2)).sqrt();
    let half_w = 0.5 * rect.width;
    let reach_x = half_l * rect.dx.abs() + half_w * rect.dy.abs();
    let reach_y = half_l * rect.dy.abs() + half_w * rect.dx.abs();
    let x_lo = (cx - reach_x).floor().max(0.0) as usize;
    let y_lo = (cy - reach_y).floor().max(0.0) as usize;
    let x_hi = ((cx + reach_x).ceil().max(0.0) as usize).min(w - 1);
    let y_hi = ((cy + reach_y).ceil().max(0.0) as usize).min(h - 1);
    let cos_prec = rect.prec.cos() as f32;
    let (dxf, dyf) = (rect.dx as f32, rect.dy as f32);
    // `a·rx + b ∈ [−half, half]` narrows the span of `rx`.
    let narrow = |lo: &mut f64, hi: &mut f64, a: f64, b: f64, half: f64| {
        if a.abs() < 1e-12 {
            if b.abs() > half {
                *hi = f64::NEG_INFINITY;
            }
        } else {
            let (r1, r2) = ((-half - b) / a, (half - b) / a);
            *lo = lo.max(r1.min(r2));
            *hi = hi.min(r1.max(r2));
        }
    };
    let (mut total, mut aligned) = (0, 0);
    for y in y_lo..=y_hi {
        let ry = y as f64 - cy;
        let (mut lo, mut hi) = (x_lo as f64 - cx, x_hi as f64 - cx);
        narrow(&mut lo, &mut hi, rect.dx, ry * rect.dy, half_l);
        narrow(&mut lo, &mut hi, -rect.dy, ry * rect.dx, half_w);
        if hi < lo {
            continue;
        }
        let xa = (cx + lo).ceil().max(x_lo as f64) as usize;
        let xb = ((cx + hi).floor() as usize).min(x_hi);
        if xb < xa {
            continue;
        }
        total += xb - xa + 1;
        let row = (y + 1) * g.pw + 1;
        aligned += g.field[row + xa..=row + xb]
            .iter()
            .filter(|q| q.norm > rho && q.ux * dxf + q.uy * dyf >= cos_prec)
            .count();
    }
    (total, aligned)
}

fn rect_log_nfa(rect: &Rect, g: &Grid<'_>, rho: f32, log_nt: f64) -> f64 {
    let (n, k) = rect_counts(rect, g, rho);
    log_nfa(n, k, rect.p, log_nt)
}

/// A rectangle that fails the NFA test gets its last chances: finer tolerances, slimmer widths, each
/// side trimmed, finer tolerances again. Returns the best −log10(NFA) and leaves `rect` at it.
fn improve_rect(rect: &mut Rect, g: &Grid<'_>, rho: f32, log_nt: f64) -> f64 {
    let mut best = rect_log_nfa(rect, g, rho, log_nt);
    if best > LOG_EPSILON {
        return best;
    }
    const DELTA: f64 = 0.5;
    let try_variant = |c: Rect, best: &mut f64, rect: &mut Rect| {
        let v = rect_log_nfa(&c, g, rho, log_nt);
        if v > *best {
            *best = v;
            *rect = c;
        }
    };
    let finer = |r: &mut Rect| {
        r.p /= 2.0;
        r.prec = r.p * PI;
    };
    let mut c = *rect;
    for _ in 0..5 {
        finer(&mut c);
        try_variant(c, &mut best, rect);
    }
    if best > LOG_EPSILON {
        return best;
    }
    let mut c = *rect;
    for _ in 0..5 {
        if c.width - DELTA < 0.5 {
            break;
        }
        c.width -= DELTA;
        try_variant(c, &mut best, rect);
    }
    if best > LOG_EPSILON {
        return best;
    }
    for side in [1.0, -1.0] {
        let mut c = *rect;
        for _ in 0..5 {
            if c.width - DELTA < 0.5 {
                break;
            }
            let (ox, oy) = (side * -c.dy * DELTA / 2.0, side * c.dx * DELTA / 2.0);
            c.x1 += ox;
            c.y1 += oy;
            c.x2 += ox;
            c.y2 += oy;
            c.width -= DELTA;
            try_variant(c, &mut best, rect);
        }
        if best > LOG_EPSILON {
            return best;
        }
    }
    let mut c = *rect;
    for _ in 0..5 {
        finer(&mut c);
        try_variant(c, &mut best, rect);
    }
    best
}

/// −log10(NFA) of `k` aligned pixels among `n`, each aligned with probability `p`, over `10^log_nt`
/// tests: the binomial tail, summed until the remainder is below a tenth of the result.
fn log_nfa(n: usize, k: usize, p: f64, log_nt: f64) -> f64 {
    if n == 0 || k == 0 {
        return -log_nt;
    }
    if n == k {
        return -log_nt - n as f64 * p.log10();
    }
    let (nf, kf) = (n as f64, k as f64);
    let odds = p / (1.0 - p);
    let log_first = ln_gamma(nf + 1.0) - ln_gamma(kf + 1.0) - ln_gamma(nf - kf + 1.0)
        + kf * p.ln()
        + (nf - kf) * (1.0 - p).ln();
    let mut term = log_first.exp();
    if term == 0.0 {
        // Underflow: the first term alone bounds the tail.
        return if kf > nf * p {
            -log_first / std::f64::consts::LN_10 - log_nt
        } else {
            -log_nt
        };
    }
    let mut tail = term;
    for i in k + 1..=n {
        let ratio = (nf - i as f64 + 1.0) / i as f64;
        let mult = ratio * odds;
        term *= mult;
        tail += term;
        if ratio < 1.0 {
            // The rest of the tail is below a geometric series of ratio `mult`.
            let rest = term * ((1.0 - mult.powi((n - i + 1) as i32)) / (1.0 - mult) - 1.0);
            if rest < 0.1 * (-tail.log10() - log_nt).abs() * tail {
                break;
            }
        }
    }
    -tail.log10() - log_nt
}

/// ln Γ(x): Windschitl's approximation above 15, Lanczos' below (the article's choice).
fn ln_gamma(x: f64) -> f64 {
    if x > 15.0 {
        return 0.918_938_533_204_673 + (x - 0.5) * x.ln() - x
            + 0.5 * x * (x * (1.0 / x).sinh() + 1.0 / (810.0 * x.powi(6))).ln();
    }
    const Q: [f64; 7] = [
        75_122.633_153,
        80_916.627_895_2,
        36_308.295_147_7,
        8_687.245_297_05,
        1_168.926_494_79,
        83.867_604_342_4,
        2.506_628_275_11,
    ];
    let (mut num, mut den) = (0.0, 1.0);
    for (n, q) in Q.iter().enumerate() {
        num += q * x.powi(n as i32);
        den *= x + n as f64;
    }
    (x + 0.5) * (x + 5.5).ln() - (x + 5.5) + (num / den).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rectangle_image(w: usize, h: usize) -> Vec<u8> {
        let mut img = vec![40u8; w * h];
        for y in 40..120 {
            for x in 60..180 {
                img[y * w + x] = 210;
            }
        }
        img
    }

    #[test]
    fn the_blur_equals_each_sampled_columns_sum_in_tap_order() {
        let mut s = 5u32;
        let mut next = || {
            s = s.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (s >> 16) as u8
        };
        // Widths below, at and past the kernel's span (7 taps at scale 0.8), and a typical one.
        for (w, h) in [(3, 3), (6, 4), (7, 5), (8, 5), (61, 9), (1242, 4)] {
            let img: Vec<u8> = (0..w * h).map(|_| next()).collect();
            let mut d = LineDetector::new(w, h, 0.8);
            let (sw, sh) = d.downscale(&img, w, h);
            let r = d.radius;
            // The blur as one sum per sampled pixel, tap by tap, taps clamped to the image.
            let at = |x: usize, y: usize| img[y.min(h - 1) * w + x.min(w - 1)] as f32;
            for yi in 0..sh {
                let sy = ((yi as f64 / 0.8) as usize).min(h - 1);
                for xi in 0..sw {
                    let sx = ((xi as f64 / 0.8) as usize).min(w - 1);
                    let hb = |y: usize| -> f32 {
                        d.kernel
                            .iter()
                            .enumerate()
                            .map(|(i, &k)| at((sx + i).saturating_sub(r), y) * k)
                            .sum()
                    };
                    let mut want = 0.0f32;
                    for (i, &k) in d.kernel.iter().enumerate() {
                        want += k * hb((sy + i).saturating_sub(r));
                    }
                    let got = d.small[yi * sw + xi];
                    assert_eq!(got.to_bits(), want.to_bits(), "{w}x{h} at ({xi}, {yi})");
                }
            }
        }
    }

    #[test]
    fn a_bright_rectangle_gives_its_four_sides() {
        let (w, h) = (240, 160);
        let img = rectangle_image(w, h);
        let mut d = LineDetector::new(w, h, 0.8);
        let segs = d.detect(&img, w, h).expect("sized").to_vec();
        let long: Vec<_> = segs.iter().filter(|s| s.length() > 50.0).collect();
        assert_eq!(long.len(), 4, "{segs:?}");
        let near = |s: &LineSegment, vertical: bool, at: f32| {
            let c = if vertical {
                0.5 * (s.x1 + s.x2)
            } else {
                0.5 * (s.y1 + s.y2)
            };
            (c - at).abs() < 1.0
        };
        for (vertical, at) in [(true, 60.0), (true, 180.0), (false, 40.0), (false, 120.0)] {
            assert!(
                long.iter().any(|s| near(s, vertical, at)),
                "no side at {at} ({vertical}): {long:?}"
            );
        }
    }

    #[test]
    fn flat_and_tiny_images_have_no_segments() {
        let mut d = LineDetector::new(100, 100, 0.8);
        assert!(
            d.detect(&vec![128; 100 * 100], 100, 100)
                .unwrap()
                .is_empty()
        );
        assert!(d.detect(&[7; 4], 2, 2).unwrap().is_empty());
    }

    #[test]
    fn wrong_sizes_are_refused() {
        let mut d = LineDetector::new(10, 10, 0.8);
        assert_eq!(
            d.detect(&[0; 8], 3, 3).unwrap_err(),
            LsdError::SizeMismatch {
                expected: 9,
                got: 8
            }
        );
        assert!(matches!(
            d.detect(&[0; 121], 11, 11),
            Err(LsdError::TooLarge { .. })
        ));
    }

    #[test]
    fn the_row_span_count_matches_a_per_pixel_count() {
        let (w, h) = (64usize, 48usize);
        let pw = w + 2;
        let field: Vec<Grad> = (0..pw * (h + 2))
            .map(|i| {
                let a = (i as f32 * 0.37).sin() * PI as f32;
                Grad {
                    norm: 10.0 + (i % 7) as f32,
                    ux: a.cos(),
                    uy: a.sin(),
                }
            })
            .collect();
        let g = Grid {
            field: &field,
            pw,
            w,
            h,
        };
        for (k, theta) in [0.0f64, 0.3, 1.2, -0.7, PI / 2.0, 2.5].iter().enumerate() {
            let (dx, dy) = (theta.cos(), theta.sin());
            let (cx, cy, hl) = (30.3 + k as f64, 22.7, 14.0);
            let rect = Rect {
                x1: cx - hl * dx,
                y1: cy - hl * dy,
                x2: cx + hl * dx,
                y2: cy + hl * dy,
                width: 3.5,
                dx,
                dy,
                prec: 0.4,
                p: 0.4 / PI,
            };
            let (mut total, mut aligned) = (0, 0);
            for y in 0..h {
                for x in 0..w {
                    let (rx, ry) = (x as f64 - cx, y as f64 - cy);
                    if (rx * dx + ry * dy).abs() <= hl && (-rx * dy + ry * dx).abs() <= 1.75 {
                        total += 1;
                        let q = field[(y + 1) * pw + x + 1];
                        if q.ux * dx as f32 + q.uy * dy as f32 >= (0.4f64).cos() as f32 {
                            aligned += 1;
                        }
                    }
                }
            }
            assert_eq!(
                rect_counts(&rect, &g, 1.0),
                (total, aligned),
                "theta {theta}"
            );
        }
    }

    #[test]
    fn ln_gamma_matches_factorials() {
        let mut f = 1.0f64;
        for n in 1..30 {
            f *= n as f64;
            let got = ln_gamma(n as f64 + 1.0);
            assert!((got - f.ln()).abs() < 1e-6 * f.ln().max(1.0), "{n}: {got}");
        }
    }
}
