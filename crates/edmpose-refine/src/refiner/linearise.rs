//! The linearisations one Levenberg–Marquardt loop steps on: Gauss–Newton with analytic
//! silhouette and keypoint Jacobians, or central finite differences of the objective.

use super::*;

impl Refiner {
    /// The Gauss–Newton system `(JᵀWJ, JᵀWr)` of the full view's objective at the current
    /// render (slot 0), into `sys_h`, `sys_g`: analytic Jacobians of the signed distance at
    /// every rendered contour pixel (kinematic Jacobian of the rendered surface point,
    /// projection, distance-transform gradient; Huber weights, and the region term's
    /// reweighting, see [`Self::gn_system_on`]), plus the weighted keypoint reprojection
    /// residuals.
    pub(super) fn gn_system(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
    ) -> Result<(), RefineError> {
        let sdt = std::mem::take(&mut self.sdt);
        let slot = usize::from(!obs.camera_known);
        let mut h = std::mem::take(&mut self.sys_h[slot]);
        let mut g = std::mem::take(&mut self.sys_g[slot]);
        let out = self.gn_system_on(obs, cam, &sdt, q, pose, w, true, &mut h, &mut g);
        self.sdt = sdt;
        self.sys_h[slot] = h;
        self.sys_g[slot] = g;
        out
    }

    /// The Gauss–Newton system into `h`, `g` against the signed distances `sdt` seen through
    /// `cam` (the full view or the zoomed view of the tip); `kp_weight = 0` leaves the
    /// keypoints out.
    ///
    /// `region`: the objective being linearised has the full view's region term (the pixels
    /// where render and observed mask disagree, [`Self::silhouette_cost`]). Its count has no
    /// derivative pixel by pixel, but near the boundary it is the area between the two
    /// outlines, `Σ |sᵢ|` over the rendered contour (one pixel of area per contour pixel per
    /// pixel of distance): an L1 term on the same residuals, whose gradient is
    /// `sign(sᵢ)·∂sᵢ/∂θ` — the region-based (PWP3D-style) silhouette gradient. It enters as
    /// iteratively reweighted least squares, weight `c_r / max(|sᵢ|, ε)` beside the Huber
    /// weight (`c_r` the region term's weight per contour pixel relative to the contour
    /// term's, `ε` = [`REGION_L1_FLOOR_PX`]). Without it Gauss–Newton steps towards the
    /// contour term's optimum while the steps are judged by both: on the noisy sets the wrist
    /// stalled where the contour term was flat and the region term was not (README, "The
    /// region term in the Gauss–Newton step").
    #[allow(clippy::too_many_arguments)]
    pub(super) fn gn_system_on(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        sdt: &[f64],
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
        region: bool,
        h: &mut DMatrix<f64>,
        g: &mut DVector<f64>,
    ) -> Result<(), RefineError> {
        let Weights { n_ref, kp_weight } = w;
        let free_pose = !obs.camera_known;
        let n = q.len();
        // Columns: the joints, the camera twist when free, the estimated held joints.
        let first_held = n + if free_pose { 6 } else { 0 };
        let cols = first_held + self.held_free.len();
        if h.shape() != (cols, cols) {
            *h = DMatrix::zeros(cols, cols);
        }
        if g.len() != cols {
            *g = DVector::zeros(cols);
        }
        h.fill(0.0);
        g.fill(0.0);
        self.data.held.copy_from_slice(&self.held);
        forward_kinematics(&self.model, &mut self.data, q)?;
        let (w, hh) = (self.config.width as usize, self.config.height as usize);
        let (_, n_c) = self.silhouette_cost_on(0, sdt);
        let scale = n_ref / n_c.max(1) as f64;
        // The region term per contour pixel, relative to the contour term: the objective
        // gives it `region_weight / observed contour` per pixel of area against `1 / n_c` per
        // contour pixel's Huber cost.
        let region_share = if region {
            self.config.region_weight * n_c as f64 / self.observed_contour_px
        } else {
            0.0
        };
        let rot = pose.rotation.to_rotation_matrix();
        // One row buffer per camera mode (the tip polish holds the camera, the main loop may
        // not): neither is resized once warm.
        let slot = usize::from(free_pose);
        let mut row = std::mem::take(&mut self.rows[slot]);
        if row.len() != cols {
            row = DVector::zeros(cols);
        }
        // The contour off the image's border (the field's gradient needs both neighbours).
        let mut contour = std::mem::take(&mut self.lin_contour);
        contour.clear();
        for_each_contour(&self.outputs[0].link, w, hh, |i| {
            let (x, y) = (i % w, i / w);
            if x > 0 && x + 1 < w && y > 0 && y + 1 < hh {
                contour.push(i);
            }
        });
        for &i in &contour {
            let (x, y) = (i % w, i / w);
            {
                let s = (sdt[i] + CONTOUR_EDGE_PX).clamp(-self.config.clip_px, self.config.clip_px);
                if s.abs() >= self.config.clip_px {
                    continue;
                }
                let grad = Vector2::new(
                    0.5 * (sdt[i + 1] - sdt[i - 1]),
                    0.5 * (sdt[i + w] - sdt[i - w]),
                );
                let link = self.outputs[0].link[i] as usize - 1;
                let pl = self.outputs[0].point_in_link[i];
                let p_link = Point3::new(pl[0] as f64, pl[1] as f64, pl[2] as f64);
                let p_cam = pose * (self.data.base_from_link[link] * p_link);
                if p_cam.z <= 1e-3 {
                    continue;
                }
                let (_, jp) = cam.project_with_jacobian(&p_cam);
                // d s / d p_cam = ∇sᵀ · Jπ.
                let a = Vector3::new(
                    grad.x * jp[0][0] + grad.y * jp[1][0],
                    grad.x * jp[0][1] + grad.y * jp[1][1],
                    grad.x * jp[0][2] + grad.y * jp[1][2],
                );
                point_jacobian(&self.model, &self.data, link, &p_link, &mut self.jac)?;
                for c in 0..n {
                    row[c] = a.dot(&(rot * self.jac[c]));
                }
                if free_pose {
                    let wv = p_cam.coords.cross(&a);
                    for c in 0..3 {
                        row[n + c] = wv[c];
                        row[n + 3 + c] = a[c];
                    }
                }
                if !self.held_free.is_empty() {
                    held_point_jacobian(
                        &self.model,
                        &self.data,
                        link,
                        &p_link,
                        &mut self.held_jac,
                    )?;
                    for (c, &k) in self.held_free.iter().enumerate() {
                        row[first_held + c] = a.dot(&(rot * self.held_jac[k]));
                    }
                }
                let weight = scale
                    * ((self.config.huber_px / s.abs().max(1e-9)).min(1.0)
                        + region_share / s.abs().max(REGION_L1_FLOOR_PX));
                h.ger(weight, &row, &row, 1.0);
                g.axpy(weight * s, &row, 1.0);
                if let Some(ty) = y.checked_div(self.tile_px) {
                    // The confidence's per-tile gradients (see `uncertainty_at_slot0`).
                    let t = ty * w.div_ceil(self.tile_px) + x / self.tile_px;
                    for c in 0..cols {
                        self.tile_g[(t, c)] += weight * s * row[c];
                        self.offset_g[c] += weight * row[c];
                    }
                }
            }
        }
        self.rows[slot] = row;
        self.lin_contour = contour;
        if kp_weight == 0.0 {
            return Ok(());
        }
        // Keypoints.
        let kobs = KeypointObservation {
            keypoint_links: &self.keypoint_links,
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
        };
        self.kp_all_free.free_pose = free_pose;
        let (r, jk) = self.kp_ws[slot].residuals_and_jacobian(
            &self.model,
            &mut self.data,
            &kobs,
            q,
            pose,
            &self.kp_all_free,
        )?;
        // The keypoints do not depend on the held joints: their block is the leading one.
        h.view_mut((0, 0), (first_held, first_held))
            .gemm_tr(kp_weight, jk, jk, 1.0);
        g.rows_mut(0, first_held).gemv_tr(kp_weight, jk, r, 1.0);
        Ok(())
    }

