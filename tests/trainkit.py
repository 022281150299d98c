"""A plain builder shared by the tests of `vdmadrl train` (imported as
``from trainkit import train_config``; the data and simulator they train on are conftest's
``data_and_sim`` fixture)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def train_config(*, learner: Mapping[str, Any] | None = None,
                 offline: Mapping[str, Any] | None = None,
                 online: Mapping[str, Any] | None = None, features: tuple[str, ...] = (),
                 value_check: bool = False, **env: Any):
    """A TrainConfig for runs of seconds: no TensorBoard; agents one layer of 8 units wide
    (``learner`` adds or overrides LearnerConfig fields); ``offline`` and ``online`` as the
    OfflineConfig and OnlineConfig fields; ``features`` as the agents' extra inputs; with
    ``value_check``, the value check every 3 updates on 2 cases; the env's options
    (TrainEnvConfig) as keywords."""
    from vdmadrl.marl.config import (
        InputsConfig,
        LearnerConfig,
        OfflineConfig,
        OnlineConfig,
        TrainConfig,
        TrainEnvConfig,
    )

    checks = {"value_check_every": 3, "value_check_cases": 2} if value_check else {}
    return TrainConfig(tensorboard=False, **checks, env=TrainEnvConfig(**env),
                       inputs=InputsConfig(features=features),
                       learner=LearnerConfig(**{"agent_hidden": (8,), **(learner or {})}),
                       offline=OfflineConfig(**(offline or {})),
                       online=OnlineConfig(**(online or {})))
