#!/usr/bin/env python3
"""Read grainforce results files (netCDF-4) with xarray.

The layout is described in ``schemas/results.cdl`` and ``docs/results-file.md``. Conventions:
SI units, tension positive; ``contact_force`` is the force on ``contact_grain_a`` exerted by
``contact_grain_b`` (or by the boundary ``contact_boundary``); ``contact_normal_force`` is positive
in compression.

Library use::

    import grainforce_results as gr
    ds = gr.open_results("results.nc")
    inc = gr.select_increment(ds, 20)              # one load step
    c = gr.contact(ds, 12, 40)                     # contact 12-40 over all increments
    w = gr.contact(ds, 12, "zmax")                 # grain 12 on boundary zmax
    ds.contact_force.sel(contact="12-40", component="z")
    gr.plot_macro(ds, "macro.png")                 # ⟨σ_zz⟩ (⟨σ_yy⟩ in 2D) vs applied

Command line::

    python3 grainforce_results.py summary results.nc
    python3 grainforce_results.py plot results.nc macro.png [--component zz]
    python3 grainforce_results.py --check results.nc expected.json   # used by cargo test

Needs xarray and netCDF4; matplotlib only for plotting (skipped with a note if missing).
"""

import json
import math
import sys

import numpy as np
import xarray as xr


def _label(a, b, boundary):
    return f"{a}-{boundary}" if boundary else f"{a}-{b}"


def open_results(path):
    """Open a results file as an ``xarray.Dataset`` with friendly coordinates.

    The ``contact`` dimension is indexed by the label ``"12-40"`` (grains 12 and 40) or
    ``"12-zmax"`` (grain 12 on boundary zmax), so ``ds.sel(contact="12-40")`` works;
    ``contact_grain_a``, ``contact_grain_b`` and ``contact_boundary`` become coordinates too.
    ``component``, ``row`` and ``col`` are indexed by ``"x"``, ``"y"`` (, ``"z"``) and
    ``increment`` and ``grain`` by their ids.
    """
    ds = xr.open_dataset(path)
    if ds.attrs.get("grainforce_format", "").split(" ")[:2] != ["grainforce", "results"]:
        raise ValueError(f"{path}: not a grainforce results file (no 'grainforce_format' attribute)")
    if "contact_label" in ds:
        labels = [str(s) for s in ds["contact_label"].values]
    else:
        labels = [
            _label(a, b, str(n))
            for a, b, n in zip(
                ds["contact_grain_a"].values, ds["contact_grain_b"].values, ds["contact_boundary"].values
            )
        ]
    ds = ds.drop_vars("contact_label", errors="ignore")
    ds = ds.set_coords(["contact_grain_a", "contact_grain_b", "contact_boundary"])
    if len(set(labels)) == len(labels):
        ds = ds.assign_coords(contact=("contact", labels))
    else:
        # A boundary named like a grain id ("1-2" twice): keep positions, offer the labels.
        ds = ds.assign_coords(contact_label=("contact", labels))
    ds["contact"].attrs.update(long_name="contact label grain_a-grain_b or grain_a-boundary", units="1")
    return ds


def select_increment(ds, increment):
    """The dataset at one increment (by id), with absent grains and contacts dropped."""
    ids = [int(i) for i in ds["increment"].values]
    if int(increment) not in ids:
        raise KeyError(f"increment {increment} is not in the file (increments: {ids})")
    one = ds.sel(increment=int(increment))
    one = one.isel(grain=np.flatnonzero(one["grain_present"].values == 1))
    one = one.isel(contact=np.flatnonzero(one["contact_present"].values == 1))
    return one


