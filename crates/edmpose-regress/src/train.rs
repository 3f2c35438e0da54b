//! Training (cargo feature `train`): the MLP in candle, the angle loss as a custom op whose
//! backward pass is the analytic cMDS + IK-layer gradient.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};
use candle_nn::{
    batch_norm, linear, BatchNorm, Linear, Module, ModuleT, Optimizer, VarBuilder, VarMap,
};
use edmpose_geometry::backward::{ik_backward, ik_forward, mds_backward, mds_forward, IkTape};
use edmpose_geometry::edm::unpack_upper;
use edmpose_geometry::PointSetModel;
use edmpose_robot::{angle_difference, RobotModel};
use nalgebra::{DMatrix, Point3, Vector2, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::features::compute_features;
use crate::mlp::{parameter_shapes, HIDDEN};
use crate::synth::{generate, CameraRange, Sample};
use crate::{FeatureKind, Mlp, ModelInfo};

/// Training settings; defaults follow METHOD.md §5.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    pub features: FeatureKind,
    pub samples: usize,
    pub epochs: usize,
    pub seed: u64,
    pub batch: usize,
    pub learning_rate: f64,
    pub warmup_iterations: usize,
    /// Per-sample pixel noise σ is drawn from U(0, max) each epoch.
    pub pixel_noise_max_px: f64,
    /// Probability that a sample loses one keypoint in an epoch.
    pub keypoint_dropout: f64,
    pub validation_fraction: f64,
    pub camera: CameraRange,
    pub progress: bool,
    /// Epochs over which the angle loss's weight ramps from 0 to 1 (the EDM loss alone first
    /// gives the cMDS/IK gradient a sensible EDM to start from).
    pub angle_loss_ramp_epochs: usize,
    /// Per-sample clip of the angle loss's gradient norm with respect to the EDM.
    pub angle_grad_clip: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            features: FeatureKind::Chiral,
            samples: 200_000,
            epochs: 100,
            seed: 0,
            batch: 64,
            learning_rate: 1e-3,
            warmup_iterations: 2000,
            pixel_noise_max_px: 3.0,
            keypoint_dropout: 0.1,
            validation_fraction: 0.02,
            camera: CameraRange::default(),
            progress: true,
            angle_loss_ramp_epochs: 5,
            angle_grad_clip: 1.0,
        }
    }
}

/// What a training run reports (and the weights' JSON sidecar records).
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainReport {
    pub samples: usize,
    pub validation_samples: usize,
    pub epochs: usize,
    pub seed: u64,
    pub features: FeatureKind,
    pub first_epoch_loss: f64,
    pub final_loss: f64,
    pub final_angle_loss: f64,
    pub final_edm_loss: f64,
    /// Mean absolute error over the point set's joints that are not a gauge freedom of the
    /// camera (for the Panda: joints 2–6), held-out samples with 1 px noise, degrees.
    pub validation_mae_deg: f64,
    pub seconds: f64,
}

/// Errors from training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Mlp(#[from] crate::MlpError),
    #[error("{0}")]
    Config(String),
}

struct Net {
    l1: Linear,
    bn1: BatchNorm,
    l2: Linear,
    bn2: BatchNorm,
    l3: Linear,
}

impl Net {
    fn new(vb: VarBuilder, inputs: usize, outputs: usize) -> candle_core::Result<Self> {
        Ok(Self {
            l1: linear(inputs, HIDDEN, vb.pp("l1"))?,
            bn1: batch_norm(HIDDEN, 1e-5, vb.pp("bn1"))?,
            l2: linear(HIDDEN, HIDDEN, vb.pp("l2"))?,
            bn2: batch_norm(HIDDEN, 1e-5, vb.pp("bn2"))?,
            l3: linear(HIDDEN, outputs, vb.pp("l3"))?,
        })
    }

    /// Dense → BN → ReLU → Dropout(0.5), twice, then Dense → ReLU. Dropout masks come from the
    /// caller (seeded), so training is reproducible.
    fn forward(
        &self,
        x: &Tensor,
        masks: Option<(&Tensor, &Tensor)>,
    ) -> candle_core::Result<Tensor> {
        let train = masks.is_some();
        let mut h = self.bn1.forward_t(&self.l1.forward(x)?, train)?.relu()?;
        if let Some((m1, _)) = masks {
            h = (h * m1)?;
        }
        let mut h = self.bn2.forward_t(&self.l2.forward(&h)?, train)?.relu()?;
        if let Some((_, m2)) = masks {
            h = (h * m2)?;
        }
        self.l3.forward(&h)?.relu()
    }
}

/// The angle loss `L_c = Σ_i |wrap(θ̂_i − θ_i)|` of each sample, through cMDS and the IK
/// layer; its backward pass is the analytic gradient.
struct AngleLoss {
    point_set: Arc<PointSetModel>,
    /// Targets, `batch × m`.
    targets: Vec<f64>,
    clip: f64,
    grads: Mutex<Vec<f32>>,
}

