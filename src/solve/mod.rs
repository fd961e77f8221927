//! Solvers for the GEM system `K f = b` (Eq. 9).
//!
//! Three estimators (METHOD.md), all on the scaled system of [`crate::assemble`]:
//! - [`Method::LeastSquares`]: `min ‖W(K x − b)‖²`, by sparse QR ([`Backend::Qr`], the reference)
//!   or by the Cholesky factor of the normal matrix with iterative refinement
//!   ([`Backend::Normal`], faster); `W` is the identity, or from the measurement uncertainties.
//! - [`Method::Equilibrium`]: `min ‖W_s(K_s x − b_s)‖²` over the measured rows (stresses, known
//!   boundary totals) subject to every grain's force and moment balance exactly, `K_e x = 0`, by a
//!   regularised KKT factorisation with iterative refinement.
//! - [`Method::Conic`]: the same, plus no tension (`f_n ≥ 0`) and Coulomb friction
//!   `|f_t| ≤ μ f_n` as exact second-order cones, with `clarabel`; optional Tikhonov term.
//!
//! Before any of them, [`analyse`] checks the column rank of `K` (Sect. 3: the solution is unique
//! iff K has full column rank) and estimates its condition number; if columns are dependent it
//! names the contacts that span the null space instead of returning garbage. [`dense`] is the
//! dense SVD path of the paper (Remark 6), for small systems and cross-checks.

pub mod admm;
pub mod consensus;
pub mod conic;
pub mod dense;
pub mod iterative;
pub mod matfree;
pub mod ordering;
pub mod polish;
pub mod progress;
pub mod reuse;
pub mod sparse;

use std::fmt;

use faer::sparse::linalg::solvers::{Qr, SymbolicQr};
use faer::linalg::solvers::SolveLstsqCore;
use faer::Mat;

use crate::assemble::{RowKind, System};
use crate::fabric::Fabric;
use crate::tensor::Vec3;
use sparse::{matvec, matvec_t, norm, normal_upper, select_rows, Factor};

/// Which estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// Least squares on all rows.
    LeastSquares,
    /// Least squares on the stress rows subject to exact equilibrium.
    Equilibrium,
    /// Exact equilibrium, no tension, and Coulomb friction with coefficient `friction`
    /// (`None`: no-tension only; `Some(0.0)`: frictionless, normal forces only).
    Conic {
        /// Coulomb coefficient μ.
        friction: Option<f64>,
    },
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Method::LeastSquares => f.write_str("lsq"),
            Method::Equilibrium => f.write_str("equilibrium"),
            Method::Conic { friction: Some(mu) } => write!(f, "conic (mu = {mu})"),
            Method::Conic { friction: None } => f.write_str("conic (no tension)"),
        }
    }
}

/// Linear-algebra backend of the least-squares solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// [`Backend::Normal`] up to [`AUTO_ITERATIVE_UNKNOWNS`] unknowns, [`Backend::Iterative`]
    /// beyond (where the factor's fill makes the direct path 10× slower at 10⁴ grains), and also
    /// where the normal factor would exceed [`sparse::memory_budget`].
    Auto,
    /// Sparse QR of `W K` (faer): the reference answer.
    Qr,
    /// Cholesky of `KᵀW²K` with iterative refinement on `K` (corrected semi-normal equations).
    Normal,
    /// Dense SVD (small systems only).
    DenseSvd,
    /// CGLS ([`iterative`], no preconditioner by default), stopped at 1e-3 of the
    /// noise-induced uncertainty where the rows have a measured std, else at
    /// `‖e‖_H ≤ 1e-12 ‖Wb‖`; no factorisation anywhere: the rank check is [`analyse_local`].
    Iterative,
}

/// [`Backend::Auto`] switches to the iterative solve above this many unknowns (≈ 6,000 grains in
/// 3D).
pub const AUTO_ITERATIVE_UNKNOWNS: usize = 60_000;

/// Solver of the conic estimator ([`Method::Conic`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConicSolver {
    /// [`ConicSolver::Clarabel`] up to [`AUTO_ADMM_UNKNOWNS`] unknowns, [`ConicSolver::Admm`]
    /// beyond (where the interior-point factorisations take minutes), and where clarabel's KKT
    /// factor would exceed the memory budget ([`conic::kkt_within_budget`]).
    Auto,
    /// Interior point (`clarabel`, [`conic`]): the reference answer, to 1e-11.
    Clarabel,
    /// Operator splitting without factorisation: ADMM over grains ([`consensus`], to 1e-8
    /// relative residuals) where every cone is closed-form in its contact's unknowns, else the
    /// projector ADMM ([`admm`], CG x-updates, to 1e-7); the rank check is [`analyse_local`].
    Admm,
}

/// [`ConicSolver::Auto`] switches to ADMM above this many unknowns (≈ 2,000 grains in 3D).
pub const AUTO_ADMM_UNKNOWNS: usize = 20_000;

/// How rows are weighted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Weighting {
    /// All scaled rows weigh 1.
    Unit,
    /// Stress rows weigh `1/std` (scaled units) where the grain has a `std`; rows without one
    /// (equilibrium rows, unmeasured std) weigh as the median measured row, so that equilibrium
    /// is trusted as much as a typical measurement.
    Measurement,
}

/// Solver options (Params of the Params/Info/Error triple).
#[derive(Debug, Clone, Copy)]
pub struct SolveParams {
    /// The estimator.
    pub method: Method,
    /// Least-squares backend.
    pub backend: Backend,
    /// Row weights.
    pub weighting: Weighting,
    /// Tikhonov weight τ on `‖x‖²` (scaled units), conic solve only.
    pub tikhonov: f64,
    /// Condition number of K above which the columns are treated as dependent.
    pub rank_condition_limit: f64,
    /// Skip the rank analysis (when the caller has done it on the same fabric).
    pub skip_analysis: bool,
    /// Solver of the conic estimator.
    pub conic_solver: ConicSolver,
}

impl Default for SolveParams {
    fn default() -> Self {
        SolveParams {
            method: Method::LeastSquares,
            backend: Backend::Auto,
            weighting: Weighting::Measurement,
            tikhonov: 0.0,
            rank_condition_limit: 1e8,
            skip_analysis: false,
            conic_solver: ConicSolver::Auto,
        }
    }
}

/// The result of the rank analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct RankReport {
    /// Numerical column rank of K (equal to the number of unknowns when full).
    pub rank: usize,
    /// Whether K has full column rank.
    pub full_rank: bool,
    /// Estimate of the 2-norm condition number of the (scaled, weighted) K.
    pub condition: f64,
    /// Contacts (dense indices) that take part in the null space of K: their forces are not
    /// determined by the data.
    pub undetermined: Vec<usize>,
    /// The check was local ([`analyse_local`], the iterative backend): `full_rank` then means
    /// that no set of one grain's contacts is dependent, and `condition` is a lower bound.
    pub local: bool,
}

/// What a solve did (the Info of the triple).
#[derive(Debug, Clone)]
pub struct Solution {
    /// Contact forces (N, on `grain_a`), one per contact, prescribed ones included.
    pub forces: Vec<Vec3>,
    /// Scaled unknowns.
    pub x: Vec<f64>,
    /// The rank analysis (if run).
    pub rank: Option<RankReport>,
    /// `‖W(Kx − b)‖ / ‖W b‖` over all rows.
    pub relative_residual: f64,
    /// Largest |K_e x − b_e| (scaled) over the equilibrium rows: ~1e-15 for exact-equilibrium
    /// methods.
    pub equilibrium_residual: f64,
    /// Iterations (refinement steps, or interior-point iterations).
    pub iterations: usize,
    /// Status of the conic solver, if used.
    pub conic_status: Option<String>,
    /// The estimator used.
    pub method: Method,
}

