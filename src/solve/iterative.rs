//! Iterative least squares: preconditioned conjugate gradients on the normal equations (CGLS)
//! for `min ‖W(Kx − b)‖`, on the scaled system of [`crate::assemble`].
//!
//! CGLS never forms `H = KᵀW²K`: each iteration applies `WK` and `(WK)ᵀ` once (O(nnz(K))), with
//! the residual `r = W(b − Kx)` kept on the rows, which is numerically the stable form of CG on
//! the normal equations (Björck, *Numerical Methods for Least Squares Problems*, §7.4).
//!
//! The preconditioner `M⁻¹ ≈ H⁻¹` exploits the block structure of GEM: every unknown belongs to
//! one contact, every contact to one or two grains, and every grain's 12 (3D) or 6 (2D) rows
//! involve only its own contacts.
//! - [`PreconditionerKind::BlockJacobi`]: `M⁻¹ = Σ_c R_cᵀ H_cc⁻¹ R_c` over contacts (3×3 blocks).
//! - [`PreconditionerKind::GrainSchwarz`]: additive Schwarz over grains,
//!   `M⁻¹ = Σ_p R_pᵀ H_pp⁻¹ R_p`, `R_p` the restriction to the unknowns of grain p's contacts
//!   (≈ 20 in 3D), `H_pp` the principal submatrix of `H` (overlapping: each grain–grain contact
//!   lies in two blocks). `H_pp` is formed from sparse column dot products of `WK` and factorised
//!   once (dense Cholesky).
//!
//! Stopping: the A-norm of the error `‖x* − x_k‖_H = ‖WK(x* − x_k)‖` is estimated from the CG
//! coefficients, `‖e_k‖²_H ≈ Σ_{j=k}^{k+d−1} α_j γ_j` with `γ_j = s_jᵀ M⁻¹ s_j` (Hestenes–Stiefel;
//! Strakoš & Tichý 2002, a lower bound that is tight once convergence is linear). It is compared
//! with [`Tolerance`]: either relative to `‖Wb‖`, or to the noise-induced uncertainty of the
//! solution, whose A-norm is `E‖δx‖²_H = σ_w² · rank(P)` for row noise of standard deviation `σ_w`
//! (`P` the projector on the range of WK; its rank is the number of unknowns): iterating below a
//! small fraction of it changes nothing a scientist can measure.
//!
//! Determinism: mat-vecs are row- or column-wise gathers (each output entry summed in a fixed
//! order) and dot products are summed over fixed chunks in a fixed order, so the answer is
//! bit-identical with 1 or 2 (or any number of) rayon threads.

use rayon::prelude::*;

use crate::assemble::{RowKind, System};
use super::matfree::MatrixFreeOperator;
use super::sparse::sorted_dot;

/// Chunk length of the deterministic parallel reductions.
pub(crate) const CHUNK: usize = 4096;

/// Which preconditioner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PreconditionerKind {
    /// No preconditioning (plain CGLS, as `scipy.sparse.linalg.lsqr`).
    None,
    /// 3×3 (2×2, 1×1) blocks of `H` per contact.
    BlockJacobi,
    /// Additive Schwarz over grains: each grain's contacts as a block.
    GrainSchwarz,
    /// Additive Schwarz over aggregates of grains (a grain and its neighbours, `levels` rings).
    AggregateSchwarz {
        /// Rings of neighbours per aggregate (1: a grain and its contacts' partners).
        levels: usize,
    },
}

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Tolerance {
    /// `‖e‖_H ≤ rtol · ‖Wb‖` (estimated error in the energy norm, relative to the data).
    Relative(f64),
    /// `‖e‖_H ≤ factor · σ_w · √n`: a fraction `factor` of the noise-induced uncertainty of the
    /// solution (`σ_w` the standard deviation of the weighted rows' noise, scaled units; `n` the
    /// number of unknowns).
    Noise {
        /// σ_w (scaled units); see [`noise_level`].
        sigma: f64,
        /// The fraction of the statistical uncertainty tolerated (e.g. 1e-3).
        factor: f64,
    },
}

/// Parameters of the iterative solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterativeParams {
    /// Preconditioner.
    pub preconditioner: PreconditionerKind,
    /// Stopping rule.
    pub tolerance: Tolerance,
    /// Iteration cap (the answer is returned with `converged = false` when reached).
    pub max_iterations: usize,
    /// Delay `d` of the error estimate (iterations summed).
    pub delay: usize,
}

impl Default for IterativeParams {
    /// No preconditioner (measured fastest in time, see `docs/benchmarks.md`),
    /// `‖e‖_H ≤ 1e-12 ‖Wb‖` (1e-9 relative agreement with the direct answer on the generated
    /// packings, whose `cond(K)` is ~150), delay 10.
    fn default() -> Self {
        IterativeParams { preconditioner: PreconditionerKind::None, tolerance: Tolerance::Relative(1e-12), max_iterations: 20_000, delay: 10 }
    }
}

/// What an iterative solve did.
#[derive(Debug, Clone)]
pub struct IterativeOutcome {
    /// Scaled unknowns.
    pub x: Vec<f64>,
    /// CG iterations.
    pub iterations: usize,
    /// The estimated energy-norm error `‖e‖_H` at the returned iterate (an upper estimate: the
    /// estimate for the iterate `d` steps before it).
    pub error_estimate: f64,
    /// The tolerance it was compared with (absolute, scaled units).
    pub threshold: f64,
    /// `‖(WK)ᵀ W(b − Kx)‖ / ‖(WK)ᵀ W b‖` at the returned iterate.
    pub normal_residual: f64,
    /// Whether the stopping rule was met before the iteration cap.
    pub converged: bool,
    /// `√(θ_max/θ_min)` of the Ritz values of `KᵀW²K` on the Krylov space (the eigenvalues of
    /// CG's Lanczos tridiagonal matrix, from its own coefficients): a lower bound on `cond(WK)`
    /// that tightens with the iterations. `None` with a preconditioner (the Ritz values are then
    /// those of the preconditioned operator) or before two iterations.
    pub condition_lower_bound: Option<f64>,
}

