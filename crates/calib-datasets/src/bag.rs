//! rosbag2 bags in MCAP storage: read the frames of a camera and a LiDAR topic out of one (a bag
//! folder with `metadata.yaml`, or `.mcap` files), and write them into one.
//!
//! Reading goes through the file's index (its summary), a chunk at a time: memory stays at a few
//! chunks whatever the bag's size, and a frame is found again by its log time. Frames are the
//! cloud messages in their order from 0, each paired with the image closest in header stamp
//! within [`PAIR_TOLERANCE_S`], as the daemon pairs them.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use calib_core::Camera;
use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};

use crate::error::ReadError;
use crate::kitti::Image as FrameImage;
use crate::ros_msgs::{
    ByteBuf, CameraInfo, CompressedImage, Header, Image, MsgError, PointCloud2, decode, encode,
};

/// A camera frame and a scan further apart than this are not one frame (the daemon's default
/// `pair_tolerance_ms`).
pub const PAIR_TOLERANCE_S: f64 = 0.05;

/// The topics `kitti-to-bag` writes, and the tools' defaults.
pub const DEFAULT_IMAGE_TOPIC: &str = "/camera/image_raw";
pub const DEFAULT_CAMERA_INFO_TOPIC: &str = "/camera/camera_info";
pub const DEFAULT_CLOUD_TOPIC: &str = "/lidar/points";

pub const IMAGE_TYPE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE_TYPE: &str = "sensor_msgs/msg/CompressedImage";
pub const CAMERA_INFO_TYPE: &str = "sensor_msgs/msg/CameraInfo";
pub const POINT_CLOUD2_TYPE: &str = "sensor_msgs/msg/PointCloud2";

/// The topics a bag's frames come from.
#[derive(Clone, Debug)]
pub struct BagTopics {
    pub image: String,
    pub camera_info: String,
    pub cloud: String,
}

impl Default for BagTopics {
    fn default() -> Self {
        BagTopics {
            image: DEFAULT_IMAGE_TOPIC.into(),
            camera_info: DEFAULT_CAMERA_INFO_TOPIC.into(),
            cloud: DEFAULT_CLOUD_TOPIC.into(),
        }
    }
}

/// Where one message is: its file, channel and log time (with the header stamp to tell apart two
/// messages logged in the same nanosecond).
#[derive(Clone, Copy, Debug)]
struct MsgAt {
    file: usize,
    channel: u16,
    log_time: u64,
    stamp_ns: i64,
}

#[derive(Clone, Debug)]
pub struct BagFrame {
    /// The cloud's place among the cloud topic's messages.
    pub cloud_index: usize,
    /// The cloud's header stamp, seconds after the first cloud's.
    pub stamp_s: f64,
    image: MsgAt,
    cloud: MsgAt,
}

#[derive(Clone, Debug)]
pub struct Bag {
    pub path: PathBuf,
    files: Vec<(PathBuf, mcap::Summary)>,
    pub topics: BagTopics,
    pub compressed: bool,
    /// The camera of the first camera-info message.
    pub camera: Camera,
    pub frames: Vec<BagFrame>,
    /// Cloud messages with no image within the tolerance (left out of `frames`).
    pub unpaired_clouds: usize,
}

