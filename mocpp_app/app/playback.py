"""Flying the shown plan: Play / Pause and a scrub slider over its snapshot poses (the poses the
coverage engine renders, coverage/snapshots.py). The vehicle moves along the path at a steady
speed (the whole plan in about PLAY_SECONDS), with one frustum per camera of the rig; the slider
follows the last snapshot passed, and every new snapshot is handed to `on_pose` (the camera images).

A new plan or a structure change stops the flight (`load`, `clear`): the play thread checks a
generation number on every step, so a stale thread never moves the new plan's vehicle."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import viser

from mocpp_app.app.scene import SceneView, camera_wxyz
from mocpp_app.coverage.snapshots import SnapshotTrack

PLAY_SECONDS = 20.0  # a whole plan plays in about this long, however long it is
FPS = 10.0  # vehicle updates per second while playing


class Playback:
    """The Play button, the snapshot slider and the play thread (safe to drive from any thread)."""

    def __init__(self, gui: viser.GuiApi, scene: SceneView, on_pose: Callable[[int], None]) -> None:
        self.scene = scene
        self.on_pose = on_pose
        self._lock = threading.Lock()
        self._track: SnapshotTrack | None = None
        self._size = 1.0
        self._s = 0.0  # distance flown (m)
        self._index = -1
        self._gen = 0
        self._thread: threading.Thread | None = None
        self.steps = 0  # vehicle moves made by the play thread (tests read it)
        self.play_seconds = PLAY_SECONDS
        self.play_btn = gui.add_button(
            "Play",
            icon=viser.Icon.PLAYER_PLAY,
            disabled=True,
            hint="fly the shown plan: the vehicle and its cameras' view cones move along the path",
        )
        self.play_btn.on_click(self._on_play)
        self.scrub = gui.add_slider(
            "snapshot",
            min=1,
            max=2,
            step=1,
            initial_value=1,
            disabled=True,
            hint="the snapshot poses the coverage engine renders, in flight order, counted from 1 as "
            "the text below says them",
        )
        self.scrub.on_update(self._on_scrub)
        self.md = gui.add_markdown("", visible=False)

    # -- what the panel calls -----------------------------------------------------------------------
    @property
    def playing(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    @property
    def index(self) -> int:
        return self._index

    def load(self, track: SnapshotTrack | None, size: float) -> None:
        """Show a (new) plan's track, paused at its first snapshot (None or empty: nothing to fly)."""
        self._stop()
        if track is None or len(track) == 0:
            self.clear()
            return
        with self._lock:
            self._track, self._size, self._s, self._index = track, float(size), 0.0, -1
        n = len(track)
        self.scrub.max = max(n, 2)
        self.scrub.value = 1
        self.scrub.disabled = False
        self.play_btn.disabled = False
        self._set_label(False)
        self._move(0.0, announce=True)

    def clear(self) -> None:
        """No plan shown (another structure, a plan on another structure): stop and hide."""
        self._stop()
        with self._lock:
            self._track, self._index = None, -1
        self.play_btn.disabled = True
        self.scrub.disabled = True
        self._set_label(False)
        self.md.visible = False
        self.scene.hide_vehicle()

    def close(self) -> None:
        self._stop()

    def play(self) -> None:
        """Start flying from where the vehicle is (from the start when it is at the end)."""
        with self._lock:
            track = self._track
            if track is None or self.playing:
                return
            if self._s >= track.length - 1e-9:
                self._s = 0.0
            self._gen += 1
            gen = self._gen
            self._thread = threading.Thread(target=self._run, args=(gen,), name="workbench-play", daemon=True)
            self._thread.start()
        self._set_label(True)

    def pause(self) -> None:
        self._stop()
        self._set_label(False)

    # -- callbacks --------------------------------------------------------------------------------------
    def _on_play(self, _event: object) -> None:
        if self.playing:
            self.pause()
        else:
            self.play()

    def seek(self, index: int) -> None:
        """Put the vehicle at snapshot `index` (what dragging the slider does; playing goes on from there)."""
        with self._lock:
            track = self._track
            if track is None:
                return
            i = int(np.clip(int(index), 0, len(track) - 1))
            self._s = float(track.arc[i])
            self._index = -1  # announce it even when it is the current one
        self._move(float(track.arc[i]), announce=True, index=i)

    def _on_scrub(self, event: object) -> None:
        if getattr(event, "client", None) is None:
            return  # moved by the play thread
        self.seek(int(self.scrub.value) - 1)

    # -- the flight ---------------------------------------------------------------------------------------
    def _run(self, gen: int) -> None:
        last = time.perf_counter()
        while True:
            time.sleep(1.0 / FPS)
            now = time.perf_counter()
            with self._lock:
                track = self._track
                if gen != self._gen or track is None:
                    return
                speed = max(track.length / self.play_seconds, 1e-6)
                self._s = min(self._s + speed * (now - last), track.length)
                s, done = self._s, self._s >= track.length - 1e-9
            last = now
            self._move(s, announce=True, gen=gen)
            self.steps += 1
            if done:
                with self._lock:
                    if gen != self._gen:
                        return
                self._set_label(False)
                return

    def _move(self, s: float, announce: bool, index: int | None = None, gen: int | None = None) -> None:
        """Put the vehicle at distance `s` flown; a new snapshot index moves the slider and is announced."""
        with self._lock:
            track = self._track
            if track is None or (gen is not None and gen != self._gen):
                return
            i = track.index_at(s) if index is None else index
            changed = i != self._index
            self._index = i
            size = self._size
        pos = track.position_at(s)
        quats = [camera_wxyz(track.forward[i, c], track.up[i, c]) for c in range(len(track.cameras))]
        lenses = [(np.radians(c.fov_v_deg), c.size[0] / c.size[1]) for c in track.cameras]
        self.scene.show_vehicle(pos, quats, lenses, size)
        if changed:
            if int(self.scrub.value) != i + 1:
                self.scrub.value = i + 1
            self.md.content = (
                f"snapshot {i + 1} of {len(track)} · edge {int(track.edge[i]) + 1} · "
                f"{float(track.arc[i]):.1f} of {track.length:.1f} m flown · "
                f"plays at {track.length / self.play_seconds:.2f} m/s"
            )
            self.md.visible = True
            if announce:
                self.on_pose(i)

    def _stop(self) -> None:
        with self._lock:
            self._gen += 1
            thread = self._thread
            self._thread = None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)

    def _set_label(self, playing: bool) -> None:
        label, icon = ("Pause", viser.Icon.PLAYER_PAUSE) if playing else ("Play", viser.Icon.PLAYER_PLAY)
        if self.play_btn.label != label:
            self.play_btn.label = label
            self.play_btn.icon = icon
