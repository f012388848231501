"""Sensor combinations (Fig. 6) and baselines: one table over subsets of the FIM's blocks.

This module owns ``combinations.csv``, ``combinations.md`` and ``combinations.h5`` in the run
directory.  For each subset of the FIM's row blocks it fits the mixture on those rows only
(the run's ``model`` section and seed), matches the working views by eq. 4 (the run's
``match`` section) and scores them against the run's ground truth (the run's ``evaluate``
section), as the ``train-em``/``match``/``evaluate`` stages do for the whole FIM.  The
baselines of ``bmmplace.evaluation.baselines`` are scored on the same rows and added to the table.
The ``evaluate`` stage calls ``write_combinations`` when ``evaluate.combinations`` is true,
so the table is cached and invalidated with ``metrics.json``.

Which subsets (``evaluate.combination_blocks``)
-----------------------------------------------
A *unit* is a block (``laser/lines``), a sensor (``camera1``: all its blocks) or a group of
them joined by ``+`` (``laser/lines+laser/boundary+laser/hu``).

* A list of units: every non-empty subset of the units (2^n − 1 rows).
* ``null`` (default), a bounded scheme that answers the paper's question per sensor and per
  laser feature type without 2^(number of blocks) fits:

  1. every non-empty subset of the *sensors* (``camera1``, ``camera2``, ``laser``; each with
     all its blocks) — the paper's Fig. 6 combinations;
  2. for every sensor with several feature types: each type alone, and all its types but one
     (leave-one-out ablation);
  3. the paper's three laser types together (``lines``, ``boundary``, ``hu``; Section III),
     alone and, when the run has cameras, with every camera.

  That is at most 2^s − 1 + 2t + 2 rows (s sensors, t laser types): 19 for two cameras and
  five laser types, 12 for a laser alone.  Subsets with the same blocks are listed once.

Either way at most ``evaluate.max_combinations`` subsets are fitted (a ``ConfigError``
otherwise).  The subset with every block of the FIM is the run itself: its row is read from
``matches.h5`` rather than fitted again (same data, config and seed give the same fit) —
unless the run re-scored its matches by the scans' geometry (``match.verify``), which belongs
to no block: then that subset is fitted and matched as the others are, so every row scores
the blocks alone.

Baselines (``evaluate.baselines``) are rows on all of the FIM's rows; with
``evaluate.baselines_per_subset`` also on every subset.

A subset that cannot be fitted for a reason known from its data alone (no bits, or no bit
set in any reference view: ``unfittable``) keeps its row with empty figures and the reason in
``status``.  Any other error while fitting or matching a subset propagates and the stage
fails: a table must not hide a broken fit behind an exit code of 0.
"""

from __future__ import annotations

import csv
import io
import itertools
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bmmplace import schema
from bmmplace.errors import ConfigError, setting
from bmmplace.evaluation.baselines import baseline_scores, check_names

log = logging.getLogger(__name__)

__all__ = [
    "Subset",
    "plan_subsets",
    "subset_name",
    "write_combinations",
    "read_combinations",
    "write_text_atomic",
    "table_markdown",
    "choose_queries",
    "TABLE_COLUMNS",
    "PAPER_LASER_TYPES",
]

CSV_NAME = "combinations.csv"
MD_NAME = "combinations.md"
H5_NAME = "combinations.h5"

# Section III: the laser feature types of the paper (Table I lines, Table II boundary, Hu moments).
PAPER_LASER_TYPES = ("lines", "boundary", "hu")

TABLE_COLUMNS = (
    "name",
    "method",
    "n_bits",
    "recall_at_1",
    "recall_at_5",
    "recall_at_10",
    "auc_pr",
    "recall_at_100_precision",
    "n_queries",
    "n_queries_with_match",
    "seconds",
    "status",
    "blocks",
)
METRIC_COLUMNS = ("recall_at_1", "recall_at_5", "recall_at_10", "auc_pr", "recall_at_100_precision")

# Above this many (queries × places) values per row, combinations.h5 keeps the posterior of
# the report's chosen working views only (the full matrices of ~20 rows would not stay small).
FULL_POSTERIOR_LIMIT = 4_000_000


