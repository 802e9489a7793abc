"""Render a report.html in Debian's headless chromium and save a PNG screenshot.

    /tmp/venv/bin/python bench/screenshot_report.py SCENE/autocal/report.html [--output report.png]
        [--width 1200] [--height 3000]

Chromium comes from Debian (`apt-get install -y chromium`); it runs with a fresh
profile, no GPU, no sandbox (root in a container) and no background networking, so
the page is shown exactly as a user would see it offline.  Prints the PNG's path and
size; exits 1 when chromium is missing or wrote no image.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--hide-scrollbars",
)


def find_chromium() -> str | None:
    return next((path for name in ("chromium", "chromium-browser") if (path := shutil.which(name))), None)


def screenshot(html_path: Path, png_path: Path, width: int, height: int, timeout: float = 120.0) -> Path:
    """The page at ``html_path`` as a ``width`` x ``height`` PNG at ``png_path``."""
    chromium = find_chromium()
    if chromium is None:
        raise SystemExit("chromium not found: apt-get install -y chromium")
    png_path.parent.mkdir(parents=True, exist_ok=True)
    png_path.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        command = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--screenshot={png_path.resolve()}",
                   f"--window-size={width},{height}", html_path.resolve().as_uri()]
        completed = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    if not png_path.is_file():
        raise SystemExit(f"chromium wrote no screenshot (exit {completed.returncode}):\n{completed.stderr[-2000:]}")
    return png_path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("html", type=Path, help="report.html to render")
    parser.add_argument("--output", type=Path, help="PNG to write (default: beside the page, report.png)")
    parser.add_argument("--width", type=int, default=1200)
    parser.add_argument("--height", type=int, default=3000)
    args = parser.parse_args()
    if not args.html.is_file():
        print(f"{args.html}: no such file", file=sys.stderr)
        return 1
    output = args.output or args.html.with_suffix(".png")
    png = screenshot(args.html, output, args.width, args.height)
    print(f"{png} ({png.stat().st_size} bytes, {args.width}x{args.height})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
