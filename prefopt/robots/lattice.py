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
one file, sorted by ``gait``, through a temporary name (atomic).

``levels`` evaluates a coarse sub-lattice instead (``levels[d]`` evenly spread
values of parameter ``d``, as the simulated subject's surrogate uses), for
quick looks and tests. :func:`lattice_optimum` gives a subject's exact
optimum over the gaits of such a file.
"""

from __future__ import annotations

import functools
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

if TYPE_CHECKING:
    from prefopt.robots.evaluation import GaitEvaluator
    from prefopt.robots.user import ExoskeletonUtility

__all__ = [
    "INDEX_COLUMNS",
    "LatticeReport",
    "evaluate_block",
    "lattice_indices",
    "lattice_optimum",
    "run_lattice",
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
    if levels is None:
        axes = [np.arange(n) for n in GAIT_GRID_SIZES]
    else:
        levels = tuple(levels)
        if len(levels) != 6 or any(
            isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 1 for c in levels
        ):
            raise InputDataError(f"Expected 6 integer levels >= 1, got {levels}.")
        axes = [
            np.unique(np.round(np.linspace(0, n - 1, min(int(c), n))).astype(int))
            for n, c in zip(GAIT_GRID_SIZES, levels, strict=True)
        ]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=-1)  # n x 6


@functools.cache
def _evaluator() -> GaitEvaluator:
    """One evaluator of the default exoskeleton per process (reused by every block)."""
    from prefopt.robots.evaluation import GaitEvaluator
    from prefopt.robots.model import build_exoskeleton

    return GaitEvaluator(build_exoskeleton())


def evaluate_block(indices: np.ndarray) -> pd.DataFrame:
    """Evaluate the gaits of a block of grid indices (a Dask task).

    Args:
        indices: ``k x 6`` integer grid indices.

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
    evaluator = _evaluator()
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


def _timed_block(indices: np.ndarray) -> tuple[pd.DataFrame, float]:
    start = time.perf_counter()
    frame = evaluate_block(indices)
    return frame, time.perf_counter() - start


def run_lattice(
    out: str | Path,
    *,
    levels: Sequence[int] | None = None,
    block_size: int = 1000,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    progress: Callable[[int, int], None] | None = None,
) -> LatticeReport:
    """Evaluate every gait of the lattice on a Dask cluster into one Parquet file.

    Args:
        out: The Parquet file to write (folders are created).
        levels: A coarse sub-lattice (see :func:`lattice_indices`); None: the whole grid.
        block_size: Gaits per task.
        workers: Local worker processes (default: the machine's cores).
        scheduler: Address of an existing scheduler.
        client: An existing ``distributed.Client`` (not closed).
        progress: Called as ``progress(blocks_done, blocks)``.

    Returns:
        The :class:`LatticeReport`.

    Raises:
        InputDataError: On bad ``levels``, ``block_size < 1`` or ``workers < 1``.
    """
    from distributed import Client, LocalCluster, as_completed

    if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
        raise InputDataError(f"block_size must be an integer >= 1, got {block_size!r}")
    if workers is not None and workers < 1:
        raise InputDataError(f"workers must be >= 1, got {workers}")
    indices = lattice_indices(levels)
    blocks = [indices[i : i + block_size] for i in range(0, len(indices), block_size)]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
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
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex}.tmp")
    table.to_parquet(tmp, index=False)
    os.replace(tmp, out)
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
    """The subject's own utility of one lattice row (its caches are left as they were)."""
    cache, physics = utility._cache, utility._physics_cache
    injected, known = key not in cache, key in physics
    if injected:
        cache[key] = _LatticeGait(row, metrics)  # type: ignore[assignment]
    try:
        return utility._exact(key)
    except (KeyError, AttributeError) as err:  # the file predates the utility's terms
        raise InputDataError(
            f"the lattice file lacks what the subject's utility reads ({err!r}); "
            "write it again with prefopt gait lattice"
        ) from err
    finally:
        if injected:
            cache.pop(key, None)
            if not known:
                physics.pop(key, None)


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

    The subject's own utility scores the gaits from the file's metrics and
    margins (nothing is re-simulated); with the whole grid in the file this is
    the exact global optimum on the study grid. All rows are first scored at
    once by the utility's formula, then the ``top_k`` best are scored one by
    one by the subject itself; if the two disagree there (the utility has
    changed), every row is scored by the subject.

    Args:
        utility: The simulated subject.
        path: A file written by :func:`run_lattice`.
        exhaustive: Score every row by the subject (no vectorized screening).
        top_k: Rows re-scored by the subject after the screening.

    Returns:
        ``(x_star, u_star, source)``: the ``6`` normalized grid point, its
        utility and a description of the file used (complete grid or not).

    Raises:
        InputDataError: If the file is missing, lacks the lattice columns or
            repeats a gait.
    """
    path = Path(path)
    if not path.is_file():
        raise InputDataError(f"no lattice file at {str(path)!r} (write one: prefopt gait lattice)")
    table = pd.read_parquet(path)
    needed = {"gait", *INDEX_COLUMNS, "cost_of_transport", "margin_zmp", "feasible"}
    if not needed <= set(table.columns) or table.empty:
        raise InputDataError(
            f"{str(path)!r} is not a gait lattice: expected the columns {sorted(needed)}, "
            f"got {list(table.columns)} ({len(table)} rows)"
        )
    if table["gait"].duplicated().any():
        raise InputDataError(f"{str(path)!r} repeats gaits; expected each grid gait once")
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
        return lattice_optimum(utility, path, exhaustive=True)
    best = int(rows[int(np.argmax(exact))])
    whole = "the whole grid" if len(table) == NUM_GAITS else f"{len(table)} of {NUM_GAITS} gaits"
    source = f"lattice {path} ({whole})"
    x_star = indices_to_normalized(torch.as_tensor(keys[best]))
    return x_star, float(exact.max()), source


def lattice_main(
    out: str,
    workers: int | None,
    scheduler: str | None,
    levels: str | None,
    block_size: int,
) -> int:
    """``prefopt gait lattice``: run, print the throughput; return the exit code.

    Returns:
        0 when written, 2 on bad options (nothing is started).
    """
    from rich.console import Console
    from rich.progress import Progress

    console = Console()
    try:
        if workers is not None and scheduler is not None:
            raise InputDataError("give --workers or --scheduler, not both")
        counts = None
        if levels is not None:
            try:
                counts = [int(v) for v in levels.split(",")]
            except ValueError as err:
                raise InputDataError(f"--levels must be 6 integers, got {levels!r}") from err
        lattice_indices(counts)  # checked before anything starts
        with Progress(console=console) as bar:
            job = bar.add_task("gait blocks", total=None)
            report = run_lattice(
                out,
                levels=counts,
                block_size=block_size,
                workers=workers,
                scheduler=scheduler,
                progress=lambda done, total: bar.update(job, completed=done, total=total),
            )
    except (InputDataError, OSError) as err:
        console.print(f"[red]error:[/red] {err}")
        return 2
    console.print(
        f"wrote {report.path}: {report.gaits} gaits in {report.blocks} blocks, "
        f"{report.elapsed:.1f} s on {report.workers} workers "
        f"({report.gaits_per_second_per_worker:.0f} gaits/s per worker)"
    )
    return 0
