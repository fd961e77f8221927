//! The three tables (`grains`, `contacts`, `stress`) as datasets in one HDF5 file.
//!
//! Layout (one 1-D dataset per column, all of a group the same length; the column names and
//! meanings are those of the CSV tables, see [`super::tables`] and `docs/tables.md`):
//!
//! ```text
//! /                      attributes: format = "grainforce-tables", version = 1,
//!                                    length_unit, stress_unit, force_unit (optional, see below)
//! /grains/{grain (int64), x, y, z, volume}              z only in 3D
//! /contacts/{contact, grain_a, grain_b (int64), boundary (string), x, y, z,
//!            [nx, ny, nz], [area], [fx, fy, fz]}
//! /stress/{grain (int64), sxx, syy, szz, syz, sxz, sxy, [std]}   2D: sxx, syy, sxy; optional group
//! ```
//!
//! `grain_b` is the partner grain's id, or −1 where the partner is a boundary, whose name is then
//! in `boundary` (empty for grain–grain contacts). In the optional float columns NaN means "not
//! given" (the CSV tables' empty field): an unknown prescribed force, no normal, no area, no std.
//! Values are in the declared units; the unit attributes, where present, must agree with the
//! declared ones (a file written by [`write_h5_tables`] is SI and says so). Errors name the file
//! and the dataset path (`grains/volume[3]` for the fourth row).
//!
//! The file `grainforce fabric --format h5` writes ([`crate::fabric::volume::VolumeFabric::write_h5`])
//! is this layout with extra datasets, accepted and not read: `/grains/{radius, cut, voxels,
//! xmin, ymin, zmin, xmax, ymax, zmax, second_moment (n×3×3)}`, `/contacts/{plane_fit, faces}`.
//! The layout that command wrote before (`/grains/label`, `/contacts/id`, `grain_b` as text
//! holding a grain id or a boundary's name, no `boundary`) is read too. A dataset stored through
//! a filter the HDF5 library lacks is reported as such
//! ([`crate::fabric::volume::source::missing_filter`]).

use std::path::Path;

use hdf5_metno::types::{VarLenAscii, VarLenUnicode};
use hdf5_metno::{File, Group};

use super::{Boundary, ContactId, ContactRecord, Dim, Fabric, FabricSources, Grain, GrainId, GrainStresses, PartnerRef};
use crate::error::{InputError, InputErrorKind};
use crate::output::atomic::{finish_atomic, temp_path_for, WriteError};
use crate::tensor::{Stress, Vec3};
use crate::units::InputUnits;

/// The value of the root `format` attribute.
pub const FORMAT: &str = "grainforce-tables";

/// Optional datasets that are not columns but arrays with one row per grain (first dimension
/// the group's length): the second moments `grainforce fabric` writes (n×3×3). Not read.
const ARRAYS: &[&str] = &["second_moment"];

/// Optional datasets of `/grains` that are not read: what `grainforce fabric --format h5`
/// writes beside the table's columns (see `docs/fabric-from-volumes.md`).
const GRAIN_EXTRA: &[&str] = &["radius", "cut", "voxels", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "second_moment"];

/// Whether `path` names an HDF5 file by its extension (`.h5`, `.hdf5`).
pub fn is_h5(path: &Path) -> bool {
    matches!(path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).as_deref(), Some("h5" | "hdf5"))
}

/// One group of columns, checked and read.
struct Columns<'a> {
    path: &'a Path,
    name: &'static str,
    group: Group,
    len: usize,
}

fn open(path: &Path) -> Result<File, InputError> {
    if !path.exists() {
        return Err(InputError::new(InputErrorKind::Io, path, "cannot read: no such file"));
    }
    // A damaged file can crash or hang libhdf5: read it in a child process first.
    crate::probe::check_hdf5_input(path)?;
    File::open(path).map_err(|e| InputError::new(InputErrorKind::Io, path, format!("cannot open as HDF5: {e}")))
}

