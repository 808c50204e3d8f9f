"""Reference policies acting through ``compute_action(obs)``: the paper's PETM, fixed-period, always, never."""

from agents.policies import (
    REFERENCE_POLICIES,
    AlwaysPolicy,
    FixedPeriodPolicy,
    NeverPolicy,
    PETMPolicy,
    ReferencePolicy,
    make_reference_policy,
)

__all__ = [
    "REFERENCE_POLICIES",
    "AlwaysPolicy",
    "FixedPeriodPolicy",
    "NeverPolicy",
    "PETMPolicy",
    "ReferencePolicy",
    "make_reference_policy",
]
