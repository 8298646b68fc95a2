"""The encoder-decoder's objective (paper eq. 1): EMD on the coarse cloud + alpha CD on the
dense."""

from __future__ import annotations

import jax

from dpcgjax.losses.chamfer import chamfer
from dpcgjax.losses.emd import emd


def ed_loss(
    params,
    apply_fn,
    batch: dict,
    alpha,
    key: jax.Array,
    n_coarse: int,
    knn_backend: str = "auto",
    grid_idx: jax.Array | None = None,
    emd_readout: str = "entropic",
):
    """Eq. (1): L = EMD(P_coarse, P'_gt) + alpha CD(P_dense, P_gt), averaged over the batch.

    Args:
      params: the encoder-decoder's parameters.
      apply_fn: its `apply`, giving dict(coarse [B, M, 3], dense [B, M g^2, 3]).
      batch: dict(partial [B, N, 3], complete [B, G, 3]).
      alpha: the step's weight of the dense term (a scalar, on a step schedule).
      key: draws P'_gt, a random M-subset of the ground truth, fresh every step (PCN uses the
        first M of a shuffled cloud; a fresh subset avoids fitting one fixed subset).
      n_coarse: M.
      knn_backend: the chamfer's nearest-neighbour search (`chamfer(backend=...)`).
      grid_idx: [k] grid offsets to fold (`Decoder`), a training shortcut; None: all.
      emd_readout: the coarse EMD's Sinkhorn readout, "entropic" or "debiased".
    Returns:
      (scalar loss, dict(loss, emd_coarse, cd_dense, alpha)).
    """
    out = apply_fn({"params": params}, batch["partial"], grid_idx=grid_idx)
    gt = batch["complete"]
    idx = jax.random.choice(key, gt.shape[1], (n_coarse,), replace=False)
    l_emd = emd(out["coarse"], gt[:, idx], mode="train", readout=emd_readout).mean()
    l_cd = chamfer(out["dense"], gt, variant="paper", backend=knn_backend).mean()
    loss = l_emd + alpha * l_cd
    return loss, {"loss": loss, "emd_coarse": l_emd, "cd_dense": l_cd, "alpha": alpha}