impl<'a> Columns<'a> {
    fn new(file: &File, path: &'a Path, name: &'static str, required: &[&str], optional: &[&str]) -> Result<Columns<'a>, InputError> {
        let fmt = |col: &str, msg: String| InputError::new(InputErrorKind::Format, path, msg).in_column(col);
        let group = file.group(name).map_err(|_| fmt(name, format!("no group '/{name}' (expected datasets {})", required.join(", "))))?;
        let members = group.member_names().map_err(|e| fmt(name, format!("cannot list: {e}")))?;
        for m in &members {
            if !required.contains(&m.as_str()) && !optional.contains(&m.as_str()) {
                return Err(fmt(
                    &format!("{name}/{m}"),
                    format!("unknown dataset '{m}': expected {}{}", required.join(","), if optional.is_empty() { String::new() } else { format!(" (optional: {})", optional.join(",")) }),
                ));
            }
        }
        let missing: Vec<&str> = required.iter().copied().filter(|c| !members.iter().any(|m| m == c)).collect();
        if !missing.is_empty() {
            return Err(fmt(name, format!("missing dataset{} {} in '/{name}'", if missing.len() > 1 { "s" } else { "" }, missing.join(", "))));
        }
        let mut len = None;
        for m in &members {
            let col = format!("{name}/{m}");
            let ds = group.dataset(m).map_err(|e| fmt(&col, format!("not a dataset: {e}")))?;
            if let Some(msg) = crate::fabric::volume::source::missing_filter(&ds) {
                return Err(InputError::new(InputErrorKind::Format, path, msg).in_column(col));
            }
            let shape = ds.shape();
            if shape.len() != 1 && !(ARRAYS.contains(&m.as_str()) && !shape.is_empty()) {
                return Err(fmt(&col, format!("shape {shape:?}: columns are 1-D datasets")));
            }
            match len {
                None => len = Some((shape[0], m.clone())),
                Some((n, ref first)) if n != shape[0] => {
                    return Err(fmt(&col, format!("{} rows where '{first}' has {n}: the columns of '/{name}' must have the same length", shape[0])));
                }
                _ => {}
            }
        }
        Ok(Columns { path, name, group, len: len.map_or(0, |l| l.0) })
    }

    fn has(&self, col: &str) -> bool {
        self.group.link_exists(col)
    }

    fn col(&self, col: &str) -> String {
        format!("{}/{col}", self.name)
    }

    /// A float column; NaN is accepted only when `nan_ok` (optional columns).
    fn f64s(&self, col: &str, nan_ok: bool) -> Result<Vec<f64>, InputError> {
        let v: Vec<f64> = self
            .group
            .dataset(col)
            .and_then(|d| d.read_raw::<f64>())
            .map_err(|e| InputError::new(InputErrorKind::Format, self.path, format!("cannot read as numbers: {e}")).in_column(self.col(col)))?;
        for (i, x) in v.iter().enumerate() {
            if x.is_infinite() || (x.is_nan() && !nan_ok) {
                return Err(InputError::new(InputErrorKind::Value, self.path, format!("{x} is not finite: NaN and infinity are not accepted here"))
                    .in_column(format!("{}[{i}]", self.col(col))));
            }
        }
        Ok(v)
    }

    /// An optional float column (absent = all NaN).
    fn opt_f64s(&self, col: &str) -> Result<Vec<f64>, InputError> {
        if self.has(col) {
            self.f64s(col, true)
        } else {
            Ok(vec![f64::NAN; self.len])
        }
    }

    fn i64s(&self, col: &str) -> Result<Vec<i64>, InputError> {
        self.group
            .dataset(col)
            .and_then(|d| d.read_raw::<i64>())
            .map_err(|e| InputError::new(InputErrorKind::Format, self.path, format!("cannot read as integers: {e}")).in_column(self.col(col)))
    }

    fn strings(&self, col: &str) -> Result<Vec<String>, InputError> {
        let ds = self.group.dataset(col).map_err(|e| InputError::new(InputErrorKind::Format, self.path, format!("{e}")).in_column(self.col(col)))?;
        if let Ok(v) = ds.read_raw::<VarLenUnicode>() {
            return Ok(v.iter().map(|s| s.as_str().to_string()).collect());
        }
        ds.read_raw::<VarLenAscii>()
            .map(|v| v.iter().map(|s| s.as_str().to_string()).collect())
            .map_err(|e| InputError::new(InputErrorKind::Format, self.path, format!("cannot read as variable-length strings: {e}")).in_column(self.col(col)))
    }
}

