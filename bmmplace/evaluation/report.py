"""The report of a run: the paper's figures as PNGs and one self-contained ``report.html``.

This module owns ``RUN_DIR/report/``: ``bmmplace report RUN_DIR`` reads the artifacts of a
finished run (``fim.h5``, ``matches.h5``, ``features.h5``, ``metrics.json`` and, when the run
was evaluated with ``--combinations``, ``combinations.h5``/``.csv``) and writes

* ``fim_<sensor>.png`` and, with several sensors, ``fim_all.png`` — the Feature Incidence
  Matrix of each sensor and of all together (Fig. 5): features × places, a black pixel is a
  one, rows grouped by block with the block's label and bit count.
  Tall matrices are max-pooled over rows (within each block)
  to at most ``FIM_MAX_ROWS`` pixel rows, so a pixel is black when any of its bits is set;
  the title says by how much; a block of a few bits is drawn with its rows repeated up to
  ``FIM_MIN_BLOCK_SHARE`` of the height (noted in the title);
* ``posterior_<view>.png`` — the posterior over the reference places of a chosen working view,
  one panel per sensor combination (Fig. 6), the true places shaded;
* ``pr_curves.png`` — precision–recall curves of every combination, baseline and raw-data peer;
* ``trajectory.png`` — x, y of the reference and working poses, each working view coloured by
  whether its best place is a true place (only when the views have poses);
* ``report.html`` — those pictures with ``metrics.json`` and the combination table, linking
  the PNGs by relative paths, so the folder can be copied or served as it is.

Pictures are drawn on ``matplotlib.figure.Figure`` objects (the Agg canvas), never through
pyplot's global state.
"""

from __future__ import annotations

import html
import io
import json
import logging
import math
import re
from pathlib import Path

import numpy as np
from matplotlib.ticker import MaxNLocator
from tqdm import tqdm

from bmmplace import schema
from bmmplace.errors import ArtifactError, rerun

log = logging.getLogger(__name__)

__all__ = [
    "write_report",
    "plot_fim",
    "plot_posteriors",
    "plot_pr_curves",
    "plot_trajectory",
    "REPORT_DIR",
    "FIM_MAX_ROWS",
]

REPORT_DIR = "report"
FIM_MAX_ROWS = 900  # pixel rows of a FIM picture at most (rows are max-pooled above this)
FIM_MAX_COLS = 1200  # pixel columns at most (places are max-pooled above this)
FIM_MIN_BLOCK_SHARE = 0.06  # a block is drawn at least this share of the picture's height
DPI = 110
MAX_WRONG_LINES = 60  # trajectory: draw a line to the best place of at most this many wrong views


# --------------------------------------------------------------------------- helpers


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, dpi=DPI, format="png")
    schema.replace_atomically(path, buf.getvalue(), "picture")
    return path


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("_") or "view"


def _pool(mat: np.ndarray, factor: int, axis: int) -> np.ndarray:
    """Max-pool a boolean matrix by ``factor`` along ``axis`` (the last group may be short)."""
    if factor <= 1:
        return mat
    n = mat.shape[axis]
    starts = np.arange(0, n, factor)
    return np.maximum.reduceat(mat.astype(np.uint8), starts, axis=axis).astype(bool)


# --------------------------------------------------------------------------- Fig. 5


