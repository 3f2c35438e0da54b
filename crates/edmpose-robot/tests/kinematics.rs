//! Robot-model tests: FK against the Panda's published values, Jacobians against finite
//! differences, synthetic URDFs for every error the model reports.

use std::path::{Path, PathBuf};

use edmpose_robot::{
    forward_kinematics, held_point_jacobian, load_visual_meshes, point_jacobian, ChainSpec,
    KeypointMap, KinematicsData, RobotError, RobotModel,
};
use nalgebra::{Point3, Vector3};
use proptest::prelude::*;

fn panda_urdf() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/panda/panda.urdf")
}

fn panda() -> RobotModel {
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&panda_urdf())).unwrap();
    RobotModel::from_urdf_file(&panda_urdf(), &map.chain_spec()).unwrap()
}

fn urdf_model(xml: &str, spec: &ChainSpec) -> Result<RobotModel, RobotError> {
    let robot = urdf_rs::read_from_string(xml).unwrap();
    RobotModel::from_urdf(&robot, Path::new("."), spec)
}

#[test]
fn panda_zero_configuration_matches_franka_values() {
    let model = panda();
    assert_eq!(model.dof(), 7);
    let mut data = KinematicsData::new(&model);
    forward_kinematics(&model, &mut data, &[0.0; 7]).unwrap();
    let flange = data.link_origin(model.link_index("panda_link8").unwrap());
    assert!((flange - Point3::new(0.088, 0.0, 0.926)).norm() < 1e-12);
    let tcp = data.link_origin(model.link_index("panda_hand_tcp").unwrap());
    assert!((tcp - Point3::new(0.088, 0.0, 0.8226)).norm() < 1e-12);
    // The flange's z axis points down at q = 0.
    let z = data.base_from_link[model.link_index("panda_link8").unwrap()].rotation * Vector3::z();
    assert!((z + Vector3::z()).norm() < 1e-12);
    // One held joint, the finger opening (finger 2 mimics finger 1), at its range midpoint.
    assert_eq!(model.held_joints().len(), 1);
    let fingers = &model.held_joints()[0];
    assert_eq!(fingers.name, "panda_finger_joint1");
    assert_eq!(
        fingers.followers,
        vec!["panda_finger_joint1", "panda_finger_joint2"]
    );
    assert!(fingers.prismatic);
    assert!((fingers.default - 0.02).abs() < 1e-12);
    assert_eq!(model.held_index("panda_finger_joint2"), Some(0));
}

#[test]
fn panda_meshes_load_with_every_part() {
    let model = panda();
    let meshes = load_visual_meshes(&model).unwrap();
    let total: usize = meshes.iter().map(|m| m.triangle_count()).sum();
    // 134,300 triangles + the finger mesh instanced a second time (NOTICE.md).
    assert_eq!(total, 134_924);
    let link0 = &meshes[model.link_index("panda_link0").unwrap()];
    assert_eq!(link0.parts, 12);
    assert_eq!(link0.triangle_count(), 20_483);
}

#[test]
fn joint_count_and_nan_are_errors() {
    let model = panda();
    let mut data = KinematicsData::new(&model);
    assert!(matches!(
        forward_kinematics(&model, &mut data, &[0.0; 6]),
        Err(RobotError::JointCount {
            expected: 7,
            got: 6
        })
    ));
    let mut q = [0.0; 7];
    q[3] = f64::NAN;
    match forward_kinematics(&model, &mut data, &q) {
        Err(RobotError::NonFiniteJoint { joint, .. }) => assert_eq!(joint, "panda_joint4"),
        other => panic!("expected NonFiniteJoint, got {other:?}"),
    }
}

fn random_q(model: &RobotModel, u: &[f64]) -> Vec<f64> {
    model
        .joints()
        .iter()
        .zip(u)
        .map(|(j, t)| {
            let (lo, hi) = if j.limits.is_bounded() {
                (j.limits.lower_rad, j.limits.upper_rad)
            } else {
                (-3.0, 3.0)
            };
            lo + t * (hi - lo)
        })
        .collect()
}

