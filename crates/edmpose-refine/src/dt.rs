//! Exact Euclidean distance transforms (Felzenszwalb & Huttenlocher) and the signed distance
//! to a mask's boundary.

/// Add the parabola of column `q` (`f[q] + (x − q)²`) to the lower envelope `v[..=k]` of
/// earlier columns' parabolas (`v[j]` lowest from `z[j]` on, `z[k + 1] = +∞`; `k = None`: the
/// envelope is empty and `q` starts it); returns the envelope's new top.
#[inline]
fn push_parabola(f: &[f64], q: usize, v: &mut [usize], z: &mut [f64], k: Option<usize>) -> usize {
    let Some(mut k) = k else {
        v[0] = q;
        z[0] = f64::NEG_INFINITY;
        z[1] = f64::INFINITY;
        return 0;
    };
    loop {
        let p = v[k];
        let s = ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
        if s <= z[k] && k > 0 {
            k -= 1;
            continue;
        }
        if s <= z[k] {
            // k == 0 and the new parabola dominates from the start.
            v[0] = q;
            z[0] = f64::NEG_INFINITY;
            z[1] = f64::INFINITY;
            return 0;
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
        return k;
    }
}

/// 1D squared distance transform of `f` into `d` (lower envelope of parabolas).
fn edt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = push_parabola(f, 0, v, z, None);
    for q in 1..n {
        k = push_parabola(f, q, v, z, Some(k));
    }
    k = 0;
    for (q, out) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let dq = q as f64 - p as f64;
        *out = dq * dq + f[p];
    }
}

/// No seed in a column: the squared distance [`distance_to`]'s first pass reports there.
const BIG: f64 = 1e12;

/// The first pass of [`distance_to`]: each pixel's squared distance to the nearest seed in its
/// own column (`BIG` where the column has none), by one sweep down and one up over the rows,
/// all columns at once (contiguous memory). For a binary seed this is what the lower envelope
/// of parabolas gives on 0/`BIG` values, bit for bit: the distances are small integers.
fn column_distances(
    seed: &[bool],
    width: usize,
    height: usize,
    run: &mut Vec<u32>,
    grid: &mut [f64],
) {
    const NONE: u32 = u32::MAX;
    // Rows since the column's last seed, after this row.
    let advance = |r: u32, s: bool| match (s, r) {
        (true, _) => 0,
        (false, NONE) => NONE,
        (false, r) => r + 1,
    };
    let squared = |r: u32| {
        if r == NONE {
            BIG
        } else {
            f64::from(r) * f64::from(r)
        }
    };
    run.clear();
    run.resize(width, NONE);
    for y in 0..height {
        let (row, out) = (
            &seed[y * width..(y + 1) * width],
            &mut grid[y * width..(y + 1) * width],
        );
        for ((r, &s), g) in run.iter_mut().zip(row).zip(out) {
            *r = advance(*r, s);
            *g = squared(*r);
        }
    }
    run.fill(NONE);
    for y in (0..height).rev() {
        let (row, out) = (
            &seed[y * width..(y + 1) * width],
            &mut grid[y * width..(y + 1) * width],
        );
        for ((r, &s), g) in run.iter_mut().zip(row).zip(out) {
            *r = advance(*r, s);
            *g = g.min(squared(*r));
        }
    }
}

/// Reusable buffers for [`distance_to`].
#[derive(Debug, Clone, Default)]
pub struct DtWorkspace {
    f: Vec<f64>,
    d: Vec<f64>,
    v: Vec<usize>,
    z: Vec<f64>,
    grid: Vec<f64>,
    /// Per column: rows since the last seed above (then below) in the column sweep.
    run: Vec<u32>,
    /// [`signed_distance`]'s column distances to the background (`grid` holds the mask's).
    inside: Vec<f64>,
}

/// Euclidean distance (pixels) from every pixel to the nearest pixel where `seed` is true
/// (0 there; a large value everywhere if there is no seed), written into `out`.
pub fn distance_to(
    seed: &[bool],
    width: usize,
    height: usize,
    ws: &mut DtWorkspace,
    out: &mut [f64],
) {
    let n = width.max(height);
    ws.f.resize(n, 0.0);
    ws.d.resize(n, 0.0);
    ws.v.resize(n, 0);
    ws.z.resize(n + 1, 0.0);
    ws.grid.resize(width * height, 0.0);
    column_distances(seed, width, height, &mut ws.run, &mut ws.grid);
    // Then rows: the lower envelope of the columns' parabolas.
    for y in 0..height {
        ws.f[..width].copy_from_slice(&ws.grid[y * width..(y + 1) * width]);
        edt_1d(&ws.f[..width], &mut ws.d[..width], &mut ws.v, &mut ws.z);
        for x in 0..width {
            out[y * width + x] = ws.d[x].sqrt();
        }
    }
}

