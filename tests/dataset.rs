//! Dataset readers on the shared fixtures (both 7-Scenes forms) and on a Cambridge Landmarks
//! scene written here.

mod common;

use posegnn::dataset::{DatasetError, cambridge, seven_scenes};
use posegnn::pose::Pose;

#[test]
fn official_layout_with_tabs_and_crlf() {
    let Some(dir) = common::file("data/fixtures/stairs-official-layout") else {
        return;
    };
    let split = seven_scenes::load(&dir, &Default::default()).unwrap();
    // TrainSplit: sequences 2, 3, 5, 6; TestSplit: 1, 4; three frames each.
    assert_eq!(split.train.len(), 12);
    assert_eq!(split.test.len(), 6);
    let seqs: Vec<&str> = split.test.iter().map(|f| f.sequence.as_str()).collect();
    assert_eq!(
        seqs,
        ["seq-01", "seq-01", "seq-01", "seq-04", "seq-04", "seq-04"]
    );
    let first = &split.test[0];
    assert_eq!(first.id, "seq-01/frame-000000");
    assert_eq!(first.index, 0);
    // seq-01/frame-000000.pose.txt, first row: 9.3817085e-001 ... -1.4903377e+000.
    assert!((first.pose.position[0] - -1.4903377).abs() < 1e-9);
    assert!(first.pose.rotation[0] >= 0.0);
    let m = first.pose.to_matrix();
    assert!((m[0][0] - 0.93817085).abs() < 1e-3, "{m:?}");
}

#[test]
fn explicit_split_files_list_frame_stems() {
    let Some(dir) = common::file("data/fixtures/redkitchen-40") else {
        return;
    };
    let split = seven_scenes::load(&dir, &Default::default()).unwrap();
    assert_eq!((split.train.len(), split.test.len()), (30, 10));
    assert_eq!(split.train[1].id, "seq-01/frame-000020");
    assert_eq!(split.train[1].index, 20);
    assert!(
        split.train[1]
            .image
            .ends_with("seq-01/frame-000020.color.jpg")
    );
}

#[test]
fn explicit_split_overrides_the_official_one() {
    let Some(dir) = common::file("data/fixtures/stairs-official-layout") else {
        return;
    };
    let tmp = common::scratch("explicit-split");
    let train = tmp.join("train.txt");
    std::fs::write(&train, "seq-02/frame-000001\r\nseq-05/frame-000000\n").unwrap();
    let files = seven_scenes::SplitFiles {
        train: Some(train),
        test: None,
    };
    let split = seven_scenes::load(&dir, &files).unwrap();
    let ids: Vec<&str> = split.train.iter().map(|f| f.id.as_str()).collect();
    assert_eq!(ids, ["seq-02/frame-000001", "seq-05/frame-000000"]);
    assert_eq!(
        split.test.len(),
        6,
        "the test side still comes from TestSplit.txt"
    );
}

#[test]
fn errors_name_the_file_and_line() {
    let tmp = common::scratch("seven-scenes-errors");
    std::fs::create_dir_all(tmp.join("seq-01")).unwrap();
    std::fs::write(tmp.join("seq-01/frame-000000.color.png"), b"").unwrap();
    std::fs::write(
        tmp.join("seq-01/frame-000000.pose.txt"),
        "1 0 0 0\n0 1 0 0\n0 0 1 oops\n0 0 0 1\n",
    )
    .unwrap();
    std::fs::write(tmp.join("split-train.txt"), "seq-01/frame-000000\n").unwrap();
    std::fs::write(
        tmp.join("split-test.txt"),
        "seq-01/frame-000000\nseq-01/frame-000009\n",
    )
    .unwrap();
    let err = seven_scenes::load(&tmp, &Default::default()).unwrap_err();
    assert!(matches!(err, DatasetError::Parse { line: 3, .. }), "{err}");
    assert!(err.to_string().contains("frame-000000.pose.txt:3"), "{err}");
    assert!(err.to_string().contains("oops"), "{err}");

    std::fs::write(
        tmp.join("seq-01/frame-000000.pose.txt"),
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    let err = seven_scenes::load(&tmp, &Default::default()).unwrap_err();
    assert!(err.to_string().contains("split-test.txt:2"), "{err}");
    assert!(err.to_string().contains("frame-000009"), "{err}");

    std::fs::remove_file(tmp.join("split-test.txt")).unwrap();
    let err = seven_scenes::load(&tmp, &Default::default()).unwrap_err();
    assert!(matches!(err, DatasetError::Missing { .. }), "{err}");
    assert!(err.to_string().contains("TestSplit.txt"), "{err}");

    let bad_rows = tmp.join("rows.pose.txt");
    std::fs::write(&bad_rows, "1 0 0 0\n0 1 0 0\n").unwrap();
    assert!(
        seven_scenes::read_pose(&bad_rows)
            .unwrap_err()
            .to_string()
            .contains("4 rows")
    );
}

#[test]
fn cambridge_lists_convert_to_camera_to_world() {
    let tmp = common::scratch("cambridge");
    std::fs::create_dir_all(tmp.join("seq1")).unwrap();
    std::fs::write(tmp.join("seq1/frame00001.png"), b"").unwrap();
    std::fs::write(tmp.join("seq1/frame00002.png"), b"").unwrap();
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n";
    // World-to-camera Rz(-90): the camera-to-world orientation is Rz(+90).
    std::fs::write(
        tmp.join("dataset_train.txt"),
        format!("{header}seq1/frame00001.png 10 0 5 {h} 0 0 {}\n", -h),
    )
    .unwrap();
    std::fs::write(
        tmp.join("dataset_test.txt"),
        format!("{header}seq1/frame00002.png 1 2 3 1 0 0 0\n"),
    )
    .unwrap();
    let split = cambridge::load(&tmp).unwrap();
    let f = &split.train[0];
    assert_eq!(
        (f.id.as_str(), f.sequence.as_str(), f.index),
        ("seq1/frame00001", "seq1", 1)
    );
    let expected = Pose::new([10.0, 0.0, 5.0], [h, 0.0, 0.0, h]).unwrap();
    assert!(f.pose.rotation_error_deg(&expected) < 1e-9);
    assert!(f.pose.translation_error(&expected) < 1e-12);
    assert_eq!(split.test[0].pose.position, [1.0, 2.0, 3.0]);

    std::fs::write(
        tmp.join("dataset_test.txt"),
        format!("{header}seq1/frame00002.png 1 2 3 1 0 0\n"),
    )
    .unwrap();
    let err = cambridge::load(&tmp).unwrap_err();
    assert!(err.to_string().contains("dataset_test.txt:4"), "{err}");
}
