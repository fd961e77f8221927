//! The netCDF-4 results file of a campaign: its data model, writer, reader and the merge of the
//! part files of a sharded run.
//!
//! One file holds every increment of a campaign. Grains and contacts are the union over the
//! increments, identified by grain id and by the pair (`grain_a`, `grain_b` or boundary name);
//! values are NaN (and `grain_present`/`contact_present` are 0) where a grain or contact is absent
//! from an increment. The layout is documented in `schemas/results.cdl` and
//! `docs/results-file.md`; a test checks the written file against the CDL.
//!
//! The integrator fills a [`ResultsFile`] (most easily with [`ResultsFile::from_increments`], which
//! builds the unions and sorts everything), and calls [`write_results`]. [`read_results`] gives the
//! same value back exactly (NaN stays NaN; compare with [`ResultsFile::same_content`]), and
//! [`merge`] joins part files into what a single run would have written: writing the merged value
//! gives a file identical in content to the one a single run writes.
//!
//! For campaigns too large to hold in memory, [`write_results_from`] writes a file from increments
//! held in other results files (checkpoints, parts), reading one increment at a time
//! ([`read_index`], [`read_increment`]); [`MergePlan`] merges parts that way; [`LiveResults`]
//! writes the increments one at a time as a run produces them, into a layout fixed beforehand.
//! All give files identical in content to [`write_results`] on the same increments.
//! [`write_checkpoint`] writes the cheaper form a run's checkpoints take (contact boundaries as
//! indices, no labels, no deflate), which the readers read like any results file.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::PathBuf;

use crate::output::atomic::WriteError;
use crate::tensor::{Mat3, Vec3};

mod guard;
mod merge;
mod read;
mod stream;
mod write;

#[cfg(test)]
mod tests;

pub use guard::{enable_probe, probe_each, probe_file, probe_timeout, PROBE_SUBCOMMAND, PROBE_TIMEOUT_ENV};
pub use merge::{merge, MergePlan};
pub use read::{read_increment, read_index, read_results, ResultsIndex};
pub use stream::{write_results_from, IncrementSource, LiveResults, StreamedFile};
pub use write::{write_checkpoint, write_results};

/// The value of the global attribute `grainforce_format`, which marks a grainforce results file
/// and its layout version (bumped on any incompatible change of names or dimensions).
pub const FORMAT: &str = "grainforce results 1";

/// The sign and frame conventions, in words, as written to the global attribute
/// `sign_conventions` by [`ResultsMeta::new`].
pub const SIGN_CONVENTIONS: &str = "SI units (m, N, Pa, m3). Stress tension positive. \
Tensors are full 3x3 (2x2 in 2D) in the laboratory frame of the input files (x, y, z). \
contact_force is the force on contact_grain_a exerted by contact_grain_b (or by the boundary \
contact_boundary); contact_normal is the unit normal from grain_a towards grain_b (into the \
boundary); contact_normal_force = -contact_force . contact_normal is positive in compression; \
contact_tangential_force = |contact_force - (contact_force . n) n|. grain_stress_measured is \
the grain-averaged stress from the measured strain by Hooke's law; grain_stress_reconstructed is \
(1/V_p) sum_alpha s_p_alpha sym(f_alpha (x) l_p_alpha) (Eq. 5) with the solved forces; \
macro_stress_measured is (1/V) sum_p V_p sigma_p (Eq. 11, V the specimen volume); macro_stress_reconstructed is \
Eq. 12 with the solved forces.";

/// Status codes of an increment (`status` variable) used by grainforce; [`default_status_meanings`]
/// gives their `flag_meanings`.
pub mod status {
    /// Solved.
    pub const OK: i32 = 0;
    /// Solved, but `K` is rank deficient: some forces are not determined by the data.
    pub const RANK_DEFICIENT: i32 = 1;
    /// The solver did not converge; values are the last iterate or NaN.
    pub const NOT_CONVERGED: i32 = 2;
    /// The increment's input could not be read or was empty; see `status_message`.
    pub const INPUT_ERROR: i32 = 3;
    /// The solve failed; see `status_message`.
    pub const FAILED: i32 = 4;
}

/// `(code, meaning)` of the [`status`] codes; meanings are single words, as CF `flag_meanings`
/// requires.
pub fn default_status_meanings() -> Vec<(i32, String)> {
    [
        (status::OK, "ok"),
        (status::RANK_DEFICIENT, "rank_deficient"),
        (status::NOT_CONVERGED, "not_converged"),
        (status::INPUT_ERROR, "input_error"),
        (status::FAILED, "solve_failed"),
    ]
    .into_iter()
    .map(|(c, m)| (c, m.to_string()))
    .collect()
}

