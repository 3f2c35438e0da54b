//! The renderer against an independent renderer (pybullet's masks in the fixtures), FK depth,
//! batch = singles, and the shader through naga's validator.

use std::path::{Path, PathBuf};

use edmpose_dataset::{read_camera_settings, read_frame};
use edmpose_geometry::PinholeIntrinsics;
use edmpose_render::{GpuContext, Hypothesis, Readback, RenderOutput, SilhouetteRenderer};
use edmpose_robot::{
    forward_kinematics, load_visual_meshes, KeypointMap, KinematicsData, RobotModel,
};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn panda() -> (RobotModel, KeypointMap) {
    let urdf = root().join("assets/panda/panda.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    (
        RobotModel::from_urdf_file(&urdf, &map.chain_spec()).unwrap(),
        map,
    )
}

fn context() -> GpuContext {
    match GpuContext::new() {
        Ok(c) => c,
        Err(e) => panic!("{e} (set up with scripts/setup.sh)"),
    }
}

fn truth(frame: &edmpose_dataset::Frame, model: &RobotModel) -> (Vec<f64>, Isometry3<f64>) {
    let q = model
        .joints()
        .iter()
        .map(|j| frame.joint(&j.name).unwrap())
        .collect();
    let m = frame.camera_from_base.unwrap();
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
    let pose = Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r)),
    );
    (q, pose)
}

fn fixture_frames() -> Vec<PathBuf> {
    ["000000", "000007", "000042"]
        .iter()
        .map(|f| root().join(format!("tests/fixtures/realsense/{f}.json")))
        .collect()
}

fn intrinsics() -> PinholeIntrinsics {
    intrinsics_of("realsense")
}

/// The camera of the fixture folder `tests/fixtures/<set>`.
fn intrinsics_of(set: &str) -> PinholeIntrinsics {
    let c = read_camera_settings(
        &root()
            .join("tests/fixtures")
            .join(set)
            .join("_camera_settings.json"),
    )
    .unwrap();
    PinholeIntrinsics {
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        width: c.width,
        height: c.height,
    }
}

#[test]
fn shader_validates_with_naga() {
    let src = edmpose_render::SILHOUETTE_WGSL.replace("MAX_LINKS", "13");
    let module = naga::front::wgsl::parse_str(&src).expect("WGSL parses");
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .expect("WGSL validates");
}

/// IoU of our render with the mask moved by `(dx, dy)` pixels (`mask[y − dy][x − dx]`
/// against ours at `(x, y)`).
fn iou(out: &RenderOutput, mask: &image::GrayImage, dx: i64, dy: i64) -> f64 {
    let (w, h) = (out.width as i64, out.height as i64);
    let (mut inter, mut union) = (0usize, 0usize);
    for y in 0..h {
        for x in 0..w {
            let (mx, my) = (x - dx, y - dy);
            let a = mx >= 0
                && my >= 0
                && mx < w
                && my < h
                && mask.get_pixel(mx as u32, my as u32).0[0] > 127;
            let b = out.link[(y * w + x) as usize] != 0;
            inter += (a && b) as usize;
            union += (a || b) as usize;
        }
    }
    inter as f64 / union as f64
}

/// The fixtures' masks come from pybullet's TinyRenderer, an independent rasterizer, drawn with
/// the same exact pinhole as the keypoints' `projected_location`. With every joint the frame
/// lists (the finger opening too), our render matches them to IoU >= 0.99 with no offset, and
/// a one-row or one-column shift either way matches worse.
#[test]
fn ground_truth_silhouettes_match_the_independent_renderer() {
    let (model, _) = panda();
    let meshes = load_visual_meshes(&model).unwrap();
    let cam = intrinsics();
    let mut r =
        SilhouetteRenderer::new(context(), &model, &meshes, cam.width, cam.height, 1).unwrap();
    let mut out = vec![RenderOutput::new(cam.width, cam.height)];
    for path in fixture_frames() {
        let frame = read_frame(&path).unwrap();
        let (q, pose) = truth(&frame, &model);
        let held: Vec<f64> = model
            .held_joints()
            .iter()
            .map(|h| frame.joint(&h.name).unwrap())
            .collect();
        let mask = image::open(frame.mask_path()).unwrap().to_luma8();
        for (held, bound) in [(&held[..], 0.99), (&[][..], 0.95)] {
            r.render(
                &cam,
                &[Hypothesis::new(&q, pose).with_held(held)],
                &mut out,
                Readback::Silhouette,
            )
            .unwrap();
            let exact = iou(&out[0], &mask, 0, 0);
            assert!(
                exact >= bound,
                "{} (fingers {held:?}): IoU {exact:.4}",
                path.display()
            );
            if !held.is_empty() {
                for (dx, dy) in [(0, -1), (0, 1), (-1, 0), (1, 0)] {
                    let shifted = iou(&out[0], &mask, dx, dy);
                    assert!(
                        shifted < exact,
                        "{}: shift ({dx}, {dy}) fits better ({shifted:.4} vs {exact:.4})",
                        path.display()
                    );
                }
            }
        }
        // The frame's own finger opening fits at least as well as the default one (the last
        // render above).
        let default_opening = iou(&out[0], &mask, 0, 0);
        r.render(
            &cam,
            &[Hypothesis::new(&q, pose).with_held(&held)],
            &mut out,
            Readback::Silhouette,
        )
        .unwrap();
        assert!(
            iou(&out[0], &mask, 0, 0) >= default_opening,
            "{}",
            path.display()
        );
    }
}

