//! Unit cells, the two Cartesian crystal frames (HEXRD and Fable), and the rotation between them.

use std::fmt;
use std::str::FromStr;

use serde::Deserialize;

use crate::tensor::Mat3;

/// Which Cartesian frame is attached to the crystal lattice.
///
/// Both put the c-axis family along x3 but differ in x1 when the axes are not orthogonal:
/// for hexagonal and trigonal crystals the two frames differ by 30° about c.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CrystalFrame {
    /// HEXRD (and the IEEE/IRE standards for quartz): a ∥ x1, b in the x1–x2 plane, c* ∥ x3.
    /// Direct lattice `A = [[a, b cosγ, c cosβ], [0, b sinγ, −c sinβ cosα*], [0, 0, c sinβ sinα*]]`
    /// (columns a, b, c), Poulsen (2004) eq. 3.23.
    Hexrd,
    /// ImageD11 / Fable (Busing & Levy): a* ∥ x1, b* in the x1–x2 plane, c ∥ x3. Reciprocal lattice
    /// `B = [[a*, b* cosγ*, c* cosβ*], [0, b* sinγ*, −c* sinβ* cosα], [0, 0, 1/c]]`, direct `A = B⁻ᵀ`.
    Fable,
}

impl CrystalFrame {
    /// The lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            CrystalFrame::Hexrd => "hexrd",
            CrystalFrame::Fable => "fable",
        }
    }
}

impl fmt::Display for CrystalFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for CrystalFrame {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "hexrd" => Ok(CrystalFrame::Hexrd),
            "fable" | "imaged11" => Ok(CrystalFrame::Fable),
            other => Err(format!("unknown crystal frame '{other}': expected \"hexrd\" (a ∥ x1) or \"fable\" (a* ∥ x1)")),
        }
    }
}

/// Unit cell `[a, b, c, α, β, γ]` (Å, degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitCell(pub [f64; 6]);

impl UnitCell {
    /// Checks the lengths are positive and the angles form a cell (positive volume).
    pub fn new(p: [f64; 6]) -> Result<UnitCell, String> {
        if p.iter().any(|v| !v.is_finite()) {
            return Err(format!("unit cell {p:?} has a non-finite value"));
        }
        if p[..3].iter().any(|&v| v <= 0.0) || p[3..].iter().any(|&v| v <= 0.0 || v >= 180.0) {
            return Err(format!("unit cell {p:?}: lengths must be > 0 Å and angles in (0°, 180°)"));
        }
        let c = UnitCell(p);
        if c.volume_factor() <= 1e-9 {
            return Err(format!("unit cell {p:?}: the angles do not form a cell (zero or imaginary volume)"));
        }
        Ok(c)
    }

    fn cosines(&self) -> ([f64; 3], [f64; 3]) {
        let r = |d: f64| d.to_radians();
        let p = self.0;
        ([r(p[3]).cos(), r(p[4]).cos(), r(p[5]).cos()], [r(p[3]).sin(), r(p[4]).sin(), r(p[5]).sin()])
    }

    /// `√(1 − cos²α − cos²β − cos²γ + 2 cosα cosβ cosγ)`; the volume is `abc` times this.
    fn volume_factor(&self) -> f64 {
        let ([ca, cb, cg], _) = self.cosines();
        let v = 1.0 - ca * ca - cb * cb - cg * cg + 2.0 * ca * cb * cg;
        if v > 0.0 {
            v.sqrt()
        } else {
            0.0
        }
    }

    /// Cell volume `V = abc √(1 − cos²α − cos²β − cos²γ + 2 cosα cosβ cosγ)` (Å³).
    pub fn volume(&self) -> f64 {
        self.0[0] * self.0[1] * self.0[2] * self.volume_factor()
    }

    /// The reciprocal lattice (no 2π) in the Fable frame, upper triangular, columns a*, b*, c*
    /// (Busing & Levy 1967 B matrix; xfab `form_b_mat` / 2π).
    pub fn reciprocal_fable(&self) -> Mat3 {
        let [a, b, c, ..] = self.0;
        let ([ca, cb, cg], [sa, sb, sg]) = self.cosines();
        let v = self.volume();
        let (astar, bstar, cstar) = (b * c * sa / v, a * c * sb / v, a * b * sg / v);
        let sbetstar = v / (a * b * c * sa * sg);
        let sgamstar = v / (a * b * c * sa * sb);
        let cbetstar = (ca * cg - cb) / (sa * sg);
        let cgamstar = (ca * cb - cg) / (sa * sb);
        Mat3::new(
            astar,
            bstar * cgamstar,
            cstar * cbetstar,
            0.0,
            bstar * sgamstar,
            -cstar * sbetstar * ca,
            0.0,
            0.0,
            cstar * sbetstar * sa,
        )
    }

