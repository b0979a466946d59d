"""The checks a recipe runs before hydra writes anything into the run directory."""

from __future__ import annotations

import shutil
from pathlib import Path

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from safe_torchrl.checkpoint import RESUME_KEYS, load
from safe_torchrl.training.config import refuse_unknown_keys

__all__ = ["RecipeCheck"]


class RecipeCheck(Callback):
    """Refuses unknown keys and a bad resume before hydra touches the run directory.

    Hydra writes ``.hydra/`` and the job log at the start of every run, before the task runs, so
    a run refused inside the task has already replaced the directory's recorded overrides. This
    callback runs first (``on_run_start``; ``on_multirun_start`` for sweeps):

    * keys the recipe's yaml does not have, added with ``+`` or ``++``, are refused
      (:func:`~safe_torchrl.training.config.refuse_unknown_keys`; ``open_keys`` pass);
    * with ``resume=true``, or ``auto`` and a checkpoint present, ``checkpoints/last.pt`` of
      ``hydra.run.dir`` is loaded as data (storages mapped, not read) and a missing, corrupt or
      foreign file is refused, naming it. On a good one the run's first ``.hydra/`` files are
      kept in ``.hydra/original/`` before hydra rewrites them with the resume's overrides.

    A refusal exits the process (status 1) with the message: hydra turns a callback's exceptions
    into warnings and goes on, so raising would not stop the run. Multirun jobs are written by the
    launcher before any per-job callback; there a bad checkpoint still fails with the file named.

    Listed in a recipe's yaml::

        hydra:
          callbacks:
            recipe_check:
              _target_: safe_torchrl.training.RecipeCheck
              open_keys: []
    """

    def __init__(self, open_keys=()) -> None:
        self.open_keys = tuple(open_keys)

    def on_run_start(self, config: DictConfig, config_name: str = None, **kwargs) -> None:
        self._refuse(refuse_unknown_keys, config, self.open_keys, config_name)
        self._refuse(self._check_resume, config)

    def on_multirun_start(self, config: DictConfig, config_name: str = None, **kwargs) -> None:
        self._refuse(refuse_unknown_keys, config, self.open_keys, config_name)

    @staticmethod
    def _refuse(check, *args) -> None:
        try:
            check(*args)
        except (ValueError, OSError) as err:  # SystemExit passes hydra's catch-all; nothing was written
            raise SystemExit(f"{type(err).__name__}: {err}") from None

    @staticmethod
    def _check_resume(config: DictConfig) -> None:
        resume = config.get("resume", False)
        run_dir = Path(config.hydra.run.dir)
        ckpt = run_dir / "checkpoints" / "last.pt"
        if resume is not True and not (resume == "auto" and ckpt.exists()):
            return
        if not ckpt.is_file():
            raise FileNotFoundError(f"resume=true but there is no checkpoint at {ckpt} (hydra.run.dir={run_dir}); "
                                    "nothing was written")
        load(ckpt, RESUME_KEYS, mmap=True)
        recorded, kept = run_dir / ".hydra", run_dir / ".hydra" / "original"
        if recorded.is_dir() and not kept.exists():
            kept.mkdir()
            for f in recorded.glob("*.yaml"):
                shutil.copy2(f, kept / f.name)
