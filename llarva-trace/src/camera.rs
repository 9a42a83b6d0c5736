//! The pinhole camera, OpenCV convention.

use serde::{Deserialize, Serialize};

use crate::vec3::{cross, dot, norm, normalize, sub};
use crate::{Pixel, TraceError};

/// Points closer to the image plane than this (metres, along the optical axis) do not project:
/// their pixel coordinates would blow up.
const MIN_DEPTH_M: f64 = 1e-9;

/// How far `R Rᵀ` may stray from the identity before a matrix is refused as a rotation.
const ROTATION_TOLERANCE: f64 = 1e-6;

/// Pinhole intrinsics in pixels, plus the image size they belong to.
///
/// `fx`, `fy` are focal lengths and `(cx, cy)` the principal point, all in pixels of an image
/// `width` x `height` pixels, u to the right, v down. Fields are public for reading and building;
/// a [`Camera`] checks them with [`Intrinsics::validate`] when it is made or deserialized.
///
/// ```
/// use llarva_trace::Intrinsics;
///
/// let k = Intrinsics::from_fovy(128, 128, 90.0)?;
/// assert!((k.fy - 64.0).abs() < 1e-9 && k.fx == k.fy);
/// assert_eq!((k.cx, k.cy), (64.0, 64.0));
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Horizontal focal length, pixels.
    pub fx: f64,
    /// Vertical focal length, pixels.
    pub fy: f64,
    /// Principal point, horizontal, pixels from the left edge.
    pub cx: f64,
    /// Principal point, vertical, pixels from the top edge.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl Intrinsics {
    /// Square-pixel intrinsics from a vertical field of view in degrees:
    /// `fy = (height / 2) / tan(fovy / 2)`, `fx = fy`, principal point at the image centre.
    ///
    /// ```
    /// use llarva_trace::Intrinsics;
    ///
    /// let k = Intrinsics::from_fovy(640, 480, 60.0)?;
    /// assert!((k.fy - 240.0 / 30f64.to_radians().tan()).abs() < 1e-9);
    /// assert_eq!((k.cx, k.cy), (320.0, 240.0));
    /// assert!(Intrinsics::from_fovy(640, 480, 180.0).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from_fovy(width: u32, height: u32, fovy_degrees: f64) -> Result<Self, TraceError> {
        if !(fovy_degrees > 0.0 && fovy_degrees < 180.0) {
            return Err(TraceError::InvalidFieldOfView(fovy_degrees));
        }
        let fy = (f64::from(height) / 2.0) / (fovy_degrees.to_radians() / 2.0).tan();
        let k = Self {
            fx: fy,
            fy,
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
            width,
            height,
        };
        k.validate()?;
        Ok(k)
    }

    /// Checks that the focal lengths are positive and finite, the principal point finite and the
    /// image at least 1x1 pixels.
    ///
    /// ```
    /// use llarva_trace::Intrinsics;
    ///
    /// let mut k = Intrinsics::from_fovy(128, 128, 45.0)?;
    /// assert!(k.validate().is_ok());
    /// k.fx = -1.0;
    /// assert_eq!(
    ///     k.validate().unwrap_err().to_string(),
    ///     "camera intrinsic `fx` must be positive and finite, got -1"
    /// );
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn validate(&self) -> Result<(), TraceError> {
        for (name, value) in [("fx", self.fx), ("fy", self.fy)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(TraceError::InvalidIntrinsic {
                    name,
                    requirement: "positive and finite",
                    value,
                });
            }
        }
        for (name, value) in [("cx", self.cx), ("cy", self.cy)] {
            if !value.is_finite() {
                return Err(TraceError::InvalidIntrinsic {
                    name,
                    requirement: "finite",
                    value,
                });
            }
        }
        if self.width == 0 || self.height == 0 {
            return Err(TraceError::InvalidImageSize {
                width: self.width,
                height: self.height,
            });
        }
        Ok(())
    }

    /// The 3x3 calibration matrix `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`, row-major.
    ///
    /// ```
    /// use llarva_trace::Intrinsics;
    ///
    /// let k = Intrinsics::from_fovy(100, 100, 90.0)?.matrix();
    /// assert_eq!(k[0][2], 50.0);
    /// assert_eq!(k[2], [0.0, 0.0, 1.0]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }
}

