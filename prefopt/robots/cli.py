"""``prefopt gait ...``: evaluate one exoskeleton gait from the command line.

``prefopt.cli`` mounts this sub-application as ``prefopt gait``
(``app.add_typer(gait_app, name="gait")``): ``evaluate`` and ``lattice``
(``--where`` for the default cache path of the lattice).
"""

from __future__ import annotations

import json
import math

import typer
from rich.console import Console
from rich.table import Table

from prefopt.exceptions import InputDataError, PrefoptError

__all__ = ["gait_app"]

gait_app = typer.Typer(
    help="Exoskeleton gaits: evaluate cost of transport and feasibility margins.",
    no_args_is_help=True,
)


@gait_app.callback()
def _gait() -> None:
    """Exoskeleton gaits: evaluate cost of transport and feasibility margins."""


_NOMINAL = {
    "step_length": 0.1297,
    "step_duration": 1.0165,
    "step_width": 0.28,
    "max_foot_clearance": 0.07,
    "pelvis_roll": 7.0,
    "pelvis_pitch": 12.0,
}


@gait_app.command("evaluate")
def evaluate(
    step_length: float = typer.Option(_NOMINAL["step_length"], help="m, [0.08, 0.18]"),
    step_duration: float = typer.Option(
        _NOMINAL["step_duration"], help="s, [0.85, 1.15]"
    ),
    step_width: float = typer.Option(_NOMINAL["step_width"], help="m, [0.25, 0.30]"),
    max_foot_clearance: float = typer.Option(
        _NOMINAL["max_foot_clearance"], help="m, [0.065, 0.075]"
    ),
    pelvis_roll: float = typer.Option(_NOMINAL["pelvis_roll"], help="deg, [5, 10]"),
    pelvis_pitch: float = typer.Option(_NOMINAL["pelvis_pitch"], help="deg, [10, 15]"),
    height: float = typer.Option(1.75, help="Wearer height (m)."),
    body_mass: float = typer.Option(70.0, help="Wearer mass (kg)."),
    device_mass: float = typer.Option(70.0, help="Exoskeleton mass (kg)."),
    push_off: float = typer.Option(
        0.5, help="Share of the CoM redirection pushed off before heel strike, [0, 1]."
    ),
    positive_efficiency: float = typer.Option(1.0, help="Efficiency of positive work."),
    negative_efficiency: float = typer.Option(1.0, help="Efficiency of negative work."),
    regeneration: float = typer.Option(
        0.0, help="Share of negative work recovered (0: none)."
    ),
    as_json: bool = typer.Option(
        False, "--json", help="Print JSON instead of a table."
    ),
) -> None:
    """Generate one gait, run inverse dynamics and print its metrics and margins.

    The metrics hold the cost of transport and each of its terms (positive and
    negative joint work, push-off work, heel-strike collision energy, J per step).
    """
    from prefopt.robots import (
        ExoskeletonSpec,
        GaitEvaluator,
        GaitParameters,
        build_exoskeleton,
    )

    try:
        params = GaitParameters(
            step_length, step_duration, step_width,
            max_foot_clearance, pelvis_roll, pelvis_pitch,
        )  # fmt: skip
        spec = ExoskeletonSpec(
            height=height, body_mass=body_mass, device_mass=device_mass
        )
        evaluator = GaitEvaluator(
            build_exoskeleton(spec),
            push_off=push_off,
            positive_efficiency=positive_efficiency,
            negative_efficiency=negative_efficiency,
            regeneration=regeneration,
        )
    except PrefoptError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    result = evaluator.evaluate(params)
    metrics = result.metrics()
    if as_json:
        payload = {
            "parameters": dict(zip(_NOMINAL, params.to_tensor().tolist(), strict=True)),
            "metrics": _finite(metrics),
            "margins": _finite(result.margins),
            "feasible": result.feasible,
        }
        typer.echo(json.dumps(payload, indent=2, allow_nan=False))
        return
    console = Console()
    table = Table(title="Gait evaluation")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_column("ok", justify="center")
    for name, value in metrics.items():
        table.add_row(name, f"{value:.4g}", "")
    for name, value in result.margins.items():
        table.add_row(f"margin: {name}", f"{value:.4g}", "yes" if value >= 0 else "NO")
    table.add_row("feasible", str(result.feasible), "yes" if result.feasible else "NO")
    console.print(table)


