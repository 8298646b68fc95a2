"""Reading the experiments' markdown tables in tests, and the tiny models' output size."""

import pathlib

EVAL_POINTS = 128  # the tiny model outputs 32 x 4 = 128 points


def cell_value(cell: str):
    """A markdown cell's number: None for "—", a pair for "ours / paper"."""
    if " / " in cell:
        return tuple(cell_value(c) for c in cell.split(" / "))
    return None if cell == "—" else float(cell)


def table_row(md: str, label: str) -> dict:
    """The row labelled `label` of a markdown table in `md`, as {column header: value}."""
    lines = md.splitlines()
    split = lambda line: [c.strip() for c in line.strip().strip("|").split("|")]
    for i, line in enumerate(lines):
        if line.startswith("|") and split(line)[0] == label:
            j = i
            while not set(lines[j].replace("|", "")) <= set("-: "):
                j -= 1
            return dict(zip(split(lines[j - 1])[1:], map(cell_value, split(line)[1:])))
    raise AssertionError(f"no row {label!r} in the table")


def outputs_exist(path: pathlib.Path, *names: str) -> None:
    """Each of an experiment's output files exists and is not empty."""
    for name in ("table.md", "results.json", *names):
        assert (path / name).is_file() and (path / name).stat().st_size > 0, name
