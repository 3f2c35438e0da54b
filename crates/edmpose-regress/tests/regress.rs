//! Regressor tests: features, a tiny seeded training run, weights round trip, the initializer's
//! mirror hypothesis.

// Without the `train` feature only the feature tests run; the helpers serve the training test.
#![cfg_attr(not(feature = "train"), allow(unused))]

use std::path::{Path, PathBuf};

use edmpose_geometry::PinholeIntrinsics;
use edmpose_regress::features::compute_features;
#[cfg(feature = "train")]
use edmpose_regress::train::{train, TrainConfig};
use edmpose_regress::{FeatureError, FeatureKind, Initializer, InitializerConfig, Mlp, MlpScratch};
use edmpose_robot::{angle_difference, KeypointMap, RobotModel};
use nalgebra::Vector2;

fn panda() -> (RobotModel, KeypointMap, Vec<usize>) {
    let urdf: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/panda/panda.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    let model = RobotModel::from_urdf_file(&urdf, &map.chain_spec()).unwrap();
    let links = map.link_indices(&model).unwrap();
    (model, map, links)
}

fn cam() -> PinholeIntrinsics {
    PinholeIntrinsics {
        fx: 500.0,
        fy: 500.0,
        cx: 320.0,
        cy: 240.0,
        width: 640,
        height: 480,
    }
}

#[test]
fn chiral_features_see_a_mirror_image_and_paper_features_do_not() {
    let px: Vec<Option<Vector2<f64>>> = [
        (100.0, 50.0),
        (200.0, 80.0),
        (150.0, 200.0),
        (300.0, 120.0),
        (260.0, 300.0),
    ]
    .iter()
    .map(|&(u, v)| Some(Vector2::new(u, v)))
    .collect();
    let mirrored: Vec<Option<Vector2<f64>>> = px
        .iter()
        .map(|p| p.map(|p| Vector2::new(640.0 - p.x, p.y)))
        .collect();
    for (kind, same) in [(FeatureKind::Paper, true), (FeatureKind::Chiral, false)] {
        let mut a = vec![0.0; kind.len(5)];
        let mut b = vec![0.0; kind.len(5)];
        compute_features(kind, &px, &cam(), &mut a).unwrap();
        compute_features(kind, &mirrored, &cam(), &mut b).unwrap();
        let diff: f32 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum();
        assert_eq!(diff < 1e-4, same, "{kind:?}: diff {diff}");
    }
    // Scale invariance: the same shape twice as large gives the same features.
    let big: Vec<Option<Vector2<f64>>> = px
        .iter()
        .map(|p| p.map(|p| (p - Vector2::new(320.0, 240.0)) * 2.0 + Vector2::new(320.0, 240.0)))
        .collect();
    let mut a = vec![0.0; FeatureKind::Chiral.len(5)];
    let mut b = a.clone();
    compute_features(FeatureKind::Chiral, &px, &cam(), &mut a).unwrap();
    compute_features(FeatureKind::Chiral, &big, &cam(), &mut b).unwrap();
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
}

#[test]
fn missing_keypoints_are_flagged_or_rejected() {
    let mut px: Vec<Option<Vector2<f64>>> = (0..7)
        .map(|i| {
            Some(Vector2::new(
                100.0 + 30.0 * i as f64,
                50.0 + (i * i) as f64 * 9.0,
            ))
        })
        .collect();
    px[3] = None;
    let kind = FeatureKind::Paper;
    let mut f = vec![0.0; kind.len(7)];
    compute_features(kind, &px, &cam(), &mut f).unwrap();
    assert_eq!(&f[21..], &[1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0]);
    // Pairs with keypoint 3 are zero: (0,3) is index 2.
    assert_eq!(f[2], 0.0);
    for p in px.iter_mut().take(4) {
        *p = None;
    }
    assert_eq!(
        compute_features(kind, &px, &cam(), &mut f),
        Err(FeatureError::TooFewKeypoints {
            present: 3,
            total: 7
        })
    );
}

// Training is behind the `train` feature (the CLI, and so `cargo test --workspace`, turns it on).
#[cfg(feature = "train")]
#[test]
fn tiny_seeded_training_run_lowers_the_loss_and_round_trips() {
    let (model, map, links) = panda();
    let ps = edmpose_geometry::PointSetModel::new(&model, &links).unwrap();
    let names: Vec<String> = map.names().iter().map(|s| s.to_string()).collect();
    let dir = std::env::temp_dir().join(format!("edmpose-train-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tiny.safetensors");
    let cfg = TrainConfig {
        samples: 3000,
        epochs: 8,
        seed: 7,
        warmup_iterations: 20,
        angle_loss_ramp_epochs: 0,
        progress: false,
        ..Default::default()
    };
    let report = train(&model, &names, &links, &ps, &cfg, &out).unwrap();
    assert!(
        report.final_loss < 0.85 * report.first_epoch_loss,
        "loss {} → {}",
        report.first_epoch_loss,
        report.final_loss
    );
    // Same seed, same model.
    let again = train(
        &model,
        &names,
        &links,
        &ps,
        &cfg,
        &dir.join("again.safetensors"),
    )
    .unwrap();
    assert_eq!(report.final_loss, again.final_loss);
    let mlp = Mlp::load(&out).unwrap();
    assert_eq!(mlp.info().keypoints, names);
    assert_eq!(mlp.info().num_points, 16);
    let mut scratch = MlpScratch::new(&mlp);
    let mut y = vec![0.0; 120];
    mlp.forward(&vec![0.5; mlp.info().input_len()], &mut scratch, &mut y);
    assert!(y.iter().all(|v| v.is_finite() && *v >= 0.0));
    // Weights for another robot are refused.
    let mut wrong_names = names.clone();
    wrong_names.swap(0, 1);
    let err = Initializer::new(
        model.clone(),
        &wrong_names,
        links.clone(),
        ps.clone(),
        mlp.clone(),
        InitializerConfig::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("keypoints"), "{err}");
    // The mirror of a configuration is the Panda's symmetric one.
    let mut init =
        Initializer::new(model, &names, links, ps, mlp, InitializerConfig::default()).unwrap();
    let q = [0.3, -0.5, 0.7, -2.0, 0.4, 1.9, 0.2];
    let m = init.mirror(&q);
    let expect = [-0.3, -0.5, -0.7, -2.0, -0.4, 1.9, 0.2];
    for i in 0..7 {
        assert!(
            angle_difference(m[i], expect[i]).abs() < 1e-9,
            "joint {i}: {} vs {}",
            m[i],
            expect[i]
        );
    }
    assert_eq!(
        init.gauge_joints(),
        &[true, false, false, false, false, false, false]
    );
    std::fs::remove_dir_all(&dir).ok();
}
