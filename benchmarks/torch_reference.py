"""A straightforward PyTorch CPU implementation of the N-DPC encoder-decoder and its eq. 1 loss:
the reference that `benchmarks.bench_train` times the JAX training step against.

The layer sizes come from the same `ModelConfig` as `dpcgjax.models`, and `load_jax_params`
copies JAX parameters in, so the two compute the same function (tests check it). Everything
else is written the plain way, as a PyTorch user would:

* the encoder: shared MLPs as `nn.Linear` on the last axis, SAGAN self-attention with the
  1/sqrt(C/8) scale, max-pools;
* local features: kNN of the coarse points by `torch.cdist` + `topk`, gather, shared MLP, max;
* folding: grid, L, C and G are tiled and concatenated into one [B, M g^2, 2 + L + 3 + D]
  tensor before the first layer (the JAX decoder factorises that layer instead);
* chamfer (eq. 8): `torch.cdist` and a min in both directions. Above `CHAMFER_PAIR_ENTRIES`
  entries a pair, the batch is looped over pairs, so that a [4, 16384, 16384] cdist and its
  autograd intermediates never live at once (activation checkpointing of each pair would save
  more memory, at a cost in time, so it is not used);
* EMD (eq. 7): a 20-iteration log-domain Sinkhorn at a fixed epsilon on the coarse points, its
  loss the transport cost <P, C>, differentiated by autograd through the iterations.

torch is imported by this module only (the optional extra `torchref`: torch==2.13.0, CPU).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from dpcgjax.config import ModelConfig

SINKHORN_ITERS = 20
SINKHORN_EPS = 0.05  # absolute; clouds are PCN-normalised (inside the unit sphere)
CHAMFER_PAIR_ENTRIES = 1 << 24  # 64 MB of float32 distances a pair


class SharedMLP(nn.Module):
    """Linear layers on the last axis, ReLU after each but (unless activate_last) the last."""

    def __init__(self, in_dim: int, features, activate_last: bool = False):
        super().__init__()
        dims = (in_dim, *features)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.activate_last = activate_last

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., in_dim] -> [..., features[-1]]."""
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1 or self.activate_last:
                x = torch.relu(x)
        return x


