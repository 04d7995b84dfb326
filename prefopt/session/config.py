r"""Study configuration of a live session, read from TOML.

A config names the parameters an experimenter tunes (name, unit, bounds,
step), the strategy (CoSpar on the grid ``lower + k * step`` or LineCoSpar in
the box; ``n`` actions per trial and a buffer of ``b``), the model (a preset of
:mod:`prefopt.models.presets` or explicit hyperparameters, on parameters
normalized to ``[0, 1]^d``), the noise of each answer kind, which answers are
collected, the size of a coactive suggestion, and the seed.

Every trial asks exactly one question, so the schedules are ``n = 1, b = 1``
("better or worse than the last one?") and ``n = 2, b = 0`` (a duel).

Example (``prefopt/session/configs/cospar-2d.toml``)::

    name = "cospar-2d"
    seed = 0
    [strategy]
    kind = "cospar"
    n = 1
    b = 1
    [model]
    preset = "cospar-2d"
    [[parameters]]
    name = "x1"
    lower = 0.0
    upper = 1.0
    step = 0.034482758620689655
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from prefopt.exceptions import InputDataError
from prefopt.validation import check_count, check_number, check_seed

__all__ = [
    "ANSWER_KINDS",
    "Parameter",
    "SessionConfig",
    "load_config",
    "shipped_configs",
]

#: Every answer kind a session knows. ``continue`` closes a trial that asks no
#: question (the first trial of ``n = 1, b = 1``: nothing to compare yet).
ANSWER_KINDS = ("preference", "tie", "coactive", "skip", "invalid", "continue")
_STRATEGIES = ("cospar", "linecospar")
_LINKS = ("probit", "logistic")
_MAX_REDRAWS = 10_000


def _table(raw: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    """``raw[key]`` (a TOML table), ``{}`` when absent."""
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise InputDataError(f"{source}: [{key}] must be a table, got {value!r}"[:200])
    return dict(value)


@dataclass(frozen=True)
class Parameter:
    """One tuned parameter: values ``lower + k * step`` in ``[lower, upper]``."""

    name: str
    lower: float
    upper: float
    step: float
    unit: str = ""

    def __post_init__(self) -> None:
        """Validate the name, bounds and step."""
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise InputDataError(f"parameter name must be an identifier, got {self.name!r}")
        for key in ("lower", "upper", "step"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InputDataError(f"parameter {self.name!r}: {key} must be a number")
            if not math.isfinite(value):
                raise InputDataError(f"parameter {self.name!r}: {key} must be finite")
        if not isinstance(self.unit, str):
            raise InputDataError(
                f"parameter {self.name!r}: unit must be a string, got {self.unit!r}"
            )
        if not math.isfinite(self.upper - self.lower):
            raise InputDataError(
                f"parameter {self.name!r}: upper - lower must be a finite float64, got "
                f"[{self.lower}, {self.upper}]"
            )
        if not self.lower < self.upper:
            raise InputDataError(
                f"parameter {self.name!r}: expected lower < upper, got [{self.lower}, {self.upper}]"
            )
        if not 0 < self.step <= self.upper - self.lower:
            raise InputDataError(
                f"parameter {self.name!r}: expected 0 < step <= upper - lower = "
                f"{self.upper - self.lower}, got {self.step}"
            )
        if not math.isfinite((self.upper - self.lower) / self.step):
            raise InputDataError(
                f"parameter {self.name!r}: step {self.step} is too small for the range "
                f"[{self.lower}, {self.upper}]"
            )

    @property
    def grid_size(self) -> int:
        """Number of grid values ``floor((upper - lower) / step) + 1``."""
        return math.floor((self.upper - self.lower) / self.step + 1e-6) + 1

    def to_dict(self) -> dict[str, Any]:
        """``{"name", "unit", "lower", "upper", "step"}``."""
        return {
            "name": self.name,
            "unit": self.unit,
            "lower": self.lower,
            "upper": self.upper,
            "step": self.step,
        }


@dataclass(frozen=True)
class SessionConfig:
    r"""A study config (see the module docstring for the TOML layout).

    Attributes:
        name: Identifier of the study.
        parameters: The tuned parameters, in model order.
        strategy: ``"cospar"`` (grid) or ``"linecospar"`` (box and lines).
        num_samples: ``n``; buffer_size: ``b``.
        preset: Name of a GP preset in :data:`prefopt.models.presets.PRESETS`
            (its values are the defaults of the hyperparameters below).
        outputscale, lengthscale, nugget, link: GP hyperparameters on the
            normalized parameters (None: the preset's).
        noise: Noise :math:`c` per answer kind (``preference``, ``coactive``).
        answers: The answer kinds collected (a subset of :data:`ANSWER_KINDS`).
        coactive_steps: Grid steps of a coactive suggestion, ``little`` and ``lot``.
        snap: LineCoSpar: round line points to the grid.
        coordinate_aligned: LineCoSpar: lines along a coordinate axis.
        max_redraws: LineCoSpar: redraws to avoid repeating an action.
        seed: Seed of every random draw of the session.
        description: Free text.
    """

    name: str
    parameters: tuple[Parameter, ...]
    strategy: str = "cospar"
    num_samples: int = 1
    buffer_size: int = 1
    preset: str = "cospar-2d"
    outputscale: float | None = None
    lengthscale: float | None = None
    nugget: float | None = None
    link: str | None = None
    noise: dict[str, float] = field(default_factory=dict)
    answers: tuple[str, ...] = ("preference", "tie", "coactive", "skip", "invalid")
    coactive_steps: dict[str, int] = field(default_factory=lambda: {"little": 1, "lot": 3})
    snap: bool = True
    coordinate_aligned: bool = False
    max_redraws: int = 0
    seed: int = 0
    description: str = ""

    def __post_init__(self) -> None:
        """Validate the whole config (raises InputDataError naming the bad key)."""
        from prefopt.models.presets import PRESETS, GPPreset

        for key in ("name", "description"):
            if not isinstance(getattr(self, key), str):
                raise InputDataError(f"{key} must be a string, got {getattr(self, key)!r}")
        for key in ("snap", "coordinate_aligned"):
            if not isinstance(getattr(self, key), bool):
                raise InputDataError(
                    f"strategy.{key} must be true or false, got {getattr(self, key)!r}"
                )
        if not self.parameters:
            raise InputDataError("a config needs at least one [[parameters]] entry")
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise InputDataError(f"parameter names must be distinct, got {names}")
        if self.strategy not in _STRATEGIES:
            raise InputDataError(
                f"strategy.kind must be one of {_STRATEGIES}, got {self.strategy!r}"
            )
        n = check_count(self.num_samples, "strategy.n")
        b = check_count(self.buffer_size, "strategy.b", low=0)
        if (n, b) not in ((1, 1), (2, 0)):
            raise InputDataError(
                f"a trial asks one question: expected (n, b) = (1, 1) or (2, 0), got ({n}, {b})"
            )
        preset = PRESETS.get(self.preset) if isinstance(self.preset, str) else None
        if not isinstance(preset, GPPreset):
            gp = sorted(k for k, v in PRESETS.items() if isinstance(v, GPPreset))
            raise InputDataError(f"model.preset must be one of {gp}, got {self.preset!r}")
        if self.link is not None and self.link not in _LINKS:
            raise InputDataError(f"model.link must be one of {_LINKS}, got {self.link!r}")
        for key in ("outputscale", "lengthscale", "nugget"):
            value = getattr(self, key)
            if value is not None:
                check_number(value, f"model.{key}", low=0.0)
        for key in ("noise", "coactive_steps"):
            if not isinstance(getattr(self, key), dict):
                raise InputDataError(f"{key} must be a table, got {getattr(self, key)!r}")
        for kind, c in self.noise.items():
            if kind not in ("preference", "coactive"):
                raise InputDataError(
                    f"noise is given per answer kind 'preference' or 'coactive', got {kind!r}"
                )
            check_number(c, f"noise.{kind}", low=0.0, low_inclusive=False)
        bad = [a for a in self.answers if a not in ANSWER_KINDS]
        if bad or "preference" not in self.answers:
            raise InputDataError(
                f"answers.kinds must include 'preference' and be among {ANSWER_KINDS}, "
                f"got {list(self.answers)}"
            )
        if set(self.coactive_steps) != {"little", "lot"} or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 1
            for v in self.coactive_steps.values()
        ):
            raise InputDataError(
                f"coactive needs integer steps little >= 1 and lot >= 1, got {self.coactive_steps}"
            )
        if self.strategy == "cospar":
            size = math.prod(p.grid_size for p in self.parameters)
            if size > 20_000:
                raise InputDataError(
                    f"a CoSpar grid of {size} points is too large (at most 20000): "
                    "use strategy.kind = 'linecospar' or larger steps"
                )
        check_count(self.max_redraws, "strategy.max_redraws", low=0, high=_MAX_REDRAWS)
        check_seed(self.seed)

    @property
    def dim(self) -> int:
        """Number of parameters ``d``."""
        return len(self.parameters)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The parameter names, in model order."""
        return tuple(p.name for p in self.parameters)

    def parameter(self, name: str) -> Parameter:
        """The parameter called ``name``.

        Raises:
            InputDataError: If there is none.
        """
        for p in self.parameters:
            if p.name == name:
                return p
        raise InputDataError(
            f"unknown parameter {name!r}; expected one of {list(self.parameter_names)}"
        )

    def gp_values(self) -> dict[str, Any]:
        """The effective hyperparameters: the preset's, overridden by the config."""
        from prefopt.models.presets import PRESETS

        preset: Any = PRESETS[self.preset]
        noise = self.noise.get("preference", preset.noise)
        return {
            "outputscale": preset.outputscale if self.outputscale is None else self.outputscale,
            "lengthscale": preset.lengthscale if self.lengthscale is None else self.lengthscale,
            "nugget": preset.nugget if self.nugget is None else self.nugget,
            "link": preset.link if self.link is None else self.link,
            "noise": noise,
            "coactive_noise": self.noise.get(
                "coactive", preset.coactive_noise if preset.coactive_noise else noise
            ),
        }

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict that :meth:`from_dict` reads back."""
        out = asdict(self)
        out["parameters"] = [p.to_dict() for p in self.parameters]
        out["answers"] = list(self.answers)
        return out

    def to_json(self) -> str:
        """:meth:`to_dict` as canonical JSON (sorted keys)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SessionConfig:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        try:
            data["parameters"] = tuple(Parameter(**p) for p in data["parameters"])
            data["answers"] = tuple(data.get("answers", cls.answers))
            return cls(**data)
        except (TypeError, KeyError) as err:
            raise InputDataError(f"malformed session config: {err}") from err

    @classmethod
    def from_toml(cls, text: str, *, source: str = "<string>") -> SessionConfig:
        """Parse the TOML layout of the module docstring.

        Raises:
            InputDataError: On invalid TOML, unknown keys or invalid values.
        """
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise InputDataError(f"{source}: invalid TOML: {err}") from err
        known = {
            "name",
            "description",
            "seed",
            "strategy",
            "model",
            "noise",
            "answers",
            "coactive",
            "parameters",
        }
        unknown = sorted(set(raw) - known)
        if unknown:
            raise InputDataError(
                f"{source}: unknown keys {unknown}; expected some of {sorted(known)}"
            )
        strategy = _table(raw, "strategy", source)
        model = _table(raw, "model", source)
        kwargs: dict[str, Any] = {
            "name": raw.get("name", Path(source).stem),
            "description": raw.get("description", ""),
            "seed": raw.get("seed", 0),
            "strategy": strategy.pop("kind", "cospar"),
            "num_samples": strategy.pop("n", 1),
            "buffer_size": strategy.pop("b", 1),
            "snap": strategy.pop("snap", True),
            "coordinate_aligned": strategy.pop("coordinate_aligned", False),
            "max_redraws": strategy.pop("max_redraws", 0),
            "preset": model.pop("preset", "cospar-2d"),
            "noise": _table(raw, "noise", source),
        }
        for key in ("outputscale", "lengthscale", "nugget", "link"):
            if key in model:
                kwargs[key] = model.pop(key)
        for section, rest in (("strategy", strategy), ("model", model)):
            if rest:
                raise InputDataError(f"{source}: unknown keys in [{section}]: {sorted(rest)}")
        if "answers" in raw:
            kinds = _table(raw, "answers", source).get("kinds", ())
            if not isinstance(kinds, list | tuple):
                raise InputDataError(f"{source}: answers.kinds must be a list, got {kinds!r}")
            kwargs["answers"] = tuple(kinds)
        if "coactive" in raw:
            kwargs["coactive_steps"] = _table(raw, "coactive", source)
        try:
            kwargs["parameters"] = tuple(Parameter(**p) for p in raw.get("parameters", ()))
        except TypeError as err:
            raise InputDataError(f"{source}: bad [[parameters]] entry: {err}") from err
        return cls(**kwargs)


def shipped_configs() -> tuple[str, ...]:
    """Names of the configs shipped in ``prefopt/session/configs``."""
    folder = resources.files("prefopt.session") / "configs"
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml")))


def load_config(config: str | Path | SessionConfig) -> SessionConfig:
    """A config from a TOML file, a shipped name (``exo-gait``, ``cospar-2d``) or as is.

    Args:
        config: A path to a TOML file, a shipped config's name, or a config.

    Returns:
        The :class:`SessionConfig`.

    Raises:
        InputDataError: If the file does not exist or is not a valid config.
    """
    if isinstance(config, SessionConfig):
        return config
    path = Path(config)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise InputDataError(f"config file {str(path)!r} does not exist")
        return SessionConfig.from_toml(path.read_text(), source=str(path))
    name = str(config)
    if name not in shipped_configs():
        raise InputDataError(
            f"{name!r} is neither a TOML file nor a shipped config; shipped: "
            f"{list(shipped_configs())}"
        )
    text = (resources.files("prefopt.session") / "configs" / f"{name}.toml").read_text()
    return SessionConfig.from_toml(text, source=f"{name}.toml")