/// An error while writing, reading or merging results files. The netCDF C library's errors carry
/// no path, so every call is wrapped with the file and the variable or attribute concerned.
#[derive(Debug, thiserror::Error)]
pub enum NetcdfError {
    /// A call into the netCDF library failed.
    #[error("{}: {context}: {source}", path.display())]
    Library {
        /// The file.
        path: PathBuf,
        /// What was being done, naming the variable or attribute.
        context: String,
        /// The library's error.
        #[source]
        source: ::netcdf::Error,
    },
    /// The file opens but does not have the layout of a grainforce results file.
    #[error("{}: {}{message}", path.display(), variable.as_ref().map(|v| format!("variable '{v}': ")).unwrap_or_default())]
    Layout {
        /// The file.
        path: PathBuf,
        /// The variable, dimension or attribute at fault, where there is one.
        variable: Option<String>,
        /// What was expected and what was found.
        message: String,
    },
    /// The results given to the writer (or to [`ResultsFile::from_increments`]) are inconsistent.
    #[error("{}: invalid results: {message}", path.display())]
    Invalid {
        /// The file being written, or `<generated>`.
        path: PathBuf,
        /// What is inconsistent.
        message: String,
    },
    /// Part files that cannot be merged.
    #[error("{}: cannot merge: {message}", path.display())]
    Merge {
        /// The part file that conflicts with an earlier one.
        path: PathBuf,
        /// The conflict, naming the other file.
        message: String,
    },
    /// The file is damaged: reading it made the netCDF stack panic, crash or hang (caught by
    /// [`guard`]: the file is never read in-process beyond that point).
    #[error("{}: damaged file: {detail}; restore it from a copy, or compute it again (rerun the run or shard that wrote it; grainforce run --resume recomputes a damaged checkpoint)", path.display())]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
    /// The child process that checks a file before it is read ([`guard`]) rejected it, with the
    /// error the reader would give (the file is then not read in-process).
    #[error("{}", located(path, message))]
    Probe {
        /// The file.
        path: PathBuf,
        /// The child's message.
        message: String,
    },
    /// Writing failed because the file system holding the file has no space left (the netCDF
    /// library reports it only as an HDF error; [`no_space_left`] tells).
    #[error("{}: {context}: no space left on the device (the netCDF library says: {source}); free some space, or write the results elsewhere with -o; no partial file was left", path.display())]
    NoSpace {
        /// The file.
        path: PathBuf,
        /// What was being done.
        context: String,
        /// The library's error.
        #[source]
        source: ::netcdf::Error,
    },
    /// Writing failed because the file reached the process's file-size limit (`ulimit -f`; the
    /// netCDF library reports it only as an HDF error).
    #[error("{}: {context}: the file reached this process's file-size limit of {limit} bytes (ulimit -f; the netCDF library says: {source}); raise the limit, or write the results elsewhere with -o; no partial file was left", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// What was being done.
        context: String,
        /// The limit, bytes.
        limit: u64,
        /// The library's error.
        #[source]
        source: ::netcdf::Error,
    },
    /// The temporary file could not be moved into place.
    #[error(transparent)]
    Write(#[from] WriteError),
}

pub use crate::output::atomic::no_space_left;

/// `e`, as [`NetcdfError::NoSpace`] where it is a library error writing the temporary file
/// `tmp` and its file system is [full](no_space_left). Asked before `tmp` is removed, so that the
/// space it holds still counts.
pub(crate) fn explain_write_failure(e: NetcdfError, tmp: &std::path::Path) -> NetcdfError {
    let dir = tmp.parent().unwrap_or(std::path::Path::new("."));
    match e {
        NetcdfError::Library { path, context, source } => match crate::output::atomic::at_file_size_limit(tmp) {
            Some(limit) => NetcdfError::TooLarge { path, context, limit, source },
            None if no_space_left(dir) => NetcdfError::NoSpace { path, context, source },
            None => NetcdfError::Library { path, context, source },
        },
        other => other,
    }
}

/// `message`, prefixed by the file unless it already starts with it.
fn located(path: &std::path::Path, message: &str) -> String {
    let p = path.display().to_string();
    if message.starts_with(&p) {
        message.to_string()
    } else {
        format!("{p}: {message}")
    }
}

impl NetcdfError {
    /// The file the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            NetcdfError::Library { path, .. }
            | NetcdfError::Layout { path, .. }
            | NetcdfError::Invalid { path, .. }
            | NetcdfError::Merge { path, .. }
            | NetcdfError::Damaged { path, .. }
            | NetcdfError::Probe { path, .. }
            | NetcdfError::NoSpace { path, .. }
            | NetcdfError::TooLarge { path, .. } => path,
            NetcdfError::Write(w) => &w.path,
        }
    }

    /// `self` naming `path` where it is a library error (or its explained form: a full disk, a
    /// file-size limit) on the temporary file `tmp`. An error about another file (a source being
    /// read into the file, in [`write_results_from`]) keeps its own path: it is that file that is
    /// damaged.
    pub(crate) fn renamed(mut self, tmp: &std::path::Path, path: &std::path::Path) -> NetcdfError {
        if let NetcdfError::Library { path: p, .. } | NetcdfError::NoSpace { path: p, .. } | NetcdfError::TooLarge { path: p, .. } = &mut self {
            if p.as_path() == tmp {
                *p = path.to_path_buf();
            }
        }
        self
    }
}

