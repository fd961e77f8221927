//! The dense SVD path (the paper's Remark 6), for small systems and as a cross-check of the
//! sparse solvers: rank from the singular values, the minimum-norm least-squares solution
//! `x = V Σ⁺ Uᵀ W b`, and the null space from the right singular vectors.

use nalgebra::{DMatrix, DVector};

use super::SolveError;
use crate::assemble::System;

/// Largest number of unknowns the dense path accepts.
pub const DENSE_LIMIT: usize = 4000;

/// Dense weighted least squares by SVD: returns the solution and the singular values
/// (descending).
pub fn lsq(sys: &System, w: &[f64], limit: usize) -> Result<(Vec<f64>, Vec<f64>), SolveError> {
    let n = sys.unknowns.len();
    if n > limit {
        return Err(SolveError::TooLargeForDense { unknowns: n, limit });
    }
    let a = dense_weighted(sys, w);
    let bw = DVector::from_iterator(sys.b.len(), sys.b.iter().zip(w).map(|(b, w)| b * w));
    let svd = a.svd(true, true);
    let smax = svd.singular_values.max();
    let tol = smax * f64::EPSILON * (sys.b.len().max(n) as f64);
    let x = svd.solve(&bw, tol).expect("U and V were computed");
    let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    Ok((x.iter().copied().collect(), sv))
}

/// `W K` as a dense matrix.
pub fn dense_weighted(sys: &System, w: &[f64]) -> DMatrix<f64> {
    let k = sys.k.as_ref();
    let mut a = DMatrix::<f64>::zeros(k.nrows(), k.ncols());
    let (cp, ri, v) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
    for j in 0..k.ncols() {
        for p in cp[j]..cp[j + 1] {
            a[(ri[p], j)] = v[p] * w[ri[p]];
        }
    }
    a
}

/// Numerical rank (singular values above `rel_tol × σ_max`) and condition `σ_max/σ_min`.
pub fn rank_and_condition(sys: &System, w: &[f64], rel_tol: f64) -> (usize, f64) {
    let a = dense_weighted(sys, w);
    let sv = a.singular_values();
    let smax = sv.max();
    let smin = sv.min();
    (sv.iter().filter(|&&s| s > rel_tol * smax).count(), smax / smin)
}
