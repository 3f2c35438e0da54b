//! From DREAM files to the stages' inputs, and ground truth for scoring.

use std::path::{Path, PathBuf};

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector2,
};

use crate::dataset::{read_camera_settings, read_frame, Frame};
use crate::geometry::{rigid_fit, PinholeIntrinsics};
use crate::robot::{forward_kinematics, KinematicsData};
use crate::{Error, Robot};

/// A 4×4 row-major rigid transform as an isometry (the rotation re-orthonormalised).
pub fn isometry_from_matrix(m: &Matrix4<f64>) -> Isometry3<f64> {
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
    let rot = Rotation3::from_matrix(&r);
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// `[[4 rows of 4]]` for JSON output.
pub fn matrix_rows(pose: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m = pose.to_homogeneous();
    let mut rows = [[0.0; 4]; 4];
    for (i, row) in rows.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    rows
}

/// Read a robot mask PNG (nonzero = robot) of the image's size. The mask must follow the
/// same exact pinhole as the keypoints (pixel centres at integer coordinates), as a real
/// camera's segmentation does.
pub fn read_mask(path: &Path, intrinsics: &PinholeIntrinsics) -> Result<Vec<bool>, Error> {
    let img = image::open(path)
        .map_err(|e| Error::Image {
            path: path.to_path_buf(),
            message: format!("not a readable image ({e})"),
        })?
        .to_luma8();
    let (w, h) = img.dimensions();
    if (w, h) != (intrinsics.width, intrinsics.height) {
        return Err(Error::Image {
            path: path.to_path_buf(),
            message: format!(
                "mask is {w}×{h}, the camera's image is {}×{}",
                intrinsics.width, intrinsics.height
            ),
        });
    }
    let mask: Vec<bool> = img.pixels().map(|p| p.0[0] != 0).collect();
    if let Some(problem) = mask_problem(&mask) {
        return Err(Error::DegenerateMask {
            path: path.to_path_buf(),
            problem,
        });
    }
    Ok(mask)
}

/// What makes a robot mask unusable, if anything: `is empty (no robot pixel)` or `is all
/// robot (no background pixel)`. Checked for mask files ([`read_mask`]) and for the masks a
/// caller hands the [`crate::Estimator`].
pub fn mask_problem(mask: &[bool]) -> Option<&'static str> {
    let robot = mask.iter().filter(|&&m| m).count();
    if robot == 0 {
        Some("is empty (no robot pixel)")
    } else if robot == mask.len() {
        Some("is all robot (no background pixel)")
    } else {
        None
    }
}

/// Pinhole intrinsics from a DREAM camera-settings file's values.
pub fn intrinsics_from(c: &crate::dataset::CameraSettings) -> PinholeIntrinsics {
    PinholeIntrinsics {
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        width: c.width,
        height: c.height,
    }
}

/// FK keypoints (base frame) and the matching camera-frame locations.
pub type KeypointPairs = (Vec<Point3<f64>>, Vec<Point3<f64>>);

/// A frame with everything the stages need.
#[derive(Debug, Clone)]
pub struct LoadedFrame {
    /// The parsed frame file.
    pub frame: Frame,
    /// The camera's pinhole and image size, from its camera settings.
    pub intrinsics: PinholeIntrinsics,
    /// Pixels in the robot's keypoint order; `None` where the frame lacks the keypoint or its
    /// pixel is null.
    pub pixels: Vec<Option<Vector2<f64>>>,
}

impl LoadedFrame {
    /// Read a frame and its camera file (default `_camera_settings.json` beside it). A
    /// keypoint the robot's map does not name is an error (a frame of another robot, or a
    /// renamed keypoint, would otherwise pass as missing keypoints).
    pub fn read(robot: &Robot, path: &Path, camera: Option<&Path>) -> Result<Self, Error> {
        let frame = read_frame(path)?;
        for kp in &frame.keypoints {
            let known = robot.keypoints.keypoints.iter().any(|k| k.name == kp.name);
            if !known {
                return Err(Error::UnknownKeypoint {
                    path: path.to_path_buf(),
                    name: kp.name.clone(),
                    robot: robot.model.name().to_string(),
                    known: robot.keypoint_names().join(", "),
                });
            }
        }
        let camera_path: PathBuf = camera
            .map(Path::to_path_buf)
            .unwrap_or_else(|| frame.camera_settings_path());
        let intrinsics = intrinsics_from(&read_camera_settings(&camera_path)?);
        let pixels = robot
            .keypoints
            .keypoints
            .iter()
            .map(|k| {
                frame
                    .keypoint(&k.name)
                    .and_then(|kp| kp.pixel)
                    .map(|p| Vector2::new(p[0], p[1]))
            })
            .collect();
        Ok(Self {
            frame,
            intrinsics,
            pixels,
        })
    }

    /// Ground-truth joints in chain order (names matched with or without a prefix such as
    /// `panda/`; extra joints such as fingers ignored).
    pub fn true_joints(&self, robot: &Robot) -> Result<Vec<f64>, Error> {
        robot
            .model
            .joints()
            .iter()
            .map(|j| {
                self.frame.joint(&j.name).ok_or_else(|| {
                    Error::Input(format!(
                        "{}: sim_state.joints has no `{}`",
                        self.frame.path.display(),
                        j.name
                    ))
                })
            })
            .collect()
    }

    /// Ground-truth held (off-chain) joints in [`RobotModel::held_joints`] order: the value
    /// `sim_state` lists for each (the Panda frames' finger opening), `None` where it lists
    /// none.
    ///
    /// [`RobotModel::held_joints`]: crate::robot::RobotModel::held_joints
    pub fn listed_held(&self, robot: &Robot) -> Vec<Option<f64>> {
        robot
            .model
            .held_joints()
            .iter()
            .map(|h| self.frame.joint(&h.name))
            .collect()
    }

    /// [`Self::listed_held`] with the model's default where the frame lists none: what a
    /// ground-truth render uses.
    pub fn true_held(&self, robot: &Robot) -> Vec<f64> {
        self.listed_held(robot)
            .iter()
            .zip(robot.model.held_joints())
            .map(|(v, h)| v.unwrap_or(h.default))
            .collect()
    }

    /// Ground-truth `camera_from_base`: the frame's key when present, else the rigid fit of
    /// the FK keypoints (at the true joints) to the frame's 3D `location`s (real DREAM).
    pub fn true_camera_from_base(&self, robot: &Robot) -> Result<Isometry3<f64>, Error> {
        if let Some(m) = &self.frame.camera_from_base {
            return Ok(isometry_from_matrix(m));
        }
        let (fk, cam) = self.true_keypoints(robot)?;
        Ok(rigid_fit(&fk, &cam)?)
    }

    /// FK keypoints (base frame, true joints) and the frame's camera-frame locations, for the
    /// keypoints that have both.
    pub fn true_keypoints(&self, robot: &Robot) -> Result<KeypointPairs, Error> {
        let q = self.true_joints(robot)?;
        let mut data = KinematicsData::new(&robot.model);
        forward_kinematics(&robot.model, &mut data, &q)?;
        let (mut fk, mut cam) = (Vec::new(), Vec::new());
        for (k, &l) in robot.keypoints.keypoints.iter().zip(&robot.keypoint_links) {
            if let Some(loc) = self.frame.keypoint(&k.name).and_then(|kp| kp.location_m) {
                fk.push(data.link_origin(l));
                cam.push(Point3::from(loc));
            }
        }
        Ok((fk, cam))
    }
}
