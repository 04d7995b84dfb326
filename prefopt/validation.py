r"""Shared checks of what users give prefopt's public functions.

Every public entry point validates its arguments through these helpers, so that
bad input raises an :class:`~prefopt.exceptions.InputDataError` (also a
``ValueError``) whose message says what was expected and what came, with
shapes, instead of a NaN, a hang or an error from deep inside torch.

Conversions, where a user plainly means something:

- array-likes (lists, tuples, numpy arrays) become tensors: points and other
  real values as float64, indices as int64 (:func:`as_tensor`,
  :func:`validate_points`, :func:`as_index_tensor`);
- float16 and bfloat16 tensors are promoted to float64 (with an
  :class:`~prefopt.exceptions.InputDataWarning`): torch implements few of the
  kernels prefopt needs in half precision, and the results would be too coarse
  anyway; float32 is kept (with the same warning), float64 is the default;
- an integer seed given as a generator becomes a fresh ``torch.Generator``
  seeded with it (:func:`as_generator`); nothing draws from torch's global
  generator unless ``None`` is given.

Refused with an :class:`~prefopt.exceptions.InputDataError`: strings and other
objects where a number or a tensor is expected, booleans where a number is
expected, NaN and infinity, floats where a count is expected, integers or
floats where a mask (bool) is expected, and shapes that do not broadcast.
"""

from __future__ import annotations

import math
import numbers
import warnings
from typing import Any

import numpy as np
import torch
from torch import Tensor

from prefopt.exceptions import InputDataError, InputDataWarning
from prefopt.memory import (
    available_memory,
    check_batch_memory,
    check_sample_memory,
    loop_bytes_per_run,
)
from prefopt.random import RunGenerators

__all__ = [
    "MAX_SEED",
    "all_finite",
    "as_finite_tensor",
    "as_generator",
    "as_index_tensor",
    "as_tensor",
    "available_memory",
    "broadcast_batch",
    "check_batch_memory",
    "check_count",
    "check_finite_parameters",
    "check_kernel_dims",
    "check_mask",
    "check_model_options",
    "check_number",
    "check_numbers",
    "check_real",
    "check_sample_memory",
    "check_seed",
    "check_step",
    "check_strategy_call",
    "loop_bytes_per_run",
    "validate_points",
]

MAX_SEED = 2**64 - 1
"""Largest seed ``torch.Generator.manual_seed`` accepts (seeds are unsigned 64-bit)."""

_HALF = (torch.float16, torch.bfloat16)


def _describe(value: object) -> str:
    """A short description of ``value`` for messages: a tensor's dtype and shape, else its type."""
    if isinstance(value, Tensor):
        return f"a {value.dtype} tensor of shape {tuple(value.shape)}"
    if isinstance(value, np.ndarray):
        return f"a numpy {value.dtype} array of shape {value.shape}"
    if isinstance(value, str | bytes):
        return f"the string {value!r}"
    return f"{type(value).__name__} {value!r}"[:200]


def all_finite(t: Tensor) -> bool:
    """Whether every entry of ``t`` is finite (no NaN, no infinity).

    A floating tensor is checked through its sum, one reduction and no mask: a
    NaN or an infinity makes the sum non-finite, so a finite sum proves every
    entry finite. Only a non-finite sum (a bad entry, or an overflow of finite
    entries) is settled entry by entry with ``torch.isfinite``.
    """
    if t.is_floating_point() and math.isfinite(t.detach().sum().item()):
        return True
    return bool(torch.isfinite(t).all())


