"""The README's picture of the viewer: Rerun's web viewer, served on 127.0.0.1, in headless
Chromium (software rendering, SwiftShader), on a replay of a run directory (saved as an .rrd
first, which the viewer loads at once; streamed sample by sample, the software-rendered
viewer takes minutes to take a 20 s run in).

    python docs/make_viewer_screenshot.py runs/paper docs/figures/viewer.png [--overlay DIR]

Needs the view extra and a ``chromium`` on PATH (Debian: apt-get install chromium). Chromium
is driven over its DevTools pipe (no port); every name it resolves other than 127.0.0.1 fails
and its proxy is a closed loopback port, so it reaches nothing beyond this machine. The Rerun
server and Chromium are stopped at the end, however it ends.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from rerun_env import analytics_off  # noqa: E402  (tests/rerun_env.py)
from swarm.apps.view import Sink, end, replay, rerun_command, spawn  # noqa: E402
from swarm.bus.zenoh_bus import free_port  # noqa: E402

#: Seconds the viewer has to draw the recording (it loads its wasm, then the data).
DRAW_TIMEOUT = 400.0


class Pipe:
    """Chromium's DevTools protocol over --remote-debugging-pipe: JSON messages ending in NUL
    on fds 3 (to Chromium) and 4 (from it)."""

    def __init__(self, proc: subprocess.Popen, to_chrome: int, from_chrome: int):
        self.proc, self.w, self.r = proc, to_chrome, from_chrome
        self.next_id = 0
        self.buffer = b""

    def call(self, method: str, session: str | None = None, **params: object) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in self.buffer:
                chunk = os.read(self.r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self.buffer += chunk
            raw, _, self.buffer = self.buffer.partition(b"\0")
            reply = json.loads(raw)
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]


def chromium(width: int, height: int, profile: str) -> tuple[subprocess.Popen, Pipe]:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        sys.exit("error: no chromium on PATH (Debian: apt-get install chromium)")
    to_r, to_w = os.pipe()
    from_r, from_w = os.pipe()
    # the child's fd 3 reads what we write, its fd 4 writes what we read
    def fds() -> None:
        os.dup2(to_r, 3)
        os.dup2(from_w, 4)

    proc = subprocess.Popen(
        [exe, "--headless=new", "--no-sandbox", "--remote-debugging-pipe",
         f"--user-data-dir={profile}", "--no-first-run", "--no-default-browser-check",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-domain-reliability", "--proxy-server=127.0.0.1:9",
         "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
         "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
         f"--window-size={width},{height}", "about:blank"],
        preexec_fn=fds, close_fds=False, stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(to_r)
    os.close(from_w)
    return proc, Pipe(proc, to_w, from_r)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("png", type=Path)
    ap.add_argument("--overlay", type=Path)
    ap.add_argument("--trail", type=float, default=20.0, help="s of path behind each agent")
    ap.add_argument("--rate", type=float, default=30.0, help="samples per s of sim time")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=900)
    args = ap.parse_args()
    work = tempfile.TemporaryDirectory()
    rrd = Path(work.name) / "run.rrd"
    replay(args.run_dir, args.overlay, rrd, None, {"trail": args.trail, "rate": args.rate})
    port, web = free_port(), free_port()
    sink = Sink(f"rerun+http://127.0.0.1:{port}/proxy",
                spawn(rerun_command("--serve-web", "--port", str(port), "--web-viewer-port",
                                    str(web), str(rrd)),
                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                      env=analytics_off(Path(work.name) / "xdg")))
    proc = None
    try:
        sink.wait_listening(web)
        sink.page = f"http://127.0.0.1:{web}/?url={quote(sink.url, safe='')}"
        with tempfile.TemporaryDirectory() as profile:
            proc, pipe = chromium(args.width, args.height, profile)
            try:
                target = pipe.call("Target.createTarget", url=sink.page + "&analytics=off")
                session = pipe.call("Target.attachToTarget", targetId=target["targetId"],
                                    flatten=True)["sessionId"]
                pipe.call("Emulation.setDeviceMetricsOverride", session, width=args.width,
                          height=args.height, deviceScaleFactor=1, mobile=False)
                # Drawn when two shots a second apart are the same and past the loading
                # screen (a few kB of flat colour).
                deadline = time.monotonic() + DRAW_TIMEOUT
                last = b""
                while True:
                    shot = base64.b64decode(pipe.call("Page.captureScreenshot", session,
                                                      format="png")["data"])
                    if shot == last and len(shot) > 60_000:
                        break
                    if time.monotonic() > deadline:
                        print("warning: the viewer did not settle; keeping the last shot",
                              file=sys.stderr)
                        break
                    last = shot
                    time.sleep(1.0)  # the poll period of the condition above
                args.png.write_bytes(shot)
            finally:
                end(proc, grace=5.0)
    finally:
        sink.stop()
        work.cleanup()
    print(args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