/// A ray in world coordinates (metres): the points `origin + s * direction` for `s >= 0`.
///
/// ```
/// use llarva_trace::Ray;
///
/// let ray = Ray { origin: [0.0, 0.0, 1.0], direction: [1.0, 0.0, 0.0] };
/// assert_eq!(ray.at(2.0), [2.0, 0.0, 1.0]);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ray {
    /// Start of the ray (the camera centre for [`Camera::ray`]), metres.
    pub origin: [f64; 3],
    /// Unit direction for rays from [`Camera::ray`].
    pub direction: [f64; 3],
}

impl Ray {
    /// The point `distance` along the ray; in metres when `direction` is a unit vector.
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 60.0, 64, 64)?;
    /// let hit = cam.ray(llarva_trace::Pixel::new(32.0, 32.0)).at(2.0);
    /// assert!(hit.iter().all(|c| c.abs() < 1e-12));
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn at(&self, distance: f64) -> [f64; 3] {
        [
            self.origin[0] + distance * self.direction[0],
            self.origin[1] + distance * self.direction[1],
            self.origin[2] + distance * self.direction[2],
        ]
    }
}

/// A calibrated pinhole camera in the OpenCV convention: camera x right, y down, z forward,
/// pixels `u` right and `v` down, integer pixel `(i, j)` covering `[i, i+1) x [j, j+1)`.
///
/// The pose is the world-to-camera extrinsic `p_cam = R p_world + t` (metres). A camera
/// serializes as its intrinsics, `rotation` (R, row-major) and `translation` (t), and is
/// checked again when deserialized.
///
/// ```
/// use llarva_trace::{Camera, Pixel};
///
/// // The documented front view of the Franka workspace, 128x128, world z up.
/// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
/// let centre = cam.project([0.3, 0.0, 0.8]).unwrap();
/// assert!((centre.x - 64.0).abs() < 1e-9 && (centre.y - 64.0).abs() < 1e-9);
/// // Behind the camera: no pixel.
/// assert_eq!(cam.project([2.0, 0.0, 2.0]), None);
///
/// let json = serde_json::to_string(&cam).unwrap();
/// let back: Camera = serde_json::from_str(&json).unwrap();
/// assert_eq!(back, cam);
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CameraRepr", into = "CameraRepr")]
pub struct Camera {
    intrinsics: Intrinsics,
    /// Rows are the camera's x, y, z axes in world coordinates.
    rotation: [[f64; 3]; 3],
    translation: [f64; 3],
}

/// The serialized form; deserialization goes through [`Camera::from_parts`] so that a hand-edited
/// file cannot produce a camera that breaks the invariants.
#[derive(Serialize, Deserialize)]
struct CameraRepr {
    intrinsics: Intrinsics,
    rotation: [[f64; 3]; 3],
    translation: [f64; 3],
}

impl TryFrom<CameraRepr> for Camera {
    type Error = TraceError;

    fn try_from(repr: CameraRepr) -> Result<Self, TraceError> {
        Camera::from_parts(repr.intrinsics, repr.rotation, repr.translation)
    }
}

impl From<Camera> for CameraRepr {
    fn from(cam: Camera) -> Self {
        CameraRepr {
            intrinsics: cam.intrinsics,
            rotation: cam.rotation,
            translation: cam.translation,
        }
    }
}

fn check_finite(what: &str, values: &[f64]) -> Result<(), TraceError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(TraceError::NonFinite {
            what: what.to_owned(),
            value: values.to_vec(),
        })
    }
}

