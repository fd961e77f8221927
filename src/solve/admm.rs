//! The physically admissible estimator by operator splitting (ADMM in the style of OSQP), for
//! systems too large for the interior-point solve of [`super::conic`]:
//!
//! `min ½‖W_s(K_s x − b_s)‖² + ½τ‖x‖²` subject to `K_e x = b_e` and `C x + c ∈ 𝒦`
//! (the contact cones of [`cone_rows`]: Coulomb, no tension, smooth boundaries).
//!
//! With the scaled dual `u`, penalty `ρ` and relaxation `α`, one iteration is
//! 1. `x ← argmin ½‖W_s(K_s x − b_s)‖² + ½τ‖x‖² + ½ρ‖C x + c − z + u‖² + ½σ‖x − x_k‖²` over the
//!    equilibrium set `K_e x = b_e`: projected conjugate gradients on
//!    `M = K_sᵀW_s²K_s + ρCᵀC + (τ+σ)I` warm-started from `x_k`, with the orthogonal projector
//!    `P = I − K_eᵀ(K_eK_eᵀ)⁻¹K_e` (`K_eK_eᵀ` couples grains only; its `LDLᵀ` is computed once),
//!    so equilibrium holds to round-off at every iterate;
//! 2. `ĉ = α(Cx + c) + (1−α)z`, `z ← Π_𝒦(ĉ + u)` (closed-form projections onto each contact's
//!    cone), `u ← u + ĉ − z`.
//!
//! It stops when the cone gap `‖Cx + c − z‖∞` and the projected KKT stationarity
//! `‖P(∇f(x) + Cᵀy)‖∞` (with `y = ρu`; computed directly, so that inexact inner solves are
//! accounted for) are below `ε_abs + ε_rel·scale`, as OSQP does; `ρ` is rebalanced from the ratio
//! of the two relative residuals. [`super::conic`] (clarabel) is the reference answer.
//!
//! Cost: the projector's factor fills like a 3D grain graph's Cholesky factor; at 10⁴ grains one
//! projection (two triangular solves) costs ~0.1 s, which dominates each CG step
//! (docs/benchmarks.md). Putting the balance rows into the splitting instead (penalty and
//! multipliers, no factor at all) was tried first: equilibrium then converged slowest of all.

use rayon::prelude::*;

use super::conic::{cone_rows, ConeKind, ConeRows};
use super::iterative::{axpy, dot, WeightedOperator, CHUNK};
use super::sparse::{from_columns, normal_upper, select_rows, Csr, Factor};
use super::{diag_of, SolveError};
use crate::assemble::System;
use crate::fabric::Fabric;


/// Options of the ADMM solve.
#[derive(Debug, Clone, Copy)]
pub struct AdmmParams {
    /// Relative tolerance on the primal and dual residuals.
    pub eps_rel: f64,
    /// Absolute tolerance (scaled units).
    pub eps_abs: f64,
    /// Iteration limit.
    pub max_iterations: usize,
    /// Limit of conjugate-gradient steps per x-update.
    pub max_inner: usize,
    /// Rebalance `ρ` at most every this many iterations.
    pub adapt_every: usize,
    /// Over-relaxation `α` (1 = none; OSQP uses 1.6).
    pub relaxation: f64,
    /// Each x-update's CG stops at this fraction of the current dual residual.
    pub inner_fraction: f64,
    /// Anderson acceleration of the ADMM over grains ([`super::consensus`]): rounds remembered
    /// (0 = off). The projector ADMM does not use it.
    pub anderson_memory: usize,
    /// ADMM steps per round of that acceleration.
    pub anderson_round: usize,
}

impl Default for AdmmParams {
    fn default() -> Self {
        AdmmParams { eps_rel: 1e-7, eps_abs: 1e-12, max_iterations: 20_000, max_inner: 200, adapt_every: 100, relaxation: 1.6, inner_fraction: 0.05, anderson_memory: 10, anderson_round: 20 }
    }
}

/// The ADMM solve's output.
#[derive(Debug, Clone)]
pub struct AdmmOutput {
    /// Scaled unknowns.
    pub x: Vec<f64>,
    /// ADMM iterations.
    pub iterations: usize,
    /// Conjugate-gradient steps over all x-updates.
    pub inner_iterations: usize,
    /// Final primal residual (∞-norm, scaled units).
    pub primal_residual: f64,
    /// Final dual residual (∞-norm).
    pub dual_residual: f64,
    /// Final `ρ`.
    pub rho: f64,
    /// Whether both residuals met the tolerance.
    pub converged: bool,
    /// The exact balance applied to the ADMM over grains' answer ([`super::polish::balance`]).
    pub balance: Option<super::polish::BalanceReport>,
}

