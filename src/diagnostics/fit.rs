//! Fit quality of every grain, flagging of mis-measured grains with an iterative re-solve,
//! leave-one-grain-out influence, and the covariance of the solved forces.
//!
//! # The linearised estimator
//! Both linear estimators are weighted least squares with a symmetric operator `T` (scaled units,
//! `W` the row weights of [`crate::solve::row_weights`], `S` the measured rows — stresses and
//! known boundary totals —, `E` the force and moment balance rows):
//! - [`Method::LeastSquares`]: `x = T Kᵀ W² b` with `T = (KᵀW²K)⁻¹` (sparse Cholesky, one step of
//!   iterative refinement);
//! - [`Method::Equilibrium`]: `x = T K_sᵀ W_s² b_s + …(b_e)` with `T` the top-left block of the
//!   inverse of the KKT matrix `[[K_sᵀW_s²K_s, K_eᵀ], [K_e, 0]]` (regularised `LDLᵀ`, refined on
//!   the exact operator, as in the solver).
//! - [`Method::Conic`]: linearised as [`Method::Equilibrium`] (exact where no cone constraint is
//!   active; the covariance ignores active cones).
//!
//! Noise enters only the measured rows: `b_s + e`, `Cov(W_s e) = κ² D` with `D` diagonal,
//! `D_i = (w_i s_i)²`, `s_i` the row's std ([`System::row_std`]) or, where unknown, the median
//! measured std (1 if none is known) — i.e. a row without std is trusted as its weight says —,
//! except over the stress rows of a grain whose components' errors are correlated (stresses from
//! strains, [`System::noise_shape`]): there `D_G = (w s)² · shape[G, G]` ([`NoiseCov`]).
//!
//! # Standardised misfit of a grain (its group of stress rows G)
//! With `ρ = W_s (b_s − K_s x)` the weighted residual and `P = W_s K_s T K_sᵀ W_s` (the S block of
//! the hat matrix), `ρ = (I − P) W_s e`, so exactly (whatever the estimator):
//!
//! `Cov(ρ_G) = κ² C_G`, `C_G = D_G − P_GG D_G − D_G P_GGᵀ + P_G: D P_G:ᵀ`,
//!
//! which for the equilibrium estimator with `D = I` reduces to `I − P_GG` (P is then a projector;
//! a test checks it). The statistic is `χ²_G = ρ_Gᵀ C_G⁺ ρ_G / κ²`, χ²-distributed with
//! `dof_G = rank C_G` degrees of freedom under Gaussian noise (rank < |G| where the grain's stress
//! rows are partly determined by themselves, a leverage of 1: those directions cannot be tested).
//! The reported misfit is `χ²_G / dof_G` (mean 1 for a well-measured grain). With stated stds
//! ([`NoiseScale::Known`]) it is reported at κ = 1, but grains are flagged at
//! `κ² = max(1, robust estimate)`: many bad grains distort the whole fit and raise every grain's
//! χ² (docs/diagnostics.md), and at κ = 1 nearly every grain would be flagged.
//!
//! For a grain whose stress rows were removed (flagged), the statistic is that of its
//! *prediction*: `ρ_G = W_G (b_G − K_G x)` with `x` from the others, `C_G = D_G + Q D Qᵀ`,
//! `Q = W_G K_G T K_sᵀ W_s` (independent of b_G), so a flagged grain that fits the rest is
//! reinstated at the next iteration (this undoes the swamping of a first pass).
//!
//! Cost: the rows `P_G:` need `T` applied to each of the grain's `|G|` rows (`|G|` sparse triangular
//! solve pairs with the one factorisation, plus a product with `W_s K_s`): `O(N_sd' N_p (nnz L +
//! nnz K))` per iteration, in parallel over grains. This is exact, and slow beyond ~10³ grains
//! (73 s for a 2,000-grain 3D packing). Beyond [`EXACT_LEVERAGE_UNKNOWNS`] unknowns the blocks are
//! by default estimated from simulated noise ([`Leverage::Sampled`]: a few hundred solves for all
//! grains at once; 2–4 s at 2,000 grains, `χ²` within 7–9 % rms of the exact one per grain, dof
//! exact). Restricting `T` to a patch of neighbouring grains (`(A_UU)⁻¹`) was tried and rejected:
//! the hat matrix is not local (leverages ≈ 0.85, so `I − P_GG` is small and sensitive), and even
//! two-contact patches underestimated `χ²` by 32 % on average (67 % for the grain alone).
//!
//! The simulated noise is drawn once, over the first solve's measured rows, and every re-solve
//! uses it restricted to its own rows (common random numbers, [`SampledNoise`]). Drawing anew per
//! solve gave each grain near the threshold a new sampling error of its `Ĉ_G` (≈ 8 % rms in χ²
//! at s = 256) at every solve: the flags crept up solve after solve (17 → 28 over 9 solves on a
//! 10,000-grain increment) and rarely settled. Flagged grains are tested from the same draws
//! (`e_G − W_G K_G x_k`): for one grain the test while present and the test of its prediction
//! once removed are then the same statistic, as they are exactly. Under a least-squares downdate
//! the re-solve's simulated residuals follow from the first solve's without a solve,
//! `ρ = ρ₀ + W_s K_s Z S⁻¹ ρ₀[R]`, and a removed grain's `(S⁻¹ ρ₀[R])_G`.
//!
//! # Re-solves without the flagged grains
//! Every solve after the first keeps the first's force scale and row weights
//! ([`AssembleParams::weight_std`]), so its `A` is the first one's `A₀` minus the removed stress
//! rows, `A = A₀ − U Uᵀ` (`U` their weighted rows as columns; `γ` is kept too). While they are at
//! most [`MAX_DOWNDATE_ROWS`], `A⁻¹ = A₀⁻¹ + Z S⁻¹ Zᵀ` (Woodbury, `Z = A₀⁻¹ U`, `S = I − UᵀZ`)
//! replaces the factorisation: one factor per increment, whatever the number of flagging rounds.
//! (The refinement steps of `T` run on the reduced operator itself.)
//!
//! # Leave-one-grain-out influence
//! Reinstating the stress rows G of a flagged grain changes the solution by (Woodbury, valid for
//! both `T`s) `Δx = T U (I + Uᵀ T U)⁻¹ ρ_G` with `U = K_Gᵀ W_G`; the influence is the change
//! `Δ⟨σ⟩ = macro_stress_reconstructed(Δf)` (Eq. 12, linear in the forces).
//!
//! # Force covariance
//! `Cov(x) = κ² T K_sᵀ W_s D W_s K_s T`; column `j` needs `T e_j`: `n` solves in all (in parallel),
//! then each contact's 3×3 block `Cov(f_c) = D_c Cov(x_c) D_cᵀ` with `D_c` its unknowns'
//! directions. [`force_std`] returns the square roots of its diagonal.

use faer::sparse::SparseColMat;
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use rayon::prelude::*;
use std::sync::Arc;

use super::stats::{chi2_quantile, chi2_sf};
use crate::assemble::{assemble, AssembleParams, RowKind, System};
use crate::fabric::{Dim, Fabric, GrainStresses};
use faer::sparse::SparseColMatRef;
use faer::{Mat, MatMut, Par};

use crate::solve::reuse::FactorCache;
use crate::solve::sparse::{matvec, matvec_t, norm, normal_upper, select_rows, Csr, Factor, FactorError};
use crate::solve::{self, row_weights, Method, Solution, SolveError, SolveParams, Weighting};
use crate::tensor::{Mat3, Stress, Vec3};

/// Where the noise scale κ (the factor on the stated stds) comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseScale {
    /// [`NoiseScale::Known`] if every measured grain has a `std`, else [`NoiseScale::Robust`].
    Auto,
    /// κ = 1: the stds are right. The χ² and p-values are reported at κ = 1; the flags are
    /// decided at κ² = max(1, robust estimate), so that a fit distorted by many bad grains does
    /// not flag every grain (module docs).
    Known,
    /// κ² = median over testable grains of `χ²_raw,G / median(χ²_dof)`: robust to a minority of
    /// outliers, and the only choice when no std is known.
    Robust,
}

/// The rule that flags a grain as mis-measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FlagRule {
    /// `χ²_G > F⁻¹_{χ²(dof_G)}(1 − alpha)`: a false-flag probability `alpha` per good grain.
    ChiSquare {
        /// Per-grain false-flag probability.
        alpha: f64,
    },
    /// Wilson–Hilferty normal score `z_G = ((χ²_G/k)^{1/3} − 1 + 2/(9k)) / √(2/(9k))` beyond
    /// `median(z) + k_mad · 1.4826 · MAD(z)`.
    MedianMad {
        /// Number of (normal-consistent) MADs.
        k_mad: f64,
    },
}

impl FlagRule {
    /// The rule as a string for the results file attribute `flag_rule`.
    pub fn describe(&self, noise: &str, iterated: bool) -> String {
        let it = if iterated { "; iterated: flagged grains lose their stress rows and are re-tested by their prediction until no change" } else { "; single pass" };
        match self {
            FlagRule::ChiSquare { alpha } => format!("chi2 > chi2inv(1 - {alpha:e}, dof) of the standardised stress misfit (noise: {noise}){it}"),
            FlagRule::MedianMad { k_mad } => format!("Wilson-Hilferty z of the stress misfit > median(z) + {k_mad} * 1.4826 * MAD(z) (noise: {noise}){it}"),
        }
    }
}

/// How each grain's residual covariance `C_G` (module docs) is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Leverage {
    /// [`Leverage::Exact`] up to [`EXACT_LEVERAGE_UNKNOWNS`] unknowns, else
    /// [`Leverage::Sampled`] with [`DEFAULT_SAMPLES`] samples.
    Auto,
    /// `C_G` from the rows `P_G:` of the hat matrix, `T` applied exactly to each of the grain's
    /// stress rows (one pair of triangular solves per row: `O(N_p · nnz L)`).
    Exact,
    /// `C_G` estimated from `samples` simulated pure-noise measurements: `e_k ~ N(0, D)` on the
    /// measured rows, solved with the same estimator (`T` applied to all samples at once), whose
    /// residuals `ρ_k = (I − P) e_k` have exactly the covariance `C = (I − P) D (I − P)ᵀ` of the
    /// module docs: `Ĉ_G = (1/s) Σ_k ρ_kG ρ_kGᵀ` for every grain from the same `s` solves
    /// (`O(s · nnz L)` in all, where the exact blocks cost `O(N_p · nnz L)`). `Ĉ_G` has the null space of `C_G`
    /// (every sample lies in the range of `C_G`), so `dof_G` is exact. `s Ĉ_G` is Wishart, and
    /// `ρ_Gᵀ Ĉ_G⁻¹ ρ_G` is Hotelling's T² (`E[Ĉ⁻¹] = C⁻¹ s/(s − p − 1)`): the reported χ² is
    /// `T² (s − p − 1)/s`, unbiased, whose χ²_p p-value is off by a relative `O(p/s)` in the tail
    /// (at s = 256, p = 6, a nominal α = 10⁻³ is an actual false-flag rate of 1.3·10⁻³ under the exact `F` law).
    /// Deterministic from `seed`. The draws are made once per call of [`fit_and_flag`], over
    /// the first system's measured rows; every re-solve of the flagging iteration uses them
    /// restricted to its rows, and tests the flagged grains' predictions from the same draws
    /// (their influence stays exact).
    Sampled {
        /// Number of simulated measurements `s` (> dof + 1; a few hundred).
        samples: usize,
        /// Seed of the simulation.
        seed: u64,
    },
}

/// [`Leverage::Auto`] is exact up to this many unknowns (≈ 600 grains in 3D).
pub const EXACT_LEVERAGE_UNKNOWNS: usize = 6_000;

/// Samples of [`Leverage::Auto`] beyond [`EXACT_LEVERAGE_UNKNOWNS`].
pub const DEFAULT_SAMPLES: usize = 256;

/// Options of [`fit_and_flag`].
#[derive(Debug, Clone, Copy)]
pub struct FlagOptions {
    /// Iterate: re-solve without the flagged grains' stress rows until no change. `false`: one
    /// solve; the rule is still evaluated (single-pass flags) but not acted upon.
    pub flag: bool,
    /// The rule.
    pub rule: FlagRule,
    /// Where κ comes from.
    pub noise: NoiseScale,
    /// Cap on the solves of the iteration (≥ 1).
    pub max_iterations: usize,
    /// Compute the force standard deviations of the final solution ([`FitOutcome::force_std`]).
    pub force_std: bool,
    /// Volume Ω for the influence on ⟨σ⟩ (m³); `None`: the box of the boundaries (3D only),
    /// and no influence if that fails.
    pub volume: Option<f64>,
    /// Assembly options of the first solve; later solves keep its force scale.
    pub assemble: AssembleParams,
    /// How the leverages are computed.
    pub leverage: Leverage,
}

impl Default for FlagOptions {
    fn default() -> Self {
        FlagOptions {
            flag: true,
            rule: FlagRule::ChiSquare { alpha: 1e-3 },
            noise: NoiseScale::Auto,
            max_iterations: 10,
            force_std: true,
            volume: None,
            assemble: AssembleParams::default(),
            leverage: Leverage::Auto,
        }
    }
}

/// The fit of one grain in the final solution.
#[derive(Debug, Clone, PartialEq)]
pub struct GrainFit {
    /// Whether its stress was measured.
    pub measured: bool,
    /// `σ_meas − σ_rec` (Pa), σ_rec by Eq. 5 from the final forces (for a flagged grain: the
    /// prediction error).
    pub residual: Option<Stress>,
    /// `‖residual‖_F / ‖σ_meas‖_F`.
    pub relative_to_stress: Option<f64>,
    /// RMS of the residual's independent components (6 in 3D, 3 in 2D) over the grain's std.
    pub relative_to_std: Option<f64>,
    /// `Σ_α s_pα f_α` (N).
    pub force_imbalance: Vec3,
    /// `Σ_α s_pα l_pα × f_α` (N·m).
    pub moment_imbalance: Vec3,
    /// The standardised statistic `χ²_G` (module docs), `None` if untestable.
    pub chi2: Option<f64>,
    /// Its degrees of freedom (0: untestable).
    pub dof: usize,
    /// `χ²_G / dof_G`, comparable across grains (≈ 1 when well measured).
    pub misfit: Option<f64>,
    /// `P(χ²_dof > χ²_G)`.
    pub p_value: Option<f64>,
    /// Flagged as mis-measured by the rule.
    pub flagged: bool,
    /// For a grain whose stress rows were removed: its stress predicted by the rest, Eq. 5 from
    /// the final forces (Pa).
    pub predicted: Option<Stress>,
    /// For such a grain: the change of ⟨σ⟩ (Eq. 12, Pa) if its measured stress were used again.
    pub influence: Option<Mat3>,
}

