//! NDT between consecutive synthetic scans recovers the 1 m the vehicle drove.
use calib_core::geometry::Pose;
use calib_core::ndt::{Ndt, NdtConfig};
use calib_datasets::SyntheticWorld;

#[test]
fn consecutive_synthetic_scans_register_to_the_driven_metre() {
    let w = SyntheticWorld::new(1);
    let (a, b) = (w.frame(4), w.frame(5));
    let mut ndt = Ndt::new(NdtConfig::default());
    ndt.set_target(&a.scan);
    let r = ndt.align(&b.scan, &Pose::identity()).expect("registers");
    let t = r.transform.translation.vector;
    // Scan b was taken 1 m further along x: its points map into a's frame by +1 m.
    assert!(
        (t.x - 1.0).abs() < 0.1 && t.y.abs() < 0.1 && t.z.abs() < 0.1,
        "motion {t:?}, {r:?}"
    );
}
