//! The CPU rasterizer: the same projection, depth test and outputs as the wgpu pipeline, into
//! buffers sized once, a batch spread over the machine's cores. It allocates nothing per call,
//! needs no GPU driver, and is deterministic bit for bit on one machine (a pixel is drawn by
//! one thread, from the same triangles in the same order, however the work is split).
//!
//! Rules it shares with `shaders/silhouette.wgsl`: pixel `(x, y)` samples the projected
//! location `(u, v) = (x, y)` (DREAM's pinhole, pixel centres at integers); triangles are
//! clipped at the near plane, fragments beyond the far plane dropped; the nearest fragment wins
//! (strictly nearer replaces, so among equal depths the first drawn stays, as with
//! `CompareFunction::Less`); depth and surface point are interpolated perspective-correctly.
//! Coverage on a shared edge is inclusive (no top-left rule): a pixel centre exactly on an
//! edge is covered by both triangles, and the depth test picks one; silhouettes differ from the
//! GPU's only where a centre lies exactly on the silhouette's outline.

use std::ops::Range;
use std::sync::{Arc, Condvar, Mutex};

use edmpose_geometry::PinholeIntrinsics;
use edmpose_robot::{forward_kinematics, KinematicsData, LinkMesh, RobotModel};
use glam::{Affine3A, Vec3A};

use crate::types::{
    check_call, Hypothesis, MergedMesh, Readback, RenderOutput, RenderTally, FAR_M, NEAR_M,
};
use crate::RenderError;

/// A camera-frame vertex and its position in its link's frame.
#[derive(Debug, Clone, Copy, Default)]
struct ClipVertex {
    camera: [f32; 3],
    link: [f32; 3],
}

/// `camera_from_link` of one link in f32 (the GPU path's boundary), as glam's SIMD affine
/// transform: a point is `x·c0 + y·c1 + z·c2 + t`, lane by lane, in that order.
type Frame = Affine3A;

/// What every thread reads: the merged mesh, grouped by link.
#[derive(Debug)]
struct Mesh {
    num_links: usize,
    /// Per vertex: position in its link's frame.
    positions: Vec<[f32; 3]>,
    indices: Vec<u32>,
    /// Per link: its vertices and its triangles (in units of triangles), contiguous because
    /// the merged mesh is ordered by link.
    link_vertices: Vec<Range<usize>>,
    link_triangles: Vec<Range<usize>>,
    /// Per link: the bounding box `(min, max)` of its vertices in its frame (`None`: none).
    link_box: Vec<Option<([f32; 3], [f32; 3])>>,
    /// Every link drawn (a full render's selection).
    every_link: Vec<bool>,
    /// Per link: how many of its triangles, from the start of its range, belong to closed
    /// surfaces wound counter-clockwise seen from outside, whose back faces (positive
    /// screen-space signed area) are skipped; the rest are drawn both ways. See
    /// [`closed_first`].
    link_culled: Vec<usize>,
    width: u32,
    height: u32,
}

impl Mesh {
    fn new(num_links: usize, merged: MergedMesh, width: u32, height: u32, cull: bool) -> Self {
        let MergedMesh {
            positions,
            links: vertex_link,
            mut indices,
        } = merged;
        let mut link_vertices = vec![0..0; num_links];
        let mut link_triangles = vec![0..0; num_links];
        let mut link_box: Vec<Option<([f32; 3], [f32; 3])>> = vec![None; num_links];
        for (i, (&l, p)) in vertex_link.iter().zip(&positions).enumerate() {
            let l = l as usize;
            let r = &mut link_vertices[l];
            if r.start == r.end {
                *r = i..i;
            }
            r.end = i + 1;
            let b = link_box[l].get_or_insert((*p, *p));
            b.0 = [0, 1, 2].map(|k| b.0[k].min(p[k]));
            b.1 = [0, 1, 2].map(|k| b.1[k].max(p[k]));
        }
        for (t, tri) in indices.chunks_exact(3).enumerate() {
            let r = &mut link_triangles[vertex_link[tri[0] as usize] as usize];
            if r.start == r.end {
                *r = t..t;
            }
            r.end = t + 1;
        }
        let link_culled = link_triangles
            .iter()
            .map(|r| {
                if cull {
                    closed_first(&positions, &mut indices[r.start * 3..r.end * 3])
                } else {
                    0
                }
            })
            .collect();
        Self {
            num_links,
            positions,
            indices,
            link_vertices,
            link_triangles,
            link_box,
            every_link: vec![true; num_links],
            link_culled,
            width,
            height,
        }
    }

    /// The pixel rectangle `[x0, y0, x1, y1]` (inclusive, clipped to the image) that link `l`
    /// can cover under `frame`; `Some(None)` when it is wholly off the image, `None` when that
    /// cannot be told (a corner of its box near or behind the camera). The box's projection
    /// holds every vertex's (a convex set in front of the camera projects into the convex hull
    /// of its corners); the one-pixel margin covers f32 rounding, so a link is only culled
    /// where every one of its triangles would be culled or cover no pixel centre.
    fn link_rect(&self, l: usize, t: &Frame, k: &Intrinsics) -> Option<Option<[i64; 4]>> {
        let Some((lo, hi)) = self.link_box[l] else {
            return Some(None);
        };
        let (mut u0, mut v0, mut u1, mut v1) = (
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        );
        for c in 0..8 {
            let p = [
                if c & 1 == 0 { lo[0] } else { hi[0] },
                if c & 2 == 0 { lo[1] } else { hi[1] },
                if c & 4 == 0 { lo[2] } else { hi[2] },
            ];
            let cam = transform(t, &p);
            // (NaN included.)
            if cam[2].is_nan() || cam[2] < NEAR_M + 1e-3 {
                return None;
            }
            let s = project(k.fx, k.fy, k.cx, k.cy, &cam);
            u0 = u0.min(s[0]);
            u1 = u1.max(s[0]);
            v0 = v0.min(s[1]);
            v1 = v1.max(s[1]);
        }
        let (w, h) = (self.width as f32, self.height as f32);
        if !(u1 >= -1.0 && v1 >= -1.0 && u0 <= w && v0 <= h) {
            return Some(None);
        }
        Some(Some([
            ((u0 - 1.0).floor() as i64).max(0),
            ((v0 - 1.0).floor() as i64).max(0),
            ((u1 + 1.0).ceil() as i64).min(self.width as i64 - 1),
            ((v1 + 1.0).ceil() as i64).min(self.height as i64 - 1),
        ]))
    }

    /// Pixels a render under `frames` drawing `draw` can touch: the area of the rectangle
    /// around those links (the whole image when one of them cannot be bounded).
    fn drawn_area(&self, frames: &[Frame], draw: &[bool], k: &Intrinsics) -> u64 {
        let whole = u64::from(self.width) * u64::from(self.height);
        let mut rect: Option<[i64; 4]> = None;
        for l in (0..self.num_links).filter(|&l| draw[l]) {
            match self.link_rect(l, &frames[l], k) {
                None => return whole,
                Some(None) => {}
                Some(Some(r)) => {
                    let u = rect.get_or_insert(r);
                    *u = [
                        u[0].min(r[0]),
                        u[1].min(r[1]),
                        u[2].max(r[2]),
                        u[3].max(r[3]),
                    ];
                }
            }
        }
        rect.map_or(0, |r| ((r[2] - r[0] + 1) * (r[3] - r[1] + 1)).max(0) as u64)
    }
}

/// The intrinsics in f32, as the rasterizer uses them.
#[derive(Debug, Clone, Copy)]
struct Intrinsics {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

impl From<&PinholeIntrinsics> for Intrinsics {
    fn from(k: &PinholeIntrinsics) -> Self {
        Self {
            fx: k.fx as f32,
            fy: k.fy as f32,
            cx: k.cx as f32,
            cy: k.cy as f32,
        }
    }
}

/// The links that hold still across a batch, rasterized once: what each of the batch's
/// renders starts from instead of a cleared image; kept, with what it was drawn from, for
/// the next batches that hold the same links in the same places.
#[derive(Debug)]
struct Layer {
    out: RenderOutput,
    inv_depth: Vec<f32>,
    /// Whether the fields below describe `out`.
    valid: bool,
    /// The intrinsics' bits and the targets it was drawn with.
    key: [u32; 4],
    readback: Readback,
    /// Per link: drawn in it, and its `camera_from_link` then.
    still: Vec<bool>,
    frames: Vec<Frame>,
}

/// One thread's per-render scratch, sized once: the vertices' projections, the depth buffer
/// (1/z; larger is nearer), the links drawn.
#[derive(Debug)]
struct Lane {
    /// Per vertex in front of the near plane: `(u, v, 1/z)`, computed once per render rather
    /// than once per triangle that uses the vertex (the same arithmetic, so the same bits).
    /// The fourth entry is 1 where the vertex is behind the near plane, else 0: the triangle
    /// loop reads one vertex record instead of two.
    screen: Vec<[f32; 4]>,
    inv_depth: Vec<f32>,
    /// Per link: drawn in this render (selected and not off the image).
    drawn: Vec<bool>,
}

/// The robot's triangles rasterized on the CPU; built once per robot, resolution and batch
/// capacity. A call is split over the calling thread and persistent helper threads (one per
/// further core): each thread renders an equal share of the hypotheses whole, and what is
/// left over (a single render: all of it) in bands of rows, one per thread, cut where the
/// links to draw share their cost equally. A pixel is drawn by one thread from the same
/// triangles in the same order whatever the split, so the output does not depend on it.
///
/// The links whose camera-frame pose is the same, bit for bit, in every hypothesis of a batch
/// (the arm below the hand while a search turns the hand or opens the fingers) are rasterized
/// once into a layer; each hypothesis then starts from a copy of it and draws only the links
/// that move. With the depth rule below this gives exactly the pixels a full render gives
/// (tested), so no search has to declare what it moves: the batch says it. Links whose box
/// projects off the image (most of the arm in a zoomed view of the hand) are skipped whole.
#[derive(Debug)]
pub struct CpuRasterizer {
    mesh: Arc<Mesh>,
    model: RobotModel,
    data: KinematicsData,
    lane: Lane,
    helpers: Vec<Helper>,
    max_batch: u32,
    /// Per hypothesis of the current call, per link: `camera_from_link`.
    frames: Vec<Frame>,
    /// Per link: holds still across the current batch; its complement.
    still: Vec<bool>,
    moving: Vec<bool>,
    layer: Layer,
    tally: RenderTally,
    /// Per hypothesis of the current call: where its targets are (see [`Targets`]).
    targets: Vec<Targets>,
    /// Per image row: the estimated cost of drawing it (scratch for [`Mesh::bands`]).
    row_cost: Vec<f32>,
}

impl CpuRasterizer {
    /// Meshes (one per link of `model`, link frame) for `width × height` images, up to
    /// `max_batch` hypotheses per call, on as many threads as the machine has cores (at most
    /// 8).
    pub fn new(
        model: &RobotModel,
        meshes: &[LinkMesh],
        width: u32,
        height: u32,
        max_batch: u32,
    ) -> Result<Self, RenderError> {
        Self::with_options(model, meshes, width, height, max_batch, 0, true)
    }

