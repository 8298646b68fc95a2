"""The experiments' output: markdown tables, and `results/<name>/` with `table.md`,
`results.json` (which `experiments.reproduce` reads back to write the report) and
`settings.json` (the command line's settings that made them).

A results folder holds one budget of each experiment and one preset: an experiment run with
other settings (another `--per-category`, `--eval-points`, model set, preset, ...) than the
results already in its folder, or with another preset than the folder's other experiments, is
refused in one line before any work, so that committed results are never replaced by a smaller
run and the report never mixes presets. `--out` names another folder for it."""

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


SETTINGS = "settings.json"


def out_dir(
    name: str, root: str | pathlib.Path = "results", settings: dict | None = None
) -> pathlib.Path:
    """`root/name`, created if missing: where experiment `name` writes its files.

    With `settings`, first `check_settings` (a ValueError, one line naming `--out`)."""
    path = pathlib.Path(root) / name
    if settings is not None:
        check_settings(path, settings)
    path.mkdir(parents=True, exist_ok=True)
    return path


def check_settings(path: pathlib.Path, settings: dict) -> None:
    """Refuses to write results of `settings` into `path` where it holds results of other
    settings (or of unrecorded ones), or where the folder above holds another preset's."""
    wanted = json.loads(json.dumps(settings))
    held_path = path / SETTINGS
    if held_path.exists():
        held = json.loads(held_path.read_text())
        changed = sorted(k for k in set(held) | set(wanted) if held.get(k) != wanted.get(k))
        if changed:
            key = changed[0]
            more = f" (and {len(changed) - 1} more)" if len(changed) > 1 else ""
            raise ValueError(
                f"{path} holds results of other settings: {key} is {held.get(key)!r} there, "
                f"{wanted.get(key)!r} here{more}; pass another --out to keep both"
            )
    elif (path / "results.json").exists():
        raise ValueError(
            f"{path} holds results that record no settings ({SETTINGS}); pass another --out, "
            "or delete that folder to replace them"
        )
    check_preset(path.parent, wanted.get("config"), besides=path)


def check_preset(root: pathlib.Path, preset: str | None, besides: pathlib.Path | None = None):
    """Refuses (a ValueError naming `--out`) where an experiment folder in `root` other than
    `besides` holds results of another preset than `preset`: one results folder, one preset."""
    for other in sorted(pathlib.Path(root).glob(f"*/{SETTINGS}")):
        theirs = json.loads(other.read_text()).get("config")
        if other.parent != besides and preset is not None and theirs not in (None, preset):
            raise ValueError(
                f"{other.parent} holds results of preset {theirs!r}, this run is {preset!r}; one "
                "results folder holds one preset (the report reads them together): pass "
                "another --out"
            )


def write_results(
    path: pathlib.Path,
    title: str,
    tables: dict[str, str],
    data: dict,
    notes: Sequence[str] = (),
    settings: dict | None = None,
) -> None:
    """`path/table.md` (every table under its heading, then notes), `path/results.json`, and
    with `settings` (as `out_dir` checked them), `path/settings.json` last."""
    md = [f"# {title}", ""]
    for heading, table in tables.items():
        md += [f"## {heading}", "", table, ""]
    md += [f"- {n}" for n in notes]
    (path / "table.md").write_text("\n".join(md) + "\n")
    (path / "results.json").write_text(json.dumps(data, indent=2, default=float))
    if settings is not None:
        (path / SETTINGS).write_text(json.dumps(settings, indent=2, sort_keys=True) + "\n")
