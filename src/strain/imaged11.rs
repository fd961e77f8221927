//! ImageD11 grain files: `.map`/`.ubi` text blocks and the HDF5 `*_grains.h5` layout.
//!
//! Text: blocks of `#key value` lines (`#translation: x y z`, `#npks n`, …) followed by `#UBI:` and
//! three rows of three numbers; plain `.ubi` files have only the rows. `UBI = (UB)⁻¹`: its rows
//! are the real-space lattice vectors a, b, c (Å) in the sample frame. HDF5 (ImageD11
//! `grain.write_grain_file_h5`): group `grains`, one subgroup per grain named by its position in
//! the list (`"0"`, `"1"`, …), each with the dataset `ubi` (3×3) and optionally `translation` (3),
//! `npks`, `nuniq` (scalars), `name`, `intensity_info` (strings).
//!
//! Grains are numbered by their order in the file, from 0.

use std::path::Path;

use super::{number, DiffractionGrain, Quality, ReadOptions};
use crate::constitutive::{CrystalFrame, StrainMeasure, UnitCell};
use crate::error::{InputError, InputErrorKind};
use crate::tensor::{sym, Mat3, Vec3};
use crate::units::LengthUnit;

/// The sample-frame strain and the orientation (crystal → sample, Fable frame) of a grain with
/// matrix `ubi` (rows a, b, c in Å, sample frame) relative to the strain-free `cell`.
///
/// With the direct lattices `A = UBIᵀ` (columns a, b, c, sample frame) and `A₀` (the reference
/// cell in the Fable frame, [`UnitCell::direct`]), the lattice deformation gradient is
/// `F = A A₀⁻¹`, mapping crystal to sample components.
/// - Biot, log, Green–Lagrange: the polar decomposition `F = V R` (from the SVD `F = W Σ Zᵀ`:
///   `R = W Zᵀ`, `V = W Σ Wᵀ`) gives the orientation `U = R` and the strain
///   `ε_s = W f(Σ) Wᵀ` ([`StrainMeasure::of_stretch`]).
/// - [`StrainMeasure::Small`] (xfab `ubi_to_u_and_eps`): `U` from the QR decomposition
///   `UB = U B` with positive diagonal of `B`, `F_c = Uᵀ F` (triangular),
///   `ε_c = sym(F_c) − I`, `ε_s = U ε_c Uᵀ`.
///
/// Errors (as text) for a singular or left-handed UBI.
pub fn strain_from_ubi(ubi: &Mat3, cell: &UnitCell, measure: StrainMeasure) -> Result<(Mat3, Mat3), String> {
    let det = ubi.determinant();
    if !(det.is_finite() && det.abs() > 1e-12) {
        return Err(format!("the UBI matrix is singular (det = {det:e})"));
    }
    if det < 0.0 {
        return Err(format!("the UBI matrix is left-handed (det = {det:.6}): ImageD11 grains must have det(UBI) > 0"));
    }
    let a = ubi.transpose();
    let a0 = cell.direct(CrystalFrame::Fable);
    let f = a * a0.try_inverse().ok_or("the reference cell is degenerate")?;
    match measure {
        StrainMeasure::Small => {
            let ub = ubi.try_inverse().ok_or("the UBI matrix is singular")?;
            let qr = ub.qr();
            let (mut q, r) = (qr.q(), qr.r());
            for i in 0..3 {
                if r[(i, i)] < 0.0 {
                    for k in 0..3 {
                        q[(k, i)] = -q[(k, i)];
                    }
                }
            }
            let fc = q.transpose() * f;
            let eps_c = sym(&fc) - Mat3::identity();
            Ok((sym(&(q * eps_c * q.transpose())), q))
        }
        m => {
            let svd = f.svd(true, true);
            let (w, zt) = (svd.u.expect("requested"), svd.v_t.expect("requested"));
            let r = w * zt;
            let v = w * Mat3::from_diagonal(&svd.singular_values) * w.transpose();
            // det F > 0 (checked above), so R is a proper rotation.
            if r.determinant() < 0.0 {
                return Err("the lattice deformation is improper (det F < 0)".into());
            }
            Ok((m.of_stretch(&v), r))
        }
    }
}

fn need_cell(path: &Path, options: &ReadOptions) -> Result<UnitCell, InputError> {
    options.reference_cell.ok_or_else(|| {
        InputError::new(
            InputErrorKind::Format,
            path,
            "ImageD11 grains give UBI matrices: set reference_cell = [a, b, c, α, β, γ] (Å, degrees) in material.toml to compute strains",
        )
    })
}

fn need_unit(path: &Path, options: &ReadOptions) -> Result<f64, InputError> {
    options.length_unit.map(LengthUnit::to_si).ok_or_else(|| {
        InputError::new(
            InputErrorKind::Unit,
            path,
            "ImageD11 translations are in the unit of the geometry's distance: declare the length unit (µm in practice, e.g. --length-unit um)",
        )
    })
}

