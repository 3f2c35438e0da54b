//! How sure the estimate is: the frame's noise from its own residuals, the Laplace covariance
//! of the final Gauss–Newton normal equations (per joint, camera and held joint), and the
//! competitors a search could not rule out (the tip joint's twins, the exact aliases, the
//! gauge's other turns, a singular pair's other splits) with their objective gaps in units of
//! that noise.

use super::*;

/// The frame's noise, estimated from its own residuals at the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    /// Robust scale of the contour residuals (√(π/2) × their mean magnitude within three
    /// Huber thresholds, floored at a pixel grid's quantisation, 1/√12), refinement pixels.
    pub silhouette_px: f64,
    /// Correlation of neighbouring contour residuals (0 … [`MAX_NEIGHBOUR_CORRELATION`]).
    pub neighbour_correlation: f64,
    /// The variance inflation that correlation implies for sums along the contour,
    /// `(1 + ρ)/(1 − ρ)` (a first-order autoregressive contour): thousands of contour
    /// residuals carry as much information as `contour_pixels / inflation` independent ones.
    pub inflation: f64,
    /// RMS keypoint residual at the estimate, floored at [`KEYPOINT_NOISE_FLOOR_PX`], image
    /// pixels.
    pub keypoint_px: f64,
    /// Contour pixels the silhouette term was summed over.
    pub contour_pixels: usize,
    /// The observed mask's boundary offset taken out of the silhouette term, refinement
    /// pixels: the mean contour residual where the fit is right (positive: the mask is drawn
    /// too thin, negative: too wide; 0 when not significant).
    pub boundary_offset_px: f64,
    /// The keypoints' noise the start's residual showed, image pixels (its residual over its
    /// degrees of freedom; NaN where not measured: tracking, a start that is no fit, no
    /// mask), and the share of the configured keypoint balance the refinement weighted the
    /// keypoints with (`(0.5 px / σ)²`, at most 1; 1 where not measured).
    pub start_keypoint_px: f64,
    pub keypoint_weight: f64,
}

impl Default for NoiseModel {
    fn default() -> Self {
        Self {
            silhouette_px: f64::NAN,
            neighbour_correlation: f64::NAN,
            inflation: f64::NAN,
            keypoint_px: f64::NAN,
            contour_pixels: 0,
            boundary_offset_px: 0.0,
            start_keypoint_px: f64::NAN,
            keypoint_weight: 1.0,
        }
    }
}

/// A configuration the evidence does not clearly rule out against the estimate.
#[derive(Debug, Default, PartialEq)]
pub struct Ambiguity {
    /// The chain joints (indices) where the alternative differs from the estimate.
    pub joints: Vec<usize>,
    /// The alternative: every chain joint, radians.
    pub alternative: Vec<f64>,
    /// Its camera (turned with a gauge joint when the camera is estimated).
    pub camera_from_base: Isometry3<f64>,
    /// How much worse the alternative explains the evidence, in standard deviations of the
    /// frame's noise (negative: better). See [`Refiner`]'s README section on confidence.
    pub objective_gap: f64,
}

impl Clone for Ambiguity {
    fn clone(&self) -> Self {
        Self {
            joints: self.joints.clone(),
            alternative: self.alternative.clone(),
            camera_from_base: self.camera_from_base,
            objective_gap: self.objective_gap,
        }
    }

    /// Into `self`'s buffers (no allocation when they are large enough).
    fn clone_from(&mut self, source: &Self) {
        self.joints.clear();
        self.joints.extend_from_slice(&source.joints);
        self.alternative.clear();
        self.alternative.extend_from_slice(&source.alternative);
        self.camera_from_base = source.camera_from_base;
        self.objective_gap = source.objective_gap;
    }
}

/// The confidence's matrices for one camera mode: the contour's Gauss–Newton matrix and
/// gradient, the matrix being inverted, its factor and inverse, the meat, the variances, and
/// two vectors.
#[derive(Debug, Default)]
pub(super) struct UncBuffers {
    h: DMatrix<f64>,
    g: DVector<f64>,
    hb: DMatrix<f64>,
    factor: DMatrix<f64>,
    inv: DMatrix<f64>,
    meat: DMatrix<f64>,
    laplace: DVector<f64>,
    col: DVector<f64>,
    diag: DVector<f64>,
}

impl UncBuffers {
    /// Everything sized for `cols` parameters (allocating only when that changes).
    fn ensure(&mut self, cols: usize) {
        for m in [
            &mut self.hb,
            &mut self.factor,
            &mut self.inv,
            &mut self.meat,
        ] {
            if m.shape() != (cols, cols) {
                *m = DMatrix::zeros(cols, cols);
            }
        }
        for v in [&mut self.laplace, &mut self.col, &mut self.diag] {
            if v.len() != cols {
                *v = DVector::zeros(cols);
            }
        }
    }

    /// `inv ← hb⁻¹` by Cholesky (column by column through `col`); an indefinite `hb` (the
    /// prior prevents it) gives infinities.
    fn invert_hb(&mut self) {
        let cols = self.hb.nrows();
        let mut factor = std::mem::take(&mut self.factor);
        factor.copy_from(&self.hb);
        match factor.cholesky() {
            Some(chol) => {
                for c in 0..cols {
                    self.col.fill(0.0);
                    self.col[c] = 1.0;
                    chol.solve_mut(&mut self.col);
                    self.inv.set_column(c, &self.col);
                }
                self.factor = chol.unpack();
            }
            None => {
                self.inv.fill(f64::INFINITY);
                self.factor = DMatrix::zeros(cols, cols);
            }
        }
    }
}

/// Neighbouring contour residuals correlate at most this much in the noise model (an
/// inflation of 39): beyond, a single offset explains the contour and no count of pixels
/// makes it more certain.
pub const MAX_NEIGHBOUR_CORRELATION: f64 = 0.95;
/// Keypoint noise is at least this (image pixels): annotations and detectors are not better.
pub const KEYPOINT_NOISE_FLOOR_PX: f64 = 0.5;
/// An alternative within this many standard deviations of the noise is ambiguous.
pub const AMBIGUOUS_SIGMAS: f64 = 2.0;

