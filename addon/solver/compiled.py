"""Compiled per-link kernels (numba), used in place of the numpy code when
numba can be imported: the oracle's test and the refinement rounds, far and
near coefficients, the gather, the push-down, node geometry, and for the
incremental mode the staleness, the rigid bodies, the turn of kept
gradients, the history's bookkeeping, the merge of link parts and the
budget's priority; and the lights' face frames, point and spot lights and
shadow maps (projection, rasterizer and lookups). One link (or node, or
face) at a time in a loop.

Each kernel computes what its numpy counterpart computes, named in its
docstring; the numpy code stays the reference and the fallback (a Blender
without numba, or ``WAXWORK_NUMPY_ONLY=1``), and the tests run both. Per link
the numpy code makes each step an array pass with temporaries (0.2 to 3 us a
link); compiled, a link's steps stay in registers (docs/design.md, "Compiled
kernels"). Kernels release the GIL, so that Blender's background solves leave
the interface responsive and callers can share a kernel's links between
threads (``parallel_map``).
"""

import collections
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .arena import FRESH
from .cubature import GL_ORDERS, TRIANGLE_BARY, TRIANGLE_W

try:
    if os.environ.get("WAXWORK_NUMPY_ONLY"):
        raise ImportError("WAXWORK_NUMPY_ONLY is set")
    import numba
except Exception:  # absent, or unusable here (numba refuses numpy versions it does not know)
    numba = None

ENABLED = numba is not None
"""Whether the solver uses these kernels (tests switch it off to run the
numpy code)."""

THREADS = os.cpu_count() or 1
"""Threads the kernels' callers share work between, one per core (read once:
``os.cpu_count`` took 8.5 us a call here, and a solve asks about a hundred
times)."""

FAILURE = ""
"""Why the kernels were switched off after numba was found (``disable``)."""


def disable(reason):
    """Use the numpy code from now on (the kernels failed here: ``reason``)."""
    global ENABLED, FAILURE
    ENABLED, FAILURE = False, reason


# Items per kernel call when work is shared between threads.
CHUNK = 1 << 15


_POOL = None
_POOL_LOCK = threading.Lock()