/// Per-sample angle loss and its gradient with respect to the packed EDM.
fn angle_loss_and_grad(
    ps: &PointSetModel,
    packed: &[f32],
    target: &[f64],
    clip: f64,
    grad: &mut [f32],
) -> f64 {
    let n = ps.num_points();
    let packed64: Vec<f64> = packed.iter().map(|&v| v as f64).collect();
    let mut d = DMatrix::zeros(n, n);
    unpack_upper(&packed64, &mut d);
    let mut pts = vec![Point3::origin(); n];
    let mtape = mds_forward(&d, &mut pts);
    let mut itape = IkTape::default();
    let angles = ik_forward(ps, &pts, &mut itape);
    let mut loss = 0.0;
    let mut g_angles = vec![0.0; angles.len()];
    for i in 0..angles.len() {
        let diff = angle_difference(angles[i], target[i]);
        loss += diff.abs();
        g_angles[i] = diff.signum();
    }
    grad.fill(0.0);
    if !loss.is_finite() {
        return 0.0; // degenerate prediction (e.g. all zeros at start): no angle signal
    }
    let mut g_pts = vec![Vector3::zeros(); n];
    ik_backward(ps, &itape, &g_angles, &mut g_pts);
    let mut g_d = DMatrix::zeros(n, n);
    mds_backward(&mtape, &g_pts, &mut g_d);
    let mut k = 0;
    let mut norm2 = 0.0;
    for i in 0..n {
        for j in i + 1..n {
            let g = g_d[(i, j)] + g_d[(j, i)];
            grad[k] = g as f32;
            norm2 += g * g;
            k += 1;
        }
    }
    // Clip rare huge gradients (near-degenerate eigenvalues) to keep Adam stable.
    let norm = norm2.sqrt();
    if !norm.is_finite() {
        grad.fill(0.0);
    } else if norm > clip {
        let s = (clip / norm) as f32;
        grad.iter_mut().for_each(|g| *g *= s);
    }
    loss
}

impl CustomOp1 for AngleLoss {
    fn name(&self) -> &'static str {
        "edm-angle-loss"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let data = storage.as_slice::<f32>()?;
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("angle loss needs a contiguous input".into()))?;
        let data = &data[start..end];
        let (b, width) = layout.shape().dims2()?;
        let m = self.targets.len() / b;
        let mut grads = vec![0.0f32; b * width];
        let losses: Vec<f32> = data
            .par_chunks(width)
            .zip(grads.par_chunks_mut(width))
            .zip(self.targets.par_chunks(m))
            .map(|((row, g), t)| angle_loss_and_grad(&self.point_set, row, t, self.clip, g) as f32)
            .collect();
        *self.grads.lock().expect("not poisoned") = grads;
        Ok((CpuStorage::F32(losses), Shape::from(b)))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let grads = self.grads.lock().expect("not poisoned").clone();
        let g = Tensor::from_vec(grads, arg.shape(), arg.device())?;
        Ok(Some(g.broadcast_mul(&grad_res.unsqueeze(1)?)?))
    }
}

/// Features of a sample with this epoch's noise and dropout.
fn augmented_features(
    kind: FeatureKind,
    s: &Sample,
    rng: &mut impl Rng,
    cfg: &TrainConfig,
    out: &mut [f32],
) {
    let sigma = rng.gen_range(0.0..cfg.pixel_noise_max_px.max(1e-9));
    let noise = Normal::new(0.0, sigma).expect("finite sigma");
    // Drop a keypoint only where enough remain (a 4-keypoint robot has none to spare).
    let drop =
        if s.pixels.len() > crate::features::MIN_KEYPOINTS && rng.gen_bool(cfg.keypoint_dropout) {
            Some(rng.gen_range(0..s.pixels.len()))
        } else {
            None
        };
    let pixels: Vec<Option<Vector2<f64>>> = s
        .pixels
        .iter()
        .enumerate()
        .map(|(i, p)| {
            (Some(i) != drop).then(|| p + Vector2::new(noise.sample(rng), noise.sample(rng)))
        })
        .collect();
    compute_features(kind, &pixels, &s.intrinsics, out).expect("synthetic keypoints are valid");
}

