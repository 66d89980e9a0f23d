//! Image side: grayscale → LSD line segments → line image → exact Euclidean distance transform →
//! two score maps.
//!
//! The fall-offs are fixed functions of the distance in pixels, not normalised by the scene's largest
//! distance (the public code's `NORM_INF` normalisation makes the ramp width depend on the scene):
//! - coarse map `exp(-d / coarse_tau_px)`: wide, slowly decaying, pulls from ~2° away;
//! - fine map `exp(-d² / (2 fine_sigma_px²))`: thin and steep, resolves ~0.1°.

/// Pixel layouts the estimator accepts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Gray8,
    Rgb8,
}

impl PixelFormat {
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Rgb8 => 3,
        }
    }
}

/// A borrowed image: rows of `stride` bytes, `width * bytes_per_pixel <= stride`.
#[derive(Clone, Copy, Debug)]
pub struct ImageView<'a> {
    pub width: u32,
    pub height: u32,
    pub stride: usize,
    pub format: PixelFormat,
    pub data: &'a [u8],
}

/// Why an image was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum ImageError {
    /// The image size differs from the size the estimator was built for.
    SizeMismatch {
        expected: (u32, u32),
        got: (u32, u32),
    },
    /// `stride` or the buffer length cannot hold `width × height` pixels.
    BadLayout {
        stride: usize,
        len: usize,
        width: u32,
        height: u32,
    },
    /// The line detector failed on the image.
    LineDetector(String),
}

impl std::fmt::Display for ImageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ImageError::SizeMismatch { expected, got } => write!(
                f,
                "image is {}x{}, the camera is {}x{}",
                got.0, got.1, expected.0, expected.1
            ),
            ImageError::BadLayout {
                stride,
                len,
                width,
                height,
            } => write!(
                f,
                "image buffer of {len} bytes with stride {stride} cannot hold {width}x{height} pixels"
            ),
            ImageError::LineDetector(e) => write!(f, "line detector: {e}"),
        }
    }
}

impl std::error::Error for ImageError {}

/// Tunables of the image side.
#[derive(Clone, Debug)]
pub struct ImageConfig {
    /// LSD working scale (lsdetect shrinks the image by this first).
    pub lsd_scale: f64,
    /// Segments shorter than this (pixels) are dropped: the paper's "< 8 px".
    pub min_segment_px: f64,
    /// Coarse map decay length (pixels).
    pub coarse_tau_px: f32,
    /// Fine map Gaussian width (pixels).
    pub fine_sigma_px: f32,
    /// Pixels at the image border where gradients are artefacts of the rectification.
    pub border_px: u32,
    /// Local-contrast normalisation: each map minus its box mean over this radius (pixels), clamped
    /// at 0; 0 turns it off. Without it the score favours moving points into cluttered regions
    /// (vegetation, shadowed road), where any placement is near some line.
    pub fine_contrast_radius_px: usize,
    pub coarse_contrast_radius_px: usize,
    /// Histogram-equalise the grayscale before LSD, so that edges in shadow (tree trunks, cars under
    /// trees) reach LSD's gradient threshold (the public code equalises twice per channel).
    pub equalize: bool,
}

impl Default for ImageConfig {
    fn default() -> Self {
        ImageConfig {
            lsd_scale: 0.6,
            min_segment_px: 8.0,
            coarse_tau_px: 12.0,
            fine_sigma_px: 2.5,
            border_px: 4,
            fine_contrast_radius_px: 12,
            coarse_contrast_radius_px: 0,
            equalize: true,
        }
    }
}

