"""The viewer page in a real browser: Debian's Chromium, headless, driven by its chromedriver
through Selenium (no browser download). Skipped, with the reason, where either is missing;
.ci/run installs them."""

from __future__ import annotations

import base64
import io
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_export import circle_cameras  # tests/test_export.py
from typer.testing import CliRunner

from relpose_cli.export.html import PageInputs, write_html

SAMPLE = Path(__file__).resolve().parents[1] / "sample_images" / "mug"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
COLOURS = [(230, 30, 30), (30, 200, 30), (30, 60, 230), (230, 200, 20), (20, 200, 210),
           (200, 40, 200)]
POINT = (255, 0, 255)


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None or DRIVER is None:
        pytest.skip("Chromium and chromedriver are not installed (apt-get install chromium "
                    "chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1200,800",
                "--disable-dev-shm-usage"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(executable_path=DRIVER))
    yield driver
    driver.quit()


def _open(driver, page: Path) -> None:
    driver.get(page.resolve().as_uri())
    driver.execute_async_script("const done = arguments[0]; window.relposeViewer.ready"
                                ".then(() => done(true));")


def _errors(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def _pixels(driver) -> np.ndarray:
    """The canvas as an (h, w, 3) array (through a PNG: fewer bytes than its pixel list)."""
    uri = driver.execute_script("return document.getElementById('c').toDataURL('image/png')")
    with Image.open(io.BytesIO(base64.b64decode(uri.split(",", 1)[1]))) as im:
        return np.asarray(im.convert("RGB"))


def _count(img: np.ndarray, rgb, tol: int = 12) -> int:
    return int((np.abs(img.astype(int) - rgb).max(axis=2) <= tol).sum())


@pytest.fixture(scope="module")
def colour_page(tmp_path_factory) -> Path:
    """Six cameras on a circle, each photo one flat colour, magenta points, ground truth 15°
    off in yaw."""
    from scipy.spatial.transform import Rotation

    cams = circle_cameras(6)
    thumbs = {n: np.full((48, 64, 3), c, np.uint8)
              for n, c in zip(cams.names, COLOURS, strict=True)}
    rng = np.random.default_rng(0)
    cloud = (rng.uniform(-0.5, 0.5, (3000, 3)), np.tile(np.array(POINT, np.uint8), (3000, 1)))
    turn = Rotation.from_euler("y", 15, degrees=True).as_matrix()
    truth = {n: turn @ R for n, R in zip(cams.names, cams.R, strict=True)}
    fields = {n: {"source": "learned" if k % 2 else "reconstruction",
                  "translation": "object-facing" if k % 2 else "reconstruction"}
              for k, n in enumerate(cams.names)}
    return write_html(cams, tmp_path_factory.mktemp("page") / "view.html",
                      inputs=PageInputs(thumbnails=thumbs, cloud=cloud, truth=truth,
                                        fields=fields, focal_source="colmap"))


def test_page_loads_without_console_errors_and_draws(browser, colour_page):
    _open(browser, colour_page)
    assert _errors(browser) == []
    img = _pixels(browser)
    assert (img.min(axis=2) < 240).mean() > 0.01  # not blank
    assert len(browser.find_elements("css selector", ".card")) == 6
    legend = browser.find_element("id", "legend").text
    assert "reconstruction" in legend and "learned model" in legend and "ground truth" in legend
    assert "COLMAP self-calibration" in browser.find_element("id", "head").text


def test_every_camera_shows_its_photo_on_its_image_plane(browser, colour_page):
    """One camera at a time: the middle of its image plane on the canvas has its photo's
    colour (a patch's median, so an edge or label crossing it does not matter)."""
    _open(browser, colour_page)
    browser.execute_script("window.relposeViewer.toggle('labels', false)")
    for i, rgb in enumerate(COLOURS):
        x, y = browser.execute_script(f"window.relposeViewer.setSolo({i});"
                                      f"return window.relposeViewer.planeCentre({i});")
        img = _pixels(browser)
        r, c = int(round(y)), int(round(x))
        patch = img[r - 4:r + 5, c - 4:c + 5].reshape(-1, 3)
        assert np.abs(np.median(patch, axis=0) - rgb).max() < 30, (i, np.median(patch, axis=0))
        others = [k for k in COLOURS if k != rgb]
        assert all(_count(img, k) == 0 for k in others), i  # the other photos are hidden
    assert _errors(browser) == []


def test_toggles_change_what_is_drawn(browser, colour_page):
    _open(browser, colour_page)
    v = "window.relposeViewer."
    on = _pixels(browser)
    assert _count(on, POINT) > 500 and _count(on, (140, 140, 140), tol=25) > 100
    browser.execute_script(v + "toggle('points', false)")
    assert _count(_pixels(browser), POINT) == 0
    browser.execute_script(v + "toggle('truth', false)")
    assert _count(_pixels(browser), (140, 140, 140), tol=25) < _count(on, (140, 140, 140), 25)
    browser.execute_script(v + "toggle('photos', false)")
    assert all(_count(_pixels(browser), rgb, tol=20) == 0 for rgb in COLOURS)
    browser.find_element("id", "show-photos").click()  # the page's own checkbox
    assert _count(_pixels(browser), COLOURS[0], tol=20) > 0
    assert _errors(browser) == []


def test_solve_html_on_the_sample_shows_ten_photos_and_the_ground_truth(browser, tmp_path):
    """`relpose solve sample_images/mug --out cams.json --html view.html`: ten cards with their
    photo and error, the set's Acc@15 / 30 in the header, every photo drawn on its frustum."""
    from relpose_cli.cli.app import app

    page = tmp_path / "view.html"
    res = CliRunner().invoke(app, ["solve", str(SAMPLE), "--out", str(tmp_path / "cams.json"),
                                   "--html", str(page), "-q"])
    assert res.exit_code == 0, res.output
    _open(browser, page)
    assert _errors(browser) == []
    cards = browser.find_elements("css selector", ".card")
    assert len(cards) == 10 and all("from the ground truth" in c.text for c in cards)
    assert len(browser.find_elements("css selector", ".card img")) == 10
    assert "Acc@30" in browser.find_element("id", "head").text
    browser.execute_script("window.relposeViewer.toggle('truth', false);"
                           "window.relposeViewer.toggle('labels', false)")
    for i in range(10):
        browser.execute_script(f"window.relposeViewer.setSolo({i})")
        assert (_pixels(browser).min(axis=2) < 200).sum() > 200, i  # its photo, not just lines


def test_hovering_a_photo_tells_its_camera(browser, colour_page):
    """The pointer over a camera's photo: the tooltip names it, its source and confidence."""
    from selenium.webdriver.common.action_chains import ActionChains

    _open(browser, colour_page)
    x, y = browser.execute_script("window.relposeViewer.setSolo(1);"
                                  "return window.relposeViewer.planeCentre(1);")
    canvas = browser.find_element("id", "c")
    w, h = canvas.size["width"], canvas.size["height"]
    ActionChains(browser).move_to_element_with_offset(canvas, int(x - w / 2),
                                                      int(y - h / 2)).perform()
    tip = browser.find_element("id", "tip")
    assert tip.is_displayed() and tip.text.startswith("1: view_1.jpg · learned · conf 0.52")
