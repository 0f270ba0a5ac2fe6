"""The run directory of ``experiments.train``, defined once (light: no jax, no MuJoCo).

config.json       the TrainConfig
demos/            the demonstrations (stream/demos.py format) unless --demos points elsewhere
chunk_norm_stats.json  the chunk-frame action statistics (--action_frame=chunk)
stage1/           orbax checkpoints of Stage I
stage1_fit.json   Stage I's action fit on its demonstrations (chunk MSE, R^2 per dim)
stream/           the actor-learner run (stream.layout.RunLayout: run.json, contexts/, episodes/, ...)
tb/, scalars.csv  learner and Stage-I scalars (TensorBoard, long-format CSV)
episodes.csv      per-episode training metrics over robot minutes (the paper's four, + rolling),
                  with the robot that ran each episode and its first and last policy step
eval_stage1.json, eval.json   autonomous trials of the Stage-I and the final policy
videos/           recorded evaluation episodes (experiments.evaluate --video)
results.json      the run's summary (experiments.runs.summarize)
"""

from __future__ import annotations

import dataclasses
import os

__all__ = ["RESULT_KEYS", "TrainLayout"]

# The headline keys of results.json (experiments.runs.summarize writes these and more).
RESULT_KEYS = (
    "task",
    "method",
    "ablation",
    "autonomous_success_rate",
    "effective_success_rate",
    "interventions",
    "intervention_rate",
    "mean_success_time_s",
    "train_robot_minutes",
    "trials",
    "wilson_low",
    "wilson_high",
)


@dataclasses.dataclass(frozen=True)
class TrainLayout:
    root: str

    def _at(self, name: str) -> str:
        return os.path.join(self.root, name)

    @property
    def config(self) -> str:
        return self._at("config.json")

    @property
    def demos(self) -> str:
        return self._at("demos")

    @property
    def chunk_norm_stats(self) -> str:
        return self._at("chunk_norm_stats.json")

    @property
    def stage1(self) -> str:
        return self._at("stage1")

    @property
    def stage1_fit(self) -> str:
        return self._at("stage1_fit.json")

    @property
    def stream(self) -> str:
        return self._at("stream")

    @property
    def episodes_csv(self) -> str:
        return self._at("episodes.csv")

    @property
    def eval_stage1(self) -> str:
        return self._at("eval_stage1.json")

    @property
    def eval(self) -> str:
        return self._at("eval.json")

    @property
    def videos(self) -> str:
        return self._at("videos")

    @property
    def results(self) -> str:
        return self._at("results.json")
