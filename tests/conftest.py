"""Test-suite settings: the hypothesis profiles of the fuzz tests.

``HYPOTHESIS_PROFILE=slow make test`` (or ``pytest tests -k fuzz``) runs every fuzz test with
50x the examples of the default profile; the default keeps ``make test`` fast.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

# Fuzz tests ask for a share of max_examples (tests.helpers.fuzz_examples), so one number
# per profile scales them all. No deadline: this machine is shared and timings vary 10x.
settings.register_profile(
    "default",
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.register_profile(
    "slow",
    max_examples=5000,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
