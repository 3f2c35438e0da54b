//! Pose recovery: PnP (camera pose from 3D points and their pixels) and the rigid fit of two
//! point sets (Kabsch, no reflection).

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, SMatrix, SVector, Translation3, UnitQuaternion,
    Vector2, Vector3, Vector6,
};

use crate::PinholeIntrinsics;

/// Why a pose could not be recovered.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum PoseError {
    #[error("PnP needs at least 4 point–pixel pairs, got {0}")]
    TooFewPoints(usize),
    #[error("{points} points but {pixels} pixels")]
    CountMismatch { points: usize, pixels: usize },
    #[error("a point or pixel is not finite")]
    NonFinite,
    #[error("the points are degenerate (collinear or coincident)")]
    Degenerate,
}

/// A PnP result.
#[derive(Debug, Clone, Copy)]
pub struct PnpSolution {
    pub camera_from_base: Isometry3<f64>,
    /// Root-mean-square reprojection error, pixels.
    pub rms_px: f64,
}

fn check_inputs(points: &[Point3<f64>], pixels: &[Vector2<f64>]) -> Result<(), PoseError> {
    if points.len() != pixels.len() {
        return Err(PoseError::CountMismatch {
            points: points.len(),
            pixels: pixels.len(),
        });
    }
    if points.len() < 4 {
        return Err(PoseError::TooFewPoints(points.len()));
    }
    if points
        .iter()
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
        || pixels.iter().any(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(PoseError::NonFinite);
    }
    Ok(())
}

/// `camera_from_base` from points in the base frame and their pixels under `intrinsics`.
///
/// Initial pose from a normalised DLT (non-planar points), a plane homography (near-planar
/// points), or several rotation starts (otherwise), then Levenberg–Marquardt on the pixel
/// reprojection error.
///
/// # Errors
/// Fewer than 4 pairs, mismatched counts, non-finite values, degenerate points.
pub fn solve_pnp(
    points_in_base: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    intrinsics: &PinholeIntrinsics,
) -> Result<PnpSolution, PoseError> {
    check_inputs(points_in_base, pixels)?;
    // Normalised image coordinates, computed where used (no buffer: PnP allocates nothing).
    let normalized = Normalized { pixels, intrinsics };
    let (centroid, starts) = closed_form_starts(points_in_base, &normalized)?;
    let mut best: Option<PnpSolution> = None;
    let consider = |best: &mut Option<PnpSolution>, start: Isometry3<f64>, iterations: usize| {
        let s = refine_pnp(start, points_in_base, pixels, intrinsics, iterations);
        if best.is_none_or(|b| s.rms_px < b.rms_px) {
            *best = Some(s);
        }
    };
    for s in starts.iter().flatten() {
        consider(&mut best, *s, 60);
    }
    // Multi-start fallback: when no closed form applied, it fitted badly, or there are too
    // few points for a well-conditioned closed form (4–5 points can have several solutions).
    let good = best.is_some_and(|b| b.rms_px < 0.02 * intrinsics.fx.max(intrinsics.fy));
    if !good || points_in_base.len() < 6 {
        // Every start a few steps, then the most promising few to convergence: most of the
        // 24 starts fall into the same few basins, and the few steps tell them apart.
        let mut scout = [(f64::INFINITY, Isometry3::identity()); 24];
        for (s, start) in
            scout
                .iter_mut()
                .zip(rotation_starts(points_in_base, &normalized, &centroid))
        {
            let t = refine_pnp(start, points_in_base, pixels, intrinsics, PNP_SCOUT_STEPS);
            *s = (t.rms_px, t.camera_from_base);
        }
        scout.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, start) in scout.iter().take(PNP_SCOUT_KEPT) {
            consider(&mut best, *start, 100);
        }
    }
    best.ok_or(PoseError::Degenerate)
}

/// The DLT's pose, then the homography's (either may be missing).
type ClosedFormStarts = [Option<Isometry3<f64>>; 2];

/// The closed-form starts of [`solve_pnp`]: the normalised DLT (non-planar points, at least
/// 6), else the plane homography; with the points' centroid.
fn closed_form_starts(
    points_in_base: &[Point3<f64>],
    normalized: &Normalized,
) -> Result<(Point3<f64>, ClosedFormStarts), PoseError> {
    let (centroid, axes, spread) = principal_axes(points_in_base);
    if spread[1] < 1e-9 * spread[0].max(1e-300) || spread[0] < 1e-18 {
        return Err(PoseError::Degenerate);
    }
    let mut starts: [Option<Isometry3<f64>>; 2] = [None, None];
    let planar = spread[2] < 1e-4 * spread[0];
    if !planar && points_in_base.len() >= 6 {
        starts[0] = dlt_pose(points_in_base, normalized);
    }
    if planar || starts[0].is_none() {
        starts[1] = homography_pose(points_in_base, normalized, &centroid, &axes);
    }
    Ok((centroid, starts))
}