/// The lower bound of [`IterativeOutcome::condition_lower_bound`] from CG's step lengths `α_j`
/// and ratios `β_j = γ_{j+1}/γ_j`: the Lanczos matrix has diagonal `1/α_j + β_{j−1}/α_{j−1}` and
/// off-diagonal `√β_j / α_j` (Golub & Van Loan, §11.3).
fn ritz_condition(alphas: &[f64], betas: &[f64]) -> Option<f64> {
    let k = alphas.len();
    if k < 2 {
        return None;
    }
    let diag: Vec<f64> = (0..k).map(|j| 1.0 / alphas[j] + if j > 0 { betas[j - 1] / alphas[j - 1] } else { 0.0 }).collect();
    let off2: Vec<f64> = (0..k - 1).map(|j| betas[j] / (alphas[j] * alphas[j])).collect();
    // Extreme eigenvalues of the symmetric tridiagonal matrix by bisection on Sturm counts (O(k)
    // per count; a dense eigensolver would cost O(k³) after thousands of iterations).
    let count_below = |x: f64| -> usize {
        let mut n = 0;
        let mut d = 1.0;
        for j in 0..k {
            d = diag[j] - x - if j > 0 { off2[j - 1] / d } else { 0.0 };
            if d == 0.0 {
                d = -f64::EPSILON * (diag[j].abs() + x.abs()).max(f64::MIN_POSITIVE);
            }
            if d < 0.0 {
                n += 1;
            }
        }
        n
    };
    let radius = |j: usize| (if j > 0 { off2[j - 1].sqrt() } else { 0.0 }) + if j + 1 < k { off2[j].sqrt() } else { 0.0 };
    let lo0 = (0..k).map(|j| diag[j] - radius(j)).fold(f64::INFINITY, f64::min).min(0.0);
    let hi0 = (0..k).map(|j| diag[j] + radius(j)).fold(0.0f64, f64::max);
    if !(hi0.is_finite() && hi0 > 0.0) {
        return None;
    }
    // The i-th smallest eigenvalue (0-based): the x where count_below(x) passes i.
    let nth = |i: usize| -> f64 {
        let (mut lo, mut hi) = (lo0, hi0);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if count_below(mid) > i {
                hi = mid;
            } else {
                lo = mid;
            }
            if hi - lo <= 1e-13 * hi.abs() {
                break;
            }
        }
        0.5 * (lo + hi)
    };
    let (lmin, lmax) = (nth(0), nth(k - 1));
    (lmin > 0.0 && lmax.is_finite()).then(|| (lmax / lmin).sqrt())
}

/// `σ_w` for [`Tolerance::Noise`]: the root mean square of `w_i · std_i` over the rows with a
/// measured standard deviation (`None` if no row has one). With [`crate::solve::Weighting::Measurement`]
/// it is the median measured std in scaled units.
pub fn noise_level(sys: &System, w: &[f64]) -> Option<f64> {
    let (mut s2, mut n) = (0.0, 0usize);
    for (s, wi) in sys.row_std.iter().zip(w) {
        if let Some(s) = s {
            s2 += (s * wi).powi(2);
            n += 1;
        }
    }
    (n > 0).then(|| (s2 / n as f64).sqrt())
}

/// The weighted operator `WK` stored both by columns (for `(WK)ᵀ r`) and by rows (for `WK p`), so
/// that both products are parallel gathers.
///
/// The iterations are memory-bound (each one streams both copies once), so the copies hold
/// `u32` row and column indices (12 B per non-zero and copy instead of faer's 16 B): 4·10⁹ rows
/// or unknowns would need ~10⁹ grains, far beyond any packing that fits in memory. A contact's
/// columns are not stored as one block with a shared row pattern: with unknowns along the global
/// axes, component `k` touches only the force row `k`, two moment rows and three stress rows of
/// each grain, so the union pattern of a contact's three columns is twice each column's and a
/// blocked copy would stream more bytes, not fewer.
pub struct WeightedOperator {
    nrows: usize,
    ncols: usize,
    /// By columns: `col_ptr[j]..col_ptr[j + 1]` index `row_idx`/`col_val` (rows increasing).
    col_ptr: Vec<usize>,
    row_idx: Vec<u32>,
    col_val: Vec<f64>,
    /// By rows: `row_ptr[i]..row_ptr[i + 1]` index `col_idx`/`row_val` (columns increasing).
    row_ptr: Vec<usize>,
    col_idx: Vec<u32>,
    row_val: Vec<f64>,
}

impl WeightedOperator {
    /// `WK` for the system and weights (`w` one weight per row).
    ///
    /// # Panics
    /// Only if the system has 2³² rows or unknowns or more (see the type's documentation).
    pub fn new(sys: &System, w: &[f64]) -> WeightedOperator {
        Self::from_csc(sys.k.as_ref(), Some(w))
    }

