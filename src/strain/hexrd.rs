//! HEXRD `grains.out` (the `fit-grains` output).
//!
//! 21 whitespace-separated numbers per grain; `#` lines are the header (its names contain
//! spaces, so columns are by position). Columns: 0 id, 1 completeness, 2 χ², 3–5 `exp_map_c`
//! (rotation vector, rad, crystal → sample), 6–8 `t_vec_c` (centroid, sample frame, mm),
//! 9–14 `inv(V_s)` (diagonal, then \[1,2\], \[0,2\], \[0,1\] multiplied by √2), 15–20 `ln(V_s)` (log
//! strain, sample frame, diagonal then \[1,2\], \[0,2\], \[0,1\] as plain tensor components).

use std::path::Path;

use nalgebra::{Rotation3, Vector3};

use super::{integer, number, DiffractionGrain, Quality, ReadOptions};
use crate::constitutive::{CrystalFrame, StrainMeasure};
use crate::error::{InputError, InputErrorKind};
use crate::tensor::{sym_from_voigt, Mat3, Vec3};

/// The column names, for messages.
pub(crate) const COLUMNS: [&str; 21] = [
    "grain ID",
    "completeness",
    "chi^2",
    "exp_map_c[0]",
    "exp_map_c[1]",
    "exp_map_c[2]",
    "t_vec_c[0]",
    "t_vec_c[1]",
    "t_vec_c[2]",
    "inv(V_s)[0,0]",
    "inv(V_s)[1,1]",
    "inv(V_s)[2,2]",
    "inv(V_s)[1,2]*sqrt(2)",
    "inv(V_s)[0,2]*sqrt(2)",
    "inv(V_s)[0,1]*sqrt(2)",
    "ln(V_s)[0,0]",
    "ln(V_s)[1,1]",
    "ln(V_s)[2,2]",
    "ln(V_s)[1,2]",
    "ln(V_s)[0,2]",
    "ln(V_s)[0,1]",
];

/// One parsed row of `grains.out`, with every column.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct HexrdRow {
    pub id: i64,
    pub values: [f64; 21],
    pub line: usize,
}

impl HexrdRow {
    /// `ln V_s` as a symmetric tensor.
    pub fn log_stretch(&self) -> Mat3 {
        let v = &self.values;
        sym_from_voigt([v[15], v[16], v[17], v[18], v[19], v[20]])
    }
    /// `V_s⁻¹` as a symmetric tensor (the off-diagonal columns divided by √2).
    pub fn inv_stretch(&self) -> Mat3 {
        let v = &self.values;
        let r = std::f64::consts::SQRT_2;
        sym_from_voigt([v[9], v[10], v[11], v[12] / r, v[13] / r, v[14] / r])
    }
    /// The orientation `U = exp([ω]×)` of the rotation vector `exp_map_c` (crystal → sample).
    pub fn orientation(&self) -> Mat3 {
        Rotation3::new(Vector3::new(self.values[3], self.values[4], self.values[5])).into_inner()
    }
}

pub(crate) fn parse_rows(path: &Path) -> Result<Vec<HexrdRow>, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| InputError::io(path, &e))?;
    let mut rows = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let t = raw.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = t.split_whitespace().collect();
        if fields.len() != 21 {
            return Err(InputError::new(
                InputErrorKind::Format,
                path,
                format!(
                    "{} numbers where a HEXRD grains.out row has 21 (id, completeness, chi², exp_map_c[3], t_vec_c[3], inv(V_s)[6], ln(V_s)[6])",
                    fields.len()
                ),
            )
            .at_line(line));
        }
        let id = integer(path, line, COLUMNS[0], fields[0])?;
        let mut values = [0.0; 21];
        values[0] = id as f64;
        for k in 1..21 {
            values[k] = number(path, line, COLUMNS[k], fields[k])?;
        }
        rows.push(HexrdRow { id, values, line });
    }
    if rows.is_empty() {
        return Err(InputError::new(InputErrorKind::Format, path, "no grain rows: is this a HEXRD grains.out file?"));
    }
    Ok(rows)
}

