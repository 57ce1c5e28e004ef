"""The typed config: one frozen pydantic model per section, the only place a section's defaults are written.

:class:`Config` is what ``train.config.load_config`` returns and what ``fit``, the datasets, the loader and the
nets take. Every section forbids unknown keys, checks types strictly (an integer is not a float's stand-in the
other way round, ``"3"`` is not a number, ``1`` is not ``true``) and states its ranges and choices in the field
(``Field(ge=...)``, ``Literal[...]``), so validation is pydantic's and ``train.config`` only words its errors.
Why pydantic v2 and not OmegaConf: docs/architecture.md, "The config".
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

PosInt = Annotated[int, Field(ge=1)]
NonNegInt = Annotated[int, Field(ge=0)]
Prob = Annotated[float, Field(ge=0, le=1)]
HW = tuple[PosInt, PosInt]
Share = Annotated[float, Field(ge=0.01, le=1)]  # a share of an image side or of its pixels


class Section(BaseModel):
    """A config section: frozen, strict, no unknown keys."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def default_of(cls: type[BaseModel], name: str) -> Any:
    """The default of field ``name`` of section ``cls`` (for function signatures that mirror a section)."""
    return cls.model_fields[name].default


class DepthConfig(Section):
    """``model.depth``: the depth net (see ``train.models.build_depth_net``).

    Attributes:
        encoder: timm model name.
        decoder: ``dispnet`` or ``dpt``.
        pretrained: where the encoder starts: false (random), true (timm's default weights, from the hub or its
            cache), a timm tag (``convnext_base.fb_in1k``) or a path to a weights file or model folder
            (``train.models.weights``).
        img_size: (h, w) token grid of ViT-like encoders (``dpt``), or None.
        min_depth: depth of disparity 1.
        max_depth: depth of disparity 0.
    """

    encoder: str
    decoder: Literal["dispnet", "dpt"] = "dispnet"
    pretrained: bool | str = False
    img_size: HW | None = None
    min_depth: Annotated[float, Field(gt=0)] = 0.1
    max_depth: Annotated[float, Field(gt=0)] = 100.0


class PoseConfig(Section):
    """``model.pose``: the pose (and intrinsics) net.

    Attributes:
        encoder: timm model name.
        pretrained: where the encoder starts, as ``model.depth.pretrained``; timm adapts 3-channel weights to
            the 6-channel stem.
        learn_K: predict the intrinsics (else they come from the index).
        fwd_pose: the forward-motion constraint (see ``train.objective.compute_loss``).
        pose_scale: multiplies the pose outputs so the initial motion is small.
        head: ``conv`` (the authors' decoders: 2 x 3x3 conv 256 + ReLU, 1x1 conv, then pooling) or ``linear``
            (pool first, then one linear layer per output: what ``tiny`` uses, see ``train.models.PoseNet``).
    """

    encoder: str
    pretrained: bool | str = False
    learn_K: bool = True
    fwd_pose: bool = False
    pose_scale: float = 0.01
    head: Literal["conv", "linear"] = "conv"


class ModelConfig(Section):
    """``model``: the depth and pose nets.

    Attributes:
        depth: the depth net.
        pose: the pose net.
    """

    depth: DepthConfig
    pose: PoseConfig


class LossConfig(Section):
    """``loss``: the self-supervised objective's switches and weights.

    Attributes:
        ssim_alpha: SSIM weight of the photometric error.
        smooth_weight: smoothness weight at full resolution (halved per scale).
        automask: Monodepth2's static-pixel automask.
        min_reproj: per-pixel minimum over supports (else their mean).
    """

    ssim_alpha: Prob = 0.85
    smooth_weight: Annotated[float, Field(ge=0)] = 1e-3
    automask: bool = True
    min_reproj: bool = True


class OptimConfig(Section):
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

    lr: Annotated[float, Field(gt=0)]
    weight_decay: Annotated[float, Field(ge=0)]
    epochs: PosInt
    encoder_lr_mult: Annotated[float, Field(ge=0)] = 1.0
    warmup_steps: NonNegInt = 0
    drop_epoch: Annotated[float, Field(ge=0)] | None = None
    drop_gamma: Annotated[float, Field(ge=0)] = 0.1
    grad_clip: Annotated[float, Field(ge=0)] | None = None
    total_steps: PosInt | None = None
    warmup_epochs: Annotated[float, Field(ge=0)] = 0.0
    warmup_start: Annotated[float, Field(ge=0)] = 0.0
    no_decay_norm_bias: bool = False
    accumulate: PosInt = 1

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


