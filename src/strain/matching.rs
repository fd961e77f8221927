//! Matching diffraction grains to CT grains, and the frame transform between them.
//!
//! 3DXRD grain ids are not CT labels: a diffraction grain is paired with a CT grain by position,
//! after mapping its centre of mass from the diffraction sample frame into the CT frame with a
//! rigid transform `x_ct = R x_dif + t` ([`RigidTransform`]).
//!
//! * [`match_grains`] pairs the two sets one-to-one within a distance tolerance (optionally gated by
//!   grain size), and reports the grains of both kinds left unmatched and the ambiguous matches.
//! * [`fit_transform`] estimates the transform from the data by iterative closest point (ICP) with
//!   robust (χ²-median) outlier rejection and a Kabsch step ([`kabsch`]); [`fit_transform_global`]
//!   does the same without an initial guess, from the 24 axis-aligned rotations and the principal
//!   axes of the two clouds ([`initial_guesses`]), spun about the most distinct one.
//! * [`FrameTransformSpec`] / [`TransformSpec`] parse the manifest's frame transform
//!   (`rotation = [[…],[…],[…]]` or `rotation_vector_deg = […]`, `translation = […]`, or `"fit"`).
//!
//! Everything here takes plain slices of [`MatchPoint`] (SI: metres) and returns indices into them,
//! so it is independent of the file readers. Neighbour searches use a k-d tree: matching and each
//! ICP iteration cost O(N log N). Measured on 10⁵ grains (test build, 2 shared cores): matching
//! ≈ 0.6 s, a fit from a nearby start ≈ 2 s, a fit with no initial guess ≈ 14 s.

use crate::tensor::{Mat3, Vec3};
use nalgebra::{Rotation3, SymmetricEigen};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::hash::{Hash, Hasher};

// ---------------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------------

/// Why a transform could not be built or fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchError {
    /// Fewer points (or inlier pairs) than the estimate needs.
    #[error("too few {what}: need at least {needed}, found {found}")]
    TooFewPoints {
        /// What was counted ("CT grains", "diffraction grains", "inlier pairs").
        what: &'static str,
        /// The minimum needed.
        needed: usize,
        /// How many there were.
        found: usize,
    },
    /// The points do not determine a rotation (all coincident or on one line).
    #[error("degenerate point set: {0}")]
    Degenerate(String),
    /// ICP did not settle within the iteration limit; the last estimate is kept for inspection.
    #[error(
        "the transform fit did not converge in {iterations} iterations (last inlier RMS {rms:e} m, \
         last step {last_step_deg:e}° / {last_step_m:e} m); raise max_iterations or give a better \
         initial transform"
    )]
    NotConverged {
        /// Iterations done.
        iterations: usize,
        /// Inlier RMS distance at the last iteration, m.
        rms: f64,
        /// Rotation change of the last iteration, degrees.
        last_step_deg: f64,
        /// Translation change of the last iteration (at the diffraction centroid), m.
        last_step_m: f64,
        /// The last estimate (boxed to keep the error small).
        transform: Box<RigidTransform>,
    },
    /// A rotation matrix that is not a proper rotation, or a bad axis/angle.
    #[error("invalid rotation: {0}")]
    InvalidRotation(String),
    /// A manifest transform specification that is incomplete or contradictory.
    #[error("invalid frame transform: {0}")]
    InvalidSpec(String),
    /// A NaN or infinite value where a number is needed.
    #[error("non-finite value in {0}")]
    NonFinite(String),
}

impl MatchError {
    /// This error as an [`InputError`](crate::error::InputError) located at a manifest key, for
    /// the manifest reader (a bad rotation is a physics error, an incomplete table a format
    /// error, a NaN a value error).
    pub fn to_input_error(
        &self,
        file: impl AsRef<std::path::Path>,
        line: Option<usize>,
        key: &str,
    ) -> crate::error::InputError {
        use crate::error::{InputError, InputErrorKind};
        let kind = match self {
            MatchError::InvalidRotation(_) => InputErrorKind::Physics,
            MatchError::NonFinite(_) => InputErrorKind::Value,
            _ => InputErrorKind::Format,
        };
        let e = InputError::new(kind, file, self.to_string()).in_column(key);
        match line {
            Some(l) => e.at_line(l),
            None => e,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Rigid transforms
// ---------------------------------------------------------------------------------------------

/// Largest `|RᵀR − I|_ij` accepted for a rotation matrix typed into a manifest (≈ 6 significant
/// digits); the matrix is then replaced by the nearest exact rotation.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-6;

/// A rigid transform from the diffraction sample frame to the CT frame: `x_ct = R x_dif + t`.
///
/// `rotation` is a proper rotation (`RᵀR = I`, `det R = +1`); `translation` is in metres.
/// Serialised (for reports) as `{ rotation: [[r11,r12,r13],[…],[…]] (rows), translation_m: […] }`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(into = "TransformRepr")]
pub struct RigidTransform {
    /// `R`, a proper rotation.
    pub rotation: Mat3,
    /// `t`, m.
    pub translation: Vec3,
}

#[derive(Serialize)]
struct TransformRepr {
    rotation: [[f64; 3]; 3],
    translation_m: [f64; 3],
}

impl From<RigidTransform> for TransformRepr {
    fn from(t: RigidTransform) -> Self {
        TransformRepr {
            rotation: t.rotation_rows(),
            translation_m: [t.translation.x, t.translation.y, t.translation.z],
        }
    }
}

impl Default for RigidTransform {
    fn default() -> Self {
        Self::identity()
    }
}

impl RigidTransform {
    /// `R = I`, `t = 0`.
    pub fn identity() -> Self {
        RigidTransform { rotation: Mat3::identity(), translation: Vec3::zeros() }
    }

    /// From a rotation matrix and a translation (m). The matrix must be orthonormal to
    /// [`ORTHONORMAL_TOLERANCE`] with `det = +1`; it is then projected onto the nearest exact
    /// rotation (`U Vᵀ` of its SVD) so that rounding in a typed matrix does not accumulate.
    pub fn from_rotation_matrix(rotation: Mat3, translation: Vec3) -> Result<Self, MatchError> {
        if rotation.iter().any(|v| !v.is_finite()) {
            return Err(MatchError::NonFinite("the rotation matrix".into()));
        }
        if translation.iter().any(|v| !v.is_finite()) {
            return Err(MatchError::NonFinite("the translation".into()));
        }
        let det = rotation.determinant();
        let err = (rotation.transpose() * rotation - Mat3::identity()).amax();
        if err > ORTHONORMAL_TOLERANCE {
            return Err(MatchError::InvalidRotation(format!(
                "the matrix is not orthonormal: max |RᵀR − I| = {err:.3e} > {ORTHONORMAL_TOLERANCE:e} \
                 (rows must be unit vectors at right angles; give at least 7 significant digits)"
            )));
        }
        if det < 0.0 {
            return Err(MatchError::InvalidRotation(format!(
                "det R = {det:.6} is a reflection, not a rotation: the two frames differ in \
                 handedness (one axis has the opposite sign); no rigid transform maps them"
            )));
        }
        Ok(RigidTransform { rotation: nearest_rotation(&rotation), translation })
    }

    /// From a rotation vector in degrees (axis × angle, right-handed) and a translation (m):
    /// `R = exp([θ n]×)` (Rodrigues).
    pub fn from_rotation_vector_deg(rotation_vector_deg: Vec3, translation: Vec3) -> Result<Self, MatchError> {
        if rotation_vector_deg.iter().any(|v| !v.is_finite()) {
            return Err(MatchError::NonFinite("the rotation vector".into()));
        }
        if translation.iter().any(|v| !v.is_finite()) {
            return Err(MatchError::NonFinite("the translation".into()));
        }
        let r = Rotation3::new(rotation_vector_deg * std::f64::consts::PI / 180.0);
        Ok(RigidTransform { rotation: r.into_inner(), translation })
    }

    /// From a rotation axis (any non-zero length), an angle in degrees (right-handed about the
    /// axis) and a translation (m).
    pub fn from_axis_angle_deg(axis: Vec3, angle_deg: f64, translation: Vec3) -> Result<Self, MatchError> {
        if axis.iter().any(|v| !v.is_finite()) || !angle_deg.is_finite() {
            return Err(MatchError::NonFinite("the rotation axis or angle".into()));
        }
        let n = axis.norm();
        if n == 0.0 {
            return Err(MatchError::InvalidRotation("the rotation axis is the zero vector".into()));
        }
        Self::from_rotation_vector_deg(axis / n * angle_deg, translation)
    }

    /// `x_ct = R x + t`.
    pub fn apply(&self, x: &Vec3) -> Vec3 {
        self.rotation * x + self.translation
    }

    /// The inverse, `x_dif = Rᵀ x_ct − Rᵀ t`.
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        RigidTransform { rotation: rt, translation: -(rt * self.translation) }
    }

    /// `self ∘ first`: apply `first`, then `self`.
    pub fn compose(&self, first: &RigidTransform) -> Self {
        RigidTransform {
            rotation: self.rotation * first.rotation,
            translation: self.rotation * first.translation + self.translation,
        }
    }

    /// The rotation angle of `R`, degrees in [0, 180].
    pub fn rotation_angle_deg(&self) -> f64 {
        rotation_angle(&self.rotation).to_degrees()
    }

    /// The rotation vector of `R` in degrees (axis × angle).
    pub fn rotation_vector_deg(&self) -> Vec3 {
        Rotation3::from_matrix_unchecked(self.rotation).scaled_axis() * (180.0 / std::f64::consts::PI)
    }

    /// The angle (degrees) of the rotation `R_selfᵀ R_other` taking one rotation to the other.
    pub fn angle_to_deg(&self, other: &RigidTransform) -> f64 {
        rotation_angle(&(self.rotation.transpose() * other.rotation)).to_degrees()
    }

    /// The rows of `R`, as a manifest writes them.
    pub fn rotation_rows(&self) -> [[f64; 3]; 3] {
        let r = &self.rotation;
        [[r[(0, 0)], r[(0, 1)], r[(0, 2)]], [r[(1, 0)], r[(1, 1)], r[(1, 2)]], [r[(2, 0)], r[(2, 1)], r[(2, 2)]]]
    }

    /// The manifest form of this transform with the translation in a length unit of
    /// `metres_per_unit` metres (the inverse of [`TransformSpec::to_transform`]).
    pub fn to_spec(&self, metres_per_unit: f64) -> TransformSpec {
        TransformSpec {
            rotation: Some(self.rotation_rows()),
            rotation_vector_deg: None,
            translation: Some([
                self.translation.x / metres_per_unit,
                self.translation.y / metres_per_unit,
                self.translation.z / metres_per_unit,
            ]),
        }
    }
}

/// Rotation angle of a rotation matrix, radians: `θ = atan2(|vee(R − Rᵀ)|/2, (tr R − 1)/2)`,
/// accurate near 0 and near π, unlike `acos((tr R − 1)/2)` alone.
fn rotation_angle(r: &Mat3) -> f64 {
    let s = Vec3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]).norm() * 0.5;
    let c = (r.trace() - 1.0) * 0.5;
    s.atan2(c)
}

