//! The immutable robot model: links, the serial chain, held joints, visual specs.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::RobotError;

/// Position limits of a chain joint, radians. Continuous joints have infinite limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub lower_rad: f64,
    pub upper_rad: f64,
}

impl JointLimits {
    /// Whether both limits are finite.
    pub fn is_bounded(&self) -> bool {
        self.lower_rad.is_finite() && self.upper_rad.is_finite()
    }

    /// Midpoint of the range (0 for continuous joints).
    pub fn midpoint(&self) -> f64 {
        if self.is_bounded() {
            0.5 * (self.lower_rad + self.upper_rad)
        } else {
            0.0
        }
    }

    /// The interval a search over this joint spans: its limits when they are at most one turn
    /// wide, else one turn centred on zero (continuous joints, the UR5's ±2π), where wider
    /// intervals would only revisit the same angles.
    pub fn search_range(&self) -> (f64, f64) {
        if self.is_bounded() && self.upper_rad - self.lower_rad <= std::f64::consts::TAU {
            (self.lower_rad, self.upper_rad)
        } else {
            (-std::f64::consts::PI, std::f64::consts::PI)
        }
    }

    /// Whether a value lies within the range (limits included).
    pub fn contains(&self, value_rad: f64) -> bool {
        (self.lower_rad..=self.upper_rad).contains(&value_rad)
    }

    /// Clamp a value into the range.
    pub fn clamp(&self, value_rad: f64) -> f64 {
        value_rad.clamp(self.lower_rad, self.upper_rad)
    }
}

/// A revolute (or continuous) joint on the serial chain.
#[derive(Debug, Clone)]
pub struct ChainJoint {
    pub name: String,
    pub limits: JointLimits,
    pub continuous: bool,
    /// Index of the link this joint moves (its URDF child).
    pub child_link: usize,
}

/// How a link hangs off its parent link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LinkMotion {
    /// The base link itself.
    Root,
    /// A fixed joint.
    Fixed,
    /// Moved by chain joint `index` (0-based) about the joint frame's z axis.
    Chain { index: usize },
    /// Moved by an off-chain movable joint (a gripper finger): held joint `index` of
    /// [`RobotModel::held_joints`], through `value = multiplier · held[index] + offset` (a URDF
    /// mimic; 1 and 0 for the held joint itself), along (prismatic) or about (revolute)
    /// `axis`, a unit vector in the joint frame.
    Held {
        index: usize,
        axis: Vector3<f64>,
        prismatic: bool,
        multiplier: f64,
        offset: f64,
    },
}

/// A movable joint off the serial chain that changes the robot's appearance but not its
/// keypoints (the Panda's finger opening). Its URDF mimics follow it. Renders use
/// [`HeldJoint::default`] unless a value is given ([`KinematicsData::held`]).
///
/// [`KinematicsData::held`]: crate::KinematicsData::held
#[derive(Debug, Clone, PartialEq)]
pub struct HeldJoint {
    pub name: String,
    /// Prismatic (metres) or revolute (radians).
    pub prismatic: bool,
    /// Its range (metres or radians); infinite for a continuous joint.
    pub limits: JointLimits,
    /// The value used when none is given: [`ChainSpec::held_values`], else the midpoint of
    /// its range (0 without one).
    pub default: f64,
    /// The URDF joints that move with it: itself, then its mimics.
    pub followers: Vec<String>,
}

/// One visual element of a link, as the URDF gives it.
#[derive(Debug, Clone)]
pub enum VisualSpec {
    Mesh {
        path: PathBuf,
        scale: Vector3<f64>,
        link_from_visual: Isometry3<f64>,
    },
    Box {
        size: Vector3<f64>,
        link_from_visual: Isometry3<f64>,
    },
    Cylinder {
        radius: f64,
        length: f64,
        link_from_visual: Isometry3<f64>,
    },
    Sphere {
        radius: f64,
        link_from_visual: Isometry3<f64>,
    },
}