class DataConfig(Section):
    """``data``: image sizes, batching and sampling.

    Attributes:
        size: base (h, w) of every dataset.
        batch_size: samples per process and step.
        sizes: per dataset (h, w) overriding ``size``.
        workers: loader worker processes.
        n_per_epoch: samples an epoch draws per dataset; needs a ``default`` entry.
        k_max: largest support gap by category or dataset prefix; needs a ``default`` entry.

    The three per-dataset tables are looked up by the dataset folder's name, then a prefix of it
    (``train.data.lookup_key``), and a config's table replaces its base's whole (``train.config.merge``).
        fixed_supp: always the +-1 supports.
        max_retries: redraws when a support frame is missing.
        val_batches: validation batches per val set (``val_batches * batch_size`` targets spread over its
            videos).
        jpeg_draft: decode JPEGs at a reduced DCT scale when the resize to the network input allows it.
        val_seed: seed of the validation sample (fixed across runs, so ``best.pt`` of two runs is picked on the
            same frames).
        test_supports: a ``test`` frame of an imported benchmark (KITTI, the Mannequin Challenge) may be a support,
            never a target, as in the authors' loaders, which read a target's neighbours from every frame of its
            drive (``src/datasets/kitti_raw_lmdb.py``); false: a test frame is neither (no test image reaches the
            loss, and train targets next to one are dropped).
        mix: how an epoch's batches (each of one dataset) follow each other. ``round_robin``, the authors'
            (``src/utils/loader.py`` ``ConcatDataLoader``, ``src/datasets/base.py`` ``randomize``): one batch of each
            dataset in turn, in ``order``, until the shorter ones run out, the longest alone at the end; each epoch's
            items are drawn with replacement. ``shuffle``: the batches of all datasets in one shuffled order, each
            epoch's items drawn without replacement (with it only when a dataset has fewer targets than it draws).
        order: the round-robin's order, by dataset name or prefix (``train.data.lookup_key``); datasets it does not
            name follow in ``--data`` order.
        video_K: which K each frame carries (the loss uses it when ``model.pose.learn_K`` is false): ``first``, its
            video's first frame's (the lowest frame number with K), as the authors keep one K per Mannequin clip
            (``api/data/lmdb/mannequin.py``); ``frame``, its own, and a target without one is refused.
    """

    size: HW
    batch_size: PosInt
    sizes: dict[str, HW] = Field(default_factory=dict)
    workers: NonNegInt = 4
    n_per_epoch: dict[str, PosInt] = Field(default_factory=lambda: {"default": 15000})
    k_max: dict[str, PosInt] = Field(default_factory=lambda: {"default": 5})
    fixed_supp: bool = False
    max_retries: NonNegInt = 10
    val_batches: PosInt = 50
    jpeg_draft: bool = True
    val_seed: NonNegInt = 0
    test_supports: bool = True
    mix: Literal["round_robin", "shuffle"] = "round_robin"
    order: tuple[str, ...] = ()
    video_K: Literal["first", "frame"] = "first"

    @field_validator("n_per_epoch", "k_max")
    @classmethod
    def _has_default(cls, table: dict) -> dict:
        if "default" not in table:
            raise ValueError("needs a 'default' entry (the value of every dataset the table does not name)")
        return table


class TrainConfig(Section):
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

    max_steps: PosInt | None = None
    amp: Literal["bf16", "fp16", "none"] = "bf16"
    log_every: PosInt = 20
    ckpt_every: PosInt = 1000
    tensorboard: bool = True
    tb_images_every: NonNegInt = 500
    matmul: Literal["highest", "high", "medium"] = "high"
    cudnn_benchmark: bool = True


