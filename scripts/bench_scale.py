"""Benchmark of how EM and eq. 4 scale with the number of places (issue 12).

A synthetic route FIM: 20,000 features, ~120 bits a view, each view keeping most of its
predecessor's bits (the robot moves on, landmarks stay in sight for a few views).  For each
N = 1,000 … 128,000 (doubling) a fresh process fits ``BernoulliMixture(n_components="views",
max_iter=10, tol=0)`` and matches noisy re-observations of reference views against it (eq. 4,
uniform prior), and reports seconds per EM iteration, its peak RSS (``ru_maxrss``) and
matching queries per second.  The ratios against the 8,000-view row are the targets:

  * time per iteration and peak RSS at 64,000 views ≤ 10× those at 8,000 (linear is 8×);
  * 128,000 views in ≤ 8 GiB; matching ≥ 2,000 queries/s against 128,000 places.

    .venv/bin/python scripts/bench_scale.py --e-step truncated   # the truncated E-step at every size
    .venv/bin/python scripts/bench_scale.py               # N = 1,000 … 128,000 (e_step auto)
    .venv/bin/python scripts/bench_scale.py --quick       # N ≤ 8,000
    .venv/bin/python scripts/bench_scale.py --max-n 32000
    .venv/bin/python scripts/bench_scale.py --storage dense --max-n 8000   # the dense Θ, for reference
    .venv/bin/python scripts/bench_scale.py --probe 64000,128000   # one E-step pass, extrapolated
    .venv/bin/python scripts/bench_scale.py --dask 16000     # LocalCluster (2 workers) against local

With ``e_step auto`` (the default) fits of 20,000 components and more take the truncated E-step
(``bmmplace.model.truncated``) and match by its candidate search; ``--e-step truncated`` takes it
at every size, so the 64k / 8k ratio compares one algorithm.  ``--probe`` measures the exact
E-step, whose sizes are too slow to fit here: with a fixed vocabulary the (view, component) pairs
that share a stored bit grow as Σ_d df_d² ≥ (n·bits)²/N_features, i.e. quadratically.  A probe
builds the model of the first M-step (the ``views`` start), times the E-step of eq. 3 on a
sample of views and one batch of matching, and extrapolates the E-step to all n views; it
reports the pairs per view and the peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import warnings

import numpy as np
import scipy.sparse as sp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

N_FEATURES = 20_000
BITS = 120
KEEP = 0.75  # share of a view's bits still seen in the next view


def route_fim(n: int, seed: int = 0, n_features: int = N_FEATURES, bits: int = BITS) -> sp.csr_matrix:
    """n views along a route: each keeps ``KEEP`` of its predecessor's bits and adds new ones."""
    rng = np.random.default_rng(seed)
    k = int(KEEP * bits)
    cur = rng.choice(n_features, bits, replace=False)
    rows, cols = [], []
    for i in range(n):
        if i:
            cur = np.union1d(rng.choice(cur, k, replace=False), rng.integers(n_features, size=bits - k))
        rows.append(np.full(cur.size, i, np.int64))
        cols.append(cur)
    r, c = np.concatenate(rows), np.concatenate(cols)
    return sp.csr_matrix((np.ones(r.size, np.float32), (r, c)), shape=(n, n_features))


def queries(X: sp.csr_matrix, nq: int, seed: int = 1) -> tuple[sp.csr_matrix, np.ndarray]:
    """Re-observations of random reference views: 30 % of the bits missed, 10 spurious bits."""
    rng = np.random.default_rng(seed)
    truth = rng.integers(X.shape[0], size=nq)
    rows, cols = [], []
    for q, i in enumerate(truth):
        b = X.indices[X.indptr[i] : X.indptr[i + 1]]
        b = np.union1d(b[rng.random(b.size) < 0.7], rng.integers(X.shape[1], size=10))
        rows.append(np.full(b.size, q))
        cols.append(b)
    r, c = np.concatenate(rows), np.concatenate(cols)
    return sp.csr_matrix((np.ones(r.size, np.float32), (r, c)), shape=(nq, X.shape[1])), truth