def plot_fim(path, fim, row_blocks, *, title: str) -> Path:
    """Features × places binary image of ``fim`` (sparse, features × places), grouped by block.

    ``row_blocks``: the block label of every row (rows of one block must be contiguous, as in
    ``fim.h5``).  Returns ``path``.
    """
    import scipy.sparse as sp

    M = sp.csr_matrix(fim).astype(bool)
    labels = np.asarray(row_blocks, dtype=object)
    n_rows, n_places = M.shape
    order = list(dict.fromkeys(labels.tolist()))
    factor = max(1, math.ceil(n_rows / FIM_MAX_ROWS))
    cfactor = max(1, math.ceil(n_places / FIM_MAX_COLS))
    natural = {b: math.ceil(int((labels == b).sum()) / factor) for b in order}
    # A block of a few bits beside thousands would be one invisible pixel row (Table I has 9):
    # repeat its rows up to a minimum share of the picture, and say so in the title.
    min_rows = math.ceil(FIM_MIN_BLOCK_SHARE * sum(natural.values())) if len(order) > 1 else 0
    parts, spans, start, enlarged = [], [], 0, False
    for b in order:
        idx = np.flatnonzero(labels == b)
        f_b = factor
        if 0 < natural[b] < min_rows:
            # Pooled less (or not at all), then rows repeated: small blocks keep their detail.
            f_b = max(1, len(idx) // min_rows)
            enlarged = True
        part = _pool(M[idx].toarray(), f_b, axis=0)
        part = _pool(part, cfactor, axis=1)
        if 0 < part.shape[0] < min_rows:
            part = np.repeat(part, math.ceil(min_rows / part.shape[0]), axis=0)
        parts.append(part)
        spans.append((b, start, start + part.shape[0], len(idx), float(M[idx].mean()) if len(idx) else 0.0))
        start += part.shape[0]
    img = np.vstack(parts) if parts else np.zeros((0, n_places), bool)
    height = 2.2 + 4.6 * min(1.0, max(0.35, img.shape[0] / 300))
    fig = _figure(9.0, height)
    ax = fig.add_axes([0.25, 0.12, 0.70, 0.78])
    ax.imshow(
        img,
        aspect="auto",
        cmap="Greys",
        interpolation="nearest",
        vmin=0,
        vmax=1,
        extent=(-0.5, n_places - 0.5, img.shape[0] - 0.5, -0.5),
    )
    for i, (_b, a, _e, _n, _dens) in enumerate(spans):
        if i:
            ax.axhline(a - 0.5, color="tab:red", lw=1.0)
    ax.set_yticks([(a + e - 1) / 2 for _, a, e, _, _ in spans])
    ax.set_yticklabels([f"{b}\n{n} bits, {100 * dens:.1f}% ones" for b, _, _, n, dens in spans], fontsize=8)
    ax.set_xlabel("reference place (view index)" + (f", {cfactor} per pixel" if cfactor > 1 else ""))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("binary features, grouped by block")
    notes = []
    if factor > 1 or cfactor > 1:
        notes.append(
            f"max-pooled: {factor} feature rows" + (f" × {cfactor} places" if cfactor > 1 else "") + " per pixel"
        )
    if enlarged:
        notes.append(f"blocks under {FIM_MIN_BLOCK_SHARE:.0%} of the height drawn enlarged")
    pooled = f"\n({'; '.join(notes)})" if notes else ""
    ax.set_title(f"{title}: {n_rows} features × {n_places} places{pooled}", fontsize=10)
    return _save(fig, Path(path))


# --------------------------------------------------------------------------- Fig. 6


def plot_posteriors(path, panels, truth_row, *, title: str) -> Path:
    """One panel per combination: posterior over the reference places of one working view.

    ``panels``: list of ``(name, posterior (n_places,), best_place)``; ``truth_row``: bool
    (n_places,) marking the true places (shaded green).
    """
    n = max(1, len(panels))
    truth_row = np.asarray(truth_row, dtype=bool)
    n_places = len(truth_row)
    height = max(3.2, 1.2 + 1.05 * n)
    fig = _figure(10.0, height)
    gs = fig.add_gridspec(n, 1, left=0.33, right=0.97, top=1 - 0.65 / height, bottom=0.6 / height, hspace=0.25)
    true_idx = np.flatnonzero(truth_row)
    x = np.arange(n_places)
    ax0 = None
    for i, (name, post, best) in enumerate(panels):
        ax = fig.add_subplot(gs[i, 0], sharex=ax0)
        ax0 = ax0 or ax
        for t in true_idx:
            ax.axvspan(t - 0.5, t + 0.5, color="tab:green", alpha=0.25, lw=0)
        p = np.asarray(post, dtype=float)
        ax.fill_between(x, p, step="mid", color="tab:blue", alpha=0.8, lw=0)
        ax.plot(x, p, drawstyle="steps-mid", color="tab:blue", lw=0.8)
        ok = bool(truth_row[best]) if 0 <= best < n_places else False
        ax.plot(
            [best],
            [p[best] if 0 <= best < n_places else 0],
            marker="v",
            ms=7,
            color="tab:green" if ok else "tab:red",
            ls="none",
        )
        ax.set_ylim(0, 1.08)
        ax.set_yticks([0, 0.5, 1])
        ax.tick_params(labelsize=7)
        verdict = "right" if ok else ("wrong" if len(true_idx) else "no true place")
        name = name.replace(" + ", " +\n") if len(name) > 30 else name
        ax.text(
            -0.06,
            0.5,
            f"{name}\nbest {best} ({verdict}), P={p[best]:.2f}" if 0 <= best < n_places else name,
            transform=ax.transAxes,
            ha="right",
            va="center",
            fontsize=8,
        )
        if i < len(panels) - 1:
            ax.tick_params(labelbottom=False)
    if ax0 is not None:
        ax0.set_xlim(-0.5, n_places - 0.5)
        ax0.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("reference place (view index); green: true places, ▼ best place")
        fig.text(0.02, 0.5, "posterior P(V = i | V_obs), eq. 4", rotation=90, va="center", fontsize=9)
    fig.suptitle(title, fontsize=11, y=1 - 0.2 / height)
    return _save(fig, Path(path))


# --------------------------------------------------------------------------- PR curves


def plot_pr_curves(path, curves, *, title: str) -> Path:
    """``curves``: list of ``(label, recall, precision, kind)``, kind ``mixture``/``run``/``peer``/baseline.

    Two panels when the table has both: (a) whole sensors, their subsets and the baselines;
    (b) single feature types and groups of them (labels holding ``/``); the run is drawn in both.
    """
    from matplotlib import colormaps

    run = [c for c in curves if c[3] == "run"]
    base = [c for c in curves if c[3] not in ("mixture", "run")]
    sensors = [c for c in curves if c[3] == "mixture" and "/" not in c[0]]
    types = [c for c in curves if c[3] == "mixture" and "/" in c[0]]
    panels = [("(a) sensors and baselines", sensors + run + base)]
    if types:
        panels.append(("(b) feature types", types + run))
    if not sensors and not base:
        panels = [("", types + run)]
    top = max([float(np.nanmax(r)) for _, r, _, _ in curves if len(r) and not np.isnan(r).all()] or [1.0])
    n_leg = max(math.ceil(len(items) / 2) for _, items in panels)
    width, ax_h, leg_h = 6.2 * len(panels) + 0.6, 4.6, 0.5 + 0.19 * n_leg
    height = 1.3 + ax_h + leg_h
    fig = _figure(width, height)
    cmap = colormaps["tab20"]
    styles = ["--", ":", "-.", (0, (5, 1, 1, 1))]
    for k, (name, items) in enumerate(panels):
        ax = fig.add_axes([(0.7 + 6.2 * k) / width, (leg_h + 0.5) / height, 5.3 / width, ax_h / height])
        n_mix = n_base = n_peer = 0
        peer_colours = colormaps["Dark2"]
        for label, r, p, kind in items:
            x, y = np.r_[0.0, r], np.r_[p[:1] if len(p) else [1.0], p]
            if kind == "run":
                ax.plot(x, y, drawstyle="steps-post", lw=2.6, color="black", label=label + "  (the run)")
            elif kind == "peer":
                # Raw-data peers (evaluation.peers): coloured dash-dot, apart from the grey FIM baselines.
                ax.plot(
                    x, y, drawstyle="steps-post", lw=1.5, ls="-.", color=peer_colours(n_peer % 8), label=f"peer {label}"
                )
                n_peer += 1
            elif kind == "mixture":
                ax.plot(x, y, drawstyle="steps-post", lw=1.4, color=cmap(n_mix % 20), label=label)
                n_mix += 1
            else:
                ax.plot(
                    x,
                    y,
                    drawstyle="steps-post",
                    lw=1.5,
                    ls=styles[n_base % len(styles)],
                    color="dimgray",
                    label=f"baseline {label}",
                )
                n_base += 1
        # Recall stops at recall@1 (every view accepted): zoom to it rather than leave [r, 1] empty.
        ax.set_xlim(0, min(1.0, 1.08 * top + 0.02))
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.grid(alpha=0.3)
        ax.set_title(name, fontsize=10, loc="left")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.55 / ax_h), ncol=2, fontsize=7.5, frameon=False)
    fig.suptitle(title, fontsize=11, y=1 - 0.15 / height)
    return _save(fig, Path(path))