/// Reads HEXRD `grains.out`. Positions are converted from mm (HEXRD's unit, whatever
/// `options.length_unit` says); the strain is `ln V_s` converted to `options.strain_measure`
/// through `V = exp(ln V)` ([`StrainMeasure::Small`] is taken as Biot, `V − I`); the orientation
/// is `exp_map_c` in the HEXRD crystal frame (a ∥ x1). Quality: completeness and χ².
pub fn read_hexrd(path: &Path, options: &ReadOptions) -> Result<Vec<DiffractionGrain>, InputError> {
    let rows = parse_rows(path)?;
    let mut out = Vec::with_capacity(rows.len());
    let mut seen = std::collections::HashMap::new();
    for r in rows {
        if let Some(prev) = seen.insert(r.id, r.line) {
            return Err(InputError::new(InputErrorKind::Duplicate, path, format!("grain {} appears twice (first on line {prev})", r.id))
                .at_line(r.line)
                .in_column(COLUMNS[0]));
        }
        let ln_v = r.log_stretch();
        // The two stretch columns are redundant: V⁻¹ = exp(−ln V). A mismatch means shifted or
        // corrupted columns, not a measurement.
        let mismatch = (crate::constitutive::spectral(&ln_v, |x| (-x).exp()) - r.inv_stretch()).amax();
        if mismatch.is_nan() || mismatch >= 1e-6 {
            return Err(InputError::new(
                InputErrorKind::Value,
                path,
                format!("grain {}: inv(V_s) and ln(V_s) disagree by {mismatch:.2e} (they must satisfy inv(V) = exp(-ln V)): are the columns shifted?", r.id),
            )
            .at_line(r.line));
        }
        let strain = match options.strain_measure {
            StrainMeasure::Log => ln_v,
            m => m.of_stretch(&StrainMeasure::Log.stretch_of(&ln_v)),
        };
        let v = &r.values;
        out.push(DiffractionGrain {
            id: r.id,
            position: Vec3::new(v[6], v[7], v[8]) * 1e-3,
            position_known: true,
            size: None,
            strain,
            orientation: Some(r.orientation()),
            frame: Some(CrystalFrame::Hexrd),
            strain_std: None,
            quality: Quality { completeness: Some(v[1]), chi2: Some(v[2]), npks: None },
            line: r.line,
        });
    }
    Ok(out)
}

/// One grain of a `grains.out` to write ([`format_grains_out`]).
#[derive(Debug, Clone, PartialEq)]
pub struct HexrdGrainOut {
    /// Grain id.
    pub id: i64,
    /// Completeness (0–1).
    pub completeness: f64,
    /// χ² of the fit.
    pub chi2: f64,
    /// Orientation U (crystal → sample, HEXRD crystal frame), a rotation.
    pub orientation: Mat3,
    /// Centroid `t_vec_c`, sample frame, **mm**.
    pub position_mm: Vec3,
    /// The left stretch V_s (symmetric, positive definite): `I + ε` for a Biot strain ε.
    pub stretch: Mat3,
}

/// The text of a HEXRD `grains.out` for `grains`, with HEXRD's header line: per grain `ln(V_s)`
/// and `inv(V_s)` (off-diagonals × √2) of the stretch, `exp_map_c` of the orientation, in the
/// column layout that [`read_hexrd`] reads (numbers in shortest round-trip form, so reading
/// gives back the same values).
pub fn format_grains_out(grains: &[HexrdGrainOut]) -> String {
    let mut s = String::from("# ");
    s += &COLUMNS.join("\t");
    s.push('\n');
    let r2 = std::f64::consts::SQRT_2;
    for g in grains {
        let ln_v = crate::constitutive::spectral(&g.stretch, f64::ln);
        let inv_v = crate::constitutive::spectral(&g.stretch, |x| 1.0 / x);
        let w = Rotation3::from_matrix(&g.orientation).scaled_axis();
        let vals = [
            g.completeness,
            g.chi2,
            w.x,
            w.y,
            w.z,
            g.position_mm.x,
            g.position_mm.y,
            g.position_mm.z,
            inv_v[(0, 0)],
            inv_v[(1, 1)],
            inv_v[(2, 2)],
            inv_v[(1, 2)] * r2,
            inv_v[(0, 2)] * r2,
            inv_v[(0, 1)] * r2,
            ln_v[(0, 0)],
            ln_v[(1, 1)],
            ln_v[(2, 2)],
            ln_v[(1, 2)],
            ln_v[(0, 2)],
            ln_v[(0, 1)],
        ];
        s += &g.id.to_string();
        for v in vals {
            s += &format!("\t{v:e}");
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod writer_tests {
    use super::*;
    use crate::constitutive::Material;

    #[test]
    fn written_grains_read_back_with_their_strain_orientation_and_position() {
        let u = Rotation3::new(Vector3::new(0.4, -0.9, 1.3)).into_inner();
        let eps = sym_from_voigt([1.2e-3, -3e-4, 2e-4, 1e-4, -2e-4, 4e-4]);
        let g = HexrdGrainOut { id: 17, completeness: 0.93, chi2: 2e-3, orientation: u, position_mm: Vec3::new(0.1, -0.25, 0.75), stretch: Mat3::identity() + eps };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("grains.out");
        std::fs::write(&p, format_grains_out(&[g])).unwrap();
        let m = Material::preset("alpha-quartz").unwrap();
        let got = read_hexrd(&p, &ReadOptions::for_material(&m)).unwrap();
        assert_eq!(got.len(), 1);
        let d = &got[0];
        assert_eq!(d.id, 17);
        // ln and exp of V round-trip to ~1e-12 relative.
        assert!((d.strain - eps).amax() < 1e-13, "strain {}", (d.strain - eps).amax());
        assert!((d.orientation.unwrap() - u).amax() < 1e-14);
        assert!((d.position - Vec3::new(0.1e-3, -0.25e-3, 0.75e-3)).amax() < 1e-18);
    }
}