/// Signed distance (pixels) from each pixel centre to the mask's boundary, which runs along
/// the pixel edges between mask and background pixels: positive outside, negative inside, zero
/// on the boundary. So a pixel next to the boundary reads +0.5 outside and −0.5 inside (the
/// distance to the nearest pixel of the other kind, less the half pixel to the shared edge),
/// and the field's slope across the boundary is 1 like everywhere else.
///
/// The two transforms [`distance_to`] would run (to the mask, to its complement) share one
/// column sweep, and each row's envelope is built over the columns that have a pixel of the
/// wanted kind and read only where the pixel is of the other kind: the same distances, bit
/// for bit (tested), at about half the cost of two whole transforms.
pub fn signed_distance(
    mask: &[bool],
    width: usize,
    height: usize,
    ws: &mut DtWorkspace,
    out: &mut [f64],
) {
    const NONE: u32 = u32::MAX;
    let (w, h) = (width, height);
    debug_assert_eq!(mask.len(), w * h);
    // Per column, rows since the last mask (`to_in`'s seeds are mask pixels: the outside
    // distance) and background pixel, then the squared distance to the nearest of each in
    // the pixel's column.
    let grid_out = &mut ws.grid;
    let grid_in = &mut ws.inside;
    grid_out.resize(w * h, 0.0);
    grid_in.resize(w * h, 0.0);
    let runs = &mut ws.run;
    runs.clear();
    runs.resize(2 * w, NONE);
    // `NONE` stays `NONE` (saturating): no seed yet in that column.
    let advance = |r: u32, seed: bool| if seed { 0 } else { r.saturating_add(1) };
    let squared = |r: u32| {
        if r == NONE {
            BIG
        } else {
            f64::from(r) * f64::from(r)
        }
    };
    for pass in 0..2 {
        runs.fill(NONE);
        let (ro, ri) = runs.split_at_mut(w);
        for step in 0..h {
            let y = if pass == 0 { step } else { h - 1 - step };
            let row = &mask[y * w..(y + 1) * w];
            let go = &mut grid_out[y * w..(y + 1) * w];
            let gi = &mut grid_in[y * w..(y + 1) * w];
            let cells = row.iter().zip(ro.iter_mut().zip(ri.iter_mut()));
            for ((&m, (o, i)), (go, gi)) in cells.zip(go.iter_mut().zip(gi.iter_mut())) {
                *o = advance(*o, m);
                *i = advance(*i, !m);
                let (a, b) = (squared(*o), squared(*i));
                if pass == 0 {
                    *go = a;
                    *gi = b;
                } else {
                    *go = go.min(a);
                    *gi = gi.min(b);
                }
            }
        }
    }
    // Rows: the lower envelope of the columns' parabolas, over the columns with a seed (a
    // column without one is BIG everywhere, never below a column with one), read at the
    // pixels of the other kind. No seed anywhere: BIG, as the whole transform gives it.
    let n = w;
    ws.v.resize(n.max(1), 0);
    ws.z.resize(n + 1, 0.0);
    ws.f.resize(n, 0.0);
    for y in 0..h {
        let row = &mask[y * w..(y + 1) * w];
        for inside in [false, true] {
            let g = if inside {
                &grid_in[y * w..(y + 1) * w]
            } else {
                &grid_out[y * w..(y + 1) * w]
            };
            // The columns whose parabolas can be lowest at a pixel read: all, except for the
            // inside distances, read only at the mask's pixels (a few of a row, near its
            // background): each such pixel's squared distance is at most `bound` (its own
            // column's, or the row's nearest background pixel's), so a column farther than
            // √bound from every one of them is never the lowest there. No mask pixel in the
            // row: nothing to read.
            let (mut lo, mut hi) = (0, n);
            if inside {
                let Some(first) = row.iter().position(|&m| m) else {
                    continue;
                };
                let last = n - 1 - row.iter().rev().position(|&m| m).unwrap_or(0);
                // Per mask pixel of the row, its own column's bound and the nearest
                // background pixel on its left (then, sweeping back, on its right).
                let near = &mut ws.f;
                let mut left: Option<usize> = None;
                for q in first..=last {
                    if row[q] {
                        let d = left.map_or(BIG, |l| ((q - l) * (q - l)) as f64);
                        near[q] = g[q].min(d);
                    } else {
                        left = Some(q);
                    }
                }
                let mut bound = 0.0f64;
                let mut right: Option<usize> = None;
                for q in (first..=last).rev() {
                    if row[q] {
                        let d = right.map_or(BIG, |r| ((r - q) * (r - q)) as f64);
                        bound = bound.max(near[q].min(d));
                    } else {
                        right = Some(q);
                    }
                }
                if bound < BIG {
                    let reach = bound.sqrt().ceil() as usize;
                    lo = first.saturating_sub(reach);
                    hi = (last + reach + 1).min(n);
                }
            }
            // The envelope over the seeded columns only.
            let (v, z) = (&mut ws.v, &mut ws.z);
            let mut top = None;
            for q in lo..hi {
                if g[q] < BIG {
                    top = Some(push_parabola(g, q, v, z, top));
                }
            }
            let o = &mut out[y * w..(y + 1) * w];
            if top.is_none() {
                for (o, &m) in o.iter_mut().zip(row) {
                    if m == inside {
                        *o = if inside {
                            0.5 - BIG.sqrt()
                        } else {
                            BIG.sqrt() - 0.5
                        };
                    }
                }
                continue;
            }
            let mut k = 0;
            for (q, (o, &m)) in o.iter_mut().zip(row).enumerate() {
                while z[k + 1] < q as f64 {
                    k += 1;
                }
                if m != inside {
                    continue;
                }
                let p = v[k];
                let dq = q as f64 - p as f64;
                let d = (dq * dq + g[p]).sqrt();
                *o = if inside { 0.5 - d } else { d - 0.5 };
            }
        }
    }
}

