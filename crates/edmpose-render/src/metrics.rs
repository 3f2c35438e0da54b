//! Silhouette comparison: IoU and boundary distance.

/// Intersection over union of two binary masks of equal size (`true` = robot).
pub fn iou(a: &[bool], b: &[bool]) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        inter += (x && y) as usize;
        union += (x || y) as usize;
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

/// Boundary pixels of a mask (robot pixels with a 4-neighbour outside it or the image).
pub fn boundary(mask: &[bool], width: u32, height: u32) -> Vec<(i32, i32)> {
    let (w, h) = (width as i32, height as i32);
    let at = |x: i32, y: i32| x >= 0 && y >= 0 && x < w && y < h && mask[(y * w + x) as usize];
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if at(x, y) && !(at(x - 1, y) && at(x + 1, y) && at(x, y - 1) && at(x, y + 1)) {
                out.push((x, y));
            }
        }
    }
    out
}

/// Symmetric boundary distance in pixels: (mean, max) over both boundaries of the distance
/// to the nearest boundary pixel of the other mask.
pub fn boundary_distance(a: &[bool], b: &[bool], width: u32, height: u32) -> (f64, f64) {
    let ba = boundary(a, width, height);
    let bb = boundary(b, width, height);
    if ba.is_empty() || bb.is_empty() {
        return (f64::INFINITY, f64::INFINITY);
    }
    let nearest = |p: &(i32, i32), set: &[(i32, i32)]| {
        set.iter()
            .map(|q| (((p.0 - q.0).pow(2) + (p.1 - q.1).pow(2)) as f64).sqrt())
            .fold(f64::INFINITY, f64::min)
    };
    let (mut sum, mut max, mut n) = (0.0, 0.0f64, 0usize);
    for (from, to) in [(&ba, &bb), (&bb, &ba)] {
        for p in from.iter() {
            let d = nearest(p, to);
            sum += d;
            max = max.max(d);
            n += 1;
        }
    }
    (sum / n as f64, max)
}
