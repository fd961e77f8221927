//! One load increment from its fabric and stresses to forces, fit and macroscopic stress.

use std::path::PathBuf;

use serde::Serialize;

use crate::assemble::{assemble, AssembleParams, Counts, System};
use crate::diagnostics;
use crate::error::InputError;
use crate::fabric::tables;
use crate::fabric::{Dim, Fabric, GrainStresses};
use crate::solve::reuse::FactorCache;
use crate::solve::{solve_cached, Solution, SolveError, SolveParams};
use crate::tensor::{Mat3, Stress};
use crate::units::InputUnits;

/// The input files of one increment, with their declared units.
#[derive(Debug, Clone)]
pub struct IncrementInputs {
    /// `grains.csv`.
    pub grains: PathBuf,
    /// `contacts.csv`.
    pub contacts: PathBuf,
    /// `stress.csv` (none: no grain is measured, which only makes sense with prescribed forces).
    pub stress: Option<PathBuf>,
    /// `boundaries.toml`.
    pub boundaries: Option<PathBuf>,
    /// Declared units of all of them.
    pub units: InputUnits,
    /// 2D or 3D; `None`: from the grains table's header (a `z` column means 3D).
    pub dim: Option<Dim>,
}

/// How the macroscopic stress volume Ω is obtained.
#[derive(Debug, Clone, Copy, Default)]
pub struct VolumeSpec {
    /// Given, m³.
    pub volume: Option<f64>,
    /// Out-of-plane thickness for 2D (m), to take Ω from the boundaries.
    pub thickness: Option<f64>,
}

/// The scale κ of the measurement noise in a fit (docs/diagnostics.md): the stress residuals
/// scatter as κ × the stated std. (These are the values; [`diagnostics::NoiseScale`] is the rule
/// that picks the reported one.)
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitNoise {
    /// κ of the reported χ², p-values and force std: 1 where every measured grain states a std,
    /// else the robust estimate ([`diagnostics::FitOutcome::noise_scale`]).
    pub reported: f64,
    /// The robust estimate κ̂ over the unflagged grains (≈ 1 when the stated stds are right;
    /// [`diagnostics::FitOutcome::noise_scale_estimate`]).
    pub estimate: f64,
}