fn check_jacobian(model: &RobotModel, q: &[f64], link: usize, point: Point3<f64>) {
    let n = model.dof();
    let mut data = KinematicsData::new(model);
    forward_kinematics(model, &mut data, q).unwrap();
    let mut jac = vec![Vector3::zeros(); n];
    point_jacobian(model, &data, link, &point, &mut jac).unwrap();
    let h = 1e-6;
    for i in 0..n {
        let mut qp = q.to_vec();
        let mut qm = q.to_vec();
        qp[i] += h;
        qm[i] -= h;
        forward_kinematics(model, &mut data, &qp).unwrap();
        let pp = data.base_from_link[link] * point;
        forward_kinematics(model, &mut data, &qm).unwrap();
        let pm = data.base_from_link[link] * point;
        let fd = (pp - pm) / (2.0 * h);
        assert!(
            (fd - jac[i]).norm() < 1e-7,
            "joint {i} link {link}: analytic {:?} vs fd {:?}",
            jac[i],
            fd
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 64,
        // Fixed: CI runs the same cases every time.
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED),
        ..ProptestConfig::default()
    })]
    #[test]
    fn panda_point_jacobian_matches_finite_differences(
        u in prop::collection::vec(0.0f64..1.0, 7),
        link_pick in 0usize..13,
        px in -0.2f64..0.2, py in -0.2f64..0.2, pz in -0.2f64..0.2,
    ) {
        let model = panda();
        let q = random_q(&model, &u);
        check_jacobian(&model, &q, link_pick % model.links().len(), Point3::new(px, py, pz));
    }

    #[test]
    fn y_axis_chain_jacobian_matches_finite_differences(
        u in prop::collection::vec(0.0f64..1.0, 3),
        px in -0.2f64..0.2, py in -0.2f64..0.2, pz in -0.2f64..0.2,
    ) {
        let model = urdf_model(THREE_JOINT, &ChainSpec::default()).unwrap();
        let q = random_q(&model, &u);
        check_jacobian(&model, &q, model.tip_link(), Point3::new(px, py, pz));
    }
}

/// A 3-joint arm with axes along y, −x and a continuous z joint, fixed joints between.
const THREE_JOINT: &str = r#"<robot name="three">
  <link name="base"/><link name="l1"/><link name="l1b"/><link name="l2"/><link name="l3"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.2" rpy="0 0 0.3"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="fix" type="fixed"><parent link="l1"/><child link="l1b"/><origin xyz="0.1 0 0.3" rpy="0.2 0 0"/></joint>
  <joint name="j2" type="revolute"><parent link="l1b"/><child link="l2"/>
    <origin xyz="0 0.05 0.25"/><axis xyz="-1 0 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="j3" type="continuous"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.2 0 0" rpy="0 1.0 0"/><axis xyz="0 0 -1"/></joint>
</robot>"#;

#[test]
fn axis_folding_matches_urdf_semantics() {
    // A y-axis joint at angle θ must equal the URDF's rotation about y, whatever the fold.
    let model = urdf_model(THREE_JOINT, &ChainSpec::default()).unwrap();
    assert_eq!(model.dof(), 3);
    assert!(model.joints()[2].continuous);
    let mut data = KinematicsData::new(&model);
    let q = [0.7, -0.4, 2.0];
    forward_kinematics(&model, &mut data, &q).unwrap();
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    let pose = |x: f64, y: f64, z: f64, r: f64, p: f64, yaw: f64| {
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(r, p, yaw),
        )
    };
    let rot = |axis: Vector3<f64>, a: f64| {
        Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), a),
        )
    };
    let expected = pose(0.0, 0.0, 0.2, 0.0, 0.0, 0.3)
        * rot(Vector3::y(), q[0])
        * pose(0.1, 0.0, 0.3, 0.2, 0.0, 0.0)
        * pose(0.0, 0.05, 0.25, 0.0, 0.0, 0.0)
        * rot(-Vector3::x(), q[1])
        * pose(0.2, 0.0, 0.0, 0.0, 1.0, 0.0)
        * rot(-Vector3::z(), q[2]);
    let got = data.base_from_link[model.tip_link()];
    assert!((got.to_homogeneous() - expected.to_homogeneous()).norm() < 1e-12);
}