def as_tensor(value: object, name: str, *, dtype: torch.dtype = torch.float64) -> Tensor:
    """``value`` as a tensor: tensors pass unchanged, array-likes are converted to ``dtype``.

    Args:
        value: A tensor, a (nested) list or tuple of numbers, a numpy array or a number.
        name: The argument's name, for messages.
        dtype: The dtype of converted array-likes (tensors keep theirs).

    Returns:
        A tensor.

    Raises:
        InputDataError: On strings, ragged lists, objects and booleans.
    """
    if isinstance(value, Tensor):
        return value
    if isinstance(value, str | bytes | bool | np.bool_) or value is None:
        raise InputDataError(
            f"{name} must be a tensor or an array-like of numbers, got {_describe(value)}"
        )
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as err:  # (ragged lists)
        raise InputDataError(
            f"{name} must be a tensor or a rectangular array-like of numbers, got "
            f"{_describe(value)} ({err})"
        ) from None
    if arr.dtype.kind not in "iuf":
        raise InputDataError(f"{name} must hold numbers, got {_describe(value)}")
    if not dtype.is_floating_point and arr.dtype.kind == "f":
        raise InputDataError(f"{name} must hold integers, got {_describe(value)}")
    t = torch.as_tensor(arr)
    return t.to(dtype)


def _promote_half(X: Tensor, name: str) -> Tensor:
    if X.dtype in _HALF:
        warnings.warn(
            f"{name} has dtype {X.dtype}; prefopt computes in float64 (converted).",
            InputDataWarning,
            stacklevel=4,
        )
        return X.to(torch.float64)
    return X


def validate_points(X: object, name: str = "datapoints", *, min_points: int = 1) -> Tensor:
    """Check that ``X`` is a finite floating ``batch_shape x n x d`` tensor.

    Args:
        X: The points: a floating tensor, or an array-like (converted to float64).
        name: Name used in error messages.
        min_points: Smallest accepted ``n``.

    Returns:
        ``X`` itself, or its float64 conversion (array-likes, float16, bfloat16);
        float32 input is kept but warned about.

    Raises:
        InputDataError: On a non-numeric value, an integer or bool tensor, fewer
            than two dimensions, fewer than ``min_points`` rows, or non-finite values.
    """
    X = as_tensor(X, name)
    if not X.is_floating_point():
        raise InputDataError(f"{name} must be a floating tensor (float64), got {_describe(X)}")
    X = _promote_half(X, name)
    if X.dim() < 2:
        raise InputDataError(f"{name} must be `batch_shape x n x d`, got shape {tuple(X.shape)}")
    if X.shape[-2] < min_points or X.shape[-1] < 1:
        raise InputDataError(
            f"{name} must have at least {min_points} point(s) of dimension >= 1, "
            f"got shape {tuple(X.shape)}"
        )
    if not all_finite(X):
        raise InputDataError(
            f"{name} contains NaN or inf values ({int((~torch.isfinite(X)).sum())} of "
            f"{X.numel()} entries, shape {tuple(X.shape)})"
        )
    if X.dtype != torch.float64:
        warnings.warn(
            f"{name} has dtype {X.dtype}; prefopt computes in float64 and results in "
            "lower precision may be inaccurate.",
            InputDataWarning,
            stacklevel=3,
        )
    return X


def as_index_tensor(value: object, name: str) -> Tensor:
    """Integer indices as an int64 tensor (array-likes of integers converted).

    Raises:
        InputDataError: On floating, bool or non-numeric values.
    """
    value = as_tensor(value, name, dtype=torch.long)
    if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
        raise InputDataError(f"{name} must be integer (long) indices, got {_describe(value)}")
    return value.long()


def _broadcast(shapes: tuple[Any, ...]) -> torch.Size | None:
    """The broadcast of tuples of non-negative ints, ``None`` if they do not broadcast.

    Plain Python (the shapes are short), as ``torch.broadcast_shapes`` does it:
    aligned from the right, a size of 1 stretches to the other size.
    """
    out = tuple(shapes[0])
    for shape in shapes[1:]:
        if shape == out or not shape:
            continue
        if not out:
            out = tuple(shape)
            continue
        longer, shorter = (out, shape) if len(out) >= len(shape) else (shape, out)
        merged, offset = list(longer), len(longer) - len(shorter)
        for i, n in enumerate(shorter):
            have = merged[offset + i]
            if n == have or n == 1:
                continue
            if have != 1:
                return None
            merged[offset + i] = n
        out = tuple(merged)
    return torch.Size(out)


