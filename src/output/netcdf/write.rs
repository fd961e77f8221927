//! [`write_results`]: the netCDF-4 writer.
//!
//! Every variable gets `units` and `long_name` (and `standard_name` where CF has one), floats get
//! `_FillValue` NaN, and the file is written to a temporary path and renamed into place. Nothing
//! time-dependent is written, so equal [`ResultsFile`]s give files equal in content.
//!
//! The file is written in two stages shared by [`write_results`] (a [`ResultsFile`] in memory)
//! and the streaming [`write_results_from`](super::write_results_from) (increments read one at a
//! time from other files): [`Writer::define`] (attributes, dimensions, every variable, the
//! coordinates), then [`Writer::put_increment`] for each increment, one slice of the unlimited
//! `increment` dimension each.

use std::collections::{HashMap, HashSet};
use std::ops::Range;
use std::path::Path;

use ::netcdf::{AttributeValue, FileMut, NcTypeDescriptor};

use super::{
    invalid, ContactKey, ExtraKind, IncrementRecord, NcStr, NetcdfError, ResultsFile, ResultsMeta,
    FORMAT,
};
use crate::output::atomic::{finish_atomic, temp_path_for};
use crate::tensor::{Mat3, Vec3};

/// Names the writer uses itself; extra variables may not take them.
pub(crate) const BUILTIN_NAMES: &[&str] = &[
    "increment",
    "grain",
    "contact",
    "component",
    "row",
    "col",
    "contact_grain_a",
    "contact_grain_b",
    "contact_boundary",
    "contact_label",
    "applied_load",
    "status",
    "status_message",
    "input_digest",
    "n_grains",
    "n_contacts",
    "n_unknowns",
    "n_equations",
    "rank",
    "n_flagged",
    "relative_residual",
    "condition_estimate",
    "macro_stress_measured",
    "macro_stress_reconstructed",
    "macro_stress_applied",
    "grain_present",
    "grain_centroid",
    "grain_volume",
    "grain_stress_measured",
    "grain_stress_reconstructed",
    "grain_misfit",
    "grain_flagged",
    "contact_present",
    "contact_point",
    "contact_normal",
    "contact_area",
    "contact_force",
    "contact_force_std",
    "contact_normal_force",
    "contact_tangential_force",
];

/// The attribute that marks an extra variable and says where it lives.
pub(crate) const EXTRA_ATTR: &str = "grainforce_extra";

pub(crate) fn is_name(s: &str) -> bool {
    let mut c = s.chars();
    matches!(c.next(), Some(ch) if ch.is_ascii_alphabetic())
        && s.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '_')
}

/// Writes `r` to `path` as a netCDF-4 file (layout in `schemas/results.cdl`), atomically: on any
/// error no file is left at `path` beyond the one that was there before.
///
/// `r` must be in the canonical form of [`ResultsFile`] (as built by
/// [`ResultsFile::from_increments`]); otherwise an [`NetcdfError::Invalid`] says what is wrong.
/// The increments are written one slice of the `increment` dimension at a time, by the same code
/// as the streaming [`write_results_from`](super::write_results_from), so both give the same file.
pub fn write_results(path: &Path, r: &ResultsFile) -> Result<(), NetcdfError> {
    write_form(path, r, Form::Full)
}

fn write_form(path: &Path, r: &ResultsFile, form: Form) -> Result<(), NetcdfError> {
    let positions = validate(path, r)?;
    let _serialised = super::library_lock();
    super::quiet_hdf5();
    // As in the streaming write: each chunk (one increment) is written once.
    let _cache = super::SmallChunkCache::new();
    let layout = Layout {
        meta: &r.meta,
        dim: r.dim,
        grain_ids: &r.grain_ids,
        contacts: &r.contacts,
    };
    write_atomically(path, &layout, form, |w| {
        for (k, (inc, at)) in r.increments.iter().zip(&positions).enumerate() {
            w.put_increment(k, inc, at)?;
        }
        Ok(())
    })
}

/// Writes `r` to `path` as a checkpoint: the results file of [`write_results`] but for two
/// things that make it several times cheaper to write and that no reader sees
/// ([`read_results`](super::read_results), [`read_index`](super::read_index) and
/// [`read_increment`](super::read_increment) give the same values back).
///
/// - The contacts' boundaries are an integer variable `contact_boundary_index(contact)` (−1 for a
///   grain–grain contact) into the global attribute `grainforce_checkpoint_boundaries` (the
///   boundary names, sorted), instead of the `NC_STRING` variables `contact_boundary` and
///   `contact_label`. Why: HDF5 writes a variable-length string by reading the fill value's heap
///   object back and removing it, element by element (`H5HG_remove`, a `memmove` of the heap
///   collection each), 0.12 s per 30,000 contacts and variable, and netCDF refuses `NC_NOFILL`
///   for strings; a checkpoint is written for every increment.
/// - No deflate: a checkpoint lives until the run's output is in place, and compressing the same
///   values again in the output is what the output's size needs.
///
/// The output of a run ([`write_results_from`](super::write_results_from),
/// [`LiveResults`](super::LiveResults)) is always a full results file.
pub fn write_checkpoint(path: &Path, r: &ResultsFile) -> Result<(), NetcdfError> {
    write_form(path, r, Form::Checkpoint)
}

