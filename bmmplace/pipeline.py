"""The staged pipeline: stage order, cache keys, skipping, the run-directory lock.

Each stage module (``stages/extract``, ``binarise``, ``build_fim``, ``train_em``, ``match``,
``evaluate``) exposes ``run(ctx, prov)`` that writes its one artifact.  This module decides *whether* a
stage runs: it computes the cache key the stage would write — from the stage's config
sections, the cache keys of its upstream artifacts and the content hashes of raw input
files — and skips the stage exactly when the existing artifact carries the same key.
Because keys chain, changing one value reruns that stage and everything downstream.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from bmmplace import schema
from bmmplace.errors import ArtifactError, ConfigError, RunError, setting

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    kind: str  # what it writes: a key of ``schema.OUTPUTS``, which names its command and file
    sections: tuple[str, ...]  # config keys (dotted) that make up the stage's config
    upstream: tuple[str, ...]  # stage names whose artifacts it reads

    @property
    def name(self) -> str:
        """The CLI command."""
        return schema.OUTPUTS[self.kind].stage

    @property
    def filename(self) -> str:
        return schema.OUTPUTS[self.kind].filename


STAGES: tuple[Stage, ...] = (
    Stage("features", ("seed", "dataset", "extract"), ()),
    Stage("binary", ("seed", "binarise"), ("extract",)),
    Stage("fim", ("fim",), ("binarise", "extract")),  # extract: the reference poses
    # evaluate.radius_m: the calibration's true places by pose (calibration.ReferenceTruth).
    Stage("model", ("seed", "model", "evaluate.radius_m"), ("build-fim",)),
    # extract: the scans and poses of match.verify's submaps.
    Stage("matches", ("match", "dataset.ordered"), ("build-fim", "train-em", "extract")),
    Stage("metrics", ("evaluate", "dataset.ground_truth"), ("extract", "match")),
)
STAGE_BY_NAME = {s.name: s for s in STAGES}

# Dataset keys that do not change what extract reads (evaluate uses ground_truth; match and,
# through it, evaluate use ordered).
_EXTRACT_IGNORES = ("ground_truth", "ordered")


# Stages whose artifact a run against a map takes from the map as it is (``maps``): the model.
MAP_OWNED = ("train-em",)


@dataclass
class Context:
    cfg: dict
    run_dir: Path
    progress: bool = True
    force: bool = False
    timings: dict = field(default_factory=dict)
    # A map generation's folder (``maps``): the reference side comes from its artifacts and only
    # the working sequence is read; ``roles`` are the sequences this run extracts itself.
    map_dir: Path | None = None
    roles: tuple[str, ...] = ("reference", "working")

    def path(self, stage_name: str) -> Path:
        if self.map_dir is not None and stage_name in MAP_OWNED:
            return self.map_dir / STAGE_BY_NAME[stage_name].filename
        return self.run_dir / STAGE_BY_NAME[stage_name].filename

    def map_path(self, stage_name: str) -> Path:
        """The map's artifact of a stage (runs against a map only)."""
        return Path(self.map_dir) / STAGE_BY_NAME[stage_name].filename


def stage_config(cfg: dict, stage: Stage) -> dict:
    out = {}
    for dotted in stage.sections:
        node = cfg
        for part in dotted.split("."):
            node = node[part]
        if dotted == "dataset":
            node = {k: v for k, v in node.items() if k not in _EXTRACT_IGNORES}
        out[dotted] = node
    return out


