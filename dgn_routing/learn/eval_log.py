"""One evaluation log for every trainer: a greedy evaluation on held-out seeds against
shortest-path-with-bandwidth-limit, written as ``log.csv``, TensorBoard scalars, the
``latest`` and ``best`` checkpoints, the step where the baseline was first matched, and
``summary.json`` at the end.

TensorBoard tags: ``eval/delay``, ``eval/throughput``, ``train/reward``, ``train/td_loss``,
``train/epsilon`` (DQN), ``perf/steps_per_s`` (x axis: environment steps, network-steps
summed over the parallel networks and members).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path

from ..core.policies import Policy, ShortestPathPolicy
from ..core.rollout import run_policy
from ..core.sim import Scenario
from ..core.topology import Topology
from .hparams import DQNConfig

__all__ = ["EvalLog", "selection_score"]

TAGS = (("eval/delay", "delay"), ("eval/throughput", "throughput"), ("train/reward", "reward"),
        ("train/td_loss", "td_loss"), ("train/epsilon", "epsilon"), ("perf/steps_per_s", "steps_per_s"))


def selection_score(row: dict, baseline: dict) -> tuple:
    """Lower is better: evaluations at or above the baseline's throughput first, ranked by
    delay; the rest by throughput (a low delay with packets left behind ranks last)."""
    if row["throughput"] >= baseline["throughput"] and row["delay"] == row["delay"]:
        return (0, row["delay"])
    return (1, -row["throughput"])


class EvalLog:
    """The log of one run under ``out``. ``extra`` names the trainer's own column (DQN's
    ``epsilon``, a population's ``best_member``). ``history`` and ``matched_at`` are a
    resumed run's (then the CSV is rewritten with them and TensorBoard purged from ``purge_step``)."""

    def __init__(self, out: Path, cfg: DQNConfig, eval_topology: Topology, scenario: Scenario, extra: str,
                 history: list[dict] | None = None, matched_at: dict | None = None,
                 purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter  # (tensorboard's import is slow; only trainers pay)

        self.out, self.cfg, self.eval_topology, self.scenario = out, cfg, eval_topology, scenario
        self.warmup = cfg.eval_steps // 5
        self.baseline = run_policy(eval_topology, scenario, ShortestPathPolicy(eval_topology), cfg.eval_steps,
                                   self.warmup, cfg.eval_envs, cfg.eval_seed).as_dict()
        self.history = list(history or [])
        self.matched_at = matched_at
        self.best_score = min((selection_score(h, self.baseline) for h in self.history), default=None)
        self.columns = ["step", "env_steps", "wall_s", extra, "reward", "td_loss", "steps_per_s", "delay",
                        "throughput", "delay_ci95", "throughput_ci95", "baseline_delay", "baseline_throughput"]
        self.csv_path = out / "log.csv"
        with self.csv_path.open("w", newline="") as f:  # a resumed run's rows past its state go
            w = csv.writer(f)
            w.writerow(self.columns)
            w.writerows([h.get(c) for c in self.columns] for h in self.history)
        self.writer = SummaryWriter(str(out / "tb"), purge_step=purge_step)

    def evaluate(self, policy: Policy, **train_row) -> dict:
        """Evaluate ``policy`` greedily and log a row: ``train_row`` gives ``step``,
        ``env_steps``, ``wall_s``, the extra column, ``reward``, ``td_loss``, ``steps_per_s``."""
        ev = run_policy(self.eval_topology, self.scenario, policy, self.cfg.eval_steps, self.warmup,
                        self.cfg.eval_envs, self.cfg.eval_seed).as_dict()
        row = {**train_row, "delay": ev["mean_delay"], "throughput": ev["throughput"],
               "delay_ci95": ev["ci95"]["mean_delay"], "throughput_ci95": ev["ci95"]["throughput"],
               "baseline_delay": self.baseline["mean_delay"], "baseline_throughput": self.baseline["throughput"]}
        self.history.append(row)
        with self.csv_path.open("a", newline="") as f:
            csv.writer(f).writerow([row[c] for c in self.columns])
        for tag, key in TAGS:
            value = row.get(key)
            if value is not None and not (isinstance(value, float) and math.isnan(value)):
                self.writer.add_scalar(tag, value, row["env_steps"])
        self.writer.flush()
        # "matched" needs both: a lower delay alone can hide packets that never arrive
        if (self.matched_at is None and row["delay"] <= self.baseline["mean_delay"]
                and row["throughput"] >= self.baseline["throughput"]):
            self.matched_at = {k: row[k] for k in ("step", "env_steps", "wall_s", "delay", "throughput")}
        return row

    def checkpoint(self, save: Callable[[Path], Path]) -> None:
        """``latest`` after every evaluation, ``best`` when the last one is the best so far
        (model selection on the evaluation seeds)."""
        save(self.out / "latest")
        score = selection_score(self.history[-1], self.baseline)
        if self.best_score is None or score < self.best_score:
            self.best_score = score
            save(self.out / "best")

    def metrics(self, row: dict) -> dict:
        """The ``metrics`` block of a checkpoint's sidecar."""
        return {"eval": row, "baseline_shortest_bl": {"mean_delay": self.baseline["mean_delay"],
                                                     "throughput": self.baseline["throughput"]},
                "matched_baseline_at": self.matched_at}

    def close(self, **summary) -> None:
        """Close TensorBoard and write ``summary.json`` (with ``summary``'s extra keys)."""
        self.writer.close()
        (self.out / "summary.json").write_text(json.dumps({"baseline": self.baseline, "matched_at": self.matched_at,
                                                           "history": self.history, **summary}, indent=2) + "\n")