/// What [`fit_and_flag`] found.
#[derive(Debug, Clone)]
pub struct FitOutcome {
    /// The final solution (flagged grains without stress rows when iterating).
    pub solution: Solution,
    /// The system it solved.
    pub system: System,
    /// Per grain (aligned with `fabric.grains`).
    pub grains: Vec<GrainFit>,
    /// The rule, for the `flag_rule` attribute.
    pub flag_rule: String,
    /// Solves done.
    pub iterations: usize,
    /// Number of grains flagged after each solve.
    pub flagged_per_iteration: Vec<usize>,
    /// κ of the reported χ², p-values and force std: 1 with stated stds (the flags then use
    /// `max(1, noise_scale_estimate)`), else the robust estimate.
    pub noise_scale: f64,
    /// The robust estimate of κ from the final fit (≈ 1 when the stated stds are right).
    pub noise_scale_estimate: f64,
    /// Standard deviation of every force component (N, per contact), if asked.
    pub force_std: Option<Vec<Vec3>>,
    /// Why the iteration stopped before the flags settled (the cap reached, the flags alternating
    /// between two sets — the final solve then leaves out their union —, or a re-solve failed),
    /// if it did.
    pub stopped: Option<String>,
}

impl FitOutcome {
    /// Dense indices of the flagged grains.
    pub fn flagged(&self) -> Vec<usize> {
        (0..self.grains.len()).filter(|&g| self.grains[g].flagged).collect()
    }
    /// The misfit of every grain, NaN where there is none (for `grain_misfit`).
    pub fn misfit_values(&self) -> Vec<f64> {
        self.grains.iter().map(|g| g.misfit.unwrap_or(f64::NAN)).collect()
    }

    /// A sentence for the user where the stds were stated (κ = 1) but the grains that are left
    /// scatter clearly more than they say: `κ̂² > STATED_NOISE_WARNING_KAPPA2`. Their χ² and
    /// p-values are then too large, and the flags follow the robust scale instead.
    pub fn noise_warning(&self) -> Option<String> {
        (self.noise_scale == 1.0 && self.noise_scale_estimate.powi(2) > STATED_NOISE_WARNING_KAPPA2).then(|| {
            format!(
                "the grains' stress residuals are {:.2}× the stated std (robust estimate over the unflagged grains): the stated stds look too small; the flags use the larger scale, the chi2 and p-values the stated one",
                self.noise_scale_estimate
            )
        })
    }
}

/// [`FitOutcome::noise_warning`] beyond this robust κ̂² (κ̂ ≈ 1.41). With right stds κ̂ was
/// 0.94–1.19 at the end of the 600- and 2,000-grain runs with 5 % corrupted of
/// docs/diagnostics.md (bad grains left unflagged raise it).
pub const STATED_NOISE_WARNING_KAPPA2: f64 = 2.0;

/// The operator `T` of the module docs and what is needed to apply `P`.
struct Linear {
    n: usize,
    /// Row weights of the system.
    w: Vec<f64>,
    /// Position of each row among the measured rows (`usize::MAX` for balance rows).
    s_pos: Vec<usize>,
    /// `W_s K_s`.
    ws_ks: SparseColMat<usize, f64>,
    /// `D` on the measured rows.
    noise: NoiseCov,
    /// Median measured row std (scaled), if any.
    med_std: Option<f64>,
    /// Rows of `K`.
    csr: Csr,
    /// `A⁻¹` (below).
    inverse: Inverse,
    op: Op,
}

/// How `A⁻¹` is applied.
enum Inverse {
    /// With the factor of `A`.
    Factor(Arc<Factor>),
    /// With the factor of an `A₀ = A + U Uᵀ` ([`Linear::downdated`]): `A₀⁻¹ X + Z S⁻¹ (Uᵀ A₀⁻¹ X)`.
    Downdated {
        base: Arc<Factor>,
        /// The columns of `U` (sparse).
        u: Vec<Vec<(usize, f64)>>,
        /// `Z = A₀⁻¹ U`.
        z: Mat<f64>,
        /// `S⁻¹`.
        s_inv: Mat<f64>,
        /// Per removed row of the full system, its column of `U` and its weight.
        u_rows: std::collections::HashMap<usize, (usize, f64)>,
    },
}

impl Inverse {
    fn solve(&self, mut x: MatMut<'_, f64>) {
        match self {
            Inverse::Factor(chol) => chol.solve_columns_in_place(x),
            Inverse::Downdated { base, u, z, s_inv, .. } => {
                base.solve_columns_in_place(x.as_mut());
                let k = x.ncols();
                let c = Mat::<f64>::from_fn(u.len(), k, |a, j| u[a].iter().map(|&(i, v)| v * x[(i, j)]).sum());
                let d = s_inv * &c;
                faer::linalg::matmul::matmul(x, faer::Accum::Add, z.as_ref(), d.as_ref(), 1.0, Par::Seq);
            }
        }
    }
}

/// What [`Linear::downdated`] reuses of the first solve: its factor of `A₀`, and `γ` (0 for
/// least squares).
struct Base {
    chol: Arc<Factor>,
    gamma: f64,
}

/// The flagged grains' stress rows are removed by a downdate of the first factor
/// ([`Linear::downdated`]) while they are at most this many (≈ 64 grains in 3D; `Z` is then
/// `n × 384`, the cost of 384 triangular solve pairs against a new factorisation); beyond, the
/// system is factorised anew.
const MAX_DOWNDATE_ROWS: usize = 384;

/// Whether a downdate's `Z` (`n × r` values) fits in a quarter of the memory budget `budget`
/// (bytes; `None`: no budget known), the share a kept factor may take ([`crate::solve::reuse`]).
/// Beyond, the system is factorised anew, under the budget's own check.
fn downdate_fits(n: usize, r: usize, budget: Option<u64>) -> bool {
    budget.is_none_or(|b| (n as u64).saturating_mul(r as u64).saturating_mul(8) <= b / 4)
}

/// An eigenvalue of `S` at or below this (a removed row of leverage ≥ 1 − 1e-10) means the
/// downdated system has lost the rank.
const DOWNDATE_RANK_TOL: f64 = 1e-10;

/// How `T` is applied with the factor of `A`.
enum Op {
    /// Least squares: `A = KᵀW²K = T⁻¹`; one refinement step on `W K`.
    Normal { kw: SparseColMat<usize, f64> },
    /// Equilibrium: `A = K_sᵀW_s²K_s + γ K_eᵀK_e`, and `T v` by the augmented Lagrangian
    /// iteration `A x_{k+1} = v − K_eᵀ λ_k`, `λ_{k+1} = λ_k + γ K_e x_{k+1}`, whose fixed point is
    /// the KKT solution (`K_e x = 0`, `K_sᵀW_s²K_s x + K_eᵀ λ = v`); the error falls by ~1/γ per
    /// step. A positive definite factor with multi-column solves, where the solver's
    /// regularised KKT `LDLᵀ` needs many refinement steps per column.
    Penalty { ke: SparseColMat<usize, f64>, gamma: f64 },
}

/// The fit's factorisations: `LLᵀ` (AMD) through the run's [`FactorCache`], shared with the
/// solve's own factor of the same matrix (so sequential, as the solve's: a parallel one was 1.2×
/// faster on 2 cores, but a kept factor must not depend on who made it). Refused before the
/// numeric factorisation if factor and workspace would exceed
/// [`crate::solve::sparse::memory_budget`].
fn factorise(h: SparseColMatRef<'_, usize, f64>, cache: &FactorCache, sys: &System, what: &'static str) -> Result<Arc<Factor>, SolveError> {
    cache.llt_ordered(h, Some(&sys.fill_permutation())).map_err(|e| match e {
        FactorError::NotPositive { .. } => rank_error(sys, what),
        FactorError::TooLarge { need, budget, source } => SolveError::FactorTooLarge {
            what: "fit (misfit statistics, outlier flagging, force std)",
            unknowns: sys.unknowns.len(),
            need_bytes: need,
            budget_bytes: budget,
            source_of_budget: source,
            hint: "the solve itself needs no factor: run without --flag-outliers and --force-std (or [diagnostics] flag_outliers = false), on fewer grains, or on a machine with more memory",
        },
    })
}

fn rank_error(sys: &System, what: &str) -> SolveError {
    let n = sys.unknowns.len();
    SolveError::RankDeficient { rank: n.saturating_sub(1), local: false, unknowns: n, condition: f64::INFINITY, undetermined: vec![], described: vec![format!("(found by the {what} factorisation; run the rank analysis for the contacts)")] }
}

/// The weight `row_weights` gives a row with this std in a system whose median std is `med`.
fn weight_for(std: Option<f64>, med: Option<f64>, weighting: Weighting) -> f64 {
    match (weighting, med, std) {
        (Weighting::Measurement, Some(m), Some(s)) => m / s,
        _ => 1.0,
    }
}

/// Columns of a dense matrix as slices.
fn col(m: &Mat<f64>, j: usize) -> &[f64] {
    m.col_as_slice(j)
}

impl Linear {
    /// `T` of `sys` with its own factorisation.
    fn new(sys: &System, params: &SolveParams) -> Result<Linear, SolveError> {
        Self::new_cached(sys, params, &FactorCache::disabled())
    }

    /// [`Linear::new`], the factor taken from `cache` where a solve of the same matrix made it.
    fn new_cached(sys: &System, params: &SolveParams, cache: &FactorCache) -> Result<Linear, SolveError> {
        Self::build(sys, params, None, cache)
    }

    /// `T` of `sys`, which is `base`'s system without the stress rows `removed` (weighted rows of
    /// `K`, `w_i k_i`, with the weights both systems give them), by a low-rank downdate of
    /// `base`'s factor instead of a new factorisation: `A = A₀ − U Uᵀ` with `U` the removed rows
    /// as columns, so (Woodbury) `A⁻¹ = A₀⁻¹ + Z S⁻¹ Zᵀ`, `Z = A₀⁻¹ U`, `S = I − Uᵀ Z`
    /// (`S`'s eigenvalues are one minus the leverages of the removed rows in `base`'s fit: one
    /// that reaches 1 means `sys` lost the rank). Exact only if every row `sys` keeps has the
    /// weight it had in `base` (the same [`System::weight_std`]) and the same penalty `γ`.
    #[cfg(test)]
    fn downdated(sys: &System, params: &SolveParams, base: &Base, rem: &Removed) -> Result<Linear, SolveError> {
        Self::downdated_from(sys, params, base, rem, None)
    }

    /// [`Linear::downdated`], taking the columns of `Z` that `previous` (a downdate of the same
    /// base) already has for the same rows with the same weights: a column depends only on its
    /// row, and the removed sets of successive re-solves differ by a few grains.
    fn downdated_from(sys: &System, params: &SolveParams, base: &Base, rem: &Removed, previous: Option<&Linear>) -> Result<Linear, SolveError> {
        let removed = &rem.cols;
        let n = sys.unknowns.len();
        let r = removed.len();
        if r == 0 {
            // Only grains without rows (rattlers) were removed: `A = A₀`.
            return Self::build(sys, params, Some((Inverse::Factor(base.chol.clone()), base.gamma)), &FactorCache::disabled());
        }
        let known: Vec<Option<usize>> = match previous.map(|p| &p.inverse) {
            Some(Inverse::Downdated { base: b, u_rows, .. }) if Arc::ptr_eq(b, &base.chol) => rem.rows.iter().map(|&(i, w)| u_rows.get(&i).filter(|&&(_, pw)| pw == w).map(|&(c, _)| c)).collect(),
            _ => vec![None; r],
        };
        // Z = A₀⁻¹ U: the new columns solved in blocks, the others copied.
        let new: Vec<usize> = (0..r).filter(|&c| known[c].is_none()).collect();
        let mut fresh = Mat::<f64>::zeros(n, new.len());
        fresh.par_col_chunks_mut(BLOCK).enumerate().for_each(|(blk, mut zc)| {
            for c in 0..zc.ncols() {
                for &(j, v) in &removed[new[blk * BLOCK + c]] {
                    zc[(j, c)] = v;
                }
            }
            base.chol.solve_columns_in_place(zc);
        });
        let mut z = Mat::<f64>::zeros(n, r);
        let mut next = 0;
        for (c, known_c) in known.iter().enumerate() {
            let src = match (known_c, previous.map(|p| &p.inverse)) {
                (Some(pc), Some(Inverse::Downdated { z: pz, .. })) => pz.col_as_slice(*pc),
                _ => {
                    next += 1;
                    fresh.col_as_slice(next - 1)
                }
            };
            z.col_as_slice_mut(c).copy_from_slice(src);
        }
        let mut s = DMatrix::<f64>::identity(r, r);
        for a in 0..r {
            for b in 0..r {
                s[(a, b)] -= removed[a].iter().map(|&(j, v)| v * z[(j, b)]).sum::<f64>();
            }
        }
        let s = (&s + s.transpose()) * 0.5;
        let eig = SymmetricEigen::new(s);
        if eig.eigenvalues.iter().any(|&l| l <= DOWNDATE_RANK_TOL) {
            return Err(rank_error(sys, "downdated normal-matrix"));
        }
        let inv_l = DMatrix::from_diagonal(&eig.eigenvalues.map(|l| 1.0 / l));
        let s_inv = &eig.eigenvectors * inv_l * eig.eigenvectors.transpose();
        let s_inv = Mat::<f64>::from_fn(r, r, |a, b| s_inv[(a, b)]);
        let u_rows = rem.rows.iter().enumerate().map(|(c, &(i, w))| (i, (c, w))).collect();
        let inverse = Inverse::Downdated { base: base.chol.clone(), u: removed.to_vec(), z, s_inv, u_rows };
        Self::build(sys, params, Some((inverse, base.gamma)), &FactorCache::disabled())
    }

    /// What a later system with fewer stress rows reuses of this one ([`Linear::downdated`]).
    fn base(&self) -> Option<Base> {
        let Inverse::Factor(chol) = &self.inverse else { return None };
        let gamma = match &self.op {
            Op::Normal { .. } => 0.0,
            Op::Penalty { gamma, .. } => *gamma,
        };
        Some(Base { chol: chol.clone(), gamma })
    }