class AugConfig(Section):
    """``aug``: probabilities and ranges of the augmentations (KBR defaults); a probability of 0 switches one off.

    The photometric ops are ``train.augment``, the aspect-ratio augmentation ``train.araug``.

    Attributes:
        flip: horizontal flip probability.
        jitter: colour-jitter probability; ``brightness``, ``contrast``, ``saturation`` and ``hue`` are its ranges
            (hue as a fraction of a turn).
        randaug: probability of RandAugment's photometric ops; ``randaug_ops`` of them per sample.
        randaug_policy: ``kbr``: a subset of ``train.augment.RANDAUG_OPS`` (each once), each at a magnitude drawn
            from U(-1, 1) (factor ``1 + 0.9 m``); ``authors``: the nearest code of the authors (monodepth_benchmark
            ``src/utils/autoaugment.py``): ``train.augment.AUTHORS_RANDAUG_OPS`` (9, Posterize and Solarize among
            them) drawn with replacement, at magnitude bin 9 of 31 (factor 1 +- 0.27).
        cutout: CutOut probability; ``cutout_frac``: the box side as a fraction of the image side.
        araug: AR-Aug probability; ``araug_scale``: crop_min, crop_max of the authors' ``aspect_ratio_aug``.
        araug_ref: reference shape of the resize (None: the dataset's network size).
        araug_eps: a crop is resized to at most this share of the reference's pixels.
        araug_skip: batches not cropped: ``ref`` (fit to the reference's pixels) or ``size`` (network size).
        photometric_on: where jitter/RandAugment/CutOut run: ``loader``, ``device``, ``auto`` (device on CUDA).
    """

    flip: Prob = 0.5
    jitter: Prob = 0.5
    brightness: tuple[float, float] = (0.8, 1.2)
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: tuple[float, float] = (-0.1, 0.1)
    randaug: Prob = 0.3
    randaug_ops: Annotated[int, Field(ge=0, le=7)] = 3  # of train.augment.RANDAUG_OPS' 7, each at most once
    randaug_policy: Literal["kbr", "authors"] = "kbr"
    cutout: Prob = 0.3
    cutout_frac: tuple[float, float] = (0.1, 0.5)
    araug: Prob = 0.7
    araug_scale: tuple[Share, Share] = (0.5, 1.0)
    araug_ref: tuple[Annotated[int, Field(ge=32)], Annotated[int, Field(ge=32)]] | None = None
    araug_eps: Share = 0.8
    araug_skip: Literal["ref", "size"] = "ref"
    photometric_on: Literal["auto", "loader", "device"] = "auto"

    @classmethod
    def off(cls) -> AugConfig:
        """Every augmentation switched off (validation)."""
        return cls(flip=0, jitter=0, randaug=0, cutout=0, araug=0, araug_skip="size")


class Config(Section):
    """A whole resolved config: what ``train.config.load_config`` returns and a run's ``config.yaml`` holds.

    Attributes:
        seed: the run's seed.
        model: the nets.
        loss: the objective.
        optim: the optimiser and schedule.
        data: sizes, batching, sampling.
        train: the loop.
        aug: the augmentations.
        resolved: what ``fit`` derived for a run (its data, schedule, world size), written to ``RUN/config.yaml``;
            never read back as a setting.
    """

    seed: NonNegInt = 0
    model: ModelConfig
    loss: LossConfig = LossConfig()
    optim: OptimConfig
    data: DataConfig
    train: TrainConfig = TrainConfig()
    aug: AugConfig = AugConfig()
    resolved: dict[str, Any] | None = None

    def to_dict(self) -> dict:
        """The config as plain YAML/JSON types (tuples as lists): what ``config.yaml`` and checkpoints hold."""
        return self.model_dump(mode="json")

    def replace(self, section: str, **values: Any) -> Config:
        """A copy with ``values`` set in ``section`` (``"train"``, ``"model.depth"``, ...), checked again."""
        data = self.to_dict()
        node = data
        for part in section.split("."):
            node = node[part]
        node.update(values)
        return Config.model_validate(as_tuples(data))


def as_tuples(value: Any) -> Any:
    """YAML's lists as tuples, recursively (every list-like field of a section is a fixed-length tuple)."""
    if isinstance(value, dict):
        return {k: as_tuples(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return tuple(as_tuples(v) for v in value)
    return value