/// What a [`Writer`] writes: a results file as documented, or a checkpoint
/// ([`write_checkpoint`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Form {
    /// The documented results file (`docs/results-file.md`, `schemas/results.cdl`).
    Full,
    /// Contact boundaries as indices, no labels, no deflate.
    Checkpoint,
}

/// The global attribute of a checkpoint that lists the boundary names `contact_boundary_index`
/// points into.
pub(crate) const CHECKPOINT_BOUNDARIES: &str = "grainforce_checkpoint_boundaries";

/// The variable of a checkpoint that replaces `contact_boundary` and `contact_label`.
pub(crate) const CHECKPOINT_BOUNDARY_INDEX: &str = "contact_boundary_index";

/// Where the grains and contacts of one increment go along the file's `grain` and `contact`
/// dimensions, in the increment's order ([`locate_increment`]).
pub(super) struct Positions {
    pub(super) grains: Vec<usize>,
    pub(super) contacts: Vec<usize>,
    /// Per contact record, whether the union holds it the other way round ([`super::one_way`]):
    /// its force and normal are then written negated. Empty: none is.
    pub(super) flipped: Vec<bool>,
}

/// The position in `layout` (strictly increasing) of each of `keys`, found by one merge walk
/// (no hashing), if `keys` is strictly increasing too and every key is in `layout`; `None`
/// otherwise (the caller then finds out which, by hashing).
pub(super) fn merge_positions<'k, T: Ord + 'k>(layout: &[T], keys: impl ExactSizeIterator<Item = &'k T>) -> Option<Vec<usize>> {
    let mut out = Vec::with_capacity(keys.len());
    let mut j = 0;
    let mut prev: Option<&T> = None;
    for k in keys {
        if prev.is_some_and(|p| p >= k) {
            return None;
        }
        j += layout[j..].partition_point(|x| x < k);
        if layout.get(j) != Some(k) {
            return None;
        }
        out.push(j);
        j += 1;
        prev = Some(k);
    }
    Some(out)
}

/// Creates a results file of `form` at `tmp` and defines everything of `layout` (with its
/// coordinates written). The caller holds [`super::library_lock`]; on error the caller removes
/// `tmp`.
pub(super) fn create<'p>(
    tmp: &'p Path,
    layout: &Layout<'p>,
    form: Form,
) -> Result<Writer<'p>, NetcdfError> {
    let file = nc(
        tmp,
        ::netcdf::create_with(tmp, ::netcdf::Options::NETCDF4),
        || "create".into(),
    )?;
    let mut w = Writer {
        path: tmp,
        file,
        meta: layout.meta,
        form,
        d: layout.dim,
        ng: layout.grain_ids.len(),
        nk: layout.contacts.len(),
    };
    w.define(layout)?;
    Ok(w)
}

