//! The multi-hypothesis keypoint fit: each start posed by PnP and fitted, each joint's other
//! 1D minimum (depth flip), basin hopping from the best, and the rescue starts (a Halton
//! sequence over the free joints' ranges) when the best still reprojects badly.

use super::workers::JobKind;
use super::*;

impl Initializer {
    /// The other local minimum, over joint `i` alone, of the image error of the first
    /// keypoint it moves off its axis (the depth flip of the arm beyond joint `i`), written
    /// into `out`; `false` when there is none.
    pub(super) fn flip_joint(
        &mut self,
        q: &[f64],
        i: usize,
        camera_from_base: &Isometry3<f64>,
        input: &KeypointInput,
        out: &mut [f64],
    ) -> bool {
        let limits = self.model.joints()[i].limits;
        let (lo, hi) = if limits.is_bounded() {
            (limits.lower_rad, limits.upper_rad)
        } else {
            (-std::f64::consts::PI, std::f64::consts::PI)
        };
        // First keypoint moved by joint i and off its axis.
        if forward_kinematics(&self.model, &mut self.data, q).is_err() {
            return false;
        }
        let frame = self.data.base_from_joint[i];
        let Some(k) = (0..self.keypoint_links.len()).find(|&k| {
            let l = self.keypoint_links[k];
            let local = frame.inverse() * self.data.link_origin(l);
            self.model.links()[l].moved_by > i
                && local.x.hypot(local.y) > 1e-6
                && input.pixels[k].is_some()
        }) else {
            return false;
        };
        let Some(target) = input.pixels[k] else {
            return false;
        };
        const SAMPLES: usize = 72;
        let mut errs = [0.0f64; SAMPLES];
        // Joint i turns the keypoint about its axis (the frame's z) and nothing else moves
        // it: its position at angle θ is the frame times Rz(θ) times its position in the
        // joint's turned frame at q[i]. One turn per sample instead of the whole chain's FK.
        let turned = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -q[i])
            * (frame.inverse() * self.data.link_origin(self.keypoint_links[k]));
        let camera_from_joint = camera_from_base * frame;
        for (s, e) in errs.iter_mut().enumerate() {
            let theta = lo + (hi - lo) * s as f64 / (SAMPLES - 1) as f64;
            let (sin, cos) = theta.sin_cos();
            let at = Point3::new(
                cos * turned.x - sin * turned.y,
                sin * turned.x + cos * turned.y,
                turned.z,
            );
            let p = camera_from_joint * at;
            *e = if p.z > 1e-6 {
                (input.intrinsics.project(&p) - target).norm_squared()
            } else {
                f64::INFINITY
            };
        }
        let mut best: Option<(f64, f64)> = None;
        for s in 0..SAMPLES {
            let left = if s > 0 { errs[s - 1] } else { f64::INFINITY };
            let right = if s + 1 < SAMPLES {
                errs[s + 1]
            } else {
                f64::INFINITY
            };
            if errs[s] <= left && errs[s] <= right {
                let theta = lo + (hi - lo) * s as f64 / (SAMPLES - 1) as f64;
                if angle_difference(theta, q[i]).abs() > 15f64.to_radians()
                    && best.is_none_or(|(e, _)| errs[s] < e)
                {
                    best = Some((errs[s], theta));
                }
            }
        }
        let Some((_, theta)) = best else {
            return false;
        };
        out.copy_from_slice(q);
        out[i] = theta;
        true
    }

    /// Entries `range` of `starts` posed into `out`: each start at its camera
    /// ([`Pnp::Full`]), then with `flip_hypotheses` each free joint's depth flip
    /// ([`Self::flip_joint`]) at its own. A start whose keypoints admit no pose is dropped,
    /// not fatal: the last such error is returned.
    pub(super) fn pose_starts(
        &mut self,
        starts: &StateList,
        range: std::ops::Range<usize>,
        input: &KeypointInput,
        options: &FitOptions,
        out: &mut StateList,
    ) -> Option<InitError> {
        let n = self.model.dof();
        let mut tmp = std::mem::take(&mut self.buffers.flip);
        tmp.clear();
        tmp.resize(n, 0.0);
        let mut last_err = None;
        for k in range {
            let pose = match self.pose_for(starts.joints(k), input, Pnp::Full) {
                Ok(p) => p,
                Err(e) => {
                    last_err = Some(e);
                    continue;
                }
            };
            out.push(starts.joints(k), pose);
            if self.config.flip_hypotheses {
                for i in (0..n).filter(|&i| options.free_joints[i]) {
                    if self.flip_joint(starts.joints(k), i, &pose, input, &mut tmp) {
                        if let Ok(fp) = self.pose_for(&tmp, input, Pnp::Full) {
                            out.push(&tmp, fp);
                        }
                    }
                }
            }
        }
        self.buffers.flip = tmp;
        last_err
    }

    /// The camera pose for joints `q`: the calibrated one, else PnP of their keypoints, with
    /// the effort `pnp` asks for.
    pub(super) fn pose_for(
        &mut self,
        q: &[f64],
        input: &KeypointInput,
        pnp: Pnp,
    ) -> Result<Isometry3<f64>, InitError> {
        if let Some(p) = input.camera_from_base {
            return Ok(p);
        }
        self.pnp_pairs(q, input)?;
        let (points, pixels) = (&self.buffers.pnp_points, &self.buffers.pnp_pixels);
        let solution = match pnp {
            Pnp::Full => solve_pnp(points, pixels, input.intrinsics)?,
            Pnp::ClosedForm => {
                solve_pnp_closed_form(points, pixels, input.intrinsics, START_PNP_STEPS)?
            }
        };
        Ok(solution.camera_from_base)
    }

    /// The keypoint links' base-frame positions at `q` and their observed pixels (present
    /// keypoints only) into the PnP buffers.
    fn pnp_pairs(&mut self, q: &[f64], input: &KeypointInput) -> Result<(), InitError> {
        forward_kinematics(&self.model, &mut self.data, q)?;
        let b = &mut self.buffers;
        b.pnp_points.clear();
        b.pnp_pixels.clear();
        for (k, &l) in self.keypoint_links.iter().enumerate() {
            if let Some(p) = input.pixels[k] {
                b.pnp_points.push(self.data.link_origin(l));
                b.pnp_pixels.push(p);
            }
        }
        Ok(())
    }

    /// Fit the keypoints from one start (in the reusable workspace: the joints are in
    /// `fit_ws[slot].joints()`), record the fit in `pool` (the alternatives are chosen from
    /// it) and return its pose and RMS.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn fit_start(
        &mut self,
        slot: usize,
        obs: &KeypointObservation,
        start: &[f64],
        pose: &Isometry3<f64>,
        options: &FitOptions,
        pool: &mut StateList,
    ) -> Result<(Isometry3<f64>, f64), InitError> {
        let (fp, rms) = fit_keypoints_in(
            &mut self.fit_ws[slot],
            &self.model,
            &mut self.data,
            obs,
            start,
            pose,
            options,
        )?;
        pool.push_scored(self.fit_ws[slot].joints(), fp, rms);
        Ok((fp, rms))
    }

    /// The multi-hypothesis keypoint fit from the regressor's `q_reg`: starts (the estimate,
    /// its mirror, their aliases, each joint's depth flip), basin hopping from the best fit,
    /// rescue starts when it still misses, a polish; the best into `out`, with the
    /// alternatives.
    pub(super) fn fit_hypotheses(
        &mut self,
        obs: &KeypointObservation,
        q_reg: &[f64],
        input: &KeypointInput,
        options: &mut FitOptions,
        sc: &mut Scratch,
        out: &mut InitialEstimate,
    ) -> Result<(), InitError> {
        let camera_known = input.camera_from_base.is_some();
        let n = self.model.dof();
        let slot = usize::from(!camera_known);
        let pi = std::f64::consts::PI;
        options.iterations = self.config.fit_iterations;
        let Scratch {
            starts,
            posed,
            pool,
            fits,
            cands,
            owned,
            hop_seq,
            batch,
            fitted,
            best_q,
            tmp,
            order,
        } = sc;
        for l in [
            &mut *starts,
            &mut *posed,
            &mut *pool,
            &mut *fits,
            &mut *cands,
            &mut *owned,
            &mut *batch,
            &mut *fitted,
        ] {
            l.reset(n);
        }
        tmp.clear();
        tmp.resize(n, 0.0);
        // Gauge joints (unknown camera) are held at their range midpoint: the camera pose
        // absorbs the rotation, and the pair stays consistent.
        let gauge_mid = |t: &mut [f64], gauge: &[bool], mid: &[f64]| {
            for (i, v) in t.iter_mut().enumerate() {
                if !camera_known && gauge[i] {
                    *v = mid[i];
                }
            }
        };
        let s0 = starts.push(q_reg, Isometry3::identity());
        gauge_mid(s0, &self.observability.gauge, &self.mid);
        self.mirror_into(starts.joints(0), tmp);
        if tmp
            .iter()
            .zip(starts.joints(0))
            .any(|(a, b)| angle_difference(*a, *b).abs() > 1e-3)
        {
            starts.push(tmp, Isometry3::identity());
        }
        for ai in 0..self.observability.aliases.len() {
            let a = self.observability.aliases[ai];
            for k in 0..starts.len() {
                tmp.copy_from_slice(starts.joints(k));
                let t = starts.push(tmp, Isometry3::identity());
                let aliased = apply_alias_into(self.model.joints(), tmp, a, t);
                debug_assert!(
                    aliased,
                    "alias indices are checked where the aliases are found"
                );
                gauge_mid(t, &self.observability.gauge, &self.mid);
            }
        }
        // Each start posed (and its depth flips), then each posed start fitted: independent
        // hypotheses, in one batch each.
        let dropped = self.run_batch(JobKind::Poses, slot, starts, input, options, posed)?;
        if posed.is_empty() {
            return Err(dropped.expect("a start failed"));
        }
        self.run_batch(JobKind::Fits, slot, posed, input, options, fitted)?;
        let mut tried = 0;
        for k in 0..fitted.len() {
            tried += 1;
            let (q, fp, rms) = (fitted.joints(k), fitted.pose(k), fitted.score(k));
            pool.push_scored(q, fp, rms);
            fits.push_scored(q, fp, rms);
        }
        let free = &options.free_joints;
        // With an unknown camera, only fits that see the base from its mounting side count
        // (`camera_above_base`), when any of the first fits does. When the best sees it from
        // below, its depth reflection (which reprojects the keypoints alike) is fitted too.
        if !camera_known && self.config.camera_above_base {
            let best_any = (0..fits.len()).min_by(|&a, &b| fits.score(a).total_cmp(&fits.score(b)));
            if let Some(b) = best_any.filter(|&b| !camera_above_base(&fits.pose(b))) {
                let reflected = self.depth_reflection_into(fits.joints(b), &fits.pose(b), tmp);
                if let Some(pose) = reflected {
                    tried += 1;
                    let (fp, rms) = self.fit_start(slot, obs, tmp, &pose, options, pool)?;
                    fits.push_scored(self.fit_ws[slot].joints(), fp, rms);
                }
            }
        }
        let side_prior = !camera_known
            && self.config.camera_above_base
            && (0..fits.len()).any(|k| camera_above_base(&fits.pose(k)));
        let admissible = |pose: &Isometry3<f64>| !side_prior || camera_above_base(pose);
        // Fits as good as the best (aliases are exactly as good) are told apart by the
        // regressor's estimate, the learned prior.
        let best_rms = (0..fits.len())
            .filter(|&k| admissible(&fits.pose(k)))
            .map(|k| fits.score(k))
            .fold(f64::INFINITY, f64::min);
        let prior_distance = |q: &[f64]| -> f64 {
            (0..q.len())
                .filter(|&i| free[i])
                .map(|i| angle_difference(q[i], q_reg[i]).abs())
                .sum()
        };
        let mut best: Option<usize> = None;
        for k in 0..fits.len() {
            if fits.score(k) > best_rms * 1.05 + 0.05 || !admissible(&fits.pose(k)) {
                continue;
            }
            if best.is_none_or(|b| prior_distance(fits.joints(k)) < prior_distance(fits.joints(b)))
            {
                best = Some(k);
            }
        }
        let bk = best.expect("at least one hypothesis");
        best_q.clear();
        best_q.extend_from_slice(fits.joints(bk));
        let (mut bp, mut br) = (fits.pose(bk), fits.score(bk));
        // Basin hopping: from the best fit, try the other side of each joint (and the
        // mirror) and keep any that fits better, for a few rounds.
        for _ in 0..self.config.hop_rounds {
            let mut improved = false;
            cands.reset(n);
            if self.config.flip_hypotheses {
                for i in (0..n).filter(|&i| free[i]) {
                    if self.flip_joint(best_q, i, &bp, input, tmp) {
                        cands.push(tmp, Isometry3::identity());
                    }
                }
            }
            self.mirror_into(best_q, tmp);
            cands.push(tmp, Isometry3::identity());
            // Half-aliases: (q_i + π, −q_{i+1}) turns a segment over its neighbour; with
            // the rest refitted this reaches basins a single-joint flip cannot.
            for i in 0..n.saturating_sub(1) {
                if free[i] && free[i + 1] {
                    let j = self.model.joints();
                    let c = cands.push(best_q, Isometry3::identity());
                    c[i] = wrap_into_limits(best_q[i] + pi, &j[i].limits);
                    c[i + 1] = wrap_into_limits(-best_q[i + 1], &j[i + 1].limits);
                }
            }
            // Each candidate from the best fit's camera, and (an unknown camera) from its own
            // closed-form PnP, which no fit changes (one batch; a calibrated camera is both,
            // and one fit). The fits from the best fit's camera change where a fit becomes
            // the best and moves it: they go in batches, the rest of one fitted again from
            // the new best (as for the rescue below).
            if !camera_known {
                self.run_batch(JobKind::ClosedPoses, slot, cands, input, options, owned)?;
            }
            hop_seq.clear();
            for c in 0..cands.len() {
                hop_seq.push((c, false));
                if !camera_known && owned.score(c).is_finite() {
                    hop_seq.push((c, true));
                }
            }
            let mut best = Best {
                q: best_q,
                pose: bp,
                rms: br,
            };
            tried += self.fit_in_order(
                slot,
                input,
                options,
                hop_seq.len(),
                &mut best,
                (batch, fitted),
                |s, best, _, batch| {
                    let (c, own) = hop_seq[s];
                    let pose = if own { owned.pose(c) } else { best.pose };
                    batch.push(cands.joints(c), pose);
                },
                |fitted, k, best| {
                    let (q, fp, rms) = (fitted.joints(k), fitted.pose(k), fitted.score(k));
                    pool.push_scored(q, fp, rms);
                    if rms < best.rms * 0.999 - 1e-9 && admissible(&fp) {
                        improved = true;
                        // Only the fits from the best fit's camera change with it.
                        best.take(q, fp, rms)
                    } else {
                        false
                    }
                },
            )?;
            (bp, br) = (best.pose, best.rms);
            if !improved {
                break;
            }
        }
        // Rescue: a fit that still misses the keypoints sits in a wrong basin (or the
        // keypoints are noisy); spread-out starts over the free joints' ranges (a fixed
        // low-discrepancy sequence: deterministic), kept only if clearly better. Each starts
        // from the best fit's camera (so far), which already puts the keypoints within a few
        // pixels: PnP of a configuration drawn at random would pose an arm that matches
        // nothing, and cost (with its multi-start fallback) three times the fit.
        //
        // A start is the best fit so far with its free joints drawn, at its camera: batches
        // of starts are fitted at once, and where a fit becomes the best and so changes the
        // later starts (an unknown camera moves; the held joints never do), the fits after it
        // in its batch are dropped and fitted again from it: the fits one thread gives, in
        // its order.
        let pool_rescue = br > self.config.rescue_alternatives_px;
        if br > self.config.rescue_rms_px {
            let mut best = Best {
                q: best_q,
                pose: bp,
                rms: br,
            };
            tried += self.fit_in_order(
                slot,
                input,
                options,
                self.config.rescue_starts,
                &mut best,
                (batch, fitted),
                |s, best, model, batch| {
                    let t = batch.push(best.q, best.pose);
                    for i in (0..n).filter(|&i| free[i]) {
                        let (lo, hi) = model.joints()[i].limits.search_range();
                        t[i] = lo + (hi - lo) * halton(s + 1, PRIMES[i % PRIMES.len()]);
                    }
                },
                |fitted, k, best| {
                    let (q, fp, rms) = (fitted.joints(k), fitted.pose(k), fitted.score(k));
                    if pool_rescue {
                        pool.push_scored(q, fp, rms);
                    }
                    if rms < best.rms * 0.8 && admissible(&fp) {
                        // The later starts are the best's held joints (which no fit moves)
                        // at its camera.
                        let held =
                            (0..n).any(|i| !free[i] && q[i].to_bits() != best.q[i].to_bits());
                        best.take(q, fp, rms) || held
                    } else {
                        false
                    }
                },
            )?;
            bp = best.pose;
        }
        options.iterations = self.config.polish_iterations;
        let (pose, rms) = fit_keypoints_in(
            &mut self.fit_ws[slot],
            &self.model,
            &mut self.data,
            obs,
            best_q,
            &bp,
            options,
        )?;
        options.iterations = self.config.fit_iterations;
        out.joints.clear();
        out.joints.extend_from_slice(self.fit_ws[slot].joints());
        out.camera_from_base = pose;
        out.reprojection_rms_px = rms;
        out.hypotheses = tried;
        let coordinates = 2 * obs.pixels.iter().filter(|p| p.is_some()).count();
        let fitted = options.free_joints.iter().filter(|&&f| f).count()
            + if options.free_pose { 6 } else { 0 };
        let noise = noise_consistent_rms(rms, coordinates, fitted);
        self.distinct_alternatives(
            pool,
            rms,
            noise,
            camera_known,
            &options.free_joints,
            side_prior,
            tmp,
            order,
            out,
        );
        Ok(())
    }
}