    /// `W A` for any sorted CSC matrix `A` (e.g. a selection of rows of `K`); `None`: `W = I`.
    ///
    /// # Panics
    /// Only if `A` has 2³² rows or columns or more.
    pub fn from_csc(a: faer::sparse::SparseColMatRef<'_, usize, f64>, w: Option<&[f64]>) -> WeightedOperator {
        let (m, n) = (a.nrows(), a.ncols());
        assert!(m <= u32::MAX as usize && n <= u32::MAX as usize, "WeightedOperator: {m} rows × {n} columns exceed u32 indices");
        let (cp, ri, v) = (a.symbolic().col_ptr(), a.symbolic().row_idx(), a.val());
        // faer's columns are sorted, without duplicates (its checked constructor), as the
        // assembly builds them.
        let col_ptr = cp[..=n].to_vec();
        let (lo, hi) = (cp[0], cp[n]);
        let row_idx: Vec<u32> = ri[lo..hi].par_iter().map(|&r| r as u32).collect();
        let col_val: Vec<f64> = ri[lo..hi].par_iter().zip(&v[lo..hi]).map(|(&r, &x)| w.map_or(x, |w| x * w[r])).collect();
        let col_ptr: Vec<usize> = col_ptr.iter().map(|p| p - lo).collect();
        let (row_ptr, col_idx, row_val) = transpose(m, &col_ptr, &row_idx, &col_val);
        WeightedOperator { nrows: m, ncols: n, col_ptr, row_idx, col_val, row_ptr, col_idx, row_val }
    }

    /// Rows.
    pub fn nrows(&self) -> usize {
        self.nrows
    }

    /// Columns (unknowns).
    pub fn ncols(&self) -> usize {
        self.ncols
    }

    /// Stored non-zeros (explicit zeros of `K` included).
    pub fn nnz(&self) -> usize {
        self.col_val.len()
    }

    /// Memory of both copies, bytes.
    pub fn bytes(&self) -> usize {
        2 * 12 * self.nnz() + 8 * (self.col_ptr.len() + self.row_ptr.len())
    }

    /// Column `j`: its rows (increasing) and values.
    pub fn column(&self, j: usize) -> (&[u32], &[f64]) {
        let r = self.col_ptr[j]..self.col_ptr[j + 1];
        (&self.row_idx[r.clone()], &self.col_val[r])
    }

    /// Row `i`: its columns (increasing) and values.
    pub fn row(&self, i: usize) -> (&[u32], &[f64]) {
        let r = self.row_ptr[i]..self.row_ptr[i + 1];
        (&self.col_idx[r.clone()], &self.row_val[r])
    }

    /// `WK` as a faer matrix (a fresh copy, for code that needs one, e.g. export).
    pub fn to_csc(&self) -> faer::sparse::SparseColMat<usize, f64> {
        let row_idx: Vec<usize> = self.row_idx.iter().map(|&r| r as usize).collect();
        let symbolic = faer::sparse::SymbolicSparseColMat::new_checked(self.nrows, self.ncols, self.col_ptr.clone(), None, row_idx);
        faer::sparse::SparseColMat::new(symbolic, self.col_val.clone())
    }

    /// `y = WK x` (parallel over rows).
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        self.apply_norm2(x, y);
    }

    /// `y = WK x`, returning `‖y‖²` computed in the same pass (summed over the fixed chunks of
    /// `dot`, in order: the same bits as `dot(y, y)`).
    pub fn apply_norm2(&self, x: &[f64], y: &mut [f64]) -> f64 {
        compressed_product(&self.row_ptr, &self.col_idx, &self.row_val, x, y)
    }

    /// `x = (WK)ᵀ y` (parallel over columns).
    pub fn apply_t(&self, y: &[f64], x: &mut [f64]) {
        self.apply_t_norm2(y, x);
    }

    /// `x = (WK)ᵀ y`, returning `‖x‖²` computed in the same pass (fixed chunks, as `dot`).
    pub fn apply_t_norm2(&self, y: &[f64], x: &mut [f64]) -> f64 {
        compressed_product(&self.col_ptr, &self.row_idx, &self.col_val, y, x)
    }
}

/// The CSR copy (`row_ptr`, column indices, values) of a CSC matrix with `m` rows, by counting:
/// each row's entries in increasing column order.
pub(crate) fn transpose(m: usize, col_ptr: &[usize], row_idx: &[u32], val: &[f64]) -> (Vec<usize>, Vec<u32>, Vec<f64>) {
    let nnz = row_idx.len();
    let mut row_ptr = vec![0usize; m + 1];
    for &r in row_idx {
        row_ptr[r as usize + 1] += 1;
    }
    for i in 0..m {
        row_ptr[i + 1] += row_ptr[i];
    }
    let mut next = row_ptr[..m].to_vec();
    let mut col_idx = vec![0u32; nnz];
    let mut row_val = vec![0.0; nnz];
    for j in 0..col_ptr.len().saturating_sub(1) {
        for p in col_ptr[j]..col_ptr[j + 1] {
            let r = row_idx[p] as usize;
            col_idx[next[r]] = j as u32;
            row_val[next[r]] = val[p];
            next[r] += 1;
        }
    }
    (row_ptr, col_idx, row_val)
}

/// `out_i = Σ_p val[p] · v[idx[p]]` over `ptr[i]..ptr[i + 1]` (rows of a CSR or, for the
/// transpose, columns of a CSC), in parallel over fixed chunks of `out`; returns `‖out‖²` summed
/// chunk by chunk in order (the same bits as [`dot`]`(out, out)`).
fn compressed_product(ptr: &[usize], idx: &[u32], val: &[f64], v: &[f64], out: &mut [f64]) -> f64 {
    let parts: Vec<f64> = out
        .par_chunks_mut(CHUNK)
        .enumerate()
        .map(|(k, ch)| {
            let mut acc = 0.0;
            for (o, oi) in ch.iter_mut().enumerate() {
                let i = k * CHUNK + o;
                let (p0, p1) = (ptr[i], ptr[i + 1]);
                let mut s = 0.0;
                for (c, a) in idx[p0..p1].iter().zip(&val[p0..p1]) {
                    s += a * v[*c as usize];
                }
                *oi = s;
                acc += s * s;
            }
            acc
        })
        .collect();
    parts.iter().sum()
}