# --------------------------------------------------------------------------- trajectory


def plot_trajectory(path, ref_poses, work_poses, best_place, truth, *, title: str) -> Path:
    """Reference path and working views coloured by a right / wrong best place."""
    ref = np.asarray(ref_poses, dtype=float)
    work = np.asarray(work_poses, dtype=float)
    truth = np.asarray(truth, dtype=bool)
    best = np.asarray(best_place, dtype=np.int64)
    has = truth.any(axis=1)
    ok = np.zeros(len(best), dtype=bool)
    valid = (best >= 0) & (best < truth.shape[1])
    ok[valid] = truth[np.flatnonzero(valid), best[valid]]
    span = np.ptp(np.vstack([ref[:, :2], work[:, :2]]), axis=0) + 1e-9
    aspect = float(np.clip(span[1] / span[0], 0.35, 1.6))
    height = 1.4 + 7.0 * aspect
    fig = _figure(9.0, height)
    ax = fig.add_axes([0.09, 0.6 / height, 0.62, 1 - 1.0 / height])
    ax.plot(ref[:, 0], ref[:, 1], "-", color="0.75", lw=1.0, zorder=1)
    ax.plot(ref[:, 0], ref[:, 1], ".", color="0.55", ms=2.5, zorder=1, label=f"reference views ({len(ref)})")
    wrong = has & ~ok
    # A line from each wrong view to its best place, while there are few enough to follow.
    draw_lines = int(wrong.sum()) <= MAX_WRONG_LINES
    for i in np.flatnonzero(wrong & valid if draw_lines else np.zeros(len(best), bool)):
        ax.plot(
            [work[i, 0], ref[best[i], 0]],
            [work[i, 1], ref[best[i], 1]],
            "-",
            color="tab:red",
            lw=0.4,
            alpha=0.35,
            zorder=2,
        )
    groups = [
        (ok, "tab:green", f"right best place ({int(ok.sum())})"),
        (wrong, "tab:red", f"wrong best place ({int(wrong.sum())})" + (", line to it" if draw_lines else "")),
        (~has, "tab:orange", f"no true place in the reference ({int((~has).sum())})"),
    ]
    for sel, color, label in groups:
        if sel.any():
            ax.scatter(work[sel, 0], work[sel, 1], s=12, color=color, zorder=3, label=label, edgecolors="none")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=11)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    return _save(fig, Path(path))


