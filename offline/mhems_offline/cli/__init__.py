"""The offline commands, one module per command group: ``dp`` (``mhems solve``, ``paper``,
``converge``, ``tradeoff``), ``causal`` (``train``, ``evaluate``, ``preview``, ``causal``),
``sweep`` and ``identify``. They share ``mhems.cli_support`` (guard, parse, progress). The
top floor of the package: it may import every concern folder; nothing below imports it.
"""
