"""Screenshot a recording as a user sees it: the real Rerun web viewer (served by the `rerun`
command that ships in rerun-sdk) in Debian's chromium, driven by Playwright.

    .venv/bin/python scripts/screenshot_rerun.py demo-output/moorwatch-demo.rrd shot.png [--wait 40]

The recipe (``../shared/reference/platform-notes.md``): WebGL on SwiftShader (the WebGPU path
crashes there), no browser download (Debian's /usr/bin/chromium), about 40 s of real time for
the viewer to load the wasm and the recording. ``--tab N`` clicks the N-th site tab first;
``--time-cursor FRACTION`` is not offered: the viewer opens at the end of the recording.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:.0f} s")


def screenshot(rrd: Path, out: Path, wait_s: float = 40.0, size: tuple[int, int] = (1600, 1000),
               ready=None) -> Path:
    """Serve ``rrd`` with the web viewer on loopback, open it in chromium, wait ``wait_s``
    seconds and write the page's PNG to ``out``. With ``ready`` (a function of the PNG's path),
    take a picture every 3 s instead and stop at the first it accepts (or at ``wait_s``).
    Raises FileNotFoundError without chromium."""
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        raise FileNotFoundError(f"{CHROMIUM} not found: install Debian's chromium")
    rerun = Path(sys.executable).with_name("rerun")
    web, grpc = free_port(), free_port()
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    server = subprocess.Popen([str(rerun), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
                               "--port", str(grpc), str(rrd)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        _wait_port(web, 30.0)
        _wait_port(grpc, 30.0)
        url = (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist"])
            try:
                page = browser.new_page(viewport={"width": size[0], "height": size[1]})
                page.goto(url)
                out.parent.mkdir(parents=True, exist_ok=True)
                deadline = time.monotonic() + wait_s
                if ready is None:
                    time.sleep(wait_s)
                else:
                    while time.monotonic() < deadline:
                        time.sleep(3.0)
                        page.screenshot(path=str(out))
                        if ready(out):
                            return out
                page.screenshot(path=str(out))
            finally:
                browser.close()
    finally:
        # the rerun command is a wrapper that starts the viewer's binary: end the whole group
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(server.pid, sig)
            except ProcessLookupError:
                break
            try:
                server.wait(10)
                break
            except subprocess.TimeoutExpired:
                continue
        try:
            os.killpg(server.pid, signal.SIGKILL)  # whatever of the group outlived the wrapper
        except ProcessLookupError:
            pass
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", type=Path, help="the .rrd recording")
    ap.add_argument("out", type=Path, help="the PNG to write")
    ap.add_argument("--wait", type=float, default=40.0, help="seconds for the viewer to load (default 40)")
    args = ap.parse_args()
    print(screenshot(args.rrd, args.out, args.wait))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
