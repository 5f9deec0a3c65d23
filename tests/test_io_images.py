"""Image and depth readers on files written here with known content."""
import cv2
import numpy as np
import pytest

from momentba_plugin.errors import DatasetError
from momentba_plugin.io.base import Frame, Sequence
from momentba_plugin.io.images import FrameReader, read_depth, read_image


@pytest.fixture
def colour_png(tmp_path):
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[:, :, 2] = 200  # red in BGR order
    bgr[:, :, 0] = 10   # a little blue
    path = tmp_path / "c.png"
    cv2.imwrite(str(path), bgr)
    return path


def test_colour_modes(colour_png):
    rgb = read_image(colour_png, grey=False)
    assert rgb.shape == (4, 6, 3) and rgb.dtype == np.uint8
    assert (rgb[..., 0] == 200).all() and (rgb[..., 2] == 10).all()  # RGB order
    np.testing.assert_array_equal(read_image(colour_png, grey=None), rgb)
    grey = read_image(colour_png, grey=True)
    assert grey.shape == (4, 6)
    assert abs(int(grey[0, 0]) - round(0.299 * 200 + 0.114 * 10)) <= 1  # ITU-R 601 luma


def test_grey_modes(tmp_path):
    img = np.arange(24, dtype=np.uint8).reshape(4, 6) * 10
    cv2.imwrite(str(tmp_path / "g.png"), img)
    np.testing.assert_array_equal(read_image(tmp_path / "g.png"), img)
    np.testing.assert_array_equal(read_image(tmp_path / "g.png", grey=None), img)
    rgb = read_image(tmp_path / "g.png", grey=False)
    assert rgb.shape == (4, 6, 3) and (rgb == img[..., None]).all()


def test_16_bit_is_scaled_to_8_bit(tmp_path):
    img = (np.array([[0, 257, 257 * 128, 65535]], np.uint16))
    cv2.imwrite(str(tmp_path / "d.png"), img)
    np.testing.assert_array_equal(read_image(tmp_path / "d.png"), [[0, 1, 128, 255]])


def test_alpha_is_dropped(tmp_path):
    bgra = np.zeros((3, 3, 4), np.uint8)
    bgra[..., 1] = 77
    bgra[..., 3] = 255
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    rgb = read_image(tmp_path / "a.png", grey=False)
    assert rgb.shape == (3, 3, 3) and (rgb[..., 1] == 77).all()


def test_missing_empty_and_corrupt(tmp_path):
    with pytest.raises(DatasetError, match=r"image not found: .*nope.png"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"empty \(0 bytes\): .*empty.png"):
        read_image(tmp_path / "empty.png")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage that is not an image" * 10)
    with pytest.raises(DatasetError, match=r"cannot be decoded .*bad.png"):
        read_image(tmp_path / "bad.png")


def test_depth_png_and_npy(tmp_path):
    mm = np.array([[0, 1000, 2500]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    np.testing.assert_allclose(read_depth(tmp_path / "d.png"), [[0.0, 1.0, 2.5]])
    np.testing.assert_allclose(read_depth(tmp_path / "d.png", scale=5000.0), [[0.0, 0.2, 0.5]])
    np.save(tmp_path / "d.npy", np.array([[1.5, np.nan, np.inf, -1.0]], np.float32))
    depth = read_depth(tmp_path / "d.npy")
    assert depth.dtype == np.float32
    np.testing.assert_array_equal(depth, [[1.5, 0.0, 0.0, 0.0]])  # invalid -> 0, never NaN


def test_depth_errors(tmp_path):
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"rgb.png is uint8 .* expected one channel of uint16"):
        read_depth(tmp_path / "rgb.png")
    with pytest.raises(DatasetError, match="depth map not found"):
        read_depth(tmp_path / "none.npy")


def test_frame_reader_images_only_reads_no_depth(tmp_path):
    image, depth = tmp_path / "0.png", tmp_path / "0_depth.png"
    cv2.imwrite(str(image), np.full((6, 8), 7, np.uint8))
    depth.write_bytes(b"not a png")
    seq = Sequence("s", "folder", None, np.zeros(1), FrameReader([image], np.zeros(1), [depth], grey=True))
    with pytest.raises(DatasetError, match="0_depth.png"):
        seq[0]
    frame = seq.images_only()[0]
    assert frame.depth is None and frame.image.shape == (6, 8) and frame.image[0, 0] == 7
    plain = Sequence("p", "folder", None, np.zeros(1), lambda i: Frame(0.0, np.zeros((2, 2), np.uint8)))
    assert plain.images_only() is plain  # a loader without `images_only` is kept
