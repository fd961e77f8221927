//! Strain to stress: Hooke's law, isotropic or with crystal anisotropy.
//!
//! A [`Material`] holds a [`Stiffness`] (6×6 Voigt, Pa) in a declared Cartesian crystal frame
//! ([`CrystalFrame`]: HEXRD's a ∥ x1 or Fable's a* ∥ x1). The stress of a grain whose strain `ε_s`
//! is measured in the sample frame and whose orientation `U` maps crystal to sample components
//! (`x_s = U x_c`) is
//!
//! ```text
//! ε_c = Uᵀ ε_s U,    σ_c = C : ε_c,    σ_s = U σ_c Uᵀ
//! ```
//!
//! with engineering shears only inside the 6×6 product ([`Stiffness::stress`]). When the grain's
//! orientation is given in the other crystal frame it is first converted with
//! [`UnitCell::frame_rotation`] (30° about c for hexagonal and trigonal crystals), see
//! [`Material::orientation_in_material_frame`].
//!
//! `material.toml` (the manifest's `[material]` table on its own) is documented in
//! `docs/materials.md` and `schemas/material.schema.json`.

mod lattice;
mod stiffness;

pub use lattice::{CrystalFrame, UnitCell};
pub use stiffness::{LaueClass, Stiffness, StiffnessError};

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use serde::Deserialize;

use crate::error::{InputError, InputErrorKind};
use crate::fabric::tables::toml_error;
use crate::tensor::{Mat3, Stress};
use crate::units::StressUnit;

/// Which finite-strain measure a reader reports, all Seth–Hill strains of the lattice stretch
/// `V` (left polar decomposition `F = V R` of the lattice deformation gradient, sample frame):
/// `E_m = (V^{2m} − I)/(2m)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum StrainMeasure {
    /// Biot, `m = 1/2`: `V − I` (the default).
    #[default]
    Biot,
    /// Logarithmic (Hencky), `m → 0`: `ln V` (HEXRD's native measure).
    Log,
    /// Green–Lagrange rotated to the sample frame, `m = 1`: `R E Rᵀ = (V² − I)/2`.
    GreenLagrange,
    /// xfab / ImageD11 `ubi_to_u_and_eps` (and its `eps_sig_solver`): the small-strain tensor
    /// `sym(F_c) − I` of the triangular `F_c = Uᵀ F` whose rotation `U` comes from the QR
    /// decomposition of UB (Busing & Levy), not from the polar decomposition. It agrees with Biot
    /// to first order; it is offered to reproduce ImageD11's own tables.
    Small,
}

impl StrainMeasure {
    /// The accepted names.
    pub const EXPECTED: &'static str = "\"biot\" (default), \"log\", \"green-lagrange\", \"small\"";

    /// The name as written in `material.toml`.
    pub fn name(self) -> &'static str {
        match self {
            StrainMeasure::Biot => "biot",
            StrainMeasure::Log => "log",
            StrainMeasure::GreenLagrange => "green-lagrange",
            StrainMeasure::Small => "small",
        }
    }

    /// This measure of the symmetric positive-definite stretch `v` (sample frame), computed from
    /// its eigen-decomposition `v = W diag(λ) Wᵀ`: `W diag(f(λ)) Wᵀ` with `f = λ − 1`, `ln λ` or
    /// `(λ² − 1)/2`. [`StrainMeasure::Small`] of a symmetric stretch equals Biot.
    pub fn of_stretch(self, v: &Mat3) -> Mat3 {
        spectral(v, |l| match self {
            StrainMeasure::Biot | StrainMeasure::Small => l - 1.0,
            StrainMeasure::Log => l.ln(),
            StrainMeasure::GreenLagrange => 0.5 * (l * l - 1.0),
        })
    }

    /// The stretch `V` whose measure is `e` (the inverse of [`StrainMeasure::of_stretch`]).
    pub fn stretch_of(self, e: &Mat3) -> Mat3 {
        spectral(e, |x| match self {
            StrainMeasure::Biot | StrainMeasure::Small => 1.0 + x,
            StrainMeasure::Log => x.exp(),
            StrainMeasure::GreenLagrange => (1.0 + 2.0 * x).max(0.0).sqrt(),
        })
    }
}