    /// [`Self::new`] on exactly `threads` threads (the caller's and `threads − 1` helpers; at
    /// most 8; 1 renders everything on the calling thread; 0 one per core), choosing whether
    /// the back faces of the links' closed parts are skipped (`back_face_culling`; `new` does).
    /// They are hidden behind the part's front faces, so skipping them changes no link id
    /// (`tests/render.rs` renders the fixtures both ways; a depth may change by rounding where
    /// a front and a back face meet at the silhouette) and halves those links' triangles.
    pub fn with_options(
        model: &RobotModel,
        meshes: &[LinkMesh],
        width: u32,
        height: u32,
        max_batch: u32,
        threads: usize,
        back_face_culling: bool,
    ) -> Result<Self, RenderError> {
        let num_links = model.links().len();
        let mesh = Arc::new(Mesh::new(
            num_links,
            MergedMesh::new(meshes)?,
            width,
            height,
            back_face_culling,
        ));
        let threads = match threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            t => t,
        };
        let helpers = (1..threads.clamp(1, MAX_LANES))
            .map(|k| Helper::spawn(Arc::clone(&mesh), k))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            lane: Lane::new(&mesh),
            model: model.clone(),
            data: KinematicsData::new(model),
            helpers,
            max_batch,
            frames: vec![Affine3A::IDENTITY; max_batch as usize * num_links],
            still: vec![false; num_links],
            moving: vec![true; num_links],
            layer: Layer {
                out: RenderOutput::new(width, height),
                inv_depth: vec![0.0; (width * height) as usize],
                valid: false,
                key: [0; 4],
                readback: Readback::Silhouette,
                still: vec![false; num_links],
                frames: vec![Affine3A::IDENTITY; num_links],
            },
            tally: RenderTally::default(),
            targets: vec![Targets::NONE; max_batch as usize],
            row_cost: vec![0.0; height as usize + 1],
            mesh,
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

    /// The links (model indices) with closed, consistently oriented parts, whose back faces
    /// are skipped, and the fraction of each link's triangles in them.
    pub fn culled_links(&self) -> impl Iterator<Item = (usize, f64)> + '_ {
        (0..self.mesh.num_links).filter_map(|l| {
            let culled = self.mesh.link_culled[l];
            (culled > 0).then(|| (l, culled as f64 / self.mesh.link_triangles[l].len() as f64))
        })
    }

    /// Threads a batch is spread over (the caller's included).
    pub fn threads(&self) -> usize {
        1 + self.helpers.len()
    }

    /// What this rasterizer has rendered since it was built: full and layered renders and
    /// the pixels they could touch.
    pub fn tally(&self) -> RenderTally {
        self.tally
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
        if n == 0 {
            return Ok(());
        }
        let nl = self.mesh.num_links;
        let k = Intrinsics::from(intrinsics);
        for (h, frames) in hypotheses.iter().zip(self.frames.chunks_exact_mut(nl)) {
            self.data.set_held(&self.model, h.held)?;
            forward_kinematics(&self.model, &mut self.data, h.joints)?;
            // The same f64 → f32 boundary as the GPU path: camera_from_link in f32.
            for (l, t) in frames.iter_mut().enumerate() {
                let m = (h.camera_from_base * self.data.base_from_link[l]).to_homogeneous();
                let col =
                    |c: usize| Vec3A::new(m[(0, c)] as f32, m[(1, c)] as f32, m[(2, c)] as f32);
                *t = Affine3A::from_cols(col(0), col(1), col(2), col(3));
            }
        }
        let frames = &self.frames[..n * nl];
        let same = |a: &Frame, b: &Frame| {
            let (a, b) = (a.to_cols_array(), b.to_cols_array());
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits())
        };
        let whole = u64::from(self.mesh.width) * u64::from(self.mesh.height);
        let key = [k.fx, k.fy, k.cx, k.cy].map(f32::to_bits);
        for l in 0..nl {
            self.still[l] = n >= 2
                && !self.mesh.link_triangles[l].is_empty()
                && (1..n).all(|j| same(&frames[j * nl + l], &frames[l]));
        }
        // The layer kept from an earlier batch serves this one if every link drawn in it sits
        // exactly where it was in every hypothesis, and it holds what this batch holds still
        // (a search's next batch; a single render, such as a search winner's, over any layer
        // that fits it).
        let layer = &self.layer;
        let reuse = layer.valid
            && layer.key == key
            && layer.readback == readback
            && (n == 1 || layer.still == self.still)
            && (0..nl).all(|l| {
                !layer.still[l]
                    || frames
                        .chunks_exact(nl)
                        .all(|f| same(&f[l], &layer.frames[l]))
            });
        let layered = if reuse {
            for l in 0..nl {
                self.moving[l] = !self.layer.still[l];
            }
            true
        } else {
            for l in 0..nl {
                self.moving[l] = !self.still[l];
            }
            let fresh = self.still.iter().any(|&s| s);
            if fresh {
                // The layer, its depth straight into the layer's buffer (a coverage render
                // tests no depth and leaves it as it is).
                let layer = &mut self.layer;
                self.targets[0] = Targets::of(&mut layer.out, Some(&mut layer.inv_depth));
                let work = Work {
                    mesh: &self.mesh,
                    k: &k,
                    frames: &frames[..nl],
                    draw: &self.still,
                    layer: None,
                    targets: &self.targets[..1],
                    readback,
                };
                self.tally.banded += work.run(&mut self.lane, &self.helpers, &mut self.row_cost)?;
                let layer = &mut self.layer;
                layer.still.copy_from_slice(&self.still);
                layer.frames.copy_from_slice(&frames[..nl]);
                layer.key = key;
                layer.readback = readback;
                layer.valid = true;
                self.tally.pixels += whole;
            }
            fresh
        };
        if layered {
            self.tally.partial += n as u64;
            for f in frames.chunks_exact(nl) {
                self.tally.pixels += self.mesh.drawn_area(f, &self.moving, &k);
            }
        } else {
            self.tally.full += n as u64;
            self.tally.pixels += n as u64 * whole;
        }
        let draw: &[bool] = if layered {
            &self.moving
        } else {
            &self.mesh.every_link
        };
        for (t, out) in self.targets.iter_mut().zip(outputs.iter_mut()) {
            *t = Targets::of(out, None);
        }
        let work = Work {
            mesh: &self.mesh,
            k: &k,
            frames,
            draw,
            layer: layered.then_some(&self.layer),
            targets: &self.targets[..n],
            readback,
        };
        self.tally.banded += work.run(&mut self.lane, &self.helpers, &mut self.row_cost)?;
        Ok(())
    }
}

/// Where one render writes: an image's targets, as raw pointers taken from its
/// [`RenderOutput`] (whose buffers [`check_call`] checked hold `width × height` pixels), so
/// that threads drawing disjoint bands of rows of one image each hold only their rows.
/// `inv_depth`: the depth buffer to test against, or null for the drawing thread's own.
#[derive(Debug, Clone, Copy)]
struct Targets {
    link: *mut u32,
    depth_m: *mut f32,
    point_in_link: *mut [f32; 3],
    inv_depth: *mut f32,
}

// SAFETY: the pointers are dereferenced only during the call that took them (by its
// threads, on disjoint rows); between calls they are stale and never read.
unsafe impl Send for Targets {}
unsafe impl Sync for Targets {}

impl Targets {
    const NONE: Self = Self {
        link: std::ptr::null_mut(),
        depth_m: std::ptr::null_mut(),
        point_in_link: std::ptr::null_mut(),
        inv_depth: std::ptr::null_mut(),
    };

    fn of(out: &mut RenderOutput, inv_depth: Option<&mut Vec<f32>>) -> Self {
        Self {
            link: out.link.as_mut_ptr(),
            depth_m: out.depth_m.as_mut_ptr(),
            point_in_link: out.point_in_link.as_mut_ptr(),
            inv_depth: inv_depth.map_or(std::ptr::null_mut(), |d| d.as_mut_ptr()),
        }
    }
}

/// The most threads a batch is spread over.
const MAX_LANES: usize = 8;

/// A box pixel's share of a triangle's cost, for balancing bands: a triangle's set-up is a
/// few hundred instructions, a pixel of its box a few (four at a time), and a link covers
/// about half its box.
const BOX_PIXEL_COST: f32 = 1.0 / 32.0;

