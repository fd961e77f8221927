//! Factorisations kept across the solves of a run, for increments whose weighted normal matrix is
//! unchanged (issue 8: "reuse of symbolic analysis … across increments whose contact graph is
//! unchanged").
//!
//! A campaign often has one CT fabric and a 3DXRD strain map per increment: every increment then
//! assembles the same `K`, and with the same stated stds the same weights, so the same
//! `H = KᵀW²K`. Within one increment the least-squares solve and the fit of
//! [`crate::diagnostics::fit_and_flag`] factorise that same `H` too. [`FactorCache::llt`] keys a
//! factor by `H` itself, its pattern and its values:
//! - the same `H`, bit for bit: the factor is shared (no work). The assembly makes that case
//!   common: its force scale is a power of two, so increments with the same fabric and stds
//!   assemble bit-identical `K` and weights whatever their stresses;
//! - the same pattern, other values (other stds, or stress rows of other grains dropped): the
//!   symbolic analysis (ordering, elimination tree, supernodes) is shared and only the numeric
//!   factorisation is done;
//! - otherwise a new factorisation.
//!
//! With a kept factor, the rank analysis made with it is kept too ([`FactorCache::rank`]), for the
//! same `W K` bit for bit and the same condition limit.
//!
//! Every factor is made the same way (the smaller factor of AMD and the ordering offered,
//! sequential numeric factorisation), and is shared only with a call offering the same ordering,
//! so a kept factor is the one a new factorisation would give, bit for bit: results do not depend
//! on which increment ran first, or on which thread.
//!
//! Memory: at most [`FactorCache::new`]'s `capacity` entries, each `H` (the key) and its factor;
//! the least recently used goes first, except the one reused last. Before a new factorisation
//! the cache lets go of all but `capacity − 1` entries, so that a stale factor does not take the
//! memory the new one needs, and a factor larger than a quarter of the
//! [`super::sparse::memory_budget`] is not kept at all.
//!
//! A factorisation in progress is known to the cache: a thread that asks for the same `H`
//! meanwhile waits for it instead of making a second copy (the two workers of a run start on two
//! increments of one fabric at once, and used to factorise the same matrix side by side: twice
//! the memory of a factor, for nothing).

use std::sync::{Arc, Condvar, Mutex};

use faer::sparse::{SparseColMat, SparseColMatRef};

use super::sparse::{memory_budget, Factor, FactorError};
use super::RankReport;

/// How the factorisations asked of a [`FactorCache`] were made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReuseCounts {
    /// Factorised from nothing (ordering, symbolic and numeric).
    pub factorised: usize,
    /// Numeric factorisation on a kept symbolic analysis (same pattern, other values).
    pub numeric_only: usize,
    /// A kept factor of the same matrix (no work).
    pub reused: usize,
}

struct Entry {
    /// The key: the upper triangle that was factorised, and the ordering offered with it.
    h: SparseColMat<usize, f64>,
    order: Option<Vec<usize>>,
    factor: Arc<Factor>,
    /// When it was last reused (a tick of the cache's clock; 0: never).
    last_hit: u64,
    /// The rank analysis made with this factor: for `W K` (bit for bit) and the condition limit.
    rank: Option<(SparseColMat<usize, f64>, u64, RankReport)>,
}

/// Lets go of entries until at most `keep` are left, the least recently used first (`entries`
/// is in order of use, most recent last), but the one reused last goes only if it is alone: it is
/// the one likely to be asked for again (an increment's full normal matrix, which the fit reuses
/// right after the solve made it), and the flagging's re-solves, each of a matrix used once, must
/// not push it out.
fn evict(entries: &mut Vec<Entry>, keep: usize) {
    while entries.len() > keep {
        let protected = entries.iter().enumerate().filter(|(_, e)| e.last_hit > 0).max_by_key(|(_, e)| e.last_hit).map(|(k, _)| k);
        let k = (0..entries.len()).find(|&k| Some(k) != protected).unwrap_or(0);
        entries.remove(k);
    }
}

/// Factors of `LLᵀ = H` kept for later solves with the same `H` (module docs). Shared between
/// threads.
pub struct FactorCache {
    state: Mutex<State>,
    /// Signalled whenever a factorisation in progress ends.
    done: Condvar,
    capacity: usize,
}

#[derive(Default)]
struct State {
    /// In order of use, most recent last.
    entries: Vec<Entry>,
    counts: ReuseCounts,
    /// The clock of `last_hit`, and of the tickets of `pending`.
    clock: u64,
    /// Matrices being factorised by some thread (to be kept).
    pending: Vec<Pending>,
}

