"""The egocentric renderer: exact pinhole geometry, determinism, textured surfaces, CLI and bench.

Geometry is checked on a hand-built room whose wall faces and furniture sit at known
coordinates; texture richness is checked both on the texture bank and on rendered frames,
and end to end with the optical flow the evaluation will use (DIS on 64x128 grey frames).
"""

from __future__ import annotations

import json
import math
import sys

import cv2
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from wnm3d_cli.errors import UserError
from wnm3d_cli.recipe import SimConfig
from wnm3d_cli.sim import textures
from wnm3d_cli.sim.render import Camera, Renderer, parse_resolution, render_many
from wnm3d_cli.sim.scene import COLOURS, WALL_HEIGHT_M, Landmark, Room, Scene, load_scene
from wnm3d_cli.sim.topdown import draw_map

RES = 0.05
ROWS, COLS = 84, 164  # 4.2 m x 8.2 m including 2-px walls: interior faces at x = 0.1, 8.1 and y = 0.1, 4.1
CABINET = (6.0, 1.0, 6.5, 1.5)  # a red cabinet, 1.0 m tall


def _room(wall_pattern: int = 0, floor_pattern: int = 0, cabinet: bool = True) -> Scene:
    height = np.zeros((ROWS, COLS), dtype=np.float32)
    height[:2, :] = height[-2:, :] = height[:, :2] = height[:, -2:] = WALL_HEIGHT_M
    room_map = np.where(height == 0, 0, -1).astype(np.int16)
    landmark_map = np.full((ROWS, COLS), -1, dtype=np.int16)
    landmarks = ()
    if cabinet:
        x0, y0, x1, y1 = CABINET
        sl = (slice(round(y0 / RES), round(y1 / RES)), slice(round(x0 / RES), round(x1 / RES)))
        height[sl] = 1.0
        landmark_map[sl] = 0
        landmarks = (Landmark(index=0, category="cabinet", colour="red", room=0, bounds=CABINET, height=1.0),)
    room = Room(index=0, kind="living room", bounds=(0.0, 0.0, 8.2, 4.2), wall_colour=(200, 190, 150),
                floor_colour=(120, 90, 60), wall_pattern=wall_pattern, floor_pattern=floor_pattern)
    return Scene(scene_id="test-room", seed=12345 + 10 * wall_pattern + floor_pattern, resolution=RES,
                 occupancy=height > 0, height=height, room_map=room_map, landmark_map=landmark_map,
                 rooms=(room,), doors=(), landmarks=landmarks)


@pytest.fixture(scope="module")
def room() -> Scene:
    return _room()


CAM = Camera(height=64, width=128, hfov_deg=70.0, camera_height_m=1.25)


def _project(camera: Camera, pose, xy) -> float:
    """Image column (OpenCV convention) of a world point seen from pose, via the intrinsics."""
    x, y, yaw = pose
    dx, dy = xy[0] - x, xy[1] - y
    forward = dx * math.cos(yaw) + dy * math.sin(yaw)
    right = dx * math.sin(yaw) - dy * math.cos(yaw)
    k = camera.intrinsics()
    return k[0, 0] * right / forward + k[0, 2]


def _nearest_colour(rgb) -> str:
    rgb = np.asarray(rgb, dtype=np.float64)
    return min(COLOURS, key=lambda n: float(np.sum((np.asarray(COLOURS[n]) - rgb) ** 2)))


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


# ----------------------------------------------------------------------------- camera

def test_camera_from_recipe_and_intrinsics():
    cam = Camera.from_recipe(SimConfig())
    assert (cam.height, cam.width, cam.hfov_deg, cam.camera_height_m) == (160, 320, 70.0, 1.25)
    k = cam.intrinsics()
    f = 160.0 / math.tan(math.radians(35.0))
    np.testing.assert_allclose(k, [[f, 0, 159.5], [0, f, 79.5], [0, 0, 1]])
    ext = cam.extrinsics([[1.0, 2.0, math.pi / 2]])[0]
    np.testing.assert_allclose(ext[:3, 2], [0, 1, 0], atol=1e-12)  # optical axis along +y
    np.testing.assert_allclose(ext[:3, 0], [1, 0, 0], atol=1e-12)  # image right is +x when facing +y
    np.testing.assert_allclose(ext[:3, 3], [1.0, 2.0, 1.25])


@pytest.mark.parametrize("text,expected", [("64x128", (64, 128)), ("160X320", (160, 320)), (" 8 x 16 ", (8, 16))])
def test_parse_resolution(text, expected):
    assert parse_resolution(text) == expected


