//! grainforce's own `strain.csv`, and the `stress.csv`/`strain.csv` written by `grainforce stress`.
//!
//! `strain.csv`: `grain,exx,eyy,ezz,eyz,exz,exy` (tensor shear; 2D: `grain,exx,eyy,exy`), optional
//! `x,y,z` (2D: `x,y`; declared length unit), `std`, and in 3D the orientation `u11..u33`
//! (crystal → sample, row-major). Written form: `grain,x,y,z,exx,eyy,ezz,eyz,exz,exy[,std][,u11..u33]`
//! and `grain,x,y,z,sxx,syy,szz,syz,sxz,sxy[,std]` (m, Pa).

use std::io::Write;
use std::path::Path;

use super::{nearest_rotation, DiffractionGrain, Quality, StressTable};
use crate::error::{InputError, InputErrorKind};
use crate::fabric::tables::Table;
use crate::fabric::Dim;
use crate::output::atomic::{write_atomic, WriteError};
use crate::tensor::{sym_from_voigt, voigt_of_sym, Mat3, Vec3};
use crate::units::InputUnits;

const U: [&str; 9] = ["u11", "u12", "u13", "u21", "u22", "u23", "u31", "u32", "u33"];

/// Reads `strain.csv` with positions in `units.length`.
pub fn read_strain_table(path: &Path, dim: Dim, units: &InputUnits) -> Result<Vec<DiffractionGrain>, InputError> {
    read_table_with(path, dim, Some(units.length()))
}

/// As [`read_strain_table`]; `length` is the factor to m, required only if the table has positions.
pub(crate) fn read_table_with(path: &Path, dim: Dim, length: Option<f64>) -> Result<Vec<DiffractionGrain>, InputError> {
    let (required, mut optional): (&[&str], Vec<&str>) = match dim {
        Dim::Three => (&["grain", "exx", "eyy", "ezz", "eyz", "exz", "exy"], vec!["x", "y", "z", "std"]),
        Dim::Two => (&["grain", "exx", "eyy", "exy"], vec!["x", "y", "std"]),
    };
    if dim == Dim::Three {
        optional.extend(U);
    }
    let table = Table::read(path, required, &optional)?;
    let pos_cols: &[&str] = if dim == Dim::Three { &["x", "y", "z"] } else { &["x", "y"] };
    let has_pos = pos_cols.iter().filter(|c| table.has(c)).count();
    if has_pos != 0 && has_pos != pos_cols.len() {
        return Err(InputError::new(InputErrorKind::Format, path, format!("positions need all of the columns {}", pos_cols.join(","))).at_line(1));
    }
    let has_u = U.iter().filter(|c| table.has(c)).count();
    if has_u != 0 && has_u != 9 {
        return Err(InputError::new(InputErrorKind::Format, path, "an orientation needs all nine columns u11..u33").at_line(1));
    }
    let length = if has_pos > 0 {
        Some(length.ok_or_else(|| {
            InputError::new(InputErrorKind::Unit, path, "the table has positions x,y,z: declare their length unit (e.g. --length-unit um)")
        })?)
    } else {
        None
    };
    let mut out = Vec::with_capacity(table.len());
    let mut seen = std::collections::HashMap::new();
    for row in table.rows() {
        let id = row.i64("grain")?;
        if let Some(prev) = seen.insert(id, row.line()) {
            return Err(row.error(InputErrorKind::Duplicate, "grain", format!("grain {id} appears twice (first on line {prev})")));
        }
        let strain = match dim {
            Dim::Three => sym_from_voigt([
                row.f64("exx")?,
                row.f64("eyy")?,
                row.f64("ezz")?,
                row.f64("eyz")?,
                row.f64("exz")?,
                row.f64("exy")?,
            ]),
            Dim::Two => sym_from_voigt([row.f64("exx")?, row.f64("eyy")?, 0.0, 0.0, 0.0, row.f64("exy")?]),
        };
        let (position, position_known) = match length {
            Some(f) => {
                let mut v = [0.0; 3];
                let mut given = 0;
                for (k, c) in pos_cols.iter().enumerate() {
                    if let Some(x) = row.opt_f64(c)? {
                        v[k] = x;
                        given += 1;
                    }
                }
                if given == 0 {
                    (Vec3::zeros(), false) // position left empty: unknown for this grain
                } else if given == pos_cols.len() {
                    (Vec3::new(v[0], v[1], v[2]) * f, true)
                } else {
                    return Err(row.error(InputErrorKind::Value, pos_cols[0], format!("give all of {} or none", pos_cols.join(","))));
                }
            }
            None => (Vec3::zeros(), false),
        };
        let strain_std = row.opt_f64("std")?;
        if let Some(s) = strain_std {
            if s < 0.0 {
                return Err(row.error(InputErrorKind::Physics, "std", format!("a standard deviation cannot be negative: {s}")));
            }
        }
        let orientation = if has_u == 9 {
            let mut v = [0.0; 9];
            for k in 0..9 {
                v[k] = row.f64(U[k])?;
            }
            let u = Mat3::from_row_slice(&v);
            let dev = (u.transpose() * u - Mat3::identity()).amax();
            if dev > 1e-4 || u.determinant() < 0.0 {
                return Err(row.error(
                    InputErrorKind::Physics,
                    "u11",
                    format!("u11..u33 is not a rotation (‖UᵀU − I‖ = {dev:.2e}, det = {:.6})", u.determinant()),
                ));
            }
            Some(nearest_rotation(&u))
        } else {
            None
        };
        out.push(DiffractionGrain {
            id,
            position,
            position_known,
            size: None,
            strain,
            orientation,
            frame: None,
            strain_std,
            quality: Quality::default(),
            line: row.line(),
        });
    }
    Ok(out)
}

