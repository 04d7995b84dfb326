r"""The ``prefopt demo`` session: a simulated exoskeleton gait-tuning session.

Like the thesis' human study (Tucker et al., IROS 2020): LineCoSpar over the
six gait parameters (normalized to ``[0, 1]^6``, line step = one gait-library
grid step per parameter, line points snapped to the grid), ``n = 1``,
``b = 1`` ("better or worse than the last gait?"), with coactive suggestions
("a little / a lot more / less of parameter j"), against a simulated subject
:class:`~prefopt.robots.ExoskeletonUtility`.

Normalization of the utility: :math:`(u - u_0) / (u^* - u_0)`, with
:math:`u^*` the subject's optimum (:meth:`ExoskeletonUtility.optimum`: the
exact best gait of the grid when ``prefopt gait lattice`` has cached it, or of
a given lattice file; otherwise a local optimum of the exact utility found from
a coarse surrogate, ``"hill_climb"``; the summary and the plots name the
source) and :math:`u_0`
the mean utility of :data:`NUM_REFERENCE_GAITS` uniformly random grid gaits
(chance level, as "normalized scores" in RL: 0 = a random gait, 1 = the
optimum). The utility's minimum is not used: a few infeasible gaits are so
bad (penalized margins) that min-max normalization squeezes every sensible
gait into ``[0.9, 1]``. Worse-than-random gaits normalize below 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from prefopt.acquisition import snap_to_grid
from prefopt.acquisition.candidates import check_bounds
from prefopt.exceptions import InputDataError
from prefopt.experiments.loop import BoxDomain, History, run_preference_loop
from prefopt.models.presets import LINECOSPAR_EXOSKELETON
from prefopt.simulation import CoactiveFeedback, ComparisonResult, SimulatedUser

__all__ = ["NUM_REFERENCE_GAITS", "AxisSuggestion", "run_exoskeleton_demo"]

NUM_REFERENCE_GAITS = 200
"""Random grid gaits whose mean utility is the chance level :math:`u_0`."""

_UNITS = ("m", "s", "m", "m", "deg", "deg")


class AxisSuggestion:
    r"""A subject's one-parameter suggestion: "a little / a lot more / less of j".

    The deployed LineCoSpar interface offers moves of :math:`\pm 0.1` ("a
    little") and :math:`\pm 0.2` ("a lot") of a parameter's range along one
    parameter. Here each move is rounded to whole grid steps (nearest, at least
    one step, "a lot" at least one step more than "a little") so suggestions
    stay on the grid ``lb + k * step``; moves are clipped to the grid. The
    simulated subject evaluates its true utility at the (at most
    ``2 d len(fractions)``) moved actions and suggests the best one only if
    it beats the executed action by more than ``threshold``.

    Args:
        utility: The hidden utility, `batch_shape x d` -> `batch_shape`.
        bounds: `2 x d` box.
        step: `d` (or scalar) grid step.
        fractions: Move sizes as fractions of the range, in increasing order.
        threshold: Smallest utility gain that makes the subject speak up.

    Raises:
        InputDataError: On bad bounds, steps, fractions or threshold.
    """

    def __init__(
        self,
        utility: Callable[[Tensor], Tensor],
        bounds: Tensor,
        step: float | Tensor,
        *,
        fractions: tuple[float, ...] = (0.1, 0.2),
        threshold: float = 0.1,
    ) -> None:
        self.utility = utility
        self.bounds = check_bounds(bounds)
        d = self.bounds.shape[-1]
        self.step = torch.as_tensor(step, dtype=torch.float64).expand(d).clone()
        if not (torch.isfinite(self.step).all() and (self.step > 0).all()):
            raise InputDataError(f"step must be positive and finite, got {step}")
        if (
            not fractions
            or any(not f > 0 for f in fractions)
            or list(fractions) != sorted(fractions)
        ):
            raise InputDataError(f"fractions must be positive and increasing, got {fractions}")
        if not (math.isfinite(threshold) and threshold >= 0):
            raise InputDataError(f"threshold must be finite and >= 0, got {threshold}")
        self.threshold = float(threshold)
        span = (self.bounds[1] - self.bounds[0]) / self.step  # d, grid steps per range
        self.grid_sizes = torch.floor(span + 1e-6).long() + 1  # d
        sizes: list[Tensor] = []
        for f in fractions:
            n = torch.floor(f * span + 0.5 + 1e-9).long().clamp_min(1)
            sizes.append(n if not sizes else torch.maximum(n, sizes[-1] + 1))
        #: `F x d` move sizes in grid steps (row i: ``fractions[i]``).
        self.move_steps = torch.stack(sizes)
        moves = []  # M x d: for each j, for each sign (+, -), for each fraction
        eye = torch.eye(d, dtype=torch.long)
        for j in range(d):
            for sign in (1, -1):
                for i in range(len(fractions)):
                    moves.append(sign * self.move_steps[i, j] * eye[j])
        #: `M x d` integer moves, ``M = 2 d len(fractions)``.
        self.moves = torch.stack(moves)

    def __call__(self, X: Tensor, *, generator: torch.Generator | None = None) -> CoactiveFeedback:
        r"""Suggest improvements of executed actions.

        Args:
            X: `batch_shape x k x d` executed actions (on the grid).
            generator: Unused (the rule is deterministic); accepted for a
                uniform interface.

        Returns:
            A :class:`~prefopt.simulation.CoactiveFeedback` on points
            (``suggested`` `batch_shape x k x d`, ``mask`` `batch_shape x k`).

        Raises:
            InputDataError: On a wrong shape or non-finite input.
        """
        d = self.bounds.shape[-1]
        if not isinstance(X, Tensor) or X.dim() < 2 or X.shape[-1] != d:
            shape = tuple(X.shape) if isinstance(X, Tensor) else type(X).__name__
            raise InputDataError(f"X must be `batch_shape x k x {d}`, got {shape}")
        if not torch.isfinite(X).all():
            raise InputDataError("X contains NaN or inf")
        X = X.to(torch.float64)
        lb = self.bounds[0]
        k = torch.round((X - lb) / self.step).long()  # batch x k x d
        k = torch.minimum(k.clamp_min(0), self.grid_sizes - 1)
        moved = torch.minimum((k.unsqueeze(-2) + self.moves).clamp_min(0), self.grid_sizes - 1)
        on_grid = snap_to_grid(
            lb + moved.to(torch.float64) * self.step, self.bounds, self.step
        )  # the moved coordinate as LineCoSpar snaps it; the others stay as given
        cand = torch.where(self.moves != 0, on_grid, X.unsqueeze(-2))  # batch x k x M x d
        changed = (moved != k.unsqueeze(-2)).any(-1)  # batch x k x M
        with torch.no_grad():
            u0 = self.utility(X)  # batch x k
            uc = self.utility(cand)  # batch x k x M
        uc = torch.where(changed, uc, torch.full_like(uc, -math.inf))
        best_v, best_i = uc.max(-1)  # batch x k
        mask = best_v > u0 + self.threshold
        best = cand.gather(-2, best_i[..., None, None].expand(*best_i.shape, 1, d)).squeeze(-2)
        return CoactiveFeedback(X, torch.where(mask.unsqueeze(-1), best, X), mask)


class _Recorder:
    """Wraps the simulated user and the coactive rule to log every answer."""

    def __init__(self, user: SimulatedUser, rule: AxisSuggestion) -> None:
        self.user, self.rule = user, rule
        self.answers: list[ComparisonResult] = []
        self.feedback: list[CoactiveFeedback] = []

    def compare_values(
        self, values: Tensor, pairs: Tensor, *, generator: torch.Generator | None = None
    ) -> ComparisonResult:
        ans = self.user.compare_values(values, pairs, generator=generator)
        self.answers.append(ans)
        return ans

    def coactive(self, X: Tensor, *, generator: torch.Generator | None = None) -> CoactiveFeedback:
        fb = self.rule(X, generator=generator)
        self.feedback.append(fb)
        return fb


def _describe_suggestion(fb: CoactiveFeedback, rule: AxisSuggestion, names: tuple[str, ...]) -> str:
    if not bool(fb.mask[0, 0]):
        return ""
    delta = torch.round((fb.suggested[0, 0] - fb.executed[0, 0]) / rule.step).long()
    j = int(delta.abs().argmax())
    size = "a lot" if int(delta[j].abs()) >= int(rule.move_steps[-1, j]) else "a little"
    return f"{size} {'more' if int(delta[j]) > 0 else 'less'} {names[j]}"


def _to_physical(x: Tensor) -> Tensor:
    """Physical parameters of the grid gaits nearest normalized `... x 6` points."""
    from prefopt.robots.gait_parameters import grid_values, normalized_to_indices

    return torch.round(grid_values(normalized_to_indices(x)), decimals=6)


def run_exoskeleton_demo(
    out: Path,
    *,
    trials: int = 30,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    lattice_file: str | Path | None = None,
) -> str:
    """Run the simulated gait-tuning session and write its table, plots and summary.

    Args:
        out: Output folder (created).
        trials: Gait trials (one LineCoSpar iteration each).
        seed: Seed of the subject and of the session.
        progress: Called as ``progress(done, total)`` after each trial.
        lattice_file: A ``prefopt gait lattice`` file: the subject's optimum
            is the exact best of its gaits instead of the hill-climbed one.

    Returns:
        The summary text (also written to ``out / "summary.txt"``).

    Raises:
        InputDataError: If ``trials < 1``.
        ImportError: Without Pinocchio (``prefopt.robots``).
    """
    import pandas as pd

    from prefopt.robots import (
        GAIT_BOUNDS,
        GAIT_PARAMETER_NAMES,
        GAIT_STEPS,
        ExoskeletonUtility,
        snap_normalized,
    )

    if trials < 1:
        raise InputDataError(f"trials must be >= 1, got {trials}")
    start = time.perf_counter()
    if progress is not None:
        progress(0, trials)  # the subject's optimum is computed first (a few seconds)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(seed)
    subject = ExoskeletonUtility(seed)
    optimum = subject.optimum(lattice_file=lattice_file)
    x_star, u_star = optimum
    star_label = f"optimum ({_short_source(optimum.source)})"
    reference = snap_normalized(
        torch.rand(NUM_REFERENCE_GAITS, 6, generator=gen, dtype=torch.float64)
    )
    u_0 = float(subject(reference).mean())

    def normalize(v: Tensor) -> Tensor:
        return (v - u_0) / max(u_star - u_0, 1e-12)

    bounds = torch.stack([torch.zeros(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)])
    step = GAIT_STEPS / (GAIT_BOUNDS[1] - GAIT_BOUNDS[0])
    rule = AxisSuggestion(subject, bounds, step)
    rec = _Recorder(SimulatedUser(subject, link="logistic", noise=0.05), rule)
    domain = BoxDomain(
        bounds,
        step,
        subject,
        optimum=torch.tensor([u_star], dtype=torch.float64),
        normalize=normalize,
        coactive=rec.coactive,
        snap=True,
    )
    history = run_preference_loop(
        domain,
        LINECOSPAR_EXOSKELETON,
        rec,
        num_trials=trials,
        num_samples=1,
        buffer_size=1,
        runs=1,
        generator=gen,
        progress=progress,
    )
    x_rec = _recommend(history)
    u_rec = float(subject(x_rec))

    # the table of trials
    X = history.points[0]  # T x 6
    phys = _to_physical(X)
    frame = pd.DataFrame({"trial": range(1, trials + 1)})
    for j, name in enumerate(GAIT_PARAMETER_NAMES):
        frame[name] = phys[:, j].numpy()
    frame["utility"] = history.values[0].numpy()
    frame["normalized_utility"] = history.normalized[0].numpy()
    frame["incumbent_utility"] = history.incumbent_values[0].numpy()
    frame["incumbent_normalized_utility"] = history.incumbent_normalized[0].numpy()
    frame["answer"] = [_answer(rec.answers[t], X, t) for t in range(trials)]
    frame["suggestion"] = [
        _describe_suggestion(fb, rule, GAIT_PARAMETER_NAMES) for fb in rec.feedback
    ]
    frame["num_preferences"] = history.num_preferences[0].numpy()
    frame["num_suggestions"] = history.num_suggestions[0].numpy()
    frame.to_csv(out / "trials.csv", index=False)

    from prefopt.experiments.demos.exoskeleton_plots import (
        plot_gait_trajectories,
        plot_parameter_slices,
        plot_trial_sequence,
        plot_zmp_path,
    )

    ev = subject.evaluate(_gait(x_rec))
    files = ["trials.csv", "summary.txt"]
    files.append(plot_parameter_slices(
            out, subject, history.model, x_rec, x_star, star_label=star_label
        )
    )
    files.append(plot_trial_sequence(out, frame, u_star, star_label=star_label))
    files.append(plot_gait_trajectories(out, ev))
    files.append(plot_zmp_path(out, ev, subject.evaluator.exo.spec))
    elapsed = time.perf_counter() - start
    summary = _summary(
        trials=trials,
        seed=seed,
        x_rec=x_rec,
        u_rec=u_rec,
        x_star=x_star,
        u_star=u_star,
        star_label=star_label,
        source=optimum.source,
        normalize=normalize,
        u_0=u_0,
        history=history,
        ev=ev,
        elapsed=elapsed,
        evaluations=subject.num_evaluations,
        out=out,
        files=files,
    )
    (out / "summary.txt").write_text(summary + "\n")
    return summary


def _short_source(source: str) -> str:
    """An optimum's source for labels: a lattice file's path left out (the summary names it)."""
    head, sep, rest = source.rpartition(" (")
    if head.startswith("lattice ") and sep:
        return f"lattice: {rest.removesuffix(')')}"
    return source


def _gait(x: Tensor) -> Any:
    from prefopt.robots import GaitParameters

    return GaitParameters.from_normalized(x)


def _recommend(history: History) -> Tensor:
    """Posterior-mean argmax over the executed gaits (`6`)."""
    assert history.model is not None
    X = history.points[:1]  # 1 x T x 6
    with torch.no_grad():
        mean = history.model.posterior(X).mean.squeeze(-1)  # 1 x T
    return X[0, int(mean[0].argmax())]


def _answer(ans: ComparisonResult, X: Tensor, t: int) -> str:
    """'new' / 'previous': the preferred gait ('' if nothing was asked)."""
    if t == 0 or bool((X[t] == X[t - 1]).all()) or not bool(ans.answered[0, 0]):
        return ""
    return "new" if int(ans.comparisons[0, 0, 0]) == 0 else "previous"


def _summary(**kw: Any) -> str:
    from prefopt.robots import GAIT_PARAMETER_NAMES

    h: History = kw["history"]
    norm = kw["normalize"]
    rec_p, star_p = _to_physical(kw["x_rec"]), _to_physical(kw["x_star"])
    width = max(len(n) for n in GAIT_PARAMETER_NAMES)
    lines = [
        f"Simulated exoskeleton gait tuning: LineCoSpar (n = 1, b = 1, coactive), "
        f"{kw['trials']} trials, subject seed {kw['seed']}",
        "",
        f"  {'parameter':<{width}}  {'recommended':>12}  {kw['star_label']}",
    ]
    for j, name in enumerate(GAIT_PARAMETER_NAMES):
        lines.append(
            f"  {name:<{width}}  {float(rec_p[j]):>10.4f} {_UNITS[j]:<3}"
            f"{float(star_p[j]):>10.4f} {_UNITS[j]}"
        )
    ev = kw["ev"]
    u_rec, u_star = kw["u_rec"], kw["u_star"]
    n_rec = float(norm(torch.tensor(u_rec)))
    lines += [
        "",
        f"  true utility: recommended {u_rec:.4f}, {kw['star_label']} {u_star:.4f} "
        f"(normalized {n_rec:.3f})",
        f"  optimum: {kw['source']}",
        f"  normalized utility: 0 = mean of {NUM_REFERENCE_GAITS} random gaits "
        f"({kw['u_0']:.4f}), 1 = optimum",
        f"  best executed gait: utility {float(h.values.max()):.4f} "
        f"(normalized {float(h.normalized.max()):.3f})",
        f"  recommended gait: COT {ev.cot:.3f}, feasible {ev.feasible}, "
        f"ZMP margin {ev.margins['zmp'] * 1000:.1f} mm",
        f"  preferences {int(h.num_preferences[0, -1])}, "
        f"coactive suggestions {int(h.num_suggestions[0, -1])}, "
        f"distinct gaits evaluated {kw['evaluations']}",
        f"  runtime {kw['elapsed']:.1f} s",
        f"  files in {kw['out']}: {', '.join(kw['files'])}",
    ]
    return "\n".join(lines)
