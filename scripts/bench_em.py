"""Benchmark of the Bernoulli mixture's EM and of eq. 4 matching on synthetic sparse FIMs.

Every ratio is measured in this one run against a reference run in the same process:
  * a plain reference EM written below (scipy.sparse products in float64, the same maths:
    noise channel, Beta prior, same start), at the large size; the lower bounds must agree to
    1e-6 relative;
  * stepmix's Bernoulli mixture (if importable) at the small size, from the same start,
    and the reference EM again there (same 1e-6 check);
  * the sparse-gather bound: one ``X @ W`` (views × components) with the best kernel here;
  * matching throughput: working views per second against the large model.

    .venv/bin/python scripts/bench_em.py            # 10,000 × 50,000, M = 500 and 2,000 × 20,000, M = 200
    .venv/bin/python scripts/bench_em.py --quick    # sizes divided by 5
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc
import warnings

import numpy as np
import scipy.sparse as sp
from scipy.special import logsumexp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from bmmplace.model.base import Chunks, ConvergenceWarning  # noqa: E402
from bmmplace.model.base import start_responsibilities as start_resp
from bmmplace.model.mixture import BernoulliMixture  # noqa: E402
from bmmplace.model.posterior import match_views  # noqa: E402

A, B = 1.01, 1.01  # Beta prior
FP, FN = 0.001, 0.5  # detector channel used by both implementations


def synthetic_fim(n, N, ones, M, rng):
    """Views drawn from M planted places: 70 % of a view's bits from its place, 30 % at random."""
    protos = [rng.choice(N, ones, replace=False) for _ in range(M)]
    label = rng.integers(M, size=n)
    rows, cols = [], []
    k_own = int(0.7 * ones)
    for i in range(n):
        c = np.unique(
            np.concatenate([rng.choice(protos[label[i]], k_own, replace=False), rng.integers(N, size=ones - k_own)])
        )
        rows.append(np.full(c.size, i))
        cols.append(c)
    r, c = np.concatenate(rows), np.concatenate(cols)
    X = sp.csr_matrix((np.ones(r.size, np.uint8), (r, c)), shape=(n, N))
    return X, label, protos


def queries(protos, n, N, ones, rng):
    label = rng.integers(len(protos), size=n)
    dense = np.zeros((n, N), np.uint8)
    for i in range(n):
        dense[i, rng.choice(protos[label[i]], int(0.5 * ones), replace=False)] = 1
        dense[i, rng.integers(N, size=int(0.2 * ones))] = 1
    return sp.csr_matrix(dense)


def reference_em(X, R0, iters):
    """Plain EM (eqs. 1-3) with the channel and Beta prior: float64, Θ as M × N, no tricks."""
    X = X.astype(np.float64)
    n = X.shape[0]
    R = R0.astype(np.float64)
    Nk = R.sum(axis=0)
    S = (X.T @ R).T  # M × N
    theta = np.clip((S + A - 1) / (Nk[:, None] + A + B - 2), 1e-6, 1 - 1e-6)
    lbs, times = [], []
    for _ in range(iters):
        t0 = time.perf_counter()
        if lbs:  # M-step (nested channel E-step)
            Nk = R.sum(axis=0)
            S = (X.T @ R).T
            p = FP + theta * (1 - FP - FN)
            r1 = theta * (1 - FN) / p
            r0 = theta * FN / (1 - p)
            T = r0 * Nk[:, None] + (r1 - r0) * S
            theta = np.clip((T + A - 1) / (Nk[:, None] + A + B - 2), 1e-6, 1 - 1e-6)
        alpha = (Nk + 10 * np.finfo(float).eps) / (Nk + 10 * np.finfo(float).eps).sum()
        p = FP + theta * (1 - FP - FN)
        L = X @ (np.log(p) - np.log(1 - p)).T + np.log(1 - p).sum(axis=1) + np.log(alpha)
        ln = logsumexp(L, axis=1)
        R = np.exp(L - ln[:, None])
        prior = ((A - 1) * np.log(theta) + (B - 1) * np.log(1 - theta)).sum()
        lbs.append((ln.sum() + prior) / n)
        times.append(time.perf_counter() - t0)
    return np.array(lbs), np.array(times)


def initial_resp(X, M, rng):
    """One hard start shared by every implementation: k-means++ seeding on Hamming distance."""
    return start_resp(X.astype(np.float32).tocsr(), M, np.random.default_rng(0), "kmeans++", np.float32)


STORAGE = "auto"


def fit_ours(X, R0, iters, precision="float32", threads=0):
    m = BernoulliMixture(
        R0.shape[1],
        storage=STORAGE,
        noise="fixed",
        false_positive=FP,
        false_negative=FN,
        beta_prior=(A, B),
        max_iter=iters,
        tol=0.0,
        precision=precision,
        threads=threads,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X, initial_resp=R0)
    return m


