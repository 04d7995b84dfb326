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

PREFERENCE_STUDIES = (
    "cospar-2d",
    "compass-gait",
    "linecospar-hartmann",
    "exo-polynomials",
    "ties",
    "ordinal",
)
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
        from prefopt.experiments.demos import run_exoskeleton_demo
    except ImportError as err:  # the robots extra is missing
        console.print(f"[yellow]exoskeleton demo unavailable ({err}); running the GP demo")
        from prefopt.experiments.demos import run_gp_demo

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
    from prefopt.experiments.demos import run_gp_demo

    console.print(run_gp_demo(out, seed=seed))


# the study options and the studies they apply to (anything else is refused)
_STUDY_OPTIONS: dict[str, tuple[str, ...]] = {
    "trials": PREFERENCE_STUDIES,
    "iterations": (*RL_STUDIES, "dps-bandit"),
    "variant": ("cospar-2d", "linecospar-hartmann"),
    "function": ("linecospar-hartmann",),
    "coactive": ("linecospar-hartmann", "exo-polynomials"),
    "redraws": ("linecospar-hartmann",),
    "reference_numerics": ("cospar-2d",),
    "strategy": PREFERENCE_STUDIES,
    "credit": (*RL_STUDIES, "dps-bandit"),
    "noise": (*RL_STUDIES, "dps-bandit"),
    "method": RL_STUDIES,
    "objective": ("compass-gait",),
}


@app.command()
def study(
    name: str = typer.Argument(..., help=f"One of: {', '.join(ALL_STUDIES)}."),
    out: Path = typer.Option(None, help="Output folder (default prefopt-out/NAME)."),
    runs: int = typer.Option(None, help="Independent runs (default: the study's)."),
    trials: int = typer.Option(None, help="Trials per run (preference studies)."),
    iterations: int = typer.Option(
        None, help="Iterations per run (RL and bandit studies; default 200)."
    ),
    variant: str = typer.Option(
        None,
        help="cospar-2d: n2_b0 ... n1_b1_coactive (default) or 'all'; "
        "linecospar-hartmann: n1_b1 (default) | n3_b0.",
    ),
    function: str = typer.Option(None, help="linecospar-hartmann: h3 | h6 (default)."),
    coactive: bool = typer.Option(
        None,
        "--coactive/--no-coactive",
        help="With coactive feedback (linecospar-hartmann, exo-polynomials; default on).",
    ),
    credit: str = typer.Option(
        None,
        help="DPS credit model: blr (default) | logistic | gpr | gp-preference; "
        "dps-bandit also probit.",
    ),
    noise: str = typer.Option(
        None,
        help="Simulated noise, default logistic:1. RL studies: logistic:SLOPE | "
        "linear:SLOPE | deterministic; dps-bandit: logistic:SLOPE | probit:SLOPE | "
        "gaussian:SD.",
    ),
    method: str = typer.Option(None, help="RL method: dps | epmc | psrl (default from NAME)."),
    seed: int = typer.Option(0, help="Seed of the whole study."),
    objective: str = typer.Option(
        None, help="compass-gait: polynomial (CoSpar's fit, default) | simulated."
    ),
    redraws: int = typer.Option(
        None, help="linecospar-hartmann: Thompson redraws of repeated actions (POLAR: 50)."
    ),
    reference_numerics: bool = typer.Option(
        None,
        "--reference-numerics/--no-reference-numerics",
        help="cospar-2d: reproduce the reference code's silent MAP failure (not a fix).",
    ),
    strategy: str = typer.Option(
        None,
        help="Preference studies: query strategy cospar (default; LineCoSpar in a box) | "
        "linecospar (box) | dps | eubo | qeubo (box) | random.",
    ),
) -> None:
    """Run a named study; writes results.csv, a plot and summary.txt to the output folder.

    An option that the study does not use is refused (exit code 2), not ignored.
    """
    _threads()
    from prefopt.exceptions import PrefoptError

    given = dict(
        trials=trials,
        iterations=iterations,
        variant=variant,
        function=function,
        coactive=coactive,
        redraws=redraws,
        reference_numerics=reference_numerics,
        strategy=strategy,
        credit=credit,
        noise=noise,
        method=method,
        objective=objective,
    )
    try:
        _study(name, out, runs, seed, {k: v for k, v in given.items() if v is not None})
    except PrefoptError as err:
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from err


