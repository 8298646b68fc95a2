"""The repository stands alone: no file in it reads a path outside the checkout, and the real
inputs the tests, the notebook and the README use are in it, each folder with its licence."""

import pathlib
import re
import subprocess

import pytest

from tests.conftest import DATA_FILES, EXAMPLE_SCANS, REPO

# Spelled in pieces so that this file does not match itself.
SHARED = "sha" + "red"
OUTSIDE = [
    re.compile(r"\.\./" + SHARED),  # a relative path to a folder beside the checkout
    re.compile(SHARED + r"/data\b"),
    re.compile(r"\.parent\s*/\s*[\"']" + SHARED),  # pathlib's spelling of the same
    re.compile("/" + r"work/(main|shared)\b"),  # this machine's absolute paths
]


def _repository_files() -> list[pathlib.Path]:
    """Tracked files and untracked ones git does not ignore (what a commit would take)."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=REPO,
        capture_output=True,
        check=False,
    )
    if out.returncode != 0:
        pytest.fail(f"git ls-files failed in {REPO}: {out.stderr.decode().strip()}")
    return [REPO / name for name in out.stdout.decode().split("\0") if name]


def _text(path: pathlib.Path) -> str | None:
    try:
        data = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):  # deleted in the working tree, a submodule
        return None
    return None if b"\0" in data[:8192] else data.decode("utf-8", errors="replace")


def test_no_file_reads_outside_the_repository():
    files = _repository_files()
    assert any(p.name == "conftest.py" for p in files)  # the listing is the repository's
    hits = []
    for path in files:
        if path.relative_to(REPO).parts[0] == "results":
            continue  # outputs: they may record where they were made, and read nothing
        text = _text(path)
        if text is None:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if any(rx.search(line) for rx in OUTSIDE):
                hits.append(f"{path.relative_to(REPO)}:{n}: {line.strip()[:120]}")
    assert not hits, "paths outside the repository:\n" + "\n".join(hits)


def test_the_patterns_catch_what_they_are_for():
    """The scan above finds the spellings it is meant to find (so it can fail)."""
    for line in [
        f'open("../{SHARED}/data/pcn_demo/car.pcd")',
        f'REPO.parent / "{SHARED}" / "data"',
        f"cd /work/{SHARED}/data",
    ]:
        assert any(rx.search(line) for rx in OUTSIDE), line
    assert not any(rx.search('REPO / "examples" / "scans" / "car.pcd"') for rx in OUTSIDE)


@pytest.mark.parametrize(
    "folder, names",
    [
        (
            EXAMPLE_SCANS,
            ["LICENSE", "README.md"] + [f"{n}.pcd" for n in ("airplane", "car", "chair", "lamp")],
        ),
        (DATA_FILES / "meshes", ["LICENSE.md", "featuretype.ply", "fuze.ply", "suzanne.ply"]),
        (DATA_FILES / "pcn_meta", ["LICENSE", "PCN.json", "KITTI.json"]),
    ],
)
def test_real_inputs_are_in_the_repository_with_their_licence(folder, names):
    listed = {p.relative_to(REPO) for p in _repository_files()}
    for name in names:
        path = folder / name
        assert path.is_file() and path.relative_to(REPO) in listed, path
    licence = next(folder.glob("LICENSE*")).read_text()
    assert "MIT License" in licence and "Copyright" in licence
