"""Hierarchical-solver benchmark: the paper's Table 3 side by side (links, time
per mode, memory), error against brute force, time against error, the speed-up
over brute force and over point sampling by object scale (the paper's Table
5), and the scaling exponents. Marble, objects of about 10 cm.

    .venv/bin/python scripts/bench_solver.py [--quick] [--write]

``--write`` replaces the solver section of docs/benchmarks.md and its plots.
Brute-force answers are cached in .cache/ (they take minutes).
"""

import argparse
import itertools
import sys
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchdocs import host, write_section  # noqa: E402

from addon.solver import Material, SubsurfaceSolver, brute_force_radiosity, compiled, warm_up  # noqa: E402
from addon.solver import links as lk  # noqa: E402
from addon.solver.form_factor import sample_sides  # noqa: E402
from addon.solver.io_mesh import read_mesh, sphere  # noqa: E402
from addon.solver.mesh import face_geometry  # noqa: E402

MODELS = ROOT.parent / "shared" / "models"
CACHE = ROOT / ".cache"
MARK_BEGIN = "<!-- bench_solver:begin -->"
MARK_END = "<!-- bench_solver:end -->"
MARBLE = Material.preset("marble")
FRAMES = 7  # timed frames of the wobble and of the pose
ELL = float(MARBLE.z_r.min())  # the mean free path 1/sigma_t', mm (its shortest channel)


def scaled(v, size_mm=100.0):
    return (v - v.min(axis=0)) / np.ptp(v, axis=0).max() * size_mm


def lighting(v, f):
    """A sun from above-front plus 10% sky, per face (the benchmark's light)."""
    _, _, n, _ = face_geometry(v, f)
    d = np.array([0.3, 0.5, -0.8]) / np.linalg.norm([0.3, 0.5, -0.8])
    return (np.maximum(0.0, n @ -d) + 0.1)[:, None] * np.ones(3)


def wobble(v, t, amplitude=0.5):
    """One frame of a whole-mesh deformation: every vertex moves (mm)."""
    c = v - v.mean(axis=0)
    return v + amplitude * np.sin(c[:, [1, 2, 0]] / 12.0 + t)


def bend(v, t, part=0.15, amplitude=3.0):
    """A pose: the last ``part`` of the mesh along its longest axis bends
    sideways, up to ``t * amplitude`` mm at its tip, the rest stays."""
    axis = int(np.argmax(np.ptp(v, axis=0)))
    x = v[:, axis]
    cut = np.quantile(x, 1.0 - part)
    out = v.copy()
    out[:, (axis + 1) % 3] += t * amplitude * (np.maximum(x - cut, 0.0) / (x.max() - cut)) ** 2
    return out


