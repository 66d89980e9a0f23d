//! PCD clouds (`DATA ascii`, `binary`, `binary_compressed`) through the `pcd-rs` crate: fields found by
//! name, any `SIZE`/`TYPE`/`COUNT` PCL writes, other fields skipped.

use std::path::Path;

use pcd_rs::{DynReader, DynRecord, Field};

use crate::error::ReadError;

/// A cloud as read: points `[x, y, z, intensity]` (intensity 0 when the file has none), and the
/// per-point ring and time when the file has them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cloud {
    pub points: Vec<[f32; 4]>,
    pub ring: Option<Vec<u16>>,
    pub time_s: Option<Vec<f64>>,
}

/// A scan's points in the LiDAR stage's order, and when each was measured (seconds after the
/// earliest) when the source records it.
pub type TimedScan = (Vec<[f32; 4]>, Option<Vec<f32>>);

/// Names drivers give the per-point time (Ouster `t` in ns; Velodyne `time`, Hesai `timestamp`, in s).
pub(crate) const TIME_FIELDS: [&str; 3] = ["time", "timestamp", "t"];

pub fn read_pcd(path: &Path) -> Result<Cloud, ReadError> {
    let bad = |e: pcd_rs::Error| ReadError::format(path, format!("not a readable PCD: {e}"));
    let reader = DynReader::open(path).map_err(bad)?;
    // Records leave PCL's `_` padding fields out.
    let defs: Vec<(String, u64)> = reader
        .meta()
        .field_defs
        .iter()
        .filter(|d| !d.is_padding())
        .map(|d| (d.name.clone(), d.count))
        .collect();
    let find = |name: &str| defs.iter().position(|(n, _)| n == name);
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err(ReadError::format(
            path,
            format!(
                "FIELDS {} has no x, y and z",
                defs.iter()
                    .map(|(n, _)| n.as_str())
                    .collect::<Vec<_>>()
                    .join(" ")
            ),
        ));
    };
    let ii = find("intensity");
    let ir = find("ring");
    let it = TIME_FIELDS.iter().find_map(|n| find(n).map(|i| (i, *n)));
    let n = reader.meta().num_points as usize;
    let mut cloud = Cloud {
        points: Vec::with_capacity(n),
        ring: ir.map(|_| Vec::with_capacity(n)),
        time_s: it.map(|_| Vec::with_capacity(n)),
    };
    for (k, rec) in reader.enumerate() {
        let DynRecord(fields) =
            rec.map_err(|e| ReadError::format(path, format!("point {k}: {e}")))?;
        let value = |i: usize| first_value(&fields[i]);
        let p = [value(ix), value(iy), value(iz)];
        let intensity = ii.map_or(0.0, value);
        cloud
            .points
            .push([p[0] as f32, p[1] as f32, p[2] as f32, intensity as f32]);
        if let (Some(r), Some(rings)) = (ir, cloud.ring.as_mut()) {
            let v = value(r);
            if !(0.0..=u16::MAX as f64).contains(&v) {
                return Err(ReadError::format(path, format!("point {k}: ring {v}")));
            }
            rings.push(v as u16);
        }
        if let (Some((i, name)), Some(times)) = (it, cloud.time_s.as_mut()) {
            // Ouster's `t` counts nanoseconds, as an integer.
            let scale = if name == "t" && !matches!(fields[i], Field::F32(_) | Field::F64(_)) {
                1e-9
            } else {
                1.0
            };
            times.push(value(i) * scale);
        }
    }
    if cloud.points.len() != n {
        return Err(ReadError::format(
            path,
            format!("POINTS {n} but {} points read", cloud.points.len()),
        ));
    }
    Ok(cloud)
}

