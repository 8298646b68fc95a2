"""Completing a user's own scans: `Completer`, `load`, and the shipped-weights format.

The models are trained on PCN-normalised clouds (centred, inside [-0.5, 0.5]^3, +y up). A scan
already in that frame is completed as it is; any other scan is centred at its bounding-box
centre and scaled so its longest side is `partial_extent` (the typical extent of a partial
view of a unit-sized object), and the completion is mapped back into the scan's frame.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass

import jax
import numpy as np
from flax import traverse_util

from dpcgjax import config as C
from dpcgjax.completion import complete_batch, keep_observed, map_batches
from dpcgjax.data.pipeline import resample

MIN_POINTS = 32
MIN_EXTENT = 0.05  # a cloud inside the training box but smaller than this is rescaled (`auto`)
WEIGHTS_DIR = pathlib.Path(__file__).parent / "weights"
# What `load()`, `dpcgjax complete` and `dpcgjax demo` use: the longest-trained shipped pair.
DEFAULT_WEIGHTS = "cpu-long"


@dataclass(frozen=True)
class Frame:
    """x_model = (x_input - center) / scale; `mode` says which normalisation was applied."""

    center: np.ndarray
    scale: float
    mode: str


def check_cloud(points, name: str = "input") -> np.ndarray:
    """A user's cloud as float32 [N, 3], or a one-line ValueError saying what is wrong."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[-1] != 3:
        raise ValueError(f"{name}: expected points of shape [N, 3], got {pts.shape}")
    if len(pts) < MIN_POINTS:
        raise ValueError(f"{name}: {len(pts)} points; completion needs at least {MIN_POINTS}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{name}: contains NaN or inf coordinates")
    extent = float((pts.max(0) - pts.min(0)).max())
    if extent <= 1e-6:
        raise ValueError(f"{name}: all points coincide (extent {extent:.2e}); nothing to complete")
    if extent > 1e4 or np.abs(pts).max() > 1e6:
        raise ValueError(
            f"{name}: extent {extent:.3g} (max |coord| {np.abs(pts).max():.3g}) is far outside "
            "any plausible object "
            "scale; inputs are centred and scaled to a unit-sized object, so pass metres or "
            "similar units"
        )
    return pts.astype(np.float32)


def normalize(
    points: np.ndarray, normalization: str = "auto", partial_extent: float = 0.8
) -> tuple[np.ndarray, Frame]:
    """Puts a scan into the training frame.

    `auto` keeps a scan that already lies in [-0.55, 0.55]^3 with an extent of at least
    `MIN_EXTENT` (PCN data does), and otherwise centres and scales it (`bbox`): a cloud far
    smaller than an object of the training frame would complete at that frame's scale. `none`
    never changes it.
    """
    if normalization not in ("auto", "bbox", "none"):
        raise ValueError(f"normalization must be 'auto', 'bbox' or 'none', got {normalization!r}")
    lo, hi = points.min(0), points.max(0)
    in_frame = np.abs(points).max() <= 0.55 and float((hi - lo).max()) >= MIN_EXTENT
    if normalization == "none" or (normalization == "auto" and in_frame):
        return points, Frame(np.zeros(3, np.float32), 1.0, "none")
    center = (lo + hi) / 2
    scale = float((hi - lo).max()) / partial_extent
    return (points - center) / scale, Frame(center.astype(np.float32), scale, "bbox")


def denormalize(points: np.ndarray, frame: Frame) -> np.ndarray:
    return points * frame.scale + frame.center


