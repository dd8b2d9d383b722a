"""The shipped recogniser configs: the defaults file is the defaults, the presets change only
what they say they change."""
from __future__ import annotations

from pathlib import Path

import pytest

from landmarks import RecognizerConfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_landmarks_toml_holds_every_default():
    assert RecognizerConfig.from_toml(CONFIGS / "landmarks.toml").to_dict() == RecognizerConfig().to_dict()


def test_realtime_preset_changes_only_the_storage_and_what_it_needs():
    preset = flat(RecognizerConfig.from_toml(CONFIGS / "realtime.toml").to_dict())
    default = flat(RecognizerConfig().to_dict())
    assert {k for k in default if preset[k] != default[k]} == {"matching.storage", "crops.centre",
                                                               "verification.enabled"}
    assert preset["matching.storage"] == "int8" and preset["crops.centre"] is False
    assert preset["verification.enabled"] is False


def test_int8_storage_with_centred_landmarks_is_refused_naming_both_options():
    from landmarks.config import ConfigError

    with pytest.raises(ConfigError, match="centre = false"):
        RecognizerConfig.from_dict({"matching": {"storage": "int8"}})
