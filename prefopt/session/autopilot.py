r"""The autopilot: a simulated subject answering a live session through the service.

It takes the same path as a person (``open_trial`` then ``answer`` with a
client token), so a whole session is demonstrated and tested without one.
Its answer to a trial is a pure function of the subject and the proposal
(the generator is seeded from both), and its token is the proposal's event
id: after a crash, a rerun answers the open trial as the dead process would
have, and a repeat of an answer that was committed records nothing twice.

Subjects (``--subject``):

- ``exo:SEED``: :class:`~prefopt.robots.user.ExoskeletonUtility` (a seeded
  simulated exoskeleton user, Pinocchio physics) over the six gait
  parameters, normalized as in the config;
- ``cospar-2d:FUNCTION``: function ``FUNCTION`` (0-99) of the shipped CoSpar
  2-D objectives on the 30 x 30 grid.

Answers come from a :class:`~prefopt.simulation.users.SimulatedUser`
(logistic link, with an indifference band recorded as "no preference"); a
fraction of trials gets a coactive suggestion instead: the one-step move of
a parameter that most improves the utility.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.session.chain import coactive_target
from prefopt.session.config import SessionConfig
from prefopt.session.engine import trial_seed
from prefopt.simulation.users import SimulatedUser

__all__ = ["AutopilotSubject", "make_subject", "run_autopilot"]


@dataclass
class AutopilotSubject:
    """A simulated subject: a utility on normalized actions and an answer model.

    Attributes:
        spec: The ``KIND:VALUE`` it was made from.
        utility: `k x d` normalized actions -> `k` utilities.
        user: The answer model.
        seed: Seed of its random draws (mixed with each proposal's seed).
        coactive_rate: Fraction of trials answered with a suggestion (when allowed).
        skip_rate: Fraction of trials skipped (when allowed).
    """

    spec: str
    utility: Callable[[Tensor], Tensor]
    user: SimulatedUser
    seed: int
    coactive_rate: float = 0.2
    skip_rate: float = 0.02

    def answer(self, config: SessionConfig, trial: dict[str, Any]) -> dict[str, Any]:
        """The answer to an open trial.

        Args:
            config: The session's config.
            trial: A dict of :meth:`SessionService.open_trial`.

        Returns:
            An answer dict for :meth:`SessionService.answer`.
        """
        g = torch.Generator().manual_seed(trial_seed(self.seed, int(trial["event"])))
        u = torch.rand(2, generator=g, dtype=torch.float64).tolist()
        kinds = trial["answers"]
        if "skip" in kinds and u[0] < self.skip_rate:
            return {"kind": "skip"}
        if "coactive" in kinds and u[1] < self.coactive_rate:
            suggestion = self._suggest(config, trial["points"][0])
            if suggestion is not None:
                return suggestion
        if not trial["pairs"]:
            return {"kind": "continue"}
        i, j = trial["pairs"][0]
        X = torch.tensor([trial["points"][i], trial["points"][j]], dtype=torch.float64)
        values = self.utility(X)  # 2
        res = self.user.compare_values(values, torch.tensor([[0, 1]]), generator=g)
        if bool(res.tied[0]) and "tie" in kinds:
            return {"kind": "tie"}
        return {"kind": "preference", "winner": int(res.comparisons[0, 0])}

    def _suggest(self, config: SessionConfig, point: list[float]) -> dict[str, Any] | None:
        """The one-step move that most improves the utility (None if none does)."""
        moves, targets = [], []
        for p in config.parameters:
            for direction in ("more", "less"):
                answer = {
                    "kind": "coactive",
                    "parameter": p.name,
                    "direction": direction,
                    "size": "little",
                }
                try:
                    targets.append(coactive_target(config, point, answer))
                except InputDataError:  # at a bound
                    continue
                moves.append(answer)
        if not moves:
            return None
        values = self.utility(torch.tensor([point, *targets], dtype=torch.float64))
        gain = values[1:] - values[0]
        k = int(gain.argmax())
        return moves[k] if float(gain[k]) > 0 else None


def make_subject(spec: str, config: SessionConfig) -> AutopilotSubject:
    """Build the subject ``exo:SEED`` or ``cospar-2d:FUNCTION`` for ``config``.

    Args:
        spec: ``exo:SEED`` or ``cospar-2d:FUNCTION`` (0-99).
        config: The session's config (the subject must be able to judge it).

    Returns:
        The :class:`AutopilotSubject`.

    Raises:
        InputDataError: On an unknown kind, a bad value, or a config whose
            parameters the subject cannot judge.
    """
    kind, _, value = str(spec).partition(":")
    try:
        number = int(value)
    except ValueError:
        raise InputDataError(
            f"subject must be 'exo:SEED' or 'cospar-2d:FUNCTION' with an integer, got {spec!r}"
        ) from None
    if kind == "exo":
        from prefopt.robots.gait_parameters import GAIT_BOUNDS, GAIT_PARAMETER_NAMES
        from prefopt.robots.user import ExoskeletonUtility

        names = config.parameter_names
        bounds = [[p.lower for p in config.parameters], [p.upper for p in config.parameters]]
        if names != GAIT_PARAMETER_NAMES or not torch.allclose(
            torch.tensor(bounds, dtype=torch.float64), GAIT_BOUNDS
        ):
            raise InputDataError(
                f"the exo subject judges the six gait parameters {list(GAIT_PARAMETER_NAMES)} "
                f"with their bounds; the config has {list(names)}"
            )
        exo = ExoskeletonUtility(number)
        user = SimulatedUser(exo, "logistic", 0.05, tie_tolerance=0.01)
        return AutopilotSubject(spec, exo, user, seed=1_000 + number)
    if kind == "cospar-2d":
        from prefopt.simulation.cospar_2d import load_cospar_2d_objectives

        if not 0 <= number < 100:
            raise InputDataError(f"cospar-2d functions are 0..99, got {number}")
        sizes = [p.grid_size for p in config.parameters]
        if sizes != [30, 30]:
            raise InputDataError(
                f"the cospar-2d subject judges a 30 x 30 grid of two parameters, got {sizes}"
            )
        values = load_cospar_2d_objectives().values[number]  # 900
        steps = torch.tensor([p.step / (p.upper - p.lower) for p in config.parameters])

        def utility(X: Tensor) -> Tensor:
            k = torch.round(X / steps).long().clamp(0, 29)  # k x 2
            return values[k[:, 0] * 30 + k[:, 1]]

        user = SimulatedUser(utility, "logistic", 0.02, tie_tolerance=0.002)
        return AutopilotSubject(spec, utility, user, seed=2_000 + number)
    raise InputDataError(f"subject kind must be 'exo' or 'cospar-2d', got {kind!r} in {spec!r}")


def run_autopilot(
    service: Any,
    session_id: int,
    subject: str | AutopilotSubject,
    trials: int,
    *,
    on_ack: Callable[[dict[str, Any]], None] | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Answer until the session has ``trials`` answered trials (a rerun carries on).

    Args:
        service: A :class:`~prefopt.session.service.SessionService`.
        session_id: The session.
        subject: ``exo:SEED``, ``cospar-2d:FUNCTION`` or a subject.
        trials: Target number of answered trials (``status()["trials_answered"]``).
        on_ack: Called with each acknowledged answer (after its durable commit).
        max_steps: Give up after this many responses (default ``4 * trials + 10``).

    Returns:
        The session's status at the end.

    Raises:
        InputDataError: On ``trials < 1`` or a bad subject.
    """
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise InputDataError(f"trials must be an int >= 1, got {trials!r}")
    status = service.status(session_id)
    config = service.config(session_id)
    subj = subject if isinstance(subject, AutopilotSubject) else make_subject(subject, config)
    limit = max_steps if max_steps is not None else 4 * trials + 10
    steps = 0
    while status["trials_answered"] < trials and steps < limit:
        trial = service.open_trial(session_id)
        answer = subj.answer(config, trial)
        token = f"autopilot-{session_id}-{trial['event']}"
        ack = service.answer(session_id, trial["trial"], answer, token)
        ack["token"] = token
        if on_ack is not None:
            on_ack(ack)
        steps += 1
        status = service.status(session_id)
    return status
