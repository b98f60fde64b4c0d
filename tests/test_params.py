"""Parameter sets: defaults are the paper's, TOML overrides, clear errors."""

import pytest

from ehs_hil.physics.params import ParameterError, SystemParams, load_params, params_from_dict


def test_defaults_are_the_papers_set():
    p = SystemParams()
    assert (p.cylinder.mass_kg, p.cylinder.bulk_modulus_pa, p.cylinder.area_cap_m2, p.cylinder.total_volume_m3) == (52.0, 7e8, 3.1e-4, 1.6e-3)
    assert (p.valve.ksv_m3_per_s_a, p.valve.ka_a_per_v, p.valve.kce_m3_per_s_pa) == (0.02625, 0.02, 7.5e-12)
    f = p.friction
    assert (f.sigma0_n_per_m, f.sigma1_ns_per_m, f.sigma2_ns_per_m, f.stribeck_velocity_m_per_s) == (1.2e5, 759.3, 24.5, 0.015)
    # the linearised model of (15)-(16): c = Vt/(4 beta Kce) is about 0.076 s (docs/equations.md section 4)
    assert p.model_c_s == pytest.approx(0.0762, rel=1e-3)
    assert p.model_b_ns_per_m == pytest.approx(3.1e-4**2 / 7.5e-12)


def test_orifice_coefficient_matches_the_linear_gain_at_null():
    p = SystemParams()
    cv = p.valve.orifice_coefficient(p.cylinder)
    assert cv * (0.5 * p.cylinder.supply_pressure_pa) ** 0.5 == pytest.approx(p.valve.ksv_m3_per_s_a * p.valve.ka_a_per_v)


def test_toml_overrides(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[friction]\ncoulomb_n = 350\n[valve]\nspool_time_constant_s = 0.001\n")
    p = load_params(f)
    assert p.friction.coulomb_n == 350.0 and isinstance(p.friction.coulomb_n, float)
    assert p.valve.spool_time_constant_s == 0.001
    assert p.cylinder == SystemParams().cylinder


@pytest.mark.parametrize(
    "text, match",
    [
        ("[frictio]\nx = 1\n", r"unknown section \[frictio\]"),
        ("[friction]\ncolumb_n = 1\n", r"unknown key friction.columb_n"),
        ('[friction]\ncoulomb_n = "300"\n', r"friction.coulomb_n must be a number"),
        ("[friction]\ncoulomb_n = 500\n", r"static_n must be >= friction.coulomb_n"),
        ("[cylinder]\nmass_kg = -1\n", r"cylinder.mass_kg must be a finite number > 0"),
        ("[cylinder]\nmass_kg = nan\n", r"cylinder.mass_kg must be finite"),
        ("[controller]\nprefilter_order = 5\n", r"prefilter_order must be 3 or 4"),
        ("[controller]\nprefilter_order = 3.5\n", r"controller.prefilter_order must be a number like 4"),
        ("[sensors]\nseed = 1.5\n", r"sensors.seed"),
        ("[cylinder\n", r"not valid TOML"),
        ("[cylinder]\nstroke_half_m = 3.0\n", r"stroke_half_m too long"),
    ],
)
def test_bad_parameter_files_name_the_problem(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ParameterError, match=match) as info:
        load_params(f)
    assert str(f) in str(info.value)


def test_missing_parameter_file():
    with pytest.raises(ParameterError, match="parameter file not found: /nonexistent.toml"):
        load_params("/nonexistent.toml")


def test_replace_with_section_keys():
    p = SystemParams().replace(friction__coulomb_n=310.0, controller__k_per_s=200.0)
    assert p.friction.coulomb_n == 310.0 and p.controller.k_per_s == 200.0
    with pytest.raises(ParameterError):
        SystemParams().replace(friction__coulomb_n=-1.0)


def test_dict_roundtrip():
    p = SystemParams().replace(friction__coulomb_n=310.0)
    assert params_from_dict(p.to_dict()) == p


def test_a_removed_key_of_an_old_file_is_dropped_and_has_no_field():
    # controller.pid_derivative_filter_s was validated but never read: removed, yet old
    # parameter files and the params of old log sidecars must still load.
    import dataclasses

    from ehs_hil.physics.params import REMOVED_KEYS, SystemParams, params_from_dict

    assert ("controller", "pid_derivative_filter_s") in REMOVED_KEYS
    assert "pid_derivative_filter_s" not in {f.name for f in dataclasses.fields(SystemParams().controller)}
    old = SystemParams().to_dict()
    old["controller"]["pid_derivative_filter_s"] = 0.001
    assert params_from_dict(old) == SystemParams()
