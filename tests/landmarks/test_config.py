"""The shipped recogniser configs: the defaults file is the defaults, the presets change only
what they say they change."""
from __future__ import annotations

from pathlib import Path

from landmarks import RecognizerConfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_landmarks_toml_holds_every_default():
    assert RecognizerConfig.from_toml(CONFIGS / "landmarks.toml").to_dict() == RecognizerConfig().to_dict()


def test_realtime_preset_changes_only_the_storage():
    preset = flat(RecognizerConfig.from_toml(CONFIGS / "realtime.toml").to_dict())
    default = flat(RecognizerConfig().to_dict())
    assert {k for k in default if preset[k] != default[k]} == {"matching.storage"}
    assert preset["matching.storage"] == "int8"
