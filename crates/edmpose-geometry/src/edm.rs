//! Squared Euclidean distance matrices and their upper-triangle packing (METHOD.md §2).

use nalgebra::{DMatrix, Point3};

/// The squared EDM of `points`, written into `d` (resized if needed).
pub fn edm_from_points(points: &[Point3<f64>], d: &mut DMatrix<f64>) {
    let n = points.len();
    if d.shape() != (n, n) {
        *d = DMatrix::zeros(n, n);
    }
    for i in 0..n {
        d[(i, i)] = 0.0;
        for j in i + 1..n {
            let v = (points[i] - points[j]).norm_squared();
            d[(i, j)] = v;
            d[(j, i)] = v;
        }
    }
}

/// Number of strictly-upper-triangle entries of an `n × n` matrix.
pub fn packed_len(n: usize) -> usize {
    n * (n.saturating_sub(1)) / 2
}

/// Side `n` of the matrix whose strict upper triangle has `len` entries, if any.
pub fn side_from_packed_len(len: usize) -> Option<usize> {
    let n = ((1.0 + (1.0 + 8.0 * len as f64).sqrt()) / 2.0).round() as usize;
    (packed_len(n) == len).then_some(n)
}

/// Strict upper triangle of `d`, row-major, into `packed` (length `n(n−1)/2`).
pub fn pack_upper(d: &DMatrix<f64>, packed: &mut [f64]) {
    let n = d.nrows();
    assert_eq!(packed.len(), packed_len(n), "packed length");
    let mut k = 0;
    for i in 0..n {
        for j in i + 1..n {
            packed[k] = d[(i, j)];
            k += 1;
        }
    }
}

/// The symmetric, zero-diagonal matrix whose strict upper triangle is `packed`.
pub fn unpack_upper(packed: &[f64], d: &mut DMatrix<f64>) {
    let n = side_from_packed_len(packed.len()).expect("packed length is n(n-1)/2");
    if d.shape() != (n, n) {
        *d = DMatrix::zeros(n, n);
    }
    let mut k = 0;
    for i in 0..n {
        d[(i, i)] = 0.0;
        for j in i + 1..n {
            d[(i, j)] = packed[k];
            d[(j, i)] = packed[k];
            k += 1;
        }
    }
}
