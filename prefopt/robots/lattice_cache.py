r"""The on-disk cache of gait lattices, named by a key of the physics that made them.

A lattice file (:mod:`prefopt.robots.lattice`) holds physics only: the metrics,
margins and feasibility of every gait for one wearer and device, evaluated by
one configuration of :class:`~prefopt.robots.evaluation.GaitEvaluator`. Every
seeded subject of that physics applies its own preference terms to the same
rows, so one file serves them all.

**Key** (:func:`lattice_key`): the SHA-256 of a canonical JSON (sorted keys,
floats by ``repr``, so the same in every process and on every platform; no
Python ``hash()``) of

* :data:`PHYSICS_REVISION`, which every change of the evaluator's numbers must
  bump (a new impact model, a new margin, a changed COT term);
* the evaluator's configuration (:attr:`LatticePhysics.config`): its class,
  every constructor setting and every plain setting of it and of its
  :class:`~prefopt.robots.gait.GaitGenerator`;
* the :class:`~prefopt.robots.model.ExoskeletonSpec` and the SHA-256 of the
  URDF built from it (wearer and device);
* the grid (names, bounds, steps, sizes) and the sub-lattice ``levels``
  (None: the whole grid).

**Files**: the key, the levels, the configuration and the column names are
stored in the Parquet schema metadata (``prefopt.lattice``) and checked on
load (:func:`read_lattice`): a file whose key, gaits (count and order) or
columns do not match raises :class:`LatticeFileError`. The default location
(:func:`default_lattice_path`) is ``$PREFOPT_CACHE_DIR`` if set, else the
user cache folder of ``platformdirs`` (``~/.cache/prefopt`` without it), with
the file named by the key; :func:`cached_lattice` ignores a stale or foreign
file there with a :class:`LatticeCacheWarning`. Files are written through a
temporary name and renamed (atomic), and the same key gives the same content.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import inspect
import json
import math
import os
import uuid
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from prefopt.exceptions import InputDataError, PrefoptWarning
from prefopt.robots.gait_parameters import (
    GAIT_BOUNDS,
    GAIT_GRID_SIZES,
    GAIT_PARAMETER_NAMES,
    GAIT_STEPS,
)

if TYPE_CHECKING:
    from prefopt.robots.evaluation import GaitEvaluator
    from prefopt.robots.model import ExoskeletonSpec

__all__ = [
    "PHYSICS_REVISION",
    "LatticeCacheWarning",
    "LatticeFileError",
    "LatticePhysics",
    "cache_dir",
    "cached_lattice",
    "default_lattice_path",
    "ensure_folder",
    "folder_problem",
    "lattice_key",
    "read_lattice",
    "write_lattice",
]

#: Revision of the gait physics (generator, dynamics, impact, COT, margins).
#: Bump it with every change of the numbers the evaluator returns: it is part of
#: every lattice key, so the cached lattices of the old physics are no longer used.
PHYSICS_REVISION = 2

#: Schema-metadata entry of a lattice file.
METADATA_KEY = b"prefopt.lattice"
#: Columns the subject's utility reads (besides the grid indices and parameters).
_PHYSICS_COLUMNS = ("cost_of_transport", "collision_energy", "feasible")
_HINT = "write it again with `prefopt gait lattice`"


class LatticeFileError(InputDataError):
    """A lattice file that is not the lattice asked for (other physics, gaits or columns)."""


class LatticeCacheWarning(PrefoptWarning):
    """A cached lattice was not used: missing (the optimum is a hill-climb) or stale."""


def _canonical(value: Any) -> Any:
    """``value`` as JSON-able plain data: sorted dicts, lists, finite floats or their repr.

    Enums become their values and dataclasses their type name and fields, so a
    setting of either kind keys too; anything else is refused (never keyed by
    an address or a ``hash()``).
    """
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_canonical(v) for v in value]
    if isinstance(value, enum.Enum):
        return _canonical(value.value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        kind = type(value)
        fields = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
        return _canonical({"type": f"{kind.__module__}.{kind.__qualname__}", **fields})
    if hasattr(value, "tolist"):  # numpy arrays and scalars, torch tensors
        return _canonical(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise InputDataError(f"cannot key a setting of type {type(value).__name__}: {value!r}")


def _plain_settings(obj: object) -> dict[str, Any]:
    """Attributes of ``obj`` that are settings: scalars, strings, None, small arrays."""
    out: dict[str, Any] = {}
    for name, value in vars(obj).items():
        if value is None or isinstance(value, bool | int | float | str):
            out[name] = value
        elif isinstance(value, np.ndarray) and value.size <= 4096:
            out[name] = value.tolist()
    return out


@dataclass(frozen=True)
class LatticePhysics:
    """What a lattice's numbers depend on, and how to rebuild its evaluator anywhere.

    Attributes:
        evaluator_class: The evaluator's class (pickled by reference).
        spec: Wearer and device (:class:`~prefopt.robots.model.ExoskeletonSpec`).
        settings: The evaluator's constructor settings, ``(name, value)`` pairs.
        config: The canonical configuration the key hashes (class, every
            setting, spec, URDF hash; see the module docstring).
    """

    evaluator_class: type
    spec: ExoskeletonSpec
    settings: tuple[tuple[str, Any], ...]
    config: dict[str, Any]

    @classmethod
    def from_evaluator(cls, evaluator: GaitEvaluator | None = None) -> LatticePhysics:
        """The physics of ``evaluator`` (the default exoskeleton's if None).

        Raises:
            LatticeFileError: If a constructor setting cannot be read back from
                the evaluator or its generator (it could not be rebuilt).
        """
        if evaluator is None:
            return _default_physics()
        kind = type(evaluator)
        settings = []
        for name, param in inspect.signature(kind.__init__).parameters.items():
            if name in ("self", "exo") or param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
                continue
            for owner in (evaluator, getattr(evaluator, "generator", None)):
                if owner is not None and name in vars(owner):
                    settings.append((name, getattr(owner, name)))
                    break
            else:
                raise LatticeFileError(
                    f"cannot read the setting {name!r} of {kind.__name__} back from the "
                    "evaluator or its generator; expected an attribute of that name"
                )
        spec = evaluator.exo.spec
        config = _canonical(
            {
                "evaluator": f"{kind.__module__}.{kind.__qualname__}",
                "settings": dict(settings),
                "evaluator_attributes": _plain_settings(evaluator),
                "generator": f"{type(evaluator.generator).__module__}."
                f"{type(evaluator.generator).__qualname__}",
                "generator_attributes": _plain_settings(evaluator.generator),
                "spec": dataclasses.asdict(spec),
                "urdf_sha256": hashlib.sha256(evaluator.exo.urdf.encode()).hexdigest(),
            }
        )
        return cls(kind, spec, tuple(settings), config)

    def build(self) -> GaitEvaluator:
        """A fresh evaluator of this physics (on a worker, say).

        Raises:
            LatticeFileError: If the rebuilt evaluator's configuration differs
                (an evaluator changed after construction cannot be rebuilt).
        """
        from prefopt.robots.model import build_exoskeleton

        evaluator = self.evaluator_class(build_exoskeleton(self.spec), **dict(self.settings))
        rebuilt = LatticePhysics.from_evaluator(evaluator).config
        if rebuilt != self.config:
            differ = sorted(
                k for k in {*rebuilt, *self.config} if rebuilt.get(k) != self.config.get(k)
            )
            raise LatticeFileError(
                f"the evaluator cannot be rebuilt from its settings: {differ} differ "
                "(was it changed after construction?)"
            )
        return evaluator


@functools.cache
def _default_physics() -> LatticePhysics:
    """The default exoskeleton's physics (built once per process)."""
    from prefopt.robots.evaluation import GaitEvaluator
    from prefopt.robots.model import build_exoskeleton

    return LatticePhysics.from_evaluator(GaitEvaluator(build_exoskeleton()))


def _grid_config(levels: Sequence[int] | None) -> dict[str, Any]:
    return _canonical(
        {
            "names": GAIT_PARAMETER_NAMES,
            "bounds": GAIT_BOUNDS,
            "steps": GAIT_STEPS,
            "sizes": GAIT_GRID_SIZES,
            "levels": None if levels is None else [int(c) for c in levels],
        }
    )


def key_document(physics: LatticePhysics, levels: Sequence[int] | None = None) -> dict[str, Any]:
    """The canonical document hashed by :func:`lattice_key`."""
    return {"revision": PHYSICS_REVISION, "physics": physics.config, "grid": _grid_config(levels)}


def _digest(document: dict[str, Any]) -> str:
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def lattice_key(physics: LatticePhysics, levels: Sequence[int] | None = None) -> str:
    """The 64-hex-digit key of a lattice of ``physics`` on ``levels`` (None: the whole grid)."""
    return _digest(key_document(physics, levels))


def cache_dir() -> Path:
    """``$PREFOPT_CACHE_DIR`` (made absolute) if set, else the user cache folder of prefopt."""
    env = os.environ.get("PREFOPT_CACHE_DIR")
    if env:
        return Path(env).expanduser().absolute()
    try:
        import platformdirs
    except ImportError:
        return Path.home() / ".cache" / "prefopt"
    return Path(platformdirs.user_cache_dir("prefopt", appauthor=False))


def default_lattice_path(
    physics: LatticePhysics | None = None, levels: Sequence[int] | None = None
) -> Path:
    """Where the lattice of ``physics`` (default exoskeleton if None) on ``levels`` is cached."""
    physics = _default_physics() if physics is None else physics
    key = lattice_key(physics, levels)
    grid = "" if levels is None else "x".join(str(int(c)) for c in levels) + "-"
    return cache_dir() / f"gait-lattice-{grid}{key[:16]}.parquet"


def write_lattice(
    table: pd.DataFrame,
    path: str | Path,
    physics: LatticePhysics,
    levels: Sequence[int] | None,
) -> Path:
    """Write ``table`` with its key to ``path`` through a temporary file (atomic)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    ensure_folder(path.parent)
    document = key_document(physics, levels)
    meta = {
        "key": _digest(document),
        "revision": PHYSICS_REVISION,
        "levels": document["grid"]["levels"],
        "rows": len(table),
        "columns": [str(c) for c in table.columns],
        "document": document,
    }
    arrow = pa.Table.from_pandas(table, preserve_index=False)
    merged = {**(arrow.schema.metadata or {}), METADATA_KEY: json.dumps(meta, sort_keys=True)}
    arrow = arrow.replace_schema_metadata(merged)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        pq.write_table(arrow, tmp)
        os.replace(tmp, path)
    except OSError as err:
        raise InputDataError(f"cannot write the lattice file {str(path)!r}: {err}") from err
    finally:
        tmp.unlink(missing_ok=True)
    return path


def folder_problem(folder: str | Path) -> str | None:
    """Why ``folder`` cannot hold lattice files, or None if it can (nothing is created).

    Checks the folder or, if it does not exist yet, its nearest existing parent:
    it must be a folder that this process may write to.
    """
    folder = Path(folder)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return f"{str(existing)!r} is not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{str(existing)!r} is not writable"
    return None


def ensure_folder(folder: str | Path) -> Path:
    """Create ``folder`` (and its parents) for lattice files.

    Raises:
        InputDataError: If it cannot be created or written to, naming
            ``PREFOPT_CACHE_DIR`` when it is the cache folder.
    """
    folder = Path(folder)
    problem = folder_problem(folder)
    if problem is None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            problem = f"it cannot be created ({err.strerror or err})"
    if problem is not None:
        hint = (
            "; set PREFOPT_CACHE_DIR to a writable folder"
            if folder == cache_dir()
            else ""
        )
        raise InputDataError(f"cannot write lattice files to {str(folder)!r}: {problem}{hint}")
    return folder


def _arrow_error() -> type[Exception]:
    """pyarrow's base exception (``ValueError`` without pyarrow: reading then fails anyway)."""
    try:
        from pyarrow.lib import ArrowException
    except ImportError:
        return ValueError
    return ArrowException


def _stored_metadata(path: Path) -> dict[str, Any] | None:
    import pyarrow.parquet as pq

    raw = (pq.read_schema(path).metadata or {}).get(METADATA_KEY)
    if raw is None:
        return None
    try:
        meta = json.loads(raw)
    except ValueError:
        return None
    return meta if isinstance(meta, dict) else None


def read_lattice(path: str | Path, physics: LatticePhysics) -> pd.DataFrame:
    """Read a lattice file and check that it is the lattice of ``physics``.

    Args:
        path: A file of :func:`write_lattice` (``prefopt gait lattice``).
        physics: The physics it must hold (a subject's evaluator's).

    Returns:
        The table, one row per gait in ``gait`` order.

    Raises:
        InputDataError: If there is no file, or it is not a gait lattice.
        LatticeFileError: If its stored key is missing or is not the key of
            ``physics`` on its levels, or its gaits or columns are not those
            the key and metadata name.
    """
    from prefopt.robots.evaluation import MARGIN_NAMES
    from prefopt.robots.lattice import INDEX_COLUMNS, lattice_indices

    path = Path(path)
    if not path.is_file():
        raise InputDataError(f"no lattice file at {str(path)!r} (write one: prefopt gait lattice)")
    try:
        table = pd.read_parquet(path)
        meta = _stored_metadata(path)
    except (OSError, ValueError, _arrow_error()) as err:  # corrupt, truncated, unreadable
        raise LatticeFileError(
            f"{str(path)!r} cannot be read as a Parquet lattice ({type(err).__name__}: {err}); "
            f"{_HINT}"
        ) from err
    needed = {"gait", *INDEX_COLUMNS, *GAIT_PARAMETER_NAMES, *_PHYSICS_COLUMNS}
    needed |= {f"margin_{name}" for name in MARGIN_NAMES}
    if not {"gait", *INDEX_COLUMNS, "cost_of_transport"} <= set(table.columns) or table.empty:
        raise InputDataError(
            f"{str(path)!r} is not a gait lattice: expected the columns {sorted(needed)}, "
            f"got {list(table.columns)} ({len(table)} rows)"
        )
    if meta is None or not isinstance(meta.get("key"), str):
        raise LatticeFileError(f"{str(path)!r} stores no lattice key; {_HINT}")
    levels = meta.get("levels")
    document = key_document(physics, levels)
    if meta["key"] != _digest(document):
        stored = meta.get("document") or {}
        differ = [k for k in ("revision", "physics", "grid") if stored.get(k) != document[k]]
        raise LatticeFileError(
            f"{str(path)!r} holds the lattice of other physics (key {meta['key'][:16]}, expected "
            f"{_digest(document)[:16]}; differing: {differ or 'unknown'}); {_HINT}"
        )
    expected = lattice_indices(levels)
    gaits = np.ravel_multi_index(tuple(expected.T), GAIT_GRID_SIZES)
    if len(table) != len(gaits) or not np.array_equal(table["gait"].to_numpy(), gaits):
        raise LatticeFileError(
            f"{str(path)!r} holds {len(table)} rows; expected the {len(gaits)} gaits of its "
            f"levels {levels} once each, in order; {_HINT}"
        )
    columns = [str(c) for c in table.columns]
    missing = sorted(needed - set(columns))
    if missing or columns != meta.get("columns"):
        raise LatticeFileError(
            f"{str(path)!r} has the columns {columns}; expected {meta.get('columns')} "
            f"(including {sorted(needed)}; missing {missing}); {_HINT}"
        )
    return table


def cached_lattice(
    physics: LatticePhysics, levels: Sequence[int] | None = None
) -> tuple[Path, pd.DataFrame | None]:
    """The default cache path of ``physics`` and its table, or None if missing or stale.

    A stale, foreign or unreadable file at that path is ignored with a
    :class:`LatticeCacheWarning` (never used silently).
    """
    path = default_lattice_path(physics, levels)
    try:
        present = path.is_file()
    except OSError:  # an unreadable cache folder holds nothing usable
        present = False
    if not present:
        return path, None
    try:
        return path, read_lattice(path, physics)
    except (ValueError, OSError, ImportError) as err:  # InputDataError included
        warnings.warn(
            f"ignoring the cached gait lattice {path}: {err}", LatticeCacheWarning, stacklevel=2
        )
        return path, None
