//! The ROS 2 sensor messages the calibrator reads (`sensor_msgs/msg/Image`, `CompressedImage`,
//! `CameraInfo`, `PointCloud2`), their CDR encoding (through `cdr-encoding`, the codec RustDDS and
//! `ros2-client` use), and their conversion into the calibrator's frames and camera.
//!
//! The byte payloads are generic (`D`): `&[u8]` borrows them from a bag's chunk, `ByteBuf` owns
//! them for a DDS subscription. Both go through serde's byte-string path, one `memcpy` at most, not
//! one call per byte.

use calib_core::{Camera, CameraModel, Intrinsics, PixelFormat};
use serde::{Deserialize, Serialize};

use crate::kitti::{Image as Frame, decode_image};
use crate::pcd::{Cloud, TIME_FIELDS};

pub use serde_bytes::ByteBuf;

/// Why a message could not be used; the text names the field.
#[derive(Debug, Clone, PartialEq)]
pub struct MsgError(pub String);

impl std::fmt::Display for MsgError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for MsgError {}

fn bad<T>(s: impl Into<String>) -> Result<T, MsgError> {
    Err(MsgError(s.into()))
}

/// `builtin_interfaces/msg/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_ns(ns: u64) -> Time {
        Time {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }

    pub fn to_ns(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    pub fn to_s(self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `std_msgs/msg/Header`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Image<D> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: D,
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CompressedImage<D> {
    pub header: Header,
    pub format: String,
    pub data: D,
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

/// `sensor_msgs/msg/PointField`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// `PointField::datatype` values.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;
}

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PointCloud2<D> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: D,
    pub is_dense: bool,
}

/// The 4-byte encapsulation header ROS 2 puts before a CDR body: CDR, little endian.
const CDR_LE: [u8; 4] = [0, 1, 0, 0];
const CDR_BE: [u8; 2] = [0, 0];

/// A message from its serialized form (encapsulation header + CDR body), as a bag or DDS holds it.
pub fn decode<'de, T: Deserialize<'de>>(bytes: &'de [u8]) -> Result<T, MsgError> {
    let Some((head, body)) = bytes.split_first_chunk::<4>() else {
        return bad(format!(
            "{} bytes: shorter than the CDR encapsulation header",
            bytes.len()
        ));
    };
    let out = match [head[0], head[1]] {
        [0, 1] => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
        CDR_BE => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        _ => {
            return bad(format!(
                "encapsulation {:02x} {:02x}: not plain CDR",
                head[0], head[1]
            ));
        }
    };
    out.map(|(v, _)| v)
        .map_err(|e| MsgError(format!("not a valid CDR message of this type: {e}")))
}

/// A message serialized as ROS 2 writes it (little-endian CDR with its encapsulation header).
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut out = CDR_LE.to_vec();
    // Writing into a Vec cannot fail, and every type here is CDR-serializable.
    if let Err(e) = cdr_encoding::to_writer::<T, byteorder::LittleEndian, _>(&mut out, msg) {
        unreachable!("CDR serialization into memory failed: {e}");
    }
    out
}

