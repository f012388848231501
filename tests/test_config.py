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
