#!/usr/bin/env python3
"""Reference for issue 18's fit timing: scipy's differential evolution with a
numba-compiled cost, on the same sweep file `piezo-workbench fit` reads.

The cost is the workbench's: the exact n = 1 Bouc-Wen step (closed form over each
input increment, crossing h = 0 at most once), started from a searched state h0 (the
workbench's default since issue 29; `--conditioned` starts from the conditioned state
instead: 8 cycles over the record's voltage range, then down to its first voltage),
RMSE against the record. The search box is the workbench's default (k in [0.2 s, 2 s],
alpha in [-s, s], beta in [0, 20/U], gamma in [-20/U, 20/U], x0 in [b - X/4, b + X/4],
h0 in [-X/4, X/4], from the least-squares line x = s u + b).

The clock runs from the call to `differential_evolution` until the callback first
sees a best cost below `--target` times the noise sigma (numba's compile is done
before, so it is not counted). Our own code; only scipy and numba are used.

    pip install scipy numba
    python3 benches/scipy_de_reference.py sweep.csv --sigma-um 0.01 --seeds 1 2 3 4 5

With --parallel the cost is vectorised over the population and spread over every core
(scipy's `vectorized=True`, which implies deferred updating), the fairer reference for
our fit, which evaluates its population on every core too.
"""

import argparse
import csv
import json
import math
import sys
import time

import numpy as np
from numba import njit, prange
from scipy.optimize import differential_evolution


@njit(cache=True, fastmath=False)
def relax(c, v):
    x = c * v
    if abs(x) < 0.02:
        return v * (1.0 - 0.5 * x * (1.0 - x / 3.0 * (1.0 - 0.25 * x * (1.0 - 0.2 * x))))
    return -math.expm1(-x) / c


@njit(cache=True, fastmath=False)
def step(alpha, beta, gamma, h0, du):
    if du == 0.0:
        return h0
    if du > 0.0:
        s, v = 1.0, du
    else:
        s, v = -1.0, -du
    a = s * alpha
    pos = h0 > 0.0 or (h0 == 0.0 and a >= 0.0)
    sg = s * gamma
    c = beta + sg if pos else beta - sg
    slope0 = a - c * h0
    h1 = h0 + slope0 * relax(c, v)
    if h0 * h1 >= 0.0 or not math.isfinite(h1):
        return h1
    q = -h0 / slope0
    cq = c * q
    if abs(cq) < 1e-12:
        v_star = q
    elif cq < 1.0:
        v_star = -math.log1p(-cq) / c
    else:
        v_star = v
    w = max(v - v_star, 0.0)
    c_other = beta - sg if pos else beta + sg
    return a * relax(c_other, w)


@njit(cache=True, fastmath=False)
def rmse(theta, u, x, u_lo, u_hi):
    k, alpha, beta, gamma, x0 = theta[0], theta[1], theta[2], theta[3], theta[4]
    if theta.shape[0] > 5:
        h = theta[5]
    else:
        span = u_hi - u_lo
        h = 0.0
        for _ in range(8):
            h = step(alpha, beta, gamma, h, span)
            h = step(alpha, beta, gamma, h, -span)
        h = step(alpha, beta, gamma, h, span)
        down = min(max(u[0], u_lo), u_hi) - u_hi
        if down < 0.0:
            h = step(alpha, beta, gamma, h, down)
    u_prev = u[0]
    acc = 0.0
    for i in range(u.shape[0]):
        h = step(alpha, beta, gamma, h, u[i] - u_prev)
        e = k * u[i] + h + x0 - x[i]
        acc += e * e
        u_prev = u[i]
    r = math.sqrt(acc / u.shape[0])
    return r if math.isfinite(r) else 1e300


@njit(cache=True, parallel=True)
def rmse_population(thetas, u, x, u_lo, u_hi):
    # thetas: (5 or 6, S), scipy's layout for a vectorized cost.
    out = np.empty(thetas.shape[1])
    for j in prange(thetas.shape[1]):
        out[j] = rmse(thetas[:, j].copy(), u, x, u_lo, u_hi)
    return out


def read_sweep(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    u = np.array([float(r["x_v"] if "x_v" in r else r["u_v"]) for r in rows])
    x = np.array([float(r["x_um"]) for r in rows])
    return u, x


def default_bounds(u, x, conditioned):
    slope, intercept = np.polyfit(u, x, 1)
    s = max(abs(slope), 1e-12)
    b = 20.0 / (u.max() - u.min())
    w = max(0.25 * (x.max() - x.min()), 1e-9)
    box = [(0.2 * s, 2.0 * s), (-s, s), (0.0, b), (-b, b), (intercept - w, intercept + w)]
    if not conditioned:
        box.append((-w, w))
    return box


class Reached(Exception):
    pass


def run(u, x, bounds, seed, target_um, parallel):
    u_lo, u_hi = float(u.min()), float(u.max())
    state = {"evals": 0}

    def counted(th):
        if parallel:
            state["evals"] += th.shape[1] if th.ndim == 2 else 1
            if th.ndim == 1:
                return rmse(th, u, x, u_lo, u_hi)
            return rmse_population(th, u, x, u_lo, u_hi)
        state["evals"] += 1
        return rmse(th, u, x, u_lo, u_hi)

    hit = {}
    t0 = time.perf_counter()

    def callback(intermediate_result):
        if intermediate_result.fun < target_um and "t" not in hit:
            hit["t"] = time.perf_counter() - t0
            hit["fun"] = float(intermediate_result.fun)
            hit["evals"] = state["evals"]
            raise StopIteration

    res = differential_evolution(
        counted, bounds, seed=seed, polish=False, callback=callback, maxiter=2000, tol=0,
        vectorized=parallel, updating="deferred" if parallel else "immediate",
    )
    wall = time.perf_counter() - t0
    if "t" not in hit:
        return {"seed": seed, "reached": False, "wall_s": wall, "rmse_um": float(res.fun),
                "evaluations": state["evals"]}
    return {"seed": seed, "reached": True, "wall_s": hit["t"], "rmse_um": hit["fun"],
            "evaluations": hit["evals"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sweep")
    ap.add_argument("--sigma-um", type=float, default=0.01)
    ap.add_argument("--target", type=float, default=1.05)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument(
        "--parallel",
        action="store_true",
        help="a vectorised cost over the population on every core (numba prange); "
        "scipy then updates the population once per generation",
    )
    ap.add_argument(
        "--conditioned",
        action="store_true",
        help="start from the conditioned state instead of searching h0 (the fit's "
        "--initial-state conditioned)",
    )
    args = ap.parse_args()
    u, x = read_sweep(args.sweep)
    bounds = default_bounds(u, x, args.conditioned)
    # Compile (and check) before any clock starts.
    lo = np.array([b[0] for b in bounds])
    rmse(lo, u, x, float(u.min()), float(u.max()))
    rmse_population(np.tile(lo[:, None], (1, 4)), u, x, float(u.min()), float(u.max()))
    runs = [run(u, x, bounds, s, args.target * args.sigma_um, args.parallel) for s in args.seeds]
    walls = sorted(r["wall_s"] for r in runs)
    out = {
        "scipy_de_numba": runs,
        "median_wall_s": walls[len(walls) // 2],
        "reached": sum(r["reached"] for r in runs),
        "samples": int(len(u)),
        "parallel": args.parallel,
        "h0_free": not args.conditioned,
    }
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
