//! Distance-geometry round trips: angles → points → any rigid placement (with reflection) →
//! EDM → cMDS → IK layer → the same angles; PnP and Kabsch round trips.

use std::path::{Path, PathBuf};

use edmpose_geometry::edm::{edm_from_points, pack_upper, unpack_upper};
use edmpose_geometry::{
    classical_mds, ik_layer, ik_layer_exact, rigid_fit, solve_pnp, solve_pnp_closed_form,
    wrap_into_limits, PinholeIntrinsics, PointSetModel,
};
use edmpose_robot::{angle_difference, KeypointMap, RobotModel};
use nalgebra::{DMatrix, Matrix3, Point3, Rotation3, UnitQuaternion, Vector2, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

fn panda_urdf() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/panda/panda.urdf")
}

fn panda() -> (RobotModel, PointSetModel) {
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&panda_urdf())).unwrap();
    let model = RobotModel::from_urdf_file(&panda_urdf(), &map.chain_spec()).unwrap();
    let links = map.link_indices(&model).unwrap();
    let ps = PointSetModel::new(&model, &links).unwrap();
    (model, ps)
}

fn q_from_unit(model: &RobotModel, u: &[f64]) -> Vec<f64> {
    model
        .joints()
        .iter()
        .zip(u)
        .map(|(j, t)| j.limits.lower_rad + t * (j.limits.upper_rad - j.limits.lower_rad))
        .collect()
}

#[test]
fn panda_point_set_matches_method_md() {
    let (_, ps) = panda();
    assert_eq!(ps.num_points(), 16);
    assert_eq!(ps.num_distances(), 120);
    assert_eq!(
        ps.observable(),
        &[true, true, true, true, true, true, false]
    );
    let p = ps.points_vec(&[0.0; 7]);
    let expect = |i: usize, x: f64, y: f64, z: f64| {
        assert!(
            (p[i] - Point3::new(x, y, z)).norm() < 1e-12,
            "point {i}: {:?}",
            p[i]
        );
    };
    // Order p0, x, y, q0, p1, q1, …: p_i is index 4 + 2(i−1).
    expect(0, 0.0, 0.0, 0.0);
    expect(4 + 2, 0.0, 0.0, 0.316); // p2
    expect(4 + 4, 0.0825, 0.0, 0.316); // p3
    expect(4 + 6, 0.0, 0.0, 0.7); // p4
    expect(4 + 8, 0.0, 0.0, 0.7); // p5
    expect(4 + 10, 0.088, 0.0, 0.7); // p6
    expect(5 + 10, 0.088, 0.0, -0.3); // q6
                                      // 48 of the 120 distances are constant; p0–p1 and p4–p5 are zero.
    let mut d = DMatrix::zeros(0, 0);
    edm_from_points(&p, &mut d);
    assert!(d[(0, 4)].abs() < 1e-24 && d[(10, 12)].abs() < 1e-24);
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let (model, _) = panda();
    let mut varies = [false; 120];
    let mut base = vec![0.0; 120];
    pack_upper(&d, &mut base);
    for _ in 0..200 {
        let u: Vec<f64> = (0..7).map(|_| rng.gen()).collect();
        let pts = ps.points_vec(&q_from_unit(&model, &u));
        edm_from_points(&pts, &mut d);
        let mut packed = vec![0.0; 120];
        pack_upper(&d, &mut packed);
        for k in 0..120 {
            if (packed[k] - base[k]).abs() > 1e-9 {
                varies[k] = true;
            }
        }
    }
    assert_eq!(varies.iter().filter(|v| !**v).count(), 48);
}

/// A random rotation, a reflection half of the time, and a translation.
fn random_placement(rng: &mut impl Rng) -> (Matrix3<f64>, Vector3<f64>) {
    let axis = Vector3::new(
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
    );
    let r = Rotation3::from_scaled_axis(axis.normalize() * rng.gen_range(0.0..3.1)).into_inner();
    let reflect = if rng.gen_bool(0.5) {
        Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0))
    } else {
        Matrix3::identity()
    };
    let t = Vector3::new(
        rng.gen_range(-5.0..5.0),
        rng.gen_range(-5.0..5.0),
        rng.gen_range(-5.0..5.0),
    );
    (r * reflect, t)
}

