"""Truncated colour images are refused, in every reader, before OpenCV
decodes them into frames with a grey band."""

import shutil

import cv2
import numpy as np
import pytest

from perfception.errors import InputError
from perfception.geometry.readers import open_scene
from perfception.geometry.readers.image_file import decode_image, image_problem
from perfception.geometry.synthetic import RoomConfig, make_room, room_trajectory
from perfception.geometry.synthetic.export import write_scannet_export


def photo(seed=0, size=(96, 128)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, (*size, 3), dtype=np.uint8), (7, 7), 2)
    return img


def encode(img, ext, *params) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize(
    "params",
    [(), (cv2.IMWRITE_JPEG_PROGRESSIVE, 1), (cv2.IMWRITE_JPEG_RST_INTERVAL, 4)],
    ids=["baseline", "progressive", "restarts"],
)
def test_every_cut_of_a_jpeg_is_truncated_and_the_whole_file_is_not(params, tmp_path):
    data = encode(photo(), ".jpg", *params)
    assert image_problem(data) is None
    for cut in range(4, len(data) - 1, max(1, len(data) // 97)):
        assert "truncated" in image_problem(data[:cut]), cut
    # What the check is for: cv2.imread decodes a file cut at 70 % without an
    # error (it prints "Premature end of JPEG file" and fills the rest grey).
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: int(0.7 * len(data))])
    assert cv2.imread(str(cut), cv2.IMREAD_UNCHANGED) is not None


def test_an_end_marker_inside_a_thumbnail_does_not_make_a_cut_file_complete():
    thumb = encode(photo(1, (16, 16)), ".jpg")  # ends in FFD9, inside an APP1 segment
    main = encode(photo(2), ".jpg")
    app1 = b"\xff\xe1" + (len(thumb) + 2).to_bytes(2, "big") + thumb
    data = main[:2] + app1 + main[2:]
    assert image_problem(data) is None and cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None
    assert "truncated" in image_problem(data[: len(app1) + 400])


def test_png_cuts_and_other_formats():
    data = encode(photo(), ".png")
    assert image_problem(data) is None
    for cut in (20, len(data) // 2, len(data) - 5):
        assert "truncated" in image_problem(data[:cut])
    assert image_problem(encode(photo(), ".bmp")) is None  # left to the decoder
    with pytest.raises(InputError, match=r"x\.jpg.*truncated"):
        decode_image(encode(photo(), ".jpg")[:500], cv2.IMREAD_COLOR, "x.jpg", "colour image")


@pytest.fixture(scope="module")
def scannet_jpg(tmp_path_factory):
    world = make_room(RoomConfig(seed=5, furniture=3, spacing=0.08))
    cams = room_trajectory(world, 3, 48, 36, seed=5)
    return write_scannet_export(tmp_path_factory.mktemp("jpg") / "scan", world, cams, color_ext=".jpg", supersample=1)


def test_a_scan_with_a_cut_colour_jpeg_names_the_file(scannet_jpg, tmp_path):
    copy = tmp_path / "scan"
    shutil.copytree(scannet_jpg, copy)
    p = copy / "color" / "1.jpg"
    p.write_bytes(p.read_bytes()[: int(0.6 * p.stat().st_size)])
    scene = open_scene(copy)
    assert scene[0].color.shape == (36, 48, 3)
    with pytest.raises(InputError, match=r"1\.jpg.*truncated"):
        scene[1]


def test_nerf_and_co3d_readers_refuse_a_cut_image(object_scene, tmp_path):
    copy = tmp_path / "nerf"
    shutil.copytree(object_scene, copy)
    scene = open_scene(copy)
    p = scene.records[2].files.color
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(InputError, match=p.name):
        open_scene(copy)[2]
