//! Per-joint confidence end to end: σ's that match the errors on shipped frames (and would
//! not, scaled by ten either way), the nearly symmetric hand reported with its twin, the JSON
//! fields, a near-miss competitor's spread in the σ, a stepped challenger listed as a
//! competitor (once), a gauge turn credited with its missing alignment, `eval`'s calibration
//! columns and plot, the noisy sequence generator, and tracking that re-checks the hand
//! instead of carrying a wrong twin.

mod common;
use common::{asset, fixture, ok_json, run_ok};

use std::path::Path;

use edmpose::dataset::read_frame;
use edmpose::robot::angle_difference;

/// Per joint of an `estimate --json`: (|error|, σ) in degrees, against the frame's truth.
fn errors_and_sigmas(json: &serde_json::Value, frame: &Path) -> Vec<(f64, f64)> {
    let truth = read_frame(frame).unwrap();
    json["joints"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(name, v)| {
            let e = angle_difference(v.as_f64().unwrap(), truth.joint(name).unwrap())
                .abs()
                .to_degrees();
            let s = json["uncertainty_deg"][name].as_f64().unwrap();
            (e, s)
        })
        .collect()
}

/// None of `names` is among an `estimate --json`'s observed joints.
fn assert_not_observed(json: &serde_json::Value, names: &[&str]) {
    let observed = json["observed_joints"].as_array().unwrap();
    for name in names {
        assert!(
            !observed.contains(&serde_json::json!(name)),
            "{name} observed"
        );
    }
}

fn estimate(frame: &Path, robot: Option<&Path>, known_camera: bool) -> serde_json::Value {
    let mut args = vec!["estimate", "--frame", frame.to_str().unwrap(), "--json"];
    if known_camera {
        args.extend(["--camera-pose", "truth"]);
    }
    if let Some(r) = robot {
        args.extend(["--robot", r.to_str().unwrap()]);
    }
    ok_json(&args)
}

/// Over the shipped frames (Panda clean and noisy, the twin frame, the UR5), both camera
/// modes, 108 joint estimates: measured 2026-12-15, every error within 2σ (1.00) and the
/// median error 0.09 σ. With σ/10 the coverage would be 0.75, with σ×10 the median 0.009:
/// both bounds below fail.
#[test]
fn sigma_matches_the_errors_on_the_fixtures() {
    let ur5 = asset("ur5/ur5.urdf");
    let frames: Vec<(std::path::PathBuf, Option<&Path>)> = vec![
        (asset("examples/000000.json"), None),
        (fixture("realsense/000000.json"), None),
        (fixture("realsense/000007.json"), None),
        (fixture("realsense/000042.json"), None),
        (fixture("realsense-twin/000074.json"), None),
        (fixture("kinect-noisy/000000.json"), None),
        (fixture("ur5/000000.json"), Some(ur5.as_path())),
        (fixture("ur5/000003.json"), Some(ur5.as_path())),
    ];
    let mut ratios = Vec::new();
    for (frame, robot) in &frames {
        for known in [false, true] {
            let json = estimate(frame, *robot, known);
            for (e, s) in errors_and_sigmas(&json, frame) {
                assert!(s.is_finite() && s > 0.0, "{}: σ {s}", frame.display());
                ratios.push(e / s);
            }
        }
    }
    let within = ratios.iter().filter(|&&r| r <= 2.0).count() as f64 / ratios.len() as f64;
    ratios.sort_by(f64::total_cmp);
    let median = ratios[ratios.len() / 2];
    assert!(within >= 0.9, "fraction within 2σ {within:.3}");
    assert!(
        (0.03..0.5).contains(&median),
        "median |error|/σ {median:.3} (σ too large or too small)"
    );
}