#[test]
fn depth_matches_fk_at_keypoints_inside_the_silhouette() {
    let (model, map) = panda();
    let links = map.link_indices(&model).unwrap();
    let meshes = load_visual_meshes(&model).unwrap();
    let cam = intrinsics();
    let mut r =
        SilhouetteRenderer::new(context(), &model, &meshes, cam.width, cam.height, 1).unwrap();
    let mut out = vec![RenderOutput::new(cam.width, cam.height)];
    let mut data = KinematicsData::new(&model);
    let mut checked = 0;
    for path in fixture_frames() {
        let frame = read_frame(&path).unwrap();
        let (q, pose) = truth(&frame, &model);
        r.render(
            &cam,
            &[Hypothesis {
                joints: &q,
                held: &[],
                camera_from_base: pose,
            }],
            &mut out,
            Readback::All,
        )
        .unwrap();
        forward_kinematics(&model, &mut data, &q).unwrap();
        for &l in &links {
            let p = pose * data.link_origin(l);
            let px = cam.project(&p);
            let (x, y) = (px.x.round() as i64, px.y.round() as i64);
            if x < 0 || y < 0 || x >= cam.width as i64 || y >= cam.height as i64 {
                continue;
            }
            let i = (y as u32 * cam.width + x as u32) as usize;
            // Only where the keypoint's own link (or its parent, which meets it at the joint)
            // is what the pixel shows; elsewhere another link occludes the joint centre.
            let shown = out[0].link[i] as usize;
            if shown == 0 || (shown - 1 != l && Some(shown - 1) != model.links()[l].parent) {
                continue;
            }
            // The visible surface belongs to the shown link, so it is no farther from the joint
            // centre than that link's farthest vertex; and it is in front of the centre.
            let d = out[0].depth_m[i] as f64;
            let k_in_link = data.base_from_link[shown - 1].inverse() * data.link_origin(l);
            let reach = meshes[shown - 1]
                .positions
                .iter()
                .map(|v| {
                    (nalgebra::Point3::new(v[0] as f64, v[1] as f64, v[2] as f64) - k_in_link)
                        .norm()
                })
                .fold(0.0, f64::max);
            assert!(
                d <= p.z + 1e-3 && d >= p.z - reach,
                "{}: depth {d} vs keypoint {} (reach {reach})",
                path.display(),
                p.z
            );
            // The surface point maps back to the same depth.
            let link = out[0].link[i] as usize - 1;
            let sp = out[0].point_in_link[i];
            let back = pose
                * data.base_from_link[link]
                * nalgebra::Point3::new(sp[0] as f64, sp[1] as f64, sp[2] as f64);
            assert!(
                (back.z - d).abs() < 2e-3,
                "surface point depth {} vs {d}",
                back.z
            );
            checked += 1;
        }
    }
    assert!(checked >= 6, "only {checked} keypoints checked");
}

