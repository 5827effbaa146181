"""Motor timing and movement-range bookkeeping of the feeding-robot model."""

import math

import pytest

from kvd.robot import ActionLimits, MotorConfig, rotation_time_ms, translation_time_ms


def test_default_translation_time_matches_hand_computed_value():
    # T_P = 60000 * 20 / (2 pi * 1000 * 0.02 * (8 + 0.2)) = 1_200_000 / (2 pi * 164) ms
    expected = 1_200_000.0 / (2.0 * math.pi * 164.0)
    assert translation_time_ms(20.0, MotorConfig()) == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(1164.55, abs=0.01)


def test_default_rotation_time_matches_hand_computed_value():
    # T_R = 60000 * 90 / (360 * 1000 * 0.02 * 0.5) = 5_400_000 / 3600 = 1500 ms
    assert rotation_time_ms(90.0, MotorConfig()) == pytest.approx(1500.0, rel=1e-12)


def test_times_use_magnitude_and_scale_linearly():
    m = MotorConfig()
    assert translation_time_ms(-7.5, m) == pytest.approx(translation_time_ms(7.5, m))
    assert rotation_time_ms(-45.0, m) == pytest.approx(0.5 * rotation_time_ms(90.0, m))
    assert translation_time_ms(0.0, m) == 0.0


def test_custom_motor_parameters_enter_the_formulas():
    m = MotorConfig(
        push_rpm=600.0,
        rotate_rpm=300.0,
        reduction_ratio=0.1,
        wheel_radius_mm=5.0,
        wheel_correction_mm=-0.5,
        gear_ratio=2.0,
    )
    # 60000 * 10 / (2 pi * 600 * 0.1 * 4.5) and 60000 * 180 / (360 * 300 * 0.1 * 2)
    assert translation_time_ms(10.0, m) == pytest.approx(600000.0 / (2 * math.pi * 270.0))
    assert rotation_time_ms(180.0, m) == pytest.approx(10_800_000.0 / 21600.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"push_rpm": 0.0},
        {"rotate_rpm": -1.0},
        {"reduction_ratio": float("nan")},
        {"gear_ratio": float("inf")},
        {"wheel_radius_mm": 1.0, "wheel_correction_mm": -1.0},
    ],
)
def test_motor_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError, match="MotorConfig"):
        MotorConfig(**kwargs)


def test_action_limits_range_and_validation():
    lim = ActionLimits(forward_range_mm=100.0, backward_range_mm=10.0)
    assert lim.in_range(0.0) and lim.in_range(100.0) and lim.in_range(-10.0)
    assert not lim.in_range(100.01) and not lim.in_range(-10.01)
    with pytest.raises(ValueError, match="max_translation_mm"):
        ActionLimits(max_translation_mm=0.0)
