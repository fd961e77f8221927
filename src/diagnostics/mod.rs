//! Fit quality, per-grain reconstructed stresses, and the macroscopic stress.
//!
//! Macroscopic stress (Sect. 4 of the paper), over an assembly of volume Ω:
//! - [`macro_stress_measured`]: `⟨σ⟩ = (1/Ω) Σ_p V_p σ̄_p` from the measured grain stresses (Eq. 11);
//! - [`macro_stress_reconstructed`]: `⟨σ⟩ = (1/Ω) Σ_p Σ_α s_pα sym(f_α ⊗ l_pα)` from the solved
//!   forces (Eq. 12 with lever arms from each centroid, i.e. `Σ_p V_p σ̄_p^rec`);
//! - [`macro_stress_boundary`]: `(1/Ω) Σ_{boundary α} sym(f_α ⊗ x_α)` with absolute positions — the
//!   grain–grain terms of Eq. 12 cancel when force balance holds;
//! - [`macro_stress_christoffersen`]: `(1/Ω) [Σ_{grain–grain α} sym(f_α ⊗ d_α) + Σ_{boundary α}
//!   sym(f_α ⊗ l_aα)]` with branch vectors `d_α = c_b − c_a` (Eq. 13, completed with the boundary
//!   terms as in METHOD.md; `f_α` is the force on a, so compression gives negative stress).
//!
//! All are identical for a force network in equilibrium; their differences measure how far a
//! solution is from it.
//!
//! Submodules: [`fit`] (standardised misfit of every grain from the exact leverages, flagging of
//! mis-measured grains with the iterative re-solve, leave-one-grain-out influence, force
//! standard deviations), [`network`] (coordination, fabric, force distribution, strong/weak
//! network, mobilised friction), [`stats`] (the χ² distribution). See `docs/diagnostics.md`.

pub mod fit;
pub mod network;
pub mod stats;

pub use fit::{fit_and_flag, fit_and_flag_cached, force_std, FitOutcome, FlagOptions, FlagRule, GrainFit, Leverage, NoiseScale, EXACT_LEVERAGE_UNKNOWNS};
pub use network::{network_stats, NetworkOptions, NetworkScalar, NetworkStats};

use crate::fabric::{Dim, Fabric, GrainStresses, Partner};
use crate::tensor::{sym, Mat3, Stress, Vec3};

/// Eq. 5: the average stress of each grain implied by the contact forces,
/// `σ̄_p = (1/V_p) Σ_α s_pα sym(f_α ⊗ l_pα)`.
pub fn grain_stress_reconstructed(fabric: &Fabric, forces: &[Vec3]) -> Vec<Stress> {
    let mut m = vec![Mat3::zeros(); fabric.grains.len()];
    for (c, f) in fabric.contacts.iter().zip(forces) {
        m[c.a] += f * (c.point - fabric.grains[c.a].centroid).transpose();
        if let Partner::Grain(b) = c.b {
            m[b] -= f * (c.point - fabric.grains[b].centroid).transpose();
        }
    }
    m.iter().zip(&fabric.grains).map(|(m, g)| Stress(sym(m) / g.volume)).collect()
}

/// Force and moment imbalance of each grain (N, N·m): `Σ_α s_pα f_α` and `Σ_α s_pα l_pα × f_α`.
pub fn grain_imbalance(fabric: &Fabric, forces: &[Vec3]) -> Vec<(Vec3, Vec3)> {
    let mut out = vec![(Vec3::zeros(), Vec3::zeros()); fabric.grains.len()];
    for (c, f) in fabric.contacts.iter().zip(forces) {
        let la = c.point - fabric.grains[c.a].centroid;
        out[c.a].0 += f;
        out[c.a].1 += la.cross(f);
        if let Partner::Grain(b) = c.b {
            let lb = c.point - fabric.grains[b].centroid;
            out[b].0 -= f;
            out[b].1 -= lb.cross(f);
        }
    }
    out
}

/// Eq. 11 from the measured stresses. Grains without a measurement are left out; the second value
/// is the fraction of the grain volume that was measured.
pub fn macro_stress_measured(fabric: &Fabric, stresses: &GrainStresses, volume: f64) -> (Mat3, f64) {
    let mut s = Mat3::zeros();
    let (mut vm, mut vt) = (0.0, 0.0);
    for (g, st) in fabric.grains.iter().zip(&stresses.stress) {
        vt += g.volume;
        if let Some(st) = st {
            s += st.0 * g.volume;
            vm += g.volume;
        }
    }
    (s / volume, if vt > 0.0 { vm / vt } else { 0.0 })
}

/// Eq. 12 from the solved forces, with lever arms from each grain's centroid.
pub fn macro_stress_reconstructed(fabric: &Fabric, forces: &[Vec3], volume: f64) -> Mat3 {
    let mut m = Mat3::zeros();
    for (c, f) in fabric.contacts.iter().zip(forces) {
        m += f * (c.point - fabric.grains[c.a].centroid).transpose();
        if let Partner::Grain(b) = c.b {
            m -= f * (c.point - fabric.grains[b].centroid).transpose();
        }
    }
    sym(&m) / volume
}

