"""The numpy files a user hands in: each kind of wrong file gives one plain reason, through the Python
readers and through the command line (one line, exit 2), never numpy's advice to unpickle it."""

from __future__ import annotations

import numpy as np
import pytest

from ttnpb import cli
from ttnpb.array_files import load_array, load_arrays


@pytest.fixture
def wrong_files(tmp_path):
    """One file of each kind a user might hand in by mistake, by the kind's name."""
    archive = tmp_path / "archive.npz"
    np.savez(archive, x=np.arange(4.0), y=np.arange(4.0))
    cut = tmp_path / "cut.npz"
    cut.write_bytes(archive.read_bytes()[:-40])
    text = tmp_path / "text.npy"
    text.write_text("1 2 3\n")
    objects = tmp_path / "objects.npz"
    np.savez(objects, x=np.array([1, None], dtype=object))
    array = tmp_path / "array.npy"
    np.save(array, np.zeros((5, 3)))
    archive_named_npy = tmp_path / "archive.npy"  # what a reader of one array by its suffix is handed
    archive_named_npy.write_bytes(archive.read_bytes())
    return {"archive": archive, "cut": cut, "text": text, "objects": objects, "array": array,
            "archive_named_npy": archive_named_npy}


def test_load_array_gives_the_array_and_names_each_wrong_file(wrong_files):
    assert load_array(wrong_files["array"]).shape == (5, 3)
    with pytest.raises(ValueError, match=r"^an .npz archive, where one .npy array is needed$"):
        load_array(wrong_files["archive"])
    for kind in ("text", "cut"):
        with pytest.raises(ValueError, match=r"^not a numpy .npy or .npz file of numbers$"):
            load_array(wrong_files[kind])
    with pytest.raises(FileNotFoundError):
        load_array(wrong_files["array"].with_name("missing.npy"))


def test_load_arrays_gives_every_array_and_names_each_wrong_file(wrong_files):
    arrays = load_arrays(wrong_files["archive"])
    assert sorted(arrays) == ["x", "y"] and arrays["x"].tolist() == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match=r"^one .npy array, where an .npz archive is needed$"):
        load_arrays(wrong_files["array"])
    with pytest.raises(ValueError, match=r"^not a numpy .npy or .npz file of numbers$"):
        load_arrays(wrong_files["cut"])  # before: zipfile.BadZipFile
    with pytest.raises(ValueError, match=r"one of Python objects \(which is never loaded\)"):
        load_arrays(wrong_files["objects"])


def run_cli(capsys, *argv) -> tuple[int, str]:
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return code, err


@pytest.mark.parametrize(("kind", "reason"), [
    ("archive_named_npy", "an .npz archive, where one .npy array is needed"),
    ("text", "not a numpy .npy or .npz file of numbers"),
])
def test_a_wrong_point_cloud_or_transform_is_one_line(capsys, tmp_path, wrong_files, kind, reason):
    """Before, an .npz archive named .npy ended in a traceback, and a text file in numpy's advice to load
    it unsafely."""
    code, err = run_cli(capsys, "scan", "--points", wrong_files[kind], "--out", tmp_path / "scan")
    assert code == 2 and err == f"ttnpb: error: {wrong_files[kind]}: not a numeric array ({reason})"
    points = tmp_path / "points.npy"
    np.save(points, np.random.default_rng(0).uniform(0, 100, size=(200, 3)))
    code, err = run_cli(capsys, "scan", "--points", points, "--transform", wrong_files[kind],
                        "--out", tmp_path / "scan")
    assert code == 2 and err == (f"ttnpb: error: transform {wrong_files[kind]}: cannot read a 4 x 4 matrix "
                                 f"({reason})")
    assert "pickle" not in err and not (tmp_path / "scan").exists()


@pytest.mark.parametrize(("kind", "reason"), [
    ("array", "one .npy array, where an .npz archive is needed"),
    ("cut", "not a numpy .npy or .npz file of numbers"),
    ("objects", "a damaged array, or one of Python objects (which is never loaded)"),
])
def test_a_wrong_fitted_surface_or_run_log_is_one_line(capsys, tmp_path, wrong_files, kind, reason):
    path = wrong_files[kind]
    code, err = run_cli(capsys, "sim", "--surface", "foam", "--shape", "cylinder", "--follow", path,
                        "--steps", "2", "--out", tmp_path / "sim")
    assert code == 2 and err == f"ttnpb: error: {path}: not a fitted surface from ttnpb scan ({reason})"
    log = path.with_name(f"{kind}_log.npz")  # fit-pb reads a .npz as a run's log
    log.write_bytes(path.read_bytes())
    code, err = run_cli(capsys, "fit-pb", log, "--model", tmp_path / "never_read.pt")
    assert code == 2 and err == f"ttnpb: error: {log}: not a run's log.npz ({reason})"
    assert not (tmp_path / "sim").exists()


def test_an_archive_without_the_fitted_surface_arrays_names_them(capsys, tmp_path, wrong_files):
    code, err = run_cli(capsys, "sim", "--surface", "foam", "--shape", "cylinder", "--follow",
                        wrong_files["archive"], "--steps", "2", "--out", tmp_path / "sim")
    assert code == 2 and err.endswith("not a fitted surface from ttnpb scan (no heights, gradients, "
                                      "points_used array)")


def test_a_wrong_heightfield_file_is_one_line(capsys, tmp_path, wrong_files):
    shape = tmp_path / "field.yaml"
    shape.write_text(f"type: heightfield\nfile: {wrong_files['archive_named_npy']}\nspacing: 2.0\n")
    code, err = run_cli(capsys, "sim", "--surface", "foam", "--shape", shape, "--steps", "2",
                        "--out", tmp_path / "sim")
    assert code == 2 and err.endswith("is not a numeric array (an .npz archive, where one .npy array is "
                                      "needed)")
