//! Simplified meshes for the refinement (meshoptimizer).

use edmpose_robot::LinkMesh;

/// Simplify every link mesh to about `ratio` of its triangles (meshoptimizer's simplifier,
/// error bound 1 % of the mesh extent; borders kept). Links with fewer than 64 triangles are
/// kept as they are.
pub fn simplify_meshes(meshes: &[LinkMesh], ratio: f32) -> Vec<LinkMesh> {
    meshes
        .iter()
        .map(|m| {
            if m.triangle_count() < 64 || ratio >= 1.0 {
                return m.clone();
            }
            let bytes: &[u8] = bytemuck::cast_slice(&m.positions);
            let adapter = meshopt::VertexDataAdapter::new(bytes, 12, 0).expect("12-byte positions");
            let target = ((m.indices.len() as f32 * ratio) as usize / 3 * 3).max(3 * 32);
            let indices = meshopt::simplify(
                &m.indices,
                &adapter,
                target,
                0.01,
                meshopt::SimplifyOptions::None,
                None,
            );
            LinkMesh {
                link: m.link,
                positions: m.positions.clone(),
                indices,
                parts: m.parts,
            }
        })
        .collect()
}