impl Bag {
    /// Index the frames of `topics` in the bag at `path` (a folder of `.mcap` files, such as
    /// rosbag2's, or one `.mcap` file).
    pub fn open(path: &Path, topics: BagTopics) -> Result<Bag, ReadError> {
        let files = mcap_files(path)?;
        let mut summaries = Vec::with_capacity(files.len());
        for f in &files {
            summaries.push((f.clone(), read_summary(f)?));
        }
        let compressed = check_topics(path, &summaries, &topics)?;
        let mut images: Vec<MsgAt> = Vec::new();
        let mut clouds: Vec<MsgAt> = Vec::new();
        let mut info: Option<CameraInfo> = None;
        for (file, (p, summary)) in summaries.iter().enumerate() {
            let wanted = [&topics.image, &topics.cloud, &topics.camera_info];
            for_each_message(p, summary, wanted, None, |channel, log_time, data| {
                let topic = &summary.channels[&channel].topic;
                let at_msg = |e: MsgError| {
                    ReadError::format(
                        p,
                        format!("topic {topic}, message logged at {log_time} ns: {e}"),
                    )
                };
                if *topic == topics.camera_info {
                    if info.is_none() {
                        info = Some(decode::<CameraInfo>(data).map_err(at_msg)?);
                    }
                    return Ok(());
                }
                // Every message here begins with its header.
                let header: Header = decode::<Header>(data).map_err(at_msg)?;
                let at = MsgAt {
                    file,
                    channel,
                    log_time,
                    stamp_ns: header.stamp.to_ns(),
                };
                if *topic == topics.image {
                    images.push(at);
                } else {
                    clouds.push(at);
                }
                Ok(())
            })?;
        }
        let Some(info) = info else {
            return Err(ReadError::format(
                path,
                format!("no message on the camera-info topic {}", topics.camera_info),
            ));
        };
        let camera = info
            .camera()
            .map_err(|e| ReadError::format(path, format!("topic {}: {e}", topics.camera_info)))?;
        let (frames, unpaired_clouds) = pair(&images, &clouds);
        if frames.is_empty() {
            return Err(ReadError::format(
                path,
                format!(
                    "{} clouds on {} and {} images on {}, none within {} ms of each other",
                    clouds.len(),
                    topics.cloud,
                    images.len(),
                    topics.image,
                    PAIR_TOLERANCE_S * 1e3
                ),
            ));
        }
        Ok(Bag {
            path: path.to_path_buf(),
            files: summaries,
            topics,
            compressed,
            camera,
            frames,
            unpaired_clouds,
        })
    }

    /// Frame `j`'s image, scan (in the LiDAR stage's scan order) and the scan's per-point times.
    pub fn load(&self, j: usize) -> Result<(FrameImage, crate::pcd::TimedScan), ReadError> {
        let f = &self.frames[j];
        let image = self.with_message(&f.image, |data| {
            if self.compressed {
                decode::<CompressedImage<&[u8]>>(data)?.to_frame()
            } else {
                decode::<Image<&[u8]>>(data)?.to_frame()
            }
        })?;
        let scan = self.with_message(&f.cloud, |data| {
            decode::<PointCloud2<&[u8]>>(data)?.to_scan()
        })?;
        let k = self.camera.k;
        if image.width != k.width || image.height != k.height {
            return Err(ReadError::format(
                &self.files[f.image.file].0,
                format!(
                    "topic {}: image {} is {}x{}, the camera info says {}x{}",
                    self.topics.image, j, image.width, image.height, k.width, k.height
                ),
            ));
        }
        Ok((image, scan))
    }

    fn with_message<T>(
        &self,
        at: &MsgAt,
        convert: impl Fn(&[u8]) -> Result<T, MsgError>,
    ) -> Result<T, ReadError> {
        let (p, summary) = &self.files[at.file];
        let topic = summary.channels[&at.channel].topic.clone();
        let mut out = None;
        for_each_message(
            p,
            summary,
            [&topic],
            Some(at.log_time),
            |channel, _, data| {
                if out.is_some() || channel != at.channel {
                    return Ok(());
                }
                let same = decode::<Header>(data).is_ok_and(|h| h.stamp.to_ns() == at.stamp_ns);
                if same {
                    out = Some(convert(data).map_err(|e| {
                        ReadError::format(
                            p,
                            format!("topic {topic}, message logged at {} ns: {e}", at.log_time),
                        )
                    })?);
                }
                Ok(())
            },
        )?;
        out.ok_or_else(|| {
            ReadError::format(
                p,
                format!(
                    "topic {topic}: the message logged at {} ns is gone",
                    at.log_time
                ),
            )
        })
    }
}

/// The `.mcap` files of a bag: the file itself, or a folder's in name order.
fn mcap_files(path: &Path) -> Result<Vec<PathBuf>, ReadError> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| ReadError::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(ReadError::format(
            path,
            "no .mcap file in the bag folder (only MCAP storage is read)".into(),
        ));
    }
    Ok(files)
}

