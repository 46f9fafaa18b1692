"""selfpose review end to end in a real headless browser (Debian's chromium driven by
playwright): annotate a small scene through the real Prefect engine, serve the review page
with the real CLI, reject two frames through the page (a click and the keyboard), accept a
range, check the selection file and its sidecar, annotate again with it: those two frames
lose their labels, the others keep theirs, and stages 1-3 come from the cache."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
from annotate_scene import make_scene

from selfpose.annotate.select import read_selection_file
from selfpose.config import AnnotateConfig
from selfpose.io import bop
from selfpose.io.schemas import LABELS
from selfpose.io.store import read_table

# the review workflow needs every frame labelled first: with the floor left out of the
# segmentation (support_plane_sigmas) no view's local ICP vetoes its accurate label here
# (with the floor kept, 2 of the 12 are vetoed: docs/experiments.md, 2026-12-16 evening)
CFG = AnnotateConfig(icp_model_points=8000, support_plane_sigmas=3.0)
REPO = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
N_FRAMES = 12


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "selfpose.cli.app", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=120, **kw)


def _annotate(scene, out: Path, **kw) -> dict:
    from selfpose.flows.annotate import annotate_flow

    return annotate_flow(str(scene.scene_dir), str(scene.models_dir), str(out), init_poses=str(scene.init_poses),
                         camera_poses="device", cfg=CFG, **kw)


class Server:
    """``selfpose review OUT --port P`` as a child process, up once /api/info answers."""

    def __init__(self, out: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(out.parent / "review_server.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen([sys.executable, "-m", "selfpose.cli.app", "review", str(out), "--port",
                                      str(self.port)], cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "OMP_NUM_THREADS": "1"})
        t0 = time.monotonic()
        while True:
            assert self.proc.poll() is None, Path(self.log.name).read_text()
            try:
                urllib.request.urlopen(f"{self.url}/api/info", timeout=2).read()
                return
            except OSError:
                if time.monotonic() - t0 > 90:
                    raise
                time.sleep(0.2)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        self.log.close()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("review"), n_frames=N_FRAMES, arc_deg=40.0, seed=5,
                      device_drift_m=0.0005, device_drift_deg=0.02)


def _current_frame(page) -> int:
    return int(page.text_content("#fid"))


def _wait_frame(page, fid: int) -> None:
    page.wait_for_function(f"document.getElementById('fid').textContent === '{fid}'")


def test_reject_in_the_browser_then_reannotate_drops_those_labels(prefect_server, scene, tmp_path):
    from playwright.sync_api import sync_playwright  # the dev extra; never downloads a browser

    if not Path(CHROMIUM).is_file():
        pytest.fail(f"{CHROMIUM} is missing: `make setup` installs Debian's chromium package")
    out = tmp_path / "out"
    s1 = _annotate(scene, out)
    gt1 = bop.read_scene_gt(out / "scene_gt.json")
    assert sorted(f for f, v in gt1.items() if v) == list(range(N_FRAMES))  # every frame labelled
    sel_file = out / "selection.json"

    server = Server(out)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            page.goto(server.url)
            page.wait_for_selector("body[data-ready='1']", timeout=60_000)
            assert page.locator("#frames tbody tr").count() == N_FRAMES
            _wait_frame(page, 0)
            page.wait_for_function("document.getElementById('overlay').complete && "
                                   "document.getElementById('overlay').naturalWidth > 0 && "
                                   "document.getElementById('residual').naturalWidth > 0", timeout=60_000)
            # frame 2: click its row, then the reject button (the page steps on to frame 3)
            page.click("tr[data-testid='row-2']")
            _wait_frame(page, 2)
            page.click("#reject")
            _wait_frame(page, 3)
            # frame 7: step with the keyboard (j x 3, k once), then r
            for key in ("j", "j", "j", "j", "k"):
                page.keyboard.press(key)
            page.keyboard.press("ArrowDown")
            _wait_frame(page, 7)
            page.keyboard.press("r")
            _wait_frame(page, 8)
            # frames 9-11: accept as a range
            page.fill("#range-first", "9")
            page.fill("#range-last", "11")
            page.click("#range-accept")
            page.wait_for_function("document.getElementById('summary').textContent.includes('5 of 12 frames reviewed')")
            summary_text = page.text_content("#summary")
            assert "3 accepted, 2 rejected" in summary_text
            # the decision filter lists the two rejected frames only
            page.select_option("#decision-filter", "rejected")
            page.wait_for_function("document.querySelectorAll('#frames tbody tr').length === 2")
            assert [int(t) for t in page.locator("#frames tbody tr td:first-child").all_text_contents()] == [2, 7]
            page.select_option("#decision-filter", "all")
            # sorting by multi-view disagreement, worst first, puts the worst frame on top
            page.select_option("#sort", "multiview_agreement_mm")
            page.check("#desc")
            labels1 = read_table(s1["tables"]["labels"]["path"], LABELS).to_pylist()
            worst = max((r for r in labels1 if np.isfinite(r["multiview_agreement_m"])),
                        key=lambda r: r["multiview_agreement_m"])["frame_id"]
            page.wait_for_function(f"document.querySelector('#frames tbody tr td').textContent === '{worst}'")
            shot = tmp_path / "review.png"
            page.click(f"tr[data-testid='row-{worst}']")
            _wait_frame(page, worst)
            page.wait_for_function("document.getElementById('overlay').naturalWidth > 0 && "
                                   "document.getElementById('residual').naturalWidth > 0", timeout=60_000)
            page.screenshot(path=str(shot))
            browser.close()
        assert shot.stat().st_size > 10_000
        if os.environ.get("SELFPOSE_REVIEW_SCREENSHOT"):
            shutil.copyfile(shot, os.environ["SELFPOSE_REVIEW_SCREENSHOT"])
        # the residual image the page showed: near zero (white) on an accurate label's visible mask
        with urllib.request.urlopen(f"{server.url}/img/{worst}/residual.png", timeout=60) as r:
            res = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    finally:
        server.stop()

    raw = json.loads(sel_file.read_text())
    assert raw == {"2": False, "7": False, "9": True, "10": True, "11": True}
    assert read_selection_file(sel_file) == {2: False, 7: False, 9: True, 10: True, 11: True}
    side = json.loads((out / "review_summary.json").read_text())
    assert (side["frames_total"], side["frames_reviewed"], side["frames_rejected"], side["frames_accepted"]) == \
        (N_FRAMES, 5, 2, 3)
    assert side["seconds"] > 0 and side["frames_viewed"] >= 4
    assert sorted((out / "review" / "cache").rglob("*_residual.png"))  # images cached under OUT/review/
    visib = bop.read_mask(out, worst, 0, visib=True)
    k = res.shape[1] // visib.shape[1]
    inside = res[k // 2::k, k // 2::k][visib]
    assert np.mean(np.all(inside > 200, axis=1)) > 0.8  # white: observed depth agrees with the label

    s2 = _annotate(scene, out, selection=str(sel_file))
    assert {"collect", "detect_boxes", "initial_pose"} <= set(s2["cached_stages"])
    assert "select" not in s2["cached_stages"] and "labels" not in s2["cached_stages"]
    gt2 = bop.read_scene_gt(out / "scene_gt.json")
    assert gt2[2] == [] and gt2[7] == []
    assert all(len(gt2[f]) == 1 for f in range(N_FRAMES) if f not in (2, 7))
    rows = {r["frame_id"]: r for r in read_table(s2["tables"]["labels"]["path"], LABELS).to_pylist()}
    assert not rows[2]["accepted"] and rows[2]["reject_reason"].startswith("manual: dropped")
    assert not rows[7]["accepted"] and rows[7]["reject_reason"].startswith("manual: dropped")
    assert s2["frames_labelled"] == N_FRAMES - 2


def test_cli_bad_output_dir_is_one_line_and_exit_2(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "summary.json").write_text('{"scene_id": "x"}')
    for target, needle in ((tmp_path / "missing", "not found"), (tmp_path, "no summary.json"),
                           (other, "not an annotation summary")):
        r = _cli("review", str(target), "--port", str(_free_port()))
        err = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(err) == 1 and needle in err[0], r.stderr
