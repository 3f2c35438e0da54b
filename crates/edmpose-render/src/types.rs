//! What every backend shares: the pose to render ([`Hypothesis`]), what to read back
//! ([`Readback`]), the output buffers ([`RenderOutput`]), the tally of what was rendered, the
//! merged mesh both backends draw, and the checks every call makes. The backends
//! (`gpu.rs`, `cpu.rs`) and the front (`renderer.rs`) depend on it, never the other way.

use edmpose_geometry::PinholeIntrinsics;
use edmpose_robot::LinkMesh;
use nalgebra::Isometry3;

use crate::RenderError;

/// One pose to render.
#[derive(Debug, Clone, Copy)]
pub struct Hypothesis<'a> {
    /// Chain joints, radians.
    pub joints: &'a [f64],
    /// Held (off-chain) joint values in [`edmpose_robot::RobotModel::held_joints`] order, or empty for their
    /// defaults.
    pub held: &'a [f64],
    pub camera_from_base: Isometry3<f64>,
}

impl<'a> Hypothesis<'a> {
    /// `joints` seen from `camera_from_base`, the held joints at their defaults.
    pub fn new(joints: &'a [f64], camera_from_base: Isometry3<f64>) -> Self {
        Self {
            joints,
            held: &[],
            camera_from_base,
        }
    }

    /// The same with the held joints at `held`.
    pub fn with_held(self, held: &'a [f64]) -> Self {
        Self { held, ..self }
    }
}

/// What a render reads back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readback {
    /// Only where the robot is: `link` is nonzero on every pixel it covers, holding one of
    /// the links there, not necessarily the nearest (the CPU rasterizer skips the depth test;
    /// a GPU writes the nearest, as for [`Readback::Silhouette`]). The cheapest, for scoring
    /// binary silhouettes.
    Coverage,
    /// The link index only, from a pipeline that writes nothing else.
    Silhouette,
    /// Link index and depth.
    Depth,
    /// Link index, depth and the surface point in its link's frame.
    All,
}

impl Readback {
    /// Whether the depth is read back (and so the depth test is needed).
    pub fn depth(self) -> bool {
        matches!(self, Readback::Depth | Readback::All)
    }

    /// Whether the surface points are read back.
    pub fn points(self) -> bool {
        self == Readback::All
    }
}

/// A rendered image, row-major, `width × height`.
#[derive(Debug, Clone)]
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// Link index + 1 per pixel; 0 = background.
    pub link: Vec<u32>,
    /// Camera-frame depth, metres (0 on background).
    pub depth_m: Vec<f32>,
    /// Surface point in its link's frame, metres (0 on background).
    pub point_in_link: Vec<[f32; 3]>,
}

impl RenderOutput {
    /// Buffers sized for `width × height`.
    pub fn new(width: u32, height: u32) -> Self {
        let n = (width * height) as usize;
        Self {
            width,
            height,
            link: vec![0; n],
            depth_m: vec![0.0; n],
            point_in_link: vec![[0.0; 3]; n],
        }
    }

    /// Whether pixel `(x, y)` shows the robot.
    pub fn is_robot(&self, x: u32, y: u32) -> bool {
        self.link[(y * self.width + x) as usize] != 0
    }

    /// Number of robot pixels.
    pub fn area(&self) -> usize {
        self.link.iter().filter(|&&l| l != 0).count()
    }
}

pub(crate) const NEAR_M: f32 = 0.05;

pub(crate) const FAR_M: f32 = 50.0;

/// What a renderer has rendered: full renders (every link rasterized), layered ones (only the
/// links that move across their batch, over a layer of the still ones drawn once per batch)
/// and the pixels they could touch (the whole image for a full render and for each batch's
/// layer, the moving links' rectangle for a layered one); and how many of those renders and
/// layers the CPU rasterizer split into bands of rows over its threads.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderTally {
    pub full: u64,
    pub partial: u64,
    pub pixels: u64,
    pub banded: u64,
}

/// All links' meshes in one vertex list (link frame) with each vertex's link and the
/// triangles' indices into it: what either backend draws.
pub(crate) struct MergedMesh {
    pub positions: Vec<[f32; 3]>,
    pub links: Vec<u32>,
    pub indices: Vec<u32>,
}