fn read_summary(path: &Path) -> Result<mcap::Summary, ReadError> {
    let io = |e| ReadError::io(path, e);
    let mut file = File::open(path).map_err(io)?;
    let mut reader = SummaryReader::new();
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| {
            ReadError::format(
                path,
                format!(
                    "not a complete MCAP file ({e}); a recording cut short lacks the summary \
                     and index at its end: `mcap recover` rewrites it with them"
                ),
            )
        })?;
        match event {
            SummaryReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need)).map_err(io)?;
                reader.notify_read(n);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to).map_err(io)?;
                reader.notify_seeked(pos);
            }
        }
    }
    reader.finish().ok_or_else(|| {
        ReadError::format(
            path,
            "the MCAP file has no summary (a recording cut short?); `mcap recover` rewrites it \
             with one"
                .into(),
        )
    })
}

/// The topics exist with the message types they need; returns whether the images are compressed.
fn check_topics(
    path: &Path,
    files: &[(PathBuf, mcap::Summary)],
    topics: &BagTopics,
) -> Result<bool, ReadError> {
    let mut types: BTreeMap<&str, (&str, &str)> = BTreeMap::new();
    for (_, s) in files {
        for c in s.channels.values() {
            let schema = c.schema.as_ref().map_or("", |s| s.name.as_str());
            types.insert(&c.topic, (schema, &c.message_encoding));
        }
    }
    let listing = || {
        types
            .iter()
            .map(|(t, (ty, _))| format!("{t} ({ty})"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let expect = |topic: &str, allowed: &[&str]| -> Result<String, ReadError> {
        let Some((ty, enc)) = types.get(topic) else {
            return Err(ReadError::format(
                path,
                format!("no topic {topic}; the bag has {}", listing()),
            ));
        };
        if *enc != "cdr" {
            return Err(ReadError::format(
                path,
                format!("topic {topic} is encoded as {enc:?}, not cdr"),
            ));
        }
        if !allowed.contains(ty) {
            return Err(ReadError::format(
                path,
                format!("topic {topic} carries {ty}, not {}", allowed.join(" or ")),
            ));
        }
        Ok(ty.to_string())
    };
    let image = expect(&topics.image, &[IMAGE_TYPE, COMPRESSED_IMAGE_TYPE])?;
    expect(&topics.camera_info, &[CAMERA_INFO_TYPE])?;
    expect(&topics.cloud, &[POINT_CLOUD2_TYPE])?;
    Ok(image == COMPRESSED_IMAGE_TYPE)
}

/// Visit the messages of `topics` in log-time order (only those logged at `at` when given), one
/// chunk in memory at a time.
fn for_each_message<'t>(
    path: &Path,
    summary: &mcap::Summary,
    topics: impl IntoIterator<Item = &'t String>,
    at: Option<u64>,
    mut visit: impl FnMut(u16, u64, &[u8]) -> Result<(), ReadError>,
) -> Result<(), ReadError> {
    let bad = |e: mcap::McapError| ReadError::format(path, format!("MCAP: {e}"));
    let mut options = IndexedReaderOptions::new().include_topics(topics.into_iter().cloned());
    if let Some(t) = at {
        options = options.starting_at(t).ending_before(t + 1);
    }
    let mut reader = IndexedReader::new_with_options(summary, options).map_err(bad)?;
    let mut file = File::open(path).map_err(|e| ReadError::io(path, e))?;
    let mut buf = Vec::new();
    while let Some(event) = reader.next_event() {
        match event.map_err(bad)? {
            IndexedReadEvent::ReadChunkRequest { offset, length } => {
                file.seek(SeekFrom::Start(offset))
                    .map_err(|e| ReadError::io(path, e))?;
                buf.resize(length, 0);
                file.read_exact(&mut buf)
                    .map_err(|e| ReadError::io(path, e))?;
                reader.insert_chunk_record_data(offset, &buf).map_err(bad)?;
            }
            IndexedReadEvent::Message { header, data } => {
                visit(header.channel_id, header.log_time, data)?;
            }
        }
    }
    Ok(())
}

/// Each cloud with the image closest to it in stamp, within the tolerance.
fn pair(images: &[MsgAt], clouds: &[MsgAt]) -> (Vec<BagFrame>, usize) {
    let mut by_stamp: Vec<&MsgAt> = images.iter().collect();
    by_stamp.sort_by_key(|m| m.stamp_ns);
    let tol = (PAIR_TOLERANCE_S * 1e9) as i64;
    let first = clouds.first().map_or(0, |c| c.stamp_ns);
    let mut frames = Vec::with_capacity(clouds.len());
    let mut unpaired = 0;
    for (i, c) in clouds.iter().enumerate() {
        let k = by_stamp.partition_point(|m| m.stamp_ns < c.stamp_ns);
        let best = [k.checked_sub(1), Some(k)]
            .into_iter()
            .flatten()
            .filter_map(|k| by_stamp.get(k))
            .min_by_key(|m| (m.stamp_ns - c.stamp_ns).abs())
            .filter(|m| (m.stamp_ns - c.stamp_ns).abs() <= tol);
        match best {
            Some(m) => frames.push(BagFrame {
                cloud_index: i,
                stamp_s: (c.stamp_ns - first) as f64 * 1e-9,
                image: **m,
                cloud: *c,
            }),
            None => unpaired += 1,
        }
    }
    (frames, unpaired)
}

/// The `.msg` definitions rosbag2 stores as each topic's schema (`ros2msg`: the type, then each
/// type it uses after a line of `=`).
mod definitions {
    pub const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
    pub const TIME: &str = "int32 sec\nuint32 nanosec\n";
    pub const IMAGE: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n\
        uint8 is_bigendian\nuint32 step\nuint8[] data\n";
    pub const CAMERA_INFO: &str = "std_msgs/Header header\nuint32 height\nuint32 width\n\
        string distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\n\
        uint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n";
    pub const ROI: &str =
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n";
    pub const POINT_CLOUD2: &str = "std_msgs/Header header\nuint32 height\nuint32 width\n\
        sensor_msgs/PointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\n\
        uint8[] data\nbool is_dense\n";
    pub const POINT_FIELD: &str = "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\n\
        uint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\n\
        uint32 offset\nuint8 datatype\nuint32 count\n";

    pub fn schema(main: &str, deps: &[(&str, &str)]) -> String {
        let mut s = main.to_string();
        for (name, def) in deps {
            s.push_str(&"=".repeat(80));
            s.push_str(&format!("\nMSG: {name}\n{def}"));
        }
        s
    }
}

/// Why a bag could not be written.
#[derive(Debug)]
pub struct WriteError {
    pub path: PathBuf,
    pub problem: String,
}

impl std::fmt::Display for WriteError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.problem)
    }
}

