"""The simulated RGB-D camera, its scene, the SIFT front end and the on-disk frames."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from clients.camera.frames import (
    CameraFormatError,
    iter_frames,
    load_camera,
    write_frames,
)
from clients.camera.frontend import Features, extract
from clients.camera.live import LiveCamera, camera_rng, frame_period
from clients.camera.render import CameraModel, Lighting, depth_sigma, render
from clients.camera.scene import Rect, Scene, driven_path, make_scene
from clients.robot import _camera_from_args, _Outlet, add_robot_arguments
from clients.sim import cli as sim_cli
from clients.sim.config import SimConfig
from clients.sim.live import LiveRobot
from clients.sim.trajectory import drive
from server.protocol.keys import Keys
from server.protocol.messages import VisualFeatures, decode, encode, visual_arrays

CAMERA = CameraModel()
EXACT = CameraModel(depth_noise=False, rgb_noise_sigma=0.0)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene(0)


@pytest.fixture(scope="module")
def bare() -> Scene:
    """Walls and posters only."""
    return make_scene(1, n_objects=0, min_visible=0)


def to_world(pose: tuple[float, float, float], points: np.ndarray) -> np.ndarray:
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    return np.column_stack(
        [
            x + c * points[:, 0] - s * points[:, 1],
            y + s * points[:, 0] + c * points[:, 1],
            points[:, 2],
        ]
    )


def reference_depth(scene: Scene, camera: CameraModel, pose, u: int, v: int) -> float:
    """Depth along the optical axis of pixel (u, v), by brute force over every surface."""
    x, y, th = pose
    a = -(u - camera.cx) / camera.fx
    b = -(v - camera.cy) / camera.fy
    d = np.array([math.cos(th) - a * math.sin(th), math.sin(th) + a * math.cos(th)])
    best = math.inf
    if b < 0:
        best = camera.mount_height / -b
    elif b > 0:
        best = (scene.height - camera.mount_height) / b
    for face in scene.faces:
        r = face.rect
        p0, e = np.array(r.p0), np.subtract(r.p1, r.p0)
        m = np.array([[d[0], -e[0]], [d[1], -e[1]]])
        if abs(np.linalg.det(m)) < 1e-12 or d @ r.normal[:2] >= 0:
            continue
        s, t = np.linalg.solve(m, p0 - (x, y))
        z = camera.mount_height + b * s
        if s > 0 and 0 <= t <= 1 and r.z0 <= z <= r.z1:
            best = min(best, s)
    return best


# --------------------------------------------------------------------------- scene


def test_scene_is_deterministic_and_seeded(scene: Scene) -> None:
    again = make_scene(0)
    assert [f.rect for f in again.faces] == [f.rect for f in scene.faces]
    assert all(
        np.array_equal(a.texture, b.texture) for a, b in zip(again.faces, scene.faces, strict=False)
    )
    other = make_scene(5)
    assert [f.rect for f in other.faces] != [f.rect for f in scene.faces]


def test_objects_keep_clear_of_the_path_and_inside_the_room(scene: Scene) -> None:
    path = driven_path(scene.room, SimConfig().waypoints)
    objects = scene.objects
    assert len(objects) >= 8
    points = np.column_stack([path, np.full(len(path), 0.5)])
    xmin, ymin, xmax, ymax = scene.room
    for rect in objects:
        assert rect.distance(points).min() >= 0.6 - 1e-9, rect.name
        for cx, cy, _ in rect.corners:
            assert xmin < cx < xmax and ymin < cy < ymax
    posters = scene.posters
    assert len(posters) >= 12
    assert min(p.z0 for p in posters) < 0.8 and max(p.z1 for p in posters) > 2.0  # various heights


def test_textured_surfaces_in_view_all_along_the_loop(scene: Scene) -> None:
    poses, _ = drive(SimConfig(n_steps=950), np.random.default_rng(0))
    rng = np.random.default_rng(2)
    counts = []
    for pose in poses[::95]:
        rgb, depth = render(scene, pose, rng)
        counts.append(len(extract(rgb, depth, CAMERA)))
    assert min(counts) >= 40, counts


# --------------------------------------------------------------------------- render


def test_frame_shapes_types_and_determinism(scene: Scene) -> None:
    pose = (2.5, 2.5, 0.0)
    rgb, depth = render(scene, pose, np.random.default_rng(7))
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    rgb2, depth2 = render(scene, pose, np.random.default_rng(7))
    assert np.array_equal(rgb, rgb2) and np.array_equal(depth, depth2)
    rgb3, depth3 = render(scene, pose, np.random.default_rng(8))
    assert not np.array_equal(rgb, rgb3) and not np.array_equal(depth, depth3)
    valid = depth[depth > 0]
    assert valid.min() >= 0.3 - 0.05 and valid.max() <= 6.0 + 0.2


def test_wall_head_on_depth_and_range_limits(bare: Scene) -> None:
    pose = (13.0, 6.0, 0.0)  # 3 m from the wall x = 16, facing it
    _, depth = render(bare, pose, np.random.default_rng(0), camera=EXACT)
    assert depth[239, 319] == pytest.approx(3.0, abs=1e-4)
    assert depth[240, 320] == pytest.approx(3.0, abs=1e-4)
    # a plane facing the camera, down to the row where the floor is nearer (v = 292.8)
    assert np.allclose(depth[0:292, 200:440], 3.0, atol=1e-4)
    assert depth[294, 319] < 3.0
    far = (9.0, 6.0, 0.0)  # 7 m from that wall: beyond the range
    _, depth = render(bare, far, np.random.default_rng(0), camera=EXACT)
    assert depth[239, 319] == 0.0
    # the floor is seen at depth h * fy / (v - cy); rows whose floor is nearer than 6 m
    for v in (300, 400, 479):
        expected = EXACT.mount_height * EXACT.fy / (v - EXACT.cy)
        assert depth[v, 319] == pytest.approx(expected, rel=1e-5)
    assert depth[250, 319] == 0.0  # floor there is 15 m away
    # the ceiling, 2.5 m above the camera
    assert depth[10, 319] == pytest.approx(2.5 * EXACT.fy / (EXACT.cy - 10), rel=1e-5)


def test_depth_matches_a_brute_force_ray_tracer(scene: Scene) -> None:
    rng = np.random.default_rng(11)
    for pose in [(2.5, 2.5, 0.0), (13.5, 9.5, -2.5), (8.0, 6.0, 2.6), (10.0, 2.5, 0.3)]:
        _, depth = render(scene, pose, rng, camera=EXACT)
        for u, v in zip(rng.integers(0, 640, 150), rng.integers(0, 480, 150), strict=True):
            ref = reference_depth(scene, EXACT, pose, int(u), int(v))
            expected = ref if 0.3 <= ref <= 6.0 else 0.0
            # edges of faces may differ by one pixel: compare to the 3x3 neighbourhood
            near = depth[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
            assert np.isclose(near, expected, rtol=1e-3, atol=1e-3).any(), (pose, u, v, ref)


def test_depth_noise_follows_the_kinect_model(bare: Scene) -> None:
    pose = (13.0, 6.0, 0.0)
    samples = np.stack(
        [render(bare, pose, np.random.default_rng(s))[1][200:280, 280:360] for s in range(4)]
    )
    sigma = float((samples - 3.0).std())
    assert sigma == pytest.approx(float(depth_sigma(3.0)), rel=0.1)
    assert abs(float(samples.mean()) - 3.0) < 0.002


def test_rgb_sensor_noise_level(bare: Scene) -> None:
    pose = (13.0, 6.0, 0.0)
    a = render(bare, pose, np.random.default_rng(0))[0].astype(float)
    b = render(bare, pose, np.random.default_rng(1))[0].astype(float)
    diff = (a - b)[100:380, 100:540]
    assert float(diff.std()) / math.sqrt(2) == pytest.approx(CAMERA.rgb_noise_sigma, rel=0.15)


def test_dark_region_dims_only_surfaces_inside_it(bare: Scene) -> None:
    pose = (13.0, 6.0, 0.0)
    lit, _ = render(bare, pose, np.random.default_rng(0), camera=EXACT)
    # dark strip on the wall x = 16 for y >= 6 (left half of the image)
    lighting = Lighting.dark([(15.0, 6.0, 16.5, 12.0, 0.1)])
    dim, _ = render(bare, pose, np.random.default_rng(0), lighting, camera=EXACT)
    left, right = slice(100, 300), slice(340, 540)
    rows = slice(100, 300)
    ratio = dim[rows, left].astype(float).mean() / lit[rows, left].astype(float).mean()
    assert ratio == pytest.approx(0.1, abs=0.02)
    assert np.array_equal(dim[rows, right], lit[rows, right])


def test_lighting_validation() -> None:
    with pytest.raises(ValueError, match="gain"):
        Lighting.dark([(0, 0, 1, 1, 1.5)])
    with pytest.raises(ValueError, match="xmin < xmax"):
        Lighting.dark([(2, 0, 1, 1)])
    with pytest.raises(ValueError):
        Lighting.dark([(0, 0, 1)])
    assert Lighting.dark([(0, 0, 1, 1)]).dark_regions == ((0.0, 0.0, 1.0, 1.0, 0.08),)


# --------------------------------------------------------------------------- front end


def unoccluded_poster(scene: Scene, distance: float) -> tuple[Rect, tuple[float, float, float]]:
    """A poster and a pose ``distance`` m in front of its centre, facing it, from which the
    poster's centre is not hidden."""
    for poster in scene.posters:
        c, n = poster.center, poster.normal
        x, y = c[0] + n[0] * distance, c[1] + n[1] * distance
        pose = (float(x), float(y), float(math.atan2(-n[1], -n[0])))
        pixel, _ = EXACT.project(np.array([[distance, 0.0, c[2]]]))
        u, v = (round(p) for p in pixel[0])
        if not 0 <= v < EXACT.height or poster.length < 0.6:
            continue
        if reference_depth(scene, EXACT, pose, u, v) == pytest.approx(distance, abs=1e-3):
            return poster, pose
    raise AssertionError("no unoccluded poster")


