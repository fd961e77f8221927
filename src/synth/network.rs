//! The true force network: mean-field guess, second-order cone program, exact projection onto the
//! equilibrium constraints.
//!
//! Unknowns are written in each contact's local basis, `f_α = Σ_j x_αj b_αj`: for a frictional
//! grain–grain contact `b = (−n, t1, t2)` (2D: `(−n, t)`), so `x_α0 = fn` (compression positive) and
//! `(x_α1, x_α2)` the tangential force; for a frictionless contact and every (smooth) wall contact
//! `b = (−n)` only. The basis is orthonormal, so norms of `x` are norms of forces. Forces are in
//! units of `F0 = max|σ_ii| L0²` (2D: `max|σ_ii| L0 t`) and lever arms in units of `L0` = the mean
//! radius, so that every entry of the constraint matrix is of order one.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use rayon::prelude::*;

use super::pack::Packing;
use super::{Admissibility, GeoContact, Side, SynthError, SynthParams, Wall};
use crate::fabric::Dim;
use crate::tensor::{tangent_basis, Vec3};

/// The equilibrium constraints `K x = rhs` in compressed-column form, with the basis of each
/// contact.
pub(crate) struct Equilibrium {
    pub n_rows: usize,
    /// Rows of each grain's block (rows `g·rows_per_grain ..`); the walls' rows follow the
    /// `n_grains` blocks.
    pub rows_per_grain: usize,
    pub n_grains: usize,
    /// First variable of each contact, and one past the last (len = contacts + 1).
    pub var_start: Vec<usize>,
    /// Basis vectors of each variable.
    pub basis: Vec<Vec3>,
    pub col_ptr: Vec<usize>,
    pub row_idx: Vec<usize>,
    pub val: Vec<f64>,
    pub rhs: Vec<f64>,
}

impl Equilibrium {
    fn n_vars(&self) -> usize {
        self.basis.len()
    }

    /// `K x`.
    fn apply(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.n_rows];
        for c in 0..self.n_vars() {
            for k in self.col_ptr[c]..self.col_ptr[c + 1] {
                out[self.row_idx[k]] += self.val[k] * x[c];
            }
        }
        out
    }

    /// `|K| |x|` (row sums of the magnitudes of the terms): the scale of each row's round-off.
    fn apply_abs(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.n_rows];
        for c in 0..self.n_vars() {
            for k in self.col_ptr[c]..self.col_ptr[c + 1] {
                out[self.row_idx[k]] += (self.val[k] * x[c]).abs();
            }
        }
        out
    }
}

/// Rows of one grain: force balance (N_sd rows), then moment balance (3D: 3 rows, 2D: the z row)
/// when contacts carry tangential forces (normal forces through the centre have no moment, so the
/// frictionless rows would be identically zero).
fn moment_rows(dim: Dim, frictional: bool) -> usize {
    match (frictional, dim) {
        (false, _) => 0,
        (true, Dim::Two) => 1,
        (true, Dim::Three) => 3,
    }
}