fn max_observable_error(model: &RobotModel, ps: &PointSetModel, q: &[f64], est: &[f64]) -> f64 {
    (0..ps.joints_in_set())
        .filter(|&i| ps.observable()[i])
        .map(|i| {
            let w = wrap_into_limits(est[i], &model.joints()[i].limits);
            angle_difference(w, q[i]).abs()
        })
        .fold(0.0, f64::max)
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 256,
        // Fixed: CI runs the same cases every time.
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED),
        ..ProptestConfig::default()
    })]
    #[test]
    fn exact_edm_round_trip_recovers_every_observable_joint(
        u in prop::collection::vec(0.0f64..1.0, 7),
        seed in any::<u64>(),
    ) {
        let (model, ps) = panda();
        let q = q_from_unit(&model, &u);
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (r, t) = random_placement(&mut rng);
        let placed: Vec<Point3<f64>> =
            ps.points_vec(&q).iter().map(|p| Point3::from(r * p.coords + t)).collect();
        // The IK layer alone is invariant to the placement (reflection included)…
        let direct = ik_layer_exact(&ps, &placed);
        prop_assert!(max_observable_error(&model, &ps, &q, &direct) < 1e-9);
        // …and so is the whole cMDS path.
        let mut d = DMatrix::zeros(0, 0);
        edm_from_points(&placed, &mut d);
        let embedded = classical_mds(&d);
        let est = ik_layer(&ps, &embedded);
        let err = max_observable_error(&model, &ps, &q, &est);
        prop_assert!(err < 1e-9, "max error {err} rad");
        // Wrapped into the limits, every angle lies inside them.
        for (i, a) in est.iter().enumerate() {
            let w = wrap_into_limits(*a, &model.joints()[i].limits);
            let l = model.joints()[i].limits;
            prop_assert!(w >= l.lower_rad - 1e-9 && w <= l.upper_rad + 1e-9);
        }
    }

    #[test]
    fn pack_unpack_round_trip(n in 2usize..20, seed in any::<u64>()) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let pts: Vec<Point3<f64>> = (0..n)
            .map(|_| Point3::new(rng.gen(), rng.gen(), rng.gen()))
            .collect();
        let mut d = DMatrix::zeros(0, 0);
        edm_from_points(&pts, &mut d);
        let mut packed = vec![0.0; n * (n - 1) / 2];
        pack_upper(&d, &mut packed);
        let mut back = DMatrix::zeros(0, 0);
        unpack_upper(&packed, &mut back);
        prop_assert_eq!(back, d);
    }
}

/// Mean observable-joint error (rad) with Gaussian noise of relative size `sigma` on the EDM.
fn noisy_error(sigma: f64, trials: usize) -> f64 {
    let (model, ps) = panda();
    let mut rng = rand::rngs::StdRng::seed_from_u64(42);
    let mut total = 0.0;
    let mut count = 0;
    for _ in 0..trials {
        let u: Vec<f64> = (0..7).map(|_| rng.gen()).collect();
        let q = q_from_unit(&model, &u);
        let mut d = DMatrix::zeros(0, 0);
        edm_from_points(&ps.points_vec(&q), &mut d);
        let n = d.nrows();
        let noise = Normal::new(0.0, sigma).unwrap();
        for i in 0..n {
            for j in i + 1..n {
                let v = (d[(i, j)] + noise.sample(&mut rng) * d[(i, j)].max(0.01)).max(0.0);
                d[(i, j)] = v;
                d[(j, i)] = v;
            }
        }
        let est = ik_layer(&ps, &classical_mds(&d));
        for i in 0..ps.joints_in_set() {
            let w = wrap_into_limits(est[i], &model.joints()[i].limits);
            total += angle_difference(w, q[i]).abs();
            count += 1;
        }
    }
    total / count as f64
}

#[test]
fn edm_noise_degrades_angles_smoothly() {
    let sigmas = [1e-4, 1e-3, 1e-2];
    let errs: Vec<f64> = sigmas.iter().map(|&s| noisy_error(s, 200)).collect();
    eprintln!("mean errors (rad) at sigma {sigmas:?}: {errs:?}");
    // Error grows with the noise…
    assert!(errs[0] < errs[1] && errs[1] < errs[2], "{errs:?}");
    // …roughly linearly in it (no cliff): mean error ≤ 3·σ rad at each level, and a tenfold
    // noise increase gives at most a 15-fold error increase.
    for (s, e) in sigmas.iter().zip(&errs) {
        assert!(*e < 3.0 * s, "sigma {s}: mean error {e} rad");
    }
    assert!(
        errs[1] / errs[0] < 15.0 && errs[2] / errs[1] < 15.0,
        "{errs:?}"
    );
}