/// A score map: one f32 per pixel in `[0, 1]`, 1 on a line.
#[derive(Clone, Debug)]
pub struct ScoreMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl ScoreMap {
    pub fn new(width: usize, height: usize) -> Self {
        ScoreMap {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// Bilinear lookup with pixel centres at integer coordinates; 0 outside the image.
    #[inline(always)]
    pub fn sample(&self, u: f32, v: f32) -> f32 {
        // `u >= 0` is false for NaN, so non-finite projections score zero too.
        if !(u >= 0.0 && v >= 0.0) {
            return 0.0;
        }
        let x0 = u as usize;
        let y0 = v as usize;
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return 0.0;
        }
        let fx = u - x0 as f32;
        let fy = v - y0 as f32;
        let i = y0 * self.width + x0;
        let d = &self.data;
        let top = d[i] + fx * (d[i + 1] - d[i]);
        let bot = d[i + self.width] + fx * (d[i + self.width + 1] - d[i + self.width]);
        top + fy * (bot - top)
    }
}

/// Statistics of one processed image.
#[derive(Clone, Copy, Debug, Default)]
pub struct ImageStats {
    pub segments_detected: usize,
    pub segments_kept: usize,
    pub line_pixels: usize,
}

/// The image-feature stage. Buffers are sized in [`ImageFeatures::new`]; the LSD call itself (lsdetect)
/// allocates its own working memory per image.
pub struct ImageFeatures {
    cfg: ImageConfig,
    width: usize,
    height: usize,
    gray: Vec<u8>,
    lines: Vec<u8>,
    dist2: Vec<f32>,
    col_buf: Vec<f32>,
    env_v: Vec<usize>,
    env_z: Vec<f32>,
    env_out: Vec<f32>,
    coarse_lut: Vec<f32>,
    fine_lut: Vec<f32>,
    segments: Vec<[f32; 4]>,
    lsd_offset: f64,
    integral: Vec<f64>,
}

/// lsdetect subsamples by truncation (small pixel `x` reads original pixel `floor(x / scale)`) and
/// reports `x / scale`, so its coordinates sit right of and below the image content. Measured on exact
/// step edges (`segments_sit_on_the_edges`), the bias is half the mean truncation, `mean(frac(x /
/// scale)) / 2` (0.19 px at scale 0.8, 0.17 px at 0.6): the pre-blur spreads the truncation.
fn lsd_subsample_offset(scale: f64) -> f64 {
    if scale >= 1.0 {
        return 0.0;
    }
    let n = 4000;
    0.5 * (0..n).map(|x| (x as f64 / scale).fract()).sum::<f64>() / n as f64
}

/// Distances beyond this (pixels) map to 0 on both maps: `exp(-160/12) < 2e-6`.
const LUT_MAX_PX: usize = 160;

impl ImageFeatures {
    pub fn new(width: u32, height: u32, cfg: ImageConfig) -> Self {
        let (w, h) = (width as usize, height as usize);
        let n = w.max(h);
        let cfg_scale = cfg.lsd_scale;
        let lut_len = LUT_MAX_PX * LUT_MAX_PX + 1;
        let coarse_lut = (0..lut_len)
            .map(|d2| (-(d2 as f32).sqrt() / cfg.coarse_tau_px).exp())
            .collect();
        let fine_lut = (0..lut_len)
            .map(|d2| (-(d2 as f32) / (2.0 * cfg.fine_sigma_px * cfg.fine_sigma_px)).exp())
            .collect();
        ImageFeatures {
            cfg,
            width: w,
            height: h,
            gray: vec![0; w * h],
            lines: vec![0; w * h],
            dist2: vec![0.0; w * h],
            col_buf: vec![0.0; n],
            env_v: vec![0; n],
            env_z: vec![0.0; n + 1],
            env_out: vec![0.0; n],
            coarse_lut,
            fine_lut,
            segments: Vec::with_capacity(4096),
            lsd_offset: lsd_subsample_offset(cfg_scale),
            integral: vec![0.0; (w + 1) * (h + 1)],
        }
    }

    pub fn config(&self) -> &ImageConfig {
        &self.cfg
    }

    /// The kept segments of the last image, `[x1, y1, x2, y2]` in pixels.
    pub fn segments(&self) -> &[[f32; 4]] {
        &self.segments
    }

