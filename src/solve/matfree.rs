//! The weighted GEM operator `WK` applied without storing the bulk of `K`: the grain–grain
//! contacts' blocks are recomputed from three numbers per side at every product.
//!
//! The 3D block of a contact on grain p (scaled as in [`crate::assemble`]: unknowns in units of
//! `F`, force rows divided by `F`, moment and stress rows by `F L_p`) is, for a force `x` on
//! `grain_a` and `s = +1` (p is `grain_a`) or `−1` (p is `grain_b`), `a = l_pα / L_p`:
//! - force rows: `s x` (Eq. 1),
//! - moment rows: `s a × x` (Eq. 2),
//! - stress rows: `s sym(x ⊗ a)` in Voigt order `xx yy zz yz xz xy` (Eq. 5).
//!
//! Stored, that block is 18 values and 18 indices per side and per copy (the CGLS needs `WK` by
//! rows and by columns): 432 bytes per side and iteration, where the recomputation reads
//! `a` (24 bytes) and one index. CGLS is memory-bound, so this is what sets its speed on large
//! packings (docs/benchmarks.md, "Session 5").
//!
//! Which contacts are computed: the operator is derived from `K` itself, not from the fabric.
//! A contact is *regular* if it has exactly three unknowns (the Cartesian components, none
//! prescribed), two grain sides, and its stored entries are exactly the block above for the `a`
//! read off its own entries (checked entry by entry to round-off). Everything else (boundary
//! contacts, smooth-wall normals, prescribed components, boundary-total rows, 2D) stays stored, as a
//! sparse remainder, so the operator equals `WK` for every system, to round-off.
//!
//! Internal order: the products gather the unknowns of a grain's contacts and the rows of a
//! contact's two grains. In the fabric's order (labels of a CT scan, or random) these are scattered
//! over vectors of tens of megabytes, and every gather is a cache miss. The operator therefore
//! numbers grains by a breadth-first (Cuthill–McKee) traversal of the contact graph, from a
//! pseudo-peripheral grain, and contacts by their first grain in that order: neighbours are then
//! close in memory. The CGLS iterates in this internal order
//! ([`MatrixFreeOperator::rows_to_internal`], [`MatrixFreeOperator::cols_from_internal`]); the public
//! products take and return vectors in the system's order.

use rayon::prelude::*;

use super::iterative::{transpose, CHUNK};
use crate::assemble::{RowKind, System};
use crate::fabric::Dim;
use crate::tensor::Vec3;

/// Grains per parallel task of the row product.
const GRAIN_CHUNK: usize = 512;

/// One side of a regular contact, as seen from its grain (row product).
#[derive(Debug, Clone, Copy)]
struct GrainSide {
    /// First of the contact's three unknowns.
    j: u32,
    /// `s a`: the signed, scaled lever arm.
    sa: [f64; 3],
    /// `s`.
    s: f64,
}

/// A regular contact (column product).
#[derive(Debug, Clone, Copy)]
struct RegularContact {
    /// First of its three unknowns.
    j: u32,
    /// First row of each side's grain block (`grain_a`, `grain_b`).
    row: [u32; 2],
    /// Whether each side's grain has stress rows (12 rows, else 6).
    stress: [bool; 2],
    /// `s a` of each side (`s = +1` for `grain_a`, `−1` for `grain_b`).
    sa: [[f64; 3]; 2],
}

/// What an unknown is to the operator.
#[derive(Debug, Clone, Copy)]
enum Column {
    /// Component `k` of regular contact `c`.
    Regular { c: u32, k: u8 },
    /// Stored column `i` of the remainder.
    Stored(u32),
}

/// `WK` with the regular contacts recomputed and the rest stored (see the module documentation).
pub struct MatrixFreeOperator {
    nrows: usize,
    ncols: usize,
    /// Internal row `i` is the system's row `row_perm[i]`.
    row_perm: Vec<u32>,
    /// Internal unknown `k` is the system's unknown `col_perm[k]`.
    col_perm: Vec<u32>,
    /// Row weights, internal order.
    w: Vec<f64>,
    /// Grain blocks in row order: first row and whether the grain has stress rows.
    blocks: Vec<(usize, bool)>,
    /// Sides of the regular contacts grouped by grain block: `side_ptr[g]..side_ptr[g + 1]`.
    side_ptr: Vec<usize>,
    sides: Vec<GrainSide>,
    contacts: Vec<RegularContact>,
    columns: Vec<Column>,
    /// The remainder `K_r` (unweighted), by rows over all rows (column indices into `0..ncols`)...
    rest_row_ptr: Vec<usize>,
    rest_col: Vec<u32>,
    rest_row_val: Vec<f64>,
    /// ...and by its stored columns.
    rest_col_ptr: Vec<usize>,
    rest_row: Vec<u32>,
    rest_col_val: Vec<f64>,
    /// Rows after the last grain block (boundary totals): only the remainder touches them.
    tail_start: usize,
}

