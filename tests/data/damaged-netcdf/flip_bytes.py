#!/usr/bin/env python3
"""Random byte flips of a results file, each read by `grainforce probe-netcdf` (an in-process
read without the child-process guard): counts the panics, crashes (signals) and slow reads, and
keeps up to three copies of each kind in OUT (docs/robustness.md, "Damaged results files").

    python3 flip_bytes.py GRAINFORCE RESULTS.nc OUT SEED N

e.g. `grainforce demo --grains 60 --increments 2 -q d` for RESULTS = d/results.nc; 600 files
(two seeds of 300) took about a minute on 2 cores.
"""
import os
import random
import shutil
import subprocess
import sys

exe, src_path, out, seed, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
src = open(src_path, "rb").read()
os.makedirs(out, exist_ok=True)
random.seed(seed)
found = {}
for t in range(n):
    b = bytearray(src)
    lim = random.choice([len(b), 65536, 16384])
    for _ in range(random.choice([1, 2, 4, 8])):
        b[random.randrange(min(lim, len(b)))] = random.randrange(256)
    cur = os.path.join(out, f"current{seed}.nc")
    open(cur, "wb").write(b)
    try:
        r = subprocess.run([exe, "probe-netcdf", cur], capture_output=True, timeout=5)
        kind = "signal" if r.returncode < 0 else ("panic" if b"library failed" in r.stderr else f"exit{r.returncode}")
    except subprocess.TimeoutExpired:
        kind = "slow"
    if kind in ("signal", "panic", "slow") or kind not in ("exit0", "exit2"):
        k = found.get(kind, 0)
        found[kind] = k + 1
        if k < 3:
            shutil.copy(cur, os.path.join(out, f"{kind}{seed}_{t}.nc"))
os.remove(os.path.join(out, f"current{seed}.nc"))
print(found)
