"""Names and paper parameters that several layers share, each defined once here.

The paper's values keep the paper's units (Liu et al., Section III-IV): pixel values are pixels of
the full-resolution 2448x2048 camera frame and are converted through the calibration where a
frame is rendered smaller.
"""

from __future__ import annotations

#: The target branches, in the paper's order: left subclavian, left carotid, brachiocephalic.
TARGETS: tuple[str, ...] = ("LSA", "LCA", "BCA")
#: The target value that draws the branch per episode (one policy for all three).
ANY_TARGET = "any"
#: Older names of target values, read from earlier configs.
TARGET_ALIASES = {"random": ANY_TARGET}

#: The named phantoms of ``Phantom.named`` (``arch-I`` is the paper's type-I arch, the default).
PHANTOM_NAMES: tuple[str, ...] = ("arch-I", "arch-II", "arch-III", "bovine")
DEFAULT_PHANTOM = "arch-I"
#: Arch types of ``Phantom.random`` trees.
ARCH_TYPES: tuple[str, ...] = ("I", "II", "III", "bovine")

#: The camera frame the pixel-valued parameters refer to (the paper's 5 MP camera), px.
REFERENCE_WIDTH_PX = 2448
REFERENCE_HEIGHT_PX = 2048
#: delta, the success distance, full-resolution px (paper: 40).
PAPER_DELTA_PX = 40.0
#: S and R, the largest translation and rotation of one step (paper: 20 mm, 90 deg).
PAPER_MAX_TRANSLATION_MM = 20.0
PAPER_MAX_ROTATION_DEG = 90.0
#: T, the step limit of an episode (paper: 50).
PAPER_MAX_EPISODE_STEPS = 50
#: R_s, the success reward (paper: 50).
PAPER_SUCCESS_REWARD = 50.0
#: w1 and w2 of the path-navigation reward, per full-resolution px (paper: 0.005, 0.01).
PAPER_W1 = 0.005
PAPER_W2 = 0.01
#: w of BDA-star's boundary term (paper: 2).
PAPER_BOUNDARY_WEIGHT = 2.0

#: What a success is counted at: the paper's target point, or the target's cross-section of
#: the lumen (``kvd.envs.task``).
SUCCESS_REGIONS: tuple[str, ...] = ("point", "section")

#: Installs Ray (the optional extra of `kvd reproduce --backend ray` and `dagger.backend: ray`).
RAY_INSTALL = 'pip install -e ".[ray]"  (or: pip install "ray>=2.9")'
#: The environment of a worker process: one thread each (FINDINGS.md: two OpenMP threads
#: thrash when the other core is busy).
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "NUMBA_NUM_THREADS": "1"}