@dataclass(frozen=True)
class Subset:
    name: str
    blocks: tuple[str, ...]


# --------------------------------------------------------------------------- planning


def _sensor(block: str) -> str:
    return block.split("/", 1)[0]


def subset_name(blocks, all_blocks) -> str:
    """``camera1 + laser/lines+boundary+hu``: a sensor with every block is named alone."""
    chosen = set(blocks)
    parts = []
    for sensor in dict.fromkeys(_sensor(b) for b in all_blocks):
        mine = [b for b in all_blocks if _sensor(b) == sensor]
        have = [b for b in mine if b in chosen]
        if not have:
            continue
        if len(have) == len(mine):
            parts.append(sensor)
        else:
            parts.append(sensor + "/" + "+".join(b.split("/", 1)[1] for b in have))
    return " + ".join(parts)


def _resolve_unit(unit, available: list[str]) -> tuple[str, ...]:
    if not isinstance(unit, str) or not unit.strip():
        raise ConfigError(
            f"evaluate.combination_blocks holds {unit!r}, not a block or sensor name",
            path="config",
            hint=f"e.g. {setting('evaluate.combination_blocks', '[camera1, laser/lines]')}",
        )
    out: list[str] = []
    for part in unit.split("+"):
        part = part.strip()
        hits = [b for b in available if b == part or _sensor(b) == part]
        if not hits:
            raise ConfigError(
                f"evaluate.combination_blocks names {part!r}, which this run's FIM does not have",
                path="config",
                hint=f"available blocks: {', '.join(available) or 'none'}",
            )
        out += [h for h in hits if h not in out]
    return tuple(out)


def _auto_units(available: list[str]) -> list[tuple[str, ...]]:
    sensors = list(dict.fromkeys(_sensor(b) for b in available))
    by_sensor = {s: tuple(b for b in available if _sensor(b) == s) for s in sensors}
    out: list[tuple[str, ...]] = []
    # 1. Every non-empty subset of the sensors (Fig. 6).
    for r in range(1, len(sensors) + 1):
        for combo in itertools.combinations(sensors, r):
            out.append(tuple(b for s in combo for b in by_sensor[s]))
    # 2. Each feature type alone, and leave-one-out, for a sensor of several types.
    for s in sensors:
        blocks = by_sensor[s]
        if len(blocks) < 2:
            continue
        out += [(b,) for b in blocks]
        if len(blocks) > 2:
            out += [tuple(x for x in blocks if x != b) for b in blocks]
    # 3. The paper's laser: lines + boundary + hu, alone and with every camera.
    paper = tuple(b for b in by_sensor.get("laser", ()) if b.split("/", 1)[1] in PAPER_LASER_TYPES)
    if paper:
        out.append(paper)
        cams = tuple(b for s in sensors if s != "laser" for b in by_sensor[s])
        if cams:
            out.append(cams + paper)
    return out


def plan_subsets(available, spec=None, max_subsets: int = 64) -> list[Subset]:
    """The subsets of FIM blocks to evaluate (see the module docstring), in a stable order.

    ``available``: the FIM's block labels in row order; ``spec``: ``evaluate.combination_blocks``.
    Blocks within a subset keep the FIM's order; subsets keep the order of the module
    docstring's scheme (or of the units, by number of units), the full set last.
    """
    available = list(available)
    if spec is None:
        candidates = _auto_units(available)
    else:
        if isinstance(spec, str) or not isinstance(spec, (list, tuple)) or not spec:
            raise ConfigError(
                f"evaluate.combination_blocks must be null or a non-empty list, not {spec!r}",
                path="config",
                hint=f"e.g. {setting('evaluate.combination_blocks', '[camera1, laser]')}",
            )
        units = [_resolve_unit(u, available) for u in spec]
        n = 2 ** len(units) - 1
        if n > max_subsets:
            raise ConfigError(
                f"evaluate.combination_blocks gives {n} subsets, more than evaluate.max_combinations ({max_subsets})",
                path="config",
                hint="name fewer units (a sensor counts as one), or raise evaluate.max_combinations",
            )
        candidates = []
        for r in range(1, len(units) + 1):
            for combo in itertools.combinations(units, r):
                candidates.append(tuple(b for u in combo for b in u))
    order = {b: i for i, b in enumerate(available)}
    seen, subsets = set(), []
    for c in candidates:
        key = tuple(sorted(set(c), key=order.__getitem__))
        if key and key not in seen:
            seen.add(key)
            subsets.append(key)
    full = tuple(available)
    subsets.sort(key=lambda s: s == full)  # stable: the plan's order, the run's own set last
    if len(subsets) > max_subsets:
        raise ConfigError(
            f"{len(subsets)} subsets of blocks, more than evaluate.max_combinations ({max_subsets})",
            path="config",
            hint="raise evaluate.max_combinations or list units in evaluate.combination_blocks",
        )
    return [Subset(subset_name(s, available), s) for s in subsets]


