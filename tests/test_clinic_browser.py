"""`orthosis clinic` in a real browser (Debian's Chromium, headless, through chromedriver)
against the emulated orthosis on an emulated subject who watches the page: a whole
session from connect to deploy and a check, with a screenshot at each step saved under
build/clinic-screens/ and read back here (the cue changes, the trace moves, deploy ends
in EMG mode)."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from hil.clinic_device import ClinicDevice
from host.clinic.server import Server
from host.clinic.workflow import Clinic

CHROMIUM = Path("/usr/bin/chromium")
DRIVER = Path("/usr/bin/chromedriver")
SCREENS = Path(__file__).resolve().parent.parent / "build" / "clinic-screens"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1400,1000")

pytestmark = pytest.mark.skipif(not (CHROMIUM.exists() and DRIVER.exists()),
                                reason="make setup installs chromium and chromium-driver")


@pytest.fixture
def browser() -> Iterator[object]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="clinic-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for f in (*FLAGS, f"--user-data-dir={profile}"):
        opts.add_argument(f)
    drv = webdriver.Chrome(service=Service(str(DRIVER)), options=opts)
    try:
        yield drv
    finally:
        drv.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _png(path: Path) -> np.ndarray:
    import matplotlib.image

    return np.asarray(matplotlib.image.imread(path))


def _wait(what: str, ok: Callable[[], object], timeout_s: float) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = ok()
        if got:
            return got
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_whole_session_in_the_browser(tmp_path, browser):
    from selenium.webdriver.common.by import By

    t_start = time.monotonic()
    if SCREENS.exists():
        shutil.rmtree(SCREENS)
    SCREENS.mkdir(parents=True)
    # the clinic gave this device its secret once, in maintenance mode (the button held at
    # power-on; tests/test_cli_device.py does that part)
    from host.cli_device import save_key

    secret = os.urandom(32)
    save_key(tmp_path / "clinic.key", secret)
    dev = ClinicDevice(tmp_path / "device", subject="C", key=secret)
    clinic = Clinic(tmp_path / "clinic", tmp_path / "clinic.key", port=dev.path,
                    flash=dev.flash, scale=0.5, subject="C")
    server = Server(clinic).start()
    dev.watch(server.url)
    dev.start(400.0)
    d = browser
    el = lambda i: d.find_element(By.ID, i)  # noqa: E731
    shots: dict[str, Path] = {}

    def shot(name: str) -> Path:
        p = SCREENS / f"{len(shots) + 1:02d}-{name}.png"
        d.save_screenshot(str(p))
        shots[name] = p
        return p

    def task(kind: str, timeout_s: float) -> str:
        _wait(f"the {kind} to end", lambda: el("task").get_attribute("data-kind") == kind
              and el("task").get_attribute("data-status") != "running", timeout_s)
        return str(el("task").get_attribute("data-status"))

    def tab(name: str) -> None:
        d.find_element(By.CSS_SELECTOR, f"button[data-tab={name}]").click()

    try:
        d.get(server.url)
        _wait("the port filled in", lambda: el("port").get_attribute("value") == dev.path, 10)
        shot("start")
        el("btn-connect").click()
        _wait("connected", lambda: el("conn").text == "connected", 30)
        _wait("status", lambda: el("st-mode").text == "button", 10)
        assert "MODEL" in el("st-faults").text  # a new device: no model yet, says so
        shot("connected")
        emg_before = _canvas(d, "emg")

        el("btn-record").click()
        cues: list[str] = []
        for want in ("open", "close"):
            _wait(f"the cue {want}", lambda w=want: el("cue").get_attribute("data-cue") == w,
                  30)
            cues.append(el("cue").text)
            shot(f"record-{want}")
        assert cues == ["OPEN", "CLOSE"]  # the big cue changed, as the page shows it
        # the trace moved: the live EMG canvas is not what it was when connected
        emg_during = _canvas(d, "emg")
        assert np.abs(emg_during - emg_before).sum() > 1000
        before, after = _crop(shots["record-open"], el("emg")), _crop(
            shots["record-close"], el("emg"))
        assert np.abs(before - after).mean() > 0.002  # and so do the saved screenshots
        # pause and redo while recording: the phase starts over, the session stays whole
        el("btn-pause").click()
        _wait("paused", lambda: el("cue").text == "PAUSED", 10)
        shot("paused")
        el("btn-resume").click()
        assert task("record", 90) == "done", el("task-text").text
        shot("recorded")
        assert set(dev.watcher.seen) >= {"open", "close", "relax"}  # the subject saw them

        tab("review")
        el("btn-review").click()
        _wait("the review", lambda: "rows" in el("review-text").text, 20)
        assert "with the device" in el("review-text").text
        shot("review")

        tab("train")
        el("btn-train").click()
        assert task("train", 120) == "done", el("task-text").text
        _wait("the training figures", lambda: d.execute_script(
            "return [...document.querySelectorAll('#train-figs img')].every("
            "i => i.complete && i.naturalWidth > 0) && "
            "document.querySelectorAll('#train-figs img').length == 2"), 20)
        shot("trained")

        tab("deploy")
        el("btn-deploy").click()
        assert task("deploy", 120) == "done", el("task-text").text
        _wait("EMG mode", lambda: el("st-mode").text == "emg", 20)
        assert el("st-model").text.startswith("C-rf")
        assert dev.restarts == 1  # the install restarted the board, as on real hardware
        shot("deployed")

        tab("check")
        el("btn-check").click()
        _wait("the check's cue", lambda: el("cue").get_attribute("data-cue") == "open", 30)
        shot("check-open")
        assert task("check", 90) == "done", el("task-text").text
        score = el("check-score").text
        assert "correct events" in score
        shot("checked")

        tab("history")
        _wait("the history", lambda: "Checks" in el("history").text
              and ".session.csv" in el("history").text, 20)
        shot("history")
        tab("log")
        el("btn-log").click()
        _wait("the device log", lambda: "MODEL" in el("log").text, 20)
        shot("log")
        assert "mode 0" in el("log").text  # the log says EMG control started
        # the messages in the order they happened, the newest last (the page once put its
        # own "connected" below the server's later ones)
        shown = d.execute_script("return [...document.querySelectorAll('#messages div')]"
                                 ".map(e => [Number(e.dataset.at), e.textContent])")
        assert len(shown) >= 3 and [a for a, _ in shown] == sorted(a for a, _ in shown), shown
        assert "check: done" in shown[-1][1], shown
        # every screenshot is a real picture of the page (not blank)
        for p in shots.values():
            img = _png(p)
            assert img.shape[0] >= 800 and img.std() > 0.05, p
    finally:
        elapsed = time.monotonic() - t_start
        (SCREENS / "run.txt").write_text(f"browser session: {elapsed:.0f} s\n" + "\n".join(
            str(p) for p in shots.values()) + "\n")
        dev.stop()
        server.stop()
        clinic.disconnect()


def _canvas(d: object, cid: str) -> np.ndarray:
    """The canvas's pixels as the page drew them (RGBA, 0..255)."""
    data = d.execute_script(  # type: ignore[attr-defined]
        f"const c = document.getElementById('{cid}');"
        "return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data);")
    return np.asarray(data, dtype=np.int32)


def _crop(path: Path, element: object) -> np.ndarray:
    r = element.rect  # type: ignore[attr-defined]
    img = _png(path)
    return img[int(r["y"]):int(r["y"] + r["height"]), int(r["x"]):int(r["x"] + r["width"])]
