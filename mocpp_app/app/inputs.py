"""Every message a browser sends is checked against what the server offered, before viser applies it.

viser 1.1.1 (pinned) applies any GUI update a client sends: any property (a client could rewrite a
dropdown's options, enable a disabled button), any value (a structure "choice" that is a path on
disk, NaN in a number field), and it buffers an upload's parts until the whole declared size has
arrived. This filter sits between viser's websocket and its GUI handlers (it replaces their
registration on the server's message interface) and lets through only:

- updates of `value` alone, for enabled inputs; a dropdown's or button group's value among the
  options the server set (clients cannot change options: only `value` passes), numbers finite and
  within the input's min/max, checkboxes booleans, text of bounded length, buttons `True`;
- uploads whose declared size is within the limit, for the enabled upload button, at most
  `MAX_CONCURRENT_UPLOADS` at a time, whose parts never add up to more than they declared: refused
  at the start message, so an over-limit file is never held in memory (its parts are dropped as
  they arrive).

Share-URL requests (which would open a public tunnel) are dropped. What is refused is reported
through `on_refused(client_id, message)` as one line.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import viser
from viser import _messages

MAX_TEXT = 4096
MAX_CONCURRENT_UPLOADS = 2
MAX_FILENAME = 255


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _label(handle: Any) -> str:
    return str(getattr(handle._impl.props, "label", "") or "input")


def check_value(handle: Any, value: Any) -> str | None:
    """Why a client's `value` for this input is refused, or None when the server offered it."""
    props = handle._impl.props
    label = _label(handle)
    if isinstance(handle, viser.GuiUploadButtonHandle):
        return f"{label}: files come only through an upload"
    if isinstance(handle, viser.GuiButtonHandle):
        return None if value is True else f"{label}: not a button press"
    options = getattr(props, "options", None)
    if options is not None:  # dropdowns and button groups
        if not isinstance(value, str) or value not in tuple(options):
            return f"{label}: {str(value)[:40]!r} is not one of the choices offered; ignored"
        return None
    if isinstance(handle, viser.GuiCheckboxHandle):
        return None if isinstance(value, bool) else f"{label}: must be true or false"
    if isinstance(handle, viser.GuiTextHandle):
        if not isinstance(value, str) or len(value) > MAX_TEXT:
            return f"{label}: text longer than {MAX_TEXT} characters; ignored"
        return None
    if hasattr(props, "min") and hasattr(props, "max"):  # numbers and sliders
        if not _is_number(value) or not math.isfinite(value):
            return f"{label}: {str(value)[:40]} is not a finite number; ignored"
        low, high = props.min, props.max
        if (low is not None and value < low) or (high is not None and value > high):
            return f"{label}: {value} is outside [{low}, {high}]; ignored"
        return None
    return f"{label}: this input does not take values from the page"


class ClientMessageFilter:
    """Install once per server (after the GUI API exists, before anyone connects)."""

    def __init__(
        self,
        server: viser.ViserServer,
        max_upload_bytes: int,
        on_refused: Callable[[int, str], None],
        on_upload_refused: Callable[[int, str, str], None] | None = None,
    ) -> None:
        self.gui = server.gui
        self.max_upload_bytes = int(max_upload_bytes)
        self.on_refused = on_refused
        self.on_upload_refused = on_upload_refused  # (client id, source component uuid, transfer uuid)
        self.refused: list[str] = []  # every refusal (tests read it)
        ws = self.gui._websock_interface
        self._gui_update = self.gui._handle_gui_updates
        self._upload_start = self.gui._handle_file_transfer_start
        self._upload_part = self.gui._handle_file_transfer_part
        for cls, original, mine in (
            (_messages.GuiUpdateMessage, self._gui_update, self._filter_update),
            (_messages.FileTransferStartUpload, self._upload_start, self._filter_upload_start),
            (_messages.FileTransferPart, self._upload_part, self._filter_upload_part),
        ):
            ws.unregister_handler(cls, original)  # raises if viser stopped registering it: fail loudly
            ws.register_handler(cls, mine)
        for cls in (_messages.ShareUrlRequest,):
            if cls in ws._incoming_handlers:
                ws.unregister_handler(cls)

    def _refuse(self, client_id: int, message: str) -> None:
        self.refused.append(message)
        self.on_refused(client_id, message)

    async def _filter_update(self, client_id: int, message: _messages.GuiUpdateMessage) -> None:
        handle = self.gui._gui_input_handle_from_uuid.get(message.uuid)
        if handle is None or handle._impl.removed:
            return
        updates = message.updates if isinstance(message.updates, dict) else {}
        if set(updates) != {"value"}:
            self._refuse(client_id, f"{_label(handle)}: only its value can be changed from the page; ignored")
            return
        if getattr(handle._impl.props, "disabled", False):
            return  # a click that raced the server disabling it (or a forged one): nothing to say
        why = check_value(handle, updates["value"])
        if why is not None:
            self._refuse(client_id, why)
            return
        await self._gui_update(client_id, message)

    def _filter_upload_start(self, client_id: int, message: _messages.FileTransferStartUpload) -> None:
        handle = self.gui._gui_input_handle_from_uuid.get(message.source_component_uuid)
        if not isinstance(handle, viser.GuiUploadButtonHandle) or handle._impl.removed:
            return
        name = message.filename if isinstance(message.filename, str) else "?"
        size, parts = message.size_bytes, message.part_count
        why = None
        if handle._impl.props.disabled:
            why = f"{name[:80]}: uploads are disabled right now"
        elif not isinstance(size, int) or not isinstance(parts, int) or size < 0 or parts < 0:
            why = f"{name[:80]}: malformed upload"
        elif size > self.max_upload_bytes:
            why = (
                f"{name[:80]}: {size / 2**20:.1f} MiB is over the {self.max_upload_bytes / 2**20:.0f} MiB "
                "upload limit; refused before transfer"
            )
        elif parts > max(size, 1) or (size > 0 and parts == 0):
            why = f"{name[:80]}: malformed upload (parts do not match its size)"
        elif len(name) > MAX_FILENAME:
            why = "upload refused: file name too long"
        elif len(self.gui._current_file_upload_states) >= MAX_CONCURRENT_UPLOADS:
            why = f"{name[:80]}: another upload is in progress; try again when it has finished"
        if why is not None:
            self._refuse(client_id, why)
            if self.on_upload_refused is not None:
                self.on_upload_refused(client_id, message.source_component_uuid, message.transfer_uuid)
            return
        self._upload_start(client_id, message)

    def _filter_upload_part(self, client_id: int, message: _messages.FileTransferPart) -> None:
        state = self.gui._current_file_upload_states.get(message.transfer_uuid)
        if state is None:
            return  # refused (or unknown) transfer: its parts are dropped as they arrive
        if state["client_id"] != client_id or not isinstance(message.content, bytes):
            return
        if state["transferred_bytes"] + len(message.content) > state["total_bytes"]:
            self.gui._current_file_upload_states.pop(message.transfer_uuid, None)
            self._refuse(client_id, f"{state['filename'][:80]}: sent more bytes than it declared; refused")
            return
        self._upload_part(client_id, message)

    def in_flight_bytes(self) -> int:
        """Bytes of uploads being received now (bounded by MAX_CONCURRENT_UPLOADS x the limit)."""
        return sum(s["transferred_bytes"] for s in list(self.gui._current_file_upload_states.values()))
