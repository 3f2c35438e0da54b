//! The CPU rasterizer: the same projection, depth test and outputs as the wgpu pipeline, into
//! buffers sized once, a batch spread over the machine's cores. It allocates nothing per call,
//! needs no GPU driver, and is deterministic bit for bit on one machine (each hypothesis is
//! rendered whole by one thread).
//!
//! Rules it shares with `shaders/silhouette.wgsl`: pixel `(x, y)` samples the projected
//! location `(u, v) = (x, y)` (DREAM's pinhole, pixel centres at integers); triangles are
//! clipped at the near plane, fragments beyond the far plane dropped; the nearest fragment wins
//! (strictly nearer replaces, so among equal depths the first drawn stays, as with
//! `CompareFunction::Less`); depth and surface point are interpolated perspective-correctly.
//! Coverage on a shared edge is inclusive (no top-left rule): a pixel centre exactly on an
//! edge is covered by both triangles, and the depth test picks one; silhouettes differ from the
//! GPU's only where a centre lies exactly on the silhouette's outline.

use std::sync::{Arc, Condvar, Mutex};

use edmpose_geometry::PinholeIntrinsics;
use edmpose_robot::{forward_kinematics, KinematicsData, LinkMesh, RobotModel};

use crate::renderer::{check_call, Hypothesis, MergedMesh, Readback, RenderOutput, FAR_M, NEAR_M};
use crate::RenderError;

/// A camera-frame vertex and its position in its link's frame.
#[derive(Debug, Clone, Copy, Default)]
struct ClipVertex {
    camera: [f32; 3],
    link: [f32; 3],
}

/// What every thread reads: the robot and its merged mesh.
#[derive(Debug)]
struct Mesh {
    model: RobotModel,
    num_links: usize,
    /// Per vertex: position in its link's frame and the link.
    positions: Vec<[f32; 3]>,
    vertex_link: Vec<u32>,
    indices: Vec<u32>,
    width: u32,
    height: u32,
}

/// One thread's per-render scratch, sized once: the kinematics, `camera_from_link` per link
/// (row-major 3×4), the camera-frame vertices and their projections, the depth buffer (1/z;
/// larger is nearer).
#[derive(Debug)]
struct Lane {
    data: KinematicsData,
    camera_from_link: Vec<[f32; 12]>,
    camera: Vec<[f32; 3]>,
    /// Per vertex in front of the near plane: `(u, v, 1/z)`, computed once per render rather
    /// than once per triangle that uses the vertex (the same arithmetic, so the same bits).
    screen: Vec<[f32; 3]>,
    inv_depth: Vec<f32>,
}

/// The robot's triangles rasterized on the CPU; built once per robot, resolution and batch
/// capacity. A batch is split over the calling thread and persistent helper threads (one per
/// further core, at most `max_batch − 1`), each hypothesis rendered whole by one thread, so the
/// output does not depend on the split.
#[derive(Debug)]
pub struct CpuRasterizer {
    mesh: Arc<Mesh>,
    lane: Lane,
    helpers: Vec<Helper>,
    max_batch: u32,
}

impl CpuRasterizer {
    /// Meshes (one per link of `model`, link frame) for `width × height` images, up to
    /// `max_batch` hypotheses per call, on as many threads as the machine has cores (at most
    /// `max_batch`, and 8).
    pub fn new(
        model: &RobotModel,
        meshes: &[LinkMesh],
        width: u32,
        height: u32,
        max_batch: u32,
    ) -> Result<Self, RenderError> {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self::with_threads(model, meshes, width, height, max_batch, cores)
    }