def child(n: int, storage: str, nq: int, iters: int, e_step: str = "auto") -> dict:
    """One size, in this (fresh) process."""
    from bmmplace.model.base import ConvergenceWarning
    from bmmplace.model.mixture import BernoulliMixture
    from bmmplace.model.posterior import match_views, match_views_sparse

    X = route_fim(n)
    m = BernoulliMixture("views", max_iter=iters, tol=0.0, storage=storage, e_step=e_step)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    t_fit = time.perf_counter() - t0
    rss_fit = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    # The reference views' responsibilities (one component per view: nearly the identity).
    Z = m.predict_proba_sparse(X)
    Q, truth = queries(X, nq)
    # Eq. 4 by the capped candidate search where the fit searched so, else over every pair.
    search = m.truncated_search()
    match = match_views_sparse if search else match_views
    match(m, Z, Q[:16], {"prior": "uniform"})  # warm the cached operands
    batch = 256
    t0 = time.perf_counter()
    hits = 0
    for s in range(0, nq, batch):
        out = match(m, Z, Q[s : s + batch], {"prior": "uniform"})
        hits += int(np.sum(np.abs(out["best_place"] - truth[s : s + batch]) <= 1))
    t_match = time.perf_counter() - t0
    from bmmplace.model import base

    st = m.sparse_theta_
    dense_d = st is None or n * X.shape[1] <= base.GATHER_DENSE_ELEMS
    kind = getattr(m, "search_kind_", "exact")
    path = (
        f"sparse Θ, truncated, {kind} search {m.search_recall_:.3f}"
        if search
        else ("sparse Θ, dense D" if dense_d else "sparse Θ, pairs")
    )
    return {
        "n": n,
        "storage": path if st is not None else "dense",
        "s_per_iter": float(np.median(m.iter_times_[1:])),
        "fit_s": t_fit,
        "rss_fit_gib": rss_fit,
        "rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "queries_per_s": nq / t_match,
        "recall": hits / nq,
        "theta_stored": int(st.T.nnz) if st is not None else int(n * X.shape[1]),
        "fim_nnz": int(X.nnz),
        "z_nnz": int(Z.nnz),
        "lower_bound": float(m.lower_bound_),
    }


