//! The campaign manifest, `campaign.toml`: what a loading sequence is made of, in declared units.
//!
//! [`Manifest::read`] parses and validates the manifest (its layout is documented in
//! `docs/manifest.md` and `schemas/campaign.schema.json`) without touching the input files: units
//! are resolved once ([`InputUnits`]) and every quantity converted to SI, paths are made relative
//! to the manifest's directory, the pattern form `[[increments]]` is expanded, and every error
//! names the manifest, the line and the key. Loading the files of an increment is
//! [`super::load`]'s job; `grainforce check` is [`super::check`].

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::constitutive::Material;
use crate::error::{InputError, InputErrorKind};
use crate::fabric::tables::{toml_error, BoundarySpec};
use crate::fabric::{Boundary, Dim};
use crate::solve::{Method, SolveParams};
use crate::strain::matching::{FitParams, FrameTransformSpec, MatchParams};
use crate::strain::{QualityFilter, StrainFormat};
use crate::tensor::{Mat3, Vec3};
use crate::units::{parse_length, ForceUnit, InputUnits, LengthUnit, StressUnit};

// ---------------------------------------------------------------------------------------------
// Output types
// ---------------------------------------------------------------------------------------------

/// A validated campaign manifest, in SI.
#[derive(Debug, Clone)]
pub struct Manifest {
    /// `[campaign] name`.
    pub name: String,
    /// `[campaign] dimensions`.
    pub dim: Dim,
    /// The declared units of every input file.
    pub units: InputUnits,
    /// `[material]`, where given (needed where increments give strains).
    pub material: Option<Material>,
    /// `[[boundary]]`, SI (total forces N, areas m²).
    pub boundaries: Vec<Boundary>,
    /// `[solver]` defaults.
    pub solver: SolverDefaults,
    /// `[diagnostics]`.
    pub diagnostics: DiagnosticsSettings,
    /// `[quality]` filters applied to diffraction grain files.
    pub quality: QualityFilter,
    /// `[matching]`: pairing diffraction grains with CT grains.
    pub matching: MatchingSettings,
    /// `[campaign] strain_std`: default standard deviation of each strain component (—), used
    /// where a strain file gives none.
    pub strain_std: Option<f64>,
    /// `[campaign] thickness`: out-of-plane thickness of a 2D campaign, m.
    pub thickness: Option<f64>,
    /// The increments, in manifest order (explicit `[[increment]]` first, then each pattern).
    pub increments: Vec<IncrementSpec>,
    /// The manifest file.
    pub path: PathBuf,
}

/// Default solver settings of the campaign (`[solver]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverDefaults {
    /// `method` = "lsq" | "equilibrium" | "conic" (with `friction`).
    pub method: Method,
    /// `tikhonov` weight (conic only), 0 by default.
    pub tikhonov: f64,
}

impl Default for SolverDefaults {
    fn default() -> Self {
        SolverDefaults { method: Method::LeastSquares, tikhonov: 0.0 }
    }
}

impl SolverDefaults {
    /// These defaults as solver parameters (the rest as [`SolveParams::default`]).
    pub fn params(&self) -> SolveParams {
        SolveParams { method: self.method, tikhonov: self.tikhonov, ..SolveParams::default() }
    }
}

/// `[diagnostics]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiagnosticsSettings {
    /// Flag grains whose misfit is an outlier.
    pub flag_outliers: bool,
    /// Compute the standard deviation of every contact force component (`contact_force_std`;
    /// `grainforce run --force-std`).
    pub force_std: bool,
    /// Outlier threshold, in robust standard deviations of the misfit: when given, `run` flags by
    /// `FlagRule::MedianMad { k_mad: threshold }`; when absent, by the χ² test at α = 1e-3.
    pub outlier_threshold: Option<f64>,
    /// Relative asymmetry `max|σ_ij − σ_ji| / max|σ_ij|` above which a stress is warned about
    /// (default 1e-3).
    pub symmetry_tolerance: f64,
}

impl Default for DiagnosticsSettings {
    fn default() -> Self {
        DiagnosticsSettings { flag_outliers: false, force_std: false, outlier_threshold: None, symmetry_tolerance: 1e-3 }
    }
}

/// `[matching]`, in SI.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MatchingSettings {
    /// Pairing parameters (tolerance in m).
    pub params: MatchParams,
    /// Whether `tolerance` was given (it is required where increments give strain files).
    pub tolerance_given: bool,
    /// The frame transform from the diffraction sample frame to the CT frame, or `fit`.
    pub frame_transform: Option<FrameTransformSpec>,
    /// Settings of the transform fit (`[matching.fit]`, `max_distance` in m).
    pub fit: FitParams,
}


/// Where an increment's fabric comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum FabricSpec {
    /// `grains.csv` and `contacts.csv`.
    Tables {
        /// The grains table.
        grains: PathBuf,
        /// The contacts table.
        contacts: PathBuf,
    },
    /// `fabric = "….h5"`: the grains and contacts tables in one HDF5 file.
    Hdf5 {
        /// The file.
        path: PathBuf,
    },
    /// A labelled CT volume, to be segmented into a fabric (`labels = …`).
    Volume {
        /// The labelled volume (TIFF or HDF5).
        labels: PathBuf,
        /// The dataset inside an HDF5 volume (`labels_dataset`).
        dataset: Option<String>,
        /// Voxel edge, m.
        voxel_size: f64,
        /// Position of the first voxel's centre, m.
        origin: Vec3,
        /// Remove the curvature ring from the contact areas (`area_correction`, default true;
        /// false for flat-faced grains: see `fabric::volume::VolumeParams`).
        area_correction: bool,
        /// Labels that are platens, not grains, each with the declared boundary it is
        /// (`platens = { 1 = "top" }`), sorted by label.
        platens: Vec<(u32, String)>,
        /// Contacts whose shared voxel faces cover less than this (faces × h², m²) are dropped
        /// as segmentation noise (`min_area`, length_unit²); `None`: none dropped.
        min_area: Option<f64>,
        /// Leave out grains cut by the field of view, with their contacts (`exclude_cut`).
        exclude_cut: bool,
    },
}