@pytest.mark.parametrize("text", ["64", "64x", "x128", "64*128", "0x128", "-4x8", "axb", "64x128x3"])
def test_parse_resolution_rejects(text):
    with pytest.raises(UserError):
        parse_resolution(text)


@pytest.mark.parametrize("hfov", [0.0, 180.0, -10.0])
def test_camera_rejects_bad_fov(hfov):
    with pytest.raises(UserError):
        Camera(64, 128, hfov_deg=hfov)


# ----------------------------------------------------------------------------- geometry

def test_depth_of_a_facing_wall_is_exact_and_planar(room):
    out = Renderer(room, CAM).render([[2.0, 2.1, 0.0], [1.7, 2.1, 0.0]])
    centre = out.depth[:, 13:50, 62:66]  # the east wall's inner face is at x = 8.1
    np.testing.assert_allclose(centre[0], 6.1, atol=1e-4)
    # stepping back by 0.3 m adds exactly 0.3 m of depth everywhere the wall is seen
    np.testing.assert_allclose(out.depth[1, 13:50, 40:70] - out.depth[0, 13:50, 40:70], 0.3, atol=1e-4)
    # depth is along the optical axis: a fronto-parallel wall has one depth across the columns
    assert np.ptp(out.depth[0, 20, 40:72]) < 1e-4


def test_depth_of_floor_and_ceiling_rows_follows_the_pinhole(room):
    cam = Camera(64, 128, hfov_deg=100.0)
    out = Renderer(room, cam).render([[1.0, 2.1, 0.0]])
    f = cam.focal
    for row in (63, 60, 57):  # floor below the horizon
        expected = f * 1.25 / (row + 0.5 - 32.0)
        assert out.depth[0, row, 60] == pytest.approx(expected, rel=1e-5)
    for row in (0, 3):  # ceiling above it
        expected = f * (WALL_HEIGHT_M - 1.25) / (32.0 - row - 0.5)
        assert out.depth[0, row, 60] == pytest.approx(expected, rel=1e-5)


def test_wall_in_other_directions(room):
    out = Renderer(room, CAM).render([[3.0, 1.0, math.pi / 2], [3.0, 1.0, math.pi], [3.0, 1.0, -math.pi / 2]])
    np.testing.assert_allclose(out.depth[0, 20, 62:66], 4.1 - 1.0, atol=1e-4)  # north wall y = 4.1
    np.testing.assert_allclose(out.depth[1, 20, 62:66], 3.0 - 0.1, atol=1e-4)  # west wall x = 0.1
    np.testing.assert_allclose(out.depth[2, 20, 62:66], 1.0 - 0.1, atol=1e-4)  # south wall y = 0.1


