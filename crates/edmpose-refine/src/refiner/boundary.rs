//! The observed mask's boundary offset. A segmentation network or a background plate draws
//! the robot a pixel or two too wide or too thin all round (the noisy dev sets model it:
//! boundaries eroded or dilated by up to 2 px); against such a mask every contour residual
//! carries the same offset, which the joints cannot absorb and which pulls the fit sideways
//! wherever the arm is not symmetric in view. The offset is estimated per frame from the
//! contour residuals where the fit is (their interquartile mean: occluders and ragged
//! dropouts do not set it) and taken out of the observed field — in the refinement's view
//! and, scaled, in the zoomed views — only when it is larger than its own uncertainty (the
//! standard error of a mean of correlated contour residuals), so a clean mask is read as it
//! is: on the clean dev sets the offset is 0 at every iteration but a few ±0.01 px estimates
//! at a start, which the test rejects.

use super::uncertainty::neighbour_correlation;
use super::*;

/// The offset is applied when it exceeds this many standard errors of its estimate. At the
/// start the fit may be off and its residuals correlate along the contour, so the error is
/// wide there and a start's offset passes only when clear; two standard errors kept most
/// starts' offsets out and lost most of the gain on the noisy sets (README, "Refinement").
const OFFSET_SIGNIFICANCE: f64 = 1.0;

/// And at most this much, refinement pixels: beyond, the residuals are misalignment, not a
/// drawn-too-wide mask (the noisy sets' 2 image pixels are 1 at the refinement's 320×240).
const MAX_OFFSET_PX: f64 = 3.0;

impl Refiner {
    /// The boundary offset the contour of render `k` reads against the observed mask
    /// (refinement pixels, positive where the rendered contour lies outside the mask's
    /// boundary on average), or 0 when it is not significant.
    pub(super) fn boundary_offset_at(&mut self, k: usize) -> f64 {
        if !self.config.boundary_offset {
            return 0.0;
        }
        let (w, h) = self.contour_residuals(k, true);
        let n = self.res_abs.len();
        if n < 8 {
            return 0.0;
        }
        self.res_abs.sort_unstable_by(f64::total_cmp);
        let q = n / 4;
        let mid = &self.res_abs[q..n - q];
        let m = mid.iter().sum::<f64>() / mid.len() as f64;
        // Its standard error: the centred residuals' robust spread (within three Huber
        // thresholds, as the noise model reads it), and the correlation of neighbouring
        // contour pixels (a first-order autoregressive contour: n residuals count as
        // n·(1 − ρ)/(1 + ρ) independent ones).
        let reach = 3.0 * self.config.huber_px;
        let (mut ss, mut count) = (0.0, 0usize);
        for r in &self.res_abs {
            let d = r - m;
            if d.abs() <= reach {
                ss += d * d;
                count += 1;
            }
        }
        let sigma = (ss / count.max(1) as f64).sqrt().max(1.0 / 12f64.sqrt());
        let rho = neighbour_correlation(&self.res_img, &self.res_idx, w, h, m);
        let se = sigma * ((1.0 + rho) / (1.0 - rho) / n as f64).sqrt();
        if m.abs() > OFFSET_SIGNIFICANCE * se {
            m.clamp(-MAX_OFFSET_PX, MAX_OFFSET_PX)
        } else {
            0.0
        }
    }

    /// Read the observed mask with boundary offset `m` (refinement pixels): its field less
    /// `m`, in the refinement's view now and in a zoomed view when it is set up.
    pub(super) fn set_boundary_offset(&mut self, m: f64) {
        self.boundary_px = m;
        for ((v, inside), r) in self
            .sdt
            .iter_mut()
            .zip(&mut self.region_mask)
            .zip(&self.sdt_raw)
        {
            *v = r - m;
            *inside = *v < 0.0;
        }
    }

    /// The zoomed view's field less `shift` (its pixels).
    pub(super) fn shift_zoom_field(&mut self, shift: f64) {
        for (v, r) in self.zoom_sdt.iter_mut().zip(&self.zoom_sdt_raw) {
            *v = r - shift;
        }
        self.zoom_shift = shift;
    }
}
