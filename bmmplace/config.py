"""Configuration: defaults, YAML loading, ``--set`` overrides, validation, canonical form.

Every key and its default live in ``bmmplace/default.yaml`` (also ``configs/default.yaml``).
A user config is deep-merged over the defaults; an unknown key or a value of the wrong type
is a ``ConfigError`` (exit code 2).  YAML is only ever safe-loaded.
"""
from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import yaml

from bmmplace.errors import ConfigError

# Keys whose value may take more than the default's type.
UNION_TYPES: dict[str, tuple[type, ...]] = {
    "model.n_components": (int, str),
}

# Keys whose value must be one of a fixed set of words.
CHOICES: dict[str, tuple[str, ...]] = {
    "dataset.kind": ("laser-log", "image-folders", "sequences"),
    "dataset.on_bad_input": ("fail", "skip"),
    "model.method": ("em", "vb"),
    "model.init": ("auto", "views", "kmeans++", "random"),
    "model.noise": ("estimated", "fixed", "none"),
    "model.weighting": ("none", "per-bit", "learnt"),
    "model.precision": ("auto", "float32", "float64"),
    "match.prior": ("auto", "uniform", "sequence", "file"),
    "evaluate.truth": ("auto", "poses", "loops", "csv"),
    "extract.laser.boundary_no_return": ("cap", "drop"),
    "binarise.vision.index": ("auto", "exact", "flann"),
}

# Word values allowed for keys of UNION_TYPES that also take a number.
WORDS: dict[str, tuple[str, ...]] = {
    "model.n_components": ("views", "bic"),
}

# Keys under these sections take free-form sub-mappings (nothing to check against).
OPEN_SECTIONS: tuple[str, ...] = ()


def defaults() -> dict:
    """The default configuration, freshly parsed."""
    text = (Path(__file__).parent / "default.yaml").read_text()
    return yaml.safe_load(text)


def _type_name(value) -> str:
    return "null" if value is None else type(value).__name__


def _check(key: str, value: Any, default: Any, path) -> Any:
    """Check one leaf value against its default; returns the (possibly coerced) value."""
    if key in UNION_TYPES:
        if value is None or isinstance(value, bool) or not isinstance(value, UNION_TYPES[key]):
            raise ConfigError(f"{key} must be one of {', '.join(t.__name__ for t in UNION_TYPES[key])}, "
                              f"not {_type_name(value)} {value!r}", path=path,
                              hint=f"e.g. --set {key}={default}")
        if isinstance(value, str) and value not in WORDS.get(key, ()):
            raise ConfigError(f"{key} must be a number or one of {', '.join(WORDS[key])}, not {value!r}",
                              path=path, hint=f"e.g. --set {key}={default}")
        return value
    if default is None or value is None:
        pass
    elif isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, not {value!r}", path=path,
                              hint=f"e.g. --set {key}={'true' if default else 'false'}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, not {_type_name(value)} {value!r}", path=path,
                              hint=f"e.g. --set {key}={default}")
        value = float(value)
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"{key} must be an integer, not {_type_name(value)} {value!r}",
                                  path=path, hint=f"e.g. --set {key}={default}")
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, not {_type_name(value)} {value!r}", path=path,
                              hint=f"e.g. --set {key}={default}")
    elif isinstance(default, list):
        if not isinstance(value, list):
            raise ConfigError(f"{key} must be a list, not {_type_name(value)} {value!r}", path=path,
                              hint=f"e.g. --set '{key}={json.dumps(default)}'")
    if key in CHOICES and value is not None and value not in CHOICES[key]:
        raise ConfigError(f"{key} must be one of {', '.join(CHOICES[key])}, not {value!r}", path=path,
                          hint=f"e.g. --set {key}={CHOICES[key][0]}")
    return value


def merge(base: dict, override: dict, path=None, prefix: str = "") -> dict:
    """Deep-merge ``override`` into a copy of ``base``, refusing unknown keys."""
    out = copy.deepcopy(base)
    if not isinstance(override, dict):
        raise ConfigError("the configuration must be a mapping of keys to values", path=path,
                          hint="see configs/default.yaml for the layout")
    for key, value in override.items():
        dotted = f"{prefix}{key}"
        if not isinstance(key, str):
            raise ConfigError(f"key {key!r} is not a string", path=path, hint="use plain words as keys")
        if key not in out:
            if prefix.rstrip(".") in OPEN_SECTIONS:
                out[key] = copy.deepcopy(value)
                continue
            known = ", ".join(sorted(out)) or "none"
            raise ConfigError(f"unknown key {dotted!r}", path=path,
                              hint=f"known keys{' under ' + prefix.rstrip('.') if prefix else ''}: {known}")
        if isinstance(out[key], dict) and out[key]:
            if not isinstance(value, dict):
                raise ConfigError(f"{dotted} must be a mapping, not {_type_name(value)} {value!r}",
                                  path=path, hint="see configs/default.yaml for its keys")
            out[key] = merge(out[key], value, path, dotted + ".")
        elif isinstance(out[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{dotted} must be a mapping, not {_type_name(value)} {value!r}",
                                  path=path, hint="see configs/default.yaml for its keys")
            out[key] = copy.deepcopy(value)
        else:
            out[key] = _check(dotted, value, out[key], path)
    return out


def parse_set(item: str) -> tuple[list[str], Any]:
    """``a.b.c=VALUE`` -> (["a", "b", "c"], parsed YAML scalar or list)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r} is not KEY=VALUE", hint="e.g. --set dataset.split=0.5")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {item!r} has an empty key", hint="e.g. --set dataset.split=0.5")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as err:
        raise ConfigError(f"--set {key}: value {raw!r} is not valid YAML",
                          hint="quote strings with special characters") from err
    if isinstance(value, dict):
        raise ConfigError(f"--set {key}: give one key at a time, not a mapping",
                          hint=f"e.g. --set {key}.SUBKEY=VALUE")
    return key.split("."), value


def _nest(keys: list[str], value):
    out = value
    for key in reversed(keys):
        out = {key: out}
    return out


def load_file(path) -> dict:
    """Safe-load a YAML config file; must be a mapping (an empty file is an empty mapping)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError as err:
        raise ConfigError("config file not found", path=p, hint="check the path given to -c/--config") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file: {getattr(err, 'strerror', None) or err}", path=p,
                          hint="give a readable UTF-8 YAML file") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = None if mark is None else mark.line + 1
        raise ConfigError("not valid YAML", path=p, line=line,
                          hint="fix the syntax; see configs/default.yaml") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"the config must be a mapping of keys to values, not a {_type_name(data)}",
                          path=p, hint="see configs/default.yaml for the layout")
    return data


def load(path=None, sets: tuple[str, ...] | list[str] = ()) -> dict:
    """The effective configuration: defaults, then the file, then each ``--set`` in order."""
    cfg = defaults()
    if path is not None:
        cfg = merge(cfg, load_file(path), path=path)
    for item in sets:
        keys, value = parse_set(item)
        cfg = merge(cfg, _nest(keys, value), path="--set")
    if path is not None:
        cfg["_config_dir"] = str(Path(path).resolve().parent)
    return cfg


def canonical_json(obj) -> str:
    """Sorted keys, no whitespace: equal configs give equal strings (and hashes)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def dump(cfg: dict) -> str:
    """The configuration as YAML, without internal keys."""
    clean = {k: v for k, v in cfg.items() if not k.startswith("_")}
    return yaml.safe_dump(clean, sort_keys=False, default_flow_style=None)


def get(cfg: dict, dotted: str):
    node = cfg
    for part in dotted.split("."):
        node = node[part]
    return node
