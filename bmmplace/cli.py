"""The command line: a thin layer over the stage modules.

Only this module imports click and configures logging.  Library errors (``BmmError``)
become one ``Error: …`` line on stderr and their exit code (see ``errors``); a traceback
is shown only with ``-v``.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
import traceback
from pathlib import Path

import click

from bmmplace import __version__
from bmmplace.errors import EXIT_SKIPPED, EXIT_USAGE, BmmError, ConfigError

log = logging.getLogger("bmmplace")

STAGE_HELP = {
    "extract": "Read the dataset and extract SIFT and laser features (features.h5).",
    "binarise": "Turn features into binary blocks: Algorithm 1 databases, Tables I and II (binary.h5).",
    "build-fim": "Stack the binary blocks into the Feature Incidence Matrix (fim.h5).",
    "train-em": "Fit the Bernoulli mixture to the FIM by EM or variational Bayes (model.h5).",
    "match": "Match every working view by its posterior over reference places, eq 4 (matches.h5).",
    "evaluate": "Score the matches against ground truth (metrics.json, pr_curve.csv).",
}


def _setup_logging(quiet: bool, verbose: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(message)s", "%H:%M:%S"))
    root = logging.getLogger("bmmplace")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False
    # Library warnings (e.g. ConvergenceWarning) go through the same handler, one line each.
    logging.captureWarnings(True)
    pyw = logging.getLogger("py.warnings")
    pyw.handlers[:] = [handler]
    pyw.propagate = False


def _fail(err: BaseException, verbose: bool, code: int, message: str | None = None) -> None:
    if verbose:
        traceback.print_exception(err, file=sys.stderr)
    msg = message if message is not None else (err.format(cli=True) if isinstance(err, BmmError) else str(err))
    click.echo(f"Error: {msg}", err=True)
    sys.exit(code)


def guarded(fn):
    """Run a command body; turn bmmplace errors into one ``Error:`` line and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        verbose = kwargs.get("verbose", False)
        try:
            return fn(*args, **kwargs)
        except BmmError as err:
            _fail(err, verbose, err.exit_code)
        except KeyboardInterrupt:
            click.echo("Error: interrupted (finished artifacts are kept; rerun to resume)", err=True)
            sys.exit(130)
        except MemoryError as err:
            _fail(err, verbose, 1, "out of memory (use a smaller dataset.max_views or a machine with more memory)")
        except OSError as err:
            # A file system error no stage turned into a RunError (e.g. a full disk while a
            # helper writes its file): still one line naming the file.
            where = f"{err.filename}: " if err.filename else ""
            _fail(
                err,
                verbose,
                1,
                f"{where}{err.strerror or err} (check free disk space and that the run directory is writable)",
            )
        except Exception as err:  # noqa: BLE001 - the last line of defence against tracebacks
            _fail(
                err,
                verbose,
                1,
                f"internal error: {type(err).__name__}: {err} (rerun with -v for the traceback and report it)",
            )

    return wrapper


def common_options(fn):
    fn = click.option("-v", "--verbose", is_flag=True, help="Debug logging; tracebacks on error.")(fn)
    fn = click.option("-q", "--quiet", is_flag=True, help="Warnings and errors only; no progress bars.")(fn)
    fn = click.option("--force", is_flag=True, help="Redo the stage(s) even if up to date.")(fn)
    fn = click.option(
        "--on-bad-input",
        "on_bad_input",
        type=click.Choice(["fail", "skip"]),
        default=None,
        help="Stop at bad input (fail) or skip, count and list it (skip; exit code 3). "
        "Same as --set dataset.on_bad_input=….",
    )(fn)
    fn = click.option(
        "--set",
        "sets",
        multiple=True,
        metavar="KEY=VALUE",
        help="Override a config key (dotted), e.g. --set model.method=vb. Repeatable.",
    )(fn)
    fn = click.option(
        "-o",
        "--out",
        "out",
        type=click.Path(file_okay=False),
        default="runs/default",
        show_default=True,
        help="Run directory holding the artifacts.",
    )(fn)
    fn = click.option(
        "-c",
        "--config",
        "config_file",
        type=click.Path(dir_okay=False),
        default=None,
        help="YAML config (keys not given take their defaults).",
    )(fn)
    return fn


