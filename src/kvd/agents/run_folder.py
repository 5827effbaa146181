"""The files of one training run, in one place: :class:`RunFolder` owns every file name.

::

    RUN/config.yaml                       the resolved TrainConfig (schema 2)
    RUN/config.json                       the flat config of runs before schema 2 (read only)
    RUN/final_model.zip                   SB3 model at the end of the run
    RUN/checkpoints/sac_N_steps.zip       model at step N, with
    RUN/checkpoints/sac_replay_buffer_N_steps.pkl
    RUN/eval/evaluations.npz              periodic evaluations (SB3's EvalCallback)
    RUN/eval/best_model.zip               SB3's best by mean evaluation reward
    RUN/monitor/train_I.monitor.csv       episodes of training env I
    RUN/tb/                               TensorBoard logs
    RUN/demos.npz                         scripted demonstrations put into the buffer
    RUN/validation/selection.json         the checkpoint chosen on validation arches
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path

import numpy as np

from kvd.atomic import write_text
from kvd.config import ConfigError, TrainConfig, dumps, from_dict, read_data

#: A run's config file, and the one of runs before schema 2.
CONFIG_FILE = "config.yaml"
LEGACY_CONFIG_FILE = "config.json"
_CKPT = re.compile(r"sac_(\d+)_steps\.zip$")

#: ``(steps, model zip, replay buffer pkl)``.
Checkpoint = tuple[int, Path, Path]


class RunFolder:
    """The folder of one ``kvd train`` run (which need not exist yet).

    Args:
        root: The run folder.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.root)!r})"

    # ------------------------------------------------------------------ file names
    @property
    def config_file(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def legacy_config_file(self) -> Path:
        return self.root / LEGACY_CONFIG_FILE

    @property
    def final_model(self) -> Path:
        return self.root / "final_model.zip"

    @property
    def checkpoint_dir(self) -> Path:
        return self.root / "checkpoints"

    def checkpoint_model(self, steps: int) -> Path:
        return self.checkpoint_dir / f"sac_{int(steps)}_steps.zip"

    def checkpoint_buffer(self, steps: int) -> Path:
        return self.checkpoint_dir / f"sac_replay_buffer_{int(steps)}_steps.pkl"

    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    @property
    def evaluations(self) -> Path:
        return self.eval_dir / "evaluations.npz"

    @property
    def best_model(self) -> Path:
        return self.eval_dir / "best_model.zip"

    @property
    def monitor_dir(self) -> Path:
        return self.root / "monitor"

    def monitor_prefix(self, env_index: int) -> Path:
        """SB3's Monitor file name of training env ``env_index`` (it appends ``.monitor.csv``)."""
        return self.monitor_dir / f"train_{env_index}"

    def monitor_files(self) -> list[Path]:
        return sorted(self.monitor_dir.glob("*.monitor.csv"))

    @property
    def tensorboard_dir(self) -> Path:
        return self.root / "tb"

    @property
    def demos(self) -> Path:
        return self.root / "demos.npz"

    @property
    def validation_dir(self) -> Path:
        return self.root / "validation"

    @property
    def selection(self) -> Path:
        return self.validation_dir / "selection.json"

    # ------------------------------------------------------------------ config
    def has_config(self) -> bool:
        """Whether the folder holds a run's config (either layout)."""
        return self.config_file.is_file() or self.legacy_config_file.is_file()

    def config_path(self) -> Path:
        """The config file there is (``config.yaml`` first).

        Raises:
            FileNotFoundError: Neither file.
        """
        for f in (self.config_file, self.legacy_config_file):
            if f.is_file():
                return f
        raise FileNotFoundError(
            f"{self.root} is not a `kvd train` run folder: it has no {CONFIG_FILE} "
            f"(or {LEGACY_CONFIG_FILE} of older runs)"
        )

    def read_config(self) -> TrainConfig:
        """The run's config (an older layout upgraded).

        Raises:
            FileNotFoundError: No config file.
            ConfigError: The file is not a valid training config.
        """
        path = self.config_path()
        data = read_data(path)  # its errors name the file
        try:
            return from_dict(TrainConfig, data)
        except ConfigError as exc:
            raise ConfigError(f"{path} is not a valid `kvd train` config: {exc}") from None

    def write_config(self, config: TrainConfig) -> Path:
        """Save the resolved config as ``config.yaml`` (atomically)."""
        self.root.mkdir(parents=True, exist_ok=True)
        write_text(self.config_file, dumps(config))
        return self.config_file

    @classmethod
    def of_model(cls, model_zip: str | Path) -> RunFolder:
        """The run an SB3 ``.zip`` belongs to: the folder next to it or one up
        (``checkpoints/``, ``eval/``) that holds a config.

        Raises:
            FileNotFoundError: Neither holds one.
        """
        p = Path(model_zip)
        for folder in (p.parent, p.parent.parent):
            if cls(folder).has_config():
                return cls(folder)
        raise FileNotFoundError(
            f"no {CONFIG_FILE} (or {LEGACY_CONFIG_FILE}) next to {p} or one folder up: without "
            "its run's config nothing says what the policy observes; copy the run's config "
            "next to the .zip"
        )

    # ------------------------------------------------------------------ models
    def model(self) -> Path:
        """The model to use of the run: ``final_model.zip``, else the newest intact checkpoint,
        else ``eval/best_model.zip``.

        Raises:
            FileNotFoundError: None of them.
        """
        if self.final_model.is_file():
            return self.final_model
        ckpt, _ = self.resume_checkpoint()
        if ckpt is not None:
            return ckpt[1]
        if self.best_model.is_file():
            return self.best_model
        raise FileNotFoundError(
            f"run folder {self.root} has no model: no final_model.zip, "
            "checkpoints/sac_*_steps.zip or eval/best_model.zip (has training finished or "
            "checkpointed?)"
        )

    def checkpoints(self) -> list[Checkpoint]:
        """Every checkpoint with both files, newest first (whether they are intact is
        :func:`checkpoint_damage`'s question)."""
        found = []
        for p in self.checkpoint_dir.glob("sac_*_steps.zip"):
            m = _CKPT.search(p.name)
            if m is None:
                continue
            buf = self.checkpoint_buffer(int(m.group(1)))
            if buf.is_file():
                found.append((int(m.group(1)), p, buf))
        return sorted(found, reverse=True)

    def latest_checkpoint(self) -> Checkpoint | None:
        """The newest checkpoint with both files, or None."""
        found = self.checkpoints()
        return found[0] if found else None

    def resume_checkpoint(self) -> tuple[Checkpoint | None, list[str]]:
        """The newest intact checkpoint, and one line per newer damaged one skipped."""
        skipped: list[str] = []
        for ckpt in self.checkpoints():
            damage = checkpoint_damage(ckpt[1], ckpt[2])
            if damage is None:
                return ckpt, skipped
            skipped.append(f"checkpoint at {ckpt[0]} steps is damaged, skipped: {damage}")
        return None, skipped

    def evaluated_checkpoints(self) -> list[tuple[int, Path, float, float]]:
        """Every checkpoint with a periodic evaluation at its step: ``(steps, model zip,
        success rate, mean reward)`` in step order; empty without ``eval/evaluations.npz`` or
        without SB3's ``successes`` in it."""
        if not self.evaluations.is_file():
            return []
        with np.load(self.evaluations) as d:
            if "successes" not in d:
                return []
            steps, rewards, succ = d["timesteps"], d["results"], d["successes"]
            rows = []
            for n, r, s in zip(steps, rewards, succ, strict=True):
                z = self.checkpoint_model(int(n))
                if z.is_file():
                    rows.append((int(n), z, float(np.mean(s)), float(np.mean(r))))
        return sorted(rows, key=lambda t: t[0])

    def best_checkpoint(self) -> tuple[int, Path, float, float] | None:
        """The checkpoint with the highest evaluation success rate (ties: higher mean reward,
        then the later one), or None. SB3's ``eval/best_model.zip`` is the best by mean reward,
        which can prefer a policy that fails fewer steps' worth of reward over one that reaches
        the target more often; ``kvd select-checkpoint`` separates ties on more episodes."""
        rows = self.evaluated_checkpoints()
        if not rows:
            return None
        return max(rows, key=lambda t: (t[2], t[3], t[0]))


def checkpoint_damage(model_zip: Path, buffer_pkl: Path) -> str | None:
    """Why a checkpoint cannot be resumed from (truncated or foreign files), or None.

    Cheap checks, without loading: the zip's central directory and member CRCs
    (``ZipFile.testzip``) with SB3's ``data`` member, and the pickle's final STOP opcode
    (a truncated pickle lacks it).
    """
    try:
        with zipfile.ZipFile(model_zip) as archive:
            bad = archive.testzip()
            if bad is not None:
                return f"{model_zip.name}: member {bad!r} fails its CRC"
            if "data" not in archive.namelist():
                return f"{model_zip.name}: truncated, or not an SB3 model (no 'data' member)"
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"{model_zip.name}: not a complete zip ({exc})"
    try:
        with buffer_pkl.open("rb") as handle:
            size = handle.seek(0, os.SEEK_END)
            if size < 2:
                return f"{buffer_pkl.name}: empty"
            handle.seek(-1, os.SEEK_END)
            if handle.read(1) != b".":  # pickle's STOP opcode ends every complete pickle
                return f"{buffer_pkl.name}: truncated (no pickle STOP at the end)"
    except OSError as exc:
        return f"{buffer_pkl.name}: {exc}"
    return None


def trim_partial_last_line(path: Path) -> bool:
    """Cut a text file back to its last newline (a row a killed process left half-written).

    Returns whether anything was cut.
    """
    if not path.is_file():
        return False
    with path.open("rb+") as handle:
        size = handle.seek(0, os.SEEK_END)
        if size == 0:
            return False
        handle.seek(size - 1)
        if handle.read(1) == b"\n":
            return False
        pos = size  # read back in blocks until the last newline (rows are short)
        while pos > 0:
            start = max(0, pos - 4096)
            handle.seek(start)
            block = handle.read(pos - start)
            cut = block.rfind(b"\n")
            if cut >= 0:
                handle.truncate(start + cut + 1)
                break
            pos = start
        else:
            handle.truncate(0)
    return True


def training_seed_ranges(config: TrainConfig) -> list[tuple[int, int]]:
    """Every ``Phantom.random`` seed range ``[low, high)`` the weights of a run have been trained
    on: the run's own phantoms and those of the runs it was initialized from."""
    seeds = config.env.phantoms.seeds
    ranges = [] if seeds is None else [tuple(seeds)]
    ranges += [tuple(r) for r in (config.run.init_phantom_seeds or ())]
    return sorted({(int(lo), int(hi)) for lo, hi in ranges})
