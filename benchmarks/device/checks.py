"""The correctness stage: one ED and one GAN step on the accelerator against the CPU, and the
chamfer's brute-force search against scipy's cKDTree."""

from __future__ import annotations

import contextlib
import dataclasses
import time

from benchmarks.device.plan import Stage, presets

# Accelerator against CPU at true float32 matmuls ("highest"): the pass bars. Relative
# differences; grads are compared through Adam's first moment after the step (0.1 x grad).
TOL = {"loss_rel": 1e-4, "grad_rel": 1e-3, "chamfer_rel": 1e-5, "tie_abs": 1e-6}
# At the default matmul precision (TF32 inputs on NVIDIA GPUs since Ampere): reported beside.
TOL_DEFAULT = {"loss_rel": 1e-2, "grad_rel": 5e-2}


def tree_rel_error(a, b) -> float:
    """||a - b|| / ||b|| over every leaf of two pytrees (float64); inf where b is 0 and a not."""
    import jax
    import numpy as np

    la = [np.asarray(x, np.float64) for x in jax.tree.leaves(a)]
    lb = [np.asarray(x, np.float64) for x in jax.tree.leaves(b)]
    num = float(np.sqrt(sum(((x - y) ** 2).sum() for x, y in zip(la, lb))))
    den = float(np.sqrt(sum((y**2).sum() for y in lb)))
    if not np.isfinite(num):
        return float("inf")
    return num / den if den > 0 else (0.0 if num == 0 else float("inf"))


def worst_leaf(a, b) -> tuple[str, float]:
    """The leaf of two pytrees with the largest relative difference, and that difference."""
    import jax

    pa = jax.tree_util.tree_flatten_with_path(a)[0]
    pb = jax.tree.leaves(b)
    worst = ("", 0.0)
    for (path, x), y in zip(pa, pb):
        r = tree_rel_error(x, y)
        if r > worst[1] or r != r:
            worst = (jax.tree_util.keystr(path), r)
    return worst


def rel(a: float, b: float) -> float:
    a, b = float(a), float(b)
    if a != a or b != b:
        return float("inf")
    return abs(a - b) / max(abs(b), 1e-30)


def adam_mu(opt_state):
    """Adam's first moment, (1 - b1) x the gradient after one step."""
    import jax

    for s in jax.tree.leaves(opt_state, is_leaf=lambda x: hasattr(x, "mu")):
        if hasattr(s, "mu"):
            return s.mu
    raise ValueError("no Adam state (mu) in the optimiser state")


def precision_ctx(precision: str | None):
    import jax

    return (
        contextlib.nullcontext() if precision is None else jax.default_matmul_precision(precision)
    )


def compare_metrics(dev: dict, ref: dict, keys) -> dict:
    return {
        k: {"device": float(dev[k]), "reference": float(ref[k]), "rel": rel(dev[k], ref[k])}
        for k in keys
        if k in dev and k in ref
    }


def on_device(step, state, batch, device, precision):
    """One call of a jitted step on `device` from copies of state and batch: (state, metrics,
    seconds), all fetched to the host."""
    import jax

    t0 = time.perf_counter()
    with precision_ctx(precision):
        new, metrics = step(jax.device_put(state, device), jax.device_put(batch, device))
        out = jax.device_get((new, metrics))
    return (*out, time.perf_counter() - t0)


def step_verdict(rec: dict, loss_keys, tol: dict) -> bool:
    ok = all(rec["metrics"][k]["rel"] <= tol["loss_rel"] for k in loss_keys if k in rec["metrics"])
    return bool(ok and rec["grad_rel_l2"] <= tol["grad_rel"])


def check_ed_step(cfg, device, ref_device, precision, reference=None) -> tuple[dict, tuple]:
    """The ED train step from one state and batch on `device` and `ref_device`.

    Returns (record, the reference's outputs, to reuse for another precision)."""
    import jax

    from benchmarks.bench_train import make_batch
    from dpcgjax.train.ed import create_train_state, make_train_step

    batch = make_batch(cfg.batch_size, cfg.data.n_input, cfg.n_gt or 16384, seed=4)
    state = jax.device_get(create_train_state(cfg, jax.random.key(0)))
    step = make_train_step(cfg, knn_backend="brute")  # the accelerator's search, on both sides
    new, m, secs = on_device(step, state, batch, device, precision)
    if reference is None:
        reference = on_device(step, state, batch, ref_device, "highest")
    ref_new, ref_m, ref_secs = reference
    rec = {
        "precision": precision or "default",
        "batch": cfg.batch_size,
        "metrics": compare_metrics(m, ref_m, ("loss", "emd_coarse", "cd_dense", "grad_norm")),
        "grad_rel_l2": tree_rel_error(adam_mu(new.opt_state), adam_mu(ref_new.opt_state)),
        "grad_worst_leaf": worst_leaf(adam_mu(new.opt_state), adam_mu(ref_new.opt_state)),
        "update_rel_l2": tree_rel_error(
            jax.tree.map(lambda a, b: a - b, new.params, state.params),
            jax.tree.map(lambda a, b: a - b, ref_new.params, state.params),
        ),
        "seconds": {"device": round(secs, 2), "reference": round(ref_secs, 2)},
    }
    return rec, reference


