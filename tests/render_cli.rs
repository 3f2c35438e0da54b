//! `edmpose render` end to end on fixture frames.

mod common;
use common::{edmpose, fixture};

use std::path::PathBuf;
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("edmpose-render-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn truth_mask_matches_the_dataset_mask_and_arbitrary_input_agrees() {
    let frame = fixture("realsense/000007.json");
    let out = tmp("mask.png");
    let overlay = tmp("overlay.png");
    let r = edmpose(&[
        "render",
        "--frame",
        frame.to_str().unwrap(),
        "--truth",
        "--out",
        out.to_str().unwrap(),
        "--overlay",
        overlay.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let ours = image::open(&out).unwrap().to_luma8();
    let theirs = image::open(fixture("realsense/000007.mask.png"))
        .unwrap()
        .to_luma8();
    assert_eq!(ours.dimensions(), theirs.dimensions());
    assert!(
        ours.pixels().all(|p| p.0[0] == 0 || p.0[0] == 255),
        "binary mask"
    );
    // pybullet's masks follow the same exact pinhole: no offset.
    let (w, h) = ours.dimensions();
    let (mut inter, mut union) = (0, 0);
    for y in 0..h {
        for x in 0..w {
            let a = ours.get_pixel(x, y).0[0] > 0;
            let b = theirs.get_pixel(x, y).0[0] > 127;
            inter += (a && b) as u32;
            union += (a || b) as u32;
        }
    }
    let iou = inter as f64 / union as f64;
    assert!(iou > 0.99, "IoU {iou}");
    assert!(
        String::from_utf8_lossy(&r.stdout).contains("IoU with"),
        "the truth render reports its IoU with the frame's mask"
    );
    assert_eq!(
        image::open(&overlay).unwrap().to_rgb8().dimensions(),
        (w, h)
    );

    // The same pose given explicitly renders the same mask.
    let text = std::fs::read_to_string(&frame).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let joints: Vec<String> = json["sim_state"]["joints"].as_array().unwrap()[..7]
        .iter()
        .map(|j| format!("{:.17}", j["position"].as_f64().unwrap()))
        .collect();
    let fingers = json["sim_state"]["joints"].as_array().unwrap()[7]["position"]
        .as_f64()
        .unwrap();
    let held = format!("panda_finger_joint1={fingers:.17}");
    let pose = tmp("pose.json");
    std::fs::write(&pose, json["objects"][0]["camera_from_base"].to_string()).unwrap();
    let out2 = tmp("mask2.png");
    let r = edmpose(&[
        "render",
        "--joints",
        &joints.join(","),
        "--camera",
        fixture("realsense/_camera_settings.json").to_str().unwrap(),
        "--pose",
        pose.to_str().unwrap(),
        "--held-joint",
        &held,
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let again = image::open(&out2).unwrap().to_luma8();
    let differ = ours
        .pixels()
        .zip(again.pixels())
        .filter(|(a, b)| a != b)
        .count();
    assert!(differ < 20, "{differ} pixels differ");
}

#[test]
fn render_rejects_incomplete_requests() {
    let frame = fixture("realsense/000007.json");
    let out = tmp("x.png");
    let r = edmpose(&[
        "render",
        "--frame",
        frame.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("--truth"));
    let r = edmpose(&[
        "render",
        "--joints",
        "0,0,0,-1,0,1,0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(r.status.code(), Some(2));
}

#[test]
fn no_gpu_adapter_is_a_clear_error_saying_what_to_install() {
    // DX12 is not compiled in on Linux: restricting wgpu to it leaves no adapter.
    let out = tmp("none.png");
    let r = Command::new(env!("CARGO_BIN_EXE_edmpose"))
        .args([
            "render",
            "--frame",
            fixture("realsense/000007.json").to_str().unwrap(),
            "--truth",
            "--out",
            out.to_str().unwrap(),
            "--renderer",
            "gpu",
        ])
        .env("WGPU_BACKEND", "dx12")
        .output()
        .unwrap();
    // The environment's fault, not the input's.
    assert_eq!(r.status.code(), Some(3));
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        err.contains("no GPU adapter") && err.contains("mesa-vulkan-drivers"),
        "{err}"
    );
}