/// One call's renders: `targets.len()` hypotheses (`frames`: theirs, `num_links` each), the
/// links `draw` over `layer` (or a cleared image).
struct Work<'a> {
    mesh: &'a Mesh,
    k: &'a Intrinsics,
    frames: &'a [Frame],
    draw: &'a [bool],
    layer: Option<&'a Layer>,
    targets: &'a [Targets],
    readback: Readback,
}

impl Work<'_> {
    /// Spread over the calling thread's `lane` and the `helpers`: each thread renders an equal
    /// share of the hypotheses whole, and a band of rows of each of the rest (the batch size
    /// modulo the threads: all of a single render), the bands cut where the drawn links' cost
    /// is shared equally. Every pixel is drawn by one thread from the same triangles in the
    /// same order as one thread alone draws it, so the split changes no bit. Returns how many
    /// hypotheses were banded.
    fn run(
        &self,
        lane: &mut Lane,
        helpers: &[Helper],
        row_cost: &mut [f32],
    ) -> Result<u64, RenderError> {
        let n = self.targets.len();
        let nl = self.mesh.num_links;
        let lanes = (1 + helpers.len()).min(MAX_LANES);
        let each = n / lanes;
        let banded = each * lanes..n;
        let mut cuts = [[0i64; MAX_LANES + 1]; MAX_LANES];
        for (b, h) in banded.clone().enumerate() {
            cuts[b] = self.mesh.bands(
                row_cost,
                &self.frames[h * nl..(h + 1) * nl],
                self.draw,
                self.k,
                lanes,
            );
        }
        let job = |t: usize| {
            let mut rows = [(0, 0); MAX_LANES];
            for (b, r) in rows.iter_mut().enumerate().take(banded.len()) {
                *r = (cuts[b][t], cuts[b][t + 1]);
            }
            Job {
                intrinsics: *self.k,
                frames: self.frames.as_ptr(),
                draw: self.draw.as_ptr(),
                layer: self.layer.map_or(std::ptr::null(), |l| l as *const Layer),
                targets: self.targets.as_ptr(),
                whole: t * each..(t + 1) * each,
                banded: banded.clone(),
                rows,
                readback: self.readback,
            }
        };
        // The helpers read the frames, selection and layer and write their targets through
        // raw pointers, so this call must not return (nor unwind) before every one of them is
        // done: `Dispatched` waits for them when dropped.
        let mut dispatched = Dispatched {
            helpers: &helpers[..0],
            first_error: None,
        };
        for (j, helper) in helpers.iter().enumerate().take(lanes - 1) {
            helper.start(job(j + 1));
            dispatched.helpers = &helpers[..=j];
        }
        // SAFETY: the job's pointers are this call's borrows, alive until it returns; the
        // helpers write other hypotheses, or other rows of the same ones.
        unsafe { lane.run(self.mesh, &job(0)) };
        dispatched.wait()?;
        Ok(if lanes > 1 { banded.len() as u64 } else { 0 })
    }
}

impl Mesh {
    /// The row boundaries `[0, b₁, …, height]` (the first `lanes + 1` entries) that share the
    /// estimated cost of drawing the links `draw` under `frames` equally: each link's
    /// triangles spread over the rows of its box, plus [`BOX_PIXEL_COST`] per box pixel.
    fn bands(
        &self,
        row_cost: &mut [f32],
        frames: &[Frame],
        draw: &[bool],
        k: &Intrinsics,
        lanes: usize,
    ) -> [i64; MAX_LANES + 1] {
        let (w, h) = (i64::from(self.width), self.height as usize);
        row_cost.fill(0.0);
        for l in (0..self.num_links).filter(|&l| draw[l]) {
            let r = match self.link_rect(l, &frames[l], k) {
                Some(None) => continue,
                Some(Some(r)) => r,
                None => [0, 0, w - 1, h as i64 - 1],
            };
            let tris = self.link_triangles[l].len() - self.link_culled[l] / 2;
            let per_row =
                tris as f32 / (r[3] - r[1] + 1) as f32 + (r[2] - r[0] + 1) as f32 * BOX_PIXEL_COST;
            row_cost[r[1] as usize] += per_row;
            row_cost[r[3] as usize + 1] -= per_row;
        }
        let mut run = 0.0f32;
        let mut total = 0.0f32;
        for c in &mut row_cost[..h] {
            run += *c;
            *c = run.max(0.0);
            total += *c;
        }
        let mut cuts = [h as i64; MAX_LANES + 1];
        cuts[0] = 0;
        let (mut acc, mut t) = (0.0f32, 1);
        for (y, c) in row_cost[..h].iter().enumerate() {
            acc += c;
            while t < lanes && acc >= total * t as f32 / lanes as f32 {
                cuts[t] = y as i64 + 1;
                t += 1;
            }
        }
        cuts
    }
}

impl Lane {
    fn new(mesh: &Mesh) -> Self {
        Self {
            screen: vec![[0.0; 4]; mesh.positions.len()],
            inv_depth: vec![0.0; (mesh.width * mesh.height) as usize],
            drawn: vec![false; mesh.num_links],
        }
    }

    /// Render `job`: its whole hypotheses, then its band of rows of each banded one.
    ///
    /// # Safety
    /// The job's pointers must be valid for the job's hypotheses (see [`Job`]), and no other
    /// thread may touch the rows this job writes while it runs.
    unsafe fn run(&mut self, mesh: &Mesh, job: &Job) {
        let nl = mesh.num_links;
        // SAFETY: the caller's contract.
        let (frames, draw, layer) = unsafe {
            (
                std::slice::from_raw_parts(job.frames, job.banded.end * nl),
                std::slice::from_raw_parts(job.draw, nl),
                job.layer.as_ref(),
            )
        };
        let all_rows = (0, i64::from(mesh.height));
        let banded = job.banded.clone().zip(job.rows.iter().copied());
        for (h, rows) in job.whole.clone().map(|h| (h, all_rows)).chain(banded) {
            // SAFETY: `h` is one of the job's hypotheses; these rows are this job's.
            unsafe {
                self.render_one(
                    mesh,
                    &job.intrinsics,
                    &frames[h * nl..(h + 1) * nl],
                    draw,
                    layer,
                    *job.targets.add(h),
                    rows,
                    job.readback,
                );
            }
        }
    }

    /// Render the links selected by `draw` under `frames` into rows `rows` (`[y₀, y₁)`) of
    /// `targets`, over a copy of those rows of `layer` (or a cleared image).
    ///
    /// # Safety
    /// `targets` must point at buffers of `width × height` pixels that no other thread
    /// touches in these rows meanwhile.
    #[allow(clippy::too_many_arguments)]
    unsafe fn render_one(
        &mut self,
        mesh: &Mesh,
        k: &Intrinsics,
        frames: &[Frame],
        draw: &[bool],
        layer: Option<&Layer>,
        targets: Targets,
        rows: (i64, i64),
        readback: Readback,
    ) {
        let (y0, y1) = rows;
        for l in 0..mesh.num_links {
            // A link whose box misses these rows draws nothing in them.
            self.drawn[l] = draw[l]
                && match mesh.link_rect(l, &frames[l], k) {
                    Some(None) => false,
                    Some(Some(r)) => r[3] >= y0 && r[1] < y1,
                    None => true,
                };
            if !self.drawn[l] {
                continue;
            }
            let t = &frames[l];
            let r = mesh.link_vertices[l].clone();
            for (scr, p) in self.screen[r.clone()].iter_mut().zip(&mesh.positions[r]) {
                let cam = transform(t, p);
                let [u, v, iz] = project(k.fx, k.fy, k.cx, k.cy, &cam);
                *scr = [u, v, iz, f32::from(u8::from(cam[2] < NEAR_M))];
            }
        }
        let w = mesh.width as usize;
        let span = y0 as usize * w..y1 as usize * w;
        let len = span.len();
        // SAFETY: the caller's contract; each slice is these rows of one buffer.
        let mut band = unsafe {
            Band {
                link: std::slice::from_raw_parts_mut(targets.link.add(span.start), len),
                depth_m: std::slice::from_raw_parts_mut(targets.depth_m.add(span.start), len),
                point_in_link: std::slice::from_raw_parts_mut(
                    targets.point_in_link.add(span.start),
                    len,
                ),
            }
        };
        let inv_depth: &mut [f32] = if targets.inv_depth.is_null() {
            &mut self.inv_depth[span.clone()]
        } else {
            // SAFETY: as above.
            unsafe { std::slice::from_raw_parts_mut(targets.inv_depth.add(span.start), len) }
        };
        // A coverage render tests no depth: its depth buffer is neither cleared nor read.
        let depth_test = readback != Readback::Coverage;
        match layer {
            None => {
                if depth_test {
                    inv_depth.fill(1.0 / FAR_M);
                }
                band.link.fill(0);
                if readback.depth() {
                    band.depth_m.fill(0.0);
                }
                if readback.points() {
                    band.point_in_link.fill([0.0; 3]);
                }
            }
            Some(layer) => {
                if depth_test {
                    inv_depth.copy_from_slice(&layer.inv_depth[span.clone()]);
                }
                band.link.copy_from_slice(&layer.out.link[span.clone()]);
                if readback.depth() {
                    band.depth_m
                        .copy_from_slice(&layer.out.depth_m[span.clone()]);
                }
                if readback.points() {
                    band.point_in_link
                        .copy_from_slice(&layer.out.point_in_link[span.clone()]);
                }
            }
        }
        let mut target = Target {
            width: mesh.width as i64,
            y0,
            y1,
            readback,
            cull: 0.0,
            narrow_above: NARROW_ABOVE_PX,
        };
        let points = readback.points();
        // The rows' pixel centres run from `top` to `bottom`.
        let (w, top, bottom) = (mesh.width as f32, y0 as f32, (y1 - 1) as f32);
        for l in (0..mesh.num_links).filter(|&l| self.drawn[l]) {
            let link = l as u32 + 1;
            let culled = mesh.link_culled[l];
            let tris = mesh.link_triangles[l].clone();
            let indices = &mesh.indices[tris.start * 3..tris.end * 3];
            let mut first = 0;
            // Four triangles' set-up at once (their corners, the tests that drop them and
            // their pixel boxes, each lane the scalar loop's arithmetic below, so the same
            // triangles with the same boxes), then each kept one drawn, in order. The last
            // one to three triangles of the link take the scalar loop.
            #[cfg(target_arch = "x86_64")]
            {
                let bounds = Bounds {
                    right: w - 1.0,
                    top,
                    bottom,
                    width: target.width,
                    y0,
                    y1,
                };
                while first + 4 <= indices.len() / 3 {
                    let quad = &indices[first * 3..first * 3 + 12];
                    let set = setup4(&self.screen, quad, first, culled, &bounds);
                    let mut todo = set.draw | set.clip;
                    while todo != 0 {
                        let lane = todo.trailing_zeros() as usize;
                        todo &= todo - 1;
                        let tri = &quad[lane * 3..lane * 3 + 3];
                        let v = [tri[0] as usize, tri[1] as usize, tri[2] as usize];
                        if set.clip & (1 << lane) != 0 {
                            target.cull = if first + lane < culled { 1.0 } else { 0.0 };
                            clip_and_raster(
                                &target,
                                k,
                                &frames[l],
                                &mesh.positions,
                                v,
                                link,
                                inv_depth,
                                &mut band,
                            );
                            continue;
                        }
                        let [a, b, c] = v.map(|i| {
                            let p = self.screen[i];
                            [p[0], p[1], p[2]]
                        });
                        raster_box(
                            &target,
                            &[a, b, c],
                            &link_corners(points, &mesh.positions, v),
                            link,
                            set.area[lane],
                            set.boxes[lane],
                            inv_depth,
                            &mut band,
                        );
                    }
                    first += 4;
                }
            }
            for (i, tri) in indices.chunks_exact(3).enumerate().skip(first) {
                // Closed parts first, wound so that their back faces' area is positive.
                target.cull = if i < culled { 1.0 } else { 0.0 };
                let v = [tri[0] as usize, tri[1] as usize, tri[2] as usize];
                let (a, b, c) = (self.screen[v[0]], self.screen[v[1]], self.screen[v[2]]);
                let behind = (a[3] + b[3] + c[3]) as usize;
                if behind == 0 {
                    let (a, b, c) = ([a[0], a[1], a[2]], [b[0], b[1], b[2]], [c[0], c[1], c[2]]);
                    // Wholly off the image or these rows: no pixel centre can be covered.
                    if (a[0] < 0.0 && b[0] < 0.0 && c[0] < 0.0)
                        || (a[1] < top && b[1] < top && c[1] < top)
                        || (a[0] > w - 1.0 && b[0] > w - 1.0 && c[0] > w - 1.0)
                        || (a[1] > bottom && b[1] > bottom && c[1] > bottom)
                    {
                        continue;
                    }
                    let corners = link_corners(points, &mesh.positions, v);
                    raster(&target, &[a, b, c], &corners, link, inv_depth, &mut band);
                } else if behind < 3 {
                    clip_and_raster(
                        &target,
                        k,
                        &frames[l],
                        &mesh.positions,
                        v,
                        link,
                        inv_depth,
                        &mut band,
                    );
                }
            }
        }
    }
}

