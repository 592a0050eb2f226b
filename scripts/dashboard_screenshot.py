"""Screenshot of the dashboard during a real `edge-runtime run` (the image in the README).

    python scripts/dashboard_screenshot.py --out docs/img/dashboard.png --episodes 3 --seed 53

It starts the run on a free port, opens the page in headless Chromium (Debian's chromium and
chromium-driver, through selenium), and saves the page once the run has finished and the page
shows its summary. The run is stopped (SIGINT, then SIGKILL) however this script ends.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def status(port: int) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=2) as r:
            return json.loads(r.read())
    except OSError:
        return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("docs/img/dashboard.png"), help="PNG to write")
    p.add_argument("--episodes", type=int, default=3, help="episodes of the run")
    p.add_argument("--seed", type=int, default=52, help="scene seed of the run")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    args = p.parse_args(argv)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    port = free_port()
    cmd = [sys.executable, "-m", "edge_runtime.app.cli", "run", "--episodes", str(args.episodes)]
    cmd += ["--seed", str(args.seed), "--port", str(port), "--serve-after", "60"]
    run = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(flag)
    opts.add_argument("--window-size=1400,2300")
    driver = None
    try:
        deadline = time.monotonic() + args.timeout
        while status(port) is None:
            if run.poll() is not None or time.monotonic() > deadline:
                print("dashboard_screenshot: the run ended before its server answered", file=sys.stderr)
                return 1
            time.sleep(0.5)
        driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
        driver.get(f"http://127.0.0.1:{port}/")
        while not driver.find_element("id", "summary").is_displayed():
            if run.poll() is not None or time.monotonic() > deadline:
                print("dashboard_screenshot: no final summary on the page", file=sys.stderr)
                return 1
            time.sleep(1.0)
        time.sleep(1.0)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(args.out))
        print(f"dashboard_screenshot: wrote {args.out}")
        return 0
    finally:
        if driver is not None:
            driver.quit()
        run.send_signal(signal.SIGINT)  # the run's own clean end: it stops its renderer
        try:
            run.wait(timeout=15)
        except subprocess.TimeoutExpired:
            run.kill()
            run.wait()


if __name__ == "__main__":
    sys.exit(main())
