// Silhouette renderer: per pixel, the link index (+1; 0 = background), the camera-frame depth
// (metres) and the surface point in its link's frame (metres).
//
// Projection is the exact pinhole of DREAM: pixel u = fx·x/z + cx has its centre at window
// coordinate u + 0.5, so a rendered pixel lines up with `projected_location`.
// MAX_LINKS is substituted when the pipeline is built.

struct View {
    // fx, fy, cx, cy
    focal_centre: vec4<f32>,
    // width, height, near, far
    size_clip: vec4<f32>,
    camera_from_link: array<mat4x4<f32>, MAX_LINKS>,
};

@group(0) @binding(0) var<uniform> view: View;

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) @interpolate(flat) link: u32,
    @location(1) point_in_link: vec3<f32>,
    @location(2) depth: f32,
};

@vertex
fn vs_main(@location(0) position: vec3<f32>, @location(1) link: u32) -> VsOut {
    let p = view.camera_from_link[link] * vec4<f32>(position, 1.0);
    let fx = view.focal_centre.x;
    let fy = view.focal_centre.y;
    let cx = view.focal_centre.z;
    let cy = view.focal_centre.w;
    let w = view.size_clip.x;
    let h = view.size_clip.y;
    let near = view.size_clip.z;
    let far = view.size_clip.w;
    let z = p.z;
    // u·z and v·z, shifted by half a pixel to window coordinates.
    let uz = fx * p.x + (cx + 0.5) * z;
    let vz = fy * p.y + (cy + 0.5) * z;
    var out: VsOut;
    out.clip = vec4<f32>(
        uz * (2.0 / w) - z,
        z - vz * (2.0 / h),
        far * (z - near) / (far - near),
        z,
    );
    out.link = link;
    out.point_in_link = position;
    out.depth = z;
    return out;
}

struct FsOut {
    @location(0) link: u32,
    @location(1) depth: f32,
    @location(2) point: vec4<f32>,
};

@fragment
fn fs_main(in: VsOut) -> FsOut {
    var out: FsOut;
    out.link = in.link + 1u;
    out.depth = in.depth;
    out.point = vec4<f32>(in.point_in_link, 1.0);
    return out;
}

// Link index only: the silhouette pipeline for searches that need no surface points.
@fragment
fn fs_link(in: VsOut) -> @location(0) u32 {
    return in.link + 1u;
}