/// The link-frame corners `v` of `positions` where the surface point is read back
/// (`points`), else zeros (unread).
#[inline]
fn link_corners(points: bool, positions: &[[f32; 3]], v: [usize; 3]) -> [[f32; 3]; 3] {
    if points {
        v.map(|i| positions[i])
    } else {
        [[0.0; 3]; 3]
    }
}

/// A triangle crossing the near plane (corners `v` of `positions`, in the link's frame `t`):
/// clipped against `z = near` (Sutherland–Hodgman: a triangle or a quad) and rasterized.
#[allow(clippy::too_many_arguments)]
fn clip_and_raster(
    target: &Target,
    k: &Intrinsics,
    t: &Frame,
    positions: &[[f32; 3]],
    v: [usize; 3],
    link: u32,
    inv_depth: &mut [f32],
    band: &mut Band,
) {
    // The camera-frame corners again (the same arithmetic as the vertex pass): only a
    // triangle crossing the near plane needs them.
    let verts = v.map(|i| ClipVertex {
        camera: transform(t, &positions[i]),
        link: positions[i],
    });
    let mut poly = [ClipVertex::default(); 4];
    let mut n = 0;
    for e in 0..3 {
        let (a, b) = (verts[e], verts[(e + 1) % 3]);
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
    let proj = |c: &ClipVertex| project(k.fx, k.fy, k.cx, k.cy, &c.camera);
    for j in 1..n.saturating_sub(1) {
        let tri = [poly[0], poly[j], poly[j + 1]];
        raster(
            target,
            &[proj(&tri[0]), proj(&tri[1]), proj(&tri[2])],
            &[tri[0].link, tri[1].link, tri[2].link],
            link,
            inv_depth,
            band,
        );
    }
}

/// What [`setup4`] tests a triangle against: the image's last column, the band's first and
/// last rows as pixel centres, and as integers the width and the rows `[y0, y1)`.
#[cfg(target_arch = "x86_64")]
struct Bounds {
    right: f32,
    top: f32,
    bottom: f32,
    width: i64,
    y0: i64,
    y1: i64,
}

/// [`setup4`]'s verdict on four consecutive triangles: the lanes to draw (with their signed
/// areas and clipped pixel boxes `[x0, x1, y0, y1]`) and the lanes that cross the near
/// plane (to clip), as bits; every other lane draws nothing.
#[cfg(target_arch = "x86_64")]
struct Setup4 {
    draw: u32,
    clip: u32,
    area: [f32; 4],
    boxes: [[i64; 4]; 4],
}

/// Four consecutive triangles (`quad`: their corners' indices; `first`: the first one's
/// index in its link, below `culled` it is culled by its winding) set up in SSE lanes: the
/// near-plane count, the off-image test of the triangle loop, then [`raster`]'s area test
/// and pixel box, each lane the same arithmetic as the scalar code (so the same verdicts and
/// boxes). Areas are only compared where finite; a triangle with a non-finite corner has a
/// non-finite area and is not drawn, as in [`raster`].
#[cfg(target_arch = "x86_64")]
#[inline]
fn setup4(
    screen: &[[f32; 4]],
    quad: &[u32],
    first: usize,
    culled: usize,
    bounds: &Bounds,
) -> Setup4 {
    use std::arch::x86_64::{
        __m128, __m128i, _mm_add_epi32, _mm_add_ps, _mm_and_ps, _mm_and_si128, _mm_andnot_ps,
        _mm_andnot_si128, _mm_castps_si128, _mm_castsi128_ps, _mm_cmpeq_ps, _mm_cmpgt_epi32,
        _mm_cmpgt_ps, _mm_cmplt_ps, _mm_cmpnlt_ps, _mm_cvtepi32_ps, _mm_cvttps_epi32, _mm_loadu_ps,
        _mm_max_ps, _mm_min_ps, _mm_movehl_ps, _mm_movelh_ps, _mm_movemask_ps, _mm_mul_ps,
        _mm_or_ps, _mm_or_si128, _mm_set1_epi32, _mm_set1_ps, _mm_setr_ps, _mm_setzero_ps,
        _mm_storeu_ps, _mm_storeu_si128, _mm_sub_epi32, _mm_sub_ps, _mm_unpackhi_ps,
        _mm_unpacklo_ps,
    };
    const LIMIT: f32 = (1 << 30) as f32;
    let vertex = |i: u32| -> __m128 {
        let p = &screen[i as usize];
        // SAFETY: SSE; the load reads the four floats of one vertex record.
        unsafe { _mm_loadu_ps(p.as_ptr()) }
    };
    // SAFETY: SSE2 is part of x86_64; every store writes four lanes into four.
    unsafe {
        // Corner `c` of the four triangles, transposed to (u, v, 1/z, behind) × 4 lanes.
        let corner = |c: usize| -> [__m128; 4] {
            let (r0, r1, r2, r3) = (
                vertex(quad[c]),
                vertex(quad[3 + c]),
                vertex(quad[6 + c]),
                vertex(quad[9 + c]),
            );
            let (t0, t1) = (_mm_unpacklo_ps(r0, r1), _mm_unpacklo_ps(r2, r3));
            let (t2, t3) = (_mm_unpackhi_ps(r0, r1), _mm_unpackhi_ps(r2, r3));
            [
                _mm_movelh_ps(t0, t1),
                _mm_movehl_ps(t1, t0),
                _mm_movelh_ps(t2, t3),
                _mm_movehl_ps(t3, t2),
            ]
        };
        let (a, b, c) = (corner(0), corner(1), corner(2));
        let zero = _mm_setzero_ps();
        let behind = _mm_add_ps(_mm_add_ps(a[3], b[3]), c[3]);
        let in_front = _mm_cmpeq_ps(behind, zero);
        let crossing = _mm_andnot_ps(in_front, _mm_cmplt_ps(behind, _mm_set1_ps(3.0)));
        let all3 = |f: &dyn Fn(__m128) -> __m128| _mm_and_ps(_mm_and_ps(f(a[0]), f(b[0])), f(c[0]));
        let all3y =
            |f: &dyn Fn(__m128) -> __m128| _mm_and_ps(_mm_and_ps(f(a[1]), f(b[1])), f(c[1]));
        let (right, top, bottom) = (
            _mm_set1_ps(bounds.right),
            _mm_set1_ps(bounds.top),
            _mm_set1_ps(bounds.bottom),
        );
        let off = _mm_or_ps(
            _mm_or_ps(
                all3(&|x| _mm_cmplt_ps(x, zero)),
                all3y(&|y| _mm_cmplt_ps(y, top)),
            ),
            _mm_or_ps(
                all3(&|x| _mm_cmpgt_ps(x, right)),
                all3y(&|y| _mm_cmpgt_ps(y, bottom)),
            ),
        );
        let area = _mm_sub_ps(
            _mm_mul_ps(_mm_sub_ps(b[0], a[0]), _mm_sub_ps(c[1], a[1])),
            _mm_mul_ps(_mm_sub_ps(b[1], a[1]), _mm_sub_ps(c[0], a[0])),
        );
        let cull = _mm_setr_ps(
            f32::from(u8::from(first < culled)),
            f32::from(u8::from(first + 1 < culled)),
            f32::from(u8::from(first + 2 < culled)),
            f32::from(u8::from(first + 3 < culled)),
        );
        let magnitude = _mm_andnot_ps(_mm_set1_ps(-0.0), area);
        let area_ok = _mm_and_ps(
            _mm_and_ps(
                _mm_cmpnlt_ps(magnitude, _mm_set1_ps(1e-12)),
                _mm_cmplt_ps(magnitude, _mm_set1_ps(f32::INFINITY)),
            ),
            _mm_cmpnlt_ps(zero, _mm_mul_ps(area, cull)),
        );
        // The pixel box: ⌈min⌉ and ⌊max⌋ of the corners, as `pixel_box` computes them.
        let (lo_x, hi_x) = (
            _mm_min_ps(_mm_min_ps(a[0], b[0]), c[0]),
            _mm_max_ps(_mm_max_ps(a[0], b[0]), c[0]),
        );
        let (lo_y, hi_y) = (
            _mm_min_ps(_mm_min_ps(a[1], b[1]), c[1]),
            _mm_max_ps(_mm_max_ps(a[1], b[1]), c[1]),
        );
        let clamp = |v: __m128| _mm_min_ps(_mm_max_ps(v, _mm_set1_ps(-LIMIT)), _mm_set1_ps(LIMIT));
        let ceil = |v: __m128| -> __m128i {
            let v = clamp(v);
            let t = _mm_cvttps_epi32(v);
            _mm_sub_epi32(t, _mm_castps_si128(_mm_cmplt_ps(_mm_cvtepi32_ps(t), v)))
        };
        let floor = |v: __m128| -> __m128i {
            let v = clamp(v);
            let t = _mm_cvttps_epi32(v);
            _mm_add_epi32(t, _mm_castps_si128(_mm_cmpgt_ps(_mm_cvtepi32_ps(t), v)))
        };
        let max_i = |a: __m128i, b: __m128i| {
            let m = _mm_cmpgt_epi32(a, b);
            _mm_or_si128(_mm_and_si128(m, a), _mm_andnot_si128(m, b))
        };
        let min_i = |a: __m128i, b: __m128i| {
            let m = _mm_cmpgt_epi32(a, b);
            _mm_or_si128(_mm_and_si128(m, b), _mm_andnot_si128(m, a))
        };
        let x0 = max_i(ceil(lo_x), _mm_set1_epi32(0));
        let x1 = min_i(floor(hi_x), _mm_set1_epi32((bounds.width - 1) as i32));
        let y0 = max_i(ceil(lo_y), _mm_set1_epi32(bounds.y0 as i32));
        let y1 = min_i(floor(hi_y), _mm_set1_epi32((bounds.y1 - 1) as i32));
        let empty = _mm_or_si128(_mm_cmpgt_epi32(x0, x1), _mm_cmpgt_epi32(y0, y1));
        let draw = _mm_andnot_ps(
            _mm_or_ps(off, _mm_castsi128_ps(empty)),
            _mm_and_ps(in_front, area_ok),
        );
        let mut out = Setup4 {
            draw: _mm_movemask_ps(draw) as u32,
            clip: _mm_movemask_ps(crossing) as u32,
            area: [0.0; 4],
            boxes: [[0; 4]; 4],
        };
        _mm_storeu_ps(out.area.as_mut_ptr(), area);
        let mut corners = [[0i32; 4]; 4];
        for (o, v) in corners.iter_mut().zip([x0, x1, y0, y1]) {
            _mm_storeu_si128(o.as_mut_ptr().cast(), v);
        }
        for (lane, b) in out.boxes.iter_mut().enumerate() {
            *b = [0, 1, 2, 3].map(|e| i64::from(corners[e][lane]));
        }
        out
    }
}

/// Order one link's triangles (`indices` into `positions`) closed surfaces first and return
/// how many triangles those are: the connected parts (vertices welded where their positions
/// are equal) whose every edge is used equally often in both directions, each rewound if
/// needed so that it runs counter-clockwise seen from outside (positive enclosed volume),
/// which is clockwise on the screen's y-down pixels, a positive signed area in [`raster`],
/// seen from inside. For a closed surface every ray from the camera that meets it leaves
/// through a back face only after entering through a front face, nearer, so its back faces
/// never win the depth test and are skipped; an open part (a hole, an unmatched seam) shows
/// its back faces through its holes and keeps them. A link is often a few closed shells and a
/// few open ones (the Panda's visual meshes): each part decides for itself.
fn closed_first(positions: &[[f32; 3]], indices: &mut [u32]) -> usize {
    type Map<K, V> = std::collections::HashMap<K, V, std::hash::BuildHasherDefault<MeshHasher>>;
    let mut weld: Map<[u32; 3], u32> = Map::default();
    let id: Vec<u32> = indices
        .iter()
        .map(|&i| {
            let key = positions[i as usize].map(f32::to_bits);
            let next = weld.len() as u32;
            *weld.entry(key).or_insert(next)
        })
        .collect();
    // Connected parts: union–find over welded vertices.
    let mut parent: Vec<u32> = (0..weld.len() as u32).collect();
    fn root(parent: &mut [u32], mut a: u32) -> u32 {
        while parent[a as usize] != a {
            let up = parent[parent[a as usize] as usize];
            parent[a as usize] = up;
            a = up;
        }
        a
    }
    for tri in id.chunks_exact(3) {
        for k in 1..3 {
            let (a, b) = (root(&mut parent, tri[0]), root(&mut parent, tri[k]));
            if a != b {
                parent[a.max(b) as usize] = a.min(b);
            }
        }
    }
    let part: Vec<u32> = id
        .chunks_exact(3)
        .map(|tri| root(&mut parent, tri[0]))
        .collect();
    // Per part: the net direction count of each undirected edge, and the enclosed volume
    // (divergence theorem).
    let mut edges: Map<(u32, u32), i32> = Map::default();
    let mut volume = vec![0.0f64; parent.len()];
    for (t, tri) in id.chunks_exact(3).enumerate() {
        if tri[0] == tri[1] || tri[1] == tri[2] || tri[2] == tri[0] {
            continue; // degenerate: covers nothing either way
        }
        for (a, b) in [(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])] {
            *edges.entry((a.min(b), a.max(b))).or_insert(0) += if a < b { 1 } else { -1 };
        }
        let p = |k: usize| {
            let v = positions[indices[t * 3 + k] as usize];
            nalgebra::Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
        };
        volume[part[t] as usize] += p(0).dot(&p(1).cross(&p(2))) / 6.0;
    }
    let mut open = vec![false; parent.len()];
    for (&(a, _), &n) in &edges {
        if n != 0 {
            open[root(&mut parent, a) as usize] = true;
        }
    }
    // +1: closed, wound outward; −1: closed, wound inward (rewound below); 0: open (or
    // only degenerate triangles).
    let sign = |p: u32| {
        let v = volume[p as usize];
        if v != 0.0 && !open[p as usize] {
            v.signum()
        } else {
            0.0
        }
    };
    let mut order: Vec<(bool, usize)> =
        (0..part.len()).map(|t| (sign(part[t]) == 0.0, t)).collect();
    order.sort_by_key(|&(is_open, t)| (is_open, t));
    let old = indices.to_vec();
    let mut culled = 0;
    for (k, &(is_open, t)) in order.iter().enumerate() {
        let tri = &old[t * 3..t * 3 + 3];
        let out = &mut indices[k * 3..k * 3 + 3];
        if !is_open && sign(part[t]) < 0.0 {
            out.copy_from_slice(&[tri[0], tri[2], tri[1]]);
        } else {
            out.copy_from_slice(tri);
        }
        culled += usize::from(!is_open);
    }
    culled
}

