//! The estimate's discrete alternatives challenged by the full objective after their own
//! Levenberg–Marquardt steps: the initializer's other starts, the tip joint's half-turn twin,
//! the gauge's best other turn, the shoulder's aliases and splits, the wrist's turns, and at
//! the image's resolution the polish's rivals (the listed ambiguities, the tip's turns, the
//! gauge's half step). A challenger replaces the estimate only by a margin of the noise.

use super::search::SplitReach;
use super::*;

impl Refiner {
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
        let (won, gain) =
            self.challenge_by_best(obs, cam, q, pose, w, current, |this, q, pose, cands| {
                this.push_gauge_turns(g, q, pose, cands);
                Ok(())
            })?;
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
        self.challenge_by_best(obs, cam, q, pose, w, current, |this, q, _, cands| {
            for k in (0..this.start_rivals.len()).filter(|&k| k != chosen) {
                let t = cands.push(this.start_rivals.joints(k), this.start_rivals.pose(k));
                // The joints the keypoints do not observe are the starts' defaults: the
                // estimate's searches have found them since. A start is scored as given, a
                // challenger only inside the limits (as the refinement brings its start
                // inside).
                for &j in &this.unobserved {
                    t[j] = q[j];
                }
                for (v, joint) in t.iter_mut().zip(this.model.joints()) {
                    *v = joint.limits.clamp(*v);
                }
            }
            Ok(())
        })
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
        let camera_known = obs.camera_known;
        self.challenge_by_best(obs, cam, q, pose, w, current, |this, q, pose, cands| {
            this.push_aliases(q, pose, camera_known, cands)?;
            this.push_singular_splits(q, pose, cands, SplitReach::Stepped)
        })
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
        self.challenge_by_best(obs, cam, q, pose, w, current, |this, q, pose, cands| {
            this.push_joint_turns(q, pose, j, WRIST_TURNS, cands);
            Ok(())
        })
        .map(|(won, _)| won)
    }

    /// The polish's rivals against the polished estimate (`q`, `pose`, the held joints,
    /// objective `current` under `w`; `mask` the observed one), in two rounds, each taken by
    /// [`Self::rivals_round`] (`q`, `pose`, held joints and `current` updated where a rival
    /// wins):
    /// 1. `polish_rivals`: the estimate's ambiguities from the coarser refinement, and the
    ///    estimates its challenges replaced there. Why: at the mask's own resolution the
    ///    objective holds the truth better than at 320×240 (README, "The estimate polished at
    ///    the mask's resolution"); a listed competitor is one the coarser view could not rule
    ///    out, and a challenge at 320×240 steps its challenger but not the estimate, so it
    ///    favours the challenger where the estimate has not settled (noisy Kinect frame 42
    ///    with an unknown camera: an estimate 5° from the truth lost to its alias, 176° off,
    ///    by 474 to 517, where the truth's basin settles to 233; README, "The challenges'
    ///    losers weighed again").
    /// 2. The walks ([`Self::half_step`]), each at most [`RefineConfig::walk_steps`]
    ///    half steps of the sweeps at 320×240 ([`POLISH_GAUGE_TURN`]), the next tried only
    ///    after a win, first the gauge's, then the splits':
    ///    - with an unknown camera the gauge joint turned either way, the camera turned back
    ///      so every keypoint stays put. Why: the gauge searches at 320×240 step in
    ///      sixteenths of a turn and leave the gauge up to half a step off, where the whole
    ///      robot's silhouette at the mask's resolution still tells it (`eval --mask-iou`:
    ///      on the noisy Kinect set, frames with joint 1 10–35° off whose truth the mask
    ///      prefers by 2–16 σ); unknown-camera Kinect joint 1 12.1 → 10.1° (README, "The
    ///      gauge's half step at the mask's resolution"). They also leave it a whole step or
    ///      more off, where one half step wins and the next would too: noisy Kinect joint 1
    ///      9.2 → 8.1° with the walk;
    ///    - each singular pair's split (the Panda's joints 1 and 3 at joint 2 ≈ 0), in
    ///      either camera mode. Why: the split's sweep at 320×240 leaves it a step or so off
    ///      on the noisy sets (joints 1 and 3 each 22–35° off, their sum right); noisy Kinect
    ///      frame 8 with an unknown camera 22 / 23° → 0 / 0° (README, "The polish's walks").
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
    /// `polish_jumped` says whether any round took over.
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
    ) -> Result<(), RefineError> {
        let n = q.len();
        let rivals = std::mem::take(&mut self.polish_rivals);
        let listed = RivalRound::Listed;
        let won = self.rivals_round(obs, cam, q, pose, w, current, &rivals, listed);
        self.polish_rivals = rivals;
        self.polish_jumped = won?.is_some();
        if !self.polish_turns {
            return Ok(());
        }
        for walk in [Walk::Gauge, Walk::Split] {
            self.polish_jumped |= self.walk(obs, cam, q, pose, w, current, walk)?;
        }
        let tip = n - 1;
        if !self.unobserved.contains(&tip) {
            return Ok(());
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
        self.polish_jumped |= round?.is_some();
        Ok(())
    }

    /// A walk: [`Self::half_step`] again after each win, at most
    /// [`RefineConfig::walk_steps`] times. Returns whether any step took over.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn walk(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        walk: Walk,
    ) -> Result<bool, RefineError> {
        let mut moved = false;
        for _ in 0..self.config.walk_steps {
            if !self.half_step(obs, cam, q, pose, w, current, walk)? {
                break;
            }
            moved = true;
        }
        Ok(moved)
    }

    /// One step of a walk (round 2 of [`Self::rivals_challenge`], and with a calibrated
    /// camera the estimate's own split walk after its challenges): (`q`, `pose`) turned by
    /// half the sweeps' step ([`POLISH_GAUGE_TURN`]) either way, the better of the two turns
    /// as it is weighed as a listed rival is (settled, kept by the frame's noise):
    /// - [`Walk::Gauge`], with an unknown camera: the gauge joint turned, the camera turned
    ///   back so that every keypoint stays put;
    /// - [`Walk::Split`]: each singular pair's split (one joint turned by δ, the other back),
    ///   the links between the pair the only evidence.
    ///
    /// Returns whether a turn took over (false where there is nothing to turn).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn half_step(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        walk: Walk,
    ) -> Result<bool, RefineError> {
        let gauge = match walk {
            Walk::Gauge => match self.gauges.first().filter(|_| !obs.camera_known) {
                Some(&g) => Some(g),
                None => return Ok(false),
            },
            Walk::Split => None,
        };
        if gauge.is_some() {
            forward_kinematics(&self.model, &mut self.data, q)?;
        }
        let n = q.len();
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(n);
        let turns = [-POLISH_GAUGE_TURN, POLISH_GAUGE_TURN];
        let filled = match gauge {
            Some(g) => {
                self.push_gauge_turns_by(g, q, pose, turns.into_iter(), &mut cands);
                Ok(())
            }
            None => self.push_singular_splits_by(q, pose, &mut cands, SplitReach::Stepped, &turns),
        };
        if filled.is_err() || cands.is_empty() {
            self.cands = cands;
            return filled.map(|()| false);
        }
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

    /// The challengers of the estimate in `q`, `pose` that `fill` pushes (given the estimate;
    /// into the candidate buffer, which goes back to `self.cands` on every path, errors
    /// included), the best of them by the objective as they are, then stepped and kept by
    /// [`Self::challenge_by_steps`] by the frame's noise. Returns whether it won and what its
    /// steps gained over its raw objective (NaN without a challenger: an empty list renders
    /// nothing and loses, so callers need not check).
    #[allow(clippy::too_many_arguments)]
    fn challenge_by_best(
        &mut self,
        obs: &RefineEvidence,
        cam: &PinholeIntrinsics,
        q: &mut [f64],
        pose: &mut Isometry3<f64>,
        w: Weights,
        current: &mut f64,
        fill: impl FnOnce(&mut Self, &[f64], &Isometry3<f64>, &mut States) -> Result<(), RefineError>,
    ) -> Result<(bool, f64), RefineError> {
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(q.len());
        if let Err(e) = fill(self, q, pose, &mut cands) {
            self.cands = cands;
            return Err(e);
        }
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
                    self.challenge_losers.push(&self.challenge_q, pose0);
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

/// What a step of a walk ([`Refiner::half_step`]) turns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Walk {
    /// The gauge joint, the camera turned back (an unknown camera only).
    Gauge,
    /// Each singular pair's split.
    Split,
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