/// Why a solve failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum SolveError {
    /// The columns of K are dependent: some forces are not determined by the data.
    #[error("the system is rank deficient (rank {rank} of {unknowns} unknowns, condition ≈ {condition:.2e}): the forces of {n} contact(s) are not determined by the data: {list}. Add measurements (stress of a neighbouring grain, a known boundary force) or remove these contacts.", n = undetermined.len(), list = described.join(", "))]
    RankDeficient {
        /// Numerical rank.
        rank: usize,
        /// Whether the rank was found by the local (per grain) check rather than a factorisation.
        local: bool,
        /// Number of unknowns.
        unknowns: usize,
        /// Condition estimate.
        condition: f64,
        /// Dense contact indices.
        undetermined: Vec<usize>,
        /// Human-readable descriptions ("contact 17 (grain 412 – grain 977)").
        described: Vec<String>,
    },
    /// More unknowns than equations: the system cannot have a unique solution.
    #[error("{unknowns} unknowns but only {equations} equations: the data cannot determine every force ({}); measure more grains' stresses or prescribe some forces", if ratio > bound { format!("N_c/N_p = {ratio:.2} exceeds the bound N_sd + 1 = {bound}") } else { format!("N_c/N_p = {ratio:.2} is within the bound N_sd + 1 = {bound} only where every grain's stress is measured: grains without a stress have their balance rows alone") })]
    Underdetermined {
        /// Unknowns.
        unknowns: usize,
        /// Equations.
        equations: usize,
        /// N_c / N_p.
        ratio: f64,
        /// N_sd + 1.
        bound: f64,
    },
    /// The system has no unknowns (every force prescribed, or no contacts).
    #[error("the system has no unknowns (no contacts, or every force is prescribed)")]
    Empty,
    /// The conic solver did not converge or found the problem infeasible.
    #[error("the conic solve did not succeed: {status}{hint}")]
    Conic {
        /// Clarabel's status.
        status: String,
        /// What it may mean.
        hint: String,
    },
    /// A method needs contact normals that some contacts lack.
    #[error("the {method} solve needs contact normals, but {n} contact(s) have none (first: {first}); give nx,ny(,nz) in contacts.csv")]
    MissingNormals {
        /// The method.
        method: String,
        /// How many lack one.
        n: usize,
        /// The first.
        first: String,
    },
    /// A regularised factorisation still met a zero pivot (a degenerate system).
    #[error("the {what} factorisation met a zero pivot ({pivot} in its ordering) despite its regularisation: the system is degenerate; check for zero-volume grains, coincident contacts or extreme magnitudes, or use --method lsq")]
    Singular {
        /// Which factorisation.
        what: &'static str,
        /// The pivot, in the factor's ordering.
        pivot: usize,
    },
    /// The solve gave NaN or infinite forces or residuals.
    #[error("the {method} solve gave non-finite forces or residuals (a numerical fault): check the input magnitudes and units, or try another --method or --backend")]
    NonFiniteSolution {
        /// The method.
        method: String,
    },
    /// The system contains NaN or infinite values (input beyond the range of f64 after scaling).
    #[error("the assembled system has non-finite values (row {row}: {what}): check the input magnitudes and units there")]
    NonFinite {
        /// The first non-finite row.
        row: usize,
        /// Whose equation it is ("grain 12's stress equation, xx").
        what: String,
    },
    /// A sparse factor (Cholesky, or `LDLᵀ` of a KKT system) would not fit in the memory there is
    /// ([`sparse::memory_budget`]).
    #[error("the {what} needs a sparse factor of {} for {unknowns} unknowns, more than the {} it may use ({source_of_budget}); {hint}", sparse::human_bytes(*need_bytes), sparse::human_bytes(*budget_bytes))]
    FactorTooLarge {
        /// What needed it.
        what: &'static str,
        /// Unknowns.
        unknowns: usize,
        /// Factor and workspace, bytes.
        need_bytes: u64,
        /// The budget, bytes.
        budget_bytes: u64,
        /// Where the budget came from.
        source_of_budget: String,
        /// What to do.
        hint: &'static str,
    },
    /// The dense path was asked for a system too large for it.
    #[error("the dense SVD path is for small systems ({unknowns} unknowns > {limit}); use the sparse backends")]
    TooLargeForDense {
        /// Unknowns.
        unknowns: usize,
        /// Limit.
        limit: usize,
    },
    /// The dense SVD's iteration did not converge.
    #[error("the dense SVD of the {rows} × {unknowns} system did not converge; use --backend qr or --backend normal")]
    DenseSvdFailed {
        /// Rows.
        rows: usize,
        /// Unknowns.
        unknowns: usize,
    },
}

/// The row weights of `weighting` (scaled units).
pub fn row_weights(sys: &System, weighting: Weighting) -> Vec<f64> {
    match weighting {
        Weighting::Unit => vec![1.0; sys.rows.len()],
        Weighting::Measurement => {
            let Some(med) = sys.weight_std else {
                return vec![1.0; sys.rows.len()];
            };
            // Normalised so that a row of std `weight_std` (the median measured row unless the
            // assembly fixed it) weighs 1.
            sys.row_std.iter().map(|s| med / s.unwrap_or(med)).collect()
        }
    }
}

/// The weighted matrix `W K` with the Cholesky factor of `KᵀW²K`: made once per fabric and
/// weighting, and reused by the rank analysis, the least-squares solve and every re-solve with new
/// stresses on the same fabric (only `b` changes).
pub struct NormalSystem {
    /// `W K`.
    pub kw: faer::sparse::SparseColMat<usize, f64>,
    /// The row weights `W`.
    pub w: Vec<f64>,
    /// `LLᵀ = KᵀW²K`, or why there is none: the pivot where it broke down (dependent columns),
    /// or its size over the memory budget.
    pub factor: Result<std::sync::Arc<Factor>, sparse::FactorError>,
}

impl NormalSystem {
    /// Forms `W K` and factorises its normal matrix, in the order of [`Factor::llt_best`] (AMD or
    /// the system's nested dissection, [`System::fill_permutation`]: the smaller factor).
    pub fn new(sys: &System, w: &[f64]) -> NormalSystem {
        let perm = sys.fill_permutation();
        Self::formed(sys, w, |h| Factor::llt_best(h, Some(&perm)).map(std::sync::Arc::new))
    }

    /// As [`NormalSystem::new`], the factor taken from (or put into) `cache`: shared with an
    /// earlier solve of the same `KᵀW²K`, or made on its symbolic analysis if only the pattern is
    /// the same ([`reuse::FactorCache::llt`]).
    pub fn cached(sys: &System, w: &[f64], cache: &reuse::FactorCache) -> NormalSystem {
        let perm = sys.fill_permutation();
        Self::formed(sys, w, |h| cache.llt_ordered(h, Some(&perm)))
    }

