"""hew view: reading run folders and meshes, posing, the GLB sent to the browser, the command
line, and the page itself in a headless Chromium (skipped only where none is installed)."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hew import view as V
from hew.mesh.io import _GlbBuilder, export_template, write_image
from hew.templates import get_template

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def head_glb(tmp_path_factory) -> Path:
    """The built-in head exported as hew template --out writes it (GLB + side JSON files)."""
    path = tmp_path_factory.mktemp("head") / "head.glb"
    export_template(get_template("makehuman"), path)
    return path


def test_run_folder_names_are_the_outputs_ones():
    from hew.run.outputs import FINISHED_MARKER, PARTIAL_SUFFIX

    assert (V.FINISHED_MARKER, V.PARTIAL_SUFFIX) == (FINISHED_MARKER, PARTIAL_SUFFIX)


def test_glb_source_poses_as_its_morph_targets(head_glb, rng):
    template = get_template("makehuman")
    mesh = V.load_source(head_glb)
    assert mesh.blendshape_names == list(template.blendshapes)
    assert mesh.texture_png is not None and mesh.part_of_face is not None
    assert mesh.landmarks is not None and len(mesh.faces) == template.num_faces
    # glTF vertices map back to the template's: posing by random weights is the template's
    # blend of the same shapes, on the same vertices
    weights = rng.uniform(0.0, 1.0, len(mesh.blendshape_names)).astype(np.float32)
    weights[rng.uniform(size=len(weights)) < 0.5] = 0.0
    expect = template.vertices + sum(w * template.blendshapes[n]
                                     for n, w in zip(mesh.blendshape_names, weights, strict=True))
    np.testing.assert_allclose(V.posed_vertices(mesh, weights), expect[mesh.vertex_ids],
                               atol=1e-5)
    lm = V.landmark_positions(mesh, mesh.vertices)
    np.testing.assert_allclose(lm, template.landmarks.positions(template.vertices,
                                                                template.faces), atol=1e-5)


def test_vertex_normals_are_welded_area_weighted(head_glb, rng):
    mesh = V.load_source(head_glb)
    # moved per welded vertex: seam copies stay together, as posing keeps them
    noise = rng.normal(0, 1e-3, (mesh.vertex_ids.max() + 1, 3)).astype(np.float32)
    v = mesh.vertices + noise[mesh.vertex_ids]
    n = V.vertex_normals(v, mesh.faces, mesh.vertex_ids)
    # reference: area-weighted normals on the welded mesh, by np.add.at
    welded = np.zeros((mesh.vertex_ids.max() + 1, 3))
    welded[mesh.vertex_ids] = v
    wf = mesh.vertex_ids[mesh.faces]
    fn = np.cross(welded[wf[:, 1]] - welded[wf[:, 0]], welded[wf[:, 2]] - welded[wf[:, 0]])
    acc = np.zeros_like(welded)
    for c in range(3):
        np.add.at(acc, wf[:, c], fn)
    ref = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    np.testing.assert_allclose(n, ref[mesh.vertex_ids], atol=1e-4)
    # seam copies of one vertex get one normal
    assert len(mesh.vertex_ids) > len(np.unique(mesh.vertex_ids))


def test_mesh_glb_reads_back(head_glb, rng):
    mesh = V.load_source(head_glb)
    v = mesh.vertices + rng.normal(0, 1e-2, mesh.vertices.shape).astype(np.float32)
    n = V.vertex_normals(v, mesh.faces, mesh.vertex_ids)
    for kwargs in ({"uv": mesh.uv, "texture_png": mesh.texture_png},
                   {"colours": V.vertex_part_colours(mesh)}):
        data = V.mesh_glb(v, mesh.faces, n, **kwargs)
        back = trimesh.load(io.BytesIO(data), file_type="glb", force="mesh", process=False)
        np.testing.assert_allclose(back.vertices, v, atol=1e-6)
        np.testing.assert_array_equal(back.faces, mesh.faces)


def test_glb_morph_animation_is_read(rng):
    k, t = 3, 5
    times = np.sort(rng.uniform(0, 2, t)).astype(np.float32)
    weights = rng.uniform(0, 1, (t, k)).astype(np.float32)
    g = _GlbBuilder()
    gltf = {"animations": [{"samplers": [{"input": g.accessor(times[:, None], "SCALAR"),
                                          "output": g.accessor(weights.reshape(-1, 1), "SCALAR"),
                                          "interpolation": "LINEAR"}],
                            "channels": [{"sampler": 0,
                                          "target": {"node": 0, "path": "weights"}}]}],
            "accessors": g.accessors, "bufferViews": g.views}
    got_times, got = V._glb_morph_animation(gltf, bytes(g.blob), k)
    np.testing.assert_allclose(got_times, times)
    np.testing.assert_array_equal(got, weights)


def test_bad_sources_are_named(tmp_path, head_glb):
    with pytest.raises(V.ViewError, match="no run folder or mesh file at"):
        V.load_source(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(V.ViewError, match="holds no avatar.glb, avatar.obj or animation.glb"):
        V.load_source(tmp_path / "empty")
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(head_glb, run / "avatar.glb")
    (run / "parts.json").write_text(json.dumps({"part_names": ["a"], "part_of_face": [0, 0]}))
    with pytest.raises(V.ViewError, match=r"parts.json: part_of_face has 2 entries"):
        V.load_source(run)
    (run / "avatar.glb").write_bytes(b"not a glb at all")
    with pytest.raises(V.ViewError, match="cannot read the GLB"):
        V.load_source(run)


def _marker(folder: Path, status: str) -> None:
    """hew_run.json as hew.run.outputs.RunFolder writes it."""
    (folder / "hew_run.json").write_text(json.dumps({"schema": "hew.run/1", "status": status}))


def test_running_run_shows_newest_preview_and_losses(tmp_path, head_glb, rng):
    from hew.run.outputs import save_checkpoint

    partial = tmp_path / "out.partial"  # a run being written, renamed to out/ at its end
    (partial / "previews").mkdir(parents=True)
    _marker(partial, "in progress")
    shutil.copy(head_glb, partial / "avatar.glb")
    for step in (250, 500):
        write_image(partial / "previews" / f"step_{step:06d}.png",
                    rng.integers(0, 255, (8, 8, 3), dtype=np.uint8))
    history = [{"total": float(x), "sds": float(x) / 2} for x in rng.uniform(0, 1, 7)]
    save_checkpoint(partial / "checkpoints" / "step_000500.pt", {"history": history})
    save_checkpoint(partial / "checkpoints" / "step_000250.pt", {"history": history[:3]})
    progress = V.run_progress(tmp_path / "out")
    assert not progress.finished and progress.folder == partial
    assert progress.preview.name == "step_000500.png" and progress.losses == history
    mesh = V.load_source(tmp_path / "out")
    assert mesh.run_folder == partial and mesh.metrics is None
    (partial / "metrics.json").write_text(json.dumps({"steps": 500}))
    assert not V.run_progress(tmp_path / "out").finished  # metrics.json alone does not finish
    _marker(partial, "finished")
    partial.rename(tmp_path / "out")
    assert V.run_progress(tmp_path / "out").finished
    assert V.load_source(tmp_path / "out").metrics == {"steps": 500}


def test_cli_prints_url_and_stops_quietly_on_ctrl_c(head_glb):
    port = _free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # a shell's background job (and so a pytest started with `&`) has SIGINT ignored, which a
    # child inherits: give the viewer the terminal's default, as a Ctrl-C at a prompt meets
    proc = subprocess.Popen([sys.executable, "-m", "hew", "view", str(head_glb), "--port",
                             str(port)], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        line = ""
        while time.monotonic() < deadline and "Ctrl-C" not in line:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
        assert f"hew view: http://127.0.0.1:{port}" in line, proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = proc.stderr.read()
    assert rc == 130 and "Traceback" not in err, err


def test_cli_missing_source_is_a_message(tmp_path):
    from hew.cli import main

    assert main(["view", str(tmp_path / "nope")]) == 1


# ---- the page in a headless Chromium ------------------------------------------------------


def _project(points: np.ndarray, viewer: V.Viewer, width: int, height: int) -> np.ndarray:
    """Pixel (x, y) of world points through the viewer's initial camera (three.js: vertical
    fov, +y up)."""
    pos, target = viewer.camera_position, viewer.camera_look_at
    f = (target - pos) / np.linalg.norm(target - pos)
    r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = points - pos
    t = np.tan(viewer.camera_fov / 2)
    x = (d @ r) / ((d @ f) * t * width / height)
    y = (d @ u) / ((d @ f) * t)
    return np.stack([(x + 1) / 2 * width, (1 - y) / 2 * height], 1)


def _headless_chromium():
    """The system's chromium, headless with software WebGL, logging the page's console."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--window-size=1200,700", "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def _screenshot(driver) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"),
                      dtype=np.int16)


