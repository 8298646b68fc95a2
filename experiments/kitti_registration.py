"""Table IV, Fig. 7: ICP registration of consecutive KITTI car scans, partial vs completed.

    python -m experiments.kitti_registration [--config cpu] [--models ned,dpcg] [--kitti DIR]

PCN's protocol (paper IV-C): each car scan is normalised with its box (centre, yaw, length,
y/z swap), completed, and put back into the sensor frame; consecutive frames of a tracklet are
centroid-aligned and registered with point-to-point ICP, once on the raw partial scans and
once on the completions. Errors against the ground-truth motion: rotation (eq. 9, the angle of
R_icp R_gt^T, degrees) and translation (eq. 10, metres), averaged over all pairs.

Without `--kitti`, a synthetic KITTI-format set (spinning-LiDAR scans of synthetic cars,
`dpcgjax.data.kitti.build_kitti`) is built under `data/kitti-synthetic` if missing; its
ground-truth motion comes from its pose files. A real PCN KITTI folder has no poses, so the
motion is read off the boxes (PCN does the same).
"""

from __future__ import annotations

import os
import pathlib
import shutil

import numpy as np
from tqdm.auto import tqdm

from dpcgjax import registration as reg
from dpcgjax.data import kitti
from dpcgjax.data.synthetic import CATEGORIES
from dpcgjax.evaluation import EvalConfig, emd_protocol, evaluate
from dpcgjax.io import read_points
from experiments import output, registry

DEFAULT_KITTI = pathlib.Path("data/kitti-synthetic")
ROW = {"partial": "Partial input"}
SYNTHETIC_NAME = "Synthetic KITTI-format set (spinning-LiDAR scans of synthetic cars)"
MIN_POINTS = 3  # fewest points of a scan that ICP can register


def synthetic_root(n_tracklets: int, n_frames: int, seed: int) -> pathlib.Path:
    """Where the synthetic set of these sizes lives (the default sizes: `data/kitti-synthetic`)."""
    if (n_tracklets, n_frames, seed) == (8, 6, 0):
        return DEFAULT_KITTI
    return DEFAULT_KITTI.with_name(f"{DEFAULT_KITTI.name}-t{n_tracklets}-f{n_frames}-s{seed}")


def ensure_kitti(root: pathlib.Path, n_tracklets: int, n_frames: int, seed: int) -> pathlib.Path:
    """`root`, with a synthetic KITTI-format set built there first unless one is finished.

    The set is built in a folder of its own and renamed into place: two processes that both
    find it missing never write into each other's files (the second finished copy is dropped),
    and a build cut short leaves no half set at `root`.
    """
    if (root / "KITTI.json").exists():
        return root
    print(f"[kitti_registration] building {n_tracklets} tracklets x {n_frames} frames in {root}")
    building = root.with_name(f"{root.name}.building-{os.getpid()}")
    shutil.rmtree(building, ignore_errors=True)
    kitti.build_kitti(building, n_tracklets, n_frames, seed=seed)
    if root.is_dir() and not (root / "KITTI.json").exists():
        shutil.rmtree(root)  # a half set left by a build that wrote in place
    try:
        os.rename(building, root)
    except OSError:  # another process renamed its finished set in first
        shutil.rmtree(building)
    return root


def kitti_root(
    kitti_dir: str | None, n_tracklets: int = 8, n_frames: int = 6, seed: int = 0
) -> pathlib.Path:
    """`kitti_dir`, or (None) the synthetic set of these sizes, built first if missing."""
    if kitti_dir is not None:
        return pathlib.Path(kitti_dir)
    return ensure_kitti(synthetic_root(n_tracklets, n_frames, seed), n_tracklets, n_frames, seed)


def load_tracklets(root: pathlib.Path) -> list[dict]:
    """Tracklets of >= 2 frames, each
    `{"k", "cars" [KittiCar], "poses" [[4, 4]], "complete" [G, 3] | None}`.

    Scans of fewer than `MIN_POINTS` points are left out (their tracklet skips that frame).

    Poses come from `root/poses/` when present (the synthetic set), else from the boxes.
    """
    out = []
    for k, cars in kitti.iter_tracklets(root):
        cars = [c for c in cars if len(c.points) >= MIN_POINTS]  # ICP needs 3 points a frame
        if len(cars) < 2:
            continue
        names = [c.name for c in cars]
        if (root / "poses").is_dir():
            poses = reg.tracklet_poses(root, names)
        else:
            poses = [kitti.transform_from_box(c.corners).pose for c in cars]
        gt = root / "complete" / f"tracklet_{k}.pcd"
        out.append(
            {
                "k": k,
                "cars": cars,
                "poses": poses,
                "complete": read_points(gt) if gt.exists() else None,
            }
        )
    if not out:
        raise ValueError(
            f"{root}: no tracklet has 2 or more frames; registration needs consecutive frames of "
            "one car"
        )
    return out


