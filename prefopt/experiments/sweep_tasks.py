r"""The sweep's task: one batched study chunk, returned as tidy rows.

:func:`run_chunk` is what a Dask worker runs. It is a module-level function of
a :class:`~prefopt.experiments.sweep_spec.ChunkTask` (picklable, no closures),
holds torch to one thread (a worker is one core), runs runs ``[a, b)`` of the
configuration as one batched study and returns only its tidy table, with the
configuration's columns in front; no model leaves the worker.

Run ``r`` of a chunk is run ``r`` of the whole study with that seed:

- preference studies take ``run_range=(a, b)``, which draws every run's seed
  and function as the whole study does;
- RL studies seed run ``r`` with ``seed + r`` (environments too), so a chunk is
  the ``b - a``-run study of seed ``seed + a``, its runs renumbered from ``a``
  (in ``random-mdp``, whose MDPs differ by run, the exact policy values, and so
  ``expected_return`` and ``regret``, agree to rounding, about 1e-14, because
  the batched policy evaluation sums in an order that depends on the batch);
- ``dps-bandit``, and any preference study whose function takes no
  ``run_range``, draws its runs together and is run whole (the spec refuses
  smaller chunks; see :func:`~prefopt.experiments.sweep_spec.chunkable`).
"""

from __future__ import annotations

import tempfile

import pandas as pd
import torch

from prefopt.exceptions import InputDataError
from prefopt.experiments.sweep_spec import (
    BANDIT_STUDY,
    ChunkTask,
    chunkable,
    is_preference_study,
)

__all__ = ["CONFIG_PREFIX", "run_chunk", "study_frame"]

#: Prefix of the bookkeeping columns a sweep adds (besides the option columns).
CONFIG_PREFIX = "sweep_"
# spec option -> keyword of the preference study functions
_PREFERENCE_KEYWORDS = {"redraws": "max_redraws"}


def study_frame(task: ChunkTask) -> pd.DataFrame:
    """The study's own tidy table of the task's runs (``run`` counts from 0 in the whole study).

    Args:
        task: The chunk.

    Returns:
        The table the study gives for runs ``[a, b)``.

    Raises:
        InputDataError: If the study cannot run a chunk alone and the task is not
            all of its runs.
        PrefoptError: Whatever the study raises.
    """
    options = dict(task.options)
    seed = int(options.pop("seed", 0))  # type: ignore[call-overload]
    a, b = task.run_range
    if not chunkable(task.study) and (a, b) != (0, task.runs):
        raise InputDataError(
            f"{task.study} runs a configuration whole: expected runs [0, {task.runs}), "
            f"got [{a}, {b})"
        )
    if is_preference_study(task.study):
        from prefopt.experiments.studies import run_study

        kwargs = {_PREFERENCE_KEYWORDS.get(k, k): v for k, v in options.items()}
        if chunkable(task.study):
            kwargs["run_range"] = (a, b)
        result = run_study(task.study, runs=task.runs, seed=seed, **kwargs)
        return result.frame
    if task.study == BANDIT_STUDY:
        from prefopt.rl.bandit_study import run_bandit_study

        with tempfile.TemporaryDirectory(prefix="prefopt-sweep-") as tmp:
            study = run_bandit_study(
                runs=task.runs,
                seed=seed,
                out_dir=tmp,
                credit=str(options.get("credit", "blr")),
                noise=str(options.get("noise", "logistic:1")),
                iterations=int(options.get("iterations", 200)),  # type: ignore[call-overload]
            )
        return study.results
    from prefopt.rl.study import STUDIES, run_rl_study

    spec = STUDIES[task.study]
    frame = run_rl_study(
        env=spec["env"],
        method=str(options.get("method", spec["method"])),
        credit=str(options.get("credit", "blr")),
        noise=str(options.get("noise", "logistic:1")),
        iterations=int(options.get("iterations", 200)),  # type: ignore[call-overload]
        runs=b - a,
        seed=seed + a,
    )
    frame["run"] += a
    return frame


def run_chunk(task: ChunkTask) -> pd.DataFrame:
    """Run one chunk on one thread; its tidy rows with the configuration in front.

    The configuration's options become columns of their own names (a study
    column of the same name is kept when equal, else renamed ``study_<name>``),
    beside ``sweep_study``, ``sweep_config`` and ``sweep_task`` (the hashes).

    Args:
        task: The chunk.

    Returns:
        One row per run and step of runs ``[a, b)``.
    """
    torch.set_num_threads(1)
    frame = study_frame(task)
    front: dict[str, object] = {
        f"{CONFIG_PREFIX}study": task.study,
        f"{CONFIG_PREFIX}config": task.config_id,
        f"{CONFIG_PREFIX}task": task.task_id,
    }
    for key, value in task.options:
        if key in frame.columns:
            if bool((frame[key] == value).all()):
                frame = frame.drop(columns=key)
            else:
                frame = frame.rename(columns={key: f"study_{key}"})
        front[key] = value
    config = pd.DataFrame(front, index=frame.index)
    return pd.concat([config, frame], axis=1)
