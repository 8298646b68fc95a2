"""The shipped-weights format: one .npz of float16 parameters plus the configs as JSON.

`resolve_checkpoint` finds a file by shipped name (`"cpu-long"`) or path, `weights_digest`
names its bytes, `save_weights` / `load_weights` write and read it. Below both the API and the
trainers: a run starts from a weights file (`--init-from`) and the API completes with one.
"""

from __future__ import annotations

import hashlib
import json
import pathlib

import jax
import numpy as np
from flax import traverse_util

from dpcgjax import config as C

WEIGHTS_DIR = pathlib.Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = C.DEFAULT_WEIGHTS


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


def save_weights(
    path: str | pathlib.Path,
    ed_params,
    ed_cfg: C.EDConfig,
    g_params=None,
    gan_cfg: C.GANConfig | None = None,
    dtype=np.float16,
) -> pathlib.Path:
    """Writes the parameters (as `dtype`) and the configs to `path` (an .npz)."""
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
