//! Bit-parallel scans of a rendered silhouette (a row-major buffer of link ids, 0 =
//! background): its contour pixels and its rows' runs, 64 pixels per machine word.
//!
//! Every candidate a search scores is one whole-image scan for its contour, and most of an
//! image is background or robot interior: testing 64 pixels at once and visiting only the
//! contour's words makes the scan a small part of a candidate's cost instead of a third of it.
//! Both give what a pixel-by-pixel scan gives, in the same (raster) order, so every sum over
//! them is the same to the bit (tested against the plain scans below).

/// The occupancy bits (link id ≠ 0) of `row[..n]`, `n ≤ 64`: bit `k` for pixel `k`.
#[inline]
fn word(row: &[u32]) -> u64 {
    debug_assert!(row.len() <= 64);
    let mut bits = 0u64;
    let mut chunks = row.chunks_exact(4);
    let mut k = 0;
    for c in &mut chunks {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::*;
            // SAFETY: SSE2 is part of the x86_64 baseline; the load reads the chunk's four
            // u32s (16 bytes, unaligned).
            let m = unsafe {
                let v = _mm_loadu_si128(c.as_ptr().cast());
                let zero = _mm_cmpeq_epi32(v, _mm_setzero_si128());
                _mm_movemask_ps(_mm_castsi128_ps(zero)) as u64
            };
            bits |= (!m & 0xf) << k;
        }
        #[cfg(not(target_arch = "x86_64"))]
        for (j, &l) in c.iter().enumerate() {
            bits |= u64::from(l != 0) << (k + j);
        }
        k += 4;
    }
    for (j, &l) in chunks.remainder().iter().enumerate() {
        bits |= u64::from(l != 0) << (k + j);
    }
    bits
}

/// The low `n` bits set (`n ≤ 64`).
#[inline]
fn low_bits(n: usize) -> u64 {
    if n >= 64 {
        u64::MAX
    } else {
        (1u64 << n) - 1
    }
}

/// Call `f(i)` for every contour pixel `i` (row-major) of the `w × h` silhouette `link`, in
/// raster order: a robot pixel with a background 4-neighbour inside the image (where the
/// robot leaves the image its silhouette's edge is the image's, which is not a contour).
pub fn for_each_contour(link: &[u32], w: usize, h: usize, mut f: impl FnMut(usize)) {
    debug_assert_eq!(link.len(), w * h);
    const MAX_WORDS: usize = 16;
    let nw = w.div_ceil(64);
    if nw > MAX_WORDS {
        return for_each_contour_wide(link, w, h, f);
    }
    // Each row's words once: the row above, this row and the row below, rolled down.
    let words = |y: usize, out: &mut [u64; MAX_WORDS]| {
        for (j, o) in out.iter_mut().enumerate().take(nw) {
            let x0 = j * 64;
            *o = word(&link[y * w + x0..y * w + x0 + (w - x0).min(64)]);
        }
    };
    let (mut up_w, mut cur_w, mut down_w) =
        ([0u64; MAX_WORDS], [0u64; MAX_WORDS], [0u64; MAX_WORDS]);
    if h > 0 {
        words(0, &mut cur_w);
    }
    for y in 0..h {
        if y + 1 < h {
            words(y + 1, &mut down_w);
        }
        let row = &link[y * w..(y + 1) * w];
        for j in (0..nw).filter(|&j| cur_w[j] != 0) {
            let valid = low_bits((w - j * 64).min(64));
            // Outside the image counts as robot: no contour there.
            let up = if y > 0 { up_w[j] } else { valid };
            let down = if y + 1 < h { down_w[j] } else { valid };
            contour_word(row, y, j * 64, [up, cur_w[j], down], &mut f);
        }
        up_w = cur_w;
        cur_w = down_w;
    }
}

/// [`for_each_contour`] for rows wider than its word cache: the rows above and below read
/// again per word.
fn for_each_contour_wide(link: &[u32], w: usize, h: usize, mut f: impl FnMut(usize)) {
    for y in 0..h {
        let row = &link[y * w..(y + 1) * w];
        for x0 in (0..w).step_by(64) {
            let n = (w - x0).min(64);
            let cur = word(&row[x0..x0 + n]);
            if cur == 0 {
                continue;
            }
            let valid = low_bits(n);
            // Outside the image counts as robot: no contour there.
            let at = |yy: usize| word(&link[yy * w + x0..yy * w + x0 + n]);
            let up = if y > 0 { at(y - 1) } else { valid };
            let down = if y + 1 < h { at(y + 1) } else { valid };
            contour_word(row, y, x0, [up, cur, down], &mut f);
        }
    }
}

