//! CSV tables of the fabric and the grain stresses, and the boundaries file.
//!
//! The tables (documented in `schemas/` and `docs/tables.md`) are CSV with a header line; lines
//! starting with `#` are comments. Columns are found by name, in any order; unknown columns are
//! an error (a typo must not be silently ignored). Values are in the declared [`InputUnits`] and
//! are converted to SI here, once.
//!
//! - `grains.csv`: `grain,x,y,z,volume` (2D: `grain,x,y,volume`); optional `radius`, `cut`, `voxels`
//!   and the bounding box `xmin,ymin,zmin,xmax,ymax,zmax` (written by `grainforce fabric`, not read).
//! - `contacts.csv`: `contact,grain_a,grain_b,x,y,z`; optional `nx,ny,nz` (unit normal from a to b),
//!   `area`, `fx,fy,fz` (prescribed force on `grain_a`; empty = unknown), `plane_fit`.
//!   `grain_b` is a grain id or the name of a declared boundary.
//! - `stress.csv`: `grain,sxx,syy,szz,syz,sxz,sxy` (2D: `grain,sxx,syy,sxy`); optional `std`.
//! - `boundaries.toml`: `[[boundary]]` tables with `name`, `normal` (outward), `smooth`, optional
//!   `total_force` (force unit) and `area` (length unit²).

use std::collections::HashMap;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{Boundary, ContactId, ContactRecord, Dim, Fabric, FabricSources, Grain, GrainId, GrainStresses, PartnerRef};
use crate::error::{InputError, InputErrorKind};
use crate::output::atomic::{write_atomic, WriteError};
use crate::tensor::{Stress, Vec3};
use crate::units::InputUnits;

/// A CSV table read whole, with its header resolved and the line number of every record.
pub struct Table {
    path: PathBuf,
    columns: HashMap<String, usize>,
    rows: Vec<(usize, csv::StringRecord)>,
}

/// One record of a [`Table`], with typed accessors whose errors name the file, line and column.
pub struct Row<'a> {
    table: &'a Table,
    line: usize,
    record: &'a csv::StringRecord,
}

impl Table {
    /// Reads `path`; the header must contain every `required` column, and may contain the
    /// `optional` ones; any other column is an error.
    pub fn read(path: &Path, required: &[&str], optional: &[&str]) -> Result<Table, InputError> {
        let data = std::fs::read(path).map_err(|e| InputError::io(path, &e))?;
        Self::from_bytes(path, &data, required, optional)
    }

    /// As [`Table::read`], from bytes already in memory (`path` is used in messages only).
    pub fn from_bytes(path: &Path, data: &[u8], required: &[&str], optional: &[&str]) -> Result<Table, InputError> {
        let fmt_err = |msg: String| InputError::new(InputErrorKind::Format, path, msg);
        let mut rdr = csv_reader().from_reader(data);
        let headers = rdr.headers().map_err(|e| csv_error(path, e))?.clone();
        let header_line = (rdr.position().line().saturating_sub(1)).max(1) as usize;
        if headers.is_empty() || headers.iter().all(str::is_empty) {
            return Err(fmt_err(format!("no header line: expected the columns {}", required.join(","))));
        }
        let mut columns = HashMap::new();
        for (i, h) in headers.iter().enumerate() {
            let name = h.to_ascii_lowercase();
            if !required.contains(&name.as_str()) && !optional.contains(&name.as_str()) {
                return Err(fmt_err(format!(
                    "unknown column '{h}': expected {}{}",
                    required.join(","),
                    if optional.is_empty() { String::new() } else { format!(" (optional: {})", optional.join(",")) }
                ))
                .at_line(header_line)
                .in_column(h));
            }
            if columns.insert(name, i).is_some() {
                return Err(fmt_err(format!("column '{h}' appears twice in the header")).at_line(header_line).in_column(h));
            }
        }
        let missing: Vec<&str> = required.iter().copied().filter(|c| !columns.contains_key(*c)).collect();
        if !missing.is_empty() {
            return Err(fmt_err(format!(
                "missing column{} {} (header has: {})",
                if missing.len() > 1 { "s" } else { "" },
                missing.join(", "),
                headers.iter().collect::<Vec<_>>().join(",")
            ))
            .at_line(header_line));
        }
        let mut rows = Vec::new();
        for rec in rdr.records() {
            let rec = rec.map_err(|e| csv_error(path, e))?;
            let line = rec.position().map(|p| p.line() as usize).unwrap_or(0);
            if rec.len() == 1 && rec[0].is_empty() {
                continue; // a blank line
            }
            if rec.len() != headers.len() {
                return Err(fmt_err(format!("{} fields where the header has {}", rec.len(), headers.len())).at_line(line));
            }
            rows.push((line, rec));
        }
        Ok(Table { path: path.to_path_buf(), columns, rows })
    }

    /// Whether the header has `column`.
    pub fn has(&self, column: &str) -> bool {
        self.columns.contains_key(column)
    }

