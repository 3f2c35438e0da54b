//! The global searches over what keypoints cannot tell, each a batched render of candidates
//! kept only if the full objective drops: the camera gauge (coarse sweep, fine in the base's
//! view), singular joint pairs and their splits, exact aliases with the unobserved joints over
//! a grid, and the multi-start of the unobserved joints. What each moves is what its candidates
//! change; the CPU rasterizer draws the rest once per batch. The tip's view is `tip.rs`, the
//! challenges by the full objective `challenges.rs`, the twins at the image's resolution
//! `native.rs`.

use super::*;

impl Refiner {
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
        self.push_singular_splits_by(q, pose, cands, reach, &SPLIT_SWEEP)
    }

    /// [`Self::push_singular_splits`] with the splits' turns `deltas` (radians) instead of a
    /// full turn's sixteenths.
    pub(super) fn push_singular_splits_by(
        &mut self,
        q: &[f64],
        pose: &Isometry3<f64>,
        cands: &mut States,
        reach: SplitReach,
        deltas: &[f64],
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
                for &delta in deltas {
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
pub(super) fn bin_centre(limits: &edmpose_robot::JointLimits, v: usize, k: usize) -> f64 {
    let (lo, hi) = limits.search_range();
    nearest_within_limits(lo + (hi - lo) * (v as f64 + 0.5) / k as f64, limits)
}

/// The splits [`Refiner::push_singular_splits`] sweeps: sixteenths of a turn, 22.5° to
/// 337.5°.
const SPLIT_SWEEP: [f64; 15] = {
    let mut deltas = [0.0; 15];
    let mut v = 1;
    while v < 16 {
        deltas[v - 1] = v as f64 * std::f64::consts::PI / 8.0;
        v += 1;
    }
    deltas
};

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
    use super::tilt_after_split;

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
}
