//! What the refiner scores: the robust contour costs (model→image against the observed
//! distance field, image→model against a render's), the keypoint term, IoU, and the batched
//! scoring of candidate states that every search shares.

use super::*;

impl Refiner {
    pub(super) fn huber(&self, s: f64) -> f64 {
        let a = s.abs().min(self.config.clip_px);
        let d = self.config.huber_px;
        if a <= d {
            0.5 * a * a
        } else {
            d * (a - d * 0.5)
        }
    }

    /// Mean silhouette cost over the rendered contour of output `k` (a full-view render),
    /// plus the region term (`config.region_weight` × the pixels where the render and the
    /// offset-corrected observed mask disagree, per contour pixel of the observed mask: one
    /// frame's constant, so no candidate gains by a longer or shorter contour of its own),
    /// and the contour count.
    pub(super) fn silhouette_cost(&self, k: usize) -> (f64, usize) {
        let (c, n) = self.silhouette_cost_on(k, &self.sdt);
        if self.config.region_weight <= 0.0 || n == 0 {
            return (c, n);
        }
        let per = self.config.region_weight / self.observed_contour_px;
        (c + per * self.disagreement(k) as f64, n)
    }

    /// The pixels where output `k` (a full-view render) and the offset-corrected observed
    /// mask disagree.
    pub(super) fn disagreement(&self, k: usize) -> usize {
        // In u32 lanes (a render has far fewer than 2³² pixels), which vectorise.
        self.outputs[k]
            .link
            .iter()
            .zip(&self.region_mask)
            .map(|(&l, &m)| u32::from(l != 0) ^ u32::from(m))
            .sum::<u32>() as usize
    }

    /// Render up to [`BATCH`] `candidates` through `cam` into the first outputs (coverage).
    pub(super) fn render_in_view(
        &mut self,
        cam: &PinholeIntrinsics,
        candidates: &States,
    ) -> Result<(), RefineError> {
        let n = candidates.len();
        let hyps = hypotheses(candidates, 0..n, &self.held);
        self.renderer.render_checked(
            &self.model,
            cam,
            hyps.as_slice(),
            &mut self.outputs[..n],
            Readback::Coverage,
        )
    }

    /// Render up to [`BATCH`] `candidates` through `cam` and return the index of the one with
    /// the lowest [`Self::symmetric_cost`] against `sdt` and `observed_contour`.
    pub(super) fn best_in_view(
        &mut self,
        cam: &PinholeIntrinsics,
        candidates: &States,
        sdt: &[f64],
        observed_contour: &[usize],
    ) -> Result<usize, RefineError> {
        self.render_in_view(cam, candidates)?;
        let mut best = (f64::INFINITY, 0usize);
        for c in 0..candidates.len() {
            let cost = self.symmetric_cost(c, sdt, observed_contour, best.0);
            if cost < best.0 {
                best = (cost, c);
            }
        }
        Ok(best.1)
    }

    /// Both directions of contour alignment for output `k`: the mean robust observed signed
    /// distance over the rendered contour (model→image) plus the mean robust rendered signed
    /// distance over the observed contour pixels `observed_contour` (image→model: features
    /// the observation has and the render lacks, such as the side of a nearly symmetric hand).
    ///
    /// Only a cost below `bound` matters to the searches (each keeps the lowest so far): the
    /// image→model term is never negative, so when model→image alone reaches `bound`, that
    /// term is skipped and model→image returned, which is still `>= bound`; and its sum stops
    /// once it is clearly past `bound`. The choice is the same as with every term computed.
    pub(super) fn symmetric_cost(
        &mut self,
        k: usize,
        sdt: &[f64],
        observed_contour: &[usize],
        bound: f64,
    ) -> f64 {
        let (m2i, _) = self.silhouette_cost_on(k, sdt);
        if observed_contour.is_empty() || m2i >= bound {
            return m2i;
        }
        // The render's signed distance only where it is read, at the observed contour, from
        // its rows' runs: exact up to the Huber clip, and any larger value clips the same.
        let out = &self.outputs[k];
        let (w, h) = (out.width as usize, out.height as usize);
        self.runs.build_from_links(&out.link, w, h);
        let reach = self.config.clip_px.max(0.0).ceil() as usize + 1;
        let n = observed_contour.len() as f64;
        let mut sum = 0.0;
        for (c, &i) in observed_contour.iter().enumerate() {
            let d = self.runs.signed_distance_at(i % w, i / w, reach);
            sum += self.huber(d + CONTOUR_EDGE_PX + self.zoom_shift);
            // The terms are not negative: once the partial sum is clearly past `bound`
            // (a relative margin far above rounding), the whole is too; stop.
            if c % 32 == 31 && m2i + sum / n > bound * (1.0 + 1e-12) {
                return m2i + sum / n;
            }
        }
        m2i + sum / n
    }

    /// [`Self::silhouette_cost`] against the signed distances `sdt`.
    pub(super) fn silhouette_cost_on(&self, k: usize, sdt: &[f64]) -> (f64, usize) {
        let out = &self.outputs[k];
        let (w, h) = (out.width as usize, out.height as usize);
        let (mut sum, mut n) = (0.0, 0usize);
        for_each_contour(&out.link, w, h, |i| {
            sum += self.huber(sdt[i] + CONTOUR_EDGE_PX);
            n += 1;
        });
        if n == 0 {
            (self.huber(self.config.clip_px), 0)
        } else {
            (sum / n as f64, n)
        }
    }

    pub(super) fn iou(&self, k: usize) -> f64 {
        let out = &self.outputs[k];
        let (mut i, mut u) = (0usize, 0usize);
        for (l, &m) in out.link.iter().zip(&self.observed_mask) {
            let r = *l != 0;
            i += (r && m) as usize;
            u += (r || m) as usize;
        }
        if u == 0 {
            1.0
        } else {
            i as f64 / u as f64
        }
    }

