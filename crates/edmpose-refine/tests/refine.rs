//! Refinement on fixture frames from perturbed ground truth.

use std::path::{Path, PathBuf};

use edmpose_dataset::{read_camera_settings, read_frame};
use edmpose_geometry::pose::twist_exp;
use edmpose_geometry::{Observability, PinholeIntrinsics};
use edmpose_refine::{RefineConfig, RefineEvidence, Refiner, Solver};
use edmpose_render::{simplify_meshes, Hypothesis, RenderBackend};
use edmpose_robot::{angle_difference, load_visual_meshes, KeypointMap, RobotModel};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector6};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

struct Setup {
    model: RobotModel,
    refiner: Refiner,
    intr: PinholeIntrinsics,
}

fn setup() -> Setup {
    setup_with(RefineConfig::default())
}

fn setup_with(config: RefineConfig) -> Setup {
    let urdf = root().join("assets/panda/panda.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    let model = RobotModel::from_urdf_file(&urdf, &map.chain_spec()).unwrap();
    let links = map.link_indices(&model).unwrap();
    let meshes = simplify_meshes(&load_visual_meshes(&model).unwrap(), 0.15);
    let mut observed = vec![true; 7];
    observed[6] = false;
    let mut gauge = vec![false; 7];
    gauge[0] = true;
    let mut observed_unknown = observed.clone();
    observed_unknown[0] = false;
    let observability = Observability {
        observed_known: observed,
        observed_unknown,
        gauge,
        aliases: vec![0],
    };
    let refiner = Refiner::new(
        RenderBackend::open(config.renderer).unwrap(),
        &model,
        &meshes,
        links,
        &observability,
        config,
    )
    .unwrap();
    let c = read_camera_settings(&root().join("tests/fixtures/realsense/_camera_settings.json"))
        .unwrap();
    let intr = PinholeIntrinsics {
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        width: c.width,
        height: c.height,
    };
    Setup {
        model,
        refiner,
        intr,
    }
}

/// The fixture's mask (pybullet draws it with the same exact pinhole as the keypoints).
fn mask(path: &Path) -> Vec<bool> {
    let img = image::open(path).unwrap().to_luma8();
    img.pixels().map(|p| p.0[0] > 127).collect()
}

/// A realsense fixture frame with its mask and keypoint pixels.
fn fixture_frame(name: &str) -> (edmpose_dataset::Frame, Vec<bool>, Vec<Option<Vector2<f64>>>) {
    let frame = read_frame(&root().join(format!("tests/fixtures/realsense/{name}.json"))).unwrap();
    let m = mask(&frame.mask_path());
    let px = pixels(&frame);
    (frame, m, px)
}

fn truth(frame: &edmpose_dataset::Frame, model: &RobotModel) -> (Vec<f64>, Isometry3<f64>) {
    let q = model
        .joints()
        .iter()
        .map(|j| frame.joint(&j.name).unwrap())
        .collect();
    let m = frame.camera_from_base.unwrap();
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
    (
        q,
        Isometry3::from_parts(
            Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r)),
        ),
    )
}

fn perturbed(q: &[f64]) -> Vec<f64> {
    // ±10° per joint, alternating signs.
    q.iter()
        .enumerate()
        .map(|(i, v)| v + 10f64.to_radians() * if i % 2 == 0 { 1.0 } else { -1.0 })
        .collect()
}

fn errors_deg(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter()
        .zip(b)
        .map(|(x, y)| angle_difference(*x, *y).abs().to_degrees())
        .collect()
}

fn pixels(frame: &edmpose_dataset::Frame) -> Vec<Option<Vector2<f64>>> {
    frame
        .keypoints
        .iter()
        .map(|k| k.pixel.map(|p| Vector2::new(p[0], p[1])))
        .collect()
}