#[test]
fn a_batch_equals_single_renders_pixel_for_pixel() {
    let (model, _) = panda();
    let meshes = edmpose_render::simplify_meshes(&load_visual_meshes(&model).unwrap(), 0.2);
    let cam = intrinsics().scaled(320, 240);
    let frames: Vec<_> = fixture_frames()
        .iter()
        .map(|p| truth(&read_frame(p).unwrap(), &model))
        .collect();
    let mut r = SilhouetteRenderer::new(context(), &model, &meshes, 320, 240, 4).unwrap();
    let mut hyps: Vec<Hypothesis> = frames
        .iter()
        .map(|(q, p)| Hypothesis {
            joints: q,
            held: &[],
            camera_from_base: *p,
        })
        .collect();
    hyps.push(hyps[0]);
    let mut batch: Vec<RenderOutput> = (0..4).map(|_| RenderOutput::new(320, 240)).collect();
    r.render(&cam, &hyps, &mut batch, Readback::All).unwrap();
    for (h, b) in hyps.iter().zip(&batch) {
        let mut single = vec![RenderOutput::new(320, 240)];
        r.render(&cam, std::slice::from_ref(h), &mut single, Readback::All)
            .unwrap();
        assert_eq!(single[0].link, b.link);
        assert_eq!(single[0].depth_m, b.depth_m);
        // The link-only pipeline draws the same silhouette.
        let mut mask_only = vec![RenderOutput::new(320, 240)];
        r.render(
            &cam,
            std::slice::from_ref(h),
            &mut mask_only,
            Readback::Silhouette,
        )
        .unwrap();
        assert_eq!(mask_only[0].link, b.link);
        assert!(b.area() > 500);
    }
}

/// The refinement's simplified meshes (15 % of the triangles) against the full meshes, at the
/// refinement's 320×240 on the fixture frames.
#[test]
fn simplified_meshes_stay_within_a_pixel_of_the_full_meshes() {
    use edmpose_render::metrics::{boundary_distance, iou};
    let (model, _) = panda();
    let full = load_visual_meshes(&model).unwrap();
    let lod = edmpose_render::simplify_meshes(&full, 0.15);
    let tris: usize = lod.iter().map(|m| m.triangle_count()).sum();
    assert!(tris < 25_000, "{tris} triangles");
    let cam = intrinsics().scaled(320, 240);
    let mut rf = SilhouetteRenderer::new(context(), &model, &full, 320, 240, 1).unwrap();
    let mut rl = SilhouetteRenderer::new(context(), &model, &lod, 320, 240, 1).unwrap();
    let mut a = vec![RenderOutput::new(320, 240)];
    let mut b = vec![RenderOutput::new(320, 240)];
    for path in fixture_frames() {
        let (q, pose) = truth(&read_frame(&path).unwrap(), &model);
        let h = [Hypothesis {
            joints: &q,
            held: &[],
            camera_from_base: pose,
        }];
        rf.render(&cam, &h, &mut a, Readback::Depth).unwrap();
        rl.render(&cam, &h, &mut b, Readback::Depth).unwrap();
        let ma: Vec<bool> = a[0].link.iter().map(|&l| l != 0).collect();
        let mb: Vec<bool> = b[0].link.iter().map(|&l| l != 0).collect();
        let i = iou(&ma, &mb);
        let (mean, max) = boundary_distance(&ma, &mb, 320, 240);
        assert!(
            i > 0.97 && mean < 0.5 && max <= 3.0,
            "{}: IoU {i:.4}, boundary mean {mean:.2} max {max:.2} px",
            path.display()
        );
    }
}

