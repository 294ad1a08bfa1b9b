"""Scratch: the product's recovery fit with the observation scale learned (BNSPConfig.learn_sigma_obs).

Usage (from the repository root, at the commit that added it): python docs/measurements/recovery_guide/rec_sigma.py STEPS OUT_DIR
"""
import json, sys
from dataclasses import replace
from pathlib import Path
import torch
import benchmarks.recovery as R
from inference.config import TrainConfig
torch.set_num_threads(1)
steps, out = int(sys.argv[1]), Path(sys.argv[2]); out.mkdir(parents=True, exist_ok=True)
tc = TrainConfig(lr_goal_offset=0.01)
tc = replace(tc, model=replace(tc.model, learn_sigma_obs=True))
res = R.fit_recovery(steps, out=out, progress=False, tc=tc)
m = res.pop("_model")
pub = {k: v for k, v in res.items() if not k.startswith("_")}
pub["sigma_obs"] = m.log_sigma_obs.exp().tolist()
(out / "recovery.json").write_text(json.dumps(pub, indent=1))
print(json.dumps({k: pub[k] for k in ("q_k_env", "population", "k_goal_learned_mean_all_steps", "k_col_learned_mean",
                                      "k_col_interval90", "k_env_in_interval90", "sigma_obs")}, indent=1))