/// The proper rotation nearest to `m` in the Frobenius norm: `U diag(1, 1, det(U Vᵀ)) Vᵀ`.
fn nearest_rotation(m: &Mat3) -> Mat3 {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap_or_else(Mat3::identity), svd.v_t.unwrap_or_else(Mat3::identity));
    let mut d = Mat3::identity();
    d[(2, 2)] = (u * vt).determinant().signum();
    u * d * vt
}

// ---------------------------------------------------------------------------------------------
// Manifest parsing
// ---------------------------------------------------------------------------------------------

/// The manifest table of a given frame transform, as written (translation in the manifest's
/// declared length unit). Exactly one of `rotation` (rows) and `rotation_vector_deg`, and
/// `translation`, must be given; [`TransformSpec::to_transform`] checks and converts.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformSpec {
    /// `R` row by row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation: Option<[[f64; 3]; 3]>,
    /// `R` as a rotation vector (axis × angle) in degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation_vector_deg: Option<[f64; 3]>,
    /// `t` in the manifest's length unit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub translation: Option<[f64; 3]>,
}

impl TransformSpec {
    /// The transform, with the translation converted to metres (`metres_per_unit` is the size of
    /// the manifest's length unit in metres, e.g. `1e-6` for µm). Both a rotation (one form only)
    /// and a translation are required: a silently assumed identity would mis-match every grain.
    pub fn to_transform(&self, metres_per_unit: f64) -> Result<RigidTransform, MatchError> {
        let t = self.translation.ok_or_else(|| MatchError::InvalidSpec("missing `translation = [x, y, z]`".into()))?;
        self.build(metres_per_unit, t, true)
    }

    /// As [`to_transform`](Self::to_transform), but a missing rotation is the identity and a
    /// missing translation zero (for the optional initial guess of a fit).
    pub fn to_transform_or_identity(&self, metres_per_unit: f64) -> Result<RigidTransform, MatchError> {
        self.build(metres_per_unit, self.translation.unwrap_or([0.0; 3]), false)
    }

    fn build(&self, metres_per_unit: f64, t: [f64; 3], need_rotation: bool) -> Result<RigidTransform, MatchError> {
        if !(metres_per_unit.is_finite() && metres_per_unit > 0.0) {
            return Err(MatchError::InvalidSpec(format!(
                "the length unit must be a positive size in metres, found {metres_per_unit}"
            )));
        }
        let t = Vec3::new(t[0], t[1], t[2]) * metres_per_unit;
        match (&self.rotation, &self.rotation_vector_deg) {
            (Some(_), Some(_)) => Err(MatchError::InvalidSpec(
                "give either `rotation` (a 3×3 matrix) or `rotation_vector_deg`, not both".into(),
            )),
            (Some(rows), None) => {
                let m = Mat3::new(
                    rows[0][0], rows[0][1], rows[0][2], rows[1][0], rows[1][1], rows[1][2], rows[2][0], rows[2][1],
                    rows[2][2],
                );
                RigidTransform::from_rotation_matrix(m, t)
            }
            (None, Some(v)) => RigidTransform::from_rotation_vector_deg(Vec3::new(v[0], v[1], v[2]), t),
            (None, None) if need_rotation => Err(MatchError::InvalidSpec(
                "missing rotation: give `rotation = [[..],[..],[..]]` (rows) or `rotation_vector_deg = \
                 [x, y, z]` (use [0, 0, 0] for none), or `\"fit\"` to estimate the transform"
                    .into(),
            )),
            (None, None) => RigidTransform::from_rotation_matrix(Mat3::identity(), t),
        }
    }
}

/// The manifest's frame transform from the diffraction sample frame to the CT frame.
///
/// Accepted forms (TOML):
/// * `frame_transform = "fit"` — estimate it ([`fit_transform_global`]);
/// * `frame_transform = { rotation = [[…],[…],[…]], translation = […] }` or with
///   `rotation_vector_deg = […]` — given;
/// * the same table with `fit = true` — estimate it, starting from the given transform (whose
///   rotation and translation are then optional).
#[derive(Debug, Clone, PartialEq)]
pub enum FrameTransformSpec {
    /// Use this transform as given.
    Given(TransformSpec),
    /// Estimate the transform, from this initial guess if any.
    Fit {
        /// The initial guess, if one was given.
        initial: Option<TransformSpec>,
    },
}

