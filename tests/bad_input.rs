//! Every class of bad input gets a clear error naming the input: through the CLI (exit code 2
//! and the message) and through the library (the error variant). Nothing panics.

mod common;
use common::{edmpose, fixture};

use std::path::{Path, PathBuf};
use std::process::Command;

use edmpose::dataset::{read_camera_settings, read_frame, DatasetError};
use edmpose::frame::{read_mask, LoadedFrame};
use edmpose::regress::InitError;
use edmpose::robot::RobotError;
use edmpose::{
    default_robot_urdf, Error, ErrorClass, Estimator, EstimatorConfig, Observation, Robot,
};

/// Run the CLI, expect exit code 2 and `needle` in the message; no panic.
fn expect_input_error(args: &[&str], needle: &str) {
    let out = edmpose(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
    assert!(
        err.contains(needle),
        "{args:?}: expected `{needle}` in: {err}"
    );
}

/// A scratch folder with the fixture camera and frame 0 as parsed JSON.
struct Scratch {
    dir: PathBuf,
    frame: serde_json::Value,
}

impl Scratch {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("edmpose-bad-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(
            fixture("realsense/_camera_settings.json"),
            dir.join("_camera_settings.json"),
        )
        .unwrap();
        let frame = serde_json::from_str(
            &std::fs::read_to_string(fixture("realsense/000000.json")).unwrap(),
        )
        .unwrap();
        Self { dir, frame }
    }

    fn write(&self, name: &str, text: &str) -> PathBuf {
        let p = self.dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn write_json(&self, name: &str, v: &serde_json::Value) -> PathBuf {
        self.write(name, &v.to_string())
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.dir).ok();
    }
}

#[test]
fn malformed_and_truncated_json() {
    let s = Scratch::new("json");
    let bad = s.write("000001.json", "{\"objects\": [ {\"keypoints\": ]}");
    let text = s.frame.to_string();
    let cut = s.write("000002.json", &text[..text.len() / 2]);
    let nan = s.write("000003.json", &text.replacen("343.3579604759224", "NaN", 1));
    let huge = s.write(
        "000004.json",
        &text.replacen("343.3579604759224", "1e400", 1),
    );
    for p in [&bad, &cut, &nan, &huge] {
        let name = p.to_str().unwrap();
        expect_input_error(&["estimate", "--frame", name, "--iterations", "0"], name);
        expect_input_error(
            &["estimate", "--frame", name, "--iterations", "0"],
            "malformed JSON",
        );
        assert!(matches!(read_frame(p), Err(DatasetError::Json { .. })));
    }
    let good = s.write_json("000005.json", &s.frame);
    let cam = s.write("broken_camera.json", "{\"camera_settings\": [");
    expect_input_error(
        &[
            "estimate",
            "--frame",
            good.to_str().unwrap(),
            "--camera",
            cam.to_str().unwrap(),
        ],
        "broken_camera.json: malformed JSON",
    );
    assert!(matches!(
        read_camera_settings(&cam),
        Err(DatasetError::Json { .. })
    ));
}