/// σ of a uniform distribution over a joint's search range (one turn for wider ranges): what
/// a joint the evidence does not determine gets.
pub fn uniform_sigma(limits: &edmpose_robot::JointLimits) -> f64 {
    let (lo, hi) = limits.search_range();
    (hi - lo) / 12f64.sqrt()
}

/// σ of a uniform distribution over a held joint's range (1 without a finite range).
fn held_uniform_sigma(h: &edmpose_robot::HeldJoint) -> f64 {
    let range = h.limits.upper_rad - h.limits.lower_rad;
    if range.is_finite() && range > 0.0 {
        range / 12f64.sqrt()
    } else {
        1.0
    }
}

impl Refiner {
    /// The noise model and the covariance at the state whose full render is in slot 0 (`q`,
    /// `pose`, the current held joints; `cam` the refinement's view; `used` the objective's
    /// weights), into `report`'s `noise`, `joint_sigma`, `held_sigma` and `camera_sigma`.
    ///
    /// Two covariances, and per parameter the larger σ:
    /// - **Laplace** under the frame's noise model: the inverse of the information
    ///   `H = JᵀWJ / (σ_s² κ) + JₖᵀJₖ / σₖ² + P` (contour rows with their Huber weights `W`,
    ///   robust scale `σ_s`, correlation inflation `κ`; keypoint rows; a weak prior `P`: each
    ///   joint uniform over its range as a Gaussian of the same σ, the camera within a radian
    ///   and a metre, the held joints uniform over theirs). What the noise alone allows.
    /// - **Sandwich** (cluster-robust) of the estimator actually run, with the objective's
    ///   own weights: `A⁻¹ (Σₜ gₜgₜᵀ + wₖ²σₖ² JₖᵀJₖ + c²P) A⁻¹`, `A` the objective's
    ///   Gauss–Newton matrix (plus `cP`, the prior in its units), `gₜ` the weighted residual
    ///   gradient of one square tile of the contour (tiles about as long as the residuals
    ///   stay correlated: `κ` pixels, 4 to 24), the keypoints at their weight `wₖ` and their
    ///   noise `σₖ` (the residuals' RMS over the degrees of freedom the fit left them: a
    ///   fitted keypoint's residual understates its noise). Where the evidence
    ///   disagrees with itself (noisy keypoints the objective weights heavily, a mask eroded
    ///   on one side and dilated on the other, an occluder) the clusters pull apart and the
    ///   σ grows: the objective's own error shows here, not in the Laplace.
    ///
    /// Each σ is capped at its uniform σ.
    pub(super) fn uncertainty_at_slot0(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        used: Weights,
        report: &mut Confidence,
    ) -> Result<(), RefineError> {
        let mut noise = self.contour_noise_at_slot0();
        let free_pose = !obs.camera_known;
        // Buffers per camera mode: alternating modes resizes nothing.
        let slot = usize::from(free_pose);
        let n = q.len();
        let first_held = n + if free_pose { 6 } else { 0 };
        let cols = first_held + self.held_free.len();
        let sil_var = noise.silhouette_px.powi(2) * noise.inflation;
        let n_c = noise.contour_pixels.max(1) as f64;
        // The prior's precision per parameter.
        self.unc_prior.clear();
        for j in self.model.joints() {
            self.unc_prior.push(uniform_sigma(&j.limits).powi(-2));
        }
        if free_pose {
            self.unc_prior.extend([1.0; 6]); // 1 rad, 1 m
        }
        for &k in &self.held_free {
            self.unc_prior
                .push(held_uniform_sigma(&self.model.held_joints()[k]).powi(-2));
        }
        // One pass over the contour: its Gauss–Newton matrix and gradient at weight 1 per
        // pixel (n_ref = contour count, no keypoints), the tiles' gradients on the way; the
        // keypoints' residuals and Jacobian. Both covariances are sums of these.
        let (w, hh) = (self.config.width as usize, self.config.height as usize);
        let tile = ((TILE_SCALE * noise.inflation).round() as usize).clamp(4, 48);
        // Sized once for the smallest tiles and the most columns; the rows and columns past
        // this frame's are zero.
        let most = w.div_ceil(4) * hh.div_ceil(4);
        let widest = n + 6 + self.held_free.len();
        if self.tile_g.shape() != (most, widest) {
            self.tile_g = DMatrix::zeros(most, widest);
            self.offset_g = DVector::zeros(widest);
        }
        self.tile_g.fill(0.0);
        self.offset_g.fill(0.0);
        let sdt = std::mem::take(&mut self.sdt);
        let mut b = std::mem::take(&mut self.unc[slot]);
        self.tile_px = tile;
        let pixel_weights = Weights {
            n_ref: n_c,
            kp_weight: 0.0,
        };
        // The contour's own curvature: the region term's reweighting is a way to its gradient,
        // not information (an L1 term has none at its optimum).
        let result = self.gn_system_on(
            obs,
            cam,
            &sdt,
            q,
            pose,
            pixel_weights,
            false,
            &mut b.h,
            &mut b.g,
        );
        self.tile_px = 0;
        self.sdt = sdt;
        if let Err(e) = result {
            self.unc[slot] = b;
            return Err(e);
        }
        let kobs = KeypointObservation {
            keypoint_links: &self.keypoint_links,
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
        };
        self.kp_all_free.free_pose = free_pose;
        let (r, jk) = match self.kp_ws[slot].residuals_and_jacobian(
            &self.model,
            &mut self.data,
            &kobs,
            q,
            pose,
            &self.kp_all_free,
        ) {
            Ok(rj) => rj,
            Err(e) => {
                self.unc[slot] = b;
                return Err(e.into());
            }
        };
        // Keypoints: RMS per coordinate over the present ones, floored.
        if !r.is_empty() {
            noise.keypoint_px = (r.norm_squared() / r.len() as f64)
                .sqrt()
                .max(KEYPOINT_NOISE_FLOOR_PX);
        }
        b.ensure(cols);
        // A. Laplace, in NLL units: H/(σ_s² κ) + JₖᵀJₖ/σₖ² + P.
        b.hb.copy_from(&b.h);
        b.hb.scale_mut(1.0 / sil_var);
        b.hb.view_mut((0, 0), (first_held, first_held)).gemm_tr(
            noise.keypoint_px.powi(-2),
            jk,
            jk,
            1.0,
        );
        for c in 0..cols {
            b.hb[(c, c)] += self.unc_prior[c];
        }
        b.invert_hb();
        for c in 0..cols {
            b.laplace[c] = b.inv[(c, c)];
        }
        // B. The objective's own Gauss–Newton matrix A = c_s H + w_k JₖᵀJₖ and gradient, the
        // silhouette at its scale c_s = n_ref / contour pixels; the prior in its units (the
        // objective ≈ c · NLL on the silhouette).
        let c_s = used.n_ref / n_c;
        let c_units = c_s * sil_var;
        let kw = used.kp_weight;
        b.hb.copy_from(&b.h);
        b.hb.scale_mut(c_s);
        b.hb.view_mut((0, 0), (first_held, first_held))
            .gemm_tr(kw, jk, jk, 1.0);
        for c in 0..cols {
            b.hb[(c, c)] += c_units * self.unc_prior[c];
        }
        b.g.scale_mut(c_s);
        b.g.rows_mut(0, first_held).gemv_tr(kw, jk, r, 1.0);
        b.invert_hb();
        let inv = &b.inv;
        // The meat: tiles (at the objective's scale), keypoints, the prior.
        let tiles = self.tile_g.columns(0, cols);
        b.meat.gemm_tr(c_s * c_s, &tiles, &tiles, 0.0);
        for c in 0..cols {
            b.meat[(c, c)] += c_units * c_units * self.unc_prior[c];
        }
        // The keypoints' noise from their residuals, corrected for what the fit absorbed
        // (the rows' leverages kw·Jᵣ A⁻¹ Jᵣᵀ), and their part of the meat at that noise:
        // kw² σₖ² JₖᵀJₖ (a handful of keypoints is too few clusters for an empirical meat).
        let mut absorbed = 0.0;
        for row in 0..r.len() {
            let mut lev = 0.0;
            for a in 0..first_held {
                let mut t = 0.0;
                for c in 0..first_held {
                    t += inv[(a, c)] * jk[(row, c)];
                }
                lev += jk[(row, a)] * t;
            }
            absorbed += (kw * lev).clamp(0.0, 0.9);
        }
        let kp_var = if r.is_empty() {
            0.0
        } else {
            (r.norm_squared() / (r.len() as f64 - absorbed).max(1.0))
                .max(KEYPOINT_NOISE_FLOOR_PX.powi(2))
        };
        b.meat
            .view_mut((0, 0), (first_held, first_held))
            .gemm_tr(kw * kw * kp_var, jk, jk, 1.0);
        // A uniform shift of the observed boundary: its linear response A⁻¹ g_δ (g_δ at the
        // objective's scale).
        b.diag.gemv(c_s, &b.inv, &self.offset_g.rows(0, cols), 0.0);
        // The step a next Gauss–Newton iteration would take, A⁻¹g: how far the estimate
        // still is from the objective's optimum after its fixed iterations.
        b.col.gemv(1.0, &b.inv, &b.g, 0.0);
        // The boundary's offset is as uncertain as one contour pixel.
        let offset_sd = noise.silhouette_px;
        for c in 0..cols {
            let mut sandwich = 0.0;
            for a in 0..cols {
                let mut mb = 0.0;
                for k in 0..cols {
                    mb += b.meat[(a, k)] * b.inv[(c, k)];
                }
                sandwich += b.inv[(c, a)] * mb;
            }
            let offset = (offset_sd * b.diag[c]).powi(2);
            let unconverged = b.col[c].powi(2);
            b.laplace[c] = b.laplace[c].max(sandwich).max(0.0) + offset + unconverged;
        }
        self.unc[slot] = b;
        let var = &self.unc[slot].laplace;
        report.joint_sigma.clear();
        for (i, j) in self.model.joints().iter().enumerate() {
            report
                .joint_sigma
                .push(var[i].sqrt().min(uniform_sigma(&j.limits)));
        }
        self.sigma_base.clear();
        self.sigma_base.extend_from_slice(&report.joint_sigma);
        report.held_sigma.clear();
        report.held_sigma.resize(self.held.len(), 0.0);
        for (a, &k) in self.held_free.iter().enumerate() {
            let cap = held_uniform_sigma(&self.model.held_joints()[k]);
            report.held_sigma[k] = var[first_held + a].sqrt().min(cap);
        }
        report.camera_sigma = free_pose.then(|| {
            let r = (n..n + 3).map(|c| var[c]).sum::<f64>().sqrt();
            let t = (n + 3..n + 6).map(|c| var[c]).sum::<f64>().sqrt();
            (r, t)
        });
        report.noise = noise;
        Ok(())
    }