impl FrameTransformSpec {
    /// Is the transform to be fitted?
    pub fn is_fit(&self) -> bool {
        matches!(self, FrameTransformSpec::Fit { .. })
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameTable {
    #[serde(default)]
    fit: bool,
    #[serde(default)]
    rotation: Option<[[f64; 3]; 3]>,
    #[serde(default)]
    rotation_vector_deg: Option<[f64; 3]>,
    #[serde(default)]
    translation: Option<[f64; 3]>,
}

impl<'de> Deserialize<'de> for FrameTransformSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = FrameTransformSpec;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("\"fit\" or a table with `rotation` (3×3 rows) or `rotation_vector_deg`, and `translation`")
            }
            fn visit_str<E: serde::de::Error>(self, s: &str) -> Result<Self::Value, E> {
                if s == "fit" {
                    Ok(FrameTransformSpec::Fit { initial: None })
                } else {
                    Err(E::custom(format!(
                        "expected \"fit\" or a table with `rotation`/`rotation_vector_deg` and `translation`, \
                         found the string \"{s}\""
                    )))
                }
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
                let t = FrameTable::deserialize(serde::de::value::MapAccessDeserializer::new(map))?;
                let spec = TransformSpec {
                    rotation: t.rotation,
                    rotation_vector_deg: t.rotation_vector_deg,
                    translation: t.translation,
                };
                if t.fit {
                    let empty = spec == TransformSpec::default();
                    Ok(FrameTransformSpec::Fit { initial: if empty { None } else { Some(spec) } })
                } else {
                    Ok(FrameTransformSpec::Given(spec))
                }
            }
        }
        d.deserialize_any(V)
    }
}

// ---------------------------------------------------------------------------------------------
// k-d tree
// ---------------------------------------------------------------------------------------------

/// A static 3-d tree over a point set, stored implicitly: the sub-range `lo..hi` of `order` is a
/// subtree whose root is at `mid = (lo + hi)/2`, split along `dims[mid]`; points before `mid` have
/// a coordinate ≤ the root's, points after ≥. Built in O(N log N) with `select_nth_unstable`.
struct KdTree<'a> {
    pts: &'a [Vec3],
    order: Vec<usize>,
    dims: Vec<u8>,
}

impl<'a> KdTree<'a> {
    /// A tree over the points of `pts` whose indices are in `use_idx` (finite points only).
    fn new(pts: &'a [Vec3], use_idx: Vec<usize>) -> Self {
        let n = use_idx.len();
        let mut t = KdTree { pts, order: use_idx, dims: vec![0; n] };
        Self::build(pts, &mut t.order, &mut t.dims);
        t
    }

    fn build(pts: &[Vec3], order: &mut [usize], dims: &mut [u8]) {
        if order.len() <= 1 {
            return;
        }
        // Split along the widest extent, which keeps cells compact for slab-shaped samples.
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for &i in order.iter() {
            for k in 0..3 {
                lo[k] = lo[k].min(pts[i][k]);
                hi[k] = hi[k].max(pts[i][k]);
            }
        }
        let dim = (0..3).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap_or(0);
        let mid = order.len() / 2;
        order.select_nth_unstable_by(mid, |&a, &b| pts[a][dim].total_cmp(&pts[b][dim]));
        dims[mid] = dim as u8;
        let (ol, or) = order.split_at_mut(mid);
        let (dl, dr) = dims.split_at_mut(mid);
        Self::build(pts, ol, dl);
        Self::build(pts, &mut or[1..], &mut dr[1..]);
    }

    /// The nearest point to `q`: (index into `pts`, squared distance).
    fn nearest(&self, q: &Vec3) -> Option<(usize, f64)> {
        self.nearest_excluding(q, usize::MAX)
    }

    /// The nearest point to `q` other than the point `skip`.
    fn nearest_excluding(&self, q: &Vec3, skip: usize) -> Option<(usize, f64)> {
        let mut best = (usize::MAX, f64::INFINITY);
        self.nearest_in(q, skip, 0, self.order.len(), &mut best);
        (best.0 != usize::MAX).then_some(best)
    }

    fn nearest_in(&self, q: &Vec3, skip: usize, lo: usize, hi: usize, best: &mut (usize, f64)) {
        if lo >= hi {
            return;
        }
        let mid = (lo + hi) / 2;
        let i = self.order[mid];
        let d2 = (self.pts[i] - q).norm_squared();
        if d2 < best.1 && i != skip {
            *best = (i, d2);
        }
        let dim = self.dims[mid] as usize;
        let diff = q[dim] - self.pts[i][dim];
        let (first, second) = if diff <= 0.0 { ((lo, mid), (mid + 1, hi)) } else { ((mid + 1, hi), (lo, mid)) };
        self.nearest_in(q, skip, first.0, first.1, best);
        if diff * diff < best.1 {
            self.nearest_in(q, skip, second.0, second.1, best);
        }
    }

    /// All points within distance `r` of `q` (inclusive), appended as (index, distance).
    fn within(&self, q: &Vec3, r: f64, out: &mut Vec<(usize, f64)>) {
        self.within_in(q, r, r * r, 0, self.order.len(), out);
    }

    fn within_in(&self, q: &Vec3, r: f64, r2: f64, lo: usize, hi: usize, out: &mut Vec<(usize, f64)>) {
        if lo >= hi {
            return;
        }
        let mid = (lo + hi) / 2;
        let i = self.order[mid];
        let d2 = (self.pts[i] - q).norm_squared();
        if d2 <= r2 {
            out.push((i, d2.sqrt()));
        }
        let dim = self.dims[mid] as usize;
        let diff = q[dim] - self.pts[i][dim];
        if diff <= r {
            self.within_in(q, r, r2, lo, mid, out);
        }
        if diff >= -r {
            self.within_in(q, r, r2, mid + 1, hi, out);
        }
    }
}

fn finite_indices(pts: &[Vec3]) -> Vec<usize> {
    (0..pts.len()).filter(|&i| pts[i].iter().all(|v| v.is_finite())).collect()
}

// ---------------------------------------------------------------------------------------------
// Matching
// ---------------------------------------------------------------------------------------------

/// A grain to be matched: its id in its own file, its centre of mass (m) in its own frame, and
/// optionally its equivalent-sphere radius (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MatchPoint {
    /// The grain's id (CT label or diffraction grain id); carried, not used for matching.
    pub id: i64,
    /// Centre of mass, m, in the grain's own frame (CT or diffraction sample frame).
    #[serde(serialize_with = "ser_vec3")]
    pub position: Vec3,
    /// Equivalent-sphere radius, m, if known.
    pub size: Option<f64>,
}

fn ser_vec3<S: serde::Serializer>(v: &Vec3, s: S) -> Result<S::Ok, S::Error> {
    [v.x, v.y, v.z].serialize(s)
}

/// How [`match_grains`] pairs grains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatchParams {
    /// Largest centre distance of a pair after the transform, m. Set it from the position noise
    /// σ of the two methods (≈ 4–5 σ√2 catches all true pairs) and below half the grain spacing
    /// (so that a grain whose partner is missing does not take a neighbour's).
    pub tolerance: f64,
    /// Reject candidate pairs whose sizes differ by more than `size_tolerance` (when both known).
    pub use_size: bool,
    /// Largest relative size difference `|s_ct − s_dif| / max(s_ct, s_dif)` of a pair.
    pub size_tolerance: f64,
    /// A grain is ambiguous when its second-nearest candidate of the other kind is within
    /// `ambiguity_ratio` × the distance of the nearest (`d₂ ≤ ratio · d₁`, ratio ≥ 1).
    pub ambiguity_ratio: f64,
    /// Leave the grains of an ambiguous match unpaired (reported in `ambiguous` and unmatched).
    /// On by default: an unpaired CT grain only loses its stress rows, while a wrong pair imposes
    /// another grain's stress.
    pub drop_ambiguous: bool,
    /// Components of the candidate graph larger than this many grains are assigned greedily
    /// (nearest pair first) instead of optimally (O(n³)); counted in `greedy_components`.
    pub max_component: usize,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams {
            tolerance: 50e-6,
            use_size: false,
            size_tolerance: 0.3,
            ambiguity_ratio: 1.5,
            drop_ambiguous: true,
            max_component: 200,
        }
    }
}

/// Which side an ambiguity is seen from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// A diffraction grain with two close CT candidates.
    Diffraction,
    /// A CT grain with two close diffraction candidates (e.g. a grain split in two by indexing).
    Ct,
}