#[test]
fn prismatic_joint_on_the_chain_is_an_error() {
    let xml = r#"<robot name="p"><link name="a"/><link name="b"/><link name="c"/>
      <joint name="slide" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="1 0 0"/>
        <limit lower="0" upper="1" effort="1" velocity="1"/></joint>
      <joint name="turn" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"#;
    match urdf_model(xml, &ChainSpec::default()) {
        Err(RobotError::UnsupportedChainJoint { joint, kind, .. }) => {
            assert_eq!(joint, "slide");
            assert_eq!(kind, "prismatic");
        }
        other => panic!("expected UnsupportedChainJoint, got {other:?}"),
    }
}

const TWO_ARMS: &str = r#"<robot name="y"><link name="a"/><link name="b"/><link name="c"/>
  <joint name="left" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="right" type="revolute"><parent link="a"/><child link="c"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"#;

#[test]
fn branching_chain_without_tip_is_an_error_and_a_tip_resolves_it() {
    match urdf_model(TWO_ARMS, &ChainSpec::default()) {
        Err(RobotError::BranchingChain { link, joints }) => {
            assert_eq!(link, "a");
            assert!(joints.contains("left") && joints.contains("right"));
        }
        other => panic!("expected BranchingChain, got {other:?}"),
    }
    let spec = ChainSpec {
        tip_link: Some("c".into()),
        ..Default::default()
    };
    let model = urdf_model(TWO_ARMS, &spec).unwrap();
    assert_eq!(model.joint_names(), vec!["right"]);
    // The other arm is held at its midpoint.
    assert_eq!(model.held_joints().len(), 1);
    assert_eq!(model.held_joints()[0].name, "left");
    assert_eq!(model.held_joints()[0].default, 0.0);
}

#[test]
fn missing_mesh_is_an_error_naming_link_and_file() {
    let xml = r#"<robot name="m"><link name="a"><visual><geometry><mesh filename="nope/missing.obj"/></geometry></visual></link>
      <link name="b"/><joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"#;
    let model = urdf_model(xml, &ChainSpec::default()).unwrap();
    match load_visual_meshes(&model) {
        Err(RobotError::Mesh { link, path, .. }) => {
            assert_eq!(link, "a");
            assert!(path.ends_with("nope/missing.obj"));
        }
        other => panic!("expected Mesh error, got {other:?}"),
    }
}

#[test]
fn primitives_are_tessellated() {
    let xml = r#"<robot name="m"><link name="a"><visual><geometry><box size="1 2 3"/></geometry></visual>
      <visual><geometry><cylinder radius="0.1" length="0.5"/></geometry></visual>
      <visual><geometry><sphere radius="0.2"/></geometry></visual></link>
      <link name="b"/><joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"#;
    let model = urdf_model(xml, &ChainSpec::default()).unwrap();
    let meshes = load_visual_meshes(&model).unwrap();
    assert_eq!(meshes[0].parts, 3);
    let max_x = meshes[0]
        .positions
        .iter()
        .map(|p| p[0])
        .fold(f32::MIN, f32::max);
    assert!((max_x - 0.5).abs() < 1e-6);
}

#[test]
fn unknown_tip_and_bad_urdf_file_are_errors() {
    let spec = ChainSpec {
        tip_link: Some("nowhere".into()),
        ..Default::default()
    };
    assert!(matches!(
        urdf_model(TWO_ARMS, &spec),
        Err(RobotError::UnknownLink { name }) if name == "nowhere"
    ));
    let err =
        RobotModel::from_urdf_file(Path::new("/nonexistent/robot.urdf"), &ChainSpec::default())
            .unwrap_err();
    assert!(err.to_string().contains("/nonexistent/robot.urdf"));
}

