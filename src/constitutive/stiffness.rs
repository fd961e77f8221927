//! The 6×6 Voigt stiffness of a crystal, built per Laue class from its independent constants.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use nalgebra::{Matrix6, SymmetricEigen, Vector6};
use serde::Deserialize;

use crate::tensor::{sym_from_voigt, voigt_of_sym, Mat3};

/// The Laue class (crystal system) that fixes which stiffness constants are independent.
///
/// The constant sets follow Nye, *Physical Properties of Crystals* (1985), ch. VIII, Table 9, with
/// the x3 axis along the principal (c) axis and, for monoclinic crystals, x2 along the diad (the
/// "b unique" setting).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LaueClass {
    /// m3̄m and m3̄: `c11, c12, c44`.
    Cubic,
    /// 6/mmm and 6/m: `c11, c12, c13, c33, c44`; `c66 = (c11 − c12)/2`.
    Hexagonal,
    /// 3̄m (`c11, c12, c13, c14, c33, c44`) and 3̄ (add `c15`); `c24 = −c14`, `c56 = c14`,
    /// `c25 = −c15`, `c46 = −c15`, `c66 = (c11 − c12)/2`.
    Trigonal,
    /// 4/mmm (`c11, c12, c13, c33, c44, c66`) and 4/m (add `c16`, with `c26 = −c16`).
    Tetragonal,
    /// mmm: `c11, c12, c13, c22, c23, c33, c44, c55, c66`.
    Orthorhombic,
    /// 2/m with x2 ∥ diad: `c11, c12, c13, c15, c22, c23, c25, c33, c35, c44, c46, c55, c66`.
    Monoclinic,
    /// 1̄: all 21 `cij` with `i ≤ j`.
    Triclinic,
}

impl LaueClass {
    /// The accepted names, for messages.
    pub const EXPECTED: &'static str = "cubic, hexagonal, trigonal, tetragonal, orthorhombic, monoclinic, triclinic";

    /// The constants that must be given, and those that may be given (default 0).
    pub fn constants(self) -> (&'static [&'static str], &'static [&'static str]) {
        match self {
            LaueClass::Cubic => (&["c11", "c12", "c44"], &[]),
            LaueClass::Hexagonal => (&["c11", "c12", "c13", "c33", "c44"], &[]),
            LaueClass::Trigonal => (&["c11", "c12", "c13", "c14", "c33", "c44"], &["c15"]),
            LaueClass::Tetragonal => (&["c11", "c12", "c13", "c33", "c44", "c66"], &["c16"]),
            LaueClass::Orthorhombic => (&["c11", "c12", "c13", "c22", "c23", "c33", "c44", "c55", "c66"], &[]),
            LaueClass::Monoclinic => (
                &["c11", "c12", "c13", "c15", "c22", "c23", "c25", "c33", "c35", "c44", "c46", "c55", "c66"],
                &[],
            ),
            LaueClass::Triclinic => (
                &[
                    "c11", "c12", "c13", "c14", "c15", "c16", "c22", "c23", "c24", "c25", "c26", "c33", "c34", "c35",
                    "c36", "c44", "c45", "c46", "c55", "c56", "c66",
                ],
                &[],
            ),
        }
    }

    /// Whether the a and a* directions differ by 30° about c (hexagonal axes).
    pub fn hexagonal_axes(self) -> bool {
        matches!(self, LaueClass::Hexagonal | LaueClass::Trigonal)
    }

    /// Whether the crystal axes are orthogonal, so that every Cartesian convention coincides.
    pub fn orthogonal_axes(self) -> bool {
        matches!(self, LaueClass::Cubic | LaueClass::Tetragonal | LaueClass::Orthorhombic)
    }

    /// The lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            LaueClass::Cubic => "cubic",
            LaueClass::Hexagonal => "hexagonal",
            LaueClass::Trigonal => "trigonal",
            LaueClass::Tetragonal => "tetragonal",
            LaueClass::Orthorhombic => "orthorhombic",
            LaueClass::Monoclinic => "monoclinic",
            LaueClass::Triclinic => "triclinic",
        }
    }
}

