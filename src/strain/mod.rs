//! Per-grain elastic strains and orientations from 3D X-ray diffraction (HEXRD, ImageD11, MIDAS).
//!
//! Every reader returns [`DiffractionGrain`]s in one convention: position in m (sample frame),
//! strain in the sample frame with tensor shears, tension positive, orientation `U` mapping
//! crystal to sample components (`x_s = U x_c`) in the crystal frame of its source
//! ([`DiffractionGrain::frame`]). Grains failing the quality filters of [`ReadOptions`] are
//! returned apart, with the reason ([`ReadOutcome::rejected`]).
//!
//! | format | file | position | strain | orientation |
//! |---|---|---|---|---|
//! | [`StrainFormat::Hexrd`] | `grains.out` | `t_vec_c`, always mm | `ln(V_s)` (converted to the requested measure) | `exp_map_c`, HEXRD frame |
//! | [`StrainFormat::Imaged11`] | `.map`/`.ubi` text, `*_grains.h5` | `translation`, declared unit | from UBI and the reference cell | Fable frame |
//! | [`StrainFormat::Midas`] | `Grains.csv` | `X Y Z`, always µm | `eKen11..33` × 10⁻⁶ (lab frame) | `O11..O33` |
//! | [`StrainFormat::Table`] | `strain.csv` | optional `x,y,z`, declared unit | `exx..exy` | optional `u11..u33` |

pub mod hexrd;
mod imaged11;
pub mod matching;
mod midas;
mod table;

pub use hexrd::read_hexrd;
pub use imaged11::{read_imaged11_h5, read_imaged11_map, strain_from_ubi};
pub use midas::read_midas;
pub use table::{read_strain_table, write_strain_table, write_stress_table};

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::constitutive::{CrystalFrame, Material, StrainMeasure, UnitCell};
use crate::error::{InputError, InputErrorKind};
use crate::fabric::Dim;
use crate::tensor::{Mat3, Stress, Vec3};
use crate::units::LengthUnit;

/// Fit quality reported by the indexing software, where it gives it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Quality {
    /// Fraction of predicted reflections found (HEXRD completeness, MIDAS Confidence), 0–1.
    pub completeness: Option<f64>,
    /// χ² of the grain fit (HEXRD).
    pub chi2: Option<f64>,
    /// Number of indexed peaks (ImageD11 `npks`).
    pub npks: Option<u64>,
}

/// One grain measured by diffraction.
#[derive(Debug, Clone, PartialEq)]
pub struct DiffractionGrain {
    /// The id in the source file (HEXRD/MIDAS/table id; ImageD11: order in the file, from 0).
    pub id: i64,
    /// Centre of mass, m, sample frame (zero when [`DiffractionGrain::position_known`] is false).
    pub position: Vec3,
    /// Whether the source gave a position (a `strain.csv` without `x,y,z` does not).
    pub position_known: bool,
    /// Equivalent radius, m, where the source gives one (MIDAS `GrainRadius`): for matching with
    /// `[matching] use_size`.
    pub size: Option<f64>,
    /// Elastic strain, sample frame, tensor shear, tension positive.
    pub strain: Mat3,
    /// Orientation `U`, crystal → sample (`x_sample = U x_crystal`), where known.
    pub orientation: Option<Mat3>,
    /// The crystal Cartesian frame of [`DiffractionGrain::orientation`]; `None` when the source
    /// does not say (tables, MIDAS): it is then taken to be the material's.
    pub frame: Option<CrystalFrame>,
    /// Standard deviation of each strain component, where known.
    pub strain_std: Option<f64>,
    /// Fit quality.
    pub quality: Quality,
    /// The 1-based line of the record in its file (0 for HDF5 input).
    pub line: usize,
}

/// The supported grain-file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StrainFormat {
    /// HEXRD `grains.out`.
    Hexrd,
    /// ImageD11 `.map`/`.ubi` (text) or `*_grains.h5` (chosen by the `.h5`/`.hdf5` extension).
    Imaged11,
    /// MIDAS `Grains.csv`.
    Midas,
    /// grainforce's own `strain.csv`.
    Table,
}

impl StrainFormat {
    /// The accepted names.
    pub const EXPECTED: &'static str = "hexrd, imaged11, midas, table";
}

impl FromStr for StrainFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "hexrd" => Ok(StrainFormat::Hexrd),
            "imaged11" | "image-d11" | "fable" => Ok(StrainFormat::Imaged11),
            "midas" => Ok(StrainFormat::Midas),
            "table" | "csv" => Ok(StrainFormat::Table),
            other => Err(format!("unknown strain format '{other}': expected one of {}", StrainFormat::EXPECTED)),
        }
    }
}

impl fmt::Display for StrainFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            StrainFormat::Hexrd => "hexrd",
            StrainFormat::Imaged11 => "imaged11",
            StrainFormat::Midas => "midas",
            StrainFormat::Table => "table",
        })
    }
}

