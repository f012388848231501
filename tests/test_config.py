from pathlib import Path

import pytest

from bmmplace import config
from bmmplace.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_documented_every_key_has_a_comment():
    # Every leaf key in default.yaml carries a one-line comment.
    text = (ROOT / "bmmplace" / "default.yaml").read_text()
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        key, _, rest = stripped.partition(":")
        if rest.strip() == "":  # a section header
            continue
        assert "#" in rest, f"undocumented key: {line!r}"


def test_set_overrides_and_parses_yaml_scalars_and_lists():
    cfg = config.load(None, ["model.n_components=12", "dataset.split=0.25", "fim.blocks=[laser/lines, laser/hu]"])
    assert cfg["model"]["n_components"] == 12
    assert cfg["dataset"]["split"] == 0.25
    assert cfg["fim"]["blocks"] == ["laser/lines", "laser/hu"]


def test_int_for_float_key_is_coerced():
    assert config.load(None, ["dataset.split=1"])["dataset"]["split"] == 1.0


@pytest.mark.parametrize(
    "item, message",
    [
        ("model.nope=1", "unknown key 'model.nope'"),
        ("nope=1", "unknown key 'nope'"),
        ("dataset.split=abc", "dataset.split must be a number"),
        ("model.method=xyz", "model.method must be one of em, vb"),
        ("model.n_components=many", "model.n_components must be a number or one of views, bic"),
        ("dataset.stride=1.5", "dataset.stride must be an integer"),
        ("noequals", "is not KEY=VALUE"),
    ],
)
def test_bad_set_is_a_config_error(item, message):
    with pytest.raises(ConfigError, match=message):
        config.load(None, [item])


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("dataset: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        config.load(bad)
    notmap = tmp_path / "list.yaml"
    notmap.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="must be a mapping"):
        config.load(notmap)
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("dataset:\n  kind: laser-log\n  pth: x\n")
    with pytest.raises(ConfigError, match="unknown key 'dataset.pth'"):
        config.load(unknown)
    with pytest.raises(ConfigError, match="config file not found"):
        config.load(tmp_path / "missing.yaml")