impl Initializer {
    /// [`Self::depth_reflection_into`], allocating: the mirrored joints and their pose.
    pub fn depth_reflection(
        &mut self,
        q: &[f64],
        camera_from_base: &Isometry3<f64>,
    ) -> Option<(Vec<f64>, Isometry3<f64>)> {
        let mut out = q.to_vec();
        let pose = self.depth_reflection_into(q, camera_from_base, &mut out)?;
        Some((out, pose))
    }

    /// The depth reflection of the fit `(q, camera_from_base)`: the arm reflected through
    /// the plane across the line of sight through its keypoints' centroid, which under weak
    /// perspective projects alike. A reflection is not a motion, so the arm taken is the
    /// mirror through the base's x–z plane ([`Self::mirror_into`], into `out`), posed by the
    /// rigid fit of its keypoint links onto the reflected ones (exact for a mirror-symmetric
    /// arm such as the Panda). `None` where the keypoints' centroid is not in front of the
    /// camera or the fit is degenerate.
    pub fn depth_reflection_into(
        &mut self,
        q: &[f64],
        camera_from_base: &Isometry3<f64>,
        out: &mut [f64],
    ) -> Option<Isometry3<f64>> {
        forward_kinematics(&self.model, &mut self.data, q).ok()?;
        let b = &mut self.buffers;
        b.pnp_points.clear();
        b.pnp_points.extend(
            self.keypoint_links
                .iter()
                .map(|&l| camera_from_base * self.data.link_origin(l)),
        );
        let centroid = b.pnp_points.iter().map(|p| p.coords).sum::<Vector3<f64>>()
            / b.pnp_points.len().max(1) as f64;
        if centroid.z <= 0.0 {
            return None;
        }
        let v = centroid.normalize();
        for p in b.pnp_points.iter_mut() {
            *p -= 2.0 * v.dot(&(p.coords - centroid)) * v;
        }
        self.mirror_into(q, out);
        forward_kinematics(&self.model, &mut self.data, out).ok()?;
        let b = &mut self.buffers;
        b.mirror_targets.clear();
        b.mirror_targets.extend(
            self.keypoint_links
                .iter()
                .map(|&l| self.data.link_origin(l)),
        );
        rigid_fit(&b.mirror_targets, &b.pnp_points).ok()
    }
}

