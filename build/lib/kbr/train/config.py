"""The config's door: YAML files with ``base:`` inheritance, ``--set key.path=value`` overrides, one typed result.

:func:`load_config` reads a named config (``train/configs/<name>.yaml``) or a YAML path, follows its ``base``
chain, applies the overrides and returns one frozen :class:`~train.sections.Config`, validated by pydantic
(``train.sections``). Nothing past this door parses a config again: ``fit``, the datasets, the loader and the nets
take typed sections. The other door is a checkpoint's stored config: :func:`parse_config`.

Errors are one :class:`ConfigError` line naming the key, what it takes and what it got, with the nearest known
key for a typo (``unknown key optim.lrr: did you mean optim.lr?``).
"""

from __future__ import annotations

import copy
import difflib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from kbr.train.sections import (  # noqa: F401  (the sections are part of this module's interface)
    AugConfig,
    Config,
    DataConfig,
    DepthConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    PoseConfig,
    TrainConfig,
    as_tuples,
)

CONFIG_DIR = Path(__file__).parent / "configs"


class ConfigError(ValueError):
    """A config that cannot be resolved (unknown name, bad override, cycle, a key of the wrong type or range)."""


def list_configs() -> list[str]:
    """Names of the bundled configs (``train/configs/*.yaml``), sorted."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


TABLES = ("data.sizes", "data.n_per_epoch", "data.k_max")  # per-dataset tables: a config states each one whole


def merge(base: dict, over: dict, path: str = "") -> dict:
    """Recursive dict merge: values of ``over`` win; nested dicts merge, except the per-dataset tables.

    ``over`` replaces a per-dataset table (``TABLES``) whole, so a config's table means what it says: ``tiny``'s
    ``n_per_epoch: {default: 400}`` is 400 for every dataset, not 400 beside ``kbr``'s 30,000 for ``slowtv``.
    """
    out = copy.deepcopy(base)
    for k, v in over.items():
        key = f"{path}{k}"
        nested = isinstance(v, dict) and isinstance(out.get(k), dict) and key not in TABLES
        out[k] = merge(out[k], v, key + ".") if nested else copy.deepcopy(v)
    return out


def read_yaml(name_or_path: str | Path, seen: tuple = ()) -> dict:
    """The raw mapping of a config file with its ``base`` chain merged in (no validation).

    Raises:
        ConfigError: no such name or file, malformed YAML, not a mapping, a ``base`` cycle.
    """
    import yaml

    p = Path(name_or_path)
    if not p.suffix:
        p = CONFIG_DIR / f"{name_or_path}.yaml"
    if not p.is_file():
        raise ConfigError(f"config {name_or_path!r}: no such file or name (names: {', '.join(list_configs())})")
    if p.resolve() in seen:
        raise ConfigError(f"config {p}: 'base' cycle")
    try:
        cfg = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config {p}: {' '.join(str(e).split())}") from None
    if not isinstance(cfg, dict):
        raise ConfigError(f"config {p}: must be a mapping")
    base = cfg.pop("base", None)
    if base is not None:
        base_path = base if Path(base).suffix == "" else p.parent / base
        cfg = merge(read_yaml(base_path, (*seen, p.resolve())), cfg)
    return cfg


def parse_override(text: str) -> tuple[list[str], object]:
    """``a.b.c=value`` -> (["a", "b", "c"], YAML-parsed value)."""
    import yaml

    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE, e.g. optim.lr=1e-4")
    key, value = text.split("=", 1)
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError:
        parsed = value
    if isinstance(parsed, str):  # YAML reads 1e-4 as a string
        try:
            parsed = float(parsed)
        except ValueError:
            pass
    return key.strip().split("."), parsed


# ------------------------------------------------------------------------------------------- errors in words
def _strip(tp: Any) -> tuple[Any, list]:
    """``Annotated[T, ...]`` -> (T, its constraints); anything else -> (tp, [])."""
    if typing.get_origin(tp) is typing.Annotated:
        args = typing.get_args(tp)
        return args[0], [m for a in args[1:] for m in getattr(a, "metadata", [a])]
    return tp, []


def _describe(tp: Any) -> str:
    """``tp`` in words: 'an integer', 'a number or null', 'a list of 2 integers', ..."""
    tp, _ = _strip(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(map(str, args))
    if origin is tuple:
        return f"a list of {len(args)} {_describe(args[0]).split(' ', 1)[1]}s"
    if origin is dict:
        return f"a mapping of {_describe(args[1]).split(' ', 1)[1]}s"
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return "a mapping"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string",
            type(None): "null"}.get(tp, "any value")


def known_keys(model: type[BaseModel] = Config, prefix: str = "") -> list[str]:
    """Every dotted key the typed config knows (sections and their fields), for suggestions."""
    keys = []
    for name, f in model.model_fields.items():
        keys.append(prefix + name)
        if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel):
            keys += known_keys(f.annotation, f"{prefix}{name}.")
    return sorted(keys)


def _nearest(key: str) -> str:
    """': did you mean NEAREST?' (difflib over the dotted keys, then over their last parts), or ''."""
    keys = known_keys()
    near = difflib.get_close_matches(key, keys, n=1, cutoff=0.6)
    if not near:
        last = key.rsplit(".", 1)[-1]
        by_last = {k.rsplit(".", 1)[-1]: k for k in reversed(keys)}
        near = [by_last[n] for n in difflib.get_close_matches(last, list(by_last), n=1, cutoff=0.75)]
    return f": did you mean {near[0]}?" if near else ""


def _walk(loc: tuple) -> tuple[list[str], Any, list, bool]:
    """Follow a pydantic error location through the sections.

    Returns:
        (the dotted key's parts, the annotation there, its constraints, whether the location ended on that key
        (False: it went on into a tuple's items or a union's members)).
    """
    node: Any = Config
    parts: list[str] = []
    meta: list = []
    for i, item in enumerate(loc):
        if isinstance(node, type) and issubclass(node, BaseModel) and item in node.model_fields:
            f = node.model_fields[item]
            node, meta = f.annotation, list(f.metadata)
        elif typing.get_origin(_strip(node)[0]) is dict and isinstance(item, str):
            node, meta = _strip(typing.get_args(_strip(node)[0])[1])
        else:
            return parts + ([str(item)] if i == len(loc) - 1 and isinstance(item, str) else []), node, meta, False
        parts.append(str(item))
    return parts, node, meta, True


def _value_at(raw: Mapping, parts: list[str]) -> Any:
    node: Any = raw
    for p in parts:
        node = node.get(p) if isinstance(node, Mapping) else None
    return node


def _bounds(meta: list, err: dict) -> str:
    """'>= 1', '> 0', 'in [0, 1]' from a field's constraints (or the error's own context)."""
    lim = {k: getattr(m, k) for m in meta for k in ("ge", "gt", "le", "lt") if getattr(m, k, None) is not None}
    if not lim:
        lim = {k: v for k, v in (err.get("ctx") or {}).items() if k in ("ge", "gt", "le", "lt")}
    if "ge" in lim and "le" in lim:
        return f"in [{lim['ge']}, {lim['le']}]"
    return " and ".join(f"{ {'ge': '>=', 'gt': '>', 'le': '<=', 'lt': '<'}[k]} {v}" for k, v in lim.items())


def _bounds_of(tp: Any, meta: list) -> list:
    """The constraints of a field, or of its tuple's items (``data.size``: each side >= 1)."""
    tp = _strip(tp)[0]
    for a in typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType, tuple) else ():
        meta = meta + _strip(a)[1]
    return meta


