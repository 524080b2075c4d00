//! Cambridge Landmarks layout: `dataset_train.txt` / `dataset_test.txt`, three header lines,
//! then `seqN/frameNNNNN.png x y z qw qx qy qz`: the camera centre and the world-to-camera
//! rotation quaternion. Converted here into posegnn's camera-to-world convention.

use std::path::Path;

use super::{DatasetError, Frame, Split, parse_floats, read_text};
use crate::pose::Pose;

/// Reads a Cambridge Landmarks scene directory.
pub fn load(dir: &Path) -> Result<Split, DatasetError> {
    Ok(Split {
        train: read_list(dir, &dir.join("dataset_train.txt"))?,
        test: read_list(dir, &dir.join("dataset_test.txt"))?,
    })
}

/// Parses one list file; images are resolved relative to `dir`.
pub fn read_list(dir: &Path, file: &Path) -> Result<Vec<Frame>, DatasetError> {
    let text = read_text(file)?;
    let mut frames = Vec::new();
    for (i, line) in text.lines().enumerate().skip(3) {
        let line_no = i + 1;
        let bad = |message: String| DatasetError::Parse {
            path: file.to_path_buf(),
            line: line_no,
            message,
        };
        let mut parts = line.split_whitespace();
        let Some(name) = parts.next() else {
            continue;
        };
        let rest: Vec<&str> = parts.collect();
        let values = parse_floats(file, line_no, &rest.join(" "))?;
        let [x, y, z, qw, qx, qy, qz] = values[..] else {
            return Err(bad(format!(
                "expected an image and 7 numbers, found {} numbers",
                values.len()
            )));
        };
        let pose = Pose::from_cambridge([x, y, z], [qw, qx, qy, qz]).map_err(|source| {
            DatasetError::Pose {
                path: file.to_path_buf(),
                line: line_no,
                source,
            }
        })?;
        let (sequence, frame_name) = name.split_once('/').unwrap_or(("", name));
        let index = frame_name
            .trim_start_matches(|c: char| !c.is_ascii_digit())
            .split('.')
            .next()
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| bad(format!("cannot read a frame number from '{name}'")))?;
        let image = dir.join(name);
        if !image.is_file() {
            return Err(bad(format!("no image {}", image.display())));
        }
        frames.push(Frame {
            id: name.trim_end_matches(".png").to_string(),
            image,
            depth: None,
            pose,
            sequence: sequence.to_string(),
            index,
        });
    }
    if frames.is_empty() {
        return Err(DatasetError::Missing {
            path: file.to_path_buf(),
            what: "the list holds no frames".into(),
        });
    }
    Ok(frames)
}
