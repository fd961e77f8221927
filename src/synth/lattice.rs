//! Lattices of equal grains whose contact forces are known in closed form.

use super::{assemble, box_walls, grain_volume, param, GeoContact, Side, SynthError, Synthetic};
use crate::fabric::Dim;
use crate::tensor::Vec3;

/// `nx × ny` equal discs of diameter `D` in a square array touching smooth walls (the paper's
/// example 5.2 geometry), frictionless, under the box stress `diag(sxx, syy)` (Pa, tension
/// positive): every horizontal contact carries the normal force `fn = −sxx D t` and every vertical
/// one `fn = −syy D t` (the wall stress times the cell face `D t`). Each disc's Eq. 5 stress is
/// then `diag(sxx, syy) · D² t / V_p = (4/π) diag(sxx, syy)`.
pub fn square_lattice_2d(nx: usize, ny: usize, diameter: f64, thickness: f64, sxx: f64, syy: f64) -> Result<Synthetic, SynthError> {
    if nx == 0 || ny == 0 {
        return Err(param("nx, ny", format!("{nx} × {ny}: both must be ≥ 1")));
    }
    if !(diameter > 0.0 && thickness > 0.0 && diameter.is_finite() && thickness.is_finite()) {
        return Err(param("diameter, thickness", "must be positive"));
    }
    lattice(Dim::Two, [nx, ny, 1], diameter, thickness, [sxx, syy, 0.0])
}

/// `nx × ny × nz` equal spheres of diameter `D` in a simple cubic array touching smooth walls,
/// frictionless, under `diag(stress)` (Pa): a contact along axis i carries `fn = −σ_ii D²`. Each
/// sphere's Eq. 5 stress is `diag(stress) · D³ / V_p = (6/π) diag(stress)`.
pub fn simple_cubic_3d(nx: usize, ny: usize, nz: usize, diameter: f64, stress: [f64; 3]) -> Result<Synthetic, SynthError> {
    if nx == 0 || ny == 0 || nz == 0 {
        return Err(param("nx, ny, nz", format!("{nx} × {ny} × {nz}: all must be ≥ 1")));
    }
    if !(diameter > 0.0 && diameter.is_finite()) {
        return Err(param("diameter", "must be positive"));
    }
    lattice(Dim::Three, [nx, ny, nz], diameter, 1.0, stress)
}

fn lattice(dim: Dim, n: [usize; 3], d: f64, thickness: f64, s: [f64; 3]) -> Result<Synthetic, SynthError> {
    let nd = dim.n();
    if !s.iter().all(|v| v.is_finite()) {
        return Err(param("stress", "must be finite"));
    }
    let idx = |i: usize, j: usize, k: usize| (k * n[1] + j) * n[0] + i;
    let total = n[0] * n[1] * n[2];
    let mut centres = vec![Vec3::zeros(); total];
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                let mut c = Vec3::new((i as f64 + 0.5) * d, (j as f64 + 0.5) * d, 0.0);
                if nd == 3 {
                    c.z = (k as f64 + 0.5) * d;
                }
                centres[idx(i, j, k)] = c;
            }
        }
    }
    let lo = Vec3::zeros();
    let mut hi = Vec3::new(n[0] as f64 * d, n[1] as f64 * d, 0.0);
    if nd == 3 {
        hi.z = n[2] as f64 * d;
    }
    let walls = box_walls(dim, &lo, &hi, thickness);
    // Contact face of one cell: D t (2D) or D² (3D).
    let face = if nd == 2 { d * thickness } else { d * d };
    let mut contacts = Vec::new();
    let mut forces = Vec::new();
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                let a = idx(i, j, k);
                let ijk = [i, j, k];
                for axis in 0..nd {
                    let mut e = Vec3::zeros();
                    e[axis] = 1.0;
                    // fn = −σ_ii · face; the force on a is −fn n.
                    let f_n = -s[axis] * face;
                    if ijk[axis] == 0 {
                        contacts.push(GeoContact { a, b: Side::Wall(2 * axis), point: centres[a] - e * (d / 2.0), normal: -e });
                        forces.push(e * f_n);
                    }
                    if ijk[axis] + 1 < n[axis] {
                        let mut nb = ijk;
                        nb[axis] += 1;
                        contacts.push(GeoContact { a, b: Side::Grain(idx(nb[0], nb[1], nb[2])), point: centres[a] + e * (d / 2.0), normal: e });
                    } else {
                        contacts.push(GeoContact { a, b: Side::Wall(2 * axis + 1), point: centres[a] + e * (d / 2.0), normal: e });
                    }
                    forces.push(-e * f_n);
                }
            }
        }
    }
    let volumes = vec![grain_volume(dim, d / 2.0, thickness); total];
    assemble(dim, &centres, &volumes, &contacts, &walls, forces, lo, hi, thickness)
}
