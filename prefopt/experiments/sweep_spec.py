r"""Sweep specifications: a ``SPEC.toml`` parsed and checked into chunk tasks.

A spec names one ``prefopt study`` and a grid over its options and seeds::

    study = "cospar-2d"
    runs = 100            # per configuration
    runs_per_task = 20    # one task is one batched study chunk of this many runs
    trials = 30           # any other top-level key: a study option for every configuration
    [grid]
    variant = ["n1_b1", "n2_b0", "n1_b1_coactive"]
    seed = [0, 1, 2]

Option names are those of ``prefopt study`` (``trials``, ``iterations``,
``variant``, ``function``, ``coactive``, ``redraws``, ``reference_numerics``,
``credit``, ``noise``, ``method``) plus ``seed``. Everything is checked here,
before any task starts: the study, every key, every value, the counts. A
configuration is one point of the grid; its runs ``[0, runs)`` are cut into
chunks ``[a, b)`` of ``runs_per_task`` runs, and every chunk is a
:class:`ChunkTask` whose ``task_id`` hashes the study, the configuration (seed
included) and the run range, so a finished chunk is recognised on a rerun.
"""

from __future__ import annotations

import hashlib
import inspect
import itertools
import json
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from prefopt.acquisition.strategies import STRATEGY_NAMES, make_strategy
from prefopt.exceptions import InputDataError, PrefoptError
from prefopt.experiments.studies import COSPAR_VARIANTS, STUDIES
from prefopt.rl.study import METHODS as RL_METHODS
from prefopt.rl.study import STUDIES as RL_STUDY_NAMES
from prefopt.validation import check_count, check_seed

__all__ = [
    "ChunkTask",
    "SweepSpec",
    "chunkable",
    "is_preference_study",
    "load_spec",
    "parse_spec",
    "sweep_studies",
]

RL_STUDIES = tuple(RL_STUDY_NAMES)
BANDIT_STUDY = "dps-bandit"
# the domain of the preference studies that take ``strategy`` (a box maps 'cospar' to LineCoSpar)
_DOMAINS = {
    "cospar-2d": "grid",
    "compass-gait": "grid",
    "linecospar-hartmann": "box",
    "exo-polynomials": "box",
}
# strategies whose runs depend on which runs share a batch: qEUBO's optimizer in a box
# amplifies the last-bit differences of a batched model fit into different queries
_UNCHUNKABLE_STRATEGIES = {"box": ("qeubo",)}
_SPEC_KEYS = ("study", "runs", "runs_per_task", "grid")
_FORMAT = 1  # bumped if the meaning of a task changes, so old outputs are not reused
MAX_COUNT = 10**6
"""Largest count option (``runs``, ``trials``, ``iterations``, ``redraws``) a spec takes."""
MAX_TASKS = 100_000
"""Largest number of chunk tasks (configurations times chunks per configuration)."""


def is_preference_study(study: str) -> bool:
    """Whether ``study`` is one of :data:`prefopt.experiments.studies.STUDIES` (read now)."""
    return study in STUDIES


def sweep_studies() -> tuple[str, ...]:
    """Every study a sweep can run: the preference studies, the RL studies, ``dps-bandit``."""
    return (*STUDIES, *RL_STUDIES, BANDIT_STUDY)


def _takes(study: str, keyword: str) -> bool:
    """Whether the preference study's function takes ``keyword``."""
    parameters = inspect.signature(STUDIES[study]).parameters.values()
    return any(p.name == keyword or p.kind is p.VAR_KEYWORD for p in parameters)


def chunkable(study: str) -> bool:
    """Whether runs ``[a, b)`` of ``study`` can run alone as the whole study runs them.

    A preference study can when its function takes ``run_range``; the RL studies
    seed run ``r`` with ``seed + r``; ``dps-bandit`` draws its instances from one
    stream of all runs and cannot.
    """
    if study == BANDIT_STUDY:
        return False
    if is_preference_study(study):
        return _takes(study, "run_range")
    return True


