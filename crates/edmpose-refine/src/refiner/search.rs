//! The global searches over what keypoints cannot tell, each a batched render of candidates
//! kept only if the full objective drops: the camera gauge (coarse sweep, fine in the base's
//! view), singular joint pairs, exact aliases with the unobserved joints over a grid, and in
//! the tip's view the unobserved joints and the held joints. What each moves is what its
//! candidates change; the CPU rasterizer draws the rest once per batch.

use super::*;

impl Refiner {
    /// Choose the unobserved joints (the Panda's joint 7) in a magnified view of the tip link:
    /// at the refinement's resolution a turn of the hand moves it by less than a pixel. The
    /// candidates over each joint's range are scored on their silhouettes in the zoomed view;
    /// the best is kept (written into `q`, `current`) if the full objective does not rise.
    pub(super) fn tip_search(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &mut [f64],
        pose: &Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        if self.unobserved.is_empty() || self.config.tip_zoom <= 1.0 {
            return Ok(());
        }
        forward_kinematics(&self.model, &mut self.data, q)?;
        let tip = pose * self.data.link_origin(self.model.tip_link());
        let Some(zoom) = self.zoom_on(obs, mask, &tip) else {
            return Ok(());
        };
        let zsdt = std::mem::take(&mut self.zoom_sdt);
        let zcontour = std::mem::take(&mut self.zoom_contour);
        let mut cands = std::mem::take(&mut self.cands);
        let mut chosen = std::mem::take(&mut self.chosen);
        let unobserved = std::mem::take(&mut self.unobserved);
        let result = self.tip_choose(
            &zoom,
            q,
            pose,
            &zsdt,
            &zcontour,
            &unobserved,
            &mut cands,
            &mut chosen,
        );
        self.zoom_sdt = zsdt;
        self.zoom_contour = zcontour;
        self.cands = cands;
        self.unobserved = unobserved;
        if let Err(e) = result {
            self.chosen = chosen;
            return Err(e);
        }
        // Back to the full view (the zoomed renders used slot 0).
        let found = self.keep_if_better(obs, (q, pose), (&chosen, pose), w, *current);
        if let Ok(Some(f)) = found {
            *current = f;
            q.copy_from_slice(&chosen);
        }
        self.chosen = chosen;
        found.map(|_| ())
    }

    /// Choose the estimated held joints (the Panda's finger opening) in the magnified view of
    /// the tip, one after the other: the current value and `BATCH − 1` bin centres of its
    /// range, then ±1, 2, 3 quarter bins around the winner, scored on both directions of
    /// contour alignment; the best is kept if the full objective does not rise. Gauss–Newton
    /// then refines it with everything else.
    pub(super) fn held_search(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        if self.held_free.is_empty() || self.config.tip_zoom <= 1.0 {
            return Ok(());
        }
        self.data.held.copy_from_slice(&self.held);
        forward_kinematics(&self.model, &mut self.data, q)?;
        let tip = pose * self.data.link_origin(self.model.tip_link());
        let Some(zoom) = self.zoom_on(obs, mask, &tip) else {
            return Ok(());
        };
        let zsdt = std::mem::take(&mut self.zoom_sdt);
        let zcontour = std::mem::take(&mut self.zoom_contour);
        let mut best = std::mem::take(&mut self.held_best);
        best.clear();
        best.extend_from_slice(&self.held);
        let k = BATCH as usize - 1;
        let mut result = Ok(());
        for fi in 0..self.held_free.len() {
            let j = self.held_free[fi];
            let l = self.model.held_joints()[j].limits;
            let (lo, hi) = if l.is_bounded() {
                (l.lower_rad, l.upper_rad)
            } else {
                (-std::f64::consts::PI, std::f64::consts::PI)
            };
            // Coarse: the current value and `k` bin centres of the range; fine: the winner and
            // ±1, 2, 3 steps of a quarter bin around it (covering the winner's bin).
            for pass in 0..2 {
                self.held_cands.clear();
                self.held_cands.extend_from_slice(&best);
                let centre = best[j];
                let bin = (hi - lo) / k as f64;
                let values = if pass == 0 { k } else { 6 };
                for v in 0..values {
                    let base = self.held_cands.len();
                    self.held_cands.extend_from_slice(&best);
                    self.held_cands[base + j] = if pass == 0 {
                        lo + bin * (v as f64 + 0.5)
                    } else {
                        let quarter = [-3.0, -2.0, -1.0, 1.0, 2.0, 3.0][v];
                        (centre + quarter * 0.25 * bin).clamp(lo, hi)
                    };
                }
                if let Err(e) = self.held_pass(&zoom, q, pose, &zsdt, &zcontour, &mut best) {
                    result = Err(e);
                    break;
                }
            }
            if result.is_err() {
                break;
            }
        }
        self.zoom_sdt = zsdt;
        self.zoom_contour = zcontour;
        if result.is_ok() {
            // Back to the full view (the zoomed renders used slot 0).
            let held = std::mem::take(&mut self.held);
            match self.keep_if_better_held(obs, (q, pose), (q, pose), (&held, &best), w, *current) {
                Ok(Some(f)) => {
                    *current = f;
                    let mut held = held;
                    held.copy_from_slice(&best);
                    self.held = held;
                }
                Ok(None) => self.held = held,
                Err(e) => {
                    self.held = held;
                    result = Err(e);
                }
            }
            self.data.held.copy_from_slice(&self.held);
        }
        self.held_best = best;
        result
    }

    /// Render the held-joint candidates in `held_cands` (one batch, joints `q`) through
    /// `zoom` and write the best by [`Self::symmetric_cost`] into `best`.
    pub(super) fn held_pass(
        &mut self,
        zoom: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        zsdt: &[f64],
        zcontour: &[usize],
        best: &mut [f64],
    ) -> Result<(), RefineError> {
        let nh = best.len();
        let count = self.held_cands.len() / nh.max(1);
        let mut batch = Batch::default();
        for c in 0..count {
            batch.push(Hypothesis::new(q, *pose).with_held(&self.held_cands[c * nh..(c + 1) * nh]));
        }
        self.renderer.render_checked(
            &self.model,
            zoom,
            batch.as_slice(),
            &mut self.outputs[..count],
            Readback::Coverage,
        )?;
        let mut win = (f64::INFINITY, 0usize);
        for c in 0..count {
            let cost = self.symmetric_cost(c, zsdt, zcontour, win.0);
            if cost < win.0 {
                win = (cost, c);
            }
        }
        best.copy_from_slice(&self.held_cands[win.1 * nh..(win.1 + 1) * nh]);
        Ok(())
    }

