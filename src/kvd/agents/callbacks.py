"""Training callbacks: progress bar, crash-safe checkpoints and evaluations, projection fitting."""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path

from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from kvd.agents.policies import ProjectedFeatures, fit_projections
from kvd.agents.run_folder import RunFolder
from kvd.atomic import atomic_write, commit_temp_file


class ProgressCallback(BaseCallback):
    """tqdm bar over the run's total steps showing steps/s, episodes and recent success rate.

    Args:
        total_steps: The step count the run ends at (a resumed run starts part-way).
        window: Episodes in the recent success rate.
        disable: Turn the bar off (tests).
    """

    def __init__(self, total_steps: int, window: int = 20, disable: bool = False) -> None:
        super().__init__()
        self.total_steps = int(total_steps)
        self.successes: deque[bool] = deque(maxlen=window)
        self.episodes = 0
        self.disable = disable
        self._bar = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self._bar = tqdm(
            total=self.total_steps,
            initial=self.num_timesteps,
            unit="step",
            disable=self.disable,
            dynamic_ncols=True,
        )
        self._t0, self._n0 = time.perf_counter(), self.num_timesteps

    def _on_step(self) -> bool:
        for done, info in zip(
            self.locals.get("dones", []), self.locals.get("infos", []), strict=False
        ):
            if done:
                self.episodes += 1
                self.successes.append(bool(info.get("is_success", False)))
        if self._bar is not None:
            self._bar.n = self.num_timesteps
            rate = (self.num_timesteps - self._n0) / max(time.perf_counter() - self._t0, 1e-9)
            sr = sum(self.successes) / len(self.successes) if self.successes else float("nan")
            self._bar.set_postfix(
                {"steps/s": f"{rate:.1f}", "episodes": self.episodes, "success": f"{sr:.2f}"},
                refresh=False,
            )
            self._bar.update(0)
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()


class ReplayCheckpointCallback(BaseCallback):
    """Save model and replay buffer every ``save_every`` steps, at the end of a rollout.

    SB3's ``CheckpointCallback`` saves inside ``on_step``, before the step's transition is
    stored, so its buffer misses one transition; at rollout end the buffer is complete.

    Every model zip is kept (a few MB: ``export-policy --best`` chooses among them), but only
    the newest ``keep_buffers`` replay buffers: SB3 pickles the whole allocated buffer
    (about 1 GB for 100k 1280-d feature vectors) and resuming needs only the newest; keeping
    all of them fills a disk within one run.

    Args:
        save_every: Steps between checkpoints.
        folder: The run (its checkpoint files: :class:`kvd.agents.run_folder.RunFolder`).
        keep_buffers: Replay buffers kept (>= 1).
    """

    def __init__(self, save_every: int, folder: RunFolder, keep_buffers: int = 1) -> None:
        super().__init__()
        if keep_buffers < 1:
            raise ValueError(f"keep_buffers must be >= 1, got {keep_buffers}")
        self.save_every = int(save_every)
        self.run = folder
        self.keep_buffers = int(keep_buffers)
        self._next = 0

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.save_every + 1) * self.save_every

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.num_timesteps < self._next:
            return
        self.run.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        n = self.num_timesteps
        # Buffer first: a checkpoint counts as complete only once its model zip exists. Both
        # are written under a temporary name and renamed, so a run killed while saving never
        # leaves a truncated file under a checkpoint's name (kvd.atomic).
        with atomic_write(self.run.checkpoint_buffer(n)) as handle:
            self.model.save_replay_buffer(handle)  # type: ignore[attr-defined]
        with atomic_write(self.run.checkpoint_model(n)) as handle:
            self.model.save(handle)
        self._next = (n // self.save_every + 1) * self.save_every
        # Older buffers go only once the new checkpoint is complete (zip written).
        buffers = sorted(
            self.run.checkpoint_dir.glob("sac_replay_buffer_*_steps.pkl"),
            key=lambda p: int(p.name.split("_")[-2]),
        )
        for old in buffers[: -self.keep_buffers]:
            old.unlink(missing_ok=True)


class FitProjectionCallback(BaseCallback):
    """Fit the policy's :class:`~kvd.agents.policies.ProjectedFeatures` once, when learning starts.

    It runs at the end of the rollout in which the step count reaches SAC's
    ``learning_starts`` (the buffer then holds the random-action observations and no
    gradient step has been taken). A resumed run restores the fitted map with the weights
    and skips it.
    """

    def __init__(self) -> None:
        super().__init__()
        self.fitted_on = 0

    def _on_step(self) -> bool:
        return True

    def _projections(self) -> list:
        return [m for m in self.model.policy.modules() if isinstance(m, ProjectedFeatures)]

    def _on_rollout_end(self) -> None:
        todo = [m for m in self._projections() if not m.fitted]
        if not todo or self.num_timesteps < max(self.model.learning_starts, 2):  # type: ignore[attr-defined]
            return
        self.fitted_on = fit_projections(self.model)


class SafeEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` with crash-safe files.

    SB3 rewrites ``evaluations.npz`` in place (``np.savez``) at every evaluation and saves
    ``best_model.zip`` in place: a run killed at that moment left a truncated file that broke
    ``--resume`` and ``export-policy --best``. Here SB3 writes the evaluations to a hidden
    temporary file that is then synced and renamed over ``evaluations.npz``, and the best model
    goes through :func:`kvd.atomic.atomic_write`. Arguments are those of ``EvalCallback``.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.final_log_path: Path | None = None
        if self.log_path is not None:
            final = Path(self.log_path).with_suffix(".npz")  # SB3: <log_path>/evaluations
            self.final_log_path = final
            # np.savez appends ".npz"; the leading dot and ".tmp" mark it as a temporary file.
            self.log_path = str(final.with_name(f".{final.stem}.tmp.npz"))
        self.best_model_folder = self.best_model_save_path
        self.best_model_save_path = None  # saved here instead, atomically

    def _on_step(self) -> bool:
        best_before = self.best_mean_reward
        keep_going = super()._on_step()
        partial = Path(self.log_path) if self.log_path is not None else None
        if partial is not None and self.final_log_path is not None and partial.is_file():
            commit_temp_file(partial, self.final_log_path)
        if self.best_model_folder is not None and self.best_mean_reward > best_before:
            with atomic_write(Path(self.best_model_folder) / "best_model.zip") as handle:
                self.model.save(handle)
        return keep_going
