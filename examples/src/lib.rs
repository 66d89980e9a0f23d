//! What the examples share.

use anyhow::Result;
use calib_core::{Estimator, FrameReport, ScanView};
use calib_datasets::FrameSource;

/// Frame `j` of `source` through `est`, its sequence number the frame's index.
pub fn feed(est: &mut Estimator, source: &FrameSource, j: usize) -> Result<FrameReport> {
    let f = source.load(j)?;
    Ok(est.update(
        &f.image.view(),
        &ScanView::new(&f.scan),
        f.stamp_s,
        j as u64,
    )?)
}
