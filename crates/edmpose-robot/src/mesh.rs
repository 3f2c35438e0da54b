//! Visual meshes as per-link triangle lists (link frame, metres, f32 for the GPU).

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Point3, Vector3};

use crate::{RobotError, RobotModel, VisualSpec};

/// All visual geometry of one link, merged, in the link's frame.
#[derive(Debug, Clone, Default)]
pub struct LinkMesh {
    /// Index of the link in [`RobotModel::links`].
    pub link: usize,
    /// Vertex positions in the link frame, metres.
    pub positions: Vec<[f32; 3]>,
    /// Triangle vertex indices into `positions`, three per triangle.
    pub indices: Vec<u32>,
    /// Number of parts (OBJ `o` objects and URDF primitives) merged.
    pub parts: usize,
}

impl LinkMesh {
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }

    fn push_vertex(&mut self, link_from_visual: &Isometry3<f64>, p: Point3<f64>) {
        let q = link_from_visual * p;
        self.positions.push([q.x as f32, q.y as f32, q.z as f32]);
    }
}

/// Load the visual geometry of every link (an empty mesh for links without visuals), in the
/// order of [`RobotModel::links`].
///
/// OBJ meshes load every `o` part, with the visual origin and scale applied; boxes, cylinders
/// and spheres are tessellated.
///
/// # Errors
/// [`RobotError::Mesh`] naming the link and file when a mesh does not load or is empty.
pub fn load_visual_meshes(model: &RobotModel) -> Result<Vec<LinkMesh>, RobotError> {
    model
        .links()
        .iter()
        .enumerate()
        .map(|(index, link)| {
            let mut mesh = LinkMesh {
                link: index,
                ..Default::default()
            };
            for visual in &link.visuals {
                add_visual(&link.name, visual, &mut mesh)?;
            }
            Ok(mesh)
        })
        .collect()
}

fn add_visual(link: &str, visual: &VisualSpec, mesh: &mut LinkMesh) -> Result<(), RobotError> {
    match visual {
        VisualSpec::Mesh {
            path,
            scale,
            link_from_visual,
        } => {
            let err = |message: String| RobotError::Mesh {
                link: link.to_string(),
                path: path.clone(),
                message,
            };
            let ext = path
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("")
                .to_ascii_lowercase();
            if ext != "obj" {
                return Err(err(format!(
                    "only OBJ meshes are supported (got .{ext}); convert it to OBJ"
                )));
            }
            let options = tobj::LoadOptions {
                triangulate: true,
                single_index: false,
                ignore_points: true,
                ignore_lines: true,
            };
            let (models, _materials) =
                tobj::load_obj(path, &options).map_err(|e| err(e.to_string()))?;
            let mut triangles = 0;
            for m in &models {
                let base = mesh.positions.len() as u32;
                let p = &m.mesh.positions;
                if p.len() % 3 != 0 || p.iter().any(|v| !v.is_finite()) {
                    return Err(err(format!("part `{}` has bad vertex positions", m.name)));
                }
                for v in p.chunks_exact(3) {
                    let local = Point3::new(
                        v[0] as f64 * scale.x,
                        v[1] as f64 * scale.y,
                        v[2] as f64 * scale.z,
                    );
                    mesh.push_vertex(link_from_visual, local);
                }
                let count = (p.len() / 3) as u32;
                for &i in &m.mesh.indices {
                    if i >= count {
                        return Err(err(format!("part `{}` indexes past its vertices", m.name)));
                    }
                    mesh.indices.push(base + i);
                }
                triangles += m.mesh.indices.len() / 3;
                mesh.parts += 1;
            }
            if triangles == 0 {
                return Err(err("no triangles".into()));
            }
        }
        VisualSpec::Box {
            size,
            link_from_visual,
        } => {
            let h = size * 0.5;
            let base = mesh.positions.len() as u32;
            for i in 0..8 {
                let s = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
                mesh.push_vertex(
                    link_from_visual,
                    Point3::new(s(1) * h.x, s(2) * h.y, s(4) * h.z),
                );
            }
            const FACES: [[u32; 4]; 6] = [
                [0, 2, 6, 4],
                [1, 5, 7, 3],
                [0, 4, 5, 1],
                [2, 3, 7, 6],
                [0, 1, 3, 2],
                [4, 6, 7, 5],
            ];
            for f in FACES {
                mesh.indices
                    .extend([f[0], f[1], f[2], f[0], f[2], f[3]].map(|k| base + k));
            }
            mesh.parts += 1;
        }
        VisualSpec::Cylinder {
            radius,
            length,
            link_from_visual,
        } => {
            const SEG: u32 = 32;
            let base = mesh.positions.len() as u32;
            for k in 0..SEG {
                let a = TAU * k as f64 / SEG as f64;
                for z in [-0.5 * length, 0.5 * length] {
                    mesh.push_vertex(
                        link_from_visual,
                        Point3::new(radius * a.cos(), radius * a.sin(), z),
                    );
                }
            }
            mesh.push_vertex(link_from_visual, Point3::new(0.0, 0.0, -0.5 * length));
            mesh.push_vertex(link_from_visual, Point3::new(0.0, 0.0, 0.5 * length));
            let (bottom, top) = (base + 2 * SEG, base + 2 * SEG + 1);
            for k in 0..SEG {
                let (a0, a1) = (base + 2 * k, base + 2 * k + 1);
                let (b0, b1) = (base + 2 * ((k + 1) % SEG), base + 2 * ((k + 1) % SEG) + 1);
                mesh.indices
                    .extend([a0, b0, b1, a0, b1, a1, bottom, b0, a0, top, a1, b1]);
            }
            mesh.parts += 1;
        }
        VisualSpec::Sphere {
            radius,
            link_from_visual,
        } => {
            const RINGS: u32 = 12;
            const SEG: u32 = 24;
            let base = mesh.positions.len() as u32;
            for r in 0..=RINGS {
                let phi = std::f64::consts::PI * r as f64 / RINGS as f64;
                for k in 0..SEG {
                    let a = TAU * k as f64 / SEG as f64;
                    let d = Vector3::new(phi.sin() * a.cos(), phi.sin() * a.sin(), phi.cos());
                    mesh.push_vertex(link_from_visual, Point3::from(d * *radius));
                }
            }
            for r in 0..RINGS {
                for k in 0..SEG {
                    let i0 = base + r * SEG + k;
                    let i1 = base + r * SEG + (k + 1) % SEG;
                    let j0 = i0 + SEG;
                    let j1 = i1 + SEG;
                    mesh.indices.extend([i0, j0, j1, i0, j1, i1]);
                }
            }
            mesh.parts += 1;
        }
    }
    Ok(())
}
