"""The ArUco dictionaries a marker feature may use: one list for the simulator and perception.

OpenCV's predefined dictionaries (``cv2.aruco.DICT_<name>``); the simulator draws a marker with
``generateImageMarker`` and perception detects it with ``ArucoDetector``, both from the name.
No rclpy import.
"""

from __future__ import annotations

import cv2

ARUCO_DICTIONARIES = ('4X4_50', '4X4_100', '5X5_50', '6X6_50', '6X6_250')


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined dictionary ``DICT_<name>`` (e.g. '4X4_50'); ValueError for another name."""
    if name not in ARUCO_DICTIONARIES:
        raise ValueError(f'aruco dictionary {name!r}: one of {", ".join(ARUCO_DICTIONARIES)}')
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, f'DICT_{name}'))


def square_cells(name: str) -> int:
    """Cells across a marker's black square of dictionary ``name``: its bits and a border cell
    on each side (``generateImageMarker`` with ``borderBits=1``)."""
    return aruco_dictionary(name).markerSize + 2


def check_marker_id(name: str, marker_id: int) -> None:
    """ValueError unless ``marker_id`` is an id of dictionary ``name``."""
    n = aruco_dictionary(name).bytesList.shape[0]
    if not 0 <= int(marker_id) < n:
        raise ValueError(f'aruco_id {marker_id}: dictionary {name} holds ids 0-{n - 1}')
