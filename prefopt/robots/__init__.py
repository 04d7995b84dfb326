r"""Exoskeleton gaits on Pinocchio: model, gait generator, dynamics, COT, margins.

``prefopt.robots`` depends only on numpy, scipy, torch, Pinocchio (PyPI ``pin``)
and pytorch-kinematics, and is usable without the rest of prefopt. Install it
with ``pip install prefopt-hf[robots]``.

Typical use::

    from prefopt.robots import GaitEvaluator, GaitParameters, build_exoskeleton

    evaluator = GaitEvaluator(build_exoskeleton())
    result = evaluator.evaluate(GaitParameters.nominal())
    result.cot, result.metrics(), result.margins, result.feasible

``result.metrics()`` holds the cost of transport and its terms (positive and
negative joint work, push-off work, heel-strike collision energy); the margins
include the actuators' torque-speed envelope (:mod:`prefopt.robots.device`).
"""

from __future__ import annotations

try:
    import pinocchio as _pin
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        "prefopt.robots needs Pinocchio (PyPI name `pin`) and pytorch-kinematics: "
        "pip install prefopt-hf[robots]"
    ) from exc
if not hasattr(_pin, "rnea"):  # pragma: no cover - depends on the environment
    raise ImportError(
        "The imported `pinocchio` module is not Pinocchio (the PyPI package "
        "`pinocchio` is an unrelated nose plugin): pip uninstall pinocchio; "
        "pip install prefopt-hf[robots]"
    )

from prefopt.robots.compass_gait import (
    CompassGait,
    CompassGaitStep,
)
from prefopt.robots.contact import friction_pyramid, split_contact_wrench
from prefopt.robots.device import DEVICE_LIMITS, available_torque
from prefopt.robots.evaluation import (
    MARGIN_NAMES,
    GaitEvaluation,
    GaitEvaluator,
    contact_wrenches,
    cost_of_transport,
)
from prefopt.robots.gait import GRAVITY, Gait, GaitGenerator
from prefopt.robots.gait_parameters import (
    GAIT_BOUNDS,
    GAIT_GRID_SIZES,
    GAIT_PARAMETER_NAMES,
    GAIT_STEPS,
    GaitParameters,
    indices_to_normalized,
    normalized_to_indices,
    snap_normalized,
)
from prefopt.robots.impact import (
    HeelStrike,
    contact_jacobian,
    heel_strike,
    kinetic_energy,
    point_jacobian,
    rigid_heel_strike,
)
from prefopt.robots.kinematics import IKTarget, leg_ik, whole_body_ik
from prefopt.robots.lattice_cache import LatticeCacheWarning, LatticeFileError
from prefopt.robots.model import (
    ExoskeletonModel,
    ExoskeletonSpec,
    build_exoskeleton,
    exoskeleton_urdf,
)
from prefopt.robots.user import ExoskeletonUtility, SubjectOptimum


def __getattr__(name: str) -> object:
    # pytorch-kinematics is imported lazily (it costs ~1 s at import time)
    if name == "DifferentiableKinematics":
        from prefopt.robots.differentiable import DifferentiableKinematics

        return DifferentiableKinematics
    raise AttributeError(f"module 'prefopt.robots' has no attribute {name!r}")


__all__ = [
    "DEVICE_LIMITS",
    "GAIT_BOUNDS",
    "GAIT_GRID_SIZES",
    "GAIT_PARAMETER_NAMES",
    "GAIT_STEPS",
    "GRAVITY",
    "MARGIN_NAMES",
    "CompassGait",
    "CompassGaitStep",
    "DifferentiableKinematics",
    "ExoskeletonModel",
    "ExoskeletonSpec",
    "ExoskeletonUtility",
    "Gait",
    "GaitEvaluation",
    "GaitEvaluator",
    "GaitGenerator",
    "GaitParameters",
    "HeelStrike",
    "IKTarget",
    "LatticeCacheWarning",
    "LatticeFileError",
    "SubjectOptimum",
    "available_torque",
    "build_exoskeleton",
    "contact_jacobian",
    "contact_wrenches",
    "cost_of_transport",
    "exoskeleton_urdf",
    "friction_pyramid",
    "heel_strike",
    "indices_to_normalized",
    "kinetic_energy",
    "leg_ik",
    "normalized_to_indices",
    "point_jacobian",
    "rigid_heel_strike",
    "snap_normalized",
    "split_contact_wrench",
    "whole_body_ik",
]
