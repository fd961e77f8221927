//! HEXRD `grains.out` (the `fit-grains` output).
//!
//! 21 whitespace-separated numbers per grain; `#` lines are the header (its names contain
//! spaces, so columns are by position). Columns: 0 id, 1 completeness, 2 χ², 3–5 `exp_map_c`
//! (rotation vector, rad, crystal → sample), 6–8 `t_vec_c` (centroid, sample frame, mm),
//! 9–14 `inv(V_s)` (diagonal, then [1,2], [0,2], [0,1] multiplied by √2), 15–20 `ln(V_s)` (log
//! strain, sample frame, diagonal then [1,2], [0,2], [0,1] as plain tensor components).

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