    /// [`Self::new`] on exactly `threads` threads (the caller's and `threads − 1` helpers;
    /// capped at `max_batch`): 1 renders everything on the calling thread.
    pub fn with_threads(
        model: &RobotModel,
        meshes: &[LinkMesh],
        width: u32,
        height: u32,
        max_batch: u32,
        threads: usize,
    ) -> Result<Self, RenderError> {
        let MergedMesh {
            positions,
            links: vertex_link,
            indices,
        } = MergedMesh::new(meshes)?;
        let mesh = Arc::new(Mesh {
            model: model.clone(),
            num_links: model.links().len(),
            positions,
            vertex_link,
            indices,
            width,
            height,
        });
        let helpers = (1..threads.clamp(1, 8).min(max_batch.max(1) as usize))
            .map(|k| Helper::spawn(Arc::clone(&mesh), k))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            lane: Lane::new(&mesh),
            mesh,
            helpers,
            max_batch,
        })
    }

    pub fn size(&self) -> (u32, u32) {
        (self.mesh.width, self.mesh.height)
    }

    pub fn max_batch(&self) -> u32 {
        self.max_batch
    }

    pub fn triangle_count(&self) -> usize {
        self.mesh.indices.len() / 3
    }

    /// Threads a batch is spread over (the caller's included).
    pub fn threads(&self) -> usize {
        1 + self.helpers.len()
    }

    /// Render `hypotheses` into `outputs`; the contract of [`crate::SilhouetteRenderer::render`].
    pub fn render(
        &mut self,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RenderError> {
        check_call(intrinsics, self.size(), self.max_batch, hypotheses, outputs)?;
        let n = hypotheses.len();
        let lanes = (1 + self.helpers.len()).min(n);
        if lanes <= 1 {
            return self
                .lane
                .render_all(&self.mesh, intrinsics, hypotheses, outputs, readback);
        }
        // Contiguous chunks: the first for this thread, the others for the helpers. The
        // helpers read the hypotheses and write their outputs through raw pointers, so this
        // call must not return (nor unwind) before every one of them is done: `Dispatched`
        // waits for them when dropped.
        let chunk = n.div_ceil(lanes);
        let (mine, theirs) = hypotheses.split_at(chunk);
        let (my_outputs, their_outputs) = outputs.split_at_mut(chunk);
        let mut dispatched = Dispatched {
            helpers: &self.helpers[..0],
            first_error: None,
        };
        let used = theirs.len().div_ceil(chunk);
        for (k, (hyps, outs)) in theirs
            .chunks(chunk)
            .zip(their_outputs.chunks_mut(chunk))
            .enumerate()
        {
            self.helpers[k].start(Job {
                intrinsics: *intrinsics,
                hypotheses: hyps.as_ptr().cast(),
                outputs: outs.as_mut_ptr(),
                len: hyps.len(),
                readback,
            });
            dispatched.helpers = &self.helpers[..=k];
        }
        debug_assert_eq!(dispatched.helpers.len(), used);
        let own = self
            .lane
            .render_all(&self.mesh, intrinsics, mine, my_outputs, readback);
        let theirs = dispatched.wait();
        own.and(theirs)
    }
}

impl Lane {
    fn new(mesh: &Mesh) -> Self {
        Self {
            data: KinematicsData::new(&mesh.model),
            camera_from_link: vec![[0.0; 12]; mesh.num_links],
            camera: vec![[0.0; 3]; mesh.positions.len()],
            screen: vec![[0.0; 3]; mesh.positions.len()],
            inv_depth: vec![0.0; (mesh.width * mesh.height) as usize],
        }
    }

    fn render_all(
        &mut self,
        mesh: &Mesh,
        intrinsics: &PinholeIntrinsics,
        hypotheses: &[Hypothesis],
        outputs: &mut [RenderOutput],
        readback: Readback,
    ) -> Result<(), RenderError> {
        for (hyp, out) in hypotheses.iter().zip(outputs.iter_mut()) {
            self.render_one(mesh, intrinsics, hyp, out, readback)?;
        }
        Ok(())
    }

