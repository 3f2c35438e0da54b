//! The library entry point: an `Estimator` built once and called per image, as a controller
//! would.

mod common;
use common::fixture;

use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::robot::angle_difference;
use edmpose::{default_robot_urdf, Estimator, EstimatorConfig, Observation, RefinedOn};

#[test]
fn an_estimator_is_built_once_and_reused_across_frames() {
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = 3;
    let mut est = Estimator::new(config).unwrap();
    let robot = est.robot().clone();
    let mut first = Vec::new();
    for name in ["000000", "000042", "000000"] {
        let frame =
            LoadedFrame::read(&robot, &fixture(&format!("realsense/{name}.json")), None).unwrap();
        let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).unwrap();
        let truth = frame.true_joints(&robot).unwrap();
        let obs = Observation {
            pixels: &frame.pixels,
            intrinsics: &frame.intrinsics,
            mask: Some(&mask),
            camera_from_base: Some(frame.true_camera_from_base(&robot).unwrap()),
        };
        let e = est.estimate(&obs).unwrap();
        assert_eq!(e.iterations, 3);
        assert_eq!(e.objective.len(), 4);
        assert_eq!(e.refined_on, RefinedOn::MaskAndKeypoints);
        // Observed means determined: σ within the threshold and no competitor.
        assert_eq!(e.joint_sigma.len(), 7);
        for i in 0..7 {
            let ambiguous = e.ambiguities.iter().any(|a| a.joints.contains(&i));
            let sure = e.joint_sigma[i].to_degrees() <= edmpose::OBSERVED_MAX_SIGMA_DEG;
            assert_eq!(e.observed[i], sure && !ambiguous, "joint {}", i + 1);
        }
        assert!(e.observed[1] && e.observed[3], "{:?}", e.joint_sigma);
        assert!(e.iou_final.unwrap() > 0.9);
        let worst = (0..6)
            .map(|i| angle_difference(e.joints[i], truth[i]).abs().to_degrees())
            .fold(0.0, f64::max);
        assert!(worst < 3.0, "{name}: worst of joints 1-6 {worst}°");
        if name == "000000" {
            first.push(e.joints.clone());
        }
    }
    // The reused buffers carry nothing over: frame 0 again gives the same answer, bit for bit.
    assert_eq!(first[0], first[1]);
}

/// The same frame twice in a row gives the same answer, bit for bit. The refiner keeps a
/// mask's distance field while the mask stays the same (scoring the starts, then refining);
/// until 2026-12-19 it also kept the boundary offset the last refinement had estimated, so a
/// frame estimated again scored its starts against a shifted boundary. On this noisy Kinect
/// frame (its mask about one refinement pixel too thin all round: the offset 0.99 px) the
/// second estimate then chose another start and ended with joint 1 0.2° off instead of 19°.
#[test]
fn the_same_frame_twice_gives_the_same_answer() {
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = 3;
    let mut est = Estimator::new(config).unwrap();
    let robot = est.robot().clone();
    let frame = LoadedFrame::read(&robot, &fixture("kinect-offset/000008.json"), None).unwrap();
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).unwrap();
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: Some(frame.true_camera_from_base(&robot).unwrap()),
    };
    let first = est.estimate(&obs).unwrap();
    assert!(
        first.noise.boundary_offset_px.abs() > 0.5,
        "the frame's offset: {}",
        first.noise.boundary_offset_px
    );
    let second = est.estimate(&obs).unwrap();
    assert_eq!(first.joints, second.joints);
    assert_eq!(first.objective, second.objective);
}

