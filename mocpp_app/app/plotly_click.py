"""A JavaScript bridge forwarding plotly_click events to Python (viser 1.1 never forwards them).

viser renders plotly figures itself and drops their events. We send a small script (through viser's
internal run-JavaScript message, so viser is pinned) that subscribes to `plotly_click` on every
`.js-plotly-plot` on the page and writes the clicked point into a GUI text field; that field's
`on_update` then fires in Python. The field is hidden by the script. Arrow keys (outside inputs)
are forwarded the same way so the operator can step along the front.

Payload written: ``mocpp-click:<seq>:<json>`` where json is ``{"c": curve, "p": point, "d":
customdata}`` for a click, or ``{"k": +1 | -1}`` for an arrow key.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import viser
from viser import _messages

PREFIX = "mocpp-click:"

_SCRIPT = r"""
(function () {
  if (window.__mocppBridge) { return; }
  window.__mocppBridge = true;
  var PREFIX = "%(prefix)s";
  var seq = 0;
  var setter = Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, "value").set;
  function bridgeInput() {
    var inputs = document.querySelectorAll("input");
    for (var i = 0; i < inputs.length; i++) {
      if (inputs[i].value.indexOf(PREFIX) === 0) { return inputs[i]; }
    }
    return null;
  }
  function send(payload) {
    var input = bridgeInput();
    if (!input) { return; }
    seq += 1;
    setter.call(input, PREFIX + Date.now() + "." + seq + ":" + JSON.stringify(payload));
    input.dispatchEvent(new Event("input", { bubbles: true }));
  }
  window.__mocppSend = send;
  function hide() {
    var input = bridgeInput();
    if (!input) { return; }
    var node = input;
    while (node && node.parentElement && !node.querySelector("label")) { node = node.parentElement; }
    var row = node && node.parentElement ? node.parentElement : node;
    if (row && row.style.display !== "none") { row.style.display = "none"; }
  }
  // The point of any visible run nearest the pointer in screen pixels (plotly's own pick prefers
  // some traces over others, so a click on one run's point could select another run's plan).
  function nearest(el, mev) {
    if (!mev || !el._fullLayout || !el._fullLayout.xaxis) { return null; }
    var fl = el._fullLayout, r = el.getBoundingClientRect();
    var mx = mev.clientX - r.left - fl._size.l, my = mev.clientY - r.top - fl._size.t;
    var best = null;
    for (var i = 0; i < el.data.length; i++) {
      var t = el.data[i];
      if (!t.customdata || t.visible === false || t.visible === "legendonly") { continue; }
      for (var j = 0; j < t.x.length; j++) {
        var dx = fl.xaxis.l2p(t.x[j]) - mx, dy = fl.yaxis.l2p(t.y[j]) - my;
        var d = dx * dx + dy * dy;
        if (best === null || d < best[3]) { best = [i, j, t.customdata[j], d]; }
      }
    }
    if (best) { best[3] = Math.sqrt(best[3]); }
    return best;
  }
  function bind() {
    var plots = document.querySelectorAll(".js-plotly-plot");
    for (var i = 0; i < plots.length; i++) {
      var el = plots[i];
      if (el.__mocppBound || typeof el.on !== "function") { continue; }
      el.__mocppBound = true;
      el.on("plotly_click", (function (plot) { return function (ev) {
        if (!ev || !ev.points || !ev.points.length) { return; }
        var pt = ev.points[0];
        var best = null;
        try { best = nearest(plot, ev.event); } catch (e) { best = null; }
        if (best) { send({ c: best[0], p: best[1], d: best[2], px: best[3] }); return; }
        send({ c: pt.curveNumber, p: pt.pointNumber, d: pt.customdata === undefined ? null : pt.customdata });
      }; })(el));
    }
    hide();
  }
  document.addEventListener("keydown", function (ev) {
    var t = ev.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.isContentEditable)) { return; }
    if (ev.key === "ArrowRight" || ev.key === "ArrowUp") { send({ k: 1 }); }
    else if (ev.key === "ArrowLeft" || ev.key === "ArrowDown") { send({ k: -1 }); }
  });
  setInterval(bind, 250);
})();
"""


class PlotlyClickBridge:
    """Install once per server; `on_click(payload)` and `on_key(step)` run in viser's thread pool."""

    def __init__(
        self,
        server: viser.ViserServer,
        on_click: Callable[[dict[str, Any]], None],
        on_key: Callable[[int], None] | None = None,
    ) -> None:
        self._on_click = on_click
        self._on_key = on_key
        self.field = server.gui.add_text("plot-click", initial_value=PREFIX, order=1e9)
        self.field.on_update(self._handle)
        # Server-level messages are replayed to every client that connects later, so one send
        # covers reloads and second browsers.
        server.gui._websock_interface.queue_message(
            _messages.RunJavascriptMessage(source=_SCRIPT % {"prefix": PREFIX})
        )

    def _handle(self, _event: Any) -> None:
        value = self.field.value
        if not value.startswith(PREFIX) or value == PREFIX:
            return
        _, _, body = value[len(PREFIX) :].partition(":")
        try:
            payload = json.loads(body)
        except (ValueError, RecursionError):  # anything a page sends: malformed or absurdly nested
            return
        if not isinstance(payload, dict):
            return
        if "k" in payload:
            step = payload["k"]
            if self._on_key is not None and isinstance(step, int | float) and step != 0:
                self._on_key(1 if step > 0 else -1)
            return
        self._on_click(payload)
