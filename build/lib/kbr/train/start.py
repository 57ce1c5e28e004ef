"""Where a run's nets start: a resume, an ``--init`` checkpoint, or the weights their config names.

:func:`plan_start` decides before the run reads any data, so a wrong path, an unknown tag, an offline hub with an
empty cache or an ``--init`` checkpoint of another architecture stops the run in seconds with one line. A net
that a checkpoint fills (every net on a resume; on ``--init``, the nets the checkpoint holds) is built with
``pretrained=False`` and never touches the hub; the others start from their ``model.*.pretrained`` weights
(``train.models.weights``). :func:`apply_start` loads the ``--init`` weights into the built nets and says what was
loaded and what starts fresh. ``RUN/config.yaml`` records each net's start under ``resolved.weights``: the
weights or checkpoint and its sha256.

``--init`` reads our ``last.pt`` (depth and pose nets) and ``best.pt`` (depth net), and the KBR authors' Lightning
checkpoint: its depth net (``train.checkpoints.lightning_to_ours``) and, where present, its pose net
(``nets.pose.*``, jspenmar/slowtv_monodepth ``src/networks/pose.py``). Their pose net is ours with other names:
the encoder (``encoder.``) and the 1x1 squeeze (``squeeze.0.``) are the same; each of their decoders
``decoders.{pose,focal,offset}`` is ``block, block, conv`` (``0.0.``, ``1.0.``, ``2.``), ours ``pose``, ``focal``,
``centre`` with the same three convolutions at ``0.``, ``2.``, ``4.``. Their pose convolution has 12 outputs, a
pose for each of 2 images of which their trainer uses the first; ours has those first 6.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from kbr.train.checkpoints import depth_state_for_init, load_checkpoint, load_depth_state
from kbr.train.config import Config, ConfigError
from kbr.train.models.weights import arch, resolve, sha256

NETS = ("depth", "pose")  # what --init can fill (--init-nets picks)
POSE_PREFIX = "nets.pose."
HEADS = {"pose": "pose", "focal": "focal", "offset": "centre"}  # the authors' decoders -> our heads
LAYERS = {"0.0": "0", "1.0": "2", "2": "4"}  # their block (conv + ReLU), block, conv -> our Sequential's convs
POSE_OUT = 6  # the first of their 2 pose slots: axis-angle (3) and translation (3)
PARTS = {"encoder": "encoder", "squeeze": "squeeze", "pose": "pose head", "focal": "focal head",
         "centre": "principal-point head"}


@dataclass
class Start:
    """How a run's nets start (see :func:`plan_start`).

    Attributes:
        cfg: the config the nets are built from: the run's, with ``pretrained: false`` for every net a checkpoint
            fills.
        weights: ``resolved.weights`` for ``RUN/config.yaml``: per net, what it starts from.
        init: ``--init``: per net (``depth``, ``pose``), its weights in our keys.
        kind: ``--init``: ``kbr`` or ``lightning``.
        notes: ``--init``: why a net starts fresh, per net.
    """

    cfg: Config
    weights: dict
    init: dict[str, dict] = field(default_factory=dict)
    kind: str | None = None
    notes: dict[str, str] = field(default_factory=dict)


def lightning_pose_to_ours(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The authors' ``nets.pose.*`` keys as our ``PoseNet``'s (other nets are dropped).

    Raises:
        ValueError: a pose-net key that is none of the encoder, squeeze or decoder convolutions.
    """
    out = {}
    for key, value in state.items():
        if not key.startswith(POSE_PREFIX):
            continue
        k = key[len(POSE_PREFIX):]
        if k.startswith(("encoder.", "squeeze.")):
            out[k] = value
            continue
        parts = k.split(".")
        layer = ".".join(parts[2:-1])
        if len(parts) < 4 or parts[0] != "decoders" or parts[1] not in HEADS or layer not in LAYERS:
            raise ValueError(f"unexpected pose-net key {key!r}")
        if parts[1] == "pose" and layer == "2":
            value = value[:POSE_OUT]
        out[f"{HEADS[parts[1]]}.{LAYERS[layer]}.{parts[-1]}"] = value
    return out


