//! Lists of configurations (joint vectors, each with a camera pose and a score) in flat
//! buffers that keep their capacity: the hypotheses and candidates of the initializer and the
//! refiner's searches, without an allocation per entry (or any, once grown).

use nalgebra::Isometry3;

/// Joint vectors of one length with a camera pose and a score each.
#[derive(Debug, Clone, Default)]
pub struct StateList {
    n: usize,
    joints: Vec<f64>,
    poses: Vec<Isometry3<f64>>,
    scores: Vec<f64>,
}

impl StateList {
    /// Room for `states` entries of `n` joints.
    pub fn with_capacity(n: usize, states: usize) -> Self {
        Self {
            n,
            joints: Vec::with_capacity(n * states),
            poses: Vec::with_capacity(states),
            scores: Vec::with_capacity(states),
        }
    }

    /// Empty the list for entries of `n` joints (the capacity stays).
    pub fn reset(&mut self, n: usize) {
        self.n = n;
        self.joints.clear();
        self.poses.clear();
        self.scores.clear();
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Append `q` (length `n`) at `pose` with score NaN; returns the new entry's joints to
    /// edit.
    pub fn push(&mut self, q: &[f64], pose: Isometry3<f64>) -> &mut [f64] {
        self.push_scored(q, pose, f64::NAN)
    }

    /// Append `q` at `pose` with `score`; returns the new entry's joints to edit.
    pub fn push_scored(&mut self, q: &[f64], pose: Isometry3<f64>, score: f64) -> &mut [f64] {
        assert_eq!(q.len(), self.n, "joint count");
        self.joints.extend_from_slice(q);
        self.poses.push(pose);
        self.scores.push(score);
        let k = self.poses.len() - 1;
        &mut self.joints[k * self.n..]
    }

    /// Drop the last entry.
    pub fn pop(&mut self) {
        self.poses.pop();
        self.scores.pop();
        self.joints.truncate(self.poses.len() * self.n);
    }

    pub fn joints(&self, k: usize) -> &[f64] {
        &self.joints[k * self.n..(k + 1) * self.n]
    }

    pub fn joints_mut(&mut self, k: usize) -> &mut [f64] {
        &mut self.joints[k * self.n..(k + 1) * self.n]
    }

    pub fn pose(&self, k: usize) -> Isometry3<f64> {
        self.poses[k]
    }

    pub fn pose_mut(&mut self, k: usize) -> &mut Isometry3<f64> {
        &mut self.poses[k]
    }

    pub fn score(&self, k: usize) -> f64 {
        self.scores[k]
    }

    pub fn set_score(&mut self, k: usize, score: f64) {
        self.scores[k] = score;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_round_trip_and_reuse_their_buffers() {
        let mut s = StateList::with_capacity(3, 2);
        s.push(&[1.0, 2.0, 3.0], Isometry3::identity())[1] = 5.0;
        s.push_scored(&[4.0, 5.0, 6.0], Isometry3::translation(1.0, 0.0, 0.0), 0.5);
        assert_eq!(s.len(), 2);
        assert_eq!(s.joints(0), &[1.0, 5.0, 3.0]);
        assert_eq!(s.joints(1), &[4.0, 5.0, 6.0]);
        assert_eq!(s.score(1), 0.5);
        assert!(s.score(0).is_nan());
        assert_eq!(s.pose(1).translation.vector.x, 1.0);
        s.pop();
        assert_eq!(s.len(), 1);
        let cap = s.joints.capacity();
        s.reset(3);
        assert!(s.is_empty());
        s.push(&[0.0; 3], Isometry3::identity());
        s.push(&[0.0; 3], Isometry3::identity());
        assert_eq!(s.joints.capacity(), cap);
    }
}