    /// The contour's part of the frame's noise at the state rendered in slot 0 (see
    /// [`NoiseModel`]; the keypoints' scale at its floor, for the caller to set).
    pub(super) fn contour_noise_at_slot0(&mut self) -> NoiseModel {
        let (w, h) = self.contour_residuals(0, false);
        let clip = self.config.clip_px;
        for r in self.res_abs.iter_mut() {
            *r = r.abs();
        }
        let contour_pixels = self.res_abs.len();
        let quantisation = 1.0 / 12f64.sqrt();
        // The mean magnitude (×√(π/2): a Gaussian's σ) over the residuals within the Huber
        // threshold's reach (three times it): the outliers an occluder makes do not set it,
        // and unlike a median it does not jump with the pixel grid's discrete distances.
        let reach = 3.0 * self.config.huber_px;
        let (sum, count) = self
            .res_abs
            .iter()
            .filter(|a| **a <= reach)
            .fold((0.0, 0usize), |(s, c), a| (s + a, c + 1));
        let silhouette_px = if count == 0 {
            clip
        } else {
            (std::f64::consts::FRAC_PI_2.sqrt() * sum / count as f64).max(quantisation)
        };
        // Uncentred: a constant offset of the whole contour correlates fully.
        let rho = neighbour_correlation(&self.res_img, &self.res_idx, w, h, 0.0);
        NoiseModel {
            silhouette_px,
            neighbour_correlation: rho,
            inflation: (1.0 + rho) / (1.0 - rho),
            keypoint_px: KEYPOINT_NOISE_FLOOR_PX,
            contour_pixels,
            boundary_offset_px: self.boundary_px,
            start_keypoint_px: self.kp_noise.0,
            keypoint_weight: self.kp_noise.1,
        }
    }