/// A cheap pose for a *start* of a joint-and-pose fit: [`solve_pnp`]'s closed form alone
/// (no multi-start fallback), refined at most `iterations` steps. Where the points are a
/// hypothesis rather than the truth (a configuration chosen to explore, whose keypoints do
/// not match the pixels), no pose reprojects them well and the fallback's 24 rotation starts
/// (about 200 Levenberg–Marquardt steps) buy nothing the fit that follows, which moves the
/// pose too, does not redo; this costs one solve.
///
/// # Errors
/// As [`solve_pnp`]; also [`PoseError::Degenerate`] where no closed form applies.
pub fn solve_pnp_closed_form(
    points_in_base: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    intrinsics: &PinholeIntrinsics,
    iterations: usize,
) -> Result<PnpSolution, PoseError> {
    check_inputs(points_in_base, pixels)?;
    let normalized = Normalized { pixels, intrinsics };
    let (_, starts) = closed_form_starts(points_in_base, &normalized)?;
    let start = starts
        .into_iter()
        .flatten()
        .next()
        .ok_or(PoseError::Degenerate)?;
    Ok(refine_pnp(
        start,
        points_in_base,
        pixels,
        intrinsics,
        iterations,
    ))
}

/// The multi-start fallback's scouting: every start this many steps, then the best
/// [`PNP_SCOUT_KEPT`] to convergence.
const PNP_SCOUT_STEPS: usize = 6;
const PNP_SCOUT_KEPT: usize = 4;

/// Up to this many points, [`refine_pnp`] keeps the camera-frame points of its cost for the
/// next Jacobian (a robot's keypoints are 6–20).
const PNP_CACHED_POINTS: usize = 32;

/// A PnP step this small ends [`refine_pnp`] (a millionth of a pixel for a point a metre
/// away at a focal length of 1000 px): what remains is rounding.
pub const PNP_STEP_TOL: f64 = 1e-10;

/// Levenberg–Marquardt on the pixel reprojection error from `initial`, at most `iterations`
/// steps (left-multiplied twist updates; a step is taken only if it lowers the error), done
/// once a step moves the pose by less than [`PNP_STEP_TOL`] (radians and metres, in norm) or
/// lowers the error by less than a part in 1e10, or no step lowers it.
pub fn refine_pnp(
    initial: Isometry3<f64>,
    points_in_base: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    intrinsics: &PinholeIntrinsics,
    iterations: usize,
) -> PnpSolution {
    // The points in the camera frame at the current pose, kept from its cost for the next
    // Jacobian (the same products: the pose is the same), when there are few enough.
    let cached = points_in_base.len() <= PNP_CACHED_POINTS;
    let mut at_pose = [Point3::origin(); PNP_CACHED_POINTS];
    let mut at_trial = [Point3::origin(); PNP_CACHED_POINTS];
    let cost = |t: &Isometry3<f64>, keep: &mut [Point3<f64>; PNP_CACHED_POINTS]| -> f64 {
        points_in_base
            .iter()
            .zip(pixels)
            .enumerate()
            .map(|(k, (x, u))| {
                let p = t * x;
                if cached {
                    keep[k] = p;
                }
                if p.z <= 1e-9 {
                    1e12
                } else {
                    (intrinsics.project(&p) - u).norm_squared()
                }
            })
            .sum()
    };
    let mut pose = initial;
    let mut current = cost(&pose, &mut at_pose);
    // The project's damping schedule (uncapped growth: a rejected step damps 10× more until
    // one lowers the cost); the 6×6 system is solved on the stack ([`crate::cholesky`]).
    let mut damping = crate::keypoint_fit::Damping::new(1e-3, 0.3, 10.0, 1e-9, f64::INFINITY);
    for _ in 0..iterations {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for (k, (x, u)) in points_in_base.iter().zip(pixels).enumerate() {
            let p = if cached { at_pose[k] } else { pose * x };
            if p.z <= 1e-9 {
                continue;
            }
            let (proj, jp) = intrinsics.project_with_jacobian(&p);
            let r = proj - u;
            for row in 0..2 {
                // d(proj)/d(omega) = Jp·(−[p]×), d/dv = Jp.
                let a = Vector3::new(jp[row][0], jp[row][1], jp[row][2]);
                let j_omega = p.coords.cross(&a); // aᵀ(−[p]×) = (p × a)ᵀ
                let j = Vector6::new(j_omega.x, j_omega.y, j_omega.z, a.x, a.y, a.z);
                // JᵀJ's upper triangle (mirrored below after the sum: each entry is the same
                // products summed in the same order as the full outer product's).
                for c in 0..6 {
                    for k in 0..=c {
                        h[(k, c)] += j[k] * j[c];
                    }
                }
                g += j * r[row];
            }
        }
        for c in 0..6 {
            for k in c + 1..6 {
                h[(k, c)] = h[(c, k)];
            }
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut step = Vector6::<f64>::zeros();
            let solved = crate::cholesky::damped_solve_fixed::<6>(
                h.as_slice(),
                g.as_slice(),
                damping.lambda,
                1e-9,
                step.as_mut_slice(),
            );
            if !solved {
                damping.rejected();
                continue;
            }
            let candidate = twist_exp(&step) * pose;
            let c = cost(&candidate, &mut at_trial);
            if c < current {
                std::mem::swap(&mut at_pose, &mut at_trial);
                // Converged: the step is rounding, or lowers the error by a part in 1e10 (a
                // ten-thousandth of a pixel's worth on a fit a few pixels off).
                improved = step.norm() >= PNP_STEP_TOL && current - c > 1e-10 * current;
                pose = candidate;
                current = c;
                damping.accepted();
                break;
            }
            damping.rejected();
        }
        if !improved {
            break;
        }
    }
    PnpSolution {
        camera_from_base: pose,
        rms_px: (current / points_in_base.len() as f64).sqrt(),
    }
}

