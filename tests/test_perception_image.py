"""sensor_msgs/Image fields -> array: each good layout read right, each malformed one refused.

``image_from_fields`` is rclpy-free; the node test checks it is what the node uses.
"""

from __future__ import annotations

import array

import numpy as np
import pytest

from ibvs_ilqg_ros.perception.feature import ImageFormatError, image_from_fields, to_gray


def test_mono8_without_and_with_row_padding():
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    out = image_from_fields('mono8', 3, 4, 4, img.tobytes())
    np.testing.assert_array_equal(out, img)
    padded = np.zeros((3, 7), np.uint8)
    padded[:, :4] = img
    padded[:, 4:] = 99  # padding bytes must not leak into the image
    out = image_from_fields('mono8', 3, 4, 7, array.array('B', padded.tobytes()))
    np.testing.assert_array_equal(out, img)


@pytest.mark.parametrize('encoding', ['bgr8', 'rgb8'])
def test_colour_layout_and_grey_conversion(encoding):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (5, 6, 3)).astype(np.uint8)
    rows = np.zeros((5, 20), np.uint8)
    rows[:, :18] = img.reshape(5, 18)
    out = image_from_fields(encoding, 5, 6, 20, rows.tobytes())
    np.testing.assert_array_equal(out, img)
    b, g, r = (img[:, :, i].astype(float) for i in ((0, 1, 2) if encoding == 'bgr8' else (2, 1, 0)))
    want = 0.299 * r + 0.587 * g + 0.114 * b
    assert np.abs(to_gray(out, encoding).astype(float) - want).max() <= 1.0


@pytest.mark.parametrize(
    ('fields', 'match'),
    [
        (('mono16', 4, 4, 8, bytes(32)), "unsupported encoding 'mono16'"),
        (('32FC1', 4, 4, 16, bytes(64)), "unsupported encoding '32FC1'"),
        (('', 4, 4, 4, bytes(16)), "unsupported encoding ''"),
        (('mono8', 0, 4, 4, b''), 'empty image: height 0'),
        (('mono8', 4, 0, 0, b''), 'empty image: height 4 x width 0'),
        (('mono8', -1, 4, 4, b''), 'empty image'),
        (('mono8', 4, 4, 3, bytes(12)), 'step 3 is shorter than a row'),
        (('bgr8', 4, 4, 8, bytes(32)), r'step 8 is shorter than a row: width 4 x 3'),
        (('mono8', 4, 4, 4, bytes(15)), r'data length 15 != step 4 x height 4 = 16'),
        (('mono8', 4, 4, 4, bytes(17)), r'data length 17 != step 4 x height 4 = 16'),
        (('rgb8', 4, 4, 12, b''), r'data length 0 != step 12'),
        (('mono8', 4, 4, 4, None), 'not a byte buffer'),
        (('mono8', 4, 4, 4, 'abcdabcdabcdabcd'), 'not a byte buffer'),
    ],
)
def test_malformed_fields_raise_naming_the_problem(fields, match):
    with pytest.raises(ImageFormatError, match=match):
        image_from_fields(*fields)


def test_to_gray_refuses_arrays_that_do_not_match_the_encoding():
    with pytest.raises(ImageFormatError, match='mono8 needs a uint8 array of 2'):
        to_gray(np.zeros((4, 4, 3), np.uint8), 'mono8')
    with pytest.raises(ImageFormatError, match='rgb8 needs'):
        to_gray(np.zeros((4, 4, 4), np.uint8), 'rgb8')
    with pytest.raises(ImageFormatError, match='uint8'):
        to_gray(np.zeros((4, 4), np.uint16), 'mono8')
    with pytest.raises(ImageFormatError, match="unsupported encoding 'yuv422'"):
        to_gray(np.zeros((4, 4), np.uint8), 'yuv422')
