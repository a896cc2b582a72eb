"""Typed configs: defaults from the paper, YAML loading, clear errors naming the field and value."""

import pytest

from ttnpb.config import (
    ConfigError,
    ControllerConfig,
    InputRange,
    PathConfig,
    WipeConfig,
    from_dict,
    load_yaml,
    to_dict,
)


def test_paper_defaults():
    c = ControllerConfig()
    assert (c.k_theta, c.k_z, c.dtheta_max, c.theta_max, c.dz_max) == (0.01, 0.03, 3.0, 5.0, 5.0)
    assert InputRange().low == (-50.0, -50.0, 50.0) and InputRange().high == (50.0, 50.0, 300.0)


def test_yaml_round_trip(tmp_path):
    path = tmp_path / "wipe.yaml"
    path.write_text("controller:\n  k_z: 0.02\npath:\n  amplitude: 30\n")
    config = WipeConfig.from_yaml(path)
    assert config.controller.k_z == 0.02 and config.path.amplitude == 30.0
    assert from_dict(WipeConfig, to_dict(config)) == config


def test_yaml_reads_exponent_numbers_without_a_dot(tmp_path):
    path = tmp_path / "numbers.yaml"
    path.write_text('a: 1e-6\nb: -2E+3\nc: 1.5e-3\nd: 3\ne: "1e-6"\nf: x1e5\n')
    assert load_yaml(path) == {"a": 1e-6, "b": -2000.0, "c": 1.5e-3, "d": 3, "e": "1e-6", "f": "x1e5"}
    path.write_text("controller:\n  k_z: 3e-2\n")
    assert WipeConfig.from_yaml(path).controller.k_z == 0.03


def test_unknown_key_names_path_and_valid_keys(tmp_path):
    path = tmp_path / "wipe.yaml"
    path.write_text("controller:\n  kz: 0.02\n")
    with pytest.raises(ConfigError, match=r"controller: unknown key\(s\) \['kz'\].*k_z"):
        WipeConfig.from_yaml(path)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"controller": {"k_z": "fast"}}, r"controller\.k_z = 'fast': expected a number"),
        ({"controller": {"k_z": -1}}, r"controller\.k_z = -1.*positive"),
        ({"path": {"speed": 0}}, r"path\.speed = 0.*positive"),
        ({"safety": {"workspace_min": [1, 2]}}, r"safety\.workspace_min.*3 values"),
        ({"input_range": {"f_min": 400}}, r"f_min"),
        ({"controller": {"k_z": float("nan")}}, r"finite"),
    ],
)
def test_bad_values_name_the_field(data, message):
    with pytest.raises(ConfigError, match=message):
        from_dict(WipeConfig, data)


def test_malformed_yaml_names_file_and_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("controller:\n  k_z: [0.1\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: not valid YAML at line"):
        WipeConfig.from_yaml(path)
    with pytest.raises(ConfigError, match="cannot read"):
        WipeConfig.from_yaml(tmp_path / "missing.yaml")


def test_a_config_file_that_is_not_text_names_the_file(tmp_path):
    path = tmp_path / "model.yaml"
    path.write_bytes(b"\x80\x02\x8a\nbinary")  # e.g. a model file given where a config goes
    with pytest.raises(ConfigError, match=r"model\.yaml: not a YAML text file \(byte 0 is not UTF-8 text\)"):
        WipeConfig.from_yaml(path)


def test_path_is_a_triangle_wave_along_y():
    path = PathConfig(center_x=190, center_y=0, amplitude=40, speed=20)
    assert path.xy(0.0) == (190.0, 0.0)
    assert path.xy(2.0) == pytest.approx((190.0, 40.0))  # quarter period: 40 mm at 20 mm/s
    assert path.xy(4.0)[1] == pytest.approx(0.0)
    assert path.xy(6.0)[1] == pytest.approx(-40.0)
    assert path.xy(8.0)[1] == pytest.approx(0.0)
    ys = [path.xy(t * 0.2)[1] for t in range(100)]
    assert max(ys) <= 40.0 + 1e-9 and min(ys) >= -40.0 - 1e-9
    steps = [abs(b - a) for a, b in zip(ys, ys[1:], strict=False)]
    assert max(steps) == pytest.approx(4.0)  # 20 mm/s over 0.2 s


def test_an_integer_too_big_for_a_float_is_refused_not_overflowed(tmp_path):
    path = tmp_path / "wipe.yaml"
    path.write_text("controller:\n  k_z: " + "1" * 400 + "\n")
    with pytest.raises(ConfigError, match=r"wipe\.yaml\.controller\.k_z = 1{400}: expected a finite number"):
        WipeConfig.from_yaml(path)
    with pytest.raises(ConfigError, match=r"controller\.k_z = 1{400}: expected a finite number"):
        ControllerConfig(k_z=int("1" * 400))


def test_a_key_that_is_not_a_string_is_named_as_unknown(tmp_path):
    path = tmp_path / "wipe.yaml"
    path.write_text("1: 2\nfoo: 3\n")
    with pytest.raises(ConfigError, match=r"wipe\.yaml: unknown key\(s\) \[1, 'foo'\]; valid keys"):
        WipeConfig.from_yaml(path)


@pytest.mark.parametrize("text", ["0\n", "false\n", "[]\n", "just text\n"])
def test_a_config_file_that_is_not_a_mapping_is_refused(tmp_path, text):
    path = tmp_path / "wipe.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"wipe\.yaml = .*: expected a mapping"):
        WipeConfig.from_yaml(path)


@pytest.mark.parametrize("text", ["", "null\n", "# only a comment\n"])
def test_an_empty_config_file_means_the_defaults(tmp_path, text):
    path = tmp_path / "wipe.yaml"
    path.write_text(text)
    assert WipeConfig.from_yaml(path) == WipeConfig()
