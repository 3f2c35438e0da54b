//! Camera-independent regressor input from 2D keypoints.
//!
//! Pixels are mapped to normalised image coordinates with the intrinsics (so one model serves
//! any camera), centred on the present keypoints and divided by their RMS radius (so the
//! robot's distance does not matter). Then:
//! - [`FeatureKind::Paper`]: the squared 2D EDM's strict upper triangle (21 values for 7
//!   keypoints), as the paper;
//! - [`FeatureKind::Chiral`]: the same plus the signed area of every keypoint triangle (35 for
//!   7), which a mirror image flips.
//!
//! Both end with one presence flag per keypoint; entries that involve a missing keypoint are 0.

use edmpose_geometry::PinholeIntrinsics;
use nalgebra::Vector2;

/// Which features the regressor reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FeatureKind {
    Paper,
    Chiral,
}

impl FeatureKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            FeatureKind::Paper => "paper",
            FeatureKind::Chiral => "chiral",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "paper" => Some(Self::Paper),
            "chiral" => Some(Self::Chiral),
            _ => None,
        }
    }

    /// Length of the feature vector for `k` keypoints.
    pub fn len(&self, k: usize) -> usize {
        let pairs = k * (k - 1) / 2;
        let triangles = k * (k - 1) * (k - 2) / 6;
        match self {
            FeatureKind::Paper => pairs + k,
            FeatureKind::Chiral => pairs + triangles + k,
        }
    }
}

/// Fewest keypoints the regressor and PnP accept.
pub const MIN_KEYPOINTS: usize = 4;

/// Why features could not be computed.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum FeatureError {
    #[error(
        "only {present} of {total} keypoints are present; at least {MIN_KEYPOINTS} are needed"
    )]
    TooFewKeypoints { present: usize, total: usize },
    #[error("the present keypoints coincide in the image")]
    Degenerate,
    #[error("feature buffer has length {got}, expected {expected}")]
    BufferSize { got: usize, expected: usize },
}

/// Compute features into `out` (length `kind.len(pixels.len())`). `None` marks a missing
/// keypoint.
pub fn compute_features(
    kind: FeatureKind,
    pixels: &[Option<Vector2<f64>>],
    intrinsics: &PinholeIntrinsics,
    out: &mut [f32],
) -> Result<(), FeatureError> {
    let k = pixels.len();
    if out.len() != kind.len(k) {
        return Err(FeatureError::BufferSize {
            got: out.len(),
            expected: kind.len(k),
        });
    }
    let present = pixels.iter().filter(|p| p.is_some()).count();
    if present < MIN_KEYPOINTS {
        return Err(FeatureError::TooFewKeypoints { present, total: k });
    }
    // Normalised coordinates, centred and scaled over the present keypoints.
    let mut centre = Vector2::zeros();
    for p in pixels.iter().flatten() {
        centre += intrinsics.normalize(p);
    }
    centre /= present as f64;
    let mut r2 = 0.0;
    for p in pixels.iter().flatten() {
        r2 += (intrinsics.normalize(p) - centre).norm_squared();
    }
    let scale2 = r2 / present as f64;
    if scale2.is_nan() || scale2 <= 1e-18 {
        return Err(FeatureError::Degenerate);
    }
    let inv = 1.0 / scale2.sqrt();
    let pt = |i: usize| pixels[i].map(|p| (intrinsics.normalize(&p) - centre) * inv);
    let mut o = 0;
    for i in 0..k {
        for j in i + 1..k {
            out[o] = match (pt(i), pt(j)) {
                (Some(a), Some(b)) => (a - b).norm_squared() as f32,
                _ => 0.0,
            };
            o += 1;
        }
    }
    if kind == FeatureKind::Chiral {
        for i in 0..k {
            for j in i + 1..k {
                for l in j + 1..k {
                    out[o] = match (pt(i), pt(j), pt(l)) {
                        (Some(a), Some(b), Some(c)) => {
                            let (u, v) = (b - a, c - a);
                            (0.5 * (u.x * v.y - u.y * v.x)) as f32
                        }
                        _ => 0.0,
                    };
                    o += 1;
                }
            }
        }
    }
    for p in pixels {
        out[o] = if p.is_some() { 1.0 } else { 0.0 };
        o += 1;
    }
    Ok(())
}
