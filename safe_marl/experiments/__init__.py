"""Studies and reproductions, each a ``python -m safe_marl.experiments.NAME`` command: ``stress``
(safety and task cost of the shield), ``robustness`` (pursuers, sensing radius, delay),
``report`` (Table I and Figs. 4-7 from a multirun) and ``bench`` (throughput)."""