def _wait_for(driver, condition, seconds: float):
    """Screenshots until ``condition(image)`` holds; returns (image, seconds waited)."""
    start = time.monotonic()
    while True:
        image = _screenshot(driver)
        if condition(image):
            return image, time.monotonic() - start
        if time.monotonic() - start > seconds:
            raise AssertionError(f"the page did not change as expected within {seconds} s")
        time.sleep(0.05)


# Every frame the page draws, sampled as it is drawn: three.js announces its renderer to
# window.__THREE_DEVTOOLS__ (its devtools hook) when one exists, and the wrapper records, for
# each render to the canvas, how many meshes of at least window.__hewVertices vertices (the
# head) it drew at their size: in the scene, visible, parsed. A frame without the head records
# 0. (No pixel
# read-back here: a synchronous readPixels on every frame stalls software WebGL for the whole
# frame, and the page's GLB parse with it; the screenshots below sample the pixels.)
FRAME_SAMPLER = """
window.__hewFrames = [];
window.__THREE_DEVTOOLS__ = new EventTarget();
window.__THREE_DEVTOOLS__.addEventListener("observe", (event) => {
  const r = event.detail;
  if (!r || !r.isWebGLRenderer || r.__hewSampled) return;
  r.__hewSampled = true;
  const render = r.render;
  r.render = function (scene, camera) {
    render.call(this, scene, camera);
    if (!window.__hewVertices || this.getRenderTarget() !== null) return;
    let heads = 0;
    scene.traverse((o) => {
      if (!o.isMesh || o.geometry.attributes.position.count < window.__hewVertices) return;
      const m = o.matrixWorld.elements;  // drawn at its size, not shrunk out of sight
      if (Math.hypot(m[0], m[1], m[2]) < 0.5) return;
      let shown = true;
      for (let p = o; p; p = p.parent) shown = shown && p.visible;
      if (shown) heads++;
    });
    window.__hewFrames.push(heads);
  };
});
"""

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                    reason="no chromium / chromedriver installed (Debian: apt-get install -y "
                    "chromium chromium-driver); CI installs them")
