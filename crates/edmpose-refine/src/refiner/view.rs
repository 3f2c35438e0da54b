//! The observed evidence as the refiner reads it: the mask resampled to the refinement's
//! resolution with its signed distance field, and magnified views (of the tip, of the base)
//! with their own fields and contours.

use super::*;

impl Refiner {
    /// Box-filter the image-resolution mask to the render resolution and take its signed
    /// distance transform.
    pub(super) fn set_mask(
        &mut self,
        mask: &[bool],
        intr: &PinholeIntrinsics,
    ) -> Result<(), RefineError> {
        let (iw, ih) = (intr.width as usize, intr.height as usize);
        if mask.len() != iw * ih {
            return Err(RefineError::MaskSize {
                got: mask.len(),
                expected: iw * ih,
                width: intr.width,
                height: intr.height,
            });
        }
        let robot = mask.iter().filter(|&&m| m).count();
        if robot == 0 {
            return Err(RefineError::EmptyMask);
        }
        if robot == mask.len() {
            return Err(RefineError::FullMask);
        }
        // The same mask again (scoring starts, then refining; or the same frame refined
        // again): its distances are in place, read as a fresh mask is — without the boundary
        // offset the last refinement left (the starts' scores must not depend on it).
        if self.last_mask.as_slice() == mask && self.last_mask_size == (intr.width, intr.height) {
            if self.boundary_px != 0.0 {
                self.set_boundary_offset(0.0);
            }
            return Ok(());
        }
        self.last_mask.clear();
        self.last_mask.extend_from_slice(mask);
        self.last_mask_size = (intr.width, intr.height);
        self.zoom_key = None;
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        if (w, h) == (iw, ih) {
            // At the image's own size every render pixel is one image pixel: the mask as it
            // is (what the box filter below gives, without its sums).
            self.observed_mask.copy_from_slice(mask);
        } else {
            self.box_filter(mask, iw, ih);
        }
        signed_distance(&self.observed_mask, w, h, &mut self.ws, &mut self.sdt_raw);
        // The observed contour (mask pixels next to the background: `−0.5` in the field).
        let contour = self.sdt_raw.iter().filter(|&&d| d == -0.5).count();
        self.observed_contour_px = contour.max(50) as f64;
        self.set_boundary_offset(0.0);
        Ok(())
    }

    /// The image-resolution `mask` (`iw × ih`) box-filtered into `observed_mask` at the
    /// render resolution: a render pixel is robot where at least half its image pixels are.
    fn box_filter(&mut self, mask: &[bool], iw: usize, ih: usize) {
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        // Each render column's image columns, once per mask (not two divisions per pixel).
        self.box_cols.clear();
        self.box_cols.extend((0..w).map(|x| {
            let x0 = x * iw / w;
            (x0, ((x + 1) * iw / w).max(x0 + 1).min(iw))
        }));
        // Per render row: the robot pixels of each image column over the row's image rows,
        // then each render pixel's sum over its columns (the same counts as pixel by pixel).
        self.box_sums.clear();
        self.box_sums.resize(iw, 0);
        for y in 0..h {
            let (y0, y1) = (y * ih / h, ((y + 1) * ih / h).max(y * ih / h + 1));
            let rows = y1.min(ih).saturating_sub(y0);
            self.box_sums.fill(0);
            for yy in y0..y1.min(ih) {
                for (c, &m) in self.box_sums.iter_mut().zip(&mask[yy * iw..yy * iw + iw]) {
                    *c += u32::from(m);
                }
            }
            for (x, &(x0, x1)) in self.box_cols.iter().enumerate() {
                let on: u32 = self.box_sums[x0..x1].iter().sum();
                let all = rows * (x1 - x0);
                self.observed_mask[y * w + x] = 2 * on as usize >= all.max(1);
            }
        }
    }

    /// [`Self::zoom_on`] the tip link of (`q`, `pose`) (forward kinematics with the held
    /// joints in `self.data`): the tip's searches' view.
    pub(super) fn zoom_on_tip(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        q: &[f64],
        pose: &Isometry3<f64>,
    ) -> Result<Option<PinholeIntrinsics>, RefineError> {
        forward_kinematics(&self.model, &mut self.data, q)?;
        let tip = pose * self.data.link_origin(self.model.tip_link());
        Ok(self.zoom_on(obs, mask, &tip))
    }

    /// Set up the magnified view (`config.tip_zoom`) centred on the camera-frame point
    /// `centre`: its pinhole, the observed mask resampled into it (`zoom_mask`), the mask's
    /// signed distances (`zoom_sdt`) and its contour pixels (`zoom_contour`). `None` when
    /// the point is behind the camera or the view shows no robot / only robot.
    pub(super) fn zoom_on(
        &mut self,
        obs: &RefineEvidence,
        mask: &[bool],
        centre: &Point3<f64>,
    ) -> Option<PinholeIntrinsics> {
        let intr = obs.intrinsics;
        if centre.z <= 1e-3 {
            return None;
        }
        let centre = intr.project(centre);
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        // Zoomed camera: render pixel = s·(image pixel − centre) + half the render size, with
        // s the zoom over the image-to-render scale.
        let s = self.config.tip_zoom * self.config.width as f64 / intr.width as f64;
        let zoom = PinholeIntrinsics {
            fx: intr.fx * s,
            fy: intr.fy * s,
            cx: s * (intr.cx - centre.x) + 0.5 * w as f64,
            cy: s * (intr.cy - centre.y) + 0.5 * h as f64,
            width: self.config.width,
            height: self.config.height,
        };
        // The frame's boundary offset in this view's pixels (it magnifies the refinement's
        // by `tip_zoom`).
        let shift = self.boundary_px * self.config.tip_zoom;
        if self.zoom_key == Some(zoom) {
            if self.zoom_shift != shift {
                self.shift_zoom_field(shift);
            }
            return Some(zoom);
        }
        self.zoom_key = None;
        let (iw, ih) = (intr.width as i64, intr.height as i64);
        // Each render column's image column (`None`: off the image), once per view.
        self.zoom_cols.clear();
        self.zoom_cols.extend((0..w).map(|x| {
            let u = ((x as f64 - 0.5 * w as f64) / s + centre.x).round() as i64;
            (u >= 0 && u < iw).then_some(u as usize)
        }));
        for y in 0..h {
            let v = ((y as f64 - 0.5 * h as f64) / s + centre.y).round() as i64;
            let out = &mut self.zoom_mask[y * w..(y + 1) * w];
            if v < 0 || v >= ih {
                out.fill(false);
                continue;
            }
            let row = &mask[(v * iw) as usize..((v + 1) * iw) as usize];
            for (o, u) in out.iter_mut().zip(&self.zoom_cols) {
                *o = u.is_some_and(|u| row[u]);
            }
        }
        if !self.zoom_mask.iter().any(|&m| m) || self.zoom_mask.iter().all(|&m| m) {
            return None;
        }
        signed_distance(&self.zoom_mask, w, h, &mut self.ws, &mut self.zoom_sdt_raw);
        self.shift_zoom_field(shift);
        self.zoom_contour.clear();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let i = y * w + x;
                if self.zoom_mask[i]
                    && (!self.zoom_mask[i - 1]
                        || !self.zoom_mask[i + 1]
                        || !self.zoom_mask[i - w]
                        || !self.zoom_mask[i + w])
                {
                    self.zoom_contour.push(i);
                }
            }
        }
        self.zoom_key = Some(zoom);
        Some(zoom)
    }
}
