"""A real headless browser on a viewer page: open it, wait for the scene, take a screenshot.

Drives Debian's ``chromium`` through the DevTools protocol (a websocket, with the
``websockets`` package viser already depends on): no browser download, no extra package.
Used by ``bevgs view --screenshot`` and by the viewer's end-to-end test. WebGL runs on
SwiftShader (software), so this works on machines without a GPU.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

#: Flags for a quiet, isolated headless chromium with software WebGL.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--hide-scrollbars",
                  "--mute-audio", "--remote-debugging-port=0")


def find_chromium() -> str | None:
    """The chromium (or chrome) executable on this machine, or None."""
    for name in (os.environ.get("BEVGS_CHROMIUM"), "chromium", "chromium-browser", "google-chrome", "chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


class BrowserError(RuntimeError):
    """The headless browser could not be started or did not load the page."""


async def _cdp_session(ws_url: str, url: str, width: int, height: int, wait_s: float, ready_js: str | None,
                       timeout_s: float) -> tuple[bytes, object]:
    import websockets

    async with websockets.connect(ws_url, max_size=2 ** 28) as ws:
        counter = 0

        async def call(method, params=None, session=None):
            nonlocal counter
            counter += 1
            msg = {"id": counter, "method": method, "params": params or {}}
            if session:
                msg["sessionId"] = session
            await ws.send(json.dumps(msg))
            while True:
                reply = json.loads(await ws.recv())
                if reply.get("id") == counter:
                    if "error" in reply:
                        raise BrowserError(f"{method}: {reply['error']}")
                    return reply.get("result", {})

        target = await call("Target.createTarget", {"url": "about:blank"})
        session = (await call("Target.attachToTarget", {"targetId": target["targetId"], "flatten": True}))["sessionId"]
        await call("Emulation.setDeviceMetricsOverride",
                   {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session)
        await call("Page.navigate", {"url": url}, session)
        t0, ready = time.monotonic(), None
        while time.monotonic() - t0 < timeout_s:
            await asyncio.sleep(0.5)
            if ready_js:
                r = await call("Runtime.evaluate", {"expression": ready_js, "returnByValue": True}, session)
                ready = r.get("result", {}).get("value")
                if ready:
                    break
        await asyncio.sleep(wait_s)  # let the renderer draw (and sort splats) after the scene arrived
        if ready_js:
            r = await call("Runtime.evaluate", {"expression": ready_js, "returnByValue": True}, session)
            ready = r.get("result", {}).get("value")
        # software WebGL on a busy machine draws slowly (and the viewer fades nodes in):
        # capture until three captures a second apart agree
        png, t1, still = None, time.monotonic(), 0
        while True:
            shot = base64.b64decode((await call("Page.captureScreenshot", {"format": "png"}, session))["data"])
            still = still + 1 if png is not None and _difference(png, shot) < 0.05 else 0
            if still >= 2 or time.monotonic() - t1 > timeout_s:
                return shot, ready
            png = shot
            await asyncio.sleep(1.0)


def _difference(a: bytes, b: bytes) -> float:
    """Mean absolute difference (0-255) of two PNG screenshots."""
    import io

    import numpy as np
    from PIL import Image

    x, y = (np.asarray(Image.open(io.BytesIO(v)).convert("L"), dtype=np.float32) for v in (a, b))
    return float(np.abs(x - y).mean()) if x.shape == y.shape else 255.0


def _stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """End chromium and every process of its group (SIGTERM, then SIGKILL), and wait for it."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            continue
        # the main process is gone; give its helpers the same time to leave the group
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)


def _remove_profile(profile: str, tries: int = 20) -> None:
    """Remove chromium's profile folder. A helper that is still ending can write a last file
    into it while it is being removed, so try again for a while; a folder left in the temp
    directory is harmless, so the last try ignores errors rather than failing the screenshot."""
    for _ in range(tries - 1):
        try:
            shutil.rmtree(profile)
            return
        except FileNotFoundError:
            return
        except OSError:
            time.sleep(0.25)
    shutil.rmtree(profile, ignore_errors=True)


def screenshot(url: str, path: str | Path | None = None, width: int = 1280, height: int = 800, wait_s: float = 6.0,
               ready_js: str | None = None, timeout_s: float = 60.0) -> tuple[bytes, object]:
    """Open ``url`` in headless chromium, wait until ``ready_js`` (a JavaScript expression)
    is truthy (or ``timeout_s``), then ``wait_s`` more; return (PNG bytes, the expression's
    last value) and save the PNG to ``path`` when given."""
    exe = find_chromium()
    if exe is None:
        raise BrowserError("no chromium found (apt-get install -y chromium, or set BEVGS_CHROMIUM)")
    profile = tempfile.mkdtemp(prefix="bevgs-chromium-")
    try:
        # its own process group, so that its helpers (renderer, GPU, crash handler) end with it
        proc = subprocess.Popen([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
                                 "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            ws_url, t0, seen = None, time.monotonic(), []
            while ws_url is None:
                line = proc.stderr.readline()
                if not line:
                    if proc.poll() is not None or time.monotonic() - t0 > timeout_s:
                        raise BrowserError(f"chromium did not start ({exe}): " + "".join(seen[-5:]))
                    continue
                seen.append(line)
                m = re.search(r"DevTools listening on (ws://\S+)", line)
                if m:
                    ws_url = m.group(1)
            # chromium keeps logging to stderr: drain it so it never blocks on a full pipe
            import threading

            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
            png, ready = asyncio.run(_cdp_session(ws_url, url, width, height, wait_s, ready_js, timeout_s))
        finally:
            _stop(proc)
    finally:
        _remove_profile(profile)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(png)
    return png, ready
