from importlib import resources

import pytest

from ipicl import presets
from ipicl.sweeps import aliasing_sweep
from ipicl.systemfile import dumps_system, load_system, save_system


@pytest.mark.parametrize("system", [presets.bubble_tank(), presets.single_lens(focal_length=(0.105, 0.107))],
                         ids=["bubble_tank", "astigmatic"])
def test_round_trip(tmp_path, system):
    path = tmp_path / "s.toml"
    save_system(system, path, comment="test\nsecond line")
    assert load_system(path) == system
    assert path.read_text().startswith("# test\n# second line\n")


def test_shipped_files():
    root = resources.files("ipicl") / "data" / "systems"
    assert load_system(root / "bubble_tank.toml") == presets.bubble_tank()
    fj = load_system(root / "fj_ipi.toml")
    assert fj.relative_index == 1.333 and fj.sensor_shape == (1024, 1280)
    assert "ASSUMED" in (root / "fj_ipi.toml").read_text()


@pytest.mark.parametrize("text,match", [
    ("wavelength_m = 5e-7\n", "missing key"),
    ("colour = 'red'\n" + dumps_system(presets.bubble_tank()), "unknown key"),
    (dumps_system(presets.bubble_tank()).replace("pixel_pitch_m = 6.45e-06", "pixel_pitch_m = -1.0"), "pixel_pitch"),
    ("this is = = not toml", "not valid TOML"),
    (dumps_system(presets.bubble_tank()) + "\n[[layers]]\nn = 1.5\n", "layers"),
])
def test_bad_files_name_the_problem(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        load_system(path)
    assert str(path) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot be read"):
        load_system(tmp_path / "nope.toml")


def test_aliasing_sweep_shows_fft_failing_where_the_model_does_not():
    rows = aliasing_sweep(presets.bubble_tank(), z_values=[1.0e-3], d_values=[], d_fixed=100e-6,
                          polish=True, ensemble=0)
    (row,) = rows
    assert row["aliased"]
    assert abs(row["err_fft"]) > 10e-6
    assert abs(row["err_invp"]) < 1e-6
