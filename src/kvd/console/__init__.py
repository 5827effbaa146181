"""The operator console in the browser: live view, teleoperation, autonomous runs, trials.

``kvd console`` serves :mod:`kvd.console.app` (FastAPI) over a :class:`ConsoleSession`
(:mod:`kvd.console.session`), the master-slave console of the paper's efficiency test:
every run is a trial saved to the session folder (:mod:`kvd.console.trials`) and, with
minari installed, a Minari episode (:mod:`kvd.console.demos`). See ``docs/console.md``.
FastAPI, uvicorn and minari are optional: ``pip install "kvd[console]"``.
"""

from kvd.console.config import ConsoleConfig, ConsoleError, PolicyChoice
from kvd.console.motion import ChunkConfig, StoppablePlatform
from kvd.console.session import ConsoleSession

__all__ = [
    "ChunkConfig",
    "ConsoleConfig",
    "ConsoleError",
    "ConsoleSession",
    "PolicyChoice",
    "StoppablePlatform",
]