#[test]
fn without_iterations_no_renderer_is_needed_and_keypoint_observability_is_reported() {
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = 0;
    let mut est = Estimator::new(config).unwrap();
    assert!(
        est.adapter().is_none(),
        "no GPU opened for the initializer alone"
    );
    let robot = est.robot().clone();
    let frame = LoadedFrame::read(&robot, &fixture("realsense/000007.json"), None).unwrap();
    let e = est
        .estimate(&Observation {
            pixels: &frame.pixels,
            intrinsics: &frame.intrinsics,
            mask: None,
            camera_from_base: None,
        })
        .unwrap();
    assert_eq!(e.refined_on, RefinedOn::Nothing);
    assert!(e.objective.is_empty());
    // Unknown camera: joint 1 is a gauge, joint 7 unseen by the keypoints: what the
    // keypoints can observe at all; an estimate observes at most those (σ within the
    // threshold), and the unseen ones get their range's uniform σ.
    let observable = est.keypoint_observed(false);
    assert_eq!(observable, vec![false, true, true, true, true, true, false]);
    for (i, (o, able)) in e.observed.iter().zip(&observable).enumerate() {
        assert!(!o || *able, "joint {}", i + 1);
    }
    assert!(e.observed.iter().any(|&o| o), "{:?}", e.joint_sigma);
    let uniform = edmpose::refine::uniform_sigma(&robot.model.joints()[6].limits);
    assert!((e.joint_sigma[6] - uniform).abs() < 1e-12);
}

/// The truth-start diagnostic through the library: `estimate_into` refuses `InitMode::Truth`
/// (it has no start to take), `estimate_from_at` refuses a start of the wrong length or with
/// a NaN, and from the truth with an unknown camera the camera is still estimated (it moves
/// off the given pose) while the answer stays near the truth.
#[test]
fn a_given_start_is_checked_and_refined_from() {
    use edmpose::{GivenStart, InitMode};
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = 1;
    config.init = InitMode::Truth;
    config.refine.renderer = edmpose::render::BackendKind::Cpu;
    let mut est = Estimator::new(config).unwrap();
    let robot = est.robot().clone();
    let frame = LoadedFrame::read(&robot, &fixture("realsense/000000.json"), None).unwrap();
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).unwrap();
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: None,
    };
    let err = est.estimate(&obs).unwrap_err();
    assert!(err.to_string().contains("estimate_from_at"), "{err}");
    let truth = frame.true_joints(&robot).unwrap();
    let pose = frame.true_camera_from_base(&robot).unwrap();
    let held = frame.true_held(&robot);
    for bad in [&truth[..6], &[f64::NAN; 7][..]] {
        let given = GivenStart {
            joints: bad,
            camera_from_base: Some(pose),
            held: &held,
        };
        let err = est.estimate_from_at(&obs, &given, &[1]).unwrap_err();
        assert!(err.to_string().contains("the given start"), "{err}");
    }
    let given = GivenStart {
        joints: &truth,
        camera_from_base: Some(pose),
        held: &held,
    };
    let [at0, at1] = &est.estimate_from_at(&obs, &given, &[0, 1]).unwrap()[..] else {
        panic!("two estimates")
    };
    assert_eq!(at0.joints, truth);
    assert_eq!(at0.camera_from_base, pose);
    assert_eq!(at0.held, held);
    // The camera is free: estimated, with its σ (from the truth the one iteration's step may
    // be declined; the hand's searches still lower the objective).
    let (r, t) = at1.camera_sigma.expect("the camera is estimated");
    assert!(r > 0.0 && t > 0.0);
    assert!(at1.objective[1] <= at1.objective[0]);
    let worst = (0..6)
        .map(|i| angle_difference(at1.joints[i], truth[i]).abs().to_degrees())
        .fold(0.0, f64::max);
    assert!(worst < 1.0, "worst of joints 1-6 {worst}°");
}