def raw_inputs(cfg: dict, stage: Stage, roles: tuple[str, ...] = ("reference", "working")) -> dict:
    """Content hashes of the raw files a stage reads, as ``{"file:<path>": sha256}``."""
    from bmmplace.io.datasets import file_sha256, list_input_files

    files: list[Path] = []
    if stage.name == "extract":
        files = list_input_files(cfg["dataset"], roles)
    elif stage.name == "evaluate" and cfg["dataset"]["ground_truth"]:
        p = Path(cfg["dataset"]["ground_truth"])
        if not p.is_file():
            raise ConfigError(
                "dataset.ground_truth does not exist", path=p, hint="check the path given as dataset.ground_truth"
            )
        files = [p]
    elif stage.name == "match" and cfg["match"]["prior"] == "file":
        if not cfg["match"]["prior_file"]:
            raise ConfigError(
                "match.prior is file but match.prior_file is not set",
                path="config",
                hint=f"e.g. {setting('match.prior_file', 'prior.csv')}",
            )
        p = Path(cfg["match"]["prior_file"])
        if not p.is_file():
            raise ConfigError("match.prior_file does not exist", path=p, hint="check the path")
        files = [p]
    out = {}
    for f in files:
        try:
            out[f"file:{f}"] = file_sha256(f)
        except OSError as err:
            raise ConfigError(
                f"cannot read input file: {err.strerror or err}",
                path=f,
                hint="check that the file exists and is readable",
            ) from err
    return out


def _recorded(path: Path) -> tuple[str | None, dict | None]:
    """(cache key, inputs) recorded in an artifact (``.h5`` or ``metrics.json``), or Nones."""
    if not path.exists():
        return None, None
    if path.suffix == ".json":
        try:
            prov = json.loads(path.read_text()).get("provenance", {})
            return prov.get("cache_key"), prov.get("inputs")
        except (OSError, ValueError, AttributeError):
            return None, None
    attrs = schema.read_attrs(path)
    if attrs is None:
        return None, None
    return attrs.get("cache_key"), json.loads(attrs.get("inputs_json", "{}"))


def artifact_key(path: Path) -> str | None:
    """The cache key recorded in an artifact, or None when missing or unreadable."""
    return _recorded(path)[0]


def artifact_inputs(path: Path) -> dict | None:
    """The inputs (upstream keys, raw-file hashes) recorded in an artifact, or None."""
    return _recorded(path)[1]


def provenance(ctx: Context, stage: Stage, *, check_upstream: bool = True) -> schema.Provenance:
    """What ``stage`` would record now; raises if an upstream artifact is missing or stale."""
    inputs = {}
    for up in stage.upstream:
        up_stage = STAGE_BY_NAME[up]
        p = ctx.path(up)
        key = artifact_key(p)
        if key is None:
            raise ArtifactError(
                f"{up_stage.filename} not found or unreadable",
                path=p,
                hint=f"run `bmmplace {up}` (or `bmmplace run`) first",
            )
        if up_stage.kind in schema.KINDS:
            schema.open_artifact(p, up_stage.kind).close()  # refuses another kind or schema
        inputs[up_stage.filename] = key
        if check_upstream:
            check_fresh(ctx, up_stage)
    inputs.update(raw_inputs(ctx.cfg, stage, ctx.roles))
    config = stage_config(ctx.cfg, stage)
    if ctx.roles != ("reference", "working"):
        config["roles"] = list(ctx.roles)
    if ctx.map_dir is not None and stage.name in ("extract", "binarise", "build-fim"):
        # The reference side of these artifacts is the map's (linked, see ``schema``).
        p = ctx.map_path(stage.name)
        key = artifact_key(p)
        if key is None:
            raise ArtifactError(
                f"the map has no readable {stage.filename}", path=p, hint="rebuild it with `bmmplace map build`"
            )
        inputs[f"map:{stage.filename}"] = key
    return schema.Provenance(config=config, inputs=inputs)


