//! The daemon's persisted state: the last accepted extrinsic (and the estimated time offset), so
//! that a restart (or a crash) resumes from it. The one place bincode is used.
//!
//! File layout: `b"CALS"`, format version (u32 LE), body length (u32 LE), bincode body, CRC-32 of the
//! body (u32 LE). Written to `<file>.tmp`, synced, then renamed over the file: a crash leaves either
//! the old or the new state, never a torn one.

use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use bincode::{Decode, Encode};

const MAGIC: &[u8; 4] = b"CALS";
/// Bumped when [`PersistedState`] changes; version 1 (without the time offset) is still read.
pub const FORMAT_VERSION: u32 = 2;
const HEADER: usize = 12;

#[derive(Clone, Debug, PartialEq, Encode, Decode)]
pub struct PersistedState {
    /// Row-major 4×4 `T_cam_lidar`.
    pub t_cam_lidar: [f64; 16],
    pub confidence: f64,
    /// LiDAR scan sequence of the estimate.
    pub lidar_sequence: u64,
    /// Accepted updates since the state file was first written.
    pub accepted_updates: u64,
    /// The deployment prefix that wrote it.
    pub prefix: String,
    /// The LiDAR-to-image time offset estimated online (seconds), when the rig states none.
    pub time_offset_s: Option<f64>,
}

/// Format version 1's body.
#[derive(Decode)]
struct PersistedStateV1 {
    t_cam_lidar: [f64; 16],
    confidence: f64,
    lidar_sequence: u64,
    accepted_updates: u64,
    prefix: String,
}

impl From<PersistedStateV1> for PersistedState {
    fn from(s: PersistedStateV1) -> Self {
        PersistedState {
            t_cam_lidar: s.t_cam_lidar,
            confidence: s.confidence,
            lidar_sequence: s.lidar_sequence,
            accepted_updates: s.accepted_updates,
            prefix: s.prefix,
            time_offset_s: None,
        }
    }
}

/// Why a state file could not be used.
#[derive(Debug)]
pub enum StateError {
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    Corrupt {
        path: PathBuf,
        problem: String,
    },
}

impl fmt::Display for StateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StateError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            StateError::Corrupt { path, problem } => write!(f, "{}: {problem}", path.display()),
        }
    }
}

impl std::error::Error for StateError {}

fn config() -> impl bincode::config::Config {
    bincode::config::standard()
}

/// The bytes of a state file.
pub fn encode(state: &PersistedState) -> Vec<u8> {
    // Encoding a plain struct into a Vec cannot fail.
    let body = bincode::encode_to_vec(state, config()).unwrap_or_default();
    let mut out = Vec::with_capacity(HEADER + body.len() + 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(body.len() as u32).to_le_bytes());
    out.extend_from_slice(&body);
    out.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
    out
}

/// Parse the bytes of a state file; the error says what is wrong.
pub fn decode(bytes: &[u8]) -> Result<PersistedState, String> {
    if bytes.len() < HEADER + 4 {
        return Err(format!("truncated: {} bytes", bytes.len()));
    }
    if &bytes[..4] != MAGIC {
        return Err("not a calibrator state file (bad magic)".into());
    }
    let u32_at =
        |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    let version = u32_at(4);
    if version != FORMAT_VERSION && version != 1 {
        return Err(format!(
            "format version {version}, this build reads 1 to {FORMAT_VERSION}"
        ));
    }
    let len = u32_at(8) as usize;
    if bytes.len() != HEADER + len + 4 {
        return Err(format!(
            "length field says {len} body bytes, the file has {}",
            bytes.len().saturating_sub(HEADER + 4)
        ));
    }
    let body = &bytes[HEADER..HEADER + len];
    let crc = u32_at(HEADER + len);
    if crc32fast::hash(body) != crc {
        return Err("checksum mismatch".into());
    }
    let undecodable = |e: bincode::error::DecodeError| format!("undecodable body: {e}");
    let (state, used): (PersistedState, usize) = if version == 1 {
        let (v1, used): (PersistedStateV1, usize) =
            bincode::decode_from_slice(body, config()).map_err(undecodable)?;
        (v1.into(), used)
    } else {
        bincode::decode_from_slice(body, config()).map_err(undecodable)?
    };
    if used != len {
        return Err(format!("body has {} trailing bytes", len - used));
    }
    if state.t_cam_lidar.iter().any(|v| !v.is_finite())
        || calib_core::geometry::pose_from_row_major(&state.t_cam_lidar).is_none()
    {
        return Err("stored T_cam_lidar is not a finite rigid transform".into());
    }
    if state.time_offset_s.is_some_and(|t| !t.is_finite()) {
        return Err("stored time_offset_s is not finite".into());
    }
    Ok(state)
}