/// Whether the camera's centre lies on the robot's side of the base's mounting plane (the
/// base frame's `z ≥ 0`).
pub fn camera_above_base(camera_from_base: &Isometry3<f64>) -> bool {
    camera_from_base
        .inverse_transform_point(&Point3::origin())
        .z
        >= 0.0
}

/// How hard [`Initializer::pose_for`] works for a pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Pnp {
    /// [`solve_pnp`] with its multi-start fallback: the first starts and their depth flips,
    /// whose poses' diversity finds basins, and the paper path's answer.
    Full,
    /// A basin hop's second start (its first is the best fit's pose): the closed form
    /// refined [`START_PNP_STEPS`] ([`solve_pnp_closed_form`]; the fit moves the pose after).
    ClosedForm,
}

/// Levenberg–Marquardt steps of a basin-hopping start's closed-form PnP: enough to leave
/// the closed form's algebraic error for the reprojection's basin; the fit after it moves
/// the pose with the joints.
const START_PNP_STEPS: usize = 20;

const PRIMES: [usize; 8] = [2, 3, 5, 7, 11, 13, 17, 19];

/// The best fit so far of [`Initializer::fit_hypotheses`], as [`Initializer::fit_in_order`]
/// hands it to its starts and its fits.
struct Best<'a> {
    q: &'a mut [f64],
    pose: Isometry3<f64>,
    rms: f64,
}