def run(args) -> dict:
    settings = registry.settings(args)
    out = output.out_dir("kitti_registration", args.out, settings)  # refused here, before any work
    runs = registry.runs_from(args)
    models = registry.parse_models(args.models)
    synthetic = args.kitti is None
    root = kitti_root(args.kitti, args.tracklets, args.frames, args.kitti_seed)
    tracklets = load_tracklets(root)
    cars = [c for t in tracklets for c in t["cars"]]
    normed = [kitti.normalize(c.points, c.corners) for c in cars]  # [(points_n, transform)]
    frames = {"partial": [c.points for c in cars]}
    completed_n: dict[str, np.ndarray] = {}
    fidelity: dict = {}
    with_truth = all(t["complete"] is not None for t in tracklets)
    items = fidelity_items(tracklets) if with_truth else None  # Table IV's fidelity pairs
    for model in tqdm(models, desc="models"):
        predict, n_input = registry.predictor(runs, model, train_missing=not args.no_train)
        completed_n[model] = registry.complete_all(
            predict, [p for p, _ in normed], n_input, seed=args.seed
        )
        frames[model] = [kitti.denormalize(d, t) for d, (_, t) in zip(completed_n[model], normed)]
        if items is not None:
            fidelity[model] = _fidelity(predict, n_input, items, args)
    pairs, rows = {}, {}
    for name, clouds in tqdm(frames.items(), desc="register"):
        pairs[name] = _register(tracklets, clouds, args.icp_iters)
        rows[name] = reg.mean_errors(pairs[name])
    tables = {
        "Table IV: mean registration error on KITTI cars": output.markdown_table(
            ["Registration", "Rotation error (deg)", "Translation error (m)", "pairs"],
            [
                [_row_label(n), r["rotation_error_deg"], r["translation_error"], r["pairs"]]
                for n, r in rows.items()
            ],
        )
    }
    if fidelity:
        tables["Completion of the synthetic cars (normalised frame) vs their ground truth"] = (
            output.markdown_table(
                ["Model", "EMD x10", "CD (eq. 8) x1e3"],
                [
                    [registry.LABELS[m], f["emd_x10"], f["cd_paper_x1e3"]]
                    for m, f in fidelity.items()
                ],
            )
        )
    n_pts = [len(c.points) for c in cars]
    gt_motion = [(p["gt_rotation_deg"], p["gt_translation"]) for p in pairs["partial"]]
    notes = [
        f"{SYNTHETIC_NAME if (root / 'poses').is_dir() else 'KITTI cars'} at `{root}`: "
        f"{len(tracklets)} tracklets, {len(cars)} car scans of {np.mean(n_pts):.0f} points on "
        f"average (min {min(n_pts)}, max {max(n_pts)}).",
        "Ground-truth motion from "
        + ("the pose files." if (root / "poses").is_dir() else "the boxes (no pose files)."),
        f"Ground-truth motion between frames: {np.mean([g[0] for g in gt_motion]):.2f} deg and "
        f"{np.mean([g[1] for g in gt_motion]):.2f} m on average.",
        f"Point-to-point ICP after centroid alignment, at most {args.icp_iters} iterations; preset "
        f"`{args.config}`.",
        "Figures: `fig7a_completion.png` (a pair of frames of one car before and after "
        "completion), `fig7b_registration.png` (a registered pair).",
    ]
    if fidelity:
        notes.insert(
            -1,
            f"Completion fidelity: EMD x10 on random {args.eval_points}-point subsets, CD on the "
            "full clouds.",
        )
    data = {
        "root": str(root),
        "synthetic": synthetic,
        "n_cars": len(cars),
        "points_mean": float(np.mean(n_pts)),
        "results": rows,
        "fidelity": fidelity,
        "emd": emd_protocol(args.eval_points) if fidelity else None,
        "pairs": {
            n: [{k: v for k, v in p.items() if k not in ("R", "t", "R_gt", "t_gt")} for p in ps]
            for n, ps in pairs.items()
        },
    }
    output.write_results(
        out,
        "Registration on KITTI cars (paper Table IV, Fig. 7)",
        tables,
        data,
        notes,
        settings=settings,
    )
    _figures(out, tracklets, normed, completed_n, frames, pairs, models)
    print((out / "table.md").read_text())
    return data


def _row_label(name: str) -> str:
    return ROW.get(name) or f"{registry.LABELS[name]} completion"


def _register(tracklets: list[dict], clouds: list[np.ndarray], iters: int) -> list[dict]:
    """ICP over every consecutive pair of every tracklet; `clouds` follow the tracklets' cars in
    order."""
    out, i = [], 0
    for t in tracklets:
        n = len(t["cars"])
        for p in reg.register_tracklet(clouds[i : i + n], t["poses"], iters=iters):
            out.append(dict(p, tracklet=t["k"]))
        i += n
    return out


