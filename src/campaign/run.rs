//! The time-series driver: every increment of a manifest, in parallel, into one results file.
//!
//! [`run_campaign`] selects the increments (`--increments`, `--shard`), loads and solves each one
//! ([`process_increment`]: inputs → stresses → `K f = b` → forces → diagnostics), turns it into an
//! [`IncrementRecord`], writes it as a checkpoint, and puts it into the output.
//!
//! Faults: an increment that cannot be read or solved becomes a record with its status code and
//! the reason (`status`, `status_message`) and the others go on. Nothing half-written is ever
//! left at the output path: each finished increment is written at once, atomically, as a
//! one-increment checkpoint ([`write_checkpoint`]: a results file without the per-contact strings
//! and without deflate, cheap to write) into the checkpoint directory `<output>.parts/`, and the
//! record is dropped once in the output (the driver keeps only the small [`RunRow`]s of the
//! summary, so memory stays flat over hundreds of increments). A killed run leaves only the
//! checkpoints, and `--resume` ([`RunOptions::resume`]) takes up the increments found there (and
//! in an existing output file) instead of computing them again; increments whose status is not ok
//! are computed again.
//!
//! The output. Increments are handed to the workers one at a time in id order, so they finish
//! nearly in order. In a run that reuses nothing, the output is written while the run computes
//! ([`LiveResults`], in the checkpoint directory until it is complete): laid out for the union of
//! the grains and contacts of the increments' fabrics (read first, through the [`TableCache`] the
//! increments then read them from), each finished increment is written into it as soon as those
//! before it are, by whichever worker finds it ready. It is renamed to the output only if every
//! increment went in and that union is exactly the increments' (an increment that fails holds no
//! grains or contacts); otherwise, and with `--resume` or fabrics segmented from volumes, the
//! checkpoints (and the increments reused) are streamed, one at a time, into the output at the end
//! ([`crate::output::netcdf::write_results_from`]). Both give the same file.
//!
//! Every increment is computed sequentially on one thread of the pool, so the file does not
//! depend on the number of threads.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use super::digest::{self, input_digest, FileHashes};
use super::increment::{process_cached, process_solved, FitNoise, IncrementResult, VolumeSpec};
use super::load::{expected_keys, load_increment_cached, LoadedIncrement};
use super::manifest::{parse_ids, IncrementSpec, Manifest};
use crate::diagnostics;
use crate::error::InputError;
use crate::output::netcdf::{
    read_increment, read_index, status, write_checkpoint, write_results_from, ContactRecordOut, GrainRecord, IncrementRecord, IncrementSource, LiveResults, NetcdfError,
    ResultsFile, ResultsMeta,
};
use crate::fabric::tables::TableCache;
use crate::output::netcdf::{ExtraKind, ExtraVariable};
use crate::solve::reuse::{FactorCache, ReuseCounts};
use crate::solve::{Method, SolveError, SolveParams};
use crate::tensor::Vec3;

/// `--shard k/n`: run the increments at positions `k−1, k−1+n, k−1+2n, …` of the selection (k is
/// 1-based, so that `1/4 … 4/4` are the four parts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This part, 1 ≤ k ≤ n.
    pub index: usize,
    /// Number of parts.
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("--shard '{s}': expected k/n with 1 ≤ k ≤ n, e.g. 2/8 (for a Slurm array numbered from 0 use $((SLURM_ARRAY_TASK_ID+1))/n)");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let k: usize = k.trim().parse().map_err(|_| bad())?;
        let n: usize = n.trim().parse().map_err(|_| bad())?;
        if n == 0 || k == 0 || k > n {
            return Err(bad());
        }
        Ok(Shard { index: k, count: n })
    }
}

/// How to run a campaign.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Solver parameters; `None`: the manifest's `[solver]`.
    pub solver: Option<SolveParams>,
    /// Flag mis-measured grains (and re-solve without their stress rows); `None`: the
    /// manifest's `[diagnostics] flag_outliers`.
    pub flag_outliers: Option<bool>,
    /// The increments to run, as ids: a list and ranges with the syntax of the manifest's `ids`
    /// (`"3..10"` excludes 10, `"3..=10"` includes it, `"0..=99:5"` steps), comma-separated, e.g.
    /// `"0,4..=6"`. `None`: all.
    pub increments: Option<String>,
    /// Run one part of the selection.
    pub shard: Option<Shard>,
    /// Reuse the increments already in the checkpoint directory and in an existing output file.
    pub resume: bool,
    /// Worker threads (`None`: rayon's default, one per core).
    pub threads: Option<usize>,
    /// Compute the standard deviation of every force component from the solution covariance
    /// (`true`), or as the manifest's `[diagnostics] force_std` says (`false`).
    pub force_std: bool,
    /// The `history` attribute (the command line).
    pub history: String,
}


