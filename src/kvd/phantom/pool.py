"""A pool of pre-built random phantoms on disk: built in parallel, validated, content-addressed.

Building ``Phantom.random(seed)`` takes ~0.3 s (plus ~0.8 s to compress it to disk), loading
a saved one ~0.2 s; an env that draws a phantom per episode would spend most of its time on
it. A pool is a folder of ``random_SSSSS_FFFFFFFFFFFF.npz`` files, one per seed, named by the
seed and the :func:`generator_fingerprint` of the code that built them, so a file built by
another generator never matches and is rebuilt, never silently reused. Every file also
records the fingerprint inside (``Phantom.save(extra_meta=...)``), and ``manifest.json``
lists what the last build made (seed, arch type, file). Files are written under a temporary
name and moved into place with ``os.replace``, so an interrupted build leaves only whole
files and resumes where it stopped; concurrent builders of the same seed write the same
content.

Seeds 10000-99999 are reserved for independent checks (:data:`kvd.seeds.RESERVED_PHANTOM_SEEDS`): nothing may
train, tune or choose on them (:func:`kvd.seeds.check_training_seeds`).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import json
import os
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kvd import atomic
from kvd.phantom.phantom import _FORMAT_VERSION, GENERATOR_VERSION, Phantom, read_meta

#: ``[low, high)`` of the ``Phantom.random`` seeds kept for independent checks.
MANIFEST = "manifest.json"
POOL_FORMAT = "kvd-phantom-pool-v1"
#: The modules whose code makes a phantom (geometry, validation, random draws, lumen SDF,
#: file format): their code, without docstrings and comments, is part of the fingerprint.
GENERATOR_MODULES = (
    "kvd.phantom.geometry",
    "kvd.phantom.lumen",
    "kvd.phantom.sdf",
    "kvd.phantom.phantom",
)
_FILE = re.compile(r"^random_(\d+)_([0-9a-f]{12})\.npz$")
_TMP_MAX_AGE_S = 600.0  # older temporary files are left-overs of a killed build


class StalePhantomError(ValueError):
    """A phantom file was built by another generator than this kvd's."""


def _code_digest(module: str) -> str:
    """sha256 of a module's code with docstrings and comments left out (its AST)."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ImportError(f"cannot find the source of {module}")
    return source_digest(Path(spec.origin).read_text(encoding="utf-8"))


def source_digest(source: str) -> str:
    """sha256 of Python source without its docstrings and comments (the dump of its AST):
    reformatting, comments and docstrings keep it, any change of the code changes it."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest()


@functools.lru_cache(maxsize=1)
def generator_fingerprint() -> str:
    """12 hex digits naming the phantom generator: :data:`GENERATOR_VERSION`, the file format
    and the code of :data:`GENERATOR_MODULES` (a docstring or comment change keeps it)."""
    h = hashlib.sha256(f"v{GENERATOR_VERSION}/f{_FORMAT_VERSION}".encode())
    for module in GENERATOR_MODULES:
        h.update(_code_digest(module).encode())
    return h.hexdigest()[:12]


def default_pool_dir() -> Path:
    """``$KVD_PHANTOM_POOL``, else ``$XDG_CACHE_HOME/kvd/phantoms`` (``~/.cache/kvd/phantoms``)."""
    env = os.environ.get("KVD_PHANTOM_POOL")
    if env:
        return Path(env)
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "kvd" / "phantoms"


def check_phantom(phantom: Phantom) -> list[str]:
    """Checks of a built phantom beyond the tree's (:func:`validate_tree`): the SDF is finite,
    the sheath tip, a point 5 mm along the insertion direction and every target lie inside
    the lumen. Returns the problems (empty if valid)."""
    problems = []
    if not np.all(np.isfinite(phantom.sdf.values)):
        problems.append("lumen SDF has non-finite values")
    ahead = phantom.start_position_mm + 5.0 * phantom.start_direction
    points = {"start": phantom.start_position_mm, "start + 5 mm": ahead, **phantom.targets_mm}
    names = list(points)
    phi = phantom.lumen_distance(np.stack([points[k] for k in names]))
    for name, d in zip(names, phi, strict=True):
        if not d < -1.0:
            problems.append(f"{name} is not inside the lumen (SDF {d:.2f} mm)")
    return problems


def file_name(seed: int, fingerprint: str | None = None) -> str:
    """Pool file name of a seed built by the generator ``fingerprint`` (default: this one)."""
    return f"random_{int(seed):05d}_{(fingerprint or generator_fingerprint())[:12]}.npz"


def _write_atomic_json(path: Path, data: dict) -> None:
    atomic.write_json(path, data, indent=1)  # temp name, fsync, rename, fsync of the folder