# Stages whose work the ``parallel`` section spreads over worker processes or a dask cluster.
PARALLEL_STAGES = ("extract", "binarise", "train-em", "evaluate")


def parallel_options(fn):
    """``--jobs``, ``--engine``, ``--scheduler``: the ``parallel`` config keys (see ``bmmplace.parallel``)."""
    fn = click.option(
        "--scheduler",
        "scheduler",
        default=None,
        metavar="ADDRESS",
        help="Engine dask: the scheduler to use, e.g. tcp://10.0.0.5:8786 (default: start a LocalCluster). "
        "Same as --set parallel.scheduler=….",
    )(fn)
    fn = click.option(
        "--engine",
        "engine",
        type=click.Choice(["local", "dask"]),
        default=None,
        help="local: a process pool on this machine; dask: dask.distributed tasks. Same as --set parallel.engine=….",
    )(fn)
    fn = click.option(
        "--jobs",
        "jobs",
        type=int,
        default=None,
        metavar="N",
        help="Worker processes (0 = all cores, 1 = no pool; default: parallel.jobs, all cores). "
        "Same as --set parallel.jobs=N.",
    )(fn)
    return fn


def _with_parallel(sets, jobs=None, engine=None, scheduler=None):
    given = (("jobs", jobs), ("engine", engine), ("scheduler", scheduler))
    return (*sets, *(f"parallel.{k}={v}" for k, v in given if v is not None))


def _context(config_file, sets, out, force, quiet, on_bad_input=None, map_dir=None):
    from bmmplace.config import load
    from bmmplace.pipeline import Context

    if on_bad_input is not None:
        sets = (*sets, f"dataset.on_bad_input={on_bad_input}")
    cfg = load(config_file, sets)
    progress = not quiet and sys.stderr.isatty()
    if map_dir is not None:
        from bmmplace.maps import map_context

        return map_context(cfg, map_dir, out, progress=progress, force=force)
    return Context(cfg=cfg, run_dir=Path(out), progress=progress, force=force)


def _map_option(fn):
    return click.option(
        "--map",
        "map_dir",
        type=click.Path(file_okay=False),
        default=None,
        help="Match against this map (`bmmplace map build`): the reference side is the map's, "
        "only the working sequence is read.",
    )(fn)


def _skipped_summary(ctx) -> int:
    """Exit code 3 (and a summary) when the run's features.h5 lists skipped input."""
    from bmmplace import schema

    p = ctx.path("extract")
    if not p.exists():
        return 0
    try:
        with schema.open_artifact(p, "features") as f:
            skipped = schema.read_strings(f, "skipped")
    except BmmError:
        return 0
    if not skipped:
        return 0
    click.echo(f"Warning: {len(skipped)} bad input(s) skipped (listed in {p} /skipped):", err=True)
    for line in skipped[:10]:
        click.echo(f"  {line}", err=True)
    if len(skipped) > 10:
        click.echo(f"  … and {len(skipped) - 10} more", err=True)
    return EXIT_SKIPPED


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="bmmplace")
def cli():
    """bmmplace: multi-sensor place recognition with binary features and a Bernoulli mixture.

    \b
    Stages, each writing one artifact into the run directory (-o):
      extract → binarise → build-fim → train-em → match → evaluate
    \b
    Example:
      bmmplace run -c configs/laser-log.yaml \\
          --set dataset.path=../shared/datasets/laser/intel-corrected.log.gz -o runs/intel
    """


def _combinations_option(fn):
    return click.option(
        "--combinations",
        is_flag=True,
        help="Also fit, match and score every subset of the FIM's blocks and the baselines "
        "(combinations.csv/.md). Same as --set evaluate.combinations=true.",
    )(fn)