def test_poster_keypoints_back_project_onto_the_poster(scene: Scene) -> None:
    poster, pose = unoccluded_poster(scene, 2.0)
    rgb, depth = render(scene, pose, np.random.default_rng(3))
    features = extract(rgb, depth, CAMERA, max_features=500)
    world = to_world(pose, features.points)
    loc = poster.local(world)
    # features whose pixel is well inside the poster's image
    corners = to_robot(pose, poster.corners)
    pix, _ = CAMERA.project(corners)
    umin, vmin = pix.min(axis=0) + 4
    umax, vmax = pix.max(axis=0) - 4
    inside = (
        (features.pixels[:, 0] > umin)
        & (features.pixels[:, 0] < umax)
        & (features.pixels[:, 1] > vmin)
        & (features.pixels[:, 1] < vmax)
    )
    assert inside.sum() >= 5
    on = loc[inside]
    assert np.abs(on[:, 2]).max() < 0.03  # on the poster's plane
    assert (on[:, 0] > -0.03).all() and (on[:, 0] < poster.length + 0.03).all()
    assert (on[:, 1] > poster.z0 - 0.03).all() and (on[:, 1] < poster.z1 + 0.03).all()


def to_robot(pose: tuple[float, float, float], world: np.ndarray) -> np.ndarray:
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    dx, dy = world[:, 0] - x, world[:, 1] - y
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, world[:, 2]])