    fn render_one(
        &mut self,
        mesh: &Mesh,
        intrinsics: &PinholeIntrinsics,
        hyp: &Hypothesis,
        out: &mut RenderOutput,
        readback: Readback,
    ) -> Result<(), RenderError> {
        self.data.set_held(&mesh.model, hyp.held)?;
        forward_kinematics(&mesh.model, &mut self.data, hyp.joints)?;
        // The same f64 → f32 boundary as the GPU path: camera_from_link in f32.
        for l in 0..mesh.num_links {
            let m = (hyp.camera_from_base * self.data.base_from_link[l]).to_homogeneous();
            let t = &mut self.camera_from_link[l];
            for r in 0..3 {
                for c in 0..4 {
                    t[r * 4 + c] = m[(r, c)] as f32;
                }
            }
        }
        let (fx, fy, cx, cy) = (
            intrinsics.fx as f32,
            intrinsics.fy as f32,
            intrinsics.cx as f32,
            intrinsics.cy as f32,
        );
        for (((cam, scr), p), &l) in self
            .camera
            .iter_mut()
            .zip(self.screen.iter_mut())
            .zip(&mesh.positions)
            .zip(&mesh.vertex_link)
        {
            let t = &self.camera_from_link[l as usize];
            for (r, c) in cam.iter_mut().enumerate() {
                *c = t[r * 4] * p[0] + t[r * 4 + 1] * p[1] + t[r * 4 + 2] * p[2] + t[r * 4 + 3];
            }
            *scr = project(fx, fy, cx, cy, cam);
        }
        self.inv_depth.fill(1.0 / FAR_M);
        out.link.fill(0);
        if readback != Readback::Silhouette {
            out.depth_m.fill(0.0);
        }
        if readback == Readback::All {
            out.point_in_link.fill([0.0; 3]);
        }
        let target = Target {
            width: mesh.width as i64,
            height: mesh.height as i64,
            fx,
            fy,
            cx,
            cy,
            readback,
        };
        let (w, h) = (mesh.width as f32, mesh.height as f32);
        for tri in mesh.indices.chunks_exact(3) {
            let v = [tri[0] as usize, tri[1] as usize, tri[2] as usize];
            let behind = v.iter().filter(|&&i| self.camera[i][2] < NEAR_M).count();
            if behind == 0 {
                // Wholly off the image: no pixel centre can be covered.
                let (a, b, c) = (self.screen[v[0]], self.screen[v[1]], self.screen[v[2]]);
                if (a[0] < 0.0 && b[0] < 0.0 && c[0] < 0.0)
                    || (a[1] < 0.0 && b[1] < 0.0 && c[1] < 0.0)
                    || (a[0] > w - 1.0 && b[0] > w - 1.0 && c[0] > w - 1.0)
                    || (a[1] > h - 1.0 && b[1] > h - 1.0 && c[1] > h - 1.0)
                {
                    continue;
                }
            }
            let link = mesh.vertex_link[v[0]] + 1;
            let verts = v.map(|i| ClipVertex {
                camera: self.camera[i],
                link: mesh.positions[i],
            });
            match behind {
                0 => raster(
                    &target,
                    &verts,
                    Some(&[self.screen[v[0]], self.screen[v[1]], self.screen[v[2]]]),
                    link,
                    &mut self.inv_depth,
                    out,
                ),
                3 => {}
                _ => {
                    // Sutherland–Hodgman against z = near: a triangle or a quad.
                    let mut poly = [ClipVertex::default(); 4];
                    let mut n = 0;
                    for k in 0..3 {
                        let (a, b) = (verts[k], verts[(k + 1) % 3]);
                        let (ina, inb) = (a.camera[2] >= NEAR_M, b.camera[2] >= NEAR_M);
                        if ina {
                            poly[n] = a;
                            n += 1;
                        }
                        if ina != inb {
                            let s = (NEAR_M - a.camera[2]) / (b.camera[2] - a.camera[2]);
                            poly[n] = lerp_vertex(&a, &b, s);
                            n += 1;
                        }
                    }
                    for k in 1..n.saturating_sub(1) {
                        raster(
                            &target,
                            &[poly[0], poly[k], poly[k + 1]],
                            None,
                            link,
                            &mut self.inv_depth,
                            out,
                        );
                    }
                }
            }
        }
        Ok(())
    }
}

/// A chunk of a batch handed to a helper: the caller's slices as raw pointers, valid until
/// the helper reports it done (the caller waits for that before its borrows end).
#[derive(Debug, Clone, Copy)]
struct Job {
    intrinsics: PinholeIntrinsics,
    hypotheses: *const Hypothesis<'static>,
    outputs: *mut RenderOutput,
    len: usize,
    readback: Readback,
}

