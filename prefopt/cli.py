r"""The ``prefopt`` command: ``demo``, ``study NAME``, ``gait evaluate``.

Heavy imports happen inside the commands so that ``prefopt --help`` is instant.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import typer
from rich.console import Console

app = typer.Typer(
    help="prefopt: preference learning (DPS, CoSpar, LineCoSpar) and exoskeleton gaits.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()

PREFERENCE_STUDIES = ("cospar-2d", "compass-gait", "linecospar-hartmann", "exo-polynomials")
RL_STUDIES = tuple(
    f"{method}-{env}"
    for method in ("dps", "epmc", "psrl")
    for env in ("riverswim", "random-mdp", "mountain-car")
)
ALL_STUDIES = (*PREFERENCE_STUDIES, *RL_STUDIES, "dps-bandit")


@contextmanager
def _progress(label: str) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar fed by ``callback(done, total)``."""
    from rich.progress import BarColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        f"[bold]{label}",
        BarColumn(),
        "{task.completed}/{task.total}",
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield update


def _threads() -> None:
    import torch

    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)  # small problems: oversubscription makes them slower


@app.command()
def demo(
    out: Path = typer.Option(Path("prefopt-out/demo"), help="Output folder."),
    trials: int = typer.Option(30, help="Gait trials in the simulated session."),
    seed: int = typer.Option(0, help="Seed of the session and the subject."),
) -> None:
    """A simulated exoskeleton gait-tuning session (LineCoSpar, n = 1, b = 1, coactive)."""
    _threads()
    try:
        from prefopt.experiments.demo import run_exoskeleton_demo
    except ImportError as err:  # the robots extra is missing
        console.print(f"[yellow]exoskeleton demo unavailable ({err}); running the GP demo")
        from prefopt.experiments.demo import run_gp_demo

        console.print(run_gp_demo(out, seed=seed))
        return
    with _progress("gait trials") as update:
        summary = run_exoskeleton_demo(out, trials=trials, seed=seed, progress=update)
    console.print(summary)


@app.command("demo-gp")
def demo_gp(
    out: Path = typer.Option(Path("prefopt-out/demo-gp"), help="Output folder."),
    seed: int = typer.Option(0, help="Seed."),
) -> None:
    """Fit a PreferenceGP to noisy simulated preferences on Branin; plot the posterior."""
    _threads()
    from prefopt.experiments.demo import run_gp_demo

    console.print(run_gp_demo(out, seed=seed))


@app.command()
def study(
    name: str = typer.Argument(..., help=f"One of: {', '.join(ALL_STUDIES)}."),
    out: Path = typer.Option(None, help="Output folder (default prefopt-out/NAME)."),
    runs: int = typer.Option(None, help="Independent runs (default: the study's)."),
    trials: int = typer.Option(None, help="Trials per run (preference studies)."),
    iterations: int = typer.Option(200, help="Iterations per run (RL and bandit studies)."),
    variant: str = typer.Option(
        None,
        help="cospar-2d: n2_b0 ... n1_b1_coactive or 'all'; linecospar-hartmann: n1_b1 | n3_b0.",
    ),
    function: str = typer.Option("h6", help="linecospar-hartmann: h3 | h6."),
    coactive: bool = typer.Option(
        True, help="With coactive feedback (linecospar-hartmann, exo-polynomials)."
    ),
    credit: str = typer.Option(
        "blr", help="DPS credit model: blr | logistic | gpr | gp-preference."
    ),
    noise: str = typer.Option(
        "logistic:1", help="Simulated noise: logistic:SLOPE | linear:SLOPE | deterministic."
    ),
    method: str = typer.Option(None, help="RL method: dps | epmc | psrl (default from NAME)."),
    seed: int = typer.Option(0, help="Seed of the whole study."),
    redraws: int = typer.Option(
        0, help="linecospar-hartmann: Thompson redraws of repeated actions (POLAR: 50)."
    ),
    reference_numerics: bool = typer.Option(
        False,
        help="cospar-2d: reproduce the reference code's silent MAP failure (not a fix).",
    ),
) -> None:
    """Run a named study; writes results.csv, a plot and summary.txt to the output folder."""
    _threads()
    from prefopt.exceptions import PrefoptError

    try:
        _study(
            name,
            out,
            runs,
            trials,
            iterations,
            variant,
            function,
            coactive,
            credit,
            noise,
            method,
            seed,
            redraws,
            reference_numerics,
        )
    except PrefoptError as err:
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from err


def _study(
    name: str,
    out: Path | None,
    runs: int | None,
    trials: int | None,
    iterations: int,
    variant: str | None,
    function: str,
    coactive: bool,
    credit: str,
    noise: str,
    method: str | None,
    seed: int,
    redraws: int = 0,
    reference_numerics: bool = False,
) -> None:
    from prefopt.exceptions import InputDataError

    if name not in ALL_STUDIES:
        raise InputDataError(f"unknown study {name!r}; expected one of {', '.join(ALL_STUDIES)}")
    out = out or Path("prefopt-out") / name
    options: dict[str, object] = {"seed": seed, "out": out}
    if runs is not None:
        options["runs"] = runs
    if name in PREFERENCE_STUDIES:
        from prefopt.experiments.studies import run_study

        if trials is not None:
            options["trials"] = trials
        if name == "cospar-2d":
            options["variant"] = variant or "n1_b1_coactive"
            options["reference_numerics"] = reference_numerics
        if name == "linecospar-hartmann":
            options.update(
                function=function,
                variant=variant or "n1_b1",
                coactive=coactive,
                max_redraws=redraws,
            )
        if name == "exo-polynomials":
            options["coactive"] = coactive
        with _progress(name) as update:
            result = run_study(name, progress=update, **options)
        console.print(result.summary)
    elif name == "dps-bandit":
        from prefopt.rl.bandit_study import run_bandit_study

        res = run_bandit_study(
            credit=credit,
            noise=noise,
            runs=runs or 100,
            iterations=iterations,
            out_dir=out,
            seed=seed,
        )
        console.print(getattr(res, "summary", res))
    else:
        from prefopt.rl.study import STUDIES, run_rl_study

        spec = STUDIES[name]
        run_rl_study(
            env=spec["env"],
            credit=credit,
            noise=noise,
            runs=runs or 20,
            iterations=iterations,
            out_dir=out,
            seed=seed,
            method=method or spec["method"],
        )
        summary = out / "summary.txt"
        if summary.exists():
            console.print(summary.read_text())
    console.print(f"[green]wrote {out}")


def _mount_robots() -> None:
    try:
        from prefopt.robots.cli import gait_app
    except ImportError:  # robots extra not installed
        return
    app.add_typer(gait_app, name="gait")


_mount_robots()


def main() -> None:  # pragma: no cover
    """Entry point."""
    app()