impl std::error::Error for WriteError {}

/// Writes frames as a rosbag2 bag folder: `DIR/metadata.yaml` and `DIR/<name>_0.mcap`, with the
/// topics of [`BagTopics`] (raw `rgb8`/`mono8` images).
pub struct BagWriter {
    dir: PathBuf,
    file: PathBuf,
    writer: mcap::Writer<std::io::BufWriter<File>>,
    topics: BagTopics,
    channels: [u16; 3],
    counts: [u64; 3],
    sequence: u32,
    first_ns: Option<u64>,
    last_ns: u64,
}

#[derive(Clone, Copy)]
enum Topic {
    Image = 0,
    CameraInfo = 1,
    Cloud = 2,
}

impl BagWriter {
    pub fn create(dir: &Path, topics: BagTopics) -> Result<BagWriter, WriteError> {
        let fail = |p: &Path, e: &dyn std::fmt::Display| WriteError {
            path: p.to_path_buf(),
            problem: e.to_string(),
        };
        std::fs::create_dir_all(dir).map_err(|e| fail(dir, &e))?;
        let name = dir
            .file_name()
            .map_or("bag".into(), |n| n.to_string_lossy().into_owned());
        let file = dir.join(format!("{name}_0.mcap"));
        let out = File::create(&file).map_err(|e| fail(&file, &e))?;
        let mut writer = mcap::WriteOptions::new()
            .profile("ros2")
            // rosbag2's own default: frames stay readable by any MCAP reader, no codec needed.
            .compression(None)
            .create(std::io::BufWriter::new(out))
            .map_err(|e| fail(&file, &e))?;
        use definitions::*;
        let header_deps = [
            ("std_msgs/Header", HEADER),
            ("builtin_interfaces/Time", TIME),
        ];
        let schemas = [
            (IMAGE_TYPE, schema(IMAGE, &header_deps), &topics.image),
            (
                CAMERA_INFO_TYPE,
                schema(
                    CAMERA_INFO,
                    &[
                        header_deps[0],
                        header_deps[1],
                        ("sensor_msgs/RegionOfInterest", ROI),
                    ],
                ),
                &topics.camera_info,
            ),
            (
                POINT_CLOUD2_TYPE,
                schema(
                    POINT_CLOUD2,
                    &[
                        header_deps[0],
                        header_deps[1],
                        ("sensor_msgs/PointField", POINT_FIELD),
                    ],
                ),
                &topics.cloud,
            ),
        ];
        let mut channels = [0u16; 3];
        for (i, (ty, def, topic)) in schemas.iter().enumerate() {
            let schema = writer
                .add_schema(ty, "ros2msg", def.as_bytes())
                .map_err(|e| fail(&file, &e))?;
            channels[i] = writer
                .add_channel(schema, topic, "cdr", &BTreeMap::new())
                .map_err(|e| fail(&file, &e))?;
        }
        Ok(BagWriter {
            dir: dir.to_path_buf(),
            file,
            writer,
            topics,
            channels,
            counts: [0; 3],
            sequence: 0,
            first_ns: None,
            last_ns: 0,
        })
    }

