"""Configs as frozen dataclasses, with the named presets `paper`, `cpu`, `cpu-long`, `cpu-fast`,
`tables` and `tiny`.

`paper` is the paper's exact sizes and schedule (section III-A, IV-A2); `cpu` is sized for a
2-core machine; `cpu-long` is `cpu` trained much longer from the `cpu` weights; `cpu-fast`
goes on from `cpu-long` with a cheaper step (the shipped default); `tables` trains the
tables' models from scratch on `cpu-fast`'s recipe; `tiny` is for tests. Every job reads one
of these and nothing else: the encoder-decoder (`EDConfig`), the GAN (`GANConfig`) and the
classifier (`ClassifierConfig`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

DECODERS = ("ndpc", "pcn", "folding", "fc", "topnet")
FEATURE_LOSSES = ("l1", "l2", "none")
LR_KINDS = ("staircase", "cosine")
MATMUL_DTYPES = ("float32", "bfloat16")
TRAIN_EMDS = ("entropic", "debiased")  # readouts of the training EMD (`EMDOptions.readout`)

# What `load()`, `dpcgjax complete` and `dpcgjax demo` use: the best-scoring shipped pair.
DEFAULT_WEIGHTS = "cpu-fast"


@dataclass(frozen=True)
class ModelConfig:
    """Encoder-decoder sizes (paper section III-A). `decoder` picks N-DPC or a baseline."""

    decoder: str = "ndpc"
    enc_mlp1: tuple[int, ...] = (128, 256)  # shared MLP before the first max-pool
    enc_mlp2: tuple[int, ...] = (512, 1024)  # shared MLP after attention; last = GFV size
    attention: bool = True
    coarse_mlp: tuple[int, ...] = (1024, 1024)  # FC layers before the M x 3 output
    n_coarse: int = 1024  # M
    grid_size: int = 4  # a grid_size x grid_size folding grid per coarse point
    grid_scale: float = 0.05  # grid spans [-grid_scale, grid_scale]^2
    local_mlp: tuple[int, ...] = (64, 128, 256)  # PointNet++ local features
    local_k: int = 16  # neighbours per coarse point for local grouping
    fold_mlp: tuple[int, ...] = (512, 512)  # dense MLP hidden sizes; output 3
    # "bfloat16": matmul inputs rounded to bfloat16, accumulated and returned in float32
    # (parameters, activations and losses stay float32). A compute setting, not a size: the
    # same weights run either way.
    matmul_dtype: str = "float32"

    def __post_init__(self):
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(
                f"matmul_dtype must be one of {MATMUL_DTYPES}, got {self.matmul_dtype!r}"
            )

    @property
    def gfv_dim(self) -> int:
        return self.enc_mlp2[-1]

    @property
    def n_dense(self) -> int:
        return self.n_coarse * self.grid_size**2


@dataclass(frozen=True)
class DataConfig:
    """Where training data comes from. `root=None` means the embedded synthetic benchmark."""

    root: str | None = None
    n_input: int = 2048  # partials are resampled to this many points (PCN's resample_pcd)
    per_category: int = 200  # synthetic models per category (10 % val, 10 % test, the rest train)
    seed: int = 0


# The range of the fraction a masked training input loses (the masking test uses 0.3-0.8).
MASK_RATIO = (0.3, 0.85)


def check_masking(name: str, share: float, ratio: tuple[float, float]) -> None:
    """Refuses a share of masked inputs outside [0, 1] or a ratio range outside [0, 1)."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {share}")
    lo, hi = ratio
    if not 0.0 <= lo <= hi < 1.0:
        raise ValueError(f"mask_ratio must satisfy 0 <= lo <= hi < 1, got {ratio}")


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation, applied alike to a view's partial and complete cloud (seeded).

    Off by default, so presets without it train exactly as before.
    """

    enabled: bool = False
    scale: tuple[float, float] = (0.85, 1.15)  # per-axis scale range
    rotate_deg: float = 15.0  # rotation about the up (+y) axis, uniform in [-r, r]
    mirror: bool = True  # reflect x -> -x with probability 1/2 (every category allows it)
    keep: tuple[float, float] = (0.3, 1.0)  # fraction of the partial kept (density, size)
    jitter: float = 0.002  # Gaussian noise on the partial only (std, in the unit box)
    # With probability mask_prob, the partial is instead the complete cloud without the
    # fraction mask_ratio (uniform in the range) nearest a random point of it: the masking
    # test's kind of input, which depth views never show the encoder.
    mask_prob: float = 0.0
    mask_ratio: tuple[float, float] = MASK_RATIO

    def __post_init__(self):
        check_masking("mask_prob", self.mask_prob, self.mask_ratio)


@dataclass(frozen=True)
class EDConfig:
    """Encoder-decoder training (eq. 1): EMD(coarse) + alpha(step) * CD(dense)."""

    name: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    batch_size: int = 24
    num_steps: int = 60_000  # ~50 epochs of PCN's 28974 x 8 views at batch 24 is far more;
    # the paper's alpha schedule ends at 50k steps, so training must pass it.
    lr: float = 1e-4
    lr_decay_steps: int = 50_000
    lr_decay_rate: float = 0.7
    lr_kind: str = "staircase"  # "staircase" (PCN's) | "cosine" (warm-up, then cosine to lr_min)
    warmup_steps: int = 0
    lr_min: float = 1e-5
    alpha_boundaries: tuple[int, ...] = (10_000, 20_000, 50_000)
    alpha_values: tuple[float, ...] = (0.01, 0.1, 0.5, 1.0)
    eval_every: int = 2_000
    ckpt_every: int = 2_000
    keep: int = 3
    n_val: int | None = None  # None: the whole validation split
    n_gt: int | None = None  # GT points per sample for the dense CD (None: all 16384)
    # Training only: fold a fresh random train_grid of the g^2 grid offsets each step (None:
    # all); validation and the shipped model always fold all g^2.
    train_grid: int | None = None
    # The coarse EMD's training readout: "entropic" (OT_eps) or "debiased" (the Sinkhorn
    # divergence, 0 at coarse = truth, three solves a step).
    train_emd: str = "entropic"
    eval_points: int | None = 2048  # validation EMD on subsets of this size (None: full)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    init_from: str | None = None  # start a new run from these weights (a name or a path)
    # A new run from `init_from` that continues a planned run: its step (so the schedules,
    # alpha and the batch order) starts here instead of at 0; the optimiser starts fresh.
    start_step: int = 0
    # An exponential moving average of the parameters, updated every step (None: off). Both
    # the raw and the averaged parameters are validated; a finished run serves the better.
    ema_decay: float | None = None
    seed: int = 0

    def __post_init__(self):
        if self.lr_kind not in LR_KINDS:
            raise ValueError(f"lr_kind must be one of {LR_KINDS}, got {self.lr_kind!r}")
        if self.train_emd not in TRAIN_EMDS:
            raise ValueError(f"train_emd must be one of {TRAIN_EMDS}, got {self.train_emd!r}")
        if len(self.alpha_values) != len(self.alpha_boundaries) + 1:
            raise ValueError(
                f"alpha_values needs one value more than alpha_boundaries, got "
                f"{len(self.alpha_values)} values for {len(self.alpha_boundaries)} boundaries"
            )
        if self.start_step < 0 or 0 < self.num_steps <= self.start_step:
            raise ValueError(
                f"start_step must be in [0, num_steps={self.num_steps}), got {self.start_step}"
            )
        if self.start_step and not self.init_from:
            raise ValueError("start_step continues a run from weights: it needs init_from")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1) or None, got {self.ema_decay}")
        if self.train_grid is not None:
            gg = self.model.grid_size**2
            if not 1 <= self.train_grid <= gg:
                raise ValueError(f"train_grid must be in [1, {gg}], got {self.train_grid}")
            if self.model.decoder not in ("ndpc", "pcn"):
                raise ValueError(
                    "train_grid needs a folding-grid decoder (ndpc, pcn), "
                    f"not {self.model.decoder!r}"
                )


@dataclass(frozen=True)
class GANConfig:
    """GAN in GFV space (section III-B/C): G maps x to G(x); D judges d-sized chunks."""

    name: str = "paper"
    gen_dims: tuple[int, ...] = (512, 256, 256, 512)  # V1, V2, V3, V4; output = GFV size
    chunk: int = 128  # d
    disc_mlp: tuple[int, ...] = (128, 64)  # then 1 logit per chunk
    feature_loss: str = "l1"  # "l1" | "l2" | "none" (Table V ablation)
    adv_weight: float = 0.1  # alpha in eq. 6
    feat_weight: float = 20.0  # beta in eq. 6
    lr: float = 1e-4
    b1: float = 0.5
    b2: float = 0.999
    d_steps: int = 5  # D updates per G update
    batch_size: int = 32
    epochs: int = 120
    max_pairs: int | None = None  # train on a seeded subset of the partial views (None: all)
    # A seeded mask_frac of the training pairs take, instead of their depth view, the truth
    # without a fraction mask_ratio (uniform in the range) nearest a random point: so that G
    # also learns to complete the masking test's kind of input.
    mask_frac: float = 0.0
    mask_ratio: tuple[float, float] = MASK_RATIO
    # Beyond eq. 6 (both off in the paper's presets). residual: G(x) = x + F(x) with F's last
    # layer zero at the start, so that G begins as the identity, i.e. as N-DPC. coarse_weight:
    # gamma of a term gamma * CD-L1(coarse(G(x)), truth) through the frozen decoder's coarse
    # head, since a G(x) nearer y in L1 can still decode worse (the L1 weighs every feature
    # alike, the decoder does not); truth_points: the truth subset that term compares with.
    residual: bool = False
    coarse_weight: float = 0.0
    truth_points: int = 2048
    eval_every: int = 500
    ckpt_every: int = 500
    keep: int = 3
    n_val: int | None = None
    seed: int = 0

    def __post_init__(self):
        if self.feature_loss not in FEATURE_LOSSES:
            raise ValueError(
                f"feature_loss must be one of {FEATURE_LOSSES}, got {self.feature_loss!r}"
            )
        check_masking("mask_frac", self.mask_frac, self.mask_ratio)
        if not self.coarse_weight >= 0:
            raise ValueError(f"coarse_weight must be >= 0, got {self.coarse_weight}")
        if self.truth_points < 1:
            raise ValueError(f"truth_points must be >= 1, got {self.truth_points}")


def _paper() -> tuple[EDConfig, GANConfig]:
    return EDConfig(), GANConfig()


def _cpu() -> tuple[EDConfig, GANConfig]:
    # The paper's topology and 16384 output points, narrower where a 2-core CPU pays most (the
    # local features above all): 1024 inputs, local features k=8 with [32, 64, 128], dense MLP
    # [256, 256].
    model = ModelConfig(local_k=8, local_mlp=(32, 64, 128), fold_mlp=(256, 256))
    ed = EDConfig(
        name="cpu",
        model=model,
        data=DataConfig(n_input=1024),
        batch_size=8,
        num_steps=500,  # 4000 samples: under one epoch
        lr=3e-4,
        lr_decay_steps=450,
        alpha_boundaries=(150, 300, 450),
        eval_every=200,
        ckpt_every=50,
        n_val=64,
    )
    # Encoding the frozen features dominates the GAN's cost (its G and D steps are cheap), so the
    # cpu preset trains on 4096 of the 10240 training views.
    gan = GANConfig(
        name="cpu", epochs=120, max_pairs=4096, eval_every=1_000, ckpt_every=500, n_val=64
    )
    return ed, gan


def _tiny() -> tuple[EDConfig, GANConfig]:
    model = ModelConfig(
        enc_mlp1=(16, 32),
        enc_mlp2=(64, 128),
        coarse_mlp=(64, 64),
        n_coarse=32,
        grid_size=2,
        local_mlp=(8, 16, 32),
        local_k=4,
        fold_mlp=(32, 32),
    )
    ed = EDConfig(
        name="tiny",
        model=model,
        data=DataConfig(n_input=128, per_category=4),
        batch_size=4,
        num_steps=30,
        lr=1e-3,
        lr_decay_steps=1_000,
        alpha_boundaries=(10, 20, 25),
        eval_every=15,
        ckpt_every=10,
        n_val=8,
        n_gt=512,
        eval_points=128,
    )
    gan = GANConfig(
        name="tiny",
        gen_dims=(64, 32, 32, 64),
        chunk=32,
        disc_mlp=(16, 8),
        batch_size=8,
        epochs=4,
        lr=1e-3,
        eval_every=10,
        ckpt_every=10,
        n_val=8,
    )
    return ed, gan


def _cpu_long() -> tuple[EDConfig, GANConfig]:
    # The cpu model trained much longer, continued from the shipped cpu weights: batch 16,
    # warm-up then cosine decay, eq. 1's alpha at its final value (the shipped run already
    # passed the schedule), augmentation on, cheaper validation so it does not eat the budget.
    ed, gan = _cpu()
    ed = dataclasses.replace(
        ed,
        name="cpu-long",
        batch_size=16,
        num_steps=4_000,
        lr=1.5e-4,
        lr_kind="cosine",
        warmup_steps=100,
        lr_decay_steps=4_000,
        alpha_boundaries=(1,),
        alpha_values=(1.0, 1.0),
        eval_every=250,
        ckpt_every=25,
        n_val=32,
        eval_points=1024,
        augment=AugmentConfig(enabled=True),
        init_from="cpu",
    )
    return ed, dataclasses.replace(gan, name="cpu-long")


def _cpu_fast() -> tuple[EDConfig, GANConfig]:
    # The cpu widths with every cheaper-sample change that held up: bfloat16 matmul inputs
    # (float32 accumulation, parameters and losses) and a random 4 of the 16 folding offsets
    # per training step. Continued from the shipped cpu-long weights on one long cosine plan
    # (resume it, or continue it elsewhere with --init-from and --start-step), with a
    # parameter EMA validated beside the raw parameters.
    ed, gan = _cpu_long()
    ed = dataclasses.replace(
        ed,
        name="cpu-fast",
        model=dataclasses.replace(ed.model, matmul_dtype="bfloat16"),
        train_grid=4,
        num_steps=6_000,
        lr=5e-5,
        warmup_steps=50,
        lr_decay_steps=6_000,
        lr_min=5e-6,
        eval_every=200,
        ckpt_every=25,
        init_from="cpu-long",
        ema_decay=0.998,
    )
    # G also trains on masked truths (a quarter of its pairs): at 80 % missing it completes
    # far better, for a little on depth views. G is residual, starting as the identity
    # (N-DPC): on depth views it then costs half as much (docs/training.md).
    return ed, dataclasses.replace(gan, name="cpu-fast", mask_frac=0.25, residual=True)


def _tables() -> tuple[EDConfig, GANConfig]:
    # The tables' models (N-DPC and every baseline) trained from scratch on cpu-fast's recipe:
    # the cpu widths, bfloat16 matmuls, 4 folding offsets a step (ndpc, pcn), EMA, batch 16,
    # augmentation, warm-up then cosine; 1250 steps (20,000 samples), the paper's alpha ramp
    # at the paper's fractions of its plan (10k / 20k / 50k of 60k steps).
    ed, gan = _cpu_fast()
    n = 1_250
    ed = dataclasses.replace(
        ed, name="tables", num_steps=n, lr=3e-4, warmup_steps=50, lr_decay_steps=n, lr_min=1e-5,
        alpha_boundaries=(n // 6, n // 3, 5 * n // 6), alpha_values=(0.01, 0.1, 0.5, 1.0),
        eval_every=125, n_val=64, init_from=None,
    )  # fmt: skip
    # The paper's GAN (eq. 6 on depth views, a plain G), so that Tables II and III test its
    # method.
    gan = dataclasses.replace(gan, name="tables", mask_frac=0.0, residual=False, coarse_weight=0.0)
    return ed, gan


PRESETS = {
    "paper": _paper,
    "cpu": _cpu,
    "cpu-long": _cpu_long,
    "cpu-fast": _cpu_fast,
    "tables": _tables,
    "tiny": _tiny,
}


def with_matmul_dtype(cfg: EDConfig, dtype: str | None) -> EDConfig:
    """`cfg` with its model's matmul precision set to `dtype` (None: unchanged)."""
    if dtype is None:
        return cfg
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, matmul_dtype=dtype))