/// A contact as identified across increments: by its pair of grains, or by its grain and the
/// boundary it touches.
///
/// Exactly one of `grain_b` and `boundary` is `Some`. Ordered by `grain_a`, then grain–grain
/// contacts by `grain_b`, then boundary contacts by boundary name.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ContactKey {
    /// The grain the force acts on.
    pub grain_a: i64,
    /// The other grain, for a grain–grain contact.
    pub grain_b: Option<i64>,
    /// The boundary's name, for a grain–boundary contact.
    pub boundary: Option<String>,
}

impl ContactKey {
    /// A grain–grain contact.
    pub fn grains(a: i64, b: i64) -> Self {
        ContactKey {
            grain_a: a,
            grain_b: Some(b),
            boundary: None,
        }
    }
    /// A grain–boundary contact.
    pub fn boundary(a: i64, name: impl Into<String>) -> Self {
        ContactKey {
            grain_a: a,
            grain_b: None,
            boundary: Some(name.into()),
        }
    }
    /// The key of `contact` of `fabric`, by grain ids and boundary name.
    pub fn of(fabric: &crate::fabric::Fabric, contact: &crate::fabric::Contact) -> Self {
        let a = fabric.grains[contact.a].id.0;
        match contact.b {
            crate::fabric::Partner::Grain(b) => ContactKey::grains(a, fabric.grains[b].id.0),
            crate::fabric::Partner::Boundary(k) => {
                ContactKey::boundary(a, fabric.boundaries[k].name.clone())
            }
        }
    }
    /// Exactly one partner, and a boundary name that is not empty.
    fn is_valid(&self) -> bool {
        match (&self.grain_b, &self.boundary) {
            (Some(_), None) => true,
            (None, Some(b)) => !b.is_empty() && !b.contains('\0'),
            _ => false,
        }
    }
    fn sort_key(&self) -> (i64, bool, i64, &str) {
        (
            self.grain_a,
            self.grain_b.is_none(),
            self.grain_b.unwrap_or(0),
            self.boundary.as_deref().unwrap_or(""),
        )
    }
}

impl ContactKey {
    /// The same grain–grain contact seen from the other grain (`None` for a boundary contact).
    pub fn reversed(&self) -> Option<ContactKey> {
        self.grain_b.map(|b| ContactKey::grains(b, self.grain_a))
    }
}

/// Makes a sorted, deduplicated union of contact keys hold each grain–grain contact once: where a
/// pair is listed both ways (a fabric whose contacts table lists it as `5,3` in one increment and
/// `3,5` in another, or two parts of a merge), the key with `grain_a < grain_b` is kept and the
/// records under the other are written flipped ([`ContactRecordOut::flipped`]). A pair listed one
/// way only keeps its orientation.
pub(crate) fn one_way(contacts: &mut Vec<ContactKey>) {
    // Sorted: the reversed key is found by bisection, without a second copy of the keys.
    let drop: Vec<bool> = contacts
        .iter()
        .map(|k| k.grain_b.is_some_and(|b| b < k.grain_a) && k.reversed().is_some_and(|r| contacts.binary_search(&r).is_ok()))
        .collect();
    if drop.iter().any(|&d| d) {
        let mut i = 0;
        contacts.retain(|_| {
            i += 1;
            !drop[i - 1]
        });
    }
}

impl PartialOrd for ContactKey {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for ContactKey {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.sort_key().cmp(&other.sort_key())
    }
}

impl fmt::Display for ContactKey {
    /// `12-40` for grains 12 and 40, `12-zmax` for grain 12 on boundary `zmax` (the
    /// `contact_label` variable).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (&self.grain_b, &self.boundary) {
            (Some(b), _) => write!(f, "{}-{}", self.grain_a, b),
            (None, Some(name)) => write!(f, "{}-{}", self.grain_a, name),
            (None, None) => write!(f, "{}-?", self.grain_a),
        }
    }
}

/// Where an extra variable lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExtraKind {
    /// `name(increment)`.
    Increment,
    /// `name(increment, grain)`.
    Grain,
    /// `name(increment, contact)`.
    Contact,
}

impl ExtraKind {
    fn as_str(self) -> &'static str {
        match self {
            ExtraKind::Increment => "increment",
            ExtraKind::Grain => "grain",
            ExtraKind::Contact => "contact",
        }
    }
}

