//! Image side: grayscale → LSD line segments → line image → exact Euclidean distance transform →
//! two score maps.
//!
//! The fall-offs are fixed functions of the distance in pixels, not normalised by the scene's largest
//! distance (the public code's `NORM_INF` normalisation makes the ramp width depend on the scene):
//! - coarse map `exp(-d / coarse_tau_px)`: wide, slowly decaying, pulls from ~2° away;
//! - fine map `exp(-d² / (2 fine_sigma_px²))`: thin and steep, resolves ~0.1°.

use crate::camera::{Camera, Undistortion};
use crate::lsd::LineDetector;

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
    /// The line detector refused the image.
    LineDetector(crate::lsd::LsdError),
    /// Maps asked for with no image detected since the last ones.
    NotDetected,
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
            ImageError::NotDetected => write!(f, "no image detected since the last maps"),
        }
    }
}

impl std::error::Error for ImageError {}

/// Tunables of the image side.
#[derive(Clone, Debug)]
pub struct ImageConfig {
    /// LSD working scale (the detector shrinks the image by this first).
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
    /// Oriented maps: horizontal LiDAR line points score against image segments within 45° + this of
    /// horizontal, vertical ones against segments within 45° + this of vertical. A horizontal edge
    /// slid sideways along clutter says nothing true about yaw, yet without the split it pulls yaw
    /// towards wherever vertical clutter is. 45 gives every segment to both (no split).
    pub orientation_overlap_deg: f32,
}

impl Default for ImageConfig {
    fn default() -> Self {
        ImageConfig {
            lsd_scale: 0.8,
            min_segment_px: 8.0,
            coarse_tau_px: 12.0,
            fine_sigma_px: 2.5,
            border_px: 4,
            fine_contrast_radius_px: 12,
            coarse_contrast_radius_px: 24,
            equalize: true,
            orientation_overlap_deg: 15.0,
        }
    }
}

/// A score map: one value per pixel in `[0, 1]`, 1 on a line, stored as 16-bit fixed point
/// (`q / 65535`). Half the bytes of f32: the search's lookups are reads from maps larger than
/// the cache (the refinement's 18 frames of thin maps were 67 MB as f32, twice the L3), and the
/// kept frames' maps were a third of the daemon's memory.
#[derive(Clone, Debug)]
pub struct ScoreMap {
    pub width: usize,
    pub height: usize,
    data: Vec<u16>,
    /// `width − 1` and `height − 1` as floats: a lookup's whole bounds test, in the float domain.
    last_u: f32,
    last_v: f32,
}

impl ScoreMap {
    pub fn new(width: usize, height: usize) -> Self {
        ScoreMap {
            width,
            height,
            data: vec![0; width * height],
            last_u: width as f32 - 1.0,
            last_v: height as f32 - 1.0,
        }
    }