# --------------------------------------------------------------------------- one row


def _metrics_row(name: str, method: str, blocks, n_bits: int, metrics: dict | None, seconds, status: str) -> dict:
    row = {
        "name": name,
        "method": method,
        "n_bits": int(n_bits),
        "seconds": seconds,
        "status": status,
        "blocks": ";".join(blocks),
    }
    for key in (*METRIC_COLUMNS, "n_queries", "n_queries_with_match"):
        row[key] = None if metrics is None else metrics.get(key)
    return row


def unfittable(X) -> str | None:
    """Why a subset of rows cannot be fitted at all, or None: the only failures that become a row.

    These are properties of the data, known before fitting: a subset with no bits, or one in
    which no reference view has any bit set.  Any other error in fitting or matching a subset
    is a real failure and propagates (the run stops, nothing is hidden in the table).
    """
    if X.shape[1] == 0:
        return "no bits in these blocks"
    if X.nnz == 0:
        return "no reference view has a bit set in these blocks"
    return None


def _fit_and_match(
    X, Xq, blocks, cfg: dict, mcfg: dict, place_poses=None, place_sequence=None
) -> tuple[np.ndarray, np.ndarray]:
    """train-em and match for one subset of rows, as the stages do: (log posterior, p_new)."""
    from bmmplace.stages.train_em import fit_model

    model, cal, Z = fit_model(X, blocks, cfg, place_poses, place_sequence=place_sequence)
    out = cal.match(model, Z, Xq, mcfg)
    logp = np.asarray(out["log_posterior"], dtype=np.float64)
    p_new = np.asarray(out.get("p_new", np.zeros(len(logp))), dtype=np.float64)
    return logp, p_new


def choose_queries(n_queries: int, truth=None, wanted=None, query_ids=None) -> list[int]:
    """Working views given a posterior panel: ``wanted`` (indices or ids), else three.

    The default picks three views evenly spread (at 1/6, 1/2, 5/6) over the working views that
    have a true place — the paper shows three working views (Fig. 6 a-c).  ``wanted`` entries
    are view ids when they equal one, otherwise 0-based positions among the working views.
    """
    if wanted is None:
        pool = np.arange(n_queries)
        if truth is not None:
            has = np.flatnonzero(np.asarray(truth, dtype=bool).any(axis=1))
            pool = has if len(has) else pool
        if len(pool) == 0:
            return []
        picks = [pool[min(len(pool) - 1, int(f * len(pool)))] for f in (1 / 6, 1 / 2, 5 / 6)]
        return [int(p) for p in dict.fromkeys(picks)]
    if isinstance(wanted, (str, int)):
        wanted = [wanted]
    ids = [str(q) for q in (query_ids or [])]
    out = []
    for w in wanted:
        s = str(w).strip()
        if s in ids:
            out.append(ids.index(s))
            continue
        try:
            i = int(s)
        except ValueError:
            raise ConfigError(
                f"working view {s!r} is neither a view id nor a position",
                path="config",
                hint=f"give positions 0..{n_queries - 1} or ids such as {', '.join(ids[:3])}",
            ) from None
        if not 0 <= i < n_queries:
            raise ConfigError(
                f"working view position {i} is out of range", path="config", hint=f"give positions 0..{n_queries - 1}"
            )
        out.append(i)
    return list(dict.fromkeys(out))


# --------------------------------------------------------------------------- the table