def _study(
    name: str, out: Path | None, runs: int | None, seed: int, given: dict[str, object]
) -> None:
    """Run study ``name`` with the options the user ``given`` (validated against it)."""
    from prefopt.exceptions import InputDataError
    from prefopt.validation import check_batch_memory, check_seed, loop_bytes_per_run

    if name not in ALL_STUDIES:
        raise InputDataError(f"unknown study {name!r}; expected one of {', '.join(ALL_STUDIES)}")
    for key in given:
        if name not in _STUDY_OPTIONS[key]:
            flag = "--" + key.replace("_", "-")
            raise InputDataError(
                f"{flag} does not apply to study {name!r}; it applies to: "
                f"{', '.join(_STUDY_OPTIONS[key])}"
            )
    if runs is not None and runs < 1:
        raise InputDataError(f"--runs must be >= 1, got {runs}")
    check_seed(seed, "--seed")
    if name not in PREFERENCE_STUDIES:  # run r seeds with seed + r and 10^6 + seed + r
        check_seed(seed + 10**6 + (runs or 100), f"--seed + 10^6 + runs ({name!r})")
    steps = int(given.get("trials") or given.get("iterations") or 200)  # type: ignore[call-overload]
    check_batch_memory(runs or 100, loop_bytes_per_run(2 * steps, 1000), f"study {name!r}")
    for key in ("trials", "iterations"):
        value = given.get(key)
        if isinstance(value, int) and value < 1:
            raise InputDataError(f"--{key} must be >= 1, got {value}")
    out = out or Path("prefopt-out") / name
    options: dict[str, object] = {"seed": seed, "out": out}
    if runs is not None:
        options["runs"] = runs
    if name in PREFERENCE_STUDIES:
        from prefopt.experiments.studies import run_study

        if "trials" in given:
            options["trials"] = given["trials"]
        if "strategy" in given:
            options["strategy"] = given["strategy"]
        if name == "cospar-2d":
            options["variant"] = given.get("variant", "n1_b1_coactive")
            options["reference_numerics"] = bool(given.get("reference_numerics", False))
        if name == "linecospar-hartmann":
            options.update(
                function=given.get("function", "h6"),
                variant=given.get("variant", "n1_b1"),
                coactive=given.get("coactive", True),
                max_redraws=given.get("redraws", 0),
            )
        if name == "exo-polynomials":
            options["coactive"] = given.get("coactive", True)
        if name == "compass-gait":
            options["objective"] = given.get("objective", "polynomial")
        with _progress(name) as update:
            result = run_study(name, progress=update, **options)
        console.print(result.summary)
        console.print(f"[green]wrote {out}")
        return
    common = dict(
        credit=given.get("credit", "blr"),
        noise=given.get("noise", "logistic:1"),
        iterations=given.get("iterations", 200),
        out_dir=out,
        seed=seed,
    )
    if name == "dps-bandit":
        from prefopt.rl.bandit_study import run_bandit_study

        res = run_bandit_study(runs=runs or 100, **common)  # type: ignore[arg-type]
        console.print(getattr(res, "summary", res))
    else:
        from prefopt.rl.study import STUDIES, run_rl_study

        spec = STUDIES[name]
        run_rl_study(
            env=spec["env"],
            runs=runs or 20,
            method=given.get("method", spec["method"]),  # type: ignore[arg-type]
            **common,  # type: ignore[arg-type]
        )
        summary = out / "summary.txt"
        if summary.exists():
            console.print(summary.read_text())
    console.print(f"[green]wrote {out}")


@app.command()
def sweep(
    spec: Path = typer.Argument(..., help="SPEC.toml: a study and its \\[grid] of options."),
    out: Path = typer.Option(..., help="Output folder (results.parquet/, summary.txt, plots/)."),
    workers: int = typer.Option(None, help="Local worker processes (default: all cores)."),
    scheduler: str = typer.Option(None, help="Address of a running Dask scheduler."),
    retries: int = typer.Option(2, help="Retries of a task that raises."),
) -> None:
    """Run a sweep of a study's options and seeds on a Dask cluster (resumable)."""
    from prefopt.experiments.sweep_cli import sweep_main

    raise typer.Exit(sweep_main(spec, out, workers, scheduler, retries, console))


def _mount_robots() -> None:
    try:
        from prefopt.robots.cli import gait_app
    except ImportError:  # robots extra not installed
        return
    app.add_typer(gait_app, name="gait")


_mount_robots()

from prefopt.session.cli import session_app  # noqa: E402  (light: typer and rich only)

app.add_typer(session_app, name="session")


def main() -> None:  # pragma: no cover
    """Entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
