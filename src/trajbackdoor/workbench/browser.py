"""A headless Chromium driven over the DevTools pipe: open the page, evaluate, press keys, reload, screenshot.

No Python dependency: Chromium's ``--remote-debugging-pipe`` reads DevTools protocol commands from
file descriptor 3 and writes replies and events to descriptor 4, each a JSON message ended by a NUL
byte. The tests, the bench and the screenshots of the workbench use it; nothing in the toolkit's
pipeline does.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any

from trajbackdoor.core.errors import ConfigError

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")

#: DevTools key descriptions for the keys the workbench uses.
KEYS: dict[str, dict[str, Any]] = {
    "ArrowRight": {"key": "ArrowRight", "code": "ArrowRight", "windowsVirtualKeyCode": 39},
    "ArrowLeft": {"key": "ArrowLeft", "code": "ArrowLeft", "windowsVirtualKeyCode": 37},
}


def find_chromium() -> Path | None:
    """The first Chromium found on this machine (None: none installed)."""
    for candidate in (os.environ.get("CHROMIUM"), *CHROMIUM_CANDIDATES, shutil.which("chromium")):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


class BrowserError(RuntimeError):
    """Chromium did not start, did not answer, or a command failed."""


class Browser:
    """One headless Chromium with one page (a flat DevTools session); use as a context manager."""

    def __init__(self, width_px: int = 1280, height_px: int = 800, chromium: Path | None = None, timeout_s: float = 60):
        executable = chromium or find_chromium()
        if executable is None:
            raise ConfigError("no Chromium found (install the chromium package, or set CHROMIUM)")
        self.timeout_s = timeout_s
        self._profile = tempfile.mkdtemp(prefix="trajbackdoor-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def place_fds() -> None:  # in the child: the pipe ends at fds 3 and 4, where Chromium expects them
            a = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        command = [
            str(executable),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-extensions",
            "--disable-dev-shm-usage",
            "--allow-file-access-from-files",
            "--remote-debugging-pipe",
            f"--user-data-dir={self._profile}",
            f"--window-size={width_px},{height_px}",
            "about:blank",
        ]
        self._process = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            # fds the parent opened are not inheritable (PEP 446), so only the two placed by place_fds pass
            close_fds=False,
            preexec_fn=place_fds,  # no threads are started before it
        )
        os.close(to_child_r)
        os.close(from_child_w)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict[str, Any]] = []
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page.enable", "Runtime.enable"):
            self.call(domain, session=True)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width_px, "height": height_px, "deviceScaleFactor": 1, "mobile": False},
            session=True,
        )

    # ------------------------------------------------------------------ protocol
    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BrowserError(f"Chromium did not answer within {self.timeout_s} s")
            ready, _, _ = select.select([self._from_child], [], [], remaining)
            if ready:
                data = os.read(self._from_child, 1 << 20)
                if not data:
                    raise BrowserError("Chromium closed the DevTools pipe")
                self._buffer += data
        message, _, self._buffer = self._buffer.partition(b"\0")
        parsed: dict[str, Any] = json.loads(message)
        return parsed

    def call(self, method: str, params: dict[str, Any] | None = None, session: bool = False) -> dict[str, Any]:
        """Send a DevTools command and wait for its reply (events that arrive meanwhile are kept in ``events``)."""
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = self.session
        os.write(self._to_child, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + self.timeout_s
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error']}")
                result: dict[str, Any] = reply.get("result", {})
                return result
            if "method" in reply:
                self.events.append(reply)

    # ------------------------------------------------------------------ page
    def evaluate(self, expression: str, await_promise: bool = True) -> Any:
        """The value of a JavaScript expression in the page (a promise is awaited)."""
        result = self.call(
            "Runtime.evaluate",
            {"expression": expression, "awaitPromise": await_promise, "returnByValue": True},
            session=True,
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise BrowserError(f"JavaScript error in {expression!r}: {text}")
        return result.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float | None = None, poll_s: float = 0.02) -> Any:
        """Poll ``expression`` until it is truthy; its value."""
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while True:
            value = self.evaluate(f"(function(){{try{{return {expression};}}catch(e){{return null;}}}})()")
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out waiting for {expression!r}")
            time.sleep(poll_s)

    def open(self, path: Path, ready: str = "window.TBW && TBW.ready") -> None:
        """Navigate to a file and wait until ``ready`` holds."""
        self.evaluate("window.__tbw_old_page = true")
        self.call("Page.navigate", {"url": path.resolve().as_uri()}, session=True)
        self.wait_for(f"!window.__tbw_old_page && ({ready})")

    def reload(self, ready: str = "window.TBW && TBW.ready") -> None:
        self.evaluate("window.__tbw_old_page = true")
        self.call("Page.reload", {"ignoreCache": True}, session=True)
        self.wait_for(f"!window.__tbw_old_page && ({ready})")

    def press(self, key: str) -> None:
        """Press and release a key (a named key of :data:`KEYS` or one printable character)."""
        description = KEYS.get(key) or {
            "key": key,
            "text": key,
            "code": f"Key{key.upper()}" if key.isalpha() else "",
            "windowsVirtualKeyCode": ord(key.upper()),
        }
        self.call("Input.dispatchKeyEvent", {"type": "keyDown", **description}, session=True)
        self.call("Input.dispatchKeyEvent", {"type": "keyUp", **description}, session=True)

    def screenshot(self, out: Path) -> Path:
        """A PNG of the page's viewport."""
        data = self.call("Page.captureScreenshot", {"format": "png"}, session=True)["data"]
        out.write_bytes(base64.b64decode(data))
        return out

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        try:
            if self._process.poll() is None:
                try:
                    self.call("Browser.close")
                except (BrowserError, OSError):
                    pass
                try:
                    self._process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self._process.kill()
                    self._process.wait(timeout=10)
        finally:
            for fd in (self._to_child, self._from_child):
                try:
                    os.close(fd)
                except OSError:
                    pass
            shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
