r"""Files for the device's controller: the action of each trial as a small JSON file.

Each file is written atomically (a temporary file in the same folder, fsync,
``os.replace``, fsync of the folder), so a controller polling the folder never
reads half a file. Paths are confined to the folder the experimenter names:
a name that leaves it (``..``, an absolute path, a symlink pointing out) is
refused.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from prefopt.exceptions import InputDataError

__all__ = ["inside", "write_json_atomic"]


def inside(folder: str | Path, name: str | Path) -> Path:
    """``folder / name`` resolved, refusing anything outside ``folder``.

    Args:
        folder: The permitted folder (must exist).
        name: A path relative to it.

    Returns:
        The resolved path.

    Raises:
        InputDataError: If the folder does not exist or the path leaves it.
    """
    root = Path(folder).resolve()
    if not root.is_dir():
        raise InputDataError(f"output folder {str(folder)!r} does not exist or is not a folder")
    target = (root / name).resolve()
    if target == root or root not in target.parents:
        raise InputDataError(
            f"path {str(name)!r} is outside the output folder {str(root)!r}; "
            "expected a file name inside it"
        )
    return target


def write_json_atomic(folder: str | Path, name: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` as JSON to ``folder / name`` atomically and durably.

    Args:
        folder: The permitted folder.
        name: The file name inside it.
        payload: JSON-ready data.

    Returns:
        The path written.

    Raises:
        InputDataError: If the path leaves ``folder`` (see :func:`inside`).
    """
    target = inside(folder, name)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(payload, fh, indent=2, sort_keys=True)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return target