def contact(ds, a, b):
    """The contact between grain ``a`` and grain ``b`` (an int) or boundary ``b`` (a str), over
    all increments.

    Returned with the convention of the question asked: if the file stores the pair as (b, a),
    ``contact_force`` and ``contact_normal`` are negated (the force on ``a`` from ``b`` is minus
    the force on ``b`` from ``a``), and the attribute ``reversed`` is 1.
    """
    ga = ds["contact_grain_a"].values
    gb = ds["contact_grain_b"].values
    bn = np.array([str(s) for s in ds["contact_boundary"].values])
    if isinstance(b, str):
        hits = np.flatnonzero((ga == a) & (bn == b))
        flip = False
    else:
        hits = np.flatnonzero((ga == a) & (gb == b) & (bn == ""))
        flip = False
        if hits.size == 0:
            hits = np.flatnonzero((ga == b) & (gb == a) & (bn == ""))
            flip = True
    if hits.size == 0:
        raise KeyError(f"no contact between grain {a} and {'boundary ' + b if isinstance(b, str) else 'grain ' + str(b)}")
    c = ds.isel(contact=int(hits[0]))
    if flip:
        c = c.copy()
        for name in ("contact_force", "contact_normal"):
            attrs = c[name].attrs
            c[name] = -c[name]
            c[name].attrs.update(attrs)
    c.attrs["reversed"] = int(flip)
    return c


def _component(ds_var, component):
    r, k = component
    return ds_var.sel(row=r, col=k)


