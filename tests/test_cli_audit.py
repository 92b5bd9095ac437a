"""The ``ipicl`` command as a new user meets it: what it says it wrote, what it refuses up front."""

import json
import logging

import numpy as np
import pytest

from ipicl.cli import main
from ipicl.frames_io import FrameWarning, read_frame
from ipicl.io import write_table
from ipicl.pipeline import run_frames
from test_pipeline import SYSTEM, make_frames

FAST = ["--no-polish", "--ensemble", "0", "--sweeps", "1"]


@pytest.fixture(scope="module")
def one_frame(tmp_path_factory):
    return make_frames(tmp_path_factory.mktemp("one"), 1, "tif")


@pytest.fixture
def particles_csv(tmp_path):
    path = tmp_path / "p.csv"
    write_table(path, {"x": [0.0], "y": [0.0], "z": [3e-3], "d": [100e-6]})
    return path


@pytest.mark.parametrize("name", ["x.jpg", "x.bmp", "x"])
def test_render_refuses_an_output_it_cannot_write_as_documented(tmp_path, capsys, particles_csv, name):
    assert main(["render", str(particles_csv), "--shape", "96", "112", "--out", str(tmp_path / name)]) == 1
    err = capsys.readouterr().err
    assert "--out" in err and ".png" in err and ".tif" in err and ".npy" in err
    assert [p.name for p in tmp_path.iterdir()] == ["p.csv"]