def test_every_feature_lies_on_a_scene_surface(scene: Scene) -> None:
    pose = (13.5, 9.5, -2.5)
    rgb, depth = render(scene, pose, np.random.default_rng(4))
    features = extract(rgb, depth, CAMERA)
    assert len(features) > 50
    world = to_world(pose, features.points)
    distances = np.min([f.rect.distance(world) for f in scene.faces], axis=0)
    on_floor_or_ceiling = (np.abs(world[:, 2]) < 0.1) | (np.abs(world[:, 2] - scene.height) < 0.1)
    # within ~4 sigma of the depth noise (plus the pixel's footprint)
    tolerance = 4 * depth_sigma(features.points[:, 0]) + 0.02
    assert ((distances < tolerance) | on_floor_or_ceiling).mean() > 0.97


def test_feature_layout_and_cap(scene: Scene) -> None:
    pose = (2.5, 2.5, 0.0)
    rgb, depth = render(scene, pose, np.random.default_rng(5))
    many = extract(rgb, depth, CAMERA, max_features=1000)
    few = extract(rgb, depth, CAMERA, max_features=40)
    assert len(few) == 40 < len(many)
    assert few.points.shape == (40, 3) and few.points.dtype == np.float64
    assert few.descriptors.shape == (40, 128) and few.descriptors.dtype == np.float32
    assert few.pixels.shape == (40, 2) and few.responses.shape == (40,)
    assert (few.points[:, 0] <= 6.0 + 0.2).all() and (few.points[:, 0] >= 0.3 - 0.05).all()
    assert (np.abs(few.bearing) <= math.radians(45.5)).all()
    assert np.allclose(few.range * np.cos(few.bearing), few.points[:, 0])
    # the pixels re-project to the points
    pixels, z = CAMERA.project(few.points)
    assert np.allclose(pixels, few.pixels, atol=1e-3) and np.allclose(z, few.points[:, 0])
    # spread: the cap keeps features from many grid cells, not only the strongest corner
    cells = {(int(u // 80), int(v // 80)) for u, v in few.pixels}
    assert len(cells) >= 15
    # one feature per location
    assert len({(round(float(u), 1), round(float(v), 1)) for u, v in many.pixels}) == len(many)
    d8 = few.descriptors_uint8()
    assert d8.dtype == np.uint8 and np.array_equal(d8.astype(np.float32), few.descriptors)


def test_black_image_and_missing_depth_give_no_features(scene: Scene) -> None:
    black = np.zeros((480, 640, 3), np.uint8)
    features = extract(black, np.ones((480, 640), np.float32), CAMERA)
    assert isinstance(features, Features) and len(features) == 0
    assert features.points.shape == (0, 3) and features.descriptors.shape == (0, 128)
    rgb, _ = render(scene, (2.5, 2.5, 0.0), np.random.default_rng(0))
    assert len(extract(rgb, np.zeros((480, 640), np.float32), CAMERA)) == 0
    assert len(extract(rgb, np.ones((480, 640), np.float32), CAMERA, max_features=0)) == 0
    with pytest.raises(ValueError, match="rgb must be"):
        extract(black[:, :, 0], np.ones((480, 640), np.float32), CAMERA)


def test_dark_region_yields_far_fewer_features(scene: Scene) -> None:
    dark = Lighting.dark([(0.0, 0.0, 16.0, 12.0)])
    for pose in [(2.5, 2.5, 0.0), (13.5, 9.5, -2.5)]:
        lit = extract(*render(scene, pose, np.random.default_rng(6)), CAMERA)
        dim = extract(*render(scene, pose, np.random.default_rng(6), dark), CAMERA)
        assert len(lit) >= 80
        assert len(dim) <= 0.1 * len(lit)


# --------------------------------------------------------------------------- frames on disk


def test_frames_round_trip(tmp_path: Path, scene: Scene) -> None:
    poses = np.array([[2.5, 2.5, 0.0], [3.0, 2.5, 0.1], [3.5, 2.6, 0.2], [4.0, 2.7, 0.3]])
    lighting = Lighting.dark([(4.0, 0.0, 9.0, 5.0, 0.2)])
    n = write_frames(
        tmp_path,
        poses,
        scene=scene,
        scene_seed=0,
        camera=CAMERA,
        lighting=lighting,
        frame_every=2,
        rng=np.random.default_rng(9),
    )
    assert n == 2
    camera, meta = load_camera(tmp_path)
    assert camera == CAMERA
    assert meta["frame_every"] == 2 and meta["dark_regions"] == [[4.0, 0.0, 9.0, 5.0, 0.2]]
    assert meta["fx"] == pytest.approx(320.0) and meta["cx"] == 319.5
    rng = np.random.default_rng(9)
    frames = list(iter_frames(tmp_path))
    assert [s for s, _, _ in frames] == [0, 2]
    for (step, rgb, depth), pose in zip(frames, poses[::2], strict=True):
        rgb0, depth0 = render(scene, pose, rng, lighting)
        assert np.array_equal(rgb, rgb0), step
        assert np.abs(depth - depth0).max() <= 0.0005 + 1e-6
        assert ((depth > 0) == (depth0 > 0.0005)).mean() > 0.999


def test_simulate_cli_writes_camera_frames(tmp_path: Path) -> None:
    out = tmp_path / "scn"
    code = sim_cli.main(
        [str(out), "--steps", "11", "--camera", "--frame-every", "5", "--dark-region", "0,0,4,4"]
    )
    assert code == 0
    assert sorted(p.name for p in (out / "camera" / "rgb").iterdir()) == [
        "000000.png",
        "000005.png",
        "000010.png",
    ]
    _, meta = load_camera(out)
    assert meta["dark_regions"] == [[0.0, 0.0, 4.0, 4.0, 0.08]] and meta["n_frames"] == 3
    assert (out / "scenario.json").exists()
    # overwriting without --camera removes the stale frames
    assert sim_cli.main([str(out), "--steps", "11", "--force"]) == 0
    assert not (out / "camera").exists()
    assert sim_cli.main([str(out), "--steps", "11", "--force", "--dark-region", "0,0,1,1"]) == 2
    assert sim_cli.main([str(out), "--force", "--camera", "--dark-region", "0,0,1"]) == 2


@pytest.fixture()
def written(tmp_path: Path, scene: Scene) -> Path:
    write_frames(
        tmp_path,
        np.array([[2.5, 2.5, 0.0], [3.0, 2.5, 0.0]]),
        scene=scene,
        scene_seed=0,
        camera=CAMERA,
        lighting=Lighting(),
        frame_every=1,
        rng=np.random.default_rng(0),
    )
    return tmp_path


def _edit_json(root: Path, **changes: object) -> Path:
    path = root / "camera" / "camera.json"
    meta = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            del meta[key]
        else:
            meta[key] = value
    path.write_text(json.dumps(meta))
    return path


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"format": "beaconloc.camera/9"}, "format must be"),
        ({"fx": None}, "missing key 'fx'"),
        ({"width": "640"}, "'width' must be an integer"),
        ({"fx": 500.0}, "fx = 500.0 disagrees"),
        ({"min_range": 7.0}, "min_range < max_range"),
        ({"dark_regions": [[0, 0, 1]]}, "dark_regions must be"),
        ({"n_frames": 5}, "n_frames = 5 but 2 frames found"),
    ],
)
def test_malformed_camera_json_is_rejected(
    written: Path, changes: dict[str, object], reason: str
) -> None:
    path = _edit_json(written, **changes)
    with pytest.raises(CameraFormatError, match=reason) as info:
        list(iter_frames(written))
    assert info.value.file == str(path) and str(path) in str(info.value)