/// Checks the unit attributes of the root group against the declared units.
fn check_units(file: &File, path: &Path, units: &InputUnits) -> Result<(), InputError> {
    let names = file.attr_names().unwrap_or_default();
    for (attr, declared) in [("length_unit", units.length.name()), ("stress_unit", units.stress.name()), ("force_unit", units.force.name())] {
        if !names.iter().any(|n| n == attr) {
            continue;
        }
        let a = file.attr(attr).map_err(|e| InputError::new(InputErrorKind::Format, path, format!("{e}")).in_column(format!("@{attr}")))?;
        let v = a
            .read_scalar::<VarLenUnicode>()
            .map(|s| s.as_str().to_string())
            .or_else(|_| a.read_scalar::<VarLenAscii>().map(|s| s.as_str().to_string()))
            .map_err(|e| InputError::new(InputErrorKind::Format, path, format!("not a string: {e}")).in_column(format!("@{attr}")))?;
        let same = match attr {
            "length_unit" => v.parse::<crate::units::LengthUnit>().ok() == Some(units.length),
            "stress_unit" => v.parse::<crate::units::StressUnit>().ok() == Some(units.stress),
            _ => v.parse::<crate::units::ForceUnit>().ok() == Some(units.force),
        };
        if !same {
            return Err(InputError::new(
                InputErrorKind::Unit,
                path,
                format!("the file declares {attr} = \"{v}\" but the manifest declares \"{declared}\": convert the file or declare its unit"),
            )
            .in_column(format!("@{attr}")));
        }
    }
    Ok(())
}

/// The ids of the grains that `/grains/cut` marks (non-zero) as cut by the field of view
/// (`grainforce fabric --format h5` writes it); `None` where the file has no such dataset.
pub fn read_h5_cut(path: &Path) -> Result<Option<Vec<i64>>, InputError> {
    let file = open(path)?;
    let Ok(group) = file.group("grains") else { return Ok(None) };
    if !group.link_exists("cut") {
        return Ok(None);
    }
    let gid = if group.link_exists("grain") { "grain" } else { "label" };
    let g = Columns { path, name: "grains", group, len: 0 };
    let ids = g.i64s(gid)?;
    let cut = g.i64s("cut")?;
    if cut.len() != ids.len() {
        return Err(InputError::new(InputErrorKind::Format, path, format!("{} rows where '{gid}' has {}", cut.len(), ids.len())).in_column("grains/cut"));
    }
    Ok(Some(ids.iter().zip(&cut).filter(|(_, c)| **c != 0).map(|(i, _)| *i).collect()))
}