def preset(name: str) -> tuple[EDConfig, GANConfig]:
    """The (encoder-decoder, GAN) configs of a named preset."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()


# ---------------------------------------------------------------------------------------------
# The classifier of the classification test (paper IV-E, Table VII).


@dataclass(frozen=True)
class ClassifierConfig:
    """The classifier's training run. The paper gives the network, not the schedule: the
    defaults follow PointNet's recipe (batch 32, Adam 1e-3, x0.7 every 200k samples)."""

    n_points: int = 2048  # points per training cloud (a fresh random subset each step)
    batch_size: int = 32
    steps: int = 50_000
    lr: float = 1e-3
    seed: int = 0
    lr_decay_steps: int = 6_250  # 200k samples at batch 32
    lr_decay_rate: float = 0.7
    point_mlp: tuple[int, ...] = (64, 128, 256, 1024)  # paper IV-E
    head_mlp: tuple[int, ...] = (512, 256)  # then n_classes
    dropout_rate: float = 0.3
    n_classes: int = 8  # PCN's 8 categories: labels index dpcgjax.data.pcn.CATEGORIES
    scale_range: tuple[float, float] = (0.9, 1.1)  # isotropic scale, uniform
    jitter: float = 0.01  # Gaussian sigma per coordinate (PCN units: the unit-length box)
    jitter_clip: float = 0.03
    eval_split: str = "val"
    n_eval: int | None = None  # evaluate on the first n_eval models of eval_split (None: all)
    eval_every: int = 2_000
    ckpt_every: int = 2_000
    keep: int = 2
    name: str = "paper"

    def __post_init__(self):
        names = (
            "n_points",
            "batch_size",
            "steps",
            "lr_decay_steps",
            "n_classes",
            "eval_every",
            "ckpt_every",
            "keep",
        )
        positive = {k: getattr(self, k) for k in names}
        bad = [k for k, v in positive.items() if int(v) != v or v < 1]
        if bad:
            got = [positive[k] for k in bad]
            raise ValueError(f"ClassifierConfig: {bad} must be positive integers, got {got}")
        lo, hi = self.scale_range
        if not (
            self.lr > 0
            and 0 < lo <= hi
            and self.jitter >= 0
            and self.jitter_clip >= 0
            and 0 <= self.dropout_rate < 1
        ):
            raise ValueError(
                "ClassifierConfig needs lr > 0, 0 < scale_range[0] <= scale_range[1], "
                "jitter >= 0, jitter_clip >= 0 and dropout_rate in [0, 1)"
            )