/// The boundary form of Eq. 12: `(1/Ω) Σ_{boundary α} sym(f_α ⊗ x_α)`.
pub fn macro_stress_boundary(fabric: &Fabric, forces: &[Vec3], volume: f64) -> Mat3 {
    let mut m = Mat3::zeros();
    for (c, f) in fabric.contacts.iter().zip(forces) {
        if matches!(c.b, Partner::Boundary(_)) {
            m += f * c.point.transpose();
        }
    }
    sym(&m) / volume
}

/// Eq. 13 (Christoffersen et al.), with the boundary terms.
pub fn macro_stress_christoffersen(fabric: &Fabric, forces: &[Vec3], volume: f64) -> Mat3 {
    let mut m = Mat3::zeros();
    for (c, f) in fabric.contacts.iter().zip(forces) {
        let ca = fabric.grains[c.a].centroid;
        let arm = match c.b {
            // f ⊗ (x − c_a) on a plus (−f) ⊗ (x − c_b) on b = f ⊗ (c_b − c_a): the branch vector.
            Partner::Grain(b) => fabric.grains[b].centroid - ca,
            Partner::Boundary(_) => c.point - ca,
        };
        m += f * arm.transpose();
    }
    sym(&m) / volume
}

/// Why an assembly volume could not be found.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum VolumeError {
    /// The boundaries do not bound a box.
    #[error("the specimen volume cannot be taken from the boundaries: {0}; give it (--volume, or `volume` in the manifest)")]
    NotABox(String),
}

/// The volume Ω of the box bounded by the boundaries: for each axis a pair of boundaries with
/// outward normals ±e (their planes placed at the mean of their contact points), times the
/// out-of-plane `thickness` in 2D.
pub fn assembly_volume(fabric: &Fabric, thickness: Option<f64>) -> Result<f64, VolumeError> {
    let nsd = fabric.dim.n();
    let mut plane = vec![(0.0, 0usize); fabric.boundaries.len()];
    for c in &fabric.contacts {
        if let Partner::Boundary(bi) = c.b {
            plane[bi].0 += c.point.dot(&fabric.boundaries[bi].normal);
            plane[bi].1 += 1;
        }
    }
    let mut vol = 1.0;
    for ax in 0..nsd {
        let mut lo = None;
        let mut hi = None;
        for (bi, b) in fabric.boundaries.iter().enumerate() {
            let n = b.normal;
            let on_axis = (n[ax].abs() - 1.0).abs() < 1e-9;
            if !on_axis || plane[bi].1 == 0 {
                continue;
            }
            let pos = plane[bi].0 / plane[bi].1 as f64; // n·x, with n = ±e
            if n[ax] > 0.0 {
                hi = Some(pos);
            } else {
                lo = Some(-pos);
            }
        }
        match (lo, hi) {
            (Some(l), Some(h)) if h > l => vol *= h - l,
            _ => {
                return Err(VolumeError::NotABox(format!(
                    "no pair of touched boundaries with outward normals ±{}",
                    ["x", "y", "z"][ax]
                )))
            }
        }
    }
    if fabric.dim == Dim::Two {
        match thickness {
            Some(t) if t > 0.0 => vol *= t,
            _ => return Err(VolumeError::NotABox("a 2D assembly needs its out-of-plane thickness".into())),
        }
    }
    Ok(vol)
}

/// The applied macroscopic stress implied by the boundaries' known total forces and areas: for a
/// boundary with outward normal `±e_j`, area A and total force F, `σ_ij = ±F_i / A`; opposite
/// boundaries are averaged; components no boundary determines are NaN.
pub fn applied_stress_from_boundaries(fabric: &Fabric) -> Option<Mat3> {
    let nsd = fabric.dim.n();
    let mut sum = Mat3::zeros();
    let mut cnt = [[0u32; 3]; 3];
    for b in &fabric.boundaries {
        let (Some(f), Some(a)) = (b.total_force, b.area) else { continue };
        for j in 0..nsd {
            if (b.normal[j].abs() - 1.0).abs() < 1e-9 {
                for i in 0..nsd {
                    sum[(i, j)] += f[i] / a * b.normal[j].signum();
                    cnt[i][j] += 1;
                }
            }
        }
    }
    if cnt.iter().flatten().all(|&c| c == 0) {
        return None;
    }
    let mut out = Mat3::from_element(f64::NAN);
    if fabric.dim == Dim::Two {
        for k in 0..3 {
            out[(2, k)] = 0.0;
            out[(k, 2)] = 0.0;
        }
    }
    for i in 0..nsd {
        for j in 0..nsd {
            if cnt[i][j] > 0 {
                out[(i, j)] = sum[(i, j)] / cnt[i][j] as f64;
            }
        }
    }
    Some(out)
}

/// Principal stresses (ascending: most compressive first) and directions of each grain.
pub fn principal_stresses(stresses: &[Stress]) -> Vec<([f64; 3], Mat3)> {
    stresses.iter().map(Stress::principal).collect()
}