/// Where an increment's grain stresses come from.
#[derive(Debug, Clone, PartialEq)]
pub enum StressSpec {
    /// No measured stress (only sensible with prescribed forces).
    None,
    /// `stress = "stress.csv"` (or a `.h5` tables file with a `/stress` group).
    Table(PathBuf),
    /// `strain = "…"` with `strain_format`: a 3DXRD grain file, turned into stresses with the
    /// material and matched to the CT grains.
    Strain {
        /// The grain file.
        path: PathBuf,
        /// Its format.
        format: StrainFormat,
        /// Strain std of this increment (—), overriding the campaign's `strain_std`.
        strain_std: Option<f64>,
    },
}

/// One increment of the manifest, in SI.
#[derive(Debug, Clone, PartialEq)]
pub struct IncrementSpec {
    /// Its id.
    pub id: i64,
    /// The fabric's source.
    pub fabric: FabricSpec,
    /// The stresses' source.
    pub stress: StressSpec,
    /// Specimen volume Ω (m³) for ⟨σ⟩ (Eq. 11); `None`: to be estimated from the boundaries.
    pub volume: Option<f64>,
    /// Applied load from the load cell, N.
    pub applied_load: Option<f64>,
    /// Applied macroscopic stress, Pa.
    pub applied_stress: Option<Mat3>,
    /// Known total boundary forces `(boundary, force on the grains)`, N.
    pub boundary_force: Vec<(String, Vec3)>,
    /// A frame transform for this increment only (overrides `[matching] frame_transform`).
    pub frame_transform: Option<FrameTransformSpec>,
    /// The manifest line of the increment's table (`[[increment]]` or `[[increments]]`).
    pub line: Option<usize>,
    /// The manifest line of each key of the increment, for messages about its files.
    pub key_lines: BTreeMap<String, usize>,
}

impl IncrementSpec {
    /// The manifest line of `key` (or of the increment's table).
    pub fn line_of(&self, key: &str) -> Option<usize> {
        self.key_lines.get(key).copied().or(self.line)
    }
}