def _pool():
    """One thread per core, made on first use and kept: a pool made per call
    cost 0.2-0.3 ms, more than the work of a light on 60K faces."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(THREADS, thread_name_prefix="waxwork")
        return _POOL


def piece_size(n, chunk=CHUNK):
    """Items per call of ``parallel_map`` over ``n`` by default: at most
    ``chunk``, and as many pieces as a multiple of the threads, all of one
    size (with fixed ``chunk`` pieces, 40K items ran as 32K and 8K, and one
    thread did four fifths of the work; below ``chunk`` nothing was shared)."""
    threads = THREADS
    if threads <= 1 or n <= chunk // 16:
        return max(n, 1)
    pieces = -(-max(-(-n // chunk), threads) // threads) * threads
    return -(-n // pieces)


# Pieces below this many items are not cut smaller (a piece costs a call).
_TAPER_MIN = 1 << 12


def _tapered(bounds, n, chunk, threads):
    """``bounds``, pieces (start, stop) of [0, n) of ``chunk`` items, with
    the last ``threads`` of them in quarters (if at least ``_TAPER_MIN``),
    so that the threads run out of work within about an eighth of a piece
    of each other, not half of one."""
    if len(bounds) < threads or chunk < _TAPER_MIN:
        return bounds
    cut = bounds[-threads][0]
    small = -(-chunk // 4)
    return bounds[:-threads] + [(i, min(i + small, n)) for i in range(cut, n, small)]


def parallel_map(func, n, chunk=None):
    """``func(start, stop)`` over [0, n) in pieces of ``chunk`` items (by
    default ``piece_size(n)``, the last few smaller: ``_tapered``), on all
    cores (numpy's ufuncs and these kernels release the GIL).

    The calling thread takes pieces too, and waits only for pieces that a
    pool thread has begun: a pool thread took 0.6-3 ms to start here, longer
    than many a whole call (half of 63K face frames: 0.35 ms), so pieces
    handed to the pool alone ran one after the other. (So ``func`` may call
    ``parallel_map`` too: no caller waits for a thread that is busy.)"""
    threads = THREADS
    taper = chunk is None
    chunk = piece_size(n) if taper else chunk
    bounds = [(i, min(i + chunk, n)) for i in range(0, n, chunk)]
    if taper:
        bounds = _tapered(bounds, n, chunk, threads)
    if len(bounds) <= 1 or threads <= 1:
        for b in bounds:
            func(*b)
        return
    todo = collections.deque(bounds)
    left = [len(bounds)]
    errors = []
    lock = threading.Lock()
    finished = threading.Event()

    def drain():
        while True:
            try:
                b = todo.popleft()
            except IndexError:
                return
            try:
                func(*b)
            except BaseException as e:  # re-raised by the caller, once every piece has run
                errors.append(e)
            with lock:
                left[0] -= 1
                if left[0] == 0:
                    finished.set()

    pool = _pool()
    for _ in range(min(threads, len(bounds)) - 1):
        pool.submit(drain)
    drain()
    finished.wait()
    if errors:
        raise errors[0]


def _jit(fn, contract=True):
    """numba's ``njit``, cached on disk and releasing the GIL; ``fn`` itself
    without numba (then unused).

    With ``contract``, a product and a sum may be fused into one FMA
    instruction, rounded once instead of twice: one instruction for two (the
    32K wobble's frame 5% faster, its far coefficients 12%, B within 2.6e-5
    of its peak of the unfused kernels'; docs/design.md, "Compiled
    kernels"). Nothing else is reordered: each kernel still computes what
    its numpy counterpart does, in its order."""
    if numba is None:
        return fn
    flags = {"fastmath": {"contract"}} if contract else {}
    return numba.njit(cache=True, nogil=True, error_model="numpy", **flags)(fn)


def _jit_exact(fn):
    """``_jit`` without contraction: each operation rounded as numpy rounds
    it, for the lights' kernels, which cost little and match the numpy code
    to rounding (``test_face_irradiance_matches``)."""
    return _jit(fn, contract=False)


@_jit
def _pole_term(s, z, sigma):
    """``dipole.pole_term``."""
    ss = sigma * s
    return z * (1.0 + ss) * math.exp(-ss) / (s * s * s)


# Single-precision literals for ``link_badness``: a float64 literal turns its
# arithmetic to double precision, whose square roots, divisions and
# exponentials cost more (15% more CPU for the same decisions at 32K).
_F = np.float32
_ZERO, _ONE, _TWO, _THREE, _TINY_SEP, _CAP = _F(0.0), _F(1.0), _F(2.0), _F(3.0), _F(1e-9), _F(1e5)
_TENTH, _FIFTH, _INV720, _TINY, _HALF = _F(0.1), _F(0.2), _F(1.0 / 720.0), _F(1e-30), _F(0.5)
# ``_exp_parts``: Cody and Waite's reduction and Cephes' expf polynomial.
_LOG2E, _LN2_HI, _LN2_LO, _EXP_MAX = _F(1.44269504088896341), _F(0.693359375), _F(-2.12194440e-4), _F(87.0)
_EXP_P = tuple(_F(c) for c in (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2,
                               1.6666665459e-1, 5.0000001201e-1))  # fmt: skip
_FIVE, _TWELVE = _F(5.0), _F(12.0)
# Far coefficients take exp(-x) as zero beyond this (exp(-60) is 1e-26):
# ``_exp_parts`` holds at exp(-87) beyond 87, and the products of such values
# with the kernel's powers of 1/s would be subnormal in single precision.
_FAR_EXP_CUT = _F(60.0)
_BLOCK = 256


@_jit
def _exp_parts(x):
    """``exp(-x)`` for ``x >= 0`` in single precision (within 2 ulp, and
    ``exp(-87)`` beyond 87), as a mantissa and the bits of its power of two
    (int32; viewed as float32, their product is the value). Plain
    arithmetic, unlike ``math.exp``, so that loops over it vectorise."""
    y = -min(x, _EXP_MAX)
    k = np.floor(y * _LOG2E + _HALF)
    t = y - k * _LN2_HI - k * _LN2_LO
    p0, p1, p2, p3, p4, p5 = _EXP_P
    p = (((((p0 * t + p1) * t + p2) * t + p3) * t + p4) * t + p5) * t * t + t + _ONE
    return p, (np.int32(k) + np.int32(127)) << np.int32(23)


# fmt: off
@_jit
def link_badness(table, normal, r, e, z_r, z_v, sigma, transport_scale,
                 absolute, relative, emitter_scale, receiver_scale, bad_e, bad_r, cubature, n_leaves, radius64,
                 child_ptr, action, counts, bound, separation):
# fmt: on
    """``links._link_badness`` for the default oracle, into ``bad_e``,
    ``bad_r`` (k,) and ``cubature`` (k,) bool, in single precision as the
    numpy code (every float argument float32). ``table`` (n, 8) holds each
    node's centroid, radius, area, leaf flag (1 or 0) and normal spread, so
    that an emitter is one cache line (``links._Single.table``);
    ``transport_scale`` (3,) is ``alpha'/(4 pi)``; ``absolute`` (3,) the
    oracle's absolute budget per channel (``absolute * R_d total``).

    Blocks of links: their nodes' geometry is read into contiguous arrays
    first (an emitter's from one row of ``table``: the 3.1M far links of
    the 32K wobble took 34-36 against 50-52 ms from four arrays, on two
    threads), then each channel is one loop of plain arithmetic over the block
    (no branch, no call: divisions by the budget become products with its
    reciprocal and the exponentials are ``_exp_parts``), which the compiler
    turns into 8-wide vector instructions: 26 against 59 ns a test, the same
    decisions (docs/design.md, "Compiled kernels").

    Unless ``action`` is empty, it also decides each candidate's part in its
    refinement round, as ``round_counts`` (into ``action`` (k,) int8 and
    ``counts`` (6,)), from the nodes' radii ``radius64`` in double precision
    as the numpy code's: the block has the nodes' data at hand. Unless
    ``bound`` is None, it and ``separation`` (k,) get what
    ``links.link_badness`` says of them (a kernel of its own, numba's for
    a None argument: the bounds' two operations a channel cost 10-27% of
    the kernel's time)."""
    zv_max = z_v.max()
    rounds = action.shape[0] > 0
    if rounds:
        for j in range(6):
            counts[j] = 0
    leaf_a, rad_a, rad_b = np.empty(_BLOCK, np.bool_), np.empty(_BLOCK), np.empty(_BLOCK)
    inv_relative = _ONE / relative
    emitter_k, receiver_k = emitter_scale / _F(6.0), receiver_scale / _TWO
    block = np.empty((17, _BLOCK), np.float32)
    ww, wN, r_e, reach, r_r, area_e, leaf_e = block[0], block[1], block[2], block[3], block[4], block[5], block[6]
    be, br, cub, over, near_r, near_v, p_r, p_v = block[7], block[8], block[9], block[10], block[11], block[12], \
        block[13], block[14]
    bp, least = block[15], block[16]
    bits_r, bits_v = np.empty(_BLOCK, np.int32), np.empty(_BLOCK, np.int32)
    two_r, two_v = bits_r.view(np.float32), bits_v.view(np.float32)
    k = r.shape[0]
    for lo in range(0, k, _BLOCK):
        m = min(_BLOCK, k - lo)
        for j in range(m):
            a, b = r[lo + j], e[lo + j]
            w0 = table[b, 0] - table[a, 0]
            w1 = table[b, 1] - table[a, 1]
            w2 = table[b, 2] - table[a, 2]
            wN[j] = w0 * normal[a, 0] + w1 * normal[a, 1] + w2 * normal[a, 2]
            ww[j] = w0 * w0 + w1 * w1 + w2 * w2
            x = table[b, 3]
            r_e[j] = x
            leaf = table[a, 5] > _ZERO
            if leaf:
                reach[j], r_r[j] = x, _ZERO
            else:
                reach[j], r_r[j] = table[a, 3] + x, max(table[a, 3], zv_max * table[a, 6])
            leaf_e[j] = table[b, 5]
            area_e[j] = table[b, 4]
            be[j], br[j], cub[j], over[j], bp[j], least[j] = _ZERO, _ZERO, _ZERO, _ZERO, _ZERO, _CAP
            if rounds:
                leaf_a[j], rad_a[j], rad_b[j] = leaf, radius64[a], radius64[b]
        for c in range(3):
            zr, zv, sg = z_r[c], z_v[c], sigma[c]
            inv_absolute = _ONE / absolute[c]
            t_r, t_v = transport_scale[c] * zr, transport_scale[c] * zv
            for j in range(m):
                near_r[j] = math.sqrt(max(ww[j] + _TWO * zr * wN[j] + zr * zr, _ZERO)) - reach[j]
                near_v[j] = math.sqrt(max(ww[j] - _TWO * zv * wN[j] + zv * zv, _ZERO)) - reach[j]
                p_r[j], bits_r[j] = _exp_parts(sg * max(near_r[j], zr))
                p_v[j], bits_v[j] = _exp_parts(sg * max(near_v[j], zv))
            for j in range(m):
                sep = min(near_r[j], near_v[j])
                if bound is not None:
                    least[j] = min(least[j], sep)
                touch = not sep > _TINY_SEP
                over[j] = _ONE if touch else over[j]
                inv_sep = _ONE / (_ONE if touch else sep)
                kappa = _THREE * inv_sep + sg
                x = r_e[j]
                q_e = min(x * kappa, _CAP)
                q_r = min(r_r[j] * kappa, _CAP)
                eta = min(x * inv_sep, _CAP)
                err_point = emitter_k * q_e * q_e * q_e
                eta3 = eta * eta * eta
                sr = min(sg * x, _CAP)
                sr3 = sr * sr * sr
                err_cub = _TENTH * eta3 * eta3 + sr3 * sr3 * _INV720
                is_leaf_e = leaf_e[j] > _ZERO
                err_e = min(err_point, err_cub) if is_leaf_e else err_point
                err_r = receiver_k * q_r * q_r
                # At the closest approach: the pole terms of ``_pole_term``.
                s_r, s_v = max(near_r[j], zr), max(near_v[j], zv)
                i_r, i_v = _ONE / s_r, _ONE / s_v
                transport = area_e[j] * (
                    t_r * (_ONE + sg * s_r) * (p_r[j] * two_r[j]) * (i_r * i_r * i_r)
                    + t_v * (_ONE + sg * s_v) * (p_v[j] * two_v[j]) * (i_v * i_v * i_v)
                )
                inv_budget = min(inv_relative, max(transport, _TINY) * inv_absolute)
                be[j] = max(be[j], err_e * inv_budget)
                br[j] = max(br[j], max(err_r * inv_budget, _FIFTH * q_r))
                if bound is not None:
                    bp[j] = max(bp[j], err_point * inv_budget)
                cub[j] = _ONE if (is_leaf_e and err_point * inv_budget > _ONE) else cub[j]
        for j in range(m):
            if over[j] > _ZERO:
                bad_e[lo + j], bad_r[lo + j], cubature[lo + j] = np.inf, np.inf, False
            else:
                bad_e[lo + j], bad_r[lo + j], cubature[lo + j] = be[j], br[j], cub[j] > _ZERO
        if bound is not None:
            for j in range(m):
                bound[lo + j] = np.inf if over[j] > _ZERO else max(bp[j], br[j])
                separation[lo + j] = least[j]
        if rounds:
            for j in range(m):
                i = lo + j
                act = _action(r[i], e[i], bad_e[i], bad_r[i], cubature[i], leaf_a[j], leaf_e[j] > _ZERO, rad_a[j],
                              rad_b[j], n_leaves)  # fmt: skip
                action[i] = act
                if act < 5:
                    counts[act] += 1
                else:
                    node = e[i] if act == 5 else r[i]
                    counts[5] += child_ptr[node + 1] - child_ptr[node]


# ``_exp64_parts``: as ``_exp_parts``, in double precision (Taylor's series
# to degree 12 on |t| <= ln 2 / 2: within 2e-16), the power of two made by
# adding 2^52 + 1023 (its bits then hold the biased exponent: AVX2 has no
# vector conversion of doubles to 64-bit integers).
_LN2_HI64, _LN2_LO64, _EXP_MAX64 = 6.93147180369123816490e-01, 1.90821492927058770002e-10, 708.0
_TWO52_BIAS = 4503599627370496.0 + 1023.0
_INV_FACTORIAL = np.array([1.0 / math.factorial(n) for n in range(12)])
_SAMPLES = 128


@_jit
def _exp64_parts(x):
    """``exp(-x)`` for ``x >= 0`` (``exp(-708)`` beyond 708), as a mantissa
    and a double whose bits, shifted left by 52, are its power of two."""
    y = -min(x, _EXP_MAX64)
    k = np.floor(y * 1.4426950408889634 + 0.5)
    t = y - k * _LN2_HI64 - k * _LN2_LO64
    p = 1.0 / 479001600.0
    for n in range(11, -1, -1):
        p = p * t + _INV_FACTORIAL[n]
    return p, k + _TWO52_BIAS



@_jit
def _moment_terms(m0, m1, m2, m3, m4, m5, d0, d1, d2, a0, a1, a2):
    """D.M.D, D.M.N, N.M.N and the trace of the symmetric M = (xx, yy, zz,
    xy, xz, yz)."""
    Md0, Md1, Md2 = m0 * d0 + m3 * d1 + m4 * d2, m3 * d0 + m1 * d1 + m5 * d2, m4 * d0 + m5 * d1 + m2 * d2
    Ma0, Ma1, Ma2 = m0 * a0 + m3 * a1 + m4 * a2, m3 * a0 + m1 * a1 + m5 * a2, m4 * a0 + m5 * a1 + m2 * a2
    return d0 * Md0 + d1 * Md1 + d2 * Md2, d0 * Ma0 + d1 * Ma1 + d2 * Ma2, a0 * Ma0 + a1 * Ma1 + a2 * Ma2, m0 + m1 + m2


# fmt: off
@_jit
def far_coefficients(t64, t32, triangles, order, r, e, index, shift, cubature, gradients, offset, z, sigma, scale,
                     clearance, dead, out):
# fmt: on
    """``links.far_coefficients`` (``links._sampled``) into ``out`` (7, 3, k),
    or (1, 3, k) without ``gradients``; unless ``index`` (j,) is empty, for
    the links ``r[index]``, ``e[index]`` into the columns ``index - shift``
    of ``out``, the others left as they are (a pose's stale links, without
    copies of their ends and coefficients: 6 ms of a Suzanne pose's 134
    were those copies). Per link, the emitter's centroid with
    its second moment, or its triangle's 7-point rule (``cubature``), at the
    receiver's six poles, with the receiver's second moment when
    ``gradients``; zero for links ``dead`` (k,) bool, unless it is empty.
    ``t64``, ``t32``: the nodes' geometry (``NodeGeometry.far_table``).

    Blocks of emitter samples (a link's centroid, or its seven points): each
    link's two rows of the table are read into contiguous arrays (the
    offset between the centroids in double precision), then the products a
    sample shares between the poles, and each pole, are plain arithmetic
    over the block (``_exp_parts`` for its exponential), which vectorises:
    51-73 against 135-190 ns a link on one thread when the poles alone were
    (docs/design.md, "Compiled kernels"); the table and the products over
    the block made the 32K sphere's far links to cluster receivers 1.21-1.27
    and to leaves 1.10-1.13 times faster again, on one thread. The
    arithmetic is single precision, as the coefficients' store: twice the
    lanes of double, and far links to leaf receivers 166 against 90 ns on a
    machine 3x slower than the one of the first figures (within 2.5e-6 of
    the numpy code). The 7-point rule's samples keep their products link by
    link (as fast). Each channel's gradients come from three sums over its
    two poles, as in ``links._sampled``."""
    nq = 7 if cubature else 1
    per_block = _SAMPLES // nq
    geo = np.zeros((34, _SAMPLES), np.float32)
    D0, D1, D2, N0, N1, N2, n0, n1, n2, wq = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5], geo[6], geo[7], \
        geo[8], geo[9]
    Me, Mr = geo[10:16], geo[16:22]
    dd, dN, dn, Nn, DMD, DMN, NMN, trM, DrD, DrN, NrN, trMr = geo[22], geo[23], geo[24], geo[25], geo[26], \
        geo[27], geo[28], geo[29], geo[30], geo[31], geo[32], geo[33]
    s_p, mantissa, bits = np.empty(_SAMPLES, np.float32), np.empty(_SAMPLES, np.float32), np.empty(_SAMPLES, np.int32)
    two = bits.view(np.float32)
    val, u = np.empty((6, _SAMPLES), np.float32), np.empty((6, _SAMPLES), np.float32)
    clear2 = ((clearance * z) ** 2).astype(np.float32)
    indexed = index.shape[0] > 0
    k = index.shape[0] if indexed else r.shape[0]
    live = np.ones(per_block, np.bool_)
    # Each link's place in ``r``, ``e`` and its column in ``out``.
    src, col = np.empty(per_block, np.int64), np.empty(per_block, np.int64)
    res = np.empty((7, per_block), out.dtype)
    for lo in range(0, k, per_block):
        n_links = min(per_block, k - lo)
        m = n_links * nq
        if dead.shape[0]:
            for i in range(n_links):
                live[i] = not dead[lo + i]
        if indexed:
            for i in range(n_links):
                src[i] = index[lo + i]
        else:
            for i in range(n_links):
                src[i] = lo + i
        for i in range(n_links):
            col[i] = src[i] - shift
        if cubature:
            for i in range(n_links):
                a, b = r[src[i]], e[src[i]]
                t = order[b]
                a0, a1, a2 = t32[a, 6], t32[a, 7], t32[a, 8]
                Nn_i = a0 * t32[b, 6] + a1 * t32[b, 7] + a2 * t32[b, 8]
                for q in range(nq):
                    j = i * nq + q
                    bu, bv = TRIANGLE_BARY[q, 0], TRIANGLE_BARY[q, 1]
                    bw = 1.0 - bu - bv
                    y0 = bu * triangles[t, 0, 0] + bv * triangles[t, 1, 0] + bw * triangles[t, 2, 0]
                    y1 = bu * triangles[t, 0, 1] + bv * triangles[t, 1, 1] + bw * triangles[t, 2, 1]
                    y2 = bu * triangles[t, 0, 2] + bv * triangles[t, 1, 2] + bw * triangles[t, 2, 2]
                    d0, d1, d2 = _F(y0 - t64[a, 0]), _F(y1 - t64[a, 1]), _F(y2 - t64[a, 2])
                    wq[j] = t32[b, 9] * _F(TRIANGLE_W[q])
                    Nn[j] = Nn_i
                    dd[j] = d0 * d0 + d1 * d1 + d2 * d2
                    dN[j] = d0 * a0 + d1 * a1 + d2 * a2
                    dn[j] = d0 * t32[b, 6] + d1 * t32[b, 7] + d2 * t32[b, 8]
                    if gradients:
                        D0[j], D1[j], D2[j], N0[j], N1[j], N2[j] = d0, d1, d2, a0, a1, a2
                        sm = t32[a, 10], t32[a, 11], t32[a, 12], t32[a, 13], t32[a, 14], t32[a, 15]
                        DrD[j], DrN[j], NrN[j], trMr[j] = _moment_terms(*sm, d0, d1, d2, a0, a1, a2)
        else:
            # Each link's rows into the block, then its arithmetic over it.
            for j in range(n_links):
                a, b = r[src[j]], e[src[j]]
                D0[j], D1[j], D2[j] = t64[b, 0] - t64[a, 0], t64[b, 1] - t64[a, 1], t64[b, 2] - t64[a, 2]
                N0[j], N1[j], N2[j] = t32[a, 6], t32[a, 7], t32[a, 8]
                n0[j], n1[j], n2[j] = t32[b, 6], t32[b, 7], t32[b, 8]
                wq[j] = t32[b, 9]
                for w in range(6):
                    Me[w, j] = t32[b, 10 + w]
                if gradients:
                    for w in range(6):
                        Mr[w, j] = t32[a, 10 + w]
            for j in range(m):
                d0, d1, d2, a0, a1, a2 = D0[j], D1[j], D2[j], N0[j], N1[j], N2[j]
                Nn[j] = a0 * n0[j] + a1 * n1[j] + a2 * n2[j]
                dd[j] = d0 * d0 + d1 * d1 + d2 * d2
                dN[j] = d0 * a0 + d1 * a1 + d2 * a2
                dn[j] = d0 * n0[j] + d1 * n1[j] + d2 * n2[j]
                sm = Me[0, j], Me[1, j], Me[2, j], Me[3, j], Me[4, j], Me[5, j]
                DMD[j], DMN[j], NMN[j], trM[j] = _moment_terms(*sm, d0, d1, d2, a0, a1, a2)
            if gradients:
                for j in range(m):
                    sm = Mr[0, j], Mr[1, j], Mr[2, j], Mr[3, j], Mr[4, j], Mr[5, j]
                    DrD[j], DrN[j], NrN[j], trMr[j] = _moment_terms(*sm, D0[j], D1[j], D2[j], N0[j], N1[j], N2[j])
        for p in range(6):
            c, zp, sg, cl2 = _F(offset[p]), _F(z[p]), _F(sigma[p]), clear2[p]
            for j in range(m):
                h = dn[j] - c * Nn[j]
                s_p[j] = math.sqrt(dd[j] - _TWO * c * dN[j] + c * c + max(cl2 - h * h, _ZERO))
                x = sg * s_p[j]
                p_x, bits[j] = _exp_parts(x)
                mantissa[j] = p_x if x < _FAR_EXP_CUT else _ZERO
            val_p, u_p = val[p], u[p]
            if not gradients:
                # Leaf receivers: no gradients, and no moment terms of their own.
                for j in range(m):
                    inv = _ONE / s_p[j]
                    ss = sg * s_p[j]
                    ex = mantissa[j] * two[j] * zp
                    inv3 = inv * inv * inv
                    f1 = -ex * (_THREE + ss * (_THREE + ss)) * inv3 * inv
                    f2 = ex * (_TWELVE + ss * (_TWELVE + ss * (_FIVE + ss))) * inv3 * inv * inv
                    wMw = (DMD[j] - _TWO * c * DMN[j] + c * c * NMN[j]) * (inv * inv)
                    val_p[j] = wq[j] * (ex * (_ONE + ss) * inv3 + _HALF * (f2 * wMw + f1 * inv * (trM[j] - wMw)))
                continue
            for j in range(m):
                inv = _ONE / s_p[j]
                ss = sg * s_p[j]
                ex = mantissa[j] * two[j] * zp
                inv3 = inv * inv * inv
                f1 = -ex * (_THREE + ss * (_THREE + ss)) * inv3 * inv
                f2 = ex * (_TWELVE + ss * (_TWELVE + ss * (_FIVE + ss))) * inv3 * inv * inv
                inv_s2 = inv * inv
                wMw = (DMD[j] - _TWO * c * DMN[j] + c * c * NMN[j]) * inv_s2
                wMr = (DrD[j] - _TWO * c * DrN[j] + c * c * NrN[j]) * inv_s2
                moments = f2 * (wMw + wMr) + f1 * inv * (trM[j] - wMw + trMr[j] - wMr)
                val_p[j] = wq[j] * (ex * (_ONE + ss) * inv3 + _HALF * moments)
                u_p[j] = wq[j] * f1 * inv
        for ch in range(3):
            sc, c1, c2 = scale[ch], offset[ch], offset[ch + 3]
            v1, v2, u1, u2 = val[ch], val[ch + 3], u[ch], u[ch + 3]
            if nq == 1:
                # Single precision, as the poles: with double factors each
                # product converts there and back (7-24% of a cluster
                # receiver's link on one thread).
                f, g1, g2 = _F(sc), _F(c1), _F(c2)
                # Into ``out`` in order, or into ``res`` for its columns.
                to = res[:, :n_links] if indexed else out[:, ch, lo : lo + n_links]
                row = to[0]
                for i in range(n_links):
                    row[i] = f * (v1[i] + v2[i]) if live[i] else _ZERO
                if gradients:
                    # One sample a link: its sums below are single terms.
                    px, py, pz, qx, qy, qz = to[1], to[2], to[3], to[4], to[5], to[6]
                    for i in range(n_links):
                        t0, t1, t2 = u1[i] + u2[i], g1 * u1[i] + g2 * u2[i], g1 * g1 * u1[i] + g2 * g2 * u2[i]
                        on = live[i]
                        px[i] = f * (N0[i] * t1 - D0[i] * t0) if on else _ZERO
                        py[i] = f * (N1[i] * t1 - D1[i] * t0) if on else _ZERO
                        pz[i] = f * (N2[i] * t1 - D2[i] * t0) if on else _ZERO
                        qx[i] = f * (N0[i] * t2 - D0[i] * t1) if on else _ZERO
                        qy[i] = f * (N1[i] * t2 - D1[i] * t1) if on else _ZERO
                        qz[i] = f * (N2[i] * t2 - D2[i] * t1) if on else _ZERO
                if indexed:
                    for a in range(out.shape[0]):
                        dest, row = out[a, ch], res[a]
                        for i in range(n_links):
                            dest[col[i]] = row[i]
                continue
            for i in range(n_links):
                value, U1, U2, DU0, DU1, DU2, DV0, DV1, DV2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
                for j in range(i * nq, i * nq + nq):
                    value += v1[j] + v2[j]
                    if gradients:
                        w0, w1, w2 = u1[j] + u2[j], c1 * u1[j] + c2 * u2[j], c1 * c1 * u1[j] + c2 * c2 * u2[j]
                        U1 += w1
                        U2 += w2
                        DU0, DU1, DU2 = DU0 + D0[j] * w0, DU1 + D1[j] * w0, DU2 + D2[j] * w0
                        DV0, DV1, DV2 = DV0 + D0[j] * w1, DV1 + D1[j] * w1, DV2 + D2[j] * w1
                c_i = col[i]
                if not live[i]:
                    for a in range(out.shape[0]):
                        out[a, ch, c_i] = 0.0
                    continue
                out[0, ch, c_i] = sc * value
                if gradients:
                    j = i * nq
                    # d/dx = -sum A f' (D - c N)/s ; d/dN = -sum c A f' (D - c N)/s
                    out[1, ch, c_i] = sc * (N0[j] * U1 - DU0)
                    out[2, ch, c_i] = sc * (N1[j] * U1 - DU1)
                    out[3, ch, c_i] = sc * (N2[j] * U1 - DU2)
                    out[4, ch, c_i] = sc * (N0[j] * U2 - DV0)
                    out[5, ch, c_i] = sc * (N1[j] * U2 - DV1)
                    out[6, ch, c_i] = sc * (N2[j] * U2 - DV2)


@_jit
def gather_seen(recv, emit, rows, moments, pole, out, ranges):
    """``gather`` for leaf receivers (``rows`` (1, 3, k)), with the
    irradiance each receiver sees of its emitter
    (``evaluate.seen_irradiance``) from ``moments`` (n, 16), as
    ``evaluate.emitter_table`` makes them (a leaf's moment is zero, and
    counts for nothing), and ``pole`` (2, 3): ``sigma_tr`` and ``z_r^2``
    per channel. Links in a row with one receiver sum in
    registers.

    Blocks of links: each link's emitter row is read once (one cache line;
    the mean alone, as ``E_channels``, takes three), then the correction's
    square roots and quotients are plain arithmetic over the block, which
    vectorises. For the 2.4M links to leaf receivers of the 32K sphere, on
    one thread: 19-20 ms, against 27-39 ms with the same arithmetic link by
    link in scalar code, and 9-11 ms for the plain gather (noisy runs).

    Unless ``ranges`` (m, 2) is empty, only the links of its ranges
    ``[start, stop)``, which must hold whole receivers' runs."""
    k = recv.shape[0]
    buf = np.empty((7, _BLOCK), np.float32)
    W, E0, E1, E2, P0, P1, P2 = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5], buf[6]
    sg0, sg1, sg2 = pole[0, 0], pole[0, 1], pole[0, 2]
    z0, z1, z2 = pole[1, 0], pole[1, 1], pole[1, 2]
    q0, q1, q2 = sg0 * sg0, sg1 * sg1, sg2 * sg2
    s0 = s1 = s2 = 0.0
    whole = ranges.shape[0] == 0
    first = 0 if whole else ranges[0, 0]
    cur = recv[first] if k else 0
    for at in range(1 if whole else ranges.shape[0]):
        start, stop = (0, k) if whole else (ranges[at, 0], ranges[at, 1])
        for lo in range(start, stop, _BLOCK):
            m = min(_BLOCK, stop - lo)
            for j in range(m):
                e, a = emit[lo + j], recv[lo + j]
                w0, w1, w2 = moments[e, 4] - moments[a, 4], moments[e, 5] - moments[a, 5], moments[e, 6] - moments[a, 6]
                W[j] = w0 * w0 + w1 * w1 + w2 * w2
                E0[j], E1[j], E2[j] = moments[e, 0], moments[e, 1], moments[e, 2]
                P0[j] = w0 * moments[e, 7] + w1 * moments[e, 8] + w2 * moments[e, 9]
                P1[j] = w0 * moments[e, 10] + w1 * moments[e, 11] + w2 * moments[e, 12]
                P2[j] = w0 * moments[e, 13] + w1 * moments[e, 14] + w2 * moments[e, 15]
            for j in range(m):
                s0_2, s1_2, s2_2 = W[j] + z0, W[j] + z1, W[j] + z2
                E0[j] = max(E0[j] - (q0 / (_ONE + sg0 * math.sqrt(s0_2)) + _THREE / s0_2) * P0[j], _ZERO)
                E1[j] = max(E1[j] - (q1 / (_ONE + sg1 * math.sqrt(s1_2)) + _THREE / s1_2) * P1[j], _ZERO)
                E2[j] = max(E2[j] - (q2 / (_ONE + sg2 * math.sqrt(s2_2)) + _THREE / s2_2) * P2[j], _ZERO)
            for j in range(m):
                i, a = lo + j, recv[lo + j]
                if a != cur:
                    out[cur, 0, 0], out[cur, 0, 1], out[cur, 0, 2] = out[cur, 0, 0] + s0, out[cur, 0, 1] + s1, \
                        out[cur, 0, 2] + s2
                    s0 = s1 = s2 = 0.0
                    cur = a
                s0, s1, s2 = s0 + rows[0, 0, i] * E0[j], s1 + rows[0, 1, i] * E1[j], s2 + rows[0, 2, i] * E2[j]
    if k:
        out[cur, 0, 0], out[cur, 0, 1], out[cur, 0, 2] = out[cur, 0, 0] + s0, out[cur, 0, 1] + s1, out[cur, 0, 2] + s2


@_jit
def gather(recv, emit, rows, E_channels, moments, out, starts, ends):
    """``evaluate.gather`` for one coefficient (leaf receivers) or seven
    (cluster receivers): adds to ``out`` (n, c, 3) the sum over links of
    ``rows[:, :, link] * E_channels[:, emit]``; runs of one receiver (from
    ``starts``, or of length one if ``starts`` is empty) sum in registers.
    Unless ``ends`` is empty, the runs are ``[starts[i], ends[i])`` (some of
    them only).
    Unless ``moments`` (as ``gather_seen``'s) is empty, the irradiance is
    the one each cluster receiver sees of its emitter, through the link's
    position gradient (minus the one in the emitter's position).

    One pass over the run into named sums, 3 or 21: runs average 22 links
    at 32K, too short for a pass per sum, and sums in an array stay in
    memory (seven coefficients: 3.1x slower on runs, 1.7x on single links;
    one: a pass per channel 1.4x slower on runs; the same sums in the same
    order)."""
    k, c = recv.shape[0], rows.shape[0]
    g = starts.shape[0]
    runs = g if g else k
    use = moments.shape[0] > 0
    for run in range(runs):
        lo = starts[run] if g else run
        hi = ends[run] if ends.shape[0] else ((starts[run + 1] if run + 1 < g else k) if g else run + 1)
        a = recv[lo]
        if c == 1:
            s0 = s1 = s2 = 0.0
            for i in range(lo, hi):
                e = emit[i]
                s0, s1, s2 = s0 + rows[0, 0, i] * E_channels[0, e], s1 + rows[0, 1, i] * E_channels[1, e], \
                    s2 + rows[0, 2, i] * E_channels[2, e]
            out[a, 0, 0], out[a, 0, 1], out[a, 0, 2] = out[a, 0, 0] + s0, out[a, 0, 1] + s1, out[a, 0, 2] + s2
            continue
        s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = s30 = s31 = s32 = 0.0
        s40 = s41 = s42 = s50 = s51 = s52 = s60 = s61 = s62 = 0.0
        for i in range(lo, hi):
            e = emit[i]
            if use:
                # The emitter's row holds its mean too (one cache line, not four).
                e0, e1, e2 = moments[e, 0], moments[e, 1], moments[e, 2]
            else:
                e0, e1, e2 = E_channels[0, e], E_channels[1, e], E_channels[2, e]
            v0, v1, v2 = rows[0, 0, i] * e0, rows[0, 1, i] * e1, rows[0, 2, i] * e2
            if use:
                # Clamped at zero where the moment moves it (a leaf's is zero).
                v0 = max(v0 - (rows[1, 0, i] * moments[e, 7] + rows[2, 0, i] * moments[e, 8]
                               + rows[3, 0, i] * moments[e, 9]), min(v0, _ZERO))  # fmt: skip
                v1 = max(v1 - (rows[1, 1, i] * moments[e, 10] + rows[2, 1, i] * moments[e, 11]
                               + rows[3, 1, i] * moments[e, 12]), min(v1, _ZERO))  # fmt: skip
                v2 = max(v2 - (rows[1, 2, i] * moments[e, 13] + rows[2, 2, i] * moments[e, 14]
                               + rows[3, 2, i] * moments[e, 15]), min(v2, _ZERO))  # fmt: skip
            s00, s01, s02 = s00 + v0, s01 + v1, s02 + v2
            s10, s11, s12 = s10 + rows[1, 0, i] * e0, s11 + rows[1, 1, i] * e1, s12 + rows[1, 2, i] * e2
            s20, s21, s22 = s20 + rows[2, 0, i] * e0, s21 + rows[2, 1, i] * e1, s22 + rows[2, 2, i] * e2
            s30, s31, s32 = s30 + rows[3, 0, i] * e0, s31 + rows[3, 1, i] * e1, s32 + rows[3, 2, i] * e2
            s40, s41, s42 = s40 + rows[4, 0, i] * e0, s41 + rows[4, 1, i] * e1, s42 + rows[4, 2, i] * e2
            s50, s51, s52 = s50 + rows[5, 0, i] * e0, s51 + rows[5, 1, i] * e1, s52 + rows[5, 2, i] * e2
            s60, s61, s62 = s60 + rows[6, 0, i] * e0, s61 + rows[6, 1, i] * e1, s62 + rows[6, 2, i] * e2
        o = out[a]
        o[0, 0], o[0, 1], o[0, 2] = o[0, 0] + s00, o[0, 1] + s01, o[0, 2] + s02
        o[1, 0], o[1, 1], o[1, 2] = o[1, 0] + s10, o[1, 1] + s11, o[1, 2] + s12
        o[2, 0], o[2, 1], o[2, 2] = o[2, 0] + s20, o[2, 1] + s21, o[2, 2] + s22
        o[3, 0], o[3, 1], o[3, 2] = o[3, 0] + s30, o[3, 1] + s31, o[3, 2] + s32
        o[4, 0], o[4, 1], o[4, 2] = o[4, 0] + s40, o[4, 1] + s41, o[4, 2] + s42
        o[5, 0], o[5, 1], o[5, 2] = o[5, 0] + s50, o[5, 1] + s51, o[5, 2] + s52
        o[6, 0], o[6, 1], o[6, 2] = o[6, 0] + s60, o[6, 1] + s61, o[6, 2] + s62


@_jit
def changed_sources(E_channels, moments, components, kept_E, kept_moments, kept_components, rtol, out, first, last):
    """``SubsurfaceSolver._regather``: for nodes [first, last), whether the
    sources the gather reads of them changed from those the kept sums were
    gathered with (``kept_E`` (3, n), ``kept_moments`` (n, 16),
    ``kept_components`` (7, n)), which then become theirs: the geometry
    (``components``, the moments' centroid) at all, the irradiance and
    moments by more than ``rtol`` of the largest of them (so that a kept
    sum is never further off than that)."""
    for i in range(first, last):
        scale = 0.0
        for c in range(3):
            scale = max(scale, abs(E_channels[c, i]), abs(moments[i, c]))
        for c in range(7, 16):
            scale = max(scale, abs(moments[i, c]))
        tol = rtol * scale
        change = False
        for c in range(7):
            change |= components[c, i] != kept_components[c, i]
        for c in range(3):
            change |= abs(E_channels[c, i] - kept_E[c, i]) > tol
        for c in range(16):
            d = abs(moments[i, c] - kept_moments[i, c])
            change |= d > tol if (c < 4 or c >= 7) else d != 0.0
        out[i] = change
        if change:
            for c in range(7):
                kept_components[c, i] = components[c, i]
            for c in range(3):
                kept_E[c, i] = E_channels[c, i]
            for c in range(16):
                kept_moments[i, c] = moments[i, c]


@_jit
def dirty_runs(recv, emit, changed, starts, lo, hi, dirty, first, last):
    """``SubsurfaceSolver._dirty_runs`` for the receivers' runs
    ``starts[first:last]`` of the links ``[lo, hi)`` (``starts`` from
    ``lo``): a receiver not yet ``dirty`` becomes so at its run's first link
    whose emitter ``changed``. (Threads may store the same True at once.)"""
    for j in range(first, last):
        start = lo + starts[j]
        stop = lo + starts[j + 1] if j + 1 < starts.shape[0] else hi
        a = recv[start]
        if dirty[a]:
            continue
        for i in range(start, stop):
            if changed[emit[i]]:
                dirty[a] = True
                break


@_jit
def mark(recv, idx, dirty, first, last):
    """``dirty[recv[idx[first:last]]] = True``."""
    for j in range(first, last):
        dirty[recv[idx[j]]] = True


@_jit
def pull_up(order, area, leaf_lo, leaf_hi, E, out):
    """``evaluate.pull_up`` into ``out`` (n, 3): the same prefix sums in the
    same order, without numpy's temporaries (4 ms of a 27 ms render at
    32K)."""
    L = order.shape[0]
    cum = np.empty((L + 1, 3))
    cum[0, :] = 0.0
    for i in range(L):
        a, f = area[i], order[i]
        for ch in range(3):
            cum[i + 1, ch] = cum[i, ch] + E[f, ch] * a
    for node in range(out.shape[0]):
        lo, hi, a = leaf_lo[node], leaf_hi[node], area[node]
        for ch in range(3):
            out[node, ch] = (cum[hi, ch] - cum[lo, ch]) / a if a > 0.0 else 0.0


@_jit
def emitter_sums(order, area, x, E, cum):
    """``emitter_table``'s prefix sums ``cum`` (L + 1, 3, 4) over the leaves,
    as ``evaluate.irradiance_moments`` makes them, in the same order."""
    cum[0] = 0.0
    for i in range(order.shape[0]):
        a, f = area[i], order[i]
        for ch in range(3):
            ea = E[f, ch] * a
            cum[i + 1, ch, 0] = cum[i, ch, 0] + ea
            for j in range(3):
                cum[i + 1, ch, j + 1] = cum[i, ch, j + 1] + ea * x[i, j]


@_jit
def emitter_table(cum, area, x, centroid, leaf_lo, leaf_hi, n_leaves, E_node, inv_peak, out, first, last):
    """``evaluate.emitter_table`` of nodes [first, last) into ``out`` (n, 16)
    float32, from the prefix sums of ``emitter_sums``."""
    for node in range(first, last):
        lo, hi, a = leaf_lo[node], leaf_hi[node], area[node]
        out[node, 3] = 0.0
        for j in range(3):
            out[node, j] = E_node[node, j] * inv_peak
            out[node, 4 + j] = centroid[node, j]
        for ch in range(3):
            total = cum[hi, ch, 0] - cum[lo, ch, 0]
            for j in range(3):
                mu = (cum[hi, ch, j + 1] - cum[lo, ch, j + 1]) - total * x[node, j]
                out[node, 7 + 3 * ch + j] = mu / a * inv_peak if a > 0.0 and node >= n_leaves else 0.0


@_jit
def push_down(parent, centroid, normal, acc, leaf_normal, out):
    """``evaluate.push_down`` into ``out`` (L, 3): each internal node's sums
    (value and gradients, about the origin) added down the tree from the root
    (internal nodes are numbered children first), then evaluated at each
    leaf's centroid and normal."""
    L, n = out.shape[0], acc.shape[0]
    parts = np.zeros((n - L, 7, 3))
    for node in range(n - 1, L - 1, -1):
        i = node - L
        for ch in range(3):
            const = acc[node, 0, ch]
            for j in range(3):
                const -= acc[node, 1 + j, ch] * centroid[node, j] + acc[node, 4 + j, ch] * normal[node, j]
            parts[i, 0, ch] = const
            for j in range(1, 7):
                parts[i, j, ch] = acc[node, j, ch]
        up = parent[node]
        if up >= 0:
            for j in range(7):
                for ch in range(3):
                    parts[i, j, ch] += parts[up - L, j, ch]
    for leaf in range(L):
        i = parent[leaf] - L
        for ch in range(3):
            v = parts[i, 0, ch]
            for j in range(3):
                v += parts[i, 1 + j, ch] * centroid[leaf, j] + parts[i, 4 + j, ch] * leaf_normal[leaf, j]
            out[leaf, ch] = v
    return out


# The Gauss-Legendre rules, flat: rule j is [_GL_START[j], _GL_START[j + 1]).
_GL_ORDERS = np.array(GL_ORDERS)
_GL_START = np.concatenate([[0], np.cumsum(_GL_ORDERS)])
_GL_X = np.concatenate([np.polynomial.legendre.leggauss(p)[0] for p in GL_ORDERS])
_GL_W = np.concatenate([np.polynomial.legendre.leggauss(p)[1] for p in GL_ORDERS])


@_jit
def _g_integrand(v, S, h, sigma, q0):
    """``form_factor._g_integrand``."""
    sh = 2.0 * S * math.sinh(0.5 * v) ** 2
    delta = sh + q0
    return (1.0 - h * math.expm1(-sigma * delta) / delta) / (2.0 * h + delta)


@_jit
def _outside_integrand(u, a, h2, sigma, s_near):
    """``form_factor._outside_integrand``."""
    ch = math.cosh(u)
    s = math.sqrt((a * ch) ** 2 + h2)
    return math.exp(-sigma * (s - s_near)) / (s * ch)


@_jit
def _integrate(lo, hi, strip, log_tol, g_form, p0, p1, p2, p3, margin):
    """``form_factor._integrate`` on one range: the cheapest Gauss-Legendre
    order that meets ``tol`` (``log_tol = log(1 / tol)``) for an integrand
    analytic in ``|Im| < strip``, else segments of the highest
    (``log(b + sqrt(b^2 + 1))`` is ``asinh(b)``)."""
    length = hi - lo
    if not length > 0.0:
        return 0.0
    b = 2.0 * margin * strip / length
    need = log_tol / (2.0 * math.asinh(b))
    j = 0
    while j < _GL_ORDERS.shape[0] and _GL_ORDERS[j] < need:
        j += 1
    n_seg = 1
    if j == _GL_ORDERS.shape[0]:
        j -= 1
        b_max = math.sinh(log_tol / (2.0 * _GL_ORDERS[j]))
        n_seg = math.ceil(length * b_max / (2.0 * margin * strip))
    seg = length / n_seg
    total = 0.0
    for k in range(n_seg):
        mid = lo + (k + 0.5) * seg
        acc = 0.0
        for q in range(_GL_START[j], _GL_START[j + 1]):
            x = _GL_X[q] * (0.5 * seg) + mid
            if g_form:
                acc += _GL_W[q] * _g_integrand(x, p0, p1, p2, p3)
            else:
                acc += _GL_W[q] * _outside_integrand(x, p0, p1, p2, p3)
        total += acc * (0.5 * seg)
    return total


@_jit
def _narrow_strip(c, lo, hi):
    """``form_factor._narrow_strip``."""
    x0 = 0.0 if (lo <= 0.0 and hi >= 0.0) else min(abs(lo), abs(hi))
    return math.acos(min(max(c / math.cosh(x0), 0.0), 1.0))


@_jit
def _edge(lo, hi, beta, log_tol, expo, c, cut, g_form, p0, p1, p2, p3, margin):
    """``form_factor._edge_ranges`` and ``_integrate`` for one edge: one
    range, or with ``expo`` the zones where the exponential narrows the
    strip, up to the cutoff. Returns the integral and the cut-off ranges
    (beyond -cut and beyond cut; empty when hi <= lo)."""
    if not expo:
        return _integrate(lo, hi, beta, log_tol, g_form, p0, p1, p2, p3, margin), 0.0, 0.0, 0.0, 0.0
    x_n = min(math.acosh(max(2.0 * c, 1.0)), cut)
    total = 0.0
    for a, b in ((-cut, -x_n), (-x_n, x_n), (x_n, cut)):
        zlo, zhi = max(lo, a), min(hi, b)
        if zhi > zlo:
            strip = min(beta, _narrow_strip(c, zlo, zhi))
            total += _integrate(zlo, zhi, strip, log_tol, g_form, p0, p1, p2, p3, margin)
    return total, lo, min(hi, -cut), max(lo, cut), hi


_PAIRS = 64
_SQRT2, _TAN_PI8, _TINY64, _HUGE64 = math.sqrt(2.0), math.sqrt(2.0) - 1.0, 2.3e-308, 1.7e308
_INV_ODD = np.array([1.0 / (2 * i + 1) for i in range(9)])
_ATAN_SERIES = np.array([(-1.0) ** i / (2 * i + 1) for i in range(11)])


@_jit
def _exp_into(x, out, bits, n):
    """``out[:n] = exp(-x[:n])`` for ``x >= 0`` (``_exp64_parts``); ``bits``
    (2, lanes) int64 scratch."""
    two = bits[0].view(np.float64)
    for j in range(n):
        out[j], two[j] = _exp64_parts(x[j])
    b = bits[0]
    for j in range(n):
        b[j] = b[j] << 52
    for j in range(n):
        out[j] *= two[j]


@_jit
def _log_into(x, out, bits, n):
    """``out[:n] = log(x[:n])`` (within 5e-16; NaN unless ``x`` is positive,
    normal and finite) in plain arithmetic: the exponent and the mantissa
    m in [1/sqrt 2, sqrt 2) from the bits, then ``2 atanh((m - 1)/(m + 1))``
    to its tenth term. ``bits`` (2, lanes) int64 scratch."""
    xi = x.view(np.int64)
    e_i, m_i = bits[0], bits[1]
    e_f, m_f = e_i.view(np.float64), m_i.view(np.float64)
    for j in range(n):
        b = xi[j]
        e_i[j] = ((b >> 52) & 0x7FF) | 0x4330000000000000
        m_i[j] = (b & 0x000FFFFFFFFFFFFF) | 0x3FF0000000000000
    for j in range(n):
        e = e_f[j] - _TWO52_BIAS
        m = m_f[j]
        big = m > _SQRT2
        m = 0.5 * m if big else m
        e = e + 1.0 if big else e
        s = (m - 1.0) / (m + 1.0)
        s2 = s * s
        p = 1.0 / 19.0
        for i in range(8, -1, -1):
            p = p * s2 + _INV_ODD[i]
        value = e * _LN2_HI64 + (e * _LN2_LO64 + 2.0 * s * p)
        out[j] = value if (x[j] > _TINY64 and x[j] < _HUGE64) else np.nan



@_jit
def _atan2_into(y, x, out, n):
    """``out[:n] = atan2(y[:n], x[:n])`` for ``y > 0`` (within 5e-16) in
    plain arithmetic: the ratio of the smaller to the larger reduced below
    tan(pi/8), halved once more by ``atan t = 2 atan(t / (1 + sqrt(1 + t^2)))``,
    then the series to its twelfth term."""
    for j in range(n):
        ax = abs(x[j])
        steep = ax <= y[j]
        t = ax / y[j] if steep else y[j] / ax
        high = t > _TAN_PI8
        t = (t - 1.0) / (t + 1.0) if high else t
        t = t / (1.0 + math.sqrt(1.0 + t * t))
        t2 = t * t
        p = -1.0 / 23.0
        for i in range(10, -1, -1):
            p = p * t2 + _ATAN_SERIES[i]
        base = 2.0 * t * p + (0.25 * math.pi if high else 0.0)
        if steep:
            out[j] = 0.5 * math.pi - base if x[j] >= 0.0 else 0.5 * math.pi + base
        else:
            out[j] = base if x[j] > 0.0 else math.pi - base


@_jit
def _seven_points(n, s2, sigma, weight, x, ex, out, bits):
    """``out[:n] = weight * dipole.pole_term(s, 1, sigma)`` with ``s = sqrt(s2)``
    (each (n,); ``s2`` becomes ``s``), vectorised: the points of the near
    poles that take the 7-point rule, side by side (``x``, ``ex`` (n,) and
    ``bits`` (2, n) int64 scratch)."""
    s = s2
    for j in range(n):
        s[j] = math.sqrt(s2[j])
    for j in range(n):
        x[j] = sigma[j] * s[j]
    _exp_into(x, ex, bits, n)
    for j in range(n):
        inv = 1.0 / s[j]
        out[j] = weight[j] * (1.0 + x[j]) * ex[j] * (inv * inv * inv)


@_jit
def _series_block(n, use, R, t1, Lk, h, sigma, s_far, area, tol, max_terms, work, D, x_in, bits, value):
    """``form_factor._series_form`` for the poles of ``n`` lanes where
    ``use`` (lanes,) is 1 (without their ``z``), into ``value`` (n,); NaN
    where more than ``max_terms`` terms would be needed; other lanes' values
    are of no use (they count for none of the block's terms). Per pole
    (lane j): ``R``, ``t1``, ``Lk`` (3, lanes)
    per edge, ``h``, ``sigma``, ``s_far``, ``area`` (lanes,). ``work``
    (28, lanes), ``D`` (max_terms + 2, lanes), ``x_in`` (lanes,) and
    ``bits`` (2, lanes) int64 are scratch.

    Lanes run side by side, each step one loop over them that writes one
    or two arrays (more, and the compiler's checks that they do not overlap
    the arrays read exceed its limit: the loop stays scalar), and all take
    the block's largest number of terms (those beyond a lane's own count are
    left out of its sum, as the numpy code does); the arctangent,
    logarithms and exponential are plain arithmetic too (``_atan2_into``,
    ``_log_into``, ``_exp_into``)."""
    # Rows: 0-2 the pole's distance to each edge's first vertex, 3-5 the
    # logarithms of the edges' ratios, then per-lane values.
    S = work
    oy, ox, omega, ex, bound, term, N = work[6], work[7], work[8], work[9], work[10], work[11], work[12]
    q, pa, pb, a2, Sa2, Sb2, tb = work[13], work[14], work[15], work[16], work[17], work[18], work[19]
    total, p_odd, p_even, coef, h2 = work[20], work[21], work[22], work[23], work[24]
    q_other, pa_other, pb_other = work[25], work[26], work[27]
    for j in range(n):
        h2[j] = h[j] * h[j]
    for j in range(n):
        oy[j] = 2.0 * area[j] * h[j]
    for k in range(3):
        Sk, Rk, Tk = S[k], R[k], t1[k]
        for j in range(n):
            Sk[j] = math.sqrt(Rk[j] * Rk[j] + Tk[j] * Tk[j] + h2[j])
    S0, S1, S2, L0, L1, L2 = S[0], S[1], S[2], Lk[0], Lk[1], Lk[2]
    for j in range(n):
        s0, s1, s2 = S0[j], S1[j], S2[j]
        d01 = 0.5 * (s0 * s0 + s1 * s1 - L0[j] * L0[j])
        d12 = 0.5 * (s1 * s1 + s2 * s2 - L1[j] * L1[j])
        d20 = 0.5 * (s2 * s2 + s0 * s0 - L2[j] * L2[j])
        ox[j] = s0 * s1 * s2 + d01 * s2 + d12 * s0 + d20 * s1
    _atan2_into(oy, ox, omega, n)
    for j in range(n):
        omega[j] *= 2.0
    for j in range(n):
        x_in[j] = sigma[j] * s_far[j]
    _exp_into(x_in, ex, bits, n)
    for k in range(3):
        Sa, Sb, Rk, Tk, Lkk = S[k], S[(k + 1) % 3], R[k], t1[k], Lk[k]
        for j in range(n):
            # asinh(tb / a) - asinh(ta / a) as the log of a ratio, free of cancellation for t < 0.
            r2 = Rk[j] * Rk[j] + h2[j]
            ta, tbj, sa, sb = Tk[j], Tk[j] + Lkk[j], Sa[j], Sb[j]
            wa = ta + sa if ta >= 0.0 else r2 / (sa - ta)
            wb = tbj + sb if tbj >= 0.0 else r2 / (sb - tbj)
            x_in[j] = wb / wa
        _log_into(x_in, S[3 + k], bits, n)
    for j in range(n):
        sf = s_far[j]
        u = sigma[j] * sf
        bound[j] = tol * (1.0 + u) * ex[j] * sf * sf * sf * max(omega[j], 1e-300) / (area[j] * h[j])
    for j in range(n):
        u = sigma[j] * s_far[j]
        term[j] = 0.5 * u * u
    for j in range(n):
        N[j] = max_terms + 1.0 if use[j] > 0.0 else 2.0
    for m in range(3, max_terms + 2):
        step = (m - 1) / (m * (m - 2))
        left = 0
        for j in range(n):
            u = sigma[j] * s_far[j]
            t = term[j] * u * step
            term[j] = t
            met = N[j] > max_terms and m >= 2.0 * u and 2.0 * t <= bound[j]
            N[j] = m - 1.0 if met else N[j]
        for j in range(n):
            left += 1 if N[j] > max_terms else 0
        if left == 0:
            break
    top = 2
    for j in range(n):
        if N[j] <= max_terms:
            top = max(top, int(N[j]))
    M = top - 3
    for i in range(M + 2):
        Di = D[i]
        for j in range(n):
            Di[j] = 0.0
    D0, D1 = D[0], D[1]
    for k in range(3):
        Sa, Sb, Rk, Tk, Lkk, lg = S[k], S[(k + 1) % 3], R[k], t1[k], Lk[k], S[3 + k]
        for j in range(n):
            D0[j] += Rk[j] * lg[j]
        for j in range(n):
            D1[j] += Rk[j] * Lkk[j]
        if M < 1:
            continue
        for j in range(n):
            a2[j] = Rk[j] * Rk[j] + h2[j]
        for j in range(n):
            Sa2[j] = Sa[j] * Sa[j]
        for j in range(n):
            Sb2[j] = Sb[j] * Sb[j]
        for j in range(n):
            tb[j] = Tk[j] + Lkk[j]
        # The odd chain (from the logarithm and 1/S) and the even one (from L and 1).
        for j in range(n):
            q[j], q_other[j] = lg[j], Lkk[j]
        for j in range(n):
            pa[j], pa_other[j] = 1.0 / Sa[j], 1.0
        for j in range(n):
            pb[j], pb_other[j] = 1.0 / Sb[j], 1.0
        for m in range(1, M + 1):
            qm, pam, pbm = (q, pa, pb) if m % 2 == 1 else (q_other, pa_other, pb_other)
            inv = 1.0 / (m + 1)
            for j in range(n):
                pam[j] *= Sa2[j]
            for j in range(n):
                pbm[j] *= Sb2[j]
            for j in range(n):
                qm[j] = (tb[j] * pbm[j] - Tk[j] * pam[j] + m * a2[j] * qm[j]) * inv
            Dm = D[m + 1]
            for j in range(n):
                Dm[j] += Rk[j] * qm[j]
    for j in range(n):
        total[j] = omega[j] / h[j]
    for j in range(n):
        p_odd[j] = -omega[j] / h[j]
    for j in range(n):
        p_even[j] = 0.0
    for j in range(n):
        coef[j] = 1.0
    for m in range(1, M + 4):
        inv = 1.0 / m
        for j in range(n):
            coef[j] *= sigma[j] * inv
        if m < 2:
            continue
        i = m - 3
        weight = (1.0 if m % 2 == 0 else -1.0) * (1 - m) / (i + 2)
        P = p_even if i % 2 == 0 else p_odd
        Di = D[i + 1]
        for j in range(n):
            P[j] = Di[j] + h2[j] * P[j]
        for j in range(n):
            total[j] += weight * coef[j] * P[j] if m <= N[j] else 0.0
    for j in range(n):
        value[j] = total[j] if N[j] <= max_terms else np.nan


# Single-precision counterparts of the series form's arithmetic (ln 2 split
# as ``_exp_parts``'): the series cut to float32's 6e-8.
_SQRT2_32, _TAN_PI8_32, _FLT_MIN, _FLT_MAX = _F(_SQRT2), _F(_TAN_PI8), _F(1.17549435e-38), _F(3.4028235e38)
_INV_ODD32, _ATAN_SERIES32 = _INV_ODD[:6].astype(np.float32), _ATAN_SERIES[:6].astype(np.float32)
_PI32, _HALF_PI32, _QUARTER_PI32 = _F(math.pi), _F(0.5 * math.pi), _F(0.25 * math.pi)
# A series pole runs in single precision (``_series_block32``) where its
# rounding's amplification ``kappa = e^{2u} perimeter s_far / area`` (the
# alternating terms cancel as e^{2u}, the edges' terms as the triangle's
# size over its area) is at most this times the tolerance: on 214K poles of
# the near-field configurations float32 erred by at most 2.8 * 6e-8 kappa
# where kappa < 1000 (and by up to 120 times that beyond), so a margin of 4
# keeps the rounding a tenth of the tolerance. The kernel bounds e^{2u} by
# (1 - u/4)^-8 (at most 7% more at u = 0.5, and no exponential to take).
_SERIES32_KAPPA = 0.1 / (4.0 * 6e-8)


@_jit
def _log32_into(x, out, bits, n):
    """``_log_into`` in single precision (float32 ``x``, ``out``; ``bits``
    (2, lanes) int32 scratch): NaN unless ``x`` is positive, normal and
    finite."""
    xi = x.view(np.int32)
    e_i, m_i = bits[0], bits[1]
    m_f = m_i.view(np.float32)
    for j in range(n):
        b = xi[j]
        e_i[j] = ((b >> np.int32(23)) & np.int32(0xFF)) - np.int32(127)
        m_i[j] = (b & np.int32(0x007FFFFF)) | np.int32(0x3F800000)
    for j in range(n):
        e = _F(e_i[j])
        m = m_f[j]
        big = m > _SQRT2_32
        m = _HALF * m if big else m
        e = e + _ONE if big else e
        s = (m - _ONE) / (m + _ONE)
        s2 = s * s
        p = _F(1.0 / 13.0)
        for i in range(5, -1, -1):
            p = p * s2 + _INV_ODD32[i]
        value = e * _LN2_HI + (e * _LN2_LO + _TWO * s * p)
        out[j] = value if (x[j] >= _FLT_MIN and x[j] <= _FLT_MAX) else np.float32(np.nan)


@_jit
def _atan2_32_into(y, x, out, n):
    """``_atan2_into`` in single precision (float32, ``y > 0``)."""
    for j in range(n):
        ax = abs(x[j])
        steep = ax <= y[j]
        t = ax / y[j] if steep else y[j] / ax
        high = t > _TAN_PI8_32
        t = (t - _ONE) / (t + _ONE) if high else t
        t = t / (_ONE + math.sqrt(_ONE + t * t))
        t2 = t * t
        p = _F(-1.0 / 13.0)
        for i in range(5, -1, -1):
            p = p * t2 + _ATAN_SERIES32[i]
        base = _TWO * t * p + (_QUARTER_PI32 if high else _ZERO)
        if steep:
            out[j] = _HALF_PI32 - base if x[j] >= _ZERO else _HALF_PI32 + base
        else:
            out[j] = base if x[j] > _ZERO else _PI32 - base


@_jit
def _series_block32(n, R, t1, Lk, h, u, area, tol, max_terms, work, D, bits, value):
    """``_series_block`` in single precision for ``n`` lanes that all take
    the series, each in units of its own ``s_far`` (so ``R``, ``t1``, ``Lk``
    (3, lanes), ``h`` and ``area`` (lanes,) are divided by it and by its
    square, and the kernel's ``sigma`` is ``u = sigma s_far``): every length
    is at most 1 and no power of one overflows, whatever the units. Into
    ``value`` (lanes,) the integral times ``s_far``, NaN where more than
    ``max_terms`` terms would be needed. ``work`` (29, lanes) and ``D``
    (max_terms + 2, lanes) float32 and ``bits`` (2, lanes) int32 are
    scratch. Twice the lanes of double precision per vector instruction,
    and half the memory the passes cross. It repeats ``_series_block``
    step for step on purpose: numba types literals and Python numbers as
    double, so one body for both would do the float32 lanes' arithmetic in
    double (as ``link_badness`` found: 15% more time)."""
    S = work
    oy, ox, omega, ex, bound, term, N = work[6], work[7], work[8], work[9], work[10], work[11], work[12]
    q, pa, pb, a2, Sa2, Sb2, tb = work[13], work[14], work[15], work[16], work[17], work[18], work[19]
    total, p_odd, p_even, coef, h2 = work[20], work[21], work[22], work[23], work[24]
    q_other, pa_other, pb_other, x_in = work[25], work[26], work[27], work[28]
    two = bits[0].view(np.float32)
    for j in range(n):
        h2[j] = h[j] * h[j]
    for j in range(n):
        oy[j] = _TWO * area[j] * h[j]
    for k in range(3):
        Sk, Rk, Tk = S[k], R[k], t1[k]
        for j in range(n):
            Sk[j] = math.sqrt(Rk[j] * Rk[j] + Tk[j] * Tk[j] + h2[j])
    S0, S1, S2, L0, L1, L2 = S[0], S[1], S[2], Lk[0], Lk[1], Lk[2]
    for j in range(n):
        s0, s1, s2 = S0[j], S1[j], S2[j]
        d01 = _HALF * (s0 * s0 + s1 * s1 - L0[j] * L0[j])
        d12 = _HALF * (s1 * s1 + s2 * s2 - L1[j] * L1[j])
        d20 = _HALF * (s2 * s2 + s0 * s0 - L2[j] * L2[j])
        ox[j] = s0 * s1 * s2 + d01 * s2 + d12 * s0 + d20 * s1
    _atan2_32_into(oy, ox, omega, n)
    for j in range(n):
        omega[j] *= _TWO
    b = bits[0]
    for j in range(n):
        ex[j], b[j] = _exp_parts(u[j])
    for j in range(n):
        ex[j] *= two[j]
    for k in range(3):
        Sa, Sb, Rk, Tk, Lkk = S[k], S[(k + 1) % 3], R[k], t1[k], Lk[k]
        for j in range(n):
            r2 = Rk[j] * Rk[j] + h2[j]
            ta, tbj, sa, sb = Tk[j], Tk[j] + Lkk[j], Sa[j], Sb[j]
            wa = ta + sa if ta >= _ZERO else r2 / (sa - ta)
            wb = tbj + sb if tbj >= _ZERO else r2 / (sb - tbj)
            x_in[j] = wb / wa
        _log32_into(x_in, S[3 + k], bits, n)
    tol32 = _F(tol)
    for j in range(n):
        bound[j] = tol32 * (_ONE + u[j]) * ex[j] * max(omega[j], _TINY) / (area[j] * h[j])
    for j in range(n):
        term[j] = _HALF * u[j] * u[j]
    cap = _F(max_terms + 1)
    for j in range(n):
        N[j] = cap
    for m in range(3, max_terms + 2):
        step, mf, done = _F((m - 1) / (m * (m - 2))), _F(m), _F(m - 1)
        left = 0
        for j in range(n):
            t = term[j] * u[j] * step
            term[j] = t
            met = N[j] == cap and mf >= _TWO * u[j] and _TWO * t <= bound[j]
            N[j] = done if met else N[j]
        for j in range(n):
            left += 1 if N[j] == cap else 0
        if left == 0:
            break
    top = 2
    for j in range(n):
        if N[j] < cap:
            top = max(top, int(N[j]))
    M = top - 3
    for i in range(M + 2):
        Di = D[i]
        for j in range(n):
            Di[j] = _ZERO
    D0, D1 = D[0], D[1]
    for k in range(3):
        Sa, Sb, Rk, Tk, Lkk, lg = S[k], S[(k + 1) % 3], R[k], t1[k], Lk[k], S[3 + k]
        for j in range(n):
            D0[j] += Rk[j] * lg[j]
        for j in range(n):
            D1[j] += Rk[j] * Lkk[j]
        if M < 1:
            continue
        for j in range(n):
            a2[j] = Rk[j] * Rk[j] + h2[j]
        for j in range(n):
            Sa2[j] = Sa[j] * Sa[j]
        for j in range(n):
            Sb2[j] = Sb[j] * Sb[j]
        for j in range(n):
            tb[j] = Tk[j] + Lkk[j]
        for j in range(n):
            q[j], q_other[j] = lg[j], Lkk[j]
        for j in range(n):
            pa[j], pa_other[j] = _ONE / Sa[j], _ONE
        for j in range(n):
            pb[j], pb_other[j] = _ONE / Sb[j], _ONE
        for m in range(1, M + 1):
            qm, pam, pbm = (q, pa, pb) if m % 2 == 1 else (q_other, pa_other, pb_other)
            mf, inv = _F(m), _F(1.0 / (m + 1))
            for j in range(n):
                pam[j] *= Sa2[j]
            for j in range(n):
                pbm[j] *= Sb2[j]
            for j in range(n):
                qm[j] = (tb[j] * pbm[j] - Tk[j] * pam[j] + mf * a2[j] * qm[j]) * inv
            Dm = D[m + 1]
            for j in range(n):
                Dm[j] += Rk[j] * qm[j]
    for j in range(n):
        total[j] = omega[j] / h[j]
    for j in range(n):
        p_odd[j] = -total[j]
    for j in range(n):
        p_even[j] = _ZERO
    for j in range(n):
        coef[j] = _ONE
    for m in range(1, M + 4):
        inv = _F(1.0 / m)
        for j in range(n):
            coef[j] *= u[j] * inv
        if m < 2:
            continue
        i = m - 3
        weight, mf = _F((1.0 if m % 2 == 0 else -1.0) * (1 - m) / (i + 2)), _F(m)
        P = p_even if i % 2 == 0 else p_odd
        Di = D[i + 1]
        for j in range(n):
            P[j] = Di[j] + h2[j] * P[j]
        for j in range(n):
            total[j] += weight * coef[j] * P[j] if mf <= N[j] else _ZERO
    for j in range(n):
        value[j] = total[j] if N[j] < cap else np.float32(np.nan)


@_jit
def _pole_quadrature(R, t1, Lk, h, inside, rho2, diam, area, sg, zp, tol, growth, decay_cutoff, margin):
    """``form_factor``'s edge quadrature of one pole: the G form (the pole
    over or near the triangle) or the outside form (without ``z``'s sign
    convention changed: the value is the integral)."""
    s_near = math.sqrt(rho2 + h * h)
    if inside:
        tol_e = tol
    else:
        spread = 2.0 * min(math.pi, diam / math.sqrt(rho2)) * s_near * s_near / area
        tol_e = tol / (1.0 + spread)
    log_tol = math.log(1.0 / tol_e)
    g_form = inside or (rho2 <= h * h and sg * (s_near - h) <= 3.0)
    total = 0.0
    if g_form:
        expo = sg * h > growth or sg * (diam + h) > decay_cutoff
        for k in range(3):
            Rk = R[k]
            S = math.sqrt(Rk * Rk + h * h)
            q0 = Rk * Rk / (S + h)
            if not q0 > 0.0:
                continue
            v1 = math.asinh(t1[k] / S)
            v2 = math.asinh((t1[k] + Lk[k]) / S)
            beta = math.acos(-h / S)
            cc, cut = 0.0, np.inf
            if expo:
                cc = (h - growth / sg) / S
                cut = math.acosh(max((h + decay_cutoff / sg) / S, 1.0))
            part, la, ha, lb, hb = _edge(v1, v2, beta, log_tol, expo, cc, cut, True, S, h, sg, q0, margin)
            total += Rk * part
            for ta, tb in ((la, ha), (lb, hb)):
                if tb > ta:
                    total += math.atan(S * math.sinh(tb) / Rk) - math.atan(S * math.sinh(ta) / Rk)
        return zp * math.exp(-sg * h) / h * total
    expo = sg * (s_near - h) > growth or sg * diam > decay_cutoff
    for k in range(3):
        a = abs(R[k])
        if not a > 0.0:
            continue
        u1 = math.asinh(t1[k] / a)
        u2 = math.asinh((t1[k] + Lk[k]) / a)
        cc, cut = 0.0, np.inf
        if expo:
            reach = math.sqrt(max((s_near + decay_cutoff / sg) ** 2 - h * h, 0.0))
            cut = math.acosh(max(reach / a, 1.0))
            cc = math.sqrt(max(max(s_near - growth / sg, 0.0) ** 2 - h * h, 0.0)) / a
        part = _edge(u1, u2, 0.5 * math.pi, log_tol, expo, cc, cut, False, a, h * h, sg, s_near, margin)[0]
        total += part if R[k] > 0 else -part
    return -zp * math.exp(-sg * s_near) * total


@_jit
def _pair_setup(n, first, tri_index, point_index, points, normals, triangles, degenerate_ratio, raw, work, pair):
    """``form_factor``'s per-pair geometry for the ``n`` pairs of a block
    from ``first`` into ``pair`` (23, _PAIRS) (rows as there): the inputs
    copied into ``raw`` (15, _PAIRS) (receiver, normal, corners), then each
    quantity one loop over the pairs, which vectorises (``work`` (17,
    _PAIRS) scratch). The same arithmetic in the same order as one pair at
    a time (the same values): on the 32K wobble's 377K near pairs on one
    thread, the whole kernel 85 against 98 ms."""
    for ib in range(n):
        t, o = tri_index[first + ib], point_index[first + ib]
        for j in range(3):
            raw[j, ib] = points[o, j]
        for j in range(3):
            raw[3 + j, ib] = normals[o, j]
        for k in range(3):
            for j in range(3):
                raw[6 + 3 * k + j, ib] = triangles[t, k, j]
    x0, x1, x2, M0, M1, M2 = raw[0], raw[1], raw[2], raw[3], raw[4], raw[5]
    length, area2, c0, c1, c2 = work[0], work[1], work[2], work[3], work[4]
    p_L, p_diam, p_area, p_deg = pair[12:15], pair[17], pair[18], pair[19]
    N0, N1, N2 = pair[20], pair[21], pair[22]
    for ib in range(n):
        length[ib] = math.sqrt(M0[ib] * M0[ib] + M1[ib] * M1[ib] + M2[ib] * M2[ib])
    for ib in range(n):
        N0[ib] = M0[ib] / length[ib] if length[ib] > 0.5 else 0.0
    for ib in range(n):
        N1[ib] = M1[ib] / length[ib] if length[ib] > 0.5 else 0.0
    for ib in range(n):
        N2[ib] = M2[ib] / length[ib] if length[ib] > 0.5 else 1.0
    E = work[5:14]
    for k in range(3):
        for j in range(3):
            Ekj, Va, Vb = E[3 * k + j], raw[6 + 3 * ((k + 1) % 3) + j], raw[6 + 3 * k + j]
            for ib in range(n):
                Ekj[ib] = Va[ib] - Vb[ib]
        Lk, e0, e1, e2 = p_L[k], E[3 * k], E[3 * k + 1], E[3 * k + 2]
        for ib in range(n):
            Lk[ib] = math.sqrt(e0[ib] * e0[ib] + e1[ib] * e1[ib] + e2[ib] * e2[ib])
    a0, a1, a2 = E[0], E[1], E[2]
    V00, V01, V02, V20, V21, V22 = raw[6], raw[7], raw[8], raw[12], raw[13], raw[14]
    for ib in range(n):
        c0[ib] = a1[ib] * (V22[ib] - V02[ib]) - a2[ib] * (V21[ib] - V01[ib])
    for ib in range(n):
        c1[ib] = a2[ib] * (V20[ib] - V00[ib]) - a0[ib] * (V22[ib] - V02[ib])
    for ib in range(n):
        c2[ib] = a0[ib] * (V21[ib] - V01[ib]) - a1[ib] * (V20[ib] - V00[ib])
    for ib in range(n):
        area2[ib] = math.sqrt(c0[ib] * c0[ib] + c1[ib] * c1[ib] + c2[ib] * c2[ib])
    L0, L1, L2 = p_L[0], p_L[1], p_L[2]
    for ib in range(n):
        p_diam[ib] = max(L0[ib], L1[ib], L2[ib])
    for ib in range(n):
        p_area[ib] = 0.5 * area2[ib]
    for ib in range(n):
        d = p_diam[ib]
        p_deg[ib] = 1.0 if (area2[ib] <= degenerate_ratio * d * d or d == 0.0) else 0.0
    for c in (c0, c1, c2):
        for ib in range(n):
            c[ib] = c[ib] / area2[ib] if p_deg[ib] == 0.0 else c[ib]
    u0, u1, u2, inv = work[14], work[15], work[16], work[0]
    for k in range(3):
        Lk = p_L[k]
        for ib in range(n):
            inv[ib] = 1.0 / Lk[ib] if Lk[ib] > 0 else 1.0
        for u_j, e_j in ((u0, E[3 * k]), (u1, E[3 * k + 1]), (u2, E[3 * k + 2])):
            for ib in range(n):
                u_j[ib] = e_j[ib] * inv[ib]
        W0, W1, W2 = raw[6 + 3 * k], raw[7 + 3 * k], raw[8 + 3 * k]
        R0, RN, T0, TN = pair[k], pair[3 + k], pair[6 + k], pair[9 + k]
        for ib in range(n):
            m0 = c1[ib] * u2[ib] - c2[ib] * u1[ib]
            m1 = c2[ib] * u0[ib] - c0[ib] * u2[ib]
            m2 = c0[ib] * u1[ib] - c1[ib] * u0[ib]
            R0[ib] = -(m0 * (W0[ib] - x0[ib]) + m1 * (W1[ib] - x1[ib]) + m2 * (W2[ib] - x2[ib]))
        for ib in range(n):
            m0 = c1[ib] * u2[ib] - c2[ib] * u1[ib]
            m1 = c2[ib] * u0[ib] - c0[ib] * u2[ib]
            m2 = c0[ib] * u1[ib] - c1[ib] * u0[ib]
            RN[ib] = m0 * N0[ib] + m1 * N1[ib] + m2 * N2[ib]
        for ib in range(n):
            T0[ib] = u0[ib] * (W0[ib] - x0[ib]) + u1[ib] * (W1[ib] - x1[ib]) + u2[ib] * (W2[ib] - x2[ib])
        for ib in range(n):
            TN[ib] = -(u0[ib] * N0[ib] + u1[ib] * N1[ib] + u2[ib] * N2[ib])
    H0, HN = pair[15], pair[16]
    for ib in range(n):
        H0[ib] = -(c0[ib] * (V00[ib] - x0[ib]) + c1[ib] * (V01[ib] - x1[ib]) + c2[ib] * (V02[ib] - x2[ib]))
    for ib in range(n):
        HN[ib] = c0[ib] * N0[ib] + c1[ib] * N1[ib] + c2[ib] * N2[ib]


# ``_half_angle``: the minimax polynomial of atan on [0, 1] (within 1.7e-6).
_ATAN_P = tuple(_F(c) for c in (0.99997726, -0.33262347, 0.19354346, -0.11643287, 0.05265332, -0.01172120))
_HALF_PI, _PI = _F(np.pi / 2), _F(np.pi)


@_jit
def _half_angle(y, x):
    """``atan2(y, x)`` for ``y >= 0`` in plain arithmetic (within 2e-6), so
    that loops over it vectorise."""
    ax = abs(x)
    wide = y > ax
    big, small = (y, ax) if wide else (ax, y)
    t = small / (big + _TINY)
    t2 = t * t
    p0, p1, p2, p3, p4, p5 = _ATAN_P
    a = t * (p0 + t2 * (p1 + t2 * (p2 + t2 * (p3 + t2 * (p4 + t2 * p5)))))
    a = _HALF_PI - a if wide else a
    return _PI - a if x < _ZERO else a


# fmt: off
@_jit
def near_estimate(tri, t64, t32, r, e, offset, z, sigma, clearance, degenerate, ref, coef, scale, fit, lo, hi, out):
# fmt: on
    """``links.near_estimate`` for the near links [lo, hi) of ``r``, ``e``
    (leaves; ``tri`` (L, 9) float32: their triangles' corners; ``t64``,
    ``t32``: ``NodeGeometry.far_table``, a receiver's centroid and normal in
    one cache line): each channel's estimate into ``out[:, i]``, zero
    unless ``coef`` (3, k) is empty or times ``scale`` (3,) it reads
    ``coef[:, i]`` within ``fit`` in every channel; or, with ``ref`` (2, 3,
    k) not empty, the largest relative change from its estimates ``ref[0]``
    over the channels into ``out[0, i]`` (inf where the estimate or
    ``ref[0]`` is not positive and finite, uncomputed where ``ref[0]`` is
    not), and where it is finite, ``ref[1]`` times the estimate's ratio to
    ``ref[0]`` into ``coef[:, i]``. An emitter whose doubled area is within
    ``degenerate`` times its longest edge squared, or a receiver without a
    normal, has no estimate (NaN: its change reads inf).

    Per pole (``offset``, ``z``, ``sigma``, ``clearance`` (6,) float32), the
    Van Oosterom and Strackee solid angle of the emitter's triangle seen
    from the pole, over the pole's height above its plane (at least the
    clearance), times ``z (1 + u) e^(-u)``, ``u = sigma s`` at the distance
    ``s`` to the triangle's centroid; real and virtual poles summed. Blocks
    of links: each link's corners relative to the receiver's centroid give
    products that are affine or quadratic in the pole's offset along its
    normal, then each pole is plain arithmetic over the block."""
    work = np.empty((14, _BLOCK), np.float32)
    inv_m, det, dN, na, nb, nc, aa, bb, cc, ab, ac, bc, gn, gg = (work[0], work[1], work[2], work[3], work[4],
        work[5], work[6], work[7], work[8], work[9], work[10], work[11], work[12], work[13])  # fmt: skip
    g = np.empty((3, _BLOCK), np.float32)
    mantissa, bits = np.empty(_BLOCK, np.float32), np.empty(_BLOCK, np.int32)
    two = bits.view(np.float32)
    src = np.empty(_BLOCK, np.int64)
    compare, with_coef = ref.shape[2] > 0, coef.shape[1] > 0
    for start in range(lo, hi, _BLOCK):
        m = 0
        for i in range(start, min(start + _BLOCK, hi)):
            if compare and not (ref[0, 0, i] > _ZERO and ref[0, 1, i] > _ZERO and ref[0, 2, i] > _ZERO):
                out[0, i] = np.float32(np.inf)
            else:
                src[m] = i
                m += 1
        for j in range(m):
            a, b = r[src[j]], e[src[j]]
            x0, x1, x2, n0, n1, n2 = t64[a, 0], t64[a, 1], t64[a, 2], t32[a, 6], t32[a, 7], t32[a, 8]
            a0, a1, a2 = _F(tri[b, 0] - x0), _F(tri[b, 1] - x1), _F(tri[b, 2] - x2)
            b0, b1, b2 = _F(tri[b, 3] - x0), _F(tri[b, 4] - x1), _F(tri[b, 5] - x2)
            c0, c1, c2 = _F(tri[b, 6] - x0), _F(tri[b, 7] - x1), _F(tri[b, 8] - x2)
            u0, u1, u2, v0, v1, v2 = b0 - a0, b1 - a1, b2 - a2, c0 - a0, c1 - a1, c2 - a2
            m0, m1, m2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
            area2 = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            w0, w1, w2 = v0 - u0, v1 - u1, v2 - u2
            longest = max(u0 * u0 + u1 * u1 + u2 * u2, v0 * v0 + v1 * v1 + v2 * v2, w0 * w0 + w1 * w1 + w2 * w2)
            flat = not area2 > degenerate * longest or not n0 * n0 + n1 * n1 + n2 * n2 > _ZERO
            inv_m[j] = np.float32(np.nan) if flat else _ONE / area2
            det[j] = a0 * (b1 * c2 - b2 * c1) + a1 * (b2 * c0 - b0 * c2) + a2 * (b0 * c1 - b1 * c0)
            dN[j] = n0 * m0 + n1 * m1 + n2 * m2
            pa, pb, pc = a0 * n0 + a1 * n1 + a2 * n2, b0 * n0 + b1 * n1 + b2 * n2, c0 * n0 + c1 * n1 + c2 * n2
            qa, qb, qc = a0 * a0 + a1 * a1 + a2 * a2, b0 * b0 + b1 * b1 + b2 * b2, c0 * c0 + c1 * c1 + c2 * c2
            qab, qac, qbc = a0 * b0 + a1 * b1 + a2 * b2, a0 * c0 + a1 * c1 + a2 * c2, b0 * c0 + b1 * c1 + b2 * c2
            na[j], nb[j], nc[j], aa[j], bb[j], cc[j], ab[j], ac[j], bc[j] = pa, pb, pc, qa, qb, qc, qab, qac, qbc
            gn[j] = (pa + pb + pc) / _THREE
            gg[j] = (qa + qb + qc + _TWO * (qab + qac + qbc)) / (_THREE * _THREE)
        for c in range(3):
            for j in range(m):
                g[c, j] = _ZERO
        for p in range(6):
            o, zp, sg, low = offset[p], z[p], sigma[p], clearance[p]
            oo, row = o * o, g[p % 3]
            for j in range(m):
                la = math.sqrt(max(aa[j] - _TWO * o * na[j] + oo, _ZERO))
                lb = math.sqrt(max(bb[j] - _TWO * o * nb[j] + oo, _ZERO))
                lc = math.sqrt(max(cc[j] - _TWO * o * nc[j] + oo, _ZERO))
                num = det[j] - o * dN[j]
                den = (la * lb * lc + (ab[j] - o * (na[j] + nb[j]) + oo) * lc
                       + (ac[j] - o * (na[j] + nc[j]) + oo) * lb + (bc[j] - o * (nb[j] + nc[j]) + oo) * la)
                height = abs(num) * inv_m[j]
                h = height if height > low else low
                h = height if height != height else h
                u = sg * math.sqrt(max(gg[j] - _TWO * o * gn[j] + oo, _ZERO))
                mantissa[j], bits[j] = _exp_parts(u)
                row[j] += zp * _TWO * _half_angle(abs(num), den) / h * (_ONE + u) * (mantissa[j] * two[j])
        for j in range(m):
            i = src[j]
            if compare:
                worst = _ZERO
                for c in range(3):
                    then, now = ref[0, c, i], g[c, j]
                    change = abs(now - then) / then
                    worst = max(worst, change) if then > _ZERO and change < np.inf else np.float32(np.inf)
                out[0, i] = worst
                if with_coef and worst < np.inf:
                    for c in range(3):
                        coef[c, i] = ref[1, c, i] * (g[c, j] / ref[0, c, i])
            else:
                close = True
                if with_coef:
                    for c in range(3):
                        close = close and abs(g[c, j] * scale[c] - coef[c, i]) <= fit * coef[c, i]
                for c in range(3):
                    out[c, i] = g[c, j] if close else _ZERO


# fmt: off
@_jit
def form_factor(triangles, tri_index, points, point_index, normals, offset, z, sigma, scale, tol, clearance,
                degenerate_ratio, decay_cutoff, growth, margin, series_max_u, series_max_terms, out):
# fmt: on
    """``form_factor.form_factor`` (``_pole_integrals``) for pairs i of
    triangle ``triangles[tri_index[i]]`` and receiver ``points[point_index[i]]``
    with normal ``normals[point_index[i]]`` (rows that are not unit, such as
    degenerate leaves', taken as +z), mm, into ``out`` (3, k).

    Pairs go in blocks of ``_PAIRS``. Each pair's geometry is set up one pair
    at a time; then each pole's distances and choice of method are loops of
    plain arithmetic over the block's pairs, which vectorise, into lanes at
    fixed places (pole p of the block's pair ib at ``p * _PAIRS + ib``). The
    poles that take the 7-point rule and those that take the series form
    (most) then run side by side: the 7 points' squared distances, made
    once per pair for all its poles (``_seven_points`` takes the roots
    and the kernel); the series lanes (``_series_block``), gathered first
    unless they are most of the block's (the series costs per lane: run
    over every lane, a block of 7-point poles paid for all of them, and
    pairs of the 7-point rule cost 1.8x the series' pairs, 0.7 against
    0.4 us). The others take the quadrature, or a point sample for a
    degenerate triangle; a series that fails takes the quadrature. 64
    pairs a block: 5-13% faster than 32 (the same values). The series
    poles whose rounding allows it (``_SERIES32_KAPPA``: all of the 32K
    wobble's at the solver's default) run in single precision
    (``_series_block32``): its 377K near pairs on one thread took 106
    against 130 ms, within 2.6e-5 of double precision (0.4% of pairs off
    by more than 1e-6: a term more or less where a tail meets its bound)."""
    P = _PAIRS
    lanes = 6 * P
    raw, setup_work = np.empty((15, P)), np.empty((17, P))
    # Per pair: the edges' offsets and directions against the receiver's
    # centroid and normal (R0, RN, T0, TN), the plane's (H0, HN), the edges'
    # lengths, diameter, area, whether degenerate (1.0), and the normal.
    pair = np.zeros((23, P))
    p_R0, p_RN, p_T0, p_TN, p_L = pair[0:3], pair[3:6], pair[6:9], pair[9:12], pair[12:15]
    p_H0, p_HN, p_diam, p_area, p_deg, p_N = pair[15], pair[16], pair[17], pair[18], pair[19], pair[20:23]
    I = np.empty((P, 6))
    lane_R, lane_t1, lane_L = np.zeros((3, lanes)), np.zeros((3, lanes)), np.zeros((3, lanes))
    lane = np.zeros((8, lanes))
    lane_h, lane_sg, lane_far, lane_area = lane[0], lane[1], lane[2], lane[3]
    lane_rho2, lane_method, lane_use, lane_value = lane[4], lane[5], lane[6], lane[7]
    work = np.empty((28, lanes))
    D_s = np.empty((series_max_terms + 2, lanes))
    x_in, bits = np.empty(lanes), np.empty((2, 7 * lanes), np.int64)
    seven_pair, seven_pole = np.empty(lanes, np.int64), np.empty(lanes, np.int64)
    # Per pair, the 7 points' squared distances to the receiver's centroid and
    # their heights along its normal, made once for all its poles (``seven_done``).
    seven_qq, seven_qn, seven_done = np.empty((P, 7)), np.empty((P, 7)), np.zeros(P)
    # The series lanes, gathered first (``series_lane``): the others take no part.
    series_lane = np.empty(lanes, np.int64)
    s_R, s_t1, s_L = np.zeros((3, lanes)), np.zeros((3, lanes)), np.zeros((3, lanes))
    s_lane = np.zeros((6, lanes))
    s_h, s_sg, s_far, s_area, s_use, s_value = s_lane[0], s_lane[1], s_lane[2], s_lane[3], s_lane[4], s_lane[5]
    s_use[:] = 1.0
    kappa_max = _SERIES32_KAPPA * tol
    # Per lane: the bound's decay, and the series lanes left to double precision.
    f_decay, d_use = np.empty(lanes), np.zeros(lanes)
    f_geo = np.zeros((13, lanes), np.float32)
    f_R, f_t1, f_L, f_h, f_u, f_area, f_value = f_geo[0:3], f_geo[3:6], f_geo[6:9], f_geo[9], f_geo[10], f_geo[11], \
        f_geo[12]
    f_work, f_D = np.zeros((29, lanes), np.float32), np.zeros((series_max_terms + 2, lanes), np.float32)
    f_bits, f_lane = np.zeros((2, lanes), np.int32), np.empty(lanes, np.int64)
    by_point = np.empty((6, 7 * lanes))
    point_s, point_sg, point_w, point_x, point_ex, point_v = by_point[0], by_point[1], by_point[2], by_point[3], \
        by_point[4], by_point[5]
    for p in range(6):
        for ib in range(P):
            lane_sg[p * P + ib] = sigma[p]
    k_pairs = tri_index.shape[0]
    for first in range(0, k_pairs, P):
        n_pairs = min(P, k_pairs - first)
        _pair_setup(n_pairs, first, tri_index, point_index, points, normals, triangles, degenerate_ratio, raw,
                    setup_work, pair)  # fmt: skip
        for p in range(6):
            c, sg, floor_h = offset[p], sigma[p], clearance * z[p]
            lo, hi = p * P, p * P + n_pairs
            h_l, area_l, far_l, rho2_l, method_l, use_l = lane_h[lo:hi], lane_area[lo:hi], lane_far[lo:hi], \
                lane_rho2[lo:hi], lane_method[lo:hi], lane_use[lo:hi]
            for ib in range(n_pairs):
                h_l[ib] = max(abs(p_H0[ib] + p_HN[ib] * c), floor_h)
            for ib in range(n_pairs):
                area_l[ib] = p_area[ib]
            for k in range(3):
                Rk, Tk, Lkk, R0k, RNk, T0k, TNk, Lp = lane_R[k, lo:hi], lane_t1[k, lo:hi], lane_L[k, lo:hi], \
                    p_R0[k], p_RN[k], p_T0[k], p_TN[k], p_L[k]
                for ib in range(n_pairs):
                    Rk[ib] = R0k[ib] + RNk[ib] * c
                for ib in range(n_pairs):
                    Tk[ib] = T0k[ib] + TNk[ib] * c
                for ib in range(n_pairs):
                    Lkk[ib] = Lp[ib]
            R_0, R_1, R_2 = lane_R[0, lo:hi], lane_R[1, lo:hi], lane_R[2, lo:hi]
            T_0, T_1, T_2 = lane_t1[0, lo:hi], lane_t1[1, lo:hi], lane_t1[2, lo:hi]
            L_0, L_1, L_2 = lane_L[0, lo:hi], lane_L[1, lo:hi], lane_L[2, lo:hi]
            for ib in range(n_pairs):
                r0, r1, r2, s0, s1, s2 = R_0[ib], R_1[ib], R_2[ib], T_0[ib], T_1[ib], T_2[ib]
                n0 = min(max(s0, 0.0), s0 + L_0[ib])
                n1 = min(max(s1, 0.0), s1 + L_1[ib])
                n2 = min(max(s2, 0.0), s2 + L_2[ib])
                closest = min(r0 * r0 + n0 * n0, min(r1 * r1 + n1 * n1, r2 * r2 + n2 * n2))
                rho2_l[ib] = 0.0 if ((r0 >= 0.0) & (r1 >= 0.0) & (r2 >= 0.0)) else closest
            for ib in range(n_pairs):
                r0, r1, r2, s0, s1, s2 = R_0[ib], R_1[ib], R_2[ib], T_0[ib], T_1[ib], T_2[ib]
                far2 = max(r0 * r0 + s0 * s0, max(r1 * r1 + s1 * s1, r2 * r2 + s2 * s2))
                far_l[ib] = math.sqrt(far2 + h_l[ib] * h_l[ib])
            # 0 the series form, 1 the 7-point rule, 2 the quadrature, 3 a point (degenerate).
            for ib in range(n_pairs):
                diam = p_diam[ib]
                spread = 0.5 * (diam / math.sqrt(rho2_l[ib] + h_l[ib] * h_l[ib]) + sg * diam)
                spread3 = spread * spread * spread
                rule = 1.0 if 0.1 * spread3 * spread3 <= tol else (0.0 if sg * far_l[ib] <= series_max_u else 2.0)
                method_l[ib] = 3.0 if p_deg[ib] > 0.0 else rule
            for ib in range(n_pairs):
                use_l[ib] = 1.0 if method_l[ib] == 0.0 else 0.0
            for ib in range(n_pairs, P):
                lane_use[lo + ib] = 0.0
        n7 = 0
        for ib in range(n_pairs):
            seven_done[ib] = 0.0
        for p in range(6):
            c, zp, sg = offset[p], z[p], sigma[p]
            for ib in range(n_pairs):
                j = p * P + ib
                rule = lane_method[j]
                if rule == 0.0:
                    continue
                t, o = tri_index[first + ib], point_index[first + ib]
                x0, x1, x2 = points[o, 0], points[o, 1], points[o, 2]
                N0, N1, N2 = p_N[0, ib], p_N[1, ib], p_N[2, ib]
                if rule == 3.0:
                    d0 = (triangles[t, 0, 0] + triangles[t, 1, 0] + triangles[t, 2, 0]) / 3.0 - (x0 + c * N0)
                    d1 = (triangles[t, 0, 1] + triangles[t, 1, 1] + triangles[t, 2, 1]) / 3.0 - (x1 + c * N1)
                    d2 = (triangles[t, 0, 2] + triangles[t, 1, 2] + triangles[t, 2, 2]) / 3.0 - (x2 + c * N2)
                    s = max(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), clearance * zp)
                    I[ib, p] = p_area[ib] * _pole_term(s, zp, sg)
                elif rule == 1.0:
                    h, h_true = lane_h[j], p_H0[ib] + p_HN[ib] * c
                    if seven_done[ib] == 0.0:
                        seven_done[ib] = 1.0
                        for q in range(7):
                            ba, bb = TRIANGLE_BARY[q, 0], TRIANGLE_BARY[q, 1]
                            bc = 1.0 - ba - bb
                            q0 = ba * triangles[t, 0, 0] + bb * triangles[t, 1, 0] + bc * triangles[t, 2, 0] - x0
                            q1 = ba * triangles[t, 0, 1] + bb * triangles[t, 1, 1] + bc * triangles[t, 2, 1] - x1
                            q2 = ba * triangles[t, 0, 2] + bb * triangles[t, 1, 2] + bc * triangles[t, 2, 2] - x2
                            seven_qq[ib, q] = q0 * q0 + q1 * q1 + q2 * q2
                            seven_qn[ib, q] = q0 * N0 + q1 * N1 + q2 * N2
                    for q in range(7):
                        s2 = seven_qq[ib, q] - 2.0 * c * seven_qn[ib, q] + c * c
                        at = 7 * n7 + q
                        point_s[at] = s2 + h * h - h_true * h_true
                        point_sg[at], point_w[at] = sg, p_area[ib] * TRIANGLE_W[q] * zp
                    seven_pair[n7], seven_pole[n7] = ib, p
                    n7 += 1
                else:
                    inside = lane_R[0, j] >= 0.0 and lane_R[1, j] >= 0.0 and lane_R[2, j] >= 0.0
                    I[ib, p] = _pole_quadrature(lane_R[:, j], lane_t1[:, j], lane_L[:, j], lane_h[j], inside,
                                                lane_rho2[j], p_diam[ib], p_area[ib], sg, zp, tol, growth,
                                                decay_cutoff, margin)  # fmt: skip
        if n7:
            _seven_points(7 * n7, point_s, point_sg, point_w, point_x, point_ex, point_v, bits)
            for j in range(n7):
                total = 0.0
                for q in range(7 * j, 7 * j + 7):
                    total += point_v[q]
                I[seven_pair[j], seven_pole[j]] = total
        # The series in single precision where its rounding is small enough
        # (``_SERIES32_KAPPA``), in double elsewhere.
        n_s = n_f = 0
        for j in range(lanes):
            # (1 - x/8)^8 <= e^{-x}: kappa bounded from above, cheaply.
            y = max(1.0 - 0.25 * lane_sg[j] * lane_far[j], 0.0)
            y *= y
            y *= y
            f_decay[j] = y * y
        for j in range(lanes):
            d_use[j] = 0.0
            if lane_use[j] > 0.0:
                sf, L3 = lane_far[j], lane_L[0, j] + lane_L[1, j] + lane_L[2, j]
                if L3 * sf <= kappa_max * lane_area[j] * f_decay[j]:
                    f_lane[n_f] = j
                    n_f += 1
                else:
                    d_use[j] = 1.0
                    series_lane[n_s] = j
                    n_s += 1
        if n_f:
            for i in range(n_f):
                j = f_lane[i]
                inv = 1.0 / lane_far[j]
                for k in range(3):
                    f_R[k, i], f_t1[k, i], f_L[k, i] = lane_R[k, j] * inv, lane_t1[k, j] * inv, lane_L[k, j] * inv
                f_h[i], f_u[i], f_area[i] = lane_h[j] * inv, lane_sg[j] * lane_far[j], lane_area[j] * inv * inv
            _series_block32(n_f, f_R, f_t1, f_L, f_h, f_u, f_area, tol, series_max_terms, f_work, f_D, f_bits, f_value)
        if 4 * n_s > 3 * lanes:
            _series_block(lanes, d_use, lane_R, lane_t1, lane_L, lane_h, lane_sg, lane_far, lane_area, tol,
                          series_max_terms, work, D_s, x_in, bits, lane_value)  # fmt: skip
        elif n_s:
            for i in range(n_s):
                j = series_lane[i]
                for k in range(3):
                    s_R[k, i], s_t1[k, i], s_L[k, i] = lane_R[k, j], lane_t1[k, j], lane_L[k, j]
                s_h[i], s_sg[i], s_far[i], s_area[i] = lane_h[j], lane_sg[j], lane_far[j], lane_area[j]
            _series_block(n_s, s_use, s_R, s_t1, s_L, s_h, s_sg, s_far, s_area, tol, series_max_terms, work, D_s,
                          x_in, bits, s_value)  # fmt: skip
            for i in range(n_s):
                lane_value[series_lane[i]] = s_value[i]
        for i in range(n_f):
            lane_value[f_lane[i]] = f_value[i] / lane_far[f_lane[i]]
        for p in range(6):
            for ib in range(n_pairs):
                j = p * P + ib
                if lane_use[j] == 0.0:
                    continue
                if lane_value[j] == lane_value[j]:
                    I[ib, p] = z[p] * lane_value[j]
                else:
                    inside = lane_R[0, j] >= 0.0 and lane_R[1, j] >= 0.0 and lane_R[2, j] >= 0.0
                    I[ib, p] = _pole_quadrature(lane_R[:, j], lane_t1[:, j], lane_L[:, j], lane_h[j], inside,
                                                lane_rho2[j], p_diam[ib], p_area[ib], sigma[p], z[p], tol, growth,
                                                decay_cutoff, margin)  # fmt: skip
        for ch in range(3):
            sc, row = scale[ch], out[ch]
            for ib in range(n_pairs):
                row[first + ib] = sc * (I[ib, ch] + I[ib, ch + 3])
    return out