def fidelity_items(tracklets: list[dict]):
    """(partials [box frame], completes [S, G, 3], labels [S]): every car scan beside its
    tracklet's ground truth, the pairs of Table IV's completion fidelity."""
    partials_n = [kitti.normalize(c.points, c.corners)[0] for t in tracklets for c in t["cars"]]
    completes = np.stack([t["complete"] for t in tracklets for _ in t["cars"]])
    return partials_n, completes, np.full(len(completes), CATEGORIES.index("car"))


def _fidelity(predict, n_input, items, args) -> dict:
    """EMD/CD of the completions of `fidelity_items` against each car's ground truth."""
    partials_n, completes, labels = items
    ecfg = EvalConfig(n_input=n_input, eval_points=args.eval_points, batch_size=8, seed=args.seed)
    result = evaluate(predict, partials_n, completes, labels, ecfg)
    return {"emd_x10": result["emd_x10"], "cd_paper_x1e3": result["cd_paper_x1e3"]}


def _figures(out, tracklets, normed, completed_n, frames, pairs, models) -> None:
    """Fig. 7: (a) the first pair of the first tracklet before and after completion; (b) that
    pair registered."""
    from dpcgjax.viz import plot_clouds

    t0 = tracklets[0]
    rows, titles = [], []
    for i, car in enumerate(t0["cars"][:2]):  # the two frames of the registered pair
        rows.append(
            [normed[i][0]]
            + [completed_n[m][i] for m in models]
            + ([t0["complete"]] if t0["complete"] is not None else [])
        )
        titles.append(
            [f"partial ({len(car.points)} points)"]
            + [registry.LABELS[m] for m in models]
            + (["ground truth"] if t0["complete"] is not None else [])
        )
    plot_clouds(
        rows,
        titles,
        out / "fig7a_completion.png",
        panel_size=3.0,
        row_labels=[c.name for c in t0["cars"][:2]],
    )
    panels = [
        (_row_label(n), frames[n][0], frames[n][1], pairs[n][0]) for n in ["partial", *models]
    ]
    _pair_figure(out / "fig7b_registration.png", panels, tracklets[0]["cars"][1].corners)


def _pair_figure(path, panels, target_corners) -> None:
    """Frame k moved by ICP (red) over frame k+1 (blue), in frame k+1's normalised box frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dpcgjax.viz import LIMIT, VIEW

    fig = plt.figure(figsize=(3.2 * len(panels), 3.4))
    for j, (title, source, target, pair) in enumerate(panels):
        moved = source @ pair["R"].T + pair["t"]
        ax = fig.add_subplot(1, len(panels), j + 1, projection="3d")
        for cloud, colour in ((target, "tab:blue"), (moved, "tab:red")):
            p, _ = kitti.normalize(cloud, target_corners)
            size = float(np.clip(np.sqrt(16384 / len(p)), 1.0, 6.0)) * 0.4
            ax.scatter(p[:, 0], p[:, 2], p[:, 1], s=size, c=colour, linewidths=0, depthshade=False)
        ax.set(xlim=(-LIMIT, LIMIT), ylim=(LIMIT, -LIMIT), zlim=(-LIMIT, LIMIT))
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(**VIEW)
        ax.set_axis_off()
        ax.set_title(
            f"{title}\nRE {pair['rotation_error_deg']:.2f} deg, "
            f"TE {pair['translation_error']:.3f} m",
            fontsize=8,
        )
    fig.suptitle("frame k registered by ICP (red) onto frame k+1 (blue)", fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.85, wspace=0.0)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    p.set_defaults(models="ned,dpcg")
    p.add_argument(
        "--kitti",
        default=None,
        help="a KITTI folder in PCN's layout (cars/ bboxes/ tracklets/); "
        "default: the synthetic set, built if missing",
    )
    p.add_argument("--tracklets", type=int, default=8, help="synthetic set: cars (tracklets)")
    p.add_argument("--frames", type=int, default=6, help="synthetic set: frames per tracklet")
    p.add_argument("--kitti-seed", type=int, default=0, help="synthetic set: seed")
    p.add_argument("--icp-iters", type=registry.loop.positive_int, default=50)
    registry.add_scoring_args(p)
    args = p.parse_args(argv)
    if args.kitti is not None and not (pathlib.Path(args.kitti) / "tracklets").is_dir():
        raise FileNotFoundError(
            f"--kitti {args.kitti}: no tracklets/ folder; expected PCN's KITTI layout (cars/ "
            "bboxes/ tracklets/)"
        )
    if min(args.tracklets, args.frames) < 1 or (args.kitti is None and args.frames < 2):
        raise ValueError(
            f"--tracklets must be >= 1 and --frames >= 2 (registration pairs consecutive frames), "
            f"got {args.tracklets} and {args.frames}"
        )
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