impl MatrixFreeOperator {
    /// The operator of `sys` with row weights `w`, or `None` where it would not pay: 2D systems,
    /// and systems where fewer than half the unknowns belong to regular contacts.
    ///
    /// # Panics
    /// Only if the system has 2³² rows or unknowns or more (as [`super::iterative::WeightedOperator`]).
    pub fn new(sys: &System, w: &[f64]) -> Option<MatrixFreeOperator> {
        if sys.dim != Dim::Three {
            return None;
        }
        let k = sys.k.as_ref();
        let (m, n) = (k.nrows(), k.ncols());
        assert!(m <= u32::MAX as usize && n <= u32::MAX as usize, "MatrixFreeOperator: {m} rows × {n} columns exceed u32 indices");
        let (cp, ri, v) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
        let kinds: Vec<RowKind> = sys.rows.iter().map(|r| r.kind).collect();
        let owners: Vec<usize> = sys.rows.iter().map(|r| r.owner).collect();
        let (blocks, tail_start) = grain_blocks(&kinds, &owners)?;
        let mut block_of_row = vec![u32::MAX; m];
        for (g, &(r0, st)) in blocks.iter().enumerate() {
            for r in r0..r0 + if st { 12 } else { 6 } {
                block_of_row[r] = g as u32;
            }
        }

        // Contacts: runs of unknowns of one contact, classified in parallel (system order).
        let mut groups: Vec<(usize, usize)> = Vec::new();
        let mut j = 0;
        while j < n {
            let c = sys.unknowns[j].contact;
            let len = sys.unknowns[j..].iter().take_while(|u| u.contact == c).count();
            groups.push((j, len));
            j += len;
        }
        let classified: Vec<Option<RegularContact>> =
            groups.par_iter().map(|&(j, len)| regular(&kinds, &sys.unknowns, &block_of_row, &blocks, cp, ri, v, j, len)).collect();
        let regular_unknowns = 3 * classified.iter().filter(|c| c.is_some()).count();
        if 2 * regular_unknowns < n {
            return None;
        }

        // The internal order, and everything renumbered into it.
        let (order, row_perm, col_perm) = internal_order(&groups, &block_of_row, &blocks, tail_start, cp, ri, m, n);
        let mut row_inv = vec![0u32; m];
        for (i, &r) in row_perm.iter().enumerate() {
            row_inv[r as usize] = i as u32;
        }
        let mut col_inv = vec![0u32; n];
        for (kk, &jj) in col_perm.iter().enumerate() {
            col_inv[jj as usize] = kk as u32;
        }
        let mut int_block = vec![0u32; blocks.len()];
        let mut int_blocks: Vec<(usize, bool)> = Vec::with_capacity(blocks.len());
        let mut r0 = 0;
        for (b, &g) in order.iter().enumerate() {
            let st = blocks[g].1;
            int_block[g] = b as u32;
            int_blocks.push((r0, st));
            r0 += if st { 12 } else { 6 };
        }
        // Regular contacts and stored columns, both in internal unknown order (the column product
        // walks them in that order).
        let mut contacts: Vec<(RegularContact, [u32; 2])> = Vec::with_capacity(regular_unknowns / 3);
        let mut stored_cols: Vec<usize> = Vec::new();
        for (&(j, len), rc) in groups.iter().zip(&classified) {
            match rc {
                Some(rc) => {
                    let gb = [block_of_row[rc.row[0] as usize], block_of_row[rc.row[1] as usize]];
                    let rc = RegularContact { j: col_inv[rc.j as usize], row: [row_inv[rc.row[0] as usize], row_inv[rc.row[1] as usize]], ..*rc };
                    contacts.push((rc, [int_block[gb[0] as usize], int_block[gb[1] as usize]]));
                }
                None => stored_cols.extend(j..j + len),
            }
        }
        contacts.par_sort_unstable_by_key(|(rc, _)| rc.j);
        stored_cols.par_sort_unstable_by_key(|&jj| col_inv[jj]);
        let mut columns: Vec<Column> = vec![Column::Stored(0); n];
        for (ci, (rc, _)) in contacts.iter().enumerate() {
            for kk in 0..3 {
                columns[rc.j as usize + kk] = Column::Regular { c: ci as u32, k: kk as u8 };
            }
        }
        for (si, &jj) in stored_cols.iter().enumerate() {
            columns[col_inv[jj] as usize] = Column::Stored(si as u32);
        }
        let (contacts, contact_block): (Vec<RegularContact>, Vec<[u32; 2]>) = contacts.into_iter().unzip();
        let blocks = int_blocks;

        // Sides by (internal) grain block, in unknown order within each block.
        let mut side_ptr = vec![0usize; blocks.len() + 1];
        for cb in &contact_block {
            for &g in cb {
                side_ptr[g as usize + 1] += 1;
            }
        }
        for g in 0..blocks.len() {
            side_ptr[g + 1] += side_ptr[g];
        }
        let mut next = side_ptr[..blocks.len()].to_vec();
        let mut sides = vec![GrainSide { j: 0, sa: [0.0; 3], s: 0.0 }; side_ptr[blocks.len()]];
        for (rc, cb) in contacts.iter().zip(&contact_block) {
            for side in 0..2 {
                let g = cb[side] as usize;
                sides[next[g]] = GrainSide { j: rc.j, sa: rc.sa[side], s: if side == 0 { 1.0 } else { -1.0 } };
                next[g] += 1;
            }
        }
        for g in 0..blocks.len() {
            sides[side_ptr[g]..side_ptr[g + 1]].sort_unstable_by_key(|sd| sd.j);
        }

        // The remainder (internal indices) by its stored columns, then by rows.
        let mut rest_col_ptr = vec![0usize];
        let mut rest_row = Vec::new();
        let mut rest_col_val = Vec::new();
        for &jj in &stored_cols {
            for p in cp[jj]..cp[jj + 1] {
                rest_row.push(row_inv[ri[p]]);
                rest_col_val.push(v[p]);
            }
            rest_col_ptr.push(rest_row.len());
        }
        let (rest_row_ptr, rest_si, rest_row_val) = transpose(m, &rest_col_ptr, &rest_row, &rest_col_val);
        let rest_col: Vec<u32> = rest_si.iter().map(|&si| col_inv[stored_cols[si as usize]]).collect();
        Some(MatrixFreeOperator {
            nrows: m,
            ncols: n,
            w: row_perm.iter().map(|&r| w[r as usize]).collect(),
            row_perm,
            col_perm,
            blocks,
            side_ptr,
            sides,
            contacts,
            columns,
            rest_row_ptr,
            rest_col,
            rest_row_val,
            rest_col_ptr,
            rest_row,
            rest_col_val,
            tail_start,
        })
    }