/// The twin frame: the hand's half turn explains the clean mask nearly as well as the right
/// answer (the native-resolution decision needs its majority). The estimate lists it, with a
/// gap within the noise, and does not call joint 7 observed; its σ spans the twin.
#[test]
fn the_nearly_symmetric_hand_reports_its_twin() {
    let frame = fixture("realsense-twin/000074.json");
    for known in [false, true] {
        let json = estimate(&frame, None, known);
        let amb = json["ambiguities"].as_array().unwrap();
        let twin = amb
            .iter()
            .find(|a| a["joints"] == serde_json::json!(["panda_joint7"]))
            .unwrap_or_else(|| panic!("no joint-7 twin in {amb:?}"));
        let alt = twin["alternative"]["panda_joint7"].as_f64().unwrap();
        let est = json["joints"]["panda_joint7"].as_f64().unwrap();
        let turn = angle_difference(alt, est).abs().to_degrees();
        assert!(
            (85.0..=180.0).contains(&turn),
            "the twin is a quarter or half turn: {turn:.1}°"
        );
        let gap = twin["objective_gap"].as_f64().unwrap();
        assert!(gap < edmpose::refine::AMBIGUOUS_SIGMAS, "gap {gap}");
        let observed = json["observed_joints"].as_array().unwrap();
        assert!(!observed.contains(&serde_json::json!("panda_joint7")));
        assert!(observed.contains(&serde_json::json!("panda_joint2")));
        let s7 = json["uncertainty_deg"]["panda_joint7"].as_f64().unwrap();
        assert!(
            2.0 * s7 >= turn,
            "σ {s7:.1}° does not span the twin {turn:.1}°"
        );
    }
}

/// A noisy frame (Azure set, frame 88) whose unknown-camera estimate lands on a wrong split
/// of the shoulder (joints 1 and 3 about 33° and 29° off, their sum nearly right). No rival
/// is within the 2σ of an ambiguity, so none is listed, but the exact alias (joints 1–3 to
/// the other elbow) scores 2.8σ behind, about a 2 % chance under the noise model, and the
/// competitors' mixture spread widens both σ's to 24–29° (measured; the covariance alone
/// said 4.3°, so the errors were 8σ out). Neither joint is called observed. That is the
/// 320×240 refinement's answer, which the confidence describes: since the twenty-fourth
/// session the polish then walks the split by half steps (`--walk-steps`, README
/// "The polish's walks") to 10 / 5° off (measured), so the confidence is checked with the
/// walks off, and the walk itself with them on. The walked estimate's confidence is computed
/// again where the walk left it (since the twenty-fifth session): σ's 18.7 / 18.2° (measured),
/// the errors inside 2σ there too.
#[test]
fn a_near_miss_competitor_widens_the_sigma() {
    let frame = fixture("azure-spread/000088.json");
    let f = frame.to_str().unwrap();
    let json = ok_json(&["estimate", "--frame", f, "--json", "--walk-steps", "0"]);
    let es = errors_and_sigmas(&json, &frame);
    for (i, name) in [(0, "panda_joint1"), (2, "panda_joint3")] {
        let (e, s) = es[i];
        assert!(e > 20.0, "{name}: the fixture's estimate is off ({e:.1}°)");
        assert!(e <= 2.0 * s, "{name}: error {e:.1}° outside 2σ, σ {s:.1}°");
        assert!(
            s < 60.0,
            "{name}: σ {s:.1}° is no longer the spread but the range"
        );
    }
    assert_not_observed(&json, &["panda_joint1", "panda_joint3"]);
    // The walk of the split (measured 10.1 / 4.7°), its σ's computed where it ended.
    let walked = estimate(&frame, None, false);
    let ws = errors_and_sigmas(&walked, &frame);
    for (i, name) in [(0, "panda_joint1"), (2, "panda_joint3")] {
        let ((e, s), (walked_e, walked_s)) = (es[i], ws[i]);
        assert!(
            walked_e < 15.0 && walked_e < 0.5 * e,
            "{name}: {walked_e:.1}° off after the split's walk, {e:.1}° without"
        );
        assert!(
            walked_e <= 2.0 * walked_s && walked_s != s,
            "{name}: walked {walked_e:.1}° off with σ {walked_s:.1}° (before the walk {s:.1}°)"
        );
    }
    assert_not_observed(&walked, &["panda_joint1", "panda_joint3"]);
}