def test_render_npy_output_says_what_it_wrote(tmp_path, capsys, particles_csv):
    out = tmp_path / "frame.npy"
    assert main(["render", str(particles_csv), "--shape", "96", "112", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "PNG" not in said and "float64" in said
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.npy", "p.csv"]
    assert np.load(out).shape == (96, 112)


def test_picture_size_too_small_is_refused_before_any_frame(tmp_path, capsys, one_frame):
    paths, _ = one_frame
    out = tmp_path / "out"
    assert main(["fit", str(paths[0]), "--preset", "bubble_tank", "--boxes", str(paths[0].parent / "boxes"),
                 "--picture-size", "0", "--out", str(out), "--workers", "1", *FAST]) == 1
    err = capsys.readouterr().err
    assert "--picture-size" in err and "64" in err
    assert not (out / "frames").exists()


def test_run_frames_refuses_a_picture_size_it_cannot_draw(tmp_path):
    with pytest.raises(ValueError, match="max_side must be an integer >= 64"):
        run_frames([tmp_path / "missing.tif"], SYSTEM, out=tmp_path / "out", workers=1, max_side=10)
    assert not (tmp_path / "out").exists()
    # without pictures the size does not matter
    run_frames([tmp_path / "missing.tif"], SYSTEM, out=tmp_path / "out", workers=1, max_side=10, pictures=False)


def test_summary_names_only_pictures_written(tmp_path, capsys):
    np.save(tmp_path / "blank.npy", np.zeros((64, 64)))  # no PI found: the frame fails, no picture
    assert main(["fit", str(tmp_path / "blank.npy"), "--preset", "bubble_tank", "--out", str(tmp_path / "o"),
                 "--workers", "1", *FAST]) == 1
    assert "pictures/" not in capsys.readouterr().out


def test_tifffile_messages_go_into_the_error_not_to_stderr(tmp_path, capfd):
    bad = tmp_path / "corrupt.tif"
    bad.write_bytes(b"II*\x00" + bytes(range(256)) * 4)
    with pytest.raises(ValueError, match="corrupt.tif.*invalid offset"):
        read_frame(bad)
    assert capfd.readouterr().err == ""
    assert logging.getLogger("tifffile").handlers == []


def _tiff_with_a_bad_tag(path, image):
    """A TIFF that tifffile reads, logging that one of its tags points past the file's end."""
    import struct

    import tifffile

    tifffile.imwrite(path, image, extratags=[(65000, "s", 0, "x" * 40, True)])
    with tifffile.TiffFile(path) as tif:
        at = tif.pages[0].tags[65000].offset + 8
    data = bytearray(path.read_bytes())
    data[at:at + 4] = struct.pack("<I", 10 ** 8)
    path.write_bytes(bytes(data))


def test_tifffile_complaint_about_a_readable_frame_is_a_warning(tmp_path, capfd):
    path = tmp_path / "badtag.tif"
    _tiff_with_a_bad_tag(path, np.full((16, 20), 7, np.uint16))
    with pytest.warns(FrameWarning, match="badtag.tif.*invalid value offset"):
        assert read_frame(path).shape == (16, 20)
    assert capfd.readouterr().err == ""


def test_fit_records_and_reports_the_readers_complaint(tmp_path, capfd):
    path = tmp_path / "blank.tif"
    _tiff_with_a_bad_tag(path, np.zeros((64, 64), np.uint16))  # read, then no PI found
    assert main(["fit", str(path), "--preset", "bubble_tank", "--out", str(tmp_path / "o"), "--workers", "1",
                 "--quiet"]) == 1
    err = capfd.readouterr().err.splitlines()
    assert all(line.startswith("ipicl fit: ") for line in err), err
    assert any("frame blank: read: " in line and "invalid value offset" in line for line in err)
    (rec,) = json.loads((tmp_path / "o" / "run.json").read_text())["frames"]
    assert "invalid value offset" in rec["warnings"][0]


@pytest.mark.parametrize("setting, value, words", [
    ("threshold", 2.0, ["threshold", "[0, 1]"]),
    ("min_radius_px", 1.0, ["min_radius_px", ">= 3"]),
    ("research", "often", ["research", "often"]),
    ("z_range_m", (2e-3,), ["z_range_m"]),
])
def test_bad_detection_setting_fails_before_any_frame(tmp_path, setting, value, words):
    # a missing frame would fail at its read: the run must stop before it gets there
    with pytest.raises(ValueError) as exc:
        run_frames([tmp_path / "missing.tif"], SYSTEM, out=tmp_path / "out", workers=1,
                   detection={setting: value})
    assert all(w in str(exc.value) for w in words), str(exc.value)
    assert not (tmp_path / "out").exists()


def test_cli_bad_detection_option_fails_before_any_frame(tmp_path, capsys, one_frame):
    paths, _ = one_frame
    out = tmp_path / "out"
    assert main(["fit", str(paths[0]), "--preset", "bubble_tank", "--threshold", "2", "--out", str(out),
                 "--workers", "1", *FAST]) == 1
    err = capsys.readouterr().err
    assert "--threshold" in err and "[0, 1]" in err and "skipped bad frame" not in err
    assert not (out / "frames").exists()


def test_detection_may_turn_off_the_glare_partner_rule(tmp_path):
    # the pipeline's own default (True) must not clash with the user's value
    np.save(tmp_path / "blank.npy", np.zeros((64, 64)))
    run = run_frames([tmp_path / "blank.npy"], SYSTEM, workers=1, detection={"glare_partners": False})
    assert "no particle image found" in run.failed[0]["reason"]


def test_good_detection_settings_pass(tmp_path):
    run = run_frames([tmp_path / "missing.tif"], SYSTEM, workers=1,
                     detection={"z_range_m": (2e-3, 3e-3), "threshold": 0.3, "size_spread": None})
    assert run.info["settings"]["detection"]["threshold"] == 0.3
    assert "read" in run.failed[0]["reason"]



def test_sigterm_ends_a_fit_as_ctrl_c_does(tmp_path, capsys, monkeypatch):
    import os
    import signal

    import ipicl.pipeline

    paths, _ = make_frames(tmp_path / "frames", 2)
    real = ipicl.pipeline.fit_one_frame

    def then_terminated(task):
        if task["key"] == "f01":
            os.kill(os.getpid(), signal.SIGTERM)  # `kill PID` while the second frame runs
        return real(task)

    monkeypatch.setattr(ipicl.pipeline, "fit_one_frame", then_terminated)
    out = tmp_path / "out"
    assert main(["fit", *map(str, paths), "--preset", "bubble_tank", "--boxes", str(paths[0].parent / "boxes"),
                 "--out", str(out), "--workers", "1", "--no-pictures", *FAST]) == 143
    assert "terminated (finished frames are kept: rerun with --resume)" in capsys.readouterr().err
    info = json.loads((out / "run.json").read_text())
    assert info["complete"] is False and [f["status"] for f in info["frames"]] == ["done", "pending"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


@pytest.mark.slow
def test_sigterm_stops_the_worker_processes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    paths, _ = make_frames(tmp_path / "frames", 4)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "ipicl", "fit", *map(str, paths), "--preset", "bubble_tank",
                             "--boxes", str(paths[0].parent / "boxes"), "--out", str(out), "--workers", "2",
                             "--no-pictures", "--quiet", *FAST], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list((out / "frames").glob("*.json")) and time.monotonic() < deadline:
        time.sleep(0.1)
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert json.loads((out / "run.json").read_text())["complete"] is False
    time.sleep(1)
    alive = [c for c in children if os.path.exists(f"/proc/{c}") and
             "Z" not in open(f"/proc/{c}/stat").read().split()[2]]
    assert alive == []


def test_run_json_holds_what_docs_cli_md_lists(tmp_path, one_frame):
    paths, _ = one_frame
    out = tmp_path / "out"
    assert main(["fit", str(paths[0]), "--preset", "bubble_tank", "--boxes", str(paths[0].parent / "boxes"),
                 "--picture-size", "200", "--out", str(out), "--workers", "1", "--quiet", *FAST]) == 0
    info = json.loads((out / "run.json").read_text())
    assert set(info["settings"]) == {"fit", "box_uncertainty_px", "sweeps", "detection", "roll", "pictures", "boxes"}
    assert info["settings"]["pictures"] == {"drawn": True, "max_side": 200}
    assert {"mode", "workers", "cluster_workers", "scheduler", "host", "pid", "argv0"} == set(info["execution"])
    (rec,) = info["frames"]
    assert {"frame", "path", "status", "reason", "n_boxes", "n_particles", "particles_by_status", "seconds", "device",
            "host", "pid", "warnings", "roll", "pictures", "fingerprint"} == set(rec)
    assert rec["pictures"] == ["overlay", "residual"]


@pytest.mark.parametrize("text, words", [("a,b\n1,2\n", "header must hold"), ("x_px,y_px,d_px\n", "holds no box")])
def test_one_bad_box_file_for_every_frame_fails_before_any_frame(tmp_path, text, words):
    (tmp_path / "boxes.csv").write_text(text)
    with pytest.raises(ValueError, match=f"boxes: .*{words}"):
        run_frames([tmp_path / "missing.tif"], SYSTEM, boxes=tmp_path / "boxes.csv", out=tmp_path / "out", workers=1)
    assert not (tmp_path / "out").exists()