struct Pending {
    translation: Option<(Vec3, usize)>,
    npks: Option<u64>,
    rows: Vec<[f64; 3]>,
    first_row_line: usize,
    /// The line of this grain's `#UBI:` header, once seen.
    ubi_header: Option<usize>,
}

impl Pending {
    fn new() -> Self {
        Pending { translation: None, npks: None, rows: Vec::new(), first_row_line: 0, ubi_header: None }
    }
}

/// Reads an ImageD11 `.map` or `.ubi` text file (see the module doc). Strains need
/// `options.reference_cell` and are reported in `options.strain_measure`; translations are in
/// `options.length_unit` (required when any grain has one).
pub fn read_imaged11_map(path: &Path, options: &ReadOptions) -> Result<Vec<DiffractionGrain>, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| InputError::io(path, &e))?;
    let cell = need_cell(path, options)?;
    let mut out = Vec::new();
    let mut p = Pending::new();
    let fmt = |line: usize, msg: String| InputError::new(InputErrorKind::Format, path, msg).at_line(line);
    let mut last_line = 0;
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        last_line = line;
        let t = raw.trim();
        if t.is_empty() {
            continue;
        }
        if let Some(h) = t.strip_prefix('#') {
            if !p.rows.is_empty() {
                return Err(fmt(line, format!("UBI matrix started on line {} has only {} of its 3 rows", p.first_row_line, p.rows.len())));
            }
            let h = h.trim_start();
            let (key, rest) = match h.find(|c: char| c.is_whitespace() || c == ':') {
                Some(k) => (&h[..k], h[k..].trim_start_matches(':').trim()),
                None => (h, ""),
            };
            match key {
                "translation" => {
                    // A second grain's header before the first one's UBI: the file lost a matrix.
                    if let Some((_, first)) = p.translation {
                        return Err(fmt(line, format!("a second #translation before the UBI matrix of the grain whose #translation is on line {first}: a grain's UBI is missing (is the file damaged?)")));
                    }
                    let f: Vec<&str> = rest.split_whitespace().collect();
                    if f.len() != 3 {
                        return Err(fmt(line, format!("#translation needs 3 numbers, found {}", f.len())).in_column("translation"));
                    }
                    let mut v = [0.0; 3];
                    for k in 0..3 {
                        v[k] = number(path, line, "translation", f[k])?;
                    }
                    // A translation without a declared unit is reported here, on its line.
                    need_unit(path, options).map_err(|e| e.at_line(line).in_column("translation"))?;
                    p.translation = Some((Vec3::new(v[0], v[1], v[2]), line));
                }
                "npks" => {
                    let n = number(path, line, "npks", rest.split_whitespace().next().unwrap_or(""))?;
                    if n < 0.0 || n.fract() != 0.0 {
                        return Err(InputError::new(InputErrorKind::Value, path, format!("npks '{rest}' is not a count"))
                            .at_line(line)
                            .in_column("npks"));
                    }
                    p.npks = Some(n as u64);
                }
                "UBI" => p.ubi_header = Some(line),
                _ => {} // name, intensity_info, Rod (recomputed), nuniq, …
            }
            continue;
        }
        let f: Vec<&str> = t.split_whitespace().collect();
        if f.len() != 3 {
            return Err(fmt(line, format!("a UBI row has 3 numbers, found {}", f.len())));
        }
        let mut row = [0.0; 3];
        for k in 0..3 {
            row[k] = number(path, line, &format!("UBI[{},{}]", p.rows.len(), k), f[k])?;
        }
        if p.rows.is_empty() {
            p.first_row_line = line;
        }
        p.rows.push(row);
        if p.rows.len() == 3 {
            let r = &p.rows;
            let ubi = Mat3::new(r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2]);
            let id = out.len() as i64;
            let grain = make_grain(path, id, p.first_row_line, &ubi, p.translation.map(|t| t.0), p.npks, &cell, options)?;
            out.push(grain);
            p = Pending::new();
        }
    }
    if !p.rows.is_empty() {
        return Err(fmt(last_line, format!("the file ends inside the UBI matrix started on line {} ({} of 3 rows)", p.first_row_line, p.rows.len())));
    }
    // A grain's header without its matrix: the file was cut short (the last grain would be lost).
    if let Some(l) = p.ubi_header.or(p.translation.map(|t| t.1)) {
        return Err(fmt(last_line, format!("the file ends after the header of a grain (line {l}) without its UBI matrix: is it cut short?")));
    }
    if out.is_empty() {
        return Err(InputError::new(InputErrorKind::Format, path, "no UBI matrix found: is this an ImageD11 .map/.ubi file?"));
    }
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
fn make_grain(
    path: &Path,
    id: i64,
    line: usize,
    ubi: &Mat3,
    translation: Option<Vec3>,
    npks: Option<u64>,
    cell: &UnitCell,
    options: &ReadOptions,
) -> Result<DiffractionGrain, InputError> {
    let (strain, u) = strain_from_ubi(ubi, cell, options.strain_measure).map_err(|m| {
        let e = InputError::new(InputErrorKind::Physics, path, format!("grain {id}: {m}")).in_column("UBI");
        if line > 0 {
            e.at_line(line)
        } else {
            e
        }
    })?;
    let (position, position_known) = match translation {
        Some(t) => (t * need_unit(path, options)?, true),
        None => (Vec3::zeros(), false),
    };
    Ok(DiffractionGrain {
        id,
        position,
        position_known,
        size: None,
        strain,
        orientation: Some(u),
        frame: Some(CrystalFrame::Fable),
        strain_std: None,
        quality: Quality { completeness: None, chi2: None, npks },
        line,
    })
}