    /// The objective gap of a candidate against the estimate in standard deviations of the
    /// noise: the negative log-likelihood difference `Δ` under the noise model (silhouette:
    /// the mean contour cost's change — the region term's change included, read as contour
    /// cost: it is in the same unit — times the estimate's contour size over `σ_s² κ`;
    /// keypoints: the squared-residual change over `σₖ²`), as `sign(Δ)·√(2|Δ|)` (for two
    /// Gaussian hypotheses `d` noise σ's apart, `Δ = d²/2`).
    ///
    /// At most (in size) `cap`: two renders differ only where they differ, and a mask's errors
    /// come in runs, so no comparison of them can say more than all those pixels siding with
    /// one of the two, counted as a fair coin per run (the twin evidence's rule,
    /// [`Self::twin_gap`]). Why: the contour residuals' Gaussian scale reads single pixels as
    /// significant (an exact alias one pixel from the estimate read 4.9 σ on Kinect frame
    /// 98, at the 0.29 px floor, and was never listed while it was the truth).
    fn gap_sigmas(noise: &NoiseModel, est: (f64, f64), cand: (f64, f64), cap: f64) -> f64 {
        let sil = (cand.0 - est.0) * noise.contour_pixels as f64
            / (noise.silhouette_px.powi(2) * noise.inflation);
        let kp = (cand.1 - est.1) / noise.keypoint_px.powi(2);
        let d = sil + kp;
        d.signum() * (2.0 * d.abs()).sqrt().min(cap)
    }