#[test]
fn converges_from_perturbed_truth() {
    let mut s = setup();
    for name in ["000000", "000042"] {
        let frame =
            read_frame(&root().join(format!("tests/fixtures/realsense/{name}.json"))).unwrap();
        let (q, pose) = truth(&frame, &s.model);
        let m = mask(&frame.mask_path());
        let px = pixels(&frame);
        let obs = RefineEvidence {
            mask: Some(&m),
            pixels: &px,
            intrinsics: &s.intr,
            camera_known: true,
        };
        let report = s.refiner.refine(&obs, &perturbed(&q), &pose, 5).unwrap();
        let errs = errors_deg(&report.joints, &q);
        eprintln!(
            "{name}: errors {errs:.2?} objective {:.1?} IoU {:.3} → {:.3}",
            report.objective, report.iou_initial, report.iou_final
        );
        assert_eq!(report.objective.len(), 6, "initial + one per iteration");
        // From 10–15° off, five iterations take the objective down two orders of magnitude
        // (measured 19100 → 29 and 11047 → 89).
        let (first, last) = (report.objective[0], report.objective[5]);
        assert!(last < 0.02 * first, "{:?}", report.objective);
        assert!(report.iou_final > report.iou_initial);
        if name == "000000" {
            // Joints 1–6 to under a degree; joint 7 (the hand's near half-turn symmetry) within 5°.
            assert!(errs[..6].iter().all(|e| *e < 1.0), "{errs:?}");
            assert!(errs[6] < 5.0, "{errs:?}");
        }
    }
}

#[test]
fn unknown_camera_moves_the_pose_too() {
    let mut s = setup();
    let frame = read_frame(&root().join("tests/fixtures/realsense/000000.json")).unwrap();
    let (q, pose) = truth(&frame, &s.model);
    let m = mask(&frame.mask_path());
    let px = pixels(&frame);
    let pose0 = twist_exp(&Vector6::new(0.03, -0.03, 0.02, 0.02, -0.02, 0.03)) * pose;
    let obs = RefineEvidence {
        mask: Some(&m),
        pixels: &px,
        intrinsics: &s.intr,
        camera_known: false,
    };
    let report = s.refiner.refine(&obs, &perturbed(&q), &pose0, 5).unwrap();
    let errs = errors_deg(&report.joints, &q);
    let dt = (report.camera_from_base.translation.vector - pose.translation.vector).norm();
    eprintln!("unknown camera: errors {errs:.2?}, translation error {dt:.4} m");
    // Joint 1 trades against the camera's yaw about the base axis; only the base's silhouette
    // separates them, so it converges more slowly (measured 4.3° here).
    assert!(errs[..6].iter().all(|e| *e < 5.0), "{errs:?}");
    assert!(dt < 0.03, "translation off by {dt} m");
}

#[test]
fn an_occluder_cut_from_the_mask_degrades_gracefully() {
    let mut s = setup();
    let frame = read_frame(&root().join("tests/fixtures/realsense/000000.json")).unwrap();
    let (q, pose) = truth(&frame, &s.model);
    let mut m = mask(&frame.mask_path());
    // A 60×60 box over the upper arm (around the link-3 keypoint).
    let kp = frame.keypoint("panda_link3").unwrap().pixel.unwrap();
    let w = s.intr.width as i64;
    for y in (kp[1] as i64 - 30)..(kp[1] as i64 + 30) {
        for x in (kp[0] as i64 - 30)..(kp[0] as i64 + 30) {
            if x >= 0 && y >= 0 && x < w && y < s.intr.height as i64 {
                m[(y * w + x) as usize] = false;
            }
        }
    }
    let px = pixels(&frame);
    let obs = RefineEvidence {
        mask: Some(&m),
        pixels: &px,
        intrinsics: &s.intr,
        camera_known: true,
    };
    let report = s.refiner.refine(&obs, &perturbed(&q), &pose, 5).unwrap();
    let errs = errors_deg(&report.joints, &q);
    eprintln!("occluded: errors {errs:.2?}");
    assert!(errs[..6].iter().all(|e| *e < 3.0), "{errs:?}");
}

#[test]
fn bad_masks_and_no_mask() {
    let mut s = setup();
    let frame = read_frame(&root().join("tests/fixtures/realsense/000000.json")).unwrap();
    let (q, pose) = truth(&frame, &s.model);
    let px = pixels(&frame);
    let n = (s.intr.width * s.intr.height) as usize;
    for (m, want) in [
        (vec![false; n], "empty"),
        (vec![true; n], "all robot"),
        (vec![false; 10], "pixels"),
    ] {
        let obs = RefineEvidence {
            mask: Some(&m),
            pixels: &px,
            intrinsics: &s.intr,
            camera_known: true,
        };
        let err = s.refiner.refine(&obs, &q, &pose, 1).unwrap_err();
        assert!(err.to_string().contains(want), "{err}");
    }
    // No mask: keypoints alone, and the report says so.
    let obs = RefineEvidence {
        mask: None,
        pixels: &px,
        intrinsics: &s.intr,
        camera_known: true,
    };
    let report = s.refiner.refine(&obs, &perturbed(&q), &pose, 3).unwrap();
    assert!(!report.used_mask);
    assert_eq!(report.objective.len(), 4);
}

