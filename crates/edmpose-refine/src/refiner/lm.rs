//! The Levenberg–Marquardt loop every refinement runs: the start, the fixed iterations of
//! damped steps (λ/10, λ and 10λ rendered as one batch, the best kept if it lowers the
//! objective; a stalled Gauss–Newton step probed by finite differences) with the global
//! searches scheduled between them, and for an estimate the challenges and the confidence
//! after them; each stage charged its time and renders.

use super::challenges::Walk;
use super::*;

impl Refiner {
    /// One Levenberg–Marquardt step from the system just linearised at (`q`, `pose`): the
    /// steps at λ/10, λ and 10λ rendered in one batch and the best kept if it lowers
    /// `current` under `w` (`q`, `pose`, the held joints and `current` updated, the damping
    /// carried on). Returns the accepted trial's slot (its silhouette there); the accepted
    /// state is also rendered fully into slot 0 when `render_accepted` (the next
    /// linearisation needs it).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn damped_trials(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        damping: &mut Damping,
        render_accepted: bool,
    ) -> Result<Option<usize>, RefineError> {
        let free_pose = !obs.camera_known;
        let n = q.len();
        let mu = damping.lambda;
        let mus = [mu * 0.1, mu, mu * 10.0];
        let mut trials = std::mem::take(&mut self.trials);
        trials.reset(n);
        self.trial_held.clear();
        for m in mus {
            let slot = usize::from(free_pose);
            if !damped_step(
                &mut self.factor[slot],
                &self.sys_h[slot],
                &self.sys_g[slot],
                m,
                1e-6,
                &mut self.step[slot],
            ) {
                self.step[slot].fill(0.0);
            }
            let t = trials.push(q, *pose);
            let p = apply_step_into(
                &self.model,
                q,
                pose,
                &self.all_joints,
                free_pose,
                &self.step[slot],
                t,
            );
            *trials.pose_mut(trials.len() - 1) = p;
            // The held joints' part of the step (after the pose's), inside their range.
            let first_held = n + if free_pose { 6 } else { 0 };
            let nh = self.held.len();
            let base = self.trial_held.len();
            self.trial_held.extend_from_slice(&self.held);
            if self.step[slot].len() == first_held + self.held_free.len() {
                for (a, &k) in self.held_free.iter().enumerate() {
                    let l = self.model.held_joints()[k].limits;
                    self.trial_held[base + k] =
                        l.clamp(self.held[k] + self.step[slot][first_held + a]);
                }
            }
            debug_assert_eq!(self.trial_held.len(), base + nh);
        }
        let nh = self.held.len();
        let mut hyps = Batch::default();
        for t in 0..3 {
            hyps.push(
                Hypothesis::new(trials.joints(t), trials.pose(t))
                    .with_held(&self.trial_held[t * nh..(t + 1) * nh]),
            );
        }
        self.renderer.render_checked(
            &self.model,
            cam,
            hyps.as_slice(),
            &mut self.outputs[1..4],
            Readback::Coverage,
        )?;
        let mut best: Option<(f64, usize)> = None;
        for t in 0..3 {
            let (s, _) = self.silhouette_cost(1 + t);
            let f = w.objective(
                s,
                self.keypoint_cost(obs, trials.joints(t), &trials.pose(t))?,
            );
            if f < *current && best.is_none_or(|(b, _)| f < b) {
                best = Some((f, t));
            }
        }
        let accepted = match best {
            Some((f, t)) => {
                q.copy_from_slice(trials.joints(t));
                *pose = trials.pose(t);
                self.held
                    .copy_from_slice(&self.trial_held[t * nh..(t + 1) * nh]);
                self.data.held.copy_from_slice(&self.held);
                *current = f;
                if render_accepted {
                    // The next linearisation needs the surface points: render the step
                    // fully.
                    self.render_slot0(cam, q, pose)?;
                }
                damping.set(mus[t]);
                Some(1 + t)
            }
            None => {
                damping.rejected();
                None
            }
        };
        self.trials = trials;
        Ok(accepted)
    }

    /// After a Gauss–Newton step whose every damping the render rejected: the objective
    /// linearised again by central finite differences at the same state, and one damped step
    /// from that (fresh damping), as [`Self::damped_trials`] takes it. Why: the Gauss–Newton
    /// model is the contour's; on a frame whose mask an occluder cuts or whose region term
    /// disagrees with the contour's residuals, its step can point where the rendered
    /// objective does not fall, and the loop then only damps harder at the same state (Kinect
    /// frame 70, calibrated camera: stuck at 4665 for ten iterations on the shoulder's
    /// other elbow, while the finite-difference solver reaches 4008 on the right one).
    /// The probes see the objective itself. A state whose probe already failed is not probed
    /// again (the same probes would fail the same way). Nothing with the finite-difference
    /// solver (its step was that already).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn probe_trials(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        render_accepted: bool,
    ) -> Result<Option<usize>, RefineError> {
        if self.config.solver != Solver::GaussNewton {
            return Ok(None);
        }
        if self.probed.is(*current, pose, q, &self.held) {
            return Ok(None);
        }
        self.fd_system(obs, cam, q, pose, w, *current, true)?;
        let mut damping = Damping::new(1e-2, 1.0, 100.0, 1e-6, 1e6);
        let (f0, pose0) = (*current, *pose);
        let accepted =
            self.damped_trials(obs, cam, q, pose, w, current, &mut damping, render_accepted)?;
        if accepted.is_none() {
            self.probed.set(f0, &pose0, q, &self.held);
        }
        Ok(accepted)
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn refine_with(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        held0: &[f64],
        iterations: usize,
        run: Run,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        self.model.check_joints(q0)?;
        self.check_observation(obs)?;
        self.reset_held_to(held0)?;
        // A start outside the limits (a perturbed or predicted configuration) is brought
        // inside first: the refinement only visits configurations the robot can take.
        let mut start = std::mem::take(&mut self.start_q);
        start.clear();
        start.extend(
            q0.iter()
                .zip(self.model.joints())
                .map(|(v, j)| j.limits.clamp(*v)),
        );
        let out = self.refine_clamped(obs, &start, pose0, iterations, run, report);
        self.start_q = start;
        out
    }

    pub(super) fn refine_clamped(
        &mut self,
        obs: &RefineEvidence,
        q0: &[f64],
        pose0: &Isometry3<f64>,
        iterations: usize,
        run: Run,
        report: &mut RefineReport,
    ) -> Result<(), RefineError> {
        let global = matches!(run, Run::Estimate | Run::Confidence(..));
        let start_chosen = self.start_chosen.take();
        report.held.clear();
        report.held.extend_from_slice(&self.held);
        report.stages.clear();
        let Some(mask) = obs.mask else {
            return self.keypoints_only(obs, q0, pose0, iterations, report);
        };
        let mut meter = Meter::start(&self.renderer);
        let mut stages = StageProfile::default();
        let Start {
            cam,
            w,
            objective: f0,
        } = self.begin(obs, mask, q0, pose0, run)?;
        meter.charge(&self.renderer, &mut stages, Stage::Prepare);
        let n_kp = obs.pixels.iter().filter(|p| p.is_some()).count().max(1);
        let iou_initial = self.iou(0);
        self.twin_counts.clear();
        self.settled_rivals.reset(q0.len());
        if run == Run::Estimate {
            self.challenge_losers.reset(q0.len());
        }
        self.gauge_align = None;
        self.probed.objective = f64::NAN;
        let RefineReport {
            joints: q,
            objective,
            confidence,
            ..
        } = report;
        self.recycle_ambiguities(confidence);
        q.clear();
        q.extend_from_slice(q0);
        let mut pose = *pose0;
        let mut current = f0;
        objective.clear();
        objective.push(current);
        // Three damped steps per iteration, one render batch: λ/10, λ, 10λ; the winner's λ
        // carries on, and a batch that lowers nothing damps 100× more.
        let mut damping = Damping::new(1e-2, 1.0, 100.0, 1e-6, 1e6);
        // Where the final state's silhouette is: slot 0, or the last accepted trial's slot.
        let mut final_slot = 0;
        // The global searches over what keypoints cannot tell (gauge, singular splits, aliases,
        // unobserved joints) run first, before an alignment biases the comparison towards the
        // start; the tip search after one alignment (its zoomed view is centred on the
        // current tip, which must be in place), or first too when there is one iteration.
        // A start whose keypoints are off (a perturbed or random start, not the initializer's
        // fit) is aligned once before any search: raw candidates compare fairly only once the
        // keypoints are in place.
        let start_rms_px = (self.keypoint_cost(obs, q0, pose0)? / n_kp as f64).sqrt();
        let first = usize::from(start_rms_px > SEARCH_START_RMS_PX && iterations >= 2);
        let (restart_at, tip_at) = if global {
            (first, (first + 1).min(iterations.saturating_sub(1)))
        } else {
            (usize::MAX, usize::MAX)
        };
        for it in 0..iterations {
            if it == restart_at && !obs.camera_known && !self.gauges.is_empty() {
                self.gauge_sweep(obs, &cam, q, &mut pose, w, &mut current)?;
                self.gauge_fine(obs, mask, q, &mut pose, w, &mut current)?;
                meter.charge(&self.renderer, &mut stages, Stage::Gauge);
            }
            if it == restart_at {
                self.singular_sweep(obs, &cam, q, &pose, w, &mut current)?;
                meter.charge(&self.renderer, &mut stages, Stage::Singular);
                self.multi_start(obs, &cam, q, &mut pose, w, &mut current)?;
                meter.charge(&self.renderer, &mut stages, Stage::MultiStart);
            }
            if it == tip_at {
                // The hand's turn is judged with the fingers as open as they look, and the
                // opening again with the hand turned right.
                self.held_search(obs, mask, q, &pose, w, &mut current)?;
                meter.charge(&self.renderer, &mut stages, Stage::Held);
                let turned = current;
                self.tip_search(obs, mask, q, &pose, w, &mut current)?;
                meter.charge(&self.renderer, &mut stages, Stage::Tip);
                // Again only if the hand turned (else the same view scores the same fingers).
                if current != turned {
                    self.held_search(obs, mask, q, &pose, w, &mut current)?;
                    meter.charge(&self.renderer, &mut stages, Stage::Held);
                }
            }
            // The boundary offset again where the state now is (the start's was read where
            // the fit may still be off), and the current objective under it.
            let m = self.boundary_offset_at(0);
            if m != self.boundary_px {
                self.set_boundary_offset(m);
                let (s, _) = self.silhouette_cost(0);
                current = w.objective(s, self.keypoint_cost(obs, q, &pose)?);
                if let Some(last) = objective.last_mut() {
                    *last = current;
                }
            }
            // Linearise at the current render (slot 0).
            match self.config.solver {
                Solver::GaussNewton => self.gn_system(obs, &cam, q, &pose, w)?,
                Solver::FiniteDifference => {
                    self.fd_system(obs, &cam, q, &pose, w, current, false)?
                }
            }
            if run == Run::Track && it + 1 == iterations {
                // Tracking: the confidence at the last linearisation (its full render is
                // there; the step from it is small).
                self.uncertainty_at_slot0(obs, &cam, q, &pose, w, confidence)?;
            }
            // Three damped steps, rendered in one batch.
            let accepted = self.damped_trials(
                obs,
                &cam,
                q,
                &mut pose,
                w,
                &mut current,
                &mut damping,
                it + 1 < iterations,
            )?;
            let accepted = match accepted {
                None if run != Run::Track => self.probe_trials(
                    obs,
                    &cam,
                    q,
                    &mut pose,
                    w,
                    &mut current,
                    it + 1 < iterations,
                )?,
                a => a,
            };
            if let (Some(slot), true) = (accepted, it + 1 == iterations) {
                // The last step: its silhouette is all the IoU needs.
                final_slot = slot;
            }
            objective.push(current);
            meter.charge(&self.renderer, &mut stages, Stage::Steps);
        }
        if global {
            // The initializer's other starts (other basins its keypoint fit could not rule
            // out), the best of them stepped, against the estimate by the full objective;
            // then the tip joint's half-turn twin, the gauge's best other turn, the shoulder's
            // other configurations and the wrist's turns, against the estimate, by the full
            // objective after their own steps; then the twins decided
            // at the image's own resolution;
            // then the chosen state rendered fully for the final IoU, the confidence and the
            // competitors.
            // With an unknown camera only: a calibrated camera leaves the keypoint fit eight
            // degrees of freedom of its fourteen, and there the other starts the challenge
            // took were the mask's ties (README, "The initializer's other basins, stepped").
            let start_chosen =
                start_chosen.filter(|_| self.config.starts_challenge && !obs.camera_known);
            if let (true, Some(chosen)) = (iterations > 0, start_chosen) {
                if self.starts_challenge(obs, &cam, q, &mut pose, w, &mut current, chosen)? {
                    if let Some(last) = objective.last_mut() {
                        *last = current;
                    }
                }
            }
            if iterations > 0 && self.twin_challenge(obs, &cam, q, &mut pose, w, &mut current)? {
                if let Some(last) = objective.last_mut() {
                    *last = current;
                }
            }
            if iterations > 0 && self.gauge_challenge(obs, &cam, q, &mut pose, w, &mut current)? {
                if let Some(last) = objective.last_mut() {
                    *last = current;
                }
            }
            if iterations > 0
                && self.shoulder_challenge(obs, &cam, q, &mut pose, w, &mut current)?
            {
                if let Some(last) = objective.last_mut() {
                    *last = current;
                }
            }
            if iterations > 0
                && self.config.wrist_turns
                && self.wrist_challenge(obs, &cam, q, &mut pose, w, &mut current)?
            {
                if let Some(last) = objective.last_mut() {
                    *last = current;
                }
            }
            // With a calibrated camera, the singular split walked by half steps of its sweep
            // while each wins (as the polish walks it at the mask's resolution): the sweep and
            // the challenge leave it a step off, and the polish's rivals and twins then start
            // from the wrong shoulder. Not with an unknown camera, where joint 1 is also the
            // gauge that the gauge's searches set: there the coarse split walk moved it against
            // them and measured worse (README, "The polish's walks").
            if iterations > 0
                && obs.camera_known
                && self.walk(obs, &cam, q, &mut pose, w, &mut current, Walk::Split)?
            {
                if let Some(last) = objective.last_mut() {
                    *last = current;
                }
            }
            meter.charge(&self.renderer, &mut stages, Stage::Challenges);
            if iterations > 0 && self.config.native_twins {
                self.native_twin_choice(obs, mask, q, &pose, false)?;
                meter.charge(&self.renderer, &mut stages, Stage::NativeTwins);
            }

            // With no iterations slot 0 still holds the start's full render (`begin`).
            if iterations > 0 {
                self.render_slot0(&cam, q, &pose)?;
            }
            report.iou_final = self.iou(0);
            self.uncertainty_at_slot0(obs, &cam, q, &pose, w, confidence)?;
            self.competitors(obs, &cam, q, &pose, 0, true, confidence)?;
            meter.charge(&self.renderer, &mut stages, Stage::Confidence);
            if matches!(run, Run::Confidence(..)) {
                // A state the estimate's twin decision did not see: its twins weighed at
                // the image's resolution, as the estimate's were (listed or not, they widen
                // the tip's σ by their likelihood).
                self.weigh_twins(obs, mask, q, &pose, confidence, true)?;
                meter.charge(&self.renderer, &mut stages, Stage::NativeTwins);
            }
        } else if let Run::Polish(_) = run {
            report.iou_final = self.iou(final_slot);
            // The rivals, then the answer's own render for the IoU if they moved it.
            let polished = current;
            self.rivals_challenge(obs, &cam, mask, q, &mut pose, w, &mut current)?;
            if current != polished {
                if let Some(last) = objective.last_mut() {
                    *last = current;
                }
                self.render_slot0(&cam, q, &pose)?;
                report.iou_final = self.iou(0);
            }
            meter.charge(&self.renderer, &mut stages, Stage::Polish);
        } else {
            if iterations == 0 {
                self.uncertainty_at_slot0(obs, &cam, q, &pose, w, confidence)?;
            }
            report.iou_final = self.iou(final_slot);
            // Tracking: the tip joint's twins only (the aliases, the gauge's turns and the
            // singular splits are discrete jumps a tracked arm does not make between frames;
            // they are checked when the estimate is (re)acquired); a twin within the noise
            // is decided again at the image's resolution.
            self.competitors(obs, &cam, q, &pose, final_slot, false, confidence)?;
            meter.charge(&self.renderer, &mut stages, Stage::Confidence);
            // Weighed, not decided: the tracker does that over frames.
            self.weigh_twins(obs, mask, q, &pose, confidence, false)?;
            meter.charge(&self.renderer, &mut stages, Stage::NativeTwins);
        }
        report.stages = stages;
        report.held.clear();
        report.held.extend_from_slice(&self.held);
        report.camera_from_base = pose;
        report.iou_initial = iou_initial;
        report.used_mask = true;
        Ok(())
    }
}

