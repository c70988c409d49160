#!/usr/bin/env python3
"""NumPy/SciPy baseline for the `bench-e3` sweep (issue 6).

The same work as `ilc-sweep run studies/bench-e3.toml`, written the way a careful NumPy user would:

* plant E3 of paper-examples.md (A=[[-2,3],[0,1]], B=[[1],[0]], C=[[2,0]], D=[[1]]), zero-order hold at step dt
  with ``scipy.linalg.expm`` of the block matrix [[A, B], [0, 0]] * dt (ilc-math.md section 1);
* horizon t in [0, T], t_i = i*dt, i = 0..N-1, N = round(T/dt) + 1 (both ends; T=2, dt=0.01 -> N=201);
* reference yd(t) = sin(5 t), x0 = 0, trial 1 runs u_1 = 0 (open loop, so e_1 = yd for every job);
* the fast law with current-trial feedback (ilc-math.md section 3), collected as
  u_{k+1} = u_k + Ld1 S e_{k-1} + K1 S e_k + K2 e_{k+1},  K1 = Lp1 - Ld1 + Ld2,  K2 = Lp2 - Ld2,
  S = lead by the relative degree lam (lam = 0 for E3), e_0 := e_1 by default (``--e0 zero`` for e_0 := 0);
  solved exactly: e_{k+1} = (I + G K2)^-1 yd - (I + G K2)^-1 G w,  u_{k+1} = w + K2 e_{k+1};
* every job runs exactly ``--trials`` trials (trial 1 included), no early stop;
* per-trial error norms (ilc-math.md section 4): L1 and L2 as left Riemann sums over all N samples with weight
  dt, sup norm = max over samples (max over output components inside; SISO here);
* a jobs (summary) table and a curves table written with pyarrow to Parquet (zstd), laid out like the engine's
  output: OUT/jobs/part-00000.parquet and OUT/curves/part-00000.parquet.

Two batched kernels (``--method``), jobs sharing one closed-loop operator (same K2) are advanced together:

* ``lifted``: the lifted closed-loop operator T = (I + K2 G)^-1 G (N x N, lower triangular Toeplitz) is built once
  per K2; the jobs are the columns of an N x J matrix; one GEMM ``T @ W`` per trial.
* ``lfilter``: the same closed loop as a rational transfer function G/(1 + K2 G) (ss2tf of the ZOH model, common
  pole/zero pairs cancelled), applied with ``scipy.signal.lfilter`` along the time axis of a J x N matrix.

``--workers P`` splits the jobs over P processes (spawned, one BLAS thread each when P > 1).

``--self-check`` verifies the batched kernels against an independent per-sample, per-trial state-space recursion
of the closed loop (plain Python loops) on a few jobs of the grid, and the ZOH against its closed form.

``--compare ENGINE_OUT`` compares an engine result directory with the baseline results in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import scipy.linalg as sla

ssig = None  # scipy.signal, imported on first use (it alone takes about a second to import)

pa.array(np.zeros(1))  # pyarrow imports pandas lazily on first use: pay that at import time, not in the timing

# ----------------------------------------------------------------------------------------------------------
# The E3 plant (paper-examples.md). Continuous time, D != 0 (a regular system).
E3_A = np.array([[-2.0, 3.0], [0.0, 1.0]])
E3_B = np.array([[1.0], [0.0]])
E3_C = np.array([[2.0, 0.0]])
E3_D = np.array([[1.0]])
PAPER_GAINS = {"lp1": 0.3, "ld1": 0.1, "lp2": 0.2, "ld2": 0.1}
GAIN_NAMES = ("lp1", "ld1", "lp2", "ld2")
# Agreed bench-e3 grid (must match studies/bench-e3.toml): 100 x 100 = 10,000 jobs.
DEFAULT_GRID = {"lp1": "0.0:0.6:100", "ld1": "0.0:0.2:100", "lp2": "0.2", "ld2": "0.1"}

# Relative tolerance for the relative degree (|h_j| <= LAM_TOL * max|h| counts as zero).
LAM_TOL = 1e-12
# Below this many times the job's trial-1 norm a value is rounding noise (used for ratios/violations and as the
# floor of the relative comparisons).
NOISE_FLOOR = 1e-12


def _signal():
    global ssig
    if ssig is None:
        import scipy.signal

        ssig = scipy.signal
    return ssig


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------------------
# Study set-up: grid, plant, operators


def parse_axis(name: str, spec: str) -> np.ndarray:
    """A gain axis: 'lo:hi:n' (numpy.linspace, both ends) or a comma list of values ('0.2' or '0.1,0.2')."""
    try:
        if ":" in spec:
            lo, hi, n = spec.split(":")
            n = int(n)
            if n < 1:
                raise ValueError("n must be >= 1")
            vals = np.linspace(float(lo), float(hi), n)
        else:
            vals = np.array([float(v) for v in spec.split(",")])
    except ValueError as exc:
        raise SystemExit(f"--{name} {spec!r}: expected 'lo:hi:n' (linspace) or 'v1,v2,...' ({exc})")
    if not np.all(np.isfinite(vals)) or vals.size == 0:
        raise SystemExit(f"--{name} {spec!r}: values must be finite and non-empty")
    return vals


def plan_grid(axes: dict) -> dict:
    """Cartesian product in the order lp1, ld1, lp2, ld2; lp1 varies slowest, ld2 fastest. job_key = row index."""
    mesh = np.meshgrid(*(axes[n] for n in GAIN_NAMES), indexing="ij")
    return {n: m.ravel() for n, m in zip(GAIN_NAMES, mesh)}


def zoh(A, B, dt):
    """expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]] (scipy.linalg.expm: scaling and squaring with Pade)."""
    n, r = B.shape
    M = np.zeros((n + r, n + r))
    M[:n, :n] = A * dt
    M[:n, n:] = B * dt
    E = sla.expm(M)
    return E[:n, :n].copy(), E[:n, n:].copy()


def markov(Ad, Bd, C, D, N):
    """h_0 = D, h_j = C Ad^(j-1) Bd (SISO: returns a length-N float vector)."""
    h = np.empty(N)
    h[0] = D[0, 0]
    v = Bd.copy()
    for j in range(1, N):
        h[j] = (C @ v)[0, 0]
        v = Ad @ v
    return h


def relative_degree(h):
    scale = np.max(np.abs(h))
    nz = np.nonzero(np.abs(h) > LAM_TOL * scale)[0]
    return int(nz[0]) if nz.size else len(h)


def minreal_tf(num, den, tol=1e-8):
    """Cancel (numerically) common roots of num(z), den(z). Both given as coefficient arrays in z, same length."""
    zn = list(np.roots(num)) if len(np.trim_zeros(num, "f")) > 1 else []
    pd = list(np.roots(den))
    keep_p = []
    for p in pd:
        match = [i for i, z in enumerate(zn) if abs(z - p) <= tol * max(1.0, abs(p))]
        if match:
            zn.pop(match[0])
        else:
            keep_p.append(p)
    lead_n = np.trim_zeros(num, "f")[0]
    lead_d = den[0]
    n_new = lead_n * np.real(np.poly(zn)) if zn else np.array([lead_n])
    d_new = lead_d * np.real(np.poly(keep_p)) if keep_p else np.array([lead_d])
    # Same length (pad num in front: D != 0 gives equal degrees; D = 0 leaves a leading zero = one-sample delay).
    L = max(len(n_new), len(d_new))
    n_new = np.concatenate([np.zeros(L - len(n_new)), n_new])
    d_new = np.concatenate([np.zeros(L - len(d_new)), d_new])
    return n_new, d_new


class Setup:
    """Everything shared by all jobs: time grid, plant, Markov parameters, reference."""

    def __init__(self, dt: float, horizon: float):
        if not (dt > 0 and horizon > 0):
            raise SystemExit(f"--dt {dt} / --horizon {horizon}: both must be > 0")
        self.dt = dt
        self.horizon = horizon
        self.N = int(round(horizon / dt)) + 1
        self.t = np.arange(self.N) * dt
        self.A, self.B, self.C, self.D = E3_A, E3_B, E3_C, E3_D
        self.Ad, self.Bd = zoh(self.A, self.B, dt)
        self.h = markov(self.Ad, self.Bd, self.C, self.D, self.N)
        self.lam = relative_degree(self.h)
        self.yd = np.sin(5.0 * self.t)
        self.d = float(self.D[0, 0])
        self.h_lam = float(self.h[self.lam]) if self.lam < self.N else 0.0
        self.kappa_unit = float(np.sum(np.abs(self.h[1:])))  # kappa(K) = |K| * sum_{j=1}^{N-1} |h_j|  (SISO)
        self._tf = None

    def transfer_function(self):
        """G(z) = num(z)/den(z) of the ZOH model (ss2tf), common pole/zero pairs cancelled.

        For E3 the unstable mode x2 (eigenvalue e^dt) is uncontrollable; without the cancellation the filter
        would carry a pole at e^dt cancelled only to rounding.
        """
        if self._tf is None:
            num, den = _signal().ss2tf(self.Ad, self.Bd, self.C, self.D)
            self._tf = minreal_tf(np.atleast_1d(num[0]), den)
        return self._tf

    def lifted_G(self):
        return sla.toeplitz(self.h, np.zeros(self.N))

    def operator(self, method: str, K2: float):
        """The closed-loop operator for one K2 and the closed-loop reference term (I + K2 G)^-1 yd."""
        if method == "lifted":
            G = self.lifted_G()
            M = np.eye(self.N) + K2 * G
            T = sla.solve_triangular(M, G, lower=True, check_finite=False)
            r = sla.solve_triangular(M, self.yd, lower=True, check_finite=False)
            return {"method": method, "T": T, "r": r}
        if method == "lfilter":
            num, den = self.transfer_function()
            a = den + K2 * num  # G / (1 + K2 G) = num / (den + K2 num);  1/(1 + K2 G) = den / (den + K2 num)
            r = _signal().lfilter(den, a, self.yd)
            return {"method": method, "b": num, "a": a, "r": r}
        raise ValueError(method)


# ----------------------------------------------------------------------------------------------------------
# The batched trial kernel


def run_block(op, ld1, K1, K2, lam, N, dt, yd, trials, e0, update="error", keep_signals=False):
    """Run `trials` trials of the fast law for a block of jobs sharing K2 (hence one operator).

    update="input" is the documented lifted update (ilc-math.md section 3):
        w = u_k + Ld1 S e_{k-1} + K1 S e_k,  e_{k+1} = r - T w,  u_{k+1} = w + K2 e_{k+1}
    with T = (I + K2 G)^-1 G and r = (I + K2 G)^-1 yd.
    update="error" is the same law without carrying u: since e_k = yd - G u_k for every trial (x0 fixed) and
    (I + K2 G)^-1 = I - K2 T (SISO),
        e_{k+1} = e_k - T (K2 e_k + S (K1 e_k + Ld1 e_{k-1}))
    which is exact too, and needs fewer passes over the N x J arrays.

    Returns (l1, l2, linf) arrays of shape (J, trials) and, with keep_signals, the error signals (trials, J, N).
    """
    J = len(ld1)
    lifted = op["method"] == "lifted"
    if lifted:  # jobs are columns: (N, J), time axis 0, one GEMM per trial
        shape, tax = (N, J), 0
        g_ld1, g_K1, g_K12 = ld1[None, :], K1[None, :], (K1 + K2)[None, :]
        r = op["r"][:, None]
        yd_b = yd[:, None]
        T = op["T"]
    else:  # jobs are rows: (J, N), time axis 1 (contiguous for lfilter)
        shape, tax = (J, N), 1
        g_ld1, g_K1, g_K12 = ld1[:, None], K1[:, None], (K1 + K2)[:, None]
        r = op["r"][None, :]
        yd_b = yd[None, :]
        b, a = op["b"], op["a"]
        lfilter = _signal().lfilter

    def tsl(lo, hi):  # slice along the time axis
        s = [slice(None), slice(None)]
        s[tax] = slice(lo, hi)
        return tuple(s)

    l1 = np.empty((trials, J))
    l2 = np.empty((trials, J))
    linf = np.empty((trials, J))
    sig = np.empty((trials,) + shape) if keep_signals else None
    absbuf = np.empty(shape)
    sum_axes = "ij,ij->j" if tax == 0 else "ij,ij->i"

    def norms(E, k):
        np.abs(E, out=absbuf)
        l1[k] = absbuf.sum(axis=tax) * dt
        linf[k] = absbuf.max(axis=tax)
        l2[k] = np.sqrt(np.einsum(sum_axes, E, E) * dt)
        if keep_signals:
            sig[k] = E

    def apply_T(W, out):
        if lifted:
            np.matmul(T, W, out=out)
        else:
            out[...] = lfilter(b, a, W, axis=1)

    E = np.empty(shape)
    E[...] = yd_b  # trial 1: open loop with u_1 = 0 and x0 = 0, so e_1 = yd - G 0 = yd
    E_prev = E.copy() if e0 == "e1" else np.zeros(shape)  # e_0 := e_1 (default) or e_0 := 0
    W = np.empty(shape)
    tmp = np.empty(shape)
    U = np.zeros(shape) if update == "input" else None  # u_1 = 0
    norms(E, 0)
    lead_lo, lead_hi = tsl(0, N - lam), tsl(lam, N)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, trials):
            if update == "error":
                # W = K2 e_k + S (K1 e_k + Ld1 e_{k-1});  e_{k+1} = e_k - T W
                if lam == 0:
                    np.multiply(E, g_K12, out=W)
                    np.multiply(E_prev, g_ld1, out=tmp)
                    W += tmp
                else:
                    np.multiply(E, K2, out=W)
                    if lam < N:
                        W[lead_lo] += g_K1 * E[lead_hi] + g_ld1 * E_prev[lead_hi]
                apply_T(W, tmp)
                E_next = E_prev  # reuse the e_{k-1} buffer
                np.subtract(E, tmp, out=E_next)
            else:
                # w = u_k + Ld1 S e_{k-1} + K1 S e_k   (S = lead by lam, zero past the horizon)
                np.copyto(W, U)
                if lam == 0:
                    np.multiply(E_prev, g_ld1, out=tmp)
                    W += tmp
                    np.multiply(E, g_K1, out=tmp)
                    W += tmp
                elif lam < N:
                    W[lead_lo] += g_ld1 * E_prev[lead_hi] + g_K1 * E[lead_hi]
                # e_{k+1} = r - T w,  u_{k+1} = w + K2 e_{k+1}
                apply_T(W, tmp)
                E_next = E_prev
                np.subtract(r, tmp, out=E_next)
                np.multiply(E_next, K2, out=U)
                U += W
            norms(E_next, k)
            E_prev, E = E, E_next
    if keep_signals and lifted:
        sig = sig.transpose(0, 2, 1)  # (trials, J, N)
    return l1.T.copy(), l2.T.copy(), linf.T.copy(), sig


# Work for forked worker processes (set before the pool forks, so nothing big is pickled to the workers).
_TASKS: list = []


def _init_worker():
    from threadpoolctl import threadpool_limits

    global _LIMITS
    _LIMITS = threadpool_limits(limits=1, user_api="blas")  # one BLAS thread per process


def _worker(i):
    return run_block(*_TASKS[i])[:3]


# ----------------------------------------------------------------------------------------------------------
# Summary (jobs table) quantities, vectorised over jobs


def bounds(setup: Setup, g: dict):
    """rho bounds of Theorem 1 (SISO, lam = 0) and the exact spectral radius (ilc-math.md section 5)."""
    d, ku = setup.d, setup.kappa_unit
    lp1, ld1, lp2, ld2 = (g[n] for n in GAIN_NAMES)
    K1 = lp1 - ld1 + ld2
    K1p = lp1 + ld1 + ld2  # the publication's printed K1
    K2 = lp2 - ld2
    out = {}
    rho_minus = np.abs(1 + d * K2) - ku * np.abs(K2)
    rho_1 = np.abs(d * ld1) + ku * np.abs(ld1)
    rho_2 = np.abs(1 - d * K1) + ku * np.abs(K1)
    rho_2p = np.abs(1 - d * K1p) + ku * np.abs(K1p)
    ok = rho_minus > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        out["rho_bar"] = np.where(ok, (rho_1 + rho_2) / rho_minus, np.nan)
        out["rho_bar_paper"] = np.where(ok, (rho_1 + rho_2p) / rho_minus, np.nan)
    if setup.lam != 0:  # Theorem 1 is stated for lam = 0
        for k in ("rho_bar", "rho_bar_paper"):
            out[k] = np.full_like(K1, np.nan)
    out.update(rho_minus=rho_minus, rho_1=rho_1, rho_2=rho_2)
    # (1 + D K2) mu^2 - (1 - h_lam K1) mu + h_lam Ld1 = 0
    qa = (1 + d * K2).astype(complex)
    qb = -(1 - setup.h_lam * K1).astype(complex)
    qc = (setup.h_lam * ld1).astype(complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = np.sqrt(qb * qb - 4 * qa * qc)
        mu1 = (-qb + disc) / (2 * qa)
        mu2 = (-qb - disc) / (2 * qa)
    out["spectral_radius"] = np.maximum(np.abs(mu1), np.abs(mu2))
    return K1, K2, out


def curve_stats(c, e0, tol, blowup, rho, rho_minus):
    """Per-job stats of one norm's curves c (J, trials): trials to tol, divergence, ratios, violations."""
    J, K = c.shape
    trial_no = np.arange(1, K + 1)
    below = c < tol
    to_tol = np.where(below.any(axis=1), trial_no[np.argmax(below, axis=1)], -1)
    bad = ~np.isfinite(c) | (c > blowup)
    div_at = np.where(bad.any(axis=1), trial_no[np.argmax(bad, axis=1)], -1)
    # ||e_{k+1}|| <= rho max(||e_{k-1}||, ||e_k||) for k = 1..K-1 with e_0 per the convention.
    c0 = c[:, :1] if e0 == "e1" else np.zeros((J, 1))
    prev = np.concatenate([c0, c[:, :-2]], axis=1)
    m = np.maximum(prev, c[:, :-1])
    nxt = c[:, 1:]
    floor = NOISE_FLOOR * c[:, :1]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(m > floor, nxt / m, np.nan)
    max_ratio = np.nanmax(np.where(np.isfinite(ratio), ratio, np.nan), axis=1, initial=-np.inf)
    max_ratio = np.where(np.isneginf(max_ratio), np.nan, max_ratio)
    viol = {}
    for name, rb in rho.items():
        applies = (rb < 1) & (rho_minus > 0)
        v = (nxt > rb[:, None] * m * (1 + 1e-9)) & (m > floor)
        viol[name] = np.where(applies, v.sum(axis=1), 0)
    return to_tol, div_at, max_ratio, viol


