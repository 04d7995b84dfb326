"""Time one exoskeleton gait evaluation (target: <= 5 ms on one core).

Run by hand, not as a test::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_gait.py [--repeats 200]

It prints the median wall and CPU time of: generating a gait (closed-form leg IK plus
the CoM iteration), the inverse dynamics, impact, COT and margins, the full
evaluation, the heel strike and the double-support wrench split alone, and,
for comparison, the same gait's IK solved by the whole-body damped-Newton IK in
Pinocchio (warm-started knot to knot). Ratios are against the 5 ms target.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import pinocchio as pin
import torch

from prefopt.robots import (
    GaitEvaluator,
    GaitParameters,
    IKTarget,
    build_exoskeleton,
    whole_body_ik,
)
from prefopt.robots.contact import friction_pyramid, split_contact_wrench
from prefopt.robots.impact import (
    contact_jacobian,
    heel_strike,
    point_jacobian,
    rigid_heel_strike,
)
from prefopt.robots.kinematics import pelvis_rotation

TARGET_MS = 5.0


def _median_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall time and median CPU time of this process (ms).

    On a shared machine the wall time includes preemption by other processes;
    the CPU time (``time.process_time``) does not.
    """
    fn()  # warm up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - start_cpu)
        wall.append(time.perf_counter() - start)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    exo = build_exoskeleton()
    evaluator = GaitEvaluator(exo)
    gen = torch.Generator().manual_seed(0)
    gaits = [
        GaitParameters.from_normalized(x)
        for x in torch.rand(16, 6, generator=gen, dtype=torch.float64)
    ]
    cycle = iter(range(10**9))

    def pick() -> GaitParameters:
        return gaits[next(cycle) % len(gaits)]

    gait = evaluator.generator.generate(gaits[0])
    rows = {
        "build model (URDF -> Pinocchio)": _median_ms(build_exoskeleton, 20),
        "generate gait (IK, v, a)": _median_ms(
            lambda: evaluator.generator.generate(pick()), args.repeats
        ),
        "dynamics + COT + margins": _median_ms(
            lambda: evaluator.evaluate_gait(gait), args.repeats
        ),
        "full gait evaluation": _median_ms(
            lambda: evaluator.evaluate(pick()), args.repeats
        ),
    }
    # the two new physics pieces on their own: the heel strike and the split
    model, work = exo.model, exo.model.createData()
    J_sole = contact_jacobian(model, work, gait.q[-1], [exo.sole_frames[1]])
    J_both = contact_jacobian(model, work, gait.q[-1], exo.sole_frames[::-1])
    rows["heel strike, joints free (used)"] = _median_ms(
        lambda: heel_strike(model, work, gait.q[-1], gait.v[-1], J_both), args.repeats
    )
    J_hs = point_jacobian(J_sole, np.zeros(3))  # the landing sole's centre
    rows["heel strike, joints rigid"] = _median_ms(
        lambda: rigid_heel_strike(model, work, gait.q[-1], gait.v[-1], J_hs), args.repeats
    )
    ds = gait.in_double_support
    tau_b = np.array([pin.rnea(model, work, q, v, a)[:6] for q, v, a in
                      zip(gait.q[ds], gait.v[ds], gait.a[ds], strict=True)])  # fmt: skip
    J_ds = np.stack([contact_jacobian(model, work, q, exo.sole_frames).reshape(2, 6, -1)
                     for q in gait.q[ds]])  # fmt: skip
    G = friction_pyramid(exo.spec.foot_length, exo.spec.foot_width, exo.spec.friction)
    rows[f"double-support split ({int(ds.sum())} knots)"] = _median_ms(
        lambda: split_contact_wrench(tau_b, J_ds, G), args.repeats
    )
    # comparison: whole-body damped Newton per knot, warm-started knot to knot
    data = exo.model.createData()
    _, _, roll, pitch = evaluator.generator.references(gait.params, gait.t)
    R = pelvis_rotation(roll, pitch)
    targets = [
        IKTarget(
            pin.SE3(np.eye(3), gait.stance_sole),
            pin.SE3(np.eye(3), gait.swing_sole_ref[k]),
            gait.com_ref[k],
            R[k],
        )
        for k in range(gait.t.size)
    ]

    def newton() -> None:
        q = gait.q[0]
        for target in targets:
            q, _, _ = whole_body_ik(exo, data, q, target, tol=1e-8)

    rows["IK by whole-body damped Newton"] = _median_ms(
        newton, max(args.repeats // 10, 5)
    )
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    print(f"gait evaluation, {gait.t.size} knots, OMP_NUM_THREADS={threads}")
    print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    header = f"{'what':36s} {'wall ms':>9s} {'cpu ms':>9s} {'cpu / 5 ms':>11s}"
    print(header)
    for name, (wall, cpu) in rows.items():
        print(f"{name:36s} {wall:9.3f} {cpu:9.3f} {cpu / TARGET_MS:11.2f}")


if __name__ == "__main__":
    main()