    /// The records, in file order.
    pub fn rows(&self) -> impl Iterator<Item = Row<'_>> {
        self.rows.iter().map(move |(line, record)| Row { table: self, line: *line, record })
    }

    /// Number of records.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether there are no records.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The file the table was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Row<'_> {
    /// The 1-based line of this record.
    pub fn line(&self) -> usize {
        self.line
    }

    /// An error located at this record and `column`.
    pub fn error(&self, kind: InputErrorKind, column: &str, message: impl Into<String>) -> InputError {
        InputError::new(kind, &self.table.path, message).at_line(self.line).in_column(column)
    }

    /// The raw text of `column` (empty if the column is absent).
    pub fn text(&self, column: &str) -> &str {
        self.table.columns.get(column).and_then(|&i| self.record.get(i)).unwrap_or("")
    }

    /// A required finite number.
    pub fn f64(&self, column: &str) -> Result<f64, InputError> {
        self.opt_f64(column)?
            .ok_or_else(|| self.error(InputErrorKind::Value, column, "empty: a number is required here"))
    }

    /// An optional finite number (absent column or empty field = `None`).
    pub fn opt_f64(&self, column: &str) -> Result<Option<f64>, InputError> {
        let t = self.text(column);
        if t.is_empty() {
            return Ok(None);
        }
        let v: f64 = t
            .parse()
            .map_err(|_| self.error(InputErrorKind::Value, column, format!("'{t}' is not a number")))?;
        if !v.is_finite() {
            return Err(self.error(InputErrorKind::Value, column, format!("'{t}' is not finite: NaN and infinity are not accepted")));
        }
        Ok(Some(v))
    }

    /// A required integer id.
    pub fn i64(&self, column: &str) -> Result<i64, InputError> {
        let t = self.text(column);
        if t.is_empty() {
            return Err(self.error(InputErrorKind::Value, column, "empty: an integer id is required here"));
        }
        t.parse()
            .map_err(|_| self.error(InputErrorKind::Value, column, format!("'{t}' is not an integer id")))
    }
}

/// The tables' CSV dialect: a header, `#` comment lines, fields trimmed, rows checked against
/// the header by [`Table`] itself.
fn csv_reader() -> csv::ReaderBuilder {
    let mut b = csv::ReaderBuilder::new();
    b.comment(Some(b'#')).trim(csv::Trim::All).flexible(true).has_headers(true);
    b
}

/// The column names of the header of `path`, read as [`Table::read`] reads it (nothing else of
/// the file); `None` where the header cannot be read (the table's own read then says why).
pub fn header_columns(path: &Path) -> Option<Vec<String>> {
    let mut r = csv_reader().from_path(path).ok()?;
    Some(r.headers().ok()?.iter().map(str::to_string).collect())
}

fn csv_error(path: &Path, e: csv::Error) -> InputError {
    let line = e.position().map(|p| p.line() as usize);
    let msg = match e.kind() {
        csv::ErrorKind::Utf8 { .. } => "not valid UTF-8 text: is this a CSV table?".to_string(),
        csv::ErrorKind::Io(err) => format!("cannot read: {err}"),
        _ => format!("malformed CSV: {e}"),
    };
    let err = InputError::new(InputErrorKind::Format, path, msg);
    match line {
        Some(l) => err.at_line(l),
        None => err,
    }
}

