//! [`read_results`]: the reader, exact inverse of the writer; also what `report` opens files
//! with. [`read_index`] and [`read_increment`] read a file's ids and keys, and one increment,
//! without the rest: what the streaming writer, `merge` and `--resume` use so that a campaign is
//! never held in memory whole.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

use ::netcdf::{AttributeValue, File, NcTypeDescriptor};

use super::guard::{contained, probe};
use super::write::{nc, CHECKPOINT_BOUNDARIES, CHECKPOINT_BOUNDARY_INDEX, EXTRA_ATTR};
use super::{
    ContactKey, ContactRecordOut, ExtraKind, ExtraVariable, GrainRecord, IncrementRecord, NcStr,
    NetcdfError, ResultsFile, ResultsMeta, FORMAT,
};
use crate::tensor::{Mat3, Vec3};

/// Reads a results file written by [`write_results`](super::write_results). The value returned
/// is in canonical form and equal in content to the one written.
///
/// Errors name the file and the variable or attribute: a file that is not a grainforce results
/// file, a missing variable, a variable with the wrong dimensions, an unreadable value.
pub fn read_results(path: &Path) -> Result<ResultsFile, NetcdfError> {
    // The child-process check first, without the library lock (the child needs none).
    probe(path)?;
    let _serialised = super::library_lock();
    super::quiet_hdf5();
    let file = open(path)?;
    contained(path, || Reader { path, file: &file }.read())
}

/// What a results file holds apart from its per-increment values: its metadata, its grain ids
/// and contact keys (the unions over its increments), and the id and status of every increment,
/// in file order (by increasing id).
#[derive(Debug, Clone, PartialEq)]
pub struct ResultsIndex {
    /// Global attributes and declarations.
    pub meta: ResultsMeta,
    /// 2 or 3.
    pub dim: usize,
    /// The `grain` coordinate.
    pub grain_ids: Vec<i64>,
    /// The `contact` coordinate.
    pub contacts: Vec<ContactKey>,
    /// The `increment` coordinate; the position of an id here is its position in the file.
    pub increment_ids: Vec<i64>,
    /// The `status` of each increment, in the same order.
    pub statuses: Vec<i32>,
}

impl ResultsIndex {
    /// The position along the `increment` dimension of increment `id`.
    pub fn position(&self, id: i64) -> Option<usize> {
        self.increment_ids.binary_search(&id).ok()
    }
}

/// Reads the metadata, ids and keys of a results file, not its per-increment values (a few
/// variables, whatever the number of increments). Errors as [`read_results`].
pub fn read_index(path: &Path) -> Result<ResultsIndex, NetcdfError> {
    // The child-process check first, without the library lock (the child needs none).
    probe(path)?;
    let _serialised = super::library_lock();
    super::quiet_hdf5();
    let file = open(path)?;
    contained(path, || Reader { path, file: &file }.index())
}

/// Reads the increment at `position` along the `increment` dimension of a results file (see
/// [`ResultsIndex::increment_ids`]): the same record [`read_results`] would give there, reading
/// only that increment's slice of each variable.
pub fn read_increment(path: &Path, position: usize) -> Result<IncrementRecord, NetcdfError> {
    // The child-process check first, without the library lock (the child needs none).
    probe(path)?;
    let _serialised = super::library_lock();
    super::quiet_hdf5();
    let file = open(path)?;
    contained(path, || {
        let r = Reader { path, file: &file };
        let (meta, d) = r.meta()?;
        let (grain_ids, contacts) = r.keys()?;
        let ids = r.increment_ids()?;
        r.one(&meta, d, &grain_ids, &contacts, &ids, position)
    })
}

/// Opens `path` for reading (the caller holds [`super::library_lock`]), once a child process has
/// read it without crashing or hanging ([`probe`]; the callers probe before taking the lock, so
/// that this one finds the file already checked). The caller reads it inside [`contained`]:
/// the `netcdf` crate panics on some damaged files.
pub(super) fn open(path: &Path) -> Result<File, NetcdfError> {
    probe(path)?;
    contained(path, || nc(path, ::netcdf::open(path), || "cannot open as netCDF".into()))
}