/// Reads `/grains` and `/contacts` of `path` into a validated fabric with `boundaries`.
pub fn read_h5_fabric(path: &Path, dim: Dim, units: &InputUnits, boundaries: Vec<Boundary>, boundaries_source: &Path) -> Result<Fabric, InputError> {
    let file = open(path)?;
    check_units(&file, path, units)?;
    let d3 = dim == Dim::Three;
    let (l, v, a, f) = (units.length(), units.volume(), units.area(), units.force());

    // The layout `grainforce fabric --format h5` wrote before it wrote this one (`label`, `id`,
    // `grain_b` as text with a boundary's name in it, no `boundary`) is read as well.
    let legacy = |group: &str, old: &str, new: &str| file.group(group).is_ok_and(|g| g.link_exists(old) && !g.link_exists(new));
    let gid = if legacy("grains", "label", "grain") { "label" } else { "grain" };
    let greq: Vec<&str> = if d3 { vec![gid, "x", "y", "z", "volume"] } else { vec![gid, "x", "y", "volume"] };
    let g = Columns::new(&file, path, "grains", &greq, GRAIN_EXTRA)?;
    let ids = g.i64s(gid)?;
    let (x, y) = (g.f64s("x", false)?, g.f64s("y", false)?);
    let z = if d3 { g.f64s("z", false)? } else { vec![0.0; g.len] };
    let vol = g.f64s("volume", false)?;
    let grains: Vec<Grain> =
        (0..g.len).map(|i| Grain { id: GrainId(ids[i]), centroid: Vec3::new(x[i], y[i], z[i]) * l, volume: vol[i] * v }).collect();

    let old_contacts = legacy("contacts", "id", "contact");
    let cid_col = if old_contacts { "id" } else { "contact" };
    let mut creq: Vec<&str> = vec![cid_col, "grain_a", "grain_b"];
    if !old_contacts {
        creq.push("boundary");
    }
    creq.extend(if d3 { &["x", "y", "z"][..] } else { &["x", "y"][..] });
    let copt: &[&str] = if d3 { &["nx", "ny", "nz", "area", "fx", "fy", "fz", "plane_fit", "faces"] } else { &["nx", "ny", "area", "fx", "fy", "plane_fit", "faces"] };
    let c = Columns::new(&file, path, "contacts", &creq, copt)?;
    let cid = c.i64s(cid_col)?;
    let ga = c.i64s("grain_a")?;
    let (gb, bname) = if old_contacts {
        // grain_b as text: a grain id, or a boundary's name.
        let t = c.strings("grain_b")?;
        t.iter().map(|s| s.trim().parse::<i64>().map_or((-1, s.trim().to_string()), |b| (b, String::new()))).unzip()
    } else {
        (c.i64s("grain_b")?, c.strings("boundary")?)
    };
    let (cx, cy) = (c.f64s("x", false)?, c.f64s("y", false)?);
    let cz = if d3 { c.f64s("z", false)? } else { vec![0.0; c.len] };
    let ncols: &[&str] = if d3 { &["nx", "ny", "nz"] } else { &["nx", "ny"] };
    let has_n: Vec<bool> = ncols.iter().map(|n| c.has(n)).collect();
    if has_n.iter().any(|&h| h) && !has_n.iter().all(|&h| h) {
        return Err(InputError::new(InputErrorKind::Format, path, format!("normal datasets must come together: {}", ncols.join(","))).in_column("contacts"));
    }
    let nx = c.opt_f64s("nx")?;
    let ny = c.opt_f64s("ny")?;
    let nz = if d3 { c.opt_f64s("nz")? } else { vec![0.0; c.len] };
    let area = c.opt_f64s("area")?;
    let fx = c.opt_f64s("fx")?;
    let fy = c.opt_f64s("fy")?;
    let fz = if d3 { c.opt_f64s("fz")? } else { vec![f64::NAN; c.len] };
    let opt = |x: f64, s: f64| if x.is_nan() { None } else { Some(x * s) };
    let mut contacts = Vec::with_capacity(c.len);
    for i in 0..c.len {
        let grain_b = match (gb[i], bname[i].trim()) {
            (-1, name) if !name.is_empty() => PartnerRef::Boundary(name.to_string()),
            (b, "") if b >= 0 => PartnerRef::Grain(GrainId(b)),
            (b, name) => {
                return Err(InputError::new(
                    InputErrorKind::Value,
                    path,
                    format!("contact {}: grain_b = {b} with boundary = \"{name}\": give grain_b ≥ 0 and an empty boundary, or grain_b = -1 and the boundary's name", cid[i]),
                )
                .in_column(format!("contacts/grain_b[{i}]")))
            }
        };
        let n = [nx[i], ny[i], nz[i]];
        let normal = if n[..dim.n()].iter().all(|v| v.is_nan()) {
            None
        } else if n[..dim.n()].iter().any(|v| v.is_nan()) {
            return Err(InputError::new(InputErrorKind::Value, path, format!("contact {}: partly NaN normal: give all components or none", cid[i])).in_column(format!("contacts/nx[{i}]")));
        } else {
            Some(Vec3::new(n[0], n[1], if d3 { n[2] } else { 0.0 }))
        };
        contacts.push(ContactRecord {
            id: ContactId(cid[i]),
            grain_a: GrainId(ga[i]),
            grain_b,
            point: Vec3::new(cx[i], cy[i], cz[i]) * l,
            normal,
            area: opt(area[i], a),
            prescribed: [opt(fx[i], f), opt(fy[i], f), opt(fz[i], f)],
            line: None,
        });
    }
    let sources = FabricSources { grains: path.to_path_buf(), contacts: path.to_path_buf(), boundaries: boundaries_source.to_path_buf(), grain_lines: Vec::new() };
    Fabric::new(dim, grains, contacts, boundaries, &sources)
}

/// Whether `path` has a `/stress` group.
pub fn has_h5_stress(path: &Path) -> Result<bool, InputError> {
    Ok(open(path)?.link_exists("stress"))
}

