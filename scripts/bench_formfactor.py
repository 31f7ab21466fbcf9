"""Form-factor benchmark: time per pair and error against converged cubature for
Waxwork's semi-analytic form factor, the paper's midpoint rule, point sampling
and Monte Carlo, on nearby triangles of a real mesh with receivers on it.

    .venv/bin/python scripts/bench_formfactor.py [--mesh spot.obj] [--write]

``--write`` replaces the form-factor section of docs/benchmarks.md and the
plot docs/img/formfactor_error.png with this run's figures.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchdocs import host, write_section  # noqa: E402

from addon.solver import PRESETS, Material, form_factor, form_factor_reference  # noqa: E402
from addon.solver.form_factor import (  # noqa: E402
    DEFAULT_TOLERANCE,
    form_factor_midpoint,
    form_factor_monte_carlo,
    form_factor_point,
)
from addon.solver.io_mesh import read_mesh  # noqa: E402

MODELS = ROOT.parent / "shared" / "models"
MARK_BEGIN = "<!-- bench_formfactor:begin -->"
MARK_END = "<!-- bench_formfactor:end -->"


def near_pairs(vertices, faces, size_mm, n_receivers, rng):
    """Pairs (receiver, emitter triangle) with the emitter within three of its
    diameters of the receiver. Receivers are face centroids and vertices of
    the mesh scaled so its bounding box is ``size_mm``; their normals are the
    face normal or the area-weighted vertex normal."""
    v = (vertices - vertices.min(axis=0)) / np.ptp(vertices, axis=0).max() * size_mm
    tri = v[faces]
    centroid = tri.mean(axis=1)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_n = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    vert_n = np.zeros_like(v)
    for k in range(3):
        np.add.at(vert_n, faces[:, k], cross)
    vert_n /= np.linalg.norm(vert_n, axis=1, keepdims=True)
    diam = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    half = n_receivers // 2
    sel_f = rng.choice(len(faces), half, replace=False)
    sel_v = rng.choice(len(v), n_receivers - half, replace=False)
    points = np.concatenate([centroid[sel_f], v[sel_v]])
    normals = np.concatenate([face_n[sel_f], vert_n[sel_v]])
    rec, emi = [], []
    for i, p in enumerate(points):
        near = np.flatnonzero(np.linalg.norm(centroid - p, axis=1) <= 3 * diam)
        rec.append(np.full(near.size, i))
        emi.append(near)
    rec, emi = np.concatenate(rec), np.concatenate(emi)
    return tri[emi], points[rec], normals[rec]


def timed(fn, repeats=3):
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def errors(F, ref):
    keep = ref > 1e-250
    e = np.abs(F[keep] - ref[keep]) / ref[keep]
    return np.median(e), np.percentile(e, 99), e.max(), e


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="spot.obj")
    ap.add_argument("--receivers", type=int, default=1500, help="receivers for the timing set")
    ap.add_argument("--error-pairs", type=int, default=1500, help="pairs checked against the reference")
    ap.add_argument("--write", action="store_true", help="update docs/benchmarks.md and the plot")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    vertices, faces = read_mesh(MODELS / args.mesh)
    lines = []

    def out(s=""):
        print(s)
        lines.append(s)

    out(f"Mesh {args.mesh} ({len(faces)} triangles); receivers at face centroids and vertices; emitters within")
    out("three diameters. Errors against adaptive cubature converged to 1e-11 (values below 1e-250 left out).")
    out(f"Machine: {host()}; default tolerance {DEFAULT_TOLERANCE:g}.")
    out()

    # 1. All methods, marble at 10 cm (the paper's Table 4 setting).
    marble = Material.preset("marble")
    T, X, N = near_pairs(vertices, faces, 100.0, args.receivers, rng)
    sub = rng.choice(len(T), min(args.error_pairs, len(T)), replace=False)
    ref = form_factor_reference(T[sub], X[sub], N[sub], marble, rel_tol=1e-11)
    methods = [
        ("semi-analytic (Waxwork), default tolerance", lambda t, x, n: form_factor(t, x, n, marble), None),
        ("semi-analytic, tolerance 1e-8", lambda t, x, n: form_factor(t, x, n, marble, tolerance=1e-8), None),
        ("paper's midpoint rule (eq. 17, 19)", lambda t, x, n: form_factor_midpoint(t, x, n, marble), None),
        ("point sample (centroid)", lambda t, x, n: form_factor_point(t, x, n, marble), None),
        ("Monte Carlo, 12 samples", lambda t, x, n: form_factor_monte_carlo(t, x, n, marble, 12), None),
        ("Monte Carlo, 100 samples", lambda t, x, n: form_factor_monte_carlo(t, x, n, marble, 100), None),
        ("Monte Carlo, 10000 samples", lambda t, x, n: form_factor_monte_carlo(t, x, n, marble, 10000), 20000),
    ]
    out(f"## Marble, object 10 cm: {len(T)} pairs timed, {len(sub)} checked")
    out()
    out("| method | us / pair | M pairs / s | median rel. error | 99th pct | max |")
    out("|---|---|---|---|---|---|")
    curves = {}
    for name, fn, limit in methods:
        k = len(T) if limit is None else min(limit, len(T))
        _, seconds = timed(lambda fn=fn, k=k: fn(T[:k], X[:k], N[:k]), repeats=3 if limit is None else 1)
        med, p99, mx, e = errors(fn(T[sub], X[sub], N[sub]), ref)
        curves[name] = e
        out(f"| {name} | {seconds / k * 1e6:.2f} | {k / seconds / 1e6:.3f} | {med:.1e} | {p99:.1e} | {mx:.1e} |")
    out()

    # 2. Waxwork's form factor over every preset and object scale.
    out("## Semi-analytic form factor by preset and object scale (default tolerance)")
    out()
    out("| preset | scale | pairs | M pairs / s | median | 99th pct | max |")
    out("|---|---|---|---|---|---|---|")
    worst = (0.0, 0.0)
    for size in (1.0, 10.0, 100.0, 1000.0):
        T2, X2, N2 = near_pairs(vertices, faces, size, 300, rng)
        sub2 = rng.choice(len(T2), min(300, len(T2)), replace=False)
        for name in sorted(PRESETS):
            m = Material.preset(name)
            _, seconds = timed(lambda m=m, T2=T2, X2=X2, N2=N2: form_factor(T2, X2, N2, m), repeats=2)
            ref2 = form_factor_reference(T2[sub2], X2[sub2], N2[sub2], m, rel_tol=1e-11)
            med, p99, mx, _ = errors(form_factor(T2[sub2], X2[sub2], N2[sub2], m), ref2)
            worst = (max(worst[0], med), max(worst[1], p99))
            label = f"{size / 10:g} cm" if size < 1000 else "1 m"
            out(f"| {name} | {label} | {len(T2)} | {len(T2) / seconds / 1e6:.3f} | {med:.1e} | {p99:.1e} | {mx:.1e} |")
    out()
    out(
        f"Worst median {worst[0]:.1e} and worst 99th percentile {worst[1]:.1e} over all presets and scales "
        "(floors: 1e-4 and 1e-2)."
    )

    if args.write:
        write_docs(lines, curves)


def write_docs(lines, curves):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = ROOT / "docs" / "img"
    img.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, e in curves.items():
        e = np.sort(np.maximum(e, 1e-17))
        ax.plot(e, np.linspace(0, 1, e.size), label=name)
    ax.set_xscale("log")
    ax.set_xlabel("relative error against converged cubature")
    ax.set_ylabel("fraction of pairs")
    ax.set_title("Form factor, marble at 10 cm, near field")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(img / "formfactor_error.png", dpi=120)
    write_section(MARK_BEGIN, MARK_END, [*lines, "", "![error distribution](img/formfactor_error.png)"])


if __name__ == "__main__":
    main()