    /// No map: every lookup scores 0. Holds no memory (a frame that is no longer scored on this
    /// stage passes its buffer on).
    pub fn empty() -> Self {
        ScoreMap {
            width: 0,
            height: 0,
            data: Vec::new(),
            last_u: -1.0,
            last_v: -1.0,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Set pixel `i` (row-major) to `v`, clamped to `[0, 1]` and rounded to the storage's step.
    pub fn set(&mut self, i: usize, v: f32) {
        self.data[i] = quantize(v);
    }

    /// [`ScoreMap::sample`] at `N` points at once, into `out`: all the corner reads first, then
    /// the interpolations. Written point by point, each lookup's arithmetic waits on its own
    /// reads, and in the daemon (where the line detector and NDT run between searches and push
    /// the maps out of the cache) the two reads were a third of the search's hot loop; issued
    /// together, the reads of the `N` points overlap.
    #[inline(always)]
    pub fn sample_n<const N: usize>(&self, us: &[f32; N], vs: &[f32; N], out: &mut [f32; N]) {
        if self.data.len() < self.width + 2 {
            // An empty map ([`ScoreMap::empty`]) or one without two rows: nothing is inside.
            out.fill(0.0);
            return;
        }
        let (mut idx, mut fx, mut fy) = ([0usize; N], [0.0f32; N], [0.0f32; N]);
        let mut inside = [false; N];
        for k in 0..N {
            let (u, v) = (us[k], vs[k]);
            // The bounds test of `sample`; a point outside reads pixel 0 and scores 0.
            let ok = u >= 0.0 && v >= 0.0 && u < self.last_u && v < self.last_v;
            // The integer parts through the floats. Inside the map (0 ≤ x < 2²³) adding 2²³ rounds
            // x to the nearest integer, exactly, and one less where that rounded up is `sample`'s
            // `as i32`; added to 2²³ again, an integer sits in the mantissa. The compiler issues
            // these 4 points at a time; the saturating `as i32` it issued one point at a time, six
            // instructions each (a third of the lookups' instructions). Not `f32::trunc`: without
            // SSE4.1 (the baseline x86-64 build) that is a library call.
            let floor = |x: f32| {
                let r = (x + 8_388_608.0) - 8_388_608.0;
                if r > x { r - 1.0 } else { r }
            };
            let (tu, tv) = (floor(u), floor(v));
            fx[k] = u - tu;
            fy[k] = v - tv;
            idx[k] = if ok {
                nearest_int(tv) as usize * self.width + nearest_int(tu) as usize
            } else {
                0
            };
            inside[k] = ok;
        }
        let d = &self.data;
        let mut c = [[0u16; 4]; N];
        for k in 0..N {
            let i = idx[k];
            c[k] = [d[i], d[i + 1], d[i + self.width], d[i + self.width + 1]];
        }
        for k in 0..N {
            let [a, b, e, f] = c[k].map(|q| q as f32);
            let top = a + fx[k] * (b - a);
            let bot = e + fx[k] * (f - e);
            out[k] = if inside[k] {
                (top + fy[k] * (bot - top)) * UNIT
            } else {
                0.0
            };
        }
    }

    /// Bilinear lookup with pixel centres at integer coordinates; 0 outside the image.
    #[inline(always)]
    pub fn sample(&self, u: f32, v: f32) -> f32 {
        // `u >= 0` is false for NaN, so non-finite projections score zero too. `u < width − 1` is
        // `⌊u⌋ + 1 < width` (both sides integers or compared exactly), the test in the float domain:
        // after it the truncation to i32 is exact and in range. Truncating to usize instead cost
        // ~30 instructions a lookup (the conversion saturates over u64), about half of all of them.
        if !(u >= 0.0 && v >= 0.0 && u < self.last_u && v < self.last_v) {
            return 0.0;
        }
        let (x0, y0) = (u as i32, v as i32);
        let fx = u - x0 as f32;
        let fy = v - y0 as f32;
        let i = y0 as usize * self.width + x0 as usize;
        let d = |i: usize| self.data[i] as f32;
        let top = d(i) + fx * (d(i + 1) - d(i));
        let bot = d(i + self.width) + fx * (d(i + self.width + 1) - d(i + self.width));
        (top + fy * (bot - top)) * UNIT
    }
}

/// The value of one step of a map's storage.
const UNIT: f32 = 1.0 / 65535.0;

/// The integer nearest `x`, for `0 ≤ x < 2²³`, through the mantissa: added to 2²³, `x` is rounded
/// to an integer that sits in the low bits. The compiler issues this several lanes at a time,
/// where a saturating `as` conversion is one value at a time, several instructions each.
#[inline(always)]
fn nearest_int(x: f32) -> u32 {
    (x + 8_388_608.0).to_bits() - 0x4b00_0000
}

/// A map value as stored: clamped to `[0, 1]`, rounded to the nearest step.
#[inline(always)]
#[allow(clippy::manual_clamp)] // `clamp` keeps a NaN, which the bit trick below would turn into garbage
fn quantize(v: f32) -> u16 {
    // NaN goes to 0 (`max` returns the other operand); the compiler issues this 8 pixels at a
    // time, the saturating `as u16` it issued one pixel at a time.
    nearest_int(v.max(0.0).min(1.0) * 65535.0) as u16
}

/// Which LiDAR cloud a map serves.
pub const HORIZONTAL: usize = 0;
pub const VERTICAL: usize = 1;

/// The score maps of one image: per stage, one map for horizontal line points (from the near-horizontal
/// segments) and one for vertical ones, indexed by [`HORIZONTAL`] and [`VERTICAL`].
#[derive(Clone, Debug)]
pub struct ScoreMaps {
    pub coarse: [ScoreMap; 2],
    pub fine: [ScoreMap; 2],
}

impl ScoreMaps {
    pub fn new(width: usize, height: usize) -> Self {
        let m = || [ScoreMap::new(width, height), ScoreMap::new(width, height)];
        ScoreMaps {
            coarse: m(),
            fine: m(),
        }
    }

    /// The fine maps only; the coarse ones are [`ScoreMap::empty`].
    pub fn fine_only(width: usize, height: usize) -> Self {
        ScoreMaps {
            coarse: [ScoreMap::empty(), ScoreMap::empty()],
            fine: [ScoreMap::new(width, height), ScoreMap::new(width, height)],
        }
    }
}

/// Statistics of one processed image.
#[derive(Clone, Copy, Debug, Default)]
pub struct ImageStats {
    pub segments_detected: usize,
    pub segments_kept: usize,
    pub line_pixels: usize,
    /// The share of this image's line pixels that were line pixels of the last image too: 1 for the
    /// same view again (a vehicle at rest), low once the view moved.
    pub line_overlap: f32,
}

/// The image-feature stage. Every buffer, the line detector's included, is sized in
/// [`ImageFeatures::new`].
pub struct ImageFeatures {
    cfg: ImageConfig,
    width: usize,
    height: usize,
    gray: Vec<u8>,
    /// Line images and their squared distance transforms, per orientation class.
    lines: [Vec<u8>; 2],
    dist2_of: [Vec<f32>; 2],
    /// Distance to the nearest line of either class.
    dist2: Vec<f32>,
    /// Working memory of each orientation class's distance transform and maps: the two classes run
    /// side by side.
    scratch: [ClassScratch; 2],
    coarse_lut: Vec<f32>,
    fine_lut: Vec<f32>,
    segments: Vec<[f32; 4]>,
    /// One detector per band of rows (upper, lower), run side by side, and their subsampling
    /// offset; per [`Detail`].
    lsd: [([LineDetector; 2], f64); 2],
    detail: Detail,
    /// What [`ImageFeatures::detect`] left for [`ImageFeatures::render`]: segments found, first row.
    detected: Option<(usize, usize)>,
    /// The last image's line pixels (either class; 0 above its first row).
    prev_lines: Vec<u8>,
    /// A camera's map into the pinhole view and its raw grayscale, when the two differ (a
    /// distorted camera, or one finer than the view; see [`crate::camera`]).
    undistort: Option<(Undistortion, Vec<u8>)>,
    /// The size of the images taken in: the camera's.
    raw_size: (usize, usize),
}

/// Scratch of one class: the 1-D transform's envelope, and the box means' row sums and
/// `1 / box width` per column.
struct ClassScratch {
    col_buf: Vec<f32>,
    env_v: Vec<usize>,
    /// `f(p) + p²` of the envelope's parabolas, and their intersections as fractions.
    env_h: Vec<i64>,
    env_z: Vec<(i64, i64)>,
    env_out: Vec<f32>,
    box_tmp: Vec<f32>,
    box_inv_w: Vec<f32>,
    /// The coarse and the fine map before they are stored, and one row after the local mean is
    /// subtracted.
    map_f32: [Vec<f32>; 2],
    row_out: Vec<f32>,
}

impl ClassScratch {
    fn new(w: usize, h: usize) -> Self {
        let n = w.max(h);
        ClassScratch {
            col_buf: vec![0.0; n],
            env_v: vec![0; n],
            env_h: vec![0; n],
            env_z: vec![(0, 0); n + 1],
            env_out: vec![0.0; n],
            box_tmp: vec![0.0; w * h],
            box_inv_w: vec![0.0; w],
            map_f32: [vec![0.0; w * h], vec![0.0; w * h]],
            row_out: vec![0.0; w],
        }
    }
}

/// LSD subsamples by truncation (small pixel `x` reads original pixel `floor(x / scale)`) and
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

/// How finely the image stage looks for lines: a way to scale a frame's work down when the cores
/// are taken.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Detail {
    /// LSD at the configured scale (`lsd_scale`).
    #[default]
    Full = 0,
    /// LSD at [`COARSE_LSD_SCALE`] of it.
    Coarse = 1,
}

/// LSD's scale on a [`Detail::Coarse`] frame, relative to the configured one (0.8 → 0.5): the image
/// stage p50 30.7 → 18.4 ms and the whole update 56.2 → 34.2 ms (`calib-update-bench --loops 2`).
/// Every frame coarse, the generalisation matrix's drift runs err 0.488° against 0.439° (mean of
/// its twelve rows), its no-drift runs less (docs/experiments.md): slightly coarser, for frames that
/// would otherwise wait or be dropped.
pub const COARSE_LSD_SCALE: f64 = 0.625;

/// Rows the upper LSD band reaches past the split: enough that a line across it, whose upper segment
/// stops a working row and a half short of the band's end, still meets the lower one.
const BAND_OVERLAP_ROWS: usize = 4;

/// Distances beyond this (pixels) map to 0 on both maps: `exp(-160/12) < 2e-6`.
const LUT_MAX_PX: usize = 160;

impl ImageFeatures {
    pub fn new(width: u32, height: u32, cfg: ImageConfig) -> Self {
        let (w, h) = (width as usize, height as usize);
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
            lines: [vec![0; w * h], vec![0; w * h]],
            dist2_of: [vec![0.0; w * h], vec![0.0; w * h]],
            dist2: vec![0.0; w * h],
            scratch: [ClassScratch::new(w, h), ClassScratch::new(w, h)],
            coarse_lut,
            fine_lut,
            segments: Vec::with_capacity(4096),
            lsd: [cfg_scale, cfg_scale * COARSE_LSD_SCALE].map(|scale| {
                (
                    [
                        LineDetector::new(w, h / 2 + BAND_OVERLAP_ROWS, scale),
                        LineDetector::new(w, h.div_ceil(2), scale),
                    ],
                    lsd_subsample_offset(scale),
                )
            }),
            detail: Detail::Full,
            detected: None,
            undistort: None,
            prev_lines: vec![0; w * h],
            raw_size: (w, h),
        }
    }

