"""Headless Chromium driven over the Chrome DevTools protocol, for the viewer's browser tests.

The transport is ``--remote-debugging-pipe``: Chromium reads JSON commands from its fd 3 and writes replies and
events to its fd 4, each message ending in a NUL byte. No websocket library and no port: two pipes.

WebGL without a GPU: ``--use-angle=swiftshader --enable-unsafe-swiftshader`` (ANGLE's CPU rasteriser). Pages
are opened from ``file://`` URLs with Chromium's default file policy (no ``--allow-file-access-from-files``),
as a user double-clicking the report gets it.

``python tests/builders/browser.py PAGE.html OUT.png`` screenshots a page's first viewer (used for
docs/img/viewer.png, see docs/design.md's viewer section).
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


def find_chromium() -> str | None:
    """The path of a Chromium / Chrome binary (``$PDM_CHROMIUM`` first), or None."""
    env = os.environ.get("PDM_CHROMIUM")
    if env:
        return env if Path(env).is_file() else shutil.which(env)
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class CDPError(RuntimeError):
    pass


class Browser:
    """One headless Chromium with one page attached (``self.session``). Use as a context manager."""

    def __init__(self, binary: str, *, width: int = 1200, height: int = 900, timeout: float = 60.0):
        self.timeout = timeout
        self._profile = tempfile.mkdtemp(prefix="pdm-chromium-")
        cmd_r, self._cmd_w = os.pipe()
        self._resp_r, resp_w = os.pipe()
        # Put the child's ends above 10 so the dup2 onto 3 and 4 cannot overwrite one with the other.
        hi_r, hi_w = fcntl.fcntl(cmd_r, fcntl.F_DUPFD, 10), fcntl.fcntl(resp_w, fcntl.F_DUPFD, 10)
        os.close(cmd_r)
        os.close(resp_w)

        def child_fds() -> None:
            os.dup2(hi_r, 3)
            os.dup2(hi_w, 4)

        args = [binary, "--headless=new", "--remote-debugging-pipe", f"--user-data-dir={self._profile}",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run",
                "--no-default-browser-check", "--disable-extensions", "--disable-dev-shm-usage",
                "--disable-background-networking", "--mute-audio", f"--window-size={width},{height}",
                "about:blank"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium refuses to run as root with its sandbox
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, preexec_fn=child_fds, close_fds=False)
        os.close(hi_r)
        os.close(hi_w)
        self._buf = b""
        self._next_id = 0
        self.events: list[dict] = []
        try:
            target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
            self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            self.call("Page.enable", session=True)
            self.call("Runtime.enable", session=True)
            self.call("Emulation.setDeviceMetricsOverride", {"width": width, "height": height,
                                                              "deviceScaleFactor": 1, "mobile": False}, session=True)
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------------------------------ transport
    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CDPError("timed out waiting for Chromium")
            ready, _, _ = select.select([self._resp_r], [], [], left)
            if ready:
                chunk = os.read(self._resp_r, 1 << 20)
                if not chunk:
                    exited = self.proc.poll() is not None
                    err = self.proc.stderr.read().decode(errors="replace")[-2000:] if exited else ""
                    raise CDPError(f"Chromium closed the pipe (exit {self.proc.poll()}): {err}")
                self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method: str, params: dict | None = None, *, session: bool = False) -> dict:
        """Send one command and wait for its reply (events that arrive meanwhile go to ``self.events``)."""
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise CDPError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def wait_event(self, method: str, timeout: float | None = None) -> dict:
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            for i, ev in enumerate(self.events):
                if ev.get("method") == method:
                    return self.events.pop(i)
            self.events.append(self._read_message(deadline))

    # ------------------------------------------------------------------------------------------ page helpers
    def open(self, url: str) -> None:
        self.events.clear()
        self.call("Page.navigate", {"url": url}, session=True)
        self.wait_event("Page.loadEventFired")

    def eval(self, expression: str, *, await_promise: bool = False) -> Any:
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                             "awaitPromise": await_promise}, session=True)
        if "exceptionDetails" in res:
            raise CDPError(f"{expression}: {res['exceptionDetails'].get('text')} "
                           f"{res['exceptionDetails'].get('exception', {}).get('description', '')}")
        return res["result"].get("value")

    def wait_for(self, expression: str, timeout: float | None = None) -> Any:
        """Poll a JS expression until it is truthy; returns its value."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            value = self.eval(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise CDPError(f"timed out waiting for {expression}")
            time.sleep(0.1)

    def screenshot(self):
        """The viewport as an (H, W, 3) uint8 array."""
        import numpy as np
        from PIL import Image

        data = self.call("Page.captureScreenshot", {"format": "png"}, session=True)["data"]
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"))

    def drag(self, x0: float, y0: float, x1: float, y1: float, steps: int = 8) -> None:
        """A left-button mouse drag from (x0, y0) to (x1, y1), viewport CSS pixels."""
        def mouse(kind: str, x: float, y: float, buttons: int) -> None:
            self.call("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left",
                                                   "buttons": buttons, "clickCount": 1}, session=True)

        mouse("mouseMoved", x0, y0, 0)
        mouse("mousePressed", x0, y0, 1)
        for k in range(1, steps + 1):
            mouse("mouseMoved", x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps, 1)
        mouse("mouseReleased", x1, y1, 0)

    # ------------------------------------------------------------------------------------------ lifetime
    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                try:
                    self.call("Browser.close")
                except Exception:
                    pass
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
        finally:
            for fd in (self._cmd_w, self._resp_r):
                try:
                    os.close(fd)
                except OSError:
                    pass
            if self.proc.stderr:
                self.proc.stderr.close()
            shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def viewer_rect(browser: Browser, index: int = 0) -> dict:
    """Scroll viewer ``index``'s canvas to the top of the viewport once it has rendered; its client rect
    (x, y, width, height, CSS pixels)."""
    browser.wait_for(f"window.pdmViewers && window.pdmViewers[{index}] && "
                     f"(window.pdmViewers[{index}].renders > 0 || window.pdmViewers[{index}].error)")
    err = browser.eval(f"window.pdmViewers[{index}].error")
    if err:
        raise CDPError(f"viewer {index} failed: {err}")
    browser.eval(f"window.pdmViewers[{index}].root.scrollIntoView()")
    return browser.eval(f"(function() {{ var r = window.pdmViewers[{index}].canvas.getBoundingClientRect(); "
                        "return {x: r.x, y: r.y, width: r.width, height: r.height}; })()")