    /// The weighted rows, and the factor (or the given inverse with the given `γ`).
    fn build(sys: &System, params: &SolveParams, given: Option<(Inverse, f64)>, cache: &FactorCache) -> Result<Linear, SolveError> {
        let n = sys.unknowns.len();
        let w = row_weights(sys, params.weighting);
        let (eq_rows, st_rows) = sys.split_rows();
        let mut s_pos = vec![usize::MAX; sys.rows.len()];
        for (k, &r) in st_rows.iter().enumerate() {
            s_pos[r] = k;
        }
        let ws_ks = select_rows(sys.k.as_ref(), &st_rows, Some(&w));
        let med_std = sys.weight_std;
        let c = med_std.unwrap_or(1.0);
        let noise = NoiseCov::new(sys, &st_rows, &w, c);
        let csr = Csr::from_csc(sys.k.as_ref());
        let all: Vec<usize> = (0..sys.rows.len()).collect();
        let (inverse, op) = match params.method {
            Method::LeastSquares => {
                let kw = select_rows(sys.k.as_ref(), &all, Some(&w));
                let inverse = match given {
                    Some((inv, _)) => inv,
                    None => Inverse::Factor(factorise(normal_upper(kw.as_ref(), None, 0.0).as_ref(), cache, sys, "normal-matrix")?),
                };
                (inverse, Op::Normal { kw })
            }
            Method::Equilibrium | Method::Conic { .. } => {
                let ke = select_rows(sys.k.as_ref(), &eq_rows, None);
                match given {
                    Some((inv, gamma)) => (inv, Op::Penalty { ke, gamma }),
                    None => {
                        let hs = normal_upper(ws_ks.as_ref(), None, 0.0);
                        let scale = (0..n).map(|j| diag_of(&hs, j)).fold(0.0f64, f64::max).max(f64::MIN_POSITIVE);
                        let gamma = 1e8 * scale;
                        let wp: Vec<f64> = (0..sys.rows.len()).map(|i| if s_pos[i] == usize::MAX { gamma.sqrt() } else { w[i] }).collect();
                        let kp = select_rows(sys.k.as_ref(), &all, Some(&wp));
                        let chol = factorise(normal_upper(kp.as_ref(), None, 0.0).as_ref(), cache, sys, "penalty-matrix")?;
                        (Inverse::Factor(chol), Op::Penalty { ke, gamma })
                    }
                }
            }
        };
        Ok(Linear { n, w, s_pos, ws_ks, noise, med_std, csr, inverse, op })
    }

    /// `A⁻¹ X` for the columns of `x`, in place.
    fn solve_a(&self, x: MatMut<'_, f64>) {
        self.inverse.solve(x);
    }

    /// `T U_G` for removed rows `(row of the full system, weight)` of a least-squares downdate,
    /// without a solve: `A⁻¹U = A₀⁻¹U + Z S⁻¹ ZᵀU = Z (I + S⁻¹(I − S)) = Z S⁻¹`, a column of `Z S⁻¹`
    /// per row (scaled by the ratio of the weights). `None` where that does not apply (another
    /// estimator, no downdate, a row that is not in `U`).
    fn removed_columns(&self, rows: &[(usize, f64)]) -> Option<Mat<f64>> {
        let (Op::Normal { .. }, Inverse::Downdated { z, s_inv, u_rows, .. }) = (&self.op, &self.inverse) else { return None };
        let cols: Vec<(usize, f64)> = rows.iter().map(|&(i, w)| u_rows.get(&i).map(|&(c, wu)| (c, w / wu))).collect::<Option<_>>()?;
        let sel = Mat::<f64>::from_fn(s_inv.nrows(), cols.len(), |a, b| s_inv[(a, cols[b].0)] * cols[b].1);
        let mut v = Mat::<f64>::zeros(self.n, cols.len());
        faer::linalg::matmul::matmul(v.as_mut(), faer::Accum::Replace, z.as_ref(), sel.as_ref(), 1.0, Par::Seq);
        Some(v)
    }

    /// `T V` for the columns of `v` (n × k), in place, to working accuracy.
    fn t(&self, v: &mut Mat<f64>) {
        let k = v.ncols();
        match &self.op {
            Op::Normal { kw } => {
                let rhs = v.clone();
                self.solve_a(v.as_mut());
                // One refinement step on H = (WK)ᵀ(WK) itself.
                let mut r = Mat::<f64>::zeros(self.n, k);
                for j in 0..k {
                    let hx = matvec_t(kw.as_ref(), &matvec(kw.as_ref(), col(v, j)));
                    for i in 0..self.n {
                        r[(i, j)] = rhs[(i, j)] - hx[i];
                    }
                }
                self.solve_a(r.as_mut());
                *v += &r;
            }
            Op::Penalty { ke, gamma } => {
                let me = ke.nrows();
                let zero = Mat::<f64>::zeros(me, k);
                let (mut x, mut lam) = self.al(ke, *gamma, v, &zero);
                // One round of refinement on the exact KKT residual: the penalty matrix is stiff
                // (condition ~γ), so a single augmented-Lagrangian pass is accurate to ~1e-4 only
                // in the soft directions.
                let ks = &self.ws_ks;
                let mut r = v.clone();
                let mut q = Mat::<f64>::zeros(me, k);
                for j in 0..k {
                    let hx = matvec_t(ks.as_ref(), &matvec(ks.as_ref(), col(&x, j)));
                    let el = matvec_t(ke.as_ref(), col(&lam, j));
                    let ex = matvec(ke.as_ref(), col(&x, j));
                    for i in 0..self.n {
                        r[(i, j)] -= hx[i] + el[i];
                    }
                    for i in 0..me {
                        q[(i, j)] = -ex[i];
                    }
                }
                let (dx, dl) = self.al(ke, *gamma, &r, &q);
                x += &dx;
                lam += &dl;
                *v = x;
            }
        }
    }

    /// `T V` without refinement (simulated noise for [`Leverage::Sampled`] needs no more): to
    /// ~1e-13 relative for least squares; for the equilibrium estimator, whose penalty matrix is
    /// stiff, the augmented Lagrangian stopped at 1e-9 leaves ~1e-5 (measured on 200 grains), far
    /// below the `1/√s` sampling error of the covariances it feeds.
    fn t_rough(&self, v: &mut Mat<f64>) {
        match &self.op {
            Op::Normal { .. } => self.solve_a(v.as_mut()),
            Op::Penalty { ke, gamma } => {
                let zero = Mat::<f64>::zeros(ke.nrows(), v.ncols());
                *v = self.al_to(ke, *gamma, v, &zero, 1e-9).0;
            }
        }
    }

    /// The augmented-Lagrangian iteration for `[[H_s, K_eᵀ], [K_e, 0]] [x; λ] = [f; g]`:
    /// `A x_{k+1} = f − K_eᵀ(λ_k − γ g)`, `λ_{k+1} = λ_k + γ (K_e x_{k+1} − g)`.
    fn al(&self, ke: &SparseColMat<usize, f64>, gamma: f64, f: &Mat<f64>, g: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
        self.al_to(ke, gamma, f, g, 1e-13)
    }

    /// [`Linear::al`] until the constraint residual is below `tol` relative (at most 30 steps).
    fn al_to(&self, ke: &SparseColMat<usize, f64>, gamma: f64, f: &Mat<f64>, g: &Mat<f64>, tol: f64) -> (Mat<f64>, Mat<f64>) {
        let (n, k, me) = (self.n, f.ncols(), ke.nrows());
        let mut lam = Mat::<f64>::zeros(me, k);
        let mut x = Mat::<f64>::zeros(n, k);
        for it in 0..30 {
            let mut b = f.clone();
            for j in 0..k {
                let shifted: Vec<f64> = (0..me).map(|i| lam[(i, j)] - gamma * g[(i, j)]).collect();
                let kl = matvec_t(ke.as_ref(), &shifted);
                for i in 0..n {
                    b[(i, j)] -= kl[i];
                }
            }
            self.solve_a(b.as_mut());
            x = b;
            let mut worst = 0.0f64;
            for j in 0..k {
                let c = matvec(ke.as_ref(), col(&x, j));
                let xn = norm(col(&x, j)).max(f64::MIN_POSITIVE);
                let mut cn = 0.0;
                for i in 0..me {
                    let ci = c[i] - g[(i, j)];
                    lam[(i, j)] += gamma * ci;
                    cn += ci * ci;
                }
                worst = worst.max(cn.sqrt() / xn);
            }
            if worst <= tol || it == 29 {
                break;
            }
        }
        (x, lam)
    }

    /// Row `i` of `K` as (column, value).
    fn row(&self, i: usize) -> Vec<(usize, f64)> {
        scaled_row(&self.csr, i, 1.0)
    }
}

/// Row `i` of `csr` times `scale`, as (column, value).
fn scaled_row(csr: &Csr, i: usize, scale: f64) -> Vec<(usize, f64)> {
    (csr.row_ptr[i]..csr.row_ptr[i + 1]).map(|q| (csr.col[q], scale * csr.val[q])).collect()
}

/// The removed stress rows `U` of a downdate: each weighted row, with its row in the full system
/// and its weight.
struct Removed {
    cols: Vec<Vec<(usize, f64)>>,
    rows: Vec<(usize, f64)>,
}

/// The weighted stress rows `w_i k_i` of `grains` (`rows[g]`: grain g's rows of `csr`), the
/// columns of `U` for [`Linear::downdated`].
fn removed_rows(csr: &Csr, rows: &[Vec<usize>], w: &[f64], grains: impl Iterator<Item = usize>) -> Removed {
    let ids: Vec<usize> = grains.flat_map(|g| rows[g].iter().copied()).collect();
    Removed { cols: ids.iter().map(|&i| scaled_row(csr, i, w[i])).collect(), rows: ids.iter().map(|&i| (i, w[i])).collect() }
}

fn diag_of(h: &SparseColMat<usize, f64>, j: usize) -> f64 {
    let (cp, ri, v) = (h.symbolic().col_ptr(), h.symbolic().row_idx(), h.val());
    (cp[j]..cp[j + 1]).find(|&p| ri[p] == j).map_or(0.0, |p| v[p])
}

/// One stress row of a grain: its entries in K, weight, right-hand side, `D` entry, and position
/// among the measured rows of the solved system (`None` if it was removed).
struct RowData {
    k: Vec<(usize, f64)>,
    w: f64,
    b: f64,
    /// `(w s)²`: the row's variance were the grain's components independent.
    d: f64,
    /// The row's Voigt component (stress rows; 0 for others).
    comp: usize,
    /// Its row: in the solved system (present grains) or in the full one (removed grains).
    row: usize,
    pos: Option<usize>,
}

/// `D = Cov(W_s e)` on the measured rows (module docs): diagonal, but for the stress rows of a
/// grain whose components' errors are correlated ([`System::noise_shape`]), a block
/// `D_G = (w s)² · shape[G, G]` over its rows.
#[derive(Clone)]
struct NoiseCov {
    /// Variance of each measured row (the diagonal of `D`).
    d: Vec<f64>,
    /// `√d` outside the blocks, 1 inside them (their rows take the block's product).
    scale: Vec<f64>,
    /// The correlated blocks: first measured row, `D_G` and its Cholesky factor `L_G`.
    blocks: Vec<(usize, DMatrix<f64>, DMatrix<f64>)>,
}

/// `(w s)²`: the variance of a row of weight `w` and std `s` (`c` where it has none), were a
/// grain's components independent.
fn row_variance(w: f64, std: Option<f64>, c: f64) -> f64 {
    (w * std.unwrap_or(c)).powi(2)
}

/// The variance block of a grain's rows (`d`: their `(w s)²`, `comp`: their Voigt components):
/// `√(d_a d_b) · shape[c_a, c_b]`, or `diag(d)` without a shape.
fn grain_d(d: &[f64], comp: &[usize], shape: Option<&crate::fabric::NoiseShape>) -> DMatrix<f64> {
    let g = d.len();
    match shape {
        Some(sh) => DMatrix::from_fn(g, g, |a, b| (d[a] * d[b]).sqrt() * sh[(comp[a], comp[b])]),
        None => DMatrix::from_diagonal(&DVector::from_column_slice(d)),
    }
}

impl NoiseCov {
    /// From the system's measured rows `st_rows` (in order), weights `w` and the std `c` of the
    /// rows without one.
    fn new(sys: &System, st_rows: &[usize], w: &[f64], c: f64) -> NoiseCov {
        let mut d: Vec<f64> = st_rows.iter().map(|&r| row_variance(w[r], sys.row_std[r], c)).collect();
        let mut scale: Vec<f64> = d.iter().map(|d| d.sqrt()).collect();
        let mut blocks = Vec::new();
        // Per measured row, (its grain, its component, the grain's shape) where it has one.
        let shaped: Vec<Option<(usize, usize, &crate::fabric::NoiseShape)>> = st_rows
            .iter()
            .map(|&r| match sys.rows[r].kind {
                RowKind::Stress(v) => sys.noise_shape.get(sys.rows[r].owner).and_then(Option::as_deref).map(|sh| (sys.rows[r].owner, v as usize, sh)),
                _ => None,
            })
            .collect();
        let mut k = 0;
        while k < st_rows.len() {
            let Some((owner, _, sh)) = shaped[k] else {
                k += 1;
                continue;
            };
            // The grain's stress rows are consecutive among the measured rows.
            let start = k;
            while k < st_rows.len() && shaped[k].is_some_and(|(o, _, _)| o == owner) {
                k += 1;
            }
            let comp: Vec<usize> = shaped[start..k].iter().flatten().map(|s| s.1).collect();
            let dg = grain_d(&d[start..k], &comp, Some(sh));
            // Not positive definite (it cannot be, from a positive definite stiffness): the
            // diagonal model stays for this grain.
            if let Some(ch) = dg.clone().cholesky() {
                for a in 0..k - start {
                    d[start + a] = dg[(a, a)];
                    scale[start + a] = 1.0;
                }
                blocks.push((start, dg, ch.l()));
            }
        }
        NoiseCov { d, scale, blocks }
    }

    /// `D v`.
    fn apply(&self, v: &[f64]) -> Vec<f64> {
        let mut out: Vec<f64> = v.iter().zip(&self.d).map(|(v, d)| v * d).collect();
        for (start, dg, _) in &self.blocks {
            let g = dg.nrows();
            for a in 0..g {
                out[start + a] = (0..g).map(|b| dg[(a, b)] * v[start + b]).sum();
            }
        }
        out
    }