    /// Rows.
    pub fn nrows(&self) -> usize {
        self.nrows
    }

    /// Columns (unknowns).
    pub fn ncols(&self) -> usize {
        self.ncols
    }

    /// Unknowns computed without storage (three per regular contact).
    pub fn regular_unknowns(&self) -> usize {
        3 * self.contacts.len()
    }

    /// Memory held, bytes.
    pub fn bytes(&self) -> usize {
        4 * (self.row_perm.len() + self.col_perm.len())
            + 8 * self.w.len()
            + 16 * self.blocks.len()
            + 8 * self.side_ptr.len()
            + std::mem::size_of::<GrainSide>() * self.sides.len()
            + std::mem::size_of::<RegularContact>() * self.contacts.len()
            + std::mem::size_of::<Column>() * self.columns.len()
            + 8 * (self.rest_row_ptr.len() + self.rest_col_ptr.len())
            + 24 * self.rest_row.len()
    }

    /// `y = WK x` (system order), returning `‖y‖²`.
    pub fn apply_norm2(&self, x: &[f64], y: &mut [f64]) -> f64 {
        let xi = self.cols_to_internal(x);
        let mut yi = vec![0.0; self.nrows];
        let n2 = self.apply_internal_norm2(&xi, &mut yi);
        for (i, &r) in self.row_perm.iter().enumerate() {
            y[r as usize] = yi[i];
        }
        n2
    }