/// A noisy frame (Kinect set, frame 7) whose unknown-camera estimate at 320×240 keeps the
/// shoulder on its other elbow (joints 1 and 3 about 170° off): the shoulder challenge stepped
/// the alias to within 12° of the truth, 0.8σ better than the estimate but inside the margin
/// a challenger must win by. The raw alias scores far behind (it is not aligned), so before
/// the stepped challengers were competitors nothing was listed and joint 2 (5.6° off) was
/// called observed. Now the stepped alias is the listed competitor, nearer the truth than the
/// estimate, and joints 1–3 are not observed (`--polish-rivals off`: the refinement's own
/// answer). By default the polish then decides the listed rivals at the image's resolution:
/// the alias wins there (joints 1 / 3 8.4 / 3.1° off, measured 2026-12-22), and the
/// confidence is computed again at that elbow (since the twenty-fifth session; before, the
/// elbow it replaced was listed in its place with the coarser view's gap): joints 1 and 3
/// at σ 4.5 / 3.0° (measured), their errors inside 2σ, neither observed.
#[test]
fn a_stepped_challenger_is_listed_as_a_competitor() {
    let frame = fixture("kinect-settled/000007.json");
    let truth = read_frame(&frame).unwrap();
    let f = frame.to_str().unwrap();
    let shoulder_of = |json: &serde_json::Value| {
        let amb = json["ambiguities"].as_array().unwrap().clone();
        amb.into_iter()
            .find(|a| {
                let j = a["joints"].as_array().unwrap();
                j.contains(&serde_json::json!("panda_joint1"))
                    && j.contains(&serde_json::json!("panda_joint3"))
            })
            .unwrap_or_else(|| panic!("no shoulder competitor in {}", json["ambiguities"]))
    };
    let off_truth = |alt: &serde_json::Value, name: &str| {
        angle_difference(alt[name].as_f64().unwrap(), truth.joint(name).unwrap())
            .abs()
            .to_degrees()
    };
    let json = ok_json(&["estimate", "--frame", f, "--json", "--polish-rivals", "off"]);
    let es = errors_and_sigmas(&json, &frame);
    assert!(
        es[0].0 > 90.0 && es[2].0 > 90.0,
        "the fixture's shoulder is wrong: {es:?}"
    );
    let shoulder = shoulder_of(&json);
    assert!(shoulder["objective_gap"].as_f64().unwrap() < edmpose::refine::AMBIGUOUS_SIGMAS);
    for name in ["panda_joint1", "panda_joint3"] {
        let off = off_truth(&shoulder["alternative"], name);
        assert!(
            off < 20.0,
            "{name}: the competitor is {off:.1}° from the truth"
        );
    }
    assert_not_observed(&json, &["panda_joint1", "panda_joint2", "panda_joint3"]);
    let json = estimate(&frame, None, false);
    let es = errors_and_sigmas(&json, &frame);
    assert!(
        es[0].0 < 20.0 && es[2].0 < 20.0,
        "the polish keeps the wrong elbow: {es:?}"
    );
    for (i, name) in [(0, "panda_joint1"), (2, "panda_joint3")] {
        let (e, s) = es[i];
        assert!(e <= 2.0 * s, "{name}: error {e:.1}° outside 2σ, σ {s:.1}°");
    }
    assert_not_observed(&json, &["panda_joint1", "panda_joint3"]);
}