    /// `v ← L v` (`D = L Lᵀ`): simulated noise from independent standard normals.
    fn apply_l(&self, v: &mut [f64]) {
        self.apply_factor(v, false)
    }

    /// `v ← Lᵀ v`: `uᵀ D v = (Lᵀu)·(Lᵀv)`.
    fn apply_lt(&self, v: &mut [f64]) {
        self.apply_factor(v, true)
    }

    fn apply_factor(&self, v: &mut [f64], transposed: bool) {
        let mut blk = [0.0f64; 6];
        for (start, _, l) in &self.blocks {
            let g = l.nrows();
            let raw = &v[*start..start + g];
            for (a, out) in blk.iter_mut().enumerate().take(g) {
                *out = if transposed { (a..g).map(|b| l[(b, a)] * raw[b]).sum() } else { (0..=a).map(|b| l[(a, b)] * raw[b]).sum() };
            }
            v[*start..start + g].copy_from_slice(&blk[..g]);
        }
        // The blocks' rows have scale 1.
        for (x, s) in v.iter_mut().zip(&self.scale) {
            *x *= s;
        }
    }
}

/// The statistic of one grain.
#[derive(Debug, Clone)]
struct GrainStat {
    chi2_raw: f64,
    dof: usize,
    /// The change of ⟨σ⟩ on reinstating (removed grains only; Pa).
    influence: Option<Mat3>,
}

fn dot_sparse(k: &[(usize, f64)], x: &[f64]) -> f64 {
    k.iter().map(|&(j, v)| v * x[j]).sum()
}

/// The grain statistic of the module docs for the rows `rows` (all present, or all removed),
/// from `V = T U` for the grain's rows `U = [w_a k_a]` (`v[a]`) and `P = W_s K_s V` (`p[a]`,
/// over the measured rows, whose `D` is `d`); `own[a]` is the position of the grain's own row
/// `a` among them (present grains). For a removed grain, `influence` turns the change of the
/// solution on reinstating it into the change of ⟨σ⟩.
#[allow(clippy::too_many_arguments)]
fn grain_stat(rows: &[RowData], v: &[&[f64]], p: &[Vec<f64>], noise: &NoiseCov, shape: Option<&crate::fabric::NoiseShape>, own: Option<&[usize]>, x: &[f64], influence: Option<&Influence<'_>>) -> GrainStat {
    let g = rows.len();
    let rho = DVector::from_iterator(g, rows.iter().map(|r| r.w * (r.b - dot_sparse(&r.k, x))));
    let dg = grain_d(&rows.iter().map(|r| r.d).collect::<Vec<_>>(), &rows.iter().map(|r| r.comp).collect::<Vec<_>>(), shape);
    let dp: Vec<Vec<f64>> = p.iter().map(|pb| noise.apply(pb)).collect();
    let mut c = DMatrix::<f64>::zeros(g, g);
    for a in 0..g {
        for b in 0..g {
            // P_G: D P_G:ᵀ + D_G (− P_GG D_G − D_G P_GGᵀ for a present grain).
            let mut val = p[a].iter().zip(&dp[b]).map(|(x, y)| x * y).sum::<f64>() + dg[(a, b)];
            if let Some(own) = own {
                for k in 0..g {
                    val -= p[a][own[k]] * dg[(k, b)] + dg[(a, k)] * p[b][own[k]];
                }
            }
            c[(a, b)] = val;
        }
    }
    let c = (&c + c.transpose()) * 0.5;
    let dmax = (0..g).map(|a| dg[(a, a)]).fold(0.0f64, f64::max);
    let (chi2, dof) = chi2_of(c, &rho, dmax);
    let influence = influence.filter(|_| own.is_none()).and_then(|inf| {
        // S = I + Uᵀ T U with U = K_Gᵀ W_G; Δx = T U S⁻¹ ρ_G.
        let mut s = DMatrix::<f64>::identity(g, g);
        for a in 0..g {
            for b in 0..g {
                s[(a, b)] += rows[a].w * dot_sparse(&rows[a].k, v[b]);
            }
        }
        let s = (&s + s.transpose()) * 0.5;
        let coef = s.cholesky().map(|ch| ch.solve(&rho)).unwrap_or_else(|| DVector::zeros(g));
        let mut dx = vec![0.0; x.len()];
        for a in 0..g {
            for (d, va) in dx.iter_mut().zip(v[a]) {
                *d += coef[a] * va;
            }
        }
        inf(&dx)
    });
    GrainStat { chi2_raw: chi2, dof, influence }
}

/// The change of ⟨σ⟩ (Pa) for a change of the scaled solution, if the volume is known.
type Influence<'a> = dyn Fn(&[f64]) -> Option<Mat3> + Sync + 'a;

/// The Voigt component of row `i` of `sys` (0 for a row that is not a stress row).
fn comp_of(sys: &System, i: usize) -> usize {
    match sys.rows[i].kind {
        RowKind::Stress(v) => v as usize,
        _ => 0,
    }
}

/// The stress rows of each grain in `sys`.
fn stress_rows(sys: &System, ng: usize) -> Vec<Vec<usize>> {
    let mut out = vec![Vec::new(); ng];
    for (i, r) in sys.rows.iter().enumerate() {
        if matches!(r.kind, RowKind::Stress(_)) {
            out[r.owner].push(i);
        }
    }
    out
}

/// The simulated noise of [`Leverage::Sampled`] for one increment, drawn once over the first
/// (full) system's measured rows: every re-solve of the flagging iteration uses the same draws
/// restricted to its own rows (a removed grain takes its rows' noise with it; `D` is
/// block-diagonal by grain, so the restriction of `e ~ N(0, D)` is `N(0, D')` of the re-solve).
/// With common draws a grain's χ² moves from one solve to the next by what the removals changed,
/// not by a new sampling error of its `Ĉ_G`. The first solve's residuals `ρ₀ = (I − P₀) e` are
/// kept where the memory allows, so that a least-squares re-solve by downdate has its own
/// without a solve ([`sampled_covariances_downdated`]).
struct SampledNoise {
    samples: usize,
    seed: u64,
    /// Measured rows of the full system.
    m_s: usize,
    /// Position among them of each of the full system's measured rows, by (kind, owner).
    position: std::collections::HashMap<crate::assemble::RowInfo, usize>,
    /// `D` of the full system: the draws of a removed grain's rows.
    full_noise: NoiseCov,
    /// `ρ₀` per block of [`BLOCK`] samples (`m_s × k`), if kept.
    rho0: Option<Vec<Mat<f64>>>,
}

impl SampledNoise {
    /// Of `full`, whose [`Linear`] is `lin`.
    fn new(full: &System, lin: &Linear, samples: usize, seed: u64) -> SampledNoise {
        let position = full.rows.iter().enumerate().filter(|&(i, _)| lin.s_pos[i] != usize::MAX).map(|(i, r)| (*r, lin.s_pos[i])).collect();
        SampledNoise { samples, seed, m_s: lin.noise.d.len(), position, full_noise: lin.noise.clone(), rho0: None }
    }

    /// For each measured row of `sys` (whose [`Linear`] is `lin`), its position among the full
    /// system's measured rows (`None` if one is not there: a re-solve's rows are the first
    /// system's less the removed grains', so only a system of another fabric).
    fn positions_of(&self, sys: &System, lin: &Linear) -> Option<Vec<usize>> {
        let mut out = vec![0; lin.noise.d.len()];
        for (i, r) in sys.rows.iter().enumerate() {
            if lin.s_pos[i] != usize::MAX {
                out[lin.s_pos[i]] = *self.position.get(r)?;
            }
        }
        Some(out)
    }

    /// Whether `ρ₀` (`m_s × samples` values) fits in an eighth of the memory budget `budget`
    /// (bytes; `None`: no budget known): a smaller share than a downdate's `Z` takes.
    fn fits(m_s: usize, samples: usize, budget: Option<u64>) -> bool {
        budget.is_none_or(|b| (m_s as u64).saturating_mul(samples as u64).saturating_mul(8) <= b / 8)
    }
}

/// Block `blk` (`k` columns) of the standard normal draws over the full system's `m_s` measured
/// rows (a fixed stream per block: the result does not depend on the thread count).
fn standard_draws(m_s: usize, k: usize, seed: u64, blk: usize) -> Mat<f64> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ (blk as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut e = Mat::<f64>::zeros(m_s, k);
    for c in 0..k {
        for ei in e.col_as_slice_mut(c).iter_mut() {
            *ei = StandardNormal.sample(&mut rng);
        }
    }
    e
}

/// `Σ_k ρ_kG ρ_kGᵀ` for every grain of `own` over the columns of `rho` (lower triangles).
fn accumulate(rho: &Mat<f64>, own: &[Vec<usize>]) -> Vec<DMatrix<f64>> {
    own.iter()
        .map(|pos| {
            let g = pos.len();
            let mut cg = DMatrix::<f64>::zeros(g, g);
            for c in 0..rho.ncols() {
                let rc = col(rho, c);
                for a in 0..g {
                    for b in 0..=a {
                        cg[(a, b)] += rc[pos[a]] * rc[pos[b]];
                    }
                }
            }
            cg
        })
        .collect()
}

/// The sums of the blocks' [`accumulate`]s, symmetrised, over `samples`.
fn total_covariances(partial: Vec<Vec<DMatrix<f64>>>, own: &[Vec<usize>], samples: usize) -> Vec<DMatrix<f64>> {
    let mut total: Vec<DMatrix<f64>> = own.iter().map(|pos| DMatrix::zeros(pos.len(), pos.len())).collect();
    for blk in partial {
        for (t, p) in total.iter_mut().zip(blk) {
            *t += p;
        }
    }
    for t in &mut total {
        let g = t.nrows();
        for a in 0..g {
            for b in 0..a {
                t[(b, a)] = t[(a, b)];
            }
        }
        *t /= samples as f64;
    }
    total
}

/// `Ĉ_G` of [`Leverage::Sampled`] for every present grain (`own[g]`: its rows' positions among
/// the measured rows; empty for grains that are not sampled), summed over the simulated noise
/// vectors of `noise` restricted to this system's rows (`to_full`: the position of each of its
/// measured rows among the full system's), in blocks of [`BLOCK`]; and those of the removed
/// grains' predictions `e_G − W_G K_G x_k` of the same draws (`removed[g]`: a removed grain's
/// rows). With `keep`, also the residuals `ρ_k` of each block (for the full system: `to_full`
/// the identity).
fn sampled_covariances(lin: &Linear, own: &[Vec<usize>], removed: &[Vec<RemovedRow<'_>>], noise: &SampledNoise, to_full: &[usize], keep: bool) -> SampledCovariances {
    let samples = noise.samples;
    let m_s = lin.noise.d.len();
    let nblocks = samples.div_ceil(BLOCK);
    type Block = ((Covariances, Covariances), Option<Mat<f64>>);
    let partial: Vec<Block> = (0..nblocks)
        .into_par_iter()
        .map(|blk| {
            let k = BLOCK.min(samples - blk * BLOCK);
            let z = standard_draws(noise.m_s, k, noise.seed, blk);
            let mut e = Mat::<f64>::zeros(m_s, k);
            for c in 0..k {
                let (zc, ec) = (z.col_as_slice(c), e.col_as_slice_mut(c));
                for (ei, &p) in ec.iter_mut().zip(to_full) {
                    *ei = zc[p];
                }
                lin.noise.apply_l(ec);
            }
            // x_k = T (W_s K_s)ᵀ e_k, ρ_k = e_k − W_s K_s x_k.
            let mut v = Mat::<f64>::zeros(lin.n, k);
            for c in 0..k {
                let kt = matvec_t(lin.ws_ks.as_ref(), col(&e, c));
                v.col_as_slice_mut(c).copy_from_slice(&kt);
            }
            lin.t_rough(&mut v);
            let mut rho = e;
            for c in 0..k {
                let kx = matvec(lin.ws_ks.as_ref(), col(&v, c));
                for (r, q) in rho.col_as_slice_mut(c).iter_mut().zip(&kx) {
                    *r -= q;
                }
            }
            let sums = accumulate(&rho, own);
            let removed_sums = if removed.iter().all(Vec::is_empty) {
                vec![DMatrix::zeros(0, 0); removed.len()]
            } else {
                let mut pred = Mat::<f64>::zeros(removed.iter().map(Vec::len).sum(), k);
                for j in 0..k {
                    let mut e_full = z.col_as_slice(j).to_vec();
                    noise.full_noise.apply_l(&mut e_full);
                    let xj = col(&v, j);
                    for (q, r) in removed.iter().flatten().enumerate() {
                        pred[(q, j)] = r.ratio * e_full[r.full_pos] - r.w * dot_sparse(r.k, xj);
                    }
                }
                accumulate(&pred, &consecutive(removed))
            };
            ((sums, removed_sums), keep.then_some(rho))
        })
        .collect();
    let (sums, kept): (Vec<_>, Vec<_>) = partial.into_iter().unzip();
    let (sums, removed_sums): (Vec<_>, Vec<_>) = sums.into_iter().unzip();
    SampledCovariances { present: total_covariances(sums, own, samples), removed: total_covariances(removed_sums, &consecutive(removed), samples), rho0: keep.then(|| kept.into_iter().flatten().collect()) }
}

/// A removed grain's row for [`sampled_covariances`]: its position among the full system's
/// measured rows, its weight and `K` row, and the ratio of its weight to the full system's.
struct RemovedRow<'a> {
    full_pos: usize,
    w: f64,
    k: &'a [(usize, f64)],
    ratio: f64,
}

/// One `Ĉ_G` (or sum) per grain.
type Covariances = Vec<DMatrix<f64>>;

/// What [`sampled_covariances`] gives: `Ĉ_G` of the present and of the removed grains, and the
/// residuals `ρ_k` by block if asked.
struct SampledCovariances {
    present: Covariances,
    removed: Covariances,
    rho0: Option<Vec<Mat<f64>>>,
}

