"""Headless Chromium driven over the Chrome DevTools Protocol, for the report's browser tests.

:class:`Browser` starts one ``chromium --headless --remote-debugging-port=0`` with a
throw-away profile, reads its websocket endpoint from ``<profile>/DevToolsActivePort``
and, per :meth:`Browser.check`, opens a tab, loads a ``file://`` URL, waits for the load
event and reports what went wrong: console errors and assertions, uncaught exceptions,
browser log errors (e.g. ``Failed to load resource``), failed or non-local network
requests, JavaScript dialogs (dismissed at once) and images that did not decode.  The websocket client is \
tornado's (installed
with dask.distributed), so nothing extra is needed.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

# Run in the page after its load event: images that did not decode, how many there are,
# the computed colour of a failing metric (proves style.css was applied) and the
# computed background / left-border colours of the first index cell of each status.
_PROBE = """JSON.stringify({
  images: document.images.length,
  broken: Array.from(document.images)
    .filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.getAttribute('src')),
  bad_colour: (() => { const e = document.querySelector('td.metric.bad, .cell-metrics .metric.bad');
                       return e ? getComputedStyle(e).color : null; })(),
  cells: Object.fromEntries(['done', 'stale', 'missing', 'failed'].map(s => {
    const e = document.querySelector('td.cell.status-' + s);
    return [s, e ? [getComputedStyle(e).backgroundColor, getComputedStyle(e).borderLeftColor] : null];
  })),
  title: document.title
})"""


def find_chromium() -> str | None:
    env = os.environ.get("CHROMIUM")
    if env and Path(env).is_file():
        return env
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    def __init__(self, exe: str, profile: Path, timeout: float = 30.0):
        self.timeout = timeout
        profile.mkdir(parents=True, exist_ok=True)
        self.log = profile / "chromium.log"
        self._log_fh = open(self.log, "wb")
        self.proc = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--remote-debugging-port=0", f"--user-data-dir={profile}", "--no-first-run",
             "--no-default-browser-check", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--disable-extensions",
             "--mute-audio", "--autoplay-policy=no-user-gesture-required",
             # WebGL on the CPU (the 4D player): SwiftShader, which Chromium no longer
             # falls back to unasked
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=self._log_fh, stderr=subprocess.STDOUT)
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while True:
            if port_file.is_file():
                lines = port_file.read_text().split()
                if len(lines) >= 2:
                    break
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"chromium did not open its DevTools port; log: {self.log}")
            time.sleep(0.05)
        self.ws_url = f"ws://127.0.0.1:{lines[0]}{lines[1]}"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log_fh.close()

    def check(self, url: str, steps: list | None = None, viewport: tuple[int, int] | None = None) -> dict:
        """Load ``url`` in a fresh tab; return ``{"problems": [...], "probe": {...}, "requests": [...],
        "steps": [...]}``.

        ``steps`` run after the load event, in order, each giving one entry of ``"steps"``:
        ``("eval", js)`` the value of an expression (promises awaited), ``("key", name)`` a
        key press (``"ArrowRight"``, ``"ArrowLeft"``, ``" "``) through the input pipeline,
        ``("click", x, y)`` a left click at CSS pixels, ``("screenshot",)`` PNG bytes of the
        viewport (``viewport``: its (width, height), default the browser's)."""
        return asyncio.run(asyncio.wait_for(self._check(url, steps or [], viewport), self.timeout))

    async def _check(self, url: str, steps: list, viewport) -> dict:
        from tornado.websocket import websocket_connect

        conn = await websocket_connect(self.ws_url, max_message_size=64 << 20)
        ids = iter(range(1, 1 << 30))
        events: list[dict] = []

        async def send(method: str, params: dict | None = None, session: str | None = None) -> int:
            msg_id = next(ids)
            msg = {"id": msg_id, "method": method, "params": params or {}}
            if session:
                msg["sessionId"] = session
            await conn.write_message(json.dumps(msg))
            return msg_id

        async def read() -> dict:
            raw = await conn.read_message()
            if raw is None:
                raise RuntimeError("DevTools connection closed")
            m = json.loads(raw)
            if "method" in m:
                events.append(m)
                if m["method"] == "Page.javascriptDialogOpening":
                    # alert()/confirm() would block the page until the timeout: dismiss it
                    # (the event itself is reported as a problem)
                    await send("Page.handleJavaScriptDialog", {"accept": False},
                               session=m.get("sessionId"))
            return m

        async def call(method: str, params: dict | None = None, session: str | None = None) -> dict:
            msg_id = await send(method, params, session)
            while True:
                m = await read()
                if m.get("id") == msg_id:
                    if "error" in m:
                        raise RuntimeError(f"{method}: {m['error']}")
                    return m.get("result", {})

        async def wait_event(name: str, session: str) -> None:
            if any(e["method"] == name and e.get("sessionId") == session for e in events):
                return
            while True:
                m = await read()
                if m.get("method") == name and m.get("sessionId") == session:
                    return

        target = (await call("Target.createTarget", {"url": "about:blank"}))["targetId"]
        try:
            session = (await call("Target.attachToTarget",
                                  {"targetId": target, "flatten": True}))["sessionId"]
            for domain in ("Page", "Runtime", "Log", "Network"):
                await call(f"{domain}.enable", session=session)
            if viewport:
                await call("Emulation.setDeviceMetricsOverride",
                           {"width": viewport[0], "height": viewport[1], "deviceScaleFactor": 1,
                            "mobile": False}, session=session)
            events.clear()  # about:blank noise
            nav = await call("Page.navigate", {"url": url}, session=session)
            problems = []
            if nav.get("errorText"):
                problems.append(f"navigation failed: {nav['errorText']}")
            else:
                await wait_event("Page.loadEventFired", session)
            res = await call("Runtime.evaluate", {"expression": _PROBE, "returnByValue": True},
                             session=session)
            probe = json.loads(res["result"]["value"])
            done = []
            for step in steps:
                done.append(await _step(call, session, step))
        finally:
            await call("Target.closeTarget", {"targetId": target})
            conn.close()

        requests = []
        for e in events:
            p, m = e.get("params", {}), e["method"]
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                text = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
                problems.append(f"console.{p['type']}: {text}")
            elif m == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                problems.append(f"exception: {d.get('exception', {}).get('description') or d.get('text')}")
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                entry = p["entry"]
                problems.append(f"log error: {entry.get('text')} {entry.get('url', '')}".strip())
            elif m == "Page.javascriptDialogOpening":
                problems.append(f"javascript dialog ({p.get('type')}): {p.get('message')}")
            elif m == "Network.loadingFailed":
                problems.append(f"load failed: {p.get('errorText')} (request {p.get('requestId')})")
            elif m == "Network.requestWillBeSent":
                req_url = p.get("request", {}).get("url", "")
                requests.append(req_url)
                if not req_url.startswith(("file://", "data:")):
                    problems.append(f"non-local request: {req_url}")
        for src in probe["broken"]:
            problems.append(f"broken image: {src}")
        return {"problems": problems, "probe": probe, "requests": requests, "steps": done}


_KEYS = {"ArrowRight": ("ArrowRight", 39), "ArrowLeft": ("ArrowLeft", 37), " ": ("Space", 32)}


async def _step(call, session: str, step: tuple):
    kind = step[0]
    if kind == "eval":
        res = await call("Runtime.evaluate", {"expression": step[1], "returnByValue": True,
                                              "awaitPromise": True}, session=session)
        if "exceptionDetails" in res:
            d = res["exceptionDetails"]
            raise RuntimeError(f"step {step[1][:80]!r}: {d.get('exception', {}).get('description') or d.get('text')}")
        return res["result"].get("value")
    if kind == "key":
        code, vk = _KEYS[step[1]]
        for t in ("keyDown", "keyUp"):
            await call("Input.dispatchKeyEvent", {"type": t, "key": step[1], "code": code,
                                                  "windowsVirtualKeyCode": vk}, session=session)
        return None
    if kind == "click":
        for t in ("mousePressed", "mouseReleased"):
            await call("Input.dispatchMouseEvent", {"type": t, "x": step[1], "y": step[2],
                                                    "button": "left", "clickCount": 1}, session=session)
        return None
    if kind == "screenshot":
        import base64

        res = await call("Page.captureScreenshot", {"format": "png"}, session=session)
        return base64.b64decode(res["data"])
    raise ValueError(f"unknown browser step {kind!r}")