/// Builds `K x = rhs`: for grain p, `Σ_α s_pα f_α = 0` and `Σ_α s_pα l_pα × f_α = 0`
/// (`l_pα = x_α − c_p`, METHOD.md); for wall w, `Σ_{α ∈ w} x_α = −n_w · σ · n_w A_w` (its total
/// force `Σ f_α = −(Σ x_α) n_w` equals `σ · n_w A_w`).
pub(crate) fn build(p: &SynthParams, packing: &Packing, contacts: &[GeoContact], walls: &[Wall], f0: f64, l0: f64) -> Equilibrium {
    let dim = p.dim;
    let nd = dim.n();
    let frictional = p.friction > 0.0;
    let nm = moment_rows(dim, frictional);
    let rpg = nd + nm;
    let n_grains = packing.centres.len();
    let n_rows = n_grains * rpg + walls.len();
    let mut var_start = Vec::with_capacity(contacts.len() + 1);
    let mut basis = Vec::new();
    let mut col_ptr = vec![0usize];
    let mut row_idx = Vec::new();
    let mut val = Vec::new();
    for c in contacts {
        var_start.push(basis.len());
        let n = c.normal;
        let bs: Vec<Vec3> = match (c.b, frictional, dim) {
            (Side::Grain(_), true, Dim::Three) => {
                let (t1, t2) = tangent_basis(&n);
                vec![-n, t1, t2]
            }
            (Side::Grain(_), true, Dim::Two) => vec![-n, Vec3::new(-n.y, n.x, 0.0)],
            _ => vec![-n],
        };
        for b in bs {
            let mut push_grain = |g: usize, s: f64| {
                let base = g * rpg;
                for k in 0..nd {
                    if b[k] != 0.0 {
                        row_idx.push(base + k);
                        val.push(s * b[k]);
                    }
                }
                if nm > 0 {
                    let l = (c.point - packing.centres[g]) / l0;
                    let m = l.cross(&b);
                    let comps: &[usize] = if nm == 3 { &[0, 1, 2] } else { &[2] };
                    for (k, &comp) in comps.iter().enumerate() {
                        if m[comp] != 0.0 {
                            row_idx.push(base + nd + k);
                            val.push(s * m[comp]);
                        }
                    }
                }
            };
            push_grain(c.a, 1.0);
            match c.b {
                Side::Grain(g) => push_grain(g, -1.0),
                Side::Wall(w) => {
                    row_idx.push(n_grains * rpg + w);
                    val.push(1.0);
                }
            }
            basis.push(b);
            col_ptr.push(row_idx.len());
        }
    }
    var_start.push(basis.len());
    let mut rhs = vec![0.0; n_rows];
    for (w, wall) in walls.iter().enumerate() {
        let snn = wall.normal.dot(&(p.boundary_stress * wall.normal));
        rhs[n_grains * rpg + w] = -snn * wall.area / f0;
    }
    Equilibrium { n_rows, rows_per_grain: rpg, n_grains, var_start, basis, col_ptr, row_idx, val, rhs }
}

/// Mean-field guess `f_α = σ · n_α A_α` (the traction of the boundary stress on the grain's
/// surface, `A_α` = surface per contact, `4π r²/Z` or `2π r t/Z`, averaged over both grains),
/// in the contact's basis and units of `F0`.
fn guess(p: &SynthParams, packing: &Packing, contacts: &[GeoContact], eq: &Equilibrium, f0: f64) -> Vec<f64> {
    let mut z = vec![0usize; packing.radii.len()];
    for c in contacts {
        z[c.a] += 1;
        if let Side::Grain(b) = c.b {
            z[b] += 1;
        }
    }
    let surf = |g: usize| {
        let r = packing.radii[g];
        let s = match p.dim {
            Dim::Two => 2.0 * std::f64::consts::PI * r * p.thickness,
            Dim::Three => 4.0 * std::f64::consts::PI * r * r,
        };
        s / z[g].max(1) as f64
    };
    let mut x = vec![0.0; eq.n_vars()];
    for (ci, c) in contacts.iter().enumerate() {
        let area = match c.b {
            Side::Grain(b) => 0.5 * (surf(c.a) + surf(b)),
            Side::Wall(_) => surf(c.a),
        };
        let f = p.boundary_stress * c.normal * (area / f0);
        for v in eq.var_start[ci]..eq.var_start[ci + 1] {
            x[v] = eq.basis[v].dot(&f);
        }
    }
    x
}

/// The force network of [`super::generate`], in N, on `grain_a` of each contact.
pub(crate) fn forces(p: &SynthParams, packing: &Packing, contacts: &[GeoContact], walls: &[Wall]) -> Result<Vec<Vec3>, SynthError> {
    let l0 = p.mean_radius;
    let smax = (0..3).map(|i| p.boundary_stress[(i, i)].abs()).fold(0.0, f64::max);
    let f0 = match p.dim {
        Dim::Two => smax * l0 * p.thickness,
        Dim::Three => smax * l0 * l0,
    };
    let eq = build(p, packing, contacts, walls, f0, l0);
    let g = guess(p, packing, contacts, &eq, f0);
    let x = match p.admissibility {
        Admissibility::EquilibriumOnly => {
            let free = vec![true; eq.n_vars()];
            project(&eq, g, &free)?
        }
        Admissibility::Exact => exact(p, &eq, &g, contacts)?,
    };
    Ok((0..contacts.len())
        .map(|ci| {
            let mut f = Vec3::zeros();
            for v in eq.var_start[ci]..eq.var_start[ci + 1] {
                f += eq.basis[v] * (x[v] * f0);
            }
            f
        })
        .collect())
}