/// Everything computed for one increment.
#[derive(Debug, Clone)]
pub struct IncrementResult {
    /// The fabric.
    pub fabric: Fabric,
    /// The measured stresses.
    pub stresses: GrainStresses,
    /// The assembled system's counts.
    pub counts: Counts,
    /// The solution.
    pub solution: Solution,
    /// Eq. 5 per grain with the solved forces.
    pub reconstructed: Vec<Stress>,
    /// Misfit per grain ([`diagnostics::grain_misfit`]).
    pub misfit: Vec<Option<f64>>,
    /// Ω (m³) and where it came from.
    pub volume: Option<(f64, &'static str)>,
    /// ⟨σ⟩ by Eq. 11, with the measured volume fraction.
    pub macro_measured: Option<(Mat3, f64)>,
    /// ⟨σ⟩ by Eq. 12 from the solved forces.
    pub macro_reconstructed: Option<Mat3>,
    /// ⟨σ⟩ from the boundary totals and areas, where known.
    pub macro_applied: Option<Mat3>,
    /// Grains flagged as mis-measured, where flagging ran.
    pub flagged: Option<Vec<bool>>,
    /// The fit of every grain, where it ran ([`diagnostics::fit_and_flag`]).
    pub fit: Option<Vec<diagnostics::GrainFit>>,
    /// The fit's noise scales, where it ran.
    pub noise_scale: Option<FitNoise>,
    /// What the increment's `status_message` says besides the physics warnings (e.g. why a fit
    /// that was asked for is missing).
    pub notes: Vec<String>,
}

/// An increment could not be processed.
#[derive(Debug, thiserror::Error)]
pub enum IncrementError {
    /// Bad input.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The solve failed.
    #[error(transparent)]
    Solve(#[from] SolveError),
}

/// Reads the tables of an increment.
pub fn read_inputs(inp: &IncrementInputs) -> Result<(Fabric, GrainStresses), InputError> {
    let dim = match inp.dim {
        Some(d) => d,
        None => detect_dim(&inp.grains),
    };
    let (bounds, bsrc) = match &inp.boundaries {
        Some(p) => (tables::read_boundaries(p, dim, &inp.units)?, p.clone()),
        None => (Vec::new(), PathBuf::from("<no boundaries file>")),
    };
    tables::read_increment(&inp.grains, &inp.contacts, inp.stress.as_deref(), bounds, &bsrc, dim, &inp.units)
}

/// 3D if the grains table's header has a `z` column, else 2D. Only the header is read: a table
/// whose header cannot be read is taken as 3D, and reading it for the grains then reports what is
/// wrong, against the columns of that dimension.
pub fn detect_dim(grains: &std::path::Path) -> Dim {
    match tables::header_columns(grains) {
        Some(h) if !h.iter().any(|c| c.eq_ignore_ascii_case("z")) => Dim::Two,
        _ => Dim::Three,
    }
}

/// Assembles, solves and diagnoses one increment.
pub fn process(fabric: Fabric, stresses: GrainStresses, params: &SolveParams, vol: &VolumeSpec) -> Result<IncrementResult, SolveError> {
    process_cached(fabric, stresses, params, vol, &FactorCache::disabled())
}

/// [`process`], the solve's factor taken from (and kept in) `factors` ([`crate::solve::reuse`]).
pub fn process_cached(fabric: Fabric, stresses: GrainStresses, params: &SolveParams, vol: &VolumeSpec, factors: &FactorCache) -> Result<IncrementResult, SolveError> {
    process_counted(fabric, stresses, params, vol, factors).map_err(|f| f.error)
}

/// What is known of an increment whose solve failed: the error, the assembled system's counts,
/// and what needs no solution (Ω and the measured and applied macroscopic stresses).
#[derive(Debug)]
pub struct FailedIncrement {
    /// Why the solve failed.
    pub error: SolveError,
    /// The assembled system's counts.
    pub counts: Counts,
    /// Ω (m³) and where it came from.
    pub volume: Option<(f64, &'static str)>,
    /// ⟨σ⟩ by Eq. 11, with the measured volume fraction.
    pub macro_measured: Option<(Mat3, f64)>,
    /// ⟨σ⟩ from the boundary totals and areas, where known.
    pub macro_applied: Option<Mat3>,
}

/// Ω of `fabric`: the given one, or the box bounded by its boundaries.
fn volume_of(fabric: &Fabric, vol: &VolumeSpec) -> Option<(f64, &'static str)> {
    match vol.volume {
        Some(v) => Some((v, "given")),
        None => diagnostics::assembly_volume(fabric, vol.thickness).ok().map(|v| (v, "box bounded by the boundaries")),
    }
}

/// [`process_cached`], with what is known without a solution where the solve fails (for
/// [`Summary::failed`]).
pub fn process_counted(fabric: Fabric, stresses: GrainStresses, params: &SolveParams, vol: &VolumeSpec, factors: &FactorCache) -> Result<IncrementResult, Box<FailedIncrement>> {
    let sys: System = assemble(&fabric, &stresses, &AssembleParams::default());
    match solve_cached(&sys, &fabric, params, factors) {
        Ok(solution) => Ok(process_solved(fabric, stresses, sys.counts, solution, vol)),
        Err(error) => {
            let volume = volume_of(&fabric, vol);
            Err(Box::new(FailedIncrement {
                error,
                counts: sys.counts,
                volume,
                macro_measured: volume.map(|(v, _)| diagnostics::macro_stress_measured(&fabric, &stresses, v)),
                macro_applied: diagnostics::applied_stress_from_boundaries(&fabric),
            }))
        }
    }
}

/// The diagnostics of an increment already solved (e.g. by [`diagnostics::fit_and_flag`]).
pub fn process_solved(fabric: Fabric, stresses: GrainStresses, counts: Counts, solution: Solution, vol: &VolumeSpec) -> IncrementResult {
    let reconstructed = diagnostics::grain_stress_reconstructed(&fabric, &solution.forces);
    let misfit = diagnostics::grain_misfit(&fabric, &stresses, &reconstructed);
    let volume = volume_of(&fabric, vol);
    let macro_measured = volume.map(|(v, _)| diagnostics::macro_stress_measured(&fabric, &stresses, v));
    let macro_reconstructed = volume.map(|(v, _)| diagnostics::macro_stress_reconstructed(&fabric, &solution.forces, v));
    let macro_applied = diagnostics::applied_stress_from_boundaries(&fabric);
    IncrementResult { counts, fabric, stresses, solution, reconstructed, misfit, volume, macro_measured, macro_reconstructed, macro_applied, flagged: None, fit: None, noise_scale: None, notes: Vec::new() }
}

/// The summary of an increment, as printed and as written to `--summary` JSON.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// `"ok"`, or why the solve failed: `"rank_deficient"` (some forces are not determined by
    /// the data) or `"solve_failed"`; the results file's status meanings.
    pub status: String,
    /// Why the solve failed (`None` when it did not).
    pub message: Option<String>,
    /// Estimator.
    pub method: String,
    /// `N_sd`.
    pub dimensions: usize,
    /// `N_p`.
    pub grains: usize,
    /// Grains with a measured stress.
    pub measured_grains: usize,
    /// Rattlers.
    pub rattlers: usize,
    /// `N_c`.
    pub contacts: usize,
    /// Grain–grain contacts.
    pub grain_contacts: usize,
    /// Boundary contacts.
    pub boundary_contacts: usize,
    /// Prescribed components.
    pub prescribed_components: usize,
    /// `N_u`.
    pub unknowns: usize,
    /// Equations.
    pub equations: usize,
    /// `N_c / N_p`.
    pub contacts_per_grain: f64,
    /// `N_sd + 1`.
    pub uniqueness_bound: f64,
    /// Numerical rank of K.
    pub rank: Option<usize>,
    /// Condition estimate of the scaled K.
    pub condition: Option<f64>,
    /// How the rank was checked: `"factorised"` (Cholesky of the normal matrix) or `"local"`
    /// (per grain, iterative backend: the condition is then a lower bound).
    pub rank_check: Option<String>,
    /// `‖W(Kx − b)‖ / ‖Wb‖` (`None` where the solve failed).
    pub relative_residual: Option<f64>,
    /// Largest force imbalance of a grain, N (`None` where the solve failed).
    pub max_force_imbalance: Option<f64>,
    /// Largest moment imbalance of a grain, N·m (`None` where the solve failed).
    pub max_moment_imbalance: Option<f64>,
    /// Ω, m³.
    pub volume: Option<f64>,
    /// Where Ω came from.
    pub volume_source: Option<String>,
    /// Eq. 11, Pa.
    pub macro_stress_measured: Option<[[f64; 3]; 3]>,
    /// Fraction of the grain volume measured.
    pub measured_volume_fraction: Option<f64>,
    /// Eq. 12, Pa.
    pub macro_stress_reconstructed: Option<[[f64; 3]; 3]>,
    /// From the boundary totals, Pa (NaN components unknown, written as null).
    pub macro_stress_applied: Option<[[Option<f64>; 3]; 3]>,
    /// Conic solver status.
    pub conic_status: Option<String>,
}

fn arr(m: &Mat3) -> [[f64; 3]; 3] {
    [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]]
}

impl IncrementResult {
    /// The summary.
    pub fn summary(&self) -> Summary {
        let imb = diagnostics::grain_imbalance(&self.fabric, &self.solution.forces);
        let maxf = imb.iter().map(|(f, _)| f.norm()).fold(0.0, f64::max);
        let maxm = imb.iter().map(|(_, m)| m.norm()).fold(0.0, f64::max);
        let rank = self.solution.rank.as_ref();
        Summary {
            rank: rank.map(|r| r.rank),
            condition: rank.map(|r| r.condition),
            rank_check: rank.map(|r| if r.local { "local".to_string() } else { "factorised".to_string() }),
            relative_residual: Some(self.solution.relative_residual),
            max_force_imbalance: Some(maxf),
            max_moment_imbalance: Some(maxm),
            macro_stress_reconstructed: self.macro_reconstructed.as_ref().map(arr),
            conic_status: self.solution.conic_status.clone(),
            ..Summary::of_counts("ok", None, &self.solution.method.to_string(), &self.counts).with_unsolved(self.volume, self.macro_measured, self.macro_applied.as_ref())
        }
    }
}

impl Summary {
    /// The structural counts of `counts` with `status`, `message` and `method`; nothing of a
    /// solution.
    fn of_counts(status: &str, message: Option<String>, method: &str, c: &Counts) -> Summary {
        Summary {
            status: status.to_string(),
            message,
            method: method.to_string(),
            dimensions: c.dim,
            grains: c.grains,
            measured_grains: c.measured,
            rattlers: c.rattlers,
            contacts: c.contacts,
            grain_contacts: c.grain_contacts,
            boundary_contacts: c.boundary_contacts,
            prescribed_components: c.prescribed,
            unknowns: c.unknowns,
            equations: c.equations,
            contacts_per_grain: c.contacts_per_grain(),
            uniqueness_bound: c.bound(),
            rank: None,
            condition: None,
            rank_check: None,
            relative_residual: None,
            max_force_imbalance: None,
            max_moment_imbalance: None,
            volume: None,
            volume_source: None,
            macro_stress_measured: None,
            measured_volume_fraction: None,
            macro_stress_reconstructed: None,
            macro_stress_applied: None,
            conic_status: None,
        }
    }