class SelfAttention(nn.Module):
    """F' = gamma * softmax(q k^T / sqrt(C/8)) v + F, gamma initialised to 0."""

    def __init__(self, c: int):
        super().__init__()
        c_qk = max(c // 8, 1)
        self.query, self.key, self.value = nn.Linear(c, c_qk), nn.Linear(c, c_qk), nn.Linear(c, c)
        self.gamma = nn.Parameter(torch.zeros(()))
        self.scale = 1.0 / math.sqrt(c_qk)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """feats [B, N, C] -> [B, N, C]."""
        logits = torch.bmm(self.query(feats), self.key(feats).transpose(1, 2)) * self.scale
        return self.gamma * torch.bmm(torch.softmax(logits, dim=-1), self.value(feats)) + feats


class Encoder(nn.Module):
    """PointNet with self-attention: points [B, N, 3] -> GFV [B, enc_mlp2[-1]]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.mlp1 = SharedMLP(3, cfg.enc_mlp1, activate_last=True)
        width = 2 * cfg.enc_mlp1[-1]
        self.attention = SelfAttention(width) if cfg.attention else None
        self.mlp2 = SharedMLP(width, cfg.enc_mlp2)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        f = self.mlp1(points)
        g = f.max(dim=1).values
        feats = torch.cat([f, g[:, None, :].expand_as(f)], dim=-1)
        if self.attention is not None:
            feats = self.attention(feats)
        return self.mlp2(feats).max(dim=1).values


def folding_grid(cfg: ModelConfig) -> torch.Tensor:
    """The g x g grid in [-grid_scale, grid_scale]^2, row-major: [g^2, 2]."""
    axis = torch.linspace(-cfg.grid_scale, cfg.grid_scale, cfg.grid_size)
    u, v = torch.meshgrid(axis, axis, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


class Decoder(nn.Module):
    """GFV [B, D] -> coarse [B, M, 3] (FC) -> dense [B, M g^2, 3] (local features + folding)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.coarse = SharedMLP(cfg.gfv_dim, (*cfg.coarse_mlp, cfg.n_coarse * 3))
        self.local = SharedMLP(3, cfg.local_mlp, activate_last=True)
        fold_in = 2 + cfg.local_mlp[-1] + 3 + cfg.gfv_dim
        self.fold = SharedMLP(fold_in, (*cfg.fold_mlp, 3))
        self.register_buffer("grid", folding_grid(cfg), persistent=False)

    def local_features(self, coarse: torch.Tensor) -> torch.Tensor:
        """coarse [B, M, 3] -> L [B, M, local_mlp[-1]] from the k nearest coarse points."""
        with torch.no_grad():
            idx = torch.cdist(coarse, coarse).topk(self.cfg.local_k, dim=-1, largest=False).indices
        b, m, k = idx.shape
        neighbours = torch.gather(coarse, 1, idx.reshape(b, m * k, 1).expand(-1, -1, 3)).reshape(
            b, m, k, 3
        )
        return self.local(neighbours - coarse[:, :, None, :]).max(dim=2).values

    def forward(self, gfv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        b, m, gg = gfv.shape[0], cfg.n_coarse, cfg.grid_size**2
        coarse = self.coarse(gfv).reshape(b, m, 3)
        local = self.local_features(coarse)
        # Dense point m * g^2 + j is grid offset j of coarse point m (PCN's order).
        grid = self.grid.repeat(m, 1)[None].expand(b, -1, -1)
        centres = coarse.repeat_interleave(gg, dim=1)
        feats = torch.cat(
            [
                grid,
                local.repeat_interleave(gg, dim=1),
                centres,
                gfv[:, None, :].expand(-1, m * gg, -1),
            ],
            dim=-1,
        )
        return coarse, centres + self.fold(feats)


class NDPC(nn.Module):
    """The encoder-decoder: partial [B, N, 3] -> dict(gfv, coarse, dense)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.decoder != "ndpc":
            raise ValueError(
                f"the torch reference implements the 'ndpc' decoder only, got {cfg.decoder!r}"
            )
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)

    def forward(self, points: torch.Tensor) -> dict:
        gfv = self.encoder(points)
        coarse, dense = self.decoder(gfv)
        return {"gfv": gfv, "coarse": coarse, "dense": dense}


def chamfer(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. 8, mean(d(x, y)) + mean(d(y, x)) with Euclidean nearest distances.

    [B, N, 3], [B, M, 3] -> [B].
    """
    if x.shape[1] * y.shape[1] <= CHAMFER_PAIR_ENTRIES:
        return _chamfer_dense(x, y)
    return torch.cat([_chamfer_dense(x[i : i + 1], y[i : i + 1]) for i in range(x.shape[0])])


def _chamfer_dense(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    d = torch.cdist(x, y)
    return d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)


def sinkhorn_emd(
    x: torch.Tensor, y: torch.Tensor, iters: int = SINKHORN_ITERS, eps: float = SINKHORN_EPS
):
    """Eq. 7 approximated by `iters` log-domain Sinkhorn iterations at fixed eps.

    Args:
      x: [B, N, 3]; y: [B, M, 3]; uniform weights 1/N and 1/M.
    Returns:
      [B] transport cost sum(P * C) of the final plan, C the Euclidean distance.
    """
    cost = torch.cdist(x, y)
    log_a = -math.log(x.shape[1])
    log_b = -math.log(y.shape[1])
    f = torch.zeros(x.shape[:2], dtype=x.dtype)
    g = torch.zeros(y.shape[:2], dtype=x.dtype)
    for _ in range(iters):
        f = -eps * torch.logsumexp((g[:, None, :] - cost) / eps + log_b, dim=2)
        g = -eps * torch.logsumexp((f[:, :, None] - cost) / eps + log_a, dim=1)
    plan = torch.exp((f[:, :, None] + g[:, None, :] - cost) / eps + log_a + log_b)
    return (plan * cost).sum(dim=(1, 2))


class Trainer:
    """Eq. 1 training of `NDPC(cfg)` with Adam: EMD(coarse, M random GT points) + alpha CD(dense,
    GT).

    Attributes:
      model: the NDPC module; opt: its Adam optimiser.
    """

    def __init__(self, cfg: ModelConfig, lr: float = 1e-4, alpha: float = 0.01, seed: int = 0):
        torch.manual_seed(seed)
        self.cfg, self.alpha = cfg, alpha
        self.model = NDPC(cfg)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=lr)

    def step(self, partial: np.ndarray, complete: np.ndarray) -> float:
        """One forward + backward + Adam step on partial [B, N, 3], complete [B, G, 3]; returns
        the loss."""
        x, gt = (
            torch.from_numpy(np.asarray(partial, np.float32)),
            torch.from_numpy(np.asarray(complete, np.float32)),
        )
        out = self.model(x)
        idx = torch.randperm(gt.shape[1])[: self.cfg.n_coarse]
        loss = (
            sinkhorn_emd(out["coarse"], gt[:, idx]).mean()
            + self.alpha * chamfer(out["dense"], gt).mean()
        )
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())

    @torch.no_grad()
    def complete(self, partial: np.ndarray) -> np.ndarray:
        """Inference: partial [B, N, 3] -> dense [B, M g^2, 3]."""
        return self.model(torch.from_numpy(np.asarray(partial, np.float32)))["dense"].numpy()


def load_jax_params(model: NDPC, params) -> NDPC:
    """Copies the parameters of `dpcgjax.models.autoencoder.AutoEncoder` into `model` (in place).

    Flax kernels are [in, out]; torch weights are [out, in]. Raises ValueError on a shape mismatch.
    """
    enc, dec = params["encoder"], params["decoder"]
    pairs = [
        (model.encoder.mlp1, enc["mlp1"]),
        (model.encoder.mlp2, enc["mlp2"]),
        (model.decoder.coarse, dec["coarse"]["mlp"]),
        (model.decoder.local, dec["local"]["mlp"]),
    ]
    for mlp, tree in pairs:
        for i, layer in enumerate(mlp.layers):
            _copy_dense(layer, tree[f"dense_{i}"])
    fold = model.decoder.fold.layers
    _copy_dense(fold[0], dec["fold"]["first"])
    for i, layer in enumerate(fold[1:]):
        _copy_dense(layer, dec["fold"]["rest"][f"dense_{i}"])
    if model.encoder.attention is not None:
        att, tree = model.encoder.attention, enc["attention"]
        for name in ("query", "key", "value"):
            _copy_dense(getattr(att, name), tree[name])
        with torch.no_grad():
            att.gamma.copy_(torch.tensor(np.asarray(tree["gamma"])))
    return model


def _copy_dense(layer: nn.Linear, tree) -> None:
    kernel, bias = np.asarray(tree["kernel"]).T, np.asarray(tree["bias"])
    if kernel.shape != tuple(layer.weight.shape) or bias.shape != tuple(layer.bias.shape):
        raise ValueError(
            f"parameter shapes {kernel.shape}, {bias.shape} do not fit torch layer "
            f"{tuple(layer.weight.shape)}: were the configs the same?"
        )
    with torch.no_grad():
        layer.weight.copy_(torch.tensor(kernel))
        layer.bias.copy_(torch.tensor(bias))
