"""The observation-and-reward variants: the rows of the paper's ablation (Table I) and two more.

A variant says what the policy observes (raw frames or the explicit observation, through SB3's
CNN or the frozen pre-trained one, with or without the knowledge state vector) and which reward
it is trained on (the paper's path-navigation reward or the Euclidean baseline). The env reads
the observation and reward models from it, the agents the policy and the encoder.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    """One row of the ablation: which of PC, EO and PNR are on.

    Attributes:
        name: Variant name.
        pretrained_cnn: PC: frozen pre-trained encoder + MlpPolicy; else SB3's CnnPolicy.
        explicit_observation: EO: the explicit observation; else raw frames.
        path_reward: PNR: the path-navigation reward; else the Euclidean baseline reward.
        obs_size_px: Side of the (square) observation image unless the config sets one.
        knowledge_state: The policy also observes the knowledge state vector.
        image: The policy sees the image; ``False`` with ``knowledge_state``: the state vector
            alone (MlpPolicy).
    """

    name: str
    pretrained_cnn: bool
    explicit_observation: bool
    path_reward: bool
    obs_size_px: int
    knowledge_state: bool = False
    image: bool = True

    @property
    def observation(self) -> str:
        """The env's observation model: ``explicit`` or ``raw``."""
        return "explicit" if self.explicit_observation else "raw"

    @property
    def reward(self) -> str:
        """The env's reward model: ``pnr`` or ``euclidean``."""
        return "pnr" if self.path_reward else "euclidean"

    @property
    def policy(self) -> str:
        """The SB3 policy class name."""
        return "MlpPolicy" if self.pretrained_cnn or not self.image else "CnnPolicy"


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        # baseline: raw frames at CathSim's 80x80, CnnPolicy, Euclidean reward.
        Variant("baseline", False, False, False, 80),
        Variant("pc", True, False, False, 128),
        Variant("pc+eo", True, True, False, 128),
        Variant("pc+pnr", True, False, True, 128),
        Variant("kvd", True, True, True, 128),
        # Not in the paper: kvd plus the knowledge state vector beside the CNN features.
        Variant("kvd+state", True, True, True, 128, knowledge_state=True),
        # Not in the paper: the knowledge state vector alone (no image, no CNN), with PNR.
        Variant("state", False, False, True, 128, knowledge_state=True, image=False),
    )
}
#: The paper's ablation (Table I), in its order.
PAPER_VARIANTS: tuple[str, ...] = ("baseline", "pc", "pc+eo", "pc+pnr", "kvd")
#: Every variant ``kvd train`` accepts.
VARIANT_NAMES: tuple[str, ...] = tuple(VARIANTS)
