//! DRIFT.json: a simulated physical mount drift.
//!
//! `{"events": [{"frame": 0, "D": [16 numbers, row-major 4×4]}, …]}`. From event frame `f` on, the
//! true extrinsic is `D · T_calib`. The evaluator realises it by moving every LiDAR point by
//! `T_calib⁻¹ · D⁻¹ · T_calib` before the estimator sees it; the estimator is never told `D`.

use std::path::Path;

use calib_core::geometry::{Delta, Pose, delta_pose, pose_from_row_major, pose_to_row_major};
use serde::{Deserialize, Serialize};

use crate::error::ReadError;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct EventJson {
    frame: u64,
    #[serde(rename = "D")]
    d: Vec<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct DriftJson {
    events: Vec<EventJson>,
}

/// A parsed, validated drift schedule.
#[derive(Clone, Debug, PartialEq)]
pub struct Drift {
    /// `(frame, D)`, sorted by frame, frames unique.
    pub events: Vec<(u64, Pose)>,
}

impl Drift {
    /// No drift at all.
    pub fn none() -> Self {
        Drift { events: Vec::new() }
    }

    pub fn read(path: &Path) -> Result<Self, ReadError> {
        let text = std::fs::read_to_string(path).map_err(|e| ReadError::io(path, e))?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Self, ReadError> {
        let raw: DriftJson = serde_json::from_str(text)
            .map_err(|e| ReadError::at_line(path, e.line(), e.to_string()))?;
        let mut events = Vec::with_capacity(raw.events.len());
        for (i, ev) in raw.events.iter().enumerate() {
            let arr: [f64; 16] = ev.d.as_slice().try_into().map_err(|_| {
                ReadError::format(
                    path,
                    format!(
                        "event {i} (frame {}): D has {} numbers, expected 16",
                        ev.frame,
                        ev.d.len()
                    ),
                )
            })?;
            let pose = pose_from_row_major(&arr).ok_or_else(|| {
                ReadError::format(
                    path,
                    format!(
                        "event {i} (frame {}): D is not a finite rigid transform",
                        ev.frame
                    ),
                )
            })?;
            events.push((ev.frame, pose));
        }
        events.sort_by_key(|e| e.0);
        if let Some(w) = events.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(ReadError::format(
                path,
                format!("two events at frame {}", w[0].0),
            ));
        }
        Ok(Drift { events })
    }

    /// `D` in force at `frame` (identity before the first event).
    pub fn at(&self, frame: u64) -> Pose {
        self.events
            .iter()
            .rev()
            .find(|e| e.0 <= frame)
            .map_or(Pose::identity(), |e| e.1)
    }

    pub fn to_json(&self) -> String {
        let raw = DriftJson {
            events: self
                .events
                .iter()
                .map(|(f, d)| EventJson {
                    frame: *f,
                    d: pose_to_row_major(d).to_vec(),
                })
                .collect(),
        };
        serde_json::to_string_pretty(&raw).unwrap_or_default()
    }

    /// The paper's KITTI protocol as every tool runs it (`--paper-drift SEED`): 1° about each axis and
    /// 5 cm at frame 0, then 0.5° more about each axis every 10 frames.
    pub fn paper(seed: u64, frames: u64) -> Self {
        Self::paper_protocol(seed, frames, 1.0, 0.05, 0.5, 10)
    }

    /// The drift a tool was asked for: a DRIFT.json file, else the paper's protocol with a seed, else
    /// none.
    pub fn select(
        file: Option<&Path>,
        paper_seed: Option<u64>,
        frames: u64,
    ) -> Result<Self, ReadError> {
        match (file, paper_seed) {
            (Some(p), _) => Self::read(p),
            (None, Some(seed)) => Ok(Self::paper(seed, frames)),
            (None, None) => Ok(Self::none()),
        }
    }

    /// The paper's protocol: at frame 0, `rot_deg` about each camera axis with random signs plus a
    /// translation of `trans_m` in a random direction; then every `every` frames another `step_deg`
    /// about each axis with fresh random signs, accumulating, up to frame `frames`.
    pub fn paper_protocol(
        seed: u64,
        frames: u64,
        rot_deg: f64,
        trans_m: f64,
        step_deg: f64,
        every: u64,
    ) -> Self {
        let mut rng = SplitMix(seed);
        let mut d = protocol_start(&mut rng, rot_deg, trans_m);
        let mut events = vec![(0, d)];
        let mut f = every;
        while every > 0 && f < frames {
            let s = step_deg.to_radians();
            let mut sign = || if rng.next_u64() & 1 == 0 { 1.0 } else { -1.0 };
            let step = delta_pose(&Delta::new(
                sign() * s,
                sign() * s,
                sign() * s,
                0.0,
                0.0,
                0.0,
            ));
            d = step * d;
            events.push((f, d));
            f += every;
        }
        Drift { events }
    }
}

impl Drift {
    /// Another schedule than the paper's, for checking what was not tuned on it
    /// (`--axis-drift SEED`): the paper's start (1° about each axis with random signs, 5 cm in a
    /// random direction), then every 10 frames 0.5° about one axis picked at random, with a random
    /// sign.
    pub fn one_axis_steps(seed: u64, frames: u64) -> Self {
        // A stream of its own: the same seed as a paper protocol gives another start.
        let mut rng = SplitMix(seed ^ 0xA5A5_0F0F_5A5A_F0F0);
        let sign = |rng: &mut SplitMix| if rng.next_u64() & 1 == 0 { 1.0 } else { -1.0 };
        let mut d = protocol_start(&mut rng, 1.0, 0.05);
        let mut events = vec![(0, d)];
        let mut f = 10;
        while f < frames {
            let mut w = [0.0; 3];
            w[(rng.next_u64() % 3) as usize] = sign(&mut rng) * 0.5f64.to_radians();
            d = delta_pose(&Delta::new(w[0], w[1], w[2], 0.0, 0.0, 0.0)) * d;
            events.push((f, d));
            f += 10;
        }
        Drift { events }
    }
}

/// The protocols' start: `rot_deg` about each camera axis with random signs, and `trans_m` in a
/// random direction.
fn protocol_start(rng: &mut SplitMix, rot_deg: f64, trans_m: f64) -> Pose {
    let r = rot_deg.to_radians();
    let mut sign = || if rng.next_u64() & 1 == 0 { 1.0 } else { -1.0 };
    let (s0, s1, s2) = (sign(), sign(), sign());
    let mut dir = nalgebra::Vector3::new(0.0, 0.0, 0.0);
    while dir.norm() < 0.1 {
        dir = nalgebra::Vector3::new(rng.unit() - 0.5, rng.unit() - 0.5, rng.unit() - 0.5);
    }
    let t = dir.normalize() * trans_m;
    delta_pose(&Delta::new(s0 * r, s1 * r, s2 * r, t.x, t.y, t.z))
}

/// SplitMix64: a few lines of seeded randomness for the drift protocol and the synthetic world.
#[derive(Clone, Debug)]
pub struct SplitMix(pub u64);

impl SplitMix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(1e-12);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Move LiDAR points so that the true extrinsic becomes `D · T_calib`: `p' = T_calib⁻¹ · D⁻¹ · T_calib · p`.
pub fn apply_drift(points: &mut [[f32; 4]], t_calib: &Pose, d: &Pose) {
    let m = DriftTransform::new(t_calib, d);
    for p in points.iter_mut() {
        *p = m.apply(*p);
    }
}

/// The per-point transform that realises a drift `D` on LiDAR points, `T_calib⁻¹ · D⁻¹ · T_calib`: the
/// offline evaluator and the replay producer both use it, so they feed identical points.
#[derive(Clone, Copy, Debug)]
pub struct DriftTransform {
    m: nalgebra::Matrix4<f64>,
}

impl DriftTransform {
    pub fn new(t_calib: &Pose, d: &Pose) -> Self {
        DriftTransform {
            m: (t_calib.inverse() * d.inverse() * t_calib).to_homogeneous(),
        }
    }

    /// Transform `x, y, z`; the intensity passes through.
    #[inline]
    pub fn apply(&self, p: [f32; 4]) -> [f32; 4] {
        let m = &self.m;
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        [
            (m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)] * z + m[(0, 3)]) as f32,
            (m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)] * z + m[(1, 3)]) as f32,
            (m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)] * z + m[(2, 3)]) as f32,
            p[3],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_roundtrip_and_lookup() {
        let d = Drift::paper(3, 40);
        assert_eq!(d.events.len(), 4);
        let back = Drift::parse(Path::new("d.json"), &d.to_json()).expect("roundtrip");
        assert_eq!(back.events.len(), 4);
        let close =
            |a: &Pose, b: &Pose| (a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-9;
        assert!(close(&back.at(15), &d.events[1].1));
        assert!(close(&back.at(0), &d.events[0].1));
        assert!(close(&back.at(39), &d.events[3].1));
    }

    #[test]
    fn errors_name_file_and_problem() {
        let p = Path::new("drift.json");
        let e = Drift::parse(p, "{\"events\": [{\"frame\": 0, \"D\": [1,2]}]}")
            .unwrap_err()
            .to_string();
        assert!(e.contains("drift.json") && e.contains("2 numbers"), "{e}");
        let e = Drift::parse(
            p,
            "{\"events\": [\n{\"frame\": 0, \"D\": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("line"), "{e}");
        let scaled = "{\"events\": [{\"frame\": 0, \"D\": [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}]}";
        assert!(
            Drift::parse(p, scaled)
                .unwrap_err()
                .to_string()
                .contains("rigid")
        );
    }

    #[test]
    fn drift_moves_the_true_extrinsic() {
        let t_calib = delta_pose(&Delta::new(0.1, -1.5, 1.6, 0.05, -0.08, -0.27));
        let d = delta_pose(&Delta::new(0.01, 0.02, -0.01, 0.03, 0.0, 0.01));
        let p = nalgebra::Point3::new(10.0, 2.0, -1.0);
        let mut pts = [[p.x as f32, p.y as f32, p.z as f32, 0.0]];
        apply_drift(&mut pts, &t_calib, &d);
        let moved = nalgebra::Point3::new(pts[0][0] as f64, pts[0][1] as f64, pts[0][2] as f64);
        // The old calibration now misplaces the point…
        assert!((t_calib * moved - t_calib * p).norm() > 0.01);
        // …and the true extrinsic D·T_calib maps the moved point exactly where T_calib mapped the original.
        let c = d * t_calib * moved;
        assert!((c - t_calib * p).norm() < 1e-4);
    }
}