def _with_combinations(sets, combinations: bool):
    return (*sets, "evaluate.combinations=true") if combinations else sets


def _make_stage_command(name: str):
    @common_options
    @_map_option
    @guarded
    def command(config_file, out, sets, force, on_bad_input, quiet, verbose, map_dir, combinations=False, **par):
        from bmmplace.pipeline import RunLock, run_stage

        _setup_logging(quiet, verbose)
        sets = _with_parallel(_with_combinations(sets, combinations), **par)
        ctx = _context(config_file, sets, out, force, quiet, on_bad_input, map_dir)
        with RunLock(ctx.run_dir):
            ran = run_stage(ctx, name)
        if not ran and not quiet:
            click.echo(f"{name}: up to date ({ctx.path(name)}); use --force to redo", err=True)
        code = _skipped_summary(ctx) if name == "extract" else 0
        if code:
            sys.exit(code)

    if name == "evaluate":
        command = _combinations_option(command)
    if name in PARALLEL_STAGES:
        command = parallel_options(command)
    command.__doc__ = STAGE_HELP[name]
    return cli.command(name, help=STAGE_HELP[name], short_help=STAGE_HELP[name].split(" (")[0])(command)


for _name in STAGE_HELP:
    _make_stage_command(_name)


@cli.command("run")
@common_options
@_combinations_option
@_map_option
@parallel_options
@guarded
def run_cmd(
    config_file, out, sets, force, on_bad_input, quiet, verbose, combinations, map_dir, jobs, engine, scheduler
):
    """Run every stage in order, skipping each one that is up to date.

    With --map, the working sequence alone is extracted, binarised and matched against the map.

    \b
    Example:
      bmmplace run -c configs/sample.yaml -o runs/sample
      bmmplace run -c nightly.yaml --map maps/floor -o runs/night-2
    """
    from bmmplace.pipeline import STAGES, RunLock, run_all

    _setup_logging(quiet, verbose)
    sets = _with_parallel(_with_combinations(sets, combinations), jobs, engine, scheduler)
    ctx = _context(config_file, sets, out, force, quiet, on_bad_input, map_dir)
    with RunLock(ctx.run_dir):
        run_all(ctx)
    if not quiet:
        for stage in STAGES:
            t = ctx.timings.get(stage.name)
            state = "the map's" if ctx.map_dir is not None and stage.name == "train-em" else "up to date"
            click.echo(f"  {stage.name:<10} {state if t is None else f'{t:8.2f} s'}", err=True)
        metrics_path = ctx.path("evaluate")
        if metrics_path.exists():
            m = json.loads(metrics_path.read_text())
            shown = {
                k: m[k]
                for k in (
                    "recall_at_1",
                    "recall_at_5",
                    "auc_pr",
                    "recall_at_100_precision",
                    "n_queries",
                    "n_queries_with_match",
                    "n_places",
                )
                if k in m
            }
            click.echo(json.dumps(shown, indent=2))
            click.echo(f"artifacts in {ctx.run_dir}/", err=True)
    code = _skipped_summary(ctx)
    if code:
        sys.exit(code)


@cli.group("map")
def map_group():
    """Maps for nightly runs: build one from a reference, show it, grow it with a matched run.

    \b
    A cron job's night:
      bmmplace run -c nightly.yaml --map maps/floor -o runs/$(date +%F)
      bmmplace map extend maps/floor --from runs/$(date +%F) --new-only
      bmmplace report runs/$(date +%F)
    """