// ---------------------------------------------------------------------------------------------
// Raw (as written) structures
// ---------------------------------------------------------------------------------------------

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawManifest {
    campaign: RawCampaign,
    #[serde(default)]
    material: Option<toml::Table>,
    #[serde(default)]
    boundary: Vec<BoundarySpec>,
    #[serde(default)]
    solver: Option<RawSolver>,
    #[serde(default)]
    diagnostics: Option<RawDiagnostics>,
    #[serde(default)]
    quality: Option<RawQuality>,
    #[serde(default)]
    matching: Option<RawMatching>,
    #[serde(default)]
    increment: Vec<RawIncrement>,
    #[serde(default)]
    increments: Vec<RawIncrement>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCampaign {
    name: String,
    dimensions: i64,
    length_unit: Option<String>,
    stress_unit: Option<String>,
    force_unit: Option<String>,
    #[serde(default)]
    strain_std: Option<f64>,
    #[serde(default)]
    thickness: Option<f64>,
    #[serde(default)]
    description: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSolver {
    #[serde(default)]
    method: Option<String>,
    #[serde(default)]
    friction: Option<f64>,
    #[serde(default)]
    tikhonov: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDiagnostics {
    #[serde(default)]
    flag_outliers: Option<bool>,
    #[serde(default)]
    force_std: Option<bool>,
    #[serde(default)]
    outlier_threshold: Option<f64>,
    #[serde(default)]
    symmetry_tolerance: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawQuality {
    #[serde(default)]
    min_completeness: Option<f64>,
    #[serde(default)]
    max_chi2: Option<f64>,
    #[serde(default)]
    min_npks: Option<i64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMatching {
    #[serde(default)]
    tolerance: Option<f64>,
    #[serde(default)]
    use_size: Option<bool>,
    #[serde(default)]
    size_tolerance: Option<f64>,
    #[serde(default)]
    ambiguity_ratio: Option<f64>,
    #[serde(default)]
    drop_ambiguous: Option<bool>,
    #[serde(default)]
    max_component: Option<usize>,
    #[serde(default)]
    frame_transform: Option<FrameTransformSpec>,
    #[serde(default)]
    fit: Option<RawFit>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFit {
    #[serde(default)]
    max_iterations: Option<usize>,
    #[serde(default)]
    outlier_k: Option<f64>,
    #[serde(default)]
    max_distance: Option<f64>,
    #[serde(default)]
    min_inliers: Option<usize>,
    #[serde(default)]
    convergence: Option<f64>,
}

#[derive(Deserialize, Clone)]
#[serde(deny_unknown_fields)]
struct RawIncrement {
    #[serde(default)]
    id: Option<i64>,
    #[serde(default)]
    ids: Option<toml::Value>,
    #[serde(default)]
    grains: Option<String>,
    #[serde(default)]
    contacts: Option<String>,
    #[serde(default)]
    fabric: Option<String>,
    #[serde(default)]
    labels: Option<String>,
    #[serde(default)]
    labels_dataset: Option<String>,
    #[serde(default)]
    voxel_size: Option<toml::Value>,
    #[serde(default)]
    origin: Option<Vec<f64>>,
    #[serde(default)]
    area_correction: Option<bool>,
    #[serde(default)]
    platens: Option<toml::Table>,
    #[serde(default)]
    min_area: Option<toml::Value>,
    #[serde(default)]
    exclude_cut: Option<bool>,
    #[serde(default)]
    stress: Option<String>,
    #[serde(default)]
    strain: Option<String>,
    #[serde(default)]
    strain_format: Option<String>,
    #[serde(default)]
    strain_std: Option<f64>,
    #[serde(default)]
    volume: Option<f64>,
    #[serde(default)]
    applied_load: Option<f64>,
    #[serde(default)]
    applied_stress: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    boundary_force: Option<BTreeMap<String, Vec<f64>>>,
    #[serde(default)]
    frame_transform: Option<FrameTransformSpec>,
}

// ---------------------------------------------------------------------------------------------
// Locating keys in the text
// ---------------------------------------------------------------------------------------------

/// One `[table]` or `[[array]]` section of the manifest text, with the line of each key in it.
#[derive(Debug)]
struct Section {
    name: String,
    header_line: usize,
    keys: Vec<(String, usize)>,
}

/// Finds the line of a key in the manifest text (for validation errors, which serde cannot
/// locate): sections by header, keys by `key =` at the start of a line.
#[derive(Debug)]
struct Locator {
    sections: Vec<Section>,
}

impl Locator {
    fn new(text: &str) -> Locator {
        let mut sections = vec![Section { name: String::new(), header_line: 1, keys: Vec::new() }];
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let t = raw.trim();
            if t.starts_with('[') {
                let inner = t.trim_start_matches('[');
                if let Some(end) = inner.find(']') {
                    let name: String = inner[..end].split('.').map(|s| s.trim().trim_matches('"')).collect::<Vec<_>>().join(".");
                    // Lines of a multi-line array (`[0.0, 1.0],`) are not headers.
                    if !name.is_empty() && name.chars().all(|c| c.is_alphanumeric() || c == '_' || c == '-' || c == '.') {
                        sections.push(Section { name, header_line: line, keys: Vec::new() });
                        continue;
                    }
                }
            }
            let key_end = t.find(|c: char| !(c.is_alphanumeric() || c == '_' || c == '-' || c == '.' || c == '"'));
            if let Some(k) = key_end {
                if k > 0 && t[k..].trim_start().starts_with('=') {
                    let key = t[..k].trim_matches('"').split('.').next().unwrap_or("").to_string();
                    sections.last_mut().expect("one section at least").keys.push((key, line));
                }
            }
        }
        Locator { sections }
    }

    /// The `occurrence`-th section called `name` (0 for a plain table).
    fn section(&self, name: &str, occurrence: usize) -> Option<&Section> {
        self.sections.iter().filter(|s| s.name == name).nth(occurrence)
    }

    /// The line of `key` in the `occurrence`-th section `name`, else the section's header line.
    fn line(&self, name: &str, occurrence: usize, key: &str) -> Option<usize> {
        let s = self.section(name, occurrence)?;
        s.keys.iter().find(|(k, _)| k == key).map(|(_, l)| *l).or(Some(s.header_line))
    }

    /// The keys of the `occurrence`-th section `name` with their lines.
    fn keys(&self, name: &str, occurrence: usize) -> BTreeMap<String, usize> {
        self.section(name, occurrence).map(|s| s.keys.iter().cloned().collect()).unwrap_or_default()
    }
}

// ---------------------------------------------------------------------------------------------
// Reading
// ---------------------------------------------------------------------------------------------

struct Ctx<'a> {
    path: &'a Path,
    loc: Locator,
}

impl Ctx<'_> {
    /// An error at `key` of section `section` (`occurrence` for arrays of tables).
    fn err(&self, kind: InputErrorKind, section: &str, occurrence: usize, key: &str, msg: impl Into<String>) -> InputError {
        let col = if section.is_empty() { key.to_string() } else if key.is_empty() { section.to_string() } else { format!("{section}.{key}") };
        let e = InputError::new(kind, self.path, msg).in_column(col);
        match self.loc.line(section, occurrence, key) {
            Some(l) => e.at_line(l),
            None => e,
        }
    }
}

impl Manifest {
    /// Reads and validates `campaign.toml` (no input file is opened).
    pub fn read(path: &Path) -> Result<Manifest, InputError> {
        let text = std::fs::read_to_string(path).map_err(|e| InputError::io(path, &e))?;
        Self::from_toml(path, &text)
    }

    /// Parses the text of a manifest; `path` names it in messages and its directory is the base
    /// of relative paths.
    pub fn from_toml(path: &Path, text: &str) -> Result<Manifest, InputError> {
        let raw: RawManifest = toml::from_str(text).map_err(|e| toml_error(path, text, &e))?;
        let cx = Ctx { path, loc: Locator::new(text) };
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();

        // [campaign]
        let c = &raw.campaign;
        if c.name.trim().is_empty() {
            return Err(cx.err(InputErrorKind::Value, "campaign", 0, "name", "the campaign name is empty"));
        }
        let dim = usize::try_from(c.dimensions).ok().and_then(Dim::from_n).ok_or_else(|| {
            cx.err(InputErrorKind::Value, "campaign", 0, "dimensions", format!("dimensions = {}: expected 2 or 3", c.dimensions))
        })?;
        let unit_err = |key: &str, msg: String| cx.err(InputErrorKind::Unit, "campaign", 0, key, msg);
        let need = |v: &Option<String>, key: &str, expected: &str| -> Result<String, InputError> {
            v.clone().ok_or_else(|| unit_err(key, format!("{key} is required (units are never guessed): one of {expected}")))
        };
        let length: LengthUnit = need(&c.length_unit, "length_unit", LengthUnit::EXPECTED)?.parse().map_err(|e: crate::units::UnitError| unit_err("length_unit", e.to_string()))?;
        let stress: StressUnit = need(&c.stress_unit, "stress_unit", StressUnit::EXPECTED)?.parse().map_err(|e: crate::units::UnitError| unit_err("stress_unit", e.to_string()))?;
        let force: ForceUnit = need(&c.force_unit, "force_unit", ForceUnit::EXPECTED)?.parse().map_err(|e: crate::units::UnitError| unit_err("force_unit", e.to_string()))?;
        let units = InputUnits { length, stress, force };
        let _ = &c.description;
        let strain_std = match c.strain_std {
            Some(s) if !(s.is_finite() && s > 0.0) => {
                return Err(cx.err(InputErrorKind::Value, "campaign", 0, "strain_std", format!("strain_std = {s}: a standard deviation must be positive")))
            }
            s => s,
        };
        let thickness = match c.thickness {
            None => None,
            Some(_) if dim == Dim::Three => {
                return Err(cx.err(InputErrorKind::Value, "campaign", 0, "thickness", "thickness is the out-of-plane thickness of a 2D campaign; this one has dimensions = 3"))
            }
            Some(t) if !(t.is_finite() && t > 0.0) => {
                return Err(cx.err(InputErrorKind::Physics, "campaign", 0, "thickness", format!("thickness = {t} must be positive")))
            }
            Some(t) => Some(t * units.length()),
        };

        // [material]
        let material = match &raw.material {
            None => None,
            Some(table) => Some(read_material(path, text, table, &cx, c.stress_unit.as_deref())?),
        };

        // [[boundary]]
        let mut boundaries = Vec::with_capacity(raw.boundary.len());
        for (k, b) in raw.boundary.iter().enumerate() {
            let bd = b.to_boundary(dim, &units, path).map_err(|e| {
                let key = e.column.clone().unwrap_or_default();
                let mut e2 = cx.err(e.kind, "boundary", k, &key, e.message.clone());
                e2.column = Some(format!("boundary.{key}"));
                e2
            })?;
            let n = bd.normal.norm();
            if !n.is_finite() || (n - 1.0).abs() > crate::fabric::NORMAL_TOLERANCE {
                return Err(cx.err(InputErrorKind::Physics, "boundary", k, "normal", format!("boundary '{}': normal has length {n}: give the outward unit normal", b.name)));
            }
            if let Some(a) = bd.area {
                if !(a.is_finite() && a > 0.0) {
                    return Err(cx.err(InputErrorKind::Physics, "boundary", k, "area", format!("boundary '{}': area {} must be positive", b.name, b.area.unwrap_or(a))));
                }
            }
            if b.name.trim().is_empty() || b.name.parse::<i64>().is_ok() {
                return Err(cx.err(InputErrorKind::Value, "boundary", k, "name", format!("boundary name '{}' must be non-empty and not a number (it would read as a grain id)", b.name)));
            }
            if boundaries.iter().any(|x: &Boundary| x.name == b.name) {
                return Err(cx.err(InputErrorKind::Duplicate, "boundary", k, "name", format!("boundary '{}' is declared twice", b.name)));
            }
            boundaries.push(Boundary { normal: bd.normal / n, ..bd });
        }

        // [solver]
        let solver = match &raw.solver {
            None => SolverDefaults::default(),
            Some(s) => {
                let e = |key: &str, msg: String| cx.err(InputErrorKind::Value, "solver", 0, key, msg);
                let method = match s.method.as_deref().map(|m| m.trim().to_ascii_lowercase()) {
                    None => "lsq".to_string(),
                    Some(m) => m,
                };
                let method = match method.as_str() {
                    "lsq" | "least-squares" => Method::LeastSquares,
                    "equilibrium" => Method::Equilibrium,
                    "conic" => Method::Conic { friction: s.friction },
                    other => return Err(e("method", format!("unknown method '{other}': expected \"lsq\", \"equilibrium\" or \"conic\""))),
                };
                if let Some(f) = s.friction {
                    if !matches!(method, Method::Conic { .. }) {
                        return Err(e("friction", format!("friction applies to method = \"conic\", not \"{method}\"")));
                    }
                    if !(f.is_finite() && f >= 0.0) {
                        return Err(e("friction", format!("friction = {f}: a Coulomb coefficient is ≥ 0")));
                    }
                }
                let tikhonov = match s.tikhonov {
                    None => 0.0,
                    Some(_) if !matches!(method, Method::Conic { .. }) => return Err(e("tikhonov", "tikhonov applies to method = \"conic\" only".into())),
                    Some(t) if !(t.is_finite() && t >= 0.0) => return Err(e("tikhonov", format!("tikhonov = {t} must be ≥ 0"))),
                    Some(t) => t,
                };
                SolverDefaults { method, tikhonov }
            }
        };

        // [diagnostics]
        let mut diagnostics = DiagnosticsSettings::default();
        if let Some(d) = &raw.diagnostics {
            let e = |key: &str, msg: String| cx.err(InputErrorKind::Value, "diagnostics", 0, key, msg);
            if let Some(f) = d.flag_outliers {
                diagnostics.flag_outliers = f;
            }
            if let Some(f) = d.force_std {
                diagnostics.force_std = f;
            }
            if let Some(t) = d.outlier_threshold {
                if !(t.is_finite() && t > 0.0) {
                    return Err(e("outlier_threshold", format!("outlier_threshold = {t} must be positive")));
                }
                diagnostics.outlier_threshold = Some(t);
            }
            if let Some(t) = d.symmetry_tolerance {
                if !(t.is_finite() && t >= 0.0) {
                    return Err(e("symmetry_tolerance", format!("symmetry_tolerance = {t} must be ≥ 0")));
                }
                diagnostics.symmetry_tolerance = t;
            }
        }

        // [quality]
        let mut quality = QualityFilter::default();
        if let Some(q) = &raw.quality {
            let e = |key: &str, msg: String| cx.err(InputErrorKind::Value, "quality", 0, key, msg);
            if let Some(v) = q.min_completeness {
                if !(0.0..=1.0).contains(&v) {
                    return Err(e("min_completeness", format!("min_completeness = {v}: a fraction between 0 and 1")));
                }
                quality.min_completeness = Some(v);
            }
            if let Some(v) = q.max_chi2 {
                if !(v.is_finite() && v > 0.0) {
                    return Err(e("max_chi2", format!("max_chi2 = {v} must be positive")));
                }
                quality.max_chi2 = Some(v);
            }
            if let Some(v) = q.min_npks {
                quality.min_npks = Some(u64::try_from(v).map_err(|_| e("min_npks", format!("min_npks = {v}: a count is ≥ 0")))?);
            }
        }

        // [matching]
        let mut matching = MatchingSettings::default();
        if let Some(m) = &raw.matching {
            let e = |key: &str, msg: String| cx.err(InputErrorKind::Value, "matching", 0, key, msg);
            let p = &mut matching.params;
            if let Some(t) = m.tolerance {
                if !(t.is_finite() && t > 0.0) {
                    return Err(e("tolerance", format!("tolerance = {t} must be positive (length_unit)")));
                }
                p.tolerance = t * units.length();
                matching.tolerance_given = true;
            }
            if let Some(u) = m.use_size {
                p.use_size = u;
            }
            if let Some(s) = m.size_tolerance {
                if !(s.is_finite() && s > 0.0) {
                    return Err(e("size_tolerance", format!("size_tolerance = {s} must be positive")));
                }
                p.size_tolerance = s;
            }
            if let Some(r) = m.ambiguity_ratio {
                if !(r.is_finite() && r >= 1.0) {
                    return Err(e("ambiguity_ratio", format!("ambiguity_ratio = {r} must be ≥ 1")));
                }
                p.ambiguity_ratio = r;
            }
            if let Some(d) = m.drop_ambiguous {
                p.drop_ambiguous = d;
            }
            if let Some(n) = m.max_component {
                p.max_component = n;
            }
            if let Some(ft) = &m.frame_transform {
                check_transform(ft, &units, &cx, "matching", 0)?;
                matching.frame_transform = Some(ft.clone());
            }
            if let Some(f) = &m.fit {
                let e = |key: &str, msg: String| cx.err(InputErrorKind::Value, "matching.fit", 0, key, msg);
                let fp = &mut matching.fit;
                if let Some(v) = f.max_iterations {
                    fp.max_iterations = v;
                }
                if let Some(v) = f.outlier_k {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(e("outlier_k", format!("outlier_k = {v} must be positive")));
                    }
                    fp.outlier_k = v;
                }
                if let Some(v) = f.max_distance {
                    if v.is_nan() || v <= 0.0 {
                        return Err(e("max_distance", format!("max_distance = {v} must be positive (length_unit)")));
                    }
                    fp.max_distance = v * units.length();
                }
                if let Some(v) = f.min_inliers {
                    fp.min_inliers = v;
                }
                if let Some(v) = f.convergence {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(e("convergence", format!("convergence = {v} must be positive")));
                    }
                    fp.convergence = v;
                }
            }
        }

        // [[increment]] and [[increments]]
        let mut increments = Vec::new();
        let mut seen: HashMap<i64, Option<usize>> = HashMap::new();
        let known: Vec<&str> = boundaries.iter().map(|b| b.name.as_str()).collect();
        for (k, r) in raw.increment.iter().enumerate() {
            let sec = "increment";
            if r.ids.is_some() {
                return Err(cx.err(InputErrorKind::Format, sec, k, "ids", "`ids` belongs in a pattern [[increments]] table; a single [[increment]] takes `id`"));
            }
            let id = r.id.ok_or_else(|| cx.err(InputErrorKind::Format, sec, k, "id", "this [[increment]] has no `id`"))?;
            let spec = increment_spec(r, id, None, &cx, sec, k, &base, dim, &units, &known)?;
            push_unique(&mut increments, &mut seen, spec, &cx, sec, k)?;
        }
        for (k, r) in raw.increments.iter().enumerate() {
            let sec = "increments";
            if r.id.is_some() {
                return Err(cx.err(InputErrorKind::Format, sec, k, "id", "a pattern [[increments]] table takes `ids` (a list or a range such as \"0..99\", both ends included), not `id`"));
            }
            let ids_v = r.ids.as_ref().ok_or_else(|| cx.err(InputErrorKind::Format, sec, k, "ids", "this [[increments]] pattern has no `ids` (a list [0, 5, 10] or a range \"0..99\", both ends included)"))?;
            let ids = parse_ids(ids_v).map_err(|m| cx.err(InputErrorKind::Value, sec, k, "ids", m))?;
            let templated = [&r.grains, &r.contacts, &r.fabric, &r.labels, &r.stress, &r.strain].iter().any(|p| p.as_deref().is_some_and(|s| s.contains("{id")));
            if !templated {
                return Err(cx.err(InputErrorKind::Value, sec, k, "ids", "none of the pattern's paths contains {id} (e.g. grains = \"scan_{id:03}/grains.csv\"): every increment would read the same files"));
            }
            for id in ids {
                let spec = increment_spec(r, id, Some(id), &cx, sec, k, &base, dim, &units, &known)?;
                push_unique(&mut increments, &mut seen, spec, &cx, sec, k)?;
            }
        }
        if increments.is_empty() {
            return Err(InputError::new(InputErrorKind::Format, path, "no increments: add [[increment]] tables (or an [[increments]] pattern)"));
        }

        // Strains need a material, a tolerance and a frame transform.
        for inc in &increments {
            if let StressSpec::Strain { format, .. } = &inc.stress {
                // grainforce's own strain table may be keyed by CT label without positions
                // (paired by id, no tolerance or transform needed): checked when it is read.
                let positions_certain = *format != StrainFormat::Table;
                let at = |msg: String| {
                    let e = InputError::new(InputErrorKind::Format, path, msg).in_column("strain");
                    match inc.line_of("strain") {
                        Some(l) => e.at_line(l),
                        None => e,
                    }
                };
                if material.is_none() {
                    return Err(at(format!("increment {} gives strains: a [material] table is needed to turn them into stresses", inc.id)));
                }
                if positions_certain && !matching.tolerance_given {
                    return Err(at(format!("increment {} gives strains, which are matched to CT grains by position: set [matching] tolerance (length_unit)", inc.id)));
                }
                if positions_certain && inc.frame_transform.is_none() && matching.frame_transform.is_none() {
                    return Err(at(format!(
                        "increment {} gives strains: set [matching] frame_transform (the diffraction → CT transform, a table with rotation and translation, or \"fit\")",
                        inc.id
                    )));
                }
            }
        }

        Ok(Manifest {
            name: c.name.clone(),
            dim,
            units,
            material,
            boundaries,
            solver,
            diagnostics,
            quality,
            matching,
            strain_std,
            thickness,
            increments,
            path: path.to_path_buf(),
        })
    }

    /// The directory relative paths are resolved against.
    pub fn base_dir(&self) -> PathBuf {
        self.path.parent().map(Path::to_path_buf).unwrap_or_default()
    }

    /// The increment with this id.
    pub fn increment(&self, id: i64) -> Option<&IncrementSpec> {
        self.increments.iter().find(|i| i.id == id)
    }
}

fn push_unique(out: &mut Vec<IncrementSpec>, seen: &mut HashMap<i64, Option<usize>>, spec: IncrementSpec, cx: &Ctx, sec: &str, k: usize) -> Result<(), InputError> {
    let key = if sec == "increment" { "id" } else { "ids" };
    if let Some(prev) = seen.insert(spec.id, spec.line_of(key)) {
        let prev = prev.map(|l| format!(" (first on line {l})")).unwrap_or_default();
        return Err(cx.err(InputErrorKind::Duplicate, sec, k, key, format!("increment {} appears twice{prev}: increment ids must be unique", spec.id)));
    }
    out.push(spec);
    Ok(())
}

/// Reads the `[material]` table with [`Material::from_toml`] on the section's own text, so that
/// its messages keep the manifest's line numbers.
fn read_material(path: &Path, text: &str, table: &toml::Table, cx: &Ctx, stress_unit: Option<&str>) -> Result<Material, InputError> {
    if let Some(s) = cx.loc.section("material", 0) {
        let start = s.header_line; // 1-based
        let lines: Vec<&str> = text.lines().collect();
        let end = cx.loc.sections.iter().filter(|x| x.header_line > start).map(|x| x.header_line).min().unwrap_or(lines.len() + 1);
        let section = lines[start - 1..end - 1].join("\n");
        return Material::from_toml_in(path, &section, stress_unit).map_err(|mut e| {
            if let Some(l) = e.line {
                e.line = Some(l + start - 1);
            }
            e.column = Some(format!("material.{}", e.column.unwrap_or_default()).trim_end_matches('.').to_string());
            e
        });
    }
    // An inline `material = { … }`: no section text to keep lines with.
    let mut wrapped = toml::Table::new();
    wrapped.insert("material".into(), toml::Value::Table(table.clone()));
    let t = toml::to_string(&wrapped).map_err(|e| InputError::new(InputErrorKind::Format, path, format!("[material]: {e}")))?;
    Material::from_toml_in(path, &t, stress_unit).map_err(|mut e| {
        e.line = cx.loc.line("", 0, "material");
        e
    })
}

/// Checks a frame transform now (so that a bad rotation is reported at its line, not at load).
fn check_transform(ft: &FrameTransformSpec, units: &InputUnits, cx: &Ctx, sec: &str, k: usize) -> Result<(), InputError> {
    let r = match ft {
        FrameTransformSpec::Given(s) => s.to_transform(units.length()).map(|_| ()),
        FrameTransformSpec::Fit { initial: Some(s) } => s.to_transform_or_identity(units.length()).map(|_| ()),
        FrameTransformSpec::Fit { initial: None } => Ok(()),
    };
    r.map_err(|e| e.to_input_error(cx.path, cx.loc.line(sec, k, "frame_transform"), &format!("{sec}.frame_transform")))
}

/// `ids = [0, 5, 10]`, or a range `"0..99"` or `"0..=99"`, both with the last id included (as a
/// scientist reads "3..10", and as bash's `{3..10}` does: not Rust's half-open `..`), optionally
/// with a step `"0..99:5"`.
pub(crate) fn parse_ids(v: &toml::Value) -> Result<Vec<i64>, String> {
    match v {
        toml::Value::Array(a) => {
            if a.is_empty() {
                return Err("ids = [] lists no increment".into());
            }
            a.iter().map(|x| x.as_integer().ok_or_else(|| format!("ids must be integers, found {x}"))).collect()
        }
        toml::Value::String(s) => {
            let bad = || format!("cannot read the range \"{s}\": expected \"first..last\" (last included; also written \"first..=last\"), optionally with a step, \"0..99:5\"");
            let (range, step) = match s.split_once(':') {
                Some((r, st)) => (r, st.trim().parse::<i64>().map_err(|_| bad())?),
                None => (s.as_str(), 1),
            };
            if step <= 0 {
                return Err(format!("the step of \"{s}\" must be positive"));
            }
            let (a, b) = match range.split_once("..=").or_else(|| range.split_once("..")) {
                Some(ab) => ab,
                None => return Err(bad()),
            };
            let a: i64 = a.trim().parse().map_err(|_| bad())?;
            let last: i64 = b.trim().parse().map_err(|_| bad())?;
            if last < a {
                return Err(format!("the range \"{s}\" is empty"));
            }
            if (last - a) / step > 1_000_000 {
                return Err(format!("the range \"{s}\" has more than a million increments"));
            }
            Ok((a..=last).step_by(step as usize).collect())
        }
        other => Err(format!("ids must be a list of integers or a range string such as \"0..99\" (both ends included), found {other}")),
    }
}

/// Expands `{id}` and `{id:0N}` (zero-padded to N digits) in a path template.
pub fn expand_template(t: &str, id: i64) -> Result<String, String> {
    let mut out = String::with_capacity(t.len() + 8);
    let mut rest = t;
    while let Some(start) = rest.find('{') {
        out.push_str(&rest[..start]);
        let after = &rest[start + 1..];
        let end = after.find('}').ok_or_else(|| format!("unclosed '{{' in \"{t}\""))?;
        let field = &after[..end];
        match field.split_once(':') {
            None if field == "id" => out.push_str(&id.to_string()),
            Some(("id", w)) if w.starts_with('0') && w.len() > 1 && w[1..].chars().all(|c| c.is_ascii_digit()) => {
                let width: usize = w[1..].parse().map_err(|_| format!("bad width '{w}' in \"{t}\""))?;
                out.push_str(&format!("{id:0width$}"));
            }
            _ => return Err(format!("unknown placeholder '{{{field}}}' in \"{t}\": use {{id}} or {{id:03}} (zero-padded to 3 digits)")),
        }
        rest = &after[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
fn increment_spec(
    r: &RawIncrement,
    id: i64,
    pattern: Option<i64>,
    cx: &Ctx,
    sec: &str,
    k: usize,
    base: &Path,
    dim: Dim,
    units: &InputUnits,
    known: &[&str],
) -> Result<IncrementSpec, InputError> {
    let e = |kind: InputErrorKind, key: &str, msg: String| {
        let mut err = cx.err(kind, sec, k, key, msg);
        if pattern.is_some() {
            err.message = format!("increment {id}: {}", err.message);
        }
        err
    };
    let file = |key: &str, v: &Option<String>| -> Result<Option<PathBuf>, InputError> {
        let Some(s) = v else { return Ok(None) };
        if s.trim().is_empty() {
            return Err(e(InputErrorKind::Value, key, format!("{key} is an empty path")));
        }
        let s = match pattern {
            Some(id) => expand_template(s, id).map_err(|m| e(InputErrorKind::Value, key, m))?,
            None => s.clone(),
        };
        Ok(Some(base.join(s)))
    };
    let grains = file("grains", &r.grains)?;
    let contacts = file("contacts", &r.contacts)?;
    let h5 = file("fabric", &r.fabric)?;
    let labels = file("labels", &r.labels)?;
    let fabric = match (grains, contacts, h5, labels) {
        (Some(g), Some(c), None, None) => FabricSpec::Tables { grains: g, contacts: c },
        (None, None, Some(p), None) => {
            let ext = p.extension().map(|x| x.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
            if ext != "h5" && ext != "hdf5" {
                return Err(e(InputErrorKind::Value, "fabric", format!("fabric = \"{}\" must be an HDF5 tables file (.h5); give grains and contacts for CSV tables, or labels for a labelled volume", p.display())));
            }
            FabricSpec::Hdf5 { path: p }
        }
        (None, None, None, Some(l)) => {
            let vs = r.voxel_size.as_ref().ok_or_else(|| e(InputErrorKind::Format, "labels", "a labelled volume needs voxel_size (e.g. \"6.5um\", or a number in length_unit)".into()))?;
            let voxel_size = match vs {
                toml::Value::String(s) => parse_length(s).map_err(|x| e(InputErrorKind::Unit, "voxel_size", x.to_string()))?,
                toml::Value::Float(f) => *f * units.length(),
                toml::Value::Integer(i) => *i as f64 * units.length(),
                other => return Err(e(InputErrorKind::Value, "voxel_size", format!("voxel_size must be a length such as \"6.5um\" or a number in length_unit, found {other}"))),
            };
            if !(voxel_size.is_finite() && voxel_size > 0.0) {
                return Err(e(InputErrorKind::Physics, "voxel_size", format!("voxel_size {voxel_size} m must be positive")));
            }
            let origin = match &r.origin {
                None => Vec3::zeros(),
                Some(o) => vec_of(o, dim, units.length()).map_err(|m| e(InputErrorKind::Value, "origin", m))?,
            };
            let mut platens: Vec<(u32, String)> = Vec::new();
            for (key, v) in r.platens.iter().flatten() {
                let label = key.trim().parse::<u32>().ok().filter(|&l| l > 0).ok_or_else(|| {
                    e(
                        InputErrorKind::Value,
                        "platens",
                        format!("platens: '{key}' is not a label: the keys are the platens' labels in the volume (positive integers), e.g. platens = {{ 1 = \"top\" }}"),
                    )
                })?;
                let name = v.as_str().ok_or_else(|| {
                    e(InputErrorKind::Value, "platens", format!("platens.{key} = {v}: give the name of a declared [[boundary]] as a string, e.g. platens = {{ {key} = \"top\" }}"))
                })?;
                if !known.contains(&name) {
                    return Err(e(
                        InputErrorKind::Reference,
                        "platens",
                        format!(
                            "platens.{key} = \"{name}\": '{name}' is not a declared [[boundary]] (declared: {})",
                            if known.is_empty() { "none".into() } else { known.join(", ") }
                        ),
                    ));
                }
                if let Some((_, other)) = platens.iter().find(|(m, _)| *m == label) {
                    return Err(e(InputErrorKind::Duplicate, "platens", format!("platens: label {label} is given twice ('{other}' and '{name}')")));
                }
                platens.push((label, name.to_string()));
            }
            platens.sort();
            let min_area = match &r.min_area {
                None => None,
                Some(v) => {
                    let a = v.as_float().or_else(|| v.as_integer().map(|i| i as f64)).ok_or_else(|| {
                        e(InputErrorKind::Value, "min_area", format!("min_area = {v}: give an area as a number in length_unit² (the smallest contact kept, as shared voxel faces × voxel_size²)"))
                    })?;
                    if !(a.is_finite() && a >= 0.0) {
                        return Err(e(InputErrorKind::Value, "min_area", format!("min_area = {a} must be ≥ 0 (length_unit²)")));
                    }
                    Some(a * units.area())
                }
            };
            FabricSpec::Volume {
                labels: l,
                dataset: r.labels_dataset.clone(),
                voxel_size,
                origin,
                area_correction: r.area_correction.unwrap_or(true),
                platens,
                min_area,
                exclude_cut: r.exclude_cut.unwrap_or(false),
            }
        }
        (None, None, None, None) => {
            return Err(e(InputErrorKind::Format, "", format!("increment {id} has no fabric: give grains and contacts (tables), fabric (an .h5 tables file) or labels (a labelled volume)")))
        }
        (g, c, h, l) => {
            let given: Vec<&str> = [("grains", g.is_some()), ("contacts", c.is_some()), ("fabric", h.is_some()), ("labels", l.is_some())]
                .iter()
                .filter(|x| x.1)
                .map(|x| x.0)
                .collect();
            let key = given.first().copied().unwrap_or("grains");
            return Err(e(
                InputErrorKind::Format,
                key,
                format!("increment {id} gives {}: give either grains and contacts together, or fabric (.h5), or labels", given.join(" and ")),
            ));
        }
    };
    if !matches!(fabric, FabricSpec::Volume { .. }) {
        for (key, given) in [
            ("labels_dataset", r.labels_dataset.is_some()),
            ("voxel_size", r.voxel_size.is_some()),
            ("origin", r.origin.is_some()),
            ("area_correction", r.area_correction.is_some()),
            ("platens", r.platens.is_some()),
            ("min_area", r.min_area.is_some()),
            ("exclude_cut", r.exclude_cut.is_some()),
        ] {
            if given {
                return Err(e(InputErrorKind::Format, key, format!("{key} is for a labelled volume (labels = …)")));
            }
        }
    }
    let stress = match (file("stress", &r.stress)?, file("strain", &r.strain)?) {
        (Some(_), Some(_)) => return Err(e(InputErrorKind::Format, "strain", "give either stress (a stress table) or strain (a 3DXRD grain file), not both".into())),
        (Some(p), None) => StressSpec::Table(p),
        (None, Some(p)) => {
            let f = r.strain_format.as_deref().ok_or_else(|| e(InputErrorKind::Format, "strain", format!("strain needs strain_format: one of {}", StrainFormat::EXPECTED)))?;
            let format: StrainFormat = f.parse().map_err(|m: String| e(InputErrorKind::Value, "strain_format", m))?;
            if let Some(s) = r.strain_std {
                if !(s.is_finite() && s > 0.0) {
                    return Err(e(InputErrorKind::Value, "strain_std", format!("strain_std = {s} must be positive")));
                }
            }
            StressSpec::Strain { path: p, format, strain_std: r.strain_std }
        }
        (None, None) => StressSpec::None,
    };
    if !matches!(stress, StressSpec::Strain { .. }) {
        for (key, given) in [("strain_format", r.strain_format.is_some()), ("strain_std", r.strain_std.is_some()), ("frame_transform", r.frame_transform.is_some())] {
            if given {
                return Err(e(InputErrorKind::Format, key, format!("{key} is for an increment that gives strain = …")));
            }
        }
    }
    let volume = match r.volume {
        None => None,
        Some(v) if !(v.is_finite() && v > 0.0) => return Err(e(InputErrorKind::Physics, "volume", format!("volume = {v} must be positive (length_unit³)"))),
        Some(v) => Some(v * units.volume()),
    };
    let applied_load = match r.applied_load {
        None => None,
        Some(v) if !v.is_finite() => return Err(e(InputErrorKind::Value, "applied_load", "applied_load is not finite".into())),
        Some(v) => Some(v * units.force()),
    };
    let applied_stress = match &r.applied_stress {
        None => None,
        Some(rows) => {
            let n = dim.n();
            if rows.len() != n || rows.iter().any(|r| r.len() != n) {
                let shape = format!("{}×{}", rows.len(), rows.first().map_or(0, Vec::len));
                return Err(e(InputErrorKind::Value, "applied_stress", format!("applied_stress is {shape}, expected {n}×{n} for a {n}D campaign")));
            }
            let mut m = Mat3::zeros();
            for i in 0..n {
                for j in 0..n {
                    if !rows[i][j].is_finite() {
                        return Err(e(InputErrorKind::Value, "applied_stress", "applied_stress has a non-finite component".into()));
                    }
                    m[(i, j)] = rows[i][j] * units.stress();
                }
            }
            if crate::tensor::asymmetry(&m) > 1e-9 {
                return Err(e(InputErrorKind::Physics, "applied_stress", "applied_stress is not symmetric".into()));
            }
            Some(m)
        }
    };
    let mut boundary_force = Vec::new();
    if let Some(bf) = &r.boundary_force {
        for (name, v) in bf {
            if !known.contains(&name.as_str()) {
                return Err(e(
                    InputErrorKind::Reference,
                    "boundary_force",
                    format!("boundary_force names '{name}', which is not a declared [[boundary]] (declared: {})", if known.is_empty() { "none".into() } else { known.join(", ") }),
                ));
            }
            let f = vec_of(v, dim, units.force()).map_err(|m| e(InputErrorKind::Value, "boundary_force", format!("boundary_force.{name}: {m}")))?;
            boundary_force.push((name.clone(), f));
        }
    }
    if let Some(ft) = &r.frame_transform {
        check_transform(ft, units, cx, sec, k)?;
    }
    Ok(IncrementSpec {
        id,
        fabric,
        stress,
        volume,
        applied_load,
        applied_stress,
        boundary_force,
        frame_transform: r.frame_transform.clone(),
        line: cx.loc.section(sec, k).map(|s| s.header_line),
        key_lines: cx.loc.keys(sec, k),
    })
}

/// A `dim`-vector of finite numbers scaled by `factor`.
fn vec_of(v: &[f64], dim: Dim, factor: f64) -> Result<Vec3, String> {
    if v.len() != dim.n() {
        return Err(format!("{} components, expected {} for a {}D campaign", v.len(), dim.n(), dim.n()));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err("a component is not finite".into());
    }
    Ok(Vec3::new(v[0] * factor, v[1] * factor, if dim == Dim::Three { v[2] * factor } else { 0.0 }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_and_ranges() {
        assert_eq!(expand_template("scan_{id:03}/g.csv", 7).unwrap(), "scan_007/g.csv");
        assert_eq!(expand_template("s{id}_{id:02}", 12).unwrap(), "s12_12");
        assert!(expand_template("s{idx}", 1).is_err());
        assert!(expand_template("s{id", 1).is_err());
        let v = |s: &str| parse_ids(&toml::Value::String(s.into()));
        assert_eq!(v("0..=3").unwrap(), vec![0, 1, 2, 3]);
        assert_eq!(v("0..3").unwrap(), vec![0, 1, 2, 3], "the last id included, as in 0..=3");
        assert_eq!(v("3..10:7").unwrap(), vec![3, 10]);
        assert_eq!(v("4..4").unwrap(), vec![4]);
        assert_eq!(v("0..=10:5").unwrap(), vec![0, 5, 10]);
        assert!(v("3..=1").is_err());
        assert!(v("0-3").is_err());
        assert!(v("0..=3:0").is_err());
    }

    #[test]
    fn locator_finds_keys_in_arrays_of_tables() {
        let t = "[campaign]\nname = \"x\"\n\n[[increment]]\nid = 0\n\n[[increment]]\nid = 1\nvolume = 2\napplied_stress = [\n  [1, 0],\n  [0, 1],\n]\n[matching.fit]\nmax_iterations = 3\n";
        let l = Locator::new(t);
        assert_eq!(l.line("increment", 1, "volume"), Some(9));
        assert_eq!(l.line("increment", 0, "volume"), Some(4));
        assert_eq!(l.line("matching.fit", 0, "max_iterations"), Some(15));
        assert_eq!(l.line("campaign", 0, "name"), Some(2));
    }
}