def _default_runs(study: str) -> int:
    """Runs of one configuration when the spec gives none (as ``prefopt study``)."""
    return 20 if study in RL_STUDIES else 100


def _positive_int(key: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise InputDataError(f"{key} must be an integer >= 1, got {value!r}")
    check_count(value, key, 1, high=MAX_COUNT)


def _nonnegative_int(key: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InputDataError(f"{key} must be an integer >= 0, got {value!r}")
    check_count(value, key, 0, high=MAX_COUNT)


def _seed(key: str, value: object) -> None:
    check_seed(value, key)


def _boolean(key: str, value: object) -> None:
    if not isinstance(value, bool):
        raise InputDataError(f"{key} must be true or false, got {value!r}")


def _choice(*choices: str) -> Callable[[str, object], None]:
    def check(key: str, value: object) -> None:
        if value not in choices:
            raise InputDataError(f"{key} must be one of {list(choices)}, got {value!r}")

    return check


def _strategy(study: str) -> Callable[[str, object], None]:
    def check(key: str, value: object) -> None:
        _choice(*STRATEGY_NAMES)(key, value)
        domain = _DOMAINS.get(study)
        if domain is None or (domain == "box" and value == "cospar"):
            return
        try:
            make_strategy(str(value), domain)
        except PrefoptError as err:
            raise InputDataError(f"{key} = {value!r} does not run in {study}: {err}") from err

    return check


def _variant(study: str) -> Callable[[str, object], None]:
    if study == "cospar-2d":
        return _choice(*COSPAR_VARIANTS)  # ('all' would put several variants in one task)
    return _choice("n1_b1", "n3_b0")


def _credit(study: str) -> Callable[[str, object], None]:
    if study == BANDIT_STUDY:
        from prefopt.rl.bandits import BANDIT_CREDITS

        return _choice(*BANDIT_CREDITS)
    from prefopt.rl.credit import CREDIT_MODELS

    return _choice(*CREDIT_MODELS)


def _noise(study: str) -> Callable[[str, object], None]:
    def check(key: str, value: object) -> None:
        if not isinstance(value, str):
            raise InputDataError(f"{key} must be a string such as 'logistic:1', got {value!r}")
        try:
            if study == BANDIT_STUDY:
                from prefopt.rl.bandits import DuelingFeedback

                DuelingFeedback.parse(value)
            else:
                from prefopt.rl.feedback import parse_noise

                parse_noise(value)
        except InputDataError as err:
            raise InputDataError(
                f"{key} = {value!r} is not a noise model of {study}: {err}"
            ) from err

    return check


def _preference_taking(keyword: str) -> Callable[[str], bool]:
    return lambda study: is_preference_study(study) and _takes(study, keyword)


# spec option -> (the studies it applies to, or a test of a study; a checker of one
# value given the study)
_Applies = tuple[str, ...] | Callable[[str], bool]
_OPTIONS: dict[str, tuple[_Applies, Callable[[str], Callable[[str, object], None]]]] = {
    "seed": (lambda s: True, lambda s: _seed),
    "trials": (_preference_taking("trials"), lambda s: _positive_int),
    "iterations": ((*RL_STUDIES, BANDIT_STUDY), lambda s: _positive_int),
    "variant": (("cospar-2d", "linecospar-hartmann"), _variant),
    "function": (("linecospar-hartmann",), lambda s: _choice("h3", "h6")),
    "coactive": (("linecospar-hartmann", "exo-polynomials"), lambda s: _boolean),
    "redraws": (("linecospar-hartmann",), lambda s: _nonnegative_int),
    "reference_numerics": (("cospar-2d",), lambda s: _boolean),
    "credit": ((*RL_STUDIES, BANDIT_STUDY), _credit),
    "noise": ((*RL_STUDIES, BANDIT_STUDY), _noise),
    "method": (RL_STUDIES, lambda s: _choice(*RL_METHODS)),
    "strategy": (_preference_taking("strategy"), _strategy),
    "objective": (("compass-gait",), lambda s: _choice("polynomial", "simulated")),
}


def _applies(key: str, study: str) -> bool:
    studies = _OPTIONS[key][0]
    return study in studies if isinstance(studies, tuple) else studies(study)


@dataclass(frozen=True)
class ChunkTask:
    """Runs ``[a, b)`` of one configuration of a study: one sweep task.

    Attributes:
        study: The study name (as ``prefopt study``).
        runs: Runs of the whole configuration.
        options: The configuration: ``(option, value)`` pairs, sorted, seed included.
        run_range: ``(a, b)``.
        config_id: Hash of the study, ``runs`` and the configuration.
        task_id: Hash of the configuration and the run range (names the output file).
    """

    study: str
    runs: int
    options: tuple[tuple[str, object], ...]
    run_range: tuple[int, int]
    config_id: str
    task_id: str

    @property
    def label(self) -> str:
        """``key=value`` pairs of the configuration, e.g. ``seed=0 variant=n1_b1``."""
        return " ".join(f"{k}={v}" for k, v in self.options)


@dataclass(frozen=True)
class SweepSpec:
    """A checked sweep specification.

    Attributes:
        study: The study name.
        runs: Runs per configuration.
        runs_per_task: Runs per chunk task.
        fixed: Options shared by every configuration.
        grid: Swept options and their values (in spec order).
    """

    study: str
    runs: int
    runs_per_task: int
    fixed: dict[str, object]
    grid: dict[str, list[object]]

    def configurations(self) -> list[dict[str, object]]:
        """Every point of the grid merged with the fixed options (``seed`` default 0)."""
        keys = list(self.grid)
        out = []
        for values in itertools.product(*(self.grid[k] for k in keys)):
            config = {"seed": 0, **self.fixed, **dict(zip(keys, values, strict=True))}
            out.append(dict(sorted(config.items())))
        return out

    def tasks(self) -> list[ChunkTask]:
        """The chunk tasks of every configuration, configuration by configuration."""
        tasks = []
        for config in self.configurations():
            options = tuple(config.items())
            config_id = _digest({"study": self.study, "runs": self.runs, "options": options})
            for a in range(0, self.runs, self.runs_per_task):
                b = min(a + self.runs_per_task, self.runs)
                task_id = _digest({"config": config_id, "run_range": [a, b], "format": _FORMAT})
                tasks.append(ChunkTask(self.study, self.runs, options, (a, b), config_id, task_id))
        return tasks


def _digest(payload: dict[str, object]) -> str:
    text = json.dumps(payload, sort_keys=True, default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a ``SPEC.toml`` (see the module docstring).

    Raises:
        InputDataError: If the file is missing or not TOML, or on anything
            :func:`parse_spec` refuses.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as err:
        raise InputDataError(f"cannot read the sweep spec {str(path)!r}: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise InputDataError(f"the sweep spec {str(path)!r} is not valid TOML: {err}") from err
    return parse_spec(raw)


def parse_spec(raw: dict[str, object]) -> SweepSpec:
    """Check a parsed spec and build the :class:`SweepSpec`.

    Raises:
        InputDataError: On an unknown study, an unknown key or one that does not
            apply to the study, a bad value (in the grid too), an empty grid or
            an empty value list, a key both fixed and swept, a repeated grid
            value, a spec that is not a table, a seed outside ``[0, 2^64)``, a
            count option (``runs``, ``trials``, ...) outside ``[1, MAX_COUNT]``,
            more than :data:`MAX_TASKS` chunk tasks in all, ``runs`` or
            ``runs_per_task`` below 1, or chunks that the
            study cannot run (a study that is not :func:`chunkable`, such as
            ``dps-bandit``, or strategy ``qeubo`` in a box study, runs each
            configuration whole, in one task).
    """
    if not isinstance(raw, dict):
        raise InputDataError(
            f"the sweep spec must be a table of keys (study, runs, [grid], ...), got "
            f"{type(raw).__name__} {raw!r}"[:200]
        )
    study = raw.get("study")
    if study not in sweep_studies():
        raise InputDataError(
            f"unknown study {study!r}; expected one of {', '.join(sweep_studies())}"
        )
    assert isinstance(study, str)
    runs = raw.get("runs", _default_runs(study))
    _positive_int("runs", runs)
    assert isinstance(runs, int)
    if study == "cospar-2d" and runs > 100:
        raise InputDataError(f"cospar-2d has 100 functions: runs must be in [1, 100], got {runs}")
    per_task = raw.get("runs_per_task", runs)
    _positive_int("runs_per_task", per_task)
    assert isinstance(per_task, int)
    per_task = min(per_task, runs)
    if not chunkable(study) and per_task < runs:
        raise InputDataError(
            f"{study} draws all of a configuration's runs together and cannot be cut into "
            f"chunks: it runs each configuration whole, in one task, so runs_per_task must be "
            f">= runs={runs} (or left out), got {per_task}"
        )
    grid = raw.get("grid")
    if not isinstance(grid, dict) or not grid:
        raise InputDataError(
            "the sweep spec needs a non-empty [grid] table of option = [values] "
            f"(e.g. seed = [0]), got {grid!r}"
        )
    fixed = {k: v for k, v in raw.items() if k not in _SPEC_KEYS}
    for key, value in fixed.items():
        _check(study, key, value)
    swept: dict[str, list[object]] = {}
    for key, values in grid.items():
        if key in fixed:
            raise InputDataError(f"{key!r} is both a fixed option and a [grid] key")
        if not isinstance(values, list) or not values:
            raise InputDataError(f"[grid] {key} must be a non-empty list of values, got {values!r}")
        for value in values:
            _check(study, key, value)
        if len({json.dumps(v) for v in values}) != len(values):
            raise InputDataError(f"[grid] {key} repeats a value: {values!r}")
        swept[key] = list(values)
    configurations = 1
    for values in swept.values():
        configurations *= len(values)
    chunks = -(-runs // per_task)
    if configurations * chunks > MAX_TASKS:
        raise InputDataError(
            f"the sweep spec gives {configurations} configurations x {chunks} chunks "
            f"(runs={runs} / runs_per_task={per_task}) = {configurations * chunks} tasks; "
            f"at most {MAX_TASKS} are run: use fewer grid values or more runs_per_task"
        )
    strategies = [fixed["strategy"]] if "strategy" in fixed else swept.get("strategy", [])
    whole = set(strategies) & set(_UNCHUNKABLE_STRATEGIES.get(_DOMAINS.get(study, ""), ()))
    if whole and per_task < runs:
        raise InputDataError(
            f"strategy {min(map(str, whole))!r} in {study} gives runs that depend on which runs "
            f"share a batch (its optimizer amplifies rounding differences of the batched "
            f"model), so its configurations cannot be cut into chunks: runs_per_task must be "
            f">= runs={runs} (or left out), got {per_task}; sweep it in a spec of its own"
        )
    return SweepSpec(study, runs, per_task, fixed, swept)


def _check(study: str, key: str, value: object) -> None:
    if key not in _OPTIONS:
        known = ", ".join([*_SPEC_KEYS, *_OPTIONS])
        raise InputDataError(f"unknown sweep spec key {key!r}; expected one of: {known}")
    if not _applies(key, study):
        studies = [s for s in sweep_studies() if _applies(key, s)]
        raise InputDataError(
            f"option {key!r} does not apply to study {study!r}; it applies to: {', '.join(studies)}"
        )
    _OPTIONS[key][1](study)(key, value)
