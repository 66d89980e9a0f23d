//! One error type for everything read from disk: it always names the file, and the line when the
//! problem has one.

use std::path::{Path, PathBuf};

#[derive(Debug)]
pub enum ReadError {
    /// The file could not be read at all.
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file was read but its content is wrong.
    Format {
        path: PathBuf,
        line: Option<usize>,
        problem: String,
    },
}

impl ReadError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        ReadError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub fn format(path: &Path, problem: String) -> Self {
        ReadError::Format {
            path: path.to_path_buf(),
            line: None,
            problem,
        }
    }
    pub fn at_line(path: &Path, line: usize, problem: String) -> Self {
        ReadError::Format {
            path: path.to_path_buf(),
            line: Some(line),
            problem,
        }
    }
    pub fn path(&self) -> &Path {
        match self {
            ReadError::Io { path, .. } | ReadError::Format { path, .. } => path,
        }
    }
}

impl std::fmt::Display for ReadError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReadError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            ReadError::Format {
                path,
                line: Some(l),
                problem,
            } => write!(f, "{}, line {l}: {problem}", path.display()),
            ReadError::Format {
                path,
                line: None,
                problem,
            } => write!(f, "{}: {problem}", path.display()),
        }
    }
}

impl std::error::Error for ReadError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ReadError::Io { source, .. } => Some(source),
            ReadError::Format { .. } => None,
        }
    }
}
