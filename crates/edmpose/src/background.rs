//! A robot mask from a picture of the empty scene: colour differencing against the frame, then
//! morphological clean-up (an opening removes speckle from sensor and JPEG noise, a closing
//! fills pinholes where the robot's colour matches the background). Fixed cameras, as in
//! DREAM's fixed-camera sets, make one background picture enough.

use image::RgbImage;

/// Settings of [`mask_from_background`].
#[derive(Debug, Clone, Copy)]
pub struct BackgroundConfig {
    /// A pixel is robot when its largest per-channel difference exceeds this (0–255).
    pub threshold: u8,
    /// Radius (pixels) of the square structuring element of the opening and the closing.
    pub radius: usize,
}

impl Default for BackgroundConfig {
    fn default() -> Self {
        Self {
            threshold: 30,
            radius: 1,
        }
    }
}

/// The robot mask (row-major, `true` = robot) of `frame` against `background`, or a message
/// naming what is wrong (sizes differ).
pub fn mask_from_background(
    frame: &RgbImage,
    background: &RgbImage,
    config: &BackgroundConfig,
) -> Result<Vec<bool>, String> {
    if frame.dimensions() != background.dimensions() {
        return Err(format!(
            "background is {}×{}, the frame {}×{}",
            background.width(),
            background.height(),
            frame.width(),
            frame.height()
        ));
    }
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let mut mask: Vec<bool> = frame
        .pixels()
        .zip(background.pixels())
        .map(|(a, b)| {
            let d = (0..3).map(|c| a.0[c].abs_diff(b.0[c])).max().unwrap_or(0);
            d > config.threshold
        })
        .collect();
    let mut tmp = vec![false; mask.len()];
    let r = config.radius;
    // Opening (erode, dilate), then closing (dilate, erode).
    morph(&mask, &mut tmp, w, h, r, false);
    morph(&tmp, &mut mask, w, h, r, true);
    morph(&mask, &mut tmp, w, h, r, true);
    morph(&tmp, &mut mask, w, h, r, false);
    Ok(mask)
}

/// Separable square dilation (`dilate`) or erosion of `src` into `dst`, radius `r`; pixels
/// outside the image count as background for dilation and as robot for erosion.
fn morph(src: &[bool], dst: &mut [bool], w: usize, h: usize, r: usize, dilate: bool) {
    let mut row = vec![false; src.len()];
    for y in 0..h {
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
            let line = &src[y * w + x0..=y * w + x1];
            row[y * w + x] = if dilate {
                line.iter().any(|&v| v)
            } else {
                line.iter().all(|&v| v)
            };
        }
    }
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            let mut acc = !dilate;
            for yy in y0..=y1 {
                let v = row[yy * w + x];
                if dilate {
                    acc |= v;
                } else {
                    acc &= v;
                }
            }
            dst[y * w + x] = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn recovers_a_block_through_noise_and_speckle() {
        let (w, h) = (64u32, 48u32);
        let mut bg = RgbImage::new(w, h);
        for (x, y, p) in bg.enumerate_pixels_mut() {
            *p = Rgb([(x * 3) as u8, (y * 5) as u8, 90]);
        }
        let mut frame = bg.clone();
        for y in 10..30 {
            for x in 20..50 {
                frame.put_pixel(x, y, Rgb([230, 40, 40]));
            }
        }
        // Sensor noise everywhere and one isolated speckle.
        for (i, p) in frame.pixels_mut().enumerate() {
            p.0[0] = p.0[0].saturating_add((i % 7) as u8);
        }
        frame.put_pixel(5, 5, Rgb([255, 255, 255]));
        let mask = mask_from_background(&frame, &bg, &BackgroundConfig::default()).unwrap();
        let at = |x: u32, y: u32| mask[(y * w + x) as usize];
        assert!(!at(5, 5), "speckle kept");
        assert!(at(20, 10) && at(49, 29) && at(35, 20));
        assert!(!at(19, 20) && !at(50, 20) && !at(35, 9) && !at(35, 30));
        assert_eq!(mask.iter().filter(|&&m| m).count(), 30 * 20);
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let e = mask_from_background(
            &RgbImage::new(4, 4),
            &RgbImage::new(4, 5),
            &BackgroundConfig::default(),
        )
        .unwrap_err();
        assert!(e.contains("4×5"), "{e}");
    }
}