/// The CPU rasterizer against the wgpu pipeline at the refinement's resolution: the same
/// silhouette (all but pixel centres on an outline), the same link per pixel, depth and surface
/// point to float precision, also with the camera inside the arm (near-plane clipping).
#[test]
fn the_cpu_rasterizer_draws_what_the_gpu_draws() {
    let (model, _) = panda();
    let meshes = edmpose_render::simplify_meshes(&load_visual_meshes(&model).unwrap(), 0.15);
    let cam = intrinsics().scaled(320, 240);
    let mut gpu = SilhouetteRenderer::new(context(), &model, &meshes, 320, 240, 4).unwrap();
    let mut cpu = cpu_front(&model, &meshes, 4, 0);
    assert!(cpu.is_cpu() && !gpu.is_cpu());
    assert_eq!(cpu.triangle_count(), gpu.triangle_count());
    let mut poses: Vec<(Vec<f64>, Isometry3<f64>)> = fixture_frames()
        .iter()
        .map(|p| truth(&read_frame(p).unwrap(), &model))
        .collect();
    // The camera 0.3 m from the base, looking at it: the arm crosses the near plane.
    let (q, _) = poses[0].clone();
    let close = Isometry3::look_at_rh(
        &nalgebra::Point3::new(0.3, 0.0, 0.4),
        &nalgebra::Point3::new(0.0, 0.0, 0.4),
        &nalgebra::Vector3::z(),
    );
    // look_at_rh looks down −z; the pinhole looks down +z.
    let flip = Isometry3::rotation(nalgebra::Vector3::new(0.0, std::f64::consts::PI, 0.0));
    poses.push((q, flip * close));
    let hyps: Vec<Hypothesis> = poses
        .iter()
        .map(|(q, p)| Hypothesis {
            joints: q,
            held: &[],
            camera_from_base: *p,
        })
        .collect();
    let mut a: Vec<RenderOutput> = (0..4).map(|_| RenderOutput::new(320, 240)).collect();
    let mut b: Vec<RenderOutput> = (0..4).map(|_| RenderOutput::new(320, 240)).collect();
    gpu.render(&cam, &hyps, &mut a, Readback::All).unwrap();
    cpu.render(&cam, &hyps, &mut b, Readback::All).unwrap();
    for (k, (g, c)) in a.iter().zip(&b).enumerate() {
        let n = g.link.len();
        let differ = (0..n).filter(|&i| g.link[i] != c.link[i]).count();
        let area = g.area().max(1);
        assert!(g.area() > 500, "hypothesis {k}: GPU area {}", g.area());
        assert!(
            (differ as f64) < 0.01 * area as f64 + 3.0,
            "hypothesis {k}: {differ} of {area} robot pixels differ"
        );
        // Depth and surface point agree to float precision except at pixel centres on an
        // edge inside the silhouette (a crease, where a rule-dependent triangle wins).
        let (mut depth_off, mut point_off) = (0usize, 0usize);
        for i in (0..n).filter(|&i| g.link[i] != 0 && g.link[i] == c.link[i]) {
            if (g.depth_m[i] - c.depth_m[i]).abs() > 1e-3 {
                depth_off += 1;
                continue;
            }
            let d = (0..3)
                .map(|j| (g.point_in_link[i][j] - c.point_in_link[i][j]).powi(2))
                .sum::<f32>()
                .sqrt();
            if d > 2e-3 {
                point_off += 1;
            }
        }
        eprintln!("hypothesis {k}: {differ} link, {depth_off} depth, {point_off} point of {area}");
        assert!(
            (depth_off as f64) < 0.005 * area as f64 + 3.0,
            "hypothesis {k}: depth differs at {depth_off} of {area} pixels"
        );
        assert!(
            (point_off as f64) < 0.005 * area as f64 + 3.0,
            "hypothesis {k}: surface point differs at {point_off} of {area} pixels"
        );
    }
    // The link-only readback draws the same silhouette and leaves depth untouched.
    let mut s: Vec<RenderOutput> = (0..1).map(|_| RenderOutput::new(320, 240)).collect();
    cpu.render(&cam, &hyps[..1], &mut s, Readback::Silhouette)
        .unwrap();
    assert_eq!(s[0].link, b[0].link);
    assert!(s[0].depth_m.iter().all(|&d| d == 0.0));
    // The size and batch checks are the GPU path's.
    assert!(cpu
        .render(&intrinsics(), &hyps[..1], &mut s, Readback::All)
        .is_err());
}

/// The CPU rasterizer behind the front, 320×240, batches of `batch`, on `threads` threads
/// (0: one per core).
fn cpu_front(
    model: &RobotModel,
    meshes: &[edmpose_robot::LinkMesh],
    batch: u32,
    threads: usize,
) -> SilhouetteRenderer {
    let backend = edmpose_render::RenderBackend::Cpu { threads };
    SilhouetteRenderer::with_backend(backend, model, meshes, 320, 240, batch).unwrap()
}

/// The rendered targets of two outputs, bit for bit: link, depth and surface point.
fn same_bits(a: &RenderOutput, b: &RenderOutput) -> bool {
    a.link == b.link
        && a.depth_m
            .iter()
            .zip(&b.depth_m)
            .all(|(x, y)| x.to_bits() == y.to_bits())
        && a.point_in_link
            .iter()
            .zip(&b.point_in_link)
            .all(|(x, y)| (0..3).all(|k| x[k].to_bits() == y[k].to_bits()))
}