impl Best<'_> {
    /// `q`, `pose`, `rms` become the best; whether the camera moved.
    fn take(&mut self, q: &[f64], pose: Isometry3<f64>, rms: f64) -> bool {
        let moved = !same_pose(&pose, &self.pose);
        self.q.copy_from_slice(q);
        (self.pose, self.rms) = (pose, rms);
        moved
    }
}

impl Initializer {
    /// `count` starts fitted and taken in the order one thread makes them, in batches
    /// ([`BATCH_PER_THREAD`] a thread; one at a time on one thread): `start(s, best, model,
    /// batch)` pushes start `s` as it is from the best fit so far, `take(fitted, k, best)`
    /// takes batch entry `k`'s fit (in order) and says whether it changed what the later
    /// starts are, in which case the rest of its batch is fitted again from it. Returns the
    /// fits taken (`count`).
    #[allow(clippy::too_many_arguments)]
    fn fit_in_order(
        &mut self,
        slot: usize,
        input: &KeypointInput,
        options: &FitOptions,
        count: usize,
        best: &mut Best,
        (batch, fitted): (&mut StateList, &mut StateList),
        mut start: impl FnMut(usize, &Best, &RobotModel, &mut StateList),
        mut take: impl FnMut(&StateList, usize, &mut Best) -> bool,
    ) -> Result<usize, InitError> {
        let threads = self.batch_threads();
        let per_batch = if threads > 1 {
            BATCH_PER_THREAD * threads
        } else {
            1
        };
        let mut done = 0;
        while done < count {
            let end = (done + per_batch).min(count);
            batch.reset(self.model.dof());
            for s in done..end {
                start(s, best, &self.model, batch);
            }
            self.run_batch(JobKind::Fits, slot, batch, input, options, fitted)?;
            let mut next = end;
            for k in 0..end - done {
                if take(fitted, k, best) {
                    next = done + k + 1;
                    break;
                }
            }
            done = next;
        }
        Ok(count)
    }
}