/// Why a run could not start or could not write its output.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The manifest or the selection is wrong.
    #[error(transparent)]
    Input(#[from] InputError),
    /// A bad option.
    #[error("{0}")]
    Option(String),
    /// Writing the output (or reading the checkpoints back into it).
    #[error(transparent)]
    Results(#[from] NetcdfError),
    /// `--resume` cannot read the existing output file, whose increments it would reuse. Not
    /// recomputed silently: the output is the user's file, and replacing it would destroy what
    /// may still be recovered from it (a damaged checkpoint, grainforce's own, is recomputed).
    #[error("{error}; --resume cannot reuse it: move it aside (or remove it) and rerun with --resume (the checkpoints are still used, the rest is computed again)")]
    Resume {
        /// Why it cannot be read (names the file).
        error: NetcdfError,
    },
    /// `--resume` found results made with other settings.
    #[error("{}: cannot resume: it was written with other settings ({what}); rerun without --resume (the file is then replaced), or with the settings it was made with", path.display())]
    Incompatible {
        /// The file.
        path: PathBuf,
        /// What differs.
        what: String,
    },
    /// The thread pool.
    #[error("cannot start {threads} worker threads: {message}")]
    Threads {
        /// Requested.
        threads: usize,
        /// The error.
        message: String,
    },
    /// Creating or clearing the checkpoint directory.
    #[error("{}: {message}", path.display())]
    Io {
        /// The directory or file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
}

/// The effective settings of a run (options over the manifest's defaults).
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// Solver parameters.
    pub params: SolveParams,
    /// Flag outliers and re-solve.
    pub flag_outliers: bool,
    /// The flagging rule: the χ² test at α = 1e-3, or, where the manifest gives
    /// `[diagnostics] outlier_threshold = k`, the robust rule `FlagRule::MedianMad { k_mad: k }`.
    pub flag_rule: diagnostics::FlagRule,
    /// Compute the standard deviation of every force component (`contact_force_std`).
    pub force_std: bool,
}

impl Settings {
    /// Options over the manifest's `[solver]` and `[diagnostics]`.
    pub fn of(m: &Manifest, opts: &RunOptions) -> Settings {
        Settings {
            params: opts.solver.unwrap_or_else(|| m.solver.params()),
            flag_outliers: opts.flag_outliers.unwrap_or(m.diagnostics.flag_outliers),
            flag_rule: m.diagnostics.outlier_threshold.map_or(diagnostics::FlagRule::ChiSquare { alpha: 1e-3 }, |k| diagnostics::FlagRule::MedianMad { k_mad: k }),
            force_std: opts.force_std || m.diagnostics.force_std,
        }
    }

    /// The `solver_*` global attributes: everything that shapes the numbers in the file.
    pub fn attributes(&self) -> Vec<(String, String)> {
        let p = &self.params;
        let mut v = vec![("method".to_string(), method_name(p.method).to_string())];
        if let Method::Conic { friction } = p.method {
            v.push(("friction".into(), friction.map_or("none (no tension only)".into(), |f| format!("{f}"))));
            v.push(("tikhonov".into(), format!("{}", p.tikhonov)));
            v.push(("conic_solver".into(), format!("{:?}", p.conic_solver).to_lowercase()));
        }
        v.push(("backend".into(), format!("{:?}", p.backend).to_lowercase()));
        v.push(("weighting".into(), format!("{:?}", p.weighting).to_lowercase()));
        v.push(("rank_condition_limit".into(), format!("{:e}", p.rank_condition_limit)));
        v.push(("flag_outliers".into(), self.flag_outliers.to_string()));
        v.push(("force_std".into(), self.force_std.to_string()));
        v
    }
}

fn method_name(m: Method) -> &'static str {
    match m {
        Method::LeastSquares => "lsq",
        Method::Equilibrium => "equilibrium",
        Method::Conic { .. } => "conic",
    }
}

/// The file's metadata for a run of `m` with `settings`.
pub fn results_meta(m: &Manifest, settings: &Settings, history: &str) -> ResultsMeta {
    let mut meta = ResultsMeta::new(format!("grainforce contact forces: {}", m.name), m.name.clone(), history);
    meta.solver_settings = settings.attributes();
    meta.flag_rule = flag_rule(settings);
    meta.extra_variables = network_variables();
    meta
}

/// The rule by which grains are flagged (the `flag_rule` attribute of `grain_flagged`).
pub fn flag_rule(settings: &Settings) -> String {
    if settings.flag_outliers {
        settings.flag_rule.describe("the stated measurement std, or the robust scale estimate where larger, where every measured grain states one; else the robust scale estimate", true)
    } else {
        "none: flagging not requested (grainforce run --flag-outliers, or [diagnostics] flag_outliers = true)".into()
    }
}

/// The per-increment network statistics, declared as extra variables of the results file.
pub fn network_variables() -> Vec<ExtraVariable> {
    let var = |kind: ExtraKind| move |&(n, u, l): &(&str, &str, &str)| ExtraVariable { name: n.to_string(), kind, units: u.to_string(), long_name: l.to_string() };
    let increment = diagnostics::network::NETWORK_SCALARS.iter().chain(&MACRO_INCREMENT_VARIABLES).chain([&VOLUME_INCREMENT_VARIABLE]).chain(&FIT_INCREMENT_VARIABLES);
    let grain = [&CUT_GRAIN_VARIABLE].into_iter().chain(&GRAIN_FIT_VARIABLES);
    increment.map(var(ExtraKind::Increment)).chain(grain.map(var(ExtraKind::Grain))).collect()
}

fn add_network_stats(r: &mut IncrementRecord, res: &IncrementResult, settings: &Settings) {
    let friction = match settings.params.method {
        Method::Conic { friction } => friction,
        _ => None,
    };
    let stats = diagnostics::network_stats(&res.fabric, &res.solution.forces, &diagnostics::NetworkOptions { friction, ..Default::default() });
    for s in stats.scalars() {
        r.extra.insert(s.name.to_string(), s.value);
    }
}

/// One row of the summary table of a run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RunRow {
    /// Increment id.
    pub id: i64,
    /// Status code ([`status`]).
    pub status: i32,
    /// Why it failed, or warnings.
    pub message: String,
    /// Grains.
    pub grains: usize,
    /// Contacts.
    pub contacts: usize,
    /// Unknowns.
    pub unknowns: usize,
    /// Numerical rank (where analysed).
    pub rank: Option<usize>,
    /// Condition estimate.
    pub condition: Option<f64>,
    /// `‖W(Kf − b)‖ / ‖Wb‖`.
    pub relative_residual: Option<f64>,
    /// `|⟨σ⟩_reconstructed − ⟨σ⟩_applied| / |⟨σ⟩_applied|` (Frobenius, known components).
    pub macro_vs_applied: Option<f64>,
    /// `|⟨σ⟩_reconstructed − ⟨σ⟩_measured| / |⟨σ⟩_measured|`.
    pub macro_vs_measured: Option<f64>,
    /// Grains flagged; `None` where no grain was assessed (no fit: not asked for, or refused for
    /// its memory).
    pub flagged: Option<usize>,
    /// Taken from a checkpoint or an earlier output (`--resume`).
    pub reused: bool,
}