@map_group.command("build")
@click.option(
    "-c", "--config", "config_file", type=click.Path(dir_okay=False), default=None, help="YAML config (its reference)."
)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Override a config key (dotted). Repeatable.")
@click.option("-o", "--out", "out", type=click.Path(file_okay=False), required=True, help="The map directory.")
@click.option("--force", is_flag=True, help="Rebuild a map that exists (as a new generation).")
@click.option("-q", "--quiet", is_flag=True, help="Warnings and errors only; no progress bars.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging; tracebacks on error.")
@guarded
def map_build_cmd(config_file, sets, out, force, quiet, verbose):
    """Build a map from the config's reference sequence: extract, binarise, build-fim, train-em.

    \b
    Example:
      bmmplace map build -c configs/laser-log.yaml --set dataset.path=LOG -o maps/killian
    """
    from bmmplace.config import load
    from bmmplace.maps import build, info

    _setup_logging(quiet, verbose)
    cfg = load(config_file, sets)
    build(cfg, out, progress=not quiet and sys.stderr.isatty(), force=force)
    if not quiet:
        click.echo(info(out))


@map_group.command("info")
@click.argument("map_dir", type=click.Path(file_okay=False))
@click.option("-v", "--verbose", is_flag=True, help="Tracebacks on error.")
@guarded
def map_info_cmd(map_dir, verbose):
    """Show a map's places, sensors, blocks, size, provenance and history."""
    from bmmplace.maps import info

    click.echo(info(map_dir))


@map_group.command("extend")
@click.argument("map_dir", type=click.Path(file_okay=False))
@click.option(
    "--from", "run_dir", type=click.Path(file_okay=False), required=True, help="A run made with `run --map MAP_DIR`."
)
@click.option("--new-only", is_flag=True, help="Add only the views whose p_new is at least map.new_place_threshold.")
@click.option(
    "-c", "--config", "config_file", type=click.Path(dir_okay=False), default=None, help="YAML config (its map keys)."
)
@click.option(
    "--set", "sets", multiple=True, metavar="KEY=VALUE", help="Override a config key, e.g. map.keep_generations=3."
)
@click.option("-q", "--quiet", is_flag=True, help="Warnings and errors only; no progress bars.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging; tracebacks on error.")
@guarded
def map_extend_cmd(map_dir, run_dir, new_only, config_file, sets, quiet, verbose):
    """Add a matched run's working views to the map as new places (databases, FIM, warm-started model).

    \b
    Example:
      bmmplace map extend maps/killian --from runs/night-2 --new-only
    """
    from bmmplace.config import load
    from bmmplace.maps import extend

    _setup_logging(quiet, verbose)
    cfg = load(config_file, sets)
    before = extend(map_dir, run_dir, new_only=new_only, cfg=cfg, progress=not quiet and sys.stderr.isatty())
    if not quiet:
        last = before["history"][-1]
        click.echo(
            f"{map_dir}: {before['places']} places ({before['generation']}; last: {last['action']} +{last['added']})"
        )


@cli.group("config")
def config_group():
    """Inspect configurations."""


@config_group.command("show")
@click.option(
    "-c",
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="YAML config (keys not given take their defaults).",
)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Override a config key (dotted).")
@click.option("-v", "--verbose", is_flag=True, help="Tracebacks on error.")
@guarded
def config_show(config_file, sets, verbose):
    """Print the effective, fully defaulted configuration as YAML."""
    from bmmplace.config import dump, load

    click.echo(dump(load(config_file, sets)), nl=False)


@cli.command("inspect")
@click.argument("artifact", type=click.Path(dir_okay=False))
@click.option("-v", "--verbose", is_flag=True, help="Tracebacks on error.")
@guarded
def inspect_cmd(artifact, verbose):
    """Show an artifact's kind, schema version, provenance, datasets and shapes."""
    from bmmplace.schema import describe

    click.echo(describe(artifact))