fn batch_tensors(
    kind: FeatureKind,
    samples: &[&Sample],
    m: usize,
    rng: &mut rand::rngs::StdRng,
    cfg: &TrainConfig,
    input_len: usize,
) -> candle_core::Result<(Tensor, Tensor, Vec<f64>)> {
    let b = samples.len();
    let mut x = vec![0.0f32; b * input_len];
    let out_len = samples[0].edm.len();
    let mut y = Vec::with_capacity(b * out_len);
    let mut t = Vec::with_capacity(b * m);
    for (s, row) in samples.iter().zip(x.chunks_mut(input_len)) {
        augmented_features(kind, s, rng, cfg, row);
        y.extend_from_slice(&s.edm);
        t.extend_from_slice(&s.joints[..m]);
    }
    Ok((
        Tensor::from_vec(x, (b, input_len), &Device::Cpu)?,
        Tensor::from_vec(y, (b, out_len), &Device::Cpu)?,
        t,
    ))
}

fn dropout_mask(rng: &mut impl Rng, b: usize, h: usize) -> candle_core::Result<Tensor> {
    let v: Vec<f32> = (0..b * h)
        .map(|_| if rng.gen_bool(0.5) { 2.0 } else { 0.0 })
        .collect();
    Tensor::from_vec(v, (b, h), &Device::Cpu)
}

/// He-normal weights and zero biases for the dense layers from a seeded generator (candle's
/// CPU generator cannot be seeded), so a seed fixes the whole run.
fn seeded_he_init(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed.wrapping_mul(31).wrapping_add(17));
    let vars = varmap.data().lock().expect("not poisoned");
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in names {
        let var = &vars[name];
        let dims = var.as_tensor().dims().to_vec();
        if !name.starts_with('l') {
            continue; // batch norm: candle's constant init
        }
        let count: usize = dims.iter().product();
        let values: Vec<f32> = if name.ends_with(".weight") {
            let normal = Normal::new(0.0, (2.0 / dims[1] as f64).sqrt()).expect("finite");
            (0..count).map(|_| normal.sample(&mut rng) as f32).collect()
        } else {
            vec![0.0; count]
        };
        var.set(&Tensor::from_vec(values, dims.as_slice(), &Device::Cpu)?)?;
    }
    Ok(())
}

