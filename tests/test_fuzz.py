"""Fuzzing the input readers: every input is a clean parse or a clean ``BmmError``.

The laser log reader (with the dataset layer's scan checks on top), the ``poses.csv`` reader
and the config loader (files and ``--set``) are fed generated text — near-valid records with
random fields, garbage, binary and truncated gzip — and must never raise anything else.
"""

from __future__ import annotations

import gzip
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bmmplace import config
from bmmplace.errors import BmmError
from bmmplace.io.datasets import _read_poses_csv, load_dataset
from bmmplace.io.laserlog import read_laser_log

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

number = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-5, 400).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "0", "-0.0", "81.83", "50", "x", "", "1,5", "0x10"]),
)


@st.composite
def flaser_line(draw):
    n = draw(st.integers(-2, 12))
    k = draw(st.integers(0, max(n, 0) + 9))  # often too few or too many fields
    return " ".join(
        ["FLASER", draw(st.sampled_from([str(n), str(n), "x", "3.5"]))] + draw(st.lists(number, min_size=k, max_size=k))
    )


@st.composite
def robotlaser_line(draw):
    n = draw(st.integers(-1, 8))
    head = [
        "ROBOTLASER1",
        "0",
        "-1.5708",
        draw(st.sampled_from(["3.1416", "nan"])),
        "0.0174",
        draw(st.sampled_from(["50", "0", "-1", "inf", "x"])),
        "0.1",
        "0",
        str(n),
    ]
    body = draw(st.lists(number, min_size=0, max_size=max(n, 0) + 18))
    return " ".join(head + body)


log_line = st.one_of(
    flaser_line(),
    robotlaser_line(),
    st.builds(lambda i, p: f"VERTEX_SE2 {i} {' '.join(p)}", st.integers(-2, 6), st.lists(number, max_size=4)),
    st.builds(lambda i, j: f"EDGE_SE2 {i} {j} 0 0 0", st.integers(-2, 6), number),
    st.sampled_from(["#LOOP EDGES", "#SEQUENTIAL EDGES", "# comment", "ODOM 0 0 0", "PARAM a b", "", "   "]),
    st.text(max_size=40),
)


def _tmpfile(data: bytes, name: str = "log.txt") -> tuple[tempfile.TemporaryDirectory, Path]:
    d = tempfile.TemporaryDirectory()
    p = Path(d.name) / name
    p.write_bytes(data)
    return d, p


def _read_log_and_dataset(data: bytes, mode: str) -> None:
    d, p = _tmpfile(data)
    with d:
        try:
            read_laser_log(p, on_bad_input=mode)
        except BmmError:
            pass
        cfg = config.load(None, ["dataset.kind=laser-log", f"dataset.path={p}", f"dataset.on_bad_input={mode}"])
        try:
            load_dataset(cfg)
        except BmmError:
            pass


@FUZZ
@given(lines=st.lists(log_line, max_size=25), mode=st.sampled_from(["fail", "skip"]))
def test_laser_log_lines(lines, mode):
    _read_log_and_dataset("\n".join(lines).encode("utf-8", "surrogatepass"), mode)


@FUZZ
@given(data=st.binary(max_size=300), gz=st.booleans(), cut=st.integers(0, 300))
def test_laser_log_bytes_plain_gzip_and_truncated(data, gz, cut):
    if gz:
        whole = gzip.compress(data)
        # Truncated, or a valid gzip header followed by a corrupt deflate stream.
        data = whole[: max(2, len(whole) - cut)] if cut % 2 else whole[:10] + data
    _read_log_and_dataset(data, "fail")


@FUZZ
@given(
    data=st.one_of(
        st.binary(max_size=200),
        st.lists(st.lists(number, min_size=0, max_size=6).map(",".join), max_size=8).map(
            lambda rows: ("view,timestamp,x,y,theta\n" + "\n".join(rows)).encode()
        ),
    )
)
def test_poses_csv(data):
    d, p = _tmpfile(data, "poses.csv")
    with d:
        try:
            _read_poses_csv(p)
        except BmmError:
            pass


yaml_scalar = st.one_of(
    st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8), st.lists(st.integers(), max_size=3)
)
known = [
    "seed",
    "dataset",
    "kind",
    "path",
    "split",
    "model",
    "n_components",
    "method",
    "max_iter",
    "extract",
    "laser",
    "vision",
    "enabled",
    "blocks",
    "fim",
    "match",
    "prior",
    "beta_prior",
    "x",
]
yaml_tree = st.recursive(
    yaml_scalar,
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(st.one_of(st.sampled_from(known), st.integers(), st.booleans()), inner, max_size=4),
    ),
    max_leaves=12,
)


def _load_config_text(text: str, sets=()) -> None:
    d, p = _tmpfile(text.encode("utf-8", "surrogatepass"), "c.yaml")
    with d:
        try:
            config.load(p, list(sets))
        except BmmError:
            pass


@FUZZ
@given(tree=yaml_tree)
def test_config_structures(tree):
    _load_config_text(yaml.safe_dump(tree))


@FUZZ
@given(text=st.text(max_size=120))
def test_config_text(text):
    _load_config_text(text)


@FUZZ
@given(
    sets=st.lists(
        st.builds(
            lambda k, v: f"{k}={v}",
            st.lists(st.sampled_from(known + [""]), min_size=1, max_size=4).map(".".join),
            st.one_of(st.text(max_size=12), yaml_scalar.map(lambda v: yaml.safe_dump(v).strip())),
        ),
        max_size=4,
    )
    | st.lists(st.text(max_size=20), max_size=3)
)
def test_set_overrides(sets):
    try:
        config.load(None, sets)
    except BmmError:
        pass


def test_yaml_aliases_are_no_way_round_validation(tmp_path):
    # safe_load expands aliases by reference; the merge still refuses what they build.
    p = tmp_path / "c.yaml"
    p.write_text("a: &a [1, 1, 1, 1, 1, 1, 1, 1]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a]\nc: [*b, *b, *b, *b]\n")
    with pytest.raises(BmmError, match="unknown key 'a'"):
        config.load(p)
    p.write_text("model: &m {max_iter: 5}\nmatch: *m\n")
    with pytest.raises(BmmError, match="unknown key 'match.max_iter'"):
        config.load(p)


def test_ci_profile_derandomizes_hypothesis():
    import os

    from hypothesis import settings as current

    profile = current.get_profile("ci")
    assert profile.derandomize and profile.database is None
    if os.environ.get("CI") == "true":
        assert current.default.derandomize and FUZZ.derandomize