/// [`sampled_covariances`] of a least-squares re-solve by downdate, from the first solve's
/// residuals `ρ₀` of the same draws, without a solve. With `A⁻¹ = A₀⁻¹ + Z S⁻¹ Zᵀ` and the
/// re-solve's `(W_s K_s)ᵀ e' = (W_s K_s)ᵀ e − U e_R` (`R` the removed rows, `U` their weighted
/// rows as columns), `x' = x₀ − Z S⁻¹ ρ₀[R]` (since `Uᵀ x₀ = e_R − ρ₀[R]` and `UᵀZ = I − S`),
/// so `ρ' = ρ₀ + W_s K_s Z S⁻¹ ρ₀[R]` on the rows it keeps; and a removed grain's prediction
/// residual `e_G − W_G K_G x'` of the same draws is `(S⁻¹ ρ₀[R])_G` (`U_Gᵀ Z = (I − S)_G:`).
/// `removed_own[g]`: a removed grain's rows as (column of `U`, ratio of its weight to `U`'s);
/// the second result are their `Ĉ_G`. `None` where that does not apply (another estimator, no
/// downdate, `ρ₀` not kept).
fn sampled_covariances_downdated(lin: &Linear, own: &[Vec<usize>], removed_own: &[Vec<(usize, f64)>], noise: &SampledNoise, to_full: &[usize], full: &System) -> Option<(Covariances, Covariances)> {
    let (Op::Normal { .. }, Inverse::Downdated { z, s_inv, u_rows, .. }) = (&lin.op, &lin.inverse) else { return None };
    let rho0 = noise.rho0.as_ref()?;
    let r = s_inv.nrows();
    // The full measured position of each column of U.
    let mut removed = vec![usize::MAX; r];
    for (&row, &(c, _)) in u_rows {
        removed[c] = *noise.position.get(&full.rows[row])?;
    }
    let partial: Vec<(Covariances, Covariances)> = rho0
        .par_iter()
        .map(|r0| {
            let k = r0.ncols();
            let c0 = Mat::<f64>::from_fn(r, k, |a, j| r0[(removed[a], j)]);
            let c = s_inv * &c0;
            let mut dx = Mat::<f64>::zeros(lin.n, k);
            faer::linalg::matmul::matmul(dx.as_mut(), faer::Accum::Replace, z.as_ref(), c.as_ref(), 1.0, Par::Seq);
            let mut rho = Mat::<f64>::zeros(to_full.len(), k);
            for j in 0..k {
                let dr = matvec(lin.ws_ks.as_ref(), col(&dx, j));
                let (src, out) = (r0.col_as_slice(j), rho.col_as_slice_mut(j));
                for ((o, &p), d) in out.iter_mut().zip(to_full).zip(&dr) {
                    *o = src[p] + d;
                }
            }
            // The removed grains' prediction residuals of the same draws: ρ'[R] = S⁻¹ ρ₀[R].
            let flat: Vec<(usize, f64)> = removed_own.iter().flatten().copied().collect();
            let pred = Mat::<f64>::from_fn(flat.len(), k, |q, j| flat[q].1 * c[(flat[q].0, j)]);
            (accumulate(&rho, own), accumulate(&pred, &consecutive(removed_own)))
        })
        .collect();
    let (present, removed): (Vec<_>, Vec<_>) = partial.into_iter().unzip();
    Some((total_covariances(present, own, noise.samples), total_covariances(removed, &consecutive(removed_own), noise.samples)))
}

/// Positions `0..` of the items of `lists`, list by list, in order (the rows of a matrix that
/// stacks them).
fn consecutive<T>(lists: &[Vec<T>]) -> Vec<Vec<usize>> {
    let mut first = 0;
    lists
        .iter()
        .map(|l| {
            first += l.len();
            (first - l.len()..first).collect()
        })
        .collect()
}

/// χ² and dof of a weighted residual `rho` with covariance (estimate) `c` (eigenvalues below
/// `1e-8 · dmax` are the directions the grain cannot test).
fn chi2_of(c: DMatrix<f64>, rho: &DVector<f64>, dmax: f64) -> (f64, usize) {
    let eig = SymmetricEigen::new(c);
    let tol = 1e-8 * dmax.max(f64::MIN_POSITIVE);
    let mut chi2 = 0.0;
    let mut dof = 0;
    for (k, &lam) in eig.eigenvalues.iter().enumerate() {
        if lam > tol {
            let q = eig.eigenvectors.column(k).dot(rho);
            chi2 += q * q / lam;
            dof += 1;
        }
    }
    (chi2, dof)
}

/// Statistics of every measured grain with contacts: present grains from `sys`, removed ones
/// (measured in `full` but not in `sys`) from `full`'s rows, by `leverage`. A removed grain's
/// influence is always exact (its Δx needs `T U_G` exactly, and they are few); with sampled
/// leverages its χ² is sampled from the same draws as the present grains' (`draws`: drawn by the
/// first solve, kept for the re-solves).
#[allow(clippy::too_many_arguments)]
fn all_stats(lin: &Linear, sys: &System, full: &System, full_csr: &Csr, measured: &GrainStresses, x: &[f64], weighting: Weighting, influence: Option<&Influence<'_>>, leverage: Leverage, draws: &mut Option<SampledNoise>) -> Vec<Option<GrainStat>> {
    let ng = sys.grain_row.len();
    let in_sys = stress_rows(sys, ng);
    let in_full = stress_rows(full, ng);
    let c = lin.med_std.unwrap_or(1.0);
    let sampled = match leverage {
        Leverage::Exact => None,
        Leverage::Sampled { samples, seed } => Some((samples.max(8), seed)),
        Leverage::Auto => (lin.n > EXACT_LEVERAGE_UNKNOWNS).then_some((DEFAULT_SAMPLES, 0x6a09_e667)),
    };
    let rows: Vec<Option<Vec<RowData>>> = (0..ng)
        .map(|g| {
            if !in_sys[g].is_empty() {
                Some(in_sys[g].iter().map(|&i| RowData { k: lin.row(i), w: lin.w[i], b: sys.b[i], d: row_variance(lin.w[i], sys.row_std[i], c), comp: comp_of(sys, i), row: i, pos: Some(lin.s_pos[i]) }).collect())
            } else if !in_full[g].is_empty() {
                Some(
                    in_full[g]
                        .iter()
                        .map(|&i| {
                            let w = weight_for(full.row_std[i], lin.med_std, weighting);
                            let k = scaled_row(full_csr, i, 1.0);
                            RowData { k, w, b: full.b[i], d: row_variance(w, full.row_std[i], c), comp: comp_of(full, i), row: i, pos: None }
                        })
                        .collect(),
                )
            } else {
                None
            }
        })
        .collect();
    let exact = |g: usize| rows[g].as_ref().is_some_and(|r| sampled.is_none() || r[0].pos.is_none());
    // The simulated noise: drawn by the first solve (of `full`), restricted to their rows by the
    // re-solves.
    let state = sampled.map(|(samples, seed)| {
        let reused = draws.take().filter(|d| d.samples == samples && d.seed == seed).and_then(|d| {
            let to_full = d.positions_of(sys, lin)?;
            Some((d, to_full))
        });
        let first = reused.is_none();
        let (noise, to_full) = reused.unwrap_or_else(|| (SampledNoise::new(sys, lin, samples, seed), (0..lin.noise.d.len()).collect()));
        (noise, to_full, first)
    });
    // The removed grains' χ² are taken from the same draws as the present grains' (their exact
    // blocks still give the influence): for one grain, the test while present and the test of its
    // prediction once removed are then the same statistic, as they are exactly (the
    // deleted-residual identity), and a grain at the threshold is not flagged by one and
    // reinstated by the other in turn. Under a least-squares downdate with the first solve's
    // residuals kept they need no solve (`removed_own`: their rows as columns of `U`).
    let u_cols = match (&lin.op, &lin.inverse) {
        (Op::Normal { .. }, Inverse::Downdated { u_rows, .. }) if state.as_ref().is_some_and(|(n, _, _)| n.rho0.is_some()) => Some(u_rows),
        _ => None,
    };
    let removed_own: Vec<Vec<(usize, f64)>> = (0..ng)
        .map(|g| match (u_cols, rows[g].as_ref()) {
            (Some(u), Some(r)) if r[0].pos.is_none() => r.iter().map(|row| u.get(&row.row).map(|&(c, wu)| (c, row.w / wu))).collect::<Option<Vec<_>>>().unwrap_or_default(),
            _ => Vec::new(),
        })
        .collect();
    // The exact grains' statistics, from `V = T U` of each grain's rows and `P = W_s K_s V`, by
    // blocks of whole grains of about BLOCK columns (multi-column solves are several times faster
    // per column than single ones); each block keeps only its grains' statistics, so the memory
    // is that of one block per thread, however many grains are exact.
    // Removed grains in chunks of their own: under a least-squares downdate their `V = T U` is
    // a product with `Z S⁻¹` ([`Linear::removed_columns`]), no solve.
    let removed_grain = |g: usize| rows[g].as_ref().is_some_and(|r| r[0].pos.is_none());
    let mut chunks: Vec<Vec<usize>> = Vec::new();
    let mut width = 0;
    let order = (0..ng).filter(|&g| exact(g) && !removed_grain(g)).chain((0..ng).filter(|&g| exact(g) && removed_grain(g)));
    for g in order {
        let kind_changes = chunks.last().and_then(|c| c.last()).is_some_and(|&h| removed_grain(h) != removed_grain(g));
        if chunks.is_empty() || width >= BLOCK || kind_changes {
            chunks.push(Vec::new());
            width = 0;
        }
        chunks.last_mut().expect("a chunk").push(g);
        width += rows[g].as_ref().map_or(0, Vec::len);
    }
    let mut exact_stats: Vec<Option<GrainStat>> = vec![None; ng];
    let computed: Vec<Vec<(usize, GrainStat)>> = chunks
        .par_iter()
        .map(|chunk| {
            let k: usize = chunk.iter().map(|&g| rows[g].as_ref().map_or(0, Vec::len)).sum();
            let direct = chunk.iter().all(|&g| removed_grain(g)).then(|| {
                let ids: Vec<(usize, f64)> = chunk.iter().flat_map(|&g| rows[g].iter().flatten().map(|r| (r.row, r.w))).collect();
                lin.removed_columns(&ids)
            });
            let v = match direct.flatten() {
                Some(v) => v,
                None => {
                    let mut v = Mat::<f64>::zeros(lin.n, k);
                    let mut c = 0;
                    for &g in chunk {
                        for r in rows[g].as_ref().expect("has rows") {
                            for &(j, val) in &r.k {
                                v[(j, c)] = r.w * val;
                            }
                            c += 1;
                        }
                    }
                    lin.t(&mut v);
                    v
                }
            };
            let mut first = 0;
            chunk
                .iter()
                .map(|&g| {
                    let r = rows[g].as_ref().expect("has rows");
                    let cols: Vec<&[f64]> = (first..first + r.len()).map(|c| col(&v, c)).collect();
                    first += r.len();
                    let p: Vec<Vec<f64>> = cols.iter().map(|c| matvec(lin.ws_ks.as_ref(), c)).collect();
                    let own: Option<Vec<usize>> = r.iter().map(|row| row.pos).collect();
                    (g, grain_stat(r, &cols, &p, &lin.noise, full.noise_shape.get(g).and_then(Option::as_deref), own.as_deref(), x, influence))
                })
                .collect()
        })
        .collect();
    for (g, st) in computed.into_iter().flatten() {
        exact_stats[g] = Some(st);
    }
    let comps: &[usize] = if sys.dim == Dim::Two { &[0, 1, 5] } else { &[0, 1, 2, 3, 4, 5] };
    let mut cov: Vec<Option<DMatrix<f64>>> = vec![None; ng];
    let mut removed_cov: Vec<Option<DMatrix<f64>>> = vec![None; ng];
    if let Some((mut noise, to_full, first)) = state {
        let samples = noise.samples;
        let own: Vec<Vec<usize>> = (0..ng).map(|g| rows[g].as_ref().filter(|_| !exact(g)).map_or_else(Vec::new, |r| r.iter().filter_map(|row| row.pos).collect())).collect();
        let covs = match sampled_covariances_downdated(lin, &own, &removed_own, &noise, &to_full, full) {
            Some((c, removed)) => {
                for (g, c) in removed.into_iter().enumerate() {
                    if !removed_own[g].is_empty() {
                        removed_cov[g] = Some(c);
                    }
                }
                c
            }
            None => {
                // ρ₀ serves later least-squares downdates of this factor.
                let keep = first && sys.rows.len() == full.rows.len() && matches!((&lin.op, &lin.inverse), (Op::Normal { .. }, Inverse::Factor(_))) && SampledNoise::fits(noise.m_s, samples, solve::sparse::memory_budget().map(|(b, _)| b));
                let full_w = row_weights(full, weighting);
                let removed: Vec<Vec<RemovedRow<'_>>> = (0..ng)
                    .map(|g| match rows[g].as_ref() {
                        Some(r) if r[0].pos.is_none() => r
                            .iter()
                            .filter_map(|row| Some(RemovedRow { full_pos: *noise.position.get(&full.rows[row.row])?, w: row.w, k: &row.k, ratio: row.w / full_w[row.row] }))
                            .collect(),
                        _ => Vec::new(),
                    })
                    .collect();
                let out = sampled_covariances(lin, &own, &removed, &noise, &to_full, keep);
                if keep {
                    noise.rho0 = out.rho0;
                }
                for (g, c) in out.removed.into_iter().enumerate() {
                    if !removed[g].is_empty() && removed[g].len() == rows[g].as_ref().map_or(0, Vec::len) {
                        removed_cov[g] = Some(c);
                    }
                }
                out.present
            }
        };
        *draws = Some(noise);
        for (g, c) in covs.into_iter().enumerate() {
            if !own[g].is_empty() {
                cov[g] = Some(c);
            }
        }
    }
    rows.par_iter()
        .zip(exact_stats.into_par_iter())
        .zip(cov.into_par_iter().zip(removed_cov.into_par_iter()))
        .enumerate()
        .map(|(g, ((r, exact_stat), (cov, removed_cov)))| {
            let Some(r) = r.as_ref() else {
                // A rattler (no contact, so no rows) with a measured stress and std: its stress is
                // zero, so the whole measurement is the residual, with no leverage:
                // χ²_raw = Σ_c (σ_c / s)², as for a grain with rows (the weighted rows are in
                // units of the std there too).
                let (st, sd) = (measured.stress[g]?, measured.std[g]?);
                let v = st.voigt();
                let sig = DVector::from_iterator(comps.len(), comps.iter().map(|&c| v[c] / sd));
                // With correlated components: σᵀ (s² shape)⁻¹ σ over the grain's components.
                let chi2_raw = match measured.shape(g).and_then(|sh| DMatrix::from_fn(comps.len(), comps.len(), |a, b| sh[(comps[a], comps[b])]).cholesky()) {
                    Some(ch) => sig.dot(&ch.solve(&sig)),
                    None => sig.norm_squared(),
                };
                return (sd > 0.0).then_some(GrainStat { chi2_raw, dof: comps.len(), influence: None });
            };
            let influence = exact_stat.as_ref().and_then(|s| s.influence);
            let c = match (exact_stat, removed_cov, cov) {
                (_, Some(c), _) => c,
                (Some(st), None, _) => return Some(st),
                (None, None, c) => c?,
            };
            let (samples, _) = sampled?;
            let rho = DVector::from_iterator(r.len(), r.iter().map(|row| row.w * (row.b - dot_sparse(&row.k, x))));
            let dmax = r.iter().map(|row| row.d).fold(0.0f64, f64::max);
            let (t2, dof) = chi2_of(c, &rho, dmax);
            // Hotelling's T² with s samples: E[Ĉ⁻¹] = C⁻¹ s/(s − p − 1).
            let unbias = (samples as f64 - dof as f64 - 1.0).max(1.0) / samples as f64;
            Some(GrainStat { chi2_raw: t2 * unbias, dof, influence })
        })
        .collect()
}

