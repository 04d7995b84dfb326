"""Controller files: atomic JSON writes confined to the named folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from prefopt.exceptions import InputDataError
from prefopt.session.controller import inside, write_json_atomic


def test_write_json_atomic_writes_the_payload_and_leaves_no_temporary(tmp_path: Path):
    path = write_json_atomic(tmp_path, "trial-0001.json", {"trial": 1, "x": [0.5]})
    assert json.loads(path.read_text()) == {"trial": 1, "x": [0.5]}
    write_json_atomic(tmp_path, "trial-0001.json", {"trial": 1, "x": [0.25]})
    assert json.loads(path.read_text())["x"] == [0.25]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trial-0001.json"]


@pytest.mark.parametrize("name", ["../escape.json", "/etc/passwd", "a/../../b.json", "."])
def test_paths_outside_the_folder_are_refused(tmp_path: Path, name: str):
    with pytest.raises(InputDataError, match="outside the output folder"):
        inside(tmp_path, name)
    assert list(tmp_path.iterdir()) == []


def test_symlink_out_of_the_folder_is_refused(tmp_path: Path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "link").symlink_to(tmp_path)
    with pytest.raises(InputDataError, match="outside"):
        write_json_atomic(out, "link/x.json", {})


def test_missing_folder_is_refused(tmp_path: Path):
    with pytest.raises(InputDataError, match="does not exist"):
        inside(tmp_path / "missing", "x.json")