def build_phantom_file(seed: int, folder: str | Path, fingerprint: str) -> dict[str, Any]:
    """Build, check and save ``Phantom.random(seed)`` into ``folder`` (atomically).

    Runs in the build's worker processes. Returns the manifest entry (``seed``, ``file``,
    ``name``, ``arch_type``, ``build_s``) or, when a check failed, ``seed`` and ``problems``.
    """
    t0 = time.perf_counter()
    phantom = Phantom.random(seed)
    problems = check_phantom(phantom)
    if problems:
        return {"seed": seed, "problems": problems}
    folder = Path(folder)
    final = folder / file_name(seed, fingerprint)
    extra = {"generator": fingerprint, "generator_version": GENERATOR_VERSION, "seed": seed}
    phantom.save(final, extra_meta=extra)  # atomic: a unique temp name, fsync, rename
    return {
        "seed": seed,
        "file": final.name,
        "name": phantom.name,
        "arch_type": phantom.arch_type,
        "build_s": round(time.perf_counter() - t0, 3),
    }


def _init_worker() -> None:
    for name in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


@dataclass
class BuildReport:
    """What :meth:`PhantomPool.build` did.

    Attributes:
        built: Seeds built now.
        present: Seeds that were already in the pool (current generator).
        removed_stale: Files of another generator removed.
        failed: ``seed -> problems`` of phantoms that failed a check (not saved).
        interrupted: The build was stopped (Ctrl-C) before it finished.
        wall_s: Seconds the build took.
    """

    built: list[int] = field(default_factory=list)
    present: list[int] = field(default_factory=list)
    removed_stale: int = 0
    failed: dict[int, list[str]] = field(default_factory=dict)
    interrupted: bool = False
    wall_s: float = 0.0