/// A multiply–rotate hash for [`closed_first`]'s integer keys (a mesh's own vertex bits and
/// indices, not adversarial input: the default SipHash's protection is not needed, and it
/// made welding a large link's corners a tenth of a second).
#[derive(Debug, Default, Clone, Copy)]
struct MeshHasher(u64);

impl std::hash::Hasher for MeshHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }

    fn write_u32(&mut self, i: u32) {
        self.write_u64(u64::from(i));
    }

    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x517c_c1b7_2722_0a95);
    }

    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

/// A link-frame point in the camera frame.
#[inline]
fn transform(t: &Frame, p: &[f32; 3]) -> [f32; 3] {
    t.transform_point3a(Vec3A::from_array(*p)).to_array()
}

/// One thread's share of a call: the caller's slices as raw pointers, valid until the thread
/// reports it done (the caller waits for that before its borrows end).
#[derive(Debug, Clone)]
struct Job {
    intrinsics: Intrinsics,
    /// `num_links` frames per hypothesis of the call.
    frames: *const Frame,
    /// `num_links` flags.
    draw: *const bool,
    /// Null: start from a cleared image.
    layer: *const Layer,
    /// Per hypothesis of the call.
    targets: *const Targets,
    /// The hypotheses rendered whole.
    whole: Range<usize>,
    /// The hypotheses of which this job renders one band, and its rows `[y₀, y₁)` in each.
    banded: Range<usize>,
    rows: [(i64, i64); MAX_LANES],
    readback: Readback,
}