/// The rigid motion for a twist `(ω, v)` applied on the left: `p ↦ exp([ω]×)·p + v`.
pub fn twist_exp(xi: &Vector6<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xi[3], xi[4], xi[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(xi[0], xi[1], xi[2])),
    )
}

/// Centroid, principal axes (columns, right-handed, by decreasing spread) and the spreads
/// (eigenvalues of the covariance).
fn principal_axes(points: &[Point3<f64>]) -> (Point3<f64>, Matrix3<f64>, [f64; 3]) {
    let n = points.len() as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - c;
        cov += d * d.transpose();
    }
    cov /= n;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let e1: Vector3<f64> = eig.eigenvectors.column(order[0]).into();
    let e2: Vector3<f64> = eig.eigenvectors.column(order[1]).into();
    let e3 = e1.cross(&e2);
    (
        Point3::from(c),
        Matrix3::from_columns(&[e1, e2, e3]),
        order.map(|k| eig.eigenvalues[k].max(0.0)),
    )
}

fn rotation_from_scaled(m: &Matrix3<f64>) -> Option<(Rotation3<f64>, f64)> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut r = u * v_t;
    if r.determinant() < 0.0 {
        return None;
    }
    r = Rotation3::from_matrix(&r).into_inner();
    Some((
        Rotation3::from_matrix_unchecked(r),
        svd.singular_values.mean(),
    ))
}

/// The pixels' normalised image coordinates, one at a time.
struct Normalized<'a> {
    pixels: &'a [Vector2<f64>],
    intrinsics: &'a PinholeIntrinsics,
}

impl Normalized<'_> {
    fn iter(&self) -> impl Iterator<Item = Vector2<f64>> + '_ {
        self.pixels.iter().map(|p| self.intrinsics.normalize(p))
    }
}

/// Normalised direct linear transform (≥ 6 non-coplanar points): the null vector of `AᵀA`
/// (12 × 12, accumulated row by row on the stack).
fn dlt_pose(points: &[Point3<f64>], normalized: &Normalized) -> Option<Isometry3<f64>> {
    let n = points.len();
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n as f64;
    let sigma = (points
        .iter()
        .map(|p| (p.coords - c).norm_squared())
        .sum::<f64>()
        / n as f64)
        .sqrt()
        .max(1e-12);
    let mut ata = SMatrix::<f64, 12, 12>::zeros();
    for (p, x) in points.iter().zip(normalized.iter()) {
        let q = (p.coords - c) / sigma;
        let xh = [q.x, q.y, q.z, 1.0];
        let (mut r0, mut r1) = (SVector::<f64, 12>::zeros(), SVector::<f64, 12>::zeros());
        for j in 0..4 {
            r0[j] = xh[j];
            r0[8 + j] = -x.x * xh[j];
            r1[4 + j] = xh[j];
            r1[8 + j] = -x.y * xh[j];
        }
        ata += r0 * r0.transpose() + r1 * r1.transpose();
    }
    let eig = ata.symmetric_eigen();
    let k = eig.eigenvalues.imin();
    let v = eig.eigenvectors.column(k);
    let mut m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let mut p4 = Vector3::new(v[3], v[7], v[11]);
    if m.determinant() < 0.0 {
        m = -m;
        p4 = -p4;
    }
    let (r, s) = rotation_from_scaled(&m)?;
    if s < 1e-15 {
        return None;
    }
    // P' = [M' | p4'] acts on normalised points q = (X − c)/σ: undo it.
    let r_mat = r.into_inner();
    let t = p4 / s - r_mat * c;
    let pose = Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r_mat)),
    );
    let in_front = points.iter().filter(|p| (pose * *p).z > 0.0).count();
    (in_front * 2 > n).then_some(pose)
}