    /// The grayscale of the last image.
    pub fn gray(&self) -> &[u8] {
        &self.gray
    }

    /// Squared distance (px²) of every pixel to the nearest line pixel, for the last image.
    pub fn dist2(&self) -> &[f32] {
        &self.dist2
    }

    /// Check that an image has the size and layout this stage was built for.
    pub fn check(&self, image: &ImageView<'_>) -> Result<(), ImageError> {
        if image.width as usize != self.width || image.height as usize != self.height {
            return Err(ImageError::SizeMismatch {
                expected: (self.width as u32, self.height as u32),
                got: (image.width, image.height),
            });
        }
        let bpp = image.format.bytes_per_pixel();
        let row_bytes = self.width * bpp;
        let needed = if self.height == 0 {
            0
        } else {
            (self.height - 1) * image.stride + row_bytes
        };
        if image.stride < row_bytes || image.data.len() < needed {
            return Err(ImageError::BadLayout {
                stride: image.stride,
                len: image.data.len(),
                width: image.width,
                height: image.height,
            });
        }
        Ok(())
    }

    /// Process one image into the two maps (both sized `width × height`). Rows above `row_start`
    /// are left blank (0 on both maps): no LiDAR point lands there (above the top ring), and LSD, the
    /// most expensive step, then skips them.
    pub fn process(
        &mut self,
        image: &ImageView<'_>,
        row_start: usize,
        coarse: &mut ScoreMap,
        fine: &mut ScoreMap,
    ) -> Result<ImageStats, ImageError> {
        self.check(image)?;
        let row_start = row_start.min(self.height.saturating_sub(16));
        self.fill_gray(image);
        let w = self.width;
        let rows = self.height - row_start;
        if self.cfg.equalize {
            equalize(&mut self.gray[row_start * w..]);
        }
        let mut found = lsdetect::detect(&self.gray[row_start * w..], w, rows, self.cfg.lsd_scale)
            .map_err(|e| ImageError::LineDetector(e.to_string()))?;
        for s in &mut found {
            s.y1 += row_start as f64;
            s.y2 += row_start as f64;
        }
        let b_top = row_start as f64;
        self.segments.clear();
        let b = self.cfg.border_px as f64;
        let (wf, hf) = (self.width as f64, self.height as f64);
        for s in &found {
            if s.length() < self.cfg.min_segment_px {
                continue;
            }
            let inside =
                |x: f64, y: f64| x >= b && y >= b + b_top && x <= wf - 1.0 - b && y <= hf - 1.0 - b;
            if !inside(s.x1, s.y1) && !inside(s.x2, s.y2) {
                continue;
            }
            self.segments.push([
                (s.x1 - self.lsd_offset) as f32,
                (s.y1 - self.lsd_offset) as f32,
                (s.x2 - self.lsd_offset) as f32,
                (s.y2 - self.lsd_offset) as f32,
            ]);
        }
        let line_pixels = self.render_lines();
        self.distance_transform();
        for (i, &d2) in self.dist2.iter().enumerate() {
            let k = d2 as usize;
            let (c, f) = if k < self.coarse_lut.len() {
                (self.coarse_lut[k], self.fine_lut[k])
            } else {
                (0.0, 0.0)
            };
            coarse.data[i] = c;
            fine.data[i] = f;
        }
        let (rc, rf) = (
            self.cfg.coarse_contrast_radius_px,
            self.cfg.fine_contrast_radius_px,
        );
        self.subtract_local_mean(&mut coarse.data, rc);
        self.subtract_local_mean(&mut fine.data, rf);
        Ok(ImageStats {
            segments_detected: found.len(),
            segments_kept: self.segments.len(),
            line_pixels,
        })
    }

