r"""A parameterised 12-DoF lower-body exoskeleton plus wearer, generated as a URDF.

The model has a free-flyer base at the pelvis and six actuated joints per leg,
in this order: hip yaw (z), hip roll (x), hip pitch (y), knee (y), ankle pitch
(y), ankle roll (x). Axes are x forward, y left, z up. With y-axis pitch joints,
positive hip pitch moves the leg backwards, positive knee is flexion and
positive ankle pitch lowers the toes. Each foot carries a fixed ``*_sole`` frame
at the centre of the foot plate on the ground plane; it is the contact and ZMP
frame.

Geometry follows the Drillis & Contini proportions of body height ``H`` and the
segment masses, centres of mass and radii of gyration follow Dempster's data as
tabulated in Winter, *Biomechanics and Motor Control of Human Movement*
(Table 4.1, Fig. 4.1). The wearer's head, arms and trunk (HAT, 67.8 % of body
mass) sit in the pelvis link (a paraplegic wearer). The device mass is split
between a pelvis/backpack share and two legs; each leg share is split between
hip motor housings, thigh, shank, ankle and foot plate. No mesh files are used.

Names follow Pinocchio: ``model`` is the immutable description, ``data`` the
workspace; ``q`` (``nq = 19``) the configuration, ``v``/``a`` (``nv = 18``) the
velocity and acceleration, ``tau`` generalized forces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from prefopt.exceptions import InputDataError
from prefopt.validation import check_real

__all__ = [
    "JOINT_SUFFIXES",
    "ExoskeletonModel",
    "ExoskeletonSpec",
    "build_exoskeleton",
    "exoskeleton_urdf",
    "inertia_xml",
]

#: Joint names per leg, in kinematic order (prefix ``left_``/``right_``).
JOINT_SUFFIXES = (
    "hip_yaw",
    "hip_roll",
    "hip_pitch",
    "knee",
    "ankle_pitch",
    "ankle_roll",
)
_AXES = {"hip_yaw": "0 0 1", "hip_roll": "1 0 0", "ankle_roll": "1 0 0"}


def _dyadic(x: float) -> float:
    """Round a length to a multiple of 2**-20 m (about 1e-6 m).

    Such numbers are exact in float32, so pytorch-kinematics (which parses URDF
    offsets in float32) and Pinocchio build identical kinematics.
    """
    return round(x * 2**20) / 2**20


def _default_limits() -> dict[str, tuple[float, float, float, float]]:
    # (lower rad, upper rad, velocity rad/s, effort N m) per joint kind: the
    # device limits of prefopt.robots.device (cited there)
    from prefopt.robots.device import DEVICE_LIMITS

    return dict(DEVICE_LIMITS)


@dataclass(frozen=True)
class ExoskeletonSpec:
    """Wearer and device parameters of the exoskeleton model.

    Args:
        height: Wearer body height ``H`` (m), in ``(0, 3]``.
        body_mass: Wearer mass (kg), positive.
        device_mass: Exoskeleton mass (kg), positive.
        pelvis_share: Fraction of the device mass in the pelvis/backpack; the
            rest is split equally between the legs.
        foot_length: Foot-plate length (m); the support rectangle.
        foot_width: Foot-plate width (m).
        joint_limits: Per joint kind (``JOINT_SUFFIXES``), ``(lower, upper,
            velocity, effort)`` in rad, rad/s and N m.
        friction: Coulomb friction coefficient of the foot-ground contact.
    """

    height: float = 1.75
    body_mass: float = 70.0
    device_mass: float = 70.0
    pelvis_share: float = 0.4
    foot_length: float = 0.26
    foot_width: float = 0.14
    joint_limits: dict[str, tuple[float, float, float, float]] = field(
        default_factory=_default_limits
    )
    friction: float = 0.7

    def __post_init__(self) -> None:
        names = ("height", "body_mass", "device_mass", "foot_length", "foot_width")
        check_real(**{k: getattr(self, k) for k in (*names, "pelvis_share", "friction")})
        for name in ("height", "body_mass", "device_mass", "foot_length"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputDataError(f"Expected a positive finite {name}, got {value}.")
        if not self.height <= 3.0:
            raise InputDataError(f"Expected height <= 3 m, got {self.height}.")
        if not (math.isfinite(self.foot_width) and self.foot_width > 0):
            raise InputDataError(
                f"Expected a positive finite foot_width, got {self.foot_width}."
            )
        if not 0.0 <= self.pelvis_share < 1.0:
            raise InputDataError(
                f"Expected pelvis_share in [0, 1), got {self.pelvis_share}."
            )
        if not (math.isfinite(self.friction) and self.friction > 0):
            raise InputDataError(f"Expected positive friction, got {self.friction}.")
        missing = set(JOINT_SUFFIXES) - set(self.joint_limits)
        if missing:
            raise InputDataError(f"joint_limits lacks entries for {sorted(missing)}.")
        extra = set(self.joint_limits) - set(JOINT_SUFFIXES)
        if extra:
            raise InputDataError(
                f"joint_limits has unknown joint kinds {sorted(extra)}; "
                f"expected {list(JOINT_SUFFIXES)}."
            )
        for kind, limits in self.joint_limits.items():
            lo, hi, velocity, effort = (float(v) for v in limits)
            if not all(math.isfinite(v) for v in (lo, hi, velocity, effort)):
                raise InputDataError(f"joint_limits[{kind!r}] must be finite, got {limits}.")
            if not (lo < hi and velocity > 0 and effort > 0):
                raise InputDataError(
                    f"joint_limits[{kind!r}] must be (lower < upper, velocity > 0, "
                    f"effort > 0), got {limits}."
                )

    @property
    def total_mass(self) -> float:
        """Wearer plus device mass (kg)."""
        return self.body_mass + self.device_mass

    @property
    def thigh_length(self) -> float:
        """Greater trochanter to knee, ``0.245 H`` (m)."""
        return _dyadic(0.245 * self.height)

    @property
    def shank_length(self) -> float:
        """Knee to ankle, ``0.246 H`` (m)."""
        return _dyadic(0.246 * self.height)

    @property
    def ankle_height(self) -> float:
        """Ankle joint above the sole, ``0.039 H`` (m)."""
        return _dyadic(0.039 * self.height)

    @property
    def hip_width(self) -> float:
        """Distance between the hip joint centres, ``0.191 H`` (m)."""
        return _dyadic(0.191 * self.height)


def inertia_xml(inertia: pin.Inertia) -> str:
    """The URDF ``<inertial>`` element of a Pinocchio inertia (mass, CoM, tensor)."""
    c = inertia.lever
    i = inertia.inertia
    return (
        f'<inertial><origin xyz="{c[0]:.12g} {c[1]:.12g} {c[2]:.12g}" rpy="0 0 0"/>'
        f'<mass value="{inertia.mass:.12g}"/>'
        f'<inertia ixx="{i[0, 0]:.12g}" ixy="{i[0, 1]:.12g}" ixz="{i[0, 2]:.12g}" '
        f'iyy="{i[1, 1]:.12g}" iyz="{i[1, 2]:.12g}" izz="{i[2, 2]:.12g}"/>'
        "</inertial>"
    )


def _rod(mass: float, length: float, radius: float, centre_z: float) -> pin.Inertia:
    """Uniform rod along z centred at ``(0, 0, centre_z)``."""
    transverse = mass * (length**2 / 12.0 + radius**2 / 4.0)
    axial = mass * radius**2 / 2.0
    inertia = np.diag([transverse, transverse, axial])
    return pin.Inertia(mass, np.array([0.0, 0.0, centre_z]), inertia)


def _segment(mass: float, length: float, com: float, rho: float) -> pin.Inertia:
    """A Dempster segment hanging down from its proximal joint."""
    transverse = mass * (rho * length) ** 2
    inertia = np.diag([transverse, transverse, 0.1 * transverse])
    return pin.Inertia(mass, np.array([0.0, 0.0, -com * length]), inertia)


def _box(
    mass: float, size: tuple[float, float, float], centre: np.ndarray
) -> pin.Inertia:
    x, y, z = size
    inertia = mass / 12.0 * np.diag([y**2 + z**2, x**2 + z**2, x**2 + y**2])
    return pin.Inertia(mass, centre, inertia)


def _leg_links(spec: ExoskeletonSpec) -> dict[str, pin.Inertia]:
    """Link inertias of one leg (in the link frames, which sit at the joints)."""
    m_body, h = spec.body_mass, spec.height
    thigh, shank, ankle = spec.thigh_length, spec.shank_length, spec.ankle_height
    leg = (1.0 - spec.pelvis_share) * spec.device_mass / 2.0
    # device leg share: hip motors 20 %, then pro rata to the human segment masses
    motor = 0.1 * leg
    rest = leg - 2.0 * motor - 0.05 * leg
    seg = np.array([0.100, 0.0465, 0.0145])
    d_thigh, d_shank, d_foot = rest * seg / seg.sum()
    foot_len = 0.152 * h
    return {
        "hip_yaw_link": _rod(motor, 0.12, 0.06, 0.0),
        "hip_roll_link": _rod(motor, 0.12, 0.06, 0.0),
        "thigh": _segment(0.100 * m_body, thigh, 0.433, 0.323)
        + _rod(d_thigh, thigh, 0.06, -0.5 * thigh),
        "shank": _segment(0.0465 * m_body, shank, 0.433, 0.302)
        + _rod(d_shank, shank, 0.05, -0.5 * shank),
        "ankle_pitch_link": _rod(0.05 * leg, 0.08, 0.04, 0.0),
        "foot": pin.Inertia(
            0.0145 * m_body,
            np.array([0.25 * foot_len, 0.0, -0.5 * ankle]),
            np.diag([1.0, 1.0, 1.0]) * 0.0145 * m_body * (0.475 * foot_len) ** 2,
        )
        + _box(
            d_foot,
            (spec.foot_length, spec.foot_width, 0.02),
            np.array([0.0, 0.0, -ankle + 0.01]),
        ),
    }


def _pelvis_inertia(spec: ExoskeletonSpec) -> pin.Inertia:
    h = spec.height
    hat_mass = 0.678 * spec.body_mass
    hat_length = 0.288 * h  # greater trochanter to glenohumeral joint
    hat = _segment(hat_mass, hat_length, -0.37, 0.496)  # CoM above the hips
    backpack = _box(
        spec.pelvis_share * spec.device_mass,
        (0.25, 0.40, 0.35),
        np.array([-0.12, 0.0, 0.12]),
    )
    return hat + backpack


def exoskeleton_urdf(spec: ExoskeletonSpec | None = None) -> str:
    """Write the URDF string of the exoskeleton-plus-wearer model.

    Args:
        spec: Wearer and device parameters; defaults to ``ExoskeletonSpec()``.

    Returns:
        The URDF as an XML string (no meshes, no transmissions). The root link is
        ``pelvis``; add a free flyer when building a floating-base model.
    """
    spec = ExoskeletonSpec() if spec is None else spec
    links = _leg_links(spec)
    parts = ['<?xml version="1.0"?>', '<robot name="prefopt_exoskeleton">']
    parts.append(f'<link name="pelvis">{inertia_xml(_pelvis_inertia(spec))}</link>')
    chain = [
        ("hip_yaw", "pelvis", "hip_yaw_link", None),
        ("hip_roll", "hip_yaw_link", "hip_roll_link", 0.0),
        ("hip_pitch", "hip_roll_link", "thigh", 0.0),
        ("knee", "thigh", "shank", -spec.thigh_length),
        ("ankle_pitch", "shank", "ankle_pitch_link", -spec.shank_length),
        ("ankle_roll", "ankle_pitch_link", "foot", 0.0),
    ]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for joint, parent, child, dz in chain:
            parent_name = parent if parent == "pelvis" else f"{side}_{parent}"
            child_name = f"{side}_{child}"
            parts.append(
                f'<link name="{child_name}">{inertia_xml(links[child])}</link>'
            )
            offset = (0.0, sign * spec.hip_width / 2, 0.0) if dz is None else (0, 0, dz)
            xyz = " ".join(repr(float(c)) for c in offset)  # exact round trip
            lo, hi, vel, eff = spec.joint_limits[joint]
            if joint in ("hip_yaw", "hip_roll", "ankle_roll") and side == "right":
                lo, hi = -hi, -lo  # mirror the lateral joints
            parts.append(
                f'<joint name="{side}_{joint}" type="revolute">'
                f'<parent link="{parent_name}"/><child link="{child_name}"/>'
                f'<origin xyz="{xyz}" rpy="0 0 0"/>'
                f'<axis xyz="{_AXES.get(joint, "0 1 0")}"/>'
                f'<limit lower="{lo:.12g}" upper="{hi:.12g}" '
                f'velocity="{vel:.12g}" effort="{eff:.12g}"/></joint>'
            )
        parts.append(f'<link name="{side}_sole"/>')
        parts.append(
            f'<joint name="{side}_sole_joint" type="fixed">'
            f'<parent link="{side}_foot"/><child link="{side}_sole"/>'
            f'<origin xyz="0 0 {-spec.ankle_height!r}" rpy="0 0 0"/></joint>'
        )
    parts.append("</robot>")
    return "\n".join(parts)


@dataclass(frozen=True, eq=False)
class ExoskeletonModel:
    """A built exoskeleton: Pinocchio model, URDF and the indices a gait needs.

    Attributes:
        spec: The parameters it was built from.
        urdf: The URDF string (shared with the pytorch-kinematics chain).
        model: Pinocchio model with a free-flyer base (``nq = 19``, ``nv = 18``).
        joint_names: The 12 actuated joint names in Pinocchio's ``v`` order.
        sole_frames: Frame ids of ``(left_sole, right_sole)``.
        pelvis_frame: Frame id of the pelvis body.
    """

    spec: ExoskeletonSpec
    urdf: str
    model: pin.Model
    joint_names: tuple[str, ...]
    sole_frames: tuple[int, int]
    pelvis_frame: int

    @property
    def total_mass(self) -> float:
        """Mass of the model (kg), from Pinocchio's inertias."""
        return float(pin.computeTotalMass(self.model))

    @property
    def lower_limits(self) -> np.ndarray:
        """Joint position lower limits, shape ``12``."""
        return np.asarray(self.model.lowerPositionLimit[7:], dtype=np.float64)

    @property
    def upper_limits(self) -> np.ndarray:
        """Joint position upper limits, shape ``12``."""
        return np.asarray(self.model.upperPositionLimit[7:], dtype=np.float64)

    @property
    def velocity_limits(self) -> np.ndarray:
        """Joint velocity limits, shape ``12``."""
        return np.asarray(self.model.velocityLimit[6:], dtype=np.float64)

    @property
    def effort_limits(self) -> np.ndarray:
        """Joint torque limits, shape ``12``."""
        return np.asarray(self.model.effortLimit[6:], dtype=np.float64)

    def leg_slice(self, side: str) -> slice:
        """The 6 entries of the joint vector (``v[6:]`` order) of one leg."""
        first = self.joint_names.index(f"{side}_hip_yaw")
        return slice(first, first + 6)


def build_exoskeleton(spec: ExoskeletonSpec | None = None) -> ExoskeletonModel:
    """Build the floating-base Pinocchio model of the exoskeleton plus wearer.

    Args:
        spec: Wearer and device parameters; defaults to ``ExoskeletonSpec()``.

    Returns:
        The :class:`ExoskeletonModel`. Create workspaces with
        ``exo.model.createData()``.
    """
    spec = ExoskeletonSpec() if spec is None else spec
    urdf = exoskeleton_urdf(spec)
    model = pin.buildModelFromXML(urdf, pin.JointModelFreeFlyer())
    names = tuple(str(n) for n in model.names[2:])
    expected = [f"{s}_{j}" for s in ("left", "right") for j in JOINT_SUFFIXES]
    if sorted(names) != sorted(expected):  # pragma: no cover - URDF invariant
        raise RuntimeError(f"Unexpected joints {names}.")
    soles = (model.getFrameId("left_sole"), model.getFrameId("right_sole"))
    return ExoskeletonModel(
        spec=spec,
        urdf=urdf,
        model=model,
        joint_names=names,
        sole_frames=(int(soles[0]), int(soles[1])),
        pelvis_frame=int(model.getFrameId("pelvis")),
    )