def test_bad_files_are_rejected_with_file_and_reason(written: Path) -> None:
    cam = written / "camera"
    (cam / "camera.json").write_text("{not json")
    with pytest.raises(CameraFormatError, match=r"camera\.json: not JSON"):
        load_camera(written)
    (cam / "camera.json").unlink()
    with pytest.raises(CameraFormatError, match=r"camera\.json: missing"):
        load_camera(written)


def test_bad_frame_files_are_rejected(written: Path) -> None:
    cam = written / "camera"
    depth1 = cam / "depth" / "000001.png"
    cv2.imwrite(str(depth1), np.zeros((480, 640), np.uint8))  # 8-bit depth
    with pytest.raises(CameraFormatError, match=r"000001\.png: must be a 16-bit") as info:
        list(iter_frames(written))
    assert info.value.file == str(depth1)
    depth1.unlink()
    with pytest.raises(CameraFormatError, match=r"depth/000001.png: missing \(the rgb frame"):
        list(iter_frames(written))
    depth1.write_bytes(b"not a png")
    with pytest.raises(CameraFormatError, match="not a readable image"):
        list(iter_frames(written))
    (cam / "rgb" / "frame.png").write_bytes(b"")
    with pytest.raises(CameraFormatError, match="6-digit"):
        list(iter_frames(written))