    /// `W K`, and `factorise` of the upper triangle of `KᵀW²K`.
    fn formed(sys: &System, w: &[f64], factorise: impl FnOnce(faer::sparse::SparseColMatRef<'_, usize, f64>) -> Result<std::sync::Arc<Factor>, sparse::FactorError>) -> NormalSystem {
        let kw = weighted(sys, w);
        let h = normal_upper(kw.as_ref(), None, 0.0);
        let factor = factorise(h.as_ref());
        NormalSystem { kw, w: w.to_vec(), factor }
    }

    /// Least squares for the right-hand side `b` (scaled), by the factor with iterative
    /// refinement of the residual on `W K` itself (corrected semi-normal equations). Fails only if
    /// the factor was refused for its size ([`SolveError::FactorTooLarge`]).
    pub fn solve(&self, b: &[f64]) -> Result<(Vec<f64>, usize), SolveError> {
        let kw = &self.kw;
        let shifted;
        let f = match &self.factor {
            Ok(f) => &**f,
            Err(e @ sparse::FactorError::TooLarge { .. }) => return Err(factor_too_large(e, "least-squares solve by Cholesky (--backend normal)", kw.ncols(), NORMAL_HINT)),
            Err(sparse::FactorError::NotPositive { .. }) => {
                // Only reachable when the rank analysis was skipped on a deficient system: a tiny
                // shift gives a minimum-norm-like answer rather than a crash. Same pattern, same
                // size as the factor that broke down, so within the budget.
                let scale = power_iteration(kw, 10).max(f64::MIN_POSITIVE);
                shifted = Factor::llt(normal_upper(kw.as_ref(), None, 1e-12 * scale).as_ref()).map_err(|e| factor_too_large(&e, "least-squares solve by Cholesky (--backend normal)", kw.ncols(), NORMAL_HINT))?;
                &shifted
            }
        };
        let bw: Vec<f64> = b.iter().zip(&self.w).map(|(b, w)| b * w).collect();
        let mut x = matvec_t(kw.as_ref(), &bw);
        f.solve_in_place(&mut x);
        let mut it = 0;
        let mut last = f64::INFINITY;
        for _ in 0..4 {
            let kx = matvec(kw.as_ref(), &x);
            let r: Vec<f64> = bw.iter().zip(&kx).map(|(b, a)| b - a).collect();
            let mut dx = matvec_t(kw.as_ref(), &r);
            f.solve_in_place(&mut dx);
            let step = norm(&dx);
            x.iter_mut().zip(&dx).for_each(|(a, d)| *a += d);
            it += 1;
            if step <= 1e-15 * norm(&x) || step >= last {
                break;
            }
            last = step;
        }
        Ok((x, it))
    }
}

/// What to do when the normal backend's factor is over the budget.
const NORMAL_HINT: &str = "use --backend iterative (CGLS, no factor), or run on a machine with more memory";

/// [`SolveError::FactorTooLarge`] from a factor refused for its size (a breakdown becomes
/// [`SolveError::Singular`]).
pub(super) fn factor_too_large(e: &sparse::FactorError, what: &'static str, unknowns: usize, hint: &'static str) -> SolveError {
    match e {
        sparse::FactorError::TooLarge { need, budget, source } => SolveError::FactorTooLarge { what, unknowns, need_bytes: *need, budget_bytes: *budget, source_of_budget: source.clone(), hint },
        sparse::FactorError::NotPositive { pivot } => SolveError::Singular { what, pivot: *pivot },
    }
}

/// Rank and condition of the weighted K: Cholesky of `KᵀW²K`, inverse and power iteration for
/// the extreme eigenvalues, and, if the columns are dependent, subspace iteration for the null
/// space (the contacts it touches are reported).
pub fn analyse(sys: &System, w: &[f64], limit: f64) -> RankReport {
    analyse_normal(sys, &NormalSystem::new(sys, w), limit)
}

/// [`analyse`] on an already factorised [`NormalSystem`].
pub fn analyse_normal(sys: &System, ns: &NormalSystem, limit: f64) -> RankReport {
    let n = sys.unknowns.len();
    if n == 0 {
        return RankReport { rank: 0, full_rank: true, condition: 1.0, undetermined: vec![], local: false };
    }
    let kw = &ns.kw;
    // No factor for its size: the local analysis of the iterative path needs none.
    if matches!(ns.factor, Err(sparse::FactorError::TooLarge { .. })) {
        return analyse_local(sys, &ns.w, limit);
    }
    let lmax = power_iteration(kw, 30);
    let cond = match &ns.factor {
        Ok(f) => {
            let lmin = 1.0 / inverse_iteration(f, n, 12);
            (lmax / lmin.max(f64::MIN_POSITIVE)).sqrt()
        }
        Err(_) => f64::INFINITY,
    };
    if cond <= limit {
        return RankReport { rank: n, full_rank: true, condition: cond, undetermined: vec![], local: false };
    }
    // Null space: subspace iteration with (H + ε λmax I)⁻¹; a positive shift makes the normal
    // matrix definite, so only the budget can refuse it.
    let shifted = normal_upper(kw.as_ref(), None, 1e-10 * lmax);
    let Ok(f) = Factor::llt_best(shifted.as_ref(), Some(&sys.fill_permutation())) else {
        return analyse_local(sys, &ns.w, limit);
    };
    let k = n.min(12);
    let mut v: Vec<Vec<f64>> = (0..k).map(|i| start_vector(n, i as u64 + 1)).collect();
    for _ in 0..25 {
        for vi in v.iter_mut() {
            f.solve_in_place(vi);
        }
        orthonormalise(&mut v);
    }
    // Rayleigh–Ritz on the subspace.
    let kv: Vec<Vec<f64>> = v.iter().map(|vi| matvec(kw.as_ref(), vi)).collect();
    let mut g = nalgebra::DMatrix::<f64>::zeros(k, k);
    for i in 0..k {
        for j in 0..k {
            g[(i, j)] = kv[i].iter().zip(&kv[j]).map(|(a, b)| a * b).sum();
        }
    }
    let eig = nalgebra::SymmetricEigen::new(g);
    let thresh = lmax / (limit * limit);
    let mut undetermined = std::collections::BTreeSet::new();
    let mut nullity = 0;
    for (e, &lam) in eig.eigenvalues.iter().enumerate() {
        if lam > thresh {
            continue;
        }
        nullity += 1;
        let mut z = vec![0.0; n];
        for i in 0..k {
            let c = eig.eigenvectors[(i, e)];
            for (zj, vj) in z.iter_mut().zip(&v[i]) {
                *zj += c * vj;
            }
        }
        let zmax = z.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        for (j, zj) in z.iter().enumerate() {
            if zj.abs() > 0.05 * zmax {
                undetermined.insert(sys.unknowns[j].contact);
            }
        }
    }
    RankReport {
        rank: n - nullity.max(1),
        full_rank: false,
        condition: cond,
        undetermined: undetermined.into_iter().collect(),
        local: false,
    }
}

/// A rank check without a factorisation, for the iterative backend, in `O(N_p k³)` (k ≈ 20
/// unknowns per grain). For each grain it takes the columns `U` of all its contacts' unknowns: a
/// dependency among them is a dependency of `K` (a column subset has `σ_min(K_U) ≥ σ_min(K)`),
/// found exactly from the Gram matrix `(KᵀW²K)_UU` (formed from the columns, all of whose rows it
/// holds): its eigenvalues below `λ_max(KᵀW²K)/limit²` are null directions, and their contacts are
/// reported as in [`analyse`]. This finds what makes GEM systems singular in practice — a duplicated
/// contact, a grain whose contacts with smooth walls leave a force free, too few or degenerate
/// contacts — but not a dependency that only spans several grains' contacts together; the
/// condition it reports, `√(λ_max / min_G λ_min(G_UU))`, is a lower bound on `cond(WK)` (the
/// solve raises it to the Krylov lower bound of [`iterative::IterativeOutcome::condition_lower_bound`]
/// where that is larger).
pub fn analyse_local(sys: &System, w: &[f64], limit: f64) -> RankReport {
    if sys.unknowns.is_empty() {
        return RankReport { rank: 0, full_rank: true, condition: 1.0, undetermined: vec![], local: true };
    }
    analyse_local_with(sys, w, limit, &iterative::Operator::new(sys, w))
}

/// [`analyse_local`] with the operator `WK` of the iterative solve that follows (its set-up is
/// shared: `λ_max` comes from its parallel products).
pub fn analyse_local_with(sys: &System, w: &[f64], limit: f64, op: &iterative::Operator) -> RankReport {
    use rayon::prelude::*;
    let n = sys.unknowns.len();
    if n == 0 {
        return RankReport { rank: 0, full_rank: true, condition: 1.0, undetermined: vec![], local: true };
    }
    // λ_max only sets the dependence threshold λ_max/limit² (limit² ~ 1e16: a few per cent
    // do not matter) and a lower bound on the condition, which the solve raises with CG's own Ritz
    // values: 12 steps, not 30 (30 cost ≈ 0.7 s at 10⁵ grains, a tenth of the whole solve).
    let lmax = op.lambda_max(12);
    let thresh = lmax / (limit * limit);
    let k = sys.k.as_ref();
    let (cp, ri, val) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
    // Per grain (its contacts' unknowns, as the Schwarz preconditioner groups them): the smallest
    // eigenvalue or a pivot bound, and the null directions' unknowns.
    let per: Vec<(f64, Vec<Vec<(usize, f64)>>)> = iterative::grain_blocks(sys)
        .par_iter()
        .map(|u| {
            let k = u.len();
            if k == 0 {
                return (f64::INFINITY, vec![]);
            }
            // G = Σ_r (W K)_{r,U}ᵀ (W K)_{r,U} row by row: the columns' entries sorted by row, and
            // each row's outer product (a grain's rows are shared by all its contacts' columns, a
            // neighbour's rows by the few columns of the contacts with it).
            let mut entries: Vec<(usize, usize, f64)> = Vec::with_capacity(12 * k);
            for (a, &j) in u.iter().enumerate() {
                for p in cp[j]..cp[j + 1] {
                    entries.push((ri[p], a, val[p] * w[ri[p]]));
                }
            }
            entries.sort_unstable_by_key(|e| (e.0, e.1));
            let mut g = nalgebra::DMatrix::<f64>::zeros(k, k);
            let mut s0 = 0;
            while s0 < entries.len() {
                let r = entries[s0].0;
                let mut s1 = s0;
                while s1 < entries.len() && entries[s1].0 == r {
                    s1 += 1;
                }
                for x in s0..s1 {
                    let (_, a, va) = entries[x];
                    for &(_, b, vb) in &entries[s0..=x] {
                        g[(a, b)] += va * vb;
                    }
                }
                s0 = s1;
            }
            for a in 0..k {
                for b in 0..a {
                    g[(b, a)] = g[(a, b)];
                }
            }
            // Cheap first: the Cholesky pivots bound λ_min from above (λ_min ≤ min pivot); only
            // a small pivot needs the eigenvalues.
            if let Some(ch) = g.clone().cholesky() {
                let piv = ch.l_dirty().diagonal().iter().map(|d| d * d).fold(f64::INFINITY, f64::min);
                if piv > 1e3 * thresh {
                    return (piv, vec![]);
                }
            }
            let eig = nalgebra::SymmetricEigen::new(g);
            let lmin = eig.eigenvalues.iter().copied().fold(f64::INFINITY, f64::min);
            let null = (0..k)
                .filter(|&e| eig.eigenvalues[e] <= thresh)
                .map(|e| (0..k).map(|a| (u[a], eig.eigenvectors[(a, e)])).collect())
                .collect();
            (lmin, null)
        })
        .collect();
    let lmin = per.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let mut undetermined = std::collections::BTreeSet::new();
    // The same null direction is seen from both grains of a contact (and may come as a different
    // basis): the nullity is the dimension of the span of all of them (Gram–Schmidt on the sparse
    // vectors).
    let mut basis: Vec<std::collections::BTreeMap<usize, f64>> = Vec::new();
    for (_, null) in &per {
        for z in null {
            let zmax = z.iter().fold(0.0f64, |m, (_, x)| m.max(x.abs()));
            for &(j, x) in z {
                if x.abs() > 0.05 * zmax {
                    undetermined.insert(sys.unknowns[j].contact);
                }
            }
            let mut v: std::collections::BTreeMap<usize, f64> = z.iter().copied().collect();
            for b in &basis {
                let d: f64 = v.iter().map(|(j, x)| x * b.get(j).unwrap_or(&0.0)).sum();
                for (j, y) in b {
                    *v.entry(*j).or_insert(0.0) -= d * y;
                }
            }
            let nv = v.values().map(|x| x * x).sum::<f64>().sqrt();
            if nv > 1e-6 {
                v.values_mut().for_each(|x| *x /= nv);
                basis.push(v);
            }
        }
    }
    let nullity = basis.len();
    let condition = if lmin > 0.0 { (lmax / lmin).sqrt() } else { f64::INFINITY };
    RankReport { rank: n - nullity, full_rank: nullity == 0, condition, undetermined: undetermined.into_iter().collect(), local: true }
}

pub(crate) fn weighted(sys: &System, w: &[f64]) -> faer::sparse::SparseColMat<usize, f64> {
    let all: Vec<usize> = (0..sys.rows.len()).collect();
    select_rows(sys.k.as_ref(), &all, Some(w))
}

/// Deterministic pseudo-random start vector.
fn start_vector(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
        .collect()
}

fn orthonormalise(v: &mut [Vec<f64>]) {
    for i in 0..v.len() {
        for j in 0..i {
            let d: f64 = v[i].iter().zip(&v[j]).map(|(a, b)| a * b).sum();
            let (head, tail) = v.split_at_mut(i);
            for (a, b) in tail[0].iter_mut().zip(&head[j]) {
                *a -= d * b;
            }
        }
        let nrm = norm(&v[i]);
        if nrm > 0.0 {
            v[i].iter_mut().for_each(|a| *a /= nrm);
        }
    }
}

/// Largest eigenvalue of `KᵀK` by power iteration.
fn power_iteration(k: &faer::sparse::SparseColMat<usize, f64>, iters: usize) -> f64 {
    let n = k.ncols();
    let mut v = start_vector(n, 7);
    let mut lam = 0.0;
    for _ in 0..iters {
        let nv = norm(&v);
        v.iter_mut().for_each(|a| *a /= nv);
        let kv = matvec(k.as_ref(), &v);
        lam = kv.iter().map(|a| a * a).sum::<f64>();
        v = matvec_t(k.as_ref(), &kv);
    }
    lam
}

/// Largest eigenvalue of `H⁻¹` by inverse iteration with the factor of H.
fn inverse_iteration(f: &Factor, n: usize, iters: usize) -> f64 {
    let mut v = start_vector(n, 11);
    let mut mu = 0.0;
    for _ in 0..iters {
        let nv = norm(&v);
        v.iter_mut().for_each(|a| *a /= nv);
        let mut y = v.clone();
        f.solve_in_place(&mut y);
        mu = y.iter().zip(&v).map(|(a, b)| a * b).sum::<f64>();
        v = y;
    }
    mu
}

/// Solves the assembled system with `params`.
pub fn solve(sys: &System, fabric: &Fabric, params: &SolveParams) -> Result<Solution, SolveError> {
    solve_cached(sys, fabric, params, &reuse::FactorCache::disabled())
}

/// [`solve`], with the Cholesky factor of `KᵀW²K` and its rank analysis (least squares by
/// Cholesky) taken from `cache` where an earlier solve made them: increments on the same fabric
/// with the same weights ([`reuse`]). The answer is the one [`solve`] gives.
pub fn solve_cached(sys: &System, fabric: &Fabric, params: &SolveParams, cache: &reuse::FactorCache) -> Result<Solution, SolveError> {
    let n = sys.unknowns.len();
    if n == 0 {
        return Err(SolveError::Empty);
    }
    let c = &sys.counts;
    if c.unknowns > c.equations {
        return Err(SolveError::Underdetermined { unknowns: c.unknowns, equations: c.equations, ratio: c.contacts_per_grain(), bound: c.bound() });
    }
    if let Some(row) = first_non_finite(sys) {
        return Err(SolveError::NonFinite { row, what: describe_row(sys, fabric, row) });
    }
    let w = row_weights(sys, params.weighting);
    // The iterative backend must not factorise: its rank check is local.
    let backend = match params.backend {
        Backend::Auto if n > AUTO_ITERATIVE_UNKNOWNS => Backend::Iterative,
        Backend::Auto => Backend::Normal,
        b => b,
    };
    let admm = matches!(params.method, Method::Conic { .. })
        && match params.conic_solver {
            ConicSolver::Auto => n > AUTO_ADMM_UNKNOWNS,
            ConicSolver::Clarabel => false,
            ConicSolver::Admm => true,
        };
    // Neither the iterative least squares nor ADMM factorises: their rank check is local.
    let iterative = (params.method == Method::LeastSquares && backend == Backend::Iterative) || admm;
    // Through the cache only where the solve uses the factor itself (least squares by Cholesky):
    // the other methods let the analysis' factor go before they make their own (the KKT `LDLᵀ`,
    // clarabel's), and a kept one would stay alive beside it.
    let lsq_normal = params.method == Method::LeastSquares && backend == Backend::Normal;
    let mut normal = ((!params.skip_analysis && !iterative) || lsq_normal).then(|| if lsq_normal { NormalSystem::cached(sys, &w, cache) } else { NormalSystem::new(sys, &w) });
    let refused = normal.as_ref().and_then(|ns| ns.factor.as_ref().err()).filter(|e| matches!(e, sparse::FactorError::TooLarge { .. })).cloned();
    let (backend, iterative) = match refused {
        // The automatic choice falls back to the solve that needs no factor.
        Some(_) if params.method == Method::LeastSquares && params.backend == Backend::Auto => {
            normal = None;
            (Backend::Iterative, true)
        }
        Some(e) if params.method == Method::LeastSquares && backend == Backend::Normal => {
            return Err(factor_too_large(&e, "least-squares solve by Cholesky (--backend normal)", n, NORMAL_HINT));
        }
        // Only the rank analysis wanted it: `analyse_normal` does the local analysis instead.
        _ => (backend, iterative),
    };
    // The iterative least squares' operator, built once for the rank check and the solve.
    let it_sys = (params.method == Method::LeastSquares && backend == Backend::Iterative).then(|| {
        let mut ip = iterative::IterativeParams::default();
        if let Some(sigma) = iterative::noise_level(sys, &w) {
            ip.tolerance = iterative::Tolerance::Noise { sigma, factor: 1e-3 };
        }
        iterative::IterativeSystem::new(sys, &w, &ip)
    });
    let mut rank = if params.skip_analysis {
        None
    } else {
        let r = if let Some(it) = &it_sys {
            analyse_local_with(sys, &w, params.rank_condition_limit, &it.op)
        } else if iterative {
            analyse_local(sys, &w, params.rank_condition_limit)
        } else {
            let ns = normal.as_ref().expect("formed for the analysis");
            let limit = params.rank_condition_limit;
            // The same factor and W K as an earlier increment's: its analysis holds.
            let kept = ns.factor.as_ref().ok().and_then(|f| cache.rank(f, ns.kw.as_ref(), limit));
            kept.unwrap_or_else(|| {
                let r = analyse_normal(sys, ns, limit);
                if let Ok(f) = &ns.factor {
                    cache.keep_rank(f, ns.kw.as_ref(), limit, &r);
                }
                r
            })
        };
        if !r.full_rank {
            let described = r.undetermined.iter().map(|&ci| fabric.describe_contact(ci)).collect();
            return Err(SolveError::RankDeficient { rank: r.rank, local: r.local, unknowns: n, condition: r.condition, undetermined: r.undetermined.clone(), described });
        }
        Some(r)
    };
    // A factor made for the analysis alone is let go before the solve makes its own.
    if !(params.method == Method::LeastSquares && backend == Backend::Normal) {
        normal = None;
    }
    let (x, iterations, conic_status) = match params.method {
        Method::LeastSquares => match backend {
            Backend::Auto => unreachable!("resolved above"),
            Backend::Qr => (lsq_qr(sys, &w), 0, None),
            Backend::Normal => {
                let (x, it) = normal.as_ref().expect("formed for the normal backend").solve(&sys.b)?;
                (x, it, None)
            }
            Backend::DenseSvd => (dense::lsq(sys, &w, dense::DENSE_LIMIT)?.0, 0, None),
            Backend::Iterative => {
                let out = it_sys.as_ref().expect("built above for the iterative backend").solve(&sys.b);
                // The local check's condition is a lower bound; so is the Krylov one, often tighter.
                if let (Some(r), Some(c)) = (rank.as_mut(), out.condition_lower_bound) {
                    r.condition = r.condition.max(c);
                }
                (out.x, out.iterations, None)
            }
        },
        Method::Equilibrium => {
            let (x, it) = equilibrium(sys, &w)?;
            (x, it, None)
        }
        Method::Conic { friction } if admm => conic_by_admm(sys, fabric, &w, friction, params.tikhonov, None)?,
        Method::Conic { friction } => match conic::solve(sys, fabric, &w, friction, params.tikhonov) {
            Ok(out) => (out.x, out.iterations, Some(out.status)),
            // `auto` picked clarabel for the size, but its KKT factor does not fit: the ADMM
            // needs none, and reaches the same minimiser to its tolerance.
            Err(SolveError::FactorTooLarge { need_bytes, budget_bytes, .. }) if params.conic_solver == ConicSolver::Auto => {
                let why = format!("clarabel's KKT factor would take {}, more than the {} budget: ADMM instead", sparse::human_bytes(need_bytes), sparse::human_bytes(budget_bytes));
                conic_by_admm(sys, fabric, &w, friction, params.tikhonov, Some(why))?
            }
            Err(e) => return Err(e),
        },
    };
    let sol = finish(sys, &w, x, rank, iterations, conic_status, params.method);
    // Bounded inputs keep this from happening; a numerical fault is reported, not written out.
    if !sol.relative_residual.is_finite() || sol.forces.iter().any(|f| !f.iter().all(|v| v.is_finite())) {
        return Err(SolveError::NonFiniteSolution { method: params.method.to_string() });
    }
    Ok(sol)
}

/// The conic estimator by ADMM: over grains where every cone is closed-form in its unknowns,
/// otherwise the projector ADMM (prescribed components). `why`: a note for the status line (why
/// not clarabel).
fn conic_by_admm(sys: &System, fabric: &Fabric, w: &[f64], friction: Option<f64>, tikhonov: f64, why: Option<String>) -> Result<(Vec<f64>, usize, Option<String>), SolveError> {
    let (out, by_grains) = match consensus::solve(sys, fabric, w, friction, tikhonov, &consensus::default_params())? {
        Some(out) => (out, true),
        None => (admm::solve(sys, fabric, w, friction, tikhonov, &admm::AdmmParams::default())?, false),
    };
    if !out.converged {
        return Err(SolveError::Conic {
            status: format!("ADMM did not converge in {} iterations (primal residual {:.1e}, dual {:.1e})", out.iterations, out.primal_residual, out.dual_residual),
            hint: ": the problem may be infeasible (check the friction coefficient, the boundary totals and the contact normals), or use --conic-solver clarabel".into(),
        });
    }
    let mut status = if by_grains {
        let balance = out.balance.map_or(String::new(), |b| match b.unbalanced_rows {
            0 => format!(", then balanced exactly: imbalance {:.1e} → {:.1e}", b.before, b.after),
            k => format!(", then balanced: imbalance {:.1e} → {:.1e}, {k} balance rows left above 1e-12 of the largest force", b.before, b.after),
        });
        format!("Solved (ADMM over grains: {} iterations, residuals {:.1e} / {:.1e}{balance})", out.iterations, out.primal_residual, out.dual_residual)
    } else {
        format!("Solved (ADMM: {} iterations, {} CG steps, residuals {:.1e} / {:.1e})", out.iterations, out.inner_iterations, out.primal_residual, out.dual_residual)
    };
    if let Some(why) = why {
        status = format!("{status}; {why}");
    }
    Ok((out.x, out.iterations, Some(status)))
}

/// Whose equation row `row` of `sys` is, for messages: "grain 12's stress equation, xx".
fn describe_row(sys: &System, fabric: &Fabric, row: usize) -> String {
    let Some(r) = sys.rows.get(row) else { return format!("row {row}") };
    let axis = |k: u8| ["x", "y", "z", "normal"].get(k as usize).copied().unwrap_or("?");
    let grain = || fabric.grains.get(r.owner).map_or_else(|| "?".to_string(), |g| g.id.to_string());
    match r.kind {
        RowKind::BoundaryTotal(k) => format!("the known total force of boundary '{}', {}", fabric.boundaries.get(r.owner).map_or("?", |b| b.name.as_str()), axis(k)),
        RowKind::Force(k) => format!("the force balance of grain {}, {}", grain(), axis(k)),
        RowKind::Moment(k) => format!("the moment balance of grain {}, {}", grain(), axis(k)),
        RowKind::Stress(k) => format!("the stress equation of grain {}, {}", grain(), ["xx", "yy", "zz", "yz", "xz", "xy"].get(k as usize).copied().unwrap_or("?")),
    }
}

/// The first row of `K` or `b` with a non-finite value.
fn first_non_finite(sys: &System) -> Option<usize> {
    if let Some(i) = sys.b.iter().position(|v| !v.is_finite()) {
        return Some(i);
    }
    let k = sys.k.as_ref();
    k.val().iter().position(|v| !v.is_finite()).map(|p| k.symbolic().row_idx()[p])
}

/// Residual measures and forces of a scaled solution.
fn finish(sys: &System, w: &[f64], x: Vec<f64>, rank: Option<RankReport>, iterations: usize, conic_status: Option<String>, method: Method) -> Solution {
    let kx = sys.apply(&x);
    let mut num = 0.0;
    let mut den = 0.0;
    let mut eq = 0.0f64;
    for i in 0..kx.len() {
        let r = kx[i] - sys.b[i];
        num += (w[i] * r).powi(2);
        den += (w[i] * sys.b[i]).powi(2);
        if sys.rows[i].kind.is_equilibrium() {
            eq = eq.max(r.abs());
        }
    }
    let relative_residual = if den > 0.0 { (num / den).sqrt() } else { num.sqrt() };
    Solution { forces: sys.forces(&x), x, rank, relative_residual, equilibrium_residual: eq, iterations, conic_status, method }
}

/// Least squares by sparse QR of `W K` (the reference path).
pub fn lsq_qr(sys: &System, w: &[f64]) -> Vec<f64> {
    let kw = weighted(sys, w);
    let symbolic = SymbolicQr::try_new(kw.symbolic()).expect("symbolic QR of a valid matrix");
    let qr = Qr::try_new_with_symbolic(symbolic, kw.as_ref()).expect("numeric QR");
    let m = sys.rows.len();
    let mut rhs = Mat::<f64>::from_fn(m, 1, |i, _| w[i] * sys.b[i]);
    qr.solve_lstsq_in_place_with_conj(faer::Conj::No, rhs.as_mut());
    (0..sys.unknowns.len()).map(|i| rhs[(i, 0)]).collect()
}

/// Least squares by the Cholesky factor of `KᵀW²K`, with iterative refinement of the residual on
/// `K` itself (corrected semi-normal equations): accurate to the QR answer for the condition
/// numbers the rank check admits. [`SolveError::FactorTooLarge`] if the factor would exceed the
/// memory budget.
pub fn lsq_normal(sys: &System, w: &[f64]) -> Result<(Vec<f64>, usize), SolveError> {
    NormalSystem::new(sys, w).solve(&sys.b)
}

/// Least squares on the stress rows subject to the equilibrium rows exactly:
/// the KKT system `[[H_s, K_eᵀ], [K_e, 0]] [x; y] = [K_sᵀW_s²b_s; b_e]`, factorised as a
/// regularised quasi-definite `LDLᵀ` and refined on the unregularised operator.
pub fn equilibrium(sys: &System, w: &[f64]) -> Result<(Vec<f64>, usize), SolveError> {
    let n = sys.unknowns.len();
    let (eq_rows, st_rows) = sys.split_rows();
    let ks = select_rows(sys.k.as_ref(), &st_rows, Some(w));
    let ke = select_rows(sys.k.as_ref(), &eq_rows, None);
    let bs: Vec<f64> = st_rows.iter().map(|&i| sys.b[i] * w[i]).collect();
    let be: Vec<f64> = eq_rows.iter().map(|&i| sys.b[i]).collect();
    let me = eq_rows.len();
    let hs = normal_upper(ks.as_ref(), None, 0.0);
    let scale = (0..n).map(|j| diag_of(&hs, j)).fold(0.0f64, f64::max).max(1.0);
    let (rho, delta) = (1e-9 * scale, 1e-9);
    let kkt = kkt_upper(&hs, &ke, rho, delta);
    let signs: Vec<i8> = (0..n + me).map(|i| if i < n { 1 } else { -1 }).collect();
    let f = Factor::ldlt_best(kkt.as_ref(), Some(&sys.kkt_permutation(&eq_rows)), &signs, 1e-14 * scale, 1e-7 * scale).map_err(|e| match e {
        sparse::FactorError::NotPositive { pivot } => SolveError::Singular { what: "equilibrium KKT", pivot },
        e => factor_too_large(&e, "equilibrium estimator (KKT LDLᵀ)", n, "use --method lsq (with --backend iterative it needs no factor) or --method conic --conic-solver admm, or run on a machine with more memory"),
    })?;
    // Right-hand side and refinement on the exact operator.
    let mut rhs = matvec_t(ks.as_ref(), &bs);
    rhs.extend_from_slice(&be);
    let apply = |z: &[f64]| -> Vec<f64> {
        let (x, y) = z.split_at(n);
        let mut top = matvec_t(ks.as_ref(), &matvec(ks.as_ref(), x));
        let ety = matvec_t(ke.as_ref(), y);
        top.iter_mut().zip(&ety).for_each(|(a, b)| *a += b);
        let mut bot = matvec(ke.as_ref(), x);
        top.append(&mut bot);
        top
    };
    let mut z = vec![0.0; n + me];
    let rn = norm(&rhs).max(f64::MIN_POSITIVE);
    let mut it = 0;
    for _ in 0..50 {
        let mz = apply(&z);
        let mut r: Vec<f64> = rhs.iter().zip(&mz).map(|(a, b)| a - b).collect();
        if norm(&r) <= 1e-14 * rn {
            break;
        }
        f.solve_in_place(&mut r);
        z.iter_mut().zip(&r).for_each(|(a, d)| *a += d);
        it += 1;
    }
    z.truncate(n);
    Ok((z, it))
}

pub(crate) fn diag_of(h: &faer::sparse::SparseColMat<usize, f64>, j: usize) -> f64 {
    let (cp, ri, v) = (h.symbolic().col_ptr(), h.symbolic().row_idx(), h.val());
    (cp[j]..cp[j + 1]).find(|&p| ri[p] == j).map_or(0.0, |p| v[p])
}

/// Upper triangle of `[[H + ρI, Eᵀ], [E, −δI]]`.
pub(crate) fn kkt_upper(h: &faer::sparse::SparseColMat<usize, f64>, e: &faer::sparse::SparseColMat<usize, f64>, rho: f64, delta: f64) -> faer::sparse::SparseColMat<usize, f64> {
    let n = h.ncols();
    let me = e.nrows();
    let (cp, ri, v) = (h.symbolic().col_ptr(), h.symbolic().row_idx(), h.val());
    let mut cols: Vec<Vec<(usize, f64)>> = Vec::with_capacity(n + me);
    for j in 0..n {
        let mut c: Vec<(usize, f64)> = (cp[j]..cp[j + 1]).map(|p| (ri[p], v[p])).collect();
        match c.last_mut() {
            Some(last) if last.0 == j => last.1 += rho,
            _ => c.push((j, rho)),
        }
        cols.push(c);
    }
    let csr = sparse::Csr::from_csc(e.as_ref());
    for i in 0..me {
        let mut c: Vec<(usize, f64)> = (csr.row_ptr[i]..csr.row_ptr[i + 1]).map(|q| (csr.col[q], csr.val[q])).collect();
        c.push((n + i, -delta));
        cols.push(c);
    }
    sparse::from_columns(n + me, n + me, cols)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::{assemble, AssembleParams};
    use crate::fabric::{Boundary, ContactId, ContactRecord, Dim, FabricSources, Grain, GrainId, GrainStresses, PartnerRef};
    use crate::tensor::Stress;
    use rand::{Rng, SeedableRng};

    /// A jittered simple-cubic lattice of spheres with lattice-neighbour contacts and six smooth
    /// walls (3D), or its 2D analogue; every grain measured.
    pub(crate) fn lattice(dim: Dim, n: usize, seed: u64) -> Fabric {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let nz = if dim == Dim::Three { n } else { 1 };
        let id = |i: usize, j: usize, k: usize| (i + n * (j + n * k)) as i64 + 1;
        let mut grains = Vec::new();
        for k in 0..nz {
            for j in 0..n {
                for i in 0..n {
                    let mut c = Vec3::new(i as f64 + 0.5, j as f64 + 0.5, if dim == Dim::Three { k as f64 + 0.5 } else { 0.0 });
                    for a in 0..dim.n() {
                        c[a] += rng.random_range(-0.1..0.1);
                    }
                    grains.push(Grain { id: GrainId(id(i, j, k)), centroid: c * 1e-3, volume: rng.random_range(0.3..0.6) * 1e-9 });
                }
            }
        }
        let mut contacts = Vec::new();
        let mut cid = 0;
        let mut push = |a: i64, b: PartnerRef, p: Vec3, nrm: Vec3| {
            contacts.push(ContactRecord { id: ContactId(cid), grain_a: GrainId(a), grain_b: b, point: p, normal: Some(nrm), area: None, prescribed: [None; 3], line: None });
            cid += 1;
        };
        let centroid = |g: &Vec<Grain>, i: i64| g[(i - 1) as usize].centroid;
        let names = ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"];
        for k in 0..nz {
            for j in 0..n {
                for i in 0..n {
                    let a = id(i, j, k);
                    let ca = centroid(&grains, a);
                    let idx = [i, j, k];
                    for ax in 0..dim.n() {
                        let mut nb = idx;
                        if idx[ax] + 1 < n {
                            nb[ax] += 1;
                            let b = id(nb[0], nb[1], nb[2]);
                            let cb = centroid(&grains, b);
                            let mut p = (ca + cb) * 0.5;
                            // Off-centre contact points so that lever arms are not collinear.
                            for q in 0..dim.n() {
                                if q != ax {
                                    p[q] += rng.random_range(-0.05..0.05) * 1e-3;
                                }
                            }
                            push(a, PartnerRef::Grain(GrainId(b)), p, (cb - ca).normalize());
                        }
                        for (side, at) in [(0usize, 0usize), (1, n - 1)] {
                            if idx[ax] == at {
                                let mut p = ca;
                                p[ax] = if side == 0 { 0.0 } else { n as f64 * 1e-3 };
                                let mut nrm = Vec3::zeros();
                                nrm[ax] = if side == 0 { -1.0 } else { 1.0 };
                                push(a, PartnerRef::Boundary(names[2 * ax + side].into()), p, nrm);
                            }
                        }
                    }
                }
            }
        }
        let boundaries = (0..2 * dim.n())
            .map(|i| {
                let mut nrm = Vec3::zeros();
                nrm[i / 2] = if i % 2 == 0 { -1.0 } else { 1.0 };
                Boundary { name: names[i].into(), normal: nrm, smooth: true, total_force: None, area: None }
            })
            .collect();
        Fabric::new(dim, grains, contacts, boundaries, &FabricSources::generated()).unwrap()
    }

    /// A random force network in exact equilibrium on `fabric` (random forces projected on the
    /// equilibrium constraints), and the grain stresses Eq. 5 gives.
    pub(crate) fn equilibrium_network(fabric: &Fabric, seed: u64) -> (Vec<Vec3>, GrainStresses) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let none = GrainStresses::none(fabric.grains.len());
        let sys = assemble(fabric, &none, &AssembleParams { force_scale: Some(1.0), ..Default::default() });
        let n = sys.unknowns.len();
        let x0: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        // min ‖x − x0‖² s.t. K_e x = 0: KKT with H = I.
        let ident = sparse::from_columns(n, n, (0..n).map(|j| vec![(j, 1.0)]).collect());
        let kkt = kkt_upper(&ident, &sys.k, 1e-12, 1e-12);
        let me = sys.rows.len();
        let signs: Vec<i8> = (0..n + me).map(|i| if i < n { 1 } else { -1 }).collect();
        let f = Factor::ldlt(kkt.as_ref(), &signs, 1e-14, 1e-8).expect("δ > 0: a regularised quasi-definite LDLᵀ has no zero pivot");
        let mut z = vec![0.0; n + me];
        let mut rhs = x0.clone();
        rhs.extend(vec![0.0; me]);
        for _ in 0..30 {
            let (x, y) = z.split_at(n);
            let mut top: Vec<f64> = x.to_vec();
            top.iter_mut().zip(matvec_t(sys.k.as_ref(), y)).for_each(|(a, b)| *a += b);
            top.extend(matvec(sys.k.as_ref(), x));
            let mut r: Vec<f64> = rhs.iter().zip(&top).map(|(a, b)| a - b).collect();
            f.solve_in_place(&mut r);
            z.iter_mut().zip(&r).for_each(|(a, d)| *a += d);
        }
        let forces = sys.forces(&z[..n]);
        (forces.clone(), GrainStresses::from_stresses(crate::diagnostics::grain_stress_reconstructed(fabric, &forces)))
    }