// SAFETY: a `Job` only travels to one helper, which dereferences its pointers while the
// dispatching call waits (see `Work::run`); what it writes is touched by no one else
// meanwhile (the other threads render other hypotheses, or other rows of the same ones).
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
                    Slot::Work(job) => break job.clone(),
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
            // SAFETY: the dispatching call keeps the job's data alive and its rows untouched
            // by anyone else until this job's `Done` is taken (`Dispatched` waits even on
            // unwinding).
            unsafe { lane.run(mesh, &job) };
            Ok(())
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
    /// The rows drawn, `[y0, y1)`: the band's first row is its buffers' first.
    y0: i64,
    y1: i64,
    readback: Readback,
    /// Triangles whose signed area has this sign face away and are skipped (`0`: none).
    cull: f32,
    /// Bounding boxes of more pixels than this solve each row for its span.
    narrow_above: i64,
}

/// Rows of an image's targets, from a [`Target`]'s first row.
struct Band<'a> {
    link: &'a mut [u32],
    depth_m: &'a mut [f32],
    point_in_link: &'a mut [[f32; 3]],
}

/// Long thin triangles cover little of their bounding box (measured on the refinement's
/// renders: 11 % of the pixels of boxes over 64 pixels, which were most of the pixels tested):
/// those solve each row for its span first.
const NARROW_ABOVE_PX: i64 = 64;

/// `⌈x⌉` and `⌊x⌋` as integers (saturating; 0 for NaN), without a libm call.
fn ceil(x: f32) -> i64 {
    let t = x as i64;
    t + i64::from((t as f32) < x)
}

fn floor(x: f32) -> i64 {
    let t = x as i64;
    t - i64::from((t as f32) > x)
}

/// `[⌈lo_x⌉, ⌈lo_y⌉, ⌊hi_x⌋, ⌊hi_y⌋]` of a finite box, each clamped to ±2³⁰ first (far past
/// any image, so the box's pixels after clipping to one are the unclamped ones'), in one SSE2
/// pass: truncation, back to f32 and a compare per lane, as [`ceil`] and [`floor`] do.
#[inline]
fn pixel_box(b: [f32; 4]) -> [i64; 4] {
    const LIMIT: f32 = (1 << 30) as f32;
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            _mm_add_epi32, _mm_and_si128, _mm_castps_si128, _mm_cmpgt_ps, _mm_cmplt_ps,
            _mm_cvtepi32_ps, _mm_cvttps_epi32, _mm_loadu_ps, _mm_max_ps, _mm_min_ps, _mm_set1_ps,
            _mm_setr_epi32, _mm_storeu_si128, _mm_sub_epi32,
        };
        // SAFETY: SSE2 is part of x86_64; the load reads four floats, the store writes four
        // integers into a four-integer array.
        unsafe {
            let v = _mm_min_ps(
                _mm_max_ps(_mm_loadu_ps(b.as_ptr()), _mm_set1_ps(-LIMIT)),
                _mm_set1_ps(LIMIT),
            );
            let t = _mm_cvttps_epi32(v);
            let tf = _mm_cvtepi32_ps(t);
            // A true compare is all ones (−1): the ceil lanes (0, 1) subtract it where the
            // truncation fell below, the floor lanes (2, 3) add it where it rose above.
            let up = _mm_and_si128(
                _mm_castps_si128(_mm_cmplt_ps(tf, v)),
                _mm_setr_epi32(-1, -1, 0, 0),
            );
            let down = _mm_and_si128(
                _mm_castps_si128(_mm_cmpgt_ps(tf, v)),
                _mm_setr_epi32(0, 0, -1, -1),
            );
            let r = _mm_add_epi32(_mm_sub_epi32(t, up), down);
            let mut out = [0i32; 4];
            _mm_storeu_si128(out.as_mut_ptr().cast(), r);
            out.map(i64::from)
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let c = |x: f32| x.clamp(-LIMIT, LIMIT);
        [ceil(c(b[0])), ceil(c(b[1])), floor(c(b[2])), floor(c(b[3]))]
    }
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
    s: &[[f32; 3]; 3],
    in_link: &[[f32; 3]; 3],
    link: u32,
    inv_depth: &mut [f32],
    out: &mut Band,
) {
    let area =
        (s[1][0] - s[0][0]) * (s[2][1] - s[0][1]) - (s[1][1] - s[0][1]) * (s[2][0] - s[0][0]);
    if area.abs() < 1e-12 || !area.is_finite() || area * t.cull > 0.0 {
        return;
    }
    let (mut lo_x, mut hi_x, mut lo_y, mut hi_y) = (s[0][0], s[0][0], s[0][1], s[0][1]);
    for p in &s[1..] {
        lo_x = lo_x.min(p[0]);
        hi_x = hi_x.max(p[0]);
        lo_y = lo_y.min(p[1]);
        hi_y = hi_y.max(p[1]);
    }
    let [cx, cy, fx, fy] = pixel_box([lo_x, lo_y, hi_x, hi_y]);
    let x0 = cx.max(0);
    let x1 = fx.min(t.width - 1);
    let y0 = cy.max(t.y0);
    let y1 = fy.min(t.y1 - 1);
    if x0 > x1 || y0 > y1 {
        return;
    }
    raster_box(t, s, in_link, link, area, [x0, x1, y0, y1], inv_depth, out);
}

/// [`raster`] past its tests: a triangle of signed `area` (finite, not culled) whose pixel
/// box, clipped to the image and the band, is `[x0, x1, y0, y1]` (not empty).
#[inline]
#[allow(clippy::too_many_arguments)]
fn raster_box(
    t: &Target,
    s: &[[f32; 3]; 3],
    in_link: &[[f32; 3]; 3],
    link: u32,
    area: f32,
    [x0, x1, y0, y1]: [i64; 4],
    inv_depth: &mut [f32],
    out: &mut Band,
) {
    // A coverage render writes every covered pixel nearer than the far plane, which all of a
    // triangle's pixels are when its corners are well inside it (its depths interpolate
    // theirs); else each pixel's depth is checked against the far plane alone.
    let coverage = (t.readback == Readback::Coverage).then(|| s.iter().all(|v| v[2] > 2.0 / FAR_M));
    // Edge k is opposite vertex k; e_k(p) / area is vertex k's barycentric weight.
    let inv_area = 1.0 / area;
    let w = t.width as usize;
    let narrow = (x1 - x0 + 1) * (y1 - y0 + 1) > t.narrow_above;
    let mut slopes = [(0.0f32, 0.0f32, None); 3];
    if narrow {
        let (ex, ey) = (
            |a: f32| (x0 as f32 - a).abs().max((x1 as f32 - a).abs()),
            |a: f32| (y0 as f32 - a).abs().max((y1 as f32 - a).abs()),
        );
        for (e, (a, b)) in [(1, 2), (2, 0), (0, 1)].into_iter().enumerate() {
            let d = s[b][1] - s[a][1];
            let dx = s[b][0] - s[a][0];
            // The f32 edge value below is off by at most ~4 ulp of its terms' magnitudes
            // (bound 1e-6 of their sum): in x, that over |d|, plus a pixel. An edge whose
            // margin is wide (nearly parallel to the rows, or far off the image) does not
            // narrow the rows.
            let margin = 1.0 + 1e-6 * (dx.abs() * ey(s[a][1]) + d.abs() * ex(s[a][0])) / d.abs();
            let usable = d != 0.0 && margin < 4.0;
            slopes[e] = (d, dx / d, usable.then_some(margin));
        }
    }
    for y in y0..=y1 {
        let yf = y as f32;
        let (mut xs, mut xe) = (x0, x1);
        if narrow {
            // Where each edge's weight can be ≥ 0, widened by its margin: the exact test
            // below still sees every pixel it would have seen over the whole box.
            for (e, &(d, inv_slope, margin)) in slopes.iter().enumerate() {
                let a = [1, 2, 0][e];
                let xb = s[a][0] + inv_slope * (yf - s[a][1]);
                let Some(m) = margin.filter(|_| xb.is_finite()) else {
                    continue;
                };
                if (d > 0.0) == (area > 0.0) {
                    xe = xe.min(floor(xb + m));
                } else {
                    xs = xs.max(ceil(xb - m));
                }
            }
        }
        let row = (y - t.y0) as usize * w;
        // The edges' row terms, as the per-pixel expression forms them.
        let r = [
            (s[2][0] - s[1][0]) * (yf - s[1][1]),
            (s[0][0] - s[2][0]) * (yf - s[2][1]),
            (s[1][0] - s[0][0]) * (yf - s[0][1]),
        ];
        let mut x = xs;
        #[cfg(target_arch = "x86_64")]
        while x <= xe {
            // Four pixels at once, each lane the scalar arithmetic below (so the same bits);
            // on a row's last one to three pixels (most rows of the refinement's triangles are
            // that short) the lanes past its end are masked off.
            let (covered, b) = weights4(s, &r, inv_area, x as f32);
            let mut covered = covered & ((1 << (xe - x + 1).min(4)) - 1);
            let px = row + x as usize;
            if coverage == Some(true) {
                // All of the triangle nearer than the far plane: a covered pixel is only its
                // link written (what `write_fragment` does), four at once where all are.
                if covered == 0b1111 {
                    out.link[px..px + 4].fill(link);
                    covered = 0;
                }
                while covered != 0 {
                    out.link[px + covered.trailing_zeros() as usize] = link;
                    covered &= covered - 1;
                }
            }
            while covered != 0 {
                let lane = covered.trailing_zeros() as usize;
                covered &= covered - 1;
                let bl = [b[0][lane], b[1][lane], b[2][lane]];
                write_fragment(t, coverage, s, in_link, link, px + lane, bl, inv_depth, out);
            }
            x += 4;
        }
        #[cfg(not(target_arch = "x86_64"))]
        while x <= xe {
            let xf = x as f32;
            let b0 = (r[0] - (s[2][1] - s[1][1]) * (xf - s[1][0])) * inv_area;
            let b1 = (r[1] - (s[0][1] - s[2][1]) * (xf - s[2][0])) * inv_area;
            let b2 = (r[2] - (s[1][1] - s[0][1]) * (xf - s[0][0])) * inv_area;
            if !(b0 < 0.0 || b1 < 0.0 || b2 < 0.0) {
                write_fragment(
                    t,
                    coverage,
                    s,
                    in_link,
                    link,
                    row + x as usize,
                    [b0, b1, b2],
                    inv_depth,
                    out,
                );
            }
            x += 1;
        }
    }
}

