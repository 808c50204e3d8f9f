"""Adapters for RL libraries that need more than the PettingZoo/Gymnasium API (``docs/integrations.md``).

Each module imports its library lazily and needs its optional extra:
:mod:`~petic_env.integrations.torchrl` (``[torchrl]``), :mod:`~petic_env.integrations.benchmarl`
(``[benchmarl]``, its own environment), :mod:`~petic_env.integrations.skrl` (``[skrl]``),
:mod:`~petic_env.integrations.tianshou` (``[tianshou]``) and :mod:`~petic_env.integrations.agilerl`
(``[agilerl]``, its own environment).
"""