class PhantomPool:
    """A folder of pre-built random phantoms (see the module docstring).

    Args:
        folder: The pool folder (created when something is built).
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.fingerprint = generator_fingerprint()

    # ------------------------------------------------------------------ queries
    def path(self, seed: int) -> Path:
        """Where the phantom of ``seed`` lives (built by this generator)."""
        return self.folder / file_name(seed, self.fingerprint)

    def _files(self) -> list[tuple[int, str, Path]]:
        if not self.folder.is_dir():
            return []
        out = []
        for p in self.folder.iterdir():
            m = _FILE.match(p.name)
            if m:
                out.append((int(m.group(1)), m.group(2), p))
        return out

    def seeds(self) -> list[int]:
        """Seeds with a phantom of this generator in the pool, sorted."""
        return sorted({s for s, fp, _ in self._files() if fp == self.fingerprint})

    def stale_seeds(self) -> list[int]:
        """Seeds with a file from another generator (and none from this one), sorted."""
        current = set(self.seeds())
        return sorted({s for s, fp, _ in self._files() if fp != self.fingerprint} - current)

    def all_seeds(self) -> list[int]:
        """Every seed the pool has a file for, from any generator, sorted."""
        return sorted({s for s, _, _ in self._files()})

    def has(self, seed: int) -> bool:
        """Whether the pool holds the phantom of ``seed`` from this generator."""
        return self.path(seed).is_file()

    def manifest(self) -> dict[str, Any]:
        """The pool's ``manifest.json`` (empty dict when there is none)."""
        f = self.folder / MANIFEST
        if not f.is_file():
            return {}
        return json.loads(f.read_text(encoding="utf-8"))

    def arch_types(self) -> dict[int, str]:
        """``seed -> arch type`` of the current phantoms (from the manifest, else the files)."""
        listed = self.manifest().get("phantoms", {})
        out = {}
        for seed in self.seeds():
            entry = listed.get(str(seed))
            if entry and entry.get("file") == self.path(seed).name:
                out[seed] = entry["arch_type"]
            else:
                out[seed] = _arch_type_of(read_meta(self.path(seed)))
        return out

    # ------------------------------------------------------------------ loading
    def load(self, seed: int, *, build_missing: bool = True) -> Phantom:
        """The phantom of ``seed``: read from the pool, built (and saved) when missing.

        Raises:
            FileNotFoundError: Missing and ``build_missing`` is False.
            StalePhantomError: The file records another generator than its name says.
            ValueError: The built phantom fails :func:`check_phantom`.
        """
        path = self.path(seed)
        if not path.is_file():
            if not build_missing:
                raise FileNotFoundError(
                    f"phantom pool {self.folder} has no phantom for seed {seed} (generator "
                    f"{self.fingerprint}): run `kvd phantoms build --seeds {seed} {seed + 1} "
                    f"--out {self.folder}`"
                )
            self.folder.mkdir(parents=True, exist_ok=True)
            entry = build_phantom_file(seed, self.folder, self.fingerprint)
            if "problems" in entry:
                raise ValueError(f"Phantom.random({seed}) failed its checks: {entry['problems']}")
        meta = read_meta(path)
        made_by = meta.get("extra", {}).get("generator")
        if made_by != self.fingerprint:
            raise StalePhantomError(
                f"{path} was built by generator {made_by!r}, not {self.fingerprint!r}: delete "
                f"it and rebuild with `kvd phantoms build --out {self.folder}`"
            )
        return Phantom.load(path)

    # ------------------------------------------------------------------ building
    def build(
        self,
        seeds: Iterable[int],
        *,
        jobs: int = 2,
        progress: bool = True,
        log: Callable[[str], None] | None = print,
    ) -> BuildReport:
        """Build the phantoms of ``seeds`` that the pool lacks, ``jobs`` at a time.

        Files of another generator are removed first (they are stale), then the missing
        seeds are built in worker processes (a tqdm bar), each checked
        (:func:`check_phantom`) and saved atomically; ``manifest.json`` is rewritten after
        each one, so an interrupted build resumes where it stopped. Ctrl-C stops the
        workers and returns with ``interrupted`` set.

        Args:
            seeds: ``Phantom.random`` seeds (>= 0).
            jobs: Worker processes (one per core; 1 builds in this process).
            progress: Show the bar.
            log: Where to say what is done (None: silent).
        """
        from tqdm import tqdm

        wanted = sorted(set(int(s) for s in seeds))
        if any(s < 0 for s in wanted):
            raise ValueError(f"phantom seeds must be >= 0, got {wanted[0]}")
        if not (isinstance(jobs, int) and 1 <= jobs <= 64):
            raise ValueError(f"jobs must be an int in [1, 64], got {jobs!r}")
        t0 = time.perf_counter()
        self.folder.mkdir(parents=True, exist_ok=True)
        report = BuildReport()
        report.removed_stale = self._remove_stale(log)
        self._remove_old_temporaries()
        have = set(self.seeds())
        report.present = [s for s in wanted if s in have]
        todo = [s for s in wanted if s not in have]
        entries = dict(self.manifest().get("phantoms", {}))
        for s in report.present:
            if str(s) not in entries or entries[str(s)].get("file") != self.path(s).name:
                entries[str(s)] = {
                    "seed": s,
                    "file": self.path(s).name,
                    "arch_type": _arch_type_of(read_meta(self.path(s))),
                }
        bar = tqdm(total=len(todo), desc="phantoms", unit="phantom", disable=not progress)

        def done(entry: dict[str, Any]) -> None:
            if "problems" in entry:
                report.failed[entry["seed"]] = entry["problems"]
            else:
                report.built.append(entry["seed"])
                entries[str(entry["seed"])] = entry
                self._write_manifest(entries)
            bar.update(1)

        try:
            if jobs == 1 or len(todo) <= 1:
                for s in todo:
                    done(build_phantom_file(s, self.folder, self.fingerprint))
            else:
                self._build_parallel(todo, jobs, done)
        except KeyboardInterrupt:
            report.interrupted = True
        finally:
            bar.close()
            self._write_manifest(entries)
        report.built.sort()
        report.wall_s = time.perf_counter() - t0
        if log is not None:
            state = "interrupted" if report.interrupted else "done"
            log(
                f"phantom pool {self.folder} ({state}): {len(report.built)} built, "
                f"{len(report.present)} already there, {report.removed_stale} stale removed, "
                f"{len(report.failed)} failed, in {report.wall_s:.0f} s"
            )
        return report

    def _build_parallel(
        self, todo: list[int], jobs: int, done: Callable[[dict[str, Any]], None]
    ) -> None:
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        _init_worker()
        # spawn: a fresh interpreter per worker, safe whatever threads this process runs.
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker)
        try:
            pending: set[Any] = set()
            queue = list(todo)
            while queue or pending:
                while queue and len(pending) < 2 * jobs:  # a short queue: Ctrl-C stops soon
                    pending.add(
                        pool.submit(build_phantom_file, queue.pop(0), self.folder, self.fingerprint)
                    )
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    done(f.result())
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)

    def _write_manifest(self, entries: dict[str, Any]) -> None:
        ordered = {k: entries[k] for k in sorted(entries, key=int)}
        _write_atomic_json(
            self.folder / MANIFEST,
            {
                "format": POOL_FORMAT,
                "generator": self.fingerprint,
                "generator_version": GENERATOR_VERSION,
                "phantoms": ordered,
            },
        )

    def _remove_stale(self, log: Callable[[str], None] | None) -> int:
        stale = [p for _, fp, p in self._files() if fp != self.fingerprint]
        for p in stale:
            p.unlink(missing_ok=True)
        if stale and log is not None:
            log(
                f"phantom pool {self.folder}: removed {len(stale)} phantoms of another "
                f"generator (this one: {self.fingerprint}); they are rebuilt"
            )
        return len(stale)

    def _remove_old_temporaries(self) -> None:
        now = time.time()
        for p in self.folder.glob(".*.tmp-*"):
            try:
                if now - p.stat().st_mtime > _TMP_MAX_AGE_S:
                    p.unlink()
            except FileNotFoundError:
                pass  # another builder moved or removed it