/// Optional columns of `grains.csv`, accepted and not read: what `grainforce fabric` writes
/// beside the table's columns (equivalent radius, cut flag, voxel count, bounding box).
pub const GRAIN_OPTIONAL: &[&str] = &["radius", "cut", "voxels", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax"];

/// Reads `grains.csv`. Returns the grains (SI) and the line of each.
pub fn read_grains(path: &Path, dim: Dim, units: &InputUnits) -> Result<(Vec<Grain>, Vec<usize>), InputError> {
    read_grains_with_cut(path, dim, units).map(|(g, l, _)| (g, l))
}

/// [`read_grains`], with the ids of the grains its optional `cut` column marks (1) as cut by the
/// field of view (`grainforce fabric` writes it); `None` where the table has no `cut` column.
pub fn read_grains_with_cut(path: &Path, dim: Dim, units: &InputUnits) -> Result<(Vec<Grain>, Vec<usize>, Option<Vec<i64>>), InputError> {
    let required: &[&str] = match dim {
        Dim::Three => &["grain", "x", "y", "z", "volume"],
        Dim::Two => &["grain", "x", "y", "volume"],
    };
    let t = Table::read(path, required, GRAIN_OPTIONAL).map_err(|e| wrong_dim(e, dim, "z"))?;
    let (l, v) = (units.length(), units.volume());
    let mut grains = Vec::with_capacity(t.len());
    let mut lines = Vec::with_capacity(t.len());
    let mut cut = t.has("cut").then(Vec::new);
    for r in t.rows() {
        let z = if dim == Dim::Three { r.f64("z")? * l } else { 0.0 };
        let id = r.i64("grain")?;
        grains.push(Grain { id: GrainId(id), centroid: Vec3::new(r.f64("x")? * l, r.f64("y")? * l, z), volume: r.f64("volume")? * v });
        lines.push(r.line());
        if let Some(cut) = &mut cut {
            match r.text("cut") {
                "" | "0" => {}
                "1" => cut.push(id),
                t => return Err(r.error(InputErrorKind::Value, "cut", format!("'{t}' is not a cut flag: 1 (cut by the field of view) or 0"))),
            }
        }
    }
    Ok((grains, lines, cut))
}

/// Turns "unknown column 'z'" in a 2D table into the clearer "a 2D campaign given 3D columns".
fn wrong_dim(e: InputError, dim: Dim, third: &str) -> InputError {
    if dim == Dim::Two && e.column.as_deref().is_some_and(|c| c.eq_ignore_ascii_case(third) || c.contains("zz") || c.contains("yz") || c.contains("xz") || c == "ezz") {
        let mut e = e;
        e.message = format!("{} — this is a 3D table but the campaign is 2D (dimensions = 2)", e.message);
        return e;
    }
    e
}

/// Reads `contacts.csv` into unresolved records (SI).
pub fn read_contacts(path: &Path, dim: Dim, units: &InputUnits) -> Result<Vec<ContactRecord>, InputError> {
    let (required, optional): (&[&str], &[&str]) = match dim {
        Dim::Three => (&["contact", "grain_a", "grain_b", "x", "y", "z"], &["nx", "ny", "nz", "area", "fx", "fy", "fz", "plane_fit"]),
        Dim::Two => (&["contact", "grain_a", "grain_b", "x", "y"], &["nx", "ny", "area", "fx", "fy", "plane_fit"]),
    };
    let t = Table::read(path, required, optional).map_err(|e| wrong_dim(e, dim, "z"))?;
    let ncols: &[&str] = if dim == Dim::Three { &["nx", "ny", "nz"] } else { &["nx", "ny"] };
    let has_n: Vec<bool> = ncols.iter().map(|c| t.has(c)).collect();
    if has_n.iter().any(|&h| h) && !has_n.iter().all(|&h| h) {
        return Err(InputError::new(InputErrorKind::Format, path, format!("normal columns must come together: {}", ncols.join(","))));
    }
    let (l, f, a) = (units.length(), units.force(), units.area());
    let mut out = Vec::with_capacity(t.len());
    for r in t.rows() {
        let gb = r.text("grain_b");
        let grain_b = if gb.is_empty() {
            return Err(r.error(InputErrorKind::Value, "grain_b", "empty: give a grain id or a boundary name"));
        } else if let Ok(id) = gb.parse::<i64>() {
            PartnerRef::Grain(GrainId(id))
        } else {
            PartnerRef::Boundary(gb.to_string())
        };
        let z = if dim == Dim::Three { r.f64("z")? * l } else { 0.0 };
        let normal = if has_n[0] {
            let comps: Vec<Option<f64>> = ncols.iter().map(|c| r.opt_f64(c)).collect::<Result<_, _>>()?;
            if comps.iter().all(Option::is_none) {
                None
            } else if comps.iter().any(Option::is_none) {
                return Err(r.error(InputErrorKind::Value, "nx", "partly empty normal: give all components or none"));
            } else {
                let c: Vec<f64> = comps.into_iter().flatten().collect();
                Some(Vec3::new(c[0], c[1], if dim == Dim::Three { c[2] } else { 0.0 }))
            }
        } else {
            None
        };
        let fz = if dim == Dim::Three { r.opt_f64("fz")?.map(|v| v * f) } else { None };
        out.push(ContactRecord {
            id: ContactId(r.i64("contact")?),
            grain_a: GrainId(r.i64("grain_a")?),
            grain_b,
            point: Vec3::new(r.f64("x")? * l, r.f64("y")? * l, z),
            normal,
            area: r.opt_f64("area")?.map(|v| v * a),
            prescribed: [r.opt_f64("fx")?.map(|v| v * f), r.opt_f64("fy")?.map(|v| v * f), fz],
            line: Some(r.line()),
        });
    }
    Ok(out)
}

/// The range of a grain stress's standard deviation accepted by [`read_stress`] (Pa).
pub const STD_RANGE: (f64, f64) = (1e-30, 1e30);

/// Reads `stress.csv` and aligns it with the grains of `fabric`. Grains absent from the table
/// have no measurement (they keep their equilibrium rows). A stress row for a grain that is not
/// in the fabric is an error naming it. Returns the stresses and the ids of table rows, in order.
pub fn read_stress(path: &Path, fabric: &Fabric, units: &InputUnits) -> Result<GrainStresses, InputError> {
    let dim = fabric.dim;
    let required: &[&str] = match dim {
        Dim::Three => &["grain", "sxx", "syy", "szz", "syz", "sxz", "sxy"],
        Dim::Two => &["grain", "sxx", "syy", "sxy"],
    };
    let t = Table::read(path, required, &["std"]).map_err(|e| wrong_dim(e, dim, "szz"))?;
    let s = units.stress();
    let mut out = GrainStresses::none(fabric.grains.len());
    let mut seen: HashMap<usize, usize> = HashMap::new();
    for r in t.rows() {
        let id = GrainId(r.i64("grain")?);
        let gi = fabric.grain_index(id).ok_or_else(|| {
            r.error(InputErrorKind::Reference, "grain", format!("grain {id} is not in the grains table: a stress for a grain without fabric cannot be used"))
        })?;
        if let Some(prev) = seen.insert(gi, r.line()) {
            return Err(r.error(InputErrorKind::Duplicate, "grain", format!("grain {id} has a second stress row (first on line {prev})")));
        }
        let st = match dim {
            Dim::Three => Stress::from_voigt([
                r.f64("sxx")? * s,
                r.f64("syy")? * s,
                r.f64("szz")? * s,
                r.f64("syz")? * s,
                r.f64("sxz")? * s,
                r.f64("sxy")? * s,
            ]),
            Dim::Two => Stress::from_voigt_2d([r.f64("sxx")? * s, r.f64("syy")? * s, r.f64("sxy")? * s]),
        };
        // A value finite in the declared unit can overflow in Pa (1e308 MPa).
        let cols: &[&str] = if dim == Dim::Three { &["sxx", "syy", "szz", "syz", "sxz", "sxy"] } else { &["sxx", "syy", "sxy"] };
        if let Some(c) = cols.iter().find(|c| r.f64(c).is_ok_and(|v| !(v * s).is_finite())) {
            return Err(r.error(InputErrorKind::Value, c, format!("'{}' overflows when converted to Pa", r.text(c))));
        }
        if let Some(c) = cols.iter().find(|c| r.f64(c).is_ok_and(|v| (v * s).abs() > super::MAX_STRESS)) {
            return Err(r.error(
                InputErrorKind::Physics,
                c,
                format!("'{}' is {:e} Pa, beyond ±{:e} Pa: check the stress unit", r.text(c), r.f64(c)? * s, super::MAX_STRESS),
            ));
        }
        let std = r.opt_f64("std")?.map(|v| v * s);
        if let Some(sd) = std {
            if sd <= 0.0 {
                return Err(r.error(InputErrorKind::Value, "std", format!("standard deviation '{}' must be positive", r.text("std"))));
            }
            // The weights are ratios of stds and are squared in the normal equations: stds
            // 1e300 apart overflowed them (and the solver's factorisation panicked).
            if !(STD_RANGE.0..=STD_RANGE.1).contains(&sd) {
                return Err(r.error(
                    InputErrorKind::Physics,
                    "std",
                    format!("standard deviation {sd:e} Pa is outside [{:e}, {:e}] Pa: check the stress unit", STD_RANGE.0, STD_RANGE.1),
                ));
            }
        }
        out.stress[gi] = Some(st);
        out.std[gi] = std;
    }
    Ok(out)
}

/// The `[[boundary]]` entries of `boundaries.toml` (or of a manifest), in input units.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoundarySpec {
    /// Name used in `contacts.csv`.
    pub name: String,
    /// Outward unit normal.
    pub normal: Vec<f64>,
    /// Smooth (normal force only) or rough.
    #[serde(default)]
    pub smooth: bool,
    /// Known total force applied by the boundary to the grains, force unit.
    #[serde(default)]
    pub total_force: Option<Vec<f64>>,
    /// Area, length unit².
    #[serde(default)]
    pub area: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct BoundariesFile {
    #[serde(default)]
    boundary: Vec<BoundarySpec>,
}

impl BoundarySpec {
    /// Converts to a [`Boundary`] in SI, checking the vector lengths against `dim`.
    pub fn to_boundary(&self, dim: Dim, units: &InputUnits, file: &Path) -> Result<Boundary, InputError> {
        let vec = |v: &[f64], key: &str, factor: f64| -> Result<Vec3, InputError> {
            if v.len() != dim.n() {
                return Err(InputError::new(
                    InputErrorKind::Value,
                    file,
                    format!("boundary '{}': {key} has {} components, expected {} for a {}D campaign", self.name, v.len(), dim.n(), dim.n()),
                )
                .in_column(key));
            }
            Ok(Vec3::new(v[0] * factor, v[1] * factor, if dim == Dim::Three { v[2] * factor } else { 0.0 }))
        };
        Ok(Boundary {
            name: self.name.clone(),
            normal: vec(&self.normal, "normal", 1.0)?,
            smooth: self.smooth,
            total_force: self.total_force.as_deref().map(|v| vec(v, "total_force", units.force())).transpose()?,
            area: self.area.map(|a| a * units.area()),
        })
    }
}

/// Reads `boundaries.toml`.
pub fn read_boundaries(path: &Path, dim: Dim, units: &InputUnits) -> Result<Vec<Boundary>, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| InputError::io(path, &e))?;
    let file: BoundariesFile = toml::from_str(&text).map_err(|e| toml_error(path, &text, &e))?;
    file.boundary
        .iter()
        .enumerate()
        .map(|(k, b)| {
            b.to_boundary(dim, units, path).map_err(|e| match e.column.as_deref().and_then(|key| boundary_key_line(&text, k, key)) {
                Some(l) => e.at_line(l),
                None => e,
            })
        })
        .collect()
}