@_jit
def sampled_form_factor(triangles, tri_index, points, point_index, normals, side, offset, z, sigma, scale,
                        clearance, out):
    """``form_factor.form_factor_samples`` into ``out`` (3, k) for the
    pairs of ``compiled.form_factor``'s arguments; ``side`` (k,) the
    sub-triangles per side of each pair's triangle (``sample_sides``). Per
    pair, the samples' offsets from the receiver in one pass, then each
    pole's distances, exponentials (``_exp_into``) and terms as loops over
    the samples, which vectorise."""
    k = tri_index.shape[0]
    most = 1
    for p in range(k):
        most = max(most, side[p] * side[p])
    ww, wN, wn = np.empty(most), np.empty(most), np.empty(most)
    s, x, ex, bits = np.empty(most), np.empty(most), np.empty(most), np.empty((2, most), np.int64)
    value = np.empty(6)
    third = 1.0 / 3.0
    for p in range(k):
        t, i = tri_index[p], point_index[p]
        a0, a1, a2 = triangles[t, 0, 0], triangles[t, 0, 1], triangles[t, 0, 2]
        e0, e1, e2 = triangles[t, 1, 0] - a0, triangles[t, 1, 1] - a1, triangles[t, 1, 2] - a2
        f0, f1, f2 = triangles[t, 2, 0] - a0, triangles[t, 2, 1] - a1, triangles[t, 2, 2] - a2
        c0, c1, c2 = e1 * f2 - e2 * f1, e2 * f0 - e0 * f2, e0 * f1 - e1 * f0
        area2 = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        inv_a = 1.0 / area2 if area2 > 0.0 else 0.0
        m0, m1, m2 = c0 * inv_a, c1 * inv_a, c2 * inv_a
        x0, x1, x2 = points[i, 0], points[i, 1], points[i, 2]
        N0, N1, N2 = normals[i, 0], normals[i, 1], normals[i, 2]
        Nn = N0 * m0 + N1 * m1 + N2 * m2
        n = side[p]
        step = 1.0 / n
        q = 0
        for j in range(n):
            for ii in range(n - j):
                for turn in range(2 if ii + j <= n - 2 else 1):
                    u, v = (ii + third + turn * third) * step, (j + third + turn * third) * step
                    w0, w1, w2 = a0 + u * e0 + v * f0 - x0, a1 + u * e1 + v * f1 - x1, a2 + u * e2 + v * f2 - x2
                    ww[q] = w0 * w0 + w1 * w1 + w2 * w2
                    wN[q] = w0 * N0 + w1 * N1 + w2 * N2
                    wn[q] = w0 * m0 + w1 * m1 + w2 * m2
                    q += 1
        for pole in range(6):
            c, zp, sg = offset[pole], z[pole], sigma[pole]
            clear2 = (clearance * zp) ** 2
            for j in range(q):
                h = wn[j] - c * Nn
                s[j] = math.sqrt(ww[j] - 2.0 * c * wN[j] + c * c + max(clear2 - h * h, 0.0))
                x[j] = sg * s[j]
            _exp_into(x, ex, bits, q)
            total = 0.0
            for j in range(q):
                total += (1.0 + x[j]) * ex[j] / (s[j] * s[j] * s[j])
            value[pole] = zp * total
        weight = 0.5 * area2 / q
        for ch in range(3):
            out[ch, p] = scale[ch] * weight * (value[ch] + value[ch + 3])