    /// The competitors of the final state (`q`, `pose`, its silhouette in `est_slot`, `noise`
    /// already in `report`), all of them or (`all` false, tracking) the tip twins only: the
    /// exact aliases; with an unknown camera, each gauge joint's
    /// turns 22.5° or more away (camera turned back); at a singular pair, the other splits 22.5°
    /// or more away; the tip joint's twins when the keypoints do not observe it (their gap
    /// from `twin_counts`, the native-resolution evidence, when given); and (`all`) this
    /// estimate's gauge and shoulder challengers as their own steps left them, or the states
    /// they replaced
    /// (`settled_rivals`: the raw competitors above are not aligned, so their gaps overstate
    /// the evidence against them: on the noisy dev sets with an unknown camera, 15 of the
    /// 230 gauge turns scored 3–5σ behind were within 10° of the truth, where the Gaussian
    /// reading of those gaps expects less than one). Each group's closest
    /// competitor within [`AMBIGUOUS_SIGMAS`] goes into `report.ambiguities` (a stepped
    /// challenger's joints are those it moves by more than their 2σ).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn competitors(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        est_slot: usize,
        all: bool,
        report: &mut Confidence,
    ) -> Result<(), RefineError> {
        self.score_rivals(obs, cam, q, pose, est_slot, all)?;
        self.select_ambiguities(q, report);
        Ok(())
    }

    /// The scoring half of [`Self::competitors`]: the candidates into `rivals` (by group),
    /// their costs into `parts`, the estimate's into `rival_est`.
    fn score_rivals(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        est_slot: usize,
        all: bool,
    ) -> Result<(), RefineError> {
        self.rival_est = (
            self.silhouette_cost(est_slot).0,
            self.keypoint_cost(obs, q, pose)?,
        );
        // A run of mask errors in the refinement's pixels (see `gap_sigmas`): the twin
        // evidence's run at the image's resolution, scaled; the rivals' renders are compared
        // with the estimate's only where that stays put while they are drawn (slot 0).
        self.rival_run_px = if est_slot == 0 {
            TWIN_RUN_PX * f64::from(self.config.width) / f64::from(obs.intrinsics.width)
        } else {
            0.0
        };
        let n = q.len();
        let mut cands = std::mem::take(&mut self.rivals);
        let mut groups = [(0usize, 0usize); 6];
        let result = (|| -> Result<(), RefineError> {
            cands.reset(n);
            // 1. Exact aliases.
            if all {
                self.push_aliases(q, pose, obs.camera_known, &mut cands)?;
            }
            groups[0] = (0, cands.len());
            // 2. Gauge turns (unknown camera).
            let g0 = cands.len();
            if all && !obs.camera_known {
                forward_kinematics(&self.model, &mut self.data, q)?;
                for gi in 0..self.gauges.len() {
                    self.push_gauge_turns(self.gauges[gi], q, pose, &mut cands);
                }
            }
            groups[1] = (g0, cands.len());
            // 3. Singular splits.
            let s0 = cands.len();
            if all {
                self.push_singular_splits(q, pose, &mut cands, search::SplitReach::Stepped)?;
            }
            groups[2] = (s0, cands.len());
            // 4. The tip joint's twins.
            let t0 = cands.len();
            let tip_joint = n - 1;
            if self.unobserved.contains(&tip_joint) {
                let limits = self.model.joints()[tip_joint].limits;
                for turn in TWIN_TURNS {
                    let v = wrap_into_limits(q[tip_joint] + turn, &limits);
                    if limits.contains(v) && (v - q[tip_joint]).abs() > 1e-9 {
                        let t = cands.push(q, *pose);
                        t[tip_joint] = v;
                    }
                }
            }
            groups[3] = (t0, cands.len());
            // 5. The challengers as their steps left them (and the estimates they replaced),
            // leaving room for the gauge's slice.
            let slice = if all && !obs.camera_known {
                GAUGE_SLICE_DEG.len() * self.gauges.len()
            } else {
                0
            };
            let c0 = cands.len();
            if all {
                for k in 0..self.settled_rivals.len() {
                    if cands.len() + slice >= RIVALS_MAX {
                        break;
                    }
                    cands.push(self.settled_rivals.joints(k), self.settled_rivals.pose(k));
                }
            }
            groups[4] = (c0, cands.len());
            // 6. The gauge's slice (unknown camera): each gauge joint turned a little either
            // way, the camera turned back (only the base moves in the image). Last: only the
            // σ's read it (`spread_rivals`), no ambiguity is listed from it.
            let p0 = cands.len();
            if slice > 0 {
                forward_kinematics(&self.model, &mut self.data, q)?;
                for gi in 0..self.gauges.len() {
                    let turns = GAUGE_SLICE_DEG.iter().map(|d| d.to_radians());
                    self.push_gauge_turns_by(self.gauges[gi], q, pose, turns, &mut cands);
                }
            }
            groups[5] = (p0, cands.len());
            self.parts.clear();
            self.rival_differ.clear();
            for &(a, b) in &groups {
                self.parts_of(obs, cam, &cands, a..b, est_slot == 0)?;
            }
            Ok(())
        })();
        self.rivals = cands;
        self.rival_groups = groups;
        result
    }

    /// The selection half of [`Self::competitors`], from the last scoring and the last twin
    /// evidence (so new native-resolution evidence needs no new renders): each group's
    /// closest rival within [`AMBIGUOUS_SIGMAS`] into `report.ambiguities`, and every
    /// rival's spread into `report.joint_sigma` ([`Self::spread_rivals`]).
    pub(super) fn select_ambiguities(&mut self, q: &[f64], report: &mut Confidence) {
        self.recycle_ambiguities(report);
        let (noise, est, n) = (report.noise, self.rival_est, q.len());
        let tip_joint = n - 1;
        // Every rival's gap: the twins by the native-resolution evidence where the last
        // decision saw them, else (and everything else) by the objective at this resolution.
        let mut gaps = std::mem::take(&mut self.rival_gaps);
        gaps.clear();
        for (gi, &(a, b)) in self.rival_groups.iter().enumerate() {
            for c in a..b {
                let native = (gi == 3)
                    .then(|| self.twin_gap(self.rivals.joints(c)[tip_joint]))
                    .flatten();
                gaps.push(native.unwrap_or_else(|| {
                    let cap = if self.rival_run_px > 0.0 {
                        (self.rival_differ[c] / self.rival_run_px).sqrt()
                    } else {
                        f64::INFINITY
                    };
                    // A raw gauge turn is scored unaligned: credit it with the gain the
                    // stepped turn showed (in mean contour cost: the objective weighs that
                    // by `n_ref`), never past a tie with the estimate. Why: 15 of 230 raw
                    // turns scored 3–5σ behind were the truth (README, "Do the gaps mean
                    // what they say?").
                    let mut cand = self.parts[c];
                    if let (1, Some((gain, n_ref))) = (gi, self.gauge_align) {
                        cand.0 = (cand.0 - gain / n_ref).max(est.0);
                    }
                    Self::gap_sigmas(&noise, est, cand, cap)
                }));
            }
        }
        // The competitors (not the gauge's slice, the last group: a neighbour of the estimate
        // on a continuous line, not another answer).
        for (gi, &(a, b)) in self.rival_groups.iter().enumerate().take(SLICE_GROUP) {
            let best = (a..b).min_by(|&x, &y| gaps[x].total_cmp(&gaps[y]));
            let Some(c) = best.filter(|&c| gaps[c] < AMBIGUOUS_SIGMAS) else {
                continue;
            };
            let alt = self.rivals.joints(c);
            // A stepped challenger differs a little everywhere: its joints are those it moves
            // by more than their 2σ.
            let moved = |i: usize| {
                let d = edmpose_robot::angle_difference(alt[i], q[i]).abs();
                if gi == 4 {
                    report
                        .joint_sigma
                        .get(i)
                        .is_some_and(|s| d > AMBIGUOUS_SIGMAS * s)
                } else {
                    (alt[i] - q[i]).abs() > 1e-9
                }
            };
            // A stepped shoulder challenger is often the exact alias itself, stepped: one
            // listing is enough.
            let listed = report.ambiguities.iter().any(|a| {
                (0..n).all(|i| moved(i) == a.joints.contains(&i))
                    && (0..n).all(|i| {
                        let d = edmpose_robot::angle_difference(a.alternative[i], alt[i]).abs();
                        report
                            .joint_sigma
                            .get(i)
                            .is_some_and(|s| d <= AMBIGUOUS_SIGMAS * s)
                    })
            });
            if listed || !(0..n).any(moved) {
                continue;
            }
            let mut amb = self.spare_ambiguities.pop().unwrap_or_default();
            amb.joints.clear();
            amb.joints.extend((0..n).filter(|&i| moved(i)));
            amb.alternative.clear();
            amb.alternative.extend_from_slice(alt);
            amb.camera_from_base = self.rivals.pose(c);
            amb.objective_gap = gaps[c];
            report.ambiguities.push(amb);
        }
        self.spread_rivals(q, &gaps, report);
        self.rival_gaps = gaps;
    }

    /// Each joint's σ from the last covariance (`sigma_base`) widened by the discrete
    /// competitors, read as a mixture: the estimate and each rival a hypothesis, weighted by
    /// its likelihood under the noise model relative to the estimate's, `exp(−gap·|gap|/2)`
    /// (`gap` in noise σ's, [`Self::gap_sigmas`]: two Gaussian hypotheses `d` σ's apart differ
    /// by `d²/2` in log-likelihood; a rival the evidence prefers, `gap < 0`, weighs more than
    /// the estimate). The mixture's second moment about the estimate ([`mixture_spread`]),
    /// in each joint's offset from it, adds to the joint's variance (capped at its uniform
    /// σ). A rival 2σ away (the edge of ambiguity) moving a joint by Δ adds 0.35Δ to its σ in
    /// quadrature, one 3σ away 0.10Δ, one 4σ away 0.02Δ: where the evidence barely rules a
    /// competitor out, the σ says so even though no ambiguity is listed; a half-turn alias
    /// 2.8σ behind still adds 25°. Why: with an unknown camera, the noisy dev sets' shoulder
    /// and gauge joints were overconfident (0.73–0.75 of joint 1's errors within 2σ): their
    /// σ's knew nothing of the competitors the evidence had only just ruled out (README, "The
    /// competitors' spread in the σ").
    ///
    /// The gauge's slice (the last group) is the objective along the gauge's own line, where
    /// the Laplace σ is its curvature at the estimate: its spread replaces the covariance's
    /// where it is wider (the same quantity where the objective is quadratic about the
    /// estimate; wider where it is flatter, or lowest off the estimate). Why: with an unknown
    /// camera the base's few dozen pixels are all that see the gauge, and at 320×240 its
    /// objective is often lowest a turn of several degrees from where the Gauss–Newton steps
    /// stopped (README, "The gauge's slice in the σ"). Costs no render of its own: the rivals
    /// and the slice are those already scored.
    fn spread_rivals(&mut self, q: &[f64], gaps: &[f64], report: &mut Confidence) {
        let n = q.len();
        if self.sigma_base.len() != n || report.joint_sigma.len() != n {
            return;
        }
        let (p0, p1) = self.rival_groups[SLICE_GROUP];
        for (i, j) in self.model.joints().iter().enumerate() {
            let rivals = &self.rivals;
            let offset = |c: usize| edmpose_robot::angle_difference(rivals.joints(c)[i], q[i]);
            let spread = mixture_spread(&gaps[..p0], offset);
            let slice = mixture_spread(&gaps[p0..p1], |c| offset(p0 + c));
            let sigma = (self.sigma_base[i].powi(2).max(slice) + spread).sqrt();
            report.joint_sigma[i] = sigma
                .max(ambiguous_span_sigma(&gaps[..p0], offset))
                .min(uniform_sigma(&j.limits));
        }
    }

    /// The gap of the tip twin at `value` from the native-resolution evidence of the last
    /// twin decision, if it saw that value against this state: the pixels where twin and
    /// estimate differ each agree with the mask for one of them; the estimate's excess in
    /// standard deviations of a fair coin over those pixels ([`pixel_vote_sigmas`]).
    fn twin_gap(&self, value: f64) -> Option<f64> {
        let &(_, mine, theirs) = self
            .twin_counts
            .iter()
            .find(|(v, _, _)| (v - value).abs() < 1e-9)?;
        Some(pixel_vote_sigmas(mine, theirs))
    }

    /// `report`'s ambiguities back into the pool (their buffers are reused).
    pub(super) fn recycle_ambiguities(&mut self, report: &mut Confidence) {
        self.spare_ambiguities.append(&mut report.ambiguities);
    }
}