def _plain_shape(shape: object) -> bool:
    """Whether ``shape`` is a tuple (a ``torch.Size``) of non-negative Python ints."""
    return isinstance(shape, tuple) and all(type(n) is int and n >= 0 for n in shape)


def broadcast_batch(**shapes: torch.Size | tuple[int, ...]) -> torch.Size:
    """The broadcast of named batch shapes, or an error naming every shape.

    Example:
        >>> broadcast_batch(datapoints=(3,), comparisons=(1,))
        torch.Size([3])

    Raises:
        InputDataError: If the shapes do not broadcast.
    """
    values = tuple(shapes.values())
    plain = bool(values)
    for v in values:
        plain = plain and _plain_shape(v)
    if plain:
        out = _broadcast(values)
    else:  # anything else (ints, symbolic sizes): torch decides
        try:
            out = torch.broadcast_shapes(*values)
        except RuntimeError:
            out = None
    if out is None:
        got = ", ".join(
            f"{k} {tuple(v) if isinstance(v, tuple | list) else v!r}" for k, v in shapes.items()
        )
        raise InputDataError(f"batch shapes must broadcast, got {got}")
    return out


def check_number(
    value: object,
    name: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
) -> float:
    """A finite real number in the given range, as a float.

    Accepts Python ints and floats, numpy scalars and one-element tensors.

    Raises:
        InputDataError: On strings, booleans, other objects, NaN, infinity, or a
            value out of range.
    """
    if isinstance(value, Tensor) and value.numel() == 1 and value.dtype != torch.bool:
        value = value.item()
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise InputDataError(f"{name} must be a real number, got {_describe(value)}")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond float64's range
        v = math.inf if value > 0 else -math.inf  # type: ignore[operator]
    if not math.isfinite(v):
        raise InputDataError(f"{name} must be finite, got {_describe(value)[:60]}")
    if low is not None and (v < low or (v == low and not low_inclusive)):
        raise InputDataError(f"{name} must be {'>=' if low_inclusive else '>'} {low}, got {v}")
    if high is not None and (v > high or (v == high and not high_inclusive)):
        raise InputDataError(f"{name} must be {'<=' if high_inclusive else '<'} {high}, got {v}")
    return v


def check_count(value: object, name: str, low: int = 1, high: int | None = None) -> int:
    """Validate an integer count in ``[low, high]`` (not a bool, not a float); returns it.

    Python and numpy integers are accepted; ``high = None`` leaves it unbounded
    (a caller that allocates per unit should bound it, or estimate the memory).

    Raises:
        InputDataError: Otherwise.
    """
    if isinstance(value, np.integer):
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise InputDataError(f"{name} must be an int >= {low}, got {_describe(value)[:80]}")
    if high is not None and value > high:
        raise InputDataError(f"{name} must be an int <= {high}, got {_describe(value)[:80]}")
    return value


def check_step(step: object, dim: int) -> Tensor:
    """Validate a per-dimension step: a scalar or `d` values, finite and positive (`d`).

    Raises:
        InputDataError: On other shapes, non-numbers, or values that are not
            positive and finite.
    """
    if isinstance(step, bool) or (isinstance(step, Tensor) and step.dtype == torch.bool):
        raise InputDataError(f"step must be positive numbers, got {_describe(step)}")
    t = as_tensor(step, "step").to(torch.float64)
    if t.dim() > 1 or (t.dim() == 1 and t.shape[0] not in (1, dim)):
        raise InputDataError(f"step must be a scalar or `{dim}` values, got shape {tuple(t.shape)}")
    t = t.expand(dim).clone()
    if not (torch.isfinite(t).all() and (t > 0).all()):
        raise InputDataError(f"step must be positive and finite in every dimension, got {step}")
    return t