/// A noisy frame (Kinect set, frame 80) whose unknown-camera gauge (joint 1) ends 10° off.
/// The raw gauge turns score as they are, unaligned, and read more than 2σ behind; the
/// stepped turn of the gauge challenge gained by its steps what puts the 22.5° turn within
/// the noise. So that turn is listed (before it was not, and joint 1's σ was 5.1°, the error
/// at its 2σ edge) and joint 1's σ spans it (13.0°, measured). The polish's rounds are off:
/// its gauge half step at the mask's resolution puts this frame's joint 1 within 2.4°
/// (README, "The gauge's half step at the mask's resolution"), and the confidence is the
/// 320×240 refinement's either way.
#[test]
fn a_gauge_turn_is_credited_with_the_alignment_it_lacks() {
    let frame = fixture("kinect-gauge-turn/000080.json");
    let f = frame.to_str().unwrap();
    let json = ok_json(&["estimate", "--frame", f, "--json", "--polish-rivals", "off"]);
    let (e1, s1) = errors_and_sigmas(&json, &frame)[0];
    assert!(e1 > 5.0, "the fixture's gauge is off ({e1:.1}°)");
    let amb = json["ambiguities"].as_array().unwrap();
    let turn = amb
        .iter()
        .find(|a| a["joints"] == serde_json::json!(["panda_joint1"]))
        .unwrap_or_else(|| panic!("no gauge turn listed in {amb:?}"));
    let alt = turn["alternative"]["panda_joint1"].as_f64().unwrap();
    let est = json["joints"]["panda_joint1"].as_f64().unwrap();
    let step = angle_difference(alt, est).abs().to_degrees();
    assert!(
        (22.0..23.0).contains(&step),
        "a sixteenth of a turn: {step:.2}°"
    );
    assert!(
        e1 <= 2.0 * s1 && s1 < 20.0,
        "joint 1: error {e1:.1}°, σ {s1:.1}°"
    );
}

/// The noisy Kinect frame 0 (`tests/fixtures/kinect-noisy/`) with an unknown camera: every
/// joint but the gauge within 2°, joint 1 8.2° off, and the Laplace σ said 2.9° (the error
/// 2.8σ out). Along the gauge's own line (joint 1 turned, the camera turned back) the
/// objective at 320×240 is lowest a sixteenth of a turn's third (5.6°) from the estimate,
/// towards the truth: the slice's spread about the estimate makes σ 5.6° (measured
/// 2026-12-21), and joint 1 is not called observed. Without the slice the error is outside
/// 2σ; with σ ten times larger it would be the range.
#[test]
fn the_gauges_slice_widens_its_sigma() {
    let frame = fixture("kinect-noisy/000000.json");
    let json = estimate(&frame, None, false);
    let es = errors_and_sigmas(&json, &frame);
    let (e1, s1) = es[0];
    assert!(e1 > 5.0, "the fixture's gauge is off ({e1:.1}°)");
    assert!(
        e1 <= 2.0 * s1 && s1 < 12.0,
        "joint 1: error {e1:.1}°, σ {s1:.1}°"
    );
    for (i, &(e, s)) in es.iter().enumerate().skip(1) {
        assert!(
            e < 2.0 && e <= 2.0 * s,
            "joint {}: error {e:.1}°, σ {s:.1}°",
            i + 1
        );
    }
    assert_not_observed(&json, &["panda_joint1"]);
}

/// A stepped shoulder challenger is often the exact alias itself, stepped: it must not be
/// listed a second time beside the alias (before it was not, the noisy offset fixture with a
/// calibrated camera and the UR5's frame 3 with an unknown one listed one competitor twice).
#[test]
fn each_competitor_is_listed_once() {
    let ur5 = asset("ur5/ur5.urdf");
    for (frame, robot, known) in [
        (fixture("kinect-offset/000008.json"), None, true),
        (fixture("ur5/000003.json"), Some(ur5.as_path()), false),
        (fixture("kinect-settled/000007.json"), None, false),
    ] {
        let json = estimate(&frame, robot, known);
        let amb = json["ambiguities"].as_array().unwrap();
        for (i, a) in amb.iter().enumerate() {
            for b in amb[..i].iter().filter(|b| a["joints"] == b["joints"]) {
                // The alternative lists the joints it moves.
                let close = a["alternative"].as_object().unwrap().iter().all(|(k, v)| {
                    (v.as_f64().unwrap() - b["alternative"][k].as_f64().unwrap()).abs() < 0.05
                });
                assert!(!close, "{}: listed twice: {a} and {b}", frame.display());
            }
        }
    }
}

