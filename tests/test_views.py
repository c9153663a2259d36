"""Stage-2 pretraining views (simulation/views.py): grasps carried through 3D, the depth encoding, the written set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.data.cornell import CornellGraspDataset, load_cornell_input
from stackgrasp.data.formats import find_cornell_samples, read_cornell_image, read_cornell_rects
from stackgrasp.errors import StackgraspError
from stackgrasp.geometry import angle_diff
from stackgrasp.simulation.camera import top_down_pose
from stackgrasp.simulation.grasps import GraspConfig
from stackgrasp.simulation.views import ViewConfig, encode_depth_blue, lift_rects, project_corners, render_pretraining_views

# no share of the rendered colour in the depth channel and no dark holes: the depth check below is exact
VIEWS = ViewConfig(views_per_object=3, colour_mix=(0.0, 0.0), dark_hole_p=(0.0, 0.0))
K = np.array([[500.0, 0, 200.0], [0, 500.0, 180.0], [0, 0, 1]])


@settings(max_examples=60, deadline=None)
@given(st.floats(100, 300), st.floats(100, 260), st.floats(10, 80), st.floats(5, 30), st.floats(0, 179.9),
       st.floats(0.2, 0.55), st.floats(0.3, 1.2))
def test_lift_then_project_by_hand(cx, cy, w, h, theta, z, new_height):
    """A top-down camera at 0.6 m; the plane at camera depth z is at world height 0.6 - z. Seen by
    a top-down camera at ``new_height`` above the table, the rectangle keeps its angle and
    centre direction and scales by (0.6 - ... ) / ... = z / (new_height - (0.6 - z))."""
    T0 = top_down_pose(0.6)
    rect = np.array([[cx, cy, w, h, theta]])
    world = lift_rects(rect, np.array([z]), K, T0)
    assert np.allclose(world[..., 2], 0.6 - z)
    same = project_corners(world, K, T0)[0]
    assert np.allclose(same[:4], rect[0, :4], atol=1e-6) and abs(angle_diff(same[4], theta)) < 1e-6
    T1 = top_down_pose(new_height)
    if new_height - (0.6 - z) < 0.05:
        return
    got = project_corners(world, K, T1)[0]
    s = z / (new_height - (0.6 - z))
    assert np.allclose(got[2:4], rect[0, 2:4] * s, rtol=1e-6)
    assert np.allclose(got[:2] - K[:2, 2], (rect[0, :2] - K[:2, 2]) * s, rtol=1e-6, atol=1e-6)
    assert abs(angle_diff(got[4], theta)) < 1e-6


def test_depth_encoding_rules():
    rng = np.random.default_rng(0)
    cfg = ViewConfig(speckle=(0.0, 0.0), colour_mix=(0.0, 0.0))
    height = np.array([[0.0, 10.0, 30.0, 0.0, 5.0]])
    valid = np.array([[True, True, True, False, True]])
    on_table = np.array([[True, True, True, True, False]])
    blue, draws = encode_depth_blue(height, valid, on_table, np.zeros((1, 5), np.uint8), rng, cfg)
    lvl, gain = draws["level"], draws["gain_per_mm"]
    expect = np.clip(np.rint([lvl, lvl - 10 * gain, lvl - 30 * gain, 0, draws["off_table_level"]]), 0, 255)
    assert blue.dtype == np.uint8 and np.array_equal(blue[0], expect.astype(np.uint8))
    assert cfg.table_level[0] <= lvl <= cfg.table_level[1] and blue[0, 3] == 0  # holes read 0


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(StackgraspError, match="views_per_object"):
        ViewConfig(views_per_object=0).validate()
    with pytest.raises(StackgraspError, match="field_m"):
        ViewConfig(field_m=(0.5, 0.3)).validate()
    with pytest.raises(Exception, match="no scenes"):
        render_pretraining_views(tmp_path, tmp_path / "out")


@pytest.fixture(scope="module")
def views_set(tmp_path_factory) -> tuple[Path, Path]:
    from stackgrasp.simulation.dataset import simulate_dataset

    root = tmp_path_factory.mktemp("views")
    ds = root / "sim"
    simulate_dataset(ds, scenes=2, seed=2, kind_mix=(1, 1, 0), grasp_config=GraspConfig(trials_per_object=4), progress=False)
    out = root / "views"
    render_pretraining_views(ds, out, VIEWS, seed=5, progress=False)
    return ds, out


def test_views_are_a_cornell_set_whose_grasps_land_on_their_object(views_set):
    from stackgrasp.simulation.camera import CameraIntrinsics, SimCamera
    from stackgrasp.simulation.objects import Appearance, get_spec
    from stackgrasp.simulation.scene import PileWorld

    ds, out = views_set
    index = json.loads((out / "index.json").read_text())
    samples = find_cornell_samples(out)
    assert samples and {s.id for s in samples} == set(index)
    objects = dict(line.split() for line in (out / "objects.txt").read_text().splitlines())
    assert set(objects) == set(index)
    # read exactly like the real R,G,D set
    data = CornellGraspDataset(samples, channels="rgd", depth_in_blue=True, input_size=224)
    x, g = data[0]
    assert x.shape == (3, 224, 224) and len(g) >= 1
    hits = total = 0
    for s in samples:
        meta = index[s.id]
        rec = json.loads((ds / "scenes" / f"{meta['scene']:05d}.json").read_text())
        img = read_cornell_image(s.image)
        assert img.shape == (224, 224, 3)
        pos = read_cornell_rects(s.cpos).rects
        assert len(pos) == meta["positives"] >= 1
        # render the same view again, with segmentation: each positive's centre on its object
        with PileWorld() as world:
            body = None
            for o in rec["objects"]:
                b = world.add_object(get_spec(o["name"]), tuple(o["position"]), tuple(o["quaternion_xyzw"]),
                                     Appearance(float(o["scale"]), {k: (*c, 1.0) for k, c in o["colors"].items()})).body
                if o["instance_id"] == meta["instance_id"]:
                    body = b
            Kv = np.asarray(meta["K"])
            intr = CameraIntrinsics(width=224, height=224, fx=Kv[0, 0], fy=Kv[1, 1], cx=Kv[0, 2], cy=Kv[1, 2])
            seg = SimCamera(world.client, intr, np.asarray(meta["T_world_cam"])).render().seg
            world_table = world.table
        own = seg == body
        # the depth channel: the table reads its level, the object standing on it reads darker
        table = seg == world_table
        assert np.median(img[..., 2][table]) > np.median(img[..., 2][own])
        for r in pos:
            x0, y0 = int(round(r[0])), int(round(r[1]))
            win = own[max(y0 - 3, 0):y0 + 4, max(x0 - 3, 0):x0 + 4]
            hits += bool(win.any())
            total += 1
    assert hits >= 0.9 * total  # a grasp centre may sit just past a thin part's edge


def test_views_resume_and_refuse_other_settings(views_set, tmp_path):
    ds, out = views_set
    before = {p.name: p.read_bytes() for p in out.rglob("*r.png")}
    # a resumed run with the same settings renders nothing new and changes nothing
    (out / "done" / sorted(p.name for p in (out / "done").iterdir())[-1]).unlink()
    n = render_pretraining_views(ds, out, VIEWS, seed=5, progress=False)
    assert n == len(before)
    assert {p.name: p.read_bytes() for p in out.rglob("*r.png")} == before  # same draws: same files
    with pytest.raises(StackgraspError, match="other settings"):
        render_pretraining_views(ds, out, ViewConfig(views_per_object=4), seed=5, progress=False)


def test_uint8_storage_is_the_float_input_exactly(views_set):
    _, out = views_set
    s = find_cornell_samples(out)[0]
    a = load_cornell_input(s, "rgd", True)
    b = load_cornell_input(s, "rgd", True, as_uint8=True)
    assert b.dtype == np.uint8 and np.array_equal(b.astype(np.float32) / 255.0, a)
    data = CornellGraspDataset([s], channels="rgd", depth_in_blue=True, input_size=64)
    assert np.array_equal(data.images[0], a) and np.array_equal(data.images[0:1][0], a)


def test_a_broken_scene_record_is_a_one_line_error_naming_it(views_set, tmp_path):
    import shutil

    from stackgrasp.errors import FormatError

    ds, _ = views_set
    bad = tmp_path / "sim"
    shutil.copytree(ds, bad)
    scenes = sorted((bad / "scenes").glob("*.json"))
    rec = json.loads(scenes[1].read_text())
    del rec["camera"]
    scenes[1].write_text(json.dumps(rec))
    with pytest.raises(FormatError, match=r"00001\.json: not a scene record with grasp labels: KeyError \(field 'camera'\)"):
        render_pretraining_views(bad, tmp_path / "out", VIEWS, seed=5, progress=False)
    scenes[1].write_text('{"index": 1,\n "objects": [')
    with pytest.raises(FormatError, match=r"00001\.json:2: not JSON"):
        render_pretraining_views(bad, tmp_path / "out", VIEWS, seed=5, progress=False)