/// The 1-based line where `key` is set in the `k`-th `[[boundary]]` table of `text`, so that a
/// wrong vector length is reported on its line (serde does not keep spans past parsing).
pub(crate) fn boundary_key_line(text: &str, k: usize, key: &str) -> Option<usize> {
    let mut block = None;
    for (i, l) in text.lines().enumerate() {
        let t = l.trim_start();
        if t.starts_with("[[boundary]]") {
            block = Some(block.map_or(0, |b| b + 1));
        } else if block == Some(k) && t.strip_prefix(key).is_some_and(|r| r.trim_start().starts_with('=')) {
            return Some(i + 1);
        }
    }
    None
}

/// A TOML error with its line.
pub fn toml_error(path: &Path, text: &str, e: &toml::de::Error) -> InputError {
    let mut err = InputError::new(InputErrorKind::Format, path, e.message().to_string());
    if let Some(span) = e.span() {
        let line = text[..span.start.min(text.len())].bytes().filter(|&b| b == b'\n').count() + 1;
        err = err.at_line(line);
    }
    err
}

/// Reads the three tables (and optional boundaries file) of one increment into a validated
/// fabric and its grain stresses.
pub fn read_increment(
    grains: &Path,
    contacts: &Path,
    stress: Option<&Path>,
    boundaries: Vec<Boundary>,
    boundaries_source: &Path,
    dim: Dim,
    units: &InputUnits,
) -> Result<(Fabric, GrainStresses), InputError> {
    let (g, lines) = read_grains(grains, dim, units)?;
    let c = read_contacts(contacts, dim, units)?;
    let sources = FabricSources {
        grains: grains.to_path_buf(),
        contacts: contacts.to_path_buf(),
        boundaries: boundaries_source.to_path_buf(),
        grain_lines: lines,
    };
    let fabric = Fabric::new(dim, g, c, boundaries, &sources)?;
    let s = match stress {
        Some(p) => read_stress(p, &fabric, units)?,
        None => GrainStresses::none(fabric.grains.len()),
    };
    Ok((fabric, s))
}

/// A file as last seen: its path, length, modification time and (on Unix) inode. A table read
/// while the file had this identity is reused only while it still has it. (A file rewritten in
/// place to the same length within the file system's timestamp granularity, a few milliseconds,
/// would not be seen to change: not a concern within one run, whose inputs do not change.)
#[derive(Debug, Clone, PartialEq, Eq)]
struct FileStamp {
    path: PathBuf,
    len: u64,
    modified: std::time::SystemTime,
    inode: u64,
}

