"""Experiment settings as data: typed, validated, nested dataclasses, importable without torch.

- :class:`TrainConfig` (``env``, ``sac``, ``run``): one training run, what ``kvd train --config``
  reads (YAML under ``configs/``) and what a run folder keeps (``config.yaml``).
- :class:`EnvConfig` (``phantoms``, ``task``, ``observation``, ``knowledge``, ``camera``,
  ``randomization``): the navigation env.
- :data:`VARIANTS`: the paper's ablation rows and kvd's two more.
- :func:`load`, :func:`save`, :func:`parse` (dotted overrides), :func:`to_dict`,
  :func:`from_dict`; files of an older schema are upgraded when read.
"""

from kvd.config.appearance import Appearance, AppearanceConfig
from kvd.config.env import (
    BASE_STATE_FEATURES,
    REMAINING_MEASURES,
    TIP_SOURCES,
    CameraSettings,
    EnvConfig,
    ExplicitMarks,
    KnowledgeConfig,
    ObservationConfig,
    PhantomsConfig,
    PlannerConfig,
    TaskConfig,
)
from kvd.config.io import ConfigError, dumps, from_dict, load, parse, read_data, save, to_dict
from kvd.config.randomization import GROUPS as RANDOMIZATION_GROUPS
from kvd.config.randomization import RandomizationConfig
from kvd.config.train import (
    ALGORITHMS,
    SCHEMA_VERSION,
    DAggerConfig,
    RunConfig,
    SACConfig,
    TrainConfig,
)
from kvd.config.variants import PAPER_VARIANTS, VARIANT_NAMES, VARIANTS, Variant

__all__ = [
    "ALGORITHMS",
    "DAggerConfig",
    "BASE_STATE_FEATURES",
    "PAPER_VARIANTS",
    "RANDOMIZATION_GROUPS",
    "REMAINING_MEASURES",
    "SCHEMA_VERSION",
    "TIP_SOURCES",
    "VARIANTS",
    "VARIANT_NAMES",
    "Appearance",
    "AppearanceConfig",
    "CameraSettings",
    "ConfigError",
    "EnvConfig",
    "ExplicitMarks",
    "KnowledgeConfig",
    "ObservationConfig",
    "PhantomsConfig",
    "PlannerConfig",
    "RandomizationConfig",
    "RunConfig",
    "SACConfig",
    "TaskConfig",
    "TrainConfig",
    "Variant",
    "dumps",
    "from_dict",
    "load",
    "parse",
    "read_data",
    "save",
    "to_dict",
]