    fn write(&mut self, topic: Topic, log_time_ns: u64, data: &[u8]) -> Result<(), WriteError> {
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[topic as usize],
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|e| WriteError {
                path: self.file.clone(),
                problem: e.to_string(),
            })?;
        self.sequence += 1;
        self.counts[topic as usize] += 1;
        self.first_ns.get_or_insert(log_time_ns);
        self.last_ns = self.last_ns.max(log_time_ns);
        Ok(())
    }

    pub fn write_camera_info(
        &mut self,
        log_time_ns: u64,
        m: &CameraInfo,
    ) -> Result<(), WriteError> {
        self.write(Topic::CameraInfo, log_time_ns, &encode(m))
    }

    pub fn write_image(&mut self, log_time_ns: u64, m: &Image<ByteBuf>) -> Result<(), WriteError> {
        self.write(Topic::Image, log_time_ns, &encode(m))
    }

    pub fn write_cloud(
        &mut self,
        log_time_ns: u64,
        m: &PointCloud2<ByteBuf>,
    ) -> Result<(), WriteError> {
        self.write(Topic::Cloud, log_time_ns, &encode(m))
    }

    /// Close the MCAP file (its summary and index) and write `metadata.yaml`.
    pub fn finish(mut self) -> Result<PathBuf, WriteError> {
        self.writer.finish().map_err(|e| WriteError {
            path: self.file.clone(),
            problem: e.to_string(),
        })?;
        let start = self.first_ns.unwrap_or(0);
        let duration = self.last_ns.saturating_sub(start);
        let total: u64 = self.counts.iter().sum();
        let file_name = self
            .file
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        let topics = [
            (&self.topics.image, IMAGE_TYPE, self.counts[0]),
            (&self.topics.camera_info, CAMERA_INFO_TYPE, self.counts[1]),
            (&self.topics.cloud, POINT_CLOUD2_TYPE, self.counts[2]),
        ];
        let mut yaml = format!(
            "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  \
             duration:\n    nanoseconds: {duration}\n  starting_time:\n    \
             nanoseconds_since_epoch: {start}\n  message_count: {total}\n  \
             topics_with_message_count:\n"
        );
        for (name, ty, count) in topics {
            yaml.push_str(&format!(
                "    - topic_metadata:\n        name: {name}\n        type: {ty}\n        \
                 serialization_format: cdr\n        offered_qos_profiles: \"\"\n      \
                 message_count: {count}\n"
            ));
        }
        yaml.push_str(&format!(
            "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n    \
             - {file_name}\n  files:\n    - path: {file_name}\n      starting_time:\n        \
             nanoseconds_since_epoch: {start}\n      duration:\n        nanoseconds: {duration}\n      \
             message_count: {total}\n"
        ));
        let meta = self.dir.join("metadata.yaml");
        std::fs::write(&meta, yaml).map_err(|e| WriteError {
            path: meta.clone(),
            problem: e.to_string(),
        })?;
        Ok(self.dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros_msgs::{Time, image_of_frame, xyzi_cloud};
    use calib_core::{CameraModel, Intrinsics, PixelFormat};

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("calib-bag-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn header(ns: u64) -> Header {
        Header {
            stamp: Time::from_ns(ns),
            frame_id: "f".into(),
        }
    }

    fn camera() -> Camera {
        Camera {
            k: Intrinsics {
                fx: 50.0,
                fy: 51.0,
                cx: 2.0,
                cy: 1.5,
                width: 4,
                height: 3,
            },
            model: CameraModel::OpenCv([-0.1, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        }
    }

    fn frame_image(v: u8) -> FrameImage {
        FrameImage {
            width: 4,
            height: 3,
            format: PixelFormat::Rgb8,
            data: (0..36).map(|i| v.wrapping_add(i)).collect(),
        }
    }

    /// Three clouds at 0, 100 and 200 ms; images at 0 and 210 ms (the 100 ms cloud has none).
    fn write_bag(dir: &Path, cloud_step: u32) -> PathBuf {
        let mut w = BagWriter::create(dir, BagTopics::default()).unwrap();
        for (ns, v) in [(0u64, 1u8), (210_000_000, 2)] {
            w.write_camera_info(ns, &CameraInfo::of_camera(header(ns), &camera()))
                .unwrap();
            w.write_image(ns, &image_of_frame(header(ns), &frame_image(v)))
                .unwrap();
        }
        for (i, ns) in [0u64, 100_000_000, 200_000_000].into_iter().enumerate() {
            let mut c = xyzi_cloud(header(ns), &[[i as f32, 2.0, 3.0, 0.5]; 5]);
            c.point_step = cloud_step;
            w.write_cloud(ns, &c).unwrap();
        }
        w.finish().unwrap()
    }

    #[test]
    fn frames_round_trip_through_a_bag_and_pair_by_stamp() {
        let dir = write_bag(&scratch("roundtrip"), 16);
        assert!(dir.join("metadata.yaml").is_file());
        let bag = Bag::open(&dir, BagTopics::default()).unwrap();
        assert_eq!(bag.camera, camera());
        assert!(!bag.compressed);
        assert_eq!(bag.unpaired_clouds, 1);
        let idx: Vec<usize> = bag.frames.iter().map(|f| f.cloud_index).collect();
        assert_eq!(idx, vec![0, 2]);
        assert!((bag.frames[1].stamp_s - 0.2).abs() < 1e-12);
        let (image, (scan, _)) = bag.load(1).unwrap();
        assert_eq!(image.data, frame_image(2).data);
        assert_eq!(scan, vec![[2.0, 2.0, 3.0, 0.5]; 5]);
        // The .mcap file alone reads the same.
        let file = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "mcap"))
            .unwrap();
        assert_eq!(
            Bag::open(&file, BagTopics::default()).unwrap().frames.len(),
            2
        );
    }

    #[test]
    fn bad_bags_are_refused_with_the_file_and_topic_named() {
        let dir = write_bag(&scratch("bad"), 16);
        let topics = BagTopics {
            cloud: "/velodyne_points".into(),
            ..BagTopics::default()
        };
        let e = Bag::open(&dir, topics).unwrap_err().to_string();
        assert!(
            e.contains("no topic /velodyne_points") && e.contains("/lidar/points"),
            "{e}"
        );
        let topics = BagTopics {
            cloud: DEFAULT_IMAGE_TOPIC.into(),
            ..BagTopics::default()
        };
        let e = Bag::open(&dir, topics).unwrap_err().to_string();
        assert!(e.contains("carries sensor_msgs/msg/Image"), "{e}");
        // A cloud whose fields do not fit its point_step: the frame is refused, naming the topic.
        let dir = write_bag(&scratch("step"), 12);
        let bag = Bag::open(&dir, BagTopics::default()).unwrap();
        let e = bag.load(0).unwrap_err().to_string();
        assert!(
            e.contains("/lidar/points") && e.contains("point_step 12"),
            "{e}"
        );
        // A recording cut short has no summary.
        let file = dir.join(format!(
            "{}_0.mcap",
            dir.file_name().unwrap().to_string_lossy()
        ));
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
        let e = Bag::open(&dir, BagTopics::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("_0.mcap") && e.contains("summary"), "{e}");
        let empty = scratch("empty");
        std::fs::create_dir_all(&empty).unwrap();
        let e = Bag::open(&empty, BagTopics::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("no .mcap file"), "{e}");
    }
}
