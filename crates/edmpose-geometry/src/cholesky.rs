//! The damped normal-equation solve every Levenberg–Marquardt loop runs, `(H + λ·(diag H +
//! floor))·x = −g`, on the stack for the small systems the project has (up to
//! [`MAX_FIXED`] parameters: a camera pose's six, a chain's joints, both together).
//!
//! It does nalgebra's `Cholesky::new` and `solve_mut` operation for operation (the same
//! column updates, square roots, divisions and dot-product order), so the step is the same
//! bits; but sized at compile time, where nalgebra's generic loops over column views are
//! not unrolled: a 6×6 solve takes about half the time here (README, "Speed: before and
//! after", twenty-third session). Only the lower triangle of `H` is read, as nalgebra's.

/// The largest system solved on the stack; larger ones return `None` (the caller falls back
/// to nalgebra, which gives the same bits).
pub const MAX_FIXED: usize = 16;

/// `step = −(H + λ·(diag H + floor))⁻¹·g` for the `n × n` symmetric `h` (column-major,
/// `n·n` long; its lower triangle is read), by Cholesky: `Some(true)` with `step` written,
/// `Some(false)` where the damped matrix is not positive definite (a pivot zero, negative or
/// NaN; `step` unspecified), `None` when `n` is 0 or above [`MAX_FIXED`] (nothing written).
///
/// # Panics
/// When `h`, `g` or `step` is shorter than `n·n`, `n`, `n`.
pub fn damped_solve(
    n: usize,
    h: &[f64],
    g: &[f64],
    lambda: f64,
    floor: f64,
    step: &mut [f64],
) -> Option<bool> {
    macro_rules! dispatch {
        ($($k:literal)*) => {
            match n {
                $($k => Some(damped_solve_fixed::<$k>(h, g, lambda, floor, step)),)*
                _ => None,
            }
        };
    }
    dispatch!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16)
}

/// [`damped_solve`] at a size known at compile time (`N ≥ 1`): `true` with `step` written,
/// `false` where the damped matrix is not positive definite.
///
/// # Panics
/// When `h`, `g` or `step` is shorter than `N·N`, `N`, `N`.
#[inline(always)]
pub fn damped_solve_fixed<const N: usize>(
    h: &[f64],
    g: &[f64],
    lambda: f64,
    floor: f64,
    step: &mut [f64],
) -> bool {
    let h = &h[..N * N];
    // `a[c][r]`: column c, row r, as nalgebra stores it.
    let mut a = [[0.0f64; N]; N];
    for (c, col) in a.iter_mut().enumerate() {
        col.copy_from_slice(&h[c * N..c * N + N]);
    }
    for (k, col) in a.iter_mut().enumerate() {
        col[k] += lambda * (h[k * N + k] + floor);
    }
    let mut b = [0.0f64; N];
    for (v, x) in b.iter_mut().zip(&g[..N]) {
        *v = -*x;
    }
    if !cholesky_solve(&mut a, &mut b) {
        return false;
    }
    step[..N].copy_from_slice(&b);
    true
}