/// An ambiguous match: a grain whose two nearest candidates of the other kind (within the
/// tolerance) are at distances `d₁ ≤ d₂ ≤ ambiguity_ratio · d₁`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Ambiguity {
    /// The side of `index`.
    pub side: Side,
    /// Index of the grain (into the diffraction slice for [`Side::Diffraction`], CT otherwise).
    pub index: usize,
    /// The two nearest candidates of the other kind: (index, distance m), nearest first.
    pub candidates: [(usize, f64); 2],
}

/// The result of [`match_grains`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MatchReport {
    /// `(ct_index, dif_index, distance m)`, sorted by CT index; each index appears at most once.
    pub pairs: Vec<(usize, usize, f64)>,
    /// CT grains without a diffraction partner (they keep their equilibrium rows only).
    pub unmatched_ct: Vec<usize>,
    /// Diffraction grains without a CT partner (their stress is not used).
    pub unmatched_dif: Vec<usize>,
    /// Ambiguous matches (dropped from `pairs` when `drop_ambiguous`), sorted by side and index.
    pub ambiguous: Vec<Ambiguity>,
    /// RMS distance of the pairs, m (`None` without pairs).
    pub rms_distance: Option<f64>,
    /// Candidate pairs within the tolerance rejected by the size test.
    pub size_rejected: usize,
    /// Connected groups of candidates too large for the optimal assignment, assigned greedily.
    pub greedy_components: usize,
}

impl MatchReport {
    /// For each CT index, the matched diffraction index (`None` if unmatched).
    pub fn dif_of_ct(&self, n_ct: usize) -> Vec<Option<usize>> {
        let mut out = vec![None; n_ct];
        for &(c, d, _) in &self.pairs {
            if c < n_ct {
                out[c] = Some(d);
            }
        }
        out
    }
}

/// Pairs CT grains with diffraction grains one-to-one.
///
/// Each diffraction centre is mapped into the CT frame, `y = R x_dif + t`; the candidates of a
/// diffraction grain are the CT grains within `tolerance` (k-d tree, O(N log N)) that pass the size
/// test. The pairs are an *optimal assignment* of this sparse candidate graph: among all
/// one-to-one choices they minimise
///
/// `Σ_pairs d² / τ² + ½ · (number of grains of either kind left unmatched)`,
///
/// i.e. the negative log-likelihood of Gaussian position errors with a flat outlier cost at the
/// tolerance τ (pairing at `d ≤ τ` always beats leaving both unmatched). It is solved exactly
/// (Hungarian algorithm) on each connected component of the candidate graph, which at a sane
/// tolerance has a handful of grains. Mutual nearest neighbours was rejected: in a chain
/// `A–a–B–b` where `a` is nearest to both `A` and `B`, it pairs `(a, B)` and loses `A`, `b`;
/// the assignment pairs `(a, A), (b, B)`, and it never pairs two grains at the cost of leaving
/// two better ones unmatched.
///
/// Ambiguity (reported, and the pair dropped when `drop_ambiguous`): a diffraction grain whose
/// two nearest CT candidates have `d₂ ≤ ambiguity_ratio · d₁`, and likewise a CT grain with two
/// diffraction candidates. Grains with non-finite positions are never matched. A tolerance that
/// is not positive and finite gives no pairs.
pub fn match_grains(
    ct: &[MatchPoint],
    dif: &[MatchPoint],
    transform: &RigidTransform,
    params: &MatchParams,
) -> MatchReport {
    let tol = params.tolerance;
    let ct_pos: Vec<Vec3> = ct.iter().map(|p| p.position).collect();
    let mapped: Vec<Vec3> = dif.iter().map(|p| transform.apply(&p.position)).collect();
    let valid_tol = tol.is_finite() && tol > 0.0;

    // Candidates per diffraction grain, sorted by distance.
    let tree = KdTree::new(&ct_pos, if valid_tol { finite_indices(&ct_pos) } else { Vec::new() });
    let size_ok = |c: usize, d: usize| -> bool {
        if !params.use_size {
            return true;
        }
        match (ct[c].size, dif[d].size) {
            (Some(a), Some(b)) if a.is_finite() && b.is_finite() && a.max(b) > 0.0 => {
                (a - b).abs() / a.max(b) <= params.size_tolerance
            }
            _ => true,
        }
    };
    let per_dif: Vec<(Vec<(usize, f64)>, usize)> = mapped
        .par_iter()
        .enumerate()
        .map(|(j, y)| {
            let mut out = Vec::new();
            if valid_tol && y.iter().all(|v| v.is_finite()) {
                tree.within(y, tol, &mut out);
            }
            let before = out.len();
            out.retain(|&(c, _)| size_ok(c, j));
            out.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            let rejected = before - out.len();
            (out, rejected)
        })
        .collect();
    let size_rejected = per_dif.iter().map(|x| x.1).sum();
    let cand: Vec<Vec<(usize, f64)>> = per_dif.into_iter().map(|x| x.0).collect();

    // The same candidate edges seen from the CT side.
    let mut per_ct: Vec<Vec<(usize, f64)>> = vec![Vec::new(); ct.len()];
    for (j, list) in cand.iter().enumerate() {
        for &(c, d) in list {
            per_ct[c].push((j, d));
        }
    }
    for list in per_ct.iter_mut() {
        list.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    }

    // Ambiguities.
    let ratio = params.ambiguity_ratio;
    let ambiguous_of = |side: Side, index: usize, list: &[(usize, f64)]| -> Option<Ambiguity> {
        (list.len() >= 2 && list[1].1 <= ratio * list[0].1).then(|| Ambiguity {
            side,
            index,
            candidates: [list[0], list[1]],
        })
    };
    let mut ambiguous: Vec<Ambiguity> = Vec::new();
    for (j, list) in cand.iter().enumerate() {
        ambiguous.extend(ambiguous_of(Side::Diffraction, j, list));
    }
    for (c, list) in per_ct.iter().enumerate() {
        ambiguous.extend(ambiguous_of(Side::Ct, c, list));
    }

    // Connected components of the candidate graph (union–find over CT 0..nc, dif nc..nc+nd).
    let nc = ct.len();
    let mut uf = UnionFind::new(nc + dif.len());
    for (j, list) in cand.iter().enumerate() {
        for &(c, _) in list {
            uf.union(c, nc + j);
        }
    }
    let mut comp_of: std::collections::HashMap<usize, usize> = std::collections::HashMap::new();
    let mut comps: Vec<(Vec<usize>, Vec<usize>)> = Vec::new(); // (ct members, dif members)
    for (j, list) in cand.iter().enumerate() {
        if list.is_empty() {
            continue;
        }
        let root = uf.find(nc + j);
        let k = *comp_of.entry(root).or_insert_with(|| {
            comps.push((Vec::new(), Vec::new()));
            comps.len() - 1
        });
        comps[k].1.push(j);
    }
    for (c, list) in per_ct.iter().enumerate() {
        if list.is_empty() {
            continue;
        }
        let k = comp_of[&uf.find(c)];
        comps[k].0.push(c);
    }

    let solved: Vec<(Vec<Pair>, bool)> = comps
        .par_iter()
        .map(|(cs, ds)| {
            if cs.len() == 1 && ds.len() == 1 {
                let d = cand[ds[0]][0].1;
                return (vec![(cs[0], ds[0], d)], false);
            }
            if cs.len() + ds.len() > params.max_component {
                return (assign_greedy(ds, &cand), true);
            }
            (assign_optimal(cs, ds, &cand, tol), false)
        })
        .collect();
    let greedy_components = solved.iter().filter(|s| s.1).count();
    let mut pairs: Vec<(usize, usize, f64)> = solved.into_iter().flat_map(|s| s.0).collect();

    if params.drop_ambiguous && !ambiguous.is_empty() {
        let mut bad_ct = vec![false; nc];
        let mut bad_dif = vec![false; dif.len()];
        for a in &ambiguous {
            match a.side {
                Side::Ct => bad_ct[a.index] = true,
                Side::Diffraction => bad_dif[a.index] = true,
            }
        }
        pairs.retain(|&(c, d, _)| !bad_ct[c] && !bad_dif[d]);
    }
    pairs.sort_by_key(|p| p.0);

    let mut ct_used = vec![false; nc];
    let mut dif_used = vec![false; dif.len()];
    for &(c, d, _) in &pairs {
        ct_used[c] = true;
        dif_used[d] = true;
    }
    let rms_distance =
        (!pairs.is_empty()).then(|| (pairs.iter().map(|p| p.2 * p.2).sum::<f64>() / pairs.len() as f64).sqrt());
    MatchReport {
        unmatched_ct: (0..nc).filter(|&c| !ct_used[c]).collect(),
        unmatched_dif: (0..dif.len()).filter(|&d| !dif_used[d]).collect(),
        pairs,
        ambiguous,
        rms_distance,
        size_rejected,
        greedy_components,
    }
}