// SAFETY: a `Job` only travels to one helper, which dereferences its pointers while the
// dispatching call waits (see `CpuRasterizer::render`); the pointed-to data is not touched by
// anyone else meanwhile (the caller renders other, disjoint chunks).
unsafe impl Send for Job {}

#[derive(Debug)]
enum Slot {
    Idle,
    Work(Job),
    Done(Result<(), RenderError>),
    Exit,
}

#[derive(Debug)]
struct Handoff {
    slot: Mutex<Slot>,
    changed: Condvar,
}

/// A persistent helper thread with its own [`Lane`]. Handing it a job and waiting for it
/// takes a lock and a condition variable (futexes on Linux): no allocation per call.
#[derive(Debug)]
struct Helper {
    handoff: Arc<Handoff>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Helper {
    fn spawn(mesh: Arc<Mesh>, k: usize) -> Result<Self, RenderError> {
        let handoff = Arc::new(Handoff {
            slot: Mutex::new(Slot::Idle),
            changed: Condvar::new(),
        });
        let theirs = Arc::clone(&handoff);
        let thread = std::thread::Builder::new()
            .name(format!("edmpose-raster-{k}"))
            .spawn(move || helper_loop(&mesh, &theirs))
            .map_err(|e| RenderError::Worker(format!("cannot start a rasterizer thread: {e}")))?;
        Ok(Self {
            handoff,
            thread: Some(thread),
        })
    }

    fn start(&self, job: Job) {
        let mut slot = lock(&self.handoff.slot);
        *slot = Slot::Work(job);
        self.handoff.changed.notify_all();
    }

    /// Wait for the job started last and take its result.
    fn finish(&self) -> Result<(), RenderError> {
        let mut slot = lock(&self.handoff.slot);
        loop {
            match std::mem::replace(&mut *slot, Slot::Idle) {
                Slot::Done(result) => return result,
                other => {
                    *slot = other;
                    slot = self
                        .handoff
                        .changed
                        .wait(slot)
                        .unwrap_or_else(std::sync::PoisonError::into_inner);
                }
            }
        }
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        *lock(&self.handoff.slot) = Slot::Exit;
        self.handoff.changed.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn lock(m: &Mutex<Slot>) -> std::sync::MutexGuard<'_, Slot> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn helper_loop(mesh: &Mesh, handoff: &Handoff) {
    let mut lane = Lane::new(mesh);
    loop {
        let job = {
            let mut slot = lock(&handoff.slot);
            loop {
                match &*slot {
                    Slot::Work(job) => break *job,
                    Slot::Exit => return,
                    Slot::Idle | Slot::Done(_) => {
                        slot = handoff
                            .changed
                            .wait(slot)
                            .unwrap_or_else(std::sync::PoisonError::into_inner);
                    }
                }
            }
        };
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: the dispatching call keeps these slices alive and untouched by anyone
            // else until this job's `Done` is taken (`Dispatched` waits even on unwinding).
            let (hyps, outs) = unsafe {
                (
                    std::slice::from_raw_parts(job.hypotheses, job.len),
                    std::slice::from_raw_parts_mut(job.outputs, job.len),
                )
            };
            lane.render_all(mesh, &job.intrinsics, hyps, outs, job.readback)
        }))
        .unwrap_or_else(|_| Err(RenderError::Worker("a rasterizer thread panicked".into())));
        let mut slot = lock(&handoff.slot);
        *slot = Slot::Done(result);
        handoff.changed.notify_all();
    }
}

/// The helpers a batch was handed to; waits for all of them, also when dropped during an
/// unwind, so no helper outlives the borrowed slices it writes.
struct Dispatched<'h> {
    helpers: &'h [Helper],
    first_error: Option<RenderError>,
}

impl Dispatched<'_> {
    fn wait(mut self) -> Result<(), RenderError> {
        for h in std::mem::take(&mut self.helpers) {
            if let Err(e) = h.finish() {
                self.first_error.get_or_insert(e);
            }
        }
        match self.first_error.take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

impl Drop for Dispatched<'_> {
    fn drop(&mut self) {
        for h in self.helpers {
            let _ = h.finish();
        }
    }
}