    /// The direct lattice (columns a, b, c in Å) in `frame`.
    pub fn direct(&self, frame: CrystalFrame) -> Mat3 {
        match frame {
            CrystalFrame::Fable => self.reciprocal_fable().try_inverse().expect("a valid cell has an invertible B").transpose(),
            CrystalFrame::Hexrd => {
                let [a, b, c, ..] = self.0;
                let ([ca, cb, cg], [_, sb, sg]) = self.cosines();
                let v = self.volume();
                let salpstar = v / (a * b * c * sb * sg);
                let calpstar = (cb * cg - ca) / (sb * sg);
                Mat3::new(a, b * cg, c * cb, 0.0, b * sg, -c * sb * calpstar, 0.0, 0.0, c * sb * salpstar)
            }
        }
    }

    /// The rotation `Q` taking component vectors in frame `from` to frame `to`, `x_to = Q x_from`:
    /// both frames carry the same lattice, so `A_to = Q A_from` and `Q = A_to A_from⁻¹`.
    /// For a hexagonal cell (γ = 120°) from Fable to HEXRD it is a rotation of +30° about x3.
    pub fn frame_rotation(&self, from: CrystalFrame, to: CrystalFrame) -> Mat3 {
        if from == to {
            return Mat3::identity();
        }
        let q = self.direct(to) * self.direct(from).try_inverse().expect("a valid cell has an invertible A");
        // Re-orthonormalise away rounding (q is orthogonal to ~1e-15 already).
        let svd = q.svd(true, true);
        svd.u.unwrap() * svd.v_t.unwrap()
    }

    /// The cell of the lattice `a_cols` (columns a, b, c): from the metric `G = AᵀA`.
    pub fn from_direct(a_cols: &Mat3) -> UnitCell {
        let g = a_cols.transpose() * a_cols;
        let (a, b, c) = (g[(0, 0)].sqrt(), g[(1, 1)].sqrt(), g[(2, 2)].sqrt());
        UnitCell([
            a,
            b,
            c,
            (g[(1, 2)] / (b * c)).acos().to_degrees(),
            (g[(0, 2)] / (a * c)).acos().to_degrees(),
            (g[(0, 1)] / (a * b)).acos().to_degrees(),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn both_frames_carry_the_cell() {
        let cell = UnitCell::new([5.1, 6.2, 7.3, 81.0, 97.0, 113.0]).unwrap();
        for f in [CrystalFrame::Hexrd, CrystalFrame::Fable] {
            let back = UnitCell::from_direct(&cell.direct(f));
            for (x, y) in back.0.iter().zip(cell.0.iter()) {
                assert!((x - y).abs() < 1e-10, "{f}: {back:?}");
            }
            // det A = V.
            assert!((cell.direct(f).determinant() - cell.volume()).abs() < 1e-9);
        }
        // Fable: A = B⁻ᵀ means Aᵀ B = I (a·a* = 1, a·b* = 0, …).
        let i = cell.direct(CrystalFrame::Fable).transpose() * cell.reciprocal_fable();
        assert!((i - Mat3::identity()).amax() < 1e-14);
        // HEXRD: a ∥ x1; Fable: c ∥ x3 (A lower triangular).
        let ah = cell.direct(CrystalFrame::Hexrd);
        assert!(ah[(1, 0)] == 0.0 && ah[(2, 0)] == 0.0);
        let af = cell.direct(CrystalFrame::Fable);
        assert!(af[(0, 2)].abs() < 1e-14 && af[(1, 2)].abs() < 1e-14 && af[(0, 1)].abs() < 1e-14);
    }

    #[test]
    fn hexagonal_frames_differ_by_30_degrees_about_c() {
        let cell = UnitCell::new([4.9134, 4.9134, 5.4052, 90.0, 90.0, 120.0]).unwrap();
        let q = cell.frame_rotation(CrystalFrame::Fable, CrystalFrame::Hexrd);
        let r30 = Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians()).into_inner();
        assert!((q - r30).amax() < 1e-14, "{q}");
        let back = cell.frame_rotation(CrystalFrame::Hexrd, CrystalFrame::Fable);
        assert!((back * q - Mat3::identity()).amax() < 1e-14);
        // Orthogonal cells: the frames coincide.
        let cubic = UnitCell::new([5.77, 5.77, 5.77, 90.0, 90.0, 90.0]).unwrap();
        assert!((cubic.frame_rotation(CrystalFrame::Fable, CrystalFrame::Hexrd) - Mat3::identity()).amax() < 1e-15);
    }

    #[test]
    fn bad_cells_are_rejected() {
        assert!(UnitCell::new([1.0, 1.0, 1.0, 90.0, 90.0, 180.0]).is_err());
        assert!(UnitCell::new([1.0, -1.0, 1.0, 90.0, 90.0, 90.0]).is_err());
        assert!(UnitCell::new([1.0, 1.0, 1.0, 10.0, 10.0, 100.0]).is_err());
        assert!(UnitCell::new([f64::NAN, 1.0, 1.0, 90.0, 90.0, 90.0]).is_err());
    }
}
