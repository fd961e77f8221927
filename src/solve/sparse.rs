//! Sparse building blocks on faer: the normal matrix `KᵀW²K`, KKT matrices, and Cholesky-type
//! factorisations with explicit (sequential) parallelism, so that results do not depend on the
//! number of threads.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::ldlt::factor::LdltRegularization;
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, CholeskySymbolicParams, LdltRef, LltRef, SymbolicCholesky, SymmetricOrdering};
use faer::sparse::{SparseColMat, SparseColMatRef, SymbolicSparseColMat};
use faer::{Conj, MatMut, Par, Side};
use rayon::prelude::*;
use std::sync::Arc;

/// Row-major (CSR) copy of a CSC matrix: for each row, its (column, value) entries.
pub struct Csr {
    /// Row pointers.
    pub row_ptr: Vec<usize>,
    /// Column of each entry.
    pub col: Vec<usize>,
    /// Value of each entry.
    pub val: Vec<f64>,
}

impl Csr {
    /// Transposes the storage of `a` in O(nnz).
    pub fn from_csc(a: SparseColMatRef<'_, usize, f64>) -> Csr {
        let (m, n) = (a.nrows(), a.ncols());
        let (cp, ri, v) = (a.symbolic().col_ptr(), a.symbolic().row_idx(), a.val());
        let mut row_ptr = vec![0usize; m + 1];
        for &r in ri {
            row_ptr[r + 1] += 1;
        }
        for i in 0..m {
            row_ptr[i + 1] += row_ptr[i];
        }
        let mut next = row_ptr.clone();
        let mut col = vec![0usize; ri.len()];
        let mut val = vec![0.0; ri.len()];
        for j in 0..n {
            for p in cp[j]..cp[j + 1] {
                let r = ri[p];
                col[next[r]] = j;
                val[next[r]] = v[p];
                next[r] += 1;
            }
        }
        Csr { row_ptr, col, val }
    }
}

/// Where each value `0..n` occurs in `items`: positions `pos[ptr[j]..ptr[j + 1]]` (increasing) of
/// the entries equal to `j` (a counting sort, O(len + n)).
pub fn occurrences(items: &[usize], n: usize) -> (Vec<usize>, Vec<usize>) {
    let mut ptr = vec![0usize; n + 1];
    for &j in items {
        ptr[j + 1] += 1;
    }
    for j in 0..n {
        ptr[j + 1] += ptr[j];
    }
    let mut next = ptr.clone();
    let mut pos = vec![0usize; items.len()];
    for (p, &j) in items.iter().enumerate() {
        pos[next[j]] = p;
        next[j] += 1;
    }
    (ptr, pos)
}

/// `Σ a_k b_k` over the indices two sparse vectors share, each given by increasing indices and
/// their values (a merge; summed in index order, so the result is reproducible).
pub fn sorted_dot<I: Ord>(ia: &[I], va: &[f64], ib: &[I], vb: &[f64]) -> f64 {
    let (mut p, mut q, mut s) = (0, 0, 0.0);
    while p < ia.len() && q < ib.len() {
        match ia[p].cmp(&ib[q]) {
            std::cmp::Ordering::Less => p += 1,
            std::cmp::Ordering::Greater => q += 1,
            std::cmp::Ordering::Equal => {
                s += va[p] * vb[q];
                p += 1;
                q += 1;
            }
        }
    }
    s
}