impl RunRow {
    fn of_record(r: &IncrementRecord, reused: bool) -> RunRow {
        let ok = r.status == status::OK || r.status == status::RANK_DEFICIENT;
        // The file's values (add_macro_differences): absent (—, null) where the increment failed.
        let extra = |name: &str| r.extra.get(name).copied().filter(|v| v.is_finite());
        RunRow {
            id: r.id,
            status: r.status,
            message: r.message.clone(),
            grains: r.n_grains as usize,
            contacts: r.n_contacts as usize,
            unknowns: r.n_unknowns as usize,
            rank: (ok && r.rank >= 0 && r.n_unknowns > 0).then_some(r.rank as usize),
            condition: r.condition_estimate,
            relative_residual: r.relative_residual.is_finite().then_some(r.relative_residual),
            macro_vs_applied: extra(MACRO_INCREMENT_VARIABLES[0].0),
            macro_vs_measured: extra(MACRO_INCREMENT_VARIABLES[1].0),
            flagged: r.grains.iter().any(|g| g.flagged.is_some()).then_some(r.n_flagged as usize),
            reused,
        }
    }
    /// Failed: status other than ok.
    pub fn failed(&self) -> bool {
        self.status != status::OK
    }
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The output file.
    pub output: PathBuf,
    /// One row per increment run or reused, by id.
    pub rows: Vec<RunRow>,
    /// Wall time, s.
    pub seconds: f64,
    /// How the Cholesky factorisations of the run's normal matrices were made: increments on
    /// one fabric with the same stds share one ([`crate::solve::reuse`]).
    pub factorisations: ReuseCounts,
    /// What the user must know though the run went on: damaged checkpoints that `--resume` did
    /// not use (their increments computed again where the run takes them), each naming the file.
    pub warnings: Vec<String>,
}

impl RunReport {
    /// Increments whose status is not ok.
    pub fn failed(&self) -> usize {
        self.rows.iter().filter(|r| r.failed()).count()
    }

    /// The one-screen summary table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "  inc   grains contacts  status          rank/unknowns   cond.   rel.resid  |<s>rec-applied|/|applied|  flagged");
        let _ = writeln!(s, "------ -------- -------- --------------- -------------- -------- --------- ---------------------------  -------");
        let fmt_o = |v: Option<f64>, prec: usize| v.map_or("—".to_string(), |v| format!("{v:.prec$e}"));
        for r in &self.rows {
            let st = status_name(r.status);
            let st = if r.reused { format!("{st} (resumed)") } else { st.to_string() };
            let rank = r.rank.map_or("—".to_string(), |k| format!("{k}/{}", r.unknowns));
            let _ = writeln!(
                s,
                "{:>6} {:>8} {:>8} {:<15} {:>14} {:>8} {:>9} {:>27}  {:>7}",
                r.id,
                r.grains,
                r.contacts,
                st,
                rank,
                fmt_o(r.condition, 1),
                fmt_o(r.relative_residual, 2),
                fmt_o(r.macro_vs_applied, 2),
                r.flagged.map_or("—".to_string(), |n| n.to_string())
            );
        }
        for r in self.rows.iter().filter(|r| !r.message.is_empty()) {
            let _ = writeln!(s, "increment {}: {}", r.id, r.message);
        }
        let f = self.factorisations;
        if f.reused + f.numeric_only > 0 {
            let _ = writeln!(
                s,
                "sparse Cholesky factorisations: {} made, {} on the symbolic analysis of an earlier one (same contacts), {} reused whole (same fabric and stds)",
                f.factorised, f.numeric_only, f.reused
            );
        }
        s
    }
}

/// The word of a status code.
pub fn status_name(code: i32) -> &'static str {
    match code {
        status::OK => "ok",
        status::RANK_DEFICIENT => "rank deficient",
        status::NOT_CONVERGED => "not converged",
        status::INPUT_ERROR => "input error",
        status::FAILED => "solve failed",
        _ => "unknown",
    }
}

/// Progress of a run, reported from the worker threads.
pub trait Progress: Sync {
    /// The run starts: `total` increments to compute, `reused` taken from checkpoints.
    fn start(&self, total: usize, reused: usize);
    /// An increment is done.
    fn done(&self, row: &RunRow);
    /// Everything is computed (the output is being written).
    fn finish(&self);
}

/// A [`Progress`] that shows nothing.
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&self, _: usize, _: usize) {}
    fn done(&self, _: &RunRow) {}
    fn finish(&self) {}
}

/// The increments of `m` selected by `increments` (ids; see [`RunOptions::increments`]) and
/// `shard`, in manifest order (by id). A listed id that the manifest lacks is an error; ranges
/// select the ids they contain.
pub fn select<'m>(m: &'m Manifest, increments: Option<&str>, shard: Option<Shard>) -> Result<Vec<&'m IncrementSpec>, RunError> {
    let mut specs: Vec<&IncrementSpec> = m.increments.iter().collect();
    specs.sort_by_key(|s| s.id);
    if let Some(sel) = increments {
        let mut wanted = BTreeSet::new();
        for item in sel.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            if let Ok(id) = item.parse::<i64>() {
                if m.increment(id).is_none() {
                    let have: Vec<String> = specs.iter().map(|s| s.id.to_string()).collect();
                    return Err(RunError::Option(format!(
                        "--increments {sel}: {} has no increment {id} (it has {})",
                        m.path.display(),
                        abbreviate(&have)
                    )));
                }
                wanted.insert(id);
            } else {
                let ids = parse_ids(&toml::Value::String(item.to_string())).map_err(|e| RunError::Option(format!("--increments {sel}: {e}")))?;
                wanted.extend(ids);
            }
        }
        specs.retain(|s| wanted.contains(&s.id));
        if specs.is_empty() {
            return Err(RunError::Option(format!("--increments {sel} selects none of the increments of {}", m.path.display())));
        }
    }
    if let Some(sh) = shard {
        specs = specs.into_iter().enumerate().filter(|(i, _)| i % sh.count == sh.index - 1).map(|(_, s)| s).collect();
    }
    Ok(specs)
}

fn abbreviate(ids: &[String]) -> String {
    if ids.len() <= 12 {
        ids.join(", ")
    } else {
        format!("{}, …, {} ({} increments)", ids[..5].join(", "), ids[ids.len() - 3..].join(", "), ids.len())
    }
}

/// The checkpoint directory of `output`: `<output>.parts/`.
pub fn checkpoint_dir(output: &Path) -> PathBuf {
    let mut name = output.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".parts");
    output.with_file_name(name)
}

/// Sorted ids as ranges: `0–3, 7, 9–10`.
fn id_ranges(ids: &[i64]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < ids.len() {
        let mut j = i;
        while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
            j += 1;
        }
        out.push(if j > i { format!("{}–{}", ids[i], ids[j]) } else { ids[i].to_string() });
        i = j + 1;
    }
    out.join(", ")
}

