//! Exact balance after an approximate conic solve: the smallest correction of the forces that
//! balances every grain, moved only along the directions in which each contact's cone allows it.
//!
//! The ADMM over grains ([`super::consensus`]) balances each grain's own copy of its forces
//! exactly; the consensus `x` agrees with the copies only to the primal residual, so
//! `K_e x − b_e` (Eqs. 1–2 of Andrade & Avila 2011) is of that size. This step solves
//!
//! `min ‖δ‖²`  subject to  `K_e (x + δ) = b_e`,  `δ_c ∈ T_c(x_c)` for every contact `c`,
//!
//! with `T_c` the subspace of moves that keep `x_c` in its cone to first order: everything for a
//! contact strictly inside, the cone's tangent plane at `x_c` for one on the cone's surface (sliding),
//! nothing at the apex (open). With `P` the orthogonal projector onto those subspaces,
//! `δ = P g` with `g` the minimum-norm solution of `K_e P g = b_e − K_e x`, by CGLS with the rows
//! scaled grain by grain by `B_p^(−1/2)`, `B_p` the grain's block of `K_e P K_eᵀ` (its ≤ 6 balance
//! rows against each other: block Jacobi; least squares where a grain cannot be balanced); then every
//! contact is projected back onto its cone (a second-order change for a sliding one), and the
//! step is repeated while the imbalance keeps falling. The correction is of the size of the primal
//! residual, so the stress misfit moves by as little.

use rayon::prelude::*;

use super::consensus::ContactCone;
use super::iterative::{dot, WeightedOperator};
use super::sparse::select_rows;
use crate::assemble::System;

/// CGLS steps per round, at most (a packing of 10⁵ grains needs ~10³).
const CGLS_LIMIT: usize = 20_000;

/// What [`balance`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BalanceReport {
    /// `max |K_e x − b_e|` before and after (scaled units).
    pub before: f64,
    /// After.
    pub after: f64,
    /// Rounds (CGLS solve, then projection onto the cones) taken.
    pub rounds: usize,
    /// CGLS iterations over all rounds.
    pub cgls_iterations: usize,
    /// The largest change of an unknown in one accepted round.
    pub moved: f64,
    /// Balance rows still above `1e-12` of the largest force afterwards: grains the first-order
    /// moves cannot balance (an unfinished iterate whose active set has not settled).
    pub unbalanced_rows: usize,
}

/// A contact's projector onto its first-order admissible moves at `v`, as a dense `nu × nu`
/// matrix (row-major, `nu ≤ 3`). `tol` is the size below which a force counts as zero.
fn move_projector(cone: &ContactCone, v: &[f64], tol: f64) -> [f64; 9] {
    let nu = v.len();
    let mut p = [0.0; 9];
    let identity = |p: &mut [f64; 9]| (0..nu).for_each(|i| p[i * nu + i] = 1.0);
    // I − ννᵀ for a unit ν.
    let plane = |p: &mut [f64; 9], nu_: &[f64; 3]| {
        for i in 0..nu {
            for j in 0..nu {
                p[i * nu + j] = if i == j { 1.0 } else { 0.0 } - nu_[i] * nu_[j];
            }
        }
    };
    let dotv = |a: &[f64; 3]| v.iter().zip(a).map(|(x, a)| x * a).sum::<f64>();
    match *cone {
        ContactCone::Empty => {}
        ContactCone::NonPositive => {
            if v[0] < -tol {
                p[0] = 1.0;
            }
        }
        ContactCone::HalfSpace { a } => {
            if dotv(&a) > tol {
                identity(&mut p);
            } else {
                plane(&mut p, &a);
            }
        }
        ContactCone::Ray { a } => {
            if dotv(&a) > tol {
                for i in 0..nu {
                    for j in 0..nu {
                        p[i * nu + j] = a[i] * a[j];
                    }
                }
            }
        }
        ContactCone::Circular { a, mu } => {
            let s = dotv(&a);
            let mut t = [0.0; 3];
            for (k, x) in v.iter().enumerate() {
                t[k] = x - s * a[k];
            }
            let tn = t.iter().map(|x| x * x).sum::<f64>().sqrt();
            if s <= tol {
                // at the apex: open
            } else if tn < mu * s - tol {
                identity(&mut p);
            } else {
                // The cone's outward normal at v: ∇(|t| − μ s) = t/|t| − μ a.
                let mut g = [0.0; 3];
                for k in 0..nu {
                    g[k] = t[k] / tn.max(f64::MIN_POSITIVE) - mu * a[k];
                }
                let gn = g.iter().map(|x| x * x).sum::<f64>().sqrt();
                g.iter_mut().for_each(|x| *x /= gn);
                plane(&mut p, &g);
            }
        }
    }
    p
}