/// Fits per thread in one batch of the basin hops' and the rescue's starts: where a fit
/// becomes the best with an unknown camera the rest of its batch is fitted again (that
/// happens a few times per frame at most), so a batch is kept short; long enough that
/// handing it over (a few µs) is small against its fits (10–20 µs each).
const BATCH_PER_THREAD: usize = 8;

/// The same pose, bit for bit.
fn same_pose(a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
    let bits = |p: &Isometry3<f64>| {
        let (t, r) = (p.translation.vector, p.rotation.coords);
        [t.x, t.y, t.z, r.x, r.y, r.z, r.w].map(f64::to_bits)
    };
    bits(a) == bits(b)
}

/// The `i`-th element of the van der Corput sequence in base `b` (one coordinate of a Halton
/// sequence), in [0, 1).
fn halton(mut i: usize, b: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= b as f64;
        r += f * (i % b) as f64;
        i /= b;
    }
    r
}

/// The RMS reprojection (per keypoint, pixels) of a fit that explains the keypoints as well as
/// their noise allows, read from the best fit's `best_rms` over `coordinates` residuals with
/// `fitted` parameters: the noise's variance per coordinate is the best fit's sum of squares
/// over its residual degrees of freedom, so the RMS is `best_rms · √(m / (m − p))`; infinite
/// where the fit has none left (every fit then explains the keypoints exactly as well). Why:
/// with an unknown camera seven keypoints (14 coordinates) meet 11 fitted parameters (five
/// joints and the camera), the best fit absorbs most of the noise, and another basin — on the
/// noisy dev sets often the truth's — reprojects at twice the best fit's RMS and still within
/// the noise (README, "The initializer's other basins, stepped").
pub(super) fn noise_consistent_rms(best_rms: f64, coordinates: usize, fitted: usize) -> f64 {
    // The per-keypoint RMS of two coordinates each at the noise the best fit's residual
    // implies (its sum of squares: `best_rms²` per keypoint).
    let sum_sq = best_rms * best_rms * (coordinates / 2) as f64;
    edmpose_geometry::keypoint_fit::residual_noise(sum_sq, coordinates, fitted)
        .map_or(f64::INFINITY, |sigma| sigma * std::f64::consts::SQRT_2)
}