/// The barycentric weights `e_k · (1/area)` of pixels `x0 .. x0 + 4` on a row (`r`: the
/// edges' row terms) and the lanes whose three weights are all not negative, with SSE:
/// every lane the scalar expression `(r_k − d_k·(x − a_k))·(1/area)`.
#[cfg(target_arch = "x86_64")]
#[inline]
fn weights4(s: &[[f32; 3]; 3], r: &[f32; 3], inv_area: f32, x0: f32) -> (i32, [[f32; 4]; 3]) {
    use std::arch::x86_64::{
        _mm_and_ps, _mm_cmpnlt_ps, _mm_movemask_ps, _mm_mul_ps, _mm_set1_ps, _mm_setr_ps,
        _mm_setzero_ps, _mm_storeu_ps, _mm_sub_ps,
    };
    let mut b = [[0.0f32; 4]; 3];
    // SAFETY: SSE is part of x86_64; the stores write four floats into four-float arrays.
    unsafe {
        let xv = _mm_setr_ps(x0, x0 + 1.0, x0 + 2.0, x0 + 3.0);
        let ia = _mm_set1_ps(inv_area);
        let zero = _mm_setzero_ps();
        let mut mask = _mm_cmpnlt_ps(zero, zero);
        for (k, (a, bb)) in [(1, 2), (2, 0), (0, 1)].into_iter().enumerate() {
            let d = _mm_set1_ps(s[bb][1] - s[a][1]);
            let e = _mm_sub_ps(
                _mm_set1_ps(r[k]),
                _mm_mul_ps(d, _mm_sub_ps(xv, _mm_set1_ps(s[a][0]))),
            );
            let w = _mm_mul_ps(e, ia);
            mask = _mm_and_ps(mask, _mm_cmpnlt_ps(w, zero));
            _mm_storeu_ps(b[k].as_mut_ptr(), w);
        }
        (_mm_movemask_ps(mask), b)
    }
}