impl Camera {
    /// A camera at `eye` looking at `target` (metres, world frame), with `up` giving the image's
    /// upward direction, a vertical field of view in degrees and an image size in pixels.
    ///
    /// Axes: `z = normalize(target - eye)`, `x = normalize(z × up)`, `y = z × x`; intrinsics as
    /// in [`Intrinsics::from_fovy`].
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// assert_eq!(cam.eye(), [1.3, 0.0, 1.6]);
    /// // Looking along -x with z up, the image's right is world +y.
    /// assert!((cam.rotation()[0][1] - 1.0).abs() < 1e-12);
    /// assert!(Camera::look_at([0.0; 3], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], 45.0, 8, 8).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn look_at(
        eye: [f64; 3],
        target: [f64; 3],
        up: [f64; 3],
        fovy_degrees: f64,
        width: u32,
        height: u32,
    ) -> Result<Self, TraceError> {
        check_finite("look-at eye", &eye)?;
        check_finite("look-at target", &target)?;
        check_finite("look-at up", &up)?;
        let intrinsics = Intrinsics::from_fovy(width, height, fovy_degrees)?;
        let z = normalize(sub(target, eye)).ok_or(TraceError::EyeAtTarget(eye))?;
        let side = cross(z, up);
        // Relative test, so that a tiny but valid up vector is still accepted.
        if norm(side) <= 1e-9 * norm(up) || norm(side) == 0.0 {
            return Err(TraceError::DegenerateUp { up, forward: z });
        }
        let x = normalize(side).ok_or(TraceError::DegenerateUp { up, forward: z })?;
        let y = cross(z, x);
        let rotation = [x, y, z];
        let translation = [-dot(x, eye), -dot(y, eye), -dot(z, eye)];
        Ok(Self {
            intrinsics,
            rotation,
            translation,
        })
    }

    /// A camera from intrinsics and a 3x4 world-to-camera extrinsic `[R | t]` (row-major,
    /// metres), as OpenCV's `solvePnP` or a simulator's extrinsics give it.
    ///
    /// ```
    /// use llarva_trace::{Camera, Intrinsics};
    ///
    /// let k = Intrinsics::from_fovy(100, 100, 90.0)?;
    /// // Camera at the world origin looking down +z, y down.
    /// let cam = Camera::from_extrinsic(k, [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])?;
    /// let p = cam.project([1.0, 2.0, 4.0]).unwrap();
    /// assert_eq!((p.x, p.y), (62.5, 75.0));
    /// // A scaled block is not a rotation.
    /// assert!(Camera::from_extrinsic(k, [[2.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from_extrinsic(
        intrinsics: Intrinsics,
        matrix: [[f64; 4]; 3],
    ) -> Result<Self, TraceError> {
        let rotation = [0, 1, 2].map(|r| [matrix[r][0], matrix[r][1], matrix[r][2]]);
        let translation = [matrix[0][3], matrix[1][3], matrix[2][3]];
        Self::from_parts(intrinsics, rotation, translation)
    }

    /// A camera from intrinsics and a 4x4 homogeneous world-to-camera matrix whose last row is
    /// `[0, 0, 0, 1]`.
    ///
    /// ```
    /// use llarva_trace::{Camera, Intrinsics};
    ///
    /// let k = Intrinsics::from_fovy(100, 100, 90.0)?;
    /// let m = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]];
    /// let cam = Camera::from_extrinsic_4x4(k, m)?;
    /// assert_eq!(cam.eye(), [0.0, 0.0, -3.0]);
    /// let mut bad = m;
    /// bad[3][3] = 2.0;
    /// assert!(Camera::from_extrinsic_4x4(k, bad).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from_extrinsic_4x4(
        intrinsics: Intrinsics,
        matrix: [[f64; 4]; 4],
    ) -> Result<Self, TraceError> {
        if matrix[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(TraceError::NotHomogeneous(matrix[3]));
        }
        Self::from_extrinsic(intrinsics, [matrix[0], matrix[1], matrix[2]])
    }

    /// A camera from intrinsics, a world-to-camera rotation `R` (row-major) and translation `t`
    /// (metres), so that `p_cam = R p_world + t`.
    ///
    /// ```
    /// use llarva_trace::{Camera, Intrinsics};
    ///
    /// let k = Intrinsics::from_fovy(64, 48, 50.0)?;
    /// let cam = Camera::from_parts(k, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [0.0, 0.0, 2.0])?;
    /// assert_eq!(cam.translation(), [0.0, 0.0, 2.0]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from_parts(
        intrinsics: Intrinsics,
        rotation: [[f64; 3]; 3],
        translation: [f64; 3],
    ) -> Result<Self, TraceError> {
        intrinsics.validate()?;
        check_finite("pose rotation", rotation.as_flattened())?;
        check_finite("pose translation", &translation)?;
        let mut orthogonality_error: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                let want = if i == j { 1.0 } else { 0.0 };
                orthogonality_error =
                    orthogonality_error.max((dot(rotation[i], rotation[j]) - want).abs());
            }
        }
        let determinant = dot(rotation[0], cross(rotation[1], rotation[2]));
        if orthogonality_error > ROTATION_TOLERANCE || determinant <= 0.0 {
            return Err(TraceError::NotARotation {
                rotation,
                orthogonality_error,
                determinant,
            });
        }
        Ok(Self {
            intrinsics,
            rotation,
            translation,
        })
    }

    /// The intrinsics and image size.
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 96)?;
    /// assert_eq!((cam.intrinsics().width, cam.intrinsics().height), (128, 96));
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// The world-to-camera rotation `R`, row-major; its rows are the camera's x (right),
    /// y (down) and z (forward) axes in world coordinates.
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([0.0, 0.0, 5.0], [0.0; 3], [0.0, 1.0, 0.0], 45.0, 64, 64)?;
    /// assert_eq!(cam.rotation()[2], [0.0, 0.0, -1.0]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn rotation(&self) -> [[f64; 3]; 3] {
        self.rotation
    }

    /// The world-to-camera translation `t`, metres.
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([0.0, 0.0, 5.0], [0.0; 3], [0.0, 1.0, 0.0], 45.0, 64, 64)?;
    /// assert_eq!(cam.translation(), [0.0, 0.0, 5.0]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn translation(&self) -> [f64; 3] {
        self.translation
    }

    /// The 3x4 world-to-camera extrinsic `[R | t]`, row-major; the inverse of
    /// [`Camera::from_extrinsic`].
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let again = Camera::from_extrinsic(cam.intrinsics(), cam.extrinsic())?;
    /// assert_eq!(again, cam);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn extrinsic(&self) -> [[f64; 4]; 3] {
        let (r, t) = (self.rotation, self.translation);
        [0, 1, 2].map(|i| [r[i][0], r[i][1], r[i][2], t[i]])
    }

    /// The camera centre in world coordinates, metres: `-Rᵀ t`.
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let eye = cam.eye();
    /// assert!((eye[0] - 1.3).abs() < 1e-12 && (eye[2] - 1.6).abs() < 1e-12);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn eye(&self) -> [f64; 3] {
        let minus_t = self.translation.map(|c| -c);
        self.rotate_to_world(minus_t)
    }

    /// A world point (metres) in camera coordinates (metres; x right, y down, z forward).
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([0.0, 0.0, 5.0], [0.0; 3], [0.0, 1.0, 0.0], 45.0, 64, 64)?;
    /// assert_eq!(cam.world_to_camera([0.0, 0.0, 0.0]), [0.0, 0.0, 5.0]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn world_to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [
            dot(r[0], p) + self.translation[0],
            dot(r[1], p) + self.translation[1],
            dot(r[2], p) + self.translation[2],
        ]
    }

    /// A camera-frame point (metres) in world coordinates; the inverse of
    /// [`Camera::world_to_camera`].
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let p = [0.4, -0.1, 0.9];
    /// let back = cam.camera_to_world(cam.world_to_camera(p));
    /// assert!((0..3).all(|i| (back[i] - p[i]).abs() < 1e-12));
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn camera_to_world(&self, p_cam: [f64; 3]) -> [f64; 3] {
        self.rotate_to_world(sub(p_cam, self.translation))
    }

    fn rotate_to_world(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|j| r[0][j] * v[0] + r[1][j] * v[1] + r[2][j] * v[2])
    }

    /// The pixel where a world point (metres) appears: `u = fx x/z + cx`, `v = fy y/z + cy` in
    /// camera coordinates. `None` when the point is behind the camera or on its plane
    /// (`z <= 1e-9` m) or not finite. The pixel may lie outside the image; see
    /// [`Camera::in_frame`].
    ///
    /// ```
    /// use llarva_trace::Camera;
    ///
    /// let cam = Camera::look_at([0.0, 0.0, 5.0], [0.0; 3], [0.0, 1.0, 0.0], 90.0, 100, 100)?;
    /// let p = cam.project([1.0, 0.0, 0.0]).unwrap();
    /// assert!((p.x - 60.0).abs() < 1e-12 && (p.y - 50.0).abs() < 1e-12);
    /// assert_eq!(cam.project([0.0, 0.0, 6.0]), None);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn project(&self, p: [f64; 3]) -> Option<Pixel> {
        let [x, y, z] = self.world_to_camera(p);
        // NaN depth (a non-finite input) must also be rejected, hence `is_nan`.
        if z.is_nan() || z <= MIN_DEPTH_M {
            return None;
        }
        let k = &self.intrinsics;
        let pixel = Pixel::new(k.fx * x / z + k.cx, k.fy * y / z + k.cy);
        (pixel.x.is_finite() && pixel.y.is_finite()).then_some(pixel)
    }

    /// The world point (metres) seen at `pixel` at depth `depth_m` along the optical axis (the
    /// camera-frame z, as a depth buffer stores it; not the distance along the ray).
    ///
    /// ```
    /// use llarva_trace::{Camera, Pixel};
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let p = [0.5, 0.2, 0.9];
    /// let depth = cam.world_to_camera(p)[2];
    /// let back = cam.unproject(cam.project(p).unwrap(), depth)?;
    /// assert!((0..3).all(|i| (back[i] - p[i]).abs() < 1e-12));
    /// assert!(cam.unproject(Pixel::new(3.0, 4.0), -1.0).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn unproject(&self, pixel: Pixel, depth_m: f64) -> Result<[f64; 3], TraceError> {
        if !(depth_m.is_finite() && depth_m > 0.0) {
            return Err(TraceError::InvalidDepth(depth_m));
        }
        let d = self.camera_direction(pixel)?;
        Ok(self.camera_to_world(d.map(|c| c * depth_m)))
    }

    /// The ray from the camera centre through `pixel` (sub-pixel coordinates), with a unit
    /// direction in world coordinates.
    ///
    /// Non-finite pixel coordinates give a ray with a NaN direction rather than an error, so that
    /// this stays infallible; [`Camera::unproject`] checks them.
    ///
    /// ```
    /// use llarva_trace::{Camera, Pixel};
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let ray = cam.ray(Pixel::new(64.0, 64.0));
    /// let target = ray.at((1.0f64 + 0.8 * 0.8).sqrt());
    /// assert!((target[0] - 0.3).abs() < 1e-12 && (target[2] - 0.8).abs() < 1e-12);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn ray(&self, pixel: Pixel) -> Ray {
        let k = &self.intrinsics;
        let d = [(pixel.x - k.cx) / k.fx, (pixel.y - k.cy) / k.fy, 1.0];
        let direction = normalize(d).unwrap_or([f64::NAN; 3]);
        Ray {
            origin: self.eye(),
            direction: self.rotate_to_world(direction),
        }
    }

    fn camera_direction(&self, pixel: Pixel) -> Result<[f64; 3], TraceError> {
        if !(pixel.x.is_finite() && pixel.y.is_finite()) {
            return Err(TraceError::NonFinitePixel {
                x: pixel.x,
                y: pixel.y,
            });
        }
        let k = &self.intrinsics;
        Ok([(pixel.x - k.cx) / k.fx, (pixel.y - k.cy) / k.fy, 1.0])
    }

    /// Whether a sub-pixel point lies in the image: `0 <= x < width` and `0 <= y < height`
    /// (pixel `(i, j)` covers `[i, i+1)`, so `x = width` is just outside).
    ///
    /// ```
    /// use llarva_trace::{Camera, Pixel};
    ///
    /// let cam = Camera::look_at([0.0, 0.0, 5.0], [0.0; 3], [0.0, 1.0, 0.0], 45.0, 128, 128)?;
    /// assert!(cam.in_frame(Pixel::new(0.0, 127.99)));
    /// assert!(!cam.in_frame(Pixel::new(128.0, 5.0)));
    /// assert!(!cam.in_frame(Pixel::new(-0.01, 5.0)));
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn in_frame(&self, pixel: Pixel) -> bool {
        pixel.x >= 0.0
            && pixel.y >= 0.0
            && pixel.x < f64::from(self.intrinsics.width)
            && pixel.y < f64::from(self.intrinsics.height)
    }
}