impl<D: AsRef<[u8]>> Image<D> {
    /// The frame's pixel format (`mono8` stays gray, the colour encodings become RGB), once the
    /// size, step and data are checked to hold the image.
    pub fn pixel_format(&self) -> Result<PixelFormat, MsgError> {
        let (bpp, _) = self.encoding_layout()?;
        let (w, h) = (self.width as usize, self.height as usize);
        if w == 0 || h == 0 {
            return bad(format!("image is {w}x{h}"));
        }
        let step = self.step as usize;
        let data = self.data.as_ref();
        if step < w * bpp || data.len() < step * (h - 1) + w * bpp {
            return bad(format!(
                "{w}x{h} {} needs step ≥ {} and {} data bytes; step is {step}, data {}",
                self.encoding,
                w * bpp,
                step * h,
                data.len()
            ));
        }
        Ok(if bpp == 1 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Rgb8
        })
    }

    /// Bytes per pixel and the R, G, B channels' places.
    fn encoding_layout(&self) -> Result<(usize, [usize; 3]), MsgError> {
        Ok(match self.encoding.as_str() {
            "mono8" => (1, [0, 0, 0]),
            "rgb8" => (3, [0, 1, 2]),
            "bgr8" => (3, [2, 1, 0]),
            "rgba8" => (4, [0, 1, 2]),
            "bgra8" => (4, [2, 1, 0]),
            e => {
                return bad(format!(
                    "encoding {e:?} is not supported (mono8, rgb8, bgr8, rgba8, bgra8)"
                ));
            }
        })
    }

    /// Write the pixels, unpadded, gray or RGB, into `out` (`width · height` pixels of the
    /// [`Self::pixel_format`] it checked): straight into a shared-memory loan, say.
    pub fn write_pixels(&self, out: &mut [u8]) -> Result<(), MsgError> {
        let format = self.pixel_format()?;
        let (bpp, order) = self.encoding_layout()?;
        let (w, h) = (self.width as usize, self.height as usize);
        let out_bpp = format.bytes_per_pixel();
        if out.len() != w * h * out_bpp {
            return bad(format!(
                "{} bytes for a {w}x{h} image of {out_bpp} bytes a pixel",
                out.len()
            ));
        }
        let data = self.data.as_ref();
        let step = self.step as usize;
        for (r, dst) in out.chunks_exact_mut(w * out_bpp).enumerate() {
            let src = &data[r * step..r * step + w * bpp];
            if bpp == out_bpp && order == [0, 1, 2] || bpp == 1 {
                dst.copy_from_slice(src);
            } else {
                for (d, px) in dst.chunks_exact_mut(3).zip(src.chunks_exact(bpp)) {
                    d.copy_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
                }
            }
        }
        Ok(())
    }

    /// The image as a frame.
    pub fn to_frame(&self) -> Result<Frame, MsgError> {
        let format = self.pixel_format()?;
        let mut data =
            vec![0; self.width as usize * self.height as usize * format.bytes_per_pixel()];
        self.write_pixels(&mut data)?;
        Ok(Frame {
            width: self.width,
            height: self.height,
            format,
            data,
        })
    }
}

impl<D: AsRef<[u8]>> CompressedImage<D> {
    /// The decoded JPEG or PNG (told apart by content; `format` only has to name one of them).
    pub fn to_frame(&self) -> Result<Frame, MsgError> {
        let f = self.format.to_ascii_lowercase();
        if !(f.contains("jpeg") || f.contains("jpg") || f.contains("png")) {
            return bad(format!(
                "format {:?}: only jpeg and png are supported",
                self.format
            ));
        }
        decode_image(self.data.as_ref()).map_err(MsgError)
    }
}