/// A block preconditioner `M⁻¹ = Σ_B R_Bᵀ H_BB⁻¹ R_B` over (possibly overlapping) blocks of
/// unknowns, with each `H_BB` Cholesky-factorised once.
pub struct BlockPreconditioner {
    /// Start of each block in `index` (and of its factor in `factor`, via `fstart`).
    bstart: Vec<usize>,
    /// Unknowns of each block, concatenated.
    index: Vec<usize>,
    /// Start of each block's factor in `factor`.
    fstart: Vec<usize>,
    /// Dense lower Cholesky factors, column-major, concatenated.
    factor: Vec<f64>,
    /// For each unknown: positions (into `index`) of its copies, CSR-style, to gather the
    /// additive contributions in a fixed order.
    cover_ptr: Vec<usize>,
    cover: Vec<usize>,
    /// Blocks whose Cholesky needed a diagonal shift (principal submatrix numerically singular).
    pub shifted: usize,
}

impl BlockPreconditioner {
    /// Builds the blocks' factors from `WK` (`H_BB[i][j] = (WK)_{:,i} · (WK)_{:,j}`, sparse
    /// column dot products).
    pub fn new(op: &WeightedOperator, blocks: Vec<Vec<usize>>) -> BlockPreconditioner {
        let n = op.ncols();
        let mut bstart = Vec::with_capacity(blocks.len() + 1);
        let mut fstart = Vec::with_capacity(blocks.len() + 1);
        bstart.push(0);
        fstart.push(0);
        for b in &blocks {
            bstart.push(bstart.last().unwrap() + b.len());
            fstart.push(fstart.last().unwrap() + b.len() * b.len());
        }
        let index: Vec<usize> = blocks.concat();
        let factors: Vec<(Vec<f64>, bool)> = blocks.par_iter().map(|b| block_factor(op, b)).collect();
        let shifted = factors.iter().filter(|f| f.1).count();
        let factor: Vec<f64> = factors.into_iter().flat_map(|f| f.0).collect();
        let (cover_ptr, cover) = super::sparse::occurrences(&index, n);
        BlockPreconditioner { bstart, index, fstart, factor, cover_ptr, cover, shifted }
    }

    /// Number of blocks.
    pub fn blocks(&self) -> usize {
        self.bstart.len() - 1
    }

    /// Memory of the factors and indices, bytes.
    pub fn bytes(&self) -> usize {
        8 * (self.factor.len() + self.index.len() + self.cover.len() + self.cover_ptr.len() + 2 * self.bstart.len())
    }

    /// Length of the scratch buffer [`BlockPreconditioner::apply`] needs.
    pub fn scratch_len(&self) -> usize {
        self.index.len()
    }

    /// `z = M⁻¹ s`: local solves in parallel (into `local`, of length
    /// [`BlockPreconditioner::scratch_len`]), then each unknown gathers its copies in a fixed
    /// order.
    pub fn apply(&self, s: &[f64], z: &mut [f64], local: &mut [f64]) {
        let nb = self.blocks();
        const GROUP: usize = 256;
        let groups = nb.div_ceil(GROUP);
        let mut slices: Vec<&mut [f64]> = Vec::with_capacity(groups);
        let mut rest: &mut [f64] = &mut *local;
        for g in 0..groups {
            let len = self.bstart[((g + 1) * GROUP).min(nb)] - self.bstart[g * GROUP];
            let (h, t) = rest.split_at_mut(len);
            slices.push(h);
            rest = t;
        }
        slices.into_par_iter().enumerate().for_each(|(g, sl)| {
            let (b0, b1) = (g * GROUP, ((g + 1) * GROUP).min(nb));
            let off = self.bstart[b0];
            for b in b0..b1 {
                let (i0, i1) = (self.bstart[b], self.bstart[b + 1]);
                let m = i1 - i0;
                let y = &mut sl[i0 - off..i1 - off];
                for (yi, &j) in y.iter_mut().zip(&self.index[i0..i1]) {
                    *yi = s[j];
                }
                chol_solve(&self.factor[self.fstart[b]..self.fstart[b] + m * m], m, y);
            }
        });
        let local: &[f64] = local;
        z.par_chunks_mut(CHUNK).enumerate().for_each(|(k, ch)| {
            for (o, zj) in ch.iter_mut().enumerate() {
                let j = k * CHUNK + o;
                let mut acc = 0.0;
                for &pos in &self.cover[self.cover_ptr[j]..self.cover_ptr[j + 1]] {
                    acc += local[pos];
                }
                *zj = acc;
            }
        });
    }
}

/// The Cholesky factor of `H_BB` for the unknowns `b`, and whether a shift was needed.
fn block_factor(op: &WeightedOperator, b: &[usize]) -> (Vec<f64>, bool) {
    let m = b.len();
    let (cp, ri, v) = (&op.col_ptr, &op.row_idx, &op.col_val);
    let mut h = vec![0.0; m * m];
    for (jj, &j) in b.iter().enumerate() {
        for (ii, &i) in b.iter().enumerate().take(jj + 1) {
            let s = sorted_dot(&ri[cp[i]..cp[i + 1]], &v[cp[i]..cp[i + 1]], &ri[cp[j]..cp[j + 1]], &v[cp[j]..cp[j + 1]]);
            h[ii + jj * m] = s;
            h[jj + ii * m] = s;
        }
    }
    let trace: f64 = (0..m).map(|i| h[i + i * m]).sum::<f64>().max(f64::MIN_POSITIVE);
    let mut l = h.clone();
    if chol(&mut l, m) {
        return (l, false);
    }
    // A numerically singular principal block (only with dependent columns): shift it.
    for shift in [1e-12, 1e-9, 1e-6] {
        l.copy_from_slice(&h);
        for i in 0..m {
            l[i + i * m] += shift * trace / m as f64;
        }
        if chol(&mut l, m) {
            return (l, true);
        }
    }
    // Fall back to the diagonal.
    let mut l = vec![0.0; m * m];
    for i in 0..m {
        l[i + i * m] = h[i + i * m].max(trace * 1e-12 / m as f64).sqrt();
    }
    (l, true)
}