/// A link of the model (every link below the base, on the chain or not).
#[derive(Debug, Clone)]
pub struct Link {
    pub name: String,
    /// Parent link index; `None` only for the base.
    pub parent: Option<usize>,
    pub motion: LinkMotion,
    /// Fixed transform from the parent link's frame to the joint frame. For chain joints the
    /// joint's axis is folded in so that the joint turns about this frame's +z.
    pub parent_from_joint: Isometry3<f64>,
    /// Fixed rotation from the (rotated) joint frame to the child link frame: undoes the axis
    /// fold so the link frame is exactly the URDF's.
    pub joint_from_link: UnitQuaternion<f64>,
    /// Number of chain joints that move this link: joints `0..moved_by`.
    pub moved_by: usize,
    pub visuals: Vec<VisualSpec>,
}

/// Which serial chain to build from a URDF, and where to hold off-chain joints.
#[derive(Debug, Clone, Default)]
pub struct ChainSpec {
    /// Base link; default: the URDF's root link.
    pub base_link: Option<String>,
    /// Tip link; default: the child of the last revolute joint of an unbranched chain.
    pub tip_link: Option<String>,
    /// Values for movable joints that are not on the chain (e.g. gripper fingers), in metres or
    /// radians. Default for each: the midpoint of its limits (0 without limits).
    pub held_values: HashMap<String, f64>,
}

/// The immutable model of a serial robot arm, built once from a URDF.
#[derive(Debug, Clone)]
pub struct RobotModel {
    name: String,
    source: Option<PathBuf>,
    links: Vec<Link>,
    joints: Vec<ChainJoint>,
    tip_link: usize,
    /// Off-chain movable joints that no other joint mimics.
    held: Vec<HeldJoint>,
}

fn pose_to_isometry(pose: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = pose.xyz.0;
    let [r, p, yaw] = pose.rpy.0;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(r, p, yaw),
    )
}

fn kind_name(kind: &urdf_rs::JointType) -> &'static str {
    match kind {
        urdf_rs::JointType::Revolute => "revolute",
        urdf_rs::JointType::Continuous => "continuous",
        urdf_rs::JointType::Prismatic => "prismatic",
        urdf_rs::JointType::Fixed => "fixed",
        urdf_rs::JointType::Floating => "floating",
        urdf_rs::JointType::Planar => "planar",
        urdf_rs::JointType::Spherical => "spherical",
    }
}

fn is_rotary(kind: &urdf_rs::JointType) -> bool {
    matches!(
        kind,
        urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous
    )
}

/// The rotation that carries +z onto `axis` (unit), used to fold a joint axis into its frame.
fn fold_axis(joint: &str, axis: [f64; 3]) -> Result<UnitQuaternion<f64>, RobotError> {
    let a = Vector3::from(axis);
    let norm = a.norm();
    if !norm.is_finite() || norm < 1e-12 {
        return Err(RobotError::BadAxis {
            joint: joint.to_string(),
        });
    }
    let a = a / norm;
    let z = Vector3::z();
    Ok(match Rotation3::rotation_between(&z, &a) {
        Some(r) => UnitQuaternion::from_rotation_matrix(&r),
        // Opposite vectors: a half turn about x.
        None => UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    })
}