impl CameraInfo {
    /// The message a driver would publish for `camera`: `plumb_bob` (5 coefficients, zero for a
    /// pinhole) or `rational_polynomial` (8), or `equidistant`; `P` is `K` with no baseline.
    pub fn of_camera(header: Header, camera: &Camera) -> CameraInfo {
        let k = camera.k;
        let (model, d) = match camera.model {
            CameraModel::Pinhole => ("plumb_bob", vec![0.0; 5]),
            CameraModel::OpenCv(c) if c[5..] == [0.0; 3] => ("plumb_bob", c[..5].to_vec()),
            CameraModel::OpenCv(c) => ("rational_polynomial", c.to_vec()),
            CameraModel::Fisheye(c) => ("equidistant", c.to_vec()),
        };
        CameraInfo {
            header,
            height: k.height,
            width: k.width,
            distortion_model: model.into(),
            d,
            k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }

    /// The rig's camera. With distortion (`plumb_bob`, `rational_polynomial`: OpenCV's model;
    /// `equidistant`: OpenCV's fisheye) the image is raw and `K` applies; with `D` all zero the image
    /// is rectified and `P`'s left 3×3 applies (its fourth column, a stereo baseline, is not used:
    /// `T_cam_lidar` maps into this camera's own frame).
    pub fn camera(&self) -> Result<Camera, MsgError> {
        let distorted = self.d.iter().any(|&c| c != 0.0);
        let m = if distorted {
            [self.k[0], self.k[2], self.k[4], self.k[5]]
        } else {
            [self.p[0], self.p[2], self.p[5], self.p[6]]
        };
        let [fx, cx, fy, cy] = m;
        if !(fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite()) {
            let which = if distorted { "k" } else { "p" };
            return bad(format!(
                "{which}: fx {fx}, fy {fy}, cx {cx}, cy {cy} is not a camera"
            ));
        }
        if self.width == 0 || self.height == 0 {
            return bad(format!("width {} height {}", self.width, self.height));
        }
        let k = Intrinsics {
            fx,
            fy,
            cx,
            cy,
            width: self.width,
            height: self.height,
        };
        let model = if !distorted {
            CameraModel::Pinhole
        } else {
            match (self.distortion_model.as_str(), self.d.len()) {
                ("plumb_bob" | "rational_polynomial", n @ (4 | 5 | 8)) => {
                    let mut c = [0.0; 8];
                    c[..n].copy_from_slice(&self.d);
                    CameraModel::OpenCv(c)
                }
                ("equidistant", 4) => {
                    CameraModel::Fisheye([self.d[0], self.d[1], self.d[2], self.d[3]])
                }
                (m, n) => {
                    return bad(format!(
                        "distortion_model {m:?} with {n} coefficients is not supported \
                         (plumb_bob or rational_polynomial with 4, 5 or 8; equidistant with 4)"
                    ));
                }
            }
        };
        Ok(Camera { k, model })
    }
}

/// Where a field of a point lives and how it is stored.
#[derive(Clone, Copy, Debug, PartialEq)]
struct FieldAt {
    offset: usize,
    datatype: u8,
}

fn datatype_size(t: u8) -> Option<usize> {
    use datatype::*;
    match t {
        INT8 | UINT8 => Some(1),
        INT16 | UINT16 => Some(2),
        INT32 | UINT32 | FLOAT32 => Some(4),
        FLOAT64 => Some(8),
        _ => None,
    }
}

/// The layout of a `PointCloud2`'s points, checked against its `point_step` and data: read points
/// straight out of the message's bytes with it.
#[derive(Clone, Debug, PartialEq)]
pub struct CloudLayout {
    x: FieldAt,
    y: FieldAt,
    z: FieldAt,
    intensity: Option<FieldAt>,
    ring: Option<FieldAt>,
    /// The time field and the factor to seconds.
    time: Option<(FieldAt, f64)>,
    step: usize,
    big_endian: bool,
    /// Points in the message.
    pub count: usize,
}

impl CloudLayout {
    pub fn new<D: AsRef<[u8]>>(m: &PointCloud2<D>) -> Result<CloudLayout, MsgError> {
        let step = m.point_step as usize;
        let find = |name: &str| -> Result<Option<FieldAt>, MsgError> {
            let Some(f) = m.fields.iter().find(|f| f.name == name) else {
                return Ok(None);
            };
            let Some(size) = datatype_size(f.datatype) else {
                return bad(format!("field {name}: datatype {} is unknown", f.datatype));
            };
            if f.offset as usize + size > step {
                return bad(format!(
                    "field {name} at offset {} ({size} bytes) does not fit point_step {step}",
                    f.offset
                ));
            }
            Ok(Some(FieldAt {
                offset: f.offset as usize,
                datatype: f.datatype,
            }))
        };
        let (Some(x), Some(y), Some(z)) = (find("x")?, find("y")?, find("z")?) else {
            let names: Vec<&str> = m.fields.iter().map(|f| f.name.as_str()).collect();
            return bad(format!("fields [{}] have no x, y and z", names.join(", ")));
        };
        let mut time = None;
        for name in TIME_FIELDS {
            if let Some(f) = find(name)? {
                let integer = !matches!(f.datatype, datatype::FLOAT32 | datatype::FLOAT64);
                time = Some((f, if name == "t" && integer { 1e-9 } else { 1.0 }));
                break;
            }
        }
        let count = m.width as usize * m.height as usize;
        let rows = m.height as usize;
        let row_step = m.row_step as usize;
        let data = m.data.as_ref().len();
        if count > 0 && (row_step < m.width as usize * step || data < rows * row_step) {
            return bad(format!(
                "{}x{} points of {step} bytes need row_step ≥ {} and {} data bytes; row_step is \
                 {row_step}, data {data}",
                m.width,
                m.height,
                m.width as usize * step,
                rows * row_step
            ));
        }
        if row_step != m.width as usize * step && rows > 1 {
            return bad(format!(
                "row_step {row_step} pads rows of {} points of {step} bytes: not supported",
                m.width
            ));
        }
        Ok(CloudLayout {
            x,
            y,
            z,
            intensity: find("intensity")?,
            ring: find("ring")?,
            time,
            step,
            big_endian: m.is_bigendian,
            count,
        })
    }