def _fit_task(job, shared) -> tuple[np.ndarray, np.ndarray, float]:
    """Worker task: ``_fit_and_match`` of one subset, with the seconds it took."""
    X, Xq, blocks = job
    cfg, mcfg, place_poses, place_sequence = shared
    t0 = time.perf_counter()
    logp, p_new = _fit_and_match(X, Xq, blocks, cfg, mcfg, place_poses, place_sequence)
    return logp, p_new, time.perf_counter() - t0


def write_combinations(ctx, *, truth, source: str, cache_key: str, peers: dict | None = None) -> list[dict]:
    """Fit, match and score every subset and baseline; write the table files; return the rows.

    ``truth`` (queries × places) and ``source`` come from ``evaluate.load_truth``;
    ``cache_key`` is the key of the ``metrics.json`` written alongside, stored in
    ``combinations.h5`` so the report can tell a stale table from a current one.  ``peers``:
    the raw-data peers already scored (``peers.run_peers``), one row each (method ``peer``).
    """
    from bmmplace.evaluation.metrics import evaluate_matches, evaluate_scores
    from bmmplace.model.posterior import place_neighbourhood
    from bmmplace.stages.build_fim import read_fim
    from bmmplace.stages.match import read_matches

    cfg, ecfg = ctx.cfg, ctx.cfg["evaluate"]
    baselines = check_names(ecfg["baselines"])
    with schema.open_artifact(ctx.path("build-fim"), "fim") as f:
        d = read_fim(f)
    with schema.open_artifact(ctx.path("match"), "matches") as g:
        run_match = read_matches(g)
        verified = "extra" in g and "verify_overlap" in g["extra"]
    fim, work = d["fim"], d["working"]
    fblock = np.asarray(d["feature_block"], dtype=object)
    available = list(dict.fromkeys(d["feature_block"]))
    subsets = plan_subsets(available, ecfg["combination_blocks"], ecfg["max_combinations"])
    n_q, n_p = work.shape[1], fim.shape[1]
    radius = ecfg["radius_m"] if source.startswith("poses") else None
    ks = tuple(ecfg["recall_ks"])
    use_p_new = ecfg["use_p_new"]
    from bmmplace.stages.match import match_config

    mcfg = match_config(cfg, n_p, d.get("place_poses"), d.get("place_sequence"))
    near = place_neighbourhood(d.get("place_poses"), cfg["match"].get("confidence_radius_m"))

    keep_all = n_q * n_p <= FULL_POSTERIOR_LIMIT
    post_rows = (
        np.arange(n_q)
        if keep_all
        else np.asarray(choose_queries(n_q, truth, ecfg["report_queries"], d["query_ids"]), dtype=np.int64)
    )

    rows, curves, best, conf, posts, post_of = [], [], [], [], [], []

    def add(row, metrics_curve, logp_or_scores, confidence, is_posterior):
        rows.append(row)
        curves.append(metrics_curve)
        if logp_or_scores is None:
            best.append(np.full(n_q, -1, dtype=np.int64))
            conf.append(np.full(n_q, np.nan))
            return
        s = np.asarray(logp_or_scores, dtype=np.float64)
        best.append(
            np.argmax(np.where(np.isnan(s), -np.inf, s), axis=1).astype(np.int64) if n_p else np.full(n_q, -1, np.int64)
        )
        conf.append(np.asarray(confidence, dtype=np.float64))
        if is_posterior:
            lp = s[post_rows]
            with np.errstate(under="ignore"):
                p = np.exp(lp - lp.max(axis=1, keepdims=True))
            posts.append((p / p.sum(axis=1, keepdims=True)).astype(np.float32))
            post_of.append(len(rows) - 1)

    def score_mixture(logp, p_new):
        from bmmplace.evaluation.metrics import posterior_confidence

        pn = p_new if use_p_new else None
        m, c = evaluate_matches(logp, truth, p_new=pn, near=near, radius_m=radius, ks=ks, return_curve=True)
        return m, c, posterior_confidence(logp, pn, near)

    def score_baseline(name, R, Q):
        s = baseline_scores(name, R, Q)
        m, c = evaluate_scores(s, truth, radius_m=radius, ks=ks, return_curve=True)
        return m, c, s, s.max(axis=1) if n_p else np.zeros(n_q)

    full = tuple(available)
    # The subsets' fits are independent: they run on the workers of ``parallel`` (each fit
    # seeded by the run's seed alone, so the table is the same for any engine or job count)
    # and come back in subset order.
    masks = {sub.name: np.isin(fblock, sub.blocks) for sub in subsets}
    from_run = {sub.name for sub in subsets if sub.blocks == full and not verified}
    why_not = {sub.name: unfittable(fim[masks[sub.name]].T.tocsr()) for sub in subsets if sub.name not in from_run}
    to_fit = [sub for sub in subsets if sub.name not in from_run and why_not[sub.name] is None]
    from bmmplace.parallel import Engine

    with Engine(cfg) as engine:
        fits = engine.imap(
            _fit_task,
            [(fim[masks[s.name]].T.tocsr(), work[masks[s.name]].T.tocsr(), fblock[masks[s.name]]) for s in to_fit],
            shared=(cfg, mcfg, d["place_poses"], d.get("place_sequence")),
        )
        for sub in tqdm(subsets, disable=not ctx.progress, desc="combinations", unit="subset"):
            n_bits = int(masks[sub.name].sum())
            t0 = time.perf_counter()
            fit_seconds = 0.0
            if sub.name in from_run:
                logp, p_new = run_match["log_posterior"], run_match["p_new"]
                status = "from run"
            else:
                why = why_not[sub.name]
                if why is not None:
                    log.warning("combination %s: not fitted: %s", sub.name, why)
                    add(
                        _metrics_row(sub.name, "mixture", sub.blocks, n_bits, None, None, f"failed: {why}"),
                        None,
                        None,
                        None,
                        False,
                    )
                    continue
                logp, p_new, fit_seconds = next(fits)
                t0 = time.perf_counter()
                status = "ok"
            m, c, confidence = score_mixture(logp, p_new)
            seconds = None if status == "from run" else round(fit_seconds + time.perf_counter() - t0, 3)
            add(_metrics_row(sub.name, "mixture", sub.blocks, n_bits, m, seconds, status), c, logp, confidence, True)
            log.info("combination %-40s %5d bits  recall@1 %s", sub.name, n_bits, _fmt(m.get("recall_at_1")))

    targets = [Subset(subset_name(full, available), full)]
    if ecfg["baselines_per_subset"]:
        targets = [s for s in subsets if s.blocks != full] + targets
    for sub in targets:
        mask = np.isin(fblock, sub.blocks)
        R, Q = fim[mask].T.tocsr(), work[mask].T.tocsr()
        for name in baselines:
            t0 = time.perf_counter()
            m, c, s, confidence = score_baseline(name, R, Q)
            add(
                _metrics_row(
                    f"{name} ({sub.name})",
                    name,
                    sub.blocks,
                    int(mask.sum()),
                    m,
                    round(time.perf_counter() - t0, 3),
                    "ok",
                ),
                c,
                s,
                confidence,
                False,
            )

    for name, r in (peers or {}).items():
        label = name + (f" on {r['metrics']['front_end']}" if r["metrics"].get("front_end") else "")
        add(
            _metrics_row(f"{label} (raw data)", "peer", (), 0, r["metrics"], round(float(r["seconds"]), 3), "ok"),
            r["curve"],
            None,
            None,
            False,
        )
        best[-1], conf[-1] = np.asarray(r["best_place"], np.int64), np.asarray(r["confidence"], np.float64)

    _write_csv(ctx.run_dir / CSV_NAME, rows)
    write_text_atomic(ctx.run_dir / MD_NAME, table_markdown(rows, source=source) + "\n")
    arrays = {
        "cache_key": np.asarray([cache_key], dtype=object),
        "names": np.asarray([r["name"] for r in rows], dtype=object),
        "methods": np.asarray([r["method"] for r in rows], dtype=object),
        "blocks": np.asarray([r["blocks"] for r in rows], dtype=object),
        "status": np.asarray([r["status"] for r in rows], dtype=object),
        "n_bits": np.asarray([r["n_bits"] for r in rows], dtype=np.int64),
        "query_ids": np.asarray(d["query_ids"], dtype=object),
        "place_ids": np.asarray(d["place_ids"], dtype=object),
        "truth": np.asarray(truth, dtype=bool),
        "best_place": np.asarray(best, dtype=np.int64).reshape(len(rows), n_q),
        "confidence": np.asarray(conf, dtype=np.float64).reshape(len(rows), n_q),
        "posterior": (np.stack(posts) if posts else np.zeros((0, len(post_rows), n_p), np.float32)),
        "posterior_of": np.asarray(post_of, dtype=np.int64),
        "posterior_rows": np.asarray(post_rows, dtype=np.int64),
    }
    for i, c in enumerate(curves):
        arrays[f"pr_{i:03d}_recall"] = np.asarray([] if c is None else c["recall"], dtype=np.float64)
        arrays[f"pr_{i:03d}_precision"] = np.asarray([] if c is None else c["precision"], dtype=np.float64)
    schema.write_checkpoint(ctx.run_dir / H5_NAME, arrays)
    log.info("combinations: %d rows -> %s", len(rows), ctx.run_dir / CSV_NAME)
    return rows