def check_gan_step(ed_cfg, gan_cfg, device, ref_device, precision, reference=None):
    """The GAN step (d_steps D updates, one G update) on both devices, as `check_ed_step`."""
    import jax
    import numpy as np

    from dpcgjax.train.gan import create_gan_state, make_gan_step

    dim = ed_cfg.model.gfv_dim
    rng = np.random.default_rng(6)
    shape = (gan_cfg.d_steps, gan_cfg.batch_size, dim)
    x = np.abs(rng.normal(size=shape)).astype(np.float32)  # GFVs are max-pooled ReLUs: >= 0
    batch = {"x": x, "y": (x + 0.3 * np.abs(rng.normal(size=shape))).astype(np.float32)}
    state = jax.device_get(create_gan_state(gan_cfg, dim, jax.random.key(1)))
    step = make_gan_step(gan_cfg)
    new, m, secs = on_device(step, state, batch, device, precision)
    if reference is None:
        reference = on_device(step, state, batch, ref_device, "highest")
    ref_new, ref_m, ref_secs = reference
    keys = ("loss_d", "loss_g", "g_adv", "g_feat", "l1_gx_y", "d_prob_real", "d_prob_fake")
    rec = {
        "precision": precision or "default",
        "batch": list(shape),
        "metrics": compare_metrics(m, ref_m, keys),
        "grad_rel_l2": tree_rel_error(adam_mu(new.g.opt_state), adam_mu(ref_new.g.opt_state)),
        "grad_worst_leaf": worst_leaf(adam_mu(new.g.opt_state), adam_mu(ref_new.g.opt_state)),
        "d_params_rel_l2": tree_rel_error(new.d.params, ref_new.d.params),
        "seconds": {"device": round(secs, 2), "reference": round(ref_secs, 2)},
    }
    return rec, reference


def check_chamfer(n: int) -> dict:
    """The chamfer's brute-force search on the default device against scipy's cKDTree.

    Each chosen neighbour must be a nearest one (its float64 distance within `TOL["tie_abs"]`
    of cKDTree's, so float32 near-ties pass) and the paper's CD (eq. 8) within
    `TOL["chamfer_rel"]` of cKDTree's, computed in float64."""
    import numpy as np
    from scipy.spatial import cKDTree

    from dpcgjax.losses.chamfer import nearest_sq_dists

    rng = np.random.default_rng(7)
    x = rng.uniform(-0.5, 0.5, (1, n, 3)).astype(np.float32)
    v = rng.normal(size=(n, 3))
    y = (0.45 * v / np.linalg.norm(v, axis=1, keepdims=True))[None].astype(np.float32)
    t0 = time.perf_counter()
    # chamfer(backend="brute")'s distances: the brute-force neighbours, recomputed exactly
    got_xy, got_yx = (
        np.sqrt(np.asarray(d, np.float64)[0]) for d in nearest_sq_dists(x, y, backend="brute")
    )
    value = float(got_xy.mean() + got_yx.mean())  # eq. 8
    t_dev = time.perf_counter() - t0
    t0 = time.perf_counter()
    x64, y64 = x[0].astype(np.float64), y[0].astype(np.float64)
    d_xy, _ = cKDTree(y64).query(x64)
    d_yx, _ = cKDTree(x64).query(y64)
    t_ref = time.perf_counter() - t0
    excess = float(np.abs(np.concatenate([got_xy - d_xy, got_yx - d_yx])).max())
    ref_value = float(d_xy.mean() + d_yx.mean())
    r = rel(value, ref_value)
    return {
        "points": n,
        "value": value,
        "reference": ref_value,
        "rel": r,
        "max_excess_distance": excess,
        "passed": bool(r <= TOL["chamfer_rel"] and excess <= TOL["tie_abs"]),
        "seconds": {"device": round(t_dev, 2), "reference": round(t_ref, 2)},
    }


def correctness(st: Stage, s: dict) -> None:
    import jax

    ed_cfg, gan_cfg = presets(s)
    ed_cfg = dataclasses.replace(ed_cfg, batch_size=s["check_batch"])
    device, ref_device = jax.devices()[0], jax.devices("cpu")[0]
    st.rec.update(device=str(device), reference=str(ref_device), tolerance=TOL)
    st.rec["tolerance_default"] = TOL_DEFAULT
    if device.platform == "cpu":
        st.rec["note"] = "both sides on the CPU: this checks the plumbing, not an accelerator"
    st.rec.setdefault("ed", {})
    st.rec.setdefault("gan", {})
    refs, need = {}, 10.0  # a pass at another precision costs about what the first one did
    for precision in s["precisions"]:
        label, tol = precision or "default", TOL if precision == "highest" else TOL_DEFAULT
        if label in st.rec["ed"] or not st.afford(f"the steps at {label} precision", need):
            continue
        t_pass = time.perf_counter()

        def ed(precision=precision):
            return check_ed_step(ed_cfg, device, ref_device, precision, refs.get("ed"))

        out = st.attempt(f"ED step ({label})", ed)
        if out:
            rec, refs["ed"] = out
            rec["passed"] = step_verdict(rec, ("loss", "emd_coarse", "cd_dense"), tol)
            st.rec["ed"][label] = rec
            st.save()

        def gan(precision=precision):
            return check_gan_step(ed_cfg, gan_cfg, device, ref_device, precision, refs.get("gan"))

        out = st.attempt(f"GAN step ({label})", gan)
        if out:
            rec, refs["gan"] = out
            rec["passed"] = step_verdict(rec, ("loss_d", "loss_g"), tol)
            st.rec["gan"][label] = rec
            st.save()
        need = 1.2 * (time.perf_counter() - t_pass)
        if precision == "highest" and "chamfer" not in st.rec:
            ch = st.attempt("chamfer", lambda: check_chamfer(s["chamfer_points"]))
            if ch:
                st.rec["chamfer"] = ch
                st.save()
    checks = [st.rec["ed"].get("highest"), st.rec["gan"].get("highest"), st.rec.get("chamfer")]
    st.rec["passed"] = all(c is not None and c["passed"] for c in checks)
    st.rec["status"] = "ok" if st.rec["passed"] else "failed"
