r"""Every gait of the exoskeleton study grid, evaluated as Dask tasks, in one Parquet file.

The grid (:data:`~prefopt.robots.gait_parameters.GAIT_GRID_SIZES`, 162,000
gaits) is numbered in C order of its six indices (``gait`` is the flat index).
It is cut into blocks of consecutive gaits; each block is one task
(:func:`evaluate_block`, module level, one thread) that evaluates its gaits
through :meth:`GaitEvaluator.evaluate
<prefopt.robots.evaluation.GaitEvaluator.evaluate>` and returns one row per
gait: the grid indices (``<parameter>_index``), the parameters in physical
units, every metric that :meth:`GaitEvaluation.metrics
<prefopt.robots.evaluation.GaitEvaluation.metrics>` returns, every margin
(``margin_<name>``) and ``feasible``. The client gathers the blocks and writes
one file, sorted by ``gait``, through a temporary name (atomic), with the key
of its physics in the Parquet metadata (:mod:`prefopt.robots.lattice_cache`);
without a file name it goes to the default cache, where
:meth:`ExoskeletonUtility.optimum <prefopt.robots.user.ExoskeletonUtility.optimum>`
finds it.

``levels`` evaluates a coarse sub-lattice instead (``levels[d]`` evenly spread
values of parameter ``d``, as the simulated subject's surrogate uses), for
quick looks and tests. :func:`lattice_optimum` gives a subject's exact
optimum over the gaits of such a file (refused if the file is the lattice of
other physics than the subject's evaluator).
"""

from __future__ import annotations

import json
import os
import time
import uuid
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.robots.gait_parameters import (
    GAIT_GRID_SIZES,
    GAIT_PARAMETER_NAMES,
    GaitParameters,
    grid_values,
    indices_to_normalized,
)
from prefopt.robots.lattice_cache import (
    PHYSICS_REVISION,
    LatticePhysics,
    cached_lattice,
    default_lattice_path,
    ensure_folder,
    read_lattice,
    write_lattice,
)

if TYPE_CHECKING:
    from prefopt.robots.evaluation import GaitEvaluator
    from prefopt.robots.user import ExoskeletonUtility

__all__ = [
    "INDEX_COLUMNS",
    "PHYSICS_REVISION",
    "LatticeReport",
    "cached_optimum",
    "check_levels",
    "evaluate_block",
    "lattice_axes",
    "lattice_indices",
    "lattice_optimum",
    "run_lattice",
    "table_optimum",
]

#: Grid-index columns of a lattice file, in parameter order.
INDEX_COLUMNS = tuple(f"{name}_index" for name in GAIT_PARAMETER_NAMES)
NUM_GAITS = int(np.prod(GAIT_GRID_SIZES))


def lattice_indices(levels: Sequence[int] | None = None) -> np.ndarray:
    """Grid indices of the lattice, ``n x 6`` in C order (``n = 162,000`` for the whole grid).

    Args:
        levels: Values per parameter of a coarse sub-lattice (evenly spread over
            each parameter's grid, ends included); None for the whole grid.

    Raises:
        InputDataError: If ``levels`` is not 6 integers >= 1.
    """
    axes = [np.arange(n) for n in GAIT_GRID_SIZES] if levels is None else lattice_axes(levels)
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=-1)  # n x 6


def check_levels(levels: object, name: str = "levels") -> tuple[int, ...]:
    """``levels`` as 6 integer counts >= 1 (values per parameter of a sub-lattice).

    Raises:
        InputDataError: If ``levels`` is not a sequence of 6 integers >= 1.
    """
    ordered = isinstance(levels, Sequence | np.ndarray) and not isinstance(levels, str | bytes)
    counts: tuple[Any, ...] = tuple(levels) if ordered else ()  # type: ignore[arg-type]
    if len(counts) != 6 or any(
        isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 1 for c in counts
    ):
        raise InputDataError(f"Expected 6 integer {name} >= 1, got {levels!r}.")
    return tuple(int(c) for c in counts)


def lattice_axes(levels: Sequence[int]) -> list[np.ndarray]:
    """Grid indices of each parameter in a sub-lattice: ``levels[d]`` evenly spread, ends included.

    Raises:
        InputDataError: If ``levels`` is not 6 integers >= 1.
    """
    return [
        np.unique(np.round(np.linspace(0, n - 1, min(c, n))).astype(int))
        for n, c in zip(GAIT_GRID_SIZES, check_levels(levels), strict=True)
    ]


#: One evaluator per physics and process, reused by every block (keyed by configuration).
_EVALUATORS: dict[str, GaitEvaluator] = {}