/// A batch whose hypotheses move only part of the arm (the hand's turn and the fingers, or
/// everything from the elbow on) is rendered as a layer of the still links plus the moving
/// ones; that equals rendering each hypothesis alone (a full render), bit for bit in every
/// target, in the refinement's view and in a 4.5× zoomed view of the hand, on every fixture.
/// The tally says which path each render took, so the test fails if layering stops happening
/// as well as if it draws anything differently.
#[test]
fn layered_renders_equal_full_renders_pixel_for_pixel() {
    use edmpose_render::RenderTally;
    let (model, _) = panda();
    let meshes = edmpose_render::simplify_meshes(&load_visual_meshes(&model).unwrap(), 0.15);
    let mut cpu = cpu_front(&model, &meshes, 8, 0);
    // Singles only, so never a layer: every render full.
    let mut full = cpu_front(&model, &meshes, 8, 0);
    let cam = intrinsics().scaled(320, 240);
    let mut data = KinematicsData::new(&model);
    let fingers = model.held_joints()[0].limits;
    let mut changed = 0;
    for path in fixture_frames() {
        let (q, pose) = truth(&read_frame(&path).unwrap(), &model);
        forward_kinematics(&model, &mut data, &q).unwrap();
        let tip = cam.project(&(pose * data.link_origin(model.tip_link())));
        let s = 4.5;
        let zoom = PinholeIntrinsics {
            fx: cam.fx * s,
            fy: cam.fy * s,
            cx: s * (cam.cx - tip.x) + 160.0,
            cy: s * (cam.cy - tip.y) + 120.0,
            ..cam
        };
        let j7 = model.joints()[6].limits;
        let j4 = model.joints()[3].limits;
        let hand: Vec<(Vec<f64>, f64)> = (0..6)
            .map(|k| {
                let mut t = q.clone();
                t[6] = j7.clamp(q[6] + 0.6 * k as f64 - 1.5);
                (
                    t,
                    fingers.lower_rad + (fingers.upper_rad - fingers.lower_rad) * k as f64 / 5.0,
                )
            })
            .collect();
        let elbow: Vec<(Vec<f64>, f64)> = (0..4)
            .map(|k| {
                let mut t = q.clone();
                t[3] = j4.clamp(q[3] + 0.15 * k as f64);
                t[5] += 0.1 * k as f64;
                (t, 0.02)
            })
            .collect();
        for (view, batch) in [(&cam, &hand), (&zoom, &hand), (&cam, &elbow)] {
            let held: Vec<[f64; 1]> = batch.iter().map(|(_, f)| [*f]).collect();
            let hyps: Vec<Hypothesis> = batch
                .iter()
                .zip(&held)
                .map(|((t, _), h)| Hypothesis::new(t, pose).with_held(h))
                .collect();
            let n = hyps.len();
            let mut layered: Vec<RenderOutput> =
                (0..n).map(|_| RenderOutput::new(320, 240)).collect();
            let before = cpu.tally();
            cpu.render(view, &hyps, &mut layered, Readback::All)
                .unwrap();
            let after = cpu.tally();
            assert_eq!(
                (after.partial - before.partial, after.full - before.full),
                (n as u64, 0),
                "{}: the batch was not layered",
                path.display()
            );
            assert!(after.pixels - before.pixels < (n as u64 + 1) * 320 * 240);
            // The layer is kept for the next batch holding the same links still: the batch
            // again, now over the kept layer (no new layer: only the moving links' pixels).
            let mut again: Vec<RenderOutput> =
                (0..n).map(|_| RenderOutput::new(320, 240)).collect();
            cpu.render(view, &hyps, &mut again, Readback::All).unwrap();
            let reused = cpu.tally();
            assert_eq!(reused.partial - after.partial, n as u64);
            assert!(reused.pixels - after.pixels < after.pixels - before.pixels);
            for (k, h) in hyps.iter().enumerate() {
                let mut single = [RenderOutput::new(320, 240)];
                let t0: RenderTally = full.tally();
                full.render(view, std::slice::from_ref(h), &mut single, Readback::All)
                    .unwrap();
                assert_eq!(full.tally().full - t0.full, 1);
                assert!(
                    same_bits(&again[k], &single[0]),
                    "{} hypothesis {k}: the render over the kept layer differs",
                    path.display()
                );
                assert!(single[0].area() > 1000, "{}: nothing drawn", path.display());
                assert!(
                    same_bits(&layered[k], &single[0]),
                    "{} hypothesis {k}: the layered render differs from the full one",
                    path.display()
                );
            }
            changed += usize::from(layered[0].link != layered[n - 1].link);
        }
    }
    // The batches do move something on screen (the comparison is not of identical images).
    assert_eq!(changed, 3 * fixture_frames().len());
}