def peak(fn):
    tracemalloc.start()
    out = fn()
    _, pk = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, pk / 2**20


def gather_bound(X, M, repeats=3):
    """Best time of one X @ W (W: N × M float32): single-threaded scipy and our threaded chunks."""
    W = np.random.default_rng(0).random((X.shape[1], M), dtype=np.float32)
    X32 = X.astype(np.float32)
    single = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        X32 @ W
        single.append(time.perf_counter() - t0)
    ch = Chunks(X32, os.cpu_count() or 1, with_transpose=False)
    thr = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ch.map(lambda b: b @ W, ch.blocks)
        thr.append(time.perf_counter() - t0)
    ch.close()
    return float(np.median(single)), float(np.median(thr))


def stepmix_per_iter(X, R0, iters):
    """stepmix's Bernoulli mixture from our start R0: (median E + M seconds, fit-based seconds).

    Each ``_e_step`` / ``_m_step`` call is timed; iteration k costs E_k + M_k, and the median
    over iterations 2..iters is quoted (the first pays page faults, as ours does).  The
    fit-based figure is (fit time − start − final E-step) / iterations.  Its start is R0
    (patched in for its k-means start, which is not part of an iteration), and it runs with
    all BLAS threads.
    """
    try:
        from stepmix.stepmix import StepMix
    except ImportError as err:
        print(f"  stepmix: not importable ({err}); ratio skipped (.venv/bin/pip install stepmix)")
        return None
    Xd = X.toarray().astype(np.float64)
    model = StepMix(
        n_components=R0.shape[1],
        measurement="binary",
        max_iter=iters,
        n_init=1,
        abs_tol=0.0,
        rel_tol=0.0,
        verbose=0,
        random_state=0,
        progress_bar=0,
    )
    log = {"e": [], "m": [], "init": []}

    def timed(key, fn):
        def run(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            log[key].append(time.perf_counter() - t0)
            return out

        return run

    def same_start(Xa, random_state):
        model.log_resp_ = np.log(np.clip(R0.astype(np.float64), 1e-15, 1 - 1e-15))
        model.weights_ = np.ones(R0.shape[1]) / R0.shape[1]
        model._initialize_parameters_measurement(Xa, random_state)

    model._initialize_parameters = timed("init", same_start)
    model._e_step = timed("e", model._e_step)
    model._m_step = timed("m", model._m_step)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(Xd)
    t_fit = time.perf_counter() - t0
    e, m = np.asarray(log["e"]), np.asarray(log["m"])
    per = e[:iters] + m[:iters]  # the last E-step is stepmix's final bound
    fit_based = (t_fit - sum(log["init"]) - e[iters:].sum()) / iters
    return float(np.median(per[1:])), float(fit_based), float(np.median(e[1:iters])), float(np.median(m[1:]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="sizes divided by 5")
    ap.add_argument("--iters", type=int, default=4, help="EM iterations timed per implementation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--small-only", action="store_true", help="only the small size (the stepmix comparison)")
    ap.add_argument(
        "--storage", default="auto", choices=("auto", "dense", "sparse"), help="model.storage of ours (default auto)"
    )
    args = ap.parse_args()
    global STORAGE
    STORAGE = args.storage
    rng = np.random.default_rng(args.seed)
    div = 5 if args.quick else 1
    large = (10_000 // div, 50_000 // div, 250, 500 // div)
    small = (2_000 // div, 20_000 // div, 250, 200 // div)
    print(f"threads: {os.cpu_count()}   iterations timed: {args.iters} (medians, first one excluded)")

    # ---------------- large: ours vs the plain reference EM, gather bound, matching
    n, N, ones, M = large
    X, _, protos = synthetic_fim(n, N, ones, M, rng)
    if args.small_only:
        small_only(args, small, rng)
        return
    print(f"\nlarge FIM: {n} places × {N} features, {X.nnz / n:.0f} ones per place, M = {M}")
    R0 = initial_resp(X, M, rng)
    ours, mem_ours = peak(lambda: fit_ours(X, R0, args.iters))
    (ref_lb, ref_t), mem_ref = peak(lambda: reference_em(X, R0, args.iters))
    ours1 = fit_ours(X, R0, args.iters, threads=1)
    t_all = float(np.median(ours.iter_times_[1:]))
    t_one = float(np.median(ours1.iter_times_[1:]))
    t_ours = min(t_all, t_one)
    t_ref = float(np.median(ref_t[1:]))
    rel = np.max(np.abs(ours.lower_bounds_ - ref_lb) / np.abs(ref_lb))
    print(
        f"  ours (float32, fused Theta pass, sparse Z), {os.cpu_count()} threads: {t_all:.3f} s/iteration, "
        f"peak {mem_ours:.0f} MiB"
    )
    print(f"  ours, 1 thread (model.threads=1):   {t_one:.3f} s/iteration")
    print(f"  reference EM (float64 scipy):       {t_ref:.3f} s/iteration, peak {mem_ref:.0f} MiB")
    print(
        f"  speed-up per iteration: {t_ref / t_all:.1f}x with {os.cpu_count()} threads, {t_ref / t_one:.1f}x "
        f"with 1 (target >= 5x)"
    )
    print(
        f"  lower bounds: ours {ours.lower_bounds_[-1]:.8f}, reference {ref_lb[-1]:.8f}, "
        f"max relative difference {rel:.2e} (target <= 1e-6)"
    )
    g1, gt = gather_bound(X, M)
    g = min(g1, gt)
    print(
        f"  sparse-gather bound X @ W: {g1:.3f} s single-threaded, {gt:.3f} s threaded; "
        f"an iteration costs {t_ours / g:.2f}x the best gather"
    )

    nq = 1000 // div
    Q = queries(protos, nq, N, ones, rng)
    Z = ours.predict_proba(X)
    match_views(ours, Z, Q[:10], {"prior": "uniform"})  # warm the cached operands
    ts = []
    for _ in range(3):
        t0 = time.perf_counter()
        out = match_views(ours, Z, Q, {"prior": "uniform"})
        ts.append(time.perf_counter() - t0)
    tm = float(np.median(ts))
    assert np.allclose(logsumexp(out["log_posterior"], axis=1), 0.0)
    print(
        f"  matching {nq} working views against {n} places (M = {M}): {tm:.3f} s, "
        f"{nq / tm:.0f} views/s (target >= 2000)"
    )

    small_only(args, small, rng)


def small_only(args, small, rng):
    """The small size: ours at each precision and thread count, the reference EM, stepmix."""
    # ---------------- small: ours vs stepmix and the reference EM
    n, N, ones, M = small
    X, _, _ = synthetic_fim(n, N, ones, M, rng)
    print(f"\nsmall FIM: {n} places × {N} features, {X.nnz / n:.0f} ones per place, M = {M}")
    R0 = initial_resp(X, M, rng)
    ref_lb, ref_t = reference_em(X, R0, args.iters)
    best = None
    # What model.precision auto takes here (the E-step's gather; a sparse Θ itself is float64).
    probe = BernoulliMixture(M, storage=STORAGE)
    auto = probe._choose_dtype(N, M, probe._sparse_for(M, N))
    for prec in ("float32", "float64"):
        for t in (0, 1):
            m = fit_ours(X, R0, args.iters, precision=prec, threads=t)
            ti = float(np.median(m.iter_times_[1:]))
            if prec == str(auto) and t == 0:
                default = (ti, "sparse" if m.sparse_theta_ is not None else "dense")
            rel = float(np.max(np.abs(m.lower_bounds_ - ref_lb) / np.abs(ref_lb)))
            ok = rel <= 1e-6
            print(
                f"  ours {prec}, {t or os.cpu_count()} thread(s): {ti:.4f} s/iteration, lower bound vs reference "
                f"EM: max relative difference {rel:.2e}{'' if ok else ' (fails 1e-6: not counted)'}"
            )
            if ok and (best is None or ti < best[0]):
                best = (ti, prec, t or os.cpu_count())
    t_ref = float(np.median(ref_t[1:]))
    print(f"  reference EM (float64 scipy): {t_ref:.4f} s/iteration")
    g1, gt = gather_bound(X, M)
    print(f"  sparse-gather bound X @ W (float32): {g1:.4f} s single-threaded, {gt:.4f} s threaded")
    t_small, prec, thr = best
    print(f"  default precision here: {auto} (model.precision auto); Θ storage {default[1]}")
    print(
        f"  ours, fastest within 1e-6 of the reference: {t_small:.4f} s/iteration ({prec}, {thr} thread(s)), "
        f"{t_small / min(g1, gt):.2f}x the best gather"
    )
    sm = stepmix_per_iter(X, R0, args.iters)
    if sm is not None:
        ts, tf, te, tm_ = sm
        print(
            f"  stepmix (same start, {args.iters} iterations; median of its timed E-step + M-step over "
            f"iterations 2..{args.iters}): {ts:.3f} s/iteration (E {te:.3f} s, M {tm_:.3f} s); "
            f"from its fit time: {tf:.3f} s/iteration"
        )
        print(
            f"  speed-up per iteration vs stepmix: {ts / t_small:.1f}x (fit-time based {tf / t_small:.1f}x; "
            f"target >= 10x); with the default precision ({auto}, all threads): {ts / default[0]:.1f}x"
        )


if __name__ == "__main__":
    main()