/// Reads ImageD11's HDF5 grain file (`grains/<n>/ubi`, optional `translation` and `npks`), as
/// [`read_imaged11_map`]. Errors name the dataset.
pub fn read_imaged11_h5(path: &Path, options: &ReadOptions) -> Result<Vec<DiffractionGrain>, InputError> {
    let cell = need_cell(path, options)?;
    let h5err = |ds: &str, msg: String| InputError::new(InputErrorKind::Format, path, msg).in_column(ds);
    // A damaged file can crash or hang libhdf5: read it in a child process first.
    crate::probe::check_hdf5_input(path)?;
    let file = hdf5_metno::File::open(path).map_err(|e| InputError::new(InputErrorKind::Io, path, format!("cannot open as HDF5: {e}")))?;
    let group = file
        .group("grains")
        .map_err(|e| h5err("grains", format!("no group 'grains' (ImageD11 write_grain_file_h5 layout): {e}")))?;
    let names = group.member_names().map_err(|e| h5err("grains", format!("cannot list the grains: {e}")))?;
    let mut numbered = Vec::with_capacity(names.len());
    for n in names {
        let k: i64 = n.parse().map_err(|_| h5err(&format!("grains/{n}"), format!("grain group '{n}' is not named by its index (0, 1, …)")))?;
        numbered.push((k, n));
    }
    numbered.sort();
    let mut out = Vec::with_capacity(numbered.len());
    for (k, n) in numbered {
        let g = group.group(&n).map_err(|e| h5err(&format!("grains/{n}"), format!("not a group: {e}")))?;
        let ds_name = format!("grains/{n}/ubi");
        let ds = g.dataset("ubi").map_err(|e| h5err(&ds_name, format!("missing dataset: {e}")))?;
        let shape = ds.shape();
        if shape != [3, 3] {
            return Err(h5err(&ds_name, format!("shape {shape:?}, expected [3, 3]")));
        }
        let v: Vec<f64> = ds.read_raw().map_err(|e| h5err(&ds_name, format!("cannot read as numbers: {e}")))?;
        if v.iter().any(|x| !x.is_finite()) {
            return Err(InputError::new(InputErrorKind::Value, path, "UBI has a NaN or infinite value").in_column(ds_name));
        }
        let ubi = Mat3::from_row_slice(&v);
        let translation = if g.link_exists("translation") {
            let tn = format!("grains/{n}/translation");
            let t: Vec<f64> = g
                .dataset("translation")
                .and_then(|d| d.read_raw())
                .map_err(|e| h5err(&tn, format!("cannot read: {e}")))?;
            if t.len() != 3 || t.iter().any(|x| !x.is_finite()) {
                return Err(InputError::new(InputErrorKind::Value, path, format!("expected 3 finite numbers, found {t:?}")).in_column(tn));
            }
            Some(Vec3::new(t[0], t[1], t[2]))
        } else {
            None
        };
        let npks = if g.link_exists("npks") {
            let nn = format!("grains/{n}/npks");
            let d = g.dataset("npks").map_err(|e| h5err(&nn, format!("cannot read: {e}")))?;
            // ImageD11's own write_grain_file_h5 stores npks as it read it from a .map: as the
            // text "322\n" (a variable-length string); other writers store a number.
            let text = || -> Option<String> {
                d.read_scalar::<hdf5_metno::types::VarLenUnicode>()
                    .map(|s| s.as_str().to_string())
                    .or_else(|_| d.read_scalar::<hdf5_metno::types::VarLenAscii>().map(|s| s.as_str().to_string()))
                    .ok()
            };
            let val: f64 = match d.read_scalar::<i64>() {
                Ok(i) => i as f64,
                Err(_) => match d.read_scalar::<f64>() {
                    Ok(v) => v,
                    Err(e) => match text() {
                        Some(t) => t.trim().parse::<f64>().map_err(|_| InputError::new(InputErrorKind::Value, path, format!("npks '{}' is not a count", t.trim())).in_column(nn.clone()))?,
                        None => return Err(h5err(&nn, format!("not a number: {e}"))),
                    },
                },
            };
            if !(val >= 0.0 && val.fract() == 0.0) {
                return Err(InputError::new(InputErrorKind::Value, path, format!("npks {val} is not a count")).in_column(nn));
            }
            Some(val as u64)
        } else {
            None
        };
        out.push(make_grain(path, k, 0, &ubi, translation, npks, &cell, options).map_err(|e| e.in_column(ds_name.clone()))?);
    }
    if out.is_empty() {
        return Err(h5err("grains", "the group 'grains' is empty".into()));
    }
    Ok(out)
}
