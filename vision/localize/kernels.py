"""Compiled inner loops of the robust matcher (numba): gated Hamming nearest neighbours, the
solve's projection with its Jacobian, the whole Levenberg-Marquardt pose solve (normal equations
accumulated in one pass, a small Cholesky solve; :func:`lm_pose`), and the consistency
correction's Gaussian pair sums (:func:`residual_pair_sums`).

Why the solve is compiled too: its numpy version was dominated by small-array overhead (~5
evaluations per solve, ~1.7 solves a frame, each evaluation a dozen numpy calls on (N, 2, 6)
arrays); compiled, the bench's solve stage fell from 2.7-3.0 to 1.2 ms a frame (`fbnav bench
vision`, old and new code alternated in one sitting, docs/results.md).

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


@njit(cache=True, nogil=True)
def normal_equations(M, g, up, n, e, h, intr, dist, has_dist, n_par, min_depth, uv_obs,
                     la, lb, lc, H, b, rw, res, ok):
    """Whitened Gauss-Newton normal equations of the pixel residuals, in one pass.

    Projects as :func:`project_points` (same arguments ``M`` .. ``min_depth``), then for each
    point ``i`` with depth above ``min_depth``: residual ``res_i = uv_i - uv_obs_i`` (px),
    whitened ``rw_i = L_i res_i`` with the lower-triangular ``L_i = [[la_i, 0], [lb_i, lc_i]]``
    (``L_i^T L_i`` = the inverse pixel covariance), and the whitened Jacobian rows ``L_i J_i``.
    Fills ``H`` (n_par, n_par) = sum J_w^T J_w, ``b`` (n_par,) = sum J_w^T r_w, ``rw`` and
    ``res`` (N, 2) and ``ok`` (N,) (False, with zero rows, for points at or behind the camera);
    returns the cost sum |r_w|^2. ``n_par`` 0 fills only the residuals.
    """
    N = g.shape[0]
    uv = np.empty((N, 2))
    z = np.empty(N)
    J = np.empty((N, 2, n_par))
    project_points(M, g, up, n, e, h, intr, dist, has_dist, n_par, min_depth, uv, z, J)
    for k in range(n_par):
        b[k] = 0.0
        for m in range(n_par):
            H[k, m] = 0.0
    jw0 = np.empty(n_par)
    jw1 = np.empty(n_par)
    cost = 0.0
    for i in range(N):
        if not z[i] > min_depth:
            ok[i] = False
            res[i, 0] = res[i, 1] = rw[i, 0] = rw[i, 1] = 0.0
            continue
        ok[i] = True
        d0 = uv[i, 0] - uv_obs[i, 0]
        d1 = uv[i, 1] - uv_obs[i, 1]
        res[i, 0], res[i, 1] = d0, d1
        r0 = la[i] * d0
        r1 = lb[i] * d0 + lc[i] * d1
        rw[i, 0], rw[i, 1] = r0, r1
        cost += r0 * r0 + r1 * r1
        for k in range(n_par):
            jw0[k] = la[i] * J[i, 0, k]
            jw1[k] = lb[i] * J[i, 0, k] + lc[i] * J[i, 1, k]
        for k in range(n_par):
            b[k] += jw0[k] * r0 + jw1[k] * r1
            for m in range(k, n_par):
                H[k, m] += jw0[k] * jw0[m] + jw1[k] * jw1[m]
    for k in range(n_par):
        for m in range(k + 1, n_par):
            H[m, k] = H[k, m]
    return cost


@njit(cache=True, nogil=True)
def _mm3(X, Y, out):
    """``out = X @ Y`` for 3×3 arrays (no BLAS inside numba)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = X[i, 0] * Y[0, j] + X[i, 1] * Y[1, j] + X[i, 2] * Y[2, j]


