//! Classical multidimensional scaling (METHOD.md §3).

use nalgebra::{DMatrix, Point3};

/// Embed a squared EDM in 3D: `G = −½·J·D·J`, the three largest eigenpairs of `G`
/// (eigenvalues clamped at 0, so small negative ones from noise do no harm),
/// `P = U₃·Λ₃^{1/2}`.
///
/// # Returns
/// Centred points in an arbitrary rotation, possibly reflected, one per row of `d`.
pub fn classical_mds(d: &DMatrix<f64>) -> Vec<Point3<f64>> {
    let mut out = vec![Point3::origin(); d.nrows()];
    classical_mds_into(d, &mut out);
    out
}

/// [`classical_mds`] into a caller's buffer (length `d.nrows()`).
pub fn classical_mds_into(d: &DMatrix<f64>, out: &mut [Point3<f64>]) {
    MdsWorkspace::default().embed(d, out);
}

/// Buffers of classical MDS: after the first embedding of a given size, [`Self::embed`]
/// allocates nothing (the eigendecomposition is an in-place cyclic Jacobi, since
/// nalgebra's decomposition of a dynamically sized matrix allocates its results).
#[derive(Debug, Clone, Default)]
pub struct MdsWorkspace {
    gram: DMatrix<f64>,
    vectors: DMatrix<f64>,
    values: Vec<f64>,
    row_mean: Vec<f64>,
}

impl MdsWorkspace {
    /// [`classical_mds`] of `d` into `out` (length `d.nrows()`).
    pub fn embed(&mut self, d: &DMatrix<f64>, out: &mut [Point3<f64>]) {
        let n = d.nrows();
        assert_eq!(out.len(), n);
        if self.gram.shape() != (n, n) {
            self.gram = DMatrix::zeros(n, n);
            self.vectors = DMatrix::zeros(n, n);
        }
        self.row_mean.clear();
        self.row_mean
            .extend((0..n).map(|i| d.row(i).sum() / n as f64));
        let total: f64 = self.row_mean.iter().sum::<f64>() / n as f64;
        for j in 0..n {
            for i in 0..n {
                self.gram[(i, j)] =
                    -0.5 * (d[(i, j)] - self.row_mean[i] - self.row_mean[j] + total);
            }
        }
        self.values.resize(n, 0.0);
        symmetric_eigen_in_place(&mut self.gram, &mut self.vectors, &mut self.values);
        let order = top3(&self.values);
        for (i, p) in out.iter_mut().enumerate() {
            let mut c = [0.0; 3];
            for (k, &e) in order.iter().enumerate() {
                if e == usize::MAX {
                    continue; // fewer than three points
                }
                let lambda = self.values[e].max(0.0);
                c[k] = self.vectors[(i, e)] * lambda.sqrt();
            }
            *p = Point3::new(c[0], c[1], c[2]);
        }
    }
}

/// Eigendecomposition of the symmetric `a` (destroyed) by cyclic Jacobi rotations:
/// eigenvalues into `values` (unsorted), unit eigenvectors into the columns of `vectors`
/// (same size as `a`). No allocation. Converges quadratically; stops when the off-diagonal
/// mass is below `1e-30` of the matrix's, or after 100 sweeps.
pub fn symmetric_eigen_in_place(
    a: &mut DMatrix<f64>,
    vectors: &mut DMatrix<f64>,
    values: &mut [f64],
) {
    let n = a.nrows();
    assert_eq!(a.shape(), (n, n));
    assert_eq!(vectors.shape(), (n, n));
    assert_eq!(values.len(), n);
    vectors.fill_with_identity();
    let total: f64 = a.iter().map(|v| v * v).sum();
    for _ in 0..100 {
        let mut off = 0.0;
        for q in 0..n {
            for p in 0..q {
                off += a[(p, q)] * a[(p, q)];
            }
        }
        if off <= 1e-30 * total || off == 0.0 {
            break;
        }
        for q in 1..n {
            for p in 0..q {
                let apq = a[(p, q)];
                if apq == 0.0 {
                    continue;
                }
                // The rotation in the (p, q) plane that zeroes a_pq (Numerical Recipes §11.1).
                let theta = (a[(q, q)] - a[(p, p)]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[(k, p)], a[(k, q)]);
                    a[(k, p)] = c * akp - s * akq;
                    a[(k, q)] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[(p, k)], a[(q, k)]);
                    a[(p, k)] = c * apk - s * aqk;
                    a[(q, k)] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (vectors[(k, p)], vectors[(k, q)]);
                    vectors[(k, p)] = c * vkp - s * vkq;
                    vectors[(k, q)] = s * vkp + c * vkq;
                }
            }
        }
    }
    for (i, v) in values.iter_mut().enumerate() {
        *v = a[(i, i)];
    }
}

/// The centred Gram matrix `−½·J·D·J` of a squared EDM.
pub fn gram_from_edm(d: &DMatrix<f64>) -> DMatrix<f64> {
    let n = d.nrows();
    let row_mean: Vec<f64> = (0..n).map(|i| d.row(i).sum() / n as f64).collect();
    let total: f64 = row_mean.iter().sum::<f64>() / n as f64;
    DMatrix::from_fn(n, n, |i, j| {
        -0.5 * (d[(i, j)] - row_mean[i] - row_mean[j] + total)
    })
}

/// Indices of the three largest values, largest first.
pub fn top3(values: &[f64]) -> [usize; 3] {
    let mut idx = [usize::MAX; 3];
    for (i, &v) in values.iter().enumerate() {
        for k in 0..3 {
            if idx[k] == usize::MAX || v > values[idx[k]] {
                for m in (k + 1..3).rev() {
                    idx[m] = idx[m - 1];
                }
                idx[k] = i;
                break;
            }
        }
    }
    idx
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// The Jacobi decomposition reconstructs the matrix and matches nalgebra's
        /// eigenvalues.
        #[test]
        fn jacobi_matches_nalgebra(n in 1usize..16, seed in any::<u64>()) {
            let mut x = seed | 1;
            let mut next = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            };
            let b = DMatrix::from_fn(n, n, |_, _| next());
            let a = &b + b.transpose();
            let mut work = a.clone();
            let mut v = DMatrix::zeros(n, n);
            let mut values = vec![0.0; n];
            symmetric_eigen_in_place(&mut work, &mut v, &mut values);
            let rebuilt = &v * DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(&values)) * v.transpose();
            prop_assert!((rebuilt - &a).norm() < 1e-9 * (1.0 + a.norm()));
            prop_assert!((v.transpose() * &v - DMatrix::identity(n, n)).norm() < 1e-9);
            let mut ours = values.clone();
            ours.sort_by(f64::total_cmp);
            let mut theirs: Vec<f64> = a.clone().symmetric_eigen().eigenvalues.iter().copied().collect();
            theirs.sort_by(f64::total_cmp);
            for (o, t) in ours.iter().zip(&theirs) {
                prop_assert!((o - t).abs() < 1e-9 * (1.0 + a.norm()), "{o} vs {t}");
            }
        }
    }
}