def check_mask(mask: object, shape: torch.Size | tuple[int, ...], name: str) -> Tensor:
    """A bool mask broadcastable to ``shape``, expanded to it.

    Raises:
        InputDataError: On a non-bool mask (``torch.ones(1)`` is a float tensor) or
            a shape that does not broadcast to ``shape``.
    """
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        raise InputDataError(
            f"{name} must be a bool tensor of shape {tuple(shape)}, got {_describe(mask)}"
        )
    try:
        return mask.expand(*shape)
    except RuntimeError:
        raise InputDataError(
            f"{name} must have shape {tuple(shape)} (or broadcast to it), got {tuple(mask.shape)}"
        ) from None


def check_kernel_dims(covar_module: Any, dim: int) -> None:
    """Check that a kernel with ARD lengthscales has one per input dimension.

    Walks the kernel's modules (a ``ScaleKernel``'s base kernel, sums and
    products of kernels) and compares every ``ard_num_dims`` greater than one
    with ``dim``.

    Raises:
        InputDataError: If a kernel is not a ``torch.nn.Module`` (e.g. a string)
            or its ``ard_num_dims`` differs from ``dim``.
    """
    from gpytorch.kernels import Kernel

    if not isinstance(covar_module, Kernel):
        raise InputDataError(
            f"covar_module must be a gpytorch Kernel, got {_describe(covar_module)}"
        )
    stack: list[Any] = [covar_module]
    seen: set[int] = set()
    while stack:  # pre-order, as ``modules()``, each module once (shared or cyclic)
        module = stack.pop()
        if module is None or id(module) in seen:
            continue
        seen.add(id(module))
        if module._modules:
            stack += reversed(module._modules.values())
        if not isinstance(module, Kernel):
            continue  # (priors and constraints: no ``ard_num_dims`` to look up)
        ard = getattr(module, "ard_num_dims", None)
        if ard is not None and ard > 1 and ard != dim:
            active = getattr(module, "active_dims", None)
            if active is not None and len(active) == ard:
                continue  # a kernel on some of the dimensions
            raise InputDataError(
                f"{type(module).__name__} has ard_num_dims={ard} but the data have "
                f"d = {dim} dimensions"
            )


def as_generator(generator: object, name: str = "generator") -> Any:
    """A generator for prefopt's random draws.

    Args:
        generator: A ``torch.Generator``, a :class:`~prefopt.random.RunGenerators`
            (one per run), ``None`` (torch's global generator), or an integer seed
            in ``[0, 2^64)``, which becomes a new CPU ``torch.Generator`` seeded
            with it (so that the same seed gives the same draws).
        name: The argument's name, for messages.

    Returns:
        A ``torch.Generator``, a ``RunGenerators`` or ``None``.

    Raises:
        InputDataError: On any other type (floats, strings, booleans) or a seed
            outside ``[0, 2^64)``.
    """
    if generator is None or isinstance(generator, torch.Generator | RunGenerators):
        return generator
    if isinstance(generator, np.integer):
        generator = int(generator)
    if isinstance(generator, int) and not isinstance(generator, bool):
        if not 0 <= generator <= MAX_SEED:
            raise InputDataError(f"{name}: an integer seed must be in [0, 2^64), got {generator}")
        return torch.Generator().manual_seed(generator)
    raise InputDataError(
        f"{name} must be a torch.Generator, a RunGenerators, an int seed or None, got "
        f"{_describe(generator)}"
    )