/// Creates the file (a temporary beside `path`), defines everything of `layout` and writes its
/// coordinates, lets `increments` write the increments, closes the file and renames it to `path`.
/// On any error the temporary is removed and `path` is untouched. The caller holds
/// [`super::library_lock`].
pub(super) fn write_atomically(
    path: &Path,
    layout: &Layout<'_>,
    form: Form,
    increments: impl FnOnce(&mut Writer<'_>) -> Result<(), NetcdfError>,
) -> Result<(), NetcdfError> {
    let tmp = temp_path_for(path);
    let _ = std::fs::remove_file(&tmp);
    let res = (|| {
        let mut w = create(&tmp, layout, form)?;
        increments(&mut w)?;
        let Writer { file, .. } = w;
        nc(&tmp, file.close(), || "close".into())
    })();
    match res {
        Ok(()) => {
            finish_atomic(&tmp, path)?;
            // Written here: the readers need not probe it (`guard`).
            super::guard::trust(path);
            Ok(())
        }
        Err(e) => {
            let e = super::explain_write_failure(e, &tmp);
            let _ = std::fs::remove_file(&tmp);
            // Name the target, not the temporary file, in the message.
            Err(e.renamed(&tmp, path))
        }
    }
}

pub(crate) fn nc<T>(
    path: &Path,
    r: ::netcdf::Result<T>,
    context: impl FnOnce() -> String,
) -> Result<T, NetcdfError> {
    r.map_err(|source| NetcdfError::Library {
        path: path.to_path_buf(),
        context: context(),
        source,
    })
}

/// Checks `r` and gives where each increment's grains and contacts go.
fn validate(path: &Path, r: &ResultsFile) -> Result<Vec<Positions>, NetcdfError> {
    validate_layout(
        path,
        &Layout {
            meta: &r.meta,
            dim: r.dim,
            grain_ids: &r.grain_ids,
            contacts: &r.contacts,
        },
    )?;
    if let Some(w) = r.increments.windows(2).find(|w| w[0].id >= w[1].id) {
        return Err(invalid(
            path,
            format!(
                "increment ids not strictly increasing at {} then {}",
                w[0].id, w[1].id
            ),
        ));
    }
    r.increments
        .iter()
        .map(|inc| locate_increment(path, &r.meta, inc, &r.grain_ids, &r.contacts))
        .collect()
}

/// Checks what a file declares before any increment: dimension, ids and keys strictly increasing,
/// valid contact keys and metadata names.
pub(super) fn validate_layout(path: &Path, l: &Layout<'_>) -> Result<(), NetcdfError> {
    let bad = |m: String| Err(invalid(path, m));
    if l.dim != 2 && l.dim != 3 {
        return bad(format!("dimension must be 2 or 3, found {}", l.dim));
    }
    if let Some(w) = l.grain_ids.windows(2).find(|w| w[0] >= w[1]) {
        return bad(format!("grain ids not strictly increasing at {} then {} (build with ResultsFile::from_increments)", w[0], w[1]));
    }
    if let Some(c) = l.contacts.iter().find(|c| !c.is_valid()) {
        return bad(format!(
            "contact {c:?} must have exactly one of grain_b and a non-empty boundary name"
        ));
    }
    if let Some(w) = l.contacts.windows(2).find(|w| w[0] >= w[1]) {
        return bad(format!("contacts not strictly increasing at {} then {} (build with ResultsFile::from_increments)", w[0], w[1]));
    }
    let m = l.meta;
    let mut keys = HashSet::new();
    for (k, _) in &m.solver_settings {
        if !is_name(k) {
            return bad(format!(
                "solver setting name '{k}' must be letters, digits and '_', starting with a letter"
            ));
        }
        if !keys.insert(k) {
            return bad(format!("solver setting '{k}' given twice"));
        }
    }
    let mut codes = HashSet::new();
    for (c, meaning) in &m.status_meanings {
        if meaning.is_empty() || meaning.chars().any(char::is_whitespace) {
            return bad(format!("status meaning '{meaning}' of code {c} must be one word (CF flag_meanings), e.g. rank_deficient"));
        }
        if !codes.insert(c) {
            return bad(format!("status code {c} given twice"));
        }
    }
    let mut names = HashSet::new();
    for x in &m.extra_variables {
        if !is_name(&x.name) || BUILTIN_NAMES.contains(&x.name.as_str()) {
            return bad(format!(
                "extra variable name '{}' must be letters, digits and '_' and not a built-in name",
                x.name
            ));
        }
        if !names.insert(x.name.as_str()) {
            return bad(format!("extra variable '{}' declared twice", x.name));
        }
    }
    Ok(())
}

/// Checks one increment against the file's declarations and keys (`grain_ids`, `contacts`: the
/// file's coordinates, strictly increasing) and gives where its grains and contacts go. A record in
/// canonical order (as [`ResultsFile::from_increments`] and the readers give them) is placed by a
/// merge walk; any other is checked by hashing, which names the grain or contact at fault.
pub(super) fn locate_increment(
    path: &Path,
    m: &ResultsMeta,
    inc: &IncrementRecord,
    grain_ids: &[i64],
    contacts: &[ContactKey],
) -> Result<Positions, NetcdfError> {
    let bad = |m: String| Err(invalid(path, m));
    let declared = |kind: ExtraKind, key: &str| {
        m.extra_variables
            .iter()
            .any(|x| x.kind == kind && x.name == key)
    };
    if !m.status_meanings.is_empty() && !m.status_meanings.iter().any(|(c, _)| *c == inc.status) {
        return bad(format!(
            "increment {}: status {} has no meaning in meta.status_meanings (the file's flag_values)",
            inc.id, inc.status
        ));
    }
    if let Some(k) = inc
        .extra
        .keys()
        .find(|k| !declared(ExtraKind::Increment, k))
    {
        return bad(format!("increment {}: extra value '{k}' is not declared in meta.extra_variables as per-increment", inc.id));
    }
    for g in &inc.grains {
        if let Some(k) = g.extra.keys().find(|k| !declared(ExtraKind::Grain, k)) {
            return bad(format!(
                "increment {} grain {}: extra value '{k}' is not declared as per-grain",
                inc.id, g.id
            ));
        }
    }
    for c in &inc.contacts {
        if let Some(k) = c.extra.keys().find(|k| !declared(ExtraKind::Contact, k)) {
            return bad(format!(
                "increment {} contact {}: extra value '{k}' is not declared as per-contact",
                inc.id, c.key
            ));
        }
    }
    let grains = match merge_positions(grain_ids, inc.grains.iter().map(|g| &g.id)) {
        Some(p) => p,
        None => hashed_positions(grain_ids, inc.grains.iter().map(|g| &g.id)).map_err(|(g, twice)| {
            invalid(path, format!("increment {}: grain {g} {}", inc.id, if twice { "appears twice" } else { "is not in grain_ids" }))
        })?,
    };
    let (contacts, flipped) = match merge_positions(contacts, inc.contacts.iter().map(|c| &c.key)) {
        Some(p) => (p, Vec::new()),
        None => oriented_positions(contacts, inc.contacts.iter().map(|c| &c.key)).map_err(|(c, twice)| {
            invalid(path, format!("increment {}: contact {c} {}", inc.id, if twice { "appears twice" } else { "is not in contacts" }))
        })?,
    };
    Ok(Positions { grains, contacts, flipped })
}

/// [`hashed_positions`] for contact keys, where a grain–grain key absent from `union` may be
/// there reversed ([`super::one_way`]): the positions, and which records are held reversed.
fn oriented_positions<'k>(union: &[ContactKey], keys: impl Iterator<Item = &'k ContactKey>) -> Result<(Vec<usize>, Vec<bool>), (ContactKey, bool)> {
    let at: HashMap<&ContactKey, usize> = union.iter().enumerate().map(|(i, k)| (k, i)).collect();
    let mut seen = HashSet::new();
    let (mut out, mut flipped) = (Vec::new(), Vec::new());
    for k in keys {
        let (p, flip) = match at.get(k) {
            Some(&p) => (p, false),
            None => match k.reversed().and_then(|r| at.get(&r).copied()) {
                Some(p) => (p, true),
                None => return Err((k.clone(), false)),
            },
        };
        if !seen.insert(p) {
            return Err((k.clone(), true));
        }
        out.push(p);
        flipped.push(flip);
    }
    Ok((out, flipped))
}

