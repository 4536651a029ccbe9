//! [`Pose`]: a position and a unit-quaternion orientation, and its document form [`PoseSpec`].
//!
//! See the [module documentation](super) for the conventions.

use nalgebra::{Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{KinematicsError, Transform};
use crate::field::FieldPath;

/// How far from 1 the norm of a given quaternion may be before it is rejected (it is then
/// normalised). Loose enough for quaternions written with four decimals
/// (`[0.7071, 0, 0, 0.7071]`), tight enough to catch a wrong component or a wrong order.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// A pose as a document: `{"position_m": [x, y, z], "quaternion_wxyz": [w, x, y, z]}`.
///
/// A plain serde type with no invariants; [`Pose::from_spec`] validates it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"position_m": [0.9, 0.3, 0.4], "quaternion_wxyz": [0.5, 0.5, 0.5, 0.5]}))]
pub struct PoseSpec {
    /// Position, m, in the base frame of the D-H chain.
    #[schema(min_items = 3, max_items = 3)]
    pub position_m: [f64; 3],
    /// Orientation as a unit quaternion `[w, x, y, z]` (scalar first), base frame. Its norm
    /// must be 1 within 1e-3; it is normalised.
    #[schema(min_items = 4, max_items = 4)]
    pub quaternion_wxyz: [f64; 4],
}

/// A validated pose: where a frame is and how it is turned, relative to a parent frame.
///
/// The quaternion is unit and kept with `w >= 0` (`q` and `-q` are the same rotation), so equal
/// rotations print equal. Serialises as a [`PoseSpec`]; deserialising validates it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    position: Vector3<f64>,
    rotation: UnitQuaternion<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::identity()
    }
}

impl Pose {
    /// The identity: at the origin, not turned.
    pub fn identity() -> Self {
        Self {
            position: Vector3::zeros(),
            rotation: UnitQuaternion::identity(),
        }
    }

    /// A pose from a position (m) and a rotation.
    pub fn new(position: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Self {
        let rotation = if rotation.w < 0.0 {
            UnitQuaternion::new_unchecked(-rotation.into_inner())
        } else {
            rotation
        };
        Self { position, rotation }
    }

    /// Validates a pose document; `field` names it in errors (`pose`, `tool`): every number
    /// finite, the quaternion's norm 1 within [`QUATERNION_NORM_TOLERANCE`] (it is normalised).
    pub fn from_spec(spec: &PoseSpec, field: &FieldPath) -> Result<Self, KinematicsError> {
        let pf = field.at("position_m");
        for (i, v) in spec.position_m.iter().enumerate() {
            if !v.is_finite() {
                return Err(KinematicsError::invalid(
                    pf.index(i),
                    format!("must be a finite number, got {v}"),
                ));
            }
        }
        let qf = field.at("quaternion_wxyz");
        for (i, v) in spec.quaternion_wxyz.iter().enumerate() {
            if !v.is_finite() {
                return Err(KinematicsError::invalid(
                    qf.index(i),
                    format!("must be a finite number, got {v}"),
                ));
            }
        }
        let [w, x, y, z] = spec.quaternion_wxyz;
        let q = Quaternion::new(w, x, y, z);
        let norm = q.norm();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(KinematicsError::invalid(
                qf,
                format!(
                    "must be a unit quaternion [w, x, y, z]: its norm is {norm}, not 1 within \
                     {QUATERNION_NORM_TOLERANCE}"
                ),
            ));
        }
        Ok(Self::new(
            Vector3::from(spec.position_m),
            UnitQuaternion::new_unchecked(q / norm),
        ))
    }

    /// The document form.
    pub fn to_spec(&self) -> PoseSpec {
        PoseSpec {
            position_m: self.position.into(),
            quaternion_wxyz: self.quaternion_wxyz(),
        }
    }

    /// The pose of a rigid transform.
    pub fn from_transform(t: &Transform) -> Self {
        Self::new(
            t.translation.vector,
            UnitQuaternion::from_rotation_matrix(&t.rotation),
        )
    }

    /// The rigid transform of this pose (`p_parent = R p_child + position`).
    pub fn to_transform(&self) -> Transform {
        Transform::from_parts(
            Translation3::from(self.position),
            self.rotation.to_rotation_matrix(),
        )
    }

    /// Position, m.
    pub fn position(&self) -> Vector3<f64> {
        self.position
    }

    /// Orientation.
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        self.rotation
    }

    /// Orientation as a rotation matrix.
    pub fn rotation_matrix(&self) -> Rotation3<f64> {
        self.rotation.to_rotation_matrix()
    }

    /// The quaternion `[w, x, y, z]`.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = self.rotation.quaternion();
        [q.w, q.i, q.j, q.k]
    }

    /// `self * other`: `other` given in this pose's frame, seen from this pose's parent.
    pub fn compose(&self, other: &Pose) -> Pose {
        Self::new(
            self.position + self.rotation * other.position,
            self.rotation * other.rotation,
        )
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Pose {
        let r = self.rotation.inverse();
        Self::new(-(r * self.position), r)
    }

    /// Distance between the two positions, m.
    pub fn position_error(&self, other: &Pose) -> f64 {
        (self.position - other.position).norm()
    }

    /// Angle of the rotation that turns one orientation into the other, rad, in `[0, pi]`.
    /// Computed with `atan2`, so it resolves angles down to round-off (an `acos` of the
    /// quaternions' dot product would not resolve below ~1e-8 rad).
    pub fn orientation_error(&self, other: &Pose) -> f64 {
        rotation_angle(&(self.rotation.inverse() * other.rotation))
    }
}

/// The angle of a unit quaternion's rotation, in `[0, pi]`.
fn rotation_angle(q: &UnitQuaternion<f64>) -> f64 {
    let q = q.quaternion();
    2.0 * q.imag().norm().atan2(q.w.abs())
}

impl Serialize for Pose {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_spec().serialize(s)
    }
}

impl<'de> Deserialize<'de> for Pose {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let spec = PoseSpec::deserialize(d)?;
        Pose::from_spec(&spec, &FieldPath::root()).map_err(serde::de::Error::custom)
    }
}
