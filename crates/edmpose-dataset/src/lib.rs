//! # edmpose-dataset: DREAM-format files
//!
//! This crate owns reading what users bring: DREAM frame JSON (`NNNNNN.json`: keypoints with
//! camera-frame `location` and pixel `projected_location`, `sim_state.joints`, and this
//! project's optional `camera_from_base`), the per-folder `_camera_settings.json`, a camera
//! pose file (a 4×4 `camera_from_base`), and the listing of a dataset folder. Plain serde
//! structs behind `read_file` functions, and one error type that names the file and the
//! field. It knows nothing of robots or geometry.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use serde::Deserialize;

/// A problem with an input file, naming the file and the field.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    #[error("cannot read {path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: malformed JSON: {message}")]
    Json { path: PathBuf, message: String },
    #[error("{path}: missing field `{field}`")]
    Missing { path: PathBuf, field: String },
    #[error("{path}: field `{field}`: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{path}: no frames (NNNNNN.json files) in this folder")]
    EmptyDataset { path: PathBuf },
}

impl DatasetError {
    fn invalid(path: &Path, field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }
    fn missing(path: &Path, field: impl Into<String>) -> Self {
        Self::Missing {
            path: path.to_path_buf(),
            field: field.into(),
        }
    }
}

/// One annotated keypoint of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameKeypoint {
    pub name: String,
    /// Camera-frame position, metres (converted from centimetres where the file uses them).
    pub location_m: Option<[f64; 3]>,
    /// Pixel position `(u, v)`; `None` when absent or null (an undetected keypoint).
    pub pixel: Option<[f64; 2]>,
}

/// One DREAM frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub path: PathBuf,
    pub keypoints: Vec<FrameKeypoint>,
    /// `sim_state.joints` as given (names may carry a prefix such as `panda/`).
    pub joints: Vec<(String, f64)>,
    /// Ground-truth `camera_from_base` (this project's key), metres.
    pub camera_from_base: Option<Matrix4<f64>>,
}

impl Frame {
    /// The image beside the frame: `NNNNNN.rgb.png` or `NNNNNN.rgb.jpg`, if present.
    pub fn rgb_path(&self) -> Option<PathBuf> {
        ["rgb.png", "rgb.jpg"]
            .iter()
            .map(|ext| self.sibling(ext))
            .find(|p| p.exists())
    }

    /// The mask beside the frame (`NNNNNN.mask.png`), whether or not it exists.
    pub fn mask_path(&self) -> PathBuf {
        self.sibling("mask.png")
    }

    /// The folder's `_camera_settings.json`.
    pub fn camera_settings_path(&self) -> PathBuf {
        self.path.with_file_name("_camera_settings.json")
    }

    fn sibling(&self, ext: &str) -> PathBuf {
        let stem = self
            .path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("frame");
        self.path.with_file_name(format!("{stem}.{ext}"))
    }

    /// The keypoint called `name`.
    pub fn keypoint(&self, name: &str) -> Option<&FrameKeypoint> {
        self.keypoints.iter().find(|k| k.name == name)
    }

    /// The position of joint `name`, matching an unprefixed name against prefixed ones
    /// (`panda/panda_joint1`) and the other way round.
    pub fn joint(&self, name: &str) -> Option<f64> {
        let short = |s: &str| s.rsplit('/').next().unwrap_or(s).to_string();
        let want = short(name);
        self.joints
            .iter()
            .find(|(n, _)| n == name || short(n) == want)
            .map(|(_, v)| *v)
    }
}

#[derive(Deserialize)]
struct RawFrame {
    objects: Option<Vec<RawObject>>,
    sim_state: Option<RawSimState>,
}

#[derive(Deserialize)]
struct RawObject {
    keypoints: Option<Vec<RawKeypoint>>,
    camera_from_base: Option<serde_json::Value>,
}

#[derive(Deserialize)]
struct RawKeypoint {
    name: Option<String>,
    location: Option<serde_json::Value>,
    projected_location: Option<serde_json::Value>,
}

#[derive(Deserialize)]
struct RawSimState {
    joints: Option<Vec<RawJoint>>,
}

#[derive(Deserialize)]
struct RawJoint {
    name: Option<String>,
    position: Option<serde_json::Value>,
}

fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|e| DatasetError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn parse_json<T: for<'de> Deserialize<'de>>(path: &Path, text: &str) -> Result<T, DatasetError> {
    serde_json::from_str(text).map_err(|e| DatasetError::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// A fixed-length array of finite numbers, or `None` for JSON null / an array of nulls
/// (undetected keypoints).
fn number_array<const N: usize>(
    path: &Path,
    field: &str,
    value: &serde_json::Value,
) -> Result<Option<[f64; N]>, DatasetError> {
    if value.is_null() {
        return Ok(None);
    }
    let arr = value
        .as_array()
        .ok_or_else(|| DatasetError::invalid(path, field, format!("expected {N} numbers")))?;
    if arr.len() != N {
        return Err(DatasetError::invalid(
            path,
            field,
            format!("expected {N} numbers, got {}", arr.len()),
        ));
    }
    if arr.iter().all(|v| v.is_null()) {
        return Ok(None);
    }
    let mut out = [0.0; N];
    for (o, v) in out.iter_mut().zip(arr) {
        *o = v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
            DatasetError::invalid(path, field, format!("`{v}` is not a finite number"))
        })?;
    }
    Ok(Some(out))
}