    /// `x = (WK)ᵀ y` (system order), returning `‖x‖²`.
    pub fn apply_t_norm2(&self, y: &[f64], x: &mut [f64]) -> f64 {
        let yi = self.rows_to_internal(y, None);
        let mut xi = vec![0.0; self.ncols];
        let n2 = self.apply_t_internal_norm2(&yi, &mut xi);
        self.cols_from_internal(&xi, x);
        n2
    }

    /// A row vector in the internal order, times `scale` row by row if given (e.g. `W b`).
    pub fn rows_to_internal(&self, y: &[f64], scale: Option<&[f64]>) -> Vec<f64> {
        match scale {
            None => self.row_perm.iter().map(|&r| y[r as usize]).collect(),
            Some(s) => self.row_perm.iter().map(|&r| y[r as usize] * s[r as usize]).collect(),
        }
    }

    /// An unknown vector in the internal order.
    pub fn cols_to_internal(&self, x: &[f64]) -> Vec<f64> {
        self.col_perm.iter().map(|&j| x[j as usize]).collect()
    }

    /// An unknown vector from the internal order back to the system's.
    pub fn cols_from_internal(&self, xi: &[f64], x: &mut [f64]) {
        for (k, &j) in self.col_perm.iter().enumerate() {
            x[j as usize] = xi[k];
        }
    }

    /// `y = WK x` in the internal order, returning `‖y‖²` (summed over fixed chunks in a fixed
    /// order: the same bits with any number of threads).
    pub fn apply_internal_norm2(&self, x: &[f64], y: &mut [f64]) -> f64 {
        // Disjoint row slices of grain chunks, then the tail.
        let nb = self.blocks.len();
        let mut tasks: Vec<(usize, usize, &mut [f64])> = Vec::with_capacity(nb / GRAIN_CHUNK + 2);
        let mut rest: &mut [f64] = y;
        let mut at = 0;
        let mut g0 = 0;
        while g0 < nb {
            let g1 = (g0 + GRAIN_CHUNK).min(nb);
            let end = if g1 < nb { self.blocks[g1].0 } else { self.tail_start };
            let (head, tail) = rest.split_at_mut(end - at);
            tasks.push((g0, g1, head));
            rest = tail;
            at = end;
            g0 = g1;
        }
        let tail_rows = rest;
        let parts: Vec<f64> = tasks
            .into_par_iter()
            .map(|(g0, g1, out)| {
                let base = self.blocks[g0].0;
                let mut acc = 0.0;
                for g in g0..g1 {
                    let (r0, stress) = self.blocks[g];
                    let mut f = [0.0f64; 3];
                    let mut mo = [0.0f64; 3];
                    let mut st = [0.0f64; 6];
                    for sd in &self.sides[self.side_ptr[g]..self.side_ptr[g + 1]] {
                        let j = sd.j as usize;
                        let (x0, x1, x2) = (x[j], x[j + 1], x[j + 2]);
                        let a = &sd.sa;
                        f[0] += sd.s * x0;
                        f[1] += sd.s * x1;
                        f[2] += sd.s * x2;
                        mo[0] += a[1] * x2 - a[2] * x1;
                        mo[1] += a[2] * x0 - a[0] * x2;
                        mo[2] += a[0] * x1 - a[1] * x0;
                        st[0] += x0 * a[0];
                        st[1] += x1 * a[1];
                        st[2] += x2 * a[2];
                        st[3] += 0.5 * (x1 * a[2] + x2 * a[1]);
                        st[4] += 0.5 * (x0 * a[2] + x2 * a[0]);
                        st[5] += 0.5 * (x0 * a[1] + x1 * a[0]);
                    }
                    let len = if stress { 12 } else { 6 };
                    let vals = [f[0], f[1], f[2], mo[0], mo[1], mo[2], st[0], st[1], st[2], st[3], st[4], st[5]];
                    for (o, &val) in vals[..len].iter().enumerate() {
                        let r = r0 + o;
                        let mut s = val;
                        for p in self.rest_row_ptr[r]..self.rest_row_ptr[r + 1] {
                            s += self.rest_row_val[p] * x[self.rest_col[p] as usize];
                        }
                        let yv = self.w[r] * s;
                        out[r - base] = yv;
                        acc += yv * yv;
                    }
                }
                acc
            })
            .collect();
        let mut total: f64 = parts.iter().sum();
        for (o, yo) in tail_rows.iter_mut().enumerate() {
            let r = self.tail_start + o;
            let mut s = 0.0;
            for p in self.rest_row_ptr[r]..self.rest_row_ptr[r + 1] {
                s += self.rest_row_val[p] * x[self.rest_col[p] as usize];
            }
            *yo = self.w[r] * s;
            total += *yo * *yo;
        }
        total
    }