/// A grain's misfit between measured and reconstructed stress: `‖σ_meas − σ_rec‖_F`
/// divided by the grain's measurement std (× √(number of components)) when known, else by the
/// median measured stress norm. `None` for unmeasured grains.
pub fn grain_misfit(fabric: &Fabric, measured: &GrainStresses, reconstructed: &[Stress]) -> Vec<Option<f64>> {
    let mut norms: Vec<f64> = measured.stress.iter().flatten().map(Stress::norm).collect();
    let med = crate::fabric::median(&mut norms).unwrap_or(1.0).max(f64::MIN_POSITIVE);
    let ncomp = match fabric.dim {
        Dim::Two => 3.0f64,
        Dim::Three => 6.0,
    };
    (0..fabric.grains.len())
        .map(|p| {
            let m = measured.stress[p]?;
            let d = (m.0 - reconstructed[p].0).norm();
            Some(match measured.std[p] {
                Some(sd) => d / (sd * ncomp.sqrt()),
                None => d / med,
            })
        })
        .collect()
}

/// `‖a − b‖_F / ‖b‖_F` over the finite components of `b` (NaN components of an applied stress are
/// unknown and skipped); `None` if nothing is comparable.
pub fn relative_difference(a: &Mat3, b: &Mat3) -> Option<f64> {
    let (mut num, mut den, mut any) = (0.0, 0.0, false);
    for i in 0..3 {
        for j in 0..3 {
            if b[(i, j)].is_finite() {
                num += (a[(i, j)] - b[(i, j)]).powi(2);
                den += b[(i, j)].powi(2);
                any = true;
            }
        }
    }
    (any && den > 0.0).then(|| (num / den).sqrt())
}

/// `m` as a results file stores it: in 2D (`dim` = 2) with its z row and column zeroed (they are
/// not stored, and read back as 0).
pub fn stored_block(m: &Mat3, dim: usize) -> Mat3 {
    let mut b = *m;
    if dim == 2 {
        for k in 0..3 {
            b[(2, k)] = 0.0;
            b[(k, 2)] = 0.0;
        }
    }
    b
}

/// The three relative differences of an increment's macroscopic stresses, [`relative_difference`]
/// of (reconstructed, measured), (reconstructed, applied) and (measured, applied); in 2D (`dim`
/// = 2) over the in-plane block only (the z row and column are not stored). `None` where the
/// first of a pair is not finite, the applied stress unknown, or nothing is comparable.
pub fn macro_differences(measured: &Mat3, reconstructed: &Mat3, applied: Option<&Mat3>, dim: usize) -> [Option<f64>; 3] {
    let block = |m: &Mat3| stored_block(m, dim);
    let (mea, rec) = (block(measured), block(reconstructed));
    let app = applied.map(block);
    let rel = |a: &Mat3, b: &Mat3| {
        if a.iter().all(|v| v.is_finite()) {
            relative_difference(a, b).filter(|v| v.is_finite())
        } else {
            None
        }
    };
    [rel(&rec, &mea), app.as_ref().and_then(|a| rel(&rec, a)), app.as_ref().and_then(|a| rel(&mea, a))]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn macro_differences_in_2d_and_3d() {
        let mea = Mat3::new(-2.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 7.0);
        let rec = Mat3::new(-2.0, 0.0, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0, 0.0);
        let app = Mat3::new(-2.0, f64::NAN, 0.0, f64::NAN, -2.0, 0.0, 0.0, 0.0, 0.0);
        let [rm, ra, ma] = macro_differences(&mea, &rec, Some(&app), 2);
        // In 2D the zz = 7 is not compared: |(0, 1)| / |(2, 1)|, 0, |(0, 1)| / |(2, 2)|.
        assert!((rm.unwrap() - 1.0 / 5f64.sqrt()).abs() < 1e-15);
        assert_eq!(ra, Some(0.0));
        assert!((ma.unwrap() - 1.0 / 8f64.sqrt()).abs() < 1e-15);
        // In 3D it is: |(0, 1, 7)| / |(2, 1, 7)|.
        assert!((macro_differences(&mea, &rec, None, 3)[0].unwrap() - (50.0f64 / 54.0).sqrt()).abs() < 1e-15);
        assert_eq!(macro_differences(&mea, &rec, None, 3)[1], None, "no applied stress");
        let nan = Mat3::from_element(f64::NAN);
        assert_eq!(macro_differences(&nan, &rec, Some(&app), 3)[2], None, "no measured stress");
    }

    #[test]
    fn relative_difference_skips_unknown_components() {
        let b = Mat3::new(2.0, f64::NAN, 0.0, f64::NAN, -1.0, 0.0, 0.0, 0.0, 0.0);
        let a = Mat3::new(2.0, 5.0, 0.0, 5.0, -2.0, 0.0, 0.0, 0.0, 0.0);
        // Only xx, yy (and the zero entries) compare: |(0, −1)| / |(2, −1)| = 1/√5.
        let d = relative_difference(&a, &b).unwrap();
        assert!((d - 1.0 / 5f64.sqrt()).abs() < 1e-15, "{d}");
        assert!(relative_difference(&a, &Mat3::from_element(f64::NAN)).is_none());
    }
}