    fn value(&self, data: &[u8], i: usize, f: FieldAt) -> f64 {
        let at = i * self.step + f.offset;
        let n = datatype_size(f.datatype).unwrap_or(1);
        let mut b = [0u8; 8];
        b[..n].copy_from_slice(&data[at..at + n]);
        if self.big_endian {
            b[..n].reverse();
        }
        let b4 = [b[0], b[1], b[2], b[3]];
        use datatype::*;
        match f.datatype {
            INT8 => b[0] as i8 as f64,
            UINT8 => b[0] as f64,
            INT16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            UINT16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            INT32 => i32::from_le_bytes(b4) as f64,
            UINT32 => u32::from_le_bytes(b4) as f64,
            FLOAT32 => f32::from_le_bytes(b4) as f64,
            _ => f64::from_le_bytes(b),
        }
    }

    /// One coordinate as f32: little-endian float32, what nearly every driver writes, read
    /// directly; anything else through [`Self::value`].
    #[inline]
    fn coord(&self, data: &[u8], i: usize, f: FieldAt) -> f32 {
        if f.datatype == datatype::FLOAT32 && !self.big_endian {
            let at = i * self.step + f.offset;
            let mut b = [0u8; 4];
            b.copy_from_slice(&data[at..at + 4]);
            f32::from_le_bytes(b)
        } else {
            self.value(data, i, f) as f32
        }
    }

    /// Point `i` as `[x, y, z, intensity]` (intensity 0 when the cloud has none).
    #[inline]
    pub fn point(&self, data: &[u8], i: usize) -> [f32; 4] {
        [
            self.coord(data, i, self.x),
            self.coord(data, i, self.y),
            self.coord(data, i, self.z),
            self.intensity.map_or(0.0, |f| self.coord(data, i, f)),
        ]
    }

    /// The cloud has a per-point time field.
    pub fn has_time(&self) -> bool {
        self.time.is_some()
    }

    /// Point `i`'s time in seconds, when the cloud has a time field.
    #[inline]
    pub fn time_s(&self, data: &[u8], i: usize) -> Option<f64> {
        self.time.map(|(f, s)| self.value(data, i, f) * s)
    }

    /// The order the LiDAR stage reads the points in (see [`Cloud::into_scan_order`]): `None` when
    /// the cloud has no ring field and its own order is kept.
    pub fn scan_order(&self, data: &[u8]) -> Option<Vec<usize>> {
        let ring_f = self.ring?;
        let ring: Vec<u16> = (0..self.count)
            .map(|i| self.value(data, i, ring_f).clamp(0.0, u16::MAX as f64) as u16)
            .collect();
        let time: Option<Vec<f64>> = self.time.map(|(f, s)| {
            (0..self.count)
                .map(|i| self.value(data, i, f) * s)
                .collect()
        });
        let azimuth: Vec<f32> = (0..self.count)
            .map(|i| {
                let p = self.point(data, i);
                p[1].atan2(p[0])
            })
            .collect();
        Some(crate::pcd::scan_order(&ring, time.as_deref(), &azimuth))
    }

    /// The whole cloud, with its rings and times when it has them.
    pub fn cloud(&self, data: &[u8]) -> Cloud {
        Cloud {
            points: (0..self.count).map(|i| self.point(data, i)).collect(),
            ring: self.ring.map(|f| {
                (0..self.count)
                    .map(|i| self.value(data, i, f).clamp(0.0, u16::MAX as f64) as u16)
                    .collect()
            }),
            time_s: self.time.map(|(f, s)| {
                (0..self.count)
                    .map(|i| self.value(data, i, f) * s)
                    .collect()
            }),
        }
    }
}

impl<D: AsRef<[u8]>> PointCloud2<D> {
    /// The cloud in the LiDAR stage's scan order, and its points' times when it has them.
    pub fn to_scan(&self) -> Result<crate::pcd::TimedScan, MsgError> {
        let layout = CloudLayout::new(self)?;
        Ok(layout.cloud(self.data.as_ref()).into_scan_order())
    }
}

/// A raw image message of a frame (`rgb8` or `mono8`).
pub fn image_of_frame(header: Header, frame: &Frame) -> Image<ByteBuf> {
    let (encoding, bpp) = match frame.format {
        PixelFormat::Gray8 => ("mono8", 1),
        PixelFormat::Rgb8 => ("rgb8", 3),
    };
    Image {
        header,
        height: frame.height,
        width: frame.width,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: frame.width * bpp,
        data: ByteBuf::from(frame.data.clone()),
    }
}

/// A `PointCloud2` of `[x, y, z, intensity]` float32 points, as `kitti-to-bag` writes KITTI's scans.
pub fn xyzi_cloud(header: Header, points: &[[f32; 4]]) -> PointCloud2<ByteBuf> {
    let field = |name: &str, offset| PointField {
        name: name.into(),
        offset,
        datatype: datatype::FLOAT32,
        count: 1,
    };
    let data: Vec<u8> = points
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    PointCloud2 {
        header,
        height: 1,
        width: points.len() as u32,
        fields: vec![
            field("x", 0),
            field("y", 4),
            field("z", 8),
            field("intensity", 12),
        ],
        is_bigendian: false,
        point_step: 16,
        row_step: 16 * points.len() as u32,
        data: ByteBuf::from(data),
        is_dense: true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            stamp: Time {
                sec: 12,
                nanosec: 345,
            },
            frame_id: "velodyne".into(),
        }
    }

