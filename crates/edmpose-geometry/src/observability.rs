//! What a robot's keypoints can and cannot tell about each chain joint, fixed per robot and
//! keypoint map: which joints they observe (with a calibrated camera and without), which
//! joints are a gauge of the camera pose, and which joint triples are exact aliases. The
//! initializer computes it once; the refiner takes it whole.

use edmpose_robot::{forward_kinematics, KinematicsData, RobotError, RobotModel};
use nalgebra::Point3;

use crate::PointSetModel;

/// What keypoints can tell about each chain joint (chain order).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Observability {
    /// Per joint: the keypoints determine it with a calibrated camera (a gauge joint is
    /// observed there: the keypoints' image positions show it).
    pub observed_known: Vec<bool>,
    /// Per joint: the keypoints determine it with an unknown camera (observable from the
    /// point set, minus the gauge joints).
    pub observed_unknown: Vec<bool>,
    /// Per joint: a gauge freedom of the camera pose (every keypoint it does not move lies
    /// on its axis), unobservable without a calibrated camera (the Panda's joint 1).
    pub gauge: Vec<bool>,
    /// Exact keypoint aliases: triples `(i, i+1, i+2)`, by first index, for which
    /// `(q_i + π, −q_{i+1}, q_{i+2} + π)` moves no keypoint (the Panda's shoulder flip).
    pub aliases: Vec<usize>,
}

impl Observability {
    /// The observability of `model` seen through keypoints on `keypoint_links`, with the
    /// point set's observable joints.
    pub fn of(
        model: &RobotModel,
        keypoint_links: &[usize],
        point_set: &PointSetModel,
    ) -> Result<Self, RobotError> {
        // Gauge test at a generic configuration (at special ones, e.g. the Panda's q2 = 0, a
        // later axis can line up with an earlier one).
        let generic: Vec<f64> = model
            .joints()
            .iter()
            .map(|j| {
                if j.limits.is_bounded() {
                    j.limits.lower_rad + 0.37 * (j.limits.upper_rad - j.limits.lower_rad)
                } else {
                    0.37
                }
            })
            .collect();
        let mut data = KinematicsData::new(model);
        forward_kinematics(model, &mut data, &generic)?;
        let gauge: Vec<bool> = (0..model.dof())
            .map(|i| {
                let frame = data.base_from_joint[i];
                keypoint_links
                    .iter()
                    .filter(|&&l| model.links()[l].moved_by <= i)
                    .all(|&l| {
                        let local = frame.inverse() * data.link_origin(l);
                        local.x.hypot(local.y) < 1e-9
                    })
            })
            .collect();
        let aliases = find_aliases(model, keypoint_links, &mut data)?;
        let dof = model.dof();
        let observed_for = |known: bool| -> Vec<bool> {
            (0..dof)
                .map(|i| {
                    if gauge[i] {
                        known
                    } else {
                        point_set.observable()[i]
                    }
                })
                .collect()
        };
        let (observed_known, observed_unknown) = (observed_for(true), observed_for(false));
        Ok(Self {
            observed_known,
            observed_unknown,
            gauge,
            aliases,
        })
    }

    /// The joints observed with (`true`) or without a calibrated camera.
    pub fn observed(&self, camera_known: bool) -> &[bool] {
        if camera_known {
            &self.observed_known
        } else {
            &self.observed_unknown
        }
    }

    /// Chain joints it describes.
    pub fn dof(&self) -> usize {
        self.gauge.len()
    }

    /// Whether it is consistent (every list one per joint, aliases inside the chain) for a
    /// chain of `dof` joints.
    pub fn fits(&self, dof: usize) -> bool {
        self.observed_known.len() == dof
            && self.observed_unknown.len() == dof
            && self.gauge.len() == dof
            && self.aliases.iter().all(|&a| a + 2 < dof)
    }
}

/// Exact keypoint aliases of a chain (see [`Observability::aliases`]), found numerically at a
/// few configurations.
fn find_aliases(
    model: &RobotModel,
    keypoint_links: &[usize],
    data: &mut KinematicsData,
) -> Result<Vec<usize>, RobotError> {
    let n = model.dof();
    let configs: Vec<Vec<f64>> = [0.23, 0.61, 0.87]
        .iter()
        .map(|t| {
            model
                .joints()
                .iter()
                .enumerate()
                .map(|(i, j)| {
                    let f = (t + 0.13 * i as f64) % 1.0;
                    if j.limits.is_bounded() {
                        j.limits.lower_rad + f * (j.limits.upper_rad - j.limits.lower_rad)
                    } else {
                        f * 6.0 - 3.0
                    }
                })
                .collect()
        })
        .collect();
    let mut out = Vec::new();
    for i in 0..n.saturating_sub(2) {
        let mut exact = true;
        for q in &configs {
            forward_kinematics(model, data, q)?;
            let before: Vec<Point3<f64>> = keypoint_links
                .iter()
                .map(|&l| data.link_origin(l))
                .collect();
            let mut a = q.clone();
            a[i] += std::f64::consts::PI;
            a[i + 1] = -a[i + 1];
            a[i + 2] += std::f64::consts::PI;
            forward_kinematics(model, data, &a)?;
            if keypoint_links
                .iter()
                .zip(&before)
                .any(|(&l, b)| (data.link_origin(l) - b).norm() > 1e-9)
            {
                exact = false;
                break;
            }
        }
        if exact {
            out.push(i);
        }
    }
    Ok(out)
}