/// A binary mask by rows, as the columns where each row changes class: the exact distance
/// from one pixel to the nearest pixel of the other kind then costs a binary search per row
/// scanned outwards (about `2d·log w` for distance `d`, where a ring search costs `4d²`).
/// Built once per mask into buffers kept across masks.
#[derive(Debug, Clone, Default)]
pub struct RowRuns {
    width: usize,
    height: usize,
    /// Per row: whether its first pixel is inside.
    first: Vec<bool>,
    /// Per row `y`: its changes are `changes[offsets[y] .. offsets[y + 1]]`.
    offsets: Vec<usize>,
    /// Columns `x` whose pixel differs from pixel `x − 1`, row by row, ascending.
    changes: Vec<u32>,
}

impl RowRuns {
    /// The runs of the `width × height` mask `inside` (a predicate on row-major indices).
    pub fn build(&mut self, width: usize, height: usize, inside: impl Fn(usize) -> bool) {
        self.width = width;
        self.height = height;
        self.first.clear();
        self.offsets.clear();
        self.changes.clear();
        for y in 0..height {
            self.offsets.push(self.changes.len());
            let row = y * width;
            let mut prev = inside(row);
            self.first.push(prev);
            for x in 1..width {
                let cur = inside(row + x);
                if cur != prev {
                    self.changes.push(x as u32);
                    prev = cur;
                }
            }
        }
        self.offsets.push(self.changes.len());
    }

    /// The runs of a rendered silhouette (`link` ids, `0` = outside), as [`Self::build`] with
    /// `link[i] != 0` gives them, 64 pixels at a time.
    pub fn build_from_links(&mut self, link: &[u32], width: usize, height: usize) {
        self.width = width;
        self.height = height;
        self.first.clear();
        self.offsets.clear();
        self.changes.clear();
        let Self {
            first,
            offsets,
            changes,
            ..
        } = self;
        crate::silhouette::for_each_run(link, width, height, |_, x, inside| {
            if x == 0 {
                offsets.push(changes.len());
                first.push(inside);
            } else {
                changes.push(x as u32);
            }
        });
        offsets.push(changes.len());
    }