# --------------------------------------------------------------------------- live robots


def test_live_robot_with_camera_takes_frames_on_its_steps(scene: Scene) -> None:
    config = SimConfig()
    camera = LiveCamera(scene, camera_rng(3), frame_every=5, phase=2)
    robot = LiveRobot(config, 3, camera)
    steps = [robot.step() for _ in range(13)]
    assert [s.k for s in steps if s.features is not None] == [2, 7, 12]
    # the same model as the offline frames: render + extract from the camera stream
    rng = camera_rng(3)
    for s in steps:
        if s.features is None:
            continue
        expected = extract(*render(scene, s.true_pose, rng), CAMERA)
        assert np.array_equal(s.features.points, expected.points)
        assert np.array_equal(s.features.descriptors, expected.descriptors)
        assert len(s.features) > 50
    plain = LiveRobot(config, 3)
    assert all(plain.step().features is None for _ in range(6))
    assert frame_period(2.0, 0.1) == 5 and frame_period(30.0, 0.1) == 1
    with pytest.raises(ValueError, match="camera rate"):
        frame_period(0.0, 0.1)


class _Recorder:
    def __init__(self) -> None:
        self.sent: list[tuple[str, object]] = []

    def put(self, key: str, message: object) -> None:
        self.sent.append((key, message))