@cli.command("report")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option(
    "--queries",
    default=None,
    metavar="VIEWS",
    help="Working views given a posterior panel, comma-separated positions or ids, e.g. 2,9,52 "
    "(default: evaluate.report_queries of the run, else three spread over the views).",
)
@click.option("-q", "--quiet", is_flag=True, help="Warnings and errors only.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging; tracebacks on error.")
@guarded
def report_cmd(run_dir, queries, quiet, verbose):
    """Write RUN_DIR/report/: the FIM, posterior, PR and trajectory pictures and report.html.

    \b
    Example:
      bmmplace run -c configs/sample.yaml -o runs/sample --combinations
      bmmplace report runs/sample --queries 2,9,52
    """
    from bmmplace.evaluation.report import write_report
    from bmmplace.pipeline import RunLock

    _setup_logging(quiet, verbose)
    wanted = None if queries is None else [q for q in queries.split(",") if q.strip()]
    if not Path(run_dir).is_dir():
        raise ConfigError(
            "run directory not found", path=run_dir, hint="give the -o/--out directory of a finished `bmmplace run`"
        )
    with RunLock(Path(run_dir)):
        path = write_report(run_dir, queries=wanted, progress=not quiet and sys.stderr.isatty())
    table = Path(run_dir) / "combinations.md"
    if table.exists() and (Path(run_dir) / "report" / "combinations.md").exists():
        click.echo(table.read_text(), nl=False)
    elif not quiet:
        click.echo("no combination table: run `bmmplace evaluate --combinations` for one", err=True)
    click.echo(f"report: {path}")


@cli.command("convert")
@click.argument("bag", type=click.Path())
@click.option(
    "-o",
    "--out",
    "out",
    type=click.Path(file_okay=False),
    required=True,
    help="Folder to write (the sequences layout); refused if not empty, unless --force.",
)
@click.option(
    "-c",
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="YAML config: its dataset.rosbag topics, dataset.sync_tolerance_s, max_views, stride.",
)
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config key (dotted), e.g. --set dataset.rosbag.laser_topic=/scan. Repeatable.",
)
@click.option("--force", is_flag=True, help="Write into a non-empty OUT, replacing what an earlier convert wrote.")
@click.option(
    "--on-bad-input",
    "on_bad_input",
    type=click.Choice(["fail", "skip"]),
    default=None,
    help="Stop at a bad message (fail) or skip, count and list it (skip; exit code 3).",
)
@click.option("-q", "--quiet", is_flag=True, help="Warnings and errors only; no progress bars.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging; tracebacks on error.")
@guarded
def convert_cmd(bag, out, config_file, sets, force, on_bad_input, quiet, verbose):
    """Write a ROS bag (ROS1 .bag file or ROS2 bag folder) as one traversal of the sequences layout.

    OUT gets poses.csv (one row per view), laser.log (one CARMEN line per scan paired with a view)
    and one folder of images per camera, named by their timestamps: what a run on the bag reads.

    \b
    Example:
      bmmplace convert run1.bag -o run1 --set dataset.rosbag.view_every_m=0.5
      bmmplace run -c configs/sample.yaml --set dataset.reference=run1 ...
    """
    from bmmplace.config import load
    from bmmplace.io.rosbag import convert_bag

    _setup_logging(quiet, verbose)
    if on_bad_input is not None:
        sets = (*sets, f"dataset.on_bad_input={on_bad_input}")
    cfg = load(config_file, sets)
    counts, skipped = convert_bag(bag, out, cfg, force=force)
    if not quiet:
        click.echo(", ".join(f"{v} {k}" for k, v in counts.items()) + f" -> {out}/", err=True)
    if skipped:
        click.echo(f"Warning: {len(skipped)} bad input(s) skipped:", err=True)
        for line in skipped[:10]:
            click.echo(f"  {line}", err=True)
        if len(skipped) > 10:
            click.echo(f"  … and {len(skipped) - 10} more", err=True)
        sys.exit(EXIT_SKIPPED)


def main(argv=None) -> None:
    """Console entry point: usage errors also end as one ``Error:`` line (exit code 2)."""
    try:
        cli.main(args=argv, prog_name="bmmplace", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("Error: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        ctx = getattr(exc, "ctx", None)
        where = f" (see `{ctx.command_path} --help`)" if ctx is not None else " (see `bmmplace --help`)"
        click.echo(f"Error: {exc.format_message()}{where}", err=True)
        sys.exit(exc.exit_code if exc.exit_code else EXIT_USAGE)
    sys.exit(0)


if __name__ == "__main__":
    main()