/// In-place dense Cholesky `H = LLᵀ` (column-major, lower triangle); false if not positive.
fn chol(a: &mut [f64], m: usize) -> bool {
    for j in 0..m {
        let mut d = a[j + j * m];
        for k in 0..j {
            d -= a[j + k * m] * a[j + k * m];
        }
        if !(d > 0.0) || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        a[j + j * m] = d;
        for i in j + 1..m {
            let mut s = a[i + j * m];
            for k in 0..j {
                s -= a[i + k * m] * a[j + k * m];
            }
            a[i + j * m] = s / d;
        }
    }
    true
}

/// Solves `LLᵀ y = y` in place with the column-major lower factor `l`.
fn chol_solve(l: &[f64], m: usize, y: &mut [f64]) {
    for j in 0..m {
        y[j] /= l[j + j * m];
        let yj = y[j];
        for i in j + 1..m {
            y[i] -= l[i + j * m] * yj;
        }
    }
    for j in (0..m).rev() {
        let mut s = y[j];
        for i in j + 1..m {
            s -= l[i + j * m] * y[i];
        }
        y[j] = s / l[j + j * m];
    }
}

/// Blocks of unknowns per contact (block Jacobi).
pub fn contact_blocks(sys: &System) -> Vec<Vec<usize>> {
    sys.contact_unknowns.iter().filter(|c| c.1 > 0).map(|&(first, n)| (first..first + n as usize).collect()).collect()
}

/// Blocks of unknowns per grain: the unknowns of every contact whose rows touch the grain's
/// force, moment or stress rows (each grain–grain contact lies in two blocks). Unknowns that no
/// grain row touches (none in a valid system) get a block of their own.
pub fn grain_blocks(sys: &System) -> Vec<Vec<usize>> {
    let mut blocks: Vec<Vec<usize>> = vec![Vec::new(); sys.grain_row.len()];
    let mut orphans = Vec::new();
    for (grains, unknowns) in contact_grains(sys) {
        if grains[0] == usize::MAX {
            orphans.push(unknowns.collect());
            continue;
        }
        for g in grains.into_iter().filter(|&g| g != usize::MAX) {
            blocks[g].extend(unknowns.clone());
        }
    }
    blocks.retain(|b| !b.is_empty());
    blocks.extend(orphans);
    blocks
}

/// The grains (dense indices, one or two) of each contact with unknowns, from the rows of its
/// first unknown, and the unknown range of the contact.
fn contact_grains(sys: &System) -> Vec<([usize; 2], std::ops::Range<usize>)> {
    let k = sys.k.as_ref();
    let (cp, ri) = (k.symbolic().col_ptr(), k.symbolic().row_idx());
    sys.contact_unknowns
        .iter()
        .filter(|c| c.1 > 0)
        .map(|&(first, n)| {
            let mut grains: [usize; 2] = [usize::MAX; 2];
            for p in cp[first]..cp[first + 1] {
                let row = sys.rows[ri[p]];
                if matches!(row.kind, RowKind::BoundaryTotal(_)) {
                    continue;
                }
                if grains[0] == usize::MAX {
                    grains[0] = row.owner;
                } else if grains[0] != row.owner && grains[1] == usize::MAX {
                    grains[1] = row.owner;
                }
            }
            (grains, first..first + n as usize)
        })
        .collect()
}

/// Blocks of unknowns per aggregate of grains: greedy aggregation of the contact graph (each
/// aggregate a seed grain and its not yet aggregated neighbours, then `levels − 1` further rings),
/// each block all unknowns of the contacts touching the aggregate (so neighbouring blocks overlap
/// by the contacts between aggregates).
pub fn aggregate_blocks(sys: &System, levels: usize) -> Vec<Vec<usize>> {
    let ng = sys.grain_row.len();
    let cg = contact_grains(sys);
    let mut adj: Vec<Vec<usize>> = vec![Vec::new(); ng];
    for (g, _) in &cg {
        if g[0] != usize::MAX && g[1] != usize::MAX {
            adj[g[0]].push(g[1]);
            adj[g[1]].push(g[0]);
        }
    }
    let mut agg = vec![usize::MAX; ng];
    let mut count = 0;
    for seed in 0..ng {
        if agg[seed] != usize::MAX || adj[seed].is_empty() && sys.grain_row[seed] == usize::MAX {
            continue;
        }
        agg[seed] = count;
        let mut front = vec![seed];
        for _ in 0..levels.max(1) {
            let mut next = Vec::new();
            for &g in &front {
                for &h in &adj[g] {
                    if agg[h] == usize::MAX {
                        agg[h] = count;
                        next.push(h);
                    }
                }
            }
            front = next;
        }
        count += 1;
    }
    let mut blocks: Vec<Vec<usize>> = vec![Vec::new(); count];
    let mut orphans = Vec::new();
    for (g, range) in cg {
        let a0 = if g[0] != usize::MAX { agg[g[0]] } else { usize::MAX };
        let a1 = if g[1] != usize::MAX { agg[g[1]] } else { usize::MAX };
        if a0 == usize::MAX && a1 == usize::MAX {
            orphans.push(range.collect());
            continue;
        }
        if a0 != usize::MAX {
            blocks[a0].extend(range.clone());
        }
        if a1 != usize::MAX && a1 != a0 {
            blocks[a1].extend(range);
        }
    }
    blocks.retain(|b| !b.is_empty());
    blocks.extend(orphans);
    blocks
}

