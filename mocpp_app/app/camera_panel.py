"""What the cameras see at the current snapshot pose: per camera, its image ray cast from that pose
at a reduced resolution (coverage/camera_image.py), shaded on the left and coloured as the 3D view
colours the plan's triangles on the right (covered, missed, not reachable, or the best-GSD bins).

Rendering runs on one thread of its own, latest request wins: scrubbing or playing never queues
up images, and a render never waits for the coverage engine (the inspector thread)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import viser

from mocpp_app.app.scene import FRUSTA
from mocpp_app.app.words import md_escape
from mocpp_app.coverage.camera_image import CameraImager, coloured, shaded
from mocpp_app.coverage.snapshots import SnapshotTrack
from mocpp_app.geometry.structure import Structure

IMAGE_SIDE = 256  # px along an image's longer side (a 1024 px camera reduced, a 64 px one drawn finer)
MAX_CAMERAS = 4  # image slots in the panel; a larger rig shows its first four
GAP = 4


def side_by_side(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Two (H, W, 3) images with a thin gap between them."""
    gap = np.empty((left.shape[0], GAP, 3), np.uint8)
    gap[:] = (255, 255, 255)
    return np.concatenate([left, gap, right], axis=1)


class CameraPanel:
    """The camera images of the Inspect folder; `request` is safe to call from any thread."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.caption = gui.add_markdown("", visible=False)
        blank = np.zeros((2, 4, 3), np.uint8)
        self.labels = []
        self.images = []
        for _ in range(MAX_CAMERAS):
            self.labels.append(gui.add_markdown("", visible=False))
            self.images.append(gui.add_image(blank, format="jpeg", jpeg_quality=88, visible=False))
        self._lock = threading.Lock()
        self._want: tuple | None = None
        self._busy = False
        self._gen = 0
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="workbench-camera")
        self._imagers: dict[str, CameraImager] = {}
        self._last: tuple | None = None  # the last request shown (refresh renders it again)
        self.rendered = 0  # images shown so far (tests read it)
        self.last_ms: float | None = None

    def request(
        self,
        structure: Structure,
        track: SnapshotTrack,
        index: int,
        colours: Callable[[], np.ndarray],
    ) -> None:
        """Render snapshot `index` of `track` (the newest request replaces any not started yet)."""
        with self._lock:
            self._want = (self._gen, structure, track, int(index), colours)
            if self._busy:
                return
            self._busy = True
        self._pool.submit(self._loop)

    def refresh(self) -> None:
        """Render the last pose again (the colouring changed)."""
        with self._lock:
            last = self._last
        if last is not None:
            self.request(*last)

    def clear(self) -> None:
        """No plan: no images (a render under way is dropped when it finishes)."""
        with self._lock:
            self._gen += 1
            self._want = None
            self._last = None
        self.caption.visible = False
        for label, image in zip(self.labels, self.images):
            label.visible = image.visible = False

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _loop(self) -> None:
        while True:
            with self._lock:
                want, self._want = self._want, None
                if want is None:
                    self._busy = False
                    return
            try:
                self._render(*want)
            except Exception as exc:  # noqa: BLE001 - the page keeps working; say it once
                self.caption.content = (
                    f"<span style='color:#c62828'>camera images failed: {md_escape(str(exc))}</span>"
                )
                self.caption.visible = True

    def _imager(self, structure: Structure) -> CameraImager:
        key = structure.geometry_key
        imager = self._imagers.get(key)
        if imager is None:
            self._imagers.clear()  # one structure at a time
            imager = self._imagers[key] = CameraImager(structure.vertices, structure.faces)
        return imager

    def _render(self, gen: int, structure: Structure, track: SnapshotTrack, index: int, colours) -> None:
        t0 = time.perf_counter()
        imager = self._imager(structure)
        face_rgb = colours()
        shots = []
        for views in track.views(index)[:MAX_CAMERAS]:
            image = imager.render(views, max_side=IMAGE_SIDE, upscale=True)
            hit = image.ids >= 0
            gsd = image.gsd_mm[hit & image.counts]
            shots.append(
                (views.camera, side_by_side(shaded(image), coloured(image, face_rgb)), hit.mean(), gsd)
            )
        with self._lock:
            if gen != self._gen:
                return  # the plan or structure changed while rendering
            self._last = (structure, track, index, colours)
        for i, (label, handle) in enumerate(zip(self.labels, self.images)):
            if i >= len(shots):
                label.visible = handle.visible = False
                continue
            cam, rgb, filled, gsd = shots[i]
            r, g, b = FRUSTA[i % len(FRUSTA)]
            where = (
                f"GSD {np.min(gsd):.1f}–{np.max(gsd):.1f} mm/px" if len(gsd) else "sees no counting surface"
            )
            label.content = (
                f"<span style='color:#{r:02x}{g:02x}{b:02x}'>■</span> **{md_escape(cam.name)}** camera "
                f"({cam.size[0]}x{cam.size[1]} px, shown at {rgb.shape[0]} px high) · "
                f"{100 * filled:.0f} % of the image on the structure · {where}"
            )
            handle.image = rgb
            label.visible = handle.visible = True
        extra = len(track.cameras) - MAX_CAMERAS
        self.caption.content = (
            f"**what the cameras see** at snapshot {index + 1} of {len(track)}: shaded (left), "
            "coloured as the 3D view (right)" + (f"; {extra} more camera(s) not shown" if extra > 0 else "")
        )
        self.caption.visible = True
        self.rendered += 1
        self.last_ms = 1000.0 * (time.perf_counter() - t0)
