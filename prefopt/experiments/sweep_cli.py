r"""``prefopt sweep SPEC.toml --out DIR [--workers N | --scheduler ADDR]``.

Exit codes: 0 when every task has its output, 1 when some failed (they are
named, and listed in ``DIR/failures.csv``), 2 for a bad spec or bad options
(nothing is started).
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console

from prefopt.exceptions import PrefoptError

__all__ = ["sweep_main"]


def sweep_main(
    spec: Path,
    out: Path,
    workers: int | None,
    scheduler: str | None,
    retries: int,
    console: Console,
) -> int:
    """Check the spec, run the sweep, print the summary; return the exit code.

    Args:
        spec: The ``SPEC.toml`` path.
        out: The output folder.
        workers: Local worker processes (None: all cores).
        scheduler: A scheduler address (None: a local cluster).
        retries: Dask retries per task.
        console: Where to print.

    Returns:
        0 (all done), 1 (some tasks failed) or 2 (bad input).
    """
    from prefopt.experiments.sweep import run_sweep
    from prefopt.experiments.sweep_spec import load_spec

    if workers is not None and scheduler is not None:
        console.print("[red]error:[/red] give --workers or --scheduler, not both")
        return 2
    try:
        checked = load_spec(spec)
        report = run_sweep(checked, out, workers=workers, scheduler=scheduler, retries=retries)
    except PrefoptError as err:
        console.print(f"[red]error:[/red] {err}")
        return 2
    except OSError as err:  # no scheduler at that address
        console.print(f"[red]error:[/red] cannot reach the Dask scheduler {scheduler!r}: {err}")
        return 2
    console.print((Path(out) / "summary.txt").read_text())
    if report.failed:
        console.print(f"[red]{len(report.failed)} of {report.total} tasks failed:[/red]")
        for row in report.failed:
            console.print(f"  {row['configuration']} runs {row['run_range']}: {row['error']}")
        console.print(f"[red]see {Path(out) / 'failures.csv'}; rerun the command to retry them")
        return 1
    console.print(f"[green]wrote {out}")
    return 0
