//! The analytic backward passes of cMDS and the IK layer against central finite differences.

use std::path::{Path, PathBuf};

use edmpose_geometry::backward::{ik_backward, ik_forward, mds_backward, mds_forward, IkTape};
use edmpose_geometry::edm::edm_from_points;
use edmpose_geometry::PointSetModel;
use edmpose_robot::{KeypointMap, RobotModel};
use nalgebra::{DMatrix, Point3, Vector3};
use rand::{Rng, SeedableRng};

fn panda() -> (RobotModel, PointSetModel) {
    let urdf: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/panda/panda.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    let model = RobotModel::from_urdf_file(&urdf, &map.chain_spec()).unwrap();
    let links = map.link_indices(&model).unwrap();
    let ps = PointSetModel::new(&model, &links).unwrap();
    (model, ps)
}

fn random_points(
    ps: &PointSetModel,
    model: &RobotModel,
    rng: &mut impl Rng,
    noise: f64,
) -> Vec<Point3<f64>> {
    let q: Vec<f64> = model
        .joints()
        .iter()
        .map(|j| rng.gen_range(j.limits.lower_rad..j.limits.upper_rad))
        .collect();
    ps.points_vec(&q)
        .into_iter()
        .map(|p| {
            let mut jitter = || {
                if noise > 0.0 {
                    rng.gen_range(-noise..noise)
                } else {
                    0.0
                }
            };
            p + Vector3::new(jitter(), jitter(), jitter())
        })
        .collect()
}

#[test]
fn ik_backward_matches_finite_differences() {
    let (model, ps) = panda();
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for _ in 0..20 {
        let pts = random_points(&ps, &model, &mut rng, 0.02);
        let w: Vec<f64> = (0..ps.joints_in_set())
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let f = |p: &[Point3<f64>]| -> f64 {
            let mut tape = IkTape::default();
            let a = ik_forward(&ps, p, &mut tape);
            a.iter().zip(&w).map(|(x, y)| x * y).sum()
        };
        let mut tape = IkTape::default();
        ik_forward(&ps, &pts, &mut tape);
        let mut g = vec![Vector3::zeros(); pts.len()];
        ik_backward(&ps, &tape, &w, &mut g);
        let h = 1e-6;
        for k in 0..pts.len() {
            for c in 0..3 {
                let mut pp = pts.clone();
                let mut pm = pts.clone();
                pp[k][c] += h;
                pm[k][c] -= h;
                let fd = (f(&pp) - f(&pm)) / (2.0 * h);
                assert!(
                    (fd - g[k][c]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "point {k} coord {c}: analytic {} fd {fd}",
                    g[k][c]
                );
            }
        }
    }
}

#[test]
fn mds_backward_matches_finite_differences() {
    let (model, ps) = panda();
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    for _ in 0..10 {
        let pts = random_points(&ps, &model, &mut rng, 0.0);
        let mut d = DMatrix::zeros(0, 0);
        edm_from_points(&pts, &mut d);
        let n = d.nrows();
        // Perturb so the EDM is noisy (not exactly rank 3).
        for i in 0..n {
            for j in i + 1..n {
                let v = (d[(i, j)] * (1.0 + rng.gen_range(-0.02..0.02))).max(0.0);
                d[(i, j)] = v;
                d[(j, i)] = v;
            }
        }
        // A loss invariant to the embedding's sign and rotation: Σ W_ij (P_i · P_j).
        let wm = DMatrix::<f64>::from_fn(n, n, |_, _| rng.gen_range(-1.0..1.0));
        let f = |d: &DMatrix<f64>| -> f64 {
            let mut p = vec![Point3::origin(); n];
            mds_forward(d, &mut p);
            let mut s = 0.0;
            for i in 0..n {
                for j in 0..n {
                    s += wm[(i, j)] * p[i].coords.dot(&p[j].coords);
                }
            }
            s
        };
        let mut p = vec![Point3::origin(); n];
        let tape = mds_forward(&d, &mut p);
        let gp: Vec<Vector3<f64>> = (0..n)
            .map(|i| {
                (0..n).fold(Vector3::zeros(), |a, j| {
                    a + p[j].coords * (wm[(i, j)] + wm[(j, i)])
                })
            })
            .collect();
        let mut gd = DMatrix::zeros(0, 0);
        mds_backward(&tape, &gp, &mut gd);
        let h = 1e-6;
        for i in 0..n {
            for j in i + 1..n {
                // D is symmetric: perturb both entries, compare with the sum of both partials.
                let mut dp = d.clone();
                let mut dm = d.clone();
                dp[(i, j)] += h;
                dp[(j, i)] += h;
                dm[(i, j)] -= h;
                dm[(j, i)] -= h;
                let fd = (f(&dp) - f(&dm)) / (2.0 * h);
                let an = gd[(i, j)] + gd[(j, i)];
                assert!(
                    (fd - an).abs() < 1e-4 * (1.0 + fd.abs()),
                    "({i},{j}): analytic {an} fd {fd}"
                );
            }
        }
    }
}

#[test]
fn composite_edm_to_angles_backward_matches_finite_differences() {
    let (model, ps) = panda();
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    for _ in 0..10 {
        let pts = random_points(&ps, &model, &mut rng, 0.0);
        let mut d = DMatrix::zeros(0, 0);
        edm_from_points(&pts, &mut d);
        let n = d.nrows();
        for i in 0..n {
            for j in i + 1..n {
                let v = (d[(i, j)] + rng.gen_range(-0.003..0.003)).max(0.0);
                d[(i, j)] = v;
                d[(j, i)] = v;
            }
        }
        let w: Vec<f64> = (0..ps.joints_in_set())
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let f = |d: &DMatrix<f64>| -> f64 {
            let mut p = vec![Point3::origin(); n];
            mds_forward(d, &mut p);
            let mut tape = IkTape::default();
            let a = ik_forward(&ps, &p, &mut tape);
            a.iter().zip(&w).map(|(x, y)| x * y).sum()
        };
        let mut p = vec![Point3::origin(); n];
        let mtape = mds_forward(&d, &mut p);
        let mut itape = IkTape::default();
        ik_forward(&ps, &p, &mut itape);
        let mut gp = vec![Vector3::zeros(); n];
        ik_backward(&ps, &itape, &w, &mut gp);
        let mut gd = DMatrix::zeros(0, 0);
        mds_backward(&mtape, &gp, &mut gd);
        let h = 1e-7;
        for i in 0..n {
            for j in i + 1..n {
                let mut dp = d.clone();
                let mut dm = d.clone();
                dp[(i, j)] += h;
                dp[(j, i)] += h;
                dm[(i, j)] -= h;
                dm[(j, i)] -= h;
                let fd = (f(&dp) - f(&dm)) / (2.0 * h);
                let an = gd[(i, j)] + gd[(j, i)];
                assert!(
                    (fd - an).abs() < 1e-3 * (1.0 + fd.abs()),
                    "({i},{j}): analytic {an} fd {fd}"
                );
            }
        }
    }
}
