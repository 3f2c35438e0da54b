//! The tip joint's twins decided at the observed image's own resolution, with the full
//! meshes, in a window around the tip: the pixels where a twin and the estimate differ, each
//! agreeing with the observed mask for one of them.

use super::*;

/// Where [`Refiner::tip_window_silhouettes`] drew its window in the image.
struct TipWindow {
    ox: u32,
    oy: u32,
    width: u32,
    image_width: u32,
    area: usize,
}

/// The native-resolution window around the tip the twins are compared in (the image's own
/// pixels; smaller images use all of theirs).
const NATIVE_WINDOW: (u32, u32) = (320, 240);

/// The share of the pixels where a twin and the current state differ that the twin must
/// explain to replace it: a clear majority, not a coin flip (1/2) on near-identical
/// silhouettes. Measured on the dev sets: 0.6 keeps the UR5's wrist 2 as it was (0.5 did not)
/// while taking most of the Panda's joint-7 gain (0.7 halved it).
const NATIVE_MAJORITY: f64 = 0.6;

impl Refiner {
    /// The last word on the tip joint's discrete twins (the Panda hand's half and quarter
    /// turns; the UR5's wrist 3), when the keypoints do not observe it, taken at the observed
    /// image's own resolution with the full meshes: at the refinement's, twins differ by a
    /// few dozen pixels, which a ragged mask's resampled contour can outweigh. Candidates: `q`
    /// and the tip joint turned by a half and a quarter turn either way (inside its limits);
    /// each rendered in a window of the image around the tip (only the hand moves, so one
    /// layer and the hand per candidate). Where a candidate and `q` differ, each pixel agrees
    /// with the observed mask for one of them; the candidate replaces `q` if it takes
    /// [`NATIVE_MAJORITY`] of those pixels (the best share wins); when `tracking`, none does
    /// (the evidence is only recorded for the confidence). Returns whether one did.
    pub(super) fn native_twin_choice(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &mut [f64],
        pose: &Isometry3<f64>,
        tracking: bool,
    ) -> Result<bool, RefineError> {
        if self.unobserved.is_empty() {
            return Ok(false);
        }
        let n = q.len();
        let mut cands = std::mem::take(&mut self.cands);
        cands.reset(n);
        cands.push(q, *pose);
        let turns = TWIN_TURNS;
        // The tip joint only (the last of the chain: the Panda's joint 7, the UR5's wrist 3),
        // whose turn changes only the tip link's silhouette.
        let tip_joint = n - 1;
        'fill: for &j in self.unobserved.iter().filter(|&&j| j == tip_joint) {
            let limits = self.model.joints()[j].limits;
            for turn in turns {
                let v = wrap_into_limits(q[j] + turn, &limits);
                if limits.contains(v) && (v - q[j]).abs() > 1e-9 {
                    if cands.len() == BATCH as usize {
                        break 'fill;
                    }
                    let t = cands.push(q, *pose);
                    t[j] = v;
                }
            }
        }
        let win = match self.tip_window_silhouettes(obs, &cands, q, pose) {
            Ok(w) => w,
            Err(e) => {
                self.cands = cands;
                return Err(e);
            }
        };
        let majority = NATIVE_MAJORITY;
        let mut best = (0.0f64, 0usize);
        for k in 1..cands.len() {
            let (mine, theirs) = self.tip_window_count(mask, &win, k, 0);
            let share = mine as f64 / (mine + theirs).max(1) as f64;
            // Tracking only weighs the twins (for the confidence): the tracker carries the
            // last frame's hand, and replaces it when a twin wins frame after frame.
            if share >= majority && share > best.0 && !tracking {
                best = (share, k);
            }
        }
        // The evidence of every other candidate against the winner, for its confidence.
        let mut counts = std::mem::take(&mut self.twin_counts);
        counts.clear();
        for k in (0..cands.len()).filter(|&k| k != best.1) {
            let (mine, theirs) = self.tip_window_count(mask, &win, best.1, k);
            counts.push((cands.joints(k)[tip_joint], mine, theirs));
        }
        self.twin_counts = counts;
        let changed = best.1 != 0;
        if changed {
            q.copy_from_slice(cands.joints(best.1));
        }
        self.cands = cands;
        Ok(changed)
    }

    /// The silhouettes of `cands` (rendered with the current held joints through `pose`) in
    /// a window of the image at its own resolution around the tip of `centre` (the render's
    /// pixel (x, y) is the image's (x + ox, y + oy); the links outside it culled), grown or
    /// shrunk by the frame's boundary offset, into `twin_sil` (one window after another).
    fn tip_window_silhouettes(
        &mut self,
        obs: &RefineEvidence,
        cands: &States,
        centre: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<TipWindow, RefineError> {
        let intr = obs.intrinsics;
        let (ww, wh) = (
            NATIVE_WINDOW.0.min(intr.width),
            NATIVE_WINDOW.1.min(intr.height),
        );
        forward_kinematics(&self.model, &mut self.data, centre)?;
        let tip = intr.project(&(pose * self.data.link_origin(self.model.tip_link())));
        let clampi = |v: f64, hi: u32| (v.round() as i64).clamp(0, i64::from(hi)) as u32;
        let ox = clampi(tip.x - f64::from(ww) / 2.0, intr.width - ww);
        let oy = clampi(tip.y - f64::from(wh) / 2.0, intr.height - wh);
        let window = PinholeIntrinsics {
            cx: intr.cx - f64::from(ox),
            cy: intr.cy - f64::from(oy),
            width: ww,
            height: wh,
            ..*intr
        };
        let hyps = hypotheses(cands, 0..cands.len(), &self.held);
        let outs = self
            .renderer
            .render_native(&self.model, &window, hyps.as_slice())?;
        // The silhouettes as the mask would draw them: grown or shrunk by the frame's
        // boundary offset (in the image's pixels; none when it is under half a pixel), so a
        // mask drawn too wide does not count a twin's extra pixels in its margin as evidence.
        let area = (ww * wh) as usize;
        let sil = &mut self.twin_sil;
        sil.clear();
        for o in outs {
            sil.extend(o.link.iter().map(|&l| l != 0));
        }
        let grow = (-self.boundary_px * f64::from(intr.width) / f64::from(self.config.width))
            .round() as i64;
        for k in 0..outs.len() {
            morph_window(
                &mut sil[k * area..(k + 1) * area],
                &mut self.twin_tmp,
                ww as usize,
                grow,
            );
        }
        Ok(TipWindow {
            ox,
            oy,
            width: ww,
            image_width: intr.width,
            area,
        })
    }

    /// Where window silhouettes `a` and `b` ([`Self::tip_window_silhouettes`]) differ, each
    /// pixel agrees with the observed `mask` for exactly one of them: how many for `a`, and
    /// how many for `b`.
    fn tip_window_count(
        &self,
        mask: &[bool],
        win: &TipWindow,
        a: usize,
        b: usize,
    ) -> (usize, usize) {
        let area = win.area;
        let (mut mine, mut theirs) = (0usize, 0usize);
        let sil = &self.twin_sil;
        let (sa, sb) = (
            &sil[a * area..(a + 1) * area],
            &sil[b * area..(b + 1) * area],
        );
        for (i, (&c, &r)) in sa.iter().zip(sb).enumerate() {
            if c != r {
                let (x, y) = (i as u32 % win.width + win.ox, i as u32 / win.width + win.oy);
                if c == mask[(y * win.image_width + x) as usize] {
                    mine += 1;
                } else {
                    theirs += 1;
                }
            }
        }
        (mine, theirs)
    }

    /// The evidence in the tip's native window for `rival` against `est` (both rendered with
    /// the current held joints through `pose`): the rival's excess of the pixels where the two
    /// differ in standard deviations of a fair coin, each run of [`uncertainty::TWIN_RUN_PX`] pixels
    /// counted once (the confidence's twin gap, [`Self::twin_gap`], from the other side), and
    /// how many such runs there are.
    pub(super) fn tip_window_gap(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        est: &[f64],
        rival: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<(f64, f64), RefineError> {
        let mut pair = std::mem::take(&mut self.cands);
        pair.reset(est.len());
        pair.push(est, *pose);
        pair.push(rival, *pose);
        let win = self.tip_window_silhouettes(obs, &pair, est, pose);
        self.cands = pair;
        let win = win?;
        let (mine, theirs) = self.tip_window_count(mask, &win, 1, 0);
        let runs = (mine + theirs).max(1) as f64 / uncertainty::TWIN_RUN_PX;
        Ok((pixel_vote_sigmas(mine, theirs), runs))
    }
}

/// Grow (`steps > 0`) or shrink (`steps < 0`) the silhouette `window` (row-major, `width`
/// wide) by `|steps|` pixels, one 4-neighbour step at a time (`tmp`: scratch). Outside the
/// window counts as the pixel itself: its border neither grows nor erodes it.
fn morph_window(window: &mut [bool], tmp: &mut Vec<bool>, width: usize, steps: i64) {
    let height = window.len() / width.max(1);
    for _ in 0..steps.unsigned_abs() {
        tmp.clear();
        tmp.extend_from_slice(window);
        let grow = steps > 0;
        for y in 0..height {
            for x in 0..width {
                let i = y * width + x;
                let me = tmp[i];
                let n = [
                    if x > 0 { tmp[i - 1] } else { me },
                    if x + 1 < width { tmp[i + 1] } else { me },
                    if y > 0 { tmp[i - width] } else { me },
                    if y + 1 < height { tmp[i + width] } else { me },
                ];
                window[i] = if grow {
                    me || n.contains(&true)
                } else {
                    me && !n.contains(&false)
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::morph_window;

    fn block(w: usize, h: usize, x0: usize, y0: usize, side: usize) -> Vec<bool> {
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y)
            })
            .collect()
    }

    /// One 4-neighbour step grows a 3×3 block into a 5×5 less its corners (21 pixels) and
    /// shrinks it to its centre; zero steps change nothing; the window's border neither grows
    /// nor erodes a block that touches it.
    #[test]
    fn windows_grow_and_shrink_by_whole_pixels() {
        let mut tmp = Vec::new();
        let b = block(9, 9, 3, 3, 3);
        let mut g = b.clone();
        morph_window(&mut g, &mut tmp, 9, 1);
        assert_eq!(g.iter().filter(|&&v| v).count(), 21);
        assert!(g[2 * 9 + 4] && !g[2 * 9 + 2]);
        let mut s = b.clone();
        morph_window(&mut s, &mut tmp, 9, -1);
        assert_eq!(s.iter().filter(|&&v| v).count(), 1);
        assert!(s[4 * 9 + 4]);
        let mut z = b.clone();
        morph_window(&mut z, &mut tmp, 9, 0);
        assert_eq!(z, b);
        // A 3×3 block in the corner: shrunk, only its inner corner pixel stays.
        let c = block(9, 9, 0, 0, 3);
        let mut cs = c.clone();
        morph_window(&mut cs, &mut tmp, 9, -1);
        assert_eq!(cs.iter().filter(|&&v| v).count(), 4);
        assert!(cs[0] && cs[1] && cs[9] && cs[10]);
        // Two steps are two single steps.
        let (mut two, mut once) = (b.clone(), b.clone());
        morph_window(&mut two, &mut tmp, 9, 2);
        morph_window(&mut once, &mut tmp, 9, 1);
        morph_window(&mut once, &mut tmp, 9, 1);
        assert_eq!(two, once);
    }
}