    /// `x = (WK)ᵀ y` in the internal order, returning `‖x‖²` (fixed chunks of 4,096 unknowns,
    /// in order).
    pub fn apply_t_internal_norm2(&self, y: &[f64], x: &mut [f64]) -> f64 {
        let parts: Vec<f64> = x
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(ch, out)| {
                let j0 = ch * CHUNK;
                let mut acc = 0.0;
                let mut o = 0;
                while o < out.len() {
                    let j = j0 + o;
                    match self.columns[j] {
                        Column::Stored(si) => {
                            let si = si as usize;
                            let mut s = 0.0;
                            for p in self.rest_col_ptr[si]..self.rest_col_ptr[si + 1] {
                                let r = self.rest_row[p] as usize;
                                s += self.rest_col_val[p] * self.w[r] * y[r];
                            }
                            out[o] = s;
                            acc += s * s;
                            o += 1;
                        }
                        Column::Regular { c, k } => {
                            let v = self.contact_t(&self.contacts[c as usize], y);
                            // The contact's components that fall in this chunk (all three but at
                            // chunk ends; written out, as a loop becomes a call to memcpy).
                            let k = k as usize;
                            if k == 0 && o + 3 <= out.len() {
                                out[o] = v[0];
                                out[o + 1] = v[1];
                                out[o + 2] = v[2];
                                acc += v[0] * v[0];
                                acc += v[1] * v[1];
                                acc += v[2] * v[2];
                                o += 3;
                            } else {
                                for &vk in &v[k..(k + out.len() - o).min(3)] {
                                    out[o] = vk;
                                    acc += vk * vk;
                                    o += 1;
                                }
                            }
                        }
                    }
                }
                acc
            })
            .collect();
        parts.iter().sum()
    }

    /// `Σ_sides Bᵀ (W y)_p` for one regular contact: the transpose of the block (module docs).
    #[inline]
    fn contact_t(&self, rc: &RegularContact, y: &[f64]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for side in 0..2 {
            let r0 = rc.row[side] as usize;
            let s = if side == 0 { 1.0 } else { -1.0 };
            let a = &rc.sa[side];
            let w = &self.w[r0..r0 + if rc.stress[side] { 12 } else { 6 }];
            let yy = &y[r0..r0 + w.len()];
            let f = [w[0] * yy[0], w[1] * yy[1], w[2] * yy[2]];
            let m = [w[3] * yy[3], w[4] * yy[4], w[5] * yy[5]];
            // Force rows: s f; moment rows: (sa × x)·m = x·(m × sa).
            out[0] += s * f[0] + (m[1] * a[2] - m[2] * a[1]);
            out[1] += s * f[1] + (m[2] * a[0] - m[0] * a[2]);
            out[2] += s * f[2] + (m[0] * a[1] - m[1] * a[0]);
            if rc.stress[side] {
                let t = [w[6] * yy[6], w[7] * yy[7], w[8] * yy[8], w[9] * yy[9], w[10] * yy[10], w[11] * yy[11]];
                out[0] += t[0] * a[0] + 0.5 * (t[5] * a[1] + t[4] * a[2]);
                out[1] += t[1] * a[1] + 0.5 * (t[5] * a[0] + t[3] * a[2]);
                out[2] += t[2] * a[2] + 0.5 * (t[4] * a[0] + t[3] * a[1]);
            }
        }
        out
    }
}