def check_model_options(
    datapoints: Tensor,
    comparisons: Tensor,
    covar_module: Any,
    newton_tol: object,
    max_newton_iter: object,
) -> None:
    """The options of a Laplace model: batch shapes, its kernel's dimensions, Newton's settings.

    Raises:
        InputDataError: On batch shapes of the datapoints and comparisons that do
            not broadcast, a kernel that is not a GPyTorch ``Kernel`` or whose
            ``ard_num_dims`` differs from the data's ``d``, a ``newton_tol`` that is
            not a positive finite number, or a ``max_newton_iter`` that is not an
            int ``>= 1``.
    """
    if comparisons.dim() >= 2:
        broadcast_batch(datapoints=datapoints.shape[:-2], comparisons=comparisons.shape[:-2])
    if covar_module is not None:
        check_kernel_dims(covar_module, datapoints.shape[-1])
    check_number(newton_tol, "newton_tol", low=0.0, low_inclusive=False)
    check_count(max_newton_iter, "max_newton_iter")


def check_strategy_call(
    generator: object,
    buffer: object = None,
    buffer_mask: object = None,
    candidate_mask: object = None,
    candidates: object = None,
    model: Any = None,
    num_samples: int | None = None,
) -> Any:
    """The common arguments of a query strategy's call; returns the generator.

    Args:
        generator: As :func:`as_generator` (an int seed becomes a generator).
        buffer: `batch x b' x d` recently executed actions, or ``None``.
        buffer_mask: `batch x b'` bool (requires ``buffer``), or ``None``.
        candidate_mask: `batch x N` bool over ``candidates``, or ``None``.
        candidates: `(batch) x N x d` candidates (for the shape of ``candidate_mask``).
        model: The strategy's model: its parameters must be finite
            (:func:`check_finite_parameters`), and the buffer's batch shape must
            broadcast to the batch of the model and the candidates.
        num_samples: Joint posterior samples the strategy draws on the
            candidates, or ``None``: their memory (:func:`check_sample_memory`)
            must fit before anything is drawn.

    Raises:
        InputDataError: On a bad generator, a model with NaN or infinite
            parameters, a mask that is not bool or does not fit the buffer or
            the candidates, or samples that cannot fit in memory.
    """
    generator = as_generator(generator)
    if isinstance(model, torch.nn.Module):
        check_finite_parameters(model)
    if buffer_mask is not None:
        if buffer is None:
            raise InputDataError("buffer_mask was given without a buffer")
        if isinstance(buffer, Tensor):  # (the buffer itself: the strategy's own check)
            check_mask(buffer_mask, buffer.shape[:-1], "buffer_mask")
    cand_shape = candidates.shape if isinstance(candidates, Tensor) else None
    batch: torch.Size | None = None  # the model's and the candidates' batch, once
    if model is not None and isinstance(buffer, Tensor) and buffer.dim() >= 2:
        data = getattr(model, "datapoints", None)
        dim = cand_shape[-1] if cand_shape is not None else getattr(data, "shape", [0])[-1]
        if buffer.shape[-1] == dim:  # (another dimension: the strategy's own check says so)
            lead = (0, 0)[:-2] if cand_shape is None else cand_shape[:-2]
            batch = broadcast_batch(model=model.batch_shape, candidates=lead)
            if (
                len(buffer.shape[:-2]) > len(batch)
                or broadcast_batch(buffer=buffer.shape[:-2], model=batch) != batch
            ):
                raise InputDataError(
                    f"buffer must be `batch x b' x d` with a batch shape that broadcasts to "
                    f"{tuple(batch)} (the model's and the candidates'), got shape "
                    f"{tuple(buffer.shape)}"
                )
    if candidate_mask is not None and cand_shape is not None:
        lead = getattr(candidate_mask, "shape", (0,))[:-1]
        check_mask(candidate_mask, (*lead, cand_shape[-2]), "candidate_mask")
    if num_samples is not None and cand_shape is not None:
        if batch is None:
            model_batch = getattr(model, "batch_shape", torch.Size())
            batch = broadcast_batch(model=model_batch, candidates=cand_shape[:-2])
        check_sample_memory(num_samples, batch.numel() * cand_shape[-2])
    return generator