impl FileStamp {
    /// `None` where the file's metadata cannot be read (it is then read, and fails, as usual).
    fn of(path: &Path) -> Option<FileStamp> {
        let md = std::fs::metadata(path).ok()?;
        #[cfg(unix)]
        let inode = std::os::unix::fs::MetadataExt::ino(&md);
        #[cfg(not(unix))]
        let inode = 0;
        Some(FileStamp { path: path.to_path_buf(), len: md.len(), modified: md.modified().ok()?, inode })
    }
}

/// A parsed table and what it was parsed with.
#[derive(Clone)]
enum Parsed {
    Grains(Dim, InputUnits, std::sync::Arc<(Vec<Grain>, Vec<usize>, Option<Vec<i64>>)>),
    Contacts(Dim, InputUnits, std::sync::Arc<Vec<ContactRecord>>),
}

/// The last few grains and contacts tables parsed, by path, length and modification time, so
/// that the increments of a campaign that share one fabric (common: one CT scan, many load
/// steps) parse its tables once. A file whose length or modification time has changed since is
/// read again; errors are not kept (the file is read again, and fails again, each time). The
/// fabric is still built and validated per increment ([`Fabric::new`]) from the parsed records,
/// with that increment's boundaries, exactly as [`read_increment`] does.
pub struct TableCache {
    entries: std::sync::Mutex<Vec<(FileStamp, Parsed)>>,
    capacity: usize,
}

impl TableCache {
    /// A cache of the last four tables.
    pub fn new() -> TableCache {
        TableCache { entries: std::sync::Mutex::new(Vec::new()), capacity: 4 }
    }

    /// A cache that keeps nothing (every read parses the file).
    pub fn disabled() -> TableCache {
        TableCache { entries: std::sync::Mutex::new(Vec::new()), capacity: 0 }
    }

    fn get(&self, stamp: &FileStamp, want: impl Fn(&Parsed) -> bool) -> Option<Parsed> {
        let mut e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        let k = e.iter().position(|(s, p)| s == stamp && want(p))?;
        // Most recently used last.
        let hit = e.remove(k);
        let out = hit.1.clone();
        e.push(hit);
        Some(out)
    }

    fn put(&self, stamp: FileStamp, parsed: Parsed) {
        if self.capacity == 0 {
            return;
        }
        let mut e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        e.retain(|(s, _)| s.path != stamp.path);
        if e.len() >= self.capacity {
            e.remove(0);
        }
        e.push((stamp, parsed));
    }

    /// [`read_grains_with_cut`], parsed once per file identity.
    pub fn grains(&self, path: &Path, dim: Dim, units: &InputUnits) -> Result<std::sync::Arc<(Vec<Grain>, Vec<usize>, Option<Vec<i64>>)>, InputError> {
        let stamp = FileStamp::of(path);
        if let Some(st) = &stamp {
            if let Some(Parsed::Grains(_, _, g)) = self.get(st, |p| matches!(p, Parsed::Grains(d, u, _) if *d == dim && u == units)) {
                return Ok(g);
            }
        }
        let g = std::sync::Arc::new(read_grains_with_cut(path, dim, units)?);
        // Kept only if the file did not change while it was read.
        if let Some(st) = stamp.filter(|st| FileStamp::of(path).as_ref() == Some(st)) {
            self.put(st, Parsed::Grains(dim, *units, g.clone()));
        }
        Ok(g)
    }

    /// [`read_contacts`], parsed once per file identity.
    pub fn contacts(&self, path: &Path, dim: Dim, units: &InputUnits) -> Result<std::sync::Arc<Vec<ContactRecord>>, InputError> {
        let stamp = FileStamp::of(path);
        if let Some(st) = &stamp {
            if let Some(Parsed::Contacts(_, _, c)) = self.get(st, |p| matches!(p, Parsed::Contacts(d, u, _) if *d == dim && u == units)) {
                return Ok(c);
            }
        }
        let c = std::sync::Arc::new(read_contacts(path, dim, units)?);
        if let Some(st) = stamp.filter(|st| FileStamp::of(path).as_ref() == Some(st)) {
            self.put(st, Parsed::Contacts(dim, *units, c.clone()));
        }
        Ok(c)
    }

    /// The ids of the grains that the grains table's `cut` column marks as cut; `None` without
    /// the column.
    pub fn cut_grains(&self, grains: &Path, dim: Dim, units: &InputUnits) -> Result<Option<Vec<i64>>, InputError> {
        Ok(self.grains(grains, dim, units)?.2.clone())
    }

    /// [`read_increment`] without a stress table, the tables parsed through the cache: the same
    /// fabric, or the same error, as `read_increment(grains, contacts, None, …)` gives.
    pub fn fabric(&self, grains: &Path, contacts: &Path, boundaries: Vec<Boundary>, boundaries_source: &Path, dim: Dim, units: &InputUnits) -> Result<Fabric, InputError> {
        let g = self.grains(grains, dim, units)?;
        let c = self.contacts(contacts, dim, units)?;
        let sources = FabricSources {
            grains: grains.to_path_buf(),
            contacts: contacts.to_path_buf(),
            boundaries: boundaries_source.to_path_buf(),
            grain_lines: g.1.clone(),
        };
        Fabric::new(dim, g.0.clone(), (*c).clone(), boundaries, &sources)
    }
}

impl Default for TableCache {
    fn default() -> Self {
        TableCache::new()
    }
}