def _evaluator(physics: LatticePhysics | None = None) -> GaitEvaluator:
    """The evaluator of ``physics`` (the default exoskeleton's if None) in this process."""
    physics = LatticePhysics.from_evaluator() if physics is None else physics
    name = json.dumps(physics.config, sort_keys=True)
    if name not in _EVALUATORS:
        _EVALUATORS[name] = physics.build()
    return _EVALUATORS[name]


def evaluate_block(indices: np.ndarray, physics: LatticePhysics | None = None) -> pd.DataFrame:
    """Evaluate the gaits of a block of grid indices (a Dask task).

    Args:
        indices: ``k x 6`` integer grid indices.
        physics: The evaluator to use (rebuilt once per process); None: the
            default exoskeleton's.

    Returns:
        One row per gait: ``gait``, the index and parameter columns, the
        metrics, ``margin_<name>`` and ``feasible``.

    Raises:
        InputDataError: If ``indices`` is not ``k x 6`` integers on the grid.
    """
    torch.set_num_threads(1)
    k = torch.as_tensor(np.asarray(indices))
    if k.dim() != 2 or k.shape[-1] != 6 or k.is_floating_point():
        raise InputDataError(f"Expected integer grid indices `k x 6`, got {tuple(k.shape)}.")
    indices_to_normalized(k)  # checks that they are on the grid
    values = grid_values(k)  # k x 6
    evaluator = _evaluator(physics)
    rows = []
    for idx, x in zip(k.tolist(), values, strict=True):
        result = evaluator.evaluate(GaitParameters.from_tensor(x))
        row: dict[str, object] = {"gait": int(np.ravel_multi_index(idx, GAIT_GRID_SIZES))}
        row.update(zip(INDEX_COLUMNS, idx, strict=True))
        row.update(zip(GAIT_PARAMETER_NAMES, x.tolist(), strict=True))
        row.update(result.metrics())
        row.update({f"margin_{name}": value for name, value in result.margins.items()})
        row["feasible"] = bool(result.feasible)
        rows.append(row)
    return pd.DataFrame(rows)


@dataclass
class LatticeReport:
    """What :func:`run_lattice` did.

    Attributes:
        path: The Parquet file written.
        gaits: Gaits evaluated.
        blocks: Tasks.
        elapsed: Wall-clock seconds.
        compute: Seconds spent inside the tasks, summed over workers.
        workers: Workers of the cluster.
    """

    path: Path
    gaits: int
    blocks: int
    elapsed: float
    compute: float
    workers: int

    @property
    def gaits_per_second_per_worker(self) -> float:
        """Throughput of one worker: gaits over its compute seconds."""
        return self.gaits / self.compute if self.compute > 0 else float("nan")


def _timed_block(
    indices: np.ndarray, physics: LatticePhysics | None = None
) -> tuple[pd.DataFrame, float]:
    start = time.perf_counter()
    frame = evaluate_block(indices, physics)
    return frame, time.perf_counter() - start


