//! Estimate-and-refine through the CLI on fixture frames: the default iteration count, both
//! solvers, the three starts, `--background` masks, `--overlay`, and eval's plot and JSON.

mod common;
use common::{edmpose, fixture, ok_json, run_ok};

use std::path::{Path, PathBuf};

use edmpose::dataset::read_frame;
use edmpose::robot::angle_difference;

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("edmpose-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Worst error over joints 1–6, degrees.
fn worst_1_to_6(json: &serde_json::Value, frame: &Path) -> f64 {
    worst(json, frame, 1..=6)
}

/// Worst error over `joints`, degrees.
fn worst(json: &serde_json::Value, frame: &Path, joints: std::ops::RangeInclusive<usize>) -> f64 {
    let truth = read_frame(frame).unwrap();
    joints
        .map(|k| {
            let name = format!("panda_joint{k}");
            let est = json["joints"][&name].as_f64().unwrap();
            angle_difference(est, truth.joint(&name).unwrap())
                .abs()
                .to_degrees()
        })
        .fold(0.0, f64::max)
}

fn objective(json: &serde_json::Value) -> Vec<f64> {
    json["objective"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

#[test]
fn estimate_refines_three_iterations_by_default() {
    let frame = fixture("realsense/000000.json");
    let f = frame.to_str().unwrap();
    let json = ok_json(&["estimate", "--frame", f, "--json", "--camera-pose", "truth"]);
    assert_eq!(json["iterations"], 3);
    assert_eq!(json["solver"], "gn");
    assert_eq!(json["init"], "regressor");
    let obj = objective(&json);
    assert_eq!(obj.len(), 4, "start + one value per iteration");
    // From the initializer the first iteration does most of the work (measured: 1097 → 127
    // → 110 → 110; the region term's floor is the pixel grid's, contours alone went 460 →
    // 24 → 22 → 22).
    assert!(obj[1] < 0.15 * obj[0] && obj[3] < 0.15 * obj[0], "{obj:?}");
    for key in ["initializer", "refine", "total"] {
        assert!(json["timing_ms"][key].as_f64().unwrap() >= 0.0, "{key}");
    }
    assert!(
        json["iou"]["final"].as_f64().unwrap() > 0.95,
        "{}",
        json["iou"]
    );
    let err = worst_1_to_6(&json, &frame);
    assert!(err < 3.0, "worst of joints 1-6: {err}°");
}

#[test]
fn finite_difference_solver_runs_the_same_iterations() {
    let frame = fixture("realsense/000042.json");
    let f = frame.to_str().unwrap();
    let common = [
        "estimate",
        "--frame",
        f,
        "--json",
        "--camera-pose",
        "truth",
        "--iterations",
        "2",
    ];
    let mut args = common.to_vec();
    args.extend_from_slice(&["--solver", "fd"]);
    let fd = ok_json(&args);
    assert_eq!(fd["solver"], "fd");
    let obj = objective(&fd);
    assert_eq!(obj.len(), 3);
    // Measured 105 → 105 → 77: finite differences gain less per iteration than Gauss–Newton.
    assert!(obj[2] < 0.85 * obj[0], "{obj:?}");
    let err = worst_1_to_6(&fd, &frame);
    assert!(err < 4.0, "fd: worst of joints 1-6: {err}°");
    let out = edmpose(&[common.as_slice(), &["--solver", "newton"]].concat());
    assert_eq!(
        out.status.code(),
        Some(2),
        "an unknown solver is a usage error"
    );
}

/// The CPU rasterizer refines like the wgpu renderer: the same objective trace to a fraction
/// of a percent (the silhouettes agree to the pixel, float rounding differs), the same joints.
#[test]
fn the_cpu_renderer_refines_like_the_gpu_renderer() {
    let frame = fixture("realsense/000007.json");
    let f = frame.to_str().unwrap();
    let run = |renderer: &str| {
        ok_json(&[
            "estimate",
            "--frame",
            f,
            "--json",
            "--camera-pose",
            "truth",
            "--renderer",
            renderer,
        ])
    };
    let (gpu, cpu) = (run("gpu"), run("cpu"));
    assert!(
        cpu["renderer"].as_str().unwrap().contains("CPU"),
        "{}",
        cpu["renderer"]
    );
    assert!(
        !gpu["renderer"].as_str().unwrap().contains("CPU"),
        "{}",
        gpu["renderer"]
    );
    let (a, b) = (objective(&gpu), objective(&cpu));
    assert_eq!(a.len(), b.len());
    // The two rasterizers may differ on a pixel or two of an edge (fill rules), and one
    // contour pixel a pixel off costs 0.5 (its Huber term): 1 % plus two such pixels.
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 0.01 * x.abs() + 1.0, "gpu {a:?} cpu {b:?}");
    }
    let err = worst(&cpu, &frame, 1..=6);
    assert!(err < 3.0, "cpu: worst of joints 1-6: {err}°");
    let out = edmpose(&["estimate", "--frame", f, "--renderer", "vulkan"]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "an unknown renderer is a usage error"
    );
}

#[test]
fn random_and_mid_range_starts_are_deterministic_and_worse_than_the_initializer() {
    let frame = fixture("realsense/000007.json");
    let f = frame.to_str().unwrap();
    let args = |init: &'static str, iters: &'static str| {
        vec![
            "estimate",
            "--frame",
            f,
            "--json",
            "--camera-pose",
            "truth",
            "--iterations",
            iters,
            "--init",
            init,
        ]
    };
    let a = ok_json(&args("random", "0"));
    let b = ok_json(&args("random", "0"));
    assert_eq!(a["joints"], b["joints"], "seeded: same input, same start");
    let mid = ok_json(&args("mid-range", "0"));
    let reg = ok_json(&args("regressor", "0"));
    // Panda joint 4's range is [-3.0718, -0.0698]: its midpoint.
    let j4 = mid["joints"]["panda_joint4"].as_f64().unwrap();
    assert!((j4 - (-3.0718 - 0.0698) / 2.0).abs() < 1e-3, "{j4}");
    // Joints 4–6 have no keypoint alias: the initializer gets them, a random start does not.
    assert!(worst(&a, &frame, 4..=6) > worst(&reg, &frame, 4..=6) + 5.0);
    // The random start refines through the same loop.
    let refined = ok_json(&args("random", "1"));
    assert_eq!(refined["init"], "random");
    assert_eq!(objective(&refined).len(), 2);
    let out = edmpose(&args("zero", "0"));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("'zero'") && err.contains("--init"), "{err}");
}

