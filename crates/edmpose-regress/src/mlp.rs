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
        // Four rows at a time: four independent accumulator chains hide the add latency
        // (one row's chain was the bound), while each row's sum is formed in the same order
        // as one row alone: eight lane-wise partial sums (a multiply, then an add; no fused
        // multiply-add), so the outputs are the same bits on every machine.
        let n = self.inputs;
        let m = n / 8 * 8;
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            for (w8, o8) in self.w.chunks_exact(8 * n).zip(y.chunks_exact_mut(8)) {
                // SAFETY: AVX is available (checked above).
                let acc = unsafe { partial_sums8_avx(w8, n, &x[..m]) };
                for k in 0..8 {
                    let row = &w8[k * n..(k + 1) * n];
                    o8[k] = self.finish(self.b[done + k], &acc[k], &row[m..], &x[m..]);
                }
                done += 8;
            }
        }
        let (w_rest, y_rest) = (&self.w[done * n..], &mut y[done..]);
        for (w4, o4) in w_rest.chunks_exact(4 * n).zip(y_rest.chunks_exact_mut(4)) {
            let rows = [&w4[..n], &w4[n..2 * n], &w4[2 * n..3 * n], &w4[3 * n..]];
            let acc = partial_sums4(rows, &x[..m]);
            for k in 0..4 {
                o4[k] = self.finish(self.b[done + k], &acc[k], &rows[k][m..], &x[m..]);
            }
            done += 4;
        }
        for (i, o) in y[done..].iter_mut().enumerate() {
            let row = &self.w[(done + i) * n..(done + i + 1) * n];
            let mut acc = [0.0f32; 8];
            for (wc, xc) in row[..m].chunks_exact(8).zip(x[..m].chunks_exact(8)) {
                for k in 0..8 {
                    acc[k] += wc[k] * xc[k];
                }
            }
            *o = self.finish(self.b[done + i], &acc, &row[m..], &x[m..]);
        }
    }

    /// A row's output from its eight lane-wise partial sums and the tail past the last chunk
    /// of eight: `bias + Σ partial` (lanes in order), the tail's products added in order,
    /// then the ReLU if the layer has one.
    #[inline]
    fn finish(&self, bias: f32, acc: &[f32; 8], row_tail: &[f32], x_tail: &[f32]) -> f32 {
        let mut s = bias + acc.iter().sum::<f32>();
        for (w, x) in row_tail.iter().zip(x_tail) {
            s += w * x;
        }
        if self.relu {
            s.max(0.0)
        } else {
            s
        }
    }
}

/// [`partial_sums4`] for the eight consecutive `n`-long rows of `w8`, eight lanes in one AVX
/// register per row (the same lane-wise multiply and add, so the same bits) and eight
/// independent chains.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn partial_sums8_avx(w8: &[f32], n: usize, x: &[f32]) -> [[f32; 8]; 8] {
    use std::arch::x86_64::{
        _mm256_add_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_setzero_ps, _mm256_storeu_ps,
    };
    assert!(w8.len() >= 8 * n && n >= x.len() && x.len().is_multiple_of(8));
    let mut out = [[0.0f32; 8]; 8];
    // SAFETY (of the loads and stores): row r's chunk at c reads w8[r·n + c .. + 8] with
    // c + 8 ≤ x.len() ≤ n (asserted), inside w8; x[c .. c + 8] inside x; each store writes
    // one 8-float array.
    let mut acc = [_mm256_setzero_ps(); 8];
    for c in (0..x.len()).step_by(8) {
        let xv = _mm256_loadu_ps(x.as_ptr().add(c));
        for (r, a) in acc.iter_mut().enumerate() {
            let w = _mm256_loadu_ps(w8.as_ptr().add(r * n + c));
            *a = _mm256_add_ps(*a, _mm256_mul_ps(w, xv));
        }
    }
    for (o, a) in out.iter_mut().zip(&acc) {
        _mm256_storeu_ps(o.as_mut_ptr(), *a);
    }
    out
}