fn checkpoint_path(dir: &Path, id: i64) -> PathBuf {
    dir.join(format!("increment_{id}.nc"))
}

/// Processes one increment into its record; never fails: a failure is the record's status.
pub fn process_increment(m: &Manifest, spec: &IncrementSpec, settings: &Settings) -> IncrementRecord {
    process_increment_cached(m, spec, settings, &TableCache::disabled(), &FactorCache::new(), &FileHashes::new())
}

/// [`process_increment`], reading the fabric tables through `cache` and taking the normal
/// matrix's factor from `factors` where an earlier increment made it (a run's increments often
/// share one fabric, and with the same stds one normal matrix: [`crate::solve::reuse`]).
///
/// The record's `input_digest` is taken before the inputs are read (with the hashes of `files`),
/// so that a file changed during the run is caught by the next `--resume`, not recorded as read;
/// it is empty if an input cannot be read (the increment then fails to load, and `--resume`
/// computes failed increments again).
pub fn process_increment_cached(m: &Manifest, spec: &IncrementSpec, settings: &Settings, cache: &TableCache, factors: &FactorCache, files: &FileHashes) -> IncrementRecord {
    let digest = input_digest(m, spec, files).unwrap_or_default();
    let mut rec = process_unhashed(m, spec, settings, cache, factors);
    rec.input_digest = digest;
    rec
}

fn process_unhashed(m: &Manifest, spec: &IncrementSpec, settings: &Settings, cache: &TableCache, factors: &FactorCache) -> IncrementRecord {
    let loaded = match load_increment_cached(m, spec, cache) {
        Ok(l) => l,
        Err(e) => return failed_record(spec, status::INPUT_ERROR, e.to_string()),
    };
    let vol = VolumeSpec { volume: spec.volume, thickness: m.thickness };
    let n_grains = loaded.fabric.grains.len();
    let n_contacts = loaded.fabric.contacts.len();
    let result = process_loaded(&loaded, settings, &vol, factors);
    match result {
        Ok((res, std)) => {
            let mut r = record_of(spec, &loaded, &res, m.diagnostics.symmetry_tolerance, m.thickness);
            if let Some(std) = std {
                for (c, s) in r.contacts.iter_mut().zip(std) {
                    c.force_std = Some(s);
                }
            }
            add_network_stats(&mut r, &res, settings);
            add_fit_variables(&mut r, &res);
            add_macro_differences(&mut r, m.dim.n());
            r
        }
        Err(e) => {
            let code = match e {
                // Fewer equations than unknowns: rank deficient by counting alone.
                SolveError::RankDeficient { .. } | SolveError::Underdetermined { .. } => status::RANK_DEFICIENT,
                SolveError::Conic { .. } => status::NOT_CONVERGED,
                _ => status::FAILED,
            };
            let mut r = failed_record(spec, code, e.to_string());
            r.n_grains = n_grains as i64;
            r.n_contacts = n_contacts as i64;
            match e {
                SolveError::RankDeficient { rank, unknowns, condition, .. } => {
                    r.rank = rank as i64;
                    r.n_unknowns = unknowns as i64;
                    r.condition_estimate = Some(condition);
                }
                SolveError::Underdetermined { unknowns, equations, .. } => {
                    r.n_unknowns = unknowns as i64;
                    r.n_equations = equations as i64;
                }
                _ => {}
            }
            r
        }
    }
}

fn process_loaded(l: &LoadedIncrement, settings: &Settings, vol: &VolumeSpec, factors: &FactorCache) -> Result<(IncrementResult, Option<Vec<Vec3>>), SolveError> {
    if !settings.flag_outliers && !settings.force_std {
        return Ok((process_cached(l.fabric.clone(), l.stresses.clone(), &settings.params, vol, factors)?, None));
    }
    // The fit: standardised misfits from the hat matrix, flagging with re-solves, force std.
    let volume = vol.volume.or_else(|| diagnostics::assembly_volume(&l.fabric, vol.thickness).ok());
    let opts = diagnostics::FlagOptions {
        flag: settings.flag_outliers,
        rule: settings.flag_rule,
        force_std: settings.force_std,
        volume,
        ..diagnostics::FlagOptions::default()
    };
    let fit = match diagnostics::fit_and_flag_cached(&l.fabric, &l.stresses, &settings.params, &opts, factors) {
        Ok(fit) => fit,
        Err(e @ SolveError::FactorTooLarge { .. }) => {
            // The fit needs a factor the solve does not: the forces are still worth having.
            let mut res = process_cached(l.fabric.clone(), l.stresses.clone(), &settings.params, vol, factors)?;
            res.notes.push(format!("no misfit statistics, flags or force std: {e}"));
            return Ok((res, None));
        }
        Err(e) => return Err(e),
    };
    let mut res = process_solved(l.fabric.clone(), l.stresses.clone(), fit.system.counts, fit.solution.clone(), vol);
    if let Some(why) = &fit.stopped {
        res.notes.push(format!("outlier flagging: {why}"));
    }
    if let Some(w) = fit.noise_warning() {
        res.notes.push(w);
    }
    res.misfit = fit.grains.iter().map(|g| g.misfit).collect();
    if settings.flag_outliers {
        res.flagged = Some(fit.grains.iter().map(|g| g.flagged).collect());
    }
    res.fit = Some(fit.grains);
    res.noise_scale = Some(FitNoise { reported: fit.noise_scale, estimate: fit.noise_scale_estimate });
    Ok((res, fit.force_std))
}

/// Per-increment relative differences of the macroscopic stresses, `‖a − b‖_F / ‖b‖_F` (the three
/// of `grainforce report`), NaN where either is unknown or `b` is zero.
const MACRO_INCREMENT_VARIABLES: [(&str, &str, &str); 3] = [
    ("macro_difference_reconstructed_applied", "1", "|macro_stress_reconstructed - macro_stress_applied| / |macro_stress_applied| (Frobenius)"),
    ("macro_difference_reconstructed_measured", "1", "|macro_stress_reconstructed - macro_stress_measured| / |macro_stress_measured| (Frobenius)"),
    ("macro_difference_measured_applied", "1", "|macro_stress_measured - macro_stress_applied| / |macro_stress_applied| (Frobenius)"),
];

