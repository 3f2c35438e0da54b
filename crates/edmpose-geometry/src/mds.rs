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
/// allocates nothing (the eigendecomposition is in place, since nalgebra's decomposition of
/// a dynamically sized matrix allocates its results).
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

/// Eigendecomposition of the symmetric `a` (destroyed: its first column is scratch):
/// eigenvalues into `values` (unsorted), unit eigenvectors into the columns of `vectors`
/// (same size as `a`). No allocation. Householder reduction to tridiagonal form, then the
/// implicit QL iteration (EISPACK's `tred2`/`tql2` as in JAMA): about `4n³` flops with no
/// sweeps to converge, several times cheaper than cyclic Jacobi at the point set's sizes.
/// A matrix with a non-finite entry gives NaN eigenvalues.
pub fn symmetric_eigen_in_place(
    a: &mut DMatrix<f64>,
    vectors: &mut DMatrix<f64>,
    values: &mut [f64],
) {
    let n = a.nrows();
    assert_eq!(a.shape(), (n, n));
    assert_eq!(vectors.shape(), (n, n));
    assert_eq!(values.len(), n);
    if n == 0 {
        return;
    }
    if a.iter().any(|x| !x.is_finite()) {
        values.fill(f64::NAN);
        vectors.fill_with_identity();
        return;
    }
    vectors.copy_from(a);
    let e = &mut a.as_mut_slice()[..n];
    tridiagonalize(vectors, values, e);
    tridiagonal_ql(vectors, values, e);
}

/// Householder reduction of the symmetric `v` to tridiagonal form (JAMA's `tred2`):
/// the diagonal into `d`, the subdiagonal into `e[1..]`, the orthogonal transformation
/// accumulated into `v`.
#[allow(clippy::many_single_char_names)]
fn tridiagonalize(v: &mut DMatrix<f64>, d: &mut [f64], e: &mut [f64]) {
    let n = d.len();
    for j in 0..n {
        d[j] = v[(n - 1, j)];
    }
    for i in (1..n).rev() {
        let mut scale = 0.0;
        let mut h = 0.0;
        for x in &d[..i] {
            scale += x.abs();
        }
        if scale == 0.0 {
            e[i] = d[i - 1];
            for j in 0..i {
                d[j] = v[(i - 1, j)];
                v[(i, j)] = 0.0;
                v[(j, i)] = 0.0;
            }
        } else {
            for x in &mut d[..i] {
                *x /= scale;
                h += *x * *x;
            }
            let mut f = d[i - 1];
            let mut g = h.sqrt();
            if f > 0.0 {
                g = -g;
            }
            e[i] = scale * g;
            h -= f * g;
            d[i - 1] = f - g;
            e[..i].fill(0.0);
            for j in 0..i {
                f = d[j];
                v[(j, i)] = f;
                g = e[j] + v[(j, j)] * f;
                for k in j + 1..i {
                    g += v[(k, j)] * d[k];
                    e[k] += v[(k, j)] * f;
                }
                e[j] = g;
            }
            f = 0.0;
            for j in 0..i {
                e[j] /= h;
                f += e[j] * d[j];
            }
            let hh = f / (h + h);
            for j in 0..i {
                e[j] -= hh * d[j];
            }
            for j in 0..i {
                f = d[j];
                g = e[j];
                for k in j..i {
                    v[(k, j)] -= f * e[k] + g * d[k];
                }
                d[j] = v[(i - 1, j)];
                v[(i, j)] = 0.0;
            }
        }
        d[i] = h;
    }
    // Accumulate the transformations.
    for i in 0..n - 1 {
        v[(n - 1, i)] = v[(i, i)];
        v[(i, i)] = 1.0;
        let h = d[i + 1];
        if h != 0.0 {
            for k in 0..=i {
                d[k] = v[(k, i + 1)] / h;
            }
            for j in 0..=i {
                let mut g = 0.0;
                for k in 0..=i {
                    g += v[(k, i + 1)] * v[(k, j)];
                }
                for k in 0..=i {
                    v[(k, j)] -= g * d[k];
                }
            }
        }
        for k in 0..=i {
            v[(k, i + 1)] = 0.0;
        }
    }
    for j in 0..n {
        d[j] = v[(n - 1, j)];
        v[(n - 1, j)] = 0.0;
    }
    v[(n - 1, n - 1)] = 1.0;
    e[0] = 0.0;
}

