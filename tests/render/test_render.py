"""twin.render: trial file -> H.264 MP4 with one frame per tick and taxel overlays."""
from __future__ import annotations

import csv
import warnings
from pathlib import Path

import numpy as np
import pytest

from render_trials import IDLE, MOVE_FROM, PRESSED, T_TICKS, make_trial
from twin.config import load_config
from twin.core.trial import TrialError, read_trial
from twin.render import (CameraConfig, RenderConfig, frame_layout, iter_frames, load_display_grid, probe_video,
                         read_video, render_trial)

CFG = RenderConfig(progress=False)


def _render(src, out: Path, cfg: RenderConfig = CFG):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "no such object" -> neutral box
        return render_trial(src, out, cfg)


@pytest.fixture(scope="module")
def sim_video(sim_trial_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("video") / "sim.mp4"
    rep = _render(sim_trial_path, out)
    return rep, read_video(out)


def _mean_abs(a: np.ndarray, b: np.ndarray, rect) -> float:
    x, y, w, h = rect
    return float(np.abs(a[y:y + h, x:x + w].astype(int) - b[y:y + h, x:x + w].astype(int)).mean())


def _cell_mean(frame: np.ndarray, cell) -> np.ndarray:
    x0, y0, x1, y1 = (int(v) for v in cell)
    return frame[y0 + 1:y1 - 1, x0 + 1:x1 - 1].reshape(-1, 3).astype(float).mean(axis=0)


# ---------------------------------------------------------------------- the file
def test_one_h264_frame_per_tick(sim_video):
    rep, frames = sim_video
    info = probe_video(rep.path)
    assert info.is_h264, info.codec
    assert info.n_frames == T_TICKS == rep.n_frames == len(frames)
    assert (info.width, info.height) == (640, 480) and frames.shape[1:] == (480, 640, 3)
    assert info.fps == pytest.approx(20.0)
    data = rep.path.read_bytes()
    assert b"avc1" in data  # H.264 sample entry, browser-playable in MP4
    assert data.find(b"moov") < data.find(b"mdat")  # +faststart: index before the media


def test_opencv_decodes_every_frame(sim_video):
    cv2 = pytest.importorskip("cv2")
    rep, frames = sim_video
    cap = cv2.VideoCapture(str(rep.path))
    assert cap.isOpened()
    n = 0
    while True:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    cap.release()
    assert n == T_TICKS


# ---------------------------------------------------------------------- overlays
def test_pressed_taxel_cell_is_hotter(sim_video):
    _, frames = sim_video
    geom = frame_layout(CFG).taxel_map
    late, early = frames[8], frames[0]
    hot, idle = _cell_mean(late, geom.cells[PRESSED]), _cell_mean(late, geom.cells[IDLE])
    assert hot.sum() - idle.sum() > 300, (hot, idle)  # inferno: near-white vs near-black
    # before the press (tick 0 is the baseline) the two cells look the same
    assert abs(_cell_mean(early, geom.cells[PRESSED]).sum() - _cell_mean(early, geom.cells[IDLE]).sum()) < 30


def test_display_grid_layout(real_dir):
    grid = load_display_grid()
    assert sorted(zip(grid.row, grid.col)) == sorted(set(zip(grid.row, grid.col)))  # one cell per taxel
    assert (grid.n_rows, grid.n_cols) == (31, 26)
    ref = [[c.strip() for c in r] for r in csv.reader((real_dir / "r-ah_display_grid.csv").read_text().splitlines())]
    for i in (0, 100, 367):
        assert ref[grid.row[i]][grid.col[i]] == str(i)
    lay = frame_layout(CFG)
    x, y, w, h = lay.taxels
    cells = lay.taxel_map.cells
    assert (cells[:, 0] >= x).all() and (cells[:, 2] <= x + w).all() and (cells[:, 1] >= y).all()
    assert (cells[:, 3] <= y + h).all() and lay.taxel_map.cell_px >= 6


def test_hand_moves_with_logged_joints(real_trial_path, tmp_path):
    cfg = RenderConfig(progress=False, hand_glyphs=False)
    rep = _render(real_trial_path, tmp_path / "real.mp4", cfg)
    frames = read_video(rep.path)
    view = frame_layout(cfg).view
    same = _mean_abs(frames[MOVE_FROM - 2], frames[MOVE_FROM - 1], view)  # joints identical
    moved = _mean_abs(frames[MOVE_FROM - 1], frames[T_TICKS - 1], view)  # fingers flexed
    assert same < 0.5, same
    assert moved > 2.0 and moved > 10 * same, (same, moved)
    # before encoding the 3-D region of same-joint ticks is bit-identical
    raw = list(iter_frames(real_trial_path, cfg))
    x, y, w, h = view
    assert np.array_equal(raw[MOVE_FROM - 2][y:y + h, x:x + w], raw[MOVE_FROM - 1][y:y + h, x:x + w])
    assert not np.array_equal(raw[MOVE_FROM - 1][y:y + h, x:x + w], raw[T_TICKS - 1][y:y + h, x:x + w])


def test_real_trial_renders_hand_and_taxels(real_trial_path, tmp_path):
    trial = read_trial(real_trial_path)
    assert trial.sim is None
    rep = _render(real_trial_path, tmp_path / "real.mp4")
    assert rep.n_frames == T_TICKS and rep.object_kind == "none" and probe_video(rep.path).n_frames == T_TICKS
    frames = read_video(rep.path)
    geom = frame_layout(CFG).taxel_map
    assert _cell_mean(frames[6], geom.cells[PRESSED]).sum() > _cell_mean(frames[6], geom.cells[IDLE]).sum() + 300
    x, y, w, h = frame_layout(CFG).view
    assert frames[0][y:y + h, x:x + w].std() > 10  # something (the hand) is drawn


def test_soft_object_rebuilt_from_nodes(soft_trial_path, tmp_path):
    info: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        frames = list(iter_frames(soft_trial_path, RenderConfig(progress=False, overlays=False, width=320,
                                                                height=240), info=info))
    assert info["object_kind"] in ("soft_hull", "soft_spec") and len(frames) == T_TICKS
    assert not np.array_equal(frames[0], frames[-1])  # nodes squash over the trial


# ---------------------------------------------------------------------- determinism, workers
def test_same_trial_same_file(sim_trial_path, sim_video, tmp_path):
    rep1, frames1 = sim_video
    rep2 = _render(sim_trial_path, tmp_path / "again.mp4")
    assert np.array_equal(read_video(rep2.path), frames1)  # frame-identical
    assert rep2.path.read_bytes() == rep1.path.read_bytes()  # and byte-identical


@pytest.mark.processes  # two render processes
def test_workers_give_the_same_file(sim_trial_path, sim_video, tmp_path):
    rep1, _ = sim_video
    cfg = RenderConfig(progress=False, workers=2, chunk_ticks=5)
    rep2 = _render(sim_trial_path, tmp_path / "w2.mp4", cfg)
    assert rep2.n_frames == T_TICKS
    assert rep2.sha256 == rep1.sha256


def test_several_cameras_tiled(sim_trial_path, tmp_path):
    cams = [CameraConfig(), CameraConfig(yaw_deg=180.0, pitch_deg=-10.0, distance_m=0.3, target_m=(0.0, 0.0, 0.05))]
    cfg = RenderConfig(progress=False, cameras=cams, width=480, height=320)
    lay = frame_layout(cfg)
    assert len(lay.tiles) == 2 and lay.tiles[0][0] + lay.tiles[0][2] <= lay.tiles[1][0]
    rep = _render(sim_trial_path, tmp_path / "two.mp4", cfg)
    info = probe_video(rep.path)
    assert (info.width, info.height, info.n_frames) == (480, 320, T_TICKS)


def test_egl_option_renders_or_falls_back(sim_trial_path, tmp_path):
    cfg = RenderConfig(progress=False, egl=True, width=320, height=240)
    rep = _render(sim_trial_path, tmp_path / "egl.mp4", cfg)
    assert rep.renderer in ("egl", "tiny") and rep.n_frames == T_TICKS
    if rep.renderer == "tiny":
        assert any("EGL" in w for w in rep.warnings)


# ---------------------------------------------------------------------- errors, config, cli
def test_corrupt_trial_raises_trial_error(sim_trial_path, tmp_path):
    bad = tmp_path / "bad.h5"
    data = sim_trial_path.read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(TrialError, match="bad.h5"):
        render_trial(bad, tmp_path / "bad.mp4", CFG)
    assert not (tmp_path / "bad.mp4").exists()
    assert not list(tmp_path.glob(".*tmp*"))


def test_config_from_toml(tmp_path):
    p = tmp_path / "render.toml"
    p.write_text("width = 320\nheight = 240\nworkers = 2\n[[cameras]]\ndistance_m = 0.5\n"
                 "[[cameras]]\ntarget_m = [0.0, 0.0, 0.1]\nyaw_deg = 90.0\n")
    cfg = load_config(RenderConfig, p)
    assert cfg.width == 320 and len(cfg.cameras) == 2 and cfg.cameras[1].target_m == (0.0, 0.0, 0.1)
    p.write_text("width = 321\n")
    from twin.config import ConfigError

    with pytest.raises(ConfigError, match="even"):
        load_config(RenderConfig, p)


def test_cli_render(sim_trial_path, tmp_path, capsys):
    from twin.cli import main

    out = tmp_path / "cli.mp4"
    rc = main(["render", str(sim_trial_path), "-o", str(out), "--quiet", "--width", "320", "--height", "240",
               "--camera", "0.4,60,-20", "--camera", "0.3,180,-10,0,0,0.05"])
    assert rc == 0 and probe_video(out).n_frames == T_TICKS
    saved = load_config(RenderConfig, out.with_suffix(".render.toml"))
    assert saved.width == 320 and len(saved.cameras) == 2 and saved.cameras[0].target_m is None
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not a trial")
    assert main(["render", str(bad), "-o", str(tmp_path / "x.mp4"), "--quiet"]) == 2
    assert "bad.h5" in capsys.readouterr().err


def test_in_memory_trial_and_rate(hand, tmp_path):
    trial = make_trial(hand, T=5)
    trial.meta.control_hz = 10.0
    rep = _render(trial, tmp_path / "mem.mp4", RenderConfig(progress=False, width=320, height=240))
    info = probe_video(rep.path)
    assert info.n_frames == 5 and info.fps == pytest.approx(10.0)


def test_scene_placement_from_params_and_defaults():
    from twin.render.scene import DEFAULT_HAND_POS_M, DEFAULT_TABLE_SIZE_M, scene_placement

    pl = scene_placement({"hand_base_pos_m": [0.1, 0.2, 0.3], "hand_base_quat_xyzw": [0, 0, 0, 1],
                          "table_size_m": [1, 1, 0.1]})
    assert pl.hand_source == "params" and pl.hand_pos_m == (0.1, 0.2, 0.3) and pl.table_size_m == (1.0, 1.0, 0.1)
    assert pl.hand_quat_xyzw == (0.0, 0.0, 0.0, 1.0) and pl.table_source == "params"
    d = scene_placement({})
    assert d.hand_source == "default" and d.table_size_m == DEFAULT_TABLE_SIZE_M
    assert np.allclose(d.hand_pos_m, DEFAULT_HAND_POS_M, atol=1e-9)  # = WorldConfig defaults
    # only the recorded keys count: the same names elsewhere in params are other things' settings
    assert scene_placement({"scene": {"hand_base_pos_m": [0.1, 0.2, 0.3], "table_size_m": [1, 1, 0.1]}}) == d
    assert scene_placement({"hand_base_pos_m": [0.1, 0.2], "table_size_m": [1, 1, float("nan")]}) == d
    higher = scene_placement({"world": {"palm_height_m": 0.2}})
    assert higher.hand_source == "default" and higher.hand_pos_m[2] > d.hand_pos_m[2] + 0.09


def test_scene_placement_reads_what_the_sim_backend_records():
    from twin.backends.sim import SimBackend
    from twin.render.scene import scene_placement

    with SimBackend() as b:
        b.reset(seed=0)
        params = b.metadata()["params"]
        pos, quat = b.palm_pose()
    pl = scene_placement(params)
    assert pl.hand_source == "params" and pl.table_source == "params"
    np.testing.assert_allclose(pl.hand_pos_m, pos)
    np.testing.assert_allclose(pl.hand_quat_xyzw, quat)


def test_force_conversion_documented_constants():
    from twin.render.taxel_map import taxel_baseline, taxel_forces_N

    counts = np.full((3, 368, 3), 30000, np.uint16)
    counts[1, 5] = (30100, 29900, 31000)
    counts[0, 7, 2] = 30500  # pressed at the first tick: "min" baseline recovers the zero
    f = taxel_forces_N(counts[1], taxel_baseline(counts, "first"))
    assert f[5] == pytest.approx([100 * 0.000628, -100 * 0.000628, 1000 * 0.000729])
    assert taxel_forces_N(counts[2], taxel_baseline(counts, "min"))[7, 2] == pytest.approx(0.0)


@pytest.mark.parametrize("width,height", [(640, 480), (320, 240)])
def test_status_text_is_whole_inside_its_panel(hand, monkeypatch, width, height):
    """The text panel shows the verdict and each criterion's result, every line whole (not cut with '~')
    and inside the panel, for the success record the sim evaluator writes."""
    from types import SimpleNamespace

    from twin.render import frames

    trial = make_trial(hand, T=3)
    trial.meta.success = {"success": True, "aligned": True, "held": False, "axis_error_deg": 3.21,
                          "long_object": True, "object_shift_m": 0.0123, "object_palm_distance_m": 0.0456,
                          "table_moved_m": 0.0789, "criteria": {"max_axis_error_deg": 10.0, "hold_s": 3.0}}
    trial.meta.object = "pet_bottle_bag"
    cfg = RenderConfig(progress=False, width=width, height=height)
    drawn: list[tuple[str, tuple[int, int], float]] = []
    monkeypatch.setattr(frames, "_put", lambda img, text, org, scale=0.38, colour=None: drawn.append((text, org, scale)))
    fake = SimpleNamespace(layout=frame_layout(cfg), trial=trial)
    frames.FrameRenderer._draw_text(fake, np.zeros((height, width, 3), np.uint8), 1)
    x, y, w, h = fake.layout.text
    texts = [t for t, _, _ in drawn]
    joined = " ".join(texts)
    assert "success: yes" in texts and "aligned yes" in joined and "held no" in joined, texts
    assert "axis error 3.21 deg" in joined, texts
    if width >= 640:
        assert "object: pet_bottle_bag" in texts and "orientation: 30 deg" in texts, texts
    for text, (ox, oy), scale in drawn:
        assert not text.endswith("~"), text
        assert x <= ox and ox + frames.text_width_px(text, scale) <= x + w, (text, ox, w)
        assert y < oy <= y + h, (text, oy)


def test_a_scaled_view_looks_like_the_full_resolution_one(sim_trial_path, hand):
    from twin.render.frames import FrameRenderer

    trial = read_trial(sim_trial_path)
    frames = {}
    for s in (1.0, 0.75):
        cfg = RenderConfig(progress=False, view_scale=s)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            r = FrameRenderer(trial, hand, cfg)
        try:
            frames[s] = r.render(MOVE_FROM)
        finally:
            r.close()
    view = frame_layout(RenderConfig()).view
    assert frames[1.0].shape == frames[0.75].shape
    assert 0 < _mean_abs(frames[1.0], frames[0.75], view) < 6.0  # edges soften; the picture is the same
    x, y, w, h = frame_layout(RenderConfig()).taxels
    assert _mean_abs(frames[1.0], frames[0.75], (x, y, w, h)) == 0.0  # the overlays are not scaled
    with pytest.raises(ValueError, match="view_scale"):
        RenderConfig(view_scale=0.1).validate()