/// Solves `min ½‖x − g‖²` subject to `K x = rhs` and the cones, then projects the result
/// exactly onto `K x = rhs`, fixing at zero the contacts the cone program left at its apex.
fn exact(p: &SynthParams, eq: &Equilibrium, g: &[f64], contacts: &[GeoContact]) -> Result<Vec<f64>, SynthError> {
    let nv = eq.n_vars();
    let mu = p.friction;
    let mu_c = p.cone_margin * mu;
    // Equality rows: the non-empty rows of K (rattlers' rows are empty).
    let mut row_used = vec![false; eq.n_rows];
    for &r in &eq.row_idx {
        row_used[r] = true;
    }
    for (r, used) in row_used.iter().enumerate() {
        if !used && eq.rhs[r] != 0.0 {
            return Err(SynthError::Infeasible(format!("constraint row {r} (a wall's total force) has no contact to carry it: use more grains")));
        }
    }
    let mut new_row = vec![usize::MAX; eq.n_rows];
    let mut n_eq = 0;
    for r in 0..eq.n_rows {
        if row_used[r] {
            new_row[r] = n_eq;
            n_eq += 1;
        }
    }
    let (mut ii, mut jj, mut vv) = (Vec::new(), Vec::new(), Vec::new());
    for c in 0..nv {
        for k in eq.col_ptr[c]..eq.col_ptr[c + 1] {
            ii.push(new_row[eq.row_idx[k]]);
            jj.push(c);
            vv.push(eq.val[k]);
        }
    }
    let mut b: Vec<f64> = (0..eq.n_rows).filter(|&r| row_used[r]).map(|r| eq.rhs[r]).collect();
    let mut cones = vec![SupportedConeT::ZeroConeT(n_eq)];
    let mut row = n_eq;
    // Normal-only contacts (walls, or all when frictionless): fn ≥ 0, in one orthant.
    let normal_only: Vec<usize> = (0..contacts.len()).filter(|&ci| eq.var_start[ci + 1] - eq.var_start[ci] == 1).collect();
    for &ci in &normal_only {
        ii.push(row);
        jj.push(eq.var_start[ci]);
        vv.push(-1.0);
        b.push(0.0);
        row += 1;
    }
    if !normal_only.is_empty() {
        cones.push(SupportedConeT::NonnegativeConeT(normal_only.len()));
    }
    // Frictional contacts: (μ' fn, ft) in the second-order cone.
    for ci in 0..contacts.len() {
        let (s, e) = (eq.var_start[ci], eq.var_start[ci + 1]);
        if e - s == 1 {
            continue;
        }
        for v in s..e {
            ii.push(row);
            jj.push(v);
            vv.push(if v == s { -mu_c } else { -1.0 });
            b.push(0.0);
            row += 1;
        }
        cones.push(SupportedConeT::SecondOrderConeT(e - s));
    }
    let a = CscMatrix::new_from_triplets(row, nv, ii, jj, vv);
    let pm = CscMatrix::identity(nv);
    let q: Vec<f64> = g.iter().map(|v| -v).collect();
    let settings = DefaultSettings::<f64> {
        verbose: false,
        // The projection removes the residual afterwards: the default accuracy is enough.
        tol_gap_abs: 1e-8,
        tol_gap_rel: 1e-8,
        tol_feas: 1e-8,
        max_iter: 200,
        ..Default::default()
    };
    let mut solver = DefaultSolver::new(&pm, &q, &a, &b, &cones, settings).map_err(|e| SynthError::Infeasible(format!("clarabel rejected the problem: {e:?}")))?;
    solver.solve();
    let status = solver.solution.status;
    if !matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
        return Err(SynthError::Infeasible(format!(
            "the cone program ended with status {status:?} ({} contacts, μ' = {mu_c}): the packing cannot carry this boundary stress within the cone; try friction > 0, a more isotropic stress or another seed",
            contacts.len()
        )));
    }
    let mut x = solver.solution.x.clone();
    // Contacts left at the cone's apex are set exactly to zero and kept there, so the projection
    // cannot push them out of the cone; then any contact the projection pushed out is fixed at
    // zero too and the projection repeated.
    let xmax = x.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-300);
    let mut free = vec![true; nv];
    for ci in 0..contacts.len() {
        let (s, e) = (eq.var_start[ci], eq.var_start[ci + 1]);
        let norm = x[s..e].iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm < 1e-7 * xmax {
            for v in s..e {
                x[v] = 0.0;
                free[v] = false;
            }
        }
    }
    for _round in 0..8 {
        let y = project(eq, x.clone(), &free)?;
        let mut bad = Vec::new();
        for ci in 0..contacts.len() {
            let (s, e) = (eq.var_start[ci], eq.var_start[ci + 1]);
            if !free[s] {
                continue;
            }
            let fnorm = y[s];
            let ft = y[s + 1..e].iter().map(|v| v * v).sum::<f64>().sqrt();
            if fnorm < 0.0 || ft > mu * fnorm {
                bad.push(ci);
            }
        }
        if bad.is_empty() {
            return Ok(y);
        }
        for ci in bad {
            for v in eq.var_start[ci]..eq.var_start[ci + 1] {
                x[v] = 0.0;
                free[v] = false;
            }
        }
    }
    Err(SynthError::Infeasible("the exact projection keeps pushing contacts out of the cone".into()))
}