# --------------------------------------------------------------------------- the report


def _read_metrics(run_dir: Path) -> dict:
    p = run_dir / "metrics.json"
    if not p.exists():
        raise ArtifactError(
            "metrics.json not found", path=p, hint=f"run `bmmplace run -o {run_dir}` (or `bmmplace evaluate`) first"
        )
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as err:
        raise ArtifactError(f"cannot read metrics.json: {err}", path=p, hint=rerun("evaluate")) from err


def _recorded_evaluate(metrics: dict) -> dict:
    """The run's ``evaluate`` section as recorded in metrics.json, keys it lacks from the schema."""
    from bmmplace.config import section_defaults

    return section_defaults("evaluate", metrics.get("provenance", {}).get("config", {}).get("evaluate", {}))


def _truth_of_run(run_dir: Path, metrics: dict, query_ids, place_ids):
    """The run's ground truth, rebuilt from the config recorded in ``metrics.json``."""
    from bmmplace.pipeline import Context
    from bmmplace.stages.evaluate import load_truth

    cfg = metrics.get("provenance", {}).get("config", {})
    ctx = Context(
        cfg={"evaluate": _recorded_evaluate(metrics), "dataset": {"ground_truth": cfg.get("dataset.ground_truth")}},
        run_dir=run_dir,
        progress=False,
    )
    return load_truth(ctx, query_ids, place_ids)