def test_landmark_shows_its_colour_where_the_intrinsics_put_it(room):
    pose = (2.0, 2.1, 0.0)
    out = Renderer(room, CAM).render([pose])
    x0, y0, x1, y1 = CABINET
    us = [_project(CAM, pose, c) for c in ((x0, y0), (x0, y1), (x1, y0), (x1, y1))]
    lo, hi = min(us), max(us)
    row = 48  # mid-height of the cabinet at ~4 m
    red = [c for c in range(CAM.width) if _nearest_colour(out.rgb[0, row, c]) == "red"]
    assert red, "the red cabinet is not visible"
    assert abs(min(red) - math.ceil(lo)) <= 1 and abs(max(red) - math.floor(hi)) <= 1
    assert max(red) - min(red) + 1 == len(red)
    assert _nearest_colour(out.rgb[0, 40:56, min(red) + 1 : max(red)].reshape(-1, 3).mean(0)) == "red"
    # its face depth is the forward distance of the face at x = 6.0
    assert out.depth[0, row, (min(red) + max(red)) // 2] == pytest.approx(4.0, abs=0.51)


@pytest.mark.parametrize("shape,hfov", [((64, 128), 70.0), ((160, 320), 70.0), ((33, 47), 90.0), ((1, 5), 30.0)])
def test_shapes_follow_resolution_and_fov(room, shape, hfov):
    cam = Camera(*shape, hfov_deg=hfov)
    out = Renderer(room, cam).render(np.array([[2.0, 2.1, 0.3], [4.0, 3.0, -2.0]]))
    assert out.rgb.shape == (2, *shape, 3) and out.rgb.dtype == np.uint8
    assert out.depth.shape == (2, *shape) and out.depth.dtype == np.float32
    np.testing.assert_array_equal(out.poses, [[2.0, 2.1, 0.3], [4.0, 3.0, -2.0]])


def test_wider_fov_sees_the_same_wall_point_closer_to_the_centre(room):
    narrow, wide = Camera(64, 128, hfov_deg=50.0), Camera(64, 128, hfov_deg=100.0)
    pose = (2.0, 2.1, 0.0)
    cols = []
    for cam in (narrow, wide):
        out = Renderer(room, cam).render([pose])
        row = int(32 + cam.focal * (1.25 - 0.5) / 4.0)  # half-way up the cabinet's front face
        red = [c for c in range(cam.width) if _nearest_colour(out.rgb[0, row, c]) == "red"]
        cols.append(np.mean(red) - cam.intrinsics()[0, 2])
        assert abs(np.mean(red) - _project(cam, pose, (6.0, 1.25))) < 3.0
    assert 0 < cols[1] < cols[0]


# ----------------------------------------------------------------------------- determinism / batching

def test_same_pose_gives_identical_bytes():
    scene = load_scene("seen-0001")
    poses = np.array([[4.0, 3.0, 0.5], [5.0, 4.0, -1.0]])
    a = Renderer(scene, CAM).render(poses)
    b = Renderer(load_scene("seen-0001"), CAM).render(poses.copy())
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.depth.tobytes() == b.depth.tobytes()


def test_batched_equals_one_by_one():
    s1, s2 = load_scene("seen-0001"), load_scene("unseen-0002")
    p1 = np.array([[4.0, 3.0, 0.5], [5.0, 4.0, -1.0], [6.0, 3.5, 2.5]])
    p2 = np.array([[3.0, 3.0, 1.0], [4.5, 2.5, -2.0]])
    many = render_many([(s1, p1), (s2, p2), (s1, p1[:1])], CAM)
    for out, (scene, poses) in zip(many, [(s1, p1), (s2, p2), (s1, p1[:1])]):
        for i, pose in enumerate(poses):
            single = Renderer(scene, CAM).render(pose)
            np.testing.assert_array_equal(out.rgb[i], single.rgb[0])
            np.testing.assert_array_equal(out.depth[i], single.depth[0])


def test_reused_frame_buffers_give_the_same_frames_and_grow_when_needed():
    from wnm3d_cli.sim.render import FrameBuffers

    scene = load_scene("seen-0001")
    short = np.array([[4.0, 3.0, 0.5], [5.0, 4.0, -1.0]])
    longer = np.array([[6.0, 3.5, 2.5], [4.0, 3.0, 0.5], [3.0, 3.0, 1.0]])
    buffers = FrameBuffers()
    first = Renderer(scene, CAM).render(short, buffers)
    np.testing.assert_array_equal(first.rgb, Renderer(scene, CAM).render(short).rgb)
    again = Renderer(scene, CAM).render(short[:1], buffers)
    assert np.shares_memory(first.rgb, again.rgb)  # the same memory: no fresh pages per call
    assert first.rgb[..., ::-1].flags.c_contiguous  # BGR memory, what the JPEG encoder takes as it is
    grown = Renderer(scene, CAM).render(longer, buffers)
    fresh = Renderer(scene, CAM).render(longer)
    np.testing.assert_array_equal(grown.rgb, fresh.rgb)
    np.testing.assert_array_equal(grown.depth, fresh.depth)
    other = Renderer(scene, Camera(8, 16)).render(short, buffers)  # another resolution reallocates
    assert other.rgb.shape == (2, 8, 16, 3)
    np.testing.assert_array_equal(other.rgb, Renderer(scene, Camera(8, 16)).render(short).rgb)
    none = Renderer(scene, Camera(4, 8)).render(np.empty((0, 3)), buffers)  # no frames, new resolution
    assert none.rgb.shape == (0, 4, 8, 3) and none.depth.shape == (0, 4, 8)


def test_thread_count_does_not_change_the_output():
    import numba

    scene = load_scene("seen-0003")
    rng = np.random.default_rng(5)
    xy = np.array([p for p in rng.uniform(0, 8, size=(200, 2)) if scene.is_free(*p)][:24])
    poses = np.column_stack([xy, rng.uniform(-3, 3, len(xy))])
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = Renderer(scene, CAM).render(poses)
    finally:
        numba.set_num_threads(threads)
    many = Renderer(scene, CAM).render(poses)
    assert one.rgb.tobytes() == many.rgb.tobytes() and one.depth.tobytes() == many.depth.tobytes()


def test_empty_space_skipping_changes_nothing():
    import dataclasses

    from wnm3d_cli.sim import render as render_module

    scene = load_scene("seen-0007")
    rng = np.random.default_rng(11)
    xy = np.array([p for p in rng.uniform(0, 9, size=(300, 2)) if scene.is_free(p[0], p[1], 0)][:32])
    poses = np.column_stack([xy, rng.uniform(-3.2, 3.2, len(xy))])
    pack = render_module._pack_for([scene])
    assert pack.skip.max() >= 10  # open floor is actually skipped
    plain = dataclasses.replace(pack, skip=render_module._frozen(np.zeros_like(pack.skip)))
    which = np.zeros(len(poses), dtype=np.int64)
    a = render_module._launch(pack, which, poses, CAM)
    b = render_module._launch(plain, which, poses, CAM)
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.depth.tobytes() == b.depth.tobytes()


def test_rendering_is_bounded_everywhere_even_inside_obstacles():
    rng = np.random.default_rng(3)
    for sid in ("seen-0000", "unseen-0001"):
        scene = load_scene(sid)
        width, height = scene.extent_m
        poses = np.column_stack([rng.uniform(-1, width + 1, 64), rng.uniform(-1, height + 1, 64),
                                 rng.uniform(-10, 10, 64)])
        poses[0, :2] = (0.02, 0.02)  # inside the outer wall
        poses[1, :2] = scene.landmarks[0].centre  # inside furniture
        out = Renderer(scene, CAM).render(poses)
        assert np.all(np.isfinite(out.depth)) and out.depth.min() > 0
        assert out.depth.max() <= math.hypot(width, height) * 2
    with pytest.raises(UserError):
        Renderer(scene, CAM).render([[np.nan, 1.0, 0.0]])
    with pytest.raises(UserError):
        Renderer(scene, CAM).render(np.zeros((2, 2)))


# ----------------------------------------------------------------------------- textures

def test_texture_bank_is_deterministic_and_rich():
    bank = textures.texture_bank()
    assert len(bank.names) == len(set(bank.names))
    for t, name in enumerate(bank.names):
        img = bank.level(t, 0).astype(np.float64)
        assert img.std() > 25, name
        assert np.abs(np.diff(img, axis=1)).mean() + np.abs(np.diff(img, axis=0)).mean() > 10, name
        # detail survives down to the level sampled a few metres away at 64x128 (8 cm texels)
        assert bank.level(t, 3).astype(np.float64).std() > 8, name


@pytest.mark.parametrize("wall,floor", [(0, 0), (1, 1), (2, 2), (3, 3)])
def test_rendered_walls_and_floors_are_textured(wall, floor):
    scene = _room(wall, floor, cabinet=False)
    cam = Camera(64, 128, hfov_deg=100.0)
    out = Renderer(scene, cam).render([[5.0, 2.1, math.pi], [1.0, 2.1, 0.0]])
    wall_px = _grey(out.rgb[0])[4:26, :].astype(np.float64)  # the west wall at 4.9 m, above the horizon
    floor_px = _grey(out.rgb[1])[54:, 20:108].astype(np.float64)  # the floor 2.2-3.5 m ahead
    for name, img in (("wall", wall_px), ("floor", floor_px)):
        energy = np.abs(np.diff(img, axis=1)).mean() + np.abs(np.diff(img, axis=0)).mean()
        local = cv2.blur(img, (5, 5))
        local_std = np.sqrt(np.maximum(cv2.blur(img * img, (5, 5)) - local * local, 0)).mean()
        assert energy > 5.0 and local_std > 4.0, (name, wall, floor, energy, local_std)


def test_optical_flow_recovers_a_camera_turn():
    """DIS flow on 64x128 grey renders sees the ~f * dyaw shift a small left turn causes."""
    scene = load_scene("seen-0001")
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dyaw = math.radians(2.0)
    for x, y, yaw in [(4.0, 3.0, 0.5), (5.0, 4.0, -1.0)]:
        out = Renderer(scene, CAM).render([[x, y, yaw], [x, y, yaw + dyaw]])
        flow = dis.calc(_grey(out.rgb[0]), _grey(out.rgb[1]), None)
        u = np.arange(44, 84) - CAM.intrinsics()[0, 2]
        f = CAM.focal
        expected = f * np.tan(np.arctan(u / f) + dyaw) - u  # turning left moves the scene right
        measured = np.median(flow[8:56, 44:84, 0])
        assert measured == pytest.approx(expected.mean(), abs=0.6)
        assert abs(np.median(flow[8:56, 44:84, 1])) < 0.3


# ----------------------------------------------------------------------------- top-down map

def test_draw_map_shows_route_goal_and_agent():
    scene = load_scene("seen-0002")
    route = np.array([[2.0, 2.0], [4.0, 3.0], [6.0, 5.0]])
    img = draw_map(scene, route=route, trajectory=np.column_stack([route, np.zeros(3)]), start=(2.0, 2.0, 0.0),
                   goal=(6.0, 5.0), goal_radius=3.0, scale=2, agent=(4.0, 3.0, 0.5), hfov_deg=70.0)
    rows, cols = scene.shape
    assert img.shape == (rows * 2, cols * 2, 3) and img.dtype == np.uint8
    gx, gy = 6.0 / RES * 2, (rows - 5.0 / RES) * 2  # north-up: +y is up
    assert tuple(img[int(gy), int(gx)]) == (210, 30, 50)  # the goal star
    plain = draw_map(scene, scale=2, labels=False)
    assert (np.abs(img.astype(int) - plain.astype(int)).sum(-1) > 0).mean() > 0.01
    with pytest.raises(UserError):
        draw_map(scene, route=np.zeros(5))


# ----------------------------------------------------------------------------- CLI

def _main(argv, monkeypatch, capsys):
    from wnm3d_cli import cli

    monkeypatch.setattr(sys, "argv", ["wnm3d", *argv])
    code = 0
    try:
        cli.main()
    except SystemExit as exc:
        code = exc.code or 0
    return code, capsys.readouterr()


def test_cli_render_writes_pngs(tmp_path, monkeypatch, capsys):
    out = tmp_path / "view.png"
    code, _ = _main(["render", "--scene", "seen-0002", "--x", "3", "--y", "2.5", "--yaw", "20deg",
                     "--resolution", "64x128", "--depth", "--out", str(out)], monkeypatch, capsys)
    assert code == 0
    assert np.asarray(Image.open(out)).shape == (64, 128, 3)
    assert np.asarray(Image.open(tmp_path / "view_depth.png")).shape == (64, 128, 3)
    code, _ = _main(["render", "--map", "--scene", "seen-0002", "--x", "3", "--y", "2.5", "--yaw", "0.3",
                     "--scale", "1", "--out", str(tmp_path / "map.png")], monkeypatch, capsys)
    assert code == 0
    assert np.asarray(Image.open(tmp_path / "map.png")).shape[:2] == load_scene("seen-0002").shape


@pytest.mark.parametrize("args,needle", [
    (["--scene", "seen-9999", "--x", "3", "--y", "2.5"], "unknown scene"),
    (["--scene", "seen-0002", "--x", "0.02", "--y", "0.02"], "obstacle"),
    (["--scene", "seen-0002", "--x", "-3", "--y", "2.5"], "outside"),
    (["--scene", "seen-0002", "--x", "3", "--y", "2.5", "--resolution", "64by128"], "resolution"),
    (["--scene", "seen-0002", "--x", "3", "--y", "2.5", "--yaw", "north"], "--yaw"),
    (["--scene", "seen-0002"], "pose"),
])
def test_cli_render_errors_exit_2(tmp_path, monkeypatch, capsys, args, needle):
    code, captured = _main(["render", *args, "--out", str(tmp_path / "x.png")], monkeypatch, capsys)
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0]
    assert not (tmp_path / "x.png").exists()


def test_cli_bench_render_prints_one_json_line():
    from wnm3d_cli.cli import app

    result = CliRunner().invoke(app, ["bench", "render", "--resolution", "16x32", "--batch", "4",
                                      "--repeats", "1", "--scenes", "2", "--json"])
    assert result.exit_code == 0, result.output
    line = [ln for ln in result.stdout.splitlines() if ln.strip()]
    assert len(line) == 1
    data = json.loads(line[0])
    assert data["fps"] > 0 and data["resolution"] == "16x32" and data["batch"] == 4 and data["threads"] >= 1


def test_kernel_compiles_once_for_every_kind_of_call(room):
    from wnm3d_cli.sim import render as render_module

    frozen = np.array([[2.0, 2.1, 0.0]])
    frozen.setflags(write=False)
    Renderer(room, CAM).render(frozen)
    render_many([(room, [[2.0, 2.1, 0.0]]), (load_scene("seen-0000"), [[3.0, 3.0, 0.0]])], Camera(8, 16))
    assert len(render_module._render_jobs.signatures) == 1, render_module._render_jobs.signatures
