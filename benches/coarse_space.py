#!/usr/bin/env python3
"""Would a coarse space make CG on the GEM normal equations much cheaper? (issue 8, re-solve target)

Reads a system written by `grainforce export-system` (K.mtx = WK, b.mtx = Wb, rows.csv) and
measures, on N = (WK)^T WK:

* `--spectrum` (small systems only, dense): quantiles of the eigenvalues of N, and CG iterations
  when N's own lowest eigenvectors (the ideal coarse space) are deflated exactly;
* otherwise: CG iterations to `‖r‖ ≤ tol ‖WKᵀWb‖` with no preconditioner, with Jacobi, and with a
  two-level preconditioner built from local eigenproblems (GenEO-like): grains are aggregated
  greedily into `--ring`-neighbourhoods; on each aggregate the Neumann matrix of its own rows,
  B_i = A_iᵀA_i, is solved against D_i N_ii D_i (D_i the partition of unity of the columns shared
  by aggregates), and the `--nev` lowest eigenvectors, times D_i, become coarse basis vectors Z.
  The coarse problem ZᵀNZ is factorised once (what a re-solve would reuse); CG is preconditioned
  additively (Jacobi + Z E⁻¹ Zᵀ) and by balancing (BNN / A-DEF2).

    grainforce export-system --synth 2000 --noise 0.05 -o sys2k
    python3 benches/coarse_space.py sys2k --ring 2 --nev 20
    grainforce export-system --synth 500 --noise 0.05 -o sys500 --no-solution
    python3 benches/coarse_space.py sys500 --spectrum

Results and their reading are in docs/benchmarks.md ("Session 22").
"""
import argparse
import csv
import time

import numpy as np
import scipy.io as sio
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as sla


def load(d):
    a = sio.mmread(f"{d}/K.mtx").tocsr()
    b = np.asarray(sio.mmread(f"{d}/b.mtx")).ravel()
    with open(f"{d}/rows.csv") as f:
        owner = np.array([int(r["owner"]) if r["kind"] != "boundary_total" else -1 for r in csv.DictReader(f)])
    return a, b, owner


def spectrum(a):
    s = np.linalg.svd(a.toarray(), compute_uv=False)
    lam = np.sort(s**2)
    print(f"{a.shape[1]} unknowns: eigenvalues of N from {lam[0]:.3g} to {lam[-1]:.3g} (cond {lam[-1] / lam[0]:.3g})")
    print("share of the spectrum | eigenvalue | / lowest")
    for q in [0.001, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5]:
        v = lam[int(q * len(lam))]
        print(f"{q:>6} | {v:.3g} | {v / lam[0]:.3g}")


def exact_deflation(a, b, tol):
    """The ideal coarse space: N's own lowest eigenvectors (dense; small systems only)."""
    n_mat = (a.T @ a).toarray()
    rhs = a.T @ b
    lam, v = np.linalg.eigh(n_mat)
    _, i0 = cg(n_mat, rhs, lambda r: r, tol)
    print(f"{len(rhs)} unknowns: CG, no preconditioner: {i0} iterations")
    print("deflated eigenvectors | share | CG iterations | fewer")
    for q in [0.001, 0.01, 0.02, 0.05, 0.1, 0.2]:
        k = max(1, int(q * len(rhs)))
        vk = v[:, :k]

        def deflate(r, vk=vk, lk=lam[:k]):
            # Exact on span(vk) and the identity on its complement: CG then runs on the rest of
            # the spectrum, whose bottom is lam[k].
            c = vk.T @ r
            return r - vk @ c + vk @ (c / lk)

        _, it = cg(n_mat, rhs, deflate, tol)
        print(f"{k} | {q} | {it} | {i0 / it:.2f}x")