/// Reads `/stress` of `path` aligned with the grains of `fabric` (as [`super::tables::read_stress`]).
pub fn read_h5_stress(path: &Path, fabric: &Fabric, units: &InputUnits) -> Result<GrainStresses, InputError> {
    let file = open(path)?;
    check_units(&file, path, units)?;
    let d3 = fabric.dim == Dim::Three;
    let req: &[&str] = if d3 { &["grain", "sxx", "syy", "szz", "syz", "sxz", "sxy"] } else { &["grain", "sxx", "syy", "sxy"] };
    let t = Columns::new(&file, path, "stress", req, &["std"])?;
    let ids = t.i64s("grain")?;
    let cols: Vec<Vec<f64>> = req[1..].iter().map(|c| t.f64s(c, false)).collect::<Result<_, _>>()?;
    let std = t.opt_f64s("std")?;
    let s = units.stress();
    let mut out = GrainStresses::none(fabric.grains.len());
    let mut seen = vec![None; fabric.grains.len()];
    for i in 0..t.len {
        let id = GrainId(ids[i]);
        let at = |col: &str| format!("stress/{col}[{i}]");
        let gi = fabric.grain_index(id).ok_or_else(|| {
            InputError::new(InputErrorKind::Reference, path, format!("grain {id} is not in the grains table: a stress for a grain without fabric cannot be used")).in_column(at("grain"))
        })?;
        if let Some(prev) = seen[gi] {
            return Err(InputError::new(InputErrorKind::Duplicate, path, format!("grain {id} has a second stress row (first at row {prev})")).in_column(at("grain")));
        }
        seen[gi] = Some(i);
        let v: Vec<f64> = cols.iter().map(|c| c[i] * s).collect();
        if let Some(k) = v.iter().position(|x| !(x.abs() <= crate::fabric::MAX_STRESS)) {
            return Err(InputError::new(InputErrorKind::Physics, path, format!("{:e} Pa, beyond ±{:e} Pa: check the stress unit", v[k], crate::fabric::MAX_STRESS)).in_column(at(req[k + 1])));
        }
        out.stress[gi] = Some(if d3 { Stress::from_voigt([v[0], v[1], v[2], v[3], v[4], v[5]]) } else { Stress::from_voigt_2d([v[0], v[1], v[2]]) });
        if !std[i].is_nan() {
            if std[i] <= 0.0 {
                return Err(InputError::new(InputErrorKind::Value, path, format!("standard deviation {} must be positive", std[i])).in_column(at("std")));
            }
            let sd = std[i] * s;
            if !(crate::fabric::tables::STD_RANGE.0..=crate::fabric::tables::STD_RANGE.1).contains(&sd) {
                let (lo, hi) = crate::fabric::tables::STD_RANGE;
                return Err(InputError::new(InputErrorKind::Physics, path, format!("standard deviation {sd:e} Pa is outside [{lo:e}, {hi:e}] Pa: check the stress unit")).in_column(at("std")));
            }
            out.std[gi] = Some(sd);
        }
    }
    Ok(out)
}

/// Writes the fabric's grains and contacts (and the stresses, if given) to `path` in SI, with
/// unit attributes `m`, `Pa`, `N`; atomically.
pub fn write_h5_tables(path: &Path, fabric: &Fabric, stresses: Option<&GrainStresses>) -> Result<(), WriteError> {
    let tmp = temp_path_for(path);
    let res = write_into(&tmp, fabric, stresses).map_err(|e| crate::output::atomic::hdf5_write_error(path, &e.to_string()));
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    finish_atomic(&tmp, path)
}