    /// With what needs no solution: Ω and its source, ⟨σ⟩ by Eq. 11 with the measured volume
    /// fraction, and the applied ⟨σ⟩ (unknown components null).
    fn with_unsolved(self, volume: Option<(f64, &str)>, measured: Option<(Mat3, f64)>, applied: Option<&Mat3>) -> Summary {
        Summary {
            volume: volume.map(|v| v.0),
            volume_source: volume.map(|v| v.1.to_string()),
            macro_stress_measured: measured.map(|(m, _)| arr(&m)),
            measured_volume_fraction: measured.map(|(_, f)| f),
            macro_stress_applied: applied.map(|m| arr(m).map(|r| r.map(|v| v.is_finite().then_some(v)))),
            ..self
        }
    }

    /// The summary of a solve that failed: the structural counts (and the rank where the error
    /// knows it), Ω and the measured and applied ⟨σ⟩; nothing of a solution.
    pub fn failed(method: &str, failed: &FailedIncrement) -> Summary {
        let error = &failed.error;
        let status = match error {
            SolveError::RankDeficient { .. } | SolveError::Underdetermined { .. } => "rank_deficient",
            _ => "solve_failed",
        };
        let mut s = Summary::of_counts(status, Some(error.to_string()), method, &failed.counts).with_unsolved(failed.volume, failed.macro_measured, failed.macro_applied.as_ref());
        if let SolveError::RankDeficient { rank, condition, local, .. } = error {
            s.rank = Some(*rank);
            s.condition = condition.is_finite().then_some(*condition);
            s.rank_check = Some(if *local { "local" } else { "factorised" }.to_string());
        }
        s
    }