/// Factor `a` (lower triangle) as `L·Lᵀ` in place and solve `L·Lᵀ·x = b` into `b`, as
/// nalgebra does: column `j` gets `−L[j][k]·L[·][k]` added for each `k < j` (its `axpy`,
/// `y + α·x`: addition commutes exactly), then its pivot's square root and the division of the rest by it; the forward
/// substitution divides by the pivot and subtracts down the column, the backward one divides
/// `b[i] − dot` by it, the dot product summed as nalgebra's `dotx` sums a column view (eight
/// interleaved accumulators per block of eight, then the rest in order).
#[inline(always)]
fn cholesky_solve<const N: usize>(a: &mut [[f64; N]; N], b: &mut [f64; N]) -> bool {
    for j in 0..N {
        for k in 0..j {
            let factor = -a[k][j];
            let (done, rest) = a.split_at_mut(j);
            let col_k = &done[k];
            for r in j..N {
                rest[0][r] += factor * col_k[r];
            }
        }
        let diag = a[j][j];
        // nalgebra's `try_sqrt`: a zero pivot, or one not ≥ 0 (negative, NaN), fails.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if diag == 0.0 || !(diag >= 0.0) {
            return false;
        }
        let d = diag.sqrt();
        a[j][j] = d;
        for v in a[j][j + 1..].iter_mut() {
            *v /= d;
        }
    }
    for i in 0..N {
        let coeff = b[i] / a[i][i];
        b[i] = coeff;
        for r in i + 1..N {
            b[r] += -coeff * a[i][r];
        }
    }
    for i in (0..N).rev() {
        let len = N - i - 1;
        let mut dot = 0.0;
        let mut k = 0;
        if len >= 8 {
            let mut acc = [0.0f64; 8];
            while len - k >= 8 {
                for (t, s) in acc.iter_mut().enumerate() {
                    *s += a[i][i + 1 + k + t] * b[i + 1 + k + t];
                }
                k += 8;
            }
            dot += acc[0] + acc[4];
            dot += acc[1] + acc[5];
            dot += acc[2] + acc[6];
            dot += acc[3] + acc[7];
        }
        while k < len {
            dot += a[i][i + 1 + k] * b[i + 1 + k];
            k += 1;
        }
        b[i] = (b[i] - dot) / a[i][i];
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use proptest::prelude::*;

    /// nalgebra's damped solve, as the loops ran it before.
    fn reference(h: &DMatrix<f64>, g: &DVector<f64>, lambda: f64, floor: f64) -> Option<Vec<f64>> {
        let mut damped = h.clone();
        for k in 0..h.nrows() {
            damped[(k, k)] += lambda * (h[(k, k)] + floor);
        }
        let chol = damped.cholesky()?;
        let mut step = g.clone();
        step.scale_mut(-1.0);
        chol.solve_mut(&mut step);
        Some(step.iter().copied().collect())
    }

    proptest! {
        /// Every size, random normal equations (`JᵀJ` of a random Jacobian with more rows
        /// than columns, and of one with fewer: singular, positive definite only through
        /// the damping), random damping: the same bits as nalgebra, and the same verdict.
        #[test]
        fn the_solve_is_nalgebras_bit_for_bit(
            n in 1usize..=MAX_FIXED,
            rows_extra in 0usize..6,
            seed in any::<u64>(),
            lambda_exp in -9i32..3,
            short in any::<bool>(),
        ) {
            let mut s = seed | 1;
            let mut rnd = || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            };
            let rows = if short { n.saturating_sub(1).max(1) } else { n + rows_extra };
            let j = DMatrix::from_fn(rows, n, |_, _| rnd() * 300.0);
            let h = j.transpose() * &j;
            let g = DVector::from_fn(n, |_, _| rnd() * 50.0);
            let lambda = 10f64.powi(lambda_exp);
            let want = reference(&h, &g, lambda, 1e-6);
            let mut step = vec![f64::NAN; n];
            let got = damped_solve(n, h.as_slice(), g.as_slice(), lambda, 1e-6, &mut step);
            prop_assert_eq!(got, Some(want.is_some()));
            if let Some(want) = want {
                for (a, b) in step.iter().zip(&want) {
                    prop_assert_eq!(a.to_bits(), b.to_bits(), "{} vs {}", a, b);
                }
            }
        }
    }

    /// Not positive definite (a negative pivot, a NaN, a zero matrix with no floor): refused,
    /// as nalgebra refuses it; and no size outside the fixed range is taken.
    #[test]
    fn an_indefinite_system_is_refused_and_large_ones_are_left_to_nalgebra() {
        let h = [1.0, 2.0, 2.0, 1.0];
        let mut step = [0.0; 2];
        assert_eq!(
            damped_solve(2, &h, &[1.0, 1.0], 0.0, 0.0, &mut step),
            Some(false)
        );
        let h = [f64::NAN, 0.0, 0.0, 1.0];
        assert_eq!(
            damped_solve(2, &h, &[1.0, 1.0], 0.0, 0.0, &mut step),
            Some(false)
        );
        assert_eq!(
            damped_solve(2, &[0.0; 4], &[1.0, 1.0], 1.0, 0.0, &mut step),
            Some(false)
        );
        let h = [4.0, 0.0, 0.0, 9.0];
        assert_eq!(
            damped_solve(2, &h, &[8.0, 18.0], 0.0, 0.0, &mut step),
            Some(true)
        );
        assert_eq!(step, [-2.0, -2.0]);
        let big = vec![0.0; 17 * 17];
        let mut out = vec![0.0; 17];
        assert_eq!(
            damped_solve(17, &big, &out.clone(), 1.0, 1.0, &mut out),
            None
        );
        assert_eq!(damped_solve(0, &[], &[], 1.0, 1.0, &mut []), None);
    }
}
