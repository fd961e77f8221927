"""Random byte flips of an HDF5 label volume, each read by `grainforce fabric` (guarded) or, with
--unguarded, by `grainforce probe-labels` (the child's in-process read): prints every run that
crashed, hung, panicked or was refused as damaged (docs/robustness.md, "Session 21").

    python3 flip_bytes.py GRAINFORCE SOUND.h5 SEED COUNT [--unguarded]
"""
import os, random, shutil, subprocess, sys, tempfile, time

exe, src, seed, count = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
unguarded = "--unguarded" in sys.argv
random.seed(seed)
sound = bytearray(open(src, "rb").read())
work = tempfile.mkdtemp()
env = dict(os.environ, GRAINFORCE_PROBE_TIMEOUT="3")
codes = {}
for t in range(count):
    c = bytearray(sound)
    edits = []
    for _ in range(random.choice([1, 1, 2, 3])):
        # The metadata (object headers, the chunk index) is mostly in the first 4 KiB.
        at = random.randrange(0, min(len(c), 4096)) if random.random() < 0.8 else random.randrange(len(c))
        v = random.randrange(256)
        if c[at] != v:
            c[at] = v
            edits.append((at, v))
    p = os.path.join(work, "m.h5")
    open(p, "wb").write(c)
    out = os.path.join(work, "out")
    cmd = [exe, "probe-labels", "--dataset", "/labels", "--", p] if unguarded else [exe, "fabric", p, "--dataset", "/labels", "--voxel-size", "10um", "--output", out]
    t0 = time.time()
    try:
        r = subprocess.run(cmd, capture_output=True, timeout=30, env=env)
        codes[r.returncode] = codes.get(r.returncode, 0) + 1
        err = r.stderr.decode(errors="replace")
        if r.returncode not in (0, 2) or "panicked" in err:
            print("BAD", r.returncode, edits, err[-300:].strip(), flush=True)
        elif "damaged file" in err:
            print("DAMAGED", edits, err.strip().splitlines()[-1][:160], f"{time.time() - t0:.1f} s", flush=True)
    except subprocess.TimeoutExpired:
        codes["hang"] = codes.get("hang", 0) + 1
        print("HANG", edits, flush=True)
    shutil.rmtree(out, ignore_errors=True)
print("done", src, "seed", seed, "exit codes", codes)