/// Where each of `keys` is in `union`, by hashing (records out of canonical order); the key at
/// fault and whether it appears twice (else: it is not in `union`).
fn hashed_positions<'u, 'k, K: Eq + std::hash::Hash + Clone>(union: &'u [K], keys: impl Iterator<Item = &'k K>) -> Result<Vec<usize>, (K, bool)>
where
    K: 'k,
{
    let at: HashMap<&K, usize> = union.iter().enumerate().map(|(i, k)| (k, i)).collect();
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for k in keys {
        let Some(&p) = at.get(k) else { return Err((k.clone(), false)) };
        if !seen.insert(k) {
            return Err((k.clone(), true));
        }
        out.push(p);
    }
    Ok(out)
}

/// What a file declares before its increments: the metadata, the spatial dimension and the
/// grain and contact coordinates (sorted, strictly increasing).
pub(super) struct Layout<'a> {
    pub(super) meta: &'a ResultsMeta,
    pub(super) dim: usize,
    pub(super) grain_ids: &'a [i64],
    pub(super) contacts: &'a [ContactKey],
}

/// Attributes of one variable.
struct Attrs<'s> {
    units: &'s str,
    long_name: &'s str,
    standard_name: Option<&'s str>,
    more: Vec<(&'s str, AttributeValue)>,
}

fn attrs<'s>(units: &'s str, long_name: &'s str) -> Attrs<'s> {
    Attrs {
        units,
        long_name,
        standard_name: None,
        more: Vec::new(),
    }
}

impl<'s> Attrs<'s> {
    fn standard(mut self, name: &'s str) -> Self {
        self.standard_name = Some(name);
        self
    }
    fn with(mut self, name: &'s str, v: impl Into<AttributeValue>) -> Self {
        self.more.push((name, v.into()));
        self
    }
}

/// Writes one file: [`Writer::define`] once, then [`Writer::put_increment`] for each increment
/// in order.
pub(super) struct Writer<'p> {
    path: &'p Path,
    file: FileMut,
    meta: &'p ResultsMeta,
    form: Form,
    d: usize,
    ng: usize,
    nk: usize,
}

const ROW_COL: [&str; 3] = ["x", "y", "z"];

impl<'p> Writer<'p> {
    /// A writer of the full form for `file`, already defined with a layout of these sizes (what
    /// [`create`] gave and [`Writer::into_file`] took back).
    pub(super) fn of_file(
        tmp: &'p Path,
        file: FileMut,
        meta: &'p ResultsMeta,
        dim: usize,
        ng: usize,
        nk: usize,
    ) -> Writer<'p> {
        Writer {
            path: tmp,
            file,
            meta,
            form: Form::Full,
            d: dim,
            ng,
            nk,
        }
    }

    /// The open file.
    pub(super) fn into_file(self) -> FileMut {
        self.file
    }
}