/// The analytic silhouette + keypoint gradient against central differences of the objective
/// (each probe rendered): the hand-derived Jacobian chain (distance-transform gradient ×
/// projection × kinematic point Jacobian, and the camera twist) points the same way, and
/// is as long: the region term's pixel count is in the objective the differences see, and
/// Gauss–Newton has it as the area between the outlines (measured ratio 0.98 on this frame;
/// 0.62 without the region term's part, which this bound rejects).
#[test]
fn analytic_gradient_matches_finite_differences() {
    let mut s = setup();
    let frame = read_frame(&root().join("tests/fixtures/realsense/000000.json")).unwrap();
    let (q, pose) = truth(&frame, &s.model);
    let m = mask(&frame.mask_path());
    let px = pixels(&frame);
    // Off the optimum by a few degrees and centimetres, inside the capture range.
    let q0: Vec<f64> = q
        .iter()
        .enumerate()
        .map(|(i, v)| v + 3f64.to_radians() * if i % 2 == 0 { 1.0 } else { -1.0 })
        .collect();
    let pose0 = twist_exp(&Vector6::new(0.02, -0.01, 0.015, 0.01, 0.02, -0.01)) * pose;
    for camera_known in [true, false] {
        let obs = RefineEvidence {
            mask: Some(&m),
            pixels: &px,
            intrinsics: &s.intr,
            camera_known,
        };
        let gn = s
            .refiner
            .objective_gradient(&obs, &q0, &pose0, Solver::GaussNewton)
            .unwrap();
        let fd = s
            .refiner
            .objective_gradient(&obs, &q0, &pose0, Solver::FiniteDifference)
            .unwrap();
        assert_eq!(gn.len(), if camera_known { 7 } else { 13 });
        let dot: f64 = gn.iter().zip(&fd).map(|(a, b)| a * b).sum();
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let cosine = dot / (norm(&gn) * norm(&fd));
        eprintln!("camera known {camera_known}: cosine {cosine:.3}\n gn {gn:.1?}\n fd {fd:.1?}");
        assert!(
            cosine > 0.9,
            "analytic and finite-difference gradients disagree: {cosine}"
        );
        let ratio = norm(&gn) / norm(&fd);
        assert!(
            (0.8..1.25).contains(&ratio),
            "magnitudes differ: ratio {ratio}"
        );
    }
}

/// The objective's minimum is at the truth: on each clean fixture (the independent renderer's
/// mask, exact keypoints, the frame's finger opening given), the ground truth scores lower
/// than every ±0.5° single-joint perturbation and than the truth against the mask moved by
/// one image pixel in any direction. A distance field without a zero level at the boundary
/// (a boundary pixel reading ±1) fails this (measured: a joint-7 or joint-5 turn of 0.5°
/// scored at or below the truth on every fixture).
#[test]
fn objective_is_lowest_at_the_truth() {
    for name in ["000000", "000007", "000042"] {
        let (frame, m, px) = fixture_frame(name);
        let fingers = frame.joint("panda_finger_joint1").unwrap();
        let mut s = setup_with(RefineConfig {
            known_held: vec![("panda_finger_joint1".into(), fingers)],
            // The image's own resolution: at the default 320×240 a 0.5° turn of the wrist
            // (joints 6, 7) moves less than the render's quantization (measured: ties and
            // inversions of ~1 %), which says nothing about the field.
            width: 640,
            height: 480,
            ..Default::default()
        });
        let (q, pose) = truth(&frame, &s.model);
        let obs = RefineEvidence {
            mask: Some(&m),
            pixels: &px,
            intrinsics: &s.intr,
            camera_known: true,
        };
        let mut states = vec![q.clone()];
        for i in 0..q.len() {
            for d in [-0.5f64, 0.5] {
                let mut p = q.clone();
                p[i] += d.to_radians();
                states.push(p);
            }
        }
        let mut f = Vec::new();
        s.refiner
            .score_starts(
                &obs,
                states.len(),
                |k| Hypothesis::new(&states[k], pose),
                &mut f,
            )
            .unwrap();
        for (k, v) in f.iter().enumerate().skip(1) {
            let (joint, d) = ((k - 1) / 2, if k % 2 == 1 { -0.5 } else { 0.5 });
            assert!(
                f[0] < *v,
                "{name}: truth {:.3} vs joint {} {d:+}°: {v:.3}",
                f[0],
                joint + 1
            );
        }
        let (w, h) = (s.intr.width as i64, s.intr.height as i64);
        for (dx, dy) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
            let moved: Vec<bool> = (0..w * h)
                .map(|i| {
                    let (x, y) = (i % w - dx, i / w - dy);
                    x >= 0 && y >= 0 && x < w && y < h && m[(y * w + x) as usize]
                })
                .collect();
            let shifted = RefineEvidence {
                mask: Some(&moved),
                ..obs
            };
            let mut g = Vec::new();
            s.refiner
                .score_starts(&shifted, 1, |_| Hypothesis::new(&q, pose), &mut g)
                .unwrap();
            assert!(
                f[0] < g[0],
                "{name}: truth {:.3} vs mask moved ({dx}, {dy}): {:.3}",
                f[0],
                g[0]
            );
        }
    }
}

