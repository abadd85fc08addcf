"""Bench: the viewer page of a 100-photo walk-around, its size and its redraw time in headless
Chromium (Debian's, driven by its chromedriver through Selenium, as the browser tests are).

    python bench/viewer.py /tmp/viewer_walk [--views 100] [--rounds 20]

The capture is rendered into the folder first where it has no cameras_gt.json
(`captures.render_capture`: battery's walk540-f mesh, 540x960, `--views` photos; needs
../shared/meshes), then `relpose solve FOLDER --out FOLDER/cams.json --html FOLDER/view.html`
runs once. Printed: the page's size (whole, photos, points), and the median and spread of
`relposeViewer.draw()` over --rounds redraws with every layer, without the points and without
the photos, with the load average beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,900"):
        opts.add_argument(arg)
    return webdriver.Chrome(options=opts, service=Service(shutil.which("chromedriver")))


def _sizes(page: Path) -> dict[str, float]:
    """MB of the page, of its photos and of its points."""
    text = page.read_text()
    data = json.loads(text.split('type="application/json">')[1].split("</script>")[0])
    photos = sum(len(c.get("thumb", "")) for c in data["cams"])
    cloud = data["cloud"] or {"xyz": "", "rgb": ""}
    return {"page": len(text) / 2**20, "photos": photos / 2**20,
            "points": (len(cloud["xyz"]) + len(cloud["rgb"])) / 2**20,
            "cameras": len(data["cams"]), "drawn points": len(cloud["xyz"]) * 3 // 4 // 12}


def _redraws(driver, page: Path, rounds: int) -> dict[str, list[float]]:
    driver.get(page.resolve().as_uri())
    driver.execute_async_script("const done = arguments[0]; window.relposeViewer.ready"
                                ".then(() => done(true));")
    v = "window.relposeViewer."
    out = {}
    for label, setup in (("every layer", ""), ("no points", "toggle('points', false);"),
                         ("no photos", "toggle('points', true); toggle('photos', false);")):
        if setup:
            driver.execute_script(";".join(v + s for s in setup.split(";") if s.strip()))
        out[label] = [driver.execute_script(f"return {v}draw()") for _ in range(rounds)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args()
    folder = args.folder
    if not (folder / "cameras_gt.json").is_file():
        from captures import CAPTURES, render_capture

        kind, w, h, index, _ = CAPTURES["walk540-f"]
        t0 = time.perf_counter()
        render_capture(folder, kind, w, h, index, args.views)
        print(f"rendered {args.views} photos in {time.perf_counter() - t0:.0f} s", flush=True)
    page = folder / "view.html"
    t0 = time.perf_counter()
    subprocess.run(["relpose", "solve", str(folder), "--out", str(folder / "cams.json"),
                    "--html", str(page), "-q"], check=True)
    solve_s = time.perf_counter() - t0
    sizes = _sizes(page)
    driver = _browser()
    try:
        load = os.getloadavg()[0]
        times = _redraws(driver, page, args.rounds)
        load = (load + os.getloadavg()[0]) / 2
    finally:
        driver.quit()
    print(f"\n{sizes['cameras']} cameras, {sizes['drawn points']} points drawn; solve with "
          f"--html {solve_s:.0f} s; page {sizes['page']:.2f} MB (photos {sizes['photos']:.2f}, "
          f"points {sizes['points']:.2f}); load {load:.1f} on {os.cpu_count()} cores\n")
    print("| redraw (1400x900, headless Chromium, --disable-gpu) | median ms | min-max ms |")
    print("|---|---|---|")
    for label, ms in times.items():
        print(f"| {label} | {statistics.median(ms):.0f} | {min(ms):.0f}-{max(ms):.0f} |")


if __name__ == "__main__":
    main()