    /// Whether `(x, y)` is inside, and the distance in row `y` from column `x` to the
    /// nearest pixel of the other kind than `m` (0 if `(x, y)` is not of kind `m`).
    fn row_distance(&self, x: usize, y: usize, m: bool) -> Option<u64> {
        let ch = &self.changes[self.offsets[y]..self.offsets[y + 1]];
        let i = ch.partition_point(|&t| t as usize <= x);
        if self.first[y] ^ (i % 2 == 1) != m {
            return Some(0);
        }
        let right = ch.get(i).map(|&t| t as u64 - x as u64);
        let left = (i > 0).then(|| x as u64 + 1 - ch[i - 1] as u64);
        match (left, right) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// [`signed_distance`] of this mask at the one pixel `(x, y)`, for a few query pixels
    /// where a whole transform would be wasted: exact (the same bits) wherever the distance to
    /// the nearest pixel of the other kind is at most `max_px`; beyond that `+∞` outside the
    /// mask and `−∞` inside (callers clip there).
    pub fn signed_distance_at(&self, x: usize, y: usize, max_px: usize) -> f64 {
        let ch = &self.changes[self.offsets[y]..self.offsets[y + 1]];
        let m = self.first[y] ^ (ch.partition_point(|&t| t as usize <= x) % 2 == 1);
        let mut best = u64::MAX;
        for dy in 0..=max_px.min(self.height) {
            if (dy * dy) as u64 >= best {
                break;
            }
            let rows = [y.checked_sub(dy), (y + dy < self.height).then_some(y + dy)];
            for yr in rows.into_iter().take(if dy == 0 { 1 } else { 2 }).flatten() {
                if let Some(dx) = self.row_distance(x, yr, m) {
                    best = best.min(dx * dx + (dy * dy) as u64);
                }
            }
        }
        if best > (max_px * max_px) as u64 {
            return if m { f64::NEG_INFINITY } else { f64::INFINITY };
        }
        let d = (best as f64).sqrt();
        if m {
            0.5 - d
        } else {
            d - 0.5
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-pixel query gives the whole transform's value, bit for bit, wherever the
    /// distance is within its bound, and ±∞ beyond it; on a blob with speckle, stripes, and
    /// masks with no pixel of the other kind.
    #[test]
    fn a_single_pixel_query_matches_the_whole_transform() {
        let (w, h) = (37, 23);
        let masks: Vec<Vec<bool>> = vec![
            (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f64 - 17.2, (i / w) as f64 - 9.6);
                    x * x / 90.0 + y * y / 30.0 < 1.0 || (i * 7919) % 61 == 0
                })
                .collect(),
            (0..w * h)
                .map(|i| (i % w) % 5 < 2 || (i / w) % 7 == 3)
                .collect(),
            vec![true; w * h],
            vec![false; w * h],
        ];
        let mut ws = DtWorkspace::default();
        let mut full = vec![0.0; w * h];
        let mut runs = RowRuns::default();
        let mut exact = 0;
        for mask in &masks {
            signed_distance(mask, w, h, &mut ws, &mut full);
            runs.build(w, h, |i| mask[i]);
            for max in [3, 6, 40] {
                for y in 0..h {
                    for x in 0..w {
                        let v = runs.signed_distance_at(x, y, max);
                        let f = full[y * w + x];
                        let d = if mask[y * w + x] { 0.5 - f } else { f + 0.5 };
                        if d <= max as f64 {
                            assert_eq!(v.to_bits(), f.to_bits(), "({x},{y}) max {max}");
                            exact += 1;
                        } else {
                            assert!(v.is_infinite() && v.signum() == f.signum(), "({x},{y})");
                        }
                    }
                }
            }
        }
        assert!(exact > w * h);
    }

    /// The two-sweep column pass gives the parabola envelope's values bit for bit (random
    /// masks of several densities, columns without a seed, single rows and columns).
    #[test]
    fn the_column_sweep_equals_the_envelope() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (w, h, density) in [
            (37, 23, 5),
            (64, 48, 50),
            (1, 17, 20),
            (19, 1, 20),
            (40, 30, 0),
        ] {
            let seed: Vec<bool> = (0..w * h).map(|_| next() % 100 < density).collect();
            let mut run = Vec::new();
            let mut fast = vec![0.0; w * h];
            column_distances(&seed, w, h, &mut run, &mut fast);
            let (mut f, mut d, mut v, mut z) = (
                vec![0.0; h],
                vec![0.0; h],
                vec![0usize; h],
                vec![0.0; h + 1],
            );
            for x in 0..w {
                for y in 0..h {
                    f[y] = if seed[y * w + x] { 0.0 } else { BIG };
                }
                edt_1d(&f, &mut d, &mut v, &mut z);
                for y in 0..h {
                    assert_eq!(
                        fast[y * w + x].to_bits(),
                        d[y].to_bits(),
                        "{w}x{h} ({x}, {y})"
                    );
                }
            }
        }
    }

    #[test]
    fn matches_brute_force() {
        let (w, h) = (23, 17);
        let seed: Vec<bool> = (0..w * h).map(|i| (i * 7919) % 29 == 0).collect();
        let mut ws = DtWorkspace::default();
        let mut out = vec![0.0; w * h];
        distance_to(&seed, w, h, &mut ws, &mut out);
        for y in 0..h {
            for x in 0..w {
                let mut best = f64::INFINITY;
                for (i, &s) in seed.iter().enumerate() {
                    if s {
                        let (sx, sy) = ((i % w) as f64, (i / w) as f64);
                        best = best.min(((sx - x as f64).powi(2) + (sy - y as f64).powi(2)).sqrt());
                    }
                }
                assert!(
                    (out[y * w + x] - best).abs() < 1e-9,
                    "({x},{y}): {} vs {best}",
                    out[y * w + x]
                );
            }
        }
    }