/// The gauge's slice, degrees: the turns of each gauge joint (camera turned back) whose
/// objective [`Refiner::spread_rivals`] reads along the gauge's line. A sixteenth of a turn
/// (the gauge turns' step, which the competitors already cover) in thirds: what the
/// Gauss–Newton steps leave of the gauge's error on the noisy sets is 5–20°.
pub(super) const GAUGE_SLICE_DEG: [f64; 6] = [-16.875, -11.25, -5.625, 5.625, 11.25, 16.875];

/// The index of the gauge's slice among the competitors' groups (the last).
pub(super) const SLICE_GROUP: usize = 5;

/// The tip joint's twins: a half turn and a quarter turn either way.
pub(super) const TWIN_TURNS: [f64; 3] = [
    std::f64::consts::PI,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
];

/// Length of a run of mask errors at the image's resolution, pixels: the twin evidence counts
/// each such run once (neighbouring pixels of a ragged boundary are wrong together).
pub(super) const TWIN_RUN_PX: f64 = 4.0;

/// The mask's vote between two silhouettes at the image's resolution: over the pixels where
/// they differ, `mine` agree with the mask for the first and `theirs` for the second; the
/// first's excess in standard deviations of a fair coin, each run of 4 pixels (`TWIN_RUN_PX`)
/// counted once (mask errors come in runs, not single pixels). 0 where they do not differ.
/// The twin decisions weigh it against [`AMBIGUOUS_SIGMAS`]; so does `eval --mask-iou`.
pub fn pixel_vote_sigmas(mine: usize, theirs: usize) -> f64 {
    let d = (mine + theirs) as f64;
    if d == 0.0 {
        return 0.0;
    }
    (mine as f64 - theirs as f64) / (d * TWIN_RUN_PX).sqrt()
}

/// Move `from`'s ambiguities into the pool `spare` (their buffers are reused), as many as it
/// has room for; the rest are dropped. A pool that grew would allocate after warm-up: a
/// caller that clones estimates brings new ambiguities into circulation with each clone.
pub fn recycle_ambiguities_into(spare: &mut Vec<Ambiguity>, from: &mut Vec<Ambiguity>) {
    let room = spare.capacity() - spare.len();
    let keep = from.len().min(room);
    spare.extend(from.drain(..keep));
    from.clear();
}

/// The most competitors one confidence scores (its buffers' capacity).
pub(super) const RIVALS_MAX: usize = 64;

/// The σ of a uniform distribution over the interval that the estimate and every rival the
/// evidence does not rule out (`gaps[c]` below [`AMBIGUOUS_SIGMAS`]) span either side of the
/// estimate: `max |offset(c)| / √3` (0 without such a rival). Why: the mixture weighs each
/// rival by the Gaussian reading of its gap, but a rival inside the noise is one the evidence
/// cannot tell from the estimate, and on the noisy sets those gaps overstate the evidence
/// (README, "Do the gaps mean what they say?"). The listed ambiguity (the closest rival of
/// its group) already gets this floor; with an unknown camera the truth is often another
/// rival of the same group, further out: a gauge turned by a half turn where the closest
/// listed turn is a quarter (README, "Every rival inside the noise spans the σ").
pub(super) fn ambiguous_span_sigma(gaps: &[f64], offset: impl Fn(usize) -> f64) -> f64 {
    let span = gaps
        .iter()
        .enumerate()
        .filter(|&(_, &g)| g < AMBIGUOUS_SIGMAS)
        .map(|(c, _)| offset(c).abs())
        .fold(0.0, f64::max);
    span / 3f64.sqrt()
}

