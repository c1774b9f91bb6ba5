#!/usr/bin/env python3
"""Peer for the execution service's upper-body MPC: OSQP on the identical QPs.

The Rust bench ``cargo bench -p cybo-execution --bench mpc`` with
``CYBO_MPC_DUMP=<file>`` writes every QP of its 1000-tick closed loop (7 DoF,
N = 20, sparse formulation) together with Clarabel's solution and its
measured solve time (update + solve, wall clock, same process). Format: one
JSON header line (dimensions, the fixed CSC patterns of P (upper triangle)
and A, the tolerance), then per tick little-endian f64 values
``P.nzval, q, A.nzval, b, x_clarabel, solve_time``. Rows ``0..m_eq`` are
equalities ``Ax = b``, the rest ``Ax <= b``.

This script solves the same sequence with OSQP, warm-started from the
previous tick (OSQP's default when the problem object is reused with
``update``), at the same tolerance as Clarabel (``eps_abs = eps_rel``) with
solution polishing on, and prints median and p99 solve times of both, their
ratios, and how far OSQP's first-step joint velocities are from Clarabel's.

Usage (from the repository root)::

    CYBO_MPC_DUMP=$PWD/target/cybo-bench/mpc_qps.bin cargo bench -p cybo-execution --bench mpc
    python3 tests/peers/mpc_osqp.py target/cybo-bench/mpc_qps.bin

or ``python3 tests/peers/mpc_osqp.py --run-bench`` to run the bench in the same run.
Needs ``numpy``, ``scipy`` and ``osqp`` (PyPI).
"""
import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np
import scipy.sparse as sp

ROOT = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_DUMP = ROOT / "target/cybo-bench/mpc_qps.bin"


def read_dump(path):
    raw = pathlib.Path(path).read_bytes()
    nl = raw.index(b"\n")
    h = json.loads(raw[:nl])
    data = np.frombuffer(raw[nl + 1:], dtype="<f8")
    nnz_p, nnz_a = len(h["p_rowval"]), len(h["a_rowval"])
    n, m = h["n"], h["m"]
    per = nnz_p + n + nnz_a + m + n + 1
    ticks = len(data) // per
    data = data[: ticks * per].reshape(ticks, per)
    cuts = np.cumsum([nnz_p, n, nnz_a, m, n])
    return h, [np.split(row, cuts) for row in data]


def q(v, p):
    v = sorted(v)
    return v[round((len(v) - 1) * p)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dump", nargs="?", default=str(DEFAULT_DUMP))
    ap.add_argument("--run-bench", action="store_true", help="run the Rust bench first, in the same run")
    ap.add_argument("--eps", type=float, default=None, help="OSQP tolerance (default: Clarabel's)")
    args = ap.parse_args()
    if args.run_bench:
        env = dict(os.environ, CYBO_MPC_DUMP=str(pathlib.Path(args.dump).resolve()))
        subprocess.run(["cargo", "bench", "-p", "cybo-execution", "--bench", "mpc"], cwd=ROOT, check=True, env=env)
    import osqp

    h, ticks = read_dump(args.dump)
    n, m, meq, dof = h["n"], h["m"], h["m_eq"], h["dof"]
    eps = args.eps if args.eps is not None else h["tolerance"]
    # the first `dof` variables are u_0, or q_1 = q_0 + dt·u_0 (then a
    # difference in them is dt times the first-step velocity difference)
    first_scale = h["dt"] if h.get("x_first") == "q1" else 1.0
    tiny = 1e-20  # keeps structural zeros in the pattern so `update` can overwrite them

    def nz(v):
        v = v.copy()
        v[v == 0.0] = tiny
        return v

    def mats(p, a):
        P = sp.csc_matrix((nz(p), np.array(h["p_rowval"]), np.array(h["p_colptr"])), shape=(n, n))
        A = sp.csc_matrix((nz(a), np.array(h["a_rowval"]), np.array(h["a_colptr"])), shape=(m, n))
        return P, A

    def bounds(b):
        lo = np.full(m, -np.inf)
        lo[:meq] = b[:meq]
        return lo, b.copy()

    p0, q0, a0, b0, _, _ = ticks[0]
    P, A = mats(p0, a0)
    lo, up = bounds(b0)
    prob = osqp.OSQP()
    prob.setup(P, q0, A, lo, up, eps_abs=eps, eps_rel=eps, warm_starting=True, polishing=True,
               verbose=False, max_iter=20000)
    t_osqp, t_clar, dv, iters, bad = [], [], [], [], 0
    for k, (p, qq, a, b, x_ref, t_ref) in enumerate(ticks):
        if k > 0:
            lo, up = bounds(b)
            t0 = time.perf_counter()
            prob.update(q=qq, l=lo, u=up, Px=nz(p), Ax=nz(a))
            t_upd = time.perf_counter() - t0
        else:
            t_upd = 0.0
        t0 = time.perf_counter()
        res = prob.solve()
        t_sol = time.perf_counter() - t0
        if res.info.status_val not in (1, 2):  # solved, solved inaccurate
            bad += 1
        t_osqp.append(t_upd + t_sol)
        t_clar.append(float(t_ref[0]))
        iters.append(res.info.iter)
        dv.append(float(np.max(np.abs(res.x[:dof] - x_ref[:dof]))) / first_scale)
    skip = 1  # first tick: Clarabel's includes its setup, OSQP's its factorisation
    to, tc = t_osqp[skip:], t_clar[skip:]
    print(f"{len(ticks)} correlated QPs, n={n}, m={m} ({meq} equalities), tolerance {eps:g} for both")
    print(f"clarabel (Rust, update+solve): median {q(tc, .5)*1e6:.0f} µs, p99 {q(tc, .99)*1e6:.0f} µs")
    print(f"osqp {osqp.__version__} (warm-started, polished, update+solve via Python): "
          f"median {q(to, .5)*1e6:.0f} µs, p99 {q(to, .99)*1e6:.0f} µs, iterations median {q(iters, .5)}, "
          f"not solved {bad}")
    print(f"ratio osqp / clarabel: median {q(to, .5)/q(tc, .5):.2f}x, p99 {q(to, .99)/q(tc, .99):.2f}x")
    print(f"first-step joint velocity |osqp - clarabel|: median {q(dv, .5):.2e}, max {max(dv):.2e} rad/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