/// A clear frame lists no twin and observes joint 7 (the test above must not pass because
/// every hand is called ambiguous).
#[test]
fn a_clear_hand_is_observed() {
    let frame = fixture("realsense/000000.json");
    let json = estimate(&frame, None, true);
    let observed = json["observed_joints"].as_array().unwrap();
    assert_eq!(observed.len(), 7, "{json}");
    assert_eq!(json["ambiguities"], serde_json::json!([]));
    for (e, s) in errors_and_sigmas(&json, &frame) {
        assert!(s <= edmpose::OBSERVED_MAX_SIGMA_DEG, "σ {s}° error {e}°");
    }
}

/// The JSON fields: σ for every joint (degrees) and the finger (mm); the camera's σ only
/// when it is estimated; with the initializer alone (keypoints only), joint 7, which the
/// keypoints do not see, gets the σ of a uniform distribution over its range and is not
/// observed.
#[test]
fn estimate_json_reports_uncertainty_for_every_joint() {
    let frame = asset("examples/000000.json");
    let f = frame.to_str().unwrap();
    let unknown = ok_json(&["estimate", "--frame", f, "--json"]);
    let known = ok_json(&["estimate", "--frame", f, "--json", "--camera-pose", "truth"]);
    for json in [&unknown, &known] {
        let u = json["uncertainty_deg"].as_object().unwrap();
        assert_eq!(u.len(), 7);
        assert!(u.values().all(|v| v.as_f64().unwrap() > 0.0));
        let mm = json["uncertainty_mm"]["panda_finger_joint1"]
            .as_f64()
            .unwrap();
        assert!(mm > 0.0 && mm < 10.0, "finger σ {mm} mm");
        assert!(json["ambiguities"].is_array());
    }
    assert!(
        unknown["camera_uncertainty"]["rotation_deg"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(known.get("camera_uncertainty").is_none());
    let init = ok_json(&["estimate", "--frame", f, "--json", "--iterations", "0"]);
    let s7 = init["uncertainty_deg"]["panda_joint7"].as_f64().unwrap();
    let range = 2.0 * 2.8973f64.to_degrees();
    assert!((s7 - range / 12f64.sqrt()).abs() < 0.01, "σ7 {s7}");
    let observed = init["observed_joints"].as_array().unwrap();
    assert!(!observed.contains(&serde_json::json!("panda_joint7")));
    let s2 = init["uncertainty_deg"]["panda_joint2"].as_f64().unwrap();
    assert!(s2 < 10.0, "keypoints determine joint 2: σ {s2}");
}

/// `eval --json` carries the calibration columns and per-frame σ's; `--plot-calibration`
/// writes the plot.
#[test]
fn eval_reports_calibration_and_plots_it() {
    let dir = std::env::temp_dir().join(format!("edmpose-calib-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (json, png) = (dir.join("eval.json"), dir.join("calibration.png"));
    run_ok(&[
        "eval",
        "--dataset",
        fixture("realsense").to_str().unwrap(),
        "--iterations",
        "3",
        "--camera-pose",
        "truth",
        "--json",
        json.to_str().unwrap(),
        "--plot-calibration",
        png.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(&json).unwrap();
    let typed: edmpose_cli::output::EvalDoc =
        serde_json::from_str(&text).expect("eval --json is an EvalDoc");
    assert_eq!(typed.datasets[0].camera, "known");
    assert_eq!(typed.datasets[0].per_frame[0].frames.len(), 3);
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    let set = &doc["datasets"][0];
    let row = &set["results"][0];
    let cal = row["calibration"].as_object().unwrap();
    assert_eq!(cal.len(), 7);
    assert!(cal
        .values()
        .all(|v| (0.0..=1.0).contains(&v.as_f64().unwrap())));
    // The milliseconds by stage: the initializer and the refinement's stages, which add up
    // to the frame's milliseconds (less the report's assembly).
    let stages = row["ms_per_stage"].as_object().unwrap();
    for k in ["initializer", "prepare", "tip", "steps", "confidence"] {
        assert!(stages.contains_key(k), "no {k} in {stages:?}");
    }
    let total: f64 = stages.values().map(|v| v.as_f64().unwrap()).sum();
    let ms = row["ms_per_frame"].as_f64().unwrap();
    assert!(
        total <= ms && total >= 0.9 * ms,
        "stages {total} of {ms} ms"
    );
    let f = row["observed_fraction"].as_f64().unwrap();
    assert!(f > 0.5 && f <= 1.0, "observed fraction {f}");
    assert!(row.get("mae_deg_unobserved").is_some());
    let frames = set["per_frame"][0]["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3);
    assert_eq!(frames[0]["sigma_deg"].as_array().unwrap().len(), 7);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    std::fs::remove_dir_all(&dir).ok();
}

/// Read a generated frame's keypoint pixels and mask.
fn keypoints_and_mask(dir: &Path, k: usize) -> (Vec<[f64; 2]>, image::GrayImage) {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{k:06}.json"))).unwrap())
            .unwrap();
    let kps = json["objects"][0]["keypoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| {
            let p = &k["projected_location"];
            [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()]
        })
        .collect();
    let mask = image::open(dir.join(format!("{k:06}.mask.png")))
        .unwrap()
        .to_luma8();
    (kps, mask)
}

fn synth(out: &Path, frames: usize, noisy: Option<u64>) {
    let like = asset("examples/000000.json");
    let frames = frames.to_string();
    let mut args = vec![
        "synth-sequence".to_string(),
        "--like".into(),
        like.to_str().unwrap().into(),
        "--out".into(),
        out.to_str().unwrap().into(),
        "--frames".into(),
        frames,
    ];
    if let Some(seed) = noisy {
        args.extend(["--noisy".into(), "--seed".into(), seed.to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    run_ok(&args);
}

/// `synth-sequence --noisy`: keypoints off by about the noisy sets' 2.5 px (RMS per
/// coordinate over 4 frames), masks with ragged, shifted boundaries (IoU with the clean
/// mask well below 1 but the robot still there), the same seed the same files, another
/// seed other noise.
#[test]
fn synth_sequence_noisy_corrupts_like_the_noisy_sets() {
    let base = std::env::temp_dir().join(format!("edmpose-noisy-seq-{}", std::process::id()));
    let (clean, a, b, c) = (
        base.join("clean"),
        base.join("a"),
        base.join("b"),
        base.join("c"),
    );
    synth(&clean, 4, None);
    synth(&a, 4, Some(3));
    synth(&b, 4, Some(3));
    synth(&c, 4, Some(4));
    let (mut sq, mut n) = (0.0, 0usize);
    for k in 0..4 {
        let (kc, mc) = keypoints_and_mask(&clean, k);
        let (ka, ma) = keypoints_and_mask(&a, k);
        for (p, q) in kc.iter().zip(&ka) {
            sq += (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
            n += 2;
        }
        let (mut inter, mut union) = (0usize, 0usize);
        for (p, q) in mc.pixels().zip(ma.pixels()) {
            let (p, q) = (p.0[0] != 0, q.0[0] != 0);
            inter += (p && q) as usize;
            union += (p || q) as usize;
        }
        let iou = inter as f64 / union as f64;
        assert!((0.5..0.97).contains(&iou), "frame {k}: IoU {iou:.3}");
        let (kb, mb) = keypoints_and_mask(&b, k);
        assert_eq!(ka, kb, "same seed, same keypoints");
        assert_eq!(ma, mb, "same seed, same mask");
    }
    let rms = (sq / n as f64).sqrt();
    assert!((1.5..3.5).contains(&rms), "keypoint noise RMS {rms:.2} px");
    let (ka, _) = keypoints_and_mask(&a, 0);
    let (kc, _) = keypoints_and_mask(&c, 0);
    assert_ne!(ka, kc, "another seed, other noise");
    std::fs::remove_dir_all(&base).ok();
}

/// Tracking acts on the confidence: over a noisy generated video (80 frames like the noisy
/// fixture, seed 7, calibrated camera) the hand's twin is weighed at the image's resolution
/// in every frame where it is within the noise, and taken when it wins three frames running
/// (two, where together they say so as strongly). Measured 2026-12-15: joint 7 wrong (> 30°)
/// in 6 frames, at most 3 in a row (mean 13.6°); carrying the first choice, as before, it was
/// wrong 21 frames in a row (mean 48.2°). Measured 2026-12-22: 4 frames, at most 2 in a row
/// (mean 11.0°); with the three-frame rule alone, 6 in a row after a re-acquisition that
/// landed a quarter turn off. The frames where it is wrong do not call it observed.
#[test]
fn tracking_does_not_carry_a_wrong_hand_twin() {
    let dir = std::env::temp_dir().join(format!("edmpose-track-twin-{}", std::process::id()));
    let like = fixture("kinect-noisy/000000.json");
    run_ok(&[
        "synth-sequence",
        "--like",
        like.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--frames",
        "80",
        "--noisy",
        "--seed",
        "7",
    ]);
    let json = dir.join("track.json");
    run_ok(&[
        "track",
        "--dataset",
        dir.to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--renderer",
        "cpu",
        "--json",
        json.to_str().unwrap(),
    ]);
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let e7: Vec<f64> = doc["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["joint_error_deg"][6].as_f64().unwrap())
        .collect();
    let (mut run, mut longest) = (0, 0);
    for &e in &e7 {
        run = if e > 30.0 { run + 1 } else { 0 };
        longest = longest.max(run);
    }
    let mean = e7.iter().sum::<f64>() / e7.len() as f64;
    // Each frame says how sure it is: every joint's σ, and joint 7 never called observed
    // where it is more than 30° off.
    for (k, f) in doc["frames"].as_array().unwrap().iter().enumerate() {
        let sigma = f["sigma_deg"].as_array().unwrap();
        assert_eq!(sigma.len(), 7, "frame {k}: {f}");
        assert!(sigma.iter().all(|s| s.as_f64().is_some_and(|s| s > 0.0)));
        if e7[k] > 30.0 {
            assert_eq!(
                f["observed"][6], false,
                "frame {k}: joint 7 {:.0}° off",
                e7[k]
            );
        }
    }
    assert!(
        longest <= 3,
        "joint 7 wrong {longest} frames in a row: {e7:?}"
    );
    assert!(mean < 16.0, "joint 7 mean error {mean:.1}°");
    std::fs::remove_dir_all(&dir).ok();
}

/// The confidence is the estimate's where the polish left it. Noisy Kinect dev frame 39
/// (`tests/fixtures/kinect-gauge-walk/`, an unknown camera): the 320×240 searches leave joint
/// 1 33° off and the polish's gauge walk takes it to the truth (0.6°, measured). Before the
/// twenty-fifth session the confidence stayed the 320×240 estimate's, its competitors moved
/// along with the walk: joint 1 at σ 39.5° with a competitor listed at a gap of 0.0σ, about a
/// state neither refinement had scored. Computed again where the walk ended: σ 1.8°, no
/// competitor, joint 1 observed (measured), the error inside 2σ.
#[test]
fn the_confidence_is_computed_where_the_polish_ends() {
    let frame = fixture("kinect-gauge-walk/000039.json");
    let json = estimate(&frame, None, false);
    let (e, s) = errors_and_sigmas(&json, &frame)[0];
    assert!(e < 3.0, "joint 1 {e:.1}° off: the fixture's walk");
    assert!(
        e <= 2.0 * s && s < 5.0,
        "joint 1 {e:.1}° off with σ {s:.1}°"
    );
    let on_joint_1 = json["ambiguities"].as_array().unwrap().iter().any(|a| {
        a["joints"]
            .as_array()
            .unwrap()
            .contains(&serde_json::json!("panda_joint1"))
    });
    assert!(
        !on_joint_1,
        "a competitor on joint 1: {}",
        json["ambiguities"]
    );
    let observed = json["observed_joints"].as_array().unwrap();
    assert!(observed.contains(&serde_json::json!("panda_joint1")));
}
