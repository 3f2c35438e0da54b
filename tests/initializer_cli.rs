//! The initializer end to end through the CLI with the shipped weights, on fixture frames.

mod common;
use common::{edmpose, fixture};

use std::path::Path;

use edmpose::dataset::read_frame;
use edmpose::robot::angle_difference;

/// The Panda's joints 1–6 (joint 7, the hand's turn, is not in the keypoints' point set).
const JOINTS_1_TO_6: [&str; 6] = [
    "panda_joint1",
    "panda_joint2",
    "panda_joint3",
    "panda_joint4",
    "panda_joint5",
    "panda_joint6",
];

/// `estimate --json` on a frame; the initializer alone (`--iterations 0`) unless `extra`
/// asks for iterations.
fn estimate_json(frame: &Path, extra: &[&str]) -> serde_json::Value {
    let f = frame.to_str().unwrap();
    let mut args = vec!["estimate", "--frame", f, "--json"];
    args.extend_from_slice(extra);
    if !extra.contains(&"--iterations") {
        args.extend_from_slice(&["--iterations", "0"]);
    }
    let out = edmpose(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is exactly one JSON object")
}

fn max_error_deg(json: &serde_json::Value, frame: &Path, joints: &[&str]) -> f64 {
    error_against(json, &true_q(frame), joints)
}

fn true_q(frame: &Path) -> Vec<f64> {
    let truth = read_frame(frame).unwrap();
    (1..=7)
        .map(|k| truth.joint(&format!("panda_joint{k}")).unwrap())
        .collect()
}

fn error_against(json: &serde_json::Value, q: &[f64], joints: &[&str]) -> f64 {
    joints
        .iter()
        .map(|j| {
            let k: usize = j.trim_start_matches("panda_joint").parse().unwrap();
            let est = json["joints"][*j].as_f64().unwrap();
            angle_difference(est, q[k - 1]).abs().to_degrees()
        })
        .fold(0.0, f64::max)
}

/// Error against the truth or its shoulder alias `(q1 + π, −q2, q3 + π)`, which moves no
/// keypoint (only the silhouette can tell them apart).
fn max_error_up_to_alias_deg(json: &serde_json::Value, frame: &Path, joints: &[&str]) -> f64 {
    let q = true_q(frame);
    let mut alias = q.clone();
    alias[0] += std::f64::consts::PI;
    alias[1] = -alias[1];
    alias[2] += std::f64::consts::PI;
    error_against(json, &q, joints).min(error_against(json, &alias, joints))
}

#[test]
fn estimate_json_has_the_documented_shape_and_is_accurate() {
    for name in ["000000.json", "000007.json", "000042.json"] {
        let frame = fixture(&format!("realsense/{name}"));
        let json = estimate_json(&frame, &[]);
        let keys: Vec<&String> = json.as_object().unwrap().keys().collect();
        assert_eq!(
            keys,
            [
                "joints",
                "held_joints",
                "camera_from_base",
                "observed_joints",
                "uncertainty_deg",
                "uncertainty_mm",
                "ambiguities",
                "camera_uncertainty",
                "iterations",
                "init",
                "solver",
                "source",
                "timing_ms"
            ]
        );
        // The schema is the library's type: the output reads back into it, field by field.
        let record: edmpose::EstimateRecord =
            serde_json::from_value(json.clone()).expect("estimate --json is an EstimateRecord");
        assert_eq!(record.joints.len(), 7);
        assert_eq!(record.source, "initialized");
        assert_eq!(
            record.joints["panda_joint2"],
            json["joints"]["panda_joint2"].as_f64().unwrap()
        );
        assert_eq!(serde_json::to_value(&record).unwrap(), json);
        assert_eq!(json["joints"].as_object().unwrap().len(), 7);
        assert_eq!(json["camera_from_base"].as_array().unwrap().len(), 4);
        let observed: Vec<&str> = json["observed_joints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        // The keypoints observe joints 2–6 at most (joint 1 is the camera's gauge, joint 7
        // unseen); the estimate reports those whose σ is within the threshold.
        let observable = [
            "panda_joint2",
            "panda_joint3",
            "panda_joint4",
            "panda_joint5",
            "panda_joint6",
        ];
        assert!(!observed.is_empty(), "{json}");
        assert!(
            observed.iter().all(|o| observable.contains(o)),
            "{observed:?}"
        );
        let observed: Vec<&str> = observable.to_vec();
        assert!(json["timing_ms"]["initializer"].as_f64().unwrap() > 0.0);
        // 000007 is a shoulder-alias frame: keypoints cannot tell the two apart.
        let err = if name == "000007.json" {
            max_error_up_to_alias_deg(&json, &frame, &observed)
        } else {
            max_error_deg(&json, &frame, &observed)
        };
        assert!(
            err < 10.0,
            "{name}: unknown camera, worst observed joint {err}°"
        );

        // A calibrated camera makes joint 1 observable too.
        let json = estimate_json(&frame, &["--camera-pose", "truth"]);
        let observed: Vec<&str> = json["observed_joints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        // Joints 1–6 are observable now; those within the σ threshold are reported.
        assert!(!observed.is_empty() && observed.len() <= 6, "{observed:?}");
        assert!(!observed.contains(&"panda_joint7"));
        let err = if name == "000007.json" {
            max_error_up_to_alias_deg(&json, &frame, &JOINTS_1_TO_6)
        } else {
            max_error_deg(&json, &frame, &JOINTS_1_TO_6)
        };
        assert!(err < 10.0, "{name}: known camera, worst joint {err}°");
    }
}

#[test]
fn estimate_is_deterministic_and_regressor_alone_runs() {
    let frame = fixture("realsense/000007.json");
    let a = estimate_json(&frame, &[]);
    let b = estimate_json(&frame, &[]);
    assert_eq!(a["joints"], b["joints"]);
    assert_eq!(a["camera_from_base"], b["camera_from_base"]);
    let paper = estimate_json(&frame, &["--keypoint-fit", "off"]);
    assert_eq!(paper["joints"].as_object().unwrap().len(), 7);
}

#[test]
fn real_dream_frames_estimate_with_a_calibrated_camera_file() {
    // Real annotations have no camera_from_base: `truth` is the rigid fit of FK keypoints.
    let frame = fixture("dream-real/000000.json");
    let json = estimate_json(&frame, &["--camera-pose", "truth"]);
    let err = max_error_deg(
        &json,
        &frame,
        &["panda_joint2", "panda_joint4", "panda_joint6"],
    );
    assert!(err < 10.0, "worst {err}°");
    // A camera-pose file gives the same thing.
    let dir = std::env::temp_dir().join(format!("edmpose-pose-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let pose_file = dir.join("pose.json");
    std::fs::write(
        &pose_file,
        serde_json::json!({"camera_from_base": json["camera_from_base"]}).to_string(),
    )
    .unwrap();
    let from_file = estimate_json(&frame, &["--camera-pose", pose_file.to_str().unwrap()]);
    let e2 = max_error_deg(
        &from_file,
        &frame,
        &["panda_joint2", "panda_joint4", "panda_joint6"],
    );
    assert!(e2 < 10.0, "worst {e2}°");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn missing_keypoints_are_handled_then_refused() {
    let dir = std::env::temp_dir().join(format!("edmpose-missing-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        fixture("realsense/_camera_settings.json"),
        dir.join("_camera_settings.json"),
    )
    .unwrap();
    let text = std::fs::read_to_string(fixture("realsense/000042.json")).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["objects"][0]["keypoints"][3]["projected_location"] = serde_json::Value::Null;
    std::fs::write(dir.join("000001.json"), json.to_string()).unwrap();
    let out = edmpose(&[
        "estimate",
        "--frame",
        dir.join("000001.json").to_str().unwrap(),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "one missing keypoint is handled: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for k in [0, 1, 2] {
        json["objects"][0]["keypoints"][k]["projected_location"] = serde_json::Value::Null;
    }
    std::fs::write(dir.join("000002.json"), json.to_string()).unwrap();
    let out = edmpose(&[
        "estimate",
        "--frame",
        dir.join("000002.json").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("only 3 of 7 keypoints are present"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn eval_writes_the_documented_json() {
    let dir = std::env::temp_dir().join(format!("edmpose-eval-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out_json = dir.join("eval.json");
    let out = edmpose(&[
        "eval",
        "--dataset",
        fixture("realsense").to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--json",
        out_json.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out_json).unwrap()).unwrap();
    let set = &doc["datasets"][0];
    assert_eq!(set["frames"], 3);
    let row = &set["results"][0];
    assert_eq!(row["iterations"], 0);
    for key in [
        "mae_deg",
        "mae_deg_observed",
        "mae_deg_all",
        "top50_mae_deg_observed",
        "add_mm",
        "ms_per_frame",
    ] {
        assert!(!row[key].is_null(), "missing {key}");
    }
    assert_eq!(row["mae_deg"].as_object().unwrap().len(), 7);
    assert!(row["mae_deg_observed"].as_f64().unwrap().is_finite());
    assert!(row["alias_mae_deg_observed"].as_f64().unwrap() < 5.0);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn estimate_with_refinement_reports_objective_and_iou() {
    let frame = fixture("realsense/000000.json");
    let json = estimate_json(&frame, &["--iterations", "2", "--camera-pose", "truth"]);
    assert_eq!(json["iterations"], 2);
    let objective: Vec<f64> = json["objective"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(objective.len(), 3);
    // Measured 1097 → 127 → 110 (the region term's floor, ~100 here, is the pixel grid's:
    // the resampled mask and an aligned render still disagree on a boundary pixel here and
    // there; contours alone measured 460 → 24 → 22).
    assert!(objective[2] < 0.15 * objective[0], "{objective:?}");
    assert!(json["iou"]["final"].as_f64().unwrap() > 0.9);
    assert_eq!(json["refined_on"], "mask+keypoints");
    assert_eq!(json["observed_joints"].as_array().unwrap().len(), 7);
    let err = max_error_deg(&json, &frame, &JOINTS_1_TO_6);
    assert!(err < 3.0, "worst joint {err}°");
    // A wrong-size mask is a clear input error.
    let bad = std::env::temp_dir().join(format!("edmpose-badmask-{}.png", std::process::id()));
    image::GrayImage::new(10, 10).save(&bad).unwrap();
    let out = edmpose(&[
        "estimate",
        "--frame",
        frame.to_str().unwrap(),
        "--iterations",
        "1",
        "--mask",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("mask is 10×10"));
    std::fs::remove_file(&bad).ok();
}

/// The camera's height above the base's mounting plane, metres, from an estimate's JSON.
fn camera_height(json: &serde_json::Value) -> f64 {
    let m = &json["camera_from_base"];
    -(0..3)
        .map(|i| m[i][2].as_f64().unwrap() * m[i][3].as_f64().unwrap())
        .sum::<f64>()
}

#[test]
fn an_unknown_camera_sees_the_base_from_its_mounting_side() {
    // On this frame the keypoints' best fits (0.0-3.4 px) put the camera 0.76 m below the
    // table, looking up at a depth-reflected arm (the truth: 0.93 m above). Without the side
    // prior the initializer takes that reflection and the refinement keeps it (joints 1-3
    // off by 60-95°, reported as observed on joint 2).
    let frame = fixture("realsense-reflection/000001.json");
    let q = true_q(&frame);
    let off = estimate_json(&frame, &["--camera-above-base", "off"]);
    assert!(camera_height(&off) < -0.5, "{}", camera_height(&off));
    let wrong = error_against(&off, &q, &["panda_joint3"]);
    assert!(wrong > 30.0, "the reflection's joint 3 {wrong}°");
    let on = estimate_json(&frame, &[]);
    let h = camera_height(&on);
    assert!(
        (h - 0.928).abs() < 0.05,
        "camera {h} m above the base (truth 0.928)"
    );
    let worst = error_against(&on, &q, &JOINTS_1_TO_6[1..]);
    assert!(worst < 1.0, "joints 2-6 off by up to {worst}°");
    // The default product path: unknown camera, three iterations, joint 1 (the gauge) found
    // from the base's appearance too.
    let refined = estimate_json(&frame, &["--iterations", "3", "--renderer", "cpu"]);
    let worst = error_against(&refined, &q, &JOINTS_1_TO_6);
    assert!(
        worst < 2.0,
        "joints 1-6 off by up to {worst}° after refinement"
    );
}
