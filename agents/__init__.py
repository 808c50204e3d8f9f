"""Reference policies acting through ``compute_action(obs)``: the paper's PETM (also with explicit and mixed
thresholds), burst-then-PETM, fixed-period, always, never."""

from agents.policies import (
    REFERENCE_POLICIES,
    AlwaysPolicy,
    BurstPolicy,
    FixedPeriodPolicy,
    MixedPETMPolicy,
    NeverPolicy,
    PETMPolicy,
    ReferencePolicy,
    make_reference_policy,
    parse_policy_name,
)

__all__ = [
    "REFERENCE_POLICIES",
    "AlwaysPolicy",
    "BurstPolicy",
    "FixedPeriodPolicy",
    "MixedPETMPolicy",
    "NeverPolicy",
    "PETMPolicy",
    "ReferencePolicy",
    "make_reference_policy",
    "parse_policy_name",
]