    fn max_rel_error(a: &[Vec3], b: &[Vec3]) -> f64 {
        let scale = b.iter().map(|f| f.norm()).fold(0.0, f64::max);
        a.iter().zip(b).map(|(x, y)| (x - y).norm()).fold(0.0, f64::max) / scale
    }

    #[test]
    fn noise_free_recovery_all_methods_2d_and_3d() {
        for (dim, n) in [(Dim::Two, 6), (Dim::Three, 4)] {
            let fabric = lattice(dim, n, 3);
            let (truth, stresses) = equilibrium_network(&fabric, 5);
            let sys = assemble(&fabric, &stresses, &AssembleParams::default());
            for (method, backend) in [
                (Method::LeastSquares, Backend::Qr),
                (Method::LeastSquares, Backend::Normal),
                (Method::LeastSquares, Backend::DenseSvd),
                (Method::Equilibrium, Backend::Normal),
            ] {
                let p = SolveParams { method, backend, ..Default::default() };
                let sol = solve(&sys, &fabric, &p).unwrap();
                let err = max_rel_error(&sol.forces, &truth);
                assert!(err < 1e-9, "{dim:?} {method} {backend:?}: error {err}");
                assert!(sol.rank.as_ref().unwrap().full_rank);
            }
        }
    }

    #[test]
    fn wrong_stresses_are_not_recovered() {
        // The test above would pass trivially if the solver ignored the data: check it does not.
        let fabric = lattice(Dim::Three, 3, 1);
        let (truth, mut stresses) = equilibrium_network(&fabric, 2);
        stresses.stress[4] = Some(Stress(stresses.stress[4].unwrap().0 * 3.0));
        let sys = assemble(&fabric, &stresses, &AssembleParams::default());
        let sol = solve(&sys, &fabric, &SolveParams::default()).unwrap();
        assert!(max_rel_error(&sol.forces, &truth) > 1e-3);
        assert!(sol.relative_residual > 1e-3);
    }