/// `config_mut()` after the refiner exists: a changed refinement setting is applied at the
/// next call (here the render resolution: each full render then covers the new size), and a
/// change of what the estimator was loaded from is refused, naming the field.
#[test]
fn config_changes_are_applied_or_refused() {
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = 1;
    config.refine.renderer = edmpose::render::BackendKind::Cpu;
    let mut est = Estimator::new(config).unwrap();
    let robot = est.robot().clone();
    let frame = LoadedFrame::read(&robot, &fixture("realsense/000000.json"), None).unwrap();
    let mask = read_mask(&frame.frame.mask_path(), &frame.intrinsics).unwrap();
    let obs = Observation {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        mask: Some(&mask),
        camera_from_base: Some(frame.true_camera_from_base(&robot).unwrap()),
    };
    let at_default = est.estimate(&obs).unwrap();
    est.config_mut().refine.width = 160;
    est.config_mut().refine.height = 120;
    let at_half = est.estimate(&obs).unwrap();
    assert!(at_default.renders.full > 0 && at_half.renders.full > 0);
    // Pixels a render could touch shrink with the resolution (partial renders and the
    // native-resolution window are the same size both times, so compare the whole).
    assert!(
        at_half.renders.pixels < at_default.renders.pixels,
        "{:?} vs {:?}",
        at_half.renders,
        at_default.renders
    );
    assert_ne!(
        at_half.joints, at_default.joints,
        "the new resolution was used"
    );
    // Back to the default: the same answer as the first call, bit for bit.
    est.config_mut().refine.width = 320;
    est.config_mut().refine.height = 240;
    assert_eq!(est.estimate(&obs).unwrap().joints, at_default.joints);
    est.config_mut().keypoint_fit = false;
    let err = est.estimate(&obs).unwrap_err();
    assert!(err.to_string().contains("keypoint_fit"), "{err}");
    assert_eq!(err.class(), edmpose::ErrorClass::Input);
}

#[test]
fn the_depth_reflection_places_the_mirrored_arm_where_the_reflected_one_is() {
    // The initializer's start for a fit seen from below the base: the arm reflected through
    // the plane across the line of sight (through the keypoints' centroid), as the mirror
    // configuration posed by a proper motion. Where the Panda's mirror is exact (this q:
    // `(-q1, q2, -q3, q4, -q5, q6, q7)`), every link origin lands on its reflection.
    let robot = edmpose::Robot::load(&default_robot_urdf(), None).unwrap();
    let mut init = robot
        .initializer(None, edmpose::regress::InitializerConfig::default())
        .unwrap();
    let q = [0.3, -0.5, 0.7, -2.0, 0.4, 1.9, 0.2];
    // A camera 1.7 m from the arm, looking down at it from 1.3 m above the base's mounting
    // plane: its reflection (0.26 m below) is what a keypoint fit can confuse it with.
    let eye = nalgebra::Point3::new(1.4, 0.3, 1.3);
    let base_from_camera = nalgebra::Isometry3::face_towards(
        &eye,
        &nalgebra::Point3::new(0.0, 0.0, 0.4),
        &nalgebra::Vector3::z(),
    );
    // `face_towards` looks along +z: the pinhole's convention.
    let camera = base_from_camera.inverse();
    assert!(edmpose::regress::camera_above_base(&camera));
    let (mirrored, reflected) = init.depth_reflection(&q, &camera).unwrap();
    assert!(!edmpose::regress::camera_above_base(&reflected));
    let model = &robot.model;
    let mut data = edmpose::robot::KinematicsData::new(model);
    let links = &robot.keypoint_links;
    edmpose::robot::forward_kinematics(model, &mut data, &q).unwrap();
    let original: Vec<_> = links
        .iter()
        .map(|&l| camera * data.link_origin(l))
        .collect();
    let centroid = original
        .iter()
        .map(|p| p.coords)
        .sum::<nalgebra::Vector3<f64>>()
        / original.len() as f64;
    let v = centroid.normalize();
    edmpose::robot::forward_kinematics(model, &mut data, &mirrored).unwrap();
    for (k, &l) in links.iter().enumerate() {
        let p = original[k];
        let expect = p - 2.0 * v.dot(&(p.coords - centroid)) * v;
        let got = reflected * data.link_origin(l);
        assert!(
            (got - expect).norm() < 1e-6,
            "keypoint {k}: {got} vs {expect}"
        );
    }
    // Deterministic, and the joints are the mirror's.
    assert_eq!(init.mirror(&q), mirrored);
}