/// Writes `grains.csv` in SI (m, m³).
pub fn write_grains(path: &Path, fabric: &Fabric, header_comment: &str) -> Result<(), WriteError> {
    write_atomic(path, |w| {
        comment(w, header_comment)?;
        writeln!(w, "# units: m, m^3")?;
        match fabric.dim {
            Dim::Three => writeln!(w, "grain,x,y,z,volume")?,
            Dim::Two => writeln!(w, "grain,x,y,volume")?,
        }
        for g in &fabric.grains {
            let c = g.centroid;
            match fabric.dim {
                Dim::Three => writeln!(w, "{},{},{},{},{}", g.id, c.x, c.y, c.z, g.volume)?,
                Dim::Two => writeln!(w, "{},{},{},{}", g.id, c.x, c.y, g.volume)?,
            }
        }
        Ok(())
    })
}

/// Writes `contacts.csv` in SI (m, m², N), with the normal and area columns where any contact
/// has them and the prescribed force columns where any contact has a prescribed component.
pub fn write_contacts(path: &Path, fabric: &Fabric, header_comment: &str) -> Result<(), WriteError> {
    let d3 = fabric.dim == Dim::Three;
    let has_n = fabric.contacts.iter().any(|c| c.normal.is_some());
    let has_a = fabric.contacts.iter().any(|c| c.area.is_some());
    let has_f = fabric.contacts.iter().any(|c| c.has_prescribed());
    write_atomic(path, |w| {
        comment(w, header_comment)?;
        writeln!(w, "# units: m, m^2, N; normal from grain_a to grain_b; f = force on grain_a")?;
        write!(w, "contact,grain_a,grain_b,x,y{}", if d3 { ",z" } else { "" })?;
        if has_n {
            write!(w, ",nx,ny{}", if d3 { ",nz" } else { "" })?;
        }
        if has_a {
            write!(w, ",area")?;
        }
        if has_f {
            write!(w, ",fx,fy{}", if d3 { ",fz" } else { "" })?;
        }
        writeln!(w)?;
        let n = fabric.dim.n();
        for c in &fabric.contacts {
            write!(w, "{},{},{}", c.id, fabric.grains[c.a].id, fabric.partner_name(c))?;
            for k in 0..n {
                write!(w, ",{}", c.point[k])?;
            }
            if has_n {
                for k in 0..n {
                    match c.normal {
                        Some(nv) => write!(w, ",{}", nv[k])?,
                        None => write!(w, ",")?,
                    }
                }
            }
            if has_a {
                opt(w, c.area)?;
            }
            if has_f {
                for k in 0..n {
                    opt(w, c.prescribed[k])?;
                }
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

/// Writes `stress.csv` in Pa for the grains that have a stress.
pub fn write_stress(path: &Path, fabric: &Fabric, stresses: &GrainStresses, header_comment: &str) -> Result<(), WriteError> {
    let has_std = stresses.std.iter().any(Option::is_some);
    write_atomic(path, |w| {
        comment(w, header_comment)?;
        writeln!(w, "# units: Pa, tension positive, tensor shear components")?;
        match fabric.dim {
            Dim::Three => write!(w, "grain,sxx,syy,szz,syz,sxz,sxy")?,
            Dim::Two => write!(w, "grain,sxx,syy,sxy")?,
        }
        writeln!(w, "{}", if has_std { ",std" } else { "" })?;
        for (g, (s, sd)) in fabric.grains.iter().zip(stresses.stress.iter().zip(&stresses.std)) {
            let Some(s) = s else { continue };
            let v = s.voigt();
            match fabric.dim {
                Dim::Three => write!(w, "{},{},{},{},{},{},{}", g.id, v[0], v[1], v[2], v[3], v[4], v[5])?,
                Dim::Two => write!(w, "{},{},{},{}", g.id, v[0], v[1], v[5])?,
            }
            if has_std {
                opt(w, *sd)?;
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

/// Writes a one-column table `grain` of grain ids (e.g. `synth`'s `corrupted.csv`); a header
/// and no rows when `ids` is empty.
pub fn write_grain_list(path: &Path, ids: &[i64], header_comment: &str) -> Result<(), WriteError> {
    write_atomic(path, |w| {
        comment(w, header_comment)?;
        writeln!(w, "grain")?;
        for id in ids {
            writeln!(w, "{id}")?;
        }
        Ok(())
    })
}

/// Writes `boundaries.toml` in SI.
pub fn write_boundaries(path: &Path, fabric: &Fabric, header_comment: &str) -> Result<(), WriteError> {
    let n = fabric.dim.n();
    let v = |x: &Vec3| (0..n).map(|k| format!("{:?}", x[k])).collect::<Vec<_>>().join(", ");
    write_atomic(path, |w| {
        comment(w, header_comment)?;
        writeln!(w, "# units: N, m^2; normal is outward (from the grains into the wall)")?;
        for b in &fabric.boundaries {
            writeln!(w, "\n[[boundary]]\nname = {:?}\nnormal = [{}]\nsmooth = {}", b.name, v(&b.normal), b.smooth)?;
            if let Some(f) = &b.total_force {
                writeln!(w, "total_force = [{}]", v(f))?;
            }
            if let Some(a) = b.area {
                writeln!(w, "area = {a:?}")?;
            }
        }
        Ok(())
    })
}

fn comment(w: &mut dyn Write, text: &str) -> io::Result<()> {
    for l in text.lines() {
        writeln!(w, "# {l}")?;
    }
    Ok(())
}

fn opt(w: &mut dyn Write, v: Option<f64>) -> io::Result<()> {
    match v {
        Some(x) => write!(w, ",{x}"),
        None => write!(w, ","),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::{ForceUnit, LengthUnit, StressUnit};

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn mm() -> InputUnits {
        InputUnits { length: LengthUnit::Mm, stress: StressUnit::MPa, force: ForceUnit::N }
    }

    #[test]
    fn reads_converts_and_round_trips() {
        let d = tempfile::tempdir().unwrap();
        let g = write(d.path(), "grains.csv", "# a comment\ngrain,x,y,z,volume\n1,0,0,0,4.0\n2, 2.0 ,0,0,4.0\n");
        let c = write(d.path(), "contacts.csv", "contact,grain_a,grain_b,x,y,z,nx,ny,nz,fx,fy,fz\n10,1,2,1,0,0,1,0,0,,,\n11,2,top,3,0,0,1,0,0,-1.5,0,0\n");
        let s = write(d.path(), "stress.csv", "grain,sxx,syy,szz,syz,sxz,sxy,std\n2,-1,0,0,0,0,0.5,0.01\n");
        let b = vec![Boundary { name: "top".into(), normal: Vec3::x(), smooth: true, total_force: None, area: None }];
        let (f, st) = read_increment(&g, &c, Some(&s), b, Path::new("b.toml"), Dim::Three, &mm()).unwrap();
        assert_eq!(f.grains[1].centroid.x, 2e-3);
        assert!((f.grains[0].volume - 4e-9).abs() < 1e-24);
        assert_eq!(f.contacts[1].prescribed, [Some(-1.5), Some(0.0), Some(0.0)]);
        assert_eq!(f.contacts[0].prescribed, [None, None, None]);
        assert!(st.stress[0].is_none());
        assert_eq!(st.stress[1].unwrap().0[(0, 1)], 0.5e6);
        assert_eq!(st.std[1], Some(1e4));

        // Round trip through the SI writers.
        let d2 = tempfile::tempdir().unwrap();
        let [g2, c2, s2, b2] = ["g.csv", "c.csv", "s.csv", "b.toml"].map(|n| d2.path().join(n));
        write_grains(&g2, &f, "test").unwrap();
        write_contacts(&c2, &f, "test").unwrap();
        write_stress(&s2, &f, &st, "test").unwrap();
        write_boundaries(&b2, &f, "test").unwrap();
        let bb = read_boundaries(&b2, Dim::Three, &InputUnits::default()).unwrap();
        let (f2, st2) = read_increment(&g2, &c2, Some(&s2), bb, &b2, Dim::Three, &InputUnits::default()).unwrap();
        assert_eq!(f2, f);
        assert_eq!(st2, st);
    }

    /// Two contacts between one pair (non-convex grains touching at two places) are a valid
    /// fabric; `duplicate_pair` finds them, either way round, and per grain and boundary.
    #[test]
    fn a_pair_with_two_contacts_is_a_fabric_and_is_found() {
        let d = tempfile::tempdir().unwrap();
        let g = write(d.path(), "grains.csv", "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n");
        let b = || vec![Boundary { name: "top".into(), normal: Vec3::z(), smooth: true, total_force: None, area: None }];
        for (text, want) in [
            ("contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n2,2,1,0.5,0.1,0\n", Some((0, 1))),
            ("contact,grain_a,grain_b,x,y,z\n1,1,top,0,0,0.5\n2,2,top,1,0,0.5\n3,1,top,0.1,0,0.5\n", Some((0, 2))),
            ("contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n2,1,top,0,0,0.5\n", None),
        ] {
            let c = write(d.path(), "contacts.csv", text);
            let (f, _) = read_increment(&g, &c, None, b(), Path::new("b.toml"), Dim::Three, &InputUnits::default()).unwrap();
            assert_eq!(f.duplicate_pair(), want, "{text}");
        }
    }

    fn expect_err(text_g: &str, text_c: &str, needle: &str, line: Option<usize>) {
        let d = tempfile::tempdir().unwrap();
        let g = write(d.path(), "grains.csv", text_g);
        let c = write(d.path(), "contacts.csv", text_c);
        let b = vec![Boundary { name: "top".into(), normal: Vec3::z(), smooth: true, total_force: None, area: None }];
        let e = read_increment(&g, &c, None, b, Path::new("b.toml"), Dim::Three, &InputUnits::default()).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(needle), "message '{msg}' lacks '{needle}'");
        assert_eq!(e.line, line, "{msg}");
        assert!(msg.contains(".csv"), "{msg}");
    }

    #[test]
    fn malformed_tables_are_located() {
        let g = "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n";
        let c = "contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n";
        expect_err("grain,x,y,volume\n1,0,0,1\n", c, "missing column z", Some(1));
        expect_err("grain,x,y,z,volume,colour\n", c, "unknown column 'colour'", Some(1));
        expect_err("grain,x,y,z,volume\n1,0,0,0,1\n2,abc,0,0,1\n", c, "'abc' is not a number", Some(3));
        expect_err("grain,x,y,z,volume\n1,0,0,0,1\n2,NaN,0,0,1\n", c, "not finite", Some(3));
        expect_err("grain,x,y,z,volume\n1,0,0,0,1\n1,1,0,0,1\n", c, "grain 1 appears twice", Some(3));
        expect_err("grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,0\n", c, "volume 0", Some(3));
        expect_err("grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0\n", c, "4 fields where the header has 5", Some(3));
        expect_err(g, "contact,grain_a,grain_b,x,y,z\n1,1,7,0.5,0,0\n", "grain 7 which is not in the grains table", Some(2));
        expect_err(g, "contact,grain_a,grain_b,x,y,z\n1,1,1,0.5,0,0\n", "joins grain 1 with itself", Some(2));
        expect_err(g, "contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n1,2,top,0.5,0,0\n", "contact 1 appears twice", Some(3));
        expect_err(g, "contact,grain_a,grain_b,x,y,z\n1,1,floor,0.5,0,0\n", "boundary 'floor' which is not declared", Some(2));
        expect_err(g, "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n1,1,2,0.5,0,0,2,0,0\n", "normal of length 2", Some(2));
        expect_err(g, "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n1,1,2,0.5,0,0,0,0,0\n", "normal of length 0", Some(2));
    }

    #[test]
    fn the_table_cache_gives_what_reading_gives_and_rereads_a_changed_file() {
        let d = tempfile::tempdir().unwrap();
        let g = write(d.path(), "grains.csv", "grain,x,y,z,volume\n1,0,0,0,4.0\n2,2.0,0,0,4.0\n");
        let c = write(d.path(), "contacts.csv", "contact,grain_a,grain_b,x,y,z\n10,1,2,1,0,0\n11,2,top,3,0,0\n");
        let top = |f: Option<Vec3>| vec![Boundary { name: "top".into(), normal: Vec3::x(), smooth: true, total_force: f, area: None }];
        let cache = TableCache::new();
        let read = |b| read_increment(&g, &c, None, b, Path::new("b.toml"), Dim::Three, &mm()).unwrap().0;
        let cached = |b| cache.fabric(&g, &c, b, Path::new("b.toml"), Dim::Three, &mm()).unwrap();
        assert_eq!(cached(top(None)), read(top(None)));
        // A second increment on the same tables, with its own boundary totals: parsed once,
        // built with its boundaries.
        let f = Some(Vec3::new(-5.0, 0.0, 0.0));
        assert_eq!(cached(top(f)), read(top(f)));
        assert_eq!(cache.entries.lock().unwrap().len(), 2, "one grains and one contacts table");
        // Other units: parsed again (not the cached SI values).
        let si = cache.fabric(&g, &c, top(None), Path::new("b.toml"), Dim::Three, &InputUnits::default()).unwrap();
        assert_eq!(si.grains[1].centroid.x, 2.0);
        // The file changes (length and time): read again.
        std::fs::write(&g, "grain,x,y,z,volume\n1,0,0,0,4.0\n2,7.50,0,0,4.0\n").unwrap();
        assert_eq!(cached(top(None)).grains[1].centroid.x, 7.5 * mm().length());
        assert_eq!(cached(top(None)), read(top(None)));
        // Errors are the reader's, and are not kept.
        std::fs::write(&g, "grain,x,y,z,volume\n1,0,0,0,4.0\n1,7.500,0,0,4.0\n").unwrap();
        let e = cache.fabric(&g, &c, top(None), Path::new("b.toml"), Dim::Three, &mm()).unwrap_err();
        assert_eq!(e.to_string(), read_increment(&g, &c, None, top(None), Path::new("b.toml"), Dim::Three, &mm()).unwrap_err().to_string());
        std::fs::write(&g, "grain,x,y,z,volume\n1,0,0,0,4.0\n2,9.0000,0,0,4.0\n").unwrap();
        assert_eq!(cached(top(None)).grains[1].centroid.x, 9.0 * mm().length());
        assert_eq!(cached(top(None)), read(top(None)));
        // A disabled cache keeps nothing.
        let none = TableCache::disabled();
        none.fabric(&g, &c, top(None), Path::new("b.toml"), Dim::Three, &mm()).unwrap();
        assert!(none.entries.lock().unwrap().is_empty());
    }

    #[test]
    fn two_d_given_three_d_is_named() {
        let d = tempfile::tempdir().unwrap();
        let g = write(d.path(), "grains.csv", "grain,x,y,z,volume\n1,0,0,0,1\n");
        let e = read_grains(&g, Dim::Two, &InputUnits::default()).unwrap_err();
        assert!(e.to_string().contains("3D table but the campaign is 2D"), "{e}");
    }

    #[test]
    fn boundaries_toml_errors_have_lines() {
        let d = tempfile::tempdir().unwrap();
        let b = write(d.path(), "b.toml", "[[boundary]]\nname = \"top\"\nnormal = [0, 0, 1]\nsmoth = true\n");
        let e = read_boundaries(&b, Dim::Three, &InputUnits::default()).unwrap_err();
        assert_eq!(e.line, Some(4), "{e}");
        let b = write(d.path(), "b2.toml", "[[boundary]]\nname = \"top\"\nnormal = [0, 1]\n");
        let e = read_boundaries(&b, Dim::Three, &InputUnits::default()).unwrap_err();
        assert!(e.to_string().contains("expected 3"), "{e}");
    }

    /// The checks of a fabric's boundaries (unit normal, unique names, positive area) name the
    /// line in the boundaries file: of the key, or of the second `name` of a repeated one.
    #[test]
    fn boundary_semantic_errors_have_lines() {
        let d = tempfile::tempdir().unwrap();
        let base = "# walls\n[[boundary]]\nname = \"bottom\"\nnormal = [0, 0, -1]\n\n[[boundary]]\nname = \"top\"  # the platen\nsmooth = true\nnormal = [0, 0, 1]\narea = 4.0\n";
        for (edit, line, needle) in [
            (("normal = [0, 0, 1]", "normal = [0, 0, 2]"), 9, "normal has length 2"),
            (("area = 4.0", "area = -4.0"), 10, "area -4 m² must be positive"),
            (("name = \"top\"", "name = \"bottom\""), 7, "boundary 'bottom' is declared twice"),
        ] {
            let b = write(d.path(), "b.toml", &base.replace(edit.0, edit.1));
            let bounds = read_boundaries(&b, Dim::Three, &InputUnits::default()).unwrap();
            let sources = FabricSources { boundaries: b.clone(), ..FabricSources::generated() };
            let e = Fabric::new(Dim::Three, Vec::new(), Vec::new(), bounds, &sources).unwrap_err();
            assert_eq!(e.line, Some(line), "{e}");
            assert!(e.to_string().starts_with(&format!("{}:{line}:", b.display())) && e.to_string().contains(needle), "{e}");
        }
    }
}