    #[test]
    fn local_rank_check_passes_a_full_rank_packing_with_a_lower_bound_on_the_condition() {
        use crate::synth::{generate, SynthParams};
        let syn = generate(&SynthParams { dim: Dim::Three, n_grains: 80, seed: 4, ..Default::default() }).unwrap();
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let w = row_weights(&sys, Weighting::Measurement);
        // The exact condition number, from the dense SVD.
        let (rank, exact) = dense::rank_and_condition(&sys, &w, 1e-10).expect("SVD");
        assert_eq!(rank, sys.unknowns.len());
        let full = analyse(&sys, &w, 1e8);
        let local = analyse_local(&sys, &w, 1e8);
        assert!(full.full_rank && local.full_rank && local.local && !full.local);
        assert_eq!(local.rank, sys.unknowns.len());
        assert!(local.condition <= exact * (1.0 + 1e-9) && local.condition > 1.0, "{} vs {exact}", local.condition);
        // The iterative solve raises it to the Krylov bound from CG's coefficients: still a lower
        // bound, and close to the exact value once CG has converged tightly.
        let sol = solve(&sys, &syn.fabric, &SolveParams { backend: Backend::Iterative, ..Default::default() }).unwrap();
        let r = sol.rank.unwrap();
        assert!(r.local);
        assert!(r.condition <= exact * (1.0 + 1e-6) && r.condition >= 0.9 * exact, "{} vs {exact} (factorised estimate {})", r.condition, full.condition);
    }