/// The grain blocks of a row layout (first row, whether it has stress rows) and the first row
/// after them, or `None` if the rows are not the assembly's grain-major 3D layout followed by
/// boundary totals.
fn grain_blocks(kinds: &[RowKind], owners: &[usize]) -> Option<(Vec<(usize, bool)>, usize)> {
    let m = kinds.len();
    let mut blocks = Vec::new();
    let mut r = 0;
    while r < m && kinds[r] == RowKind::Force(0) {
        let stress = r + 6 < m && kinds[r + 6] == RowKind::Stress(0) && owners[r + 6] == owners[r];
        let len = if stress { 12 } else { 6 };
        if r + len > m {
            return None;
        }
        for o in 0..len {
            let expected = match o {
                0..=2 => RowKind::Force(o as u8),
                3..=5 => RowKind::Moment(o as u8 - 3),
                _ => RowKind::Stress(o as u8 - 6),
            };
            if kinds[r + o] != expected || owners[r + o] != owners[r] {
                return None;
            }
        }
        blocks.push((r, stress));
        r += len;
    }
    if kinds[r..].iter().any(|k| !matches!(k, RowKind::BoundaryTotal(_))) {
        return None;
    }
    Some((blocks, r))
}

/// The internal order (module documentation): the grain blocks in Cuthill–McKee order, and from it
/// the rows (blocks in that order, then the boundary-total rows) and the unknowns (contact by
/// contact, by the earliest of the contact's grains; ties keep the system's order).
#[allow(clippy::too_many_arguments)]
fn internal_order(
    contacts: &[(usize, usize)],
    block_of_row: &[u32],
    blocks: &[(usize, bool)],
    tail_start: usize,
    cp: &[usize],
    ri: &[usize],
    m: usize,
    n: usize,
) -> (Vec<usize>, Vec<u32>, Vec<u32>) {
    let nb = blocks.len();
    // The (at most two) blocks each contact touches.
    let mut groups: Vec<(usize, usize, [usize; 2])> = contacts
        .par_iter()
        .map(|&(j, len)| {
            let mut touched = [usize::MAX; 2];
            for jj in j..j + len {
                for &r in &ri[cp[jj]..cp[jj + 1]] {
                    if r >= tail_start {
                        continue;
                    }
                    let g = block_of_row[r] as usize;
                    if touched[0] == usize::MAX || touched[0] == g {
                        touched[0] = g;
                    } else if touched[1] == usize::MAX || touched[1] == g {
                        touched[1] = g;
                    }
                }
            }
            (j, len, touched)
        })
        .collect();
    // The contact graph between blocks.
    let mut deg = vec![0usize; nb + 1];
    for (_, _, t) in &groups {
        if t[1] != usize::MAX {
            deg[t[0] + 1] += 1;
            deg[t[1] + 1] += 1;
        }
    }
    for g in 0..nb {
        deg[g + 1] += deg[g];
    }
    let ptr = deg;
    let mut next = ptr[..nb].to_vec();
    let mut adj = vec![0usize; ptr[nb]];
    for (_, _, t) in &groups {
        if t[1] != usize::MAX {
            adj[next[t[0]]] = t[1];
            next[t[0]] += 1;
            adj[next[t[1]]] = t[0];
            next[t[1]] += 1;
        }
    }
    // Breadth-first traversal of each connected component, from a pseudo-peripheral block (the
    // last one reached by a first traversal).
    let mut rank = vec![usize::MAX; nb];
    let mut order: Vec<usize> = Vec::with_capacity(nb);
    let mut mark = vec![false; nb];
    let bfs = |start: usize, mark: &mut Vec<bool>, out: &mut Vec<usize>| {
        let from = out.len();
        mark[start] = true;
        out.push(start);
        let mut head = from;
        while head < out.len() {
            let g = out[head];
            head += 1;
            for &h in &adj[ptr[g]..ptr[g + 1]] {
                if !mark[h] {
                    mark[h] = true;
                    out.push(h);
                }
            }
        }
    };
    let mut probe: Vec<usize> = Vec::new();
    let mut probe_mark = vec![false; nb];
    for g in 0..nb {
        if rank[g] != usize::MAX {
            continue;
        }
        probe.clear();
        bfs(g, &mut probe_mark, &mut probe);
        let start = *probe.last().expect("the start itself");
        let from = order.len();
        bfs(start, &mut mark, &mut order);
        for (i, &h) in order[from..].iter().enumerate() {
            rank[h] = from + i;
        }
    }
    let mut row_perm: Vec<u32> = Vec::with_capacity(m);
    for &g in &order {
        let (r0, st) = blocks[g];
        row_perm.extend((r0..r0 + if st { 12 } else { 6 }).map(|r| r as u32));
    }
    row_perm.extend((tail_start..m).map(|r| r as u32));
    // Unknowns: contacts by the rank of their earliest grain (stable: ties keep the system's order).
    let key = |t: &[usize; 2]| t.iter().filter(|&&g| g != usize::MAX).map(|&g| rank[g]).min().unwrap_or(usize::MAX);
    groups.sort_by_key(|(_, _, t)| key(t));
    let mut col_perm: Vec<u32> = Vec::with_capacity(n);
    for (j, len, _) in &groups {
        col_perm.extend((*j..j + len).map(|x| x as u32));
    }
    (order, row_perm, col_perm)
}