/// Deterministic dot product: fixed chunks summed in parallel, partial sums added in order.
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let parts: Vec<f64> = a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)).map(|(x, y)| x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>()).collect();
    parts.iter().sum()
}

/// `y += α x` (parallel; elementwise, so deterministic).
pub(crate) fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    y.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(yc, xc)| yc.iter_mut().zip(xc).for_each(|(a, b)| *a += alpha * b));
}

/// `WK` as the CGLS applies it: stored ([`WeightedOperator`]) or matrix-free
/// ([`MatrixFreeOperator`]); both give the same products to round-off.
pub enum Operator {
    /// Both compressed copies of `WK`.
    Stored(WeightedOperator),
    /// The regular contacts' blocks recomputed at each product.
    MatrixFree(MatrixFreeOperator),
}

impl Operator {
    /// `WK` for the CGLS without a preconditioner: matrix-free where the system allows it
    /// ([`MatrixFreeOperator::new`]), else stored.
    pub fn new(sys: &System, w: &[f64]) -> Operator {
        MatrixFreeOperator::new(sys, w).map_or_else(|| Operator::Stored(WeightedOperator::new(sys, w)), Operator::MatrixFree)
    }

    /// An estimate (from below) of `λ_max((WK)ᵀWK)` by `iters` steps of the power iteration, from
    /// a fixed pseudo-random start (deterministic).
    pub fn lambda_max(&self, iters: usize) -> f64 {
        let (m, n) = (self.nrows(), self.ncols());
        let mut v = super::start_vector(n, 7);
        let mut kv = vec![0.0; m];
        let mut lam = 0.0;
        for _ in 0..iters {
            let nv = dot(&v, &v).sqrt();
            if !(nv > 0.0) {
                return 0.0;
            }
            v.par_chunks_mut(CHUNK).for_each(|c| c.iter_mut().for_each(|a| *a /= nv));
            lam = self.int_norm2(&v, &mut kv);
            self.int_t_norm2(&kv, &mut v);
        }
        lam
    }

    /// Rows.
    pub fn nrows(&self) -> usize {
        match self {
            Operator::Stored(o) => o.nrows(),
            Operator::MatrixFree(o) => o.nrows(),
        }
    }

    /// Columns (unknowns).
    pub fn ncols(&self) -> usize {
        match self {
            Operator::Stored(o) => o.ncols(),
            Operator::MatrixFree(o) => o.ncols(),
        }
    }

    /// Memory held, bytes.
    pub fn bytes(&self) -> usize {
        match self {
            Operator::Stored(o) => o.bytes(),
            Operator::MatrixFree(o) => o.bytes(),
        }
    }

    /// `y = WK x`.
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        self.apply_norm2(x, y);
    }

    /// `y = WK x`, returning `‖y‖²` (deterministic: fixed chunks in a fixed order).
    pub fn apply_norm2(&self, x: &[f64], y: &mut [f64]) -> f64 {
        match self {
            Operator::Stored(o) => o.apply_norm2(x, y),
            Operator::MatrixFree(o) => o.apply_norm2(x, y),
        }
    }

    /// `x = (WK)ᵀ y`.
    pub fn apply_t(&self, y: &[f64], x: &mut [f64]) {
        self.apply_t_norm2(y, x);
    }

    /// `x = (WK)ᵀ y`, returning `‖x‖²` (deterministic).
    pub fn apply_t_norm2(&self, y: &[f64], x: &mut [f64]) -> f64 {
        match self {
            Operator::Stored(o) => o.apply_t_norm2(y, x),
            Operator::MatrixFree(o) => o.apply_t_norm2(y, x),
        }
    }

    // The CGLS works in the operator's internal order (the identity for the stored operator).

    /// `W b` in the internal order.
    fn weighted_rhs(&self, b: &[f64], w: &[f64]) -> Vec<f64> {
        match self {
            Operator::Stored(_) => b.iter().zip(w).map(|(b, w)| b * w).collect(),
            Operator::MatrixFree(o) => o.rows_to_internal(b, Some(w)),
        }
    }

    fn cols_in(&self, x: &[f64]) -> Vec<f64> {
        match self {
            Operator::Stored(_) => x.to_vec(),
            Operator::MatrixFree(o) => o.cols_to_internal(x),
        }
    }

    fn cols_out(&self, xi: Vec<f64>) -> Vec<f64> {
        match self {
            Operator::Stored(_) => xi,
            Operator::MatrixFree(o) => {
                let mut x = vec![0.0; xi.len()];
                o.cols_from_internal(&xi, &mut x);
                x
            }
        }
    }

    fn int_norm2(&self, x: &[f64], y: &mut [f64]) -> f64 {
        match self {
            Operator::Stored(o) => o.apply_norm2(x, y),
            Operator::MatrixFree(o) => o.apply_internal_norm2(x, y),
        }
    }

    fn int_t_norm2(&self, y: &[f64], x: &mut [f64]) -> f64 {
        match self {
            Operator::Stored(o) => o.apply_t_norm2(y, x),
            Operator::MatrixFree(o) => o.apply_t_internal_norm2(y, x),
        }
    }
}

