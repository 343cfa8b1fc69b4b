from pathlib import Path

import pytest

from onboard.config import ConfigError, load_config, parse_override

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "configs").glob("*.yaml")))
def test_every_shipped_config_loads(name):
    cfg = load_config(REPO / "configs" / name)
    assert cfg.rig.baseline_m > 0


def test_paper_defaults():
    cfg = load_config(REPO / "configs" / "kitti.yaml")
    t = cfg.tracking
    assert (t.iterations, t.lambda_color, t.lambda_depth, t.gamma, t.alpha, t.silhouette_threshold) == \
        (50, 1.0, 0.2, 10.0, 10.0, 0.99)
    assert cfg.stereo.max_depth_m == 30.0 and cfg.features.max_keypoints == 512
    assert cfg.mapping.iterations == 100 and cfg.loop.min_inliers == 100
    assert load_config(REPO / "configs" / "euroc.yaml").tracking.frame_interval == 5


def _write(tmp_path, text, name="c.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


RIG = "rig: {width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0, baseline_m: 0.1}\n"


def test_unknown_key_names_key_and_file(tmp_path):
    p = _write(tmp_path, RIG + "tracking: {iterations: 10, lamda_color: 2.0}\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "tracking.lamda_color: unknown key" in str(e.value) and str(p) in str(e.value)


@pytest.mark.parametrize("bad, key", [
    ("rig: {width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0, baseline_m: -0.1}", "rig.baseline_m"),
    (RIG + "tracking: {iterations: 0}", "tracking.iterations"),
    (RIG + "tracking: {iterations: '5'}", "tracking.iterations"),
    (RIG + "stereo: {num_disparities: 100}", "stereo.num_disparities"),
    (RIG + "sim: {world: moon}", "sim.world"),
    (RIG + "sim: {trajectory: {kind: file}}", "sim.trajectory"),
])
def test_impossible_or_ill_typed_values(tmp_path, bad, key):
    p = _write(tmp_path, bad + "\n")
    with pytest.raises(ConfigError, match=f"{p}: {key}"):
        load_config(p)


def test_yaml_syntax_error_names_line(tmp_path):
    p = _write(tmp_path, RIG + "tracking:\n  iterations: [1\n")
    with pytest.raises(ConfigError, match=rf"{p}: line \d+: invalid YAML"):
        load_config(p)


def test_extends_and_overrides(tmp_path):
    _write(tmp_path, RIG + "tracking: {iterations: 10}\n", "base.yaml")
    p = _write(tmp_path, "extends: base.yaml\ntracking: {alpha: 3.0}\n")
    cfg = load_config(p, ["tracking.iterations=20", "rig.fx=60"])
    assert cfg.tracking.iterations == 20 and cfg.tracking.alpha == 3.0 and cfg.rig.fx == 60.0
    with pytest.raises(ConfigError, match="tracking.nope: unknown key"):
        load_config(p, ["tracking.nope=1"])
    with pytest.raises(ConfigError, match="expected key.sub=value"):
        parse_override("tracking.iterations")


def test_extends_cycle_is_an_error(tmp_path):
    _write(tmp_path, "extends: b.yaml\n", "a.yaml")
    _write(tmp_path, "extends: a.yaml\n", "b.yaml")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")


def test_non_rigid_extrinsic_rejected(tmp_path):
    p = _write(tmp_path, RIG.replace("}", ", T_body_cam: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"))
    with pytest.raises(ConfigError, match="rig.T_body_cam"):
        load_config(p)


def test_numbers_in_exponent_notation_are_numbers(tmp_path):
    cfg = load_config(REPO / "configs" / "sim_indoor.yaml", ["stereo.max_depth_m=1e2", "mapping.lr_means=2E-4"])
    assert cfg.stereo.max_depth_m == 100.0 and cfg.mapping.lr_means == 2e-4
    (tmp_path / "c.yaml").write_text("extends: " + str(REPO / "configs" / "sim_indoor.yaml") +
                                     "\nmapping:\n  lr_colors: 5e-3\n  iterations: 30\nrig:\n  name: 1e3x\n")
    c = load_config(tmp_path / "c.yaml")
    assert c.mapping.lr_colors == 5e-3 and c.mapping.iterations == 30 and c.rig.name == "1e3x"


def test_infinite_numbers_deep_nesting_and_alias_bombs_are_config_errors(tmp_path):
    import time

    import pytest

    from onboard.config import ConfigError, load_config

    base = REPO / "configs" / "sim_indoor.yaml"
    for override, what in (("rig.fx=.inf", "finite"), ("stereo.max_depth_m=.nan", "finite"),
                           ("rig.cx=" + "[" * 3000 + "]" * 3000, "nested too deeply")):
        with pytest.raises(ConfigError, match=what):
            load_config(base, [override])
    bomb = tmp_path / "bomb.yaml"
    lines = [f"extends: {base}", "a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1]"]
    lines += [f"a{i}: &a{i} [*a{i - 1}, *a{i - 1}, *a{i - 1}]" for i in range(1, 40)]
    bomb.write_text("\n".join(lines) + "\n")
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="aliases are expanded"):
        load_config(bomb)
    assert time.perf_counter() - t0 < 2.0
    (tmp_path / "latin1.yaml").write_bytes(b"rig:\n  name: caf\xe9\n")
    with pytest.raises(ConfigError, match="latin1.yaml: cannot read"):
        load_config(tmp_path / "latin1.yaml")