impl fmt::Display for LaueClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for LaueClass {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cubic" => Ok(LaueClass::Cubic),
            "hexagonal" => Ok(LaueClass::Hexagonal),
            "trigonal" | "rhombohedral" => Ok(LaueClass::Trigonal),
            "tetragonal" => Ok(LaueClass::Tetragonal),
            "orthorhombic" => Ok(LaueClass::Orthorhombic),
            "monoclinic" => Ok(LaueClass::Monoclinic),
            "triclinic" => Ok(LaueClass::Triclinic),
            other => Err(format!("unknown symmetry '{other}': expected one of {}", LaueClass::EXPECTED)),
        }
    }
}

/// A stiffness that cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StiffnessError {
    /// A constant the Laue class needs is missing.
    #[error("{class} stiffness needs {missing} (independent constants: {all})")]
    Missing {
        /// The Laue class.
        class: LaueClass,
        /// The missing constants, comma separated.
        missing: String,
        /// All the constants of the class.
        all: String,
    },
    /// A constant that is not independent (or not allowed) for the class was given.
    #[error("'{name}' is not an independent constant of {class} stiffness (expected: {all})")]
    NotAllowed {
        /// The Laue class.
        class: LaueClass,
        /// The offending key.
        name: String,
        /// All the constants of the class.
        all: String,
    },
    /// A constant is NaN or infinite.
    #[error("stiffness constant '{name}' = {value} is not finite")]
    NotFinite {
        /// The key.
        name: String,
        /// Its value.
        value: f64,
    },
    /// The matrix is not positive definite: the crystal would be elastically unstable.
    #[error("the stiffness is not positive definite (smallest Mandel eigenvalue {min_eigenvalue:.4e} Pa): check the constants and their signs")]
    NotPositiveDefinite {
        /// The smallest eigenvalue of the Mandel-form matrix, Pa.
        min_eigenvalue: f64,
    },
    /// Young's modulus or Poisson's ratio out of range.
    #[error("isotropic constants out of range: E = {e} Pa must be > 0 and −1 < ν = {nu} < 0.5")]
    IsotropicRange {
        /// Young's modulus, Pa.
        e: f64,
        /// Poisson's ratio.
        nu: f64,
    },
}

/// A linear elastic stiffness as a 6×6 Voigt matrix (Pa) in the crystal's Cartesian frame.
///
/// It acts on the Voigt strain with *engineering* shears, `σ_I = C_IJ γ_J` with
/// `γ = [ε11, ε22, ε33, 2ε23, 2ε13, 2ε12]` and `σ = [σ11, σ22, σ33, σ23, σ13, σ12]`; the factor 2 is
/// applied only inside [`Stiffness::stress`], everywhere else strains carry tensor shears.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stiffness(pub Matrix6<f64>);

/// `W = diag(1, 1, 1, √2, √2, √2)`: the Mandel form `W C W` has rotation-invariant eigenvalues.
fn mandel_weights() -> Vector6<f64> {
    let r = std::f64::consts::SQRT_2;
    Vector6::new(1.0, 1.0, 1.0, r, r, r)
}

