"""``prefopt gait ...``: evaluate one exoskeleton gait from the command line.

``prefopt.cli`` mounts this sub-application as ``prefopt gait``
(``app.add_typer(gait_app, name="gait")``): ``evaluate`` and ``lattice``.
"""

from __future__ import annotations

import json
import math

import typer
from rich.console import Console
from rich.table import Table

from prefopt.exceptions import PrefoptError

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
    out: str = typer.Option(..., help="Parquet file to write."),
    workers: int = typer.Option(None, help="Local worker processes (default: all cores)."),
    scheduler: str = typer.Option(None, help="Address of a running Dask scheduler."),
    levels: str = typer.Option(
        None, help="A coarse sub-lattice: 6 comma-separated counts, e.g. 3,3,2,2,2,2."
    ),
    block_size: int = typer.Option(1000, help="Gaits per task."),
) -> None:
    """Evaluate every gait of the 162,000-gait grid (metrics, margins) into one Parquet file."""
    from prefopt.robots.lattice import lattice_main

    raise typer.Exit(lattice_main(out, workers, scheduler, levels, block_size))