/// Balances `x` exactly (to `1e-12` of its largest entry) by the smallest admissible correction;
/// `cones[c]` is contact `c`'s cone over its unknowns `sys.contact_unknowns[c]`. Leaves `x` as it
/// was where a round would not lower the imbalance's 2-norm; a grain with no admissible move keeps
/// its own imbalance.
pub fn balance(sys: &System, cones: &[ContactCone], x: &mut [f64]) -> BalanceReport {
    // K_e by rows and by columns, each grain's balance rows together (for the block scaling).
    let mut rows: Vec<usize> = (0..sys.rows.len()).filter(|&i| sys.rows[i].kind.is_equilibrium()).collect();
    rows.sort_by_key(|&i| (sys.rows[i].owner, i));
    let mut groups: Vec<std::ops::Range<usize>> = Vec::new();
    for (k, &i) in rows.iter().enumerate() {
        match groups.last_mut() {
            Some(g) if sys.rows[rows[g.start]].owner == sys.rows[i].owner => g.end = k + 1,
            _ => groups.push(k..k + 1),
        }
    }
    // A grain has at most 3 force and 3 moment rows: the blocks below are 6 × 6 at most.
    debug_assert!(groups.iter().all(|g| g.len() <= 6));
    let e = WeightedOperator::from_csc(select_rows(sys.k.as_ref(), &rows, None).as_ref(), None);
    let (m, n) = (rows.len(), x.len());
    let be: Vec<f64> = rows.iter().map(|&r| sys.b[r]).collect();
    let scale = x.iter().fold(0.0f64, |a, v| a.max(v.abs())).max(f64::MIN_POSITIVE);
    let target = 1e-12 * scale;
    let mut r = vec![0.0; m];
    let residual = |x: &[f64], r: &mut Vec<f64>| {
        e.apply(x, r);
        r.par_iter_mut().zip(&be).for_each(|(ri, b)| *ri = b - *ri);
        r.iter().fold(0.0f64, |a, v| a.max(v.abs()))
    };
    let before = residual(x, &mut r);
    let mut report = BalanceReport { before, after: before, rounds: 0, cgls_iterations: 0, moved: 0.0, unbalanced_rows: 0 };
    let cu = &sys.contact_unknowns;
    let mut proj = vec![[0.0; 9]; cones.len()];
    let (mut t, mut q, mut res) = (vec![0.0; n], vec![0.0; m], vec![0.0; m]);
    let (mut g, mut dirn) = (vec![0.0; n], vec![0.0; n]);
    let mut x_try = x.to_vec();
    // Per grain: S = B^(−1/2) and R = B^(1/2) (pseudo-roots: R S is the projector onto the
    // directions the admissible moves reach).
    let mut blocks: Vec<[f64; 36]> = vec![[0.0; 36]; groups.len()];
    let mut roots: Vec<[f64; 36]> = vec![[0.0; 36]; groups.len()];
    let mut visible = vec![0.0; m];
    let mut raw = vec![0.0; m];
    let mut last = f64::INFINITY;
    let mut unknown_contact = vec![usize::MAX; n];
    for (c, &(f, nu)) in cu.iter().enumerate() {
        (f..f + nu as usize).for_each(|j| unknown_contact[j] = c);
    }
    let mut u = vec![0.0; n];
    // t = P u, unknown by unknown (an unknown of no contact moves freely).
    let apply_p = |proj: &[[f64; 9]], u: &[f64], t: &mut [f64]| {
        t.par_iter_mut().enumerate().for_each(|(j, tj)| {
            let c = unknown_contact[j];
            if c == usize::MAX {
                *tj = u[j];
                return;
            }
            let (f, nu) = (cu[c].0, cu[c].1 as usize);
            let i = j - f;
            *tj = (0..nu).map(|k| proj[c][i * nu + k] * u[f + k]).sum();
        });
    };
    for _ in 0..4 {
        if report.after <= target || (report.rounds > 0 && report.after >= 0.5 * last) {
            break;
        }
        last = report.after;
        proj.par_iter_mut().zip(cones.par_iter()).zip(cu.par_iter()).for_each(|((pc, cone), &(f, nu))| *pc = move_projector(cone, &x[f..f + nu as usize], 1e-9 * scale));
        // Each grain's block of K_e P K_eᵀ (its ≤ 6 balance rows against each other), then the
        // row scaling S = B^(−1/2) block by block (block Jacobi), zero in the directions of a
        // grain with no admissible move.
        let entry = |a: usize, b: usize| {
            let ((ca_, va_), (cb_, vb_)) = (e.row(a), e.row(b));
            let mut s = 0.0;
            for (&ja, &va) in ca_.iter().zip(va_) {
                let ca = unknown_contact[ja as usize];
                for (&jb, &vb) in cb_.iter().zip(vb_) {
                    if ca == usize::MAX {
                        if jb == ja {
                            s += va * vb;
                        }
                    } else if unknown_contact[jb as usize] == ca {
                        let (f, nu) = (cu[ca].0, cu[ca].1 as usize);
                        s += va * proj[ca][(ja as usize - f) * nu + (jb as usize - f)] * vb;
                    }
                }
            }
            s
        };
        blocks.par_iter_mut().zip(groups.par_iter()).for_each(|(bl, g)| {
            let k = g.len();
            for a in 0..k {
                for b in 0..=a {
                    let v = entry(g.start + a, g.start + b);
                    bl[a * k + b] = v;
                    bl[b * k + a] = v;
                }
            }
        });
        let dmax = blocks.iter().zip(&groups).map(|(bl, g)| (0..g.len()).map(|a| bl[a * g.len() + a]).fold(0.0f64, f64::max)).fold(0.0f64, f64::max);
        blocks.par_iter_mut().zip(roots.par_iter_mut()).zip(groups.par_iter()).for_each(|((bl, rt), g)| (*bl, *rt) = roots_of(bl, g.len(), 1e-12 * dmax));
        // CGLS on min ‖S(K_e P g − r)‖ from g = 0: the minimum-norm g (so δ = P g = g is the
        // smallest correction), and the least-squares one where some grain cannot be balanced.
        g.iter_mut().for_each(|v| *v = 0.0);
        apply_blocks(&blocks, &groups, &r, &mut res);
        let grad = |res: &[f64], q: &mut Vec<f64>, u: &mut Vec<f64>, t: &mut Vec<f64>| {
            apply_blocks(&blocks, &groups, res, q);
            e.apply_t(q, u);
            apply_p(&proj, u, t);
            dot(t, t)
        };
        let mut gamma = grad(&res, &mut q, &mut u, &mut t);
        let gamma0 = gamma;
        dirn.copy_from_slice(&t);
        let mut its = 0;
        while its < CGLS_LIMIT && gamma > 1e-28 * gamma0 {
            its += 1;
            e.apply(&dirn, &mut raw);
            apply_blocks(&blocks, &groups, &raw, &mut q);
            let qq = dot(&q, &q);
            if !(qq > 0.0) {
                break;
            }
            let alpha = gamma / qq;
            g.par_iter_mut().zip(&dirn).for_each(|(a, b)| *a += alpha * b);
            res.par_iter_mut().zip(&q).for_each(|(a, b)| *a -= alpha * b);
            // Well below the target, since the projection back onto the cones adds some. The
            // imbalance is measured in the directions the moves reach (R S (r − K_e P g) = R res):
            // the least-squares answer leaves the others.
            apply_blocks(&roots, &groups, &res, &mut visible);
            let worst = visible.par_iter().map(|v| v.abs()).reduce(|| 0.0, f64::max);
            if worst <= 0.1 * target {
                break;
            }
            if its % 20 == 0 {
                super::progress::report(super::progress::SolveProgress::Balance { round: report.rounds + 1, steps: its, imbalance: worst / (0.1 * target) });
            }
            let gamma_new = grad(&res, &mut q, &mut u, &mut t);
            let beta = gamma_new / gamma;
            gamma = gamma_new;
            dirn.par_iter_mut().zip(&t).for_each(|(d, ti)| *d = ti + beta * *d);
        }
        report.cgls_iterations += its;
        // δ = g (in the range of P), then back onto the cones.
        x_try.copy_from_slice(x);
        x_try.iter_mut().zip(&g).for_each(|(a, d)| *a += d);
        for (c, &(f, nu)) in cu.iter().enumerate() {
            cones[c].project(&mut x_try[f..f + nu as usize]);
        }
        let mut r_try = vec![0.0; m];
        let after = residual(&x_try, &mut r_try);
        report.rounds += 1;
        // Judged by the 2-norm: a grain with no admissible move keeps its imbalance (and may hold
        // the largest one) while every other one is balanced.
        let (n2, n2_try) = (dot(&r, &r), dot(&r_try, &r_try));
        if !(n2_try < n2) {
            break;
        }
        let moved = x_try.iter().zip(x.iter()).fold(0.0f64, |a, (u, v)| a.max((u - v).abs()));
        report.moved = report.moved.max(moved);
        x.copy_from_slice(&x_try);
        r = r_try;
        report.after = after;
    }
    report.unbalanced_rows = r.iter().filter(|v| v.abs() > target).count();
    report
}

