from importlib import resources

import numpy as np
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


def test_round_trip_is_exact_for_any_angle_and_layer_name(tmp_path):
    from ipicl.optics import Layer

    path = tmp_path / "s.toml"
    keys = set()
    # about one float of radians in ten is no float of degrees' image: those are written in radians
    for angle in np.random.default_rng(3).uniform(0.0, np.pi, 60):
        system = presets.bubble_tank(scattering_angle=float(angle))
        save_system(system, path)
        assert load_system(path) == system
        keys |= {line.split(" =")[0] for line in path.read_text().splitlines() if "scattering_angle" in line}
    assert keys == {"scattering_angle_deg", "scattering_angle_rad"}
    system = presets.bubble_tank(layers=(Layer(0.004, 1.5, 'line\nbreak "quoted" \\ tab\t del\x7f'),
                                         Layer(0.1171, 1.0, "air")))
    save_system(system, path)
    assert load_system(path) == system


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
    (dumps_system(presets.bubble_tank()).replace("= 99.0", '= "abc"'), "scattering_angle_deg must be a number"),
    (dumps_system(presets.bubble_tank()).replace("= 99.0", "= [1]"), "scattering_angle_deg must be a number"),
    ("scattering_angle_rad = 1.7\n" + dumps_system(presets.bubble_tank()), "not both"),
    (dumps_system(presets.bubble_tank()).split("[[layers]]")[0] + "layers = 3\n", "array of tables"),
    (dumps_system(presets.bubble_tank()).replace("thickness_m = 0.004", "thickness_m = -1.0"), r"layers\[0\]"),
])
def test_bad_files_name_the_problem(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        load_system(path)
    assert str(path) in str(err.value)


def test_a_file_that_is_not_utf8_is_named(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"\xff\xfe wavelength_m = 5e-7\n")
    with pytest.raises(ValueError, match="not UTF-8") as err:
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


@pytest.mark.parametrize("kwargs, match", [
    (dict(z_values=[0.5]), "z_values and z_fixed must give PIs"),  # 2662 px: a frame of 4000 px per point
    (dict(z_values=[0.0]), "z_values and z_fixed must give PIs"),  # in focus: no PI
    (dict(z_values=[], d_values=[-1e-6]), "d_values and d_fixed must be finite"),
])
def test_aliasing_sweep_refuses_points_it_cannot_render(kwargs, match):
    with pytest.raises(ValueError, match=match):
        aliasing_sweep(presets.bubble_tank(), **kwargs)