/// Order-fixed parallel dot product (chunks summed in order: deterministic for any thread count).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let parts: Vec<f64> = a.par_chunks(8192).zip(b.par_chunks(8192)).map(|(a, b)| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>()).collect();
    parts.iter().sum()
}

/// The block row scaling of [`project`]: for each grain, `W_p = Λ^{-1/2} Uᵀ` from the eigen
/// decomposition `U Λ Uᵀ` of its diagonal block `(K_F K_Fᵀ)_pp` (force and moment rows), with
/// the eigenvalues below `1e-12 λ_max` (a grain with too few contacts to span its rows) replaced
/// by `λ_max`, so that `W` stays non-singular without amplifying round-off; each wall row is
/// scaled by `1/√(K_F K_Fᵀ)_rr`. `W K_F` is then the block-Jacobi preconditioned operator: its
/// rows of each grain are orthonormal where they are independent.
struct BlockScaling {
    /// Rows per grain block.
    b: usize,
    /// Rows covered by the grain blocks (`n_grains · b`).
    grain_rows: usize,
    /// `W_p`, row-major `b × b` per grain.
    w: Vec<f64>,
    /// Scale of each wall row.
    wall: Vec<f64>,
}

impl BlockScaling {
    /// From the free columns of `K` by rows (`row_ptr`, `col_idx`, `rval`; columns increasing
    /// within each row).
    fn new(eq: &Equilibrium, row_ptr: &[usize], col_idx: &[usize], rval: &[f64]) -> BlockScaling {
        let b = eq.rows_per_grain;
        let grain_rows = eq.n_grains * b;
        let row_dot = |i: usize, j: usize| -> f64 {
            let (ri, rj) = (row_ptr[i]..row_ptr[i + 1], row_ptr[j]..row_ptr[j + 1]);
            crate::solve::sparse::sorted_dot(&col_idx[ri.clone()], &rval[ri], &col_idx[rj.clone()], &rval[rj])
        };
        let mut w = vec![0.0; grain_rows * b];
        w.par_chunks_mut(b * b).enumerate().for_each(|(g, wg)| {
            let base = g * b;
            let gm = nalgebra::DMatrix::<f64>::from_fn(b, b, |i, j| row_dot(base + i, base + j));
            // A non-finite block (impossible from a finite packing) would stall the eigen
            // iteration: keep the identity scaling and let the residual checks report it.
            let e = match gm.iter().all(|v| v.is_finite()).then(|| nalgebra::SymmetricEigen::try_new(gm, f64::EPSILON, 1000)).flatten() {
                Some(e) => e,
                None => {
                    for k in 0..b {
                        wg[k * b + k] = 1.0;
                    }
                    return;
                }
            };
            let lmax = e.eigenvalues.iter().fold(0.0f64, |m, v| m.max(*v));
            for k in 0..b {
                let l = e.eigenvalues[k];
                // A rattler's empty block: any non-singular scaling (its rows are zero).
                let d = if lmax <= 0.0 { 1.0 } else if l > 1e-12 * lmax { 1.0 / l.sqrt() } else { 1.0 / lmax.sqrt() };
                for i in 0..b {
                    wg[k * b + i] = d * e.eigenvectors[(i, k)];
                }
            }
        });
        let wall = (grain_rows..eq.n_rows)
            .map(|r| {
                let d = row_dot(r, r);
                if d > 0.0 {
                    1.0 / d.sqrt()
                } else {
                    1.0
                }
            })
            .collect();
        BlockScaling { b, grain_rows, w, wall }
    }