    pub(super) fn keypoint_cost(
        &mut self,
        obs: &RefineEvidence,
        q: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<f64, RefineError> {
        let kobs = KeypointObservation {
            keypoint_links: &self.keypoint_links,
            pixels: obs.pixels,
            intrinsics: obs.intrinsics,
        };
        let r = self.kp_ws[usize::from(!obs.camera_known)].residuals(
            &self.model,
            &mut self.data,
            &kobs,
            q,
            pose,
            &self.kp_fixed,
        )?;
        Ok(0.5 * r.norm_squared())
    }

    /// The objective of each of `states` into `values` (see [`Self::parts_of`]).
    pub(super) fn objectives_of(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        states: &States,
        w: Weights,
        values: &mut Vec<f64>,
    ) -> Result<(), RefineError> {
        self.parts.clear();
        self.parts_of(obs, cam, states, 0..states.len(), false)?;
        values.clear();
        values.extend(self.parts.iter().map(|&(s, kp)| w.objective(s, kp)));
        Ok(())
    }

    /// The silhouette mean cost and keypoint cost of `states[range]` appended to `self.parts`
    /// (rendered in batches into slots 1..=7; slot 0 untouched). One group per call: a batch
    /// that moves only the hand (or only the base) draws the rest once. With `differ`, also
    /// each state's pixels where its render and slot 0's differ, appended to `rival_differ`.
    pub(super) fn parts_of(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        states: &States,
        range: std::ops::Range<usize>,
        differ: bool,
    ) -> Result<(), RefineError> {
        let per = BATCH as usize - 1;
        for start in range.clone().step_by(per) {
            let end = (start + per).min(range.end);
            let hyps = hypotheses(states, start..end, &self.held);
            self.renderer.render_checked(
                &self.model,
                cam,
                hyps.as_slice(),
                &mut self.outputs[1..1 + end - start],
                Readback::Coverage,
            )?;
            for k in start..end {
                let slot = 1 + k - start;
                let (s, _) = self.silhouette_cost(slot);
                let kp = self.keypoint_cost(obs, states.joints(k), &states.pose(k))?;
                self.parts.push((s, kp));
                if differ {
                    let d = self.outputs[0]
                        .link
                        .iter()
                        .zip(&self.outputs[slot].link)
                        .map(|(&a, &b)| u32::from((a != 0) != (b != 0)))
                        .sum::<u32>();
                    self.rival_differ.push(f64::from(d));
                }
            }
        }
        Ok(())
    }

    /// Score `candidates` by their silhouettes in batches (slots 1..=7); if the best beats
    /// `current`, render it fully into slot 0 and return its objective and index.
    pub(super) fn best_of(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        candidates: &States,
        w: Weights,
        current: f64,
    ) -> Result<Option<(f64, usize)>, RefineError> {
        let mut values = std::mem::take(&mut self.values);
        self.objectives_of(obs, cam, candidates, w, &mut values)?;
        let best = values
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, f)| (f, i));
        self.values = values;
        let Some((f, idx)) = best else {
            return Ok(None);
        };
        if f >= current {
            return Ok(None);
        }
        let winner =
            [Hypothesis::new(candidates.joints(idx), candidates.pose(idx)).with_held(&self.held)];
        self.renderer.render_checked(
            &self.model,
            cam,
            &winner,
            &mut self.outputs[..1],
            Readback::All,
        )?;
        Ok(Some((f, idx)))
    }

    /// After a search in a zoomed view: render `candidate` in the full view into slot 0 and
    /// return its objective if it is no worse than `current`; otherwise (or when it is the
    /// current state) leave slot 0 showing `current_state` and return `None`.
    pub(super) fn keep_if_better(
        &mut self,
        obs: &RefineEvidence,
        current_state: (&[f64], &Isometry3<f64>),
        candidate: (&[f64], &Isometry3<f64>),
        w: Weights,
        current: f64,
    ) -> Result<Option<f64>, RefineError> {
        let held = std::mem::take(&mut self.held);
        let out =
            self.keep_if_better_held(obs, current_state, candidate, (&held, &held), w, current);
        self.held = held;
        out
    }

    /// [`Self::keep_if_better`] where the states' held joints differ too (`held`: the
    /// current's and the candidate's).
    pub(super) fn keep_if_better_held(
        &mut self,
        obs: &RefineEvidence,
        current_state: (&[f64], &Isometry3<f64>),
        candidate: (&[f64], &Isometry3<f64>),
        held: (&[f64], &[f64]),
        w: Weights,
        current: f64,
    ) -> Result<Option<f64>, RefineError> {
        let cam = obs.intrinsics.scaled(self.config.width, self.config.height);
        let render = |this: &mut Self, (q, p): (&[f64], &Isometry3<f64>), h: &[f64]| {
            let hyp = [Hypothesis::new(q, *p).with_held(h)];
            this.renderer.render_checked(
                &this.model,
                &cam,
                &hyp,
                &mut this.outputs[..1],
                Readback::All,
            )
        };
        if candidate.0 == current_state.0 && candidate.1 == current_state.1 && held.0 == held.1 {
            render(self, current_state, held.0)?;
            return Ok(None);
        }
        render(self, candidate, held.1)?;
        let (sc, _) = self.silhouette_cost(0);
        let f = w.objective(sc, self.keypoint_cost(obs, candidate.0, candidate.1)?);
        if f <= current {
            return Ok(Some(f));
        }
        render(self, current_state, held.0)?;
        Ok(None)
    }
}