/// [`MACRO_INCREMENT_VARIABLES`] of `r` into its extra values, where known.
fn add_macro_differences(r: &mut IncrementRecord, dim: usize) {
    let [rm, ra, ma] = diagnostics::macro_differences(&r.macro_stress_measured, &r.macro_stress_reconstructed, r.macro_stress_applied.as_ref(), dim);
    for ((name, _, _), d) in MACRO_INCREMENT_VARIABLES.iter().zip([ra, rm, ma]) {
        if let Some(d) = d {
            r.extra.insert(name.to_string(), d);
        }
    }
}

/// The specimen volume Ω of the increment's ⟨σ⟩ (Eq. 11 and 12), where known: what a reader
/// needs to go from ⟨σ⟩ back to Σ V_p σ̄_p or to the boundary forces.
const VOLUME_INCREMENT_VARIABLE: (&str, &str, &str) =
    ("specimen_volume", "m3", "specimen volume V of macro_stress_measured and macro_stress_reconstructed: the volume given in the manifest, or the box bounded by the boundary planes (2D: area times thickness); NaN where unknown");

/// Per-grain flag of the grains cut by the field of view, where the fabric's source says
/// ([`super::load::LoadReport::cut_grains`]): a cut grain's balance is incomplete, so its misfit
/// says little about its measurement.
const CUT_GRAIN_VARIABLE: (&str, &str, &str) =
    ("grain_cut", "1", "1 if the field of view cuts the grain (from the labelled volume, or the fabric table's cut column), 0 if not; NaN where the fabric does not say");

/// Per-increment variables of the fit ([`FitNoise`]), written where the fit ran.
const FIT_INCREMENT_VARIABLES: [(&str, &str, &str); 2] = [
    ("noise_scale", "1", "noise scale kappa of grain_chi2, grain_p_value and contact_force_std: 1 where every measured grain states a std, else noise_scale_estimate"),
    ("noise_scale_estimate", "1", "robust estimate of the grains' stress residuals over their stated std (unflagged grains; about 1 when the stds are right)"),
];

/// Per-grain variables of the fit ([`diagnostics::GrainFit`]), written where the fit ran. (A
/// flagged grain's `grain_stress_reconstructed` is what the other grains predict for it: Eq. 5
/// with forces solved without its stress rows.)
const GRAIN_FIT_VARIABLES: [(&str, &str, &str); 8] = [
    ("grain_chi2", "1", "chi-square of the grain's standardised stress residual (prediction residual for a flagged grain)"),
    ("grain_dof", "1", "degrees of freedom of grain_chi2"),
    ("grain_p_value", "1", "probability of a chi-square at least grain_chi2 for a well-measured grain"),
    ("grain_residual_relative", "1", "|sigma_measured - sigma_reconstructed| / |sigma_measured| (Frobenius)"),
    ("grain_residual_over_std", "1", "rms of the independent components (6 in 3D, 3 in 2D) of sigma_measured - sigma_reconstructed, over std"),
    ("grain_force_imbalance", "N", "norm of the grain's force imbalance with the solved forces"),
    ("grain_moment_imbalance", "N m", "norm of the grain's moment imbalance with the solved forces"),
    ("grain_macro_influence", "Pa", "|change of macro_stress_reconstructed| if the flagged grain's stress rows were put back"),
];

fn add_fit_variables(r: &mut IncrementRecord, res: &IncrementResult) {
    if let Some(k) = res.noise_scale {
        r.extra.insert(FIT_INCREMENT_VARIABLES[0].0.to_string(), k.reported);
        r.extra.insert(FIT_INCREMENT_VARIABLES[1].0.to_string(), k.estimate);
    }
    let Some(fit) = &res.fit else { return };
    for (gr, g) in r.grains.iter_mut().zip(fit) {
        let vals = [
            g.chi2,
            (g.dof > 0).then_some(g.dof as f64),
            g.p_value,
            g.relative_to_stress,
            g.relative_to_std,
            Some(g.force_imbalance.norm()),
            Some(g.moment_imbalance.norm()),
            g.influence.map(|m| m.norm()),
        ];
        for ((name, _, _), v) in GRAIN_FIT_VARIABLES.iter().zip(vals) {
            if let Some(v) = v {
                gr.extra.insert(name.to_string(), v);
            }
        }
    }
}

fn failed_record(spec: &IncrementSpec, code: i32, message: String) -> IncrementRecord {
    let mut r = IncrementRecord::new(spec.id);
    r.applied_load = spec.applied_load;
    r.status = code;
    r.message = message;
    r.macro_stress_applied = spec.applied_stress;
    r.rank = -1;
    r.n_flagged = -1;
    r
}

/// The record of a processed increment (`thickness`: of a 2D campaign, for the contact-point
/// check of [`super::check::physics_warnings`]).
pub fn record_of(spec: &IncrementSpec, l: &LoadedIncrement, res: &IncrementResult, symmetry_tolerance: f64, thickness: Option<f64>) -> IncrementRecord {
    let f = &res.fabric;
    let mut r = IncrementRecord::new(spec.id);
    r.applied_load = spec.applied_load;
    r.n_grains = f.grains.len() as i64;
    r.n_contacts = f.contacts.len() as i64;
    r.n_unknowns = res.counts.unknowns as i64;
    r.n_equations = res.counts.equations as i64;
    match &res.solution.rank {
        Some(rk) => {
            r.rank = rk.rank as i64;
            r.condition_estimate = Some(rk.condition);
            if !rk.full_rank {
                r.status = status::RANK_DEFICIENT;
            }
        }
        None => r.rank = -1,
    }
    r.relative_residual = res.solution.relative_residual;
    if let Some((m, _)) = res.macro_measured {
        r.macro_stress_measured = m;
    }
    if let Some(m) = res.macro_reconstructed {
        r.macro_stress_reconstructed = m;
    }
    r.macro_stress_applied = spec.applied_stress.or(res.macro_applied);
    if let Some((v, _)) = res.volume {
        r.extra.insert(VOLUME_INCREMENT_VARIABLE.0.to_string(), v);
    }
    let flagged = res.flagged.as_ref();
    // −1 where no grain was assessed (flagging not asked for), as `rank` where not computed.
    r.n_flagged = flagged.map_or(-1, |f| f.iter().filter(|x| **x).count() as i64);
    let cut: Option<std::collections::HashSet<i64>> = l.report.cut_grains.as_ref().map(|c| c.iter().copied().collect());
    r.grains = f
        .grains
        .iter()
        .enumerate()
        .map(|(p, g)| {
            let mut gr = GrainRecord::of(g);
            gr.stress_measured = res.stresses.stress[p].map(|s| s.0);
            gr.stress_reconstructed = Some(res.reconstructed[p].0);
            gr.misfit = res.misfit[p];
            // A grain without a measured stress has no misfit: not assessed (fill −1).
            gr.flagged = flagged.filter(|_| res.stresses.stress[p].is_some()).map(|fl| fl[p]);
            if let Some(cut) = &cut {
                gr.extra.insert(CUT_GRAIN_VARIABLE.0.to_string(), if cut.contains(&g.id.0) { 1.0 } else { 0.0 });
            }
            gr
        })
        .collect();
    r.contacts = f
        .contacts
        .iter()
        .zip(&res.solution.forces)
        .map(|(c, force)| ContactRecordOut::from_fabric(f, c, Some(*force), None))
        .collect();
    let volume_known = res.volume.is_some();
    let mut warnings: Vec<String> = super::check::physics_warnings(f, &res.stresses, &res.counts, Some(&l.report), volume_known, symmetry_tolerance, thickness)
        .iter()
        .map(|w| format!("warning: {}", w.render()))
        .collect();
    if r.status == status::RANK_DEFICIENT {
        warnings.push("rank deficient: some forces are not determined by the data".into());
    }
    warnings.extend(res.notes.iter().cloned());
    r.message = warnings.join("; ");
    r
}