/// A covered pixel `px` with barycentric weights `b`: the depth test (nearer wins; at equal
/// depth the earlier-drawn link, the mesh being ordered by link, so a layered render keeps
/// what a full render keeps) and the targets' writes. A coverage render (`coverage`: whether
/// the whole triangle is nearer than the far plane) writes the link wherever the pixel is
/// nearer than the far plane, without a depth test.
#[inline]
#[allow(clippy::too_many_arguments)]
fn write_fragment(
    t: &Target,
    coverage: Option<bool>,
    s: &[[f32; 3]; 3],
    in_link: &[[f32; 3]; 3],
    link: u32,
    px: usize,
    b: [f32; 3],
    inv_depth: &mut [f32],
    out: &mut Band,
) {
    if let Some(near) = coverage {
        if near || b[0] * s[0][2] + b[1] * s[1][2] + b[2] * s[2][2] > 1.0 / FAR_M {
            out.link[px] = link;
        }
        return;
    }
    let iz = b[0] * s[0][2] + b[1] * s[1][2] + b[2] * s[2][2];
    if !(iz > inv_depth[px] || (iz == inv_depth[px] && link < out.link[px])) {
        return;
    }
    inv_depth[px] = iz;
    out.link[px] = link;
    if t.readback.depth() {
        let z = 1.0 / iz;
        out.depth_m[px] = z;
        if t.readback.points() {
            let (p0, p1, p2) = (b[0] * s[0][2] * z, b[1] * s[1][2] * z, b[2] * s[2][2] * z);
            out.point_in_link[px] =
                [0, 1, 2].map(|k| p0 * in_link[0][k] + p1 * in_link[1][k] + p2 * in_link[2][k]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Xorshift uniform numbers in [0, 1) from `seed` (as f32 they are the same values as
    /// dividing the state's top bits in f32: a power-of-two scale of one rounding).
    fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// A cube wound outward, a cube wound inward and an open box (a cube less one face) in one
    /// link: both cubes are culled, the inward one rewound to face out, the box kept whole.
    #[test]
    fn closed_parts_go_first_wound_outward() {
        // A unit cube's 12 triangles, counter-clockwise seen from outside, offset by `o`.
        let cube = |o: f32, positions: &mut Vec<[f32; 3]>| -> Vec<u32> {
            let base = positions.len() as u32;
            for c in 0..8u32 {
                let b = |k: u32| if c >> k & 1 == 1 { 1.0 } else { 0.0 };
                positions.push([o + b(0), b(1), b(2)]);
            }
            let faces = [
                [0, 2, 3, 1], // z = 0, seen from −z
                [4, 5, 7, 6], // z = 1
                [0, 1, 5, 4], // y = 0
                [2, 6, 7, 3], // y = 1
                [0, 4, 6, 2], // x = 0
                [1, 3, 7, 5], // x = 1
            ];
            faces
                .iter()
                .flat_map(|f| [f[0], f[1], f[2], f[0], f[2], f[3]])
                .map(|i| base + i)
                .collect()
        };
        let mut positions = Vec::new();
        let outward = cube(0.0, &mut positions);
        let inward: Vec<u32> = cube(3.0, &mut positions)
            .chunks_exact(3)
            .flat_map(|t| [t[0], t[2], t[1]])
            .collect();
        let open_box: Vec<u32> = cube(6.0, &mut positions)[6..].to_vec();
        let volume = |tris: &[u32]| -> f32 {
            tris.chunks_exact(3)
                .map(|t| {
                    let p = |k: usize| Vec3A::from_array(positions[t[k] as usize]);
                    p(0).dot(p(1).cross(p(2))) / 6.0
                })
                .sum()
        };
        assert!(volume(&outward) > 0.9 && volume(&inward) < -0.9);
        let mut indices: Vec<u32> = [open_box.clone(), inward.clone(), outward.clone()].concat();
        let culled = closed_first(&positions, &mut indices);
        assert_eq!(culled, 24, "both cubes, not the open box");
        let (closed, open) = indices.split_at(culled * 3);
        assert_eq!(open, &open_box[..], "the open box as it was");
        assert!(
            (volume(&closed[..36]) - 1.0).abs() < 1e-5,
            "the inward cube, rewound"
        );
        assert!(
            (volume(&closed[36..]) - 1.0).abs() < 1e-5,
            "the outward cube, as it was"
        );
        assert_eq!(&closed[36..], &outward[..]);
    }

    /// Solving rows for their spans changes no pixel, a silhouette readback keeps the links
    /// and depths a full one keeps and a coverage readback the pixels covered: random
    /// triangles (slivers, huge ones, vertices far off the image or beyond the far plane, both
    /// windings, equal depths) rasterized with and without spans, as coverage, as silhouettes
    /// and with every target, give the same bits in every target they share.
    /// The box's pixel bounds in one SSE pass are the scalar `ceil` / `floor` of each
    /// coordinate within ±2³⁰, and clip to an image the same way beyond: random values from
    /// hundredths of a pixel to 10¹⁸, both signs, integers and half-integers included. (Past
    /// i64's range the scalar `ceil` and `floor` wrap; the projections never get there: a vertex
    /// in front of the near plane lands within `f·|x|/near` pixels of the centre.)
    #[test]
    fn pixel_box_is_ceil_and_floor() {
        let mut rnd = uniform(0x9e37_79b9_7f4a_7c15u64);
        for k in 0..20000 {
            let v: [f32; 4] = std::array::from_fn(|_| {
                let mag = 10f64.powf(rnd() * 20.0 - 2.0);
                let x = if rnd() < 0.5 { -mag } else { mag };
                match k % 4 {
                    0 => x.round() as f32,
                    1 => (x.round() + 0.5) as f32,
                    _ => x as f32,
                }
            });
            let got = pixel_box(v);
            let want = [ceil(v[0]), ceil(v[1]), floor(v[2]), floor(v[3])];
            for l in 0..4 {
                if v[l].abs() < (1 << 30) as f32 {
                    assert_eq!(got[l], want[l], "{v:?} lane {l}");
                }
                // Clipped to a 640-pixel image the two agree everywhere.
                let clip = |x: i64| if l < 2 { x.max(0) } else { x.min(639) };
                let (g, w) = (clip(got[l]), clip(want[l]));
                assert!(
                    g == w || (g > 639 && w > 639) || (g < 0 && w < 0),
                    "{v:?} lane {l}: {g} vs {w}"
                );
            }
        }
    }

    /// The four-pixel pass is the scalar per-pixel test, lane by lane, bit for bit: its
    /// weights and which lanes it calls covered (what lets the rasterizer run it on a row's
    /// last one to three pixels too, the lanes past the row masked off). Random triangles of
    /// every size and winding, pixels across and beside them.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn four_pixel_weights_are_the_scalar_weights() {
        let mut rnd = {
            let mut u = uniform(0x2545_f491_4f6c_dd1du64);
            move || u() as f32
        };
        let (mut covered_lanes, mut lanes) = (0, 0);
        for t in 0..3000 {
            let spread = [3.0, 30.0, 300.0][t % 3];
            let s: [[f32; 3]; 3] =
                std::array::from_fn(|_| [rnd() * spread, rnd() * spread, 0.5 + rnd()]);
            let area = (s[1][0] - s[0][0]) * (s[2][1] - s[0][1])
                - (s[1][1] - s[0][1]) * (s[2][0] - s[0][0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let inv_area = 1.0 / area;
            let yf = (rnd() * spread).floor();
            let r = [
                (s[2][0] - s[1][0]) * (yf - s[1][1]),
                (s[0][0] - s[2][0]) * (yf - s[2][1]),
                (s[1][0] - s[0][0]) * (yf - s[0][1]),
            ];
            let x0 = (rnd() * spread).floor() - 2.0;
            let (covered, b) = weights4(&s, &r, inv_area, x0);
            #[allow(clippy::needless_range_loop)] // `lane` indexes three arrays and the bits.
            for lane in 0..4 {
                let xf = x0 + lane as f32;
                let w = [
                    (r[0] - (s[2][1] - s[1][1]) * (xf - s[1][0])) * inv_area,
                    (r[1] - (s[0][1] - s[2][1]) * (xf - s[2][0])) * inv_area,
                    (r[2] - (s[1][1] - s[0][1]) * (xf - s[0][0])) * inv_area,
                ];
                for k in 0..3 {
                    assert_eq!(
                        b[k][lane].to_bits(),
                        w[k].to_bits(),
                        "triangle {t} lane {lane}"
                    );
                }
                let inside = !(w[0] < 0.0 || w[1] < 0.0 || w[2] < 0.0);
                assert_eq!(
                    covered & (1 << lane) != 0,
                    inside,
                    "triangle {t} lane {lane}"
                );
                covered_lanes += usize::from(inside);
                lanes += 1;
            }
        }
        // Both outcomes are exercised.
        assert!(
            covered_lanes > lanes / 20 && covered_lanes < lanes / 2,
            "{covered_lanes}/{lanes}"
        );
    }

    /// The four-triangle set-up is the scalar one, lane by lane: which triangles are drawn,
    /// clipped or dropped (behind the near plane, off the image or the band, degenerate, culled
    /// by their winding, an empty pixel box, a non-finite corner), and the drawn ones' areas
    /// and pixel boxes bit for bit. Random triangles of every size, across the image's and the
    /// band's edges, the culled range ending inside a quad.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn four_triangle_setup_is_the_scalar_setup() {
        let mut rnd = {
            let mut u = uniform(0x9e37_79b9_7f4a_7c15u64);
            move || u() as f32
        };
        let (width, y0, y1) = (64i64, 10i64, 40i64);
        let bounds = Bounds {
            right: width as f32 - 1.0,
            top: y0 as f32,
            bottom: (y1 - 1) as f32,
            width,
            y0,
            y1,
        };
        let mut tally = [0usize; 3];
        for q in 0..4000 {
            let spread = [2.0, 8.0, 40.0, 200.0][q % 4];
            let screen: Vec<[f32; 4]> = (0..12)
                .map(|_| {
                    let mut v = [
                        rnd() * spread - spread / 4.0 + rnd() * 60.0,
                        rnd() * spread - spread / 4.0 + rnd() * 50.0,
                        0.5 + rnd(),
                        f32::from(u8::from(rnd() < 0.05)),
                    ];
                    match (rnd() * 200.0) as u32 {
                        0 => v[0] = f32::NAN,
                        1 => v[1] = f32::INFINITY,
                        2 => v[0] = v[0].round(),
                        _ => {}
                    }
                    v
                })
                .collect();
            // Some quads repeat a corner: degenerate triangles.
            let quad: Vec<u32> = (0..12u32)
                .map(|i| if q % 7 == 0 && i % 3 == 2 { i - 1 } else { i })
                .collect();
            let first = 4 * (q % 5);
            let culled = (q * 3) % 23;
            let set = setup4(&screen, &quad, first, culled, &bounds);
            for lane in 0..4 {
                let [a, b, c] = [0, 1, 2].map(|k| screen[quad[lane * 3 + k] as usize]);
                let behind = (a[3] + b[3] + c[3]) as usize;
                assert_eq!(set.clip & (1 << lane) != 0, behind > 0 && behind < 3);
                let off = (a[0] < 0.0 && b[0] < 0.0 && c[0] < 0.0)
                    || (a[1] < bounds.top && b[1] < bounds.top && c[1] < bounds.top)
                    || (a[0] > bounds.right && b[0] > bounds.right && c[0] > bounds.right)
                    || (a[1] > bounds.bottom && b[1] > bounds.bottom && c[1] > bounds.bottom);
                let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
                let cull = if first + lane < culled { 1.0 } else { 0.0 };
                let area_ok = !(area.abs() < 1e-12 || !area.is_finite() || area * cull > 0.0);
                let (mut lo, mut hi) = ([a[0], a[1]], [a[0], a[1]]);
                for p in [b, c] {
                    lo = [lo[0].min(p[0]), lo[1].min(p[1])];
                    hi = [hi[0].max(p[0]), hi[1].max(p[1])];
                }
                let [cx, cy, fx, fy] = pixel_box([lo[0], lo[1], hi[0], hi[1]]);
                let bx = [cx.max(0), fx.min(width - 1), cy.max(y0), fy.min(y1 - 1)];
                let draw = behind == 0 && !off && area_ok && bx[0] <= bx[1] && bx[2] <= bx[3];
                assert_eq!(set.draw & (1 << lane) != 0, draw, "quad {q} lane {lane}");
                if draw {
                    assert_eq!(
                        set.area[lane].to_bits(),
                        area.to_bits(),
                        "quad {q} lane {lane}"
                    );
                    assert_eq!(set.boxes[lane], bx, "quad {q} lane {lane}");
                }
                let verdict = match (draw, behind > 0) {
                    (true, _) => 0,
                    (false, true) => 1,
                    (false, false) => 2,
                };
                tally[verdict] += 1;
            }
        }
        // Every verdict is exercised.
        assert!(tally.iter().all(|&n| n > 500), "{tally:?}");
    }

    #[test]
    fn row_spans_and_readbacks_change_no_pixel() {
        let (w, h) = (64u32, 48u32);
        let mut rnd = {
            let mut u = uniform(0x2545_f491_4f6c_dd1du64);
            move || u() as f32
        };
        let configs = [
            (Readback::All, i64::MAX),
            (Readback::All, 0),
            (Readback::Silhouette, i64::MAX),
            (Readback::Silhouette, 0),
            (Readback::Coverage, i64::MAX),
            (Readback::Coverage, 0),
        ];
        let mut outs = configs.map(|_| RenderOutput::new(w, h));
        let mut depth = configs.map(|_| vec![1.0 / FAR_M; (w * h) as usize]);
        let mut covered = 0;
        for t in 0..4000 {
            let spread = [2.0, 40.0, 400.0, 5000.0][t % 4];
            let centre = [rnd() * w as f32, rnd() * h as f32];
            let mut s = [[0.0f32; 3]; 3];
            for (c, v) in s.iter_mut().enumerate() {
                *v = [
                    centre[0] + (rnd() - 0.5) * spread,
                    centre[1] + (rnd() - 0.5) * spread * if t % 3 == 0 { 0.01 } else { 1.0 },
                    // Every seventh triangle at one depth: ties go to the earlier link; every
                    // eleventh reaching beyond the far plane (1/z < 1/FAR_M) at a corner.
                    if t % 11 == 0 && c == 0 {
                        0.1 / FAR_M
                    } else if t % 7 == 0 {
                        0.5
                    } else {
                        0.2 + rnd()
                    },
                ];
            }
            let in_link = [
                [rnd(), rnd(), rnd()],
                [rnd(), rnd(), rnd()],
                [rnd(), rnd(), rnd()],
            ];
            for (k, &(readback, narrow_above)) in configs.iter().enumerate() {
                let target = Target {
                    width: w as i64,
                    y0: 0,
                    y1: h as i64,
                    readback,
                    cull: 0.0,
                    narrow_above,
                };
                raster(
                    &target,
                    &s,
                    &in_link,
                    1 + (t % 5) as u32,
                    &mut depth[k],
                    &mut Band {
                        link: &mut outs[k].link,
                        depth_m: &mut outs[k].depth_m,
                        point_in_link: &mut outs[k].point_in_link,
                    },
                );
            }
            covered += usize::from(outs[0].link.iter().any(|&l| l != 0));
            for k in 1..configs.len() {
                if configs[k].0 == Readback::Coverage {
                    // The same pixels covered, by whichever link.
                    let robot =
                        |o: &RenderOutput| o.link.iter().map(|&l| l != 0).collect::<Vec<_>>();
                    assert_eq!(
                        robot(&outs[0]),
                        robot(&outs[k]),
                        "triangle {t}, {:?}",
                        configs[k]
                    );
                    continue;
                }
                assert_eq!(outs[0].link, outs[k].link, "triangle {t}, {:?}", configs[k]);
                assert!(depth[0]
                    .iter()
                    .zip(&depth[k])
                    .all(|(a, b)| a.to_bits() == b.to_bits()));
            }
            let bits = |o: &RenderOutput| {
                o.point_in_link
                    .iter()
                    .flatten()
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&outs[0]), bits(&outs[1]));
            if t % 50 == 49 {
                for (o, d) in outs.iter_mut().zip(&mut depth) {
                    o.link.fill(0);
                    d.fill(1.0 / FAR_M);
                }
            }
        }
        assert!(covered > 1000, "{covered}");
    }
}
