"""Sample-site names and plate dimensions, defined once (DESIGN section 4).

Per-step sites are named ``<name>_<t>`` with ``t = 1..F`` (``k_goal_1`` ... ``k_goal_12``).

Plates (rightmost batch dims; a leading sample dim of ``Predictive(parallel=True)`` sits left of them):

=============  ====  ==========================================
plate          dim   size
=============  ====  ==========================================
``windows``    -3    W scene windows (subsampled, scaled N/B)
``agents``     -2    A agents per window (masked padding)
``neighbours`` -1    N neighbour slots of each agent (masked)
=============  ====  ==========================================

Sites outside the neighbour plate carry a size-1 rightmost dim, e.g. ``k_goal_t``: [W, A, 1].
"""
from __future__ import annotations

K_ENV = "k_env"
K_GOAL = "k_goal"
K_COL = "k_col"
Z_RESIDUAL = "z_residual"
POS = "pos"
OVERLAP = "overlap"  # the optional soft non-overlap factor of training (BNSPConfig.overlap_weight)
GOAL = "goal"

WINDOWS_PLATE, WINDOWS_DIM = "windows", -3
AGENTS_PLATE, AGENTS_DIM = "agents", -2
NEIGHBOURS_PLATE, NEIGHBOURS_DIM = "neighbours", -1
MAX_PLATE_NESTING = 3


def step_site(name: str, t: int) -> str:
    """``step_site(K_GOAL, 3) == "k_goal_3"`` (t counts future steps from 1)."""
    return f"{name}_{t}"

RESIDUAL = "residual"  # observed one-step residual r_t of phase 2 (models.residual)
LOC = "loc"            # deterministic rolled-out position p_t (noise-free), recorded when forecasting