    #[test]
    fn rank_deficiency_names_the_contacts() {
        // A contact given twice at the same point (as a segmentation can do): only the sum of the
        // two forces is determined, which the dense SVD confirms.
        let base = lattice(Dim::Two, 3, 9);
        let (_, stresses) = equilibrium_network(&base, 4);
        let mut records: Vec<ContactRecord> = base
            .contacts
            .iter()
            .map(|c| ContactRecord { id: c.id, grain_a: base.grains[c.a].id, grain_b: match c.b { crate::fabric::Partner::Grain(b) => PartnerRef::Grain(base.grains[b].id), crate::fabric::Partner::Boundary(bi) => PartnerRef::Boundary(base.boundaries[bi].name.clone()) }, point: c.point, normal: c.normal, area: None, prescribed: [None; 3], line: None })
            .collect();
        let first_gg = records.iter().position(|r| matches!(r.grain_b, PartnerRef::Grain(_))).unwrap();
        let mut dup = records[first_gg].clone();
        dup.id = ContactId(999);
        records.push(dup);
        let fabric = Fabric::new(Dim::Two, base.grains.clone(), records, base.boundaries.clone(), &FabricSources::generated()).unwrap();
        assert_eq!(fabric.duplicate_pair(), Some((first_gg, fabric.contacts.len() - 1)));
        let sys = assemble(&fabric, &stresses, &AssembleParams::default());
        let w = row_weights(&sys, Weighting::Unit);
        let (rank, _) = dense::rank_and_condition(&sys, &w, 1e-10).expect("SVD");
        assert_eq!(rank, sys.unknowns.len() - 2, "two free directions: the difference of the duplicated forces");
        // The factorised analysis and the local one of the iterative backend find the same.
        for backend in [Backend::Normal, Backend::Iterative] {
            match solve(&sys, &fabric, &SolveParams { backend, ..SolveParams::default() }) {
                Err(SolveError::RankDeficient { rank: r, undetermined, described, .. }) => {
                    let ids: Vec<i64> = undetermined.iter().map(|&c| fabric.contacts[c].id.0).collect();
                    assert_eq!(ids, vec![fabric.contacts[first_gg].id.0, 999], "{backend:?}: {described:?}");
                    assert_eq!(r, rank, "{backend:?}");
                }
                other => panic!("{backend:?}: expected a rank-deficiency error, got {other:?}"),
            }
        }
    }

