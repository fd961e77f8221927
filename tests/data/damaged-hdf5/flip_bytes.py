"""Random byte flips of an HDF5 input, each read by grainforce: prints every run that crashed,
hung, panicked, or was refused as damaged (docs/robustness.md, "Damaged HDF5 inputs").

    python3 flip_bytes.py GRAINFORCE labels.h5 SEED COUNT [--unguarded]
        each copy read by `grainforce fabric COPY --dataset /labels`;
    python3 flip_bytes.py GRAINFORCE fabric.h5 SEED COUNT --tables stress.csv [--unguarded]
        each copy read by `grainforce check` of a one-increment manifest (fabric = COPY).

--unguarded sets GRAINFORCE_NO_PROBE=1: the file is read in grainforce's own process only.
"""
import os, random, shutil, subprocess, sys, tempfile, time

exe, src, seed, count = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
unguarded = "--unguarded" in sys.argv
tables = sys.argv[sys.argv.index("--tables") + 1] if "--tables" in sys.argv else None
random.seed(seed)
sound = bytearray(open(src, "rb").read())
work = tempfile.mkdtemp()
env = dict(os.environ, GRAINFORCE_PROBE_TIMEOUT="3")
if unguarded:
    env["GRAINFORCE_NO_PROBE"] = "1"
if tables:
    shutil.copy(tables, os.path.join(work, "stress.csv"))
    with open(os.path.join(work, "campaign.toml"), "w") as f:
        f.write('[campaign]\nname = "flip"\ndimensions = 3\nlength_unit = "m"\nstress_unit = "Pa"\nforce_unit = "N"\n'
                '\n[[increment]]\nid = 0\nfabric = "m.h5"\nstress = "stress.csv"\n')
# The metadata (object headers, B-trees, heaps) is mostly near the start of these small files.
head = 8192 if tables else 4096
codes = {}
for t in range(count):
    c = bytearray(sound)
    edits = []
    for _ in range(random.choice([1, 1, 2, 3])):
        at = random.randrange(0, min(len(c), head)) if random.random() < 0.8 else random.randrange(len(c))
        v = random.randrange(256)
        if c[at] != v:
            c[at] = v
            edits.append((at, v))
    open(os.path.join(work, "m.h5"), "wb").write(c)
    out = os.path.join(work, "out")
    if tables:
        cmd = [exe, "check", "campaign.toml"]
    else:
        cmd = [exe, "fabric", "m.h5", "--dataset", "/labels", "--voxel-size", "10um", "--output", out]
    t0 = time.time()
    try:
        r = subprocess.run(cmd, capture_output=True, timeout=30, env=env, cwd=work)
        codes[r.returncode] = codes.get(r.returncode, 0) + 1
        text = (r.stdout + r.stderr).decode(errors="replace")
        if r.returncode not in (0, 1, 2) or "panicked" in text:
            print("BAD", r.returncode, edits, text[-300:].strip(), flush=True)
        elif "damaged file" in text:
            line = next(l for l in text.splitlines() if "damaged file" in l)
            print("DAMAGED", edits, line.strip()[:160], f"{time.time() - t0:.1f} s", flush=True)
    except subprocess.TimeoutExpired:
        codes["hang"] = codes.get("hang", 0) + 1
        print("HANG", edits, flush=True)
    shutil.rmtree(out, ignore_errors=True)
print("done", src, "seed", seed, "exit codes", codes)
