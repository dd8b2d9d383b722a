"""Crop-descriptor ablation and mutual-match counts (eval.landmark_check)."""
import numpy as np
import pytest

from eval.landmark_check import CROP_DESCRIPTORS, describe_crops, main, score_matrices
from landmarks.config import MatchConfig
from landmarks.score import pair_score
from shared_data import needs_bing


def test_score_matrices_equal_the_reference_pair_score_image_by_image():
    rng = np.random.default_rng(0)
    unit = lambda n, d=16: (lambda x: x / np.linalg.norm(x, axis=1, keepdims=True))(rng.random((n, d)).astype(np.float32))
    q = [unit(5), unit(3)]
    db = [unit(4), unit(6), unit(2)]
    size = lambda n: rng.uniform(10, 100, (n, 2)).astype(np.float32)
    qs, dbs = [size(5), size(3)], [size(4), size(6), size(2)]
    cfg = MatchConfig(shortlist=0, match_baseline="none")   # the pairwise reference scores a pair alone
    scores, mutual = score_matrices(q, qs, db, dbs, cfg)
    for i in range(2):
        for j in range(3):
            ref, n = pair_score(q[i], qs[i], db[j], dbs[j], cfg)
            assert scores[i, j] == pytest.approx(ref, abs=1e-6) and mutual[i, j] == n


def test_hog_crop_descriptors_are_unit_rows_and_empty_crops_give_no_rows():
    crops = np.random.default_rng(1).integers(0, 256, (3, 120, 160)).astype(np.uint8)
    d = describe_crops("hog", crops, encoder=None)
    assert d.shape == (3, 3648)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    assert describe_crops("hog", crops[:0], encoder=None).shape == (0, 3648)


@needs_bing
def test_command_on_the_mini_set_prints_every_crop_descriptor(tmp_path, mini_dir, capsys):
    from shared_data import BING_DIR

    (tmp_path / "gardens_point_mini").symlink_to(mini_dir)
    config = tmp_path / "few.toml"   # 25 boxes an image, not the default's 200: the same code, an eighth of the crops
    config.write_text("[proposals]\nn_landmarks = 25\n")
    assert main(["--data-root", str(tmp_path), "--sets", "gp_mini", "--bing-dir", str(BING_DIR),
                 "--config", str(config)]) == 0
    rows = [l for l in capsys.readouterr().out.splitlines() if l.startswith("gp_mini")]
    assert [r.split(" | ")[1] for r in rows] == list(CROP_DESCRIPTORS)
    assert all("25 boxes/image" in r for r in rows)
    for r in rows:
        r1, auc, true_pairs, all_pairs = (float(x) for x in r.split(" | ")[2:])
        assert 0 <= r1 <= 1 and 0 <= auc <= 1 and true_pairs >= 0 and all_pairs >= 0


def test_command_names_an_unknown_set(capsys):
    assert main(["--sets", "gp_everything"]) == 2
    assert "unknown real set" in capsys.readouterr().err


def test_command_names_a_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[proposals]\nn_landmarks = -3\n")
    assert main(["--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --config:") and "n_landmarks" in err and "Traceback" not in err
    assert main(["--config", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err


@needs_bing
def test_recogniser_crop_descriptors_are_those_describe_stores(mini_dir):
    # the "recogniser" row must check what the pipeline matches: centred, then whitened
    from shared_data import BING_DIR

    from calc_core import CalcEncoder
    from eval.landmark_check import crop_descriptors, image_landmarks
    from landmarks import PlaceRecognizer, ProposalConfig, RecognizerConfig
    from landmarks.images import load_image

    recognizer = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(n_landmarks=25, bing_dir=str(BING_DIR))))
    assert recognizer.whitens_landmarks   # the bundled crop weights carry a landmark whitening
    path = mini_dir / "night" / "3.jpg"
    lm = image_landmarks(recognizer, path)
    encoders = {"calc": recognizer.encoder, "untrained": CalcEncoder.untrained(0, precision="fp32")}
    rows = dict(crop_descriptors([lm], encoders, recognizer.config.crops.centre,
                                 recognizer.encoder.landmark_whitening))
    assert list(rows) == list(CROP_DESCRIPTORS)
    got = rows["recogniser"][0]
    want = recognizer.describe(load_image(path)).landmarks
    assert got.shape == want.shape == (25, recognizer.landmark_dim)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # without the whitening they are the 'calc' row's 1,064-D descriptors, which describe does not store
    plain = rows["calc"][0]
    assert plain.shape == (25, 1064)