/// A field's first element as f64 (NaN for an empty one).
fn first_value(f: &Field) -> f64 {
    fn first<T: Copy + Into<f64>>(v: &[T]) -> f64 {
        v.first().map_or(f64::NAN, |&x| x.into())
    }
    match f {
        Field::I8(v) => first(v),
        Field::I16(v) => first(v),
        Field::I32(v) => first(v),
        Field::I64(v) => v.first().map_or(f64::NAN, |&x| x as f64),
        Field::U8(v) => first(v),
        Field::U16(v) => first(v),
        Field::U32(v) => first(v),
        Field::U64(v) => v.first().map_or(f64::NAN, |&x| x as f64),
        Field::F32(v) => first(v),
        Field::F64(v) => first(v),
    }
}

impl Cloud {
    /// The points in the order the LiDAR stage reads rings from: ring by ring, each in its sweep
    /// order (time when the file has it, else ascending azimuth, as KITTI's files), and their times
    /// when the file has them. A cloud without a ring field is left as it is: the stage finds its
    /// beams from elevation.
    pub fn into_scan_order(self) -> TimedScan {
        let times = self.time_s.as_deref().map(relative_times);
        let Some(ring) = &self.ring else {
            return (self.points, times);
        };
        let azimuth: Vec<f32> = self.points.iter().map(|p| p[1].atan2(p[0])).collect();
        let order = scan_order(ring, self.time_s.as_deref(), &azimuth);
        let times = times.map(|t| order.iter().map(|&i| t[i]).collect());
        (order.into_iter().map(|i| self.points[i]).collect(), times)
    }
}

/// Times as `f32` seconds after the earliest: an absolute stamp (Hesai's, 1.7e9 s) keeps its
/// microseconds only as a difference.
pub fn relative_times(t: &[f64]) -> Vec<f32> {
    let t0 = t.iter().copied().fold(f64::INFINITY, f64::min);
    t.iter().map(|&t| (t - t0) as f32).collect()
}