#[test]
fn the_rescue_starts_find_the_exact_fit_from_the_best_fits_camera() {
    // A clean frame whose first fits and basin hops all miss the keypoints with an unknown
    // camera (the best is the arm's depth reflection's basin): the rescue's spread-out starts,
    // each begun at the best fit's camera (no PnP of their random arms), reach the exact fit.
    let robot = edmpose::Robot::load(&default_robot_urdf(), None).unwrap();
    let frame =
        LoadedFrame::read(&robot, &fixture("realsense-reflection/000001.json"), None).unwrap();
    let input = edmpose::regress::KeypointInput {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        camera_from_base: None,
    };
    let config = edmpose::regress::InitializerConfig::default();
    let without = robot
        .initializer(
            None,
            edmpose::regress::InitializerConfig {
                rescue_starts: 0,
                ..config.clone()
            },
        )
        .unwrap()
        .estimate(&input)
        .unwrap();
    assert!(
        without.reprojection_rms_px > config.rescue_rms_px,
        "without the rescue the fit should miss: {} px",
        without.reprojection_rms_px
    );
    let with = robot
        .initializer(None, config.clone())
        .unwrap()
        .estimate(&input)
        .unwrap();
    assert!(
        with.reprojection_rms_px < 0.01,
        "the rescue should find the exact fit: {} px",
        with.reprojection_rms_px
    );
    // Every rescue start is fitted (none is dropped for want of a pose).
    assert_eq!(with.hypotheses, without.hypotheses + config.rescue_starts);
}

/// The rescue runs above the keypoints' noise floor (0.5 px), not only above 1 px: a clean
/// frame of a held-out set (`tests/fixtures/realsense-rescue/`, exact keypoints, an unknown
/// camera) whose best first fit misses at 0.73 px (measured), in a basin whose refinement
/// ended 152° off on joint 1; the rescue finds the exact fit (0.00 px, measured). With the
/// old 1 px trigger the fit stays at its miss.
#[test]
fn the_rescue_runs_above_the_keypoints_noise_floor() {
    let robot = edmpose::Robot::load(&default_robot_urdf(), None).unwrap();
    let frame = LoadedFrame::read(&robot, &fixture("realsense-rescue/000039.json"), None).unwrap();
    let input = edmpose::regress::KeypointInput {
        pixels: &frame.pixels,
        intrinsics: &frame.intrinsics,
        camera_from_base: None,
    };
    let config = edmpose::regress::InitializerConfig::default();
    let fit = |config: edmpose::regress::InitializerConfig| {
        robot
            .initializer(None, config)
            .unwrap()
            .estimate(&input)
            .unwrap()
    };
    let old = fit(edmpose::regress::InitializerConfig {
        rescue_rms_px: 1.0,
        ..config.clone()
    });
    assert!(
        (config.rescue_rms_px..1.0).contains(&old.reprojection_rms_px),
        "the fixture's first fits should miss by less than a pixel: {} px",
        old.reprojection_rms_px
    );
    let new = fit(config.clone());
    assert!(
        new.reprojection_rms_px < 0.05,
        "the rescue should find the exact fit: {} px",
        new.reprojection_rms_px
    );
    assert_eq!(new.hypotheses, old.hypotheses + config.rescue_starts);
}