def _pose_of(ck: dict, kind: str) -> tuple[dict | None, dict]:
    """A checkpoint's pose net: (its weights in our keys or None, what it is: encoder architecture, head, learn_K)."""
    if kind == "kbr":
        state = (ck.get("model") or {}).get("pose")
        pose = ((ck.get("config") or {}).get("model") or {}).get("pose") or {}
        return state, {"encoder": arch(str(pose.get("encoder", "?"))), "head": pose.get("head", "conv")}
    state = lightning_pose_to_ours(ck["state_dict"]) or None
    try:
        pose = dict(ck["hyper_parameters"]["cfg"]["net"]["pose"])
    except (KeyError, TypeError):
        pose = {}
    return state, {"encoder": arch(str(pose.get("enc_name", "?"))), "head": "conv"}


def init_states(path: Path, cfg: Config, nets: tuple[str, ...] = NETS) -> tuple[dict[str, dict], str, dict[str, str]]:
    """The nets an ``--init`` checkpoint holds, in our keys, checked against the run's ``model`` section.

    Args:
        path: our ``last.pt``/``best.pt`` or the authors' Lightning ``.ckpt``.
        cfg: the run's config.
        nets: the nets to take from it (``--init-nets``); the others start fresh.

    Returns:
        (per net its weights, the checkpoint's kind: ``kbr`` or ``lightning``, per net why it starts fresh).

    Raises:
        ConfigError: an unreadable or unsafe file, or a depth net of another architecture.
    """
    try:
        ck = load_checkpoint(path)
        depth, arch_depth, kind = depth_state_for_init(path, ck)
    except (FileNotFoundError, ValueError) as e:
        raise ConfigError(f"--init {e}") from None
    dc, pc = cfg.model.depth, cfg.model.pose
    want = {"encoder": dc.encoder, "decoder": dc.decoder}
    if "depth" in nets and want != arch_depth:
        raise ConfigError(f"--init {path}: its depth net is {arch_depth['encoder']} + {arch_depth['decoder']}, the "
                          f"config's model.depth is {want['encoder']} + {want['decoder']} "
                          f"(set model.depth.encoder/decoder)")
    states, notes = ({"depth": depth} if "depth" in nets else {}), {}
    if "pose" not in nets:
        return states, kind, {"pose": "not in --init-nets"}
    try:
        pose, arch_pose = _pose_of(ck, kind)
    except ValueError as e:
        raise ConfigError(f"--init {path}: {e}") from None
    ours = {"encoder": arch(pc.encoder), "head": pc.head}
    if pose is None:
        notes["pose"] = "the checkpoint has none"
    elif ours != arch_pose:
        notes["pose"] = (f"the checkpoint's is {arch_pose['encoder']} with {arch_pose['head']} heads, the config's "
                         f"{ours['encoder']} with {ours['head']} heads")
    else:
        states["pose"] = pose
    if "depth" not in nets:
        notes["depth"] = "not in --init-nets"
    return states, kind, notes


def _without_weights(cfg: Config, nets) -> Config:
    for net in nets:
        cfg = cfg.replace(f"model.{net}", pretrained=False)
    return cfg


def _previous_weights(path: Path) -> dict | None:
    """``resolved.weights`` of a run's ``config.yaml`` (a resumed run keeps what it first started from)."""
    import yaml

    try:
        return ((yaml.safe_load(path.read_text()) or {}).get("resolved") or {}).get("weights")
    except (OSError, yaml.YAMLError):
        return None


def plan_start(cfg: Config, out: Path, resumed: bool, init: str | Path | None,
               init_nets: tuple[str, ...] = NETS) -> Start:
    """Decide how the nets start, before any data is read.

    Args:
        cfg: the run's config.
        out: the run directory.
        resumed: the run resumes from ``out/last.pt`` (``init`` is then ignored).
        init: ``--init`` checkpoint, or None.
        init_nets: the nets ``init`` fills (``--init-nets``: ``depth``, ``pose`` or both); the others start from
            their ``model.*.pretrained`` weights.

    Returns:
        The :class:`Start`: build the nets from ``Start.cfg``, then :func:`apply_start`.

    Raises:
        ConfigError: a ``pretrained`` value that names nothing, weights not in the cache while the hub is offline
            (``train.models.weights.resolve``), an ``--init`` checkpoint that cannot be read or is of another
            architecture.
    """
    if resumed:
        weights = _previous_weights(out / "config.yaml") or {"resumed": str(out / "last.pt")}
        return Start(_without_weights(cfg, ("depth", "pose")), weights)
    bad = [n for n in init_nets if n not in NETS]
    if bad or not init_nets:
        raise ConfigError(f"--init-nets {','.join(init_nets)}: choose depth, pose or depth,pose")
    states, kind, notes, weights = {}, None, {}, {}
    if init is not None:
        states, kind, notes = init_states(Path(init), cfg, tuple(init_nets))
        digest = sha256(Path(init))
        weights = {net: {"init": str(init), "kind": kind, "sha256": digest} for net in states}
    for net in ("depth", "pose"):
        if net not in states:
            sec = getattr(cfg.model, net)
            src = resolve(sec.encoder, sec.pretrained, f"model.{net}.pretrained")
            weights[net] = src.record() if src is not None else {"pretrained": False}
    return Start(_without_weights(cfg, states), weights, states, kind, notes)


