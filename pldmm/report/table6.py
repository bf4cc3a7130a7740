"""Behavior data beside Table 6 (B.1.5): a dataset's per-task returns and lengths next to the
paper's row for its setting and data quality.

Table 6's "environment 1-5" are the five training tasks of Table 5 in order; a training task
of ours is set beside environment k when its parameter equals Table 5's k-th training value
(so a ``[tasks]`` table that moves the tasks leaves those cells empty). The average trajectory
length is compared over the training tasks, which is what Table 6 averages ("across all 100
times", B.1.5 iii).
"""

from __future__ import annotations

import math

from pldmm_offline import paper


def beside_table6(tasks_doc: dict) -> dict:
    """The comparison for a dataset's ``tasks.json`` document (``provenance`` + ``tasks``).

    Returns ``{"setting", "quality", "paper": None, "why"}`` when the paper has no row for the
    data, else the paper's row, one entry per training task (ours: ``return_mean``,
    ``length_mean``; the paper's: ``paper_env``, ``paper_return``) and both mean lengths.
    """
    prov = tasks_doc.get("provenance", {})
    setting, quality = prov.get("family"), prov.get("quality")
    out: dict = {"setting": setting, "quality": quality}
    row = paper.table6(str(setting), str(quality))
    if row is None:
        why = (
            f"Table 6 has no row for {setting!r} at quality {quality!r}"
            f" (its settings: {', '.join(paper.SETTINGS)}; qualities: {', '.join(paper.QUALITIES)})"
        )
        return {**out, "paper": None, "why": why}
    t5 = paper.table5(str(setting))
    train_values = t5.train_params if t5 is not None else ()
    tasks, episodes, steps = [], 0, 0
    for t in tasks_doc.get("tasks", []):
        if t.get("split") != "train":
            continue
        values = list(t["params"].values())
        env = next(
            (
                k
                for k, v in enumerate(train_values, 1)
                if len(values) == 1 and math.isclose(float(values[0]), v, rel_tol=1e-9)
            ),
            None,
        )
        n, transitions = int(t["episodes"]), int(t["transitions"])
        episodes, steps = episodes + n, steps + transitions
        tasks.append(
            {
                "task_id": t["task_id"],
                "params": t["params"],
                "return_mean": t["return_mean"],
                "length_mean": transitions / n if n else None,
                "paper_env": env,
                "paper_return": row.env_returns[env - 1] if env is not None else None,
            }
        )
    return {
        **out,
        "paper": {"env_returns": list(row.env_returns), "avg_traj_len": row.avg_traj_len},
        "tasks": tasks,
        "length_mean": steps / episodes if episodes else None,
        "paper_avg_traj_len": row.avg_traj_len,
    }