@_jit
def _action(ri, ei, bad_e, bad_r, cubature, leaf_r, leaf_e, radius_r, radius_e, n_leaves):
    """A candidate's part in its refinement round: the run of ``links.RUNS``
    it joins (0-3 far, 4 near, for a leaf pair that fails), or, failing, 5
    if it opens its emitter and 6 its receiver: the larger of the nodes that
    are over budget and can open, never a leaf."""
    if bad_e <= 1.0 and bad_r <= 1.0:
        return 2 * (ri < n_leaves) + cubature
    if leaf_r and leaf_e:
        return 4
    size_e = -1.0 if (leaf_e or bad_e <= 1.0) else radius_e
    size_r = -1.0 if (leaf_r or bad_r <= 1.0) else radius_r
    return 5 if (not leaf_e and (size_e >= size_r or leaf_r)) else 6


@_jit
def round_counts(r, e, bad_e, bad_r, cubature, is_leaf, radius, child_ptr, n_leaves, first, last, counts, action):
    """Into ``action`` (k,) int8 each candidate's part in its ``links.refine``
    round (``_action``) and into ``counts`` (6,): how many of the candidates
    [first, last) join each run of far links (``links.RUNS``: cluster or
    leaf receiver, point or 7-point emitter), how many become near links,
    and how many candidates they open for the next round (``round_write``).
    (``link_badness`` does the same for the default oracle.)"""
    for j in range(6):
        counts[j] = 0
    for i in range(first, last):
        ri, ei = r[i], e[i]
        act = _action(ri, ei, bad_e[i], bad_r[i], cubature[i], is_leaf[ri], is_leaf[ei], radius[ri], radius[ei],
                      n_leaves)  # fmt: skip
        action[i] = act
        if act < 5:
            counts[act] += 1
        else:
            node = ei if act == 5 else ri
            counts[5] += child_ptr[node + 1] - child_ptr[node]