impl Writer<'_> {
    fn global(&mut self, name: &str, v: impl Into<AttributeValue>) -> Result<(), NetcdfError> {
        nc(
            self.path,
            self.file.add_attribute(name, v).map(|_| ()),
            || format!("global attribute '{name}'"),
        )
    }

    fn dim(&mut self, name: &str, len: usize) -> Result<(), NetcdfError> {
        nc(
            self.path,
            self.file.add_dimension(name, len).map(|_| ()),
            || format!("dimension '{name}'"),
        )
    }

    /// Defines a numeric variable with its attributes (no values).
    fn def<T: NcTypeDescriptor + Copy>(
        &mut self,
        name: &str,
        dims: &[&str],
        a: Attrs<'_>,
        fill: Option<T>,
    ) -> Result<(), NetcdfError> {
        let path = self.path;
        let ctx = |what: &str| format!("variable '{name}': {what}");
        let mut var = nc(path, self.file.add_variable::<T>(name, dims), || {
            ctx("define")
        })?;
        if dims.len() >= 2 && self.form == Form::Full {
            // Deflate is deterministic and shrinks the mostly-NaN union arrays a lot.
            nc(path, var.set_compression(4, true), || {
                ctx("set compression")
            })?;
        }
        if let Some(f) = fill {
            nc(path, var.set_fill_value(f), || ctx("set _FillValue"))?;
        }
        put_attrs(path, name, &mut var, a)
    }

    fn def_f64(&mut self, name: &str, dims: &[&str], a: Attrs<'_>) -> Result<(), NetcdfError> {
        self.def(name, dims, a, Some(f64::NAN))
    }

    fn def_strings(&mut self, name: &str, dim: &str, a: Attrs<'_>) -> Result<(), NetcdfError> {
        let path = self.path;
        let mut var = nc(path, self.file.add_string_variable(name, &[dim]), || {
            format!("variable '{name}': define")
        })?;
        put_attrs(path, name, &mut var, a)
    }

    /// Writes `data` (C order) into `name` at `ext`, one range per dimension.
    fn put<T: NcTypeDescriptor + Copy>(
        &mut self,
        name: &str,
        ext: Vec<Range<usize>>,
        data: &[T],
    ) -> Result<(), NetcdfError> {
        debug_assert_eq!(ext.iter().map(|r| r.len()).product::<usize>(), data.len(), "{name}");
        if data.is_empty() {
            return Ok(());
        }
        let path = self.path;
        let mut var = self.file.variable_mut(name).ok_or_else(|| {
            invalid(path, format!("variable '{name}' is written before it is defined"))
        })?;
        nc(path, var.put_values(data, ext), || {
            format!("variable '{name}': write values")
        })
    }

    /// Writes the slice at position `k` of a variable whose first dimension is `increment` and
    /// whose other dimensions have the lengths `rest`.
    fn put_at<T: NcTypeDescriptor + Copy>(
        &mut self,
        name: &str,
        k: usize,
        rest: &[usize],
        data: &[T],
    ) -> Result<(), NetcdfError> {
        let ext = std::iter::once(k..k + 1)
            .chain(rest.iter().map(|&n| 0..n))
            .collect();
        self.put(name, ext, data)
    }

    /// Writes strings into `name` at `range` in one call: one `put_string` per element costs an
    /// HDF5 heap update each (seconds for ten thousand contacts).
    fn put_strings(
        &mut self,
        name: &str,
        range: Range<usize>,
        data: &[String],
    ) -> Result<(), NetcdfError> {
        if data.is_empty() {
            return Ok(());
        }
        let path = self.path;
        let ctx = || format!("variable '{name}': write values");
        let owned: Vec<std::ffi::CString> = data
            .iter()
            .map(|s| std::ffi::CString::new(s.as_str()))
            .collect::<Result<_, _>>()
            .map_err(|e| NetcdfError::Library {
                path: path.to_path_buf(),
                context: ctx(),
                source: ::netcdf::Error::NulError(e),
            })?;
        let ptrs: Vec<NcStr> = owned.iter().map(|c| NcStr(c.as_ptr().cast_mut())).collect();
        let mut var = self.file.variable_mut(name).ok_or_else(|| {
            invalid(path, format!("variable '{name}' is written before it is defined"))
        })?;
        nc(path, var.put_values(&ptrs, range), ctx)
    }

    /// The global attributes, the dimensions, every variable's definition and the values of the
    /// coordinates that do not depend on the increments (`grain`, `component`, `row`, `col`, the
    /// contact keys and labels).
    pub(super) fn define(&mut self, l: &Layout<'_>) -> Result<(), NetcdfError> {
        let m = l.meta;
        let d = l.dim;
        let (ng, nk) = (l.grain_ids.len(), l.contacts.len());

        self.global("Conventions", "CF-1.10")?;
        self.global("grainforce_format", FORMAT)?;
        self.global("title", m.title.as_str())?;
        self.global("campaign", m.campaign.as_str())?;
        self.global("source", m.source.as_str())?;
        self.global("history", m.history.as_str())?;
        self.global("sign_conventions", m.conventions.as_str())?;
        self.global("spatial_dimension", d as i32)?;
        for (k, v) in &m.solver_settings {
            self.global(&format!("solver_{k}"), v.as_str())?;
        }

        nc(
            self.path,
            self.file.add_unlimited_dimension("increment").map(|_| ()),
            || "dimension 'increment'".into(),
        )?;
        self.dim("grain", ng)?;
        self.dim("contact", nk)?;
        self.dim("component", d)?;
        self.dim("row", d)?;
        self.dim("col", d)?;

        // Coordinates and labels.
        self.def::<i64>(
            "increment",
            &["increment"],
            // Not `axis = "T"`: CF reserves that for time coordinates, with time units.
            attrs("1", "increment (load step) id"),
            None,
        )?;
        self.def::<i64>("grain", &["grain"], attrs("1", "grain id"), None)?;
        self.put("grain", vec![0..ng], l.grain_ids)?;
        let labels: Vec<String> = ROW_COL[..d].iter().map(|s| s.to_string()).collect();
        for (name, long_name) in [
            ("component", "vector component (laboratory frame)"),
            ("row", "tensor row (laboratory frame)"),
            ("col", "tensor column (laboratory frame)"),
        ] {
            self.def_strings(name, name, attrs("1", long_name))?;
            self.put_strings(name, 0..d, &labels)?;
        }
        let ga: Vec<i64> = l.contacts.iter().map(|c| c.grain_a).collect();
        let gb: Vec<i64> = l.contacts.iter().map(|c| c.grain_b.unwrap_or(-1)).collect();
        self.def::<i64>(
            "contact_grain_a",
            &["contact"],
            attrs("1", "id of grain_a, the grain the contact force acts on"),
            None,
        )?;
        self.put("contact_grain_a", vec![0..nk], &ga)?;
        self.def::<i64>(
            "contact_grain_b",
            &["contact"],
            attrs(
                "1",
                "id of grain_b, the grain exerting the contact force; -1 for a boundary contact",
            ),
            None,
        )?;
        self.put("contact_grain_b", vec![0..nk], &gb)?;
        match self.form {
            Form::Full => {
                let bn: Vec<String> = l
                    .contacts
                    .iter()
                    .map(|c| c.boundary.clone().unwrap_or_default())
                    .collect();
                let cl: Vec<String> = l.contacts.iter().map(|c| c.to_string()).collect();
                self.def_strings(
                    "contact_boundary",
                    "contact",
                    attrs(
                        "1",
                        "name of the boundary exerting the contact force; empty for a grain-grain contact",
                    ),
                )?;
                self.put_strings("contact_boundary", 0..nk, &bn)?;
                self.def_strings(
                    "contact_label",
                    "contact",
                    attrs("1", "contact label grain_a-grain_b or grain_a-boundary"),
                )?;
                self.put_strings("contact_label", 0..nk, &cl)?;
            }
            Form::Checkpoint => {
                let names: Vec<String> = l
                    .contacts
                    .iter()
                    .filter_map(|c| c.boundary.clone())
                    .collect::<std::collections::BTreeSet<String>>()
                    .into_iter()
                    .collect();
                let index: Vec<i32> = l
                    .contacts
                    .iter()
                    .map(|c| {
                        c.boundary.as_ref().map_or(-1, |b| {
                            names.binary_search(b).map_or(-1, |k| k as i32)
                        })
                    })
                    .collect();
                if !names.is_empty() {
                    self.global(CHECKPOINT_BOUNDARIES, AttributeValue::Strs(names))?;
                }
                self.def::<i32>(
                    CHECKPOINT_BOUNDARY_INDEX,
                    &["contact"],
                    attrs(
                        "1",
                        "index into the global attribute grainforce_checkpoint_boundaries of the boundary exerting the contact force; -1 for a grain-grain contact",
                    ),
                    None,
                )?;
                self.put(CHECKPOINT_BOUNDARY_INDEX, vec![0..nk], &index)?;
            }
        }

        // Per increment.
        let inc = ["increment"];
        self.def_f64(
            "applied_load",
            &inc,
            attrs("N", "applied load (load cell); NaN where not given"),
        )?;
        let mut sa = attrs("1", "status of the increment's solve (0 = ok)").standard("status_flag");
        if !m.status_meanings.is_empty() {
            sa = sa
                .with(
                    "flag_values",
                    m.status_meanings
                        .iter()
                        .map(|(c, _)| *c)
                        .collect::<Vec<i32>>(),
                )
                .with(
                    "flag_meanings",
                    m.status_meanings
                        .iter()
                        .map(|(_, s)| s.as_str())
                        .collect::<Vec<_>>()
                        .join(" "),
                );
        }
        self.def::<i32>("status", &inc, sa, None)?;
        self.def_strings(
            "status_message",
            "increment",
            attrs(
                "1",
                "why the increment failed, or warnings; empty when all went well",
            ),
        )?;
        self.def_strings(
            "input_digest",
            "increment",
            attrs(
                "1",
                "hashes of what the increment was computed from (settings, fabric, stress, entry), which run --resume compares; empty where not recorded",
            ),
        )?;
        for (name, long_name) in COUNTS {
            self.def::<i64>(name, &inc, attrs("1", long_name), None)?;
        }
        self.def_f64(
            "relative_residual",
            &inc,
            attrs("1", "relative residual |W(K f - b)| / |W b|"),
        )?;
        self.def_f64(
            "condition_estimate",
            &inc,
            attrs("1", "estimated condition number of the row-scaled K"),
        )?;
        let tens = ["increment", "row", "col"];
        self.def_f64("macro_stress_measured", &tens, attrs("Pa", "macroscopic stress from the measured grain stresses, (1/V) sum V_p sigma_p with V the specimen volume (Eq. 11), tension positive"))?;
        self.def_f64(
            "macro_stress_reconstructed",
            &tens,
            attrs(
                "Pa",
                "macroscopic stress from the solved contact forces (Eq. 12), tension positive",
            ),
        )?;
        self.def_f64("macro_stress_applied", &tens, attrs("Pa", "macroscopic stress applied by the load cell or boundaries, tension positive; NaN where unknown"))?;

        // Per grain.
        let ig = ["increment", "grain"];
        self.def::<i8>(
            "grain_present",
            &ig,
            attrs("1", "1 if the grain is in the increment, else 0")
                .with("flag_values", vec![0i8, 1])
                .with("flag_meanings", "absent present"),
            None,
        )?;
        self.def_f64(
            "grain_centroid",
            &["increment", "grain", "component"],
            attrs("m", "grain centroid"),
        )?;
        self.def_f64("grain_volume", &ig, attrs("m3", "grain volume"))?;
        let gt = ["increment", "grain", "row", "col"];
        self.def_f64(
            "grain_stress_measured",
            &gt,
            attrs(
                "Pa",
                "grain-averaged stress from the measured strain by Hooke's law, tension positive",
            ),
        )?;
        self.def_f64(
            "grain_stress_reconstructed",
            &gt,
            attrs(
                "Pa",
                "grain-averaged stress from the solved contact forces (Eq. 5), tension positive",
            ),
        )?;
        self.def_f64(
            "grain_misfit",
            &ig,
            attrs("1", "normalised residual of the grain's equations"),
        )?;
        self.def(
            "grain_flagged",
            &ig,
            attrs("1", "1 if the grain is flagged as mis-measured, 0 if not")
                .standard("quality_flag")
                .with("flag_values", vec![0i8, 1])
                .with("flag_meanings", "not_flagged flagged")
                .with("flag_rule", m.flag_rule.as_str()),
            Some(-1i8),
        )?;

        // Per contact.
        let ic = ["increment", "contact"];
        let icc = ["increment", "contact", "component"];
        self.def::<i8>(
            "contact_present",
            &ic,
            attrs("1", "1 if the contact is in the increment, else 0")
                .with("flag_values", vec![0i8, 1])
                .with("flag_meanings", "absent present"),
            None,
        )?;
        self.def_f64("contact_point", &icc, attrs("m", "contact point"))?;
        self.def_f64(
            "contact_normal",
            &icc,
            attrs(
                "1",
                "unit contact normal from grain_a towards grain_b or into the boundary",
            ),
        )?;
        self.def_f64(
            "contact_area",
            &ic,
            attrs(
                "m2",
                "contact area (from the CT interface); NaN where unknown",
            ),
        )?;
        self.def_f64(
            "contact_force",
            &icc,
            attrs(
                "N",
                "contact force on grain_a exerted by grain_b or the boundary",
            ),
        )?;
        self.def_f64(
            "contact_force_std",
            &icc,
            attrs("N", "standard deviation of each component of contact_force"),
        )?;
        self.def_f64(
            "contact_normal_force",
            &ic,
            attrs("N", "normal contact force -f.n, positive in compression"),
        )?;
        self.def_f64(
            "contact_tangential_force",
            &ic,
            attrs(
                "N",
                "magnitude of the tangential contact force |f - (f.n) n|",
            ),
        )?;

        // Declared extras, in declaration order.
        for x in &m.extra_variables {
            let dims: &[&str] = match x.kind {
                ExtraKind::Increment => &["increment"],
                ExtraKind::Grain => &["increment", "grain"],
                ExtraKind::Contact => &["increment", "contact"],
            };
            self.def_f64(
                &x.name,
                dims,
                attrs(&x.units, &x.long_name).with(EXTRA_ATTR, x.kind.as_str()),
            )?;
        }
        Ok(())
    }

    /// Writes increment `inc` as the slice at position `k` of every per-increment variable; `at`
    /// gives the index of each of its grains and contacts along `grain` and `contact`
    /// ([`locate_increment`]).
    /// Holds one increment's slices (the size of the unions) and nothing else.
    pub(super) fn put_increment(
        &mut self,
        k: usize,
        inc: &IncrementRecord,
        at: &Positions,
    ) -> Result<(), NetcdfError> {
        let (d, ng, nk) = (self.d, self.ng, self.nk);
        self.put_at("increment", k, &[], &[inc.id])?;
        self.put_at(
            "applied_load",
            k,
            &[],
            &[inc.applied_load.unwrap_or(f64::NAN)],
        )?;
        self.put_at("status", k, &[], &[inc.status])?;
        self.put_strings("status_message", k..k + 1, std::slice::from_ref(&inc.message))?;
        self.put_strings("input_digest", k..k + 1, std::slice::from_ref(&inc.input_digest))?;
        let counts = [
            inc.n_grains,
            inc.n_contacts,
            inc.n_unknowns,
            inc.n_equations,
            inc.rank,
            inc.n_flagged,
        ];
        for ((name, _), v) in COUNTS.iter().zip(counts) {
            self.put_at(name, k, &[], &[v])?;
        }
        self.put_at("relative_residual", k, &[], &[inc.relative_residual])?;
        self.put_at(
            "condition_estimate",
            k,
            &[],
            &[inc.condition_estimate.unwrap_or(f64::NAN)],
        )?;
        let mut buf = Vec::with_capacity(d * d);
        push_mat(&mut buf, Some(&inc.macro_stress_measured), d);
        self.put_at("macro_stress_measured", k, &[d, d], &buf)?;
        buf.clear();
        push_mat(&mut buf, Some(&inc.macro_stress_reconstructed), d);
        self.put_at("macro_stress_reconstructed", k, &[d, d], &buf)?;
        buf.clear();
        push_mat(&mut buf, inc.macro_stress_applied.as_ref(), d);
        self.put_at("macro_stress_applied", k, &[d, d], &buf)?;

        // Per grain: scattered into the union's order, NaN (or 0, -1) where absent.
        let mut present = vec![0i8; ng];
        let mut centroid = vec![f64::NAN; ng * d];
        let mut volume = vec![f64::NAN; ng];
        let mut sm = vec![f64::NAN; ng * d * d];
        let mut sr = vec![f64::NAN; ng * d * d];
        let mut misfit = vec![f64::NAN; ng];
        let mut flagged = vec![-1i8; ng];
        for (g, &p) in inc.grains.iter().zip(&at.grains) {
            present[p] = 1;
            put_vec(&mut centroid[p * d..(p + 1) * d], Some(&g.centroid));
            volume[p] = g.volume;
            put_mat(
                &mut sm[p * d * d..(p + 1) * d * d],
                g.stress_measured.as_ref(),
                d,
            );
            put_mat(
                &mut sr[p * d * d..(p + 1) * d * d],
                g.stress_reconstructed.as_ref(),
                d,
            );
            misfit[p] = g.misfit.unwrap_or(f64::NAN);
            flagged[p] = g.flagged.map_or(-1, i8::from);
        }
        self.put_at("grain_present", k, &[ng], &present)?;
        self.put_at("grain_centroid", k, &[ng, d], &centroid)?;
        self.put_at("grain_volume", k, &[ng], &volume)?;
        self.put_at("grain_stress_measured", k, &[ng, d, d], &sm)?;
        self.put_at("grain_stress_reconstructed", k, &[ng, d, d], &sr)?;
        self.put_at("grain_misfit", k, &[ng], &misfit)?;
        self.put_at("grain_flagged", k, &[ng], &flagged)?;
        drop((centroid, sm, sr));

        // Per contact.
        let mut present = vec![0i8; nk];
        let mut point = vec![f64::NAN; nk * d];
        let mut normal = vec![f64::NAN; nk * d];
        let mut force = vec![f64::NAN; nk * d];
        let mut fstd = vec![f64::NAN; nk * d];
        let mut area = vec![f64::NAN; nk];
        let mut fnorm = vec![f64::NAN; nk];
        let mut ftan = vec![f64::NAN; nk];
        for (i, (c, &p)) in inc.contacts.iter().zip(&at.contacts).enumerate() {
            present[p] = 1;
            let s = p * d..(p + 1) * d;
            // Held the other way round in the file: the force on, and normal from, the other grain.
            let flip = at.flipped.get(i).copied().unwrap_or(false);
            let signed = |v: Option<&Vec3>| v.map(|v| if flip { -v } else { *v });
            put_vec(&mut point[s.clone()], Some(&c.point));
            put_vec(&mut normal[s.clone()], signed(c.normal.as_ref()).as_ref());
            area[p] = c.area.unwrap_or(f64::NAN);
            put_vec(&mut force[s.clone()], signed(c.force.as_ref()).as_ref());
            put_vec(&mut fstd[s], c.force_std.as_ref());
            fnorm[p] = c.normal_force.unwrap_or(f64::NAN);
            ftan[p] = c.tangential_force.unwrap_or(f64::NAN);
        }
        self.put_at("contact_present", k, &[nk], &present)?;
        self.put_at("contact_point", k, &[nk, d], &point)?;
        self.put_at("contact_normal", k, &[nk, d], &normal)?;
        self.put_at("contact_area", k, &[nk], &area)?;
        self.put_at("contact_force", k, &[nk, d], &force)?;
        self.put_at("contact_force_std", k, &[nk, d], &fstd)?;
        self.put_at("contact_normal_force", k, &[nk], &fnorm)?;
        self.put_at("contact_tangential_force", k, &[nk], &ftan)?;

        // Declared extras.
        for x in &self.meta.extra_variables {
            let get = |e: &std::collections::BTreeMap<String, f64>| {
                e.get(&x.name).copied().unwrap_or(f64::NAN)
            };
            let (v, rest): (Vec<f64>, Vec<usize>) = match x.kind {
                ExtraKind::Increment => (vec![get(&inc.extra)], vec![]),
                ExtraKind::Grain => {
                    let mut v = vec![f64::NAN; ng];
                    for (g, &p) in inc.grains.iter().zip(&at.grains) {
                        v[p] = get(&g.extra);
                    }
                    (v, vec![ng])
                }
                ExtraKind::Contact => {
                    let mut v = vec![f64::NAN; nk];
                    for (c, &p) in inc.contacts.iter().zip(&at.contacts) {
                        v[p] = get(&c.extra);
                    }
                    (v, vec![nk])
                }
            };
            self.put_at(&x.name, k, &rest, &v)?;
        }
        Ok(())
    }
}

