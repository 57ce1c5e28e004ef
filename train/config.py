"""YAML configs: named defaults in ``train/configs/``, ``base:`` inheritance, dotted CLI overrides.

A resolved config is a plain dict (what ``config.yaml`` in a run directory and the checkpoints hold). Code
reads its sections through typed views built from it: :class:`ModelConfig` (``model``, with
:class:`DepthConfig` and :class:`PoseConfig`), :class:`LossConfig`, :class:`OptimConfig`,
:class:`DataConfig` and :class:`TrainConfig` (``train``); ``AugConfig`` (``aug``) lives in
``train.augment``. Their field defaults are the only place the code defaults of a section are written.

:func:`load_config` checks every ``--set`` override and every section of the file against those typed sections
(:func:`check_config`): an unknown key names the nearest known one, a value of the wrong type or out of range
names what the key takes, each as one :class:`ConfigError` line.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

CONFIG_DIR = Path(__file__).parent / "configs"


class ConfigError(ValueError):
    """A config that cannot be resolved (unknown name, bad override, cycle, missing required key)."""


_S = TypeVar("_S")


def _section(cls: type[_S], section: Mapping[str, Any] | None, name: str) -> _S:
    """``cls`` from the known keys of a config section (lists become tuples; unknown keys are ignored)."""
    known = {f.name for f in dataclasses.fields(cls)}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in (section or {}).items() if k in known}
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [k for k in required if k not in kw]
    if missing:
        raise ConfigError(f"config section {name!r}: missing {', '.join(missing)}")
    return cls(**kw)


@dataclass(frozen=True)
class DepthConfig:
    """``model.depth``: the depth net (see ``train.models.build_depth_net``).

    Attributes:
        encoder: timm model name.
        decoder: ``dispnet`` or ``dpt``.
        pretrained: start from timm's ImageNet weights.
        img_size: (h, w) token grid of ViT-like encoders (``dpt``), or None.
        min_depth: depth of disparity 1.
        max_depth: depth of disparity 0.
    """

    encoder: str
    decoder: str = "dispnet"
    pretrained: bool = False
    img_size: tuple[int, int] | None = None
    min_depth: float = 0.1
    max_depth: float = 100.0

    @classmethod
    def from_dict(cls, section: Mapping[str, Any]) -> DepthConfig:
        """Build from the ``model.depth`` section of a resolved config."""
        return _section(cls, section, "model.depth")


@dataclass(frozen=True)
class PoseConfig:
    """``model.pose``: the pose (and intrinsics) net.

    Attributes:
        encoder: timm model name.
        pretrained: start from timm's ImageNet weights.
        learn_K: predict the intrinsics (else they come from the index).
        fwd_pose: the forward-motion constraint (see ``train.objective.compute_loss``).
        pose_scale: multiplies the pose outputs so the initial motion is small.
        head: ``conv`` (the authors' decoders: 2 x 3x3 conv 256 + ReLU, 1x1 conv, then pooling) or ``linear``
            (pool first, then one linear layer per output: what ``tiny`` uses, see ``train.models.PoseNet``).
    """

    encoder: str
    pretrained: bool = False
    learn_K: bool = True
    fwd_pose: bool = False
    pose_scale: float = 0.01
    head: str = "conv"

    @classmethod
    def from_dict(cls, section: Mapping[str, Any]) -> PoseConfig:
        """Build from the ``model.pose`` section of a resolved config."""
        return _section(cls, section, "model.pose")


@dataclass(frozen=True)
class ModelConfig:
    """``model``: the depth and pose nets.

    Attributes:
        depth: the depth net.
        pose: the pose net.
    """

    depth: DepthConfig
    pose: PoseConfig

    @classmethod
    def from_dict(cls, section: Mapping[str, Any]) -> ModelConfig:
        """Build from the ``model`` section of a resolved config."""
        if not isinstance(section.get("depth"), Mapping) or not isinstance(section.get("pose"), Mapping):
            raise ConfigError("config section 'model': needs 'depth' and 'pose' sections")
        return cls(DepthConfig.from_dict(section["depth"]), PoseConfig.from_dict(section["pose"]))


@dataclass(frozen=True)
class LossConfig:
    """``loss``: the self-supervised objective's switches and weights.

    Attributes:
        ssim_alpha: SSIM weight of the photometric error.
        smooth_weight: smoothness weight at full resolution (halved per scale).
        automask: Monodepth2's static-pixel automask.
        min_reproj: per-pixel minimum over supports (else their mean).
    """

    ssim_alpha: float = 0.85
    smooth_weight: float = 1e-3
    automask: bool = True
    min_reproj: bool = True

    @classmethod
    def from_dict(cls, section: Mapping[str, Any] | None) -> LossConfig:
        """Build from the ``loss`` section of a resolved config (absent: the defaults)."""
        return _section(cls, section, "loss")


@dataclass(frozen=True)
class OptimConfig:
    """``optim``: AdamW and the learning-rate schedule.

    Attributes:
        lr: base learning rate.
        weight_decay: AdamW weight decay.
        epochs: epochs the schedule is laid over (unless ``total_steps`` is set).
        encoder_lr_mult: the depth encoder's learning rate is ``lr`` times this.
        warmup_steps: linear warm-up steps.
        drop_epoch: the learning rate drops from this share of training on (None: ``epochs``, no drop).
        drop_gamma: factor of the drop.
        grad_clip: clip the gradient norm to this (None or 0: no clipping).
        total_steps: length of the schedule in optimizer steps (None: ``epochs`` epochs). ``train.max_steps``
            (``--max-steps``) only stops a run early; it never changes the schedule.
        warmup_epochs: epoch-level linear warm-up, the authors' ``LinearLR(start_factor=warmup_start,
            total_iters=warmup_epochs)`` (cfg/kbr/default.yaml): during epoch e < warmup_epochs the factor is
            ``warmup_start + (1 - warmup_start) * e / warmup_epochs``. 0: off (then ``warmup_steps`` applies).
        warmup_start: the factor the epoch warm-up starts from.
        accumulate: loader batches per optimizer step (gradient accumulation; the authors' Lightning
            ``accumulate_grad_batches: 2``, cfg/kbr/default.yaml, for an effective batch of 8). Epochs stay
            counted in loader batches, the schedule in optimizer steps (``ceil(batches / accumulate)`` per epoch).
        no_decay_norm_bias: no weight decay on biases and 1-D parameters (norms), timm's
            ``param_groups_weight_decay`` convention, which the authors get from ``create_optimizer_v2`` given
            the whole module (src/tools/parsers.py ``get_opt``). With a separate encoder learning rate they pass
            parameter groups, and timm then decays every parameter: ``kbr_pp`` sets this false to match.
    """

    lr: float
    weight_decay: float
    epochs: int
    encoder_lr_mult: float = 1.0
    warmup_steps: int = 0
    drop_epoch: float | None = None
    drop_gamma: float = 0.1
    grad_clip: float | None = None
    total_steps: int | None = None
    warmup_epochs: float = 0.0
    warmup_start: float = 0.0
    no_decay_norm_bias: bool = False
    accumulate: int = 1

    @classmethod
    def from_dict(cls, section: Mapping[str, Any]) -> OptimConfig:
        """Build from the ``optim`` section of a resolved config."""
        return _section(cls, section, "optim")

    def schedule(self, steps_per_epoch: int) -> tuple[int, int]:
        """Total optimizer steps and the step of the learning-rate drop.

        Args:
            steps_per_epoch: optimizer steps in one epoch.

        Returns:
            (total, drop_at): ``total_steps``, or ``epochs * steps_per_epoch`` when it is None.
        """
        total = int(self.total_steps or self.epochs * steps_per_epoch)
        drop_epoch = self.epochs if self.drop_epoch is None else self.drop_epoch
        return total, int(round(total * drop_epoch / self.epochs))


@dataclass(frozen=True)
class DataConfig:
    """``data``: image sizes, batching and sampling.

    Attributes:
        size: base (h, w) of every dataset.
        batch_size: samples per process and step.
        sizes: per dataset (h, w) overriding ``size``.
        workers: loader worker processes.
        n_per_epoch: samples an epoch draws per dataset (over ``train.data.N_PER_EPOCH``).
        k_max: largest support gap by category or dataset prefix (over ``{"default": 5}``).
        fixed_supp: always the +-1 supports.
        max_retries: redraws when a support frame is missing.
        val_batches: validation batches per val set (``val_batches * batch_size`` targets spread over its
            videos).
        jpeg_draft: decode JPEGs at a reduced DCT scale when the resize to the network input allows it.
        val_seed: seed of the validation sample (fixed across runs, so ``best.pt`` of two runs is picked on the
            same frames).
    """

    size: tuple[int, int]
    batch_size: int
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    workers: int = 4
    n_per_epoch: dict[str, int] = field(default_factory=dict)
    k_max: dict[str, int] = field(default_factory=dict)
    fixed_supp: bool = False
    max_retries: int = 10
    val_batches: int = 50
    jpeg_draft: bool = True
    val_seed: int = 0

    @classmethod
    def from_dict(cls, section: Mapping[str, Any]) -> DataConfig:
        """Build from the ``data`` section of a resolved config."""
        return _section(cls, section, "data")


@dataclass(frozen=True)
class TrainConfig:
    """``train``: the loop's settings.

    Attributes:
        max_steps: stop after this many optimizer steps, or at the schedule's end when sooner (None: at the
            schedule's end). It never changes the schedule (``optim.epochs``/``optim.total_steps``), so a run
            stopped early and resumed is the run that was never stopped.
        amp: mixed precision on CUDA: ``bf16``, ``fp16`` or ``none`` (CPU always runs float32).
        log_every: steps between ``log.jsonl`` records.
        ckpt_every: steps between ``last.pt`` checkpoints.
        tensorboard: write TensorBoard logs under ``RUN/tb`` (``train.runlog``).
        tb_images_every: steps between TensorBoard image panels (0: none).
        matmul: ``torch.set_float32_matmul_precision`` on CUDA: ``high`` (TF32 matmuls) as the authors'
            trainer sets it (cfg/kbr/default.yaml ``matmul: 'high'``), or ``highest`` (true fp32).
        cudnn_benchmark: let cuDNN pick the fastest convolution per shape, as the authors' ``benchmark: True``.
    """

    max_steps: int | None = None
    amp: str = "bf16"
    log_every: int = 20
    ckpt_every: int = 1000
    tensorboard: bool = True
    tb_images_every: int = 500
    matmul: str = "high"
    cudnn_benchmark: bool = True

    @classmethod
    def from_dict(cls, section: Mapping[str, Any] | None) -> TrainConfig:
        """Build from the ``train`` section of a resolved config (absent: the defaults)."""
        return _section(cls, section, "train")


def list_configs() -> list[str]:
    """Names of the bundled configs (``train/configs/*.yaml``), sorted."""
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


# ------------------------------------------------------------------------------------------- checking
_CHOICES = {"model.depth.decoder": ("dispnet", "dpt"), "model.pose.head": ("conv", "linear"),
            "train.amp": ("bf16", "fp16", "none"),
            "train.matmul": ("highest", "high", "medium"), "aug.araug_skip": ("ref", "size"),
            "aug.photometric_on": ("auto", "loader", "device")}
_AT_LEAST = {  # key -> smallest value it takes
    "seed": 0, "data.batch_size": 1, "data.workers": 0, "data.max_retries": 0, "data.val_batches": 1,
    "data.n_per_epoch.*": 1, "data.k_max.*": 1, "data.size": 1, "data.sizes.*": 1, "aug.randaug_ops": 0,
    "optim.epochs": 1, "optim.total_steps": 1, "optim.warmup_steps": 0, "optim.weight_decay": 0,
    "optim.encoder_lr_mult": 0, "optim.drop_gamma": 0, "optim.drop_epoch": 0, "optim.grad_clip": 0,
    "optim.accumulate": 1, "train.tb_images_every": 0,
    "train.max_steps": 1, "train.log_every": 1, "train.ckpt_every": 1, "loss.smooth_weight": 0,
    "loss.ssim_alpha": 0, "model.depth.img_size": 1, "data.val_seed": 0, "aug.araug_ref": 32,
    "aug.araug_eps": 0.01, "aug.araug_scale": 0.01,
}
_POSITIVE = ("optim.lr", "model.depth.min_depth", "model.depth.max_depth")
_PROBABILITIES = ("aug.flip", "aug.jitter", "aug.randaug", "aug.cutout", "aug.araug", "loss.ssim_alpha",
                  "aug.araug_eps", "aug.araug_scale")


def schema() -> dict[str, Any]:
    """The typed config keys: dotted section name -> its dataclass, top-level scalar key -> its type."""
    from train.augment import AugConfig  # torch-heavy, and it imports nothing of this module

    return {"model.depth": DepthConfig, "model.pose": PoseConfig, "loss": LossConfig, "optim": OptimConfig,
            "data": DataConfig, "train": TrainConfig, "aug": AugConfig, "seed": int}


def _sections(sch: dict[str, Any]) -> dict[str, Any]:
    """Every section path (``model`` included, as the parent of ``model.depth``) -> dataclass or None."""
    out = {k: v for k, v in sch.items() if dataclasses.is_dataclass(v)}
    for k in list(out):
        for i in range(1, k.count(".") + 1):
            out.setdefault(".".join(k.split(".")[:i]), None)
    return out


def known_keys() -> list[str]:
    """Every dotted key the schema knows (sections and their fields), for suggestions."""
    sch = _sections(schema())
    keys = [k for k in schema() if not dataclasses.is_dataclass(schema()[k])] + list(sch)
    for name, cls in sch.items():
        if cls is not None:
            keys += [f"{name}.{f.name}" for f in dataclasses.fields(cls)]
    return sorted(set(keys))


def _describe(tp: Any) -> str:
    """``tp`` in words: 'an integer', 'a number or null', 'a list of 2 integers', ..."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0]).split(' ', 1)[1]}s"
        return f"a list of {len(args)} {_describe(args[0]).split(' ', 1)[1]}s"
    if origin is dict or tp is dict:
        return "a mapping" + (f" of {_describe(args[1]).split(' ', 1)[1]}s" if args else "")
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string",
            type(None): "null"}.get(tp, getattr(tp, "__name__", str(tp)))


def _matches(value: Any, tp: Any) -> bool:
    """Whether a YAML value fits the annotation ``tp`` (ints count as floats, lists as tuples)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(value) == len(args) and all(_matches(v, a) for v, a in zip(value, args))
    if origin is dict or tp is dict:
        return isinstance(value, Mapping) and (not args or all(_matches(v, args[1]) for v in value.values()))
    return isinstance(value, tp) if isinstance(tp, type) else True


def _numbers(value: Any) -> list[float]:
    if isinstance(value, Mapping):
        return [x for v in value.values() for x in _numbers(v)]
    if isinstance(value, (list, tuple)):
        return [x for v in value for x in _numbers(v)]
    return [value] if isinstance(value, (int, float)) and not isinstance(value, bool) else []


def _check_value(key: str, value: Any, tp: Any) -> str | None:
    """Why ``value`` does not fit key ``key`` of type ``tp`` (None: it fits)."""
    if not _matches(value, tp):
        return f"{key} must be {_describe(tp)}, got {value!r}"
    if key in _CHOICES and value not in _CHOICES[key]:
        return f"{key} must be one of {', '.join(_CHOICES[key])}, got {value!r}"
    wild = key.rsplit(".", 1)[0] + ".*"
    lo = _AT_LEAST.get(key, _AT_LEAST.get(wild))
    nums = _numbers(value)
    if lo is not None and any(x < lo for x in nums):
        return f"{key} must be >= {lo}, got {value!r}"
    if key in _POSITIVE and any(x <= 0 for x in nums):
        return f"{key} must be > 0, got {value!r}"
    if key in _PROBABILITIES and any(not 0 <= x <= 1 for x in nums):
        return f"{key} must be in [0, 1], got {value!r}"
    return None


def _unknown(key: str) -> ConfigError:
    """'unknown key KEY: did you mean NEAREST?' (difflib over the dotted keys, then over their last parts)."""
    keys = known_keys()
    near = difflib.get_close_matches(key, keys, n=1, cutoff=0.6)
    if not near:
        last = key.rsplit(".", 1)[-1]
        by_last = {k.rsplit(".", 1)[-1]: k for k in reversed(keys)}
        near = [by_last[n] for n in difflib.get_close_matches(last, list(by_last), n=1, cutoff=0.75)]
    return ConfigError(f"unknown key {key}" + (f": did you mean {near[0]}?" if near else ""))


_FREE = object()  # a key outside the typed sections (e.g. ``resolved`` of a run's config.yaml)


def _key_type(key: str, sch: dict[str, Any]) -> Any:
    """What dotted ``key`` holds: its section's dataclass (None for ``model``), an annotation, or ``_FREE``.

    Raises:
        ConfigError: ``key`` lies inside a typed section but names no field of it.
    """
    sections = _sections(sch)
    if key in sections:
        return sections[key] or dict
    if key in sch:
        return sch[key]
    parent, _, last = key.rpartition(".")
    if parent in sections:
        hints = typing.get_type_hints(sections[parent]) if sections[parent] is not None else {}
        if last not in hints:
            raise _unknown(key)
        return hints[last]
    grand, _, name = parent.rpartition(".")
    if grand in sections:  # an entry of a mapping field (data.sizes.kitti), or nothing
        tp = typing.get_type_hints(sections[grand]).get(name) if sections[grand] is not None else None
        if typing.get_origin(tp) is not dict:
            raise _unknown(key)
        return typing.get_args(tp)[1]
    if any(key.startswith(s + ".") for s in sections):
        raise _unknown(key)
    return _FREE


def _check_node(key: str, value: Any, sch: dict[str, Any]) -> None:
    """Check ``value`` at dotted ``key`` against the schema (a section recursively).

    Raises:
        ConfigError: an unknown key, a value of the wrong type or out of range.
    """
    tp = _key_type(key, sch)
    if tp is _FREE:
        return
    if dataclasses.is_dataclass(tp) or (tp is dict and key in _sections(sch)):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} must be a mapping, got {value!r}")
        for k, v in value.items():
            _check_node(f"{key}.{k}", v, sch)
        return
    err = _check_value(key, value, tp)
    if err:
        raise ConfigError(err)


def check_config(cfg: Mapping[str, Any]) -> None:
    """Check every typed section of a resolved config (keys the schema does not type are left alone).

    Raises:
        ConfigError: an unknown key of a typed section, a value of the wrong type or out of range.
    """
    sch = schema()
    for k, v in cfg.items():
        _check_node(str(k), v, sch)


def load_config(name_or_path: str | Path, overrides: list[str] | tuple = ()) -> dict:
    """Resolve a config: the file (and its ``base`` chain) with ``KEY=VALUE`` overrides applied.

    Each override is checked against the typed sections (:func:`schema`) as it is applied, then the whole
    config (:func:`check_config`).

    Raises:
        ConfigError: unknown config, malformed YAML, unknown override key (naming the nearest known key),
            a value of the wrong type or out of range.
    """
    cfg = _read(name_or_path)
    sch = schema()
    for text in overrides:
        keys, value = parse_override(text)
        key = ".".join(keys)
        try:
            _check_node(key, value, sch)
            if _key_type(key, sch) is _FREE and not _has(cfg, keys):
                raise _unknown(key)
        except ConfigError as e:
            raise ConfigError(f"override {text}: {e}") from None
        node = cfg
        for i, k in enumerate(keys[:-1]):
            if node.get(k) is None and ".".join(keys[:i + 1]) in _sections(sch):
                node[k] = {}  # a section the file leaves to its defaults (e.g. ``loss``)
            if not isinstance(node.get(k), dict):
                raise ConfigError(f"override {text}: {'.'.join(keys[:i + 1])} is not a section")
            node = node[k]
        node[keys[-1]] = value
    try:
        check_config(cfg)
    except ConfigError as e:
        raise ConfigError(f"config {name_or_path}: {e}") from None
    return cfg


def _has(cfg: Mapping[str, Any], keys: list[str]) -> bool:
    node: Any = cfg
    for k in keys:
        if not isinstance(node, Mapping) or k not in node:
            return False
        node = node[k]
    return True


def save_config(cfg: dict, path: Path) -> None:
    """Write ``cfg`` as YAML (atomically, keys in order)."""
    import yaml

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(cfg, sort_keys=False))
    tmp.replace(path)