def _finite(values: dict[str, float]) -> dict[str, float | str]:
    """Non-finite floats as strings, so the output is strict JSON."""
    return {k: v if math.isfinite(v) else str(v) for k, v in values.items()}


@gait_app.command("lattice")
def lattice(
    out: str = typer.Option(
        None, help="Parquet file to write (default: the lattice cache, see --where)."
    ),
    workers: int = typer.Option(None, help="Local worker processes (default: all cores)."),
    scheduler: str = typer.Option(None, help="Address of a running Dask scheduler."),
    levels: str = typer.Option(
        None, help="A coarse sub-lattice: 6 comma-separated counts, e.g. 3,3,2,2,2,2."
    ),
    block_size: int = typer.Option(1000, help="Gaits per task."),
    where: bool = typer.Option(
        False,
        "--where",
        help="Print the default cache path of the lattice and whether it is there; run nothing.",
    ),
) -> None:
    """Evaluate every gait of the 162,000-gait grid (metrics, margins) into one Parquet file.

    Without --out the file goes to the lattice cache ($PREFOPT_CACHE_DIR, else
    the user cache folder), named by the key of the physics, where the
    simulated subject's optimum() finds it.
    """
    raise typer.Exit(lattice_main(out, workers, scheduler, levels, block_size, where))


def _parse_levels(levels: str | None) -> list[int] | None:
    from prefopt.robots.lattice import lattice_indices

    if levels is None:
        return None
    try:
        counts = [int(v) for v in levels.split(",")]
    except ValueError as err:
        raise InputDataError(f"--levels must be 6 integers, got {levels!r}") from err
    lattice_indices(counts)  # checked before anything starts
    return counts


def lattice_main(
    out: str | None,
    workers: int | None,
    scheduler: str | None,
    levels: str | None,
    block_size: int,
    where: bool = False,
) -> int:
    """``prefopt gait lattice``: run, print the path and throughput; return the exit code.

    Without ``out`` the lattice of the default exoskeleton goes to the default
    cache; ``where`` prints that path and whether a valid lattice is there,
    and runs nothing.

    Returns:
        0 when written (or with ``where``), 2 on bad options (nothing is started).
    """
    import warnings

    from rich.markup import escape
    from rich.progress import Progress

    from prefopt.robots.lattice import PHYSICS_REVISION, run_lattice
    from prefopt.robots.lattice_cache import (
        LatticeCacheWarning,
        LatticePhysics,
        cached_lattice,
        folder_problem,
    )

    console = Console()
    try:
        counts = _parse_levels(levels)
        if where:
            if out is not None:
                raise InputDataError("--where prints the default cache path; drop --out")
            physics = LatticePhysics.from_evaluator()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", LatticeCacheWarning)
                path, table = cached_lattice(physics, counts)
            if table is not None:
                state = f"exists ({len(table)} gaits, physics revision {PHYSICS_REVISION})"
            elif path.is_file():
                state = "exists but is not used: " + "; ".join(str(w.message) for w in caught)
            elif (problem := folder_problem(path.parent)) is not None:
                state = (
                    f"does not exist, and the cache folder cannot hold it ({problem}): "
                    "set PREFOPT_CACHE_DIR to a writable folder"
                )
            else:
                flag = "" if levels is None else f" --levels {levels}"
                state = f"does not exist (write it: prefopt gait lattice{flag})"
            console.print(str(path), soft_wrap=True, markup=False)
            console.print(state, soft_wrap=True, markup=False)
            return 0
        if workers is not None and scheduler is not None:
            raise InputDataError("give --workers or --scheduler, not both")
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
        Console(stderr=True).print(f"[red]error:[/red] {escape(str(err))}", soft_wrap=True)
        return 2
    console.print(
        f"wrote {report.path}: {report.gaits} gaits in {report.blocks} blocks, "
        f"{report.elapsed:.1f} s on {report.workers} workers "
        f"({report.gaits_per_second_per_worker:.0f} gaits/s per worker)",
        soft_wrap=True,
        markup=False,
    )
    return 0
