//! Pinhole cameras (SPEC §1): intrinsics, world → camera extrinsics with OpenCV axes, projection
//! and back-projection.
//!
//! A world point `x` maps to `p = R x + t`; its depth is `p.z` and its pixel is
//! `(fx·p.x/z + cx, fy·p.y/z + cy)`, with pixel centres at integer coordinates. Points with
//! `z <= MIN_DEPTH` are not observed by the camera.
//!
//! **May import:** nothing of the crate (the bottom).

use glam::{Mat3, Mat4, Vec2, Vec3, Vec4};

/// Camera depth at or below which a point is not observed (SPEC §1).
pub const MIN_DEPTH: f32 = 1e-4;

/// How far the rotation part of an extrinsic may be from orthonormal (max |RᵀR − I| entry)
/// before it is rejected. Extrinsics stored as float64 from a calibration are orthonormal to
/// ~1e-12; 1e-3 still admits float32 round trips and hand-written matrices with 3–4 decimals.
pub const RIGIDITY_TOLERANCE: f32 = 1e-3;

/// Why a camera description is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GeometryError {
    /// fx or fy is not a positive finite number, or cx, cy are not finite.
    #[error("intrinsics [fx, fy, cx, cy] = {0:?}: focal lengths must be positive and all values finite")]
    BadIntrinsics([f64; 4]),
    /// The extrinsic contains NaN or infinity.
    #[error("extrinsic matrix has non-finite entries")]
    NonFiniteExtrinsic,
    /// The last row of the extrinsic is not `[0, 0, 0, 1]`.
    #[error("extrinsic matrix last row is {0:?}, expected [0, 0, 0, 1]")]
    NotHomogeneous([f64; 4]),
    /// The rotation part is singular or not a rotation.
    #[error("extrinsic rotation is not a rotation (det = {det:.6}, max |RᵀR − I| = {orthogonality_error:.2e}); a singular or scaled matrix cannot be a world → camera pose")]
    NotRigid {
        /// Determinant of the 3×3 part.
        det: f32,
        /// Largest entry of |RᵀR − I|.
        orthogonality_error: f32,
    },
    /// The image has zero width or height.
    #[error("image size {width}×{height} is empty")]
    EmptyImage {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
}

/// Pinhole intrinsics `[fx, fy, cx, cy]` in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along u.
    pub fx: f32,
    /// Focal length along v.
    pub fy: f32,
    /// Principal point, column.
    pub cx: f32,
    /// Principal point, row.
    pub cy: f32,
}

impl Intrinsics {
    /// Validated intrinsics from `[fx, fy, cx, cy]`.
    pub fn new(params: [f64; 4]) -> Result<Self, GeometryError> {
        let [fx, fy, cx, cy] = params;
        let ok = params.iter().all(|v| v.is_finite()) && fx > 0.0 && fy > 0.0;
        if !ok {
            return Err(GeometryError::BadIntrinsics(params));
        }
        Ok(Self { fx: fx as f32, fy: fy as f32, cx: cx as f32, cy: cy as f32 })
    }

    /// `[fx, fy, cx, cy]`.
    pub fn to_array(self) -> [f32; 4] {
        [self.fx, self.fy, self.cx, self.cy]
    }
}

/// A calibrated camera: intrinsics, world → camera pose and image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    intrinsics: Intrinsics,
    rotation: Mat3,
    translation: Vec3,
    width: u32,
    height: u32,
}

impl Camera {
    /// A camera from intrinsics, a row-major 4×4 world → camera matrix and the image size.
    /// Rejects non-finite, non-homogeneous, singular or non-rigid extrinsics.
    pub fn new(
        intrinsics: Intrinsics,
        world_to_camera: [[f64; 4]; 4],
        width: u32,
        height: u32,
    ) -> Result<Self, GeometryError> {
        if width == 0 || height == 0 {
            return Err(GeometryError::EmptyImage { width, height });
        }
        let m = world_to_camera;
        if m.iter().flatten().any(|v| !v.is_finite()) {
            return Err(GeometryError::NonFiniteExtrinsic);
        }
        let last = m[3];
        let expected = [0.0, 0.0, 0.0, 1.0];
        if last.iter().zip(expected).any(|(a, b)| (a - b).abs() > 1e-6) {
            return Err(GeometryError::NotHomogeneous(last));
        }
        let col = |j: usize| Vec3::new(m[0][j] as f32, m[1][j] as f32, m[2][j] as f32);
        let rotation = Mat3::from_cols(col(0), col(1), col(2));
        let translation = col(3);
        let det = rotation.determinant();
        let gram = rotation.transpose() * rotation - Mat3::IDENTITY;
        let orthogonality_error = gram.to_cols_array().iter().fold(0.0f32, |a, v| a.max(v.abs()));
        if !(orthogonality_error <= RIGIDITY_TOLERANCE && (det - 1.0).abs() <= 3.0 * RIGIDITY_TOLERANCE) {
            return Err(GeometryError::NotRigid { det, orthogonality_error });
        }
        Ok(Self { intrinsics, rotation, translation, width, height })
    }

