//! The tip's view: the unobserved joints (the Panda's joint 7) and the held joints (the
//! finger opening) searched in a magnified view of the tip link, where a turn of the hand
//! moves more than the pixel it moves at the refinement's resolution, and the tip's polish
//! (its joints settled by Gauss–Newton in that view). Each batch moves only the hand, so the
//! CPU rasterizer draws the arm once.

use super::search::bin_centre;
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
        let Some(zoom) = self.zoom_on_tip(obs, mask, q, pose)? else {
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
        let Some(zoom) = self.zoom_on_tip(obs, mask, q, pose)? else {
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
}

/// The distance between two angles on the circle, in `[0, π]`.
fn turn_distance(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}