/// The finger opening moves each finger along its own axis, the mimic mirrored, by exactly
/// the held value; the hand and the chain do not move; the held Jacobian matches finite
/// differences.
#[test]
fn held_finger_opening_moves_the_fingers_and_its_jacobian_matches_differences() {
    let model = panda();
    let q = [0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.7];
    let left = model.link_index("panda_leftfinger").unwrap();
    let right = model.link_index("panda_rightfinger").unwrap();
    let hand = model.link_index("panda_hand").unwrap();
    let mut a = KinematicsData::new(&model);
    let mut b = KinematicsData::new(&model);
    a.set_held(&model, &[0.01]).unwrap();
    b.set_held(&model, &[0.035]).unwrap();
    forward_kinematics(&model, &mut a, &q).unwrap();
    forward_kinematics(&model, &mut b, &q).unwrap();
    let hand_y = a.base_from_link[hand].rotation * Vector3::y();
    let dl = b.link_origin(left) - a.link_origin(left);
    let dr = b.link_origin(right) - a.link_origin(right);
    assert!((dl - 0.025 * hand_y).norm() < 1e-12, "left finger {dl:?}");
    assert!((dr + 0.025 * hand_y).norm() < 1e-12, "right finger {dr:?}");
    assert!((b.link_origin(hand) - a.link_origin(hand)).norm() < 1e-15);
    // Distance between the fingers' origins is twice the opening.
    let gap = (b.link_origin(left) - b.link_origin(right)).norm();
    assert!((gap - 0.07).abs() < 1e-12, "gap {gap}");

    let p = Point3::new(0.004, -0.01, 0.03);
    for link in [left, right, hand] {
        let mut jac = vec![Vector3::zeros(); 1];
        held_point_jacobian(&model, &a, link, &p, &mut jac).unwrap();
        let h = 1e-6;
        let mut plus = KinematicsData::new(&model);
        let mut minus = KinematicsData::new(&model);
        plus.set_held(&model, &[0.01 + h]).unwrap();
        minus.set_held(&model, &[0.01 - h]).unwrap();
        forward_kinematics(&model, &mut plus, &q).unwrap();
        forward_kinematics(&model, &mut minus, &q).unwrap();
        let fd = (plus.base_from_link[link] * p - minus.base_from_link[link] * p) / (2.0 * h);
        assert!(
            (jac[0] - fd).norm() < 1e-8,
            "link {link}: {:?} vs {fd:?}",
            jac[0]
        );
    }
    // Wrong sizes and values are errors.
    assert!(matches!(
        a.set_held(&model, &[0.0, 0.0]),
        Err(RobotError::HeldCount { .. })
    ));
    assert!(matches!(
        a.set_held(&model, &[f64::NAN]),
        Err(RobotError::BadHeldValue { .. })
    ));
    a.set_held(&model, &[]).unwrap();
    assert_eq!(a.held, vec![0.02]);
}

/// NaN and infinite limits are rejected when the model is built (they would pass a plain
/// `lower > upper` check and make `clamp` panic later).
#[test]
fn non_finite_limits_are_errors() {
    for (lower, upper) in [("nan", "1"), ("-1", "inf"), ("-inf", "1"), ("1", "-1")] {
        let xml = format!(
            r#"<robot name="l"><link name="a"/><link name="b"/>
      <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="{lower}" upper="{upper}" effort="1" velocity="1"/></joint></robot>"#
        );
        match urdf_model(&xml, &ChainSpec::default()) {
            Err(RobotError::BadLimits { joint, .. }) => assert_eq!(joint, "j"),
            other => panic!("limits {lower}, {upper}: expected BadLimits, got {other:?}"),
        }
    }
}