    /// A camera at `eye` looking at `target` (OpenCV axes: x right, y down, z forward), with
    /// `up` giving the world direction that appears upwards in the image.
    pub fn look_at(
        eye: Vec3,
        target: Vec3,
        up: Vec3,
        intrinsics: Intrinsics,
        width: u32,
        height: u32,
    ) -> Result<Self, GeometryError> {
        let z = (target - eye).normalize_or_zero();
        let x = z.cross(-up).normalize_or_zero();
        let y = z.cross(x);
        if z == Vec3::ZERO || x == Vec3::ZERO {
            return Err(GeometryError::NotRigid { det: 0.0, orthogonality_error: 1.0 });
        }
        // Rows of R are the camera axes in world coordinates.
        let r = Mat3::from_cols(x, y, z).transpose();
        let t = -(r * eye);
        let row = |i: usize| {
            let v = r.row(i);
            [v.x as f64, v.y as f64, v.z as f64, t[i] as f64]
        };
        Self::new(intrinsics, [row(0), row(1), row(2), [0.0, 0.0, 0.0, 1.0]], width, height)
    }

    /// The intrinsics.
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// Image width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The world → camera matrix.
    pub fn world_to_camera(&self) -> Mat4 {
        Mat4::from_cols(
            self.rotation.x_axis.extend(0.0),
            self.rotation.y_axis.extend(0.0),
            self.rotation.z_axis.extend(0.0),
            self.translation.extend(1.0),
        )
    }

    /// Camera centre in world coordinates.
    pub fn center(&self) -> Vec3 {
        -(self.rotation.transpose() * self.translation)
    }

    /// Rows of `[R | t]`, the form the kernels use (`p_i = row_i · (x, 1)`).
    pub fn rows(&self) -> [Vec4; 3] {
        let r = self.rotation.transpose();
        [r.x_axis.extend(self.translation.x), r.y_axis.extend(self.translation.y), r.z_axis.extend(self.translation.z)]
    }

    /// Camera coordinates `R x + t` of a world point.
    pub fn to_camera(&self, x: Vec3) -> Vec3 {
        self.rotation * x + self.translation
    }

    /// Pixel `(u, v)` and depth `z` of a world point, or `None` when `z <= MIN_DEPTH`.
    pub fn project(&self, x: Vec3) -> Option<(Vec2, f32)> {
        let p = self.to_camera(x);
        if p.z <= MIN_DEPTH {
            return None;
        }
        let k = self.intrinsics;
        Some((Vec2::new(k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy), p.z))
    }

    /// The world point seen at pixel `(u, v)` with camera depth `z`.
    pub fn back_project(&self, uv: Vec2, z: f32) -> Vec3 {
        let k = self.intrinsics;
        let p = Vec3::new((uv.x - k.cx) / k.fx * z, (uv.y - k.cy) / k.fy * z, z);
        self.rotation.transpose() * (p - self.translation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intr() -> Intrinsics {
        Intrinsics::new([100.0, 100.0, 50.0, 40.0]).unwrap()
    }

    #[test]
    fn project_back_project_round_trip() {
        let cam = Camera::look_at(Vec3::new(0.5, -0.4, 0.8), Vec3::ZERO, Vec3::Z, intr(), 100, 80).unwrap();
        let x = Vec3::new(0.05, 0.02, 0.03);
        let (uv, z) = cam.project(x).unwrap();
        assert!((cam.back_project(uv, z) - x).length() < 1e-5);
        // The target projects to the principal point.
        let (c, _) = cam.project(Vec3::ZERO).unwrap();
        assert!((c - Vec2::new(50.0, 40.0)).length() < 1e-4);
        assert!((cam.center() - Vec3::new(0.5, -0.4, 0.8)).length() < 1e-5);
    }

    #[test]
    fn behind_camera_is_not_observed() {
        let cam = Camera::look_at(Vec3::new(0.0, 0.0, 1.0), Vec3::ZERO, Vec3::Y, intr(), 100, 80).unwrap();
        assert!(cam.project(Vec3::new(0.0, 0.0, 2.0)).is_none());
    }

    #[test]
    fn rejects_bad_extrinsics_and_intrinsics() {
        let id = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
        assert!(Camera::new(intr(), id, 10, 10).is_ok());
        let mut singular = id;
        singular[2][2] = 0.0;
        assert!(matches!(Camera::new(intr(), singular, 10, 10), Err(GeometryError::NotRigid { .. })));
        let mut nan = id;
        nan[0][3] = f64::NAN;
        assert_eq!(Camera::new(intr(), nan, 10, 10), Err(GeometryError::NonFiniteExtrinsic));
        let mut proj = id;
        proj[3][2] = 1.0;
        assert!(matches!(Camera::new(intr(), proj, 10, 10), Err(GeometryError::NotHomogeneous(_))));
        assert!(Intrinsics::new([0.0, 1.0, 0.0, 0.0]).is_err());
        assert!(Intrinsics::new([1.0, 1.0, f64::INFINITY, 0.0]).is_err());
        assert!(Camera::new(intr(), id, 0, 10).is_err());
    }
}