/// Reads the parts of one open results file.
pub(super) struct Reader<'a> {
    pub(super) path: &'a Path,
    pub(super) file: &'a File,
}

fn layout(path: &Path, variable: &str, message: impl Into<String>) -> NetcdfError {
    NetcdfError::Layout {
        path: path.to_path_buf(),
        variable: if variable.is_empty() {
            None
        } else {
            Some(variable.to_string())
        },
        message: message.into(),
    }
}

impl Reader<'_> {
    fn global_value(&self, name: &str) -> Result<Option<AttributeValue>, NetcdfError> {
        match self.file.attribute(name) {
            None => Ok(None),
            Some(a) => nc(self.path, a.value(), || {
                format!("global attribute '{name}'")
            })
            .map(Some),
        }
    }

    fn global_str(&self, name: &str) -> Result<String, NetcdfError> {
        match self.global_value(name)? {
            Some(AttributeValue::Str(s)) => Ok(s),
            Some(other) => Err(layout(
                self.path,
                "",
                format!("global attribute '{name}' should be text, found {other:?}"),
            )),
            None => Err(layout(
                self.path,
                "",
                format!("missing global attribute '{name}'"),
            )),
        }
    }

    fn dim_len(&self, name: &str) -> Result<usize, NetcdfError> {
        self.file
            .dimension_len(name)
            .ok_or_else(|| layout(self.path, "", format!("missing dimension '{name}'")))
    }

    fn var(&self, name: &str, dims: &[&str]) -> Result<::netcdf::Variable<'_>, NetcdfError> {
        let v = self
            .file
            .variable(name)
            .ok_or_else(|| layout(self.path, name, "missing"))?;
        let found: Vec<String> = v.dimensions().iter().map(|d| d.name()).collect();
        if found != dims {
            return Err(layout(
                self.path,
                name,
                format!(
                    "expected dimensions ({}), found ({})",
                    dims.join(", "),
                    found.join(", ")
                ),
            ));
        }
        Ok(v)
    }

    fn var_str_attr(
        &self,
        v: &::netcdf::Variable<'_>,
        name: &str,
        attr: &str,
    ) -> Result<Option<String>, NetcdfError> {
        match v.attribute(attr) {
            None => Ok(None),
            Some(a) => match nc(self.path, a.value(), || {
                format!("variable '{name}': attribute '{attr}'")
            })? {
                AttributeValue::Str(s) => Ok(Some(s)),
                other => Err(layout(
                    self.path,
                    name,
                    format!("attribute '{attr}' should be text, found {other:?}"),
                )),
            },
        }
    }

    /// All values of a numeric variable with dimensions `dims`, C order.
    fn values<T: NcTypeDescriptor + Copy>(
        &self,
        name: &str,
        dims: &[&str],
    ) -> Result<Vec<T>, NetcdfError> {
        let v = self.var(name, dims)?;
        if v.len() == 0 {
            return Ok(Vec::new());
        }
        nc(self.path, v.get_values::<T, _>(..), || {
            format!("variable '{name}': read values")
        })
    }

    fn strings(&self, name: &str, dim: &str) -> Result<Vec<String>, NetcdfError> {
        let v = self.var(name, &[dim])?;
        if v.len() == 0 {
            return Ok(Vec::new());
        }
        let ptrs: Vec<NcStr> = nc(self.path, v.get_values::<NcStr, _>(..), || {
            format!("variable '{name}': read values")
        })?;
        Ok(take_strings(ptrs))
    }

    /// The values of a numeric variable whose first dimension is `increment`, at the positions
    /// `inc` along it (all of the other dimensions), C order.
    fn values_in<T: NcTypeDescriptor + Copy>(
        &self,
        name: &str,
        dims: &[&str],
        inc: Range<usize>,
    ) -> Result<Vec<T>, NetcdfError> {
        let v = self.var(name, dims)?;
        if v.len() == 0 || inc.is_empty() {
            return Ok(Vec::new());
        }
        let ext: Vec<Range<usize>> = v
            .dimensions()
            .iter()
            .enumerate()
            .map(|(i, dim)| if i == 0 { inc.clone() } else { 0..dim.len() })
            .collect();
        nc(self.path, v.get_values::<T, _>(ext), || {
            format!("variable '{name}': read values at increments {inc:?}")
        })
    }

    fn strings_in(
        &self,
        name: &str,
        dim: &str,
        inc: Range<usize>,
    ) -> Result<Vec<String>, NetcdfError> {
        let v = self.var(name, &[dim])?;
        if v.len() == 0 || inc.is_empty() {
            return Ok(Vec::new());
        }
        let ptrs: Vec<NcStr> = nc(self.path, v.get_values::<NcStr, _>(inc.clone()), || {
            format!("variable '{name}': read values at {inc:?}")
        })?;
        Ok(take_strings(ptrs))
    }

    fn read(&self) -> Result<ResultsFile, NetcdfError> {
        let (meta, d) = self.meta()?;
        let (grain_ids, contacts) = self.keys()?;
        let ids = self.increment_ids()?;
        let increments = self.records(&meta, d, &grain_ids, &contacts, &ids, 0..ids.len())?;
        Ok(ResultsFile {
            meta,
            dim: d,
            grain_ids,
            contacts,
            increments,
        })
    }

    pub(super) fn index(&self) -> Result<ResultsIndex, NetcdfError> {
        let (meta, dim) = self.meta()?;
        let (grain_ids, contacts) = self.keys()?;
        let increment_ids = self.increment_ids()?;
        let statuses = self.statuses()?;
        Ok(ResultsIndex {
            meta,
            dim,
            grain_ids,
            contacts,
            increment_ids,
            statuses,
        })
    }

    /// The record of the increment at `position`, which must exist.
    pub(super) fn one(
        &self,
        meta: &ResultsMeta,
        d: usize,
        grain_ids: &[i64],
        contacts: &[ContactKey],
        ids: &[i64],
        position: usize,
    ) -> Result<IncrementRecord, NetcdfError> {
        if position >= ids.len() {
            return Err(layout(
                self.path,
                "increment",
                format!(
                    "no increment at position {position}: the file holds {}",
                    ids.len()
                ),
            ));
        }
        let mut v = self.records(meta, d, grain_ids, contacts, ids, position..position + 1)?;
        Ok(v.pop().expect("one position read"))
    }

    /// The global attributes, the declarations and the spatial dimension; checks that the file is
    /// a grainforce results file and that its dimensions exist with the right lengths.
    pub(super) fn meta(&self) -> Result<(ResultsMeta, usize), NetcdfError> {
        let path = self.path;
        match self.global_value("grainforce_format")? {
            Some(AttributeValue::Str(s)) if s == FORMAT => {}
            Some(other) => {
                return Err(layout(path, "", format!("global attribute 'grainforce_format' is {other:?}; this grainforce reads '{FORMAT}'")))
            }
            None => return Err(layout(path, "", "not a grainforce results file (no global attribute 'grainforce_format')")),
        }
        let d = match self.global_value("spatial_dimension")? {
            Some(AttributeValue::Int(2)) => 2,
            Some(AttributeValue::Int(3)) => 3,
            other => {
                return Err(layout(
                    path,
                    "",
                    format!(
                        "global attribute 'spatial_dimension' should be 2 or 3, found {other:?}"
                    ),
                ))
            }
        };
        for name in ["component", "row", "col"] {
            let n = self.dim_len(name)?;
            if n != d {
                return Err(layout(
                    path,
                    "",
                    format!("dimension '{name}' has length {n}, expected {d} (spatial_dimension)"),
                ));
            }
        }
        for name in ["increment", "grain", "contact"] {
            self.dim_len(name)?;
        }

        let mut solver_settings = Vec::new();
        for a in self.file.attributes() {
            if let Some(key) = a.name().strip_prefix("solver_") {
                match nc(path, a.value(), || {
                    format!("global attribute '{}'", a.name())
                })? {
                    AttributeValue::Str(s) => solver_settings.push((key.to_string(), s)),
                    other => {
                        return Err(layout(
                            path,
                            "",
                            format!(
                                "global attribute '{}' should be text, found {other:?}",
                                a.name()
                            ),
                        ))
                    }
                }
            }
        }
        let status_var = self.var("status", &["increment"])?;
        let codes: Vec<i32> = match status_var.attribute("flag_values") {
            None => Vec::new(),
            Some(a) => match nc(path, a.value(), || {
                "variable 'status': attribute 'flag_values'".into()
            })? {
                AttributeValue::Int(c) => vec![c],
                AttributeValue::Ints(c) => c,
                other => {
                    return Err(layout(
                        path,
                        "status",
                        format!("attribute 'flag_values' should be int, found {other:?}"),
                    ))
                }
            },
        };
        let meanings = self
            .var_str_attr(&status_var, "status", "flag_meanings")?
            .unwrap_or_default();
        let meanings: Vec<&str> = meanings.split_whitespace().collect();
        if meanings.len() != codes.len() {
            return Err(layout(
                path,
                "status",
                format!(
                    "{} flag_values but {} flag_meanings",
                    codes.len(),
                    meanings.len()
                ),
            ));
        }
        let status_meanings = codes
            .into_iter()
            .zip(meanings)
            .map(|(c, m)| (c, m.to_string()))
            .collect();
        let flagged_var = self.var("grain_flagged", &["increment", "grain"])?;
        let flag_rule = self
            .var_str_attr(&flagged_var, "grain_flagged", "flag_rule")?
            .unwrap_or_default();
        let mut extra_variables = Vec::new();
        for v in self.file.variables() {
            let name = v.name();
            let Some(kind) = self.var_str_attr(&v, &name, EXTRA_ATTR)? else {
                continue;
            };
            let kind = match kind.as_str() {
                "increment" => ExtraKind::Increment,
                "grain" => ExtraKind::Grain,
                "contact" => ExtraKind::Contact,
                other => return Err(layout(path, &name, format!("attribute '{EXTRA_ATTR}' should be increment, grain or contact, found '{other}'"))),
            };
            let units = self.var_str_attr(&v, &name, "units")?.unwrap_or_default();
            let long_name = self
                .var_str_attr(&v, &name, "long_name")?
                .unwrap_or_default();
            extra_variables.push(ExtraVariable {
                name,
                kind,
                units,
                long_name,
            });
        }
        let meta = ResultsMeta {
            title: self.global_str("title")?,
            campaign: self.global_str("campaign")?,
            source: self.global_str("source")?,
            history: self.global_str("history")?,
            conventions: self.global_str("sign_conventions")?,
            solver_settings,
            flag_rule,
            status_meanings,
            extra_variables,
        };
        Ok((meta, d))
    }

    /// The grain ids and the contact keys (the `grain` and `contact` coordinates), checked to be
    /// strictly increasing.
    pub(super) fn keys(&self) -> Result<(Vec<i64>, Vec<ContactKey>), NetcdfError> {
        let path = self.path;
        let nk = self.dim_len("contact")?;
        let grain_ids: Vec<i64> = self.values("grain", &["grain"])?;
        let ga: Vec<i64> = self.values("contact_grain_a", &["contact"])?;
        let gb: Vec<i64> = self.values("contact_grain_b", &["contact"])?;
        let bn = if self.file.variable(CHECKPOINT_BOUNDARY_INDEX).is_some() {
            self.checkpoint_boundaries()?
        } else {
            self.strings("contact_boundary", "contact")?
        };
        if ga.len() != nk || gb.len() != nk || bn.len() != nk {
            return Err(layout(
                path,
                "contact_grain_a",
                format!("the contact variables do not all have the {nk} values of dimension 'contact'"),
            ));
        }
        let contacts: Vec<ContactKey> = (0..nk)
            .map(|k| {
                if bn[k].is_empty() {
                    ContactKey::grains(ga[k], gb[k])
                } else {
                    ContactKey::boundary(ga[k], bn[k].clone())
                }
            })
            .collect();
        if let Some(w) = grain_ids.windows(2).find(|w| w[0] >= w[1]) {
            return Err(layout(
                path,
                "grain",
                format!("ids not strictly increasing at {} then {}", w[0], w[1]),
            ));
        }
        if let Some(w) = contacts.windows(2).find(|w| w[0] >= w[1]) {
            return Err(layout(
                path,
                "contact_grain_a",
                format!("contacts not strictly increasing at {} then {}", w[0], w[1]),
            ));
        }
        Ok((grain_ids, contacts))
    }

    /// The boundary name of every contact (empty for a grain–grain contact) of a checkpoint
    /// ([`write_checkpoint`](super::write_checkpoint)): `contact_boundary_index` into the names of
    /// the global attribute `grainforce_checkpoint_boundaries`.
    fn checkpoint_boundaries(&self) -> Result<Vec<String>, NetcdfError> {
        let index: Vec<i32> = self.values(CHECKPOINT_BOUNDARY_INDEX, &["contact"])?;
        let names: Vec<String> = match self.global_value(CHECKPOINT_BOUNDARIES)? {
            None => Vec::new(),
            Some(AttributeValue::Str(s)) => vec![s],
            Some(AttributeValue::Strs(v)) => v,
            Some(other) => {
                return Err(layout(
                    self.path,
                    "",
                    format!("global attribute '{CHECKPOINT_BOUNDARIES}' should be text, found {other:?}"),
                ))
            }
        };
        index
            .iter()
            .enumerate()
            .map(|(k, &i)| match i {
                -1 => Ok(String::new()),
                i if i >= 0 && (i as usize) < names.len() => Ok(names[i as usize].clone()),
                i => Err(layout(
                    self.path,
                    CHECKPOINT_BOUNDARY_INDEX,
                    format!(
                        "value {i} at contact {k}: expected -1 or an index below {} (the names of '{CHECKPOINT_BOUNDARIES}')",
                        names.len()
                    ),
                )),
            })
            .collect()
    }

    /// The increment ids (the `increment` coordinate), checked to be strictly increasing.
    pub(super) fn increment_ids(&self) -> Result<Vec<i64>, NetcdfError> {
        let ids: Vec<i64> = self.values("increment", &["increment"])?;
        if let Some(w) = ids.windows(2).find(|w| w[0] >= w[1]) {
            return Err(layout(
                self.path,
                "increment",
                format!("ids not strictly increasing at {} then {}", w[0], w[1]),
            ));
        }
        Ok(ids)
    }

    /// The `status` of every increment.
    pub(super) fn statuses(&self) -> Result<Vec<i32>, NetcdfError> {
        self.values("status", &["increment"])
    }

    /// Which grains and contacts are present in the increments at positions `inc` (flat over
    /// `inc × grain` and `inc × contact`, as stored: 0 or 1).
    pub(super) fn presence(&self, inc: Range<usize>) -> Result<(Vec<i8>, Vec<i8>), NetcdfError> {
        Ok((
            self.values_in("grain_present", &["increment", "grain"], inc.clone())?,
            self.values_in("contact_present", &["increment", "contact"], inc)?,
        ))
    }

    /// The records of the increments at positions `inc` along the `increment` dimension, read
    /// with one call per variable for the whole range (`inc = 0..n` for the whole file; one
    /// position for the streaming merge). `ids`, `grain_ids` and `contacts` are the file's, as
    /// [`Self::increment_ids`] and [`Self::keys`] give them.
    pub(super) fn records(
        &self,
        meta: &ResultsMeta,
        d: usize,
        grain_ids: &[i64],
        contacts: &[ContactKey],
        ids: &[i64],
        inc: Range<usize>,
    ) -> Result<Vec<IncrementRecord>, NetcdfError> {
        let path = self.path;
        let (ng, nk) = (grain_ids.len(), contacts.len());
        let r = || inc.clone();
        let i1 = ["increment"];
        let applied: Vec<f64> = self.values_in("applied_load", &i1, r())?;
        let status: Vec<i32> = self.values_in("status", &i1, r())?;
        let messages = self.strings_in("status_message", "increment", r())?;
        // Files written before the digest was recorded have none: empty, "not recorded".
        let digests = if self.file.variable("input_digest").is_some() {
            self.strings_in("input_digest", "increment", r())?
        } else {
            vec![String::new(); inc.len()]
        };
        let counts: Vec<Vec<i64>> = [
            "n_grains",
            "n_contacts",
            "n_unknowns",
            "n_equations",
            "rank",
            "n_flagged",
        ]
        .iter()
        .map(|n| self.values_in(n, &i1, r()))
        .collect::<Result<_, _>>()?;
        let resid: Vec<f64> = self.values_in("relative_residual", &i1, r())?;
        let cond: Vec<f64> = self.values_in("condition_estimate", &i1, r())?;
        let tens = ["increment", "row", "col"];
        let msm: Vec<f64> = self.values_in("macro_stress_measured", &tens, r())?;
        let msr: Vec<f64> = self.values_in("macro_stress_reconstructed", &tens, r())?;
        let msa: Vec<f64> = self.values_in("macro_stress_applied", &tens, r())?;

        let ig = ["increment", "grain"];
        let gpresent: Vec<i8> = self.values_in("grain_present", &ig, r())?;
        let centroid: Vec<f64> =
            self.values_in("grain_centroid", &["increment", "grain", "component"], r())?;
        let volume: Vec<f64> = self.values_in("grain_volume", &ig, r())?;
        let gt = ["increment", "grain", "row", "col"];
        let gsm: Vec<f64> = self.values_in("grain_stress_measured", &gt, r())?;
        let gsr: Vec<f64> = self.values_in("grain_stress_reconstructed", &gt, r())?;
        let misfit: Vec<f64> = self.values_in("grain_misfit", &ig, r())?;
        let flagged: Vec<i8> = self.values_in("grain_flagged", &ig, r())?;

        let ic = ["increment", "contact"];
        let icc = ["increment", "contact", "component"];
        let cpresent: Vec<i8> = self.values_in("contact_present", &ic, r())?;
        let point: Vec<f64> = self.values_in("contact_point", &icc, r())?;
        let normal: Vec<f64> = self.values_in("contact_normal", &icc, r())?;
        let area: Vec<f64> = self.values_in("contact_area", &ic, r())?;
        let force: Vec<f64> = self.values_in("contact_force", &icc, r())?;
        let fstd: Vec<f64> = self.values_in("contact_force_std", &icc, r())?;
        let fnorm: Vec<f64> = self.values_in("contact_normal_force", &ic, r())?;
        let ftan: Vec<f64> = self.values_in("contact_tangential_force", &ic, r())?;

        let mut extras = Vec::new();
        for x in &meta.extra_variables {
            let dims: &[&str] = match x.kind {
                ExtraKind::Increment => &["increment"],
                ExtraKind::Grain => &["increment", "grain"],
                ExtraKind::Contact => &["increment", "contact"],
            };
            extras.push(self.values_in::<f64>(&x.name, dims, r())?);
        }
        let extra_of = |kind: ExtraKind, p: usize| -> BTreeMap<String, f64> {
            meta.extra_variables
                .iter()
                .zip(&extras)
                .filter(|(x, v)| x.kind == kind && !v[p].is_nan())
                .map(|(x, v)| (x.name.clone(), v[p]))
                .collect()
        };

        let present = |v: &[i8], p: usize, name: &str| -> Result<bool, NetcdfError> {
            match v[p] {
                0 => Ok(false),
                1 => Ok(true),
                x => Err(layout(
                    path,
                    name,
                    format!(
                        "value {x} at flat index {}, expected 0 or 1",
                        p + inc.start * if name == "grain_present" { ng } else { nk }
                    ),
                )),
            }
        };
        let mut increments = Vec::with_capacity(inc.len());
        // `k` is the position in the file, `q` in the range read.
        for (q, k) in inc.clone().enumerate() {
            let mut rec = IncrementRecord::new(ids[k]);
            rec.applied_load = opt(applied[q]);
            rec.status = status[q];
            rec.message = messages[q].clone();
            rec.input_digest = digests[q].clone();
            rec.n_grains = counts[0][q];
            rec.n_contacts = counts[1][q];
            rec.n_unknowns = counts[2][q];
            rec.n_equations = counts[3][q];
            rec.rank = counts[4][q];
            rec.n_flagged = counts[5][q];
            rec.relative_residual = resid[q];
            rec.condition_estimate = opt(cond[q]);
            rec.macro_stress_measured = mat(&msm[q * d * d..(q + 1) * d * d], d);
            rec.macro_stress_reconstructed = mat(&msr[q * d * d..(q + 1) * d * d], d);
            rec.macro_stress_applied = opt_mat(&msa[q * d * d..(q + 1) * d * d], d);
            rec.extra = extra_of(ExtraKind::Increment, q);
            for (g, &id) in grain_ids.iter().enumerate() {
                let p = q * ng + g;
                if !present(&gpresent, p, "grain_present")? {
                    continue;
                }
                let t = p * d * d..(p + 1) * d * d;
                rec.grains.push(GrainRecord {
                    id,
                    centroid: vec(&centroid[p * d..(p + 1) * d]),
                    volume: volume[p],
                    stress_measured: opt_mat(&gsm[t.clone()], d),
                    stress_reconstructed: opt_mat(&gsr[t], d),
                    misfit: opt(misfit[p]),
                    flagged: match flagged[p] {
                        -1 => None,
                        0 => Some(false),
                        1 => Some(true),
                        x => {
                            return Err(layout(
                                path,
                                "grain_flagged",
                                format!(
                                    "value {x} at flat index {}, expected 0, 1 or -1 (fill)",
                                    p + inc.start * ng
                                ),
                            ))
                        }
                    },
                    extra: extra_of(ExtraKind::Grain, p),
                });
            }
            for (c, key) in contacts.iter().enumerate() {
                let p = q * nk + c;
                if !present(&cpresent, p, "contact_present")? {
                    continue;
                }
                let s = p * d..(p + 1) * d;
                rec.contacts.push(ContactRecordOut {
                    key: key.clone(),
                    point: vec(&point[s.clone()]),
                    normal: opt_vec(&normal[s.clone()]),
                    area: opt(area[p]),
                    force: opt_vec(&force[s.clone()]),
                    force_std: opt_vec(&fstd[s]),
                    normal_force: opt(fnorm[p]),
                    tangential_force: opt(ftan[p]),
                    extra: extra_of(ExtraKind::Contact, p),
                });
            }
            increments.push(rec);
        }
        Ok(increments)
    }
}