/// Call `f` for the contour pixels of the word of row `y` (`row`) that starts at column `x0`:
/// its occupancy bits `cur` and those of the rows above and below (`up`, `down`; all set
/// outside the image), the pixels either side read from `row`.
#[inline]
fn contour_word(
    row: &[u32],
    y: usize,
    x0: usize,
    [up, cur, down]: [u64; 3],
    f: &mut impl FnMut(usize),
) {
    let w = row.len();
    let n = (w - x0).min(64);
    let before = x0 == 0 || row[x0 - 1] != 0;
    let after = x0 + n == w || row[x0 + n] != 0;
    let left = (cur << 1) | u64::from(before);
    let right = (cur >> 1) | (u64::from(after) << (n - 1));
    let mut edge = cur & !(up & down & left & right) & low_bits(n);
    while edge != 0 {
        f(y * w + x0 + edge.trailing_zeros() as usize);
        edge &= edge - 1;
    }
}

/// Call `f(y, x, inside)` where each run of the `w × h` silhouette `link` starts: at `x = 0`
/// of every row, and at every `x ≥ 1` whose occupancy (`inside`: link id ≠ 0) differs from
/// pixel `x − 1`'s; rows in order, ascending in each.
pub fn for_each_run(link: &[u32], w: usize, h: usize, mut f: impl FnMut(usize, usize, bool)) {
    debug_assert_eq!(link.len(), w * h);
    if w == 0 {
        return;
    }
    for y in 0..h {
        let row = &link[y * w..(y + 1) * w];
        let first = row[0] != 0;
        f(y, 0, first);
        // The previous pixel's occupancy (for x = 0, its own: no change there).
        let mut prev = u64::from(first);
        let mut x0 = 0;
        while x0 < w {
            let n = (w - x0).min(64);
            let cur = word(&row[x0..x0 + n]);
            let mut change = (cur ^ ((cur << 1) | prev)) & low_bits(n);
            prev = (cur >> (n - 1)) & 1;
            while change != 0 {
                let k = change.trailing_zeros() as usize;
                f(y, x0 + k, cur >> k & 1 == 1);
                change &= change - 1;
            }
            x0 += n;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Silhouettes of every kind the scans meet: blobs with holes and speckle, stripes one
    /// pixel wide, all robot, all background, widths that are and are not multiples of 64 and
    /// 4, a single row and a single column.
    fn silhouettes() -> Vec<(usize, usize, Vec<u32>)> {
        let mut out = Vec::new();
        for &(w, h) in &[
            (320, 240),
            (37, 23),
            (64, 5),
            (65, 9),
            (1, 17),
            (130, 1),
            (3, 3),
            // Wider than the contour scan's word cache (16 words).
            (1100, 6),
        ] {
            let blob: Vec<u32> = (0..w * h)
                .map(|i| {
                    let (x, y) = (
                        (i % w) as f64 - 0.4 * w as f64,
                        (i / w) as f64 - 0.5 * h as f64,
                    );
                    let r = x * x / (0.09 * (w * w) as f64 + 1.0)
                        + y * y / (0.1 * (h * h) as f64 + 1.0);
                    u32::from((r < 1.0 && r > 0.1) || (i * 7919) % 61 == 0) * (1 + (i % 3) as u32)
                })
                .collect();
            let stripes: Vec<u32> = (0..w * h)
                .map(|i| u32::from((i % w) % 5 < 2 || (i / w) % 7 == 3))
                .collect();
            out.push((w, h, blob));
            out.push((w, h, stripes));
            out.push((w, h, vec![4; w * h]));
            out.push((w, h, vec![0; w * h]));
        }
        out
    }

    /// The contour is the pixel-by-pixel scan's, in its order.
    #[test]
    fn contour_scan_matches_the_pixel_scan() {
        for (w, h, link) in silhouettes() {
            let plain: Vec<usize> = (0..w * h)
                .filter(|&i| {
                    let (x, y) = (i % w, i / w);
                    link[i] != 0
                        && ((x > 0 && link[i - 1] == 0)
                            || (x + 1 < w && link[i + 1] == 0)
                            || (y > 0 && link[i - w] == 0)
                            || (y + 1 < h && link[i + w] == 0))
                })
                .collect();
            let mut fast = Vec::new();
            for_each_contour(&link, w, h, |i| fast.push(i));
            assert_eq!(fast, plain, "{w}×{h}");
        }
    }

    /// The runs' starts are the pixel-by-pixel scan's.
    #[test]
    fn run_scan_matches_the_pixel_scan() {
        for (w, h, link) in silhouettes() {
            let mut plain = Vec::new();
            for y in 0..h {
                for x in 0..w {
                    let inside = link[y * w + x] != 0;
                    if x == 0 || inside != (link[y * w + x - 1] != 0) {
                        plain.push((y, x, inside));
                    }
                }
            }
            let mut fast = Vec::new();
            for_each_run(&link, w, h, |y, x, inside| fast.push((y, x, inside)));
            assert_eq!(fast, plain, "{w}×{h}");
        }
    }
}
