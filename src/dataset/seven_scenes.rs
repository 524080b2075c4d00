//! Microsoft 7-Scenes layout: `<scene>/seq-NN/frame-NNNNNN.color.{png,jpg}` with a 4x4
//! camera-to-world `frame-NNNNNN.pose.txt` beside each image, and `TrainSplit.txt` /
//! `TestSplit.txt` listing sequences (`sequence1`). Explicit split files listing frame stems
//! (`seq-01/frame-000000`, one per line) override the official split.

use std::path::{Path, PathBuf};

use super::{DatasetError, Frame, Split, parse_floats, read_text};
use crate::pose::Pose;

/// Which split files to use; `None` falls back to the dataset's own.
#[derive(Debug, Clone, Default)]
pub struct SplitFiles {
    /// Frame stems of the training set.
    pub train: Option<PathBuf>,
    /// Frame stems of the test set.
    pub test: Option<PathBuf>,
}

/// Reads a 7-Scenes scene directory.
///
/// Split precedence: the explicit files given; else the official `TrainSplit.txt` /
/// `TestSplit.txt`; else `split-train.txt` / `split-test.txt` in the scene directory.
pub fn load(dir: &Path, split: &SplitFiles) -> Result<Split, DatasetError> {
    let pick = |explicit: &Option<PathBuf>,
                official: &str,
                stems: &str|
     -> Result<Vec<Frame>, DatasetError> {
        if let Some(file) = explicit {
            return frames_from_stems(dir, file);
        }
        let official = dir.join(official);
        if official.is_file() {
            return frames_from_sequences(dir, &official);
        }
        let stems_file = dir.join(stems);
        if stems_file.is_file() {
            return frames_from_stems(dir, &stems_file);
        }
        Err(DatasetError::Missing {
            path: official,
            what: format!(
                "no split: neither this file nor {} exists",
                stems_file.display()
            ),
        })
    };
    Ok(Split {
        train: pick(&split.train, "TrainSplit.txt", "split-train.txt")?,
        test: pick(&split.test, "TestSplit.txt", "split-test.txt")?,
    })
}

/// Reads a 4x4 camera-to-world pose file (any whitespace, CRLF line ends).
pub fn read_pose(path: &Path) -> Result<Pose, DatasetError> {
    let text = read_text(path)?;
    let mut rows = Vec::with_capacity(4);
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let values = parse_floats(path, i + 1, line)?;
        if values.len() != 4 {
            return Err(DatasetError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                message: format!("expected 4 numbers, found {}", values.len()),
            });
        }
        rows.push((i + 1, [values[0], values[1], values[2], values[3]]));
    }
    if rows.len() != 4 {
        return Err(DatasetError::Parse {
            path: path.to_path_buf(),
            line: text.lines().count().max(1),
            message: format!("expected 4 rows of a 4x4 matrix, found {}", rows.len()),
        });
    }
    let m = [rows[0].1, rows[1].1, rows[2].1, rows[3].1];
    Pose::from_matrix(&m).map_err(|source| DatasetError::Pose {
        path: path.to_path_buf(),
        line: 1,
        source,
    })
}

/// The frame `seq-NN/frame-NNNNNN`, with its image (PNG preferred, else JPEG) and pose.
fn frame(dir: &Path, stem: &str, listed_in: &Path, line: usize) -> Result<Frame, DatasetError> {
    let bad = |message: String| DatasetError::Parse {
        path: listed_in.to_path_buf(),
        line,
        message,
    };
    let (sequence, name) = stem
        .split_once('/')
        .ok_or_else(|| bad(format!("'{stem}' is not of the form seq-NN/frame-NNNNNN")))?;
    let index = name
        .strip_prefix("frame-")
        .and_then(|n| n.parse::<usize>().ok())
        .ok_or_else(|| bad(format!("'{name}' is not of the form frame-NNNNNN")))?;
    let base = dir.join(sequence).join(name);
    let image = ["color.png", "color.jpg"]
        .iter()
        .map(|ext| base.with_extension(ext))
        .find(|p| p.is_file())
        .ok_or_else(|| bad(format!("no image {}.color.png or .jpg", base.display())))?;
    let pose_path = base.with_extension("pose.txt");
    if !pose_path.is_file() {
        return Err(bad(format!("no pose file {}", pose_path.display())));
    }
    let depth = Some(base.with_extension("depth.png")).filter(|p| p.is_file());
    Ok(Frame {
        id: stem.to_string(),
        image,
        depth,
        pose: read_pose(&pose_path)?,
        sequence: sequence.to_string(),
        index,
    })
}

/// The frames a file of frame stems (`seq-NN/frame-NNNNNN`, one per line) lists.
pub fn frames_from_stems(dir: &Path, file: &Path) -> Result<Vec<Frame>, DatasetError> {
    let text = read_text(file)?;
    let mut frames = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let stem = line.trim();
        if stem.is_empty() || stem.starts_with('#') {
            continue;
        }
        let stem = stem
            .trim_end_matches(".color.png")
            .trim_end_matches(".color.jpg");
        frames.push(frame(dir, stem, file, i + 1)?);
    }
    if frames.is_empty() {
        return Err(DatasetError::Missing {
            path: file.to_path_buf(),
            what: "the split lists no frames".into(),
        });
    }
    Ok(frames)
}

fn frames_from_sequences(dir: &Path, file: &Path) -> Result<Vec<Frame>, DatasetError> {
    let text = read_text(file)?;
    let mut frames = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let entry = line.trim();
        if entry.is_empty() {
            continue;
        }
        let n: usize = entry
            .strip_prefix("sequence")
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| DatasetError::Parse {
                path: file.to_path_buf(),
                line: i + 1,
                message: format!("'{entry}' is not of the form sequenceN"),
            })?;
        let sequence = format!("seq-{n:02}");
        let seq_dir = dir.join(&sequence);
        let entries = std::fs::read_dir(&seq_dir).map_err(|source| DatasetError::Io {
            path: seq_dir.clone(),
            source,
        })?;
        let mut names: Vec<String> = entries
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .filter_map(|n| n.strip_suffix(".pose.txt").map(str::to_string))
            .collect();
        names.sort();
        for name in names {
            frames.push(frame(dir, &format!("{sequence}/{name}"), file, i + 1)?);
        }
    }
    Ok(frames)
}