    /// The fused transform gives what two whole transforms give, bit for bit: random blobs,
    /// speckle, stripes, a mask with one pixel, all but one pixel, and masks empty or full.
    #[test]
    fn the_signed_field_equals_two_whole_transforms() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut ws = DtWorkspace::default();
        let mut compared = 0;
        for &(w, h) in &[(320usize, 240usize), (37, 23), (1, 9), (9, 1), (64, 65)] {
            let mut masks: Vec<Vec<bool>> = vec![
                vec![false; w * h],
                vec![true; w * h],
                (0..w * h).map(|i| i == (w * h) / 2).collect(),
                (0..w * h).map(|i| i != (w * h) / 3).collect(),
                (0..w * h)
                    .map(|i| (i % w) % 5 < 2 || (i / w) % 7 == 3)
                    .collect(),
            ];
            for density in [2u64, 10, 50, 200] {
                masks.push((0..w * h).map(|_| next() % density == 0).collect());
                let (cx, cy) = ((next() % w as u64) as f64, (next() % h as u64) as f64);
                let r = 1.0 + (next() % 40) as f64;
                masks.push(
                    (0..w * h)
                        .map(|i| {
                            let (x, y) = ((i % w) as f64 - cx, (i / w) as f64 - cy);
                            (x * x + 0.5 * y * y < r * r) != (next() % density == 0)
                        })
                        .collect(),
                );
            }
            for mask in &masks {
                let (mut to_mask, mut to_background) = (vec![0.0; w * h], vec![0.0; w * h]);
                distance_to(mask, w, h, &mut ws, &mut to_mask);
                let background: Vec<bool> = mask.iter().map(|m| !m).collect();
                distance_to(&background, w, h, &mut ws, &mut to_background);
                let mut fused = vec![f64::NAN; w * h];
                signed_distance(mask, w, h, &mut ws, &mut fused);
                for i in 0..w * h {
                    let want = if mask[i] {
                        0.5 - to_background[i]
                    } else {
                        to_mask[i] - 0.5
                    };
                    assert_eq!(fused[i].to_bits(), want.to_bits(), "{w}×{h} pixel {i}");
                }
                compared += 1;
            }
        }
        assert_eq!(compared, 5 * 13);
    }

    #[test]
    fn signed_distance_is_negative_inside() {
        let (w, h) = (20, 20);
        let mask: Vec<bool> = (0..w * h)
            .map(|i| (5..15).contains(&(i % w)) && (5..15).contains(&(i / w)))
            .collect();
        let mut ws = DtWorkspace::default();
        let mut s = vec![0.0; w * h];
        signed_distance(&mask, w, h, &mut ws, &mut s);
        assert!(s[10 * w + 10] < -4.0);
        // Column 2 is 2.5 pixels from the edge between columns 4 and 5.
        assert!((s[10 * w + 2] - 2.5).abs() < 1e-9);
        // Either side of that edge: ±0.5, the zero level between them.
        assert!((s[10 * w + 5] + 0.5).abs() < 1e-9);
        assert!((s[10 * w + 4] - 0.5).abs() < 1e-9);
        // The slope across the boundary is 1, as inside and outside.
        assert!((s[10 * w + 6] - s[10 * w + 5] + 1.0).abs() < 1e-9);
        assert!((s[10 * w + 4] - s[10 * w + 5] - 1.0).abs() < 1e-9);
    }

    /// The field of a mask and of its complement are each other's negatives: the boundary is
    /// the same edge seen from either side (no bias outward or inward).
    #[test]
    fn complement_negates_the_field() {
        let (w, h) = (31, 19);
        let mask: Vec<bool> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - 14.3, (i / w) as f64 - 8.7);
                x * x / 60.0 + y * y / 20.0 < 1.0
            })
            .collect();
        let complement: Vec<bool> = mask.iter().map(|m| !m).collect();
        let mut ws = DtWorkspace::default();
        let (mut a, mut b) = (vec![0.0; w * h], vec![0.0; w * h]);
        signed_distance(&mask, w, h, &mut ws, &mut a);
        signed_distance(&complement, w, h, &mut ws, &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x + y).abs() < 1e-12, "{x} vs {y}");
        }
    }
}