def _poses(run_dir: Path):
    from bmmplace.stages.extract import read_sequence

    with schema.open_artifact(run_dir / "features.h5", "features") as f:
        ref, work = read_sequence(f, "reference"), read_sequence(f, "working")
    rp, wp = np.asarray(ref["poses"], float), np.asarray(work["poses"], float)
    if rp.size == 0 or wp.size == 0 or not (np.isfinite(rp[:, :2]).all() and np.isfinite(wp[:, :2]).all()):
        return None, None
    return rp, wp


def _fmt_cell(value) -> str:
    if value is None or value == "":
        return ""
    if isinstance(value, float) or (isinstance(value, str) and re.fullmatch(r"-?\d+\.\d+(e-?\d+)?", value)):
        v = float(value)
        return "n/a" if math.isnan(v) else f"{v:.3f}"
    return str(value)


def _html_table(header, rows) -> str:
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>"]
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(_fmt_cell(c))}</td>" for c in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


_CSS = """body{font-family:sans-serif;max-width:1150px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:90%}td,th{border:1px solid #ccc;padding:3px 8px}
th{background:#eee}td{text-align:right}td:first-child{text-align:left}
img{max-width:100%;border:1px solid #ddd;margin:.5em 0}figure{margin:1.5em 0}
figcaption{color:#555;font-size:90%}pre{background:#f6f6f6;padding:1em;overflow:auto;font-size:80%}"""