    #[test]
    fn cdr_matches_the_bytes_ros2_writes() {
        // A std_msgs/Header as rclcpp serializes it: sec, nanosec, then the string's length with
        // its NUL, the bytes and the NUL.
        let bytes = encode(&header());
        let mut want = vec![0, 1, 0, 0];
        want.extend(12i32.to_le_bytes());
        want.extend(345u32.to_le_bytes());
        want.extend(9u32.to_le_bytes());
        want.extend(b"velodyne\0");
        assert_eq!(bytes, want);
        assert_eq!(decode::<Header>(&bytes).unwrap(), header());
    }

    #[test]
    fn a_cloud_round_trips_and_reads_by_field() {
        let pts = vec![[1.0, 2.0, 3.0, 0.5], [-4.0, 5.5, 6.0, 0.25]];
        let bytes = encode(&xyzi_cloud(header(), &pts));
        let m: PointCloud2<&[u8]> = decode(&bytes).unwrap();
        assert_eq!(m.header, header());
        assert_eq!(m.to_scan().unwrap(), (pts, None));
    }

    #[test]
    fn float64_points_with_ring_and_ouster_time_are_put_in_scan_order() {
        // x y z as float64, ring uint16, t uint32 ns, 2 pad bytes: any point_step.
        let f = |name: &str, offset, datatype| PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        };
        let mut data = Vec::new();
        // (x, y, z, ring, t): ring 1 first in the message, and ring 0 out of time order.
        for (x, y, z, ring, t) in [
            (1.0f64, 0.0f64, 0.5f64, 1u16, 0u32),
            (2.0, 0.0, 0.1, 0, 2000),
            (3.0, 0.0, 0.1, 0, 1000),
        ] {
            for v in [x, y, z] {
                data.extend(v.to_le_bytes());
            }
            data.extend(ring.to_le_bytes());
            data.extend(t.to_le_bytes());
            data.extend([0, 0]);
        }
        let m = PointCloud2 {
            header: header(),
            height: 1,
            width: 3,
            fields: vec![
                f("x", 0, datatype::FLOAT64),
                f("y", 8, datatype::FLOAT64),
                f("z", 16, datatype::FLOAT64),
                f("ring", 24, datatype::UINT16),
                f("t", 26, datatype::UINT32),
            ],
            is_bigendian: false,
            point_step: 32,
            row_step: 96,
            data,
            is_dense: true,
        };
        let (scan, times) = m.to_scan().unwrap();
        assert_eq!(
            scan.iter().map(|p| p[0]).collect::<Vec<_>>(),
            vec![3.0, 2.0, 1.0]
        );
        // The times follow their points, seconds after the earliest.
        assert_eq!(times, Some(vec![1e-6, 2e-6, 0.0]));
        let cloud = CloudLayout::new(&m).unwrap().cloud(&m.data);
        assert!((cloud.time_s.unwrap()[1] - 2e-6).abs() < 1e-15);
    }

    #[test]
    fn clouds_whose_fields_do_not_fit_are_refused_by_name() {
        let mut m = xyzi_cloud(header(), &[[1.0, 2.0, 3.0, 4.0]]);
        m.point_step = 14;
        m.row_step = 14;
        let e = m.to_scan().unwrap_err();
        assert!(
            e.0.contains("intensity") && e.0.contains("point_step 14"),
            "{e}"
        );
        let mut m = xyzi_cloud(header(), &[[1.0, 2.0, 3.0, 4.0]]);
        m.width = 2;
        let e = m.to_scan().unwrap_err();
        assert!(e.0.contains("data bytes"), "{e}");
        let mut m = xyzi_cloud(header(), &[[1.0, 2.0, 3.0, 4.0]]);
        m.fields.retain(|f| f.name != "z");
        assert!(m.to_scan().unwrap_err().0.contains("no x, y and z"));
        // A truncated message is an error, not a panic.
        let bytes = encode(&xyzi_cloud(header(), &[[1.0, 2.0, 3.0, 4.0]]));
        assert!(decode::<PointCloud2<&[u8]>>(&bytes[..bytes.len() - 8]).is_err());
        assert!(decode::<PointCloud2<&[u8]>>(&[0, 1]).is_err());
        assert!(decode::<PointCloud2<&[u8]>>(&[7, 7, 0, 0, 1, 2, 3]).is_err());
    }

    #[test]
    fn image_encodings_become_gray_or_rgb() {
        let img = |encoding: &str, bpp: usize, px: &[u8]| Image {
            header: header(),
            height: 1,
            width: 2,
            encoding: encoding.into(),
            is_bigendian: 0,
            step: (2 * bpp + 3) as u32, // padded rows
            data: [px, &[9, 9, 9]].concat(),
        };
        let rgb = [10, 20, 30, 40, 50, 60];
        assert_eq!(img("rgb8", 3, &rgb).to_frame().unwrap().data, rgb);
        let bgr = [30, 20, 10, 60, 50, 40];
        assert_eq!(img("bgr8", 3, &bgr).to_frame().unwrap().data, rgb);
        let bgra = [30, 20, 10, 255, 60, 50, 40, 255];
        assert_eq!(img("bgra8", 4, &bgra).to_frame().unwrap().data, rgb);
        let rgba = [10, 20, 30, 255, 40, 50, 60, 255];
        assert_eq!(img("rgba8", 4, &rgba).to_frame().unwrap().data, rgb);
        let g = img("mono8", 1, &[7, 8]).to_frame().unwrap();
        assert_eq!((g.format, g.data), (PixelFormat::Gray8, vec![7, 8]));
        assert!(
            img("yuv422", 2, &[0; 4])
                .to_frame()
                .unwrap_err()
                .0
                .contains("yuv422")
        );
        let mut short = img("rgb8", 3, &rgb);
        short.data.truncate(4);
        assert!(short.to_frame().is_err());
    }

    #[test]
    fn camera_info_picks_k_with_distortion_and_p_without() {
        let mut info = CameraInfo {
            width: 1920,
            height: 1200,
            distortion_model: "plumb_bob".into(),
            d: vec![-0.1, 0.01, 0.001, 0.002, 0.0],
            k: [1000.0, 0.0, 960.0, 0.0, 1001.0, 600.0, 0.0, 0.0, 1.0],
            p: [
                900.0, 0.0, 950.0, 44.0, 0.0, 901.0, 590.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..Default::default()
        };
        let c = info.camera().unwrap();
        assert_eq!(
            (c.k.fx, c.k.fy, c.k.cx, c.k.cy),
            (1000.0, 1001.0, 960.0, 600.0)
        );
        assert_eq!(
            c.model,
            CameraModel::OpenCv([-0.1, 0.01, 0.001, 0.002, 0.0, 0.0, 0.0, 0.0])
        );
        info.distortion_model = "equidistant".into();
        info.d = vec![0.1, 0.2, 0.3, 0.4];
        assert_eq!(
            info.camera().unwrap().model,
            CameraModel::Fisheye([0.1, 0.2, 0.3, 0.4])
        );
        info.d = vec![0.0; 5];
        let c = info.camera().unwrap();
        assert_eq!(
            (c.k.fx, c.k.cx, c.model),
            (900.0, 950.0, CameraModel::Pinhole)
        );
        info.distortion_model = "weird".into();
        info.d = vec![0.5];
        assert!(info.camera().unwrap_err().0.contains("weird"));
        let bytes = encode(&info);
        assert_eq!(decode::<CameraInfo>(&bytes).unwrap(), info);
    }
}
