//! Where a point of the world lands in a camera's image: MuJoCo's pinhole cameras (looking down
//! their frame's -z, x to the right of the image and y up, `fovy` the vertical field of view,
//! square pixels). Labels for VLM pre-training and the evaluation's figures come from here: an
//! object's centre and box in each camera, in pixels of the image as `World::render` returns it
//! (row 0 at the top).

/// One camera's pose in the world at the current state (the wrist camera moves with the arm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub pos: [f64; 3],
    /// Row-major rotation; its columns are the camera's x, y and z axes in world coordinates.
    pub xmat: [f64; 9],
    /// Vertical field of view, degrees.
    pub fovy: f64,
}

/// A pixel box in an image: `x` across from the left edge, `y` down from the top, in pixels
/// (fractional), min corner inclusive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelBox {
    pub x_min: f64,
    pub y_min: f64,
    pub x_max: f64,
    pub y_max: f64,
}

impl PixelBox {
    pub fn centre(&self) -> [f64; 2] {
        [
            (self.x_min + self.x_max) / 2.0,
            (self.y_min + self.y_max) / 2.0,
        ]
    }

    pub fn width(&self) -> f64 {
        self.x_max - self.x_min
    }

    pub fn height(&self) -> f64 {
        self.y_max - self.y_min
    }

    /// The part inside a `width` x `height` image, or `None` when nothing of it is.
    pub fn clipped(&self, width: u32, height: u32) -> Option<PixelBox> {
        let (w, h) = (width as f64, height as f64);
        let b = PixelBox {
            x_min: self.x_min.clamp(0.0, w),
            y_min: self.y_min.clamp(0.0, h),
            x_max: self.x_max.clamp(0.0, w),
            y_max: self.y_max.clamp(0.0, h),
        };
        (b.width() > 0.0 && b.height() > 0.0).then_some(b)
    }
}

impl Pinhole {
    /// The point in the camera's frame: x right, y up, -z forward.
    pub fn to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [p[0] - self.pos[0], p[1] - self.pos[1], p[2] - self.pos[2]];
        let m = &self.xmat;
        [0, 1, 2].map(|axis| m[axis] * d[0] + m[3 + axis] * d[1] + m[6 + axis] * d[2])
    }

    /// Pixel coordinates (x from the left, y from the top, pixel centres at +0.5) of `p` in a
    /// `width` x `height` image, or `None` when it is behind the camera. Points outside the
    /// image are returned as they fall, outside `0..width`, `0..height`.
    pub fn project(&self, p: [f64; 3], width: u32, height: u32) -> Option<[f64; 2]> {
        let [x, y, z] = self.to_camera(p);
        if z >= -1e-6 {
            return None;
        }
        let (w, h) = (width as f64, height as f64);
        let focal = h / 2.0 / (self.fovy.to_radians() / 2.0).tan();
        Some([w / 2.0 + focal * x / -z, h / 2.0 - focal * y / -z])
    }

    /// The box around `points` in the image, or `None` when any is behind the camera.
    pub fn bound(&self, points: &[[f64; 3]], width: u32, height: u32) -> Option<PixelBox> {
        let mut b = PixelBox {
            x_min: f64::INFINITY,
            y_min: f64::INFINITY,
            x_max: f64::NEG_INFINITY,
            y_max: f64::NEG_INFINITY,
        };
        for p in points {
            let [x, y] = self.project(*p, width, height)?;
            b.x_min = b.x_min.min(x);
            b.y_min = b.y_min.min(y);
            b.x_max = b.x_max.max(x);
            b.y_max = b.y_max.max(y);
        }
        (!points.is_empty()).then_some(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_on_the_axis_lands_in_the_centre_and_the_edge_of_the_fov_on_the_edge() {
        // Identity rotation: the camera at the origin looks down -z.
        let cam = Pinhole {
            pos: [0.0; 3],
            xmat: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            fovy: 90.0,
        };
        assert_eq!(cam.project([0.0, 0.0, -2.0], 100, 100), Some([50.0, 50.0]));
        // At 45 degrees up (half of fovy) the point is on the top edge; right is +x.
        let top = cam.project([0.0, 1.0, -1.0], 100, 100).unwrap();
        assert!((top[1] - 0.0).abs() < 1e-9, "{top:?}");
        let right = cam.project([0.5, 0.0, -1.0], 100, 100).unwrap();
        assert!((right[0] - 75.0).abs() < 1e-9, "{right:?}");
        assert_eq!(cam.project([0.0, 0.0, 1.0], 100, 100), None);
    }
}