/// Runs the campaign `m` into `output`. Returns the report (whose [`RunReport::failed`] counts the
/// increments that failed; their reasons are in the rows and in the file), or an error if the run
/// could not start or its output could not be written.
pub fn run_campaign(m: &Manifest, opts: &RunOptions, output: &Path, progress: &dyn Progress) -> Result<RunReport, RunError> {
    let t0 = Instant::now();
    let specs = select(m, opts.increments.as_deref(), opts.shard)?;
    let settings = Settings::of(m, opts);
    let mut meta = results_meta(m, &settings, &opts.history);
    let dim = m.dim.n();
    let dir = checkpoint_dir(output);

    // What is already done: where each reused increment is (it is read again, one at a time,
    // by the final write) and its summary row. No record is kept.
    let mut done: BTreeMap<i64, IncrementSource> = BTreeMap::new();
    let mut rows: Vec<RunRow> = Vec::new();
    let mut warnings: Vec<String> = Vec::new();
    // The content hashes of the input files, shared by the resume check and the workers.
    let files = FileHashes::new();
    if opts.resume {
        let wanted: BTreeSet<i64> = specs.iter().map(|s| s.id).collect();
        let mut stale: BTreeMap<i64, (PathBuf, String)> = BTreeMap::new();
        let mut kept_unchecked: Vec<String> = Vec::new();
        // The wanted increments' inputs hashed now, several files at a time (the workers then
        // find the hashes of the increments they compute in `files`).
        let digests: BTreeMap<i64, Result<String, digest::DigestError>> = {
            use rayon::prelude::*;
            specs.par_iter().map(|s| (s.id, input_digest(m, s, &files))).collect()
        };
        let mut sources: Vec<PathBuf> = Vec::new();
        if output.is_file() {
            sources.push(output.to_path_buf());
        }
        if dir.is_dir() {
            let mut parts: Vec<PathBuf> = std::fs::read_dir(&dir)
                .map_err(|e| RunError::Io { path: dir.clone(), message: format!("cannot list the checkpoints: {e}") })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "nc"))
                .collect();
            parts.sort();
            sources.extend(parts);
        }
        // Every file checked for damage first, several at a time (a child process each).
        let checks = crate::output::netcdf::probe_each(&sources.iter().map(PathBuf::as_path).collect::<Vec<_>>());
        for (src, check) in sources.into_iter().zip(checks) {
            // A checkpoint that cannot be read (damaged on disk, cut short, …) is not used: its
            // increment is computed again, and the checkpoint replaced. The existing output
            // cannot be read: an error (see `RunError::Resume`).
            let checkpoint = src.as_path() != output;
            // Checkpoints are `increment_{id}.nc`, one increment each.
            let id = src.file_stem().and_then(|s| s.to_str()).and_then(|s| s.strip_prefix("increment_")).and_then(|s| s.parse::<i64>().ok());
            let unusable = |e: NetcdfError, done: &BTreeMap<i64, IncrementSource>| match id {
                Some(id) if wanted.contains(&id) && !done.contains_key(&id) => format!("checkpoint not used, increment {id} is computed again: {e}"),
                _ => format!("checkpoint not used: {e}"),
            };
            let index = match check.and_then(|()| read_index(&src)) {
                Ok(ix) => ix,
                Err(e) if checkpoint => {
                    warnings.push(unusable(e, &done));
                    continue;
                }
                Err(error) => return Err(RunError::Resume { error }),
            };
            check_compatible(&src, &index.meta, index.dim, &meta, dim)?;
            if !checkpoint && !index.meta.history.is_empty() {
                // The output resumed keeps its history: one line per command that made it.
                meta.history = format!("{}\n{}", index.meta.history, opts.history);
            }
            for (position, (&id, &st)) in index.increment_ids.iter().zip(&index.statuses).enumerate() {
                // Failed increments are computed again (their input may have been fixed).
                if st == status::OK && wanted.contains(&id) && !done.contains_key(&id) {
                    let rec = match read_increment(&src, position) {
                        Ok(rec) => rec,
                        Err(e) if checkpoint => {
                            warnings.push(unusable(e, &done));
                            continue;
                        }
                        Err(error) => return Err(RunError::Resume { error }),
                    };
                    // Reused only if made from the same inputs; inputs that cannot be read now
                    // (raw data archived elsewhere) keep the result, with a warning.
                    match &digests[&id] {
                        Ok(now) => {
                            if let Some(why) = digest::changes(&rec.input_digest, now) {
                                stale.insert(id, (src.clone(), why));
                                continue;
                            }
                        }
                        Err(e) => kept_unchecked.push(format!("increment {id} kept from {}, unchecked: {e}", src.display())),
                    }
                    rows.push(RunRow::of_record(&rec, true));
                    done.insert(id, IncrementSource { id, path: src.clone(), position });
                }
            }
        }
        // A stale copy is not worth a warning where a current one was found after it. One line
        // per file and reason (an output of an earlier grainforce: every increment, one line).
        let mut grouped: BTreeMap<(PathBuf, String), Vec<i64>> = BTreeMap::new();
        for (id, key) in stale.into_iter().filter(|(id, _)| !done.contains_key(id)) {
            grouped.entry(key).or_default().push(id);
        }
        for ((src, why), ids) in grouped {
            let which = if ids.len() == 1 { format!("increment {}", ids[0]) } else { format!("increments {}", id_ranges(&ids)) };
            warnings.push(format!("{which} of {}: computed again: {why}", src.display()));
        }
        warnings.extend(kept_unchecked);
    } else if dir.exists() {
        // Checkpoints of an earlier, interrupted run: not wanted without --resume.
        std::fs::remove_dir_all(&dir).map_err(|e| RunError::Io { path: dir.clone(), message: format!("cannot remove the stale checkpoints of an earlier run: {e}") })?;
    }
    std::fs::create_dir_all(&dir).map_err(|e| RunError::Io { path: dir.clone(), message: format!("cannot create the checkpoint directory: {e}") })?;

    let todo: Vec<&IncrementSpec> = specs.iter().copied().filter(|s| !done.contains_key(&s.id)).collect();
    let cache = TableCache::new();
    let factors = FactorCache::new();
    // A fresh run writes its output while it computes, in id order, into a file laid out for
    // the union of the fabrics' grains and contacts (known before any solve; the file is put in
    // place only if that union is exactly the increments', see `LiveResults`). A run that
    // reuses increments, or whose fabrics are volumes to segment, writes it at the end.
    let layout = if done.is_empty() && !todo.is_empty() { expected_keys(m, &todo, &cache) } else { None };
    progress.start(todo.len(), done.len());
    let sink = Sink::new(layout.map(|(grains, contacts)| LivePlan { output, tmp: live_temp_path(&dir), meta: &meta, dim, grains, contacts }));
    // Increments are handed out in id order, one at a time, to whichever worker is free, so
    // that they finish nearly in order (the output is written in order) and the workers finish
    // together. Each worker writes its increment's checkpoint and keeps only the summary row:
    // memory does not grow with the number of increments.
    let next = AtomicUsize::new(0);
    let failure: Mutex<Option<RunError>> = Mutex::new(None);
    let computed: Mutex<Vec<RunRow>> = Mutex::new(Vec::with_capacity(todo.len()));
    let worker = || loop {
        if failure.lock().unwrap_or_else(|p| p.into_inner()).is_some() {
            return;
        }
        let i = next.fetch_add(1, Ordering::SeqCst);
        let Some(spec) = todo.get(i) else { return };
        let step = || -> Result<(RunRow, IncrementRecord), RunError> {
            let rec = process_increment_cached(m, spec, &settings, &cache, &factors, &files);
            let mut one = ResultsFile::from_increments(meta.clone(), dim, vec![rec])?;
            write_checkpoint(&checkpoint_path(&dir, spec.id), &one)?;
            let rec = one.increments.pop().expect("one increment");
            Ok((RunRow::of_record(&rec, false), rec))
        };
        match step() {
            Ok((row, rec)) => {
                progress.done(&row);
                sink.push(i, rec, &dir, spec.id);
                computed.lock().unwrap_or_else(|p| p.into_inner()).push(row);
            }
            Err(e) => {
                failure.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert(e);
                return;
            }
        }
    };
    // One worker loop per thread of the pool: a broadcast job runs on its own thread only, so a
    // thread waiting inside a solve's parallel loop cannot pick up a second worker loop (which
    // would hold its own increment back until that loop ran out of work).
    let work = || {
        rayon::broadcast(|_| worker());
    };
    match opts.threads {
        Some(t) => rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .map_err(|e| RunError::Threads { threads: t, message: e.to_string() })?
            .install(work),
        None => work(),
    }
    if let Some(e) = failure.into_inner().unwrap_or_else(|p| p.into_inner()) {
        // The checkpoints written are kept for --resume; a checkpoint directory left empty
        // (the first write failed: a full disk) is not.
        drop(sink);
        let _ = std::fs::remove_dir(&dir);
        return Err(e);
    }
    let computed = computed.into_inner().unwrap_or_else(|p| p.into_inner());
    progress.finish();

    for row in &computed {
        done.insert(row.id, IncrementSource { id: row.id, path: checkpoint_path(&dir, row.id), position: 0 });
    }
    rows.extend(computed);
    rows.sort_by_key(|r| r.id);
    // The output written during the run, if every increment went in and its layout is exact;
    // otherwise the final file, streamed from the checkpoints (and the reused sources) one
    // increment at a time: the same content as `write_results` of all the records at once.
    let in_place = match sink.into_live() {
        Some(live) if live.written().len() == todo.len() => live.finish().ok().flatten().is_some(),
        _ => false,
    };
    if !in_place {
        let sources: Vec<IncrementSource> = done.into_values().collect();
        write_results_from(output, &meta, dim, &sources)?;
    }
    // The output is in place: the checkpoints are no longer needed.
    let _ = std::fs::remove_dir_all(&dir);
    Ok(RunReport { output: output.to_path_buf(), rows, seconds: t0.elapsed().as_secs_f64(), factorisations: factors.counts(), warnings })
}