def reference(name, v, f, E, receivers, material=MARBLE, timed=True):
    """Brute-force B at ``receivers`` (cached in .cache/), and the seconds a
    brute-force solve of every face takes, timed on 40 receivers in this run
    (None unless ``timed``)."""
    CACHE.mkdir(exist_ok=True)
    which = zlib.crc32(np.asarray(receivers, dtype=np.int64).tobytes())
    path = CACHE / f"bf_{name}_{len(f)}_{len(receivers)}_{which:08x}.npy"
    if path.exists():
        B = np.load(path)
    else:
        B = brute_force_radiosity(v, f, E, material, receivers=receivers)
        np.save(path, B)
    if not timed:
        return B, None
    some = receivers[:: max(1, len(receivers) // 40)][:40]
    # Once untimed, on the same receivers: with the answers cached, the first call would time numba
    # compiling (one receiver was not enough after a kernel changed: woody read 488 s instead of 10-15).
    brute_force_radiosity(v, f, E, material, receivers=some)
    t = time.perf_counter()
    brute_force_radiosity(v, f, E, material, receivers=some)
    return B, (time.perf_counter() - t) * len(f) / len(some)


def errors(B, R):
    e = np.abs(B - R) / R
    return float(np.sqrt(np.mean(e**2))), float(e.max())


def near_solve(v, f, E, near_field, spacing):
    """B, seconds (the median of three on-the-fly solves, or of those that
    fit in 3 s) and mean samples per near link, with near links by
    ``near_field`` (``SubsurfaceSolver.near_field``)."""
    s = SubsurfaceSolver(v, f, MARBLE, mode="on-the-fly")
    s.near_field, s.near_spacing = near_field, spacing
    times = []
    while len(times) < 3 and sum(times) < 3.0:
        t = time.perf_counter()
        B = s.face_radiosity(E)
        times.append(time.perf_counter() - t)
    seconds = float(np.median(times))
    samples = 1.0
    if spacing is not None:
        *_, near, _ = lk.refine(s.tree, s.geom, s.material, s.oracle)
        samples = float(np.mean(sample_sides(s._triangles_mm[s.tree.order[near[:, 1]]], spacing) ** 2))
    return B, seconds, samples


def timed_modes(v, f, E, material=MARBLE, tolerance=None, modes=("on-the-fly", "incremental", "render")):
    """Seconds per mode: on-the-fly solve, incremental solve after a whole-mesh
    deformation, render (a new irradiance). Also links and memory."""
    kw = {} if tolerance is None else {"tolerance": tolerance}
    out = {}
    w, w2, w3 = wobble(v, 0.0), wobble(v, 0.3), wobble(v, 0.6)
    if "on-the-fly" in modes:
        s = SubsurfaceSolver(v, f, material, mode="on-the-fly", **kw)
        times = []
        for _ in range(3):
            t = time.perf_counter()
            B = s.face_radiosity(E)
            times.append(time.perf_counter() - t)
        out["on-the-fly"] = float(np.median(times))
        out["B"], out["stats"] = B, dict(s.stats)
        # Memory in a second solve: tracing slows numpy's allocations.
        tracemalloc.start()
        s.face_radiosity(E)
        # With the buffers it keeps from the solve before (``Arena``).
        out["peak_MB"] = (tracemalloc.get_traced_memory()[1] + s.stats["scratch_bytes"]) / 1e6
        tracemalloc.stop()
    if "incremental" in modes:
        # The wobble's frames from the second on are timed, as the pose's
        # (the first after a link from scratch read 40-90 ms more at 32K:
        # docs/design.md, Modes): the median of ``FRAMES``, since one
        # frame's time moved by up to 30% between runs, and the median of
        # three by up to 1.3x between the tables of one run.
        s = SubsurfaceSolver(w, f, material, mode="incremental", **kw)
        s.face_radiosity(E)
        s.update_geometry(w2)
        s.face_radiosity(E)
        times = []
        for k in range(FRAMES):
            t = time.perf_counter()
            s.update_geometry(w3 if k == 0 else wobble(v, 0.6 + 0.3 * k))
            B = s.face_radiosity(E)
            times.append(time.perf_counter() - t)
            out.setdefault("B_incremental", B)  # the third frame's, at w3
        out["incremental"] = float(np.median(times))
        out["incremental_frames"] = times
        out["incremental_recomputed"] = s.stats["recomputed"] / max(s.stats["links"], 1)
        # A pose: one end bends further each frame; the median of frames 2 on.
        s = SubsurfaceSolver(v, f, material, mode="incremental", **kw)
        s.face_radiosity(E)
        times = []
        for k in range(FRAMES + 1):
            s.update_geometry(bend(v, 1.0 + 0.2 * k))
            t = time.perf_counter()
            s.face_radiosity(E)
            times.append(time.perf_counter() - t)
        out["pose"] = float(np.median(times[1:]))
        out["pose_recomputed"] = s.stats["recomputed"] / max(s.stats["links"], 1)
    if "render" in modes:
        s = SubsurfaceSolver(v, f, material, mode="render", **kw)
        s.face_radiosity(E)
        best = np.inf
        for k in range(3):
            t = time.perf_counter()
            s.face_radiosity(E * (1.0 + 0.1 * k))
            best = min(best, time.perf_counter() - t)
        out["render"] = best
        out["links_MB"] = sum(p.nbytes for p in s._links) / 1e6
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the 130K meshes and the scale sweep")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    lines = []

    def out(s=""):
        print(s, flush=True)
        lines.append(s)

    warm_up()
    kernels = f"compiled (numba {compiled.numba.__version__})" if compiled.ENABLED else "numpy only"

    # 1. Table 3: spheres (8 4^k triangles) and the test models, 10 cm, marble.
    cases = [(f"sphere-{8 * 4**k}", *sphere(k, 50.0)) for k in (4, 5, 6) + (() if args.quick else (7,))]
    for name in ("woody.obj", "spot.obj", "cheburashka.obj") + (() if args.quick else ("stanford-bunny.obj",)):
        if (MODELS / name).exists():
            v, f = read_mesh(MODELS / name)
            cases.append((name.split(".")[0], scaled(v), f))
    cases.sort(key=lambda c: len(c[2]))
    out("## Hierarchical solver: marble, objects 10 cm across, default tolerance")
    out()
    out("Light: a sun plus 10% sky, per face. Errors of per-face B against `brute_force_radiosity` (all faces up")
    out(f"to 8K triangles, else 300 random receivers). Incremental: frames 2-{FRAMES + 1} of a whole-mesh wobble")
    out(f"(every vertex moves up to 0.5 mm), the median; incremental, pose: frames 2-{FRAMES + 1} of a bend of the")
    out("mesh's last 15% along its longest axis (0.6 mm more at the tip each), the median; render: a new")
    out("irradiance, the best of three; on the fly: the median of three solves.")
    out("Memory: the link set, and the peak traced by tracemalloc during an on-the-fly solve plus the buffers")
    out(f"that mode keeps between solves. Kernels: {kernels}, timed after a warm-up solve")
    out(f"(`warm_up`: compilation is not timed). Host: {host()}.")
    out()
    out(
        "| mesh | triangles | links | links / tri | on-the-fly ms | incremental ms (recomputed) |"
        " incremental, pose ms (recomputed) | render ms |"
        " links MB | peak MB | RMS err | max err | brute force s | speed-up |"
    )
    out("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows, chosen, wobbles = [], {}, []
    for name, v, f in cases:
        E = lighting(v, f)
        big = len(f) > 140_000
        modes = ("on-the-fly",) if big else ("on-the-fly", "incremental", "render")
        res = timed_modes(v, f, E, modes=modes)
        receivers = np.arange(len(f)) if len(f) <= 8200 else np.sort(rng.choice(len(f), 300, replace=False))
        R, bf_full = reference(name, v, f, E, receivers)
        chosen[name] = receivers, R
        if name == "sphere-32768":
            wobbles.append((name, res["incremental_frames"]))
        rms, mx = errors(res["B"][receivers], R)
        st = res["stats"]
        rows.append(
            (
                name,
                len(f),
                st["links"],
                res["on-the-fly"],
                res.get("incremental", np.nan),
                res.get("render", np.nan),
                res.get("pose", np.nan),
            )
        )
        inc = (
            f"{res['incremental'] * 1e3:.0f} ({100 * res['incremental_recomputed']:.0f}%)"
            if "incremental" in res
            else "-"
        )
        pose = f"{res['pose'] * 1e3:.0f} ({100 * res['pose_recomputed']:.0f}%)" if "pose" in res else "-"
        ren = f"{res['render'] * 1e3:.0f}" if "render" in res else "-"
        mb = f"{res['links_MB']:.0f}" if "links_MB" in res else "-"
        out(
            f"| {name} | {len(f)} | {st['links'] / 1e6:.2f}M | {st['links_per_face']:.0f} | "
            f"{res['on-the-fly'] * 1e3:.0f} | {inc} | {pose} | {ren} | {mb} | {res['peak_MB']:.0f} | "
            f"{rms:.1e} | {mx:.1e} |"
            f" {bf_full:.0f} | {bf_full / res['on-the-fly']:.0f}x |"
        )
    out()
    out(
        "Brute force: seconds for all faces (timed on 40 receivers in this run, scaled to all faces); speed-up:"
        " brute force over on-the-fly."
    )
    for name, frames in wobbles:
        out(f"The wobble's frames on {name}: {', '.join(f'{t * 1e3:.0f}' for t in frames)} ms.")
    out()
    spheres = [r for r in rows if r[0].startswith("sphere")]
    if len(spheres) >= 2:
        F = np.log([r[1] for r in spheres])
        for label, col in (("links", 2), ("on-the-fly times", 3)):
            slope = np.polyfit(F, np.log([r[col] for r in spheres]), 1)[0]
            out(f"Scaling on the spheres: {label} grow as triangles^{slope:.2f}.")
        lpt = [r[2] / r[1] for r in spheres]
        ratios = [b / a for a, b in itertools.pairwise(lpt)]
        out(f"Links per triangle per four-fold increase: {', '.join(f'{q:.2f}x' for q in ratios)} (floor: < 1.3x).")
        out()

    # 1b. The compiled kernels against the numpy code, on the 32K sphere.
    if compiled.ENABLED:
        v, f = sphere(6, 50.0)
        E = lighting(v, f)
        fast = timed_modes(v, f, E)
        compiled.ENABLED = False
        slow = timed_modes(v, f, E)
        compiled.ENABLED = True
        err = np.abs(fast["B"] - slow["B"]).max() / np.abs(slow["B"]).max()
        out("## Compiled kernels against the numpy code (32,768-triangle sphere)")
        out()
        out(f"Same links; B differs by at most {err:.1e} of its peak (the near-field quadratures differ within")
        out("their tolerance).")
        out()
        out("| mode | numpy ms | compiled ms | speed-up |")
        out("|---|---|---|---|")
        for key, label in (("on-the-fly", "on-the-fly"), ("incremental", "incremental"), ("pose", "incremental, pose"),
                           ("render", "render")):  # fmt: skip
            out(f"| {label} | {1e3 * slow[key]:.0f} | {1e3 * fast[key]:.0f} | {slow[key] / fast[key]:.1f}x |")
        out()

    # 2. Time against error: a tolerance sweep on the 8K sphere (full brute force).
    v, f = sphere(5, 50.0)
    E = lighting(v, f)
    R, _ = reference("sphere-8192", v, f, E, np.arange(len(f)), timed=False)
    out("## Time against error (8,192-triangle sphere, on-the-fly)")
    out()
    out("| tolerance | links / tri | on-the-fly ms | RMS err | max err |")
    out("|---|---|---|---|---|")
    sweep = []
    for tol in (0.02, 0.05, 0.1, 0.2, 0.4):
        s = SubsurfaceSolver(v, f, MARBLE, mode="on-the-fly", tolerance=tol)
        t = time.perf_counter()
        B = s.face_radiosity(E)
        seconds = time.perf_counter() - t
        rms, mx = errors(B, R)
        sweep.append((tol, seconds, rms, mx))
        out(f"| {tol} | {s.stats['links_per_face']:.0f} | {seconds * 1e3:.0f} | {rms:.1e} | {mx:.1e} |")
    out()

    # 2b. The tolerance on every mesh up to 32K, every mode, errors on the fly and incremental.
    out("## Tolerance by mesh (every mode; errors on the fly and incremental)")
    out()
    out("As Table 3 at three tolerances (0.1 is the default, 0.2 the Blender viewport's: Viewport Tolerance).")
    out("Incremental errors: B after the wobble's third frame against brute force at that frame's geometry.")
    out()
    out(
        "| mesh | tolerance | links / tri | on-the-fly ms | incremental ms | incremental, pose ms | render ms |"
        " RMS / max err, on the fly | RMS / max err, incremental |"
    )
    out("|---|---|---|---|---|---|---|---|---|")
    for name, v, f in cases:
        if len(f) > 40_000:
            continue
        E, (receivers, R) = lighting(v, f), chosen[name]
        R_w, _ = reference(f"{name}-wobble", wobble(v, 0.6), f, E, receivers, timed=False)
        for tol in (0.1, 0.2, 0.3):
            res = timed_modes(v, f, E, tolerance=tol)
            otf, inc = errors(res["B"][receivers], R), errors(res["B_incremental"][receivers], R_w)
            out(
                f"| {name} | {tol} | {res['stats']['links_per_face']:.0f} | {res['on-the-fly'] * 1e3:.0f} | "
                f"{res['incremental'] * 1e3:.0f} | {res['pose'] * 1e3:.0f} | {res['render'] * 1e3:.0f} | "
                f"{otf[0]:.1e} / {otf[1]:.1e} | {inc[0]:.1e} / {inc[1]:.1e} |"
            )
    out()

    # 3. Form factor against point sampling in the near field, by object scale (Table 5).
    if not args.quick:
        out("## Near field: form factor against point sampling, by object scale (spot, marble; Table 5)")
        out()
        out("On the fly, the same links; near links by the semi-analytic form factor or by point samples of the")
        out("emitter triangle, each the centroid of one of n^2 equal sub-triangles, n = its longest edge over the")
        out(f"spacing (rounded up): at the mean free path l = 1/sigma_t' ({ELL:.2f} mm for marble; the density of")
        out("Jensen and Buhler's criterion), and at the coarsest of 8l, 4l, ... l/4 whose RMS and max errors are")
        out("within 10% of the form factor's (equal error; '-' where none was, or a solve took over 60 s). Samples:")
        out("the mean per near link. Times: medians of three solves (one where a solve takes over 3 s). Speed-up:")
        out("point sampling's time at equal error over the form factor's.")
        out()
        out("| scale | form factor ms | RMS / max err | samples at l: ms | samples | RMS / max err | "
            "equal error: spacing | ms | samples | speed-up |")  # fmt: skip
        out("|---|---|---|---|---|---|---|---|---|---|")
        v0, f = read_mesh(MODELS / "spot.obj")
        sub = np.sort(rng.choice(len(f), 300, replace=False))
        warm = SubsurfaceSolver(*sphere(1, 5.0), MARBLE, mode="on-the-fly")
        warm.near_field = "samples"
        warm.face_radiosity(np.ones((32, 3)))
        for size in (50.0, 100.0, 200.0, 400.0, 800.0):
            v = scaled(v0, size)
            E = lighting(v, f)
            R, _ = reference(f"spot{size:g}", v, f, E, sub, timed=False)
            ff = near_solve(v, f, E, "form factor", None)
            ff_err = errors(ff[0][sub], R)
            cells = [f"{size / 10:g} cm", f"{ff[1] * 1e3:.0f}", f"{ff_err[0]:.1e} / {ff_err[1]:.1e}"]
            at_ell = near_solve(v, f, E, "samples", ELL)
            e = errors(at_ell[0][sub], R)
            cells += [f"{at_ell[1] * 1e3:.0f}", f"{at_ell[2]:.0f}", f"{e[0]:.1e} / {e[1]:.1e}"]
            equal = None
            for k in (8.0, 4.0, 2.0, 1.0, 0.5, 0.25):
                res = at_ell if k == 1.0 else near_solve(v, f, E, "samples", k * ELL)
                e = errors(res[0][sub], R)
                if e[0] <= 1.1 * ff_err[0] and e[1] <= 1.1 * ff_err[1]:
                    equal = (k, res)
                    break
                if res[1] > 60.0:
                    break
            if equal is None:
                cells += ["-", "-", "-", "-"]
            else:
                k, res = equal
                cells += [f"{k:g} l", f"{res[1] * 1e3:.0f}", f"{res[2]:.0f}", f"{res[1] / ff[1]:.1f}x"]
            out("| " + " | ".join(cells) + " |")
        out()

    if args.write:
        write_docs(lines, rows, sweep)


def write_docs(lines, rows, sweep):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = ROOT / "docs" / "img"
    img.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    F = [r[1] for r in rows]
    for col, label in ((3, "on-the-fly"), (4, "incremental (whole mesh)"), (6, "incremental (pose)"), (5, "render")):
        ax[0].loglog(F, [r[col] for r in rows], "o-", label=label)
    ax[0].set_xlabel("triangles")
    ax[0].set_ylabel("seconds")
    ax[0].legend()
    ax[0].grid(alpha=0.3, which="both")
    ax[0].set_title("Time per solve (marble, 10 cm)")
    ax[1].loglog([s[1] for s in sweep], [s[2] for s in sweep], "o-", label="RMS")
    ax[1].loglog([s[1] for s in sweep], [s[3] for s in sweep], "s--", label="max")
    for tol, sec, rms, _ in sweep:
        ax[1].annotate(f"tol {tol}", (sec, rms), fontsize=7)
    ax[1].set_xlabel("on-the-fly seconds (8,192 triangles)")
    ax[1].set_ylabel("relative error of B")
    ax[1].legend()
    ax[1].grid(alpha=0.3, which="both")
    ax[1].set_title("Time against error")
    fig.tight_layout()
    fig.savefig(img / "solver.png", dpi=110)
    write_section(MARK_BEGIN, MARK_END, [*lines, "![solver](img/solver.png)"])


if __name__ == "__main__":
    main()
