//! [`write_results`]: the netCDF-4 writer.
//!
//! Every variable gets `units` and `long_name` (and `standard_name` where CF has one), floats get
//! `_FillValue` NaN, and the file is written to a temporary path and renamed into place. Nothing
//! time-dependent is written, so equal [`ResultsFile`]s give files equal in content.

use std::collections::HashSet;
use std::ops::Range;
use std::path::Path;

use ::netcdf::{AttributeValue, FileMut, NcTypeDescriptor};

use super::{invalid, ExtraKind, NcStr, NetcdfError, ResultsFile, FORMAT};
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
pub fn write_results(path: &Path, r: &ResultsFile) -> Result<(), NetcdfError> {
    validate(path, r)?;
    let _serialised = super::library_lock();
    super::quiet_hdf5();
    let tmp = temp_path_for(path);
    let _ = std::fs::remove_file(&tmp);
    let res = (|| {
        let file = nc(
            &tmp,
            ::netcdf::create_with(&tmp, ::netcdf::Options::NETCDF4),
            || "create".into(),
        )?;
        let mut w = Writer { path: &tmp, file };
        w.fill(r)?;
        let Writer { file, .. } = w;
        nc(&tmp, file.close(), || "close".into())
    })();
    match res {
        Ok(()) => Ok(finish_atomic(&tmp, path)?),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            // Name the target, not the temporary file, in the message.
            Err(rename_path(e, path))
        }
    }
}