/// A factorisation in progress: its ticket, matrix and offered ordering.
type Pending = (u64, SparseColMat<usize, f64>, Option<Vec<usize>>);

/// Ends a pending factorisation when dropped (also if the factorisation panicked), and wakes
/// whoever waits for it.
struct PendingGuard<'a> {
    cache: &'a FactorCache,
    ticket: Option<u64>,
}

impl Drop for PendingGuard<'_> {
    fn drop(&mut self) {
        if let Some(t) = self.ticket {
            self.cache.lock().pending.retain(|(k, _, _)| *k != t);
            self.cache.done.notify_all();
        }
    }
}

impl Default for FactorCache {
    fn default() -> Self {
        FactorCache::new()
    }
}

fn same_pattern(a: SparseColMatRef<'_, usize, f64>, b: SparseColMatRef<'_, usize, f64>) -> bool {
    a.nrows() == b.nrows() && a.ncols() == b.ncols() && a.symbolic().col_ptr() == b.symbolic().col_ptr() && a.symbolic().row_idx() == b.symbolic().row_idx()
}

/// Bit-for-bit equality of the values (so that `-0.0` and `0.0` differ, and NaN never matches
/// anything but its own bits).
fn same_values(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// The same matrix: pattern and values, bit for bit.
fn same_matrix(a: SparseColMatRef<'_, usize, f64>, b: SparseColMatRef<'_, usize, f64>) -> bool {
    same_pattern(a, b) && same_values(a.val(), b.val())
}

/// An owned copy of `m` (a key of the cache), `None` if it cannot be allocated.
fn copy(m: SparseColMatRef<'_, usize, f64>) -> Option<SparseColMat<usize, f64>> {
    m.symbolic().to_owned().ok().map(|pattern| SparseColMat::new(pattern, m.val().to_vec()))
}

impl FactorCache {
    /// A cache of two factors: in a campaign, an increment's full normal matrix and the one
    /// without its flagged grains' stress rows.
    pub fn new() -> FactorCache {
        FactorCache::with_capacity(2)
    }

    /// A cache of at most `capacity` factors (0: nothing is kept, every call factorises).
    pub fn with_capacity(capacity: usize) -> FactorCache {
        FactorCache { state: Mutex::new(State::default()), done: Condvar::new(), capacity }
    }

    /// A cache that keeps nothing.
    pub fn disabled() -> FactorCache {
        FactorCache::with_capacity(0)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// How the factorisations asked of this cache were made, so far.
    pub fn counts(&self) -> ReuseCounts {
        self.lock().counts
    }

    /// `LLᵀ = H` for the upper triangle `h` (AMD ordering, sequential numeric factorisation): a
    /// kept factor of the same `h`, or one made on a kept symbolic analysis of `h`'s pattern, or
    /// a new one. Errors as [`Factor::llt`].
    pub fn llt(&self, h: SparseColMatRef<'_, usize, f64>) -> Result<Arc<Factor>, FactorError> {
        self.llt_ordered(h, None)
    }

    /// [`FactorCache::llt`] with the ordering of [`Factor::llt_best`]: the smaller factor of AMD
    /// and `perm` (`perm[new] = old`, e.g. [`crate::assemble::System::fill_permutation`]). A kept
    /// factor or symbolic analysis is shared only with a call that offers the same `perm`, so
    /// that it is the one a new factorisation would give.
    pub fn llt_ordered(&self, h: SparseColMatRef<'_, usize, f64>, perm: Option<&[usize]>) -> Result<Arc<Factor>, FactorError> {
        let same_order = |o: &Option<Vec<usize>>| o.as_deref() == perm;
        let same = |a: &SparseColMat<usize, f64>, o: &Option<Vec<usize>>| same_order(o) && same_matrix(a.as_ref(), h);
        let mut pending = PendingGuard { cache: self, ticket: None };
        let symbolic = {
            let mut st = self.lock();
            // Another thread factorising this same matrix: wait for its factor.
            while st.pending.iter().any(|(_, p, o)| same(p, o)) {
                st = self.done.wait(st).unwrap_or_else(|p| p.into_inner());
            }
            let State { entries, counts, clock, pending: in_progress } = &mut *st;
            if let Some(k) = entries.iter().position(|e| same(&e.h, &e.order)) {
                // Most recently used last.
                let mut e = entries.remove(k);
                *clock += 1;
                e.last_hit = *clock;
                let f = e.factor.clone();
                entries.push(e);
                counts.reused += 1;
                return Ok(f);
            }
            let symbolic = entries.iter().rev().find(|e| same_order(&e.order) && same_pattern(e.h.as_ref(), h)).map(|e| e.factor.symbolic().clone());
            // Room for the new factor before it is made.
            evict(entries, self.capacity.saturating_sub(1));
            match symbolic {
                Some(_) => counts.numeric_only += 1,
                None => counts.factorised += 1,
            }
            // Known to be in progress, if it is to be kept (a key that cannot be allocated is
            // simply not shared).
            if self.capacity > 0 {
                if let Some(key) = copy(h) {
                    *clock += 1;
                    in_progress.push((*clock, key, perm.map(<[usize]>::to_vec)));
                    pending.ticket = Some(*clock);
                }
            }
            symbolic
        };
        // Factorised outside the lock: other threads' solves of other matrices go on meanwhile.
        let factor = Arc::new(match symbolic {
            Some(s) => Factor::llt_reusing(h, s)?,
            None => Factor::llt_best(h, perm)?,
        });
        let small = memory_budget().is_none_or(|(budget, _)| (factor.factor_nnz() as u64) * 8 <= budget / 4);
        if self.capacity > 0 && small {
            let mut st = self.lock();
            // The key of the pending entry becomes the kept entry's (none: it could not be
            // allocated, and the factor is not kept).
            let key = pending.ticket.and_then(|t| st.pending.iter().position(|(k, _, _)| *k == t)).map(|i| st.pending.swap_remove(i)).map(|(_, h, o)| (h, o));
            // The guard, dropped on return, wakes the threads waiting for this matrix: they
            // find it kept (or, if it was not, factorise it themselves).
            if let Some((key, order)) = key {
                if !st.entries.iter().any(|e| same(&e.h, &e.order)) {
                    evict(&mut st.entries, self.capacity - 1);
                    st.entries.push(Entry { h: key, order, factor: factor.clone(), last_hit: 0, rank: None });
                }
            }
        }
        Ok(factor)
    }

    /// The rank analysis kept with `factor` (one this cache gave) for the weighted matrix `kw`
    /// (bit for bit) and the condition limit `limit`, if one was kept ([`FactorCache::keep_rank`]).
    pub fn rank(&self, factor: &Arc<Factor>, kw: SparseColMatRef<'_, usize, f64>, limit: f64) -> Option<RankReport> {
        let st = self.lock();
        let e = st.entries.iter().find(|e| Arc::ptr_eq(&e.factor, factor))?;
        let (k, l, r) = e.rank.as_ref()?;
        (*l == limit.to_bits() && same_matrix(k.as_ref(), kw)).then(|| r.clone())
    }

    /// Keeps `report`, the rank analysis of `kw` with `factor` at the condition limit `limit`,
    /// for later increments with the same matrices (nothing is kept if the factor is not).
    pub fn keep_rank(&self, factor: &Arc<Factor>, kw: SparseColMatRef<'_, usize, f64>, limit: f64, report: &RankReport) {
        let mut st = self.lock();
        if let Some(e) = st.entries.iter_mut().find(|e| Arc::ptr_eq(&e.factor, factor)) {
            if let Some(key) = copy(kw) {
                e.rank = Some((key, limit.to_bits(), report.clone()));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::sparse::from_columns;

    /// The upper triangle of the SPD tridiagonal matrix with `d` on the diagonal and −1 beside it.
    fn tridiagonal(n: usize, d: f64) -> SparseColMat<usize, f64> {
        from_columns(n, n, (0..n).map(|j| if j == 0 { vec![(0, d)] } else { vec![(j - 1, -1.0), (j, d)] }).collect())
    }

    fn solve(f: &Factor, b: &[f64]) -> Vec<f64> {
        let mut x = b.to_vec();
        f.solve_in_place(&mut x);
        x
    }

    /// `H x` for the upper triangle `h` of a symmetric `H`.
    fn apply_sym(h: &SparseColMat<usize, f64>, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; x.len()];
        let (cp, ri, v) = (h.symbolic().col_ptr(), h.symbolic().row_idx(), h.val());
        for j in 0..h.ncols() {
            for p in cp[j]..cp[j + 1] {
                let i = ri[p];
                y[i] += v[p] * x[j];
                if i != j {
                    y[j] += v[p] * x[i];
                }
            }
        }
        y
    }

    #[test]
    fn the_same_matrix_shares_its_factor_and_another_of_the_same_pattern_its_analysis() {
        let cache = FactorCache::new();
        let (h1, h2, h3) = (tridiagonal(50, 3.0), tridiagonal(50, 2.5), tridiagonal(60, 3.0));
        let f1 = cache.llt(h1.as_ref()).unwrap();
        let again = cache.llt(h1.as_ref()).unwrap();
        assert!(Arc::ptr_eq(&f1, &again), "the same H: the kept factor");
        let f2 = cache.llt(h2.as_ref()).unwrap();
        assert!(Arc::ptr_eq(f1.symbolic(), f2.symbolic()), "same pattern: the kept analysis");
        assert!(!Arc::ptr_eq(&f1, &f2));
        let f3 = cache.llt(h3.as_ref()).unwrap();
        assert_eq!(cache.counts(), ReuseCounts { factorised: 2, numeric_only: 1, reused: 1 });
        // Each factor solves its own matrix: H x = b for x = (1, 2, …).
        for (h, f) in [(&h1, &f1), (&h2, &f2), (&h3, &f3)] {
            let x: Vec<f64> = (0..h.ncols()).map(|i| (i + 1) as f64).collect();
            let got = solve(f, &apply_sym(h, &x));
            assert!(got.iter().zip(&x).all(|(a, b)| (a - b).abs() <= 1e-10 * b.abs()), "{got:?}");
        }
        // The numeric-only factor is the fresh one, bit for bit.
        let fresh = Factor::llt(h2.as_ref()).unwrap();
        let b: Vec<f64> = (0..50).map(|i| (i as f64).sin()).collect();
        assert_eq!(solve(&fresh, &b), solve(&f2, &b));
    }

    #[test]
    fn one_ulp_is_another_matrix() {
        let cache = FactorCache::new();
        let h = tridiagonal(40, 3.0);
        let f = cache.llt(h.as_ref()).unwrap();
        let mut near = h.clone();
        near.val_mut()[5] = f64::from_bits(near.val()[5].to_bits() + 1);
        let g = cache.llt(near.as_ref()).unwrap();
        assert!(!Arc::ptr_eq(&f, &g) && Arc::ptr_eq(f.symbolic(), g.symbolic()));
        assert_eq!(cache.counts(), ReuseCounts { factorised: 1, numeric_only: 1, reused: 0 });
    }

    #[test]
    fn capacity_bounds_what_is_kept_and_a_disabled_cache_keeps_nothing() {
        let cache = FactorCache::with_capacity(1);
        let (a, b) = (tridiagonal(20, 3.0), tridiagonal(30, 3.0));
        cache.llt(a.as_ref()).unwrap();
        cache.llt(b.as_ref()).unwrap();
        cache.llt(a.as_ref()).unwrap();
        assert_eq!(cache.counts(), ReuseCounts { factorised: 3, numeric_only: 0, reused: 0 }, "one entry: b pushed a out");
        // Two entries: the factor reused last outlives the ones used once after it…
        let cache = FactorCache::new();
        let (c, d) = (tridiagonal(40, 3.0), tridiagonal(50, 3.0));
        let fa = cache.llt(a.as_ref()).unwrap();
        cache.llt(a.as_ref()).unwrap();
        for m in [&b, &c, &d] {
            cache.llt(m.as_ref()).unwrap();
        }
        assert!(Arc::ptr_eq(&fa, &cache.llt(a.as_ref()).unwrap()), "a was reused, so b, c, d went first");
        assert_eq!(cache.counts(), ReuseCounts { factorised: 4, numeric_only: 0, reused: 2 });
        // … until another is reused (the campaign moved to a new fabric): then a goes.
        let fb = cache.llt(b.as_ref()).unwrap();
        assert!(Arc::ptr_eq(&fb, &cache.llt(b.as_ref()).unwrap()));
        cache.llt(c.as_ref()).unwrap();
        assert!(Arc::ptr_eq(&fb, &cache.llt(b.as_ref()).unwrap()), "b, reused last, stayed");
        let before = cache.counts().factorised;
        cache.llt(a.as_ref()).unwrap();
        assert_eq!(cache.counts().factorised, before + 1, "a was let go");
        let off = FactorCache::disabled();
        off.llt(a.as_ref()).unwrap();
        off.llt(a.as_ref()).unwrap();
        assert_eq!(off.counts().factorised, 2);
    }

    #[test]
    fn a_rank_analysis_is_kept_with_its_factor_for_the_same_weighted_matrix_and_limit() {
        let cache = FactorCache::new();
        let h = tridiagonal(20, 3.0);
        let f = cache.llt(h.as_ref()).unwrap();
        let (kw, other) = (tridiagonal(20, 1.5), tridiagonal(20, 1.25));
        let report = RankReport { rank: 20, full_rank: true, condition: 4.5, undetermined: vec![], local: false };
        assert_eq!(cache.rank(&f, kw.as_ref(), 1e8), None, "nothing kept yet");
        cache.keep_rank(&f, kw.as_ref(), 1e8, &report);
        assert_eq!(cache.rank(&f, kw.as_ref(), 1e8), Some(report.clone()));
        assert_eq!(cache.rank(&f, other.as_ref(), 1e8), None, "another W K");
        assert_eq!(cache.rank(&f, kw.as_ref(), 1e6), None, "another limit");
        // Not for a factor the cache does not hold.
        let loose = Arc::new(Factor::llt(h.as_ref()).unwrap());
        cache.keep_rank(&loose, kw.as_ref(), 1e8, &report);
        assert_eq!(cache.rank(&loose, kw.as_ref(), 1e8), None);
    }

    /// Two threads asking for the same matrix at once: one factorises, the other waits for its
    /// factor (before, both factorised it side by side, twice the memory).
    #[test]
    fn a_factorisation_in_progress_is_waited_for_not_repeated() {
        // The 2D five-point Laplacian on a 150 × 150 grid: long enough to factorise that the two
        // threads overlap.
        let g = 150;
        let cols: Vec<Vec<(usize, f64)>> = (0..g * g)
            .map(|j| {
                let (x, y) = (j % g, j / g);
                let mut c = Vec::new();
                if y > 0 {
                    c.push((j - g, -1.0));
                }
                if x > 0 {
                    c.push((j - 1, -1.0));
                }
                c.push((j, 4.0));
                c
            })
            .collect();
        let h = from_columns(g * g, g * g, cols);
        for _ in 0..3 {
            let cache = FactorCache::new();
            let start = std::sync::Barrier::new(2);
            let (a, b) = std::thread::scope(|s| {
                let one = s.spawn(|| {
                    start.wait();
                    cache.llt(h.as_ref()).unwrap()
                });
                let two = s.spawn(|| {
                    start.wait();
                    cache.llt(h.as_ref()).unwrap()
                });
                (one.join().unwrap(), two.join().unwrap())
            });
            assert!(Arc::ptr_eq(&a, &b), "one factor for both");
            assert_eq!(cache.counts(), ReuseCounts { factorised: 1, numeric_only: 0, reused: 1 });
            assert!(cache.lock().pending.is_empty());
        }
        // A factorisation that fails ends its pending state too: the next caller tries again.
        let cache = FactorCache::new();
        let indefinite = from_columns(2, 2, vec![vec![(0, 1.0)], vec![(0, 2.0), (1, 1.0)]]);
        std::thread::scope(|s| {
            let t: Vec<_> = (0..2).map(|_| s.spawn(|| cache.llt(indefinite.as_ref()).is_err())).collect();
            assert!(t.into_iter().all(|t| t.join().unwrap()));
        });
        assert_eq!(cache.counts().factorised, 2);
        assert!(cache.lock().pending.is_empty());
    }

    #[test]
    fn a_failed_factorisation_is_an_error_and_not_kept() {
        let cache = FactorCache::new();
        let indefinite = from_columns(2, 2, vec![vec![(0, 1.0)], vec![(0, 2.0), (1, 1.0)]]);
        assert!(matches!(cache.llt(indefinite.as_ref()), Err(FactorError::NotPositive { .. })));
        assert!(matches!(cache.llt(indefinite.as_ref()), Err(FactorError::NotPositive { .. })));
        assert_eq!(cache.counts(), ReuseCounts { factorised: 2, numeric_only: 0, reused: 0 });
    }

    /// A kept factor is shared only with a call offering the same ordering (else it would not be
    /// the factor a new factorisation gives).
    #[test]
    fn another_ordering_does_not_share_a_kept_factor() {
        let cache = FactorCache::new();
        let h = tridiagonal(40, 4.0);
        let ident: Vec<usize> = (0..40).collect();
        let rev: Vec<usize> = (0..40).rev().collect();
        let a = cache.llt_ordered(h.as_ref(), Some(&ident)).unwrap();
        let b = cache.llt_ordered(h.as_ref(), Some(&ident)).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        let c = cache.llt_ordered(h.as_ref(), Some(&rev)).unwrap();
        assert!(!Arc::ptr_eq(&a, &c));
        let d = cache.llt(h.as_ref()).unwrap();
        assert!(!Arc::ptr_eq(&a, &d) && !Arc::ptr_eq(&c, &d));
        assert_eq!(cache.counts(), ReuseCounts { factorised: 3, numeric_only: 0, reused: 1 });
        for f in [&a, &c, &d] {
            let hx = apply_sym(&h, &solve(f, &[1.0; 40]));
            assert!(hx.iter().all(|v| (v - 1.0).abs() < 1e-12), "{hx:?}");
        }
    }
}