fn header(w: &mut dyn Write, t: &StressTable, what: &str) -> std::io::Result<()> {
    writeln!(w, "# {what} of the diffraction grains of {}", t.source.display())?;
    writeln!(w, "# material: {}", t.material)?;
    writeln!(w, "# units: m (positions, sample frame), Pa; tension positive; tensor shear components")?;
    if !t.rejected.is_empty() {
        writeln!(w, "# rejected by the quality filters: {}", t.rejected.len())?;
        for (id, why) in &t.rejected {
            writeln!(w, "#   grain {id}: {why}")?;
        }
    }
    Ok(())
}

fn position(w: &mut dyn Write, g: &DiffractionGrain) -> std::io::Result<()> {
    if g.position_known {
        write!(w, "{},{},{},{}", g.id, g.position.x, g.position.y, g.position.z)
    } else {
        write!(w, "{},,,", g.id)
    }
}

/// Writes `stress.csv`: `grain,x,y,z,sxx,syy,szz,syz,sxz,sxy[,std]` (m, Pa, sample frame),
/// atomically. Unknown positions are left empty.
pub fn write_stress_table(path: &Path, table: &StressTable) -> Result<(), WriteError> {
    let has_std = table.rows.iter().any(|r| r.stress_std.is_some());
    write_atomic(path, |w| {
        header(w, table, "stresses")?;
        writeln!(w, "grain,x,y,z,sxx,syy,szz,syz,sxz,sxy{}", if has_std { ",std" } else { "" })?;
        for r in &table.rows {
            position(w, &r.grain)?;
            for v in r.stress.voigt() {
                write!(w, ",{v}")?;
            }
            if has_std {
                match r.stress_std {
                    Some(s) => write!(w, ",{s}")?,
                    None => write!(w, ",")?,
                }
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

/// Writes `strain.csv` for the grains of `table`: `grain,x,y,z,exx,eyy,ezz,eyz,exz,exy[,std]`
/// plus `u11..u33` when every grain has an orientation (in its source frame), atomically; it reads
/// back with [`read_strain_table`] (length unit m).
pub fn write_strain_table(path: &Path, table: &StressTable) -> Result<(), WriteError> {
    let grains: Vec<&DiffractionGrain> = table.rows.iter().map(|r| &r.grain).collect();
    let has_std = grains.iter().any(|g| g.strain_std.is_some());
    let has_u = !grains.is_empty() && grains.iter().all(|g| g.orientation.is_some());
    write_atomic(path, |w| {
        header(w, table, "strains")?;
        if has_u {
            let frames: Vec<String> = grains.iter().map(|g| g.frame.map_or("unstated".to_string(), |f| f.to_string())).collect();
            let mut f = frames.clone();
            f.dedup();
            writeln!(w, "# u11..u33: orientation, crystal -> sample, row-major; crystal frame: {}", f.join(", "))?;
        }
        write!(w, "grain,x,y,z,exx,eyy,ezz,eyz,exz,exy")?;
        if has_std {
            write!(w, ",std")?;
        }
        if has_u {
            write!(w, ",{}", U.join(","))?;
        }
        writeln!(w)?;
        for g in &grains {
            position(w, g)?;
            for v in voigt_of_sym(&g.strain) {
                write!(w, ",{v}")?;
            }
            if has_std {
                match g.strain_std {
                    Some(s) => write!(w, ",{s}")?,
                    None => write!(w, ",")?,
                }
            }
            if has_u {
                let u = g.orientation.expect("checked");
                for i in 0..3 {
                    for j in 0..3 {
                        write!(w, ",{}", u[(i, j)])?;
                    }
                }
            }
            writeln!(w)?;
        }
        Ok(())
    })
}
