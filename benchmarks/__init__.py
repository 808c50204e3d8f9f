"""petic-env benchmarks: ``python -m benchmarks`` (or ``petic bench``) writes ``docs/benchmarks.md``.

Every comparison runs in one process and alternates its contenders round by
round (the machine is shared, so absolute numbers are noisy; ratios of medians
measured side by side are what the targets judge). See ``docs/benchmarks.md``.
"""

from benchmarks.harness import Comparison, alternate, machine_description

__all__ = ["Comparison", "alternate", "machine_description"]