/// For each of four rows, the eight lane-wise partial sums `Σ_c w[8c + k]·x[8c + k]` over
/// `x` (a multiple of eight long), each lane a multiply then an add, chunk by chunk.
#[cfg(target_arch = "x86_64")]
fn partial_sums4(rows: [&[f32]; 4], x: &[f32]) -> [[f32; 8]; 4] {
    use std::arch::x86_64::{_mm_add_ps, _mm_loadu_ps, _mm_mul_ps, _mm_setzero_ps, _mm_storeu_ps};
    assert!(rows.iter().all(|r| r.len() >= x.len()) && x.len().is_multiple_of(8));
    let mut out = [[0.0f32; 8]; 4];
    // SAFETY: SSE is part of x86_64; every load reads 4 floats at c or c + 4 with
    // c + 8 ≤ x.len() ≤ each row's length (asserted), every store writes 4 floats into
    // an 8-float array at 0 or 4.
    unsafe {
        let mut acc = [_mm_setzero_ps(); 8];
        for c in (0..x.len()).step_by(8) {
            let (x0, x1) = (
                _mm_loadu_ps(x.as_ptr().add(c)),
                _mm_loadu_ps(x.as_ptr().add(c + 4)),
            );
            for (r, row) in rows.iter().enumerate() {
                let w = row.as_ptr().add(c);
                acc[2 * r] = _mm_add_ps(acc[2 * r], _mm_mul_ps(_mm_loadu_ps(w), x0));
                acc[2 * r + 1] = _mm_add_ps(acc[2 * r + 1], _mm_mul_ps(_mm_loadu_ps(w.add(4)), x1));
            }
        }
        for (r, o) in out.iter_mut().enumerate() {
            _mm_storeu_ps(o.as_mut_ptr(), acc[2 * r]);
            _mm_storeu_ps(o.as_mut_ptr().add(4), acc[2 * r + 1]);
        }
    }
    out
}

#[cfg(not(target_arch = "x86_64"))]
fn partial_sums4(rows: [&[f32]; 4], x: &[f32]) -> [[f32; 8]; 4] {
    let mut out = [[0.0f32; 8]; 4];
    for (o, row) in out.iter_mut().zip(rows) {
        for (wc, xc) in row.chunks_exact(8).zip(x.chunks_exact(8)) {
            for k in 0..8 {
                o[k] += wc[k] * xc[k];
            }
        }
    }
    out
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

#[cfg(test)]
mod tests {
    use super::*;

    /// One row alone, as the layer was first written: the reference every blocked or SIMD
    /// path must equal bit for bit (one machine's results must not depend on which ran).
    fn reference(layer: &Dense, x: &[f32], y: &mut [f32]) {
        for (o, (row, b)) in y
            .iter_mut()
            .zip(layer.w.chunks_exact(layer.inputs).zip(&layer.b))
        {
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
            *o = if layer.relu { s.max(0.0) } else { s };
        }
    }

    #[test]
    fn blocked_layers_equal_the_one_row_reference_bit_for_bit() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 3.0
        };
        for (inputs, outputs) in [(63, 512), (512, 512), (512, 120), (13, 7), (8, 21), (3, 5)] {
            for relu in [false, true] {
                let layer = Dense {
                    w: (0..inputs * outputs).map(|_| rnd()).collect(),
                    b: (0..outputs).map(|_| rnd()).collect(),
                    inputs,
                    relu,
                };
                let x: Vec<f32> = (0..inputs).map(|_| rnd()).collect();
                let (mut a, mut b) = (vec![0.0; outputs], vec![1.0; outputs]);
                layer.forward(&x, &mut a);
                reference(&layer, &x, &mut b);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a), bits(&b), "{inputs}×{outputs} relu {relu}");
            }
        }
    }
}