/// The upper triangle of `Aᵀ diag(w²) A + shift·I` as a CSC matrix (Gustavson's algorithm,
/// column by column in parallel; each column is computed in a fixed order, so the result is
/// identical whatever the thread count). `w = None` means unit weights.
pub fn normal_upper(a: SparseColMatRef<'_, usize, f64>, w: Option<&[f64]>, shift: f64) -> SparseColMat<usize, f64> {
    let n = a.ncols();
    let csr = Csr::from_csc(a);
    let (cp, ri, v) = (a.symbolic().col_ptr(), a.symbolic().row_idx(), a.val());
    let cols: Vec<Vec<(usize, f64)>> = (0..n)
        .into_par_iter()
        .map_init(
            || (vec![0.0f64; n], vec![usize::MAX; n], Vec::new()),
            |(acc, mark, pat), j| {
                pat.clear();
                for p in cp[j]..cp[j + 1] {
                    let r = ri[p];
                    let wr = w.map_or(1.0, |w| w[r] * w[r]);
                    let a_rj = v[p] * wr;
                    for q in csr.row_ptr[r]..csr.row_ptr[r + 1] {
                        let i = csr.col[q];
                        if i > j {
                            continue;
                        }
                        if mark[i] != j {
                            mark[i] = j;
                            acc[i] = 0.0;
                            pat.push(i);
                        }
                        acc[i] += a_rj * csr.val[q];
                    }
                }
                if shift != 0.0 && mark[j] != j {
                    mark[j] = j;
                    acc[j] = 0.0;
                    pat.push(j);
                }
                pat.sort_unstable();
                pat.iter().map(|&i| (i, if i == j { acc[i] + shift } else { acc[i] })).collect()
            },
        )
        .collect();
    from_columns(n, n, cols)
}

/// A CSC matrix from sorted columns.
pub fn from_columns(m: usize, n: usize, cols: Vec<Vec<(usize, f64)>>) -> SparseColMat<usize, f64> {
    let nnz: usize = cols.iter().map(Vec::len).sum();
    let mut col_ptr = Vec::with_capacity(n + 1);
    let mut row_idx = Vec::with_capacity(nnz);
    let mut val = Vec::with_capacity(nnz);
    col_ptr.push(0);
    for c in cols {
        for (i, x) in c {
            row_idx.push(i);
            val.push(x);
        }
        col_ptr.push(row_idx.len());
    }
    SparseColMat::new(SymbolicSparseColMat::new_checked(m, n, col_ptr, None, row_idx), val)
}

/// A sparse symmetric factorisation: `LLᵀ` of a positive definite matrix, or `LDLᵀ` of a
/// quasi-definite one (with dynamic regularisation of pivots of the wrong sign).
pub struct Factor {
    /// Shared with every factor of a matrix of the same pattern ([`Factor::llt_reusing`]).
    symbolic: Arc<SymbolicCholesky<usize>>,
    values: Vec<f64>,
    ldlt: bool,
}

/// Why a [`Factor`] was not made.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FactorError {
    /// The matrix is not (numerically) positive definite, or quasi-definite, at this pivot.
    NotPositive {
        /// Pivot index, in the permuted order.
        pivot: usize,
    },
    /// The symbolic analysis says factor and workspace would take `need` bytes, more than the
    /// [`memory_budget`]: refused before the numeric factorisation (which would exhaust memory).
    TooLarge {
        /// Factor and workspace, bytes.
        need: u64,
        /// The budget, bytes.
        budget: u64,
        /// Where the budget came from.
        source: String,
    },
}

/// `Err` if the factor that `symbolic` describes and the numeric factorisation's workspace
/// `scratch` would take more than the [`memory_budget`] (no budget known: no check).
pub fn within_budget(symbolic: &SymbolicCholesky<usize>, scratch: StackReq) -> Result<(), FactorError> {
    let need = (symbolic.len_val() * std::mem::size_of::<f64>() + scratch.size_bytes()) as u64;
    match memory_budget() {
        Some((budget, source)) if need > budget => Err(FactorError::TooLarge { need, budget, source }),
        _ => Ok(()),
    }
}

