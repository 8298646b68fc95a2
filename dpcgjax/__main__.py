"""The command line: `python -m dpcgjax complete|demo|export-weights|data ...` (also `dpcgjax`).

Errors a user can cause print one line and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from dpcgjax.config import DEFAULT_WEIGHTS
from dpcgjax.exits import cli
from dpcgjax.train.flags import count

OUT_FORMATS = (".pcd", ".ply", ".npy", ".xyz")
FIGURE_FORMATS = (".png", ".pdf", ".svg", ".jpg")


def _outputs(inputs: list[pathlib.Path], out: pathlib.Path) -> list[pathlib.Path]:
    """One output path per input; never an input's own path, never one path twice."""
    if len(inputs) == 1 and out.suffix:
        if out.suffix.lower() not in OUT_FORMATS:
            raise ValueError(
                f"output {out}: unsupported format {out.suffix!r}; use one of "
                f"{', '.join(OUT_FORMATS)}"
            )
        outputs = [out]
    elif out.suffix:
        raise ValueError(f"{len(inputs)} inputs need an output directory, got the file name {out}")
    else:
        # Inputs of one stem from different folders (a/scan.pcd, b/scan.pcd) get -2, -3, ...,
        # skipping a name another input already takes (a third input scan-2.pcd).
        outputs, taken = [], set()
        for p in inputs:
            n, name = 1, f"{p.stem}_completed.ply"
            while name in taken:
                n += 1
                name = f"{p.stem}-{n}_completed.ply"
            taken.add(name)
            outputs.append(out / name)
    sources = {p.resolve() for p in inputs}
    for dst in outputs:
        if dst.resolve() in sources:
            raise ValueError(
                f"output {dst} is one of the inputs; writing it would replace the scan. "
                "Pick another -o"
            )
    if len({dst.resolve() for dst in outputs}) < len(outputs):
        raise ValueError("two inputs would be written to one output; pick another -o")
    for dst in outputs:
        _check_writable(dst, "output")
    return outputs


def _check_writable(path: pathlib.Path, what: str) -> None:
    """Probes the folder of `path` (or, where it does not exist yet, the nearest folder above
    it that does), so that a path that cannot be written is refused (one line) before any work.
    Nothing is created: a refused command leaves no empty folder behind."""
    import tempfile

    folder = path.absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise ValueError(
            f"{what} {path}: cannot write there ({e.strerror or e}); pick another path"
        ) from None


def _figure_path(render: str | None) -> pathlib.Path | None:
    """The `--render` file, checked before any scan is completed (no suffix: .png)."""
    if render is None:
        return None
    path = pathlib.Path(render)
    if not path.suffix:
        path = path.with_name(path.name + ".png")
    if path.suffix.lower() not in FIGURE_FORMATS:
        raise ValueError(
            f"--render {render}: unsupported figure format {path.suffix!r}; use one of "
            f"{', '.join(FIGURE_FORMATS)}"
        )
    _check_writable(path, "--render")
    return path


def cmd_complete(args) -> None:
    from tqdm.auto import tqdm

    from dpcgjax.api import check_cloud, load
    from dpcgjax.io import is_mesh_file, read_points, write_points

    if args.fit_scan and args.model == "ned":
        raise ValueError("--fit-scan picks a step of G, and --model ned has no G; use dpcg")
    inputs = [pathlib.Path(p) for p in args.inputs]
    outputs = _outputs(inputs, pathlib.Path(args.output))
    figure = _figure_path(args.render)
    # Point files are read as they are (the completer resamples them), so the 32-point minimum
    # and the reported count see the scan's own points; only meshes are sampled. Each cloud is
    # checked under its file's name.
    clouds = [
        check_cloud(read_points(p, n=args.mesh_points if is_mesh_file(p) else None), name=str(p))
        for p in tqdm(inputs, desc="read", disable=len(inputs) < 4)
    ]
    completer = load(args.weights, model=args.model)
    results, frames = completer.complete_with_frames(
        clouds,
        normalization=args.normalization,
        progress=len(inputs) >= 4,
        keep_input=args.keep_input,
        fit_scan=args.fit_scan,
    )
    for src, cloud, result, dst, frame in zip(inputs, clouds, results, outputs, frames):
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_points(dst, result)
        print(
            f"{src} ({len(cloud)} points) -> {dst} ({len(result)} points; normalisation: "
            f"{frame.mode})"
        )
    if figure is not None:
        from dpcgjax.viz import plot_clouds

        plot_clouds(
            [[c, r] for c, r in zip(clouds, results)],
            [["input", f"completion ({args.model})"]] * len(clouds),
            figure,
        )
        print(f"figure: {figure}")