def write_report(run_dir, *, queries=None, progress: bool = False) -> Path:
    """Write ``RUN_DIR/report/`` (the PNGs and ``report.html``); returns the HTML file's path.

    ``queries``: working views (positions or ids) given a posterior panel; None takes
    ``evaluate.report_queries`` of the run, else three views (``combinations.choose_queries``).
    """
    from bmmplace.evaluation.combinations import choose_queries, read_combinations
    from bmmplace.stages.build_fim import read_fim
    from bmmplace.stages.match import read_matches

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ArtifactError(
            "run directory not found", path=run_dir, hint="give the -o/--out directory of a finished `bmmplace run`"
        )
    metrics = _read_metrics(run_dir)
    with schema.open_artifact(run_dir / "fim.h5", "fim") as f:
        d = read_fim(f)
    with schema.open_artifact(run_dir / "matches.h5", "matches") as g:
        m = read_matches(g)
    out = run_dir / REPORT_DIR
    try:
        out.mkdir(exist_ok=True)
    except OSError as err:
        from bmmplace.errors import RunError

        raise RunError(
            f"cannot create the report folder: {err.strerror or err}",
            path=out,
            hint="check that the run directory is writable",
        ) from err
    for old in [
        *out.glob("fim_*.png"),
        *out.glob("posterior_*.png"),
        out / "pr_curves.png",
        out / "trajectory.png",
        out / "combinations.csv",
        out / "combinations.md",
    ]:
        old.unlink(missing_ok=True)  # pictures of an earlier report of this run
    run_key = metrics.get("provenance", {}).get("cache_key")
    combos = read_combinations(run_dir)
    if combos is not None and combos["cache_key"] != run_key:
        log.warning(
            "%s is from another evaluation than metrics.json; left out of the report "
            "(rerun `bmmplace evaluate --combinations`)",
            run_dir / "combinations.h5",
        )
        combos = None
    if combos is not None:
        truth = np.asarray(combos["truth"], dtype=bool)
        source = metrics.get("truth_source", "")
    else:
        truth, source = _truth_of_run(run_dir, metrics, m["query_ids"], m["place_ids"])
        if truth is None:
            # Unlabelled data: the pictures still show the FIM and the posteriors, without truth.
            truth = np.zeros((len(m["query_ids"]), len(m["place_ids"])), dtype=bool)
    n_q, n_p = truth.shape
    figures: list[tuple[str, str, str]] = []  # (section, file name, caption)

    # Fig. 5: the FIM of each sensor and of all together.
    sensors = list(dict.fromkeys(d["sensor"]))
    fblock = np.asarray(d["feature_block"], dtype=object)
    fsensor = np.asarray(d["sensor"], dtype=object)
    for s in sensors:
        rows = np.flatnonzero(fsensor == s)
        name = f"fim_{_slug(s)}.png"
        plot_fim(out / name, d["fim"][rows], fblock[rows], title=f"FIM of {s}")
        figures.append(("fim", name, f"Feature Incidence Matrix of {s} (Fig. 5): features × reference places."))
    if len(sensors) > 1 or not figures:
        plot_fim(out / "fim_all.png", d["fim"], fblock, title="FIM of all sensors")
        figures.append(("fim", "fim_all.png", "The FIM of all sensors together, rows grouped by block."))

    # Fig. 6: posterior over the places for chosen working views, one panel per combination.
    wanted = queries
    if wanted is None:
        wanted = _recorded_evaluate(metrics)["report_queries"]
    picks = choose_queries(n_q, truth, wanted, m["query_ids"])
    run_post = np.exp(m["log_posterior"] - m["log_posterior"].max(axis=1, keepdims=True)) if n_p else None
    for q in tqdm(picks, disable=not progress, desc="posterior pictures", unit="view"):
        panels = []
        stored = [] if combos is None else list(np.asarray(combos["posterior_rows"]).tolist())
        if combos is not None and q in stored:
            at = stored.index(q)
            for slab, row in enumerate(np.asarray(combos["posterior_of"]).tolist()):
                name = str(combos["names"][row]) + ("  (the run)" if combos["status"][row] == "from run" else "")
                panels.append((name, combos["posterior"][slab, at], int(combos["best_place"][row, q])))
        else:
            if combos is not None:
                log.warning(
                    "working view %d has no stored posterior per combination; showing the run's only "
                    "(set evaluate.report_queries and rerun `bmmplace evaluate --combinations`)",
                    q,
                )
            p = run_post[q] / run_post[q].sum()
            panels.append(("the run (all blocks)", p, int(m["best_place"][q])))
        name = f"posterior_{q:04d}_{_slug(Path(str(m['query_ids'][q])).stem)}.png"
        plot_posteriors(
            out / name,
            panels,
            truth[q],
            title=f"Posterior over the reference places for working view {q} (id {m['query_ids'][q]})",
        )
        figures.append(
            (
                "posterior",
                name,
                f"Working view {q} (id {m['query_ids'][q]}): eq. 4 posterior per "
                f"sensor combination (Fig. 6); shaded: its true places.",
            )
        )

    # PR curves of every combination and baseline (the run's own curve when there is no table).
    from bmmplace.evaluation.metrics import evaluate_matches

    curves = []
    if combos is not None:
        for i, c in enumerate(combos["curves"]):
            if c is None:
                continue
            kind = "run" if combos["status"][i] == "from run" else str(combos["methods"][i])
            curves.append((str(combos["names"][i]), np.asarray(c["recall"]), np.asarray(c["precision"]), kind))
    else:
        _, c = evaluate_matches(
            m["log_posterior"],
            truth,
            confidence=m["confidence"],
            p_new=m["p_new"] if _recorded_evaluate(metrics)["use_p_new"] else None,
            return_curve=True,
        )
        curves.append(("all blocks", np.asarray(c["recall"]), np.asarray(c["precision"]), "run"))
        from bmmplace.evaluation.peers import read_peers

        peers = read_peers(run_dir)
        # Only peers of this metrics.json (a stale peers.h5 of another evaluation is left out).
        wanted = set(metrics.get("baselines") or {})
        for i, name in enumerate(peers["names"] if peers is not None else []):
            c = peers["curves"][i]
            if str(name) in wanted and len(c["recall"]):
                curves.append((str(name), np.asarray(c["recall"]), np.asarray(c["precision"]), "peer"))
    if curves and not all(np.isnan(r).all() for _, r, _, _ in curves):
        plot_pr_curves(
            out / "pr_curves.png",
            curves,
            title=f"Precision–recall over the confidence ({n_q} working views, ground truth: {source})",
        )
        figures.append(
            (
                "pr",
                "pr_curves.png",
                "Precision–recall curves: accepting a working view when its "
                "confidence is above a threshold; FIM baselines grey dashed, "
                "raw-data peers coloured dash-dot.",
            )
        )

    # Trajectory: right / wrong best place of the run along the working sequence.
    rp, wp = _poses(run_dir)
    if rp is not None and len(rp) == n_p and len(wp) == n_q:
        plot_trajectory(
            out / "trajectory.png",
            rp,
            wp,
            m["best_place"],
            truth,
            title="Working views by their best place (the run, all blocks)",
        )
        figures.append(
            (
                "trajectory",
                "trajectory.png",
                "Reference path (grey) and working views, green where "
                "the best place is a true place, red where it is not.",
            )
        )
    else:
        log.info("report: no poses, no trajectory picture")

    if combos is not None:
        # Copies beside report.html, so the folder links only to its own files.
        from bmmplace.evaluation.combinations import write_text_atomic

        for name in ("combinations.csv", "combinations.md"):
            write_text_atomic(out / name, (run_dir / name).read_text(encoding="utf-8"))
    html_path = out / "report.html"
    _write_html(html_path, run_dir, metrics, combos, figures)
    log.info("report: %d pictures and %s", len(figures), html_path)
    return html_path