/// The declaration of an extra scalar `f64` variable (e.g. a statistic added by the diagnostics),
/// whose values the records carry in their `extra` maps under `name`.
#[derive(Debug, Clone, PartialEq)]
pub struct ExtraVariable {
    /// The variable's name: letters, digits and `_`, not one of the built-in names.
    pub name: String,
    /// Per increment, per grain or per contact.
    pub kind: ExtraKind,
    /// UDUNITS units (`1` for dimensionless).
    pub units: String,
    /// A description for the `long_name` attribute.
    pub long_name: String,
}

/// The file's global attributes and the declarations that must agree between part files.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultsMeta {
    /// `title`.
    pub title: String,
    /// `campaign`: the campaign's name.
    pub campaign: String,
    /// `source`: the tool and its version, e.g. `grainforce 0.1.0`.
    pub source: String,
    /// `history`: the command line (one line per command that touched the file). The only
    /// attribute allowed to differ between the parts of a merge.
    pub history: String,
    /// `sign_conventions`: the sign and frame conventions in words.
    pub conventions: String,
    /// The solver settings, each written as the global attribute `solver_<key>`; keys are letters,
    /// digits and `_`, in the order given.
    pub solver_settings: Vec<(String, String)>,
    /// The rule by which a grain is flagged as mis-measured (attribute `flag_rule` of
    /// `grain_flagged`).
    pub flag_rule: String,
    /// The `status` codes and their meanings (`flag_values` / `flag_meanings`); meanings are single
    /// words.
    pub status_meanings: Vec<(i32, String)>,
    /// Extra variables declared beyond the built-in ones.
    pub extra_variables: Vec<ExtraVariable>,
}

impl ResultsMeta {
    /// Metadata with grainforce's `source`, [`SIGN_CONVENTIONS`], [`default_status_meanings`], no
    /// solver settings, no flag rule and no extra variables.
    pub fn new(
        title: impl Into<String>,
        campaign: impl Into<String>,
        history: impl Into<String>,
    ) -> Self {
        ResultsMeta {
            title: title.into(),
            campaign: campaign.into(),
            source: format!("grainforce {}", env!("CARGO_PKG_VERSION")),
            history: history.into(),
            conventions: SIGN_CONVENTIONS.to_string(),
            solver_settings: Vec::new(),
            flag_rule: String::new(),
            status_meanings: default_status_meanings(),
            extra_variables: Vec::new(),
        }
    }
}

/// One grain in one increment.
#[derive(Debug, Clone, PartialEq)]
pub struct GrainRecord {
    /// The grain's id.
    pub id: i64,
    /// Centroid c_p, m (z = 0 in 2D).
    pub centroid: Vec3,
    /// Volume V_p, m³.
    pub volume: f64,
    /// σ̄_p from the measured strain by Hooke's law, Pa; `None` where the grain has no measurement.
    pub stress_measured: Option<Mat3>,
    /// σ̄_p = (1/V_p) Σ_α s_pα sym(f_α ⊗ l_pα) (Eq. 5) with the solved forces, Pa.
    pub stress_reconstructed: Option<Mat3>,
    /// The grain's normalised residual (defined by the diagnostics).
    pub misfit: Option<f64>,
    /// Whether the grain is flagged as mis-measured (rule in [`ResultsMeta::flag_rule`]).
    pub flagged: Option<bool>,
    /// Values of the declared per-grain extra variables (absent = NaN in the file).
    pub extra: BTreeMap<String, f64>,
}

impl GrainRecord {
    /// A record with the geometry of `grain` of a fabric and nothing else known.
    pub fn of(grain: &crate::fabric::Grain) -> Self {
        GrainRecord::new(grain.id.0, grain.centroid, grain.volume)
    }
    /// A record with only the geometry known.
    pub fn new(id: i64, centroid: Vec3, volume: f64) -> Self {
        GrainRecord {
            id,
            centroid,
            volume,
            stress_measured: None,
            stress_reconstructed: None,
            misfit: None,
            flagged: None,
            extra: BTreeMap::new(),
        }
    }
}

/// One contact in one increment.
#[derive(Debug, Clone, PartialEq)]
pub struct ContactRecordOut {
    /// Which contact.
    pub key: ContactKey,
    /// Contact point x_α, m.
    pub point: Vec3,
    /// Unit normal n_α from `grain_a` towards `grain_b` (into the boundary), where known.
    pub normal: Option<Vec3>,
    /// Contact area, m², where known (from the CT interface).
    pub area: Option<f64>,
    /// f_α, the force on `grain_a` from `grain_b`/the boundary, N.
    pub force: Option<Vec3>,
    /// Standard deviation of each component of f_α, N.
    pub force_std: Option<Vec3>,
    /// fn = −f_α · n_α, N, positive in compression.
    pub normal_force: Option<f64>,
    /// ft = |f_α − (f_α · n_α) n_α|, N.
    pub tangential_force: Option<f64>,
    /// Values of the declared per-contact extra variables (absent = NaN in the file).
    pub extra: BTreeMap<String, f64>,
}