/// Every candidate of every search is a configuration the robot can take (the refiner
/// reports one outside the URDF limits as an error instead of scoring it), and so is the
/// result: from starts at the Panda's joint 1 = 0 and joint 3 = 0, whose shoulder alias
/// (q1 + π, −q2, q3 + π) lies outside joint 1's ±166°, with the camera unknown (gauge sweep,
/// singular split, aliases, tip and held searches all run) and known.
#[test]
fn every_candidate_and_result_is_inside_the_limits() {
    let mut s = setup();
    for name in ["000000", "000007", "000042"] {
        let (frame, m, px) = fixture_frame(name);
        let (mut q, pose) = truth(&frame, &s.model);
        q[0] = 0.0;
        q[2] = 0.0;
        for camera_known in [false, true] {
            let obs = RefineEvidence {
                mask: Some(&m),
                pixels: &px,
                intrinsics: &s.intr,
                camera_known,
            };
            let report = s
                .refiner
                .refine(&obs, &q, &pose, 3)
                .unwrap_or_else(|e| panic!("{name}, camera known {camera_known}: {e}"));
            for (v, j) in report.joints.iter().zip(s.model.joints()) {
                assert!(j.limits.contains(*v), "{name}: {} = {v}", j.name);
            }
            for (v, h) in report.held.iter().zip(s.model.held_joints()) {
                assert!(h.limits.contains(*v), "{name}: {} = {v}", h.name);
            }
        }
    }
}

/// The held joints' Gauss–Newton column: local refinement (no searches) from the truth with
/// the finger opening 6 mm off moves it back toward the truth, on a clean fixture whose hand
/// faces the camera; with the opening known it stays where it is given.
#[test]
fn gauss_newton_moves_the_finger_opening() {
    let mut s = setup();
    let (frame, m, px) = fixture_frame("000000");
    let truth_opening = frame.joint("panda_finger_joint1").unwrap();
    let (q, pose) = truth(&frame, &s.model);
    let obs = RefineEvidence {
        mask: Some(&m),
        pixels: &px,
        intrinsics: &s.intr,
        camera_known: true,
    };
    let start = truth_opening + 0.006;
    let report = s
        .refiner
        .refine_local(&obs, &q, &pose, &[start], 3)
        .unwrap();
    let err = (report.held[0] - truth_opening).abs();
    eprintln!(
        "opening {:.4} (truth {truth_opening:.4}, start {start:.4})",
        report.held[0]
    );
    assert!(
        err < 0.5 * 0.006,
        "opening {} vs {truth_opening}",
        report.held[0]
    );
    let mut known = setup_with(RefineConfig {
        known_held: vec![("panda_finger_joint1".into(), start)],
        ..Default::default()
    });
    let report = known.refiner.refine_local(&obs, &q, &pose, &[], 3).unwrap();
    assert_eq!(report.held, vec![start]);
}