impl RobotModel {
    /// Read and build a model from a URDF file. Mesh paths are resolved relative to the file.
    pub fn from_urdf_file(path: &Path, spec: &ChainSpec) -> Result<Self, RobotError> {
        let urdf = urdf_rs::read_file(path).map_err(|e| RobotError::UrdfRead {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let mut model = Self::from_urdf(&urdf, dir, spec)?;
        model.source = Some(path.to_path_buf());
        Ok(model)
    }

    /// Build a model from URDF text (`name` is used in messages); relative mesh paths are
    /// resolved against `mesh_dir`.
    pub fn from_urdf_str(
        name: &Path,
        text: &str,
        mesh_dir: &Path,
        spec: &ChainSpec,
    ) -> Result<Self, RobotError> {
        let urdf = urdf_rs::read_from_string(text).map_err(|e| RobotError::UrdfRead {
            path: name.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_urdf(&urdf, mesh_dir, spec)
    }

    /// Build a model from a parsed URDF; relative mesh paths are resolved against `mesh_dir`.
    pub fn from_urdf(
        urdf: &urdf_rs::Robot,
        mesh_dir: &Path,
        spec: &ChainSpec,
    ) -> Result<Self, RobotError> {
        let link_index: HashMap<&str, usize> = urdf
            .links
            .iter()
            .enumerate()
            .map(|(i, l)| (l.name.as_str(), i))
            .collect();
        let lookup = |name: &str| {
            link_index
                .get(name)
                .copied()
                .ok_or_else(|| RobotError::UnknownLink {
                    name: name.to_string(),
                })
        };
        // Parent joint of each URDF link, and children joints of each link.
        let mut parent_joint: Vec<Option<usize>> = vec![None; urdf.links.len()];
        let mut children: Vec<Vec<usize>> = vec![Vec::new(); urdf.links.len()];
        for (j, joint) in urdf.joints.iter().enumerate() {
            let p = lookup(&joint.parent.link)?;
            let c = lookup(&joint.child.link)?;
            if parent_joint[c].is_some() {
                return Err(RobotError::MultipleParents {
                    name: joint.child.link.clone(),
                });
            }
            parent_joint[c] = Some(j);
            children[p].push(j);
        }
        let base = match &spec.base_link {
            Some(name) => lookup(name)?,
            None => {
                let roots: Vec<usize> = (0..urdf.links.len())
                    .filter(|&i| parent_joint[i].is_none())
                    .collect();
                match roots.len() {
                    0 => return Err(RobotError::NoRoot),
                    1 => roots[0],
                    _ => {
                        return Err(RobotError::SeveralRoots {
                            roots: roots
                                .iter()
                                .map(|&i| urdf.links[i].name.as_str())
                                .collect::<Vec<_>>()
                                .join(", "),
                        })
                    }
                }
            }
        };
        // Does the subtree below joint j contain a rotary joint (j included)?
        fn has_rotary(
            urdf: &urdf_rs::Robot,
            children: &[Vec<usize>],
            lookup: &dyn Fn(&str) -> usize,
            j: usize,
        ) -> bool {
            if is_rotary(&urdf.joints[j].joint_type) {
                return true;
            }
            let c = lookup(&urdf.joints[j].child.link);
            children[c]
                .iter()
                .any(|&k| has_rotary(urdf, children, lookup, k))
        }
        let lookup_unchecked = |name: &str| link_index[name];
        let base_name = urdf.links[base].name.clone();

        // Path of URDF joints from base to tip.
        let chain_path: Vec<usize> = match &spec.tip_link {
            Some(tip_name) => {
                let tip = lookup(tip_name)?;
                let mut path = Vec::new();
                let mut cur = tip;
                while cur != base {
                    let Some(j) = parent_joint[cur] else {
                        return Err(RobotError::TipNotBelowBase {
                            base: base_name,
                            tip: tip_name.clone(),
                        });
                    };
                    path.push(j);
                    cur = lookup_unchecked(&urdf.joints[j].parent.link);
                }
                path.reverse();
                path
            }
            None => {
                // Follow the unique rotary branch down; stop at the child of the last rotary
                // joint.
                let mut path = Vec::new();
                let mut cur = base;
                let mut last_rotary_len = 0;
                loop {
                    let branches: Vec<usize> = children[cur]
                        .iter()
                        .copied()
                        .filter(|&j| has_rotary(urdf, &children, &lookup_unchecked, j))
                        .collect();
                    match branches.len() {
                        0 => break,
                        1 => {
                            let j = branches[0];
                            path.push(j);
                            if is_rotary(&urdf.joints[j].joint_type) {
                                last_rotary_len = path.len();
                            }
                            cur = lookup_unchecked(&urdf.joints[j].child.link);
                        }
                        _ => {
                            return Err(RobotError::BranchingChain {
                                link: urdf.links[cur].name.clone(),
                                joints: branches
                                    .iter()
                                    .map(|&j| urdf.joints[j].name.as_str())
                                    .collect::<Vec<_>>()
                                    .join(", "),
                            })
                        }
                    }
                }
                path.truncate(last_rotary_len);
                path
            }
        };
        let tip_urdf = chain_path
            .last()
            .map(|&j| lookup_unchecked(&urdf.joints[j].child.link))
            .unwrap_or(base);
        let tip_name = urdf.links[tip_urdf].name.clone();
        for &j in &chain_path {
            let joint = &urdf.joints[j];
            if !(is_rotary(&joint.joint_type) || joint.joint_type == urdf_rs::JointType::Fixed) {
                return Err(RobotError::UnsupportedChainJoint {
                    joint: joint.name.clone(),
                    kind: kind_name(&joint.joint_type).to_string(),
                    base: base_name.clone(),
                    tip: tip_name.clone(),
                });
            }
        }
        let on_chain: Vec<bool> = {
            let mut v = vec![false; urdf.joints.len()];
            for &j in &chain_path {
                v[j] = true;
            }
            v
        };

        // Off-chain movable joints (mimics resolved to the joint they follow).
        let mut held: Vec<HeldJoint> = Vec::new();
        for name in spec.held_values.keys() {
            let ok = urdf.joints.iter().enumerate().any(|(j, joint)| {
                &joint.name == name && !on_chain[j] && joint.joint_type != urdf_rs::JointType::Fixed
            });
            if !ok {
                return Err(RobotError::UnknownHeldJoint {
                    joint: name.clone(),
                });
            }
        }

        // Breadth-first over the base subtree: parents before children.
        let mut links: Vec<Link> = Vec::new();
        let mut joints: Vec<ChainJoint> = Vec::new();
        let mut model_index: Vec<Option<usize>> = vec![None; urdf.links.len()];
        let mut queue = std::collections::VecDeque::new();
        queue.push_back(base);
        while let Some(u) = queue.pop_front() {
            let (parent, motion, parent_from_joint, joint_from_link, moved_by) = match parent_joint
                [u]
            {
                Some(j) if u != base => {
                    let joint = &urdf.joints[j];
                    let p = model_index[lookup_unchecked(&joint.parent.link)]
                        .expect("parents are visited first");
                    let origin = pose_to_isometry(&joint.origin);
                    let parent_moved_by = links[p].moved_by;
                    if on_chain[j] && is_rotary(&joint.joint_type) {
                        let fold = fold_axis(&joint.name, joint.axis.xyz.0)?;
                        let continuous = joint.joint_type == urdf_rs::JointType::Continuous;
                        let limits = joint_limits(joint)?;
                        let index = joints.len();
                        joints.push(ChainJoint {
                            name: joint.name.clone(),
                            limits,
                            continuous,
                            child_link: links.len(),
                        });
                        (
                            Some(p),
                            LinkMotion::Chain { index },
                            origin * Isometry3::from_parts(Translation3::identity(), fold),
                            fold.inverse(),
                            index + 1,
                        )
                    } else {
                        let motion = match joint.joint_type {
                            urdf_rs::JointType::Fixed => LinkMotion::Fixed,
                            urdf_rs::JointType::Revolute
                            | urdf_rs::JointType::Continuous
                            | urdf_rs::JointType::Prismatic => {
                                let axis = Vector3::from(joint.axis.xyz.0);
                                let n = axis.norm();
                                if !n.is_finite() || n < 1e-12 {
                                    return Err(RobotError::BadAxis {
                                        joint: joint.name.clone(),
                                    });
                                }
                                let (index, multiplier, offset) =
                                    held_driver(urdf, j, spec, &on_chain, &mut held)?;
                                LinkMotion::Held {
                                    index,
                                    axis: axis / n,
                                    prismatic: joint.joint_type == urdf_rs::JointType::Prismatic,
                                    multiplier,
                                    offset,
                                }
                            }
                            _ => {
                                return Err(RobotError::UnsupportedJoint {
                                    joint: joint.name.clone(),
                                    kind: kind_name(&joint.joint_type).to_string(),
                                })
                            }
                        };
                        (
                            Some(p),
                            motion,
                            origin,
                            UnitQuaternion::identity(),
                            parent_moved_by,
                        )
                    }
                }
                _ => (
                    None,
                    LinkMotion::Root,
                    Isometry3::identity(),
                    UnitQuaternion::identity(),
                    0,
                ),
            };
            let visuals = urdf.links[u]
                .visual
                .iter()
                .map(|v| visual_spec(&urdf.links[u].name, v, mesh_dir))
                .collect::<Result<Vec<_>, _>>()?;
            model_index[u] = Some(links.len());
            links.push(Link {
                name: urdf.links[u].name.clone(),
                parent,
                motion,
                parent_from_joint,
                joint_from_link,
                moved_by,
                visuals,
            });
            // Chain children first keeps chain joints in chain order; BFS keeps parents first.
            let mut kids = children[u].clone();
            kids.sort_by_key(|&j| !on_chain[j]);
            for j in kids {
                queue.push_back(lookup_unchecked(&urdf.joints[j].child.link));
            }
        }
        // Chain joints must be numbered base→tip; BFS with chain-first order guarantees that a
        // chain joint is visited after its chain parent, so indices increase along the chain.
        if joints.is_empty() {
            return Err(RobotError::NoJoints {
                base: base_name,
                tip: tip_name,
            });
        }
        let tip_link = model_index[tip_urdf].expect("tip is below base");
        Ok(Self {
            name: urdf.name.clone(),
            source: None,
            links,
            joints,
            tip_link,
            held,
        })
    }

    /// The robot's name from the URDF.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The URDF file the model was read from, if any.
    pub fn source(&self) -> Option<&Path> {
        self.source.as_deref()
    }

    /// Number of chain joints (degrees of freedom).
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// The chain joints, base to tip.
    pub fn joints(&self) -> &[ChainJoint] {
        &self.joints
    }

    /// All links below (and including) the base, parents before children.
    pub fn links(&self) -> &[Link] {
        &self.links
    }

    /// Index of the base link (always 0).
    pub fn base_link(&self) -> usize {
        0
    }

    /// Index of the tip link.
    pub fn tip_link(&self) -> usize {
        self.tip_link
    }

    /// Off-chain movable joints that no other joint mimics (each with its followers), in
    /// the order of [`KinematicsData::held`](crate::KinematicsData::held).
    pub fn held_joints(&self) -> &[HeldJoint] {
        &self.held
    }

    /// Index of the held joint called `name` (or one of its followers; a prefix such as
    /// `panda/` is accepted as for [`Self::joint_index`]).
    pub fn held_index(&self, name: &str) -> Option<usize> {
        let short = name.rsplit('/').next().unwrap_or(name);
        self.held
            .iter()
            .position(|h| h.followers.iter().any(|f| f == name || f == short))
    }

    /// Every held joint's default value.
    pub fn held_defaults(&self) -> Vec<f64> {
        self.held.iter().map(|h| h.default).collect()
    }

    /// Index of the link called `name`.
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }

    /// Index of the chain joint called `name`. A prefix such as `panda/` (DREAM's real
    /// frames) is accepted: `panda/panda_joint1` matches `panda_joint1`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name).or_else(|| {
            let short = name.rsplit('/').next()?;
            self.joints.iter().position(|j| j.name == short)
        })
    }

