//! Tracking over a generated sequence: `synth-sequence` writes consecutive frames, `track`
//! follows them with one local iteration per frame and skips a bad frame.

mod common;
use common::{edmpose, fixture};

#[test]
fn track_follows_a_generated_sequence_and_skips_a_bad_frame() {
    let dir = std::env::temp_dir().join(format!("edmpose-track-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = edmpose(&[
        "synth-sequence",
        "--like",
        fixture("realsense/000000.json").to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--frames",
        "8",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for k in 0..8 {
        for ext in ["json", "mask.png", "rgb.png"] {
            assert!(dir.join(format!("{k:06}.{ext}")).exists());
        }
    }
    // Frame 4 truncated mid-file.
    let f4 = dir.join("000004.json");
    let text = std::fs::read_to_string(&f4).unwrap();
    std::fs::write(&f4, &text[..text.len() / 2]).unwrap();
    let json = dir.join("track.json");
    let out = edmpose(&[
        "track",
        "--dataset",
        dir.to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("skipping") && err.contains("000004.json"),
        "{err}"
    );
    let text = std::fs::read_to_string(&json).unwrap();
    let typed: edmpose_cli::output::TrackDoc =
        serde_json::from_str(&text).expect("track --json is a TrackDoc");
    assert_eq!((typed.summary.frames, typed.summary.skipped), (7, 1));
    assert!(typed.summary.tracked_ms_mean > 0.0);
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(doc["summary"]["frames"], 7);
    assert_eq!(doc["summary"]["skipped"], 1);
    let frames = doc["frames"].as_array().unwrap();
    assert_eq!(frames[0]["source"], "initialized");
    assert!(
        frames[1..].iter().all(|f| f["source"] == "tracked"),
        "{frames:?}"
    );
    let mean = doc["summary"]["mae_deg_all"].as_f64().unwrap();
    assert!(mean < 3.0, "mean error over all joints {mean}°");
    for f in frames {
        assert!(f["iou"].as_f64().unwrap() > 0.9);
    }
    std::fs::remove_dir_all(&dir).ok();
}