    /// A few lines for the terminal.
    pub fn render(&self) -> String {
        let mut s = String::new();
        use std::fmt::Write;
        let _ = writeln!(s, "method            {}", self.method);
        let _ = writeln!(
            s,
            "grains            {} ({} measured, {} rattlers)   contacts {} ({} grain–grain, {} boundary)",
            self.grains, self.measured_grains, self.rattlers, self.contacts, self.grain_contacts, self.boundary_contacts
        );
        let _ = writeln!(
            s,
            "unknowns          {}   equations {}   N_c/N_p = {:.2} (uniqueness bound N_sd+1 = {})   prescribed components {}",
            self.unknowns, self.equations, self.contacts_per_grain, self.uniqueness_bound, self.prescribed_components
        );
        if let (Some(r), Some(c)) = (self.rank, self.condition) {
            if self.rank_check.as_deref() == Some("local") {
                let _ = writeln!(s, "rank              {r} of {} (full by the local check: no dependent contacts of any one grain), condition ≥ {c:.2e}", self.unknowns);
            } else {
                let full = if r < self.unknowns { "deficient" } else { "full" };
                let _ = writeln!(s, "rank              {r} of {} ({full}), condition ≈ {c:.2e}", self.unknowns);
            }
        }
        if self.status != "ok" {
            return s;
        }
        if let (Some(r), Some(f), Some(m)) = (self.relative_residual, self.max_force_imbalance, self.max_moment_imbalance) {
            let _ = writeln!(s, "relative residual {r:.3e}   max grain imbalance {f:.3e} N, {m:.3e} N·m");
        }
        if let Some(st) = &self.conic_status {
            let _ = writeln!(s, "conic solver      {st}");
        }
        let fmt_m = |m: &[[f64; 3]; 3], n: usize| -> String {
            (0..n).map(|i| (0..n).map(|j| format!("{:>11.4e}", m[i][j])).collect::<Vec<_>>().join(" ")).collect::<Vec<_>>().join(" | ")
        };
        let n = self.dimensions;
        match (self.volume, &self.volume_source) {
            (Some(v), Some(src)) => {
                let _ = writeln!(s, "volume Ω          {v:.4e} m³ ({src})");
            }
            _ => {
                let hint = if n == 2 { "--thickness with boundaries on every side, or --volume" } else { "--volume (or boundaries on every side)" };
                let _ = writeln!(s, "volume Ω          unknown: give {hint} for ⟨σ⟩");
            }
        }
        if let Some(m) = &self.macro_stress_measured {
            let _ = writeln!(s, "⟨σ⟩ measured      {} Pa (Eq. 11, {:.0}% of grain volume measured)", fmt_m(m, n), 100.0 * self.measured_volume_fraction.unwrap_or(0.0));
        }
        if let Some(m) = &self.macro_stress_reconstructed {
            let _ = writeln!(s, "⟨σ⟩ reconstructed {} Pa (Eq. 12)", fmt_m(m, n));
        }
        if let Some(m) = &self.macro_stress_applied {
            let mm = m.map(|r| r.map(|v| v.unwrap_or(f64::NAN)));
            let _ = writeln!(s, "⟨σ⟩ applied       {} Pa (boundary totals / areas)", fmt_m(&mm, n));
        }
        s
    }
}