    /// `map ← max(0, map − box_mean_r(map))`, by an integral image (exact box means, O(pixels)).
    fn subtract_local_mean(&mut self, map: &mut [f32], r: usize) {
        if r == 0 {
            return;
        }
        let (w, h) = (self.width, self.height);
        let ii = &mut self.integral;
        let stride = w + 1;
        for y in 0..h {
            let mut row = 0.0f64;
            for x in 0..w {
                row += map[y * w + x] as f64;
                ii[(y + 1) * stride + x + 1] = ii[y * stride + x + 1] + row;
            }
        }
        for y in 0..h {
            let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
            for x in 0..w {
                let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
                let sum = ii[y1 * stride + x1] - ii[y0 * stride + x1] - ii[y1 * stride + x0]
                    + ii[y0 * stride + x0];
                let mean = sum / ((y1 - y0) * (x1 - x0)) as f64;
                let v = &mut map[y * w + x];
                *v = (*v - mean as f32).max(0.0);
            }
        }
    }

    fn fill_gray(&mut self, image: &ImageView<'_>) {
        let w = self.width;
        for y in 0..self.height {
            let row = &image.data[y * image.stride..];
            let out = &mut self.gray[y * w..(y + 1) * w];
            match image.format {
                PixelFormat::Gray8 => out.copy_from_slice(&row[..w]),
                PixelFormat::Rgb8 => {
                    for (x, o) in out.iter_mut().enumerate() {
                        let p = &row[3 * x..3 * x + 3];
                        // ITU-R BT.601 luma in integer arithmetic.
                        *o = ((77 * p[0] as u32 + 150 * p[1] as u32 + 29 * p[2] as u32) >> 8) as u8;
                    }
                }
            }
        }
    }

    /// Rasterise the kept segments, one sample per half pixel along each.
    fn render_lines(&mut self) -> usize {
        self.lines.fill(0);
        let (w, h) = (self.width as i64, self.height as i64);
        let mut count = 0;
        for s in &self.segments {
            let (dx, dy) = (s[2] - s[0], s[3] - s[1]);
            let n = ((dx * dx + dy * dy).sqrt() * 2.0).ceil() as usize + 1;
            for i in 0..=n {
                let t = i as f32 / n as f32;
                let x = (s[0] + t * dx).round() as i64;
                let y = (s[1] + t * dy).round() as i64;
                if x >= 0 && y >= 0 && x < w && y < h {
                    let p = &mut self.lines[(y * w + x) as usize];
                    if *p == 0 {
                        *p = 1;
                        count += 1;
                    }
                }
            }
        }
        count
    }

