//! The pinhole camera: DREAM's convention (x right, y down, z forward; pixel centres at
//! integer coordinates, so `u = fx·x/z + cx`).

use nalgebra::{Point3, Vector2};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics and the image size they belong to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeIntrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl PinholeIntrinsics {
    /// Pixel of a point in the camera frame (undefined for `z <= 0`).
    pub fn project(&self, point_in_camera: &Point3<f64>) -> Vector2<f64> {
        let z = point_in_camera.z;
        Vector2::new(
            self.fx * point_in_camera.x / z + self.cx,
            self.fy * point_in_camera.y / z + self.cy,
        )
    }

    /// The projection and its 2×3 Jacobian with respect to the camera-frame point.
    pub fn project_with_jacobian(&self, p: &Point3<f64>) -> (Vector2<f64>, [[f64; 3]; 2]) {
        let iz = 1.0 / p.z;
        let u = self.fx * p.x * iz + self.cx;
        let v = self.fy * p.y * iz + self.cy;
        let jac = [
            [self.fx * iz, 0.0, -self.fx * p.x * iz * iz],
            [0.0, self.fy * iz, -self.fy * p.y * iz * iz],
        ];
        (Vector2::new(u, v), jac)
    }

    /// Normalised image coordinates `(x/z, y/z)` of a pixel.
    pub fn normalize(&self, pixel: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy)
    }

    /// Whether a pixel lies inside the image (pixel centres 0..width−1, with half a pixel of
    /// border).
    pub fn contains(&self, pixel: &Vector2<f64>) -> bool {
        pixel.x >= -0.5
            && pixel.y >= -0.5
            && pixel.x < self.width as f64 - 0.5
            && pixel.y < self.height as f64 - 0.5
    }

    /// The same camera at another resolution (a scaled image): pixel centres map as
    /// `u' + ½ = s·(u + ½)`.
    pub fn scaled(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        }
    }

    /// Check the values are usable (finite, positive focal lengths, non-zero size).
    pub fn validate(&self) -> Result<(), String> {
        let vals = [self.fx, self.fy, self.cx, self.cy];
        if vals.iter().any(|v| !v.is_finite()) {
            return Err("intrinsics contain a non-finite value".into());
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(format!(
                "focal lengths must be positive (fx {}, fy {})",
                self.fx, self.fy
            ));
        }
        if self.width == 0 || self.height == 0 {
            return Err(format!(
                "image size {}×{} is empty",
                self.width, self.height
            ));
        }
        Ok(())
    }
}