    /// The tip search in the zoomed view `zoom` (signed distances `zsdt`, contour
    /// `zcontour`), from `q`: the choice into `chosen`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn tip_choose(
        &mut self,
        zoom: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        zsdt: &[f64],
        zcontour: &[usize],
        unobserved: &[usize],
        cands: &mut States,
        chosen: &mut Vec<f64>,
    ) -> Result<(), RefineError> {
        // A 1D sweep per unobserved joint, in chain order (joints nearer the tip see the
        // previous one's choice). In the zoomed view a joint's basin is narrow (on the UR5's
        // wrist 2, 5° off the minimum raises the score by half), so one coarse winner is a
        // gamble on where the grid falls. So: the current value and bin centres of the range
        // spaced 4 fine steps apart (the fine steps around neighbouring samples meet), then
        // the best `TIP_BASINS` distinct basins refined by ±1, 2 fine steps each, then the
        // winner against its half turn (the hand's near-symmetry), each side polished by
        // Gauss–Newton in this view and the two compared only then: a sample 4° off the
        // truth can score worse than one 5° off its twin, so the twins are compared at their
        // minima, not on the grid.
        chosen.clear();
        chosen.extend_from_slice(q);
        let mut scores = std::mem::take(&mut self.tip_scores);
        let mut twin = std::mem::take(&mut self.tip_twin);
        let result = unobserved.iter().try_for_each(|&i| {
            let view = (zoom, zsdt, zcontour);
            self.tip_sweep(view, pose, i, cands, chosen, &mut scores, &mut twin)
        });
        self.tip_scores = scores;
        self.tip_twin = twin;
        result?;
        // The unobserved joints polished together (each was polished alone above).
        if unobserved.len() > 1 {
            self.tip_polish(
                zoom,
                pose,
                zsdt,
                unobserved,
                chosen,
                cands,
                ZOOM_GN_ITERATIONS,
            )?;
        }
        Ok(())
    }

    /// The tip search's sweep of unobserved joint `i` in the zoomed view `(zoom, zsdt,
    /// zcontour)`, from `chosen` (written back with the choice): coarse samples, the best
    /// basins' fine steps, the winner against its polished half turn (see
    /// [`Self::tip_choose`]). `scores` and `twin` are scratch.
    #[allow(clippy::too_many_arguments)]
    fn tip_sweep(
        &mut self,
        view: (&PinholeIntrinsics, &[f64], &[usize]),
        pose: &Isometry3<f64>,
        i: usize,
        cands: &mut States,
        chosen: &mut [f64],
        scores: &mut Vec<(f64, f64)>,
        twin: &mut Vec<f64>,
    ) -> Result<(), RefineError> {
        let (zoom, zsdt, zcontour) = view;
        let d = FINE_STEP_RAD;
        let l = self.model.joints()[i].limits;
        let (lo, hi) = l.search_range();
        let k = ((hi - lo) / (4.0 * d)).ceil().max(1.0) as usize;
        let spacing = (hi - lo) / k as f64;
        // Coarse: sample 0 is the current value, sample v ≥ 1 bin centre v − 1.
        scores.clear();
        let current = chosen[i];
        let coarse = |v: usize| {
            if v == 0 {
                current
            } else {
                bin_centre(&l, v - 1, k)
            }
        };
        self.scores_of(view, chosen, pose, i, k + 1, coarse, cands, scores)?;
        // The best sample of each of up to `TIP_BASINS` basins, more than 1.5 coarse steps
        // apart (a basin's neighbouring samples are one basin).
        let mut basins = [(f64::NAN, f64::NAN); TIP_BASINS];
        let mut found = 0;
        while found < TIP_BASINS {
            let next = scores
                .iter()
                .filter(|&&(_, value)| {
                    basins[..found]
                        .iter()
                        .all(|&(_, b)| turn_distance(value, b) > 1.5 * spacing)
                })
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let Some(&best) = next else { break };
            basins[found] = best;
            found += 1;
        }
        // Fine: ±1, 2 fine steps around each basin's sample (whose score is kept).
        scores.clear();
        scores.extend_from_slice(&basins[..found]);
        const OFFSETS: [f64; 4] = [-2.0, -1.0, 1.0, 2.0];
        let fine = |f: usize| {
            let (basin, offset) = (f / OFFSETS.len(), OFFSETS[f % OFFSETS.len()]);
            nearest_within_limits(basins[basin].1 + offset * d, &l)
        };
        let count = found * OFFSETS.len();
        self.scores_of(view, chosen, pose, i, count, fine, cands, scores)?;
        if let Some(&(_, value)) = scores.iter().min_by(|a, b| a.0.total_cmp(&b.0)) {
            chosen[i] = value;
        }
        // The winner's half turn, ±1 fine step; the best of those and the winner each
        // polished alone, then compared.
        let flip = chosen[i] + std::f64::consts::PI;
        cands.reset(chosen.len());
        for v in [flip - d, flip, flip + d] {
            let c = cands.push(chosen, *pose);
            c[i] = nearest_within_limits(v, &l);
        }
        let far = self.best_in_view(zoom, cands, zsdt, zcontour)?;
        twin.clear();
        twin.extend_from_slice(chosen);
        twin[i] = cands.joints(far)[i];
        let joint = [i];
        self.tip_polish(zoom, pose, zsdt, &joint, chosen, cands, TWIN_GN_ITERATIONS)?;
        self.tip_polish(zoom, pose, zsdt, &joint, twin, cands, TWIN_GN_ITERATIONS)?;
        cands.reset(chosen.len());
        cands.push(chosen, *pose);
        cands.push(twin, *pose);
        let best = self.best_in_view(zoom, cands, zsdt, zcontour)?;
        chosen.copy_from_slice(cands.joints(best));
        Ok(())
    }

    /// `count` variants of `base` with joint `i` at `value(0..count)`, rendered through the
    /// view `(cam, sdt, observed_contour)` in batches of [`BATCH`]: each one's
    /// [`Self::symmetric_cost`] and value pushed onto `out`.
    #[allow(clippy::too_many_arguments)]
    fn scores_of(
        &mut self,
        view: (&PinholeIntrinsics, &[f64], &[usize]),
        base: &[f64],
        pose: &Isometry3<f64>,
        i: usize,
        count: usize,
        value: impl Fn(usize) -> f64,
        cands: &mut States,
        out: &mut Vec<(f64, f64)>,
    ) -> Result<(), RefineError> {
        let (cam, sdt, observed_contour) = view;
        let mut v = 0;
        while v < count {
            cands.reset(base.len());
            while v < count && cands.len() < BATCH as usize {
                cands.push(base, *pose)[i] = value(v);
                v += 1;
            }
            self.render_in_view(cam, cands)?;
            for c in 0..cands.len() {
                let cost = self.symmetric_cost(c, sdt, observed_contour, f64::INFINITY);
                out.push((cost, cands.joints(c)[i]));
            }
        }
        Ok(())
    }

    /// Gauss–Newton on `joints` of `state` in the zoomed view `zoom` (signed distances
    /// `zsdt`), where a degree of the hand is a few pixels (the search's grid is 8°): up to
    /// `iterations` steps, each the best of three dampings if it lowers the one-sided contour
    /// cost.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn tip_polish(
        &mut self,
        zoom: &PinholeIntrinsics,
        pose: &Isometry3<f64>,
        zsdt: &[f64],
        joints: &[usize],
        state: &mut [f64],
        cands: &mut States,
        iterations: usize,
    ) -> Result<(), RefineError> {
        let local_pixels: &[Option<Vector2<f64>>] = &[];
        let local_intrinsics = *zoom;
        let local = RefineEvidence {
            mask: None,
            pixels: local_pixels,
            intrinsics: &local_intrinsics,
            camera_known: true,
        };
        let (n, m) = (state.len(), joints.len());
        let mut h = std::mem::take(&mut self.tip_h);
        let mut g = std::mem::take(&mut self.tip_g);
        let result = (|| {
            for _ in 0..iterations {
                let hyp = [Hypothesis::new(state, *pose).with_held(&self.held)];
                self.renderer.render_checked(
                    &self.model,
                    zoom,
                    &hyp,
                    &mut self.outputs[..1],
                    Readback::All,
                )?;
                let (c0, n_c) = self.silhouette_cost_on(0, zsdt);
                if n_c == 0 {
                    break;
                }
                self.gn_system_on(
                    &local,
                    zoom,
                    zsdt,
                    state,
                    pose,
                    Weights {
                        n_ref: n_c as f64,
                        kp_weight: 0.0,
                    },
                    false,
                    &mut h,
                    &mut g,
                )?;
                let sub = &mut self.sub[m];
                for (a, &i) in joints.iter().enumerate() {
                    sub.g[a] = g[i];
                    for (b, &k) in joints.iter().enumerate() {
                        sub.h[(a, b)] = h[(i, k)];
                    }
                }
                cands.reset(n);
                for mu in [1e-3, 1e-2, 1e-1] {
                    if !damped_step(&mut sub.factor, &sub.h, &sub.g, mu, 1e-6, &mut sub.step) {
                        continue;
                    }
                    let t = cands.push(state, *pose);
                    for (a, &i) in joints.iter().enumerate() {
                        let l = self.model.joints()[i].limits;
                        t[i] = l.clamp(state[i] + sub.step[a].clamp(-0.2, 0.2));
                    }
                }
                if cands.is_empty() {
                    break;
                }
                let hyps = hypotheses(cands, 0..cands.len(), &self.held);
                self.renderer.render_checked(
                    &self.model,
                    zoom,
                    hyps.as_slice(),
                    &mut self.outputs[1..1 + cands.len()],
                    Readback::Coverage,
                )?;
                let mut best = (c0, None);
                for k in 0..cands.len() {
                    let (c, _) = self.silhouette_cost_on(1 + k, zsdt);
                    if c < best.0 {
                        best = (c, Some(k));
                    }
                }
                match best.1 {
                    Some(k) => state.copy_from_slice(cands.joints(k)),
                    None => break,
                }
            }
            Ok(())
        })();
        self.tip_h = h;
        self.tip_g = g;
        result
    }

    /// The tip joint's half-turn twin challenged by the full objective (when the keypoints
    /// do not observe the tip joint): the twin of (`q`, `pose`) takes
    /// [`TWIN_CHALLENGE_STEPS`] of the refinement's own Levenberg–Marquardt steps (every
    /// parameter free: the finger opening and the neighbouring joints settle to the turned
    /// hand) and replaces the estimate if its objective under `w` is then below `current`
    /// (updated). Why: on the noisy dev sets with a calibrated camera, the refinement from
    /// the truth ended at a lower objective than the estimate on 37 of the 39 frames whose
    /// joint 7 was more than 30° off, most of them a half turn: the tip view's comparison and
    /// the native-resolution count had kept the twin the full objective does not prefer
    /// (README, "The tip's twin challenged by the full objective"; setting the twin first by
    /// the tip view or by the full objective over ±16° was tried and lost more than it won).
    /// Returns whether the twin won (slot 0 then shows it; otherwise neither state).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn twin_challenge(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<bool, RefineError> {
        let n = q.len();
        let tip = n - 1;
        if !self.unobserved.contains(&tip) {
            return Ok(false);
        }
        let limits = self.model.joints()[tip].limits;
        let turned = wrap_into_limits(q[tip] + std::f64::consts::PI, &limits);
        if !limits.contains(turned) {
            return Ok(false);
        }
        self.challenge_q.clear();
        self.challenge_q.extend_from_slice(q);
        self.challenge_held.clear();
        self.challenge_held.extend_from_slice(&self.held);
        let pose0 = *pose;
        q[tip] = turned;
        self.challenge_by_steps(obs, cam, q, pose, pose0, w, current, false)
            .map(|(won, _)| won)
    }

    /// The unknown camera's gauge challenged by the full objective: the estimate's turns of
    /// the gauge joint by sixteenths of a turn (the camera turned back, so every keypoint
    /// stays put) scored as they are, and the best of them stepped and compared as
    /// [`Self::twin_challenge`] steps the twin. Why: on the noisy Kinect set with an unknown
    /// camera, the refinement from the truth ended at a lower objective than the estimate on
    /// 15 of the 16 frames checked whose joint 1 was more than 20° off (README, "The gauge
    /// challenged by the full objective").
    pub(super) fn gauge_challenge(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<bool, RefineError> {
        let Some(&g) = self.gauges.first().filter(|_| !obs.camera_known) else {
            return Ok(false);
        };
        forward_kinematics(&self.model, &mut self.data, q)?;
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(q.len());
        self.push_gauge_turns(g, q, pose, &mut cands);
        let (won, gain) = self.challenge_by_best(obs, cam, q, pose, w, current, cands)?;
        // What the stepped turn gained by its steps over its raw score: the confidence
        // reads every other raw turn's gap as if it would gain as much.
        self.gauge_align = (gain > 0.0).then_some((gain, w.n_ref));
        Ok(won)
    }

    /// The initializer's other starts challenged by the full objective: each start of the
    /// last `score_starts` but the `chosen` one (which the estimate in `q`, `pose` was refined
    /// from), at its best gauge turn as scored there, scored again against the estimate as
    /// they are (the joints the keypoints do not observe set to the estimate's), the best of
    /// them stepped and compared as [`Self::gauge_challenge`] compares its turn, by the same
    /// margin (the loser a competitor for the confidence). Why: the
    /// starts are chosen raw, where a start in the truth's basin but a few degrees off scores
    /// no better than a wrong basin's; with an unknown camera the keypoints leave the fit
    /// three degrees of freedom and several basins within their noise (README, "The
    /// initializer's other basins, stepped").
    #[allow(clippy::too_many_arguments)]
    pub(super) fn starts_challenge(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        chosen: usize,
    ) -> Result<bool, RefineError> {
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(q.len());
        for k in (0..self.start_rivals.len()).filter(|&k| k != chosen) {
            let t = cands.push(self.start_rivals.joints(k), self.start_rivals.pose(k));
            // The joints the keypoints do not observe are the starts' defaults: the
            // estimate's searches have found them since. A start is scored as given, a
            // challenger only inside the limits (as the refinement brings its start inside).
            for &j in &self.unobserved {
                t[j] = q[j];
            }
            for (v, joint) in t.iter_mut().zip(self.model.joints()) {
                *v = joint.limits.clamp(*v);
            }
        }
        self.challenge_by_best(obs, cam, q, pose, w, current, cands)
            .map(|(won, _)| won)
    }

    /// The shoulder's other configurations challenged by the full objective: the estimate's
    /// exact aliases (the Panda's joints 1–3 turned to the other elbow: every keypoint on an
    /// axis stays put) and, at a singular pair, its other splits (joints 1 and 3 turned
    /// against each other by sixteenths of a turn), scored as they are, the best of them
    /// stepped and compared as [`Self::gauge_challenge`] compares its turn, by the same
    /// margin. Why: the searches pick these at the start, raw, and noisy keypoints start the
    /// pair outside its singular cone or on the other elbow; on the noisy sets with a
    /// calibrated camera every joint-1/3 error above 10° was one of them, and the confidence
    /// listed it (README, "The shoulder challenged by the full objective").
    pub(super) fn shoulder_challenge(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<bool, RefineError> {
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(q.len());
        let listed = self
            .push_aliases(q, pose, obs.camera_known, &mut cands)
            .and_then(|()| self.push_singular_splits(q, pose, &mut cands, SplitReach::Stepped));
        if let Err(e) = listed {
            self.cands = cands;
            return Err(e);
        }
        self.challenge_by_best(obs, cam, q, pose, w, current, cands)
            .map(|(won, _)| won)
    }

    /// The wrist's first joint ([`wrist_joint`]) challenged by the full objective: the
    /// estimate with that joint turned by each [`WRIST_TURNS`]th of a turn (inside its
    /// limits), scored as they are, the best stepped and compared as
    /// [`Self::shoulder_challenge`] compares its alternatives, by the same margin (the loser a
    /// competitor for the confidence). Why: the joint swings the hand about the forearm and
    /// the keypoints see it only through the wrist's offset (the Panda's link 7 origin, 8.8 cm
    /// off its axis), which noisy or occluded wrist keypoints can leave tens of degrees off,
    /// where the hand's searches then fit the hand's turn to the wrong place and no other
    /// search turns it back. On the noisy Azure set with a calibrated camera, from the
    /// initializer's joint 5 frame 69 ended 42° off (joint 7 135°), while the same
    /// refinement started at the truth's joint 5 alone found both (README, "The wrist's
    /// turns").
    pub(super) fn wrist_challenge(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<bool, RefineError> {
        let n = q.len();
        let Some(j) = wrist_joint(n).filter(|j| !self.unobserved.contains(j)) else {
            return Ok(false);
        };
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(n);
        self.push_joint_turns(q, pose, j, WRIST_TURNS, &mut cands);
        self.challenge_by_best(obs, cam, q, pose, w, current, cands)
            .map(|(won, _)| won)
    }

    /// The polish's rivals against the polished estimate (`q`, `pose`, the held joints,
    /// objective `current` under `w`; `mask` the observed one), in two rounds, each taken by
    /// [`Self::rivals_round`] (`q`, `pose`, held joints and `current` updated where a rival
    /// wins):
    /// 1. `polish_rivals`, the estimate's ambiguities from the coarser refinement (the polished
    ///    estimate saved in `polish_replaced` first). Why: at the mask's own resolution the
    ///    objective holds the truth better than at 320×240 (README, "The estimate polished at
    ///    the mask's resolution"), and a listed competitor is one the coarser view could not
    ///    rule out.
    /// 2. With an unknown camera: the state after round 1 with its gauge joint turned by half
    ///    the gauge sweep's step either way ([`POLISH_GAUGE_TURN`], the camera turned back so
    ///    every keypoint stays put), the better of the two as it is settled and kept as
    ///    round 1 keeps a rival. Why: the gauge searches at 320×240 step in sixteenths of a
    ///    turn and leave the gauge up to half a step off, where the whole robot's silhouette
    ///    at the mask's resolution still tells it (`eval --mask-iou`: on the noisy Kinect set,
    ///    frames with joint 1 10–35° off whose truth the mask prefers by 2–16 σ); unknown-camera
    ///    Kinect joint 1 12.1 → 10.1° (README, "The gauge's half step at the mask's
    ///    resolution").
    /// 3. When the keypoints do not observe the tip joint: the state after round 2 with the tip
    ///    joint turned by each [`POLISH_TIP_TURNS`]th of a turn, scored as they are in one
    ///    batch (only the hand moves), the [`POLISH_TIP_SETTLED`] best settled with the camera
    ///    held, and the best of those kept only if it also beats the estimate stepped as far
    ///    and wins the tip window's pixels ([`Self::tip_window_gap`]) by [`AMBIGUOUS_SIGMAS`]
    ///    — or at all, where the turns differ in enough pixels to be told apart
    ///    ([`TIP_DECIDABLE_SIGMAS`]).
    ///    Why: from the truth the noisy sets' joint 7 holds within 4.5–6.7° with a calibrated
    ///    camera, from the initializer it ended 16–18° off, the hand's turn lost in the
    ///    searches at 320×240 and never listed (README, "The hand's turns at the mask's
    ///    resolution").
    ///
    /// Returns the index of round 1's winner, if one won.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn rivals_challenge(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        mask: &[bool],
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<Option<usize>, RefineError> {
        let n = q.len();
        self.polish_replaced.save(q, pose, &self.held);
        let rivals = std::mem::take(&mut self.polish_rivals);
        let listed = RivalRound::Listed;
        let won = self.rivals_round(obs, cam, q, pose, w, current, &rivals, listed);
        self.polish_rivals = rivals;
        let won = won?;
        if !self.polish_turns {
            return Ok(won);
        }
        self.gauge_half_steps(obs, cam, q, pose, w, current)?;
        let tip = n - 1;
        if !self.unobserved.contains(&tip) {
            return Ok(won);
        }
        // The tip's turns, scored raw (every other joint as the estimate has it).
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(n);
        self.push_joint_turns(q, pose, tip, POLISH_TIP_TURNS, &mut cands);
        let mut values = std::mem::take(&mut self.values);
        let scored = self.objectives_of(obs, cam, &cands, w, &mut values);
        let mut turned = std::mem::take(&mut self.bases);
        turned.reset(n);
        if scored.is_ok() {
            let mut order = std::mem::take(&mut self.rival_order);
            order.clear();
            order.extend(0..values.len());
            order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
            // A turn that changes nothing the objective sees (the hand outside the image or
            // hidden) has no evidence to weigh.
            let seen = |k: usize| (values[k] - *current).abs() > 1e-9 * current.abs().max(1.0);
            for &k in order.iter().filter(|&&k| seen(k)).take(POLISH_TIP_SETTLED) {
                turned.push(cands.joints(k), cands.pose(k));
            }
            self.rival_order = order;
        }
        self.values = values;
        self.cands = cands;
        let round = scored.and_then(|()| {
            let tip_round = RivalRound::TipTurns(mask);
            self.rivals_round(obs, cam, q, pose, w, current, &turned, tip_round)
        });
        self.bases = turned;
        // Where round 1's winner kept the hand (the other shoulder or gauge turn) and round 3
        // turned it, the loser takes the answer's hand: it stays that one discrete step from
        // the answer.
        let half_step = std::f64::consts::PI / POLISH_TIP_TURNS as f64;
        let kept_hand = won.is_some_and(|k| {
            let (rival, replaced) = (
                self.polish_rivals.joints(k)[tip],
                self.polish_replaced.joints[tip],
            );
            edmpose_robot::angle_difference(rival, replaced).abs() < half_step
        });
        if round?.is_some() && kept_hand {
            self.polish_replaced.joints[tip] = q[tip];
        }
        Ok(won)
    }

    /// Round 2 of [`Self::rivals_challenge`]: with an unknown camera, the gauge joint of
    /// (`q`, `pose`) turned by ±[`POLISH_GAUGE_TURN`] (camera turned back), the better of the
    /// two as it is weighed as a listed rival is (settled, kept by the frame's noise).
    /// Returns whether it took over.
    fn gauge_half_steps(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<bool, RefineError> {
        let Some(&g) = self.gauges.first().filter(|_| !obs.camera_known) else {
            return Ok(false);
        };
        forward_kinematics(&self.model, &mut self.data, q)?;
        let n = q.len();
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(n);
        let turns = [-POLISH_GAUGE_TURN, POLISH_GAUGE_TURN].into_iter();
        self.push_gauge_turns_by(g, q, pose, turns, &mut cands);
        let mut values = std::mem::take(&mut self.values);
        let scored = self.objectives_of(obs, cam, &cands, w, &mut values);
        let mut better = std::mem::take(&mut self.bases);
        better.reset(n);
        if let Some(b) = (0..values.len()).min_by(|&a, &b| values[a].total_cmp(&values[b])) {
            better.push(cands.joints(b), cands.pose(b));
        }
        self.values = values;
        self.cands = cands;
        let round = scored.and_then(|()| {
            self.rivals_round(obs, cam, q, pose, w, current, &better, RivalRound::Listed)
        });
        self.bases = better;
        Ok(round?.is_some())
    }

    /// One round of [`Self::rivals_challenge`]: each of `rivals` settled from its own state
    /// by [`Self::settle_challenger`] (the current held joints; for the tip's turns the camera
    /// held: a turn of the hand moves nothing else, and with an unknown camera a free
    /// camera let a turned hand win by moving it — clean dev set's joint 7 4.2 → 5.6°), the
    /// best taking over the current state (`q`, `pose`, held joints, `current`) if it is
    /// below `current` by [`Self::challenge_margin`]; for the tip's turns also below the
    /// current state settled by as many steps (a turn starts from the polished estimate,
    /// so its other joints had their steps twice: unsettled, calibrated Kinect frame 38's
    /// estimate lost to a hand 64° off by 287 margins) and by the tip window's pixels. The
    /// round's start is restored otherwise (settled, where it was). Returns the winner's
    /// index.
    #[allow(clippy::too_many_arguments)]
    fn rivals_round(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        rivals: &States,
        round: RivalRound<'_>,
    ) -> Result<Option<usize>, RefineError> {
        if rivals.is_empty() {
            return Ok(None);
        }
        self.round_start.save(q, pose, &self.held);
        let tip_mask = match round {
            RivalRound::Listed => None,
            RivalRound::TipTurns(mask) => Some(mask),
        };
        let steps_obs = RefineEvidence {
            camera_known: obs.camera_known || tip_mask.is_some(),
            ..*obs
        };
        let mut best: Option<(usize, f64)> = None;
        let mut result = Ok(());
        for r in 0..rivals.len() {
            q.copy_from_slice(rivals.joints(r));
            *pose = rivals.pose(r);
            self.held.copy_from_slice(&self.round_start.held);
            self.data.held.copy_from_slice(&self.held);
            match self.settle_challenger(&steps_obs, cam, q, pose, w) {
                Ok(f) if f < *current && best.is_none_or(|(_, b)| f < b) => {
                    best = Some((r, f));
                    self.rival_best.save(q, pose, &self.held);
                }
                Ok(_) => {}
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
        }
        // The round's start back (its held joints for the margin's render).
        self.round_start
            .restore(q, pose, &mut self.held, &mut self.data.held);
        result?;
        let Some((r, f)) = best else {
            return Ok(None);
        };
        let margin = self.challenge_margin(cam, q, pose, w)?;
        if f >= *current - margin {
            return Ok(None);
        }
        if let Some(mask) = tip_mask {
            // The start stepped as far as the rival was.
            *current = self.settle_challenger(&steps_obs, cam, q, pose, w)?;
            if f >= *current - margin {
                return Ok(None);
            }
            let best_q = std::mem::take(&mut self.rival_best.joints);
            let gap = self.tip_window_gap(obs, mask, q, &best_q, pose);
            self.rival_best.joints = best_q;
            // Where the turns differ in enough pixels to be told apart, the objective decides
            // and the pixels need only agree; elsewhere they must decide too.
            let (gap, runs) = gap?;
            let decidable = runs.sqrt() >= TIP_DECIDABLE_SIGMAS;
            if gap < AMBIGUOUS_SIGMAS && !(decidable && gap > 0.0) {
                return Ok(None);
            }
        }
        self.rival_best
            .restore(q, pose, &mut self.held, &mut self.data.held);
        *current = f;
        Ok(Some(r))
    }

    /// What a discrete challenger must win by against the estimate (`q`, `pose`, the
    /// current held joints): more than the frame's noise allows between two states that
    /// explain it alike, `AMBIGUOUS_SIGMAS` of it (the silhouette term is about
    /// `n_ref / contour · σ_s² κ` times its negative log-likelihood), measured at the
    /// estimate (rendered into slot 0).
    fn challenge_margin(
        &mut self,
        cam: &PinholeIntrinsics,
        q: &[f64],
        pose: &Isometry3<f64>,
        w: Weights,
    ) -> Result<f64, RefineError> {
        self.render_slot0(cam, q, pose)?;
        let noise = self.contour_noise_at_slot0();
        let unit = w.n_ref / noise.contour_pixels.max(1) as f64
            * noise.silhouette_px.powi(2)
            * noise.inflation;
        Ok(0.5 * AMBIGUOUS_SIGMAS.powi(2) * unit)
    }

    /// The best of `cands` (the challengers of the estimate in `q`, `pose`; the buffer goes
    /// back to `self.cands`) by the objective as they are, then stepped and kept by
    /// [`Self::challenge_by_steps`] by the frame's noise. Returns whether it won and what
    /// its steps gained over its raw objective (NaN without a challenger: empty `cands`
    /// render nothing and lose, so callers need not check).
    #[allow(clippy::too_many_arguments)]
    fn challenge_by_best(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        cands: States,
    ) -> Result<(bool, f64), RefineError> {
        let mut values = std::mem::take(&mut self.values);
        let scored = self.objectives_of(obs, cam, &cands, w, &mut values);
        let best = (0..values.len()).min_by(|&a, &b| values[a].total_cmp(&values[b]));
        self.challenge_q.clear();
        self.challenge_q.extend_from_slice(q);
        self.challenge_held.clear();
        self.challenge_held.extend_from_slice(&self.held);
        let pose0 = *pose;
        let mut raw = f64::NAN;
        if let (Ok(()), Some(b)) = (&scored, best) {
            q.copy_from_slice(cands.joints(b));
            *pose = cands.pose(b);
            raw = values[b];
        }
        self.values = values;
        self.cands = cands;
        scored?;
        if best.is_none() {
            return Ok((false, f64::NAN));
        }
        self.challenge_by_steps(obs, cam, q, pose, pose0, w, current, true)
            .map(|(won, settled)| (won, raw - settled))
    }

    /// The challenger in `q`, `pose` (the estimate saved in `challenge_q`, `challenge_held`
    /// and `pose0`) stepped by [`Self::settle_challenger`]: it stays if its objective is then
    /// below `current` (updated) — by the frame's noise ([`Self::challenge_margin`]) when
    /// `by_noise`, measured only then and only when the challenger is lower at all (most
    /// challengers are not: the estimate's render it needs is saved) — else the estimate is
    /// restored. When `by_noise`, the loser (the stepped challenger, or the estimate it
    /// replaced) goes into `settled_rivals`, the confidence's competitors at their own
    /// alignment. Returns whether the challenger won, and its objective after its steps.
    #[allow(clippy::too_many_arguments)]
    fn challenge_by_steps(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        pose0: Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        by_noise: bool,
    ) -> Result<(bool, f64), RefineError> {
        let result = self.settle_challenger(obs, cam, q, pose, w).and_then(|f| {
            if !by_noise || f >= *current {
                return Ok((f, 0.0));
            }
            // The estimate's noise, at the estimate (its held joints for the render).
            self.settled_held.clear();
            self.settled_held.extend_from_slice(&self.held);
            self.held.copy_from_slice(&self.challenge_held);
            let q0 = std::mem::take(&mut self.challenge_q);
            let margin = self.challenge_margin(cam, &q0, &pose0, w);
            self.challenge_q = q0;
            self.held.copy_from_slice(&self.settled_held);
            self.data.held.copy_from_slice(&self.held);
            margin.map(|m| (f, m))
        });
        // Whichever loses stays a competitor of the other for the confidence, at its own
        // alignment: the gauge's and the shoulder's (`by_noise`). The tip's twins have their
        // own evidence at the image's resolution (`twin_counts`); as stepped rivals scored at
        // the refinement's they listed right hands on clean frames (observed share 95 → 93 %)
        // and moved no calibration by more than 0.01.
        match result {
            Ok((f, margin)) if f < *current - margin => {
                if by_noise {
                    self.settled_rivals.push(&self.challenge_q, pose0);
                }
                *current = f;
                Ok((true, f))
            }
            other => {
                if other.is_ok() && by_noise {
                    self.settled_rivals.push(q, *pose);
                }
                q.copy_from_slice(&self.challenge_q);
                self.held.copy_from_slice(&self.challenge_held);
                self.data.held.copy_from_slice(&self.held);
                *pose = pose0;
                other.map(|(f, _)| (false, f))
            }
        }
    }

    /// A challenger of the estimate (in `q`, `pose`: the twin, a gauge turn) rendered and
    /// stepped by [`TWIN_CHALLENGE_STEPS`] Levenberg–Marquardt steps: its objective under `w`.
    fn settle_challenger(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
    ) -> Result<f64, RefineError> {
        self.render_slot0(cam, q, pose)?;
        let (s, _) = self.silhouette_cost(0);
        let mut f = w.objective(s, self.keypoint_cost(obs, q, pose)?);
        let mut damping = Damping::new(1e-2, 1.0, 100.0, 1e-6, 1e6);
        for _ in 0..TWIN_CHALLENGE_STEPS {
            match self.config.solver {
                Solver::GaussNewton => self.gn_system(obs, cam, q, pose, w)?,
                Solver::FiniteDifference => self.fd_system(obs, cam, q, pose, w, f, false)?,
            }
            self.damped_trials(obs, cam, q, pose, w, &mut f, &mut damping, true)?;
        }
        Ok(f)
    }

    /// The gauge, finer: only the base link's shape (which the gauge turn rotates in the
    /// image, while everything after the gauge joint stays put) decides it, and at the
    /// refinement's resolution the base is a few dozen pixels. So in a magnified view of the
    /// base (centred between its origin and the first joint), try the current turn and
    /// ±2.8°, ±5.6°, ±11.25° (camera turned back), scored on both directions of contour
    /// alignment; the winner is kept (written into `q`, `pose`, `current`) if the full
    /// objective does not rise.
    pub(super) fn gauge_fine(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        if self.config.tip_zoom <= 1.0 {
            return Ok(());
        }
        forward_kinematics(&self.model, &mut self.data, q)?;
        let first = self.data.base_from_joint[0].translation.vector;
        let centre = *pose * Point3::from(0.5 * first);
        let Some(zoom) = self.zoom_on(obs, mask, &centre) else {
            return Ok(());
        };
        let zsdt = std::mem::take(&mut self.zoom_sdt);
        let zcontour = std::mem::take(&mut self.zoom_contour);
        let mut cands = std::mem::take(&mut self.cands);
        let mut best = std::mem::take(&mut self.chosen);
        best.clear();
        best.extend_from_slice(q);
        let mut best_pose = *pose;
        let n = q.len();
        let mut result = Ok(());
        for gi in 0..self.gauges.len() {
            let g = self.gauges[gi];
            let limits = self.model.joints()[g].limits;
            cands.reset(n);
            cands.push(&best, best_pose);
            for deg in [-11.25f64, -5.625, -2.8125, 2.8125, 5.625, 11.25] {
                let turned = limits.clamp(best[g] + deg.to_radians());
                let counter = self.gauge_counter_turn(g, turned - best[g]);
                let t = cands.push(&best, best_pose * counter);
                t[g] = turned;
            }
            let hyps = hypotheses(&cands, 0..cands.len(), &self.held);
            if let Err(e) = self.renderer.render_checked(
                &self.model,
                &zoom,
                hyps.as_slice(),
                &mut self.outputs[..cands.len()],
                Readback::Coverage,
            ) {
                result = Err(e);
                break;
            }
            let mut win = (f64::INFINITY, 0usize);
            for c in 0..cands.len() {
                let cost = self.symmetric_cost(c, &zsdt, &zcontour, win.0);
                if cost < win.0 {
                    win = (cost, c);
                }
            }
            best.copy_from_slice(cands.joints(win.1));
            best_pose = cands.pose(win.1);
        }
        self.zoom_sdt = zsdt;
        self.zoom_contour = zcontour;
        self.cands = cands;
        if result.is_ok() {
            // Back to the full view (the zoomed renders used slot 0).
            match self.keep_if_better(obs, (q, pose), (&best, &best_pose), w, *current) {
                Ok(Some(f)) => {
                    *current = f;
                    q.copy_from_slice(&best);
                    *pose = best_pose;
                }
                Ok(None) => {}
                Err(e) => result = Err(e),
            }
        }
        self.chosen = best;
        result
    }

    /// With an unknown camera, the keypoints leave each gauge joint free with the camera's turn
    /// about its axis: sweep it over the full turn in 22.5° steps (for the estimate and each
    /// of its exact aliases), the camera turned back so the keypoints stay put, and keep the
    /// turn whose silhouette fits best (a global 1D search; only the base's shape decides).
    pub(super) fn gauge_sweep(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        self.alias_search(
            obs,
            cam,
            q,
            pose,
            w,
            current,
            |this, q_now, bases, cands| {
                for bi in 0..bases.len() {
                    let b = bases.joints(bi);
                    let base_pose = bases.pose(bi);
                    forward_kinematics(&this.model, &mut this.data, b)?;
                    for &g in &this.gauges {
                        let limits = this.model.joints()[g].limits;
                        for v in 0..16 {
                            let delta = v as f64 * std::f64::consts::PI / 8.0;
                            if v == 0 && b == q_now {
                                continue;
                            }
                            let turned = wrap_into_limits(b[g] + delta, &limits);
                            if turned < limits.lower_rad || turned > limits.upper_rad {
                                continue;
                            }
                            // The actual turn after wrapping into the limits.
                            let counter = this.gauge_counter_turn(g, turned - b[g]);
                            let t = cands.push(b, base_pose * counter);
                            t[g] = turned;
                        }
                    }
                }
                Ok(())
            },
        )
    }

    /// The shared frame of the searches over `q`'s exact aliases: `q` at `pose` and its
    /// aliases into the alias buffer, `fill` builds the candidates from them (given `q`), and
    /// the best of
    /// those replaces `q`, `pose`, `current` (fully rendered into slot 0) if it beats
    /// `current`. The buffers go back on every path, errors included.
    #[allow(clippy::too_many_arguments)]
    fn alias_search(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        fill: impl FnOnce(&mut Self, &[f64], &States, &mut States) -> Result<(), RefineError>,
    ) -> Result<(), RefineError> {
        let mut bases = std::mem::take(&mut self.bases);
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(q.len());
        let result = self
            .with_aliases(q, pose, obs.camera_known, &mut bases)
            .and_then(|()| fill(self, q, &bases, &mut cands))
            .and_then(|()| self.best_of(obs, cam, &cands, w, *current));
        if let Ok(Some((f, k))) = result {
            *current = f;
            q.copy_from_slice(cands.joints(k));
            *pose = cands.pose(k);
        }
        self.bases = bases;
        self.cands = cands;
        result.map(|_| ())
    }

    /// At a singular configuration two joints' axes coincide (the Panda's joints 1 and 3 when
    /// joint 2 is near zero): only the sum of their turns moves the keypoints, and the
    /// split is free. Sweep it over a full turn in 22.5° steps (one joint turned by δ, the
    /// other back by δ) and let the silhouette of the links between them decide.
    pub(super) fn singular_sweep(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(q.len());
        if let Err(e) = self.push_singular_splits(q, pose, &mut cands, SplitReach::Raw) {
            self.cands = cands;
            return Err(e);
        }
        // Only the links between the two joints tell the split: demand a clear win.
        if !cands.is_empty() {
            if let Some((f, k)) = self.best_of(obs, cam, &cands, w, *current * SINGULAR_MARGIN)? {
                *current = f;
                q.copy_from_slice(cands.joints(k));
            }
        }
        self.cands = cands;
        Ok(())
    }

    /// Push onto `cands` the exact aliases of (`q`, `pose`), [`Self::with_aliases`]'s list
    /// without `q` itself.
    pub(super) fn push_aliases(
        &mut self,
        q: &[f64],
        pose: &Isometry3<f64>,
        camera_known: bool,
        cands: &mut States,
    ) -> Result<(), RefineError> {
        let mut bases = std::mem::take(&mut self.bases);
        let listed = self.with_aliases(q, pose, camera_known, &mut bases);
        if listed.is_ok() {
            for b in 1..bases.len() {
                cands.push(bases.joints(b), bases.pose(b));
            }
        }
        self.bases = bases;
        listed
    }

    /// Push onto `cands` every other split of each singular pair of `q` (two joints whose
    /// axes coincide): one turned by δ, the other back by δ, δ over a full turn in 22.5°
    /// steps, both inside their limits. Where one joint lies between the pair (the Panda's
    /// joint 2 between 1 and 3), its tilt off the singular configuration is kept as nearly
    /// as one joint can ([`tilt_after_split`]): the pair is only near-singular (within
    /// `SINGULAR_AXIS_SIN`), and a plain split turns the tilt's direction with the first
    /// joint, which moves the elbow and every keypoint after it, so the raw split scores far
    /// behind the answer it stands for. Why: on the noisy sets with a calibrated camera, the
    /// shoulder 116–122° off on a wrong split (joint 2 3–4° from singular) had its right
    /// split scored at three times the estimate's objective, never stepped (README, "The
    /// shoulder's splits keep the elbow's tilt").
    ///
    /// A pair is singular when its axes are within `SINGULAR_AXIS_SIN` and the second
    /// joint's origin lies near the first's axis, as far as `reach` says ([`SplitReach`]).
    pub(super) fn push_singular_splits(
        &mut self,
        q: &[f64],
        pose: &Isometry3<f64>,
        cands: &mut States,
        reach: SplitReach,
    ) -> Result<(), RefineError> {
        forward_kinematics(&self.model, &mut self.data, q)?;
        let n = q.len();
        let joints = self.model.joints();
        for i in 0..n {
            for k in i + 2..n {
                let (a, b) = (self.data.base_from_joint[i], self.data.base_from_joint[k]);
                let (za, zb) = (a.rotation * Vector3::z(), b.rotation * Vector3::z());
                let offset = b.translation.vector - a.translation.vector;
                let off_axis = (offset - za * za.dot(&offset)).norm();
                let off_max = match reach {
                    SplitReach::Stepped => SINGULAR_AXIS_SIN * offset.norm(),
                    SplitReach::Raw => SINGULAR_OFFSET_M,
                };
                if za.cross(&zb).norm() > SINGULAR_AXIS_SIN || off_axis > off_max {
                    continue;
                }
                let sign = za.dot(&zb).signum();
                // The joint between, and how far it tilts the second axis off the first
                // (signed about its own axis): turning it back by that makes them coincide.
                let middle = (k == i + 2).then(|| {
                    let zm = self.data.base_from_joint[i + 1].rotation * Vector3::z();
                    let za = sign * za;
                    (i + 1, za.cross(&zb).dot(&zm).atan2(za.dot(&zb)))
                });
                for v in 1..16 {
                    let delta = v as f64 * std::f64::consts::PI / 8.0;
                    let t = cands.push(q, *pose);
                    t[i] = wrap_into_limits(q[i] + delta, &joints[i].limits);
                    t[k] = wrap_into_limits(q[k] - sign * delta, &joints[k].limits);
                    if let Some((m, tilt)) = middle {
                        t[m] = joints[m].limits.clamp(tilt_after_split(q[m], tilt, delta));
                    }
                    if !joints[i].limits.contains(t[i]) || !joints[k].limits.contains(t[k]) {
                        cands.pop();
                    }
                }
            }
        }
        Ok(())
    }

    /// The camera change that keeps the keypoints put when gauge joint `g` turns by
    /// `applied` (the camera turned back about the joint's axis), from the forward kinematics
    /// in `self.data`: the candidate's camera is `pose * counter_turn`.
    pub(super) fn gauge_counter_turn(&self, g: usize, applied: f64) -> Isometry3<f64> {
        let axis = self.data.base_from_joint[g];
        (axis * edmpose_geometry::point_set::rz(applied) * axis.inverse()).inverse()
    }

    /// Push onto `cands` the turns of gauge joint `g` of (`q`, `pose`) by sixteenths of a turn
    /// ([`STARTS_GAUGE_TURNS`]) that stay inside its limits, each with the camera turned back
    /// so that every keypoint stays put ([`Self::gauge_counter_turn`]: the forward kinematics
    /// of `q` must be in `self.data`). Returns how many.
    pub(super) fn push_gauge_turns(
        &self,
        g: usize,
        q: &[f64],
        pose: &Isometry3<f64>,
        cands: &mut States,
    ) -> usize {
        let turns = (1..STARTS_GAUGE_TURNS)
            .map(|v| v as f64 * std::f64::consts::TAU / STARTS_GAUGE_TURNS as f64);
        self.push_gauge_turns_by(g, q, pose, turns, cands)
    }

    /// [`Self::push_gauge_turns`] by the turns `deltas` (radians).
    pub(super) fn push_gauge_turns_by(
        &self,
        g: usize,
        q: &[f64],
        pose: &Isometry3<f64>,
        deltas: impl Iterator<Item = f64>,
        cands: &mut States,
    ) -> usize {
        let limits = self.model.joints()[g].limits;
        let mut pushed = 0;
        for delta in deltas {
            let turned = wrap_into_limits(q[g] + delta, &limits);
            if !limits.contains(turned) {
                continue;
            }
            let counter = self.gauge_counter_turn(g, turned - q[g]);
            cands.push(q, pose * counter)[g] = turned;
            pushed += 1;
        }
        pushed
    }

    /// Render the variants of `q` in batches: the exact aliases and the unobserved joints
    /// across their range. If the best beats `current`, it replaces `q`, `pose`, `current`,
    /// fully rendered into slot 0 (otherwise slot 0 untouched).
    pub(super) fn multi_start(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
    ) -> Result<(), RefineError> {
        self.alias_search(
            obs,
            cam,
            q,
            pose,
            w,
            current,
            |this, q_now, bases, cands| {
                // `unobserved_starts` values per unobserved joint (a product grid).
                let m = this.unobserved.len() as u32;
                let k = this.config.unobserved_starts.pow(m);
                for bi in 0..bases.len() {
                    let b = bases.joints(bi);
                    let base_pose = bases.pose(bi);
                    if b != q_now {
                        cands.push(b, base_pose);
                    }
                    for v in 0..this.grid_len(k) {
                        let t = cands.push(b, base_pose);
                        this.spread_unobserved(t, v, k);
                    }
                }
                Ok(())
            },
        )
    }

    /// `q` at `pose` with joint `j` turned by each `steps`th of a turn (`1 … steps − 1` of
    /// them, wrapped into its limits; those the limits exclude left out), into `cands`: the
    /// wrist's turns and the polish's turns of the tip.
    pub(super) fn push_joint_turns(
        &self,
        q: &[f64],
        pose: &Isometry3<f64>,
        j: usize,
        steps: usize,
        cands: &mut States,
    ) {
        let limits = self.model.joints()[j].limits;
        for k in 1..steps {
            let turn = k as f64 * std::f64::consts::TAU / steps as f64;
            let t = wrap_into_limits(q[j] + turn, &limits);
            if limits.contains(t) {
                cands.push(q, *pose)[j] = t;
            }
        }
    }

    /// `q` at `pose` followed by each of its exact aliases, into `out`, every one inside the
    /// limits. An alias joint that leaves its range (the Panda's joint 1 at 0 aliases to
    /// ±180°, against ±166°) is clamped onto it; when that joint is a gauge of an unknown
    /// camera, the camera is turned back about its axis by the difference, so the keypoints
    /// stay exactly where the alias put them.
    pub(super) fn with_aliases(
        &mut self,
        q: &[f64],
        pose: &Isometry3<f64>,
        camera_known: bool,
        out: &mut States,
    ) -> Result<(), RefineError> {
        out.reset(q.len());
        out.push(q, *pose);
        for ai in 0..self.aliases.len() {
            let a = self.aliases[ai];
            let k = out.len();
            let t = out.push(q, *pose);
            let aliased = apply_alias_into(self.model.joints(), q, a, t);
            debug_assert!(
                aliased,
                "alias indices are checked where the aliases are found"
            );
            let mut p = *pose;
            for i in a..a + 3 {
                let limits = self.model.joints()[i].limits;
                let inside = limits.clamp(out.joints(k)[i]);
                let outside = out.joints(k)[i];
                if inside == outside {
                    continue;
                }
                if !camera_known && self.gauges.contains(&i) {
                    forward_kinematics(&self.model, &mut self.data, out.joints(k))?;
                    p *= self.gauge_counter_turn(i, inside - outside);
                }
                out.joints_mut(k)[i] = inside;
            }
            *out.pose_mut(k) = p;
        }
        Ok(())
    }

    /// The unobserved joints of `t` at the `v`-th point of a grid of about `k` points:
    /// `k` values for one unobserved joint, `⌈k^(1/m)⌉` values each (a product grid) for `m`
    /// of them. Each joint's values are the bin centres of its range, or of one turn centred
    /// on zero when the range is wider than a turn (the UR5's ±2π).
    pub(super) fn spread_unobserved(&self, t: &mut [f64], v: usize, k: usize) {
        let per = self.grid_per_joint(k);
        let mut rest = v;
        for &i in &self.unobserved {
            let idx = rest % per;
            rest /= per;
            t[i] = bin_centre(&self.model.joints()[i].limits, idx, per);
        }
    }

    /// Values per unobserved joint in a grid of about `k` points.
    pub(super) fn grid_per_joint(&self, k: usize) -> usize {
        let m = self.observed.iter().filter(|&&o| !o).count().max(1) as u32;
        let mut per = 1usize;
        while per.pow(m) < k {
            per += 1;
        }
        per.max(1)
    }

    /// Size of the grid [`Self::spread_unobserved`] spans for about `k` points.
    pub(super) fn grid_len(&self, k: usize) -> usize {
        let m = self.observed.iter().filter(|&&o| !o).count() as u32;
        if m == 0 {
            return 0;
        }
        self.grid_per_joint(k).pow(m)
    }
}

/// The `v`-th of `k` bin centres of a joint's range (or of one turn centred on zero when the
/// range is wider), inside the limits.
fn bin_centre(limits: &edmpose_robot::JointLimits, v: usize, k: usize) -> f64 {
    let (lo, hi) = limits.search_range();
    nearest_within_limits(lo + (hi - lo) * (v as f64 + 0.5) / k as f64, limits)
}

/// The distance between two angles on the circle, in `[0, π]`.
fn turn_distance(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

/// The wrist's first joint of a chain of `n` joints, which [`Refiner::wrist_challenge`]
/// turns: the third from last on an arm of six or more (a three-joint wrist after the arm's
/// three), none on a shorter chain.
pub(super) fn wrist_joint(n: usize) -> Option<usize> {
    (n >= 6).then(|| n - 3)
}

/// The wrist challenge's turns: sixteenths of a turn, as the gauge's sweep, so that one turn
/// lands within 11.25° of any error, which the challenger's two steps settle (the noisy
/// sets' joint-5 errors were 14–170°).
pub(super) const WRIST_TURNS: usize = 16;

/// Which rivals a round of [`Refiner::rivals_challenge`] weighs.
#[derive(Clone, Copy)]
enum RivalRound<'a> {
    /// The estimate's listed ambiguities.
    Listed,
    /// The tip joint's turns, with the observed mask for the tip window's evidence.
    TipTurns(&'a [bool]),
}

/// The polish's turn of the gauge joint either way ([`Refiner::rivals_challenge`], round 2):
/// half the step of the gauge's sweeps at the refinement's resolution (sixteenths of a turn,
/// [`STARTS_GAUGE_TURNS`]), the farthest they can leave it off.
pub(super) const POLISH_GAUGE_TURN: f64 = std::f64::consts::PI / STARTS_GAUGE_TURNS as f64;

/// The tip joint's turns the polish weighs ([`Refiner::rivals_challenge`]): eighths of a turn,
/// so the Panda hand's half and quarter turns (its twins) and the basins between them, as
/// the tip search's coarse grid spans its range in 7 values.
pub(super) const POLISH_TIP_TURNS: usize = 8;

/// How many of the tip's turns, best as they are, the polish settles and weighs. Measured
/// (README, "The hand's turns at the mask's resolution"): all seven, before the round's
/// other two tests, took more wrong hands at three times the cost; one gained less
/// (held-out Kinect-like joint 7 12.0° against 10.8° calibrated, 14.8° against 11.9°
/// with an unknown camera).
pub(super) const POLISH_TIP_SETTLED: usize = 2;

/// How well the tip window's pixels could at best tell a settled turn of the hand from the
/// estimate (in the twin evidence's σ's, were every pixel where they differ on one side:
/// `√runs`) for the turn to win the pixels merely by more than half of them rather than by
/// [`AMBIGUOUS_SIGMAS`]: twice that, 16 runs ([`uncertainty::TWIN_RUN_PX`] each, 64 px at
/// 4 px) of difference. Why: where the hand is large in the image (calibrated Kinect dev
/// frames 17 and 89: 937 and 374 pixels differ) the settled objective took the right turn by
/// 3–4 margins while the pixels' excess stayed under 1σ (a ragged mask blurs a region
/// count), and the 2σ test threw it away; where the turns differ in a dozen or two pixels
/// (held-out Azure-like frames 18 and 19) the objective's gain was spurious and only the
/// pixels' verdict is worth anything (README, "The hand's turns where the hand is large").
pub(super) const TIP_DECIDABLE_SIGMAS: f64 = 2.0 * AMBIGUOUS_SIGMAS;

/// Where [`Refiner::tip_window_silhouettes`] drew its window in the image.
struct TipWindow {
    ox: u32,
    oy: u32,
    width: u32,
    image_width: u32,
    area: usize,
}

/// The native-resolution window around the tip the twins are compared in (the image's own
/// pixels; smaller images use all of theirs).
const NATIVE_WINDOW: (u32, u32) = (320, 240);

/// The share of the pixels where a twin and the current state differ that the twin must
/// explain to replace it: a clear majority, not a coin flip (1/2) on near-identical
/// silhouettes. Measured on the dev sets: 0.6 keeps the UR5's wrist 2 as it was (0.5 did not)
/// while taking most of the Panda's joint-7 gain (0.7 halved it).
const NATIVE_MAJORITY: f64 = 0.6;

impl Refiner {
    /// The last word on the tip joint's discrete twins (the Panda hand's half and quarter
    /// turns; the UR5's wrist 3), when the keypoints do not observe it, taken at the observed
    /// image's own resolution with the full meshes: at the refinement's, twins differ by a
    /// few dozen pixels, which a ragged mask's resampled contour can outweigh. Candidates: `q`
    /// and the tip joint turned by a half and a quarter turn either way (inside its limits);
    /// each rendered in a window of the image around the tip (only the hand moves, so one
    /// layer and the hand per candidate). Where a candidate and `q` differ, each pixel agrees
    /// with the observed mask for one of them; the candidate replaces `q` if it takes
    /// [`NATIVE_MAJORITY`] of those pixels (the best share wins); when `tracking`, none does
    /// (the evidence is only recorded for the confidence). Returns whether one did.
    pub(super) fn native_twin_choice(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &mut [f64],
        pose: &Isometry3<f64>,
        tracking: bool,
    ) -> Result<bool, RefineError> {
        if self.unobserved.is_empty() {
            return Ok(false);
        }
        let n = q.len();
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(n);
        cands.push(q, *pose);
        let turns = TWIN_TURNS;
        // The tip joint only (the last of the chain: the Panda's joint 7, the UR5's wrist 3),
        // whose turn changes only the tip link's silhouette.
        let tip_joint = n - 1;
        'fill: for &j in self.unobserved.iter().filter(|&&j| j == tip_joint) {
            let limits = self.model.joints()[j].limits;
            for turn in turns {
                let v = wrap_into_limits(q[j] + turn, &limits);
                if limits.contains(v) && (v - q[j]).abs() > 1e-9 {
                    if cands.len() == BATCH as usize {
                        break 'fill;
                    }
                    let t = cands.push(q, *pose);
                    t[j] = v;
                }
            }
        }
        let win = match self.tip_window_silhouettes(obs, &cands, q, pose) {
            Ok(w) => w,
            Err(e) => {
                self.cands = cands;
                return Err(e);
            }
        };
        let majority = NATIVE_MAJORITY;
        let mut best = (0.0f64, 0usize);
        for k in 1..cands.len() {
            let (mine, theirs) = self.tip_window_count(mask, &win, k, 0);
            let share = mine as f64 / (mine + theirs).max(1) as f64;
            // Tracking only weighs the twins (for the confidence): the tracker carries the
            // last frame's hand, and replaces it when a twin wins frame after frame.
            if share >= majority && share > best.0 && !tracking {
                best = (share, k);
            }
        }
        // The evidence of every other candidate against the winner, for its confidence.
        let mut counts = std::mem::take(&mut self.twin_counts);
        counts.clear();
        for k in (0..cands.len()).filter(|&k| k != best.1) {
            let (mine, theirs) = self.tip_window_count(mask, &win, best.1, k);
            counts.push((cands.joints(k)[tip_joint], mine, theirs));
        }
        self.twin_counts = counts;
        let changed = best.1 != 0;
        if changed {
            q.copy_from_slice(cands.joints(best.1));
        }
        self.cands = cands;
        Ok(changed)
    }

    /// The silhouettes of `cands` (rendered with the current held joints through `pose`) in
    /// a window of the image at its own resolution around the tip of `centre` (the render's
    /// pixel (x, y) is the image's (x + ox, y + oy); the links outside it culled), grown or
    /// shrunk by the frame's boundary offset, into `twin_sil` (one window after another).
    fn tip_window_silhouettes(
        &mut self,
        obs: &RefineEvidence,
        cands: &States,
        centre: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<TipWindow, RefineError> {
        let intr = obs.intrinsics;
        let (ww, wh) = (
            NATIVE_WINDOW.0.min(intr.width),
            NATIVE_WINDOW.1.min(intr.height),
        );
        forward_kinematics(&self.model, &mut self.data, centre)?;
        let tip = intr.project(&(pose * self.data.link_origin(self.model.tip_link())));
        let clampi = |v: f64, hi: u32| (v.round() as i64).clamp(0, i64::from(hi)) as u32;
        let ox = clampi(tip.x - f64::from(ww) / 2.0, intr.width - ww);
        let oy = clampi(tip.y - f64::from(wh) / 2.0, intr.height - wh);
        let window = PinholeIntrinsics {
            cx: intr.cx - f64::from(ox),
            cy: intr.cy - f64::from(oy),
            width: ww,
            height: wh,
            ..*intr
        };
        let hyps = hypotheses(cands, 0..cands.len(), &self.held);
        let outs = self
            .renderer
            .render_native(&self.model, &window, hyps.as_slice())?;
        // The silhouettes as the mask would draw them: grown or shrunk by the frame's
        // boundary offset (in the image's pixels; none when it is under half a pixel), so a
        // mask drawn too wide does not count a twin's extra pixels in its margin as evidence.
        let area = (ww * wh) as usize;
        let sil = &mut self.twin_sil;
        sil.clear();
        for o in outs {
            sil.extend(o.link.iter().map(|&l| l != 0));
        }
        let grow = (-self.boundary_px * f64::from(intr.width) / f64::from(self.config.width))
            .round() as i64;
        for k in 0..outs.len() {
            morph_window(
                &mut sil[k * area..(k + 1) * area],
                &mut self.twin_tmp,
                ww as usize,
                grow,
            );
        }
        Ok(TipWindow {
            ox,
            oy,
            width: ww,
            image_width: intr.width,
            area,
        })
    }

    /// Where window silhouettes `a` and `b` ([`Self::tip_window_silhouettes`]) differ, each
    /// pixel agrees with the observed `mask` for exactly one of them: how many for `a`, and
    /// how many for `b`.
    fn tip_window_count(
        &self,
        mask: &[bool],
        win: &TipWindow,
        a: usize,
        b: usize,
    ) -> (usize, usize) {
        let area = win.area;
        let (mut mine, mut theirs) = (0usize, 0usize);
        let sil = &self.twin_sil;
        let (sa, sb) = (
            &sil[a * area..(a + 1) * area],
            &sil[b * area..(b + 1) * area],
        );
        for (i, (&c, &r)) in sa.iter().zip(sb).enumerate() {
            if c != r {
                let (x, y) = (i as u32 % win.width + win.ox, i as u32 / win.width + win.oy);
                if c == mask[(y * win.image_width + x) as usize] {
                    mine += 1;
                } else {
                    theirs += 1;
                }
            }
        }
        (mine, theirs)
    }

    /// The evidence in the tip's native window for `rival` against `est` (both rendered with
    /// the current held joints through `pose`): the rival's excess of the pixels where the two
    /// differ in standard deviations of a fair coin, each run of [`TWIN_RUN_PX`] pixels
    /// counted once (the confidence's twin gap, [`Self::twin_gap`], from the other side), and
    /// how many such runs there are.
    pub(super) fn tip_window_gap(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        est: &[f64],
        rival: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<(f64, f64), RefineError> {
        let mut pair = std::mem::take(&mut self.cands);
        pair.reset(est.len());
        pair.push(est, *pose);
        pair.push(rival, *pose);
        let win = self.tip_window_silhouettes(obs, &pair, est, pose);
        self.cands = pair;
        let win = win?;
        let (mine, theirs) = self.tip_window_count(mask, &win, 1, 0);
        let runs = (mine + theirs).max(1) as f64 / uncertainty::TWIN_RUN_PX;
        Ok((pixel_vote_sigmas(mine, theirs), runs))
    }
}

/// Grow (`steps > 0`) or shrink (`steps < 0`) the silhouette `window` (row-major, `width`
/// wide) by `|steps|` pixels, one 4-neighbour step at a time (`tmp`: scratch). Outside the
/// window counts as the pixel itself: its border neither grows nor erodes it.
fn morph_window(window: &mut [bool], tmp: &mut Vec<bool>, width: usize, steps: i64) {
    let height = window.len() / width.max(1);
    for _ in 0..steps.unsigned_abs() {
        tmp.clear();
        tmp.extend_from_slice(window);
        let grow = steps > 0;
        for y in 0..height {
            for x in 0..width {
                let i = y * width + x;
                let me = tmp[i];
                let n = [
                    if x > 0 { tmp[i - 1] } else { me },
                    if x + 1 < width { tmp[i + 1] } else { me },
                    if y > 0 { tmp[i - width] } else { me },
                    if y + 1 < height { tmp[i + width] } else { me },
                ];
                window[i] = if grow {
                    me || n.contains(&true)
                } else {
                    me && !n.contains(&false)
                };
            }
        }
    }
}

/// How far from its first joint's axis [`Refiner::push_singular_splits`] lets a pair's second
/// joint lie and still count the pair singular.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum SplitReach {
    /// Within `SINGULAR_OFFSET_M`: for the restart's raw sweep, which takes a split
    /// unstepped on a 5 % margin.
    Raw,
    /// Within the axis test's own cone (`SINGULAR_AXIS_SIN` of the distance between them):
    /// for splits that are stepped and weighed by the noise (the shoulder challenge, the
    /// confidence). Why not the raw sweep too: further from singular a split is a candidate
    /// the steps must still settle, and there the cone took a held-out calibrated frame to
    /// its other elbow (README, "The shoulder's splits keep the elbow's tilt").
    Stepped,
}

/// The middle joint of a near-singular pair after the pair is split by `delta`: its value
/// `q_m` tilts the second axis `tilt` off the first (radians, signed about its own axis).
/// The tilt's direction turns with the split, and one joint can keep only its component
/// along the new tilt plane, `tilt·cos δ`: at a half turn that is the other elbow (the exact
/// alias, `−tilt`), at small splits nearly the same tilt. A plain split (the joint left as
/// it was) moves the tilted axis by `2·|tilt|·sin(δ/2)`, this by `|tilt·sin δ|`.
pub(super) fn tilt_after_split(q_m: f64, tilt: f64, delta: f64) -> f64 {
    q_m - tilt * (1.0 - delta.cos())
}

#[cfg(test)]
mod tests {
    use super::{morph_window, tilt_after_split};

    fn block(w: usize, h: usize, x0: usize, y0: usize, side: usize) -> Vec<bool> {
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y)
            })
            .collect()
    }

    /// A shoulder near its singularity (joint 1 about z, joint 2 about joint 1's x, tilted
    /// 4°): splitting joints 1 and 3 with joint 2 turned by `tilt_after_split` keeps the
    /// tilted axis nearer where it was than leaving joint 2 alone, by the predicted
    /// `|tilt·sin δ|` against `2·|tilt|·sin(δ/2)`, and a half turn is the exact alias.
    #[test]
    fn a_split_keeps_the_elbows_tilt() {
        use nalgebra::{Rotation3, Vector3};
        let axis = |q1: f64, q2: f64| {
            Rotation3::from_axis_angle(&Vector3::z_axis(), q1)
                * Rotation3::from_axis_angle(&Vector3::x_axis(), q2)
                * Vector3::z()
        };
        let (q1, q2) = (0.7f64, 4f64.to_radians());
        let z3 = axis(q1, q2);
        for v in 1..16 {
            let delta = v as f64 * std::f64::consts::PI / 8.0;
            let kept = tilt_after_split(q2, q2, delta);
            let moved = (axis(q1 + delta, kept) - z3).norm();
            let plain = (axis(q1 + delta, q2) - z3).norm();
            let predicted = (q2 * delta.sin()).abs();
            assert!(
                (moved - predicted).abs() < 0.02 * q2,
                "δ {delta}: {moved} vs {predicted}"
            );
            assert!(
                (plain - 2.0 * q2 * (delta / 2.0).sin()).abs() < 0.02 * q2,
                "δ {delta}: plain {plain}"
            );
            assert!(moved <= plain + 1e-12, "δ {delta}: {moved} > {plain}");
        }
        let alias = tilt_after_split(q2, q2, std::f64::consts::PI);
        assert!((alias + q2).abs() < 1e-15, "the other elbow: {alias}");
        assert!((axis(q1 + std::f64::consts::PI, alias) - z3).norm() < 1e-12);
    }

    /// One 4-neighbour step grows a 3×3 block into a 5×5 less its corners (21 pixels) and
    /// shrinks it to its centre; zero steps change nothing; the window's border neither grows
    /// nor erodes a block that touches it.
    #[test]
    fn windows_grow_and_shrink_by_whole_pixels() {
        let mut tmp = Vec::new();
        let b = block(9, 9, 3, 3, 3);
        let mut g = b.clone();
        morph_window(&mut g, &mut tmp, 9, 1);
        assert_eq!(g.iter().filter(|&&v| v).count(), 21);
        assert!(g[2 * 9 + 4] && !g[2 * 9 + 2]);
        let mut s = b.clone();
        morph_window(&mut s, &mut tmp, 9, -1);
        assert_eq!(s.iter().filter(|&&v| v).count(), 1);
        assert!(s[4 * 9 + 4]);
        let mut z = b.clone();
        morph_window(&mut z, &mut tmp, 9, 0);
        assert_eq!(z, b);
        // A 3×3 block in the corner: shrunk, only its inner corner pixel stays.
        let c = block(9, 9, 0, 0, 3);
        let mut cs = c.clone();
        morph_window(&mut cs, &mut tmp, 9, -1);
        assert_eq!(cs.iter().filter(|&&v| v).count(), 4);
        assert!(cs[0] && cs[1] && cs[9] && cs[10]);
        // Two steps are two single steps.
        let (mut two, mut once) = (b.clone(), b.clone());
        morph_window(&mut two, &mut tmp, 9, 2);
        morph_window(&mut once, &mut tmp, 9, 1);
        morph_window(&mut once, &mut tmp, 9, 1);
        assert_eq!(two, once);
    }
}