/// The x-update's operator `M = K_sᵀW_s²K_s + ρCᵀC + (τ+σ)I` and the orthogonal projector onto
/// `{K_e x = b_e}`, `P = I − K_eᵀ(K_eK_eᵀ)⁻¹K_e`, with `K_eK_eᵀ` (grain by grain, 6×6 blocks in 3D:
/// far smaller and sparser than the normal or KKT matrices) factorised once.
struct Operators<'a> {
    /// `W_s K_s` (stress rows, weighted).
    ks: WeightedOperator,
    /// `K_e` (equilibrium rows).
    ke: WeightedOperator,
    /// `W_s b_s` and `b_e`.
    bs: Vec<f64>,
    be: Vec<f64>,
    /// `LDLᵀ` of `K_eK_eᵀ` (dependent rows regularised).
    e_factor: Option<Factor>,
    cr: &'a ConeRows,
    /// Per contact: its first unknown, count, and the block of `CᵀC` (3×3 storage).
    blocks: Vec<(usize, usize)>,
    g: Vec<[f64; 9]>,
    rho: f64,
    shift: f64,
}

impl<'a> Operators<'a> {
    fn new(sys: &System, w: &[f64], cr: &'a ConeRows, shift: f64) -> Result<Operators<'a>, SolveError> {
        let (eq_rows, st_rows) = sys.split_rows();
        let ks = WeightedOperator::from_csc(select_rows(sys.k.as_ref(), &st_rows, Some(w)).as_ref(), None);
        let ke_csc = select_rows(sys.k.as_ref(), &eq_rows, None);
        let ke = WeightedOperator::from_csc(ke_csc.as_ref(), None);
        let bs: Vec<f64> = st_rows.iter().map(|&i| sys.b[i] * w[i]).collect();
        let be: Vec<f64> = eq_rows.iter().map(|&i| sys.b[i]).collect();
        let e_factor = if eq_rows.is_empty() {
            None
        } else {
            // K_eK_eᵀ = (K_eᵀ)ᵀ(K_eᵀ): K_e's rows are the columns of K_eᵀ.
            let c = Csr::from_csc(ke_csc.as_ref());
            let cols: Vec<Vec<(usize, f64)>> = (0..eq_rows.len()).map(|i| (c.row_ptr[i]..c.row_ptr[i + 1]).map(|q| (c.col[q], c.val[q])).collect()).collect();
            let ket = from_columns(sys.unknowns.len(), eq_rows.len(), cols);
            let e = normal_upper(ket.as_ref(), None, 0.0);
            let scale = (0..e.ncols()).map(|j| diag_of(&e, j)).fold(0.0f64, f64::max).max(f64::MIN_POSITIVE);
            // Rows are dependent where a grain has fewer unknowns than balance equations (one
            // contact): those pivots are regularised; K_eᵀ annihilates their directions.
            let f = Factor::ldlt(e.as_ref(), &vec![1i8; eq_rows.len()], 1e-12 * scale, 1e-8 * scale).map_err(|e| match e {
                super::sparse::FactorError::NotPositive { pivot } => SolveError::Singular { what: "balance operator K_eK_eᵀ", pivot },
                e => super::factor_too_large(
                    &e,
                    "projector ADMM (balance operator K_eK_eᵀ)",
                    sys.unknowns.len(),
                    "run on fewer grains or a machine with more memory, or raise GRAINFORCE_MEMORY_BUDGET if other programs will not need the memory",
                ),
            })?;
            Some(f)
        };
        let blocks: Vec<(usize, usize)> = sys.contact_unknowns.iter().filter(|&&(_, nu)| nu > 0).map(|&(f, nu)| (f, nu as usize)).collect();
        // CᵀC per contact: the cone rows of a contact span exactly its unknowns.
        let mut g = vec![[0.0; 9]; blocks.len()];
        let mut block_of = vec![usize::MAX; sys.unknowns.len()];
        for (bi, &(f, _)) in blocks.iter().enumerate() {
            block_of[f] = bi;
        }
        for r in 0..cr.len() {
            let bi = block_of[cr.first[r]];
            let (s, k) = (cr.start[r], cr.count[r] as usize);
            for a in 0..k {
                for b in 0..k {
                    g[bi][3 * a + b] += cr.coef[s + a] * cr.coef[s + b];
                }
            }
        }
        Ok(Operators { ks, ke, bs, be, e_factor, cr, blocks, g, rho: 0.0, shift })
    }

    /// `out = M v` (`t` is scratch of the stress-row count).
    fn apply(&self, v: &[f64], out: &mut [f64], t: &mut [f64]) {
        self.ks.apply(v, t);
        self.ks.apply_t(t, out);
        let (rho, shift) = (self.rho, self.shift);
        for (bi, &(f, nu)) in self.blocks.iter().enumerate() {
            let g = &self.g[bi];
            for a in 0..nu {
                let y: f64 = (0..nu).map(|b| g[3 * a + b] * v[f + b]).sum();
                out[f + a] += rho * y + shift * v[f + a];
            }
        }
    }

    /// `v ← v − K_eᵀ(K_eK_eᵀ)⁻¹(K_e v − target)`: with `target = 0`, the projection of a direction
    /// onto the null space of `K_e`; with `target = b_e`, the nearest point of the equilibrium set.
    fn project_affine(&self, v: &mut [f64], target: Option<&[f64]>, te: &mut [f64], back: &mut [f64]) {
        let Some(f) = &self.e_factor else { return };
        self.ke.apply(v, te);
        if let Some(b) = target {
            te.iter_mut().zip(b).for_each(|(t, b)| *t -= b);
        }
        f.solve_in_place(te);
        self.ke.apply_t(te, back);
        axpy(-1.0, back, v);
    }

    /// Projected CG on `min ½xᵀMx − rhsᵀx` over `{K_e x = b_e}` from a feasible `x`, to
    /// `‖P(Mx − rhs)‖∞ ≤ tol`.
    fn cg(&self, rhs: &[f64], x: &mut [f64], tol: f64, max_it: usize, s: &mut Scratch) -> usize {
        self.apply(x, &mut s.r, &mut s.t);
        s.r.iter_mut().zip(rhs).for_each(|(r, b)| *r -= b);
        s.g.copy_from_slice(&s.r);
        self.project_affine(&mut s.g, None, &mut s.te, &mut s.back);
        if norm_inf(&s.g) <= tol {
            return 0;
        }
        s.p.iter_mut().zip(&s.g).for_each(|(p, g)| *p = -g);
        let mut rg = dot(&s.r, &s.g);
        for it in 1..=max_it {
            self.apply(&s.p, &mut s.q, &mut s.t);
            let pq = dot(&s.p, &s.q);
            if !(pq > 0.0) || rg <= 0.0 {
                return it;
            }
            let alpha = rg / pq;
            axpy(alpha, &s.p, x);
            axpy(alpha, &s.q, &mut s.r);
            s.g.copy_from_slice(&s.r);
            self.project_affine(&mut s.g, None, &mut s.te, &mut s.back);
            if norm_inf(&s.g) <= tol {
                return it;
            }
            let rg_new = dot(&s.r, &s.g);
            let beta = rg_new / rg;
            rg = rg_new;
            s.p.iter_mut().zip(&s.g).for_each(|(p, g)| *p = -g + beta * *p);
        }
        max_it
    }

    /// `out += scale · Cᵀ y`.
    fn add_ct(&self, y: &[f64], scale: f64, out: &mut [f64]) {
        for r in 0..self.cr.len() {
            let yr = scale * y[r];
            if yr != 0.0 {
                for (j, a) in self.cr.row(r) {
                    out[j] += a * yr;
                }
            }
        }
    }

    /// `C x + c`.
    fn cone_values(&self, x: &[f64], out: &mut [f64]) {
        for (r, o) in out.iter_mut().enumerate() {
            *o = self.cr.row(r).map(|(j, a)| a * x[j]).sum::<f64>() + self.cr.offset[r];
        }
    }
}

struct Scratch {
    r: Vec<f64>,
    g: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
    t: Vec<f64>,
    te: Vec<f64>,
    back: Vec<f64>,
}

/// Solves the conic problem by ADMM; `w` are the row weights, `friction` μ (`None` = no-tension
/// only), `tikhonov` τ.
pub fn solve(sys: &System, fabric: &Fabric, w: &[f64], friction: Option<f64>, tikhonov: f64, params: &AdmmParams) -> Result<AdmmOutput, SolveError> {
    let cr = cone_rows(sys, fabric, friction)?;
    solve_rows(sys, w, &cr, tikhonov, params)
}

/// [`solve`] on prepared cone rows.
pub fn solve_rows(sys: &System, w: &[f64], cr: &ConeRows, tikhonov: f64, params: &AdmmParams) -> Result<AdmmOutput, SolveError> {
    let (n, mc) = (sys.unknowns.len(), cr.len());
    let mut ops = Operators::new(sys, w, cr, 0.0)?;
    let (ms, me) = (ops.bs.len(), ops.be.len());
    // The objective's curvature (median diagonal of K_sᵀW_s²K_s) sets the penalty's scale.
    let hbar = {
        let mut d: Vec<f64> = (0..n).map(|j| ops.ks.column(j).1.iter().map(|x| x * x).sum::<f64>()).filter(|d| *d > 0.0).collect();
        if d.is_empty() {
            1.0
        } else {
            let k = d.len() / 2;
            *d.select_nth_unstable_by(k, f64::total_cmp).1
        }
    };
    let sigma = 1e-8 * hbar;
    ops.shift = tikhonov + sigma;
    let mut rho = hbar;
    let (rho_min, rho_max) = (1e-6 * hbar, 1e6 * hbar);
    ops.rho = rho;
    // q = −K_sᵀW_s²b_s: the objective's gradient at zero, a fixed scale of the dual residual.
    let mut q0 = vec![0.0; n];
    ops.ks.apply_t(&ops.bs, &mut q0);
    let q_inf = norm_inf(&q0);

    let mut s = Scratch { r: vec![0.0; n], g: vec![0.0; n], p: vec![0.0; n], q: vec![0.0; n], t: vec![0.0; ms], te: vec![0.0; me], back: vec![0.0; n] };
    // Start at the nearest equilibrium point to zero.
    let mut x = vec![0.0; n];
    ops.project_affine(&mut x, Some(&ops.be), &mut s.te, &mut s.back);
    let mut cx = vec![0.0; mc];
    ops.cone_values(&x, &mut cx);
    let mut z = cx.clone();
    project(cr, &mut z);
    let mut u = vec![0.0; mc];
    let mut rhs = vec![0.0; n];
    let mut grad = vec![0.0; n];
    let mut tmp = vec![0.0; mc];
    let mut zn = vec![0.0; mc];
    let alpha = params.relaxation;
    let (mut inner, mut r_prim, mut r_dual, mut dual_tol) = (0usize, f64::INFINITY, f64::INFINITY, f64::INFINITY);
    let mut since_adapt = 0;
    for k in 1..=params.max_iterations {
        // 1. x-update on the equilibrium set: M x = K_sᵀW_s²b_s + ρCᵀ(z − u − c) + σx.
        rhs.copy_from_slice(&q0);
        for r in 0..mc {
            tmp[r] = z[r] - u[r] - cr.offset[r];
        }
        ops.add_ct(&tmp, rho, &mut rhs);
        rhs.iter_mut().zip(&x).for_each(|(r, x)| *r += sigma * x);
        // Inexact x-updates: the projected CG residual enters the dual residual directly, so it is
        // kept a fraction of the current one (and needs no more than a tenth of the tolerance).
        let tol = if r_dual.is_finite() { (params.inner_fraction * r_dual).max(0.1 * dual_tol) } else { 1e-3 * norm_inf(&rhs) };
        inner += ops.cg(&rhs, &mut x, tol, params.max_inner, &mut s);
        // Round-off drifts off the equilibrium set: restore it exactly.
        ops.project_affine(&mut x, Some(&ops.be), &mut s.te, &mut s.back);
        // 2. Relaxed cone update and dual update.
        ops.cone_values(&x, &mut cx);
        for r in 0..mc {
            tmp[r] = alpha * cx[r] + (1.0 - alpha) * z[r];
            zn[r] = tmp[r] + u[r];
        }
        project(cr, &mut zn);
        for r in 0..mc {
            u[r] += tmp[r] - zn[r];
        }
        std::mem::swap(&mut z, &mut zn);
        // 3. Residuals: the cone gap, and the projected KKT stationarity P(∇f + Cᵀy).
        r_prim = cx.iter().zip(&z).map(|(c, z)| (c - z).abs()).fold(0.0, f64::max);
        let p_scale = norm_inf(&cx).max(norm_inf(&z)).max(f64::MIN_POSITIVE);
        ops.ks.apply(&x, &mut s.t);
        s.t.iter_mut().zip(&ops.bs).for_each(|(t, b)| *t -= b);
        ops.ks.apply_t(&s.t, &mut grad);
        grad.iter_mut().zip(&x).for_each(|(g, x)| *g += tikhonov * x);
        s.g.iter_mut().for_each(|v| *v = 0.0);
        ops.add_ct(&u, rho, &mut s.g);
        let d_scale = q_inf.max(norm_inf(&s.g)).max(f64::MIN_POSITIVE);
        axpy(1.0, &s.g, &mut grad);
        ops.project_affine(&mut grad, None, &mut s.te, &mut s.back);
        r_dual = norm_inf(&grad);
        if !r_prim.is_finite() || !r_dual.is_finite() {
            return Err(SolveError::Conic { status: "diverged".into(), hint: ": the ADMM iterates are not finite; use --conic-solver clarabel".into() });
        }
        let prim_tol = params.eps_abs + params.eps_rel * p_scale;
        dual_tol = params.eps_abs + params.eps_rel * d_scale;
        if r_prim <= prim_tol && r_dual <= dual_tol {
            return Ok(AdmmOutput { x, iterations: k, inner_iterations: inner, primal_residual: r_prim, dual_residual: r_dual, rho, converged: true, balance: None });
        }
        // 4. Rebalance ρ from the ratio of the relative residuals.
        since_adapt += 1;
        if since_adapt >= params.adapt_every {
            let ratio = ((r_prim / p_scale) / (r_dual / d_scale).max(f64::MIN_POSITIVE)).sqrt();
            if ratio.is_finite() && !(0.2..=5.0).contains(&ratio) {
                let new = (rho * ratio).clamp(rho_min, rho_max);
                u.iter_mut().for_each(|v| *v *= rho / new);
                rho = new;
                ops.rho = rho;
                since_adapt = 0;
            }
        }
    }
    Ok(AdmmOutput { x, iterations: params.max_iterations, inner_iterations: inner, primal_residual: r_prim, dual_residual: r_dual, rho, converged: false, balance: None })
}

/// Projects `v` onto the cones of `cr`, in place (closed form per cone).
pub fn project(cr: &ConeRows, v: &mut [f64]) {
    let mut r = 0;
    for &(kind, len) in &cr.cones {
        let s = &mut v[r..r + len];
        match kind {
            ConeKind::Zero => s.iter_mut().for_each(|x| *x = 0.0),
            ConeKind::NonNegative => s.iter_mut().for_each(|x| *x = x.max(0.0)),
            ConeKind::SecondOrder => {
                let t = s[0];
                let nt = s[1..].iter().map(|x| x * x).sum::<f64>().sqrt();
                if nt <= t {
                    // inside
                } else if nt <= -t {
                    s.iter_mut().for_each(|x| *x = 0.0);
                } else {
                    let a = 0.5 * (t + nt);
                    s[0] = a;
                    let f = a / nt;
                    s[1..].iter_mut().for_each(|x| *x *= f);
                }
            }
        }
        r += len;
    }
}

fn norm_inf(v: &[f64]) -> f64 {
    v.par_chunks(CHUNK).map(|c| c.iter().fold(0.0f64, |m, x| m.max(x.abs()))).reduce(|| 0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_order_projection_is_the_nearest_point() {
        // Inside, polar, and the boundary case against the closed form.
        let cr = ConeRows { cones: vec![(ConeKind::SecondOrder, 3)], ..Default::default() };
        let mut v = [2.0, 1.0, 1.0];
        project(&cr, &mut v);
        assert_eq!(v, [2.0, 1.0, 1.0]);
        let mut v = [-2.0, 1.0, 0.0];
        project(&cr, &mut v);
        assert_eq!(v, [0.0, 0.0, 0.0]);
        let mut v = [0.0, 3.0, 4.0];
        project(&cr, &mut v);
        // ((t + ‖s‖)/2)(1, s/‖s‖) = 2.5 (1, 0.6, 0.8).
        for (a, b) in v.iter().zip([2.5, 1.5, 2.0]) {
            assert!((a - b).abs() < 1e-15);
        }
        // The projection is idempotent and the residual is orthogonal to it.
        let mut w = v;
        project(&cr, &mut w);
        assert_eq!(v, w);
        let d = [0.0 - 2.5, 3.0 - 1.5, 4.0 - 2.0];
        assert!((d[0] * v[0] + d[1] * v[1] + d[2] * v[2]).abs() < 1e-14);
    }
}