/// The per-increment counts: name and `long_name`, in the order of the file.
const COUNTS: [(&str, &str); 6] = [
    ("n_grains", "number of grains in the increment"),
    ("n_contacts", "number of contacts in the increment"),
    ("n_unknowns", "number of scalar force unknowns"),
    ("n_equations", "number of equations (rows of K)"),
    ("rank", "numerical rank of K"),
    ("n_flagged", "number of grains flagged as mis-measured"),
];

fn put_attrs(
    path: &Path,
    name: &str,
    var: &mut ::netcdf::VariableMut<'_>,
    a: Attrs<'_>,
) -> Result<(), NetcdfError> {
    let mut put = |k: &str, v: AttributeValue| {
        nc(path, var.put_attribute(k, v).map(|_| ()), || {
            format!("variable '{name}': attribute '{k}'")
        })
    };
    put("units", a.units.into())?;
    put("long_name", a.long_name.into())?;
    if let Some(s) = a.standard_name {
        put("standard_name", s.into())?;
    }
    for (k, v) in a.more {
        put(k, v)?;
    }
    Ok(())
}

/// The leading `d × d` block of `m` in C order, or NaN.
fn push_mat(buf: &mut Vec<f64>, m: Option<&Mat3>, d: usize) {
    for i in 0..d {
        for j in 0..d {
            buf.push(m.map_or(f64::NAN, |m| m[(i, j)]));
        }
    }
}

fn put_mat(out: &mut [f64], m: Option<&Mat3>, d: usize) {
    for i in 0..d {
        for j in 0..d {
            out[i * d + j] = m.map_or(f64::NAN, |m| m[(i, j)]);
        }
    }
}

fn put_vec(out: &mut [f64], v: Option<&Vec3>) {
    for (i, o) in out.iter_mut().enumerate() {
        *o = v.map_or(f64::NAN, |v| v[i]);
    }
}
