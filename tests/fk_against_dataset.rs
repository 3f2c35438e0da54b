//! Forward kinematics against an independent source: the dev set's pybullet-rendered frames
//! (keypoint `location`s in the camera frame and ground-truth `camera_from_base`), and real
//! DREAM annotations (no `camera_from_base`: rigid fit). Fixtures live in `tests/fixtures/`.

use std::path::{Path, PathBuf};
use std::process::Command;

use edmpose::dataset::{list_frames, read_frame, Frame};
use edmpose::geometry::rigid_fit;
use edmpose::robot::{forward_kinematics, KinematicsData};
use edmpose::{default_robot_urdf, Robot};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion};

fn fixtures(set: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(set)
}

fn panda() -> Robot {
    Robot::load(&default_robot_urdf(), None).unwrap()
}

fn frame_joints(robot: &Robot, frame: &Frame) -> Vec<f64> {
    robot
        .model
        .joints()
        .iter()
        .map(|j| frame.joint(&j.name).expect("frame has every chain joint"))
        .collect()
}

fn isometry(m: &nalgebra::Matrix4<f64>) -> Isometry3<f64> {
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    )
}

#[test]
fn fk_matches_dev_set_keypoints_to_a_micrometre() {
    let robot = panda();
    let mut data = KinematicsData::new(&robot.model);
    let frames = list_frames(&fixtures("realsense")).unwrap();
    assert_eq!(frames.len(), 3);
    for path in frames {
        let frame = read_frame(&path).unwrap();
        forward_kinematics(&robot.model, &mut data, &frame_joints(&robot, &frame)).unwrap();
        let base_from_camera = isometry(&frame.camera_from_base.unwrap()).inverse();
        for (spec, &link) in robot.keypoints.keypoints.iter().zip(&robot.keypoint_links) {
            let loc = frame.keypoint(&spec.name).unwrap().location_m.unwrap();
            let in_base = base_from_camera * Point3::from(loc);
            let err = (in_base - data.link_origin(link)).norm();
            assert!(
                err < 1e-6,
                "{}: {} off by {err} m",
                path.display(),
                spec.name
            );
        }
    }
}

#[test]
fn fk_fits_real_dream_annotations() {
    // Real DREAM frames carry no camera_from_base: the rigid fit of FK keypoints to the
    // camera-frame locations must leave (sub-)millimetre residuals.
    let robot = panda();
    let mut data = KinematicsData::new(&robot.model);
    for path in list_frames(&fixtures("dream-real")).unwrap() {
        let frame = read_frame(&path).unwrap();
        forward_kinematics(&robot.model, &mut data, &frame_joints(&robot, &frame)).unwrap();
        let fk: Vec<Point3<f64>> = robot
            .keypoint_links
            .iter()
            .map(|&l| data.link_origin(l))
            .collect();
        let cam: Vec<Point3<f64>> = robot
            .keypoints
            .keypoints
            .iter()
            .map(|k| Point3::from(frame.keypoint(&k.name).unwrap().location_m.unwrap()))
            .collect();
        let fit = rigid_fit(&fk, &cam).unwrap();
        let worst = fk
            .iter()
            .zip(&cam)
            .map(|(a, b)| (fit * a - b).norm())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "{}: worst residual {worst} m", path.display());
    }
}

#[test]
fn cli_fk_json_matches_dataset() {
    let robot = panda();
    let path = fixtures("realsense").join("000007.json");
    let frame = read_frame(&path).unwrap();
    let q = frame_joints(&robot, &frame);
    let joints = q
        .iter()
        .map(|v| format!("{v:.17}"))
        .collect::<Vec<_>>()
        .join(",");
    let out = Command::new(env!("CARGO_BIN_EXE_edmpose"))
        .args(["fk", "--json", "--joints", &joints])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let obj = json.as_object().unwrap();
    assert_eq!(obj.len(), 1, "exactly one key, `links`");
    let links = obj["links"].as_object().unwrap();
    assert_eq!(links.len(), robot.model.links().len());
    let base_from_camera = isometry(&frame.camera_from_base.unwrap()).inverse();
    for spec in &robot.keypoints.keypoints {
        let xyz: Vec<f64> = links[&spec.link]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let loc = frame.keypoint(&spec.name).unwrap().location_m.unwrap();
        let expect = base_from_camera * Point3::from(loc);
        let err = (Point3::new(xyz[0], xyz[1], xyz[2]) - expect).norm();
        assert!(err < 1e-6, "{}: {err} m", spec.name);
    }
}

#[test]
fn cli_fk_wrong_joint_count_is_a_clear_input_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_edmpose"))
        .args(["fk", "--joints", "0.1,0.2"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("expected 7 joint values, got 2"), "{err}");
}

#[test]
fn cli_inspect_reports_the_chain() {
    let out = Command::new(env!("CARGO_BIN_EXE_edmpose"))
        .arg("inspect")
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("16 points (m = 6 joints), 120 distances"),
        "{text}"
    );
    assert!(text.contains("panda_joint7") && text.contains("not observable from keypoints"));
    assert!(text.contains("total 134924 triangles"));
}

#[test]
fn cli_missing_urdf_is_an_input_error_naming_the_file() {
    let out = Command::new(env!("CARGO_BIN_EXE_edmpose"))
        .args(["inspect", "--robot", "/nonexistent/arm.urdf"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/arm"));
}