#[test]
fn missing_fields_name_the_field() {
    let s = Scratch::new("missing");
    for (field, edit) in [
        (
            "objects",
            &(|v: &mut serde_json::Value| {
                v.as_object_mut().unwrap().remove("objects");
            }) as &dyn Fn(&mut serde_json::Value),
        ),
        ("objects[0].keypoints", &|v: &mut serde_json::Value| {
            v["objects"][0].as_object_mut().unwrap().remove("keypoints");
        }),
        ("sim_state", &|v: &mut serde_json::Value| {
            v.as_object_mut().unwrap().remove("sim_state");
        }),
    ] {
        let mut v = s.frame.clone();
        edit(&mut v);
        let p = s.write_json("000001.json", &v);
        expect_input_error(
            &[
                "estimate",
                "--frame",
                p.to_str().unwrap(),
                "--iterations",
                "0",
            ],
            &format!("missing field `{field}`"),
        );
        match read_frame(&p) {
            Err(DatasetError::Missing { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
}

#[test]
fn unknown_duplicate_missing_and_outside_keypoints() {
    let s = Scratch::new("keypoints");
    let robot = Robot::load(&default_robot_urdf(), None).unwrap();
    // Unknown name.
    let mut v = s.frame.clone();
    v["objects"][0]["keypoints"][2]["name"] = "panda_link99".into();
    let p = s.write_json("000001.json", &v);
    expect_input_error(
        &[
            "estimate",
            "--frame",
            p.to_str().unwrap(),
            "--iterations",
            "0",
        ],
        "keypoint `panda_link99` is not in panda's keypoint map",
    );
    assert!(matches!(
        LoadedFrame::read(&robot, &p, None),
        Err(Error::UnknownKeypoint { .. })
    ));
    // Duplicate name.
    let mut v = s.frame.clone();
    v["objects"][0]["keypoints"][2]["name"] = "panda_link2".into();
    let p = s.write_json("000002.json", &v);
    expect_input_error(
        &[
            "estimate",
            "--frame",
            p.to_str().unwrap(),
            "--iterations",
            "0",
        ],
        "duplicate keypoint `panda_link2`",
    );
    assert!(matches!(read_frame(&p), Err(DatasetError::Invalid { .. })));
    // Too few present.
    let mut v = s.frame.clone();
    for k in 0..4 {
        v["objects"][0]["keypoints"][k]["projected_location"] = serde_json::Value::Null;
    }
    let p = s.write_json("000003.json", &v);
    expect_input_error(
        &[
            "estimate",
            "--frame",
            p.to_str().unwrap(),
            "--iterations",
            "0",
        ],
        "only 3 of 7 keypoints are present",
    );
    // Outside the image: allowed and handled (a detector may extrapolate).
    let mut v = s.frame.clone();
    v["objects"][0]["keypoints"][6]["projected_location"] = serde_json::json!([700.0, -20.0]);
    let p = s.write_json("000004.json", &v);
    let out = edmpose(&[
        "estimate",
        "--frame",
        p.to_str().unwrap(),
        "--iterations",
        "0",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn library_rejects_non_finite_and_miscounted_keypoints() {
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.iterations = 0;
    let mut est = Estimator::new(config).unwrap();
    let robot = est.robot().clone();
    let mut frame = LoadedFrame::read(&robot, &fixture("realsense/000000.json"), None).unwrap();
    for bad in [f64::NAN, f64::INFINITY] {
        frame.pixels[2] = Some(nalgebra::Vector2::new(bad, 3.0));
        let e = est
            .estimate(&Observation {
                pixels: &frame.pixels,
                intrinsics: &frame.intrinsics,
                mask: None,
                camera_from_base: None,
            })
            .unwrap_err();
        assert!(
            matches!(&e, Error::NonFiniteKeypoint { name, .. } if name == "panda_link3"),
            "{e}"
        );
    }
    let e = est
        .estimate(&Observation {
            pixels: &frame.pixels[..5],
            intrinsics: &frame.intrinsics,
            mask: None,
            camera_from_base: None,
        })
        .unwrap_err();
    assert!(matches!(
        e,
        Error::KeypointCount {
            got: 5,
            expected: 7,
            ..
        }
    ));
    // Fewer than four present keypoints.
    let mut few = frame.pixels.clone();
    few.iter_mut().take(4).for_each(|p| *p = None);
    let e = est
        .estimate(&Observation {
            pixels: &few,
            intrinsics: &frame.intrinsics,
            mask: None,
            camera_from_base: None,
        })
        .unwrap_err();
    assert!(matches!(e, Error::Init(InitError::Features(_))), "{e}");
}

#[test]
fn bad_masks() {
    let s = Scratch::new("masks");
    let intr = LoadedFrame::read(
        &Robot::load(&default_robot_urdf(), None).unwrap(),
        &fixture("realsense/000000.json"),
        None,
    )
    .unwrap()
    .intrinsics;
    let frame = fixture("realsense/000000.json");
    let f = frame.to_str().unwrap();
    let small = s.dir.join("small.png");
    image::GrayImage::new(10, 10).save(&small).unwrap();
    let empty = s.dir.join("empty.png");
    image::GrayImage::new(640, 480).save(&empty).unwrap();
    let full = s.dir.join("full.png");
    image::GrayImage::from_pixel(640, 480, image::Luma([255]))
        .save(&full)
        .unwrap();
    let text = s.write("text.png", "not a png");
    for (mask, needle) in [
        (&small, "mask is 10×10, the camera's image is 640×480"),
        (&empty, "mask is empty"),
        (&full, "mask is all robot"),
        (&text, "not a readable image"),
    ] {
        let m = mask.to_str().unwrap();
        expect_input_error(&["estimate", "--frame", f, "--mask", m], needle);
        expect_input_error(&["estimate", "--frame", f, "--mask", m], m);
    }
    assert!(matches!(read_mask(&small, &intr), Err(Error::Image { .. })));
    assert!(matches!(read_mask(&text, &intr), Err(Error::Image { .. })));
    assert!(matches!(
        read_mask(&empty, &intr),
        Err(Error::DegenerateMask { .. })
    ));
    assert!(matches!(
        read_mask(&full, &intr),
        Err(Error::DegenerateMask { .. })
    ));
    // The library refuses a mask buffer of the wrong size too.
    let mut est = Estimator::new(EstimatorConfig::new(default_robot_urdf())).unwrap();
    let robot = est.robot().clone();
    let lf = LoadedFrame::read(&robot, &frame, None).unwrap();
    let wrong = vec![true; 100];
    let e = est
        .estimate(&Observation {
            pixels: &lf.pixels,
            intrinsics: &lf.intrinsics,
            mask: Some(&wrong),
            camera_from_base: None,
        })
        .unwrap_err();
    assert!(
        matches!(&e, Error::Input(m) if m.contains("mask has 100 pixels")),
        "{e}"
    );
    // An empty mask buffer, and NaN intrinsics, are refused before any stage runs.
    let empty_buffer = vec![false; (lf.intrinsics.width * lf.intrinsics.height) as usize];
    let e = est
        .estimate(&Observation {
            pixels: &lf.pixels,
            intrinsics: &lf.intrinsics,
            mask: Some(&empty_buffer),
            camera_from_base: None,
        })
        .unwrap_err();
    assert!(e.to_string().contains("mask is empty"), "{e}");
    let mut nan = lf.intrinsics;
    nan.fx = f64::NAN;
    let e = est
        .estimate(&Observation {
            pixels: &lf.pixels,
            intrinsics: &nan,
            mask: None,
            camera_from_base: None,
        })
        .unwrap_err();
    assert!(
        e.to_string().contains("intrinsics fx=NaN") && e.class() == edmpose::ErrorClass::Input,
        "{e}"
    );
}

/// Copy the synthetic arm into `dir`, editing its URDF.
fn arm3_variant(dir: &Path, edit: impl Fn(String) -> String, meshes: bool) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let src = fixture("robots/arm3");
    let urdf = edit(std::fs::read_to_string(src.join("arm3.urdf")).unwrap());
    std::fs::write(dir.join("arm3.urdf"), urdf).unwrap();
    std::fs::copy(
        src.join("arm3.keypoints.json"),
        dir.join("arm3.keypoints.json"),
    )
    .unwrap();
    if meshes {
        std::fs::create_dir_all(dir.join("meshes")).unwrap();
        for m in ["base", "link1", "link2", "link3"] {
            std::fs::copy(
                src.join(format!("meshes/{m}.obj")),
                dir.join(format!("meshes/{m}.obj")),
            )
            .unwrap();
        }
    }
    dir.join("arm3.urdf")
}

#[test]
fn bad_urdfs_and_missing_meshes() {
    let s = Scratch::new("urdf");
    // A closed loop: link3 with two parents.
    let looped = arm3_variant(
        &s.dir.join("loop"),
        |u| {
            u.replace(
                "<link name=\"tip\"/>",
                "<link name=\"tip\"/><joint name=\"loop\" type=\"revolute\"><parent link=\"link1\"/>\
                 <child link=\"link3\"/><axis xyz=\"1 0 0\"/><limit lower=\"-1\" upper=\"1\" \
                 effort=\"1\" velocity=\"1\"/></joint>",
            )
        },
        true,
    );
    expect_input_error(
        &["inspect", "--robot", looped.to_str().unwrap()],
        "link `link3` has more than one parent joint",
    );
    assert!(matches!(
        Robot::load(&looped, None),
        Err(Error::Robot(RobotError::MultipleParents { .. }))
    ));
    // Not XML at all.
    let broken = arm3_variant(&s.dir.join("broken"), |_| "<robot".into(), true);
    expect_input_error(
        &["inspect", "--robot", broken.to_str().unwrap()],
        "cannot read URDF",
    );
    assert!(matches!(
        Robot::load(&broken, None),
        Err(Error::Robot(RobotError::UrdfRead { .. }))
    ));
    // No such file.
    let missing = s.dir.join("nope/robot.urdf");
    expect_input_error(
        &["inspect", "--robot", missing.to_str().unwrap()],
        "robot.urdf: no such file",
    );
    // Meshes missing: named when they are loaded.
    let bare = arm3_variant(&s.dir.join("bare"), |u| u, false);
    expect_input_error(
        &["inspect", "--robot", bare.to_str().unwrap()],
        "meshes/base.obj of link `base_link` does not load",
    );
    let robot = Robot::load(&bare, None).unwrap();
    assert!(matches!(
        edmpose::robot::load_visual_meshes(&robot.model),
        Err(RobotError::Mesh { .. })
    ));
}

#[test]
fn weights_that_do_not_match_the_robot() {
    let ur5 = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/ur5/ur5.chiral.safetensors");
    expect_input_error(
        &[
            "estimate",
            "--frame",
            fixture("realsense/000000.json").to_str().unwrap(),
            "--weights",
            ur5.to_str().unwrap(),
        ],
        "weights do not match the robot",
    );
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.weights = Some(ur5);
    config.iterations = 0;
    assert!(matches!(
        Estimator::new(config),
        Err(Error::Init(InitError::ModelMismatch(_)))
    ));
    let s = Scratch::new("weights");
    let junk = s.write("junk.safetensors", "not weights");
    expect_input_error(
        &[
            "estimate",
            "--frame",
            fixture("realsense/000000.json").to_str().unwrap(),
            "--weights",
            junk.to_str().unwrap(),
        ],
        "junk.safetensors",
    );
}

#[test]
fn no_gpu_adapter_is_a_clear_error() {
    // Metal does not exist on Linux: the instance finds no adapter at all.
    let frame = fixture("realsense/000000.json");
    let without_gpu = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_edmpose"))
            .args(["estimate", "--frame", frame.to_str().unwrap()])
            .args(extra)
            .env("WGPU_BACKEND", "metal")
            .output()
            .unwrap()
    };
    // Asking for the GPU renderer where there is none is the machine's fault, not the
    // input's: exit code 3, and what to do about it.
    let out = without_gpu(&["--renderer", "gpu"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(err.contains("no GPU adapter found"), "{err}");
    assert!(
        err.contains("scripts/setup.sh"),
        "says what to install: {err}"
    );
    // The library says the same through the error's class (the variable is process-wide,
    // so the library's own adapter search is exercised by the CLI above).
    let e = Error::Render(edmpose::render::RenderError::NoAdapter);
    assert_eq!(e.class(), ErrorClass::Environment, "{e}");
    // The initializer alone needs no GPU, nor does the refinement on the CPU rasterizer,
    // which the default (`auto`) renderer falls back to.
    for extra in [
        &["--iterations", "0"][..],
        &["--renderer", "cpu", "--iterations", "1"][..],
        &["--iterations", "1", "--json"][..],
    ] {
        let out = without_gpu(extra);
        assert!(
            out.status.success(),
            "{extra:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// A URDF whose limits are NaN or infinite is refused when the robot loads (a plain
/// `lower > upper` check passes NaN, and `clamp` would panic later).
#[test]
fn non_finite_urdf_limits() {
    let s = Scratch::new("limits");
    for (i, (lower, upper)) in [("nan", "1.5"), ("-1.5", "inf")].iter().enumerate() {
        let urdf = arm3_variant(
            &s.dir.join(format!("l{i}")),
            |u| {
                u.replace(
                    r#"<limit lower="-1.5" upper="1.5""#,
                    &format!(r#"<limit lower="{lower}" upper="{upper}""#),
                )
            },
            true,
        );
        expect_input_error(
            &["inspect", "--robot", urdf.to_str().unwrap()],
            "joint `pitch` has limits",
        );
        assert!(matches!(
            Robot::load(&urdf, None),
            Err(Error::Robot(RobotError::BadLimits { .. }))
        ));
    }
}

/// A joint the URDF fixes with zero-width limits trains (it keeps its one value) instead of
/// panicking in the sampler.
#[test]
fn zero_width_limits_train() {
    let s = Scratch::new("zero-width");
    let urdf = arm3_variant(
        &s.dir.join("arm"),
        |u| {
            u.replace(
                r#"<limit lower="-1.5" upper="1.5""#,
                r#"<limit lower="0.3" upper="0.3""#,
            )
        },
        true,
    );
    let out = s.dir.join("arm/w.safetensors");
    let r = edmpose(&[
        "train",
        "--robot",
        urdf.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--samples",
        "256",
        "--epochs",
        "1",
    ]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let model = Robot::load(&urdf, None).unwrap().model;
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
    for _ in 0..20 {
        let q = edmpose::regress::synth::random_configuration(&model, &mut rng);
        assert_eq!(q[1], 0.3);
    }
}

/// The refiner's own evidence type is checked: keypoint slices of the wrong length, NaN
/// pixels and unusable intrinsics are errors, and so are set-ups that do not fit the robot
/// (an alias triple past the chain's end, flag vectors of the wrong length, a zero-sized
/// render).
#[test]
fn refiner_observation_and_set_up_are_validated() {
    use edmpose::refine::{
        RefineConfig, RefineError, RefineEvidence as RefineObservation, Refiner,
    };
    use edmpose::render::RenderBackend;
    let robot = Robot::load(&default_robot_urdf(), None).unwrap();
    let meshes = edmpose::render::simplify_meshes(
        &edmpose::robot::load_visual_meshes(&robot.model).unwrap(),
        0.15,
    );
    let config = RefineConfig {
        renderer: edmpose::render::BackendKind::Cpu,
        ..Default::default()
    };
    let build = |aliases: Vec<usize>, observed: Vec<bool>, config: RefineConfig| {
        let observability = edmpose::geometry::Observability {
            observed_unknown: observed.clone(),
            observed_known: observed,
            gauge: vec![false; 7],
            aliases,
        };
        Refiner::new(
            RenderBackend::Cpu { threads: 0 },
            &robot.model,
            &meshes,
            robot.keypoint_links.clone(),
            &observability,
            config,
        )
    };
    assert!(matches!(
        build(vec![5], vec![true; 7], config.clone()),
        Err(RefineError::Input { .. })
    ));
    assert!(matches!(
        build(vec![0], vec![true; 6], config.clone()),
        Err(RefineError::Input { .. })
    ));
    let tiny = RefineConfig {
        width: 0,
        height: 0,
        ..config.clone()
    };
    assert!(matches!(
        build(vec![0], vec![true; 7], tiny),
        Err(RefineError::Input { .. })
    ));
    let mut refiner = build(vec![0], vec![true; 7], config).unwrap();
    let lf = LoadedFrame::read(&robot, &fixture("realsense/000000.json"), None).unwrap();
    let mask = read_mask(&lf.frame.mask_path(), &lf.intrinsics).unwrap();
    let q = lf.true_joints(&robot).unwrap();
    let pose = lf.true_camera_from_base(&robot).unwrap();
    let mut long = lf.pixels.clone();
    long.push(None);
    let mut nan = lf.pixels.clone();
    nan[2] = Some(nalgebra::Vector2::new(f64::NAN, 1.0));
    let mut bad_intrinsics = lf.intrinsics;
    bad_intrinsics.fx = f64::NAN;
    for (pixels, intrinsics, what) in [
        (&long, &lf.intrinsics, "keypoints"),
        (&nan, &lf.intrinsics, "keypoint 2"),
        (&lf.pixels, &bad_intrinsics, "intrinsics"),
    ] {
        let obs = RefineObservation {
            mask: Some(&mask),
            pixels,
            intrinsics,
            camera_known: true,
        };
        match refiner.refine(&obs, &q, &pose, 1) {
            Err(RefineError::Input { what: w, .. }) => assert_eq!(w, what),
            other => panic!("{what}: expected an input error, got {other:?}"),
        }
    }
}

/// A zero-sized refinement resolution is bad input through the CLI and the library.
#[test]
fn zero_sized_refine_resolution() {
    expect_input_error(
        &[
            "estimate",
            "--frame",
            fixture("realsense/000000.json").to_str().unwrap(),
            "--renderer",
            "cpu",
            "--refine-size",
            "0x0",
        ],
        "too small",
    );
    let mut config = EstimatorConfig::new(default_robot_urdf());
    config.refine.renderer = edmpose::render::BackendKind::Cpu;
    config.refine.width = 0;
    let e = Estimator::new(config).unwrap_err();
    assert_eq!(e.class(), ErrorClass::Input, "{e}");
}

/// Unknown held joints and values outside their range are bad input.
#[test]
fn bad_held_joint_values() {
    let frame = fixture("realsense/000000.json");
    expect_input_error(
        &[
            "estimate",
            "--frame",
            frame.to_str().unwrap(),
            "--held-joint",
            "panda_finger_joint1=0.5",
        ],
        "outside its range",
    );
    expect_input_error(
        &[
            "estimate",
            "--frame",
            frame.to_str().unwrap(),
            "--held-joint",
            "panda_joint3=0.1",
        ],
        "not an off-chain movable joint",
    );
    expect_input_error(
        &[
            "estimate",
            "--frame",
            frame.to_str().unwrap(),
            "--held-joint",
            "panda_finger_joint1",
        ],
        "NAME=VALUE",
    );
}
