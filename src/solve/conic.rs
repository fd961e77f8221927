//! The physically admissible estimator, with `clarabel`:
//!
//! `min ‖W_s(K_s x − b_s)‖ + ½τ‖x‖²` (the same minimiser as the squared misfit when τ = 0) subject to `K_e x = b_e` (force and moment balance, known
//! boundary totals) and, per contact with normal `n` and tangent basis `(t1, t2)`:
//! - Coulomb: `(μ f_n, f·t1, f·t2)` in the second-order cone, with `f_n = −f·n` (positive in
//!   compression), i.e. `|f_t| ≤ μ f_n` (which implies `f_n ≥ 0`);
//! - no-tension only (μ = ∞): `f_n ≥ 0`;
//! - frictionless (μ = 0): `f_n ≥ 0` and `f·t1 = f·t2 = 0`;
//! - smooth-boundary contacts (`f = λ n_B`): `λ ≤ 0`.
//!
//! Clarabel's form is `min ½xᵀPx + qᵀx` s.t. `Ax + s = b`, `s ∈ K`; the cone rows are written
//! `s = M f` with `f = D x + f_p` (unknown directions and prescribed part, scaled), so
//! `A = −M D` and `b = M f_p`.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

use super::sparse::{from_columns, memory_budget, select_rows, Factor, FactorError};
use super::SolveError;
use crate::assemble::{System, UnknownKind};
use crate::fabric::{Dim, Fabric};
use crate::tensor::{tangent_basis, Vec3};

/// The conic solve's raw output.
pub struct ConicOutput {
    /// Scaled unknowns.
    pub x: Vec<f64>,
    /// Interior-point iterations.
    pub iterations: usize,
    /// Clarabel's status.
    pub status: String,
}

/// Solves the conic problem; `w` are the row weights, `friction` μ (`None` = no-tension only).
pub fn solve(sys: &System, fabric: &Fabric, w: &[f64], friction: Option<f64>, tikhonov: f64) -> Result<ConicOutput, SolveError> {
    let n = sys.unknowns.len();
    let (eq_rows, st_rows) = sys.split_rows();
    let ks = select_rows(sys.k.as_ref(), &st_rows, Some(w));
    let ke = select_rows(sys.k.as_ref(), &eq_rows, None);
    let bs: Vec<f64> = st_rows.iter().map(|&i| sys.b[i] * w[i]).collect();

    // Objective: the misfit as an epigraph, min t with ‖W_s(K_s x − b_s)‖ ≤ t (a second-order
    // cone), rather than the squared norm in P: an interior-point method pins a linear objective
    // to its tolerance, where a quadratic one with a zero optimum (noise-free data) only reaches the
    // square root of it. Variables are (x, t); the Tikhonov term stays quadratic on x.
    let nz = n + 1;
    let p = tikhonov_p(n, tikhonov);
    let mut q = vec![0.0; nz];
    q[n] = 1.0;
    // Constraint rows as triplets.
    let (mut ti, mut tj, mut tv) = (Vec::new(), Vec::new(), Vec::new());
    let mut b = Vec::new();
    let mut cones = Vec::new();
    // Equalities: every grain's force and moment balance.
    {
        let (cp, ri, v) = (ke.symbolic().col_ptr(), ke.symbolic().row_idx(), ke.val());
        for j in 0..n {
            for k in cp[j]..cp[j + 1] {
                ti.push(ri[k]);
                tj.push(j);
                tv.push(v[k]);
            }
        }
        b.extend(eq_rows.iter().map(|&i| sys.b[i]));
        if !eq_rows.is_empty() {
            cones.push(SupportedConeT::ZeroConeT(eq_rows.len()));
        }
    }
    // The misfit cone: s = (t, W_s K_s x − W_s b_s).
    {
        let r0 = b.len();
        ti.push(r0);
        tj.push(n);
        tv.push(-1.0);
        b.push(0.0);
        let (cp, ri, v) = (ks.symbolic().col_ptr(), ks.symbolic().row_idx(), ks.val());
        for j in 0..n {
            for k in cp[j]..cp[j + 1] {
                ti.push(r0 + 1 + ri[k]);
                tj.push(j);
                tv.push(-v[k]);
            }
        }
        b.extend(bs.iter().map(|v| -v));
        cones.push(SupportedConeT::SecondOrderConeT(1 + bs.len()));
    }
    let cr = cone_rows(sys, fabric, friction)?;
    for r in 0..cr.len() {
        let row = b.len();
        for (j, a) in cr.row(r) {
            if a != 0.0 {
                // s = coef·x + offset  ⇒  A row = −coef, b = offset.
                ti.push(row);
                tj.push(j);
                tv.push(-a);
            }
        }
        b.push(cr.offset[r]);
    }
    for &(kind, len) in &cr.cones {
        cones.push(match kind {
            ConeKind::Zero => SupportedConeT::ZeroConeT(len),
            ConeKind::NonNegative => SupportedConeT::NonnegativeConeT(len),
            ConeKind::SecondOrder => SupportedConeT::SecondOrderConeT(len),
        });
    }
    let m = b.len();
    let a = CscMatrix::new_from_triplets(m, nz, ti, tj, tv);
    let settings = DefaultSettingsBuilder::<f64>::default()
        .verbose(false)
        .max_iter(400)
        .tol_gap_abs(1e-11)
        .tol_gap_rel(1e-11)
        .tol_feas(1e-11)
        .build()
        .expect("valid clarabel settings");
    kkt_within_budget(&a, &cones, memory_budget())?;
    let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings).map_err(|e| SolveError::Conic { status: format!("{e}"), hint: String::new() })?;
    solver.solve();
    let status = solver.solution.status;
    let ok = matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved);
    if !ok {
        let hint = match status {
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                ": no force network satisfies equilibrium with compressive forces inside the friction cones; check the friction coefficient, the boundary totals and the contact normals"
            }
            SolverStatus::MaxIterations => ": raise the iteration limit or use --method equilibrium",
            _ => "",
        };
        return Err(SolveError::Conic { status: format!("{status:?}"), hint: hint.into() });
    }
    Ok(ConicOutput { x: solver.solution.x[..n].to_vec(), iterations: solver.solution.iterations as usize, status: format!("{status:?}") })
}