def _fmt(value) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.3f}"


def table_markdown(rows: list[dict], *, source: str | None = None) -> str:
    """The combination table as Markdown: one line per subset and per baseline."""
    head = ["combination", "method", "bits", "recall@1", "recall@5", "recall@10", "AUC-PR", "recall@100%P", "s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|"]
    for r in rows:
        cells = [r["name"] + (" *" if r.get("status") == "from run" else ""), r["method"], str(r["n_bits"])]
        cells += [_fmt(_num(r.get(k))) for k in METRIC_COLUMNS]
        sec = _num(r.get("seconds"))
        cells.append("" if sec is None or math.isnan(sec) else f"{sec:.1f}")
        if str(r.get("status", "")).startswith("failed"):
            cells[3] = f"failed: {r['status'][len('failed: ') :][:60]}"
        lines.append("| " + " | ".join(cells) + " |")
    n_q = next((r.get("n_queries") for r in rows if r.get("n_queries") not in (None, "")), None)
    n_m = next((r.get("n_queries_with_match") for r in rows if r.get("n_queries_with_match") not in (None, "")), None)
    note = "\n\n\\* the run itself (`matches.h5`)."
    if n_q is not None:
        note += f" {n_q} working views, {n_m} with a true place"
        note += f" (ground truth: {source})." if source else "."
    return "\n".join(lines) + note


