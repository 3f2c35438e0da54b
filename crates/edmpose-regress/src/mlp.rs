//! The MLP for inference: f32 weights with batch norm folded in, activations in a scratch.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::FeatureKind;

/// Width of the hidden layers (METHOD.md §5).
pub const HIDDEN: usize = 512;
/// Batch-norm epsilon used in training (candle-nn's default).
pub const BN_EPS: f32 = 1e-5;

/// What a weights file is for: read from and written to its safetensors metadata
/// (key `edmpose`, JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub features: FeatureKind,
    /// Robot name (URDF `<robot name>`).
    pub robot: String,
    /// Keypoint names in input order.
    pub keypoints: Vec<String>,
    /// Chain joint names of the robot the model was trained for.
    pub joints: Vec<String>,
    /// Points in the distance-geometric set (the output is `n(n−1)/2` distances).
    pub num_points: usize,
    pub hidden: usize,
}

impl ModelInfo {
    pub fn input_len(&self) -> usize {
        self.features.len(self.keypoints.len())
    }
    pub fn output_len(&self) -> usize {
        self.num_points * (self.num_points - 1) / 2
    }
}

/// Why a weights file could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MlpError {
    #[error("weights {path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("weights {path}: tensor `{name}`: {message}")]
    Tensor {
        path: PathBuf,
        name: String,
        message: String,
    },
    #[error("weights {path} were trained for {what}, but {actual}")]
    Mismatch {
        path: PathBuf,
        what: String,
        actual: String,
    },
}

#[derive(Debug, Clone)]
struct Dense {
    /// Row-major `out × in`.
    w: Vec<f32>,
    b: Vec<f32>,
    inputs: usize,
    relu: bool,
}

impl Dense {
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        for (o, (row, b)) in y
            .iter_mut()
            .zip(self.w.chunks_exact(self.inputs).zip(&self.b))
        {
            // Eight partial sums keep the loop vectorisable without fast-math.
            let mut acc = [0.0f32; 8];
            let (rc, rr) = row.split_at(row.len() / 8 * 8);
            let (xc, xr) = x.split_at(rc.len());
            for (wc, xc) in rc.chunks_exact(8).zip(xc.chunks_exact(8)) {
                for k in 0..8 {
                    acc[k] += wc[k] * xc[k];
                }
            }
            let mut s = b + acc.iter().sum::<f32>();
            for (w, x) in rr.iter().zip(xr) {
                s += w * x;
            }
            *o = if self.relu { s.max(0.0) } else { s };
        }
    }
}

/// The trained regressor: features → packed squared EDM (metres²).
#[derive(Debug, Clone)]
pub struct Mlp {
    info: ModelInfo,
    layers: Vec<Dense>,
}

/// Activation buffers for [`Mlp::forward`], sized once.
#[derive(Debug, Clone)]
pub struct MlpScratch {
    h1: Vec<f32>,
    h2: Vec<f32>,
}

impl MlpScratch {
    pub fn new(mlp: &Mlp) -> Self {
        Self {
            h1: vec![0.0; mlp.info.hidden],
            h2: vec![0.0; mlp.info.hidden],
        }
    }
}

/// Names and shapes of the raw (unfolded) parameters, as the trainer writes them.
pub fn parameter_shapes(info: &ModelInfo) -> Vec<(String, Vec<usize>)> {
    let (i, h, o) = (info.input_len(), info.hidden, info.output_len());
    let mut v = vec![
        ("l1.weight".into(), vec![h, i]),
        ("l1.bias".into(), vec![h]),
        ("l2.weight".into(), vec![h, h]),
        ("l2.bias".into(), vec![h]),
        ("l3.weight".into(), vec![o, h]),
        ("l3.bias".into(), vec![o]),
    ];
    for bn in ["bn1", "bn2"] {
        for p in ["weight", "bias", "running_mean", "running_var"] {
            v.push((format!("{bn}.{p}"), vec![h]));
        }
    }
    v
}