impl Factor {
    /// Symbolic analysis of the upper triangle of `h`: with the given fill-reducing permutation
    /// (`perm[new] = old`), or AMD.
    pub fn analyse(h: SparseColMatRef<'_, usize, f64>, perm: Option<&[usize]>) -> SymbolicCholesky<usize> {
        let inv: Vec<usize>;
        let ord = match perm {
            Some(fwd) => {
                let mut v = vec![0usize; fwd.len()];
                for (new, &old) in fwd.iter().enumerate() {
                    v[old] = new;
                }
                inv = v;
                SymmetricOrdering::Custom(faer::perm::PermRef::new_checked(fwd, &inv, fwd.len()))
            }
            None => SymmetricOrdering::Amd,
        };
        factorize_symbolic_cholesky(h.symbolic(), Side::Upper, ord, CholeskySymbolicParams::default())
            .expect("symbolic Cholesky analysis of a valid sparse matrix")
    }

    /// The symbolic analysis with the smaller factor of AMD and the permutation `perm` (as
    /// CHOLMOD tries several orderings): AMD alone when `perm` is `None` (or not of `h`'s size).
    /// Both analyses cost a small fraction of the numeric factorisation (0.6 s against 6.9 s at
    /// 10⁵ unknowns), and
    /// neither ordering wins everywhere: nested dissection has a third less fill on 3D packings,
    /// AMD wins on small or thin ones.
    pub fn analyse_best(h: SparseColMatRef<'_, usize, f64>, perm: Option<&[usize]>) -> SymbolicCholesky<usize> {
        let amd = Self::analyse(h, None);
        match perm {
            Some(p) if p.len() == h.nrows() => {
                let nd = Self::analyse(h, Some(p));
                if nd.len_val() < amd.len_val() { nd } else { amd }
            }
            _ => amd,
        }
    }

    /// `LLᵀ` of the symmetric positive definite matrix whose upper triangle is `h` (AMD ordering).
    pub fn llt(h: SparseColMatRef<'_, usize, f64>) -> Result<Factor, FactorError> {
        Self::llt_ordered(h, None)
    }

    /// `LLᵀ` with the ordering of [`Factor::analyse_best`] (AMD or `perm`, the smaller factor).
    pub fn llt_best(h: SparseColMatRef<'_, usize, f64>, perm: Option<&[usize]>) -> Result<Factor, FactorError> {
        Self::llt_reusing(h, Arc::new(Self::analyse_best(h, perm)))
    }

    /// `LLᵀ` with a given fill-reducing permutation (`perm[new] = old`), or AMD. Refused
    /// ([`FactorError::TooLarge`]) before the numeric factorisation if factor and workspace would
    /// exceed the [`memory_budget`].
    pub fn llt_ordered(h: SparseColMatRef<'_, usize, f64>, perm: Option<&[usize]>) -> Result<Factor, FactorError> {
        Self::llt_reusing(h, Arc::new(Self::analyse(h, perm)))
    }

