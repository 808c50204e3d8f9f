"""Shared settings and strategies of the property-based (hypothesis) tests ``tests/test_fuzz_*.py``.

The default profile is small and derandomized, so the default test run stays fast and the same on
every machine (a loaded 2-core one included: no deadline). ``PETIC_FUZZ=N`` selects a random profile
of ``N`` examples per test (``1``: 3000) for a real fuzzing session (``PETIC_FUZZ=1 pytest tests/test_fuzz_*.py``).
"""

from __future__ import annotations

import math
import os
import string

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

settings.register_profile("petic-ci", max_examples=60, deadline=None, derandomize=True, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
_N = int(os.environ.get("PETIC_FUZZ") or 0)
settings.register_profile("petic-fuzz", max_examples=3000 if _N == 1 else max(_N, 1), deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
PROFILE = "petic-fuzz" if os.environ.get("PETIC_FUZZ") else "petic-ci"


def fuzz_settings(max_examples: int | None = None) -> settings:
    """The active profile, with ``max_examples`` for the default (CI) profile."""
    base = settings.get_profile(PROFILE)
    if PROFILE == "petic-ci" and max_examples is not None:
        return settings(base, max_examples=max_examples)
    return base


NUMBERS = st.one_of(st.integers(-10, 10), st.integers(-10 ** 30, 10 ** 30),
                    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-320, 1e308]))
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=6))

#: JSON/YAML-like values: what a scenario file can hold.
JSONISH = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                        st.dictionaries(st.text(max_size=5), inner, max_size=4)),
                       max_leaves=20)

#: Safe text for command-line values: no path separators, so a value used as a path stays in the
#: working directory of the test.
SAFE_TEXT = st.text(alphabet=string.ascii_letters + string.digits + "-_.:=,+ ", max_size=8)


def is_finite_array(a) -> bool:  # noqa: ANN001
    import numpy as np

    arr = np.asarray(a, dtype=np.float64)
    return bool(np.all(np.isfinite(arr)))


def finite(x: float) -> bool:
    return math.isfinite(float(x))