/// The temporary name of the output written during a run: in the checkpoint directory (so that a
/// killed run leaves nothing beside the output, and the next run clears it), without the `.nc`
/// extension of the checkpoints that `--resume` reads.
fn live_temp_path(dir: &Path) -> PathBuf {
    dir.join("output.nc.tmp")
}

/// At most this many finished increments wait in memory for an earlier one to be written to the
/// output; beyond, they are read back from their checkpoints when their turn comes (memory stays
/// flat whatever one slow increment holds up).
const MAX_WAITING: usize = 4;

/// An increment waiting for its turn in the output.
enum Waiting {
    Record(Box<IncrementRecord>),
    Checkpoint(PathBuf),
}

/// What the output written during the run is created with (by the first worker to finish an
/// increment, so that defining it, which writes the contact labels, overlaps the computation).
struct LivePlan<'a> {
    output: &'a Path,
    tmp: PathBuf,
    meta: &'a ResultsMeta,
    dim: usize,
    grains: Vec<i64>,
    contacts: Vec<crate::output::netcdf::ContactKey>,
}

/// The output written during the run: the finished increments wait here until all those before
/// them (in the order handed out) are written, and whichever worker finds the next one ready
/// writes it.
struct Sink<'a> {
    /// Position (in the order handed out) → the finished increment.
    waiting: Mutex<BTreeMap<usize, Waiting>>,
    /// The file, once created; `None` before, and once given up (or never planned).
    writer: Mutex<Option<LiveResults>>,
    /// The file still to create.
    plan: Mutex<Option<LivePlan<'a>>>,
    /// The position the file needs next.
    next: AtomicUsize,
    alive: std::sync::atomic::AtomicBool,
}