/// Train a regressor for a robot and write it (safetensors, with metadata) to `out`.
pub fn train(
    model: &RobotModel,
    keypoint_names: &[String],
    keypoint_links: &[usize],
    point_set: &PointSetModel,
    cfg: &TrainConfig,
    out: &Path,
) -> Result<TrainReport, TrainError> {
    if cfg.samples < 2 * cfg.batch || cfg.epochs == 0 {
        return Err(TrainError::Config(format!(
            "need at least {} samples and one epoch",
            2 * cfg.batch
        )));
    }
    let started = Instant::now();
    let info = ModelInfo {
        features: cfg.features,
        robot: model.name().to_string(),
        keypoints: keypoint_names.to_vec(),
        joints: model.joint_names().iter().map(|s| s.to_string()).collect(),
        num_points: point_set.num_points(),
        hidden: HIDDEN,
    };
    let m = point_set.joints_in_set();
    let all = generate(
        model,
        keypoint_links,
        point_set,
        &cfg.camera,
        cfg.samples,
        cfg.seed,
    );
    let n_val = ((cfg.samples as f64 * cfg.validation_fraction) as usize).clamp(1, cfg.samples / 2);
    let (val, train_set) = all.split_at(n_val);

    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let net = Net::new(vb, info.input_len(), info.output_len())?;
    seeded_he_init(&varmap, cfg.seed)?;
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: cfg.learning_rate,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let ps = Arc::new(point_set.clone());
    let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed.wrapping_add(1));
    let mut order: Vec<usize> = (0..train_set.len()).collect();
    let batches_per_epoch = train_set.len() / cfg.batch;
    let total = (batches_per_epoch * cfg.epochs) as u64;
    let bar = if cfg.progress {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} it  {msg}  ETA {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut iteration = 0usize;
    let (mut first_epoch_loss, mut last) = (f64::NAN, (0.0, 0.0, 0.0));
    for epoch in 0..cfg.epochs {
        order.shuffle(&mut rng);
        let (mut sum_l, mut sum_c, mut sum_d) = (0.0, 0.0, 0.0);
        for (iteration_in_epoch, chunk) in order.chunks_exact(cfg.batch).enumerate() {
            let base_lr = if epoch >= cfg.epochs / 2 && cfg.epochs > 1 {
                cfg.learning_rate * 0.5
            } else {
                cfg.learning_rate
            };
            let lr =
                base_lr * ((iteration + 1) as f64 / cfg.warmup_iterations.max(1) as f64).min(1.0);
            opt.set_learning_rate(lr);
            let samples: Vec<&Sample> = chunk.iter().map(|&i| &train_set[i]).collect();
            let (x, y, targets) =
                batch_tensors(cfg.features, &samples, m, &mut rng, cfg, info.input_len())?;
            let m1 = dropout_mask(&mut rng, cfg.batch, HIDDEN)?;
            let m2 = dropout_mask(&mut rng, cfg.batch, HIDDEN)?;
            let pred = net.forward(&x, Some((&m1, &m2)))?;
            // L_d = ‖D̂ − D‖_F over the full symmetric matrix (twice the packed sum).
            let l_d = ((pred.sub(&y)?.sqr()?.sum(1)? * 2.0)? + 1e-12)?
                .sqrt()?
                .mean(0)?;
            let l_c = pred
                .apply_op1(AngleLoss {
                    point_set: ps.clone(),
                    targets,
                    clip: cfg.angle_grad_clip,
                    grads: Mutex::new(Vec::new()),
                })?
                .mean(0)?;
            let w_c = if cfg.angle_loss_ramp_epochs == 0 {
                1.0
            } else {
                ((epoch as f64 + iteration_in_epoch as f64 / batches_per_epoch as f64)
                    / cfg.angle_loss_ramp_epochs as f64)
                    .min(1.0)
            };
            let loss = ((&l_c * w_c)? + (&l_d * 0.5)?)?;
            opt.backward_step(&loss)?;
            let (l, c, d) = (
                loss.to_scalar::<f32>()? as f64,
                l_c.to_scalar::<f32>()? as f64,
                l_d.to_scalar::<f32>()? as f64,
            );
            sum_l += l;
            sum_c += c;
            sum_d += d;
            iteration += 1;
            bar.inc(1);
            if iteration.is_multiple_of(20) {
                bar.set_message(format!(
                    "epoch {}/{} loss {l:.3} (Lc {c:.3} Ld {d:.3}) lr {lr:.1e}",
                    epoch + 1,
                    cfg.epochs
                ));
            }
        }
        let nb = batches_per_epoch as f64;
        last = (sum_l / nb, sum_c / nb, sum_d / nb);
        if epoch == 0 {
            first_epoch_loss = last.0;
        }
    }
    bar.finish_and_clear();

    // Export raw parameters, reload through the inference path, validate.
    let mut params: HashMap<String, Vec<f32>> = HashMap::new();
    {
        let vars = varmap.data().lock().expect("not poisoned");
        for (name, _) in parameter_shapes(&info) {
            let v = vars
                .get(&name)
                .ok_or_else(|| TrainError::Config(format!("variable {name} missing")))?;
            params.insert(name, v.as_tensor().flatten_all()?.to_vec1::<f32>()?);
        }
    }
    Mlp::save_parameters(out, &info, &params)?;
    let mlp = Mlp::load(out)?;
    let gauge = crate::Initializer::new(
        model.clone(),
        keypoint_names,
        keypoint_links.to_vec(),
        point_set.clone(),
        mlp.clone(),
        crate::InitializerConfig::default(),
    )
    .map_err(|e| TrainError::Config(e.to_string()))?
    .gauge_joints()
    .to_vec();
    let validation_mae_deg = validate(&mlp, point_set, val, &gauge, cfg.seed);
    Ok(TrainReport {
        samples: train_set.len(),
        validation_samples: val.len(),
        epochs: cfg.epochs,
        seed: cfg.seed,
        features: cfg.features,
        first_epoch_loss,
        final_loss: last.0,
        final_angle_loss: last.1,
        final_edm_loss: last.2,
        validation_mae_deg,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Mean absolute angle error (degrees) of the regressor + cMDS + IK on held-out samples with
/// 1 px keypoint noise, over the point set's joints except `gauge` ones.
pub fn validate(
    mlp: &Mlp,
    ps: &PointSetModel,
    samples: &[Sample],
    gauge: &[bool],
    seed: u64,
) -> f64 {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0xABCD);
    let mut scratch = crate::MlpScratch::new(mlp);
    let mut feat = vec![0.0f32; mlp.info().input_len()];
    let mut out = vec![0.0f32; mlp.info().output_len()];
    let noise = Normal::new(0.0, 1.0).expect("valid");
    let (mut total, mut count) = (0.0, 0);
    let n = ps.num_points();
    for s in samples {
        let px: Vec<Option<Vector2<f64>>> = s
            .pixels
            .iter()
            .map(|p| Some(p + Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng))))
            .collect();
        compute_features(mlp.info().features, &px, &s.intrinsics, &mut feat).expect("valid");
        mlp.forward(&feat, &mut scratch, &mut out);
        let packed: Vec<f64> = out.iter().map(|&v| v as f64).collect();
        let mut d = DMatrix::zeros(n, n);
        unpack_upper(&packed, &mut d);
        let angles = edmpose_geometry::ik_layer(ps, &edmpose_geometry::classical_mds(&d));
        for (i, a) in angles.iter().enumerate() {
            if gauge[i] {
                continue;
            }
            if a.is_finite() {
                total += angle_difference(*a, s.joints[i]).abs().to_degrees();
            } else {
                total += 90.0;
            }
            count += 1;
        }
    }
    total / count.max(1) as f64
}