    /// The chain joints' names joined for messages.
    pub fn joint_names(&self) -> Vec<&str> {
        self.joints.iter().map(|j| j.name.as_str()).collect()
    }

    /// Is `link` on the path from the base to the tip?
    pub fn is_on_chain(&self, link: usize) -> bool {
        let mut cur = Some(self.tip_link);
        while let Some(c) = cur {
            if c == link {
                return true;
            }
            cur = self.links[c].parent;
        }
        false
    }

    /// Check a joint vector's length and values.
    pub fn check_joints(&self, q: &[f64]) -> Result<(), RobotError> {
        if q.len() != self.joints.len() {
            return Err(RobotError::JointCount {
                expected: self.joints.len(),
                got: q.len(),
            });
        }
        for (value, joint) in q.iter().zip(&self.joints) {
            if !value.is_finite() {
                return Err(RobotError::NonFiniteJoint {
                    joint: joint.name.clone(),
                    value: *value,
                });
            }
        }
        Ok(())
    }

    /// The midpoint of every joint's range (0 for continuous joints).
    pub fn mid_configuration(&self) -> Vec<f64> {
        self.joints.iter().map(|j| j.limits.midpoint()).collect()
    }
}

/// The held joint that drives off-chain URDF joint `j`, registering it in `held` when first
/// seen: `(index, multiplier, offset)` of `value_j = multiplier · held[index] + offset`. A
/// mimic follows its target unless the spec gives it a value of its own.
fn held_driver(
    urdf: &urdf_rs::Robot,
    j: usize,
    spec: &ChainSpec,
    on_chain: &[bool],
    held: &mut Vec<HeldJoint>,
) -> Result<(usize, f64, f64), RobotError> {
    let joint = &urdf.joints[j];
    let (driver, multiplier, offset) = match &joint.mimic {
        Some(mimic) if !spec.held_values.contains_key(&joint.name) => {
            let target = urdf
                .joints
                .iter()
                .position(|k| k.name == mimic.joint)
                .ok_or_else(|| RobotError::BadMimic {
                    joint: joint.name.clone(),
                    target: mimic.joint.clone(),
                    why: "does not exist".into(),
                })?;
            if on_chain[target] {
                return Err(RobotError::BadMimic {
                    joint: joint.name.clone(),
                    target: mimic.joint.clone(),
                    why: "is on the chain (a mimic of a chain joint is not representable)".into(),
                });
            }
            if urdf.joints[target].mimic.is_some() {
                return Err(RobotError::BadMimic {
                    joint: joint.name.clone(),
                    target: mimic.joint.clone(),
                    why: "mimics another joint itself".into(),
                });
            }
            (
                target,
                mimic.multiplier.unwrap_or(1.0),
                mimic.offset.unwrap_or(0.0),
            )
        }
        _ => (j, 1.0, 0.0),
    };
    let name = &urdf.joints[driver].name;
    let index = match held.iter().position(|h| &h.name == name) {
        Some(i) => i,
        None => {
            let d = &urdf.joints[driver];
            let limits = joint_limits(d)?;
            let default = match spec.held_values.get(name) {
                Some(&v) if v.is_finite() => v,
                Some(&v) => {
                    return Err(RobotError::BadHeldValue {
                        joint: name.clone(),
                        value: v,
                    })
                }
                None => limits.midpoint(),
            };
            held.push(HeldJoint {
                name: name.clone(),
                prismatic: d.joint_type == urdf_rs::JointType::Prismatic,
                limits,
                default,
                followers: vec![name.clone()],
            });
            held.len() - 1
        }
    };
    if driver != j {
        held[index].followers.push(joint.name.clone());
    }
    Ok((index, multiplier, offset))
}