/// `(ct_index, dif_index, distance)`.
type Pair = (usize, usize, f64);

struct UnionFind {
    parent: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind { parent: (0..n).collect() }
    }
    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] != x {
            self.parent[x] = self.parent[self.parent[x]];
            x = self.parent[x];
        }
        x
    }
    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.parent[ra.max(rb)] = ra.min(rb);
        }
    }
}

/// Greedy one-to-one assignment, nearest candidate pair first.
fn assign_greedy(ds: &[usize], cand: &[Vec<(usize, f64)>]) -> Vec<(usize, usize, f64)> {
    let mut edges: Vec<(usize, usize, f64)> =
        ds.iter().flat_map(|&j| cand[j].iter().map(move |&(c, d)| (c, j, d))).collect();
    edges.sort_by(|a, b| a.2.total_cmp(&b.2).then(a.0.cmp(&b.0)).then(a.1.cmp(&b.1)));
    let mut used_c = std::collections::HashSet::new();
    let mut used_d = std::collections::HashSet::new();
    let mut out = Vec::new();
    for (c, j, d) in edges {
        if !used_c.contains(&c) && !used_d.contains(&j) {
            used_c.insert(c);
            used_d.insert(j);
            out.push((c, j, d));
        }
    }
    out
}

/// Optimal assignment of one component: a square (n_c + n_d) problem where CT row `i` may take
/// diffraction column `j` at `d²/τ²` or its own "unmatched" column at ½, and each diffraction
/// column's "unmatched" row costs ½; dummy–dummy entries cost 0.
fn assign_optimal(cs: &[usize], ds: &[usize], cand: &[Vec<(usize, f64)>], tol: f64) -> Vec<(usize, usize, f64)> {
    let (m, k) = (cs.len(), ds.len());
    let n = m + k;
    // Any feasible solution costs ≤ n/2, so `big` entries are never chosen.
    let big = n as f64 + 10.0;
    let mut a = vec![big; n * n];
    let row_of: std::collections::HashMap<usize, usize> = cs.iter().enumerate().map(|(i, &c)| (c, i)).collect();
    let mut dist = std::collections::HashMap::new();
    for (jj, &j) in ds.iter().enumerate() {
        for &(c, d) in &cand[j] {
            let i = row_of[&c];
            a[i * n + jj] = (d / tol).powi(2);
            dist.insert((i, jj), d);
        }
        a[(m + jj) * n + jj] = 0.5;
    }
    for i in 0..m {
        a[i * n + k + i] = 0.5;
        for jj in 0..k {
            a[(m + jj) * n + k + i] = 0.0;
        }
    }
    let col_row = hungarian(&a, n);
    let mut out = Vec::new();
    for (jj, &i) in col_row.iter().enumerate().take(k) {
        if i < m {
            if let Some(&d) = dist.get(&(i, jj)) {
                out.push((cs[i], ds[jj], d));
            }
        }
    }
    out
}