/// What the clarabel solve is called in a [`SolveError::FactorTooLarge`].
const KKT_WHAT: &str = "conic solve by clarabel (LDLᵀ of its KKT system)";

/// Refuses, before clarabel allocates anything, a conic problem whose KKT factor would not fit
/// in `budget` ([`memory_budget`]; `None`: no check), as the other factorisations are refused
/// ([`SolveError::FactorTooLarge`]): an interior point that runs out of memory is killed, with
/// nothing said, after minutes of work.
///
/// The estimate is the fill of an AMD-ordered `LDLᵀ` of the pattern clarabel factorises:
/// `[P + δI, Aᵀ; A, −H]` with `H` diagonal over zero and non-negative cones, a dense block per
/// second-order cone of at most 4 rows, and for a larger one (the misfit cone) its sparse
/// expansion: two more rows coupled to every row of the cone. It leaves out clarabel's workspace
/// and copies, so it is a lower bound of what the solve takes.
pub fn kkt_within_budget(a: &CscMatrix<f64>, cones: &[SupportedConeT<f64>], budget: Option<(u64, String)>) -> Result<(), SolveError> {
    let Some((budget_bytes, source)) = budget else { return Ok(()) };
    let (nz, m) = (a.n, a.m);
    // Upper triangle, column by column: the x block's diagonal, then each constraint row's
    // column holds its row of A (as Aᵀ) and its diagonal, and each expanded cone's two columns
    // its rows and their own diagonal.
    let mut cols: Vec<Vec<usize>> = (0..nz + m).map(|j| vec![j]).collect();
    for j in 0..nz {
        for k in a.colptr[j]..a.colptr[j + 1] {
            cols[nz + a.rowval[k]].push(j);
        }
    }
    let mut row = nz;
    for c in cones {
        let d = cone_dim(c);
        if matches!(c, SupportedConeT::SecondOrderConeT(_)) {
            if d <= 4 {
                for (k, col) in cols[row..row + d].iter_mut().enumerate() {
                    col.extend(row..row + k);
                }
            } else {
                for _ in 0..2 {
                    let j = cols.len();
                    cols.push((row..row + d).chain(std::iter::once(j)).collect());
                }
            }
        }
        row += d;
    }
    let dim = cols.len();
    let cols: Vec<Vec<(usize, f64)>> = cols
        .into_iter()
        .map(|mut c| {
            c.sort_unstable();
            c.dedup();
            c.into_iter().map(|i| (i, 1.0)).collect()
        })
        .collect();
    let pattern = from_columns(dim, dim, cols);
    let symbolic = Factor::analyse(pattern.as_ref(), None);
    let need = (symbolic.len_val() * std::mem::size_of::<f64>()) as u64;
    if need > budget_bytes {
        let e = FactorError::TooLarge { need, budget: budget_bytes, source };
        return Err(super::factor_too_large(&e, KKT_WHAT, nz.saturating_sub(1), "use --conic-solver admm (no factorisation), or run on a machine with more memory"));
    }
    Ok(())
}