/// A joint's limits: infinite for a continuous joint, else the URDF's, which must be finite
/// numbers with `lower <= upper` (NaN would pass a plain `lower > upper` check and make
/// `clamp` panic later).
fn joint_limits(joint: &urdf_rs::Joint) -> Result<JointLimits, RobotError> {
    if joint.joint_type == urdf_rs::JointType::Continuous {
        return Ok(JointLimits {
            lower_rad: f64::NEG_INFINITY,
            upper_rad: f64::INFINITY,
        });
    }
    let (lo, hi) = (joint.limit.lower, joint.limit.upper);
    if !lo.is_finite() || !hi.is_finite() || lo > hi {
        return Err(RobotError::BadLimits {
            joint: joint.name.clone(),
            lower: lo,
            upper: hi,
        });
    }
    Ok(JointLimits {
        lower_rad: lo,
        upper_rad: hi,
    })
}

fn visual_spec(
    link: &str,
    visual: &urdf_rs::Visual,
    mesh_dir: &Path,
) -> Result<VisualSpec, RobotError> {
    let link_from_visual = pose_to_isometry(&visual.origin);
    Ok(match &visual.geometry {
        urdf_rs::Geometry::Mesh { filename, scale } => {
            let rel = filename.strip_prefix("file://").unwrap_or(filename);
            if rel.starts_with("package://") {
                return Err(RobotError::Mesh {
                    link: link.to_string(),
                    path: PathBuf::from(rel),
                    message: "package:// paths need a ROS package path; use a path relative to \
                              the URDF"
                        .into(),
                });
            }
            let path = mesh_dir.join(rel);
            let scale = scale
                .as_ref()
                .map(|s| Vector3::from(s.0))
                .unwrap_or_else(|| Vector3::new(1.0, 1.0, 1.0));
            VisualSpec::Mesh {
                path,
                scale,
                link_from_visual,
            }
        }
        urdf_rs::Geometry::Box { size } => VisualSpec::Box {
            size: Vector3::from(size.0),
            link_from_visual,
        },
        urdf_rs::Geometry::Cylinder { radius, length } => VisualSpec::Cylinder {
            radius: *radius,
            length: *length,
            link_from_visual,
        },
        urdf_rs::Geometry::Sphere { radius } => VisualSpec::Sphere {
            radius: *radius,
            link_from_visual,
        },
        urdf_rs::Geometry::Capsule { .. } => {
            return Err(RobotError::UnsupportedGeometry {
                link: link.to_string(),
                kind: "capsule".into(),
            })
        }
    })
}