    /// `W v` (`transpose`: `Wᵀ v`).
    fn apply(&self, v: &[f64], transpose: bool) -> Vec<f64> {
        let b = self.b;
        let mut out = vec![0.0; v.len()];
        let (og, ow) = out.split_at_mut(self.grain_rows);
        og.par_chunks_mut(b).zip(v[..self.grain_rows].par_chunks(b)).zip(self.w.par_chunks(b * b)).for_each(|((o, vg), wg)| {
            for i in 0..b {
                let mut s = 0.0;
                for k in 0..b {
                    s += if transpose { wg[k * b + i] } else { wg[i * b + k] } * vg[k];
                }
                o[i] = s;
            }
        });
        for ((o, v), w) in ow.iter_mut().zip(&v[self.grain_rows..]).zip(&self.wall) {
            *o = v * w;
        }
        out
    }
}

/// Minimal-norm correction onto `K x = rhs`, moving only the `free` variables:
/// `x ← x + Δ`, `Δ = argmin ‖Δ‖ subject to K_F Δ = rhs − K x`, i.e. `Δ = K_Fᵀ y` with
/// `K_F K_Fᵀ y = rhs − K x`, found by CGLS on the block-row-scaled least-squares problem
/// `min ‖W(K_F Δ − res)‖` ([`BlockScaling`]: block Jacobi on `K_F K_Fᵀ`; rows are dependent where
/// a grain has fewer unknowns than rows, e.g. one contact; CGLS from zero stays in
/// `range(K_Fᵀ Wᵀ)` = `range(K_Fᵀ)` and so gives the minimal-norm correction whatever the
/// non-singular `W`), with iterative refinement on the true residual until every row is at
/// round-off: `|res_r| ≤ 32 ε (|rhs_r| + Σ_j |K_rj x_j| + max_j |x_j|)`.
///
/// Each CGLS stops when the 2-norm of its recurred scaled residual is a tenth of the root mean
/// square of the rows' scaled round-off levels, or at `1e-13` of its initial normal residual, or
/// when it stalls; then the true residual is recomputed (the refinement corrects the
/// recurrence's drift).
pub(crate) fn project(eq: &Equilibrium, mut x: Vec<f64>, free: &[bool]) -> Result<Vec<f64>, SynthError> {
    let nv = eq.n_vars();
    let nr = eq.n_rows;
    // CSR copy of the free columns, for K u.
    let mut row_ptr = vec![0usize; nr + 1];
    for c in 0..nv {
        if free[c] {
            for k in eq.col_ptr[c]..eq.col_ptr[c + 1] {
                row_ptr[eq.row_idx[k] + 1] += 1;
            }
        }
    }
    for r in 0..nr {
        row_ptr[r + 1] += row_ptr[r];
    }
    let mut fill = row_ptr.clone();
    let mut col_idx = vec![0usize; row_ptr[nr]];
    let mut rval = vec![0.0; row_ptr[nr]];
    for c in 0..nv {
        if free[c] {
            for k in eq.col_ptr[c]..eq.col_ptr[c + 1] {
                let r = eq.row_idx[k];
                col_idx[fill[r]] = c;
                rval[fill[r]] = eq.val[k];
                fill[r] += 1;
            }
        }
    }
    let empty: Vec<bool> = (0..nr).map(|r| row_ptr[r] == row_ptr[r + 1]).collect();
    let scaling = BlockScaling::new(eq, &row_ptr, &col_idx, &rval);
    let kt = |y: &[f64]| -> Vec<f64> {
        (0..nv)
            .into_par_iter()
            .map(|c| if free[c] { (eq.col_ptr[c]..eq.col_ptr[c + 1]).map(|k| eq.val[k] * y[eq.row_idx[k]]).sum() } else { 0.0 })
            .collect()
    };
    let k_mul = |u: &[f64]| -> Vec<f64> { (0..nr).into_par_iter().map(|r| (row_ptr[r]..row_ptr[r + 1]).map(|k| rval[k] * u[col_idx[k]]).sum()).collect() };
    let a_mul = |u: &[f64]| -> Vec<f64> { scaling.apply(&k_mul(u), false) };
    let at_mul = |r: &[f64]| -> Vec<f64> { kt(&scaling.apply(r, true)) };
    let scale = eq.rhs.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let mut best = f64::INFINITY;
    for _outer in 0..8 {
        let kx = eq.apply(&x);
        let res: Vec<f64> = eq.rhs.iter().zip(&kx).map(|(b, k)| b - k).collect();
        for r in 0..nr {
            if empty[r] && res[r].abs() > 1e-12 * scale {
                return Err(SynthError::Infeasible(format!("equilibrium row {r} has no free contact to balance it (a wall without contacts?)")));
            }
        }
        // Round-off level of each row at the current x: of its own terms, and of the largest
        // force (a grain with one contact must end with a zero force, which CGLS reaches only to
        // within the round-off of the network's forces).
        let xs = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let floor: Vec<f64> = eq.apply_abs(&x).iter().zip(&eq.rhs).map(|(a, b)| 32.0 * f64::EPSILON * (a + b.abs() + xs)).collect();
        let at_floor = res.iter().zip(&floor).zip(&empty).all(|((r, f), e)| *e || r.abs() <= *f);
        let rn = res.iter().zip(&empty).fold(0.0f64, |m, (v, e)| if *e { m } else { m.max(v.abs()) });
        let xs = xs.max(1.0);
        if at_floor || rn <= 1e-15 * xs || rn >= best {
            break;
        }
        best = rn;
        // CGLS on min ‖W(K_F Δ − res)‖ from Δ = 0: its iterates stay in range(K_Fᵀ), so it
        // converges to the minimal-norm correction, and unlike CG on K_F K_Fᵀ it does not blow up
        // on the tiny inconsistency left where contacts were fixed at zero.
        // Stop when the scaled residual is a tenth of the round-off level of a typical row
        // (root mean square of the scaled floors): a row-by-row bound in the 2-norm.
        let wf = scaling.apply(&floor, false);
        let target = 0.1 * (dot(&wf, &wf) / nr.max(1) as f64).sqrt();
        let mut rr = scaling.apply(&res, false);
        let mut dx = vec![0.0; nv];
        let mut sv = at_mul(&rr);
        let mut pv = sv.clone();
        let mut gamma = dot(&sv, &sv);
        let g0 = gamma.sqrt();
        let mut best_cg = g0;
        let mut stalled = 0;
        for _it in 0..20_000 {
            if gamma.sqrt() <= 1e-13 * g0 || gamma == 0.0 {
                break;
            }
            let q = a_mul(&pv);
            let qq = dot(&q, &q);
            if qq <= 0.0 {
                break;
            }
            let alpha = gamma / qq;
            dx.par_iter_mut().zip(pv.par_iter()).for_each(|(x, p)| *x += alpha * p);
            rr.par_iter_mut().zip(q.par_iter()).for_each(|(r, q)| *r -= alpha * q);
            if dot(&rr, &rr).sqrt() <= target {
                break;
            }
            sv = at_mul(&rr);
            let gamma_new = dot(&sv, &sv);
            let beta = gamma_new / gamma;
            gamma = gamma_new;
            pv.par_iter_mut().zip(sv.par_iter()).for_each(|(p, s)| *p = s + beta * *p);
            if gamma.sqrt() < 0.5 * best_cg {
                best_cg = gamma.sqrt();
                stalled = 0;
            } else {
                stalled += 1;
                if stalled > 500 {
                    break;
                }
            }
        }
        x.iter_mut().zip(&dx).for_each(|(x, d)| *x += d);
    }
    Ok(x)
}