impl fmt::Display for StrainMeasure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for StrainMeasure {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "biot" => Ok(StrainMeasure::Biot),
            "log" | "hencky" | "logarithmic" => Ok(StrainMeasure::Log),
            "green-lagrange" | "green_lagrange" | "green" => Ok(StrainMeasure::GreenLagrange),
            "small" | "xfab" => Ok(StrainMeasure::Small),
            other => Err(format!("unknown strain measure '{other}': expected {}", StrainMeasure::EXPECTED)),
        }
    }
}

/// `f(S) = W diag(f(λ_i)) Wᵀ` for the symmetric part `S = W diag(λ) Wᵀ` of `m`, exactly symmetric.
pub fn spectral(m: &Mat3, f: impl Fn(f64) -> f64) -> Mat3 {
    let e = nalgebra::SymmetricEigen::new(crate::tensor::sym(m));
    let d = Mat3::from_diagonal(&e.eigenvalues.map(f));
    // Exactly symmetric (the product is so only to rounding).
    crate::tensor::sym(&(e.eigenvectors * d * e.eigenvectors.transpose()))
}

/// Why a stress could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StressError {
    /// An anisotropic material needs the grain's orientation.
    #[error("grain {grain}: the material is anisotropic ({symmetry}) and the grain has no orientation; give u11..u33 in the strain table or use an isotropic material")]
    OrientationRequired {
        /// The grain id (or −1 when not known).
        grain: i64,
        /// The material's Laue class.
        symmetry: LaueClass,
    },
    /// The orientation is not a proper rotation.
    #[error("grain {grain}: the orientation is not a rotation (‖UᵀU − I‖ = {deviation:.2e}, det = {det:.6})")]
    NotARotation {
        /// The grain id.
        grain: i64,
        /// max |UᵀU − I|.
        deviation: f64,
        /// det U.
        det: f64,
    },
    /// Converting between crystal frames needs the cell.
    #[error("the orientation is in the {from} crystal frame and the stiffness in the {to} frame: for a {symmetry} crystal the conversion needs `reference_cell` in material.toml")]
    FrameNeedsCell {
        /// The grain's frame.
        from: CrystalFrame,
        /// The material's frame.
        to: CrystalFrame,
        /// The Laue class.
        symmetry: LaueClass,
    },
}

/// The elastic model of a material.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Model {
    /// Isotropic, from Young's modulus and Poisson's ratio (Pa, —).
    Isotropic {
        /// E, Pa.
        youngs_modulus: f64,
        /// ν.
        poisson_ratio: f64,
    },
    /// A single crystal of this Laue class.
    Crystal(LaueClass),
}

/// A material: its stiffness, the frame that stiffness is written in, and what the grain readers
/// need (reference cell, strain measure).
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    /// The elastic model.
    pub model: Model,
    /// The preset it came from, if any.
    pub preset: Option<&'static str>,
    /// The stiffness (Pa) in [`Material::frame`].
    pub stiffness: Stiffness,
    /// The crystal Cartesian frame of [`Material::stiffness`] and of the orientations it expects.
    pub frame: CrystalFrame,
    /// The strain-free unit cell (needed to read ImageD11 UBIs).
    pub reference_cell: Option<UnitCell>,
    /// The strain measure readers should report.
    pub strain_measure: StrainMeasure,
}

/// A built-in material with its literature source.
#[derive(Debug, Clone, Copy)]
pub struct Preset {
    /// The name used in `material.toml` (`preset = "…"`).
    pub name: &'static str,
    /// Other accepted names.
    pub aliases: &'static [&'static str],
    /// The elastic model.
    pub model: PresetModel,
    /// The frame the constants are written in.
    pub frame: CrystalFrame,
    /// A typical strain-free cell (Å, degrees), where it applies.
    pub cell: Option<[f64; 6]>,
    /// Where the numbers come from, and the conventions they follow.
    pub source: &'static str,
}

/// The constants of a [`Preset`], in GPa.
#[derive(Debug, Clone, Copy)]
pub enum PresetModel {
    /// E (GPa), ν.
    Isotropic(f64, f64),
    /// Laue class and its independent constants (GPa).
    Crystal(LaueClass, &'static [(&'static str, f64)]),
}