    /// `LLᵀ` of `h` on a symbolic analysis already made for a matrix of `h`'s pattern (only the
    /// numeric factorisation is done, sequentially as every factorisation here). Refused beyond
    /// the [`memory_budget`] as [`Factor::llt_ordered`].
    ///
    /// # Panics
    /// If `symbolic` was not made for `h`'s dimension (a pattern mismatch is the caller's bug).
    pub fn llt_reusing(h: SparseColMatRef<'_, usize, f64>, symbolic: Arc<SymbolicCholesky<usize>>) -> Result<Factor, FactorError> {
        assert_eq!(symbolic.nrows(), h.nrows(), "symbolic analysis of another matrix");
        let par = Par::Seq;
        let scratch = symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default());
        within_budget(&symbolic, scratch)?;
        let mut values = vec![0.0; symbolic.len_val()];
        let mut mem = MemBuffer::new(scratch);
        let res = symbolic.factorize_numeric_llt(
            &mut values,
            h,
            Side::Upper,
            LltRegularization { dynamic_regularization_delta: 0.0, dynamic_regularization_epsilon: 0.0 },
            par,
            MemStack::new(&mut mem),
            Default::default(),
        );
        match res {
            Ok(_) => Ok(Factor { symbolic, values, ldlt: false }),
            Err(faer::linalg::solvers::LltError::NonPositivePivot { index }) => Err(FactorError::NotPositive { pivot: index }),
        }
    }

    /// The symbolic analysis, for a factorisation of another matrix of the same pattern.
    pub fn symbolic(&self) -> &Arc<SymbolicCholesky<usize>> {
        &self.symbolic
    }

    /// `LDLᵀ` of the symmetric quasi-definite matrix whose upper triangle is `h`; `signs[i]` is the
    /// expected sign of pivot i (+1 for primal, −1 for dual variables). Pivots of the wrong sign or
    /// smaller than `eps` are replaced by `±delta`. A zero pivot can remain only if `delta` is zero
    /// (or the matrix is not finite): then the error names the pivot. Refused, as
    /// [`Factor::llt_ordered`], beyond the [`memory_budget`].
    pub fn ldlt(h: SparseColMatRef<'_, usize, f64>, signs: &[i8], eps: f64, delta: f64) -> Result<Factor, FactorError> {
        Self::ldlt_best(h, None, signs, eps, delta)
    }

    /// [`Factor::ldlt`] in the order of [`Factor::analyse_best`] (the smaller factor of AMD and
    /// `perm`; `signs` stay in `h`'s own order). A quasi-definite matrix has an `LDLᵀ` in every
    /// order, so the choice is free.
    pub fn ldlt_best(h: SparseColMatRef<'_, usize, f64>, perm: Option<&[usize]>, signs: &[i8], eps: f64, delta: f64) -> Result<Factor, FactorError> {
        let symbolic = Self::analyse_best(h, perm);
        let par = Par::Seq;
        let scratch = symbolic.factorize_numeric_ldlt_scratch::<f64>(par, Default::default());
        within_budget(&symbolic, scratch)?;
        let mut values = vec![0.0; symbolic.len_val()];
        let mut mem = MemBuffer::new(scratch);
        let res = symbolic.factorize_numeric_ldlt(
            &mut values,
            h,
            Side::Upper,
            LdltRegularization { dynamic_regularization_signs: Some(signs), dynamic_regularization_delta: delta, dynamic_regularization_epsilon: eps },
            par,
            MemStack::new(&mut mem),
            Default::default(),
        );
        match res {
            Ok(_) => Ok(Factor { symbolic: Arc::new(symbolic), values, ldlt: true }),
            Err(faer::linalg::solvers::LdltError::ZeroPivot { index }) => Err(FactorError::NotPositive { pivot: index }),
        }
    }

    /// Solves `H x = rhs` in place.
    pub fn solve_in_place(&self, rhs: &mut [f64]) {
        let n = rhs.len();
        self.solve_columns_in_place(MatMut::from_column_major_slice_mut(rhs, n, 1));
    }

    /// Solves `H X = R` in place for the columns of `x` (sequential: callers parallelise over
    /// blocks of columns).
    pub fn solve_columns_in_place(&self, x: MatMut<'_, f64>) {
        let par = Par::Seq;
        let mut mem = MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(x.ncols(), par));
        let stack = MemStack::new(&mut mem);
        if self.ldlt {
            LdltRef::new(&self.symbolic, &self.values).solve_in_place_with_conj(Conj::No, x, par, stack);
        } else {
            LltRef::new(&self.symbolic, &self.values).solve_in_place_with_conj(Conj::No, x, par, stack);
        }
    }

    /// Number of non-zeros of the factor (memory: 8 bytes each).
    pub fn factor_nnz(&self) -> usize {
        self.values.len()
    }
}

