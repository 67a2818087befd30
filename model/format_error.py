"""The one exception of the point-cloud readers (model/formats.py, model/pointcloud2.py, model/ros2_cdr.py),
in a module of its own so that the readers can share it without importing each other."""

from __future__ import annotations


class FormatError(ValueError):
    """The bytes are not a valid point cloud of the claimed format. ``code`` is a stable machine name."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail
