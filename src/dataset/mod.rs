//! Posed image collections: the frames of a scene, each with its camera-to-world pose, split
//! into training and test sets.

pub mod cambridge;
pub mod depth;
pub mod features;
pub mod seven_scenes;
pub mod synthetic;

use std::path::{Path, PathBuf};

use crate::pose::{Pose, PoseError};

/// One posed image.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Stable identifier, the frame's path stem relative to the dataset (`seq-01/frame-000000`).
    pub id: String,
    /// The image file.
    pub image: PathBuf,
    /// Its depth image (16-bit PNG, millimetres), where the dataset has one.
    pub depth: Option<PathBuf>,
    /// Ground-truth camera-to-world pose.
    pub pose: Pose,
    /// The sequence the frame belongs to (`seq-01`), for temporal-neighbour exclusion.
    pub sequence: String,
    /// The frame's index within its sequence.
    pub index: usize,
}

/// A dataset's training and test frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Split {
    /// Frames the map is built from.
    pub train: Vec<Frame>,
    /// Frames held out for evaluation.
    pub test: Vec<Frame>,
}

/// Why a dataset could not be read; always names the file (and the line, where there is one).
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file or directory could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A line could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A pose is not a valid rigid transform.
    #[error("{path}:{line}: invalid pose: {source}")]
    Pose {
        /// The file.
        path: PathBuf,
        /// 1-based line number (1 for a whole-file pose).
        line: usize,
        /// Why.
        source: PoseError,
    },
    /// Something the layout requires is absent.
    #[error("{path}: {what}")]
    Missing {
        /// Where it was looked for.
        path: PathBuf,
        /// What is missing.
        what: String,
    },
}

pub(crate) fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Parses whitespace-separated floats (spaces, tabs, CRLF) on one line.
pub(crate) fn parse_floats(path: &Path, line: usize, text: &str) -> Result<Vec<f64>, DatasetError> {
    text.split_whitespace()
        .map(|tok| {
            tok.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| DatasetError::Parse {
                    path: path.to_path_buf(),
                    line,
                    message: format!("'{tok}' is not a finite number"),
                })
        })
        .collect()
}

/// The cameras of a scene directory: `calibration.json` where there is one, else `None` (the
/// caller decides what a scene without one means).
pub fn calibration(dir: &Path) -> Result<Option<depth::Calibration>, DatasetError> {
    let path = dir.join("calibration.json");
    path.is_file()
        .then(|| depth::Calibration::read(&path))
        .transpose()
}

/// Reads a scene in either layout: Cambridge Landmarks when `dataset_train.txt` is present,
/// 7-Scenes otherwise (explicit split files apply to 7-Scenes only).
pub fn load(dir: &Path, split: &seven_scenes::SplitFiles) -> Result<Split, DatasetError> {
    if !dir.is_dir() {
        return Err(DatasetError::Missing {
            path: dir.to_path_buf(),
            what: "no such dataset directory".into(),
        });
    }
    if dir.join("dataset_train.txt").is_file() && split.train.is_none() && split.test.is_none() {
        cambridge::load(dir)
    } else {
        seven_scenes::load(dir, split)
    }
}