/// `y = A x` for CSC `a`.
pub fn matvec(a: SparseColMatRef<'_, usize, f64>, x: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; a.nrows()];
    let (cp, ri, v) = (a.symbolic().col_ptr(), a.symbolic().row_idx(), a.val());
    for j in 0..a.ncols() {
        let xj = x[j];
        if xj != 0.0 {
            for p in cp[j]..cp[j + 1] {
                y[ri[p]] += v[p] * xj;
            }
        }
    }
    y
}

/// `x = Aᵀ y` for CSC `a`.
pub fn matvec_t(a: SparseColMatRef<'_, usize, f64>, y: &[f64]) -> Vec<f64> {
    let (cp, ri, v) = (a.symbolic().col_ptr(), a.symbolic().row_idx(), a.val());
    (0..a.ncols()).map(|j| (cp[j]..cp[j + 1]).map(|p| v[p] * y[ri[p]]).sum()).collect()
}

/// The rows `rows` of `a` (CSC), keeping their order, optionally scaled by `w[row]`.
pub fn select_rows(a: SparseColMatRef<'_, usize, f64>, rows: &[usize], w: Option<&[f64]>) -> SparseColMat<usize, f64> {
    let mut newrow = vec![usize::MAX; a.nrows()];
    for (k, &r) in rows.iter().enumerate() {
        newrow[r] = k;
    }
    let (cp, ri, v) = (a.symbolic().col_ptr(), a.symbolic().row_idx(), a.val());
    let cols = (0..a.ncols())
        .map(|j| {
            let mut c: Vec<(usize, f64)> = (cp[j]..cp[j + 1])
                .filter(|&p| newrow[ri[p]] != usize::MAX)
                .map(|p| (newrow[ri[p]], v[p] * w.map_or(1.0, |w| w[ri[p]])))
                .collect();
            c.sort_unstable_by_key(|e| e.0);
            c
        })
        .collect();
    from_columns(rows.len(), a.ncols(), cols)
}

/// Euclidean norm.
pub fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[cfg(test)]
mod tests {
    use super::parse_bytes;

    #[test]
    fn byte_sizes_parse_with_binary_suffixes() {
        assert_eq!(parse_bytes("512M"), Some(512 << 20));
        assert_eq!(parse_bytes("1.5g"), Some(3 << 29));
        assert_eq!(parse_bytes(" 2048 "), Some(2048));
        assert_eq!(parse_bytes("8 G"), Some(8 << 30));
        for bad in ["", "G", "-1G", "lots", "NaNM"] {
            assert_eq!(parse_bytes(bad), None, "{bad:?}");
        }
        assert_eq!(super::human_bytes(65536), "64 KiB");
        assert_eq!(super::human_bytes(3 << 29), "1.5 GiB");
        assert_eq!(super::human_bytes(700 << 20), "700 MiB");
    }

    use super::*;

    fn small() -> SparseColMat<usize, f64> {
        // 4×3 with a known normal matrix.
        from_columns(4, 3, vec![vec![(0, 1.0), (2, 2.0)], vec![(1, 3.0), (2, -1.0)], vec![(0, 0.5), (3, 4.0)]])
    }

    #[test]
    fn normal_matrix_matches_dense() {
        let a = small();
        let w = [1.0, 2.0, 0.5, 1.5];
        let h = normal_upper(a.as_ref(), Some(&w), 0.25);
        let d = a.to_dense();
        let mut ad = d.clone();
        for i in 0..4 {
            for j in 0..3 {
                ad[(i, j)] *= w[i] * w[i];
            }
        }
        let hd = d.transpose() * ad;
        let hs = h.to_dense();
        for i in 0..3 {
            for j in i..3 {
                let e = hd[(i, j)] + if i == j { 0.25 } else { 0.0 };
                assert!((hs[(i, j)] - e).abs() < 1e-14, "{i},{j}");
            }
        }
    }