/// Rows of one of the cones this module builds.
fn cone_dim(c: &SupportedConeT<f64>) -> usize {
    match *c {
        SupportedConeT::ZeroConeT(d) | SupportedConeT::NonnegativeConeT(d) | SupportedConeT::SecondOrderConeT(d) => d,
        _ => unreachable!("only zero, non-negative and second-order cones are built here"),
    }
}

/// `P` for variables (x, t): τI on x (upper triangle), nothing on t.
fn tikhonov_p(n: usize, tau: f64) -> CscMatrix<f64> {
    if tau == 0.0 {
        return CscMatrix::zeros((n + 1, n + 1));
    }
    let colptr: Vec<usize> = (0..=n).chain(std::iter::once(n)).collect();
    CscMatrix::new(n + 1, n + 1, colptr, (0..n).collect(), vec![tau; n])
}

/// The kind of one cone block of [`ConeRows`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConeKind {
    /// `s = 0` (frictionless tangential components).
    Zero,
    /// `s ≥ 0` componentwise (no tension, smooth boundaries).
    NonNegative,
    /// `s₀ ≥ ‖(s₁, …)‖` (Coulomb: `μ f_n ≥ |f_t|`).
    SecondOrder,
}

/// The contact constraints of the physically admissible estimator as `s = C x + c ∈ 𝒦`, one small
/// block per contact (a row involves only its own contact's unknowns): the rows are stored densely
/// over the contact's unknowns, and consecutive rows form the cones of `cones`.
#[derive(Debug, Clone, Default)]
pub struct ConeRows {
    /// First unknown of each row.
    pub first: Vec<usize>,
    /// How many unknowns each row spans (its contact's).
    pub count: Vec<u8>,
    /// Start of each row's coefficients in `coef`.
    pub start: Vec<usize>,
    /// Coefficients, row after row.
    pub coef: Vec<f64>,
    /// `c`: the prescribed part (scaled).
    pub offset: Vec<f64>,
    /// Consecutive cone blocks over the rows: kind and length.
    pub cones: Vec<(ConeKind, usize)>,
}

impl ConeRows {
    /// Rows.
    pub fn len(&self) -> usize {
        self.offset.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.offset.is_empty()
    }

    /// Row `r` as (unknown, coefficient) pairs.
    pub fn row(&self, r: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let (f, s) = (self.first[r], self.start[r]);
        (0..self.count[r] as usize).map(move |k| (f + k, self.coef[s + k]))
    }

    fn push(&mut self, first: usize, coef: impl Iterator<Item = f64>, offset: f64) {
        self.first.push(first);
        self.start.push(self.coef.len());
        let before = self.coef.len();
        self.coef.extend(coef);
        self.count.push((self.coef.len() - before) as u8);
        self.offset.push(offset);
    }
}

