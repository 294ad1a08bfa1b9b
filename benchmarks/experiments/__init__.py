"""The paper's experiments as commands (paper Sec. 4.3, 4.6, 4.7; Tables 5, 8, 9; Figs. col_rate, col_number).

=============================================  =====================================================
``python -m benchmarks.experiments.cross_scene``      ETH/UCY -> SDD and SDD -> ETH/UCY (Table 5)
``python -m benchmarks.experiments.simulation``       the trained model as a crowd simulator on coupa_0
``python -m benchmarks.experiments.data_efficiency``  25% / 50% / 100% of the SDD training windows (Table 8)
``python -m benchmarks.experiments.ablations``        force and uncertainty switches (Table 9)
=============================================  =====================================================

Each takes ``--budget smoke|quick|default`` (:data:`benchmarks.experiments.common.BUDGETS`), prints its
progress and writes ``<name>.json``, ``<name>.png`` and ``<name>.md`` to ``benchmarks/results/experiments/``.
Training runs go to ``runs/experiments/`` and are shared between experiments (the SDD model of one
budget and seed is trained once and reused by all four).
"""