fn write_into(tmp: &Path, fabric: &Fabric, stresses: Option<&GrainStresses>) -> hdf5_metno::Result<()> {
    let file = File::create(tmp)?;
    let sattr = |g: &Group, name: &str, v: &str| -> hdf5_metno::Result<()> {
        let v: VarLenUnicode = v.parse().map_err(|e| hdf5_metno::Error::from(format!("{e:?}")))?;
        g.new_attr::<VarLenUnicode>().create(name)?.write_scalar(&v)
    };
    sattr(&file, "format", FORMAT)?;
    file.new_attr::<i64>().create("version")?.write_scalar(&1i64)?;
    sattr(&file, "length_unit", "m")?;
    sattr(&file, "stress_unit", "Pa")?;
    sattr(&file, "force_unit", "N")?;
    let d3 = fabric.dim == Dim::Three;
    let n = fabric.dim.n();
    let f64col = |g: &Group, name: &str, v: &[f64]| -> hdf5_metno::Result<()> { g.new_dataset::<f64>().shape(v.len()).create(name)?.write_raw(v) };
    let i64col = |g: &Group, name: &str, v: &[i64]| -> hdf5_metno::Result<()> { g.new_dataset::<i64>().shape(v.len()).create(name)?.write_raw(v) };

    let g = file.create_group("grains")?;
    i64col(&g, "grain", &fabric.grains.iter().map(|g| g.id.0).collect::<Vec<_>>())?;
    for (k, name) in ["x", "y", "z"].iter().enumerate().take(n) {
        f64col(&g, name, &fabric.grains.iter().map(|g| g.centroid[k]).collect::<Vec<_>>())?;
    }
    f64col(&g, "volume", &fabric.grains.iter().map(|g| g.volume).collect::<Vec<_>>())?;

    let c = file.create_group("contacts")?;
    let cs = &fabric.contacts;
    i64col(&c, "contact", &cs.iter().map(|c| c.id.0).collect::<Vec<_>>())?;
    i64col(&c, "grain_a", &cs.iter().map(|c| fabric.grains[c.a].id.0).collect::<Vec<_>>())?;
    i64col(
        &c,
        "grain_b",
        &cs.iter()
            .map(|c| match c.b {
                super::Partner::Grain(b) => fabric.grains[b].id.0,
                super::Partner::Boundary(_) => -1,
            })
            .collect::<Vec<_>>(),
    )?;
    let names: Vec<VarLenUnicode> = cs
        .iter()
        .map(|c| match c.b {
            super::Partner::Grain(_) => String::new(),
            super::Partner::Boundary(bi) => fabric.boundaries[bi].name.clone(),
        })
        .map(|s| s.parse::<VarLenUnicode>().map_err(|e| hdf5_metno::Error::from(format!("{e:?}"))))
        .collect::<hdf5_metno::Result<_>>()?;
    c.new_dataset::<VarLenUnicode>().shape(names.len()).create("boundary")?.write_raw(&names)?;
    for (k, name) in ["x", "y", "z"].iter().enumerate().take(n) {
        f64col(&c, name, &cs.iter().map(|c| c.point[k]).collect::<Vec<_>>())?;
    }
    if cs.iter().any(|c| c.normal.is_some()) {
        for (k, name) in ["nx", "ny", "nz"].iter().enumerate().take(n) {
            f64col(&c, name, &cs.iter().map(|c| c.normal.map_or(f64::NAN, |v| v[k])).collect::<Vec<_>>())?;
        }
    }
    if cs.iter().any(|c| c.area.is_some()) {
        f64col(&c, "area", &cs.iter().map(|c| c.area.unwrap_or(f64::NAN)).collect::<Vec<_>>())?;
    }
    if cs.iter().any(|c| c.has_prescribed()) {
        for (k, name) in ["fx", "fy", "fz"].iter().enumerate().take(n) {
            f64col(&c, name, &cs.iter().map(|c| c.prescribed[k].unwrap_or(f64::NAN)).collect::<Vec<_>>())?;
        }
    }

    if let Some(st) = stresses {
        let s = file.create_group("stress")?;
        let rows: Vec<(i64, [f64; 6], Option<f64>)> = fabric
            .grains
            .iter()
            .zip(st.stress.iter().zip(&st.std))
            .filter_map(|(g, (s, sd))| s.map(|s| (g.id.0, s.voigt(), *sd)))
            .collect();
        i64col(&s, "grain", &rows.iter().map(|r| r.0).collect::<Vec<_>>())?;
        let comps: &[(&str, usize)] = if d3 {
            &[("sxx", 0), ("syy", 1), ("szz", 2), ("syz", 3), ("sxz", 4), ("sxy", 5)]
        } else {
            &[("sxx", 0), ("syy", 1), ("sxy", 5)]
        };
        for (name, k) in comps {
            f64col(&s, name, &rows.iter().map(|r| r.1[*k]).collect::<Vec<_>>())?;
        }
        if rows.iter().any(|r| r.2.is_some()) {
            f64col(&s, "std", &rows.iter().map(|r| r.2.unwrap_or(f64::NAN)).collect::<Vec<_>>())?;
        }
    }
    // HDF5 writes much of the file when it is closed, and dropping a handle ignores that error
    // (a full disk would leave a truncated file, renamed into place): close it explicitly, the
    // other handles first.
    drop((g, c));
    file.flush()?;
    file.close()
}
