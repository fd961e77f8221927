#!/usr/bin/env python3
"""Solve systems exported by `grainforce export-system` with the tools a scientist would use
instead, and compare with grainforce's answer.

    grainforce export-system --synth 10000 --noise 0.05 -o sys10k
    grainforce export-system --synth 100000 --lattice --noise 0.05 -o lat100k
    python3 benches/compare.py sys10k [more dirs...]
    python3 benches/compare.py --no-lsqr lat100k   # CHOLMOD only (LSQR takes ~15 min at 10^5)

For each directory (K.mtx = W K, b.mtx = W b, x.mtx = grainforce's answer, scaled unknowns):
- scipy.sparse.linalg.lsqr with atol = btol = 1e-12 (unpreconditioned LSQR);
- if scikit-sparse imports: SuiteSparse CHOLMOD on the normal equations, K^T K x = K^T b
  (supernodal Cholesky, its own fill-reducing ordering), time of analysis + factorisation + solve;
and prints the times, the iterations, and ||x - x_grainforce|| / ||x_grainforce||.
"""
import os
import sys
import time

# One BLAS thread unless asked otherwise: on a loaded 2-core machine OpenBLAS's spinning threads
# made LSQR's vector operations ~35x slower (97 s instead of 2.7 s at 1k grains).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import scipy
import scipy.io
import scipy.sparse as sp
from scipy.sparse.linalg import lsqr

try:
    from sksparse.cholmod import cholesky_AAt
except ImportError:  # scikit-sparse absent: CHOLMOD column skipped
    cholesky_AAt = None


def rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def main(dirs, run_lsqr=True):
    print(f"scipy {scipy.__version__}; CHOLMOD: {'scikit-sparse' if cholesky_AAt else 'not available'}")
    for d in dirs:
        t = time.perf_counter()
        k = sp.csc_matrix(scipy.io.mmread(f"{d}/K.mtx"))
        b = np.asarray(scipy.io.mmread(f"{d}/b.mtx")).ravel()
        try:
            xg = np.asarray(scipy.io.mmread(f"{d}/x.mtx")).ravel()
        except FileNotFoundError:
            xg = None
        t_read = time.perf_counter() - t
        m, n = k.shape
        print(f"{d}: {m} rows x {n} unknowns, {k.nnz} non-zeros (read {t_read:.1f} s)")
        x = None
        if run_lsqr:
            t, c = time.perf_counter(), time.process_time()
            out = lsqr(k, b, atol=1e-12, btol=1e-12, iter_lim=100 * n)
            t_lsqr, c_lsqr = time.perf_counter() - t, time.process_time() - c
            x, istop, itn = out[0], out[1], out[2]
            diff = f"{rel(x, xg):.2e}" if xg is not None else "-"
            print(f"  scipy lsqr     {t_lsqr:9.2f} s (cpu {c_lsqr:.2f} s)  {itn:6d} iterations (istop {istop})  rel. diff to grainforce {diff}")
        if cholesky_AAt is not None:
            t, c = time.perf_counter(), time.process_time()
            kt = sp.csc_matrix(k.T)
            f = cholesky_AAt(kt)
            t_fac = time.perf_counter() - t
            t = time.perf_counter()
            xc = f(kt @ b)
            t_sol = time.perf_counter() - t
            c_all = time.process_time() - c
            diff = f"{rel(xc, xg):.2e}" if xg is not None else "-"
            print(f"  CHOLMOD K^T K  {t_fac + t_sol:9.2f} s (cpu {c_all:.2f} s)  (analysis+factor {t_fac:.2f} s, solve {t_sol:.2f} s)  rel. diff to grainforce {diff}")
            if x is not None:
                print(f"  lsqr vs CHOLMOD rel. diff {rel(x, xc):.2e}")


if __name__ == "__main__":
    args = sys.argv[1:]
    run_lsqr = "--no-lsqr" not in args
    dirs = [a for a in args if a != "--no-lsqr"]
    if not dirs:
        sys.exit(__doc__)
    main(dirs, run_lsqr)
