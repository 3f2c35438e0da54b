//! Analytic backward passes (reverse mode) of classical MDS and the IK layer, for training the
//! regressor with the angle loss back-propagated to the predicted EDM (METHOD.md §5).
//!
//! The IK layer differentiated here is the one [`crate::ik_layer_exact`] computes (base frame
//! used as read, no polar projection): a smooth function of the points almost everywhere.

use nalgebra::{DMatrix, Matrix3, Point3, SymmetricEigen, Vector3};

use crate::mds::{gram_from_edm, top3};
use crate::point_set::rz;
use crate::PointSetModel;

/// What the cMDS forward pass keeps for its backward pass.
#[derive(Debug, Clone)]
pub struct MdsTape {
    eigenvalues: Vec<f64>,
    eigenvectors: DMatrix<f64>,
    top: [usize; 3],
}

/// Classical MDS (as [`crate::classical_mds`]) keeping a tape for [`mds_backward`].
pub fn mds_forward(d: &DMatrix<f64>, points: &mut [Point3<f64>]) -> MdsTape {
    let eig = SymmetricEigen::new(gram_from_edm(d));
    let top = top3(eig.eigenvalues.as_slice());
    for (i, p) in points.iter_mut().enumerate() {
        let mut c = [0.0; 3];
        for (k, &e) in top.iter().enumerate() {
            c[k] = eig.eigenvectors[(i, e)] * eig.eigenvalues[e].max(0.0).sqrt();
        }
        *p = Point3::new(c[0], c[1], c[2]);
    }
    MdsTape {
        eigenvalues: eig.eigenvalues.as_slice().to_vec(),
        eigenvectors: eig.eigenvectors,
        top,
    }
}

/// Gradient of a loss with respect to the squared EDM `D` (full symmetric matrix; each
/// entry's own partial derivative) given its gradient with respect to the cMDS points.
///
/// With `G = UΛUᵀ`, `P = U₃Λ₃^{1/2}`: `∂λ_k = u_kᵀ∂G u_k`,
/// `∂u_k = Σ_{j≠k} u_j (u_jᵀ∂G u_k)/(λ_k − λ_j)`, and `G = −½JDJ`.
pub fn mds_backward(tape: &MdsTape, g_points: &[Vector3<f64>], g_d: &mut DMatrix<f64>) {
    let u = &tape.eigenvectors;
    let n = u.nrows();
    let mut g_g = DMatrix::<f64>::zeros(n, n);
    for (k, &e) in tape.top.iter().enumerate() {
        let lambda = tape.eigenvalues[e];
        if lambda <= 0.0 {
            continue; // clamped at zero: no gradient
        }
        let sl = lambda.sqrt();
        let uk = u.column(e);
        // g wrt u_k and λ_k.
        let gp: Vec<f64> = g_points.iter().map(|g| g[k]).collect();
        let gp = nalgebra::DVector::from_vec(gp);
        let g_lambda = gp.dot(&uk) / (2.0 * sl);
        let g_u = &gp * sl;
        g_g += (uk * uk.transpose()) * g_lambda;
        for j in 0..n {
            if j == e {
                continue;
            }
            let mut gap = lambda - tape.eigenvalues[j];
            if gap.abs() < 1e-12 {
                gap = 1e-12_f64.copysign(gap);
            }
            let uj = u.column(j);
            let coef = uj.dot(&g_u) / gap;
            g_g += (uj * uk.transpose()) * coef;
        }
    }
    let g_g = (&g_g + g_g.transpose()) * 0.5;
    // G = −½ J D J with J symmetric: ∂L/∂D = −½ J (∂L/∂G) J.
    let row_mean: Vec<f64> = (0..n).map(|i| g_g.row(i).sum() / n as f64).collect();
    let col_mean: Vec<f64> = (0..n).map(|j| g_g.column(j).sum() / n as f64).collect();
    let total: f64 = row_mean.iter().sum::<f64>() / n as f64;
    if g_d.shape() != (n, n) {
        *g_d = DMatrix::zeros(n, n);
    }
    for i in 0..n {
        for j in 0..n {
            g_d[(i, j)] = -0.5 * (g_g[(i, j)] - row_mean[i] - col_mean[j] + total);
        }
    }
}

/// One joint's step of the IK forward pass.
#[derive(Debug, Clone, Default)]
struct IkStep {
    frame_r: Matrix3<f64>,
    frame_o: Vector3<f64>,
    theta: f64,
    s: f64,
    c: f64,
    fp: Vector3<f64>,
    qn: Vector3<f64>,
    d: Vector3<f64>,
}

/// What the IK forward pass keeps for its backward pass.
#[derive(Debug, Clone, Default)]
pub struct IkTape {
    cols: [Vector3<f64>; 3],
    raw: [Vector3<f64>; 3],
    /// `w_k = P_k − p0`.
    w: Vec<Vector3<f64>>,
    /// Points in the base frame read from the points (`f_k = R_Bᵀ w_k`).
    f: Vec<Vector3<f64>>,
    steps: Vec<IkStep>,
}

