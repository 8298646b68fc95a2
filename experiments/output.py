"""The experiments' output: markdown tables, and `results/<name>/` with `table.md` and
`results.json` (which `experiments.reproduce` reads back to write the report)."""

from __future__ import annotations

import json
import pathlib
from collections.abc import Sequence


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence], floatfmt: str = ".3f") -> str:
    """A GitHub markdown table; float cells formatted with `floatfmt`, others with str."""

    def cell(v):
        return format(v, floatfmt) if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def out_dir(name: str, root: str | pathlib.Path = "results") -> pathlib.Path:
    """`root/name`, created if missing: where experiment `name` writes its files."""
    path = pathlib.Path(root) / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_results(
    path: pathlib.Path, title: str, tables: dict[str, str], data: dict, notes: Sequence[str] = ()
) -> None:
    """`path/table.md` (every table under its heading, then notes) and `path/results.json`."""
    md = [f"# {title}", ""]
    for heading, table in tables.items():
        md += [f"## {heading}", "", table, ""]
    md += [f"- {n}" for n in notes]
    (path / "table.md").write_text("\n".join(md) + "\n")
    (path / "results.json").write_text(json.dumps(data, indent=2, default=float))
