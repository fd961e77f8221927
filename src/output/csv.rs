//! The solved forces as a CSV table (`forces.csv`).
//!
//! Columns `contact,grain_a,grain_b,fx,fy,fz,fn,ft` (2D: no `fz`), one row for every input contact
//! in input order, prescribed ones included; SI (N). `f` is the force on `grain_a` from `grain_b`
//! (or the boundary); `fn = −f·n` is positive in compression and `ft = |f − (f·n) n|`; both are
//! empty where the contact has no normal (a boundary contact uses the boundary's normal).

use std::path::Path;

use super::atomic::{write_atomic, WriteError};
use crate::fabric::{Dim, Fabric};
use crate::tensor::Vec3;

/// Normal (positive in compression) and tangential magnitude of `f` for the unit normal `n`.
pub fn normal_tangential(f: &Vec3, n: &Vec3) -> (f64, f64) {
    let fnn = f.dot(n);
    (-fnn, (f - n * fnn).norm())
}

/// Writes `forces.csv`.
pub fn write_forces(path: &Path, fabric: &Fabric, forces: &[Vec3], header_comment: &str) -> Result<(), WriteError> {
    let d3 = fabric.dim == Dim::Three;
    write_atomic(path, |w| {
        for l in header_comment.lines() {
            writeln!(w, "# {l}")?;
        }
        writeln!(w, "# units: N; f = force on grain_a from grain_b (or the boundary); fn > 0 in compression")?;
        writeln!(w, "contact,grain_a,grain_b,fx,fy{},fn,ft", if d3 { ",fz" } else { "" })?;
        for (c, f) in fabric.contacts.iter().zip(forces) {
            write!(w, "{},{},{},{},{}", c.id, fabric.grains[c.a].id, fabric.partner_name(c), f.x, f.y)?;
            if d3 {
                write!(w, ",{}", f.z)?;
            }
            match fabric.normal(c) {
                Some(n) => {
                    let (fnn, ft) = normal_tangential(f, &n);
                    writeln!(w, ",{fnn},{ft}")?;
                }
                None => writeln!(w, ",,")?,
            }
        }
        Ok(())
    })
}
