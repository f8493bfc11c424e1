"""write_image: the format by suffix, and a clear OSError where cv2.imwrite would only return False."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from csr_ros.viz.image_file import write_image


def test_png_is_exact_and_jpeg_close(tmp_path: Path) -> None:
    image = np.zeros((40, 60, 3), np.uint8)
    image[:, 30:] = (10, 200, 90)
    write_image(tmp_path / "a.png", image)
    write_image(tmp_path / "a.JPG", image)
    assert np.array_equal(cv2.imread(str(tmp_path / "a.png")), image)
    jpeg = cv2.imread(str(tmp_path / "a.JPG")).astype(int)
    assert jpeg.shape == image.shape and np.abs(jpeg - image).mean() < 4


@pytest.mark.parametrize("name", ["missing_dir/a.png", "a.not_an_image_format"])
def test_an_unwritable_path_raises_naming_it(tmp_path: Path, name: str) -> None:
    with pytest.raises(OSError, match="could not write") as err:
        write_image(tmp_path / name, np.zeros((4, 4, 3), np.uint8))
    assert str(tmp_path / name) in str(err.value)