def _arch_type_of(meta: dict) -> str:
    """Arch type from a phantom file's metadata (what ``Phantom.arch_type`` says)."""
    from kvd.phantom.phantom import classify_arch

    if meta.get("params", {}).get("bovine"):
        return "bovine"
    return classify_arch(float(meta["anatomy"]["bca_height_lca_diameters"]))


# ----------------------------------------------------------------------------- phantom specs


@dataclass(frozen=True)
class PhantomSet:
    """Which phantoms a command runs on (``--phantoms``).

    Attributes:
        spec: What was given (``random:LOW-HIGH``, ``pool:DIR``, or a phantom name).
        seeds: ``[low, high)`` of ``Phantom.random`` seeds; None for a named phantom.
        folder: The pool folder the phantoms are loaded from (None: built in memory).
        name: The named phantom (``arch-I`` ...), when not random.
    """

    spec: str
    seeds: tuple[int, int] | None = None
    folder: Path | None = None
    name: str | None = None

    @property
    def seed_list(self) -> list[int]:
        """The seeds, in order (empty for a named phantom)."""
        return [] if self.seeds is None else list(range(*self.seeds))

    def describe(self) -> str:
        if self.seeds is None:
            return str(self.name)
        lo, hi = self.seeds
        where = f" from {self.folder}" if self.folder is not None else ""
        return f"{hi - lo} random phantoms (seeds {lo}-{hi - 1}){where}"


def parse_phantoms(spec: str, pool_dir: str | Path | None = None) -> PhantomSet:
    """Parse a ``--phantoms`` value.

    ``random:LOW-HIGH``: ``Phantom.random`` seeds ``LOW .. HIGH-1`` (a Python range; one seed:
    ``random:SEED``), kept in ``pool_dir`` when given. ``pool:DIR``: every seed of the pool in
    ``DIR``, which must form one range (what ``kvd phantoms build --seeds LOW HIGH`` makes).
    Anything else is a named phantom (``arch-I``, ``arch-II``, ``arch-III``, ``bovine``).

    Raises:
        ValueError: A malformed value or an empty or gapped pool (the message says why).
    """
    if spec.startswith("random:"):
        body = spec.split(":", 1)[1]
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", body)
        if not m:
            raise ValueError(f"--phantoms {spec!r}: expected random:LOW-HIGH (e.g. random:0-1000)")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo + 1
        if hi <= lo:
            raise ValueError(
                f"--phantoms {spec!r}: HIGH must be above LOW (random:LOW-HIGH is seeds "
                f"LOW..HIGH-1)"
            )
        return PhantomSet(spec, (lo, hi), None if pool_dir is None else Path(pool_dir))
    if spec.startswith("pool:"):
        folder = Path(spec.split(":", 1)[1])
        pool = PhantomPool(folder)
        seeds = pool.all_seeds()
        if not seeds:
            raise ValueError(
                f"--phantoms {spec!r}: no phantoms in {folder} (build them with `kvd phantoms "
                f"build --seeds LOW HIGH --out {folder}`)"
            )
        lo, hi = seeds[0], seeds[-1] + 1
        if len(seeds) != hi - lo:
            missing = sorted(set(range(lo, hi)) - set(seeds))
            raise ValueError(
                f"--phantoms {spec!r}: the pool's seeds {lo}-{hi - 1} have gaps (missing "
                f"{_ranges(missing)}): give --phantoms random:LOW-HIGH --pool {folder}, or "
                f"fill them with `kvd phantoms build --seeds {lo} {hi} --out {folder}`"
            )
        return PhantomSet(spec, (lo, hi), folder)
    from kvd.phantom.geometry import NAMED_PARAMS

    if spec not in NAMED_PARAMS:
        raise ValueError(
            f"--phantoms {spec!r}: give random:LOW-HIGH, pool:DIR or one of {sorted(NAMED_PARAMS)}"
        )
    return PhantomSet(spec, name=spec)


def _ranges(seeds: list[int]) -> str:
    """'3-5, 9' for [3, 4, 5, 9] (the first few runs)."""
    runs: list[list[int]] = []
    for s in seeds:
        if runs and s == runs[-1][1] + 1:
            runs[-1][1] = s
        else:
            runs.append([s, s])
    text = ", ".join(f"{a}-{b}" if a != b else str(a) for a, b in runs[:5])
    return text + (", ..." if len(runs) > 5 else "")