def explain(err: dict, raw: Mapping) -> str:
    """One pydantic error of validating ``raw`` in words: ``KEY must be ..., got VALUE`` or ``unknown key KEY``."""
    parts, tp, meta, whole = _walk(tuple(err["loc"]))
    key = ".".join(parts)
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"unknown key {key}{_nearest(key)}"
    if kind == "missing" and whole:
        return f"{key} is required"
    if kind == "value_error":
        return f"{key} {err['msg'].removeprefix('Value error, ')}"
    value = _value_at(raw, parts)
    if kind in ("greater_than_equal", "greater_than", "less_than_equal", "less_than"):
        return f"{key} must be {_bounds(_bounds_of(tp, meta), err)}, got {value!r}"
    return f"{key} must be {_describe(tp)}, got {value!r}"


def parse_config(raw: Mapping[str, Any], where: str = "config") -> Config:
    """Validate a raw mapping (a file's, a run's ``config.yaml``, a checkpoint's) into a :class:`Config`.

    Raises:
        ConfigError: ``WHERE: KEY must be ...`` for the first key that breaks the schema.
    """
    try:
        return Config.model_validate(as_tuples(dict(raw)))
    except ValidationError as e:
        raise ConfigError(f"{where}: {explain(e.errors()[0], raw)}") from None


def load_config(name_or_path: str | Path, overrides: list[str] | tuple = ()) -> Config:
    """Resolve a config: the file (and its ``base`` chain) with ``KEY=VALUE`` overrides applied, validated once.

    Raises:
        ConfigError: unknown config, malformed YAML, a malformed override, a key that is unknown (naming the
            nearest known key), of the wrong type or out of range. An error in a key an override set names the
            override (``override optim.lr=abc: optim.lr must be a number, got 'abc'``).
    """
    raw = read_yaml(name_or_path)
    owners: list[tuple[str, str]] = []  # (dotted key, override text)
    for text in overrides:
        keys, value = parse_override(text)
        node = raw
        for i, k in enumerate(keys[:-1]):
            if node.get(k) is None:
                node[k] = {}  # a section the file leaves to its defaults (e.g. ``loss``)
            node = node[k]
            if not isinstance(node, dict):
                raise ConfigError(f"override {text}: {'.'.join(keys[:i + 1])} is not a section")
        node[keys[-1]] = value
        owners.append((".".join(keys), text))
    try:
        return Config.model_validate(as_tuples(raw))
    except ValidationError as e:
        err = e.errors()[0]
        message = explain(err, raw)
        key = ".".join(_walk(tuple(err["loc"]))[0])
        for okey, text in reversed(owners):
            if key == okey or key.startswith(okey + ".") or okey.startswith(key + "."):
                raise ConfigError(f"override {text}: {message}") from None
        raise ConfigError(f"config {name_or_path}: {message}") from None


def save_config(cfg: Config | Mapping, path: Path) -> None:
    """Write ``cfg`` as YAML (atomically, keys in order)."""
    import yaml

    data = cfg.to_dict() if isinstance(cfg, Config) else dict(cfg)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(data, sort_keys=False))
    tmp.replace(path)