def plot_macro(ds, out_png, component=None):
    """Plot the reconstructed and measured macroscopic stress ⟨σ⟩ (one component, Pa) against the
    applied stress (where known) or the applied load; writes ``out_png``.

    ``component`` is a (row, col) pair of labels, by default the last axis: ("z", "z") in 3D,
    ("y", "y") in 2D.

    Returns True if the plot was written, False (with a note on stderr) if matplotlib is missing
    or there is nothing to plot against.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("grainforce_results: matplotlib is not installed; no plot written", file=sys.stderr)
        return False
    if component is None:
        last = str(ds["row"].values[-1])
        component = (last, last)
    rec = _component(ds["macro_stress_reconstructed"], component).values
    meas = _component(ds["macro_stress_measured"], component).values
    applied = _component(ds["macro_stress_applied"], component).values
    load = ds["applied_load"].values if "applied_load" in ds else np.full(rec.shape, np.nan)
    # Against the applied stress where it is known for at least as many increments as the load.
    n_stress, n_load = int(np.isfinite(applied).sum()), int(np.isfinite(load).sum())
    if n_stress == 0 and n_load == 0:
        print("grainforce_results: no applied stress or load in the file; no plot written", file=sys.stderr)
        return False
    against_stress = n_stress >= n_load
    if against_stress:
        x, xlabel = applied, f"applied stress σ_{component[0]}{component[1]} (Pa)"
    else:
        x, xlabel = load, "applied load (N)"
    shown = np.isfinite(x)
    if shown.sum() < x.size:
        print(f"grainforce_results: {x.size - shown.sum()} increment(s) without an applied value not plotted", file=sys.stderr)
    x, rec, meas = x[shown], rec[shown], meas[shown]
    order = np.argsort(x)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(x[order], rec[order], "o-", label="reconstructed (forces, Eq. 12)")
    ax.plot(x[order], meas[order], "s--", label="measured (grain stresses, Eq. 11)")
    if against_stress:
        lim = [np.min(x), np.max(x)]
        ax.plot(lim, lim, "k:", lw=1, label="equal to applied")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"⟨σ_{component[0]}{component[1]}⟩ (Pa, tension positive)")
    ax.set_title(ds.attrs.get("campaign", ""))
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return True


def _close(a, b):
    if a is None or b is None:
        a = float("nan") if a is None else a
        b = float("nan") if b is None else b
    a, b = float(a), float(b)
    return (math.isnan(a) and math.isnan(b)) or a == b


def check(path, expected_path):
    """Compare a file with what the Rust side says it wrote; returns a list of failures."""
    with open(expected_path) as f:
        exp = json.load(f)
    fails = []
    ds = open_results(path)
    raw = xr.open_dataset(path)
    for name, n in exp["dims"].items():
        if ds.sizes.get(name) != n:
            fails.append(f"dimension {name}: {ds.sizes.get(name)} != {n}")
    for name, v in exp["variables"].items():
        if name not in raw.variables:
            fails.append(f"variable {name} missing")
            continue
        var = raw[name]
        if list(var.dims) != v["dims"]:
            fails.append(f"{name}: dims {list(var.dims)} != {v['dims']}")
        if list(var.shape) != v["shape"]:
            fails.append(f"{name}: shape {list(var.shape)} != {v['shape']}")
        if var.attrs.get("units") != v["units"]:
            fails.append(f"{name}: units {var.attrs.get('units')!r} != {v['units']!r}")
    for name in raw.variables:
        for a in ("units", "long_name"):
            if a not in raw[name].attrs:
                fails.append(f"{name}: no {a}")
    for k, v in exp["global_attributes"].items():
        if raw.attrs.get(k) != v:
            fails.append(f"global attribute {k}: {raw.attrs.get(k)!r} != {v!r}")
    for item in exp["values"]:
        got = ds[item["variable"]].sel(**item["sel"]).values
        if not _close(got, item["value"]):
            fails.append(f"{item['variable']}{item['sel']}: {got} != {item['value']}")
    for item in exp["contacts"]:
        c = contact(ds, item["a"], item["b"])
        got = c[item["variable"]].sel(increment=item["increment"], component=item["component"]).values
        if not _close(got, item["value"]):
            fails.append(f"contact({item['a']}, {item['b']}).{item['variable']}: {got} != {item['value']}")
        if c.attrs["reversed"] != item["reversed"]:
            fails.append(f"contact({item['a']}, {item['b']}): reversed {c.attrs['reversed']} != {item['reversed']}")
    for item in exp["present"]:
        one = select_increment(ds, item["increment"])
        grains = [int(g) for g in one["grain"].values]
        contacts = [str(c) for c in one["contact"].values]
        if grains != item["grains"]:
            fails.append(f"increment {item['increment']}: grains {grains} != {item['grains']}")
        if contacts != item["contacts"]:
            fails.append(f"increment {item['increment']}: contacts {contacts} != {item['contacts']}")
    if "plot" in exp:
        ok = plot_macro(ds, exp["plot"])
        if ok:
            import os

            if not os.path.getsize(exp["plot"]) > 0:
                fails.append("plot_macro wrote an empty file")
        else:
            print("grainforce_results: plotting skipped", file=sys.stderr)
    return fails


def _summary(path):
    ds = open_results(path)
    print(f"{path}: {ds.attrs.get('title', '')} (campaign {ds.attrs.get('campaign', '')}, {ds.attrs.get('source', '')})")
    print(f"  {ds.sizes['increment']} increments, {ds.sizes['grain']} grains, {ds.sizes['contact']} contacts, {ds.sizes['component']}D")
    for i in range(ds.sizes["increment"]):
        one = ds.isel(increment=i)
        print(
            f"  increment {int(one['increment'])}: status {int(one['status'])}, "
            f"{int(one['n_contacts'])} contacts, relative residual {float(one['relative_residual']):.3g}"
        )


def main(argv):
    if len(argv) == 4 and argv[1] == "--check":
        fails = check(argv[2], argv[3])
        for f in fails:
            print("FAIL:", f, file=sys.stderr)
        print(f"checked {argv[2]} against {argv[3]}: {len(fails)} failure(s)")
        return 1 if fails else 0
    if len(argv) == 3 and argv[1] == "summary":
        _summary(argv[2])
        return 0
    if len(argv) in (4, 6) and argv[1] == "plot":
        comp = None
        if len(argv) == 6 and argv[4] == "--component" and len(argv[5]) == 2:
            comp = (argv[5][0], argv[5][1])
        return 0 if plot_macro(open_results(argv[2]), argv[3], comp) else 1
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