impl<'a> Sink<'a> {
    fn new(plan: Option<LivePlan<'a>>) -> Sink<'a> {
        let alive = plan.is_some();
        Sink { waiting: Mutex::new(BTreeMap::new()), writer: Mutex::new(None), plan: Mutex::new(plan), next: AtomicUsize::new(0), alive: alive.into() }
    }

    /// Hands in the increment at position `i`, then writes whatever is ready unless another
    /// worker is doing so (it then writes this one too).
    fn push(&self, i: usize, rec: IncrementRecord, dir: &Path, id: i64) {
        if !self.alive.load(Ordering::SeqCst) {
            return;
        }
        {
            let mut w = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
            let item = if w.len() >= MAX_WAITING { Waiting::Checkpoint(checkpoint_path(dir, id)) } else { Waiting::Record(Box::new(rec)) };
            w.insert(i, item);
        }
        loop {
            let Ok(mut writer) = self.writer.try_lock() else {
                // The worker holding it looks again after letting go (below).
                return;
            };
            if writer.is_none() {
                if let Some(p) = self.plan.lock().unwrap_or_else(|p| p.into_inner()).take() {
                    *writer = LiveResults::create(p.output, &p.tmp, p.meta, p.dim, p.grains, p.contacts).ok();
                }
            }
            loop {
                let k = self.next.load(Ordering::SeqCst);
                let Some(item) = self.waiting.lock().unwrap_or_else(|p| p.into_inner()).remove(&k) else { break };
                let ok = match writer.as_mut() {
                    Some(live) => {
                        let rec = match item {
                            Waiting::Record(r) => Some(*r),
                            Waiting::Checkpoint(p) => read_increment(&p, 0).ok(),
                        };
                        // An increment outside the expected layout, or a failed write: the output
                        // is written from the checkpoints at the end instead.
                        // (`put` checks that it fits.)
                        match rec {
                            Some(r) => live.put(&r).is_ok(),
                            None => false,
                        }
                    }
                    None => false,
                };
                if !ok {
                    *writer = None;
                    self.alive.store(false, Ordering::SeqCst);
                    self.waiting.lock().unwrap_or_else(|p| p.into_inner()).clear();
                    return;
                }
                self.next.store(k + 1, Ordering::SeqCst);
            }
            drop(writer);
            // An increment handed in after the last look, while this worker held the writer,
            // would otherwise wait for the next one to finish.
            let k = self.next.load(Ordering::SeqCst);
            if !self.waiting.lock().unwrap_or_else(|p| p.into_inner()).contains_key(&k) {
                return;
            }
        }
    }

    fn into_live(self) -> Option<LiveResults> {
        self.writer.into_inner().unwrap_or_else(|p| p.into_inner())
    }
}

/// `--resume` reuses results only if they were made the same way.
fn check_compatible(path: &Path, file_meta: &ResultsMeta, file_dim: usize, meta: &ResultsMeta, dim: usize) -> Result<(), RunError> {
    let incompatible = |what: String| RunError::Incompatible { path: path.to_path_buf(), what };
    if file_dim != dim {
        return Err(incompatible(format!("{file_dim}D, this campaign is {dim}D")));
    }
    if file_meta.campaign != meta.campaign {
        return Err(incompatible(format!("campaign '{}', this one is '{}'", file_meta.campaign, meta.campaign)));
    }
    if file_meta.solver_settings != meta.solver_settings {
        let show = |s: &[(String, String)]| s.iter().map(|(k, v)| format!("{k} = {v}")).collect::<Vec<_>>().join(", ");
        return Err(incompatible(format!("solver {}; now {}", show(&file_meta.solver_settings), show(&meta.solver_settings))));
    }
    let mut a = file_meta.clone();
    a.history = meta.history.clone();
    if &a != meta {
        return Err(incompatible("its global attributes differ (another grainforce version?)".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn id_ranges_join_consecutive_ids() {
        assert_eq!(id_ranges(&[0, 1, 2, 3, 7, 9, 10]), "0–3, 7, 9–10");
        assert_eq!(id_ranges(&[5]), "5");
        assert_eq!(id_ranges(&[-2, -1, 4]), "-2–-1, 4");
    }

    /// schemas/results.cdl lists the extra variables `grainforce run` declares, in their order,
    /// with their units and long names, and docs/results-file.md names each.
    #[test]
    fn the_results_schema_lists_every_extra_variable_of_run() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let cdl = std::fs::read_to_string(root.join("schemas/results.cdl")).unwrap();
        let docs = std::fs::read_to_string(root.join("docs/results-file.md")).unwrap();
        let declared: Vec<&str> = cdl.lines().filter_map(|l| l.trim().strip_prefix("double ")).collect();
        let mut at = declared.iter().position(|d| d.starts_with("coordination_number(")).expect("the extras' list");
        for v in network_variables() {
            let dims = match v.kind {
                ExtraKind::Increment => "increment",
                ExtraKind::Grain => "increment, grain",
                ExtraKind::Contact => "increment, contact",
            };
            assert_eq!(declared.get(at).copied(), Some(format!("{}({dims}) ;", v.name).as_str()), "in order");
            at += 1;
            for line in [format!("{}:units = \"{}\" ;", v.name, v.units), format!("{}:long_name = \"{}\" ;", v.name, v.long_name)] {
                assert!(cdl.lines().any(|l| l.trim() == line), "schemas/results.cdl lacks: {line}");
            }
            assert!(docs.contains(&format!("`{}`", v.name)), "docs/results-file.md does not name `{}`", v.name);
        }
        assert_eq!(declared.len(), at, "no extra beyond run's");
    }
}