/// The regular contact whose unknowns start at column `j`, or `None` if its columns are not
/// exactly the 3D block of two grains (module documentation).
#[allow(clippy::too_many_arguments)]
fn regular(kinds: &[RowKind], unknowns: &[crate::assemble::Unknown], block_of_row: &[u32], blocks: &[(usize, bool)], cp: &[usize], ri: &[usize], v: &[f64], j: usize, count: usize) -> Option<RegularContact> {
    use crate::assemble::UnknownKind;
    if count != 3 || j + 3 > unknowns.len() || (0..3).any(|k| unknowns[j + k].kind != UnknownKind::Component(k as u8)) {
        return None;
    }
    // The two grain blocks of the first column, in row order.
    let rows0 = &ri[cp[j]..cp[j + 1]];
    let ga = *block_of_row.get(*rows0.first()?)?;
    let gb = *block_of_row.get(*rows0.last()?)?;
    if ga == u32::MAX || gb == u32::MAX || ga == gb {
        return None;
    }
    let (ra, sta) = blocks[ga as usize];
    let (rb, stb) = blocks[gb as usize];
    // s and a of each side from column k = 0..3's own entries: force row k gives s, then a from
    // the stress diagonal (12-row blocks) or the moment rows (6-row blocks).
    let entry = |col: usize, row: usize| -> Option<f64> {
        let rs = &ri[cp[col]..cp[col + 1]];
        rs.binary_search(&row).ok().map(|p| v[cp[col] + p])
    };
    let mut sides = [(0usize, false, 0.0f64, [0.0f64; 3]); 2];
    for (side, &(r0, st)) in [(ra, sta), (rb, stb)].iter().enumerate() {
        let s = entry(j, r0)?;
        if s != 1.0 && s != -1.0 {
            return None;
        }
        let a = if st {
            [entry(j, r0 + 6)? * s, entry(j + 1, r0 + 7)? * s, entry(j + 2, r0 + 8)? * s]
        } else {
            // (a × e_x) = (0, a_z, −a_y), (a × e_y) = (−a_z, 0, a_x).
            [entry(j + 1, r0 + 5)? * s, -entry(j, r0 + 5)? * s, entry(j, r0 + 4)? * s]
        };
        sides[side] = (r0, st, s, a);
    }
    // grain_a is the side with s = +1 (Newton's third law gives the other −1).
    if sides[0].2 == sides[1].2 {
        return None;
    }
    if sides[0].2 < 0.0 {
        sides.swap(0, 1);
    }
    let sa = [sides[0].3, sides[1].3.map(|x| -x)];
    let axes = [Vec3::x(), Vec3::y(), Vec3::z()];
    // Every stored entry must be the block's, and every structural entry stored.
    for k in 0..3 {
        let col = j + k;
        let expected: usize = sides.iter().map(|&(_, st, _, _)| if st { 6 } else { 3 }).sum();
        if cp[col + 1] - cp[col] != expected {
            return None;
        }
        for p in cp[col]..cp[col + 1] {
            let r = ri[p];
            let g = block_of_row[r];
            if g == u32::MAX {
                return None;
            }
            let r0 = blocks[g as usize].0;
            let side = if r0 == sides[0].0 {
                0
            } else if r0 == sides[1].0 {
                1
            } else {
                return None;
            };
            // The assembly's own entry for the unsigned arm and axis k, times the side's sign.
            let (s, a) = (sides[side].2, sides[side].3);
            let e = s * crate::assemble::block_entry(kinds[r], &Vec3::new(a[0], a[1], a[2]), &axes[k]);
            // (Written so that a NaN entry makes the contact irregular.)
            if !((e - v[p]).abs() <= 1e-13 * (1.0 + v[p].abs())) {
                return None;
            }
        }
    }
    Some(RegularContact {
        j: j as u32,
        row: [sides[0].0 as u32, sides[1].0 as u32],
        stress: [sides[0].1, sides[1].1],
        sa,
    })
}