def run_lattice(
    out: str | Path | None = None,
    *,
    levels: Sequence[int] | None = None,
    evaluator: GaitEvaluator | None = None,
    block_size: int = 1000,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    progress: Callable[[int, int], None] | None = None,
) -> LatticeReport:
    """Evaluate every gait of the lattice on a Dask cluster into one Parquet file.

    The same physics and levels give the same file: the rows do not depend on
    the blocks or the workers, and the metadata holds no time or host.

    Args:
        out: The Parquet file to write (folders are created); None: the
            default cache (:func:`~prefopt.robots.lattice_cache.default_lattice_path`).
        levels: A coarse sub-lattice (see :func:`lattice_indices`); None: the whole grid.
        evaluator: Whose physics to evaluate (rebuilt on every worker from its
            settings); None: the default exoskeleton's.
        block_size: Gaits per task.
        workers: Local worker processes (default: the machine's cores).
        scheduler: Address of an existing scheduler.
        client: An existing ``distributed.Client`` (not closed).
        progress: Called as ``progress(blocks_done, blocks)``.

    Returns:
        The :class:`LatticeReport`.

    Raises:
        InputDataError: On bad ``levels``, ``block_size < 1`` or ``workers < 1``,
            or a folder of ``out`` that cannot be written.
        LatticeFileError: If ``evaluator`` cannot be rebuilt from its settings.
        ImportError: Without ``distributed`` (the ``sweep`` extra).
    """
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as err:
        raise ImportError(
            "the gait lattice runs on dask.distributed: pip install prefopt-hf[sweep]"
        ) from err

    if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
        raise InputDataError(f"block_size must be an integer >= 1, got {block_size!r}")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise InputDataError(f"workers must be an integer >= 1, got {workers!r}")
    indices = lattice_indices(levels)
    physics = LatticePhysics.from_evaluator(evaluator)
    _evaluator(physics)  # fails here, not on every worker, if it cannot be rebuilt
    blocks = [indices[i : i + block_size] for i in range(0, len(indices), block_size)]
    out = default_lattice_path(physics, levels) if out is None else Path(out)
    ensure_folder(out.parent)  # before any worker starts
    start = time.perf_counter()
    with ExitStack() as stack:
        if client is None and scheduler is not None:
            client = stack.enter_context(Client(scheduler))
        elif client is None:
            cluster = LocalCluster(
                n_workers=workers or os.cpu_count() or 1,
                processes=True,
                threads_per_worker=1,
                dashboard_address=None,
            )
            stack.enter_context(cluster)
            client = stack.enter_context(Client(cluster))
        token = uuid.uuid4().hex[:8]
        futures = client.map(
            _timed_block,
            blocks,
            physics=physics,
            key=[f"prefopt-lattice-{i}-{token}" for i in range(len(blocks))],
            pure=False,
            retries=2,  # a block lost with its worker is computed again elsewhere
        )
        frames, compute = [], 0.0
        for done, future in enumerate(as_completed(futures), 1):
            frame, seconds = future.result()
            frames.append(frame)
            compute += seconds
            future.release()
            if progress is not None:
                progress(done, len(blocks))
        num_workers = len(client.scheduler_info()["workers"])
    table = pd.concat(frames, ignore_index=True).sort_values("gait", ignore_index=True)
    write_lattice(table, out, physics, levels)
    return LatticeReport(
        out, len(table), len(blocks), time.perf_counter() - start, compute, num_workers
    )


class _LatticeGait:
    """A lattice row seen as an evaluation: ``cot``, ``margins``, ``feasible``, ``metrics()``."""

    def __init__(self, row: dict[str, object], metric_names: list[str]) -> None:
        self.cot = float(row["cost_of_transport"])  # type: ignore[arg-type]
        self.margins = {
            k.removeprefix("margin_"): float(v)  # type: ignore[arg-type]
            for k, v in row.items()
            if k.startswith("margin_")
        }
        self.feasible = bool(row["feasible"])
        self._metrics = {k: float(row[k]) for k in metric_names}  # type: ignore[arg-type]

    def metrics(self) -> dict[str, float]:
        return dict(self._metrics)


def _exact_utility(
    utility: ExoskeletonUtility, key: tuple[int, ...], row: dict[str, object], metrics: list[str]
) -> float:
    """The subject's own utility of one lattice row (nothing simulated, no cache touched)."""
    try:
        return utility.utility_of(key, _LatticeGait(row, metrics))
    except (KeyError, AttributeError) as err:  # the file predates the utility's terms
        raise InputDataError(
            f"the lattice file lacks what the subject's utility reads ({err!r}); "
            "write it again with prefopt gait lattice"
        ) from err


def _screen(utility: ExoskeletonUtility, table: pd.DataFrame) -> np.ndarray:
    """Every row's utility at once (:meth:`ExoskeletonUtility.physics_terms`)."""
    from prefopt.robots.user import MARGIN_SCALES

    margins = {name: table[f"margin_{name}"].to_numpy() for name in MARGIN_SCALES}
    physics = utility.physics_terms(
        table["cost_of_transport"].to_numpy(), table["collision_energy"].to_numpy(), margins
    )
    k = torch.as_tensor(table[list(INDEX_COLUMNS)].to_numpy(copy=True))
    return utility.preference(indices_to_normalized(k)).numpy() + physics


def lattice_optimum(
    utility: ExoskeletonUtility, path: str | Path, *, exhaustive: bool = False, top_k: int = 64
) -> tuple[Tensor, float, str]:
    """A subject's exact optimum over the gaits of a lattice file.

    The file must be the lattice of the subject's physics (its evaluator: the
    stored key is checked, :func:`~prefopt.robots.lattice_cache.read_lattice`);
    then :func:`table_optimum`.

    Args:
        utility: The simulated subject.
        path: A file written by :func:`run_lattice`.
        exhaustive: Score every row by the subject (no vectorized screening).
        top_k: Rows re-scored by the subject after the screening.

    Returns:
        ``(x_star, u_star, source)``: the ``6`` normalized grid point, its
        utility and a description of the file used (``"lattice <path> (exact
        best of ...)"``: the whole grid or how many of its gaits).

    Raises:
        InputDataError: If the file is missing or lacks the lattice columns.
        LatticeFileError: If it is the lattice of other physics (key), or its
            gaits or columns are not those its metadata names.
    """
    path = Path(path)
    table = read_lattice(path, LatticePhysics.from_evaluator(utility.evaluator))
    x_star, u_star = table_optimum(utility, table, exhaustive=exhaustive, top_k=top_k)
    return x_star, u_star, _source(path, len(table))


