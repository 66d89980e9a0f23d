//! Checks of a received header against its payload, before anything reads the payload: a sample
//! from another process is input like any file.

use std::fmt;

use calib_msgs::{
    CameraFrameHeader, LidarPoint, LidarScanHeader, PIXEL_GRAY8, PIXEL_RGB8, POINTS_XYZI_F32,
    SCHEMA_VERSION, TIMES_F32_AFTER_POINTS, TIMES_NONE, scan_payload_len,
};

/// Why a received frame was dropped.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FrameRejected {
    /// The header says another schema version.
    Schema { got: u32 },
    /// Unknown `pixel_format` code.
    PixelFormat { code: u32 },
    /// Zero size, a stride shorter than a row, or rows reaching past the payload.
    ImageLayout {
        width: u32,
        height: u32,
        stride: u32,
        payload_bytes: usize,
    },
    /// The image size differs from the camera info.
    ImageSize {
        got: (u32, u32),
        camera_info: (u32, u32),
    },
    /// Unknown `point_layout` code or a stride that does not match it.
    PointLayout { layout: u32, stride: u32 },
    /// The header's point count differs from the points in the payload.
    PointCount { header: u32, payload: usize },
    /// No points.
    EmptyScan,
    /// Point `index` has a NaN or infinite coordinate.
    NonFinitePoint { index: usize },
    /// Unknown `time_layout` code.
    TimeLayout { code: u32 },
    /// Point `index`'s time is NaN or infinite.
    NonFiniteTime { index: usize },
}

impl fmt::Display for FrameRejected {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FrameRejected::Schema { got } => {
                write!(f, "schema version {got}, expected {SCHEMA_VERSION}")
            }
            FrameRejected::PixelFormat { code } => write!(f, "unknown pixel format code {code}"),
            FrameRejected::ImageLayout {
                width,
                height,
                stride,
                payload_bytes,
            } => write!(
                f,
                "{width}x{height} px with stride {stride} B does not fit a payload of {payload_bytes} B"
            ),
            FrameRejected::ImageSize { got, camera_info } => write!(
                f,
                "image is {}x{}, camera info says {}x{}",
                got.0, got.1, camera_info.0, camera_info.1
            ),
            FrameRejected::PointLayout { layout, stride } => {
                write!(
                    f,
                    "point layout {layout} with stride {stride} B is not supported"
                )
            }
            FrameRejected::PointCount { header, payload } => write!(
                f,
                "header says {header} points, the payload holds {payload}"
            ),
            FrameRejected::EmptyScan => write!(f, "scan has no points"),
            FrameRejected::NonFinitePoint { index } => {
                write!(f, "point {index} has a non-finite coordinate")
            }
            FrameRejected::TimeLayout { code } => write!(f, "unknown time layout code {code}"),
            FrameRejected::NonFiniteTime { index } => {
                write!(f, "point {index} has a non-finite time")
            }
        }
    }
}

impl std::error::Error for FrameRejected {}

/// Bytes per pixel of a known pixel format.
pub fn bytes_per_pixel(pixel_format: u32) -> Option<usize> {
    match pixel_format {
        PIXEL_GRAY8 => Some(1),
        PIXEL_RGB8 => Some(3),
        _ => None,
    }
}

/// A camera frame's header against its payload length and the camera info's image size.
pub fn camera_frame(
    h: &CameraFrameHeader,
    payload_bytes: usize,
    camera_info: (u32, u32),
) -> Result<(), FrameRejected> {
    if h.schema_version != SCHEMA_VERSION {
        return Err(FrameRejected::Schema {
            got: h.schema_version,
        });
    }
    let bpp = bytes_per_pixel(h.pixel_format).ok_or(FrameRejected::PixelFormat {
        code: h.pixel_format,
    })?;
    let row = h.width as u64 * bpp as u64;
    let needed = h.stride as u64 * h.height.saturating_sub(1) as u64 + row;
    if h.width == 0 || h.height == 0 || (h.stride as u64) < row || needed > payload_bytes as u64 {
        return Err(FrameRejected::ImageLayout {
            width: h.width,
            height: h.height,
            stride: h.stride,
            payload_bytes,
        });
    }
    if (h.width, h.height) != camera_info {
        return Err(FrameRejected::ImageSize {
            got: (h.width, h.height),
            camera_info,
        });
    }
    Ok(())
}