impl MergedMesh {
    /// # Errors
    /// [`RenderError::NoGeometry`] when there is no triangle, [`RenderError::BadMesh`] when
    /// a triangle names a vertex its mesh does not have.
    pub fn new(meshes: &[LinkMesh]) -> Result<Self, RenderError> {
        let (mut positions, mut links, mut indices) = (Vec::new(), Vec::new(), Vec::new());
        // Ordered by link (stably): the draw order that decides equal-depth ties, so that a
        // layered render (the still links first) keeps what a full render keeps.
        let mut ordered: Vec<&LinkMesh> = meshes.iter().collect();
        ordered.sort_by_key(|m| m.link);
        // Only the vertices a triangle uses, in their order: a simplified mesh keeps its
        // source's whole vertex list (the CPU rasterizer transforms every vertex of a drawn
        // link, and bounds a link by its vertices).
        let mut remap: Vec<u32> = Vec::new();
        for m in ordered {
            remap.clear();
            remap.resize(m.positions.len(), u32::MAX);
            for &i in &m.indices {
                if let Some(r) = remap.get_mut(i as usize) {
                    *r = 0;
                } else {
                    return Err(RenderError::BadMesh {
                        link: m.link,
                        index: i as usize,
                        vertices: m.positions.len(),
                    });
                }
            }
            for (p, r) in m.positions.iter().zip(&mut remap) {
                if *r == 0 {
                    *r = positions.len() as u32;
                    positions.push(*p);
                    links.push(m.link as u32);
                }
            }
            indices.extend(m.indices.iter().map(|&i| remap[i as usize]));
        }
        if indices.is_empty() {
            return Err(RenderError::NoGeometry);
        }
        Ok(Self {
            positions,
            links,
            indices,
        })
    }
}

/// The checks every render call makes, on either backend.
pub(crate) fn check_call(
    intrinsics: &PinholeIntrinsics,
    (w, h): (u32, u32),
    max_batch: u32,
    hypotheses: &[Hypothesis],
    outputs: &[RenderOutput],
) -> Result<(), RenderError> {
    if intrinsics.width != w || intrinsics.height != h {
        return Err(RenderError::SizeMismatch {
            width: intrinsics.width,
            height: intrinsics.height,
            expected_width: w,
            expected_height: h,
        });
    }
    if hypotheses.len() > max_batch as usize {
        return Err(RenderError::BatchTooLarge {
            got: hypotheses.len(),
            max: max_batch as usize,
        });
    }
    if outputs.len() != hypotheses.len() {
        return Err(RenderError::OutputCount {
            got: outputs.len(),
            expected: hypotheses.len(),
        });
    }
    if let Some(o) = outputs.iter().find(|o| o.width != w || o.height != h) {
        return Err(RenderError::SizeMismatch {
            width: o.width,
            height: o.height,
            expected_width: w,
            expected_height: h,
        });
    }
    let pixels = (w * h) as usize;
    if let Some(o) = outputs.iter().find(|o| {
        o.link.len() != pixels || o.depth_m.len() != pixels || o.point_in_link.len() != pixels
    }) {
        return Err(RenderError::OutputBuffers {
            got: o.link.len().min(o.depth_m.len()).min(o.point_in_link.len()),
            expected: pixels,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mesh(link: usize, positions: &[[f32; 3]], indices: &[u32]) -> LinkMesh {
        LinkMesh {
            link,
            positions: positions.to_vec(),
            indices: indices.to_vec(),
            parts: 1,
        }
    }

    /// The merged mesh keeps only the vertices a triangle uses, in their order, each
    /// triangle on the same positions; links in link order; a triangle on a vertex its mesh
    /// lacks is an error naming the link.
    #[test]
    fn merging_drops_unused_vertices_and_keeps_every_triangle() {
        let p = |k: u32| [k as f32, 2.0 * k as f32, -(k as f32)];
        let all: Vec<[f32; 3]> = (0..8).map(p).collect();
        // Link 1 uses vertices 6, 1, 4 and 1, 4, 7 of eight; link 0 (given second) 0, 2, 3.
        let meshes = [
            mesh(1, &all, &[6, 1, 4, 1, 4, 7]),
            mesh(0, &all[..4], &[0, 2, 3]),
        ];
        let m = MergedMesh::new(&meshes).unwrap();
        assert_eq!(m.positions, vec![p(0), p(2), p(3), p(1), p(4), p(6), p(7)]);
        assert_eq!(m.links, vec![0, 0, 0, 1, 1, 1, 1]);
        let corners: Vec<[f32; 3]> = m.indices.iter().map(|&i| m.positions[i as usize]).collect();
        let want: Vec<[f32; 3]> = [0, 2, 3, 6, 1, 4, 1, 4, 7].map(p).into();
        assert_eq!(corners, want);
        let bad = MergedMesh::new(&[mesh(3, &all[..2], &[0, 1, 2])]);
        assert!(
            matches!(
                bad,
                Err(RenderError::BadMesh {
                    link: 3,
                    index: 2,
                    vertices: 2
                })
            ),
            "{:?}",
            bad.err()
        );
    }
}
