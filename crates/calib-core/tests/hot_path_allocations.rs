//! After warm-up, none of the three stages allocates: image (LSD, distance transforms, maps), LiDAR
//! (features, NDT, local map) and search (with the refinement climb run between frames).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use calib_core::geometry::{Delta, perturb};
use calib_core::{Estimator, EstimatorConfig, ScanView};
use calib_datasets::SyntheticWorld;

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
#[allow(unsafe_code)] // A counting allocator is the one place a test needs unsafe.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn no_stage_allocates_after_warm_up() {
    // The estimator runs on a worker of its pool (as in the daemon): jobs injected into a pool from
    // outside go through rayon's injector queue, which allocates a block every few dozen jobs.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("pool");
    pool.install(run_frames);
}

fn run_frames() {
    let world = SyntheticWorld::new(4);
    let frames: Vec<_> = (0..10).map(|i| world.frame(i)).collect();
    // Off the truth, so that a correction is made and the refinement climbs after it.
    let start = perturb(
        &world.t_cam_lidar,
        &Delta::new(0.012, -0.015, 0.01, 0.0, 0.0, 0.0),
    );
    let mut est = Estimator::new(EstimatorConfig::default(), world.intrinsics, start);
    let mut climbed_ahead = 0;
    let mut lidar_allocs = Vec::new();
    let mut search_allocs = Vec::new();
    let mut image_allocs = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let a0 = ALLOCS.load(Ordering::Relaxed);
        let image = est.prepare_image(&f.image.view()).expect("image");
        let a1 = ALLOCS.load(Ordering::Relaxed);
        let (lidar, local_map) = est
            .prepare_lidar(&ScanView::new(&f.scan), f.stamp_s)
            .expect("scan");
        let a2 = ALLOCS.load(Ordering::Relaxed);
        let rep = est.search(
            i as u64,
            calib_core::Prepared {
                image,
                lidar,
                local_map,
            },
        );
        est.refine_ahead();
        if i >= 4 {
            climbed_ahead += rep.climbed_ahead as usize;
        }
        let a3 = ALLOCS.load(Ordering::Relaxed);
        image_allocs.push(a1 - a0);
        lidar_allocs.push(a2 - a1);
        search_allocs.push(a3 - a2);
    }
    eprintln!(
        "allocations per frame: image {image_allocs:?}, lidar {lidar_allocs:?}, search {search_allocs:?}"
    );
    assert!(
        climbed_ahead > 0,
        "no refinement climbed ahead after warm-up: its allocations were not measured"
    );
    // Frames 0–3 fill the window and the local map; from then on nothing may allocate.
    assert!(
        lidar_allocs[4..].iter().all(|&n| n == 0),
        "LiDAR stage allocates: {lidar_allocs:?}"
    );
    assert!(
        search_allocs[4..].iter().all(|&n| n == 0),
        "search stage allocates: {search_allocs:?}"
    );
    assert!(
        image_allocs[4..].iter().all(|&n| n == 0),
        "image stage allocates: {image_allocs:?}"
    );
}
