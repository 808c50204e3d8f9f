"""Reference policies acting through ``compute_action(obs)``: the paper's PETM (also with explicit and mixed
thresholds), burst-then-PETM, the time-scheduled PETM, the dynamic (Girard) trigger, fixed-period, always, never."""

from agents.policies import (
    REFERENCE_POLICIES,
    AlwaysPolicy,
    BurstPolicy,
    DynamicPETMPolicy,
    FixedPeriodPolicy,
    MixedPETMPolicy,
    NeverPolicy,
    PETMPolicy,
    ReferencePolicy,
    ScheduledPETMPolicy,
    make_reference_policy,
    parse_policy_name,
)

__all__ = [
    "REFERENCE_POLICIES",
    "AlwaysPolicy",
    "BurstPolicy",
    "DynamicPETMPolicy",
    "FixedPeriodPolicy",
    "MixedPETMPolicy",
    "NeverPolicy",
    "PETMPolicy",
    "ReferencePolicy",
    "ScheduledPETMPolicy",
    "make_reference_policy",
    "parse_policy_name",
]