class Completer:
    """partial [N, 3] -> dense [n_dense, 3] (16384 for the shipped models), in the input's frame.

    `model="dpcg"` is DPCG-Net (encoder -> G -> decoder); `model="ned"` the encoder-decoder alone.
    """

    def __init__(
        self,
        ed_params,
        ed_cfg: C.EDConfig,
        g_params=None,
        gan_cfg: C.GANConfig | None = None,
        *,
        model: str = "dpcg",
        batch_size: int = 8,
    ):
        if model not in ("dpcg", "ned"):
            raise ValueError(f"model must be 'dpcg' (ED + G) or 'ned' (ED alone), got {model!r}")
        if model == "dpcg" and g_params is None:
            raise ValueError(
                "model='dpcg' needs generator weights; load a GAN run or use model='ned'"
            )
        self.ed_params, self.ed_cfg = ed_params, ed_cfg
        self.g_params = g_params if model == "dpcg" else None
        self.gan_cfg = gan_cfg
        self.model = model
        self.batch_size = batch_size
        self.n_input = ed_cfg.data.n_input

    @classmethod
    def from_checkpoint(
        cls, path: str | pathlib.Path = DEFAULT_WEIGHTS, *, model: str = "dpcg", batch_size: int = 8
    ) -> Completer:
        """Loads shipped weights by name (`"cpu"`), a weights `.npz`, a GAN run directory
        (its ED run is found through `ed.json`) or an ED run directory (`model="ned"`)."""
        path = resolve_checkpoint(path)
        if path.suffix == ".npz":
            ed_params, ed_cfg, g_params, gan_cfg = load_weights(path)
            return cls(ed_params, ed_cfg, g_params, gan_cfg, model=model, batch_size=batch_size)
        from dpcgjax.train.ed import load_ed

        if (path / "ed.json").exists():  # a GAN run
            from dpcgjax.train.gan import load_gan

            ed_params, ed_cfg = load_ed(json.loads((path / "ed.json").read_text())["ed_workdir"])
            g_params, gan_cfg = load_gan(path, ed_cfg.model.gfv_dim)
            return cls(ed_params, ed_cfg, g_params, gan_cfg, model=model, batch_size=batch_size)
        ed_params, ed_cfg = load_ed(path)
        if model == "dpcg":
            raise ValueError(
                f"{path} is an encoder-decoder run without a GAN; use model='ned' or a GAN run"
            )
        return cls(ed_params, ed_cfg, model=model, batch_size=batch_size)

    def _predict(self, batch: np.ndarray) -> np.ndarray:
        out = complete_batch(
            self.ed_params, self.g_params, batch, model_cfg=self.ed_cfg.model, gan_cfg=self.gan_cfg
        )
        return np.asarray(out["dense"])

    def complete(
        self, clouds, *, normalization: str = "auto", seed: int = 0, keep_input: bool = False
    ):
        """Completes one cloud [N, 3] or a list of clouds of different sizes.

        Accepts numpy or jax arrays (a [K, N, 3] array is K clouds). Returns [n_dense, 3]
        float32 for one cloud, a list of them for a list. `keep_input=True` puts the scan's own
        points into the output, each in place of its nearest completion point
        (`completion.keep_observed`; not the paper's network alone, so off by default).
        """
        single = getattr(clouds, "ndim", None) == 2
        if single or getattr(clouds, "ndim", None) == 3:
            clouds = np.asarray(clouds)
        result, _ = self.complete_with_frames(
            [clouds] if single else list(clouds),
            normalization=normalization,
            seed=seed,
            keep_input=keep_input,
        )
        return result[0] if single else result

    def complete_with_frames(
        self,
        items: Sequence,
        *,
        normalization: str = "auto",
        seed: int = 0,
        progress: bool = False,
        keep_input: bool = False,
    ) -> tuple[list[np.ndarray], list[Frame]]:
        """Like `complete` for a list, also returning the normalisation applied to each cloud."""
        inputs, frames, clouds = [], [], []
        for i, c in enumerate(items):
            clouds.append(check_cloud(c, name=f"cloud {i}"))
            pts, frame = normalize(clouds[-1], normalization)
            # A fresh rng per cloud: a cloud completes the same alone or inside a list.
            inputs.append(resample(pts, self.n_input, np.random.default_rng(seed)))
            frames.append(frame)
        outs = []
        if inputs:
            batch = np.stack(inputs).astype(np.float32)
            outs = map_batches(
                self._predict, batch, self.batch_size, progress=progress, desc="complete"
            )
        results = [denormalize(o, f).astype(np.float32) for o, f in zip(outs, frames)]
        if keep_input:
            results = [
                keep_observed(r, c, np.random.default_rng(seed)) for r, c in zip(results, clouds)
            ]
        return results, frames


def resolve_checkpoint(name_or_path: str | pathlib.Path) -> pathlib.Path:
    """A shipped weights name (`"cpu"`) -> its .npz; an existing path as it is; else
    FileNotFoundError."""
    path = pathlib.Path(name_or_path)
    if not path.exists() and (WEIGHTS_DIR / f"{path}.npz").exists():
        path = WEIGHTS_DIR / f"{path}.npz"
    if not path.exists():
        raise FileNotFoundError(
            f"no checkpoint at {path} (shipped weights: "
            f"{sorted(p.stem for p in WEIGHTS_DIR.glob('*.npz'))})"
        )
    return path


def weights_digest(name_or_path: str | pathlib.Path) -> str:
    """The first 12 hex digits of the checkpoint file's SHA-1: results keyed by a weights name
    (`"cpu-long"`) stay tied to the file that made them when the shipped file changes."""
    return hashlib.sha1(resolve_checkpoint(name_or_path).read_bytes()).hexdigest()[:12]


def load(name_or_path: str | pathlib.Path = DEFAULT_WEIGHTS, **kw) -> Completer:
    """`dpcgjax.load()`: the shipped DPCG-Net trained longest (`DEFAULT_WEIGHTS`); `"cpu"` is
    the pair that the experiments' tables compare at the baselines' budget."""
    return Completer.from_checkpoint(name_or_path, **kw)


# ---------------------------------------------------------------------------------------------
# Shipped weights: one .npz of float16 parameters plus the configs as JSON.