# fmt: off
@_jit
def round_write(r, e, action, child_ptr, children, first, last, at, far, far_c, near, next_r, next_e):
# fmt: on
    """One round of ``links.refine`` after the oracle's test, for candidates
    [first, last), written from offsets ``at`` (3,) (``round_counts``, plus
    where the round's far and near links start in ``far`` (k, 2) and
    ``near`` (j, 2)): the accepted links (and their cubature), the leaf pairs
    that become near links, and the next round's candidates (each
    candidate's ``action``: ``_action``)."""
    a, b, c = at[0], at[1], at[2]
    for i in range(first, last):
        ri, ei, act = r[i], e[i], action[i]
        if act < 4:
            far[a, 0], far[a, 1], far_c[a] = ri, ei, act % 2 == 1
            a += 1
        elif act == 5:
            for j in range(child_ptr[ei], child_ptr[ei + 1]):
                next_r[c], next_e[c] = ri, children[j]
                c += 1
        elif act == 6:
            for j in range(child_ptr[ri], child_ptr[ri + 1]):
                next_r[c], next_e[c] = children[j], ei
                c += 1
        else:
            near[b, 0], near[b, 1] = ri, ei
            b += 1


@_jit
def round_write_runs(r, e, action, child_ptr, children, first, last, at, recv, emit, next_r, next_e):
    """``round_write`` with the accepted links written straight into their
    runs (``links.RUNS``) from offsets ``at`` (6,) (five runs, then the next
    round's candidates): the round's ``links.arrange`` without its sort,
    for links that are used once (on-the-fly mode).

    The offsets are kept in locals and the opened node's children written
    in line (through an array and a helper they were 40% slower: 13.2
    against 8.0 ns a candidate on one thread), the common cases first."""
    a0, a1, a2, a3, a4, nxt = at[0], at[1], at[2], at[3], at[4], at[5]
    for i in range(first, last):
        ri, ei, act = r[i], e[i], action[i]
        if act == 2:
            recv[a2], emit[a2] = ri, ei
            a2 += 1
        elif act == 5:
            for j in range(child_ptr[ei], child_ptr[ei + 1]):
                next_r[nxt], next_e[nxt] = ri, children[j]
                nxt += 1
        elif act == 6:
            for j in range(child_ptr[ri], child_ptr[ri + 1]):
                next_r[nxt], next_e[nxt] = children[j], ei
                nxt += 1
        elif act == 0:
            recv[a0], emit[a0] = ri, ei
            a0 += 1
        elif act == 4:
            recv[a4], emit[a4] = ri, ei
            a4 += 1
        elif act == 1:
            recv[a1], emit[a1] = ri, ei
            a1 += 1
        else:
            recv[a3], emit[a3] = ri, ei
            a3 += 1
    at[0], at[1], at[2], at[3], at[4], at[5] = a0, a1, a2, a3, a4, nxt


