"""benchmarks/accuracy.py: argument errors and the markdown table (the training itself is the svi CLI,
tested in test_svi.py; the full benchmark runs for hours)."""
from __future__ import annotations

import os
import subprocess
import sys

from benchmarks.accuracy import PAPER, markdown


def test_unknown_scene_exits_2_with_one_line():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "benchmarks.accuracy", "--scenes", "zara1,mars"],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "mars" in proc.stderr


def _row(scene, ade, fde, units="m"):
    m = {"ade": ade, "fde": fde, "collision": 0.01, "collision_gt": 0.0, "cov95": 0.96, "nll_kde": 0.7}
    return {"scene": scene, "units": units, "bnsp": m, "goal_line": {"ade": ade + 0.02, "fde": fde},
            "baselines": {"cv": {"ade": 0.5, "fde": 1.1}, "cv-sampled": {"ade": 0.4, "fde": 0.8}},
            "paper": PAPER[scene], "paper_nsp_sfm": PAPER[scene], "paper_collision": 0.0, "train_wall_s": 600.0,
            "oracle_goals (ORACLE)": {"ade": 0.09, "fde": 0.01}}


def test_markdown_states_protocol_average_and_oracles():
    rows = {s: _row(s, 0.2 + i / 100, 0.35) for i, s in enumerate(("eth", "hotel", "univ", "zara1", "zara2"))}
    res = {"rows": rows, "eth_ucy_average": None, "commit": "abc1234", "budget": "quick", "command": "x",
           "machine": "test", "wall_time_s": 60.0}
    from benchmarks.accuracy import collect  # noqa: F401  (import check)

    md = markdown({**res, "eth_ucy_average": {"bnsp.ade": 0.22, "bnsp.fde": 0.35, "goal_line.ade": 0.24,
                                                "goal_line.fde": 0.35, "cv.ade": 0.5, "cv.fde": 1.1,
                                                "cvs.ade": 0.4, "cvs.fde": 0.8}})
    assert "commit `abc1234`, budget `quick`" in md and "predicted" in md and "validation split only" in md
    assert "**0.220/0.350**" in md and "ORACLE goals" in md
    partial = markdown({**res, "rows": {"zara1": rows["zara1"]}})
    assert "not computed: eth, hotel, univ, zara2 not run" in partial
