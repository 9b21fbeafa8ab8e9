import json

from tests.conftest import KITCHEN, LABELFUSION, needs_kitchen, run_app


def test_json_summary_of_a_generated_room(room_scene):
    out = run_app("scene_info.py", room_scene, "--json", check=True)
    info = json.loads(out.stdout)
    assert info["format"] == "scannet" and info["num_frames"] == 24
    assert (info["width"], info["height"]) == (96, 72) and info["has_depth"]
    assert set(info["intrinsics"]) >= {"fx", "fy", "cx", "cy"}
    assert info["skipped"] == {} and 1.0 < info["depth"]["median_m"] < 3.0
    assert "OpenCV" in info["pose_convention"]


@needs_kitchen
def test_text_summary_of_the_kitchen():
    out = run_app("scene_info.py", KITCHEN, check=True)
    assert "7scenes" in out.stdout and "640x480" in out.stdout and "fx 585.000" in out.stdout


def test_wrong_depth_encoding_exits_with_a_message():
    out = run_app("scene_info.py", LABELFUSION)
    assert out.returncode == 2
    assert out.stderr.startswith("error: ") and "frame-000000.depth.png" in out.stderr and "sun3d" in out.stderr
    good = run_app("scene_info.py", LABELFUSION, "--depth-encoding", "sun3d", "--json", check=True)
    assert json.loads(good.stdout)["num_frames"] == 15
