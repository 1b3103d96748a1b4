"""The gate's two parameters, checked in one place for every command and the Python API."""

from __future__ import annotations

import math

import numpy as np

from .metrics import threshold_for_precision

DEFAULT_GATE = 0.5  # without --gate/--target-precision: accept when γ says "more likely right"


def check_gate(gate: float | None) -> None:
    """γ0 must be a number in [0, 1] (γ is a probability); None means "not given"."""
    if gate is not None and not (isinstance(gate, int | float) and math.isfinite(gate)
                                 and 0.0 <= gate <= 1.0):
        raise ValueError(f"--gate must be a number in [0, 1], got {gate!r}")


def check_target_precision(target: float | None) -> None:
    """A target precision must be in (0, 1]: 0 accepts anything, above 1 is unreachable."""
    if target is not None and not (isinstance(target, int | float) and math.isfinite(target)
                                   and 0.0 < target <= 1.0):
        raise ValueError(f"--target-precision must be a number in (0, 1], got {target!r}")


def gate_for_precision(gamma: np.ndarray, correct: np.ndarray, target: float) -> float:
    """γ0 for a target precision, from final poses' γ and correctness (a model's training
    queries, or an evaluation's): the smallest γ0 whose accepted poses reach `target`; +inf
    (accept nothing) when none does. The one definition every command uses."""
    check_target_precision(target)
    return threshold_for_precision(gamma, correct, target)


def resolve_gate(model, gate: float | None = None,
                 target_precision: float | None = None) -> float:
    """γ0: `gate` as given, or reaching `target_precision` on the model's training queries,
    or DEFAULT_GATE."""
    check_gate(gate)
    check_target_precision(target_precision)
    if gate is not None and target_precision is not None:
        raise ValueError("give --gate or --target-precision, not both")
    if gate is not None:
        return float(gate)
    if target_precision is not None:
        return model.gate_for_precision(target_precision)
    return DEFAULT_GATE