/// An iterative least-squares solver for one fabric and weighting: `WK` and the preconditioner
/// are built once ([`IterativeSystem::new`], the set-up) and reused for every right-hand side on
/// the same contact graph (Monte-Carlo draws, outlier re-solves, increments whose fabric is
/// unchanged).
pub struct IterativeSystem {
    /// `WK`.
    pub op: Operator,
    /// The row weights `W`.
    pub w: Vec<f64>,
    /// The preconditioner (`None` for plain CGLS).
    pub precond: Option<BlockPreconditioner>,
    /// Parameters.
    pub params: IterativeParams,
}

impl IterativeSystem {
    /// Forms `WK` and builds the preconditioner.
    ///
    /// Without a preconditioner the operator is matrix-free where the system allows it
    /// ([`MatrixFreeOperator`]: 3D, mostly grain–grain contacts); the block preconditioners read
    /// stored columns, so with one `WK` is stored.
    pub fn new(sys: &System, w: &[f64], params: &IterativeParams) -> IterativeSystem {
        let stored = |sys: &System| WeightedOperator::new(sys, w);
        let (op, precond) = match params.preconditioner {
            PreconditionerKind::None => (Operator::new(sys, w), None),
            kind => {
                let op = stored(sys);
                let blocks = match kind {
                    PreconditionerKind::BlockJacobi => contact_blocks(sys),
                    PreconditionerKind::GrainSchwarz => grain_blocks(sys),
                    PreconditionerKind::AggregateSchwarz { levels } => aggregate_blocks(sys, levels),
                    PreconditionerKind::None => unreachable!("handled above"),
                };
                let p = BlockPreconditioner::new(&op, blocks);
                (Operator::Stored(op), Some(p))
            }
        };
        IterativeSystem { op, w: w.to_vec(), precond, params: *params }
    }

    /// As [`IterativeSystem::new`] with `WK` always stored (the reference for the matrix-free
    /// operator, and for benchmarks of the two).
    pub fn new_stored(sys: &System, w: &[f64], params: &IterativeParams) -> IterativeSystem {
        if params.preconditioner != PreconditionerKind::None {
            return Self::new(sys, w, params);
        }
        IterativeSystem { op: Operator::Stored(WeightedOperator::new(sys, w)), w: w.to_vec(), precond: None, params: *params }
    }

    /// Memory held (operator twice, weights, preconditioner), bytes.
    pub fn bytes(&self) -> usize {
        self.op.bytes() + 8 * self.w.len() + self.precond.as_ref().map_or(0, |p| p.bytes())
    }

    /// Least squares for the right-hand side `b` (scaled, unweighted), from zero.
    pub fn solve(&self, b: &[f64]) -> IterativeOutcome {
        self.solve_from(b, None)
    }

    /// Least squares for `b` from the starting guess `x0` (e.g. the previous increment's answer).
    ///
    /// Preconditioned CGLS: `r = W b − WK x`, `s = (WK)ᵀ r`, `z = M⁻¹ s`, `γ = sᵀz`, `p = z`; then
    /// `q = WK p`, `α = γ/‖q‖²`, `x += α p`, `r −= α q`, `s = (WK)ᵀ r`, `z = M⁻¹ s`,
    /// `β = γ'/γ`, `p = z + β p`.
    pub fn solve_from(&self, b: &[f64], x0: Option<&[f64]>) -> IterativeOutcome {
        self.cgls(b, x0, &self.params)
    }

    /// Least squares for `b` from zero with another stopping rule (`params.tolerance`,
    /// `max_iterations`, `delay`; the preconditioner is the one built).
    pub fn solve_with(&self, b: &[f64], params: &IterativeParams) -> IterativeOutcome {
        self.cgls(b, None, params)
    }