fn lerp_vertex(a: &ClipVertex, b: &ClipVertex, s: f32) -> ClipVertex {
    let l = |x: &[f32; 3], y: &[f32; 3]| [0, 1, 2].map(|k| x[k] + s * (y[k] - x[k]));
    ClipVertex {
        camera: l(&a.camera, &b.camera),
        link: l(&a.link, &b.link),
    }
}

struct Target {
    width: i64,
    height: i64,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    readback: Readback,
}

/// Screen position `(u, v)` (pixel centres at integers) and `1/z` of a camera-frame point.
fn project(fx: f32, fy: f32, cx: f32, cy: f32, p: &[f32; 3]) -> [f32; 3] {
    let iz = 1.0 / p[2];
    [fx * p[0] * iz + cx, fy * p[1] * iz + cy, iz]
}

/// Rasterize one triangle in front of the near plane: pixel centres inside or on its edges,
/// nearer than what is there and not beyond the far plane. `screen`: the vertices' projections
/// when already known.
fn raster(
    t: &Target,
    verts: &[ClipVertex; 3],
    screen: Option<&[[f32; 3]; 3]>,
    link: u32,
    inv_depth: &mut [f32],
    out: &mut RenderOutput,
) {
    let s = match screen {
        Some(s) => *s,
        None => verts.map(|p| project(t.fx, t.fy, t.cx, t.cy, &p.camera)),
    };
    let area =
        (s[1][0] - s[0][0]) * (s[2][1] - s[0][1]) - (s[1][1] - s[0][1]) * (s[2][0] - s[0][0]);
    if area.abs() < 1e-12 || !area.is_finite() {
        return;
    }
    let lo_x = s.iter().map(|p| p[0]).fold(f32::INFINITY, f32::min).ceil();
    let hi_x = s
        .iter()
        .map(|p| p[0])
        .fold(f32::NEG_INFINITY, f32::max)
        .floor();
    let lo_y = s.iter().map(|p| p[1]).fold(f32::INFINITY, f32::min).ceil();
    let hi_y = s
        .iter()
        .map(|p| p[1])
        .fold(f32::NEG_INFINITY, f32::max)
        .floor();
    let x0 = (lo_x as i64).max(0);
    let x1 = (hi_x as i64).min(t.width - 1);
    let y0 = (lo_y as i64).max(0);
    let y1 = (hi_y as i64).min(t.height - 1);
    if x0 > x1 || y0 > y1 {
        return;
    }
    // Edge k is opposite vertex k; e_k(p) / area is vertex k's barycentric weight.
    let inv_area = 1.0 / area;
    let edge = |a: usize, b: usize, x: f32, y: f32| -> f32 {
        (s[b][0] - s[a][0]) * (y - s[a][1]) - (s[b][1] - s[a][1]) * (x - s[a][0])
    };
    let w = t.width as usize;
    for y in y0..=y1 {
        let yf = y as f32;
        for x in x0..=x1 {
            let xf = x as f32;
            let b0 = edge(1, 2, xf, yf) * inv_area;
            let b1 = edge(2, 0, xf, yf) * inv_area;
            let b2 = edge(0, 1, xf, yf) * inv_area;
            if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                continue;
            }
            let iz = b0 * s[0][2] + b1 * s[1][2] + b2 * s[2][2];
            let px = y as usize * w + x as usize;
            if iz <= inv_depth[px] {
                continue;
            }
            inv_depth[px] = iz;
            out.link[px] = link;
            if t.readback != Readback::Silhouette {
                let z = 1.0 / iz;
                out.depth_m[px] = z;
                if t.readback == Readback::All {
                    let (p0, p1, p2) = (b0 * s[0][2] * z, b1 * s[1][2] * z, b2 * s[2][2] * z);
                    out.point_in_link[px] = [0, 1, 2].map(|k| {
                        p0 * verts[0].link[k] + p1 * verts[1].link[k] + p2 * verts[2].link[k]
                    });
                }
            }
        }
    }
}
