"""RTIDPPolicy: LeRobot's policy contract (reset / select_action / predict_action_chunk) over rtidp's RTIController."""

from __future__ import annotations

import time

import torch
from torch import Tensor

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot_policy_rtidp.base import load_base
from lerobot_policy_rtidp.configuration_rtidp import RTIDPConfig
from rtidp import RTIController


class RTIDPPolicy(PreTrainedPolicy):
    """The base policy's network, normaliser and scheduler, sampled by rtidp's controller with the config's spec.

    Observations arrive as LeRobot batches keyed by feature name ("observation.state", ...); the base's features
    must be the ones the env provides (checked on the first call, by name and width). `select_ms` holds the wall
    time of every select_action call (ms), the figure the side-by-side table reports.
    """

    config_class = RTIDPConfig
    name = "rtidp"

    def __init__(self, config: RTIDPConfig, **kwargs: object) -> None:
        super().__init__(config)
        self.base = load_base(config.base_path, config.trust_pickle)
        self.spec = config.sampler_spec()
        self.controller = RTIController.from_policy(self.base, self.spec, backend=config.backend, seed=config.seed)
        self.features = dict(self.base.cfg.data.obs_features)
        self.select_ms: list[float] = []

    def get_optim_params(self) -> dict:
        raise NotImplementedError("the rtidp policy runs a trained base policy; train the base with lerobot-train")

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        raise NotImplementedError("the rtidp policy runs a trained base policy; train the base with lerobot-train")

    def reset(self) -> None:
        self.controller.reset()

    def _obs(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if not self.features:
            raise ValueError(f"policy.base_path: {self.config.base_path} names no input features (an rtidp policy "
                             "trained without data.obs_features cannot take LeRobot batches)")
        missing = [k for k in self.features if k not in batch]
        if missing:
            raise ValueError(f"policy.base_path: the base policy needs {missing}, the batch has "
                             f"{sorted(k for k in batch if k.startswith('observation'))}")
        return {k: batch[k].float().flatten(1) for k in self.features}  # an image (B, C, H, W) as its flat width

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: object) -> Tensor:
        t0 = time.perf_counter()
        action = self.controller.select_action(self._obs(batch))
        self.select_ms.append((time.perf_counter() - t0) * 1e3)
        return action

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: object) -> Tensor:
        """The base's n_action_steps actions (B, n, A) predicted now from the newest observation (pushed to the window)."""
        return self.controller.select_chunk(self._obs(batch))