    /// The CGLS loop. Per iteration it streams `WK` twice (by rows for `q = WK p` with `‖q‖²`
    /// fused, by columns for `s = (WK)ᵀ r` with `‖s‖²` fused) and makes two vector passes: `r −= α q`
    /// and the fused `x += α p; p = z + β p` (the update of `x` is deferred to the pass that
    /// updates `p`, which reads `p` anyway). Without a preconditioner `z` is `s` itself (no copy).
    fn cgls(&self, b: &[f64], x0: Option<&[f64]>, params: &IterativeParams) -> IterativeOutcome {
        let (m, n) = (self.op.nrows(), self.op.ncols());
        let bw: Vec<f64> = self.op.weighted_rhs(b, &self.w);
        let mut x = x0.map_or_else(|| vec![0.0; n], |x0| self.op.cols_in(x0));
        let mut r = bw.clone();
        let mut q = vec![0.0; m];
        if x0.is_some() {
            self.op.int_norm2(&x, &mut q);
            axpy(-1.0, &q, &mut r);
        }
        let mut s = vec![0.0; n];
        let ss = self.op.int_t_norm2(&r, &mut s);
        // ‖(WK)ᵀ W b‖: the first `s` itself when starting from zero.
        let s0_norm = match x0 {
            None => ss.sqrt(),
            Some(_) => {
                let mut s0 = vec![0.0; n];
                self.op.int_t_norm2(&bw, &mut s0).sqrt()
            }
        }
        .max(f64::MIN_POSITIVE);
        let mut local = vec![0.0; self.precond.as_ref().map_or(0, |p| p.scratch_len())];
        // z = M⁻¹ s, only with a preconditioner (otherwise z is s).
        let mut z = if self.precond.is_some() { vec![0.0; n] } else { Vec::new() };
        let precondition = |s: &[f64], ss: f64, z: &mut [f64], local: &mut [f64]| -> f64 {
            match &self.precond {
                Some(p) => {
                    p.apply(s, z, local);
                    dot(s, z)
                }
                None => ss,
            }
        };
        let mut gamma = precondition(&s, ss, &mut z, &mut local);
        let mut p = if self.precond.is_some() { z.clone() } else { s.clone() };
        let threshold = match params.tolerance {
            Tolerance::Relative(rtol) => rtol * dot(&bw, &bw).sqrt(),
            Tolerance::Noise { sigma, factor } => factor * sigma * (n as f64).sqrt(),
        };
        let d = params.delay.max(1);
        let mut terms: std::collections::VecDeque<f64> = std::collections::VecDeque::with_capacity(d + 1);
        let mut it = 0;
        let mut estimate = f64::INFINITY;
        let mut converged = gamma == 0.0;
        let (mut alphas, mut betas) = (Vec::new(), Vec::new());
        while !converged && it < params.max_iterations {
            let qq = self.op.int_norm2(&p, &mut q);
            if !(qq > 0.0) {
                converged = true;
                break;
            }
            let alpha = gamma / qq;
            alphas.push(alpha);
            axpy(-alpha, &q, &mut r);
            let ss = self.op.int_t_norm2(&r, &mut s);
            let gnew = precondition(&s, ss, &mut z, &mut local);
            it += 1;
            // ‖x_k − x_{k+1}‖²_H = α_k γ_k: the window sum estimates ‖e_{k−d+1}‖²_H.
            terms.push_back(alpha * gamma);
            if terms.len() > d {
                terms.pop_front();
            }
            if terms.len() == d || gnew == 0.0 {
                estimate = terms.iter().sum::<f64>().sqrt();
                if estimate <= threshold || gnew == 0.0 {
                    axpy(alpha, &p, &mut x);
                    converged = true;
                    break;
                }
            }
            let beta = gnew / gamma;
            betas.push(beta);
            gamma = gnew;
            let zs: &[f64] = if self.precond.is_some() { &z } else { &s };
            x.par_chunks_mut(CHUNK).zip(p.par_chunks_mut(CHUNK)).zip(zs.par_chunks(CHUNK)).for_each(|((xc, pc), zc)| {
                for ((xi, pi), zi) in xc.iter_mut().zip(pc.iter_mut()).zip(zc) {
                    *xi += alpha * *pi;
                    *pi = zi + beta * *pi;
                }
            });
        }
        // The true normal residual of the returned iterate (r is recurred: recompute it).
        self.op.int_norm2(&x, &mut q);
        r.copy_from_slice(&bw);
        axpy(-1.0, &q, &mut r);
        let normal_residual = self.op.int_t_norm2(&r, &mut s).sqrt() / s0_norm;
        betas.truncate(alphas.len().saturating_sub(1));
        let condition_lower_bound = if self.precond.is_none() { ritz_condition(&alphas, &betas) } else { None };
        IterativeOutcome { x: self.op.cols_out(x), iterations: it, error_estimate: estimate, threshold, normal_residual, converged, condition_lower_bound }
    }
}

/// One-shot iterative least squares (set-up and solve).
pub fn lsq_iterative(sys: &System, w: &[f64], params: &IterativeParams) -> IterativeOutcome {
    IterativeSystem::new(sys, w, params).solve(&sys.b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ritz_condition_matches_the_dense_eigenvalues_of_the_lanczos_matrix() {
        let k = 40;
        let alphas: Vec<f64> = (0..k).map(|j| 0.5 + 0.4 * ((j as f64) * 0.7).sin().abs()).collect();
        let betas: Vec<f64> = (0..k - 1).map(|j| 0.1 + 0.8 * ((j as f64) * 1.3).cos().abs()).collect();
        let mut t = nalgebra::DMatrix::<f64>::zeros(k, k);
        for j in 0..k {
            t[(j, j)] = 1.0 / alphas[j] + if j > 0 { betas[j - 1] / alphas[j - 1] } else { 0.0 };
            if j + 1 < k {
                t[(j, j + 1)] = betas[j].sqrt() / alphas[j];
                t[(j + 1, j)] = t[(j, j + 1)];
            }
        }
        let ev = nalgebra::SymmetricEigen::new(t).eigenvalues;
        let (lo, hi) = ev.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
        let c = ritz_condition(&alphas, &betas).unwrap();
        assert!((c - (hi / lo).sqrt()).abs() <= 1e-9 * c, "{c} vs {}", (hi / lo).sqrt());
    }

    #[test]
    fn dense_cholesky_solves() {
        // H = [[4, 2, 0], [2, 5, 1], [0, 1, 3]], x = [1, -1, 2] → Hx = [2, -1, 5].
        let mut h = vec![4.0, 2.0, 0.0, 2.0, 5.0, 1.0, 0.0, 1.0, 3.0];
        assert!(chol(&mut h, 3));
        let mut y = vec![2.0, -1.0, 5.0];
        chol_solve(&h, 3, &mut y);
        for (a, b) in y.iter().zip([1.0, -1.0, 2.0]) {
            assert!((a - b).abs() < 1e-14, "{y:?}");
        }
        let mut ind = vec![1.0, 2.0, 2.0, 1.0];
        assert!(!chol(&mut ind, 2));
    }

    #[test]
    fn deterministic_dot_is_order_fixed() {
        let a: Vec<f64> = (0..10_000).map(|i| ((i * 7919) % 1000) as f64 * 1e-3 - 0.4).collect();
        let pool1 = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let pool2 = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let d1 = pool1.install(|| dot(&a, &a));
        let d2 = pool2.install(|| dot(&a, &a));
        assert_eq!(d1.to_bits(), d2.to_bits());
        let exact: f64 = a.iter().map(|x| x * x).sum();
        assert!((d1 - exact).abs() < 1e-9 * exact);
    }
}