#[cfg(test)]
mod tests {
    use super::noise_consistent_rms;

    /// Seven keypoints (14 coordinates): with an unknown camera (five joints and the camera,
    /// 11 parameters) three residual degrees of freedom are left, so the noise reprojects at
    /// √(14/3) ≈ 2.16 times the best fit's RMS; with a calibrated camera (six joints) at
    /// √(14/8) ≈ 1.32 times, below the fixed ratio the alternatives already allow (1.5); a
    /// fit with no residual freedom bounds nothing.
    #[test]
    fn the_noise_reprojects_above_the_best_fit_by_the_parameters_it_fitted() {
        let unknown = noise_consistent_rms(1.0, 14, 11);
        assert!(
            (unknown - (14.0f64 / 3.0).sqrt()).abs() < 1e-12,
            "{unknown}"
        );
        let known = noise_consistent_rms(2.0, 14, 6);
        assert!(
            (known - 2.0 * (14.0f64 / 8.0).sqrt()).abs() < 1e-12,
            "{known}"
        );
        assert!(known / 2.0 < 1.5 && unknown > 2.0);
        assert_eq!(noise_consistent_rms(1.0, 12, 12), f64::INFINITY);
        assert_eq!(noise_consistent_rms(1.0, 10, 11), f64::INFINITY);
        assert_eq!(noise_consistent_rms(0.0, 14, 11), 0.0);
    }
}
