"""The seed spaces of kvd, in one place, so that no two uses of a space overlap.

Two independent spaces of integers:

- **Phantom seeds** pick the anatomy, ``Phantom.random(seed)``:

  ========================  =====================================================
  ``[0, 10_000)``           yours: training, tuning, checkpoint choice, your own
                            evaluations (the shipped recipes train on 0-599,
                            validate on 6000-6059 and test on 5000-5199)
  ``[10_000, 100_000)``     reserved for independent checks: nothing trained,
                            tuned or chosen may use them (:func:`check_training_seeds`)
  ``[9_000_000, ...)``      the perception evaluation's held-out frames
                            (segmentation from 9,000,000; tip detection
                            9,100,000 + 1000 * seed)
  ========================  =====================================================

- **Episode seeds** are the env's ``reset(seed=...)`` (start rotation, noise, randomization
  draws), on whatever phantom:

  ========================  =====================================================
  ``[0, 10_000)``           test episodes (``kvd eval`` seeds ``0..N-1``)
  ``[10_000, 20_000)``      evaluations during training (``10_000 + run seed``)
  ``[20_000, 1_000_000)``   validation episodes (``kvd select-checkpoint``)
  ``[1_000_000, ...)``      scripted demonstrations (``run seed + 1_000_000 + i``)
                            and expert-labelled rollouts (``2_000_000 + run seed *
                            1_000_000 + round * 10_000 + i``)
  ========================  =====================================================

  Training episodes draw from the run's own generator (seeded with the run seed, reseeded with
  ``seed + step`` after a resume).
"""

from __future__ import annotations

from collections.abc import Iterable

#: Phantom seeds reserved for independent checks, ``[low, high)``.
RESERVED_PHANTOM_SEEDS = (10_000, 100_000)
#: First phantom seed of the segmentation evaluation's held-out frames.
SEGMENTATION_EVAL_PHANTOM_SEED = 9_000_000
#: First phantom seed of the tip-detection evaluation's held-out frames (+ 1000 * seed).
TIP_EVAL_PHANTOM_SEED = 9_100_000

#: First episode seed of the evaluations during training (plus the run seed).
TRAINING_EVAL_EPISODE_SEED = 10_000
#: First episode seed of checkpoint validation.
VALIDATION_EPISODE_SEED = 20_000
#: Offset of scripted-demonstration episodes (plus the run seed).
DEMO_EPISODE_SEED = 1_000_000
#: Offset of expert-labelled (DAgger) rollouts (plus the run seed).
EXPERT_EPISODE_SEED = 2_000_000


def reserved(seeds: Iterable[int]) -> list[int]:
    """The phantom seeds among ``seeds`` that are reserved for independent checks."""
    lo, hi = RESERVED_PHANTOM_SEEDS
    return [s for s in seeds if lo <= s < hi]


def check_training_seeds(low: int, high: int, what: str = "training") -> None:
    """Refuse the phantom seeds ``[low, high)`` for ``what`` when they overlap the reserved ones.

    Raises:
        ValueError: Says which seeds and what to use instead.
    """
    lo, hi = RESERVED_PHANTOM_SEEDS
    if low < hi and high > lo:
        a, b = max(low, lo), min(high, hi) - 1
        raise ValueError(
            f"phantom seeds {low}-{high - 1} include {a}-{b}: seeds {lo}-{hi - 1} are reserved "
            f"for independent checks and must not be used for {what}; use seeds below {lo}"
        )
