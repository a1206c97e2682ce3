"""The latest display frame for the network: PNG on request, JPEG for the frame stream,
optionally annotated (depth scale, orientation marker, vessel names)."""
from __future__ import annotations

import cv2
import numpy as np

from ..console import ConsoleService
from ..errors import Conflict
from ..image_overlay import ImageGeometry, annotate


class DisplayFrames:
    """Encodes the simulation's display frame; each JPEG view once per frame, however many
    clients watch it."""

    def __init__(self, service: ConsoleService):
        self.service = service
        probe = service.env_config.probe
        self.geometry = ImageGeometry(depth_mm=float(probe.depth_mm), width_mm=float(probe.footprint_mm))
        self._jpeg: dict[tuple[bool, bool], tuple[int, bytes]] = {}

    def _view(self, img: np.ndarray, annotated: bool, labels: bool) -> np.ndarray:
        if annotated or labels:
            return annotate(img, self.geometry, self.service.loop.display_labels() if labels else None)
        return img

    def png(self, annotated: bool, labels: bool) -> tuple[int, bytes]:
        """``(frame id, PNG)`` of the newest frame; 409 before the first one is rendered."""
        fid, img = self.service.loop.display_frame()
        if img is None:
            raise Conflict("no frame rendered yet")
        ok, buf = cv2.imencode(".png", self._view(img, annotated, labels))
        return fid, buf.tobytes()

    def latest_jpeg(self, annotated: bool, labels: bool) -> tuple[int, bytes]:
        """``(frame id, JPEG)`` of the newest frame (``(-1, b"")`` before the first one)."""
        key = (annotated, labels)
        fid, img = self.service.loop.display_frame()
        cid, data = self._jpeg.get(key, (-1, b""))
        if img is not None and fid != cid:
            ok, buf = cv2.imencode(".jpg", self._view(img, annotated, labels), [cv2.IMWRITE_JPEG_QUALITY, 85])
            if ok:
                cid, data = fid, buf.tobytes()
                self._jpeg[key] = (cid, data)
        return cid, data