/// Skipping the back faces of closed parts changes no link id: the fixtures' ground truth
/// and perturbed poses rendered with and without it (the refinement's simplified meshes at
/// 320×240, the full meshes at the image's 640×480, and 4.5× zoomed views of the hand and
/// of the base) have the same link at every pixel; where a front and a back face meet (a
/// silhouette edge) and tie in depth to rounding, either may win, so the depth and surface
/// point may differ there by rounding (≤ 1e-4 of the depth, ≤ 1 mm), at no more than 0.1 %
/// of the drawn pixels (measured: one pixel in some renders). And the culling happens where a
/// part is closed: all of the Panda's links 1 and 2 and its fingers, the closed shells of its
/// other links (parts with holes, e.g. where a link meets the next, keep their back faces;
/// link 6 has none closed), every UR5 link with a mesh.
#[test]
fn back_face_culling_changes_no_pixel() {
    let (panda_model, _) = panda();
    let panda_frames = fixture_frames();
    // The simplification closes the small seams of links 3 and 4's main shells.
    let lod = [
        "panda_link0",
        "panda_link1",
        "panda_link2",
        "panda_link3",
        "panda_link4",
        "panda_link5",
        "panda_link7",
        "panda_hand",
        "panda_leftfinger",
        "panda_rightfinger",
    ];
    let full = [
        "panda_link0",
        "panda_link1",
        "panda_link2",
        "panda_link5",
        "panda_link7",
        "panda_hand",
        "panda_leftfinger",
        "panda_rightfinger",
    ];
    let whole = [
        "panda_link1",
        "panda_link2",
        "panda_leftfinger",
        "panda_rightfinger",
    ];
    assert_culling_changes_nothing(
        &panda_model,
        &panda_frames,
        &intrinsics(),
        [&lod, &full],
        &whole,
    );
    let urdf = root().join("assets/ur5/ur5.urdf");
    let map = KeypointMap::read_file(&KeypointMap::default_path_for(&urdf)).unwrap();
    let ur5 = RobotModel::from_urdf_file(&urdf, &map.chain_spec()).unwrap();
    let dir = root().join("tests/fixtures/ur5");
    let ur5_intrinsics = intrinsics_of("ur5");
    let ur5_frames: Vec<PathBuf> = edmpose_dataset::list_frames(&dir).unwrap();
    let meshes = load_visual_meshes(&ur5).unwrap();
    let with_mesh: Vec<&str> = ur5
        .links()
        .iter()
        .enumerate()
        .filter(|(l, _)| meshes.iter().any(|m| m.link == *l && !m.indices.is_empty()))
        .map(|(_, link)| link.name.as_str())
        .collect();
    assert!(with_mesh.len() >= 6, "{with_mesh:?}");
    assert_culling_changes_nothing(
        &ur5,
        &ur5_frames,
        &ur5_intrinsics,
        [&with_mesh, &with_mesh],
        &with_mesh,
    );
}

