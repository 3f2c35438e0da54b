//! Synthetic training data from the URDF alone: random configurations, cameras all around the
//! robot, projected keypoints, and the point set's EDM as the target.

use edmpose_geometry::edm::{edm_from_points, pack_upper};
use edmpose_geometry::{PinholeIntrinsics, PointSetModel};
use edmpose_robot::{forward_kinematics, KinematicsData, RobotModel};
use nalgebra::{
    DMatrix, Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3,
};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

/// One training sample (clean keypoints; noise and dropout are applied per epoch).
#[derive(Debug, Clone)]
pub struct Sample {
    pub pixels: Vec<Vector2<f64>>,
    pub intrinsics: PinholeIntrinsics,
    /// All chain joints.
    pub joints: Vec<f64>,
    /// Packed squared EDM of the point set, metres².
    pub edm: Vec<f32>,
}

/// How the robot is placed in front of the camera.
#[derive(Debug, Clone, Copy)]
pub struct CameraRange {
    pub distance_m: (f64, f64),
    pub elevation_rad: (f64, f64),
    pub fx_px: (f64, f64),
    pub width: u32,
    pub height: u32,
}

impl Default for CameraRange {
    fn default() -> Self {
        Self {
            distance_m: (0.9, 2.5),
            elevation_rad: (-15f64.to_radians(), 70f64.to_radians()),
            fx_px: (380.0, 650.0),
            width: 640,
            height: 480,
        }
    }
}

/// A random configuration: uniform within the limits half of the time, else Gaussian around
/// the middle of the ranges (a typical working posture) with a quarter of each range as σ.
pub fn random_configuration(model: &RobotModel, rng: &mut impl Rng) -> Vec<f64> {
    let uniform = rng.gen_bool(0.5);
    model
        .joints()
        .iter()
        .map(|j| {
            let (lo, hi) = if j.limits.is_bounded() {
                (j.limits.lower_rad, j.limits.upper_rad)
            } else {
                (-std::f64::consts::PI, std::f64::consts::PI)
            };
            if hi <= lo {
                // A joint the URDF fixes (zero-width limits): its one value.
                lo
            } else if uniform {
                rng.gen_range(lo..hi)
            } else {
                let n = Normal::new(0.5 * (lo + hi), 0.25 * (hi - lo)).expect("finite range");
                n.sample(rng).clamp(lo, hi)
            }
        })
        .collect()
}

/// `camera_from_base` of a camera at `eye` looking at `target` (base frame), base z up in the
/// image, rolled by `roll_rad`; DREAM's camera axes (x right, y down, z forward).
pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, roll_rad: f64) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let up = if z.cross(&Vector3::z()).norm() < 1e-6 {
        Vector3::x()
    } else {
        Vector3::z()
    };
    let x = z.cross(&up).normalize();
    let y = z.cross(&x);
    // Rows of camera_from_base's rotation are the camera axes in the base frame.
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), roll_rad);
    let rot = roll * Rotation3::from_matrix_unchecked(r);
    let t = -(rot * eye.coords);
    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// Random intrinsics around common RGB-D cameras.
pub fn random_intrinsics(range: &CameraRange, rng: &mut impl Rng) -> PinholeIntrinsics {
    let fx = rng.gen_range(range.fx_px.0..range.fx_px.1);
    PinholeIntrinsics {
        fx,
        fy: fx * rng.gen_range(0.99..1.01),
        cx: range.width as f64 * 0.5 + rng.gen_range(-20.0..20.0),
        cy: range.height as f64 * 0.5 + rng.gen_range(-20.0..20.0),
        width: range.width,
        height: range.height,
    }
}

/// Generate `count` samples, deterministic for a seed whatever the thread count.
pub fn generate(
    model: &RobotModel,
    keypoint_links: &[usize],
    point_set: &PointSetModel,
    range: &CameraRange,
    count: usize,
    seed: u64,
) -> Vec<Sample> {
    (0..count)
        .into_par_iter()
        .map_init(
            || {
                (
                    KinematicsData::new(model),
                    DMatrix::zeros(0, 0),
                    vec![Point3::origin(); point_set.num_points()],
                )
            },
            |(data, d, pts), i| {
                let mut rng = rand::rngs::StdRng::seed_from_u64(
                    seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                );
                loop {
                    let q = random_configuration(model, &mut rng);
                    forward_kinematics(model, data, &q).expect("valid configuration");
                    let kp: Vec<Point3<f64>> = keypoint_links
                        .iter()
                        .map(|&l| data.link_origin(l))
                        .collect();
                    let centroid =
                        kp.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / kp.len() as f64;
                    let target = Point3::from(
                        centroid
                            + Vector3::new(
                                rng.gen_range(-0.1..0.1),
                                rng.gen_range(-0.1..0.1),
                                rng.gen_range(-0.1..0.1),
                            ),
                    );
                    let dist = rng.gen_range(range.distance_m.0..range.distance_m.1);
                    let az = rng.gen_range(0.0..std::f64::consts::TAU);
                    let el = rng.gen_range(range.elevation_rad.0..range.elevation_rad.1);
                    let eye = target
                        + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * dist;
                    let camera_from_base = look_at(&eye, &target, rng.gen_range(-0.15..0.15));
                    let intr = random_intrinsics(range, &mut rng);
                    let in_cam: Vec<Point3<f64>> =
                        kp.iter().map(|p| camera_from_base * p).collect();
                    if in_cam.iter().any(|p| p.z < 0.2) {
                        continue;
                    }
                    let pixels: Vec<Vector2<f64>> =
                        in_cam.iter().map(|p| intr.project(p)).collect();
                    let inside = pixels.iter().filter(|p| intr.contains(p)).count();
                    if inside + 1 < pixels.len() {
                        continue; // keep frames where the robot is (nearly) all in view
                    }
                    point_set.points(&q, pts);
                    edm_from_points(pts, d);
                    let mut packed = vec![0.0; point_set.num_distances()];
                    pack_upper(d, &mut packed);
                    return Sample {
                        pixels,
                        intrinsics: intr,
                        joints: q,
                        edm: packed.iter().map(|&v| v as f32).collect(),
                    };
                }
            },
        )
        .collect()
}