/// `mask` grown (`grow`) or shrunk by `px` pixels all round (4-neighbour steps: a diamond).
fn morph(mask: &[bool], w: usize, h: usize, px: usize, grow: bool) -> Vec<bool> {
    let mut m = mask.to_vec();
    for _ in 0..px {
        let prev = m.clone();
        for y in 0..h {
            for x in 0..w {
                let n = [
                    (x > 0).then(|| prev[y * w + x - 1]),
                    (x + 1 < w).then(|| prev[y * w + x + 1]),
                    (y > 0).then(|| prev[(y - 1) * w + x]),
                    (y + 1 < h).then(|| prev[(y + 1) * w + x]),
                ];
                let i = y * w + x;
                m[i] = if grow {
                    prev[i] || n.contains(&Some(true))
                } else {
                    prev[i] && n.iter().all(|v| *v != Some(false))
                };
            }
        }
    }
    m
}

/// A mask drawn two image pixels too wide or too thin all round (as a segmentation network
/// draws it) reads as a boundary offset of about one refinement pixel (320×240 of 640×480)
/// with the right sign, and the clean mask as none (measured: −0.93 … −1.0, +1.0, 0). From the
/// truth, known camera, the offset keeps joints 1–6 nearer the truth on the grown mask than
/// reading it as it is (`boundary_offset: false`): measured 0.02–0.06° against 0.05–0.86°
/// per frame (mean over joints 1–6), 0.11 against 1.48 summed; the test asks for a third.
#[test]
fn a_mask_drawn_too_wide_or_thin_reads_as_a_boundary_offset() {
    let mut on = setup();
    let mut off = setup_with(RefineConfig {
        boundary_offset: false,
        ..RefineConfig::default()
    });
    let (w, h) = (on.intr.width as usize, on.intr.height as usize);
    let (mut err_on, mut err_off) = (0.0, 0.0);
    for name in ["000000", "000007", "000042"] {
        let (frame, clean, px) = fixture_frame(name);
        let (q, pose) = truth(&frame, &on.model);
        for (what, mask, expect) in [
            ("clean", clean.clone(), 0.0),
            ("grown", morph(&clean, w, h, 2, true), -1.0),
            ("shrunk", morph(&clean, w, h, 2, false), 1.0),
        ] {
            let obs = RefineEvidence {
                mask: Some(&mask),
                pixels: &px,
                intrinsics: &on.intr,
                camera_known: true,
            };
            let report = on.refiner.refine(&obs, &q, &pose, 3).unwrap();
            let offset = report.confidence.noise.boundary_offset_px;
            eprintln!("{name} {what}: offset {offset:.3}");
            if expect == 0.0 {
                assert_eq!(offset, 0.0, "{name} {what}");
            } else {
                assert!(
                    (offset - expect).abs() < 0.35,
                    "{name} {what}: offset {offset}"
                );
            }
            if what == "grown" {
                let plain = off.refiner.refine(&obs, &q, &pose, 3).unwrap();
                assert_eq!(plain.confidence.noise.boundary_offset_px, 0.0);
                let mean6 = |r: &edmpose_refine::RefineReport| {
                    errors_deg(&r.joints, &q)[..6].iter().sum::<f64>() / 6.0
                };
                err_on += mean6(&report);
                err_off += mean6(&plain);
                eprintln!(
                    "{name} grown: joints 1–6 {:.3}° with, {:.3}° without",
                    mean6(&report),
                    mean6(&plain)
                );
            }
        }
    }
    assert!(
        err_on < err_off / 3.0,
        "with the offset {err_on:.3}, without {err_off:.3}"
    );
}