def _room(buffers, rows):
    """Resize ``buffers`` (arrays that own their data, sharing a first axis)
    in place to ``rows`` rows, keeping what they hold: ``realloc``, which
    for large arrays remaps pages rather than copying them."""
    for buf in buffers:
        buf.resize((rows, *buf.shape[1:]), refcheck=False)


def refine_round(r, e, action, child_ptr, children, counts, size, links):
    """``round_write`` over all candidates of a round, shared between
    threads, from the ``round_counts`` of each ``size`` of them (``counts``
    (pieces, 6), and each candidate's ``action``): far (receivers, emitters,
    cubature) and near (receivers, emitters) links appended to ``links`` =
    (far (k, 2), cubature (k,), near (j, 2)), arrays that own their data
    (grown in place), and the next round's (receivers, emitters) returned."""
    k = r.shape[0]
    counts = np.stack([counts[:, :4].sum(axis=1), counts[:, 4], counts[:, 5]], axis=1)
    at = np.cumsum(counts, axis=0) - counts
    n_far, n_near, n_next = counts.sum(axis=0)
    far, far_c, near = links
    used_far, used_near = far.shape[0], near.shape[0]
    _room([far, far_c], used_far + n_far)
    _room([near], used_near + n_near)
    at[:, 0] += used_far
    at[:, 1] += used_near
    next_r, next_e = np.empty(n_next, r.dtype), np.empty(n_next, r.dtype)

    def part(lo, hi):
        round_write(r, e, action, child_ptr, children, lo, hi, at[lo // size], far, far_c, near, next_r, next_e)

    parallel_map(part, k, size)
    return next_r, next_e


def refine_round_runs(r, e, action, child_ptr, children, counts, size, arena=FRESH, parity=0):
    """``round_write_runs`` over all candidates of a round, shared between
    threads (``refine_round``'s ``counts``): the round's links as receivers,
    emitters (k,) in runs and the runs' bounds (6,) (``links.arrange``'s
    order without sorting by receiver), and the next round's (receivers,
    emitters), in buffers of ``arena`` (``arena.Arena``; the next round's
    in those of ``parity``, 0 or 1: this round's candidates are in the
    other's)."""
    k = r.shape[0]
    total = counts.sum(axis=0)
    bounds = np.concatenate([[0], np.cumsum(total[:5])])
    at = np.cumsum(counts, axis=0) - counts
    at[:, :5] += bounds[:5]
    recv, emit = arena.local(bounds[5], r.dtype), arena.local(bounds[5], r.dtype)
    next_r, next_e = (arena.take(f"{name}{parity}", total[5], r.dtype) for name in ("next_r", "next_e"))

    def part(lo, hi):
        round_write_runs(r, e, action, child_ptr, children, lo, hi, at[lo // size], recv, emit, next_r, next_e)

    parallel_map(part, k, size)
    return (recv, emit, bounds), (next_r, next_e)


@_jit
def _run_key(i, far, cubature, near, n_leaves, n, by_receiver):
    """Run (``links.RUNS``) of link i of ``far`` then ``near``, times ``n``
    plus its receiver if ``by_receiver``."""
    if i < far.shape[0]:
        recv = far[i, 0]
        run = 2 * (recv < n_leaves) + cubature[i]
    else:
        recv = near[i - far.shape[0], 0]
        run = 4
    return run * n + recv if by_receiver else run


@_jit
def arrange(far, cubature, near, n_leaves, n, by_receiver):
    """``links.arrange``'s order in two passes (a counting sort that writes
    each link in place): receivers and emitters (k,) of ``far`` (kf, 2) and
    ``near`` (kn, 2) in runs, by receiver within a run if ``by_receiver``
    (``n`` receivers), else as they come; and the runs' bounds (6,)."""
    k = far.shape[0] + near.shape[0]
    per = n if by_receiver else 1
    start = np.zeros(5 * per + 1, np.int64)
    for i in range(k):
        start[_run_key(i, far, cubature, near, n_leaves, n, by_receiver) + 1] += 1
    for j in range(5 * per):
        start[j + 1] += start[j]
    bounds = np.empty(6, np.int64)
    for run in range(6):
        bounds[run] = start[run * per]
    recv = np.empty(k, np.int32)
    emit = np.empty(k, np.int32)
    for i in range(k):
        key = _run_key(i, far, cubature, near, n_leaves, n, by_receiver)
        at = start[key]
        start[key] += 1
        pair = far[i] if i < far.shape[0] else near[i - far.shape[0]]
        recv[at], emit[at] = pair[0], pair[1]
    return recv, emit, bounds


@_jit
def merge_count(recv, bounds, dead, n, start):
    """``links.concatenate``, first pass: count one part's live links per
    run and receiver (``n`` of them) into ``start[1 + run * n + receiver]``."""
    for run in range(5):
        for i in range(bounds[run], bounds[run + 1]):
            if not dead[i]:
                start[run * n + recv[i] + 1] += 1


@_jit
def merge_write(recv, emit, epoch, bounds, dead, cluster_coef, leaf_coef, reference, n, start, out, out_cluster,
                out_leaf, out_reference):
    """``links.concatenate``, second pass: write one part's live links where
    ``start`` (the running offsets of each run and receiver) says, into
    ``out`` (3, k) (receiver, emitter, epoch), the coefficients and the near
    links' references."""
    kc, near = bounds[2], out.shape[1] - out_reference.shape[2]
    for run in range(5):
        for i in range(bounds[run], bounds[run + 1]):
            if dead[i]:
                continue
            key = run * n + recv[i]
            at = start[key]
            start[key] += 1
            out[0, at], out[1, at], out[2, at] = recv[i], emit[i], epoch[i]
            if run < 2:
                for a in range(7):
                    for c in range(3):
                        out_cluster[a, c, at] = cluster_coef[a, c, i]
            else:
                k = at - out_cluster.shape[2]
                for c in range(3):
                    out_leaf[c, k] = leaf_coef[c, i - kc]
                if run == 4:
                    for q in range(2):
                        for c in range(3):
                            out_reference[q, c, at - near] = reference[q, c, i - bounds[4]]


@_jit
def changed_links(bad_e, bad_r, cubature, cuts, head, lo, hi, out):
    """``links.changed_links`` for the tested links ``[lo, hi)``, into
    ``out[lo:]`` (k,) int64; returns how many. One pass, against numpy's
    five over 3.1M links (6.9 against 9.3 ms), the pieces on all cores."""
    count = lo
    whole = head.shape[0] == 0
    for i in range(lo, hi):
        if not (whole or head[i]):
            continue
        in_cubature = (cuts[1] <= i < cuts[2]) or (cuts[3] <= i < cuts[4])
        if not (bad_e[i] <= 1.0 and bad_r[i] <= 1.0 and cubature[i] == in_cubature):
            out[count] = i
            count += 1
    return count - lo


@_jit
def motion(now, then, rows, z_v, out, first, last):
    """``links.History.motion`` of nodes [first, last) into ``out`` (rows,
    n): ``now`` (7, n) node components, ``then`` (7, capacity, n) the
    history's."""
    for h in range(rows):
        for i in range(first, last):
            shift = math.sqrt((now[0, i] - then[0, h, i]) ** 2 + (now[1, i] - then[1, h, i]) ** 2
                              + (now[2, i] - then[2, h, i]) ** 2)  # fmt: skip
            turn = math.sqrt((now[3, i] - then[3, h, i]) ** 2 + (now[4, i] - then[4, h, i]) ** 2
                             + (now[5, i] - then[5, h, i]) ** 2)  # fmt: skip
            out[h, i] = shift + abs(now[6, i] - then[6, h, i]) + z_v * turn


@_jit
def moves(now, area, spread, then, extent, rows, z_v, out, first, last):
    """``links.History.moves`` of nodes [first, last) into ``out`` (rows,
    n, 8) float32: ``now`` (7, n) node components, ``then`` (7, capacity,
    n) and ``extent`` (2, capacity, n) the history's."""
    up = 1.0 + 1e-6
    for h in range(rows):
        for i in range(first, last):
            for c in range(3):
                out[h, i, c] = now[c, i] - then[c, h, i]
            turn = math.sqrt((now[3, i] - then[3, h, i]) ** 2 + (now[4, i] - then[4, h, i]) ** 2
                             + (now[5, i] - then[5, h, i]) ** 2)  # fmt: skip
            r, r0 = now[6, i], np.float64(then[6, h, i])
            out[h, i, 3] = z_v * turn * up
            out[h, i, 4] = abs(r - r0) * up
            size = max(_grown(r, r0), _grown(max(r, z_v * spread[i]), max(r0, z_v * np.float64(extent[1, h, i]))))
            out[h, i, 5] = _grown(area[i], np.float64(extent[0, h, i])) * size * size * size * up


@_jit
def _grown(now, then):
    """``links._ratio``."""
    if now <= then:
        return 1.0
    return now / then if then > 0.0 else np.inf


@_jit
def retest(recv, emit, epoch, badness, separation, head, bounds, moves, sigma, slack, margin, lo, hi, out):
    """``links.retest`` for the far links ``[lo, hi)``, into ``out[lo:]``
    (k,) int64; returns how many. Blocks of links, as ``link_badness``: the
    ends' changes are read into contiguous arrays first, so that the bounds'
    loop has no branch and vectorises (on one thread, 12 against 20 ns a
    link of the 32K wobble with the reads and the tests in one loop)."""
    count = lo
    rows = moves.shape[0]
    block = np.empty((5, _BLOCK), np.float32)
    u0, u1, u2, extra, grow = block[0], block[1], block[2], block[3], block[4]
    skip = np.empty(_BLOCK, np.bool_)
    new_bad, new_sep = np.empty(_BLOCK), np.empty(_BLOCK)
    for start in range(lo, hi, _BLOCK):
        m = min(_BLOCK, hi - start)
        for j in range(m):
            i = start + j
            h = min(np.int64(epoch[i]), rows - 1)
            a, b = recv[i], emit[i]
            u0[j] = moves[h, b, 0] - moves[h, a, 0]
            u1[j] = moves[h, b, 1] - moves[h, a, 1]
            u2[j] = moves[h, b, 2] - moves[h, a, 2]
            extra[j] = moves[h, a, 3] + moves[h, a, 4] + moves[h, b, 4]
            grow[j] = moves[h, a, 5] * moves[h, b, 5]
        for j in range(m):
            i = start + j
            x0, x1, x2 = np.float64(u0[j]), np.float64(u1[j]), np.float64(u2[j])
            d = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) + extra[j] + slack
            s = np.float64(separation[i])
            s1 = s - d
            x = sigma * d
            rho = s / s1
            rho3 = rho * rho * rho
            bound = badness[i] * (rho3 * rho3 * grow[j] / (1.0 - x))
            skip[j] = (s1 > 1e-9) & (x < 0.5) & (bound <= margin)
            new_bad[j], new_sep[j] = bound * (1.0 + 1e-6), s1 * (1.0 - 1e-6)
        for j in range(m):
            i = start + j
            if not head[i]:
                continue
            seven = (bounds[1] <= i < bounds[2]) or bounds[3] <= i
            if skip[j] and epoch[i] < rows and not seven:
                badness[i], separation[i] = new_bad[j], new_sep[j]
            else:
                out[count] = i
                count += 1
    return count - lo


@_jit
def epoch_count(epoch, dead, count):
    """``links.History.uses``: add the live links of each epoch to ``count``
    (256,). Four histograms in turn: most links share an epoch, and one
    histogram waited for its own last increment (15 against 9-11 ms on 5.5M
    links)."""
    local = np.zeros((4, 256), dtype=np.int64)
    k = epoch.shape[0] // 4 * 4
    for i in range(0, k, 4):
        for j in range(4):
            local[j, epoch[i + j]] += np.int64(not dead[i + j])
    for i in range(k, epoch.shape[0]):
        local[0, epoch[i]] += np.int64(not dead[i])
    for j in range(4):
        for h in range(256):
            count[h] += local[j, h]


@_jit
def renumber_epochs(epoch, dead, renumber, lo, hi):
    """``links.History.compact``: epochs [lo, hi) through ``renumber`` in
    place, dead links' 0."""
    for i in range(lo, hi):
        epoch[i] = 0 if dead[i] else renumber[epoch[i]]


@_jit
def _true_at(mask, lo, hi, out, at):
    """Indices of ``mask``'s true entries in [lo, hi) into ``out[at:]``."""
    for i in range(lo, hi):
        if mask[i]:
            out[at] = i
            at += 1


@_jit
def _take(source, index, out, lo, hi):
    """``out[lo:hi] = source[index[lo:hi]]``."""
    for i in range(lo, hi):
        out[i] = source[index[i]]


def flatnonzero(mask):
    """``np.flatnonzero`` of ``mask`` (k,) bool, on all cores: a pose's
    stale links, 5.4M entries, took numpy 2.7 ms, several times a solve."""
    if not ENABLED:
        return np.flatnonzero(mask)
    n = mask.shape[0]
    size = piece_size(n, 1 << 20)
    at = np.zeros(-(-n // size) + 1, np.int64)
    at[1:] = np.cumsum([np.count_nonzero(mask[lo : lo + size]) for lo in range(0, n, size)])
    out = np.empty(at[-1], np.int64)
    parallel_map(lambda lo, hi: _true_at(mask, lo, hi, out, at[lo // size]), n, size)
    return out


def take(source, index):
    """``source[index]`` for ``source`` (k,) int64 or (k, c) float64 rows
    and ``index`` (j,), on all cores (numpy: 2.2 ms for a pose's 0.7M stale
    links' ends; 0.38 ms each for the centroids and normals of 31K lit
    faces of 63K)."""
    if not ENABLED:
        return source[index]
    out = np.empty((index.shape[0], *source.shape[1:]), source.dtype)
    kernel = _take if source.ndim == 1 else take_rows
    parallel_map(lambda lo, hi: kernel(source, index, out, lo, hi), index.shape[0])
    return out


def scatter(store, at, values):
    """``store[:, :, at] = values`` (``scatter_columns``), on all cores."""
    if not ENABLED:
        store[:, :, at] = values
        return
    parallel_map(lambda lo, hi: scatter_columns(store, at, values, lo, hi), at.shape[0])


@_jit
def oldest_links(epoch, dead, recv, emit, same, now, stale, lo, hi):
    """``subsurface._turnover`` for links [lo, hi)."""
    for i in range(lo, hi):
        if epoch[i] == 0 and not dead[i]:
            if same[recv[i]] and same[emit[i]]:
                epoch[i] = now
            else:
                stale[i] = True


@_jit
def stale_links(score, dead, limit, out, lo, hi):
    """``out[lo:hi] = ~dead & (score > limit)`` over [lo, hi)."""
    for i in range(lo, hi):
        out[i] = score[i] > limit and not dead[i]


@_jit
def scatter_columns(store, at, values, lo, hi):
    """``store[:, :, at[lo:hi]] = values[:, :, lo:hi]`` for ``store`` (c, 3,
    k) and ``values`` (c, 3, j), ``at`` ascending: row by row, so that the
    writes of a pass go up one row (a pose's scatters, measured: 11-13 ms
    row by row, 31-32 link by link, whose 21 rows are written at once, 50 by
    numpy)."""
    for q in range(store.shape[0]):
        for ch in range(3):
            row, source = store[q, ch], values[q, ch]
            for i in range(lo, hi):
                row[at[i]] = source[i]


@_jit
def priority(idx, score, recv, emit, kc, cluster_coef, leaf_coef, E_node, B_node, out):
    """``SubsurfaceSolver._priority`` for the links ``idx`` (k,) of one
    part: ``out[j]`` (k,) is ``score[idx[j]]`` times the largest over
    channels of the link's value coefficient times its emitter's E over its
    receiver's B."""
    for j in range(idx.shape[0]):
        i = idx[j]
        r, e = recv[i], emit[i]
        share = 0.0
        for c in range(3):
            coef = cluster_coef[0, c, i] if i < kc else leaf_coef[c, i - kc]
            share = max(share, abs(coef) * E_node[e, c] / B_node[r, c])
        out[j] = score[i] * share


@_jit
def _shape_change(corners, at_now, hist, at_then, now, a, then, ta):
    """``links._corner_change`` for one near link: the largest change of its
    emitter corners' distances and heights from the receiver, and of its
    edges; the corners ``corners[:, at_now]`` now and ``hist[:, at_then]``
    then, the receiver's components ``now[:, a]`` and ``then[:, ta]``, in
    scalars (``_rigid``)."""
    F = np.float64
    x0, x1, x2, n0, n1, n2 = F(now[0, a]), F(now[1, a]), F(now[2, a]), F(now[3, a]), F(now[4, a]), F(now[5, a])
    y0, y1, y2, m0, m1, m2 = F(then[0, ta]), F(then[1, ta]), F(then[2, ta]), F(then[3, ta]), F(then[4, ta]), \
        F(then[5, ta])
    p00, p01, p02 = corners[0, at_now] - x0, corners[1, at_now] - x1, corners[2, at_now] - x2
    p10, p11, p12 = corners[3, at_now] - x0, corners[4, at_now] - x1, corners[5, at_now] - x2
    p20, p21, p22 = corners[6, at_now] - x0, corners[7, at_now] - x1, corners[8, at_now] - x2
    q00, q01, q02 = hist[0, at_then] - y0, hist[1, at_then] - y1, hist[2, at_then] - y2
    q10, q11, q12 = hist[3, at_then] - y0, hist[4, at_then] - y1, hist[5, at_then] - y2
    q20, q21, q22 = hist[6, at_then] - y0, hist[7, at_then] - y1, hist[8, at_then] - y2
    worst = 0.0
    for j in range(3):
        # Corner j and the next one, now (a, b) and then (c, e).
        if j == 0:
            a0, a1, a2, b0, b1, b2, c0, c1, c2, e0, e1, e2 = p00, p01, p02, p10, p11, p12, q00, q01, q02, q10, q11, q12
        elif j == 1:
            a0, a1, a2, b0, b1, b2, c0, c1, c2, e0, e1, e2 = p10, p11, p12, p20, p21, p22, q10, q11, q12, q20, q21, q22
        else:
            a0, a1, a2, b0, b1, b2, c0, c1, c2, e0, e1, e2 = p20, p21, p22, p00, p01, p02, q20, q21, q22, q00, q01, q02
        d1 = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        d0 = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        g1 = math.sqrt((b0 - a0) ** 2 + (b1 - a1) ** 2 + (b2 - a2) ** 2)
        g0 = math.sqrt((e0 - c0) ** 2 + (e1 - c1) ** 2 + (e2 - c2) ** 2)
        h1 = n0 * a0 + n1 * a1 + n2 * a2
        h0 = m0 * c0 + m1 * c1 + m2 * c2
        worst = max(worst, abs(d1 - d0), abs(g1 - g0), abs(h1 - h0))
    return worst


@_jit
def _rigid_bound(delta, nu, d, radius_r, radius_e, z_r, z_v, sigma, near):
    """``rigid.rigid_bound`` for one link."""
    scale = max(d, radius_r + radius_e + z_r)
    w = 2.0 * delta * (1.0 + nu)
    m = 4.0 * delta + z_v * (2.0 * (nu * (d + 2.0 * delta) + w) / scale + 2.0 * nu + nu * nu)
    if near:
        m += max(2.0 * delta, nu * (d + radius_e + 3.0 * delta) + w)
    return (3.0 / scale + sigma) * m


@_jit
def _rigid(x0, x1, x2, m0, m1, m2, y0, y1, y2, n0, n1, n2):
    """What a rigid motion of two nodes keeps, in double precision: their
    distance, each normal against their offset and the normals against each
    other, from their centroids x, y and normals m, n. Scalars, not rows
    copied into arrays: with ``_shape_change``'s, 108.5 against 97.1 ms of
    staleness on one thread for a Suzanne pose."""
    F = np.float64
    x0, x1, x2, m0, m1, m2, y0, y1, y2, n0, n1, n2 = F(x0), F(x1), F(x2), F(m0), F(m1), F(m2), F(y0), F(y1), F(y2), \
        F(n0), F(n1), F(n2)
    d0, d1, d2 = x0 - y0, x1 - y1, x2 - y2
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), m0 * d0 + m1 * d1 + m2 * d2, n0 * d0 + n1 * d1 + n2 * d2, \
        m0 * n0 + m1 * n1 + m2 * n2


# fmt: off
@_jit
def staleness(reach, motion, radius, centroid, r, e, epoch, position, first, near_from, now, then, corners,
              hist_corners, body, slack, whole, z_r, z_v, sigma, limit, exact, out, dead, stale):
# fmt: on
    """``links.link_staleness``: ``links.staleness`` of each link, and for
    links that it finds stale, ``links.relative_staleness`` instead (near
    links: those at positions ``position[i]`` in their ``Links``, or
    ``first + i`` if ``position`` is empty, from ``near_from`` on). ``reach``
    (n,): each node's largest motion over the history's rows times the
    kernel's largest log-derivative; ``now`` (7, n), ``then`` (7, rows n):
    node components (``links.components``); ``corners`` (9, L),
    ``hist_corners`` (9, rows L): leaf triangles; ``body`` (rows n) each
    node's rigid body since each row, ``slack`` (G, 2) theirs
    (``rigid.bodies``; both empty: none), whose bound stands in for the
    relative test where it is small enough: first ``whole`` (G, 2), each
    body's for all its far and all its near links (``rigid.body_bound``),
    before the link's ends are read, then the link's own
    (``rigid.rigid_bound``). Unless
    ``exact``, a link whose distance and radii alone make it stale takes
    their part of the relative test as its score (still above ``limit``).
    The scores go into ``out``, or, if ``stale`` is not empty (and
    ``position`` is), whether each live link is stale (``dead[first + i]``
    false, score above ``limit``) into ``stale``. Returns how many links the
    bodies' bound decided."""
    n, L = radius.shape[0], corners.shape[1]
    masked = stale.shape[0] > 0
    decided = 0
    for i in range(r.shape[0]):
        a, b = r[i], e[i]
        score = reach[a] + reach[b]
        row, m = np.int64(0), 0.0
        if score > limit:
            row = np.int64(epoch[i])
            m = motion[row, a] + motion[row, b]
            score = (3.0 / (radius[a] + radius[b] + z_r) + sigma) * m
        if score > limit:
            at = position[i] if position.shape[0] else first + i
            near = at >= near_from
            g = -1
            if body.shape[0]:
                g = body[row * n + a]
                if g < 0 or g != body[row * n + b]:
                    g = -1
            if g >= 0 and whole[g, 1 if near else 0] <= limit:
                score = whole[g, 1 if near else 0]
                decided += 1
            else:
                d = math.sqrt((centroid[a, 0] - centroid[b, 0]) ** 2 + (centroid[a, 1] - centroid[b, 1]) ** 2
                              + (centroid[a, 2] - centroid[b, 2]) ** 2)
                score = (3.0 / max(d, radius[a] + radius[b] + z_r) + sigma) * m
                if score > limit and g >= 0:
                    score = _rigid_bound(slack[g, 0], slack[g, 1], d, radius[a], radius[b], z_r, z_v, sigma, near)
                    decided += score <= limit
                if score > limit:
                    ta, tb = row * n + a, row * n + b
                    dist1, pa1, pb1, nn1 = _rigid(now[0, a], now[1, a], now[2, a], now[3, a], now[4, a], now[5, a],
                                                  now[0, b], now[1, b], now[2, b], now[3, b], now[4, b], now[5, b])
                    dist0, pa0, pb0, nn0 = _rigid(then[0, ta], then[1, ta], then[2, ta], then[3, ta], then[4, ta],
                                                  then[5, ta], then[0, tb], then[1, tb], then[2, tb], then[3, tb],
                                                  then[4, tb], then[5, tb])  # fmt: skip
                    ra1, rb1 = np.float64(now[6, a]), np.float64(now[6, b])
                    ra0, rb0 = np.float64(then[6, ta]), np.float64(then[6, tb])
                    scale = max(dist1, ra1 + rb1 + z_r)
                    m = abs(dist1 - dist0) + abs(ra1 - ra0) + abs(rb1 - rb0)
                    score = (3.0 / scale + sigma) * m
                    if exact or score <= limit:
                        m += z_v * ((abs(pa1 - pa0) + abs(pb1 - pb0)) / scale + abs(nn1 - nn0))
                        if near:
                            m += _shape_change(corners, b, hist_corners, row * L + b, now, a, then, ta)
                        score = (3.0 / scale + sigma) * m
        if masked:
            stale[i] = score > limit and not dead[first + i]
        else:
            out[i] = score
    return decided


@_jit
def leaf_sums(tri, degenerate, first, last, sums, leaf):
    """Per leaf t in [first, last) of tri (L, 3, 3) (tree order), the sums
    ``sum_up`` adds over nodes, as ``sums[t]`` (16,): area a, a times the
    centroid c (3), the area vector (3), a (M / 12 + c c^T) with M the
    corners' scatter (6: xx, yy, zz, xy, xz, yz) and c (3); and in the
    columns ``leaf[:, t]`` (8,) what ``node_geometry`` reads per leaf of a
    node: c (3), the farthest corner from c, the unit normal (3), and 1 if
    the leaf's area exceeds ``degenerate`` times that distance squared and
    it has a normal (0 otherwise)."""
    for t in range(first, last):
        u0, u1, u2 = tri[t, 1, 0] - tri[t, 0, 0], tri[t, 1, 1] - tri[t, 0, 1], tri[t, 1, 2] - tri[t, 0, 2]
        v0, v1, v2 = tri[t, 2, 0] - tri[t, 0, 0], tri[t, 2, 1] - tri[t, 0, 1], tri[t, 2, 2] - tri[t, 0, 2]
        x0, x1, x2 = 0.5 * (u1 * v2 - u2 * v1), 0.5 * (u2 * v0 - u0 * v2), 0.5 * (u0 * v1 - u1 * v0)
        a = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        c0 = (tri[t, 0, 0] + tri[t, 1, 0] + tri[t, 2, 0]) / 3.0
        c1 = (tri[t, 0, 1] + tri[t, 1, 1] + tri[t, 2, 1]) / 3.0
        c2 = (tri[t, 0, 2] + tri[t, 1, 2] + tri[t, 2, 2]) / 3.0
        m0 = m1 = m2 = m3 = m4 = m5 = far = 0.0
        for j in range(3):
            d0, d1, d2 = tri[t, j, 0] - c0, tri[t, j, 1] - c1, tri[t, j, 2] - c2
            m0 += d0 * d0
            m1 += d1 * d1
            m2 += d2 * d2
            m3 += d0 * d1
            m4 += d0 * d2
            m5 += d1 * d2
            far = max(far, d0 * d0 + d1 * d1 + d2 * d2)
        own = math.sqrt(far)
        row = sums[t]
        row[0], row[1], row[2], row[3] = a, a * c0, a * c1, a * c2
        row[4], row[5], row[6] = x0, x1, x2
        row[7], row[8], row[9] = a * (m0 / 12.0 + c0 * c0), a * (m1 / 12.0 + c1 * c1), a * (m2 / 12.0 + c2 * c2)
        row[10], row[11], row[12] = a * (m3 / 12.0 + c0 * c1), a * (m4 / 12.0 + c0 * c2), a * (m5 / 12.0 + c1 * c2)
        row[13], row[14], row[15] = c0, c1, c2
        leaf[0, t], leaf[1, t], leaf[2, t], leaf[3, t] = c0, c1, c2, own
        sized = a > degenerate * own * own and a > 0.0
        leaf[4, t] = x0 / a if sized else 0.0
        leaf[5, t] = x1 / a if sized else 0.0
        leaf[6, t] = x2 / a if sized else 0.0
        leaf[7, t] = 1.0 if sized else 0.0


@_jit
def component_rows(centroid, normal, radius, out, lo, hi):
    """``hierarchy.NodeGeometry.components`` for nodes [lo, hi): centroid,
    normal and radius as the rows of ``out`` (7, n), of its dtype."""
    for i in range(lo, hi):
        for c in range(3):
            out[c, i] = centroid[i, c]
            out[3 + c, i] = normal[i, c]
        out[6, i] = radius[i]


@_jit
def far_rows(centroid, normal, area, second, t64, t32, lo, hi):
    """``hierarchy.NodeGeometry.far_table`` for nodes [lo, hi): the centroid
    in ``t64`` (n, 8) columns 0-2; the normal, area and second moment in
    ``t32`` (n, 16) (the same memory) columns 6-8, 9 and 10-15."""
    for i in range(lo, hi):
        for c in range(3):
            t64[i, c] = centroid[i, c]
            t32[i, 6 + c] = normal[i, c]
        t32[i, 9] = area[i]
        for c in range(6):
            t32[i, 10 + c] = second[i, c]


@_jit
def oracle_rows(centroid, radius, area, is_leaf, spread, out, lo, hi):
    """``links._Single.table`` for nodes [lo, hi) into ``out`` (n, 8)
    float32: centroid, radius, area, leaf flag, normal spread."""
    for i in range(lo, hi):
        for c in range(3):
            out[i, c] = centroid[i, c]
        out[i, 3], out[i, 4], out[i, 5], out[i, 6] = radius[i], area[i], is_leaf[i], spread[i]


@_jit
def sum_up(sums, child_ptr, children, n_leaves):
    """Each internal node's ``sums`` row as the sum of its children's
    (children come before their parent in node order)."""
    for n in range(n_leaves, sums.shape[0]):
        sums[n] = 0.0
        for k in range(child_ptr[n], child_ptr[n + 1]):
            sums[n] += sums[children[k]]


@_jit
def node_geometry(sums, leaf, leaf_lo, leaf_hi, first, last, area, centroid, normal, flatness, radius, second,
                  spread):
    """``hierarchy.node_geometry`` for nodes [first, last) from their
    ``sums`` (``sum_up``) and the leaves' columns ``leaf`` (``leaf_sums``):
    the radius is the farthest leaf corner from the centroid (exact for a
    leaf; for a cluster over its leaves: centroid distance plus the leaf's
    own), and the normal spread the farthest leaf normal from the node's,
    over the sized leaves. The loop over a cluster's leaves reads contiguous
    columns, with no division and one square root a leaf (the spread's at
    the end): the kernel took 8.7 against 14.5 ms on one thread at 32K
    when it read each leaf's sums."""
    L = leaf.shape[1]
    lc0, lc1, lc2, own, ln0, ln1, ln2, keep = leaf[0], leaf[1], leaf[2], leaf[3], leaf[4], leaf[5], leaf[6], leaf[7]
    for n in range(first, last):
        row = sums[n]
        A = row[0]
        lo, hi = leaf_lo[n], leaf_hi[n]
        area[n] = A
        for j in range(3):
            centroid[n, j] = row[1 + j] / A if A > 0 else row[13 + j] / (hi - lo)
        nlen = math.sqrt(row[4] ** 2 + row[5] ** 2 + row[6] ** 2)
        for j in range(3):
            normal[n, j] = row[4 + j] / nlen if nlen > 0 else 0.0
        flatness[n] = nlen / A if A > 0 else 0.0
        g0, g1, g2 = centroid[n, 0], centroid[n, 1], centroid[n, 2]
        if A > 0:
            second[n, 0] = row[7] / A - g0 * g0
            second[n, 1] = row[8] / A - g1 * g1
            second[n, 2] = row[9] / A - g2 * g2
            second[n, 3] = row[10] / A - g0 * g1
            second[n, 4] = row[11] / A - g0 * g2
            second[n, 5] = row[12] / A - g1 * g2
        else:
            second[n, :] = 0.0
        if n < L:
            radius[n] = own[n]
            spread[n] = 0.0
        else:
            k0, k1, k2 = normal[n, 0], normal[n, 1], normal[n, 2]
            far = turn2 = 0.0
            for t in range(lo, hi):
                far = max(far, math.sqrt((lc0[t] - g0) ** 2 + (lc1[t] - g1) ** 2 + (lc2[t] - g2) ** 2) + own[t])
                turn2 = max(turn2, keep[t] * ((ln0[t] - k0) ** 2 + (ln1[t] - k1) ** 2 + (ln2[t] - k2) ** 2))
            radius[n] = far
            spread[n] = math.sqrt(turn2)


@_jit_exact
def take_rows(source, index, out, first, last):
    """``out[first:last] = source[index[first:last]]`` for rows (n, c)."""
    for i in range(first, last):
        k = index[i]
        for c in range(source.shape[1]):
            out[i, c] = source[k, c]


@_jit_exact
def face_geometry(v, faces, degenerate_area, area, centroid, normal, degenerate, first, last):
    """``mesh.face_geometry`` for triangles [first, last): the same
    operations in the same order."""
    for t in range(first, last):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        abx, aby, abz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        acx, acy, acz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
        bcx, bcy, bcz = v[c, 0] - v[b, 0], v[c, 1] - v[b, 1], v[c, 2] - v[b, 2]
        nx, ny, nz = aby * acz - abz * acy, abz * acx - abx * acz, abx * acy - aby * acx
        area2 = math.sqrt(nx * nx + ny * ny + nz * nz)
        edge2 = max(max(abx * abx + aby * aby + abz * abz, acx * acx + acy * acy + acz * acz),
                    bcx * bcx + bcy * bcy + bcz * bcz)  # fmt: skip
        bad = not area2 > degenerate_area * edge2
        degenerate[t] = bad
        area[t] = 0.5 * area2
        if bad:
            normal[t, 0], normal[t, 1], normal[t, 2] = 0.0, 0.0, 0.0
        else:
            normal[t, 0], normal[t, 1], normal[t, 2] = nx / area2, ny / area2, nz / area2
        for k in range(3):
            centroid[t, k] = (v[a, k] + v[b, k] + v[c, k]) / 3.0


@_jit_exact
def face_frames(v, faces, degenerate_area, centroid, normal, live, first, last):
    """``irradiance._face_frames`` for triangles [first, last) over vertices
    ``v``: centroids and unit normals (F, 3), and whether each has a usable
    normal."""
    for t in range(first, last):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        e1x, e1y, e1z = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        e2x, e2y, e2z = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        area2 = math.sqrt(nx * nx + ny * ny + nz * nz)
        scale = max(e1x * e1x + e1y * e1y + e1z * e1z, e2x * e2x + e2y * e2y + e2z * e2z)
        live[t] = area2 > degenerate_area * scale
        inv = 1.0 / area2 if live[t] else 1.0
        normal[t, 0], normal[t, 1], normal[t, 2] = nx * inv, ny * inv, nz * inv
        for k in range(3):
            centroid[t, k] = (v[a, k] + v[b, k] + v[c, k]) / 3.0


@_jit_exact
def _transmittance(eta, cos_theta):
    """``fresnel.F_t`` for one cosine; 1 when ``eta`` is 0 (no boundary)."""
    if eta == 0.0:
        return 1.0
    cos_i = min(max(cos_theta, 0.0), 1.0)
    cos_t = math.sqrt(max(1.0 - (1.0 - cos_i * cos_i) / (eta * eta), 0.0))
    den_s, den_p = cos_i + eta * cos_t, eta * cos_i + cos_t
    r_s = (cos_i - eta * cos_t) / den_s if den_s > 0.0 else 1.0
    r_p = (eta * cos_i - cos_t) / den_p if den_p > 0.0 else 1.0
    return 1.0 - 0.5 * (r_s * r_s + r_p * r_p)


# fmt: off
@_jit_exact
def point_scale(points, normals, position, radius2, soft, spot, direction, cos_half, width, eta, out, first,
                last):
# fmt: on
    """``irradiance.point_irradiance`` without the colour, for points
    [first, last): ``out`` (m,) E per unit intensity (``radius2`` the
    light's radius squared, ``spot`` whether a cone with ``cos_half`` and
    blend ``width``; ``eta`` 0 for no Fresnel factor)."""
    for i in range(first, last):
        x, y, z = position[0] - points[i, 0], position[1] - points[i, 1], position[2] - points[i, 2]
        d2 = x * x + y * y + z * z
        inv_d = 1.0 / math.sqrt(max(d2, 1e-300))
        cos_theta = (x * normals[i, 0] + y * normals[i, 1] + z * normals[i, 2]) * inv_d
        falloff = 1.0 / (d2 + radius2) if soft else 1.0 / max(d2, 1e-300)
        scale = max(cos_theta, 0.0) * falloff
        if spot:
            cos_axis = -(x * direction[0] + y * direction[1] + z * direction[2]) * inv_d
            if width > 0.0:
                u = min(max((cos_axis - cos_half) / width, 0.0), 1.0)
                scale *= u * u * (3.0 - 2.0 * u)
            elif not cos_axis > cos_half:
                scale = 0.0
        out[i] = scale * _transmittance(eta, cos_theta) if scale > 0.0 else 0.0


@_jit_exact
def light_sum(scales, colors, out, first, last):
    """``irradiance.face_irradiance``'s E for faces [first, last): ``out``
    (m, 3) the sum over lights of ``scales`` (L, m) times ``colors`` (L, 3)
    (numpy's ``scales.T @ colors`` took 0.4-0.7 ms at 63K faces)."""
    for i in range(first, last):
        r = g = b = 0.0
        for k in range(scales.shape[0]):
            w = scales[k, i]
            r += w * colors[k, 0]
            g += w * colors[k, 1]
            b += w * colors[k, 2]
        out[i, 0], out[i, 1], out[i, 2] = r, g, b


@_jit_exact
def rasterize_depth(x, y, q, faces, res, perspective, buf, first, last):
    """``irradiance._rasterize_depth`` of triangles [first, last) into
    ``buf`` (res * res,) float32, +inf where nothing covers: per triangle,
    the texels of its bounding box whose centres it covers, and the texel
    under its centroid."""
    for t in range(first, last):
        i0, i1, i2 = faces[t, 0], faces[t, 1], faces[t, 2]
        x0, x1, x2 = x[i0], x[i1], x[i2]
        y0, y1, y2 = y[i0], y[i1], y[i2]
        q0, q1, q2 = q[i0], q[i1], q[i2]
        det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        lo_x = int(min(max(math.ceil(min(x0, x1, x2) - 0.5), 0), res))
        lo_y = int(min(max(math.ceil(min(y0, y1, y2) - 0.5), 0), res))
        hi_x = int(min(max(math.floor(max(x0, x1, x2) - 0.5), -1), res - 1))
        hi_y = int(min(max(math.floor(max(y0, y1, y2) - 0.5), -1), res - 1))
        # Most triangles of a fine mesh cover no texel centre: only their centroid's texel.
        if abs(det) > 1e-12 and lo_x <= hi_x and lo_y <= hi_y:
            inv = 1.0 / det
            A1, B1 = (y2 - y0) * inv, (x0 - x2) * inv
            A2, B2 = (y0 - y1) * inv, (x1 - x0) * inv
            C1, C2 = -(A1 * x0 + B1 * y0), -(A2 * x0 + B2 * y0)
            dq1, dq2 = q1 - q0, q2 - q0
            Aq, Bq, Cq = A1 * dq1 + A2 * dq2, B1 * dq1 + B2 * dq2, q0 + C1 * dq1 + C2 * dq2
            for iy in range(lo_y, hi_y + 1):
                py = iy + 0.5
                for ix in range(lo_x, hi_x + 1):
                    px = ix + 0.5
                    l1 = A1 * px + B1 * py + C1
                    l2 = A2 * px + B2 * py + C2
                    if l1 >= -1e-6 and l2 >= -1e-6 and l1 + l2 <= 1.0 + 1e-6:
                        value = Aq * px + Bq * py + Cq
                        depth = 1.0 / value if perspective else value
                        k = iy * res + ix
                        if depth < buf[k]:
                            buf[k] = depth
        cx = math.floor((x0 + x1 + x2) / 3.0)
        cy = math.floor((y0 + y1 + y2) / 3.0)
        if 0 <= cx < res and 0 <= cy < res:
            centre = (q0 + q1 + q2) / 3.0
            depth = 1.0 / centre if perspective else centre
            k = int(cy) * res + int(cx)
            if depth < buf[k]:
                buf[k] = depth
    return buf


@_jit_exact
def project_perspective(vertices, eye, R, tan_half, near, res, x, y, q, behind, first, last):
    """``irradiance._perspective_visibility``'s projection of vertices
    [first, last) into a map looking from ``eye`` (3,) along ``R[2]`` (rows
    right, up, forward): texel coordinates ``x``, ``y`` and ``q`` = 1 / depth
    (float32), depths clamped to ``near``; ``behind[0]`` counts the vertices
    not beyond ``near`` (each piece of a parallel call its own)."""
    half = 0.5 * res
    count = 0
    for i in range(first, last):
        p0, p1, p2 = vertices[i, 0] - eye[0], vertices[i, 1] - eye[1], vertices[i, 2] - eye[2]
        rx = R[0, 0] * p0 + R[0, 1] * p1 + R[0, 2] * p2
        ry = R[1, 0] * p0 + R[1, 1] * p1 + R[1, 2] * p2
        rz = R[2, 0] * p0 + R[2, 1] * p1 + R[2, 2] * p2
        if not rz > near:
            count += 1
            rz = near
        scale = half / (tan_half * rz)
        x[i], y[i], q[i] = rx * scale + half, ry * scale + half, 1.0 / rz
    behind[0] += count


# fmt: off
@_jit_exact
def shadow_visibility(points, normals, R, perspective, tan_half, origin, texel, near, depth, res, normal_offset,
                      depth_bias, pcf, max_slope, out, first, last):
# fmt: on
    """``irradiance._lookup`` of points [first, last) and the projection
    before it: ``R`` (3, 3) rows (right, up, forward) of the map's frame;
    perspective maps take ``points`` relative to the light, ``tan_half`` and
    ``near``; orthographic ones ``origin`` (2,) and ``texel``. ``depth``
    (res * res,) float32; ``out`` (m,) the lit fraction of the PCF taps."""
    taps = (2 * pcf + 1) ** 2
    for i in range(first, last):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        rx, ry, rz = (R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz, R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz,
                      R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz)  # fmt: skip
        mx, my, mz = (R[0, 0] * nx + R[0, 1] * ny + R[0, 2] * nz, R[1, 0] * nx + R[1, 1] * ny + R[1, 2] * nz,
                      R[2, 0] * nx + R[2, 1] * ny + R[2, 2] * nz)  # fmt: skip
        if perspective:
            d = math.sqrt(px * px + py * py + pz * pz)
            t = 2.0 * tan_half * d / res
            vx, vy, vz = rx + normal_offset * t * mx, ry + normal_offset * t * my, rz + normal_offset * t * mz
            z = max(vz, near)
            u = 0.5 * res * (vx / (tan_half * z) + 1.0)
            v = 0.5 * res * (vy / (tan_half * z) + 1.0)
            cos_theta = -(px * nx + py * ny + pz * nz) / max(d, 1e-300)
        else:
            t = texel
            vx, vy, z = rx + normal_offset * t * mx, ry + normal_offset * t * my, rz + normal_offset * t * mz
            u, v = (vx - origin[0]) / t, (vy - origin[1]) / t
            cos_theta = -mz
        c = min(max(cos_theta, 1e-6), 1.0)
        threshold = z - t * (depth_bias + (pcf + 1.0) * min(math.sqrt(1.0 - c * c) / c, max_slope))
        # Off-map (or not finite) coordinates clamp to the edge, as np.clip does.
        if not u > -1e9:
            u = -1e9
        if not u < 1e9:
            u = 1e9
        if not v > -1e9:
            v = -1e9
        if not v < 1e9:
            v = 1e9
        i0, j0 = math.floor(u), math.floor(v)
        lit = 0
        for dj in range(-pcf, pcf + 1):
            row = min(max(j0 + dj, 0), res - 1) * res
            for di in range(-pcf, pcf + 1):
                if depth[row + min(max(i0 + di, 0), res - 1)] >= threshold:
                    lit += 1
        out[i] = lit / taps


@_jit
def _pair_frame(src, i, j, pick):
    """The sine between a and b's vector (0 where it is not defined) and
    the rows (a, b, a x b) of a frame, as ten float64 scalars: a along node
    i's normal, b from the offset to node j's centroid (``pick`` 0) or node
    j's normal (1) less its part along a; ``src`` (7, m) node components."""
    F = np.float64
    ax, ay, az = src[3, i], src[4, i], src[5, i]
    na = math.sqrt(ax * ax + ay * ay + az * az)
    if pick == 0:
        vx, vy, vz = src[0, j] - src[0, i], src[1, j] - src[1, i], src[2, j] - src[2, i]
    else:
        vx, vy, vz = src[3, j], src[4, j], src[5, j]
    nv = math.sqrt(vx * vx + vy * vy + vz * vz)
    if not (na > 0.0 and nv > 0.0):
        return F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0)
    ax, ay, az = ax / na, ay / na, az / na
    t = vx * ax + vy * ay + vz * az
    bx, by, bz = vx - t * ax, vy - t * ay, vz - t * az
    nb = math.sqrt(bx * bx + by * by + bz * bz)
    if not nb > 0.0:
        return F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0)
    bx, by, bz = bx / nb, by / nb, bz / nb
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    return F(nb / nv), F(ax), F(ay), F(az), F(bx), F(by), F(bz), F(cx), F(cy), F(cz)


# fmt: off
@_jit
def turn_gradients(r, e, dead, moved, now, then, min_sine, body, rotation, stale, coef, bad, first, last):
# fmt: on
    """``links.turn_gradients`` for cluster-receiver links [first, last):
    the position and normal gradients in ``coef`` (7, 3, k) of live links
    with a ``moved`` end turn by the rotation Q = F1^T F0 from their pair
    frame (``_pair_frame``) in ``then`` (7, n) to that in ``now`` (7, n),
    or, for links within one rigid body of ``body`` (n,) (empty: none), by
    the body's ``rotation`` (G, 3, 3); ``bad[i]`` where the frame is not
    defined well enough (sine below ``min_sine``) to turn them. Links
    ``stale`` (empty: none) are left. Frames and rotation in scalars, not
    small arrays (which stay in memory)."""
    F = np.float64
    scored = stale.shape[0] > 0
    for i in range(first, last):
        bad[i] = False
        a, b = r[i], e[i]
        if dead[i] or not (moved[a] or moved[b]) or (scored and stale[i]):
            continue
        g = body[a] if body.shape[0] else -1
        if g >= 0 and g == body[b]:
            q00, q01, q02 = rotation[g, 0, 0], rotation[g, 0, 1], rotation[g, 0, 2]
            q10, q11, q12 = rotation[g, 1, 0], rotation[g, 1, 1], rotation[g, 1, 2]
            q20, q21, q22 = rotation[g, 2, 0], rotation[g, 2, 1], rotation[g, 2, 2]
        else:
            pick = 0
            s0, a0, a1, a2, b0, b1, b2, c0, c1, c2 = _pair_frame(then, a, b, 0)
            if not s0 >= min_sine:
                pick = 1
                s0, a0, a1, a2, b0, b1, b2, c0, c1, c2 = _pair_frame(then, a, b, 1)
                if s0 < min_sine:
                    bad[i] = True
                    continue
            s1, x0, x1, x2, y0, y1, y2, w0, w1, w2 = _pair_frame(now, a, b, pick)
            if s1 < min_sine:
                bad[i] = True
                continue
            q00, q01, q02 = x0 * a0 + y0 * b0 + w0 * c0, x0 * a1 + y0 * b1 + w0 * c1, x0 * a2 + y0 * b2 + w0 * c2
            q10, q11, q12 = x1 * a0 + y1 * b0 + w1 * c0, x1 * a1 + y1 * b1 + w1 * c1, x1 * a2 + y1 * b2 + w1 * c2
            q20, q21, q22 = x2 * a0 + y2 * b0 + w2 * c0, x2 * a1 + y2 * b1 + w2 * c1, x2 * a2 + y2 * b2 + w2 * c2
        for ch in range(3):
            for block in (1, 4):
                g0, g1, g2 = F(coef[block, ch, i]), F(coef[block + 1, ch, i]), F(coef[block + 2, ch, i])
                coef[block, ch, i] = q00 * g0 + q01 * g1 + q02 * g2
                coef[block + 1, ch, i] = q10 * g0 + q11 * g1 + q12 * g2
                coef[block + 2, ch, i] = q20 * g0 + q21 * g1 + q22 * g2


@_jit
def _largest_eigenvector(A, V):
    """Unit eigenvector (4,) of the largest eigenvalue of the symmetric
    ``A`` (4, 4), by cyclic Jacobi rotations (``A`` and the work array ``V``
    (4, 4) overwritten)."""
    for i in range(4):
        for j in range(4):
            V[i, j] = 1.0 if i == j else 0.0
    for _ in range(50):
        off, diag = 0.0, 0.0
        for i in range(4):
            diag += A[i, i] * A[i, i]
            for j in range(i + 1, 4):
                off += A[i, j] * A[i, j]
        if off <= 1e-24 * diag:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                if A[p, q] == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * A[p, q])
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(4):
                    akp, akq = A[k, p], A[k, q]
                    A[k, p], A[k, q] = c * akp - s * akq, s * akp + c * akq
                for k in range(4):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k], A[q, k] = c * apk - s * aqk, s * apk + c * aqk
                for k in range(4):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p], V[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    best = 0
    for i in range(1, 4):
        if A[i, i] > A[best, best]:
            best = i
    return V[0, best], V[1, best], V[2, best], V[3, best]


@_jit
def _rigid_fit(S, lo, hi, A, V, R, t):
    """Best rigid fit q = R p + t (into ``R`` (3, 3), ``t`` (3,)) of leaves
    [lo, hi)'s corners, from prefix sums ``S`` (L + 1, 15) of their sums of
    p, of q and of p q^T, by Horn's quaternion method (``A``, ``V`` (4, 4)
    work)."""
    k = 3.0 * (hi - lo)
    pm0, pm1, pm2 = (S[hi, 0] - S[lo, 0]) / k, (S[hi, 1] - S[lo, 1]) / k, (S[hi, 2] - S[lo, 2]) / k
    qm0, qm1, qm2 = (S[hi, 3] - S[lo, 3]) / k, (S[hi, 4] - S[lo, 4]) / k, (S[hi, 5] - S[lo, 5]) / k
    pm, qm = (pm0, pm1, pm2), (qm0, qm1, qm2)
    M = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            M[i, j] = S[hi, 6 + 3 * i + j] - S[lo, 6 + 3 * i + j] - k * pm[i] * qm[j]
    xx, xy, xz, yx, yy, yz, zx, zy, zz = M[0, 0], M[0, 1], M[0, 2], M[1, 0], M[1, 1], M[1, 2], M[2, 0], M[2, 1], \
        M[2, 2]
    A[0, 0], A[0, 1], A[0, 2], A[0, 3] = xx + yy + zz, yz - zy, zx - xz, xy - yx
    A[1, 1], A[1, 2], A[1, 3] = xx - yy - zz, xy + yx, zx + xz
    A[2, 2], A[2, 3] = -xx + yy - zz, yz + zy
    A[3, 3] = -xx - yy + zz
    for i in range(4):
        for j in range(i):
            A[i, j] = A[j, i]
    w, x, y, z = _largest_eigenvector(A, V)
    R[0, 0], R[0, 1], R[0, 2] = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
    for i in range(3):
        t[i] = qm[i] - R[i, 0] * pm0 - R[i, 1] * pm1 - R[i, 2] * pm2


@_jit
def _stray(R, t, P, Q, origin, leaf):
    """Largest distance of a leaf's corners now (``Q[:, leaf]``) from the
    image under q = R p + t of where they were (``P[:, leaf]``), both (9, L)
    taken about ``origin`` (3,)."""
    worst = 0.0
    for c in range(3):
        p0, p1, p2 = P[3 * c, leaf] - origin[0], P[3 * c + 1, leaf] - origin[1], P[3 * c + 2, leaf] - origin[2]
        dd = 0.0
        for i in range(3):
            dd += (R[i, 0] * p0 + R[i, 1] * p1 + R[i, 2] * p2 + t[i] - (Q[3 * c + i, leaf] - origin[i])) ** 2
        worst = max(worst, math.sqrt(dd))
    return worst


# fmt: off
@_jit
def rigid_bodies(P, Q, then, now, leaf_lo, leaf_hi, child_ptr, children, root, min_leaves, delta, turn, label,
                 slack, fit_R):
# fmt: on
    """``rigid.bodies`` into ``label`` (n,) (filled with -1), ``slack``
    (n, 2) (zeros) and ``fit_R`` (n, 3, 3), returning the number of bodies:
    ``P``, ``Q`` (9, L) corners then and now, ``then``, ``now`` (7, n) node
    components."""
    L, n = P.shape[1], label.shape[0]
    origin = np.zeros(3)
    for j in range(9):
        for l in range(L):
            origin[j % 3] += P[j, l]
    for i in range(3):
        origin[i] /= 3.0 * L
    # Prefix sums over the leaves of their corners' p, q and p q^T, and of
    # the leaves that moved at all.
    S = np.empty((L + 1, 15))
    S[0] = 0.0
    moved = np.zeros(L + 1, dtype=np.int64)
    extent2 = 0.0
    o0, o1, o2 = origin[0], origin[1], origin[2]
    for l in range(L):
        change = 0
        for j in range(9):
            if P[j, l] != Q[j, l]:
                change = 1
        moved[l + 1] = moved[l] + change
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = s10 = s11 = s12 = s13 = s14 = 0.0
        for c in range(3):
            p0, p1, p2 = P[3 * c, l] - o0, P[3 * c + 1, l] - o1, P[3 * c + 2, l] - o2
            q0, q1, q2 = Q[3 * c, l] - o0, Q[3 * c + 1, l] - o1, Q[3 * c + 2, l] - o2
            s0, s1, s2, s3, s4, s5 = s0 + p0, s1 + p1, s2 + p2, s3 + q0, s4 + q1, s5 + q2
            s6, s7, s8 = s6 + p0 * q0, s7 + p0 * q1, s8 + p0 * q2
            s9, s10, s11 = s9 + p1 * q0, s10 + p1 * q1, s11 + p1 * q2
            s12, s13, s14 = s12 + p2 * q0, s13 + p2 * q1, s14 + p2 * q2
            extent2 = max(extent2, p0 * p0 + p1 * p1 + p2 * p2)
        S[l + 1, 0], S[l + 1, 1], S[l + 1, 2] = S[l, 0] + s0, S[l, 1] + s1, S[l, 2] + s2
        S[l + 1, 3], S[l + 1, 4], S[l + 1, 5] = S[l, 3] + s3, S[l, 4] + s4, S[l, 5] + s5
        S[l + 1, 6], S[l + 1, 7], S[l + 1, 8] = S[l, 6] + s6, S[l, 7] + s7, S[l, 8] + s8
        S[l + 1, 9], S[l + 1, 10], S[l + 1, 11] = S[l, 9] + s9, S[l, 10] + s10, S[l, 11] + s11
        S[l + 1, 12], S[l + 1, 13], S[l + 1, 14] = S[l, 12] + s12, S[l, 13] + s13, S[l, 14] + s14
    extent = math.sqrt(extent2)
    A, V = np.empty((4, 4)), np.empty((4, 4))
    fit_t = np.empty((n, 3))
    count = 0
    # Top-down, breadth first (as the numpy code's levels), so that bodies
    # and their first roots come in the same order.
    queue, stack = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    queue[0] = root
    head, tail = 0, 1
    while head < tail:
        node = queue[head]
        head += 1
        lo, hi = leaf_lo[node], leaf_hi[node]
        if hi - lo < min_leaves or moved[hi] == moved[lo]:
            continue
        R, t = fit_R[count], fit_t[count]
        _rigid_fit(S, lo, hi, A, V, R, t)
        worst = 0.0
        for l in range(lo, hi):
            worst = max(worst, _stray(R, t, P, Q, origin, l))
            if worst > delta:
                break
        if worst > delta:
            for j in range(child_ptr[node], child_ptr[node + 1]):
                queue[tail] = children[j]
                tail += 1
            continue
        # A root: of the first body whose fit agrees, or of a new one.
        body = count
        for b in range(count):
            dR, dt = 0.0, 0.0
            for i in range(3):
                dt += (t[i] - fit_t[b, i]) ** 2
                for j in range(3):
                    dR += (R[i, j] - fit_R[b, i, j]) ** 2
            if math.sqrt(dR) * extent + math.sqrt(dt) <= delta:
                body = b
                break
        if body == count:
            count += 1
        # Its subtree's nodes, and their slack against the body's fit.
        R, t = fit_R[body], fit_t[body]
        stack[0] = node
        top = 1
        while top > 0:
            top -= 1
            m = stack[top]
            for j in range(child_ptr[m], child_ptr[m + 1]):
                stack[top] = children[j]
                top += 1
            off = abs(np.float64(now[6, m]) - np.float64(then[6, m]))
            dc, dn = 0.0, 0.0
            for i in range(3):
                x0, x1, x2 = then[0, m] - origin[0], then[1, m] - origin[1], then[2, m] - origin[2]
                dc += (now[i, m] - origin[i] - R[i, 0] * x0 - R[i, 1] * x1 - R[i, 2] * x2 - t[i]) ** 2
                dn += (now[3 + i, m] - R[i, 0] * then[3, m] - R[i, 1] * then[4, m] - R[i, 2] * then[5, m]) ** 2
            off = max(off, math.sqrt(dc))
            if m < L:
                off = max(off, _stray(R, t, P, Q, origin, m))
            dn = math.sqrt(dn)
            if off <= delta and dn <= turn:
                label[m] = body
                slack[body, 0] = max(slack[body, 0], off)
                slack[body, 1] = max(slack[body, 1], dn)
    return count
