"""Sub-commands of ``petic`` for the theory (check, synthesize, reproduce); registered by :mod:`petic_env.cli`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the theory sub-commands to the ``petic`` parser (none yet)."""
