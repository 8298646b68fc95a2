"""The speed stage: matmul peaks, the ED step's samples/s and MFU at the preset's batch and at
the largest that fits, one completion's latency and the certified EMD."""

from __future__ import annotations

import dataclasses
import gc
import time

from benchmarks.device.checks import precision_ctx
from benchmarks.device.plan import Stage, error_text, presets


def mixed_config(cfg):
    """The config with bfloat16 matmuls, or None where ModelConfig has no `matmul_dtype`."""
    if getattr(cfg.model, "matmul_dtype", None) is None:
        return None
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, matmul_dtype="bfloat16"))


def tree_bytes(tree) -> int:
    import jax

    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def memory_record(compiled) -> dict | None:
    ma = compiled.memory_analysis()
    if ma is None:
        return None
    names = ("argument", "output", "alias", "temp", "generated_code")
    return {n: int(getattr(ma, f"{n}_size_in_bytes", 0)) for n in names}


def device_limit() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("bytes_limit")


def fit_batch(mem: dict | None, state_bytes: int, batch: int, limit: int | None, cap: int):
    """The largest batch (a multiple of 8) whose step should fit in 85 % of `limit`, from the
    compiled step's memory at `batch`: the state is fixed, the rest grows with the batch."""
    if mem is None or limit is None:
        return 2 * batch, "no device memory limit known (CPU): twice the batch"
    total = mem["argument"] + mem["output"] - mem["alias"] + mem["temp"]
    fixed = state_bytes * (1 if mem["alias"] else 2)  # a donated state is updated in place
    per_sample = max(total - fixed, 1) / batch
    fit = int((0.85 * limit - fixed) / per_sample) // 8 * 8
    note = f"{per_sample / 2**20:.1f} MiB a sample, limit {limit / 2**30:.1f} GiB"
    return max(min(fit, cap), batch), note


def time_step(st: Stage, s: dict, label: str, cfg, batch: int, peaks: dict, max_s=60.0) -> dict:
    """Compile the ED step at `batch`, time it (steps until the count, `max_s` of steps or the
    deadline), and return its record with MFU against its own precision's matmul peak and
    against the bf16 peak."""
    from benchmarks.bench_train import JaxStep, make_batch, step_record

    cfg = dataclasses.replace(cfg, batch_size=batch)
    step = JaxStep(cfg, make_batch(batch, cfg.data.n_input, cfg.n_gt or 16384, seed=8))
    times = []
    t_end = st.deadline - 2
    while len(times) < s["timed_steps"] and (
        not times or (time.time() + times[-1] < t_end and sum(times) < max_s)
    ):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    peak_name = "bfloat16" if label == "bfloat16" else "float32"
    peak = peaks.get(peak_name) or peaks.get("float32") or float("nan")
    rec = step_record(s["preset"], step, times, peak)
    rec.update(precision=label, peak_name=peak_name, memory=memory_record(step.compiled))
    rec["state_bytes"] = tree_bytes(step.state)
    if peaks.get("bfloat16"):
        rec["mfu_model_vs_bf16_peak"] = rec["flops_model"] / rec["step_s"] / peaks["bfloat16"]
    del rec["times_s"]
    rec["step_ms"] = [round(1e3 * t, 3) for t in times]
    del step
    gc.collect()
    return rec


def is_oom(e: BaseException) -> bool:
    text = str(e).lower()
    return "resource_exhausted" in text or "out of memory" in text