/// Columns per multi-column solve.
const BLOCK: usize = 64;

/// Robust κ²: median of `χ²_raw / median(χ²_dof)` over testable grains (1 if none).
fn robust_kappa2(stats: &[Option<GrainStat>], use_grain: &[bool]) -> f64 {
    let mut med = [0.0; 7];
    for (k, m) in med.iter_mut().enumerate().skip(1) {
        *m = chi2_quantile(k as f64, 0.5);
    }
    let mut v: Vec<f64> = stats
        .iter()
        .zip(use_grain)
        .filter_map(|(s, &u)| {
            let s = s.as_ref()?;
            (u && s.dof > 0).then(|| s.chi2_raw / if s.dof < 7 { med[s.dof] } else { chi2_quantile(s.dof as f64, 0.5) })
        })
        .collect();
    crate::fabric::median(&mut v).filter(|m| *m > 0.0).unwrap_or(1.0)
}

/// The smallest noise scale κ² the robust estimate may take: [`NOISE_FLOOR`]² times the median
/// over measured grains of the mean squared weighted stress row `(w_i b_i)²`. Residuals below it are
/// round-off and the consistency of the input (a DEM state balances to ~1e-9), not measurement
/// noise: without the floor a noise-free increment (the YADE tables: κ̂ ≈ 2e-11) had its
/// round-off scaled up to unit noise, and 41 of its 300 grains were flagged.
fn noise_floor2(sys: &System, rows: &[Vec<usize>], w: &[f64]) -> f64 {
    let mut per_grain: Vec<f64> = rows.iter().filter(|r| !r.is_empty()).map(|r| r.iter().map(|&i| (w[i] * sys.b[i]).powi(2)).sum::<f64>() / r.len() as f64).collect();
    crate::fabric::median(&mut per_grain).map_or(0.0, |m| NOISE_FLOOR * NOISE_FLOOR * m)
}

/// Relative size of the noise floor of [`noise_floor2`]: far below any diffraction strain noise
/// (1e-5–1e-4 on strains of 1e-3: 1e-2–1e-1 relative), far above round-off and the consistency of
/// DEM data (YADE's states balance to ~1e-9).
pub const NOISE_FLOOR: f64 = 1e-6;

/// Wilson–Hilferty: χ²_k → approximately standard normal.
fn wilson_hilferty(chi2: f64, k: usize) -> f64 {
    let k = k as f64;
    let v = 2.0 / (9.0 * k);
    ((chi2 / k).cbrt() - (1.0 - v)) / v.sqrt()
}

/// A flagged grain is reinstated only once its prediction is well inside the threshold: at
/// `REINSTATE_ALPHA_FACTOR · α` for the χ² rule, one robust std of `z` below the threshold for
/// the median/MAD rule. Without this margin grains whose prediction sits near the threshold were
/// flagged and reinstated in turn: 3 of 4 runs on 2,000 grains with 100 corrupted ran to the cap
/// of 10 solves, and 5 of 24 runs on 600 grains did not settle. With 3α: 0 of 4 and 1 of 24, for
/// 20 and 25 false flags in all against 10 and 20; 10α settled every run but raised them to 35
/// and 31 (docs/diagnostics.md).
pub const REINSTATE_ALPHA_FACTOR: f64 = 3.0;

/// The rule on every grain: whether its statistic is beyond the threshold, its score (how far
/// beyond: `χ²/threshold`, or `z − threshold`), for ranking neighbours, and whether it is beyond
/// the looser level at which a flagged grain stays flagged ([`REINSTATE_ALPHA_FACTOR`]).
fn apply_rule(rule: &FlagRule, stats: &[Option<GrainStat>], kappa2: f64) -> (Vec<bool>, Vec<f64>, Vec<bool>) {
    match *rule {
        FlagRule::ChiSquare { alpha } => {
            let keep_alpha = (alpha * REINSTATE_ALPHA_FACTOR).min(0.5).max(alpha);
            let mut cache = std::collections::HashMap::new();
            let (score, keep): (Vec<f64>, Vec<bool>) = stats
                .iter()
                .map(|s| match s {
                    Some(s) if s.dof > 0 => {
                        let (q, q_keep) = *cache.entry(s.dof).or_insert_with(|| (chi2_quantile(s.dof as f64, 1.0 - alpha), chi2_quantile(s.dof as f64, 1.0 - keep_alpha)));
                        (s.chi2_raw / kappa2 / q, s.chi2_raw / kappa2 > q_keep)
                    }
                    _ => (f64::NEG_INFINITY, false),
                })
                .unzip();
            (score.iter().map(|&v| v > 1.0).collect(), score, keep)
        }
        FlagRule::MedianMad { k_mad } => {
            let z: Vec<Option<f64>> = stats.iter().map(|s| s.as_ref().filter(|s| s.dof > 0).map(|s| wilson_hilferty(s.chi2_raw / kappa2, s.dof))).collect();
            let mut zs: Vec<f64> = z.iter().flatten().copied().collect();
            let Some(med) = crate::fabric::median(&mut zs) else { return (vec![false; stats.len()], vec![f64::NEG_INFINITY; stats.len()], vec![false; stats.len()]) };
            let mut dev: Vec<f64> = zs.iter().map(|v| (v - med).abs()).collect();
            let mad = crate::fabric::median(&mut dev).unwrap_or(0.0);
            let thr = med + k_mad * 1.4826 * mad;
            let score: Vec<f64> = z.iter().map(|z| z.map_or(f64::NEG_INFINITY, |z| z - thr)).collect();
            let margin = 1.4826 * mad;
            let (exceed, keep) = score.iter().map(|&v| (v > 0.0, v > -margin)).unzip();
            (exceed, score, keep)
        }
    }
}

/// The flags of the next solve. A flagged grain stays flagged while its prediction is still
/// beyond the looser level `keep` (else it is reinstated: it was swamped by a bad neighbour). A present grain
/// beyond the threshold is flagged only if no present neighbour beyond the threshold scores
/// higher: one bad grain's error spreads into its neighbours' residuals, and the bad grain is the
/// local maximum; neighbours that still exceed once it is gone are caught at the next solve.
fn next_flags(flagged: &[bool], exceed: &[bool], keep: &[bool], score: &[f64], neighbours: &[Vec<usize>]) -> Vec<bool> {
    (0..flagged.len())
        .map(|g| {
            if flagged[g] {
                return keep[g];
            }
            exceed[g] && neighbours[g].iter().all(|&h| flagged[h] || !exceed[h] || score[h] < score[g] || (score[h] == score[g] && g < h))
        })
        .collect()
}

/// The force change (N) of a change `dx` of the scaled unknowns (no prescribed part).
fn force_change(sys: &System, dx: &[f64]) -> Vec<Vec3> {
    sys.contact_unknowns.iter().map(|&(first, n)| (first..first + n as usize).map(|j| sys.directions[j] * dx[j]).sum()).collect()
}

/// Solves, measures the fit of every grain, and (with `opts.flag`) flags mis-measured grains and
/// re-solves without their stress rows until the flagged set no longer changes (module docs).
pub fn fit_and_flag(fabric: &Fabric, stresses: &GrainStresses, params: &SolveParams, opts: &FlagOptions) -> Result<FitOutcome, SolveError> {
    fit_and_flag_cached(fabric, stresses, params, opts, &FactorCache::new())
}

/// [`fit_and_flag`], the factorisations taken from (and kept in) `cache`: a campaign's
/// increments on one fabric with the same weights factorise their normal matrix once
/// ([`crate::solve::reuse`]). The outcome is the one [`fit_and_flag`] gives.
pub fn fit_and_flag_cached(fabric: &Fabric, stresses: &GrainStresses, params: &SolveParams, opts: &FlagOptions, cache: &FactorCache) -> Result<FitOutcome, SolveError> {
    fit_and_flag_with(fabric, stresses, params, opts, MAX_DOWNDATE_ROWS, cache)
}

/// One solve of the flagging iteration: system, solution, operator, statistics, κ², κ̂², the
/// flags it was made with, the flags it proposes.
type Round = (System, Solution, Linear, Vec<Option<GrainStat>>, f64, f64, Vec<bool>, Vec<bool>);

/// [`fit_and_flag_cached`], downdating the first factor for at most `max_downdate_rows` removed
/// rows.
fn fit_and_flag_with(fabric: &Fabric, stresses: &GrainStresses, params: &SolveParams, opts: &FlagOptions, max_downdate_rows: usize, cache: &FactorCache) -> Result<FitOutcome, SolveError> {
    let ng = fabric.grains.len();
    let full = assemble(fabric, stresses, &opts.assemble);
    // Later solves keep the first's force scale and row weights, so that a system without some
    // grains' stress rows is the first one minus those rows (and its factor a downdate).
    let ap = AssembleParams { force_scale: Some(full.force_scale), weight_std: full.weight_std };
    let full_rows = stress_rows(&full, ng);
    let full_w = row_weights(&full, params.weighting);
    let mut base: Option<Base> = None;
    let full_csr = Csr::from_csc(full.k.as_ref());
    let measured: Vec<bool> = stresses.stress.iter().map(Option::is_some).collect();
    let all_std = (0..ng).filter(|&g| measured[g]).all(|g| stresses.std[g].is_some());
    let known = match opts.noise {
        NoiseScale::Known => true,
        NoiseScale::Robust => false,
        NoiseScale::Auto => all_std,
    };
    let volume = opts.volume.or_else(|| super::assembly_volume(fabric, None).ok());
    let max_it = if opts.flag { opts.max_iterations.max(1) } else { 1 };
    let kappa2_floor = noise_floor2(&full, &full_rows, &full_w);

    let mut neighbours = vec![Vec::new(); ng];
    for c in &fabric.contacts {
        if let crate::fabric::Partner::Grain(b) = c.b {
            neighbours[c.a].push(b);
            neighbours[b].push(c.a);
        }
    }
    let mut flagged = vec![false; ng];
    // The flags the solve before the last was made with.
    let mut previous: Option<Vec<bool>> = None;
    let mut history = Vec::new();
    let mut stopped = None;
    let mut last: Option<Round> = None;
    let mut first_rank = None;
    // The simulated noise of sampled leverages: drawn by the first solve, kept for the others.
    let mut draws: Option<SampledNoise> = None;
    // After a 2-cycle: one more solve, without the union of the two sets.
    let mut union_solve = false;
    for it in 0..max_it {
        let st = GrainStresses {
            stress: stresses.stress.iter().zip(&flagged).map(|(s, &f)| if f { None } else { *s }).collect(),
            std: stresses.std.clone(),
            noise_shape: stresses.noise_shape.clone(),
        };
        let sys = if it == 0 { full.clone() } else { assemble(fabric, &st, &ap) };
        // The re-solves drop stress rows of the same fabric: they keep the rank analysis of the
        // first solve (all rows); one that lost the rank fails in `Linear::new`'s factorisation,
        // and the flags of the previous solve are kept.
        let p_it = SolveParams { skip_analysis: params.skip_analysis || it > 0, ..*params };
        let attempt = solve::solve_cached(&sys, fabric, &p_it, cache).and_then(|mut sol| {
            if it > 0 {
                sol.rank = first_rank.clone();
            }
            let fits = |r: &Removed| r.cols.len() <= max_downdate_rows && downdate_fits(sys.unknowns.len(), r.cols.len(), solve::sparse::memory_budget().map(|(b, _)| b));
            let removed = base.as_ref().map(|_| removed_rows(&full_csr, &full_rows, &full_w, (0..ng).filter(|&g| flagged[g]))).filter(fits);
            if removed.is_none() {
                // Too many rows for a downdate (or a `Z` too large for the memory budget): a new
                // factor, and the first one is let go (else three factors could be alive at
                // once: the first, the last solve's, the new).
                base = None;
            }
            match (&base, &removed) {
                (Some(b), Some(r)) => Linear::downdated_from(&sys, params, b, r, last.as_ref().map(|l| &l.2)),
                _ => Linear::new_cached(&sys, params, cache),
            }
            .map(|lin| (sol, lin))
        });
        let (sol, lin) = match attempt {
            Ok(v) => {
                if it == 0 {
                    first_rank = v.0.rank.clone();
                    base = v.1.base();
                }
                v
            }
            Err(e) if it > 0 => {
                stopped = Some(format!("re-solve {} failed ({e}); kept the flags of the previous solve", it + 1));
                break;
            }
            Err(e) => return Err(e),
        };
        let influence = |dx: &[f64]| volume.map(|v| super::macro_stress_reconstructed(fabric, &force_change(&sys, dx), v));
        let stats = all_stats(&lin, &sys, &full, &full_csr, stresses, &sol.x, params.weighting, Some(&influence), opts.leverage, &mut draws);
        let present: Vec<bool> = (0..ng).map(|g| !flagged[g]).collect();
        let kappa2_est = robust_kappa2(&stats, &present).max(kappa2_floor);
        let kappa2 = if known { 1.0 } else { kappa2_est };
        // A stated noise is a floor for the flags, not the scale: while many bad grains are
        // present they distort the whole fit (the balance spreads each error through its
        // neighbours and beyond: with 5 % of 2,000 grains at 50× the noise, the median good
        // grain's χ² was 401 for 6 dof), and every grain would be flagged. The robust scale of the
        // present grains sees that distortion, and falls back to 1 as the bad grains go.
        let kappa2_flag = if known { kappa2_est.max(1.0) } else { kappa2_est };
        let (exceed, score, keep) = apply_rule(&opts.rule, &stats, kappa2_flag);
        let new_flags = if opts.flag { next_flags(&flagged, &exceed, &keep, &score, &neighbours) } else { exceed };
        history.push(new_flags.iter().filter(|&&f| f).count());
        let converged = new_flags == flagged;
        // A → B → A: the flags alternate between two sets, and would until the cap.
        let cycle = previous.as_ref() == Some(&new_flags) && !converged;
        let used = flagged.clone();
        last = Some((sys, sol, lin, stats, kappa2, kappa2_est, used, new_flags.clone()));
        if !opts.flag || converged || union_solve {
            break;
        }
        if cycle {
            let count = |f: &[bool]| f.iter().filter(|&&x| x).count();
            let differ = flagged.iter().zip(&new_flags).filter(|(a, b)| a != b).count();
            let union: Vec<bool> = flagged.iter().zip(&new_flags).map(|(&a, &b)| a || b).collect();
            let what = format!("the flags alternate between two sets ({} and {} grains, {differ} differing) from solve {it} on", count(&flagged), count(&new_flags));
            if it + 1 == max_it {
                stopped = Some(format!("{what}; the flags are those of the last solve"));
                break;
            }
            // Grains that the data cannot tell apart (one flagged while the other is present,
            // in turn): the last solve leaves out both sets, and is not tested again.
            stopped = Some(format!("{what}; the last solve leaves out their union ({} grains)", count(&union)));
            union_solve = true;
            previous = Some(std::mem::replace(&mut flagged, union));
            continue;
        }
        if it + 1 == max_it {
            stopped = Some(format!("no convergence in {max_it} solves; the flags are those of the last solve"));
        }
        previous = Some(std::mem::replace(&mut flagged, new_flags));
    }
    let (sys, sol, lin, stats, kappa2, kappa2_est, used, rule_flags) = last.expect("at least one solve");
    // The reported flags: those acted upon when iterating (consistent with the solution), the
    // single-pass verdict otherwise.
    let final_flags = if opts.flag { used.clone() } else { rule_flags };

    let rec = super::grain_stress_reconstructed(fabric, &sol.forces);
    let imb = super::grain_imbalance(fabric, &sol.forces);
    let comps: &[usize] = if fabric.dim == Dim::Two { &[0, 1, 5] } else { &[0, 1, 2, 3, 4, 5] };
    let grains = (0..ng)
        .map(|g| {
            let st = stats[g].as_ref();
            let residual = stresses.stress[g].map(|m| Stress(m.0 - rec[g].0));
            let chi2 = st.filter(|s| s.dof > 0).map(|s| s.chi2_raw / kappa2);
            let dof = st.map_or(0, |s| s.dof);
            GrainFit {
                measured: measured[g],
                residual,
                relative_to_stress: residual.zip(stresses.stress[g]).and_then(|(r, m)| (m.norm() > 0.0).then(|| r.norm() / m.norm())),
                relative_to_std: residual.zip(stresses.std[g]).and_then(|(r, sd)| {
                    let v = r.voigt();
                    let rms = (comps.iter().map(|&k| v[k] * v[k]).sum::<f64>() / comps.len() as f64).sqrt();
                    (sd > 0.0).then(|| rms / sd)
                }),
                force_imbalance: imb[g].0,
                moment_imbalance: imb[g].1,
                chi2,
                dof,
                misfit: chi2.map(|c| c / dof as f64),
                p_value: chi2.map(|c| chi2_sf(dof as f64, c)),
                flagged: final_flags[g],
                predicted: used[g].then_some(rec[g]),
                influence: used[g].then(|| st.and_then(|s| s.influence)).flatten(),
            }
        })
        .collect();
    let force_std = opts.force_std.then(|| contact_std(&lin, &sys, kappa2));
    let noise = if known { "the stated measurement std, or the robust scale estimate where larger" } else { "robust scale estimate" };
    Ok(FitOutcome {
        solution: sol,
        system: sys,
        grains,
        flag_rule: opts.rule.describe(noise, opts.flag),
        iterations: history.len(),
        flagged_per_iteration: history,
        noise_scale: kappa2.sqrt(),
        noise_scale_estimate: kappa2_est.sqrt(),
        force_std,
        stopped,
    })
}

