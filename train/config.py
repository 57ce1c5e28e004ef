"""YAML configs: named defaults in ``train/configs/``, ``base:`` inheritance, dotted CLI overrides."""

from __future__ import annotations

import copy
from pathlib import Path

CONFIG_DIR = Path(__file__).parent / "configs"


class ConfigError(ValueError):
    """A config that cannot be resolved (unknown name, bad override, cycle)."""


def list_configs() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def merge(base: dict, over: dict) -> dict:
    """Recursive dict merge: values of ``over`` win; nested dicts merge."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _read(name_or_path: str | Path, seen: tuple = ()) -> dict:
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
        raise ConfigError(f"config {p}: {e}") from None
    if not isinstance(cfg, dict):
        raise ConfigError(f"config {p}: must be a mapping")
    base = cfg.pop("base", None)
    if base is not None:
        base_path = base if Path(base).suffix == "" else p.parent / base
        cfg = merge(_read(base_path, (*seen, p.resolve())), cfg)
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


def load_config(name_or_path: str | Path, overrides: list[str] | tuple = ()) -> dict:
    """Resolve a config: the file (and its ``base`` chain) with ``KEY=VALUE`` overrides applied.

    Raises:
        ConfigError: unknown config, malformed YAML, unknown override key.
    """
    cfg = _read(name_or_path)
    for text in overrides:
        keys, value = parse_override(text)
        node = cfg
        for k in keys[:-1]:
            if not isinstance(node.get(k), dict):
                raise ConfigError(f"override {text!r}: {k!r} is not a section")
            node = node[k]
        if keys[-1] not in node and not (isinstance(node, dict) and keys[0] in ("data",) and len(keys) > 2):
            raise ConfigError(f"override {text!r}: unknown key {'.'.join(keys)}")
        node[keys[-1]] = value
    return cfg


def save_config(cfg: dict, path: Path) -> None:
    import yaml

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(cfg, sort_keys=False))
    tmp.replace(path)
