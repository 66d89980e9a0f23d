//! The own LSD (`calib_core::lsd`) against `lsdetect` 0.4.0, the implementation it replaced: the same
//! segments on real KITTI frames and on the synthetic street. Fails when the shared KITTI drive is
//! missing.

use std::path::Path;

use calib_core::lsd::{LineDetector, LineSegment};
use calib_datasets::{RawDrive, SyntheticWorld};

const MIN_LEN: f64 = 8.0;

fn gray(image: &calib_datasets::kitti::Image) -> Vec<u8> {
    match image.format {
        calib_core::PixelFormat::Gray8 => image.data.clone(),
        calib_core::PixelFormat::Rgb8 => image
            .data
            .chunks_exact(3)
            .map(|p| ((77 * p[0] as u32 + 150 * p[1] as u32 + 29 * p[2] as u32) >> 8) as u8)
            .collect(),
    }
}

/// Share of `a`'s segments with a segment of `b` whose endpoints are both within `tol` px (either
/// direction).
fn matched(a: &[[f64; 4]], b: &[[f64; 4]], tol: f64) -> f64 {
    let close = |p: &[f64; 4], q: &[f64; 4]| {
        let d = |x1: f64, y1: f64, x2: f64, y2: f64| ((x1 - x2).powi(2) + (y1 - y2).powi(2)).sqrt();
        let same = d(p[0], p[1], q[0], q[1]).max(d(p[2], p[3], q[2], q[3]));
        let flipped = d(p[0], p[1], q[2], q[3]).max(d(p[2], p[3], q[0], q[1]));
        same.min(flipped) <= tol
    };
    let hits = a.iter().filter(|p| b.iter().any(|q| close(p, q))).count();
    hits as f64 / a.len().max(1) as f64
}

fn compare(name: &str, img: &[u8], w: usize, h: usize) {
    let reference: Vec<[f64; 4]> = lsdetect::detect(img, w, h, 0.8)
        .expect("sized")
        .iter()
        .filter(|s| s.length() >= MIN_LEN)
        .map(|s| [s.x1, s.y1, s.x2, s.y2])
        .collect();
    let mut det = LineDetector::new(w, h, 0.8);
    let ours: Vec<[f64; 4]> = det
        .detect(img, w, h)
        .expect("sized")
        .iter()
        .filter(|s: &&LineSegment| s.length() as f64 >= MIN_LEN)
        .map(|s| [s.x1 as f64, s.y1 as f64, s.x2 as f64, s.y2 as f64])
        .collect();
    let (recall, precision) = (
        matched(&reference, &ours, 0.5),
        matched(&ours, &reference, 0.5),
    );
    eprintln!(
        "{name}: lsdetect {} segments, ours {}; {:.1} % of lsdetect's found, {:.1} % of ours in lsdetect's",
        reference.len(),
        ours.len(),
        100.0 * recall,
        100.0 * precision
    );
    assert!(reference.len() > 50, "{name}: too few segments to compare");
    assert!(
        recall > 0.95 && precision > 0.95,
        "{name}: {recall:.3} / {precision:.3}"
    );
}

#[test]
fn same_segments_as_lsdetect_on_kitti_and_the_synthetic_street() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/kitti/2011_09_26_drive_0013");
    let drive = RawDrive::open(&dir)
        .unwrap_or_else(|e| panic!("the shared KITTI drive is needed at {}: {e}", dir.display()));
    for i in [0usize, 17, 35] {
        let f = &drive.frames[i];
        let image = calib_datasets::kitti::read_png(&f.image).expect("KITTI png");
        compare(
            &format!("KITTI {}", f.stem),
            &gray(&image),
            image.width as usize,
            image.height as usize,
        );
    }
    let world = SyntheticWorld::new(2);
    let f = world.frame(3);
    compare(
        "synthetic",
        &gray(&f.image),
        f.image.width as usize,
        f.image.height as usize,
    );
}