fn matrix4(
    path: &Path,
    field: &str,
    value: &serde_json::Value,
) -> Result<Matrix4<f64>, DatasetError> {
    let rows = value
        .as_array()
        .filter(|r| r.len() == 4)
        .ok_or_else(|| DatasetError::invalid(path, field, "expected 4 rows of 4 numbers"))?;
    let mut m = Matrix4::zeros();
    for (i, row) in rows.iter().enumerate() {
        let r = number_array::<4>(path, &format!("{field}[{i}]"), row)?
            .ok_or_else(|| DatasetError::invalid(path, format!("{field}[{i}]"), "is null"))?;
        for j in 0..4 {
            m[(i, j)] = r[j];
        }
    }
    match rigid_problem(&m) {
        Some(problem) => Err(DatasetError::invalid(path, field, problem)),
        None => Ok(m),
    }
}

/// What keeps a 4×4 from being a rigid transform (a pose such as `camera_from_base`), if
/// anything: a non-finite entry, a last row other than `0 0 0 1`, or a rotation part that
/// is not orthonormal with determinant +1 (to 1e-4). Shared by the pose files' parser and
/// the callers that take a pose as numbers (the Python package).
pub fn rigid_problem(m: &Matrix4<f64>) -> Option<&'static str> {
    if m.iter().any(|v| !v.is_finite()) {
        return Some("has a non-finite entry");
    }
    let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if bottom != [0.0, 0.0, 0.0, 1.0] {
        return Some("is not a rigid transform: its last row must be [0, 0, 0, 1]");
    }
    let r = m.fixed_view::<3, 3>(0, 0);
    let orth = (r.transpose() * r - nalgebra::Matrix3::identity()).norm();
    if orth > 1e-4 || r.determinant() < 0.0 {
        return Some("is not a rigid transform: its rotation part is not a rotation matrix");
    }
    None
}

/// Read a DREAM frame JSON.
///
/// # Behavior
/// Keypoints with a null or missing `projected_location` are kept with `pixel: None`.
/// `location`s are converted to metres: DREAM's synthetic sets use centimetres, detected when
/// the median keypoint distance from the camera exceeds 20 (no robot is 20 m away).
pub fn read_frame(path: &Path) -> Result<Frame, DatasetError> {
    let text = read_text(path)?;
    parse_frame(path, &text)
}

