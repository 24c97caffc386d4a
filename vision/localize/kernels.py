"""Compiled inner loops of the robust matcher (numba): gated Hamming nearest neighbours and the
solve's projection with its Jacobian.

Why numba (``docs/architecture.md``, dependencies): the matcher's descriptor comparisons are
hundreds of thousands of 256-bit Hamming distances per frame. OpenCV 5.1's pip wheel computes them
at ~14 ns a pair (``cv2.batchDistance`` / ``BFMatcher``, measured on the 2-core VM), numpy's
``bitwise_count`` at ~10 ns (memory-bound temporaries); a numba loop over the 64-bit words with
LLVM's ``ctpop`` over word-major candidate blocks (vectorised: AVX-512 ``VPOPCNTQ`` where
the CPU has it) costs ~1 ns and needs no per-bucket Python call. The
kernels are compiled on first use and cached on disk (``cache=True``: ``__pycache__`` beside
this file, or ``NUMBA_CACHE_DIR``), so only the first process on a machine pays the ~2 s compile.

Semantics are those of the OpenCV calls they replace: for each query the two smallest distances
and the index of the first smallest (candidates visited in increasing index order, a later
candidate replaces the best only when strictly closer), so results are identical.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic
from numpy.typing import NDArray

_BIG = np.int32(1 << 30)


@intrinsic
def _popcount64(typingctx, x):  # noqa: ARG001 (numba signature)
    """Bits set in a uint64 (LLVM ``ctpop``)."""
    sig = types.uint64(types.uint64)

    def codegen(context, builder, signature, args):  # noqa: ARG001
        return builder.ctpop(args[0])

    return sig, codegen


@njit(cache=True, nogil=True)
def _bucket_knn2(q64, t64, te, starts, ends, i_lo, i_hi, e_lo, e_hi, d1, d2, best):
    n_words = q64.shape[1]
    cand = np.empty(t64.shape[0], np.intp)
    # a bucket's candidate descriptors word-major (n_words, n_cand): the distance loop over the
    # candidates is then contiguous and LLVM vectorises it (AVX-512 VPOPCNTQ where the CPU has
    # it: measured ~1 ns a pair against ~3.7 ns row-major)
    soa = np.empty((n_words, t64.shape[0]), np.uint64)
    dist = np.empty(t64.shape[0], np.int32)
    for b in range(starts.shape[0]):
        # candidates of this bucket: train rows i_lo..i_hi (sorted by north) inside its east range
        n_cand = 0
        for j in range(i_lo[b], i_hi[b]):
            if e_lo[b] <= te[j] <= e_hi[b]:
                cand[n_cand] = j
                for w in range(n_words):
                    soa[w, n_cand] = t64[j, w]
                n_cand += 1
        if n_cand < 2:
            continue
        for i in range(starts[b], ends[b]):
            dist[:n_cand] = 0
            for w in range(n_words):
                a = q64[i, w]
                row = soa[w]
                for c in range(n_cand):
                    dist[c] += np.int32(_popcount64(a ^ row[c]))  # type: ignore[call-arg]
            b1 = _BIG
            for c in range(n_cand):
                b1 = min(b1, dist[c])
            bc = 0
            for c in range(n_cand):  # the first candidate at the minimum (OpenCV's choice)
                if dist[c] == b1:
                    bc = c
                    break
            b2 = _BIG
            for c in range(n_cand):
                if c != bc:
                    b2 = min(b2, dist[c])
            d1[i], d2[i], best[i] = b1, b2, cand[bc]


def bucket_knn2_hamming(q_desc: NDArray[np.generic], t_desc: NDArray[np.generic],
                        te: NDArray[np.float64],
                        starts: NDArray[np.intp], ends: NDArray[np.intp], i_lo: NDArray[np.intp],
                        i_hi: NDArray[np.intp], e_lo: NDArray[np.float64], e_hi: NDArray[np.float64],
                        ) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.intp]]:
    """Two nearest Hamming neighbours of each query among its bucket's candidates.

    ``q_desc`` (Nq, 32k) uint8 queries ordered by bucket (bucket ``b`` = rows
    ``starts[b]:ends[b]``); ``t_desc`` (Nt, 32k) uint8 train descriptors sorted by north, ``te``
    their east (m); bucket ``b``'s candidates are train rows ``i_lo[b]:i_hi[b]`` with east in
    ``[e_lo[b], e_hi[b]]``. Returns ``(d1, d2, best)`` per query: the smallest and second
    smallest distance and the train row of the smallest; ``best = -1`` where the bucket had fewer
    than two candidates.
    """
    nq = len(q_desc)
    d1 = np.full(nq, _BIG, np.int32)
    d2 = np.full(nq, _BIG, np.int32)
    best = np.full(nq, -1, np.intp)
    if nq == 0 or len(t_desc) == 0:
        return d1, d2, best
    q64 = np.ascontiguousarray(q_desc).view(np.uint64)
    t64 = np.ascontiguousarray(t_desc).view(np.uint64)
    _bucket_knn2(q64, t64, np.ascontiguousarray(te, np.float64),
                 np.ascontiguousarray(starts, np.intp), np.ascontiguousarray(ends, np.intp),
                 np.ascontiguousarray(i_lo, np.intp), np.ascontiguousarray(i_hi, np.intp),
                 np.ascontiguousarray(e_lo, np.float64), np.ascontiguousarray(e_hi, np.float64),
                 d1, d2, best)
    return d1, d2, best


@njit(cache=True, nogil=True)
def project_points(M, g, up, n, e, h, intr, dist, has_dist, n_par, min_depth, uv, z, J):
    """Pinhole (+ Brown-Conrady) projection of ground points with d/d(parameters).

    ``M`` (4, 3, 3): ``cam_R_nav``, then the matrices ``M[k]`` with ``d p_cam / d parameter =
    d @ M[k]`` (``d`` = ground point minus camera, NED m) for yaw, roll and pitch (the north,
    east and height columns come from ``cam_R_nav``). ``g`` (N, 2) ground north/east, ``up`` (N,)
    ground heights (m); camera at ``(n, e)`` and ``h`` above the reference; ``intr`` = fx, fy,
    cx, cy; ``dist`` = k1, k2, k3, p1, p2. Fills ``uv`` (N, 2), ``z`` (N,) and ``J`` (N, 2,
    n_par) with n_par 0, 3 (north, east, yaw) or 6 (+ roll, pitch, height).
    """
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    k1, k2, k3, p1, p2 = dist[0], dist[1], dist[2], dist[3], dist[4]
    C = M[0]
    dp = np.empty((3, 6))
    for i in range(g.shape[0]):
        d0, d1, d2 = g[i, 0] - n, g[i, 1] - e, h - up[i]
        px = C[0, 0] * d0 + C[0, 1] * d1 + C[0, 2] * d2
        py = C[1, 0] * d0 + C[1, 1] * d1 + C[1, 2] * d2
        pz = C[2, 0] * d0 + C[2, 1] * d1 + C[2, 2] * d2
        z[i] = pz
        iz = 1.0 / (pz if pz > min_depth else min_depth)
        xn, yn = px * iz, py * iz
        if n_par > 0:
            for a in range(3):
                dp[a, 0] = -C[a, 0]
                dp[a, 1] = -C[a, 1]
                dp[a, 2] = d0 * M[1, 0, a] + d1 * M[1, 1, a] + d2 * M[1, 2, a]
                if n_par == 6:
                    dp[a, 3] = d0 * M[2, 0, a] + d1 * M[2, 1, a] + d2 * M[2, 2, a]
                    dp[a, 4] = d0 * M[3, 0, a] + d1 * M[3, 1, a] + d2 * M[3, 2, a]
                    dp[a, 5] = C[a, 2]
        if not has_dist:
            uv[i, 0] = fx * xn + cx
            uv[i, 1] = fy * yn + cy
            for k in range(n_par):
                J[i, 0, k] = fx * (dp[0, k] - xn * dp[2, k]) * iz
                J[i, 1, k] = fy * (dp[1, k] - yn * dp[2, k]) * iz
            continue
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
        uv[i, 0] = fx * xd + cx
        uv[i, 1] = fy * yd + cy
        if n_par == 0:
            continue
        d_radial = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)
        j11 = radial + 2.0 * xn * xn * d_radial + 2.0 * p1 * yn + 6.0 * p2 * xn
        j22 = radial + 2.0 * yn * yn * d_radial + 6.0 * p1 * yn + 2.0 * p2 * xn
        j12 = 2.0 * xn * yn * d_radial + 2.0 * p1 * xn + 2.0 * p2 * yn
        for k in range(n_par):
            dxn = (dp[0, k] - xn * dp[2, k]) * iz
            dyn = (dp[1, k] - yn * dp[2, k]) * iz
            J[i, 0, k] = fx * (j11 * dxn + j12 * dyn)
            J[i, 1, k] = fy * (j12 * dxn + j22 * dyn)