impl Stiffness {
    /// Isotropic stiffness from Young's modulus `e` (Pa) and Poisson's ratio `nu`:
    /// `λ = Eν/((1+ν)(1−2ν))`, `μ = E/(2(1+ν))`, `C11 = λ + 2μ`, `C12 = λ`, `C44 = μ`.
    pub fn isotropic(e: f64, nu: f64) -> Result<Stiffness, StiffnessError> {
        if !(e > 0.0 && e.is_finite() && nu > -1.0 && nu < 0.5) {
            return Err(StiffnessError::IsotropicRange { e, nu });
        }
        let lambda = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu));
        let mu = e / (2.0 * (1.0 + nu));
        Ok(Self::cubic(lambda + 2.0 * mu, lambda, mu))
    }

    /// Cubic stiffness (no check of definiteness).
    pub fn cubic(c11: f64, c12: f64, c44: f64) -> Stiffness {
        let mut m = Matrix6::zeros();
        for i in 0..3 {
            for j in 0..3 {
                m[(i, j)] = if i == j { c11 } else { c12 };
            }
            m[(i + 3, i + 3)] = c44;
        }
        Stiffness(m)
    }

    /// Builds the stiffness of `class` from its independent constants `cij` (Pa), completing the
    /// dependent entries by the symmetry relations of [`LaueClass`] and checking that the result
    /// is positive definite.
    pub fn from_constants(class: LaueClass, constants: &BTreeMap<String, f64>) -> Result<Stiffness, StiffnessError> {
        let (required, optional) = class.constants();
        let all = || {
            let mut v: Vec<&str> = required.to_vec();
            v.extend(optional.iter().copied());
            v.join(", ")
        };
        for (k, &v) in constants {
            if !required.contains(&k.as_str()) && !optional.contains(&k.as_str()) {
                return Err(StiffnessError::NotAllowed { class, name: k.clone(), all: all() });
            }
            if !v.is_finite() {
                return Err(StiffnessError::NotFinite { name: k.clone(), value: v });
            }
        }
        let missing: Vec<&str> = required.iter().copied().filter(|k| !constants.contains_key(*k)).collect();
        if !missing.is_empty() {
            return Err(StiffnessError::Missing { class, missing: missing.join(", "), all: all() });
        }
        let c = |k: &str| constants.get(k).copied().unwrap_or(0.0);
        let mut m = Matrix6::zeros();
        // Upper triangle (1-based Voigt indices), then mirrored.
        let mut set = |i: usize, j: usize, v: f64| {
            m[(i - 1, j - 1)] = v;
            m[(j - 1, i - 1)] = v;
        };
        match class {
            LaueClass::Cubic => {
                return Stiffness::cubic(c("c11"), c("c12"), c("c44")).checked();
            }
            LaueClass::Hexagonal | LaueClass::Trigonal => {
                let (c11, c12, c13, c33, c44) = (c("c11"), c("c12"), c("c13"), c("c33"), c("c44"));
                set(1, 1, c11);
                set(2, 2, c11);
                set(1, 2, c12);
                set(1, 3, c13);
                set(2, 3, c13);
                set(3, 3, c33);
                set(4, 4, c44);
                set(5, 5, c44);
                set(6, 6, 0.5 * (c11 - c12));
                if class == LaueClass::Trigonal {
                    let (c14, c15) = (c("c14"), c("c15"));
                    set(1, 4, c14);
                    set(2, 4, -c14);
                    set(5, 6, c14);
                    set(1, 5, c15);
                    set(2, 5, -c15);
                    set(4, 6, -c15);
                }
            }
            LaueClass::Tetragonal => {
                let (c11, c16) = (c("c11"), c("c16"));
                set(1, 1, c11);
                set(2, 2, c11);
                set(1, 2, c("c12"));
                set(1, 3, c("c13"));
                set(2, 3, c("c13"));
                set(3, 3, c("c33"));
                set(4, 4, c("c44"));
                set(5, 5, c("c44"));
                set(6, 6, c("c66"));
                set(1, 6, c16);
                set(2, 6, -c16);
            }
            LaueClass::Orthorhombic | LaueClass::Monoclinic | LaueClass::Triclinic => {
                for i in 1..=6 {
                    for j in i..=6 {
                        set(i, j, c(&format!("c{i}{j}")));
                    }
                }
            }
        }
        Stiffness(m).checked()
    }

    /// `self` if positive definite (all eigenvalues of the Mandel form `W C W` > 0), else an error.
    pub fn checked(self) -> Result<Stiffness, StiffnessError> {
        let min = self.mandel_eigenvalues().iter().copied().fold(f64::INFINITY, f64::min);
        if min > 0.0 {
            Ok(self)
        } else {
            Err(StiffnessError::NotPositiveDefinite { min_eigenvalue: min })
        }
    }

    /// The Mandel form `C_M = W C W`, `W = diag(1,1,1,√2,√2,√2)`, which maps the Mandel strain
    /// `[ε11, ε22, ε33, √2ε23, √2ε13, √2ε12]` to the Mandel stress; it rotates as a second-order
    /// tensor in 6 dimensions, so its eigenvalues do not depend on the frame.
    pub fn mandel(&self) -> Matrix6<f64> {
        let w = Matrix6::from_diagonal(&mandel_weights());
        w * self.0 * w
    }

    /// Eigenvalues of [`Stiffness::mandel`], in no particular order (Pa).
    pub fn mandel_eigenvalues(&self) -> [f64; 6] {
        let m = self.mandel();
        let e = SymmetricEigen::new((m + m.transpose()) * 0.5);
        let mut out = [0.0; 6];
        out.copy_from_slice(e.eigenvalues.as_slice());
        out
    }

    /// The largest stress norm per unit strain norm, `‖C‖ = λ_max(C_M)` (Pa): for any strain
    /// `‖C:ε‖_F ≤ ‖C‖ ‖ε‖_F`.
    pub fn norm(&self) -> f64 {
        self.mandel_eigenvalues().iter().copied().fold(0.0, f64::max)
    }

    /// Hooke's law in this stiffness's frame: `σ_I = C_IJ γ_J`, with the engineering shears
    /// `γ = [ε11, ε22, ε33, 2ε23, 2ε13, 2ε12]` of the (symmetric part of the) tensor strain `eps`.
    pub fn stress(&self, eps: &Mat3) -> Mat3 {
        let v = voigt_of_sym(eps);
        let g = Vector6::new(v[0], v[1], v[2], 2.0 * v[3], 2.0 * v[4], 2.0 * v[5]);
        let s = self.0 * g;
        sym_from_voigt([s[0], s[1], s[2], s[3], s[4], s[5]])
    }

    /// The same material described in a frame rotated by `q` (components `x' = q x`):
    /// `C'` is defined by `C':(q ε qᵀ) = q (C:ε) qᵀ` for every strain, built column by column
    /// from the unit engineering strains.
    pub fn rotated(&self, q: &Mat3) -> Stiffness {
        let mut out = Matrix6::zeros();
        for k in 0..6 {
            // The tensor strain ε' (new frame) whose engineering Voigt vector is the k-th unit vector.
            let mut v = [0.0; 6];
            v[k] = if k < 3 { 1.0 } else { 0.5 };
            let eps_new = sym_from_voigt(v);
            let eps_old = q.transpose() * eps_new * q;
            let sig_new = q * self.stress(&eps_old) * q.transpose();
            let s = voigt_of_sym(&sig_new);
            for i in 0..6 {
                out[(i, k)] = s[i];
            }
        }
        // Symmetrise away rounding so that the matrix stays exactly symmetric.
        Stiffness((out + out.transpose()) * 0.5)
    }

    /// The stiffness with every entry multiplied by `f` (unit conversion).
    pub fn scaled(&self, f: f64) -> Stiffness {
        Stiffness(self.0 * f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    fn consts(pairs: &[(&str, f64)]) -> BTreeMap<String, f64> {
        pairs.iter().map(|(k, v)| (k.to_string(), *v)).collect()
    }

    fn rot(axis: Vector3<f64>, deg: f64) -> Mat3 {
        Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), deg.to_radians()).into_inner()
    }

    fn quartz() -> Stiffness {
        Stiffness::from_constants(
            LaueClass::Trigonal,
            &consts(&[("c11", 86.74e9), ("c12", 6.99e9), ("c13", 11.91e9), ("c14", -17.91e9), ("c33", 107.2e9), ("c44", 57.94e9)]),
        )
        .unwrap()
    }

    #[test]
    fn isotropic_matches_lame() {
        let c = Stiffness::isotropic(70e9, 0.25).unwrap();
        // λ = μ = 28 GPa for ν = 1/4.
        assert!((c.0[(0, 1)] - 28e9).abs() < 1e-3);
        assert!((c.0[(3, 3)] - 28e9).abs() < 1e-3);
        assert!((c.0[(0, 0)] - 84e9).abs() < 1e-3);
        // Uniaxial stress test: σ = E ε along x with lateral contraction −ν ε.
        let eps = Mat3::from_diagonal(&Vector3::new(1e-3, -0.25e-3, -0.25e-3));
        let s = c.stress(&eps);
        assert!((s[(0, 0)] - 70e6).abs() < 1e-3 && s[(1, 1)].abs() < 1e-3 && s[(2, 2)].abs() < 1e-3);
        // Pure shear ε12 = γ/2: σ12 = μ γ.
        let mut e = Mat3::zeros();
        e[(0, 1)] = 1e-3;
        e[(1, 0)] = 1e-3;
        assert!((c.stress(&e)[(0, 1)] - 28e9 * 2e-3).abs() < 1e-3);
        assert!(Stiffness::isotropic(70e9, 0.5).is_err());
    }

    #[test]
    fn isotropic_is_invariant_under_any_rotation() {
        let c = Stiffness::isotropic(70e9, 0.22).unwrap();
        let q = rot(Vector3::new(0.3, -1.0, 0.7), 37.0);
        assert!((c.rotated(&q).0 - c.0).amax() < 1e-3);
    }

    #[test]
    fn classes_are_invariant_under_their_symmetry() {
        let z = Vector3::z();
        let q = quartz();
        // Trigonal: a 3-fold axis along c leaves C unchanged…
        assert!((q.rotated(&rot(z, 120.0)).0 - q.0).amax() < 1e-3 * 1e-6 * 1e9);
        // …but 60° (not a symmetry) flips the sign of C14: the IRE/IEEE sign issue.
        let q60 = q.rotated(&rot(z, 60.0));
        assert!((q60.0[(0, 3)] - 17.91e9).abs() < 1.0);
        // …and 30° turns C14 into C15 (a ∥ x1 versus a* ∥ x1).
        let q30 = q.rotated(&rot(z, 30.0));
        assert!(q30.0[(0, 3)].abs() < 1.0 && (q30.0[(0, 4)].abs() - 17.91e9).abs() < 1.0);
        // Trigonal class 3̄ (with c15) is invariant too.
        let t3 = Stiffness::from_constants(
            LaueClass::Trigonal,
            &consts(&[("c11", 90e9), ("c12", 10e9), ("c13", 12e9), ("c14", -15e9), ("c15", 7e9), ("c33", 100e9), ("c44", 50e9)]),
        )
        .unwrap();
        assert!((t3.rotated(&rot(z, 120.0)).0 - t3.0).amax() < 1e-2);
        assert!((t3.rotated(&rot(z, 90.0)).0 - t3.0).amax() > 1e9);
        // Hexagonal: transversely isotropic about c, any angle.
        let h = Stiffness::from_constants(
            LaueClass::Hexagonal,
            &consts(&[("c11", 160e9), ("c12", 90e9), ("c13", 66e9), ("c33", 181e9), ("c44", 46.5e9)]),
        )
        .unwrap();
        assert!((h.rotated(&rot(z, 23.0)).0 - h.0).amax() < 1e-2);
        // Tetragonal 4/m: 90° about c.
        let t = Stiffness::from_constants(
            LaueClass::Tetragonal,
            &consts(&[("c11", 100e9), ("c12", 40e9), ("c13", 30e9), ("c33", 120e9), ("c44", 30e9), ("c66", 35e9), ("c16", 8e9)]),
        )
        .unwrap();
        assert!((t.rotated(&rot(z, 90.0)).0 - t.0).amax() < 1e-2);
        assert!((t.rotated(&rot(z, 45.0)).0 - t.0).amax() > 1e9);
        // Cubic: 90° about any cube axis and 120° about [111].
        let c = Stiffness::from_constants(LaueClass::Cubic, &consts(&[("c11", 165.7e9), ("c12", 63.9e9), ("c44", 79.6e9)])).unwrap();
        assert!((c.rotated(&rot(Vector3::x(), 90.0)).0 - c.0).amax() < 1e-2);
        assert!((c.rotated(&rot(Vector3::new(1.0, 1.0, 1.0), 120.0)).0 - c.0).amax() < 1e-2);
        assert!((c.rotated(&rot(z, 45.0)).0 - c.0).amax() > 1e9);
        // Monoclinic (x2 ∥ diad): 180° about x2.
        let mut mono = BTreeMap::new();
        for (k, v) in [
            ("c11", 100.0), ("c12", 30.0), ("c13", 20.0), ("c15", 5.0), ("c22", 110.0), ("c23", 25.0), ("c25", -4.0),
            ("c33", 120.0), ("c35", 3.0), ("c44", 40.0), ("c46", 2.0), ("c55", 35.0), ("c66", 30.0),
        ] {
            mono.insert(k.to_string(), v * 1e9);
        }
        let m = Stiffness::from_constants(LaueClass::Monoclinic, &mono).unwrap();
        assert!((m.rotated(&rot(Vector3::y(), 180.0)).0 - m.0).amax() < 1e-2);
        assert!((m.rotated(&rot(Vector3::z(), 180.0)).0 - m.0).amax() > 1e9);
    }

    #[test]
    fn rotation_round_trip_and_eigenvalues_invariant() {
        let q = quartz();
        let r = rot(Vector3::new(1.0, 2.0, -0.5), 71.0);
        let back = q.rotated(&r).rotated(&r.transpose());
        assert!((back.0 - q.0).amax() < 1e-2);
        let mut e1 = q.mandel_eigenvalues();
        let mut e2 = q.rotated(&r).mandel_eigenvalues();
        e1.sort_by(f64::total_cmp);
        e2.sort_by(f64::total_cmp);
        for (a, b) in e1.iter().zip(&e2) {
            assert!((a - b).abs() < 1e-3 * 1e-6 * 1e9, "{a} {b}");
        }
    }

    #[test]
    fn bad_constant_sets_are_rejected() {
        let e = Stiffness::from_constants(LaueClass::Cubic, &consts(&[("c11", 1e11), ("c12", 5e10)])).unwrap_err();
        assert!(e.to_string().contains("c44"), "{e}");
        let e = Stiffness::from_constants(LaueClass::Cubic, &consts(&[("c11", 1e11), ("c12", 5e10), ("c44", 1e10), ("c14", 1.0)]))
            .unwrap_err();
        assert!(matches!(e, StiffnessError::NotAllowed { .. }), "{e}");
        // c12 > c11 makes the cubic crystal unstable (C11 − C12 must be > 0).
        let e = Stiffness::from_constants(LaueClass::Cubic, &consts(&[("c11", 1e11), ("c12", 2e11), ("c44", 1e10)])).unwrap_err();
        assert!(matches!(e, StiffnessError::NotPositiveDefinite { .. }), "{e}");
    }

    #[test]
    fn norm_bounds_the_stress() {
        let q = quartz();
        let eps = sym_from_voigt([1e-3, -2e-4, 5e-4, 3e-4, -1e-4, 2e-4]);
        assert!(q.stress(&eps).norm() <= q.norm() * eps.norm() * (1.0 + 1e-12));
        // The bound is attained by the top eigenvector (here: hydrostatic-like for isotropic C).
        let iso = Stiffness::isotropic(70e9, 0.2).unwrap();
        let k3 = 70e9 / (1.0 - 2.0 * 0.2); // 3K, the eigenvalue of a hydrostatic strain
        assert!((iso.norm() - k3).abs() < 1.0);
    }
}