impl ContactRecordOut {
    /// A record whose normal and tangential forces are computed from `force` and `normal`
    /// (both needed): fn = −f · n (positive in compression), ft = |f − (f · n) n|. No area.
    pub fn new(
        key: ContactKey,
        point: Vec3,
        normal: Option<Vec3>,
        force: Option<Vec3>,
        force_std: Option<Vec3>,
    ) -> Self {
        let both = force.zip(normal);
        let normal_force = both.map(|(f, n)| -f.dot(&n));
        let tangential_force = both.map(|(f, n)| (f - n * f.dot(&n)).norm());
        ContactRecordOut {
            key,
            point,
            normal,
            area: None,
            force,
            force_std,
            normal_force,
            tangential_force,
            extra: BTreeMap::new(),
        }
    }
}

impl ContactRecordOut {
    /// The same contact seen from the other grain: key reversed, force and normal negated (the
    /// force on the other grain, Newton's third law); point, area, fn, ft, stds and extras kept.
    /// A boundary contact is returned as it is.
    pub fn flipped(mut self) -> Self {
        if let Some(r) = self.key.reversed() {
            self.key = r;
            self.force = self.force.map(|f| -f);
            self.normal = self.normal.map(|n| -n);
        }
        self
    }

    /// The record of `contact` of `fabric` with the solved `force` (on `grain_a`, N) and its
    /// standard deviations: point, area and normal from the fabric (a boundary contact without a
    /// normal of its own takes the boundary's, as [`Fabric::normal`](crate::fabric::Fabric::normal)
    /// does), fn and ft computed as in [`ContactRecordOut::new`].
    pub fn from_fabric(
        fabric: &crate::fabric::Fabric,
        contact: &crate::fabric::Contact,
        force: Option<Vec3>,
        force_std: Option<Vec3>,
    ) -> Self {
        let mut r = ContactRecordOut::new(
            ContactKey::of(fabric, contact),
            contact.point,
            fabric.normal(contact),
            force,
            force_std,
        );
        r.area = contact.area;
        r
    }
}

/// One increment (load step) of a campaign.
#[derive(Debug, Clone, PartialEq)]
pub struct IncrementRecord {
    /// The increment's id (the `increment` coordinate).
    pub id: i64,
    /// The applied load, N, where given.
    pub applied_load: Option<f64>,
    /// Status code (0 ok; meanings in [`ResultsMeta::status_meanings`]).
    pub status: i32,
    /// Why the increment failed, or warnings; empty when all went well.
    pub message: String,
    /// What the increment was computed from (`input_digest`,
    /// [`crate::campaign::digest::input_digest`]); empty where not recorded.
    pub input_digest: String,
    /// Grains in the increment.
    pub n_grains: i64,
    /// Contacts in the increment.
    pub n_contacts: i64,
    /// Scalar unknowns of `K f = b`.
    pub n_unknowns: i64,
    /// Rows of `K f = b`.
    pub n_equations: i64,
    /// Numerical rank of `K`.
    pub rank: i64,
    /// Grains flagged as mis-measured.
    pub n_flagged: i64,
    /// ‖W(K f − b)‖ / ‖W b‖ (NaN where not solved).
    pub relative_residual: f64,
    /// An estimate of the condition number of `K` (after row scaling), where computed.
    pub condition_estimate: Option<f64>,
    /// ⟨σ⟩ = (1/V) Σ_p V_p σ̄_p (Eq. 11; `V` the specimen volume, given or the boundaries' box), Pa.
    pub macro_stress_measured: Mat3,
    /// ⟨σ⟩ from the solved forces, (1/V) Σ_boundary sym(f_α ⊗ x_α) (Eq. 12), Pa.
    pub macro_stress_reconstructed: Mat3,
    /// ⟨σ⟩ from the load cell or boundary conditions, Pa, where known.
    pub macro_stress_applied: Option<Mat3>,
    /// The grains present in this increment.
    pub grains: Vec<GrainRecord>,
    /// The contacts present in this increment.
    pub contacts: Vec<ContactRecordOut>,
    /// Values of the declared per-increment extra variables (absent = NaN in the file).
    pub extra: BTreeMap<String, f64>,
}

impl IncrementRecord {
    /// An increment with status `ok`, zero counts, NaN residual and macroscopic stresses, and no
    /// grains or contacts: fill in what is known.
    pub fn new(id: i64) -> Self {
        let nan = Mat3::from_element(f64::NAN);
        IncrementRecord {
            id,
            applied_load: None,
            status: status::OK,
            message: String::new(),
            input_digest: String::new(),
            n_grains: 0,
            n_contacts: 0,
            n_unknowns: 0,
            n_equations: 0,
            rank: 0,
            n_flagged: 0,
            relative_residual: f64::NAN,
            condition_estimate: None,
            macro_stress_measured: nan,
            macro_stress_reconstructed: nan,
            macro_stress_applied: None,
            grains: Vec::new(),
            contacts: Vec::new(),
            extra: BTreeMap::new(),
        }
    }
}