/// The IK layer (as [`crate::ik_layer_exact`]) keeping a tape for [`ik_backward`].
pub fn ik_forward(model: &PointSetModel, points: &[Point3<f64>], tape: &mut IkTape) -> Vec<f64> {
    let p0 = points[0];
    let raw = [points[1] - p0, points[2] - p0, points[3] - p0];
    let cols = [raw[0].normalize(), -raw[1].normalize(), raw[2].normalize()];
    tape.raw = raw;
    tape.cols = cols;
    tape.w = points.iter().map(|p| p - p0).collect();
    tape.f = tape
        .w
        .iter()
        .map(|w| Vector3::new(cols[0].dot(w), cols[1].dot(w), cols[2].dot(w)))
        .collect();
    tape.steps.clear();
    let mut r = Matrix3::identity();
    let mut o = Vector3::zeros();
    let mut angles = Vec::with_capacity(model.joints_in_set());
    for (i, t) in model.t_rel().iter().enumerate() {
        let fp = tape.f[PointSetModel::origin_index(i)];
        let d = tape.f[PointSetModel::axis_index(i)] - fp;
        let qn = fp + d / d.norm();
        let a_p = r.transpose() * (fp - o);
        let a_q = r.transpose() * (qn - o);
        let m_p = t.translation.vector;
        let m_q = m_p + t.rotation * Vector3::z();
        let (mut s, mut c) = (0.0, 0.0);
        for (m, a) in [(m_p, a_p), (m_q, a_q)] {
            s += m.x * a.y - m.y * a.x;
            c += m.x * a.x + m.y * a.y;
        }
        let theta = s.atan2(c);
        tape.steps.push(IkStep {
            frame_r: r,
            frame_o: o,
            theta,
            s,
            c,
            fp,
            qn,
            d,
        });
        let step = rz(theta) * t;
        o += r * step.translation.vector;
        r *= step.rotation.to_rotation_matrix().into_inner();
        angles.push(theta);
    }
    angles
}

fn rz_matrix(theta: f64) -> Matrix3<f64> {
    let (s, c) = theta.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

fn rz_derivative(theta: f64) -> Matrix3<f64> {
    let (s, c) = theta.sin_cos();
    Matrix3::new(-s, -c, 0.0, c, -s, 0.0, 0.0, 0.0, 0.0)
}

/// Gradient with respect to the points given the gradient with respect to the angles.
pub fn ik_backward(
    model: &PointSetModel,
    tape: &IkTape,
    g_angles: &[f64],
    g_points: &mut [Vector3<f64>],
) {
    let n = tape.f.len();
    assert_eq!(g_points.len(), n);
    let mut g_f = vec![Vector3::zeros(); n];
    // Adjoint of the frame after the current step.
    let mut g_r = Matrix3::zeros();
    let mut g_o = Vector3::zeros();
    for i in (0..tape.steps.len()).rev() {
        let st = &tape.steps[i];
        let t = &model.t_rel()[i];
        let r_t = t.rotation.to_rotation_matrix().into_inner();
        let t_t = t.translation.vector;
        let rz_m = rz_matrix(st.theta);
        let drz = rz_derivative(st.theta);
        // Frame update: R' = R·Rz(θ)·R_t, o' = o + R·Rz(θ)·t_t.
        let mut g_theta = g_angles[i];
        g_theta += (g_r.component_mul(&(st.frame_r * drz * r_t))).sum();
        g_theta += g_o.dot(&(st.frame_r * drz * t_t));
        let mut g_r_prev = g_r * (rz_m * r_t).transpose() + g_o * (rz_m * t_t).transpose();
        let mut g_o_prev = g_o;
        // θ = atan2(s, c).
        let den = st.s * st.s + st.c * st.c;
        let (g_s, g_c) = if den > 0.0 {
            (g_theta * st.c / den, -g_theta * st.s / den)
        } else {
            (0.0, 0.0)
        };
        let m_p = t_t;
        let m_q = m_p + r_t * Vector3::z();
        let mut g_fp = Vector3::zeros();
        for (m, x, is_q) in [(m_p, st.fp, false), (m_q, st.qn, true)] {
            let g_a = Vector3::new(g_s * -m.y + g_c * m.x, g_s * m.x + g_c * m.y, 0.0);
            // a = Rᵀ(x − o).
            let g_x = st.frame_r * g_a;
            g_o_prev -= g_x;
            g_r_prev += (x - st.frame_o) * g_a.transpose();
            if is_q {
                // qn = fp + d/|d|, d = fq − fp.
                g_fp += g_x;
                let dn = st.d.norm();
                let u = st.d / dn;
                let g_d = (g_x - u * u.dot(&g_x)) / dn;
                g_f[PointSetModel::axis_index(i)] += g_d;
                g_fp -= g_d;
            } else {
                g_fp += g_x;
            }
        }
        g_f[PointSetModel::origin_index(i)] += g_fp;
        g_r = g_r_prev;
        g_o = g_o_prev;
    }
    // f_k = colsᵀ (P_k − p0).
    let mut g_cols = [Vector3::zeros(); 3];
    for g in g_points.iter_mut() {
        *g = Vector3::zeros();
    }
    for k in 0..n {
        let gf = g_f[k];
        if gf == Vector3::zeros() {
            continue;
        }
        // ∂f_j/∂col_j = w_k, ∂f/∂w_k = colsᵀ.
        let g_w = tape.cols[0] * gf.x + tape.cols[1] * gf.y + tape.cols[2] * gf.z;
        g_points[k] += g_w;
        g_points[0] -= g_w;
        let w = tape.w[k];
        for j in 0..3 {
            g_cols[j] += w * gf[j];
        }
    }
    // cols: x̂ = v1/|v1|, ŷ = −v2/|v2|, ẑ = v3/|v3|.
    for j in 0..3 {
        let v = tape.raw[j];
        let nv = v.norm();
        let e = v / nv;
        let g_e = if j == 1 { -g_cols[j] } else { g_cols[j] };
        let g_v = (g_e - e * e.dot(&g_e)) / nv;
        g_points[j + 1] += g_v;
        g_points[0] -= g_v;
    }
}