def check_fresh(ctx: Context, stage: Stage) -> None:
    """Refuse an artifact whose own upstream artifacts changed after it was made."""
    if ctx.map_dir is not None and stage.name in MAP_OWNED:
        return  # the map's own artifact, checked with the map (``maps.open_map``)
    recorded = artifact_inputs(ctx.path(stage.name)) or {}
    for up in stage.upstream:
        up_stage = STAGE_BY_NAME[up]
        now = artifact_key(ctx.path(up))
        was = recorded.get(up_stage.filename)
        if was is not None and now is not None and now != was:
            raise ArtifactError(
                f"{stage.filename} is stale: {up_stage.filename} changed since it was made",
                path=ctx.path(stage.name),
                hint=f"rerun `bmmplace {stage.name}` (or `bmmplace run`)",
            )
        check_fresh(ctx, up_stage)


def up_to_date(ctx: Context, stage: Stage, prov: schema.Provenance) -> bool:
    kind = stage.kind
    return artifact_key(ctx.path(stage.name)) == prov.key(kind)


def _module(stage: Stage):
    from importlib import import_module

    return import_module(f"bmmplace.stages.{stage.name.replace('-', '_')}")


def run_stage(ctx: Context, name: str, *, check_upstream: bool = True) -> bool:
    """Run one stage unless up to date (or ``ctx.force``); returns True when it ran."""
    stage = STAGE_BY_NAME[name]
    if ctx.map_dir is not None and name in MAP_OWNED:
        raise ConfigError(
            f"{name} is not run against a map: the model is the map's",
            path=ctx.map_dir,
            hint="run it without --map, or grow the map with `bmmplace map extend`",
        )
    prov = provenance(ctx, stage, check_upstream=check_upstream)
    if not ctx.force and up_to_date(ctx, stage, prov):
        log.info("%-9s up to date (%s)", name, stage.filename)
        ctx.timings[name] = None
        return False
    log.info("%-9s running -> %s", name, ctx.path(name))
    t0 = time.perf_counter()
    _module(stage).run(ctx, prov)
    ctx.timings[name] = time.perf_counter() - t0
    log.info("%-9s done in %.2f s", name, ctx.timings[name])
    return True


def run_all(ctx: Context, until: str | None = None) -> list[str]:
    """All stages in order, each skipped when up to date; returns the names that ran."""
    ran = []
    for stage in STAGES:
        if ctx.map_dir is not None and stage.name in MAP_OWNED:
            ctx.timings[stage.name] = None  # the map's, never refitted by a run
            continue
        # Upstream artifacts were just checked or rebuilt in this loop.
        if run_stage(ctx, stage.name, check_upstream=False):
            ran.append(stage.name)
        if stage.name == until:
            break
    return ran


# --------------------------------------------------------------------------- locking


class RunLock:
    """An exclusive lock on a run directory, held for the whole command.

    ``RUN_DIR/.lock`` is locked with ``flock`` and holds the owner's pid.  The kernel drops the
    lock when its process dies, so a lock file left by a killed run is simply taken over.
    A second run on the same directory fails at once (or waits up to ``wait`` seconds).
    """

    def __init__(self, run_dir: Path, wait: float = 0.0):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / ".lock"
        self.wait = wait
        self.fd = None

    def __enter__(self):
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise RunError(
                f"cannot create the run directory's lock: {err.strerror or err}",
                path=self.path,
                hint="check that the run directory is writable",
            ) from err
        deadline = time.monotonic() + self.wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as err:
                if err.errno not in (errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise RunError(
                        f"cannot lock the run directory: {err.strerror}",
                        path=self.path,
                        hint="check the file system supports locks",
                    ) from err
                if time.monotonic() >= deadline:
                    owner = _read_pid(fd)
                    os.close(fd)
                    who = f"process {owner}" if owner else "another process"
                    raise RunError(
                        f"run directory is in use by {who}",
                        path=self.run_dir,
                        hint="wait for it to finish, or use another -o/--out",
                    ) from None
                time.sleep(0.2)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        os.fsync(fd)
        self.fd = fd
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            try:
                os.ftruncate(self.fd, 0)
            except OSError:
                pass
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None
        return False


def _read_pid(fd) -> int | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 64).decode().strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None