def _classifier_cpu() -> ClassifierConfig:
    return ClassifierConfig(
        name="cpu",
        n_points=1024,
        batch_size=16,
        steps=600,
        lr_decay_steps=300,
        eval_every=200,
        ckpt_every=200,
        n_eval=160,
    )


def _classifier_tiny() -> ClassifierConfig:
    return ClassifierConfig(
        name="tiny",
        n_points=256,
        batch_size=8,
        steps=40,
        lr=2e-3,
        lr_decay_steps=1_000,
        point_mlp=(32, 64, 128),
        head_mlp=(64, 32),
        dropout_rate=0.0,
        eval_every=40,
        ckpt_every=20,
    )


CLASSIFIER_PRESETS = {
    "paper": ClassifierConfig,
    "cpu": _classifier_cpu,
    "tables": lambda: dataclasses.replace(_classifier_cpu(), name="tables"),  # the cpu recipe
    "tiny": _classifier_tiny,
}


def classifier_preset(name: str) -> ClassifierConfig:
    """The classifier config of a named preset: ``paper``, ``cpu`` (2 cores), ``tables`` (the
    ``cpu`` recipe, for the tables' runs) or ``tiny`` (tests)."""
    if name not in CLASSIFIER_PRESETS:
        choices = sorted(CLASSIFIER_PRESETS)
        raise ValueError(f"unknown classifier preset {name!r}; choose one of {choices}")
    return CLASSIFIER_PRESETS[name]()


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def _tuples(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def from_dict(cls: type, d: dict) -> Any:
    """Inverse of `to_dict` for the config classes here (lists come back as tuples)."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        value = d[f.name]
        sub = {"model": ModelConfig, "data": DataConfig, "augment": AugmentConfig}.get(f.name)
        kwargs[f.name] = (
            from_dict(sub, value) if sub and isinstance(value, dict) else _tuples(value)
        )
    return cls(**kwargs)


def dumps(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)