    /// The finite-difference baseline on the same objective, into `sys_h`, `sys_g`: central
    /// differences of the objective along each parameter (all `2·cols` perturbed states
    /// rendered in batches) give the gradient and the diagonal curvature; the system is that
    /// diagonal Newton model, with the curvature floored at `|g|/(4h)` where the
    /// pixel-quantised objective shows none (a step of at most four probe widths).
    /// `joints_only`: the camera's columns (when free) are not probed. Columns not probed
    /// (those, and the estimated held joints, which the Gauss–Newton system has last) take
    /// no step: unit curvature, zero gradient. The system has the Gauss–Newton system's
    /// shape, so alternating the two resizes nothing.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn fd_system(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
        f0: f64,
        joints_only: bool,
    ) -> Result<(), RefineError> {
        let free_pose = !obs.camera_known;
        let n = q.len();
        let first_held = n + if free_pose { 6 } else { 0 };
        let cols = first_held + self.held_free.len();
        let probed = if joints_only { n } else { first_held };
        let probe = |c: usize| -> f64 {
            if c < n {
                FD_JOINT_RAD
            } else if c < n + 3 {
                FD_ROTATION_RAD
            } else {
                FD_TRANSLATION_M
            }
        };
        let mut states = std::mem::take(&mut self.cands);
        states.reset(n);
        let slot = usize::from(free_pose);
        if self.step[slot].len() != cols {
            self.step[slot] = DVector::zeros(cols);
        }
        for c in 0..probed {
            for sign in [1.0, -1.0] {
                self.step[slot].fill(0.0);
                self.step[slot][c] = sign * probe(c);
                let t = states.push(q, *pose);
                let p = apply_step_into(
                    &self.model,
                    q,
                    pose,
                    &self.all_joints,
                    free_pose,
                    &self.step[slot],
                    t,
                );
                *states.pose_mut(states.len() - 1) = p;
            }
        }
        let mut values = std::mem::take(&mut self.values);
        self.objectives_of(obs, cam, &states, w, &mut values)?;
        if self.sys_h[slot].shape() != (cols, cols) {
            self.sys_h[slot] = DMatrix::zeros(cols, cols);
        }
        if self.sys_g[slot].len() != cols {
            self.sys_g[slot] = DVector::zeros(cols);
        }
        let (h, g) = (&mut self.sys_h[slot], &mut self.sys_g[slot]);
        h.fill(0.0);
        g.fill(0.0);
        for c in probed..cols {
            h[(c, c)] = 1.0;
        }
        for c in 0..probed {
            let (fp, fm, d) = (values[2 * c], values[2 * c + 1], probe(c));
            // A probe clamped at a joint limit moved less: use the actual spacing.
            let (dp, dm) = if c < n {
                (
                    states.joints(2 * c)[c] - q[c],
                    q[c] - states.joints(2 * c + 1)[c],
                )
            } else {
                (d, d)
            };
            let span = dp + dm;
            if span <= 1e-12 {
                h[(c, c)] = 1.0;
                continue;
            }
            g[c] = (fp - fm) / span;
            let curvature = 2.0 * (fp * dm + fm * dp - f0 * span) / (dp * dm * span).max(1e-18);
            h[(c, c)] = curvature.max(g[c].abs() / (4.0 * d)).max(1e-9);
        }
        self.values = values;
        self.cands = states;
        Ok(())
    }
}