/// Per contact, the std of each Cartesian force component (N) for noise scale `κ² = kappa2`.
fn contact_std(lin: &Linear, sys: &System, kappa2: f64) -> Vec<Vec3> {
    // Contacts in groups of about BLOCK unknowns.
    let nc = sys.contact_unknowns.len();
    let mut groups: Vec<std::ops::Range<usize>> = Vec::new();
    let mut start = 0;
    let mut width = 0;
    for c in 0..nc {
        width += sys.contact_unknowns[c].1 as usize;
        if width >= BLOCK || c + 1 == nc {
            groups.push(start..c + 1);
            start = c + 1;
            width = 0;
        }
    }
    groups
        .par_iter()
        .flat_map_iter(|range| {
            let first = sys.contact_unknowns[range.start].0;
            let last = range.clone().map(|c| sys.contact_unknowns[c].0 + sys.contact_unknowns[c].1 as usize).max().unwrap_or(first);
            let mut e = Mat::<f64>::zeros(lin.n, last - first);
            for j in first..last {
                e[(j, j - first)] = 1.0;
            }
            if last > first {
                lin.t(&mut e);
            }
            // Cov = G D Gᵀ with the rows of G = W_s K_s T: (Lᵀ g_a)·(Lᵀ g_b).
            let g: Vec<Vec<f64>> = (0..last - first)
                .map(|a| {
                    let mut ga = matvec(lin.ws_ks.as_ref(), col(&e, a));
                    lin.noise.apply_lt(&mut ga);
                    ga
                })
                .collect();
            range.clone().map(move |c| {
                let (f0, n) = sys.contact_unknowns[c];
                let mut cov = Mat3::zeros();
                for a in 0..n as usize {
                    for b in 0..n as usize {
                        let v: f64 = kappa2 * g[f0 + a - first].iter().zip(&g[f0 + b - first]).map(|(x, y)| x * y).sum::<f64>();
                        cov += sys.directions[f0 + a] * sys.directions[f0 + b].transpose() * v;
                    }
                }
                Vec3::new(cov[(0, 0)].max(0.0).sqrt(), cov[(1, 1)].max(0.0).sqrt(), cov[(2, 2)].max(0.0).sqrt())
            }).collect::<Vec<_>>()
        })
        .collect()
}

/// The standard deviation of every solved force component (N, per contact, Cartesian) for the
/// estimator of `params` on `sys`, with noise scale κ = `noise_scale` on the stated stds
/// (module docs: `Cov(x) = κ² T K_sᵀ W_s D W_s K_s T`, exact, `n` solves with one factor).
pub fn force_std(sys: &System, params: &SolveParams, noise_scale: f64) -> Result<Vec<Vec3>, SolveError> {
    let lin = Linear::new(sys, params)?;
    Ok(contact_std(&lin, sys, noise_scale * noise_scale))
}

#[cfg(test)]
mod tests {
    /// `Z` of the largest downdate (384 rows) at 60,000 unknowns is 184 MB: kept under an 8 GiB
    /// budget, refused under 512 MiB (a quarter: 128 MiB), always without a budget.
    #[test]
    fn a_downdate_whose_z_exceeds_a_quarter_of_the_budget_is_not_made() {
        assert!(super::downdate_fits(60_000, 384, Some(8 << 30)));
        assert!(!super::downdate_fits(60_000, 384, Some(512 << 20)));
        assert!(super::downdate_fits(60_000, 384, Some(4 * 60_000 * 384 * 8)), "exactly a quarter");
        assert!(!super::downdate_fits(60_000, 384, Some(4 * 60_000 * 384 * 8 - 1)));
        assert!(super::downdate_fits(usize::MAX, 384, None));
        assert!(!super::downdate_fits(usize::MAX, 384, Some(u64::MAX)), "no overflow");
    }

    use super::*;

    #[test]
    fn rule_description_names_threshold() {
        let s = FlagRule::ChiSquare { alpha: 1e-3 }.describe("x", true);
        assert!(s.contains("1e-3") && s.contains("iterated"), "{s}");
        let s = FlagRule::MedianMad { k_mad: 3.5 }.describe("x", false);
        assert!(s.contains("3.5") && s.contains("single pass"), "{s}");
    }

