"""The shipped recogniser configs: the defaults file is the defaults, the presets change only
what they say they change."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from calc_core import CalcEncoder
from landmarks import ConfigError, PlaceRecognizer, RecognizerConfig
from landmarks.config import CropConfig, MatchConfig, ProposalConfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_landmarks_toml_holds_every_default():
    assert RecognizerConfig.from_toml(CONFIGS / "landmarks.toml").to_dict() == RecognizerConfig().to_dict()


def test_realtime_preset_changes_only_the_storage_the_landmark_count_and_what_they_need():
    preset = flat(RecognizerConfig.from_toml(CONFIGS / "realtime.toml").to_dict())
    default = flat(RecognizerConfig().to_dict())
    assert {k for k in default if preset[k] != default[k]} == {"matching.storage", "crops.centre",
                                                               "verification.enabled", "proposals.n_landmarks",
                                                               "matching.shortlist"}
    assert preset["matching.storage"] == "int8" and preset["crops.centre"] is False
    assert preset["verification.enabled"] is False
    assert preset["proposals.n_landmarks"] == 50 < default["proposals.n_landmarks"] == 400
    assert preset["matching.shortlist"] == 100 < default["matching.shortlist"] == 500   # large maps: speed


def test_loops_preset_changes_only_the_landmark_count_and_keeps_match_terms_as_measured():
    preset = flat(RecognizerConfig.from_toml(CONFIGS / "loops.toml").to_dict())
    default = flat(RecognizerConfig().to_dict())
    assert {k: preset[k] for k in default if preset[k] != default[k]} == {"proposals.n_landmarks": 50,
                                                                         "matching.match_baseline": "none"}


def test_the_built_in_loop_preset_is_the_loops_toml_file():
    # `loops` without --config uses the built-in one; the file is the same preset for LoopDetector
    # users and eval.loop_check
    from landmarks.loops import loop_preset

    assert loop_preset().to_dict() == RecognizerConfig.from_toml(CONFIGS / "loops.toml").to_dict()
    assert loop_preset() is not loop_preset() and loop_preset().proposals is not loop_preset().proposals


def test_int8_storage_with_centred_landmarks_is_refused_naming_both_options():
    from landmarks.config import ConfigError

    with pytest.raises(ConfigError, match="centre = false"):
        RecognizerConfig.from_dict({"matching": {"storage": "int8"}})


@pytest.mark.parametrize("text, message", [
    ('[matching]\nmethod = "fusoin"\n', "bad.toml: [matching] option 'method' = 'fusoin' is invalid"),
    ("[verification]\ninconsistent_weight = 2\n", "bad.toml: [verification] option 'inconsistent_weight' must be in [0, 1], got 2"),
    ("[proposals]\nn_landmarkz = 1\n", "bad.toml: [proposals]: unknown option(s) n_landmarkz"),
    ("[proposalz]\nx = 1\n", "bad.toml: unknown option(s) proposalz"),
    # an option written above its table's header
    ('method = "landmarks"\n[crops]\n', "bad.toml: unknown option(s) method (did you mean [matching] method?)"),
    # an unset variable in a generated file: not "the default"
    ('weights = ""\n', "bad.toml: option 'weights' is an empty path; leave the option out for the default"),
    ('[proposals]\nbing_dir = " "\n', "bad.toml: [proposals] option 'bing_dir' is an empty path"),
])
def test_config_errors_name_the_file_and_the_table(tmp_path: Path, text: str, message: str):
    """As a user reads them: the file, then the TOML table, then the option (not "bad.toml.matching")."""
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        RecognizerConfig.from_toml(path)
    assert message in str(info.value)


@pytest.mark.parametrize("build, mentions", [
    (lambda: RecognizerConfig(crops=CropConfig(equalize=True)), "[crops] option 'equalize' = True"),
    (lambda: RecognizerConfig(crops=CropConfig(aspect="Expand")), "[crops] option 'aspect'"),
    (lambda: RecognizerConfig(precision="fp16"), "option 'precision' = 'fp16'"),
    (lambda: RecognizerConfig(proposals=ProposalConfig(source="BING")), "[proposals] option 'source'"),
    (lambda: RecognizerConfig(proposals=ProposalConfig(n_landmarks=0)), "[proposals] option 'n_landmarks'"),
    (lambda: RecognizerConfig(matching=MatchConfig(fusion_weight=5)), "[matching] option 'fusion_weight'"),
    (lambda: RecognizerConfig(proposals=ProposalConfig(n_landmarks=4)), "min_landmarks = 5 is more than [proposals] "
                                                                        "n_landmarks = 4"),
    (lambda: RecognizerConfig(proposals={"n_landmarks": 10}), "option 'proposals' must be a ProposalConfig, got dict"),
    (lambda: RecognizerConfig(holistic_weights=""), "option 'holistic_weights' is an empty path"),
])
def test_a_config_built_in_python_is_checked_like_a_file(build, mentions):
    # a dataclass takes whatever it is given: CropConfig(equalize=True) would silently turn
    # equalisation off, n_landmarks=0 would send every query to the holistic fallback
    with pytest.raises(ConfigError) as err:
        PlaceRecognizer(build(), encoder=CalcEncoder.untrained(0, precision="fp32"))
    assert mentions in str(err.value) and str(err.value).startswith("RecognizerConfig: ")


def test_a_valid_config_built_in_python_is_kept_as_given():
    cfg = RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=7), crops=CropConfig(aspect="expand"))
    rec = PlaceRecognizer(cfg, encoder=CalcEncoder.untrained(0, precision="fp32"))
    assert rec.config is cfg and rec.config.proposals.n_landmarks == 7


def test_path_options_take_a_path_and_keep_it_as_text(tmp_path):
    from calc_core.encoder import BUNDLED_WEIGHTS
    cfg = RecognizerConfig(weights=Path(BUNDLED_WEIGHTS), holistic_weights=Path(BUNDLED_WEIGHTS),
                           proposals=ProposalConfig(source="grid", bing_dir=tmp_path))
    assert (cfg.weights, cfg.proposals.bing_dir) == (str(BUNDLED_WEIGHTS), str(tmp_path))
    assert RecognizerConfig.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()   # saved with a map as text
    PlaceRecognizer(cfg)    # and checked as text: a Path is not refused as "expected str"


def test_a_toml_file_with_a_byte_order_mark_is_read(tmp_path: Path):
    """Windows Notepad starts UTF-8 files with a BOM; the options after it count as without."""
    path = tmp_path / "notepad.toml"
    path.write_bytes("\ufeff[proposals]\nn_landmarks = 20\n".encode("utf-8"))
    assert RecognizerConfig.from_toml(path).proposals.n_landmarks == 20
    path.write_bytes("[proposals]\nn_landmarks = 20\n".encode("utf-16"))   # another encoding stays refused
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        RecognizerConfig.from_toml(path)


def test_relative_paths_in_a_toml_file_are_read_from_its_folder(tmp_path: Path, monkeypatch):
    folder = tmp_path / "site"
    folder.mkdir()
    home = str(Path("~/bing").expanduser())
    (folder / "landmarks.toml").write_text(
        f'weights = "w/crops.pt"\nholistic_weights = "{tmp_path}/hol.pt"\n[proposals]\nbing_dir = "~/bing"\n')
    monkeypatch.chdir(tmp_path.parent)   # elsewhere: the file is named from here
    cfg = RecognizerConfig.from_toml(Path(tmp_path.name) / "site" / "landmarks.toml")
    assert cfg.weights == str(folder / "w" / "crops.pt")
    assert cfg.holistic_weights == f"{tmp_path}/hol.pt"             # absolute: as given
    assert cfg.proposals.bing_dir == "~/bing" != home                # ~: as given, expanded where it is used
    # built in Python (or from a dict), a relative path stays relative to the current folder
    assert RecognizerConfig(weights="w/crops.pt").weights == "w/crops.pt"
    assert RecognizerConfig.from_dict({"weights": "w/crops.pt"}).weights == "w/crops.pt"


def test_training_recipes_keep_their_paths_from_where_training_runs():
    """Recipes are run from the repository root (their headers say so): out_dir stays as written."""
    from calc_core.train import load_config

    assert load_config(CONFIGS / "calc_recipes" / "v2_long.toml").out_dir == "runs/v2/long"


def test_numpy_scalars_are_taken_as_the_python_values_they_hold():
    import numpy as np

    cfg = RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=np.int64(7)),
                           matching=MatchConfig(fusion_weight=np.float64(0.25), cross_check=np.bool_(False),
                                                shortlist=np.int32(3)),
                           crops=CropConfig(centre=np.True_))
    cfg.verification.position_tolerance = np.int64(1)      # an integer is a number where a float goes
    PlaceRecognizer(cfg, encoder=CalcEncoder.untrained(0, precision="fp32"))
    got = (cfg.proposals.n_landmarks, cfg.matching.fusion_weight, cfg.matching.cross_check, cfg.matching.shortlist,
           cfg.crops.centre, cfg.verification.position_tolerance)
    assert got == (7, 0.25, False, 3, True, 1)
    assert [type(v) for v in got] == [int, float, bool, int, bool, int]
    from_dict = RecognizerConfig.from_dict({"proposals": {"n_landmarks": np.int16(9)}})
    assert type(from_dict.proposals.n_landmarks) is int and from_dict.proposals.n_landmarks == 9


@pytest.mark.parametrize("build, mentions", [
    (lambda np: ProposalConfig(source="grid", n_landmarks=np.float64(50)), "option 'n_landmarks' = 50.0"),
    (lambda np: ProposalConfig(source="grid", n_landmarks=np.bool_(True)), "option 'n_landmarks' = True"),
    (lambda np: ProposalConfig(source="grid", allow_download=np.int64(1)), "option 'allow_download' = 1"),
    (lambda np: ProposalConfig(source="grid", min_side=np.bool_(False)), "option 'min_side' = False"),
    (lambda np: ProposalConfig(source="grid", min_side=np.float64("nan")), "option 'min_side' = nan"),
])
def test_numpy_scalars_of_the_wrong_kind_stay_refused(build, mentions):
    import numpy as np

    with pytest.raises(ConfigError, match=re.escape(mentions)):
        PlaceRecognizer(RecognizerConfig(proposals=build(np)), encoder=CalcEncoder.untrained(0, precision="fp32"))


def test_a_shipped_preset_named_from_elsewhere_is_pointed_to(monkeypatch, tmp_path: Path):
    monkeypatch.chdir(tmp_path)   # configs/realtime.toml is the repository's, not this folder's
    with pytest.raises(ConfigError, match=r"not found: configs/realtime.toml \(relative to the current folder; "
                                          rf"the repository's is {re.escape(str(CONFIGS / 'realtime.toml'))}\)"):
        RecognizerConfig.from_toml("configs/realtime.toml")
    with pytest.raises(ConfigError, match=r"not found: configs/nothing.toml$"):   # no such preset: no hint
        RecognizerConfig.from_toml("configs/nothing.toml")