fn camera() -> PinholeIntrinsics {
    PinholeIntrinsics {
        fx: 615.5,
        fy: 615.2,
        cx: 328.3,
        cy: 251.8,
        width: 640,
        height: 480,
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 128,
        // Fixed: CI runs the same cases every time.
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED),
        ..ProptestConfig::default()
    })]
    #[test]
    fn pnp_recovers_the_pose(seed in any::<u64>(), planar in any::<bool>(), n in 4usize..10) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let pts: Vec<Point3<f64>> = (0..n)
            .map(|_| {
                let z = if planar { 0.0 } else { rng.gen_range(-0.4..0.4) };
                Point3::new(rng.gen_range(-0.4..0.4), rng.gen_range(-0.4..0.4), z)
            })
            .collect();
        // Well-spread points only: near-collinear sets make PnP ill-posed, not wrong.
        let c = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n as f64;
        let mut cov = Matrix3::zeros();
        for p in &pts {
            cov += (p.coords - c) * (p.coords - c).transpose();
        }
        let mut ev: Vec<f64> = cov.symmetric_eigen().eigenvalues.iter().copied().collect();
        ev.sort_by(|a, b| b.total_cmp(a));
        prop_assume!(ev[1] > 0.05 * ev[0]);
        prop_assume!(planar || ev[2] > 0.05 * ev[0]);
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(
            rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0)));
        let t = Vector3::new(rng.gen_range(-0.3..0.3), rng.gen_range(-0.3..0.3), rng.gen_range(1.0..2.5));
        let truth = nalgebra::Isometry3::from_parts(t.into(), rot);
        let cam = camera();
        let px: Vec<Vector2<f64>> = pts.iter().map(|p| cam.project(&(truth * p))).collect();
        let sol = solve_pnp(&pts, &px, &cam).unwrap();
        prop_assert!(sol.rms_px < 1e-6, "rms {}", sol.rms_px);
        // With ≥ 6 points (or ≥ 4 coplanar) the pose is unique.
        if n >= 6 || planar {
            let diff = sol.camera_from_base.inverse() * truth;
            prop_assert!(diff.translation.vector.norm() < 1e-6);
            prop_assert!(diff.rotation.angle() < 1e-6);
        }
        if n >= 6 {
            // The closed form alone (the fits' cheap start) is exact on exact data too from
            // 6 points (planar or not); the fallback is for noise and for 4–5 points (a
            // planar 4-point homography has a second, mirrored pose).
            let quick = solve_pnp_closed_form(&pts, &px, &cam, 20).unwrap();
            prop_assert!(quick.rms_px < 1e-6, "closed form rms {}", quick.rms_px);
            let diff = quick.camera_from_base.inverse() * truth;
            prop_assert!(diff.translation.vector.norm() < 1e-6);
            prop_assert!(diff.rotation.angle() < 1e-6);
        }
    }

    #[test]
    fn rigid_fit_round_trip(seed in any::<u64>()) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let pts: Vec<Point3<f64>> = (0..7)
            .map(|_| Point3::new(rng.gen(), rng.gen(), rng.gen()))
            .collect();
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(
            rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0)));
        let truth = nalgebra::Isometry3::from_parts(Vector3::new(1.0, -2.0, 0.5).into(), rot);
        let moved: Vec<Point3<f64>> = pts.iter().map(|p| truth * p).collect();
        let fit = rigid_fit(&pts, &moved).unwrap();
        prop_assert!((fit.to_homogeneous() - truth.to_homogeneous()).norm() < 1e-9);
    }
}