def save_weights(
    path: str | pathlib.Path,
    ed_params,
    ed_cfg: C.EDConfig,
    g_params=None,
    gan_cfg: C.GANConfig | None = None,
    dtype=np.float16,
) -> pathlib.Path:
    path = pathlib.Path(path)
    arrays = {}
    for prefix, params in (("ed", ed_params), ("g", g_params)):
        if params is None:
            continue
        for k, v in traverse_util.flatten_dict(jax.device_get(params), sep="/").items():
            arrays[f"{prefix}/{k}"] = np.asarray(v).astype(dtype)
    meta = {"ed": C.to_dict(ed_cfg), "gan": C.to_dict(gan_cfg) if gan_cfg else None}
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def load_weights(path: str | pathlib.Path):
    """(ed_params, ed_cfg, g_params or None, gan_cfg or None) from `save_weights`' file, in float32.

    Raises:
      ValueError: (one line) the file is not a readable weights file: not an .npz, truncated,
        or an .npz without the configs and parameters `save_weights` writes.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["__meta__"]).decode())
            groups: dict[str, dict] = {"ed": {}, "g": {}}
            for k in z.files:
                if k == "__meta__":
                    continue
                prefix, rest = k.split("/", 1)
                groups[prefix][rest] = np.asarray(z[k], dtype=np.float32)
        ed_cfg = C.from_dict(C.EDConfig, meta["ed"])
        gan_cfg = C.from_dict(C.GANConfig, meta["gan"]) if meta["gan"] else None
    except FileNotFoundError:
        raise
    except Exception as e:  # np.load and the zip reader raise many types for a bad file
        raise ValueError(
            f"{path}: not a readable weights file ({type(e).__name__}: {e}); "
            "expected an .npz written by `dpcgjax export-weights` (save_weights)"
        ) from None
    if not groups["ed"]:
        raise ValueError(
            f"{path}: holds no encoder-decoder parameters; "
            "expected a file of `dpcgjax export-weights`"
        )
    ed_params = traverse_util.unflatten_dict(groups["ed"], sep="/")
    g_params = traverse_util.unflatten_dict(groups["g"], sep="/") if groups["g"] else None
    return ed_params, ed_cfg, g_params, gan_cfg


def weights_to_runs(
    path: str | pathlib.Path, ed_dir: str | pathlib.Path, gan_dir: str | pathlib.Path | None = None
) -> dict:
    """Writes a weights file back as finished training runs (the inverse of `save_weights`), so
    that what reads runs (the experiments, a GAN on this encoder) can use the shipped models.

    The runs hold the (float16-rounded) parameters with fresh optimiser moments, at the step
    where the preset's training ends; `summary.json` says they were imported, not trained here.
    """
    from dpcgjax.train import loop
    from dpcgjax.train.ed import create_train_state
    from dpcgjax.train.gan import create_gan_state, pairs_per_step

    path = resolve_checkpoint(path)
    ed_params, ed_cfg, g_params, gan_cfg = load_weights(path)
    note = {
        "imported_from": str(path.absolute()),
        "note": "parameters from a weights file (float16); not trained in this workdir",
    }
    written = {}

    def write(workdir, state, cfg, meta):
        workdir = pathlib.Path(workdir)
        if loop.has_checkpoint(workdir):
            raise FileExistsError(
                f"{workdir} already holds a run; pick another folder or delete it"
            )
        ckpts = loop.Checkpoints(workdir, keep=cfg.keep)
        ckpts.save(int(state.step), state, meta, force=True)
        ckpts.close()
        (workdir / "config.json").write_text(C.dumps(cfg))
        (workdir / "summary.json").write_text(
            json.dumps({"step": int(state.step), **note}, indent=2)
        )
        written[meta["kind"]] = workdir

    state = create_train_state(ed_cfg, jax.random.key(0))
    state = state.replace(params=ed_params, step=ed_cfg.num_steps)  # load_weights gives float32
    write(ed_dir, state, ed_cfg, {"kind": "ed", "config": C.to_dict(ed_cfg), **note})
    if gan_dir is not None:
        if g_params is None:
            raise ValueError(f"{path} holds no generator; import it without a GAN folder")
        gstate = create_gan_state(gan_cfg, ed_cfg.model.gfv_dim, jax.random.key(gan_cfg.seed))
        # The step where the preset ends: known when the pairs are capped (max_pairs), else 0.
        steps = 0
        if gan_cfg.max_pairs:
            per_epoch = loop.steps_per_epoch(gan_cfg.max_pairs, pairs_per_step(gan_cfg))
            steps = gan_cfg.epochs * per_epoch
        gstate = gstate.replace(
            g=gstate.g.replace(params=g_params, step=steps),
            step=jax.numpy.asarray(steps, jax.numpy.int32),
        )
        write(gan_dir, gstate, gan_cfg, {"kind": "gan", "config": C.to_dict(gan_cfg), **note})
        (pathlib.Path(gan_dir) / "ed.json").write_text(
            json.dumps(
                {
                    "ed_workdir": str(pathlib.Path(ed_dir).absolute()),
                    "data_root": ed_cfg.data.root or "embedded synthetic set",
                }
            )
        )
    return written
