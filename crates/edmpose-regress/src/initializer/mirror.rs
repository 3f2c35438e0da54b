//! The mirror hypothesis: the configuration whose link origins reflect an estimate's through
//! the base x–z plane, fitted for any arm (damped least squares on the link origins).

use super::*;

impl Initializer {
    /// The mirror configuration: the configuration whose link origins are the reflection of
    /// `q`'s through the base's x–z plane (`F_0`'s), base kept. Read off the reflected point
    /// set by the IK layer (axes reflected as polar and as pseudo-vectors: two readings), then
    /// Levenberg–Marquardt on the reflected link origins; the better fit wins. For
    /// mirror-symmetric arms (the Panda) this is `(−q1, q2, −q3, q4, −q5, q6, …)`; joints
    /// beyond the point set keep their value.
    pub fn mirror(&mut self, q: &[f64]) -> Vec<f64> {
        let mut out = q.to_vec();
        self.mirror_into(q, &mut out);
        out
    }

    /// [`Self::mirror`] into `out` (`q.len()` long).
    pub fn mirror_into(&mut self, q: &[f64], out: &mut [f64]) {
        out.copy_from_slice(q);
        let f0 = *self.point_set.base_from_f0();
        let reflect = |p: Point3<f64>| {
            let l = f0.inverse() * p;
            f0 * Point3::new(l.x, -l.y, l.z)
        };
        if forward_kinematics(&self.model, &mut self.data, q).is_err() {
            return;
        }
        let b = &mut self.buffers;
        b.mirror_targets.clear();
        b.mirror_targets.extend(
            self.mirror_links
                .iter()
                .map(|&l| reflect(self.data.link_origin(l))),
        );
        let mut best = f64::INFINITY;
        for pseudo in [false, true] {
            let b = &mut self.buffers;
            self.point_set.points(q, &mut b.mirror_points);
            for i in 0..self.point_set.joints_in_set() {
                let p = b.mirror_points[PointSetModel::origin_index(i)].coords;
                let axis = b.mirror_points[PointSetModel::axis_index(i)].coords - p;
                let sp = Vector3::new(p.x, -p.y, p.z);
                let sa = Vector3::new(axis.x, -axis.y, axis.z);
                b.mirror_points[PointSetModel::origin_index(i)] = Point3::from(sp);
                b.mirror_points[PointSetModel::axis_index(i)] =
                    Point3::from(if pseudo { sp - sa } else { sp + sa });
            }
            ik_layer_into(&self.point_set, &b.mirror_points, true, &mut b.angles);
            b.mirror_start.clear();
            b.mirror_start.extend_from_slice(q);
            for (i, a) in b.angles.iter().enumerate() {
                b.mirror_start[i] = wrap_into_limits(*a, &self.model.joints()[i].limits);
            }
            let cost = self.fit_link_origins();
            if cost < best {
                best = cost;
                out.copy_from_slice(&self.buffers.lm_q);
            }
        }
    }

    /// Least squares of the mirror links' origins onto `mirror_targets` (base frame) over
    /// the point set's joints, from `mirror_start`: Levenberg–Marquardt, 20 steps, into
    /// `lm_q`. Returns the final cost.
    pub(super) fn fit_link_origins(&mut self) -> f64 {
        let m = self.point_set.joints_in_set();
        let b = &mut self.buffers;
        b.lm_q.clear();
        b.lm_q.extend_from_slice(&b.mirror_start);
        b.lm_trial.clear();
        b.lm_trial.extend_from_slice(&b.mirror_start);
        let (model, data, links) = (&self.model, &mut self.data, &self.mirror_links);
        let cost_at = |data: &mut KinematicsData, q: &[f64], targets: &[Point3<f64>]| -> f64 {
            if forward_kinematics(model, data, q).is_err() {
                return f64::INFINITY;
            }
            links
                .iter()
                .zip(targets)
                .map(|(&l, t)| (data.link_origin(l) - t).norm_squared())
                .sum()
        };
        let mut cost = cost_at(data, &b.lm_q, &b.mirror_targets);
        let mut damping = Damping::new(1e-3, 0.3, 10.0, 1e-12, f64::INFINITY);
        for _ in 0..20 {
            b.lm_h.fill(0.0);
            b.lm_g.fill(0.0);
            forward_kinematics(model, data, &b.lm_q).ok();
            for (&l, t) in links.iter().zip(&b.mirror_targets) {
                let r = data.link_origin(l) - t;
                if edmpose_robot::point_jacobian(model, data, l, &Point3::origin(), &mut b.lm_jac)
                    .is_err()
                {
                    continue;
                }
                for a in 0..m {
                    b.lm_g[a] += b.lm_jac[a].dot(&r);
                    for c in 0..m {
                        b.lm_h[(a, c)] += b.lm_jac[a].dot(&b.lm_jac[c]);
                    }
                }
            }
            if !damping.step(&mut b.lm_factor, &b.lm_h, &b.lm_g, 1e-9, &mut b.lm_step) {
                break;
            }
            b.lm_trial.copy_from_slice(&b.lm_q);
            for a in 0..m {
                b.lm_trial[a] = model.joints()[a].limits.clamp(b.lm_q[a] + b.lm_step[a]);
            }
            let c = cost_at(data, &b.lm_trial, &b.mirror_targets);
            if c < cost {
                b.lm_q.copy_from_slice(&b.lm_trial);
                cost = c;
                damping.accepted();
            } else {
                damping.rejected();
            }
        }
        cost
    }
}
