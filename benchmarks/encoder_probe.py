"""How much of the knowledge state the frozen encoder's features carry (linear probes).

Collects explicit observations on the default phantom (the shipped ``state`` policies drive,
with action noise of 0, 0.3, 0.6 and 1.0 so the frames cover good and bad trajectories),
encodes them with the default encoder, and fits ridge regressions from several feature
sets to the knowledge state entries the policy needs (tip position, offset to the path,
path direction, offset to the target, remaining path). Prints the held-out R^2 of each
(the last quarter of each target's frames is held out) as ``r2_ENTRY_FEATURES: value``.

Feature sets: ``avg`` (the 1280 globally pooled features, what the PC variants feed SAC)
and ``pcaK``, their first K principal components (``SACConfig.feature_projection``).

Then how far the features move (L2 norm, median over 4 wire poses) for what should not
matter against what should: ``feature_change_step`` (one 12 mm / 25 deg step of the wire),
``feature_change_noise`` (sensor noise sigma 3 against none, 612 px render),
``feature_change_render`` (612x512 against 2448x2048 render, both sigma 3) and
``feature_change_render_binned`` (612 px at sigma 0.75, i.e. the 5 MP sensor's sigma 3
binned 4x4, against 2448 px at sigma 3).

    python -m benchmarks.encoder_probe [--episodes 14]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

ENTRIES = {
    "tip": ("tip_x", "tip_y"),
    "to_path": ("to_path_x", "to_path_y"),
    "path_dir": ("path_dir_x", "path_dir_y"),
    "to_target": ("to_target_x", "to_target_y"),
    "remaining": ("path_remaining",),
}


def ridge_r2(x_train, y_train, x_test, y_test, alphas=(0.1, 1, 10, 100, 1e3, 1e4, 1e5)):
    """Held-out R^2 (mean over columns) of a ridge fit, alpha picked on every 5th train row.

    Written out (a dozen lines of numpy) rather than adding scikit-learn for one benchmark.
    """
    import numpy as np

    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    x_train, x_test = (x_train - mu) / sd, (x_test - mu) / sd

    def solve(x, y, a):
        ym = y.mean(0)
        c = np.linalg.solve(x @ x.T + a * np.eye(len(x)), y - ym)  # dual form: N < features
        return x.T @ c, ym

    val = np.arange(len(x_train)) % 5 == 0
    errs = []
    for a in alphas:
        w, b = solve(x_train[~val], y_train[~val], a)
        errs.append(((x_train[val] @ w + b - y_train[val]) ** 2).sum())
    w, b = solve(x_train, y_train, alphas[int(np.argmin(errs))])
    res = ((x_test @ w + b - y_test) ** 2).sum(0)
    tot = ((y_test - y_test.mean(0)) ** 2).sum(0)
    return float(np.mean(1.0 - res / tot))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=14, help="episodes per target")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import gymnasium as gym
    import numpy as np
    import torch

    torch.set_num_threads(1)
    import kvd.envs  # noqa: F401  (registers the env ids)
    from kvd.agents.encoders import FrozenEncoder
    from kvd.agents.export import load_exported
    from kvd.cli.demo import shipped_policy_path
    from kvd.config import BASE_STATE_FEATURES
    from kvd.constants import TARGETS
    from kvd.envs import entry_names

    rng = np.random.default_rng(args.seed)
    encoder = FrozenEncoder()
    feats, states, train_rows = [], [], []
    for target in TARGETS:
        policy, _ = load_exported(shipped_policy_path(target))
        env = gym.make("kvd/GuidewireNavState-v1", task={"target": target})
        rows = []
        for ep in range(args.episodes):
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
            noise = (0.0, 0.3, 0.6, 1.0)[ep % 4]
            done = False
            while not done:
                rows.append((encoder.encode(obs["image"]), obs["state"]))
                a, _ = policy.predict(obs["state"], deterministic=True)
                a = np.clip(a + noise * rng.normal(size=2), -1, 1).astype(np.float32)
                obs, _, term, trunc, _ = env.step(a)
                done = term or trunc
        env.close()
        n_train = int(0.75 * len(rows))
        train_rows += [i < n_train for i in range(len(rows))]
        feats += [r[0] for r in rows]
        states += [r[1] for r in rows]
    x = np.asarray(feats, np.float64)
    s = np.asarray(states, np.float64)
    tr = np.asarray(train_rows)
    print(f"frames: {len(x)}")
    mean = x[tr].mean(0)
    _, sv, vt = np.linalg.svd(x[tr] - mean, full_matrices=False)
    sets = {"avg": x}
    for k in (16, 32, 64, 128):
        sets[f"pca{k}"] = (x - mean) @ vt[:k].T
        print(f"variance_kept_pca{k}: {(sv[:k] ** 2).sum() / (sv**2).sum():.3f}")
    for entry, names in ENTRIES.items():
        cols = [entry_names(BASE_STATE_FEATURES).index(n) for n in names]
        y = s[:, cols]
        for name, f in sets.items():
            print(f"r2_{entry}_{name}: {ridge_r2(f[tr], y[tr], f[~tr], y[~tr]):.2f}")
    nuisance(encoder)


def nuisance(encoder) -> None:
    """Print the feature changes described in the module docstring."""
    import numpy as np

    from kvd.envs.observations import resize_gray_to_rgb
    from kvd.phantom import Phantom
    from kvd.sim import CameraConfig, SimPlatform
    from kvd.sim.camera import Appearance, SimCamera

    phantom = Phantom.default()
    platform = SimPlatform(phantom, camera=CameraConfig(width_px=612, height_px=512))
    platform.reset()
    poses = []
    for _ in range(5):
        platform.move(12.0, 25.0)
        poses.append(np.array(platform.rod.nodes_mm))

    def feats(w: int, h: int, sigma: float) -> list:
        cam = SimCamera(
            phantom, CameraConfig(width_px=w, height_px=h), Appearance(noise_sigma=sigma)
        )
        return [encoder.encode(resize_gray_to_rgb(cam.render(n), 128, 128)) for n in poses]

    def change(a: list, b: list) -> float:
        return float(np.median([np.linalg.norm(x - y) for x, y in zip(a, b, strict=True)]))

    low = feats(612, 512, 3.0)
    print(f"feature_change_step: {change(low[:-1], low[1:]):.1f}")
    print(f"feature_change_noise: {change(low, feats(612, 512, 0.0)):.1f}")
    high = feats(2448, 2048, 3.0)
    print(f"feature_change_render: {change(low, high):.1f}")
    print(f"feature_change_render_binned: {change(feats(612, 512, 0.75), high):.1f}")


if __name__ == "__main__":
    main()
