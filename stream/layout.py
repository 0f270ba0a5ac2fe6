"""The stream's run directory, defined once: every module that reads or writes one takes its paths
from ``RunLayout``.

    <run_dir>/run.json         everything both roles need to rebuild the run (init_run writes it
                               last: its presence means a complete run directory)
    <run_dir>/stage1/          the Stage-I checkpoint both roles start from
    <run_dir>/contexts/        the deduplicated context store K (tensorstore)
    <run_dir>/episodes/        the experience log: committed episodes, one npz each, in order
    <run_dir>/policy/          published LoRA versions (FileTransport)
    <run_dir>/checkpoints/     the learner's checkpoints (orbax)
    <run_dir>/learner_ready    marker: the learner has its first full batch and is updating
    <run_dir>/preloaded.json   marker: how many demonstrations were preloaded (written last)
    <run_dir>/progress_model.npz  a learned dense reward (acob.progress; StreamConfig.reward="progress")
"""

from __future__ import annotations

import dataclasses
import os

__all__ = ["RunLayout"]


@dataclasses.dataclass(frozen=True)
class RunLayout:
    root: str

    def _at(self, name: str) -> str:
        return os.path.join(self.root, name)

    @property
    def run_json(self) -> str:
        return self._at("run.json")

    @property
    def stage1(self) -> str:
        return self._at("stage1")

    @property
    def actors(self) -> str:
        """The run directories of a Ray fleet's actors (stream.fleet), one per actor."""
        return self._at("actors")

    @property
    def contexts(self) -> str:
        return self._at("contexts")

    @property
    def episodes(self) -> str:
        return self._at("episodes")

    @property
    def policy(self) -> str:
        return self._at("policy")

    @property
    def checkpoints(self) -> str:
        return self._at("checkpoints")

    @property
    def learner_ready(self) -> str:
        return self._at("learner_ready")

    @property
    def preloaded(self) -> str:
        return self._at("preloaded.json")

    @property
    def progress_model(self) -> str:
        return self._at("progress_model.npz")