def crop(image, rect: dict):
    """The part of a viewport screenshot inside a client rect."""
    x, y = int(round(rect["x"])), int(round(rect["y"]))
    return image[y:y + int(rect["height"]), x:x + int(rect["width"])]


def wait_rendered(browser: Browser, index: int, after: int) -> None:
    """Wait until viewer ``index`` has rendered more than ``after`` times, then one more frame (composited)."""
    browser.wait_for(f"window.pdmViewers[{index}].renders > {after}")
    browser.eval("new Promise(function (r) { requestAnimationFrame(function () { requestAnimationFrame(r); }); })",
                 await_promise=True)


def main(argv: list[str] | None = None) -> int:
    import sys

    from PIL import Image

    page, out = (argv if argv is not None else sys.argv[1:])[:2]
    binary = find_chromium()
    if binary is None:
        print("no chromium binary found (install Debian's `chromium` or set PDM_CHROMIUM)")
        return 1
    with Browser(binary, width=1100, height=700) as b:
        b.open(Path(page).resolve().as_uri())
        rect = viewer_rect(b)
        # Turn the view a little so the picture shows the 3D (a drag, as a user would).
        n = b.eval("window.pdmViewers[0].renders")
        cx, cy = rect["x"] + rect["width"] / 4, rect["y"] + rect["height"] / 2
        b.drag(cx, cy, cx - 40, cy + 15)
        wait_rendered(b, 0, n)
        box = b.eval("(function () { var r = window.pdmViewers[0].root.getBoundingClientRect(); "
                     "return {x: r.x, y: r.y}; })()")
        shot = b.screenshot()
        top, left = max(0, int(box["y"]) - 6), max(0, int(box["x"]) - 6)
        bottom, right = int(rect["y"] + rect["height"]) + 6, int(rect["x"] + rect["width"]) + 6
        Image.fromarray(shot[top:bottom, left:right]).save(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