def aggregates(a, owner, ring):
    m, _ = a.shape
    ng = owner.max() + 1
    ok = owner >= 0
    g = sp.csr_matrix((np.ones(ok.sum()), (np.nonzero(ok)[0], owner[ok])), shape=(m, ng))
    s = (abs(a).T @ g).tocsr()
    s.data[:] = 1  # columns × grains
    adj = (s.T @ s).tocsr()
    agg = -np.ones(ng, int)
    na = 0
    for seed in range(ng):
        if agg[seed] >= 0:
            continue
        members, front = {seed}, {seed}
        for _ in range(ring):
            nxt = set()
            for p in front:
                nxt.update(int(q) for q in adj.indices[adj.indptr[p]:adj.indptr[p + 1]] if agg[q] < 0)
            nxt -= members
            members |= nxt
            front = nxt
        for p in members:
            agg[p] = na
        na += 1
    sa = (s @ sp.csr_matrix((np.ones(ng), (np.arange(ng), agg)), shape=(ng, na))).tocsc()
    sa.data[:] = 1
    return agg, na, sa


def cg(n_mat, rhs, precond, tol, maxit=20000):
    x = np.zeros_like(rhs)
    r = rhs.copy()
    z = precond(r)
    p = z.copy()
    rz = r @ z
    nb = np.linalg.norm(rhs)
    for it in range(1, maxit + 1):
        q = n_mat @ p
        al = rz / (p @ q)
        x += al * p
        r -= al * q
        if np.linalg.norm(r) < tol * nb:
            return x, it
        z = precond(r)
        rz2 = r @ z
        p = z + (rz2 / rz) * p
        rz = rz2
    return x, maxit


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--spectrum", action="store_true")
    ap.add_argument("--ring", type=int, default=2, help="aggregate = a seed grain and its neighbours to this depth")
    ap.add_argument("--nev", type=int, default=20, help="coarse vectors per aggregate")
    ap.add_argument("--tol", type=float, default=1e-10)
    o = ap.parse_args()
    a, b, owner = load(o.dir)
    if o.spectrum:
        spectrum(a)
        exact_deflation(a, b, o.tol)
        return
    n = a.shape[1]
    n_mat = (a.T @ a).tocsr()
    rhs = a.T @ b
    t = time.time()
    agg, na, sa = aggregates(a, owner, o.ring)
    rowagg = np.where(owner >= 0, agg[np.maximum(owner, 0)], -1)
    mult = np.asarray(sa.sum(axis=1)).ravel()
    zr, zc, zv, k = [], [], [], 0
    for i in range(na):
        cols = sa.indices[sa.indptr[i]:sa.indptr[i + 1]]
        rows = np.nonzero(rowagg == i)[0]
        al = a[rows][:, cols].toarray()
        d = 1.0 / mult[cols]
        nd = n_mat[cols][:, cols].toarray() * d[:, None] * d[None, :]
        _, v = la.eigh(al.T @ al, nd + 1e-12 * np.eye(len(cols)))
        for j in range(min(o.nev, len(cols))):
            zr += list(cols)
            zc += [k] * len(cols)
            zv += list(d * v[:, j])
            k += 1
    z = sp.csc_matrix((zv, (zr, zc)), shape=(n, k))
    e = sla.splu((z.T @ n_mat @ z).tocsc())
    sizes = np.bincount(agg)
    print(f"{n} unknowns, {na} aggregates of {sizes.mean():.1f} grains (max {sizes.max()}), coarse dimension {k} "
          f"({100 * k / n:.0f} % of the unknowns), set-up {time.time() - t:.1f} s")
    diag = n_mat.diagonal()
    x0, i0 = cg(n_mat, rhs, lambda r: r, o.tol)
    print(f"CG, no preconditioner: {i0} iterations")
    _, ij = cg(n_mat, rhs, lambda r: r / diag, o.tol)
    print(f"CG, Jacobi: {ij} iterations")

    def additive(r):
        return r / diag + z @ e.solve(z.T @ r)

    def balancing(r):
        qr = z @ e.solve(z.T @ r)
        y = (r - n_mat @ qr) / diag
        return y - z @ e.solve(z.T @ (n_mat @ y)) + qr

    for name, pre in [("additive two-level", additive), ("balancing two-level", balancing)]:
        x, it = cg(n_mat, rhs, pre, o.tol)
        print(f"CG, {name}: {it} iterations ({i0 / it:.2f}x fewer), |x - x_plain|/|x_plain| = "
              f"{np.linalg.norm(x - x0) / np.linalg.norm(x0):.1e}")


if __name__ == "__main__":
    main()
