#!/usr/bin/env python3
"""Open a ttnpb report.html in headless Chromium, check that every figure decoded, take a screenshot.

    python scripts/check_report_browser.py runs/demo/report.html --screenshot docs/report-screenshot.png

How: a copy of the report (the report itself has no scripts and is not changed) gets a small inline
script that, on the page's load event, writes into the DOM one JSON record per ``<img>``: whether it is
``complete`` and its ``naturalWidth``/``naturalHeight`` (0 for an image that failed to decode). Chromium
prints the DOM (``--dump-dom``) and this script reads the record back. Chromium runs as Debian packages
it (``apt-get install -y chromium``), headless, with a fresh profile and no network services; it may run
as root (``--no-sandbox``).

Exit status: 0 when the page has at least one image and every one decoded; 1 otherwise (each failed image
is listed by its alt text); 2 when Chromium is missing or fails.
"""

from __future__ import annotations

import argparse
import html
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

MARKER_ID = "ttnpb-image-check"
CHECK_SCRIPT = f"""
<script>
window.addEventListener("load", function () {{
  var images = Array.prototype.slice.call(document.images);
  var records = images.map(function (img) {{
    return {{alt: img.alt, complete: img.complete, width: img.naturalWidth, height: img.naturalHeight}};
  }});
  var out = document.createElement("pre");
  out.id = "{MARKER_ID}";
  out.textContent = JSON.stringify(records);
  document.body.appendChild(out);
}});
</script>
"""
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars", "--virtual-time-budget=10000"]


def find_chromium(explicit: str | None = None) -> str | None:
    if explicit:
        return explicit if Path(explicit).exists() or shutil.which(explicit) else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _chromium(binary: str, args: list[str], timeout: float) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory(prefix="ttnpb-chromium-") as profile:
        return subprocess.run([binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=timeout)


def check_images(report: Path, binary: str, timeout: float = 90.0) -> list[dict]:
    """The decode record of every ``<img>`` of ``report`` as Chromium loaded it."""
    text = report.read_text(encoding="utf-8")
    with tempfile.TemporaryDirectory(prefix="ttnpb-report-check-") as folder:
        probe = Path(folder) / report.name
        probe.write_text(text.replace("</body>", CHECK_SCRIPT + "</body>") if "</body>" in text
                         else text + CHECK_SCRIPT, encoding="utf-8")
        done = _chromium(binary, ["--dump-dom", probe.resolve().as_uri()], timeout)
    match = re.search(rf'<pre id="{MARKER_ID}">(.*?)</pre>', done.stdout, re.S)
    if match is None:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"Chromium did not run the check (exit {done.returncode}): {tail}")
    return json.loads(html.unescape(match.group(1)))


def screenshot(report: Path, out: Path, binary: str, width: int = 1280, height: int = 2200,
               timeout: float = 90.0) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _chromium(binary, [f"--screenshot={out.resolve()}", f"--window-size={width},{height}",
                              report.resolve().as_uri()], timeout)
    if not out.is_file():
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"Chromium wrote no screenshot (exit {done.returncode}): {tail}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("report", type=Path, help="report.html to open")
    parser.add_argument("--screenshot", type=Path, default=None, metavar="PNG",
                        help="also save a screenshot of the top of the page here")
    parser.add_argument("--size", default="1280x2200", metavar="WxH", help="screenshot size in pixels")
    parser.add_argument("--chromium", default=None, help="the browser binary (default: chromium on PATH)")
    parser.add_argument("--timeout", type=float, default=90.0, help="seconds per Chromium run")
    args = parser.parse_args(argv)
    if not args.report.is_file():
        print(f"check_report_browser: {args.report} does not exist", file=sys.stderr)
        return 2
    binary = find_chromium(args.chromium)
    if binary is None:
        print("check_report_browser: no Chromium found (Debian: apt-get install -y chromium)",
              file=sys.stderr)
        return 2
    try:
        records = check_images(args.report, binary, args.timeout)
        if args.screenshot is not None:
            width, _, height = args.size.partition("x")
            screenshot(args.report, args.screenshot, binary, int(width), int(height), args.timeout)
    except (RuntimeError, subprocess.TimeoutExpired) as err:
        print(f"check_report_browser: {err}", file=sys.stderr)
        return 2
    failed = [r for r in records if not (r["complete"] and r["width"] > 0 and r["height"] > 0)]
    for record in records:
        state = "ok" if record not in failed else "FAILED"
        print(f"  {state:6} {record['width']:5d} x {record['height']:<5d} {record['alt']}")
    if not records:
        print(f"{args.report}: no images on the page")
        return 1
    print(f"{args.report}: {len(records) - len(failed)} of {len(records)} images decoded"
          + (f"; screenshot {args.screenshot}" if args.screenshot else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