/// Builds the contact constraints for friction μ (`None`: no tension only; `Some(0)`:
/// frictionless): per contact with normal `n` and tangent basis `(t1, t2)`, the Coulomb cone on
/// `(μ f_n, f·t1, f·t2)` with `f_n = −f·n`; `f_n ≥ 0` alone without friction; `f·t = 0` and
/// `f_n ≥ 0` when frictionless; `−λ ≥ 0` for a smooth boundary's `f = λ n_B`. With `f = D x + f_p`
/// (directions and prescribed part, scaled), a row `m·f` is `(m·D) x + m·f_p`.
pub fn cone_rows(sys: &System, fabric: &Fabric, friction: Option<f64>) -> Result<ConeRows, SolveError> {
    let mut cr = ConeRows::default();
    let mut missing = Vec::new();
    let fs = sys.force_scale;
    for (ci, c) in fabric.contacts.iter().enumerate() {
        let (first, nu) = sys.contact_unknowns[ci];
        if nu == 0 {
            continue; // fully prescribed: nothing to constrain
        }
        let fp = sys.prescribed_force[ci] / fs;
        let dirs: Vec<Vec3> = (first..first + nu as usize).map(|j| sys.directions[j] / fs).collect();
        if nu == 1 && sys.unknowns[first].kind == UnknownKind::Normal {
            // Smooth boundary: s = −λ ≥ 0.
            cr.push(first, std::iter::once(-1.0), 0.0);
            cr.cones.push((ConeKind::NonNegative, 1));
            continue;
        }
        let Some(nrm) = fabric.normal(c) else {
            missing.push(ci);
            continue;
        };
        let mut push_row = |m: Vec3| cr.push(first, dirs.iter().map(|d| m.dot(d)), m.dot(&fp));
        let tangents: Vec<Vec3> = match sys.dim {
            Dim::Three => {
                let (t1, t2) = tangent_basis(&nrm);
                vec![t1, t2]
            }
            Dim::Two => vec![Vec3::new(-nrm.y, nrm.x, 0.0)],
        };
        match friction {
            None => {
                push_row(-nrm);
                cr.cones.push((ConeKind::NonNegative, 1));
            }
            Some(mu) if mu == 0.0 => {
                for t in &tangents {
                    push_row(*t);
                }
                push_row(-nrm);
                cr.cones.push((ConeKind::Zero, tangents.len()));
                cr.cones.push((ConeKind::NonNegative, 1));
            }
            Some(mu) => {
                push_row(-nrm * mu);
                for t in &tangents {
                    push_row(*t);
                }
                cr.cones.push((ConeKind::SecondOrder, 1 + tangents.len()));
            }
        }
    }
    if !missing.is_empty() {
        return Err(SolveError::MissingNormals {
            method: "conic".into(),
            n: missing.len(),
            first: fabric.describe_contact(missing[0]),
        });
    }
    Ok(cr)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One unknown, one non-negative row: the KKT matrix `[[·, a], [a, ·]]` has a 2 × 2 factor
    /// with 3 stored values, 24 bytes.
    #[test]
    fn the_kkt_estimate_is_the_factor_of_the_kkt_pattern() {
        let a = CscMatrix::new(1, 1, vec![0, 1], vec![0], vec![-1.0]);
        let cones = [SupportedConeT::NonnegativeConeT(1)];
        assert!(kkt_within_budget(&a, &cones, None).is_ok(), "no budget, no check");
        assert!(kkt_within_budget(&a, &cones, Some((24, "test".into()))).is_ok());
        match kkt_within_budget(&a, &cones, Some((23, "test".into()))) {
            Err(SolveError::FactorTooLarge { need_bytes: 24, budget_bytes: 23, hint, .. }) => assert!(hint.contains("--conic-solver admm")),
            other => panic!("{other:?}"),
        }
        // A second-order cone over 3 unknowns (A = I): a dense 3 × 3 cone block; AMD eliminates
        // the unknowns first (no fill): 3 × 2 + 6 = 12 values. Over 5 unknowns the cone is
        // expanded instead: two rows coupled to its 5 rows, 5 × 2 + 5 × 3 + 2 + 1 = 28 values.
        let need = |k: usize, cone: SupportedConeT<f64>| match kkt_within_budget(&CscMatrix::new(k, k, (0..=k).collect(), (0..k).collect(), vec![1.0; k]), &[cone], Some((0, "test".into()))) {
            Err(SolveError::FactorTooLarge { need_bytes, .. }) => need_bytes / 8,
            other => panic!("{other:?}"),
        };
        assert_eq!(need(3, SupportedConeT::SecondOrderConeT(3)), 12);
        assert_eq!(need(5, SupportedConeT::SecondOrderConeT(5)), 28);
        assert_eq!(need(5, SupportedConeT::NonnegativeConeT(5)), 15);
    }
}
