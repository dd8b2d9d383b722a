"""Image folders in frame order (landmarks.images.list_images, natural_key)."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from landmarks.images import list_images, natural_key


def test_natural_sort_orders_numbers_by_value():
    names = ["img10.jpg", "img2.jpg", "img1.jpg", "Img3.jpg", "img20.jpg"]
    assert sorted(names, key=natural_key) == ["img1.jpg", "img2.jpg", "Img3.jpg", "img10.jpg",
                                              "img20.jpg"]


def test_natural_sort_handles_leading_zeros_and_plain_text():
    names = ["Image010.jpg", "Image002.jpg", "b.jpg", "a.jpg", "10.jpg", "9.jpg"]
    assert sorted(names, key=natural_key) == ["9.jpg", "10.jpg", "a.jpg", "b.jpg", "Image002.jpg",
                                              "Image010.jpg"]


def test_list_images_filters_and_sorts_naturally(tmp_path: Path):
    for name in ["10.jpg", "2.PNG", "1.jpeg", "3.tif", "4.webp"]:
        assert cv2.imwrite(str(tmp_path / name), np.full((8, 8, 3), 128, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "._2.jpg").write_bytes(b"macOS metadata")
    (tmp_path / "sub.jpg").mkdir()
    assert [p.name for p in list_images(tmp_path)] == ["1.jpeg", "2.PNG", "3.tif", "4.webp", "10.jpg"]


def test_list_images_names_a_missing_folder_and_a_file(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        list_images(tmp_path / "nowhere")
    (tmp_path / "a.jpg").write_bytes(b"x")
    with pytest.raises(NotADirectoryError, match="a.jpg is a file"):
        list_images(tmp_path / "a.jpg")


def test_db_add_and_eval_list_a_folder_the_same_way(tmp_path: Path):
    """One listing for every command: db add's keys come in the order eval and loops read frames."""
    from eval.datasets import list_images as eval_list_images
    from landmarks.cli import _image_files

    for name in ["10.png", "9.png", "._9.png"]:
        assert cv2.imwrite(str(tmp_path / name), np.zeros((8, 8), np.uint8))
    assert _image_files([str(tmp_path)]) == eval_list_images(tmp_path) == [tmp_path / "9.png", tmp_path / "10.png"]