/// Parse frame JSON text (`path` only names it in errors).
pub fn parse_frame(path: &Path, text: &str) -> Result<Frame, DatasetError> {
    let raw: RawFrame = parse_json(path, text)?;
    let objects = raw
        .objects
        .ok_or_else(|| DatasetError::missing(path, "objects"))?;
    let object = objects
        .into_iter()
        .next()
        .ok_or_else(|| DatasetError::invalid(path, "objects", "is empty"))?;
    let raw_kps = object
        .keypoints
        .ok_or_else(|| DatasetError::missing(path, "objects[0].keypoints"))?;
    let mut keypoints: Vec<FrameKeypoint> = Vec::with_capacity(raw_kps.len());
    for (i, k) in raw_kps.into_iter().enumerate() {
        let field = format!("objects[0].keypoints[{i}]");
        let name = k
            .name
            .ok_or_else(|| DatasetError::missing(path, format!("{field}.name")))?;
        if keypoints.iter().any(|o| o.name == name) {
            return Err(DatasetError::invalid(
                path,
                format!("{field}.name"),
                format!("duplicate keypoint `{name}`"),
            ));
        }
        let location_m = match &k.location {
            Some(v) => number_array::<3>(path, &format!("{field}.location"), v)?,
            None => None,
        };
        let pixel = match &k.projected_location {
            Some(v) => number_array::<2>(path, &format!("{field}.projected_location"), v)?,
            None => None,
        };
        keypoints.push(FrameKeypoint {
            name,
            location_m,
            pixel,
        });
    }
    // Centimetre detection on the median camera distance.
    let mut dists: Vec<f64> = keypoints
        .iter()
        .filter_map(|k| k.location_m)
        .map(|l| (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt())
        .collect();
    if !dists.is_empty() {
        dists.sort_by(f64::total_cmp);
        if dists[dists.len() / 2] > 20.0 {
            for k in &mut keypoints {
                if let Some(l) = &mut k.location_m {
                    for v in l.iter_mut() {
                        *v *= 0.01;
                    }
                }
            }
        }
    }
    let sim = raw
        .sim_state
        .ok_or_else(|| DatasetError::missing(path, "sim_state"))?;
    let raw_joints = sim
        .joints
        .ok_or_else(|| DatasetError::missing(path, "sim_state.joints"))?;
    let mut joints = Vec::with_capacity(raw_joints.len());
    for (i, j) in raw_joints.into_iter().enumerate() {
        let field = format!("sim_state.joints[{i}]");
        let name = j
            .name
            .ok_or_else(|| DatasetError::missing(path, format!("{field}.name")))?;
        let position = j
            .position
            .ok_or_else(|| DatasetError::missing(path, format!("{field}.position")))?
            .as_f64()
            .filter(|v| v.is_finite())
            .ok_or_else(|| {
                DatasetError::invalid(path, format!("{field}.position"), "not a finite number")
            })?;
        joints.push((name, position));
    }
    let camera_from_base = match &object.camera_from_base {
        Some(v) => Some(matrix4(path, "objects[0].camera_from_base", v)?),
        None => None,
    };
    Ok(Frame {
        path: path.to_path_buf(),
        keypoints,
        joints,
        camera_from_base,
    })
}

/// Pinhole intrinsics and image size from `_camera_settings.json`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSettings {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

#[derive(Deserialize)]
struct RawCameraFile {
    camera_settings: Option<Vec<RawCamera>>,
}

#[derive(Deserialize)]
struct RawCamera {
    intrinsic_settings: Option<serde_json::Value>,
    captured_image_size: Option<serde_json::Value>,
}

/// Read a DREAM `_camera_settings.json`.
pub fn read_camera_settings(path: &Path) -> Result<CameraSettings, DatasetError> {
    let text = read_text(path)?;
    parse_camera_settings(path, &text)
}

/// Parse camera-settings JSON text (`path` only names it in errors).
pub fn parse_camera_settings(path: &Path, text: &str) -> Result<CameraSettings, DatasetError> {
    let raw: RawCameraFile = parse_json(path, text)?;
    let cam = raw
        .camera_settings
        .ok_or_else(|| DatasetError::missing(path, "camera_settings"))?
        .into_iter()
        .next()
        .ok_or_else(|| DatasetError::invalid(path, "camera_settings", "is empty"))?;
    let intr = cam
        .intrinsic_settings
        .ok_or_else(|| DatasetError::missing(path, "camera_settings[0].intrinsic_settings"))?;
    let num = |key: &str| -> Result<f64, DatasetError> {
        let field = format!("camera_settings[0].intrinsic_settings.{key}");
        intr.get(key)
            .ok_or_else(|| DatasetError::missing(path, &field))?
            .as_f64()
            .filter(|v| v.is_finite())
            .ok_or_else(|| DatasetError::invalid(path, &field, "not a finite number"))
    };
    let (fx, fy, cx, cy) = (num("fx")?, num("fy")?, num("cx")?, num("cy")?);
    if fx <= 0.0 || fy <= 0.0 {
        return Err(DatasetError::invalid(
            path,
            "camera_settings[0].intrinsic_settings",
            format!("focal lengths must be positive (fx {fx}, fy {fy})"),
        ));
    }
    let size = cam
        .captured_image_size
        .or_else(|| intr.get("resolution").cloned())
        .ok_or_else(|| DatasetError::missing(path, "camera_settings[0].captured_image_size"))?;
    let dim = |key: &str| -> Result<u32, DatasetError> {
        let field = format!("camera_settings[0].captured_image_size.{key}");
        size.get(key)
            .ok_or_else(|| DatasetError::missing(path, &field))?
            .as_f64()
            .filter(|v| v.is_finite() && *v >= 1.0 && *v <= 65536.0 && v.fract() == 0.0)
            .map(|v| v as u32)
            .ok_or_else(|| DatasetError::invalid(path, &field, "not a positive whole number"))
    };
    Ok(CameraSettings {
        fx,
        fy,
        cx,
        cy,
        width: dim("width")?,
        height: dim("height")?,
    })
}

/// Read a camera pose file: a JSON 4×4 row-major `camera_from_base` (metres), either bare
/// (`[[…],[…],[…],[…]]`) or as `{"camera_from_base": [[…], …]}`.
pub fn read_camera_pose(path: &Path) -> Result<Matrix4<f64>, DatasetError> {
    let text = read_text(path)?;
    let value: serde_json::Value = parse_json(path, &text)?;
    match value.get("camera_from_base") {
        Some(m) => matrix4(path, "camera_from_base", m),
        None if value.is_array() => matrix4(path, "(top level)", &value),
        None => Err(DatasetError::missing(path, "camera_from_base")),
    }
}

/// The frame files of a DREAM folder (`*.json` except those starting with `_`), sorted.
pub fn list_frames(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let entries = std::fs::read_dir(dir).map_err(|e| DatasetError::Io {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    let mut frames: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            name.ends_with(".json") && !name.starts_with('_') && name.split('.').count() == 2
        })
        .collect();
    frames.sort();
    if frames.is_empty() {
        return Err(DatasetError::EmptyDataset {
            path: dir.to_path_buf(),
        });
    }
    Ok(frames)
}
