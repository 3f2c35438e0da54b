//! The paper's path: keypoints → scale-free 2D features → the MLP → the 3D EDM → classical
//! MDS → the IK layer → joint angles.

use super::*;

impl Initializer {
    /// The regressor alone: features → MLP → cMDS → IK layer, wrapped into the limits.
    /// Joints the point set does not reach take their range midpoint.
    pub fn regress(&mut self, input: &KeypointInput) -> Result<Vec<f64>, InitError> {
        let mut q = vec![0.0; self.model.dof()];
        self.regress_into(input, &mut q)?;
        Ok(q)
    }

    /// [`Self::regress`] into `q` (one value per chain joint).
    pub fn regress_into(&mut self, input: &KeypointInput, q: &mut [f64]) -> Result<(), InitError> {
        let k = self.keypoint_links.len();
        if input.pixels.len() != k {
            return Err(InitError::KeypointCount {
                expected: k,
                got: input.pixels.len(),
            });
        }
        compute_features(
            self.mlp.info().features,
            input.pixels,
            input.intrinsics,
            &mut self.features,
        )?;
        self.mlp
            .forward(&self.features, &mut self.mlp_scratch, &mut self.output);
        let b = &mut self.buffers;
        b.packed.clear();
        b.packed.extend(self.output.iter().map(|&v| v as f64));
        unpack_upper(&b.packed, &mut b.edm);
        b.mds.embed(&b.edm, &mut b.mds_points);
        ik_layer_into(&self.point_set, &b.mds_points, true, &mut b.angles);
        q.copy_from_slice(&self.mid);
        for (i, a) in b.angles.iter().enumerate() {
            if a.is_finite() {
                q[i] = wrap_into_limits(*a, &self.model.joints()[i].limits);
            }
        }
        Ok(())
    }
}