def _num(value):
    if value is None or value == "":
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _atomic(path: Path, write) -> None:
    """``write(file)`` into memory, then ``schema.replace_atomically``: one ``RunError`` on failure."""
    buf = io.StringIO(newline="")
    write(buf)
    schema.replace_atomically(path, buf.getvalue().encode("utf-8"), "file")


def write_text_atomic(path: Path, text: str) -> None:
    _atomic(Path(path), lambda fh: fh.write(text))


def _write_csv(path: Path, rows: list[dict]) -> None:
    def write(fh):
        w = csv.DictWriter(fh, fieldnames=list(TABLE_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow(
                {
                    k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]))
                    for k in TABLE_COLUMNS
                }
            )

    _atomic(Path(path), write)


def read_combinations(run_dir) -> dict | None:
    """``combinations.h5`` and the CSV's rows of a run directory, or None when absent.

    Returns the arrays of ``combinations.h5`` plus ``rows`` (the CSV as dicts) and
    ``curves`` (one dict of ``recall``/``precision`` per row, None for a failed row).
    """
    run_dir = Path(run_dir)
    arrays = schema.read_checkpoint(run_dir / H5_NAME)
    if arrays is None or not (run_dir / CSV_NAME).exists():
        return None
    with (run_dir / CSV_NAME).open(newline="") as fh:
        arrays["rows"] = list(csv.DictReader(fh))
    n = len(arrays["names"])
    arrays["curves"] = []
    for i in range(n):
        r, p = arrays.get(f"pr_{i:03d}_recall"), arrays.get(f"pr_{i:03d}_precision")
        arrays["curves"].append(None if r is None or len(r) == 0 else {"recall": r, "precision": p})
    arrays["cache_key"] = str(arrays["cache_key"][0]) if len(arrays.get("cache_key", [])) else None
    return arrays