/// `(B^(−1/2), B^(1/2))` of a symmetric positive semi-definite `k × k` block (row-major,
/// `k ≤ 6`), both over the eigen-directions whose eigenvalue is above `floor` only (pseudo-roots:
/// their product is the projector onto those directions).
fn roots_of(b: &[f64; 36], k: usize, floor: f64) -> ([f64; 36], [f64; 36]) {
    let m = nalgebra::DMatrix::from_fn(k, k, |i, j| b[i * k + j]);
    let eig = nalgebra::SymmetricEigen::new(m);
    let (mut inv, mut root) = ([0.0; 36], [0.0; 36]);
    for (l, &lam) in eig.eigenvalues.iter().enumerate() {
        if !(lam > floor) {
            continue;
        }
        let (fi, fr) = (1.0 / lam.sqrt(), lam.sqrt());
        let v = eig.eigenvectors.column(l);
        for i in 0..k {
            for j in 0..k {
                inv[i * k + j] += fi * v[i] * v[j];
                root[i * k + j] += fr * v[i] * v[j];
            }
        }
    }
    (inv, root)
}

/// `out = S v` for the block-diagonal `S` (`blocks[g]` over the rows `groups[g]`, which are
/// consecutive and cover all rows), in parallel over runs of groups.
fn apply_blocks(blocks: &[[f64; 36]], groups: &[std::ops::Range<usize>], v: &[f64], out: &mut [f64]) {
    const RUN: usize = 1024;
    let mut parts: Vec<(usize, &mut [f64])> = Vec::with_capacity(groups.len() / RUN + 1);
    let mut rest = out;
    for g0 in (0..groups.len()).step_by(RUN) {
        let g1 = (g0 + RUN).min(groups.len());
        let len = groups[g1 - 1].end - groups[g0].start;
        let (head, tail) = rest.split_at_mut(len);
        parts.push((g0, head));
        rest = tail;
    }
    parts.into_par_iter().for_each(|(g0, o)| {
        let base = groups[g0].start;
        for (bl, g) in blocks[g0..].iter().zip(&groups[g0..]).take(RUN) {
            let k = g.len();
            for i in 0..k {
                o[g.start - base + i] = (0..k).map(|j| bl[i * k + j] * v[g.start + j]).sum();
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mat(p: &[f64; 9], nu: usize, v: &[f64]) -> Vec<f64> {
        (0..nu).map(|i| (0..nu).map(|k| p[i * nu + k] * v[k]).sum()).collect()
    }

    #[test]
    fn block_scaling_whitens_each_grain_block() {
        // A full-rank SPD 3×3 block: S B S = I. A rank-2 one (a direction with no admissible
        // move): S B S is the projector onto its range, and S is zero on its null space.
        let full = [4.0, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0];
        let singular = [1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 2.0]; // null space (1, −1, 0)/√2
        let pad = |b: &[f64; 9]| {
            let mut o = [0.0; 36];
            o[..9].copy_from_slice(b);
            o
        };
        let mul = |a: &[f64], b: &[f64]| -> Vec<f64> { (0..9).map(|ij| (0..3).map(|l| a[(ij / 3) * 3 + l] * b[l * 3 + ij % 3]).sum()).collect() };
        let (s, r) = roots_of(&pad(&full), 3, 1e-12);
        let rr = mul(&r[..9], &r[..9]);
        assert!(rr.iter().zip(&full).all(|(a, b)| (a - b).abs() < 1e-13), "R² = B: {rr:?}");
        let sbs = mul(&mul(&s[..9], &full), &s[..9]);
        for (ij, v) in sbs.iter().enumerate() {
            assert!((v - if ij / 3 == ij % 3 { 1.0 } else { 0.0 }).abs() < 1e-14, "{sbs:?}");
        }
        let (s, r) = roots_of(&pad(&singular), 3, 1e-12);
        let sbs = mul(&mul(&s[..9], &singular), &s[..9]);
        let range = [0.5, 0.5, 0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 1.0];
        for (v, p) in sbs.iter().zip(&range) {
            assert!((v - p).abs() < 1e-14, "{sbs:?}");
        }
        let null = [1.0, -1.0, 0.0];
        assert!((0..3).all(|i| (0..3).map(|j| s[i * 3 + j] * null[j]).sum::<f64>().abs() < 1e-14));
        // R S is that projector too: the imbalance the moves can reach.
        let rs = mul(&r[..9], &s[..9]);
        assert!(rs.iter().zip(&range).all(|(a, b)| (a - b).abs() < 1e-14), "{rs:?}");
        // apply_blocks over more groups than one parallel run, with mixed sizes, against the
        // block products written out.
        let sizes: Vec<usize> = (0..2_500).map(|g| [6, 3, 6, 1][g % 4]).collect();
        let mut groups = Vec::new();
        let mut at = 0;
        for &k in &sizes {
            groups.push(at..at + k);
            at += k;
        }
        let blocks: Vec<[f64; 36]> = (0..sizes.len()).map(|g| std::array::from_fn(|i| ((g * 36 + i) % 17) as f64 - 8.0)).collect();
        let v: Vec<f64> = (0..at).map(|i| (i % 13) as f64 * 0.25 - 1.0).collect();
        let mut out = vec![f64::NAN; at];
        apply_blocks(&blocks, &groups, &v, &mut out);
        for (bl, g) in blocks.iter().zip(&groups) {
            let k = g.len();
            for i in 0..k {
                let want: f64 = (0..k).map(|j| bl[i * k + j] * v[g.start + j]).sum();
                assert_eq!(out[g.start + i], want);
            }
        }
    }

    #[test]
    fn move_projectors_span_the_first_order_admissible_moves() {
        let a = [0.0, 0.0, 1.0];
        let mu = 0.5;
        let cone = ContactCone::Circular { a, mu };
        // Sliding, |t| = μ s: P is the orthogonal projector onto the tangent plane, which holds the
        // generator v itself and the azimuthal direction, and not the outward normal.
        let v = [0.3, 0.4, 1.0];
        let p = move_projector(&cone, &v, 1e-12);
        // ∇(|t| − μ s) = t/|t| − μ a = (0.6, 0.8, −0.5).
        let normal = [0.6, 0.8, -mu];
        for (x, y) in mat(&p, 3, &v).iter().zip(&v) {
            assert!((x - y).abs() < 1e-15);
        }
        let azimuth = [-0.8, 0.6, 0.0];
        for (x, y) in mat(&p, 3, &azimuth).iter().zip(&azimuth) {
            assert!((x - y).abs() < 1e-15);
        }
        assert!(mat(&p, 3, &normal).iter().all(|x| x.abs() < 1e-15));
        for i in 0..3 {
            for j in 0..3 {
                assert!((p[i * 3 + j] - p[j * 3 + i]).abs() < 1e-15, "symmetric");
            }
        }
        // Strictly inside: every move; at the apex: none.
        assert_eq!(move_projector(&cone, &[0.1, 0.0, 1.0], 1e-12), [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(move_projector(&cone, &[0.0, 0.0, 0.0], 1e-12), [0.0; 9]);
        // Frictionless with a force: along the normal only; no tension on its plane: in the plane.
        let ray = move_projector(&ContactCone::Ray { a }, &[0.0, 0.0, 2.0], 1e-12);
        assert_eq!(ray, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let half = move_projector(&ContactCone::HalfSpace { a }, &[1.0, 0.0, 0.0], 1e-12);
        assert_eq!(half, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        // A smooth wall in compression moves freely; at zero it does not.
        assert_eq!(move_projector(&ContactCone::NonPositive, &[-1.0], 1e-12)[0], 1.0);
        assert_eq!(move_projector(&ContactCone::NonPositive, &[0.0], 1e-12)[0], 0.0);
    }
}