def test_yaml_is_safe_loaded(tmp_path):
    evil = tmp_path / "evil.yaml"
    evil.write_text("seed: !!python/object/apply:os.system ['echo hacked']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        config.load(evil)


def test_shipped_configs_load():
    for name in ("laser-log.yaml", "image-folders.yaml", "sample.yaml", "default.yaml"):
        cfg = config.load(ROOT / "configs" / name)
        assert cfg["dataset"]["kind"] in ("laser-log", "image-folders", "sequences")


def test_canonical_json_is_order_independent():
    assert config.canonical_json({"b": 1, "a": [1, 2]}) == config.canonical_json({"a": [1, 2], "b": 1})


def test_committed_default_yaml_is_the_schema_printed():
    # The schema is the one source: both shipped default files are its generated text.
    text = config.default_yaml()
    for path in (ROOT / "bmmplace" / "default.yaml", ROOT / "configs" / "default.yaml"):
        assert path.read_text() == text, f"{path} is stale: run scripts/gen_default_config.py"
    assert yaml_load(text) == config.defaults()


def yaml_load(text):
    import yaml

    return yaml.safe_load(text)


def test_section_defaults_fill_a_partial_section_from_the_schema():
    laser = config.section_defaults("binarise.laser", {"polar": {"enabled": True}})
    assert laser["polar"]["enabled"] is True
    assert laser["polar"]["dilate"] == config.Config().binarise.laser.polar.dilate
    assert laser["hu"]["invariants"] == 4 and laser["lines"]["counts"] == [1, 2, 3]


@pytest.mark.parametrize(
    "item, message",
    [
        ("binarise.laser.hu.enabled=maybe", "binarise.laser.hu.enabled must be true or false, not 'maybe'"),
        ("evaluate.recall_ks=[1, x]", "evaluate.recall_ks must be a list of integers, not list"),
        ("model.max_iter=", "model.max_iter must be an integer, not null None"),
        ("dataset.max_views=lots", "dataset.max_views must be an integer or null, not str 'lots'"),
    ],
)
def test_schema_types_every_key(item, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        config.load(None, [item])


def test_every_block_can_be_switched_off_from_the_config():
    sets = [f"binarise.laser.{b}.enabled=false" for b in ("lines", "boundary", "ranges", "polar", "hu")]
    cfg = config.load(None, [*sets, "binarise.vision.enabled=false"])
    assert not any(cfg["binarise"]["laser"][b]["enabled"] for b in ("lines", "boundary", "ranges", "polar", "hu"))
    assert cfg["binarise"]["vision"]["enabled"] is False


def test_relative_paths_in_a_config_file_resolve_against_its_folder(tmp_path, monkeypatch):
    (tmp_path / "cfgs").mkdir()
    (tmp_path / "elsewhere").mkdir()
    c = tmp_path / "cfgs" / "c.yaml"
    c.write_text(
        "dataset:\n  path: data/x.log\n  reference: /abs/ref\n  ground_truth: ../gt.csv\n"
        "match:\n  prior_file: prior.csv\n"
    )
    monkeypatch.chdir(tmp_path / "elsewhere")
    cfg = config.load(c, ["dataset.working=work"])
    assert cfg["dataset"]["path"] == str(tmp_path / "cfgs" / "data" / "x.log")
    assert cfg["dataset"]["reference"] == "/abs/ref"
    assert cfg["dataset"]["ground_truth"] == str(tmp_path / "gt.csv")
    assert cfg["match"]["prior_file"] == str(tmp_path / "cfgs" / "prior.csv")
    assert cfg["dataset"]["working"] == "work"  # --set: as given, against the working directory


def test_library_defaults_outside_the_model_are_the_config_schemas():
    # The feature database and the readers take their keyword defaults from the schema; a
    # restated literal drifts (FeatureDatabase kept ratio 0.8 after the schema moved to 0.9).
    import inspect

    from bmmplace.features.featuredb import FeatureDatabase
    from bmmplace.features.vision import extract_sift
    from bmmplace.io.laserlog import read_laser_log

    cfg = config.Config()
    vision = cfg.binarise.vision.model_dump()
    params = inspect.signature(FeatureDatabase.__init__).parameters
    checked = [n for n in params if n in vision]
    assert len(checked) >= 9
    for name in checked:
        assert params[name].default == vision[name], name
    assert inspect.signature(extract_sift).parameters["on_bad_input"].default == cfg.dataset.on_bad_input
    p = inspect.signature(read_laser_log).parameters
    assert p["on_bad_input"].default == cfg.dataset.on_bad_input
    assert p["flaser_max_range"].default == cfg.extract.laser.flaser_max_range


def test_library_hints_name_config_keys_and_the_cli_words_them_as_flags():
    from bmmplace.errors import ConfigError, flag, rerun, setting

    err = ConfigError(
        "bad",
        path="cfg.yaml",
        hint=f"e.g. {setting('evaluate.peers', '[sad, bow]')}, {rerun('extract')}, or {flag('force', 'force=True')}",
    )
    assert str(err) == (
        "cfg.yaml: bad (e.g. evaluate.peers: [sad, bow], redo the extract stage (force=True), or force=True)"
    )
    assert err.format(cli=True) == (
        "cfg.yaml: bad (e.g. --set 'evaluate.peers=[sad, bow]', rerun `bmmplace extract` with --force, or --force)"
    )
    with pytest.raises(ConfigError) as exc:
        config.validate({"model": {"max_iter": "many"}}, "c.yaml")
    assert "--set" not in str(exc.value) and "model.max_iter: 100" in str(exc.value)
    assert "--set model.max_iter=100" in exc.value.format(cli=True)


def test_no_library_module_writes_a_command_line_flag_into_a_message():
    # Flags are the CLI's words (cli.guarded renders setting()/rerun()/flag() markers); only
    # the CLI, errors.render_hint (their CLI wording) and config.parse_set, which reports on a
    # --set argument, may name them.
    import ast

    pkg = ROOT / "bmmplace"
    offenders = []
    for path in sorted(pkg.rglob("*.py")):
        if path.name == "cli.py":
            continue
        tree = ast.parse(path.read_text())
        allowed = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and node.name in ("parse_set", "render_hint"):
                allowed |= {id(n) for n in ast.walk(node)}
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Module)):
                body = getattr(node, "body", [])
                if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                    allowed.add(id(body[0].value))  # docstrings may describe the CLI
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in allowed:
                if any(f in node.value for f in ("--set ", "--force", "--on-bad-input")):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert not offenders, offenders
