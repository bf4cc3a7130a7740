"""The evaluate stage's MPC return is a planner's: it must clearly beat random actions on the
same episodes, which a broken planner (random actions, a model it ignores, ties broken by
candidate order) cannot. ``mpc_return >= 1`` held for all of those: on CartPole every step pays
1, and at the session's tiny budget (horizon 3) the planner's return equals random actions'."""

import numpy as np
import torch

from pldmm.engine.context import seed_for
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm_offline.evaluation import episode_returns, stateless
from pldmm_offline.families import get_family


def random_actions(seed: int):
    g = torch.Generator().manual_seed(seed)
    return lambda obs: torch.randint(2, (obs.shape[0],), generator=g)


def test_mpc_outlasts_random_actions_on_the_same_episodes(tmp_path, tiny_doc):
    tiny_doc["collect"] = {"quality": "random", "train_trajectories": 20, "test_trajectories": 2}
    tiny_doc["train"]["steps"] = 500
    tiny_doc["tasks"] = {"test": [{"force": 10.0}, {"force": 13.0}]}
    tiny_doc["evaluate"] |= {"horizon": 15, "candidates": 64, "prediction_repeats": 1}
    spec = spec_from_dict(tiny_doc)
    result = run_pipeline(spec, Lake(tmp_path / "lake"), reporter=Reporter(False))
    ev, fam = spec.evaluate, get_family(spec.family)
    for i, row in enumerate(result.results):
        # the episodes evaluate planned on (same reset seeds per repeat), acted on at random
        chance = np.mean(
            [
                episode_returns(
                    fam,
                    row["params"],
                    stateless(random_actions(100 * i + r)),
                    ev.mpc_episodes,
                    seed_for(ev.seed, i, 2, r),
                    ev.max_episode_steps or None,
                ).mean()
                for r in range(ev.mpc_repeats)
            ]
        )
        assert chance < 40  # random CartPole: about 20 steps
        assert row["mpc_return"]["mean"] > 2 * chance, (row["param"], chance)
