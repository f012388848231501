"""Maps for nightly runs: build a map once, match each night's log against it, grow it.

A map is the reference side of a run alone — features, binary blocks with their Algorithm 1
databases, the FIM and the fitted, calibrated model — kept in a generation folder of a map
directory whose manifest (``map.json``) names the generation in use (layout: ``schema``).

* ``build``: extract → binarise → build-fim → train-em over the reference sequence of the config.
* A run against a map (``map_context``) extracts, binarises and matches only its working
  sequence; the reference side is read from the map's artifacts, never recomputed, after
  ``check_config`` has refused a map whose bit definitions or model differ from the config.
* ``extend``: the working views of a matched run (all, or those whose ``p_new`` says they are
  new) become new places: the feature databases are continued (Algorithm 1 over the new frames,
  ``featuredb.continue_database``), the FIM is stacked again over the grown blocks, the model is
  fitted from a warm start (the old components' responsibilities, one new component per new
  place) for at most ``map.extend_max_iter`` EM iterations, and calibrated again (block
  weights, new-place model, noise channel re-estimated).  With one component per place the
  views start of a refit is already close to the warm one; what the warm start buys is that a
  few iterations suffice (``scripts/bench_maps.py`` measures recall and AUC-PR against a map
  built from scratch).
  Everything is written into a new generation; only then is the manifest replaced, so an
  interrupted extend leaves the previous map as it was.

The map's history (``map info``) records what was added from where.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from bmmplace import schema
from bmmplace.errors import ArtifactError, ConfigError, flag
from bmmplace.pipeline import Context, RunLock, artifact_key, run_all

log = logging.getLogger(__name__)

# Config sections a map fixes, by the artifact that records them (``pipeline.STAGES``).
FIXED = {
    "features.h5": ("seed", "extract"),
    "binary.h5": ("seed", "binarise"),
    "fim.h5": ("fim",),
    "model.h5": ("seed", "model"),
}
# Keys that change how fast an artifact is made, not what it holds.
NO_EFFECT = ("extract.chunk_size", "model.threads")


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _recorded_config(path: Path) -> dict:
    attrs = schema.read_attrs(path)
    if attrs is None:
        raise ArtifactError("unreadable map artifact", path=path, hint="rebuild the map with `bmmplace map build`")
    return json.loads(attrs.get("config_json", "{}"))


def open_map(map_dir) -> dict:
    """The manifest of the map at ``map_dir`` (``path``: its generation folder), checked."""
    manifest = schema.read_map_manifest(map_dir)
    for name in schema.MAP_ARTIFACTS:
        kind = schema.KIND_BY_FILE[name].name
        schema.open_artifact(manifest["path"] / name, kind).close()  # refuses another kind or schema
    return manifest


def _first_difference(now, was, prefix: str):
    """The first dotted key whose value differs between two config trees (keys in both only)."""
    if isinstance(now, dict) and isinstance(was, dict):
        for key in sorted(set(now) & set(was)):
            found = _first_difference(now[key], was[key], f"{prefix}.{key}" if prefix else key)
            if found:
                return found
        return None
    if prefix in NO_EFFECT or now == was:
        return None
    return prefix, now, was


def check_config(cfg: dict, gen_dir: Path) -> None:
    """Refuse a map whose bits, FIM or model the config would make differently, naming the key."""
    for name, sections in FIXED.items():
        recorded = _recorded_config(gen_dir / name)
        for dotted in sections:
            if dotted not in recorded:
                continue
            node = cfg
            for part in dotted.split("."):
                node = node[part]
            found = _first_difference(node, recorded[dotted], dotted)
            if found:
                key, now, was = found
                raise ConfigError(
                    f"the config's {key} is {json.dumps(now)}, the map was made with {json.dumps(was)}",
                    path=gen_dir.parent,
                    hint=f"set {key} to the map's value, or build a new map with this config",
                )


def map_context(cfg: dict, map_dir, run_dir, *, progress: bool = True, force: bool = False) -> Context:
    """The context of a run against the map at ``map_dir``: its working sequence alone."""
    manifest = open_map(map_dir)
    check_config(cfg, manifest["path"])
    return Context(
        cfg=cfg, run_dir=Path(run_dir), progress=progress, force=force, map_dir=manifest["path"], roles=("working",)
    )


def _generations(map_dir: Path) -> list[int]:
    out = []
    for p in map_dir.glob("gen-*"):
        try:
            out.append(int(p.name[4:]))
        except ValueError:
            continue
    return sorted(out)


def _fresh_generation(map_dir: Path, number: int) -> Path:
    """An empty folder for generation ``number`` (what an interrupted build or extend left is dropped)."""
    path = map_dir / schema.generation_name(number)
    if path.exists():
        log.info("map: removing %s, left by an interrupted build or extend", path)
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def _prune(map_dir: Path, current: int, keep: int) -> None:
    for number in _generations(map_dir):
        if number <= current - keep or number > current:
            shutil.rmtree(map_dir / schema.generation_name(number), ignore_errors=True)


def _source(cfg: dict, roles: tuple[str, ...]) -> dict:
    d = cfg["dataset"]
    out = {"kind": d["kind"]}
    keys = ("path", "split", "split_end") if d.get("path") not in (None, "") else roles
    for key in keys:
        if d.get(key) not in (None, ""):
            out[key] = d[key]
    return out


def _counts(gen_dir: Path) -> dict:
    with schema.open_artifact(gen_dir / "fim.h5", "fim") as f:
        shape = [int(x) for x in f["fim"]["shape"][()]]
        blocks = schema.read_strings(f, "feature_block")
        names = schema.read_strings(f, "block_names")
    return {"features": shape[0], "places": shape[1], "blocks": {n: blocks.count(n) for n in names}}


# --------------------------------------------------------------------------- build


def build(cfg: dict, map_dir, *, progress: bool = True, force: bool = False) -> dict:
    """``map build``: the reference sequence of ``cfg`` as a new map at ``map_dir``; its manifest."""
    map_dir = Path(map_dir)
    if (map_dir / schema.MAP_MANIFEST).exists() and not force:
        raise ConfigError(
            "already a map",
            path=map_dir,
            hint=f"grow it with `bmmplace map extend`, or rebuild it with {flag('force', 'force=True')}",
        )
    if (
        map_dir.exists()
        and not (map_dir / schema.MAP_MANIFEST).exists()
        and any(p.name not in (".lock",) and not p.name.startswith("gen-") for p in map_dir.iterdir())
    ):
        raise ConfigError("not empty and not a map", path=map_dir, hint="give a new or empty folder as -o")
    with RunLock(map_dir):
        if not (map_dir / schema.MAP_MANIFEST).exists():
            for left in _generations(map_dir):  # what a killed build left: no manifest names it
                shutil.rmtree(map_dir / schema.generation_name(left))
        number = (max(_generations(map_dir)) + 1) if _generations(map_dir) else 1
        gen_dir = _fresh_generation(map_dir, number)
        ctx = Context(cfg=cfg, run_dir=gen_dir, progress=progress, force=True, roles=("reference",))
        t0 = time.perf_counter()
        run_all(ctx, until="train-em")
        shutil.rmtree(gen_dir / ".partial", ignore_errors=True)
        counts = _counts(gen_dir)
        manifest = {
            "schema_version": schema.SCHEMA_VERSION,
            "generation": gen_dir.name,
            "created": _now(),
            "places": counts["places"],
            "history": [
                {
                    "action": "build",
                    "generation": gen_dir.name,
                    "created": _now(),
                    "source": _source(cfg, ("reference",)),
                    "added": counts["places"],
                    "seconds": round(time.perf_counter() - t0, 2),
                    "timings": {k: (None if v is None else round(v, 2)) for k, v in ctx.timings.items()},
                }
            ],
        }
        schema.write_map_manifest(map_dir, manifest)
        _prune(map_dir, number, int(cfg["map"]["keep_generations"]))
    log.info("map: %d places in %s (%s)", counts["places"], map_dir, gen_dir.name)
    return manifest


# --------------------------------------------------------------------------- info


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def info(map_dir) -> str:
    """``map info``: places, sensors and blocks, size, provenance and history of a map."""
    map_dir = Path(map_dir)
    manifest = open_map(map_dir)
    gen_dir = manifest["path"]
    counts = _counts(gen_dir)
    with schema.open_artifact(gen_dir / "model.h5", "model") as h:
        method = np.asarray(h["model"]["method"].asstr()[()]).ravel()[0] if "method" in h["model"] else "?"
        n_comp = int(h["model"]["weights"].shape[0]) if "weights" in h["model"] else -1
    with schema.open_artifact(gen_dir / "features.h5", "features") as f:
        kind = f.attrs.get("dataset_kind", "?")
    sensors = sorted({b.split("/", 1)[0] for b in counts["blocks"]})
    lines = [
        f"map {map_dir}",
        f"  generation:  {manifest['generation']} (created {manifest.get('created')})",
        f"  places:      {counts['places']}",
        f"  sensors:     {', '.join(sensors)} (dataset kind {kind})",
        f"  features:    {counts['features']} FIM rows",
        "  blocks:      " + ", ".join(f"{b} {n}" for b, n in counts["blocks"].items()),
        f"  model:       {method}, {n_comp} components",
        f"  size:        {_size(gen_dir) / 1e6:.1f} MB (generation), {_size(map_dir) / 1e6:.1f} MB "
        f"(all {len(_generations(map_dir))} generations kept)",
        "  provenance:",
    ]
    for name in schema.MAP_ARTIFACTS:
        attrs = schema.read_attrs(gen_dir / name) or {}
        lines.append(
            f"    {name:<12} cache_key {str(attrs.get('cache_key', '?'))[:16]}  bmmplace "
            f"{attrs.get('bmmplace_version', '?')}  created {attrs.get('created', '?')}"
        )
    lines.append("  history:")
    for h in manifest.get("history", []):
        src = h.get("source", {})
        where = ", ".join(f"{k}={v}" for k, v in src.items())
        extra = " (new places only)" if h.get("new_only") else ""
        lines.append(
            f"    {h.get('created')}  {h.get('action'):<6} {h.get('generation')}  +{h.get('added')} places{extra}"
            f"  from {where}  in {h.get('seconds')} s"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------- extend


def _config_of(gen_dir: Path) -> dict:
    """The config sections the map was made with, as one config dict (``FIXED`` and the rest recorded)."""
    cfg: dict = {}
    for name in schema.MAP_ARTIFACTS:
        for dotted, node in _recorded_config(gen_dir / name).items():
            parts = dotted.split(".")
            at = cfg
            for part in parts[:-1]:
                at = at.setdefault(part, {})
            at[parts[-1]] = node
    return cfg


def _read_group(g) -> dict:
    """Every dataset under an HDF5 group, as a nested dict of arrays (strings decoded)."""
    out = {}
    for key, obj in g.items():
        if hasattr(obj, "keys"):
            out[key] = _read_group(obj)
        else:
            out[key] = np.asarray(obj.asstr()[()], dtype=object) if obj.dtype.kind == "O" else obj[()]
    return out


def _take_views(seq: dict, sel: np.ndarray) -> dict:
    """The views ``sel`` of a features.h5 sequence read by ``_read_group`` (ragged and CSR arrays kept in step)."""
    n = len(seq["ids"])

    def take(tree, offsets_of=None):
        out = {}
        for key, v in tree.items():
            if isinstance(v, dict):
                if set(v) == {"data", "offsets"}:  # ragged (schema.write_ragged)
                    off = v["offsets"]
                    rows = [v["data"][off[i] : off[i + 1]] for i in sel]
                    counts = np.array([len(r) for r in rows], np.int64)
                    data = np.concatenate(rows) if len(rows) and counts.sum() else v["data"][:0]
                    out[key] = {"data": data, "offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)}
                else:
                    out[key] = take(v)
            elif key.endswith("_edges") or key == "angles":
                out[key] = v
            elif key.endswith("_offsets"):
                continue  # with its items, below
            elif v.ndim and v.shape[0] == n:
                out[key] = v[sel]
            else:
                out[key] = v
        for key in [k for k in tree if k.endswith("_offsets")]:
            off = np.asarray(tree[key], np.int64)
            stem = key[: -len("_offsets")]
            items = [k for k in tree if k.startswith(stem) and not k.endswith("_offsets") and k != stem + "_edges"]
            counts = off[1:] - off[:-1]
            idx = np.concatenate([np.arange(off[i], off[i + 1]) for i in sel]) if len(sel) else np.zeros(0, np.int64)
            for k in items:
                out[k] = np.asarray(tree[k])[idx]
            out[key] = np.concatenate([[0], np.cumsum(counts[sel])]).astype(np.int64)
        return out

    return take(seq)


def _concat(a: dict, b: dict) -> dict:
    """Two sequences (``_read_group`` trees) one after the other."""
    out = {}
    for key, v in a.items():
        w = b[key]
        if isinstance(v, dict):
            if set(v) == {"data", "offsets"}:
                data = np.concatenate([v["data"], w["data"]])
                out[key] = {
                    "data": data,
                    "offsets": np.concatenate([v["offsets"], w["offsets"][1:] + v["offsets"][-1]]),
                }
            else:
                out[key] = _concat(v, w)
        elif key.endswith("_edges") or key == "angles":
            out[key] = v
        elif key.endswith("_offsets"):
            out[key] = np.concatenate([v, w[1:] + v[-1]]).astype(np.int64)
        else:
            out[key] = np.concatenate([np.asarray(v), np.asarray(w)])
    return out


def _write_tree(group, tree: dict) -> None:
    for key, v in tree.items():
        if isinstance(v, dict):
            _write_tree(group.create_group(key), v)
        else:
            v = np.asarray(v)
            if v.dtype.kind in "OU":
                schema.write_strings(group, key, v.ravel().tolist())
            else:
                group.create_dataset(key, data=v, compression="gzip" if v.size > 4096 else None)


def _unique_ids(existing: list[str], new: list[str], tag: str) -> list[str]:
    """``new`` as place ids; prefixed with ``tag`` when any would repeat an id of the map."""
    have = set(existing)
    if not have.intersection(new) and len(set(new)) == len(new):
        return list(new)
    return [f"{tag}:{v}" for v in new]


def _selected(run_dir: Path, n_work: int, new_only: bool, threshold: float) -> np.ndarray:
    if not new_only:
        return np.arange(n_work)
    with schema.open_artifact(run_dir / "matches.h5", "matches") as g:
        p_new = g["p_new"][()]
    if len(p_new) != n_work:
        raise ArtifactError(
            f"matches.h5 has {len(p_new)} views, features.h5 {n_work}",
            path=run_dir / "matches.h5",
            hint="rerun `bmmplace run --map` on that run directory",
        )
    return np.flatnonzero(p_new >= threshold)


def extend(map_dir, run_dir, *, new_only: bool = False, cfg: dict | None = None, progress: bool = True) -> dict:
    """``map extend``: the working views of ``run_dir`` (a run against this map) as new places."""
    from bmmplace.features.featuredb import continue_database
    from bmmplace.features.laser import hu_vectors, laser_bits, shape_vectors
    from bmmplace.features.vision import whole_image_code
    from bmmplace.features.vocabulary import vocabulary_bits
    from bmmplace.model.base import ConvergenceWarning
    from bmmplace.model.calibration import split_config
    from bmmplace.model.mixture import BernoulliMixture
    from bmmplace.stages.build_fim import assemble, read_fim, scanned_positions
    from bmmplace.stages.train_em import fit_model, read_model, write_model

    map_dir, run_dir = Path(map_dir), Path(run_dir)
    if cfg is None:
        from bmmplace.config import load

        cfg = load(None, [])
    map_cfg = cfg["map"]
    with RunLock(map_dir):
        manifest = open_map(map_dir)
        old_dir: Path = manifest["path"]
        mcfg = _config_of(old_dir)
        run_features = run_dir / "features.h5"
        run_inputs = json.loads((schema.read_attrs(run_features) or {}).get("inputs_json", "{}"))
        if not run_features.exists() or "map:features.h5" not in run_inputs:
            raise ConfigError(
                "not a run against a map (its features.h5 is missing or has the reference side of its own)",
                path=run_dir,
                hint="give the -o of `bmmplace run --map MAP_DIR`",
            )
        run_cfg = _recorded_config(run_features)
        for dotted in ("seed", "extract"):
            found = _first_difference(run_cfg.get(dotted), mcfg.get(dotted), dotted)
            if found:
                raise ConfigError(
                    f"the run's {found[0]} is {json.dumps(found[1])}, the map's {json.dumps(found[2])}",
                    path=run_dir,
                    hint="extend a map only with runs made against it",
                )
        run_key = artifact_key(run_features)
        if any(h.get("run_features_key") == run_key for h in manifest.get("history", [])):
            raise ConfigError(
                "this run's views are already in the map", path=run_dir, hint="extend with another night's run"
            )
        t0 = time.perf_counter()
        with schema.open_artifact(run_features, "features") as f:
            work = _read_group(f["working"])
        n_work = len(work["ids"])
        sel = _selected(run_dir, n_work, new_only, float(map_cfg["new_place_threshold"]))
        if len(sel) == 0:
            log.info(
                "map: no view of %s is new (p_new >= %s): the map is unchanged", run_dir, map_cfg["new_place_threshold"]
            )
            return manifest
        number = int(manifest["generation"][4:]) + 1
        gen_dir = _fresh_generation(map_dir, number)
        new = _take_views(work, sel)

        # features.h5: the map's reference views, then the new ones.
        with schema.open_artifact(old_dir / "features.h5", "features") as f:
            ref = _read_group(f["reference"])
            old_attrs = {k: v for k, v in f.attrs.items() if k.startswith("stat_") or k == "dataset_kind"}
            edges = f["truth/loop_edges"][()] if "truth" in f else np.zeros((0, 2), object)
        n_old = len(ref["ids"])
        new["ids"] = np.asarray(
            _unique_ids([str(x) for x in ref["ids"]], [str(x) for x in new["ids"]], schema.generation_name(number)),
            dtype=object,
        )
        # Each night's poses are in its own frame: its views are a segment of their own, so no
        # verification submap (features.scanmatch) joins scans across the seam.
        ref["segment"] = np.asarray(ref.get("segment", np.zeros(n_old)), dtype=np.int64)
        new["segment"] = np.full(len(new["ids"]), int(ref["segment"].max(initial=-1)) + 1, dtype=np.int64)
        if "rendered_from" in ref:
            # The new views are scanned ones (the map's rendered views stay as they were built).
            new["rendered_from"] = np.full(len(new["ids"]), -1, dtype=np.int64)
        grown = _concat(ref, new)

        def prov_of(name: str, extra: dict) -> schema.Provenance:
            inputs = {f"map:{name}": artifact_key(old_dir / name), "run:features.h5": run_key, **extra}
            return schema.Provenance(config=_recorded_config(old_dir / name), inputs=inputs)

        def fill_features(f):
            _write_tree(f.create_group("reference"), grown)
            t = f.create_group("truth")
            e = np.asarray(edges, dtype=object).reshape(-1, 2)
            t.create_dataset("loop_edges", data=e, dtype=schema.STR, shape=e.shape)
            schema.write_strings(f, "skipped", [])
            for k, v in old_attrs.items():  # the map's (its first build's) dataset kind and counts
                f.attrs[k] = v

        feat_key = schema.write_artifact(gen_dir / "features.h5", "features", prov_of("features.h5", {}), fill_features)

        # binary.h5: databases continued, fixed-threshold blocks stacked.
        bcfg = mcfg["binarise"]
        with schema.open_artifact(old_dir / "binary.h5", "binary") as h:
            names = schema.read_strings(h, "block_names")
            blocks, databases = {}, {}
            laser = None
            for name in names:
                sensor, btype = name.split("/", 1)
                bg = h["blocks"][name]
                old_bits = schema.read_csr(bg, "reference", bool)
                bit_names = schema.read_strings(bg, "bit_names")
                dg = h.get(f"databases/{name}")
                db = {k: dg[k][()] for k in dg} if dg is not None else {}
                if sensor == "laser" and btype == "hu":
                    k = bcfg["laser"]["hu"]["invariants"]
                    db, bits = continue_database(
                        db, [v[:, :k] for v in hu_vectors(new["laser"]["features"])], progress=progress
                    )
                    bit_names = [f"hu entry {i}" for i in range(bits.shape[1])]
                elif sensor == "laser" and btype == "shape":
                    # The vocabulary stays the map's: the new scans are coded by its words.
                    new_bits = vocabulary_bits(db, shape_vectors(new["laser"]["features"]))
                    bits = sp.vstack([old_bits, new_bits], format="csr")
                elif sensor == "laser":
                    if laser is None:
                        laser = laser_bits(new["laser"]["features"], bcfg["laser"])
                    bits = sp.vstack([old_bits, sp.csr_matrix(laser[name][0].astype(bool))], format="csr")
                elif btype == "whole":
                    cam = new["camera"][sensor]
                    bits = sp.vstack(
                        [old_bits, sp.csr_matrix(whole_image_code(cam["whole"], cam["ok"], db))], format="csr"
                    )
                else:
                    cam = new["camera"][sensor]["descriptors"]
                    off = cam["offsets"]
                    batches = [cam["data"][off[i] : off[i + 1]] for i in range(len(off) - 1)]
                    db, bits = continue_database(db, batches, progress=progress)
                    bit_names = [f"{sensor} entry {i}" for i in range(bits.shape[1])]
                blocks[name] = (bits.astype(bool), sp.csr_matrix((0, bits.shape[1]), dtype=bool), bit_names)
                if db:
                    databases[name] = db
        ids = [str(x) for x in grown["ids"]]

        def fill_binary(h):
            schema.write_strings(h, "reference_ids", ids)
            schema.write_strings(h, "working_ids", [])
            schema.write_strings(h, "block_names", names)
            g = h.create_group("blocks")
            for name, (bits, _w, bit_names) in blocks.items():
                bg = g.create_group(name)
                schema.write_csr(bg, "reference", bits)
                schema.write_strings(bg, "bit_names", bit_names)
            for name, db in databases.items():
                dg = h.create_group(f"databases/{name}")
                for key, arr in db.items():
                    dg.create_dataset(key, data=np.asarray(arr))

        bin_key = schema.write_artifact(
            gen_dir / "binary.h5", "binary", prov_of("binary.h5", {"features.h5": feat_key}), fill_binary
        )

        # fim.h5: stacked again over the grown blocks (rows constant over the old places may not be now).
        fcfg = mcfg["fim"]
        with schema.open_artifact(old_dir / "fim.h5", "fim") as f:
            used = schema.read_strings(f, "block_names")
            old_fim = read_fim(f)
        fim, _w, sensor, ftype, fname, bnames, columns = assemble(
            blocks, used, fcfg["drop_constant"], with_columns=True
        )
        poses = np.asarray(grown["poses"], np.float64).reshape(-1, 3)
        positions = scanned_positions(grown.get("rendered_from", np.full(len(ids), -1)))

        def fill_fim(f):
            schema.write_csr(f, "fim", fim)
            schema.write_csr(f, "working", sp.csr_matrix((fim.shape[0], 0), dtype=bool))
            for key, values in (
                ("sensor", sensor),
                ("feature_type", ftype),
                ("feature_name", fname),
                ("feature_block", bnames),
                ("block_names", used),
                ("place_ids", ids),
                ("query_ids", []),
            ):
                schema.write_strings(f, key, values)
            f.create_dataset("feature_column", data=columns)
            f.create_dataset("place_poses", data=poses)
            f.create_dataset("place_sequence", data=positions)

        fim_key = schema.write_artifact(gen_dir / "fim.h5", "fim", prov_of("fim.h5", {"binary.h5": bin_key}), fill_fim)

        # model.h5: a warm start from the old components, then the calibration again.
        X = fim.T.tocsr()
        with schema.open_artifact(old_dir / "model.h5", "model") as h:
            old_model, _cal, _z, _ids = read_model(h)
        R_old = old_model.predict_proba(old_fim["fim"].T.tocsr())
        # A warm start, not a refit: at most map.extend_max_iter EM iterations (bench_maps.py
        # measures what the cap costs against a map built from scratch).
        iters = min(int(mcfg["model"]["max_iter"]), int(map_cfg["extend_max_iter"]))
        full_cfg = {
            "seed": mcfg["seed"],
            "model": {**mcfg["model"], "max_iter": iters},
            "evaluate": {"radius_m": mcfg["evaluate"]["radius_m"]},
        }
        est_cfg, _ = split_config(mcfg["model"])
        probe = BernoulliMixture.from_config(est_cfg, seed=mcfg["seed"])
        n_all = X.shape[0]
        if probe.n_components == "views":
            R0 = np.zeros((n_all, n_all))
            R0[:n_old, : R_old.shape[1]] = R_old
            R0[np.arange(n_old, n_all), np.arange(n_old, n_all)] = 1.0
        else:
            # A fixed number of components: the new views start from the old model's posterior
            # of their bits in the old rows (the run's own working matrix, matched against the map).
            with schema.open_artifact(run_dir / "fim.h5", "fim") as f:
                Xq = read_fim(f)["working"].T.tocsr()
            if Xq.shape == (n_work, old_fim["fim"].shape[0]):
                R_new = old_model.predict_proba(Xq[sel])
            else:  # matched against an older generation: no posterior in these rows
                R_new = np.full((len(sel), R_old.shape[1]), 1.0 / R_old.shape[1])
            R0 = np.vstack([R_old, R_new])
        with warnings.catch_warnings():
            # Stopping at the cap is the point of the warm start, not a failure to converge.
            warnings.simplefilter("ignore", ConvergenceWarning)
            model, cal, Z = fit_model(
                X, np.asarray(bnames, dtype=object), full_cfg, poses, initial_resp=R0, place_sequence=positions
            )
        log.info("map: warm start, %d EM iterations (cap map.extend_max_iter %d)", model.n_iter_, iters)
        write_model(gen_dir / "model.h5", prov_of("model.h5", {"fim.h5": fim_key}), model, cal, Z, ids, bnames)

        seconds = round(time.perf_counter() - t0, 2)
        run_cfg_full = run_cfg.get("dataset", {})
        manifest = {
            "schema_version": schema.SCHEMA_VERSION,
            "generation": gen_dir.name,
            "created": _now(),
            "places": n_all,
            "history": [
                *manifest.get("history", []),
                {
                    "action": "extend",
                    "generation": gen_dir.name,
                    "created": _now(),
                    "source": {"run": str(run_dir.resolve()), **_source({"dataset": run_cfg_full}, ("working",))},
                    "run_features_key": run_key,
                    "added": int(len(sel)),
                    "of": n_work,
                    "new_only": bool(new_only),
                    "seconds": seconds,
                    "em_iterations": int(model.n_iter_),
                },
            ],
        }
        schema.write_map_manifest(map_dir, manifest)  # the commit
        _prune(map_dir, number, int(map_cfg["keep_generations"]))
    log.info("map: %d -> %d places (%s) in %.1f s", n_old, n_all, gen_dir.name, seconds)
    return manifest


__all__ = ["build", "check_config", "extend", "info", "map_context", "open_map"]