#[test]
fn rigid_fit_never_reflects() {
    let pts: Vec<Point3<f64>> = vec![
        Point3::new(0.0, 0.0, 0.0),
        Point3::new(1.0, 0.0, 0.0),
        Point3::new(0.0, 1.0, 0.0),
        Point3::new(0.0, 0.0, 1.0),
    ];
    let mirrored: Vec<Point3<f64>> = pts.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
    let fit = rigid_fit(&pts, &mirrored).unwrap();
    assert!((fit.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-12);
}

#[test]
fn pnp_rejects_bad_input() {
    use edmpose_geometry::PoseError;
    let cam = camera();
    let p = vec![Point3::origin(); 3];
    let u = vec![Vector2::zeros(); 3];
    assert_eq!(
        solve_pnp(&p, &u, &cam).unwrap_err(),
        PoseError::TooFewPoints(3)
    );
    let p = vec![Point3::new(f64::NAN, 0.0, 0.0); 5];
    let u = vec![Vector2::zeros(); 5];
    assert_eq!(solve_pnp(&p, &u, &cam).unwrap_err(), PoseError::NonFinite);
    let p = vec![Point3::new(1.0, 0.0, 0.0); 5];
    assert_eq!(solve_pnp(&p, &u, &cam).unwrap_err(), PoseError::Degenerate);
    assert_eq!(
        solve_pnp_closed_form(&p, &u, &cam, 20).unwrap_err(),
        PoseError::Degenerate
    );
    let p = vec![Point3::origin(); 3];
    let u = vec![Vector2::zeros(); 3];
    assert_eq!(
        solve_pnp_closed_form(&p, &u, &cam, 20).unwrap_err(),
        PoseError::TooFewPoints(3)
    );
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 512,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x11A175),
        ..ProptestConfig::default()
    })]

    /// Whatever the angle and the range (narrower or wider than a turn), the result is inside
    /// the limits; where a 2π representative of the angle lies inside, it is that one (and
    /// `wrap_into_limits` gives the same).
    #[test]
    fn nearest_within_limits_stays_inside(
        angle in -20.0f64..20.0,
        lower in -7.0f64..3.0,
        width in 0.0f64..8.0,
    ) {
        let limits = edmpose_robot::JointLimits { lower_rad: lower, upper_rad: lower + width };
        let w = edmpose_geometry::nearest_within_limits(angle, &limits);
        prop_assert!(limits.contains(w), "{w} outside [{lower}, {}]", lower + width);
        let tau = std::f64::consts::TAU;
        let k = ((lower - angle) / tau).ceil();
        let inside = angle + k * tau;
        if inside <= lower + width {
            // Congruent to the angle.
            let d = (w - angle) / tau;
            prop_assert!((d - d.round()).abs() < 1e-9, "{w} is not {angle} + k·2π");
            prop_assert!((wrap_into_limits(angle, &limits) - w).abs() < 1e-9);
        }
    }
}

/// The Panda through its DREAM keypoints: joint 1 is the camera's gauge (every keypoint it
/// does not move lies on its axis), joint 7 moves no keypoint, the shoulder triple (1, 2, 3)
/// is an exact alias; the UR5 through its link origins: joint 1 the gauge, the two last wrist
/// joints unseen, no alias. The Panda's alias and a non-alias are checked by moving the joints.
#[test]
fn observability_of_the_shipped_robots() {
    use edmpose_geometry::Observability;
    let (model, ps) = panda();
    let urdf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/panda/panda.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    let links = map.link_indices(&model).unwrap();
    let o = Observability::of(&model, &links, &ps).unwrap();
    assert_eq!(o.gauge, [true, false, false, false, false, false, false]);
    assert_eq!(o.aliases, [0]);
    assert_eq!(
        o.observed_unknown,
        [false, true, true, true, true, true, false]
    );
    assert_eq!(
        o.observed_known,
        [true, true, true, true, true, true, false]
    );
    assert_eq!(o.observed(false), &o.observed_unknown[..]);
    assert!(o.fits(7) && !o.fits(6));
    // The alias moves no keypoint; a quarter turn of joint 2 does.
    let mut data = edmpose_robot::KinematicsData::new(&model);
    let q = [0.3, -0.4, 0.5, -1.9, 0.2, 1.6, 0.4];
    let at = |data: &mut edmpose_robot::KinematicsData, q: &[f64]| {
        edmpose_robot::forward_kinematics(&model, data, q).unwrap();
        links
            .iter()
            .map(|&l| data.link_origin(l))
            .collect::<Vec<_>>()
    };
    let before = at(&mut data, &q);
    let mut alias = q;
    alias[0] += std::f64::consts::PI;
    alias[1] = -alias[1];
    alias[2] += std::f64::consts::PI;
    let after = at(&mut data, &alias);
    assert!(before
        .iter()
        .zip(&after)
        .all(|(a, b)| (a - b).norm() < 1e-9));
    let mut turned = q;
    turned[1] += 0.5;
    let moved = at(&mut data, &turned);
    assert!(before
        .iter()
        .zip(&moved)
        .any(|(a, b)| (a - b).norm() > 1e-3));

    let urdf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/ur5/ur5.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    let ur5 = RobotModel::from_urdf_file(&urdf, &map.chain_spec()).unwrap();
    let links = map.link_indices(&ur5).unwrap();
    let ps = PointSetModel::new(&ur5, &links).unwrap();
    let o = Observability::of(&ur5, &links, &ps).unwrap();
    assert_eq!(o.dof(), 6);
    assert!(o.fits(6));
    assert_eq!(o.gauge, [true, false, false, false, false, false]);
    assert_eq!(o.aliases, Vec::<usize>::new());
    assert_eq!(o.observed_unknown, [false, true, true, true, false, false]);
    assert_eq!(o.observed_known, [true, true, true, true, false, false]);
}