    #[test]
    fn equilibrium_is_exact_with_noise_and_lsq_is_not() {
        let fabric = lattice(Dim::Three, 4, 21);
        let (_, mut stresses) = equilibrium_network(&fabric, 22);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
        let scale = stresses.stress.iter().flatten().map(|s| s.norm()).fold(0.0, f64::max);
        for s in stresses.stress.iter_mut().flatten() {
            let v = s.voigt().map(|x| x + rng.random_range(-0.05..0.05) * scale);
            *s = Stress::from_voigt(v);
        }
        let sys = assemble(&fabric, &stresses, &AssembleParams::default());
        let lsq = solve(&sys, &fabric, &SolveParams::default()).unwrap();
        let eq = solve(&sys, &fabric, &SolveParams { method: Method::Equilibrium, ..Default::default() }).unwrap();
        assert!(eq.equilibrium_residual < 1e-12, "{}", eq.equilibrium_residual);
        assert!(lsq.equilibrium_residual > 1e-6, "{}", lsq.equilibrium_residual);
        // Constrained optimum has a larger total residual than the unconstrained one.
        assert!(eq.relative_residual >= lsq.relative_residual * (1.0 - 1e-12));
    }

    #[test]
    fn sparse_qr_and_normal_and_dense_agree_with_noise() {
        let fabric = lattice(Dim::Three, 4, 31);
        let (_, mut stresses) = equilibrium_network(&fabric, 32);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(33);
        for s in stresses.stress.iter_mut().flatten() {
            let sc = s.norm();
            *s = Stress::from_voigt(s.voigt().map(|x| x + rng.random_range(-0.1..0.1) * sc));
        }
        let sys = assemble(&fabric, &stresses, &AssembleParams::default());
        let w = row_weights(&sys, Weighting::Unit);
        let a = lsq_qr(&sys, &w);
        let (b, _) = lsq_normal(&sys, &w).unwrap();
        let (c, _) = dense::lsq(&sys, &w, 10_000).unwrap();
        let nrm = norm(&a);
        let d1 = norm(&a.iter().zip(&b).map(|(x, y)| x - y).collect::<Vec<_>>()) / nrm;
        let d2 = norm(&a.iter().zip(&c).map(|(x, y)| x - y).collect::<Vec<_>>()) / nrm;
        assert!(d1 < 1e-10 && d2 < 1e-10, "{d1} {d2}");
    }
}