/// Quality filters; a grain failing any is rejected with the reason.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QualityFilter {
    /// Reject grains with completeness below this.
    pub min_completeness: Option<f64>,
    /// Reject grains with χ² above this.
    pub max_chi2: Option<f64>,
    /// Reject grains with fewer peaks than this.
    pub min_npks: Option<u64>,
}

/// What the readers need beyond the file.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadOptions {
    /// The declared length unit of positions: used by ImageD11 (translations) and tables; HEXRD
    /// (always mm) and MIDAS (always µm) ignore it.
    pub length_unit: Option<LengthUnit>,
    /// The strain-free cell, needed to turn ImageD11 UBIs into strains.
    pub reference_cell: Option<UnitCell>,
    /// The strain measure to report (HEXRD's log strain is converted; MIDAS and table strains are
    /// taken as given).
    pub strain_measure: StrainMeasure,
    /// Quality filters.
    pub filter: QualityFilter,
    /// 2D or 3D (tables only).
    pub dim: Dim,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            length_unit: None,
            reference_cell: None,
            strain_measure: StrainMeasure::Biot,
            filter: QualityFilter::default(),
            dim: Dim::Three,
        }
    }
}

impl ReadOptions {
    /// Options with the material's reference cell and strain measure.
    pub fn for_material(material: &Material) -> ReadOptions {
        ReadOptions {
            reference_cell: material.reference_cell,
            strain_measure: material.strain_measure,
            ..ReadOptions::default()
        }
    }
}

/// The grains read, and those rejected by the quality filters.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReadOutcome {
    /// Accepted grains, in file order.
    pub grains: Vec<DiffractionGrain>,
    /// `(id, reason)` of each rejected grain, in file order.
    pub rejected: Vec<(i64, String)>,
}

/// Reads `path` in `format` and applies the quality filters.
pub fn read_strain(path: &Path, format: StrainFormat, options: &ReadOptions) -> Result<ReadOutcome, InputError> {
    let grains = match format {
        StrainFormat::Hexrd => read_hexrd(path, options)?,
        StrainFormat::Imaged11 => {
            let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
            if ext == "h5" || ext == "hdf5" {
                read_imaged11_h5(path, options)?
            } else {
                read_imaged11_map(path, options)?
            }
        }
        StrainFormat::Midas => read_midas(path, options)?,
        StrainFormat::Table => table::read_table_with(path, options.dim, options.length_unit.map(LengthUnit::to_si))?,
    };
    check_positions(path, &grains)?;
    apply_filter(path, grains, &options.filter)
}

/// Refuses a diffraction grain whose centre of mass lies beyond the fabric's coordinate bound
/// ([`crate::fabric::MAX_COORDINATE`]): such a position is a unit or column error, and would
/// otherwise only be left unmatched.
fn check_positions(path: &Path, grains: &[DiffractionGrain]) -> Result<(), InputError> {
    const AXES: [&str; 3] = ["x", "y", "z"];
    for g in grains.iter().filter(|g| g.position_known) {
        if let Some(k) = (0..3).find(|&k| !(g.position[k].abs() <= crate::fabric::MAX_COORDINATE)) {
            let e = InputError::new(
                InputErrorKind::Physics,
                path,
                format!(
                    "diffraction grain {}: its position {} is {:e} m, beyond ±{:e} m: check the file's length unit and its position columns",
                    g.id,
                    AXES[k],
                    g.position[k],
                    crate::fabric::MAX_COORDINATE
                ),
            );
            // HDF5 records have no line (0).
            return Err(if g.line > 0 { e.at_line(g.line) } else { e });
        }
    }
    Ok(())
}

/// Splits `grains` into accepted and rejected by `filter`. A filter on a quantity the file does
/// not give at all is an error (it would otherwise silently pass every grain).
pub fn apply_filter(path: &Path, grains: Vec<DiffractionGrain>, filter: &QualityFilter) -> Result<ReadOutcome, InputError> {
    let absent = |name: &str, what: &str| {
        InputError::new(
            InputErrorKind::Format,
            path,
            format!("the quality filter {name} is set but this file gives no {what} for any grain: remove the filter"),
        )
    };
    if !grains.is_empty() {
        if filter.min_completeness.is_some() && grains.iter().all(|g| g.quality.completeness.is_none()) {
            return Err(absent("min_completeness", "completeness"));
        }
        if filter.max_chi2.is_some() && grains.iter().all(|g| g.quality.chi2.is_none()) {
            return Err(absent("max_chi2", "chi²"));
        }
        if filter.min_npks.is_some() && grains.iter().all(|g| g.quality.npks.is_none()) {
            return Err(absent("min_npks", "npks"));
        }
    }
    let mut out = ReadOutcome::default();
    for g in grains {
        let q = g.quality;
        let reason = match (filter.min_completeness, q.completeness) {
            (Some(min), Some(c)) if c < min => Some(format!("completeness {c} < {min}")),
            _ => None,
        }
        .or(match (filter.max_chi2, q.chi2) {
            (Some(max), Some(c)) if c > max => Some(format!("chi2 {c} > {max}")),
            _ => None,
        })
        .or(match (filter.min_npks, q.npks) {
            (Some(min), Some(n)) if n < min => Some(format!("npks {n} < {min}")),
            _ => None,
        });
        match reason {
            Some(r) => out.rejected.push((g.id, r)),
            None => out.grains.push(g),
        }
    }
    Ok(out)
}