def speed(st: Stage, s: dict) -> None:
    import jax
    import jax.numpy as jnp

    from benchmarks.bench_train import bench_inference
    from benchmarks.flops import matmul_peak

    ed_cfg, _ = presets(s)
    st.rec.setdefault("peaks", {})
    for name, dtype, precision in (
        ("float32_highest", jnp.float32, "highest"),
        ("float32", jnp.float32, None),  # the default precision: what the float32 step runs at
        ("bfloat16", jnp.bfloat16, None),
    ):

        def peak(dtype=dtype, precision=precision):
            with precision_ctx(precision):
                return max(matmul_peak(n, reps=6, dtype=dtype) for n in s["peak_sizes"])

        value = st.attempt(f"{name} matmul peak", peak)
        if value:
            st.rec["peaks"][name] = value
    st.rec["peak_sizes"] = list(s["peak_sizes"])
    st.rec["device_kind"] = jax.devices()[0].device_kind
    st.save()
    mixed = mixed_config(ed_cfg)
    variants = [("float32", ed_cfg)]
    if mixed is None:
        st.rec["mixed_precision"] = "not available: ModelConfig has no matmul_dtype at this commit"
    elif "bfloat16" in s["variants"]:
        variants.append(("bfloat16", mixed))
    else:
        st.rec["mixed_precision"] = "left out of the dry run (the float32 step's code path)"
    st.rec.setdefault("steps", [])
    compile_s = 5.0
    for label, cfg in variants:  # the preset's batch first: the figure the bars read
        if not st.afford(f"{label} step at batch {cfg.batch_size}", 2 * compile_s):
            continue
        r = st.attempt(
            f"{label} step at batch {cfg.batch_size}",
            lambda label=label, cfg=cfg: time_step(
                st, s, label, cfg, cfg.batch_size, st.rec["peaks"]
            ),
        )
        if r:
            compile_s = max(compile_s, r["compile_s"])
            st.rec["steps"].append(r)
            st.save()
    st.rec.setdefault("inference", [])
    for with_g in s["infer_with_g"]:
        if st.afford(f"inference (with G: {with_g})", compile_s):
            r = st.attempt(
                f"inference (with G: {with_g})",
                lambda with_g=with_g: bench_inference(
                    s["preset"], ed_cfg, 1, s["infer_reps"], with_g
                ),
            )
            if r:
                st.rec["inference"].append(r)
                st.save()
    limit = device_limit()
    st.rec["device_bytes_limit"] = limit
    for label, cfg in variants:
        base = next((r for r in st.rec["steps"] if r["precision"] == label), None)
        if label in s["largest_for"] and base is not None:
            largest_batch(st, s, label, cfg, base, limit, compile_s)
    if not s["emd_points"]:
        st.rec["skipped"].append("certified EMD: left out of the dry run (compile-bound)")
    elif st.afford(f"certified EMD at {s['emd_points']}", max(3 * compile_s, 40)):
        r = st.attempt("certified EMD", lambda: certified_emd(s["emd_points"]))
        if r:
            st.rec["emd"] = r
    st.rec["status"] = "ok" if st.rec["steps"] else "failed"


def largest_batch(st: Stage, s: dict, label: str, cfg, base: dict, limit, compile_s: float):
    """The step at the largest batch that fits (`fit_batch`), 0.7 x smaller after each
    out-of-memory error, into the stage's record."""
    batch, note = fit_batch(base["memory"], base["state_bytes"], base["batch"], limit,
                            s["max_batch_cap"])  # fmt: skip
    tries = []
    while batch > base["batch"] and st.afford(f"{label} step at batch {batch}", 2 * compile_s):
        try:
            r = time_step(st, s, label, cfg, batch, st.rec["peaks"], max_s=15)
        except Exception as e:
            tries.append({"batch": batch, "error": error_text(e)})
            if not is_oom(e):
                break
            batch = int(batch * 0.7) // 8 * 8
            continue
        r.update(largest_batch=True, fit_note=note, tries=tries)
        st.rec["steps"].append(r)
        st.save()
        return
    if tries:
        st.rec["errors"].append(f"{label} largest batch: {tries}")
        st.save()


def certified_emd(n: int) -> dict:
    """The certified EMD (eq. 7) of two n-point samples of one surface, cold then warm."""
    import numpy as np

    from benchmarks.bench_train import make_batch
    from dpcgjax.losses import emd

    c = make_batch(2, 16, n, seed=9)["complete"]
    x, y = c[:1], c[1:]
    out = {"points": n}
    for run in ("first_call", "second_call"):
        t0 = time.perf_counter()
        r = emd(x, y, method="certified", return_bounds=True)
        value, lower, upper = (float(np.asarray(v)[0]) for v in r)
        out[f"{run}_s"] = round(time.perf_counter() - t0, 2)
    out.update(value=value, lower=lower, upper=upper, gap=(upper - lower) / upper)
    return out