    #[test]
    fn llt_solves_and_detects_indefinite() {
        let a = small();
        let h = normal_upper(a.as_ref(), None, 0.0);
        let f = Factor::llt(h.as_ref()).unwrap();
        let x_true = [1.0, -2.0, 0.5];
        let ax = matvec(a.as_ref(), &x_true);
        let mut rhs = matvec_t(a.as_ref(), &ax);
        f.solve_in_place(&mut rhs);
        for k in 0..3 {
            assert!((rhs[k] - x_true[k]).abs() < 1e-12);
        }
        // A matrix with a negative pivot is rejected.
        let ind = from_columns(2, 2, vec![vec![(0, 1.0)], vec![(0, 2.0), (1, 1.0)]]);
        assert!(Factor::llt(ind.as_ref()).is_err());
    }

    #[test]
    fn ldlt_regularises_small_pivots_and_reports_a_zero_one() {
        // [[1, 0], [0, 0]]: the second pivot is replaced by +δ when δ > 0 …
        let h = from_columns(2, 2, vec![vec![(0, 1.0)], vec![(1, 0.0)]]);
        let f = Factor::ldlt(h.as_ref(), &[1, 1], 1e-12, 1e-8).unwrap();
        let mut rhs = vec![2.0, 1e-8];
        f.solve_in_place(&mut rhs);
        assert!((rhs[0] - 2.0).abs() < 1e-15 && (rhs[1] - 1.0).abs() < 1e-12, "{rhs:?}");
        // … and is an error (not a panic) without regularisation.
        assert!(Factor::ldlt(h.as_ref(), &[1, 1], 0.0, 0.0).is_err());
    }
}

/// The bytes a sparse factorisation may take, and where that number came from: the environment
/// variable `GRAINFORCE_MEMORY_BUDGET` (bytes, with an optional `K`, `M`, `G` or `T` suffix,
/// powers of 1024: to stay below a share of a node), else three quarters of the memory Linux
/// reports available (`MemAvailable` in `/proc/meminfo`); `None` if neither is known (no check).
pub fn memory_budget() -> Option<(u64, String)> {
    if let Ok(v) = std::env::var("GRAINFORCE_MEMORY_BUDGET") {
        return match parse_bytes(&v) {
            Some(b) => Some((b, format!("GRAINFORCE_MEMORY_BUDGET={v}"))),
            None => {
                eprintln!("warning: GRAINFORCE_MEMORY_BUDGET={v:?} is not a size such as 8G or 512M; ignored");
                available_budget()
            }
        };
    }
    available_budget()
}

fn available_budget() -> Option<(u64, String)> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: u64 = info.lines().find_map(|l| l.strip_prefix("MemAvailable:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some((kib * 1024 / 4 * 3, format!("3/4 of the {:.1} GiB available", kib as f64 / (1024.0 * 1024.0))))
}

/// `"512M"` → 512 MiB in bytes; plain numbers are bytes.
pub fn parse_bytes(v: &str) -> Option<u64> {
    let v = v.trim();
    let (num, mult) = match v.char_indices().last()? {
        (i, 'k' | 'K') => (&v[..i], 1u64 << 10),
        (i, 'm' | 'M') => (&v[..i], 1 << 20),
        (i, 'g' | 'G') => (&v[..i], 1 << 30),
        (i, 't' | 'T') => (&v[..i], 1 << 40),
        _ => (v, 1),
    };
    let x: f64 = num.trim().parse().ok()?;
    (x.is_finite() && x >= 0.0).then(|| (x * mult as f64) as u64)
}

/// `bytes` for a message: `"3.4 GiB"`, `"512 MiB"`, `"64 KiB"`.
pub fn human_bytes(bytes: u64) -> String {
    let b = bytes as f64;
    match bytes {
        0..1024 => format!("{bytes} B"),
        1024..1_048_576 => format!("{:.0} KiB", b / 1024.0),
        1_048_576..1_073_741_824 => format!("{:.0} MiB", b / 1_048_576.0),
        _ => format!("{:.1} GiB", b / 1_073_741_824.0),
    }
}
