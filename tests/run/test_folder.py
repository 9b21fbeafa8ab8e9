"""Output folders: ours (the marker) or refused, never an input, replaced whole."""

import os

import pytest

from perfception.errors import InputError
from perfception.run.folder import (
    MARKER,
    atomic_folder,
    check_apart,
    claim,
    claim_file,
    marker_program,
    stale_temporaries,
    stamp,
)


def test_a_new_or_empty_folder_is_claimed_with_the_marker_first(tmp_path):
    out = claim(tmp_path / "a" / "b", "fit")
    assert out == (tmp_path / "a" / "b").resolve() and marker_program(out) == "fit"
    (tmp_path / "empty").mkdir()
    assert marker_program(claim(tmp_path / "empty", "render")) == "render"
    assert claim(out, "fit") == out  # ours: reused


def test_a_folder_of_someone_elses_files_or_another_programs_is_refused(tmp_path):
    user = tmp_path / "thesis"
    user.mkdir()
    (user / "chapter.tex").write_text("mine")
    with pytest.raises(InputError, match="holds files that perfception did not write"):
        claim(user, "fit")
    capture = claim(tmp_path / "capture", "make-synthetic")
    with pytest.raises(InputError, match="holds the output of perfception make-synthetic, which render may not"):
        claim(capture, "render")
    with pytest.raises(InputError, match="is a file, not a folder"):
        claim(user / "chapter.tex", "fit")
    assert (user / "chapter.tex").read_text() == "mine" and not (user / MARKER).exists()


def test_an_output_is_never_the_input_inside_it_or_holding_it(tmp_path):
    cap = tmp_path / "cap"
    cap.mkdir()
    for out, what in ((cap, "is the input"), (cap / "x", "inside the input"), (tmp_path, "holds the input")):
        with pytest.raises(InputError, match=what):
            check_apart(out, [cap])
    check_apart(tmp_path / "elsewhere", [cap, None])
    link = tmp_path / "link"
    link.symlink_to(cap)
    with pytest.raises(InputError, match="is the input"):  # the same folder by another name
        check_apart(link, [cap])


def test_a_symlinked_output_is_written_where_it_points(tmp_path):
    target = tmp_path / "real"
    target.mkdir()
    (tmp_path / "link").symlink_to(target)
    with atomic_folder(tmp_path / "link", "make-synthetic") as tmp:
        (tmp / "x.txt").write_text("new")
    assert (tmp_path / "link").is_symlink() and (target / "x.txt").read_text() == "new"


def test_a_replaced_folder_is_complete_or_as_it_was(tmp_path):
    with atomic_folder(tmp_path / "out", "init-from-depth") as tmp:
        (tmp / "grid.npz").write_text("first")
    with pytest.raises(RuntimeError), atomic_folder(tmp_path / "out", "init-from-depth") as tmp:
        (tmp / "grid.npz").write_text("second")
        raise RuntimeError("killed half way")
    assert (tmp_path / "out" / "grid.npz").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_the_current_folder_is_never_replaced_whole(tmp_path):
    out = claim(tmp_path / "here", "make-synthetic")
    cwd = os.getcwd()
    os.chdir(out)
    try:
        with pytest.raises(InputError, match="is the current folder"), atomic_folder(".", "make-synthetic"):
            pass
    finally:
        os.chdir(cwd)


def test_stale_temporaries_are_matched_exactly(tmp_path):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    mine = claim(scenes / ".chair.ab12cd34.tmp", "build-dataset")
    old = claim(scenes / ".chair.zz99yy88.old", "build-dataset")
    other = claim(scenes / ".chair.2.ab12cd34.tmp", "build-dataset")  # scene chair.2's
    unmarked = scenes / ".chair.qq11ww22.tmp"
    unmarked.mkdir()  # not ours: never touched
    assert sorted(stale_temporaries(scenes / "chair")) == sorted([mine, old])
    assert stale_temporaries(scenes / "chair.2") == [other]


def test_an_output_file_replaces_only_a_file_of_ours(tmp_path):
    mine = tmp_path / "m.json"
    mine.write_text('{"perfception": {"version": "0"}}')
    assert claim_file(mine) == mine.resolve()
    theirs = tmp_path / "notes.json"
    theirs.write_text("{}")
    with pytest.raises(InputError, match="that perfception did not write"):
        claim_file(theirs)
    run = claim(tmp_path / "run", "segment train")
    (run / "metrics.json").write_text("{}")  # an old, unstamped file inside a folder of ours
    assert claim_file(run / "metrics.json")
    with pytest.raises(InputError, match="is the input"):
        claim_file(tmp_path / "in.npz", [tmp_path / "in.npz"])
    assert stamp({"a": 1}, "classify eval")["perfception"]["program"] == "classify eval"
