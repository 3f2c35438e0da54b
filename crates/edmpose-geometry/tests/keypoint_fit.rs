//! The keypoint-reprojection Jacobian against finite differences, and the LM fit converging.

use std::path::{Path, PathBuf};

use edmpose_geometry::keypoint_fit::{
    fit_keypoints, keypoint_residuals, FitOptions, KeypointObservation,
};
use edmpose_geometry::pose::twist_exp;
use edmpose_geometry::PinholeIntrinsics;
use edmpose_robot::{
    angle_difference, forward_kinematics, KeypointMap, KinematicsData, RobotModel,
};
use nalgebra::{DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector2, Vector6};
use rand::{Rng, SeedableRng};

fn panda() -> (RobotModel, Vec<usize>) {
    let urdf: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/panda/panda.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    let model = RobotModel::from_urdf_file(&urdf, &map.chain_spec()).unwrap();
    let links = map.link_indices(&model).unwrap();
    (model, links)
}

fn camera() -> PinholeIntrinsics {
    PinholeIntrinsics {
        fx: 600.0,
        fy: 600.0,
        cx: 320.0,
        cy: 240.0,
        width: 640,
        height: 480,
    }
}

fn scene(rng: &mut impl Rng, model: &RobotModel) -> (Vec<f64>, Isometry3<f64>) {
    let q: Vec<f64> = model
        .joints()
        .iter()
        .map(|j| {
            let mid = j.limits.midpoint();
            let half = 0.35 * (j.limits.upper_rad - j.limits.lower_rad);
            rng.gen_range(mid - half..mid + half)
        })
        .collect();
    // Camera 1.6 m in front of the robot, looking back at it.
    let rot = UnitQuaternion::from_euler_angles(-1.9, 0.0, rng.gen_range(-0.5..0.5));
    let pose = Isometry3::from_parts(Translation3::new(0.0, 0.3, 1.6), rot);
    (q, pose)
}

fn pixels(
    model: &RobotModel,
    links: &[usize],
    q: &[f64],
    pose: &Isometry3<f64>,
) -> Vec<Option<Vector2<f64>>> {
    let mut data = KinematicsData::new(model);
    forward_kinematics(model, &mut data, q).unwrap();
    links
        .iter()
        .map(|&l| Some(camera().project(&(pose * data.link_origin(l)))))
        .collect()
}

#[test]
fn reprojection_jacobian_matches_finite_differences() {
    let (model, links) = panda();
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let cam = camera();
    for _ in 0..10 {
        let (q, pose) = scene(&mut rng, &model);
        let mut px = pixels(&model, &links, &q, &pose);
        px[2] = None; // a missing keypoint drops its rows
        let obs = KeypointObservation {
            keypoint_links: &links,
            pixels: &px,
            intrinsics: &cam,
        };
        let options = FitOptions {
            free_joints: vec![true; 7],
            free_pose: true,
            iterations: 0,
        };
        let q_eval: Vec<f64> = q.iter().map(|v| v + 0.05).collect();
        let mut data = KinematicsData::new(&model);
        let mut r = DVector::zeros(0);
        let mut j = DMatrix::zeros(0, 0);
        keypoint_residuals(
            &model,
            &mut data,
            &obs,
            &q_eval,
            &pose,
            &options,
            &mut r,
            Some(&mut j),
        )
        .unwrap();
        assert_eq!(r.len(), 12);
        let h = 1e-6;
        for c in 0..13 {
            let mut eval = |sign: f64| {
                let mut qq = q_eval.clone();
                let mut pp = pose;
                if c < 7 {
                    qq[c] += sign * h;
                } else {
                    let mut xi = Vector6::zeros();
                    xi[c - 7] = sign * h;
                    pp = twist_exp(&xi) * pose;
                }
                let mut rr = DVector::zeros(0);
                keypoint_residuals(&model, &mut data, &obs, &qq, &pp, &options, &mut rr, None)
                    .unwrap();
                rr
            };
            let fd = (eval(1.0) - eval(-1.0)) / (2.0 * h);
            let an = j.column(c);
            let diff = (&fd - an).norm();
            assert!(diff < 1e-4 * (1.0 + fd.norm()), "column {c}: {fd} vs {an}");
        }
    }
}

#[test]
fn fit_from_a_perturbed_start_recovers_clean_keypoints() {
    let (model, links) = panda();
    let mut rng = rand::rngs::StdRng::seed_from_u64(21);
    let cam = camera();
    for _ in 0..10 {
        let (q, pose) = scene(&mut rng, &model);
        let px = pixels(&model, &links, &q, &pose);
        let obs = KeypointObservation {
            keypoint_links: &links,
            pixels: &px,
            intrinsics: &cam,
        };
        // Known camera: joints 1–6 from a 5° perturbation.
        let mut free = vec![true; 7];
        free[6] = false;
        let q0: Vec<f64> = q
            .iter()
            .enumerate()
            .map(|(i, v)| {
                if i < 6 {
                    v + 0.087 * if i % 2 == 0 { 1.0 } else { -1.0 }
                } else {
                    *v
                }
            })
            .collect();
        let mut data = KinematicsData::new(&model);
        let options = FitOptions {
            free_joints: free.clone(),
            free_pose: false,
            iterations: 30,
        };
        let fit = fit_keypoints(&model, &mut data, &obs, &q0, &pose, &options).unwrap();
        assert!(fit.rms_px < 1e-6, "rms {}", fit.rms_px);
        for (i, (a, b)) in fit.joints.iter().zip(&q).take(6).enumerate() {
            assert!(angle_difference(*a, *b).abs() < 1e-5, "joint {i}");
        }
        // Unknown camera: pose moves too; the reprojection still reaches zero.
        let pose0 = twist_exp(&Vector6::new(0.02, -0.02, 0.01, 0.02, 0.01, -0.03)) * pose;
        let options = FitOptions {
            free_joints: free,
            free_pose: true,
            iterations: 40,
        };
        let fit = fit_keypoints(&model, &mut data, &obs, &q0, &pose0, &options).unwrap();
        assert!(fit.rms_px < 1e-4, "rms {}", fit.rms_px);
    }
}
