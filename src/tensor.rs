//! Second-order tensors and the one place where they meet 6-vectors.
//!
//! Tensors are 3×3 (`nalgebra::Matrix3<f64>`) everywhere in grainforce; in 2D the z row and column
//! are zero. The only 6-vector order is Voigt `xx yy zz yz xz xy` with *tensor* (not engineering)
//! shear components; 2D tables use `xx yy xy`. Every conversion lives here and is round-trip tested.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// A 3-vector (positions in m, forces in N).
pub type Vec3 = Vector3<f64>;
/// A 3×3 matrix.
pub type Mat3 = Matrix3<f64>;

/// A Cauchy stress tensor in Pa, tension positive, symmetric.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stress(pub Mat3);

/// The Voigt index pairs `xx yy zz yz xz xy`.
pub const VOIGT: [(usize, usize); 6] = [(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)];
/// The 2D index pairs `xx yy xy`.
pub const VOIGT_2D: [(usize, usize); 3] = [(0, 0), (1, 1), (0, 1)];

impl Stress {
    /// The zero stress.
    pub fn zero() -> Self {
        Stress(Mat3::zeros())
    }
    /// From Voigt components `[xx, yy, zz, yz, xz, xy]` (tensor shear).
    pub fn from_voigt(v: [f64; 6]) -> Self {
        Stress(sym_from_voigt(v))
    }
    /// From 2D components `[xx, yy, xy]`.
    pub fn from_voigt_2d(v: [f64; 3]) -> Self {
        Stress(sym_from_voigt([v[0], v[1], 0.0, 0.0, 0.0, v[2]]))
    }
    /// Voigt components `[xx, yy, zz, yz, xz, xy]` of the symmetric part.
    pub fn voigt(&self) -> [f64; 6] {
        voigt_of_sym(&self.0)
    }
    /// Principal stresses in ascending order (most compressive first) and their unit directions
    /// (columns of the returned matrix, in the same order).
    pub fn principal(&self) -> ([f64; 3], Mat3) {
        principal(&self.0)
    }
    /// Frobenius norm in Pa.
    pub fn norm(&self) -> f64 {
        self.0.norm()
    }
}

/// The symmetric tensor with Voigt components `[xx, yy, zz, yz, xz, xy]` (tensor shear).
pub fn sym_from_voigt(v: [f64; 6]) -> Mat3 {
    Mat3::new(v[0], v[5], v[4], v[5], v[1], v[3], v[4], v[3], v[2])
}

/// Voigt components `[xx, yy, zz, yz, xz, xy]` of the symmetric part of `m` (tensor shear).
pub fn voigt_of_sym(m: &Mat3) -> [f64; 6] {
    let s = sym(m);
    let mut out = [0.0; 6];
    for (k, &(i, j)) in VOIGT.iter().enumerate() {
        out[k] = s[(i, j)];
    }
    out
}

/// `sym A = (A + Aᵀ)/2`.
pub fn sym(m: &Mat3) -> Mat3 {
    (m + m.transpose()) * 0.5
}

/// The largest |A_ij − A_ji| relative to the largest |A_ij| (0 for the zero tensor).
pub fn asymmetry(m: &Mat3) -> f64 {
    let scale = m.amax();
    if scale == 0.0 {
        return 0.0;
    }
    (m - m.transpose()).amax() / scale
}

/// Eigenvalues in ascending order and the matching unit eigenvectors (columns) of `sym(m)`.
pub fn principal(m: &Mat3) -> ([f64; 3], Mat3) {
    let e = SymmetricEigen::new(sym(m));
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let vals = [e.eigenvalues[idx[0]], e.eigenvalues[idx[1]], e.eigenvalues[idx[2]]];
    let vecs = Mat3::from_columns(&[
        e.eigenvectors.column(idx[0]).into_owned(),
        e.eigenvectors.column(idx[1]).into_owned(),
        e.eigenvectors.column(idx[2]).into_owned(),
    ]);
    (vals, vecs)
}

/// Two unit vectors `t1`, `t2` such that `(n, t1, t2)` is a right-handed orthonormal basis.
///
/// Deterministic: `t1` is built from the coordinate axis least aligned with `n`.
pub fn tangent_basis(n: &Vec3) -> (Vec3, Vec3) {
    let a = n.abs();
    let e = if a.x <= a.y && a.x <= a.z {
        Vec3::x()
    } else if a.y <= a.z {
        Vec3::y()
    } else {
        Vec3::z()
    };
    let t1 = (e - n * n.dot(&e)).normalize();
    let t2 = n.cross(&t1);
    (t1, t2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voigt_round_trip() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let m = sym_from_voigt(v);
        assert_eq!(m[(1, 2)], 4.0);
        assert_eq!(m[(2, 1)], 4.0);
        assert_eq!(m[(0, 2)], 5.0);
        assert_eq!(m[(0, 1)], 6.0);
        assert_eq!(voigt_of_sym(&m), v);
        let s2 = Stress::from_voigt_2d([1.0, 2.0, 3.0]);
        assert_eq!(s2.voigt(), [1.0, 2.0, 0.0, 0.0, 0.0, 3.0]);
    }

    #[test]
    fn principal_sorted_and_reconstructs() {
        let m = sym_from_voigt([-3.0, 1.0, 0.5, 0.2, -0.7, 1.1]);
        let (vals, vecs) = principal(&m);
        assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
        let d = Mat3::from_diagonal(&Vec3::new(vals[0], vals[1], vals[2]));
        let back = vecs * d * vecs.transpose();
        assert!((back - m).amax() < 1e-12);
    }

    #[test]
    fn tangent_basis_orthonormal() {
        for n in [Vec3::x(), Vec3::new(0.3, -0.4, 0.866).normalize(), -Vec3::z()] {
            let (t1, t2) = tangent_basis(&n);
            assert!(t1.dot(&n).abs() < 1e-15 && t2.dot(&n).abs() < 1e-15);
            assert!((t1.norm() - 1.0).abs() < 1e-15 && (t2.norm() - 1.0).abs() < 1e-15);
            assert!((n.cross(&t1) - t2).norm() < 1e-15);
        }
    }
}