    /// A 3D packing with exact forces, 1 % noise, and `bad` grains corrupted by 30 stds.
    fn corrupted_packing(n: usize, bad: usize) -> (crate::synth::Synthetic, GrainStresses) {
        use crate::synth::{generate, perturb_stresses, Admissibility, Noise, NoiseStd, SynthParams};
        let p = SynthParams { dim: Dim::Three, n_grains: n, seed: 5, boundary_stress: Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, -1e5)), admissibility: Admissibility::Exact, ..Default::default() };
        let syn = generate(&p).expect("packing");
        let norms: Vec<f64> = syn.true_stress.iter().map(Stress::norm).filter(|v| *v > 0.0).collect();
        let sd = 0.01 * norms.iter().sum::<f64>() / norms.len() as f64;
        let q = SynthParams { noise: Some(Noise { std: NoiseStd::Absolute(sd) }), ..p };
        let mut st = perturb_stresses(&syn, &q, 6).expect("noise");
        let with_contacts: Vec<usize> = (0..n).filter(|&g| st.stress[g].is_some() && syn.true_stress[g].norm() > 0.0).collect();
        for k in 0..bad {
            let g = with_contacts[(k * 37 + 11) % with_contacts.len()];
            let s = st.stress[g].expect("measured");
            st.stress[g] = Some(Stress(s.0 + Mat3::from_diagonal(&Vec3::new(30.0 * sd, -30.0 * sd, 30.0 * sd))));
        }
        (syn, st)
    }

    /// The re-solves without the flagged grains' stress rows downdate the first factor
    /// (Woodbury) instead of factorising anew: the same operator, so the same flags and the same
    /// statistics, for both estimators and both ways of computing the leverages.
    #[test]
    fn downdated_re_solves_give_the_refactorised_answer() {
        let (syn, st) = corrupted_packing(150, 3);
        for method in [Method::LeastSquares, Method::Equilibrium] {
            let params = SolveParams { method, ..Default::default() };
            for leverage in [Leverage::Exact, Leverage::Sampled { samples: 64, seed: 3 }] {
                // The force std (one solve per unknown) in one case only: the test's cost.
                let force_std = method == Method::Equilibrium && matches!(leverage, Leverage::Sampled { .. });
                let opts = FlagOptions { leverage, force_std, ..Default::default() };
                let down = fit_and_flag_with(&syn.fabric, &st, &params, &opts, MAX_DOWNDATE_ROWS, &FactorCache::new()).expect("downdated");
                let fresh = fit_and_flag_with(&syn.fabric, &st, &params, &opts, 0, &FactorCache::new()).expect("refactorised");
                assert!(down.iterations >= 2 && !down.flagged().is_empty(), "{method}: {:?}", down.flagged_per_iteration);
                assert_eq!(down.flagged_per_iteration, fresh.flagged_per_iteration, "{method} {leverage:?}");
                assert_eq!(down.flagged(), fresh.flagged());
                assert_eq!(down.solution.x, fresh.solution.x, "the solve itself does not use the factor");
                let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-300);
                // The sampled blocks of the equilibrium estimator use the rough `T`, good to ~1e-5
                // either way (far below the 1/√s sampling error); everything else to working accuracy.
                let tol = if matches!((method, leverage), (Method::Equilibrium, Leverage::Sampled { .. })) { 1e-4 } else { 1e-7 };
                for (g, (a, b)) in down.grains.iter().zip(&fresh.grains).enumerate() {
                    assert_eq!(a.dof, b.dof, "grain {g}");
                    if let (Some(x), Some(y)) = (a.chi2, b.chi2) {
                        assert!(rel(x, y) < tol, "{method} {leverage:?} grain {g}: χ² {x} against {y}");
                    }
                    assert_eq!(a.influence.is_some(), b.influence.is_some());
                    if let (Some(x), Some(y)) = (a.influence, b.influence) {
                        assert!((x - y).norm() <= 1e-7 * y.norm(), "grain {g}: influence {x} against {y}");
                    }
                }
                let (Some(fa), Some(fb)) = (down.force_std, fresh.force_std) else {
                    assert!(!force_std);
                    continue;
                };
                let largest = fb.iter().map(|v| v.norm()).fold(0.0, f64::max);
                for (a, b) in fa.iter().zip(&fb) {
                    assert!((a - b).norm() <= 1e-7 * largest, "force std {a} against {b} (largest {largest:e})");
                }
            }
        }
    }

    /// A least-squares re-solve by downdate takes its simulated residuals from the first solve's,
    /// `ρ' = ρ₀ + W_s K_s Z S⁻¹ ρ₀[R]`, without a solve: the same `Ĉ_G` as solving the re-solve's
    /// own system with the same draws restricted to its rows. The correction matters: the first
    /// solve's `Ĉ_G` of the removed grains' neighbours is not the re-solve's.
    #[test]
    fn downdated_sampled_residuals_equal_a_solve_with_the_same_draws() {
        let (syn, st) = corrupted_packing(200, 0);
        let ng = syn.fabric.grains.len();
        let drop: Vec<usize> = (0..ng).filter(|&g| st.stress[g].is_some() && g % 23 == 4).take(4).collect();
        let mut st2 = st.clone();
        for &g in &drop {
            st2.stress[g] = None;
        }
        for method in [Method::LeastSquares, Method::Equilibrium] {
            let params = SolveParams { method, ..Default::default() };
            let full = assemble(&syn.fabric, &st, &AssembleParams::default());
            let first = Linear::new(&full, &params).expect("factor");
            let own_of = |sys: &System, lin: &Linear| -> Vec<Vec<usize>> { stress_rows(sys, ng).iter().map(|r| r.iter().map(|&i| lin.s_pos[i]).collect()).collect() };
            let mut noise = SampledNoise::new(&full, &first, 96, 11);
            let identity: Vec<usize> = (0..first.noise.d.len()).collect();
            let none: Vec<Vec<RemovedRow<'_>>> = (0..ng).map(|_| Vec::new()).collect();
            let out = sampled_covariances(&first, &own_of(&full, &first), &none, &noise, &identity, true);
            let before = out.present;
            noise.rho0 = out.rho0;
            let sys = assemble(&syn.fabric, &st2, &AssembleParams { force_scale: Some(full.force_scale), weight_std: full.weight_std });
            let (csr, w) = (Csr::from_csc(full.k.as_ref()), row_weights(&full, params.weighting));
            let removed = removed_rows(&csr, &stress_rows(&full, ng), &w, drop.iter().copied());
            let down = Linear::downdated(&sys, &params, &first.base().expect("own factor"), &removed).expect("downdate");
            let to_full = noise.positions_of(&sys, &down).expect("the re-solve's rows are the first's");
            assert_eq!(to_full.len() + 6 * drop.len(), identity.len());
            let own = own_of(&sys, &down);
            // The removed grains' rows as columns of U (6 per grain, in order), weight ratio 1.
            let full_rows = stress_rows(&full, ng);
            let removed_own: Vec<Vec<(usize, f64)>> = (0..ng).map(|g| drop.iter().position(|&d| d == g).map_or_else(Vec::new, |k| (6 * k..6 * k + 6).map(|c| (c, 1.0)).collect())).collect();
            let reused = sampled_covariances_downdated(&down, &own, &removed_own, &noise, &to_full, &full);
            if method == Method::Equilibrium {
                assert!(reused.is_none(), "the penalty operator's T is not A⁻¹: it solves");
                continue;
            }
            let (reused, reused_removed) = reused.expect("a least-squares downdate");
            // The general path: the same draws, solved, the removed grains' predictions included.
            let removed_general: Vec<Vec<RemovedRow<'_>>> = (0..ng)
                .map(|g| match drop.iter().position(|&d| d == g) {
                    Some(k_d) => full_rows[g].iter().enumerate().map(|(a, &i)| RemovedRow { full_pos: first.s_pos[i], w: 1.0, k: &removed.cols[6 * k_d + a], ratio: 1.0 }).collect(),
                    None => Vec::new(),
                })
                .collect();
            let general = sampled_covariances(&down, &own, &removed_general, &noise, &to_full, false);
            let solved = general.present;
            let mut moved = 0.0f64;
            for g in (0..ng).filter(|&g| !own[g].is_empty()) {
                let scale = solved[g].amax();
                let diff = (&reused[g] - &solved[g]).amax() / scale;
                assert!(diff < 1e-9, "grain {g}: reused Ĉ_G off by {diff:e}");
                moved = moved.max((&before[g] - &solved[g]).amax() / scale);
            }
            assert!(moved > 1e-2, "the removals change some grain's Ĉ_G (by {moved:e})");
            // A removed grain's prediction residuals e_G − U_Gᵀ x' of the same draws, solved.
            let mut direct: Vec<DMatrix<f64>> = drop.iter().map(|_| DMatrix::zeros(6, 6)).collect();
            for blk in 0..noise.samples.div_ceil(BLOCK) {
                let k = BLOCK.min(noise.samples - blk * BLOCK);
                let z = standard_draws(noise.m_s, k, noise.seed, blk);
                for j in 0..k {
                    let mut e_full = z.col_as_slice(j).to_vec();
                    first.noise.apply_l(&mut e_full);
                    let mut e: Vec<f64> = to_full.iter().map(|&p| z.col_as_slice(j)[p]).collect();
                    down.noise.apply_l(&mut e);
                    for (a, &p) in e.iter().zip(&to_full) {
                        assert!((a - e_full[p]).abs() <= 1e-12 * e_full[p].abs().max(1.0), "the re-solve's draws are the first's restricted");
                    }
                    let mut xv = Mat::<f64>::zeros(down.n, 1);
                    xv.col_as_slice_mut(0).copy_from_slice(&matvec_t(down.ws_ks.as_ref(), &e));
                    down.t_rough(&mut xv);
                    for (k_d, &g) in drop.iter().enumerate() {
                        let rho: Vec<f64> = full_rows[g].iter().enumerate().map(|(a, &i)| e_full[first.s_pos[i]] - dot_sparse(&removed.cols[6 * k_d + a], xv.col_as_slice(0))).collect();
                        for a in 0..6 {
                            for b in 0..6 {
                                direct[k_d][(a, b)] += rho[a] * rho[b] / noise.samples as f64;
                            }
                        }
                    }
                }
            }
            for (k_d, &g) in drop.iter().enumerate() {
                for (what, got) in [("reused", &reused_removed[g]), ("solved", &general.removed[g])] {
                    let diff = (got - &direct[k_d]).amax() / direct[k_d].amax();
                    assert!(diff < 1e-9, "removed grain {g}: {what} Ĉ_G of its prediction off by {diff:e}");
                }
            }
        }
    }

    /// `T` by the downdate equals `T` of a new factorisation of the reduced system, column by
    /// column; a downdate that leaves forces undetermined is refused, as a new factorisation is.
    #[test]
    fn downdate_applies_the_reduced_operator() {
        let (syn, st) = corrupted_packing(200, 0);
        let ng = syn.fabric.grains.len();
        for method in [Method::LeastSquares, Method::Equilibrium] {
            let params = SolveParams { method, ..Default::default() };
            let full = assemble(&syn.fabric, &st, &AssembleParams::default());
            let first = Linear::new(&full, &params).expect("factor");
            let drop: Vec<usize> = (0..ng).filter(|&g| st.stress[g].is_some() && g % 17 == 3).take(5).collect();
            let mut st2 = st.clone();
            for &g in &drop {
                st2.stress[g] = None;
            }
            let sys = assemble(&syn.fabric, &st2, &AssembleParams { force_scale: Some(full.force_scale), weight_std: full.weight_std });
            let (csr, w) = (Csr::from_csc(full.k.as_ref()), row_weights(&full, params.weighting));
            let rows = stress_rows(&full, ng);
            let removed = removed_rows(&csr, &rows, &w, drop.iter().copied());
            assert_eq!(removed.cols.len(), 6 * drop.len());
            let down = Linear::downdated(&sys, &params, &first.base().expect("own factor"), &removed).expect("downdate");
            let fresh = Linear::new(&sys, &params).expect("factor");
            let n = sys.unknowns.len();
            let v = Mat::<f64>::from_fn(n, 3, |i, j| ((i * 7 + j * 13) % 11) as f64 - 5.0);
            let (mut a, mut b) = (v.clone(), v.clone());
            down.t(&mut a);
            fresh.t(&mut b);
            let diff = (&a - &b).norm_l2() / b.norm_l2();
            assert!(diff < 1e-9, "{method}: downdated T differs by {diff:e}");
            // The rough `T` (no refinement) of the downdate is as close to the refined one as a new
            // factor's rough `T` is.
            let (mut a, mut c) = (v.clone(), v);
            down.t_rough(&mut a);
            fresh.t_rough(&mut c);
            let (ea, ec) = ((&a - &b).norm_l2() / b.norm_l2(), (&c - &b).norm_l2() / b.norm_l2());
            eprintln!("{method}: rough T off by {ea:e} (downdate), {ec:e} (new factor)");
            assert!(ea < 1e-7_f64.max(10.0 * ec), "{method}: downdated rough T off by {ea:e}, a new factor's by {ec:e}");
        }
        // Without any stress row the balance rows alone leave most forces undetermined: the
        // downdate finds leverages of 1 and refuses, as a new factorisation does.
        let params = SolveParams { method: Method::LeastSquares, ..Default::default() };
        let full = assemble(&syn.fabric, &st, &AssembleParams::default());
        let first = Linear::new(&full, &params).expect("factor");
        let none = GrainStresses { stress: vec![None; ng], std: st.std.clone(), noise_shape: st.noise_shape.clone() };
        let sys = assemble(&syn.fabric, &none, &AssembleParams { force_scale: Some(full.force_scale), weight_std: full.weight_std });
        let (csr, w) = (Csr::from_csc(full.k.as_ref()), row_weights(&full, params.weighting));
        let removed = removed_rows(&csr, &stress_rows(&full, ng), &w, 0..ng);
        assert!(matches!(Linear::downdated(&sys, &params, &first.base().expect("own factor"), &removed), Err(SolveError::RankDeficient { .. })));
        assert!(matches!(Linear::new(&sys, &params), Err(SolveError::RankDeficient { .. })));
    }

    #[test]
    fn a_flagged_grain_is_reinstated_only_well_inside_the_threshold() {
        // χ²_6 at three levels: beyond the threshold (p < α), between it and the reinstating
        // level (α < p < 3α), and inside both; grains 0–2 present, 3–5 flagged, no neighbours.
        let alpha = 1e-3;
        let (q, q_keep) = (chi2_quantile(6.0, 1.0 - alpha), chi2_quantile(6.0, 1.0 - REINSTATE_ALPHA_FACTOR * alpha));
        assert!(q_keep < q);
        let levels = [q * 1.01, 0.5 * (q + q_keep), q_keep * 0.99];
        let stats: Vec<Option<GrainStat>> = levels.iter().chain(&levels).map(|&c| Some(GrainStat { chi2_raw: c, dof: 6, influence: None })).collect();
        let (exceed, score, keep) = apply_rule(&FlagRule::ChiSquare { alpha }, &stats, 1.0);
        assert_eq!(exceed, [true, false, false, true, false, false]);
        assert_eq!(keep, [true, true, false, true, true, false]);
        let flagged = [false, false, false, true, true, true];
        let next = next_flags(&flagged, &exceed, &keep, &score, &vec![Vec::new(); 6]);
        // Present grains are flagged at α; flagged ones stay while beyond 3α.
        assert_eq!(next, [true, false, false, true, true, false]);
        // The scale divides χ²: at κ² = 2 only the first level's double is beyond.
        let doubled: Vec<Option<GrainStat>> = levels.iter().map(|&c| Some(GrainStat { chi2_raw: 2.0 * c, dof: 6, influence: None })).collect();
        assert_eq!(apply_rule(&FlagRule::ChiSquare { alpha }, &doubled, 2.0).0, [true, false, false]);
        // The median/MAD rule keeps a flagged grain down to one robust std below its threshold.
        let (ex, _, kp) = apply_rule(&FlagRule::MedianMad { k_mad: 0.5 }, &stats, 1.0);
        assert_eq!(ex, [true, false, false, true, false, false]);
        assert_eq!(kp, [true, true, false, true, true, false]);
    }

    #[test]
    fn wilson_hilferty_is_near_normal_quantiles() {
        // The 0.999 quantile of χ²_6 maps to ≈ z = 3.09.
        let z = wilson_hilferty(chi2_quantile(6.0, 0.999), 6);
        assert!((z - 3.090).abs() < 0.05, "{z}");
    }
}

#[cfg(test)]
mod correlated_noise {
    use super::*;
    use crate::constitutive::Material;
    use crate::synth::{generate, Admissibility, SynthParams};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    /// Stresses from strains have correlated, unequal component errors (an isotropic glass:
    /// `Cov(σ) ∝ M Mᵀ` has one eigenvalue, the hydrostatic one, 4.7× the other five). With the
    /// noise's shape the exact χ² of every grain is χ²-distributed: `z = (χ² − dof)/√(2 dof)` has
    /// mean 0 and variance 1 over grains and draws. Taking the components as independent with
    /// their RMS std (the fit before session 19) misstates the residual covariance: here the mean
    /// of `z` is −0.26 to −0.29. (On quartz campaigns the same error doubled the fraction of good
    /// grains with p < 1e-3: docs/diagnostics.md.)
    #[test]
    fn correlated_stress_noise_gives_a_calibrated_chi2_with_its_shape() {
        let p = SynthParams {
            dim: Dim::Three,
            n_grains: 60,
            seed: 7,
            boundary_stress: Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, -1e5)),
            admissibility: Admissibility::Exact,
            ..Default::default()
        };
        let syn = generate(&p).expect("packing");
        let n = syn.fabric.grains.len();
        let cov = Material::preset("glass").unwrap().stress_noise_covariance(None, &Mat3::identity()).unwrap();
        let mean = cov.trace() / 6.0;
        let l = cov.cholesky().expect("positive definite").l();
        let norms: Vec<f64> = syn.true_stress.iter().map(Stress::norm).filter(|v| *v > 0.0).collect();
        let sd = 0.01 * norms.iter().sum::<f64>() / norms.len() as f64;
        let strain_sd = sd / mean.sqrt();
        let opts = FlagOptions { flag: false, force_std: false, leverage: Leverage::Exact, ..FlagOptions::default() };
        let (mut with, mut without) = (Vec::new(), Vec::new());
        for draw in 0..60u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + draw);
            let mut st = GrainStresses::none(n);
            for g in 0..n {
                let z = nalgebra::Vector6::from_fn(|_, _| StandardNormal.sample(&mut rng));
                let e = l * z * strain_sd;
                let v = syn.true_stress[g].voigt();
                st.stress[g] = Some(Stress::from_voigt(std::array::from_fn(|k| v[k] + e[k])));
                st.std[g] = Some(sd);
                st.noise_shape[g] = Some(Box::new(cov / mean));
            }
            let shaped = fit_and_flag(&syn.fabric, &st, &SolveParams::default(), &opts).unwrap();
            st.noise_shape = vec![None; n];
            let plain = fit_and_flag(&syn.fabric, &st, &SolveParams::default(), &opts).unwrap();
            for (out, zs) in [(&shaped, &mut with), (&plain, &mut without)] {
                for gf in &out.grains {
                    if let (Some(c), d) = (gf.chi2, gf.dof) {
                        if d > 0 {
                            zs.push((c - d as f64) / (2.0 * d as f64).sqrt());
                        }
                    }
                }
            }
        }
        let mean_var = |z: &[f64]| {
            let m = z.iter().sum::<f64>() / z.len() as f64;
            (m, z.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (z.len() - 1) as f64)
        };
        let ((mw, vw), (mo, vo)) = (mean_var(&with), mean_var(&without));
        eprintln!("z: with the shape mean {mw:.3} variance {vw:.3}; without mean {mo:.3} variance {vo:.3}; {} values", with.len());
        assert!(with.len() > 3000, "{} grains tested", with.len());
        assert!(mw.abs() < 0.15 && (0.8..1.2).contains(&vw), "with the shape: z has mean {mw}, variance {vw}");
        assert!(mo < -0.2, "without it: z has mean {mo}, variance {vo}");
    }
}