/// The built-in materials.
///
/// - `alpha-quartz`: right-handed α-quartz, trigonal 32, Bechmann, *Phys. Rev.* 110, 1060 (1958)
///   (the values tabulated by Ward, 14th Piezoelectric Devices Conf., 1992): c11 = 86.74,
///   c12 = 6.99, c13 = 11.91, c14 = −17.91, c33 = 107.2, c44 = 57.94 GPa. Axes of the IRE 1949
///   standard (x1 ∥ a, the electrical axis; x3 ∥ c), in which c14 < 0 for right-handed quartz:
///   HEXRD frame. Cell a = 4.9134, c = 5.4052 Å (Levien, Prewitt & Weidner 1980).
/// - `alpha-quartz-ieee1978`: the same crystal in the axes of IEEE Std 176-1978, which reverses
///   the sense of x1 (a 180° turn about c), so c14 = +17.91 GPa; HEXRD frame.
/// - `corundum` (`sapphire`, `ruby`): α-Al₂O₃, trigonal 3̄m, Goto, Anderson, Ohno & Yamamoto,
///   *J. Geophys. Res.* 94, 7588 (1989), 296 K: c11 = 497.2, c12 = 162.8, c13 = 115.5,
///   c14 = −21.9, c33 = 500.2, c44 = 146.7 GPa, hexagonal axes with x1 ∥ a (HEXRD frame), sign of
///   c14 as published. Cell a = 4.7589, c = 12.991 Å.
/// - `silicon`: cubic, Hall, *Phys. Rev.* 161, 756 (1967), 298 K: c11 = 165.64, c12 = 63.94,
///   c44 = 79.51 GPa (as recommended by Hopcroft, Nix & Kenny, *J. MEMS* 19, 229 (2010)).
///   Cell a = 5.4310 Å.
/// - `glass`: soda-lime-silica glass (window glass, glass beads), isotropic, E = 72 GPa,
///   ν = 0.23 (Rouxel, *J. Am. Ceram. Soc.* 90, 3019 (2007), Table I, window glass).
pub const PRESETS: &[Preset] = &[
    Preset {
        name: "alpha-quartz",
        aliases: &["quartz"],
        model: PresetModel::Crystal(
            LaueClass::Trigonal,
            &[("c11", 86.74), ("c12", 6.99), ("c13", 11.91), ("c14", -17.91), ("c33", 107.2), ("c44", 57.94)],
        ),
        frame: CrystalFrame::Hexrd,
        cell: Some([4.9134, 4.9134, 5.4052, 90.0, 90.0, 120.0]),
        source: "Bechmann, Phys. Rev. 110, 1060 (1958); IRE 1949 axes (x1 ∥ a), right-handed quartz, c14 < 0",
    },
    Preset {
        name: "alpha-quartz-ieee1978",
        aliases: &[],
        model: PresetModel::Crystal(
            LaueClass::Trigonal,
            &[("c11", 86.74), ("c12", 6.99), ("c13", 11.91), ("c14", 17.91), ("c33", 107.2), ("c44", 57.94)],
        ),
        frame: CrystalFrame::Hexrd,
        cell: Some([4.9134, 4.9134, 5.4052, 90.0, 90.0, 120.0]),
        source: "Bechmann (1958) in IEEE Std 176-1978 axes (x1 reversed), right-handed quartz, c14 > 0",
    },
    Preset {
        name: "corundum",
        aliases: &["sapphire", "ruby"],
        model: PresetModel::Crystal(
            LaueClass::Trigonal,
            &[("c11", 497.2), ("c12", 162.8), ("c13", 115.5), ("c14", -21.9), ("c33", 500.2), ("c44", 146.7)],
        ),
        frame: CrystalFrame::Hexrd,
        cell: Some([4.7589, 4.7589, 12.991, 90.0, 90.0, 120.0]),
        source: "Goto, Anderson, Ohno & Yamamoto, J. Geophys. Res. 94, 7588 (1989), 296 K; x1 ∥ a, c14 as published",
    },
    Preset {
        name: "silicon",
        aliases: &["si"],
        model: PresetModel::Crystal(LaueClass::Cubic, &[("c11", 165.64), ("c12", 63.94), ("c44", 79.51)]),
        frame: CrystalFrame::Hexrd,
        cell: Some([5.4310, 5.4310, 5.4310, 90.0, 90.0, 90.0]),
        source: "Hall, Phys. Rev. 161, 756 (1967), 298 K",
    },
    Preset {
        name: "glass",
        aliases: &["soda-lime-glass"],
        model: PresetModel::Isotropic(72.0, 0.23),
        frame: CrystalFrame::Hexrd,
        cell: None,
        source: "soda-lime-silica window glass, Rouxel, J. Am. Ceram. Soc. 90, 3019 (2007)",
    },
];