def test_page_shows_the_head_and_jaw_open_moves_the_chin(head_glb, tmp_path, rng):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    mesh = V.load_source(head_glb)
    viewer = V.Viewer([mesh], port=_free_port())
    driver = _headless_chromium()
    try:
        driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument",
                               {"source": FRAME_SAMPLER})
        driver.set_page_load_timeout(30)
        driver.get(viewer.url)
        height, width = _screenshot(driver).shape[:2]
        head = _project(mesh.vertices + viewer.offsets[0], viewer, width, height)
        px = np.round(head).astype(int)
        assert (px[:, 0].min() > 0 and px[:, 0].max() < width and px[:, 1].min() > 0
                and px[:, 1].max() < height), "the head is framed inside the canvas"
        inside = np.zeros((height, width), bool)
        inside[px[:, 1], px[:, 0]] = True

        # the head's pixels differ from the background (sampled at the canvas' left edge,
        # below the notification and above the axes gizmo); a strip left of the head does not
        def head_shown(image):
            background = image[height // 2, 4]
            differs = np.abs(image - background).max(2) > 20
            left = differs[height // 3:2 * height // 3, 4:max(px[:, 0].min() - 20, 5)]
            return differs[inside].mean() > 0.9 and left.mean() < 0.01

        shown, waited = _wait_for(driver, head_shown, 40)
        print(f"head drawn {waited:.2f} s after the page loaded")
        time.sleep(0.5)
        shown = _screenshot(driver)  # settled: the next change is the slider's

        # jawOpen through the page's own slider: focus its thumb, End = the maximum
        label = driver.find_element(By.XPATH, "//label[text()='jawOpen']")
        thumb = driver.find_element(By.CSS_SELECTOR,
                                    f"[id='{label.get_attribute('for')}'] [role=slider]")
        thumb.send_keys(Keys.END)
        k = mesh.blendshape_names.index("jawOpen")
        moved = np.linalg.norm(mesh.blendshapes[k], axis=1)
        jaw = moved > 0.05 * moved.max()
        box = np.concatenate([_project(mesh.vertices[jaw] + viewer.offsets[0], viewer, width,
                                       height),
                              _project(mesh.vertices[jaw] + mesh.blendshapes[k][jaw]
                                       + viewer.offsets[0], viewer, width, height)])
        lo, hi = box.min(0) - 8, box.max(0) + 8

        x0, x1 = px[:, 0].min() - 20, px[:, 0].max() + 20

        def jaw_changes(image):
            """(count, fraction inside the jaw's box) of the pixels that changed around the head."""
            ys, xs = np.nonzero(np.abs(image[:, x0:x1] - shown[:, x0:x1]).max(2) > 30)
            xs = xs + x0
            inside = (xs >= lo[0]) & (xs <= hi[0]) & (ys >= lo[1]) & (ys <= hi[1])
            return len(ys), inside.mean() if len(ys) else 0.0

        def changed(image):
            # the browser reloads the GLB on a change and may draw a frame or two without the
            # head while it does: wait for the new head, not for the first frame that differs
            count, inside = jaw_changes(image)
            return count > 200 and inside > 0.9

        opened, waited = _wait_for(driver, changed, 20)
        print(f"jawOpen = 1 drawn {waited * 1e3:.0f} ms after the key press (screenshot polling)")
        from PIL import Image

        for name, image in (("head", shown), ("jaw_open", opened)):
            path = tmp_path / f"view_{name}.png"
            Image.fromarray(image.astype(np.uint8)).save(path)
            print(f"screenshot: {path}")
        # changes in the canvas around the head (the GUI panel on the right moves its slider)
        diff = np.abs(opened - shown).max(2) > 30
        ys, xs = np.nonzero(diff[:, x0:x1])
        xs = xs + x0
        within = (xs >= lo[0]) & (xs <= hi[0]) & (ys >= lo[1]) & (ys <= hi[1])
        assert viewer.weights[viewer.names.index("jawOpen")] == pytest.approx(1.0)
        assert within.mean() > 0.9, (within.mean(), lo, hi)
        # the chin moved down: changed pixels reach below where the neutral chin ends
        assert ys.max() > _project(mesh.vertices[jaw] + viewer.offsets[0], viewer, width,
                                   height)[:, 1].max()


        # no blank frame between changes: while jawOpen goes 0 -> 1 -> 0 -> 1, every frame the
        # page draws has the head in it, and every screenshot taken meanwhile shows the head
        # where the neutral head projects (the inside of its silhouette)
        driver.execute_script("window.__hewVertices = arguments[0]; window.__hewFrames = [];",
                              len(mesh.vertices))
        h = viewer._handles[0]
        shots = []
        for key, value in ((Keys.HOME, 0.0), (Keys.END, 1.0), (Keys.HOME, 0.0), (Keys.END, 1.0)):
            serial = h["serial"]
            thumb.send_keys(key)
            deadline = time.monotonic() + 30
            while (h["serial"] == serial or h["retiring"] is not None) and \
                    time.monotonic() < deadline:
                shots.append(_screenshot(driver))
            assert viewer.weights[viewer.names.index("jawOpen")] == value
        frames = driver.execute_script("return window.__hewFrames")
        print(f"{len(frames)} frames drawn over 4 changes, heads in each: {frames}; "
              f"{len(shots)} screenshots")
        assert len(frames) >= 8, "the sampler saw too few frames: three.js' devtools hook?"
        assert min(frames) >= 1, f"a frame without the head: {frames}"
        for image in shots:
            background = image[height // 2, 4]
            assert (np.abs(image - background).max(2) > 20)[inside].mean() > 0.9

        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors
    finally:
        driver.quit()
        viewer.stop()


def _sent(viewer, i: int) -> list:
    """The meshes of the GLB last sent for source ``i``: the head, then its eyes and teeth."""
    scene = trimesh.load(io.BytesIO(viewer.sent_glb(i)), file_type="glb",
                         process=False)
    return list(scene.geometry.values())


def test_slider_values_pose_the_sent_mesh(head_glb, rng):
    import runpy

    mesh = V.load_source(head_glb)
    viewer = V.Viewer([mesh, mesh], port=_free_port(), refresh_seconds=60)
    try:
        names = rng.choice(viewer.names, 3, replace=False)
        values = rng.uniform(0.2, 1.0, 3)
        for name, value in zip(names, values, strict=True):
            viewer.sliders[name].value = float(value)  # as examples/view_runs.py poses
        weights = np.zeros(len(mesh.blendshape_names), np.float32)
        for name, value in zip(names, values, strict=True):
            weights[mesh.blendshape_names.index(name)] = value
        for i in range(2):
            sent = _sent(viewer, i)[0]
            np.testing.assert_allclose(sent.vertices, V.posed_vertices(mesh, weights),
                                       atol=1e-6)
        viewer._reset()
        assert not viewer.weights.any()
        sent = _sent(viewer, 0)[0]
        np.testing.assert_allclose(sent.vertices, mesh.vertices, atol=1e-6)
    finally:
        viewer.stop()
    # the example's poses name shapes the built-in head has
    poses = runpy.run_path(str(REPO / "examples" / "view_runs.py"))["POSES"]
    for pose in poses.values():
        assert set(pose) <= set(mesh.blendshape_names), pose


def test_missing_viser_says_how_to_install(head_glb, monkeypatch):
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser raises ImportError
    with pytest.raises(V.ViewError, match=r'pip install -e "\.\[view\]"'):
        V.Viewer([V.load_source(head_glb)], port=_free_port())


def test_obj_and_glb_sources_agree(head_glb, tmp_path):
    template = get_template("makehuman")
    export_template(template, tmp_path / "head.obj")
    for path in (head_glb, tmp_path / "head.obj"):
        mesh = V.load_source(path)
        welded = np.zeros_like(template.vertices)
        welded[mesh.vertex_ids] = mesh.vertices
        np.testing.assert_allclose(welded, template.vertices, atol=1e-5)
        np.testing.assert_array_equal(mesh.vertex_ids[mesh.faces], template.faces)
        assert mesh.texture_png is not None and mesh.part_of_face is not None, path
        assert mesh.landmarks is not None, path


def test_viewer_refreshes_a_running_run(tmp_path, head_glb, rng):
    from hew.run.outputs import save_checkpoint

    partial = tmp_path / "out.partial"
    (partial / "previews").mkdir(parents=True)
    _marker(partial, "in progress")
    shutil.copy(head_glb, partial / "avatar.glb")
    viewer = V.Viewer([V.load_source(tmp_path / "out")], port=_free_port(),
                      refresh_seconds=0.1)
    try:
        h = viewer._handles[0]
        assert h["preview_path"] is None and not h["finished"]
        write_image(partial / "previews" / "step_000250.png",
                    rng.integers(0, 255, (8, 8, 3), dtype=np.uint8))
        loss = float(rng.uniform(1, 2))
        save_checkpoint(partial / "checkpoints" / "step_000250.pt",
                        {"history": [{"total": loss}] * 250})
        deadline = time.monotonic() + 20
        while h["preview_path"] is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert h["preview_path"] == partial / "previews" / "step_000250.png"
        # shown in the run's own GUI folder, though added from the refresh thread
        assert h["preview"]._impl.parent_container_id == h["folder"]._impl.uuid
        while "step 250" not in h["progress"].content and time.monotonic() < deadline:
            time.sleep(0.05)
        assert f"total {loss:.4g}" in h["progress"].content
        (partial / "metrics.json").write_text(json.dumps({"steps": 250}))
        _marker(partial, "finished")
        partial.rename(tmp_path / "out")
        while not h["finished"] and time.monotonic() < deadline:
            time.sleep(0.05)
        while "| steps | 250 |" not in h["metrics"].content and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "| steps | 250 |" in h["metrics"].content
        assert viewer.sources[0].run_folder == tmp_path / "out"
    finally:
        viewer.stop()


def test_a_loaded_animation_plays(head_glb, tmp_path, rng):
    from hew.mesh.io import GlbAnimation, write_glb

    template = get_template("makehuman")
    names = list(template.blendshapes)
    times = np.linspace(0.0, 1.0, 6)
    frames = np.zeros((6, len(names)))
    frames[:, rng.choice(len(names), 2, replace=False)] = rng.uniform(0.2, 1.0, (6, 2))
    run = tmp_path / "animated"  # as hew animate writes its run folder
    run.mkdir()
    write_glb(template, run / "animation.glb", animation=GlbAnimation(times, names, frames))
    mesh = V.load_source(run)
    np.testing.assert_allclose(mesh.animation[1], frames, atol=1e-6)
    viewer = V.Viewer([mesh], port=_free_port())
    try:
        play = viewer.play_handle
        play.value = True
        deadline = time.monotonic() + 10
        while not viewer.weights.any() and time.monotonic() < deadline:
            time.sleep(0.02)
        play.value = False
        # the weights shown are one of the animation's frames
        assert np.abs(frames - viewer.weights).max(1).min() < 1e-6
    finally:
        viewer.stop()


def test_url_names_the_port_bound_when_the_asked_one_is_taken(head_glb):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        viewer = V.Viewer([V.load_source(head_glb)], port=port)
        try:
            bound = viewer.server.get_port()
            assert bound != port and viewer.url == f"http://127.0.0.1:{bound}"
        finally:
            viewer.stop()


def test_finished_run_opens_with_its_preview_and_metrics(tmp_path, head_glb, rng):
    run = tmp_path / "demo"  # as hew demo left it before hew_run.json: metrics.json last
    run.mkdir()
    shutil.copy(head_glb, run / "avatar.glb")
    write_image(run / "preview.png", rng.integers(0, 255, (8, 8, 3), dtype=np.uint8))
    chamfer = float(rng.uniform(0.001, 0.01))
    (run / "metrics.json").write_text(json.dumps({"chamfer": {"ratio": chamfer}}))
    viewer = V.Viewer([V.load_source(run)], port=_free_port())
    try:
        h = viewer._handles[0]
        assert h["finished"] and h["preview_path"] == run / "preview.png"
        assert h["preview"]._impl.parent_container_id == h["folder"]._impl.uuid
        assert f"| chamfer.ratio | {chamfer:.4g} |" in h["metrics"].content
    finally:
        viewer.stop()


def _batch_folder(tmp_path: Path, head_glb: Path, rng, finished: int) -> tuple[Path, list]:
    """A hew batch --out folder: ``finished`` run folders (the head moved and stretched, its
    metrics) and one failed job without one, its summary written by hew.batch's own writer."""
    from hew.batch import _write_summary
    from hew.mesh.io import read_glb_template

    out = tmp_path / "batch"
    out.mkdir()
    template = read_glb_template(head_glb)
    rows = []
    for k in range(finished):
        run = out / f"head_{k}"
        run.mkdir()
        scale = rng.uniform(0.85, 1.15, 3)
        export_template(template.with_vertices(template.vertices * scale), run / "avatar.glb")
        metrics = {"chamfer": {"relative": float(rng.uniform(0.001, 0.01))}}
        (run / "metrics.json").write_text(json.dumps(metrics))
        _marker(run, "finished")
        rows.append({"job": run.name, "kind": "fit", "status": "finished", "attempts": 1,
                     "wall_seconds": float(rng.uniform(5, 50)), "device": "host:cpu",
                     "out": str(run), "chamfer_relative": metrics["chamfer"]["relative"]})
    rows.insert(1, {"job": "cloud", "kind": "fit", "status": "failed", "attempts": 1,
                    "error": "cloud.ply is a point cloud: give a triangle mesh",
                    "out": str(out / "cloud")})
    _write_summary(out, rows)
    return out, rows


def test_batch_folder_opens_as_its_finished_jobs(tmp_path, head_glb, rng):
    out, rows = _batch_folder(tmp_path, head_glb, rng, 3)
    sources, jobs = V.load_sources([out, head_glb])
    assert [s.name for s in sources] == ["head_0", "head_1", "head_2", "head.glb"]
    assert [r["job"] for r in jobs] == [r["job"] for r in rows]
    assert sources[1].batch_row["wall_seconds"] == rows[2]["wall_seconds"]
    assert sources[1].metrics["chamfer"]["relative"] == rows[2]["chamfer_relative"]
    table = V.batch_markdown(jobs)
    assert "3 finished, 0 finished earlier, 1 failed" in table and "point cloud" in table
    # a batch with nothing finished, and a summary.json that is no batch's, are named
    _write_summary_rows = json.loads((out / "summary.json").read_text())
    for row in _write_summary_rows:
        row["status"] = "failed"
    (out / "summary.json").write_text(json.dumps(_write_summary_rows))
    with pytest.raises(V.ViewError, match="no finished job to show"):
        V.load_sources([out])
    (out / "summary.json").write_text(json.dumps({"job": 1}))
    with pytest.raises(V.ViewError, match="not a hew batch summary"):
        V.load_sources([out])


@pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                    reason="no chromium / chromedriver installed (Debian: apt-get install -y "
                    "chromium chromium-driver); CI installs them")
def test_batch_page_shows_every_finished_head_and_the_jobs(head_glb, tmp_path, rng):
    from PIL import Image
    from selenium.webdriver.common.by import By

    out, rows = _batch_folder(tmp_path, head_glb, rng, 5)
    sources, jobs = V.load_sources([out])
    viewer = V.Viewer(sources, port=_free_port(), jobs=jobs)
    driver = _headless_chromium()
    try:
        driver.set_page_load_timeout(30)
        driver.get(viewer.url)
        height, width = _screenshot(driver).shape[:2]
        masks = []
        for mesh, offset in zip(sources, viewer.offsets, strict=True):
            px = np.round(_project(mesh.vertices + offset, viewer, width, height)).astype(int)
            assert (px.min(0) > 0).all() and px[:, 0].max() < width and \
                px[:, 1].max() < height, "every head is framed inside the canvas"
            mask = np.zeros((height, width), bool)
            mask[px[:, 1], px[:, 0]] = True
            masks.append(mask)
        assert not np.any(np.sum(masks, 0) > 1), "the heads do not overlap"

        def every_head_shown(image):
            differs = np.abs(image - image[height // 2, 4]).max(2) > 20
            return all(differs[m].mean() > 0.9 for m in masks)

        shown, waited = _wait_for(driver, every_head_shown, 60)
        print(f"{len(sources)} heads drawn {waited:.2f} s after the page loaded")
        path = tmp_path / "view_batch.png"
        Image.fromarray(shown.astype(np.uint8)).save(path)
        print(f"screenshot: {path}")
        # the jobs' table, the failed one with its error, and each head's own state line
        page = driver.find_element(By.TAG_NAME, "body").text
        assert "5 finished, 0 finished earlier, 1 failed" in page, page
        assert "cloud.ply is a point cloud" in page
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors
    finally:
        driver.quit()
        viewer.stop()


def test_sliders_turn_the_eyes_and_open_the_teeth(head_glb, rng, tmp_path):
    """The GLB's eyes, teeth and tongue are shown as one vertex-coloured mesh, posed by the
    eyeLook and jawOpen sliders as ``pose_accessories`` poses them."""
    from hew.templates.accessories import pose_accessories

    mesh = V.load_source(head_glb)
    assert [a.name for a in mesh.accessories] == ["eye_L", "eye_R", "teeth_upper",
                                                  "teeth_lower", "tongue"]
    viewer = V.Viewer([mesh], port=_free_port(), refresh_seconds=60)
    try:
        def sent():
            return _sent(viewer, 0)[1]

        rest = sent()
        np.testing.assert_allclose(rest.vertices, np.concatenate(
            [a.vertices for a in mesh.accessories]), atol=1e-6)
        # white sclera among the vertex colours
        from hew.mesh.io import glb_accessor, read_glb

        path = tmp_path / "sent.glb"
        path.write_bytes(viewer.sent_glb(0))
        gltf, blob = read_glb(path)
        part = gltf["meshes"][0]["primitives"][1]["attributes"]
        colours = glb_accessor(gltf, blob, part["COLOR_0"])
        assert (colours.min(1) > 220).sum() > 100 and len(colours) == len(rest.vertices)
        values = {"eyeLookOutLeft": float(rng.uniform(0.3, 1.0)),
                  "jawOpen": float(rng.uniform(0.3, 1.0))}
        for name, value in values.items():
            viewer.sliders[name].value = value
        expect = np.concatenate(pose_accessories(mesh.accessories, values))
        np.testing.assert_allclose(sent().vertices, expect, atol=1e-5)
        assert np.abs(expect - rest.vertices).max() > 1e-3
    finally:
        viewer.stop()