def cmd_demo(args) -> None:
    from dpcgjax.demo import run_demo

    run_demo(out_dir=pathlib.Path(args.out), weights=args.weights)


def cmd_export(args) -> None:
    from dpcgjax.runs import load_ed, load_gan
    from dpcgjax.weights_format import save_weights

    out = pathlib.Path(args.out)
    if out.suffix != ".npz":  # numpy adds it; the message must name the file written
        out = out.with_name(out.name + ".npz")
    _check_writable(out, "--out")
    ed_params, ed_cfg = load_ed(args.ed, args.checkpoint)
    g_params, gan_cfg = load_gan(args.gan, ed_cfg.model.gfv_dim) if args.gan else (None, None)
    path = pathlib.Path(save_weights(out, ed_params, ed_cfg, g_params, gan_cfg))
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dpcgjax", description="Dense point cloud completion (DPCG-Net) in JAX."
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser(
        "complete",
        help="complete scans: any of .pcd .ply .xyz .txt .npy .npz .h5, or a mesh (sampled)",
    )
    c.add_argument("inputs", nargs="+")
    c.add_argument(
        "-o",
        "--output",
        required=True,
        help="output file (.pcd/.ply/.npy/.xyz) for one input, a directory for several",
    )
    c.add_argument(
        "--weights",
        default=DEFAULT_WEIGHTS,
        help=f"shipped weights name (default {DEFAULT_WEIGHTS}), a weights .npz or a run folder",
    )
    c.add_argument(
        "--model",
        default="dpcg",
        choices=("dpcg", "ned"),
        help="DPCG-Net (ED + G) or the encoder-decoder alone",
    )
    c.add_argument("--normalization", default="auto", choices=("auto", "bbox", "none"))
    c.add_argument(
        "--mesh-points", type=count(1), default=16384, help="points sampled from mesh inputs"
    )
    c.add_argument(
        "--keep-input",
        action="store_true",
        help="put the scan's own points into the output, each in place of its nearest "
        "completion point",
    )
    c.add_argument(
        "--fit-scan",
        action="store_true",
        help="DPCG-Net: try a part and a full step of G and keep the completion nearest the "
        "scan (the network's output alone, three decodes per scan)",
    )
    c.add_argument(
        "--render", default=None, help="also draw input and completion side by side into this PNG"
    )
    c.set_defaults(fn=cmd_complete)
    d = sub.add_parser(
        "demo", help="complete a few scans of the embedded benchmark with the shipped weights"
    )
    d.add_argument(
        "--out",
        default="runs/demo",
        help="default: runs/demo (untracked); --out results/demo refreshes the committed figure",
    )
    d.add_argument("--weights", default=DEFAULT_WEIGHTS)
    d.set_defaults(fn=cmd_demo)
    e = sub.add_parser("export-weights", help="pack trained runs into a small float16 weights file")
    e.add_argument("--ed", required=True)
    e.add_argument("--gan", default=None)
    e.add_argument("--out", required=True)
    e.add_argument(
        "--checkpoint",
        default="best",
        choices=("best", "latest"),
        help="the ED run's checkpoint: the best by validation EMD (default) or the latest",
    )
    e.set_defaults(fn=cmd_export)
    return p


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["data"]:  # `dpcgjax data build ...` is `python -m dpcgjax.data build ...`
        from dpcgjax.data.__main__ import main as data_main

        return data_main(argv[1:])
    args = build_parser().parse_args(argv)

    cli(lambda: args.fn(args), prog="dpcgjax", errors=(ValueError, OSError))


if __name__ == "__main__":
    main()