@njit(cache=True, nogil=True)
def pose_matrices(B, yaw, roll, pitch, M):
    """Fill ``M`` (4, 3, 3) of :func:`project_points` for a camera at ``yaw, roll, pitch`` (rad,
    the body's Z-Y-X Euler angles) with ``body_R_cam`` = ``B``: ``cam_R_nav`` = (Rz Ry Rx B)^T,
    then ``dRz Ry Rx B``, ``Rz Ry dRx B``, ``Rz dRy Rx B``."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    c, s = np.cos(yaw), np.sin(yaw)
    Rx = np.array(((1.0, 0.0, 0.0), (0.0, cr, -sr), (0.0, sr, cr)))
    dRx = np.array(((0.0, 0.0, 0.0), (0.0, -sr, -cr), (0.0, cr, -sr)))
    Ry = np.array(((cp, 0.0, sp), (0.0, 1.0, 0.0), (-sp, 0.0, cp)))
    dRy = np.array(((-sp, 0.0, cp), (0.0, 0.0, 0.0), (-cp, 0.0, -sp)))
    Rz = np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
    dRz = np.array(((-s, -c, 0.0), (c, -s, 0.0), (0.0, 0.0, 0.0)))
    T1, T2, A = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    _mm3(Rx, B, T1)
    _mm3(Ry, T1, A)  # A = Ry Rx B
    _mm3(Rz, A, T2)
    for i in range(3):
        for j in range(3):
            M[0, i, j] = T2[j, i]
    _mm3(dRz, A, M[1])
    _mm3(dRx, B, T1)
    _mm3(Ry, T1, T2)
    _mm3(Rz, T2, M[2])
    _mm3(Rx, B, T1)
    _mm3(dRy, T1, T2)
    _mm3(Rz, T2, M[3])


@njit(cache=True, nogil=True)
def _evaluate(B, intr, dist, has_dist, g, up, uv_obs, la, lb, lc, x, a0, prior_w2, full, n_par,
              min_depth, M, H, b, H_px, rw, res, ok):
    """Cost at ``x`` with the attitude priors (``full``); fills the normal equations ``H``,
    ``b`` (priors included) and ``H_px`` (pixels only) and the residual arrays."""
    if full:
        roll, pitch, h = x[3], x[4], x[5]
    else:
        roll, pitch, h = a0[0], a0[1], a0[2]
    pose_matrices(B, x[2], roll, pitch, M)
    cost = normal_equations(M, g, up, x[0], x[1], h, intr, dist, has_dist, n_par, min_depth,
                            uv_obs, la, lb, lc, H_px, b, rw, res, ok)
    for k in range(n_par):
        for m in range(n_par):
            H[k, m] = H_px[k, m]
    if full:
        for k in range(3):
            dx = x[3 + k] - a0[k]
            cost += dx * dx * prior_w2[k]
            if n_par:
                H[3 + k, 3 + k] += prior_w2[k]
                b[3 + k] += prior_w2[k] * dx
    return cost


@njit(cache=True, nogil=True)
def _cholesky_solve(A, rhs, out):
    """Solve ``A out = rhs`` for symmetric positive definite ``A`` (P×P); False if not PD."""
    P = A.shape[0]
    L = np.zeros((P, P))
    for j in range(P):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, P):
            v = A[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
    y = np.empty(P)
    for i in range(P):
        v = rhs[i]
        for k in range(i):
            v -= L[i, k] * y[k]
        y[i] = v / L[i, i]
    for i in range(P - 1, -1, -1):
        v = y[i]
        for k in range(i + 1, P):
            v -= L[k, i] * out[k]
        out[i] = v / L[i, i]
    return np.all(np.isfinite(out))


@njit(cache=True, nogil=True)
def _small_step(step, full, tol_m):
    if full:
        return (abs(step[0]) < tol_m and abs(step[1]) < tol_m and abs(step[5]) < tol_m
                and abs(step[2]) < 0.01 * tol_m and abs(step[3]) < 0.01 * tol_m
                and abs(step[4]) < 0.01 * tol_m)
    return abs(step[0]) < tol_m and abs(step[1]) < tol_m and abs(step[2]) < 0.01 * tol_m


@njit(cache=True, nogil=True)
def lm_pose(B, intr, dist, has_dist, g, up, uv_obs, la, lb, lc, x, a0, prior_w2, full,
            max_iterations, tol_m, min_depth, H_px, rw, res, ok):
    """Levenberg-Marquardt on the whitened pixel residuals, in place on ``x`` (P = 3 or 6).

    The loop of :func:`vision.localize.solve.solve_pose` (which documents it): damping
    ``lam (diag H + 1e-12)``, a step accepted when it does not raise the cost, converged when a
    step is below ``tol_m`` metres and ``tol_m / 100`` radians (taken without re-evaluation) or
    no descent direction is left. On return ``H_px``, ``rw`` and ``ok`` are those of the last
    accepted iterate and ``res`` the raw pixel residuals at the final ``x`` (zero where not
    ``ok``). Returns ``(iterations, converged)``.
    """
    P = x.shape[0]
    N = g.shape[0]
    M = np.zeros((4, 3, 3))
    H, b = np.empty((P, P)), np.empty(P)
    tH, tb, tH_px = np.empty((P, P)), np.empty(P), np.empty((P, P))
    t_rw, t_res, t_ok = np.empty((N, 2)), np.empty((N, 2)), np.empty(N, dtype=np.bool_)
    cost = _evaluate(B, intr, dist, has_dist, g, up, uv_obs, la, lb, lc, x, a0, prior_w2, full,
                     P, min_depth, M, H, b, H_px, rw, res, ok)
    lam = 1e-9
    iterations, converged = 0, False
    damped, step, rhs, xt = np.empty((P, P)), np.zeros(P), np.empty(P), np.empty(P)
    for it in range(1, max_iterations + 1):
        iterations = it
        accepted = False
        for _ in range(12):
            for k in range(P):
                rhs[k] = -b[k]
                for m in range(P):
                    damped[k, m] = H[k, m]
                damped[k, k] += lam * (H[k, k] + 1e-12)
            if not _cholesky_solve(damped, rhs, step):
                lam *= 10.0
                continue
            if _small_step(step, full, tol_m):
                for k in range(P):
                    x[k] += step[k]
                accepted = True
                break
            for k in range(P):
                xt[k] = x[k] + step[k]
            tc = _evaluate(B, intr, dist, has_dist, g, up, uv_obs, la, lb, lc, xt, a0,
                           prior_w2, full, P, min_depth, M, tH, tb, tH_px, t_rw, t_res, t_ok)
            if tc <= cost * (1.0 + 1e-12) + 1e-18:
                x[:] = xt
                cost = tc
                H[:, :], b[:], H_px[:, :] = tH, tb, tH_px
                rw[:, :], ok[:] = t_rw, t_ok
                lam = max(lam * 0.1, 1e-12)
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            converged = True
            break
        if _small_step(step, full, tol_m):
            converged = True
            break
    # raw residuals at the final x (no Jacobian), masked by the last iterate's usable points
    _evaluate(B, intr, dist, has_dist, g, up, uv_obs, la, lb, lc, x, a0, prior_w2, full, 0,
              min_depth, M, tH, tb, tH_px, t_rw, res, t_ok)
    for i in range(N):
        if not ok[i]:
            res[i, 0] = res[i, 1] = 0.0
    return iterations, converged


@njit(cache=True, nogil=True)
def residual_pair_sums(north_sorted, east, res_u, res_v, used, correlation_m, cutoff_m):
    """``(sum rho_ij, sum rho_ij (r_i . r_j), sum rho_ij^2 [both used])`` over pairs ``i < j``
    within ``cutoff_m``, ``rho_ij = exp(-d_ij^2 / (2 L^2))`` of their ground distance (m), ``r``
    the 2-D residuals ``(res_u, res_v)`` (zero where not ``used``); points sorted by north. One
    sweep gives the consistency correction's Gaussian pair sum and
    the residual correlation's sums (:func:`vision.localize.consistency.pair_statistics`;
    :func:`~vision.localize.consistency.effective_fraction` uses only the first)."""
    n = north_sorted.shape[0]
    c2 = cutoff_m * cutoff_m
    k = -0.5 / (correlation_m * correlation_m)
    s_rho = 0.0
    s_rr = 0.0
    s_rho2 = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            dn = north_sorted[j] - north_sorted[i]
            if dn > cutoff_m:
                break
            de = east[j] - east[i]
            d2 = dn * dn + de * de
            if d2 <= c2:
                rho = np.exp(k * d2)
                s_rho += rho
                if used[i] and used[j]:
                    s_rr += rho * (res_u[i] * res_u[j] + res_v[i] * res_v[j])
                    s_rho2 += rho * rho
    return s_rho, s_rr, s_rho2
