"""Completing a user's own scans: `Completer` and `load` (the shipped-weights format is
`dpcgjax.weights_format`, whose names import from here too; finished runs are `dpcgjax.runs`).

The models are trained on PCN-normalised clouds (centred, inside [-0.5, 0.5]^3, +y up). A scan
already in that frame is completed as it is; any other scan is centred at its bounding-box
centre and scaled so its longest side is `partial_extent` (the typical extent of a partial
view of a unit-sized object), and the completion is mapped back into the scan's frame.
"""

from __future__ import annotations

import functools
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dpcgjax import config as C
from dpcgjax.completion import FIT_STEPS, complete_batch, keep_observed, map_batches
from dpcgjax.data.pipeline import resample
from dpcgjax.weights_format import DEFAULT_WEIGHTS, resolve_checkpoint
from dpcgjax.weights_format import WEIGHTS_DIR as WEIGHTS_DIR
from dpcgjax.weights_format import load_weights as load_weights
from dpcgjax.weights_format import save_weights as save_weights
from dpcgjax.weights_format import weights_digest as weights_digest

MIN_POINTS = 32
MIN_EXTENT = 0.05  # a cloud inside the training box but smaller than this is rescaled (`auto`)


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
        from dpcgjax.runs import load_models  # here: `import dpcgjax` need not import orbax

        path = resolve_checkpoint(path)
        ed_params, ed_cfg, g_params, gan_cfg = load_models(path)
        if model == "dpcg" and g_params is None and path.suffix != ".npz":
            raise ValueError(
                f"{path} is an encoder-decoder run without a GAN; use model='ned' or a GAN run"
            )
        return cls(ed_params, ed_cfg, g_params, gan_cfg, model=model, batch_size=batch_size)

    def _predict(self, batch: np.ndarray, fit_scan: bool = False) -> np.ndarray:
        out = complete_batch(
            self.ed_params,
            self.g_params,
            batch,
            model_cfg=self.ed_cfg.model,
            gan_cfg=self.gan_cfg,
            fit_steps=FIT_STEPS if fit_scan else None,
        )
        return np.asarray(out["dense"])

    def complete(
        self,
        clouds,
        *,
        normalization: str = "auto",
        seed: int = 0,
        keep_input: bool = False,
        fit_scan: bool = False,
    ):
        """Completes one cloud [N, 3] or a list of clouds of different sizes.

        Accepts numpy or jax arrays (a [K, N, 3] array is K clouds). Returns [n_dense, 3]
        float32 for one cloud, a list of them for a list. `keep_input=True` puts the scan's own
        points into the output, each in place of its nearest completion point
        (`completion.keep_observed`; not the paper's network alone, so off by default).
        `fit_scan=True` (DPCG-Net only) decodes a part and a full step of G for each cloud and
        keeps the completion nearest its scan (`complete_batch`'s `fit_steps`): still the
        network's output alone, at three decodes per cloud.
        """
        single = getattr(clouds, "ndim", None) == 2
        if single or getattr(clouds, "ndim", None) == 3:
            clouds = np.asarray(clouds)
        result, _ = self.complete_with_frames(
            [clouds] if single else list(clouds),
            normalization=normalization,
            seed=seed,
            keep_input=keep_input,
            fit_scan=fit_scan,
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
        fit_scan: bool = False,
    ) -> tuple[list[np.ndarray], list[Frame]]:
        """Like `complete` for a list, also returning the normalisation applied to each cloud."""
        if fit_scan and self.g_params is None:
            raise ValueError("fit_scan picks a step of G, and model='ned' has no G; use 'dpcg'")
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
                functools.partial(self._predict, fit_scan=fit_scan),
                batch,
                self.batch_size,
                progress=progress,
                desc="complete",
            )
        results = [denormalize(o, f).astype(np.float32) for o, f in zip(outs, frames)]
        if keep_input:
            results = [
                keep_observed(r, c, np.random.default_rng(seed)) for r, c in zip(results, clouds)
            ]
        return results, frames


def load(name_or_path: str | pathlib.Path = DEFAULT_WEIGHTS, **kw) -> Completer:
    """`dpcgjax.load()`: the best-scoring shipped DPCG-Net (`DEFAULT_WEIGHTS`); `"cpu"` is
    the pair that the experiments' tables compare at the baselines' budget."""
    return Completer.from_checkpoint(name_or_path, **kw)
