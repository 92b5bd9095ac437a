"""The ``ipicl`` command, run in-process through ``ipicl.cli.main``."""

import csv
import json
import time

import numpy as np
import pytest

from ipicl.cli import build_parser, main
from ipicl.pipeline import COLUMNS
from test_pipeline import make_frames

FAST = ["--no-polish", "--ensemble", "0", "--sweeps", "1"]
RUN_KEYS = {"started", "finished", "complete", "command", "versions", "system_toml", "settings", "execution",
            "devices", "opencl_device", "totals", "failed", "frames"}


@pytest.fixture(scope="module")
def tif_frames(tmp_path_factory):
    return make_frames(tmp_path_factory.mktemp("tif"), 3, "tif")


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_every_subcommand_has_help_with_examples(capsys):
    parser = build_parser()
    for argv in (["--help"], ["fit", "--help"], ["demo", "--help"], ["render", "--help"], ["synth", "--help"],
                 ["system", "--help"], ["sweep", "--help"], ["info", "--help"]):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(argv)
        assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.count("examples:") >= 6 and "ipicl fit" in out and "--scheduler" in out


def test_python_dash_m_runs_the_command_line():
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "ipicl", "system", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0 and "ipicl system" in run.stdout


def test_no_subcommand_prints_help(capsys):
    with pytest.raises(SystemExit):
        main([])
    assert "SUBCOMMAND" in capsys.readouterr().out


def test_info(capsys):
    code = main(["info"])
    out = capsys.readouterr().out
    assert out.startswith("ipicl ") and code in (0, 1)


def test_demo_renders_fast(tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["demo", "--render", "--out", str(tmp_path / "demo.png")]) == 0
    assert time.perf_counter() - t0 < 30  # < 10 s on a warm machine
    out = capsys.readouterr().out
    assert "device:" in out and "ms" in out and (tmp_path / "demo.png").stat().st_size > 0


def test_demo_fit_fast(tmp_path, capsys):
    assert main(["demo", "--fast", "--particles", "2", "--out", str(tmp_path / "fit.png")]) == 0
    out = capsys.readouterr().out
    assert "boxes:" in out and "median |d error|" in out
    assert (tmp_path / "fit.png").is_file() and (tmp_path / "fit_residual.png").is_file()


@pytest.mark.slow
def test_demo_fit_full(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "fit.png")]) == 0
    assert "median |d error|" in capsys.readouterr().out


def test_system_show_preset_and_file(tmp_path, capsys):
    from ipicl import presets
    from ipicl.systemfile import save_system

    assert main(["system", "show", "--preset", "single_lens"]) == 0
    save_system(presets.bubble_tank(), tmp_path / "s.toml")
    assert main(["system", "show", str(tmp_path / "s.toml")]) == 0
    assert "d_PI at z" in capsys.readouterr().out