/// The whole results file.
///
/// Canonical form (what [`ResultsFile::from_increments`] builds, [`read_results`] returns and
/// [`write_results`] requires): `grain_ids` and `contacts` strictly increasing and containing every
/// key of every record, increments strictly increasing by id, records within an increment sorted
/// the same way. In 2D (`dim == 2`) the z components of vectors and tensors are not stored and
/// read back as 0.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultsFile {
    /// Global attributes and declarations.
    pub meta: ResultsMeta,
    /// 2 or 3: the length of `component`, `row` and `col`.
    pub dim: usize,
    /// The grain ids: the union over the increments.
    pub grain_ids: Vec<i64>,
    /// The contacts: the union over the increments.
    pub contacts: Vec<ContactKey>,
    /// The increments, by increasing id.
    pub increments: Vec<IncrementRecord>,
}

/// An `NC_STRING` element as the C library passes it, so that string variables are written and
/// read in one call (the `netcdf` crate's own type for this is private).
#[derive(Clone, Copy)]
#[repr(transparent)]
pub(crate) struct NcStr(pub(crate) *mut std::ffi::c_char);

// SAFETY: `NcStr` is a single `char *`, the layout netCDF uses for NC_STRING values.
unsafe impl ::netcdf::NcTypeDescriptor for NcStr {
    fn type_descriptor() -> ::netcdf::types::NcVariableType {
        ::netcdf::types::NcVariableType::String
    }
}

extern "C" {
    /// Frees strings that netCDF allocated on a get (libnetcdf, linked by `netcdf-sys`).
    fn nc_free_string(len: usize, data: *mut *mut std::ffi::c_char) -> std::ffi::c_int;
    /// The chunk cache given to every variable of the files opened or created from now on.
    fn nc_set_chunk_cache(size: usize, nelems: usize, preemption: f32) -> std::ffi::c_int;
    fn nc_get_chunk_cache(size: *mut usize, nelems: *mut usize, preemption: *mut f32) -> std::ffi::c_int;
}

/// Per-variable HDF5 chunk cache, bytes, of the files opened or created while a
/// [`SmallChunkCache`] lives.
pub(crate) const STREAM_CHUNK_CACHE: usize = 256 * 1024;

/// While it lives, files opened or created get a chunk cache of [`STREAM_CHUNK_CACHE`] bytes per
/// variable, with fully read or written chunks evicted first; dropping it restores the previous
/// default. Why: the results file is read and written one slice of the `increment` dimension at a
/// time, and every chunk holds one increment, so a chunk is touched once; netCDF's default cache
/// (megabytes per variable) would keep the chunks of the last dozens of increments of every
/// variable in memory (hundreds of MiB for a file and its sources at 5,000 grains). Chunks larger
/// than the cache are read and written directly. Construct under [`library_lock`]: the setting is
/// global to the library.
pub(crate) struct SmallChunkCache {
    saved: Option<(usize, usize, f32)>,
}

impl SmallChunkCache {
    pub(crate) fn new() -> Self {
        let (mut size, mut nelems, mut pre) = (0usize, 0usize, 0f32);
        // SAFETY: plain out-parameters; the caller holds the library lock.
        let got = unsafe { nc_get_chunk_cache(&mut size, &mut nelems, &mut pre) } == 0;
        // SAFETY: as above. A failure leaves the default cache: slower to free, not wrong.
        let set = unsafe { nc_set_chunk_cache(STREAM_CHUNK_CACHE, 1009, 1.0) } == 0;
        SmallChunkCache { saved: (got && set).then_some((size, nelems, pre)) }
    }
}

impl Drop for SmallChunkCache {
    fn drop(&mut self) {
        if let Some((size, nelems, pre)) = self.saved {
            // SAFETY: restores the values read in `new`, still under the library lock.
            unsafe { nc_set_chunk_cache(size, nelems, pre) };
        }
    }
}

/// HDF5 prints its error stack to stderr on every failed lookup (netCDF probes attributes that
/// usually do not exist, e.g. `_QuantizeBitGroomNumberOfSignificantDigits`), and its
/// "automatic printing" setting is per thread: netCDF turns it off only in the thread that first
/// initialised it. The library never prints, so every entry point turns it off in its own thread.
pub(crate) fn quiet_hdf5() {
    hdf5_metno::silence_errors(true);
}

/// Serialises whole-file reads and writes across threads. libnetcdf and libhdf5 (as packaged,
/// without thread safety) must not be entered from two threads at once; the `netcdf` crate locks
/// each of its own calls, but a file is written by many calls (and a few direct FFI ones), and
/// two files written at once by two threads corrupt HDF5's state.
pub(crate) fn library_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

