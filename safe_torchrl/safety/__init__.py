"""The HOCBF safety layer: exact differentiable QP, barrier rows (discrete- and continuous-time), TensorDict module, transform."""

from safe_torchrl.safety.qp import QPSolution, kkt_residual, solve_qp, solve_qp_full
from safe_torchrl.safety.bodies import Barrier, Boxes, ConvexBarrier, Discs, HalfSpaces, Movers, Polygons, Segments
from safe_torchrl.safety.barriers import continuous_margin_needed, gains_from_poles, hocbf_rows, row_count
from safe_torchrl.safety.discrete import StepModel, discrete_rows, stopping_barriers
from safe_torchrl.safety.keys import ShieldKeys
from safe_torchrl.safety.layer import DEFAULT_ESCAPE_DISTANCE, DEFAULT_POLES, DEFAULT_SLACK_WEIGHT, HOCBFSafetyLayer
from safe_torchrl.safety.transform import HOCBFSafetyTransform

__all__ = [
    "QPSolution",
    "kkt_residual",
    "solve_qp",
    "solve_qp_full",
    "gains_from_poles",
    "hocbf_rows",
    "continuous_margin_needed",
    "StepModel",
    "discrete_rows",
    "stopping_barriers",
    "row_count",
    "DEFAULT_POLES",
    "DEFAULT_ESCAPE_DISTANCE",
    "DEFAULT_SLACK_WEIGHT",
    "ShieldKeys",
    "Barrier",
    "ConvexBarrier",
    "HalfSpaces",
    "Boxes",
    "Discs",
    "Polygons",
    "Segments",
    "Movers",
    "HOCBFSafetyLayer",
    "HOCBFSafetyTransform",
]