/// One row of the `stress` command's output.
#[derive(Debug, Clone, PartialEq)]
pub struct StressRow {
    /// The diffraction grain.
    pub grain: DiffractionGrain,
    /// Its stress, Pa, sample frame.
    pub stress: Stress,
    /// Standard deviation of each stress component (Pa), from the strain std.
    pub stress_std: Option<f64>,
}

/// Stresses of every accepted grain of a file.
#[derive(Debug, Clone, PartialEq)]
pub struct StressTable {
    /// The file read.
    pub source: PathBuf,
    /// One row per accepted grain, in file order.
    pub rows: Vec<StressRow>,
    /// Grains rejected by the quality filters, with the reason.
    pub rejected: Vec<(i64, String)>,
    /// A description of the material, for the output header.
    pub material: String,
}

/// Reads `input` and computes each grain's stress with `material` (orientations converted to the
/// material's crystal frame): the library side of `grainforce stress`.
pub fn stress_table(input: &Path, format: StrainFormat, material: &Material, options: &ReadOptions) -> Result<StressTable, InputError> {
    let outcome = read_strain(input, format, options)?;
    let mut rows = Vec::with_capacity(outcome.grains.len());
    for g in outcome.grains {
        let located = |msg: String| {
            let e = InputError::new(InputErrorKind::Physics, input, msg);
            if g.line > 0 {
                e.at_line(g.line)
            } else {
                e
            }
        };
        let u = match &g.orientation {
            Some(u) if material.is_anisotropic() => {
                Some(material.orientation_in_material_frame(u, g.frame).map_err(|e| located(e.to_string()))?)
            }
            _ => None,
        };
        let stress = material.stress_of_grain(g.id, &g.strain, u.as_ref()).map_err(|e| located(e.to_string()))?;
        let stress_std = g.strain_std.map(|s| material.stress_std(s, u.as_ref()));
        let mut g = g;
        if let Some(u) = u {
            // Keep the orientation the stress was computed with (the material's frame).
            g.orientation = Some(u);
            g.frame = Some(material.frame);
        }
        rows.push(StressRow { grain: g, stress, stress_std });
    }
    let material = match (material.preset, material.symmetry()) {
        (Some(p), _) => format!("preset {p}"),
        (None, Some(s)) => format!("{s} crystal, stiffness in the {} frame", material.frame),
        (None, None) => "isotropic".to_string(),
    };
    Ok(StressTable { source: input.to_path_buf(), rows, rejected: outcome.rejected, material })
}

/// The rotation nearest to `m` (polar factor `W Zᵀ` of the SVD `m = W Σ Zᵀ`): orientations printed
/// with 6 decimals are orthogonal only to ~1e-6 and are cleaned once, here.
/// A matrix already orthogonal to 1e-14 is returned unchanged, so that tables round-trip exactly.
pub fn nearest_rotation(m: &Mat3) -> Mat3 {
    if (m.transpose() * m - Mat3::identity()).amax() < 1e-14 {
        return *m;
    }
    let svd = m.svd(true, true);
    svd.u.expect("requested") * svd.v_t.expect("requested")
}

/// Parses a finite number from `text`, or an error naming file, line and column.
pub(crate) fn number(path: &Path, line: usize, column: &str, text: &str) -> Result<f64, InputError> {
    let v: f64 = text.parse().map_err(|_| {
        InputError::new(InputErrorKind::Value, path, format!("'{text}' is not a number")).at_line(line).in_column(column)
    })?;
    if !v.is_finite() {
        return Err(InputError::new(InputErrorKind::Value, path, format!("'{text}' is not finite: NaN and infinity are not accepted"))
            .at_line(line)
            .in_column(column));
    }
    Ok(v)
}

/// Parses an integer id (also accepting an integral float such as `3.0`).
pub(crate) fn integer(path: &Path, line: usize, column: &str, text: &str) -> Result<i64, InputError> {
    if let Ok(v) = text.parse::<i64>() {
        return Ok(v);
    }
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v.fract() == 0.0 && v.abs() < 9e15 => Ok(v as i64),
        _ => Err(InputError::new(InputErrorKind::Value, path, format!("'{text}' is not an integer id")).at_line(line).in_column(column)),
    }
}

#[cfg(test)]
mod tests;