/// The second moment about the estimate (offset 0, log-weight 0) of a mixture of it and
/// rivals `c` at `offset(c)` with log-weights `−gap·|gap|/2` (`gaps[c]` in noise σ's; see
/// [`Refiner::spread_rivals`]): the expected squared distance of the truth from the reported
/// value, which is what an error within 2σ measures (the variance about the mixture's mean
/// would leave out how far that mean is from the estimate: a rival the evidence prefers,
/// which a later decision overruled, would narrow the σ instead of widening it). The weights
/// are taken relative to the largest, so no gap overflows them.
pub(super) fn mixture_spread(gaps: &[f64], offset: impl Fn(usize) -> f64) -> f64 {
    let log_w = |g: f64| -0.5 * g * g.abs();
    let top = gaps.iter().map(|&g| log_w(g)).fold(0.0, f64::max);
    let (mut total, mut m2) = ((-top).exp(), 0.0);
    for (c, &g) in gaps.iter().enumerate() {
        let w = (log_w(g) - top).exp();
        let d = offset(c);
        total += w;
        m2 += w * d * d;
    }
    m2 / total
}

/// The confidence of a keypoints-only estimate (the initializer's, or a refinement without a
/// mask): the Laplace covariance of the keypoint reprojection over the joints the keypoints
/// observe (and the camera when estimated), the noise the RMS residual corrected for the
/// parameters fitted (floored at [`KEYPOINT_NOISE_FLOOR_PX`]); the other joints get the σ
/// of a uniform distribution over their range. Owns its buffers (no allocation once warm).
#[derive(Debug, Default)]
pub struct KeypointConfidence {
    ws: [FitWorkspace; 2],
    options: [FitOptions; 2],
    h: [DMatrix<f64>; 2],
    col: [DVector<f64>; 2],
}

impl KeypointConfidence {
    /// Into `out` (its ambiguities emptied into `spare`, which reuses their buffers), for
    /// the estimate `q`, `pose` of a robot whose keypoints observe `observed`.
    #[allow(clippy::too_many_arguments)]
    pub fn compute(
        &mut self,
        model: &RobotModel,
        data: &mut KinematicsData,
        obs: &KeypointObservation,
        observed: &[bool],
        camera_known: bool,
        q: &[f64],
        pose: &Isometry3<f64>,
        out: &mut Confidence,
        spare: &mut Vec<Ambiguity>,
    ) -> Result<(), RobotError> {
        recycle_ambiguities_into(spare, &mut out.ambiguities);
        let slot = usize::from(!camera_known);
        let opts = &mut self.options[slot];
        opts.free_pose = !camera_known;
        opts.iterations = 0;
        opts.free_joints.clear();
        opts.free_joints.extend_from_slice(observed);
        let (r, j) = self.ws[slot].residuals_and_jacobian(model, data, obs, q, pose, opts)?;
        let cols = j.ncols();
        let free = observed.iter().filter(|&&o| o).count();
        let (m, sum_sq) = (r.len(), r.norm_squared());
        // Without residual degrees of freedom, the RMS residual (at the noise floor).
        let sigma = edmpose_geometry::keypoint_fit::residual_noise(sum_sq, m, cols)
            .unwrap_or_else(|| (sum_sq / m.max(1) as f64).sqrt())
            .max(KEYPOINT_NOISE_FLOOR_PX);
        if self.h[slot].shape() != (cols, cols) {
            self.h[slot] = DMatrix::zeros(cols, cols);
        }
        self.h[slot].gemm_tr(sigma.powi(-2), j, j, 0.0);
        // The prior: observed joints uniform over their range, the camera within a radian and
        // a metre.
        let mut c = 0;
        for (jt, &o) in model.joints().iter().zip(observed) {
            if o {
                self.h[slot][(c, c)] += uniform_sigma(&jt.limits).powi(-2);
                c += 1;
            }
        }
        for k in free..cols {
            self.h[slot][(k, k)] += 1.0;
        }
        if self.col[slot].len() != cols {
            self.col[slot] = DVector::zeros(cols);
        }
        let h = std::mem::replace(&mut self.h[slot], DMatrix::zeros(0, 0));
        let chol = h.cholesky();
        let mut diag = |k: usize| -> f64 {
            match &chol {
                Some(ch) => {
                    self.col[slot].fill(0.0);
                    self.col[slot][k] = 1.0;
                    ch.solve_mut(&mut self.col[slot]);
                    self.col[slot][k].max(0.0)
                }
                None => f64::INFINITY,
            }
        };
        out.joint_sigma.clear();
        let mut c = 0;
        for (jt, &o) in model.joints().iter().zip(observed) {
            let cap = uniform_sigma(&jt.limits);
            if o {
                out.joint_sigma.push(diag(c).sqrt().min(cap));
                c += 1;
            } else {
                out.joint_sigma.push(cap);
            }
        }
        out.camera_sigma = (!camera_known).then(|| {
            let r = (free..free + 3).map(&mut diag).sum::<f64>().sqrt();
            let t = (free + 3..free + 6).map(&mut diag).sum::<f64>().sqrt();
            (r, t)
        });
        self.h[slot] = match chol {
            Some(ch) => ch.unpack(),
            None => DMatrix::zeros(cols, cols),
        };
        out.held_sigma.clear();
        out.held_sigma.resize(model.held_joints().len(), 0.0);
        out.noise = NoiseModel {
            keypoint_px: sigma,
            ..NoiseModel::default()
        };
        Ok(())
    }
}

/// The sandwich's tiles are this many correlation lengths (`κ` pixels) on a side.
const TILE_SCALE: f64 = 2.0;