def probe(n: int, sample: int = 1000) -> dict:
    """One E-step pass on ``sample`` of n views against the n-component model (see the docs)."""
    from bmmplace.model.base import FitSetup, block_onehot, sparse_e_step_block, sparse_operands, sparse_start_stats
    from bmmplace.model.em import sparse_m_step

    X = route_fim(n).astype(np.float64)
    N = X.shape[1]
    ids = np.zeros(N, np.int32)
    one = np.ones(1)
    setup = FitSetup(
        dtype=np.dtype(np.float64),
        fp=np.full(N, 0.003),
        fn=np.full(N, 0.25),
        w=np.ones(N),
        a=np.full(N, 1.01),
        b=np.full(N, 1.01),
        noisy=True,
        sparse=True,
        gather_dense=False,
        ids=ids,
        fp_b=0.003 * one,
        fn_b=0.25 * one,
        w_b=one,
    )
    t0 = time.perf_counter()
    Nk, S = sparse_start_stats(X.T.tocsr(), sp.identity(n, format="csr"), 1e-7)
    st, _ = sparse_m_step(Nk, S, None, setup, 1.01, 1.01)
    ops = sparse_operands(st, setup.fp_b, setup.fn_b, setup.w_b, True)
    t_m = time.perf_counter() - t0
    off = ops.c + np.log(Nk / Nk.sum())
    Xs = X[:sample]
    nk = np.asarray((Xs @ block_onehot(ids, 1)).toarray())
    pairs = float((Xs @ np.diff(ops.dD.indptr).astype(np.float64)).sum())
    t0 = time.perf_counter()
    sparse_e_step_block(Xs, nk, ops, off)
    t_e = time.perf_counter() - t0
    return {
        "n": n,
        "m_step_s": t_m,
        "e_step_s_extrapolated": t_e * n / sample,
        "pair_visits_per_view": pairs / sample,
        "ns_per_pair": 1e9 * t_e / pairs,
        "rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }


def dask_overhead(n: int, iters: int) -> None:
    """The same fit locally and with a ``LocalCluster`` (2 worker processes): s/iteration."""
    from distributed import Client, LocalCluster

    from bmmplace.model.base import ConvergenceWarning
    from bmmplace.model.mixture import BernoulliMixture

    X = route_fim(n)
    out = {}
    with (
        LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        for name, kw in (("local", {}), ("dask LocalCluster, 2 workers", {"client": client})):
            m = BernoulliMixture("views", max_iter=iters, tol=0.0)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                m.fit(X, **kw)
            out[name] = (m, time.perf_counter() - t0)
    (a, ta), (b, tb) = out.values()
    rel = float(np.max(np.abs(a.lower_bounds_ - b.lower_bounds_) / np.abs(a.lower_bounds_)))
    for name, (m, t) in out.items():
        print(f"  {name}: {np.median(m.iter_times_[1:]):.3f} s/iteration, whole fit {t:.1f} s")
    ratio = np.median(b.iter_times_[1:]) / np.median(a.iter_times_[1:])
    print(f"  dask / local per iteration: {ratio:.2f}x; lower bounds agree to {rel:.1e} (relative)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-n", type=int, default=128_000, help="largest number of views (doubling from 1,000)")
    ap.add_argument("--quick", action="store_true", help="N ≤ 8,000")
    ap.add_argument("--storage", default="auto", choices=("auto", "dense", "sparse"), help="model.storage")
    ap.add_argument(
        "--e-step",
        default="auto",
        choices=("auto", "exact", "truncated"),
        help="model.e_step (auto: truncated from 20k)",
    )
    ap.add_argument("--queries", type=int, default=2048, help="working views matched per size")
    ap.add_argument("--iters", type=int, default=10, help="EM iterations (max_iter, tol 0)")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--probe", help="comma-separated sizes: one E-step pass on a sample, extrapolated")
    ap.add_argument("--probe-child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--dask", type=int, help="views of a fit timed locally and on a LocalCluster")
    args = ap.parse_args()
    if args.dask:
        print(f"{args.dask:,} views, BernoulliMixture('views', max_iter={args.iters}, tol=0):")
        dask_overhead(args.dask, args.iters)
        return
    if args.probe_child:
        print(json.dumps(probe(args.probe_child)))
        return
    if args.probe:
        print(f"{'views N':>9} | {'M-step s':>8} | {'E-step s (extrapolated)':>23} | pair visits/view | ns/pair | RSS")
        for n in (int(v) for v in args.probe.split(",")):
            res = subprocess.run([sys.executable, __file__, "--probe-child", str(n)], capture_output=True, text=True)
            if res.returncode != 0:
                print(f"{n:>9} | failed: {res.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(res.stdout.strip().splitlines()[-1])
            print(
                f"{n:>9,} | {r['m_step_s']:>8.2f} | {r['e_step_s_extrapolated']:>23.1f} | "
                f"{r['pair_visits_per_view']:>16,.0f} | {r['ns_per_pair']:>7.0f} | {r['rss_gib']:.2f} GiB",
                flush=True,
            )
        return
    if args.child:
        print(json.dumps(child(args.child, args.storage, args.queries, args.iters, args.e_step)))
        return
    top = min(args.max_n, 8_000) if args.quick else args.max_n
    sizes = []
    n = 1_000
    while n <= top:
        sizes.append(n)
        n *= 2
    print(f"route FIM: {N_FEATURES} features, ~{BITS} bits a view, {KEEP:.0%} kept from view to view; ")
    print(
        f"BernoulliMixture('views', max_iter={args.iters}, tol=0, storage={args.storage}, e_step={args.e_step}); "
        f"{os.cpu_count()} cores"
    )
    print(
        f"{'views N':>9} | {'s/iter':>8} | {'peak RSS':>9} | {'queries/s':>9} | {'recall':>6} | "
        "stored θ / FIM nnz | path"
    )
    rows = {}
    for n in sizes:
        cmd = [sys.executable, __file__, "--child", str(n), "--storage", args.storage, "--e-step", args.e_step]
        cmd += ["--queries", str(args.queries), "--iters", str(args.iters)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            print(f"{n:>9} | failed: {res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode}")
            break
        r = json.loads(res.stdout.strip().splitlines()[-1])
        rows[n] = r
        print(
            f"{n:>9,} | {r['s_per_iter']:>8.3f} | {r['rss_gib']:>5.2f} GiB | {r['queries_per_s']:>9,.0f} | "
            f"{r['recall']:>6.3f} | {r['theta_stored'] / r['fim_nnz']:>18.2f} | {r['storage']}",
            flush=True,
        )
    print()
    if 8_000 in rows and 64_000 in rows:
        a, b = rows[8_000], rows[64_000]
        print(
            f"64k vs 8k: time per iteration {b['s_per_iter'] / a['s_per_iter']:.1f}x, peak RSS "
            f"{b['rss_gib'] / a['rss_gib']:.1f}x (targets <= 10x; linear is 8x)"
        )
    if 128_000 in rows:
        r = rows[128_000]
        print(f"128k: peak RSS {r['rss_gib']:.2f} GiB (target <= 8 GiB); matching {r['queries_per_s']:,.0f} queries/s")
        print("      (target >= 2,000)")
    big = max(rows) if rows else None
    if big:
        r = rows[big]
        print(f"largest ({big:,}): fit {r['fit_s']:.1f} s, peak RSS after the fit {r['rss_fit_gib']:.2f} GiB")


if __name__ == "__main__":
    main()