impl Preset {
    /// The preset called `name` (or one of its aliases), case-insensitive.
    pub fn find(name: &str) -> Option<&'static Preset> {
        let n = name.trim().to_ascii_lowercase();
        PRESETS.iter().find(|p| p.name == n || p.aliases.contains(&n.as_str()))
    }

    /// The stiffness in Pa, in [`Preset::frame`].
    pub fn stiffness(&self) -> Stiffness {
        match self.model {
            PresetModel::Isotropic(e, nu) => Stiffness::isotropic(e * 1e9, nu).expect("preset constants are valid"),
            PresetModel::Crystal(class, cs) => {
                let m: BTreeMap<String, f64> = cs.iter().map(|(k, v)| (k.to_string(), v * 1e9)).collect();
                Stiffness::from_constants(class, &m).expect("preset constants are valid")
            }
        }
    }

    /// The elastic model (isotropic constants in Pa).
    pub fn model(&self) -> Model {
        match self.model {
            PresetModel::Isotropic(e, nu) => Model::Isotropic { youngs_modulus: e * 1e9, poisson_ratio: nu },
            PresetModel::Crystal(c, _) => Model::Crystal(c),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMaterial {
    model: Option<String>,
    youngs_modulus: Option<f64>,
    poisson_ratio: Option<f64>,
    symmetry: Option<String>,
    stiffness: Option<BTreeMap<String, f64>>,
    preset: Option<String>,
    stress_unit: Option<String>,
    crystal_frame: Option<String>,
    reference_cell: Option<Vec<f64>>,
    strain_measure: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Wrapped {
    material: RawMaterial,
}

/// The 1-based line where `key` is set in TOML `text` (first `key =` at the start of a line).
fn key_line(text: &str, key: &str) -> Option<usize> {
    text.lines().position(|l| {
        let t = l.trim_start();
        t.strip_prefix(key).is_some_and(|rest| rest.trim_start().starts_with('=') || rest.trim_start().starts_with('.'))
    })
    .map(|i| i + 1)
}

impl Material {
    /// An isotropic material (E in Pa).
    pub fn isotropic(youngs_modulus: f64, poisson_ratio: f64) -> Result<Material, StiffnessError> {
        Ok(Material {
            model: Model::Isotropic { youngs_modulus, poisson_ratio },
            preset: None,
            stiffness: Stiffness::isotropic(youngs_modulus, poisson_ratio)?,
            frame: CrystalFrame::Hexrd,
            reference_cell: None,
            strain_measure: StrainMeasure::Biot,
        })
    }

    /// A crystal material from its stiffness (Pa) written in `frame`.
    pub fn crystal(symmetry: LaueClass, stiffness: Stiffness, frame: CrystalFrame) -> Material {
        Material {
            model: Model::Crystal(symmetry),
            preset: None,
            stiffness,
            frame,
            reference_cell: None,
            strain_measure: StrainMeasure::Biot,
        }
    }

    /// The material of a built-in [`Preset`], with its reference cell.
    pub fn preset(name: &str) -> Option<Material> {
        let p = Preset::find(name)?;
        Some(Material {
            model: p.model(),
            preset: Some(p.name),
            stiffness: p.stiffness(),
            frame: p.frame,
            reference_cell: p.cell.map(UnitCell),
            strain_measure: StrainMeasure::Biot,
        })
    }

    /// Reads `material.toml` (keys at the top level, or under a `[material]` header).
    pub fn read(path: &Path) -> Result<Material, InputError> {
        let text = std::fs::read_to_string(path).map_err(|e| InputError::io(path, &e))?;
        Self::from_toml(path, &text)
    }

    /// Parses the text of `material.toml` (`path` is used in messages).
    pub fn from_toml(path: &Path, text: &str) -> Result<Material, InputError> {
        Self::from_toml_in(path, text, None)
    }

    /// As [`Material::from_toml`], with the unit of explicit constants that do not state their own
    /// `stress_unit`: a manifest's `[material]` takes the campaign's `stress_unit` ("of stresses,
    /// stiffnesses and applied_stress"), a `material.toml` on its own has none.
    pub fn from_toml_in(path: &Path, text: &str, default_stress_unit: Option<&str>) -> Result<Material, InputError> {
        let table: toml::Table = toml::from_str(text).map_err(|e| toml_error(path, text, &e))?;
        let mut raw = if table.contains_key("material") {
            toml::from_str::<Wrapped>(text).map_err(|e| toml_error(path, text, &e))?.material
        } else {
            toml::from_str::<RawMaterial>(text).map_err(|e| toml_error(path, text, &e))?
        };
        let own_unit = raw.stress_unit.is_some();
        if !own_unit {
            raw.stress_unit = default_stress_unit.map(str::to_owned);
        }
        Self::from_raw(path, text, raw, own_unit)
    }

    /// `own_unit`: whether `stress_unit` was written in this table (a preset's constants carry their
    /// own unit, so there it only has to be a valid unit).
    fn from_raw(path: &Path, text: &str, raw: RawMaterial, own_unit: bool) -> Result<Material, InputError> {
        let err = |key: &str, msg: String| {
            let e = InputError::new(InputErrorKind::Value, path, msg).in_column(key);
            match key_line(text, key) {
                Some(l) => e.at_line(l),
                None => e,
            }
        };
        let unit = || -> Result<f64, InputError> {
            let u = raw.stress_unit.as_deref().ok_or_else(|| {
                InputError::new(
                    InputErrorKind::Unit,
                    path,
                    format!("stress_unit is required with explicit constants: one of {}", StressUnit::EXPECTED),
                )
                .in_column("stress_unit")
            })?;
            u.parse::<StressUnit>().map(StressUnit::to_si).map_err(|e| {
                let mut e2 = InputError::new(InputErrorKind::Unit, path, e.to_string()).in_column("stress_unit");
                if let Some(l) = key_line(text, "stress_unit") {
                    e2 = e2.at_line(l);
                }
                e2
            })
        };
        let frame = match &raw.crystal_frame {
            Some(f) => Some(f.parse::<CrystalFrame>().map_err(|m| err("crystal_frame", m))?),
            None => None,
        };
        let strain_measure = match &raw.strain_measure {
            Some(s) => s.parse::<StrainMeasure>().map_err(|m| err("strain_measure", m))?,
            None => StrainMeasure::Biot,
        };
        let reference_cell = match &raw.reference_cell {
            Some(v) => {
                let arr: [f64; 6] = v.as_slice().try_into().map_err(|_| {
                    err("reference_cell", format!("expected 6 numbers [a, b, c, α, β, γ] (Å, degrees), found {}", v.len()))
                })?;
                Some(UnitCell::new(arr).map_err(|m| err("reference_cell", m))?)
            }
            None => None,
        };
        let symmetry = match &raw.symmetry {
            Some(s) => Some(s.parse::<LaueClass>().map_err(|m| err("symmetry", m))?),
            None => None,
        };
        let model = raw.model.as_deref().map(|m| m.trim().to_ascii_lowercase());
        let mut mat = if let Some(p) = &raw.preset {
            let preset = Preset::find(p).ok_or_else(|| {
                err(
                    "preset",
                    format!("unknown preset '{p}': expected one of {}", PRESETS.iter().map(|p| p.name).collect::<Vec<_>>().join(", ")),
                )
            })?;
            for (k, given) in [("stiffness", raw.stiffness.is_some()), ("youngs_modulus", raw.youngs_modulus.is_some()), ("poisson_ratio", raw.poisson_ratio.is_some())] {
                if given {
                    return Err(err(k, format!("'{k}' cannot be combined with preset = \"{}\": the preset fixes the constants", preset.name)));
                }
            }
            // The issue's key list has stress_unit beside preset: accepted, checked, and without
            // effect (the preset's constants are stored in Pa).
            if own_unit {
                unit()?;
            }
            let mut m = Material::preset(preset.name).expect("found above");
            match (model.as_deref(), m.model) {
                (None, _) | (Some("isotropic"), Model::Isotropic { .. }) | (Some("crystal"), Model::Crystal(_)) => {}
                (Some(other), _) => {
                    return Err(err(
                        "model",
                        format!("model = \"{other}\" does not match preset \"{}\" (a {} material)", preset.name, match m.model {
                            Model::Isotropic { .. } => "isotropic",
                            Model::Crystal(_) => "crystal",
                        }),
                    ))
                }
            }
            if let (Some(s), Model::Crystal(c)) = (symmetry, m.model) {
                if s != c {
                    return Err(err("symmetry", format!("symmetry = \"{s}\" does not match preset \"{}\" ({c})", preset.name)));
                }
            }
            if let Some(f) = frame {
                if f != m.frame {
                    // Re-express the preset's stiffness in the requested frame.
                    let cell = reference_cell.or(m.reference_cell);
                    let q = frame_rotation(m.symmetry(), cell, m.frame, f).map_err(|e| err("crystal_frame", e.to_string()))?;
                    m.stiffness = m.stiffness.rotated(&q);
                    m.frame = f;
                }
            }
            m
        } else {
            match model.as_deref() {
                Some("isotropic") => {
                    for (k, given) in [("stiffness", raw.stiffness.is_some()), ("symmetry", raw.symmetry.is_some())] {
                        if given {
                            return Err(err(k, format!("'{k}' is for model = \"crystal\"; an isotropic material takes youngs_modulus and poisson_ratio")));
                        }
                    }
                    let e = raw.youngs_modulus.ok_or_else(|| err("model", "model = \"isotropic\" needs youngs_modulus".into()))?;
                    let nu = raw.poisson_ratio.ok_or_else(|| err("model", "model = \"isotropic\" needs poisson_ratio".into()))?;
                    let e = e * unit()?;
                    // Name the key that is out of range (E > 0, −1 < ν < 1/2).
                    let key = if e > 0.0 && e.is_finite() { "poisson_ratio" } else { "youngs_modulus" };
                    Material::isotropic(e, nu).map_err(|x| err(key, x.to_string()))?
                }
                Some("crystal") => {
                    for (k, given) in [("youngs_modulus", raw.youngs_modulus.is_some()), ("poisson_ratio", raw.poisson_ratio.is_some())] {
                        if given {
                            return Err(err(k, format!("'{k}' is for model = \"isotropic\"; a crystal takes symmetry and stiffness")));
                        }
                    }
                    let s = symmetry.ok_or_else(|| err("model", format!("model = \"crystal\" needs symmetry ({}) and stiffness, or a preset", LaueClass::EXPECTED)))?;
                    let cs = raw.stiffness.as_ref().ok_or_else(|| err("symmetry", format!("model = \"crystal\" needs stiffness = {{ … }} with {}", s.constants().0.join(", "))))?;
                    let f = unit()?;
                    let scaled: BTreeMap<String, f64> = cs.iter().map(|(k, v)| (k.to_ascii_lowercase(), v * f)).collect();
                    let c = Stiffness::from_constants(s, &scaled).map_err(|x| err("stiffness", x.to_string()))?;
                    let fr = match frame {
                        Some(fr) => fr,
                        // Hexagonal too: its stiffness is transversely isotropic about c, so the
                        // 30° between the two frames' a axes leaves it unchanged.
                        None if s.orthogonal_axes() || s == LaueClass::Hexagonal => CrystalFrame::Hexrd,
                        None => {
                            return Err(err(
                                "symmetry",
                                format!("a {s} stiffness depends on the Cartesian frame: set crystal_frame = \"hexrd\" (a ∥ x1) or \"fable\" (a* ∥ x1)"),
                            ))
                        }
                    };
                    Material::crystal(s, c, fr)
                }
                Some(other) => return Err(err("model", format!("unknown model '{other}': expected \"isotropic\" or \"crystal\""))),
                None => {
                    return Err(InputError::new(
                        InputErrorKind::Format,
                        path,
                        "missing 'model': set model = \"isotropic\" (youngs_modulus, poisson_ratio) or \"crystal\" (symmetry, stiffness), or give a preset",
                    ))
                }
            }
        };
        if let Some(c) = reference_cell {
            mat.reference_cell = Some(c);
        }
        mat.strain_measure = strain_measure;
        Ok(mat)
    }

    /// The Laue class, `None` for an isotropic material.
    pub fn symmetry(&self) -> Option<LaueClass> {
        match self.model {
            Model::Isotropic { .. } => None,
            Model::Crystal(c) => Some(c),
        }
    }

    /// Whether the stress depends on the orientation.
    pub fn is_anisotropic(&self) -> bool {
        self.symmetry().is_some()
    }

    /// The orientation `U` (crystal → sample) given in crystal frame `from` (or in the material's
    /// frame when `None`) expressed in this material's frame: with `x_to = Q x_from`,
    /// `x_s = U_from x_from = U_from Qᵀ x_to`, so `U_to = U_from Qᵀ`.
    pub fn orientation_in_material_frame(&self, u: &Mat3, from: Option<CrystalFrame>) -> Result<Mat3, StressError> {
        match from {
            Some(f) if f != self.frame => {
                let q = frame_rotation(self.symmetry(), self.reference_cell, f, self.frame)?;
                Ok(u * q.transpose())
            }
            _ => Ok(*u),
        }
    }

    /// Hooke's law for a grain whose strain `strain_sample` is in the sample frame and whose
    /// orientation (crystal → sample, in the material's frame) is `orientation`:
    /// `ε_c = Uᵀ ε_s U`, `σ_c = C : ε_c`, `σ_s = U σ_c Uᵀ`. An isotropic material needs no
    /// orientation (and gives the same stress for any).
    pub fn stress(&self, strain_sample: &Mat3, orientation: Option<&Mat3>) -> Result<Stress, StressError> {
        self.stress_of_grain(-1, strain_sample, orientation)
    }

    /// As [`Material::stress`], naming `grain` in errors.
    pub fn stress_of_grain(&self, grain: i64, strain_sample: &Mat3, orientation: Option<&Mat3>) -> Result<Stress, StressError> {
        let Some(symmetry) = self.symmetry() else {
            return Ok(Stress(self.stiffness.stress(strain_sample)));
        };
        let u = orientation.ok_or(StressError::OrientationRequired { grain, symmetry })?;
        check_rotation(grain, u)?;
        let eps_c = u.transpose() * strain_sample * u;
        let sig_c = self.stiffness.stress(&eps_c);
        Ok(Stress(crate::tensor::sym(&(u * sig_c * u.transpose()))))
    }

    /// The inverse of Hooke's law, `ε_s = U (C⁻¹ : (Uᵀ σ_s U)) Uᵀ`: the sample-frame strain (tensor
    /// shears) that gives `stress_sample` for a grain of orientation `orientation`. Used to write
    /// synthetic diffraction files whose stresses are known. `C` is positive definite (checked when
    /// the material is made), so the 6×6 map is invertible; it is formed column by column from
    /// [`Material::stress`], so whatever convention that uses, this is its exact inverse.
    pub fn strain_of_stress(&self, stress_sample: &Mat3, orientation: Option<&Mat3>) -> Result<Mat3, StressError> {
        let mut m = nalgebra::Matrix6::<f64>::zeros();
        for k in 0..6 {
            let mut e = [0.0; 6];
            e[k] = 1.0;
            let s = self.stress(&crate::tensor::sym_from_voigt(e), orientation)?;
            m.set_column(k, &nalgebra::Vector6::from(crate::tensor::voigt_of_sym(&s.0)));
        }
        let inv = m.try_inverse().expect("a positive definite stiffness is invertible");
        let e = inv * nalgebra::Vector6::from(crate::tensor::voigt_of_sym(stress_sample));
        Ok(crate::tensor::sym_from_voigt([e[0], e[1], e[2], e[3], e[4], e[5]]))
    }

    /// The standard deviation of a stress component from that of each strain component, for a
    /// grain of `orientation` (crystal → sample; ignored for isotropic materials): with the six
    /// tensor strain components independent, each of std `s`, the stress components have the
    /// covariance `s² M Mᵀ` ([`Material::stress_noise_covariance`]); one std for all six (what the
    /// weighting takes) is their RMS, `std_σ = s ‖M‖_F / √6`. (It was `‖C‖ s` until session 18,
    /// `‖C‖` the largest Mandel eigenvalue: a bound 1.3–1.6× the RMS, which made the force stds
    /// and χ² too wide.) An orientation that is not a rotation falls back to that bound.
    pub fn stress_std(&self, strain_std: f64, orientation: Option<&Mat3>) -> f64 {
        match self.stress_noise_covariance(orientation, &Mat3::identity()) {
            Some(c) => strain_std * (c.trace() / 6.0).sqrt(),
            None => self.stiffness.norm() * strain_std,
        }
    }

    /// The covariance of the stress Voigt components (`xx yy zz yz xz xy`, Pa² per unit strain
    /// variance) that Hooke's law gives when the six tensor strain components of the diffraction
    /// (sample) frame are independent with unit std, expressed in the frame `x' = rotation x`:
    /// `Σ = M Mᵀ`, column `k` of `M` the Voigt vector of `R σ(e_k) Rᵀ`, `e_k` the unit tensor
    /// strain of component `k`. The components are correlated (a hydrostatic strain error moves
    /// the three normal stresses together) and unequal (a shear strain error weighs twice in
    /// `σ = C : ε`), so one std for all six would make the χ² of a grain wider-tailed than χ²
    /// (docs/diagnostics.md). `None` if the orientation is not a rotation.
    pub fn stress_noise_covariance(&self, orientation: Option<&Mat3>, rotation: &Mat3) -> Option<nalgebra::Matrix6<f64>> {
        let mut m = nalgebra::Matrix6::<f64>::zeros();
        for k in 0..6 {
            let mut e = [0.0; 6];
            e[k] = 1.0;
            let s = self.stress(&crate::tensor::sym_from_voigt(e), orientation).ok()?;
            let r = rotation * s.0 * rotation.transpose();
            m.set_column(k, &nalgebra::Vector6::from(crate::tensor::voigt_of_sym(&r)));
        }
        Some(m * m.transpose())
    }
}

/// Checks that `u` is a proper rotation to 1e-6.
pub fn check_rotation(grain: i64, u: &Mat3) -> Result<(), StressError> {
    let deviation = (u.transpose() * u - Mat3::identity()).amax();
    let det = u.determinant();
    if deviation > 1e-6 || (det - 1.0).abs() > 1e-6 || !deviation.is_finite() {
        return Err(StressError::NotARotation { grain, deviation, det });
    }
    Ok(())
}

/// The rotation from crystal frame `from` to `to` (`x_to = Q x_from`): from the cell when known,
/// else the identity for orthogonal axes (and isotropic materials) and +30° about c (Fable →
/// HEXRD) for hexagonal and trigonal crystals, which holds for any cell with γ = 120°.
pub fn frame_rotation(
    symmetry: Option<LaueClass>,
    cell: Option<UnitCell>,
    from: CrystalFrame,
    to: CrystalFrame,
) -> Result<Mat3, StressError> {
    if from == to {
        return Ok(Mat3::identity());
    }
    if let Some(c) = cell {
        return Ok(c.frame_rotation(from, to));
    }
    match symmetry {
        None => Ok(Mat3::identity()),
        Some(s) if s.orthogonal_axes() => Ok(Mat3::identity()),
        Some(s) if s.hexagonal_axes() => Ok(UnitCell([1.0, 1.0, 1.6, 90.0, 90.0, 120.0]).frame_rotation(from, to)),
        Some(s) => Err(StressError::FrameNeedsCell { from, to, symmetry: s }),
    }
}

#[cfg(test)]
mod tests;
