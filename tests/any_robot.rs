//! Nothing in the pipeline is Panda-specific: a synthetic 3-joint arm (4 keypoints, tiny
//! boxes for meshes) is trained and estimated end to end, and the Panda and the UR5 run the
//! same commands with only `--robot` changed.

mod common;
use common::{edmpose, fixture, ok_json};

use std::path::{Path, PathBuf};

use edmpose::robot::angle_difference;

fn asset(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(rel)
}

/// Copy a folder's files (not recursive).
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn a_three_joint_arm_trains_and_estimates_with_no_hidden_joint_count() {
    let dir = std::env::temp_dir().join(format!("edmpose-arm3-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // The robot beside its (to be trained) weights, as a user would lay it out.
    let robot_dir = dir.join("arm3");
    copy_dir(&fixture("robots/arm3"), &robot_dir);
    copy_dir(&fixture("robots/arm3/meshes"), &robot_dir.join("meshes"));
    let urdf = robot_dir.join("arm3.urdf");
    let u = urdf.to_str().unwrap();
    let weights = robot_dir.join("arm3.chiral.safetensors");
    let out = edmpose(&[
        "train",
        "--robot",
        u,
        "--out",
        weights.to_str().unwrap(),
        "--samples",
        "3000",
        "--epochs",
        "4",
        "--seed",
        "3",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(robot_dir.join("arm3.chiral.json")).unwrap())
            .unwrap();
    assert_eq!(record["robot"], "arm3");

    // Consecutive frames with rendered masks and exact keypoints.
    let seq = dir.join("seq");
    let out = edmpose(&[
        "synth-sequence",
        "--robot",
        u,
        "--like",
        fixture("robots/arm3/000000.json").to_str().unwrap(),
        "--out",
        seq.to_str().unwrap(),
        "--frames",
        "3",
        "--amplitude-deg",
        "20",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let frame = seq.join("000002.json");
    let truth: Vec<f64> = {
        let f = edmpose::dataset::read_frame(&frame).unwrap();
        ["yaw", "pitch", "elbow"]
            .iter()
            .map(|n| f.joint(n).unwrap())
            .collect()
    };
    // The weights are found beside the URDF by the naming convention.
    let json = ok_json(&[
        "estimate",
        "--robot",
        u,
        "--frame",
        frame.to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--json",
    ]);
    let joints = json["joints"].as_object().unwrap();
    let names: Vec<&str> = joints.keys().map(String::as_str).collect();
    assert_eq!(names, ["yaw", "pitch", "elbow"]);
    for (name, t) in ["yaw", "pitch", "elbow"].iter().zip(&truth) {
        let e = angle_difference(joints[*name].as_f64().unwrap(), *t)
            .abs()
            .to_degrees();
        assert!(e < 1.0, "{name}: {e}°");
    }
    assert_eq!(json["iterations"], 3);
    assert!(json["iou"]["final"].as_f64().unwrap() > 0.9);
    // Unknown camera runs too (the yaw is then the camera's gauge freedom).
    let json = ok_json(&[
        "estimate",
        "--robot",
        u,
        "--frame",
        frame.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(json["joints"].as_object().unwrap().len(), 3);
    // eval and fk with the same flag.
    let out = edmpose(&[
        "eval",
        "--robot",
        u,
        "--dataset",
        seq.to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--iterations",
        "0",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("3 frames"));
    let fk = ok_json(&["fk", "--robot", u, "--joints", "0,0,1", "--json"]);
    let tip = fk["links"]["tip"].as_array().unwrap();
    // elbow at 1 rad about y: tip = (0.3 sin 1, 0, 0.7 + 0.3 cos 1).
    assert!((tip[0].as_f64().unwrap() - 0.3 * 1f64.sin()).abs() < 1e-9);
    assert!((tip[2].as_f64().unwrap() - (0.7 + 0.3 * 1f64.cos())).abs() < 1e-9);
    // The Panda's weights do not fit this robot: an input error naming the mismatch.
    let out = edmpose(&[
        "estimate",
        "--robot",
        u,
        "--weights",
        asset("panda/panda.chiral.safetensors").to_str().unwrap(),
        "--frame",
        frame.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("trained for joints"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn panda_and_ur5_run_the_same_pipeline_with_only_the_robot_changed() {
    let cases = [
        (
            asset("panda/panda.urdf"),
            fixture("realsense/000042.json"),
            7,
        ),
        (asset("ur5/ur5.urdf"), fixture("ur5/000003.json"), 6),
    ];
    for (urdf, frame, dof) in &cases {
        let u = urdf.to_str().unwrap();
        let truth = edmpose::dataset::read_frame(frame).unwrap();
        let inspect = edmpose(&["inspect", "--robot", u]);
        assert!(inspect.status.success());
        let json = ok_json(&[
            "estimate",
            "--robot",
            u,
            "--frame",
            frame.to_str().unwrap(),
            "--camera-pose",
            "truth",
            "--json",
        ]);
        let joints = json["joints"].as_object().unwrap();
        assert_eq!(joints.len(), *dof, "{u}");
        // Names from the URDF; the keypoint-observed joints before the wrist are accurate.
        let names: Vec<&String> = joints.keys().collect();
        for (name, v) in joints.iter().take(4) {
            let t = truth
                .joint(name)
                .unwrap_or_else(|| panic!("{u}: no {name} in the frame"));
            let e = angle_difference(v.as_f64().unwrap(), t).abs().to_degrees();
            assert!(e < 3.0, "{u}: {name} off by {e}° ({names:?})");
        }
        assert!(json["iou"]["final"].as_f64().unwrap() > 0.9, "{u}");
    }
}