/// Copies the strings netCDF allocated on a get and frees them.
pub(super) fn take_strings(mut ptrs: Vec<NcStr>) -> Vec<String> {
    let out = ptrs
        .iter()
        .map(|p| {
            if p.0.is_null() {
                String::new()
            } else {
                // SAFETY: netCDF returns NUL-terminated strings it allocated.
                unsafe { std::ffi::CStr::from_ptr(p.0) }
                    .to_string_lossy()
                    .into_owned()
            }
        })
        .collect();
    // SAFETY: the pointers came from netCDF's get and are freed once, here.
    unsafe { super::nc_free_string(ptrs.len(), ptrs.as_mut_ptr().cast()) };
    out
}

fn opt(x: f64) -> Option<f64> {
    (!x.is_nan()).then_some(x)
}

fn mat(v: &[f64], d: usize) -> Mat3 {
    let mut m = Mat3::zeros();
    for i in 0..d {
        for j in 0..d {
            m[(i, j)] = v[i * d + j];
        }
    }
    m
}

fn opt_mat(v: &[f64], d: usize) -> Option<Mat3> {
    (!v.iter().all(|x| x.is_nan())).then(|| mat(v, d))
}

fn vec(v: &[f64]) -> Vec3 {
    let mut out = Vec3::zeros();
    out.as_mut_slice()[..v.len()].copy_from_slice(v);
    out
}

fn opt_vec(v: &[f64]) -> Option<Vec3> {
    (!v.iter().all(|x| x.is_nan())).then(|| vec(v))
}