pub fn read(path: &Path) -> Result<PersistedState, StateError> {
    let bytes = std::fs::read(path).map_err(|source| StateError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode(&bytes).map_err(|problem| StateError::Corrupt {
        path: path.to_path_buf(),
        problem,
    })
}

/// Write atomically: temporary file, fsync, rename, fsync of the folder.
pub fn write(path: &Path, state: &PersistedState) -> Result<(), StateError> {
    let io = |source| StateError::Io {
        path: path.to_path_buf(),
        source,
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(io)?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(&encode(state)).map_err(io)?;
    f.sync_all().map_err(io)?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(io)?;
    // The rename is durable once the folder entry is.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// The default state file of a prefix: `$XDG_STATE_HOME/calib-sidecar/<prefix>.state`, else
/// `$HOME/.local/state/calib-sidecar/<prefix>.state`, else the working directory.
pub fn default_path(prefix: &str) -> PathBuf {
    let base = std::env::var_os("XDG_STATE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/state")))
        .unwrap_or_else(|| PathBuf::from("."));
    base.join("calib-sidecar").join(format!("{prefix}.state"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample() -> PersistedState {
        let mut t = [0.0; 16];
        t[0] = 1.0;
        t[5] = 1.0;
        t[10] = 1.0;
        t[15] = 1.0;
        t[3] = 0.27;
        PersistedState {
            t_cam_lidar: t,
            confidence: 0.93,
            lidar_sequence: 41,
            accepted_updates: 3,
            prefix: "calib".into(),
            time_offset_s: Some(0.004),
        }
    }

    #[test]
    fn roundtrip_and_atomic_write() {
        let dir = std::env::temp_dir().join(format!("calib-state-test-{}", std::process::id()));
        let path = dir.join("s.state");
        write(&path, &sample()).expect("write");
        assert_eq!(read(&path).expect("read"), sample());
        assert!(!dir.join("s.state.tmp").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn every_corruption_is_refused() {
        let good = encode(&sample());
        for cut in 0..good.len() {
            assert!(decode(&good[..cut]).is_err(), "truncated at {cut} accepted");
        }
        for i in 0..good.len() {
            let mut b = good.clone();
            b[i] ^= 0x40;
            assert!(decode(&b).is_err(), "bit flip at byte {i} accepted");
        }
        let mut not_rigid = sample();
        not_rigid.t_cam_lidar[0] = 2.0;
        assert!(decode(&encode(&not_rigid)).is_err());
    }

    #[test]
    fn a_version_1_file_is_read_without_a_time_offset() {
        let s = sample();
        let body = bincode::encode_to_vec(
            (
                &s.t_cam_lidar,
                s.confidence,
                s.lidar_sequence,
                s.accepted_updates,
                &s.prefix,
            ),
            config(),
        )
        .expect("encodes");
        let mut b = Vec::new();
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&1u32.to_le_bytes());
        b.extend_from_slice(&(body.len() as u32).to_le_bytes());
        b.extend_from_slice(&body);
        b.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        let read = decode(&b).expect("version 1 reads");
        assert_eq!(read.time_offset_s, None);
        assert_eq!(read.t_cam_lidar, s.t_cam_lidar);
        assert_eq!(read.prefix, s.prefix);
        // A future version is refused, naming both.
        b[4] = 3;
        let e = decode(&b).expect_err("version 3 refused");
        assert!(e.contains('3') && e.contains("1 to 2"), "{e}");
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = decode(&bytes);
        }

        #[test]
        fn arbitrary_body_with_valid_frame_never_panics(body in proptest::collection::vec(any::<u8>(), 0..120)) {
            let mut b = Vec::new();
            b.extend_from_slice(MAGIC);
            b.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
            b.extend_from_slice(&(body.len() as u32).to_le_bytes());
            b.extend_from_slice(&body);
            b.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
            let _ = decode(&b);
        }
    }
}