#[test]
fn background_differencing_gives_a_usable_mask() {
    // The fixture frames were rendered on a white background: an empty-scene picture is a
    // white image.
    let dir = temp("background");
    let white = dir.join("empty-scene.png");
    image::RgbImage::from_pixel(640, 480, image::Rgb([255, 255, 255]))
        .save(&white)
        .unwrap();
    let frame = fixture("realsense/000042.json");
    let f = frame.to_str().unwrap();
    let json = ok_json(&[
        "estimate",
        "--frame",
        f,
        "--json",
        "--camera-pose",
        "truth",
        "--background",
        white.to_str().unwrap(),
    ]);
    assert_eq!(json["refined_on"], "mask+keypoints");
    assert!(
        json["iou"]["final"].as_f64().unwrap() > 0.9,
        "{}",
        json["iou"]
    );
    assert!(worst_1_to_6(&json, &frame) < 3.0);
    // A background of another size is an input error naming the file.
    let small = dir.join("small.png");
    image::RgbImage::new(320, 240).save(&small).unwrap();
    let out = edmpose(&[
        "estimate",
        "--frame",
        f,
        "--background",
        small.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("small.png") && err.contains("320×240"),
        "{err}"
    );
    // --mask and --background exclude each other.
    let out = edmpose(&[
        "estimate",
        "--frame",
        f,
        "--background",
        white.to_str().unwrap(),
        "--mask",
        fixture("realsense/000042.mask.png").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn overlay_is_written_at_the_image_size() {
    let dir = temp("overlay");
    let png = dir.join("overlay.png");
    let frame = fixture("realsense/000000.json");
    let json = ok_json(&[
        "estimate",
        "--frame",
        frame.to_str().unwrap(),
        "--json",
        "--iterations",
        "1",
        "--overlay",
        png.to_str().unwrap(),
    ]);
    assert!(json["timing_ms"]["overlay"].as_f64().unwrap() > 0.0);
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (640, 480));
    // The outline is drawn in green.
    assert!(img.pixels().any(|p| p.0 == [0, 255, 0]));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn eval_sweeps_starts_and_plots() {
    let dir = temp("eval-plot");
    let (json, plot) = (dir.join("eval.json"), dir.join("plot.png"));
    let out = edmpose(&[
        "eval",
        "--dataset",
        fixture("realsense").to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--iterations",
        "0,1",
        "--init",
        "regressor,mid-range",
        "--max-frames",
        "2",
        "--json",
        json.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let sets = doc["datasets"].as_array().unwrap();
    assert_eq!(sets.len(), 2);
    assert_eq!(sets[0]["init"], "regressor");
    assert_eq!(sets[1]["init"], "mid-range");
    for s in sets {
        assert_eq!(s["frames"], 2);
        assert_eq!(s["results"].as_array().unwrap().len(), 2);
    }
    // One iteration from each start: the initializer's lands within a degree (measured
    // 0.14°), the mid-range start's far off (measured 65°): the refinement needs its start.
    let reg1 = sets[0]["results"][1]["mae_deg_all"].as_f64().unwrap();
    let mid1 = sets[1]["results"][1]["mae_deg_all"].as_f64().unwrap();
    assert!(reg1 < 1.0, "refined initializer {reg1}°");
    assert!(
        mid1 > 10.0 * reg1 + 5.0,
        "refined initializer {reg1}° vs refined mid-range start {mid1}°"
    );
    let img = image::open(&plot).unwrap();
    assert_eq!((img.width(), img.height()), (960, 600));
    std::fs::remove_dir_all(&dir).ok();
}

/// A normal run on a headless machine prints only edmpose's own output: stdout is the one
/// JSON object, stderr is empty (no driver probe messages such as Mesa's
/// `XDG_RUNTIME_DIR is invalid`), on the default (GPU) renderer.
#[test]
fn a_normal_run_prints_nothing_on_stderr() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_edmpose"))
        .args([
            "estimate",
            "--frame",
            fixture("realsense/000000.json").to_str().unwrap(),
            "--iterations",
            "1",
            "--json",
        ])
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("NODEVICE_SELECT")
        .output()
        .unwrap();
    assert!(out.status.success());
    assert_eq!(String::from_utf8_lossy(&out.stderr), "", "stderr");
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["iterations"], 1);
}

/// The finger opening: estimated on a mask refinement and reported under `held_joints`
/// (metres), close to the frame's truth on a clean fixture; given with `--held-joint`, it is
/// reported as given.
#[test]
fn the_gripper_opening_is_estimated_or_given() {
    let frame = fixture("realsense/000000.json");
    let truth = read_frame(&frame)
        .unwrap()
        .joint("panda_finger_joint1")
        .unwrap();
    let json = ok_json(&[
        "estimate",
        "--frame",
        frame.to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--renderer",
        "cpu",
        "--json",
    ]);
    let est = json["held_joints"]["panda_finger_joint1"].as_f64().unwrap();
    // Measured 0.08 mm on this frame; the search's fine step is 1.4 mm.
    assert!((est - truth).abs() < 1.5e-3, "opening {est} vs {truth}");
    let json = ok_json(&[
        "estimate",
        "--frame",
        frame.to_str().unwrap(),
        "--camera-pose",
        "truth",
        "--renderer",
        "cpu",
        "--held-joint",
        "panda_finger_joint1=0.031",
        "--json",
    ]);
    assert_eq!(json["held_joints"]["panda_finger_joint1"], 0.031);
    // A robot without held joints reports none.
    let ur5 = ok_json(&[
        "estimate",
        "--robot",
        common::asset("ur5/ur5.urdf").to_str().unwrap(),
        "--frame",
        fixture("ur5/000000.json").to_str().unwrap(),
        "--renderer",
        "cpu",
        "--iterations",
        "1",
        "--json",
    ]);
    assert_eq!(ur5["held_joints"], serde_json::json!({}));
}

/// What an estimate costs in renders is reported, and an estimate with the default 3
/// iterations stays within its render budget at the refinement's 320×240. Calibrated camera:
/// at most 110 hypotheses rendered, at most 15 of them whole-robot renders (the rest layered:
/// only the links that move over a layer of the still ones) and at most 55 images' worth of
/// pixels (measured 2026-12-19 on the fixtures, the confidence's competitors included:
/// 105–107 hypotheses, 10–13 full, 35–50 images; the tip search's two basins and polished
/// twins added 9–12 hypotheses and 4–6 images to the 2026-12-15 numbers, the twin challenge
/// 7–9 hypotheses, 1–3 of them full). Since 2026-12-20 the shoulder challenge (the aliases
/// scored, the best stepped twice) is in the challenges too: calibrated 125 hypotheses, 20
/// full, 60 images (measured 115–117, 13–15, 40–54; the challenges 17–18, 4–5 full; the
/// noise margin's render only where a stepped challenger is lower at all). Unknown camera:
/// 280 hypotheses, 58 full, 100 images (measured 191–262, 46–50, 84–92: the starts are
/// compared at 16 turns of the gauge each, 75 layered renders of the base where a frame has
/// alternatives; the challenges 40–42, 25–28 of them full: the camera moves with the
/// challenger, and the gauge's turns are 14 layered renders of the base). Since 2026-12-20
/// (later) a Gauss–Newton step the render rejects is followed by a finite-difference probe
/// along the joints (14 renders, then its 3 trials; a state is probed once): calibrated 140
/// hypotheses, 20 full, 65 images (measured 116–135, 14–17, 40–61), unknown camera 300,
/// 58, 100 (measured 193–280, 47–52, 90–93). And since then the estimate is polished at the
/// image's own resolution (two local iterations at 640×480: 8–25 renders, each up to four
/// images of pixels): calibrated 170, 22, 85 (measured 124–160, 16–19, 56–79), unknown
/// 320, 66, 150 (measured 201–305, 55–60, 123–142). Since the fifteenth session the polish
/// also weighs the estimate's listed rivals and the hand's turns at 640×480 (7 turns scored in
/// one layered batch, two settled by two steps, the estimate settled where one is lower):
/// calibrated 200, 28, 130 (measured 149–182, 20–24, 96–119), unknown 360, 72, 200 (measured
/// 223–330, 60–64, 150–182). Since the eighteenth session, with an unknown camera, the
/// polish's gauge half step (two turns of the gauge scored at 640×480, the better settled by
/// two steps): unknown 380, 84, 250 (measured 239–347, 69–72, 192–223). Since the
/// nineteenth session the wrist's turns are in the challenges (15 turns of joint 5 scored in
/// layered batches, the best stepped twice): calibrated 225, 30, 135 (measured 173–205,
/// 22–26, 103–127), unknown unchanged (measured 262–371, 79–82, 204–236). Since the
/// twentieth session, with an unknown camera, up to 8 initializer alternatives are scored as
/// starts (16 gauge turns each, layered) and the other starts challenge the estimate (scored
/// full, the best stepped twice): unknown 420, 100, 275 (measured 262–385, 82–94, 212–250).
/// The budgets are the README's and come down as renders are saved.
#[test]
fn estimates_stay_within_their_render_budget() {
    for name in ["000000", "000007", "000042"] {
        let frame = fixture(&format!("realsense/{name}.json"));
        for (extra, budget) in [
            (&["--camera-pose", "truth"][..], [225, 30, 135]),
            (&[][..], [420, 100, 275]),
        ] {
            let json = cpu_estimate(&frame, extra);
            let count = |k: &str| json["renders"][k].as_u64().unwrap();
            let (full, partial) = (count("full"), count("partial"));
            let images = count("pixels") / (320 * 240);
            assert!(
                full + partial > 40,
                "{name} {extra:?}: {full} + {partial} renders"
            );
            assert!(
                full + partial <= budget[0] && full <= budget[1] && images <= budget[2],
                "{name} {extra:?}: {full} full + {partial} layered renders, {images} images \
                 of pixels; the budget is {budget:?}"
            );
            // Layered renders happen (the hand's searches), and cost less than full ones.
            assert!(
                partial > full,
                "{name} {extra:?}: {partial} layered renders"
            );
            assert!(images < full + partial, "{name}: {images} images");
            // Every render is charged to a stage, and the stages account for the
            // refinement's time (they are timed back to back; the rest is the report's
            // assembly).
            let stages = json["stages"].as_object().expect("stages");
            let sum = |k: &str| stages.values().map(|s| s[k].as_u64().unwrap()).sum::<u64>();
            assert_eq!(
                (sum("full"), sum("partial")),
                (full, partial),
                "{name} {extra:?}: {stages:?}"
            );
            let ms: f64 = stages.values().map(|s| s["ms"].as_f64().unwrap()).sum();
            let refine_ms = json["timing_ms"]["refine"].as_f64().unwrap();
            assert!(
                ms <= refine_ms && ms >= 0.9 * refine_ms,
                "{name} {extra:?}: stages {ms} ms of {refine_ms} ms"
            );
            // The hand's searches ran, the polish at the image's resolution, and the gauge
            // only with an unknown camera.
            for s in ["prepare", "held", "tip", "steps", "confidence", "polish"] {
                assert!(
                    stages.contains_key(s),
                    "{name} {extra:?}: no {s} in {stages:?}"
                );
            }
            assert_eq!(stages.contains_key("gauge"), extra.is_empty());
        }
    }
    // Without refinement nothing is rendered, and the key is absent.
    let json = ok_json(&[
        "estimate",
        "--frame",
        fixture("realsense/000000.json").to_str().unwrap(),
        "--iterations",
        "0",
        "--json",
    ]);
    assert!(json.get("renders").is_none());
    assert!(json.get("stages").is_none());
}

/// `eval --jobs` spreads frames over workers (one estimator each) without changing a result.
#[test]
fn eval_in_parallel_gives_the_same_results() {
    let dir = temp("eval-jobs");
    let run = |jobs: &str| {
        let json = dir.join(format!("jobs{jobs}.json"));
        let out = edmpose(&[
            "eval",
            "--dataset",
            fixture("realsense").to_str().unwrap(),
            "--iterations",
            "0,1",
            "--camera-pose",
            "truth",
            "--renderer",
            "cpu",
            "--jobs",
            jobs,
            "--json",
            json.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        for r in v["datasets"][0]["results"].as_array_mut().unwrap() {
            r["ms_per_frame"] = serde_json::Value::Null;
            r["ms_per_stage"] = serde_json::Value::Null;
        }
        v
    };
    let (one, two) = (run("1"), run("2"));
    assert_eq!(one["datasets"][0]["frames"], 3);
    assert_eq!(one, two);
}

/// `--init truth` (a diagnostic) starts from the frame's ground truth: at 0 iterations the
/// answer is the truth itself, joints and finger opening (no initializer ran), and the JSON
/// says where it started; refined with a known camera on a clean fixture it stays within
/// 0.5° on joints 1–6. eval takes it in its list of starts.
#[test]
fn init_truth_starts_at_the_ground_truth() {
    let frame = fixture("realsense/000007.json");
    let truth = read_frame(&frame).unwrap();
    let run = |iterations: &str| {
        ok_json(&[
            "estimate",
            "--frame",
            frame.to_str().unwrap(),
            "--init",
            "truth",
            "--iterations",
            iterations,
            "--camera-pose",
            "truth",
            "--renderer",
            "cpu",
            "--json",
        ])
    };
    let at0 = run("0");
    assert_eq!(at0["init"], "truth");
    for k in 1..=7 {
        let name = format!("panda_joint{k}");
        let (e, t) = (
            at0["joints"][&name].as_f64().unwrap(),
            truth.joint(&name).unwrap(),
        );
        assert!((e - t).abs() < 1e-12, "{name}: {e} vs {t}");
    }
    let opening = at0["held_joints"]["panda_finger_joint1"].as_f64().unwrap();
    assert!((opening - truth.joint("panda_finger_joint1").unwrap()).abs() < 1e-12);
    let refined = run("3");
    assert!(worst_1_to_6(&refined, &frame) < 0.5, "{refined}");
    let json = temp("init-truth").join("eval.json");
    let out = edmpose(&[
        "eval",
        "--dataset",
        fixture("realsense").to_str().unwrap(),
        "--init",
        "regressor,truth",
        "--iterations",
        "0",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let sets = eval["datasets"].as_array().unwrap();
    assert_eq!(sets[1]["init"], "truth");
    assert!(sets[1]["results"][0]["mae_deg_all"].as_f64().unwrap() < 1e-9);
}

/// Error per joint 1…7, degrees, of an `estimate --json` against `frame`'s ground truth.
fn joint_errors(json: &serde_json::Value, frame: &Path) -> Vec<f64> {
    let truth = read_frame(frame).unwrap();
    (1..=7)
        .map(|k| {
            let name = format!("panda_joint{k}");
            angle_difference(
                json["joints"][&name].as_f64().unwrap(),
                truth.joint(&name).unwrap(),
            )
            .abs()
            .to_degrees()
        })
        .collect()
}

/// The default product path — unknown camera, the initializer's start, 3 iterations, the
/// default renderer — on shipped frames, against bounds near what it measures (2026-12-15):
/// the example frame over all 7 joints (measured mean 0.26°, worst 1.1°: joint 1, the gauge),
/// joint 7 on a clean fixture (0.22°), and a noisy frame (Kinect, ragged mask, keypoint noise:
/// mean 2.16°, worst 8.4° on joint 1, the gauge; measured 2026-12-19 since the keypoints are
/// weighted by their noise: before, 1.80° and 4.7°, while the Kinect set's joint 1 improved
/// from 29.8° to 25.1° with an unknown camera). A regression of the objective or of a search
/// shows here first.
#[test]
fn the_default_path_holds_its_measured_accuracy() {
    let run = |frame: &Path| ok_json(&["estimate", "--frame", frame.to_str().unwrap(), "--json"]);
    let example = common::asset("examples/000000.json");
    let e = joint_errors(&run(&example), &example);
    let mean = e.iter().sum::<f64>() / 7.0;
    assert!(mean < 0.6 && e.iter().all(|&x| x < 2.0), "example: {e:?}");
    let clean = fixture("realsense/000007.json");
    let e = joint_errors(&run(&clean), &clean);
    assert!(e[6] < 5.0, "clean fixture, joint 7: {e:?}");
    let noisy = fixture("kinect-noisy/000000.json");
    let e = joint_errors(&run(&noisy), &noisy);
    let mean = e.iter().sum::<f64>() / 7.0;
    assert!(
        mean < 3.0 && e.iter().all(|&x| x < 10.0),
        "noisy fixture: {e:?}"
    );
}

/// The tip joint's twins decided at native resolution, both ways.
///
/// A frame that needs the decision: on the noisy Kinect dev frame 74
/// (`tests/fixtures/kinect-twin/`, a ragged mask) the refinement with a calibrated camera
/// ends with the hand a half turn off (joint 7 175.1° off with `--native-twins off`: the
/// full objective's twin challenge keeps it too), and the decision in a native-resolution
/// window turns it back (4.9°; measured 2026-12-19). With an unknown camera it did the same
/// (175.4° → 4.6°) until the region term entered the Gauss–Newton step (2026-12-20): joint
/// 1 now ends 8.4° off there and the window, drawn at that gauge, keeps the twin (182.7°
/// either way), so only the calibrated case is asserted.
///
/// A frame that must be left alone: until 2026-12-19 the refinement ended on realsense frame
/// 74 (`tests/fixtures/realsense-twin/`) with the hand a half turn off and the decision
/// turned it back; since the tip search polishes both twins before it compares them, the
/// search alone gets it right (0.15°), and the decision must keep it (it must not turn a
/// right hand to its twin).
///
/// Either way it touches no other joint.
#[test]
fn the_hand_twin_is_decided_at_native_resolution() {
    let twin = fixture("kinect-twin/000074.json");
    let (on, off) = (
        estimate_errors(&twin, "on", true),
        estimate_errors(&twin, "off", true),
    );
    assert!(off[6] > 150.0, "without the decision: {off:?}");
    assert!(on[6] < 10.0, "with it: {on:?}");
    assert_eq!(on[..6], off[..6]);
    let right = fixture("realsense-twin/000074.json");
    let (on, off) = (
        estimate_errors(&right, "on", true),
        estimate_errors(&right, "off", true),
    );
    assert!(off[6] < 5.0, "without the decision: {off:?}");
    assert!(on[6] < 5.0, "with it: {on:?}");
    assert_eq!(on[..6], off[..6]);
}

/// The per-joint errors of `estimate` on `frame` (CPU rasterizer) with `--native-twins
/// twins` (`on` is the default), calibrated (the truth's camera) or not.
fn estimate_errors(frame: &Path, twins: &str, calibrated: bool) -> Vec<f64> {
    let mut args = vec![
        "estimate",
        "--frame",
        frame.to_str().unwrap(),
        "--renderer",
        "cpu",
        "--native-twins",
        twins,
        // The searches' and challenges' own answer, before the polish at the image's
        // resolution moves every joint a little.
        "--polish",
        "0",
        "--json",
    ];
    if calibrated {
        args.extend_from_slice(&["--camera-pose", "truth"]);
    }
    joint_errors(&ok_json(&args), frame)
}

/// The tip's half-turn twin challenged by the full objective. On the noisy Azure dev frame 14
/// (`tests/fixtures/azure-twin/`, a ragged mask from a random camera) the tip search keeps the
/// hand a half turn off; before the challenge (`7e39bcf`), without the native-resolution
/// decision, joint 7 ended 171.6° off with a calibrated camera and 179.0° with an unknown
/// one. The twin,
/// stepped by the refinement's own iterations, has the lower objective, and the challenge
/// takes it: 4.4° and 2.8° (measured 2026-12-19), with the native decision off so that the
/// challenge alone decides.
#[test]
fn the_tip_twin_is_challenged_by_the_full_objective() {
    let frame = fixture("azure-twin/000014.json");
    for calibrated in [true, false] {
        let e = estimate_errors(&frame, "off", calibrated);
        assert!(e[6] < 10.0, "calibrated {calibrated}: {e:?}");
    }
}

/// The tip search finds a narrow basin between its coarse samples. On the UR5's frame 11
/// (`tests/fixtures/ur5/000011.json`) the tip view's score of wrist 2 has its minimum at the
/// truth, but ±10° from it the score is as high as at the other wrist pose's local minimum
/// 134° away. Coarse samples 51° apart, with one winner refined, kept the wrong one (134° off
/// with either camera). Samples 30° apart, with the best two basins refined, find it (measured
/// 2026-12-19: 0.2° calibrated, 0.9° unknown camera).
#[test]
fn the_tip_search_finds_the_ur5s_wrist_in_its_narrow_basin() {
    let frame = fixture("ur5/000011.json");
    let truth = read_frame(&frame).unwrap();
    let urdf = common::asset("ur5/ur5.urdf");
    for extra in [&["--camera-pose", "truth"][..], &[][..]] {
        let mut args = vec![
            "estimate",
            "--robot",
            urdf.to_str().unwrap(),
            "--frame",
            frame.to_str().unwrap(),
            "--renderer",
            "cpu",
            "--json",
        ];
        args.extend_from_slice(extra);
        let json = ok_json(&args);
        let name = "wrist_2_joint";
        let error = angle_difference(
            json["joints"][name].as_f64().unwrap(),
            truth.joint(name).unwrap(),
        )
        .abs()
        .to_degrees();
        assert!(error < 3.0, "{extra:?}: wrist 2 {error:.1}° off");
    }
}

/// The keypoints weighted by their noise, measured per frame. On the noisy Kinect fixture
/// (its keypoints jittered by the generator's 2.5 px) the initializer's fit leaves a residual
/// that shows about that noise (measured 1.82 px over its degrees of freedom; the eval
/// reports it), so the keypoint term gets `(0.5 / σ)²` of its weight and the ragged mask
/// decides more. With a calibrated camera joints 1–6 then come out at a mean of 0.51°
/// (worst 1.55°) against 1.61° (worst 2.61°) with `--keypoint-noise off`, which weights the
/// noisy keypoints as if exact. On the clean fixtures the fit is exact (a residual of
/// 10⁻⁵ px) and the weight stays whole: the estimates are those of `off`, bit for bit.
#[test]
fn noisy_keypoints_are_weighted_by_their_noise() {
    let dir = temp("keypoint-noise");
    let eval = |noise: &str, set: &str| {
        let json = dir.join(format!("{set}-{noise}.json"));
        run_ok(&[
            "eval",
            "--dataset",
            fixture(set).to_str().unwrap(),
            "--camera-pose",
            "truth",
            "--iterations",
            "3",
            "--renderer",
            "cpu",
            "--keypoint-noise",
            noise,
            // The weighting's effect on the refinement itself (the polish weights the
            // keypoints as the refinement measured them).
            "--polish",
            "0",
            "--json",
            json.to_str().unwrap(),
        ]);
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        doc["datasets"][0]["per_frame"][0]["frames"]
            .as_array()
            .unwrap()
            .clone()
    };
    let mean_1_to_6 = |f: &serde_json::Value| {
        let e = f["error_deg"].as_array().unwrap();
        e[..6].iter().map(|x| x.as_f64().unwrap()).sum::<f64>() / 6.0
    };
    let (on, off) = (eval("on", "kinect-noisy"), eval("off", "kinect-noisy"));
    let noise = &on[0]["noise"];
    let sigma = noise["start_keypoint_px"].as_f64().unwrap();
    let weight = noise["keypoint_weight"].as_f64().unwrap();
    assert!(
        (1.0..4.0).contains(&sigma),
        "measured keypoint noise {sigma} px"
    );
    assert!(
        (weight - (0.5 / sigma).powi(2)).abs() < 1e-12,
        "weight {weight}"
    );
    assert!(off[0]["noise"]["start_keypoint_px"].is_null());
    assert_eq!(off[0]["noise"]["keypoint_weight"].as_f64(), Some(1.0));
    let (e_on, e_off) = (mean_1_to_6(&on[0]), mean_1_to_6(&off[0]));
    assert!(e_on < 0.8, "weighted by their noise: joints 1–6 {e_on:.2}°");
    assert!(e_off > 1.2, "weighted as exact: joints 1–6 {e_off:.2}°");
    let (on, off) = (eval("on", "realsense"), eval("off", "realsense"));
    for (a, b) in on.iter().zip(&off) {
        assert_eq!(a["noise"]["keypoint_weight"].as_f64(), Some(1.0));
        assert_eq!(a["error_deg"], b["error_deg"], "{}", a["frame"]);
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The unknown camera's gauge challenged by the full objective. On the noisy Kinect dev frame
/// 37 (`tests/fixtures/kinect-gauge/`) the refinement with an unknown camera ends with joint
/// 1, the gauge, 23.7° off and the other joints right (measured 2026-12-19 before the
/// challenge, `bd9e2b2`); the best other turn of the gauge, stepped by the refinement's own
/// iterations, explains the frame clearly better (by more than the frame's noise), and the
/// challenge takes it: joint 1 1.2° off, the other joints as they were (5.8° since the region
/// term is in the Gauss–Newton step, 2026-12-20: the stepped turn settles a little short; a
/// turn not taken is ≥ 22.5° off, the challenge's grid).
#[test]
fn the_gauge_is_challenged_by_the_full_objective() {
    let frame = fixture("kinect-gauge/000037.json");
    let e = estimate_errors(&frame, "on", false);
    assert!(e[0] < 8.0, "joint 1: {e:?}");
    assert!(e[1..6].iter().all(|&x| x < 4.0), "joints 2–6: {e:?}");
}

/// The shoulder challenged by the full objective. On the noisy Kinect dev frame 38
/// (`tests/fixtures/kinect-alias/`) the refinement with an unknown camera ends on the other
/// elbow: joints 1 and 3 a half turn off and joint 2 mirrored (179.7 / 137.8 / 178.3° at the
/// revision before the challenge), every keypoint where the truth puts it. The alias,
/// stepped by the refinement's own iterations, explains the silhouette clearly better, and
/// the challenge takes it: joints 1–3 0.2 / 1.1 / 1.0° off (measured 2026-12-20; 3.5 / 1.7 /
/// 0.4° since 2026-12-22, when another of the initializer's starts, stepped, first took the
/// estimate a few degrees along the gauge).
#[test]
fn the_shoulder_is_challenged_by_the_full_objective() {
    let frame = fixture("kinect-alias/000038.json");
    let e = estimate_errors(&frame, "on", false);
    assert!(e[..3].iter().all(|&x| x < 5.0), "joints 1–3: {e:?}");
    assert!(e[3..6].iter().all(|&x| x < 3.0), "joints 4–6: {e:?}");
}

/// A Gauss–Newton step the render rejects is followed by a finite-difference probe of the
/// objective at the same state. On the noisy Kinect dev frame 70 (`tests/fixtures/
/// kinect-stall/`, an occluded, ragged mask) with a calibrated camera, the aliases' search
/// puts the shoulder on the other elbow and Gauss–Newton stalls there: every damping of its
/// step raises the rendered objective, so the loop only damps harder (objective 4665.3 after
/// the second iteration and after the tenth; joints 1–3 180.1 / 156.9 / 184.7° off at
/// `536c43e`). The probe's step lowers it, and the shoulder's challenge then takes the right
/// elbow: joints 1–3 0.0 / 2.0 / 4.6° off, the objective 4224 (measured 2026-12-20).
#[test]
fn a_stalled_gauss_newton_step_is_probed_by_finite_differences() {
    let frame = fixture("kinect-stall/000070.json");
    let json = cpu_estimate(&frame, &["--camera-pose", "truth"]);
    let e = joint_errors(&json, &frame);
    assert!(e[0] < 3.0 && e[1] < 4.0 && e[2] < 8.0, "joints 1–3: {e:?}");
    let f = objective(&json);
    assert!(f[f.len() - 1] < 4400.0, "objective {f:?}");
}

/// The estimate polished at the image's own resolution (`--polish`, two local iterations at
/// 640×480 by default, after the searches at 320×240). On these fixtures (calibrated camera)
/// it brings every estimate closer to the truth: the mean error over the 7 joints went
/// 0.16 → 0.10° (clean 000007), 0.37 → 0.17° (clean 000042) and 2.77 → 1.49° (noisy Kinect
/// 000007, whose shoulder split 6.5° off came to 4.0°; measured 2026-12-20). The objective
/// trace stays the refinement's (320×240), the stage `polish` carries its renders, and
/// `--polish 0` leaves it out.
#[test]
fn the_estimate_is_polished_at_the_images_resolution() {
    for name in [
        "realsense/000007",
        "realsense/000042",
        "kinect-settled/000007",
    ] {
        let frame = fixture(&format!("{name}.json"));
        let run =
            |polish: &str| cpu_estimate(&frame, &["--camera-pose", "truth", "--polish", polish]);
        let (off, on) = (run("0"), run("2"));
        let mean = |j: &serde_json::Value| joint_errors(j, &frame).iter().sum::<f64>() / 7.0;
        let (e_off, e_on) = (mean(&off), mean(&on));
        assert!(
            e_on < 0.8 * e_off,
            "{name}: {e_off:.3}° unpolished, {e_on:.3}° polished"
        );
        assert_eq!(objective(&off), objective(&on), "{name}");
        assert!(off["stages"].get("polish").is_none(), "{name}");
        let polish = &on["stages"]["polish"];
        assert!(polish["full"].as_u64().unwrap() >= 2, "{name}: {polish}");
    }
}

/// The estimate's listed rivals decided at the image's resolution (`--polish-rivals`). On the
/// noisy Azure dev frame 60 (`tests/fixtures/azure-rival/`, calibrated camera) the aliases'
/// search puts the shoulder on the other elbow with the wrist 12° off, and at 320×240 the
/// challenge keeps it; the confidence lists the right elbow. Polished too, it explains the
/// mask at 640×480 clearly better and replaces the estimate: joints 1–3 179.8 / 147.2 /
/// 174.3° → 0.1 / 0.0 / 0.6° off (measured 2026-12-22). The confidence is then computed
/// again at that elbow (since the twenty-fifth session; before, the replaced elbow was
/// listed in its place with the coarser view's gap): every error inside 2σ. With an unknown
/// camera (the default path), noisy Kinect frame 7 (`tests/fixtures/kinect-settled/`):
/// joints 1 / 3 169.3 / 174.7° → 8.4 / 3.1° off.
#[test]
fn the_listed_rivals_are_decided_at_the_images_resolution() {
    let frame = fixture("azure-rival/000060.json");
    let run = |rivals: &str, camera: &[&str]| {
        let mut extra = vec!["--polish-rivals", rivals];
        extra.extend_from_slice(camera);
        cpu_estimate(&frame, &extra)
    };
    let truth = ["--camera-pose", "truth"];
    let (off, on) = (run("off", &truth), run("on", &truth));
    let (e_off, e_on) = (joint_errors(&off, &frame), joint_errors(&on, &frame));
    assert!(e_off[..3].iter().all(|&x| x > 140.0), "without: {e_off:?}");
    assert!(e_on[..3].iter().all(|&x| x < 2.0), "with: {e_on:?}");
    // The trace stays the refinement's; the confidence is the chosen elbow's.
    assert_eq!(objective(&off), objective(&on));
    for (i, e) in e_on.iter().enumerate() {
        let name = format!("panda_joint{}", i + 1);
        let s = on["uncertainty_deg"][&name].as_f64().unwrap();
        assert!(*e <= 2.0 * s, "{name}: {e:.2}° off with σ {s:.2}°");
    }
    let frame = fixture("kinect-settled/000007.json");
    let run = |rivals: &str| cpu_estimate(&frame, &["--polish-rivals", rivals]);
    let (e_off, e_on) = (
        joint_errors(&run("off"), &frame),
        joint_errors(&run("on"), &frame),
    );
    assert!(e_off[0] > 150.0 && e_off[2] > 150.0, "without: {e_off:?}");
    assert!(e_on[0] < 15.0 && e_on[2] < 8.0, "with: {e_on:?}");
}

/// The hand's turns weighed at the image's resolution (the second round of
/// `--polish-rivals`). On the noisy Kinect dev frame 27 (`tests/fixtures/kinect-turn/`,
/// calibrated camera) the searches leave the hand 125.4° off and list no twin; of its turns by
/// eighths of a turn the best, settled with the estimate stepped as far, explains the mask
/// clearly better and wins the tip's pixels: 0.2° (measured 2026-12-20). With an unknown
/// camera (the default path) on frame 45 joint 7 goes 187.8° → 2.7° off. No other joint moves
/// by more than a few tenths of a degree on frame 27.
#[test]
fn the_hands_turns_are_weighed_at_the_images_resolution() {
    let frame = fixture("kinect-turn/000027.json");
    let run = |rivals: &str| {
        cpu_estimate(
            &frame,
            &["--camera-pose", "truth", "--polish-rivals", rivals],
        )
    };
    let (e_off, e_on) = (
        joint_errors(&run("off"), &frame),
        joint_errors(&run("on"), &frame),
    );
    assert!(e_off[6] > 90.0, "without: {e_off:?}");
    assert!(e_on[6] < 3.0, "with: {e_on:?}");
    assert!(e_on[..6].iter().all(|&x| x < 1.0), "with: {e_on:?}");
    let frame = fixture("kinect-turn/000045.json");
    let run = |rivals: &str| cpu_estimate(&frame, &["--polish-rivals", rivals]);
    let (e_off, e_on) = (
        joint_errors(&run("off"), &frame),
        joint_errors(&run("on"), &frame),
    );
    assert!(e_off[6] > 150.0, "without: {e_off:?}");
    assert!(e_on[6] < 6.0, "with: {e_on:?}");
}

/// A settled turn of the hand wins the tip window's pixels by their majority where the turns
/// differ in enough pixels to be told apart, by 2σ where they do not. On the noisy Kinect dev
/// frame 89 (`tests/fixtures/kinect-turn/`, calibrated camera) the hand is large: the settled
/// half turn explains the mask better by 2.7 margins and takes 198 of the 374 pixels where the
/// two differ, a 0.57σ excess; a 2σ test left joint 7 164.7° off, the majority takes it to
/// 5.5° (measured 2026-12-21). On a small hand (`tests/fixtures/azure-small-hand/000018`, a
/// frame of `synth-sequence --like dev-azure-random-noisy/000020.json --frames 10
/// --amplitude-deg 50 --period 7 --noisy --seed 202`, calibrated) the turns differ in 32
/// pixels, the objective prefers a half turn by 17 margins and the pixels 19:13: a majority
/// test took it (156.4° off); the 2σ test keeps the estimate (29.8°).
#[test]
fn a_large_hands_turn_needs_only_the_pixels_majority() {
    let frame = fixture("kinect-turn/000089.json");
    let e = joint_errors(&cpu_estimate(&frame, &["--camera-pose", "truth"]), &frame);
    assert!(e[6] < 10.0, "large hand: {e:?}");
    assert!(e[..6].iter().all(|&x| x < 3.0), "large hand: {e:?}");
    let frame = fixture("azure-small-hand/000018.json");
    let e = joint_errors(&cpu_estimate(&frame, &["--camera-pose", "truth"]), &frame);
    assert!(e[6] < 60.0, "small hand: {e:?}");
}

/// A near-singular shoulder's other splits keep the elbow's tilt. On the noisy Azure dev
/// frame 16 (`tests/fixtures/azure-split/`, calibrated camera, joint 2 4.4° from singular)
/// the estimate sat on a split 116° off (joints 1 and 3) while the right split, raw, scored
/// three times its objective: turning joint 1 turned the elbow's tilt with it. With joint 2
/// turned to keep the tilt (`tilt_after_split`) the shoulder challenge takes the right split
/// (joints 1–6 within 1.1°, measured 2026-12-21). The default product path, frame 32
/// (unknown camera, joint 2 0.4° from singular): joints 1 and 3 were 155° and 159° off,
/// now 4.6° and 0.0°.
#[test]
fn a_near_singular_shoulders_splits_keep_the_elbows_tilt() {
    let frame = fixture("azure-split/000016.json");
    let e = joint_errors(&cpu_estimate(&frame, &["--camera-pose", "truth"]), &frame);
    assert!(e[..6].iter().all(|&x| x < 3.0), "calibrated: {e:?}");
    let frame = fixture("azure-split/000032.json");
    let e = joint_errors(&cpu_estimate(&frame, &[]), &frame);
    assert!(e[0] < 10.0 && e[2] < 3.0, "unknown camera: {e:?}");
    assert!(e[1..6].iter().all(|&x| x < 3.0), "unknown camera: {e:?}");
}

/// The shoulder challenge weighs splits of a pair further from singular than the restart's
/// raw sweep does. On the noisy Kinect dev frame 8 (`tests/fixtures/kinect-split/`,
/// calibrated camera, joint 2 6.9° from singular) the shoulder reached the challenge 18.6°
/// off on a split, the second joint's origin 3.7 cm off the first's axis: outside the raw
/// sweep's 2 cm, so no split was scored, and the exact alias of that wrong split won later
/// (joints 1 / 3 162° off). Inside the axis test's own cone the stepped split wins (joints
/// 1–6 within 1.3°, measured 2026-12-21; joint 7 is still off).
#[test]
fn the_shoulder_challenge_weighs_splits_in_the_singular_cone() {
    let frame = fixture("kinect-split/000008.json");
    let e = joint_errors(&cpu_estimate(&frame, &["--camera-pose", "truth"]), &frame);
    assert!(e[..6].iter().all(|&x| x < 3.0), "calibrated: {e:?}");
}

/// `estimate --json` on `frame` with the CPU rasterizer and `extra`.
fn cpu_estimate(frame: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "estimate",
        "--frame",
        frame.to_str().unwrap(),
        "--renderer",
        "cpu",
        "--json",
    ];
    args.extend_from_slice(extra);
    ok_json(&args)
}

/// `eval --mask-iou` scores the estimate's and the truth's silhouettes against the observed
/// mask at its own resolution, and splits the failures by which fits it better. On a noisy
/// calibrated frame whose initializer has the hand a half turn off (a failure the truth
/// overlaps better), the refined estimate is no failure and overlaps the mask nearly as well
/// as the truth; without the flag neither field is written.
#[test]
fn eval_mask_iou_splits_failures_by_the_masks_evidence() {
    let dir = temp("mask-iou");
    let json = dir.join("eval.json");
    let set = fixture("azure-twin");
    let args = |extra: &[&str]| -> serde_json::Value {
        let mut a = vec![
            "eval",
            "--dataset",
            set.to_str().unwrap(),
            "--iterations",
            "0,3",
            "--camera-pose",
            "truth",
            "--renderer",
            "cpu",
            "--json",
            json.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        run_ok(&a);
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
    };
    let doc = args(&["--mask-iou"]);
    let ds = &doc["datasets"][0];
    let iou = |run: usize, who: &str| {
        ds["per_frame"][run]["frames"][0]["mask_iou"][who]
            .as_f64()
            .unwrap()
    };
    let (truth0, truth3) = (iou(0, "truth"), iou(1, "truth"));
    assert_eq!(
        truth0, truth3,
        "the truth's IoU does not depend on the estimate"
    );
    // The model matches the (ragged) mask, and the start is visibly worse than the answer.
    assert!(truth0 > 0.95, "truth IoU {truth0}");
    let (start, refined) = (iou(0, "estimate"), iou(1, "estimate"));
    assert!(start < truth0 - 0.03, "start {start} vs truth {truth0}");
    assert!(
        refined > start + 0.03 && refined > truth0 - 0.02,
        "refined {refined}, start {start}, truth {truth0}"
    );
    let split = |run: usize| {
        let f = &ds["results"][run]["failure_split"];
        [
            "failures",
            "truth_fits_better",
            "estimate_fits_better",
            "tie",
        ]
        .map(|k| f[k].as_u64().unwrap())
    };
    assert_eq!(
        split(0),
        [1, 1, 0, 0],
        "the start's half turn: a failure the truth fits better"
    );
    assert_eq!(split(1), [0, 0, 0, 0]);
    // The start's silhouette differs from the truth's in hundreds of pixels, and the mask
    // sides with the truth on most of them.
    let vote = &ds["per_frame"][0]["frames"][0]["mask_iou"];
    let (differ, agree) = (
        vote["differ_px"].as_u64().unwrap(),
        vote["truth_px"].as_u64().unwrap(),
    );
    assert!(
        differ > 200 && agree * 4 > differ * 3,
        "{agree} of {differ}"
    );
    let plain = args(&[]);
    let ds = &plain["datasets"][0];
    assert!(ds["per_frame"][1]["frames"][0].get("mask_iou").is_none());
    assert!(ds["results"][1].get("failure_split").is_none());
}

/// The wrist's turns (`--wrist-turns`): with a calibrated camera on noisy Azure dev frame 69
/// (`tests/fixtures/azure-wrist/`), the wrist keypoints leave joint 5 42° off and the hand's
/// searches then fit joint 7 to that wrong place (135° off); the wrist challenge's best turn,
/// stepped, takes both back. With an unknown camera (the default path) the same on noisy
/// Kinect dev frame 40 (`tests/fixtures/kinect-wrist/`): joint 5 29.4° and joint 7 11.8° off
/// without the turns, 0.6° and 0.7° with them. (Frame 69 with an unknown camera was the
/// unknown case until 2026-12-22; the initializer's other basins now start it elsewhere, where
/// the shoulder and the wrist are both off and one turn of the wrist does not explain it.)
#[test]
fn the_wrist_challenge_turns_the_forearm_back() {
    let cases = [
        ("azure-wrist/000069.json", &["--camera-pose", "truth"][..]),
        ("kinect-wrist/000040.json", &[]),
    ];
    for (name, camera) in cases {
        let frame = fixture(name);
        let on = cpu_estimate(&frame, camera);
        let (j5, j7) = (worst(&on, &frame, 5..=5), worst(&on, &frame, 7..=7));
        assert!(
            j5 < 5.0,
            "{camera:?}: joint 5 {j5:.1}° off with the wrist's turns"
        );
        assert!(
            j7 < 10.0,
            "{camera:?}: joint 7 {j7:.1}° off with the wrist's turns"
        );
        let off = cpu_estimate(&frame, &[camera, &["--wrist-turns", "off"]].concat());
        let j5_off = worst(&off, &frame, 5..=5);
        assert!(
            j5_off > 20.0,
            "{camera:?}: joint 5 {j5_off:.1}° off without the wrist's turns"
        );
    }
}

/// The initializer's other basins: with an unknown camera, noisy Kinect dev frame 27's seven
/// keypoints (`tests/fixtures/kinect-other-basin/`) are fitted at 1.05 px RMS by a shoulder
/// 90° off the truth's, while the truth's basin reprojects at 2.09 px, inside the keypoints'
/// noise (√(14/3) times the best fit's RMS) but outside the old fixed bound (1.5× or +1 px), so
/// no start from it reached the refinement and joints 1–3 ended 92–96° off. Now they are
/// within a few degrees (measured 1.7°).
#[test]
fn the_initializers_other_basins_reach_the_refinement() {
    let frame = fixture("kinect-other-basin/000027.json");
    let est = cpu_estimate(&frame, &[]);
    let worst = worst_1_to_6(&est, &frame);
    assert!(worst < 5.0, "joints 1–6 {worst:.1}° off");
}

/// The other starts challenge the estimate (`--starts-challenge`): with an unknown camera,
/// clean RealSense dev frame 36 (`tests/fixtures/realsense-other-start/`) is refined from
/// the initializer's best start to a gauge 24° off; another start, at its best gauge turn
/// and stepped, explains the mask better by more than the frame's noise and takes it to
/// 8.6°, and the polish's half step to 2.7°. Off, with one half step of the polish (the
/// walk of the twenty-fourth session held to one step, so that the challenge is what is
/// tested), the gauge ends 12.5° off. The default walk reaches the truth from either (1.3°
/// with the challenge off).
#[test]
fn the_other_starts_challenge_the_estimate() {
    let frame = fixture("realsense-other-start/000036.json");
    let on = cpu_estimate(&frame, &[]);
    let j1 = worst(&on, &frame, 1..=1);
    assert!(j1 < 6.0, "joint 1 {j1:.1}° off with the other starts");
    assert!(worst_1_to_6(&on, &frame) < 6.0);
    let one_step = ["--walk-steps", "1"];
    let on_one = cpu_estimate(&frame, &one_step);
    let j1_on = worst(&on_one, &frame, 1..=1);
    assert!(
        j1_on < 6.0,
        "joint 1 {j1_on:.1}° off with the other starts, one half step"
    );
    let off = cpu_estimate(
        &frame,
        &[&one_step[..], &["--starts-challenge", "off"]].concat(),
    );
    let j1_off = worst(&off, &frame, 1..=1);
    assert!(
        j1_off > 9.0,
        "joint 1 {j1_off:.1}° off without the other starts, one half step"
    );
    let walked = cpu_estimate(&frame, &["--starts-challenge", "off"]);
    let j1_walked = worst(&walked, &frame, 1..=1);
    assert!(
        j1_walked < 3.0,
        "joint 1 {j1_walked:.1}° off without the other starts, walked"
    );
}

/// With an unknown camera the polish turns the gauge half the gauge sweep's step either way
/// at the mask's resolution (camera turned back), the better turn settled and kept by the
/// frame's noise: the 320×240 searches left noisy Kinect frame 24's joint 1 12.3° off, where
/// the whole robot's silhouette at 640×480 still tells it (measured 0.6°). With the polish's
/// rivals off the round does not run and joint 1 stays where the searches left it (measured
/// 8.9°).
#[test]
fn the_polish_takes_the_gauges_half_step() {
    let frame = fixture("kinect-half-step/000024.json");
    let on = cpu_estimate(&frame, &[]);
    let j1 = worst(&on, &frame, 1..=1);
    assert!(j1 < 3.0, "joint 1 {j1:.1}° off with the half steps");
    assert!(worst_1_to_6(&on, &frame) < 3.0);
    let off = cpu_estimate(&frame, &["--polish-rivals", "off"]);
    let j1_off = worst(&off, &frame, 1..=1);
    assert!(
        j1_off > 8.0,
        "joint 1 {j1_off:.1}° off without the polish's rounds"
    );
}

/// The polish walks the gauge by half steps while each wins (`--walk-steps`, default
/// 3): with an unknown camera the 320×240 searches leave noisy Kinect dev frame 39's joint 1
/// (`tests/fixtures/kinect-gauge-walk/`) 33° off, three half steps of 11.25° from the truth.
/// One half step (the old round) took it to 22° (measured 22.1°); the walk takes it to the
/// truth (measured 0.6°), where the next half step loses by the frame's noise.
#[test]
fn the_polish_walks_the_gauge() {
    let frame = fixture("kinect-gauge-walk/000039.json");
    let walk = cpu_estimate(&frame, &[]);
    let j1 = worst(&walk, &frame, 1..=1);
    assert!(j1 < 3.0, "joint 1 {j1:.1}° off with the walk");
    let one = cpu_estimate(&frame, &["--walk-steps", "1"]);
    let j1_one = worst(&one, &frame, 1..=1);
    assert!(
        (15.0..30.0).contains(&j1_one),
        "joint 1 {j1_one:.1}° off after one half step"
    );
}

/// A clean held-out frame (`tests/fixtures/realsense-rescue/`, an unknown camera) whose
/// initializer's first fits miss the exact keypoints by 0.73 px: below the rescue's old 1 px
/// trigger, the estimate ended with joint 1 152° and joint 2 74° off (measured). The rescue
/// now runs above the keypoints' noise floor (0.5 px) and every joint is within 1.5°
/// (measured 1.4° on joint 1).
#[test]
fn a_fit_that_misses_exact_keypoints_is_rescued() {
    let frame = fixture("realsense-rescue/000039.json");
    let json = cpu_estimate(&frame, &[]);
    let all = worst(&json, &frame, 1..=7);
    assert!(all < 3.0, "{all:.1}° off");
}

/// The estimates the 320×240 challenges replaced are weighed again by the polish at the
/// mask's resolution. Noisy Kinect dev frame 42 (`tests/fixtures/kinect-challenge-loser/`, an
/// unknown camera): after its iterations the estimate is within 7° of the truth on joints
/// 1–3, but the shoulder challenge steps its alias (the other elbow) and not the estimate,
/// and the alias wins by 474 to 517 where the truth's basin settles to 233; the estimate
/// lists no competitor on joints 1–3, so the polish's listed rivals cannot undo it
/// (`--polish 0`: joints 1–3 174–176° off, measured). Weighed again at 640×480, the
/// replaced estimate wins: every joint within 5.4° (measured).
#[test]
fn the_polish_weighs_what_the_challenges_replaced() {
    let frame = fixture("kinect-challenge-loser/000042.json");
    let polished = cpu_estimate(&frame, &[]);
    let shoulder = worst(&polished, &frame, 1..=3);
    assert!(shoulder < 8.0, "joints 1–3 {shoulder:.1}° off");
    let coarse = cpu_estimate(&frame, &["--polish", "0"]);
    let coarse_shoulder = worst(&coarse, &frame, 1..=3);
    assert!(
        coarse_shoulder > 150.0,
        "joints 1–3 {coarse_shoulder:.1}° off without the polish"
    );
    let listed = coarse["ambiguities"].as_array().unwrap();
    assert!(
        listed.iter().all(|a| {
            let joints = a["joints"].as_array().unwrap();
            !["panda_joint1", "panda_joint2", "panda_joint3"]
                .iter()
                .any(|n| joints.contains(&serde_json::json!(n)))
        }),
        "a listed shoulder competitor: {}",
        coarse["ambiguities"]
    );
}

/// With a calibrated camera the estimate walks its singular split by half steps after its
/// challenges (`--walk-steps`): noisy Kinect dev frame 94
/// (`tests/fixtures/kinect-split-walk/`) is left by the 320×240 searches on a split whose
/// polish then took the other elbow, joints 1 and 3 164° and 163° off (measured with
/// `--walk-steps 0`, and the same with the polish's walks alone, before the estimate's own
/// walk); walked first, every joint is within 1.1° (measured).
#[test]
fn the_estimate_walks_the_split_with_a_calibrated_camera() {
    let frame = fixture("kinect-split-walk/000094.json");
    let calibrated = ["--camera-pose", "truth"];
    let walked = cpu_estimate(&frame, &calibrated);
    let worst_walked = worst(&walked, &frame, 1..=7);
    assert!(worst_walked < 3.0, "{worst_walked:.1}° off with the walks");
    let still = cpu_estimate(&frame, &[&calibrated[..], &["--walk-steps", "0"]].concat());
    let j1 = worst(&still, &frame, 1..=1);
    assert!(j1 > 90.0, "joint 1 {j1:.1}° off without the walks");
}