    /// Exact squared Euclidean distance to the nearest line pixel (Felzenszwalb & Huttenlocher's
    /// lower envelope of parabolas, once along columns and once along rows).
    fn distance_transform(&mut self) {
        let (w, h) = (self.width, self.height);
        let inf = 1e20f32;
        // Vertical pass. For a binary image Felzenszwalb–Huttenlocher's first 1-D pass is the squared
        // distance to the nearest line pixel of the same column: two row-major sweeps give it exactly,
        // without walking the image column by column (strided, cache-hostile).
        let (lines, d) = (&self.lines, &mut self.dist2);
        for x in 0..w {
            d[x] = if lines[x] != 0 { 0.0 } else { inf };
        }
        for y in 1..h {
            let (above, rest) = d.split_at_mut(y * w);
            let above = &above[(y - 1) * w..];
            let row = &mut rest[..w];
            for ((o, &a), &l) in row.iter_mut().zip(above).zip(&lines[y * w..(y + 1) * w]) {
                *o = if l != 0 { 0.0 } else { a + 1.0 };
            }
        }
        for y in (0..h.saturating_sub(1)).rev() {
            let (head, below) = d.split_at_mut((y + 1) * w);
            let row = &mut head[y * w..];
            for (o, &b) in row.iter_mut().zip(&below[..w]) {
                *o = o.min(b + 1.0);
            }
        }
        for v in d.iter_mut() {
            *v = if *v >= 1e19 { inf } else { *v * *v };
        }
        // Horizontal pass: the exact 1-D transform of each row.
        for y in 0..h {
            self.col_buf[..w].copy_from_slice(&self.dist2[y * w..(y + 1) * w]);
            edt_1d(
                &self.col_buf[..w],
                &mut self.env_out[..w],
                &mut self.env_v,
                &mut self.env_z,
            );
            self.dist2[y * w..(y + 1) * w].copy_from_slice(&self.env_out[..w]);
        }
    }
}

/// Global histogram equalisation in place.
fn equalize(gray: &mut [u8]) {
    let mut hist = [0u32; 256];
    for &g in gray.iter() {
        hist[g as usize] += 1;
    }
    let n = gray.len() as u64;
    let mut lut = [0u8; 256];
    let mut cum = 0u64;
    let first = hist
        .iter()
        .position(|&h| h > 0)
        .map_or(0, |i| hist[i] as u64);
    for (i, &h) in hist.iter().enumerate() {
        cum += h as u64;
        let denom = n.saturating_sub(first).max(1);
        lut[i] = ((cum.saturating_sub(first)) * 255 / denom).min(255) as u8;
    }
    for g in gray.iter_mut() {
        *g = lut[*g as usize];
    }
}

/// One-dimensional squared distance transform of sampled function `f` into `d`.
fn edt_1d(f: &[f32], d: &mut [f32], v: &mut [usize], z: &mut [f32]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    // Skip columns with no finite sample: their distance stays "infinite".
    let Some(first) = f.iter().position(|&x| x < 1e19) else {
        d.fill(1e20);
        return;
    };
    let mut k = 0usize;
    v[0] = first;
    z[0] = f32::NEG_INFINITY;
    z[1] = f32::INFINITY;
    for q in first + 1..n {
        if f[q] >= 1e19 {
            continue;
        }
        loop {
            let p = v[k];
            let s =
                ((f[q] + (q * q) as f32) - (f[p] + (p * p) as f32)) / (2.0 * (q as f32 - p as f32));
            if s <= z[k] && k > 0 {
                k -= 1;
                continue;
            }
            if s <= z[k] {
                // k == 0 and the new parabola dominates everywhere.
                v[0] = q;
                z[0] = f32::NEG_INFINITY;
                z[1] = f32::INFINITY;
            } else {
                k += 1;
                v[k] = q;
                z[k] = s;
                z[k + 1] = f32::INFINITY;
            }
            break;
        }
    }
    let mut k = 0usize;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f32 {
            k += 1;
        }
        let p = v[k];
        let diff = q as f32 - p as f32;
        *dq = diff * diff + f[p];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(lines: &[u8], w: usize, h: usize) -> Vec<f32> {
        let pts: Vec<(usize, usize)> = (0..w * h)
            .filter(|&i| lines[i] != 0)
            .map(|i| (i % w, i / w))
            .collect();
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                pts.iter()
                    .map(|&(px, py)| {
                        let dx = px as f32 - x as f32;
                        let dy = py as f32 - y as f32;
                        dx * dx + dy * dy
                    })
                    .fold(1e20, f32::min)
            })
            .collect()
    }

    #[test]
    fn edt_is_exact() {
        let (w, h) = (37, 23);
        let mut f = ImageFeatures::new(w as u32, h as u32, ImageConfig::default());
        let mut seed = 12345u64;
        for _ in 0..20 {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let i = (seed >> 33) as usize % (w * h);
            f.lines[i] = 1;
        }
        f.distance_transform();
        let want = brute(&f.lines, w, h);
        for (i, (got, want)) in f.dist2.iter().zip(&want).enumerate() {
            assert!((got - want).abs() < 1e-3, "pixel {i}: {got} vs {want}");
        }
    }

    #[test]
    fn maps_peak_on_a_detected_edge() {
        // A bright rectangle on dark ground: LSD must find its four sides.
        let (w, h) = (200u32, 120u32);
        let mut img = vec![30u8; (w * h) as usize];
        for y in 30..90 {
            for x in 50..150 {
                img[(y * w + x) as usize] = 200;
            }
        }
        let mut f = ImageFeatures::new(w, h, ImageConfig::default());
        let mut c = ScoreMap::new(w as usize, h as usize);
        let mut fi = ScoreMap::new(w as usize, h as usize);
        let view = ImageView {
            width: w,
            height: h,
            stride: w as usize,
            format: PixelFormat::Gray8,
            data: &img,
        };
        let stats = f.process(&view, 0, &mut c, &mut fi).expect("valid image");
        assert!(stats.segments_kept >= 4, "{stats:?}");
        // The edge between x=49 and x=50 sits at x = 49.5.
        let on = fi.sample(49.5, 60.0);
        let off = fi.sample(60.0, 60.0);
        assert!(on > 0.7, "on-edge fine score {on}");
        assert!(off < 0.01, "off-edge fine score {off}");
        assert!(c.sample(60.0, 60.0) > off, "coarse map is wider than fine");
    }

    #[test]
    fn rejects_wrong_size_and_short_buffer() {
        let mut f = ImageFeatures::new(10, 10, ImageConfig::default());
        let mut c = ScoreMap::new(10, 10);
        let mut fi = ScoreMap::new(10, 10);
        let buf = vec![0u8; 50];
        let v = ImageView {
            width: 10,
            height: 10,
            stride: 10,
            format: PixelFormat::Gray8,
            data: &buf,
        };
        assert!(matches!(
            f.process(&v, 0, &mut c, &mut fi),
            Err(ImageError::BadLayout { .. })
        ));
        let v = ImageView {
            width: 9,
            height: 10,
            stride: 9,
            format: PixelFormat::Gray8,
            data: &buf,
        };
        assert!(matches!(
            f.process(&v, 0, &mut c, &mut fi),
            Err(ImageError::SizeMismatch { .. })
        ));
    }
}