def _write_html(path: Path, run_dir: Path, metrics: dict, combos, figures) -> None:
    keys = [k for k in metrics if k not in ("provenance",)]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>bmmplace report: {html.escape(str(run_dir))}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>bmmplace report: <code>{html.escape(str(run_dir))}</code></h1>",
        "<h2>Metrics of the run</h2>",
        _html_table(["metric", "value"], [(k, metrics[k]) for k in keys]),
    ]
    parts.append("<h2>Sensor combinations and baselines</h2>")
    if combos is not None:
        header = [
            "combination",
            "method",
            "bits",
            "recall@1",
            "recall@5",
            "recall@10",
            "AUC-PR",
            "recall@100% precision",
            "seconds",
            "status",
        ]
        rows = [
            (
                r["name"],
                r["method"],
                r["n_bits"],
                r["recall_at_1"],
                r["recall_at_5"],
                r["recall_at_10"],
                r["auc_pr"],
                r["recall_at_100_precision"],
                r["seconds"],
                r["status"],
            )
            for r in combos["rows"]
        ]
        parts.append(_html_table(header, rows))
        parts.append(
            "<p>“from run”: the run's own fit of every block (<code>matches.h5</code>). "
            'The same table: <a href="combinations.csv">combinations.csv</a>, '
            '<a href="combinations.md">combinations.md</a>.</p>'
        )
    else:
        parts.append(
            "<p>Not computed: rerun with <code>bmmplace evaluate --combinations</code> "
            "(or <code>bmmplace run … --combinations</code>).</p>"
        )
    titles = {
        "fim": "Feature Incidence Matrices (Fig. 5)",
        "posterior": "Posteriors per combination (Fig. 6)",
        "pr": "Precision–recall",
        "trajectory": "Trajectory",
    }
    for section, title in titles.items():
        mine = [f for f in figures if f[0] == section]
        if not mine:
            continue
        parts.append(f"<h2>{html.escape(title)}</h2>")
        for _, name, caption in mine:
            parts.append(
                f'<figure><img src="{html.escape(name)}" alt="{html.escape(caption)}">'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            )
    prov = metrics.get("provenance", {})
    parts.append(
        "<h2>Provenance</h2><details><summary>config and inputs of the evaluation</summary>"
        f"<pre>{html.escape(json.dumps(prov, indent=2))}</pre></details>"
    )
    parts.append("</body></html>")
    from bmmplace.evaluation.combinations import write_text_atomic

    write_text_atomic(path, "\n".join(parts) + "\n")