impl Refiner {
    /// The clipped contour residuals of render `k` (signed, refinement pixels) against the
    /// observed field (`raw`: without the boundary offset): in image layout into `res_img`
    /// (NaN off the contour), as a list into `res_abs` and their pixels (raster order) into
    /// `res_idx`; returns the render's size.
    pub(super) fn contour_residuals(&mut self, k: usize, raw: bool) -> (usize, usize) {
        let out = &self.outputs[k];
        let (w, h) = (out.width as usize, out.height as usize);
        let clip = self.config.clip_px;
        let field = if raw { &self.sdt_raw } else { &self.sdt };
        // NaN everywhere but the last call's contour, which goes back to NaN: the image is
        // not swept (its size changes only with the renders').
        if self.res_img.len() == w * h {
            for &i in &self.res_idx {
                self.res_img[i] = f64::NAN;
            }
        } else {
            self.res_img.clear();
            self.res_img.resize(w * h, f64::NAN);
        }
        self.res_abs.clear();
        self.res_idx.clear();
        let (res_img, res_abs, res_idx) = (&mut self.res_img, &mut self.res_abs, &mut self.res_idx);
        for_each_contour(&out.link, w, h, |i| {
            let r = (field[i] + CONTOUR_EDGE_PX).clamp(-clip, clip);
            res_img[i] = r;
            res_abs.push(r);
            res_idx.push(i);
        });
        (w, h)
    }
}

/// The correlation of 8-neighbour contour residuals (each pair once) about `centre`, in
/// 0 … [`MAX_NEIGHBOUR_CORRELATION`]: `res` in image layout, NaN off the contour, `contour`
/// its contour pixels in raster order (visited in that order: the sums are those of a scan
/// of the whole image).
pub(super) fn neighbour_correlation(
    res: &[f64],
    contour: &[usize],
    w: usize,
    h: usize,
    centre: f64,
) -> f64 {
    let (mut cross, mut power) = (0.0, 0.0);
    for &i in contour {
        let (x, y) = (i % w, i / w);
        let a = res[i] - centre;
        let mut pair = |xb: usize, yb: usize| {
            let b = res[yb * w + xb];
            if !b.is_nan() {
                let b = b - centre;
                cross += a * b;
                power += 0.5 * (a * a + b * b);
            }
        };
        if x + 1 < w {
            pair(x + 1, y);
        }
        if y + 1 < h {
            pair(x, y + 1);
            if x + 1 < w {
                pair(x + 1, y + 1);
            }
            if x > 0 {
                pair(x - 1, y + 1);
            }
        }
    }
    if power > 0.0 {
        (cross / power).clamp(0.0, MAX_NEIGHBOUR_CORRELATION)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::{ambiguous_span_sigma, mixture_spread, AMBIGUOUS_SIGMAS};

    /// Every rival inside the noise spans the σ, the farthest setting it; one at or past
    /// the edge of ambiguity, or the evidence's rivals far behind, do not; one the evidence
    /// prefers (a negative gap) does.
    #[test]
    fn every_rival_inside_the_noise_spans_the_sigma() {
        let offsets = [0.3, -2.5, 1.0];
        let at = |c: usize| offsets[c];
        assert_eq!(ambiguous_span_sigma(&[], at), 0.0);
        assert_eq!(ambiguous_span_sigma(&[5.0, 9.0, 3.0], at), 0.0);
        let s = ambiguous_span_sigma(&[1.5, 1.9, 0.2], at);
        assert!((s - 2.5 / 3f64.sqrt()).abs() < 1e-15, "{s}");
        let edge = ambiguous_span_sigma(&[1.5, AMBIGUOUS_SIGMAS, -4.0], at);
        assert!((edge - 1.0 / 3f64.sqrt()).abs() < 1e-15, "{edge}");
    }

    /// No rival, or only rivals far outside the noise, adds nothing; a rival exactly as
    /// likely as the estimate (gap 0) Δ away is a fair two-point mixture, spread Δ²/2 about
    /// the estimate; at the edge of ambiguity (2σ) its weight is e⁻²; a rival the evidence
    /// prefers is weighted as the estimate would be against it, and one it prefers
    /// overwhelmingly puts the whole Δ² on the estimate without overflowing its weight.
    #[test]
    fn rivals_spread_as_a_mixture_weighted_by_their_likelihood() {
        let delta = 0.4;
        assert_eq!(mixture_spread(&[], |_| delta), 0.0);
        assert!(mixture_spread(&[12.0], |_| delta) < 1e-30);
        // A tie: the truth as likely at Δ as at the estimate.
        let tie = mixture_spread(&[0.0], |_| delta);
        assert!((tie - delta * delta / 2.0).abs() < 1e-15, "{tie}");
        let p = (-2.0f64).exp() / (1.0 + (-2.0f64).exp());
        let edge = mixture_spread(&[2.0], |_| delta);
        assert!((edge - p * delta * delta).abs() < 1e-15, "{edge}");
        // A preferred rival weighs as the estimate would against it: the truth is likelier
        // there, so the spread about the estimate is the complement's.
        let preferred = mixture_spread(&[-2.0], |_| delta);
        assert!(
            (preferred - (1.0 - p) * delta * delta).abs() < 1e-15,
            "{preferred} vs {edge}"
        );
        // One the evidence overwhelmingly prefers: the estimate is Δ off.
        let overwhelming = mixture_spread(&[-60.0], |_| delta);
        assert!(
            (overwhelming - delta * delta).abs() < 1e-15,
            "{overwhelming}"
        );
        // Two rivals either side at a tie: three equal points at −Δ, 0, Δ.
        let sym = mixture_spread(&[0.0, 0.0], |c| if c == 0 { -delta } else { delta });
        assert!((sym - 2.0 * delta * delta / 3.0).abs() < 1e-15, "{sym}");
        // Two on one side: the spread about the estimate, not about their mean.
        let one_side = mixture_spread(&[0.0, 0.0], |c| if c == 0 { delta } else { 2.0 * delta });
        assert!(
            (one_side - 5.0 * delta * delta / 3.0).abs() < 1e-15,
            "{one_side}"
        );
    }
}