#[cfg(test)]
mod lsd_position {
    use super::*;

    /// The kept segments of a bright rectangle's sides sit on the sides, to a tenth of a pixel, at any
    /// LSD scale: a constant offset here is a constant extrinsic bias.
    #[test]
    fn segments_sit_on_the_edges() {
        let (w, h) = (240u32, 160u32);
        let mut img = vec![40u8; (w * h) as usize];
        for y in 40..120 {
            for x in 60..180 {
                img[(y * w + x) as usize] = 210;
            }
        }
        for scale in [1.0, 0.8, 0.6] {
            let cfg = ImageConfig {
                lsd_scale: scale,
                equalize: false,
                ..ImageConfig::default()
            };
            let mut f = ImageFeatures::new(w, h, cfg);
            let (mut c, mut fi) = (
                ScoreMap::new(w as usize, h as usize),
                ScoreMap::new(w as usize, h as usize),
            );
            let view = ImageView {
                width: w,
                height: h,
                stride: w as usize,
                format: PixelFormat::Gray8,
                data: &img,
            };
            f.process(&view, 0, &mut c, &mut fi).expect("valid image");
            let vertical: Vec<f32> = f
                .segments()
                .iter()
                .filter(|s| (s[2] - s[0]).abs() < 1.0)
                .map(|s| 0.5 * (s[0] + s[2]))
                .collect();
            let horizontal: Vec<f32> = f
                .segments()
                .iter()
                .filter(|s| (s[3] - s[1]).abs() < 1.0)
                .map(|s| 0.5 * (s[1] + s[3]))
                .collect();
            eprintln!("scale {scale}: vertical x {vertical:?}, horizontal y {horizontal:?}");
            for (found, edges) in [(&vertical, [59.5f32, 179.5]), (&horizontal, [39.5, 119.5])] {
                for e in edges {
                    let best = found.iter().map(|x| (x - e).abs()).fold(f32::MAX, f32::min);
                    assert!(
                        best < 0.1,
                        "scale {scale}: nearest segment {best:.2} px from the edge at {e}"
                    );
                }
            }
        }
    }
}