/// A scan's points and, when it carries them, their times (see
/// [`calib_msgs::TIMES_F32_AFTER_POINTS`]); of a payload [`lidar_scan`] accepted.
pub fn scan_parts<'a>(
    h: &LidarScanHeader,
    payload: &'a [LidarPoint],
) -> (&'a [LidarPoint], Option<&'a [f32]>) {
    let n = (h.point_count as usize).min(payload.len());
    let (points, rest) = payload.split_at(n);
    let times = (h.time_layout == TIMES_F32_AFTER_POINTS)
        .then_some(rest.as_flattened())
        .filter(|t| t.len() >= n)
        .map(|t| &t[..n]);
    (points, times)
}

/// A LiDAR scan's header against its payload, every point finite, and every time if it has them.
pub fn lidar_scan(h: &LidarScanHeader, payload: &[LidarPoint]) -> Result<(), FrameRejected> {
    if h.schema_version != SCHEMA_VERSION {
        return Err(FrameRejected::Schema {
            got: h.schema_version,
        });
    }
    if h.point_layout != POINTS_XYZI_F32 || h.point_stride as usize != size_of::<LidarPoint>() {
        return Err(FrameRejected::PointLayout {
            layout: h.point_layout,
            stride: h.point_stride,
        });
    }
    let timed = match h.time_layout {
        TIMES_NONE => false,
        TIMES_F32_AFTER_POINTS => true,
        code => return Err(FrameRejected::TimeLayout { code }),
    };
    if scan_payload_len(h.point_count as usize, timed) != payload.len() {
        return Err(FrameRejected::PointCount {
            header: h.point_count,
            payload: payload.len(),
        });
    }
    let (points, times) = scan_parts(h, payload);
    if let Some(index) = times.and_then(|t| t.iter().position(|t| !t.is_finite())) {
        return Err(FrameRejected::NonFiniteTime { index });
    }
    if points.is_empty() {
        return Err(FrameRejected::EmptyScan);
    }
    if let Some(index) = points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()))
    {
        return Err(FrameRejected::NonFinitePoint { index });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(w: u32, h: u32, stride: u32, fmt: u32) -> CameraFrameHeader {
        CameraFrameHeader {
            schema_version: SCHEMA_VERSION,
            width: w,
            height: h,
            stride,
            pixel_format: fmt,
            ..Default::default()
        }
    }

    #[test]
    fn camera_layouts() {
        assert_eq!(camera_frame(&cam(4, 2, 12, PIXEL_RGB8), 24, (4, 2)), Ok(()));
        // The last row needs only `width · bpp` bytes, not a full stride.
        assert_eq!(camera_frame(&cam(4, 2, 16, PIXEL_RGB8), 28, (4, 2)), Ok(()));
        assert!(matches!(
            camera_frame(&cam(4, 2, 12, PIXEL_RGB8), 23, (4, 2)),
            Err(FrameRejected::ImageLayout { .. })
        ));
        assert!(matches!(
            camera_frame(&cam(4, 2, 11, PIXEL_RGB8), 100, (4, 2)),
            Err(FrameRejected::ImageLayout { .. })
        ));
        assert!(matches!(
            camera_frame(&cam(4, 2, 4, 9), 100, (4, 2)),
            Err(FrameRejected::PixelFormat { code: 9 })
        ));
        assert!(matches!(
            camera_frame(&cam(4, 2, 4, PIXEL_GRAY8), 8, (5, 2)),
            Err(FrameRejected::ImageSize { .. })
        ));
        let mut h = cam(4, 2, 4, PIXEL_GRAY8);
        h.schema_version = SCHEMA_VERSION + 1;
        assert!(matches!(
            camera_frame(&h, 8, (4, 2)),
            Err(FrameRejected::Schema { .. })
        ));
        // Huge dimensions must not overflow into a pass.
        assert!(camera_frame(&cam(u32::MAX, u32::MAX, u32::MAX, PIXEL_RGB8), 8, (4, 2)).is_err());
    }

    #[test]
    fn scan_checks() {
        let h = |n: u32| LidarScanHeader {
            schema_version: SCHEMA_VERSION,
            point_count: n,
            point_stride: 16,
            point_layout: POINTS_XYZI_F32,
            ..Default::default()
        };
        let pts = [[1.0, 2.0, 3.0, 0.5]; 3];
        assert_eq!(lidar_scan(&h(3), &pts), Ok(()));
        assert_eq!(
            lidar_scan(&h(4), &pts),
            Err(FrameRejected::PointCount {
                header: 4,
                payload: 3
            })
        );
        assert_eq!(lidar_scan(&h(0), &[]), Err(FrameRejected::EmptyScan));
        let mut bad = pts;
        bad[1][2] = f32::NAN;
        assert_eq!(
            lidar_scan(&h(3), &bad),
            Err(FrameRejected::NonFinitePoint { index: 1 })
        );
        let mut s = h(3);
        s.point_stride = 12;
        assert!(matches!(
            lidar_scan(&s, &pts),
            Err(FrameRejected::PointLayout { .. })
        ));

        // Three points and their times, packed into one more element.
        let mut timed = h(3);
        timed.time_layout = TIMES_F32_AFTER_POINTS;
        let mut payload = pts.to_vec();
        payload.push([0.0, 0.05, 0.1, 0.0]);
        assert_eq!(lidar_scan(&timed, &payload), Ok(()));
        let (p, t) = scan_parts(&timed, &payload);
        assert_eq!((p, t), (&pts[..], Some(&[0.0, 0.05, 0.1][..])));
        assert_eq!(scan_parts(&h(3), &pts), (&pts[..], None));
        assert!(matches!(
            lidar_scan(&timed, &pts),
            Err(FrameRejected::PointCount { .. })
        ));
        payload[3][1] = f32::INFINITY;
        assert_eq!(
            lidar_scan(&timed, &payload),
            Err(FrameRejected::NonFiniteTime { index: 1 })
        );
        timed.time_layout = 7;
        assert_eq!(
            lidar_scan(&timed, &payload),
            Err(FrameRejected::TimeLayout { code: 7 })
        );
    }

    use proptest::prelude::*;

    proptest! {
        /// Whatever a header claims, validation never panics, and whatever it accepts fits the payload.
        #[test]
        fn camera_headers_never_overrun(
            w in any::<u32>(), h in any::<u32>(), stride in any::<u32>(),
            fmt in 0u32..4, len in 0usize..10_000, info_w in 0u32..100, info_h in 0u32..100,
        ) {
            let hd = cam(w, h, stride, fmt);
            if camera_frame(&hd, len, (info_w, info_h)).is_ok() {
                let bpp = bytes_per_pixel(fmt).expect("accepted format") as u64;
                let last_row_end = stride as u64 * (h as u64 - 1) + w as u64 * bpp;
                prop_assert!(last_row_end <= len as u64);
                prop_assert!(stride as u64 >= w as u64 * bpp);
            }
        }

        #[test]
        fn scan_headers_match_their_payload(
            count in any::<u32>(), stride in any::<u32>(), layout in 0u32..3, times in 0u32..3,
            pts in proptest::collection::vec(proptest::array::uniform4(any::<f32>()), 0..50),
        ) {
            let h = LidarScanHeader {
                schema_version: SCHEMA_VERSION,
                point_count: count,
                point_stride: stride,
                point_layout: layout,
                time_layout: times,
                ..Default::default()
            };
            if lidar_scan(&h, &pts).is_ok() {
                prop_assert_eq!(scan_payload_len(count as usize, times == 1), pts.len());
                let (p, t) = scan_parts(&h, &pts);
                prop_assert_eq!(p.len(), count as usize);
                prop_assert_eq!(t.map_or(count as usize, <[f32]>::len), count as usize);
                prop_assert!(pts.iter().all(|p| p[..3].iter().all(|v| v.is_finite())));
            }
        }
    }
}