fn assert_culling_changes_nothing(
    model: &RobotModel,
    frames: &[PathBuf],
    intrinsics: &PinholeIntrinsics,
    closed: [&[&str]; 2],
    whole: &[&str],
) {
    use edmpose_render::CpuRasterizer;
    let full_meshes = load_visual_meshes(model).unwrap();
    let lod = edmpose_render::simplify_meshes(&full_meshes, 0.15);
    let mut data = KinematicsData::new(model);
    let mut compared = 0;
    assert!(!frames.is_empty());
    for (meshes, w, h, closed) in [
        (&lod, 320u32, 240u32, closed[0]),
        (&full_meshes, 640, 480, closed[1]),
    ] {
        let build = |cull| CpuRasterizer::with_options(model, meshes, w, h, 4, 1, cull).unwrap();
        let (mut culled, mut plain) = (build(true), build(false));
        let culled_links: Vec<(&str, f64)> = culled
            .culled_links()
            .map(|(l, f)| (model.links()[l].name.as_str(), f))
            .collect();
        let names: Vec<&str> = culled_links.iter().map(|&(l, _)| l).collect();
        assert_eq!(names, closed, "the links culled at {w}×{h}");
        for (l, f) in &culled_links {
            assert!(*f > 0.0 && *f <= 1.0, "{l}: {f}");
            assert_eq!(*f == 1.0, whole.contains(l), "{l} wholly closed: {f}");
        }
        assert_eq!(plain.culled_links().count(), 0);
        for path in frames {
            let (q, pose) = truth(&read_frame(path).unwrap(), model);
            let cam = intrinsics.scaled(w, h);
            forward_kinematics(model, &mut data, &q).unwrap();
            let zoom_on = |p: nalgebra::Point3<f64>| {
                let c = cam.project(&(pose * p));
                let s = 4.5;
                PinholeIntrinsics {
                    fx: cam.fx * s,
                    fy: cam.fy * s,
                    cx: s * (cam.cx - c.x) + 0.5 * w as f64,
                    cy: s * (cam.cy - c.y) + 0.5 * h as f64,
                    ..cam
                }
            };
            let views = [
                cam,
                zoom_on(data.link_origin(model.tip_link())),
                zoom_on(data.link_origin(0)),
            ];
            let poses: Vec<Vec<f64>> = (0..4)
                .map(|k| {
                    q.iter()
                        .zip(model.joints())
                        .map(|(v, j)| j.limits.clamp(v + 0.07 * k as f64))
                        .collect()
                })
                .collect();
            let held: Vec<f64> = model
                .held_joints()
                .iter()
                .map(|h| 0.5 * (h.limits.lower_rad + h.limits.upper_rad))
                .collect();
            let hyps: Vec<Hypothesis> = poses
                .iter()
                .map(|t| Hypothesis::new(t, pose).with_held(&held))
                .collect();
            for view in &views {
                for readback in [Readback::All, Readback::Silhouette] {
                    let blank = || (0..4).map(|_| RenderOutput::new(w, h)).collect::<Vec<_>>();
                    let (mut a, mut b) = (blank(), blank());
                    culled.render(view, &hyps, &mut a, readback).unwrap();
                    plain.render(view, &hyps, &mut b, readback).unwrap();
                    for k in 0..4 {
                        let what = format!(
                            "{} {w}×{h} {readback:?} {view:?} hypothesis {k}",
                            path.display()
                        );
                        assert!(a[k].area() > 200, "{what}: nothing drawn");
                        assert_eq!(a[k].link, b[k].link, "{what}: culling changed a link");
                        // Where a front and a back face meet (a silhouette edge) the two tie
                        // in depth to rounding, and either may win: the same point.
                        let mut ties = 0;
                        for i in 0..a[k].link.len() {
                            let (da, db) = (a[k].depth_m[i], b[k].depth_m[i]);
                            let (pa, pb) = (a[k].point_in_link[i], b[k].point_in_link[i]);
                            if da.to_bits() != db.to_bits() || pa != pb {
                                ties += 1;
                                assert!(
                                    (da - db).abs() <= 1e-4 * da
                                        && (0..3).all(|c| (pa[c] - pb[c]).abs() <= 1e-3),
                                    "{what}: culling moved pixel {i}: {da} vs {db}, {pa:?} vs {pb:?}"
                                );
                            }
                        }
                        assert!(ties * 1000 <= a[k].area().max(1), "{what}: {ties} ties");
                        compared += 1;
                    }
                }
            }
        }
    }
    assert_eq!(compared, 2 * frames.len() * 3 * 2 * 4);
}

