//! The dense SVD path (the paper's Remark 6), for small systems and as a cross-check of the
//! sparse solvers: rank from the singular values, the minimum-norm least-squares solution
//! `x = V Σ⁺ Uᵀ W b`, and the null space from the right singular vectors.
//!
//! The SVD is faer's. nalgebra's (used here before) loses accuracy on some matrices
//! (dimforge/nalgebra#1172, open): on a 4×4×4 lattice's 576 × 528 weighted `K`, of condition 7.8,
//! `U Σ Vᵀ` was 2e-4 away from `K` and the answer 2e-6 (relative) from the sparse QR's; the test
//! `sparse_qr_and_normal_and_dense_agree_with_noise` is that case.

use faer::Mat;

use super::SolveError;
use crate::assemble::System;

/// Largest number of unknowns the dense path accepts.
pub const DENSE_LIMIT: usize = 4000;

/// Dense weighted least squares by SVD: returns the minimum-norm solution (singular values
/// below `σ_max · ε · max(m, n)` are dropped) and the singular values (descending).
pub fn lsq(sys: &System, w: &[f64], limit: usize) -> Result<(Vec<f64>, Vec<f64>), SolveError> {
    let n = sys.unknowns.len();
    if n > limit {
        return Err(SolveError::TooLargeForDense { unknowns: n, limit });
    }
    let a = dense_weighted(sys, w);
    let m = a.nrows();
    let bw: Vec<f64> = sys.b.iter().zip(w).map(|(b, w)| b * w).collect();
    let svd = a.thin_svd().map_err(|_| SolveError::DenseSvdFailed { rows: m, unknowns: n })?;
    let s = svd.S().column_vector();
    let sv: Vec<f64> = (0..s.nrows()).map(|k| s[k]).collect();
    let smax = sv.iter().fold(0.0f64, |a, &b| a.max(b));
    let (x, _) = svd_solve(&svd, &bw, smax * f64::EPSILON * (m.max(n) as f64));
    let mut sorted = sv;
    sorted.sort_by(|a, b| b.total_cmp(a));
    Ok((x, sorted))
}

/// The minimum-norm least-squares solution `x = Σ_{σ_k > tol} v_k (u_k·b)/σ_k` from the thin SVD
/// `A = U Σ Vᵀ`, and the indices `k` it kept (their `v_k` span the range of `Aᵀ`).
pub(crate) fn svd_solve(svd: &faer::linalg::solvers::Svd<f64>, b: &[f64], tol: f64) -> (Vec<f64>, Vec<usize>) {
    let (u, s, v) = (svd.U(), svd.S().column_vector(), svd.V());
    let keep: Vec<usize> = (0..s.nrows()).filter(|&k| s[k] > tol).collect();
    let mut x = vec![0.0; v.nrows()];
    for &k in &keep {
        let c = (0..u.nrows()).map(|i| u[(i, k)] * b[i]).sum::<f64>() / s[k];
        for (j, xj) in x.iter_mut().enumerate() {
            *xj += c * v[(j, k)];
        }
    }
    (x, keep)
}

/// `W K` as a dense matrix.
pub fn dense_weighted(sys: &System, w: &[f64]) -> Mat<f64> {
    let k = sys.k.as_ref();
    let mut a = Mat::<f64>::zeros(k.nrows(), k.ncols());
    let (cp, ri, v) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
    for j in 0..k.ncols() {
        for p in cp[j]..cp[j + 1] {
            a[(ri[p], j)] = v[p] * w[ri[p]];
        }
    }
    a
}

/// Numerical rank (singular values above `rel_tol × σ_max`) and condition `σ_max/σ_min`
/// (`None` if the SVD did not converge).
pub fn rank_and_condition(sys: &System, w: &[f64], rel_tol: f64) -> Option<(usize, f64)> {
    let sv = dense_weighted(sys, w).singular_values().ok()?;
    let smax = sv.iter().fold(0.0f64, |a, &b| a.max(b));
    let smin = sv.iter().fold(f64::INFINITY, |a, &b| a.min(b));
    Some((sv.iter().filter(|&&s| s > rel_tol * smax).count(), smax / smin))
}
