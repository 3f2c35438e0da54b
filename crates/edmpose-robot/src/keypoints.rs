//! The keypoint map: which link origin each named 2D keypoint is, plus the chain's ends.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::{ChainSpec, RobotError, RobotModel};

/// One named keypoint: the origin of a link.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct KeypointSpec {
    /// The keypoint's name in datasets (e.g. DREAM's `panda_link0`).
    pub name: String,
    /// The URDF link whose origin the keypoint is.
    pub link: String,
}

/// A robot's keypoint map, read from a JSON data file beside its URDF
/// (`<urdf stem>.keypoints.json`):
///
/// ```json
/// { "base_link": "panda_link0", "tip_link": "panda_hand",
///   "keypoints": [ { "name": "panda_link0", "link": "panda_link0" } ] }
/// ```
///
/// The order of `keypoints` is the order of the regressor's input.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct KeypointMap {
    #[serde(default)]
    pub base_link: Option<String>,
    #[serde(default)]
    pub tip_link: Option<String>,
    pub keypoints: Vec<KeypointSpec>,
    #[serde(skip)]
    pub source: Option<PathBuf>,
}

impl KeypointMap {
    /// The conventional map file of a URDF: `dir/<stem>.keypoints.json`.
    pub fn default_path_for(urdf: &Path) -> PathBuf {
        let stem = urdf.file_stem().and_then(|s| s.to_str()).unwrap_or("robot");
        urdf.with_file_name(format!("{stem}.keypoints.json"))
    }

    /// Read a keypoint map file.
    pub fn read_file(path: &Path) -> Result<Self, RobotError> {
        let err = |message: String| RobotError::KeypointMap {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let mut map: KeypointMap = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        map.source = Some(path.to_path_buf());
        if map.keypoints.is_empty() {
            return Err(err("`keypoints` is empty".into()));
        }
        for (i, k) in map.keypoints.iter().enumerate() {
            if map.keypoints[..i].iter().any(|o| o.name == k.name) {
                return Err(err(format!("keypoint `{}` is listed twice", k.name)));
            }
        }
        Ok(map)
    }

    /// The chain this map asks for (its base and tip links).
    pub fn chain_spec(&self) -> ChainSpec {
        ChainSpec {
            base_link: self.base_link.clone(),
            tip_link: self.tip_link.clone(),
            ..Default::default()
        }
    }

    /// Resolve every keypoint's link to a link index of `model`.
    pub fn link_indices(&self, model: &RobotModel) -> Result<Vec<usize>, RobotError> {
        self.keypoints
            .iter()
            .map(|k| {
                model
                    .link_index(&k.link)
                    .ok_or_else(|| RobotError::KeypointMap {
                        path: self.source.clone().unwrap_or_default(),
                        message: format!(
                            "keypoint `{}` names link `{}`, which is not below the base of `{}`",
                            k.name,
                            k.link,
                            model.name()
                        ),
                    })
            })
            .collect()
    }

    /// Names of the keypoints, in order.
    pub fn names(&self) -> Vec<&str> {
        self.keypoints.iter().map(|k| k.name.as_str()).collect()
    }
}
