//! Classical multidimensional scaling (METHOD.md §3).

use nalgebra::{DMatrix, Point3, SymmetricEigen};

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
    let n = d.nrows();
    assert_eq!(out.len(), n);
    let g = gram_from_edm(d);
    let eig = SymmetricEigen::new(g);
    let order = top3(eig.eigenvalues.as_slice());
    for (i, p) in out.iter_mut().enumerate() {
        let mut c = [0.0; 3];
        for (k, &e) in order.iter().enumerate() {
            if e == usize::MAX {
                continue; // fewer than three points
            }
            let lambda = eig.eigenvalues[e].max(0.0);
            c[k] = eig.eigenvectors[(i, e)] * lambda.sqrt();
        }
        *p = Point3::new(c[0], c[1], c[2]);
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