@pytest.mark.parametrize("text", ["wavelength_m = 5e-7\n", "not toml [[[", "wavelength_m = 'x'\nfoo = 1\n"])
def test_bad_system_file_is_a_clear_error(tmp_path, capsys, tif_frames, text):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    paths, _ = tif_frames
    assert main(["fit", str(paths[0]), "--system", str(bad), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "error" in err and "bad.toml" in err
    assert main(["system", "show", str(bad)]) == 1


def test_render_with_noise_writes_tiff_and_npy(tmp_path, capsys):
    import tifffile

    from ipicl.io import write_table

    write_table(tmp_path / "p.csv", {"x": [0.0], "y": [0.0], "z": [3e-3], "d": [100e-6]})
    out = tmp_path / "frame.tif"
    assert main(["render", str(tmp_path / "p.csv"), "--preset", "bubble_tank", "--shape", "96", "112",
                 "--noise-var", "0.01", "--seed", "3", "--out", str(out)]) == 0
    img = np.load(tmp_path / "frame.npy")
    assert img.shape == (96, 112) and 0 <= img.min() and img.max() <= 1 and img.std() > 0.05
    assert tifffile.imread(out).dtype == np.uint16
    assert "noise mean 0.1 variance 0.01" in capsys.readouterr().out
    assert main(["render", str(tmp_path / "p.csv"), "--shape", "96", "112", "--noise-var", "-1",
                 "--out", str(tmp_path / "x.png")]) == 1


def test_synth_then_fit(tmp_path, capsys):
    exp = tmp_path / "exp"
    assert main(["synth", "--frames", "2", "--particles", "1", "--shape", "112", "128", "--z-range-mm", "2", "2.8",
                 "--noise-var", "0.003", "--out", str(exp), "--quiet"]) == 0
    assert sorted(p.name for p in exp.glob("*.tif")) == ["frame_0000.tif", "frame_0001.tif"]
    assert (exp / "truth" / "frame_0001.csv").is_file() and (exp / "boxes" / "frame_0001.csv").is_file()
    out = tmp_path / "fit"
    assert main(["fit", str(exp), "--preset", "bubble_tank", "--boxes", str(exp / "boxes"),
                 "--box-uncertainty-px", "1.5", "--out", str(out), "--workers", "1", "--no-pictures", *FAST]) == 0
    rows = _rows(out / "particles.csv")
    truth = [_rows(exp / "truth" / f"frame_000{k}.csv")[0] for k in range(2)]
    assert [r["frame"] for r in rows] == ["frame_0000", "frame_0001"]
    for r, t in zip(rows, truth):
        assert abs(float(r["z"]) - float(t["z"])) < 1e-4


@pytest.mark.parametrize("fmt", ["png", "tif"])
def test_fit_writes_documented_outputs(tmp_path, capsys, fmt):
    paths, truths = make_frames(tmp_path / "frames", 2, fmt)
    out = tmp_path / "out"
    argv = ["fit", *map(str, paths), "--preset", "bubble_tank", "--boxes", str(paths[0].parent / "boxes"),
            "--box-uncertainty-px", "1.5", "--out", str(out), "--workers", "1", *FAST]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "frames: 2 fitted" in captured.out and "particles: 2" in captured.out
    assert "2/2" in captured.err  # the progress bar of a multi-frame run
    rows = _rows(out / "particles.csv")
    assert list(rows[0]) == [name for name, _, _ in COLUMNS]
    assert len(rows) == 2 and {r["status"] for r in rows} <= {"ok", "at_bound"}
    for r, t in zip(rows, truths):
        assert abs(float(r["d"]) - t.d[0]) < 10e-6 and abs(float(r["z"]) - t.z[0]) < 1e-4
        assert float(r["d_px"]) > 20 and r["message"] == "" or r["status"] != "ok"
    info = json.loads((out / "run.json").read_text())
    assert RUN_KEYS <= set(info)
    assert info["complete"] and info["totals"]["done"] == 2 and info["failed"] == []
    assert "wavelength_m" in info["system_toml"] and info["settings"]["fit"]["polish"] is False
    assert set(info["versions"]) >= {"ipicl", "numpy", "pyopencl"}
    assert all(f["seconds"]["fit"] > 0 for f in info["frames"])
    for p in paths:
        for kind in ("overlay", "residual"):
            assert (out / "pictures" / f"{p.stem}_{kind}.png").stat().st_size > 1000


def test_bad_frames_are_reported_and_skipped(tmp_path, capsys, tif_frames):
    paths, _ = tif_frames
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "corrupt.tif").write_bytes(b"II*\x00" + bytes(range(256)) * 4)
    (bad / "empty.png").write_bytes(b"")
    blank = bad / "blank.npy"
    np.save(blank, np.zeros((64, 64)))  # a readable frame with nothing in it: no PI found
    out = tmp_path / "out"
    frames = [str(paths[0]), str(bad / "corrupt.tif"), str(bad / "empty.png"), str(blank)]
    assert main(["fit", *frames, "--preset", "bubble_tank", "--out", str(out), "--workers", "1", "--quiet",
                 "--no-pictures", *FAST]) == 0
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("skipped bad frame") == 3
    info = json.loads((out / "run.json").read_text())
    reasons = {f["frame"]: f["reason"] for f in info["failed"]}
    assert set(reasons) == {"corrupt", "empty", "blank"}
    assert "corrupt.tif" in reasons["corrupt"] and "empty" in reasons["empty"]
    assert "no particle image" in reasons["blank"]
    assert info["totals"]["done"] == 1
    # only bad frames: exit code 1
    assert main(["fit", str(bad / "corrupt.tif"), "--preset", "bubble_tank", "--out", str(tmp_path / "o2"),
                 "--quiet"]) == 1


def test_resume_skips_finished_frames(tmp_path, capsys, tif_frames):
    paths, _ = tif_frames
    out = tmp_path / "out"
    common = ["--preset", "bubble_tank", "--boxes", str(paths[0].parent / "boxes"), "--out", str(out),
              "--workers", "1", "--no-pictures", *FAST]
    assert main(["fit", *map(str, paths[:2]), *common]) == 0
    before = _rows(out / "particles.csv")
    stamp = (out / "frames" / "f00.json").stat().st_mtime_ns
    assert main(["fit", *map(str, paths), *common, "--resume"]) == 0
    assert "1 fitted, 2 skipped" in capsys.readouterr().out
    after = _rows(out / "particles.csv")
    assert after[:2] == before and len(after) == 3
    assert (out / "frames" / "f00.json").stat().st_mtime_ns == stamp
    info = json.loads((out / "run.json").read_text())
    assert [f["status"] for f in info["frames"]] == ["skipped", "skipped", "done"]


def test_parallel_processes_match_serial(tmp_path, tif_frames):
    paths, _ = tif_frames
    tables = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        assert main(["fit", *map(str, paths), "--preset", "bubble_tank", "--boxes", str(paths[0].parent / "boxes"),
                     "--out", str(out), "--workers", workers, "--no-pictures", "--quiet", *FAST]) == 0
        tables.append([{k: v for k, v in r.items() if k != "seconds"} for r in _rows(out / "particles.csv")])
        mode = json.loads((out / "run.json").read_text())["execution"]["mode"]
        assert mode == ("serial" if workers == "1" else "processes")
    assert tables[0] == tables[1]


def test_fit_with_detection(tmp_path, capsys):
    import tifffile

    # a plain bright disc the size of a PI: the detector finds it, the fit runs (whatever it makes of it)
    yy, xx = np.indices((112, 128))
    frame = (1000 + 20000 * (((xx - 60.0) ** 2 + (yy - 50.0) ** 2) < 22.0 ** 2)).astype(np.uint16)
    tifffile.imwrite(tmp_path / "disc.tif", frame)
    out = tmp_path / "out"
    assert main(["fit", str(tmp_path / "disc.tif"), "--preset", "bubble_tank", "--z-range-mm", "2", "3",
                 "--out", str(out), "--workers", "1", *FAST]) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["settings"]["boxes"] == "detected" and info["frames"][0]["n_boxes"] >= 1
    assert info["settings"]["detection"]["z_range_m"] == [0.002, 0.003]


def test_fit_set_passes_fit_settings_and_rejects_unknown(tmp_path, capsys, tif_frames):
    paths, _ = tif_frames
    common = [str(paths[0]), "--preset", "bubble_tank", "--boxes", str(paths[0].parent / "boxes"), "--workers",
              "1", "--no-pictures", "--quiet", *FAST]
    assert main(["fit", *common, "--out", str(tmp_path / "a"), "--set", "grid_steps=30"]) == 0
    info = json.loads((tmp_path / "a" / "run.json").read_text())
    assert info["settings"]["fit"]["grid_steps"] == 30
    assert main(["fit", *common, "--out", str(tmp_path / "c"), "--free-amplitude"]) == 0
    assert json.loads((tmp_path / "c" / "run.json").read_text())["settings"]["fit"]["free_amplitude"] is True
    assert main(["fit", *common, "--out", str(tmp_path / "s"), "--saturation", "65535"]) == 0
    assert json.loads((tmp_path / "s" / "run.json").read_text())["settings"]["fit"]["saturation"] == 65535
    assert main(["fit", *common, "--out", str(tmp_path / "b"), "--set", "gridsteps=30"]) == 1
    assert "gridsteps" in capsys.readouterr().err
    # Python's spelling of a constant is the constant, not the truthy text "False"
    assert main(["fit", *common, "--out", str(tmp_path / "d"), "--set", "lattice=False", "--set", "seed=None"]) == 1
    assert "seed must be an integer" in capsys.readouterr().err
    assert main(["fit", *common, "--out", str(tmp_path / "e"), "--set", "lattice=False"]) == 0
    assert json.loads((tmp_path / "e" / "run.json").read_text())["settings"]["fit"]["lattice"] is False
    for bad in ("xtol=-5", "polish=no", "terms=0", "saturation=full"):
        assert main(["fit", *common, "--out", str(tmp_path / "f"), "--set", bad]) == 1
        assert bad.split("=")[0] in capsys.readouterr().err


def test_fit_roll_option(tmp_path, capsys, tif_frames):
    paths, _ = tif_frames
    boxes = str(paths[0].parent / "boxes")
    assert main(["fit", str(paths[0]), "--preset", "bubble_tank", "--boxes", boxes, "--roll", "sideways",
                 "--out", str(tmp_path / "bad")]) == 1
    assert "--roll" in capsys.readouterr().err
    assert main(["fit", str(paths[0]), "--preset", "bubble_tank", "--boxes", boxes, "--roll", "200",
                 "--out", str(tmp_path / "bad")]) == 1
    assert "[-90, 90] degrees" in capsys.readouterr().err
    out = tmp_path / "out"
    assert main(["fit", str(paths[0]), "--preset", "bubble_tank", "--boxes", boxes, "--roll", "3",
                 "--out", str(out), "--workers", "1", "--no-pictures", *FAST]) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["settings"]["roll"] == pytest.approx(np.radians(3.0))
    assert info["frames"][0]["roll"] == pytest.approx(np.radians(3.0))