/// The implicit QL iteration on the tridiagonal `(d, e)` from [`tridiagonalize`] (JAMA's
/// `tql2`): eigenvalues into `d`, the rotations applied to `v`'s columns. At most 60
/// iterations per eigenvalue (about 2 on average).
#[allow(clippy::many_single_char_names)]
fn tridiagonal_ql(v: &mut DMatrix<f64>, d: &mut [f64], e: &mut [f64]) {
    let n = d.len();
    for i in 1..n {
        e[i - 1] = e[i];
    }
    e[n - 1] = 0.0;
    let mut f = 0.0;
    let mut tst1: f64 = 0.0;
    let eps = f64::EPSILON;
    for l in 0..n {
        tst1 = tst1.max(d[l].abs() + e[l].abs());
        // e[n − 1] is 0, so this stops by n − 1.
        let mut m = l;
        while m + 1 < n && e[m].abs() > eps * tst1 {
            m += 1;
        }
        if m > l {
            for _ in 0..60 {
                let g = d[l];
                let mut p = (d[l + 1] - g) / (2.0 * e[l]);
                let mut r = hypot(p, 1.0);
                if p < 0.0 {
                    r = -r;
                }
                d[l] = e[l] / (p + r);
                d[l + 1] = e[l] * (p + r);
                let dl1 = d[l + 1];
                let h = g - d[l];
                for x in &mut d[l + 2..] {
                    *x -= h;
                }
                f += h;
                p = d[m];
                let (mut c, mut c2, mut c3) = (1.0, 1.0, 1.0);
                let el1 = e[l + 1];
                let (mut s, mut s2) = (0.0, 0.0);
                for i in (l..m).rev() {
                    c3 = c2;
                    c2 = c;
                    s2 = s;
                    let g = c * e[i];
                    let h = c * p;
                    r = hypot(p, e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    for k in 0..n {
                        let h = v[(k, i + 1)];
                        v[(k, i + 1)] = s * v[(k, i)] + c * h;
                        v[(k, i)] = c * v[(k, i)] - s * h;
                    }
                }
                p = -s * s2 * c3 * el1 * e[l] / dl1;
                e[l] = s * p;
                d[l] = c * p;
                if e[l].abs() <= eps * tst1 {
                    break;
                }
            }
        }
        d[l] += f;
        e[l] = 0.0;
    }
}

/// `√(a² + b²)`: the plain formula where it neither overflows nor underflows (libm's
/// careful `hypot` was a fifth of the decomposition's time), `f64::hypot` elsewhere.
#[inline]
fn hypot(a: f64, b: f64) -> f64 {
    let s = a * a + b * b;
    if s.is_finite() && s > 1e-290 {
        s.sqrt()
    } else {
        a.hypot(b)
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
        /// The in-place decomposition reconstructs the matrix, has orthonormal vectors and
        /// matches nalgebra's eigenvalues (also for low-rank Gram-like matrices, the MDS case).
        #[test]
        fn eigen_matches_nalgebra(n in 1usize..20, seed in any::<u64>(), rank in 0usize..4) {
            let mut x = seed | 1;
            let mut next = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            };
            let b = DMatrix::from_fn(n, n, |_, _| next());
            let a = if rank == 0 {
                &b + b.transpose()
            } else {
                let c = b.columns(0, rank.min(n)).into_owned();
                &c * c.transpose()
            };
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