def test_robot_publishes_visual_features_on_the_bus_format(scene: Scene) -> None:
    recorder = _Recorder()
    outlet = _Outlet("r1", Keys("beaconloc"), recorder, camera=True)  # type: ignore[arg-type]
    robot = LiveRobot(SimConfig(), 0, LiveCamera(scene, camera_rng(0), frame_every=2))
    for _ in range(3):
        outlet.publish(robot.step(), 100.0)
    topics = [key.rsplit("/", 1)[1] for key, _ in recorder.sent]
    # no id oracle for a camera robot; features before the beacons of their step
    assert topics[:7] == ["odom", "features", "beacons", "truth", "odom", "beacons", "truth"]
    assert topics.count("features") == 2  # steps 0 and 2
    assert "landmarks" not in topics
    key, message = next((k, m) for k, m in recorder.sent if k.endswith("/features"))
    assert key == "beaconloc/robot/r1/features"
    assert isinstance(message, VisualFeatures)
    decoded = decode(VisualFeatures, encode(message))  # validates sizes and finiteness
    points, descriptors = visual_arrays(decoded)
    assert decoded.robot_id == "r1" and decoded.seq == 0 and decoded.t == 100.0
    assert 50 < len(points) <= 150 and descriptors.shape == (len(points), 128)
    assert descriptors.max() > 0


def test_robot_camera_options() -> None:
    parser = argparse.ArgumentParser()
    add_robot_arguments(parser)
    args = parser.parse_args(["--id", "r1", "--camera", "--dark-region", "0,0,4,4,0.1"])
    cam = _camera_from_args(args)
    assert cam is not None and cam.rate_hz == 2.0 and cam.dark_regions == ((0, 0, 4, 4, 0.1),)
    assert _camera_from_args(parser.parse_args(["--id", "r1"])) is None
    with pytest.raises(ValueError, match="needs --camera"):
        _camera_from_args(parser.parse_args(["--id", "r1", "--dark-region", "0,0,1,1"]))
