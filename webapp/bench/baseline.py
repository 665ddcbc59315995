"""What the model benches share: the bare Pinocchio calls of one model update, the baseline
`model_update_us` and `control_step_us` are reported against (same model, same run), and
the percentiles they report."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

from control.chain_map import ChainState
from control.model import Robot


def pinocchio_update_calls(robot: Robot) -> Callable[[ChainState], None]:
    """A function making, for one chain state, exactly the Pinocchio calls `Robot.update`
    makes (on data of its own): all terms, the tip Jacobian, kinematics with ξ̈ = J̇m q̇, the
    tip placement and its classical acceleration."""
    model = robot.model
    data = model.createData()
    frame, world = model.getFrameId("tip"), pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def calls(chain: ChainState) -> None:
        pin.computeAllTerms(model, data, chain.xi, chain.xi_dot)
        pin.getFrameJacobian(model, data, frame, world)
        pin.forwardKinematics(model, data, chain.xi, chain.xi_dot, chain.xi_ddot_bias)
        pin.updateFramePlacement(model, data, frame)
        pin.getFrameClassicalAcceleration(model, data, frame, world)

    return calls


def percentiles_us(samples_s: list[float]) -> dict[str, float]:
    """p50 and p99 of durations [s], in µs."""
    arr = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99))}
