"""A run's scalars: a CSV log always, and wandb offline when the config asks for it."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from omegaconf import DictConfig, OmegaConf

__all__ = ["RunLogger"]


class RunLogger:
    """Scalars to a CSV log (always) and to wandb offline (``logger.backend=wandb``)."""

    def __init__(self, cfg: DictConfig, run_dir: Path, wandb_id: Optional[str] = None) -> None:
        from torchrl.record.loggers.csv import CSVLogger

        name = f"{cfg.algorithm}_{cfg.safety}_{cfg.env.init}_s{cfg.seed}"
        self.loggers = [CSVLogger(exp_name="csv", log_dir=str(run_dir))]
        self.wandb_id = wandb_id
        if cfg.logger.backend == "wandb":
            from torchrl.record.loggers.wandb import WandbLogger

            os.environ.setdefault("WANDB_SILENT", "true")
            wandb = WandbLogger(
                exp_name=name, offline=True, save_dir=str(run_dir), id=wandb_id, project=cfg.logger.project,
                group=cfg.logger.group, config=OmegaConf.to_container(cfg, resolve=True), resume="allow",
            )
            self.wandb_id = wandb.experiment.id
            self.loggers.append(wandb)

    def log(self, metrics: dict, step: int) -> None:
        for logger in self.loggers:
            for key, value in metrics.items():
                logger.log_scalar(key, value, step=step)

    def finish(self) -> None:
        for logger in self.loggers:
            experiment = getattr(logger, "experiment", None)
            if hasattr(experiment, "finish"):
                experiment.finish()