fn invalid(path: &std::path::Path, message: impl Into<String>) -> NetcdfError {
    NetcdfError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

impl ResultsFile {
    /// Builds the canonical file from increments: sorts increments by id and records within each,
    /// and takes the union of grains and contacts. Errors on a dimension other than 2 or 3, on two
    /// increments with the same id, and on a grain or contact twice in one increment.
    pub fn from_increments(
        meta: ResultsMeta,
        dim: usize,
        increments: Vec<IncrementRecord>,
    ) -> Result<Self, NetcdfError> {
        let mut r = ResultsFile {
            meta,
            dim,
            grain_ids: Vec::new(),
            contacts: Vec::new(),
            increments,
        };
        r.normalise()?;
        Ok(r)
    }

    /// Brings `self` into canonical form in place (see [`ResultsFile`]): adds the keys of all
    /// records to `grain_ids`/`contacts`, sorts and deduplicates them, sorts increments and
    /// records. Used after adding increments (e.g. on `--resume`).
    pub fn normalise(&mut self) -> Result<(), NetcdfError> {
        let gen = std::path::Path::new(crate::error::GENERATED);
        if self.dim != 2 && self.dim != 3 {
            return Err(invalid(
                gen,
                format!("dimension must be 2 or 3, found {}", self.dim),
            ));
        }
        self.increments.sort_by_key(|i| i.id);
        if let Some(w) = self.increments.windows(2).find(|w| w[0].id == w[1].id) {
            return Err(invalid(gen, format!("increment {} appears twice", w[0].id)));
        }
        for inc in &mut self.increments {
            inc.grains.sort_by_key(|g| g.id);
            if let Some(w) = inc.grains.windows(2).find(|w| w[0].id == w[1].id) {
                return Err(invalid(
                    gen,
                    format!("increment {}: grain {} appears twice", inc.id, w[0].id),
                ));
            }
            inc.contacts.sort_by(|a, b| a.key.cmp(&b.key));
            if let Some(w) = inc.contacts.windows(2).find(|w| w[0].key == w[1].key) {
                return Err(invalid(
                    gen,
                    format!("increment {}: contact {} appears twice", inc.id, w[0].key),
                ));
            }
            self.grain_ids.extend(inc.grains.iter().map(|g| g.id));
            self.contacts
                .extend(inc.contacts.iter().map(|c| c.key.clone()));
        }
        self.grain_ids.sort_unstable();
        self.grain_ids.dedup();
        self.contacts.sort();
        self.contacts.dedup();
        // A pair listed both ways: one contact, its records under the other key flipped.
        let n = self.contacts.len();
        one_way(&mut self.contacts);
        if self.contacts.len() < n {
            for inc in &mut self.increments {
                let mut flipped = false;
                for c in std::mem::take(&mut inc.contacts) {
                    if self.contacts.binary_search(&c.key).is_err() {
                        flipped = true;
                        inc.contacts.push(c.flipped());
                    } else {
                        inc.contacts.push(c);
                    }
                }
                if flipped {
                    inc.contacts.sort_by(|a, b| a.key.cmp(&b.key));
                    if let Some(w) = inc.contacts.windows(2).find(|w| w[0].key == w[1].key) {
                        return Err(invalid(gen, format!("increment {}: contact {} appears twice (listed both ways)", inc.id, w[0].key)));
                    }
                }
            }
        }
        Ok(())
    }

    /// Adds increments (e.g. those computed on `--resume` after reading the part file already
    /// done) and brings the whole into canonical form. An id already present is an error.
    pub fn add_increments(&mut self, increments: Vec<IncrementRecord>) -> Result<(), NetcdfError> {
        for inc in &increments {
            if self.increment(inc.id).is_some() {
                return Err(invalid(
                    std::path::Path::new(crate::error::GENERATED),
                    format!("increment {} is already in the results", inc.id),
                ));
            }
        }
        self.increments.extend(increments);
        self.normalise()
    }

    /// Grain id → index along the `grain` dimension.
    pub fn grain_index(&self) -> HashMap<i64, usize> {
        self.grain_ids
            .iter()
            .enumerate()
            .map(|(i, &g)| (g, i))
            .collect()
    }

    /// Contact → index along the `contact` dimension.
    pub fn contact_index(&self) -> HashMap<&ContactKey, usize> {
        self.contacts
            .iter()
            .enumerate()
            .map(|(i, c)| (c, i))
            .collect()
    }

    /// The increment with id `id`.
    pub fn increment(&self, id: i64) -> Option<&IncrementRecord> {
        self.increments
            .binary_search_by_key(&id, |i| i.id)
            .ok()
            .map(|k| &self.increments[k])
    }

    /// The ids of the increments held.
    pub fn increment_ids(&self) -> Vec<i64> {
        self.increments.iter().map(|i| i.id).collect()
    }

    /// Equality of everything the file stores: NaN equal to NaN, an absent value equal to NaN
    /// (the file cannot tell them apart), z components ignored in 2D.
    pub fn same_content(&self, other: &Self) -> bool {
        self.meta == other.meta && self.same_data(other)
    }

    /// [`same_content`](Self::same_content) except `meta.history`, which records how each file was
    /// made (a single run and a merge of shards differ there and only there).
    pub fn same_data(&self, other: &Self) -> bool {
        let mut a = self.meta.clone();
        a.history = other.meta.history.clone();
        a == other.meta
            && self.dim == other.dim
            && self.grain_ids == other.grain_ids
            && self.contacts == other.contacts
            && self.increments.len() == other.increments.len()
            && self
                .increments
                .iter()
                .zip(&other.increments)
                .all(|(x, y)| x.content_eq(y, self.dim))
    }
}

fn f_eq(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}
/// `Some(NaN)` is stored as NaN and read back as `None`.
fn of_eq(a: Option<f64>, b: Option<f64>) -> bool {
    f_eq(a.unwrap_or(f64::NAN), b.unwrap_or(f64::NAN))
}
/// The leading `d × d` block: in 2D the z row and column are not stored.
fn m_eq(a: &Mat3, b: &Mat3, d: usize) -> bool {
    (0..d).all(|i| (0..d).all(|j| f_eq(a[(i, j)], b[(i, j)])))
}
fn v_eq(a: &Vec3, b: &Vec3, d: usize) -> bool {
    (0..d).all(|i| f_eq(a[i], b[i]))
}
/// An absent tensor is stored as NaN, and one whose stored components are all NaN is read back
/// as absent.
fn om_eq(a: &Option<Mat3>, b: &Option<Mat3>, d: usize) -> bool {
    let nan = Mat3::from_element(f64::NAN);
    m_eq(a.as_ref().unwrap_or(&nan), b.as_ref().unwrap_or(&nan), d)
}
fn ov_eq(a: &Option<Vec3>, b: &Option<Vec3>, d: usize) -> bool {
    let nan = Vec3::from_element(f64::NAN);
    v_eq(a.as_ref().unwrap_or(&nan), b.as_ref().unwrap_or(&nan), d)
}
fn extra_eq(a: &BTreeMap<String, f64>, b: &BTreeMap<String, f64>) -> bool {
    let strip = |m: &BTreeMap<String, f64>| {
        m.iter()
            .filter(|(_, v)| !v.is_nan())
            .map(|(k, v)| (k.clone(), *v))
            .collect::<Vec<_>>()
    };
    strip(a) == strip(b)
}

impl IncrementRecord {
    /// Equality of what a `d`-dimensional file stores: NaN equal to NaN, absent equal to all-NaN,
    /// z components ignored in 2D.
    pub(crate) fn content_eq(&self, o: &Self, d: usize) -> bool {
        self.id == o.id
            && of_eq(self.applied_load, o.applied_load)
            && self.status == o.status
            && self.message == o.message
            && self.input_digest == o.input_digest
            && (
                self.n_grains,
                self.n_contacts,
                self.n_unknowns,
                self.n_equations,
                self.rank,
                self.n_flagged,
            ) == (
                o.n_grains,
                o.n_contacts,
                o.n_unknowns,
                o.n_equations,
                o.rank,
                o.n_flagged,
            )
            && f_eq(self.relative_residual, o.relative_residual)
            && of_eq(self.condition_estimate, o.condition_estimate)
            && m_eq(&self.macro_stress_measured, &o.macro_stress_measured, d)
            && m_eq(
                &self.macro_stress_reconstructed,
                &o.macro_stress_reconstructed,
                d,
            )
            && om_eq(&self.macro_stress_applied, &o.macro_stress_applied, d)
            && extra_eq(&self.extra, &o.extra)
            && self.grains.len() == o.grains.len()
            && self.grains.iter().zip(&o.grains).all(|(a, b)| {
                a.id == b.id
                    && v_eq(&a.centroid, &b.centroid, d)
                    && f_eq(a.volume, b.volume)
                    && om_eq(&a.stress_measured, &b.stress_measured, d)
                    && om_eq(&a.stress_reconstructed, &b.stress_reconstructed, d)
                    && of_eq(a.misfit, b.misfit)
                    && a.flagged == b.flagged
                    && extra_eq(&a.extra, &b.extra)
            })
            && self.contacts.len() == o.contacts.len()
            && self.contacts.iter().zip(&o.contacts).all(|(a, b)| {
                a.key == b.key
                    && v_eq(&a.point, &b.point, d)
                    && ov_eq(&a.normal, &b.normal, d)
                    && of_eq(a.area, b.area)
                    && ov_eq(&a.force, &b.force, d)
                    && ov_eq(&a.force_std, &b.force_std, d)
                    && of_eq(a.normal_force, b.normal_force)
                    && of_eq(a.tangential_force, b.tangential_force)
                    && extra_eq(&a.extra, &b.extra)
            })
    }
}