# ----------------------------------------------------------------------------------------------------------
# Parquet output


def write_parquet_atomic(table: pa.Table, path: str):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)


def nullable_int(a):
    return pa.array(a, type=pa.int32(), mask=(a < 0))


# ----------------------------------------------------------------------------------------------------------
# The sweep


def run_sweep(args, setup: Setup, grid: dict, method: str):
    J = len(grid["lp1"])
    K1, K2, bnd = bounds(setup, grid)
    d = setup.d
    well_posed = np.abs(1 + d * K2) > 1e-12 * np.maximum(1.0, np.abs(d * K2))
    trials = args.trials
    l1 = np.full((J, trials), np.nan)
    l2 = np.full((J, trials), np.nan)
    linf = np.full((J, trials), np.nan)

    # Group well-posed jobs by K2 (one closed-loop operator per group), then split into tasks.
    tasks, where = [], []
    ok_idx = np.nonzero(well_posed)[0]
    uk, inv = np.unique(K2[ok_idx], return_inverse=True)
    for gi, k2 in enumerate(uk):
        idx = ok_idx[inv == gi]
        op = setup.operator(method, float(k2))
        nparts = max(args.workers, -(-len(idx) // args.chunk))
        for part in np.array_split(idx, nparts):
            if part.size:
                tasks.append((op, grid["ld1"][part], K1[part], float(k2), setup.lam, setup.N, setup.dt,
                              setup.yd, trials, args.e0, args.update))
                where.append(part)

    global _TASKS
    _TASKS = tasks
    try:
        if args.workers > 1 and len(tasks) > 1:
            import multiprocessing as mp

            try:
                import threadpoolctl  # noqa: F401  (fail here, not inside a worker's initializer)
            except ImportError:
                raise SystemExit("--workers > 1 needs threadpoolctl: pip install -r tests/python-requirements.txt")

            with mp.get_context("fork").Pool(args.workers, initializer=_init_worker) as pool:
                results = pool.map(_worker, range(len(tasks)), chunksize=1)
        else:
            results = [_worker(i) for i in range(len(tasks))]
    finally:
        _TASKS = []
    for part, (a, b, c) in zip(where, results):
        l1[part], l2[part], linf[part] = a, b, c
    return {"K1": K1, "K2": K2, "bounds": bnd, "well_posed": well_posed,
            "curves": {"err_l1": l1, "err_l2": l2, "err_linf": linf}}


def build_tables(args, setup, grid, res, method):
    J = len(grid["lp1"])
    keys = np.arange(J, dtype=np.int64)
    wp = res["well_posed"]
    bnd = res["bounds"]
    cols = {"job_key": pa.array(keys)}
    for n in GAIN_NAMES:
        cols[n] = pa.array(grid[n])
    cols["K1"] = pa.array(res["K1"])
    cols["K2"] = pa.array(res["K2"])
    cols["lam"] = pa.array(np.full(J, setup.lam, dtype=np.int32))
    cols["status"] = pa.array(np.where(wp, "ok", "ill-posed: 1 + D K2 is singular"))
    for k in ("rho_minus", "rho_1", "rho_2", "rho_bar", "rho_bar_paper", "spectral_radius"):
        cols[k] = pa.array(bnd[k])
    rho = {"rho_bar": bnd["rho_bar"], "rho_bar_paper": bnd["rho_bar_paper"]}
    viol_tot = {k: np.zeros(J, dtype=np.int64) for k in rho}
    div_any = np.full(J, -1)
    for name, c in res["curves"].items():
        to_tol, div_at, max_ratio, viol = curve_stats(c, args.e0, args.tol, args.blowup, rho, bnd["rho_minus"])
        cols[f"{name}_first"] = pa.array(c[:, 0])
        cols[f"{name}_last"] = pa.array(c[:, -1])
        cols[f"trials_to_tol_{name[4:]}"] = nullable_int(np.where(wp, to_tol, -1))
        cols[f"max_ratio_{name[4:]}"] = pa.array(max_ratio)
        for k in rho:
            viol_tot[k] += viol[k]
        div_any = np.where((div_at > 0) & ((div_any < 0) | (div_at < div_any)), div_at, div_any)
    div_any = np.where(wp, div_any, -1)  # an ill-posed job did not run: it has a status, not a divergence
    cols["diverged"] = pa.array(div_any > 0)
    cols["diverged_at"] = nullable_int(div_any)
    for k in rho:
        cols[f"violations_{k}"] = pa.array(viol_tot[k].astype(np.int32))
    cols["kernel"] = pa.array(np.full(J, f"numpy-{method}"))
    meta = {
        "study": "bench-e3 (NumPy baseline)", "plant": "E3", "dt": repr(setup.dt), "horizon": repr(setup.horizon),
        "N": str(setup.N), "trials": str(args.trials), "e0": args.e0, "reference": "sin(5 t)",
        "grid": json.dumps({n: getattr(args, n) for n in GAIN_NAMES}), "job_order": "lp1 slowest, ld2 fastest",
        "norms": "left Riemann sum over all N samples, weight dt; sup = max over samples",
    }
    jobs = pa.table(cols).replace_schema_metadata(meta)

    ok = np.nonzero(wp)[0]
    T = args.trials
    cur = {
        "job_key": pa.array(np.repeat(keys[ok], T)),
        "trial": pa.array(np.tile(np.arange(1, T + 1, dtype=np.int32), len(ok))),
    }
    for name, c in res["curves"].items():
        cur[name] = pa.array(c[ok].ravel())
    curves = pa.table(cur).replace_schema_metadata(meta)
    return jobs, curves


# ----------------------------------------------------------------------------------------------------------
# Independent check: per-sample, per-trial state-space recursion of the closed loop


def td_recursion(setup: Setup, lp1, ld1, lp2, ld2, trials, e0):
    """Plain-Python time-domain simulation of the fast law; returns error signals (trials, N) as nested lists.

    Per sample i of trial k+1: w_i = u_k(i) + Ld1 e_{k-1}(i+lam) + K1 e_k(i+lam) (zero past the horizon), and the
    algebraic loop y_i = C x_i + D u_i, u_i = w_i + K2 e_i, e_i = yd_i - y_i gives
    (1 + D K2) e_i = yd_i - C x_i - D w_i;  then x_{i+1} = Ad x_i + Bd u_i.
    """
    N, lam = setup.N, setup.lam
    Ad = setup.Ad.tolist()
    Bd = [row[0] for row in setup.Bd.tolist()]
    C = setup.C[0].tolist()
    D = setup.d
    n = len(Bd)
    yd = setup.yd.tolist()
    K1 = lp1 - ld1 + ld2
    K2 = lp2 - ld2

    def simulate(wfun, K2):
        x = [0.0] * n
        e = [0.0] * N
        u = [0.0] * N
        for i in range(N):
            w = wfun(i)
            cx = sum(C[j] * x[j] for j in range(n))
            e[i] = (yd[i] - cx - D * w) / (1.0 + D * K2)
            u[i] = w + K2 * e[i]
            x = [sum(Ad[a][j] * x[j] for j in range(n)) + Bd[a] * u[i] for a in range(n)]
        return e, u

    e1, u1 = simulate(lambda i: 0.0, 0.0)  # trial 1: u_1 = 0, open loop
    E = [e1]
    e_prev = list(e1) if e0 == "e1" else [0.0] * N
    e_cur, u_cur = e1, u1
    for _ in range(1, trials):
        def wfun(i, u_cur=u_cur, e_prev=e_prev, e_cur=e_cur):
            j = i + lam
            lead = ld1 * e_prev[j] + K1 * e_cur[j] if j < N else 0.0
            return u_cur[i] + lead
        e_new, u_new = simulate(wfun, K2)
        E.append(e_new)
        e_prev, e_cur, u_cur = e_cur, e_new, u_new
    return E


def td_norms(e, dt):
    a = [abs(v) for v in e]
    return sum(a) * dt, math.sqrt(sum(v * v for v in a) * dt), max(a)


def scaled_rel(a, b, scale):
    """|a - b| / max(|b|, scale): the relative difference, with the denominator floored at `scale`.

    Used with scale = the job's trial-1 norm: once the error has decayed by many orders of magnitude, rounding
    noise (absolute, ~1e-16 of the signal scale) makes a pointwise relative difference meaningless.
    """
    return np.abs(a - b) / np.maximum(np.abs(b), scale)


def self_check(args, setup: Setup, grid: dict, res: dict | None):
    J = len(grid["lp1"])
    worst = 0.0
    report = {}
    # 1. ZOH against its closed form for E3: x1' = -2 x1 + 3 x2 + u, x2' = x2.
    dt = setup.dt
    Ad_cf = np.array([[math.exp(-2 * dt), math.exp(dt) - math.exp(-2 * dt)], [0.0, math.exp(dt)]])
    Bd_cf = np.array([[(1 - math.exp(-2 * dt)) / 2], [0.0]])
    zoh_err = max(np.max(np.abs(setup.Ad - Ad_cf)) / np.max(np.abs(Ad_cf)),  # normwise relative
                  np.max(np.abs(setup.Bd - Bd_cf)) / np.max(np.abs(Bd_cf)))
    report["zoh_vs_closed_form"] = float(zoh_err)
    # Markov parameters of E3: h_j = (1 - e^{-2dt}) e^{-2dt (j-1)}.
    j = np.arange(1, setup.N)
    h_cf = (1 - math.exp(-2 * dt)) * np.exp(-2 * dt * (j - 1))
    report["markov_vs_closed_form"] = float(np.max(np.abs(setup.h[1:] - h_cf) / np.abs(h_cf)))
    worst = max(worst, report["zoh_vs_closed_form"], report["markov_vs_closed_form"])

    # 2. Jobs to check: corners, middle, the job nearest the paper gains, a few seeded random ones.
    rng = np.random.default_rng(12345)
    dist = sum((grid[n] - PAPER_GAINS[n]) ** 2 for n in GAIN_NAMES)
    picks = [0, J - 1, J // 2, int(np.argmin(dist))] + list(rng.integers(0, J, size=max(0, args.self_check_jobs)))
    K1, K2, _ = bounds(setup, grid)
    posed = np.abs(1 + setup.d * K2) > 1e-12 * np.maximum(1.0, np.abs(setup.d * K2))
    picks = [p for p in dict.fromkeys(picks) if posed[p]][: max(args.self_check_jobs, 1)]
    if not picks:
        raise SystemExit("self-check: every job of the grid is ill-posed (1 + D K2 singular); nothing to check")
    variants = [(m, u) for m in ("lifted", "lfilter") for u in ("error", "input")]
    sig_err = {f"{m}/{u}": 0.0 for m, u in variants}
    curve_err = 0.0
    t0 = time.perf_counter()
    for jk in picks:
        g = {n: float(grid[n][jk]) for n in GAIN_NAMES}
        E_td = np.array(td_recursion(setup, g["lp1"], g["ld1"], g["lp2"], g["ld2"], args.trials, args.e0))
        scale = np.max(np.abs(E_td))
        for method, upd in variants:
            op = setup.operator(method, float(K2[jk]))
            _, _, _, sig = run_block(op, np.array([g["ld1"]]), np.array([K1[jk]]), float(K2[jk]), setup.lam,
                                     setup.N, setup.dt, setup.yd, args.trials, args.e0, upd, keep_signals=True)
            err = float(np.max(np.abs(sig[:, 0, :] - E_td)) / scale)
            sig_err[f"{method}/{upd}"] = max(sig_err[f"{method}/{upd}"], err)
        if res is not None:  # the sweep's own curves (what was written to Parquet) vs norms of the recursion
            td = np.array([td_norms(e, setup.dt) for e in E_td])  # (trials, 3)
            for c, name in enumerate(("err_l1", "err_l2", "err_linf")):
                mine = res["curves"][name][jk]
                curve_err = max(curve_err, float(np.max(scaled_rel(mine, td[:, c], td[0, c]))))
    report["jobs_checked"] = [int(p) for p in picks]
    report["signals_vs_recursion"] = sig_err  # max |e_batched - e_recursion| / max |e_recursion|, per job
    if res is not None:
        report["curves_vs_recursion"] = curve_err  # the sweep's written curves vs the recursion's norms
    report["seconds"] = time.perf_counter() - t0
    worst = max([worst, curve_err, *sig_err.values()])
    report["max_disagreement"] = worst
    report["pass"] = bool(worst <= 1e-9)
    return report


# ----------------------------------------------------------------------------------------------------------
# Comparison with the engine's output


def read_result_table(root: str, name: str) -> pa.Table:
    d = os.path.join(root, name)
    if os.path.isdir(d):
        files = sorted(os.path.join(d, f) for f in os.listdir(d) if f.endswith(".parquet"))
        if not files:
            raise SystemExit(f"{d}: no .parquet part files")
        return pa.concat_tables([pq.read_table(f) for f in files], promote_options="permissive")
    if os.path.isfile(d + ".parquet"):
        return pq.read_table(d + ".parquet")
    raise SystemExit(f"{root}: neither {name}/ (part files) nor {name}.parquet found")


def compare(args):
    import pandas as pd

    need_jobs = ["job_key", *GAIN_NAMES]
    need_curves = ["job_key", "trial", "err_l1", "err_l2", "err_linf"]
    tabs = {}
    for who, root in (("engine", args.compare), ("baseline", args.out)):
        jobs = read_result_table(root, "jobs")
        curves = read_result_table(root, "curves")
        for tname, t, need in (("jobs", jobs, need_jobs), ("curves", curves, need_curves)):
            miss = [c for c in need if c not in t.column_names]
            if miss:
                raise SystemExit(f"{root}/{tname}: missing column(s) {miss} (have {t.column_names})")
        tabs[who] = (jobs.to_pandas(), curves.select(need_curves).to_pandas())
    ej, ec = tabs["engine"]
    bj, bc = tabs["baseline"]
    digits = 12  # linspace implementations may differ in the last bit; join on the values rounded

    def keyed(df):
        out = df.copy()
        for n in GAIN_NAMES:
            out["_" + n] = out[n].astype(float).round(digits)
        return out

    ej, bj = keyed(ej), keyed(bj)
    jcols = ["_" + n for n in GAIN_NAMES]
    if args.compare_slice:
        bj = bj.sort_values("job_key").head(args.compare_slice)
    m = bj[jcols + ["job_key"]].merge(ej[jcols + ["job_key"]], on=jcols, suffixes=("_b", "_e"))
    out = {"engine_jobs": int(len(ej)), "baseline_jobs_compared": int(len(bj)), "matched_jobs": int(len(m))}
    if out["matched_jobs"] == 0:
        out["error"] = "no jobs matched on (lp1, ld1, lp2, ld2): do the grids agree?"
        return out, False
    if m["job_key_b"].duplicated().any() or m["job_key_e"].duplicated().any():
        out["error"] = "gain values do not identify jobs uniquely (replicates?)"
        return out, False
    bc = bc[bc.job_key.isin(m.job_key_b)].rename(columns={"job_key": "key_b"})
    ec = ec[ec.job_key.isin(m.job_key_e)].rename(columns={"job_key": "job_key_e"})
    ec = ec.merge(m[["job_key_b", "job_key_e"]], on="job_key_e").rename(columns={"job_key_b": "key_b"})
    ec = ec.drop(columns=["job_key_e"])
    cc = bc.merge(ec, on=["key_b", "trial"], suffixes=("_b", "_e"))
    out["baseline_curve_rows"] = int(len(bc))
    out["engine_curve_rows"] = int(len(ec))
    out["matched_curve_rows"] = int(len(cc))
    out["engine_trials"] = [int(ec.trial.min()), int(ec.trial.max())] if len(ec) else None
    out["baseline_trials"] = [int(bc.trial.min()), int(bc.trial.max())] if len(bc) else None
    ok = len(cc) == len(bc) == len(ec) and len(cc) > 0
    first = bc[bc.trial == bc.trial.min()].set_index("key_b")
    for name in ("err_l1", "err_l2", "err_linf"):
        a = cc[name + "_e"].to_numpy()
        b = cc[name + "_b"].to_numpy()
        scale = first.loc[cc["key_b"], name].to_numpy()  # the job's trial-1 norm
        both_nan = np.isnan(a) & np.isnan(b)
        d = np.where(both_nan, 0.0, scaled_rel(a, b, scale))
        pure_mask = np.abs(b) >= 1e-6 * scale
        pure = np.abs(a - b)[pure_mask] / np.abs(b)[pure_mask]
        out[f"{name}_max_rel_floored"] = float(np.nanmax(np.where(np.isnan(d), np.inf, d)))
        out[f"{name}_max_rel_where_above_1e-6_of_trial1"] = float(pure.max()) if pure.size else None
        ok = ok and out[f"{name}_max_rel_floored"] <= args.compare_tol
    # Summary columns both tables have (bounds, spectral radius).
    sm = bj.merge(ej, on=jcols, suffixes=("_b", "_e"))
    for col in ("rho_minus", "rho_1", "rho_2", "rho_bar", "rho_bar_paper", "spectral_radius"):
        if col in bj.columns and col in ej.columns:
            a = sm[col + "_e"].to_numpy(dtype=float)
            b = sm[col + "_b"].to_numpy(dtype=float)
            fin = np.isfinite(a) & np.isfinite(b)
            out[f"{col}_max_rel"] = float(np.max(np.abs(a - b)[fin] / np.maximum(np.abs(b[fin]), 1e-300))) \
                if fin.any() else None
            out[f"{col}_finite_mismatch"] = int(np.sum(np.isfinite(a) != np.isfinite(b)))
    out["pass"] = bool(ok)
    return out, ok


# ----------------------------------------------------------------------------------------------------------


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    for n in GAIN_NAMES:
        p.add_argument(f"--{n}", default=DEFAULT_GRID[n],
                       help=f"gain axis: 'lo:hi:n' (linspace) or 'v1,v2,..' (default {DEFAULT_GRID[n]})")
    p.add_argument("--dt", type=float, default=0.01, help="sampling step (default 0.01)")
    p.add_argument("--horizon", type=float, default=2.0, help="T of t in [0, T] (default 2.0)")
    p.add_argument("--trials", type=int, default=50, help="trials per job incl. trial 1 (default 50)")
    p.add_argument("--e0", choices=("e1", "zero"), default="e1", help="convention for e_0 (default e1: e_0 := e_1)")
    p.add_argument("--method", choices=("lifted", "lfilter"), default="lifted", help="batched kernel")
    p.add_argument("--update", choices=("error", "input"), default="error",
                   help="error: e_{k+1} = e_k - T(..) (default); input: the documented w/u form")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="processes, one BLAS thread each (default: the CPU count); with 1 the lifted GEMM uses "
                        "all of OpenBLAS's threads")
    p.add_argument("--chunk", type=int, default=250,
                   help="max jobs per batch (default 250: the arrays stay in cache; faster than one big batch)")
    p.add_argument("--repeat", type=int, default=1,
                   help="run the whole sweep R times and report the fastest (default 1)")
    p.add_argument("--jobs-slice", type=int, default=None, metavar="K", help="run only the first K jobs")
    p.add_argument("--tol", type=float, default=1e-6, help="tolerance for trials_to_tol_* (default 1e-6)")
    p.add_argument("--blowup", type=float, default=1e10, help="divergence threshold on a norm (default 1e10)")
    p.add_argument("--out", default="results/bench-e3-numpy", help="output directory")
    p.add_argument("--no-write", action="store_true", help="skip Parquet writing")
    p.add_argument("--json", action="store_true", help="print a JSON line with jobs, trials, seconds, trials/s")
    p.add_argument("--self-check", action="store_true",
                   help="check the batched kernels against an independent state-space recursion")
    p.add_argument("--self-check-jobs", type=int, default=6, help="jobs in the self-check (default 6)")
    p.add_argument("--compare", metavar="ENGINE_OUT", default=None,
                   help="compare the engine results in ENGINE_OUT with the baseline results in --out (no run)")
    p.add_argument("--compare-slice", type=int, default=None, metavar="K",
                   help="compare only the baseline's first K jobs")
    p.add_argument("--compare-tol", type=float, default=1e-9, help="pass threshold of the comparison")
    a = p.parse_args(argv)
    if a.trials < 2:
        p.error("--trials must be >= 2")
    if a.workers < 1 or a.chunk < 1 or a.repeat < 1:
        p.error("--workers, --chunk and --repeat must be >= 1")
    if a.jobs_slice is not None and a.jobs_slice < 1:
        p.error("--jobs-slice must be >= 1")
    return a


def main(argv=None):
    args = parse_args(argv)
    if args.compare:
        out, ok = compare(args)
        print(json.dumps(out, indent=1))
        return 0 if ok else 1

    runs = []
    for _ in range(args.repeat):
        t_start = time.perf_counter()
        setup = Setup(args.dt, args.horizon)
        grid = plan_grid({n: parse_axis(n, getattr(args, n)) for n in GAIN_NAMES})
        if args.jobs_slice is not None:
            grid = {n: v[: args.jobs_slice] for n, v in grid.items()}
        J = len(grid["lp1"])
        t_plan = time.perf_counter()
        res = run_sweep(args, setup, grid, args.method)
        t_run = time.perf_counter()
        jobs, curves = build_tables(args, setup, grid, res, args.method)
        if not args.no_write:
            write_parquet_atomic(jobs, os.path.join(args.out, "jobs", "part-00000.parquet"))
            write_parquet_atomic(curves, os.path.join(args.out, "curves", "part-00000.parquet"))
        t_end = time.perf_counter()
        n_trials = int(np.sum(res["well_posed"])) * args.trials
        runs.append({"seconds": t_end - t_start, "setup": t_plan - t_start, "trials": t_run - t_plan,
                     "write": t_end - t_run})
        r = runs[-1]
        log(f"baseline ({args.method}/{args.update}, workers={args.workers}, chunk={args.chunk}): {J} jobs x "
            f"{args.trials} trials, N={setup.N}, lam={setup.lam}: setup {r['setup']:.3f}s, trials "
            f"{r['trials']:.3f}s, tables+parquet {r['write']:.3f}s, total {r['seconds']:.3f}s -> "
            f"{n_trials / r['seconds']:,.0f} trials/s")
    best = min(runs, key=lambda r: r["seconds"])
    secs = best["seconds"]
    rc = 0
    if args.self_check:
        rep = self_check(args, setup, grid, res)
        log("self-check: " + json.dumps(rep))
        log(f"self-check max disagreement: {rep['max_disagreement']:.3e} "
            f"({'PASS' if rep['pass'] else 'FAIL'} at 1e-9)")
        rc = 0 if rep["pass"] else 1
    if args.json:
        print(json.dumps({"jobs": J, "trials": n_trials, "seconds": secs, "trials_per_second": n_trials / secs,
                          "method": args.method, "update": args.update, "workers": args.workers,
                          "chunk": args.chunk, "N": setup.N, "repeat": args.repeat,
                          "seconds_trials_only": best["trials"],
                          "seconds_all_runs": [round(r["seconds"], 4) for r in runs]}))
    return rc


if __name__ == "__main__":
    sys.exit(main())