    /// The stage of any camera: images are taken at the camera's size and, where the camera is
    /// distorted or finer than [`Camera::view`], resampled into that view first (see
    /// [`crate::camera`]); segments along the view's edge without pixels are dropped. Everything
    /// after works at the view's size.
    pub fn with_camera(camera: &Camera, cfg: ImageConfig) -> Self {
        let view = camera.view();
        let mut s = Self::new(view.width, view.height, cfg);
        if camera.needs_view() {
            let raw = (camera.k.width as usize, camera.k.height as usize);
            s.undistort = Some((Undistortion::new(camera), vec![0; raw.0 * raw.1]));
            s.raw_size = raw;
        }
        s
    }

    pub fn config(&self) -> &ImageConfig {
        &self.cfg
    }

    /// The detail of the images detected from now on.
    pub fn set_detail(&mut self, detail: Detail) {
        self.detail = detail;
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
        let (w, h) = self.raw_size;
        if image.width as usize != w || image.height as usize != h {
            return Err(ImageError::SizeMismatch {
                expected: (w as u32, h as u32),
                got: (image.width, image.height),
            });
        }
        let bpp = image.format.bytes_per_pixel();
        let row_bytes = w * bpp;
        let needed = if h == 0 {
            0
        } else {
            (h - 1) * image.stride + row_bytes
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
        maps: &mut ScoreMaps,
    ) -> Result<ImageStats, ImageError> {
        self.detect(image, row_start)?;
        self.render(maps)
    }

    /// The first half of [`ImageFeatures::process`]: the line segments (LSD, most of the stage's
    /// time). [`ImageFeatures::render`] then makes the maps from them.
    pub fn detect(&mut self, image: &ImageView<'_>, row_start: usize) -> Result<(), ImageError> {
        self.detected = None;
        self.check(image)?;
        let row_start = row_start.min(self.height.saturating_sub(16));
        self.fill_gray(image);
        let w = self.width;
        let rows = self.height - row_start;
        if self.cfg.equalize {
            equalize(&mut self.gray[row_start * w..]);
        }
        // LSD on the upper and the lower half of the rows side by side: the single-threaded
        // detector was most of the image stage's time, on the path whenever a scan comes before
        // its image's lines are found. Regions stop at a band's edge, so a line across the split
        // comes as two segments; the upper band reaches `BAND_OVERLAP_ROWS` past the split so that
        // they overlap rather than leave a gap (its last rows have no gradient). The NFA counts the
        // whole image's tests, as one detection would.
        let split = rows / 2;
        let upper_rows = (split + BAND_OVERLAP_ROWS).min(rows);
        let gray = &self.gray[row_start * w..];
        let (upper, lower) = (&gray[..upper_rows * w], &gray[split * w..]);
        let ([lsd_upper, lsd_lower], off) = &mut self.lsd[self.detail as usize];
        let off = *off as f32;
        let (found_upper, found_lower) = rayon::join(
            || lsd_upper.detect_band(upper, w, upper_rows, rows),
            || lsd_lower.detect_band(lower, w, rows - split, rows),
        );
        let bands = [
            (found_upper.map_err(ImageError::LineDetector)?, row_start),
            (
                found_lower.map_err(ImageError::LineDetector)?,
                row_start + split,
            ),
        ];
        let segments_detected = bands.iter().map(|(f, _)| f.len()).sum();
        let top = row_start as f32;
        self.segments.clear();
        let b = self.cfg.border_px as f32;
        let (wf, hf) = (self.width as f32, self.height as f32);
        for (found, band_top) in bands {
            let band_top = band_top as f32;
            for s in found {
                if (s.length() as f64) < self.cfg.min_segment_px {
                    continue;
                }
                let (y1, y2) = (s.y1 + band_top, s.y2 + band_top);
                let inside = |x: f32, y: f32| {
                    x >= b && y >= b + top && x <= wf - 1.0 - b && y <= hf - 1.0 - b
                };
                if !inside(s.x1, y1) && !inside(s.x2, y2) {
                    continue;
                }
                if let Some((map, _)) = &self.undistort
                    && along_no_pixels(map, [s.x1, y1, s.x2, y2])
                {
                    continue;
                }
                self.segments
                    .push([s.x1 - off, y1 - off, s.x2 - off, y2 - off]);
            }
        }
        self.detected = Some((segments_detected, row_start));
        Ok(())
    }

    /// Whether [`ImageFeatures::detect`] left segments for [`ImageFeatures::render`].
    pub fn has_detection(&self) -> bool {
        self.detected.is_some()
    }

    /// The second half of [`ImageFeatures::process`]: the detected segments rendered, their
    /// distance transforms and the score maps. Run just before the search, the maps are in the
    /// cache when it reads them (with the LiDAR stage in between, the estimator bench's search once
    /// took p50 28.8 ms against 24.8 ms); but made beside the LiDAR stage they are on the scan's
    /// path, and the daemon makes them ahead with the segments (see its `image_ahead`).
    pub fn render(&mut self, maps: &mut ScoreMaps) -> Result<ImageStats, ImageError> {
        let (segments_detected, row_start) = self.detected.take().ok_or(ImageError::NotDetected)?;
        let w = self.width;
        let line_pixels = self.render_lines(row_start);
        let line_overlap = self.overlap_with_last(row_start, line_pixels);
        let top = row_start * w;
        let radii = [
            self.cfg.coarse_contrast_radius_px,
            self.cfg.fine_contrast_radius_px,
        ];
        let luts = (&self.coarse_lut[..], &self.fine_lut[..]);
        let [lines_h, lines_v] = &self.lines;
        let [dist_h, dist_v] = &mut self.dist2_of;
        let [scratch_h, scratch_v] = &mut self.scratch;
        let [coarse_h, coarse_v] = &mut maps.coarse;
        let [fine_h, fine_v] = &mut maps.fine;
        let (width, height) = (self.width, self.height);
        rayon::join(
            || {
                class_maps(
                    lines_h, dist_h, coarse_h, fine_h, scratch_h, luts, radii, width, height,
                    row_start,
                )
            },
            || {
                class_maps(
                    lines_v, dist_v, coarse_v, fine_v, scratch_v, luts, radii, width, height,
                    row_start,
                )
            },
        );
        self.dist2[..top].fill(1e20);
        let [dh, dv] = &self.dist2_of;
        for ((o, &a), &b) in self.dist2[top..].iter_mut().zip(&dh[top..]).zip(&dv[top..]) {
            *o = a.min(b);
        }
        Ok(ImageStats {
            segments_detected,
            segments_kept: self.segments.len(),
            line_pixels,
            line_overlap,
        })
    }

    /// [`ImageStats::line_overlap`], and this image's line pixels kept for the next.
    fn overlap_with_last(&mut self, row_start: usize, line_pixels: usize) -> f32 {
        let top = row_start * self.width;
        let [h, v] = &self.lines;
        let mut shared = 0usize;
        for ((p, &a), &b) in self.prev_lines[top..]
            .iter_mut()
            .zip(&h[top..])
            .zip(&v[top..])
        {
            let on = a | b;
            shared += (on & *p) as usize;
            *p = on;
        }
        self.prev_lines[..top].fill(0);
        shared as f32 / line_pixels.max(1) as f32
    }

    fn fill_gray(&mut self, image: &ImageView<'_>) {
        match &mut self.undistort {
            None => fill_gray(image, self.width, self.height, &mut self.gray),
            Some((map, raw)) => {
                fill_gray(image, self.raw_size.0, self.raw_size.1, raw);
                map.remap(raw, &mut self.gray);
            }
        }
    }

    /// Rasterise the kept segments, one sample per half pixel along each, into the line image of each
    /// orientation class the segment belongs to. Returns the line pixels of both together.
    fn render_lines(&mut self, row_start: usize) -> usize {
        let top = row_start * self.width;
        for l in &mut self.lines {
            l[top..].fill(0);
        }
        let (w, h) = (self.width as i64, self.height as i64);
        let y_min = row_start as i64;
        // |sin| of the segment's angle to the horizontal: at most `h_max` for the horizontal class,
        // at least `v_min` for the vertical one.
        let overlap = self.cfg.orientation_overlap_deg.clamp(0.0, 45.0);
        let h_max = (45.0 + overlap).to_radians().sin();
        let v_min = (45.0 - overlap).to_radians().sin();
        let mut count = 0;
        for s in &self.segments {
            let (dx, dy) = (s[2] - s[0], s[3] - s[1]);
            let len = (dx * dx + dy * dy).sqrt();
            let sin = if len > 0.0 { dy.abs() / len } else { 0.0 };
            let classes = [sin <= h_max + 1e-6, sin >= v_min - 1e-6];
            let n = (len * 2.0).ceil() as usize + 1;
            for i in 0..=n {
                let t = i as f32 / n as f32;
                let x = (s[0] + t * dx).round() as i64;
                let y = (s[1] + t * dy).round() as i64;
                if x >= 0 && y >= y_min && x < w && y < h {
                    let idx = (y * w + x) as usize;
                    if self.lines[0][idx] == 0 && self.lines[1][idx] == 0 {
                        count += 1;
                    }
                    for (class, on) in classes.iter().enumerate() {
                        if *on {
                            self.lines[class][idx] = 1;
                        }
                    }
                }
            }
        }
        count
    }

    /// Exact squared Euclidean distance to the nearest line pixel (Felzenszwalb & Huttenlocher's
    /// lower envelope of parabolas, once along columns and once along rows).
    #[cfg(test)]
    fn distance_transform(&mut self, class: usize, row_start: usize) {
        distance_transform(
            &self.lines[class],
            &mut self.dist2_of[class],
            &mut self.scratch[class],
            self.width,
            self.height,
            row_start,
        );
    }
}

/// An image's grayscale into `out` (`w × h`).
fn fill_gray(image: &ImageView<'_>, w: usize, h: usize, out: &mut [u8]) {
    for y in 0..h {
        let row = &image.data[y * image.stride..];
        let out = &mut out[y * w..(y + 1) * w];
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

/// Whether more than a quarter of a segment lies within reach of the view's region without pixels: the
/// edge of the black border is a strong gradient, not a line of the scene. A real line that runs into
/// the border keeps most of its length.
fn along_no_pixels(map: &Undistortion, s: [f32; 4]) -> bool {
    let (dx, dy) = (s[2] - s[0], s[3] - s[1]);
    let n = ((dx * dx + dy * dy).sqrt() / 2.0).ceil().max(1.0) as usize;
    let near = (0..=n)
        .filter(|&i| {
            let t = i as f32 / n as f32;
            map.near_invalid(s[0] + t * dx, s[1] + t * dy)
        })
        .count();
    4 * near > n + 1
}

/// One orientation class below `row_start`: the exact distance transform of its line image, then its
/// coarse and fine maps (fall-off by look-up, less the local box mean).
#[allow(clippy::too_many_arguments)]
fn class_maps(
    lines: &[u8],
    dist2: &mut [f32],
    coarse: &mut ScoreMap,
    fine: &mut ScoreMap,
    scratch: &mut ClassScratch,
    (coarse_lut, fine_lut): (&[f32], &[f32]),
    radii: [usize; 2],
    w: usize,
    height: usize,
    row_start: usize,
) {
    distance_transform(lines, dist2, scratch, w, height, row_start);
    let top = row_start * w;
    let rows = height - row_start;
    let [work_c, work_f] = &mut scratch.map_f32;
    let (work_c, work_f) = (&mut work_c[top..height * w], &mut work_f[top..height * w]);
    // Through i32, not usize: one conversion instruction instead of a branchy sequence (2³¹ and
    // beyond saturate, past the table like the usize did).
    for ((c, f), &d2) in work_c.iter_mut().zip(work_f.iter_mut()).zip(&dist2[top..]) {
        let k = d2 as i32 as usize;
        (*c, *f) = if k < coarse_lut.len() {
            (coarse_lut[k], fine_lut[k])
        } else {
            (0.0, 0.0)
        };
    }
    for (map, work, r) in [(coarse, work_c, radii[0]), (fine, work_f, radii[1])] {
        map.data[..top].fill(0);
        let out = &mut map.data[top..];
        subtract_local_mean(
            &mut scratch.box_tmp,
            &mut scratch.col_buf,
            &mut scratch.box_inv_w,
            &mut scratch.row_out,
            w,
            rows,
            work,
            r,
            |y, row| {
                for (q, &v) in out[y * w..(y + 1) * w].iter_mut().zip(row) {
                    *q = quantize(v);
                }
            },
        );
    }
}

/// Squared Euclidean distance (px²) of every pixel below `row_start` to the nearest line pixel below
/// it (Felzenszwalb–Huttenlocher).
fn distance_transform(
    lines: &[u8],
    dist2: &mut [f32],
    scratch: &mut ClassScratch,
    w: usize,
    height: usize,
    row_start: usize,
) {
    let h = height - row_start;
    let top = row_start * w;
    let inf = 1e20f32;
    // Vertical pass. For a binary image Felzenszwalb–Huttenlocher's first 1-D pass is the squared
    // distance to the nearest line pixel of the same column: two row-major sweeps give it exactly,
    // without walking the image column by column (strided, cache-hostile).
    let (lines, d) = (&lines[top..], &mut dist2[top..]);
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
    for v in d[..h * w].iter_mut() {
        *v = if *v >= 1e19 { inf } else { *v * *v };
    }
    // Horizontal pass: the exact 1-D transform of each row.
    for y in 0..h {
        let row = &mut d[y * w..(y + 1) * w];
        scratch.col_buf[..w].copy_from_slice(row);
        edt_1d(
            &scratch.col_buf[..w],
            &mut scratch.env_out[..w],
            &mut scratch.env_v,
            &mut scratch.env_h,
            &mut scratch.env_z,
        );
        row.copy_from_slice(&scratch.env_out[..w]);
    }
}

/// `max(0, map − box_mean_r(map))` over a `w × h` map, the box clipped at the borders, handed to
/// `emit` row by row (`emit(y, row)`): a running sum along each row into `tmp`, then one down the
/// columns, kept in `col` (exact box means up to f32 rounding, O(pixels), row-major and
/// vectorisable). `inv_w` and `row` are scratch of `w`.
#[allow(clippy::too_many_arguments)]
fn subtract_local_mean(
    tmp: &mut [f32],
    col: &mut [f32],
    inv_w: &mut [f32],
    row: &mut [f32],
    w: usize,
    h: usize,
    map: &[f32],
    r: usize,
    mut emit: impl FnMut(usize, &[f32]),
) {
    if w == 0 || h == 0 {
        return;
    }
    if r == 0 {
        for y in 0..h {
            emit(y, &map[y * w..(y + 1) * w]);
        }
        return;
    }
    // The running sum along a row is one chain of dependent additions; four rows at a time, the
    // four chains overlap (the same additions in the same order per row, so the same sums).
    const ROWS: usize = 4;
    let mut y = 0;
    while y < h {
        let n = ROWS.min(h - y);
        let rows = &map[y * w..(y + n) * w];
        let out = &mut tmp[y * w..(y + n) * w];
        let mut acc = [0.0f32; ROWS];
        for (j, a) in acc.iter_mut().enumerate().take(n) {
            *a = rows[j * w..j * w + r.min(w)].iter().sum();
        }
        for x in 0..w {
            for (j, a) in acc.iter_mut().enumerate().take(n) {
                let row = &rows[j * w..(j + 1) * w];
                if x + r < w {
                    *a += row[x + r];
                }
                if x > r {
                    *a -= row[x - r - 1];
                }
                out[j * w + x] = *a;
            }
        }
        y += n;
    }
    let (col, inv_w) = (&mut col[..w], &mut inv_w[..w]);
    for (x, v) in inv_w.iter_mut().enumerate() {
        *v = 1.0 / ((x + r + 1).min(w) - x.saturating_sub(r)) as f32;
    }
    col.fill(0.0);
    for y in 0..r.min(h) {
        for (c, &t) in col.iter_mut().zip(&tmp[y * w..(y + 1) * w]) {
            *c += t;
        }
    }
    for y in 0..h {
        if y + r < h {
            for (c, &t) in col.iter_mut().zip(&tmp[(y + r) * w..(y + r + 1) * w]) {
                *c += t;
            }
        }
        if y > r {
            for (c, &t) in col.iter_mut().zip(&tmp[(y - r - 1) * w..(y - r) * w]) {
                *c -= t;
            }
        }
        let inv_h = 1.0 / ((y + r + 1).min(h) - y.saturating_sub(r)) as f32;
        let cells = map[y * w..(y + 1) * w]
            .iter()
            .zip(col.iter())
            .zip(inv_w.iter());
        for (o, ((&v, &c), &iw)) in row[..w].iter_mut().zip(cells) {
            *o = (v - c * iw * inv_h).max(0.0);
        }
        emit(y, &row[..w]);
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

/// One-dimensional squared distance transform of sampled function `f` into `d`. `f` holds the
/// squared distances down the columns, integers (or ≥ 1e19 where a column has no line pixel), so
/// the lower envelope of the parabolas is built in integers: each intersection kept as a fraction
/// and compared by cross-multiplying, where the float version divided at every comparison (the
/// division's latency was the envelope's). Both give the exact transform: where a float
/// intersection and its fraction order differently around a pixel, the two parabolas meet within
/// a rounding error of it, and their values there are the same integer.
fn edt_1d(f: &[f32], d: &mut [f32], v: &mut [usize], hv: &mut [i64], z: &mut [(i64, i64)]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    // Skip columns with no finite sample: their distance stays "infinite".
    let Some(first) = f.iter().position(|&x| x < 1e19) else {
        d.fill(1e20);
        return;
    };
    // Each parabola's `f(p) + p²` is kept with it instead of made again at every comparison.
    let h = |q: usize| f[q] as i64 + (q * q) as i64;
    // Intersections as (numerator, denominator ≥ 0); ∓∞ with a zero denominator.
    const NEG_INF: (i64, i64) = (-1, 0);
    const POS_INF: (i64, i64) = (1, 0);
    let mut k = 0usize;
    v[0] = first;
    hv[0] = h(first);
    z[0] = NEG_INF;
    z[1] = POS_INF;
    for (q, &fq) in f.iter().enumerate().skip(first + 1) {
        if fq >= 1e19 {
            continue;
        }
        let hq = h(q);
        loop {
            // The intersection with parabola k, s = num / den (den > 0: v[k] < q); s ≤ z[k].
            let (num, den) = (hq - hv[k], 2 * (q - v[k]) as i64);
            let (zn, zd) = z[k];
            let below = num * zd <= zn * den;
            if below && k > 0 {
                k -= 1;
                continue;
            }
            if below {
                // k == 0 and the new parabola dominates everywhere.
                v[0] = q;
                hv[0] = hq;
                z[0] = NEG_INF;
                z[1] = POS_INF;
            } else {
                k += 1;
                v[k] = q;
                hv[k] = hq;
                z[k] = (num, den);
                z[k + 1] = POS_INF;
            }
            break;
        }
    }
    // Indices go to floats through u32 (one conversion instruction; from usize it is a branchy
    // sequence).
    let at = |q: usize| q as u32 as f32;
    let mut k = 0usize;
    for (q, dq) in d.iter_mut().enumerate() {
        // z[k + 1] < q.
        while z[k + 1].0 < q as i64 * z[k + 1].1 {
            k += 1;
        }
        let p = v[k];
        let diff = at(q) - at(p);
        *dq = diff * diff + f[p];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_values_round_to_the_nearest_step_and_clamp() {
        let mut map = ScoreMap::new(4, 1);
        for (v, want) in [
            (0.0, 0),
            (1.0, 65535),
            (-0.3, 0),
            (7.0, 65535),
            (f32::NAN, 0),
        ] {
            map.set(0, v);
            assert_eq!(map.data[0], want, "{v}");
        }
        // Every step, and just inside half a step either side of it.
        for q in 0..=65535u32 {
            for off in [-0.49f32, 0.0, 0.49] {
                let v = (q as f32 + off) / 65535.0;
                if !(0.0..=1.0).contains(&v) {
                    continue;
                }
                map.set(1, v);
                assert_eq!(map.data[1] as u32, q, "{v}");
                let stored = map.data[1] as f32 * UNIT;
                assert!((stored - v).abs() <= 0.5 / 65535.0 + 1e-7, "{v}");
            }
        }
    }

    #[test]
    fn sample_n_equals_sample_inside_outside_and_on_the_border() {
        let mut map = ScoreMap::new(7, 5);
        for i in 0..7 * 5 {
            map.set(i, (i as f32 * 0.37).sin().abs());
        }
        let pts = [
            (0.5, 0.25),
            (5.99, 3.99),
            (6.0, 2.0),
            (2.5, 4.0),
            (-0.01, 1.0),
            (3.25, 1.75),
            (f32::NAN, 1.0),
            (1.0, f32::INFINITY),
        ];
        // `sample_n` over the points, each value checked against `sample` bit for bit.
        fn same<const N: usize>(map: &ScoreMap, pts: &[(f32, f32)]) -> [f32; N] {
            let us: [f32; N] = std::array::from_fn(|k| pts[k].0);
            let vs: [f32; N] = std::array::from_fn(|k| pts[k].1);
            let mut out = [f32::NAN; N];
            map.sample_n(&us, &vs, &mut out);
            for (k, &(u, v)) in pts.iter().enumerate() {
                let want = map.sample(u, v);
                assert_eq!(out[k].to_bits(), want.to_bits(), "at ({u}, {v})");
            }
            out
        }
        let out: [f32; 8] = same(&map, &pts);
        assert!(out[0] > 0.0 && out[5] > 0.0, "inside points read the map");
        let (us, vs) = (pts.map(|p| p.0), pts.map(|p| p.1));
        let mut out = [1.0f32; 8];
        ScoreMap::empty().sample_n(&us, &vs, &mut out);
        assert_eq!(out, [0.0; 8]);
        // Every quarter pixel (the halves are where rounding to nearest ties), each integer and
        // the float just below it, across the map and past its edges.
        let mut coords: Vec<f32> = (-4..=28).map(|q| q as f32 * 0.25).collect();
        coords.extend((0..=7).flat_map(|i| [i as f32, (i as f32).next_down()]));
        let mut grid: Vec<(f32, f32)> = Vec::new();
        for &u in &coords {
            for &v in &coords {
                grid.push((u, v));
            }
        }
        for chunk in grid.chunks_exact(16) {
            let _: [f32; 16] = same(&map, chunk);
        }
    }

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
            f.lines[0][i] = 1;
        }
        f.distance_transform(0, 0);
        let want = brute(&f.lines[0], w, h);
        for (i, (got, want)) in f.dist2_of[0].iter().zip(&want).enumerate() {
            assert!((got - want).abs() < 1e-3, "pixel {i}: {got} vs {want}");
        }
    }

    #[test]
    fn edt_is_exact_bit_for_bit_at_camera_width() {
        // KITTI's width, where intersections lie up to 1,242 px apart; sparse and dense line
        // images, short runs along rows (as rendered segments are) and single pixels.
        let (w, h) = (1242, 9);
        let mut f = ImageFeatures::new(w as u32, h as u32, ImageConfig::default());
        let mut seed = 99u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize
        };
        for (pixels, run) in [(3, 1), (40, 1), (25, 6), (400, 1), (120, 9)] {
            f.lines[0].fill(0);
            for _ in 0..pixels {
                let (x, y) = (next() % w, next() % h);
                for dx in 0..run {
                    f.lines[0][y * w + (x + dx).min(w - 1)] = 1;
                }
            }
            f.distance_transform(0, 0);
            let want = brute(&f.lines[0], w, h);
            for (i, (got, want)) in f.dist2_of[0].iter().zip(&want).enumerate() {
                assert_eq!(got.to_bits(), want.to_bits(), "{pixels} × {run}: pixel {i}");
            }
        }
    }

    #[test]
    fn edt_below_a_start_row_is_exact() {
        let (w, h, start) = (31, 29, 9);
        let mut f = ImageFeatures::new(w as u32, h as u32, ImageConfig::default());
        // Stale lines above the start row (an earlier frame's) must not count.
        f.lines[0][2 * w + 5] = 1;
        for i in [start * w + 3, 14 * w + 20, 28 * w + 30, 17 * w] {
            f.lines[0][i] = 1;
        }
        let mut only_below = f.lines[0].clone();
        only_below[..start * w].fill(0);
        f.distance_transform(0, start);
        let want = brute(&only_below, w, h);
        let below = f.dist2_of[0][start * w..].iter().zip(&want[start * w..]);
        for (i, (got, want)) in below.enumerate() {
            assert!(
                (got - want).abs() < 1e-3,
                "pixel {i} below the start: {got} vs {want}"
            );
        }
    }

    #[test]
    fn local_mean_subtraction_matches_a_brute_force_box() {
        let (w, h, r) = (23, 17, 4);
        let map: Vec<f32> = (0..w * h)
            .map(|i| ((i * 7919) % 101) as f32 / 100.0)
            .collect();
        let mut got = vec![f32::NAN; w * h];
        let (mut tmp, mut col, mut inv) = (vec![0.0; w * h], vec![0.0; w], vec![0.0; w]);
        let mut row = vec![0.0; w];
        let emit = |y: usize, r: &[f32]| got[y * w..(y + 1) * w].copy_from_slice(r);
        subtract_local_mean(&mut tmp, &mut col, &mut inv, &mut row, w, h, &map, r, emit);
        for y in 0..h {
            for x in 0..w {
                let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
                let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
                let sum: f32 = (y0..y1)
                    .flat_map(|yy| (x0..x1).map(move |xx| (yy, xx)))
                    .map(|(yy, xx)| map[yy * w + xx])
                    .sum();
                let mean = sum / ((y1 - y0) * (x1 - x0)) as f32;
                let want = (map[y * w + x] - mean).max(0.0);
                assert!((got[y * w + x] - want).abs() < 1e-5, "({x}, {y})");
            }
        }
    }

    /// A 200 × 120 image of a bright rectangle (`rows` × columns 50..150) on dark ground, processed
    /// with the default configuration.
    fn rectangle_processed(rows: std::ops::Range<u32>) -> (ImageFeatures, ScoreMaps, ImageStats) {
        let (w, h) = (200u32, 120u32);
        let mut img = vec![30u8; (w * h) as usize];
        for y in rows {
            for x in 50..150 {
                img[(y * w + x) as usize] = 200;
            }
        }
        let mut f = ImageFeatures::new(w, h, ImageConfig::default());
        let mut maps = ScoreMaps::new(w as usize, h as usize);
        let view = ImageView {
            width: w,
            height: h,
            stride: w as usize,
            format: PixelFormat::Gray8,
            data: &img,
        };
        let stats = f.process(&view, 0, &mut maps).expect("valid image");
        (f, maps, stats)
    }

    #[test]
    fn maps_peak_on_a_detected_edge() {
        // A bright rectangle on dark ground: LSD must find its four sides.
        let (_, maps, stats) = rectangle_processed(30..90);
        assert!(stats.segments_kept >= 4, "{stats:?}");
        // The vertical edge between x=49 and x=50 sits at x = 49.5: on the vertical class's map, and
        // not on the horizontal class's (its nearest horizontal side is 30 px away).
        let (fh, fv) = (&maps.fine[HORIZONTAL], &maps.fine[VERTICAL]);
        let on = fv.sample(49.5, 60.0);
        let off = fv.sample(60.0, 60.0);
        assert!(on > 0.7, "on-edge fine score {on}");
        assert!(off < 0.01, "off-edge fine score {off}");
        assert!(
            fh.sample(49.5, 60.0) < 0.01,
            "a vertical edge on the horizontal map"
        );
        // The top side (y = 29.5) is on the horizontal map only.
        assert!(fh.sample(100.0, 29.5) > 0.7 && fv.sample(100.0, 29.5) < 0.01);
        let c = &maps.coarse[VERTICAL];
        assert!(c.sample(60.0, 60.0) > off, "coarse map is wider than fine");
    }

    #[test]
    fn a_line_across_the_detection_bands_scores_along_its_whole_length() {
        // LSD runs on the upper and the lower half of the rows apart: the rectangle's vertical
        // sides cross the split at row 60, and each comes as two segments that overlap there.
        let (f, maps, _) = rectangle_processed(20..100);
        let left: Vec<_> = f
            .segments()
            .iter()
            .filter(|s| (s[0] - 49.5).abs() < 1.0 && (s[2] - 49.5).abs() < 1.0)
            .map(|s| (s[1].min(s[3]), s[1].max(s[3])))
            .collect();
        assert_eq!(left.len(), 2, "{:?}", f.segments());
        assert!(left[0].1 >= left[1].0, "a gap between {left:?}");
        let fv = &maps.fine[VERTICAL];
        for y in 24..96 {
            let on = fv.sample(49.5, y as f32);
            assert!(on > 0.7, "row {y}: fine score {on} on the side ({left:?})");
        }
    }

    #[test]
    fn rejects_wrong_size_and_short_buffer() {
        let mut f = ImageFeatures::new(10, 10, ImageConfig::default());
        let mut maps = ScoreMaps::new(10, 10);
        let buf = vec![0u8; 50];
        let v = ImageView {
            width: 10,
            height: 10,
            stride: 10,
            format: PixelFormat::Gray8,
            data: &buf,
        };
        assert!(matches!(
            f.process(&v, 0, &mut maps),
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
            f.process(&v, 0, &mut maps),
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
        // Each configured scale, and the coarse detail of the default one (LSD at 0.5).
        for (scale, detail) in [
            (1.0, Detail::Full),
            (0.8, Detail::Full),
            (0.6, Detail::Full),
            (0.8, Detail::Coarse),
        ] {
            let cfg = ImageConfig {
                lsd_scale: scale,
                equalize: false,
                ..ImageConfig::default()
            };
            let mut f = ImageFeatures::new(w, h, cfg);
            f.set_detail(detail);
            let mut maps = ScoreMaps::new(w as usize, h as usize);
            let view = ImageView {
                width: w,
                height: h,
                stride: w as usize,
                format: PixelFormat::Gray8,
                data: &img,
            };
            f.process(&view, 0, &mut maps).expect("valid image");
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
            eprintln!(
                "scale {scale} {detail:?}: vertical x {vertical:?}, horizontal y {horizontal:?}"
            );
            for (found, edges) in [(&vertical, [59.5f32, 179.5]), (&horizontal, [39.5, 119.5])] {
                for e in edges {
                    let best = found.iter().map(|x| (x - e).abs()).fold(f32::MAX, f32::min);
                    assert!(
                        best < 0.1,
                        "scale {scale} {detail:?}: nearest segment {best:.2} px from the edge at {e}"
                    );
                }
            }
        }
    }
}