impl Refiner {
    /// Where the twins are decided at the image's resolution and the last competitors list
    /// the tip joint's twin (one within the noise), or `always`: the twins weighed there (`q`
    /// stays), then the competitors selected again from that evidence.
    fn weigh_twins(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &mut [f64],
        pose: &Isometry3<f64>,
        confidence: &mut Confidence,
        always: bool,
    ) -> Result<(), RefineError> {
        let tip_joint = q.len() - 1;
        let twin_open = always
            || confidence
                .ambiguities
                .iter()
                .any(|a| a.joints == [tip_joint]);
        if twin_open && self.config.native_twins {
            self.native_twin_choice(obs, mask, q, pose, true)?;
            self.select_ambiguities(q, confidence);
        }
        Ok(())
    }
}

/// Charges a refinement's stages with the time and renders since its last charge.
pub(super) struct Meter {
    at: std::time::Instant,
    renders: RenderCount,
}

impl Meter {
    pub(super) fn start(renderer: &CountingRenderer) -> Self {
        Self {
            at: std::time::Instant::now(),
            renders: renderer.count(),
        }
    }

    pub(super) fn charge(
        &mut self,
        renderer: &CountingRenderer,
        stages: &mut StageProfile,
        stage: Stage,
    ) {
        let (now, renders) = (std::time::Instant::now(), renderer.count());
        stages.charge(
            stage,
            (now - self.at).as_secs_f64() * 1e3,
            renders.since(self.renders),
        );
        self.at = now;
        self.renders = renders;
    }
}