/// Plane homography (≥ 4 points near a plane): the null vector of `AᵀA` (9 × 9, on the
/// stack).
fn homography_pose(
    points: &[Point3<f64>],
    normalized: &Normalized,
    centroid: &Point3<f64>,
    axes: &Matrix3<f64>,
) -> Option<Isometry3<f64>> {
    let e1: Vector3<f64> = axes.column(0).into();
    let e2: Vector3<f64> = axes.column(1).into();
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (p, x) in points.iter().zip(normalized.iter()) {
        let d = p - centroid;
        let h = [d.dot(&e1), d.dot(&e2), 1.0];
        let (mut r0, mut r1) = (SVector::<f64, 9>::zeros(), SVector::<f64, 9>::zeros());
        for j in 0..3 {
            r0[j] = h[j];
            r0[6 + j] = -x.x * h[j];
            r1[3 + j] = h[j];
            r1[6 + j] = -x.y * h[j];
        }
        ata += r0 * r0.transpose() + r1 * r1.transpose();
    }
    let eig = ata.symmetric_eigen();
    let v = eig.eigenvectors.column(eig.eigenvalues.imin());
    let h1 = Vector3::new(v[0], v[3], v[6]);
    let h2 = Vector3::new(v[1], v[4], v[7]);
    let h3 = Vector3::new(v[2], v[5], v[8]);
    let mut lambda = 0.5 * (h1.norm() + h2.norm());
    if lambda < 1e-15 {
        return None;
    }
    if h3.z < 0.0 {
        lambda = -lambda;
    }
    let r1 = h1 / lambda;
    let r2 = h2 / lambda;
    let a_mat = Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]);
    let (ra, _) = rotation_from_scaled(&a_mat)?;
    let r = ra.into_inner() * axes.transpose();
    let t = h3 / lambda - r * centroid.coords;
    Some(Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    ))
}

/// A spread of starting poses: 24 orientations, each translated so the centroid sits on the
/// ray of the mean pixel at the depth the image spread suggests.
fn rotation_starts(
    points: &[Point3<f64>],
    normalized: &Normalized,
    centroid: &Point3<f64>,
) -> [Isometry3<f64>; 24] {
    let n = points.len() as f64;
    let mean_px = normalized.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let img_spread = (normalized
        .iter()
        .map(|p| (p - mean_px).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
        .max(1e-6);
    let obj_spread = (points
        .iter()
        .map(|p| (p - centroid).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    let depth = (obj_spread / img_spread).max(1e-3);
    let target = Vector3::new(mean_px.x * depth, mean_px.y * depth, depth);
    let mut starts = [Isometry3::identity(); 24];
    let dirs = [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        Vector3::z(),
        -Vector3::z(),
    ];
    for (u, up) in dirs.into_iter().enumerate() {
        for k in 0..4 {
            let base = UnitQuaternion::rotation_between(&Vector3::z(), &up).unwrap_or_else(|| {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            });
            let spin = UnitQuaternion::from_axis_angle(
                &Vector3::z_axis(),
                k as f64 * std::f64::consts::FRAC_PI_2,
            );
            let rot = base * spin;
            let t = target - rot * centroid.coords;
            starts[4 * u + k] = Isometry3::from_parts(Translation3::from(t), rot);
        }
    }
    starts
}

/// The rigid motion `T` (no reflection) minimising `Σ |T·from_k − to_k|²` (Kabsch).
///
/// # Errors
/// Mismatched counts, fewer than 3 points, non-finite values, or collinear points.
pub fn rigid_fit(from: &[Point3<f64>], to: &[Point3<f64>]) -> Result<Isometry3<f64>, PoseError> {
    if from.len() != to.len() {
        return Err(PoseError::CountMismatch {
            points: from.len(),
            pixels: to.len(),
        });
    }
    if from.len() < 3 {
        return Err(PoseError::TooFewPoints(from.len()));
    }
    if from
        .iter()
        .chain(to)
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(PoseError::NonFinite);
    }
    let n = from.len() as f64;
    let ca = from.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let cb = to.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut h = Matrix3::zeros();
    for (a, b) in from.iter().zip(to) {
        h += (a.coords - ca) * (b.coords - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(PoseError::Degenerate);
    };
    let s = &svd.singular_values;
    let mut sv = [s[0], s[1], s[2]];
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv[1] < 1e-12 * sv[0].max(1e-300) {
        return Err(PoseError::Degenerate);
    }
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let t = cb - r * ca;
    Ok(Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    ))
}