fn rename_path(e: NetcdfError, path: &Path) -> NetcdfError {
    match e {
        NetcdfError::Library {
            context, source, ..
        } => NetcdfError::Library {
            path: path.to_path_buf(),
            context,
            source,
        },
        other => other,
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

fn validate(path: &Path, r: &ResultsFile) -> Result<(), NetcdfError> {
    let bad = |m: String| Err(invalid(path, m));
    if r.dim != 2 && r.dim != 3 {
        return bad(format!("dimension must be 2 or 3, found {}", r.dim));
    }
    if let Some(w) = r.grain_ids.windows(2).find(|w| w[0] >= w[1]) {
        return bad(format!("grain ids not strictly increasing at {} then {} (build with ResultsFile::from_increments)", w[0], w[1]));
    }
    if let Some(c) = r.contacts.iter().find(|c| !c.is_valid()) {
        return bad(format!(
            "contact {c:?} must have exactly one of grain_b and a non-empty boundary name"
        ));
    }
    if let Some(w) = r.contacts.windows(2).find(|w| w[0] >= w[1]) {
        return bad(format!("contacts not strictly increasing at {} then {} (build with ResultsFile::from_increments)", w[0], w[1]));
    }
    if let Some(w) = r.increments.windows(2).find(|w| w[0].id >= w[1].id) {
        return bad(format!(
            "increment ids not strictly increasing at {} then {}",
            w[0].id, w[1].id
        ));
    }
    let m = &r.meta;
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
    let declared = |kind: ExtraKind, key: &str| {
        m.extra_variables
            .iter()
            .any(|x| x.kind == kind && x.name == key)
    };
    let gi = r.grain_index();
    let ci = r.contact_index();
    for inc in &r.increments {
        if !m.status_meanings.is_empty() && !m.status_meanings.iter().any(|(c, _)| *c == inc.status)
        {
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
        let mut seen = HashSet::new();
        for g in &inc.grains {
            if !gi.contains_key(&g.id) {
                return bad(format!(
                    "increment {}: grain {} is not in grain_ids",
                    inc.id, g.id
                ));
            }
            if !seen.insert(g.id) {
                return bad(format!(
                    "increment {}: grain {} appears twice",
                    inc.id, g.id
                ));
            }
            if let Some(k) = g.extra.keys().find(|k| !declared(ExtraKind::Grain, k)) {
                return bad(format!(
                    "increment {} grain {}: extra value '{k}' is not declared as per-grain",
                    inc.id, g.id
                ));
            }
        }
        let mut seen = HashSet::new();
        for c in &inc.contacts {
            if !ci.contains_key(&c.key) {
                return bad(format!(
                    "increment {}: contact {} is not in contacts",
                    inc.id, c.key
                ));
            }
            if !seen.insert(&c.key) {
                return bad(format!(
                    "increment {}: contact {} appears twice",
                    inc.id, c.key
                ));
            }
            if let Some(k) = c.extra.keys().find(|k| !declared(ExtraKind::Contact, k)) {
                return bad(format!(
                    "increment {} contact {}: extra value '{k}' is not declared as per-contact",
                    inc.id, c.key
                ));
            }
        }
    }
    Ok(())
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

struct Writer<'p> {
    path: &'p Path,
    file: FileMut,
}

const ROW_COL: [&str; 3] = ["x", "y", "z"];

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

    /// Defines a numeric variable with its attributes and writes `data` (C order over `dims`,
    /// whose lengths are `shape`).
    fn num<T: NcTypeDescriptor + Copy>(
        &mut self,
        name: &str,
        dims: &[&str],
        shape: &[usize],
        a: Attrs<'_>,
        fill: Option<T>,
        data: &[T],
    ) -> Result<(), NetcdfError> {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len(), "{name}");
        let path = self.path;
        let ctx = |what: &str| format!("variable '{name}': {what}");
        let mut var = nc(path, self.file.add_variable::<T>(name, dims), || {
            ctx("define")
        })?;
        if dims.len() >= 2 {
            // Deflate is deterministic and shrinks the mostly-NaN union arrays a lot.
            nc(path, var.set_compression(4, true), || {
                ctx("set compression")
            })?;
        }
        if let Some(f) = fill {
            nc(path, var.set_fill_value(f), || ctx("set _FillValue"))?;
        }
        put_attrs(path, name, &mut var, a)?;
        if !data.is_empty() {
            let ext: Vec<Range<usize>> = shape.iter().map(|&n| 0..n).collect();
            nc(path, var.put_values(data, ext), || ctx("write values"))?;
        }
        Ok(())
    }

    fn f64s(
        &mut self,
        name: &str,
        dims: &[&str],
        shape: &[usize],
        a: Attrs<'_>,
        data: &[f64],
    ) -> Result<(), NetcdfError> {
        self.num(name, dims, shape, a, Some(f64::NAN), data)
    }

    fn strings(
        &mut self,
        name: &str,
        dim: &str,
        a: Attrs<'_>,
        data: &[String],
    ) -> Result<(), NetcdfError> {
        let path = self.path;
        let ctx = |what: &str| format!("variable '{name}': {what}");
        let mut var = nc(path, self.file.add_string_variable(name, &[dim]), || {
            ctx("define")
        })?;
        put_attrs(path, name, &mut var, a)?;
        if data.is_empty() {
            return Ok(());
        }
        // One call for the whole variable: one `put_string` per element costs an HDF5 heap
        // update each (seconds for ten thousand contacts).
        let owned: Vec<std::ffi::CString> = data
            .iter()
            .map(|s| std::ffi::CString::new(s.as_str()))
            .collect::<Result<_, _>>()
            .map_err(|e| NetcdfError::Library {
                path: path.to_path_buf(),
                context: ctx("write values"),
                source: ::netcdf::Error::NulError(e),
            })?;
        let ptrs: Vec<NcStr> = owned.iter().map(|c| NcStr(c.as_ptr().cast_mut())).collect();
        nc(path, var.put_values(&ptrs, 0..ptrs.len()), || {
            ctx("write values")
        })?;
        Ok(())
    }

    fn fill(&mut self, r: &ResultsFile) -> Result<(), NetcdfError> {
        let m = &r.meta;
        let d = r.dim;
        let (ni, ng, nk) = (r.increments.len(), r.grain_ids.len(), r.contacts.len());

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
        let ids: Vec<i64> = r.increments.iter().map(|i| i.id).collect();
        self.num(
            "increment",
            &["increment"],
            &[ni],
            attrs("1", "increment (load step) id").with("axis", "T"),
            None,
            &ids,
        )?;
        self.num(
            "grain",
            &["grain"],
            &[ng],
            attrs("1", "grain id"),
            None,
            &r.grain_ids,
        )?;
        let labels: Vec<String> = ROW_COL[..d].iter().map(|s| s.to_string()).collect();
        self.strings(
            "component",
            "component",
            attrs("1", "vector component (laboratory frame)"),
            &labels,
        )?;
        self.strings(
            "row",
            "row",
            attrs("1", "tensor row (laboratory frame)"),
            &labels,
        )?;
        self.strings(
            "col",
            "col",
            attrs("1", "tensor column (laboratory frame)"),
            &labels,
        )?;
        let ga: Vec<i64> = r.contacts.iter().map(|c| c.grain_a).collect();
        let gb: Vec<i64> = r.contacts.iter().map(|c| c.grain_b.unwrap_or(-1)).collect();
        let bn: Vec<String> = r
            .contacts
            .iter()
            .map(|c| c.boundary.clone().unwrap_or_default())
            .collect();
        let cl: Vec<String> = r.contacts.iter().map(|c| c.to_string()).collect();
        self.num(
            "contact_grain_a",
            &["contact"],
            &[nk],
            attrs("1", "id of grain_a, the grain the contact force acts on"),
            None,
            &ga,
        )?;
        self.num(
            "contact_grain_b",
            &["contact"],
            &[nk],
            attrs(
                "1",
                "id of grain_b, the grain exerting the contact force; -1 for a boundary contact",
            ),
            None,
            &gb,
        )?;
        self.strings(
            "contact_boundary",
            "contact",
            attrs(
                "1",
                "name of the boundary exerting the contact force; empty for a grain-grain contact",
            ),
            &bn,
        )?;
        self.strings(
            "contact_label",
            "contact",
            attrs("1", "contact label grain_a-grain_b or grain_a-boundary"),
            &cl,
        )?;

        // Per increment.
        let col = |f: &dyn Fn(&super::IncrementRecord) -> f64| -> Vec<f64> {
            r.increments.iter().map(f).collect()
        };
        let coli = |f: &dyn Fn(&super::IncrementRecord) -> i64| -> Vec<i64> {
            r.increments.iter().map(f).collect()
        };
        let inc = ["increment"];
        self.f64s(
            "applied_load",
            &inc,
            &[ni],
            attrs("N", "applied load (load cell); NaN where not given"),
            &col(&|i| i.applied_load.unwrap_or(f64::NAN)),
        )?;
        let st: Vec<i32> = r.increments.iter().map(|i| i.status).collect();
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
        self.num("status", &inc, &[ni], sa, None, &st)?;
        let msgs: Vec<String> = r.increments.iter().map(|i| i.message.clone()).collect();
        self.strings(
            "status_message",
            "increment",
            attrs(
                "1",
                "why the increment failed, or warnings; empty when all went well",
            ),
            &msgs,
        )?;
        self.num(
            "n_grains",
            &inc,
            &[ni],
            attrs("1", "number of grains in the increment"),
            None,
            &coli(&|i| i.n_grains),
        )?;
        self.num(
            "n_contacts",
            &inc,
            &[ni],
            attrs("1", "number of contacts in the increment"),
            None,
            &coli(&|i| i.n_contacts),
        )?;
        self.num(
            "n_unknowns",
            &inc,
            &[ni],
            attrs("1", "number of scalar force unknowns"),
            None,
            &coli(&|i| i.n_unknowns),
        )?;
        self.num(
            "n_equations",
            &inc,
            &[ni],
            attrs("1", "number of equations (rows of K)"),
            None,
            &coli(&|i| i.n_equations),
        )?;
        self.num(
            "rank",
            &inc,
            &[ni],
            attrs("1", "numerical rank of K"),
            None,
            &coli(&|i| i.rank),
        )?;
        self.num(
            "n_flagged",
            &inc,
            &[ni],
            attrs("1", "number of grains flagged as mis-measured"),
            None,
            &coli(&|i| i.n_flagged),
        )?;
        self.f64s(
            "relative_residual",
            &inc,
            &[ni],
            attrs("1", "relative residual |W(K f - b)| / |W b|"),
            &col(&|i| i.relative_residual),
        )?;
        self.f64s(
            "condition_estimate",
            &inc,
            &[ni],
            attrs("1", "estimated condition number of the row-scaled K"),
            &col(&|i| i.condition_estimate.unwrap_or(f64::NAN)),
        )?;
        let tens = ["increment", "row", "col"];
        let mut buf = Vec::with_capacity(ni * d * d);
        for i in &r.increments {
            push_mat(&mut buf, Some(&i.macro_stress_measured), d);
        }
        self.f64s("macro_stress_measured", &tens, &[ni, d, d], attrs("Pa", "macroscopic stress from the measured grain stresses, sum V_p sigma_p / sum V_p (Eq. 11), tension positive"), &buf)?;
        buf.clear();
        for i in &r.increments {
            push_mat(&mut buf, Some(&i.macro_stress_reconstructed), d);
        }
        self.f64s(
            "macro_stress_reconstructed",
            &tens,
            &[ni, d, d],
            attrs(
                "Pa",
                "macroscopic stress from the solved contact forces (Eq. 12), tension positive",
            ),
            &buf,
        )?;
        buf.clear();
        for i in &r.increments {
            push_mat(&mut buf, i.macro_stress_applied.as_ref(), d);
        }
        self.f64s("macro_stress_applied", &tens, &[ni, d, d], attrs("Pa", "macroscopic stress applied by the load cell or boundaries, tension positive; NaN where unknown"), &buf)?;

        // Per grain.
        let gi = r.grain_index();
        let at = |k: usize, g: i64| k * ng + gi[&g];
        let mut present = vec![0i8; ni * ng];
        let mut centroid = vec![f64::NAN; ni * ng * d];
        let mut volume = vec![f64::NAN; ni * ng];
        let mut sm = vec![f64::NAN; ni * ng * d * d];
        let mut sr = vec![f64::NAN; ni * ng * d * d];
        let mut misfit = vec![f64::NAN; ni * ng];
        let mut flagged = vec![-1i8; ni * ng];
        for (k, inc) in r.increments.iter().enumerate() {
            for g in &inc.grains {
                let p = at(k, g.id);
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
        }
        let ig = ["increment", "grain"];
        self.num(
            "grain_present",
            &ig,
            &[ni, ng],
            attrs("1", "1 if the grain is in the increment, else 0")
                .with("flag_values", vec![0i8, 1])
                .with("flag_meanings", "absent present"),
            None,
            &present,
        )?;
        self.f64s(
            "grain_centroid",
            &["increment", "grain", "component"],
            &[ni, ng, d],
            attrs("m", "grain centroid"),
            &centroid,
        )?;
        self.f64s(
            "grain_volume",
            &ig,
            &[ni, ng],
            attrs("m3", "grain volume"),
            &volume,
        )?;
        let gt = ["increment", "grain", "row", "col"];
        self.f64s(
            "grain_stress_measured",
            &gt,
            &[ni, ng, d, d],
            attrs(
                "Pa",
                "grain-averaged stress from the measured strain by Hooke's law, tension positive",
            ),
            &sm,
        )?;
        self.f64s(
            "grain_stress_reconstructed",
            &gt,
            &[ni, ng, d, d],
            attrs(
                "Pa",
                "grain-averaged stress from the solved contact forces (Eq. 5), tension positive",
            ),
            &sr,
        )?;
        self.f64s(
            "grain_misfit",
            &ig,
            &[ni, ng],
            attrs("1", "normalised residual of the grain's equations"),
            &misfit,
        )?;
        self.num(
            "grain_flagged",
            &ig,
            &[ni, ng],
            attrs("1", "1 if the grain is flagged as mis-measured, 0 if not")
                .standard("quality_flag")
                .with("flag_values", vec![0i8, 1])
                .with("flag_meanings", "not_flagged flagged")
                .with("flag_rule", m.flag_rule.as_str()),
            Some(-1i8),
            &flagged,
        )?;

        // Per contact.
        let ci = r.contact_index();
        let cat = |k: usize, c: &super::ContactKey| k * nk + ci[c];
        let mut present = vec![0i8; ni * nk];
        let mut point = vec![f64::NAN; ni * nk * d];
        let mut normal = vec![f64::NAN; ni * nk * d];
        let mut force = vec![f64::NAN; ni * nk * d];
        let mut fstd = vec![f64::NAN; ni * nk * d];
        let mut area = vec![f64::NAN; ni * nk];
        let mut fnorm = vec![f64::NAN; ni * nk];
        let mut ftan = vec![f64::NAN; ni * nk];
        for (k, inc) in r.increments.iter().enumerate() {
            for c in &inc.contacts {
                let p = cat(k, &c.key);
                present[p] = 1;
                let s = p * d..(p + 1) * d;
                put_vec(&mut point[s.clone()], Some(&c.point));
                put_vec(&mut normal[s.clone()], c.normal.as_ref());
                area[p] = c.area.unwrap_or(f64::NAN);
                put_vec(&mut force[s.clone()], c.force.as_ref());
                put_vec(&mut fstd[s], c.force_std.as_ref());
                fnorm[p] = c.normal_force.unwrap_or(f64::NAN);
                ftan[p] = c.tangential_force.unwrap_or(f64::NAN);
            }
        }
        let ic = ["increment", "contact"];
        let icc = ["increment", "contact", "component"];
        self.num(
            "contact_present",
            &ic,
            &[ni, nk],
            attrs("1", "1 if the contact is in the increment, else 0")
                .with("flag_values", vec![0i8, 1])
                .with("flag_meanings", "absent present"),
            None,
            &present,
        )?;
        self.f64s(
            "contact_point",
            &icc,
            &[ni, nk, d],
            attrs("m", "contact point"),
            &point,
        )?;
        self.f64s(
            "contact_normal",
            &icc,
            &[ni, nk, d],
            attrs(
                "1",
                "unit contact normal from grain_a towards grain_b or into the boundary",
            ),
            &normal,
        )?;
        self.f64s(
            "contact_area",
            &ic,
            &[ni, nk],
            attrs(
                "m2",
                "contact area (from the CT interface); NaN where unknown",
            ),
            &area,
        )?;
        self.f64s(
            "contact_force",
            &icc,
            &[ni, nk, d],
            attrs(
                "N",
                "contact force on grain_a exerted by grain_b or the boundary",
            ),
            &force,
        )?;
        self.f64s(
            "contact_force_std",
            &icc,
            &[ni, nk, d],
            attrs("N", "standard deviation of each component of contact_force"),
            &fstd,
        )?;
        self.f64s(
            "contact_normal_force",
            &ic,
            &[ni, nk],
            attrs("N", "normal contact force -f.n, positive in compression"),
            &fnorm,
        )?;
        self.f64s(
            "contact_tangential_force",
            &ic,
            &[ni, nk],
            attrs(
                "N",
                "magnitude of the tangential contact force |f - (f.n) n|",
            ),
            &ftan,
        )?;

        // Declared extras, in declaration order.
        for x in &m.extra_variables {
            let (dims, n): (&[&str], usize) = match x.kind {
                ExtraKind::Increment => (&["increment"], 1),
                ExtraKind::Grain => (&["increment", "grain"], ng),
                ExtraKind::Contact => (&["increment", "contact"], nk),
            };
            let mut v = vec![f64::NAN; ni * n];
            for (k, inc) in r.increments.iter().enumerate() {
                match x.kind {
                    ExtraKind::Increment => {
                        v[k] = inc.extra.get(&x.name).copied().unwrap_or(f64::NAN)
                    }
                    ExtraKind::Grain => {
                        for g in &inc.grains {
                            v[at(k, g.id)] = g.extra.get(&x.name).copied().unwrap_or(f64::NAN);
                        }
                    }
                    ExtraKind::Contact => {
                        for c in &inc.contacts {
                            v[cat(k, &c.key)] = c.extra.get(&x.name).copied().unwrap_or(f64::NAN);
                        }
                    }
                }
            }
            let shape: Vec<usize> = if dims.len() == 1 {
                vec![ni]
            } else {
                vec![ni, n]
            };
            self.f64s(
                &x.name,
                dims,
                &shape,
                attrs(&x.units, &x.long_name).with(EXTRA_ATTR, x.kind.as_str()),
                &v,
            )?;
        }
        Ok(())
    }
}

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