/// A render split over threads (whole hypotheses per thread, the rest in bands of rows, one
/// per thread) equals the same render on one thread, bit for bit in every target: single
/// renders and batches of 2, 3 and 5, where every link moves (full renders) and where only the
/// hand does (layered, the layer itself banded), in the refinement's view and 4.5× zoomed
/// views of the hand and the base (where most links are off the image and a band may hold
/// none of the robot), every readback, on every fixture. The tally says that bands were drawn,
/// so the test fails if splitting stops happening as well as if it draws anything differently.
#[test]
fn threads_and_bands_change_no_pixel() {
    use edmpose_render::CpuRasterizer;
    let (model, _) = panda();
    let meshes = edmpose_render::simplify_meshes(&load_visual_meshes(&model).unwrap(), 0.15);
    let build = |threads| CpuRasterizer::with_options(&model, &meshes, 320, 240, 8, threads, true);
    let mut one = build(1).unwrap();
    let mut split: Vec<CpuRasterizer> = [2, 3].map(|t| build(t).unwrap()).into();
    assert_eq!(
        (one.threads(), split[0].threads(), split[1].threads()),
        (1, 2, 3)
    );
    let cam = intrinsics().scaled(320, 240);
    let mut data = KinematicsData::new(&model);
    let mut compared = 0;
    for path in fixture_frames() {
        let (q, pose) = truth(&read_frame(&path).unwrap(), &model);
        forward_kinematics(&model, &mut data, &q).unwrap();
        let zoom_on = |p: nalgebra::Point3<f64>| {
            let c = cam.project(&(pose * p));
            PinholeIntrinsics {
                fx: cam.fx * 4.5,
                fy: cam.fy * 4.5,
                cx: 4.5 * (cam.cx - c.x) + 160.0,
                cy: 4.5 * (cam.cy - c.y) + 120.0,
                ..cam
            }
        };
        let views = [
            cam,
            zoom_on(data.link_origin(model.tip_link())),
            zoom_on(data.link_origin(0)),
        ];
        // Every link moves (the base turns) or only the hand does (joint 7).
        for joint in [0, 6] {
            let poses: Vec<Vec<f64>> = (0..5)
                .map(|k| {
                    let mut t = q.clone();
                    let l = model.joints()[joint].limits;
                    t[joint] = l.clamp(q[joint] + if joint == 0 { 0.02 } else { 0.5 } * k as f64);
                    t
                })
                .collect();
            let held = [0.02];
            let hyps: Vec<Hypothesis> = poses
                .iter()
                .map(|t| Hypothesis::new(t, pose).with_held(&held))
                .collect();
            for view in &views {
                for readback in [Readback::All, Readback::Silhouette, Readback::Coverage] {
                    for n in [1, 2, 3, 5] {
                        let blank = || {
                            (0..n)
                                .map(|_| RenderOutput::new(320, 240))
                                .collect::<Vec<_>>()
                        };
                        let mut want = blank();
                        one.render(view, &hyps[..n], &mut want, readback).unwrap();
                        for r in &mut split {
                            let mut got = blank();
                            r.render(view, &hyps[..n], &mut got, readback).unwrap();
                            for k in 0..n {
                                let what = format!(
                                    "{} joint {joint} {readback:?} batch of {n} on {} threads, \
                                     hypothesis {k}, view {view:?}",
                                    path.display(),
                                    r.threads()
                                );
                                assert!(same_bits(&got[k], &want[k]), "{what}: differs");
                                compared += 1;
                            }
                        }
                        if *view == cam {
                            assert!(want[0].area() > 1000, "{}: nothing drawn", path.display());
                        }
                    }
                }
            }
        }
    }
    assert_eq!(
        compared,
        fixture_frames().len() * 2 * 3 * 3 * (1 + 2 + 3 + 5) * 2
    );
    // One thread never bands; two and three threads band the singles, the odd batches'
    // last hypotheses (two threads: batches of 3 and 5) and the layers.
    assert_eq!(one.tally().banded, 0);
    for r in &split {
        assert!(r.tally().banded > 0, "{} threads drew no band", r.threads());
    }
}

/// An output whose buffers were resized by hand (its fields are public) is refused with an
/// error naming the sizes, by both the CPU rasterizer (which writes through pointers and must
/// not write past them) and the front.
#[test]
fn outputs_with_short_buffers_are_refused() {
    use edmpose_render::{CpuRasterizer, RenderError};
    let (model, _) = panda();
    let meshes = edmpose_render::simplify_meshes(&load_visual_meshes(&model).unwrap(), 0.15);
    let mut cpu = CpuRasterizer::with_options(&model, &meshes, 320, 240, 2, 2, true).unwrap();
    let mut front = cpu_front(&model, &meshes, 2, 2);
    let (q, pose) = truth(&read_frame(&fixture_frames()[0]).unwrap(), &model);
    let hyps = [Hypothesis::new(&q, pose)];
    let cam = intrinsics().scaled(320, 240);
    for cut in 0..3 {
        let mut out = [RenderOutput::new(320, 240)];
        match cut {
            0 => out[0].link.truncate(100),
            1 => out[0].depth_m.pop().map(drop).unwrap(),
            _ => out[0].point_in_link.clear(),
        }
        for err in [
            cpu.render(&cam, &hyps, &mut out, Readback::All)
                .unwrap_err(),
            front
                .render(&cam, &hyps, &mut out, Readback::Coverage)
                .unwrap_err(),
        ] {
            assert!(
                matches!(
                    err,
                    RenderError::OutputBuffers {
                        expected: 76800,
                        ..
                    }
                ),
                "{err}"
            );
            assert!(err.to_string().contains("76800"), "{err}");
        }
    }
}
