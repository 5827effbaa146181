"""The policies of the variants: SB3 policy keywords and the features extractors kvd adds."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from kvd.config import TrainConfig


class NormalizedFeatures(BaseFeaturesExtractor):
    """SB3 features extractor that standardizes each input entry (BatchNorm1d, no affine).

    The frozen encoder's pooled features carry a large constant part (norm ~46 against ~4
    for what changes between frames, measured on efficientnet-lite0 EO features) that
    swamps the first layer. SB3's SAC keeps BatchNorm running statistics in step with the
    target critic, and test mode uses the running statistics.
    """

    def __init__(self, observation_space: gym.spaces.Box) -> None:
        n = int(observation_space.shape[0])
        super().__init__(observation_space, features_dim=n)
        self.norm = nn.BatchNorm1d(n, affine=False, momentum=0.01)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.norm(observations.float())


class ProjectedFeatures(BaseFeaturesExtractor):
    """SB3 features extractor: a fixed (untrained) projection onto ``k`` principal components.

    ``(x - mean) @ components.T / scale``: centred, projected onto the top-``k`` principal
    directions of the observations it was fitted on, and divided by one common scale so the
    mean variance of the outputs is 1 (per-entry whitening would blow low-variance directions
    up to unit variance, as :class:`NormalizedFeatures` does). The statistics are buffers: they
    are saved and loaded with the policy, and gradients never change them. Until
    :meth:`fit` the map keeps the first ``k`` input entries.

    Why: the frozen encoder's 1280 pooled features vary along few directions (the first 128
    principal components hold 99% of the variance of explicit observations, and predict the
    tip, path and target offsets as well as all 1280 entries; measured with
    ``python -m benchmarks.encoder_probe``), and a 128-d input shrinks the first layer of
    actor and critics tenfold.
    """

    def __init__(self, observation_space: gym.spaces.Box, k: int = 128) -> None:
        n = int(observation_space.shape[0])
        if k < 1:
            raise ValueError(f"ProjectedFeatures: k must be >= 1, got {k}")
        k = min(k, n)
        super().__init__(observation_space, features_dim=k)
        self.proj_mean: torch.Tensor
        self.proj_components: torch.Tensor
        self.proj_scale: torch.Tensor
        self.proj_fitted: torch.Tensor
        self.register_buffer("proj_mean", torch.zeros(n))
        self.register_buffer("proj_components", torch.eye(k, n))
        self.register_buffer("proj_scale", torch.ones(()))
        self.register_buffer("proj_fitted", torch.zeros((), dtype=torch.bool))

    @property
    def fitted(self) -> bool:
        return bool(self.proj_fitted)

    def fit(self, observations: np.ndarray) -> None:
        """Fit mean, components and scale to ``(N, n)`` observations (N >= 2)."""
        x = np.asarray(observations, np.float64).reshape(-1, self.proj_mean.shape[0])
        if len(x) < 2:
            raise ValueError("ProjectedFeatures.fit needs at least 2 observations")
        mean = x.mean(0)
        _, sv, vt = np.linalg.svd(x - mean, full_matrices=False)
        k = self.features_dim
        comps = np.zeros((k, x.shape[1]))
        comps[: min(k, len(vt))] = vt[:k]
        var = (sv[:k] ** 2).sum() / (len(x) - 1) / k
        with torch.no_grad():
            self.proj_mean.copy_(torch.from_numpy(mean))
            self.proj_components.copy_(torch.from_numpy(comps))
            self.proj_scale.fill_(float(np.sqrt(max(var, 1e-12))))
            self.proj_fitted.fill_(True)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = observations.float() - self.proj_mean
        return (x @ self.proj_components.T) / self.proj_scale


def fit_projections(model: Any) -> int:
    """Fit every :class:`ProjectedFeatures` of an SB3 model on its replay buffer so far.

    Actor, critic and target critic get the same map. Returns the observations used.
    """
    buf = model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    obs = buf.observations[:n].reshape(-1, buf.observations.shape[-1])
    for m in model.policy.modules():
        if isinstance(m, ProjectedFeatures):
            m.fit(obs)
    return len(obs)


def policy_kwargs(config: TrainConfig) -> dict[str, Any]:
    """The SB3 ``policy_kwargs`` of a run (net sizes; feature normalization or projection)."""
    sac = config.sac
    kwargs: dict[str, Any] = {"net_arch": list(sac.net_arch)}
    if config.variant.pretrained_cnn:
        if sac.normalize_features:
            kwargs["features_extractor_class"] = NormalizedFeatures
        elif sac.feature_projection:
            kwargs["features_extractor_class"] = ProjectedFeatures
            kwargs["features_extractor_kwargs"] = {"k": sac.feature_projection}
    return kwargs