/// Minimum-cost perfect assignment of a dense n×n cost matrix (row-major), O(n³), by the
/// shortest-augmenting-path Hungarian method with potentials `u`, `v` (reduced costs
/// `a_ij − u_i − v_j ≥ 0`, zero on the assignment). Returns the row assigned to each column.
fn hungarian(a: &[f64], n: usize) -> Vec<usize> {
    let inf = f64::INFINITY;
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; n + 1];
    let mut p = vec![0usize; n + 1]; // p[j]: row (1-based) assigned to column j; 0 = none
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![inf; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = inf;
            let mut j1 = 0usize;
            for j in 1..=n {
                if !used[j] {
                    let cur = a[(i0 - 1) * n + (j - 1)] - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    (1..=n).map(|j| p[j] - 1).collect()
}

// ---------------------------------------------------------------------------------------------
// Kabsch
// ---------------------------------------------------------------------------------------------

/// Relative size of the second principal extent below which a point set counts as collinear.
const COLLINEAR_RATIO: f64 = 1e-10;

/// The least-squares rigid transform taking `from[i]` to `to[i]` (Kabsch):
///
/// minimise `Σ |R x_i + t − y_i|²`: with centroids `x̄`, `ȳ` and `H = Σ (x_i − x̄)(y_i − ȳ)ᵀ = U S Vᵀ`,
/// `R = V diag(1, 1, det(V Uᵀ)) Uᵀ` and `t = ȳ − R x̄`.
///
/// Needs ≥ 3 pairs not all on one line (a planar set is fine); exact on noise-free data.
pub fn kabsch(from: &[Vec3], to: &[Vec3]) -> Result<RigidTransform, MatchError> {
    if from.len() != to.len() {
        return Err(MatchError::InvalidSpec(format!(
            "kabsch needs paired points: {} against {}",
            from.len(),
            to.len()
        )));
    }
    if from.len() < 3 {
        return Err(MatchError::TooFewPoints { what: "point pairs", needed: 3, found: from.len() });
    }
    if from.iter().chain(to).any(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(MatchError::NonFinite("a point position".into()));
    }
    let n = from.len() as f64;
    let cx = from.iter().sum::<Vec3>() / n;
    let cy = to.iter().sum::<Vec3>() / n;
    let mut h = Mat3::zeros();
    for (x, y) in from.iter().zip(to) {
        h += (x - cx) * (y - cy).transpose();
    }
    check_not_collinear(from, &cx, "the diffraction points")?;
    check_not_collinear(to, &cy, "the CT points")?;
    let svd = h.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => return Err(MatchError::Degenerate("the SVD of the cross-covariance failed".into())),
    };
    let v = vt.transpose();
    let mut d = Mat3::identity();
    d[(2, 2)] = (v * u.transpose()).determinant().signum();
    let r = v * d * u.transpose();
    Ok(RigidTransform { rotation: r, translation: cy - r * cx })
}

/// Error unless the scatter of `pts` about `c` has a second principal value above
/// [`COLLINEAR_RATIO`] × the first (all coincident or on a line determine no rotation).
fn check_not_collinear(pts: &[Vec3], c: &Vec3, what: &str) -> Result<(), MatchError> {
    let mut s = Mat3::zeros();
    for p in pts {
        s += (p - c) * (p - c).transpose();
    }
    let mut ev: Vec<f64> = SymmetricEigen::new(s).eigenvalues.iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    if ev[0] <= 0.0 {
        return Err(MatchError::Degenerate(format!("{what} all coincide")));
    }
    if ev[1] <= COLLINEAR_RATIO * ev[0] {
        return Err(MatchError::Degenerate(format!(
            "{what} are collinear (principal extents {:.3e} m and {:.3e} m): the rotation about \
             their line is undetermined",
            ev[0].sqrt(),
            ev[1].max(0.0).sqrt()
        )));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// ICP
// ---------------------------------------------------------------------------------------------

/// Median of χ²₃ (the squared distance of a 3-D Gaussian error over its per-axis variance).
const CHI2_3_MEDIAN: f64 = 2.365_973_884_375_89;

/// Settings of [`fit_transform`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitParams {
    /// Iteration limit of ICP.
    pub max_iterations: usize,
    /// Inlier threshold in robust standard deviations: a pair is an inlier when
    /// `d ≤ outlier_k · σ̂`, `σ̂² = median(d²) / median(χ²₃)` (per-axis noise).
    pub outlier_k: f64,
    /// Pairs farther apart than this (m) are never inliers (∞ by default).
    pub max_distance: f64,
    /// Fewest inlier pairs accepted.
    pub min_inliers: usize,
    /// Converged when an iteration changes the rotation by less than this (radians) and the
    /// translation at the diffraction centroid by less than this × the cloud's RMS radius.
    pub convergence: f64,
    /// [`fit_transform_global`]: diffraction points used to rank the initial guesses (the
    /// ranking uses an evenly strided subset of this many; the final fit uses all).
    pub coarse_points: usize,
    /// [`fit_transform_global`]: diffraction points used in the first screening of all the
    /// initial guesses (3 ICP iterations each).
    pub screen_points: usize,
}

impl Default for FitParams {
    fn default() -> Self {
        FitParams {
            max_iterations: 200,
            outlier_k: 3.5,
            max_distance: f64::INFINITY,
            min_inliers: 6,
            convergence: 1e-10,
            coarse_points: 2000,
            screen_points: 500,
        }
    }
}

/// The result of a transform fit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitReport {
    /// The fitted transform, diffraction frame → CT frame.
    pub transform: RigidTransform,
    /// RMS distance of the inlier pairs after the fit, m.
    pub residual_rms: f64,
    /// Per-axis position noise estimated from the inliers, `σ̂ = √(Σ d² / (3 n − 6))`, m.
    pub sigma: f64,
    /// Standard error of the fitted rotation, degrees: `√tr(σ̂² J⁻¹)` with
    /// `J = Σ (|x_i|² I − x_i x_iᵀ)` over the centred inlier positions (linearised least squares).
    pub rotation_std_deg: f64,
    /// Standard error of the fitted translation at the diffraction inlier centroid, m:
    /// `σ̂ √(3 / n)`.
    pub translation_std: f64,
    /// The centroid of the diffraction inliers in the diffraction frame (where
    /// `translation_std` applies), m.
    #[serde(serialize_with = "ser_vec3")]
    pub centroid: Vec3,
    /// ICP iterations done.
    pub iterations: usize,
    /// Inlier pairs at the end.
    pub inliers: usize,
    /// Diffraction grains used (finite positions).
    pub points: usize,
}

struct IcpOutcome {
    report: FitReport,
    converged: bool,
    last_step_deg: f64,
    last_step_m: f64,
}

/// Estimates the frame transform from the grain positions by iterative closest point.
///
/// Each iteration maps the diffraction centres with the current estimate, pairs each with its
/// nearest CT centre (k-d tree), keeps the inliers `d ≤ outlier_k · σ̂` with the robust noise
/// estimate `σ̂² = median(d²) / median(χ²₃)` (so that grains missing from either set, ≈ half of
/// all pairs at most, do not pull the fit), and refits `R`, `t` to the inliers by [`kabsch`] from
/// the original positions. It stops when the step is below `convergence`, or when the inlier
/// correspondences repeat those of an earlier iteration (a fixed point, or a cycle of an inlier
/// at the threshold flipping in and out, which moves the estimate by a fraction of its standard
/// error).
///
/// ICP converges to the nearest local optimum: `initial` must be within a fraction of a grain
/// spacing at the edge of the sample (a rotation error of roughly `spacing / sample size`
/// radians, a few degrees for a few thousand grains) — use [`fit_transform_global`] otherwise.
///
/// Errors: fewer than 3 usable points of either kind or fewer than `min_inliers` inliers
/// ([`MatchError::TooFewPoints`]), collinear sets ([`MatchError::Degenerate`]), no convergence
/// in `max_iterations` ([`MatchError::NotConverged`], with the last estimate).
pub fn fit_transform(
    ct: &[MatchPoint],
    dif: &[MatchPoint],
    initial: &RigidTransform,
    params: &FitParams,
) -> Result<FitReport, MatchError> {
    let ct_pos: Vec<Vec3> = ct.iter().map(|p| p.position).collect();
    let ct_idx = finite_indices(&ct_pos);
    let dif_pos: Vec<Vec3> = dif.iter().map(|p| p.position).filter(|p| p.iter().all(|v| v.is_finite())).collect();
    check_counts(ct_idx.len(), dif_pos.len(), params)?;
    let tree = KdTree::new(&ct_pos, ct_idx);
    let out = icp(&tree, &dif_pos, initial, params, params.max_iterations)?;
    if !out.converged {
        return Err(MatchError::NotConverged {
            iterations: out.report.iterations,
            rms: out.report.residual_rms,
            last_step_deg: out.last_step_deg,
            last_step_m: out.last_step_m,
            transform: Box::new(out.report.transform),
        });
    }
    Ok(out.report)
}

fn check_counts(n_ct: usize, n_dif: usize, params: &FitParams) -> Result<(), MatchError> {
    let needed = params.min_inliers.max(3);
    if n_ct < needed {
        return Err(MatchError::TooFewPoints { what: "CT grains with finite positions", needed, found: n_ct });
    }
    if n_dif < needed {
        return Err(MatchError::TooFewPoints {
            what: "diffraction grains with finite positions",
            needed,
            found: n_dif,
        });
    }
    Ok(())
}

fn icp(
    tree: &KdTree,
    dif: &[Vec3],
    initial: &RigidTransform,
    params: &FitParams,
    max_iterations: usize,
) -> Result<IcpOutcome, MatchError> {
    let n = dif.len() as f64;
    let centroid = dif.iter().sum::<Vec3>() / n;
    let scale = (dif.iter().map(|p| (p - centroid).norm_squared()).sum::<f64>() / n).sqrt();
    // A noise floor so that noise-free data (σ̂ = 0) keeps its exact pairs as inliers.
    let floor = 1e-12 * scale.max(f64::MIN_POSITIVE);
    let mut t = *initial;
    let mut iterations = 0;
    let mut converged = false;
    let (mut last_step_deg, mut last_step_m) = (f64::INFINITY, f64::INFINITY);
    let mut from = Vec::with_capacity(dif.len());
    let mut to = Vec::with_capacity(dif.len());
    let mut d2s: Vec<f64>;
    let mut seen: Vec<u64> = Vec::new();
    while iterations < max_iterations {
        iterations += 1;
        let nn: Vec<Option<(usize, f64)>> = dif.par_iter().map(|p| tree.nearest(&t.apply(p))).collect();
        d2s = nn.iter().flatten().map(|x| x.1).collect();
        let thr2 = inlier_threshold2(&mut d2s, params, floor);
        from.clear();
        to.clear();
        let mut hasher = std::collections::hash_map::DefaultHasher::new();
        for (k, (p, m)) in dif.iter().zip(&nn).enumerate() {
            if let Some((c, d2)) = m {
                if *d2 <= thr2 {
                    from.push(*p);
                    to.push(tree.pts[*c]);
                    (k, *c).hash(&mut hasher);
                }
            }
        }
        // The estimate is a function of the inlier correspondences alone: when they repeat an
        // earlier iteration's, ICP is at a fixed point (the previous set) or in a cycle (an
        // inlier at the threshold flipping in and out, which moves the estimate by a fraction of
        // its standard error). Either way further iterations change nothing: stop.
        let key = hasher.finish();
        let repeated = seen.contains(&key);
        seen.push(key);
        if from.len() < params.min_inliers.max(3) {
            return Err(MatchError::TooFewPoints {
                what: "inlier pairs",
                needed: params.min_inliers.max(3),
                found: from.len(),
            });
        }
        let next = kabsch(&from, &to)?;
        last_step_deg = t.angle_to_deg(&next);
        last_step_m = (t.apply(&centroid) - next.apply(&centroid)).norm();
        t = next;
        if repeated || (last_step_deg.to_radians() <= params.convergence && last_step_m <= params.convergence * scale) {
            converged = true;
            break;
        }
    }
    // Final statistics at the fitted transform.
    let nn: Vec<Option<(usize, f64)>> = dif.par_iter().map(|p| tree.nearest(&t.apply(p))).collect();
    d2s = nn.iter().flatten().map(|x| x.1).collect();
    let thr2 = inlier_threshold2(&mut d2s, params, floor);
    let inl: Vec<(Vec3, f64)> =
        dif.iter().zip(&nn).filter_map(|(p, m)| m.filter(|x| x.1 <= thr2).map(|x| (*p, x.1))).collect();
    let k = inl.len();
    let sum_d2: f64 = inl.iter().map(|x| x.1).sum();
    let residual_rms = if k > 0 { (sum_d2 / k as f64).sqrt() } else { f64::NAN };
    let sigma = if k > 2 { (sum_d2 / (3 * k - 6) as f64).sqrt() } else { f64::NAN };
    let c = if k > 0 { inl.iter().map(|x| x.0).sum::<Vec3>() / k as f64 } else { centroid };
    let mut j = Mat3::zeros();
    for (p, _) in &inl {
        let x = t.rotation * (p - c);
        j += Mat3::identity() * x.norm_squared() - x * x.transpose();
    }
    let rotation_std_deg =
        j.try_inverse().map(|ji| (sigma * sigma * ji.trace()).sqrt().to_degrees()).unwrap_or(f64::NAN);
    let translation_std = if k > 0 { sigma * (3.0 / k as f64).sqrt() } else { f64::NAN };
    Ok(IcpOutcome {
        report: FitReport {
            transform: t,
            residual_rms,
            sigma,
            rotation_std_deg,
            translation_std,
            centroid: c,
            iterations,
            inliers: k,
            points: dif.len(),
        },
        converged,
        last_step_deg,
        last_step_m,
    })
}

/// `thr² = max((k σ̂)², floor²)` capped at `max_distance²`, with `σ̂² = median(d²)/median(χ²₃)`.
fn inlier_threshold2(d2s: &mut [f64], params: &FitParams, floor: f64) -> f64 {
    if d2s.is_empty() {
        return 0.0;
    }
    let mid = d2s.len() / 2;
    let (_, med, _) = d2s.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let sigma2 = *med / CHI2_3_MEDIAN;
    (params.outlier_k * params.outlier_k * sigma2).max(floor * floor).min(params.max_distance * params.max_distance)
}

// ---------------------------------------------------------------------------------------------
// Global search
// ---------------------------------------------------------------------------------------------

/// The 24 proper rotations that permute the axes with signs (the rotation group of the cube):
/// every way two beamline frames with axes along each other's can differ.
pub fn axis_aligned_rotations() -> Vec<Mat3> {
    let perms = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let mut out = Vec::with_capacity(24);
    for p in perms {
        for s in 0..8 {
            let mut m = Mat3::zeros();
            for (row, &col) in p.iter().enumerate() {
                m[(row, col)] = if s >> row & 1 == 1 { -1.0 } else { 1.0 };
            }
            if m.determinant() > 0.0 {
                out.push(m);
            }
        }
    }
    out
}

/// Initial guesses for a transform with no prior: centroid alignment (`t = c_ct − R c_dif`)
/// combined with each of the 24 axis-aligned rotations ([`axis_aligned_rotations`]) and with the
/// 4 proper rotations taking the principal axes of the diffraction cloud onto those of the CT
/// cloud (`R₀ = E_ct diag(±1, ±1, ±1) E_difᵀ`, det +1), in that order. [`fit_transform_global`]
/// adds spins of the `R₀` about the most distinct principal axis.
pub fn initial_guesses(ct: &[MatchPoint], dif: &[MatchPoint]) -> Result<Vec<RigidTransform>, MatchError> {
    let c_pts: Vec<Vec3> = ct.iter().map(|p| p.position).filter(|p| p.iter().all(|v| v.is_finite())).collect();
    let d_pts: Vec<Vec3> = dif.iter().map(|p| p.position).filter(|p| p.iter().all(|v| v.is_finite())).collect();
    if c_pts.len() < 3 {
        return Err(MatchError::TooFewPoints {
            what: "CT grains with finite positions",
            needed: 3,
            found: c_pts.len(),
        });
    }
    if d_pts.len() < 3 {
        return Err(MatchError::TooFewPoints {
            what: "diffraction grains with finite positions",
            needed: 3,
            found: d_pts.len(),
        });
    }
    let (cc, ec) = principal_axes(&c_pts);
    let (cd, ed) = principal_axes(&d_pts);
    check_not_collinear(&c_pts, &cc, "the CT points")?;
    check_not_collinear(&d_pts, &cd, "the diffraction points")?;
    let mut rots = axis_aligned_rotations();
    for s in 0..8 {
        let mut d = Mat3::identity();
        for k in 0..3 {
            if s >> k & 1 == 1 {
                d[(k, k)] = -1.0;
            }
        }
        let r = ec * d * ed.transpose();
        if r.determinant() > 0.0 {
            rots.push(nearest_rotation(&r));
        }
    }
    Ok(rots.into_iter().map(|r| RigidTransform { rotation: r, translation: cc - r * cd }).collect())
}

fn principal_axes(pts: &[Vec3]) -> (Vec3, Mat3) {
    let (c, _, vecs) = principal_axes_values(pts);
    (c, vecs)
}

/// Centroid, principal variances (ascending) and principal directions (columns) of `pts`.
fn principal_axes_values(pts: &[Vec3]) -> (Vec3, [f64; 3], Mat3) {
    let n = pts.len() as f64;
    let c = pts.iter().sum::<Vec3>() / n;
    let mut s = Mat3::zeros();
    for p in pts {
        s += (p - c) * (p - c).transpose();
    }
    let (vals, vecs) = crate::tensor::principal(&(s / n));
    (c, vals, vecs)
}

/// Estimates the transform with no initial guess, in three rounds:
///
/// 1. each [`initial_guesses`] candidate is refined by 3 ICP iterations on an evenly strided
///    subset of `screen_points` diffraction grains and scored by the grains landing within a
///    quarter grain spacing (median CT nearest-neighbour distance) of a CT grain; the best 8 go on;
/// 2. the principal-axis candidates are spun about the most distinct principal axis in steps of
///    `spacing / (4 r_max)` radians (`r_max` the sample radius), so that one spin is within the ICP
///    basin, and scored the same way without ICP; the best 16 go on;
/// 3. 40 ICP iterations from each finalist on `coarse_points` grains, ranked by the median
///    nearest-CT distance of the mapped grains; a full [`fit_transform`] from the best.
///
/// What it can find (measured on jittered-lattice packings of 10³–10⁴ grains, position noise
/// 5 µm, 10 % missing of each kind): any rotation within ≈ 12° of a 90° multiple about the axes
/// whatever the sample's shape; any rotation of a sample whose three principal extents differ
/// (a box); any rotation of a slab or cylinder, whose in-plane (transverse) extents are equal,
/// about its normal (axis). What it cannot: an arbitrary rotation of a near-isotropic sample
/// (a cube or sphere of grains, whose principal axes mean nothing) more than ≈ 12° from an
/// axis-aligned one; and any case where the two data sets cover different parts of the sample
/// (the centroids and principal axes then differ): give an initial transform to
/// [`fit_transform`] instead.
pub fn fit_transform_global(
    ct: &[MatchPoint],
    dif: &[MatchPoint],
    params: &FitParams,
) -> Result<FitReport, MatchError> {
    let guesses = initial_guesses(ct, dif)?;
    let ct_pos: Vec<Vec3> = ct.iter().map(|p| p.position).collect();
    let ct_idx = finite_indices(&ct_pos);
    let dif_pos: Vec<Vec3> = dif.iter().map(|p| p.position).filter(|p| p.iter().all(|v| v.is_finite())).collect();
    check_counts(ct_idx.len(), dif_pos.len(), params)?;
    let ct_idx_len = ct_idx.len();
    let tree = KdTree::new(&ct_pos, ct_idx);
    let stride = dif_pos.len().div_ceil(params.coarse_points.max(params.min_inliers.max(3)));
    let sub: Vec<Vec3> = dif_pos.iter().step_by(stride.max(1)).copied().collect();
    let stride = dif_pos.len().div_ceil(params.screen_points.max(params.min_inliers.max(3)));
    let screen: Vec<Vec3> = dif_pos.iter().step_by(stride.max(1)).copied().collect();
    // Grain spacing (median CT nearest-neighbour distance) and sample radius set the scales:
    // ICP only converges from where most grains are within about half a spacing of their
    // partners, i.e. from a rotation error below ≈ spacing / (2 × radius).
    let cstride = ct_idx_len.div_ceil(2000).max(1);
    let mut nn: Vec<f64> = tree
        .order
        .iter()
        .step_by(cstride)
        .filter_map(|&i| tree.nearest_excluding(&ct_pos[i], i).map(|x| x.1.sqrt()))
        .collect();
    nn.sort_by(|a, b| a.total_cmp(b));
    let spacing = nn.get(nn.len() / 2).copied().unwrap_or(0.0);
    let radius = spacing / 4.0;
    let hits = |sub: &[Vec3], t: &RigidTransform| -> usize {
        sub.iter().filter(|p| tree.nearest(&t.apply(p)).is_some_and(|x| x.1.sqrt() <= radius)).count()
    };
    let median_nn = |sub: &[Vec3], t: &RigidTransform| -> f64 {
        let mut d2: Vec<f64> = sub.iter().filter_map(|p| tree.nearest(&t.apply(p)).map(|x| x.1)).collect();
        if d2.is_empty() {
            return f64::INFINITY;
        }
        let mid = d2.len() / 2;
        let (_, med, _) = d2.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        med.sqrt()
    };
    let by_hits_desc = |v: &mut Vec<(usize, RigidTransform)>| v.sort_by_key(|x| std::cmp::Reverse(x.0));

    // A: the base candidates, 3 ICP iterations each on the screening subset, ranked by the grains
    // landing within a quarter spacing; the best 8 go on.
    let mut a: Vec<(usize, RigidTransform)> = guesses
        .par_iter()
        .filter_map(|g| icp(&tree, &screen, g, params, params.max_iterations.min(3)).ok())
        .map(|out| (hits(&screen, &out.report.transform), out.report.transform))
        .collect();
    by_hits_desc(&mut a);
    let mut finalists: Vec<RigidTransform> = a.iter().take(8).map(|x| x.1).collect();

    // B: spins of the principal-axis candidates about the most distinct principal axis (the
    // one a cylinder or slab has; the other two are then nearly equal and fix nothing), in steps
    // within the ICP basin, ranked without ICP; the best 16 go on.
    let (cd, _, _) = principal_axes_values(&dif_pos);
    let (cc, vals, ec) =
        principal_axes_values(&ct_pos.iter().copied().filter(|p| p.iter().all(|v| v.is_finite())).collect::<Vec<_>>());
    let unique = if vals[1] - vals[0] < vals[2] - vals[1] { 2 } else { 0 };
    let axis: Vec3 = ec.column(unique).into_owned();
    let r_max = dif_pos.iter().map(|p| (p - cd).norm()).fold(0.0, f64::max);
    let step = if r_max > 0.0 { (spacing / (4.0 * r_max)).clamp(1e-3, 0.25) } else { 0.25 };
    let steps = (std::f64::consts::TAU / step).ceil() as usize;
    let spins: Vec<RigidTransform> = guesses[24..]
        .iter()
        .flat_map(|g| {
            (1..steps).map(move |m| {
                let spin = Rotation3::new(axis * (m as f64 * std::f64::consts::TAU / steps as f64)).into_inner();
                let r = spin * g.rotation;
                RigidTransform { rotation: r, translation: cc - r * cd }
            })
        })
        .collect();
    let mut b: Vec<(usize, RigidTransform)> = spins.par_iter().map(|t| (hits(&screen, t), *t)).collect();
    by_hits_desc(&mut b);
    finalists.extend(b.iter().take(16).map(|x| x.1));

    // C: 40 ICP iterations from each finalist on the larger subset, ranked by the median
    // distance of a mapped grain to its nearest CT grain: ≈ 1.5 σ for the right alignment
    // (whatever the share of missing grains below one half), a fraction of the spacing for a
    // wrong one, even one that maps a near-regular packing onto itself with every grain an
    // "inlier" (which counting grains within a fixed radius does not always tell apart).
    let mut c: Vec<(f64, RigidTransform)> = finalists
        .par_iter()
        .filter_map(|g| icp(&tree, &sub, g, params, params.max_iterations.min(40)).ok())
        .map(|out| (median_nn(&sub, &out.report.transform), out.report.transform))
        .collect();
    c.sort_by(|a, b| a.0.total_cmp(&b.0));
    let best = c.first().ok_or(MatchError::TooFewPoints {
        what: "inlier pairs",
        needed: params.min_inliers.max(3),
        found: 0,
    })?;
    fit_transform(ct, dif, &best.1, params)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn pts(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec3> {
        (0..n).map(|_| Vec3::new(rng.random(), rng.random(), rng.random())).collect()
    }

    #[test]
    fn kdtree_nearest_and_within_agree_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let p = pts(&mut rng, 500);
        let tree = KdTree::new(&p, (0..p.len()).collect());
        for q in pts(&mut rng, 200) {
            let (i, d2) = tree.nearest(&q).unwrap();
            let (i2, d22) = tree.nearest_excluding(&q, i).unwrap();
            let bf2 = (0..p.len()).filter(|&j| j != i).map(|j| (p[j] - q).norm_squared()).fold(f64::INFINITY, f64::min);
            assert_eq!(d22, bf2);
            assert!(i2 != i);
            let bf = (0..p.len()).map(|j| (p[j] - q).norm_squared()).fold(f64::INFINITY, f64::min);
            assert_eq!(d2, bf);
            assert_eq!((p[i] - q).norm_squared(), bf);
            let mut out = Vec::new();
            tree.within(&q, 0.15, &mut out);
            let mut got: Vec<usize> = out.iter().map(|x| x.0).collect();
            got.sort();
            let want: Vec<usize> = (0..p.len()).filter(|&j| (p[j] - q).norm() <= 0.15).collect();
            assert_eq!(got, want);
            assert!(!want.is_empty() || got.is_empty());
        }
    }

    #[test]
    fn hungarian_is_optimal_against_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for n in 1..=6 {
            for _ in 0..20 {
                let a: Vec<f64> = (0..n * n).map(|_| rng.random::<f64>()).collect();
                let cols = hungarian(&a, n);
                let cost: f64 = cols.iter().enumerate().map(|(j, &i)| a[i * n + j]).sum();
                // Brute force over all permutations.
                let mut perm: Vec<usize> = (0..n).collect();
                let mut best = f64::INFINITY;
                permute(&mut perm, 0, &mut |p| {
                    let c: f64 = p.iter().enumerate().map(|(j, &i)| a[i * n + j]).sum();
                    best = best.min(c);
                });
                assert!((cost - best).abs() < 1e-12, "n={n}: {cost} vs {best}");
                let mut seen = cols.clone();
                seen.sort();
                assert_eq!(seen, (0..n).collect::<Vec<_>>());
            }
        }
    }

    fn permute(p: &mut Vec<usize>, k: usize, f: &mut impl FnMut(&[usize])) {
        if k == p.len() {
            f(p);
            return;
        }
        for i in k..p.len() {
            p.swap(k, i);
            permute(p, k + 1, f);
            p.swap(k, i);
        }
    }

    #[test]
    fn axis_aligned_rotations_are_24_distinct_proper_rotations() {
        let r = axis_aligned_rotations();
        assert_eq!(r.len(), 24);
        for (i, a) in r.iter().enumerate() {
            assert!((a.transpose() * a - Mat3::identity()).amax() == 0.0);
            assert_eq!(a.determinant(), 1.0);
            for b in &r[..i] {
                assert!((a - b).amax() > 0.5);
            }
        }
    }

    #[test]
    fn rotation_angle_is_accurate_at_small_and_large_angles() {
        for deg in [1e-7, 1e-3, 30.0, 90.0, 179.9] {
            let t = RigidTransform::from_axis_angle_deg(Vec3::new(1.0, 2.0, -0.5), deg, Vec3::zeros()).unwrap();
            assert!((t.rotation_angle_deg() - deg).abs() <= 1e-12 * deg.max(1.0), "{deg}");
        }
    }
}