def _source(path: Path, rows: int) -> str:
    whole = "the whole grid" if rows == NUM_GAITS else f"{rows} of {NUM_GAITS} gaits"
    return f"lattice {path} (exact best of {whole})"


def table_optimum(
    utility: ExoskeletonUtility,
    table: pd.DataFrame,
    *,
    exhaustive: bool = False,
    top_k: int = 64,
) -> tuple[Tensor, float]:
    """A subject's best gait among the rows of a lattice table.

    The subject's own utility scores the gaits from the table's metrics and
    margins (nothing is re-simulated): the table holds physics only, and the
    subject's preference and weights apply to it, so one table serves every
    subject of the same physics. With the whole grid this is the exact global
    optimum on the study grid. All rows are first scored at once by the
    utility's vectorized formula (:meth:`ExoskeletonUtility.physics_terms`),
    then the ``top_k`` best are scored one by one by the subject itself; if the
    two disagree there (the utility has changed), every row is scored by the
    subject.

    Args:
        utility: The simulated subject.
        table: ``n`` rows of a lattice file (one per gait).
        exhaustive: Score every row by the subject (no vectorized screening).
        top_k: Rows re-scored by the subject after the screening.

    Returns:
        ``(x_star, u_star)``: the ``6`` normalized grid point and its utility.

    Raises:
        InputDataError: If the table lacks the lattice columns, repeats a gait
            or lacks what the subject's utility reads.
    """
    needed = {"gait", *INDEX_COLUMNS, "cost_of_transport", "margin_zmp", "feasible"}
    if not needed <= set(table.columns) or table.empty:
        raise InputDataError(
            f"not a gait lattice: expected the columns {sorted(needed)}, "
            f"got {list(table.columns)} ({len(table)} rows)"
        )
    if table["gait"].duplicated().any():
        raise InputDataError("the lattice repeats gaits; expected each grid gait once")
    skip = {"gait", "feasible", *INDEX_COLUMNS, *GAIT_PARAMETER_NAMES}
    metrics = [c for c in table.columns if c not in skip and not c.startswith("margin_")]
    rows = np.arange(len(table))
    screened: np.ndarray | None = None
    if not exhaustive:
        try:
            screened = _screen(utility, table)
        except KeyError:  # a margin the file lacks: let the subject score every row
            screened = None
        if screened is not None:
            rows = np.argsort(-screened, kind="stable")[:top_k]
    keys = table[list(INDEX_COLUMNS)].to_numpy(copy=True)
    records = table.iloc[rows].to_dict("records")
    exact = np.array(
        [
            _exact_utility(utility, tuple(int(v) for v in keys[i]), rec, metrics)
            for i, rec in zip(rows, records, strict=True)
        ]
    )
    if screened is not None and not np.allclose(exact, screened[rows], rtol=1e-9, atol=1e-9):
        return table_optimum(utility, table, exhaustive=True)
    best = int(rows[int(np.argmax(exact))])
    x_star = indices_to_normalized(torch.as_tensor(keys[best]))
    return x_star, float(exact.max())


def cached_optimum(
    utility: ExoskeletonUtility,
    *,
    levels: Sequence[int] | None = None,
    compute: bool = False,
    workers: int | None = None,
) -> tuple[Tensor, float, str] | None:
    """A subject's exact optimum from the default lattice cache of its physics.

    Args:
        utility: The simulated subject (its evaluator's physics names the file).
        levels: The sub-lattice (None: the whole grid).
        compute: Evaluate and cache the lattice when it is missing or stale
            (:func:`run_lattice` on ``workers`` local processes).
        workers: Local worker processes for ``compute``.

    Returns:
        ``(x_star, u_star, source)`` as :func:`lattice_optimum`, or None when
        there is no valid cached lattice and ``compute`` is False.
    """
    physics = LatticePhysics.from_evaluator(utility.evaluator)
    path, table = cached_lattice(physics, levels)
    if table is None:
        if not compute:
            return None
        run_lattice(path, levels=levels, evaluator=utility.evaluator, workers=workers)
        table = read_lattice(path, physics)
    x_star, u_star = table_optimum(utility, table)
    return x_star, u_star, _source(path, len(table))