/// With an unknown camera, a start's score does not depend on its gauge: the truth, and the
/// truth with joint 1 turned by five sixteenths of a turn and the camera turned back (the
/// same keypoints, the base seen from elsewhere), score alike, because each is scored at its
/// best turn of the gauge. Read at its own gauge the turned start's objective is far worse
/// (measured 23× the truth's), which is what made a wrong start win before.
#[test]
fn unknown_camera_starts_are_scored_at_their_best_gauge() {
    let mut s = setup();
    let (frame, m, px) = fixture_frame("000000");
    let (q, pose) = truth(&frame, &s.model);
    let mut data = edmpose_robot::KinematicsData::new(&s.model);
    edmpose_robot::forward_kinematics(&s.model, &mut data, &q).unwrap();
    // Five sixteenths of a turn, whichever way stays inside joint 1's range.
    let limits = s.model.joints()[0].limits;
    let delta = 5.0 * std::f64::consts::TAU / 16.0;
    let mut turned_q = q.clone();
    turned_q[0] = [q[0] + delta, q[0] - delta]
        .into_iter()
        .map(|v| edmpose_geometry::wrap_into_limits(v, &limits))
        .find(|v| *v >= limits.lower_rad && *v <= limits.upper_rad)
        .unwrap();
    let applied = turned_q[0] - q[0];
    let axis = data.base_from_joint[0];
    let counter = (axis * edmpose_geometry::point_set::rz(applied) * axis.inverse()).inverse();
    let turned_pose = pose * counter;
    let intr = s.intr;
    let obs = RefineEvidence {
        mask: Some(&m),
        pixels: &px,
        intrinsics: &intr,
        camera_known: false,
    };
    let starts = [(q.as_slice(), pose), (turned_q.as_slice(), turned_pose)];
    let mut scores = Vec::new();
    s.refiner
        .score_starts(
            &obs,
            2,
            |k| Hypothesis::new(starts[k].0, starts[k].1),
            &mut scores,
        )
        .unwrap();
    let at_own = |s: &mut Setup, k: usize| {
        let (jq, jp) = starts[k];
        s.refiner.refine(&obs, jq, &jp, 0).unwrap().objective[0]
    };
    let (own_truth, own_turned) = (at_own(&mut s, 0), at_own(&mut s, 1));
    eprintln!("scores {scores:?}; at their own gauge {own_truth:.2} / {own_turned:.2}");
    assert!(own_turned > 1.5 * own_truth, "{own_turned} vs {own_truth}");
    assert!(
        (scores[1] - scores[0]).abs() <= 0.02 * scores[0],
        "{scores:?}"
    );
    assert!(
        scores[0] <= own_truth * (1.0 + 1e-9),
        "{scores:?} vs {own_truth}"
    );
}

/// Drop `fraction` of the mask's boundary pixels (robot pixels with a background
/// 4-neighbour), seeded: the noisy sets' ragged boundary.
fn ragged(m: &[bool], w: usize, fraction: f64, seed: u64) -> Vec<bool> {
    let mut state = seed.max(1);
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let h = m.len() / w;
    let mut out = m.to_vec();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let edge = m[i] && !(m[i - 1] && m[i + 1] && m[i - w] && m[i + w]);
            if edge && next() < fraction {
                out[i] = false;
            }
        }
    }
    out
}

/// The region term (the pixels where render and mask disagree) separates the hand's half-turn
/// twin from the truth by more than the contour term alone, on clean masks and on the same
/// masks with 30 % of their boundary pixels dropped (the noisy sets' raggedness): measured
/// 195 / 53 / 93 against 115 / 31 / 48 clean, 190 / 51 / 92 against 111 / 29 / 42 ragged
/// (objective units; fixtures 0, 7, 42). With the term off the margins are the contour's.
#[test]
fn the_region_term_widens_the_twins_margin() {
    for name in ["000000", "000007", "000042"] {
        let (frame, m, px) = fixture_frame(name);
        let mut margins = [[0.0f64; 2]; 2];
        for (wi, weight) in [0.0, 1.0].into_iter().enumerate() {
            let mut s = setup_with(RefineConfig {
                region_weight: weight,
                ..Default::default()
            });
            let (q, pose) = truth(&frame, &s.model);
            let mut twin = q.clone();
            twin[6] += if q[6] > 0.0 { -1.0 } else { 1.0 } * std::f64::consts::PI;
            let states = [q.clone(), twin];
            let masks = [m.clone(), ragged(&m, s.intr.width as usize, 0.3, 7)];
            for (mi, mm) in masks.iter().enumerate() {
                let obs = RefineEvidence {
                    mask: Some(mm),
                    pixels: &px,
                    intrinsics: &s.intr,
                    camera_known: true,
                };
                let mut f = Vec::new();
                s.refiner
                    .score_starts(&obs, 2, |k| Hypothesis::new(&states[k], pose), &mut f)
                    .unwrap();
                margins[wi][mi] = f[1] - f[0];
            }
        }
        for (mi, label) in ["clean", "ragged"].iter().enumerate() {
            let (off, on) = (margins[0][mi], margins[1][mi]);
            assert!(
                off > 0.0,
                "{name} {label}: the twin scores below the truth ({off})"
            );
            assert!(
                on > 1.5 * off,
                "{name} {label}: margin with the region term {on:.1}, without {off:.1}"
            );
        }
    }
}