def check_seed(seed: object, name: str = "seed") -> int:
    """An integer seed in ``[0, 2^64)`` (what ``torch.Generator.manual_seed`` takes).

    Raises:
        InputDataError: On another type or a seed outside that range.
    """
    if isinstance(seed, np.integer):
        seed = int(seed)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise InputDataError(f"{name} must be an integer, got {_describe(seed)}")
    if not 0 <= seed <= MAX_SEED:
        raise InputDataError(f"{name} must be in [0, 2^64) (64-bit seeds), got {seed}")
    return seed


def check_numbers(**specs: tuple[object, float | None, float | None]) -> None:
    """Check several optional numeric options at once.

    Each keyword is ``name=(value, low, high)``: ``value`` is ``None`` (an
    option left unset) or a finite real number in ``[low, high]`` (``None``
    bounds are open).

    Example:
        >>> check_numbers(noise=(0.1, 0.0, None), skip_below=(None, None, None))

    Raises:
        InputDataError: On the first value that is not ``None`` and not such a number.
    """
    for name, (value, low, high) in specs.items():
        if value is not None:
            check_number(value, name, low=low, high=high)


def as_finite_tensor(value: object, name: str) -> Tensor:
    """``value`` as a float64 tensor of finite numbers (array-likes and numbers converted).

    Raises:
        InputDataError: On non-numbers, booleans, NaN or infinity.
    """
    if isinstance(value, bool) or (isinstance(value, Tensor) and value.dtype == torch.bool):
        raise InputDataError(f"{name} must be real numbers, got {_describe(value)}")
    if isinstance(value, numbers.Real):
        value = float(value)
    t = as_tensor(value, name)
    if t.is_complex():
        raise InputDataError(f"{name} must be real numbers, got {_describe(t)}")
    t = t.to(torch.float64)
    if not all_finite(t):
        raise InputDataError(
            f"{name} must be finite, got {int((~torch.isfinite(t)).sum())} NaN or inf of "
            f"{t.numel()} values (shape {tuple(t.shape)})"
        )
    return t


def check_real(**values: object) -> None:
    """Check that each keyword's value is a real number (not a string, bool or object).

    For options whose range (finiteness included) the caller checks itself with
    its own messages.

    Raises:
        InputDataError: Naming the first value that is not a real number.
    """
    for name, value in values.items():
        if isinstance(value, Tensor) and value.numel() == 1 and value.dtype != torch.bool:
            continue
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
            raise InputDataError(f"{name} must be a real number, got {_describe(value)}")


def _small_finite(t: Tensor) -> bool:
    """:func:`all_finite` of a tensor, through Python floats when it has few entries."""
    if t.numel() > 64 or t.is_complex():
        return all_finite(t)
    values = t.tolist()
    for _ in range(t.dim() - 1):  # (nested lists: flatten)
        values = [x for row in values for x in row]
    return all(map(math.isfinite, values if isinstance(values, list) else [values]))


def check_finite_parameters(module: torch.nn.Module) -> None:
    """Check that every parameter of a model (its raw hyperparameters) is finite.

    A NaN lengthscale would otherwise propagate into every covariance, where
    factorizations fail late or, retried with NaN jitter, never stop. The
    parameters are gathered by a plain walk of the module tree (hyperparameters
    are few and small, so their values are read as Python floats); only a model
    with a bad value is walked again by name, for the message.

    Raises:
        InputDataError: Naming the first parameter with NaN or infinite entries.
    """
    stack: list[torch.nn.Module | None] = [module]
    seen: set[int] = set()
    ok = True
    while stack and ok:
        m = stack.pop()
        if m is None or id(m) in seen:  # each module once (shared or cyclic)
            continue
        seen.add(id(m))
        if m._parameters:
            ok = all(_small_finite(p) for p in m._parameters.values() if p is not None)
        if m._modules:
            stack += m._modules.values()
    if ok:
        return
    for name, p in module.named_parameters():
        if not all_finite(p):
            raise InputDataError(
                f"the model's parameter {name} (shape {tuple(p.shape)}) has NaN or inf "
                "entries; set finite hyperparameters (or refit) before asking for a query"
            )
