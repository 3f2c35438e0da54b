//! The initializer's distinct near-best fits, other basins up to the aliases, for the refiner
//! to choose among by silhouette.

use super::*;

impl Initializer {
    /// From all fits tried (`pool`), up to `max_alternatives` (`max_alternatives_unknown_camera`
    /// when `!camera_known`) nearly as good as the best (an
    /// RMS within `alternative_rms_ratio` of it, `alternative_margin_px` above it, or within
    /// `noise_rms`, the RMS a fit consistent with the keypoints' noise has) and
    /// in other basins, into `out.alternatives`: a free joint differs by more than 10° from
    /// the best and from each kept one, exact aliases counted as the same basin (the refiner
    /// tries those anyway); with `side_prior`, only fits whose camera sees the base from its
    /// mounting side.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn distinct_alternatives(
        &self,
        pool: &StateList,
        best_rms: f64,
        noise_rms: f64,
        camera_known: bool,
        free: &[bool],
        side_prior: bool,
        tmp: &mut Vec<f64>,
        order: &mut Vec<usize>,
        out: &mut InitialEstimate,
    ) {
        let limit = (best_rms * self.config.alternative_rms_ratio)
            .max(best_rms + self.config.alternative_margin_px)
            .max(noise_rms);
        let max = if camera_known {
            self.config.max_alternatives
        } else {
            self.config.max_alternatives_unknown_camera
        };
        order.clear();
        order.extend((0..pool.len()).filter(|&k| {
            pool.score(k).is_finite()
                && pool.score(k) <= limit
                && (!side_prior || hypotheses::camera_above_base(&pool.pose(k)))
        }));
        // By RMS, ties in the order tried (a stable order without a sort buffer).
        order.sort_unstable_by(|&a, &b| pool.score(a).total_cmp(&pool.score(b)).then(a.cmp(&b)));
        let joints = self.model.joints();
        let mut same_basin = |a: &[f64], b: &[f64]| -> bool {
            let close = |x: &[f64]| {
                (0..x.len())
                    .filter(|&i| free[i])
                    .all(|i| angle_difference(x[i], b[i]).abs() < 10f64.to_radians())
            };
            if close(a) {
                return true;
            }
            for &k in &self.observability.aliases {
                tmp.resize(a.len(), 0.0);
                let aliased = apply_alias_into(joints, a, k, tmp);
                debug_assert!(
                    aliased,
                    "alias indices are checked where the aliases are found"
                );
                if close(tmp) {
                    return true;
                }
            }
            false
        };
        let InitialEstimate {
            joints: best,
            alternatives,
            spare,
            ..
        } = out;
        spare.append(alternatives);
        for &k in order.iter() {
            if alternatives.len() >= max {
                break;
            }
            let q = pool.joints(k);
            if same_basin(q, best) || alternatives.iter().any(|a| same_basin(q, &a.joints)) {
                continue;
            }
            let mut alt = spare.pop().unwrap_or_else(|| Alternative {
                joints: Vec::with_capacity(q.len()),
                camera_from_base: Isometry3::identity(),
                rms_px: f64::NAN,
            });
            alt.joints.clear();
            alt.joints.extend_from_slice(q);
            alt.camera_from_base = pool.pose(k);
            alt.rms_px = pool.score(k);
            alternatives.push(alt);
        }
    }
}