/// The indices of a cloud's points ring by ring, each ring in its sweep order: by time when there
/// is one, else by ascending azimuth (as KITTI's files).
pub fn scan_order(ring: &[u16], time_s: Option<&[f64]>, azimuth: &[f32]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..ring.len()).collect();
    match time_s {
        Some(t) => idx.sort_by(|&a, &b| ring[a].cmp(&ring[b]).then(t[a].total_cmp(&t[b]))),
        None => idx.sort_by(|&a, &b| {
            ring[a]
                .cmp(&ring[b])
                .then(azimuth[a].total_cmp(&azimuth[b]))
        }),
    }
    idx
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn tmpdir(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("calib-pcd-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    const HEADER: &str = "VERSION 0.7\nFIELDS x y z _ intensity ring time\nSIZE 4 4 4 1 1 2 8\n\
        TYPE F F F U U U F\nCOUNT 1 1 1 3 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\n";

    fn points() -> [([f32; 3], u8, u16, f64); 3] {
        [
            ([1.5, -2.0, 0.25], 7, 1, 0.05),
            ([-3.0, 4.0, 1.0], 200, 0, 0.01),
            ([10.0, 0.5, -1.5], 0, 1, 0.02),
        ]
    }

    fn binary_record(p: &([f32; 3], u8, u16, f64)) -> Vec<u8> {
        let mut b = Vec::new();
        for v in p.0 {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&[9, 9, 9, p.1]);
        b.extend_from_slice(&p.2.to_le_bytes());
        b.extend_from_slice(&p.3.to_le_bytes());
        b
    }

    fn ascii_pcd() -> String {
        let mut ascii = format!("{HEADER}DATA ascii\n");
        for p in points() {
            ascii += &format!(
                "{} {} {} 9 9 9 {} {} {}\n",
                p.0[0], p.0[1], p.0[2], p.1, p.2, p.3
            );
        }
        ascii
    }

    fn check(cloud: &Cloud) {
        let want = points();
        assert_eq!(cloud.points.len(), 3);
        for (got, w) in cloud.points.iter().zip(&want) {
            assert_eq!(got[..3], w.0);
            assert_eq!(got[3], w.1 as f32);
        }
        assert_eq!(cloud.ring.as_deref(), Some(&[1u16, 0, 1][..]));
        assert_eq!(cloud.time_s.as_deref(), Some(&[0.05, 0.01, 0.02][..]));
    }

    #[test]
    fn reads_ascii_binary_and_padding_fields() {
        let d = tmpdir("enc");
        let ascii = ascii_pcd();
        check(&read_pcd(&write(&d, "a.pcd", ascii.as_bytes())).unwrap());
        let mut bin = format!("{HEADER}DATA binary\n").into_bytes();
        for p in points() {
            bin.extend(binary_record(&p));
        }
        check(&read_pcd(&write(&d, "b.pcd", &bin)).unwrap());
    }

    /// `binary_compressed` as PCL writes it: the fields' columns one after another, LZF-compressed,
    /// behind the compressed and the raw size. The LZF stream here is all literal runs (a valid
    /// encoding any decoder must take), so the test does not depend on the crate's own compressor.
    #[test]
    fn reads_binary_compressed() {
        let d = tmpdir("lzf");
        let recs: Vec<Vec<u8>> = points().iter().map(binary_record).collect();
        let sizes = [4usize, 4, 4, 3, 1, 2, 8];
        let mut cols = Vec::new();
        let mut off = 0;
        for s in sizes {
            for r in &recs {
                cols.extend_from_slice(&r[off..off + s]);
            }
            off += s;
        }
        let mut lzf = Vec::new();
        for chunk in cols.chunks(32) {
            lzf.push((chunk.len() - 1) as u8);
            lzf.extend_from_slice(chunk);
        }
        let mut file = format!("{HEADER}DATA binary_compressed\n").into_bytes();
        file.extend((lzf.len() as u32).to_le_bytes());
        file.extend((cols.len() as u32).to_le_bytes());
        file.extend(lzf);
        check(&read_pcd(&write(&d, "c.pcd", &file)).unwrap());
    }

    #[test]
    fn errors_name_the_file_and_the_problem() {
        let d = tmpdir("bad");
        let no_xyz = "VERSION 0.7\nFIELDS a b\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\n\
            VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2\n";
        let p = write(&d, "noxyz.pcd", no_xyz.as_bytes());
        let e = read_pcd(&p).unwrap_err().to_string();
        assert!(
            e.contains("noxyz.pcd") && e.contains("no x, y and z"),
            "{e}"
        );
        let short = format!("{HEADER}DATA ascii\n1 2 3 9 9 9 4 0 0.1\n");
        let p = write(&d, "short.pcd", short.as_bytes());
        let e = read_pcd(&p).unwrap_err().to_string();
        assert!(e.contains("short.pcd"), "{e}");
        let e = read_pcd(&d.join("missing.pcd")).unwrap_err().to_string();
        assert!(e.contains("missing.pcd"), "{e}");
    }

    #[test]
    fn scan_order_is_ring_major_in_time() {
        let d = tmpdir("order");
        let ascii = ascii_pcd();
        let cloud = read_pcd(&write(&d, "o.pcd", ascii.as_bytes())).unwrap();
        let (order, times) = cloud.into_scan_order();
        assert_eq!(order[0][0], -3.0);
        assert_eq!(order[1][0], 10.0);
        assert_eq!(order[2][0], 1.5);
        // The times follow their points, from the earliest on.
        let t = times.unwrap();
        let near = |a: f32, b: f32| (a - b).abs() < 1e-6;
        assert!(t[0] == 0.0 && near(t[1], 0.01) && near(t[2], 0.04), "{t:?}");
        // An absolute stamp keeps its microseconds.
        let t = relative_times(&[1.7e9 + 0.05, 1.7e9 + 0.01]);
        assert!(near(t[0], 0.04) && t[1] == 0.0, "{t:?}");
    }
}