def collapse_hint(weights: dict) -> str:
    """What the collapse warning adds for a run whose pose net came from ``--init``.

    ``weights`` is ``resolved.weights`` (a resumed run keeps its first start's). A pose net trained on another scene's
    motion can drive the depth to a constant (issue 26; docs/experiments/2026-12-20-fine-tuning-from-weights.md).
    """
    if "init" in (weights.get("pose") or {}):
        return "; the pose net came from --init: try --init-nets depth (a fresh pose net)"
    return ""


def load_pose_state(net: torch.nn.Module, state: dict, path: str | Path) -> list[str]:
    """Load a pose-net state dict; heads the checkpoint lacks (or the net lacks) stay as they are.

    Returns:
        Our parts the checkpoint filled (``encoder``, ``squeeze``, ``pose head``, ...), in order.

    Raises:
        ValueError: a tensor of another shape, or no encoder weights.
    """
    own = net.state_dict()
    shapes = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in state.items()
              if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if shapes:
        raise ValueError(f"{path}: pose-net weights do not fit the net (shape {', '.join(shapes[:3])})")
    fits = {k: v for k, v in state.items() if k in own}
    if not any(k.startswith("encoder.") for k in fits):
        raise ValueError(f"{path}: the pose net has no encoder weights")
    net.load_state_dict(fits, strict=False)
    loaded = {k.split(".", 1)[0] for k in fits}
    complete = [p for p in PARTS if p in loaded and all(k in fits for k in own if k.split(".", 1)[0] == p)]
    if len(complete) != len(loaded):
        raise ValueError(f"{path}: the pose net's {', '.join(PARTS[p] for p in sorted(loaded - set(complete)))} "
                         f"weights are incomplete")
    return [PARTS[p] for p in complete]


def apply_start(start: Start, model: torch.nn.Module, init: str | Path | None, verbose: bool = True) -> list[str]:
    """Load the ``--init`` weights into the built nets (``model.depth``, ``model.pose``) and say what starts fresh.

    Args:
        start: the plan.
        model: the run's ``KBRModel`` (built from ``start.cfg``).
        init: the ``--init`` checkpoint (for messages).
        verbose: print the summary line.

    Returns:
        The summary lines (``init: ...``), empty without ``--init``.

    Raises:
        ConfigError: weights that do not fit the nets (the message names the keys).
    """
    if not start.init:
        return []
    loaded, fresh = [], []
    try:
        if "depth" in start.init:
            load_depth_state(model.depth, start.init["depth"], init, allow_missing_heads=start.kind == "lightning")
            loaded.append("depth net")
        if "pose" in start.init:
            parts = load_pose_state(model.pose, start.init["pose"], init)
            loaded.append(f"pose net ({', '.join(parts)})")
            fresh += [PARTS[p] for p in ("focal", "centre") if hasattr(model.pose, p) and PARTS[p] not in parts]
    except ValueError as e:
        raise ConfigError(f"--init {e}") from None
    for net in reversed(NETS):
        if net in start.notes:
            src = start.weights.get(net, {})
            fresh.insert(0, f"{net} net ({start.notes[net]}; from model.{net}.pretrained={src.get('pretrained')})")
    what = "the KBR authors' Lightning checkpoint" if start.kind == "lightning" else "a kbr checkpoint"
    lines = [f"init: from {init} ({what}): {'; '.join(loaded)}",
             f"init: fresh: {', '.join(fresh + ['optimizer', 'LR schedule', 'step count'])}"]
    if verbose:
        print("\n".join(lines), flush=True)
    return lines