/// The initializer's batches of hypotheses (the starts' poses and fits, the rescue's fits)
/// spread over helper threads give the estimate one thread gives, bit for bit: the joints,
/// camera, RMS, hypothesis count and every alternative. The frames include a rescue that
/// finds a better fit with an unknown camera (its camera moves, so the rest of its batch is
/// fitted again from it) and noisy keypoints (the rescue runs its whole course), both camera
/// modes; the same initializer is reused across frames as a controller would.
#[test]
fn the_initializers_threads_do_not_change_its_estimate() {
    let robot = edmpose::Robot::load(&default_robot_urdf(), None).unwrap();
    let frames = [
        "realsense-reflection/000001.json",
        "kinect-noisy/000000.json",
        "azure-split/000016.json",
        "realsense/000042.json",
    ];
    // Every fit tried is listed as an alternative (any RMS, any number), so that every
    // rescue fit, not only the best, is compared.
    let with_threads = |threads: usize| {
        robot
            .initializer(
                None,
                edmpose::regress::InitializerConfig {
                    threads,
                    alternative_margin_px: 1e9,
                    max_alternatives: 500,
                    max_alternatives_unknown_camera: 500,
                    ..Default::default()
                },
            )
            .unwrap()
    };
    let mut inits = [with_threads(1), with_threads(2), with_threads(3)];
    let bits = |e: &edmpose::regress::InitialEstimate| {
        let pose = |p: &nalgebra::Isometry3<f64>| {
            let (t, r) = (p.translation.vector, p.rotation.coords);
            vec![t.x, t.y, t.z, r.x, r.y, r.z, r.w]
        };
        let mut v: Vec<u64> = e.joints.iter().map(|x| x.to_bits()).collect();
        v.extend(pose(&e.camera_from_base).iter().map(|x| x.to_bits()));
        v.push(e.reprojection_rms_px.to_bits());
        v.push(e.hypotheses as u64);
        for a in &e.alternatives {
            v.extend(a.joints.iter().map(|x| x.to_bits()));
            v.extend(pose(&a.camera_from_base).iter().map(|x| x.to_bits()));
            v.push(a.rms_px.to_bits());
        }
        v
    };
    let mut rescued = false;
    for name in frames {
        let frame = LoadedFrame::read(&robot, &fixture(name), None).unwrap();
        for known in [false, true] {
            let input = edmpose::regress::KeypointInput {
                pixels: &frame.pixels,
                intrinsics: &frame.intrinsics,
                camera_from_base: known.then(|| frame.true_camera_from_base(&robot).unwrap()),
            };
            let one = inits[0].estimate(&input).unwrap();
            for init in &mut inits[1..] {
                let many = init.estimate(&input).unwrap();
                assert_eq!(bits(&one), bits(&many), "{name}, camera known: {known}");
            }
            rescued |= !known
                && name.starts_with("realsense-reflection")
                && one.reprojection_rms_px < 0.01;
        }
    }
    assert!(
        rescued,
        "the reflection frame's rescue should find the exact fit"
    );
}

/// The mesh files are parsed and simplified once per robot, and every clone (an estimator's
/// two refiners, `eval`'s workers, the overlay) shares them: the same meshes, bit for bit, as
/// reading and simplifying the files directly.
#[test]
fn a_robots_meshes_are_read_once_and_shared_by_its_clones() {
    let robot = edmpose::Robot::load(&default_robot_urdf(), None).unwrap();
    let twin = robot.clone();
    let simplified = twin.refinement_meshes().unwrap();
    let full = robot.visual_meshes().unwrap();
    // Filled through the clone, read through the original: one cache.
    assert!(std::sync::Arc::ptr_eq(
        &simplified,
        &robot.refinement_meshes().unwrap()
    ));
    assert!(std::sync::Arc::ptr_eq(
        &full,
        &twin.visual_meshes().unwrap()
    ));
    let direct = edmpose::robot::load_visual_meshes(&robot.model).unwrap();
    let direct_simplified =
        edmpose::render::simplify_meshes(&direct, edmpose::REFINEMENT_MESH_RATIO);
    let same = |a: &[edmpose::robot::LinkMesh], b: &[edmpose::robot::LinkMesh]| {
        a.len() == b.len()
            && a.iter().zip(b).all(|(x, y)| {
                x.link == y.link && x.positions == y.positions && x.indices == y.indices
            })
    };
    assert!(same(&full, &direct));
    assert!(same(&simplified, &direct_simplified));
    let tris = |m: &[edmpose::robot::LinkMesh]| m.iter().map(|l| l.triangle_count()).sum::<usize>();
    // About 15 % of the triangles (meshoptimizer stops near its target).
    let share = tris(&simplified) as f64 / tris(&full) as f64;
    assert!((0.12..0.18).contains(&share), "{share}");
}