impl Mlp {
    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// Build from raw parameters (name → values), folding batch norm into the dense layers.
    pub fn from_parameters(
        info: ModelInfo,
        params: &HashMap<String, Vec<f32>>,
        path: &Path,
    ) -> Result<Self, MlpError> {
        let get = |name: &str, len: usize| -> Result<&Vec<f32>, MlpError> {
            let v = params.get(name).ok_or_else(|| MlpError::Tensor {
                path: path.to_path_buf(),
                name: name.into(),
                message: "missing".into(),
            })?;
            if v.len() != len {
                return Err(MlpError::Tensor {
                    path: path.to_path_buf(),
                    name: name.into(),
                    message: format!("has {} values, expected {len}", v.len()),
                });
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(MlpError::Tensor {
                    path: path.to_path_buf(),
                    name: name.into(),
                    message: "contains non-finite values".into(),
                });
            }
            Ok(v)
        };
        let (i, h, o) = (info.input_len(), info.hidden, info.output_len());
        let mut layers = Vec::with_capacity(3);
        for (l, bn, inputs) in [("l1", "bn1", i), ("l2", "bn2", h)] {
            let w = get(&format!("{l}.weight"), h * inputs)?;
            let b = get(&format!("{l}.bias"), h)?;
            let gamma = get(&format!("{bn}.weight"), h)?;
            let beta = get(&format!("{bn}.bias"), h)?;
            let mean = get(&format!("{bn}.running_mean"), h)?;
            let var = get(&format!("{bn}.running_var"), h)?;
            let mut wf = w.clone();
            let mut bf = vec![0.0; h];
            for r in 0..h {
                let s = gamma[r] / (var[r] + BN_EPS).sqrt();
                for c in 0..inputs {
                    wf[r * inputs + c] *= s;
                }
                bf[r] = (b[r] - mean[r]) * s + beta[r];
            }
            layers.push(Dense {
                w: wf,
                b: bf,
                inputs,
                relu: true,
            });
        }
        layers.push(Dense {
            w: get("l3.weight", o * h)?.clone(),
            b: get("l3.bias", o)?.clone(),
            inputs: h,
            relu: true,
        });
        Ok(Self { info, layers })
    }

    /// Load a safetensors file written by the trainer.
    pub fn load(path: &Path) -> Result<Self, MlpError> {
        let file_err = |message: String| MlpError::File {
            path: path.to_path_buf(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| file_err(e.to_string()))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| file_err(format!("not a safetensors file ({e})")))?;
        let info_json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("edmpose"))
            .ok_or_else(|| file_err("no `edmpose` metadata: not an edmpose model".into()))?;
        let info: ModelInfo = serde_json::from_str(info_json)
            .map_err(|e| file_err(format!("bad `edmpose` metadata: {e}")))?;
        if info.keypoints.len() < 2 || info.num_points < 2 || info.hidden == 0 {
            return Err(file_err("metadata sizes are invalid".into()));
        }
        let st =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| file_err(e.to_string()))?;
        let mut params = HashMap::new();
        for (name, _) in parameter_shapes(&info) {
            let t = st.tensor(&name).map_err(|e| MlpError::Tensor {
                path: path.to_path_buf(),
                name: name.clone(),
                message: e.to_string(),
            })?;
            if t.dtype() != safetensors::Dtype::F32 {
                return Err(MlpError::Tensor {
                    path: path.to_path_buf(),
                    name,
                    message: format!("dtype {:?}, expected F32", t.dtype()),
                });
            }
            let v: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            params.insert(name, v);
        }
        Self::from_parameters(info, &params, path)
    }

    /// Write raw parameters and metadata to a safetensors file.
    pub fn save_parameters(
        path: &Path,
        info: &ModelInfo,
        params: &HashMap<String, Vec<f32>>,
    ) -> Result<(), MlpError> {
        let file_err = |message: String| MlpError::File {
            path: path.to_path_buf(),
            message,
        };
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = parameter_shapes(info)
            .into_iter()
            .map(|(name, shape)| {
                let v = params
                    .get(&name)
                    .ok_or_else(|| file_err(format!("parameter `{name}` missing")))?;
                Ok((
                    name,
                    shape,
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                ))
            })
            .collect::<Result<_, MlpError>>()?;
        let views = bytes
            .iter()
            .map(|(n, s, b)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| file_err(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = HashMap::from([(
            "edmpose".to_string(),
            serde_json::to_string(info).map_err(|e| file_err(e.to_string()))?,
        )]);
        safetensors::serialize_to_file(views, &Some(meta), path)
            .map_err(|e| file_err(e.to_string()))
    }

    /// Features → packed squared EDM. No allocation.
    pub fn forward(&self, features: &[f32], scratch: &mut MlpScratch, out: &mut [f32]) {
        assert_eq!(features.len(), self.info.input_len(), "feature length");
        assert_eq!(out.len(), self.info.output_len(), "output length");
        self.layers[0].forward(features, &mut scratch.h1);
        self.layers[1].forward(&scratch.h1, &mut scratch.h2);
        self.layers[2].forward(&scratch.h2, out);
    }
}
